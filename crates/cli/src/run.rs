//! `ssp run`: stereo SLAM ([`ssp_slam::System`]) over a KITTI-format sequence folder: the clap
//! layer over [`ssp_app::run::run_sequence`], with a progress bar and the visualiser as its
//! observer.
//!
//! ```text
//! ssp run SEQUENCE_DIR [--config configs/KITTI00-02.toml | ORB-SLAM2.yaml] [--mode stereo|mono]
//!         [--arch orb|sp-v1|sp|ssp] [--weights FILE] [--out DIR] [--deterministic | --realtime]
//!         [--precision auto|f32|bf16|f16] [--seed S]
//!         [--max-frames N] [--rerun FILE.rrd | --rerun-connect ADDR | --spawn]
//!         [--save-map FILE] [--load-map FILE [--localization-only]] [--models DIR] [--json]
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
//! The model: without `--arch` the project's default learned model,
//! [`ssp_app::default_model`]: the shipped `ssp` model (`models/ssp*/*.safetensors` in a
//! folder marked by a `SHIPPED` file) once one exists, else `sp-v1` with Magic Leap's shared
//! weights; the run says which it used, and where it found the models
//! ([`ssp_app::registry`]: `--models DIR`, `SSP_MODELS`, beside the executable, the source
//! tree).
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
//! model, the `vocab.bin` beside its weights (built with them;
//! [`ssp_app::extractor::default_vocabulary`]);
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
use std::path::PathBuf;

use anyhow::Result;
use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use ssp_app::run::{state_str, FrameEvent, RunObserver, RunStart, RunSystem, StereoMethod};
use ssp_app::{ExtractorArch, RegistryRequest, RunSpec};
use ssp_features::Keypoint;
use ssp_geometry::Se3;
use ssp_slam::{Map, MapPointId, TrackState};

use crate::extract::ArchArg;
use crate::recorder;
use crate::viz::{FrameRecord, MapSnapshot, Target, Visualizer};

/// `--stereo`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum StereoArg {
    /// rows for the learned extractors, descriptors for ORB.
    Auto,
    /// Patch correlation along the row (one extraction per frame).
    Rows,
    /// ORB-SLAM2's descriptor matching against the right image's keypoints.
    Descriptors,
}

/// `--on-bad-frame`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BadFrameArg {
    /// Report the frame, give it the last known pose, count it as lost and go on.
    Skip,
    /// End the run with the error.
    Stop,
}

