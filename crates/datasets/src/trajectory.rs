//! Trajectory files: KITTI poses, TUM and EuRoC, and timestamp association.
//!
//! A trajectory is a list of camera poses `T_w_c` (camera-to-world: `p_w = R p_c + t`), with
//! optional timestamps in seconds.
//!
//! Formats (as the `evo` tool reads them):
//! - **KITTI** poses: one pose per line, 12 numbers, the row-major top 3x4 block `[R | t]` of
//!   `T_w_c`. No timestamps (a separate `times.txt` holds one time per line).
//! - **TUM**: `t tx ty tz qx qy qz qw` per line (space separated, `#` starts a comment). The
//!   quaternion is normalised before it is turned into `R` (as evo does).
//! - **EuRoC** ground-truth CSV: a `#timestamp,...` header, then
//!   `t_ns, px, py, pz, qw, qx, qy, qz, ...` (at least 8 columns; time in nanoseconds,
//!   converted to seconds by `t_ns / 1e9` in f64 as evo does).
//!
//! Rotations are validated (finite, ‖RᵀR − I‖_max ≤ [`ROTATION_TOLERANCE`], det > 0, checked
//! with [`Se3::try_from_rt`]) but stored exactly as read, without re-orthonormalisation, so that
//! metrics computed on them reproduce evo (which keeps the raw matrices) to 1e-6.
//! Timestamps must be finite and non-decreasing (equal neighbours occur in real TUM/EuRoC
//! files and are accepted, as by evo).
//!
//! Association ([`associate`]) follows evo's `matching_time_indices`: for each stamp of the
//! shorter list, the nearest stamp of the longer list (after adding `offset`) is taken if
//! `|Δt| ≤ max_diff` (evo default [`DEFAULT_MAX_TIME_DIFF`] = 0.01 s); on an exact tie between the
//! upper and the lower neighbour the lower one wins, as in evo.

use crate::{DatasetError, Result};
use ssp_geometry::{Mat3, Se3, Vec3};
use std::fmt::Write as _;
use std::path::Path;

/// Tolerance on ‖RᵀR − I‖_max for a rotation read from a file. KITTI files carry 7 significant
/// digits (measured deviation up to 8.2e-7 on evo's `KITTI_00_ORB.txt`); evo's own `is_so3`
/// uses an absolute tolerance of 1e-6 on RᵀR; we are a bit more lenient for 6-digit files.
pub const ROTATION_TOLERANCE: f64 = 1e-5;

/// Largest accepted deviation of a file quaternion's norm from 1 (it is normalised after the
/// check). Real TUM ground truth deviates by up to 1.5e-4 (4-6 printed digits).
pub const QUATERNION_NORM_TOLERANCE: f64 = 1e-2;

/// evo's default maximum timestamp difference for association (`--t_max_diff`, seconds).
pub const DEFAULT_MAX_TIME_DIFF: f64 = 0.01;

/// Nanoseconds per second (EuRoC timestamps are integer nanoseconds).
const NANOSECONDS_PER_SECOND: f64 = 1e9;

/// Number of values in a KITTI pose line (3x4 matrix).
const KITTI_COLUMNS: usize = 12;
/// Number of values in a TUM line.
const TUM_COLUMNS: usize = 8;
/// Minimum number of columns of a EuRoC ground-truth CSV line.
const EUROC_MIN_COLUMNS: usize = 8;

/// A trajectory: poses `T_w_c` with optional timestamps (seconds).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Trajectory {
    /// One timestamp per pose (seconds), if the format has them.
    pub timestamps: Option<Vec<f64>>,
    /// Camera-to-world poses `T_w_c`.
    pub poses: Vec<Se3>,
}

impl Trajectory {
    /// Number of poses.
    pub fn len(&self) -> usize {
        self.poses.len()
    }

    /// True when there are no poses.
    pub fn is_empty(&self) -> bool {
        self.poses.is_empty()
    }

    /// Camera centres `t` of `T_w_c` (positions in the world frame).
    pub fn positions(&self) -> Vec<Vec3> {
        self.poses.iter().map(|p| p.translation).collect()
    }

    /// The sub-trajectory at the given indices (in that order).
    pub fn select(&self, ids: &[usize]) -> Trajectory {
        Trajectory {
            timestamps: self
                .timestamps
                .as_ref()
                .map(|t| ids.iter().filter_map(|&i| t.get(i).copied()).collect()),
            poses: ids
                .iter()
                .filter_map(|&i| self.poses.get(i).copied())
                .collect(),
        }
    }
}

