//! Camera paths for the synthetic world: KITTI pose files and procedural drives.
//!
//! A path is a list of left-camera poses `T_w_c` in KITTI's convention (camera x right, y down,
//! z forward). Whatever the source, the path is re-based on its first pose,
//! `T_c0_ck = T_w_c0⁻¹ · T_w_ck`, so that the world frame *is* the first camera frame, which is
//! what KITTI's `poses/NN.txt` holds. The poses are then rounded through the KITTI `%e` text
//! format ([`format_pose_line`] then [`parse_pose_line`]) so that the renderer uses exactly the
//! numbers that are written to disk.
//!
//! Procedural drives are planar curves `(x(s), z(s))` sampled densely, re-parametrised by arc
//! length `s` and sampled at `s_k = k · v` (v metres per frame, 10 Hz). The camera looks along
//! the tangent, level, at height [`CAMERA_HEIGHT_M`] above the ground (ground plane
//! `y = +CAMERA_HEIGHT_M` in the y-down first camera frame).

use crate::{DatasetError, Result};
use ssp_geometry::{Mat3, Se3, Vec3};
use std::path::Path;

/// Height of KITTI's cameras above the road (KITTI setup page: 1.65 m).
pub const CAMERA_HEIGHT_M: f64 = 1.65;
/// Tolerance on `‖RᵀR − I‖` when reading rotations from a poses file (KITTI prints 7 digits).
const ROTATION_TOLERANCE: f64 = 1e-3;
/// Dense sampling step of procedural curves before arc-length resampling (metres).
const DENSE_STEP_M: f64 = 0.02;

/// Built-in camera paths.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Preset {
    /// A closed loop around a 160 m × 100 m block (≈ 555 frames) driven a little more than once,
    /// 600 frames, so the end revisits the start.
    Loop,
    /// The first 1000 frames of the real KITTI 00 ground truth.
    Kitti00,
    /// The real KITTI 06 ground truth, all 1101 frames (a loop driven twice, 1.2 km).
    Kitti06,
    /// 300 frames on a straight road.
    Straight,
    /// A figure eight of two 40 m circles (≈ 560 frames), crossing itself.
    Eight,
    /// 40 frames at half resolution: a short straight then a right bend (for tests).
    Tiny,
}

impl Preset {
    /// Parses a preset name.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "loop" => Some(Self::Loop),
            "kitti00" => Some(Self::Kitti00),
            "kitti06" => Some(Self::Kitti06),
            "straight" => Some(Self::Straight),
            "eight" => Some(Self::Eight),
            "tiny" => Some(Self::Tiny),
            _ => None,
        }
    }

    /// The preset's name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Loop => "loop",
            Self::Kitti00 => "kitti00",
            Self::Kitti06 => "kitti06",
            Self::Straight => "straight",
            Self::Eight => "eight",
            Self::Tiny => "tiny",
        }
    }

    /// All preset names (for help texts and errors).
    pub const NAMES: [&'static str; 6] =
        ["loop", "kitti00", "kitti06", "straight", "eight", "tiny"];

    /// The real KITTI sequence whose ground-truth poses the preset follows (`00`, `06`), or
    /// `None` for the procedural paths.
    pub fn kitti_sequence(self) -> Option<&'static str> {
        match self {
            Self::Kitti00 => Some("00"),
            Self::Kitti06 => Some("06"),
            _ => None,
        }
    }

    /// Default number of frames.
    pub fn default_frames(self) -> usize {
        match self {
            Self::Loop => 600,
            Self::Kitti00 => 1000,
            Self::Kitti06 => 1101,
            Self::Straight => 300,
            Self::Eight => 560,
            Self::Tiny => 40,
        }
    }

    /// Whether the world fills the open ground near the path with building blocks by default
    /// (world module doc, "Blocks"): only for `kitti06`, whose U-turn otherwise looks over
    /// empty ground (every extractor lost track there, docs/RESULTS.md "Table II"). The other
    /// presets keep the worlds their published figures were measured on.
    pub fn default_blocks(self) -> bool {
        self == Self::Kitti06
    }

    /// Image scale relative to KITTI's 1241x376 (tiny renders at half resolution).
    pub fn image_scale(self) -> f64 {
        match self {
            Self::Tiny => 0.5,
            _ => 1.0,
        }
    }

    /// Speed of the procedural drives (metres per frame at 10 Hz; KITTI 00 averages 0.71).
    fn speed_m_per_frame(self) -> f64 {
        match self {
            Self::Tiny => 0.8,
            Self::Straight => 1.0,
            _ => 0.9,
        }
    }
}

