//! The error type of the datasets crate.

use std::path::PathBuf;

/// Everything that can go wrong while reading or writing a dataset.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file or folder could not be read or written.
    #[error("{path}: {err}")]
    Io {
        /// The path involved.
        path: PathBuf,
        /// The OS error (in the message, not a `source`: `{:#}` would print it twice).
        err: std::io::Error,
    },
    /// A line of a text file could not be parsed.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What was wrong.
        message: String,
    },
    /// A file or folder is structurally invalid (missing parts, counts that disagree...).
    #[error("{path}: {message}")]
    Invalid {
        /// The file or folder.
        path: PathBuf,
        /// What was wrong.
        message: String,
    },
    /// An image could not be decoded or encoded.
    #[error("{path}: image error: {message}")]
    Image {
        /// The image file.
        path: PathBuf,
        /// The decoder's message.
        message: String,
    },
    /// A geometric computation failed.
    #[error(transparent)]
    Geometry(#[from] ssp_geometry::GeometryError),
}

impl DatasetError {
    /// Shorthand for an [`DatasetError::Io`] error.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            err: source,
        }
    }

    /// Shorthand for a [`DatasetError::Parse`] error.
    pub fn parse(path: impl Into<PathBuf>, line: usize, message: impl Into<String>) -> Self {
        Self::Parse {
            path: path.into(),
            line,
            message: message.into(),
        }
    }

    /// Shorthand for an [`DatasetError::Invalid`] error.
    pub fn invalid(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        Self::Invalid {
            path: path.into(),
            message: message.into(),
        }
    }
}

/// Result alias of the datasets crate.
pub type Result<T> = std::result::Result<T, DatasetError>;
