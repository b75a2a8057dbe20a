//! Absolute and relative pose error (APE, RPE) as defined by `evo` 1.38.1.
//!
//! Notation: reference poses `Qᵢ = T_w_cᵢ` (ground truth), estimated poses `Pᵢ`, after the
//! estimate is aligned (Umeyama on positions, [`align_trajectory`]).
//!
//! - **APE** (Kümmerle et al. 2009, evo `APE.ape_base`): `Eᵢ = Pᵢ⁻¹ Qᵢ`. For the `trans`
//!   relation evo uses the position difference directly, `eᵢ = ‖t(Pᵢ) − t(Qᵢ)‖`.
//! - **RPE** (Sturm et al. 2012, evo `RPE.rpe_base`): for index pairs (i, j),
//!   `Eᵢⱼ = (Qᵢ⁻¹ Qⱼ)⁻¹ (Pᵢ⁻¹ Pⱼ)`. Pairs come from the (aligned) estimate, as evo does by
//!   default (`pairs_from_reference = False`): `frames` takes (0, δ), (δ, 2δ), … (or every
//!   (i, i+δ) with `--all-pairs`); `meters` cuts the estimate's path each time the travelled
//!   distance reaches δ (or, with `--all-pairs`, pairs each i with the pose whose path distance
//!   from i is nearest δ, accepted within δ·[`RPE_REL_DELTA_TOL`]).
//! - Relations on `E`: `trans` = ‖t(E)‖ (m); `angle_deg` = rotation angle of R(E) in degrees;
//!   `rot` = ‖R(E) − I‖_F; `full` = ‖E − I₄‖_F.
//!
//! The rotation angle is computed as scipy's `Rotation.from_matrix(R).as_rotvec()` norm, which
//! evo calls: R is first projected onto SO(3) (polar factor `U Vᵀ` of its SVD), turned into a
//! unit quaternion (Shepperd's largest-pivot method) and the angle is `2 atan2(‖v‖, |w|)`.
//! This matters at the 1e-6 level because file rotations are not exactly orthonormal.

use crate::stats::Statistics;
use crate::{EvalError, Result};
use ssp_geometry::align::align_positions;
use ssp_geometry::{so3, AlignmentKind, Mat3, Mat4, Se3, Sim3, Vec3};

/// evo's default relative tolerance for `--all-pairs` with a metric delta (`rel_delta_tol`).
pub const RPE_REL_DELTA_TOL: f64 = 0.1;

/// Which scalar is taken from an error pose `E`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Relation {
    /// ‖t(E)‖ in metres (evo `translation_part`).
    Trans,
    /// Rotation angle of R(E) in degrees (evo `rotation_angle_deg`).
    AngleDeg,
    /// ‖R(E) − I‖_F (evo `rotation_part`).
    Rot,
    /// ‖E − I₄‖_F (evo `full_transformation`).
    Full,
}

impl Relation {
    /// Unit of the error values, for tables and plot labels.
    pub fn unit(self) -> &'static str {
        match self {
            Relation::Trans => "m",
            Relation::AngleDeg => "deg",
            Relation::Rot | Relation::Full => "",
        }
    }
}

impl std::str::FromStr for Relation {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s {
            "trans" => Ok(Self::Trans),
            "angle_deg" => Ok(Self::AngleDeg),
            "rot" => Ok(Self::Rot),
            "full" => Ok(Self::Full),
            other => Err(format!(
                "unknown relation '{other}' (trans, angle_deg, rot, full)"
            )),
        }
    }
}

/// Parses an alignment name: `none`, `se3`, `sim3`, `scale`.
pub fn parse_alignment(s: &str) -> std::result::Result<AlignmentKind, String> {
    match s {
        "none" => Ok(AlignmentKind::None),
        "se3" => Ok(AlignmentKind::Se3),
        "sim3" => Ok(AlignmentKind::Sim3),
        "scale" => Ok(AlignmentKind::Scale),
        other => Err(format!(
            "unknown alignment '{other}' (none, se3, sim3, scale)"
        )),
    }
}

/// Unit of the RPE delta.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DeltaUnit {
    /// Index distance.
    Frames,
    /// Travelled path distance in metres.
    Meters,
}

impl std::str::FromStr for DeltaUnit {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s {
            "frames" | "f" => Ok(Self::Frames),
            "meters" | "m" => Ok(Self::Meters),
            other => Err(format!("unknown delta unit '{other}' (frames, meters)")),
        }
    }
}

