//! Errors that name the file (and the line).

use crate::*; // the crate's imports and shared types

/// What went wrong reading or writing a dataset; every variant names the file (and the line).
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file or folder could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
    /// `dataset.toml` is not valid.
    #[error("{}: {source}", path.display())]
    Info {
        /// The file.
        path: PathBuf,
        /// The cause.
        #[source]
        source: toml::de::Error,
    },
    /// `dataset.toml` has another format version, or is inconsistent.
    #[error("{}: {message}", path.display())]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A bad row (or header) in `poses.csv`.
    #[error("{}:{line}: {message}", path.display())]
    Row {
        /// The `poses.csv`.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        message: String,
    },
    /// A row names an image that does not exist.
    #[error("{}:{line}: image {} does not exist", path.display(), image.display())]
    MissingImage {
        /// The `poses.csv`.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The image.
        image: PathBuf,
    },
    /// An image is not the size `dataset.toml` declares.
    #[error("{}:{line}: image {} is {}x{}, expected {}x{} (dataset.toml)", path.display(), image.display(), found.0, found.1, expected.0, expected.1)]
    ImageSize {
        /// The `poses.csv`.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The image.
        image: PathBuf,
        /// Declared size.
        expected: (u32, u32),
        /// Actual size.
        found: (u32, u32),
    },
    /// An image cannot be decoded (or encoded).
    #[error("{}: {source}", image.display())]
    Image {
        /// The image.
        image: PathBuf,
        /// The cause.
        #[source]
        source: image::ImageError,
    },
}

pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    }
}
