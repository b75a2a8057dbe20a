//! Levenberg–Marquardt bundle adjustment with a Schur complement on the points.
//!
//! Unknowns: the free poses `T_c_w` (6-dof left updates δᵢ) and all points `p_j` (3-dof additive
//! updates). Cost `F = Σ ρ(rᵀ Ω r)` (Huber `ρ` per observation, see [`super::robust`]). Each
//! iteration linearises `r ≈ r₀ + Jᵢ δᵢ + J_j δp_j` and builds the IRLS normal equations
//!
//! ```text
//! [ U + λI   W      ] [δc]   [−b_c]      U = Σ Jᵢᵀ w Ω Jᵢ (block diagonal, 6x6 per pose)
//! [ Wᵀ       V + λI ] [δp] = [−b_p]      V = Σ J_jᵀ w Ω J_j (block diagonal, 3x3 per point)
//!                                         W_ij = Jᵢᵀ w Ω J_j,  b = Σ Jᵀ w Ω r
//! ```
//!
//! The point blocks are eliminated (Schur complement): `S = U + λI − W (V + λI)⁻¹ Wᵀ`,
//! `S δc = −b_c + W (V + λI)⁻¹ b_p`, solved with faer's dense Cholesky (LLT) up to
//! [`MAX_DENSE_CAMERAS`] free cameras, above with only its non-zero blocks (camera pairs that
//! share a point) by faer's sparse Cholesky ([`super::sparse`]); then
//! `δp_j = (V_j + λI)⁻¹ (−b_p,j − Σᵢ W_ijᵀ δcᵢ)`. Fixed poses contribute to `V`, `b_p` only.
//!
//! Damping follows Nielsen's rule: with gain ratio `ϱ = (F − F_new) / (λ|δ|² − bᵀδ)` an
//! accepted step scales `λ ← λ · max(1/3, 1 − (2ϱ − 1)³)`, a rejected one `λ ← λ ν`, `ν ← 2ν`.
//! The initial `λ = τ · max diag(H)` with `τ` = [`BaOptions::initial_lambda_factor`].

use super::sparse::LowerTriplets;
use super::{linearize, residual, Measurement};
use crate::map::{KeyFrameId, Map};
use crate::{Result, SlamError};
use faer::linalg::solvers::Solve;
use faer::{Mat, Side};
use nalgebra::{Matrix3, Matrix6, Matrix6x3, Vector3, Vector6};
use rayon::prelude::*;
use ssp_geometry::{Se3, StereoRig, Vec3};
use std::sync::atomic::{AtomicBool, Ordering};

/// Cost charged to an observation whose point falls behind its camera during a trial step
/// (the squared error of a 1000-pixel residual), so that such steps are rejected.
const BEHIND_CAMERA_CHI2: f64 = 1e6;
/// Smallest damping, below which λ is clamped (keeps single-observation point blocks invertible).
const MIN_LAMBDA: f64 = 1e-12;
/// Free cameras up to which the reduced camera system is solved dense (1800² doubles,
/// 26 MB); above, only its non-zero blocks, by sparse Cholesky (a 2000-keyframe global BA
/// would need 1.2 GB dense).
pub const MAX_DENSE_CAMERAS: usize = 300;
/// Largest damping; beyond it the problem is considered converged/stuck.
const MAX_LAMBDA: f64 = 1e16;
/// Smallest number of observations per rayon task when evaluating the cost.
const OBS_PER_TASK: usize = 1024;
/// Smallest number of points per rayon task when linearising.
const POINTS_PER_TASK: usize = 256;
/// Largest number of rayon tasks when linearising (each holds its own U and b_c of every free
/// camera, summed afterwards).
const MAX_TASKS: usize = 64;

/// One observation of point `point` by pose `pose`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaObservation {
    /// Index into [`BaProblem::poses`].
    pub pose: usize,
    /// Index into [`BaProblem::points`].
    pub point: usize,
    /// The measurement.
    pub measurement: Measurement,
    /// Scalar information `σ⁻²` (ORB-SLAM2: `1 / scale_factor(octave)²`).
    pub information: f64,
    /// Whether the observation takes part (outliers are switched off between rounds).
    pub active: bool,
    /// Whether the Huber kernel applies to it.
    pub robust: bool,
}

impl BaObservation {
    /// An active, robust observation.
    pub fn new(pose: usize, point: usize, measurement: Measurement, information: f64) -> Self {
        Self {
            pose,
            point,
            measurement,
            information,
            active: true,
            robust: true,
        }
    }
}

