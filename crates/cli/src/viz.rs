//! The visualisation sink of `ssp run` and `ssp view`: what is shown, independent of the viewer.
//!
//! The SLAM crates know nothing of a viewer; the CLI builds plain snapshots here and hands them
//! to a [`Visualizer`]. The only implementation is the Rerun recorder (`rerun_log`, behind the
//! `rerun` cargo feature), opened by `recorder::open`; without the feature that is a clear
//! error that says how to rebuild.
//!
//! Conventions of the snapshots:
//! - the world frame is the SLAM map's: the left camera at the first (initialising) frame, with
//!   KITTI's camera axes (x right, y down, z forward);
//! - the ground truth is expressed in the same frame, `T_w_c,i = (T_gt,0)⁻¹ · T_gt,i`, i.e.
//!   relative to the first frame of the sequence, as the estimate is (no alignment is fitted:
//!   what is seen is the raw drift);
//! - a map point's depth is `z` of `p_c = T_c_w · p_w` in its reference keyframe, its class is
//!   the most frequent semantic class of the keypoints observing it ([`ssp_slam::Map::point_class`],
//!   when the extractor has a semantic head).

#![allow(non_snake_case)]

use anyhow::Result;
use ssp_features::Keypoint;
use ssp_geometry::{Se3, StereoRig};
use ssp_slam::{FrameTiming, Map};
use std::path::PathBuf;

/// Where a recording goes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Target {
    /// An `.rrd` file.
    File(PathBuf),
    /// A running viewer's gRPC proxy (`rerun+http://HOST:PORT/proxy`).
    Connect(String),
    /// Spawn the `rerun` viewer found on `PATH` and stream to it.
    Spawn,
}

/// Everything logged for one input frame.
#[derive(Debug)]
#[cfg_attr(not(feature = "rerun"), allow(dead_code))]
pub struct FrameRecord<'a> {
    /// Index of the input frame.
    pub index: usize,
    /// Timestamp (seconds, the sequence's `times.txt`).
    pub timestamp: f64,
    /// The left image.
    pub image: &'a image::GrayImage,
    /// Keypoints of the left image.
    pub keypoints: &'a [Keypoint],
    /// Per keypoint: whether it is matched to a map point (`None` when unknown).
    pub tracked: Option<&'a [bool]>,
    /// Matches to the last keyframe: (keypoint in this frame, keypoint in the keyframe), pixels.
    pub matches: &'a [([f32; 2], [f32; 2])],
    /// Estimated `T_w_c` (`None` while not tracked).
    pub T_w_c: Option<Se3>,
    /// Ground-truth `T_w_c` in the map's world frame, if the sequence has poses.
    pub gt_T_w_c: Option<Se3>,
    /// Component timings of the frame.
    pub timing: FrameTiming,
    /// Tracking state, as text.
    pub state: &'a str,
    /// Keyframes in the map after the frame.
    pub keyframes: usize,
    /// Map points after the frame.
    pub map_points: usize,
}

/// The map at one moment.
#[derive(Debug, Clone, Default, PartialEq)]
#[cfg_attr(not(feature = "rerun"), allow(dead_code))]
pub struct MapSnapshot {
    /// Map point positions `p_w`.
    pub points: Vec<[f32; 3]>,
    /// Per point: its depth in its reference keyframe (metres).
    pub depths: Vec<f32>,
    /// Per point: its semantic class, if known.
    pub classes: Vec<Option<u16>>,
    /// Keyframe poses `T_w_c`, in id order.
    pub keyframes: Vec<Se3>,
    /// Keyframe ids (`KeyFrameId.0`), parallel to `keyframes`.
    pub keyframe_ids: Vec<u32>,
    /// Covisibility edges (indices into `keyframes`, each once).
    pub covisibility: Vec<(usize, usize)>,
    /// Loop edges (indices into `keyframes`), from the loop closer's events.
    pub loops: Vec<(usize, usize)>,
}

impl MapSnapshot {
    /// Snapshot of a map.
    pub fn of(map: &Map) -> Self {
        let mut snap = Self::default();
        let mut index = std::collections::BTreeMap::new();
        for (i, kf) in map.keyframes().enumerate() {
            index.insert(kf.id, i);
            snap.keyframes.push(kf.T_w_c());
            snap.keyframe_ids.push(kf.id.0);
        }
        for kf in map.keyframes() {
            let a = index[&kf.id];
            for (other, _) in kf.covisibles() {
                if let Some(&b) = index.get(other) {
                    if a < b {
                        snap.covisibility.push((a, b));
                    }
                }
            }
        }
        for mp in map.map_points() {
            snap.points
                .push([mp.p_w.x as f32, mp.p_w.y as f32, mp.p_w.z as f32]);
            let depth = match map.keyframe(mp.ref_kf) {
                Ok(kf) => kf.T_c_w.transform_point(&mp.p_w).z as f32,
                Err(_) => f32::NAN,
            };
            let class = map.point_class(mp);
            snap.depths.push(depth);
            snap.classes.push(class);
        }
        snap
    }

    /// Sets the loop edges from keyframe id pairs (pairs with a culled keyframe are dropped).
    pub fn set_loops(&mut self, loops: &[(u32, u32)]) {
        let at = |id: u32| self.keyframe_ids.iter().position(|&k| k == id);
        self.loops = loops
            .iter()
            .filter_map(|&(a, b)| Some((at(a)?, at(b)?)))
            .collect();
    }
}

/// A viewer sink.
pub trait Visualizer {
    /// Logs what does not change: the camera model, the ground-truth path.
    fn setup(&mut self, rig: &StereoRig, ground_truth: Option<&[Se3]>) -> Result<()>;
    /// Logs one frame.
    fn frame(&mut self, frame: &FrameRecord<'_>) -> Result<()>;
    /// Logs the map at frame `index`.
    fn map(&mut self, index: usize, map: &MapSnapshot) -> Result<()>;
    /// Logs the whole estimated trajectory at frame `index` (e.g. after the final corrections).
    fn trajectory(&mut self, index: usize, T_w_c: &[Se3]) -> Result<()>;
    /// Flushes and closes the recording.
    fn finish(&mut self) -> Result<()>;
}

/// Re-expresses ground-truth poses in the frame of the first one (the map's world frame).
pub use ssp_app::run::relative_to_first;

#[cfg(test)]
mod tests {
    use super::*;
    use ssp_geometry::Vec3;

    #[test]
    fn ground_truth_starts_at_the_origin() {
        let a = Se3::new(
            ssp_geometry::so3::exp(&Vec3::new(0.1, 0.2, 0.3)),
            Vec3::new(1.0, 2.0, 3.0),
        );
        let b = a.compose(&Se3::new(
            ssp_geometry::Mat3::identity(),
            Vec3::new(0.0, 0.0, 5.0),
        ));
        let rel = relative_to_first(&[a, b]);
        assert!((rel[0].translation).norm() < 1e-12);
        // The second camera is 5 m ahead of the first along its own optical axis.
        assert!((rel[1].translation - Vec3::new(0.0, 0.0, 5.0)).norm() < 1e-12);
    }
}
