//! # ssp-slam
//!
//! The SLAM core of ssp-slam: an ORB-SLAM2-style (Mur-Artal & Tardós, 2017) stereo system that
//! sees features only through `ssp_features::Extractor`, keypoints + descriptors and a
//! descriptor distance, so any extractor (ORB, SuperPoint, Semantic SuperPoint) can drive it.
//! It depends on `ssp-features` without its `nn`/`opencv` features: no tch, no OpenCV.
//!
//! One concept per module, as ORB-SLAM2 keeps one per file (`System.cc`, `Tracking.cc`,
//! `LocalMapping.cc`, `LoopClosing.cc`, `KeyFrameDatabase.cc`, `Optimizer.cc`). The API a user
//! needs is re-exported here; the modules marked *(internal)* are `pub(crate)`.
//!
//! **The system and its threads**
//! - `system` *(internal; [`System`] and its types are re-exported)*: `System::new(config,
//!   extractor)`, `track_stereo` / `track_mono`, `shutdown`, trajectory accessors, per-component
//!   timings, map access through [`System::with_map`]; it owns the local-mapping and
//!   loop-closing threads and nothing else.
//! - `config` *(internal; [`SlamConfig`] is re-exported)*: the configuration.
//! - `tracking` *(internal)*: ORB-SLAM2 tracking, per frame: motion model, reference keyframe,
//!   local map, keyframe decision; `tracking::mono` for the monocular mode (two-view
//!   initialisation through `initializer`, median-depth normalisation).
//! - `shared` *(internal)*: the map state the threads share (`Shared`: map, culled keyframes,
//!   flags, the gate that stops local mapping) and the messages between the threads; every
//!   taker of the map lock names its role ([`LockRole`]).
//! - [`contention`]: who waited for the map lock behind whom (`stats.json` `lock_waits`), and
//!   the delays the concurrency tests inject ([`DelayInjection`]).
//! - `local_mapping` *(internal)*: ORB-SLAM2 local mapping, in its own thread by default or
//!   inline with [`SlamConfig::deterministic`]; local BA copied out of the map lock.
//! - [`loop_closing`]: loop detection with temporal consistency (`loop_closing::detect`, Horn +
//!   RANSAC verification and reprojection refinement), correction and loop fusion with the
//!   essential graph (`loop_closing::correct`), global BA and its merge through the spanning tree
//!   ([`loop_closing::global_ba`]); [`BackEnd`] is what [`System::enable_back_end`] turns on,
//!   run in its own thread (`loop_closing::thread`) with the global BA in the background, inline
//!   in the deterministic mode; SE(3) for stereo and Sim(3) for monocular maps.
//! - `place_recognition` *(internal; [`PlaceRecognition`] is re-exported)*: ORB-SLAM2's keyframe
//!   database (bags of words, direct index, accumulated covisibility-group scores).
//! - `relocalisation` *(internal)*: BoW + EPnP RANSAC + pose optimisation of a lost frame, and
//!   the frame pose estimation tracking shares with it.
//! - `recovery` *(internal)*: the recovery of lost tracking, from the motion-model prediction
//!   over an outage, then by relocalisation.
//! - [`map_restore`]: `System::from_map`, starting on a loaded map in localisation-only or
//!   continue-mapping mode (first frame relocalised by bag of words).
//!
//! **Data and algorithms**
//! - [`map`]: keyframe / map point arenas with typed ids, observations, covisibility graph,
//!   spanning tree, map point normal, depth range and medoid descriptor.
//! - [`frame`]: stereo matching along the rows with SAD + parabola sub-pixel refinement, close
//!   points, grid.
//! - [`stereo_rows`]: stereo matches of the left keypoints found in the right *image* along the
//!   row (patch cost, uniqueness, parabola), without right keypoints: one network pass per
//!   stereo frame.
//! - [`descriptor`]: keypoints, descriptor sets and their distances.
//! - [`matcher`]: projection-guided matching (last frame, local map) and the brute-force
//!   reference-keyframe matching; [`matcher::MatchThresholds`].
//! - `triangulation` *(internal)*: new map points between covisible keyframes: stereo keypoints
//!   by projection, keypoints without depth by epipolar search (ORB-SLAM2
//!   `SearchForTriangulation`).
//! - `fusion` *(internal)*: ORB-SLAM2 `SearchInNeighbors` / `Fuse` of duplicate map points.
//! - `initializer` *(internal)*: monocular two-view initialisation (matching in a window, H/F
//!   model selection through `ssp_geometry::two_view`).
//! - [`optim`]: Levenberg–Marquardt bundle adjustment (Huber, Schur complement on the points,
//!   faer's dense LLT on the reduced camera system, its sparse one above 300 cameras), pose-only
//!   optimisation (ORB-SLAM2's 4 rounds with outlier re-classification) and
//!   [`optim::pose_graph`], the Sim(3)/SE(3) pose graph and ORB-SLAM2's essential graph with
//!   map correction.
//! - [`bow`]: bag of words (vocabulary tree, TF-IDF, L1 score, direct/inverted index, binary
//!   file format, `SearchByBoW`).
//! - [`map_io`]: versioned, checksummed binary map files (save/load, compatibility check of
//!   extractor, descriptor and vocabulary; float descriptors stored as f32, f16 or q8).
//! - `error`, `ids` *(internal; [`SlamError`], [`Result`], [`KeyFrameId`], [`MapPointId`] are
//!   re-exported)*.
//!
//! **Test fixtures**: with the cargo feature `testing`, `testing` re-exports the internals the
//! integration tests drive directly (the loop closer and its thread, the shared state,
//! relocalisation and recovery) and `optim::synthetic`, the synthetic problems and the KITTI
//! rig. It is not part of the stable API.
//!
//! Frames follow the convention `T_c_w` = world → camera (what the optimisers estimate) and
//! `T_w_c` = its inverse (the camera pose written to trajectory files).
#![allow(non_snake_case)]
#![warn(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]

