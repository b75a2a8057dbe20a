//! Pose-graph optimisation over Sim(3) / SE(3) and ORB-SLAM2's essential graph.
//!
//! **Unknowns**: one similarity `S_iw` (world → camera i, `p_c = s R p_w + t`) per vertex,
//! updated left-multiplicatively `S_iw ← exp(δᵢ) S_iw` with `δ = (ρ, ω, σ)` (Strasdat 2012;
//! [`Sim3::exp`]). With `fix_scale` (stereo: scale is observable) `σ` is not a free variable and
//! the problem is an SE(3) pose graph.
//!
//! **Edges**: a relative measurement `S_ij ≈ S_iw S_jw⁻¹` with residual
//! `e_ij = log(S_ij · S_jw · S_iw⁻¹) ∈ ℝ⁷` and information `w_ij I₇` (ORB-SLAM2's `EdgeSim3`,
//! identity information). The cost `F = Σ w_ij ‖e_ij‖²` is minimised by Levenberg–Marquardt on
//! the normal equations `(H + λ diag H) δ = −b`, `H = Σ Jᵀ w J`, `b = Σ Jᵀ w e`, solved with
//! faer's dense Cholesky; damping as in [`super::ba`] (Nielsen).
//!
//! **Units**: identity information weighs one unit of translation like one radian and one
//! e-fold of scale. A stereo map is metric, so that is a fixed choice; a monocular map's unit
//! is arbitrary, and there the translation residual is divided by the map's median scene depth
//! ([`PoseGraph::translation_unit`]), the unit ORB-SLAM2's initialisation gives a monocular map.
//! Without it the solution depends on the unit: measured in metres on the monocular ring of
//! `tests/loop_sim3.rs` (3.1 m between keyframes, points ~10 m away), the free vertices
//! shrink their scale to shrink the loop's translation residuals, and the first lap comes out
//! 45 % too large.
//!
//! **Jacobians**: central finite differences of the exact residual (step 1e-6), as g2o does for
//! `EdgeSim3` (which has no analytic linearisation). Near convergence they equal the first-order
//! analytic form `∂e/∂δⱼ = Ad(S_ij)`, `∂e/∂δᵢ = −I` (to O(‖e‖)); a unit test checks both.
//!
//! **Sim(3) log**: `ω = log R`, `σ = ln s`, `ρ = W⁻¹ t` where `W` (the matrix of `exp`) is read
//! off column by column as the translations of `exp((e_k, ω, σ))` (the translation of `exp` is
//! linear in `ρ`).
//!
//! **Essential graph** (ORB-SLAM2 `Optimizer::OptimizeEssentialGraph`): vertices are the live
//! keyframes, initialised with the loop-corrected `S_iw` where known, else their `T_iw`; the
//! loop keyframe is fixed. Edges: the new loop connections (measured from the corrected poses),
//! the spanning tree, past loop edges and covisibility edges of weight ≥
//! [`ESSENTIAL_MIN_WEIGHT`] (all measured from the *non-corrected* poses). After optimisation
//! each keyframe gets `T_iw = [R | t/s]` and every map point is moved with its reference
//! keyframe (or the keyframe that corrected it during loop fusion):
//! `p_w ← S_rw,new⁻¹ (S_rw,old p_w)`.
//!
//! **Solver**: the dense Cholesky up to [`MAX_DENSE_VERTICES`] free vertices (the maps of every
//! sequence measured before the long runs), faer's sparse Cholesky of [`super::sparse`] above
//! it. A loop closed at keyframe 1225 of the full KITTI 00 path needed 1225 free vertices,
//! whose dense system the first version refused (it capped the graph at 1000), ending the run;
//! at 779 vertices the dense solve took 9.9 s, the sparse one 1.1 s (to the same cost).

use super::sparse::LowerTriplets;
use crate::map::{scene_median_depth, KeyFrameId, Map, MapPointId};
use crate::{Result, SlamError};
use faer::linalg::solvers::Solve;
use faer::{Mat, Side};
use nalgebra::{Matrix3, SMatrix, SVector};
use ssp_geometry::{so3, Se3, Sim3, Vec3};
use std::collections::{BTreeMap, BTreeSet};

/// 7-vector of the Sim(3) algebra, `(ρ, ω, σ)`.
pub type Vec7 = SVector<f64, 7>;
type Mat7 = SMatrix<f64, 7, 7>;

