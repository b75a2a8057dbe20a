//! A stereo frame: left-image keypoints and descriptors, stereo matches, a grid for radius
//! search (ORB-SLAM2's `Frame`).
//!
//! Stereo matching (ORB-SLAM2 `Frame::ComputeStereoMatches`, rectified images): a left keypoint
//! `(u_l, v)` at octave `l` is compared with the right keypoints whose row band
//! `[v_r − 2sˡʳ, v_r + 2sˡʳ]` contains `v`, whose octave differs by at most one and whose column
//! lies in `[u_l − fx, u_l]` (depth ≥ baseline). The best by descriptor distance is kept when
//! below the threshold. With the images at hand it is then refined by the sum of absolute
//! differences (SAD) of brightness-normalised `(2w+1)²` patches (`w` = [`SAD_HALF_WINDOW`]) over
//! integer shifts `−L..L` of the right column (`L` = [`SAD_SEARCH`]), and a parabola through the
//! SAD minimum and its neighbours gives the sub-pixel shift `δ = (c₋ − c₊) / (2(c₋ + c₊ − 2c₀))`
//! (rejected if `|δ| ≥ 1` or the minimum is at the search border). Depth `z = fx·b / (u_l − u_r)`.
//! Matches whose SAD exceeds `1.5 · 1.4 · median` are discarded (ORB-SLAM2's robust cut).
//! Deviation from ORB-SLAM2: the SAD window is taken in the full-resolution image, not at the
//! keypoint's pyramid level.
//!
//! Close points: depth `< th_depth = 35 · b` (ORB-SLAM2's `ThDepth = 35` baselines) are
//! "close" and can be triangulated from one stereo frame.

use crate::descriptor::{DescriptorRef, Descriptors, Keypoint};
use crate::map::{FrameFeatures, MapPointId, ScalePyramid, StereoMatch};
use crate::{Result, SlamError};
use ssp_features::GrayImage;
use ssp_geometry::{Se3, StereoRig, Vec3};

/// Half window of the SAD patch (ORB-SLAM2: w = 5, an 11x11 patch).
pub const SAD_HALF_WINDOW: i64 = 5;
/// Integer search range of the SAD refinement around the descriptor match (ORB-SLAM2: L = 5).
pub const SAD_SEARCH: i64 = 5;
/// ORB-SLAM2 discards stereo matches whose SAD exceeds this multiple of the median
/// (`1.5 · 1.4`, 1.4826 being the MAD-to-σ factor rounded).
pub const SAD_OUTLIER_FACTOR: f32 = 1.5 * 1.4;
/// Row band half height of a right keypoint, in units of its octave scale (ORB-SLAM2: 2).
pub const STEREO_ROW_BAND: f64 = 2.0;
/// ORB-SLAM2's grid over the image for radius search: 64 columns x 48 rows.
pub const GRID_COLS: usize = 64;
/// See [`GRID_COLS`].
pub const GRID_ROWS: usize = 48;

/// A cell grid over the keypoints for window queries.
#[derive(Debug, Clone)]
pub struct Grid {
    cell_w: f64,
    cell_h: f64,
    cells: Vec<Vec<u32>>,
}

impl Grid {
    /// Buckets keypoints of a `width x height` image.
    pub fn new(keypoints: &[Keypoint], width: usize, height: usize) -> Self {
        let cell_w = (width.max(1) as f64) / GRID_COLS as f64;
        let cell_h = (height.max(1) as f64) / GRID_ROWS as f64;
        let mut cells = vec![Vec::new(); GRID_COLS * GRID_ROWS];
        for (i, k) in keypoints.iter().enumerate() {
            let (c, r) = (
                ((f64::from(k.x) / cell_w).floor().max(0.0) as usize).min(GRID_COLS - 1),
                ((f64::from(k.y) / cell_h).floor().max(0.0) as usize).min(GRID_ROWS - 1),
            );
            cells[r * GRID_COLS + c].push(i as u32);
        }
        Self {
            cell_w,
            cell_h,
            cells,
        }
    }

