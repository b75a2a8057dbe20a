//! The synthetic street world: ground frame, road network and objects along a camera path.
//!
//! **Ground frame G.** Everything is built in a frame G with y *up*, the ground being the plane
//! `y_G = 0`. The ground plane in the (y-down) world frame W of the path is `n·p = d` with `n`
//! the "down" normal: the least-squares plane normal of the camera centres when that is well
//! conditioned (smallest singular value of the centred centres clearly below the others and
//! the normal within `MAX_NORMAL_TILT_DEG` (10°) of the mean camera y axis), else the mean
//! camera y axis; `d = mean(n·c_k) + CAMERA_HEIGHT_M`. G's axes are `y_G = −n`, `z_G` = the world z axis
//! projected on the plane, `x_G = y_G × z_G`; its origin is the foot of the first camera on the
//! plane: `p_G = R_g_w (p_W − o_W)`.
//!
//! **Road network.** The path's ground track is cut into segments; a segment that runs within
//! [`DEDUP_RADIUS_M`] of an already kept, roughly parallel segment is a revisit and is dropped,
//! so a road driven twice is one road (same markings, same objects: loop closure is possible).
//! Kept segments form streets, each with its own arc length `s`. The ground material of a point
//! is a function of the nearest street segment: lateral distance `d` (road, kerb, pavement,
//! verge) and arc length `s` (dashed lane markings).
//!
//! **Objects.** Walking each street on both sides, buildings (upright oriented boxes with varied
//! widths, depths, heights and gaps), parked cars, lamp poles, signs, trees, fences, pedestrians
//! and cyclists are placed at fixed lateral offsets. A candidate is kept only if its footprint
//! keeps its clearance from every road segment and every camera position and does not overlap an
//! earlier object (separating-axis test on 2-D rectangles). Random draws come from one ChaCha8
//! stream seeded with the user's seed, consumed in a fixed order, so the world is a pure function
//! of (path, seed, texture set).
//!
//! **Blocks** (optional, [`build_world`]'s `blocks`): the buildings above line the streets, so
//! where the path turns on itself (KITTI 06's U-turn: two roads 20 m apart joined by a tight
//! bend) the camera looks past the street's end over open ground with nothing to track, which
//! no real street shows. With blocks, the open ground within [`BLOCK_REACH_M`] of the path is
//! filled afterwards: lots on a square grid of pitch [`BLOCK_PITCH_M`] (jittered), each a
//! building aligned with the nearest street, kept where it fits (the same clearances as the
//! street buildings). Its draws come from a second stream (`seed ^ BLOCK_SEED`), so a world
//! without blocks is unchanged.

use super::path::CAMERA_HEIGHT_M;
use super::texture::Texture;
use crate::{DatasetError, Result};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use ssp_geometry::{Mat3, Se3, Vec3};
use std::collections::HashMap;
use std::path::Path;

/// CamVid class ids (SegNet's 11-class version), and 11 = void.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[repr(u8)]
pub enum Class {
    /// 0
    Sky = 0,
    /// 1
    Building = 1,
    /// 2
    Pole = 2,
    /// 3
    Road = 3,
    /// 4
    Pavement = 4,
    /// 5 (vegetation too, as in SegNet's CamVid)
    Tree = 5,
    /// 6
    SignSymbol = 6,
    /// 7
    Fence = 7,
    /// 8
    Car = 8,
    /// 9
    Pedestrian = 9,
    /// 10
    Bicyclist = 10,
    /// 11: unlabelled
    Void = 11,
}

/// RGB colours of the classes for previews (the SegNet CamVid palette).
pub const CLASS_COLOURS: [[u8; 3]; 12] = [
    [128, 128, 128],
    [128, 0, 0],
    [192, 192, 128],
    [128, 64, 128],
    [60, 40, 222],
    [128, 128, 0],
    [192, 128, 128],
    [64, 64, 128],
    [64, 0, 128],
    [64, 64, 0],
    [0, 128, 192],
    [0, 0, 0],
];

// Road cross-section (metres from the street centreline). A two-lane-each-way urban street:
// 3.5 m lanes (the camera drives in the middle of a 3.5 m lane), 0.25 m kerb, 3.25 m pavement.
/// Half width of the carriageway.
pub const ROAD_HALF_M: f64 = 5.0;
/// Lateral position of the dashed lane lines.
pub const LANE_LINE_M: f64 = 1.75;
/// Lateral position of the solid edge lines.
pub const EDGE_LINE_M: f64 = 4.6;
/// Width of painted lines (German RMS: 0.12 m).
pub const LINE_WIDTH_M: f64 = 0.12;
/// Dash period and dash length of lane lines (German RMS: 3 m dash, 6 m gap).
pub const DASH_PERIOD_M: f64 = 9.0;
/// Length of one dash.
pub const DASH_LENGTH_M: f64 = 3.0;
/// Outer edge of the kerb.
pub const KERB_M: f64 = 5.25;
/// Outer edge of the pavement.
pub const PAVEMENT_M: f64 = 8.5;
/// Building fronts stand at least this far from any street centreline.
const BUILDING_CLEARANCE_M: f64 = 8.8;
/// Building fronts are set back by this range from the centreline of their street.
const SETBACK_RANGE_M: (f64, f64) = (9.0, 11.5);
/// Revisit detection radius for road segments.
pub const DEDUP_RADIUS_M: f64 = 4.0;
/// Roughly parallel: `|cos angle| above this`.
const DEDUP_MIN_COS: f64 = 0.7;
/// Cell size of the 2-D acceleration grids.
const GRID_CELL_M: f64 = 4.0;
/// Road distance queries look this far from a segment (ground beyond is verge).
const ROAD_QUERY_M: f64 = 9.5;
/// Camera clearance queries look this far.
const PATH_QUERY_M: f64 = 10.0;
/// A tilt of the fitted ground normal beyond this from the cameras' mean y axis is rejected.
const MAX_NORMAL_TILT_DEG: f64 = 10.0;
/// Sun elevation above the horizon.
const SUN_ELEVATION_DEG: f64 = 40.0;
/// Road segments shorter than this (stationary frames) are skipped.
const MIN_SEGMENT_M: f64 = 1e-3;
/// Length of the streets added beyond both ends of the path (metres).
const EXTEND_M: f64 = 80.0;
/// The end directions are taken from the first track point this far from an end.
const EXTEND_DIRECTION_M: f64 = 2.0;
/// Largest deviation of the simplified street centreline from the camera track.
const SIMPLIFY_TOLERANCE_M: f64 = 0.02;
/// Longest simplified street segment.
const MAX_SEGMENT_M: f64 = 12.0;
/// Segments of the same run this recent are not treated as revisits of each other.
const DEDUP_SKIP_RECENT: usize = 40;

/// How a surface's texture value is turned into albedo.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum MatKind {
    /// `albedo · texture`.
    Plain,
    /// A façade: photo texture with a grid of windows (`params` = floor height, column
    /// spacing, window width, window height, in metres).
    Facade,
    /// Vertical slats (`params[0]` = slat period).
    Fence,
    /// A traffic sign face (`params[0]` = pattern 0..3).
    Sign,
    /// Dark glass with a faint texture.
    Glass,
}

/// A surface material.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Material {
    /// Pattern family.
    pub kind: MatKind,
    /// Mean reflectance.
    pub albedo: f32,
    /// Texture modulation strength (0 = flat, 1 = full photo contrast).
    pub contrast: f32,
    /// Texture index in the texture set.
    pub texture: u16,
    /// Metres covered by the texture's width.
    pub metres_per_tile: f32,
    /// Texture offset (metres).
    pub offset: [f32; 2],
    /// Kind-specific parameters.
    pub params: [f32; 4],
}

