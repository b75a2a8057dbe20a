//! Recovery of lost tracking: bag-of-words relocalisation ([`crate::relocalisation`]), then
//! the motion-model prediction over the outage, tried in that order on each lost frame
//! ([`Recovery::recover`]).
//!
//! **Relocalisation first** (ORB-SLAM2: a lost tracker only relocalises): the frame is placed
//! by the keyframes it looks like, with a pose verified by PnP RANSAC and ≥ 50 inliers, so a
//! pose after an outage never rests on the motion before it when the map can place the frame.
//!
//! **Recovery from a prediction** ([`track_from_prediction`]), when relocalisation finds no
//! keyframe: after an outage of a few frames (black or unusable images) the constant-velocity
//! model extrapolated over the missing frames, `T_c_w ≈ Vⁿ⁺¹ T_c_w,last`, predicts the pose;
//! the map points of the reference keyframe and its covisible keyframes are projected with it
//! and matched in a wide window ([`PREDICTION_WINDOW`]), then the pose is optimised
//! (≥ [`MIN_PREDICTION_INLIERS`] inliers). This is ORB-SLAM3's "recently lost" idea with the
//! motion model in place of the IMU: it helps when the camera kept moving steadily while
//! blind, where the keyframes seen before the outage no longer look like the new view.
//!
//! The prediction is tried for outages of at most [`MAX_PREDICTION_GAP`] frames since the last
//! tracked frame and needs a live reference keyframe; relocalisation draws from its own
//! generator (seed `seed ⊕ 0x5eed`), so that runs repeat. Which of the two recovered each
//! frame is kept ([`Recovery::relocalisations`], [`Recovery::recoveries`]).

use crate::frame::Frame;
use crate::map::{KeyFrameId, Map, MapPointId};
use crate::matcher::{project_in_frustum, search_local_points, MatchThresholds, Projection};
use crate::place_recognition::PlaceRecognition;
use crate::relocalisation::{optimize_frame_pose, relocalise, RelocOptions};
use crate::Result;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use ssp_geometry::{Se3, StereoRig};
use std::collections::BTreeSet;

/// Projection window factor of the prediction search (ORB-SLAM2 uses 7 px for the motion model;
/// an extrapolation over several frames needs more).
pub const PREDICTION_WINDOW: f64 = 4.0;
/// Inliers needed to accept a predicted pose (ORB-SLAM2's local-map threshold: 30).
pub const MIN_PREDICTION_INLIERS: usize = 30;
/// Covisible keyframes of the reference whose points are projected.
const PREDICTION_COVISIBLES: usize = 20;

/// Where tracking stood when it was lost: the last tracked pose, the velocity then, and the
/// frame index (for [`track_from_prediction`]).
#[derive(Debug, Clone, Copy, PartialEq)]
struct LostState {
    T_c_w_last: Se3,
    velocity: Se3,
    last_index: usize,
}

/// Longest outage (frames) bridged by the motion-model prediction.
pub const MAX_PREDICTION_GAP: usize = 30;

/// The state of the recovery: where tracking was lost, the relocalisation generator, and what
/// was recovered so far.
#[derive(Debug, Clone)]
pub struct Recovery {
    rng: ChaCha8Rng,
    lost: Option<LostState>,
    relocalisations: Vec<(usize, KeyFrameId)>,
    recoveries: Vec<usize>,
}

