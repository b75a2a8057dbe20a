//! `run_sequence`: SLAM ([`ssp_slam::System`]) over a KITTI-format sequence folder, as `ssp run`,
//! `ssp demo` and `ssp experiment` run it.
//!
//! A [`RunSpec`] says what to run (sequence, mode, extractor, config, outputs); a
//! [`RunObserver`] sees the run as it goes (progress, a visualiser); [`run_sequence`] returns
//! [`RunOutputs`] after writing, in `spec.out`:
//! - `trajectory.txt`: KITTI format, one pose per input frame, `T_w_c` of the left camera (the
//!   row-major top 3×4 of the 4×4 camera → world matrix). A frame that could not be tracked
//!   (lost, not initialised, unusable input) repeats the last known pose and is listed in
//!   `stats.json`;
//! - `keyframes.txt`: TUM format (`t tx ty tz qx qy qz qw`) of the keyframes left in the map,
//!   with the sequence's `times.txt` timestamps;
//! - `frames.csv`: per input frame its state, inliers, whether it made a keyframe and the
//!   milliseconds per component (what `ssp view` plots);
//! - `stats.json` (written last and atomically, so its presence marks a finished run): frames,
//!   keyframes, map points, lost frames, per component the mean and median milliseconds per
//!   frame, the model used (`model`) and where it was found (`registry`), the ground-truth file
//!   (`gt_poses`), the recording and the saved map when asked for, loops and relocalisations.
//!
//! The model: without an architecture the project's default learned model
//! ([`crate::extractor::default_model`]). The camera comes from the config
//! ([`crate::config::RunConfig`]) or the sequence's `calib.txt`. Relocalisation and loop closing
//! need a bag-of-words vocabulary ([`crate::extractor::default_vocabulary`] unless given).
//!
//! Monocular mode runs [`ssp_slam::System::track_mono`] on the left images; its trajectory has
//! an arbitrary scale (evaluate with Sim(3) alignment) and the frames before initialisation
//! repeat the identity.
//!
//! **Partial**: the seed seeds libtorch (the extractors are deterministic on the CPU; in the
//! threaded mode runs differ through thread timing).

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::Serialize;
use ssp_datasets::kitti::KittiSequence;
use ssp_datasets::trajectory::{write_kitti, write_tum};
use ssp_features::baselines::OrbExtractor;
use ssp_features::precision::SelectedPrecision;
use ssp_features::superpoint::Precision;
use ssp_features::{DescriptorKind, Extractor, Features, GrayImage, Keypoint, ScaledInput};
use ssp_geometry::{Se3, StereoRig};
use ssp_slam::map_io::{self, MapHeader};
use ssp_slam::stereo_rows::RowStereoOptions;
use ssp_slam::{
    FrameTiming, LoadedMapMode, Map, NoExtractor, ScalePyramid, SlamConfig, SlamError,
    StereoMatching, System, TrackResult, TrackState, ORB_SLAM2_FEATURES,
};

use crate::config::{RunConfig, ORB_FEATURES, ORB_LEVELS, ORB_SCALE};
use crate::extractor::{
    default_model, default_vocabulary, ExtractorArch, ExtractorSpec, ModelChoice,
    ModelExtractorSettings, MODEL_EXTRACTOR_SETTINGS,
};
use crate::registry::{ModelRegistry, RegistryRequest};
use crate::{bail, Context, Result};

/// SuperPoint detects at one scale: a one-level pyramid.
const SINGLE_SCALE: f64 = 1.0;
/// Baseline given to the rig of a monocular run without a stereo calibration: only the left
/// camera is used, the value only has to be valid (positive).
const MONO_NOMINAL_BASELINE: f64 = 1.0;

/// Tracking mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Rectified stereo (KITTI image_0 / image_1).
    #[default]
    Stereo,
    /// Monocular (the left images only; ORB-SLAM2's two-view initialisation).
    Mono,
}

impl Mode {
    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Stereo => "stereo",
            Self::Mono => "mono",
        }
    }
}

/// What to run: everything `ssp run` takes, as plain data.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSpec {
    /// Sequence folder (KITTI odometry `sequences/NN` or raw layout).
    pub sequence: PathBuf,
    /// The project's TOML or an ORB-SLAM2 settings YAML.
    pub config: Option<PathBuf>,
    /// Stereo or monocular.
    pub mode: Mode,
    /// Extractor (default: the project's default learned model).
    pub arch: Option<ExtractorArch>,
    /// Weights file (default: the shipped model of the architecture, sp-v1's shared weights).
    pub weights: Option<PathBuf>,
    /// Where the models and vocabularies are found.
    pub models: RegistryRequest,
    /// Output folder.
    pub out: PathBuf,
    /// Local mapping and loop closing inline, in a fixed order (identical trajectories).
    pub deterministic: bool,
    /// How stereo depths are found ([`StereoMethod`], default `auto`).
    pub stereo: StereoMethod,
    /// Feed the frames at their timestamps, as a camera would, with ORB-SLAM2's real-time
    /// local-mapping policy (a busy mapper is interrupted, not waited for); `stats.json`
    /// reports the frames tracking could not keep up with (`realtime`).
    pub realtime: bool,
    /// Seed of libtorch's random generators (and of the back end's RANSAC).
    pub seed: u64,
    /// Process only the first N frames.
    pub max_frames: Option<usize>,
    /// Ground-truth poses file (default: the layout's).
    pub gt: Option<PathBuf>,
    /// Device of the SuperPoint network: cpu, cuda, cuda:N.
    pub device: String,
    /// Precision of the SuperPoint network: auto (the default, see
    /// [`ssp_features::precision::select_precision`]), f32, bf16, f16, int8 (only with scales
    /// validated in SLAM, [`int8_refusal`]).
    pub precision: String,
    /// Activation scales for int8.
    pub int8_scales: Option<PathBuf>,
    /// Run int8 with scales that are not validated in SLAM (for the validation runs
    /// themselves); the precision reason in `stats.json` says so.
    pub allow_unvalidated_int8: bool,
    /// Keep at most K SuperPoint keypoints (default: the config's `n_features`).
    pub top_k: Option<usize>,
    /// SuperPoint confidence threshold (default: the model's `extractor.toml`, else 0.015).
    pub detection_threshold: Option<f32>,
    /// Factor on that threshold (default 1): a jittered operating point, which is how an
    /// experiment gives deterministic runs a spread (`threshold_jitter` of a recipe).
    pub threshold_factor: f32,
    /// Run the learned extractor on the image scaled by this factor in `(0, 4]`
    /// ([`ssp_features::ScaledInput`]; default [`InputScale::Auto`]: 1 on KITTI-size images).
    /// 0.5 is the real-time variant of docs/RESULTS.md: about a quarter of the network's
    /// time, at a larger ATE; above 1 the image is enlarged, for small images (more
    /// keypoints, `s²` the cost).
    pub input_scale: InputScale,
    /// An unreadable frame: skipped and reported (the default) or the end of the run.
    pub on_bad_frame: BadFramePolicy,
    /// Save the final map to this file.
    pub save_map: Option<PathBuf>,
    /// How the saved map stores float descriptors: `q8` (the default: int8 with a scale per
    /// descriptor, 0.28x the f32 file), `f16` or `f32` ([`map_io::DescriptorEncoding`]).
    pub map_descriptors: map_io::DescriptorEncoding,
    /// Start from a saved map.
    pub load_map: Option<PathBuf>,
    /// Bag-of-words vocabulary (default: the model's).
    pub vocab: Option<PathBuf>,
    /// Relocalisation only, no loop closing.
    pub no_loop_closing: bool,
    /// With `load_map`: track without adding keyframes.
    pub localization_only: bool,
    /// The recording the observer writes, if any (recorded in `stats.json`).
    pub recording: Option<PathBuf>,
    /// Debug: the longest delay (ms) injected into the SLAM threads at their lock and hand-over
    /// points (`--inject-delays`, [`ssp_slam::contention`]; 0 = none), seeded with `seed`.
    pub inject_delays_ms: f64,
    /// `--semantic-filter`: dynamic-point rejection, over the config's `[slam]
    /// semantic_filter`; `None`: the config's, else `dynamic` for a model with a semantic head.
    pub semantic_filter: Option<crate::config::SemanticFilterName>,
}

