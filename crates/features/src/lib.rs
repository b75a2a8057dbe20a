//! # ssp-features
//!
//! Feature extraction for ssp-slam: keypoint/descriptor types and the [`Extractor`] trait,
//! SuperPoint (`sp-v1`, Magic Leap), the SSp paper's SuperPoint (`sp`) and Semantic SuperPoint
//! (`ssp`) on tch, post-processing in Rust, weight files (GGUF import, safetensors with
//! metadata), matchers (brute-force L2/Hamming, projection-guided), and ORB/SIFT baselines
//! through OpenCV.
//!
//! Cargo features: `nn` (tch networks, default) and `opencv` (ORB/SIFT, default). With
//! `default-features = false` the crate has no tch or OpenCV dependency and still offers
//! [`types`], [`matching`], [`postprocess`] and [`weights`] (with [`weights::gguf`] and
//! [`weights::pth`]): the SLAM crate depends on it that way and sees features only through
//! [`Extractor`], [`Features`] and [`DescriptorDistance`].
//!
//! ## Layout, by layer (lowest first; a module imports only modules of lower layers)
//!
//! * [`error`]: the crate's error enum.
//! * [`types`]: images, keypoints, descriptors, the [`Extractor`] trait; [`types::distance`]:
//!   the descriptor distances (dot product, squared L2, Hamming); [`types::scaled`]: any
//!   extractor run on a reduced copy of the image.
//! * [`matching`]: the matchers (brute force, projection-guided) on those distances.
//! * [`postprocess`]: from the network's raw maps to keypoints and descriptors (plain Rust).
//! * [`weights`]: architectures, safetensors with metadata, GGUF and PyTorch imports.
//! * `nn` (feature `nn`): the networks and their executors (tch, oneDNN, int8, the C++ shim)
//!   and the SuperPoint extractor.
//! * `baselines` (feature `opencv`): ORB and SIFT through OpenCV.
//!
//! Four modules of the former flat layout keep their old paths as re-exports, because the cli
//! and the SLAM crate's tests name them: `superpoint`, `int8` and `transplant` (of `nn`) and
//! `pth` (of [`weights`]).
//!
//! Status (what is partial): the CUDA path (`DeviceChoice::Cuda`, `Precision::F16`) is written
//! but untested (no GPU on the development machine); the int8 path (`nn::int8`, oneDNN's quantised
//! convolutions through a C++ shim) is CPU only and needs a calibration file per weights (one
//! ships for Magic Leap's sp-v1); `pth` reads zip-format `torch.save` files only (not the legacy pre-1.6 format); OpenCV's
//! ORB stands in for ORB-SLAM2's own quadtree-distributed ORB extractor.
#![allow(non_snake_case)]
#![warn(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]

pub mod error;
pub mod matching;
pub mod postprocess;
pub mod types;
pub mod weights;

#[cfg(feature = "nn")]
pub mod nn;

#[cfg(feature = "opencv")]
pub mod baselines;

// Former top-level modules under their old paths (named by the cli and slam's tests).
pub use weights::pth;

#[cfg(feature = "nn")]
pub use nn::{int8, precision, superpoint, transplant};

pub use error::{FeatureError, Result};
pub use matching::{match_descriptors, Match, MatchOptions};
pub use postprocess::{GridSelection, PostConfig, Sampling};
pub use types::scaled::{
    auto_input_scale, ScaledInput, AUTO_MIN_PIXELS, AUTO_TARGET_PIXELS, MAX_INPUT_SCALE,
};
pub use types::{
    Descriptor, DescriptorDistance, DescriptorKind, DescriptorRef, DescriptorRows, Descriptors,
    Extractor, Features, GrayImage, Keypoint, LabelMap,
};
pub use weights::{Arch, WeightMeta, WeightSet};
