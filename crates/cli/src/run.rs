//! `ssp run`: stereo SLAM ([`ssp_slam::System`]) over a KITTI-format sequence folder.
//!
//! ```text
//! ssp run SEQUENCE_DIR [--config configs/KITTI00-02.toml | ORB-SLAM2.yaml] [--mode stereo|mono]
//!         [--arch orb|sp-v1|sp|ssp] [--weights FILE] [--out DIR] [--deterministic] [--seed S]
//!         [--max-frames N] [--rerun FILE.rrd | --rerun-connect ADDR | --spawn]
//!         [--save-map FILE] [--load-map FILE [--localization-only]] [--json]
//! ```
//!
//! Writes
//! - `OUT/trajectory.txt`: KITTI format, one pose per input frame, `T_w_c` of the left camera
//!   (the row-major top 3×4 of the 4×4 camera → world matrix). A frame that could not be
//!   tracked (lost, not initialised, unusable input) repeats the last known pose and is listed
//!   in `stats.json`;
//! - `OUT/keyframes.txt`: TUM format (`t tx ty tz qx qy qz qw`) of the keyframes left in the
//!   map, with the sequence's `times.txt` timestamps;
//! - `OUT/frames.csv`: per input frame its state, inliers, whether it made a keyframe and the
//!   milliseconds per component (what `ssp view` plots);
//! - `OUT/stats.json` (written last and atomically, so its presence marks a finished run):
//!   frames, keyframes, map points, lost frames, and per component the mean and median
//!   milliseconds per frame, plus the model used (`model`), the ground-truth file (`gt_poses`),
//!   the recording and the saved map when asked for.
//!
//! The model: without `--arch` the project's default learned model, [`default_model`]: the
//! shipped `ssp` model (`models/ssp*/*.safetensors` in a folder marked by a `SHIPPED` file)
//! once one exists, else `sp-v1` with Magic
//! Leap's shared weights; the run says which it used.
//!
//! The camera comes from `--config` (the project's TOML, see `configs/`, or an ORB-SLAM2
//! settings YAML with `Camera.fx` … `Camera.bf`, `ThDepth`) or, without it or when the TOML has
//! no `[camera]` table, from the sequence's `calib.txt` (P0 and the baseline from P1).
//!
//! Visualisation (`--rerun`, `--rerun-connect`, `--spawn`) goes through [`crate::viz`]; it
//! needs the `rerun` cargo feature. Map files are [`ssp_slam::map_io`]'s; a map made with
//! another extractor (name and weights file) or vocabulary is refused.
//!
//! Relocalisation and loop closing need a bag-of-words vocabulary: `--vocab FILE`, by default
//! `vocab/<arch>.bin` when the project ships one (`orb`, `sp-v1`) and, for a trained `sp`/`ssp`
//! model, the `vocab.bin` beside its weights (built with them; [`default_vocabulary`]);
//! `--no-loop-closing` keeps
//! relocalisation only. `stats.json` then lists `loops` (keyframe id pairs `[current, loop]`),
//! `loop_frames` (the same as frame indices), `relocalisations` and `recoveries` (frames
//! tracked again by bag of words / by the motion-model prediction after an outage).
//!
//! `--mode mono` runs the monocular SLAM ([`ssp_slam::System::track_mono`]) on the left images
//! (`image_0`, or the raw layout's `*.jpg`; the camera is the config's, else calib.txt's P0 or
//! cam.txt); its trajectory has an arbitrary scale (evaluate with `--align sim3`) and the
//! frames before initialisation repeat the identity. Loop closing is off in the monocular
//! mode (only SE(3) loop closing exists; relocalisation stays on with a vocabulary).
//!
//! **Partial**: `--seed` seeds libtorch (the extractors are
//! deterministic on the CPU; in the threaded mode runs differ through thread timing).
//!
//! `--load-map FILE` starts on a saved map ([`ssp_slam::map_restore`]): the first frame is
//! relocalised in it by bag of words (a vocabulary is needed), then tracking goes on against
//! it; with `--localization-only` no keyframe is inserted, else mapping continues.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use ssp_datasets::kitti::KittiSequence;
use ssp_datasets::settings::read_orbslam_settings;
use ssp_datasets::trajectory::{write_kitti, write_tum};
use ssp_features::baselines::OrbExtractor;
use ssp_features::{DescriptorKind, Extractor, Features, GrayImage, Keypoint};
use ssp_geometry::{PinholeCamera, Se3, StereoRig};
use ssp_slam::map_io::{self, MapHeader};
use ssp_slam::matcher::MatchThresholds;
use ssp_slam::{
    FrameTiming, LoadedMapMode, Map, MapPointId, ScalePyramid, SlamConfig, SlamError, System,
    TrackState,
};

use crate::extract::{ArchArg, ExtractorArgs, DEFAULT_SP_V1_WEIGHTS};
use crate::viz::{self, FrameRecord, MapSnapshot, Target, Visualizer};

/// ORB-SLAM2's KITTI extractor settings (`KITTI00-02.yaml`: nFeatures 2000, scaleFactor 1.2,
/// nLevels 8), the defaults of the `[orb]` table.
const ORB_FEATURES: u32 = 2000;
/// See [`ORB_FEATURES`].
const ORB_SCALE: f64 = 1.2;
/// See [`ORB_FEATURES`].
const ORB_LEVELS: u32 = 8;
/// SuperPoint detects at one scale: a one-level pyramid.
const SINGLE_SCALE: f64 = 1.0;

/// Tracking mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Mode {
    /// Rectified stereo (KITTI image_0 / image_1).
    Stereo,
    /// Monocular (the left images only; ORB-SLAM2's two-view initialisation).
    Mono,
}

/// Baseline given to the rig of a monocular run without a stereo calibration: only the left
/// camera is used, the value only has to be valid (positive).
const MONO_NOMINAL_BASELINE: f64 = 1.0;

