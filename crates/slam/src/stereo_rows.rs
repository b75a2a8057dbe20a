//! Stereo matches from the left keypoints alone: each left keypoint is searched for in the right
//! *image* along its rectified row, so the network runs once per stereo frame (the left image)
//! instead of twice as [`crate::frame::stereo_match`] needs (right keypoints and descriptors).
//!
//! **Search.** A left keypoint `(u, v)` is taken at the pixel `(x_l, y) = (round u, round v)`.
//! Its `(2w+1)²` patch `P` (`w` = [`RowStereoOptions::half_window`]) is compared with the right
//! patches `Q(x_r)` centred at `(x_r, y)` for every integer disparity `d = x_l − x_r` in
//! `[0, d_max]`, `d_max = ⌊min(fx, bf / z_min)⌋` (`z_min` = [`RowStereoOptions::min_depth`];
//! `fx` is ORB-SLAM2's bound, depth ≥ one baseline), cut to the columns where the right patch
//! lies inside the image.
//!
//! **Cost** ([`PatchCost`]), `n = (2w+1)²`, `μ` a patch's mean, `σ` its standard deviation:
//! - `CentreSad` (ORB-SLAM2's brightness-normalised SAD): `c = (1/n) Σ |(P − P₀) − (Q − Q₀)|`,
//!   `P₀`, `Q₀` the centre pixels;
//! - `MeanSad`: `c = (1/n) Σ |(P − μ_P) − (Q − μ_Q)|` (offset invariant, and not thrown by the
//!   noise of a single centre pixel);
//! - `Zncc`: `c = 1 − ρ`, `ρ = Σ (P − μ_P)(Q − μ_Q) / (n σ_P σ_Q)` (gain and offset invariant;
//!   `ρ = 0` when a `σ` is 0).
//!
//! The right image's `μ_Q` and `σ_Q` are box filters computed once per image pair, so a
//! candidate costs `n` absolute differences (SAD) or multiply-adds (ZNCC, since
//! `Σ (P − μ_P)(Q − μ_Q) = Σ (P − μ_P) Q`), summed for blocks of consecutive candidates at
//! once; the keypoints are spread over the rayon pool.
//!
//! **Acceptance.** Let `d*` be the disparity of the smallest cost `c₀` and `c₂` the smallest
//! cost at `|d − d*| > e` (`e` = [`RowStereoOptions::uniqueness_exclusion`]). A match is kept
//! when all of these hold:
//! - texture: `σ_P ≥` [`RowStereoOptions::min_texture`] (flat patches have no defined match);
//! - uniqueness: `c₀ < r · c₂` (`r` = [`RowStereoOptions::uniqueness_ratio`]; rejects
//!   repeated structure and weak texture, where a second, distinct minimum is nearly as good);
//!   a search with no candidate beyond `e` is rejected;
//! - border: `d*` is not at either end of the searched range (the true minimum may lie
//!   outside, and the sub-pixel fit needs both neighbours);
//! - left–right consistency (optional, [`RowStereoOptions::left_right_check`]): searching the
//!   right patch `Q(x_l − d*)` along the left row over the same disparities finds its best
//!   match within one pixel of `x_l`;
//! - sub-pixel offset `|δ| < 1` (below);
//! - robust cut (ORB-SLAM2's): `c* ≤ k · median(c*)` over the frame's matches (`k` =
//!   [`RowStereoOptions::outlier_factor`], ORB-SLAM2's `1.5 · 1.4`), where `c*` is the cost at
//!   the sub-pixel match, `P` against `Q` resampled linearly at `x_r* + δ`. ORB-SLAM2 cuts on
//!   `c₀`, which also grows with the fractional part of the disparity (the patches are up to
//!   half a pixel apart at the integer minimum) and so cut good matches near half-pixel
//!   disparities.
//!
//! **Sub-pixel** ([`SubPixelFit`]). From the costs `c₋, c₀, c₊` at `x_r* − 1, x_r*, x_r* + 1`
//! the minimum lies at `x_r* + δ`, with
//! - a parabola (ORB-SLAM2, [`crate::frame`]): `δ = (c₋ − c₊) / (2(c₋ + c₊ − 2c₀))`, exact for
//!   a quadratic cost (`1 − ZNCC`, SSD);
//! - two lines of opposite slopes (Shimizu & Okutomi's equiangular fit):
//!   `δ = (c₋ − c₊) / (2 (max(c₋, c₊) − c₀))`, exact for a V-shaped cost (SAD), where the
//!   parabola is biased towards whole pixels.
//!
//! The disparity `d = x_l − (x_r* + δ)` is that of the pixel `x_l`; taking it as constant over
//! the keypoint's sub-pixel offset, `u_right = u − d` and the depth is `z = bf / d`.
//!
//! The defaults ([`RowStereoOptions::default`]) were chosen on rendered KITTI-like frames
//! against their ground-truth depth and on two real KITTI-size pairs, with
//! `crates/slam/examples/stereo_rows_eval.rs`.

use crate::descriptor::Keypoint;
use crate::map::StereoMatch;
use crate::{Result, SlamError};
use rayon::prelude::*;
use ssp_features::GrayImage;
use ssp_geometry::StereoRig;

/// The patch dissimilarity along the row (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PatchCost {
    /// ORB-SLAM2's SAD of patches less their centre pixel.
    CentreSad,
    /// SAD of patches less their mean.
    MeanSad,
    /// One minus the zero-mean normalised cross-correlation.
    Zncc,
}

/// The curve through the three costs around the integer minimum that places it to sub-pixel
/// precision (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SubPixelFit {
    /// A parabola (ORB-SLAM2; exact for a quadratic cost such as SSD or `1 − ZNCC`).
    Parabola,
    /// Two lines of opposite slopes (exact for a V-shaped cost such as SAD; Shimizu & Okutomi's
    /// equiangular fit).
    Equiangular,
}

