//! Losses on tch tensors.
//!
//! * **Detector** (SuperPoint Eq. 2–3): per 8x8 cell a softmax over 65 classes (64 pixel positions +
//!   dustbin) and the cross-entropy `l_p = −log softmax(x_hw)_{y_hw}` against the cell label
//!   (see [`crate::augment::cell_labels`]), averaged over valid cells:
//!   `L_p = Σ_hw v_hw l_p(x_hw, y_hw) / Σ_hw v_hw`.
//! * **Descriptor** (SuperPoint Eq. 4–5): cell centres `p_hw = (8w + 3.5, 8h + 3.5)` of image 1
//!   warped by the known homography `H_2_1` (image-1 pixels → image-2 pixels); a pair is positive,
//!   `s = 1`, when `‖H_2_1 p_hw − p_h'w'‖ < r` (r = 8 px, i.e. within one cell; the strict
//!   inequality keeps the four neighbours at exactly 8 px negative under the identity warp). With
//!   `δ = d_hwᵀ d'_h'w'` the hinge terms are `ℓ⁺ = max(0, m_p − δ)` and `ℓ⁻ = max(0, δ − m_n)`
//!   (m_p = 1, m_n = 0.2), each normalised by its own count over valid pairs:
//!   `L_d = λ_d Σ s v ℓ⁺ / Σ s v + Σ (1−s) v ℓ⁻ / Σ (1−s) v`, `v = v¹_hw v²_h'w'`
//!   (configurable, see [`DescriptorParams`]; default λ_d = 1). SuperPoint's λ_d = 250 belongs
//!   to its single normalisation over all `(Hc Wc)²` pairs, where only ≈ 1/(Hc Wc) of them are
//!   positive; with the two terms normalised separately as here, 250 weights the positives 250x
//!   and collapsed the descriptors in our first CamVid run (positive term → 0, negative term →
//!   0.8, NN mAP → 0.01), so the recipes use λ_d = 1.
//!   Optional, off by default (`near_negative_weight = 0`): a third term over the *near*
//!   negatives `n`, the pairs with `r ≤ ‖H_2_1 p_hw − p_h'w'‖ < r_near` (default 24 px: cells one
//!   to two cells away), `+ λ_near Σ n v ℓ⁻ / Σ n v`. In the separately normalised `L⁻` these
//!   few pairs weigh nothing against the ≈ (Hc Wc)² far ones, and short runs learnt a field
//!   whose neighbouring cells stay within L2 ≈ 0.26 of each other. Measured once (300 steps
//!   fine-tuning `sp` at λ_near = 1, 24 px): it spreads the field (nearest positive / negative
//!   at L2 0.50 / 0.44 against 0.30 / 0.25 without it) but barely changes the ranking (cell
//!   accuracy 0.361 against 0.353), so the recipes leave it off (docs/RESULTS.md, "Session 7").
//!   Optional, off by default (`hardest_negative_weight = 0`): a HardNet-style triplet term per
//!   image-1 cell with a positive, `+ λ_hard mean_i max(0, m + ‖d_i − d'_p(i)‖ − ‖d_i − d'_n(i)‖)`
//!   with the closest positive `p(i)` and the closest negative `n(i)` (m = 1, HardNet's margin;
//!   Mishchuk et al. 2017), which asks directly for the ordering the smooth field lacks.
//! * **Cell accuracy** (a diagnostic, not a loss): [`cell_nn_accuracy`], the fraction of cells
//!   whose nearest neighbour in the other image by `d_hwᵀ d'_h'w'` is one of their positives `s`.
//! * **Semantic**: pixel-wise cross-entropy with an ignore index (11 = CamVid void) and optional
//!   class weights `w_c`: `L_s = Σ w_{y} ce / Σ w_{y}` over non-ignored pixels (PyTorch's
//!   weighted mean); an image with no labelled pixel contributes 0.

use serde::{Deserialize, Serialize};
use tch::{Kind, Reduction, Tensor};

