//! Compares the two stereo matchers on SuperPoint keypoints of the left image:
//!
//! - *two-pass*: [`ssp_slam::frame::stereo_match`], the network on the left **and** the right
//!   image, descriptor match along the row, SAD + parabola refinement;
//! - *rows*: [`ssp_slam::stereo_rows::stereo_by_rows`], the left keypoints searched for in the
//!   right image (one network pass), with the default options and a sweep of variants.
//!
//! On a rendered sequence (`ssp synth`, whose `depth_0/*.png` is the left depth in mm) it
//! reports per method: stereo matches per frame, how many have a ground-truth depth, the
//! fraction with depth error < 5 % and with disparity error < 1 px, the median disparity error
//! and the time per frame (the two-pass time includes the right image's network pass). On the
//! real pairs of the shared data (KITTI 06 frame 12, slambook2's KITTI-size pair with its 8-bit
//! dense disparity map) it reports counts, the agreement of the two methods and, for slambook2,
//! the agreement with the dense map.
//!
//! ```text
//! ssp synth --preset kitti00 --seed 11 --frames 20 --stride 10 \
//!     --out /tmp/stereo-eval/synth --seq 00
//! cargo run -p ssp-slam --example stereo_rows_eval \
//!     --config 'profile.dev.package.ssp-slam.opt-level=3' \
//!     --config 'profile.dev.package.ssp-slam.debug-assertions=false' \
//!     --config 'profile.dev.package.ssp-slam.overflow-checks=false' \
//!     -- --synth /tmp/stereo-eval/synth/sequences/00 [--frames 20] [--precision bf16] [--sweep]
//! ```
//!
//! (The dev profile already builds every dependency at `opt-level = 3`; the three overrides
//! give ssp-slam, the timed crate, the release settings without a release build of libtorch
//! and OpenCV's bindings.) Weights: `--weights` (default the shipped
//! `models/ssp-uncertainty-240x320/ssp.safetensors`, detection threshold 0.001 from its
//! `extractor.toml`, top-2000 as `ssp run`).
//!
//! Times: each matcher runs 5 times per frame; the table gives the median over the frames of
//! the fastest wall time and of the median process CPU time (all threads: libtorch's for the
//! network; rayon's workers spin a little while idle, so run with `RAYON_NUM_THREADS=1` for the
//! matchers' work alone, and `OMP_WAIT_POLICY=PASSIVE` so that idle libtorch threads do not
//! count).

use ssp_features::superpoint::{Precision, SuperPointExtractor, SuperPointOptions};
use ssp_features::{Arch, Extractor, Features, GrayImage, Keypoint, PostConfig};
use ssp_geometry::{PinholeCamera, StereoRig};
use ssp_slam::frame::{stereo_match, StereoOptions};
use ssp_slam::map::StereoMatch;
use ssp_slam::matcher::MatchThresholds;
use ssp_slam::stereo_rows::{stereo_by_rows, PatchCost, RowStereoOptions, SubPixelFit};
use ssp_slam::ScalePyramid;
use std::path::{Path, PathBuf};
use std::time::Instant;

type Error = Box<dyn std::error::Error>;

/// Depth error below which a match counts as correct.
const DEPTH_TOLERANCE: f64 = 0.05;
/// Disparity error below which a match counts as correct (pixels).
const DISPARITY_TOLERANCE: f64 = 1.0;
/// Timed repetitions of each matcher per frame: the fastest is kept (the machine is shared, and
/// the minimum is what the code costs without preemption).
const REPEATS: usize = 5;

struct Args {
    synth: Option<PathBuf>,
    frames: usize,
    weights: PathBuf,
    precision: String,
    threshold: f32,
    top_k: usize,
    sweep: bool,
}

