#!/usr/bin/env python3
"""Writes urdf/pptac_hand.urdf (the PP-Tac hand alone, root `palm`) and urdf/fr3_pptac.urdf
(a Franka Research 3 carrying the hand). Standard library only.

Run from anywhere: `python3 urdf/generate_urdf.py [OUT_DIR]` (default: next to this script). Both files are generated, never edited by
hand, so that the hand is the same in both. Every number below and its source is listed in
docs/kinematics.md.

Conventions of the hand (all link frames are parallel to the palm frame when q = 0):
  palm x: towards the fingertips, palm y: towards the thumb side (index finger), palm z: back
  of the hand (the palm faces -z). Right hand.
"""

import math
import os
import sys

HALF_PI = math.pi / 2

# --- Hand geometry -------------------------------------------------------------------------
# Joint origins and axes at q = 0, in the LEAP hand's `palm_lower` frame, metres. Obtained by
# composing the joint origins of the LEAP hand's published URDF (LEAP_Hand_Sim,
# assets/leap_hand/robot.urdf) at zero angles, rounded to 0.1 mm. Axes are exact unit vectors.
FINGER_SPACING_M = 0.04545  # lateral distance between index, middle and ring MCPs (LEAP)
INDEX_CHAIN = [
    # name suffix, origin (LEAP palm_lower coordinates), axis (palm coordinates)
    ("mcp", (-0.0071, 0.0231, -0.0187), (0, 1, 0)),  # flexion, mounted on the palm
    ("mcp2", (0.0310, 0.0086, -0.0065), (0, 0, -1)),  # abduction, rides on the MCP flexion
    ("pip", (0.0460, 0.0229, -0.0195), (0, 1, 0)),
    ("dip", (0.0821, 0.0227, -0.0195), (0, 1, 0)),
]
THUMB_CHAIN = [
    ("cmc", (-0.0694, -0.0012, -0.0216), (-1, 0, 0)),
    ("cmc2", (-0.0824, 0.0131, -0.0216), (0, 1, 0)),
    ("mcp", (-0.0824, 0.0301, -0.0071), (0, 0, -1)),
    ("ip", (-0.0824, 0.0767, -0.0069), (0, 0, -1)),
]
# Our palm frame is LEAP's palm_lower frame moved to the palm's centre: half-way between the
# MCP row and the palm's base (x), on the middle finger's line (y), in the fingers' mid-plane (z).
PALM_ORIGIN_IN_LEAP = (-0.0500, 0.0086 - FINGER_SPACING_M, -0.0065)
PALM_BASE_X_IN_LEAP = -0.0950  # the palm's proximal face, where the mount attaches (assumed)
PALM_SIZE_M = (0.095, 0.120, 0.030)  # visual box: length, width, thickness (assumed)

# Joint limits, radians: those of the LEAP hand URDF, in the order of pptac_devices::JOINTS.
LIMITS_RAD = {
    "mcp2": (-1.047, 1.047),
    "mcp": (-0.314, 2.23),
    "pip": (-0.506, 1.885),
    "dip": (-0.366, 2.042),
    "thumb_cmc": (-0.349, 2.094),
    "thumb_cmc2": (-0.47, 2.443),
    "thumb_mcp": (-1.20, 1.90),
    "thumb_ip": (-1.34, 1.88),
}
# Dynamixel XC330-M288-T: stall torque 0.93 N m at 12 V, no-load speed 103 rpm (10.8 rad/s).
EFFORT_NM = 0.93
VELOCITY_RAD_S = 10.8

# R-Tac fingertip (replaces the LEAP fingertip): a hemispherical elastomer dome on a sensor
# body fixed to the distal link; the dome axis points along the distal phalanx. Sensor frame
# as in the calibration crate (pptac_calibration): origin on the dome axis at the sensor
# body's bottom face, z along the dome axis; the dome is a sphere of radius 15.1 mm centred at
# z = 6.0 mm (fitted to the dataset's dome mesh), the camera sits on the axis at z = -7.1 mm
# with image down (+v) along the sensor's +x (rtac_nominal_camera_from_sensor).
DOME_RADIUS_M = 0.0151
SENSOR_TO_DOME_CENTRE_M = 0.0060
SENSOR_TO_CAMERA_M = -0.0071
DOME_CENTRE_FROM_LAST_JOINT_M = 0.030  # along the phalanx, from the DIP (IP) axis (assumed)
# The fingers' mid-line sits 13 mm dorsal of the PIP/DIP axes and on the abduction axis
# (LEAP: the fingertip mesh origin lies there). The thumb's dome is on its IP joint's origin line.
FINGER_MIDLINE_FROM_DIP = (0.0, 0.0086 - 0.0227, -0.0065 + 0.0195)
THUMB_MIDLINE_FROM_IP = (0.0, 0.0, 0.0)
PHALANX_RADIUS_M = 0.010

