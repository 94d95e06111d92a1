//! Synthetic data for tests and benchmarks: R-Tac-like frames (a smooth bright dome on a
//! dark background, a moving contact imprint, sensor noise) and plausible state samples.
//! Deterministic in their arguments, so a test can regenerate what it recorded.

use std::sync::Arc;

use pptac_devices::{Finger, JOINT_COUNT, LabTime, TactileFrame};

use crate::sample::{PoseSample, StateSample};

fn hash(mut x: u64) -> u64 {
    // SplitMix64 finaliser.
    x = x.wrapping_add(0x9e37_79b9_7f4a_7c15);
    x = (x ^ (x >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^ (x >> 31)
}

/// A `width` x `height` grey frame of `sensor`: the lit dome (grey levels ~40 outside,
/// up to ~200 at its apex), a dark contact imprint whose position depends on `sequence`,
/// and noise of +-`noise_levels` grey levels (OV9281 read noise is 1-2 levels).
pub fn dome_frame(
    sensor: Finger,
    sequence: u64,
    captured_at: LabTime,
    width: u32,
    height: u32,
    noise_levels: u8,
) -> TactileFrame {
    let (w, h) = (width as f64, height as f64);
    let (cx, cy) = (w * 0.5, h * 0.5);
    let radius = 0.45 * w.min(h);
    let phase = sequence as f64 * 0.05 + sensor.index() as f64;
    let (px, py) = (
        cx + 0.3 * radius * phase.cos(),
        cy + 0.3 * radius * phase.sin(),
    );
    let imprint_r2 = (0.15 * radius).powi(2);
    let span = 2 * u64::from(noise_levels) + 1;
    let seed = hash(sequence ^ ((sensor.index() as u64) << 56));
    let mut pixels = Vec::with_capacity(width as usize * height as usize);
    for y in 0..height {
        let dy = (y as f64 - cy) / radius;
        let row_seed = hash(seed ^ u64::from(y));
        let mut bits = row_seed;
        for x in 0..width {
            let dx = (x as f64 - cx) / radius;
            let r2 = dx * dx + dy * dy;
            let mut level = 40.0;
            if r2 < 1.0 {
                level += 160.0 * (1.0 - r2).sqrt();
                let (ix, iy) = (x as f64 - px, y as f64 - py);
                let d2 = (ix * ix + iy * iy) / imprint_r2;
                if d2 < 4.0 {
                    level -= 70.0 * (-d2).exp();
                }
            }
            if x % 8 == 0 {
                bits = hash(row_seed ^ u64::from(x));
            }
            let noise = (bits & 0xff) % span;
            bits >>= 8;
            let value = level + noise as f64 - f64::from(noise_levels);
            pixels.push(value.clamp(0.0, 255.0) as u8);
        }
    }
    TactileFrame {
        sensor,
        sequence,
        captured_at,
        width,
        height,
        pixels: Arc::from(pixels),
    }
}

/// A state sample at `tick`: joints on slow sinusoids, a drifting wrist, a slip estimate
/// that is NaN on every 10th tick.
pub fn state_sample(tick: u64, time: LabTime) -> StateSample {
    let t = time.as_secs_f64();
    let mut sample = StateSample::zeroed(time, tick);
    for j in 0..JOINT_COUNT {
        let w = 1.0 + j as f64 * 0.1;
        sample.joint_position_rad[j] = 0.5 * (w * t).sin();
        sample.joint_velocity_rad_s[j] = 0.5 * w * (w * t).cos();
        sample.joint_current_ma[j] = 100.0 + 10.0 * j as f64 + (tick % 7) as f64;
        sample.joint_goal_rad[j] = 0.5 * (w * (t + 0.01)).sin();
    }
    sample.wrist_pose = PoseSample {
        position_m: [0.4 + 0.01 * t.sin(), -0.1, 0.3],
        orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
    };
    sample.wrist_command = PoseSample {
        position_m: [0.4 + 0.01 * (t + 0.01).sin(), -0.1, 0.3],
        orientation_wxyz: [1.0, 0.0, 0.0, 0.0],
    };
    for s in 0..4 {
        sample.d_tac_mm[s] = 0.5 + 0.1 * s as f64 + 0.2 * t.sin();
        sample.force_n[s] = 1.0 + s as f64;
        sample.p_slip[s] = if tick.is_multiple_of(10) {
            f64::NAN
        } else {
            ((tick + s as u64) % 100) as f64 / 100.0
        };
    }
    sample.phase = if tick < 50 { "approach" } else { "pinch" }.to_owned();
    sample
}
