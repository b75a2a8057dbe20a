//! Loading and pairing a ground truth with an estimate, so that pose i of one corresponds to
//! pose i of the other.
//!
//! - Both without timestamps (KITTI): by index; the lengths must be equal (evo `kitti` mode).
//! - Both timestamped (TUM, EuRoC): evo's nearest-timestamp association within `max_diff`
//!   (default 0.01 s), [`ssp_datasets::trajectory::associate`].
//! - Keyframe mode (`--gt-times`): the estimate is a TUM keyframe trajectory whose stamps are
//!   KITTI `times.txt` seconds; the ground truth (KITTI poses) is sampled at the frame whose
//!   time matches each keyframe within 1e-5 s (as the Semantic SuperPoint paper's scripts),
//!   then compared by index.

use crate::{EvalError, Result};
use ssp_datasets::trajectory::{self, Trajectory, TrajectoryFormat, DEFAULT_MAX_TIME_DIFF};
use ssp_geometry::Se3;
use std::path::{Path, PathBuf};

/// How to read and pair the two trajectories.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadOptions {
    /// Format of the estimate (detected from the file if `None`).
    pub est_format: Option<TrajectoryFormat>,
    /// Format of the ground truth (detected if `None`).
    pub gt_format: Option<TrajectoryFormat>,
    /// KITTI `times.txt` of the ground truth: keyframe mode.
    pub gt_times: Option<PathBuf>,
    /// Maximum timestamp difference for association (seconds).
    pub max_diff: f64,
    /// Time offset added to the estimate's timestamps before association (seconds).
    pub offset: f64,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            est_format: None,
            gt_format: None,
            gt_times: None,
            max_diff: DEFAULT_MAX_TIME_DIFF,
            offset: 0.0,
        }
    }
}

/// A ground truth as loaded once (for comparing many runs against it).
#[derive(Debug, Clone, PartialEq)]
pub struct GroundTruth {
    /// The file it came from.
    pub path: PathBuf,
    /// The poses, with timestamps if the file or a times file gave them.
    pub trajectory: Trajectory,
    /// True in keyframe mode (timestamps come from a KITTI times file).
    pub keyframe_mode: bool,
}

/// Two corresponding pose lists.
#[derive(Debug, Clone, PartialEq)]
pub struct Paired {
    /// Ground-truth poses `T_w_c`.
    pub reference: Vec<Se3>,
    /// Estimated poses `T_w_c` (same length).
    pub estimate: Vec<Se3>,
    /// Timestamps of the pairs (the estimate's), if known.
    pub timestamps: Option<Vec<f64>>,
}

/// Loads a ground truth, attaching the times file in keyframe mode.
pub fn load_ground_truth(path: &Path, opts: &LoadOptions) -> Result<GroundTruth> {
    let mut t = trajectory::read_trajectory(path, opts.gt_format)?;
    let keyframe_mode = if let Some(times_path) = &opts.gt_times {
        let times = trajectory::read_times(times_path)?;
        if times.len() != t.len() {
            return Err(EvalError::Mismatch(format!(
                "{} has {} times but {} has {} poses",
                times_path.display(),
                times.len(),
                path.display(),
                t.len()
            )));
        }
        t.timestamps = Some(times);
        true
    } else {
        false
    };
    Ok(GroundTruth {
        path: path.to_path_buf(),
        trajectory: t,
        keyframe_mode,
    })
}

/// Pairs an estimate file with a loaded ground truth.
pub fn pair_with(gt: &GroundTruth, est_path: &Path, opts: &LoadOptions) -> Result<Paired> {
    let est = trajectory::read_trajectory(est_path, opts.est_format)?;
    pair_trajectories(gt, &est, est_path, opts)
}

/// Pairs two in-memory trajectories (see the module doc for the rules).
pub fn pair_trajectories(
    gt: &GroundTruth,
    est: &Trajectory,
    est_path: &Path,
    opts: &LoadOptions,
) -> Result<Paired> {
    let g = &gt.trajectory;
    if gt.keyframe_mode {
        let (Some(gt_times), Some(kf_times)) = (&g.timestamps, &est.timestamps) else {
            return Err(EvalError::Mismatch(format!(
                "{}: keyframe mode (--gt-times) needs a timestamped (TUM) estimate",
                est_path.display()
            )));
        };
        let shifted: Vec<f64> = kf_times.iter().map(|t| t + opts.offset).collect();
        let ids = trajectory::frame_indices_at_times(gt_times, &shifted, est_path)?;
        return Ok(Paired {
            reference: ids.iter().map(|&i| g.poses[i]).collect(),
            estimate: est.poses.clone(),
            timestamps: Some(kf_times.clone()),
        });
    }
    match (&g.timestamps, &est.timestamps) {
        (None, None) => {
            if g.len() != est.len() {
                return Err(EvalError::Mismatch(format!(
                    "{} has {} poses but {} has {}: KITTI-format trajectories are paired by index and must have the same length",
                    gt.path.display(),
                    g.len(),
                    est_path.display(),
                    est.len()
                )));
            }
            Ok(Paired {
                reference: g.poses.clone(),
                estimate: est.poses.clone(),
                timestamps: None,
            })
        }
        (Some(_), Some(_)) => {
            let (a, b) = trajectory::associate(g, est, opts.max_diff, opts.offset, (&gt.path, est_path))?;
            Ok(Paired {
                reference: a.poses,
                estimate: b.poses,
                timestamps: b.timestamps,
            })
        }
        _ => Err(EvalError::Mismatch(format!(
            "{} and {}: one trajectory has timestamps and the other not; for a TUM keyframe estimate against KITTI poses pass --gt-times TIMES.txt",
            gt.path.display(),
            est_path.display()
        ))),
    }
}

/// Loads and pairs a ground truth and an estimate.
pub fn load_pair(gt_path: &Path, est_path: &Path, opts: &LoadOptions) -> Result<Paired> {
    let gt = load_ground_truth(gt_path, opts)?;
    pair_with(&gt, est_path, opts)
}