/// Options of [`stereo_by_rows`]. The defaults and the measurements behind them are in
/// [`RowStereoOptions::default`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RowStereoOptions {
    /// The patch cost.
    pub cost: PatchCost,
    /// Half side `w` of the `(2w+1)²` patch (ORB-SLAM2: 5).
    pub half_window: usize,
    /// Smallest depth searched (metres): the largest disparity is `min(fx, bf / min_depth)`.
    pub min_depth: f64,
    /// Smallest standard deviation of the left patch (intensities in `[0, 1]`).
    pub min_texture: f32,
    /// The best cost must be below this fraction of the best cost outside the exclusion zone.
    pub uniqueness_ratio: f32,
    /// Half width (pixels) of the zone around the best disparity ignored by the uniqueness
    /// test (the cost rises smoothly around a true minimum).
    pub uniqueness_exclusion: usize,
    /// The sub-pixel fit.
    pub sub_pixel: SubPixelFit,
    /// Search back from the right image and require the same match within one pixel.
    pub left_right_check: bool,
    /// Matches with a cost above this multiple of the frame's median cost are dropped
    /// (ORB-SLAM2: `1.5 · 1.4`); `None` keeps them.
    pub outlier_factor: Option<f32>,
}

impl Default for RowStereoOptions {
    /// Mean-subtracted SAD over 11x11 patches (ORB-SLAM2's window), the equiangular sub-pixel
    /// fit, depths from 1 m, uniqueness ratio 0.8 outside ±2 px, ORB-SLAM2's robust cut
    /// (2.1 x median), no left-right check, a texture floor of 2 grey levels (σ).
    ///
    /// Measured (`examples/stereo_rows_eval.rs --sweep`: 20 rendered KITTI-like frames, ~1900
    /// SuperPoint keypoints each, against ground-truth depth; the real KITTI 06 and slambook2
    /// pairs): the mean-subtracted SAD keeps 18 % more matches than ZNCC for as many correct
    /// (96.4 % vs 94.7 % within 5 % depth) and agrees better with slambook2's dense map (97.0 % vs
    /// 94.9 % within 2 px); ORB-SLAM2's centre-pixel SAD is less precise (median disparity error
    /// 0.19 px vs 0.06). The equiangular fit cuts the median error of the parabola on SAD by a
    /// third (0.057 vs 0.089 px). A ratio of 0.8 instead of 0.9 costs 2 % of the matches and
    /// removes most wrong ones on the real pairs (slambook2: 97.0 % vs 92.8 % within 2 px); the
    /// robust cut removes 18 % of the matches and almost 60 % of the wrong ones. The left-right
    /// check gains 0.5 % correct matches for 70 % more time; 9x9 patches are as good on these
    /// frames and 25 % faster. `d_max = bf / 1 m` (386 px at KITTI) rather than ORB-SLAM2's `fx`
    /// (719 px): no accuracy change here and a quarter less time; points nearer than 1 m (two
    /// baselines) get no depth.
    fn default() -> Self {
        Self {
            cost: PatchCost::MeanSad,
            half_window: 5,
            min_depth: 1.0,
            min_texture: 2.0 / 255.0,
            uniqueness_ratio: 0.8,
            uniqueness_exclusion: 2,
            sub_pixel: SubPixelFit::Equiangular,
            left_right_check: false,
            outlier_factor: Some(crate::frame::SAD_OUTLIER_FACTOR),
        }
    }
}

impl RowStereoOptions {
    /// Checks the ranges: a [`SlamError::Config`] names the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |field: &'static str, value: String, reason: &'static str| {
            Err(SlamError::Config {
                field,
                value,
                reason,
            })
        };
        if !(1..=32).contains(&self.half_window) {
            return bad(
                "half_window",
                self.half_window.to_string(),
                "must be in 1..=32",
            );
        }
        if !(self.min_depth.is_finite() && self.min_depth > 0.0) {
            return bad("min_depth", self.min_depth.to_string(), "must be positive");
        }
        if !(self.min_texture.is_finite() && self.min_texture >= 0.0) {
            return bad(
                "min_texture",
                self.min_texture.to_string(),
                "must be finite and ≥ 0",
            );
        }
        if !(self.uniqueness_ratio > 0.0 && self.uniqueness_ratio <= 1.0) {
            return bad(
                "uniqueness_ratio",
                self.uniqueness_ratio.to_string(),
                "must be in (0, 1]",
            );
        }
        if let Some(k) = self.outlier_factor {
            if !(k.is_finite() && k > 0.0) {
                return bad("outlier_factor", k.to_string(), "must be positive");
            }
        }
        Ok(())
    }
}

/// Box-filtered patch statistics of one image: per pixel, the mean and (when asked for) the
/// standard deviation of the `(2w+1)²` patch centred there (zero where the patch leaves the
/// image), row-major.
struct PatchStats {
    mean: Vec<f32>,
    std: Option<Vec<f32>>,
}

/// Rows of [`PatchStats`] computed by one task.
const STATS_ROWS_PER_TASK: usize = 32;

