//! # ssp-synth
//!
//! Synthetic KITTI-format stereo driving sequences with ground truth.
//!
//! A textured 3-D street world (road with lane markings, pavements, building façades, parked
//! cars, lamp poles, signs, trees, fences, pedestrians, cyclists, sky) is generated along a
//! camera path ([`path`], [`world`]) and ray cast ([`render`]) into a rectified stereo pair with
//! KITTI's intrinsics and baseline. The output is exactly KITTI's odometry layout plus ground
//! truth:
//!
//! ```text
//! ROOT/sequences/NN/image_0/000000.png   left grey 8-bit
//! ROOT/sequences/NN/image_1/000000.png   right grey 8-bit
//! ROOT/sequences/NN/semantic_0/000000.png  CamVid class ids 0..10 (11 void), 8-bit
//! ROOT/sequences/NN/depth_0/000000.png   left depth z_c in millimetres, 16-bit, 0 = none
//! ROOT/sequences/NN/calib.txt            P0..P3 (+ Tr), 12 numbers each, "%.12e"
//! ROOT/sequences/NN/times.txt            seconds, 10 Hz, "%e"
//! ROOT/sequences/NN/world.json           scene, seed, options — written last
//! ROOT/poses/NN.txt                      T_c0_ck, 3x4 row-major, "%e"
//! ```
//!
//! `P0 = K [I | 0]` and `P1 = K [I | (−b, 0, 0)ᵀ]`, so P1's fourth element is `−fx·b` as in
//! KITTI; `P2 = P0`, `P3 = P1` (there are no colour cameras). Depth is stored for the ray
//! through the pixel centre (integer coordinates), rounded to the millimetre.
//!
//! **Completeness.** A run renders into `ROOT/sequences/NN.partial/`; at the end it writes
//! `world.json` (with `"complete": true`), moves the poses file into place
//! (`poses/NN.txt.partial` → `poses/NN.txt`) and finally renames the folder to
//! `sequences/NN`. An interrupted run therefore never leaves a `sequences/NN` folder; a rerun
//! removes its own stale `.partial` leftovers. Readers can additionally require
//! `world.json` for synthetic sequences.
//!
//! **Determinism.** The world is a function of (path, seed, textures); the noise field is hashed
//! from (seed, frame, camera, pixel); exposure follows a seeded random walk; PNG encoding and
//! JSON serialisation are deterministic. Same options → byte-identical files, whatever the
//! number of threads.
//!
//! **Faults** (`--faults`, comma-separated, frame numbers of the path before dropping):
//! `black:I[-J]` (all-zero images), `frozen:I[-J]` (the images repeat those of frame I−1),
//! `drop:I-J` (frames not written at all: image numbering stays contiguous, `times.txt` jumps),
//! `swap:I[-J]` (left and right images exchanged: a miswired rig), `exposure:I[-J][xG]` (the
//! exposure gain times G, default [`DEFAULT_EXPOSURE_JUMP`]: a sudden jump of the auto
//! exposure, saturating at 255; `world.json` `options.exposure_gain_of_image` includes it).
//! Ground truth (poses, semantic, depth) always describes the true pose of the frame.
//!
//! Limitations (left for later): no cast shadows, no moving objects, a single ground plane
//! (KITTI paths with hills are fitted by one plane; the residual is in `world.json`). Speed:
//! [`bench`] (`ssp synth --bench`) times rendering alone, PNG encoding alone and the full run;
//! figures, CPU s per frame and the machine load are in docs/RESULTS.md. The ORB acceptance test
//! (≥ 500 keypoints, matches consistent with the ground-truth essential matrix) is
//! `crates/cli/tests/synth_features.rs`.

#![allow(non_snake_case)]
#![warn(missing_docs)]
#![cfg_attr(not(test), deny(clippy::unwrap_used, clippy::expect_used))]

pub mod path;
pub mod render;
pub mod texture;
pub mod world;

#[cfg(test)]
mod tests;

pub use path::{Preset, CAMERA_HEIGHT_M};
pub use world::{Class, CLASS_COLOURS};

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::ImageEncoder;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use render::{render_stereo, render_view, Tracer, ViewOptions};
use serde_json::json;
use ssp_datasets::kitti::PARTIAL_SUFFIX;
pub use ssp_datasets::{DatasetError, Result};
use ssp_geometry::{PinholeCamera, Se3, StereoRig, Vec3};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use world::{build_world, TextureSet};

/// KITTI odometry intrinsics of the grey cameras (sequences 00-02 calib.txt).
pub const KITTI_FX: f64 = 718.856;
/// KITTI fy.
pub const KITTI_FY: f64 = 718.856;
/// KITTI cx.
pub const KITTI_CX: f64 = 607.1928;
/// KITTI cy.
pub const KITTI_CY: f64 = 185.2157;
/// KITTI image width.
pub const KITTI_WIDTH: u32 = 1241;
/// KITTI image height.
pub const KITTI_HEIGHT: u32 = 376;
/// KITTI stereo baseline (metres): `−P1[0,3]/fx = 386.1448/718.856 ≈ 0.5372` (sequences
/// 00-02 calib.txt), so that the written P1 equals KITTI's.
pub const KITTI_BASELINE_M: f64 = 386.1448 / 718.856;
/// KITTI frame rate.
pub const FRAME_RATE_HZ: f64 = 10.0;
/// Smallest image side accepted.
const MIN_IMAGE_SIDE: u32 = 16;
/// Largest image side accepted.
const MAX_IMAGE_SIDE: u32 = 8192;
/// Mean reversion of the exposure random walk per frame.
const EXPOSURE_REVERSION: f64 = 0.95;
/// Largest log-gain of the exposure walk.
const MAX_LOG_GAIN: f64 = 0.5;
/// Linux clock ticks per second of `/proc/self/stat` times (`USER_HZ`, fixed at 100 on
/// every Linux architecture we build for).
const CLOCK_TICKS_PER_S: f64 = 100.0;
/// PNG row filter (see [`encode_png`]).
const PNG_FILTER: FilterType = FilterType::Adaptive;
/// Version tag in world.json.
pub const WORLD_FORMAT: &str = "ssp-synth world v1";