use crate::augment::CELL;
use crate::error::{Result, TrainError};

/// Below this |w| a warped cell centre is treated as at infinity (never positive).
const MIN_W: f64 = 1e-6;
/// Distance given to cell centres warped to infinity.
const FAR: f64 = 1e9;
/// `Ignore_index` that never matches a class id (PyTorch's default).
const NO_IGNORE: i64 = -100;

/// Default weight of the positive hinge term (see the module doc for why not SuperPoint's 250).
pub const LAMBDA_D_DEFAULT: f64 = 1.0;

/// Descriptor loss parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DescriptorParams {
    /// Positive margin `m_p`.
    pub pos_margin: f64,
    /// Negative margin `m_n`.
    pub neg_margin: f64,
    /// Weight of the positive term `λ_d`.
    pub lambda_d: f64,
    /// Correspondence radius (pixels).
    pub radius: f64,
    /// Weight `λ_near` of the near-negative term (0 = off, the loss).
    pub near_negative_weight: f64,
    /// Outer radius (pixels) of the near negatives: pairs with `r ≤ ‖H p − p'‖ < near_radius`.
    pub near_negative_radius: f64,
    /// Weight `λ_hard` of the hardest-negative triplet term (0 = off).
    pub hardest_negative_weight: f64,
    /// Margin of the hardest-negative triplet term (L2 distance of unit vectors).
    pub hardest_negative_margin: f64,
}

impl Default for DescriptorParams {
    fn default() -> Self {
        // SuperPoint §3.4 / Eq. 5: m_p = 1, m_n = 0.2; radius = one cell (8 px); λ_d see above.
        Self {
            pos_margin: 1.0,
            neg_margin: 0.2,
            lambda_d: LAMBDA_D_DEFAULT,
            radius: 8.0,
            near_negative_weight: 0.0,
            near_negative_radius: 24.0,
            hardest_negative_weight: 0.0,
            // HardNet's margin (Mishchuk et al. 2017).
            hardest_negative_margin: 1.0,
        }
    }
}

fn shape_err(what: &'static str, reason: String) -> TrainError {
    TrainError::Shape { what, reason }
}

/// Detector loss: `logits` `B x 65 x Hc x Wc`, `labels` `B x Hc x Wc` (int64 in 0..=64),
/// `valid` `B x Hc x Wc` (float, 1 = counted).
pub fn detector_loss(logits: &Tensor, labels: &Tensor, valid: &Tensor) -> Result<Tensor> {
    let ls = logits.size();
    let ys = labels.size();
    if ls.len() != 4
        || ys.len() != 3
        || ls[0] != ys[0]
        || ls[2] != ys[1]
        || ls[3] != ys[2]
        || valid.size() != ys
    {
        return Err(shape_err(
            "detector loss",
            format!("logits {ls:?}, labels {ys:?}, valid {:?}", valid.size()),
        ));
    }
    let ce =
        logits.f_cross_entropy_loss::<Tensor>(labels, None, Reduction::None, NO_IGNORE, 0.0)?;
    let v = valid.to_kind(ce.kind());
    let k = ce.kind();
    Ok((ce * &v).sum(k) / v.sum(v.kind()).clamp_min(1.0))
}

/// The parts of the descriptor loss.
#[derive(Debug)]
pub struct DescriptorLoss {
    /// `λ_d L⁺ + L⁻`.
    pub total: Tensor,
    /// Normalised positive hinge `L⁺` (without λ_d).
    pub positive: Tensor,
    /// Normalised negative hinge `L⁻`.
    pub negative: Tensor,
    /// Normalised hinge over the near negatives `L⁻_near` (without `λ_near`; 0 when off).
    pub near_negative: Tensor,
    /// Hardest-negative triplet term `L_hard` (without `λ_hard`; 0 when off).
    pub hardest_negative: Tensor,
}