impl RunSpec {
    /// A run of `sequence` into `out` with every other setting at `ssp run`'s default.
    pub fn new(sequence: impl Into<PathBuf>, out: impl Into<PathBuf>) -> Self {
        Self {
            sequence: sequence.into(),
            config: None,
            mode: Mode::Stereo,
            arch: None,
            weights: None,
            models: RegistryRequest::Search,
            out: out.into(),
            deterministic: false,
            realtime: false,
            stereo: StereoMethod::Auto,
            seed: 0,
            max_frames: None,
            gt: None,
            device: "cpu".into(),
            precision: "auto".into(),
            int8_scales: None,
            allow_unvalidated_int8: false,
            top_k: None,
            detection_threshold: None,
            threshold_factor: 1.0,
            input_scale: InputScale::Auto,
            on_bad_frame: BadFramePolicy::Skip,
            save_map: None,
            map_descriptors: map_io::DescriptorEncoding::default(),
            load_map: None,
            vocab: None,
            no_loop_closing: false,
            localization_only: false,
            recording: None,
            inject_delays_ms: 0.0,
            semantic_filter: None,
        }
    }

    /// The `ssp run` command line (without the program name) that runs this spec: what
    /// `ssp experiment --emit slurm` writes, one line per run.
    pub fn to_args(&self) -> Vec<String> {
        let mut v: Vec<String> = vec!["run".into(), self.sequence.display().to_string()];
        let mut opt = |flag: &str, value: Option<String>| {
            if let Some(value) = value {
                v.push(flag.into());
                v.push(value);
            }
        };
        let path = |p: &Option<PathBuf>| p.as_ref().map(|p| p.display().to_string());
        opt("--config", path(&self.config));
        if self.mode != Mode::Stereo {
            opt("--mode", Some(self.mode.name().into()));
        }
        opt("--arch", self.arch.map(|a| a.name().to_string()));
        opt("--weights", path(&self.weights));
        if let RegistryRequest::Explicit(d) = &self.models {
            opt("--models", Some(d.display().to_string()));
        }
        opt("--seed", Some(self.seed.to_string()));
        opt("--out", Some(self.out.display().to_string()));
        opt("--max-frames", self.max_frames.map(|n| n.to_string()));
        opt("--gt", path(&self.gt));
        if self.device != "cpu" {
            opt("--device", Some(self.device.clone()));
        }
        if self.precision != "auto" {
            opt("--precision", Some(self.precision.clone()));
        }
        opt("--int8-scales", path(&self.int8_scales));
        opt("--top-k", self.top_k.map(|k| k.to_string()));
        opt(
            "--detection-threshold",
            self.detection_threshold.map(|t| t.to_string()),
        );
        if self.threshold_factor != 1.0 {
            opt(
                "--detection-threshold-factor",
                Some(self.threshold_factor.to_string()),
            );
        }
        if self.input_scale != InputScale::Auto {
            opt("--input-scale", Some(self.input_scale.name()));
        }
        if self.on_bad_frame != BadFramePolicy::Skip {
            opt("--on-bad-frame", Some(self.on_bad_frame.name().into()));
        }
        opt("--save-map", path(&self.save_map));
        if self.map_descriptors != map_io::DescriptorEncoding::default() {
            opt(
                "--map-descriptors",
                Some(self.map_descriptors.name().into()),
            );
        }
        opt("--load-map", path(&self.load_map));
        opt("--vocab", path(&self.vocab));
        opt(
            "--semantic-filter",
            self.semantic_filter.map(|f| f.name().to_string()),
        );
        if self.realtime {
            v.push("--realtime".into());
        }
        if self.stereo != StereoMethod::Auto {
            v.push("--stereo".into());
            v.push(self.stereo.name().into());
        }
        if self.deterministic {
            v.push("--deterministic".into());
        }
        if self.no_loop_closing {
            v.push("--no-loop-closing".into());
        }
        if self.localization_only {
            v.push("--localization-only".into());
        }
        if self.allow_unvalidated_int8 {
            v.push("--allow-unvalidated-int8".into());
        }
        if self.inject_delays_ms > 0.0 {
            v.push("--inject-delays".into());
            v.push(self.inject_delays_ms.to_string());
        }
        v
    }
}

/// The SLAM system of a run: its features come from the run's extraction pipeline (see the
/// module doc), so the system holds no extractor.
pub type RunSystem = System<NoExtractor>;

/// What an observer is told when the run starts.
pub struct RunStart<'a> {
    /// A name for the run: the sequence folder's name and the extractor.
    pub name: String,
    /// The camera rig.
    pub rig: &'a StereoRig,
    /// Ground truth relative to its first pose, if the sequence has one.
    pub gt_world: Option<&'a [Se3]>,
    /// Frames that will run.
    pub frames: usize,
}

/// One processed frame, as an observer sees it.
pub struct FrameEvent<'a> {
    /// Input frame index.
    pub index: usize,
    /// Timestamp (s).
    pub timestamp: f64,
    /// The left image.
    pub image: &'a image::GrayImage,
    /// The tracking result, with the map's keyframe and point counts after it; `None` when
    /// the frame was rejected as bad input.
    pub result: Option<(&'a TrackResult, usize, usize)>,
    /// The system (map, last frame's observations).
    pub system: &'a RunSystem,
    /// The left image's keypoints (empty unless the observer wants frames).
    pub keypoints: &'a [Keypoint],
    /// Ground truth of this frame relative to the first, if any.
    pub gt_T_w_c: Option<Se3>,
}

/// Sees a run as it goes. Every method has a default that does nothing.
pub trait RunObserver {
    /// Whether the observer looks at frames' keypoints (turns on keypoint recording and, for
    /// `ssp`, the semantic head).
    fn wants_frames(&self) -> bool {
        false
    }
    /// A line for the user (the model chosen, the threshold read, what is off).
    fn note(&mut self, _text: &str) {}
    /// Something the user must see even in a quiet run (a run that never initialised). The
    /// default logs it as a warning; it is also in `stats.json` (`warnings`).
    fn warning(&mut self, text: &str) {
        tracing::warn!("{text}");
    }
    /// The run starts.
    fn start(&mut self, _start: &RunStart<'_>) -> Result<()> {
        Ok(())
    }
    /// A frame was processed.
    fn frame(&mut self, _event: &FrameEvent<'_>) -> Result<()> {
        Ok(())
    }
    /// Tracking is over (the threads are shut down): the system and the per-frame poses.
    fn finish(&mut self, _system: &RunSystem, _poses: &[Se3]) -> Result<()> {
        Ok(())
    }
}

/// An observer that ignores everything.
#[derive(Debug, Default, Clone, Copy)]
pub struct Silent;

impl RunObserver for Silent {}

/// Mean, median and 95th percentile of one timing component (ms per frame).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct MsStats {
    /// Mean.
    pub mean: f64,
    /// Median.
    pub median: f64,
    /// 95th percentile (nearest rank: the value at rank ⌈0.95 n⌉).
    pub p95: f64,
}

fn ms_stats(values: impl Iterator<Item = f64>) -> MsStats {
    let mut v: Vec<f64> = values.collect();
    if v.is_empty() {
        return MsStats {
            mean: 0.0,
            median: 0.0,
            p95: 0.0,
        };
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    let median = if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    };
    let rank = ((0.95 * n as f64).ceil() as usize).clamp(1, n);
    MsStats {
        mean: v.iter().sum::<f64>() / n as f64,
        median,
        p95: v[rank - 1],
    }
}

/// How a run ended (`stats.json`'s `status`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RunStatus {
    /// Initialised, and tracking at the last frame.
    Ok,
    /// No frame was initialised.
    NeverInitialised,
    /// Tracking was lost at the last frame.
    LostAtEnd,
    /// The run failed part-way (the error is in `warnings`; the outputs hold the frames
    /// before it, and the command exits with an error).
    Failed,
}

