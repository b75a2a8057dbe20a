//! Run configuration files: the project's TOML (`configs/*.toml`: `[camera]`, `[slam]`,
//! `[orb]`) or an ORB-SLAM2 settings YAML (`Camera.fx` … `Camera.bf`, `ThDepth`,
//! `ORBextractor.*`), read into [`RunConfig`] and mapped onto [`SlamConfig`]
//! ([`RunConfig::apply`]).
//!
//! Without a `[camera]` table the rig is the sequence's `calib.txt` (P0 and the baseline from
//! P1). Unknown keys are errors naming the file and the key.

use std::path::Path;

use serde::{Deserialize, Serialize};
use ssp_datasets::kitti::KittiSequence;
use ssp_datasets::settings::read_orbslam_settings;
use ssp_features::DescriptorKind;
use ssp_geometry::{PinholeCamera, StereoRig};
use ssp_slam::matcher::MatchThresholds;
use ssp_slam::SlamConfig;

use crate::{bail, Context, Result};

/// ORB-SLAM2's KITTI extractor settings (`KITTI00-02.yaml`: nFeatures 2000, scaleFactor 1.2,
/// nLevels 8), the defaults of the `[orb]` table.
pub const ORB_FEATURES: u32 = 2000;
/// See [`ORB_FEATURES`].
pub const ORB_SCALE: f64 = 1.2;
/// See [`ORB_FEATURES`].
pub const ORB_LEVELS: u32 = 8;

/// `[camera]` table of the TOML config (ORB-SLAM2's `Camera.*` entries).
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct CameraConfig {
    /// Focal length x (pixels).
    pub fx: f64,
    /// Focal length y (pixels).
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
    /// Baseline × fx (ORB-SLAM2 `Camera.bf`, pixel · metres).
    pub bf: f64,
    /// Image width (default: the sequence's).
    pub width: Option<u32>,
    /// Image height (default: the sequence's).
    pub height: Option<u32>,
}

/// `[slam]` table of the TOML config.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SlamTable {
    /// Frame rate (ORB-SLAM2 `Camera.fps`, the maximum frames between keyframes).
    pub fps: Option<f64>,
    /// Close/far threshold in baselines (ORB-SLAM2 `ThDepth`).
    pub th_depth: Option<f64>,
    /// Stereo keypoints needed to initialise (ORB-SLAM2: 500), for `threshold_features`
    /// keypoints when that is on.
    pub min_init_points: Option<usize>,
    /// The feature count the point-count thresholds (`min_init_points`, the keyframe decision's
    /// close points) are given for; they scale to each frame's keypoints
    /// ([`SlamConfig::threshold_feature_count`]). Default: 2000 (ORB-SLAM2's) for the learned
    /// extractors, 0 (absolute counts, ORB-SLAM2's behaviour) for ORB; 0 turns scaling off.
    pub threshold_features: Option<usize>,
    /// Threaded mode: each frame waits for local mapping to finish the last keyframe
    /// (`true`, the offline default; [`SlamConfig::wait_for_mapper`]) or tracks on while the
    /// mapper works, interrupting its BA for a new keyframe (`false`, ORB-SLAM2's policy; the
    /// default of `--realtime`).
    pub wait_for_mapper: Option<bool>,
    /// Loose descriptor threshold of the projection-guided searches (ORB-SLAM2 `TH_HIGH`;
    /// default: ORB 100 bits, SuperPoint 0.9 in L2).
    pub match_high: Option<f32>,
    /// Strict descriptor threshold of the unguided searches (ORB-SLAM2 `TH_LOW`; default: ORB
    /// 50 bits, SuperPoint 0.7 in L2).
    pub match_low: Option<f32>,
    /// The monocular initialiser's matching: `"ratio"` (the default: ORB-SLAM2's nearest
    /// neighbour with the 0.9 ratio test) or `"mutual"` (mutual nearest neighbours, no ratio
    /// test; measured worse, see [`ssp_slam::InitMatching`]).
    pub init_matching: Option<InitMatchingName>,
    /// How local mapping's bundle adjustment iterates: `"orb-slam2"` (the default: 5
    /// iterations with the Huber kernel, outliers out, 10 more) or `"orb-slam3"` (one pass of
    /// 10 with the kernel), [`ssp_slam::LocalBaSchedule`].
    pub local_ba: Option<LocalBaName>,
    /// Dynamic-point rejection ([`ssp_slam::semantic`]): `"dynamic"` removes the keypoints of
    /// `movable_classes` from every frame (they neither track nor make map points), `"off"`
    /// keeps them. Default: `dynamic` for a model with a semantic head (`ssp`), `off` for the
    /// others; `dynamic` with a model without one says so once and runs unfiltered.
    pub semantic_filter: Option<SemanticFilterName>,
    /// The classes `semantic_filter = "dynamic"` removes, by the model's class names
    /// (case-insensitive; default `["Car", "Pedestrian", "Bicyclist"]`).
    pub movable_classes: Option<Vec<String>>,
}