impl PatchStats {
    /// Running sums, down the columns then along the rows, in `f64` (no drift).
    fn new(image: &GrayImage, w: usize, with_std: bool) -> Self {
        let (width, height) = (image.width(), image.height());
        let data = image.data();
        let side = 2 * w + 1;
        let n = (side * side) as f64;
        let blocks: Vec<(Vec<f32>, Vec<f32>)> = (0..height.div_ceil(STATS_ROWS_PER_TASK))
            .into_par_iter()
            .map(|block| {
                let y0 = block * STATS_ROWS_PER_TASK;
                let y1 = (y0 + STATS_ROWS_PER_TASK).min(height);
                let mut mean = vec![0.0_f32; (y1 - y0) * width];
                let mut std = vec![0.0_f32; if with_std { mean.len() } else { 0 }];
                let mut col_sum = vec![0.0_f64; width];
                let mut col_sq = vec![0.0_f64; width];
                let mut started = false;
                let row = |y: usize| &data[y * width..(y + 1) * width];
                for y in y0..y1 {
                    if y < w || y + w >= height || width < side {
                        continue;
                    }
                    if started {
                        let (added, removed) = (row(y + w), row(y - w - 1));
                        for (x, (&a, &r)) in added.iter().zip(removed).enumerate() {
                            let (a, r) = (f64::from(a), f64::from(r));
                            col_sum[x] += a - r;
                            col_sq[x] += a * a - r * r;
                        }
                    } else {
                        for yy in y - w..=y + w {
                            for (x, &v) in row(yy).iter().enumerate() {
                                let v = f64::from(v);
                                col_sum[x] += v;
                                col_sq[x] += v * v;
                            }
                        }
                        started = true;
                    }
                    let out = (y - y0) * width;
                    let (mut acc, mut acc_sq) = (0.0, 0.0);
                    for x in 0..side {
                        acc += col_sum[x];
                        acc_sq += col_sq[x];
                    }
                    for x in w..width - w {
                        if x > w {
                            acc += col_sum[x + w] - col_sum[x - w - 1];
                            acc_sq += col_sq[x + w] - col_sq[x - w - 1];
                        }
                        let mu = acc / n;
                        mean[out + x] = mu as f32;
                        if with_std {
                            std[out + x] = (acc_sq / n - mu * mu).max(0.0).sqrt() as f32;
                        }
                    }
                }
                (mean, std)
            })
            .collect();
        let mut mean = Vec::with_capacity(width * height);
        let mut std = Vec::with_capacity(if with_std { width * height } else { 0 });
        for (m, s) in blocks {
            mean.extend_from_slice(&m);
            std.extend_from_slice(&s);
        }
        Self {
            mean,
            std: with_std.then_some(std),
        }
    }
}

/// An image with the patch statistics a search in it needs.
struct View<'a> {
    image: &'a GrayImage,
    stats: PatchStats,
}

/// A patch normalised for the cost: `P − P₀` (centre SAD), `P − μ` (mean SAD, ZNCC), row-major,
/// with its standard deviation.
struct Patch {
    values: Vec<f32>,
    std: f32,
}

fn patch(image: &GrayImage, x: usize, y: usize, w: usize, cost: PatchCost) -> Patch {
    let width = image.width();
    let data = image.data();
    let mut values = Vec::with_capacity((2 * w + 1) * (2 * w + 1));
    for yy in y - w..=y + w {
        values.extend_from_slice(&data[yy * width + x - w..=yy * width + x + w]);
    }
    let n = values.len() as f32;
    let mean = values.iter().sum::<f32>() / n;
    let variance = values.iter().map(|&v| (v - mean) * (v - mean)).sum::<f32>() / n;
    let offset = match cost {
        PatchCost::CentreSad => data[y * width + x],
        PatchCost::MeanSad | PatchCost::Zncc => mean,
    };
    for v in &mut values {
        *v -= offset;
    }
    Patch {
        values,
        std: variance.sqrt(),
    }
}

/// The cost of `patch` against the target patch at the sub-pixel column `x + δ` (`|δ| < 1`,
/// the target resampled linearly between `x` and `x ± 1`, both inside the image).
fn resampled_cost(
    patch: &Patch,
    target: &View<'_>,
    x: usize,
    y: usize,
    delta: f64,
    w: usize,
    cost: PatchCost,
) -> f32 {
    let width = target.image.width();
    let data = target.image.data();
    let f = delta.abs() as f32;
    let neighbour = if delta >= 0.0 { x + 1 } else { x - 1 };
    let mut q = Vec::with_capacity(patch.values.len());
    for yy in y - w..=y + w {
        let row = yy * width;
        for dx in 0..=2 * w {
            let a = data[row + x + dx - w];
            let b = data[row + neighbour + dx - w];
            q.push((1.0 - f) * a + f * b);
        }
    }
    let n = q.len() as f32;
    let mean = q.iter().sum::<f32>() / n;
    match cost {
        PatchCost::CentreSad | PatchCost::MeanSad => {
            let offset = if cost == PatchCost::CentreSad {
                q[q.len() / 2]
            } else {
                mean
            };
            patch
                .values
                .iter()
                .zip(&q)
                .map(|(&p, &v)| (p - (v - offset)).abs())
                .sum::<f32>()
                / n
        }
        PatchCost::Zncc => {
            let (mut cross, mut var) = (0.0_f32, 0.0_f32);
            for (&p, &v) in patch.values.iter().zip(&q) {
                cross += p * (v - mean);
                var += (v - mean) * (v - mean);
            }
            let denominator = n * patch.std * (var / n).sqrt();
            if denominator > f32::EPSILON {
                1.0 - cross / denominator
            } else {
                1.0
            }
        }
    }
}

/// Costs of `patch` against the patches of `target` centred at `(x, y)` for `x` in
/// `x_lo..=x_hi` (all inside the image), written to `costs[x − x_lo]`.
#[allow(clippy::too_many_arguments)]
fn row_costs(
    patch: &Patch,
    target: &View<'_>,
    y: usize,
    x_lo: usize,
    x_hi: usize,
    w: usize,
    cost: PatchCost,
    costs: &mut Vec<f32>,
) {
    let width = target.image.width();
    let data = target.image.data();
    let count = x_hi - x_lo + 1;
    costs.clear();
    costs.resize(count, 0.0);
    let side = 2 * w + 1;
    let centre_row = y * width;
    // The per-candidate offset subtracted from the target patch.
    let offsets: &[f32] = match cost {
        PatchCost::CentreSad => &data[centre_row + x_lo..=centre_row + x_hi],
        PatchCost::MeanSad => &target.stats.mean[centre_row + x_lo..=centre_row + x_hi],
        PatchCost::Zncc => &[],
    };
    match cost {
        PatchCost::Zncc => accumulate(patch, data, width, y, x_lo, w, &[], costs, |a, b, _| a * b),
        PatchCost::CentreSad | PatchCost::MeanSad => {
            accumulate(patch, data, width, y, x_lo, w, offsets, costs, |a, b, o| {
                (a - b + o).abs()
            })
        }
    }
    let n = (side * side) as f32;
    match cost {
        PatchCost::Zncc => {
            let Some(std) = &target.stats.std else {
                costs.fill(1.0);
                return;
            };
            let stds = &std[centre_row + x_lo..=centre_row + x_hi];
            for (c, &s) in costs.iter_mut().zip(stds) {
                let denominator = n * patch.std * s;
                let rho = if denominator > f32::EPSILON {
                    *c / denominator
                } else {
                    0.0
                };
                *c = 1.0 - rho;
            }
        }
        PatchCost::CentreSad | PatchCost::MeanSad => {
            for c in costs.iter_mut() {
                *c /= n;
            }
        }
    }
}