# --- Franka Research 3 ---------------------------------------------------------------------
# Modified (Craig) DH parameters published by Franka (FR3 = Panda kinematics):
# a_{i-1}, d_i, alpha_{i-1}; then the flange at d = 0.107 m.
FR3_DH = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -HALF_PI),
    (0.0, 0.316, HALF_PI),
    (0.0825, 0.0, HALF_PI),
    (-0.0825, 0.384, -HALF_PI),
    (0.0, 0.0, HALF_PI),
    (0.088, 0.0, HALF_PI),
]
FR3_FLANGE_D_M = 0.107
# FR3 joint limits (Franka, "Robot and interface specifications", FR3): rad, rad/s, N m.
FR3_LIMITS = [
    (-2.7437, 2.7437, 2.62, 87.0),
    (-1.7837, 1.7837, 2.62, 87.0),
    (-2.9007, 2.9007, 2.62, 87.0),
    (-3.0421, -0.1518, 2.62, 87.0),
    (-2.8065, 2.8065, 5.26, 12.0),
    (0.5445, 4.5169, 4.18, 12.0),
    (-3.0159, 3.0159, 5.26, 12.0),
]
MOUNT_THICKNESS_M = 0.010  # adapter plate between flange and palm (assumed)


def sub(a, b):
    return tuple(x - y for x, y in zip(a, b))


def add(a, b):
    return tuple(x + y for x, y in zip(a, b))


def scale(a, s):
    return tuple(x * s for x in a)


def norm(a):
    return math.sqrt(sum(x * x for x in a))


def fmt(values):
    # Round away float noise (1e-17) so that the files stay readable and diffs stay small.
    return " ".join(f"{round(v, 10) + 0.0:.10g}" for v in values)


def rpy_z_to(direction):
    """rpy of a frame whose z axis points along `direction` (for cylinders)."""
    dx, dy, dz = direction
    yaw = math.atan2(dy, dx)
    pitch = math.atan2(math.hypot(dx, dy), dz)
    return (0.0, pitch, yaw)


def origin(xyz, rpy=(0.0, 0.0, 0.0)):
    return f'<origin xyz="{fmt(xyz)}" rpy="{fmt(rpy)}"/>'


def shape(kind, geometry, xyz, rpy, material):
    return (
        f"    <{kind}>\n      {origin(xyz, rpy)}\n"
        f"      <geometry>{geometry}</geometry>\n"
        + (f'      <material name="{material}"/>\n' if kind == "visual" else "")
        + f"    </{kind}>\n"
    )


def link(name, shapes=()):
    """shapes: (geometry xml, xyz, rpy, material) for both visual and collision."""
    if not shapes:
        return f'  <link name="{name}"/>\n'
    body = "".join(
        shape(kind, g, xyz, rpy, m) for g, xyz, rpy, m in shapes for kind in ("visual", "collision")
    )
    return f'  <link name="{name}">\n{body}  </link>\n'


def segment(start, end, radius, material):
    """A cylinder from `start` to `end` (link coordinates)."""
    d = sub(end, start)
    length = norm(d)
    mid = scale(add(start, end), 0.5)
    return (f'<cylinder radius="{radius:g}" length="{length:.4f}"/>', mid, rpy_z_to(d), material)


def fixed_joint(name, parent, child, xyz, rpy=(0.0, 0.0, 0.0)):
    return (
        f'  <joint name="{name}" type="fixed">\n    {origin(xyz, rpy)}\n'
        f'    <parent link="{parent}"/>\n    <child link="{child}"/>\n  </joint>\n'
    )


def revolute_joint(name, parent, child, xyz, rpy, axis, lower, upper, effort, velocity):
    return (
        f'  <joint name="{name}" type="revolute">\n    {origin(xyz, rpy)}\n'
        f'    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
        f'    <axis xyz="{fmt(axis)}"/>\n'
        f'    <limit lower="{lower:g}" upper="{upper:g}" effort="{effort:g}" velocity="{velocity:g}"/>\n'
        f"  </joint>\n"
    )