    /// Indices of keypoints with `|x − kx| < r`, `|y − ky| < r` and octave in
    /// `[min_level, max_level]` (ORB-SLAM2's `GetFeaturesInArea`), in increasing index order.
    pub fn features_in_area(
        &self,
        keypoints: &[Keypoint],
        x: f64,
        y: f64,
        r: f64,
        min_level: u32,
        max_level: u32,
    ) -> Vec<usize> {
        let mut out = Vec::new();
        if !(x.is_finite() && y.is_finite() && r >= 0.0) {
            return out;
        }
        let c0 = ((x - r) / self.cell_w).floor().max(0.0) as usize;
        let c1 = (((x + r) / self.cell_w).floor().max(0.0) as usize).min(GRID_COLS - 1);
        let r0 = ((y - r) / self.cell_h).floor().max(0.0) as usize;
        let r1 = (((y + r) / self.cell_h).floor().max(0.0) as usize).min(GRID_ROWS - 1);
        if c0 > c1 || r0 > r1 {
            return out;
        }
        for row in r0..=r1 {
            for col in c0..=c1 {
                for &i in &self.cells[row * GRID_COLS + col] {
                    let k = &keypoints[i as usize];
                    let lvl = u32::from(k.octave);
                    if lvl < min_level || lvl > max_level {
                        continue;
                    }
                    if (f64::from(k.x) - x).abs() < r && (f64::from(k.y) - y).abs() < r {
                        out.push(i as usize);
                    }
                }
            }
        }
        out.sort_unstable();
        out
    }
}

/// A frame being tracked.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Index in the input sequence.
    pub index: usize,
    /// Timestamp (seconds).
    pub timestamp: f64,
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Left keypoints, descriptors and stereo matches.
    pub features: FrameFeatures,
    /// Estimated `T_c_w`, once tracked.
    pub T_c_w: Option<Se3>,
    /// Per keypoint: the map point matched to it.
    pub map_points: Vec<Option<MapPointId>>,
    /// Per keypoint: flagged as outlier by the last pose optimisation.
    pub outliers: Vec<bool>,
    /// Grid index over the keypoints.
    pub grid: Grid,
}

impl Frame {
    /// Builds a frame from the left features and their stereo matches.
    pub fn new(
        index: usize,
        timestamp: f64,
        width: usize,
        height: usize,
        features: FrameFeatures,
    ) -> Result<Self> {
        features.validate()?;
        let n = features.len();
        let grid = Grid::new(&features.keypoints, width, height);
        Ok(Self {
            index,
            timestamp,
            width,
            height,
            features,
            T_c_w: None,
            map_points: vec![None; n],
            outliers: vec![false; n],
            grid,
        })
    }

    /// Number of keypoints.
    pub fn len(&self) -> usize {
        self.features.len()
    }

    /// Whether the frame has no keypoints.
    pub fn is_empty(&self) -> bool {
        self.features.is_empty()
    }

    /// Back-projects keypoint `i` with its stereo depth into the world; `None` without depth or
    /// pose.
    pub fn unproject_stereo(&self, rig: &StereoRig, i: usize) -> Option<Vec3> {
        let s = self.features.stereo.get(i)?.as_ref()?;
        let k = self.features.keypoints.get(i)?;
        let p_c = rig.left.unproject(
            &ssp_geometry::Vec2::new(f64::from(k.x), f64::from(k.y)),
            s.depth,
        );
        Some(self.T_c_w?.inverse().transform_point(&p_c))
    }
}

/// Options of the stereo matcher.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoOptions {
    /// Maximum descriptor distance of a stereo match (ORB-SLAM2: (TH_HIGH + TH_LOW)/2 = 75 for
    /// ORB).
    pub max_descriptor_distance: f32,
}