/// Cell centres of an `hc x wc` grid as homogeneous `3 x N` (row-major cell order).
fn cell_centres(hc: i64, wc: i64, kind: Kind, device: tch::Device) -> Tensor {
    let half = (CELL as f64 - 1.0) / 2.0;
    let mut v = Vec::with_capacity((3 * hc * wc) as usize);
    let n = (hc * wc) as usize;
    let xs: Vec<f64> = (0..n)
        .map(|i| (i as i64 % wc) as f64 * CELL as f64 + half)
        .collect();
    let ys: Vec<f64> = (0..n)
        .map(|i| (i as i64 / wc) as f64 * CELL as f64 + half)
        .collect();
    v.extend(xs);
    v.extend(ys);
    v.extend(std::iter::repeat_n(1.0, n));
    Tensor::from_slice(&v)
        .view([3, hc * wc])
        .to_kind(kind)
        .to_device(device)
}

/// Squared distances `B x N x N` between the cells of image 1 warped by `H_2_1` (`B x 3 x 3`)
/// and the cells of image 2 (cell centres warped to infinity are [`FAR`] from everything).
fn warped_sq_distances(H_2_1: &Tensor, hc: i64, wc: i64) -> Result<Tensor> {
    let hs = H_2_1.size();
    if hs.len() != 3 || hs[1] != 3 || hs[2] != 3 {
        return Err(shape_err(
            "correspondences",
            format!("H {hs:?}, expected B x 3 x 3"),
        ));
    }
    let dev = H_2_1.device();
    let c = cell_centres(hc, wc, Kind::Double, dev);
    let Hd = H_2_1.to_kind(Kind::Double);
    let q = Hd.matmul(&c); // B x 3 x N
    let w = q.narrow(1, 2, 1);
    let ok = w.abs().ge(MIN_W);
    let w_safe = w.where_self(&ok, &w.ones_like());
    let xy = q.narrow(1, 0, 2) / &w_safe; // B x 2 x N
    let c2 = c.narrow(0, 0, 2).unsqueeze(0); // 1 x 2 N
    let d2 = (xy.unsqueeze(3) - c2.unsqueeze(2))
        .square()
        .sum_dim_intlist(1, false, Kind::Double);
    let far = Tensor::full_like(&d2, FAR);
    Ok(d2.where_self(&ok.squeeze_dim(1).unsqueeze(2).expand_as(&d2), &far))
}

/// Correspondence matrix `s` (`B x N x N`, 1.0 for positives) of cells of image 1 warped by
/// `H_2_1` (`B x 3 x 3`) against cells of image 2.
pub fn correspondences(H_2_1: &Tensor, hc: i64, wc: i64, radius: f64) -> Result<Tensor> {
    Ok(warped_sq_distances(H_2_1, hc, wc)?
        .lt(radius * radius)
        .to_kind(Kind::Float))
}

/// Sizes `(B, D, Hc, Wc)` of two descriptor maps (`B x D x Hc x Wc`) after checking them
/// against each other, against the cell validity (`B x Hc x Wc` each) and the warps' batch.
fn map_sizes(
    what: &'static str,
    d1: &Tensor,
    d2: &Tensor,
    H_2_1: &Tensor,
    valid1: &Tensor,
    valid2: &Tensor,
) -> Result<(i64, i64, i64, i64)> {
    let s1 = d1.size();
    if s1.len() != 4 || d2.size() != s1 {
        return Err(shape_err(what, format!("d1 {s1:?}, d2 {:?}", d2.size())));
    }
    let (b, dim, hc, wc) = (s1[0], s1[1], s1[2], s1[3]);
    if valid1.size() != [b, hc, wc]
        || valid2.size() != [b, hc, wc]
        || H_2_1.size().first() != Some(&b)
    {
        return Err(shape_err(
            what,
            format!(
                "valid1 {:?}, valid2 {:?}, H {:?} for descriptors {s1:?}",
                valid1.size(),
                valid2.size(),
                H_2_1.size()
            ),
        ));
    }
    Ok((b, dim, hc, wc))
}