def finger_chains():
    """(finger, [(joint name, origin in palm frame, axis)], midline offset from last joint,
    distal direction at q = 0)."""
    chains = []
    for finger, lateral in (("index", 0.0), ("middle", -FINGER_SPACING_M), ("ring", -2 * FINGER_SPACING_M)):
        joints = [
            (f"{finger}_{suffix}", sub(add(o, (0.0, lateral, 0.0)), PALM_ORIGIN_IN_LEAP), axis)
            for suffix, o, axis in INDEX_CHAIN
        ]
        chains.append((finger, joints, FINGER_MIDLINE_FROM_DIP, (1.0, 0.0, 0.0)))
    thumb = [(f"thumb_{s}", sub(o, PALM_ORIGIN_IN_LEAP), axis) for s, o, axis in THUMB_CHAIN]
    chains.append(("thumb", thumb, THUMB_MIDLINE_FROM_IP, (0.0, 1.0, 0.0)))
    return chains


def limits_of(joint_name):
    if joint_name.startswith("thumb"):
        return LIMITS_RAD[joint_name]
    return LIMITS_RAD[joint_name.split("_", 1)[1]]


def sensor_frame_rpy(distal):
    """Sensor (and dome) frame: z along the dome axis (outwards), x towards the palmar side of
    the phalanx (the side it flexes to; assumed: how the sensor is turned about its axis on
    the real hand is to be checked), y = z cross x. As rpy relative to the distal link, whose
    axes are the palm's at q = 0."""
    if distal == (1.0, 0.0, 0.0):
        return (0.0, HALF_PI, 0.0)  # fingers: z = +x_palm, x = -z_palm, y = +y_palm
    return (-HALF_PI, 0.0, 0.0)  # thumb: z = +y_palm, x = +x_palm, y = -z_palm


# Order of the joint elements in the file: that of pptac_devices::JOINTS (bus order). For the
# fingers it differs from the chain order (MCP flexion is the joint mounted on the palm).
FILE_ORDER = {"finger": ("mcp2", "mcp", "pip", "dip"), "thumb": ("cmc", "cmc2", "mcp", "ip")}


def hand_body():
    """Links and joints of the hand, root `palm`; joints in pptac_devices::JOINTS order."""
    out = []
    base_x = PALM_BASE_X_IN_LEAP - PALM_ORIGIN_IN_LEAP[0]
    palm_box = (f'<box size="{fmt(PALM_SIZE_M)}"/>', (base_x + PALM_SIZE_M[0] / 2, 0.0, 0.0), (0, 0, 0), "palm_grey")
    out.append(link("palm", [palm_box]))
    for finger, joints, midline, distal in finger_chains():
        parent = "palm"
        parent_origin = (0.0, 0.0, 0.0)
        child_links = [f"{name}_link" for name, _, _ in joints]
        joint_xml = {}
        for i, (name, joint_origin, axis) in enumerate(joints):
            lower, upper = limits_of(name)
            joint_xml[name] = (
                revolute_joint(
                    name, parent, child_links[i], sub(joint_origin, parent_origin), (0, 0, 0), axis,
                    lower, upper, EFFORT_NM, VELOCITY_RAD_S,
                )
            )
            # A phalanx: from this joint to the next one (or to the sensor on the distal link).
            if i + 1 < len(joints):
                end = sub(joints[i + 1][1], joint_origin)
            else:
                end = add(midline, scale(distal, DOME_CENTRE_FROM_LAST_JOINT_M - SENSOR_TO_DOME_CENTRE_M))
            shapes = [segment((0.0, 0.0, 0.0), end, PHALANX_RADIUS_M, "servo_black")] if norm(end) > 1e-6 else []
            out.append(link(child_links[i], shapes))
            parent, parent_origin = child_links[i], joint_origin
        order = FILE_ORDER["thumb" if finger == "thumb" else "finger"]
        out.extend(joint_xml[f"{finger}_{suffix}"] for suffix in order)
        dome_centre = add(midline, scale(distal, DOME_CENTRE_FROM_LAST_JOINT_M))
        sensor_origin = add(dome_centre, scale(distal, -SENSOR_TO_DOME_CENTRE_M))
        sensor = f"{finger}_sensor"
        out.append(fixed_joint(f"{finger}_sensor_joint", parent, sensor, sensor_origin, sensor_frame_rpy(distal)))
        out.append(link(sensor))
        out.append(fixed_joint(f"{finger}_dome_joint", sensor, f"{finger}_dome", (0, 0, SENSOR_TO_DOME_CENTRE_M)))
        # The half-sphere sits on +z of the dome frame; a whole sphere of the dome's radius is
        # the primitive for visual and collision (the kinematics reads the radius from it).
        dome = (f'<sphere radius="{DOME_RADIUS_M:g}"/>', (0, 0, 0), (0, 0, 0), "elastomer_white")
        out.append(link(f"{finger}_dome", [dome]))
        # Camera frame: OpenCV optical axes (z forward, y = image down = sensor +x).
        out.append(
            fixed_joint(f"{finger}_camera_joint", sensor, f"{finger}_camera", (0, 0, SENSOR_TO_CAMERA_M), (0, 0, -HALF_PI))
        )
        out.append(link(f"{finger}_camera"))
    return "".join(out)