impl Map {
    /// The bundle-adjustment observation of keypoint `i` of keyframe `kf` between pose `pose`
    /// and point `point` of a problem: stereo `(u_L, v, u_R)` when the keypoint has a right
    /// match, else monocular `(u, v)`, weighted by its pyramid level's `1/σ²`; `None` for a
    /// keypoint index out of range.
    pub fn ba_observation(
        &self,
        kf: KeyFrameId,
        i: usize,
        pose: usize,
        point: usize,
    ) -> Result<Option<BaObservation>> {
        let key = self.keyframe(kf)?;
        let Some(kp) = key.features.keypoints.get(i) else {
            return Ok(None);
        };
        let uv = ssp_geometry::Vec2::new(f64::from(kp.x), f64::from(kp.y));
        let measurement = match key.features.stereo.get(i).copied().flatten() {
            Some(s) => Measurement::Stereo(Vec3::new(uv.x, uv.y, s.u_right)),
            None => Measurement::Mono(uv),
        };
        let weight = self.pyramid.inv_sigma2(u32::from(kp.octave));
        Ok(Some(BaObservation::new(pose, point, measurement, weight)))
    }
}

/// A bundle-adjustment problem; solving updates `poses` and `points` in place.
#[derive(Debug, Clone)]
pub struct BaProblem {
    /// The rectified stereo rig (mono observations use its left camera).
    pub rig: StereoRig,
    /// Camera poses `T_c_w`.
    pub poses: Vec<Se3>,
    /// Whether each pose is held fixed.
    pub pose_fixed: Vec<bool>,
    /// Points in the world frame.
    pub points: Vec<Vec3>,
    /// Observations.
    pub observations: Vec<BaObservation>,
}

/// Solver options.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaOptions {
    /// Maximum number of LM iterations (linearisations).
    pub max_iterations: usize,
    /// `τ` in `λ₀ = τ · max diag(H)` (g2o/Nielsen use 1e-5 .. 1e-3).
    pub initial_lambda_factor: f64,
    /// Stop when an accepted step decreases the cost by less than this fraction.
    pub relative_tolerance: f64,
    /// Maximum rejected trial steps per iteration.
    pub max_rejections: usize,
    /// Free cameras up to which the reduced camera system is solved dense (above: sparse).
    pub max_dense_cameras: usize,
}

impl Default for BaOptions {
    fn default() -> Self {
        Self {
            // ORB-SLAM2's local BA runs 5 + 10 iterations; 10 is the usual single-stage figure.
            max_iterations: 10,
            initial_lambda_factor: 1e-5,
            relative_tolerance: 1e-9,
            max_rejections: 10,
            max_dense_cameras: MAX_DENSE_CAMERAS,
        }
    }
}

/// What the solver did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaReport {
    /// Robust cost before.
    pub initial_cost: f64,
    /// Robust cost after.
    pub final_cost: f64,
    /// Linearisations performed.
    pub iterations: usize,
    /// Accepted steps.
    pub accepted_steps: usize,
}

/// The linear blocks of one linearisation.
struct Normal {
    /// Per free camera: U (6x6) and b_c.
    u: Vec<Matrix6<f64>>,
    bc: Vec<Vector6<f64>>,
    /// Per point: V (3x3) and b_p.
    v: Vec<Matrix3<f64>>,
    bp: Vec<Vector3<f64>>,
    /// Per observation, by its position in [`PointIndex`]: W (6x3); zero for fixed cameras and
    /// inactive observations.
    w: Vec<Matrix6x3<f64>>,
}

/// Observation indices grouped by point (CSR layout: the observations of point `j` are
/// `obs[offsets[j]..offsets[j + 1]]`, and an observation's *position* is its index in `obs`),
/// and the (position, camera block) pairs of the active observations by free cameras, grouped
/// the same way.
struct PointIndex {
    offsets: Vec<usize>,
    obs: Vec<usize>,
    free_offsets: Vec<usize>,
    free: Vec<(usize, usize)>,
    /// The same active free observations grouped by camera block (CSR): `(point, position)`
    /// in increasing point order, so that each row of the reduced camera system is summed in a
    /// fixed order.
    cam_offsets: Vec<usize>,
    by_cam: Vec<(usize, usize)>,
}