/// Covisibility weight for an edge of the essential graph (ORB-SLAM2: 100).
pub const ESSENTIAL_MIN_WEIGHT: usize = 100;
/// Free vertices above which the sparse solver takes over (the dense one at 779 vertices: 9.9 s
/// against 1.1 s, `cargo run -p ssp-slam --release --example pose_graph`).
pub const MAX_DENSE_VERTICES: usize = 300;
/// Finite-difference step of the numerical Jacobians.
const FD_STEP: f64 = 1e-6;
/// Damping bounds (as [`super::ba`]).
const MIN_LAMBDA: f64 = 1e-12;
/// See [`MIN_LAMBDA`].
const MAX_LAMBDA: f64 = 1e16;

/// A 7-vector from its entries `(ρ, ω, σ)`.
pub fn v7(v: [f64; 7]) -> Vec7 {
    Vec7::from_row_slice(&v)
}

/// The logarithm of a similarity, `(ρ, ω, σ)` with `exp(log S) = S`.
pub fn sim3_log(S: &Sim3) -> Vec7 {
    let omega = so3::log(&S.rotation);
    let sigma = S.scale.ln();
    let mut w = Matrix3::zeros();
    for k in 0..3 {
        let mut z = Vec7::zeros();
        z[k] = 1.0;
        z[3] = omega.x;
        z[4] = omega.y;
        z[5] = omega.z;
        z[6] = sigma;
        w.set_column(k, &Sim3::exp(&z).translation);
    }
    // W is invertible for |ω| < 2π (its eigenvalues are non-zero there).
    let rho = w.lu().solve(&S.translation).unwrap_or(S.translation);
    v7([rho.x, rho.y, rho.z, omega.x, omega.y, omega.z, sigma])
}

/// The adjoint of a similarity on `(ρ, ω, σ)`: `exp(Ad(S) δ) = S exp(δ) S⁻¹`.
pub fn sim3_adjoint(S: &Sim3) -> Mat7 {
    let r = S.rotation;
    let t_hat = so3::hat(&S.translation);
    let mut a = Mat7::zeros();
    a.fixed_view_mut::<3, 3>(0, 0).copy_from(&(r * S.scale));
    a.fixed_view_mut::<3, 3>(0, 3).copy_from(&(t_hat * r));
    a.fixed_view_mut::<3, 1>(0, 6).copy_from(&(-S.translation));
    a.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    a[(6, 6)] = 1.0;
    a
}

/// A relative measurement between vertices `i` and `j`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseGraphEdge {
    /// First vertex.
    pub i: usize,
    /// Second vertex.
    pub j: usize,
    /// Measured `S_ij = S_iw S_jw⁻¹`.
    pub S_ij: Sim3,
    /// Scalar information.
    pub weight: f64,
}

/// A pose graph; solving updates `poses` in place.
#[derive(Debug, Clone)]
pub struct PoseGraph {
    /// World → camera similarities `S_iw`.
    pub poses: Vec<Sim3>,
    /// Whether each vertex is held fixed.
    pub fixed: Vec<bool>,
    /// Edges.
    pub edges: Vec<PoseGraphEdge>,
    /// SE(3) graph (scale held at its value) instead of Sim(3).
    pub fix_scale: bool,
    /// Length that counts as one unit of translation residual: the information is
    /// `diag(1/u², 1/u², 1/u², 1, 1, 1, 1)` (1 = ORB-SLAM2's identity information). See the
    /// module doc, "Units".
    pub translation_unit: f64,
}

/// Options of [`optimize_pose_graph`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseGraphOptions {
    /// Maximum LM iterations (ORB-SLAM2's essential graph: 20).
    pub max_iterations: usize,
    /// `τ` of the initial damping `λ₀ = τ · max diag H`.
    pub initial_lambda_factor: f64,
    /// Stop when an accepted step decreases the cost by less than this fraction.
    pub relative_tolerance: f64,
    /// Free vertices up to which the normal equations are solved dense (above: sparse).
    pub max_dense_vertices: usize,
}

impl Default for PoseGraphOptions {
    fn default() -> Self {
        Self {
            max_iterations: 20,
            initial_lambda_factor: 1e-8,
            relative_tolerance: 1e-12,
            max_dense_vertices: MAX_DENSE_VERTICES,
        }
    }
}

/// What the optimiser did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseGraphReport {
    /// Cost before.
    pub initial_cost: f64,
    /// Cost after.
    pub final_cost: f64,
    /// Iterations (linearisations).
    pub iterations: usize,
}

/// `e_ij = log(S_ij S_jw S_iw⁻¹)`.
pub fn edge_residual(S_ij: &Sim3, S_iw: &Sim3, S_jw: &Sim3) -> Vec7 {
    sim3_log(&S_ij.compose(S_jw).compose(&S_iw.inverse()))
}