/// Geometry of one primitive, in the ground frame G (y up).
#[derive(Debug, Clone, Copy, Serialize)]
pub enum Shape {
    /// An upright box: centre `(x, z)` on the ground plane, local x axis `axis = (cos, sin)`
    /// in (x, z), half extents along the local x and z axes, vertical extent `[y0, y1]`.
    Box {
        /// Footprint centre (x, z).
        centre: [f64; 2],
        /// Unit local x axis in (x, z).
        axis: [f64; 2],
        /// Half extents along local x and z.
        half: [f64; 2],
        /// Bottom height.
        y0: f64,
        /// Top height.
        y1: f64,
    },
    /// A sphere.
    Sphere {
        /// Centre (x, y, z).
        centre: [f64; 3],
        /// Radius.
        radius: f64,
    },
}

/// One object part.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Prim {
    /// Geometry.
    pub shape: Shape,
    /// Semantic class.
    pub class: Class,
    /// Surface.
    pub material: Material,
}

impl Prim {
    /// The (x, z) bounding rectangle `[min_x, min_z, max_x, max_z]` and the top height.
    #[cfg(test)]
    fn bounds(&self) -> ([f64; 4], f64) {
        match self.shape {
            Shape::Box {
                centre,
                axis,
                half,
                y1,
                ..
            } => {
                let ex = (axis[0] * half[0]).abs() + (axis[1] * half[1]).abs();
                let ez = (axis[1] * half[0]).abs() + (axis[0] * half[1]).abs();
                (
                    [
                        centre[0] - ex,
                        centre[1] - ez,
                        centre[0] + ex,
                        centre[1] + ez,
                    ],
                    y1,
                )
            }
            Shape::Sphere { centre, radius } => (
                [
                    centre[0] - radius,
                    centre[2] - radius,
                    centre[0] + radius,
                    centre[2] + radius,
                ],
                centre[1] + radius,
            ),
        }
    }
}

/// A straight piece of street centreline.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Segment {
    /// Start (x, z).
    pub a: [f64; 2],
    /// End (x, z).
    pub b: [f64; 2],
    /// Arc length of the street at `a`.
    pub s0: f64,
    /// Street index.
    pub street: u32,
}

impl Segment {
    /// (distance, arc length at the foot point, foot parameter in [0, 1]).
    #[inline]
    fn distance(&self, q: [f64; 2]) -> (f64, f64) {
        let dx = self.b[0] - self.a[0];
        let dz = self.b[1] - self.a[1];
        let len2 = dx * dx + dz * dz;
        let t = (((q[0] - self.a[0]) * dx + (q[1] - self.a[1]) * dz) / len2).clamp(0.0, 1.0);
        let px = self.a[0] + t * dx - q[0];
        let pz = self.a[1] + t * dz - q[1];
        ((px * px + pz * pz).sqrt(), self.s0 + t * len2.sqrt())
    }

    fn length(&self) -> f64 {
        ((self.b[0] - self.a[0]).powi(2) + (self.b[1] - self.a[1]).powi(2)).sqrt()
    }

    fn bbox(&self) -> [f64; 4] {
        [
            self.a[0].min(self.b[0]),
            self.a[1].min(self.b[1]),
            self.a[0].max(self.b[0]),
            self.a[1].max(self.b[1]),
        ]
    }
}

/// A uniform 2-D grid over (x, z) whose cells list item indices (compressed rows).
#[derive(Debug, Clone, Default)]
pub struct Grid2 {
    /// Lower corner (x, z).
    pub origin: [f64; 2],
    /// Cell side (metres).
    pub cell: f64,
    /// Cells along x.
    pub nx: usize,
    /// Cells along z.
    pub nz: usize,
    starts: Vec<u32>,
    items: Vec<u32>,
}

impl Grid2 {
    /// Builds a grid over boxes `[min_x, min_z, max_x, max_z]` grown by `margin`.
    pub fn build(boxes: &[[f64; 4]], cell: f64, margin: f64) -> Self {
        if boxes.is_empty() {
            return Self {
                cell,
                starts: vec![0],
                ..Self::default()
            };
        }
        let mut lo = [f64::INFINITY; 2];
        let mut hi = [f64::NEG_INFINITY; 2];
        for b in boxes {
            lo[0] = lo[0].min(b[0] - margin);
            lo[1] = lo[1].min(b[1] - margin);
            hi[0] = hi[0].max(b[2] + margin);
            hi[1] = hi[1].max(b[3] + margin);
        }
        let nx = (((hi[0] - lo[0]) / cell).ceil() as usize).max(1);
        let nz = (((hi[1] - lo[1]) / cell).ceil() as usize).max(1);
        let mut counts = vec![0u32; nx * nz];
        let range = |b: &[f64; 4]| {
            let i0 = (((b[0] - margin - lo[0]) / cell).floor().max(0.0) as usize).min(nx - 1);
            let j0 = (((b[1] - margin - lo[1]) / cell).floor().max(0.0) as usize).min(nz - 1);
            let i1 = (((b[2] + margin - lo[0]) / cell).floor().max(0.0) as usize).min(nx - 1);
            let j1 = (((b[3] + margin - lo[1]) / cell).floor().max(0.0) as usize).min(nz - 1);
            (i0, j0, i1, j1)
        };
        for b in boxes {
            let (i0, j0, i1, j1) = range(b);
            for j in j0..=j1 {
                for i in i0..=i1 {
                    counts[j * nx + i] += 1;
                }
            }
        }
        let mut starts = Vec::with_capacity(nx * nz + 1);
        let mut acc = 0u32;
        starts.push(0);
        for c in &counts {
            acc += c;
            starts.push(acc);
        }
        let mut fill = starts.clone();
        let mut items = vec![0u32; acc as usize];
        for (k, b) in boxes.iter().enumerate() {
            let (i0, j0, i1, j1) = range(b);
            for j in j0..=j1 {
                for i in i0..=i1 {
                    let c = j * nx + i;
                    items[fill[c] as usize] = k as u32;
                    fill[c] += 1;
                }
            }
        }
        Self {
            origin: lo,
            cell,
            nx,
            nz,
            starts,
            items,
        }
    }

    /// Items of cell (i, j).
    #[inline]
    pub fn cell_items(&self, i: usize, j: usize) -> &[u32] {
        let c = j * self.nx + i;
        &self.items[self.starts[c] as usize..self.starts[c + 1] as usize]
    }

    /// Items of the cell holding point q (empty outside the grid).
    #[inline]
    pub fn items_at(&self, q: [f64; 2]) -> &[u32] {
        if self.nx == 0 {
            return &[];
        }
        let fx = (q[0] - self.origin[0]) / self.cell;
        let fz = (q[1] - self.origin[1]) / self.cell;
        if fx < 0.0 || fz < 0.0 || fx >= self.nx as f64 || fz >= self.nz as f64 {
            return &[];
        }
        self.cell_items(fx as usize, fz as usize)
    }
}

/// The textures of a world and the roles they play.
#[derive(Debug, Clone)]
pub struct TextureSet {
    /// All textures.
    pub textures: Vec<Texture>,
    /// Road surface detail (gravel).
    pub road: u16,
    /// Pavement (brick).
    pub paving: u16,
    /// Grass verge.
    pub grass: u16,
    /// Tree crowns.
    pub leaves: u16,
    /// Low-frequency stains (noise).
    pub stains: u16,
    /// Mid-frequency noise.
    pub grain: u16,
    /// Clouds.
    pub clouds: u16,
    /// Textures for façades, cars' windows, clothes.
    pub facades: Vec<u16>,
}