/// Arguments of `ssp run`.
#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// Sequence folder (KITTI odometry `sequences/NN` or raw layout).
    pub sequence: PathBuf,
    /// Settings: the project's TOML (configs/*.toml) or an ORB-SLAM2 settings YAML. Default:
    /// the camera of the sequence's calib.txt and ORB-SLAM2's KITTI parameters.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Sensor mode: stereo (default) or mono (left images).
    #[arg(long, value_enum, default_value = "stereo")]
    pub mode: Mode,
    /// Extractor: orb, sp-v1, sp, ssp. Default: the project's default learned model (the
    /// shipped ssp model, or sp-v1 with the shared weights while none is shipped).
    #[arg(long, value_enum)]
    pub arch: Option<ArchArg>,
    /// Weights file (sp, ssp: default the shipped models/<arch>*/ weights; sp-v1: the shared
    /// Magic Leap weights).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Output folder.
    #[arg(long, default_value = "run-out")]
    pub out: PathBuf,
    /// Deterministic mode: local mapping inline after each keyframe (identical trajectories
    /// for the same input and seed) instead of in its own thread.
    #[arg(long)]
    pub deterministic: bool,
    /// Seed of libtorch's random generators.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Process only the first N frames.
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Ground-truth poses file (default: the layout's, e.g. ../../poses/NN.txt); recorded in
    /// the stats and drawn in the recording.
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Device of the SuperPoint network: cpu, cuda, cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Precision of the SuperPoint network: f32, bf16 (CPU AMX/AVX-512 or CUDA), f16 (CUDA),
    /// int8 (CPU, oneDNN; needs --int8-scales except for sp-v1). ORB takes only f32.
    #[arg(long, default_value = "f32")]
    pub precision: String,
    /// Activation scales for --precision int8 (from `ssp weights calibrate`). Default for
    /// sp-v1: models/int8/sp-v1.scales.json.
    #[arg(long)]
    pub int8_scales: Option<PathBuf>,
    /// Keep at most K SuperPoint keypoints (default: the config's `n_features`).
    #[arg(long)]
    pub top_k: Option<usize>,
    /// SuperPoint keypoint confidence threshold (default: a trained model's own, from the
    /// `extractor.toml` beside its weights, else Magic Leap's 0.015; small images such as the
    /// 416x128 KITTI raw sample give fewer than ORB-SLAM2's 100 keypoints with 0.015).
    #[arg(long)]
    pub detection_threshold: Option<f32>,
    /// Save a Rerun recording to this .rrd file (needs the `rerun` feature).
    #[arg(long, value_name = "FILE.rrd", conflicts_with_all = ["rerun_connect", "spawn"])]
    pub rerun: Option<PathBuf>,
    /// Stream to a running Rerun viewer, e.g. rerun+http://127.0.0.1:9876/proxy.
    #[arg(long, value_name = "ADDR", conflicts_with = "spawn")]
    pub rerun_connect: Option<String>,
    /// Spawn the Rerun viewer (`rerun` on PATH) and stream to it.
    #[arg(long)]
    pub spawn: bool,
    /// Save the final map to this file (versioned binary with checksum).
    #[arg(long, value_name = "FILE")]
    pub save_map: Option<PathBuf>,
    /// Start from a saved map (made with the same extractor, weights and vocabulary).
    #[arg(long, value_name = "FILE")]
    pub load_map: Option<PathBuf>,
    /// Bag-of-words vocabulary for relocalisation and loop closing (default: `vocab/<arch>.bin`
    /// of the project for orb and sp-v1, the `vocab.bin` beside the weights for sp and ssp,
    /// when it exists; without one, neither runs).
    #[arg(long, value_name = "FILE")]
    pub vocab: Option<PathBuf>,
    /// Keep relocalisation but do not detect or close loops.
    #[arg(long)]
    pub no_loop_closing: bool,
    /// With --load-map: track against the loaded map without adding keyframes.
    #[arg(long, requires = "load_map")]
    pub localization_only: bool,
    /// Print the stats as one JSON object on stdout instead of the summary line.
    #[arg(long)]
    pub json: bool,
}

impl RunArgs {
    /// Where the recording goes, if anywhere.
    pub fn viz_target(&self) -> Option<Target> {
        match (&self.rerun, &self.rerun_connect, self.spawn) {
            (Some(f), _, _) => Some(Target::File(f.clone())),
            (None, Some(a), _) => Some(Target::Connect(a.clone())),
            (None, None, true) => Some(Target::Spawn),
            (None, None, false) => None,
        }
    }
}

/// The project root as seen by this build (`crates/cli/../..`): relative default paths are
/// looked up in the current folder first, then here.
const PROJECT_ROOT: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");

/// A project-relative path: as given if it exists from the current folder, else under the
/// project root of this build (so `ssp` works from any folder of a built tree).
pub fn project_path(rel: &str) -> PathBuf {
    let p = PathBuf::from(rel);
    if p.exists() || p.is_absolute() {
        p
    } else {
        Path::new(PROJECT_ROOT).join(rel)
    }
}

/// The extractor a run uses and why.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ModelChoice {
    /// Architecture.
    #[serde(serialize_with = "arch_name")]
    pub arch: ArchArg,
    /// Weights file (none for ORB).
    pub weights: Option<PathBuf>,
    /// Where the choice came from, for the user.
    pub source: String,
}

fn arch_name<S: serde::Serializer>(a: &ArchArg, s: S) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_str(arch_str(*a))
}

/// The command-line name of an architecture.
pub fn arch_str(a: ArchArg) -> &'static str {
    match a {
        ArchArg::SpV1 => "sp-v1",
        ArchArg::Sp => "sp",
        ArchArg::Ssp => "ssp",
        ArchArg::Orb => "orb",
        ArchArg::Sift => "sift",
    }
}

/// Marker file of a model folder whose weights are released for use (one line: which run, and
/// its evaluation). Training writes weight snapshots into its folder while it runs; only a
/// folder holding this marker counts as shipped, so a run in progress is never the default.
pub const SHIPPED_MARKER: &str = "SHIPPED";

/// The trained weights shipped under `models_dir` for an architecture: the first
/// `*.safetensors` (not a training checkpoint) in the folders `models_dir/<arch>*` that hold a
/// [`SHIPPED_MARKER`], taking the folder named exactly `<arch>` first, then the others in name
/// order.
pub fn shipped_weights(models_dir: &Path, arch: &str) -> Option<PathBuf> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(models_dir)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.join(SHIPPED_MARKER).is_file()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with(arch))
        })
        .collect();
    dirs.sort_by_key(|d| {
        (
            d.file_name().and_then(|n| n.to_str()) != Some(arch),
            d.clone(),
        )
    });
    dirs.into_iter().find_map(|d| {
        let mut files: Vec<PathBuf> = std::fs::read_dir(&d)
            .ok()?
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.extension().is_some_and(|e| e == "safetensors")
                    && p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| !n.starts_with("checkpoint"))
            })
            .collect();
        files.sort();
        files.into_iter().next()
    })
}