impl PointIndex {
    fn new(n_points: usize, observations: &[BaObservation], cam_block: &[usize]) -> Self {
        let n_cams = cam_block.iter().filter(|&&c| c != usize::MAX).count();
        let mut counts = vec![0usize; n_points + 1];
        for o in observations {
            counts[o.point + 1] += 1;
        }
        for i in 0..n_points {
            counts[i + 1] += counts[i];
        }
        let mut fill = counts.clone();
        let mut obs = vec![0usize; observations.len()];
        for (k, o) in observations.iter().enumerate() {
            obs[fill[o.point]] = k;
            fill[o.point] += 1;
        }
        let mut free_offsets = Vec::with_capacity(n_points + 1);
        let mut free = Vec::with_capacity(observations.len());
        free_offsets.push(0);
        for j in 0..n_points {
            for (pos, &k) in obs.iter().enumerate().take(counts[j + 1]).skip(counts[j]) {
                let o = &observations[k];
                if o.active && cam_block[o.pose] != usize::MAX {
                    free.push((pos, cam_block[o.pose]));
                }
            }
            free_offsets.push(free.len());
        }
        let mut cam_offsets = vec![0usize; n_cams + 1];
        for &(_, c) in &free {
            cam_offsets[c + 1] += 1;
        }
        for c in 0..n_cams {
            cam_offsets[c + 1] += cam_offsets[c];
        }
        let mut fill = cam_offsets.clone();
        let mut by_cam = vec![(0, 0); free.len()];
        for j in 0..n_points {
            for &(k, c) in &free[free_offsets[j]..free_offsets[j + 1]] {
                by_cam[fill[c]] = (j, k);
                fill[c] += 1;
            }
        }
        Self {
            offsets: counts,
            obs,
            free_offsets,
            free,
            cam_offsets,
            by_cam,
        }
    }

    fn of_cam(&self, c: usize) -> &[(usize, usize)] {
        &self.by_cam[self.cam_offsets[c]..self.cam_offsets[c + 1]]
    }

    fn free_of(&self, j: usize) -> &[(usize, usize)] {
        &self.free[self.free_offsets[j]..self.free_offsets[j + 1]]
    }
}

impl BaProblem {
    /// Checks indices, lengths and finiteness.
    pub fn validate(&self) -> Result<()> {
        if self.pose_fixed.len() != self.poses.len() {
            return Err(SlamError::InvalidProblem(format!(
                "{} poses but {} fixed flags",
                self.poses.len(),
                self.pose_fixed.len()
            )));
        }
        for (k, o) in self.observations.iter().enumerate() {
            if o.pose >= self.poses.len() || o.point >= self.points.len() {
                return Err(SlamError::InvalidProblem(format!(
                    "observation {k} refers to pose {} / point {} (have {} poses, {} points)",
                    o.pose,
                    o.point,
                    self.poses.len(),
                    self.points.len()
                )));
            }
            if !(o.information.is_finite() && o.information > 0.0) {
                return Err(SlamError::InvalidProblem(format!(
                    "observation {k} has information {}",
                    o.information
                )));
            }
        }
        if let Some(j) = self
            .points
            .iter()
            .position(|p| !p.iter().all(|v| v.is_finite()))
        {
            return Err(SlamError::InvalidProblem(format!(
                "point {j} is not finite"
            )));
        }
        Ok(())
    }

    /// `χ² = rᵀ Ω r` of observation `k` at the current estimate; `None` if its point is behind
    /// the camera.
    pub fn chi2(&self, k: usize) -> Option<f64> {
        let o = self.observations.get(k)?;
        let r = residual(
            &self.rig,
            &self.poses[o.pose],
            &self.points[o.point],
            &o.measurement,
        )?;
        Some(o.information * r.norm_squared())
    }

    /// Robust cost of the active observations at the given estimate.
    fn cost_at(&self, poses: &[Se3], points: &[Vec3]) -> f64 {
        // Per-chunk sums collected in order, then added sequentially (reproducible).
        let partial: Vec<f64> = self
            .observations
            .par_chunks(OBS_PER_TASK)
            .map(|chunk| {
                chunk
                    .iter()
                    .filter(|o| o.active)
                    .map(|o| {
                        let s =
                            residual(&self.rig, &poses[o.pose], &points[o.point], &o.measurement)
                                .map_or(BEHIND_CAMERA_CHI2, |r| o.information * r.norm_squared());
                        if o.robust {
                            o.measurement.huber().rho(s)
                        } else {
                            s
                        }
                    })
                    .sum::<f64>()
            })
            .collect();
        partial.iter().sum()
    }

    /// Robust cost of the active observations.
    pub fn cost(&self) -> f64 {
        self.cost_at(&self.poses, &self.points)
    }
}

/// Runs Levenberg–Marquardt on `problem`, updating it in place.
pub fn bundle_adjust(problem: &mut BaProblem, options: &BaOptions) -> Result<BaReport> {
    bundle_adjust_abortable(problem, options, &AtomicBool::new(false))
}

