//! The map: keyframes and map points in arenas with typed ids, the covisibility graph and the
//! spanning tree (ORB-SLAM2's `Map`, `KeyFrame`, `MapPoint`).
//!
//! - Observation: keyframe `k` sees map point `m` at keypoint `i` ⇔ `k.map_points[i] = m` and
//!   `m.observations[k] = i` (kept consistent by [`Map::add_observation`] /
//!   [`Map::erase_observation`]).
//! - Covisibility: the weight of edge (k, l) is the number of map points both observe; an edge
//!   exists when the weight is ≥ [`COVISIBILITY_MIN_WEIGHT`] (15, ORB-SLAM2); a keyframe with no
//!   such neighbour is connected to its best one alone.
//! - Spanning tree: a new keyframe's parent is its best older covisible keyframe at the time
//!   of its first connection; when a keyframe is culled its children are re-parented greedily to the
//!   covisible candidate of highest weight (ORB-SLAM2's `KeyFrame::SetBadFlag`).
//! - Map point geometry: the viewing normal is the mean of the unit rays `(p_w − O_k)/‖·‖` over
//!   the observing keyframes (`O_k` = camera centre); from the reference keyframe's distance
//!   `d` and octave `l` the scale-invariance range is `d_max = d·sˡ`, `d_min = d_max / s^(L−1)`,
//!   and the predicted octave at distance `d'` is `⌈log(d_max/d') / log s⌉` clamped to
//!   `[0, L−1]`. For a single-scale extractor (`L = 1`) the range is `[d / R, d · R]` with
//!   `R` = [`SINGLE_SCALE_RANGE`].
//! - The map point descriptor is the medoid of its observations' descriptors
//!   ([`crate::descriptor::medoid`]).
//!
//! Arenas are `Vec<Option<_>>`: ids are never reused, erased entries become `None`; all maps
//! inside are `BTreeMap`s so that iteration order (and therefore the whole system) is
//! deterministic.

use crate::descriptor::{medoid, Descriptor, Descriptors, Keypoint};
pub use crate::ids::{KeyFrameId, MapPointId};
use crate::{Result, SlamError};
use serde::{Deserialize, Serialize};
use ssp_geometry::{Se3, Vec3};
use std::collections::{BTreeMap, BTreeSet};

/// Minimum number of shared map points for a covisibility edge (ORB-SLAM2 `UpdateConnections`).
pub const COVISIBILITY_MIN_WEIGHT: usize = 15;

/// Distance ratio a single-scale extractor (SuperPoint) is assumed to tolerate either way:
/// `1.2⁷ ≈ 3.58`, the range ORB-SLAM2's 8-level ORB pyramid covers (an assumption, not tuned).
pub const SINGLE_SCALE_RANGE: f64 = 3.583_180_8;

/// The image pyramid of the extractor: level `l` has scale `sˡ` and keypoint variance `s²ˡ`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ScalePyramid {
    /// Scale factor between levels `s` (ORB-SLAM2 KITTI: 1.2; single-scale extractors: 1).
    pub scale_factor: f64,
    /// Number of levels `L` (ORB-SLAM2 KITTI: 8; SuperPoint: 1).
    pub n_levels: u32,
}

impl ScalePyramid {
    /// A pyramid, checking `s ≥ 1` and `L ≥ 1`.
    pub fn new(scale_factor: f64, n_levels: u32) -> Result<Self> {
        if !(scale_factor.is_finite() && scale_factor >= 1.0) {
            return Err(SlamError::Config {
                field: "scale_factor",
                value: scale_factor.to_string(),
                reason: "must be finite and ≥ 1",
            });
        }
        if n_levels == 0 {
            return Err(SlamError::Config {
                field: "n_levels",
                value: "0".into(),
                reason: "must be ≥ 1",
            });
        }
        Ok(Self {
            scale_factor,
            n_levels,
        })
    }

    /// `sˡ` (levels beyond the pyramid are clamped).
    pub fn scale(&self, level: u32) -> f64 {
        self.scale_factor.powi(level.min(self.n_levels - 1) as i32)
    }

    /// `σ⁻² = s⁻²ˡ`, the information of a keypoint at `level`.
    pub fn inv_sigma2(&self, level: u32) -> f64 {
        let s = self.scale(level);
        1.0 / (s * s)
    }