/// Trajectory file format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrajectoryFormat {
    /// KITTI poses: 12 numbers per line.
    Kitti,
    /// TUM: `t tx ty tz qx qy qz qw`.
    Tum,
    /// EuRoC ground-truth CSV (nanosecond timestamps, `qw` first).
    Euroc,
}

impl std::str::FromStr for TrajectoryFormat {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "kitti" => Ok(Self::Kitti),
            "tum" => Ok(Self::Tum),
            "euroc" => Ok(Self::Euroc),
            other => Err(format!(
                "unknown trajectory format '{other}' (kitti, tum, euroc)"
            )),
        }
    }
}

fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))
}

/// Data lines of a text file: (1-based line number, trimmed content), skipping blank lines and
/// `#` comments.
fn data_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

/// Parses the fields of one line as finite f64, naming the file, line and offending value.
fn parse_fields<'a>(
    path: &Path,
    line_no: usize,
    fields: impl Iterator<Item = &'a str>,
) -> Result<Vec<f64>> {
    fields
        .enumerate()
        .map(|(col, f)| {
            let v: f64 = f.trim().parse().map_err(|_| {
                DatasetError::parse(
                    path,
                    line_no,
                    format!("column {}: '{f}' is not a number", col + 1),
                )
            })?;
            if !v.is_finite() {
                return Err(DatasetError::parse(
                    path,
                    line_no,
                    format!("column {}: non-finite value '{f}'", col + 1),
                ));
            }
            Ok(v)
        })
        .collect()
}

/// Detects the format of a trajectory file from its first data line: a comma-separated line
/// (or a `#timestamp,` header) is EuRoC, 12 numbers KITTI, 8 numbers TUM.
pub fn detect_format(path: impl AsRef<Path>) -> Result<TrajectoryFormat> {
    let path = path.as_ref();
    let text = read_text(path)?;
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() {
            continue;
        }
        if line.starts_with('#') {
            if line.contains(',') && line.to_ascii_lowercase().contains("timestamp") {
                return Ok(TrajectoryFormat::Euroc);
            }
            continue;
        }
        if line.contains(',') {
            return Ok(TrajectoryFormat::Euroc);
        }
        let n = line.split_whitespace().count();
        return match n {
            KITTI_COLUMNS => Ok(TrajectoryFormat::Kitti),
            TUM_COLUMNS => Ok(TrajectoryFormat::Tum),
            _ => Err(DatasetError::parse(
                path,
                i + 1,
                format!("cannot detect the trajectory format: {n} columns (KITTI has 12, TUM 8, EuRoC is CSV)"),
            )),
        };
    }
    Err(DatasetError::invalid(
        path,
        "empty trajectory file (no data lines)",
    ))
}

/// Reads a trajectory, detecting the format when `format` is `None`.
pub fn read_trajectory(
    path: impl AsRef<Path>,
    format: Option<TrajectoryFormat>,
) -> Result<Trajectory> {
    let path = path.as_ref();
    let format = match format {
        Some(f) => f,
        None => detect_format(path)?,
    };
    match format {
        TrajectoryFormat::Kitti => Ok(Trajectory {
            timestamps: None,
            poses: read_kitti_poses(path)?,
        }),
        TrajectoryFormat::Tum => read_tum(path),
        TrajectoryFormat::Euroc => read_euroc(path),
    }
}

fn pose_from_rt(path: &Path, line_no: usize, r: Mat3, t: Vec3) -> Result<Se3> {
    // Validate with the geometry crate's checked constructor, keep the raw matrix (see the
    // module doc: evo does not re-orthonormalise).
    Se3::try_from_rt(r, t, ROTATION_TOLERANCE)
        .map_err(|e| DatasetError::parse(path, line_no, format!("invalid pose: {e}")))?;
    Ok(Se3::new(r, t))
}

fn pose_from_quaternion(
    path: &Path,
    line_no: usize,
    t: Vec3,
    qw: f64,
    qx: f64,
    qy: f64,
    qz: f64,
) -> Result<Se3> {
    let q = nalgebra::Quaternion::new(qw, qx, qy, qz);
    let norm = q.norm();
    if (norm - 1.0).abs() > QUATERNION_NORM_TOLERANCE {
        return Err(DatasetError::parse(
            path,
            line_no,
            format!("quaternion (qw {qw}, qx {qx}, qy {qy}, qz {qz}) has norm {norm}, not 1"),
        ));
    }
    let uq = nalgebra::UnitQuaternion::from_quaternion(q);
    Ok(Se3::from_quaternion(&uq, t))
}