fn parse_args() -> Result<Args, Error> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let mut a = Args {
        synth: None,
        frames: 20,
        weights: root.join("models/ssp-uncertainty-240x320/ssp.safetensors"),
        precision: "bf16".into(),
        threshold: 0.001,
        top_k: 2000,
        sweep: false,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or(format!("{flag} needs a value"));
        match flag.as_str() {
            "--synth" => a.synth = Some(value()?.into()),
            "--frames" => a.frames = value()?.parse()?,
            "--weights" => a.weights = value()?.into(),
            "--precision" => a.precision = value()?,
            "--threshold" => a.threshold = value()?.parse()?,
            "--top-k" => a.top_k = value()?.parse()?,
            "--sweep" => a.sweep = true,
            other => return Err(format!("unknown argument {other}").into()),
        }
    }
    Ok(a)
}

/// The row matcher's variants: the default first; with `sweep`, each patch cost with and
/// without the robust cut, then the other options one at a time around the default.
fn variants(sweep: bool) -> Vec<(String, RowStereoOptions)> {
    let d = RowStereoOptions::default();
    let mut v = vec![("rows (default)".to_string(), d)];
    if !sweep {
        return v;
    }
    // Each cost with the sub-pixel fit that suits its shape near the minimum.
    for (cost, fit) in [
        (PatchCost::CentreSad, SubPixelFit::Equiangular),
        (PatchCost::MeanSad, SubPixelFit::Equiangular),
        (PatchCost::Zncc, SubPixelFit::Parabola),
    ] {
        for cut in [Some(ssp_slam::frame::SAD_OUTLIER_FACTOR), None] {
            let on = if cut.is_some() { "on" } else { "off" };
            let o = RowStereoOptions {
                cost,
                sub_pixel: fit,
                outlier_factor: cut,
                ..d
            };
            v.push((format!("rows {cost:?} + {fit:?}, cut {on}"), o));
        }
    }
    let options = [
        (
            "parabola fit",
            RowStereoOptions {
                sub_pixel: SubPixelFit::Parabola,
                ..d
            },
        ),
        (
            "CentreSad + Parabola (ORB-SLAM2's refinement)",
            RowStereoOptions {
                cost: PatchCost::CentreSad,
                sub_pixel: SubPixelFit::Parabola,
                ..d
            },
        ),
        (
            "uniqueness 0.7",
            RowStereoOptions {
                uniqueness_ratio: 0.7,
                ..d
            },
        ),
        (
            "uniqueness 0.9",
            RowStereoOptions {
                uniqueness_ratio: 0.9,
                ..d
            },
        ),
        (
            "uniqueness 1 (off)",
            RowStereoOptions {
                uniqueness_ratio: 1.0,
                ..d
            },
        ),
        (
            "exclusion 1",
            RowStereoOptions {
                uniqueness_exclusion: 1,
                ..d
            },
        ),
        (
            "exclusion 3",
            RowStereoOptions {
                uniqueness_exclusion: 3,
                ..d
            },
        ),
        (
            "window 7",
            RowStereoOptions {
                half_window: 3,
                ..d
            },
        ),
        (
            "window 9",
            RowStereoOptions {
                half_window: 4,
                ..d
            },
        ),
        (
            "window 15",
            RowStereoOptions {
                half_window: 7,
                ..d
            },
        ),
        (
            "cut at 1.5 x median",
            RowStereoOptions {
                outlier_factor: Some(1.5),
                ..d
            },
        ),
        (
            "cut at 3 x median",
            RowStereoOptions {
                outlier_factor: Some(3.0),
                ..d
            },
        ),
        (
            "left-right check",
            RowStereoOptions {
                left_right_check: true,
                ..d
            },
        ),
        (
            "min depth 0.5 m (d_max = fx)",
            RowStereoOptions {
                min_depth: 0.5,
                ..d
            },
        ),
        (
            "min depth 2 m",
            RowStereoOptions {
                min_depth: 2.0,
                ..d
            },
        ),
        (
            "min texture 0",
            RowStereoOptions {
                min_texture: 0.0,
                ..d
            },
        ),
    ];
    v.extend(
        options
            .into_iter()
            .map(|(name, o)| (format!("rows {name}"), o)),
    );
    v
}