/// Options of the relative pose error.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RpeOptions {
    /// The pair distance δ (frames or metres).
    pub delta: f64,
    /// Unit of δ.
    pub unit: DeltaUnit,
    /// All pairs at distance δ instead of consecutive ones.
    pub all_pairs: bool,
    /// Scalar taken from each error pose.
    pub relation: Relation,
    /// Alignment applied to the estimate first.
    pub align: AlignmentKind,
}

impl Default for RpeOptions {
    /// evo_rpe's defaults: δ = 1 frame, consecutive pairs, translation, no alignment.
    fn default() -> Self {
        Self {
            delta: 1.0,
            unit: DeltaUnit::Frames,
            all_pairs: false,
            relation: Relation::Trans,
            align: AlignmentKind::None,
        }
    }
}

/// The result of APE or RPE.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseErrors {
    /// One error per pose (APE) or per pair (RPE).
    pub errors: Vec<f64>,
    /// For each error, the index of the (second) estimate pose it belongs to (evo's
    /// `delta_ids` for RPE; 0..n for APE). Used to plot errors over time.
    pub ids: Vec<usize>,
    /// Summary statistics of `errors`.
    pub stats: Statistics,
    /// The alignment applied to the estimate (`S` with `P ← S · P`).
    pub alignment: Sim3,
    /// The aligned estimate.
    pub aligned: Vec<Se3>,
}

impl PoseErrors {
    /// The Sim3 scale of the alignment (1 for none/SE3).
    pub fn scale(&self) -> f64 {
        self.alignment.scale
    }
}

fn check_poses(poses: &[Se3], what: &'static str) -> Result<()> {
    for (index, p) in poses.iter().enumerate() {
        if !p
            .rotation
            .iter()
            .chain(p.translation.iter())
            .all(|v| v.is_finite())
        {
            return Err(EvalError::NonFinite { what, index });
        }
    }
    Ok(())
}

fn check_pair(reference: &[Se3], estimate: &[Se3]) -> Result<()> {
    if reference.len() != estimate.len() {
        return Err(EvalError::Mismatch(format!(
            "reference has {} poses, estimate {} (they must correspond one to one)",
            reference.len(),
            estimate.len()
        )));
    }
    if reference.is_empty() {
        return Err(EvalError::Invalid("empty trajectories".into()));
    }
    check_poses(reference, "reference pose")?;
    check_poses(estimate, "estimated pose")
}

/// Aligns `estimate` onto `reference` (Umeyama on the positions, as evo's `align`):
/// returns the aligned poses `S · Pᵢ` and `S`.
pub fn align_trajectory(
    kind: AlignmentKind,
    estimate: &[Se3],
    reference: &[Se3],
) -> Result<(Vec<Se3>, Sim3)> {
    check_pair(reference, estimate)?;
    if kind == AlignmentKind::None {
        return Ok((estimate.to_vec(), Sim3::identity()));
    }
    let x: Vec<Vec3> = estimate.iter().map(|p| p.translation).collect();
    let y: Vec<Vec3> = reference.iter().map(|p| p.translation).collect();
    let s = align_positions(kind, &x, &y)?.transform;
    if !(s.scale.is_finite() && s.scale > 0.0) {
        return Err(EvalError::Invalid(format!(
            "alignment gave a non-positive or non-finite scale {}",
            s.scale
        )));
    }
    Ok((estimate.iter().map(|p| s.transform_pose(p)).collect(), s))
}

/// Rotation angle (radians) of a near-rotation matrix, computed as scipy (and thus evo) does:
/// polar projection onto SO(3), quaternion by Shepperd's method, `2 atan2(‖v‖, |w|)`.
pub fn rotation_angle(r: &Mat3) -> f64 {
    let m = so3::orthonormalize(r);
    let tr = m.trace();
    // Shepperd: pivot on the largest of (R00, R11, R22, trace).
    let decision = [m[(0, 0)], m[(1, 1)], m[(2, 2)], tr];
    let mut choice = 0;
    for (k, v) in decision.iter().enumerate() {
        if *v > decision[choice] {
            choice = k;
        }
    }
    let (x, y, z, w) = if choice == 3 {
        (
            m[(2, 1)] - m[(1, 2)],
            m[(0, 2)] - m[(2, 0)],
            m[(1, 0)] - m[(0, 1)],
            1.0 + tr,
        )
    } else {
        let i = choice;
        let j = (i + 1) % 3;
        let k = (j + 1) % 3;
        let mut q = [0.0; 3];
        q[i] = 1.0 - tr + 2.0 * m[(i, i)];
        q[j] = m[(j, i)] + m[(i, j)];
        q[k] = m[(k, i)] + m[(i, k)];
        (q[0], q[1], q[2], m[(k, j)] - m[(j, k)])
    };
    let n = (x * x + y * y + z * z + w * w).sqrt();
    let v = (x * x + y * y + z * z).sqrt() / n;
    2.0 * v.atan2((w / n).abs())
}