/// `stats.json`.
#[derive(Debug, Serialize)]
pub struct RunStats {
    /// Sequence folder.
    pub sequence: String,
    /// `stereo` or `mono`.
    pub mode: &'static str,
    /// Extractor name.
    pub arch: String,
    /// The network's precision (`None` for ORB) and why it was chosen (`auto` or asked for).
    pub precision: Option<String>,
    /// Why that precision (e.g. "bf16 (auto: the CPU has AVX-512 BF16)").
    pub precision_reason: Option<String>,
    /// How the run ended, for scripts: `ok`, `never_initialised` (no frame had what the
    /// initialisation needs; every pose is the identity) or `lost_at_end` (tracking was lost
    /// at the last frame) or `failed` (an error part-way: `frames` says how many were run).
    pub status: RunStatus,
    /// What the user must know about the run (why it never initialised, …).
    pub warnings: Vec<String>,
    /// Deterministic mode.
    pub deterministic: bool,
    /// Stereo depths: `rows` (correlation along the row, one extraction per frame) or
    /// `descriptors` (ORB-SLAM2's); `null` in monocular mode.
    pub stereo: Option<&'static str>,
    /// `--realtime`: frames fed at their timestamps; how far extraction fell behind them.
    pub realtime: Option<LagStats>,
    /// Threaded mode: whether frames waited for the local mapper (backpressure, the offline
    /// default; `false` with `--realtime` or `[slam] wait_for_mapper = false`).
    pub wait_for_mapper: bool,
    /// Frames that waited for a busy local mapper and the milliseconds they waited in all.
    pub mapper_waits: usize,
    /// See `mapper_waits`.
    pub mapper_wait_ms: f64,
    /// Contended acquisitions of the map lock, per waiter and the holder it waited for
    /// ([`ssp_slam::contention`]): count, total and longest wait in ms.
    pub lock_waits: Vec<ssp_slam::LockWait>,
    /// `--inject-delays`: the longest delay injected into the SLAM threads (ms); `null` when
    /// none (a debug option of the concurrency tests).
    pub inject_delays_ms: Option<f64>,
    /// Dynamic-point rejection ([`ssp_slam::semantic`]): what was asked, what ran and why,
    /// the classes removed and how many keypoints they were.
    pub semantic_filter: SemanticFilterStats,
    /// The point-count thresholds scale to each frame's keypoints for this many features
    /// (`null`: ORB-SLAM2's absolute counts).
    pub threshold_features: Option<usize>,
    /// The learned extractor's detection threshold (`--detection-threshold` or the model's,
    /// times `--detection-threshold-factor`); `null` for ORB.
    pub detection_threshold: Option<f32>,
    /// The thread pools the run used (see [`crate::threads`]).
    pub threads: crate::threads::ThreadPlan,
    /// The factor the learned extractor's input was scaled by (1: the image as it is).
    pub input_scale: f32,
    /// Why that factor (`--input-scale` given, or what `auto` found).
    pub input_scale_reason: String,
    /// Monocular: the initialiser's matching (`ratio_test` or `mutual_nearest`); `None` in
    /// stereo.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub init_matching: Option<ssp_slam::InitMatching>,
    /// Monocular: each initialisation step until the map was made (frame, keypoints, what the
    /// step found); empty in stereo.
    pub initialisation: Vec<ssp_slam::InitRecord>,
    /// Seed.
    pub seed: u64,
    /// Frames run.
    pub frames: usize,
    /// Keyframes in the final map.
    pub keyframes: usize,
    /// Keyframes culled by local mapping.
    pub keyframes_culled: usize,
    /// Map points in the final map.
    pub map_points: usize,
    /// Frames lost.
    pub frames_lost: usize,
    /// Frames before initialisation.
    pub frames_not_initialized: usize,
    /// Frames whose pose is the last known one (lost, not initialised or unusable input).
    pub untracked_frames: Vec<usize>,
    /// Frames rejected as bad input (with the reason): unusable images, failed extractions,
    /// and with `on_bad_frame = skip` the frames that could not be read.
    pub bad_input: Vec<(usize, String)>,
    /// What the run did with an unreadable frame (`--on-bad-frame`).
    pub on_bad_frame: BadFramePolicy,
    /// Resident memory of the process (MB) after frame i, every [`RSS_SAMPLE_FRAMES`] frames
    /// and after the last: `[i, MB]` (Linux; empty elsewhere).
    pub rss_mb: Vec<(usize, f64)>,
    /// Peak resident memory of the process (MB, `VmHWM`) at the end of the run.
    pub peak_rss_mb: Option<f64>,
    /// Wall time of the tracking loop (s).
    pub wall_s: f64,
    /// Input frames per second over the whole run (wall clock).
    pub fps: f64,
    /// Per component: mean, median and p95 ms per frame.
    pub ms: std::collections::BTreeMap<&'static str, MsStats>,
    /// Local mapping and local BA over the keyframes only (the frames whose keyframe the
    /// mapper processed): mean, median and p95 ms per keyframe.
    pub ms_per_keyframe: std::collections::BTreeMap<&'static str, MsStats>,
    /// The model used and why.
    pub model: ModelChoice,
    /// Where the models and vocabularies were found.
    pub registry: ModelRegistry,
    /// The ground-truth poses file of the sequence, if any.
    pub gt_poses: Option<PathBuf>,
    /// The Rerun recording written, if any.
    pub recording: Option<PathBuf>,
    /// The map file saved, if any.
    pub map_saved: Option<PathBuf>,
    /// Its size in bytes and how it stores float descriptors.
    pub map_bytes: Option<u64>,
    /// See `map_bytes`.
    pub map_descriptors: Option<map_io::DescriptorEncoding>,
    /// The map file the run started from, if any.
    pub map_loaded: Option<PathBuf>,
    /// With a loaded map: tracking only, no keyframe inserted (`--localization-only`).
    pub localization_only: bool,
    /// The bag-of-words vocabulary (relocalisation, loop closing), if any.
    pub vocabulary: Option<PathBuf>,
    /// Whether loop closing ran.
    pub loop_closing: bool,
    /// Loops closed: `[current keyframe id, loop keyframe id]`.
    pub loops: Vec<[u32; 2]>,
    /// The same loops as input frame indices `[current, loop]`.
    pub loop_frames: Vec<[usize; 2]>,
    /// Frames relocalised by bag of words after tracking was lost.
    pub relocalisations: Vec<usize>,
    /// Frames recovered from the motion-model prediction after an outage.
    pub recoveries: Vec<usize>,
    /// Each outage of tracking after initialisation (a run of lost, unusable or unreadable
    /// frames) and how it ended ([`outages`]).
    pub outages: Vec<Outage>,
    /// Milliseconds spent in loop closing (detection, correction, global BA).
    pub loop_closing_ms: f64,
    /// Per loop: inliers, matches, how far the current keyframe moved and the essential-graph
    /// optimisation (vertices, edges by kind, cost before/after, iterations).
    pub loop_details: Vec<LoopDetail>,
    /// Background global BAs after the loops (threaded mode; the deterministic mode runs them
    /// inside the correction): snapshot size, iterations, cost, aborted, what the merge changed.
    pub global_ba: Vec<ssp_slam::loop_closing::GlobalBaReport>,
}

/// One outage of tracking in `stats.json`: frames `first..=last` untracked after the map
/// was made, and the frame that tracked again.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Outage {
    /// First untracked frame.
    pub first: usize,
    /// Last untracked frame.
    pub last: usize,
    /// The next frame, tracked again; `null` if the run ended lost.
    pub recovered_at: Option<usize>,
    /// How it was recovered: `relocalisation` (bag of words), `prediction` (the motion model
    /// over the outage, verified against the map) or `tracking` (the tracker's own motion model
    /// or reference keyframe, without the back end); `null` if not recovered.
    pub by: Option<&'static str>,
}

/// The outages of a trajectory (maximal runs of [`TrackState::Lost`] frames; frames before
/// initialisation are not outages) with the frames the back end relocalised or recovered.
pub fn outages(states: &[TrackState], relocalised: &[usize], predicted: &[usize]) -> Vec<Outage> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < states.len() {
        if states[i] != TrackState::Lost {
            i += 1;
            continue;
        }
        let first = i;
        while i < states.len() && states[i] == TrackState::Lost {
            i += 1;
        }
        let recovered_at = (i < states.len() && states[i] == TrackState::Ok).then_some(i);
        let by = recovered_at.map(|r| {
            if relocalised.contains(&r) {
                "relocalisation"
            } else if predicted.contains(&r) {
                "prediction"
            } else {
                "tracking"
            }
        });
        out.push(Outage {
            first,
            last: i - 1,
            recovered_at,
            by,
        });
    }
    out
}

/// One closed loop in `stats.json`.
#[derive(Debug, Clone, Serialize)]
pub struct LoopDetail {
    /// Input frames `[current, loop]`.
    pub frames: [usize; 2],
    /// Sim(3)/SE(3) inliers.
    pub inliers: usize,
    /// Matches.
    pub matches: usize,
    /// How far the current keyframe moved (m).
    pub correction_m: f64,
    /// Essential-graph vertices.
    pub essential_vertices: usize,
    /// Loop connections, spanning tree, past loop edges, covisibility.
    pub essential_edges: [usize; 4],
    /// Essential-graph cost before.
    pub essential_cost_before: f64,
    /// Essential-graph cost after.
    pub essential_cost_after: f64,
    /// Essential-graph iterations.
    pub essential_iterations: usize,
}