/// Accumulated figures of one method.
#[derive(Default)]
struct Tally {
    frames: usize,
    matches: usize,
    with_truth: usize,
    depth_ok: usize,
    disparity_ok: usize,
    disparity_errors: Vec<f64>,
    /// Matches whose ground-truth depth is smooth around the keypoint (3x3 pixels within 5 %):
    /// away from depth edges, where the truth at the rounded pixel may be another surface.
    smooth: usize,
    smooth_depth_ok: usize,
    cost: Vec<Cost>,
}

impl Tally {
    fn add(&mut self, kps: &[Keypoint], m: &[Option<StereoMatch>], bf: f64, depth: &DepthMap) {
        self.frames += 1;
        for (k, s) in kps.iter().zip(m) {
            let Some(s) = s else { continue };
            self.matches += 1;
            let (x, y) = (f64::from(k.x), f64::from(k.y));
            let Some(z) = depth.at(x, y) else {
                continue;
            };
            self.with_truth += 1;
            let e = (x - s.u_right - bf / z).abs();
            self.disparity_errors.push(e);
            let depth_ok = (s.depth - z).abs() < DEPTH_TOLERANCE * z;
            self.depth_ok += usize::from(depth_ok);
            self.disparity_ok += usize::from(e < DISPARITY_TOLERANCE);
            if depth.smooth(x, y) {
                self.smooth += 1;
                self.smooth_depth_ok += usize::from(depth_ok);
            }
        }
    }

    fn row(&self, name: &str) -> String {
        let f = self.frames.max(1) as f64;
        let pct = |n: usize, of: usize| 100.0 * n as f64 / of.max(1) as f64;
        format!(
            "| {name} | {:.0} | {:.0} | {:.1} % | {:.1} % | {:.3} | {:.1} % | {:.1} | {:.1} |",
            self.matches as f64 / f,
            self.with_truth as f64 / f,
            pct(self.depth_ok, self.with_truth),
            pct(self.disparity_ok, self.with_truth),
            median(self.disparity_errors.clone()),
            pct(self.smooth_depth_ok, self.smooth),
            median(self.cost.iter().map(|c| c.cpu).collect()),
            median(self.cost.iter().map(|c| c.wall).collect()),
        )
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The left depth map of a rendered frame: z_c in metres at integer pixels, `None` = no depth.
struct DepthMap {
    width: usize,
    height: usize,
    mm: Vec<u16>,
}

impl DepthMap {
    fn load(path: &Path) -> Result<Self, Error> {
        let img = image::open(path)?;
        if img.color() != image::ColorType::L16 {
            return Err(format!("{}: not a 16-bit grey PNG", path.display()).into());
        }
        let img = img.to_luma16();
        Ok(Self {
            width: img.width() as usize,
            height: img.height() as usize,
            mm: img.into_raw(),
        })
    }

    /// Whether the 3x3 pixels around `(x, y)` all have a depth within 5 % of each other.
    fn smooth(&self, x: f64, y: f64) -> bool {
        let mut range = (f64::INFINITY, 0.0_f64);
        for dy in -1..=1 {
            for dx in -1..=1 {
                let Some(z) = self.at(x + f64::from(dx), y + f64::from(dy)) else {
                    return false;
                };
                range = (range.0.min(z), range.1.max(z));
            }
        }
        range.1 < (1.0 + DEPTH_TOLERANCE) * range.0
    }

    /// Depth at the pixel nearest `(x, y)`.
    fn at(&self, x: f64, y: f64) -> Option<f64> {
        let (xi, yi) = (x.round(), y.round());
        if xi < 0.0 || yi < 0.0 || xi as usize >= self.width || yi as usize >= self.height {
            return None;
        }
        let v = self.mm[yi as usize * self.width + xi as usize];
        (v > 0).then(|| f64::from(v) / 1000.0)
    }
}

/// `fx, cx, cy, b` from a KITTI `calib.txt` (P0 and P1).
fn kitti_calib(path: &Path, width: usize, height: usize) -> Result<StereoRig, Error> {
    let text = std::fs::read_to_string(path)?;
    let row = |name: &str| -> Result<Vec<f64>, Error> {
        let line = text
            .lines()
            .find(|l| l.starts_with(&format!("{name}:")))
            .ok_or(format!("{}: no {name}", path.display()))?;
        Ok(line
            .split_whitespace()
            .skip(1)
            .map(str::parse)
            .collect::<Result<Vec<f64>, _>>()?)
    };
    let (p0, p1) = (row("P0")?, row("P1")?);
    let (fx, cx, cy) = (p0[0], p0[2], p0[6]);
    let b = -p1[3] / fx;
    rig(width, height, fx, cx, cy, b)
}

fn rig(width: usize, height: usize, fx: f64, cx: f64, cy: f64, b: f64) -> Result<StereoRig, Error> {
    let cam = PinholeCamera::new(fx, fx, cx, cy, width as u32, height as u32)?;
    Ok(StereoRig::new(cam, b)?)
}

/// CPU time of the whole process (all threads), milliseconds.
fn cpu_ms() -> f64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `t` is a valid, writable timespec; the call only writes it.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut t) };
    if rc != 0 {
        return f64::NAN;
    }
    t.tv_sec as f64 * 1e3 + t.tv_nsec as f64 * 1e-6
}