/// File name of a trained model's own vocabulary, beside its weights.
pub const MODEL_VOCABULARY: &str = "vocab.bin";

/// The default vocabulary of a run: for `sp`/`ssp`, whose descriptors depend on the weights,
/// the model folder's [`MODEL_VOCABULARY`] (built with those weights); for `orb` and `sp-v1`
/// the project's `vocab/<arch>.bin`. `None` when that file does not exist.
pub fn default_vocabulary(model: &ModelChoice) -> Option<PathBuf> {
    let p = match (model.arch, &model.weights) {
        (ArchArg::Sp | ArchArg::Ssp, Some(w)) => w.parent()?.join(MODEL_VOCABULARY),
        (ArchArg::Sp | ArchArg::Ssp, None) => return None,
        (a, _) => Path::new(PROJECT_ROOT)
            .join("vocab")
            .join(format!("{}.bin", arch_str(a))),
    };
    p.is_file().then_some(p)
}

/// File name of a trained model's SLAM operating point, beside its weights.
pub const MODEL_EXTRACTOR_SETTINGS: &str = "extractor.toml";

/// A trained model's `extractor.toml`: the keypoint settings its SLAM runs use unless the
/// command line overrides them. Why a file per model: a network's confidence scale depends on
/// its training (our short CPU runs give flatter heatmaps than Magic Leap's sp-v1, so its
/// 0.015 keeps too few points on weakly textured frames), as ORB-SLAM2's FAST thresholds are
/// per detector.
#[derive(Debug, Clone, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelExtractorSettings {
    /// Keypoint confidence threshold (the `--detection-threshold` default).
    pub detection_threshold: Option<f32>,
    /// Why these values (free text, for the reader).
    pub note: Option<String>,
}

impl ModelExtractorSettings {
    /// The settings beside a trained `sp`/`ssp` model's weights; default (none) when the
    /// model has no such file, and for `orb` / `sp-v1`. Errors name the file and the value.
    pub fn for_model(model: &ModelChoice) -> Result<Self> {
        let path = match (model.arch, &model.weights) {
            (ArchArg::Sp | ArchArg::Ssp, Some(w)) => match w.parent() {
                Some(d) => d.join(MODEL_EXTRACTOR_SETTINGS),
                None => return Ok(Self::default()),
            },
            _ => return Ok(Self::default()),
        };
        if !path.is_file() {
            return Ok(Self::default());
        }
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let s: Self =
            toml::from_str(&text).with_context(|| format!("invalid {}", path.display()))?;
        if let Some(t) = s.detection_threshold {
            if !(t > 0.0 && t < 1.0) {
                bail!(
                    "{}: detection_threshold = {t}: must be in (0, 1)",
                    path.display()
                );
            }
        }
        Ok(s)
    }
}

/// The one place that decides the model of a run (and of the demo): `--arch`/`--weights` when
/// given; otherwise the project's default learned model, the shipped `ssp` model in
/// `models/ssp*/`, falling back to `sp-v1` with Magic Leap's shared weights while no trained
/// `ssp` model is shipped.
pub fn default_model(arch: Option<ArchArg>, weights: Option<PathBuf>) -> Result<ModelChoice> {
    let models = project_path("models");
    let shared_sp_v1 = || project_path(DEFAULT_SP_V1_WEIGHTS);
    Ok(match (arch, weights) {
        (Some(ArchArg::Orb), _) => ModelChoice {
            arch: ArchArg::Orb,
            weights: None,
            source: "--arch orb (OpenCV ORB, ORB-SLAM2's KITTI settings)".into(),
        },
        (Some(a), Some(w)) => ModelChoice {
            arch: a,
            weights: Some(w),
            source: "--arch and --weights".into(),
        },
        (Some(ArchArg::SpV1), None) => ModelChoice {
            arch: ArchArg::SpV1,
            weights: Some(shared_sp_v1()),
            source: "--arch sp-v1 with Magic Leap's shared weights".into(),
        },
        (Some(a), None) => match shipped_weights(&models, arch_str(a)) {
            Some(w) => ModelChoice {
                arch: a,
                weights: Some(w),
                source: format!("--arch {} with the shipped model", arch_str(a)),
            },
            None => bail!(
                "--arch {} needs --weights FILE.safetensors: no trained model in {}/{}*/",
                arch_str(a),
                models.display(),
                arch_str(a)
            ),
        },
        (None, w) => match (shipped_weights(&models, "ssp"), w) {
            (_, Some(w)) => bail!("--weights {} needs --arch (sp-v1, sp or ssp)", w.display()),
            (Some(w), None) => ModelChoice {
                arch: ArchArg::Ssp,
                weights: Some(w),
                source: "default: the project's shipped ssp model".into(),
            },
            (None, None) => ModelChoice {
                arch: ArchArg::SpV1,
                weights: Some(shared_sp_v1()),
                source: format!(
                    "default: no trained ssp model in {}/ssp*/ yet, so sp-v1 with Magic Leap's \
                     shared weights (non-commercial licence)",
                    models.display()
                ),
            },
        },
    })
}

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
    /// Stereo keypoints needed to initialise (ORB-SLAM2: 500).
    pub min_init_points: Option<usize>,
    /// Loose descriptor threshold of the projection-guided searches (ORB-SLAM2 `TH_HIGH`;
    /// default: ORB 100 bits, SuperPoint 0.9 in L2).
    pub match_high: Option<f32>,
    /// Strict descriptor threshold of the unguided searches (ORB-SLAM2 `TH_LOW`; default: ORB
    /// 50 bits, SuperPoint 0.7 in L2).
    pub match_low: Option<f32>,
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
                    match_high: None,
                    match_low: None,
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

    fn orb_value<T: Copy>(&self, f: impl Fn(&OrbTable) -> Option<T>, default: T) -> T {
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
}
/// `Box<dyn Extractor>` as an [`Extractor`] (the system is generic over its extractor). With
/// `record` it keeps the keypoints of the last left image (the first of each left/right pair)
/// for the visualisation.
struct BoxedExtractor {
    inner: Box<dyn Extractor>,
    record: bool,
    calls: usize,
    /// Images extracted per frame: 2 (stereo: left, then right) or 1 (mono).
    images_per_frame: usize,
    last_left: Vec<Keypoint>,
}