/// What a finished run wrote.
#[derive(Debug)]
pub struct RunOutputs {
    /// `stats.json`'s content.
    pub stats: RunStats,
    /// The output folder.
    pub out: PathBuf,
}

/// Builds the extractor and the scale pyramid it detects on; `model_threshold` is the
/// model's own detection threshold ([`ModelExtractorSettings`]), below the spec's.
/// The factor the learned extractor's input image is scaled by (`--input-scale`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum InputScale {
    /// [`ssp_features::auto_input_scale`] of the sequence's image size (the default): 1 for
    /// images of at least the networks' 320x240, such as KITTI's; an integer factor in 2..=4
    /// for smaller ones, bringing them to about KITTI's pixel count; ORB: 1.
    Auto,
    /// This factor, in `(0, 4]`.
    Fixed(f32),
}

impl InputScale {
    /// Parses `auto` or a number (the range is checked when the extractor is built).
    pub fn parse(s: &str) -> std::result::Result<Self, String> {
        if s == "auto" {
            return Ok(Self::Auto);
        }
        s.parse::<f32>()
            .map(Self::Fixed)
            .map_err(|_| format!("{s:?}: expected auto or a number such as 0.5 or 2"))
    }

    /// The command line's spelling.
    pub fn name(self) -> String {
        match self {
            Self::Auto => "auto".into(),
            Self::Fixed(s) => s.to_string(),
        }
    }

    /// The factor for a learned extractor on `width x height` images, and why.
    pub fn resolve(self, width: usize, height: usize) -> (f32, String) {
        match self {
            Self::Fixed(s) => (s, format!("--input-scale {s}")),
            Self::Auto => {
                let s = ssp_features::auto_input_scale(width, height);
                let why = if s == 1.0 {
                    format!("auto: the {width}x{height} images are at least the networks' 320x240")
                } else {
                    format!(
                        "auto: the {width}x{height} images are smaller than the networks' \
                         320x240, enlarged {s}x to {}x{} (about KITTI's pixel count)",
                        (width as f32 * s).floor(),
                        (height as f32 * s).floor()
                    )
                };
                (s, why)
            }
        }
    }
}

/// What a run does with a frame whose image cannot be read (`--on-bad-frame`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum BadFramePolicy {
    /// Report it (the warning, `stats.json` `bad_input`), give it the last known pose, count
    /// it as lost (`untracked_frames`) and go on; the next good frame relocalises (the
    /// default).
    #[default]
    Skip,
    /// End the run with the error.
    Stop,
}

impl BadFramePolicy {
    /// The command line's name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Skip => "skip",
            Self::Stop => "stop",
        }
    }
}

/// How a stereo run finds the right-image match of each left keypoint.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum StereoMethod {
    /// `rows` for the learned extractors (one network pass per frame), `descriptors` for ORB.
    Auto,
    /// ORB-SLAM2's: right-image keypoints and descriptors (the extractor runs on both images).
    Descriptors,
    /// Patch correlation along the rectified row ([`ssp_slam::stereo_rows`]; left image only).
    Rows,
}

impl StereoMethod {
    /// The command line's name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Auto => "auto",
            Self::Descriptors => "descriptors",
            Self::Rows => "rows",
        }
    }
}

/// Why a monocular run never initialised, from its initialisation steps: how many steps ended
/// each way (the outcome up to its first `:`), the most keypoints a frame had, and the option
/// to try when frames had too few keypoints.
fn mono_init_summary(log: &[ssp_slam::InitRecord]) -> String {
    let mut kinds: Vec<(&str, usize)> = Vec::new();
    for r in log {
        let kind = r.outcome.split(':').next().unwrap_or("");
        match kinds.iter_mut().find(|(k, _)| *k == kind) {
            Some((_, n)) => *n += 1,
            None => kinds.push((kind, 1)),
        }
    }
    kinds.sort_by_key(|k| std::cmp::Reverse(k.1));
    let most = log.iter().map(|r| r.keypoints).max().unwrap_or(0);
    let steps = kinds
        .iter()
        .map(|(k, n)| format!("{k} ({n})"))
        .collect::<Vec<_>>()
        .join(", ");
    let hint = if kinds.iter().any(|(k, _)| *k == "too few keypoints") {
        "; a lower --detection-threshold gives more keypoints"
    } else {
        ""
    };
    format!(
        "monocular initialisation found no pair of frames with enough matches and parallax \
         (steps: {steps}; at most {most} keypoints in a frame{hint}; each step is in stats.json \
         `initialisation`)"
    )
}

/// Why `ssp run` refuses `--precision int8` with a scales file (or none): `why` is the file's
/// failed SLAM validation ([`ssp_features::int8::Int8Scales::slam_ready`]) or its absence.
pub fn int8_refusal(scales: Option<&Path>, why: &str) -> String {
    format!(
        "--precision int8 is refused by ssp run for {}: {why}. int8 tracks only with scales \
         validated in SLAM (mean ATE within {}x of bf16 on every validation sequence; Magic \
         Leap's sp-v1 with its photo-calibrated scales loses the demo sequence: 58.9 m against \
         0.34 m). Use auto or bf16, or validate the scales (`ssp weights int8-accept`, \
         docs/RESULTS.md \"int8 in SLAM\")",
        scales.map_or_else(
            || "this model (no int8 scales)".to_string(),
            |p| p.display().to_string()
        ),
        ssp_features::int8::INT8_MAX_ATE_RATIO
    )
}

/// The extractor, its scale pyramid and, for SuperPoint, the precision it runs at.
type BuiltExtractor = (Box<dyn Extractor>, ScalePyramid, Option<SelectedPrecision>);

fn build_extractor(
    spec: &RunSpec,
    input_scale: f32,
    model: &ModelChoice,
    model_threshold: Option<f32>,
    cfg: &RunConfig,
    semantic: bool,
) -> Result<BuiltExtractor> {
    let n_features = cfg.orb_value(|o| o.n_features, ORB_FEATURES);
    let default_precision = matches!(spec.precision.as_str(), "auto" | "f32");
    match model.arch {
        ExtractorArch::Orb if !default_precision || spec.int8_scales.is_some() => bail!(
            "--precision {} / --int8-scales apply to the SuperPoint extractors, not to --arch orb",
            spec.precision
        ),
        ExtractorArch::Orb if input_scale != 1.0 => bail!(
            "--input-scale {} applies to the learned extractors (sp-v1, sp, ssp); ORB has its own \
             scale pyramid ([orb] scale_factor, n_levels)",
            input_scale
        ),
        ExtractorArch::Orb => {
            let scale = cfg.orb_value(|o| o.scale_factor, ORB_SCALE);
            let levels = cfg.orb_value(|o| o.n_levels, ORB_LEVELS);
            let orb = OrbExtractor::new(
                i32::try_from(n_features)
                    .ok()
                    .context("n_features too large")?,
                scale as f32,
                i32::try_from(levels).ok().context("n_levels too large")?,
            )?;
            Ok((Box::new(orb), ScalePyramid::new(scale, levels)?, None))
        }
        ExtractorArch::Sift => {
            bail!("--arch sift is not supported by ssp run (orb, sp-v1, sp, ssp)")
        }
        arch => {
            let int8_scales = spec.int8_scales.clone();
            let mut ex = ExtractorSpec {
                weights: model.weights.clone(),
                threshold: detection_threshold(spec, model_threshold),
                top_k: Some(spec.top_k.unwrap_or(n_features as usize)),
                device: spec.device.clone(),
                precision: spec.precision.clone(),
                int8_scales,
                semantic: semantic && arch == ExtractorArch::Ssp,
                // SLAM and its recordings need the keypoints' classes, not the label map.
                label_map: false,
                ..ExtractorSpec::new(arch)
            };
            let mut selected = ex.selected_precision()?;
            if selected.precision == Precision::Int8 {
                match ex
                    .int8_validation()
                    .map_err(|(path, why)| int8_refusal(path.as_deref(), &why))
                {
                    Ok(_) => {}
                    Err(e) if spec.allow_unvalidated_int8 => {
                        tracing::warn!("--allow-unvalidated-int8: running anyway; {e}");
                        selected.reason = format!(
                            "{}; NOT validated in SLAM (--allow-unvalidated-int8)",
                            selected.reason
                        );
                    }
                    Err(e) => bail!("{e}"),
                }
            }
            // The extractor runs exactly the precision printed and recorded.
            ex.precision = selected.precision.name().into();
            let network: Box<dyn Extractor> = Box::new(ex.superpoint()?);
            let extractor: Box<dyn Extractor> = if input_scale == 1.0 {
                network
            } else {
                Box::new(ScaledInput::new(network, input_scale).context("--input-scale")?)
            };
            Ok((
                extractor,
                ScalePyramid::new(SINGLE_SCALE, 1)?,
                Some(selected),
            ))
        }
    }
}

