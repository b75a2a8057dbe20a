//! HPatches sequences: reader of the HPatches layout and generator of HPatches-style synthetic
//! sequences from real photographs.
//!
//! # Layout (Balntas et al., CVPR 2017)
//! A sequence folder holds six images `1.ppm .. 6.ppm` and five ground-truth homographies
//! `H_1_2 .. H_1_6` (3x3, whitespace separated, one row per line) with `x_k ~ H_1_k x_1` in
//! homogeneous pixel coordinates. A release root holds sequence folders whose names start with
//! `i_` (illumination: the homographies are the identity) or `v_` (viewpoint).
//! [`read_root`] accepts either a root of `i_*`/`v_*` folders or a single sequence folder.
//!
//! # Synthetic sequences ([`generate_synthetic`])
//! For each photograph `P` (downscaled by halving until its longer side is at most
//! [`SYNTH_MAX_SIDE`]):
//! * viewpoint set `v_<name>`: image 1 is `P`; image `k = 2..6` has strength
//!   `t_k = (k − 1) / 5`. Its four frame corners `c_j` are the images of a quadrilateral `q_j`
//!   of image 1 obtained from the frame by a rotation about the centre by `θ = ±t·θ_max`, an
//!   isotropic zoom `1 − t·z_max`, and independent corner jitter of up to `t·j_max` of the image
//!   side (a perspective change), shrunk about the centre until it lies inside image 1.
//!   `H_1_k` is the DLT homography `q_j ↦ c_j`, and image `k` is image 1 resampled bilinearly at
//!   `H_1_k⁻¹ p` for every pixel `p` (never outside image 1, so no black borders).
//! * illumination set `i_<name>`: `H_1_k = I` and image `k` is a photometric change of `P`:
//!   2 gain `I' = g I`, 3 gamma `I' = 255 (I/255)^γ`, 4 local shading (multiplication by
//!   `1 − a exp(−|p − c|² / 2σ²)`), 5 additive Gaussian noise, 6 Gaussian blur.
//!
//! Every random choice comes from a ChaCha8 stream seeded by the user's seed mixed with an FNV-1a
//! hash of the photo's name, so the output is a deterministic function of (photos, seed).

use crate::{DatasetError, Result};
use image::{Rgb, RgbImage};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ssp_geometry::homography::{homography_dlt, validate_homography, warp_point};
use ssp_geometry::{Mat3, Vec2};
use std::path::{Path, PathBuf};

/// Images per HPatches sequence.
pub const IMAGES_PER_SEQUENCE: usize = 6;
/// Pairs `(1, k)`, `k = 2..6`, per sequence.
pub const PAIRS_PER_SEQUENCE: usize = IMAGES_PER_SEQUENCE - 1;
/// Longer side of a synthetic sequence's images (about HPatches' image size).
pub const SYNTH_MAX_SIDE: u32 = 1024;
/// Photos smaller than this (either side) are skipped by the generator: the evaluation resizes
/// to 320x240 and smaller sources would only be upsampled.
pub const SYNTH_MIN_SIDE: u32 = 240;
/// Largest in-plane rotation of the viewpoint set at strength 1, radians (25°).
const SYNTH_MAX_ROTATION: f64 = 25.0 * std::f64::consts::PI / 180.0;
/// Largest zoom-in of the viewpoint set at strength 1 (the quad shrinks by this fraction).
const SYNTH_MAX_ZOOM: f64 = 0.35;
/// Largest corner jitter at strength 1, fraction of the image side.
const SYNTH_MAX_JITTER: f64 = 0.15;
/// Margin kept inside image 1 for the quadrilateral, pixels (bilinear support).
const SYNTH_MARGIN: f64 = 1.0;
/// Shrink step when the quadrilateral leaves image 1.
const SYNTH_SHRINK: f64 = 0.97;
/// FNV-1a 64-bit offset basis and prime.
const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;

/// Which alteration a sequence belongs to (from the folder name's prefix).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum SequenceKind {
    /// `i_*`: illumination changes, identity homographies.
    Illumination,
    /// `v_*`: viewpoint changes.
    Viewpoint,
    /// Any other folder name (a lone sequence folder).
    Other,
}