/// Matches left keypoints to right keypoints along the epipolar row; with the images, the
/// disparity is refined to sub-pixel precision by SAD + parabola (see the module doc).
#[allow(clippy::too_many_arguments)]
pub fn stereo_match(
    left: &[Keypoint],
    left_desc: &Descriptors,
    right: &[Keypoint],
    right_desc: &Descriptors,
    images: Option<(&GrayImage, &GrayImage)>,
    rig: &StereoRig,
    pyramid: &ScalePyramid,
    options: &StereoOptions,
) -> Result<Vec<Option<StereoMatch>>> {
    if left_desc.len() != left.len() || right_desc.len() != right.len() {
        return Err(SlamError::BadInput(format!(
            "stereo matching: {} left keypoints with {} descriptors, {} right with {}",
            left.len(),
            left_desc.len(),
            right.len(),
            right_desc.len()
        )));
    }
    if let Some((l, r)) = images {
        if l.width() != r.width() || l.height() != r.height() {
            return Err(SlamError::BadInput(format!(
                "left image is {}x{} but right image is {}x{}",
                l.width(),
                l.height(),
                r.width(),
                r.height()
            )));
        }
    }
    let height = rig.left.height as usize;
    let mut rows: Vec<Vec<usize>> = vec![Vec::new(); height.max(1)];
    for (i, k) in right.iter().enumerate() {
        let band = STEREO_ROW_BAND * pyramid.scale(u32::from(k.octave));
        let y = f64::from(k.y);
        let lo = (y - band).floor().max(0.0) as usize;
        let hi = ((y + band).ceil().max(0.0) as usize).min(rows.len() - 1);
        for row in rows.iter_mut().take(hi + 1).skip(lo) {
            row.push(i);
        }
    }
    // Depth ≥ baseline ⇔ disparity ≤ fx (ORB-SLAM2: minZ = b, maxD = bf / minZ).
    let max_disparity = rig.left.fx;
    let mut out: Vec<Option<StereoMatch>> = vec![None; left.len()];
    let mut sad: Vec<Option<f32>> = vec![None; left.len()];
    for (i, kl) in left.iter().enumerate() {
        let row = kl.y.round();
        if !(row >= 0.0 && (row as usize) < rows.len()) {
            continue;
        }
        let Some(dl) = left_desc.row(i) else { continue };
        let ul = f64::from(kl.x);
        let mut best: Option<(usize, f32)> = None;
        for &j in &rows[row as usize] {
            let kr = &right[j];
            if (i32::from(kr.octave) - i32::from(kl.octave)).abs() > 1 {
                continue;
            }
            let ur = f64::from(kr.x);
            if ur > ul || ur < ul - max_disparity {
                continue;
            }
            let Some(dr) = right_desc.row(j) else {
                continue;
            };
            let d = dl.distance(&dr).unwrap_or(f32::INFINITY);
            if best.is_none_or(|b| d < b.1) {
                best = Some((j, d));
            }
        }
        let Some((j, d)) = best.filter(|b| b.1 <= options.max_descriptor_distance) else {
            continue;
        };
        let mut ur = f64::from(right[j].x);
        if let Some((li, ri)) = images {
            match refine_sad(li, ri, ul, f64::from(kl.y), ur) {
                Some((u, cost)) => {
                    ur = u;
                    sad[i] = Some(cost);
                }
                None => continue,
            }
        }
        let mut disparity = ul - ur;
        if disparity >= max_disparity {
            continue;
        }
        if disparity <= 0.0 {
            // ORB-SLAM2 clamps a non-positive refined disparity to 0.01 px.
            disparity = MIN_DISPARITY;
            ur = ul - disparity;
        }
        let _ = d;
        out[i] = Some(StereoMatch {
            u_right: ur,
            depth: rig.bf() / disparity,
        });
    }
    if images.is_some() {
        let mut costs: Vec<f32> = sad.iter().flatten().copied().collect();
        if !costs.is_empty() {
            costs.sort_by(f32::total_cmp);
            let th = SAD_OUTLIER_FACTOR * costs[costs.len() / 2];
            for (o, c) in out.iter_mut().zip(&sad) {
                if c.is_some_and(|c| c > th) {
                    *o = None;
                }
            }
        }
    }
    Ok(out)
}