/// The learned extractor's detection threshold: `--detection-threshold`, else the model's,
/// else SuperPoint's default, times `--detection-threshold-factor`.
fn detection_threshold(spec: &RunSpec, model_threshold: Option<f32>) -> f32 {
    spec.detection_threshold
        .or(model_threshold)
        .unwrap_or(ssp_features::postprocess::DEFAULT_THRESHOLD)
        * spec.threshold_factor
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
    kind: DescriptorKind,
    loaded: Option<(PathBuf, Map)>,
    localization_only: bool,
    vocabulary: Option<&Path>,
) -> Result<RunSystem> {
    let Some((path, map)) = loaded else {
        return Ok(System::without_extractor(config, kind)?);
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
    System::without_extractor(config, kind)
        .and_then(|s| s.load_map(map, mode))
        .with_context(|| format!("cannot start from the map {}", path.display()))
}

fn to_gray(img: &image::GrayImage) -> Result<GrayImage> {
    Ok(GrayImage::from_u8(
        img.width() as usize,
        img.height() as usize,
        img.as_raw(),
    )?)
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

/// The name of a tracking state in `frames.csv` and the recording.
pub fn state_str(s: TrackState) -> &'static str {
    match s {
        TrackState::Ok => "Ok",
        TrackState::Lost => "Lost",
        TrackState::NotInitialized => "NotInitialized",
    }
}

/// Writes a file atomically ([`ssp_slam::atomic_file`]: a temporary beside it, fsync, rename).
pub fn write_atomic(path: &Path, text: &str) -> Result<()> {
    ssp_slam::atomic_file::write_atomic(path, text.as_bytes())
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Runs SLAM as `spec` says, telling `observer` as it goes; writes the outputs of the module
/// doc and returns `stats.json`'s content.
pub fn run_sequence(spec: &RunSpec, observer: &mut dyn RunObserver) -> Result<RunOutputs> {
    let mono = spec.mode == Mode::Mono;
    if !(spec.threshold_factor.is_finite() && spec.threshold_factor > 0.0) {
        bail!(
            "--detection-threshold-factor {}: must be a positive number",
            spec.threshold_factor
        );
    }
    if !(spec.inject_delays_ms.is_finite() && spec.inject_delays_ms >= 0.0) {
        bail!(
            "--inject-delays {}: must be a number of milliseconds, 0 or more",
            spec.inject_delays_ms
        );
    }
    let seq = KittiSequence::open(&spec.sequence, spec.gt.as_deref())
        .with_context(|| format!("cannot open sequence {}", spec.sequence.display()))?;
    if !mono && seq.right.is_none() {
        bail!(
            "{}: no right images (image_1): stereo mode needs them",
            seq.dir.display()
        );
    }
    let cfg = match &spec.config {
        Some(p) => RunConfig::read(p)?,
        None => RunConfig::default(),
    };
    let rig = match (mono, &cfg.camera, &seq.rig) {
        // Monocular without a stereo calibration: the left camera alone.
        (true, None, None) => StereoRig::new(seq.camera, MONO_NOMINAL_BASELINE)?,
        _ => cfg.rig(&seq)?,
    };
    tch::manual_seed(spec.seed as i64);
    let threads = crate::threads::configure_thread_pools();
    observer.note(&format!(
        "threads: network {} (libtorch), SLAM loops {} (rayon: {}) on {} cores",
        threads.torch, threads.rayon, threads.rayon_source, threads.cores
    ));
    let registry = ModelRegistry::resolve(&spec.models)?;
    let model = default_model(spec.arch, spec.weights.clone(), &registry)?;
    observer.note(&format!(
        "model: {}{} ({}); {}",
        model.arch,
        model
            .weights
            .as_ref()
            .map(|w| format!(" {}", w.display()))
            .unwrap_or_default(),
        model.source,
        registry.describe()
    ));
    let wants_frames = observer.wants_frames();
    let (semantic_filter, semantic, semantic_warning) = choose_semantic_filter(spec, &cfg, &model)?;
    if let Some(w) = &semantic_warning {
        observer.warning(w);
    }
    if semantic.active {
        observer.note(&format!(
            "semantic filter: keypoints of {} removed ({})",
            semantic.classes.join(", "),
            semantic.reason
        ));
    }
    let model_threshold = ModelExtractorSettings::for_model(&model)?.detection_threshold;
    if let (None, Some(t)) = (spec.detection_threshold, model_threshold) {
        observer.note(&format!(
            "detection threshold: {t} (the model's {MODEL_EXTRACTOR_SETTINGS})"
        ));
    }
    let (input_scale, input_scale_reason) = match (model.arch, spec.input_scale) {
        (ExtractorArch::Orb, InputScale::Auto) => (1.0, "ORB: its own scale pyramid".into()),
        // The sequence's image size (read from its first frame when it was opened).
        (_, scale) => scale.resolve(seq.camera.width as usize, seq.camera.height as usize),
    };
    let (extractor, pyramid, precision) = build_extractor(
        spec,
        input_scale,
        &model,
        model_threshold,
        &cfg,
        wants_frames || semantic.active,
    )?;
    if input_scale != 1.0 {
        observer.note(&format!(
            "input scale {input_scale}: the network sees the image {} by that factor ({input_scale_reason})",
            if input_scale < 1.0 { "reduced" } else { "enlarged" }
        ));
    }
    if let Some(p) = &precision {
        observer.note(&format!("precision: {}", p.reason));
    }
    let arch = extractor.name().to_string();
    let kind = extractor.descriptor_kind();
    let vocab_path = spec
        .vocab
        .clone()
        .or_else(|| default_vocabulary(&model, &registry));
    let header = map_header(&arch, kind, &model, vocab_path.as_deref());
    let loaded = match &spec.load_map {
        Some(p) => {
            let (saved, map) = map_io::load(p)?;
            map_io::check_compatible(&saved, &header, &p.display().to_string())?;
            Some((p.clone(), map))
        }
        None => None,
    };
    let mut config = SlamConfig::new(rig, pyramid);
    config.deterministic = spec.deterministic;
    config.monocular = mono;
    if precision.is_some() {
        // Learned keypoints: ORB-SLAM2's point counts scaled to the frame's keypoints.
        config.threshold_feature_count = Some(ORB_SLAM2_FEATURES);
    }
    config.wait_for_mapper = !spec.realtime;
    if spec.inject_delays_ms > 0.0 {
        config.inject_delays = Some(ssp_slam::DelayInjection {
            max_ms: spec.inject_delays_ms,
            seed: spec.seed,
        });
    }
    let row_stereo = match spec.stereo {
        StereoMethod::Rows => true,
        StereoMethod::Descriptors => false,
        // Measured on rendered KITTI frames against true depth (docs/RESULTS.md): more
        // matches and more of them right than the right image's network pass, for 13 ms
        // instead of ~230 ms.
        StereoMethod::Auto => precision.is_some(),
    };
    if row_stereo && !mono {
        config.stereo_matching = StereoMatching::Rows(RowStereoOptions::default());
    }
    cfg.apply(&mut config, kind)?;
    config.semantic_filter = semantic_filter;
    let min_init_points = config.min_init_points;
    let scaled_thresholds = config.threshold_feature_count;
    let wait_for_mapper = config.wait_for_mapper && !config.deterministic;
    let mut system = build_system(
        config,
        kind,
        loaded,
        spec.localization_only,
        vocab_path.as_deref(),
    )?;
    if let Some(p) = &vocab_path {
        let vocab = ssp_slam::bow::Vocabulary::load_for(p, kind, descriptor_dim(kind), None)?;
        // Monocular maps close loops in Sim(3) (`SlamConfig::monocular` → `fix_scale` off).
        let loop_closing = !spec.no_loop_closing;
        system.enable_back_end(std::sync::Arc::new(vocab), loop_closing, spec.seed)?;
    } else {
        observer.note(&format!(
            "no vocabulary for {}: no relocalisation, no loop closing",
            model.arch
        ));
    }

    let n = spec.max_frames.unwrap_or(usize::MAX).min(seq.len());
    if n == 0 {
        bail!("{}: no frames to run", seq.dir.display());
    }
    let gt_world = seq.ground_truth.as_deref().map(relative_to_first);
    observer.start(&RunStart {
        name: format!(
            "{} {}",
            seq.dir
                .file_name()
                .map(|f| f.to_string_lossy().into_owned())
                .unwrap_or_default(),
            arch
        ),
        rig: &rig,
        gt_world: gt_world.as_deref(),
        frames: n,
    })?;
    let mut bad_input = Vec::new();
    let mut rows = Vec::with_capacity(n);
    let t0 = Instant::now();
    let feed = Feed {
        seq: &seq,
        frames: n,
        mono,
        right_features: !mono && !row_stereo,
        record_keypoints: wants_frames,
        realtime: spec.realtime,
        on_bad_frame: spec.on_bad_frame,
        torch_threads: tch::get_num_threads(),
    };
    let mut lag = LagStats::default();
    let mut rss_samples = Vec::new();
    let looped = std::thread::scope(|scope| -> Result<()> {
        // One frame ahead: frame i+1 is loaded and extracted while frame i is tracked.
        let (tx, rx) = std::sync::mpsc::sync_channel::<Result<FeedItem>>(PIPELINE_DEPTH);
        let producer = scope.spawn(move || feed.run(extractor, t0, &tx));
        let mut outcome = Ok(());
        for i in 0..n {
            let item = match rx.recv() {
                Ok(item) => item,
                Err(_) => break,
            };
            let step = item.and_then(|item| match item {
                FeedItem::Frame(x) => {
                    lag.add(x.lag_ms, x.period_ms);
                    track_one(
                        &mut system,
                        i,
                        *x,
                        &seq,
                        observer,
                        &mut rows,
                        &mut bad_input,
                        gt_world.as_deref(),
                    )
                }
                FeedItem::Unreadable(why) => {
                    let ts = seq.times[i];
                    system.record_unreadable_frame(ts)?;
                    tracing::warn!("frame {i}: skipped: {why}");
                    bad_input.push((i, format!("unreadable, skipped: {why}")));
                    rows.push(FrameRow {
                        timestamp: ts,
                        state: "Unreadable",
                        inliers: 0,
                        keyframe: false,
                    });
                    Ok(())
                }
            });
            if let Err(e) = step {
                outcome = Err(e);
                break;
            }
            if i % RSS_SAMPLE_FRAMES == 0 || i + 1 == n {
                if let Some((rss, _)) = memory_mb() {
                    rss_samples.push((i, rss));
                }
            }
        }
        // Unblocks the producer if tracking stopped early.
        drop(rx);
        producer
            .join()
            .map_err(|_| crate::AppError::msg("the extraction thread panicked"))?;
        outcome
    });
    // A run that fails part-way (a SLAM thread's error, out of memory) still writes what it
    // has: the trajectory of the frames before the failure and stats.json with status
    // `failed` and the error; then the error ends the command.
    let shutdown = system.shutdown();
    let failure: Option<crate::AppError> = match (looped, shutdown) {
        (Err(e), _) => Some(e),
        (Ok(()), Err(e)) => Some(e.into()),
        (Ok(()), Ok(())) => None,
    };
    let wall_s = t0.elapsed().as_secs_f64();

    // Without a trajectory there is nothing to write: the first error is the one to report.
    let traj = match system.trajectory() {
        Ok(t) => t,
        Err(e) => return Err(failure.unwrap_or_else(|| e.into())),
    };
    if failure.is_none() && traj.len() != n {
        bail!("internal: {} trajectory entries for {n} frames", traj.len());
    }
    let n = traj.len();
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
    let mut warnings = Vec::new();
    let status = if not_init == n && failure.is_none() {
        let why = if mono {
            mono_init_summary(system.init_log())
        } else {
            format!(
                "stereo initialisation needs {} stereo keypoints in one frame ([slam] \
                 min_init_points = {min_init_points}{}), and the best frame had {} ({arch}); \
                 lower min_init_points in the --config TOML",
                system.init_points_needed().unwrap_or(min_init_points),
                match scaled_thresholds {
                    Some(f) => format!(", given for {f} keypoints, scaled to the frame's"),
                    None => String::new(),
                },
                system.most_stereo_points_before_init()
            )
        };
        warnings.push(format!(
            "{}: none of the {n} frames was initialised: {why}; every pose is the identity",
            seq.dir.display()
        ));
        RunStatus::NeverInitialised
    } else if let Some(e) = &failure {
        warnings.push(format!(
            "{}: the run failed after {n} frames: {}; the outputs hold those frames",
            seq.dir.display(),
            crate::error_chain(e)
        ));
        RunStatus::Failed
    } else if traj.last().is_some_and(|p| p.state == TrackState::Lost) {
        warnings.push(format!(
            "{}: tracking was lost at the last frame ({lost} frames lost in all)",
            seq.dir.display()
        ));
        RunStatus::LostAtEnd
    } else {
        RunStatus::Ok
    };
    for w in &warnings {
        observer.warning(w);
    }
    // Printed when the run started.
    warnings.splice(0..0, semantic_warning);
    std::fs::create_dir_all(&spec.out)
        .with_context(|| format!("cannot create {}", spec.out.display()))?;
    write_kitti(spec.out.join("trajectory.txt"), &poses)?;
    let (kf_t, kf_p): (Vec<f64>, Vec<Se3>) = system.keyframe_trajectory().into_iter().unzip();
    write_tum(spec.out.join("keyframes.txt"), &kf_t, &kf_p)?;
    write_frames_csv(&spec.out.join("frames.csv"), &rows, system.timings())?;

    let finished = observer.finish(&system, &poses);
    if failure.is_none() {
        finished?;
    }
    // The map of a failed run may be half-corrected: the previous map file is kept.
    if let Some(path) = spec.save_map.as_ref().filter(|_| failure.is_none()) {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("cannot create {}", dir.display()))?;
        }
        system.with_map(|m| map_io::save_with(path, m, &header, spec.map_descriptors))?;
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
    let mapped: Vec<&FrameTiming> = timings
        .iter()
        .filter(|t| t.local_map_ms > 0.0 || t.local_ba_ms > 0.0)
        .collect();
    let ms_per_keyframe = [
        ("local_map", ms_stats(mapped.iter().map(|t| t.local_map_ms))),
        ("local_ba", ms_stats(mapped.iter().map(|t| t.local_ba_ms))),
    ]
    .into_iter()
    .collect();
    let (keyframes, map_points) = system.with_map(|m| (m.num_keyframes(), m.num_map_points()));
    let relocalised: Vec<usize> = system.back_end().map_or_else(Vec::new, |b| {
        b.relocalisations().iter().map(|r| r.0).collect()
    });
    let recovered: Vec<usize> = system
        .back_end()
        .map_or_else(Vec::new, |b| b.recoveries().to_vec());
    let stats = RunStats {
        sequence: seq.dir.display().to_string(),
        mode: spec.mode.name(),
        arch,
        precision: precision.as_ref().map(|p| p.precision.name().to_string()),
        precision_reason: precision.as_ref().map(|p| p.reason.clone()),
        status,
        warnings,
        deterministic: spec.deterministic,
        stereo: (!mono).then_some(if row_stereo { "rows" } else { "descriptors" }),
        realtime: spec.realtime.then_some(lag),
        wait_for_mapper,
        mapper_waits: system.mapper_waits().0,
        mapper_wait_ms: system.mapper_waits().1,
        lock_waits: system.lock_waits(),
        inject_delays_ms: (spec.inject_delays_ms > 0.0).then_some(spec.inject_delays_ms),
        semantic_filter: SemanticFilterStats {
            keypoints_removed: system.semantic_dropped().0,
            frames_with_removals: system.semantic_dropped().1,
            ..semantic
        },
        threshold_features: scaled_thresholds,
        detection_threshold: precision
            .as_ref()
            .map(|_| detection_threshold(spec, model_threshold)),
        threads,
        input_scale,
        input_scale_reason,
        init_matching: mono.then(|| system.init_matching()),
        initialisation: system.init_log().to_vec(),
        rss_mb: rss_samples,
        peak_rss_mb: memory_mb().map(|m| m.1),
        seed: spec.seed,
        frames: n,
        keyframes,
        keyframes_culled: system.num_culled_keyframes(),
        map_points,
        frames_lost: lost,
        frames_not_initialized: not_init,
        untracked_frames: untracked,
        bad_input,
        on_bad_frame: spec.on_bad_frame,
        wall_s,
        fps: n as f64 / wall_s.max(f64::MIN_POSITIVE),
        ms,
        ms_per_keyframe,
        model,
        registry,
        gt_poses: seq.ground_truth_path.clone(),
        recording: spec.recording.clone(),
        map_saved: spec.save_map.clone(),
        map_bytes: spec
            .save_map
            .as_ref()
            .and_then(|p| std::fs::metadata(p).ok())
            .map(|m| m.len()),
        map_descriptors: spec.save_map.as_ref().map(|_| spec.map_descriptors),
        map_loaded: spec.load_map.clone(),
        localization_only: system.is_localization_only(),
        loop_closing: vocab_path.is_some() && !spec.no_loop_closing,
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
        relocalisations: relocalised.clone(),
        recoveries: recovered.clone(),
        outages: outages(
            &traj.iter().map(|p| p.state).collect::<Vec<_>>(),
            &relocalised,
            &recovered,
        ),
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
    write_atomic(&spec.out.join("stats.json"), &(text + "\n"))?;
    if let Some(e) = failure {
        return Err(crate::AppError::Context {
            context: format!(
                "the run failed after {n} frames (their trajectory and stats.json, status \
                 \"failed\", are in {})",
                spec.out.display()
            ),
            source: Box::new(e),
        });
    }
    Ok(RunOutputs {
        stats,
        out: spec.out.clone(),
    })
}

/// Frames between two samples of the resident memory in `stats.json`.
pub const RSS_SAMPLE_FRAMES: usize = 100;

/// The process's resident memory and its peak, in MB (`VmRSS`, `VmHWM` of
/// `/proc/self/status`); `None` where that file does not exist.
pub fn memory_mb() -> Option<(f64, f64)> {
    let text = std::fs::read_to_string("/proc/self/status").ok()?;
    let field = |name: &str| {
        text.lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
            .map(|kb| kb / 1024.0)
    };
    Some((field("VmRSS:")?, field("VmHWM:")?))
}

/// Frames extracted ahead of tracking: 1 (frame t+1 is extracted while frame t is tracked; a
/// deeper queue only adds latency and memory).
const PIPELINE_DEPTH: usize = 1;

/// One frame as the extraction thread hands it to tracking.
/// What the extraction thread hands to tracking for one frame.
enum FeedItem {
    /// The frame, read and extracted.
    Frame(Box<Extracted>),
    /// `--on-bad-frame skip`: the frame's images could not be read (why).
    Unreadable(String),
}

struct Extracted {
    /// The left image as read (for the observer).
    image: image::GrayImage,
    left: GrayImage,
    right: Option<GrayImage>,
    /// Left and (stereo) right features, or the extractor's error.
    features: std::result::Result<(Features, Option<Features>), String>,
    extraction_ms: f64,
    /// The left keypoints, kept for an observer that wants frames.
    keypoints: Vec<Keypoint>,
    /// `--realtime`: how late the frame's extraction started after its arrival time (ms), and
    /// the sequence's frame period (ms).
    lag_ms: f64,
    period_ms: f64,
}

/// The extraction side of the pipeline: reads each frame's images and extracts their features,
/// in its own thread, at most [`PIPELINE_DEPTH`] frames ahead of tracking. With `realtime` a
/// frame is not read before its timestamp (relative to the first frame's) has come on the
/// run's clock, as a camera delivers it.
struct Feed<'a> {
    seq: &'a KittiSequence,
    frames: usize,
    mono: bool,
    /// Extract the right image too (descriptor stereo matching).
    right_features: bool,
    record_keypoints: bool,
    realtime: bool,
    on_bad_frame: BadFramePolicy,
    /// libtorch's intra-op threads as set in the calling thread: its thread-local OpenMP
    /// setting does not carry over to a new thread, where the network ran on one core (492 ms
    /// per stereo pair in bf16 against 274 ms).
    torch_threads: i32,
}

impl Feed<'_> {
    fn run(
        &self,
        mut extractor: Box<dyn Extractor>,
        t0: Instant,
        tx: &std::sync::mpsc::SyncSender<Result<FeedItem>>,
    ) {
        tch::set_num_threads(self.torch_threads.max(1));
        let ts0 = self.seq.times.first().copied().unwrap_or(0.0);
        for i in 0..self.frames {
            let period_ms = if i > 0 {
                (self.seq.times[i] - self.seq.times[i - 1]) * 1e3
            } else {
                0.0
            };
            let mut lag_ms = 0.0;
            if self.realtime {
                let due = std::time::Duration::from_secs_f64((self.seq.times[i] - ts0).max(0.0));
                let now = t0.elapsed();
                if now < due {
                    std::thread::sleep(due - now);
                } else {
                    lag_ms = (now - due).as_secs_f64() * 1e3;
                }
            }
            let read = match (self.read(i), self.on_bad_frame) {
                (Err(e), BadFramePolicy::Skip) => {
                    if tx
                        .send(Ok(FeedItem::Unreadable(crate::error_chain(&e))))
                        .is_err()
                    {
                        return;
                    }
                    continue;
                }
                (read, _) => read,
            };
            let item = read.and_then(|(image, left, right)| {
                let t = Instant::now();
                let features = extractor
                    .extract(&left)
                    .and_then(|l| {
                        let r = match &right {
                            Some(r) if self.right_features => Some(extractor.extract(r)?),
                            _ => None,
                        };
                        Ok((l, r))
                    })
                    .map_err(|e| e.to_string());
                let extraction_ms = t.elapsed().as_secs_f64() * 1e3;
                if let Err(why) = &features {
                    if is_out_of_memory(why) {
                        // Not a bad frame: every later frame would fail the same way.
                        bail!(
                            "frame {i}: out of memory in feature extraction ({why}); the run \
                             needs more memory than this process may use (`ulimit -v`, cgroup \
                             or machine): ssp run with the default model at 1241x376 peaks \
                             near 1.1 GB over 500 frames (docs/RESULTS.md), or use \
                             --input-scale 0.5"
                        );
                    }
                }
                let keypoints = match (&features, self.record_keypoints) {
                    (Ok((l, _)), true) => l.keypoints.clone(),
                    _ => Vec::new(),
                };
                Ok(FeedItem::Frame(Box::new(Extracted {
                    image,
                    left,
                    right,
                    features,
                    extraction_ms,
                    keypoints,
                    lag_ms,
                    period_ms,
                })))
            });
            if tx.send(item).is_err() {
                return;
            }
        }
    }

    fn read(&self, i: usize) -> Result<(image::GrayImage, GrayImage, Option<GrayImage>)> {
        let seq = self.seq;
        let image = seq.left_image(i)?;
        let left =
            to_gray(&image).with_context(|| format!("frame {i}: {}", seq.left[i].display()))?;
        let right = if self.mono {
            None
        } else {
            Some(to_gray(&seq.right_image(i)?).with_context(|| format!("frame {i}: right image"))?)
        };
        Ok((image, left, right))
    }
}