/// Which sequences of a root to keep.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Split {
    /// `i_*` only.
    Illumination,
    /// `v_*` only.
    Viewpoint,
    /// Everything.
    #[default]
    All,
}

impl Split {
    /// Parses `i`, `v` or `all`.
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "i" => Ok(Self::Illumination),
            "v" => Ok(Self::Viewpoint),
            "all" => Ok(Self::All),
            other => Err(DatasetError::invalid(
                PathBuf::from("--split"),
                format!("unknown split `{other}` (expected i, v or all)"),
            )),
        }
    }

    /// Whether a sequence of `kind` belongs to the split (`Other` belongs to every split).
    pub fn keeps(self, kind: SequenceKind) -> bool {
        match (self, kind) {
            (Self::All, _) | (_, SequenceKind::Other) => true,
            (Self::Illumination, k) => k == SequenceKind::Illumination,
            (Self::Viewpoint, k) => k == SequenceKind::Viewpoint,
        }
    }
}

/// One HPatches sequence: six image paths and the homographies from image 1.
#[derive(Debug, Clone, PartialEq)]
pub struct Sequence {
    /// Folder name (`v_churchill`).
    pub name: String,
    /// The folder.
    pub dir: PathBuf,
    /// Alteration.
    pub kind: SequenceKind,
    /// `1.ppm .. 6.ppm`.
    pub images: Vec<PathBuf>,
    /// `H_1_2 .. H_1_6` (`homographies[k - 2]` maps image 1 to image k).
    pub homographies: Vec<Mat3>,
}

impl Sequence {
    /// Path of image `k` (1-based).
    pub fn image(&self, k: usize) -> Option<&Path> {
        k.checked_sub(1)
            .and_then(|i| self.images.get(i))
            .map(PathBuf::as_path)
    }

    /// `H_1_k` for `k = 2..6`.
    pub fn homography(&self, k: usize) -> Option<&Mat3> {
        k.checked_sub(2).and_then(|i| self.homographies.get(i))
    }
}

fn kind_of(name: &str) -> SequenceKind {
    if name.starts_with("i_") {
        SequenceKind::Illumination
    } else if name.starts_with("v_") {
        SequenceKind::Viewpoint
    } else {
        SequenceKind::Other
    }
}

fn image_path(dir: &Path, k: usize) -> PathBuf {
    dir.join(format!("{k}.ppm"))
}

fn homography_path(dir: &Path, k: usize) -> PathBuf {
    dir.join(format!("H_1_{k}"))
}

/// True when `dir` looks like a sequence folder (it holds `1.ppm`).
pub fn is_sequence_dir(dir: &Path) -> bool {
    image_path(dir, 1).is_file()
}

/// Reads a 3x3 homography text file; errors name the file, the line and the value.
pub fn read_homography(path: &Path) -> Result<Mat3> {
    let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
    let mut values = Vec::with_capacity(9);
    for (i, line) in text.lines().enumerate() {
        for tok in line.split_whitespace() {
            let v: f64 = tok.parse().map_err(|_| {
                DatasetError::parse(path, i + 1, format!("`{tok}` is not a number"))
            })?;
            if !v.is_finite() {
                return Err(DatasetError::parse(
                    path,
                    i + 1,
                    format!("non-finite value `{tok}`"),
                ));
            }
            if values.len() == 9 {
                return Err(DatasetError::parse(
                    path,
                    i + 1,
                    format!("more than 9 values (extra `{tok}`)"),
                ));
            }
            values.push(v);
        }
    }
    if values.len() != 9 {
        return Err(DatasetError::invalid(
            path,
            format!("a homography needs 9 values, found {}", values.len()),
        ));
    }
    let h = Mat3::from_row_slice(&values);
    validate_homography(&h)
        .map_err(|e| DatasetError::invalid(path, format!("unusable homography: {e}")))?;
    Ok(h)
}

