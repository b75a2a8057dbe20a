//! KITTI sequence readers: the odometry layout and the raw monocular layout.
//!
//! **Odometry** (`dataset/sequences/NN/`): `image_0/NNNNNN.png` (left grey), `image_1/` (right),
//! `calib.txt` with lines `P0: …` .. `P3: …` (3x4 row-major projection matrices, rectified),
//! `times.txt` (one timestamp in seconds per frame), ground truth `dataset/poses/NN.txt` (one
//! 3x4 `T_w_c` of the left camera per frame, world = first camera). From `P0 = K [I | 0]` we take
//! fx, fy, cx, cy; the right camera's `P1 = K [I | −b e₁]` has `P1[0,3] = −fx · b`, so the
//! baseline is `b = −P1[0,3] / P1[0,0]`.
//!
//! **Raw monocular** (the shared `raw_2011_09_26_drive_0001_sync_02` sample): `NNNNNNNNNN.jpg`
//! frames, `cam.txt` (3x3 K), `poses.txt` (3x4 per frame), no timestamps (KITTI raw runs at
//! 10 Hz, so frame i gets t = i / 10 s).
//!
//! Everything is validated when the sequence is opened: counts of images, times and poses must
//! agree, frame numbers must be contiguous from 0, calibration lines must have 12 numbers, and
//! a sequence written by the synthetic generator that is not marked complete is rejected.

use crate::trajectory::{read_kitti_poses, read_times};
use crate::{image_io, DatasetError, Result};
use nalgebra::Matrix3x4;
use ssp_geometry::{PinholeCamera, Se3, StereoRig};
use std::path::{Path, PathBuf};

/// KITTI raw frame rate (Hz), used when a layout has no timestamps.
pub const KITTI_RAW_FPS: f64 = 10.0;
/// Marker file: a sequence folder holding it is incomplete (a writer that cannot render into a
/// temporary folder writes it first and removes it last).
pub const INCOMPLETE_MARKER: &str = ".incomplete";
/// Suffix of the temporary folder the synthetic generator renders into
/// (`sequences/NN.partial/`, renamed to `sequences/NN/` when complete).
pub const PARTIAL_SUFFIX: &str = ".partial";

/// Which on-disk layout a sequence uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub enum Layout {
    /// KITTI odometry: `image_0/`, `image_1/`, `calib.txt`, `times.txt`.
    Odometry,
    /// KITTI raw monocular sample: `*.jpg`, `cam.txt`, `poses.txt`.
    RawMono,
}

/// An opened, validated KITTI-format sequence.
#[derive(Debug, Clone)]
pub struct KittiSequence {
    /// The sequence folder.
    pub dir: PathBuf,
    /// The layout.
    pub layout: Layout,
    /// The left (or only) camera.
    pub camera: PinholeCamera,
    /// The stereo rig when a right camera exists.
    pub rig: Option<StereoRig>,
    /// Left image paths, one per frame.
    pub left: Vec<PathBuf>,
    /// Right image paths (odometry layout with `image_1/`).
    pub right: Option<Vec<PathBuf>>,
    /// Timestamps (seconds), one per frame.
    pub times: Vec<f64>,
    /// Ground-truth poses `T_w_c` of the left camera, one per frame, if found.
    pub ground_truth: Option<Vec<Se3>>,
    /// Where the ground truth came from.
    pub ground_truth_path: Option<PathBuf>,
}