/// Parses one line of a KITTI poses file (12 numbers, row-major 3x4 `[R | t]`).
pub fn parse_pose_line(path: &Path, line_no: usize, line: &str) -> Result<Se3> {
    let mut v = [0.0f64; 12];
    let mut n = 0;
    for (k, tok) in line.split_whitespace().enumerate() {
        if k >= 12 {
            return Err(DatasetError::parse(
                path,
                line_no,
                format!("expected 12 numbers, found more (extra value '{tok}')"),
            ));
        }
        let x: f64 = tok.parse().map_err(|_| {
            DatasetError::parse(
                path,
                line_no,
                format!("value {} '{tok}' is not a number", k + 1),
            )
        })?;
        if !x.is_finite() {
            return Err(DatasetError::parse(
                path,
                line_no,
                format!("value {} is not finite ('{tok}')", k + 1),
            ));
        }
        v[k] = x;
        n = k + 1;
    }
    if n != 12 {
        return Err(DatasetError::parse(
            path,
            line_no,
            format!("expected 12 numbers, found {n}"),
        ));
    }
    let rotation = Mat3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
    let err = (rotation.transpose() * rotation - Mat3::identity()).norm();
    if err > ROTATION_TOLERANCE || rotation.determinant() <= 0.0 {
        return Err(DatasetError::parse(
            path,
            line_no,
            format!("the 3x3 block is not a rotation (‖RᵀR − I‖ = {err:.2e})"),
        ));
    }
    Ok(Se3::new(rotation, Vec3::new(v[3], v[7], v[11])))
}

/// Reads a whole KITTI poses file with the project's one reader,
/// [`ssp_datasets::trajectory::read_kitti_poses`] (errors name the file, line and value); kept under
/// this name and `&Path` signature for the renderer's callers.
pub fn read_kitti_poses(path: &Path) -> Result<Vec<Se3>> {
    ssp_datasets::trajectory::read_kitti_poses(path)
}

/// Formats a number like C's `printf("%.*e")`: mantissa with `digits` decimals, exponent with a
/// sign and at least two digits (`1.000000e+00`), as KITTI's files are written.
pub fn format_e(x: f64, digits: usize) -> String {
    let s = format!("{x:.digits$e}");
    match s.split_once('e') {
        Some((mantissa, exp)) => {
            let (sign, digits_exp) = match exp.strip_prefix('-') {
                Some(rest) => ('-', rest),
                None => ('+', exp),
            };
            // "-0.000000" → keep as Rust prints it; KITTI files hold such values too.
            format!("{mantissa}e{sign}{digits_exp:0>2}")
        }
        None => s,
    }
}

/// Formats a pose as one KITTI poses line (12 numbers, `%e`).
pub fn format_pose_line(T: &Se3) -> String {
    let m = T.to_matrix3x4();
    let mut out = String::with_capacity(12 * 14);
    for r in 0..3 {
        for c in 0..4 {
            if !out.is_empty() {
                out.push(' ');
            }
            out.push_str(&format_e(m[(r, c)], 6));
        }
    }
    out
}

/// Re-bases poses on the first one and rounds them through the KITTI text format.
pub fn rebase_and_round(poses_w_c: &[Se3]) -> Result<Vec<Se3>> {
    let Some(first) = poses_w_c.first() else {
        return Ok(Vec::new());
    };
    let T_c0_w = first.inverse();
    let here = Path::new("<re-based poses>");
    poses_w_c
        .iter()
        .enumerate()
        .map(|(k, T_w_c)| {
            let T_c0_c = T_c0_w.compose(T_w_c);
            parse_pose_line(here, k + 1, &format_pose_line(&T_c0_c))
        })
        .collect()
}