/// Tracking mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Mode {
    /// Rectified stereo (KITTI image_0 / image_1).
    Stereo,
    /// Monocular (the left images only; ORB-SLAM2's two-view initialisation).
    Mono,
}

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
    /// Folder of model folders (default: $SSP_MODELS, beside the executable, the source tree).
    #[arg(long, value_name = "DIR")]
    pub models: Option<PathBuf>,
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
    /// Feed the frames at their timestamps (times.txt), as a camera delivers them, with
    /// ORB-SLAM2's real-time local mapping (a busy mapper is interrupted instead of waited for);
    /// stats.json's `realtime` reports the frames tracking could not keep up with. Without it
    /// (offline) frames are read as fast as they are tracked and a keyframe waits for the mapper.
    #[arg(long, conflicts_with = "deterministic")]
    pub realtime: bool,
    /// Stereo depths: auto (rows for the learned extractors, descriptors for ORB), rows (the
    /// left keypoints found in the right image by patch correlation along the row: one network
    /// pass per frame), descriptors (ORB-SLAM2's: the right image's keypoints and descriptors).
    #[arg(long, value_enum, default_value = "auto")]
    pub stereo: StereoArg,
    /// A frame whose image cannot be read (a corrupt or missing PNG): skip (the default:
    /// reported in the warning and stats.json `bad_input`, its trajectory line the last known
    /// pose, counted in `untracked_frames`; the next good frame relocalises) or stop the run.
    #[arg(long, value_enum, default_value = "skip")]
    pub on_bad_frame: BadFrameArg,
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
    /// Precision of the SuperPoint network: auto (the default: int8 on a CPU with AMX-INT8 or
    /// AVX-512 VNNI when the model's int8 scales are validated in SLAM, else bf16 on a CPU with
    /// AMX/AVX-512 BF16, else f32; f16 on CUDA; printed and written to stats.json), f32, bf16,
    /// f16 (CUDA), int8 (refused with scales that are not validated in SLAM, see
    /// docs/RESULTS.md "int8 in SLAM"). ORB ignores auto and takes no other value.
    #[arg(long, default_value = "auto")]
    pub precision: String,
    /// Activation scales for --precision int8 (from `ssp weights calibrate`). Default: the
    /// model folder's int8.scales.json; for sp-v1 models/int8/sp-v1.scales.json.
    #[arg(long)]
    pub int8_scales: Option<PathBuf>,
    /// Run --precision int8 even with scales that are not validated in SLAM (the validation
    /// runs themselves); stats.json's precision_reason says so.
    #[arg(long)]
    pub allow_unvalidated_int8: bool,
    /// Keep at most K SuperPoint keypoints (default: the config's `n_features`).
    #[arg(long)]
    pub top_k: Option<usize>,
    /// SuperPoint keypoint confidence threshold (default: a trained model's own, from the
    /// `extractor.toml` beside its weights, else Magic Leap's 0.015; small images such as the
    /// 416x128 KITTI raw sample give fewer than ORB-SLAM2's 100 keypoints with 0.015).
    #[arg(long)]
    pub detection_threshold: Option<f32>,
    /// Factor on the detection threshold (default 1): a jittered operating point, e.g. 0.9 or
    /// 1.1, for repeated deterministic runs with a spread (recipes' `threshold_jitter`).
    #[arg(long, default_value_t = 1.0)]
    pub detection_threshold_factor: f32,
    /// Debug (the concurrency tests, scripts/concurrency.sh): sleep up to MS milliseconds,
    /// with probability 1/2, at each lock and hand-over point of the tracking, mapping and
    /// loop-closing threads, seeded with --seed; stats.json reports the lock waits.
    #[arg(long, value_name = "MS", default_value_t = 0.0)]
    pub inject_delays: f64,
    /// Dynamic-point rejection: dynamic (remove the keypoints of the movable classes, [slam]
    /// movable_classes, default car, pedestrian, bicyclist) or off. Default: the config's
    /// [slam] semantic_filter, else dynamic for a model with a semantic head (ssp) and off for
    /// the others.
    #[arg(long, value_parser = parse_semantic_filter)]
    pub semantic_filter: Option<ssp_app::config::SemanticFilterName>,
    /// Run the learned extractor on the image scaled by this factor, in (0, 4], or auto (the
    /// default: 1 on images of at least 320x240, such as KITTI's; on smaller ones the integer
    /// factor up to 4 that brings them to about KITTI's pixel count: 3 for 416x128).
    /// 0.5 is the real-time variant (about a quarter of the network's time; larger ATE,
    /// docs/RESULTS.md); above 1 the image is enlarged (more keypoints, s² the network's time).
    #[arg(long, value_name = "auto|S", default_value = "auto", value_parser = ssp_app::InputScale::parse)]
    pub input_scale: ssp_app::InputScale,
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
    /// How the saved map stores SuperPoint descriptors: q8 (int8 with a scale per descriptor,
    /// 0.28x the size of f32, same reload accuracy), f16 or f32. ORB's are stored as they are.
    #[arg(long, value_name = "q8|f16|f32", default_value = "q8")]
    pub map_descriptors: ssp_slam::map_io::DescriptorEncoding,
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
    /// The run specification these arguments describe.
    pub fn to_spec(&self) -> RunSpec {
        RunSpec {
            sequence: self.sequence.clone(),
            config: self.config.clone(),
            mode: match self.mode {
                Mode::Stereo => ssp_app::Mode::Stereo,
                Mode::Mono => ssp_app::Mode::Mono,
            },
            arch: self.arch.map(ExtractorArch::from),
            weights: self.weights.clone(),
            models: match &self.models {
                Some(d) => RegistryRequest::Explicit(d.clone()),
                None => RegistryRequest::Search,
            },
            out: self.out.clone(),
            deterministic: self.deterministic,
            realtime: self.realtime,
            stereo: match self.stereo {
                StereoArg::Auto => StereoMethod::Auto,
                StereoArg::Rows => StereoMethod::Rows,
                StereoArg::Descriptors => StereoMethod::Descriptors,
            },
            seed: self.seed,
            max_frames: self.max_frames,
            gt: self.gt.clone(),
            device: self.device.clone(),
            precision: self.precision.clone(),
            int8_scales: self.int8_scales.clone(),
            allow_unvalidated_int8: self.allow_unvalidated_int8,
            top_k: self.top_k,
            detection_threshold: self.detection_threshold,
            threshold_factor: self.detection_threshold_factor,
            input_scale: self.input_scale,
            on_bad_frame: match self.on_bad_frame {
                BadFrameArg::Skip => ssp_app::run::BadFramePolicy::Skip,
                BadFrameArg::Stop => ssp_app::run::BadFramePolicy::Stop,
            },
            save_map: self.save_map.clone(),
            map_descriptors: self.map_descriptors,
            load_map: self.load_map.clone(),
            vocab: self.vocab.clone(),
            no_loop_closing: self.no_loop_closing,
            localization_only: self.localization_only,
            recording: self.rerun.clone(),
            inject_delays_ms: self.inject_delays,
            semantic_filter: self.semantic_filter,
        }
    }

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

/// The command line's observer of a run: notes on stderr, a progress bar, and the recording.
pub struct CliObserver {
    /// Print notes (not with `-q` or `--json`).
    pub verbose: bool,
    target: Option<Target>,
    viewer: Option<Box<dyn Visualizer>>,
    bar: ProgressBar,
}