/// Wall and CPU time of one call, milliseconds.
#[derive(Debug, Clone, Copy, Default)]
struct Cost {
    wall: f64,
    cpu: f64,
}

fn once<T>(f: impl FnOnce() -> T) -> (T, Cost) {
    let (w0, c0) = (Instant::now(), cpu_ms());
    let out = f();
    let cost = Cost {
        wall: w0.elapsed().as_secs_f64() * 1e3,
        cpu: cpu_ms() - c0,
    };
    (out, cost)
}

/// [`REPEATS`] calls: the fastest wall time and the median CPU time.
fn timed<T>(f: impl Fn() -> T) -> (T, Cost) {
    let mut costs = Vec::with_capacity(REPEATS);
    let mut out = None;
    for _ in 0..REPEATS {
        let (o, c) = once(&f);
        out = Some(o);
        costs.push(c);
    }
    let wall = costs.iter().map(|c| c.wall).fold(f64::INFINITY, f64::min);
    let cpu = median(costs.iter().map(|c| c.cpu).collect());
    (out.expect("REPEATS > 0"), Cost { wall, cpu })
}

/// Everything one frame gives: the left features, the two-pass matches and the cost of the
/// right image's network pass and of the matching, and each variant's matches and cost.
struct FrameResult {
    left: Features,
    two_pass: Vec<Option<StereoMatch>>,
    extract_left: Cost,
    extract_right: Cost,
    two_pass_match: Cost,
    rows: Vec<(Vec<Option<StereoMatch>>, Cost)>,
}

fn run_frame(
    ex: &mut SuperPointExtractor,
    left: &GrayImage,
    right: &GrayImage,
    rig: &StereoRig,
    variants: &[(String, RowStereoOptions)],
) -> Result<FrameResult, Error> {
    let (fl, extract_left) = once(|| ex.extract(left));
    let fl = fl?;
    let (fr, extract_right) = once(|| ex.extract(right));
    let fr = fr?;
    let pyramid = ScalePyramid::new(1.0, 1)?;
    let options = StereoOptions {
        max_descriptor_distance: MatchThresholds::for_kind(ex.descriptor_kind()).stereo(),
    };
    let (two_pass, two_pass_match) = timed(|| {
        stereo_match(
            &fl.keypoints,
            &fl.descriptors,
            &fr.keypoints,
            &fr.descriptors,
            Some((left, right)),
            rig,
            &pyramid,
            &options,
        )
    });
    let mut rows = Vec::new();
    for (_, o) in variants {
        let (m, cost) = timed(|| stereo_by_rows(&fl.keypoints, left, right, rig, o));
        rows.push((m?, cost));
    }
    Ok(FrameResult {
        left: fl,
        two_pass: two_pass?,
        extract_left,
        extract_right,
        two_pass_match,
        rows,
    })
}