impl Recovery {
    /// Nothing lost yet; the relocalisation generator is seeded with `seed ⊕ 0x5eed`.
    pub fn new(seed: u64) -> Self {
        Self {
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x5eed),
            lost: None,
            relocalisations: Vec::new(),
            recoveries: Vec::new(),
        }
    }

    /// Records that tracking was lost after the frame tracked at `T_c_w_last` (index
    /// `last_index`) moving with `velocity` (kept from the first lost frame of an outage).
    pub fn on_lost(&mut self, T_c_w_last: Option<Se3>, velocity: Option<Se3>, last_index: usize) {
        if self.lost.is_none() {
            if let (Some(T), Some(v)) = (T_c_w_last, velocity) {
                self.lost = Some(LostState {
                    T_c_w_last: T,
                    velocity: v,
                    last_index,
                });
            }
        }
    }

    /// Tries to recover a lost frame: first by bag-of-words relocalisation against `places`,
    /// then from the motion-model prediction over the outage. On success the frame has its
    /// pose and matches.
    pub fn recover(
        &mut self,
        frame: &mut Frame,
        map: &Map,
        places: &PlaceRecognition,
        reference: Option<KeyFrameId>,
        rig: &StereoRig,
        thresholds: &MatchThresholds,
    ) -> Result<bool> {
        let r = relocalise(
            frame,
            map,
            places,
            rig,
            thresholds,
            &RelocOptions::default(),
            &mut self.rng,
        )?;
        if let Some(r) = r {
            self.relocalisations.push((frame.index, r.keyframe));
            self.lost = None;
            return Ok(true);
        }
        if let (Some(lost), Some(r)) = (self.lost, reference) {
            let gap = frame.index.saturating_sub(lost.last_index);
            if gap > 0 && gap <= MAX_PREDICTION_GAP && map.keyframe(r).is_ok() {
                let mut T = lost.T_c_w_last;
                for _ in 0..gap {
                    T = lost.velocity.compose(&T);
                }
                if track_from_prediction(frame, map, r, &T, rig, thresholds)?.is_some() {
                    self.recoveries.push(frame.index);
                    self.lost = None;
                    return Ok(true);
                }
            }
        }
        Ok(false)
    }

    /// Tracking is running again (by any means).
    pub fn on_tracked(&mut self) {
        self.lost = None;
    }

    /// Frames relocalised by bag of words, with the keyframe found.
    pub fn relocalisations(&self) -> &[(usize, KeyFrameId)] {
        &self.relocalisations
    }

    /// Frames recovered from the motion-model prediction after an outage.
    pub fn recoveries(&self) -> &[usize] {
        &self.recoveries
    }
}

/// Tracks `frame` from a predicted pose against the points of `reference` and its covisible
/// keyframes (see the module doc); returns the inlier count on success, leaving the frame
/// untouched (no pose, no matches) on failure.
pub fn track_from_prediction(
    frame: &mut Frame,
    map: &Map,
    reference: KeyFrameId,
    T_c_w_pred: &Se3,
    rig: &StereoRig,
    thresholds: &MatchThresholds,
) -> Result<Option<usize>> {
    let key = map.keyframe(reference)?;
    let mut kfs = key.best_covisibles(PREDICTION_COVISIBLES);
    kfs.push(reference);
    let mut seen = BTreeSet::new();
    let mut points: Vec<(MapPointId, Projection)> = Vec::new();
    for k in kfs {
        let Ok(kf) = map.keyframe(k) else { continue };
        for m in kf.map_points().iter().flatten() {
            if !seen.insert(*m) {
                continue;
            }
            let Ok(mp) = map.map_point(*m) else { continue };
            if let Some(p) = project_in_frustum(map, mp, T_c_w_pred, rig) {
                points.push((*m, p));
            }
        }
    }
    frame.map_points.iter_mut().for_each(|m| *m = None);
    frame.T_c_w = Some(*T_c_w_pred);
    search_local_points(frame, map, &points, PREDICTION_WINDOW, thresholds);
    let matched = frame.map_points.iter().flatten().count();
    let n = optimize_frame_pose(frame, map, rig);
    tracing::debug!(
        frame = frame.index,
        projected = points.len(),
        matched,
        inliers = n,
        "recovery from the motion-model prediction"
    );
    if n >= MIN_PREDICTION_INLIERS {
        return Ok(Some(n));
    }
    frame.map_points.iter_mut().for_each(|m| *m = None);
    frame.T_c_w = None;
    Ok(None)
}
