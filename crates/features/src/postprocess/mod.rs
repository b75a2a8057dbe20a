//! SuperPoint post-processing in plain Rust (no tch): from the network's raw maps to sorted
//! keypoints with unit descriptors.
//!
//! Inputs, for an image padded to `H8 x W8 = 8 Hc x 8 Wc` pixels:
//! * detector logits `s[c, i, j]`, `c = 0..65`, channel-major `65 x Hc x Wc`;
//! * coarse descriptors `D[i, j, :]`, cell-major `Hc x Wc x dim` (the network's `dim x Hc x Wc`
//!   map permuted, so one descriptor is contiguous).
//!
//! Steps (SuperPoint, DeTone et al. 2018, and Magic Leap's demo `SuperPointFrontend`):
//! 1. Softmax over the 65 channels of each cell: `p_c = exp(s_c - m) / sum_k exp(s_k - m)`,
//!    `m = max_k s_k`; the 65th channel ("dustbin", no keypoint in the cell) is dropped.
//! 2. Depth-to-space: channel `c = 8 r + q` of cell `(i, j)` is the probability of pixel
//!    `(y, x) = (8 i + r, 8 j + q)`.
//! 3. Threshold: candidates are pixels of the original (unpadded) image with `p >= threshold`
//!    (default 0.015).
//! 4. Greedy non-maximum suppression: candidates in decreasing score order (ties by raster
//!    index); a candidate survives if no survivor lies in the `(2r+1) x (2r+1)` square around it
//!    (radius `r` = 4, as Magic Leap's `nms_fast`).
//! 5. Border removal: drop points with `x < b`, `x >= W - b`, `y < b` or `y >= H - b` (W, H of the
//!    original image; default `b` = 4).
//! 6. Top-k by score, or, for SLAM, spatially uniform selection over a cell grid (round robin
//!    over cells: every cell's best point first, then every cell's second best, ...; a simple
//!    analogue of ORB-SLAM2's distribution of FAST corners over the image).
//! 7. Optional sub-pixel refinement by soft-argmax over log-probabilities in a 5x5 window:
//!    `x* = sum_w p_w x_w / sum_w p_w` (and likewise `y*`), i.e. the expectation of the position
//!    under `softmax(log p)`.
//! 8. Descriptors interpolated from the coarse map at the keypoint and L2-normalised:
//!    * [`Sampling::Bilinear`] — Magic Leap's convention: the demo normalises `x_n = x / (W8/2) - 1`
//!      and calls `grid_sample` with the historical `align_corners=True`, i.e. the coarse
//!      coordinate is `u = x (Wc - 1) / W8` (same for `v` with `Hc`, `H8`);
//!    * [`Sampling::Bicubic`] — cell-centred coordinates `u = (x + 0.5) / 8 - 0.5` (cell `j`'s
//!      descriptor belongs to the centre of its 8x8 block, PyTorch's `align_corners=False`
//!      convention with pixel edges at the half-integers) and Keys' cubic convolution kernel with
//!      `a = -0.75` (the kernel of PyTorch's bicubic `grid_sample`), as the SSp paper samples.
//!
//!    Both clamp sample indices to the map (PyTorch's `padding_mode="border"`).
//!
//! Implementation (for speed; 1000 keypoints in well under 5 ms on two cores, docs/RESULTS.md):
//! steps 1 and 3 are fused and run per row of cells in parallel (rayon), channel-major so that
//! every inner loop runs over the contiguous cells of one channel plane and vectorises; `exp` is
//! a branch-free range-reduced polynomial ([`exp_nonpositive`], relative error ~1e-7) instead of
//! the libm call; the full-resolution heatmap of step 2 is only built when step 7 needs it; the
//! sort of step 4 is unstable with an explicit raster-order tie-break (same order as a stable
//! sort of the raster-ordered candidates).
//!
//! Images of any size: the caller pads the image on the right and bottom to a multiple of 8 (see
//! [`padded_size`]); keypoints are only taken inside the original image, in its pixel coordinates.

use rayon::prelude::*;

use crate::error::{FeatureError, Result};
use crate::types::Keypoint;