/// Reads one sequence folder: all six images must exist and all five homographies must parse
/// and be regular.
pub fn read_sequence(dir: &Path) -> Result<Sequence> {
    if !dir.is_dir() {
        return Err(DatasetError::invalid(dir, "sequence folder does not exist"));
    }
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| dir.display().to_string());
    let mut images = Vec::with_capacity(IMAGES_PER_SEQUENCE);
    for k in 1..=IMAGES_PER_SEQUENCE {
        let p = image_path(dir, k);
        if !p.is_file() {
            return Err(DatasetError::invalid(
                &p,
                format!("missing image {k}.ppm of HPatches sequence `{name}`"),
            ));
        }
        images.push(p);
    }
    let mut homographies = Vec::with_capacity(PAIRS_PER_SEQUENCE);
    for k in 2..=IMAGES_PER_SEQUENCE {
        let p = homography_path(dir, k);
        if !p.is_file() {
            return Err(DatasetError::invalid(
                &p,
                format!("missing homography H_1_{k} of HPatches sequence `{name}`"),
            ));
        }
        homographies.push(read_homography(&p)?);
    }
    Ok(Sequence {
        kind: kind_of(&name),
        name,
        dir: dir.to_path_buf(),
        images,
        homographies,
    })
}

/// Reads a root of `i_*`/`v_*` sequence folders (sorted by name, filtered by `split`), or a
/// single sequence folder. A root with no sequence is an error.
pub fn read_root(root: &Path, split: Split) -> Result<Vec<Sequence>> {
    if !root.is_dir() {
        return Err(DatasetError::invalid(
            root,
            "HPatches root folder does not exist",
        ));
    }
    if is_sequence_dir(root) {
        let s = read_sequence(root)?;
        return Ok(if split.keeps(s.kind) {
            vec![s]
        } else {
            Vec::new()
        });
    }
    let mut dirs = Vec::new();
    for entry in std::fs::read_dir(root).map_err(|e| DatasetError::io(root, e))? {
        let entry = entry.map_err(|e| DatasetError::io(root, e))?;
        let p = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        if p.is_dir() && (name.starts_with("i_") || name.starts_with("v_")) {
            dirs.push(p);
        }
    }
    dirs.sort();
    if dirs.is_empty() {
        return Err(DatasetError::invalid(
            root,
            "neither an HPatches sequence (1.ppm..6.ppm, H_1_2..H_1_6) nor a root of i_*/v_* \
             sequence folders",
        ));
    }
    let mut out = Vec::new();
    for d in dirs {
        let s = read_sequence(&d)?;
        if split.keeps(s.kind) {
            out.push(s);
        }
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// Synthetic generator
// ---------------------------------------------------------------------------------------------

/// Names of the five photometric changes of the illumination set, images 2..6.
pub const PHOTOMETRIC_CHANGES: [&str; PAIRS_PER_SEQUENCE] =
    ["gain", "gamma", "local shading", "noise", "blur"];

fn fnv1a(s: &str) -> u64 {
    s.bytes().fold(FNV_OFFSET, |h, b| {
        (h ^ u64::from(b)).wrapping_mul(FNV_PRIME)
    })
}

/// Sequence name of a photo: its file stem, lower-case, non-alphanumerics replaced by `_`.
fn photo_name(path: &Path) -> String {
    path.file_stem()
        .map(|s| s.to_string_lossy())
        .unwrap_or_default()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() {
                c.to_ascii_lowercase()
            } else {
                '_'
            }
        })
        .collect()
}

fn load_photo(path: &Path) -> Result<RgbImage> {
    let mut rgb = crate::image_io::load_rgb(path)?;
    while rgb.width().max(rgb.height()) > SYNTH_MAX_SIDE {
        rgb = image::imageops::resize(
            &rgb,
            rgb.width() / 2,
            rgb.height() / 2,
            image::imageops::FilterType::Triangle,
        );
    }
    Ok(rgb)
}