/// Numerical Jacobians `(∂e/∂δᵢ, ∂e/∂δⱼ)` of [`edge_residual`] under left updates.
pub fn edge_jacobians(S_ij: &Sim3, S_iw: &Sim3, S_jw: &Sim3) -> (Mat7, Mat7) {
    let mut ji = Mat7::zeros();
    let mut jj = Mat7::zeros();
    for k in 0..7 {
        let mut d = Vec7::zeros();
        d[k] = FD_STEP;
        let plus = Sim3::exp(&d);
        let minus = Sim3::exp(&(-d));
        let ci = (edge_residual(S_ij, &plus.compose(S_iw), S_jw)
            - edge_residual(S_ij, &minus.compose(S_iw), S_jw))
            / (2.0 * FD_STEP);
        let cj = (edge_residual(S_ij, S_iw, &plus.compose(S_jw))
            - edge_residual(S_ij, S_iw, &minus.compose(S_jw)))
            / (2.0 * FD_STEP);
        ji.set_column(k, &ci);
        jj.set_column(k, &cj);
    }
    (ji, jj)
}

impl PoseGraph {
    fn validate(&self) -> Result<()> {
        if self.fixed.len() != self.poses.len() {
            return Err(SlamError::InvalidProblem(format!(
                "pose graph: {} poses but {} fixed flags",
                self.poses.len(),
                self.fixed.len()
            )));
        }
        for (k, e) in self.edges.iter().enumerate() {
            if e.i >= self.poses.len() || e.j >= self.poses.len() || e.i == e.j {
                return Err(SlamError::InvalidProblem(format!(
                    "pose graph edge {k} joins {} and {} ({} vertices)",
                    e.i,
                    e.j,
                    self.poses.len()
                )));
            }
            if !(e.weight.is_finite() && e.weight > 0.0) {
                return Err(SlamError::InvalidProblem(format!(
                    "pose graph edge {k} has weight {}",
                    e.weight
                )));
            }
        }
        if !(self.translation_unit.is_finite() && self.translation_unit > 0.0) {
            return Err(SlamError::InvalidProblem(format!(
                "pose graph translation unit {}",
                self.translation_unit
            )));
        }
        if let Some(k) = self.poses.iter().position(|p| {
            !(p.scale.is_finite()
                && p.scale > 0.0
                && p.translation
                    .iter()
                    .chain(p.rotation.iter())
                    .all(|v| v.is_finite()))
        }) {
            return Err(SlamError::InvalidProblem(format!(
                "pose graph vertex {k} is not a finite similarity"
            )));
        }
        Ok(())
    }

    /// Total cost `Σ w ‖D e‖²` at the given poses (`D` = [`Self::translation_unit`] scaling).
    pub fn cost_at(&self, poses: &[Sim3]) -> f64 {
        self.edges
            .iter()
            .map(|e| {
                let r = self.whiten(edge_residual(&e.S_ij, &poses[e.i], &poses[e.j]));
                e.weight * r.norm_squared()
            })
            .sum()
    }

    /// `D e`: the translation part of a residual in units of [`Self::translation_unit`].
    fn whiten(&self, mut e: Vec7) -> Vec7 {
        let inv = 1.0 / self.translation_unit;
        for k in 0..3 {
            e[k] *= inv;
        }
        e
    }

    /// `D J` for a Jacobian of [`edge_residual`].
    fn whiten_jacobian(&self, mut j: Mat7) -> Mat7 {
        let inv = 1.0 / self.translation_unit;
        for r in 0..3 {
            for c in 0..7 {
                j[(r, c)] *= inv;
            }
        }
        j
    }
}

