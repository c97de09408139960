//! Errors of the perception crate.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum PerceptionError {
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a readable safetensors file: {reason}")]
    WeightsFormat { path: PathBuf, reason: String },
    #[error("{path}: tensor `{tensor}` is missing (the file holds weights of a different model or profile)")]
    WeightsMissing { path: PathBuf, tensor: String },
    #[error("{path}: tensor `{tensor}` has shape {found:?}, the model expects {expected:?} (wrong profile?)")]
    WeightsShape {
        path: PathBuf,
        tensor: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    #[error("{path}: weights are for {field} `{found}`, not `{expected}`")]
    WeightsMismatch {
        path: PathBuf,
        field: &'static str,
        expected: String,
        found: String,
    },
    #[error("{path}: {reason}")]
    Dataset { path: PathBuf, reason: String },
    #[error("{0}")]
    Config(String),
    #[error("{path}: {reason}")]
    Recipe { path: PathBuf, reason: String },
}

pub type Result<T> = std::result::Result<T, PerceptionError>;

/// Attaches a path to an I/O error.
pub fn io_at(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> PerceptionError + '_ {
    move |source| PerceptionError::Io {
        path: path.to_path_buf(),
        source,
    }
}