/// Writes a binary PPM (`P6`, what HPatches ships and every reader accepts; the `image` crate's
/// default PNM output would be a `P7` PAM file).
fn write_ppm(img: &RgbImage, path: &Path) -> Result<()> {
    use image::codecs::pnm::{PnmEncoder, PnmSubtype, SampleEncoding};
    use image::ImageEncoder;
    let file = std::fs::File::create(path).map_err(|e| DatasetError::io(path, e))?;
    let mut w = std::io::BufWriter::new(file);
    PnmEncoder::new(&mut w)
        .with_subtype(PnmSubtype::Pixmap(SampleEncoding::Binary))
        .write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| DatasetError::Image {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    std::io::Write::flush(&mut w).map_err(|e| DatasetError::io(path, e))
}

fn write_homography(h: &Mat3, path: &Path) -> Result<()> {
    let mut s = String::new();
    for r in 0..3 {
        let row: Vec<String> = (0..3).map(|c| format!("{:.12e}", h[(r, c)])).collect();
        s.push_str(&row.join(" "));
        s.push('\n');
    }
    std::fs::write(path, s).map_err(|e| DatasetError::io(path, e))
}

/// Bilinear sample of an RGB image at `(x, y)` (clamped to the image).
fn bilinear(img: &RgbImage, x: f64, y: f64) -> [f64; 3] {
    let (w, h) = (img.width() as f64, img.height() as f64);
    let x = x.clamp(0.0, w - 1.0);
    let y = y.clamp(0.0, h - 1.0);
    let (x0, y0) = (x.floor(), y.floor());
    let (fx, fy) = (x - x0, y - y0);
    let (x0, y0) = (x0 as u32, y0 as u32);
    let x1 = (x0 + 1).min(img.width() - 1);
    let y1 = (y0 + 1).min(img.height() - 1);
    let mut out = [0.0; 3];
    let taps = [
        ((1.0 - fx) * (1.0 - fy), x0, y0),
        (fx * (1.0 - fy), x1, y0),
        ((1.0 - fx) * fy, x0, y1),
        (fx * fy, x1, y1),
    ];
    for (wt, xx, yy) in taps {
        let p = img.get_pixel(xx, yy);
        for c in 0..3 {
            out[c] += wt * f64::from(p[c]);
        }
    }
    out
}

fn to_u8(v: f64) -> u8 {
    v.round().clamp(0.0, 255.0) as u8
}

/// Image k of a viewpoint sequence: `img1` resampled at `H⁻¹ p`.
fn warp_image(img1: &RgbImage, h: &Mat3, path: &Path) -> Result<RgbImage> {
    let h_inv = h
        .try_inverse()
        .ok_or_else(|| DatasetError::invalid(path, "generated homography is not invertible"))?;
    let (w, hgt) = img1.dimensions();
    let mut out = RgbImage::new(w, hgt);
    for (x, y, px) in out.enumerate_pixels_mut() {
        let q = warp_point(&h_inv, &Vec2::new(f64::from(x), f64::from(y)))
            .unwrap_or_else(|| Vec2::new(f64::from(x), f64::from(y)));
        let v = bilinear(img1, q.x, q.y);
        *px = Rgb([to_u8(v[0]), to_u8(v[1]), to_u8(v[2])]);
    }
    Ok(out)
}

/// A random homography of strength `t ∈ (0, 1]` for a `w x h` image whose inverse maps the frame
/// inside the image (see the module doc).
fn random_homography(rng: &mut ChaCha8Rng, w: f64, h: f64, t: f64, path: &Path) -> Result<Mat3> {
    let frame = [
        Vec2::new(0.0, 0.0),
        Vec2::new(w - 1.0, 0.0),
        Vec2::new(w - 1.0, h - 1.0),
        Vec2::new(0.0, h - 1.0),
    ];
    let c = Vec2::new((w - 1.0) / 2.0, (h - 1.0) / 2.0);
    let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
    let theta = sign * t * SYNTH_MAX_ROTATION * rng.random_range(0.5..1.0);
    let zoom = 1.0 - t * SYNTH_MAX_ZOOM * rng.random_range(0.5..1.0);
    let (s, co) = theta.sin_cos();
    let mut quad: Vec<Vec2> = frame
        .iter()
        .map(|p| {
            let d = (p - c) * zoom;
            let r = Vec2::new(co * d.x - s * d.y, s * d.x + co * d.y);
            let jx = rng.random_range(-1.0..1.0) * t * SYNTH_MAX_JITTER * w;
            let jy = rng.random_range(-1.0..1.0) * t * SYNTH_MAX_JITTER * h;
            c + r + Vec2::new(jx, jy)
        })
        .collect();
    let inside = |q: &[Vec2]| {
        q.iter().all(|p| {
            p.x >= SYNTH_MARGIN
                && p.y >= SYNTH_MARGIN
                && p.x <= w - 1.0 - SYNTH_MARGIN
                && p.y <= h - 1.0 - SYNTH_MARGIN
        })
    };
    while !inside(&quad) {
        quad.iter_mut()
            .for_each(|p| *p = c + (*p - c) * SYNTH_SHRINK);
    }
    let hm = homography_dlt(&quad, &frame)?;
    validate_homography(&hm)
        .map_err(|e| DatasetError::invalid(path, format!("generated homography: {e}")))?;
    Ok(hm)
}

/// Standard normal sample (Box–Muller).
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

fn map_pixels(img: &RgbImage, mut f: impl FnMut(u32, u32, f64) -> f64) -> RgbImage {
    let mut out = img.clone();
    for (x, y, px) in out.enumerate_pixels_mut() {
        for c in 0..3 {
            px[c] = to_u8(f(x, y, f64::from(px[c])));
        }
    }
    out
}

/// Separable Gaussian blur of standard deviation `sigma` pixels (kernel radius 3σ, edge clamp).
fn gaussian_blur(img: &RgbImage, sigma: f64) -> RgbImage {
    let radius = (3.0 * sigma).ceil() as i64;
    let kernel: Vec<f64> = (-radius..=radius)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let norm: f64 = kernel.iter().sum();
    let (w, h) = (i64::from(img.width()), i64::from(img.height()));
    let pass = |src: &Vec<[f64; 3]>, horizontal: bool| -> Vec<[f64; 3]> {
        let mut dst = vec![[0.0; 3]; src.len()];
        for y in 0..h {
            for x in 0..w {
                let mut acc = [0.0; 3];
                for (k, wt) in kernel.iter().enumerate() {
                    let o = k as i64 - radius;
                    let (sx, sy) = if horizontal {
                        ((x + o).clamp(0, w - 1), y)
                    } else {
                        (x, (y + o).clamp(0, h - 1))
                    };
                    let s = src[(sy * w + sx) as usize];
                    for c in 0..3 {
                        acc[c] += wt * s[c];
                    }
                }
                dst[(y * w + x) as usize] = acc.map(|v| v / norm);
            }
        }
        dst
    };
    let src: Vec<[f64; 3]> = img
        .pixels()
        .map(|p| [f64::from(p[0]), f64::from(p[1]), f64::from(p[2])])
        .collect();
    let blurred = pass(&pass(&src, true), false);
    let mut out = RgbImage::new(img.width(), img.height());
    for (px, v) in out.pixels_mut().zip(blurred) {
        *px = Rgb(v.map(to_u8));
    }
    out
}

/// Photometric change number `k = 2..6` (see [`PHOTOMETRIC_CHANGES`]).
fn photometric(img: &RgbImage, k: usize, rng: &mut ChaCha8Rng) -> RgbImage {
    let (w, h) = (f64::from(img.width()), f64::from(img.height()));
    match k {
        2 => {
            // Gain: darker (0.45..0.7) or brighter (1.3..1.6), as HPatches' exposure changes.
            let g = if rng.random::<bool>() {
                rng.random_range(0.45..0.7)
            } else {
                rng.random_range(1.3..1.6)
            };
            map_pixels(img, |_, _, v| g * v)
        }
        3 => {
            let gamma = if rng.random::<bool>() {
                rng.random_range(0.45..0.7)
            } else {
                rng.random_range(1.5..2.2)
            };
            map_pixels(img, |_, _, v| 255.0 * (v / 255.0).powf(gamma))
        }
        4 => {
            let (cx, cy) = (
                rng.random_range(0.2..0.8) * w,
                rng.random_range(0.2..0.8) * h,
            );
            let sigma = rng.random_range(0.2..0.4) * w.max(h);
            let a = rng.random_range(0.5..0.8);
            map_pixels(img, |x, y, v| {
                let d2 = (f64::from(x) - cx).powi(2) + (f64::from(y) - cy).powi(2);
                v * (1.0 - a * (-d2 / (2.0 * sigma * sigma)).exp())
            })
        }
        5 => {
            let sigma = rng.random_range(6.0..12.0);
            map_pixels(img, |_, _, v| v + sigma * gaussian(rng))
        }
        _ => gaussian_blur(img, rng.random_range(1.5..2.5)),
    }
}

/// What [`generate_synthetic`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct SynthReport {
    /// Sequence folders written (`v_*` and `i_*`), sorted.
    pub sequences: Vec<PathBuf>,
    /// Photos skipped, with the reason.
    pub skipped: Vec<(PathBuf, String)>,
}

