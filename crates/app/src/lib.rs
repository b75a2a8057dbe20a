//! # ssp-app
//!
//! The application layer of ssp-slam as a library: what the `ssp` commands do, callable as
//! functions. The `ssp` binary (`crates/cli`) is a clap layer over it.
//!
//! - [`registry`]: where models, vocabularies and the shared data are found (`--models DIR`,
//!   `SSP_MODELS`, beside the executable, the source tree), printed and recorded per run.
//! - [`extractor`]: the extractor of a command ([`ExtractorArch`], [`ExtractorSpec`]), the
//!   shipped-model policy ([`default_model`]), a model's `extractor.toml` and `vocab.bin`.
//! - [`config`]: run configuration files (the project's TOML, ORB-SLAM2 YAML) onto
//!   [`ssp_slam::SlamConfig`].
//! - [`run`]: [`RunSpec`] and [`run_sequence`], with a [`RunObserver`] for progress and
//!   visualisation.
//! - [`info`]: what a sequence folder holds.
//! - [`evaluation`]: the trajectory-evaluation steps the commands share (APE/RPE of a run,
//!   repeated-run comparison from file globs).
//! - [`semantic`]: the semantic head measured (`ssp eval semantic`: per-class IoU, mIoU) and
//!   its label-map files.
//! - [`demo`]: `ssp demo`, end to end, as function calls.
//! - [`experiment`]: `ssp experiment` recipes, the local runner, the Slurm emitter and the
//!   Table II collector.
//!
//! Errors are one enum, [`AppError`], with context lines ([`Context`]).
#![allow(non_snake_case)]
#![warn(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]

pub mod config;
pub mod demo;
pub mod error;
pub mod evaluation;
pub mod experiment;
pub mod extractor;
pub mod info;
pub mod registry;
pub mod run;
pub mod semantic;
pub mod threads;

pub use error::{AppError, Context, Result};
pub use extractor::{default_model, ExtractorArch, ExtractorSpec, ModelChoice};
pub use registry::{ModelRegistry, RegistryOrigin, RegistryRequest};
pub use run::{
    run_sequence, InputScale, Mode, RunObserver, RunOutputs, RunSpec, RunStats, RunStatus, Silent,
};

/// An error with its chain of causes, one line: `context: cause: cause`, as the binary prints
/// it.
pub fn error_chain(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        text.push_str(": ");
        text.push_str(&s.to_string());
        source = s.source();
    }
    text
}
