//! The replay camera on PNGs the test writes, and on the real R-Tac captures when
//! `PPTAC_RTAC_DATASET` names their folder.

// Test code: a failed unwrap is a failed test.
#![allow(clippy::unwrap_used)]

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use pptac_devices::{Finger, LabClock, LabTime, TactileCamera};
use pptac_v4l2::png_folder::load_grey_png;
use pptac_v4l2::{PngFolderCamera, PngFolderConfig, V4l2Error};

fn temp_folder(test: &str) -> PathBuf {
    let folder = std::env::temp_dir().join(format!("pptac-v4l2-png-{test}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&folder);
    std::fs::create_dir_all(&folder).unwrap();
    folder
}

/// Frame `n`: grey level `10 n + column` (small frames keep the test fast).
fn write_frames(folder: &Path, count: u32, width: u32, height: u32) {
    for n in 0..count {
        image::GrayImage::from_fn(width, height, |u, _| image::Luma([(10 * n + u) as u8]))
            .save(folder.join(format!("frame_{n:03}.png")))
            .unwrap();
    }
}

fn config(folder: &Path, fps: u32, looping: bool) -> PngFolderConfig {
    PngFolderConfig {
        fps,
        looping,
        width: 16,
        height: 12,
        ..PngFolderConfig::for_folder(folder)
    }
}

#[test]
fn frames_replay_in_name_order_at_the_rate_on_the_lab_clock() {
    let folder = temp_folder("rate");
    write_frames(&folder, 3, 16, 12);
    std::fs::write(folder.join("notes.txt"), "not a frame").unwrap();
    let clock = Arc::new(LabClock::stepped());
    clock.advance(1_000);
    let mut camera =
        PngFolderCamera::open(Finger::Ring, &config(&folder, 10, true), clock.clone()).unwrap();
    assert_eq!(camera.files().len(), 3);
    assert_eq!(camera.info().backend, "replay");

    let first = camera.latest_frame().unwrap().unwrap();
    assert_eq!((first.sequence, first.captured_at), (0, LabTime(1_000)));
    assert_eq!((first.width, first.height), (16, 12));
    assert_eq!(&first.pixels[..3], &[0, 1, 2]);
    assert!(
        camera.latest_frame().unwrap().is_none(),
        "frame 0 is handed out once"
    );

    clock.advance(100_000_000);
    let second = camera.latest_frame().unwrap().unwrap();
    assert_eq!(second.sequence, 1);
    assert_eq!(second.captured_at, LabTime(100_001_000));
    assert_eq!(second.pixels[0], 10);

    // A slow reader gets the newest due frame; looping wraps to the first file.
    clock.advance(250_000_000);
    let looped = camera.latest_frame().unwrap().unwrap();
    assert_eq!(looped.sequence, 3);
    assert_eq!(looped.pixels[0], 0);
    assert!(!camera.finished());
    std::fs::remove_dir_all(folder).unwrap();
}

#[test]
fn a_replay_without_looping_ends_after_the_last_file() {
    let folder = temp_folder("once");
    write_frames(&folder, 2, 16, 12);
    let clock = Arc::new(LabClock::stepped());
    let mut camera =
        PngFolderCamera::open(Finger::Thumb, &config(&folder, 50, false), clock.clone()).unwrap();
    assert_eq!(camera.latest_frame().unwrap().unwrap().sequence, 0);
    clock.advance(20_000_000);
    assert_eq!(camera.latest_frame().unwrap().unwrap().pixels[0], 10);
    clock.advance(20_000_000);
    assert!(camera.latest_frame().unwrap().is_none());
    assert!(camera.finished());
    std::fs::remove_dir_all(folder).unwrap();
}

fn open_error(folder: &Path) -> String {
    let error = PngFolderCamera::open(
        Finger::Index,
        &config(folder, 30, true),
        Arc::new(LabClock::wall()),
    )
    .unwrap_err();
    assert!(matches!(error, V4l2Error::Replay { .. }));
    error.to_string()
}

#[test]
fn wrong_size_colour_and_16_bit_files_are_refused_by_name() {
    let folder = temp_folder("refuse");
    write_frames(&folder, 2, 16, 12);
    image::GrayImage::new(17, 12)
        .save(folder.join("frame_005.png"))
        .unwrap();
    let text = open_error(&folder);
    assert!(
        text.contains("frame_005.png") && text.contains("17x12"),
        "{text}"
    );

    std::fs::remove_file(folder.join("frame_005.png")).unwrap();
    let mut rgb = image::RgbImage::from_pixel(16, 12, image::Rgb([50, 50, 50]));
    rgb.put_pixel(3, 2, image::Rgb([50, 60, 50]));
    rgb.save(folder.join("frame_006.png")).unwrap();
    let text = open_error(&folder);
    assert!(
        text.contains("frame_006.png") && text.contains("colour"),
        "{text}"
    );
    assert!(text.contains("u=3, v=2"), "{text}");

    std::fs::remove_file(folder.join("frame_006.png")).unwrap();
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::new(16, 12)
        .save(folder.join("frame_007.png"))
        .unwrap();
    let text = open_error(&folder);
    assert!(
        text.contains("frame_007.png") && text.contains("16-bit"),
        "{text}"
    );

    std::fs::remove_file(folder.join("frame_007.png")).unwrap();
    // Grey stored as RGB (equal channels), as the published R-Tac captures are, is accepted.
    image::RgbImage::from_pixel(16, 12, image::Rgb([77, 77, 77]))
        .save(folder.join("frame_008.png"))
        .unwrap();
    assert_eq!(
        load_grey_png(&folder.join("frame_008.png"), 16, 12).unwrap(),
        vec![77; 16 * 12]
    );
    std::fs::remove_dir_all(folder).unwrap();
}

#[test]
fn an_empty_folder_is_refused() {
    let folder = temp_folder("empty");
    let text = open_error(&folder);
    assert!(text.contains("no .png"), "{text}");
    std::fs::remove_dir_all(&folder).unwrap();
    let text = open_error(&folder);
    assert!(text.contains("cannot list"), "{text}");
}

#[test]
fn config_has_defaults_and_refuses_unknown_fields() {
    let config: PngFolderConfig = toml::from_str(r#"folder = "rec/thumb""#).unwrap();
    assert_eq!(config, PngFolderConfig::for_folder("rec/thumb"));
    assert_eq!((config.fps, config.looping, config.width), (30, true, 640));
    assert!(toml::from_str::<PngFolderConfig>("folder = \"x\"\nloop = true").is_err());
}

#[test]
fn real_rtac_captures_replay_as_640x480_grey() {
    let Some(folder) = std::env::var_os("PPTAC_RTAC_DATASET") else {
        // Straight to stderr: the harness captures `eprintln!` of passing tests.
        let _ = writeln!(
            std::io::stderr(),
            "\n*** real_rtac_captures_replay_as_640x480_grey DID NOT RUN: set PPTAC_RTAC_DATASET \
             to the rtac-sensor1-calibration folder (e.g. /work/shared/datasets/rtac-sensor1-calibration) ***\n"
        );
        return;
    };
    let folder = PathBuf::from(folder);
    let clock = Arc::new(LabClock::stepped());
    let config = PngFolderConfig {
        fps: 120,
        ..PngFolderConfig::for_folder(&folder)
    };
    let mut camera = PngFolderCamera::open(Finger::Index, &config, clock.clone()).unwrap();
    let count = camera.files().len();
    assert!(count >= 31, "{count} PNGs in {}", folder.display());
    let reference = camera
        .files()
        .iter()
        .position(|file| file.ends_with("ref.png"))
        .unwrap();
    let mut means = Vec::new();
    for n in 0..count {
        let frame = camera.latest_frame().unwrap().unwrap();
        assert_eq!(frame.sequence, n as u64);
        assert_eq!(frame.pixels.len(), 640 * 480);
        means.push(frame.pixels.iter().map(|&p| f64::from(p)).sum::<f64>() / (640.0 * 480.0));
        clock.advance(8_333_334);
    }
    // Real images: neither blank nor saturated, and the pin captures differ from the reference.
    assert!(
        means.iter().all(|mean| (10.0..245.0).contains(mean)),
        "{means:?}"
    );
    let reference_pixels = load_grey_png(&camera.files()[reference], 640, 480).unwrap();
    let first_capture = load_grey_png(&camera.files()[0], 640, 480).unwrap();
    let differing = reference_pixels
        .iter()
        .zip(&first_capture)
        .filter(|(a, b)| a.abs_diff(**b) > 20)
        .count();
    assert!(
        differing > 100,
        "{differing} pixels differ from the reference"
    );
}