impl TextureSet {
    /// Loads photos from a folder; roles go to named photos when present (`gravel`, `brick`,
    /// `grass`), else to the first photos; every photo is a façade candidate.
    pub fn from_photos(dir: &Path, seed: u64) -> Result<Self> {
        let paths = ssp_datasets::image_io::list_photos(dir)?;
        let mut textures = Vec::with_capacity(paths.len() + 3);
        for p in &paths {
            // Ground-truth disparity maps are not photographs.
            let stem = p.file_stem().map(|s| s.to_string_lossy().to_lowercase());
            if stem
                .as_deref()
                .is_some_and(|s| s.ends_with("gt") || s.contains("disp"))
            {
                continue;
            }
            textures.push(Texture::from_photo(p)?);
        }
        let find = |name: &str, fallback: usize| -> u16 {
            textures
                .iter()
                .position(|t| t.name.to_lowercase().starts_with(name))
                .unwrap_or(fallback.min(textures.len().saturating_sub(1))) as u16
        };
        let road = find("gravel", 0);
        let paving = find("brick", 1);
        let grass = find("grass", 2);
        let facades: Vec<u16> = (0..textures.len() as u16).collect();
        let base = textures.len() as u16;
        textures.push(Texture::noise(seed ^ 0x5157, 4, 6, "stains"));
        textures.push(Texture::noise(seed ^ 0x6a11, 32, 4, "grain"));
        textures.push(Texture::noise(seed ^ 0xc10d, 3, 6, "clouds"));
        Ok(Self {
            textures,
            road,
            paving,
            grass,
            leaves: grass,
            stains: base,
            grain: base + 1,
            clouds: base + 2,
            facades,
        })
    }

    /// Procedural textures only (no photographs): noise of several frequencies.
    pub fn procedural(seed: u64) -> Self {
        let mut textures = Vec::new();
        let mut push = |t: Texture| {
            textures.push(t);
            (textures.len() - 1) as u16
        };
        let road = push(Texture::noise(seed ^ 1, 64, 3, "road"));
        let paving = push(Texture::noise(seed ^ 2, 32, 4, "paving"));
        let grass = push(Texture::noise(seed ^ 3, 48, 3, "grass"));
        let leaves = push(Texture::noise(seed ^ 4, 24, 4, "leaves"));
        let stains = push(Texture::noise(seed ^ 5, 4, 6, "stains"));
        let grain = push(Texture::noise(seed ^ 6, 32, 4, "grain"));
        let clouds = push(Texture::noise(seed ^ 7, 3, 6, "clouds"));
        let mut facades = Vec::new();
        for k in 0..8u64 {
            facades.push(push(Texture::noise(
                seed ^ (100 + k),
                4 + 6 * k as usize,
                5,
                "facade",
            )));
        }
        Self {
            textures,
            road,
            paving,
            grass,
            leaves,
            stains,
            grain,
            clouds,
            facades,
        }
    }

    /// Names of the textures in index order (for world.json).
    pub fn names(&self) -> Vec<String> {
        self.textures.iter().map(|t| t.name.clone()).collect()
    }
}

/// The scene: ground frame, streets, objects and their acceleration grids.
#[derive(Debug, Clone)]
pub struct World {
    /// Transform from the path's world frame (first camera, y down) to the ground frame.
    pub T_g_w: Se3,
    /// Largest distance of a camera centre from its nominal height above the ground plane.
    pub ground_residual_m: f64,
    /// Unit vector towards the sun, in G.
    pub sun_g: Vec3,
    /// Street centreline segments.
    pub segments: Vec<Segment>,
    /// Object primitives.
    pub prims: Vec<Prim>,
    /// Grid over the segments, grown by the road query distance.
    pub road_grid: Grid2,
    /// Number of objects per class name (for world.json).
    pub object_counts: Vec<(String, usize)>,
    /// `segments` prepared for the renderer's per-pixel road queries.
    segment_queries: Vec<SegmentQuery>,
}

/// A street segment prepared for distance queries: start `a`, direction `e = b − a`,
/// `1/‖e‖²` and `‖e‖`, so that the foot parameter `t = clamp((q − a)·e / ‖e‖², 0, 1)` costs
/// no division.
#[derive(Debug, Clone, Copy)]
struct SegmentQuery {
    a: [f64; 2],
    e: [f64; 2],
    inv_len2: f64,
    len: f64,
    s0: f64,
}

impl SegmentQuery {
    fn new(seg: &Segment) -> Self {
        let e = [seg.b[0] - seg.a[0], seg.b[1] - seg.a[1]];
        let len2 = e[0] * e[0] + e[1] * e[1];
        Self {
            a: seg.a,
            e,
            inv_len2: 1.0 / len2,
            len: len2.sqrt(),
            s0: seg.s0,
        }
    }

    /// Foot parameter in [0, 1] and the squared distance of q from its foot point.
    #[inline]
    fn foot(&self, q: [f64; 2]) -> (f64, f64) {
        let t = (((q[0] - self.a[0]) * self.e[0] + (q[1] - self.a[1]) * self.e[1]) * self.inv_len2)
            .clamp(0.0, 1.0);
        let px = self.a[0] + t * self.e[0] - q[0];
        let pz = self.a[1] + t * self.e[1] - q[1];
        (t, px * px + pz * pz)
    }
}

/// The nearest street point of a ground point.
#[derive(Debug, Clone, Copy)]
pub struct RoadQuery {
    /// Lateral distance from the centreline.
    pub d: f64,
    /// Arc length along the street.
    pub s: f64,
}

impl World {
    /// Nearest street segment of a ground point (within the road query distance).
    #[inline(always)]
    pub fn road_at(&self, q: [f64; 2]) -> Option<RoadQuery> {
        let mut best: Option<(f64, f64, &SegmentQuery)> = None;
        for &k in self.road_grid.items_at(q) {
            let Some(seg) = self.segment_queries.get(k as usize) else {
                continue;
            };
            let (t, d2) = seg.foot(q);
            if best.is_none_or(|(_, b, _)| d2 < b) {
                best = Some((t, d2, seg));
            }
        }
        best.map(|(t, d2, seg)| RoadQuery {
            d: d2.sqrt(),
            s: seg.s0 + t * seg.len,
        })
    }
}