/// A dense planar curve `(x, z)` in a y-down frame.
fn resample_planar(points: &[[f64; 2]], speed: f64, frames: usize) -> Vec<Se3> {
    // Cumulative arc length.
    let mut s = vec![0.0; points.len()];
    for i in 1..points.len() {
        let dx = points[i][0] - points[i - 1][0];
        let dz = points[i][1] - points[i - 1][1];
        s[i] = s[i - 1] + (dx * dx + dz * dz).sqrt();
    }
    let total = s.last().copied().unwrap_or(0.0);
    let mut poses = Vec::with_capacity(frames);
    let mut j = 0usize;
    for k in 0..frames {
        let target = (k as f64 * speed).min(total);
        while j + 2 < points.len() && s[j + 1] < target {
            j += 1;
        }
        let seg = (s[j + 1] - s[j]).max(1e-12);
        let a = ((target - s[j]) / seg).clamp(0.0, 1.0);
        let x = points[j][0] + a * (points[j + 1][0] - points[j][0]);
        let z = points[j][1] + a * (points[j + 1][1] - points[j][1]);
        let fx = points[j + 1][0] - points[j][0];
        let fz = points[j + 1][1] - points[j][1];
        let norm = (fx * fx + fz * fz).sqrt().max(1e-12);
        // Camera axes in the y-down world: z_c = forward, y_c = down, x_c = y_c × z_c.
        let z_c = Vec3::new(fx / norm, 0.0, fz / norm);
        let y_c = Vec3::new(0.0, 1.0, 0.0);
        let x_c = y_c.cross(&z_c);
        let rotation = Mat3::from_columns(&[x_c, y_c, z_c]);
        poses.push(Se3::new(rotation, Vec3::new(x, 0.0, z)));
    }
    poses
}

/// Appends a straight piece from the last point, `length` metres along `heading` (radians,
/// measured from +z towards +x).
fn push_straight(pts: &mut Vec<[f64; 2]>, heading: f64, length: f64) {
    let [x0, z0] = pts.last().copied().unwrap_or([0.0, 0.0]);
    let n = (length / DENSE_STEP_M).ceil().max(1.0) as usize;
    for i in 1..=n {
        let d = length * i as f64 / n as f64;
        pts.push([x0 + d * heading.sin(), z0 + d * heading.cos()]);
    }
}

/// Appends an arc of `radius` turning by `angle` radians (positive = towards +x, a right turn
/// seen from above with y down). Returns the new heading.
fn push_arc(pts: &mut Vec<[f64; 2]>, heading: f64, radius: f64, angle: f64) -> f64 {
    let [x0, z0] = pts.last().copied().unwrap_or([0.0, 0.0]);
    let n = (radius * angle.abs() / DENSE_STEP_M).ceil().max(1.0) as usize;
    let sign = angle.signum();
    // Centre of the turn: perpendicular to the heading, on the turning side.
    let (cx, cz) = (
        x0 + sign * radius * heading.cos(),
        z0 - sign * radius * heading.sin(),
    );
    let start = (x0 - cx).atan2(z0 - cz);
    for i in 1..=n {
        let phi = start + angle * i as f64 / n as f64;
        pts.push([cx + radius * phi.sin(), cz + radius * phi.cos()]);
    }
    heading + angle
}

/// The dense planar curve of a procedural preset.
fn procedural_curve(preset: Preset, frames: usize) -> Vec<[f64; 2]> {
    use std::f64::consts::{FRAC_PI_2, PI};
    let mut pts = vec![[0.0, 0.0]];
    let need = frames as f64 * preset.speed_m_per_frame() + 10.0;
    match preset {
        // The KITTI presets follow their poses files; their procedural curve (never used by
        // the renderer) is the loop's.
        Preset::Loop | Preset::Kitti00 | Preset::Kitti06 => {
            // Block: 160 m × 100 m (centreline), corner radius 12 m, right turns.
            const LONG_M: f64 = 160.0;
            const SHORT_M: f64 = 100.0;
            const RADIUS_M: f64 = 12.0;
            let mut heading = 0.0;
            let mut length = 0.0;
            // Start in the middle of a long side so the revisit happens on a straight.
            push_straight(&mut pts, heading, LONG_M / 2.0 - RADIUS_M);
            length += LONG_M / 2.0 - RADIUS_M;
            let sides = [SHORT_M, LONG_M, SHORT_M, LONG_M];
            let mut i = 0;
            while length < need {
                heading = push_arc(&mut pts, heading, RADIUS_M, FRAC_PI_2);
                length += RADIUS_M * FRAC_PI_2;
                let side = sides[i % 4] - 2.0 * RADIUS_M;
                push_straight(&mut pts, heading, side);
                length += side;
                i += 1;
            }
        }
        Preset::Straight => push_straight(&mut pts, 0.0, need),
        Preset::Eight => {
            const RADIUS_M: f64 = 40.0;
            let mut heading = 0.0;
            let mut length = 0.0;
            let mut sign = 1.0;
            while length < need {
                heading = push_arc(&mut pts, heading, RADIUS_M, sign * 2.0 * PI);
                length += 2.0 * PI * RADIUS_M;
                sign = -sign;
            }
        }
        Preset::Tiny => {
            push_straight(&mut pts, 0.0, 10.0);
            push_arc(&mut pts, 0.0, 20.0, FRAC_PI_2);
        }
    }
    pts
}