/// Candidates whose costs are summed together in registers.
const BLOCK: usize = 16;

/// `costs[k] = Σ_{dy,dx} term(P(dx, dy), T(x_lo + k + dx − w, y + dy − w), offsets[k])` over
/// the patch; `offsets` is empty or as long as `costs`. Blocks of [`BLOCK`] candidates keep
/// their sums in registers over the whole patch; the remainder is summed in place.
#[allow(clippy::too_many_arguments)]
fn accumulate(
    patch: &Patch,
    data: &[f32],
    width: usize,
    y: usize,
    x_lo: usize,
    w: usize,
    offsets: &[f32],
    costs: &mut [f32],
    term: impl Fn(f32, f32, f32) -> f32,
) {
    let side = 2 * w + 1;
    let count = costs.len();
    let offset = |k: usize| offsets.get(k).copied().unwrap_or(0.0);
    let full = count / BLOCK * BLOCK;
    for k0 in (0..full).step_by(BLOCK) {
        let mut acc = [0.0_f32; BLOCK];
        let mut off = [0.0_f32; BLOCK];
        for (j, o) in off.iter_mut().enumerate() {
            *o = offset(k0 + j);
        }
        for (dy, patch_row) in patch.values.chunks_exact(side).enumerate() {
            let row = (y + dy - w) * width + x_lo + k0 - w;
            for (dx, &a) in patch_row.iter().enumerate() {
                let target = &data[row + dx..row + dx + BLOCK];
                for j in 0..BLOCK {
                    acc[j] += term(a, target[j], off[j]);
                }
            }
        }
        costs[k0..k0 + BLOCK].copy_from_slice(&acc);
    }
    let rest = &mut costs[full..];
    for (dy, patch_row) in patch.values.chunks_exact(side).enumerate() {
        let row = (y + dy - w) * width + x_lo + full - w;
        for (dx, &a) in patch_row.iter().enumerate() {
            let target = &data[row + dx..row + dx + rest.len()];
            for (j, (c, &b)) in rest.iter_mut().zip(target).enumerate() {
                *c += term(a, b, offset(full + j));
            }
        }
    }
}

/// Index and value of the smallest cost.
fn arg_min(costs: &[f32]) -> Option<(usize, f32)> {
    costs
        .iter()
        .copied()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

/// The sub-pixel offset `δ` of the minimum from the costs `c₋, c₀, c₊` at `x_r − 1, x_r, x_r + 1`
/// (`c₀` the smallest; see the module doc); `None` when `|δ| ≥ 1`.
fn sub_pixel(fit: SubPixelFit, cm: f32, c0: f32, cp: f32) -> Option<f64> {
    let (cm, c0, cp) = (f64::from(cm), f64::from(c0), f64::from(cp));
    // The denominators are ≥ 0 as c₀ is the minimum; 0 (a flat triple) gives δ = 0.
    let denominator = match fit {
        SubPixelFit::Parabola => 2.0 * (cm + cp - 2.0 * c0),
        SubPixelFit::Equiangular => 2.0 * (cm.max(cp) - c0),
    };
    let delta = if denominator > f64::EPSILON {
        (cm - cp) / denominator
    } else {
        0.0
    };
    (delta.abs() < 1.0).then_some(delta)
}

/// One accepted match before the robust cut.
struct RowMatch {
    u_right: f64,
    disparity: f64,
    cost: f32,
}

/// Search parameters shared by the keypoints of one frame.
struct Search<'a> {
    left: &'a GrayImage,
    right: View<'a>,
    /// The left image's statistics, for the left-right check only.
    left_view: Option<View<'a>>,
    width: usize,
    height: usize,
    max_disparity: usize,
    options: RowStereoOptions,
}

impl Search<'_> {
    fn match_keypoint(&self, k: &Keypoint, costs: &mut Vec<f32>) -> Option<RowMatch> {
        let o = &self.options;
        let w = o.half_window;
        let (u, v) = (f64::from(k.x), f64::from(k.y));
        if !(u.is_finite() && v.is_finite()) {
            return None;
        }
        let (xl, y) = (u.round(), v.round());
        if xl < w as f64
            || y < w as f64
            || xl + w as f64 >= self.width as f64
            || y + w as f64 >= self.height as f64
        {
            return None;
        }
        let (xl, y) = (xl as usize, y as usize);
        let p = patch(self.left, xl, y, w, o.cost);
        if p.std < o.min_texture {
            return None;
        }
        // Right columns x_lo..=x_hi ⇔ disparities d = xl − x in [0, max_disparity].
        let x_hi = xl;
        let x_lo = xl.saturating_sub(self.max_disparity).max(w);
        if x_hi < x_lo + 2 {
            return None;
        }
        row_costs(&p, &self.right, y, x_lo, x_hi, w, o.cost, costs);
        let (best, c0) = arg_min(costs)?;
        if best == 0 || best + 1 == costs.len() {
            return None;
        }
        let e = o.uniqueness_exclusion;
        let second = costs
            .iter()
            .enumerate()
            .filter(|(i, _)| i.abs_diff(best) > e)
            .map(|(_, &c)| c)
            .min_by(f32::total_cmp)?;
        // Written so that a NaN cost (non-finite pixels) is rejected too.
        if c0.partial_cmp(&(o.uniqueness_ratio * second)) != Some(std::cmp::Ordering::Less) {
            return None;
        }
        let xr = x_lo + best;
        if let Some(left_view) = &self.left_view {
            let q = patch(self.right.image, xr, y, w, o.cost);
            let back_hi = (xr + self.max_disparity).min(self.width - 1 - w);
            let mut back = Vec::new();
            row_costs(&q, left_view, y, xr, back_hi, w, o.cost, &mut back);
            let (back_best, _) = arg_min(&back)?;
            if (xr + back_best).abs_diff(xl) > 1 {
                return None;
            }
        }
        let delta = sub_pixel(o.sub_pixel, costs[best - 1], c0, costs[best + 1])?;
        let disparity = xl as f64 - (xr as f64 + delta);
        if disparity.is_nan() || disparity <= 0.0 {
            return None;
        }
        Some(RowMatch {
            u_right: u - disparity,
            disparity,
            cost: resampled_cost(&p, &self.right, xr, y, delta, w, o.cost),
        })
    }
}