/// [`bundle_adjust`] that stops before the next linearisation once `abort` is set (ORB-SLAM2's
/// `mbAbortBA`, raised by tracking when a new keyframe waits for local mapping). The problem
/// then holds the last accepted iterate, which is as valid as a shorter run.
pub fn bundle_adjust_abortable(
    problem: &mut BaProblem,
    options: &BaOptions,
    abort: &AtomicBool,
) -> Result<BaReport> {
    problem.validate()?;
    let n_points = problem.points.len();
    // Free cameras get consecutive block indices.
    let mut cam_block = vec![usize::MAX; problem.poses.len()];
    let mut n_cams = 0;
    for (i, fixed) in problem.pose_fixed.iter().enumerate() {
        if !fixed {
            cam_block[i] = n_cams;
            n_cams += 1;
        }
    }
    let index = PointIndex::new(n_points, &problem.observations, &cam_block);
    let mut cost = problem.cost();
    let initial_cost = cost;
    let mut report = BaReport {
        initial_cost,
        final_cost: cost,
        iterations: 0,
        accepted_steps: 0,
    };
    if problem.observations.is_empty() {
        return Ok(report);
    }
    let mut lambda = f64::NAN;
    let mut nu = 2.0;
    for _ in 0..options.max_iterations {
        if abort.load(Ordering::Relaxed) {
            break;
        }
        report.iterations += 1;
        let normal = build_normal(problem, &cam_block, n_cams, &index);
        if lambda.is_nan() {
            let max_diag = normal
                .u
                .iter()
                .flat_map(|u| (0..6).map(move |i| u[(i, i)]))
                .chain(normal.v.iter().flat_map(|v| (0..3).map(move |i| v[(i, i)])))
                .fold(0.0_f64, f64::max);
            lambda = (options.initial_lambda_factor * max_diag).max(MIN_LAMBDA);
        }
        let mut accepted = false;
        for _ in 0..options.max_rejections {
            let step = solve_damped(&normal, &index, n_cams, lambda, options.max_dense_cameras);
            let Some((dc, dp)) = step else {
                lambda *= nu;
                nu *= 2.0;
                continue;
            };
            let poses: Vec<Se3> = problem
                .poses
                .iter()
                .enumerate()
                .map(|(i, T)| match cam_block[i] {
                    usize::MAX => *T,
                    c => T.retract_left(&dc[c]),
                })
                .collect();
            let points: Vec<Vec3> = problem.points.iter().zip(&dp).map(|(p, d)| p + d).collect();
            let new_cost = problem.cost_at(&poses, &points);
            // Predicted decrease of F = Σ rᵀΩr under the damped model: λ|δ|² − bᵀδ.
            let mut predicted = 0.0;
            for (c, d) in dc.iter().enumerate() {
                predicted += lambda * d.norm_squared() - normal.bc[c].dot(d);
            }
            for (j, d) in dp.iter().enumerate() {
                predicted += lambda * d.norm_squared() - normal.bp[j].dot(d);
            }
            if new_cost.is_finite() && new_cost < cost {
                let gain = (cost - new_cost) / predicted.max(f64::MIN_POSITIVE);
                lambda *= (1.0_f64 / 3.0).max(1.0 - (2.0 * gain - 1.0).powi(3));
                lambda = lambda.max(MIN_LAMBDA);
                nu = 2.0;
                let rel = (cost - new_cost) / cost.max(f64::MIN_POSITIVE);
                problem.poses = poses;
                problem.points = points;
                cost = new_cost;
                report.accepted_steps += 1;
                accepted = rel > options.relative_tolerance;
                if !accepted {
                    // Converged: the step was tiny.
                    report.final_cost = cost;
                    return Ok(report);
                }
                break;
            }
            lambda *= nu;
            nu *= 2.0;
            if lambda > MAX_LAMBDA {
                break;
            }
        }
        if !accepted {
            break;
        }
    }
    report.final_cost = cost;
    Ok(report)
}

/// One task's U and b_c of every free camera.
type CameraBlocks = (Vec<Matrix6<f64>>, Vec<Vector6<f64>>);