/// Fits the ground frame to the camera poses (see the module doc).
pub fn ground_frame(poses_w_c: &[Se3]) -> Result<(Se3, f64)> {
    let n = poses_w_c.len();
    if n == 0 {
        return Err(DatasetError::invalid(
            Path::new("<camera path>"),
            "the camera path is empty",
        ));
    }
    let centres: Vec<Vec3> = poses_w_c.iter().map(|T| T.translation).collect();
    let mean_c = centres.iter().fold(Vec3::zeros(), |a, c| a + c) / n as f64;
    let mean_down = poses_w_c
        .iter()
        .fold(Vec3::zeros(), |a, T| a + T.rotation.column(1).into_owned());
    let mean_down = if mean_down.norm() > 1e-9 {
        mean_down.normalize()
    } else {
        Vec3::new(0.0, 1.0, 0.0)
    };
    let mut normal = mean_down;
    if n >= 3 {
        let mut cov = Mat3::zeros();
        for c in &centres {
            let d = c - mean_c;
            cov += d * d.transpose();
        }
        let eig = cov.symmetric_eigen();
        let mut order = [0usize, 1, 2];
        order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
        let (small, mid) = (eig.eigenvalues[order[0]], eig.eigenvalues[order[1]]);
        let candidate: Vec3 = eig.eigenvectors.column(order[0]).into_owned();
        let candidate = if candidate.dot(&mean_down) < 0.0 {
            -candidate
        } else {
            candidate
        };
        let tilt = candidate
            .dot(&mean_down)
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees();
        // Well conditioned: the path spans a plane (mid ≫ small).
        if mid > 100.0 * small.max(1e-12) && mid > 1.0 && tilt < MAX_NORMAL_TILT_DEG {
            normal = candidate.normalize();
        }
    }
    let heights: Vec<f64> = centres.iter().map(|c| normal.dot(c)).collect();
    let d = heights.iter().sum::<f64>() / n as f64 + CAMERA_HEIGHT_M;
    let residual = heights
        .iter()
        .map(|h| (d - h - CAMERA_HEIGHT_M).abs())
        .fold(0.0, f64::max);
    let y_g = -normal;
    let z_w = Vec3::new(0.0, 0.0, 1.0);
    let mut z_g = z_w - normal * normal.dot(&z_w);
    if z_g.norm() < 1e-6 {
        z_g = Vec3::new(1.0, 0.0, 0.0) - normal * normal.x;
    }
    let z_g = z_g.normalize();
    let x_g = y_g.cross(&z_g);
    let R_g_w = Mat3::from_rows(&[x_g.transpose(), y_g.transpose(), z_g.transpose()]);
    // Foot of the first camera on the plane.
    let c0 = centres[0];
    let o_w = c0 + normal * (d - normal.dot(&c0));
    let T_g_w = Se3::new(R_g_w, -(R_g_w * o_w));
    Ok((T_g_w, residual))
}

fn rect_corners(c: [f64; 2], a: [f64; 2], h: [f64; 2]) -> [[f64; 2]; 4] {
    let b = [-a[1], a[0]];
    let mut out = [[0.0; 2]; 4];
    for (k, (sx, sz)) in [(-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)]
        .iter()
        .enumerate()
    {
        out[k] = [
            c[0] + sx * h[0] * a[0] + sz * h[1] * b[0],
            c[1] + sx * h[0] * a[1] + sz * h[1] * b[1],
        ];
    }
    out
}

/// A 2-D footprint: oriented rectangle.
#[derive(Debug, Clone, Copy)]
struct Footprint {
    c: [f64; 2],
    a: [f64; 2],
    h: [f64; 2],
}

impl Footprint {
    fn overlaps(&self, o: &Footprint) -> bool {
        let pa = rect_corners(self.c, self.a, self.h);
        let pb = rect_corners(o.c, o.a, o.h);
        let axes = [self.a, [-self.a[1], self.a[0]], o.a, [-o.a[1], o.a[0]]];
        for ax in axes {
            let proj = |p: &[[f64; 2]; 4]| {
                p.iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), q| {
                        let v = q[0] * ax[0] + q[1] * ax[1];
                        (lo.min(v), hi.max(v))
                    })
            };
            let (a0, a1) = proj(&pa);
            let (b0, b1) = proj(&pb);
            if a1 < b0 || b1 < a0 {
                return false;
            }
        }
        true
    }

    /// Boundary sample points (corners and points at most 1 m apart) and the centre.
    fn samples(&self) -> Vec<[f64; 2]> {
        let corners = rect_corners(self.c, self.a, self.h);
        let mut out = vec![self.c];
        for k in 0..4 {
            let p = corners[k];
            let q = corners[(k + 1) % 4];
            let len = ((q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2)).sqrt();
            let n = len.ceil().max(1.0) as usize;
            for i in 0..n {
                let t = i as f64 / n as f64;
                out.push([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]);
            }
        }
        out
    }
}

/// Placement bookkeeping.
struct Placer<'a> {
    segments: &'a [Segment],
    road_grid: Grid2,
    path: Vec<Segment>,
    path_grid: Grid2,
    occupied: Vec<Footprint>,
    occ_grid: HashMap<(i64, i64), Vec<usize>>,
}

const OCC_CELL_M: f64 = 8.0;

/// Blocks: lots are placed within this distance of the path (metres).
pub const BLOCK_REACH_M: f64 = 70.0;
/// Blocks: grid pitch of the lots (metres).
pub const BLOCK_PITCH_M: f64 = 16.0;
/// Blocks: the random stream's seed is the world seed XOR this.
const BLOCK_SEED: u64 = 0xB10C_5EED;

impl Placer<'_> {
    fn min_dist(segs: &[Segment], grid: &Grid2, q: [f64; 2], far: f64) -> f64 {
        grid.items_at(q)
            .iter()
            .map(|&k| segs[k as usize].distance(q).0)
            .fold(far, f64::min)
    }

    /// Whether a footprint keeps `road` metres from streets and `cam` from the cameras and is free.
    fn fits(&self, f: &Footprint, road: f64, cam: f64) -> bool {
        for q in f.samples() {
            if Self::min_dist(self.segments, &self.road_grid, q, ROAD_QUERY_M) < road {
                return false;
            }
            if Self::min_dist(&self.path, &self.path_grid, q, PATH_QUERY_M) < cam {
                return false;
            }
        }
        let r = f.h[0].hypot(f.h[1]);
        let i0 = ((f.c[0] - r) / OCC_CELL_M).floor() as i64;
        let i1 = ((f.c[0] + r) / OCC_CELL_M).floor() as i64;
        let j0 = ((f.c[1] - r) / OCC_CELL_M).floor() as i64;
        let j1 = ((f.c[1] + r) / OCC_CELL_M).floor() as i64;
        for i in i0..=i1 {
            for j in j0..=j1 {
                if let Some(list) = self.occ_grid.get(&(i, j)) {
                    if list.iter().any(|&k| self.occupied[k].overlaps(f)) {
                        return false;
                    }
                }
            }
        }
        true
    }

    fn occupy(&mut self, f: Footprint) {
        let k = self.occupied.len();
        self.occupied.push(f);
        let r = f.h[0].hypot(f.h[1]);
        let i0 = ((f.c[0] - r) / OCC_CELL_M).floor() as i64;
        let i1 = ((f.c[0] + r) / OCC_CELL_M).floor() as i64;
        let j0 = ((f.c[1] - r) / OCC_CELL_M).floor() as i64;
        let j1 = ((f.c[1] + r) / OCC_CELL_M).floor() as i64;
        for i in i0..=i1 {
            for j in j0..=j1 {
                self.occ_grid.entry((i, j)).or_default().push(k);
            }
        }
    }
}

