//! # ssp-slam
//!
//! The SLAM core of ssp-slam: an ORB-SLAM2-style (Mur-Artal & Tardós, 2017) stereo system that
//! sees features only through keypoints + descriptors and a descriptor distance, so any
//! extractor (ORB, SuperPoint, Semantic SuperPoint) can drive it. No tch, no OpenCV.
//!
//! Status (see each module's doc for what is partial):
//! - [`optim`]: Levenberg–Marquardt bundle adjustment (Huber, Schur complement, faer LLT) and
//!   pose-only optimisation — complete and tested.
//! - [`map`]: keyframe / map point arenas with typed ids, covisibility graph, spanning tree,
//!   map point normal, depth range and medoid descriptor.
//!
//! Frames follow the convention `T_c_w` = world → camera (what the optimiser estimates) and
//! `T_w_c` = its inverse (the camera pose written to trajectory files).
#![allow(non_snake_case)]

pub mod descriptor;
pub mod error;
pub mod map;
pub mod optim;

pub use descriptor::{Descriptor, DescriptorDistance, DescriptorKind, KeyPoint};
pub use error::{Result, SlamError};
pub use map::{KeyFrameId, Map, MapPointId};
