//! # ssp-train
//!
//! Training of the SuperPoint family on tch: Synthetic Shapes ([`shapes`], drawn by the small
//! anti-aliased rasteriser [`raster`]), photometric and homographic augmentation ([`augment`],
//! [`warp`]), losses ([`losses`]), multi-task balancing ([`balance`], with the min-norm solver
//! [`minnorm`]), an Adam optimiser whose state can be checkpointed ([`optim`]), atomic
//! checkpoints ([`checkpoint`]), recipes ([`recipe`]), training logs and plots ([`log`]), and the
//! training loops ([`magicpoint`], [`export`], [`joint`], sharing [`runner::run_loop`]) with the
//! in-loop HPatches-style evaluation of joint training ([`evalhook`]).
//!
//! The networks are those of `ssp-features` (`net::build`); shared-encoder parameters are the
//! variables whose name starts with `enc` (see [`balance::is_shared`]). BatchNorm train/eval
//! mode is the `train` flag of `SuperPointNet::forward`.
//!
//! Status: every stage runs end to end (`ssp train shapes-preview | magicpoint | export-labels |
//! joint`) and is tested at small size; the central-tensioner's divergence test is an
//! interpretation (see [`balance`]); the shipped models are short CPU runs far from the papers'
//! budgets (see docs/RESULTS.md, "Training", and `models/*/README.md`).
#![allow(non_snake_case)]
#![warn(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]

pub mod augment;
pub mod balance;
pub mod checkpoint;
pub mod data;
pub mod dataset;
pub mod error;
pub mod evalhook;
pub mod export;
pub mod joint;
pub mod log;
pub mod losses;
pub mod magicpoint;
pub mod minnorm;
pub mod optim;
pub mod raster;
pub mod recipe;
pub mod rng;
pub mod runner;
pub mod shapes;
pub mod warp;

pub use error::{Result, TrainError};