/// Where the camera path comes from.
#[derive(Debug, Clone, PartialEq)]
pub enum PathSource {
    /// A built-in path.
    Preset(Preset),
    /// A KITTI poses file.
    PosesFile(PathBuf),
}

/// Where the textures come from.
#[derive(Debug, Clone, PartialEq)]
pub enum TextureSource {
    /// Photographs in a folder (recursively).
    Photos(PathBuf),
    /// Procedural noise only (when asked for explicitly).
    Procedural,
}

/// A robustness fault injected into the images.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Fault {
    /// Frames `from..=to` are all black.
    Black {
        /// First frame.
        from: usize,
        /// Last frame.
        to: usize,
    },
    /// Frames `from..=to` repeat the images of frame `from − 1`.
    Frozen {
        /// First frame.
        from: usize,
        /// Last frame.
        to: usize,
    },
    /// Frames `from..=to` are not written.
    Drop {
        /// First frame.
        from: usize,
        /// Last frame.
        to: usize,
    },
    /// Frames `from..=to` have their left and right images exchanged (a miswired rig).
    Swap {
        /// First frame.
        from: usize,
        /// Last frame.
        to: usize,
    },
    /// Frames `from..=to` are taken at `gain` times the exposure (a sudden jump of the auto
    /// exposure; grey levels saturate at 255).
    Exposure {
        /// First frame.
        from: usize,
        /// Last frame.
        to: usize,
        /// Exposure factor (> 0).
        gain: f64,
    },
}

/// Exposure factor of an `exposure:I[-J]` fault without `xG` (+1.3 stops).
pub const DEFAULT_EXPOSURE_JUMP: f64 = 2.5;

impl Fault {
    /// The frames the fault covers, `from..=to`.
    pub fn frames(&self) -> std::ops::RangeInclusive<usize> {
        match *self {
            Fault::Black { from, to }
            | Fault::Frozen { from, to }
            | Fault::Drop { from, to }
            | Fault::Swap { from, to }
            | Fault::Exposure { from, to, .. } => from..=to,
        }
    }
}

/// Parses a fault specification such as `black:10,frozen:20-22,drop:30-40,swap:50,exposure:60-65x0.4`.
pub fn parse_faults(spec: &str) -> Result<Vec<Fault>> {
    let here = Path::new("--faults");
    let mut out = Vec::new();
    for item in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let bad = |msg: &str| {
            DatasetError::invalid(
                here,
                format!(
                    "bad fault '{item}': {msg} (expected black:I[-J], frozen:I[-J], drop:I-J, \
                     swap:I[-J] or exposure:I[-J][xGAIN])"
                ),
            )
        };
        let (kind, range) = item.split_once(':').ok_or_else(|| bad("missing ':'"))?;
        let kind = kind.trim();
        let (range, gain) = match range.split_once(['x', 'X']) {
            Some((r, g)) if kind == "exposure" => {
                let g: f64 = g.trim().parse().map_err(|_| bad("gain is not a number"))?;
                if !(g.is_finite() && g > 0.0) {
                    return Err(bad("gain must be a positive number"));
                }
                (r, g)
            }
            _ => (range, DEFAULT_EXPOSURE_JUMP),
        };
        let (a, b) = match range.split_once('-') {
            Some((a, b)) => (a, b),
            None => (range, range),
        };
        let from: usize = a.trim().parse().map_err(|_| bad("frame is not a number"))?;
        let to: usize = b.trim().parse().map_err(|_| bad("frame is not a number"))?;
        if to < from {
            return Err(bad("range ends before it starts"));
        }
        out.push(match kind {
            "black" => Fault::Black { from, to },
            "frozen" => {
                if from == 0 {
                    return Err(bad("frame 0 has no previous frame to freeze on"));
                }
                Fault::Frozen { from, to }
            }
            "drop" => Fault::Drop { from, to },
            "swap" => Fault::Swap { from, to },
            "exposure" => Fault::Exposure { from, to, gain },
            _ => return Err(bad("unknown kind")),
        });
    }
    Ok(out)
}