/// Row matches of a sample of keypoints searched both ways ([`swap_evidence`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SwapEvidence {
    /// Keypoints searched.
    pub sampled: usize,
    /// Matched at a positive disparity (`x_r = x_l − d`, a rig in the right order).
    pub forward: usize,
    /// Matched at a negative disparity (`x_r = x_l + d`: left and right exchanged).
    pub mirrored: usize,
}

impl SwapEvidence {
    /// Whether the pair looks exchanged: at least [`SWAP_MIN_MATCHES`] mirrored matches and
    /// more than [`SWAP_RATIO`] times the forward ones.
    pub fn swapped(&self) -> bool {
        self.mirrored >= SWAP_MIN_MATCHES && self.mirrored as f64 > SWAP_RATIO * self.forward as f64
    }
}

/// Mirrored matches needed to call a pair exchanged.
pub const SWAP_MIN_MATCHES: usize = 20;
/// How many times the forward matches the mirrored ones must exceed.
pub const SWAP_RATIO: f64 = 3.0;

/// Whether a stereo pair looks exchanged (left and right images swapped): the `sample`
/// highest-scoring left keypoints are searched along their rows at positive disparities, as
/// [`stereo_by_rows`] does, and at negative ones, by the same search on both images mirrored
/// left to right (`x ↦ W − 1 − x` turns `x_r = x_l + d` into `x_r' = x_l' − d`). In a pair in
/// the right order nearly every match is forward; in an exchanged one the true matches are all
/// at negative disparities, outside the forward search.
pub fn swap_evidence(
    left: &[Keypoint],
    left_img: &GrayImage,
    right_img: &GrayImage,
    rig: &StereoRig,
    options: &RowStereoOptions,
    sample: usize,
) -> Result<SwapEvidence> {
    let mut order: Vec<usize> = (0..left.len()).collect();
    order.sort_by(|&a, &b| left[b].score.total_cmp(&left[a].score).then(a.cmp(&b)));
    order.truncate(sample);
    let picked: Vec<Keypoint> = order.iter().map(|&i| left[i]).collect();
    let forward = stereo_by_rows(&picked, left_img, right_img, rig, options)?
        .iter()
        .flatten()
        .count();
    let (w, h) = (left_img.width(), left_img.height());
    let mirror = |img: &GrayImage| -> Result<GrayImage> {
        let d = img.data();
        let flipped: Vec<f32> = (0..h)
            .flat_map(|y| d[y * w..(y + 1) * w].iter().rev().copied())
            .collect();
        GrayImage::new(w, h, flipped).map_err(|e| SlamError::BadInput(e.to_string()))
    };
    let mirrored_kps: Vec<Keypoint> = picked
        .iter()
        .map(|k| Keypoint {
            x: (w as f32 - 1.0) - k.x,
            ..*k
        })
        .collect();
    let mirrored = stereo_by_rows(
        &mirrored_kps,
        &mirror(left_img)?,
        &mirror(right_img)?,
        rig,
        options,
    )?
    .iter()
    .flatten()
    .count();
    Ok(SwapEvidence {
        sampled: picked.len(),
        forward,
        mirrored,
    })
}