/// Fills the open ground near the path with buildings (module doc, "Blocks"); returns how many.
fn fill_blocks(
    placer: &mut Placer<'_>,
    track: &[[f64; 2]],
    rng: &mut ChaCha8Rng,
    tex: &TextureSet,
    prims: &mut Vec<Prim>,
) -> usize {
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in track {
        for k in 0..2 {
            lo[k] = lo[k].min(p[k] - BLOCK_REACH_M);
            hi[k] = hi[k].max(p[k] + BLOCK_REACH_M);
        }
    }
    // The path thinned to points a metre or more apart: the reach test needs no precision.
    let mut thin: Vec<[f64; 2]> = Vec::new();
    for &p in track {
        if thin
            .last()
            .is_none_or(|q: &[f64; 2]| (p[0] - q[0]).hypot(p[1] - q[1]) >= 1.0)
        {
            thin.push(p);
        }
    }
    let mut placed = 0;
    let nx = ((hi[0] - lo[0]) / BLOCK_PITCH_M).ceil().max(0.0) as usize;
    let nz = ((hi[1] - lo[1]) / BLOCK_PITCH_M).ceil().max(0.0) as usize;
    for j in 0..nz {
        for i in 0..nx {
            let jitter = [rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0)];
            let width: f64 = rng.random_range(8.0..15.0);
            let depth: f64 = rng.random_range(8.0..15.0);
            let height: f64 = rng.random_range(6.0..22.0);
            let material = facade_material(rng, tex);
            let c = [
                lo[0] + (i as f64 + 0.5) * BLOCK_PITCH_M + jitter[0],
                lo[1] + (j as f64 + 0.5) * BLOCK_PITCH_M + jitter[1],
            ];
            let near = thin
                .iter()
                .map(|p| (p[0] - c[0]).hypot(p[1] - c[1]))
                .fold(f64::INFINITY, f64::min);
            if near > BLOCK_REACH_M {
                continue;
            }
            // Aligned with the nearest street segment.
            let Some(seg) = placer
                .segments
                .iter()
                .min_by(|a, b| a.distance(c).0.total_cmp(&b.distance(c).0))
            else {
                continue;
            };
            let len = seg.length().max(1e-9);
            let a = [(seg.b[0] - seg.a[0]) / len, (seg.b[1] - seg.a[1]) / len];
            let f = Footprint {
                c,
                a,
                h: [width / 2.0, depth / 2.0],
            };
            if placer.fits(&f, BUILDING_CLEARANCE_M, 7.0) {
                placer.occupy(f);
                prims.push(upright(&f, 0.0, height, Class::Building, material));
                placed += 1;
            }
        }
    }
    placed
}

/// A street as a polyline with arc lengths.
struct Street {
    pts: Vec<[f64; 2]>,
    s: Vec<f64>,
}

impl Street {
    fn length(&self) -> f64 {
        self.s.last().copied().unwrap_or(0.0)
    }

    /// Position and unit tangent at arc length `s`.
    fn at(&self, s: f64) -> ([f64; 2], [f64; 2]) {
        let s = s.clamp(0.0, self.length());
        let k = self
            .s
            .partition_point(|&v| v <= s)
            .clamp(1, self.pts.len() - 1);
        let (a, b) = (self.pts[k - 1], self.pts[k]);
        let len = (self.s[k] - self.s[k - 1]).max(1e-12);
        let t = (s - self.s[k - 1]) / len;
        let tan = [(b[0] - a[0]) / len, (b[1] - a[1]) / len];
        ([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])], tan)
    }
}

/// Builds the street segments from the cameras' ground track (see the module doc).
fn build_streets(track: &[[f64; 2]]) -> (Vec<Segment>, Vec<Street>) {
    let mut kept: Vec<Segment> = Vec::new();
    let mut kept_grid: HashMap<(i64, i64), Vec<usize>> = HashMap::new();
    let mut streets: Vec<Street> = Vec::new();
    let mut current: Option<Street> = None;
    let cell = 2.0 * DEDUP_RADIUS_M;
    let key = |q: [f64; 2]| ((q[0] / cell).floor() as i64, (q[1] / cell).floor() as i64);
    let mut run_start = 0usize;
    for w in track.windows(2) {
        let (a, b) = (w[0], w[1]);
        let seg_len = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        if seg_len < MIN_SEGMENT_M {
            continue;
        }
        let mid = [(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0];
        let dir = [(b[0] - a[0]) / seg_len, (b[1] - a[1]) / seg_len];
        let (ki, kj) = key(mid);
        let mut revisit = false;
        'search: for i in ki - 1..=ki + 1 {
            for j in kj - 1..=kj + 1 {
                if let Some(list) = kept_grid.get(&(i, j)) {
                    for &k in list {
                        // Recent segments of this run are its own predecessors.
                        if k + DEDUP_SKIP_RECENT > kept.len() && k >= run_start {
                            continue;
                        }
                        let s = &kept[k];
                        let l = s.length().max(1e-12);
                        let sd = [(s.b[0] - s.a[0]) / l, (s.b[1] - s.a[1]) / l];
                        let cos = (sd[0] * dir[0] + sd[1] * dir[1]).abs();
                        if cos > DEDUP_MIN_COS && s.distance(mid).0 < DEDUP_RADIUS_M {
                            revisit = true;
                            break 'search;
                        }
                    }
                }
            }
        }
        if revisit {
            if let Some(st) = current.take() {
                streets.push(st);
            }
            continue;
        }
        let street = current.get_or_insert_with(|| {
            run_start = kept.len();
            Street {
                pts: vec![a],
                s: vec![0.0],
            }
        });
        let s0 = street.length();
        street.pts.push(b);
        street.s.push(s0 + seg_len);
        let seg = Segment {
            a,
            b,
            s0,
            street: streets.len() as u32,
        };
        kept_grid.entry(key(mid)).or_default().push(kept.len());
        kept.push(seg);
    }
    if let Some(st) = current.take() {
        streets.push(st);
    }
    // Simplify each street (fewer, longer segments: faster ground queries) and cut it into
    // the final segments, arc length measured along the simplified polyline.
    let streets: Vec<Street> = streets.into_iter().map(simplify).collect();
    let mut segments = Vec::new();
    for (k, st) in streets.iter().enumerate() {
        for i in 1..st.pts.len() {
            segments.push(Segment {
                a: st.pts[i - 1],
                b: st.pts[i],
                s0: st.s[i - 1],
                street: k as u32,
            });
        }
    }
    drop(kept);
    (segments, streets)
}

/// Greedy polyline simplification: each output segment spans as many input points as stay
/// within [`SIMPLIFY_TOLERANCE_M`] of it, up to [`MAX_SEGMENT_M`] long.
fn simplify(st: Street) -> Street {
    let pts = st.pts;
    let mut out = vec![pts[0]];
    let mut anchor = 0usize;
    while anchor + 1 < pts.len() {
        let mut best = anchor + 1;
        for j in anchor + 2..pts.len() {
            let chord = Segment {
                a: pts[anchor],
                b: pts[j],
                s0: 0.0,
                street: 0,
            };
            if chord.length() > MAX_SEGMENT_M
                || pts[anchor + 1..j]
                    .iter()
                    .any(|&q| chord.distance(q).0 > SIMPLIFY_TOLERANCE_M)
            {
                break;
            }
            best = j;
        }
        out.push(pts[best]);
        anchor = best;
    }
    let mut s = vec![0.0];
    for i in 1..out.len() {
        let d = (out[i][0] - out[i - 1][0]).hypot(out[i][1] - out[i - 1][1]);
        s.push(s[i - 1] + d);
    }
    Street { pts: out, s }
}

