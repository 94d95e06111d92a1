//! Calibrates a folder laid out like the R-Tac dataset and prints the report as JSON.
//!
//! `cargo run -p pptac-calibration --example calibrate_folder -- <folder> [out.json]`
//! (the optional second argument writes the calibration file).

use std::path::PathBuf;

use pptac_calibration::{CalibrateOptions, CalibrationFolder, calibrate};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args_os().skip(1);
    let folder = PathBuf::from(
        args.next()
            .ok_or("usage: calibrate_folder <folder> [out.json]")?,
    );
    let data = CalibrationFolder::load(&folder)?;
    let (report, calibration) = calibrate(
        &data.inputs("sensor", "1970-01-01T00:00:00Z"),
        &CalibrateOptions::default(),
    )?;
    println!("{}", serde_json::to_string_pretty(&report)?);
    if let Some(out) = args.next() {
        calibration.write_atomic(&PathBuf::from(out))?;
    }
    Ok(())
}