/// Dot products `B x N x M` of every cell of `d1` with every cell of `d2` (`B x D x Hc x Wc`,
/// `N = M = Hc Wc` cells in row-major order).
fn cell_dots(d1: &Tensor, d2: &Tensor, b: i64, dim: i64, n: i64) -> Tensor {
    d1.reshape([b, dim, n])
        .transpose(1, 2)
        .bmm(&d2.reshape([b, dim, n]))
}

/// Descriptor hinge loss of `d1`, `d2` (`B x D x Hc x Wc`, unit columns), warp `H_2_1`
/// (`B x 3 x 3`), cell validity `valid1`, `valid2` (`B x Hc x Wc`).
pub fn descriptor_loss(
    d1: &Tensor,
    d2: &Tensor,
    H_2_1: &Tensor,
    valid1: &Tensor,
    valid2: &Tensor,
    p: &DescriptorParams,
) -> Result<DescriptorLoss> {
    let (b, dim, hc, wc) = map_sizes("descriptor loss", d1, d2, H_2_1, valid1, valid2)?;
    let n = hc * wc;
    let kind = d1.kind();
    let dist2 = warped_sq_distances(H_2_1, hc, wc)?;
    let s = dist2.lt(p.radius * p.radius).to_kind(kind);
    let dot = cell_dots(d1, d2, b, dim, n); // B x N x M
    let v = valid1.reshape([b, n, 1]).to_kind(kind) * valid2.reshape([b, 1, n]).to_kind(kind);
    let pos = (-&dot + p.pos_margin).relu();
    let neg = (&dot - p.neg_margin).relu();
    let sv = &s * &v;
    let nv = (-&s + 1.0) * &v;
    let positive = (&sv * pos).sum(kind) / sv.sum(kind).clamp_min(1.0);
    let negative = (&nv * &neg).sum(kind) / nv.sum(kind).clamp_min(1.0);
    let mut total = &positive * p.lambda_d + &negative;
    let near_negative = if p.near_negative_weight > 0.0 {
        let near = dist2
            .lt(p.near_negative_radius * p.near_negative_radius)
            .to_kind(kind)
            * &nv;
        let l = (&near * &neg).sum(kind) / near.sum(kind).clamp_min(1.0);
        total += &l * p.near_negative_weight;
        l
    } else {
        total.zeros_like()
    };
    let hardest_negative = if p.hardest_negative_weight > 0.0 {
        let l = hardest_negative_term(&dot, &sv, &nv, p.hardest_negative_margin);
        total += &l * p.hardest_negative_weight;
        l
    } else {
        total.zeros_like()
    };
    Ok(DescriptorLoss {
        total,
        positive,
        negative,
        near_negative,
        hardest_negative,
    })
}

/// Per image-1 cell (`B x N`): the L2 distance `√(2 − 2 δ)` of unit descriptors to its closest
/// image-2 cell among `pos` and among `neg` (`B x N x M` masks, 1 = candidate) by the dot
/// products `dot`, and the cells having both (1.0). The floor `√1e-8` keeps the gradient finite
/// at distance 0.
fn closest_distances(dot: &Tensor, pos: &Tensor, neg: &Tensor) -> (Tensor, Tensor, Tensor) {
    let kind = dot.kind();
    let low = Tensor::full_like(dot, -2.0);
    let closest = |m: &Tensor| {
        let best = dot.where_self(&m.gt(0.5), &low).amax([2], false);
        (-(best * 2.0) + 2.0).clamp_min(1e-8).sqrt()
    };
    let has = |m: &Tensor| m.sum_dim_intlist(2, false, kind).gt(0.5);
    let counted = has(pos).logical_and(&has(neg)).to_kind(kind);
    (closest(pos), closest(neg), counted)
}

