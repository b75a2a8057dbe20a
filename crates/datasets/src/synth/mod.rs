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
//! `drop:I-J` (frames not written at all: image numbering stays contiguous, `times.txt` jumps).
//! Ground truth (poses, semantic, depth) always describes the true pose of the frame.
//!
//! Limitations (left for later): no cast shadows, no moving objects, a single ground plane
//! (KITTI paths with hills are fitted by one plane; the residual is in `world.json`), and the
//! speed: ≈ 0.3 CPU s per stereo frame at 1241x376, i.e. 6-7 stereo frames/s on two idle cores
//! instead of the 10 asked for (see [`render`] and docs/RESULTS.md). The ORB acceptance test
//! (≥ 500 keypoints, matches consistent with the ground-truth essential matrix) is
//! `crates/cli/tests/synth_features.rs`.

pub mod path;
pub mod render;
pub mod texture;
pub mod world;

#[cfg(test)]
mod tests;

pub use path::{Preset, CAMERA_HEIGHT_M};
pub use world::{Class, CLASS_COLOURS};

use crate::{DatasetError, Result};
use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::ImageEncoder;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use render::{render_view, Tracer, ViewOptions};
use serde_json::json;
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
/// Suffix of the folder a run renders into.
pub const PARTIAL_SUFFIX: &str = ".partial";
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
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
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
}

