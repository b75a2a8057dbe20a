//! # ssp-slam
//!
//! The SLAM core of ssp-slam: an ORB-SLAM2-style (Mur-Artal & Tardós, 2017) stereo system that
//! sees features only through `ssp_features::Extractor`, keypoints + descriptors and a
//! descriptor distance, so any extractor (ORB, SuperPoint, Semantic SuperPoint) can drive it.
//! It depends on `ssp-features` without its `nn`/`opencv` features: no tch, no OpenCV.
//!
//! Modules and their status:
//! - [`optim`]: Levenberg–Marquardt bundle adjustment (Huber, Schur complement on the points,
//!   faer dense LLT on the reduced camera system) and pose-only optimisation (ORB-SLAM2's 4
//!   rounds with outlier re-classification) — complete, tested against finite differences and
//!   synthetic ground truth.
//! - [`map`]: keyframe / map point arenas with typed ids, observations, covisibility graph,
//!   spanning tree, map point normal, depth range and medoid descriptor — complete.
//! - [`frame`]: stereo matching along the rows with SAD + parabola sub-pixel refinement, close
//!   points, grid — complete.
//! - [`matcher`]: projection-guided matching (last frame, local map) and the brute-force
//!   reference-keyframe matching that stands in for bag-of-words.
//! - [`triangulation`]: new map points between covisible keyframes: stereo keypoints by
//!   projection, keypoints without depth by epipolar search (ORB-SLAM2
//!   `SearchForTriangulation`).
//! - [`initializer`]: monocular two-view initialisation (matching in a window, H/F model
//!   selection through `ssp_geometry::two_view`); the monocular mode of [`System`]
//!   (`track_mono`, initial map with global BA and median-depth normalisation).
//! - [`system`]: `System::new(config, extractor)`, `track_stereo`, `shutdown`, trajectory
//!   accessors, per-component timings; map access through `System::with_map`.
//! - [`fusion`]: ORB-SLAM2 `SearchInNeighbors` / `Fuse` of duplicate map points.
//! - [`local_mapping`]: ORB-SLAM2 local mapping, in its own thread by default or inline with
//!   `SlamConfig::deterministic`; local BA copied out of the map lock.
//! - [`map_io`]: versioned, checksummed binary map files (save/load, compatibility check of
//!   extractor, descriptor and vocabulary).
//! - [`map_restore`]: `System::from_map`, starting on a loaded map in localisation-only or
//!   continue-mapping mode (first frame relocalised by bag of words).
//! - [`bow`]: bag of words (vocabulary tree, TF-IDF, L1 score, direct/inverted index, binary
//!   file format, `SearchByBoW`) — complete and tested.
//! - [`loop_closing`]: place recognition (keyframe database, accumulated group scores), loop
//!   detection with temporal consistency, Horn + RANSAC verification, loop fusion, essential
//!   graph, global BA; [`loop_closing::BackEnd`] is what [`System::enable_back_end`] turns on.
//!   It runs in its own thread with the global BA in the background (inline in the
//!   deterministic mode), SE(3) for stereo and Sim(3) for monocular maps.
//! - [`relocalisation`]: BoW + EPnP RANSAC + pose optimisation, and the recovery from the
//!   motion-model prediction after an outage.
//! - [`optim::pose_graph`]: Sim(3)/SE(3) pose graph (LM, faer dense Cholesky) and ORB-SLAM2's
//!   essential graph with map correction.
//!
//! Frames follow the convention `T_c_w` = world → camera (what the optimisers estimate) and
//! `T_w_c` = its inverse (the camera pose written to trajectory files).
#![allow(non_snake_case)]

pub mod bow;
pub mod descriptor;
pub mod error;
pub mod frame;
pub mod fusion;
pub mod initializer;
pub mod local_mapping;
pub mod loop_closing;
pub mod map;
pub mod map_io;
pub mod map_restore;
pub mod matcher;
pub mod optim;
pub mod relocalisation;
pub mod system;
pub mod triangulation;

pub use descriptor::{Descriptor, DescriptorDistance, DescriptorKind, Descriptors, Keypoint};
pub use error::{Result, SlamError};
pub use map::{KeyFrameId, Map, MapPointId, ScalePyramid};
pub use map_restore::LoadedMapMode;
pub use system::{
    FrameTiming, NoExtractor, SlamConfig, System, TrackResult, TrackState, TrajectoryPose,
};