/// The scalar error of an error pose `E` for a relation.
pub fn relation_error(e: &Se3, relation: Relation) -> f64 {
    match relation {
        Relation::Trans => e.translation.norm(),
        Relation::AngleDeg => rotation_angle(&e.rotation).to_degrees(),
        Relation::Rot => (e.rotation - Mat3::identity()).norm(),
        Relation::Full => (e.to_matrix() - Mat4::identity()).norm(),
    }
}

/// Absolute pose error of `estimate` against `reference` (same length, corresponding poses).
pub fn ape(
    reference: &[Se3],
    estimate: &[Se3],
    align: AlignmentKind,
    relation: Relation,
) -> Result<PoseErrors> {
    let (aligned, alignment) = align_trajectory(align, estimate, reference)?;
    let errors: Vec<f64> = match relation {
        Relation::Trans => aligned
            .iter()
            .zip(reference)
            .map(|(p, q)| (p.translation - q.translation).norm())
            .collect(),
        _ => aligned
            .iter()
            .zip(reference)
            .map(|(p, q)| relation_error(&(p.inverse() * *q), relation))
            .collect(),
    };
    let stats = Statistics::from_errors(&errors)?;
    Ok(PoseErrors {
        ids: (0..errors.len()).collect(),
        errors,
        stats,
        alignment,
        aligned,
    })
}

/// Accumulated path length at each pose (0 at the first), as evo's `accumulated_distances`.
pub fn accumulated_distances(poses: &[Se3]) -> Vec<f64> {
    let mut out = Vec::with_capacity(poses.len());
    let mut acc = 0.0;
    out.push(0.0);
    for w in poses.windows(2) {
        acc += (w[1].translation - w[0].translation).norm();
        out.push(acc);
    }
    out.truncate(poses.len());
    out
}

/// Index pairs (i, j) at distance δ, as evo's `id_pairs_from_delta`.
pub fn id_pairs(
    poses: &[Se3],
    delta: f64,
    unit: DeltaUnit,
    all_pairs: bool,
) -> Result<Vec<(usize, usize)>> {
    if !(delta.is_finite() && delta > 0.0) {
        return Err(EvalError::Invalid(format!(
            "RPE delta must be positive, got {delta}"
        )));
    }
    let n = poses.len();
    let pairs: Vec<(usize, usize)> = match unit {
        DeltaUnit::Frames => {
            if delta.fract() != 0.0 {
                return Err(EvalError::Invalid(format!(
                    "a delta in frames must be an integer, got {delta}"
                )));
            }
            let d = delta as usize;
            if all_pairs {
                (0..n).filter(|i| i + d < n).map(|i| (i, i + d)).collect()
            } else {
                let ids: Vec<usize> = (0..n).step_by(d).collect();
                ids.windows(2).map(|w| (w[0], w[1])).collect()
            }
        }
        DeltaUnit::Meters => {
            if all_pairs {
                let dist = accumulated_distances(poses);
                let tol = delta * RPE_REL_DELTA_TOL;
                let mut pairs = Vec::new();
                for i in 0..n.saturating_sub(1) {
                    let rest = &dist[i + 1..];
                    let d0 = dist[i];
                    // First index whose distance from i is >= delta, and its predecessor.
                    let k = rest.partition_point(|d| d - d0 < delta);
                    let mut best: Option<(usize, f64)> = None;
                    if k > 0 {
                        // evo's argmin takes the first of equal values: go to the start of a plateau.
                        let v = rest[k - 1] - d0;
                        let first = rest.partition_point(|d| d - d0 < v);
                        best = Some((first, (v - delta).abs()));
                    }
                    if k < rest.len() {
                        let e = (rest[k] - d0 - delta).abs();
                        if best.is_none_or(|(_, be)| e < be) {
                            best = Some((k, e));
                        }
                    }
                    if let Some((c, e)) = best {
                        if e <= tol {
                            pairs.push((i, c + i + 1));
                        }
                    }
                }
                pairs
            } else {
                let mut ids = vec![0usize];
                let mut path = 0.0;
                for i in 1..n {
                    path += (poses[i].translation - poses[i - 1].translation).norm();
                    if path >= delta {
                        ids.push(i);
                        path = 0.0;
                    }
                }
                ids.windows(2).map(|w| (w[0], w[1])).collect()
            }
        }
    };
    if pairs.is_empty() {
        return Err(EvalError::Invalid(format!(
            "RPE delta {delta} ({unit:?}) gives no pose pairs among {n} poses; use a smaller delta"
        )));
    }
    Ok(pairs)
}

