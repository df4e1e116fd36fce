//! Errors of the training primitives. Local to `train` for now; to be unified
//! with the crate's error type (`src/error.rs`, another branch).

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{}: not a valid safetensors file: {source}", path.display())]
    Safetensors {
        path: PathBuf,
        source: safetensors::SafeTensorError,
    },
    /// The file parsed but holds the wrong thing (missing tensor, wrong shape, ...).
    #[error("{}: {msg}", path.display())]
    Format { path: PathBuf, msg: String },
    /// A configuration value is out of range; names the field.
    #[error("invalid config `{field}`: {msg}")]
    Config { field: String, msg: String },
    /// In-memory state does not match what is being restored into it.
    #[error("{0}")]
    Mismatch(String),
}

pub type Result<T, E = TrainError> = std::result::Result<T, E>;