pub mod atomic_file;
pub mod bow;
pub(crate) mod config;
pub mod contention;
pub mod descriptor;
pub(crate) mod error;
pub mod frame;
pub(crate) mod fusion;
pub(crate) mod ids;
pub(crate) mod initializer;
pub(crate) mod local_mapping;
pub mod loop_closing;
pub mod map;
pub mod map_io;
pub mod map_restore;
pub mod matcher;
pub mod optim;
pub(crate) mod place_recognition;
pub(crate) mod recovery;
pub(crate) mod relocalisation;
pub mod semantic;
pub(crate) mod shared;
pub mod stereo_rows;
pub(crate) mod system;
pub(crate) mod tracking;
pub(crate) mod triangulation;

pub use config::{SlamConfig, StereoMatching, MIN_THRESHOLD_SCALE, ORB_SLAM2_FEATURES};
pub use contention::{DelayInjection, LockRole, LockWait};
pub use descriptor::{Descriptor, DescriptorDistance, DescriptorKind, Descriptors, Keypoint};
pub use error::{Result, SlamError};
pub use initializer::{InitMatching, InitRecord};
pub use local_mapping::LocalBaSchedule;
pub use loop_closing::{BackEnd, GlobalBaReport, LoopClosing, LoopEvent};
pub use map::{KeyFrameId, Map, MapPointId, ScalePyramid};
pub use map_restore::LoadedMapMode;
pub use place_recognition::PlaceRecognition;
pub use semantic::SemanticFilter;
pub use system::{
    BackEndView, FrameTiming, NoExtractor, System, TrackResult, TrackState, TrajectoryPose,
};

/// Internals for the integration tests and benchmarks (cargo feature `testing`): the loop
/// closer and its thread, the shared map state, relocalisation and recovery, and the synthetic
/// fixtures. Not a stable API.
#[cfg(feature = "testing")]
pub mod testing {
    pub use crate::loop_closing::thread::LoopClosingThread;
    pub use crate::loop_closing::{
        merge_global_ba, GlobalBaReport, LoopClosing, LoopClosingOptions, LoopEvent,
    };
    pub use crate::optim::synthetic::{self, kitti_rig};
    pub use crate::place_recognition::PlaceRecognition;
    pub use crate::recovery::track_from_prediction;
    pub use crate::relocalisation::{relocalise, RelocOptions};
    pub use crate::shared::Shared;
}