/// Levenberg–Marquardt on the pose graph (see the module doc).
pub fn optimize_pose_graph(
    graph: &mut PoseGraph,
    options: &PoseGraphOptions,
) -> Result<PoseGraphReport> {
    graph.validate()?;
    let dof = if graph.fix_scale { 6 } else { 7 };
    let mut block = vec![usize::MAX; graph.poses.len()];
    let mut n_free = 0;
    for (k, f) in graph.fixed.iter().enumerate() {
        if !f {
            block[k] = n_free;
            n_free += 1;
        }
    }
    let initial_cost = graph.cost_at(&graph.poses);
    let mut report = PoseGraphReport {
        initial_cost,
        final_cost: initial_cost,
        iterations: 0,
    };
    if n_free == 0 || graph.edges.is_empty() {
        return Ok(report);
    }
    // Dense normal equations up to MAX_DENSE_VERTICES free vertices (the arithmetic of every
    // map measured so far), the sparse Cholesky of `super::sparse` above (KITTI-length maps).
    let sparse = n_free > options.max_dense_vertices;
    let dim = dof * n_free;
    let mut cost = initial_cost;
    let mut lambda = -1.0;
    let mut nu = 2.0;
    for _ in 0..options.max_iterations {
        report.iterations += 1;
        // Linearise.
        let mut h = if sparse {
            Vec::new()
        } else {
            vec![0.0; dim * dim]
        };
        let mut lower: BTreeMap<(usize, usize), Mat7> = BTreeMap::new();
        let mut b = vec![0.0; dim];
        for e in &graph.edges {
            let (Si, Sj) = (&graph.poses[e.i], &graph.poses[e.j]);
            let r = graph.whiten(edge_residual(&e.S_ij, Si, Sj));
            let (ji, jj) = edge_jacobians(&e.S_ij, Si, Sj);
            let (ji, jj) = (graph.whiten_jacobian(ji), graph.whiten_jacobian(jj));
            let blocks = [(block[e.i], ji), (block[e.j], jj)];
            for &(ba, ja) in &blocks {
                if ba == usize::MAX {
                    continue;
                }
                let g = ja.transpose() * r * e.weight;
                for p in 0..dof {
                    b[dof * ba + p] += g[p];
                }
                for &(bb, jb) in &blocks {
                    if bb == usize::MAX {
                        continue;
                    }
                    let hab = ja.transpose() * jb * e.weight;
                    if sparse {
                        if ba >= bb {
                            *lower.entry((ba, bb)).or_insert_with(Mat7::zeros) += hab;
                        }
                        continue;
                    }
                    for q in 0..dof {
                        for p in 0..dof {
                            h[(dof * bb + q) * dim + dof * ba + p] += hab[(p, q)];
                        }
                    }
                }
            }
        }
        let h_diag: Vec<f64> = if sparse {
            let mut d = vec![0.0; dim];
            for (&(ba, bb), blk) in &lower {
                if ba == bb {
                    for p in 0..dof {
                        d[dof * ba + p] = blk[(p, p)];
                    }
                }
            }
            d
        } else {
            (0..dim).map(|k| h[k * dim + k]).collect()
        };
        if lambda < 0.0 {
            let max_diag = h_diag.iter().copied().fold(0.0, f64::max);
            lambda = (options.initial_lambda_factor * max_diag).max(MIN_LAMBDA);
        }
        let mut accepted = false;
        while !accepted && lambda < MAX_LAMBDA {
            let step: Option<Vec<f64>> = if sparse {
                let mut t = LowerTriplets::new(dim);
                t.reserve(lower.len() * dof * dof);
                let mut v = vec![0.0; dof * dof];
                for (&(ba, bb), blk) in &lower {
                    for q in 0..dof {
                        for p in 0..dof {
                            v[q * dof + p] = blk[(p, q)];
                        }
                    }
                    if ba == bb {
                        for p in 0..dof {
                            v[p * dof + p] += lambda * h_diag[dof * ba + p].max(1e-9);
                        }
                    }
                    t.add_block(dof * ba, dof * bb, dof, &v);
                }
                let rhs: Vec<f64> = b.iter().map(|v| -v).collect();
                t.solve(&rhs)
            } else {
                let mut a = Mat::<f64>::from_fn(dim, dim, |r, c| h[c * dim + r]);
                for k in 0..dim {
                    a[(k, k)] += lambda * h_diag[k].max(1e-9);
                }
                let mut rhs = Mat::<f64>::from_fn(dim, 1, |r, _| -b[r]);
                a.llt(Side::Lower).ok().map(|llt| {
                    llt.solve_in_place(rhs.as_mut());
                    (0..dim).map(|r| rhs[(r, 0)]).collect()
                })
            };
            let Some(step) = step else {
                lambda *= nu;
                nu *= 2.0;
                continue;
            };
            let trial: Vec<Sim3> = graph
                .poses
                .iter()
                .enumerate()
                .map(|(k, S)| {
                    if block[k] == usize::MAX {
                        return *S;
                    }
                    let mut d = Vec7::zeros();
                    for p in 0..dof {
                        d[p] = step[dof * block[k] + p];
                    }
                    let mut n = Sim3::exp(&d).compose(S);
                    n.rotation = so3::orthonormalize(&n.rotation);
                    n
                })
                .collect();
            let new_cost = graph.cost_at(&trial);
            // Predicted decrease: δᵀ(λ D δ − b).
            let mut predicted = 0.0;
            for k in 0..dim {
                let d = step[k];
                predicted += d * (lambda * h_diag[k].max(1e-9) * d - b[k]);
            }
            if new_cost.is_finite() && new_cost < cost {
                let rho = if predicted > 0.0 {
                    (cost - new_cost) / predicted
                } else {
                    1.0
                };
                lambda *= (1.0_f64 / 3.0).max(1.0 - (2.0 * rho - 1.0).powi(3));
                lambda = lambda.max(MIN_LAMBDA);
                nu = 2.0;
                let rel = (cost - new_cost) / cost.max(f64::MIN_POSITIVE);
                graph.poses = trial;
                cost = new_cost;
                accepted = true;
                if rel < options.relative_tolerance {
                    report.final_cost = cost;
                    return Ok(report);
                }
            } else {
                lambda *= nu;
                nu *= 2.0;
            }
        }
        if !accepted {
            break;
        }
    }
    report.final_cost = cost;
    Ok(report)
}