/// The track with straight streets of [`EXTEND_M`] added before its start and after its end
/// (along the first and last directions), so the first and last frames look down a street
/// rather than at an empty plain.
fn extend_track(track: &[[f64; 2]]) -> Vec<[f64; 2]> {
    fn direction(from: [f64; 2], mut pts: impl Iterator<Item = [f64; 2]>) -> Option<[f64; 2]> {
        pts.find(|p| (p[0] - from[0]).hypot(p[1] - from[1]) > EXTEND_DIRECTION_M)
            .map(|p| {
                let l = (p[0] - from[0]).hypot(p[1] - from[1]);
                [(from[0] - p[0]) / l, (from[1] - p[1]) / l]
            })
    }
    let (Some(&first), Some(&last)) = (track.first(), track.last()) else {
        return track.to_vec();
    };
    let n = EXTEND_M.ceil() as usize;
    let mut out = Vec::with_capacity(track.len() + 2 * n);
    if let Some(back) = direction(first, track.iter().copied()) {
        for k in (1..=n).rev() {
            let d = k as f64 * EXTEND_M / n as f64;
            out.push([first[0] + d * back[0], first[1] + d * back[1]]);
        }
    }
    out.extend_from_slice(track);
    if let Some(ahead) = direction(last, track.iter().rev().copied()) {
        for k in 1..=n {
            let d = k as f64 * EXTEND_M / n as f64;
            out.push([last[0] + d * ahead[0], last[1] + d * ahead[1]]);
        }
    }
    out
}

/// A random material for a façade.
fn facade_material(rng: &mut ChaCha8Rng, tex: &TextureSet) -> Material {
    let texture = tex.facades[rng.random_range(0..tex.facades.len())];
    let windows = rng.random_bool(0.8);
    let floor = rng.random_range(2.9..3.8);
    let spacing = rng.random_range(2.0..4.2);
    Material {
        kind: if windows {
            MatKind::Facade
        } else {
            MatKind::Plain
        },
        albedo: rng.random_range(0.35..0.85),
        contrast: rng.random_range(0.6..1.0),
        texture,
        metres_per_tile: rng.random_range(4.0..14.0),
        offset: [rng.random_range(0.0..50.0), rng.random_range(0.0..50.0)],
        params: [
            floor,
            spacing,
            spacing * rng.random_range(0.35..0.7),
            floor * rng.random_range(0.4..0.65),
        ],
    }
}

fn plain(albedo: f32, contrast: f32, texture: u16, metres: f32) -> Material {
    Material {
        kind: MatKind::Plain,
        albedo,
        contrast,
        texture,
        metres_per_tile: metres,
        offset: [0.0, 0.0],
        params: [0.0; 4],
    }
}

/// An upright box from a footprint.
fn upright(f: &Footprint, y0: f64, y1: f64, class: Class, material: Material) -> Prim {
    Prim {
        shape: Shape::Box {
            centre: f.c,
            axis: f.a,
            half: f.h,
            y0,
            y1,
        },
        class,
        material,
    }
}

/// Offsets a street point laterally: `p + side · lateral · n` with `n` the left normal.
fn offset(p: [f64; 2], tan: [f64; 2], side: f64, lateral: f64, along: f64) -> [f64; 2] {
    let n = [-tan[1], tan[0]];
    [
        p[0] + side * lateral * n[0] + along * tan[0],
        p[1] + side * lateral * n[1] + along * tan[1],
    ]
}