/// Hardest-negative triplet term (HardNet-style, per image-1 cell with a positive):
/// `mean_i max(0, m + ‖d_i − d'_{p(i)}‖ − ‖d_i − d'_{n(i)}‖)` with `p(i)` the closest positive and
/// `n(i)` the closest negative ([`closest_distances`] of the masked `s v`, `(1 − s) v`).
fn hardest_negative_term(dot: &Tensor, pos: &Tensor, neg: &Tensor, margin: f64) -> Tensor {
    let kind = dot.kind();
    let (d_pos, d_neg, counted) = closest_distances(dot, pos, neg);
    let l = (d_pos - d_neg + margin).relu();
    (l * &counted).sum(kind) / counted.sum(kind).clamp_min(1.0)
}

/// The L2 distances from each valid image-1 cell of `d1` to its closest positive and to its
/// closest negative valid cell of `d2` (maps `B x D x Hc x Wc`, unit columns; positives within
/// `radius` of the cell's warp by `H_2_1`), as two 1-D tensors over the cells that have both: a
/// diagnostic of how far apart the descriptors are (what [`hardest_negative_term`] compares).
pub fn closest_positive_negative(
    d1: &Tensor,
    d2: &Tensor,
    H_2_1: &Tensor,
    valid1: &Tensor,
    valid2: &Tensor,
    radius: f64,
) -> Result<(Tensor, Tensor)> {
    let (b, dim, hc, wc) = map_sizes("closest distances", d1, d2, H_2_1, valid1, valid2)?;
    let n = hc * wc;
    let s = correspondences(H_2_1, hc, wc, radius)?;
    let dot = cell_dots(
        &d1.to_kind(Kind::Float),
        &d2.to_kind(Kind::Float),
        b,
        dim,
        n,
    );
    let v = valid1.reshape([b, n, 1]).to_kind(Kind::Float)
        * valid2.reshape([b, 1, n]).to_kind(Kind::Float);
    let (d_pos, d_neg, counted) = closest_distances(&dot, &(&s * &v), &((-&s + 1.0) * &v));
    let keep = counted.gt(0.5);
    Ok((d_pos.masked_select(&keep), d_neg.masked_select(&keep)))
}

/// Dense cell nearest-neighbour accuracy of descriptor maps `d1`, `d2` (`B x D x Hc x Wc`, unit
/// columns) under the warp `H_2_1`: over the valid cells of image 1 that have at least one valid
/// positive in image 2 ([`correspondences`] within `radius`), the fraction whose nearest valid
/// image-2 cell by dot product is a positive. A detector-free measure of what the descriptor
/// loss trains (1 for identical maps under the identity; about one positive cell in `Hc Wc`
/// for unrelated maps). `None` when no cell qualifies.
pub fn cell_nn_accuracy(
    d1: &Tensor,
    d2: &Tensor,
    H_2_1: &Tensor,
    valid1: &Tensor,
    valid2: &Tensor,
    radius: f64,
) -> Result<Option<f64>> {
    let (b, dim, hc, wc) = map_sizes("cell accuracy", d1, d2, H_2_1, valid1, valid2)?;
    let n = hc * wc;
    let s = correspondences(H_2_1, hc, wc, radius)?;
    let v2 = valid2.reshape([b, 1, n]).gt(0.5);
    let dot = cell_dots(
        &d1.to_kind(Kind::Float),
        &d2.to_kind(Kind::Float),
        b,
        dim,
        n,
    );
    // Unit vectors: dot products are ≥ −1, so −2 never wins against a valid cell.
    let dot = dot.where_self(&v2, &Tensor::full_like(&dot, -2.0));
    let best = dot.argmax(2, false).unsqueeze(2);
    let hit = s.gather(2, &best, false).squeeze_dim(2);
    let has = (&s * v2.to_kind(Kind::Float))
        .sum_dim_intlist(2, false, Kind::Float)
        .gt(0.5);
    let counted = has
        .logical_and(&valid1.reshape([b, n]).gt(0.5))
        .to_kind(Kind::Float);
    let total = counted.sum(Kind::Float).double_value(&[]);
    if total == 0.0 {
        return Ok(None);
    }
    Ok(Some(
        (hit * counted).sum(Kind::Float).double_value(&[]) / total,
    ))
}