/// Linearises every active observation and accumulates U, V, W, b: points in fixed chunks (one
/// rayon task each, at most [`MAX_TASKS`]), each chunk summing its own U and b_c, which are
/// then added in chunk order (the result does not depend on rayon's scheduling).
fn build_normal(
    problem: &BaProblem,
    cam_block: &[usize],
    n_cams: usize,
    index: &PointIndex,
) -> Normal {
    let n_points = problem.points.len();
    let per_task = POINTS_PER_TASK.max(n_points.div_ceil(MAX_TASKS));
    let mut v = vec![Matrix3::zeros(); n_points];
    let mut bp = vec![Vector3::zeros(); n_points];
    let mut w = vec![Matrix6x3::zeros(); index.obs.len()];
    // W split at the chunks' first positions, so that each task owns its observations' blocks.
    let mut w_chunks: Vec<&mut [Matrix6x3<f64>]> = Vec::with_capacity(n_points.div_ceil(per_task));
    let mut rest = &mut w[..];
    for first in (0..n_points).step_by(per_task) {
        let last = (first + per_task).min(n_points);
        let (head, tail) = rest.split_at_mut(index.offsets[last] - index.offsets[first]);
        w_chunks.push(head);
        rest = tail;
    }
    let partial: Vec<CameraBlocks> = v
        .par_chunks_mut(per_task)
        .zip(bp.par_chunks_mut(per_task))
        .zip(w_chunks.into_par_iter())
        .enumerate()
        .map(|(chunk, ((v, bp), w))| {
            let mut u = vec![Matrix6::zeros(); n_cams];
            let mut bc = vec![Vector6::zeros(); n_cams];
            let first = chunk * per_task;
            let base = index.offsets[first];
            for (jj, (v, bp)) in v.iter_mut().zip(bp.iter_mut()).enumerate() {
                let j = first + jj;
                for pos in index.offsets[j]..index.offsets[j + 1] {
                    let o = &problem.observations[index.obs[pos]];
                    if !o.active {
                        continue;
                    }
                    let Some(lin) = linearize(
                        &problem.rig,
                        &problem.poses[o.pose],
                        &problem.points[j],
                        &o.measurement,
                    ) else {
                        continue;
                    };
                    let s = o.information * lin.residual.norm_squared();
                    let weight = if o.robust {
                        o.measurement.huber().weight(s)
                    } else {
                        1.0
                    } * o.information;
                    let jpt_t: Matrix3<f64> = lin.j_point.transpose();
                    *v += (jpt_t * lin.j_point) * weight;
                    *bp += (jpt_t * lin.residual) * weight;
                    let c = cam_block[o.pose];
                    if c != usize::MAX {
                        let jp_t: Matrix6x3<f64> = lin.j_pose.transpose();
                        u[c] += (jp_t * lin.j_pose) * weight;
                        bc[c] += (jp_t * lin.residual) * weight;
                        w[pos - base] = (jp_t * lin.j_point) * weight;
                    }
                }
            }
            (u, bc)
        })
        .collect();
    let mut normal = Normal {
        u: vec![Matrix6::zeros(); n_cams],
        bc: vec![Vector6::zeros(); n_cams],
        v,
        bp,
        w,
    };
    for (u, bc) in &partial {
        for c in 0..n_cams {
            normal.u[c] += u[c];
            normal.bc[c] += bc[c];
        }
    }
    normal
}

/// Solves the damped system by the Schur complement; `None` if the Cholesky fails.
#[allow(clippy::type_complexity)]
fn solve_damped(
    normal: &Normal,
    index: &PointIndex,
    n_cams: usize,
    lambda: f64,
    max_dense_cameras: usize,
) -> Option<(Vec<Vector6<f64>>, Vec<Vector3<f64>>)> {
    let dim = 6 * n_cams;
    // (V_j + λI)⁻¹ for every point.
    let v_inv: Vec<Matrix3<f64>> = normal
        .v
        .par_iter()
        .map(|v| {
            let damped = v + Matrix3::identity() * lambda;
            damped.cholesky().map(|c| c.inverse())
        })
        .collect::<Option<Vec<_>>>()?;
    if n_cams > max_dense_cameras {
        let dc = solve_reduced_sparse(normal, index, &v_inv, n_cams, lambda)?;
        return Some(back_substitute(normal, index, &v_inv, dc));
    }
    // Reduced system, one block row per task: row `ca` holds `S[ca][cb]` for `cb ≤ ca` (the
    // lower triangle), summed over the points camera `ca` sees in increasing point order, so the
    // result does not depend on rayon's scheduling (bitwise-reproducible runs) and no task needs
    // a dense copy of the whole system.
    let rows: Vec<(Vec<f64>, [f64; 6])> = (0..n_cams)
        .into_par_iter()
        .map(|ca| reduced_row(normal, index, &v_inv, ca))
        .collect();
    let mut s = Mat::<f64>::zeros(dim, dim);
    let mut rhs = Mat::<f64>::zeros(dim, 1);
    for (ca, (row, r)) in rows.iter().enumerate() {
        for cb in 0..=ca {
            let blk = &row[36 * cb..36 * (cb + 1)];
            for col in 0..6 {
                for rr in 0..6 {
                    s[(6 * ca + rr, 6 * cb + col)] = blk[col * 6 + rr];
                }
            }
        }
        for (i, v) in r.iter().enumerate() {
            rhs[(6 * ca + i, 0)] = *v;
        }
    }
    for c in 0..n_cams {
        for col in 0..6 {
            for row in col..6 {
                let add = normal.u[c][(row, col)] + if row == col { lambda } else { 0.0 };
                s[(6 * c + row, 6 * c + col)] += add;
            }
            rhs[(6 * c + col, 0)] -= normal.bc[c][col];
        }
    }
    let dc: Vec<Vector6<f64>> = if dim > 0 {
        let llt = s.llt(Side::Lower).ok()?;
        llt.solve_in_place(rhs.as_mut());
        (0..n_cams)
            .map(|c| Vector6::from_fn(|i, _| rhs[(6 * c + i, 0)]))
            .collect()
    } else {
        Vec::new()
    };
    if dc.iter().any(|d| !d.iter().all(|v| v.is_finite())) {
        return None;
    }
    Some(back_substitute(normal, index, &v_inv, dc))
}