/// All options of a synthetic sequence.
#[derive(Debug, Clone)]
pub struct SynthOptions {
    /// Camera path.
    pub source: PathSource,
    /// The KITTI 00 poses file used by the `kitti00` preset.
    pub kitti00_poses: PathBuf,
    /// The KITTI 06 poses file used by the `kitti06` preset.
    pub kitti06_poses: PathBuf,
    /// Dataset root (`ROOT` in the layout above).
    pub out_root: PathBuf,
    /// Sequence number (0..=99).
    pub seq: u32,
    /// Frames to render (default: the preset's, or all poses of a file from `start`).
    pub frames: Option<usize>,
    /// First pose of a poses file (or of the preset's path).
    pub start: usize,
    /// Take every `stride`-th pose.
    pub stride: usize,
    /// World and noise seed.
    pub seed: u64,
    /// Image width (default KITTI's, scaled for `tiny`).
    pub width: Option<u32>,
    /// Image height.
    pub height: Option<u32>,
    /// Faults.
    pub faults: Vec<Fault>,
    /// Textures.
    pub textures: TextureSource,
    /// Sensor noise (grey levels, standard deviation).
    pub noise_sigma: f32,
    /// Exposure random-walk step (log gain per frame; 0 = constant exposure).
    pub exposure_sigma: f64,
    /// Motion-blur samples per frame (odd; 1 = off).
    pub motion_blur: usize,
    /// Shutter time as a fraction of the frame interval (motion blur).
    pub shutter: f64,
    /// Edge anti-aliasing.
    pub aa_edges: bool,
    /// Fill the open ground near the path with building blocks (world module doc, "Blocks");
    /// `None`: the preset's default ([`Preset::default_blocks`]; off for a poses file).
    pub blocks: Option<bool>,
}

impl SynthOptions {
    /// Whether the world gets building blocks: [`SynthOptions::blocks`], else the preset's
    /// default.
    pub fn effective_blocks(&self) -> bool {
        self.blocks.unwrap_or(match &self.source {
            PathSource::Preset(p) => p.default_blocks(),
            PathSource::PosesFile(_) => false,
        })
    }

    /// Points the `kitti00` and `kitti06` presets at the real poses files of a shared data
    /// folder: `DATA/kitti/poses/00.txt` and `06.txt`.
    pub fn use_kitti_poses_in(&mut self, data_dir: &Path) {
        self.kitti00_poses = data_dir.join("kitti/poses/00.txt");
        self.kitti06_poses = data_dir.join("kitti/poses/06.txt");
    }

    /// Options with the defaults of the CLI for a source and output.
    pub fn new(source: PathSource, out_root: PathBuf, seq: u32, textures: TextureSource) -> Self {
        Self {
            source,
            kitti00_poses: PathBuf::from("../shared/data/kitti/poses/00.txt"),
            kitti06_poses: PathBuf::from("../shared/data/kitti/poses/06.txt"),
            out_root,
            seq,
            frames: None,
            start: 0,
            stride: 1,
            seed: 0,
            width: None,
            height: None,
            faults: Vec::new(),
            textures,
            noise_sigma: 1.0,
            exposure_sigma: 0.0,
            motion_blur: 1,
            shutter: 0.3,
            aa_edges: true,
            blocks: None,
        }
    }
}

/// What a finished run wrote.
#[derive(Debug, Clone)]
pub struct SynthSummary {
    /// The sequence folder.
    pub sequence_dir: PathBuf,
    /// The poses file.
    pub poses_file: PathBuf,
    /// Frames written.
    pub frames_written: usize,
    /// Image size.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Number of object primitives in the world.
    pub primitives: usize,
    /// Wall time of the rendering and writing (seconds; setup excluded).
    pub seconds: f64,
    /// CPU seconds of the process over the same interval (all threads), if measurable.
    pub cpu_seconds: Option<f64>,
}

/// What the images of one frame show.
#[derive(Debug, Clone, Copy, PartialEq)]
enum ImageSpec {
    Render(usize),
    Black,
}

/// The left camera and stereo rig of the options.
pub fn stereo_rig(preset_scale: f64, width: Option<u32>, height: Option<u32>) -> Result<StereoRig> {
    let here = Path::new("--width/--height");
    let w = width.unwrap_or((KITTI_WIDTH as f64 * preset_scale).floor() as u32);
    let h = height.unwrap_or((KITTI_HEIGHT as f64 * preset_scale).floor() as u32);
    for (name, v) in [("width", w), ("height", h)] {
        if !(MIN_IMAGE_SIDE..=MAX_IMAGE_SIDE).contains(&v) {
            return Err(DatasetError::invalid(
                here,
                format!("image {name} {v} is outside {MIN_IMAGE_SIDE}..={MAX_IMAGE_SIDE}"),
            ));
        }
    }
    // Intrinsics scale with the image like a resize of KITTI's images (exactly by the preset's
    // scale when no size is given: tiny is 620x188 with fx = 718.856/2).
    let sx = width.map_or(preset_scale, |w| w as f64 / KITTI_WIDTH as f64);
    let sy = height.map_or(preset_scale, |h| h as f64 / KITTI_HEIGHT as f64);
    let cam = PinholeCamera::new(
        KITTI_FX * sx,
        KITTI_FY * sy,
        KITTI_CX * sx,
        KITTI_CY * sy,
        w,
        h,
    )?;
    Ok(StereoRig::new(cam, KITTI_BASELINE_M)?)
}

/// KITTI's `calib.txt` for a rig.
pub fn calib_text(rig: &StereoRig) -> String {
    let c = &rig.left;
    let p0 = [
        c.fx, 0.0, c.cx, 0.0, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0,
    ];
    let mut p1 = p0;
    p1[3] = -rig.bf();
    let tr = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0];
    let line = |name: &str, v: &[f64; 12]| {
        let nums: Vec<String> = v.iter().map(|&x| path::format_e(x, 12)).collect();
        format!("{name}: {}\n", nums.join(" "))
    };
    [
        line("P0", &p0),
        line("P1", &p1),
        line("P2", &p0),
        line("P3", &p1),
        line("Tr", &tr),
    ]
    .concat()
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |e| DatasetError::io(path, e)
}

