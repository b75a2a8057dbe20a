//! The crate's error type: every failure names the file, line, tensor or value it is about.

use std::path::PathBuf;

/// Errors of `ssp-train`.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// An I/O error on `path`.
    #[error("{path}: {err}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error (in the message, not a `source`: `{:#}` would print it twice).
        err: std::io::Error,
    },
    /// An image could not be decoded or encoded.
    #[error("{path}: image error: {reason}")]
    Image {
        /// The file.
        path: PathBuf,
        /// What the codec said.
        reason: String,
    },
    /// A recipe (TOML) could not be parsed or holds an invalid value.
    #[error("{path}: {reason}")]
    Recipe {
        /// The recipe file.
        path: PathBuf,
        /// What is wrong (with line/column when the parser gives it).
        reason: String,
    },
    /// A configuration value out of range or unknown.
    #[error("invalid {name} = `{value}`: {reason}")]
    InvalidConfig {
        /// Parameter name.
        name: &'static str,
        /// Its value as text.
        value: String,
        /// Why it is invalid.
        reason: String,
    },
    /// A label map whose size differs from its image.
    #[error("{path}: label map is {label_w}x{label_h} but its image is {image_w}x{image_h}")]
    LabelSize {
        /// The label file.
        path: PathBuf,
        /// Label map width.
        label_w: usize,
        /// Label map height.
        label_h: usize,
        /// Image width.
        image_w: usize,
        /// Image height.
        image_h: usize,
    },
    /// A malformed line of a keypoint label file.
    #[error("{path}:{line}: cannot parse `{text}`: {reason}")]
    LabelFile {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// The offending text.
        text: String,
        /// Why.
        reason: String,
    },
    /// A malformed or inconsistent checkpoint.
    #[error("{path}: bad checkpoint: {reason}")]
    Checkpoint {
        /// The checkpoint file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// Tensor shapes that do not fit together.
    #[error("shape mismatch in {what}: {reason}")]
    Shape {
        /// Which computation.
        what: &'static str,
        /// The shapes involved.
        reason: String,
    },
    /// A data set with nothing usable in it.
    #[error("{path}: no usable images ({skipped} skipped as unreadable)")]
    EmptyDataset {
        /// The folder.
        path: PathBuf,
        /// How many files were skipped.
        skipped: usize,
    },
    /// A degenerate geometric configuration.
    #[error("geometry: {0}")]
    Geometry(String),
    /// An error of the feature crate (networks, weights).
    #[error(transparent)]
    Features(#[from] ssp_features::FeatureError),
    /// An error reported by libtorch.
    #[error("libtorch: {0}")]
    Torch(tch::TchError),
}

/// The crate's `Result` alias.
pub type Result<T> = std::result::Result<T, TrainError>;

/// Wraps an I/O error with its path.
pub(crate) fn io_err(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> TrainError {
    let path = path.into();
    move |err| TrainError::Io { path, err }
}

// `From` by hand rather than `#[from]`, which would also make the inner error the `source`:
// the message already prints it, and a chain printer (anyhow's `{:#}`) printed it twice.
impl From<tch::TchError> for TrainError {
    fn from(e: tch::TchError) -> Self {
        Self::Torch(e)
    }
}
