//! The crate's error type.
//!
//! Every failure names what it was about: the file, the tensor, both shapes, the value that was
//! out of range. Nothing in this crate panics on bad input.

use std::path::PathBuf;

/// Errors of `ssp-features`.
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    /// An I/O error while reading or writing `path`.
    #[error("{path}: {err}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        err: std::io::Error,
    },
    /// An image file could not be decoded.
    #[error("{path}: cannot decode image: {reason}")]
    ImageDecode {
        /// The file.
        path: PathBuf,
        /// What the decoder said.
        reason: String,
    },
    /// An image is too small (or empty) for the extractor.
    #[error("image {what} is {width}x{height}; need at least {min_width}x{min_height}")]
    ImageTooSmall {
        /// Which image (file name or a description).
        what: String,
        /// Its width.
        width: usize,
        /// Its height.
        height: usize,
        /// The smallest accepted width.
        min_width: usize,
        /// The smallest accepted height.
        min_height: usize,
    },
    /// Pixel buffer length does not match `width * height`.
    #[error("image buffer has {len} values, expected {width}x{height} = {}", width * height)]
    ImageBufferSize {
        /// Width.
        width: usize,
        /// Height.
        height: usize,
        /// Actual buffer length.
        len: usize,
    },
    /// A malformed weights file (GGUF or safetensors).
    #[error("{path}: malformed {format} file at byte {offset}: {reason}")]
    WeightsFormat {
        /// The file.
        path: PathBuf,
        /// "GGUF" or "safetensors".
        format: &'static str,
        /// Byte offset where the problem was found.
        offset: u64,
        /// What was wrong.
        reason: String,
    },
    /// A tensor that the architecture needs is missing from the weights file.
    #[error(
        "{path}: tensor `{name}` (shape {expected:?}) needed by architecture {arch} is missing"
    )]
    MissingTensor {
        /// The file.
        path: PathBuf,
        /// The architecture.
        arch: String,
        /// Tensor name.
        name: String,
        /// The shape the architecture expects.
        expected: Vec<usize>,
    },
    /// A tensor's shape does not fit the architecture.
    #[error(
        "{path}: tensor `{name}` has shape {found:?} but architecture {arch} expects {expected:?}"
    )]
    ShapeMismatch {
        /// The file.
        path: PathBuf,
        /// The architecture.
        arch: String,
        /// Tensor name.
        name: String,
        /// The shape the architecture expects.
        expected: Vec<usize>,
        /// The shape found in the file.
        found: Vec<usize>,
    },
    /// The weights file holds tensors the architecture does not have.
    #[error("{path}: tensor `{name}` is not part of architecture {arch} (weights of another architecture?)")]
    UnexpectedTensor {
        /// The file.
        path: PathBuf,
        /// The architecture.
        arch: String,
        /// Tensor name.
        name: String,
    },
    /// A weights file of another architecture than the one asked for.
    #[error("{path}: weights are for architecture {found}, not {wanted}")]
    ArchMismatch {
        /// The file.
        path: PathBuf,
        /// Architecture in the file.
        found: String,
        /// Architecture asked for.
        wanted: String,
    },
    /// An unknown architecture name.
    #[error("unknown architecture `{0}` (expected one of sp-v1, sp, ssp, orb, sift)")]
    UnknownArch(String),
    /// A configuration value out of range.
    #[error("invalid {name} = {value}: {reason}")]
    InvalidConfig {
        /// Parameter name.
        name: &'static str,
        /// Its value, as text.
        value: String,
        /// Why it is invalid.
        reason: String,
    },
    /// Two descriptor sets that cannot be compared (dimension or kind mismatch).
    #[error("descriptor mismatch: {0}")]
    DescriptorMismatch(String),
    /// A requested device is not available.
    #[error("device {0} is not available in this libtorch build")]
    DeviceUnavailable(String),
    /// An int8 scales (calibration) file that does not fit.
    #[error("{path}: invalid int8 scales: {reason}")]
    Int8Scales {
        /// The file.
        path: PathBuf,
        /// What was wrong (names the value).
        reason: String,
    },
    /// An error of an operator called through the C++ shim (oneDNN's int8 and fused
    /// convolutions).
    #[error("oneDNN operator (shim): {0}")]
    Int8Op(String),
    /// An error reported by libtorch.
    #[cfg(feature = "nn")]
    #[error("libtorch: {0}")]
    Torch(tch::TchError),
    /// An error reported by OpenCV.
    #[cfg(feature = "opencv")]
    #[error("OpenCV: {0}")]
    OpenCv(opencv::Error),
}

/// The crate's `Result` alias.
pub type Result<T> = std::result::Result<T, FeatureError>;

// `From` by hand rather than `#[from]`: `#[from]` also makes the inner error the `source`, and
// the message already prints it, so a chain printer (anyhow's `{:#}`) printed it twice.
#[cfg(feature = "nn")]
impl From<tch::TchError> for FeatureError {
    fn from(e: tch::TchError) -> Self {
        Self::Torch(e)
    }
}

#[cfg(feature = "opencv")]
impl From<opencv::Error> for FeatureError {
    fn from(e: opencv::Error) -> Self {
        Self::OpenCv(e)
    }
}

#[cfg(all(test, feature = "nn"))]
mod tests {
    use super::*;
    use std::error::Error as _;

    #[test]
    fn wrapped_libtorch_errors_print_their_message_once() {
        let e = FeatureError::from(tch::TchError::Torch("shape mismatch".into()));
        assert_eq!(
            e.to_string(),
            "libtorch: Internal torch error: shape mismatch"
        );
        assert!(e.source().is_none());
    }
}
