//! The error type of the geometry crate.

/// Everything that can go wrong in a geometric computation.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum GeometryError {
    /// Too few elements (points, correspondences) for the requested estimation.
    #[error("{what}: need at least {needed}, got {got}")]
    TooFew {
        /// What was counted.
        what: &'static str,
        /// Minimum required.
        needed: usize,
        /// Number provided.
        got: usize,
    },
    /// Two inputs that must have the same length do not.
    #[error("length mismatch: {what} ({a} vs {b})")]
    LengthMismatch {
        /// What was compared.
        what: &'static str,
        /// First length.
        a: usize,
        /// Second length.
        b: usize,
    },
    /// The configuration is degenerate (collinear points, zero variance, singular matrix...).
    #[error("degenerate configuration: {0}")]
    Degenerate(String),
    /// A value is not finite.
    #[error("non-finite value in {0}")]
    NonFinite(&'static str),
    /// A matrix that should be a rotation is not.
    #[error("not a rotation matrix: {0}")]
    NotRotation(String),
}

/// Result alias of the geometry crate.
pub type Result<T> = std::result::Result<T, GeometryError>;