    /// `ln s` (0 for a single-scale pyramid).
    fn log_scale(&self) -> f64 {
        self.scale_factor.ln()
    }
}

/// Stereo information of a keypoint: its right-image column and depth.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StereoMatch {
    /// Column of the match in the right image (pixels, sub-pixel).
    pub u_right: f64,
    /// Depth `fx·b / (u_l − u_r)` in metres.
    pub depth: f64,
}

/// The features of a keyframe's left image with their stereo matches.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameFeatures {
    /// Keypoints (undistorted, rectified left image).
    pub keypoints: Vec<Keypoint>,
    /// One descriptor per keypoint.
    pub descriptors: Descriptors,
    /// One entry per keypoint: its stereo match, if any.
    pub stereo: Vec<Option<StereoMatch>>,
}

impl FrameFeatures {
    /// Number of keypoints.
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    /// Whether there are no keypoints.
    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    /// Checks that the three per-keypoint vectors have the same length.
    pub fn validate(&self) -> Result<()> {
        if self.descriptors.len() != self.keypoints.len() || self.stereo.len() != self.len() {
            return Err(SlamError::BadInput(format!(
                "{} keypoints, {} descriptors, {} stereo entries",
                self.keypoints.len(),
                self.descriptors.len(),
                self.stereo.len()
            )));
        }
        Ok(())
    }
}

/// A keyframe.
#[derive(Debug, Clone)]
pub struct KeyFrame {
    /// Its id.
    pub id: KeyFrameId,
    /// Index of the input frame it was made from.
    pub frame_index: usize,
    /// Timestamp of that frame (seconds).
    pub timestamp: f64,
    /// World → camera pose.
    pub T_c_w: Se3,
    /// Features of the left image.
    pub features: FrameFeatures,
    /// Per keypoint: the map point it observes.
    map_points: Vec<Option<MapPointId>>,
    /// Covisibility weights of the connected keyframes.
    connections: BTreeMap<KeyFrameId, usize>,
    /// Connected keyframes sorted by decreasing weight (ties: increasing id).
    ordered: Vec<(KeyFrameId, usize)>,
    /// Spanning-tree parent (none for the first keyframe).
    parent: Option<KeyFrameId>,
    /// Spanning-tree children.
    children: BTreeSet<KeyFrameId>,
    /// Whether the keyframe has had its first connection (parent chosen).
    first_connection: bool,
}

impl KeyFrame {
    /// Camera centre `O = −Rᵀ t` in the world.
    pub fn camera_center(&self) -> Vec3 {
        self.T_c_w.inverse().translation
    }

    /// Camera → world pose.
    pub fn T_w_c(&self) -> Se3 {
        self.T_c_w.inverse()
    }

    /// Map point per keypoint.
    pub fn map_points(&self) -> &[Option<MapPointId>] {
        &self.map_points
    }

    /// Covisible keyframes sorted by decreasing weight.
    pub fn covisibles(&self) -> &[(KeyFrameId, usize)] {
        &self.ordered
    }

    /// The `n` best covisible keyframes.
    pub fn best_covisibles(&self, n: usize) -> Vec<KeyFrameId> {
        self.ordered.iter().take(n).map(|&(k, _)| k).collect()
    }

    /// Covisibility weight with `other` (0 if not connected).
    pub fn weight(&self, other: KeyFrameId) -> usize {
        self.connections.get(&other).copied().unwrap_or(0)
    }

    /// Spanning-tree parent.
    pub fn parent(&self) -> Option<KeyFrameId> {
        self.parent
    }

    /// Spanning-tree children.
    pub fn children(&self) -> &BTreeSet<KeyFrameId> {
        &self.children
    }

    /// Number of keypoints whose map point has at least `min_obs` observations, counted as
    /// ORB-SLAM2 does (a stereo observation counts twice).
    pub fn tracked_points(&self, map: &Map, min_obs: usize) -> usize {
        self.map_points
            .iter()
            .flatten()
            .filter(|m| {
                map.map_point(**m)
                    .is_ok_and(|p| map.weighted_observations(p) >= min_obs)
            })
            .count()
    }

    fn set_ordered(&mut self) {
        let mut v: Vec<(KeyFrameId, usize)> =
            self.connections.iter().map(|(&k, &w)| (k, w)).collect();
        v.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
        self.ordered = v;
    }
}