/// Side of a SuperPoint cell in pixels (the encoder downsamples by 2^3).
pub const CELL: usize = 8;
/// Pixels per cell.
pub const CELL_PIXELS: usize = CELL * CELL;
/// Detector channels: 64 pixel positions plus the dustbin.
pub const DETECTOR_CHANNELS: usize = CELL_PIXELS + 1;
/// Default detection threshold (Magic Leap's demo `conf_thresh`).
pub const DEFAULT_THRESHOLD: f32 = 0.015;
/// Default NMS radius in pixels (Magic Leap's demo `nms_dist`).
pub const DEFAULT_NMS_RADIUS: usize = 4;
/// Default border in pixels (the default; Magic Leap's demo uses 4 as well).
pub const DEFAULT_BORDER: usize = 4;
/// Half side of the soft-argmax window (5x5).
pub const SUBPIXEL_RADIUS: usize = 2;
/// Keys' cubic-convolution parameter used by PyTorch's bicubic interpolation.
pub const BICUBIC_A: f32 = -0.75;
/// Norm floor when normalising descriptors.
const NORM_EPS: f32 = 1e-12;

/// How descriptors are interpolated from the coarse map.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Sampling {
    /// Bilinear, Magic Leap's `align_corners=True` convention.
    Bilinear,
    /// Bicubic (Keys, a = -0.75), cell-centred coordinates.
    #[default]
    Bicubic,
}

/// Spatially uniform selection over a grid of square cells.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GridSelection {
    /// Cell side in pixels.
    pub cell: usize,
}

/// Post-processing parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PostConfig {
    /// Detection threshold on the softmax probability.
    pub threshold: f32,
    /// NMS radius in pixels (0 disables NMS).
    pub nms_radius: usize,
    /// Border in pixels where points are dropped.
    pub border: usize,
    /// Keep at most this many points (after NMS and border removal).
    pub top_k: Option<usize>,
    /// Soft-argmax sub-pixel refinement.
    pub subpixel: bool,
    /// Descriptor interpolation.
    pub sampling: Sampling,
    /// Uniform selection instead of plain top-k (needs `top_k`).
    pub grid: Option<GridSelection>,
}

impl Default for PostConfig {
    fn default() -> Self {
        Self {
            threshold: DEFAULT_THRESHOLD,
            nms_radius: DEFAULT_NMS_RADIUS,
            border: DEFAULT_BORDER,
            top_k: None,
            subpixel: false,
            sampling: Sampling::default(),
            grid: None,
        }
    }
}

impl PostConfig {
    /// Checks ranges.
    pub fn validate(&self) -> Result<()> {
        if !(self.threshold.is_finite() && (0.0..=1.0).contains(&self.threshold)) {
            return Err(FeatureError::InvalidConfig {
                name: "threshold",
                value: self.threshold.to_string(),
                reason: "must be a probability in [0, 1]".into(),
            });
        }
        if let Some(g) = self.grid {
            if g.cell == 0 {
                return Err(FeatureError::InvalidConfig {
                    name: "grid cell",
                    value: "0".into(),
                    reason: "must be at least 1 pixel".into(),
                });
            }
            if self.top_k.is_none() {
                return Err(FeatureError::InvalidConfig {
                    name: "grid",
                    value: format!("{}", g.cell),
                    reason: "uniform grid selection needs top_k".into(),
                });
            }
        }
        Ok(())
    }
}

/// Size `(W8, H8)` an image of `width x height` is padded to (next multiple of 8, on the right
/// and bottom).
pub fn padded_size(width: usize, height: usize) -> (usize, usize) {
    (width.div_ceil(CELL) * CELL, height.div_ceil(CELL) * CELL)
}

/// The network's raw output for one image, as plain arrays.
#[derive(Debug, Clone, PartialEq)]
pub struct RawMaps {
    /// Cells per column (`H8 / 8`).
    pub hc: usize,
    /// Cells per row (`W8 / 8`).
    pub wc: usize,
    /// Detector logits, `65 x hc x wc`.
    pub logits: Vec<f32>,
    /// Descriptor length.
    pub dim: usize,
    /// Coarse descriptors, `hc x wc x dim`.
    pub descriptors: Vec<f32>,
}

