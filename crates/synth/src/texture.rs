//! Grey textures with mip-maps, made from photographs or procedural value noise.
//!
//! A texture is a pyramid of levels `L_0 … L_n`, `L_{k+1}` the 2x2 box average of `L_k`. A
//! sample at texel coordinates `(x, y)` of level 0 (pixel centres at integers + ½) with a
//! footprint of `f` level-0 texels uses level of detail `λ = log2 f` and blends bilinear
//! samples of levels `⌊λ⌋` and `⌊λ⌋ + 1` (trilinear filtering, Williams 1983, "Pyramidal
//! parametrics"). Addressing is mirrored repeat, so photographs tile without seams.
//!
//! Photographs are converted to grey (`0.299 R + 0.587 G + 0.114 B`, ITU-R BT.601) and
//! normalised to mean [`PHOTO_MEAN`] and standard deviation [`PHOTO_STD`] so that every photo
//! gives a similar brightness and contrast. Procedural textures are tileable fractal value noise
//! (sum of octaves of bilinearly interpolated lattice noise with halving amplitude).

use crate::{DatasetError, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::Path;

/// Mean grey level of a normalised photograph.
pub const PHOTO_MEAN: f32 = 0.5;
/// Standard deviation of a normalised photograph.
pub const PHOTO_STD: f32 = 0.17;
/// Photographs larger than this (pixels on the longer side) are box-downsampled on load.
const MAX_PHOTO_SIDE: u32 = 1024;
/// Smallest photo side accepted.
const MIN_PHOTO_SIDE: u32 = 16;
/// Side of the procedural noise textures (texels, a power of two).
const NOISE_SIDE: usize = 256;

/// Fraction of a level-of-detail step, at each end, sampled from one level only (0 would be
/// plain trilinear filtering). The blend between levels `⌊λ⌋` and `⌊λ⌋ + 1` then ramps over
/// the middle `1 − 2·BAND` of the step, which saves the second bilinear lookup for 40 % of the
/// samples; the ramp stays continuous, so no mip seam appears (the "brilinear" shortcut of GPU
/// drivers).
const BRILINEAR_BAND: f64 = 0.2;

/// Reciprocal of the width `1 − 2·BAND` of the blend ramp.
const BRILINEAR_RAMP_INV: f64 = 1.0 / (1.0 - 2.0 * BRILINEAR_BAND);

/// `2^−k`, the level-k scale of level-0 texel coordinates (more levels than any texture has:
/// sides are at most 2^13).
const MIP_SCALE: [f64; 16] = {
    let mut t = [1.0f64; 16];
    let mut k = 1;
    while k < 16 {
        t[k] = t[k - 1] * 0.5;
        k += 1;
    }
    t
};

/// One mip level.
#[derive(Debug, Clone)]
struct Level {
    width: usize,
    height: usize,
    data: Vec<f32>,
}

/// Largest 16-bit texel value (texel value 1.0).
const TEXEL_MAX: f32 = 65535.0;

/// One mip level as stored for sampling: 16-bit texels (value `q / 65535`), half the memory
/// traffic of f32 at a quantisation step (1.5e-5) far below one grey level.
#[derive(Debug, Clone)]
struct Level16 {
    width: usize,
    height: usize,
    data: Vec<u16>,
}

impl Level16 {
    fn quantise(l: &Level) -> Self {
        Self {
            width: l.width,
            height: l.height,
            data: l
                .data
                .iter()
                .map(|&v| (v.clamp(0.0, 1.0) * TEXEL_MAX + 0.5) as u16)
                .collect(),
        }
    }

    /// Texel `i` (row-major) as a value in [0, 1].
    #[inline]
    fn texel(&self, i: usize) -> f32 {
        self.data[i] as f32 * (1.0 / TEXEL_MAX)
    }

    #[inline(always)]
    fn bilinear(&self, x: f64, y: f64) -> f32 {
        let xf = x - 0.5;
        let yf = y - 0.5;
        let xi = floor_i64(xf);
        let yi = floor_i64(yf);
        // The same values as `xf − fast_floor(xf)` (one float-to-integer conversion fewer).
        let ax = (xf - xi as f64) as f32;
        let ay = (yf - yi as f64) as f32;
        let (c0, c1) = (mirror(xi, self.width), mirror(xi + 1, self.width));
        let r0 = mirror(yi, self.height) * self.width;
        let r1 = mirror(yi + 1, self.height) * self.width;
        let a = self.texel(r0 + c0);
        let b = self.texel(r0 + c1);
        let c = self.texel(r1 + c0);
        let d = self.texel(r1 + c1);
        let top = a + (b - a) * ax;
        let bottom = c + (d - c) * ax;
        top + (bottom - top) * ay
    }
}

/// `⌊x⌋` without a libm call (the x86-64 baseline has no `roundsd`); valid for |x| < 2⁶³.
#[inline]
pub fn fast_floor(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

/// `⌊x⌋` as an integer, equal to `fast_floor(x) as i64`; valid for |x| < 2⁵³.
#[inline]
fn floor_i64(x: f64) -> i64 {
    let i = x as i64;
    i - ((i as f64) > x) as i64
}

/// Piecewise-linear `log2 x` for x ≥ 1 (exponent plus mantissa − 1; error < 0.09), enough to
/// pick a mip level.
#[inline]
fn fast_log2(x: f64) -> f64 {
    let bits = x.to_bits();
    let exponent = ((bits >> 52) & 0x7ff) as i64 - 1023;
    let mantissa = f64::from_bits((bits & 0x000f_ffff_ffff_ffff) | 0x3ff0_0000_0000_0000);
    exponent as f64 + (mantissa - 1.0)
}

impl Level {
    fn downsample(&self) -> Option<Level> {
        if self.width < 2 || self.height < 2 {
            return None;
        }
        let (w, h) = (self.width / 2, self.height / 2);
        let mut data = Vec::with_capacity(w * h);
        for y in 0..h {
            for x in 0..w {
                let i = 2 * y * self.width + 2 * x;
                let s = self.data[i]
                    + self.data[i + 1]
                    + self.data[i + self.width]
                    + self.data[i + self.width + 1];
                data.push(0.25 * s);
            }
        }
        Some(Level {
            width: w,
            height: h,
            data,
        })
    }
}

/// Mirrored-repeat addressing: `… 2 1 0 | 0 1 2 … w−1 | w−1 …`; `n` is a power of two, so
/// `i mod 2n` is a bit mask (two's complement makes it right for negative `i` too).
#[inline]
fn mirror(i: i64, n: usize) -> usize {
    let mask = 2 * n - 1;
    let m = (i as u64 as usize) & mask;
    // m ∈ [n, 2n) ⇔ bit n set; then 2n − 1 − m = m XOR (2n − 1) (no borrow below 2n), so
    // the reflection is a branch-free XOR with a mask.
    let flip = ((m & n) != 0) as usize;
    m ^ (flip.wrapping_neg() & mask)
}

/// A mip-mapped grey texture.
#[derive(Debug, Clone)]
pub struct Texture {
    levels: Vec<Level16>,
    /// Where it came from (file name or "noise:…").
    pub name: String,
}

impl Texture {
    fn from_level(base: Level, name: String) -> Self {
        // The pyramid is averaged in f32, then each level quantised.
        let mut levels = vec![Level16::quantise(&base)];
        let mut current = base;
        while let Some(next) = current.downsample() {
            levels.push(Level16::quantise(&next));
            current = next;
        }
        Self { levels, name }
    }

    /// Width of level 0 in texels.
    pub fn width(&self) -> usize {
        self.levels[0].width
    }

    /// Trilinear sample at level-0 texel coordinates with a footprint of `footprint` texels.
    #[inline(always)]
    pub fn sample(&self, x: f64, y: f64, footprint: f64) -> f32 {
        let lod = fast_log2(footprint.max(1.0));
        let top = (self.levels.len() - 1) as f64;
        if lod >= top {
            return self.levels[self.levels.len() - 1].texel(0);
        }
        // lod ≥ 0 here, so truncation is the floor.
        let k = lod as usize;
        // "Brilinear" blend: a single level near integer levels of detail, a linear blend
        // between them in the middle (see the module doc).
        let frac = (((lod - k as f64) - BRILINEAR_BAND) * BRILINEAR_RAMP_INV) as f32;
        let scale0 = MIP_SCALE[k];
        if frac >= 1.0 {
            return self.levels[k + 1].bilinear(x * scale0 * 0.5, y * scale0 * 0.5);
        }
        let a = self.levels[k].bilinear(x * scale0, y * scale0);
        if frac <= 0.0 {
            return a;
        }
        let b = self.levels[k + 1].bilinear(x * scale0 * 0.5, y * scale0 * 0.5);
        a + (b - a) * frac
    }

    /// Loads a photograph as a normalised grey texture.
    pub fn from_photo(path: &Path) -> Result<Self> {
        let img = image::open(path).map_err(|e| DatasetError::Image {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let mut rgb = img.to_rgb8();
        while rgb.width().max(rgb.height()) > MAX_PHOTO_SIDE {
            rgb = image::imageops::resize(
                &rgb,
                rgb.width() / 2,
                rgb.height() / 2,
                image::imageops::FilterType::Triangle,
            );
        }
        let (w, h) = (rgb.width(), rgb.height());
        if w < MIN_PHOTO_SIDE || h < MIN_PHOTO_SIDE {
            return Err(DatasetError::invalid(
                path,
                format!("photo too small for a texture ({w}x{h}, at least {MIN_PHOTO_SIDE})"),
            ));
        }
        // Power-of-two sides make the mirrored addressing a bit mask and the pyramid exact.
        let (w2, h2) = (prev_power_of_two(w), prev_power_of_two(h));
        let rgb = if (w2, h2) != (w, h) {
            image::imageops::resize(&rgb, w2, h2, image::imageops::FilterType::Triangle)
        } else {
            rgb
        };
        let (w, h) = (w2 as usize, h2 as usize);
        let mut data: Vec<f32> = rgb
            .pixels()
            .map(|p| (0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32) / 255.0)
            .collect();
        normalise(&mut data);
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        Ok(Self::from_level(
            Level {
                width: w,
                height: h,
                data,
            },
            name,
        ))
    }

    /// Tileable fractal value noise: `octaves` octaves starting at `base_cells` lattice cells per
    /// side, amplitude halving per octave, normalised like a photograph.
    pub fn noise(seed: u64, base_cells: usize, octaves: usize, name: &str) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = NOISE_SIDE;
        let mut data = vec![0.0f32; n * n];
        let mut cells = base_cells.max(1);
        let mut amplitude = 1.0f32;
        for _ in 0..octaves {
            let lattice: Vec<f32> = (0..cells * cells).map(|_| rng.random::<f32>()).collect();
            for y in 0..n {
                let fy = (y as f32 + 0.5) * cells as f32 / n as f32;
                let y0 = fy.floor() as usize;
                let ty = smooth(fy - y0 as f32);
                for x in 0..n {
                    let fx = (x as f32 + 0.5) * cells as f32 / n as f32;
                    let x0 = fx.floor() as usize;
                    let tx = smooth(fx - x0 as f32);
                    let g = |i: usize, j: usize| lattice[(j % cells) * cells + (i % cells)];
                    let top = g(x0, y0) + (g(x0 + 1, y0) - g(x0, y0)) * tx;
                    let bottom = g(x0, y0 + 1) + (g(x0 + 1, y0 + 1) - g(x0, y0 + 1)) * tx;
                    data[y * n + x] += amplitude * (top + (bottom - top) * ty);
                }
            }
            cells = (cells * 2).min(n);
            amplitude *= 0.5;
        }
        normalise(&mut data);
        Self::from_level(
            Level {
                width: n,
                height: n,
                data,
            },
            format!("noise:{name}"),
        )
    }
}

/// Largest power of two ≤ v (v ≥ 1).
fn prev_power_of_two(v: u32) -> u32 {
    1 << (31 - v.leading_zeros())
}

/// Smoothstep weight `3t² − 2t³`.
#[inline]
fn smooth(t: f32) -> f32 {
    t * t * (3.0 - 2.0 * t)
}

/// Rescales to mean [`PHOTO_MEAN`], standard deviation [`PHOTO_STD`], clamped to [0, 1].
fn normalise(data: &mut [f32]) {
    let n = data.len().max(1) as f64;
    let mean = data.iter().map(|&v| v as f64).sum::<f64>() / n;
    let var = data.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n;
    let std = var.sqrt().max(1e-6);
    for v in data.iter_mut() {
        let z = ((*v as f64 - mean) / std) as f32;
        *v = (PHOTO_MEAN + PHOTO_STD * z).clamp(0.0, 1.0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ssp_datasets::image_io::list_photos;

    #[test]
    fn mirror_addressing() {
        let v: Vec<usize> = (-3..9).map(|i| mirror(i, 4)).collect();
        assert_eq!(v, vec![2, 1, 0, 0, 1, 2, 3, 3, 2, 1, 0, 0]);
        assert_eq!(prev_power_of_two(600), 512);
        assert_eq!(prev_power_of_two(512), 512);
        for x in [-2.5, -2.0, -0.1, 0.0, 0.3, 7.0, 1e9 + 0.5] {
            assert_eq!(fast_floor(x), x.floor());
        }
        for x in [1.0f64, 1.5, 2.0, 3.0, 100.0, 1e6] {
            assert!((fast_log2(x) - x.log2()).abs() < 0.09, "{x}");
        }
    }

    #[test]
    fn mip_levels_keep_the_mean_and_blur() {
        let t = Texture::noise(7, 8, 4, "t");
        assert_eq!(t.width(), NOISE_SIDE);
        let l0 = &t.levels[0];
        let mean0: f32 =
            (0..l0.data.len()).map(|i| l0.texel(i)).sum::<f32>() / l0.data.len() as f32;
        let last = t.levels.last().unwrap().texel(0);
        assert!((mean0 - last).abs() < 0.01, "{mean0} vs {last}");
        // A large footprint returns (nearly) the mean; footprint 1 returns the texel itself.
        assert!((t.sample(10.0, 20.0, 1e6) - last).abs() < 1e-6);
        let texel = t.levels[0].texel(20 * NOISE_SIDE + 10);
        assert!((t.sample(10.5, 20.5, 1.0) - texel).abs() < 1e-6);
    }

    #[test]
    fn photo_loading_normalises() {
        let Some(dir) = ssp_testdata::shared("photos") else {
            return;
        };
        let photos = list_photos(&dir).unwrap();
        assert!(photos.len() >= 20);
        let brick = photos.iter().find(|p| p.ends_with("brick.png")).unwrap();
        let t = Texture::from_photo(brick).unwrap();
        let l0 = &t.levels[0];
        let mean: f32 = (0..l0.data.len()).map(|i| l0.texel(i)).sum::<f32>() / l0.data.len() as f32;
        assert!((mean - PHOTO_MEAN).abs() < 0.02, "{mean}");
        assert!(list_photos(Path::new("/nonexistent/photos")).is_err());
    }
}