/// Parses a fault specification such as `black:10,frozen:20-22,drop:30-40`.
pub fn parse_faults(spec: &str) -> Result<Vec<Fault>> {
    let here = Path::new("--faults");
    let mut out = Vec::new();
    for item in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        let bad = |msg: &str| {
            DatasetError::invalid(
                here,
                format!(
                    "bad fault '{item}': {msg} (expected black:I[-J], frozen:I[-J] or drop:I-J)"
                ),
            )
        };
        let (kind, range) = item.split_once(':').ok_or_else(|| bad("missing ':'"))?;
        let (a, b) = match range.split_once('-') {
            Some((a, b)) => (a, b),
            None => (range, range),
        };
        let from: usize = a.trim().parse().map_err(|_| bad("frame is not a number"))?;
        let to: usize = b.trim().parse().map_err(|_| bad("frame is not a number"))?;
        if to < from {
            return Err(bad("range ends before it starts"));
        }
        out.push(match kind.trim() {
            "black" => Fault::Black { from, to },
            "frozen" => {
                if from == 0 {
                    return Err(bad("frame 0 has no previous frame to freeze on"));
                }
                Fault::Frozen { from, to }
            }
            "drop" => Fault::Drop { from, to },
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
}

impl SynthOptions {
    /// Options with the defaults of the CLI for a source and output.
    pub fn new(source: PathSource, out_root: PathBuf, seq: u32, textures: TextureSource) -> Self {
        Self {
            source,
            kitti00_poses: PathBuf::from("../shared/data/kitti/poses/00.txt"),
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
    /// Wall time of the rendering and writing (seconds).
    pub seconds: f64,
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

/// Writes a grey 8- or 16-bit PNG.
fn write_png(
    path: &Path,
    w: u32,
    h: u32,
    data: &[u8],
    colour: image::ExtendedColorType,
) -> Result<()> {
    let mut buf = Vec::with_capacity(data.len() / 2);
    PngEncoder::new_with_quality(&mut buf, CompressionType::Fast, FilterType::Adaptive)
        .write_image(data, w, h, colour)
        .map_err(|e| DatasetError::Image {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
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

fn write_depth_png(path: &Path, w: u32, h: u32, depth: &[u16]) -> Result<()> {
    // The encoder wants native-endian bytes for 16-bit samples.
    let bytes: Vec<u8> = depth.iter().flat_map(|v| v.to_ne_bytes()).collect();
    write_png(path, w, h, &bytes, image::ExtendedColorType::L16)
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

/// Generates a sequence. `progress(done, total)` is called after each frame and may return
/// `false` to interrupt (the partial output is then left unfinished, never complete).
pub fn generate(
    opt: &SynthOptions,
    progress: &(dyn Fn(usize, usize) -> bool + Sync),
) -> Result<SynthSummary> {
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
        PathSource::Preset(Preset::Kitti00) => (
            path::read_kitti_poses(&opt.kitti00_poses)?,
            opt.kitti00_poses.clone(),
            1.0,
            Some(Preset::Kitti00.default_frames()),
        ),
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
        let (Fault::Black { to, .. } | Fault::Frozen { to, .. } | Fault::Drop { to, .. }) = *f;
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
    let cam = rig.left;

    // Output folders (checked before the expensive part).
    let (seq_dir, partial, poses_file) = prepare_output(&opt.out_root, opt.seq)?;

    // World.
    let tex = match &opt.textures {
        TextureSource::Photos(dir) => TextureSet::from_photos(dir, opt.seed)?,
        TextureSource::Procedural => TextureSet::procedural(opt.seed),
    };
    let world = build_world(&poses_w_c, opt.seed, &tex)?;
    let tracer = Tracer {
        world: &world,
        tex: &tex,
    };
    let T_g_w = world.T_g_w;
    let T_cl_cr = Se3::new(
        ssp_geometry::Mat3::identity(),
        Vec3::new(rig.baseline, 0.0, 0.0),
    );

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
        .collect();

    for sub in ["image_0", "image_1", "semantic_0", "depth_0"] {
        let d = partial.join(sub);
        std::fs::create_dir_all(&d).map_err(io_err(&d))?;
    }
    let poses_dir = opt.out_root.join("poses");
    std::fs::create_dir_all(&poses_dir).map_err(io_err(&poses_dir))?;

    // Blur poses of path frame k in G: centre sample is the frame's pose.
    let blur_poses = |k: usize, right: bool| -> Vec<Se3> {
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
                T_g_w.compose(&T)
            })
            .collect()
    };

    let started = std::time::Instant::now();
    let done = AtomicUsize::new(0);
    let cancelled = AtomicBool::new(false);
    let (w, h) = (cam.width, cam.height);
    let render_frame = |(j, &k): (usize, &usize)| -> Result<()> {
        if cancelled.load(Ordering::Relaxed) {
            return Ok(());
        }
        let name = format!("{j:06}.png");
        let view_opts = |cam_id: u64, k_img: usize, gt: bool| ViewOptions {
            noise_sigma: opt.noise_sigma,
            gain: gains[k_img],
            noise_seed: render_noise_seed(opt.seed, k_img, cam_id),
            ground_truth: gt,
            aa_edges: opt.aa_edges,
        };
        // Ground truth of the true pose, images per the fault spec.
        let (gt_view, left, right) = match spec[k] {
            ImageSpec::Render(k_img) => {
                let ((l, r), gt) = rayon::join(
                    || {
                        rayon::join(
                            || {
                                render_view(
                                    &tracer,
                                    &cam,
                                    &blur_poses(k_img, false),
                                    &view_opts(0, k_img, k_img == k),
                                )
                            },
                            || {
                                render_view(
                                    &tracer,
                                    &cam,
                                    &blur_poses(k_img, true),
                                    &view_opts(1, k_img, false),
                                )
                            },
                        )
                    },
                    || {
                        (k_img != k).then(|| {
                            render_view(
                                &tracer,
                                &cam,
                                &blur_poses(k, false),
                                &view_opts(0, k, true),
                            )
                        })
                    },
                );
                let gt = gt.unwrap_or_else(|| l.clone());
                (gt, l.grey, r.grey)
            }
            ImageSpec::Black => {
                let gt = render_view(&tracer, &cam, &blur_poses(k, false), &view_opts(0, k, true));
                let black = vec![0u8; (w * h) as usize];
                (gt, black.clone(), black)
            }
        };
        let p = partial.join("image_0").join(&name);
        write_grey_png(&p, w, h, &left)?;
        let p = partial.join("image_1").join(&name);
        write_grey_png(&p, w, h, &right)?;
        let p = partial.join("semantic_0").join(&name);
        write_grey_png(&p, w, h, &gt_view.semantic)?;
        let p = partial.join("depth_0").join(&name);
        write_depth_png(&p, w, h, &gt_view.depth_mm)?;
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
    std::fs::write(&calib, calib_text(&rig)).map_err(io_err(&calib))?;
    let times: String = written
        .iter()
        .map(|&k| format!("{}\n", path::format_e(k as f64 / FRAME_RATE_HZ, 6)))
        .collect();
    let times_file = partial.join("times.txt");
    std::fs::write(&times_file, times).map_err(io_err(&times_file))?;
    let poses_text: String = written
        .iter()
        .map(|&k| format!("{}\n", path::format_pose_line(&poses_w_c[k])))
        .collect();
    let poses_tmp = poses_dir.join(format!("{:02}.txt{PARTIAL_SUFFIX}", opt.seq));
    std::fs::write(&poses_tmp, poses_text).map_err(io_err(&poses_tmp))?;

    let world_json = world_json(
        opt,
        &source_name,
        &source_indices,
        &written,
        &gains,
        &rig,
        &world,
        &tex,
    );
    let world_file = partial.join("world.json");
    let text = serde_json::to_string_pretty(&world_json).map_err(|e| {
        DatasetError::invalid(&world_file, format!("could not serialise the world: {e}"))
    })?;
    std::fs::write(&world_file, text).map_err(io_err(&world_file))?;
    // Commit: poses first, then the folder (see the module doc).
    std::fs::rename(&poses_tmp, &poses_file).map_err(io_err(&poses_file))?;
    std::fs::rename(&partial, &seq_dir).map_err(io_err(&seq_dir))?;
    Ok(SynthSummary {
        sequence_dir: seq_dir,
        poses_file,
        frames_written: written.len(),
        width: w,
        height: h,
        primitives: world.prims.len(),
        seconds: started.elapsed().as_secs_f64(),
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