impl RawMaps {
    fn check(&self) -> Result<()> {
        let cells = self.hc * self.wc;
        if self.logits.len() != DETECTOR_CHANNELS * cells
            || self.descriptors.len() != self.dim * cells
        {
            return Err(FeatureError::InvalidConfig {
                name: "raw maps",
                value: format!(
                    "{} logits, {} descriptor values",
                    self.logits.len(),
                    self.descriptors.len()
                ),
                reason: format!(
                    "expected {} and {} for {}x{} cells",
                    DETECTOR_CHANNELS * cells,
                    self.dim * cells,
                    self.hc,
                    self.wc
                ),
            });
        }
        Ok(())
    }
}

/// `log2(e)`.
const LOG2_E: f32 = std::f32::consts::LOG2_E;
/// `ln(2)` split in a high part exact in f32 and a low correction (Cody & Waite range
/// reduction, as in Cephes' `expf`).
const LN2_HI: f32 = 0.693_359_4;
/// Low part of `ln(2)`.
const LN2_LO: f32 = -2.121_944_4e-4;
/// `1.5 * 2^23`: adding and subtracting it rounds an f32 of magnitude < 2^22 to an integer.
const ROUND_MAGIC: f32 = 12_582_912.0;
/// Below this `exp` leaves f32's normal range (`exp(-87) ~ 1.6e-38`); inputs are clamped to it.
const EXP_MIN_ARG: f32 = -87.0;
/// f32 exponent bias.
const F32_BIAS: i32 = 127;
/// f32 mantissa bits.
const F32_MANTISSA_BITS: u32 = 23;

/// `exp(x)` for `x <= 0` (softmax arguments `s - max`), branch-free so that the channel loops
/// vectorise: `x = n ln2 + r` with `n = round(x / ln2)`, `|r| <= ln2 / 2`, then
/// `exp(x) = 2^n exp(r)` with `exp(r)` by its Taylor polynomial of degree 7 (truncation error
/// `|r|^8 / 8! < 5e-9` relative) and `2^n` written into the exponent bits. Relative error about
/// 1e-7, as `f32::exp`; arguments below -87 give `exp(-87)` (the probability is then ~0 anyway).
#[inline(always)]
fn exp_nonpositive(x: f32) -> f32 {
    let x = x.max(EXP_MIN_ARG);
    let t = x * LOG2_E + ROUND_MAGIC;
    let n = t - ROUND_MAGIC;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    // `n` is an integer in [-126, 0]: its value sits in the low mantissa bits of `t`. (Wrapping
    // integer ops: no overflow is possible, and without overflow checks the loop vectorises in
    // debug builds too.)
    let ni = (t.to_bits() as i32).wrapping_sub(ROUND_MAGIC.to_bits() as i32);
    p * f32::from_bits((ni.wrapping_add(F32_BIAS) as u32) << F32_MANTISSA_BITS)
}

/// Scratch rows of [`cell_row_softmax`]: maxima, sums, dustbin exponentials.
const SCRATCH_ROWS: usize = 3;

/// `dst[j] = exp(v[j] - m[j])` (`m[j] >= v[j]`), in a plain indexed loop that vectorises.
fn exp_of_difference(dst: &mut [f32], v: &[f32], m: &[f32]) {
    let n = dst.len().min(v.len()).min(m.len());
    let (dst, v, m) = (&mut dst[..n], &v[..n], &m[..n]);
    for j in 0..n {
        dst[j] = exp_nonpositive(v[j] - m[j]);
    }
}

/// Steps 1 for one row of cells `i`: `probs[c * wc + j]` = softmax probability of channel
/// `c < 64` of cell `(i, j)` (channel-major within the row, so every loop runs over the `wc`
/// contiguous cells of one channel plane and vectorises). `scratch` holds `3 wc` floats.
fn cell_row_softmax(
    logits: &[f32],
    plane: usize,
    wc: usize,
    i: usize,
    probs: &mut [f32],
    scratch: &mut [f32],
) {
    let base = i * wc;
    let (m, rest) = scratch.split_at_mut(wc);
    let (sum, dust) = rest.split_at_mut(wc);
    m.copy_from_slice(&logits[base..base + wc]);
    for c in 1..DETECTOR_CHANNELS {
        let row = &logits[c * plane + base..c * plane + base + wc];
        m.iter_mut().zip(row).for_each(|(m, &v)| *m = m.max(v));
    }
    sum.fill(0.0);
    for c in 0..DETECTOR_CHANNELS {
        let row = &logits[c * plane + base..c * plane + base + wc];
        // The dustbin's exponentials only enter the sums.
        let dst = if c < CELL_PIXELS {
            &mut probs[c * wc..(c + 1) * wc]
        } else {
            &mut *dust
        };
        exp_of_difference(dst, row, m);
        sum.iter_mut().zip(dst.iter()).for_each(|(s, &e)| *s += e);
    }
    sum.iter_mut().for_each(|s| *s = 1.0 / *s);
    for c in 0..CELL_PIXELS {
        probs[c * wc..(c + 1) * wc]
            .iter_mut()
            .zip(sum.iter())
            .for_each(|(p, &inv)| *p *= inv);
    }
}