/// Writes `v_<name>` and `i_<name>` sequences for every photo of `photos` (recursively) into
/// `out`, deterministically from `seed`. Photos smaller than [`SYNTH_MIN_SIDE`] on either side
/// and ground-truth maps (`*GT.*`, not photographs) are skipped and reported.
pub fn generate_synthetic(photos: &Path, out: &Path, seed: u64) -> Result<SynthReport> {
    let list = crate::image_io::list_photos(photos)?;
    std::fs::create_dir_all(out).map_err(|e| DatasetError::io(out, e))?;
    let mut report = SynthReport {
        sequences: Vec::new(),
        skipped: Vec::new(),
    };
    let mut used = std::collections::BTreeSet::new();
    for path in list {
        let stem = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        if stem.ends_with("GT") {
            report
                .skipped
                .push((path.clone(), "ground-truth map, not a photograph".into()));
            continue;
        }
        let img = load_photo(&path)?;
        if img.width() < SYNTH_MIN_SIDE || img.height() < SYNTH_MIN_SIDE {
            report.skipped.push((
                path.clone(),
                format!(
                    "{}x{} is smaller than {SYNTH_MIN_SIDE} px on a side",
                    img.width(),
                    img.height()
                ),
            ));
            continue;
        }
        let mut name = photo_name(&path);
        let mut n = 2;
        while used.contains(&name) {
            name = format!("{}_{n}", photo_name(&path));
            n += 1;
        }
        used.insert(name.clone());
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ fnv1a(&name));
        // Viewpoint set.
        let vdir = out.join(format!("v_{name}"));
        std::fs::create_dir_all(&vdir).map_err(|e| DatasetError::io(&vdir, e))?;
        write_ppm(&img, &image_path(&vdir, 1))?;
        let (w, h) = (f64::from(img.width()), f64::from(img.height()));
        for k in 2..=IMAGES_PER_SEQUENCE {
            let t = (k - 1) as f64 / PAIRS_PER_SEQUENCE as f64;
            let hk = random_homography(&mut rng, w, h, t, &vdir)?;
            write_ppm(&warp_image(&img, &hk, &vdir)?, &image_path(&vdir, k))?;
            write_homography(&hk, &homography_path(&vdir, k))?;
        }
        report.sequences.push(vdir);
        // Illumination set.
        let idir = out.join(format!("i_{name}"));
        std::fs::create_dir_all(&idir).map_err(|e| DatasetError::io(&idir, e))?;
        write_ppm(&img, &image_path(&idir, 1))?;
        for k in 2..=IMAGES_PER_SEQUENCE {
            write_ppm(&photometric(&img, k, &mut rng), &image_path(&idir, k))?;
            write_homography(&Mat3::identity(), &homography_path(&idir, k))?;
        }
        report.sequences.push(idir);
    }
    report.sequences.sort();
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The data folder, if it holds the HPatches and Oxford sequences these tests read.
    fn shared() -> Option<PathBuf> {
        ssp_testdata::shared("hpatches/v_churchill")?;
        ssp_testdata::shared("oxford/v_graf")?;
        Some(ssp_testdata::data_dir())
    }

    #[test]
    fn reads_real_churchill_and_graf() {
        let Some(d) = shared() else { return };
        let s = read_root(&d.join("hpatches/v_churchill"), Split::All).unwrap();
        assert_eq!(s.len(), 1);
        let s = &s[0];
        assert_eq!(s.name, "v_churchill");
        assert_eq!(s.kind, SequenceKind::Viewpoint);
        assert_eq!(s.images.len(), 6);
        let h = s.homography(2).unwrap();
        assert!((h[(0, 0)] - 2.3594).abs() < 1e-12);
        assert!((h[(1, 2)] + 550.96).abs() < 1e-12);
        assert!((h[(2, 2)] - 1.0004).abs() < 1e-12);
        let g = read_sequence(&d.join("oxford/v_graf")).unwrap();
        let h = g.homography(2).unwrap();
        assert!((h[(0, 0)] - 0.87976964).abs() < 1e-9);
        assert!((h[(1, 2)] - 153.15784).abs() < 1e-6);
        assert!(g.homography(7).is_none() && g.homography(1).is_none());
        assert_eq!(g.image(6).unwrap(), d.join("oxford/v_graf/6.ppm"));
        // A split that excludes the kind gives nothing; the i_ split keeps no v_ sequence.
        assert!(read_root(&d.join("oxford/v_graf"), Split::Illumination)
            .unwrap()
            .is_empty());
    }

    fn copy_seq(src: &Path, dst: &Path) {
        std::fs::create_dir_all(dst).unwrap();
        for e in std::fs::read_dir(src).unwrap() {
            let e = e.unwrap();
            std::fs::copy(e.path(), dst.join(e.file_name())).unwrap();
        }
    }

    #[test]
    fn missing_parts_and_singular_homographies_are_clear_errors() {
        let Some(d) = shared() else { return };
        let tmp = tempfile::tempdir().unwrap();
        let seq = tmp.path().join("v_graf");
        copy_seq(&d.join("oxford/v_graf"), &seq);
        std::fs::remove_file(seq.join("4.ppm")).unwrap();
        let e = read_sequence(&seq).unwrap_err().to_string();
        assert!(e.contains("4.ppm") && e.contains("missing image"), "{e}");

        copy_seq(&d.join("oxford/v_graf"), &seq);
        std::fs::remove_file(seq.join("H_1_5")).unwrap();
        let e = read_root(tmp.path(), Split::All).unwrap_err().to_string();
        assert!(
            e.contains("H_1_5") && e.contains("missing homography"),
            "{e}"
        );

        std::fs::write(seq.join("H_1_5"), "1 2 3\n2 4 6\n0 0 0\n").unwrap();
        let e = read_sequence(&seq).unwrap_err().to_string();
        assert!(e.contains("H_1_5") && e.contains("singular"), "{e}");

        std::fs::write(seq.join("H_1_5"), "1 0 0\n0 1 x7\n0 0 1\n").unwrap();
        let e = read_sequence(&seq).unwrap_err().to_string();
        assert!(e.contains("H_1_5:2") && e.contains("x7"), "{e}");

        std::fs::write(seq.join("H_1_5"), "1 0 0\n0 1 0\n").unwrap();
        let e = read_sequence(&seq).unwrap_err().to_string();
        assert!(e.contains("9 values, found 6"), "{e}");

        let e = read_root(&tmp.path().join("nope"), Split::All)
            .unwrap_err()
            .to_string();
        assert!(e.contains("does not exist"), "{e}");
        let empty = tmp.path().join("empty");
        std::fs::create_dir_all(&empty).unwrap();
        let e = read_root(&empty, Split::All).unwrap_err().to_string();
        assert!(e.contains("i_*/v_*"), "{e}");
    }

    #[test]
    fn split_parses() {
        assert_eq!(Split::parse("i").unwrap(), Split::Illumination);
        assert_eq!(Split::parse("v").unwrap(), Split::Viewpoint);
        assert_eq!(Split::parse("all").unwrap(), Split::All);
        assert!(Split::parse("x").unwrap_err().to_string().contains("`x`"));
    }

    fn checker(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            let v = if (x / 16 + y / 16) % 2 == 0 { 40 } else { 210 };
            Rgb([v, (x % 251) as u8, (y % 241) as u8])
        })
    }

    #[test]
    fn synthetic_sequences_are_deterministic_and_consistent() {
        let tmp = tempfile::tempdir().unwrap();
        let photos = tmp.path().join("photos");
        std::fs::create_dir_all(&photos).unwrap();
        checker(320, 256)
            .save(photos.join("Check-Board.png"))
            .unwrap();
        checker(100, 100).save(photos.join("tiny.png")).unwrap();
        let (a, b, c) = (
            tmp.path().join("a"),
            tmp.path().join("b"),
            tmp.path().join("c"),
        );
        let ra = generate_synthetic(&photos, &a, 7).unwrap();
        generate_synthetic(&photos, &b, 7).unwrap();
        generate_synthetic(&photos, &c, 8).unwrap();
        assert_eq!(
            ra.sequences,
            vec![a.join("i_check_board"), a.join("v_check_board")]
        );
        assert_eq!(ra.skipped.len(), 1);
        assert!(ra.skipped[0].1.contains("100x100"));
        for f in ["2.ppm", "6.ppm", "H_1_3", "H_1_6"] {
            let fa = std::fs::read(a.join("v_check_board").join(f)).unwrap();
            let fb = std::fs::read(b.join("v_check_board").join(f)).unwrap();
            let fc = std::fs::read(c.join("v_check_board").join(f)).unwrap();
            assert_eq!(fa, fb, "{f} differs between runs with the same seed");
            assert_ne!(fa, fc, "{f} is the same for another seed");
        }
        let header = std::fs::read(a.join("v_check_board/1.ppm")).unwrap();
        assert_eq!(&header[..2], b"P6", "binary PPM expected");
        let seqs = read_root(&a, Split::All).unwrap();
        assert_eq!(seqs.len(), 2);
        let v = &seqs[1];
        assert_eq!(v.kind, SequenceKind::Viewpoint);
        // Strength grows: the corner displacement of H_1_k increases with k on average, and
        // every homography is far from the identity at k = 6.
        let disp = |h: &Mat3| {
            let corners = [(0.0, 0.0), (319.0, 0.0), (319.0, 255.0), (0.0, 255.0)];
            corners
                .iter()
                .map(|&(x, y)| {
                    let p = Vec2::new(x, y);
                    (warp_point(h, &p).unwrap() - p).norm()
                })
                .sum::<f64>()
                / 4.0
        };
        let d2 = disp(v.homography(2).unwrap());
        let d6 = disp(v.homography(6).unwrap());
        assert!(d2 > 1.0 && d6 > d2, "d2 {d2} d6 {d6}");
        // Image k really is image 1 warped by H_1_k: check pixels at warped positions.
        let img1 = crate::image_io::load_rgb(v.image(1).unwrap()).unwrap();
        let img4 = crate::image_io::load_rgb(v.image(4).unwrap()).unwrap();
        let h = v.homography(4).unwrap();
        let hi = h.try_inverse().unwrap();
        let mut err = 0.0;
        let mut n = 0.0;
        for y in (10..246).step_by(17) {
            for x in (10..310).step_by(13) {
                let q = warp_point(&hi, &Vec2::new(f64::from(x), f64::from(y))).unwrap();
                let e = bilinear(&img1, q.x, q.y);
                let g = img4.get_pixel(x, y);
                err += (e[1] - f64::from(g[1])).abs();
                n += 1.0;
            }
        }
        assert!(err / n < 1.0, "mean abs error {}", err / n);
        // Illumination sequences have identity homographies and changed images.
        let i = &seqs[0];
        assert_eq!(i.kind, SequenceKind::Illumination);
        for k in 2..=6 {
            assert_eq!(i.homography(k).unwrap(), &Mat3::identity());
            let ik = crate::image_io::load_rgb(i.image(k).unwrap()).unwrap();
            assert_eq!(ik.dimensions(), img1.dimensions());
            assert_ne!(ik.as_raw(), img1.as_raw(), "image {k} unchanged");
        }
    }

    #[test]
    fn fnv_is_stable() {
        // Known FNV-1a 64 value of "a".
        assert_eq!(fnv1a("a"), 0xaf63_dc4c_8601_ec8c);
    }
}
