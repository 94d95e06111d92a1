#!/usr/bin/env python3
"""Reference PnP for the calibration tests: OpenCV's solvePnP (SOLVEPNP_ITERATIVE).

Reads JSON on stdin:
  {"object_points": [[x, y, z], ...] (mm), "image_points": [[u, v], ...] (px),
   "camera_matrix": 3x3, "dist_coeffs": [k1, k2, p1, p2, k3]}
Prints JSON: {"rvec": [3] (rad), "tvec": [3] (mm), "rms_px": float,
              "residuals_px": [per-point error norm], "opencv_version": str}
"""
import json
import sys

import cv2
import numpy as np


def main() -> int:
    request = json.load(sys.stdin)
    obj = np.asarray(request["object_points"], dtype=np.float64).reshape(-1, 1, 3)
    img = np.asarray(request["image_points"], dtype=np.float64).reshape(-1, 1, 2)
    k = np.asarray(request["camera_matrix"], dtype=np.float64)
    dist = np.asarray(request["dist_coeffs"], dtype=np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, k, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        print(json.dumps({"error": "solvePnP failed"}))
        return 1
    projected, _ = cv2.projectPoints(obj, rvec, tvec, k, dist)
    errors = np.linalg.norm(projected.reshape(-1, 2) - img.reshape(-1, 2), axis=1)
    print(json.dumps({
        "rvec": rvec.ravel().tolist(),
        "tvec": tvec.ravel().tolist(),
        "rms_px": float(np.sqrt(np.mean(errors ** 2))),
        "residuals_px": errors.tolist(),
        "opencv_version": cv2.__version__,
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())
