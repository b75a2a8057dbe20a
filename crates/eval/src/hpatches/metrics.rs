//! The per-pair HPatches metrics on plain data, as pytorch-superpoint's `evaluation.py`,
//! `evaluations/detector_evaluation.py` and `evaluations/descriptor_evaluation.py` compute them
//! (the code of the SuperPoint / Semantic SuperPoint papers' tables).
//!
//! Notation: keypoints `p_1 ∈ image 1` (size `W1 x H1`), `p_2 ∈ image 2`, ground truth
//! `x_2 ~ H x_1`, `w(H, p)` the dehomogenised warp.
//!
//! * **Repeatability** ([`repeatability`]): `A = {w(H, p_1) : inside image 2}`,
//!   `B = {p_2 : w(H⁻¹, p_2) inside image 1}` ("inside" is `0 ≤ x < W`, `0 ≤ y < H`); each is cut
//!   to its `k` best scores (k = 1000). With `d_a = min_b ‖a − b‖` and `d_b = min_a ‖a − b‖`:
//!   `count1 = #{a : d_a ≤ ε}`, `count2 = #{b : d_b ≤ ε}` (ε = 3 px),
//!   `rep = (count1 + count2) / (|A| + |B|)` (0 when nothing is repeated), and the localisation
//!   error `MLE = (Σ_{d_a ≤ ε} d_a + Σ_{d_b ≤ ε} d_b) / (count1 + count2)`, undefined when
//!   `count1 + count2 = 0` (the reference then returns −1 and leaves the pair out of the MLE
//!   mean; so do we). The reference's test `local_err > 0` also drops pairs whose MLE is
//!   exactly 0, which only identical detections give; we keep those (identity → MLE 0).
//! * **Corner error** ([`corner_error`]): mean over the corners `(0,0), (0,H−1), (W−1,0),
//!   (W−1,H−1)` of image 1 of `‖w(Ĥ, c) − w(H, c)‖`; correct at ε if ≤ ε.
//! * **Matching score** ([`matching_score`]): `2 · #inliers / (N1 + N2vis)` with `N1` all
//!   keypoints of image 1 and `N2vis = #{p_2 : w(H⁻¹, p_2) ∈ [0, W1−1] x [0, H1−1]}` (the
//!   reference's `filter_points`, inclusive bound `W − 1`).
//! * **NN mAP** ([`average_precision`]): scikit-learn's `average_precision_score`:
//!   sort by decreasing score, and at every distinct score threshold `t_n` take precision `P_n`
//!   and recall `R_n`; `AP = Σ_n (R_n − R_{n−1}) P_n` with `R_0 = 0`.
//! * **Mutual nearest neighbours** ([`mutual_nearest`]) as Magic Leap's `nn_match_two_way` (used
//!   by the reference's `PointTracker`): `d(a, b) = sqrt(2 − 2 clip(â·b̂, −1, 1))` on unit
//!   vectors (SuperPoint's descriptors are unit already; float descriptors are normalised
//!   first, which changes nothing for them and makes SIFT comparable); kept if `d < 1.2` and the
//!   match is the nearest both ways. Binary descriptors are the ±1/√bits vectors of their bits,
//!   for which the same formula gives `d = 2 sqrt(hamming / bits)` — our extension: the reference
//!   applies the float formula to raw ORB bytes, which is meaningless.

use ssp_geometry::homography::warp_point;
use ssp_geometry::{Mat3, Vec2};

/// Distance threshold of repeatability / MLE / ground-truth correctness, pixels
/// (pytorch-superpoint `rep_thd = 3`, `epi = 3`).
pub const CORRECT_DISTANCE_PX: f64 = 3.0;
/// Points kept per image in repeatability (pytorch-superpoint `top_K = 1000`).
pub const REPEATABILITY_TOP_K: usize = 1000;
/// Mutual-NN descriptor distance threshold of the NN mAP (pytorch-superpoint `nn_thresh = 1.2`).
pub const NN_THRESHOLD: f64 = 1.2;
/// Corner-error thresholds reported, pixels (the paper's ε = 1, 3, 5 and three wider ones).
pub const CORNER_THRESHOLDS: [f64; 6] = [1.0, 3.0, 5.0, 10.0, 20.0, 50.0];