/// `stats.json`'s `semantic_filter`.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct SemanticFilterStats {
    /// What the run was asked for: `"off"`, `"dynamic"`, or `null` (the default).
    pub requested: Option<&'static str>,
    /// Whether keypoints were filtered.
    pub active: bool,
    /// Why (the default for a model with or without a semantic head, the option, or the
    /// model's lack of a head).
    pub reason: String,
    /// The movable classes removed (empty when not active).
    pub classes: Vec<String>,
    /// Keypoints removed over the run.
    pub keypoints_removed: usize,
    /// Frames that lost at least one keypoint to the filter.
    pub frames_with_removals: usize,
}

/// The semantic filter of a run (`--semantic-filter`, then `[slam] semantic_filter`, then the
/// default: `dynamic` for a model with a semantic head), with the movable classes' ids read
/// from the model's class names; a `dynamic` request for a model without a head gives a
/// warning and no filter.
fn choose_semantic_filter(
    spec: &RunSpec,
    cfg: &RunConfig,
    model: &ModelChoice,
) -> Result<(
    ssp_slam::SemanticFilter,
    SemanticFilterStats,
    Option<String>,
)> {
    use crate::config::SemanticFilterName;
    let table = cfg.slam.as_ref();
    let requested = spec
        .semantic_filter
        .or_else(|| table.and_then(|t| t.semantic_filter));
    let has_head = model.arch == ExtractorArch::Ssp;
    let mut stats = SemanticFilterStats {
        requested: requested.map(SemanticFilterName::name),
        ..SemanticFilterStats::default()
    };
    let (active, reason, warning) = match (requested, has_head) {
        (Some(SemanticFilterName::Off), _) => (false, "turned off".to_string(), None),
        (None, false) => (
            false,
            format!("off: {} has no semantic head", model.arch),
            None,
        ),
        (None, true) => (
            true,
            "the default for a model with a semantic head".to_string(),
            None,
        ),
        (Some(SemanticFilterName::Dynamic), true) => (true, "asked for".to_string(), None),
        (Some(SemanticFilterName::Dynamic), false) => {
            let why = format!(
                "semantic_filter = \"dynamic\" needs a model with a semantic head (ssp); {} has \
                 none, so this run is not filtered",
                model.arch
            );
            (false, why.clone(), Some(why))
        }
    };
    stats.active = active;
    stats.reason = reason;
    if !active {
        return Ok((ssp_slam::SemanticFilter::Off, stats, warning));
    }
    let names = model_class_names(model);
    let movable: Vec<String> = table
        .and_then(|t| t.movable_classes.clone())
        .unwrap_or_else(|| {
            crate::semantic::DEFAULT_MOVABLE
                .iter()
                .map(|s| s.to_string())
                .collect()
        });
    let ids = crate::semantic::class_ids(&movable, &names).context("[slam] movable_classes")?;
    stats.classes = ids.iter().map(|&i| names[i].clone()).collect();
    let classes = ids
        .into_iter()
        .map(|i| u16::try_from(i).unwrap_or(u16::MAX))
        .collect();
    Ok((ssp_slam::SemanticFilter::Dynamic { classes }, stats, None))
}

