//! Typed errors of the simulator library.

use std::path::PathBuf;

/// Everything the library can refuse or fail at.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error("invalid {what}: expected {expected}, found {found:?}")]
    Parse {
        what: &'static str,
        expected: &'static str,
        found: String,
    },
    #[error("invalid configuration: {field} = {value} ({reason})")]
    Config {
        field: &'static str,
        value: String,
        reason: &'static str,
    },
    #[error(
        "output buffer has {found} bytes, the {width}x{height} {layout:?} frame needs {expected}"
    )]
    Buffer {
        width: u32,
        height: u32,
        layout: crate::camera::PixelLayout,
        expected: usize,
        found: usize,
    },
    // The cause is part of the message (not a `source`), so chains do not print it twice.
    #[error("{path}: {err}")]
    Io { path: PathBuf, err: std::io::Error },
    #[error("{path}: {message}")]
    Dataset { path: PathBuf, message: String },
    #[error("{path}: {err}")]
    Image {
        path: PathBuf,
        err: image::ImageError,
    },
    #[error("{path}: {err}")]
    Json {
        path: PathBuf,
        err: serde_json::Error,
    },
}

impl SimError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        SimError::Io {
            path: path.into(),
            err: source,
        }
    }
    pub(crate) fn dataset(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        SimError::Dataset {
            path: path.into(),
            message: message.into(),
        }
    }
}