/// A map point.
#[derive(Debug, Clone)]
pub struct MapPoint {
    /// Its id.
    pub id: MapPointId,
    /// Position in the world.
    pub p_w: Vec3,
    /// Mean viewing direction (unit).
    pub normal: Vec3,
    /// Scale-invariance distance range (metres).
    pub min_distance: f64,
    /// See `min_distance`.
    pub max_distance: f64,
    /// Representative descriptor (medoid of the observations).
    pub descriptor: Descriptor,
    /// Keyframe that created it.
    pub first_kf: KeyFrameId,
    /// Reference keyframe (for the depth range).
    pub ref_kf: KeyFrameId,
    /// Times it was predicted visible in a tracked frame.
    pub visible: u32,
    /// Times it was actually matched in a tracked frame.
    pub found: u32,
    /// Observations: keyframe → keypoint index.
    observations: BTreeMap<KeyFrameId, usize>,
}

impl MapPoint {
    /// Keyframe → keypoint index of its observations.
    pub fn observations(&self) -> &BTreeMap<KeyFrameId, usize> {
        &self.observations
    }

    /// Number of observing keyframes. (ORB-SLAM2 counts a stereo observation twice; here each
    /// keyframe counts once.)
    pub fn num_observations(&self) -> usize {
        self.observations.len()
    }

    /// `found / visible` (1 when never predicted visible).
    pub fn found_ratio(&self) -> f64 {
        if self.visible == 0 {
            1.0
        } else {
            f64::from(self.found) / f64::from(self.visible)
        }
    }
}

/// The map.
#[derive(Debug, Clone)]
pub struct Map {
    /// The extractor's scale pyramid.
    pub pyramid: ScalePyramid,
    keyframes: Vec<Option<KeyFrame>>,
    points: Vec<Option<MapPoint>>,
}

impl Map {
    /// An empty map.
    pub fn new(pyramid: ScalePyramid) -> Self {
        Self {
            pyramid,
            keyframes: Vec::new(),
            points: Vec::new(),
        }
    }

    /// Inserts a keyframe (not yet connected) and returns its id.
    pub fn add_keyframe(
        &mut self,
        frame_index: usize,
        timestamp: f64,
        T_c_w: Se3,
        features: FrameFeatures,
    ) -> Result<KeyFrameId> {
        features.validate()?;
        let id = KeyFrameId(self.keyframes.len() as u32);
        let n = features.len();
        self.keyframes.push(Some(KeyFrame {
            id,
            frame_index,
            timestamp,
            T_c_w,
            features,
            map_points: vec![None; n],
            connections: BTreeMap::new(),
            ordered: Vec::new(),
            parent: None,
            children: BTreeSet::new(),
            first_connection: true,
        }));
        Ok(id)
    }

    /// Creates a map point seen first by `kf` at keypoint `index` (the observation is added, the
    /// descriptor is that keypoint's, normal and depth range are computed).
    pub fn add_map_point(&mut self, p_w: Vec3, kf: KeyFrameId, index: usize) -> Result<MapPointId> {
        let k = self.keyframe(kf)?;
        let descriptor = k
            .features
            .descriptors
            .row(index)
            .map(|d| d.to_owned_descriptor())
            .ok_or(SlamError::KeyPointIndex {
                kf,
                len: k.features.len(),
                index,
            })?;
        let id = MapPointId(self.points.len() as u32);
        self.points.push(Some(MapPoint {
            id,
            p_w,
            normal: Vec3::zeros(),
            min_distance: 0.0,
            max_distance: 0.0,
            descriptor,
            first_kf: kf,
            ref_kf: kf,
            visible: 1,
            found: 1,
            observations: BTreeMap::new(),
        }));
        self.add_observation(kf, index, id)?;
        self.update_normal_and_depth(id)?;
        Ok(id)
    }

    /// A keyframe by id.
    pub fn keyframe(&self, id: KeyFrameId) -> Result<&KeyFrame> {
        self.keyframes
            .get(id.0 as usize)
            .and_then(Option::as_ref)
            .ok_or(SlamError::UnknownKeyFrame(id))
    }

