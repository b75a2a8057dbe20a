//! # ssp-datasets
//!
//! Readers and writers of the data layouts the project meets: KITTI odometry sequences and the
//! KITTI raw monocular layout, trajectory files (KITTI, TUM, EuRoC), ORB-SLAM2 settings files.
//!
//! Every reader validates what it reads and returns a [`DatasetError`] naming the file, the line
//! and what was wrong; a partial sequence is never accepted silently.
#![allow(non_snake_case)]

pub mod error;
pub mod hpatches;
pub mod image_io;
pub mod kitti;
pub mod settings;
pub mod synth;
pub mod trajectory;

pub use error::{DatasetError, Result};