impl KittiSequence {
    /// Opens a sequence folder of either layout. `gt` overrides the ground-truth location; by
    /// default the odometry layout looks for `../../poses/NN.txt` (the KITTI `dataset/` tree) and
    /// the raw layout for `poses.txt` inside the folder.
    pub fn open(dir: &Path, gt: Option<&Path>) -> Result<Self> {
        if !dir.is_dir() {
            return Err(DatasetError::invalid(dir, "not a folder"));
        }
        let partial_name = dir
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.ends_with(PARTIAL_SUFFIX));
        if partial_name || dir.join(INCOMPLETE_MARKER).exists() {
            return Err(DatasetError::invalid(
                dir,
                "the sequence is incomplete (its generation was interrupted); generate it again",
            ));
        }
        if dir.join("image_0").is_dir() {
            Self::open_odometry(dir, gt)
        } else if dir.join("cam.txt").is_file() {
            Self::open_raw(dir, gt)
        } else {
            Err(DatasetError::invalid(
                dir,
                "not a KITTI sequence: expected `image_0/` + `calib.txt` (odometry) or `cam.txt` + `*.jpg` (raw)",
            ))
        }
    }

    fn open_odometry(dir: &Path, gt: Option<&Path>) -> Result<Self> {
        let left = list_frames(&dir.join("image_0"), "png")?;
        let right_dir = dir.join("image_1");
        let right = if right_dir.is_dir() {
            let r = list_frames(&right_dir, "png")?;
            if r.len() != left.len() {
                return Err(DatasetError::invalid(
                    &right_dir,
                    format!("{} right images but {} left images", r.len(), left.len()),
                ));
            }
            Some(r)
        } else {
            None
        };
        let calib_path = dir.join("calib.txt");
        let calib = read_calib(&calib_path)?;
        let (width, height) = image_io::dimensions(&left[0])?;
        let p0 = calib.p[0];
        let camera = PinholeCamera::new(
            p0[(0, 0)],
            p0[(1, 1)],
            p0[(0, 2)],
            p0[(1, 2)],
            width,
            height,
        )
        .map_err(|e| DatasetError::invalid(&calib_path, format!("P0: {e}")))?;
        let rig = match (&right, calib.p.get(1)) {
            (Some(_), Some(p1)) => {
                let baseline = -p1[(0, 3)] / p1[(0, 0)];
                Some(
                    StereoRig::new(camera, baseline)
                        .map_err(|e| DatasetError::invalid(&calib_path, format!("P1: {e}")))?,
                )
            }
            _ => None,
        };
        let times_path = dir.join("times.txt");
        let times = read_times(&times_path)?;
        if times.len() != left.len() {
            return Err(DatasetError::invalid(
                &times_path,
                format!(
                    "{} timestamps but {} images in image_0/",
                    times.len(),
                    left.len()
                ),
            ));
        }
        let gt_path = match gt {
            Some(p) => Some(p.to_path_buf()),
            None => default_odometry_gt(dir).filter(|p| p.is_file()),
        };
        let ground_truth = load_gt(gt_path.as_deref(), left.len())?;
        Ok(Self {
            dir: dir.to_path_buf(),
            layout: Layout::Odometry,
            camera,
            rig,
            left,
            right,
            times,
            ground_truth,
            ground_truth_path: gt_path,
        })
    }

    fn open_raw(dir: &Path, gt: Option<&Path>) -> Result<Self> {
        let left = list_frames(dir, "jpg")?;
        let cam_path = dir.join("cam.txt");
        let k = read_matrix3(&cam_path)?;
        let (width, height) = image_io::dimensions(&left[0])?;
        let camera = PinholeCamera::new(k[0][0], k[1][1], k[0][2], k[1][2], width, height)
            .map_err(|e| DatasetError::invalid(&cam_path, e.to_string()))?;
        let times = (0..left.len()).map(|i| i as f64 / KITTI_RAW_FPS).collect();
        let gt_path = match gt {
            Some(p) => Some(p.to_path_buf()),
            None => Some(dir.join("poses.txt")).filter(|p| p.is_file()),
        };
        let ground_truth = load_gt(gt_path.as_deref(), left.len())?;
        Ok(Self {
            dir: dir.to_path_buf(),
            layout: Layout::RawMono,
            camera,
            rig: None,
            left,
            right: None,
            times,
            ground_truth,
            ground_truth_path: gt_path,
        })
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.left.len()
    }

    /// Whether the sequence has no frames (never true for an opened sequence).
    pub fn is_empty(&self) -> bool {
        self.left.is_empty()
    }

    /// Duration in seconds (last − first timestamp).
    pub fn duration(&self) -> f64 {
        match (self.times.first(), self.times.last()) {
            (Some(a), Some(b)) => b - a,
            _ => 0.0,
        }
    }

    /// Loads frame `i` of the left camera as 8-bit grey.
    pub fn left_image(&self, i: usize) -> Result<image::GrayImage> {
        let p = self
            .left
            .get(i)
            .ok_or_else(|| DatasetError::invalid(&self.dir, format!("no frame {i}")))?;
        image_io::load_gray(p)
    }

    /// Loads frame `i` of the right camera as 8-bit grey.
    pub fn right_image(&self, i: usize) -> Result<image::GrayImage> {
        let p = self
            .right
            .as_ref()
            .and_then(|r| r.get(i))
            .ok_or_else(|| DatasetError::invalid(&self.dir, format!("no right frame {i}")))?;
        image_io::load_gray(p)
    }

    /// Ground-truth path length in metres (sum of distances between consecutive positions).
    pub fn ground_truth_length(&self) -> Option<f64> {
        self.ground_truth.as_ref().map(|g| {
            g.windows(2)
                .map(|w| (w[1].translation - w[0].translation).norm())
                .sum()
        })
    }
}