/// Semantic cross-entropy: `logits` `B x C x H x W`, `labels` `B x H x W` (int64), pixels with
/// `ignore` skipped, optional class weights (`C`).
pub fn semantic_loss(
    logits: &Tensor,
    labels: &Tensor,
    weights: Option<&Tensor>,
    ignore: i64,
) -> Result<Tensor> {
    let ls = logits.size();
    let ys = labels.size();
    if ls.len() != 4 || ys.len() != 3 || ls[0] != ys[0] || ls[2] != ys[1] || ls[3] != ys[2] {
        return Err(shape_err(
            "semantic loss",
            format!("logits {ls:?}, labels {ys:?}"),
        ));
    }
    if let Some(w) = weights {
        if w.size() != [ls[1]] {
            return Err(shape_err(
                "semantic loss",
                format!("class weights {:?} for {} classes", w.size(), ls[1]),
            ));
        }
    }
    let labelled = labels.ne(ignore).sum(Kind::Int64).int64_value(&[]);
    if labelled == 0 {
        return Ok(logits.sum(logits.kind()) * 0.0);
    }
    Ok(logits.f_cross_entropy_loss(labels, weights, Reduction::Mean, ignore, 0.0)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    fn close(t: &Tensor, v: f64) {
        let x = t.double_value(&[]);
        assert!((x - v).abs() < 1e-5, "{x} vs {v}");
    }

    #[test]
    fn detector_loss_known_values() {
        // 1 image, 1x2 cells. Cell 0: zero logits -> ln 65. Cell 1: logit 10 at its label 7.
        let mut l = vec![0.0f32; 65 * 2];
        l[7 * 2 + 1] = 10.0;
        let logits = Tensor::from_slice(&l).view([1, 65, 1, 2]);
        let labels = Tensor::from_slice(&[64i64, 7]).view([1, 1, 2]);
        let c1 = (1.0 + 64.0 * (-10.0f64).exp()).ln();
        let all = Tensor::from_slice(&[1.0f32, 1.0]).view([1, 1, 2]);
        close(
            &detector_loss(&logits, &labels, &all).unwrap(),
            (65f64.ln() + c1) / 2.0,
        );
        let first = Tensor::from_slice(&[1.0f32, 0.0]).view([1, 1, 2]);
        close(
            &detector_loss(&logits, &labels, &first).unwrap(),
            65f64.ln(),
        );
        let bad = Tensor::from_slice(&[1.0f32]).view([1, 1, 1]);
        assert!(detector_loss(&logits, &labels, &bad).is_err());
    }

    fn unit(v: &[[f32; 2]]) -> Tensor {
        // 2-D descriptors of a 1 x n cell grid: B x 2 x 1 x n.
        let d: Vec<f32> = (0..2).flat_map(|c| v.iter().map(move |x| x[c])).collect();
        Tensor::from_slice(&d).view([1, 2, 1, v.len() as i64])
    }

    #[test]
    fn descriptor_hinge_terms_and_their_normalisation() {
        // SuperPoint's λ_d, to see it multiply the positive term only.
        let p = DescriptorParams {
            lambda_d: 250.0,
            ..DescriptorParams::default()
        };
        let ones = Tensor::ones([1, 1, 2], (Kind::Float, Device::Cpu));
        let id = Tensor::eye(3, (Kind::Float, Device::Cpu)).unsqueeze(0);
        let d1 = unit(&[[1.0, 0.0], [0.0, 1.0]]);
        // Same descriptors: positives at 1, negatives at 0 -> zero loss.
        let l = descriptor_loss(&d1, &d1, &id, &ones, &ones, &p).unwrap();
        close(&l.total, 0.0);
        // Swapped: both positives have δ = 0 (ℓ⁺ = 1), both negatives δ = 1 (ℓ⁻ = 0.8).
        let d2 = unit(&[[0.0, 1.0], [1.0, 0.0]]);
        let l = descriptor_loss(&d1, &d2, &id, &ones, &ones, &p).unwrap();
        close(&l.positive, 1.0);
        close(&l.negative, 0.8);
        close(&l.total, 250.0 + 0.8);
        // Shift by one cell: only (cell 0 -> cell 1) is positive; 3 negatives, one with δ = 1.
        let t =
            Tensor::from_slice(&[1.0f32, 0.0, 8.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]).view([1, 3, 3]);
        let l = descriptor_loss(&d1, &d2, &t, &ones, &ones, &p).unwrap();
        close(&l.positive, 0.0);
        close(&l.negative, 0.8 / 3.0);
        // Invalid cell 1 of image 2: pairs with it are dropped -> no positive, negatives (0,0),(1,0).
        let v2 = Tensor::from_slice(&[1.0f32, 0.0]).view([1, 1, 2]);
        let l = descriptor_loss(&d1, &d2, &t, &ones, &v2, &p).unwrap();
        close(&l.positive, 0.0);
        close(&l.negative, 0.8 / 2.0);
    }

    #[test]
    fn near_negative_term_averages_the_ring_of_near_negatives_only() {
        // Three cells in a row (x = 3.5, 11.5, 19.5), identity warp: cell pairs one cell apart
        // (8 px) and two apart (16 px) are near negatives under r_near = 24; with r_near = 12
        // only the four pairs one cell apart are.
        let ones = Tensor::ones([1, 1, 3], (Kind::Float, Device::Cpu));
        let id = Tensor::eye(3, (Kind::Float, Device::Cpu)).unsqueeze(0);
        let d = unit(&[[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]]);
        let off = descriptor_loss(&d, &d, &id, &ones, &ones, &DescriptorParams::default()).unwrap();
        close(&off.near_negative, 0.0);
        let p = DescriptorParams {
            near_negative_weight: 2.0,
            ..DescriptorParams::default()
        };
        // Negatives: (0,1), (1,0) with δ = 1 (ℓ⁻ = 0.8); (0,2), (2,0), (1,2), (2,1) with δ = 0.
        let l = descriptor_loss(&d, &d, &id, &ones, &ones, &p).unwrap();
        close(&l.negative, 1.6 / 6.0);
        close(&l.near_negative, 1.6 / 6.0);
        close(&l.total, 0.0 + 1.6 / 6.0 + 2.0 * 1.6 / 6.0);
        let ring = DescriptorParams {
            near_negative_radius: 12.0,
            ..p
        };
        let l = descriptor_loss(&d, &d, &id, &ones, &ones, &ring).unwrap();
        close(&l.near_negative, 1.6 / 4.0);
    }

    #[test]
    fn hardest_negative_term_compares_the_closest_positive_and_negative() {
        // Two cells, identity warp: cell 0's positive is cell 0, its only negative cell 1.
        let ones = Tensor::ones([1, 1, 2], (Kind::Float, Device::Cpu));
        let id = Tensor::eye(3, (Kind::Float, Device::Cpu)).unsqueeze(0);
        let p = DescriptorParams {
            hardest_negative_weight: 1.0,
            ..DescriptorParams::default()
        };
        // Orthogonal and matching: d_pos = 0, d_neg = √2 -> max(0, 1 + 0 − √2) = 0.
        let d = unit(&[[1.0, 0.0], [0.0, 1.0]]);
        let l = descriptor_loss(&d, &d, &id, &ones, &ones, &p).unwrap();
        close(&l.hardest_negative, 0.0);
        // All equal: d_pos = d_neg = 0 -> the margin, 1, for both cells.
        let same = unit(&[[1.0, 0.0], [1.0, 0.0]]);
        let l = descriptor_loss(&same, &same, &id, &ones, &ones, &p).unwrap();
        close(&l.hardest_negative, 1.0);
        // Swapped: d_pos = √2, d_neg = 0 -> 1 + √2.
        let swapped = unit(&[[0.0, 1.0], [1.0, 0.0]]);
        let l = descriptor_loss(&d, &swapped, &id, &ones, &ones, &p).unwrap();
        // (the distance floor √1e-8 = 1e-4 stands in for 0)
        close(&l.hardest_negative, 1.0 + 2f64.sqrt() - 1e-4);
        let off = descriptor_loss(
            &d,
            &swapped,
            &id,
            &ones,
            &ones,
            &DescriptorParams::default(),
        );
        close(&off.unwrap().hardest_negative, 0.0);
    }

    #[test]
    fn correspondences_use_strict_one_cell_radius() {
        let id = Tensor::eye(3, (Kind::Float, Device::Cpu)).unsqueeze(0);
        let s = correspondences(&id, 2, 2, 8.0).unwrap();
        let want = Tensor::eye(4, (Kind::Float, Device::Cpu)).unsqueeze(0);
        assert_eq!(s, want);
    }

    #[test]
    fn cell_nn_accuracy_is_one_for_identical_maps_and_zero_for_shifted_ones() {
        tch::manual_seed(4);
        let d = Tensor::randn([1, 16, 6, 8], (Kind::Float, Device::Cpu));
        let d = &d / d.square().sum_dim_intlist(1, true, Kind::Float).sqrt();
        let id = Tensor::eye(3, (Kind::Float, Device::Cpu)).unsqueeze(0);
        let v = Tensor::ones([1, 6, 8], (Kind::Float, Device::Cpu));
        let acc = cell_nn_accuracy(&d, &d, &id, &v, &v, 8.0).unwrap().unwrap();
        assert!((acc - 1.0).abs() < 1e-9, "{acc}");
        // Image 2's descriptors shifted by two cells: every nearest neighbour is 16 px from the
        // cell's warp (beyond the 8 px radius), so no cell is right.
        let shifted = d.roll([2], [3]);
        let acc = cell_nn_accuracy(&d, &shifted, &id, &v, &v, 8.0)
            .unwrap()
            .unwrap();
        assert_eq!(acc, 0.0);
        // The same shift described by the warp (x' = x + 16): all right again, except the
        // cells warped out of the image, which do not count.
        let h =
            Tensor::from_slice(&[1.0f32, 0.0, 16.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]).view([1, 3, 3]);
        let acc = cell_nn_accuracy(&d, &shifted, &h, &v, &v, 8.0)
            .unwrap()
            .unwrap();
        assert!((acc - 1.0).abs() < 1e-9, "{acc}");
        // No valid cell: no figure.
        let none = v.zeros_like();
        assert!(cell_nn_accuracy(&d, &d, &id, &none, &v, 8.0)
            .unwrap()
            .is_none());
    }

    #[test]
    fn semantic_loss_ignores_void_and_uses_weights() {
        // 3 classes, 1x3 pixels: pixel 0 label 0 with logit 2, pixel 1 ignored, pixel 2 label 2.
        let mut l = vec![0.0f32; 3 * 3];
        l[0] = 2.0;
        l[3 + 1] = 50.0; // huge logit at the ignored pixel must not matter
        let logits = Tensor::from_slice(&l).view([1, 3, 1, 3]);
        let labels = Tensor::from_slice(&[0i64, 11, 2]).view([1, 1, 3]);
        let ce0 = -(2f64.exp() / (2f64.exp() + 2.0)).ln();
        let ce2 = 3f64.ln();
        close(
            &semantic_loss(&logits, &labels, None, 11).unwrap(),
            (ce0 + ce2) / 2.0,
        );
        let w = Tensor::from_slice(&[1.0f32, 1.0, 3.0]);
        close(
            &semantic_loss(&logits, &labels, Some(&w), 11).unwrap(),
            (ce0 + 3.0 * ce2) / 4.0,
        );
        let void = Tensor::from_slice(&[11i64, 11, 11]).view([1, 1, 3]);
        close(&semantic_loss(&logits, &void, None, 11).unwrap(), 0.0);
    }
}