/// Matches each left keypoint in the right image along its rectified row (see the module doc):
/// one entry per keypoint, `None` where no match passes the tests.
///
/// Images of different sizes, or of another size than the rig's camera, are a
/// [`SlamError::BadInput`]; out-of-range options a [`SlamError::Config`].
pub fn stereo_by_rows(
    left: &[Keypoint],
    left_img: &GrayImage,
    right_img: &GrayImage,
    rig: &StereoRig,
    options: &RowStereoOptions,
) -> Result<Vec<Option<StereoMatch>>> {
    options.validate()?;
    let (width, height) = (left_img.width(), left_img.height());
    if right_img.width() != width || right_img.height() != height {
        return Err(SlamError::BadInput(format!(
            "left image is {width}x{height} but right image is {}x{}",
            right_img.width(),
            right_img.height()
        )));
    }
    if (width, height) != (rig.left.width as usize, rig.left.height as usize) {
        return Err(SlamError::BadInput(format!(
            "images are {width}x{height} but the stereo rig's camera is {}x{}",
            rig.left.width, rig.left.height
        )));
    }
    let bf = rig.bf();
    let max_disparity = rig.left.fx.min(bf / options.min_depth).floor();
    if max_disparity.is_nan() || max_disparity < 2.0 {
        return Err(SlamError::BadInput(format!(
            "largest disparity {max_disparity} px (fx {}, bf {bf}, min depth {} m): nothing to \
             search",
            rig.left.fx, options.min_depth
        )));
    }
    let w = options.half_window;
    let with_std = options.cost == PatchCost::Zncc;
    let search = Search {
        left: left_img,
        right: View {
            image: right_img,
            stats: PatchStats::new(right_img, w, with_std),
        },
        left_view: options.left_right_check.then(|| View {
            image: left_img,
            stats: PatchStats::new(left_img, w, with_std),
        }),
        width,
        height,
        max_disparity: max_disparity as usize,
        options: *options,
    };
    let found: Vec<Option<RowMatch>> = left
        .par_iter()
        .map_init(Vec::new, |costs, k| search.match_keypoint(k, costs))
        .collect();
    let threshold = options.outlier_factor.and_then(|k| {
        let mut c: Vec<f32> = found.iter().flatten().map(|m| m.cost).collect();
        if c.is_empty() {
            return None;
        }
        let mid = c.len() / 2;
        let (_, median, _) = c.select_nth_unstable_by(mid, f32::total_cmp);
        Some(k * *median)
    });
    Ok(found
        .into_iter()
        .map(|m| {
            let m = m?;
            if threshold.is_some_and(|t| m.cost > t) {
                return None;
            }
            Some(StereoMatch {
                u_right: m.u_right,
                depth: bf / m.disparity,
            })
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use ssp_geometry::PinholeCamera;

    const WIDTH: usize = 640;
    const HEIGHT: usize = 160;
    /// Scene columns: random texture below this ...
    const TEXTURE_END: f64 = 420.0;
    /// ... then a flat band up to this, then vertical stripes of period [`STRIPE_PERIOD`].
    const FLAT_END: f64 = 520.0;
    const STRIPE_PERIOD: f64 = 7.0;
    /// Rows above [`ROW_SPLIT`] see the scene at the first disparity, the others at the second.
    const ROW_SPLIT: usize = 80;
    const DISPARITIES: [f64; 2] = [23.37, 61.82];
    /// Sensor noise amplitude in grey levels.
    const NOISE: f32 = 2.0;
    /// Keypoint rows, away from the disparity split by more than the patch.
    const ROWS: [usize; 8] = [15, 30, 45, 60, 100, 115, 130, 145];
    const COSTS: [PatchCost; 3] = [PatchCost::CentreSad, PatchCost::MeanSad, PatchCost::Zncc];

    fn rig() -> StereoRig {
        let cam =
            PinholeCamera::new(718.856, 718.856, 320.0, 80.0, WIDTH as u32, HEIGHT as u32).unwrap();
        StereoRig::new(cam, 0.5372).unwrap()
    }

    fn disparity(y: usize) -> f64 {
        DISPARITIES[usize::from(y >= ROW_SPLIT)]
    }

    /// The scene at column `x`: an aperiodic sum of random plane waves, a flat band, stripes.
    struct Scene {
        waves: Vec<(f64, f64, f64)>,
    }

    impl Scene {
        fn new() -> Self {
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            let waves = (0..24)
                .map(|_| {
                    let f: f64 = rng.random_range(0.15..0.9);
                    let angle: f64 = rng.random_range(0.0..std::f64::consts::TAU);
                    let phase = rng.random_range(0.0..std::f64::consts::TAU);
                    (f * angle.cos(), f * angle.sin(), phase)
                })
                .collect();
            Self { waves }
        }

        fn at(&self, x: f64, y: f64) -> f32 {
            let v = if x < TEXTURE_END {
                0.5 + 0.06
                    * self
                        .waves
                        .iter()
                        .map(|&(fx, fy, phase)| (fx * x + fy * y + phase).sin())
                        .sum::<f64>()
            } else if x < FLAT_END {
                0.5
            } else {
                0.5 + 0.3 * (std::f64::consts::TAU * x / STRIPE_PERIOD).sin()
            };
            v.clamp(0.0, 1.0) as f32
        }

        /// The left image and the right image `gain · scene(x + d(y), y) + offset`, with
        /// uniform sensor noise of ±[`NOISE`] grey levels (±`right_noise(y)` on the right
        /// image's row `y`) and 8-bit quantisation, as a camera gives them.
        fn pair(
            &self,
            gain: f32,
            offset: f32,
            right_noise: impl Fn(usize) -> f32,
        ) -> (GrayImage, GrayImage) {
            let mut rng = ChaCha8Rng::seed_from_u64(9);
            let mut image = |right: bool| {
                let data: Vec<u8> = (0..WIDTH * HEIGHT)
                    .map(|i| {
                        let (x, y) = (i % WIDTH, i / WIDTH);
                        let (v, noise) = if right {
                            let v = self.at(x as f64 + disparity(y), y as f64);
                            (gain * v + offset, right_noise(y))
                        } else {
                            (self.at(x as f64, y as f64), NOISE)
                        };
                        let n: f32 = rng.random_range(-noise..noise);
                        (255.0 * v + n).round().clamp(0.0, 255.0) as u8
                    })
                    .collect();
                GrayImage::from_u8(WIDTH, HEIGHT, &data).unwrap()
            };
            let left = image(false);
            (left, image(true))
        }

        fn clean_pair(&self) -> (GrayImage, GrayImage) {
            self.pair(1.0, 0.0, |_| NOISE)
        }
    }

    fn kp(x: f64, y: usize) -> Keypoint {
        Keypoint {
            x: x as f32,
            y: y as f32,
            score: 1.0,
            octave: 0,
            class: None,
        }
    }

    /// Keypoints at sub-pixel columns in `[x0, x1]` on [`ROWS`].
    fn keypoints(x0: f64, x1: f64) -> Vec<Keypoint> {
        let mut out = Vec::new();
        for &y in &ROWS {
            let mut x = x0 + 0.37 * (y % 7) as f64;
            while x <= x1 {
                out.push(kp(x, y));
                x += 13.3;
            }
        }
        out
    }

    /// Keypoints on the textured part whose true match lies inside the right image.
    fn textured_keypoints() -> Vec<Keypoint> {
        keypoints(80.0, TEXTURE_END - 10.0)
    }

    /// Errors `|u_right − truth|` of the accepted matches; checks `depth = bf / d` on each.
    fn errors(kps: &[Keypoint], m: &[Option<StereoMatch>], rig: &StereoRig) -> Vec<f64> {
        assert_eq!(kps.len(), m.len());
        let mut e: Vec<f64> = kps
            .iter()
            .zip(m)
            .filter_map(|(k, s)| {
                let s = s.as_ref()?;
                let d = f64::from(k.x) - s.u_right;
                assert!((s.depth - rig.bf() / d).abs() < 1e-9 * s.depth, "{s:?}");
                Some((s.u_right - (f64::from(k.x) - disparity(k.y as usize))).abs())
            })
            .collect();
        e.sort_by(f64::total_cmp);
        e
    }

    /// At least 90 % of the keypoints matched, at least 90 % of those within 0.5 px of the
    /// truth, and a median error under 0.1 px.
    fn assert_accurate(what: &str, kps: &[Keypoint], e: &[f64]) {
        assert!(
            e.len() * 10 >= kps.len() * 9,
            "{what}: {} of {} accepted",
            e.len(),
            kps.len()
        );
        let good = e.iter().filter(|&&e| e < 0.5).count();
        assert!(
            good * 10 >= e.len() * 9,
            "{what}: {good} of {} within 0.5 px",
            e.len()
        );
        let median = e[e.len() / 2];
        assert!(median < 0.1, "{what}: median error {median} px");
    }

    #[test]
    fn known_disparities_are_recovered_to_sub_pixel() {
        let rig = rig();
        let (left, right) = Scene::new().clean_pair();
        let kps = textured_keypoints();
        let m = stereo_by_rows(&kps, &left, &right, &rig, &RowStereoOptions::default()).unwrap();
        assert_accurate("default", &kps, &errors(&kps, &m, &rig));
        // Every cost finds them; without the robust cut, whose share depends on the spread of
        // the costs (tested below).
        for cost in COSTS {
            let options = RowStereoOptions {
                cost,
                outlier_factor: None,
                ..RowStereoOptions::default()
            };
            let m = stereo_by_rows(&kps, &left, &right, &rig, &options).unwrap();
            assert_accurate(&format!("{cost:?}"), &kps, &errors(&kps, &m, &rig));
        }
    }

    #[test]
    fn zncc_is_blind_to_gain_and_offset() {
        let rig = rig();
        let (left, right) = Scene::new().pair(0.7, 0.12, |_| NOISE);
        let kps = textured_keypoints();
        let options = RowStereoOptions {
            cost: PatchCost::Zncc,
            outlier_factor: None,
            ..RowStereoOptions::default()
        };
        let m = stereo_by_rows(&kps, &left, &right, &rig, &options).unwrap();
        assert_accurate("zncc", &kps, &errors(&kps, &m, &rig));
    }

    #[test]
    fn flat_and_repeated_structure_are_rejected() {
        let rig = rig();
        let (left, right) = Scene::new().clean_pair();
        let w = RowStereoOptions::default().half_window as f64;
        let flat = keypoints(TEXTURE_END + w + 1.0, FLAT_END - w - 1.0);
        let stripes = keypoints(FLAT_END + w + 1.0, WIDTH as f64 - w - 1.0);
        assert!(flat.len() > 20 && stripes.len() > 20);
        let rejected = |kps: &[Keypoint], options: &RowStereoOptions| {
            let m = stereo_by_rows(kps, &left, &right, &rig, options).unwrap();
            m.iter().all(Option::is_none)
        };
        for cost in COSTS {
            let options = RowStereoOptions {
                cost,
                ..RowStereoOptions::default()
            };
            assert!(rejected(&flat, &options), "{cost:?}: flat");
            // Stripes: a minimum every period along the row, as good as the true one.
            assert!(rejected(&stripes, &options), "{cost:?}: stripes");
        }
        // Without the texture test, uniqueness rejects the flat band (the noise has no
        // distinct minimum).
        for cost in [PatchCost::MeanSad, PatchCost::Zncc] {
            let options = RowStereoOptions {
                cost,
                min_texture: 0.0,
                ..RowStereoOptions::default()
            };
            assert!(rejected(&flat, &options), "{cost:?}: flat, no texture test");
        }
    }

    #[test]
    fn a_match_outside_the_right_image_is_not_replaced_by_a_wrong_one() {
        let rig = rig();
        let (left, right) = Scene::new().clean_pair();
        // Rows at disparity 61.8: columns below 61 see the scene left of the right image.
        let outside: Vec<Keypoint> = keypoints(10.0, 55.0)
            .into_iter()
            .filter(|k| k.y as usize >= ROW_SPLIT)
            .collect();
        assert!(outside.len() >= 8);
        // In a frame, with the keypoints that have a match: the best candidates of those
        // without are far costlier than the median, and the robust cut drops them ...
        let mut kps = textured_keypoints();
        let n = kps.len();
        kps.extend_from_slice(&outside);
        let m = stereo_by_rows(&kps, &left, &right, &rig, &RowStereoOptions::default()).unwrap();
        assert!(m[n..].iter().all(Option::is_none), "{:?}", &m[n..]);
        assert_accurate(
            "with the outside ones",
            &kps[..n],
            &errors(&kps[..n], &m[..n], &rig),
        );
        // ... and on their own the left-right check does: the right patch's best match in
        // the left image is its true one, 62 px from the keypoint.
        let options = RowStereoOptions {
            left_right_check: true,
            ..RowStereoOptions::default()
        };
        let m = stereo_by_rows(&outside, &left, &right, &rig, &options).unwrap();
        assert!(m.iter().all(Option::is_none), "{m:?}");
    }

    #[test]
    fn a_disparity_beyond_the_searched_range_gives_no_match() {
        let rig = rig();
        let (left, right) = Scene::new().clean_pair();
        // Search 0..=40 px: the upper rows (23.4 px) are inside, the lower ones (61.8) not.
        let options = RowStereoOptions {
            min_depth: rig.bf() / 40.5,
            ..RowStereoOptions::default()
        };
        let kps = textured_keypoints();
        let m = stereo_by_rows(&kps, &left, &right, &rig, &options).unwrap();
        let (near, far): (Vec<_>, Vec<_>) = kps
            .iter()
            .zip(&m)
            .partition(|(k, _)| (k.y as usize) < ROW_SPLIT);
        assert!(far.iter().all(|(_, s)| s.is_none()), "{far:?}");
        let (near_kps, near_m): (Vec<Keypoint>, Vec<Option<StereoMatch>>) =
            near.into_iter().unzip();
        assert_accurate("in range", &near_kps, &errors(&near_kps, &near_m, &rig));
    }

    #[test]
    fn the_robust_cut_drops_matches_far_costlier_than_the_median() {
        let rig = rig();
        // The right image is six times as noisy on its last rows (keypoint rows 130 and 145).
        let noisy_from = 123;
        let (left, right) =
            Scene::new().pair(
                1.0,
                0.0,
                |y| {
                    if y >= noisy_from {
                        6.0 * NOISE
                    } else {
                        NOISE
                    }
                },
            );
        let kps = textured_keypoints();
        let (noisy, clean): (Vec<Keypoint>, Vec<Keypoint>) =
            kps.iter().partition(|k| k.y as usize >= noisy_from + 5);
        let count = |kps: &[Keypoint], options: &RowStereoOptions| {
            let m = stereo_by_rows(kps, &left, &right, &rig, options).unwrap();
            m.iter().flatten().count()
        };
        // Both sets are found without the cut (so the cut is what removes the noisy ones) ...
        let no_cut = RowStereoOptions {
            outlier_factor: None,
            ..RowStereoOptions::default()
        };
        assert!(count(&noisy, &no_cut) * 10 >= noisy.len() * 9);
        // ... and matched together, the noisy rows' costs are beyond 2.1 x the median.
        let m = stereo_by_rows(&kps, &left, &right, &rig, &RowStereoOptions::default()).unwrap();
        let kept = |noisy_rows: bool| {
            kps.iter()
                .zip(&m)
                .filter(|(k, s)| s.is_some() && (k.y as usize >= noisy_from + 5) == noisy_rows)
                .count()
        };
        assert!(
            kept(true) * 10 <= noisy.len(),
            "{} of {} noisy kept",
            kept(true),
            noisy.len()
        );
        assert!(
            kept(false) * 10 >= clean.len() * 9,
            "{} of {} clean kept",
            kept(false),
            clean.len()
        );
    }

    #[test]
    fn keypoints_at_the_border_get_no_match() {
        let rig = rig();
        let (left, right) = Scene::new().clean_pair();
        let kps = [
            kp(2.0, 50),
            kp(300.0, 2),
            kp(300.0, HEIGHT - 2),
            kp(WIDTH as f64 - 1.0, 50),
            kp(-10.0, 50),
            kp(f64::NAN, 50),
        ];
        let m = stereo_by_rows(&kps, &left, &right, &rig, &RowStereoOptions::default()).unwrap();
        assert_eq!(m, vec![None; kps.len()]);
        let m = stereo_by_rows(&[], &left, &right, &rig, &RowStereoOptions::default()).unwrap();
        assert!(m.is_empty());
    }

    #[test]
    fn patch_statistics_match_a_direct_sum() {
        // 70 rows: the running sums cross three row blocks.
        let (w, width, height) = (3, 50, 70);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let data: Vec<f32> = (0..width * height)
            .map(|_| rng.random_range(0.0..1.0))
            .collect();
        let image = GrayImage::new(width, height, data.clone()).unwrap();
        let stats = PatchStats::new(&image, w, true);
        let std = stats.std.as_ref().unwrap();
        for y in 0..height {
            for x in 0..width {
                let i = y * width + x;
                if x < w || y < w || x + w >= width || y + w >= height {
                    assert_eq!((stats.mean[i], std[i]), (0.0, 0.0), "({x}, {y})");
                    continue;
                }
                let p = patch(&image, x, y, w, PatchCost::MeanSad);
                let mean = data[i] - p.values[p.values.len() / 2];
                assert!((stats.mean[i] - mean).abs() < 1e-5, "({x}, {y})");
                assert!(
                    (std[i] - p.std).abs() < 1e-5,
                    "({x}, {y}): {} {}",
                    std[i],
                    p.std
                );
            }
        }
        assert!(PatchStats::new(&image, w, false).std.is_none());
    }

    #[test]
    fn bad_input_and_options_are_errors() {
        let rig = rig();
        let (left, _) = Scene::new().clean_pair();
        let small = GrayImage::new(WIDTH - 1, HEIGHT, vec![0.0; (WIDTH - 1) * HEIGHT]).unwrap();
        let o = RowStereoOptions::default();
        let e = stereo_by_rows(&[], &left, &small, &rig, &o).unwrap_err();
        assert!(matches!(e, SlamError::BadInput(_)), "{e}");
        assert!(
            e.to_string().contains("640x160") && e.to_string().contains("639x160"),
            "{e}"
        );
        let e = stereo_by_rows(&[], &small, &small, &rig, &o).unwrap_err();
        assert!(
            matches!(e, SlamError::BadInput(_)) && e.to_string().contains("rig"),
            "{e}"
        );
        for (bad, field) in [
            (
                RowStereoOptions {
                    half_window: 0,
                    ..o
                },
                "half_window",
            ),
            (
                RowStereoOptions {
                    min_depth: 0.0,
                    ..o
                },
                "min_depth",
            ),
            (
                RowStereoOptions {
                    uniqueness_ratio: 1.5,
                    ..o
                },
                "uniqueness_ratio",
            ),
            (
                RowStereoOptions {
                    min_texture: f32::NAN,
                    ..o
                },
                "min_texture",
            ),
            (
                RowStereoOptions {
                    outlier_factor: Some(-1.0),
                    ..o
                },
                "outlier_factor",
            ),
        ] {
            let e = stereo_by_rows(&[], &left, &left, &rig, &bad).unwrap_err();
            assert!(
                matches!(e, SlamError::Config { field: f, .. } if f == field),
                "{e}"
            );
        }
        // A minimum depth so large that not even a 2 px disparity is left to search.
        let far = RowStereoOptions {
            min_depth: 1e4,
            ..o
        };
        let e = stereo_by_rows(&[], &left, &left, &rig, &far).unwrap_err();
        assert!(matches!(e, SlamError::BadInput(_)), "{e}");
    }

    #[test]
    fn the_left_right_check_keeps_the_true_matches() {
        let rig = rig();
        let (left, right) = Scene::new().clean_pair();
        let kps = textured_keypoints();
        let options = RowStereoOptions {
            left_right_check: true,
            ..RowStereoOptions::default()
        };
        let m = stereo_by_rows(&kps, &left, &right, &rig, &options).unwrap();
        assert_accurate("left-right", &kps, &errors(&kps, &m, &rig));
    }
}
