//! `ssp run`: stereo SLAM ([`ssp_slam::System`]) over a KITTI-format sequence folder.
//!
//! ```text
//! ssp run SEQUENCE_DIR [--config configs/KITTI00-02.toml | ORB-SLAM2.yaml] [--mode stereo]
//!         [--arch orb|sp-v1|sp|ssp] [--weights FILE] [--out DIR] [--deterministic] [--seed S]
//!         [--max-frames N]
//! ```
//!
//! Writes
//! - `OUT/trajectory.txt`: KITTI format, one pose per input frame, `T_w_c` of the left camera
//!   (the row-major top 3×4 of the 4×4 camera → world matrix). A frame that could not be
//!   tracked (lost, not initialised, unusable input) repeats the last known pose and is listed
//!   in `stats.json`;
//! - `OUT/keyframes.txt`: TUM format (`t tx ty tz qx qy qz qw`) of the keyframes left in the
//!   map, with the sequence's `times.txt` timestamps;
//! - `OUT/stats.json`: frames, keyframes, map points, lost frames, and per component the mean
//!   and median milliseconds per frame.
//!
//! The camera comes from `--config` (the project's TOML, see `configs/`, or an ORB-SLAM2
//! settings YAML with `Camera.fx` … `Camera.bf`, `ThDepth`) or, without it or when the TOML has
//! no `[camera]` table, from the sequence's `calib.txt` (P0 and the baseline from P1).
//!
//! **Partial**: `ssp_slam` runs local mapping inline (ORB-SLAM2's deterministic order), so
//! `--deterministic` is always effectively on; the flag is accepted and recorded in the stats.
//! Only `--mode stereo` exists. `--seed` seeds libtorch (the extractors are deterministic on
//! the CPU; the seed matters only for stochastic CUDA kernels).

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
use ssp_features::{DescriptorKind, Extractor, Features, GrayImage};
use ssp_geometry::{PinholeCamera, Se3, StereoRig};
use ssp_slam::{FrameTiming, ScalePyramid, SlamConfig, SlamError, System, TrackState};

use crate::extract::{ArchArg, ExtractorArgs};

/// ORB-SLAM2's KITTI extractor settings (`KITTI00-02.yaml`: nFeatures 2000, scaleFactor 1.2,
/// nLevels 8), the defaults of the `[orb]` table.
const ORB_FEATURES: u32 = 2000;
/// See [`ORB_FEATURES`].
const ORB_SCALE: f64 = 1.2;
/// See [`ORB_FEATURES`].
const ORB_LEVELS: u32 = 8;
/// SuperPoint detects at one scale: a one-level pyramid.
const SINGLE_SCALE: f64 = 1.0;

/// Tracking mode (only stereo so far).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Mode {
    /// Rectified stereo (KITTI image_0 / image_1).
    Stereo,
}