/// Step 2 for one row of cells: writes the `8 x W8` band of the heatmap.
fn depth_to_space(probs: &[f32], wc: usize, band: &mut [f32]) {
    let w8 = wc * CELL;
    for r in 0..CELL {
        for q in 0..CELL {
            let src = &probs[(r * CELL + q) * wc..(r * CELL + q + 1) * wc];
            for (j, &p) in src.iter().enumerate() {
                band[r * w8 + j * CELL + q] = p;
            }
        }
    }
}

/// Steps 1-2: the `H8 x W8` probability map (row-major) from `65 x hc x wc` logits.
pub fn heatmap(logits: &[f32], hc: usize, wc: usize) -> Vec<f32> {
    let w8 = wc * CELL;
    let plane = hc * wc;
    let mut heat = vec![0.0f32; hc * CELL * w8];
    if logits.len() < DETECTOR_CHANNELS * plane {
        return heat;
    }
    heat.par_chunks_mut(CELL * w8).enumerate().for_each_init(
        || {
            (
                vec![0.0f32; CELL_PIXELS * wc],
                vec![0.0f32; SCRATCH_ROWS * wc],
            )
        },
        |(probs, scratch), (i, band)| {
            cell_row_softmax(logits, plane, wc, i, probs, scratch);
            depth_to_space(probs, wc, band);
        },
    );
    heat
}

/// A candidate pixel.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Candidate {
    x: usize,
    y: usize,
    score: f32,
}

/// Steps 1 and 3 fused, per row of cells in parallel: softmax, then the pixels of the original
/// `width x height` image with `p >= threshold`, without building the heatmap.
fn candidates(
    logits: &[f32],
    hc: usize,
    wc: usize,
    width: usize,
    height: usize,
    threshold: f32,
) -> Vec<Candidate> {
    let plane = hc * wc;
    let rows = height.div_ceil(CELL).min(hc);
    let per_row: Vec<Vec<Candidate>> = (0..rows)
        .into_par_iter()
        .map_init(
            || {
                (
                    vec![0.0f32; CELL_PIXELS * wc],
                    vec![0.0f32; SCRATCH_ROWS * wc],
                )
            },
            |(probs, scratch), i| {
                cell_row_softmax(logits, plane, wc, i, probs, scratch);
                let mut out = Vec::new();
                for c in 0..CELL_PIXELS {
                    let y = i * CELL + c / CELL;
                    if y >= height {
                        break;
                    }
                    let q = c % CELL;
                    // Cells whose pixel column `8 j + q` lies inside the image.
                    let cols = width.saturating_sub(q).div_ceil(CELL).min(wc);
                    for (j, &p) in probs[c * wc..c * wc + cols].iter().enumerate() {
                        if p >= threshold {
                            out.push(Candidate {
                                x: j * CELL + q,
                                y,
                                score: p,
                            });
                        }
                    }
                }
                out
            },
        )
        .collect();
    per_row.concat()
}

