//! Per-frame reconstruction speed for four sensors (prints ms/frame and fps).
//!
//! `cargo bench -p pptac-calibration --bench reconstruct`; with `PPTAC_RTAC_DATASET` set, the
//! real sensor-1 reference and its 30 jig captures are the frames (calibrated with the
//! default camera model, refraction), otherwise rendered ball presses with noise on a
//! synthetic reference. Each with the plain table and with the heaviest per-frame path
//! (brightness scaling and the blur correction for 2 px), each with the deformed surface (the
//! live maps) and with depth only (the experiment runner).

use std::hint::black_box;
use std::path::PathBuf;
use std::time::Instant;

use nalgebra::{Point3, Vector3};
use pptac_calibration::depth_table::{ball_indentation_mm, blur_correction_gain};
use pptac_calibration::{
    AnalyticDome, BrightnessScaling, CalibrateOptions, CalibrationFolder, CameraIntrinsics,
    DepthTable, DomeSurface, Reconstructor, SurfaceProjection, TriangleMesh, calibrate,
    rtac_nominal_camera_from_sensor,
};

const SENSORS: usize = 4;

fn rtac_intrinsics() -> CameraIntrinsics {
    serde_json::from_str(
        r#"{"width": 640, "height": 480,
        "camera_matrix": [[299.97, 0.0, 325.24], [0.0, 299.82, 264.90], [0.0, 0.0, 1.0]],
        "dist_coeffs": [-0.2597, 0.0870, -1.5e-05, -2.3e-04, -0.01535]}"#,
    )
    .expect("built-in intrinsics")
}

/// Small deterministic noise in [-3, 3] grey levels.
fn noise(state: &mut u64) -> f32 {
    *state = state
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    ((*state >> 33) % 7) as f32 - 3.0
}

fn synthetic_frames(projection: &SurfaceProjection) -> (Vec<u8>, Vec<Vec<u8>>) {
    let mut state = 1u64;
    let reference: Vec<u8> = (0..projection.depth_mm.len())
        .map(|_| (150.0 + noise(&mut state)) as u8)
        .collect();
    let frames = (0..30)
        .map(|k| {
            let azimuth = k as f64 * 0.7;
            let polar = 0.1 + 0.03 * k as f64;
            let normal = Vector3::new(
                polar.sin() * azimuth.cos(),
                polar.sin() * azimuth.sin(),
                polar.cos(),
            );
            let contact = Point3::new(0.0, 0.0, 6.0) + normal * 15.1;
            let centre = contact + normal * (4.0 - 0.8);
            let depth = ball_indentation_mm(projection, &centre, 4.0);
            reference
                .iter()
                .zip(&depth)
                .map(|(r, d)| {
                    (f32::from(*r) - d * 120.0 + noise(&mut state)).clamp(0.0, 255.0) as u8
                })
                .collect()
        })
        .collect();
    (reference, frames)
}

/// Which outputs a timing reconstructs.
#[derive(Clone, Copy)]
enum Outputs {
    /// Depth, deformed points and normals (the live lab's maps).
    Surface,
    /// Depth and the summary only (the experiment runner).
    DepthOnly,
}

/// Times `reconstruct_into` for four sensors on `frames` and on the reference; prints
/// ms/frame.
fn time_frames(
    label: &str,
    outputs: Outputs,
    reconstructor: &Reconstructor,
    reference: &[u8],
    frames: &[Vec<u8>],
) {
    let sensors: Vec<Reconstructor> = (0..SENSORS).map(|_| reconstructor.clone()).collect();
    let mut buffers: Vec<_> = sensors
        .iter()
        .map(|s| match outputs {
            Outputs::Surface => s.new_buffers(),
            Outputs::DepthOnly => s.new_depth_buffers(),
        })
        .collect();
    let mut contact = 0usize;
    // Warm-up, then timed rounds; one round = one frame for each of the four sensors.
    for round in 0..30 {
        for (sensor, out) in sensors.iter().zip(&mut buffers) {
            let summary = sensor
                .reconstruct_into(&frames[round % frames.len()], out)
                .expect("frame");
            contact += summary.contact_pixels;
        }
    }
    let rounds = 600;
    let start = Instant::now();
    let mut depth_sum = 0.0_f32;
    for round in 0..rounds {
        for (k, (sensor, out)) in sensors.iter().zip(&mut buffers).enumerate() {
            let frame = &frames[(round + 7 * k) % frames.len()];
            let summary = sensor
                .reconstruct_into(black_box(frame), out)
                .expect("frame");
            depth_sum += summary.deformation_depth_mm;
        }
    }
    let elapsed = start.elapsed().as_secs_f64();
    black_box(depth_sum);
    let per_frame_ms = elapsed * 1e3 / (rounds * SENSORS) as f64;
    let per_round_ms = elapsed * 1e3 / rounds as f64;
    // The reference-only frame: the cost floor (scan, no contact).
    let start = Instant::now();
    for _ in 0..rounds {
        for (sensor, out) in sensors.iter().zip(&mut buffers) {
            sensor
                .reconstruct_into(black_box(reference), out)
                .expect("frame");
        }
    }
    let idle_ms = start.elapsed().as_secs_f64() * 1e3 / (rounds * SENSORS) as f64;
    println!(
        "{label}: mean contact {} px/frame; reconstruct_into {per_frame_ms:.3} ms/frame ({:.0} fps \
         per sensor, one core), {per_round_ms:.3} ms per set of 4 frames; no-contact frame \
         {idle_ms:.3} ms",
        contact / (30 * SENSORS),
        1e3 / per_frame_ms
    );
}