/// `dataset/sequences/NN` → `dataset/poses/NN.txt`.
fn default_odometry_gt(dir: &Path) -> Option<PathBuf> {
    let name = dir.file_name()?.to_str()?;
    Some(
        dir.parent()?
            .parent()?
            .join("poses")
            .join(format!("{name}.txt")),
    )
}

fn load_gt(path: Option<&Path>, frames: usize) -> Result<Option<Vec<Se3>>> {
    let Some(path) = path else { return Ok(None) };
    let poses = read_kitti_poses(path)?;
    if poses.len() != frames {
        return Err(DatasetError::invalid(
            path,
            format!("{} ground-truth poses but {} frames", poses.len(), frames),
        ));
    }
    Ok(Some(poses))
}

/// Lists `DIR/<digits>.<ext>`, sorted, and checks the numbers are contiguous from 0.
pub fn list_frames(dir: &Path, ext: &str) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| DatasetError::io(dir, e))?;
    let mut frames: Vec<(u64, PathBuf)> = Vec::new();
    for entry in rd {
        let entry = entry.map_err(|e| DatasetError::io(dir, e))?;
        let path = entry.path();
        if path.extension().and_then(|e| e.to_str()) != Some(ext) {
            continue;
        }
        let Some(stem) = path.file_stem().and_then(|s| s.to_str()) else {
            continue;
        };
        if let Ok(n) = stem.parse::<u64>() {
            frames.push((n, path));
        }
    }
    if frames.is_empty() {
        return Err(DatasetError::invalid(
            dir,
            format!("no `NNNNNN.{ext}` frames found"),
        ));
    }
    frames.sort();
    for (i, (n, p)) in frames.iter().enumerate() {
        if *n != i as u64 {
            return Err(DatasetError::invalid(
                dir,
                format!(
                    "frame numbers are not contiguous: expected frame {i}, found {}",
                    p.display()
                ),
            ));
        }
    }
    Ok(frames.into_iter().map(|(_, p)| p).collect())
}

/// The projection matrices of a KITTI `calib.txt`.
#[derive(Debug, Clone)]
pub struct Calib {
    /// P0..P3 (as many as the file has, at least P0).
    pub p: Vec<Matrix3x4<f64>>,
}

/// Reads a KITTI odometry `calib.txt` (`P0: 12 numbers` … ; `Tr:` lines are ignored).
pub fn read_calib(path: &Path) -> Result<Calib> {
    let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
    let mut p: Vec<Option<Matrix3x4<f64>>> = vec![None; 4];
    for (i, line) in text.lines().enumerate() {
        let line_no = i + 1;
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let Some((key, rest)) = line.split_once(':') else {
            return Err(DatasetError::parse(
                path,
                line_no,
                format!("expected `KEY: numbers`, got {line:?}"),
            ));
        };
        let idx = match key.trim() {
            "P0" => 0,
            "P1" => 1,
            "P2" => 2,
            "P3" => 3,
            _ => continue,
        };
        let nums = parse_numbers(path, line_no, rest)?;
        if nums.len() != 12 {
            return Err(DatasetError::parse(
                path,
                line_no,
                format!("{}: expected 12 numbers, got {}", key.trim(), nums.len()),
            ));
        }
        p[idx] = Some(Matrix3x4::from_row_slice(&nums));
    }
    let Some(p0) = p[0] else {
        return Err(DatasetError::invalid(path, "no `P0:` line"));
    };
    let mut out = vec![p0];
    for (k, m) in p.iter().enumerate().skip(1) {
        match m {
            Some(m) => out.push(*m),
            None if k == 1 => break,
            None => break,
        }
    }
    Ok(Calib { p: out })
}

/// Writes a KITTI odometry `calib.txt` for a rectified stereo rig (P0, P1 = the grey pair;
/// P2, P3 repeat them for the colour pair, as the generator has no separate colour cameras).
pub fn write_calib(path: &Path, rig: &StereoRig) -> Result<()> {
    let c = &rig.left;
    let row = |tx: f64| {
        format!(
            "{:e} {:e} {:e} {:e} {:e} {:e} {:e} {:e} {:e} {:e} {:e} {:e}",
            c.fx, 0.0, c.cx, tx, 0.0, c.fy, c.cy, 0.0, 0.0, 0.0, 1.0, 0.0
        )
    };
    let left = row(0.0);
    let right = row(-c.fx * rig.baseline);
    let text = format!("P0: {left}\nP1: {right}\nP2: {left}\nP3: {right}\n");
    std::fs::write(path, text).map_err(|e| DatasetError::io(path, e))
}

