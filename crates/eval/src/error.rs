//! The error type of the evaluation crate.

use std::path::PathBuf;

/// Everything that can go wrong while evaluating trajectories.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// Reading a trajectory or times file failed (the inner error names file and line).
    #[error(transparent)]
    Dataset(#[from] ssp_datasets::DatasetError),
    /// An alignment or other geometric computation failed.
    /// (Not a `#[source]`, so that error chains do not print the message twice.)
    #[error("alignment failed: {0}")]
    Geometry(ssp_geometry::GeometryError),
    /// The two trajectories cannot be compared pose by pose.
    #[error("trajectories do not correspond: {0}")]
    Mismatch(String),
    /// The input is too short or otherwise unusable for the requested metric.
    #[error("invalid input: {0}")]
    Invalid(String),
    /// A computed value is not finite (NaN/inf in the input that escaped validation).
    #[error("non-finite {what} at index {index}")]
    NonFinite {
        /// What was being computed.
        what: &'static str,
        /// Index of the offending element.
        index: usize,
    },
    /// An error while evaluating one trajectory file of a set (names the file).
    #[error("{}: {inner}", path.display())]
    InFile {
        /// The trajectory file.
        path: PathBuf,
        /// What went wrong with it.
        inner: Box<EvalError>,
    },
    /// An HPatches evaluation step failed on a file (image, extractor or OpenCV error).
    #[error("{}: {message}", path.display())]
    Hpatches {
        /// The image or sequence involved.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// Writing a plot failed.
    #[error("plot {}: {message}", path.display())]
    Plot {
        /// The output file.
        path: PathBuf,
        /// The backend's message.
        message: String,
    },
}

impl From<ssp_geometry::GeometryError> for EvalError {
    fn from(e: ssp_geometry::GeometryError) -> Self {
        Self::Geometry(e)
    }
}

/// Result alias of the evaluation crate.
pub type Result<T> = std::result::Result<T, EvalError>;
