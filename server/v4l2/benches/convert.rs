//! Cost of turning one 640x480 capture into grey, per pixel format (prints figures).

use std::time::Instant;

use pptac_v4l2::PixelFormat;
use pptac_v4l2::convert::to_grey;

const WIDTH: u32 = 640;
const HEIGHT: u32 = 480;

fn time_per_frame_us(format: PixelFormat, data: &[u8], stride: usize, frames: u32) -> f64 {
    let started = Instant::now();
    let mut checksum = 0u64;
    for _ in 0..frames {
        let grey = to_grey(format, data, WIDTH, HEIGHT, stride).expect("conversion");
        checksum += u64::from(grey[grey.len() / 2]);
    }
    let per_frame = started.elapsed().as_secs_f64() * 1e6 / f64::from(frames);
    std::hint::black_box(checksum);
    per_frame
}

fn main() {
    // A real R-Tac frame when PPTAC_RTAC_DATASET names the calibration folder, else a
    // synthetic one (smooth shading with pixel noise, harder for JPEG than a real frame).
    let real = std::env::var_os("PPTAC_RTAC_DATASET").and_then(|folder| {
        pptac_v4l2::png_folder::load_grey_png(
            &std::path::Path::new(&folder).join("ref.png"),
            WIDTH,
            HEIGHT,
        )
        .ok()
    });
    println!(
        "test image: {}",
        if real.is_some() {
            "real R-Tac ref.png"
        } else {
            "synthetic (set PPTAC_RTAC_DATASET for a real frame)"
        }
    );
    let grey = match real {
        Some(pixels) => image::GrayImage::from_raw(WIDTH, HEIGHT, pixels).expect("size"),
        None => image::GrayImage::from_fn(WIDTH, HEIGHT, |u, v| {
            image::Luma([((u / 3 + v / 2) % 200 + (u * v) % 7 * 5) as u8])
        }),
    };
    let yuyv: Vec<u8> = grey.as_raw().iter().flat_map(|&y| [y, 128]).collect();
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 85)
        .encode_image(&grey)
        .expect("encode");
    let rgb = image::DynamicImage::ImageLuma8(grey.clone()).into_rgb8();
    let mut colour_jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut colour_jpeg, 85)
        .encode_image(&rgb)
        .expect("encode");

    println!("640x480 capture -> 8-bit grey, per frame (budget at 120 Hz: 8333 us)");
    let rows = [
        (
            "GREY copy",
            PixelFormat::Grey,
            grey.as_raw().as_slice(),
            640,
            2000,
        ),
        (
            "YUYV Y pick",
            PixelFormat::Yuyv,
            yuyv.as_slice(),
            1280,
            1000,
        ),
        (
            "MJPEG grey decode",
            PixelFormat::Mjpeg,
            jpeg.as_slice(),
            0,
            100,
        ),
        (
            "MJPEG colour decode",
            PixelFormat::Mjpeg,
            colour_jpeg.as_slice(),
            0,
            100,
        ),
    ];
    for (name, format, data, stride, frames) in rows {
        let us = time_per_frame_us(format, data, stride, frames);
        println!(
            "{name:>20}: {us:8.1} us  ({:.1} % of one core at 120 Hz)",
            us / 8333.0 * 100.0
        );
    }
}
