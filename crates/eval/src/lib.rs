//! # ssp-eval
//!
//! Trajectory evaluation that agrees with `evo` 1.38.1: absolute and relative pose error
//! ([`metrics`]) with Umeyama alignment (none / SE3 / Sim3 / scale), evo's summary statistics
//! ([`stats`]), the KITTI odometry devkit's t_rel / r_rel ([`kitti`]), repeated-run comparison
//! with the Kruskal–Wallis test ([`compare`], [`kruskal`]), pairing of ground truth and
//! estimate by index, timestamp or keyframe times ([`input`]), and plots ([`plot`]).
//!
//! Not implemented (evo has them, the issue does not ask for them): RPE deltas in degrees or
//! radians, the `point_distance` relations, alignment on the first n poses only (`--n_to_align`),
//! and association by interpolation (`--sync interpolation`); association is evo's default
//! nearest-timestamp method.
//!
//! Semantic segmentation metrics ([`semantic`]): confusion matrix, per-class IoU, mIoU, and a
//! union of classes (the movable ones) against the rest.
//!
//! HPatches extractor metrics ([`hpatches`]): the metrics are plain Rust; the OpenCV steps
//! (preprocessing, matching, RANSAC) and the driver need the cargo feature `hpatches`.
#![allow(non_snake_case)]
#![warn(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]

pub mod compare;
pub mod error;
pub mod hpatches;
pub mod input;
pub mod kitti;
pub mod kruskal;
pub mod metrics;
pub mod plot;
pub mod semantic;
pub mod stats;

pub use error::{EvalError, Result};
pub use metrics::{ape, rpe, DeltaUnit, PoseErrors, Relation, RpeOptions};
pub use ssp_geometry::AlignmentKind;
pub use stats::Statistics;