/// PNG bytes of a grey 8/16-bit or RGB image (`path` only names the image in errors).
///
/// Adaptive per-row filters with fdeflate's fast compression: encoding the four images of a
/// stereo frame takes 3-7 ms on one core (`ssp synth --bench`, docs/RESULTS.md), a few per cent
/// of the rendering, so no cheaper filter is needed. Deterministic: same pixels, same bytes.
fn encode_png(
    path: &Path,
    w: u32,
    h: u32,
    data: &[u8],
    colour: image::ExtendedColorType,
) -> Result<Vec<u8>> {
    let mut buf = Vec::with_capacity(data.len() / 2);
    PngEncoder::new_with_quality(&mut buf, CompressionType::Fast, PNG_FILTER)
        .write_image(data, w, h, colour)
        .map_err(|e| DatasetError::Image {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    Ok(buf)
}

/// Writes a grey 8- or 16-bit or an RGB PNG.
fn write_png(
    path: &Path,
    w: u32,
    h: u32,
    data: &[u8],
    colour: image::ExtendedColorType,
) -> Result<()> {
    let buf = encode_png(path, w, h, data, colour)?;
    std::fs::write(path, buf).map_err(io_err(path))
}

/// Writes an RGB PNG (previews).
pub fn write_rgb_png(path: &Path, w: u32, h: u32, rgb: &[u8]) -> Result<()> {
    write_png(path, w, h, rgb, image::ExtendedColorType::Rgb8)
}

/// Writes an 8-bit grey PNG.
pub fn write_grey_png(path: &Path, w: u32, h: u32, grey: &[u8]) -> Result<()> {
    write_png(path, w, h, grey, image::ExtendedColorType::L8)
}

/// The encoder wants native-endian bytes for 16-bit samples.
fn depth_bytes(depth: &[u16]) -> Vec<u8> {
    depth.iter().flat_map(|v| v.to_ne_bytes()).collect()
}

/// Checks the output root and returns (sequence dir, partial dir, poses file).
fn prepare_output(root: &Path, seq: u32) -> Result<(PathBuf, PathBuf, PathBuf)> {
    for marker in ["image_0", "calib.txt", "times.txt"] {
        if root.join(marker).exists() {
            return Err(DatasetError::invalid(
                root,
                format!(
                    "--out looks like a sequence folder itself (it holds {marker}); give the \
                     dataset root that holds sequences/ and poses/"
                ),
            ));
        }
    }
    let name = format!("{seq:02}");
    let seq_dir = root.join("sequences").join(&name);
    let partial = root
        .join("sequences")
        .join(format!("{name}{PARTIAL_SUFFIX}"));
    let poses = root.join("poses").join(format!("{name}.txt"));
    if seq_dir.exists() {
        return Err(DatasetError::invalid(
            &seq_dir,
            "the output already holds this sequence; remove it or choose another --seq",
        ));
    }
    if poses.exists() {
        if partial.is_dir() {
            // An interrupted run of ours got as far as moving its poses: redo it.
            std::fs::remove_file(&poses).map_err(io_err(&poses))?;
        } else {
            return Err(DatasetError::invalid(
                &poses,
                "a poses file of this sequence number already exists; remove it or choose \
                 another --seq",
            ));
        }
    }
    if partial.exists() {
        std::fs::remove_dir_all(&partial).map_err(io_err(&partial))?;
    }
    Ok((seq_dir, partial, poses))
}

/// A validated sequence plan: camera path, fault spec, exposure gains and rig (no output, no
/// world yet).
struct Plan {
    /// Left-camera poses `T_c0_ck` of every path frame (rounded as written).
    poses_w_c: Vec<Se3>,
    /// Where the path came from (for world.json).
    source_name: PathBuf,
    /// Source pose index of every path frame.
    source_indices: Vec<usize>,
    /// Path frames that are written (dropped ones removed).
    written: Vec<usize>,
    /// What the images of every path frame show.
    spec: Vec<ImageSpec>,
    /// Exposure gain of every path frame.
    gains: Vec<f32>,
    /// Path frames whose left and right images are exchanged (`swap` faults).
    swapped: Vec<bool>,
    /// The stereo rig.
    rig: StereoRig,
}

/// The world of a sequence and its textures.
struct Scene {
    tex: TextureSet,
    world: world::World,
}

/// The images of one written frame.
struct FrameImages {
    left: Vec<u8>,
    right: Vec<u8>,
    /// Ground truth (semantic, depth) of the true pose.
    gt: render::View,
}

/// Checks the options and builds the camera path, faults, exposure walk and rig.
fn plan(opt: &SynthOptions) -> Result<Plan> {
    let here = Path::new("synth options");
    if opt.seq > 99 {
        return Err(DatasetError::invalid(
            here,
            format!("--seq {} is not in 0..=99", opt.seq),
        ));
    }
    if opt.frames == Some(0) {
        return Err(DatasetError::invalid(here, "--frames must be at least 1"));
    }
    if opt.motion_blur == 0 || opt.motion_blur.is_multiple_of(2) {
        return Err(DatasetError::invalid(
            here,
            format!("--motion-blur {} must be odd (1 = off)", opt.motion_blur),
        ));
    }
    let finite_non_negative = |v: f64| v.is_finite() && v >= 0.0;
    let shutter_ok = opt.shutter.is_finite() && (0.0..=1.0).contains(&opt.shutter);
    if !(finite_non_negative(opt.noise_sigma as f64)
        && finite_non_negative(opt.exposure_sigma)
        && shutter_ok)
    {
        return Err(DatasetError::invalid(
            here,
            "noise and exposure sigmas must be ≥ 0 and the shutter within [0, 1]",
        ));
    }
    // Camera path.
    let (source_poses, source_name, scale, default_frames) = match &opt.source {
        PathSource::Preset(p @ (Preset::Kitti00 | Preset::Kitti06)) => {
            let file = if *p == Preset::Kitti00 {
                &opt.kitti00_poses
            } else {
                &opt.kitti06_poses
            };
            (
                path::read_kitti_poses(file)?,
                file.clone(),
                1.0,
                Some(p.default_frames()),
            )
        }
        PathSource::Preset(p) => {
            let n = opt.start + opt.frames.unwrap_or(p.default_frames()) * opt.stride.max(1);
            (
                path::procedural_poses(*p, n),
                PathBuf::from(format!("preset {}", p.name())),
                p.image_scale(),
                Some(p.default_frames()),
            )
        }
        PathSource::PosesFile(f) => (path::read_kitti_poses(f)?, f.clone(), 1.0, None),
    };
    let (selected, source_indices) = path::select(
        &source_poses,
        &source_name,
        opt.start,
        opt.frames.or(default_frames),
        opt.stride,
    )?;
    let poses_w_c = path::rebase_and_round(&selected)?;
    let n = poses_w_c.len();
    for f in &opt.faults {
        let to = *f.frames().end();
        if to >= n {
            return Err(DatasetError::invalid(
                Path::new("--faults"),
                format!(
                    "fault {f:?} reaches frame {to}, but the sequence has {n} frames (0..{})",
                    n - 1
                ),
            ));
        }
    }
    let dropped = |k: usize| {
        opt.faults
            .iter()
            .any(|f| matches!(*f, Fault::Drop { from, to } if (from..=to).contains(&k)))
    };
    let written: Vec<usize> = (0..n).filter(|&k| !dropped(k)).collect();
    if written.is_empty() {
        return Err(DatasetError::invalid(
            Path::new("--faults"),
            "the faults drop every frame",
        ));
    }
    let spec = {
        let mut spec = Vec::with_capacity(n);
        for k in 0..n {
            let black = opt
                .faults
                .iter()
                .any(|f| matches!(*f, Fault::Black { from, to } if (from..=to).contains(&k)));
            let frozen = opt
                .faults
                .iter()
                .any(|f| matches!(*f, Fault::Frozen { from, to } if (from..=to).contains(&k)));
            spec.push(if black {
                ImageSpec::Black
            } else if frozen && k > 0 {
                spec[k - 1]
            } else {
                ImageSpec::Render(k)
            });
        }
        spec
    };
    let rig = stereo_rig(scale, opt.width, opt.height)?;

    // Exposure gains: a mean-reverting random walk of the log gain.
    let mut rng = ChaCha8Rng::seed_from_u64(opt.seed ^ 0xE4905E);
    let mut log_gain = 0.0f64;
    let gains: Vec<f32> = (0..n)
        .map(|_| {
            let step: f64 = (0..4).map(|_| rng.random::<f64>()).sum::<f64>() - 2.0;
            log_gain = (EXPOSURE_REVERSION * log_gain + opt.exposure_sigma * step * 3f64.sqrt())
                .clamp(-MAX_LOG_GAIN, MAX_LOG_GAIN);
            log_gain.exp() as f32
        })
        .enumerate()
        .map(|(k, g)| {
            opt.faults.iter().fold(g, |g, f| match *f {
                Fault::Exposure { from, to, gain } if (from..=to).contains(&k) => g * gain as f32,
                _ => g,
            })
        })
        .collect();
    let swapped: Vec<bool> = (0..n)
        .map(|k| {
            opt.faults
                .iter()
                .any(|f| matches!(*f, Fault::Swap { from, to } if (from..=to).contains(&k)))
        })
        .collect();
    Ok(Plan {
        poses_w_c,
        source_name,
        source_indices,
        written,
        spec,
        gains,
        swapped,
        rig,
    })
}

/// Loads the textures and builds the world along the plan's path.
fn build_scene(opt: &SynthOptions, plan: &Plan) -> Result<Scene> {
    let tex = match &opt.textures {
        TextureSource::Photos(dir) => TextureSet::from_photos(dir, opt.seed)?,
        TextureSource::Procedural => TextureSet::procedural(opt.seed),
    };
    let world = build_world(&plan.poses_w_c, opt.seed, &tex, opt.effective_blocks())?;
    Ok(Scene { tex, world })
}

/// Poses in G of the motion-blur samples of path frame `k` (left or right camera); the centre
/// sample is the frame's pose.
fn blur_poses(opt: &SynthOptions, plan: &Plan, scene: &Scene, k: usize, right: bool) -> Vec<Se3> {
    let poses_w_c = &plan.poses_w_c;
    let n = poses_w_c.len();
    let T_cl_cr = Se3::new(
        ssp_geometry::Mat3::identity(),
        Vec3::new(plan.rig.baseline, 0.0, 0.0),
    );
    let m = opt.motion_blur;
    let mid = m / 2;
    (0..m)
        .map(|i| {
            let s = if m == 1 {
                0.0
            } else {
                (i as f64 - mid as f64) / (m - 1) as f64 * opt.shutter
            };
            let T = if s > 0.0 && k + 1 < n {
                render::interpolate(&poses_w_c[k], &poses_w_c[k + 1], s)
            } else if s < 0.0 && k > 0 {
                render::interpolate(&poses_w_c[k], &poses_w_c[k - 1], -s)
            } else {
                poses_w_c[k]
            };
            let T = if right { T.compose(&T_cl_cr) } else { T };
            scene.world.T_g_w.compose(&T)
        })
        .collect()
}

/// Renders path frame `k`: images per the fault spec, ground truth of the true pose.
fn render_frame(opt: &SynthOptions, plan: &Plan, scene: &Scene, k: usize) -> FrameImages {
    let tracer = Tracer {
        world: &scene.world,
        tex: &scene.tex,
    };
    let cam = &plan.rig.left;
    let view_opts = |cam_id: u64, k_img: usize, gt: bool| ViewOptions {
        noise_sigma: opt.noise_sigma,
        gain: plan.gains[k_img],
        noise_seed: render_noise_seed(opt.seed, k_img, cam_id),
        ground_truth: gt,
        aa_edges: opt.aa_edges,
    };
    let view = |k_img: usize, right: bool, gt: bool| {
        let poses = blur_poses(opt, plan, scene, k_img, right);
        render_view(&tracer, cam, &poses, &view_opts(right as u64, k_img, gt))
    };
    match plan.spec[k] {
        ImageSpec::Render(k_img) => {
            let ((l, r), gt) = rayon::join(
                || {
                    let poses_l = blur_poses(opt, plan, scene, k_img, false);
                    let poses_r = blur_poses(opt, plan, scene, k_img, true);
                    render_stereo(
                        &tracer,
                        cam,
                        &poses_l,
                        &view_opts(0, k_img, k_img == k),
                        &poses_r,
                        &view_opts(1, k_img, false),
                    )
                },
                || (k_img != k).then(|| view(k, false, true)),
            );
            let gt = gt.unwrap_or_else(|| l.clone());
            let (left, right) = if plan.swapped[k] {
                (r.grey, l.grey)
            } else {
                (l.grey, r.grey)
            };
            FrameImages { left, right, gt }
        }
        ImageSpec::Black => {
            let black = vec![0u8; cam.width as usize * cam.height as usize];
            FrameImages {
                left: black.clone(),
                right: black,
                gt: view(k, false, true),
            }
        }
    }
}

/// Sub-folders of the four images of a frame, in [`encode_frame`]'s order.
const IMAGE_DIRS: [&str; 4] = ["image_0", "image_1", "semantic_0", "depth_0"];

/// PNG bytes of the four images of a frame ([`IMAGE_DIRS`] order); `dir/SUB/file` names them
/// in errors.
fn encode_frame(f: &FrameImages, w: u32, h: u32, dir: &Path, file: &str) -> Result<[Vec<u8>; 4]> {
    let name = |sub: &str| dir.join(sub).join(file);
    Ok([
        encode_png(
            &name("image_0"),
            w,
            h,
            &f.left,
            image::ExtendedColorType::L8,
        )?,
        encode_png(
            &name("image_1"),
            w,
            h,
            &f.right,
            image::ExtendedColorType::L8,
        )?,
        encode_png(
            &name("semantic_0"),
            w,
            h,
            &f.gt.semantic,
            image::ExtendedColorType::L8,
        )?,
        encode_png(
            &name("depth_0"),
            w,
            h,
            &depth_bytes(&f.gt.depth_mm),
            image::ExtendedColorType::L16,
        )?,
    ])
}

/// CPU seconds used so far by this process, all threads (Linux `/proc/self/stat` fields 14-15,
/// `utime + stime`, in clock ticks of [`CLOCK_TICKS_PER_S`]); `None` where unavailable.
pub fn process_cpu_seconds() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // The command name (field 2) is in parentheses and may hold spaces: count after it.
    let rest = stat.rsplit_once(')')?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    // Fields after the name start at field 3 (state), so utime (14) is index 11.
    let utime: f64 = fields.get(11)?.parse().ok()?;
    let stime: f64 = fields.get(12)?.parse().ok()?;
    Some((utime + stime) / CLOCK_TICKS_PER_S)
}

/// Generates a sequence. `progress(done, total)` is called after each frame and may return
/// `false` to interrupt (the partial output is then left unfinished, never complete).
pub fn generate(
    opt: &SynthOptions,
    progress: &(dyn Fn(usize, usize) -> bool + Sync),
) -> Result<SynthSummary> {
    let plan = plan(opt)?;
    let (w, h) = (plan.rig.left.width, plan.rig.left.height);

    // Output folders (checked before the expensive part).
    let (seq_dir, partial, poses_file) = prepare_output(&opt.out_root, opt.seq)?;
    let scene = build_scene(opt, &plan)?;

    for sub in IMAGE_DIRS {
        let d = partial.join(sub);
        std::fs::create_dir_all(&d).map_err(io_err(&d))?;
    }
    let poses_dir = opt.out_root.join("poses");
    std::fs::create_dir_all(&poses_dir).map_err(io_err(&poses_dir))?;

    let started = std::time::Instant::now();
    let cpu_started = process_cpu_seconds();
    let done = AtomicUsize::new(0);
    let cancelled = AtomicBool::new(false);
    let written = &plan.written;
    // Frames are rendered and encoded in parallel (rayon): one frame's PNG encoding overlaps
    // the rendering of others.
    let render_frame = |(j, &k): (usize, &usize)| -> Result<()> {
        if cancelled.load(Ordering::Relaxed) {
            return Ok(());
        }
        let images = render_frame(opt, &plan, &scene, k);
        let name = format!("{j:06}.png");
        let pngs = encode_frame(&images, w, h, &partial, &name)?;
        for (sub, bytes) in IMAGE_DIRS.iter().zip(pngs) {
            let p = partial.join(sub).join(&name);
            std::fs::write(&p, bytes).map_err(io_err(&p))?;
        }
        let d = done.fetch_add(1, Ordering::Relaxed) + 1;
        if !progress(d, written.len()) {
            cancelled.store(true, Ordering::Relaxed);
        }
        Ok(())
    };
    written.par_iter().enumerate().try_for_each(render_frame)?;
    if cancelled.load(Ordering::Relaxed) {
        return Err(DatasetError::invalid(
            &partial,
            "interrupted: the partial output was left unfinished and does not read as a sequence",
        ));
    }

    // Text files.
    let calib = partial.join("calib.txt");
    std::fs::write(&calib, calib_text(&plan.rig)).map_err(io_err(&calib))?;
    let times: String = written
        .iter()
        .map(|&k| format!("{}\n", path::format_e(k as f64 / FRAME_RATE_HZ, 6)))
        .collect();
    let times_file = partial.join("times.txt");
    std::fs::write(&times_file, times).map_err(io_err(&times_file))?;
    let poses_text: String = written
        .iter()
        .map(|&k| format!("{}\n", path::format_pose_line(&plan.poses_w_c[k])))
        .collect();
    let poses_tmp = poses_dir.join(format!("{:02}.txt{PARTIAL_SUFFIX}", opt.seq));
    std::fs::write(&poses_tmp, poses_text).map_err(io_err(&poses_tmp))?;

    let world_json = world_json(
        opt,
        &plan.source_name,
        &plan.source_indices,
        written,
        &plan.gains,
        &plan.rig,
        &scene.world,
        &scene.tex,
    );
    let world_file = partial.join("world.json");
    let text = serde_json::to_string_pretty(&world_json).map_err(|e| {
        DatasetError::invalid(&world_file, format!("could not serialise the world: {e}"))
    })?;
    std::fs::write(&world_file, text).map_err(io_err(&world_file))?;
    // Commit: poses first, then the folder (see the module doc).
    std::fs::rename(&poses_tmp, &poses_file).map_err(io_err(&poses_file))?;
    std::fs::rename(&partial, &seq_dir).map_err(io_err(&seq_dir))?;
    let seconds = started.elapsed().as_secs_f64();
    let cpu_seconds = cpu_started.and_then(|c0| Some(process_cpu_seconds()? - c0));
    Ok(SynthSummary {
        sequence_dir: seq_dir,
        poses_file,
        frames_written: written.len(),
        width: w,
        height: h,
        primitives: scene.world.prims.len(),
        seconds,
        cpu_seconds,
    })
}

/// Wall-clock and CPU time of one benchmark phase.
#[derive(Debug, Clone, Copy)]
pub struct PhaseTiming {
    /// Stereo frames processed.
    pub frames: usize,
    /// Wall-clock seconds.
    pub wall_s: f64,
    /// CPU seconds of the process over the phase (all threads), if measurable.
    pub cpu_s: Option<f64>,
}

impl PhaseTiming {
    fn measure(frames: usize, f: impl FnOnce() -> Result<()>) -> Result<Self> {
        let (t0, c0) = (std::time::Instant::now(), process_cpu_seconds());
        f()?;
        let wall_s = t0.elapsed().as_secs_f64();
        let cpu_s = c0.and_then(|c0| Some(process_cpu_seconds()? - c0));
        Ok(Self {
            frames,
            wall_s,
            cpu_s,
        })
    }

    /// Stereo frames per wall-clock second.
    pub fn frames_per_s(&self) -> f64 {
        self.frames as f64 / self.wall_s.max(1e-9)
    }

    /// CPU seconds per stereo frame.
    pub fn cpu_per_frame(&self) -> Option<f64> {
        self.cpu_s.map(|c| c / self.frames.max(1) as f64)
    }
}

/// What [`bench`] measured.
#[derive(Debug, Clone)]
pub struct BenchReport {
    /// Image size.
    pub width: u32,
    /// Image height.
    pub height: u32,
    /// Object primitives of the world.
    pub primitives: usize,
    /// Rayon threads.
    pub threads: usize,
    /// Loading the textures and building the world.
    pub setup: PhaseTiming,
    /// Rendering every frame (left, right, ground truth), nothing encoded or written.
    pub render: PhaseTiming,
    /// PNG encoding of all four images of `encode.frames` rendered frames, on one thread, in
    /// memory.
    pub encode: PhaseTiming,
    /// The whole of [`generate`] after its setup: rendering, encoding and writing all outputs.
    pub render_write: PhaseTiming,
}

/// Frames whose PNG encoding [`bench`] times on its own.
const BENCH_ENCODE_FRAMES: usize = 10;

/// Benchmarks a sequence: setup, rendering alone, PNG encoding alone (one thread) and the
/// full [`generate`] into `opt.out_root` (which must not hold the sequence yet).
pub fn bench(opt: &SynthOptions) -> Result<BenchReport> {
    let plan = plan(opt)?;
    // Fail on the output folder before spending time.
    prepare_output(&opt.out_root, opt.seq)?;
    let mut scene = None;
    let setup = PhaseTiming::measure(0, || {
        scene = Some(build_scene(opt, &plan)?);
        Ok(())
    })?;
    let scene = scene.ok_or_else(|| DatasetError::invalid(&opt.out_root, "no scene built"))?;
    let (w, h) = (plan.rig.left.width, plan.rig.left.height);
    let n = plan.written.len();
    let kept = std::sync::Mutex::new(Vec::new());
    let render = PhaseTiming::measure(n, || {
        plan.written.par_iter().enumerate().for_each(|(j, &k)| {
            let f = render_frame(opt, &plan, &scene, k);
            // Keep a few frames for the encoding benchmark.
            if j < BENCH_ENCODE_FRAMES {
                if let Ok(mut v) = kept.lock() {
                    v.push((j, f));
                }
            }
        });
        Ok(())
    })?;
    let mut kept = kept
        .into_inner()
        .map_err(|_| DatasetError::invalid(&opt.out_root, "a render thread panicked"))?;
    kept.sort_by_key(|(j, _)| *j);
    let here = opt.out_root.join("<bench>");
    let encode = PhaseTiming::measure(kept.len(), || {
        for (j, f) in &kept {
            encode_frame(f, w, h, &here, &format!("{j:06}.png"))?;
        }
        Ok(())
    })?;
    drop(kept);
    let s = generate(opt, &|_, _| true)?;
    let render_write = PhaseTiming {
        frames: s.frames_written,
        wall_s: s.seconds,
        cpu_s: s.cpu_seconds,
    };
    Ok(BenchReport {
        width: w,
        height: h,
        primitives: scene.world.prims.len(),
        threads: rayon::current_num_threads(),
        setup,
        render,
        encode,
        render_write,
    })
}

/// Seed of the noise field of (frame, camera).
fn render_noise_seed(seed: u64, frame: usize, cam: u64) -> u64 {
    let mut x = seed ^ 0x6E01_5E00;
    for v in [frame as u64, cam] {
        x = x.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(v + 1);
        x ^= x >> 29;
    }
    x
}

#[allow(clippy::too_many_arguments)]
fn world_json(
    opt: &SynthOptions,
    source_name: &Path,
    source_indices: &[usize],
    written: &[usize],
    gains: &[f32],
    rig: &StereoRig,
    world: &world::World,
    tex: &TextureSet,
) -> serde_json::Value {
    let source = match &opt.source {
        PathSource::Preset(p) => json!({ "preset": p.name() }),
        PathSource::PosesFile(f) => json!({ "poses_file": f.display().to_string() }),
    };
    let textures = match &opt.textures {
        TextureSource::Photos(d) => json!({ "photos": d.display().to_string() }),
        TextureSource::Procedural => json!("procedural"),
    };
    let m = world.T_g_w.to_matrix3x4();
    let T_g_w: Vec<Vec<f64>> = (0..3)
        .map(|r| (0..4).map(|c| m[(r, c)]).collect())
        .collect();
    let c = &rig.left;
    json!({
        "format": WORLD_FORMAT,
        "complete": true,
        "seed": opt.seed,
        "source": source,
        "source_file": source_name.display().to_string(),
        "start": opt.start,
        "stride": opt.stride,
        "frames_written": written.len(),
        "path_frame_of_image": written,
        "source_pose_index_of_image": written.iter().map(|&k| source_indices[k]).collect::<Vec<_>>(),
        "faults": opt.faults,
        "camera": {
            "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
            "width": c.width, "height": c.height, "baseline_m": rig.baseline,
        },
        "options": {
            "textures": textures,
            "noise_sigma": opt.noise_sigma,
            "exposure_sigma": opt.exposure_sigma,
            "exposure_gain_of_image": written.iter().map(|&k| gains[k]).collect::<Vec<_>>(),
            "motion_blur_samples": opt.motion_blur,
            "shutter": opt.shutter,
            "edge_antialiasing": opt.aa_edges,
            "blocks": opt.effective_blocks(),
        },
        "conventions": {
            "frames": "poses/NN.txt holds T_c0_ck (KITTI); G is the ground frame, y up, ground y = 0; p_G = T_g_w p_c0",
            "depth_0": "uint16 millimetres of z_c at pixel centres (integer coordinates), 0 = sky or beyond 65.535 m",
            "semantic_0": "CamVid ids 0 Sky 1 Building 2 Pole 3 Road 4 Pavement 5 Tree 6 SignSymbol 7 Fence 8 Car 9 Pedestrian 10 Bicyclist 11 Void",
        },
        "ground": { "T_g_w": T_g_w, "residual_m": world.ground_residual_m },
        "sun_g": [world.sun_g.x, world.sun_g.y, world.sun_g.z],
        "textures": tex.names(),
        "object_counts": world.object_counts,
        "streets": world.segments,
        "primitives": world.prims,
    })
}

/// Writes `synth_frame.png` (the left image) and `synth_semantic.png` (classes coloured with
/// [`CLASS_COLOURS`]) of frame `frame` of a written sequence into `out_dir`; returns both paths.
pub fn write_preview(seq_dir: &Path, frame: usize, out_dir: &Path) -> Result<(PathBuf, PathBuf)> {
    let name = format!("{frame:06}.png");
    let load = |sub: &str| -> Result<image::GrayImage> {
        let p = seq_dir.join(sub).join(&name);
        image::open(&p)
            .map(|i| i.to_luma8())
            .map_err(|e| DatasetError::Image {
                path: p.clone(),
                message: e.to_string(),
            })
    };
    let grey = load("image_0")?;
    let sem = load("semantic_0")?;
    std::fs::create_dir_all(out_dir).map_err(io_err(out_dir))?;
    let frame_png = out_dir.join("synth_frame.png");
    write_grey_png(&frame_png, grey.width(), grey.height(), grey.as_raw())?;
    let sem_png = out_dir.join("synth_semantic.png");
    write_rgb_png(
        &sem_png,
        sem.width(),
        sem.height(),
        &render::colour_semantic(sem.as_raw()),
    )?;
    Ok((frame_png, sem_png))
}