fn check_monotonic(path: &Path, stamps: &[(usize, f64)]) -> Result<()> {
    for w in stamps.windows(2) {
        if w[1].1 < w[0].1 {
            return Err(DatasetError::parse(
                path,
                w[1].0,
                format!(
                    "timestamp {} is before the previous one ({}): timestamps must not decrease",
                    w[1].1, w[0].1
                ),
            ));
        }
    }
    Ok(())
}

/// Reads a KITTI poses file (12 numbers per line, `T_w_c` row-major 3x4).
pub fn read_kitti_poses(path: impl AsRef<Path>) -> Result<Vec<Se3>> {
    let path = path.as_ref();
    let text = read_text(path)?;
    let mut poses = Vec::new();
    for (line_no, line) in data_lines(&text) {
        let v = parse_fields(path, line_no, line.split_whitespace())?;
        if v.len() != KITTI_COLUMNS {
            return Err(DatasetError::parse(
                path,
                line_no,
                format!(
                    "expected {KITTI_COLUMNS} numbers (KITTI 3x4 pose), found {}",
                    v.len()
                ),
            ));
        }
        let r = Mat3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
        let t = Vec3::new(v[3], v[7], v[11]);
        poses.push(pose_from_rt(path, line_no, r, t)?);
    }
    if poses.is_empty() {
        return Err(DatasetError::invalid(path, "no poses in KITTI poses file"));
    }
    Ok(poses)
}

/// Reads a KITTI `times.txt` (one time in seconds per line, non-decreasing).
pub fn read_times(path: impl AsRef<Path>) -> Result<Vec<f64>> {
    let path = path.as_ref();
    let text = read_text(path)?;
    let mut stamps = Vec::new();
    for (line_no, line) in data_lines(&text) {
        let v = parse_fields(path, line_no, line.split_whitespace())?;
        if v.len() != 1 {
            return Err(DatasetError::parse(
                path,
                line_no,
                format!("expected 1 number (a time in seconds), found {}", v.len()),
            ));
        }
        stamps.push((line_no, v[0]));
    }
    if stamps.is_empty() {
        return Err(DatasetError::invalid(path, "no times in times file"));
    }
    check_monotonic(path, &stamps)?;
    Ok(stamps.into_iter().map(|(_, t)| t).collect())
}

/// Reads a TUM trajectory `t tx ty tz qx qy qz qw`.
pub fn read_tum(path: impl AsRef<Path>) -> Result<Trajectory> {
    let path = path.as_ref();
    let text = read_text(path)?;
    let mut stamps = Vec::new();
    let mut poses = Vec::new();
    for (line_no, line) in data_lines(&text) {
        let v = parse_fields(path, line_no, line.split_whitespace())?;
        if v.len() != TUM_COLUMNS {
            return Err(DatasetError::parse(
                path,
                line_no,
                format!(
                    "expected {TUM_COLUMNS} numbers (TUM: t tx ty tz qx qy qz qw), found {}",
                    v.len()
                ),
            ));
        }
        let t = Vec3::new(v[1], v[2], v[3]);
        poses.push(pose_from_quaternion(
            path, line_no, t, v[7], v[4], v[5], v[6],
        )?);
        stamps.push((line_no, v[0]));
    }
    finish_timed(path, stamps, poses)
}

/// Reads a EuRoC ground-truth CSV (`t_ns, px, py, pz, qw, qx, qy, qz, ...`).
pub fn read_euroc(path: impl AsRef<Path>) -> Result<Trajectory> {
    let path = path.as_ref();
    let text = read_text(path)?;
    let mut stamps = Vec::new();
    let mut poses = Vec::new();
    for (line_no, line) in data_lines(&text) {
        let v = parse_fields(path, line_no, line.split(','))?;
        if v.len() < EUROC_MIN_COLUMNS {
            return Err(DatasetError::parse(
                path,
                line_no,
                format!("expected at least {EUROC_MIN_COLUMNS} comma-separated numbers (EuRoC: t_ns, p, q_wxyz), found {}", v.len()),
            ));
        }
        let t = Vec3::new(v[1], v[2], v[3]);
        poses.push(pose_from_quaternion(
            path, line_no, t, v[4], v[5], v[6], v[7],
        )?);
        stamps.push((line_no, v[0] / NANOSECONDS_PER_SECOND));
    }
    finish_timed(path, stamps, poses)
}