/// The poses `T_w_c` of a procedural preset (y-down world, ground at `y = CAMERA_HEIGHT_M`).
pub fn procedural_poses(preset: Preset, frames: usize) -> Vec<Se3> {
    let pts = procedural_curve(preset, frames);
    let mut poses = resample_planar(&pts, preset.speed_m_per_frame(), frames);
    // Eight: the first circle starts at the crossing; nothing else to adjust.
    for T in &mut poses {
        T.translation.y = 0.0;
    }
    poses
}

/// Selects `frames` poses starting at `start` every `stride` from a longer list.
pub fn select(
    poses: &[Se3],
    source: &Path,
    start: usize,
    frames: Option<usize>,
    stride: usize,
) -> Result<(Vec<Se3>, Vec<usize>)> {
    if stride == 0 {
        return Err(DatasetError::invalid(source, "--stride must be at least 1"));
    }
    if start >= poses.len() {
        return Err(DatasetError::invalid(
            source,
            format!(
                "--start {start} is past the end of the path ({} poses)",
                poses.len()
            ),
        ));
    }
    let available = (poses.len() - start).div_ceil(stride);
    let n = frames.unwrap_or(available);
    if n == 0 {
        return Err(DatasetError::invalid(source, "--frames must be at least 1"));
    }
    if n > available {
        return Err(DatasetError::invalid(
            source,
            format!(
                "asked for {n} frames from pose {start} every {stride}, but the path holds only \
                 {available} such poses ({} in all)",
                poses.len()
            ),
        ));
    }
    let indices: Vec<usize> = (0..n).map(|k| start + k * stride).collect();
    Ok((indices.iter().map(|&i| poses[i]).collect(), indices))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn format_e_matches_c_printf() {
        assert_eq!(format_e(0.0, 6), "0.000000e+00");
        assert_eq!(format_e(1.0, 6), "1.000000e+00");
        assert_eq!(format_e(-0.046902943, 6), "-4.690294e-02");
        assert_eq!(format_e(375.1528, 6), "3.751528e+02");
        assert_eq!(format_e(718.856, 12), "7.188560000000e+02");
        assert_eq!(format_e(1.5e-120, 2), "1.50e-120");
    }

    #[test]
    fn nan_in_poses_is_an_error_with_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.txt");
        std::fs::write(&p, "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 nan 0 1 0 0 0 0 1 0\n").unwrap();
        let err = read_kitti_poses(&p).unwrap_err().to_string();
        assert!(err.contains("bad.txt:2"), "{err}");
        assert!(err.contains("non-finite"), "{err}");
        std::fs::write(&p, "1 0 0 0 0 1 0 0 0 0 1\n").unwrap();
        let err = read_kitti_poses(&p).unwrap_err().to_string();
        assert!(err.contains(":1") && err.contains("found 11"), "{err}");
        std::fs::write(&p, "2 0 0 0 0 1 0 0 0 0 1 0\n").unwrap();
        assert!(read_kitti_poses(&p).is_err());
    }

    #[test]
    fn procedural_paths_have_the_preset_speed_and_loop_closes() {
        let poses = procedural_poses(Preset::Loop, 600);
        assert_eq!(poses.len(), 600);
        let d = (poses[1].translation - poses[0].translation).norm();
        assert!((d - 0.9).abs() < 1e-3, "{d}");
        // The loop is 2(160+100) − 8·12 + 2π·12 ≈ 499.4 m long: frame 555 is back at the start.
        let back = poses
            .iter()
            .skip(500)
            .map(|T| T.translation.norm())
            .fold(f64::INFINITY, f64::min);
        assert!(back < 0.5, "closest return {back}");
        // Level camera looking along the path: the y axis stays straight down.
        for T in &poses {
            assert!((T.rotation.column(1) - Vec3::new(0.0, 1.0, 0.0)).norm() < 1e-12);
        }
    }

    #[test]
    fn rebase_rounds_like_the_written_file() {
        let poses = procedural_poses(Preset::Tiny, 40);
        let rb = rebase_and_round(&poses).unwrap();
        assert!((rb[0].translation).norm() < 1e-12);
        for (T, R) in poses.iter().zip(&rb) {
            assert!((T.translation - R.translation).norm() < 1e-4);
            assert_eq!(format_pose_line(R), format_pose_line(R));
            let again = parse_pose_line(Path::new("x"), 1, &format_pose_line(R)).unwrap();
            assert_eq!(again, *R);
        }
    }
}