impl BoxedExtractor {
    fn new(inner: Box<dyn Extractor>) -> Self {
        Self {
            inner,
            record: false,
            calls: 0,
            images_per_frame: 2,
            last_left: Vec::new(),
        }
    }
}

impl Extractor for BoxedExtractor {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn descriptor_kind(&self) -> DescriptorKind {
        self.inner.descriptor_kind()
    }
    fn extract(&mut self, image: &GrayImage) -> ssp_features::Result<Features> {
        let f = self.inner.extract(image)?;
        // `System::track_stereo` extracts the left image, then the right one.
        if self.record && self.calls.is_multiple_of(self.images_per_frame.max(1)) {
            self.last_left = f.keypoints.clone();
        }
        self.calls += 1;
        Ok(f)
    }
}

/// Mean and median of one timing component (ms per frame).
#[derive(Debug, Clone, Copy, Serialize)]
struct MsStats {
    mean: f64,
    median: f64,
}

fn ms_stats(values: impl Iterator<Item = f64>) -> MsStats {
    let mut v: Vec<f64> = values.collect();
    if v.is_empty() {
        return MsStats {
            mean: 0.0,
            median: 0.0,
        };
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    let median = if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    };
    MsStats {
        mean: v.iter().sum::<f64>() / n as f64,
        median,
    }
}

/// `stats.json`.
#[derive(Debug, Serialize)]
struct RunStats {
    sequence: String,
    /// `stereo` or `mono`.
    mode: &'static str,
    arch: String,
    deterministic: bool,
    seed: u64,
    frames: usize,
    keyframes: usize,
    keyframes_culled: usize,
    map_points: usize,
    frames_lost: usize,
    frames_not_initialized: usize,
    /// Frames whose pose is the last known one (lost, not initialised or unusable input).
    untracked_frames: Vec<usize>,
    /// Frames rejected as bad input (with the reason).
    bad_input: Vec<(usize, String)>,
    wall_s: f64,
    /// Input frames per second over the whole run (wall clock).
    fps: f64,
    ms: std::collections::BTreeMap<&'static str, MsStats>,
    /// The model used and why.
    model: ModelChoice,
    /// The ground-truth poses file of the sequence, if any.
    gt_poses: Option<PathBuf>,
    /// The Rerun recording written, if any.
    recording: Option<PathBuf>,
    /// The map file saved, if any.
    map_saved: Option<PathBuf>,
    /// The map file the run started from, if any.
    map_loaded: Option<PathBuf>,
    /// With a loaded map: tracking only, no keyframe inserted (`--localization-only`).
    localization_only: bool,
    /// The bag-of-words vocabulary (relocalisation, loop closing), if any.
    vocabulary: Option<PathBuf>,
    /// Whether loop closing ran.
    loop_closing: bool,
    /// Loops closed: `[current keyframe id, loop keyframe id]`.
    loops: Vec<[u32; 2]>,
    /// The same loops as input frame indices `[current, loop]`.
    loop_frames: Vec<[usize; 2]>,
    /// Frames relocalised by bag of words after tracking was lost.
    relocalisations: Vec<usize>,
    /// Frames recovered from the motion-model prediction after an outage.
    recoveries: Vec<usize>,
    /// Milliseconds spent in loop closing (detection, correction, global BA).
    loop_closing_ms: f64,
    /// Per loop: inliers, matches, how far the current keyframe moved and the essential-graph
    /// optimisation (vertices, edges by kind, cost before/after, iterations).
    loop_details: Vec<LoopDetail>,
    /// Background global BAs after the loops (threaded mode; the deterministic mode runs them
    /// inside the correction): snapshot size, iterations, cost, aborted, what the merge changed.
    global_ba: Vec<ssp_slam::loop_closing::GlobalBaReport>,
}

/// One closed loop in `stats.json`.
#[derive(Debug, Clone, Serialize)]
struct LoopDetail {
    frames: [usize; 2],
    inliers: usize,
    matches: usize,
    correction_m: f64,
    essential_vertices: usize,
    /// Loop connections, spanning tree, past loop edges, covisibility.
    essential_edges: [usize; 4],
    essential_cost_before: f64,
    essential_cost_after: f64,
    essential_iterations: usize,
}

/// Builds the extractor and the scale pyramid it detects on; `model_threshold` is the
/// model's own detection threshold ([`ModelExtractorSettings`]), below `--detection-threshold`.
fn build_extractor(
    args: &RunArgs,
    model: &ModelChoice,
    model_threshold: Option<f32>,
    cfg: &RunConfig,
    semantic: bool,
) -> Result<(BoxedExtractor, ScalePyramid)> {
    let n_features = cfg.orb_value(|o| o.n_features, ORB_FEATURES);
    match model.arch {
        ArchArg::Orb if args.precision != "f32" || args.int8_scales.is_some() => bail!(
            "--precision {} / --int8-scales apply to the SuperPoint extractors, not to --arch orb",
            args.precision
        ),
        ArchArg::Orb => {
            let scale = cfg.orb_value(|o| o.scale_factor, ORB_SCALE);
            let levels = cfg.orb_value(|o| o.n_levels, ORB_LEVELS);
            let orb = OrbExtractor::new(
                i32::try_from(n_features).context("n_features too large")?,
                scale as f32,
                i32::try_from(levels).context("n_levels too large")?,
            )?;
            Ok((
                BoxedExtractor::new(Box::new(orb)),
                ScalePyramid::new(scale, levels)?,
            ))
        }
        ArchArg::Sift => bail!("--arch sift is not supported by ssp run (orb, sp-v1, sp, ssp)"),
        arch => {
            let ex = ExtractorArgs {
                arch,
                weights: model.weights.clone(),
                threshold: args
                    .detection_threshold
                    .or(model_threshold)
                    .unwrap_or(ssp_features::postprocess::DEFAULT_THRESHOLD),
                nms: ssp_features::postprocess::DEFAULT_NMS_RADIUS,
                border: ssp_features::postprocess::DEFAULT_BORDER,
                top_k: Some(args.top_k.unwrap_or(n_features as usize)),
                bilinear: false,
                subpixel: false,
                grid: None,
                device: args.device.clone(),
                precision: args.precision.clone(),
                int8_scales: args.int8_scales.clone(),
                threads: None,
                semantic: semantic && arch == ArchArg::Ssp,
                backend: "auto".into(),
            };
            Ok((
                BoxedExtractor::new(Box::new(ex.superpoint()?)),
                ScalePyramid::new(SINGLE_SCALE, 1)?,
            ))
        }
    }
}