fn finish_timed(path: &Path, stamps: Vec<(usize, f64)>, poses: Vec<Se3>) -> Result<Trajectory> {
    if poses.is_empty() {
        return Err(DatasetError::invalid(path, "no poses in trajectory file"));
    }
    check_monotonic(path, &stamps)?;
    Ok(Trajectory {
        timestamps: Some(stamps.into_iter().map(|(_, t)| t).collect()),
        poses,
    })
}

fn write_text(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).map_err(|e| DatasetError::io(path, e))
}

/// Writes a KITTI poses file (full f64 precision, `{:e}` round-trips exactly).
pub fn write_kitti(path: impl AsRef<Path>, poses: &[Se3]) -> Result<()> {
    let path = path.as_ref();
    let mut s = String::with_capacity(poses.len() * 12 * 24);
    for p in poses {
        let (r, t) = (&p.rotation, &p.translation);
        let vals = [
            r[(0, 0)],
            r[(0, 1)],
            r[(0, 2)],
            t.x,
            r[(1, 0)],
            r[(1, 1)],
            r[(1, 2)],
            t.y,
            r[(2, 0)],
            r[(2, 1)],
            r[(2, 2)],
            t.z,
        ];
        check_finite_out(path, &vals)?;
        let line: Vec<String> = vals.iter().map(|v| format!("{v:e}")).collect();
        let _ = writeln!(s, "{}", line.join(" "));
    }
    write_text(path, &s)
}

/// Writes a TUM trajectory `t tx ty tz qx qy qz qw` (full f64 precision).
pub fn write_tum(path: impl AsRef<Path>, timestamps: &[f64], poses: &[Se3]) -> Result<()> {
    let path = path.as_ref();
    if timestamps.len() != poses.len() {
        return Err(DatasetError::invalid(
            path,
            format!("{} timestamps for {} poses", timestamps.len(), poses.len()),
        ));
    }
    let mut s = String::with_capacity(poses.len() * 8 * 24);
    for (t, p) in timestamps.iter().zip(poses) {
        let q = p.quaternion();
        let vals = [
            *t,
            p.translation.x,
            p.translation.y,
            p.translation.z,
            q.i,
            q.j,
            q.k,
            q.w,
        ];
        check_finite_out(path, &vals)?;
        let line: Vec<String> = vals.iter().map(|v| format!("{v:e}")).collect();
        let _ = writeln!(s, "{}", line.join(" "));
    }
    write_text(path, &s)
}

fn check_finite_out(path: &Path, vals: &[f64]) -> Result<()> {
    if vals.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(DatasetError::invalid(
            path,
            "refusing to write a non-finite pose",
        ))
    }
}

/// Matching index pairs `(i_a, i_b)` between two timestamp lists, as evo's
/// `matching_time_indices(stamps_a, stamps_b, max_diff, offset)`: each stamp of `a` is matched
/// with the nearest stamp of `b + offset` if `|Δt| ≤ max_diff` (ties go to the earlier stamp of
/// `b`). `b` must be non-decreasing (the readers guarantee it).
pub fn matching_time_indices(
    a: &[f64],
    b: &[f64],
    max_diff: f64,
    offset: f64,
) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let (Some(&b_first), Some(&b_last)) = (b.first(), b.last()) else {
        return out;
    };
    let (b_first, b_last) = (b_first + offset, b_last + offset);
    for (ia, &ta) in a.iter().enumerate() {
        if ta < b_first - max_diff || ta > b_last + max_diff {
            continue;
        }
        // First index with b + offset > ta (numpy searchsorted side="right").
        let mut ib = b.partition_point(|&tb| tb + offset <= ta);
        if ib >= b.len() {
            ib = b.len() - 1;
        }
        let diff_ub = b[ib] + offset - ta;
        let diff_lb = if ib > 0 {
            ta - (b[ib - 1] + offset)
        } else {
            f64::INFINITY
        };
        let best = if diff_ub <= max_diff && diff_ub < diff_lb {
            ib
        } else if diff_lb <= max_diff && diff_lb <= diff_ub {
            ib - 1
        } else {
            continue;
        };
        out.push((ia, best));
    }
    out
}