/// Smallest disparity kept after refinement (ORB-SLAM2: 0.01 px).
const MIN_DISPARITY: f64 = 0.01;

/// SAD + parabola refinement of the right column `ur0` for the left pixel `(ul, v)`; returns
/// the refined column and its SAD, or `None` when the window leaves an image or the minimum is
/// at the border of the search range.
fn refine_sad(
    left: &GrayImage,
    right: &GrayImage,
    ul: f64,
    v: f64,
    ur0: f64,
) -> Option<(f64, f32)> {
    let (w, h) = (left.width() as i64, left.height() as i64);
    let (xl, y, xr0) = (ul.round() as i64, v.round() as i64, ur0.round() as i64);
    let wdw = SAD_HALF_WINDOW;
    if y - wdw < 0 || y + wdw >= h || xl - wdw < 0 || xl + wdw >= w {
        return None;
    }
    if xr0 - SAD_SEARCH - wdw < 0 || xr0 + SAD_SEARCH + wdw >= w {
        return None;
    }
    let ld = left.data();
    let rd = right.data();
    let at = |d: &[f32], x: i64, yy: i64| d[(yy * w + x) as usize];
    let cl = at(ld, xl, y);
    let n_shift = (2 * SAD_SEARCH + 1) as usize;
    let mut costs = vec![0.0_f32; n_shift];
    for (s, cost) in costs.iter_mut().enumerate() {
        let xr = xr0 - SAD_SEARCH + s as i64;
        let cr = at(rd, xr, y);
        let mut acc = 0.0;
        for dy in -wdw..=wdw {
            for dx in -wdw..=wdw {
                let a = at(ld, xl + dx, y + dy) - cl;
                let b = at(rd, xr + dx, y + dy) - cr;
                acc += (a - b).abs();
            }
        }
        *cost = acc;
    }
    let (best, &c0) = costs.iter().enumerate().min_by(|a, b| a.1.total_cmp(b.1))?;
    if best == 0 || best == n_shift - 1 {
        return None;
    }
    let (cm, cp) = (f64::from(costs[best - 1]), f64::from(costs[best + 1]));
    let denom = 2.0 * (cm + cp - 2.0 * f64::from(c0));
    let delta = if denom.abs() > f64::EPSILON {
        (cm - cp) / denom
    } else {
        0.0
    };
    if delta.abs() >= 1.0 {
        return None;
    }
    Some(((xr0 - SAD_SEARCH + best as i64) as f64 + delta, c0))
}

