//! The crate's error type.

use std::path::PathBuf;

/// Everything that can go wrong in `vision`.
#[derive(Debug, thiserror::Error)]
pub enum VisionError {
    /// A tensor operation failed (shape mismatch inside a model, unsupported op, ...).
    #[error("tensor operation failed: {0}")]
    Candle(#[from] candle_core::Error),

    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },

    /// A model file is not usable: the message says exactly what is wrong.
    #[error("model file {path}: {problem}")]
    ModelFile {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        problem: ModelFileProblem,
    },

    /// An input tensor or image does not have the size the model was built for.
    #[error(
        "wrong input size: the model expects {expected_h}x{expected_w} images, got {got_h}x{got_w}"
    )]
    WrongInputSize {
        /// Height the model expects.
        expected_h: usize,
        /// Width the model expects.
        expected_w: usize,
        /// Height it was given.
        got_h: usize,
        /// Width it was given.
        got_w: usize,
    },

    /// A configuration value is invalid.
    #[error("invalid configuration: {0}")]
    Config(String),

    /// A sample could not be read from the data source.
    #[error("sample {index}: {source}")]
    Sample {
        /// The sample's index in its source.
        index: usize,
        /// The underlying error.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },

    /// The data source has no samples.
    #[error("{0} set is empty")]
    EmptySet(&'static str),

    /// Drawing a figure failed.
    #[error("plot {path}: {message}")]
    Plot {
        /// The figure being written.
        path: PathBuf,
        /// What plotters reported.
        message: String,
    },

    /// Serialising a report failed.
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),

    /// Training diverged (the loss became NaN or infinite).
    #[error("training diverged at epoch {epoch}, batch {batch}: loss is {loss}")]
    Diverged {
        /// Epoch (0-based).
        epoch: usize,
        /// Batch within the epoch.
        batch: usize,
        /// The non-finite loss.
        loss: f32,
    },
}

/// What is wrong with a model file.
#[derive(Debug, thiserror::Error)]
pub enum ModelFileProblem {
    /// Not a readable safetensors file.
    #[error("not a valid safetensors file: {0}")]
    NotSafetensors(String),
    /// A metadata key is missing.
    #[error("metadata key `{0}` is missing (was this file written by `vision::save`?)")]
    MissingMetadata(&'static str),
    /// A metadata value does not parse.
    #[error("metadata key `{key}` has an invalid value `{value}`: {reason}")]
    BadMetadata {
        /// The key.
        key: &'static str,
        /// Its value.
        value: String,
        /// Why it is invalid.
        reason: String,
    },
    /// The architecture name is not one this build knows.
    #[error("unknown architecture `{0}` (known: compact, vgg16)")]
    UnknownArchitecture(String),
    /// A tensor the architecture needs is not in the file.
    #[error("tensor `{0}` is missing")]
    MissingTensor(String),
    /// A tensor has the wrong shape.
    #[error("tensor `{name}` has shape {found:?}, the architecture needs {expected:?}")]
    WrongShape {
        /// Tensor name.
        name: String,
        /// Shape the architecture needs.
        expected: Vec<usize>,
        /// Shape in the file.
        found: Vec<usize>,
    },
    /// A tensor in the file is not used by the architecture.
    #[error("tensor `{0}` is not part of the architecture (wrong architecture or config?)")]
    UnexpectedTensor(String),
    /// A file to average with others is of another model.
    #[error("cannot be averaged with {first}: its {what} differs")]
    NotAveragable {
        /// The first file of the average.
        first: PathBuf,
        /// What differs: `"architecture"` (with its config) or `"normalisation"`.
        what: &'static str,
    },
    /// The input size in the metadata does not fit the tensors.
    #[error("input size {h}x{w} in the metadata does not fit the weights: {reason}")]
    WrongInputSize {
        /// Height from the metadata.
        h: usize,
        /// Width from the metadata.
        w: usize,
        /// What does not fit.
        reason: String,
    },
}

/// Result alias.
pub type Result<T> = std::result::Result<T, VisionError>;

impl VisionError {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }
    pub(crate) fn model_file(path: impl Into<PathBuf>, problem: ModelFileProblem) -> Self {
        Self::ModelFile {
            path: path.into(),
            problem,
        }
    }
}