/// The point steps from the camera steps: `δp_j = (V_j + λI)⁻¹ (−b_j − Σ_a W_ajᵀ δc_a)`.
fn back_substitute(
    normal: &Normal,
    index: &PointIndex,
    v_inv: &[Matrix3<f64>],
    dc: Vec<Vector6<f64>>,
) -> (Vec<Vector6<f64>>, Vec<Vector3<f64>>) {
    let dp: Vec<Vector3<f64>> = (0..normal.v.len())
        .into_par_iter()
        .map(|j| {
            let mut g = -normal.bp[j];
            for &(a, ca) in index.free_of(j) {
                g -= normal.w[a].transpose() * dc[ca];
            }
            v_inv[j] * g
        })
        .collect();
    (dc, dp)
}

/// Block row `ca` of the reduced camera system, `−Σ_j W_aj (V_j + λI)⁻¹ W_bjᵀ` for the cameras
/// `cb ≤ ca` (36 column-major doubles per block), and its right-hand side
/// `Σ_j W_aj (V_j + λI)⁻¹ b_j`, summed over the points camera `ca` sees in increasing point
/// order (the same bits whatever rayon's scheduling).
fn reduced_row(
    normal: &Normal,
    index: &PointIndex,
    v_inv: &[Matrix3<f64>],
    ca: usize,
) -> (Vec<f64>, [f64; 6]) {
    let mut row = vec![0.0; 36 * (ca + 1)];
    let mut rhs = [0.0; 6];
    for &(j, a) in index.of_cam(ca) {
        let y = mul_6x3_3x3(normal.w[a].as_slice(), v_inv[j].as_slice());
        let bp = normal.bp[j];
        for (r, out) in rhs.iter_mut().enumerate() {
            *out += y[r] * bp[0] + y[6 + r] * bp[1] + y[12 + r] * bp[2];
        }
        for &(b, cb) in index.free_of(j) {
            if cb > ca {
                continue;
            }
            sub_6x3_times_3x6t(&mut row[36 * cb..36 * (cb + 1)], &y, normal.w[b].as_slice());
        }
    }
    (row, rhs)
}

/// The reduced camera system of a large problem (more than [`MAX_DENSE_CAMERAS`] free
/// cameras: a global BA over a long sequence) with only its non-zero blocks, the pairs of
/// cameras that share a point, solved by the sparse Cholesky of [`super::sparse`]. Each block
/// row is summed in the same order as the dense path's. `None` if the Cholesky fails.
fn solve_reduced_sparse(
    normal: &Normal,
    index: &PointIndex,
    v_inv: &[Matrix3<f64>],
    n_cams: usize,
    lambda: f64,
) -> Option<Vec<Vector6<f64>>> {
    // Each block row dense while it is summed, then only its non-zero blocks kept (and the
    // diagonal one, which every camera has: U + λI, with or without points).
    #[allow(clippy::type_complexity)]
    let rows: Vec<(Vec<(usize, [f64; 36])>, [f64; 6])> = (0..n_cams)
        .into_par_iter()
        .map(|ca| {
            let (row, rhs) = reduced_row(normal, index, v_inv, ca);
            let blocks = row
                .chunks_exact(36)
                .enumerate()
                .filter(|(cb, blk)| *cb == ca || blk.iter().any(|v| *v != 0.0))
                .map(|(cb, blk)| {
                    let mut b = [0.0; 36];
                    b.copy_from_slice(blk);
                    (cb, b)
                })
                .collect();
            (blocks, rhs)
        })
        .collect();
    let dim = 6 * n_cams;
    let mut t = LowerTriplets::new(dim);
    t.reserve(rows.iter().map(|(b, _)| 36 * b.len()).sum());
    let mut rhs = vec![0.0; dim];
    for (ca, (blocks, r)) in rows.iter().enumerate() {
        for &(cb, mut blk) in blocks {
            if cb == ca {
                for col in 0..6 {
                    for row in col..6 {
                        blk[col * 6 + row] +=
                            normal.u[ca][(row, col)] + if row == col { lambda } else { 0.0 };
                    }
                }
            }
            t.add_block(6 * ca, 6 * cb, 6, &blk);
        }
        for i in 0..6 {
            rhs[6 * ca + i] = r[i] - normal.bc[ca][i];
        }
    }
    let x = t.solve(&rhs)?;
    Some(
        (0..n_cams)
            .map(|c| Vector6::from_fn(|i, _| x[6 * c + i]))
            .collect(),
    )
}