/// The depth table with the per-frame work a ball-press calibration can add: brightness
/// scaling and the correction for a 2 px camera blur.
fn with_scaling_and_blur_correction(table: &DepthTable) -> DepthTable {
    DepthTable {
        brightness: BrightnessScaling {
            exponent: 1.0,
            reference_level: 160.0,
        },
        blur_correction: blur_correction_gain(2.0),
        ..table.clone()
    }
}

fn main() {
    let dataset = std::env::var_os("PPTAC_RTAC_DATASET").map(PathBuf::from);
    let dome = DomeSurface::Analytic(AnalyticDome::rtac_default());
    let (projection, region, table, reference, frames, source) = match &dataset {
        Some(dir) => {
            let folder = CalibrationFolder::load(dir).expect("dataset loads");
            let start = Instant::now();
            let (_, calibration) = calibrate(
                &folder.inputs("sensor1", "2025-01-01T00:00:00Z"),
                &CalibrateOptions::default(),
            )
            .expect("calibration");
            println!(
                "calibrate (30 captures, PnP with the index of refraction fitted): {:.1} ms",
                start.elapsed().as_secs_f64() * 1e3
            );
            let mesh = TriangleMesh::load_elastomer_obj(&dir.join("dome_surface.obj"), 6.0, 15.1)
                .expect("mesh");
            let start = Instant::now();
            let from_mesh = SurfaceProjection::compute_with_model(
                &folder.intrinsics,
                &calibration.camera_model,
                &calibration.camera_from_sensor(),
                &DomeSurface::Mesh(mesh),
            );
            println!(
                "SurfaceProjection::compute_with_model, real mesh, refraction ({} px see the \
                 dome): {:.1} ms",
                from_mesh.mask_pixel_count(),
                start.elapsed().as_secs_f64() * 1e3
            );
            let start = Instant::now();
            let projection = SurfaceProjection::compute_with_model(
                &folder.intrinsics,
                &calibration.camera_model,
                &calibration.camera_from_sensor(),
                &dome,
            );
            println!(
                "SurfaceProjection::compute_with_model, analytic dome, refraction: {:.1} ms",
                start.elapsed().as_secs_f64() * 1e3
            );
            let frames = folder
                .captures
                .iter()
                .map(|(_, i)| i.as_raw().clone())
                .collect();
            (
                projection,
                Some(calibration.dome_region),
                calibration.depth_table,
                folder.reference.as_raw().clone(),
                frames,
                "real sensor-1 captures",
            )
        }
        None => {
            let intrinsics = rtac_intrinsics();
            let start = Instant::now();
            let projection =
                SurfaceProjection::compute(&intrinsics, &rtac_nominal_camera_from_sensor(), &dome);
            println!(
                "SurfaceProjection::compute, analytic dome: {:.1} ms",
                start.elapsed().as_secs_f64() * 1e3
            );
            let (reference, frames) = synthetic_frames(&projection);
            (
                projection,
                None,
                DepthTable::default_rtac(),
                reference,
                frames,
                "synthetic ball presses (set PPTAC_RTAC_DATASET for real captures)",
            )
        }
    };
    println!("frames: {source}");
    for (label, table) in [
        ("plain table", table.clone()),
        (
            "brightness-scaled table, 2 px blur correction",
            with_scaling_and_blur_correction(&table),
        ),
    ] {
        let start = Instant::now();
        let reconstructor =
            Reconstructor::from_projection(&projection, region, &table, 1.0, &reference)
                .expect("reconstructor");
        println!(
            "Reconstructor::from_projection ({label}): {:.1} ms",
            start.elapsed().as_secs_f64() * 1e3
        );
        time_frames(label, Outputs::Surface, &reconstructor, &reference, &frames);
        time_frames(
            &format!("{label}, depth only"),
            Outputs::DepthOnly,
            &reconstructor,
            &reference,
            &frames,
        );
    }
}