/// Descriptor length of each kind as our extractors make them: ORB's 256-bit strings (32
/// bytes) and SuperPoint's 256 floats.
fn descriptor_dim(kind: DescriptorKind) -> usize {
    const ORB_DESCRIPTOR_BYTES: usize = 32;
    const SUPERPOINT_DESCRIPTOR_DIM: usize = 256;
    match kind {
        DescriptorKind::Binary => ORB_DESCRIPTOR_BYTES,
        DescriptorKind::Float => SUPERPOINT_DESCRIPTOR_DIM,
    }
}

/// What this run's maps are made with: the extractor name plus its weights file name (two
/// weight files of one architecture give incompatible descriptors), descriptor kind and
/// length, and the vocabulary file name (relocalisation and loop closing use it).
fn map_header(
    extractor: &str,
    kind: DescriptorKind,
    model: &ModelChoice,
    vocabulary: Option<&Path>,
) -> MapHeader {
    let weights = model
        .weights
        .as_ref()
        .and_then(|w| w.file_name())
        .map(|n| n.to_string_lossy().into_owned());
    MapHeader {
        extractor: match weights {
            Some(w) => format!("{extractor}:{w}"),
            None => extractor.to_string(),
        },
        descriptor_kind: kind,
        descriptor_dim: descriptor_dim(kind),
        vocabulary: vocabulary
            .and_then(|v| v.file_name())
            .map(|n| n.to_string_lossy().into_owned()),
    }
}

/// Builds the system, from scratch or from a loaded map ([`System::from_map`]: localisation
/// only, or continue mapping; the first frame is relocalised by bag of words, so a loaded map
/// needs a vocabulary).
fn build_system(
    config: SlamConfig,
    extractor: BoxedExtractor,
    loaded: Option<(PathBuf, Map)>,
    localization_only: bool,
    vocabulary: Option<&Path>,
) -> Result<System<BoxedExtractor>> {
    let Some((path, map)) = loaded else {
        return Ok(System::new(config, extractor)?);
    };
    if vocabulary.is_none() {
        bail!(
            "{}: starting from a loaded map relocalises the first frame by bag of words, \
             which needs a vocabulary (--vocab FILE)",
            path.display()
        );
    }
    let mode = if localization_only {
        LoadedMapMode::LocalizationOnly
    } else {
        LoadedMapMode::ContinueMapping
    };
    System::from_map(config, extractor, map, mode)
        .with_context(|| format!("cannot start from the map {}", path.display()))
}

fn to_gray(img: &image::GrayImage) -> Result<GrayImage> {
    Ok(GrayImage::from_u8(
        img.width() as usize,
        img.height() as usize,
        img.as_raw(),
    )?)
}

/// The keypoints of the last tracked frame with their map points (`None` when the frame was
/// not tracked: the recording extractor's keypoints are shown instead, without tracked flags).
fn frame_observations(
    system: &System<BoxedExtractor>,
) -> Option<(Vec<Keypoint>, Vec<Option<MapPointId>>)> {
    system.last_frame_observations()
}

/// A segment between two image points (pixels).
type Segment = ([f32; 2], [f32; 2]);

/// Tracked flags and matches to the last keyframe: a keypoint is tracked when it observes a map
/// point, and it is matched to the last keyframe's keypoint observing the same point.
fn tracks_and_matches(
    keypoints: &[Keypoint],
    points: &[Option<MapPointId>],
    map: &Map,
) -> (Vec<bool>, Vec<Segment>) {
    let tracked: Vec<bool> = points.iter().map(Option::is_some).collect();
    let mut matches = Vec::new();
    if let Some(kf) = map.keyframes().last() {
        let index: HashMap<MapPointId, usize> = kf
            .map_points()
            .iter()
            .enumerate()
            .filter_map(|(j, m)| m.map(|m| (m, j)))
            .collect();
        for (k, m) in keypoints.iter().zip(points) {
            if let Some(j) = m.and_then(|m| index.get(&m)) {
                if let Some(o) = kf.features.keypoints.get(*j) {
                    matches.push(([k.x, k.y], [o.x, o.y]));
                }
            }
        }
    }
    (tracked, matches)
}

/// Writes `frames.csv`: one line per input frame.
fn write_frames_csv(path: &Path, rows: &[FrameRow], timings: &[FrameTiming]) -> Result<()> {
    let mut text = String::from(
        "frame,timestamp,state,inliers,keyframe,extraction_ms,stereo_ms,tracking_ms,\
         local_map_ms,local_ba_ms\n",
    );
    for (i, r) in rows.iter().enumerate() {
        let t = timings.get(i).copied().unwrap_or_default();
        text.push_str(&format!(
            "{i},{:.6},{},{},{},{:.3},{:.3},{:.3},{:.3},{:.3}\n",
            r.timestamp,
            r.state,
            r.inliers,
            u8::from(r.keyframe),
            t.extraction_ms,
            t.stereo_ms,
            t.tracking_ms,
            t.local_map_ms,
            t.local_ba_ms
        ));
    }
    std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))
}

/// One input frame as the run loop saw it.
struct FrameRow {
    timestamp: f64,
    state: &'static str,
    inliers: usize,
    keyframe: bool,
}

fn state_str(s: TrackState) -> &'static str {
    match s {
        TrackState::Ok => "Ok",
        TrackState::Lost => "Lost",
        TrackState::NotInitialized => "NotInitialized",
    }
}

/// Writes a file atomically: a temporary beside it, renamed into place.
pub fn write_atomic(path: &Path, text: &str) -> Result<()> {
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, text).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))
}

