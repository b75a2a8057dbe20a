//! # ssp-datasets
//!
//! Readers and writers of the data layouts the project meets: KITTI odometry sequences and the
//! KITTI raw monocular layout, trajectory files (KITTI, TUM, EuRoC), ORB-SLAM2 settings files,
//! HPatches sequences (reader, and generator of HPatches-style synthetic sequences) and image
//! loading. The synthetic street renderer, which writes KITTI-format sequences on top of this
//! crate, is the separate crate `ssp-synth`.
//!
//! Every reader validates what it reads and returns a [`DatasetError`] naming the file, the line
//! and what was wrong; a partial sequence is never accepted silently.
#![allow(non_snake_case)]
#![warn(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]

pub mod error;
pub mod hpatches;
pub mod image_io;
pub mod kitti;
pub mod settings;
pub mod trajectory;

pub use error::{DatasetError, Result};