/// `W · V` for a column-major 6x3 `W` and 3x3 `V`; column-major 6x3 result. Written out on
/// arrays rather than with nalgebra's generic product, which the compiler does not inline in the
/// Schur loop (measured: half the time of a local BA went to its calls).
#[inline(always)]
fn mul_6x3_3x3(w: &[f64], v: &[f64]) -> [f64; 18] {
    let mut y = [0.0; 18];
    for c in 0..3 {
        for r in 0..6 {
            y[c * 6 + r] = w[r] * v[c * 3] + w[6 + r] * v[c * 3 + 1] + w[12 + r] * v[c * 3 + 2];
        }
    }
    y
}

/// `blk −= Y · Wᵀ` for column-major 6x3 `Y`, `W` and a column-major 6x6 `blk`.
#[inline(always)]
fn sub_6x3_times_3x6t(blk: &mut [f64], y: &[f64; 18], w: &[f64]) {
    for col in 0..6 {
        let (w0, w1, w2) = (w[col], w[6 + col], w[12 + col]);
        for r in 0..6 {
            blk[col * 6 + r] -= y[r] * w0 + y[6 + r] * w1 + y[12 + r] * w2;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optim::synthetic::{synthetic_problem, LOCAL_BA_MAX_TRACK};
    use ssp_geometry::Vec2;

    #[test]
    fn recovers_perturbed_problem_without_noise() {
        let (truth, mut problem) = synthetic_problem(7, 5, 300, 0.0, 5);
        let before = problem.cost();
        let report = bundle_adjust(
            &mut problem,
            &BaOptions {
                max_iterations: 50,
                ..BaOptions::default()
            },
        )
        .unwrap();
        assert!(before > 1e3, "perturbation too small: {before}");
        assert!(report.final_cost < 1e-8, "{report:?}");
        for (a, b) in problem.poses.iter().zip(&truth.poses) {
            let err = (a.compose(&b.inverse())).log().norm();
            assert!(err < 1e-6, "pose error {err}");
        }
        for (a, b) in problem.points.iter().zip(&truth.points) {
            assert!((a - b).norm() < 1e-4, "point error {}", (a - b).norm());
        }
        // The fixed pose did not move.
        assert_eq!(problem.poses[0], truth.poses[0]);
    }

    /// The sparse reduced system (global BAs over long sequences) takes the dense system's
    /// steps: same iterations, poses and points equal to rounding.
    #[test]
    fn the_sparse_reduced_system_takes_the_dense_steps() {
        let (_, dense) = synthetic_problem(11, 12, 600, 0.5, 6);
        let (mut dense, mut sparse) = (dense.clone(), dense);
        let rd = bundle_adjust(&mut dense, &BaOptions::default()).unwrap();
        let options = BaOptions {
            max_dense_cameras: 0,
            ..BaOptions::default()
        };
        let rs = bundle_adjust(&mut sparse, &options).unwrap();
        assert_eq!(rd.iterations, rs.iterations, "{rd:?} {rs:?}");
        assert!((rd.final_cost - rs.final_cost).abs() <= 1e-9 * rd.initial_cost.max(1.0));
        for (a, b) in dense.poses.iter().zip(&sparse.poses) {
            assert!(a.compose(&b.inverse()).log().norm() < 1e-8);
        }
        for (a, b) in dense.points.iter().zip(&sparse.points) {
            assert!((a - b).norm() < 1e-7, "{}", (a - b).norm());
        }
    }

    #[test]
    fn noisy_problem_converges_close_to_truth() {
        let (truth, mut problem) = synthetic_problem(11, 6, 500, 0.5, 6);
        let report = bundle_adjust(&mut problem, &BaOptions::default()).unwrap();
        assert!(report.final_cost < report.initial_cost * 1e-2, "{report:?}");
        for (a, b) in problem.poses.iter().zip(&truth.poses) {
            let e = (a.compose(&b.inverse())).log();
            assert!(
                e.fixed_rows::<3>(0).norm() < 0.05,
                "translation error {e:?}"
            );
            assert!(e.fixed_rows::<3>(3).norm() < 2e-3, "rotation error {e:?}");
        }
    }

    #[test]
    fn huber_limits_the_influence_of_gross_outliers() {
        let (truth, mut problem) = synthetic_problem(3, 4, 300, 0.0, 4);
        problem.poses = truth.poses.clone();
        problem.points = truth.points.clone();
        // Corrupt 5 % of the observations by 40 pixels.
        for o in problem.observations.iter_mut().step_by(20) {
            o.measurement = match o.measurement {
                Measurement::Mono(uv) => Measurement::Mono(uv + Vec2::new(40.0, -40.0)),
                Measurement::Stereo(s) => Measurement::Stereo(s + Vec3::new(40.0, -40.0, 40.0)),
            };
        }
        let report = bundle_adjust(&mut problem, &BaOptions::default()).unwrap();
        assert!(report.final_cost <= report.initial_cost);
        for (a, b) in problem.poses.iter().zip(&truth.poses) {
            let e = (a.compose(&b.inverse())).log();
            assert!(
                e.fixed_rows::<3>(0).norm() < 0.05,
                "translation error {e:?}"
            );
        }
        // The outliers stand out by χ².
        let n_out = (0..problem.observations.len())
            .filter(|&k| {
                problem.chi2(k).unwrap() > problem.observations[k].measurement.chi2_threshold()
            })
            .count();
        let expected = problem.observations.len().div_ceil(20);
        assert!(n_out >= expected, "{n_out} flagged, {expected} corrupted");
    }

    #[test]
    fn bad_indices_are_rejected() {
        let (_, mut problem) = synthetic_problem(1, 2, 10, 0.0, 2);
        problem.observations[0].point = 999;
        assert!(matches!(
            bundle_adjust(&mut problem, &BaOptions::default()),
            Err(SlamError::InvalidProblem(_))
        ));
    }

    /// Timing of a local-BA-sized problem (10 keyframes, ~3000 points); run with
    /// `cargo test -p ssp-slam --release -- --ignored --nocapture local_ba_timing`.
    #[test]
    #[ignore]
    fn local_ba_timing() {
        let (_, problem) = synthetic_problem(5, 10, 3000, 1.0, LOCAL_BA_MAX_TRACK);
        let n_obs = problem.observations.len();
        let runs = 10;
        let mut times = Vec::new();
        for _ in 0..runs {
            let mut p = problem.clone();
            let t0 = std::time::Instant::now();
            let report = bundle_adjust(&mut p, &BaOptions::default()).unwrap();
            times.push(t0.elapsed().as_secs_f64() * 1e3);
            assert!(report.final_cost < report.initial_cost);
        }
        times.sort_by(f64::total_cmp);
        {
            let mut p = problem.clone();
            let report = bundle_adjust(&mut p, &BaOptions::default()).unwrap();
            println!("{report:?}");
            let mut cam_block = vec![usize::MAX; p.poses.len()];
            let mut n = 0;
            for (i, f) in p.pose_fixed.iter().enumerate() {
                if !f {
                    cam_block[i] = n;
                    n += 1;
                }
            }
            let index = PointIndex::new(p.points.len(), &p.observations, &cam_block);
            let t0 = std::time::Instant::now();
            let normal = build_normal(&p, &cam_block, n, &index);
            let t1 = std::time::Instant::now();
            let _ = solve_damped(&normal, &index, n, 1e-3, MAX_DENSE_CAMERAS);
            let t2 = std::time::Instant::now();
            let _ = p.cost();
            let t3 = std::time::Instant::now();
            println!(
                "build {:.2} ms, solve {:.2} ms, cost {:.2} ms",
                (t1 - t0).as_secs_f64() * 1e3,
                (t2 - t1).as_secs_f64() * 1e3,
                (t3 - t2).as_secs_f64() * 1e3
            );
        }
        println!(
            "local BA: 10 keyframes, {} points, {n_obs} observations, 10 LM iterations: median {:.2} ms (min {:.2}, max {:.2})",
            problem.points.len(),
            times[runs / 2],
            times[0],
            times[runs - 1]
        );
    }
}