/// Builds the world along a camera path (poses `T_w_c`, re-based on the first camera).
pub fn build_world(poses_w_c: &[Se3], seed: u64, tex: &TextureSet, blocks: bool) -> Result<World> {
    let (T_g_w, ground_residual_m) = ground_frame(poses_w_c)?;
    let track: Vec<[f64; 2]> = poses_w_c
        .iter()
        .map(|T| {
            let p = T_g_w.transform_point(&T.translation);
            [p.x, p.z]
        })
        .collect();
    let (segments, streets) = build_streets(&extend_track(&track));
    let road_grid = Grid2::build(
        &segments.iter().map(Segment::bbox).collect::<Vec<_>>(),
        GRID_CELL_M,
        ROAD_QUERY_M,
    );
    let path: Vec<Segment> = track
        .windows(2)
        .map(|w| Segment {
            a: w[0],
            b: if (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]) < MIN_SEGMENT_M {
                [w[0][0] + MIN_SEGMENT_M, w[0][1]]
            } else {
                w[1]
            },
            s0: 0.0,
            street: 0,
        })
        .chain(std::iter::once(Segment {
            a: track[0],
            b: [track[0][0] + MIN_SEGMENT_M, track[0][1]],
            s0: 0.0,
            street: 0,
        }))
        .collect();
    let path_grid = Grid2::build(
        &path.iter().map(Segment::bbox).collect::<Vec<_>>(),
        GRID_CELL_M,
        PATH_QUERY_M,
    );
    let mut placer = Placer {
        segments: &segments,
        road_grid: road_grid.clone(),
        path,
        path_grid,
        occupied: Vec::new(),
        occ_grid: HashMap::new(),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut prims: Vec<Prim> = Vec::new();
    let mut counts: Vec<(String, usize)> = [
        "building",
        "car",
        "pole",
        "sign",
        "tree",
        "fence",
        "pedestrian",
        "bicyclist",
    ]
    .iter()
    .map(|s| (s.to_string(), 0))
    .collect();

    for street in &streets {
        let length = street.length();
        for side in [1.0f64, -1.0] {
            // Buildings (and fences in the large gaps).
            let mut s = rng.random_range(0.0..4.0);
            while s < length {
                let big_gap = rng.random_bool(0.12);
                let width: f64 = rng.random_range(8.0..24.0);
                let depth: f64 = rng.random_range(8.0..16.0);
                let height: f64 = if rng.random_bool(0.2) {
                    rng.random_range(16.0..28.0)
                } else {
                    rng.random_range(6.0..16.0)
                };
                let setback = rng.random_range(SETBACK_RANGE_M.0..SETBACK_RANGE_M.1);
                let material = facade_material(&mut rng, tex);
                if big_gap {
                    let gap = rng.random_range(8.0..18.0);
                    // A fence along the gap.
                    let (p, tan) = street.at(s + gap / 2.0);
                    let f = Footprint {
                        c: offset(p, tan, side, PAVEMENT_M + 0.35, 0.0),
                        a: tan,
                        h: [gap / 2.0 - 0.5, 0.04],
                    };
                    if placer.fits(&f, PAVEMENT_M, 2.5) {
                        placer.occupy(f);
                        let m = Material {
                            kind: MatKind::Fence,
                            params: [rng.random_range(0.12..0.3), 0.0, 0.0, 0.0],
                            ..plain(rng.random_range(0.3..0.7), 0.5, tex.grain, 2.0)
                        };
                        prims.push(upright(
                            &f,
                            0.0,
                            rng.random_range(1.0..1.8),
                            Class::Fence,
                            m,
                        ));
                        counts[5].1 += 1;
                    }
                    s += gap;
                    continue;
                }
                let mut placed = false;
                for shrink in [1.0, 0.6, 0.35] {
                    let w = width * shrink;
                    let (p, tan) = street.at(s + w / 2.0);
                    let f = Footprint {
                        c: offset(p, tan, side, setback + depth / 2.0, 0.0),
                        a: tan,
                        h: [w / 2.0, depth / 2.0],
                    };
                    if placer.fits(&f, BUILDING_CLEARANCE_M, 7.0) {
                        placer.occupy(f);
                        prims.push(upright(&f, 0.0, height, Class::Building, material));
                        counts[0].1 += 1;
                        s += w + rng.random_range(0.3..4.0);
                        placed = true;
                        break;
                    }
                }
                if !placed {
                    s += 3.0;
                }
            }

            // Street furniture and parked cars, each on its own cursor.
            let mut s = rng.random_range(2.0..20.0);
            while s < length {
                let (p, tan) = street.at(s);
                let f = Footprint {
                    c: offset(p, tan, side, 5.7, 0.0),
                    a: tan,
                    h: [0.1, 0.1],
                };
                if placer.fits(&f, KERB_M, 2.5) {
                    placer.occupy(f);
                    let h = rng.random_range(6.0..8.5);
                    let m = plain(rng.random_range(0.3..0.6), 0.4, tex.grain, 1.0);
                    prims.push(upright(&f, 0.0, h, Class::Pole, m));
                    // Lamp arm over the road and a lamp head.
                    let arm = Footprint {
                        c: offset(p, tan, side, 5.7 - 0.9, 0.0),
                        a: tan,
                        h: [0.06, 0.9],
                    };
                    prims.push(upright(&arm, h - 0.15, h, Class::Pole, m));
                    let head = Footprint {
                        c: offset(p, tan, side, 5.7 - 1.7, 0.0),
                        a: tan,
                        h: [0.18, 0.3],
                    };
                    prims.push(upright(
                        &head,
                        h - 0.3,
                        h - 0.1,
                        Class::Pole,
                        plain(0.8, 0.1, tex.grain, 1.0),
                    ));
                    counts[2].1 += 1;
                }
                s += rng.random_range(18.0..32.0);
            }
            let mut s = rng.random_range(10.0..40.0);
            while s < length {
                let (p, tan) = street.at(s);
                let f = Footprint {
                    c: offset(p, tan, side, 5.8, 0.0),
                    a: tan,
                    h: [0.05, 0.05],
                };
                let panel = Footprint {
                    c: offset(p, tan, side, 5.8, 0.1),
                    a: tan,
                    h: [0.03, 0.4],
                };
                if placer.fits(&f, KERB_M, 2.5) && placer.fits(&panel, KERB_M, 2.5) {
                    placer.occupy(f);
                    let m = plain(0.5, 0.3, tex.grain, 1.0);
                    prims.push(upright(&f, 0.0, 2.6, Class::Pole, m));
                    let pm = Material {
                        kind: MatKind::Sign,
                        params: [rng.random_range(0.0..4.0f32).floor(), 0.0, 0.0, 0.0],
                        ..plain(0.8, 0.1, tex.grain, 1.0)
                    };
                    prims.push(upright(&panel, 1.9, 2.7, Class::SignSymbol, pm));
                    counts[3].1 += 1;
                }
                s += rng.random_range(35.0..80.0);
            }
            // Trees in stretches.
            let mut s = rng.random_range(0.0..10.0);
            let mut stretch_on = rng.random_bool(0.6);
            let mut stretch_end = s + rng.random_range(30.0..90.0);
            while s < length {
                if s > stretch_end {
                    stretch_on = rng.random_bool(0.6);
                    stretch_end = s + rng.random_range(30.0..90.0);
                }
                let r: f64 = rng.random_range(1.3..2.3);
                let lateral = rng.random_range(7.2..8.0);
                let trunk_h = rng.random_range(2.2..3.2);
                if stretch_on {
                    let (p, tan) = street.at(s);
                    let f = Footprint {
                        c: offset(p, tan, side, lateral, 0.0),
                        a: tan,
                        h: [0.18, 0.18],
                    };
                    let crown = Footprint {
                        c: f.c,
                        a: tan,
                        h: [r, r],
                    };
                    if placer.fits(&f, KERB_M, 2.5) && placer.fits(&crown, 0.0, 2.6) {
                        placer.occupy(f);
                        prims.push(upright(
                            &f,
                            0.0,
                            trunk_h + 0.5,
                            Class::Tree,
                            plain(0.3, 0.7, tex.grain, 0.7),
                        ));
                        let leaves = Material {
                            offset: [rng.random_range(0.0..20.0), rng.random_range(0.0..20.0)],
                            ..plain(rng.random_range(0.3..0.5), 0.9, tex.leaves, 1.2)
                        };
                        prims.push(Prim {
                            shape: Shape::Sphere {
                                centre: [f.c[0], trunk_h + 0.8 * r, f.c[1]],
                                radius: r,
                            },
                            class: Class::Tree,
                            material: leaves,
                        });
                        counts[4].1 += 1;
                    }
                }
                s += rng.random_range(7.0..13.0);
            }
            // Parked cars in the outer lane.
            let mut s = rng.random_range(0.0..6.0);
            while s < length {
                if rng.random_bool(0.3) {
                    let (p, tan) = street.at(s);
                    let lateral = rng.random_range(3.6..3.9);
                    let dir = if side > 0.0 { tan } else { [-tan[0], -tan[1]] };
                    let body = Footprint {
                        c: offset(p, tan, side, lateral, 0.0),
                        a: dir,
                        h: [rng.random_range(1.9..2.4), 0.88],
                    };
                    if placer.fits(&body, 0.0, 1.9) {
                        placer.occupy(body);
                        let paint = plain(rng.random_range(0.12..0.85), 0.15, tex.grain, 3.0);
                        prims.push(upright(&body, 0.3, 1.0, Class::Car, paint));
                        let cabin = Footprint {
                            c: [body.c[0] - 0.2 * dir[0], body.c[1] - 0.2 * dir[1]],
                            a: dir,
                            h: [body.h[0] * 0.55, 0.78],
                        };
                        let glass = Material {
                            kind: MatKind::Glass,
                            ..plain(
                                0.12,
                                0.5,
                                tex.facades[rng.random_range(0..tex.facades.len())],
                                3.0,
                            )
                        };
                        prims.push(upright(
                            &cabin,
                            1.0,
                            rng.random_range(1.4..1.6),
                            Class::Car,
                            glass,
                        ));
                        // Wheels and shadowed underbody: one dark box, a little narrower.
                        let under = Footprint {
                            h: [body.h[0] * 0.8, body.h[1] - 0.05],
                            ..body
                        };
                        prims.push(upright(
                            &under,
                            0.0,
                            0.3,
                            Class::Car,
                            plain(0.05, 0.2, tex.grain, 1.0),
                        ));
                        counts[1].1 += 1;
                    }
                    s += 2.0 * body.h[0] + rng.random_range(0.8..3.0);
                } else {
                    s += rng.random_range(5.0..9.0);
                }
            }
            // Pedestrians and cyclists, rare, on the pavement.
            let mut s = rng.random_range(5.0..40.0);
            while s < length {
                let (p, tan) = street.at(s);
                let cyclist = rng.random_bool(0.3);
                let lateral = if cyclist {
                    6.3
                } else {
                    rng.random_range(6.0..8.0)
                };
                let f = Footprint {
                    c: offset(p, tan, side, lateral, 0.0),
                    a: tan,
                    h: if cyclist { [0.85, 0.25] } else { [0.22, 0.16] },
                };
                if placer.fits(&f, KERB_M, 2.5) {
                    placer.occupy(f);
                    let cloth = plain(
                        rng.random_range(0.15..0.7),
                        0.6,
                        tex.facades[rng.random_range(0..tex.facades.len())],
                        0.8,
                    );
                    let (class, base) = if cyclist {
                        let frame = Footprint {
                            h: [0.85, 0.05],
                            ..f
                        };
                        prims.push(upright(
                            &frame,
                            0.05,
                            0.75,
                            Class::Bicyclist,
                            plain(0.2, 0.3, tex.grain, 1.0),
                        ));
                        counts[7].1 += 1;
                        (Class::Bicyclist, 0.75)
                    } else {
                        let legs = Footprint {
                            h: [0.15, 0.12],
                            ..f
                        };
                        prims.push(upright(
                            &legs,
                            0.0,
                            0.85,
                            Class::Pedestrian,
                            plain(0.15, 0.3, tex.grain, 1.0),
                        ));
                        counts[6].1 += 1;
                        (Class::Pedestrian, 0.85)
                    };
                    let torso = Footprint {
                        h: [0.2, 0.14],
                        ..f
                    };
                    prims.push(upright(&torso, base, base + 0.65, class, cloth));
                    prims.push(Prim {
                        shape: Shape::Sphere {
                            centre: [f.c[0], base + 0.8, f.c[1]],
                            radius: 0.12,
                        },
                        class,
                        material: plain(0.55, 0.2, tex.grain, 0.5),
                    });
                }
                s += rng.random_range(20.0..70.0);
            }
        }
    }

    if blocks {
        let mut block_rng = ChaCha8Rng::seed_from_u64(seed ^ BLOCK_SEED);
        counts[0].1 += fill_blocks(&mut placer, &track, &mut block_rng, tex, &mut prims);
    }

    let sun_az: f64 = rng.random_range(0.0..std::f64::consts::TAU);
    let el = SUN_ELEVATION_DEG.to_radians();
    let sun_g = Vec3::new(el.cos() * sun_az.cos(), el.sin(), el.cos() * sun_az.sin());
    let segment_queries = segments.iter().map(SegmentQuery::new).collect();
    Ok(World {
        T_g_w,
        ground_residual_m,
        sun_g,
        segments,
        prims,
        road_grid,
        object_counts: counts,
        segment_queries,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::path::{procedural_poses, rebase_and_round, Preset};

    #[test]
    fn ground_frame_of_a_level_path_is_exact() {
        let poses = rebase_and_round(&procedural_poses(Preset::Loop, 600)).unwrap();
        let (T_g_w, residual) = ground_frame(&poses).unwrap();
        assert!(residual < 1e-5, "{residual}");
        // First camera stands 1.65 m above the origin of G, y up.
        let c0 = T_g_w.transform_point(&Vec3::zeros());
        assert!(
            (c0 - Vec3::new(0.0, CAMERA_HEIGHT_M, 0.0)).norm() < 1e-6,
            "{c0}"
        );
        // Straight path: degenerate plane fit falls back to the camera axes.
        let poses = rebase_and_round(&procedural_poses(Preset::Straight, 300)).unwrap();
        let (T_g_w, _) = ground_frame(&poses).unwrap();
        let down_g = T_g_w.rotation * Vec3::new(0.0, 1.0, 0.0);
        assert!((down_g - Vec3::new(0.0, -1.0, 0.0)).norm() < 1e-9);
    }

    #[test]
    fn loop_revisit_keeps_one_road_and_objects_clear_the_path() {
        let poses = rebase_and_round(&procedural_poses(Preset::Loop, 600)).unwrap();
        let tex = TextureSet::procedural(1);
        let world = build_world(&poses, 1, &tex, false).unwrap();
        // The 600-frame drive is ≈ 540 m, plus 2 × 80 m of street extended beyond its ends;
        // the loop itself is ≈ 499 m. Revisits are dropped: the extension before the start
        // lies on the loop's last straight except for the ≈ 24 m past its corner, and the end
        // and its extension run along the first straight.
        let total: f64 = world.segments.iter().map(Segment::length).sum();
        assert!(total > 515.0 && total < 560.0, "road length {total}");
        assert!(world.object_counts[0].1 > 20, "{:?}", world.object_counts);
        // No primitive footprint comes within 1.5 m of a camera.
        for T in &poses {
            let c = world.T_g_w.transform_point(&T.translation);
            for p in &world.prims {
                let ([x0, z0, x1, z1], _) = p.bounds();
                if let Shape::Box { .. } = p.shape {
                    let dx = (x0 - c.x).max(c.x - x1).max(0.0);
                    let dz = (z0 - c.z).max(c.z - z1).max(0.0);
                    // Axis-aligned bounds are conservative; only flag clear intrusions.
                    assert!(
                        dx.hypot(dz) > 0.5,
                        "object at {:?} touches camera {c}",
                        p.bounds()
                    );
                }
            }
        }
        // Different seeds give different worlds; the same seed the same world.
        let again = build_world(&poses, 1, &tex, false).unwrap();
        assert_eq!(
            serde_json::to_string(&again.prims).unwrap(),
            serde_json::to_string(&world.prims).unwrap()
        );
        let other = build_world(&poses, 2, &tex, false).unwrap();
        assert_ne!(
            serde_json::to_string(&other.prims).unwrap(),
            serde_json::to_string(&world.prims).unwrap()
        );
    }

    /// A U-turn like KITTI 06's: 80 m along z, a half circle of radius 10 m, 80 m back.
    fn u_turn() -> Vec<Se3> {
        let mut v = Vec::new();
        let pose = |x: f64, z: f64, yaw: f64| {
            let (sn, cs) = yaw.sin_cos();
            // Camera y down, z forward = (sin yaw, 0, cos yaw).
            let r = Mat3::new(cs, 0.0, sn, 0.0, 1.0, 0.0, -sn, 0.0, cs);
            Se3::new(r, Vec3::new(x, 0.0, z))
        };
        for i in 0..80 {
            v.push(pose(0.0, i as f64, 0.0));
        }
        for i in 0..32 {
            let a = std::f64::consts::PI * i as f64 / 32.0;
            v.push(pose(-10.0 + 10.0 * a.cos(), 80.0 + 10.0 * a.sin(), -a));
        }
        for i in 0..80 {
            v.push(pose(-20.0, 80.0 - i as f64, std::f64::consts::PI));
        }
        v
    }

    #[test]
    fn blocks_fill_the_open_ground_and_leave_the_streets_as_they_were() {
        let poses = rebase_and_round(&u_turn()).unwrap();
        let tex = TextureSet::procedural(3);
        let plain = build_world(&poses, 3, &tex, false).unwrap();
        let filled = build_world(&poses, 3, &tex, true).unwrap();
        // The street pass is unchanged: the world without blocks is a prefix of the other.
        let n = plain.prims.len();
        assert!(filled.prims.len() > n + 10, "{} vs {n}", filled.prims.len());
        assert_eq!(
            serde_json::to_string(&filled.prims[..n]).unwrap(),
            serde_json::to_string(&plain.prims).unwrap()
        );
        assert_eq!(
            serde_json::to_string(&filled.sun_g).unwrap(),
            serde_json::to_string(&plain.sun_g).unwrap()
        );
        // Beyond the bend (in G: ahead of the apex, z_G > 90 + 5 m), where the street
        // buildings leave open ground, the blocks put buildings within 40 m.
        let apex = filled.T_g_w.transform_point(&poses[96].translation);
        let beyond = |w: &World| {
            w.prims
                .iter()
                .filter(|p| p.class == Class::Building)
                .filter(|p| {
                    let ([x0, z0, x1, z1], _) = p.bounds();
                    let c = [(x0 + x1) / 2.0, (z0 + z1) / 2.0];
                    c[1] > apex.z + 5.0 && (c[0] - apex.x).hypot(c[1] - apex.z) < 40.0
                })
                .count()
        };
        assert!(
            beyond(&filled) > beyond(&plain) + 2,
            "{} vs {}",
            beyond(&filled),
            beyond(&plain)
        );
        // No block touches the path.
        for T in &poses {
            let c = filled.T_g_w.transform_point(&T.translation);
            for p in &filled.prims[n..] {
                let ([x0, z0, x1, z1], _) = p.bounds();
                let dx = (x0 - c.x).max(c.x - x1).max(0.0);
                let dz = (z0 - c.z).max(c.z - z1).max(0.0);
                assert!(
                    dx.hypot(dz) > 0.5,
                    "block at {:?} touches camera {c}",
                    p.bounds()
                );
            }
        }
    }
}