/// A keypoint `(x, y, score)` in pixels of its (preprocessed) image.
pub type Point = [f64; 3];

/// Descriptors of one image, one row per keypoint: the features crate's owned
/// [`ssp_features::Descriptors`] (`Float { dim, data }` / `Binary { bytes, data }`), under the
/// name the HPatches code has always used. The metrics read them through the borrowed view
/// [`ssp_features::DescriptorRows`].
pub use ssp_features::Descriptors as DescriptorRows;

fn xy(p: &Point) -> Vec2 {
    Vec2::new(p[0], p[1])
}

fn inside_open(q: &Vec2, w: usize, h: usize) -> bool {
    q.x >= 0.0 && q.x < w as f64 && q.y >= 0.0 && q.y < h as f64
}

/// The `k` best points by score (stable for ties: the earlier point wins).
fn top_k(mut pts: Vec<(Vec2, f64)>, k: usize) -> Vec<(Vec2, f64)> {
    pts.sort_by(|a, b| b.1.total_cmp(&a.1));
    pts.truncate(k);
    pts
}

/// Repeatability and localisation error of one pair (see the module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Repeatability {
    /// `(count1 + count2) / (N1 + N2)`, 0 when nothing is repeated.
    pub repeatability: f64,
    /// Mean distance of the repeated points, `None` when none is.
    pub mle: Option<f64>,
    /// Image-1 points inside image 2 (after top-k).
    pub n1: usize,
    /// Image-2 points inside image 1 (after top-k).
    pub n2: usize,
    /// Repeated image-1 points.
    pub count1: usize,
    /// Repeated image-2 points.
    pub count2: usize,
}

/// Repeatability / MLE of `kp1` (image `size1 = (W1, H1)`) and `kp2` (image `size2`) under `h`
/// (image 1 → image 2), keeping the `k` best points of each, distance threshold `eps`.
pub fn repeatability(
    kp1: &[Point],
    kp2: &[Point],
    h: &Mat3,
    size1: (usize, usize),
    size2: (usize, usize),
    k: usize,
    eps: f64,
) -> Repeatability {
    let h_inv = h.try_inverse();
    let a: Vec<(Vec2, f64)> = kp1
        .iter()
        .filter_map(|p| warp_point(h, &xy(p)).map(|q| (q, p[2])))
        .filter(|(q, _)| inside_open(q, size2.0, size2.1))
        .collect();
    let b: Vec<(Vec2, f64)> = kp2
        .iter()
        .filter(|p| {
            h_inv
                .as_ref()
                .and_then(|hi| warp_point(hi, &xy(p)))
                .is_some_and(|q| inside_open(&q, size1.0, size1.1))
        })
        .map(|p| (xy(p), p[2]))
        .collect();
    let a = top_k(a, k);
    let b = top_k(b, k);
    let (n1, n2) = (a.len(), b.len());
    let (mut count1, mut count2, mut sum) = (0usize, 0usize, 0.0f64);
    if n1 > 0 && n2 > 0 {
        let mut min_b = vec![f64::INFINITY; n2];
        for (pa, _) in &a {
            let mut best = f64::INFINITY;
            for (j, (pb, _)) in b.iter().enumerate() {
                let d = (pa - pb).norm();
                best = best.min(d);
                if d < min_b[j] {
                    min_b[j] = d;
                }
            }
            if best <= eps {
                count1 += 1;
                sum += best;
            }
        }
        for d in min_b {
            if d <= eps {
                count2 += 1;
                sum += d;
            }
        }
    }
    let repeated = count1 + count2;
    Repeatability {
        repeatability: if repeated > 0 {
            repeated as f64 / (n1 + n2) as f64
        } else {
            0.0
        },
        mle: (repeated > 0).then(|| sum / repeated as f64),
        n1,
        n2,
        count1,
        count2,
    }
}