    /// A keyframe by id, mutable.
    pub fn keyframe_mut(&mut self, id: KeyFrameId) -> Result<&mut KeyFrame> {
        self.keyframes
            .get_mut(id.0 as usize)
            .and_then(Option::as_mut)
            .ok_or(SlamError::UnknownKeyFrame(id))
    }

    /// A map point by id.
    pub fn map_point(&self, id: MapPointId) -> Result<&MapPoint> {
        self.points
            .get(id.0 as usize)
            .and_then(Option::as_ref)
            .ok_or(SlamError::UnknownMapPoint(id))
    }

    /// A map point by id, mutable.
    pub fn map_point_mut(&mut self, id: MapPointId) -> Result<&mut MapPoint> {
        self.points
            .get_mut(id.0 as usize)
            .and_then(Option::as_mut)
            .ok_or(SlamError::UnknownMapPoint(id))
    }

    /// Whether a map point exists (not erased).
    pub fn contains_point(&self, id: MapPointId) -> bool {
        self.map_point(id).is_ok()
    }

    /// Live keyframes in id order.
    pub fn keyframes(&self) -> impl Iterator<Item = &KeyFrame> {
        self.keyframes.iter().flatten()
    }

    /// Live map points in id order.
    pub fn map_points(&self) -> impl Iterator<Item = &MapPoint> {
        self.points.iter().flatten()
    }

    /// A map point's semantic class: the most frequent class of the keypoints observing it
    /// (ties to the smaller id); `None` when no observation has one. Computed from the
    /// keyframes' keypoints, which the map file keeps, so a reloaded map has the same classes.
    pub fn point_class(&self, mp: &MapPoint) -> Option<u16> {
        let mut votes: Vec<(u16, usize)> = Vec::new();
        for (&kf, &i) in mp.observations() {
            let class = self
                .keyframe(kf)
                .ok()
                .and_then(|k| k.features.keypoints.get(i))
                .and_then(|k| k.class);
            if let Some(c) = class {
                match votes.iter_mut().find(|(v, _)| *v == c) {
                    Some(e) => e.1 += 1,
                    None => votes.push((c, 1)),
                }
            }
        }
        votes
            .into_iter()
            .max_by(|a, b| a.1.cmp(&b.1).then(b.0.cmp(&a.0)))
            .map(|(c, _)| c)
    }

    /// Number of live keyframes.
    pub fn num_keyframes(&self) -> usize {
        self.keyframes().count()
    }

    /// Number of live map points.
    pub fn num_map_points(&self) -> usize {
        self.map_points().count()
    }

    /// Records that `kf` observes `mp` at keypoint `index` (replacing whatever that keypoint
    /// observed before).
    pub fn add_observation(&mut self, kf: KeyFrameId, index: usize, mp: MapPointId) -> Result<()> {
        self.map_point(mp)?;
        let k = self.keyframe_mut(kf)?;
        let len = k.map_points.len();
        let slot = k
            .map_points
            .get_mut(index)
            .ok_or(SlamError::KeyPointIndex { kf, len, index })?;
        let previous = slot.replace(mp);
        if let Some(old) = previous.filter(|&o| o != mp) {
            if let Ok(p) = self.map_point_mut(old) {
                p.observations.remove(&kf);
            }
        }
        let p = self.map_point_mut(mp)?;
        if let Some(old_index) = p.observations.insert(kf, index) {
            if old_index != index {
                // The point was seen at another keypoint of the same keyframe: clear that slot.
                if let Ok(k) = self.keyframe_mut(kf) {
                    if k.map_points.get(old_index) == Some(&Some(mp)) {
                        k.map_points[old_index] = None;
                    }
                }
            }
        }
        Ok(())
    }

    /// Removes the observation of `mp` by `kf`; a point left with fewer than 2 observations
    /// (ORB-SLAM2: `nObs <= 2` with stereo counted twice) is erased.
    pub fn erase_observation(&mut self, kf: KeyFrameId, mp: MapPointId) -> Result<()> {
        let p = self.map_point_mut(mp)?;
        let Some(index) = p.observations.remove(&kf) else {
            return Ok(());
        };
        let remaining = p.observations.len();
        let ref_kf = p.ref_kf;
        if ref_kf == kf {
            if let Some((&first, _)) = p.observations.iter().next() {
                p.ref_kf = first;
            }
        }
        if let Ok(k) = self.keyframe_mut(kf) {
            if let Some(slot) = k.map_points.get_mut(index) {
                if *slot == Some(mp) {
                    *slot = None;
                }
            }
        }
        if remaining < 2 {
            self.erase_map_point(mp)?;
        }
        Ok(())
    }

