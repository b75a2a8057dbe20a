//! The error type of the SLAM crate.

use crate::ids::{KeyFrameId, MapPointId};

/// Everything that can go wrong in the SLAM core.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum SlamError {
    /// A geometric computation failed (camera, pose, alignment).
    #[error("geometry: {0}")]
    Geometry(ssp_geometry::GeometryError),
    /// An optimisation problem is malformed (index out of range, non-finite input...).
    #[error("optimisation problem: {0}")]
    InvalidProblem(String),
    /// The reduced camera system was not positive definite even after damping.
    #[error("linear solve failed: {0}")]
    LinearSolve(String),
    /// A keyframe id that is not (or no longer) in the map.
    #[error("unknown keyframe {0:?}")]
    UnknownKeyFrame(KeyFrameId),
    /// A map point id that is not (or no longer) in the map.
    #[error("unknown map point {0:?}")]
    UnknownMapPoint(MapPointId),
    /// A keypoint index outside a keyframe's keypoints.
    #[error("keyframe {kf:?} has {len} keypoints, index {index} is out of range")]
    KeyPointIndex {
        /// The keyframe.
        kf: KeyFrameId,
        /// Its number of keypoints.
        len: usize,
        /// The offending index.
        index: usize,
    },
    /// An input image or frame is unusable (size mismatch, empty...).
    #[error("bad input: {0}")]
    BadInput(String),
    /// A bag-of-words vocabulary file is unreadable, truncated, corrupt or of another kind.
    #[error("vocabulary {path}: {reason}")]
    Vocabulary {
        /// The file (or `<memory>`).
        path: String,
        /// What is wrong, with the offending value.
        reason: String,
    },
    /// The local mapping thread failed, panicked or stopped (threaded mode).
    #[error("local mapping: {0}")]
    LocalMapping(String),
    /// The loop-closing thread (or its background global BA) failed, panicked or stopped
    /// (threaded mode).
    #[error("loop closing: {0}")]
    LoopClosing(String),
    /// A file could not be written (full disk, quota, permissions): the previous file, if
    /// any, is intact ([`crate::atomic_file`]).
    #[error("cannot write {path}: {reason}")]
    Write {
        /// The file.
        path: String,
        /// The operating system's reason.
        reason: String,
    },
    /// A configuration value is out of its valid range.
    #[error("configuration: {field} = {value}: {reason}")]
    Config {
        /// The configuration field.
        field: &'static str,
        /// Its value, printed.
        value: String,
        /// Why it was rejected.
        reason: &'static str,
    },
}

/// Result alias of the SLAM crate.
pub type Result<T> = std::result::Result<T, SlamError>;

// `From` by hand rather than `#[from]`, which would also make the inner error the `source`:
// the message already prints it, and a chain printer (anyhow's `{:#}`) printed it twice.
impl From<ssp_geometry::GeometryError> for SlamError {
    fn from(e: ssp_geometry::GeometryError) -> Self {
        Self::Geometry(e)
    }
}