/// Mean corner distance between `h_est` and `h_gt` over the corners of a `w x h` image 1;
/// `None` if a corner goes to infinity.
pub fn corner_error(h_est: &Mat3, h_gt: &Mat3, w: usize, h: usize) -> Option<f64> {
    ssp_geometry::homography::corner_error(h_est, h_gt, w as u32, h as u32)
}

/// Number of image-2 keypoints whose warp by `H⁻¹` lies in `[0, W1−1] x [0, H1−1]`.
///
/// `repo_quirk` reproduces what pytorch-superpoint's `evaluation.py` actually does: it passes
/// the keypoints as `(y, x)` truncated to integers to a warp that expects `(x, y)`, then
/// filters against `(W, H)`. This only changes the matching score's denominator; off by default.
pub fn visible_in_image1(
    kp2: &[Point],
    h: &Mat3,
    size1: (usize, usize),
    repo_quirk: bool,
) -> usize {
    let Some(h_inv) = h.try_inverse() else {
        return 0;
    };
    let (w, hh) = (size1.0 as f64 - 1.0, size1.1 as f64 - 1.0);
    kp2.iter()
        .filter(|p| {
            let src = if repo_quirk {
                Vec2::new(p[1].trunc(), p[0].trunc())
            } else {
                xy(p)
            };
            warp_point(&h_inv, &src)
                .is_some_and(|q| q.x >= 0.0 && q.x <= w && q.y >= 0.0 && q.y <= hh)
        })
        .count()
}

/// `2 · inliers / (n1 + n2_visible)`, 0 when the denominator is 0.
pub fn matching_score(inliers: usize, n1: usize, n2_visible: usize) -> f64 {
    let den = n1 + n2_visible;
    if den == 0 {
        0.0
    } else {
        2.0 * inliers as f64 / den as f64
    }
}

/// Whether `p2` lies within `eps` (strictly, as the reference's `norm < epi`) of `w(H, p1)`.
pub fn correct_under(h: &Mat3, p1: &Point, p2: &Point, eps: f64) -> bool {
    warp_point(h, &xy(p1)).is_some_and(|q| (q - xy(p2)).norm() < eps)
}

/// scikit-learn's `average_precision_score(labels, scores)`; `None` when there is no positive
/// (scikit-learn then warns and returns a meaningless value; the reference uses 0 instead).
pub fn average_precision(labels: &[bool], scores: &[f64]) -> Option<f64> {
    let total_pos = labels.iter().filter(|&&l| l).count();
    if total_pos == 0 || labels.len() != scores.len() {
        return None;
    }
    let mut order: Vec<usize> = (0..scores.len()).collect();
    order.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]));
    let (mut tp, mut fp) = (0usize, 0usize);
    let (mut ap, mut prev_recall) = (0.0, 0.0);
    let mut i = 0;
    while i < order.len() {
        // One threshold per distinct score: consume every tie before evaluating.
        let s = scores[order[i]];
        while i < order.len() && scores[order[i]] == s {
            if labels[order[i]] {
                tp += 1;
            } else {
                fp += 1;
            }
            i += 1;
        }
        let recall = tp as f64 / total_pos as f64;
        let precision = tp as f64 / (tp + fp) as f64;
        ap += (recall - prev_recall) * precision;
        prev_recall = recall;
    }
    Some(ap)
}