/// Step 4: greedy NMS of candidates inside `width x height`. Returned in decreasing score
/// order, ties in raster order.
fn suppress(
    mut cands: Vec<Candidate>,
    width: usize,
    height: usize,
    radius: usize,
) -> Vec<Candidate> {
    cands.sort_unstable_by(|a, b| {
        b.score
            .total_cmp(&a.score)
            .then((a.y, a.x).cmp(&(b.y, b.x)))
    });
    if radius == 0 {
        return cands;
    }
    const FREE: u8 = 0;
    const CANDIDATE: u8 = 1;
    const SUPPRESSED: u8 = 2;
    let mut grid = vec![FREE; width * height];
    for c in &cands {
        grid[c.y * width + c.x] = CANDIDATE;
    }
    let mut kept = Vec::with_capacity(cands.len() / 4);
    for c in cands {
        if grid[c.y * width + c.x] != CANDIDATE {
            continue;
        }
        kept.push(c);
        let (x0, x1) = (c.x.saturating_sub(radius), (c.x + radius).min(width - 1));
        let (y0, y1) = (c.y.saturating_sub(radius), (c.y + radius).min(height - 1));
        for y in y0..=y1 {
            grid[y * width + x0..=y * width + x1].fill(SUPPRESSED);
        }
    }
    kept
}

/// Step 6, uniform variant: round robin over grid cells, result in decreasing score order.
fn select_uniform(
    sorted: Vec<Candidate>,
    k: usize,
    cell: usize,
    width: usize,
    height: usize,
) -> Vec<Candidate> {
    if sorted.len() <= k {
        return sorted;
    }
    let (gw, gh) = (width.div_ceil(cell), height.div_ceil(cell));
    let mut buckets: Vec<Vec<Candidate>> = vec![Vec::new(); gw * gh];
    for c in sorted {
        buckets[(c.y / cell) * gw + c.x / cell].push(c);
    }
    let mut out = Vec::with_capacity(k);
    let mut round = 0;
    while out.len() < k {
        let mut this_round: Vec<Candidate> = buckets
            .iter()
            .filter_map(|b| b.get(round).copied())
            .collect();
        if this_round.is_empty() {
            break;
        }
        this_round.sort_by(|a, b| b.score.total_cmp(&a.score));
        let take = (k - out.len()).min(this_round.len());
        out.extend_from_slice(&this_round[..take]);
        round += 1;
    }
    out.sort_by(|a, b| b.score.total_cmp(&a.score));
    out
}

/// Step 7: probability-weighted mean position in the 5x5 window (clipped to the image).
fn refine(heat: &[f32], w8: usize, width: usize, height: usize, c: &Candidate) -> (f32, f32) {
    let r = SUBPIXEL_RADIUS;
    let (x0, x1) = (c.x.saturating_sub(r), (c.x + r).min(width - 1));
    let (y0, y1) = (c.y.saturating_sub(r), (c.y + r).min(height - 1));
    let (mut sw, mut sx, mut sy) = (0.0f32, 0.0f32, 0.0f32);
    for y in y0..=y1 {
        for x in x0..=x1 {
            let p = heat[y * w8 + x];
            sw += p;
            sx += p * x as f32;
            sy += p * y as f32;
        }
    }
    if sw > 0.0 {
        (sx / sw, sy / sw)
    } else {
        (c.x as f32, c.y as f32)
    }
}

/// Keys' cubic convolution weights for the 4 taps at offsets -1, 0, 1, 2 from `floor(t)`, for
/// fractional part `f`.
fn cubic_weights(f: f32) -> [f32; 4] {
    let a = BICUBIC_A;
    let near = |t: f32| ((a + 2.0) * t - (a + 3.0)) * t * t + 1.0;
    let far = |t: f32| ((a * t - 5.0 * a) * t + 8.0 * a) * t - 4.0 * a;
    [far(f + 1.0), near(f), near(1.0 - f), far(2.0 - f)]
}