/// Arguments of `ssp run`.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// Sequence folder (KITTI odometry `sequences/NN` or raw layout).
    pub sequence: PathBuf,
    /// Settings: the project's TOML (configs/*.toml) or an ORB-SLAM2 settings YAML. Default:
    /// the camera of the sequence's calib.txt and ORB-SLAM2's KITTI parameters.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Sensor mode.
    #[arg(long, value_enum, default_value = "stereo")]
    pub mode: Mode,
    /// Extractor: orb, sp-v1, sp, ssp.
    #[arg(long, value_enum, default_value = "orb")]
    pub arch: ArchArg,
    /// Weights file (sp, ssp; sp-v1 defaults to the shared Magic Leap weights).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Output folder.
    #[arg(long, default_value = "run-out")]
    pub out: PathBuf,
    /// Deterministic mode: local mapping inline after each keyframe (identical trajectories
    /// for the same input and seed). Currently the only mode of ssp-slam.
    #[arg(long)]
    pub deterministic: bool,
    /// Seed of libtorch's random generators.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Process only the first N frames.
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Ground-truth poses file (default: the layout's, e.g. ../../poses/NN.txt); only its
    /// presence is reported in the stats.
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Device of the SuperPoint network: cpu, cuda, cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Keep at most K SuperPoint keypoints (default: the config's `n_features`).
    #[arg(long)]
    pub top_k: Option<usize>,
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

/// `Box<dyn Extractor>` as an [`Extractor`] (the system is generic over its extractor).
struct BoxedExtractor(Box<dyn Extractor>);

impl Extractor for BoxedExtractor {
    fn name(&self) -> &str {
        self.0.name()
    }
    fn descriptor_kind(&self) -> DescriptorKind {
        self.0.descriptor_kind()
    }
    fn extract(&mut self, image: &GrayImage) -> ssp_features::Result<Features> {
        self.0.extract(image)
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
    ms: std::collections::BTreeMap<&'static str, MsStats>,
}

/// Builds the extractor and the scale pyramid it detects on.
fn build_extractor(args: &RunArgs, cfg: &RunConfig) -> Result<(BoxedExtractor, ScalePyramid)> {
    let n_features = cfg.orb_value(|o| o.n_features, ORB_FEATURES);
    match args.arch {
        ArchArg::Orb => {
            let scale = cfg.orb_value(|o| o.scale_factor, ORB_SCALE);
            let levels = cfg.orb_value(|o| o.n_levels, ORB_LEVELS);
            let orb = OrbExtractor::new(
                i32::try_from(n_features).context("n_features too large")?,
                scale as f32,
                i32::try_from(levels).context("n_levels too large")?,
            )?;
            Ok((
                BoxedExtractor(Box::new(orb)),
                ScalePyramid::new(scale, levels)?,
            ))
        }
        ArchArg::Sift => bail!("--arch sift is not supported by ssp run (orb, sp-v1, sp, ssp)"),
        _ => {
            let ex = ExtractorArgs {
                arch: args.arch,
                weights: args.weights.clone(),
                threshold: ssp_features::postprocess::DEFAULT_THRESHOLD,
                nms: ssp_features::postprocess::DEFAULT_NMS_RADIUS,
                border: ssp_features::postprocess::DEFAULT_BORDER,
                top_k: Some(args.top_k.unwrap_or(n_features as usize)),
                bilinear: false,
                subpixel: false,
                grid: None,
                device: args.device.clone(),
                precision: "f32".into(),
                threads: None,
                semantic: false,
                backend: "auto".into(),
            };
            Ok((
                BoxedExtractor(Box::new(ex.superpoint()?)),
                ScalePyramid::new(SINGLE_SCALE, 1)?,
            ))
        }
    }
}

fn to_gray(img: &image::GrayImage) -> Result<GrayImage> {
    Ok(GrayImage::from_u8(
        img.width() as usize,
        img.height() as usize,
        img.as_raw(),
    )?)
}

/// Runs `ssp run`.
pub fn run(args: RunArgs, quiet: bool) -> Result<()> {
    let Mode::Stereo = args.mode;
    let seq = KittiSequence::open(&args.sequence, args.gt.as_deref())
        .with_context(|| format!("cannot open sequence {}", args.sequence.display()))?;
    if seq.right.is_none() {
        bail!(
            "{}: no right images (image_1): stereo mode needs them",
            seq.dir.display()
        );
    }
    let cfg = match &args.config {
        Some(p) => RunConfig::read(p)?,
        None => RunConfig::default(),
    };
    let rig = cfg.rig(&seq)?;
    tch::manual_seed(args.seed as i64);
    let (extractor, pyramid) = build_extractor(&args, &cfg)?;
    let arch = extractor.name().to_string();
    let mut config = SlamConfig::new(rig, pyramid);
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
    }
    let mut system = System::new(config, extractor)?;

    let n = args.max_frames.unwrap_or(usize::MAX).min(seq.len());
    if n == 0 {
        bail!("{}: no frames to run", seq.dir.display());
    }
    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(n as u64)
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} frames {per_sec} eta {eta} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut bad_input = Vec::new();
    let t0 = Instant::now();
    for i in 0..n {
        let left = to_gray(&seq.left_image(i)?)
            .with_context(|| format!("frame {i}: {}", seq.left[i].display()))?;
        let right =
            to_gray(&seq.right_image(i)?).with_context(|| format!("frame {i}: right image"))?;
        match system.track_stereo(&left, &right, seq.times[i]) {
            Ok(r) => bar.set_message(format!(
                "{:?} kf {} mp {}",
                r.state,
                system.map().num_keyframes(),
                system.map().num_map_points()
            )),
            Err(SlamError::BadInput(msg)) => {
                tracing::warn!("frame {i}: {msg}");
                bad_input.push((i, msg));
            }
            Err(e) => return Err(e).with_context(|| format!("frame {i}")),
        }
        bar.inc(1);
    }
    system.shutdown();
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
    let stats = RunStats {
        sequence: seq.dir.display().to_string(),
        arch,
        deterministic: args.deterministic,
        seed: args.seed,
        frames: n,
        keyframes: system.map().num_keyframes(),
        keyframes_culled: system.num_culled_keyframes(),
        map_points: system.map().num_map_points(),
        frames_lost: lost,
        frames_not_initialized: not_init,
        untracked_frames: untracked,
        bad_input,
        wall_s,
        ms,
    };
    let stats_path = args.out.join("stats.json");
    std::fs::write(&stats_path, serde_json::to_string_pretty(&stats)? + "\n")
        .with_context(|| format!("cannot write {}", stats_path.display()))?;
    if !quiet {
        println!(
            "{n} frames in {wall_s:.1} s: {} keyframes, {} map points, {lost} lost, {not_init} \
             not initialised; outputs in {}",
            stats.keyframes,
            stats.map_points,
            args.out.display()
        );
    }
    Ok(())
}