/// The class names of a model's semantic head (its weights' `class_names`; CamVid's when the
/// weights carry none).
fn model_class_names(model: &ModelChoice) -> Vec<String> {
    model
        .weights
        .as_ref()
        .and_then(|w| ssp_features::weights::read_safetensors_metadata(w).ok())
        .and_then(|m| m.get("class_names").cloned())
        .and_then(|s| serde_json::from_str::<Vec<String>>(&s).ok())
        .filter(|v| !v.is_empty())
        .unwrap_or_else(|| {
            crate::semantic::CAMVID_CLASS_NAMES
                .iter()
                .map(|s| s.to_string())
                .collect()
        })
}

/// `--realtime`: how far extraction fell behind the frames' arrival times.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct LagStats {
    /// Frames whose extraction started more than one frame period after the frame arrived
    /// (tracking could not keep up with them).
    pub frames_late: usize,
    /// Largest delay between a frame's arrival and the start of its extraction (ms).
    pub max_lag_ms: f64,
    /// Mean of that delay over the frames (ms).
    pub mean_lag_ms: f64,
    #[serde(skip)]
    n: usize,
}

impl LagStats {
    fn add(&mut self, lag_ms: f64, period_ms: f64) {
        if period_ms > 0.0 && lag_ms > period_ms {
            self.frames_late += 1;
        }
        self.max_lag_ms = self.max_lag_ms.max(lag_ms);
        self.n += 1;
        self.mean_lag_ms += (lag_ms - self.mean_lag_ms) / self.n as f64;
    }
}