impl CliObserver {
    /// An observer that records to `target` when given.
    pub fn new(verbose: bool, target: Option<Target>) -> Self {
        Self {
            verbose,
            target,
            viewer: None,
            bar: ProgressBar::hidden(),
        }
    }
}

impl RunObserver for CliObserver {
    fn wants_frames(&self) -> bool {
        self.target.is_some()
    }

    fn note(&mut self, text: &str) {
        if self.verbose {
            eprintln!("{text}");
        }
    }

    fn warning(&mut self, text: &str) {
        self.bar.suspend(|| eprintln!("warning: {text}"));
    }

    fn start(&mut self, start: &RunStart<'_>) -> ssp_app::Result<()> {
        if let Some(t) = &self.target {
            let mut v = recorder::open(t, &start.name).map_err(app_error)?;
            v.setup(start.rig, start.gt_world).map_err(app_error)?;
            self.viewer = Some(v);
        }
        if self.verbose {
            self.bar = ProgressBar::new(start.frames as u64);
            self.bar.set_style(
                ProgressStyle::with_template(
                    "{bar:40} {pos}/{len} frames {per_sec} eta {eta} {msg}",
                )
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
            );
        }
        Ok(())
    }

    fn frame(&mut self, e: &FrameEvent<'_>) -> ssp_app::Result<()> {
        if let Some((r, kfs, mps)) = e.result {
            self.bar
                .set_message(format!("{:?} kf {kfs} mp {mps}", r.state));
            if let Some(v) = self.viewer.as_mut() {
                let system = e.system;
                let (keypoints, points) = match system.last_frame_observations() {
                    Some((k, p)) => (k, Some(p)),
                    None => (e.keypoints.to_vec(), None),
                };
                let (tracked, matches) = match &points {
                    Some(p) => {
                        let (t, m) = system.with_map(|map| tracks_and_matches(&keypoints, p, map));
                        (Some(t), m)
                    }
                    None => (None, Vec::new()),
                };
                v.frame(&FrameRecord {
                    index: e.index,
                    timestamp: e.timestamp,
                    image: e.image,
                    keypoints: &keypoints,
                    tracked: tracked.as_deref(),
                    matches: &matches,
                    T_w_c: (r.state == TrackState::Ok).then_some(r.T_w_c),
                    gt_T_w_c: e.gt_T_w_c,
                    timing: r.timing,
                    state: state_str(r.state),
                    keyframes: kfs,
                    map_points: mps,
                })
                .map_err(app_error)?;
                if r.keyframe.is_some() {
                    let snap = system.with_map(MapSnapshot::of);
                    v.map(e.index, &snap).map_err(app_error)?;
                }
            }
        }
        self.bar.inc(1);
        Ok(())
    }

    fn finish(&mut self, system: &RunSystem, poses: &[Se3]) -> ssp_app::Result<()> {
        self.bar.finish_and_clear();
        if let Some(v) = self.viewer.as_mut() {
            let n = poses.len();
            let mut snap = system.with_map(MapSnapshot::of);
            let loops: Vec<(u32, u32)> = system.back_end().map_or_else(Vec::new, |b| {
                b.closer
                    .events()
                    .iter()
                    .map(|e| (e.current.0, e.loop_kf.0))
                    .collect()
            });
            snap.set_loops(&loops);
            v.map(n.saturating_sub(1), &snap).map_err(app_error)?;
            v.trajectory(n.saturating_sub(1), poses)
                .map_err(app_error)?;
            v.finish().map_err(app_error)?;
        }
        Ok(())
    }
}

/// An error of the binary's visualiser as the application layer's.
fn app_error(e: anyhow::Error) -> ssp_app::AppError {
    ssp_app::AppError::msg(format!("{e:#}"))
}

/// Runs `ssp run`.
pub fn run(args: RunArgs, quiet: bool) -> Result<()> {
    let spec = args.to_spec();
    let mut observer = CliObserver::new(!quiet && !args.json, args.viz_target());
    let outputs = ssp_app::run_sequence(&spec, &mut observer)?;
    let stats = &outputs.stats;
    if args.json {
        println!("{}", serde_json::to_string(stats)?);
    } else if !quiet {
        println!(
            "{} frames in {:.1} s ({:.1} fps): {} keyframes, {} map points, {} lost, \
             {} not initialised; outputs in {}",
            stats.frames,
            stats.wall_s,
            stats.fps,
            stats.keyframes,
            stats.map_points,
            stats.frames_lost,
            stats.frames_not_initialized,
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

/// `off` / `dynamic`.
fn parse_semantic_filter(s: &str) -> Result<ssp_app::config::SemanticFilterName, String> {
    use ssp_app::config::SemanticFilterName;
    match s {
        "off" => Ok(SemanticFilterName::Off),
        "dynamic" => Ok(SemanticFilterName::Dynamic),
        _ => Err(format!("'{s}' is not off or dynamic")),
    }
}