/// Associates two timed trajectories by timestamp, as evo's `associate_trajectories`: the
/// shorter one drives the matching, `offset` is added to the second trajectory's stamps.
/// Returns the two synchronised trajectories (same length, in the order given).
pub fn associate(
    first: &Trajectory,
    second: &Trajectory,
    max_diff: f64,
    offset: f64,
    names: (&Path, &Path),
) -> Result<(Trajectory, Trajectory)> {
    let stamps = |t: &Trajectory, p: &Path| -> Result<Vec<f64>> {
        t.timestamps.clone().ok_or_else(|| {
            DatasetError::invalid(p, "trajectory has no timestamps; cannot associate by time")
        })
    };
    let s1 = stamps(first, names.0)?;
    let s2 = stamps(second, names.1)?;
    let second_longer = second.len() > first.len();
    let pairs = if second_longer {
        matching_time_indices(&s1, &s2, max_diff, offset)
    } else {
        matching_time_indices(&s2, &s1, max_diff, -offset)
            .into_iter()
            .map(|(a, b)| (b, a))
            .collect()
    };
    if pairs.is_empty() {
        return Err(DatasetError::invalid(
            names.1,
            format!(
                "no matching timestamps with {} (max. time difference {max_diff} s, offset {offset} s); \
                 first: {:.6}..{:.6} s, second: {:.6}..{:.6} s",
                names.0.display(),
                s1.first().copied().unwrap_or(f64::NAN),
                s1.last().copied().unwrap_or(f64::NAN),
                s2.first().copied().unwrap_or(f64::NAN),
                s2.last().copied().unwrap_or(f64::NAN),
            ),
        ));
    }
    let ids1: Vec<usize> = pairs.iter().map(|p| p.0).collect();
    let ids2: Vec<usize> = pairs.iter().map(|p| p.1).collect();
    Ok((first.select(&ids1), second.select(&ids2)))
}

/// Tolerance used by the Semantic SuperPoint paper's scripts to find a keyframe timestamp in
/// KITTI's `times.txt` (seconds).
pub const KEYFRAME_TIME_TOLERANCE: f64 = 1e-5;