/// The names of [`SlamTable::semantic_filter`] (and of `ssp run --semantic-filter`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SemanticFilterName {
    /// Keep every keypoint.
    Off,
    /// Remove the movable classes' keypoints.
    Dynamic,
}

impl SemanticFilterName {
    /// The name in configs and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            Self::Off => "off",
            Self::Dynamic => "dynamic",
        }
    }
}

/// The names of [`SlamTable::local_ba`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
pub enum LocalBaName {
    /// [`ssp_slam::LocalBaSchedule::OrbSlam2`].
    #[serde(rename = "orb-slam2")]
    OrbSlam2,
    /// [`ssp_slam::LocalBaSchedule::OrbSlam3`].
    #[serde(rename = "orb-slam3")]
    OrbSlam3,
}

/// The names of [`SlamTable::init_matching`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum InitMatchingName {
    /// [`ssp_slam::InitMatching::RatioTest`].
    Ratio,
    /// [`ssp_slam::InitMatching::MutualNearest`].
    Mutual,
}

impl SlamTable {
    /// The descriptor thresholds `match_high` / `match_low` over the defaults of `kind`
    /// ([`MatchThresholds::for_kind`]); `None` when neither is set. Errors unless
    /// `0 < low ≤ high`.
    pub fn thresholds(&self, kind: DescriptorKind) -> Result<Option<MatchThresholds>> {
        if self.match_high.is_none() && self.match_low.is_none() {
            return Ok(None);
        }
        let default = MatchThresholds::for_kind(kind);
        let th = MatchThresholds {
            high: self.match_high.unwrap_or(default.high),
            low: self.match_low.unwrap_or(default.low),
        };
        if !(th.low > 0.0 && th.low <= th.high) {
            bail!(
                "[slam] match_low = {} and match_high = {}: need 0 < match_low <= match_high",
                th.low,
                th.high
            );
        }
        Ok(Some(th))
    }
}

/// `[orb]` table of the TOML config (ORB-SLAM2's `ORBextractor.*`).
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct OrbTable {
    /// Features per image (also the SuperPoint top-k when `--top-k` is not given).
    pub n_features: Option<u32>,
    /// Pyramid scale factor.
    pub scale_factor: Option<f64>,
    /// Pyramid levels.
    pub n_levels: Option<u32>,
}

/// The project's TOML run configuration (`configs/KITTI00-02.toml` and friends).
#[derive(Debug, Clone, Default, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// Camera; absent = the sequence's calib.txt.
    pub camera: Option<CameraConfig>,
    /// SLAM parameters.
    pub slam: Option<SlamTable>,
    /// ORB extractor parameters.
    pub orb: Option<OrbTable>,
}