    /// Erases a map point and every observation of it.
    pub fn erase_map_point(&mut self, mp: MapPointId) -> Result<()> {
        let p = self
            .points
            .get_mut(mp.0 as usize)
            .and_then(Option::take)
            .ok_or(SlamError::UnknownMapPoint(mp))?;
        for (kf, index) in p.observations {
            if let Ok(k) = self.keyframe_mut(kf) {
                if k.map_points.get(index) == Some(&Some(mp)) {
                    k.map_points[index] = None;
                }
            }
        }
        Ok(())
    }

    /// Replaces map point `old` by `new` everywhere (fusion of duplicates): observations of
    /// `old` in keyframes that do not see `new` move to `new`; the counters are summed.
    pub fn replace_map_point(&mut self, old: MapPointId, new: MapPointId) -> Result<()> {
        if old == new {
            return Ok(());
        }
        self.map_point(new)?;
        let p = self
            .points
            .get_mut(old.0 as usize)
            .and_then(Option::take)
            .ok_or(SlamError::UnknownMapPoint(old))?;
        for (&kf, &index) in &p.observations {
            let sees_new = self.map_point(new)?.observations.contains_key(&kf);
            if sees_new {
                if let Ok(k) = self.keyframe_mut(kf) {
                    if k.map_points.get(index) == Some(&Some(old)) {
                        k.map_points[index] = None;
                    }
                }
            } else {
                if let Ok(k) = self.keyframe_mut(kf) {
                    if let Some(slot) = k.map_points.get_mut(index) {
                        *slot = None;
                    }
                }
                self.add_observation(kf, index, new)?;
            }
        }
        let q = self.map_point_mut(new)?;
        q.visible += p.visible;
        q.found += p.found;
        self.compute_descriptor(new)?;
        self.update_normal_and_depth(new)?;
        Ok(())
    }

    /// Recomputes the mean viewing direction and the scale-invariance range of `mp`.
    pub fn update_normal_and_depth(&mut self, mp: MapPointId) -> Result<()> {
        let p = self.map_point(mp)?;
        let p_w = p.p_w;
        let mut normal = Vec3::zeros();
        let mut n = 0usize;
        for &kf in p.observations.keys() {
            let o = self.keyframe(kf)?.camera_center();
            let ray = p_w - o;
            if ray.norm() > 0.0 {
                normal += ray.normalize();
                n += 1;
            }
        }
        let ref_kf = self.keyframe(p.ref_kf)?;
        let dist = (p_w - ref_kf.camera_center()).norm();
        let level = p
            .observations
            .get(&p.ref_kf)
            .and_then(|&i| ref_kf.features.keypoints.get(i))
            .map_or(0, |k| u32::from(k.octave));
        let (min_distance, max_distance) = if self.pyramid.n_levels > 1 {
            let max = dist * self.pyramid.scale(level);
            (max / self.pyramid.scale(self.pyramid.n_levels - 1), max)
        } else {
            (dist / SINGLE_SCALE_RANGE, dist * SINGLE_SCALE_RANGE)
        };
        let p = self.map_point_mut(mp)?;
        if n > 0 && normal.norm() > 0.0 {
            p.normal = normal.normalize();
        }
        p.max_distance = max_distance;
        p.min_distance = min_distance;
        Ok(())
    }

    /// Sets the descriptor of `mp` to the medoid of its observations' descriptors.
    pub fn compute_descriptor(&mut self, mp: MapPointId) -> Result<()> {
        let p = self.map_point(mp)?;
        let mut descs = Vec::with_capacity(p.observations.len());
        for (&kf, &i) in &p.observations {
            if let Some(d) = self.keyframe(kf)?.features.descriptors.row(i) {
                descs.push(d);
            }
        }
        if let Some(best) = medoid(&descs) {
            let d = descs[best].to_owned_descriptor();
            self.map_point_mut(mp)?.descriptor = d;
        }
        Ok(())
    }