/// Samples ground-truth poses at keyframe timestamps through a KITTI `times.txt`: for each
/// keyframe time, the frame whose time is within [`KEYFRAME_TIME_TOLERANCE`] (nearest one).
/// Returns the frame index of every keyframe; a keyframe with no such frame is an error naming
/// the keyframe file, its index and time.
pub fn frame_indices_at_times(
    times: &[f64],
    keyframe_times: &[f64],
    keyframe_file: &Path,
) -> Result<Vec<usize>> {
    let mut out = Vec::with_capacity(keyframe_times.len());
    for (k, &t) in keyframe_times.iter().enumerate() {
        let i = times.partition_point(|&x| x < t);
        let mut best: Option<(usize, f64)> = None;
        for j in [i.wrapping_sub(1), i] {
            if let Some(&x) = times.get(j) {
                let d = (x - t).abs();
                if d <= KEYFRAME_TIME_TOLERANCE && best.is_none_or(|(_, bd)| d < bd) {
                    best = Some((j, d));
                }
            }
        }
        match best {
            Some((j, _)) => out.push(j),
            None => {
                return Err(DatasetError::invalid(
                    keyframe_file,
                    format!("keyframe {k} (t = {t} s) matches no frame time within {KEYFRAME_TIME_TOLERANCE} s"),
                ))
            }
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;
    use ssp_geometry::so3;
    use std::path::PathBuf;

    fn write(dir: &tempfile::TempDir, name: &str, text: &str) -> PathBuf {
        let p = dir.path().join(name);
        std::fs::write(&p, text).unwrap();
        p
    }

    fn parse_err_line(e: DatasetError) -> (usize, String) {
        match e {
            DatasetError::Parse { line, message, .. } => (line, message),
            other => panic!("expected a parse error, got {other}"),
        }
    }

    fn arb_pose() -> impl Strategy<Value = Se3> {
        (
            prop::array::uniform3(-3.0f64..3.0),
            prop::array::uniform3(-100.0f64..100.0),
        )
            .prop_map(|(w, t)| Se3::new(so3::exp(&Vec3::from(w)), Vec3::from(t)))
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 32, rng_seed: proptest::test_runner::RngSeed::Fixed(3), ..ProptestConfig::default() })]
        #[test]
        fn kitti_round_trip(poses in prop::collection::vec(arb_pose(), 1..20)) {
            let dir = tempfile::tempdir().unwrap();
            let p = dir.path().join("k.txt");
            write_kitti(&p, &poses).unwrap();
            prop_assert_eq!(detect_format(&p).unwrap(), TrajectoryFormat::Kitti);
            let back = read_kitti_poses(&p).unwrap();
            prop_assert_eq!(back, poses);
        }

        #[test]
        fn tum_round_trip(poses in prop::collection::vec(arb_pose(), 1..20), t0 in 0.0f64..1e9) {
            let dir = tempfile::tempdir().unwrap();
            let p = dir.path().join("t.txt");
            let stamps: Vec<f64> = (0..poses.len()).map(|i| t0 + 0.1 * i as f64).collect();
            write_tum(&p, &stamps, &poses).unwrap();
            prop_assert_eq!(detect_format(&p).unwrap(), TrajectoryFormat::Tum);
            let back = read_trajectory(&p, None).unwrap();
            prop_assert_eq!(back.timestamps.as_ref().unwrap(), &stamps);
            for (a, b) in back.poses.iter().zip(&poses) {
                prop_assert!((a.rotation - b.rotation).abs().max() < 1e-12);
                prop_assert_eq!(a.translation, b.translation);
            }
        }
    }

    #[test]
    fn reads_real_files_of_each_format() {
        let Some(root) = ssp_testdata::shared("evo") else {
            return;
        };
        let k = read_trajectory(root.join("KITTI_00_gt.txt"), None).unwrap();
        assert_eq!(k.len(), 4541);
        assert!(k.timestamps.is_none());
        // Second line of KITTI 00 ground truth: t_z = 8.586941e-01.
        assert!((k.poses[1].translation.z - 8.586941e-01).abs() < 1e-15);
        let t = read_trajectory(root.join("freiburg1_xyz-groundtruth.txt"), None).unwrap();
        assert_eq!(t.len(), 3000);
        let e = read_trajectory(root.join("V102_groundtruth.csv"), None).unwrap();
        assert_eq!(
            detect_format(root.join("V102_groundtruth.csv")).unwrap(),
            TrajectoryFormat::Euroc
        );
        assert_eq!(e.len(), 16702);
        let t0 = e.timestamps.as_ref().unwrap()[0];
        assert!((t0 - 1_403_715_524.907_143).abs() < 1e-6);
        // First EuRoC line: p = (0.515356, 1.996773, 0.971104).
        assert_eq!(
            e.poses[0].translation,
            Vec3::new(0.515356, 1.996773, 0.971104)
        );
        let times = read_times(root.join("KITTI_00_gt_times.txt")).unwrap();
        assert_eq!(times.len(), 4541);
        assert!((times[1] - 1.037359e-01).abs() < 1e-15);
    }

    #[test]
    fn wrong_column_count_names_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            &dir,
            "k.txt",
            "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n",
        );
        let (line, msg) = parse_err_line(read_kitti_poses(&p).unwrap_err());
        assert_eq!(line, 2);
        assert!(msg.contains("found 11"), "{msg}");
        let p = write(&dir, "t.txt", "# c\n0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 1\n");
        let (line, _) = parse_err_line(read_tum(&p).unwrap_err());
        assert_eq!(line, 3);
        let p = write(&dir, "x.txt", "1 2 3\n");
        let (line, msg) = parse_err_line(detect_format(&p).unwrap_err());
        assert_eq!(line, 1);
        assert!(msg.contains("3 columns"));
    }

    #[test]
    fn nan_and_garbage_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            &dir,
            "k.txt",
            "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 NaN 0 1 0 0 0 0 1 0\n",
        );
        let (line, msg) = parse_err_line(read_kitti_poses(&p).unwrap_err());
        assert_eq!(line, 2);
        assert!(msg.contains("column 4") && msg.contains("NaN"), "{msg}");
        let p = write(&dir, "t.txt", "0 0 0 abc 0 0 0 1\n");
        let (line, msg) = parse_err_line(read_tum(&p).unwrap_err());
        assert_eq!(line, 1);
        assert!(msg.contains("'abc'"), "{msg}");
        let err = read_kitti_poses(&p).unwrap_err().to_string();
        assert!(err.contains("t.txt:1"), "{err}");
    }

    #[test]
    fn non_orthonormal_rotation_is_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            &dir,
            "k.txt",
            "1 0 0 0 0 1 0 0 0 0 1 0\n1.1 0 0 0 0 1 0 0 0 0 1 0\n",
        );
        let (line, msg) = parse_err_line(read_kitti_poses(&p).unwrap_err());
        assert_eq!(line, 2);
        assert!(msg.contains("not a rotation"), "{msg}");
        // A reflection (det = -1) is rejected too.
        let p = write(&dir, "r.txt", "-1 0 0 0 0 1 0 0 0 0 1 0\n");
        assert_eq!(parse_err_line(read_kitti_poses(&p).unwrap_err()).0, 1);
        // A zero quaternion.
        let p = write(&dir, "q.txt", "0 0 0 0 0 0 0 0\n");
        let (_, msg) = parse_err_line(read_tum(&p).unwrap_err());
        assert!(msg.contains("norm"), "{msg}");
    }

    #[test]
    fn decreasing_timestamps_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            &dir,
            "t.txt",
            "0 0 0 0 0 0 0 1\n0.2 0 0 0 0 0 0 1\n0.2 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n",
        );
        let (line, msg) = parse_err_line(read_tum(&p).unwrap_err());
        assert_eq!(line, 4);
        assert!(msg.contains("before the previous"), "{msg}");
        let p = write(&dir, "times.txt", "0\n1\n0.5\n");
        assert_eq!(parse_err_line(read_times(&p).unwrap_err()).0, 3);
    }

    #[test]
    fn empty_file_is_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(&dir, "e.txt", "# only a comment\n\n");
        assert!(matches!(
            detect_format(&p),
            Err(DatasetError::Invalid { .. })
        ));
        assert!(matches!(
            read_kitti_poses(&p),
            Err(DatasetError::Invalid { .. })
        ));
    }

    #[test]
    fn matching_follows_evo() {
        let b = [0.0, 0.1, 0.2, 0.3];
        // 0.149 is nearer 0.1; 0.25 is a tie (0.05 each) -> the earlier stamp (evo: diff_lb <= diff_ub).
        let a = [0.149, 0.25, 0.5, -0.005];
        let m = matching_time_indices(&a, &b, 0.06, 0.0);
        assert_eq!(m, vec![(0, 1), (1, 2), (3, 0)]);
        // With an offset of 0.2 on b: 0.25 -> b[0] + 0.2 = 0.2 is 0.05 away, b[1] + 0.2 = 0.3 too: earlier wins.
        let m = matching_time_indices(&[0.25], &b, 0.06, 0.2);
        assert_eq!(m, vec![(0, 0)]);
        assert!(matching_time_indices(&[5.0], &b, 0.01, 0.0).is_empty());
    }

    #[test]
    fn associate_errors_without_overlap() {
        let mk = |t0: f64| Trajectory {
            timestamps: Some((0..5).map(|i| t0 + i as f64).collect()),
            poses: vec![Se3::identity(); 5],
        };
        let e = associate(
            &mk(0.0),
            &mk(100.0),
            DEFAULT_MAX_TIME_DIFF,
            0.0,
            (Path::new("a"), Path::new("b")),
        )
        .unwrap_err();
        assert!(e.to_string().contains("no matching timestamps"), "{e}");
        let (x, y) = associate(
            &mk(0.0),
            &mk(2.0),
            DEFAULT_MAX_TIME_DIFF,
            0.0,
            (Path::new("a"), Path::new("b")),
        )
        .unwrap();
        assert_eq!(x.timestamps.unwrap(), vec![2.0, 3.0, 4.0]);
        assert_eq!(y.timestamps.unwrap(), vec![2.0, 3.0, 4.0]);
    }

    #[test]
    fn keyframe_sampling() {
        let times = [0.0, 0.103736, 0.207338, 0.311075];
        let idx = frame_indices_at_times(&times, &[0.207338, 0.311075], Path::new("kf")).unwrap();
        assert_eq!(idx, vec![2, 3]);
        let e = frame_indices_at_times(&times, &[0.2074], Path::new("kf")).unwrap_err();
        assert!(e.to_string().contains("keyframe 0"), "{e}");
    }
}