fn parse_numbers(path: &Path, line_no: usize, s: &str) -> Result<Vec<f64>> {
    s.split_whitespace()
        .map(|tok| match tok.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(DatasetError::parse(
                path,
                line_no,
                format!("not a finite number: {tok:?}"),
            )),
        })
        .collect()
}

fn read_matrix3(path: &Path) -> Result<[[f64; 3]; 3]> {
    let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
    let nums: Vec<f64> = text
        .lines()
        .enumerate()
        .map(|(i, l)| parse_numbers(path, i + 1, l))
        .collect::<Result<Vec<_>>>()?
        .into_iter()
        .flatten()
        .collect();
    if nums.len() != 9 {
        return Err(DatasetError::invalid(
            path,
            format!("expected a 3x3 matrix (9 numbers), got {}", nums.len()),
        ));
    }
    Ok([
        [nums[0], nums[1], nums[2]],
        [nums[3], nums[4], nums[5]],
        [nums[6], nums[7], nums[8]],
    ])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::trajectory::write_kitti;
    use nalgebra::Vector6;

    fn raw_dir() -> Option<PathBuf> {
        ssp_testdata::shared("kitti/raw_2011_09_26_drive_0001_sync_02")
    }

    /// Builds a small KITTI odometry tree: dataset/sequences/07 + dataset/poses/07.txt.
    pub(crate) fn build_odometry(root: &Path, frames: usize) -> PathBuf {
        let seq = root.join("sequences").join("07");
        std::fs::create_dir_all(seq.join("image_0")).unwrap();
        std::fs::create_dir_all(seq.join("image_1")).unwrap();
        std::fs::create_dir_all(root.join("poses")).unwrap();
        let img =
            image::GrayImage::from_fn(64, 24, |x, y| image::Luma([((x * 7 + y * 3) % 256) as u8]));
        for i in 0..frames {
            img.save(seq.join("image_0").join(format!("{i:06}.png")))
                .unwrap();
            img.save(seq.join("image_1").join(format!("{i:06}.png")))
                .unwrap();
        }
        let rig = StereoRig::new(
            PinholeCamera::new(718.856, 718.856, 607.1928, 185.2157, 64, 24).unwrap(),
            0.5372,
        )
        .unwrap();
        write_calib(&seq.join("calib.txt"), &rig).unwrap();
        let times: String = (0..frames)
            .map(|i| format!("{:e}\n", i as f64 * 0.1))
            .collect();
        std::fs::write(seq.join("times.txt"), times).unwrap();
        let poses: Vec<Se3> = (0..frames)
            .map(|i| {
                let r = Se3::exp(&Vector6::new(0.0, 0.0, 0.0, 0.0, 0.01 * i as f64, 0.0)).rotation;
                Se3::new(r, ssp_geometry::Vec3::new(0.0, 0.0, i as f64))
            })
            .collect();
        write_kitti(root.join("poses").join("07.txt"), &poses).unwrap();
        seq
    }

    #[test]
    fn opens_odometry_layout() {
        let dir = tempfile::tempdir().unwrap();
        let seq = build_odometry(dir.path(), 5);
        let s = KittiSequence::open(&seq, None).unwrap();
        assert_eq!(s.layout, Layout::Odometry);
        assert_eq!(s.len(), 5);
        let rig = s.rig.unwrap();
        assert!((rig.baseline - 0.5372).abs() < 1e-9);
        assert_eq!((s.camera.width, s.camera.height), (64, 24));
        assert!((s.duration() - 0.4).abs() < 1e-12);
        assert!((s.ground_truth_length().unwrap() - 4.0).abs() < 1e-9);
        assert_eq!(s.left_image(3).unwrap().dimensions(), (64, 24));
    }

    #[test]
    fn opens_shared_raw_sequence() {
        let Some(dir) = raw_dir() else { return };
        let s = KittiSequence::open(&dir, None).unwrap();
        assert_eq!(s.layout, Layout::RawMono);
        assert_eq!(s.len(), 108);
        assert_eq!((s.camera.width, s.camera.height), (416, 128));
        assert!((s.camera.fx - 241.6744631239935).abs() < 1e-9);
        let gt = s.ground_truth.as_ref().unwrap();
        assert_eq!(gt.len(), 108);
        assert!(gt[0].translation.norm() < 1e-9);
        // The car drives forward (+z) about 1.44 m per frame at the start.
        assert!((gt[1].translation.z - 1.441061).abs() < 1e-6);
    }

    #[test]
    fn errors_for_broken_sequences() {
        // Mismatched image/time counts.
        let dir = tempfile::tempdir().unwrap();
        let seq = build_odometry(dir.path(), 4);
        std::fs::write(seq.join("times.txt"), "0.0\n0.1\n0.2\n").unwrap();
        let e = KittiSequence::open(&seq, None).unwrap_err().to_string();
        assert!(
            e.contains("times.txt") && e.contains("3 timestamps but 4 images"),
            "{e}"
        );

        // A calib line with 11 numbers.
        let dir = tempfile::tempdir().unwrap();
        let seq = build_odometry(dir.path(), 3);
        std::fs::write(seq.join("calib.txt"), "P0: 1 0 0 0 0 1 0 0 0 0 1\n").unwrap();
        let e = KittiSequence::open(&seq, None).unwrap_err().to_string();
        assert!(
            e.contains("calib.txt:1") && e.contains("expected 12 numbers, got 11"),
            "{e}"
        );

        // A missing image (gap in the numbering).
        let dir = tempfile::tempdir().unwrap();
        let seq = build_odometry(dir.path(), 4);
        std::fs::remove_file(seq.join("image_0/000002.png")).unwrap();
        let e = KittiSequence::open(&seq, None).unwrap_err().to_string();
        assert!(
            e.contains("not contiguous") && e.contains("expected frame 2"),
            "{e}"
        );

        // Right camera with fewer images.
        let dir = tempfile::tempdir().unwrap();
        let seq = build_odometry(dir.path(), 4);
        std::fs::remove_file(seq.join("image_1/000003.png")).unwrap();
        let e = KittiSequence::open(&seq, None).unwrap_err().to_string();
        assert!(e.contains("3 right images but 4 left images"), "{e}");

        // Ground truth with NaN.
        let dir = tempfile::tempdir().unwrap();
        let seq = build_odometry(dir.path(), 3);
        std::fs::write(
            dir.path().join("poses/07.txt"),
            "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 nan 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 0\n",
        )
        .unwrap();
        let e = KittiSequence::open(&seq, None).unwrap_err().to_string();
        assert!(e.contains("07.txt:2"), "{e}");

        // Ground truth with a non-orthonormal rotation.
        std::fs::write(
            dir.path().join("poses/07.txt"),
            "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 0\n2 0 0 0 0 1 0 0 0 0 1 0\n",
        )
        .unwrap();
        let e = KittiSequence::open(&seq, None).unwrap_err().to_string();
        assert!(e.contains("07.txt:3"), "{e}");

        // Ground truth with the wrong number of poses.
        std::fs::write(dir.path().join("poses/07.txt"), "1 0 0 0 0 1 0 0 0 0 1 0\n").unwrap();
        let e = KittiSequence::open(&seq, None).unwrap_err().to_string();
        assert!(e.contains("1 ground-truth poses but 3 frames"), "{e}");

        // An unreadable PNG.
        let dir = tempfile::tempdir().unwrap();
        let seq = build_odometry(dir.path(), 2);
        std::fs::write(seq.join("image_0/000000.png"), b"garbage").unwrap();
        let e = KittiSequence::open(&seq, None).unwrap_err().to_string();
        assert!(e.contains("000000.png"), "{e}");

        // An interrupted synthetic sequence.
        let dir = tempfile::tempdir().unwrap();
        let seq = build_odometry(dir.path(), 2);
        std::fs::write(seq.join(INCOMPLETE_MARKER), "").unwrap();
        let e = KittiSequence::open(&seq, None).unwrap_err().to_string();
        assert!(e.contains("incomplete"), "{e}");
        std::fs::remove_file(seq.join(INCOMPLETE_MARKER)).unwrap();
        let partial = seq.with_file_name("07.partial");
        std::fs::rename(&seq, &partial).unwrap();
        let e = KittiSequence::open(&partial, None).unwrap_err().to_string();
        assert!(e.contains("incomplete"), "{e}");

        // Not a sequence at all.
        let dir = tempfile::tempdir().unwrap();
        let e = KittiSequence::open(dir.path(), None)
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a KITTI sequence"), "{e}");
    }
}