/// Relative pose error of `estimate` against `reference` (same length, corresponding poses).
pub fn rpe(reference: &[Se3], estimate: &[Se3], opts: &RpeOptions) -> Result<PoseErrors> {
    let (aligned, alignment) = align_trajectory(opts.align, estimate, reference)?;
    if aligned.len() < 2 {
        return Err(EvalError::Invalid(format!(
            "RPE needs at least 2 poses, got {}",
            aligned.len()
        )));
    }
    let pairs = id_pairs(&aligned, opts.delta, opts.unit, opts.all_pairs)?;
    let errors: Vec<f64> = pairs
        .iter()
        .map(|&(i, j)| {
            let q_ij = reference[i].inverse() * reference[j];
            let p_ij = aligned[i].inverse() * aligned[j];
            relation_error(&(q_ij.inverse() * p_ij), opts.relation)
        })
        .collect();
    let stats = Statistics::from_errors(&errors)?;
    Ok(PoseErrors {
        ids: pairs.iter().map(|p| p.1).collect(),
        errors,
        stats,
        alignment,
        aligned,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_traj(n: usize, seed: u64) -> Vec<Se3> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut t = Se3::identity();
        (0..n)
            .map(|_| {
                let step = Se3::new(
                    so3::exp(&Vec3::new(
                        rng.random_range(-0.05..0.05),
                        rng.random_range(-0.2..0.2),
                        0.0,
                    )),
                    Vec3::new(
                        rng.random_range(-0.3..0.3),
                        rng.random_range(-0.1..0.1),
                        rng.random_range(0.5..1.5),
                    ),
                );
                t = t * step;
                t
            })
            .collect()
    }

    #[test]
    fn rotation_angle_matches_closed_form() {
        for a in [1e-6, 1e-3, 0.5, 2.0, 3.1, std::f64::consts::PI - 1e-4] {
            let r = so3::exp(&(Vec3::new(0.3, -0.5, 0.8).normalize() * a));
            assert!((rotation_angle(&r) - a).abs() < 1e-12, "{a}");
        }
    }

    #[test]
    fn similarity_of_the_truth_aligns_to_zero_error() {
        let gt = random_traj(200, 1);
        let s = Sim3::new(
            so3::exp(&Vec3::new(0.2, 1.0, -0.3)),
            Vec3::new(5.0, -1.0, 2.0),
            0.37,
        );
        let est: Vec<Se3> = gt.iter().map(|p| s.transform_pose(p)).collect();
        let r = ape(&gt, &est, AlignmentKind::Sim3, Relation::Trans).unwrap();
        assert!(r.stats.max < 1e-9, "{:?}", r.stats);
        assert!((r.scale() - 1.0 / 0.37).abs() < 1e-9);
        let r = ape(&gt, &est, AlignmentKind::Sim3, Relation::AngleDeg).unwrap();
        assert!(r.stats.max < 1e-6);
        // Without alignment the error is large; SE3 cannot fix the scale.
        assert!(
            ape(&gt, &est, AlignmentKind::None, Relation::Trans)
                .unwrap()
                .stats
                .mean
                > 1.0
        );
        assert!(
            ape(&gt, &est, AlignmentKind::Se3, Relation::Trans)
                .unwrap()
                .stats
                .mean
                > 1.0
        );
        // RPE is invariant to the rigid part but not to the scale.
        let opts = RpeOptions {
            align: AlignmentKind::Se3,
            ..RpeOptions::default()
        };
        assert!(rpe(&gt, &est, &opts).unwrap().stats.mean > 0.1);
        let opts = RpeOptions {
            align: AlignmentKind::Sim3,
            ..RpeOptions::default()
        };
        assert!(rpe(&gt, &est, &opts).unwrap().stats.max < 1e-9);
    }

    #[test]
    fn rpe_pairs_like_evo() {
        let poses: Vec<Se3> = (0..10)
            .map(|i| Se3::new(Mat3::identity(), Vec3::new(i as f64, 0.0, 0.0)))
            .collect();
        assert_eq!(
            id_pairs(&poses, 3.0, DeltaUnit::Frames, false).unwrap(),
            vec![(0, 3), (3, 6), (6, 9)]
        );
        assert_eq!(
            id_pairs(&poses, 8.0, DeltaUnit::Frames, true).unwrap(),
            vec![(0, 8), (1, 9)]
        );
        assert_eq!(
            id_pairs(&poses, 2.5, DeltaUnit::Meters, false).unwrap(),
            vec![(0, 3), (3, 6), (6, 9)]
        );
        // all pairs in metres: nearest to 2.2 m is 2 m (within 0.22 m tolerance).
        let p = id_pairs(&poses, 2.2, DeltaUnit::Meters, true).unwrap();
        assert_eq!(p, (0..8).map(|i| (i, i + 2)).collect::<Vec<_>>());
        // 2.5 m: 2 and 3 are both 0.5 away, > tolerance 0.25.
        assert!(id_pairs(&poses, 2.5, DeltaUnit::Meters, true).is_err());
        assert!(id_pairs(&poses, 20.0, DeltaUnit::Frames, false).is_err());
        assert!(id_pairs(&poses, 0.0, DeltaUnit::Frames, false).is_err());
    }

    #[test]
    fn known_rpe_value() {
        // Reference moves 1 m per frame; the estimate 1.1 m: every RPE trans error is 0.1 m.
        let gt: Vec<Se3> = (0..5)
            .map(|i| Se3::new(Mat3::identity(), Vec3::new(0.0, 0.0, i as f64)))
            .collect();
        let est: Vec<Se3> = (0..5)
            .map(|i| Se3::new(Mat3::identity(), Vec3::new(0.0, 0.0, 1.1 * i as f64)))
            .collect();
        let r = rpe(&gt, &est, &RpeOptions::default()).unwrap();
        assert_eq!(r.errors.len(), 4);
        assert!(r.errors.iter().all(|e| (e - 0.1).abs() < 1e-12));
        assert_eq!(r.ids, vec![1, 2, 3, 4]);
    }

    #[test]
    fn bad_inputs_are_errors() {
        let gt = random_traj(10, 2);
        assert!(matches!(
            ape(&gt, &gt[..9], AlignmentKind::None, Relation::Trans),
            Err(EvalError::Mismatch(_))
        ));
        assert!(matches!(
            ape(&gt[..2], &gt[..2], AlignmentKind::Sim3, Relation::Trans),
            Err(EvalError::Geometry(
                ssp_geometry::GeometryError::TooFew { .. }
            ))
        ));
        let same = vec![Se3::new(Mat3::identity(), Vec3::new(1.0, 2.0, 3.0)); 10];
        assert!(matches!(
            ape(&same, &same, AlignmentKind::Se3, Relation::Trans),
            Err(EvalError::Geometry(
                ssp_geometry::GeometryError::Degenerate(_)
            ))
        ));
        let mut nan = gt.clone();
        nan[4].translation.y = f64::NAN;
        assert!(matches!(
            ape(&gt, &nan, AlignmentKind::None, Relation::Trans),
            Err(EvalError::NonFinite { index: 4, .. })
        ));
        assert!(rpe(&gt[..1], &gt[..1], &RpeOptions::default()).is_err());
        // Collinear positions (a straight diagonal drive, far from the origin): the rotation
        // about the line is undetermined, so SE3/Sim3 alignment must refuse (evo: rank < 2).
        let line: Vec<Se3> = (0..50)
            .map(|i| {
                let s = i as f64 * 0.731;
                Se3::new(
                    Mat3::identity(),
                    Vec3::new(1000.0 + s, -2000.0 + 2.0 * s, 500.0 + 3.0 * s),
                )
            })
            .collect();
        let r = ape(&line, &line, AlignmentKind::Se3, Relation::Trans);
        assert!(
            matches!(
                r,
                Err(EvalError::Geometry(
                    ssp_geometry::GeometryError::Degenerate(_)
                ))
            ),
            "{r:?}"
        );
    }
}