/// Descriptor distance used by the NN mAP (see the module doc): `sqrt(2 − 2 clip(â·b̂))` for
/// floats, `2 sqrt(hamming / bits)` for bit strings.
fn unit_distance_matrix(d1: &DescriptorRows, d2: &DescriptorRows) -> Option<Vec<f64>> {
    use rayon::prelude::*;
    use ssp_features::DescriptorRows as Rows;
    let (d1, d2) = (d1.rows(), d2.rows());
    let (n1, n2) = (d1.len(), d2.len());
    let mut out = vec![0.0f64; n1 * n2];
    if n1 == 0 || n2 == 0 {
        return match (d1, d2) {
            (Rows::Float { dim: a, .. }, Rows::Float { dim: b, .. })
            | (Rows::Binary { bytes: a, .. }, Rows::Binary { bytes: b, .. })
                if a == b =>
            {
                Some(out)
            }
            _ => None,
        };
    }
    match (d1, d2) {
        (Rows::Float { dim: a, data: x }, Rows::Float { dim: b, data: y }) if a == b => {
            // Unit rows in f32 (the reference's float32 arithmetic), dot products per row.
            let unit = |data: &[f32], dim: usize| -> Vec<f32> {
                let mut u = data[..data.len() / dim * dim].to_vec();
                for r in u.chunks_exact_mut(dim) {
                    let n = r.iter().map(|v| v * v).sum::<f32>().sqrt();
                    if n > 0.0 {
                        r.iter_mut().for_each(|v| *v /= n);
                    }
                }
                u
            };
            let (ux, uy) = (unit(x, a), unit(y, b));
            out.par_chunks_mut(n2)
                .zip(ux.par_chunks_exact(a))
                .for_each(|(row, ri)| {
                    for (o, rj) in row.iter_mut().zip(uy.chunks_exact(b)) {
                        let dot: f32 = ri.iter().zip(rj).map(|(u, v)| u * v).sum();
                        *o = (2.0 - 2.0 * f64::from(dot).clamp(-1.0, 1.0)).sqrt();
                    }
                });
            Some(out)
        }
        (Rows::Binary { bytes: a, data: x }, Rows::Binary { bytes: b, data: y }) if a == b => {
            // Rows packed into 64-bit words (zero padded) for the popcount.
            let words = a.div_ceil(8);
            let pack = |data: &[u8]| -> Vec<u64> {
                let mut w = vec![0u64; data.len() / a * words];
                for (r, row) in data.chunks_exact(a).enumerate() {
                    for (k, byte) in row.iter().enumerate() {
                        w[r * words + k / 8] |= u64::from(*byte) << (8 * (k % 8));
                    }
                }
                w
            };
            let (px, py) = (pack(x), pack(y));
            let bits = (a * 8) as f64;
            out.par_chunks_mut(n2)
                .zip(px.par_chunks_exact(words))
                .for_each(|(row, ri)| {
                    for (o, rj) in row.iter_mut().zip(py.chunks_exact(words)) {
                        let ham: u32 = ri.iter().zip(rj).map(|(u, v)| (u ^ v).count_ones()).sum();
                        *o = 2.0 * (f64::from(ham) / bits).sqrt();
                    }
                });
            Some(out)
        }
        _ => None,
    }
}