/// Runs `ssp run`.
pub fn run(args: RunArgs, quiet: bool) -> Result<()> {
    let mono = args.mode == Mode::Mono;
    let seq = KittiSequence::open(&args.sequence, args.gt.as_deref())
        .with_context(|| format!("cannot open sequence {}", args.sequence.display()))?;
    if !mono && seq.right.is_none() {
        bail!(
            "{}: no right images (image_1): stereo mode needs them",
            seq.dir.display()
        );
    }
    let cfg = match &args.config {
        Some(p) => RunConfig::read(p)?,
        None => RunConfig::default(),
    };
    let rig = match (mono, &cfg.camera, &seq.rig) {
        // Monocular without a stereo calibration: the left camera alone.
        (true, None, None) => StereoRig::new(seq.camera, MONO_NOMINAL_BASELINE)?,
        _ => cfg.rig(&seq)?,
    };
    tch::manual_seed(args.seed as i64);
    let model = default_model(args.arch, args.weights.clone())?;
    if !quiet && !args.json {
        eprintln!(
            "model: {}{} ({})",
            arch_str(model.arch),
            model
                .weights
                .as_ref()
                .map(|w| format!(" {}", w.display()))
                .unwrap_or_default(),
            model.source
        );
    }
    let target = args.viz_target();
    let model_threshold = ModelExtractorSettings::for_model(&model)?.detection_threshold;
    if let (None, Some(t)) = (args.detection_threshold, model_threshold) {
        if !quiet && !args.json {
            eprintln!("detection threshold: {t} (the model's {MODEL_EXTRACTOR_SETTINGS})");
        }
    }
    let (mut extractor, pyramid) =
        build_extractor(&args, &model, model_threshold, &cfg, target.is_some())?;
    extractor.record = target.is_some();
    extractor.images_per_frame = if mono { 1 } else { 2 };
    let arch = extractor.name().to_string();
    let vocab_path = args.vocab.clone().or_else(|| default_vocabulary(&model));
    let header = map_header(
        &arch,
        extractor.descriptor_kind(),
        &model,
        vocab_path.as_deref(),
    );
    let loaded = match &args.load_map {
        Some(p) => {
            let (saved, map) = map_io::load(p)?;
            map_io::check_compatible(&saved, &header, &p.display().to_string())?;
            Some((p.clone(), map))
        }
        None => None,
    };
    let mut config = SlamConfig::new(rig, pyramid);
    config.deterministic = args.deterministic;
    config.monocular = mono;
    if let Some(s) = &cfg.slam {
        if let Some(v) = s.fps {
            config.fps = v;
        }
        if let Some(v) = s.th_depth {
            config.th_depth_baselines = v;
        }
        if let Some(v) = s.min_init_points {
            config.min_init_points = v;
        }
        config.thresholds = s.thresholds(extractor.descriptor_kind())?;
    }
    let mut system = build_system(
        config,
        extractor,
        loaded,
        args.localization_only,
        vocab_path.as_deref(),
    )?;
    if let Some(p) = &vocab_path {
        let kind = system.extractor().descriptor_kind();
        let vocab = ssp_slam::bow::Vocabulary::load_for(p, kind, descriptor_dim(kind), None)?;
        // Monocular maps close loops in Sim(3) (`SlamConfig::monocular` → `fix_scale` off).
        let loop_closing = !args.no_loop_closing;
        system.enable_back_end(std::sync::Arc::new(vocab), loop_closing, args.seed)?;
    } else if !quiet && !args.json {
        eprintln!(
            "no vocabulary for {}: no relocalisation, no loop closing",
            arch_str(model.arch)
        );
    }

    let n = args.max_frames.unwrap_or(usize::MAX).min(seq.len());
    if n == 0 {
        bail!("{}: no frames to run", seq.dir.display());
    }
    let gt_world = seq.ground_truth.as_deref().map(viz::relative_to_first);
    let mut viewer: Option<Box<dyn Visualizer>> = match &target {
        Some(t) => {
            let name = format!(
                "{} {}",
                seq.dir
                    .file_name()
                    .map(|f| f.to_string_lossy().into_owned())
                    .unwrap_or_default(),
                arch
            );
            let mut v = viz::open(t, &name)?;
            v.setup(&rig, gt_world.as_deref())?;
            Some(v)
        }
        None => None,
    };
    let bar = if quiet || args.json {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(n as u64)
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} frames {per_sec} eta {eta} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut bad_input = Vec::new();
    let mut rows = Vec::with_capacity(n);
    let t0 = Instant::now();
    for i in 0..n {
        let left_img = seq.left_image(i)?;
        let left =
            to_gray(&left_img).with_context(|| format!("frame {i}: {}", seq.left[i].display()))?;
        let tracked = if mono {
            system.track_mono(&left, seq.times[i])
        } else {
            let right =
                to_gray(&seq.right_image(i)?).with_context(|| format!("frame {i}: right image"))?;
            system.track_stereo(&left, &right, seq.times[i])
        };
        let result = match tracked {
            Ok(r) => {
                let (kfs, mps) = system.with_map(|m| (m.num_keyframes(), m.num_map_points()));
                bar.set_message(format!("{:?} kf {kfs} mp {mps}", r.state));
                Some((r, kfs, mps))
            }
            Err(SlamError::BadInput(msg)) => {
                tracing::warn!("frame {i}: {msg}");
                bad_input.push((i, msg));
                None
            }
            Err(e) => return Err(e).with_context(|| format!("frame {i}")),
        };
        rows.push(FrameRow {
            timestamp: seq.times[i],
            state: result
                .as_ref()
                .map_or("BadInput", |(r, _, _)| state_str(r.state)),
            inliers: result.as_ref().map_or(0, |(r, _, _)| r.inliers),
            keyframe: result
                .as_ref()
                .is_some_and(|(r, _, _)| r.keyframe.is_some()),
        });
        if let (Some(v), Some((r, kfs, mps))) = (viewer.as_mut(), &result) {
            let (keypoints, points) = match frame_observations(&system) {
                Some((k, p)) => (k, Some(p)),
                None => (system.extractor().last_left.clone(), None),
            };
            let (tracked, matches) = match &points {
                Some(p) => {
                    let (t, m) = system.with_map(|map| tracks_and_matches(&keypoints, p, map));
                    (Some(t), m)
                }
                None => (None, Vec::new()),
            };
            v.frame(&FrameRecord {
                index: i,
                timestamp: seq.times[i],
                image: &left_img,
                keypoints: &keypoints,
                tracked: tracked.as_deref(),
                matches: &matches,
                T_w_c: (r.state == TrackState::Ok).then_some(r.T_w_c),
                gt_T_w_c: gt_world.as_ref().and_then(|g| g.get(i).copied()),
                timing: r.timing,
                state: state_str(r.state),
                keyframes: *kfs,
                map_points: *mps,
            })?;
            if r.keyframe.is_some() {
                let snap = system.with_map(MapSnapshot::of);
                v.map(i, &snap)?;
            }
        }
        bar.inc(1);
    }
    system.shutdown()?;
    bar.finish_and_clear();
    let wall_s = t0.elapsed().as_secs_f64();

    let traj = system.trajectory()?;
    if traj.len() != n {
        bail!("internal: {} trajectory entries for {n} frames", traj.len());
    }
    // Untracked frames repeat the last tracked pose (identity before the first one).
    let mut last = Se3::identity();
    let mut poses = Vec::with_capacity(n);
    let mut untracked = Vec::new();
    let (mut lost, mut not_init) = (0, 0);
    for (i, p) in traj.iter().enumerate() {
        match p.state {
            TrackState::Ok => last = p.T_w_c,
            TrackState::Lost => {
                lost += 1;
                untracked.push(i);
            }
            TrackState::NotInitialized => {
                not_init += 1;
                untracked.push(i);
            }
        }
        poses.push(last);
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    write_kitti(args.out.join("trajectory.txt"), &poses)?;
    let (kf_t, kf_p): (Vec<f64>, Vec<Se3>) = system.keyframe_trajectory().into_iter().unzip();
    write_tum(args.out.join("keyframes.txt"), &kf_t, &kf_p)?;
    write_frames_csv(&args.out.join("frames.csv"), &rows, system.timings())?;

    if let Some(v) = viewer.as_mut() {
        let mut snap = system.with_map(MapSnapshot::of);
        let loops: Vec<(u32, u32)> = system.back_end().map_or_else(Vec::new, |b| {
            b.closer
                .events()
                .iter()
                .map(|e| (e.current.0, e.loop_kf.0))
                .collect()
        });
        snap.set_loops(&loops);
        v.map(n - 1, &snap)?;
        v.trajectory(n - 1, &poses)?;
        v.finish()?;
    }
    if let Some(path) = &args.save_map {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
        }
        system.with_map(|m| map_io::save(path, m, &header))?;
    }

    let timings = system.timings();
    let comp = |f: fn(&FrameTiming) -> f64| ms_stats(timings.iter().map(f));
    let ms = [
        ("extraction", comp(|t| t.extraction_ms)),
        ("stereo", comp(|t| t.stereo_ms)),
        ("tracking", comp(|t| t.tracking_ms)),
        ("local_map", comp(|t| t.local_map_ms)),
        ("local_ba", comp(|t| t.local_ba_ms)),
        (
            "total",
            comp(|t| {
                t.extraction_ms + t.stereo_ms + t.tracking_ms + t.local_map_ms + t.local_ba_ms
            }),
        ),
    ]
    .into_iter()
    .collect();
    let (keyframes, map_points) = system.with_map(|m| (m.num_keyframes(), m.num_map_points()));
    let stats = RunStats {
        sequence: seq.dir.display().to_string(),
        mode: if mono { "mono" } else { "stereo" },
        arch,
        deterministic: args.deterministic,
        seed: args.seed,
        frames: n,
        keyframes,
        keyframes_culled: system.num_culled_keyframes(),
        map_points,
        frames_lost: lost,
        frames_not_initialized: not_init,
        untracked_frames: untracked,
        bad_input,
        wall_s,
        fps: n as f64 / wall_s.max(f64::MIN_POSITIVE),
        ms,
        model,
        gt_poses: seq.ground_truth_path.clone(),
        recording: args.rerun.clone(),
        map_saved: args.save_map.clone(),
        map_loaded: args.load_map.clone(),
        localization_only: system.is_localization_only(),
        loop_closing: vocab_path.is_some() && !args.no_loop_closing,
        vocabulary: vocab_path,
        loops: system.back_end().map_or_else(Vec::new, |b| {
            b.closer
                .events()
                .iter()
                .map(|e| [e.current.0, e.loop_kf.0])
                .collect()
        }),
        loop_frames: system.back_end().map_or_else(Vec::new, |b| {
            b.closer
                .events()
                .iter()
                .map(|e| [e.frames.0, e.frames.1])
                .collect()
        }),
        relocalisations: system.back_end().map_or_else(Vec::new, |b| {
            b.relocalisations().iter().map(|r| r.0).collect()
        }),
        recoveries: system
            .back_end()
            .map_or_else(Vec::new, |b| b.recoveries().to_vec()),
        loop_closing_ms: system.back_end().map_or(0.0, |b| b.loop_closing_ms()),
        loop_details: system.back_end().map_or_else(Vec::new, |b| {
            b.closer
                .events()
                .iter()
                .map(|e| LoopDetail {
                    frames: [e.frames.0, e.frames.1],
                    inliers: e.inliers,
                    matches: e.matches,
                    correction_m: e.correction_m,
                    essential_vertices: e.essential.vertices,
                    essential_edges: e.essential.edges,
                    essential_cost_before: e.essential.optimiser.initial_cost,
                    essential_cost_after: e.essential.optimiser.final_cost,
                    essential_iterations: e.essential.optimiser.iterations,
                })
                .collect()
        }),
        global_ba: system
            .back_end()
            .map_or_else(Vec::new, |b| b.global_ba_reports().to_vec()),
    };
    let text = serde_json::to_string_pretty(&stats)?;
    write_atomic(&args.out.join("stats.json"), &(text.clone() + "\n"))?;
    if args.json {
        println!("{}", serde_json::to_string(&stats)?);
    } else if !quiet {
        println!(
            "{n} frames in {wall_s:.1} s ({:.1} fps): {} keyframes, {} map points, {lost} lost, \
             {not_init} not initialised; outputs in {}",
            stats.fps,
            stats.keyframes,
            stats.map_points,
            args.out.display()
        );
        if let Some(r) = &stats.recording {
            println!(
                "recording: {} (open with `rerun {}`)",
                r.display(),
                r.display()
            );
        }
        if let Some(m) = &stats.map_saved {
            println!("map saved to {}", m.display());
        }
    }
    Ok(())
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
    fn trained_models_read_the_extractor_settings_beside_their_weights() {
        let dir = tempfile::tempdir().unwrap();
        let w = dir.path().join("ssp-x/ssp.safetensors");
        std::fs::create_dir_all(w.parent().unwrap()).unwrap();
        let model = |arch| ModelChoice {
            arch,
            weights: Some(w.clone()),
            source: String::new(),
        };
        // No file: no settings.
        let none = ModelExtractorSettings::for_model(&model(ArchArg::Ssp)).unwrap();
        assert_eq!(none.detection_threshold, None);
        let settings = w.with_file_name(MODEL_EXTRACTOR_SETTINGS);
        std::fs::write(&settings, "detection_threshold = 0.002\nnote = \"x\"\n").unwrap();
        let s = ModelExtractorSettings::for_model(&model(ArchArg::Ssp)).unwrap();
        assert_eq!(s.detection_threshold, Some(0.002));
        // sp-v1 ignores a folder's file: its threshold is Magic Leap's.
        let v1 = ModelExtractorSettings::for_model(&model(ArchArg::SpV1)).unwrap();
        assert_eq!(v1.detection_threshold, None);
        std::fs::write(&settings, "detection_threshold = 1.5\n").unwrap();
        let e = format!(
            "{:#}",
            ModelExtractorSettings::for_model(&model(ArchArg::Ssp)).unwrap_err()
        );
        assert!(e.contains("extractor.toml") && e.contains("1.5"), "{e}");
        std::fs::write(&settings, "threshold = 0.002\n").unwrap();
        let e = format!(
            "{:#}",
            ModelExtractorSettings::for_model(&model(ArchArg::Ssp)).unwrap_err()
        );
        assert!(
            e.contains("extractor.toml") && e.contains("threshold"),
            "{e}"
        );
    }

    #[test]
    fn trained_models_use_the_vocabulary_beside_their_weights() {
        let dir = tempfile::tempdir().unwrap();
        let w = dir.path().join("ssp-x/ssp.safetensors");
        std::fs::create_dir_all(w.parent().unwrap()).unwrap();
        std::fs::write(&w, b"x").unwrap();
        let model = |arch, weights: Option<PathBuf>| ModelChoice {
            arch,
            weights,
            source: String::new(),
        };
        // No vocab.bin beside the weights: none, not the project's vocab/ssp.bin.
        assert_eq!(
            default_vocabulary(&model(ArchArg::Ssp, Some(w.clone()))),
            None
        );
        std::fs::write(dir.path().join("ssp-x/vocab.bin"), b"x").unwrap();
        assert_eq!(
            default_vocabulary(&model(ArchArg::Ssp, Some(w.clone()))),
            Some(dir.path().join("ssp-x/vocab.bin"))
        );
        assert_eq!(
            default_vocabulary(&model(ArchArg::Sp, Some(w))),
            Some(dir.path().join("ssp-x/vocab.bin"))
        );
        // sp-v1 and ORB: the project's shipped vocabularies.
        let v1 = default_vocabulary(&model(ArchArg::SpV1, Some(dir.path().join("any.gguf"))));
        assert_eq!(v1, Some(Path::new(PROJECT_ROOT).join("vocab/sp-v1.bin")));
        let orb = default_vocabulary(&model(ArchArg::Orb, None));
        assert_eq!(orb, Some(Path::new(PROJECT_ROOT).join("vocab/orb.bin")));
    }

    #[test]
    fn default_model_falls_back_to_sp_v1_and_prefers_a_shipped_ssp() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(shipped_weights(dir.path(), "ssp"), None);
        std::fs::create_dir_all(dir.path().join("ssp-uncertainty")).unwrap();
        std::fs::write(
            dir.path().join("ssp-uncertainty/checkpoint.safetensors"),
            b"x",
        )
        .unwrap();
        std::fs::write(dir.path().join("ssp-uncertainty/SHIPPED"), b"x").unwrap();
        assert_eq!(
            shipped_weights(dir.path(), "ssp"),
            None,
            "checkpoints are not models"
        );
        std::fs::remove_file(dir.path().join("ssp-uncertainty/SHIPPED")).unwrap();
        std::fs::write(dir.path().join("ssp-uncertainty/b.safetensors"), b"x").unwrap();
        assert_eq!(
            shipped_weights(dir.path(), "ssp"),
            None,
            "a training run in progress is not shipped"
        );
        std::fs::write(dir.path().join("ssp-uncertainty/SHIPPED"), b"x").unwrap();
        assert_eq!(
            shipped_weights(dir.path(), "ssp"),
            Some(dir.path().join("ssp-uncertainty/b.safetensors"))
        );
        std::fs::create_dir_all(dir.path().join("ssp")).unwrap();
        std::fs::write(dir.path().join("ssp/a.safetensors"), b"x").unwrap();
        std::fs::write(dir.path().join("ssp/SHIPPED"), b"x").unwrap();
        assert_eq!(
            shipped_weights(dir.path(), "ssp"),
            Some(dir.path().join("ssp/a.safetensors")),
            "the folder named exactly after the architecture comes first"
        );
        assert_eq!(shipped_weights(dir.path(), "sp"), None);

        let orb = default_model(Some(ArchArg::Orb), None).unwrap();
        assert_eq!((orb.arch, orb.weights), (ArchArg::Orb, None));
        let d = default_model(None, None).unwrap();
        match shipped_weights(&project_path("models"), "ssp") {
            Some(w) => assert_eq!((d.arch, d.weights), (ArchArg::Ssp, Some(w))),
            None => {
                assert_eq!(d.arch, ArchArg::SpV1);
                assert!(d.weights.unwrap().ends_with("superpoint.gguf"));
                assert!(d.source.contains("no trained ssp model"), "{}", d.source);
            }
        }
        assert!(default_model(None, Some("w.safetensors".into())).is_err());
    }
}