MATERIALS = """  <material name="palm_grey"><color rgba="0.6 0.6 0.6 1"/></material>
  <material name="servo_black"><color rgba="0.15 0.15 0.15 1"/></material>
  <material name="elastomer_white"><color rgba="0.95 0.95 0.9 1"/></material>
  <material name="franka_white"><color rgba="0.9 0.9 0.9 1"/></material>
"""

HEADER = "<?xml version=\"1.0\"?>\n<!-- Generated by urdf/generate_urdf.py; do not edit. Sources: docs/kinematics.md -->\n"


def hand_urdf():
    return f'{HEADER}<robot name="pptac_hand">\n{MATERIALS}{hand_body()}</robot>\n'


def fr3_body():
    out = [link("fr3_link0", [segment((0, 0, 0), (0, 0, 0.14), 0.06, "franka_white")])]
    parent = "fr3_link0"
    for i, ((a, d, alpha), (lower, upper, velocity, effort)) in enumerate(zip(FR3_DH, FR3_LIMITS), start=1):
        # Craig DH: RotX(alpha) TransX(a) RotZ(theta) TransZ(d) == URDF origin
        # Trans(a, -sin(alpha) d, cos(alpha) d) with rpy (alpha, 0, 0), then the z joint axis.
        xyz = (a, -math.sin(alpha) * d, math.cos(alpha) * d)
        child = f"fr3_link{i}"
        out.append(revolute_joint(f"fr3_joint{i}", parent, child, xyz, (alpha, 0, 0), (0, 0, 1), lower, upper, effort, velocity))
        out.append(link(child, [segment((0, 0, -0.05), (0, 0, 0.05), 0.05, "franka_white")]))
        parent = child
    out.append(fixed_joint("fr3_flange_joint", parent, "fr3_flange", (0, 0, FR3_FLANGE_D_M)))
    out.append(link("fr3_flange"))
    plate = (f'<cylinder radius="0.0315" length="{MOUNT_THICKNESS_M:g}"/>', (0, 0, MOUNT_THICKNESS_M / 2), (0, 0, 0), "palm_grey")
    out.append(fixed_joint("hand_mount_joint", "fr3_flange", "hand_mount", (0, 0, 0)))
    out.append(link("hand_mount", [plate]))
    # palm x along the flange z; the palm's base face centre sits on the plate's outer face.
    base_x = PALM_BASE_X_IN_LEAP - PALM_ORIGIN_IN_LEAP[0]
    out.append(fixed_joint("palm_joint", "hand_mount", "palm", (0, 0, MOUNT_THICKNESS_M - base_x), (0, -HALF_PI, 0)))
    return "".join(out)


def fr3_urdf():
    return f'{HEADER}<robot name="fr3_pptac">\n{MATERIALS}{fr3_body()}{hand_body()}</robot>\n'


def main():
    # Optional argument: the folder to write to (the tests regenerate into a temporary one).
    out_dir = sys.argv[1] if len(sys.argv) > 1 else os.path.dirname(os.path.abspath(__file__))
    for name, text in (("pptac_hand.urdf", hand_urdf()), ("fr3_pptac.urdf", fr3_urdf())):
        with open(os.path.join(out_dir, name), "w", encoding="utf-8") as f:
            f.write(text)


if __name__ == "__main__":
    main()