/// Borrowed descriptor `i` of a frame.
pub fn descriptor(features: &FrameFeatures, i: usize) -> Option<DescriptorRef<'_>> {
    features.descriptors.row(i)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::optim::synthetic::kitti_rig;

    fn kp(x: f32, y: f32) -> Keypoint {
        Keypoint {
            x,
            y,
            score: 1.0,
            octave: 0,
            class: None,
        }
    }

    /// A smooth texture `I(x, y)` (sum of sinusoids) so that sub-pixel shifts are well defined.
    fn texture(x: f64, y: f64) -> f32 {
        (0.5 + 0.2 * (0.31 * x + 0.17 * y).sin()
            + 0.15 * (0.23 * x - 0.41 * y).cos()
            + 0.1 * (0.07 * x * 1.3 + 0.5 * y).sin()) as f32
    }

    #[test]
    fn sub_pixel_disparity_from_sad_parabola() {
        let rig = kitti_rig();
        let (w, h) = (rig.left.width as usize, rig.left.height as usize);
        let disparity = 23.37;
        let left: Vec<f32> = (0..w * h)
            .map(|i| texture((i % w) as f64, (i / w) as f64))
            .collect();
        let right: Vec<f32> = (0..w * h)
            .map(|i| texture((i % w) as f64 + disparity, (i / w) as f64))
            .collect();
        let li = GrayImage::new(w, h, left).unwrap();
        let ri = GrayImage::new(w, h, right).unwrap();
        let lk = vec![kp(400.0, 100.0), kp(700.0, 200.0)];
        // Right keypoints detected 1 px off the true position.
        let rk = vec![kp(400.0 - 22.0, 100.0), kp(700.0 - 24.0, 200.0)];
        let desc = Descriptors::Float {
            dim: 2,
            data: vec![1.0, 0.0, 0.0, 1.0],
        };
        let pyr = ScalePyramid::new(1.2, 8).unwrap();
        let opts = StereoOptions {
            max_descriptor_distance: 0.5,
        };
        let m = stereo_match(&lk, &desc, &rk, &desc, Some((&li, &ri)), &rig, &pyr, &opts).unwrap();
        for s in &m {
            let s = s.unwrap();
            let d = rig.bf() / s.depth;
            assert!((d - disparity).abs() < 0.15, "disparity {d}");
        }
        // Without images the descriptor match's column is used as is.
        let m = stereo_match(&lk, &desc, &rk, &desc, None, &rig, &pyr, &opts).unwrap();
        assert!((m[0].unwrap().u_right - 378.0).abs() < 1e-9);
    }

    #[test]
    fn matches_stay_on_the_row_and_respect_the_threshold() {
        let rig = kitti_rig();
        let pyr = ScalePyramid::new(1.2, 8).unwrap();
        let lk = vec![kp(500.0, 100.0), kp(500.0, 200.0)];
        // Right keypoint 0 is on row 100 but has the wrong descriptor; 1 is 10 rows off.
        let rk = vec![kp(480.0, 100.0), kp(480.0, 210.0)];
        let ld = Descriptors::Float {
            dim: 2,
            data: vec![1.0, 0.0, 0.0, 1.0],
        };
        let rd = Descriptors::Float {
            dim: 2,
            data: vec![0.0, 1.0, 0.0, 1.0],
        };
        let opts = StereoOptions {
            max_descriptor_distance: 0.5,
        };
        let m = stereo_match(&lk, &ld, &rk, &rd, None, &rig, &pyr, &opts).unwrap();
        assert_eq!(m, vec![None, None]);
    }

    #[test]
    fn images_of_different_sizes_are_rejected() {
        let rig = kitti_rig();
        let pyr = ScalePyramid::new(1.2, 8).unwrap();
        let a = GrayImage::new(4, 4, vec![0.0; 16]).unwrap();
        let b = GrayImage::new(5, 4, vec![0.0; 20]).unwrap();
        let d = Descriptors::Float {
            dim: 1,
            data: vec![],
        };
        let opts = StereoOptions {
            max_descriptor_distance: 0.5,
        };
        let e = stereo_match(&[], &d, &[], &d, Some((&a, &b)), &rig, &pyr, &opts).unwrap_err();
        assert!(
            e.to_string().contains("4x4") && e.to_string().contains("5x4"),
            "{e}"
        );
    }

    #[test]
    fn grid_window_query() {
        let kps: Vec<Keypoint> = (0..100)
            .map(|i| kp((i * 12) as f32, (i * 3) as f32))
            .collect();
        let g = Grid::new(&kps, 1241, 376);
        let got = g.features_in_area(&kps, 600.0, 150.0, 20.0, 0, 7);
        let want: Vec<usize> = (0..100)
            .filter(|&i| {
                ((i * 12) as f64 - 600.0).abs() < 20.0 && ((i * 3) as f64 - 150.0).abs() < 20.0
            })
            .collect();
        assert_eq!(got, want);
        assert!(!got.is_empty());
    }
}
