//! The application layer's error: one enum, [`AppError`], for every command's library half.
//!
//! Errors from the crates below (datasets, features, SLAM, evaluation, geometry, I/O) are
//! wrapped *transparently* (their message and source chain are shown once), and
//! [`Context::context`] / [`Context::with_context`] add a line of context (which file, which
//! frame) the way `anyhow` does in the binary, so a message reads
//! `cannot open sequence X: <the reader's reason>`.

use std::fmt::Display;

/// Result alias of the application layer.
pub type Result<T, E = AppError> = std::result::Result<T, E>;

/// Everything that can go wrong in a command of the application layer.
#[derive(Debug, thiserror::Error)]
pub enum AppError {
    /// A message for the user (bad input, an impossible combination of options, a missing file).
    #[error("{0}")]
    Message(String),
    /// A line of context over the error that caused it.
    #[error("{context}")]
    Context {
        /// What was being done.
        context: String,
        /// Why it failed.
        #[source]
        source: Box<AppError>,
    },
    /// I/O.
    #[error(transparent)]
    Io(#[from] std::io::Error),
    /// Dataset readers and writers.
    #[error(transparent)]
    Dataset(#[from] ssp_datasets::DatasetError),
    /// Extractors, networks and weight files.
    #[error(transparent)]
    Features(#[from] ssp_features::FeatureError),
    /// The SLAM core.
    #[error(transparent)]
    Slam(#[from] ssp_slam::SlamError),
    /// Trajectory and extractor evaluation.
    #[error(transparent)]
    Eval(#[from] ssp_eval::EvalError),
    /// Geometry (camera models).
    #[error(transparent)]
    Geometry(#[from] ssp_geometry::GeometryError),
    /// JSON.
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    /// TOML parsing.
    #[error(transparent)]
    TomlDe(#[from] toml::de::Error),
    /// TOML writing.
    #[error(transparent)]
    TomlSer(#[from] toml::ser::Error),
    /// Images.
    #[error(transparent)]
    Image(#[from] image::ImageError),
    /// libtorch.
    #[error(transparent)]
    Torch(#[from] tch::TchError),
    /// Glob patterns.
    #[error(transparent)]
    Glob(#[from] glob::PatternError),
    /// Glob expansion.
    #[error(transparent)]
    GlobRead(#[from] glob::GlobError),
}

impl AppError {
    /// A user-facing message.
    pub fn msg(text: impl Into<String>) -> Self {
        Self::Message(text.into())
    }
}

/// Returns early with an [`AppError::Message`] built like `format!`.
#[macro_export]
macro_rules! bail {
    ($($arg:tt)*) => {
        return Err($crate::AppError::msg(format!($($arg)*)))
    };
}

/// Adds context to errors, as `anyhow::Context` does.
pub trait Context<T> {
    /// Wraps the error with `context`.
    fn context(self, context: impl Display) -> Result<T>;
    /// Wraps the error with the context `f` returns (evaluated only on error).
    fn with_context<C: Display>(self, f: impl FnOnce() -> C) -> Result<T>;
}

impl<T, E: Into<AppError>> Context<T> for std::result::Result<T, E> {
    fn context(self, context: impl Display) -> Result<T> {
        self.map_err(|e| AppError::Context {
            context: context.to_string(),
            source: Box::new(e.into()),
        })
    }
    fn with_context<C: Display>(self, f: impl FnOnce() -> C) -> Result<T> {
        self.map_err(|e| AppError::Context {
            context: f().to_string(),
            source: Box::new(e.into()),
        })
    }
}

impl<T> Context<T> for Option<T> {
    fn context(self, context: impl Display) -> Result<T> {
        self.ok_or_else(|| AppError::msg(context.to_string()))
    }
    fn with_context<C: Display>(self, f: impl FnOnce() -> C) -> Result<T> {
        self.ok_or_else(|| AppError::msg(f().to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::error::Error as _;

    #[test]
    fn context_lines_chain_over_the_cause_once() {
        let e: Result<()> = Err(std::io::Error::other("disk on fire")).context("cannot write x");
        let e = e.unwrap_err();
        assert_eq!(e.to_string(), "cannot write x");
        assert_eq!(
            e.source().map(|s| s.to_string()).as_deref(),
            Some("disk on fire")
        );
        // A transparent wrapper does not repeat its inner message as a source.
        let io = AppError::from(std::io::Error::other("once"));
        assert_eq!(io.to_string(), "once");
        assert!(io.source().is_none());
    }
}