/// Whether an extractor's error says that memory ran out (libtorch's CPU allocator, CUDA's,
/// C++'s `bad_alloc`): such an error ends the run instead of skipping the frame.
pub fn is_out_of_memory(why: &str) -> bool {
    let w = why.to_ascii_lowercase();
    [
        "can't allocate memory",
        "cannot allocate memory",
        "out of memory",
        "bad_alloc",
    ]
    .iter()
    .any(|k| w.contains(k))
}

/// Tracks one extracted frame and tells the observer.
#[allow(clippy::too_many_arguments)]
fn track_one(
    system: &mut RunSystem,
    i: usize,
    x: Extracted,
    seq: &KittiSequence,
    observer: &mut dyn RunObserver,
    rows: &mut Vec<FrameRow>,
    bad_input: &mut Vec<(usize, String)>,
    gt_world: Option<&[Se3]>,
) -> Result<()> {
    let ts = seq.times[i];
    let tracked = match &x.right {
        None => {
            let features = x.features.map(|(l, _)| l);
            system.track_mono_extracted(&x.left, features, x.extraction_ms, ts)
        }
        Some(right) => {
            system.track_stereo_extracted(&x.left, right, x.features, x.extraction_ms, ts)
        }
    };
    let result = match tracked {
        Ok(r) => {
            let (kfs, mps) = system.with_map(|m| (m.num_keyframes(), m.num_map_points()));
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
        timestamp: ts,
        state: result
            .as_ref()
            .map_or("BadInput", |(r, _, _)| state_str(r.state)),
        inliers: result.as_ref().map_or(0, |(r, _, _)| r.inliers),
        keyframe: result
            .as_ref()
            .is_some_and(|(r, _, _)| r.keyframe.is_some()),
    });
    observer.frame(&FrameEvent {
        index: i,
        timestamp: ts,
        image: &x.image,
        result: result.as_ref().map(|(r, k, m)| (r, *k, *m)),
        system,
        keypoints: &x.keypoints,
        gt_T_w_c: gt_world.and_then(|g| g.get(i).copied()),
    })
}

/// Poses relative to the first one (`T_0^-1 · T_i`), so that a ground truth starts at the
/// origin as the estimate does.
pub fn relative_to_first(poses: &[Se3]) -> Vec<Se3> {
    match poses.first() {
        Some(first) => {
            let T_0_w = first.inverse();
            poses.iter().map(|p| T_0_w.compose(p)).collect()
        }
        None => Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn out_of_memory_errors_are_recognised() {
        // libtorch's CPU allocator under `ulimit -v 700000` (measured), CUDA's, C++'s.
        let cpu = "oneDNN operator (shim): mkldnn::_convolution_pointwise: [enforce fail at \
                   alloc_cpu.cpp:127] err == 0. DefaultCPUAllocator: can't allocate memory: you \
                   tried to allocate 15335424 bytes. Error code 12 (Cannot allocate memory)";
        assert!(is_out_of_memory(cpu));
        assert!(is_out_of_memory(
            "CUDA out of memory. Tried to allocate 20.00 MiB"
        ));
        assert!(is_out_of_memory("std::bad_alloc"));
        assert!(!is_out_of_memory("image is 4x4, need at least 16x16"));
    }

    #[test]
    fn outages_are_runs_of_lost_frames_with_how_they_ended() {
        use TrackState::{Lost as L, NotInitialized as N, Ok as K};
        let states = [N, N, K, L, L, K, K, L, K, L, L];
        let o = outages(&states, &[5], &[8]);
        let want = |first, last, at: Option<usize>, by: Option<&'static str>| Outage {
            first,
            last,
            recovered_at: at,
            by,
        };
        assert_eq!(
            o,
            vec![
                want(3, 4, Some(5), Some("relocalisation")),
                want(7, 7, Some(8), Some("prediction")),
                want(9, 10, None, None),
            ]
        );
        assert_eq!(
            outages(&[K, L, K], &[], &[]),
            vec![want(1, 1, Some(2), Some("tracking"))]
        );
    }

    #[test]
    fn a_spec_writes_the_command_line_that_runs_it() {
        let mut spec = RunSpec::new("seq/00", "out/0");
        spec.arch = Some(ExtractorArch::Orb);
        spec.seed = 3;
        spec.deterministic = true;
        spec.top_k = Some(500);
        spec.mode = Mode::Mono;
        assert_eq!(
            spec.to_args().join(" "),
            "run seq/00 --mode mono --arch orb --seed 3 --out out/0 --top-k 500 --deterministic"
        );
    }

    #[test]
    fn a_missing_sequence_names_the_folder() {
        let spec = RunSpec::new("/nonexistent/seq", "/nonexistent/out");
        let e = crate::error_chain(&run_sequence(&spec, &mut Silent).unwrap_err());
        assert!(e.contains("/nonexistent/seq"), "{e}");
    }
}