/// A keyframe pose as a similarity of scale 1.
pub fn sim3_of(T_c_w: &Se3) -> Sim3 {
    Sim3::from_se3(T_c_w)
}

/// The rigid pose `[R | t/s]` of a similarity `S_cw` (ORB-SLAM2's conversion back to SE(3)).
pub fn se3_of(S_cw: &Sim3) -> Se3 {
    Se3::new(
        so3::orthonormalize(&S_cw.rotation),
        S_cw.translation / S_cw.scale,
    )
}

/// The inputs of the essential-graph optimisation after a loop.
#[derive(Debug, Clone, Default)]
pub struct EssentialGraphInput {
    /// The loop keyframe (held fixed).
    pub loop_kf: Option<KeyFrameId>,
    /// Loop-corrected `S_iw` of the current keyframe's neighbourhood.
    pub corrected: BTreeMap<KeyFrameId, Sim3>,
    /// Their poses before the correction.
    pub non_corrected: BTreeMap<KeyFrameId, Sim3>,
    /// New covisibility links created by loop fusion (keyframe → loop-side keyframes).
    pub loop_connections: BTreeMap<KeyFrameId, BTreeSet<KeyFrameId>>,
    /// Loop edges of earlier loops (and of this one), kept forever (ORB-SLAM2 `mspLoopEdges`).
    pub loop_edges: Vec<(KeyFrameId, KeyFrameId)>,
    /// Map points already moved by loop fusion, with the keyframe that moved them.
    pub corrected_points: BTreeMap<MapPointId, KeyFrameId>,
    /// SE(3) (stereo) instead of Sim(3) (monocular).
    pub fix_scale: bool,
}

/// What [`optimize_essential_graph`] did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EssentialGraphReport {
    /// Vertices (live keyframes).
    pub vertices: usize,
    /// Edges by kind: loop connections, spanning tree, past loop edges, covisibility.
    pub edges: [usize; 4],
    /// The optimiser's report.
    pub optimiser: PoseGraphReport,
}