    /// Observations of `mp` counted as ORB-SLAM2 does: 2 for a stereo keypoint, 1 for a mono one.
    pub fn weighted_observations(&self, mp: &MapPoint) -> usize {
        mp.observations
            .iter()
            .map(|(&k, &i)| {
                match self
                    .keyframe(k)
                    .ok()
                    .and_then(|kf| kf.features.stereo.get(i).copied())
                {
                    Some(Some(_)) => 2,
                    _ => 1,
                }
            })
            .sum()
    }

    /// Predicted pyramid level of `mp` seen from distance `dist`.
    pub fn predict_scale(&self, mp: &MapPoint, dist: f64) -> u32 {
        let log_s = self.pyramid.log_scale();
        if log_s <= 0.0 || dist <= 0.0 {
            return 0;
        }
        let level = ((mp.max_distance / dist).ln() / log_s).ceil();
        level.clamp(0.0, f64::from(self.pyramid.n_levels - 1)) as u32
    }

    /// Recomputes the covisibility edges of `kf` from its map points' observations, updating
    /// both ends, and picks its spanning-tree parent on its first connection.
    pub fn update_connections(&mut self, kf: KeyFrameId) -> Result<()> {
        let mut counts: BTreeMap<KeyFrameId, usize> = BTreeMap::new();
        for mp in self.keyframe(kf)?.map_points.iter().flatten() {
            if let Ok(p) = self.map_point(*mp) {
                for &other in p.observations.keys() {
                    if other != kf {
                        *counts.entry(other).or_insert(0) += 1;
                    }
                }
            }
        }
        let mut connections: BTreeMap<KeyFrameId, usize> = counts
            .iter()
            .filter(|(_, &w)| w >= COVISIBILITY_MIN_WEIGHT)
            .map(|(&k, &w)| (k, w))
            .collect();
        if connections.is_empty() {
            // ORB-SLAM2: with no edge above the threshold, connect to the best keyframe alone.
            let best = counts
                .iter()
                .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(a.0)))
                .map(|(&k, &w)| (k, w));
            connections.extend(best);
        }
        // Remove stale reverse edges.
        let old: Vec<KeyFrameId> = self.keyframe(kf)?.connections.keys().copied().collect();
        for o in old {
            if !connections.contains_key(&o) {
                if let Ok(k) = self.keyframe_mut(o) {
                    k.connections.remove(&kf);
                    k.set_ordered();
                }
            }
        }
        for (&o, &w) in &connections {
            if let Ok(k) = self.keyframe_mut(o) {
                k.connections.insert(kf, w);
                k.set_ordered();
            }
        }
        let k = self.keyframe_mut(kf)?;
        k.connections = connections;
        k.set_ordered();
        if k.first_connection && kf.0 != 0 {
            // The best *older* covisible: in the threaded mode newer keyframes already share
            // points with `kf` when the mapper connects it, and a newer parent could close a
            // cycle (X → Y → X) that cuts both subtrees off the root. In ORB-SLAM2 every
            // covisible is older at this point (a keyframe enters the map when local mapping
            // processes it), so this is its rule; inline, the order is unchanged.
            if let Some(&(parent, _)) = k.ordered.iter().find(|(p, _)| *p < kf) {
                k.first_connection = false;
                k.parent = Some(parent);
                self.keyframe_mut(parent)?.children.insert(kf);
            }
        }
        Ok(())
    }

    /// Erases a keyframe (keyframe culling): its observations are removed, its covisibility
    /// edges dropped and its spanning-tree children re-parented.
    pub fn erase_keyframe(&mut self, kf: KeyFrameId) -> Result<()> {
        let k = self.keyframe(kf)?;
        let parent = k.parent;
        let children: Vec<KeyFrameId> = k.children.iter().copied().collect();
        let neighbours: Vec<KeyFrameId> = k.connections.keys().copied().collect();
        let points: Vec<MapPointId> = k.map_points.iter().flatten().copied().collect();
        for n in &neighbours {
            if let Ok(o) = self.keyframe_mut(*n) {
                o.connections.remove(&kf);
                o.set_ordered();
            }
        }
        for mp in points {
            if self.contains_point(mp) {
                self.erase_observation(kf, mp)?;
            }
        }
        // Re-parent the children: repeatedly attach the (child, candidate) pair of highest
        // covisibility weight, candidates starting as {parent} and growing with attached children.
        let mut candidates: BTreeSet<KeyFrameId> = parent.into_iter().collect();
        let mut orphans: BTreeSet<KeyFrameId> = children.into_iter().collect();
        while !orphans.is_empty() {
            let mut best: Option<(KeyFrameId, KeyFrameId, usize)> = None;
            for &c in &orphans {
                let ck = self.keyframe(c)?;
                for &cand in &candidates {
                    let w = ck.weight(cand);
                    if w > 0 && best.is_none_or(|b| w > b.2) {
                        best = Some((c, cand, w));
                    }
                }
            }
            let Some((c, cand, _)) = best else { break };
            self.keyframe_mut(c)?.parent = Some(cand);
            self.keyframe_mut(cand)?.children.insert(c);
            orphans.remove(&c);
            candidates.insert(c);
        }
        for c in orphans {
            self.keyframe_mut(c)?.parent = parent;
            if let Some(p) = parent {
                self.keyframe_mut(p)?.children.insert(c);
            }
        }
        if let Some(p) = parent {
            if let Ok(pk) = self.keyframe_mut(p) {
                pk.children.remove(&kf);
            }
        }
        self.keyframes[kf.0 as usize] = None;
        Ok(())
    }
}

