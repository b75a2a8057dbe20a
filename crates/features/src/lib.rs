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
//! [`types`], [`matching`], [`postprocess`], [`gguf`] and [`weights`]: the SLAM crate depends on it
//! that way and sees features only through [`Extractor`], [`Features`] and
//! [`DescriptorDistance`].
//!
//! Status (what is partial): the CUDA path (`DeviceChoice::Cuda`, `Precision::F16`) is written
//! but untested (no GPU on the development machine); the int8 path ([`int8`], oneDNN's quantised
//! convolutions through a C++ shim) is CPU only and needs a calibration file per weights (one
//! ships for Magic Leap's sp-v1); `pth` reads zip-format `torch.save` files only (not the legacy pre-1.6 format); OpenCV's
//! ORB stands in for ORB-SLAM2's own quadtree-distributed ORB extractor.
#![allow(non_snake_case)]

pub mod error;
pub mod gguf;
pub mod matching;
pub mod postprocess;
pub mod pth;
pub mod types;
pub mod weights;

#[cfg(feature = "nn")]
pub mod int8;
#[cfg(feature = "nn")]
pub mod net;
#[cfg(feature = "nn")]
pub mod onednn;
#[cfg(feature = "nn")]
pub mod shim;
#[cfg(feature = "nn")]
pub mod superpoint;
#[cfg(feature = "nn")]
pub mod transplant;

#[cfg(feature = "opencv")]
pub mod baselines;

pub use error::{FeatureError, Result};
pub use matching::{match_descriptors, Match, MatchOptions};
pub use postprocess::{GridSelection, PostConfig, Sampling};
pub use types::{
    Descriptor, DescriptorDistance, DescriptorKind, DescriptorRef, DescriptorRows, Descriptors,
    Extractor, Features, GrayImage, Keypoint, LabelMap,
};
pub use weights::{Arch, WeightMeta, WeightSet};
