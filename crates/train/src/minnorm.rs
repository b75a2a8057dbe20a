//! Minimum-norm point of the convex hull of gradients (MGDA; Sener & Koltun 2018,
//! "Multi-Task Learning as Multi-Objective Optimization", Alg. 2).
//!
//! Solve `min_w ‖Σ_i w_i g_i‖² = wᵀ G w` s.t. `w ≥ 0`, `Σ w_i = 1`, with the Gram matrix
//! `G_ij = g_iᵀ g_j`. For the few tasks of multi-task training the problem is solved exactly by
//! enumerating supports `S`: on a support the equality-constrained minimum solves the bordered
//! KKT system `G_S w_S = μ 1`, `1ᵀ w_S = 1`;
//! it is the solution when `w_S ≥ 0` and the KKT condition `(G w)_j ≥ wᵀ G w` holds for every `j`.
//! For two gradients this reduces to the closed form `γ = clamp((g₂ − g₁)ᵀ g₂ / ‖g₁ − g₂‖², 0, 1)`.
//! For more than [`MAX_EXACT_TASKS`] tasks, or singular supports only, Frank–Wolfe with exact
//! line search (Sener & Koltun's solver) is used.

use nalgebra::{DMatrix, DVector};

/// Tasks up to which the exact support enumeration is used (2^n − 1 supports).
pub const MAX_EXACT_TASKS: usize = 10;
/// Frank–Wolfe iterations.
const FW_ITERS: usize = 2000;
/// Frank–Wolfe stopping tolerance on the weight change.
const FW_TOL: f64 = 1e-10;
/// KKT slack and negative-weight tolerance (relative to the objective scale).
const KKT_TOL: f64 = 1e-9;

/// Gram matrix of vectors.
pub fn gram(vs: &[Vec<f64>]) -> DMatrix<f64> {
    let n = vs.len();
    DMatrix::from_fn(n, n, |i, j| {
        vs[i].iter().zip(&vs[j]).map(|(a, b)| a * b).sum()
    })
}

/// Closed form for two vectors given `G`.
fn two(g: &DMatrix<f64>) -> Vec<f64> {
    let d = g[(0, 0)] + g[(1, 1)] - 2.0 * g[(0, 1)];
    if d <= f64::EPSILON {
        return vec![0.5, 0.5];
    }
    let gamma = ((g[(1, 1)] - g[(0, 1)]) / d).clamp(0.0, 1.0);
    vec![gamma, 1.0 - gamma]
}

/// Min-norm weights for Gram matrix `g` (n x n, symmetric positive semi-definite).
pub fn min_norm_weights(g: &DMatrix<f64>) -> Vec<f64> {
    let n = g.nrows();
    match n {
        0 => return Vec::new(),
        1 => return vec![1.0],
        2 => return two(g),
        _ => {}
    }
    let scale = (0..n)
        .map(|i| g[(i, i)].abs())
        .fold(0.0, f64::max)
        .max(f64::MIN_POSITIVE);
    if n <= MAX_EXACT_TASKS {
        let mut best: Option<(f64, Vec<f64>)> = None;
        for mask in 1u32..(1u32 << n) {
            let idx: Vec<usize> = (0..n).filter(|&i| mask & (1 << i) != 0).collect();
            let k = idx.len();
            // Bordered KKT system [[G_S, 1], [1ᵀ, 0]] [w; −μ] = [0; 1] (valid also when G_S is
            // singular but the support is affinely independent).
            let m = DMatrix::from_fn(k + 1, k + 1, |a, b| match (a < k, b < k) {
                (true, true) => g[(idx[a], idx[b])],
                (true, false) | (false, true) => 1.0,
                (false, false) => 0.0,
            });
            let mut rhs = DVector::from_element(k + 1, 0.0);
            rhs[k] = 1.0;
            let Some(sol) = m.lu().solve(&rhs) else {
                continue;
            };
            let ws = sol.rows(0, k).into_owned();
            if !ws.iter().all(|v| v.is_finite()) {
                continue;
            }
            if ws.iter().any(|&w| w < -KKT_TOL) {
                continue;
            }
            let mut w = vec![0.0; n];
            for (a, &i) in idx.iter().enumerate() {
                w[i] = ws[a].max(0.0);
            }
            let wv = DVector::from_vec(w.clone());
            let gw = g * &wv;
            let obj = wv.dot(&gw);
            if (0..n).any(|j| gw[j] < obj - KKT_TOL * scale) {
                continue;
            }
            if best.as_ref().is_none_or(|(o, _)| obj < *o) {
                best = Some((obj, w));
            }
        }
        if let Some((_, w)) = best {
            return w;
        }
    }
    frank_wolfe(g)
}