/// Builds ORB-SLAM2's essential graph over the live keyframes of `map`, optimises it and
/// applies the result to keyframes and map points (see the module doc).
pub fn optimize_essential_graph(
    map: &mut Map,
    input: &EssentialGraphInput,
) -> Result<EssentialGraphReport> {
    let ids: Vec<KeyFrameId> = map.keyframes().map(|k| k.id).collect();
    let index: BTreeMap<KeyFrameId, usize> = ids.iter().enumerate().map(|(i, &k)| (k, i)).collect();
    let mut poses = Vec::with_capacity(ids.len());
    let mut original = Vec::with_capacity(ids.len());
    for &k in &ids {
        let kf = map.keyframe(k)?;
        let s = input
            .corrected
            .get(&k)
            .copied()
            .unwrap_or_else(|| sim3_of(&kf.T_c_w));
        poses.push(s);
        original.push(s);
    }
    // Measurements come from the non-corrected poses where known.
    let measured = |k: KeyFrameId, i: usize| -> Sim3 {
        input.non_corrected.get(&k).copied().unwrap_or(original[i])
    };
    let fixed_kf = input.loop_kf.or(ids.first().copied());
    let fixed: Vec<bool> = ids.iter().map(|&k| Some(k) == fixed_kf).collect();
    let mut edges = Vec::new();
    let mut counts = [0usize; 4];
    let mut inserted: BTreeSet<(usize, usize)> = BTreeSet::new();
    let key = |a: usize, b: usize| (a.min(b), a.max(b));
    // 1. New loop connections, measured from the corrected poses.
    for (&k, linked) in &input.loop_connections {
        let Some(&i) = index.get(&k) else { continue };
        for &l in linked {
            let Some(&j) = index.get(&l) else { continue };
            if i == j || !inserted.insert(key(i, j)) {
                continue;
            }
            edges.push(PoseGraphEdge {
                i,
                j,
                S_ij: poses[i].compose(&poses[j].inverse()),
                weight: 1.0,
            });
            counts[0] += 1;
        }
    }
    // 2.–4. Spanning tree, past loop edges, strong covisibility.
    let past: BTreeSet<(KeyFrameId, KeyFrameId)> = input
        .loop_edges
        .iter()
        .map(|&(a, b)| (a.min(b), a.max(b)))
        .collect();
    for (i, &k) in ids.iter().enumerate() {
        let kf = map.keyframe(k)?;
        let S_iw = measured(k, i);
        let mut add = |j: usize, l: KeyFrameId, kind: usize, edges: &mut Vec<PoseGraphEdge>| {
            if i == j || !inserted.insert(key(i, j)) {
                return;
            }
            edges.push(PoseGraphEdge {
                i,
                j,
                S_ij: S_iw.compose(&measured(l, j).inverse()),
                weight: 1.0,
            });
            counts[kind] += 1;
        };
        if let Some(p) = kf.parent() {
            if let Some(&j) = index.get(&p) {
                add(j, p, 1, &mut edges);
            }
        }
        for &(a, b) in &past {
            let other = if a == k {
                b
            } else if b == k {
                a
            } else {
                continue;
            };
            if let Some(&j) = index.get(&other) {
                add(j, other, 2, &mut edges);
            }
        }
        for &(l, w) in kf.covisibles() {
            if w < ESSENTIAL_MIN_WEIGHT {
                break;
            }
            if Some(l) == kf.parent() || kf.children().contains(&l) {
                continue;
            }
            if let Some(&j) = index.get(&l) {
                if j < i {
                    continue;
                }
                add(j, l, 3, &mut edges);
            }
        }
    }
    // Units (module doc): a monocular map's unit is arbitrary, so its translation residuals
    // are measured in its median scene depth, the unit ORB-SLAM2's initialisation gives it.
    let translation_unit = if input.fix_scale {
        1.0
    } else {
        let mut depths: Vec<f64> = map
            .keyframes()
            .filter_map(|kf| scene_median_depth(map, kf))
            .filter(|d| d.is_finite() && *d > 0.0)
            .collect();
        depths.sort_by(f64::total_cmp);
        depths.get(depths.len() / 2).copied().unwrap_or(1.0)
    };
    let mut graph = PoseGraph {
        poses,
        fixed,
        edges,
        fix_scale: input.fix_scale,
        translation_unit,
    };
    let optimiser = optimize_pose_graph(&mut graph, &PoseGraphOptions::default())?;
    // Keyframes.
    for (i, &k) in ids.iter().enumerate() {
        map.keyframe_mut(k)?.T_c_w = se3_of(&graph.poses[i]);
    }
    // Map points move with their reference (or correcting) keyframe.
    let points: Vec<(MapPointId, KeyFrameId)> = map
        .map_points()
        .map(|p| {
            (
                p.id,
                input
                    .corrected_points
                    .get(&p.id)
                    .copied()
                    .unwrap_or(p.ref_kf),
            )
        })
        .collect();
    for (m, r) in points {
        let Some(&i) = index.get(&r) else { continue };
        let p = map.map_point_mut(m)?;
        let p_c = original[i].transform_point(&p.p_w);
        p.p_w = graph.poses[i].inverse().transform_point(&p_c);
        map.update_normal_and_depth(m)?;
    }
    Ok(EssentialGraphReport {
        vertices: ids.len(),
        edges: counts,
        optimiser,
    })
}

