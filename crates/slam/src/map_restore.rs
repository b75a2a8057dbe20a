//! Starting the system from a saved map ([`System::from_map`]): ORB-SLAM2's "load map, then
//! localise or keep mapping".
//!
//! What a running system holds beside the [`Map`] itself, and how it is rebuilt here:
//! - **covisibility graph and spanning tree**: rebuilt by [`crate::map_io::load`] (each keyframe
//!   is connected on insertion, its parent is its strongest covisible earlier keyframe, and
//!   every keyframe's covisibility is recomputed at the end), so nothing is left to do;
//! - **keyframe database** (bag of words, inverted index): filled by [`System::enable_back_end`]
//!   with every keyframe of the map, `v_k = BoW(descriptors of k)` (TF-IDF weights of the
//!   vocabulary), so that relocalisation and loop detection see the loaded keyframes;
//! - **grid indexes**: a keyframe's cell grid (64 × 48 cells, ORB-SLAM2) is built from its
//!   keypoints each time a search needs it (fusion, loop closing), and a frame's grid by
//!   [`crate::frame::Frame::new`]: there is no stored grid to rebuild;
//! - **tracking state**: the system starts `Lost` with no reference keyframe, no last frame and
//!   no velocity, so the first frame goes through the back end's bag-of-words relocalisation
//!   (`relocalisation`: BoW candidates → EPnP RANSAC → pose optimisation, ≥ 50
//!   inliers), exactly as a frame after a tracking failure; its pose is then in the loaded
//!   map's world frame (the first camera of the run that saved it). Frames before the first
//!   successful relocalisation are `Lost` at the identity.
//!
//! Modes ([`LoadedMapMode`]):
//! - `LocalizationOnly` (ORB-SLAM2's localisation mode): tracking by motion model, reference
//!   keyframe and local map against the loaded map, but no keyframe is ever inserted, so local
//!   mapping and loop closing stay idle and the map is not changed (apart from the map points'
//!   visible/found counters that tracking updates);
//! - `ContinueMapping`: the normal system on top of the loaded map: new keyframes are added
//!   (their ids follow the loaded ones), local mapping may cull loaded keyframes, loop closing
//!   may close loops onto them.
//!
//! **Partial**: ORB-SLAM2's localisation mode also runs visual odometry from the last frame's
//! own stereo points when fewer than 10 map points are matched; here such a frame is `Lost`
//! and relocalised again. A system without a vocabulary cannot relocalise, so its first frame
//! never tracks; the CLI refuses `--load-map` without one.

use crate::contention::LockRole;
use crate::map::Map;
use crate::shared::MapState;
use crate::system::{System, TrackState};
use crate::{Result, SlamError};
use ssp_features::Extractor;

/// What the system does with a loaded map.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoadedMapMode {
    /// Track against the map only; no keyframe is inserted (ORB-SLAM2 localisation mode).
    LocalizationOnly,
    /// Keep mapping: new keyframes extend the loaded map.
    ContinueMapping,
}

impl<E: Extractor> System<E> {
    /// A system that starts on a loaded map (see the module doc). The map's pyramid must be
    /// the configuration's, and the map must hold at least one keyframe. Call
    /// [`System::enable_back_end`] afterwards: the first frame is found by relocalisation.
    pub fn from_map(
        config: crate::SlamConfig,
        extractor: E,
        map: Map,
        mode: LoadedMapMode,
    ) -> Result<Self> {
        Self::new(config, extractor)?.load_map(map, mode)
    }
}

impl<E> System<E> {
    /// Puts a fresh system (no frame tracked yet) on `map`, replacing its empty map; see
    /// [`System::from_map`] (which is `System::new` then this). For systems fed precomputed
    /// features ([`System::without_extractor`]).
    pub fn load_map(mut self, map: Map, mode: LoadedMapMode) -> Result<Self> {
        if map.pyramid != self.config.pyramid {
            return Err(SlamError::BadInput(format!(
                "loaded map: its scale pyramid ({:?}) is not this run's ({:?})",
                map.pyramid, self.config.pyramid
            )));
        }
        if map.num_keyframes() == 0 {
            return Err(SlamError::BadInput(
                "loaded map: it holds no keyframe, nothing to localise against".into(),
            ));
        }
        if self.n_frames > 0 {
            return Err(SlamError::BadInput(
                "a map can only be loaded into a system that has not tracked yet".into(),
            ));
        }
        // Sequence number of the next keyframe: after every id the loaded map uses.
        let n_keyframes = map
            .keyframes()
            .map(|k| k.id.0)
            .max()
            .map_or(0, |m| m.saturating_add(1));
        {
            let mut st = self.shared.lock_as(LockRole::Report)?;
            *st = MapState::new(map);
            st.n_keyframes_created = n_keyframes;
        }
        self.state = TrackState::Lost;
        self.localization_only = mode == LoadedMapMode::LocalizationOnly;
        Ok(self)
    }
}

impl<E> System<E> {
    /// Whether keyframe insertion is off (a loaded map in localisation-only mode).
    pub fn is_localization_only(&self) -> bool {
        self.localization_only
    }

    /// Adds every keyframe of the map to the back end's keyframe database (bags of words
    /// computed once per keyframe). A no-op without a back end or on an empty map.
    pub(crate) fn index_map_keyframes(&mut self) -> Result<()> {
        let Some(back_end) = self.back_end.as_mut() else {
            return Ok(());
        };
        let st = self.shared.lock_as(LockRole::Report)?;
        let ids: Vec<_> = st.map.keyframes().map(|k| k.id).collect();
        for kf in ids {
            if back_end.closer.places.get(kf).is_none() {
                back_end.closer.places.insert(&st.map, kf)?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SlamConfig;
    use crate::map::ScalePyramid;
    use ssp_geometry::{PinholeCamera, StereoRig};

    fn config(pyramid: ScalePyramid) -> SlamConfig {
        let cam = PinholeCamera {
            fx: 500.0,
            fy: 500.0,
            cx: 320.0,
            cy: 240.0,
            width: 640,
            height: 480,
        };
        SlamConfig::new(
            StereoRig {
                left: cam,
                baseline: 0.5,
            },
            pyramid,
        )
    }

    #[test]
    fn empty_or_foreign_maps_are_refused() {
        let orb = ScalePyramid::new(1.2, 8).unwrap();
        let sp = ScalePyramid::new(1.0, 1).unwrap();
        let kind = crate::DescriptorKind::Binary;
        let e = System::without_extractor(config(orb.clone()), kind)
            .unwrap()
            .load_map(Map::new(orb.clone()), LoadedMapMode::LocalizationOnly)
            .err()
            .unwrap();
        assert!(e.to_string().contains("no keyframe"), "{e}");
        let e = System::without_extractor(config(sp), kind)
            .unwrap()
            .load_map(Map::new(orb), LoadedMapMode::ContinueMapping)
            .err()
            .unwrap();
        assert!(e.to_string().contains("scale pyramid"), "{e}");
    }
}