fn plus(a: Cost, b: Cost) -> Cost {
    Cost {
        wall: a.wall + b.wall,
        cpu: a.cpu + b.cpu,
    }
}

fn header() {
    println!(
        "| method | matches / frame | with GT | depth err < 5 % | disp err < 1 px | median disp \
         err (px) | depth err < 5 %, smooth GT | CPU ms / frame | wall ms / frame |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
}

fn synthetic(
    ex: &mut SuperPointExtractor,
    seq: &Path,
    args: &Args,
    variants: &[(String, RowStereoOptions)],
) -> Result<(), Error> {
    let mut two_pass = Tally::default();
    let mut two_pass_match = Vec::new();
    let mut extract = (Vec::new(), Vec::new());
    let mut rows: Vec<Tally> = variants.iter().map(|_| Tally::default()).collect();
    let mut kps = 0;
    for i in 0..args.frames {
        let name = format!("{i:06}.png");
        let lp = seq.join("image_0").join(&name);
        if !lp.exists() {
            break;
        }
        let left = GrayImage::load(&lp)?;
        let right = GrayImage::load(&seq.join("image_1").join(&name))?;
        let depth = DepthMap::load(&seq.join("depth_0").join(&name))?;
        let rig = kitti_calib(&seq.join("calib.txt"), left.width(), left.height())?;
        let r = run_frame(ex, &left, &right, &rig, variants)?;
        kps += r.left.keypoints.len();
        two_pass.add(&r.left.keypoints, &r.two_pass, rig.bf(), &depth);
        two_pass.cost.push(plus(r.extract_right, r.two_pass_match));
        two_pass_match.push(r.two_pass_match);
        extract.0.push(r.extract_left);
        extract.1.push(r.extract_right);
        for (t, (m, cost)) in rows.iter_mut().zip(&r.rows) {
            t.add(&r.left.keypoints, m, rig.bf(), &depth);
            t.cost.push(*cost);
        }
    }
    let n = two_pass.frames;
    let cpu = |c: &[Cost]| median(c.iter().map(|c| c.cpu).collect());
    println!(
        "\n## Rendered {} ({n} frames, {:.0} left keypoints / frame; CPU ms of the network: \
         {:.0} left, {:.0} right; of the two-pass matching alone: {:.1}; {} rayon threads)\n",
        seq.display(),
        kps as f64 / n.max(1) as f64,
        cpu(&extract.0),
        cpu(&extract.1),
        cpu(&two_pass_match),
        rayon::current_num_threads()
    );
    header();
    println!(
        "{}",
        two_pass.row("two-pass (right network + stereo_match)")
    );
    for (t, (name, _)) in rows.iter().zip(variants) {
        println!("{}", t.row(name));
    }
    Ok(())
}

/// Disparity agreement of two match sets on the keypoints both matched.
fn agreement(a: &[Option<StereoMatch>], b: &[Option<StereoMatch>]) -> (usize, usize, f64) {
    let diffs: Vec<f64> = a
        .iter()
        .zip(b)
        .filter_map(|(x, y)| Some((x.as_ref()?.u_right - y.as_ref()?.u_right).abs()))
        .collect();
    let within = diffs.iter().filter(|&&d| d < DISPARITY_TOLERANCE).count();
    (diffs.len(), within, median(diffs))
}

fn real_pair(
    ex: &mut SuperPointExtractor,
    name: &str,
    left: &Path,
    right: &Path,
    calib: (f64, f64, f64, f64),
    dense: Option<&Path>,
    variants: &[(String, RowStereoOptions)],
) -> Result<(), Error> {
    let left = GrayImage::load(left)?;
    let right = GrayImage::load(right)?;
    let (fx, cx, cy, b) = calib;
    let rig = rig(left.width(), left.height(), fx, cx, cy, b)?;
    let r = run_frame(ex, &left, &right, &rig, variants)?;
    let dense = dense.map(GrayImage::load).transpose()?;
    let kps = &r.left.keypoints;
    println!(
        "\n## {name} ({}x{}, {} left keypoints; CPU ms of the network: {:.0} left, {:.0} \
         right; of the two-pass matching: {:.1})\n",
        left.width(),
        left.height(),
        kps.len(),
        r.extract_left.cpu,
        r.extract_right.cpu,
        r.two_pass_match.cpu
    );
    println!(
        "| method | matches | median depth (m) | both matched with two-pass | of those within \
         1 px | median |Δd| to two-pass (px) | vs dense map: n, within 2 px, median |Δd| | CPU \
         ms |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    let vs_dense = |m: &[Option<StereoMatch>]| -> String {
        let Some(dense) = &dense else {
            return "–".into();
        };
        let mut diffs = Vec::new();
        for (k, s) in kps.iter().zip(m) {
            let Some(s) = s else { continue };
            let Some(g) = dense.get(k.x.round() as usize, k.y.round() as usize) else {
                continue;
            };
            let g = (f64::from(g) * 255.0).round();
            if g > 0.0 {
                diffs.push((f64::from(k.x) - s.u_right - g).abs());
            }
        }
        let within = diffs.iter().filter(|&&d| d <= 2.0).count();
        format!(
            "{}, {:.1} %, {:.2}",
            diffs.len(),
            100.0 * within as f64 / diffs.len().max(1) as f64,
            median(diffs)
        )
    };
    let depth_median =
        |m: &[Option<StereoMatch>]| median(m.iter().flatten().map(|s| s.depth).collect());
    println!(
        "| two-pass | {} | {:.1} | – | – | – | {} | {:.1} + {:.1} |",
        r.two_pass.iter().flatten().count(),
        depth_median(&r.two_pass),
        vs_dense(&r.two_pass),
        r.extract_right.cpu,
        r.two_pass_match.cpu
    );
    for ((m, cost), (name, _)) in r.rows.iter().zip(variants) {
        let (both, within, med) = agreement(&r.two_pass, m);
        println!(
            "| {name} | {} | {:.1} | {both} | {:.1} % | {med:.3} | {} | {:.1} |",
            m.iter().flatten().count(),
            depth_median(m),
            100.0 * within as f64 / both.max(1) as f64,
            vs_dense(m),
            cost.cpu
        );
    }
    Ok(())
}

fn main() -> Result<(), Error> {
    let args = parse_args()?;
    let options = SuperPointOptions {
        precision: Precision::parse(&args.precision)?,
        post: PostConfig {
            threshold: args.threshold,
            top_k: Some(args.top_k),
            ..PostConfig::default()
        },
        ..SuperPointOptions::default()
    };
    let mut ex = SuperPointExtractor::from_file(&args.weights, Some(Arch::Ssp), options)?;
    let variants = variants(args.sweep);
    println!(
        "weights {}, {} precision, threshold {}, top-{}",
        args.weights.display(),
        args.precision,
        args.threshold,
        args.top_k
    );
    if let Some(seq) = &args.synth {
        synthetic(&mut ex, seq, &args, &variants)?;
    }
    if let Some(dir) = ssp_testdata::shared("kitti/frames") {
        // KITTI 04-12 calibration (configs/KITTI04-12.toml).
        real_pair(
            &mut ex,
            "KITTI 06 frame 12",
            &dir.join("kitti06-12.png"),
            &dir.join("kitti06-12-R.png"),
            (707.0912, 601.8873, 183.1104, 0.5372),
            None,
            &variants,
        )?;
    }
    if let Some(dir) = ssp_testdata::shared("stereo/slambook2_kitti_like") {
        real_pair(
            &mut ex,
            "slambook2 KITTI-size pair",
            &dir.join("left.png"),
            &dir.join("right.png"),
            (718.856, 607.1928, 185.2157, 0.573),
            Some(&dir.join("disparity.png")),
            &variants,
        )?;
    }
    Ok(())
}