/// Helper for tests and callers: the camera centre of `S_cw` in the world.
pub fn sim3_center(S_cw: &Sim3) -> Vec3 {
    S_cw.inverse().translation
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random_sim3(rng: &mut ChaCha8Rng, t: f64, r: f64, s: f64) -> Sim3 {
        let mut z = Vec7::zeros();
        for k in 0..3 {
            z[k] = rng.random_range(-t..t);
            z[k + 3] = rng.random_range(-r..r);
        }
        if s > 0.0 {
            z[6] = rng.random_range(-s..s);
        }
        Sim3::exp(&z)
    }

    #[test]
    fn log_inverts_exp() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        for _ in 0..50 {
            let z = {
                let S = random_sim3(&mut rng, 5.0, 1.5, 0.7);
                sim3_log(&S)
            };
            let back = sim3_log(&Sim3::exp(&z));
            assert!((back - z).norm() < 1e-9, "{z} vs {back}");
        }
    }

    #[test]
    fn adjoint_conjugates_exp() {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let S = random_sim3(&mut rng, 3.0, 1.0, 0.5);
        let d = v7([0.01, -0.02, 0.03, 0.02, -0.01, 0.015, 0.01]);
        let lhs = S.compose(&Sim3::exp(&d)).compose(&S.inverse());
        let rhs = Sim3::exp(&(sim3_adjoint(&S) * d));
        assert!((sim3_log(&lhs) - sim3_log(&rhs)).norm() < 1e-12);
    }

    #[test]
    fn jacobians_match_the_analytic_form_at_convergence() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let S_iw = random_sim3(&mut rng, 3.0, 1.0, 0.3);
        let S_jw = random_sim3(&mut rng, 3.0, 1.0, 0.3);
        let S_ij = S_iw.compose(&S_jw.inverse());
        assert!(edge_residual(&S_ij, &S_iw, &S_jw).norm() < 1e-10);
        let (ji, jj) = edge_jacobians(&S_ij, &S_iw, &S_jw);
        assert!((ji + Mat7::identity()).norm() < 1e-6, "{ji}");
        assert!((jj - sim3_adjoint(&S_ij)).norm() < 1e-6, "{jj}");
        // Away from convergence: a finite step predicts the residual change to first order.
        let S_ij = S_ij.compose(&random_sim3(&mut rng, 0.3, 0.1, 0.05));
        let (ji, _) = edge_jacobians(&S_ij, &S_iw, &S_jw);
        let d = v7([1e-4, -2e-4, 1e-4, 1e-4, 2e-4, -1e-4, 5e-5]);
        let e0 = edge_residual(&S_ij, &S_iw, &S_jw);
        let e1 = edge_residual(&S_ij, &Sim3::exp(&d).compose(&S_iw), &S_jw);
        assert!((e1 - e0 - ji * d).norm() < 1e-7);
    }

    /// `D S D⁻¹` for the change of unit `D p = k p`: the same similarity with lengths × k.
    fn in_unit(S: &Sim3, k: f64) -> Sim3 {
        Sim3::new(S.rotation, S.translation * k, S.scale)
    }

    /// A ring of `n` poses with odometry edges (biased, as drift) and one loop edge, in a
    /// length unit `1/k` (translations × k): the graph (first pose fixed) and the ground truth.
    fn ring_problem(fix_scale: bool, k: f64) -> (PoseGraph, Vec<Sim3>) {
        let n = 40;
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        // Ground truth: a circle of radius 20, camera looking along the tangent.
        let gt: Vec<Sim3> = (0..n)
            .map(|k| {
                let a = 2.0 * std::f64::consts::PI * k as f64 / n as f64;
                let T_w_c = Se3::new(
                    so3::exp(&Vec3::new(0.0, -a, 0.0)),
                    Vec3::new(20.0 * a.cos(), 0.0, 20.0 * a.sin()),
                );
                sim3_of(&T_w_c.inverse())
            })
            .collect();
        let mut edges = Vec::new();
        let mut drifted = vec![gt[0]];
        for k in 1..n {
            let true_rel = gt[k].compose(&gt[k - 1].inverse()); // S_k,k-1
            let bias = if fix_scale {
                Sim3::exp(&v7([0.02, 0.0, 0.05, 0.0, 0.004, 0.0, 0.0]))
            } else {
                Sim3::exp(&v7([0.02, 0.0, 0.05, 0.0, 0.004, 0.0, 0.01]))
            };
            let noise = random_sim3(&mut rng, 0.01, 0.001, if fix_scale { 0.0 } else { 0.002 });
            let meas = noise.compose(&bias).compose(&true_rel);
            let prev = drifted[k - 1];
            drifted.push(meas.compose(&prev));
            edges.push(PoseGraphEdge {
                i: k,
                j: k - 1,
                S_ij: meas,
                weight: 1.0,
            });
        }
        // The loop edge: the true relation between the last and the first pose.
        edges.push(PoseGraphEdge {
            i: n - 1,
            j: 0,
            S_ij: gt[n - 1].compose(&gt[0].inverse()),
            weight: 1.0,
        });
        for e in &mut edges {
            e.S_ij = in_unit(&e.S_ij, k);
        }
        let graph = PoseGraph {
            poses: drifted.iter().map(|S| in_unit(S, k)).collect(),
            fixed: (0..n).map(|k| k == 0).collect(),
            edges,
            fix_scale,
            translation_unit: 1.0,
        };
        (graph, gt.iter().map(|S| in_unit(S, k)).collect())
    }

    /// Largest camera-centre distance between two pose lists.
    fn max_centre_error(a: &[Sim3], b: &[Sim3]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(a, b)| (sim3_center(a) - sim3_center(b)).norm())
            .fold(0.0, f64::max)
    }

    /// The ring of [`ring_problem`]: the optimised ring is within a quarter of the drifted
    /// chain's maximum error.
    /// The sparse solver (KITTI-length maps) takes the same steps as the dense one: same
    /// iterations, poses equal to rounding, in SE(3) and Sim(3).
    #[test]
    fn the_sparse_solver_takes_the_dense_solvers_steps() {
        for fix_scale in [true, false] {
            let (mut dense, _) = ring_problem(fix_scale, 1.0);
            let mut sparse = dense.clone();
            let rd = optimize_pose_graph(&mut dense, &PoseGraphOptions::default()).unwrap();
            let options = PoseGraphOptions {
                max_dense_vertices: 0,
                ..PoseGraphOptions::default()
            };
            let rs = optimize_pose_graph(&mut sparse, &options).unwrap();
            assert_eq!(rd.iterations, rs.iterations, "{rd:?} {rs:?}");
            assert!((rd.final_cost - rs.final_cost).abs() <= 1e-9 * rd.initial_cost);
            assert!(max_centre_error(&dense.poses, &sparse.poses) < 1e-8);
        }
    }

    fn ring(fix_scale: bool) {
        let (mut graph, gt) = ring_problem(fix_scale, 1.0);
        let before = max_centre_error(&graph.poses, &gt);
        let rep = optimize_pose_graph(&mut graph, &PoseGraphOptions::default()).unwrap();
        let after = max_centre_error(&graph.poses, &gt);
        assert!(rep.final_cost < 1e-2 * rep.initial_cost, "{rep:?}");
        assert!(before > 3.0, "drift {before}");
        // The bias is systematic, so the least-squares optimum spreads the loop error over the
        // ring instead of removing it: the SE(3) ring ends at 3.46 m → 0.73 m.
        assert!(after < 0.25 * before, "max centre error {before} → {after}");
        if fix_scale {
            assert!(graph.poses.iter().all(|p| (p.scale - 1.0).abs() < 1e-12));
        }
    }

    #[test]
    fn translation_unit_makes_the_sim3_solution_independent_of_the_map_unit() {
        let solve = |k: f64, unit: f64| {
            let (mut g, _) = ring_problem(false, k);
            g.translation_unit = unit;
            optimize_pose_graph(&mut g, &PoseGraphOptions::default()).unwrap();
            // Back in the unit of k = 1.
            g.poses
                .iter()
                .map(|S| in_unit(S, 1.0 / k))
                .collect::<Vec<_>>()
        };
        let reference = solve(1.0, 1.0);
        // The same ring in a unit ten times smaller, residuals measured in that unit: the same
        // solution.
        let scaled = solve(10.0, 10.0);
        assert!(max_centre_error(&reference, &scaled) < 1e-6);
        // With identity information the solution moves with the unit: a little on this ring
        // (3.5e-4), where the loop edge is exact; on the monocular ring of `tests/loop_sim3.rs`
        // the first lap's scale came out 45 % too large.
        let unweighted = solve(10.0, 1.0);
        let moved = max_centre_error(&reference, &unweighted);
        assert!(moved > 1e-5, "{moved}");
        let (mut g, _) = ring_problem(false, 1.0);
        g.translation_unit = 0.0;
        assert!(optimize_pose_graph(&mut g, &PoseGraphOptions::default()).is_err());
    }

    #[test]
    fn se3_ring_with_a_loop_recovers() {
        ring(true);
    }

    #[test]
    fn sim3_ring_with_scale_drift_recovers() {
        ring(false);
    }

    #[test]
    fn bad_graphs_are_errors() {
        let mut g = PoseGraph {
            poses: vec![Sim3::identity(); 2],
            fixed: vec![true],
            edges: vec![],
            fix_scale: true,
            translation_unit: 1.0,
        };
        assert!(optimize_pose_graph(&mut g, &PoseGraphOptions::default()).is_err());
        g.fixed = vec![true, false];
        g.edges.push(PoseGraphEdge {
            i: 0,
            j: 5,
            S_ij: Sim3::identity(),
            weight: 1.0,
        });
        assert!(optimize_pose_graph(&mut g, &PoseGraphOptions::default()).is_err());
    }
}