/// Frank–Wolfe with exact line search on the simplex.
fn frank_wolfe(g: &DMatrix<f64>) -> Vec<f64> {
    let n = g.nrows();
    let mut w = DVector::from_element(n, 1.0 / n as f64);
    for _ in 0..FW_ITERS {
        let gw = g * &w;
        let t = (0..n).min_by(|&a, &b| gw[a].total_cmp(&gw[b])).unwrap_or(0);
        // Line search between v1 = Σ w_i g_i and v2 = g_t.
        let v1v1 = w.dot(&gw);
        let v1v2 = gw[t];
        let v2v2 = g[(t, t)];
        let d = v1v1 + v2v2 - 2.0 * v1v2;
        if d <= f64::EPSILON {
            break;
        }
        let gamma = ((v2v2 - v1v2) / d).clamp(0.0, 1.0);
        let mut next = &w * gamma;
        next[t] += 1.0 - gamma;
        let change = (&next - &w).norm();
        w = next;
        if change < FW_TOL {
            break;
        }
    }
    w.iter().copied().collect()
}

/// Min-norm convex combination of vectors: `(weights, Σ w_i v_i)`.
pub fn min_norm_combination(vs: &[Vec<f64>]) -> (Vec<f64>, Vec<f64>) {
    let w = min_norm_weights(&gram(vs));
    let dim = vs.first().map_or(0, Vec::len);
    let mut c = vec![0.0; dim];
    for (wi, v) in w.iter().zip(vs) {
        for (ci, vi) in c.iter_mut().zip(v) {
            *ci += wi * vi;
        }
    }
    (w, c)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn assert_close(a: &[f64], b: &[f64], tol: f64) {
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() < tol, "{a:?} vs {b:?}");
        }
    }

    #[test]
    fn two_gradients_known_answers() {
        // Orthogonal unit vectors: midpoint.
        let (w, c) = min_norm_combination(&[vec![1.0, 0.0], vec![0.0, 1.0]]);
        assert_close(&w, &[0.5, 0.5], 1e-12);
        assert_close(&c, &[0.5, 0.5], 1e-12);
        // (2,0) and (0,1): γ = 1/5 -> c = (0.4, 0.8), orthogonal to g1 - g2.
        let (w, c) = min_norm_combination(&[vec![2.0, 0.0], vec![0.0, 1.0]]);
        assert_close(&w, &[0.2, 0.8], 1e-12);
        assert_close(&c, &[0.4, 0.8], 1e-12);
        // Aligned: the shorter one alone.
        let (w, _) = min_norm_combination(&[vec![3.0, 0.0], vec![1.0, 0.0]]);
        assert_close(&w, &[0.0, 1.0], 1e-12);
    }

    #[test]
    fn three_gradients_known_answers() {
        // e1, e2, e3: centroid.
        let e = [
            vec![1.0, 0.0, 0.0],
            vec![0.0, 1.0, 0.0],
            vec![0.0, 0.0, 1.0],
        ];
        let (w, _) = min_norm_combination(&e);
        assert_close(&w, &[1.0 / 3.0; 3], 1e-12);
        // (1,0), (0,1), (1,1): the min-norm point (½,½) lies on the first edge, w3 = 0.
        let (w, c) = min_norm_combination(&[vec![1.0, 0.0], vec![0.0, 1.0], vec![1.0, 1.0]]);
        assert_close(&w, &[0.5, 0.5, 0.0], 1e-12);
        assert_close(&c, &[0.5, 0.5], 1e-12);
        // Origin inside the hull of (1,0), (-1,1), (-1,-1): c = 0 with w = (1/2, 1/4, 1/4).
        let (w, c) = min_norm_combination(&[vec![1.0, 0.0], vec![-1.0, 1.0], vec![-1.0, -1.0]]);
        assert_close(&w, &[0.5, 0.25, 0.25], 1e-12);
        assert_close(&c, &[0.0, 0.0], 1e-12);
    }

    #[test]
    fn frank_wolfe_agrees_with_exact() {
        let vs = [
            vec![1.0, 0.2, 0.0],
            vec![0.1, 1.0, 0.3],
            vec![-0.2, 0.4, 1.0],
        ];
        let g = gram(&vs);
        let exact = min_norm_weights(&g);
        let fw = frank_wolfe(&g);
        assert_close(&exact, &fw, 2e-3);
    }
}