/// Step 8: descriptors at `points` (pixel coordinates of the padded image), `N x dim`,
/// L2-normalised.
pub fn sample_descriptors(
    raw: &RawMaps,
    points: &[(f32, f32)],
    sampling: Sampling,
) -> Result<Vec<f32>> {
    raw.check()?;
    let (hc, wc, dim) = (raw.hc, raw.wc, raw.dim);
    let map = &raw.descriptors;
    let mut out = vec![0.0f32; points.len() * dim];
    if dim == 0 || hc == 0 || wc == 0 {
        return Ok(out);
    }
    let clamp_i = |i: isize, n: usize| i.clamp(0, n as isize - 1) as usize;
    out.par_chunks_mut(dim)
        .zip(points.par_iter())
        .for_each(|(d, &(x, y))| {
            match sampling {
                Sampling::Bilinear => {
                    let u =
                        (x * (wc as f32 - 1.0) / (wc * CELL) as f32).clamp(0.0, wc as f32 - 1.0);
                    let v =
                        (y * (hc as f32 - 1.0) / (hc * CELL) as f32).clamp(0.0, hc as f32 - 1.0);
                    let (u0, v0) = (u.floor() as usize, v.floor() as usize);
                    let (u1, v1) = ((u0 + 1).min(wc - 1), (v0 + 1).min(hc - 1));
                    let (fu, fv) = (u - u0 as f32, v - v0 as f32);
                    let taps = [
                        ((1.0 - fu) * (1.0 - fv), v0 * wc + u0),
                        (fu * (1.0 - fv), v0 * wc + u1),
                        ((1.0 - fu) * fv, v1 * wc + u0),
                        (fu * fv, v1 * wc + u1),
                    ];
                    for (w, cell) in taps {
                        let src = &map[cell * dim..(cell + 1) * dim];
                        d.iter_mut().zip(src).for_each(|(o, s)| *o += w * s);
                    }
                }
                Sampling::Bicubic => {
                    let u = (x + 0.5) / CELL as f32 - 0.5;
                    let v = (y + 0.5) / CELL as f32 - 0.5;
                    let (uf, vf) = (u.floor(), v.floor());
                    let (wu, wv) = (cubic_weights(u - uf), cubic_weights(v - vf));
                    for (a, wva) in wv.iter().enumerate() {
                        let row = clamp_i(vf as isize - 1 + a as isize, hc);
                        for (b, wub) in wu.iter().enumerate() {
                            let col = clamp_i(uf as isize - 1 + b as isize, wc);
                            let w = wva * wub;
                            let cell = row * wc + col;
                            let src = &map[cell * dim..(cell + 1) * dim];
                            d.iter_mut().zip(src).for_each(|(o, s)| *o += w * s);
                        }
                    }
                }
            }
            let n = d.iter().map(|v| v * v).sum::<f32>().sqrt().max(NORM_EPS);
            d.iter_mut().for_each(|v| *v /= n);
        });
    Ok(out)
}

/// Steps 1-8: keypoints (decreasing score) and their `N x dim` descriptors for an image of
/// `width x height` whose padded raw maps are `raw`.
pub fn postprocess(
    raw: &RawMaps,
    width: usize,
    height: usize,
    cfg: &PostConfig,
) -> Result<(Vec<Keypoint>, Vec<f32>)> {
    cfg.validate()?;
    raw.check()?;
    let (w8, h8) = (raw.wc * CELL, raw.hc * CELL);
    if width > w8 || height > h8 {
        return Err(FeatureError::InvalidConfig {
            name: "image size",
            value: format!("{width}x{height}"),
            reason: format!("larger than the network maps ({w8}x{h8})"),
        });
    }
    if width == 0 || height == 0 {
        return Ok((Vec::new(), Vec::new()));
    }
    let cands = candidates(&raw.logits, raw.hc, raw.wc, width, height, cfg.threshold);
    let mut kept = suppress(cands, width, height, cfg.nms_radius);
    let b = cfg.border;
    kept.retain(|c| c.x >= b && c.y >= b && c.x + b < width && c.y + b < height);
    if let Some(k) = cfg.top_k {
        kept = match cfg.grid {
            Some(g) => select_uniform(kept, k, g.cell, width, height),
            None => {
                kept.truncate(k);
                kept
            }
        };
    }
    // The heatmap is only built when the sub-pixel refinement needs its 5x5 windows.
    let heat = cfg.subpixel.then(|| heatmap(&raw.logits, raw.hc, raw.wc));
    let points: Vec<(f32, f32)> = kept
        .iter()
        .map(|c| match &heat {
            Some(heat) => refine(heat, w8, width, height, c),
            None => (c.x as f32, c.y as f32),
        })
        .collect();
    let desc = sample_descriptors(raw, &points, cfg.sampling)?;
    let keypoints = kept
        .iter()
        .zip(&points)
        .map(|(c, &(x, y))| Keypoint {
            x,
            y,
            score: c.score,
            octave: 0,
            class: None,
        })
        .collect();
    Ok((keypoints, desc))
}

#[cfg(test)]
mod tests;