impl RunConfig {
    /// Reads a TOML config or an ORB-SLAM2 settings YAML (by extension `.yaml` / `.yml`).
    pub fn read(path: &Path) -> Result<Self> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        if matches!(ext.as_deref(), Some("yaml") | Some("yml")) {
            let s = read_orbslam_settings(path)
                .with_context(|| format!("cannot read ORB-SLAM2 settings {}", path.display()))?;
            let Some(bf) = s.bf else {
                bail!(
                    "{}: no Camera.bf: a stereo run needs the baseline",
                    path.display()
                );
            };
            let nonzero = |v: u32| (v > 0).then_some(v);
            return Ok(Self {
                camera: Some(CameraConfig {
                    fx: s.fx,
                    fy: s.fy,
                    cx: s.cx,
                    cy: s.cy,
                    bf,
                    width: nonzero(s.width),
                    height: nonzero(s.height),
                }),
                slam: Some(SlamTable {
                    fps: Some(s.fps),
                    th_depth: s.th_depth,
                    min_init_points: None,
                    threshold_features: None,
                    wait_for_mapper: None,
                    match_high: None,
                    match_low: None,
                    init_matching: None,
                    local_ba: None,
                    semantic_filter: None,
                    movable_classes: None,
                }),
                orb: Some(OrbTable {
                    n_features: s.n_features,
                    scale_factor: s.scale_factor,
                    n_levels: s.n_levels,
                }),
            });
        }
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read config {}", path.display()))?;
        toml::from_str(&text).with_context(|| format!("invalid config {}", path.display()))
    }

    /// A value of the `[orb]` table, or `default`.
    pub fn orb_value<T: Copy>(&self, f: impl Fn(&OrbTable) -> Option<T>, default: T) -> T {
        self.orb.as_ref().and_then(f).unwrap_or(default)
    }

    /// The rig: the `[camera]` table (image size from the sequence if absent) or the sequence's.
    pub fn rig(&self, seq: &KittiSequence) -> Result<StereoRig> {
        match &self.camera {
            Some(c) => {
                let cam = PinholeCamera::new(
                    c.fx,
                    c.fy,
                    c.cx,
                    c.cy,
                    c.width.unwrap_or(seq.camera.width),
                    c.height.unwrap_or(seq.camera.height),
                )?;
                Ok(StereoRig::new(cam, c.bf / c.fx)?)
            }
            None => match &seq.rig {
                Some(r) => Ok(*r),
                None => bail!(
                    "{}: calib.txt has no right camera (P1) and the config no [camera]: cannot \
                     run stereo",
                    seq.dir.display()
                ),
            },
        }
    }

    /// Maps the `[slam]` table onto `config` (frame rate, close-point depth, initialisation
    /// points, descriptor thresholds for descriptors of `kind`).
    pub fn apply(&self, config: &mut SlamConfig, kind: DescriptorKind) -> Result<()> {
        if let Some(s) = &self.slam {
            if let Some(v) = s.fps {
                config.fps = v;
            }
            if let Some(v) = s.th_depth {
                config.th_depth_baselines = v;
            }
            if let Some(v) = s.min_init_points {
                config.min_init_points = v;
            }
            if let Some(v) = s.threshold_features {
                config.threshold_feature_count = (v > 0).then_some(v);
            }
            if let Some(v) = s.wait_for_mapper {
                config.wait_for_mapper = v;
            }
            if let Some(v) = s.init_matching {
                config.init_matching = match v {
                    InitMatchingName::Ratio => ssp_slam::InitMatching::RatioTest,
                    InitMatchingName::Mutual => ssp_slam::InitMatching::MutualNearest,
                };
            }
            if let Some(v) = s.local_ba {
                config.local_ba = match v {
                    LocalBaName::OrbSlam2 => ssp_slam::LocalBaSchedule::OrbSlam2,
                    LocalBaName::OrbSlam3 => ssp_slam::LocalBaSchedule::OrbSlam3,
                };
            }
            config.thresholds = s.thresholds(kind)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slam_table_thresholds_override_the_defaults_and_reject_bad_pairs() {
        let t: SlamTable = toml::from_str("match_low = 0.8").unwrap();
        let th = t.thresholds(DescriptorKind::Float).unwrap().unwrap();
        assert_eq!((th.high, th.low), (0.9, 0.8));
        let t: SlamTable = toml::from_str("match_high = 120").unwrap();
        let th = t.thresholds(DescriptorKind::Binary).unwrap().unwrap();
        assert_eq!((th.high, th.low), (120.0, 50.0));
        let none: SlamTable = toml::from_str("fps = 10.0").unwrap();
        assert_eq!(none.thresholds(DescriptorKind::Float).unwrap(), None);
        // low above the default high (0.9)
        let bad: SlamTable = toml::from_str("match_low = 1.2").unwrap();
        let e = bad
            .thresholds(DescriptorKind::Float)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("match_low = 1.2") && e.contains("match_high = 0.9"),
            "{e}"
        );
    }

    #[test]
    fn init_matching_is_the_ratio_test_unless_the_config_says_mutual() {
        let rig = StereoRig::new(
            PinholeCamera::new(700.0, 700.0, 600.0, 180.0, 1241, 376).unwrap(),
            0.5,
        )
        .unwrap();
        let pyramid = ssp_slam::ScalePyramid::new(1.0, 1).unwrap();
        let mut config = SlamConfig::new(rig, pyramid);
        assert_eq!(config.init_matching, ssp_slam::InitMatching::RatioTest);
        let read = |text: &str| RunConfig {
            slam: Some(toml::from_str(text).unwrap()),
            ..RunConfig::default()
        };
        read("init_matching = \"mutual\"")
            .apply(&mut config, DescriptorKind::Float)
            .unwrap();
        assert_eq!(config.init_matching, ssp_slam::InitMatching::MutualNearest);
        read("init_matching = \"ratio\"")
            .apply(&mut config, DescriptorKind::Float)
            .unwrap();
        assert_eq!(config.init_matching, ssp_slam::InitMatching::RatioTest);
        // The local BA schedule: ORB-SLAM2's by default, ORB-SLAM3's on request.
        assert_eq!(config.local_ba, ssp_slam::LocalBaSchedule::OrbSlam2);
        read("local_ba = \"orb-slam3\"")
            .apply(&mut config, DescriptorKind::Float)
            .unwrap();
        assert_eq!(config.local_ba, ssp_slam::LocalBaSchedule::OrbSlam3);
        assert!(toml::from_str::<SlamTable>("local_ba = \"g2o\"").is_err());
        let e = toml::from_str::<SlamTable>("init_matching = \"nearest\"").unwrap_err();
        assert!(e.to_string().contains("nearest"), "{e}");
    }

    #[test]
    fn the_shipped_configs_parse_and_unknown_keys_are_refused() {
        let dir = ssp_testdata::repo_root().join("configs");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "toml") {
                RunConfig::read(&p).unwrap();
                n += 1;
            }
        }
        assert!(n >= 3, "{n} configs in {}", dir.display());
        let tmp = tempfile::tempdir().unwrap();
        let bad = tmp.path().join("bad.toml");
        std::fs::write(&bad, "[slam]\nfsp = 10.0\n").unwrap();
        let e = crate::error_chain(&RunConfig::read(&bad).unwrap_err());
        assert!(e.contains("bad.toml") && e.contains("fsp"), "{e}");
    }
}
