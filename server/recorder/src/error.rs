use std::path::{Path, PathBuf};

use pptac_devices::Finger;

/// Errors of the recorder and the reader.
#[derive(Debug, thiserror::Error)]
pub enum RecorderError {
    /// A file-system operation failed.
    #[error("{path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A parquet file could not be written or read.
    #[error("{path}: parquet: {source}")]
    Parquet {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: parquet::errors::ParquetError,
    },
    /// A JSON file could not be parsed.
    #[error("{path}: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: serde_json::Error,
    },
    /// A frame could not be encoded or decoded.
    #[error("png: {0}")]
    Png(String),
    /// A file holds something other than the documented layout.
    #[error("bad dataset: {0}")]
    Format(String),
    /// `Recorder::start` was given a folder that already holds a recording.
    #[error("{0}: a recording already exists there")]
    AlreadyExists(PathBuf),
    /// Another writer holds the recording.
    #[error("{0}: another writer is recording into it")]
    Locked(PathBuf),
    /// The recording cannot be resumed or closed in its current status.
    #[error("{dir}: recording is {status}, cannot {action}")]
    WrongStatus {
        /// The recording.
        dir: PathBuf,
        /// Its status.
        status: String,
        /// What was asked.
        action: &'static str,
    },
    /// A frame number past the recorded frames.
    #[error("{sensor}: frame {index} requested, {count} recorded")]
    FrameOutOfRange {
        /// The sensor.
        sensor: Finger,
        /// The requested frame number.
        index: u64,
        /// Frames recorded for that sensor.
        count: u64,
    },
    /// A writer thread failed; the recording keeps what it had committed.
    #[error("writer thread for {stream}: {detail}")]
    Writer {
        /// The stream.
        stream: String,
        /// What failed.
        detail: String,
    },
}

impl RecorderError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        RecorderError::Io {
            path: path.to_path_buf(),
            source,
        }
    }
}