/// Median depth (camera z) of the map points a keyframe observes (ORB-SLAM2
/// `ComputeSceneMedianDepth`); `None` without points in front.
pub fn scene_median_depth(map: &Map, kf: &KeyFrame) -> Option<f64> {
    let mut z: Vec<f64> = kf
        .map_points()
        .iter()
        .flatten()
        .filter_map(|m| map.map_point(*m).ok())
        .map(|p| kf.T_c_w.transform_point(&p.p_w).z)
        .filter(|z| z.is_finite() && *z > 0.0)
        .collect();
    if z.is_empty() {
        return None;
    }
    let mid = z.len() / 2;
    z.select_nth_unstable_by(mid, f64::total_cmp);
    Some(z[mid])
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector6;

    fn features(n: usize) -> FrameFeatures {
        FrameFeatures {
            keypoints: (0..n)
                .map(|i| Keypoint {
                    x: i as f32,
                    y: 0.0,
                    octave: (i % 3) as u8,
                    score: 1.0,
                    class: None,
                })
                .collect(),
            descriptors: Descriptors::Float {
                dim: 1,
                data: (0..n).map(|i| i as f32).collect(),
            },
            stereo: vec![None; n],
        }
    }

    fn pose_at(z: f64) -> Se3 {
        // Camera at (0, 0, z) looking along +z: T_c_w = T_w_c⁻¹.
        Se3::exp(&Vector6::new(0.0, 0.0, z, 0.0, 0.0, 0.0)).inverse()
    }

    /// Three keyframes; kf0–kf1 share 20 points, kf1–kf2 share 16, kf0–kf2 share 10.
    fn three_keyframes() -> (Map, [KeyFrameId; 3]) {
        let mut map = Map::new(ScalePyramid::new(1.2, 8).unwrap());
        let ids = [0, 1, 2].map(|i| {
            map.add_keyframe(i, i as f64, pose_at(i as f64), features(60))
                .unwrap()
        });
        let mut next = [0usize; 3];
        let mut share = |map: &mut Map, kfs: &[usize], n: usize| {
            for _ in 0..n {
                let p = Vec3::new(0.0, 0.0, 20.0);
                let k0 = kfs[0];
                let mp = map.add_map_point(p, ids[k0], next[k0]).unwrap();
                next[k0] += 1;
                for &k in &kfs[1..] {
                    map.add_observation(ids[k], next[k], mp).unwrap();
                    next[k] += 1;
                }
            }
        };
        share(&mut map, &[0, 1], 10);
        share(&mut map, &[0, 1, 2], 10);
        share(&mut map, &[1, 2], 6);
        for id in ids {
            map.update_connections(id).unwrap();
        }
        (map, ids)
    }

    #[test]
    fn covisibility_weights_threshold_and_order() {
        let (map, [a, b, c]) = three_keyframes();
        let kb = map.keyframe(b).unwrap();
        assert_eq!(kb.weight(a), 20);
        assert_eq!(kb.weight(c), 16);
        assert_eq!(kb.best_covisibles(1), vec![a]);
        // kf0–kf2 share only 10 < 15: not connected.
        assert_eq!(map.keyframe(a).unwrap().weight(c), 0);
        assert_eq!(map.keyframe(c).unwrap().covisibles(), &[(b, 16)]);
        // Spanning tree: kf1's parent is kf0 (best at first connection), kf2's is kf1.
        assert_eq!(map.keyframe(b).unwrap().parent(), Some(a));
        assert_eq!(map.keyframe(c).unwrap().parent(), Some(b));
        assert!(map.keyframe(a).unwrap().children().contains(&b));
    }

    #[test]
    fn observations_are_consistent_both_ways() {
        let (mut map, [a, b, _]) = three_keyframes();
        assert_eq!(map.num_map_points(), 26);
        let mp = map.keyframe(a).unwrap().map_points()[0].unwrap();
        assert_eq!(map.map_point(mp).unwrap().observations().len(), 2);
        // Removing one of two observations erases the point (fewer than 2 left).
        map.erase_observation(b, mp).unwrap();
        assert!(!map.contains_point(mp));
        assert_eq!(map.keyframe(a).unwrap().map_points()[0], None);
    }

    #[test]
    fn normal_depth_range_and_scale_prediction() {
        let (map, [a, _, _]) = three_keyframes();
        // A point at z = 20 seen by cameras at z = 0, 1 (first shared group): normal = +z.
        let mp = map.keyframe(a).unwrap().map_points()[0].unwrap();
        let p = map.map_point(mp).unwrap();
        assert!((p.normal - Vec3::z()).norm() < 1e-12);
        // Reference kf0 at distance 20, keypoint 0 at octave 0: d_max = 20, d_min = 20 / 1.2⁷.
        assert!((p.max_distance - 20.0).abs() < 1e-12);
        assert!((p.min_distance - 20.0 / 1.2_f64.powi(7)).abs() < 1e-9);
        assert_eq!(map.predict_scale(p, 20.0), 0);
        // At half the distance the point appears 2x larger: ⌈log 2 / log 1.2⌉ = 4.
        assert_eq!(map.predict_scale(p, 10.0), 4);
    }

    #[test]
    fn descriptor_is_the_medoid() {
        let (mut map, [a, b, c]) = three_keyframes();
        // Descriptors 59 (kf0), 52 (kf1), 50 (kf2): median distances 7, 2, 2 → the medoid is
        // 52 (ties go to the first observation in keyframe order), not the creator's 59.
        let mp = map.add_map_point(Vec3::new(0.0, 0.0, 5.0), a, 59).unwrap();
        map.add_observation(b, 52, mp).unwrap();
        map.add_observation(c, 50, mp).unwrap();
        map.compute_descriptor(mp).unwrap();
        assert_eq!(
            map.map_point(mp).unwrap().descriptor,
            Descriptor::Float(vec![52.0])
        );
    }

    #[test]
    fn erasing_a_keyframe_reparents_its_children() {
        let (mut map, [a, b, c]) = three_keyframes();
        map.erase_keyframe(b).unwrap();
        assert!(map.keyframe(b).is_err());
        // kf2 had parent kf1; the only candidate, kf0, is not connected to kf2 (weight 10 < 15),
        // so kf2 falls back to kf1's parent.
        assert_eq!(map.keyframe(c).unwrap().parent(), Some(a));
        assert!(map.keyframe(a).unwrap().children().contains(&c));
        // Points seen only by kf0 & kf1 are gone; points seen by all three remain.
        assert_eq!(map.num_map_points(), 10);
        for p in map.map_points() {
            assert!(!p.observations().contains_key(&b));
        }
    }

    #[test]
    fn replace_moves_observations() {
        let (mut map, [a, b, c]) = three_keyframes();
        let old = map.add_map_point(Vec3::new(0.0, 0.0, 5.0), c, 55).unwrap();
        let new = map.add_map_point(Vec3::new(0.0, 0.0, 5.0), a, 55).unwrap();
        map.add_observation(b, 55, new).unwrap();
        map.replace_map_point(old, new).unwrap();
        assert!(!map.contains_point(old));
        let p = map.map_point(new).unwrap();
        assert_eq!(p.num_observations(), 3);
        assert_eq!(map.keyframe(c).unwrap().map_points()[55], Some(new));
    }
}