/// Mutual nearest neighbours with distance `< thresh` (Magic Leap's `nn_match_two_way`):
/// `(i, j, d)` in increasing `i`. `None` when the descriptors cannot be compared.
pub fn mutual_nearest(
    d1: &DescriptorRows,
    d2: &DescriptorRows,
    thresh: f64,
) -> Option<Vec<(usize, usize, f64)>> {
    let (n1, n2) = (d1.len(), d2.len());
    let dm = unit_distance_matrix(d1, d2)?;
    if n1 == 0 || n2 == 0 {
        return Some(Vec::new());
    }
    // argmin with the first minimum on ties, as numpy's argmin.
    let mut col_best = vec![(f64::INFINITY, 0usize); n2];
    let mut row_best = vec![(f64::INFINITY, 0usize); n1];
    for i in 0..n1 {
        for j in 0..n2 {
            let d = dm[i * n2 + j];
            if d < row_best[i].0 {
                row_best[i] = (d, j);
            }
            if d < col_best[j].0 {
                col_best[j] = (d, i);
            }
        }
    }
    Some(
        row_best
            .iter()
            .enumerate()
            .filter(|(i, (d, j))| *d < thresh && col_best[*j].1 == *i)
            .map(|(i, &(d, j))| (i, j, d))
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn grid_points(n: usize, seed: u64) -> Vec<Point> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|i| {
                [
                    10.0 + 300.0 * rng.random::<f64>(),
                    10.0 + 220.0 * rng.random::<f64>(),
                    1.0 - i as f64 * 1e-3,
                ]
            })
            .collect()
    }

    const SIZE: (usize, usize) = (320, 240);

    #[test]
    fn identity_gives_repeatability_one_and_mle_zero() {
        let kp = grid_points(200, 1);
        let r = repeatability(&kp, &kp, &Mat3::identity(), SIZE, SIZE, 1000, 3.0);
        assert_eq!(r.repeatability, 1.0);
        assert_eq!(r.mle, Some(0.0));
        assert_eq!((r.n1, r.n2, r.count1, r.count2), (200, 200, 200, 200));
    }

    #[test]
    fn translation_by_five_pixels() {
        // Image 2 = image 1 shifted right by 5 px: H = [1 0 5; 0 1 0; 0 0 1]. Points of image 1
        // with x >= 315 leave image 2; points of image 2 with x < 5 have no preimage.
        let h = Mat3::new(1.0, 0.0, 5.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0);
        let kp1: Vec<Point> = vec![[100.0, 50.0, 0.9], [200.0, 60.0, 0.8], [316.0, 70.0, 0.7]];
        // Detections of image 2: the first two exactly at the warped positions, one 1 px off,
        // one that is not repeated, and one outside the preimage.
        let kp2_exact: Vec<Point> = vec![[105.0, 50.0, 0.9], [205.0, 60.0, 0.8], [2.0, 5.0, 0.6]];
        let r = repeatability(&kp1, &kp2_exact, &h, SIZE, SIZE, 1000, 3.0);
        assert_eq!((r.n1, r.n2), (2, 2));
        assert_eq!(r.repeatability, 1.0);
        assert_eq!(r.mle, Some(0.0));
        // Undetected in image 2 (detector found the old position): distance 5 > 3 px.
        let kp2_same: Vec<Point> = vec![[100.0, 50.0, 0.9], [200.0, 60.0, 0.8]];
        let r = repeatability(&kp1, &kp2_same, &h, SIZE, SIZE, 1000, 3.0);
        assert_eq!(r.repeatability, 0.0);
        assert_eq!(r.mle, None);
        // One point 1 px off in y, the other 2 px off in x: rep 1, MLE = (1 + 2 + 1 + 2) / 4.
        let kp2_off: Vec<Point> = vec![[105.0, 51.0, 0.9], [207.0, 60.0, 0.8]];
        let r = repeatability(&kp1, &kp2_off, &h, SIZE, SIZE, 1000, 3.0);
        assert_eq!(r.repeatability, 1.0);
        assert!((r.mle.unwrap() - 1.5).abs() < 1e-12);
        // Matching score denominator: all of image 1 (3) plus image-2 points visible in image 1.
        assert_eq!(visible_in_image1(&kp2_exact, &h, SIZE, false), 2);
        assert_eq!(matching_score(2, 3, 2), 0.8);
        // Corner error of the identity against the translation is exactly 5.
        assert!((corner_error(&Mat3::identity(), &h, 320, 240).unwrap() - 5.0).abs() < 1e-12);
        assert!(correct_under(&h, &kp1[0], &kp2_exact[0], 3.0));
        assert!(!correct_under(&h, &kp1[0], &kp2_same[0], 3.0));
    }

    #[test]
    fn swapping_the_pair_is_consistent() {
        // A rigid motion (rotation by 3 degrees and a shift) preserves distances, so swapping
        // the images and inverting H gives the same repeatability and MLE, counts swap roles.
        let (s, c) = 3f64.to_radians().sin_cos();
        let h = Mat3::new(c, -s, 7.0, s, c, -4.0, 0.0, 0.0, 1.0);
        let kp1 = grid_points(300, 2);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut kp2: Vec<Point> = kp1
            .iter()
            .filter_map(|p| {
                let q = warp_point(&h, &Vec2::new(p[0], p[1]))?;
                Some([
                    q.x + rng.random_range(-2.0..2.0),
                    q.y + rng.random_range(-2.0..2.0),
                    p[2],
                ])
            })
            .collect();
        kp2.extend(grid_points(50, 4));
        let r12 = repeatability(&kp1, &kp2, &h, SIZE, SIZE, 1000, 3.0);
        let r21 = repeatability(&kp2, &kp1, &h.try_inverse().unwrap(), SIZE, SIZE, 1000, 3.0);
        assert!(
            r12.repeatability > 0.5 && r12.repeatability < 1.0,
            "{r12:?}"
        );
        assert!((r12.repeatability - r21.repeatability).abs() < 1e-9);
        assert!((r12.mle.unwrap() - r21.mle.unwrap()).abs() < 1e-6);
        assert_eq!((r12.n1, r12.n2), (r21.n2, r21.n1));
        assert_eq!((r12.count1, r12.count2), (r21.count2, r21.count1));
    }

    #[test]
    fn top_k_keeps_the_best_scores() {
        let kp = grid_points(50, 5);
        let r = repeatability(&kp, &kp, &Mat3::identity(), SIZE, SIZE, 10, 3.0);
        assert_eq!((r.n1, r.n2), (10, 10));
    }

    #[test]
    fn no_keypoints_give_defined_values() {
        let kp = grid_points(20, 6);
        let r = repeatability(&[], &kp, &Mat3::identity(), SIZE, SIZE, 1000, 3.0);
        assert_eq!(r.repeatability, 0.0);
        assert_eq!(r.mle, None);
        assert_eq!(matching_score(0, 0, 0), 0.0);
        let empty = DescriptorRows::Float {
            dim: 4,
            data: vec![],
        };
        let one = DescriptorRows::Float {
            dim: 4,
            data: vec![1.0, 0.0, 0.0, 0.0],
        };
        assert_eq!(mutual_nearest(&empty, &one, 1.2).unwrap(), vec![]);
        assert_eq!(average_precision(&[], &[]), None);
        assert_eq!(average_precision(&[false, false], &[0.1, 0.2]), None);
    }

    #[test]
    fn average_precision_matches_scikit_learn() {
        // sklearn.metrics.average_precision_score([0, 0, 1, 1], [0.1, 0.4, 0.35, 0.8]) = 0.8333…
        let ap = average_precision(&[false, false, true, true], &[0.1, 0.4, 0.35, 0.8]).unwrap();
        assert!((ap - 0.833_333_333_333_333_4).abs() < 1e-12, "{ap}");
        // Ties form one threshold: ([1, 0, 1], [0.5, 0.5, 0.2]) -> 0.5*0.5 + 0.5*(2/3) = 0.58333.
        let ap = average_precision(&[true, false, true], &[0.5, 0.5, 0.2]).unwrap();
        assert!((ap - (0.25 + 1.0 / 3.0)).abs() < 1e-12, "{ap}");
        // All positives: 1.
        assert_eq!(average_precision(&[true, true], &[0.3, 0.1]), Some(1.0));
    }

    #[test]
    fn mutual_nearest_neighbours() {
        let d1 = DescriptorRows::Float {
            dim: 2,
            data: vec![1.0, 0.0, 0.0, 1.0, 0.7, 0.7],
        };
        let d2 = DescriptorRows::Float {
            dim: 2,
            data: vec![0.0, 2.0, 0.99, 0.1],
        };
        let m = mutual_nearest(&d1, &d2, 1.2).unwrap();
        // Row 0 -> col 1 (mutual), row 1 -> col 0 (mutual), row 2's nearest is col 1 whose
        // nearest is row 0: dropped.
        assert_eq!(
            m.iter().map(|&(i, j, _)| (i, j)).collect::<Vec<_>>(),
            vec![(0, 1), (1, 0)]
        );
        assert!(m[1].2.abs() < 1e-9);
        // Binary: identical strings at distance 0, complementary at 2.
        let b1 = DescriptorRows::Binary {
            bytes: 1,
            data: vec![0b1010_1010, 0xFF],
        };
        let b2 = DescriptorRows::Binary {
            bytes: 1,
            data: vec![0b1010_1010, 0x00],
        };
        let m = mutual_nearest(&b1, &b2, 1.2).unwrap();
        assert_eq!(m, vec![(0, 0, 0.0)]);
        assert!(mutual_nearest(&b1, &d1, 1.2).is_none());
    }
}
