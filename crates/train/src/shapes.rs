//! Synthetic Shapes (DeTone et al. 2018, §4): an on-the-fly generator of the nine primitives
//! with their junction / corner labels. Own code following the description and the parameters of
//! the reference generator rpautrat/SuperPoint `datasets/synthetic_shapes.py` /
//! `synthetic_dataset.py` and its config `magic-point_shapes.yaml` (primitive sampling weights
//! `truncate: {draw_ellipses: 0.3, draw_stripes: 0.2, gaussian_noise: 0.1}`, blur before
//! resizing).
//!
//! Each image: a random smooth background (a coarse random grid, bilinearly upsampled, then
//! blurred), one primitive drawn in grey levels that differ from the background mean by at least
//! [`MIN_CONTRAST`] (the reference's `get_random_color`), then a Gaussian blur of
//! σ ∈ [`BLUR_SIGMA`]. Labels are the exact sub-pixel corners of what was drawn:
//! * lines — both end points of up to 10 non-crossing segments;
//! * polygon — the vertices of one convex polygon (hull of 3–8 random points; nearly flat vertices,
//!   with an interior angle above [`FLAT_ANGLE_DEG`], and near-duplicate vertices are dropped from
//!   both the shape and the labels);
//! * multiple polygons — the same for several non-overlapping polygons;
//! * ellipses — several non-overlapping ellipses, no labels;
//! * star — the centre and the end points of 3–6 rays;
//! * checkerboard — every grid vertex of a perspective-warped board;
//! * stripes — the end points of the stripe boundaries of a warped band of stripes;
//! * cube — the 7 visible vertices of an orthographically projected rotated cube, faces shaded;
//! * gaussian noise — uniform noise, no labels.
//!
//! Labels outside the image (or within [`LABEL_MARGIN`] px of its border) are dropped.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::raster::Canvas;
use crate::rng::uniform;

/// Smallest grey-level difference between a shape and the background (30/255 in the reference).
pub const MIN_CONTRAST: f32 = 30.0 / 255.0;
/// Final blur σ range (pixels at the output size; the reference blurs with a 21-px kernel at
/// 8x the output resolution, i.e. ≈ 0.4–0.9 px after resizing).
pub const BLUR_SIGMA: (f64, f64) = (0.4, 0.9);
/// Polygon vertices with an interior angle above this are not corners.
pub const FLAT_ANGLE_DEG: f64 = 165.0;
/// Labels closer than this to the border are dropped.
pub const LABEL_MARGIN: f64 = 0.5;
/// Background grid cell (pixels at the output size).
const BACKGROUND_CELL: usize = 16;
/// Background blur σ.
const BACKGROUND_BLUR: f64 = 3.0;
/// Smallest polygon area in units of its radius squared (an equilateral triangle inscribed in
/// the circle has 1.30).
const MIN_POLYGON_AREA: f64 = 0.5;
/// Attempts at placing non-overlapping elements.
const PLACEMENT_TRIES: usize = 200;

/// The nine primitives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Primitive {
    /// Non-crossing segments.
    Lines,
    /// One polygon.
    Polygon,
    /// Several non-overlapping polygons.
    MultiplePolygons,
    /// Non-overlapping ellipses.
    Ellipses,
    /// Rays from a centre.
    Star,
    /// A warped checkerboard.
    Checkerboard,
    /// A warped band of stripes.
    Stripes,
    /// A projected cube.
    Cube,
    /// Uniform noise.
    GaussianNoise,
}

impl Primitive {
    /// All primitives.
    pub const ALL: [Primitive; 9] = [
        Primitive::Lines,
        Primitive::Polygon,
        Primitive::MultiplePolygons,
        Primitive::Ellipses,
        Primitive::Star,
        Primitive::Checkerboard,
        Primitive::Stripes,
        Primitive::Cube,
        Primitive::GaussianNoise,
    ];

    /// Sampling weight (the reference's `truncate` fractions; 1 for the others).
    pub fn weight(self) -> f64 {
        match self {
            Primitive::Ellipses => 0.3,
            Primitive::Stripes => 0.2,
            Primitive::GaussianNoise => 0.1,
            _ => 1.0,
        }
    }

    /// Snake-case name.
    pub fn name(self) -> &'static str {
        match self {
            Primitive::Lines => "lines",
            Primitive::Polygon => "polygon",
            Primitive::MultiplePolygons => "multiple_polygons",
            Primitive::Ellipses => "ellipses",
            Primitive::Star => "star",
            Primitive::Checkerboard => "checkerboard",
            Primitive::Stripes => "stripes",
            Primitive::Cube => "cube",
            Primitive::GaussianNoise => "gaussian_noise",
        }
    }
}

/// A generated image with its keypoint labels `(x, y)` in pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct ShapeSample {
    /// The image.
    pub image: Canvas,
    /// Corner / junction labels.
    pub keypoints: Vec<(f32, f32)>,
    /// Which primitive was drawn.
    pub primitive: Primitive,
}

/// Picks a primitive by the sampling weights.
pub fn pick_primitive<R: Rng + ?Sized>(rng: &mut R, allowed: &[Primitive]) -> Primitive {
    let total: f64 = allowed.iter().map(|p| p.weight()).sum();
    let mut u = rng.random::<f64>() * total;
    for &p in allowed {
        u -= p.weight();
        if u <= 0.0 {
            return p;
        }
    }
    allowed.last().copied().unwrap_or(Primitive::Polygon)
}

fn random_color<R: Rng + ?Sized>(rng: &mut R, background: f32) -> f32 {
    let c: f32 = rng.random();
    if (c - background).abs() < MIN_CONTRAST {
        (c + 0.5) % 1.0
    } else {
        c
    }
}

/// A smooth random background.
pub fn background<R: Rng + ?Sized>(rng: &mut R, w: usize, h: usize) -> Canvas {
    let gw = w / BACKGROUND_CELL + 2;
    let gh = h / BACKGROUND_CELL + 2;
    let base: f32 = rng.random();
    let amp: f32 = rng.random::<f32>() * 0.5;
    let grid: Vec<f32> = (0..gw * gh)
        .map(|_| (base + amp * (rng.random::<f32>() - 0.5)).clamp(0.0, 1.0))
        .collect();
    let mut c = Canvas::new(w, h, 0.0);
    for y in 0..h {
        for x in 0..w {
            let gx = x as f64 / BACKGROUND_CELL as f64;
            let gy = y as f64 / BACKGROUND_CELL as f64;
            c.data[y * w + x] = crate::warp::bilinear(&grid, gw, gh, gx, gy).unwrap_or(base);
        }
    }
    c.blur(BACKGROUND_BLUR);
    c
}

/// Background value at `c` (the smooth background varies over the image, so contrast is checked
/// against the value under the shape rather than the global mean).
fn local_background(img: &Canvas, c: (f64, f64)) -> f32 {
    let x = (c.0.max(0.0) as usize).min(img.w.saturating_sub(1));
    let y = (c.1.max(0.0) as usize).min(img.h.saturating_sub(1));
    img.data.get(y * img.w + x).copied().unwrap_or(0.5)
}

fn segments_cross(a: (f64, f64), b: (f64, f64), c: (f64, f64), d: (f64, f64)) -> bool {
    let orient = |p: (f64, f64), q: (f64, f64), r: (f64, f64)| {
        (q.0 - p.0) * (r.1 - p.1) - (q.1 - p.1) * (r.0 - p.0)
    };
    let (d1, d2) = (orient(c, d, a), orient(c, d, b));
    let (d3, d4) = (orient(a, b, c), orient(a, b, d));
    (d1 > 0.0) != (d2 > 0.0) && (d3 > 0.0) != (d4 > 0.0)
}

fn dist_point_segment(p: (f64, f64), a: (f64, f64), b: (f64, f64)) -> f64 {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let l2 = dx * dx + dy * dy;
    let t = if l2 > 0.0 {
        (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / l2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    ((p.0 - a.0 - t * dx).powi(2) + (p.1 - a.1 - t * dy).powi(2)).sqrt()
}

/// Interior angle at `b` of the corner a–b–c, in degrees.
fn corner_angle(a: (f64, f64), b: (f64, f64), c: (f64, f64)) -> f64 {
    let (ux, uy) = (a.0 - b.0, a.1 - b.1);
    let (vx, vy) = (c.0 - b.0, c.1 - b.1);
    let n = ((ux * ux + uy * uy) * (vx * vx + vy * vy)).sqrt();
    if n <= 0.0 {
        return 180.0;
    }
    ((ux * vx + uy * vy) / n)
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

/// Convex hull (Andrew's monotone chain), counter-clockwise in image axes, no collinear points.
fn convex_hull(mut pts: Vec<(f64, f64)>) -> Vec<(f64, f64)> {
    pts.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    pts.dedup();
    if pts.len() < 3 {
        return pts;
    }
    let cross = |o: (f64, f64), a: (f64, f64), b: (f64, f64)| {
        (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0)
    };
    let mut hull: Vec<(f64, f64)> = Vec::with_capacity(2 * pts.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &(f64, f64)>> = if pass == 0 {
            Box::new(pts.iter())
        } else {
            Box::new(pts.iter().rev())
        };
        for &p in iter {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0
            {
                hull.pop();
            }
            hull.push(p);
        }
        hull.pop();
    }
    hull
}

/// A convex polygon around `c` of radius ≤ `r` (hull of 3–8 random points on a ring), without
/// nearly flat vertices or vertices closer than `max(r/4, 3 px)` to another.
fn random_polygon<R: Rng + ?Sized>(rng: &mut R, c: (f64, f64), r: f64) -> Vec<(f64, f64)> {
    for _ in 0..PLACEMENT_TRIES {
        let p = polygon_attempt(rng, c, r);
        if p.len() >= 3 {
            return p;
        }
    }
    Vec::new()
}

fn polygon_attempt<R: Rng + ?Sized>(rng: &mut R, c: (f64, f64), r: f64) -> Vec<(f64, f64)> {
    let n = rng.random_range(3..=8);
    let raw: Vec<(f64, f64)> = (0..n)
        .map(|_| {
            let a = rng.random::<f64>() * std::f64::consts::TAU;
            let rr = r * uniform(rng, 0.6, 1.0);
            (c.0 + rr * a.cos(), c.1 + rr * a.sin())
        })
        .collect();
    let mut pts = convex_hull(raw);
    let min_sep = (r * 0.25).max(3.0);
    // Drop flat vertices and vertices too close to their successor, until stable.
    loop {
        let n = pts.len();
        if n < 3 {
            return Vec::new();
        }
        let bad = (0..n).find(|&i| {
            let (a, b, cc) = (pts[(i + n - 1) % n], pts[i], pts[(i + 1) % n]);
            let d = ((cc.0 - b.0).powi(2) + (cc.1 - b.1).powi(2)).sqrt();
            corner_angle(a, b, cc) > FLAT_ANGLE_DEG || d < min_sep
        });
        match bad {
            Some(i) => {
                pts.remove(i);
            }
            None => {
                // Reject slivers: shoelace area at least MIN_POLYGON_AREA r².
                let area = 0.5
                    * (0..pts.len())
                        .map(|i| {
                            let (a, b) = (pts[i], pts[(i + 1) % pts.len()]);
                            a.0 * b.1 - b.0 * a.1
                        })
                        .sum::<f64>()
                        .abs();
                return if area >= MIN_POLYGON_AREA * r * r {
                    pts
                } else {
                    Vec::new()
                };
            }
        }
    }
}

/// Orthographic projection of homogeneous local coordinates through a random perspective-ish
/// map: rotation by `angle`, scale, shear/perspective terms, then translation to `c`.
fn local_warp<R: Rng + ?Sized>(
    rng: &mut R,
    c: (f64, f64),
    scale: f64,
) -> impl Fn(f64, f64) -> (f64, f64) {
    let angle = rng.random::<f64>() * std::f64::consts::TAU;
    let (s, co) = angle.sin_cos();
    let shear = uniform(rng, -0.3, 0.3);
    let px = uniform(rng, -0.3, 0.3);
    let py = uniform(rng, -0.3, 0.3);
    move |u: f64, v: f64| {
        // u, v in [-1, 1]: mild projective distortion, then similarity.
        let wz = 1.0 + 0.5 * (px * u + py * v);
        let (uu, vv) = ((u + shear * v) / wz, v / wz);
        (
            c.0 + scale * (co * uu - s * vv),
            c.1 + scale * (s * uu + co * vv),
        )
    }
}

/// Generates one sample of `primitive` at `w x h`.
pub fn generate<R: Rng + ?Sized>(
    rng: &mut R,
    primitive: Primitive,
    w: usize,
    h: usize,
) -> ShapeSample {
    let mut img = background(rng, w, h);
    let bg = img.mean();
    let (wf, hf) = (w as f64, h as f64);
    let dim = wf.min(hf);
    let mut kps: Vec<(f64, f64)> = Vec::new();
    match primitive {
        Primitive::Lines => {
            let n = rng.random_range(1..=10);
            let mut segs: Vec<((f64, f64), (f64, f64))> = Vec::new();
            for _ in 0..PLACEMENT_TRIES {
                if segs.len() >= n {
                    break;
                }
                let a = (uniform(rng, 0.0, wf), uniform(rng, 0.0, hf));
                let b = (uniform(rng, 0.0, wf), uniform(rng, 0.0, hf));
                let len = ((a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)).sqrt();
                if len < dim * 0.15 {
                    continue;
                }
                let near =
                    |p: (f64, f64)| segs.iter().any(|&(c, d)| dist_point_segment(p, c, d) < 4.0);
                if segs.iter().any(|&(c, d)| segments_cross(a, b, c, d)) || near(a) || near(b) {
                    continue;
                }
                segs.push((a, b));
            }
            for &(a, b) in &segs {
                let t = uniform(rng, 1.0, (dim * 0.02).max(1.5));
                img.draw_segment(a, b, t, random_color(rng, bg));
                kps.push(a);
                kps.push(b);
            }
        }
        Primitive::Polygon => {
            let r = uniform(rng, dim * 0.15, dim * 0.45);
            let c = (
                uniform(rng, r * 0.6, wf - r * 0.6),
                uniform(rng, r * 0.6, hf - r * 0.6),
            );
            let p = random_polygon(rng, c, r);
            let local = local_background(&img, c);
            img.fill_polygon(&p, random_color(rng, local));
            kps.extend(p);
        }
        Primitive::MultiplePolygons => {
            let n = rng.random_range(2..=8);
            let mut placed: Vec<((f64, f64), f64)> = Vec::new();
            for _ in 0..PLACEMENT_TRIES {
                if placed.len() >= n {
                    break;
                }
                let r = uniform(rng, dim * 0.08, dim * 0.22);
                let c = (uniform(rng, r, wf - r), uniform(rng, r, hf - r));
                if placed.iter().any(|&(q, rq)| {
                    ((c.0 - q.0).powi(2) + (c.1 - q.1).powi(2)).sqrt() < r + rq + 2.0
                }) {
                    continue;
                }
                placed.push((c, r));
                let p = random_polygon(rng, c, r);
                let local = local_background(&img, c);
                img.fill_polygon(&p, random_color(rng, local));
                kps.extend(p);
            }
        }
        Primitive::Ellipses => {
            let n = rng.random_range(1..=12);
            let mut placed: Vec<((f64, f64), f64)> = Vec::new();
            for _ in 0..PLACEMENT_TRIES {
                if placed.len() >= n {
                    break;
                }
                let a = uniform(rng, dim * 0.04, dim * 0.2);
                let b = uniform(rng, dim * 0.04, dim * 0.2);
                let r = a.max(b);
                let c = (uniform(rng, r, wf - r), uniform(rng, r, hf - r));
                if placed.iter().any(|&(q, rq)| {
                    ((c.0 - q.0).powi(2) + (c.1 - q.1).powi(2)).sqrt() < r + rq + 2.0
                }) {
                    continue;
                }
                placed.push((c, r));
                let ang = rng.random::<f64>() * std::f64::consts::PI;
                let local = local_background(&img, c);
                img.fill_ellipse(c, a, b, ang, random_color(rng, local));
            }
        }
        Primitive::Star => {
            let c = (
                uniform(rng, wf * 0.2, wf * 0.8),
                uniform(rng, hf * 0.2, hf * 0.8),
            );
            let n = rng.random_range(3..=6);
            let color = random_color(rng, bg);
            let t = uniform(rng, 1.0, (dim * 0.02).max(1.5));
            let base = rng.random::<f64>() * std::f64::consts::TAU;
            kps.push(c);
            for i in 0..n {
                let a = base
                    + std::f64::consts::TAU * (i as f64 + uniform(rng, -0.25, 0.25)) / n as f64;
                let len = uniform(rng, dim * 0.2, dim * 0.5);
                let e = (c.0 + len * a.cos(), c.1 + len * a.sin());
                img.draw_segment(c, e, t, color);
                kps.push(e);
            }
        }
        Primitive::Checkerboard => {
            let rows = rng.random_range(3..=7);
            let cols = rng.random_range(3..=7);
            let c = (
                uniform(rng, wf * 0.3, wf * 0.7),
                uniform(rng, hf * 0.3, hf * 0.7),
            );
            let scale = uniform(rng, dim * 0.3, dim * 0.6);
            let warp = local_warp(rng, c, scale);
            let c1 = random_color(rng, bg);
            let mut c2 = random_color(rng, bg);
            if (c1 - c2).abs() < MIN_CONTRAST {
                c2 = (c1 + 0.5) % 1.0;
            }
            let gx = |i: usize| -1.0 + 2.0 * i as f64 / cols as f64;
            let gy = |j: usize| -1.0 + 2.0 * j as f64 / rows as f64;
            for j in 0..rows {
                for i in 0..cols {
                    let q = [
                        warp(gx(i), gy(j)),
                        warp(gx(i + 1), gy(j)),
                        warp(gx(i + 1), gy(j + 1)),
                        warp(gx(i), gy(j + 1)),
                    ];
                    img.fill_polygon(&q, if (i + j) % 2 == 0 { c1 } else { c2 });
                }
            }
            for j in 0..=rows {
                for i in 0..=cols {
                    kps.push(warp(gx(i), gy(j)));
                }
            }
        }
        Primitive::Stripes => {
            let n = rng.random_range(3..=10);
            let c = (
                uniform(rng, wf * 0.3, wf * 0.7),
                uniform(rng, hf * 0.3, hf * 0.7),
            );
            let scale = uniform(rng, dim * 0.35, dim * 0.6);
            let warp = local_warp(rng, c, scale);
            let mut cuts: Vec<f64> = (0..n - 1).map(|_| uniform(rng, -1.0, 1.0)).collect();
            cuts.push(-1.0);
            cuts.push(1.0);
            cuts.sort_by(f64::total_cmp);
            cuts.dedup_by(|a, b| (*a - *b).abs() < 0.08);
            let c1 = random_color(rng, bg);
            let mut c2 = random_color(rng, bg);
            if (c1 - c2).abs() < MIN_CONTRAST {
                c2 = (c1 + 0.5) % 1.0;
            }
            for (k, win) in cuts.windows(2).enumerate() {
                let q = [
                    warp(win[0], -1.0),
                    warp(win[1], -1.0),
                    warp(win[1], 1.0),
                    warp(win[0], 1.0),
                ];
                img.fill_polygon(&q, if k % 2 == 0 { c1 } else { c2 });
            }
            for &u in &cuts {
                kps.push(warp(u, -1.0));
                kps.push(warp(u, 1.0));
            }
        }
        Primitive::Cube => {
            let size = uniform(rng, dim * 0.2, dim * 0.35);
            let c = (
                uniform(rng, wf * 0.3, wf * 0.7),
                uniform(rng, hf * 0.3, hf * 0.7),
            );
            // Rotations about x and y in (π/8, 3π/8) keep three faces visible; z is free.
            let ax = uniform(
                rng,
                std::f64::consts::PI / 8.0,
                3.0 * std::f64::consts::PI / 8.0,
            );
            let ay = uniform(
                rng,
                std::f64::consts::PI / 8.0,
                3.0 * std::f64::consts::PI / 8.0,
            );
            let az = rng.random::<f64>() * std::f64::consts::TAU;
            let rot = |p: [f64; 3]| -> [f64; 3] {
                let (sx, cx) = ax.sin_cos();
                let (sy, cy) = ay.sin_cos();
                let (sz, cz) = az.sin_cos();
                let p = [p[0], cx * p[1] - sx * p[2], sx * p[1] + cx * p[2]];
                let p = [cy * p[0] + sy * p[2], p[1], -sy * p[0] + cy * p[2]];
                [cz * p[0] - sz * p[1], sz * p[0] + cz * p[1], p[2]]
            };
            let verts: Vec<[f64; 3]> = (0..8)
                .map(|i| {
                    let v = [
                        if i & 1 == 0 { -1.0 } else { 1.0 },
                        if i & 2 == 0 { -1.0 } else { 1.0 },
                        if i & 4 == 0 { -1.0 } else { 1.0 },
                    ];
                    rot(v)
                })
                .collect();
            // Faces as (vertex indices in cyclic order, outward normal before rotation).
            let faces: [([usize; 4], [f64; 3]); 6] = [
                ([0, 2, 6, 4], [-1.0, 0.0, 0.0]),
                ([1, 3, 7, 5], [1.0, 0.0, 0.0]),
                ([0, 1, 5, 4], [0.0, -1.0, 0.0]),
                ([2, 3, 7, 6], [0.0, 1.0, 0.0]),
                ([0, 1, 3, 2], [0.0, 0.0, -1.0]),
                ([4, 5, 7, 6], [0.0, 0.0, 1.0]),
            ];
            let proj = |v: [f64; 3]| (c.0 + size * v[0], c.1 + size * v[1]);
            let mut visible = [false; 8];
            for (idx, n) in faces {
                // The viewer looks along +z: a face is visible when its normal points to −z.
                if rot(n)[2] < 0.0 {
                    let q: Vec<(f64, f64)> = idx.iter().map(|&i| proj(verts[i])).collect();
                    img.fill_polygon(&q, random_color(rng, bg));
                    for &i in &idx {
                        visible[i] = true;
                    }
                }
            }
            for (i, v) in verts.iter().enumerate() {
                if visible[i] {
                    kps.push(proj(*v));
                }
            }
        }
        Primitive::GaussianNoise => {
            for p in &mut img.data {
                *p = rng.random();
            }
        }
    }
    if primitive != Primitive::GaussianNoise {
        img.blur(uniform(rng, BLUR_SIGMA.0, BLUR_SIGMA.1));
    }
    let keypoints = kps
        .into_iter()
        .filter(|&(x, y)| {
            x >= LABEL_MARGIN
                && y >= LABEL_MARGIN
                && x <= wf - 1.0 - LABEL_MARGIN
                && y <= hf - 1.0 - LABEL_MARGIN
        })
        .map(|(x, y)| (x as f32, y as f32))
        .collect();
    ShapeSample {
        image: img,
        keypoints,
        primitive,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::stream_rng;

    #[test]
    fn every_primitive_generates_in_range_with_expected_labels() {
        for (k, p) in Primitive::ALL.iter().enumerate() {
            let s = generate(&mut stream_rng(11, k as u64), *p, 160, 120);
            assert_eq!(s.image.data.len(), 160 * 120);
            assert!(s.image.data.iter().all(|v| (0.0..=1.0).contains(v)));
            match p {
                Primitive::Ellipses | Primitive::GaussianNoise => assert!(s.keypoints.is_empty()),
                Primitive::Cube => assert!(
                    s.keypoints.len() <= 7 && s.keypoints.len() >= 4,
                    "{}",
                    s.keypoints.len()
                ),
                _ => assert!(!s.keypoints.is_empty(), "{p:?}"),
            }
        }
    }

    #[test]
    fn polygon_corners_lie_on_an_intensity_edge() {
        // At a labelled vertex the local contrast (max - min in a 3x3 window) is high.
        let s = generate(&mut stream_rng(2, 0), Primitive::Polygon, 160, 120);
        let w = 160;
        for &(x, y) in &s.keypoints {
            let (xi, yi) = (x.round() as usize, y.round() as usize);
            let mut lo = f32::MAX;
            let mut hi = f32::MIN;
            for dy in 0..3 {
                for dx in 0..3 {
                    let (xx, yy) = (
                        (xi + dx).saturating_sub(1).min(159),
                        (yi + dy).saturating_sub(1).min(119),
                    );
                    let v = s.image.data[yy * w + xx];
                    lo = lo.min(v);
                    hi = hi.max(v);
                }
            }
            assert!(
                hi - lo > 0.03,
                "corner ({x},{y}) on flat region: {lo}..{hi}"
            );
        }
    }

    #[test]
    fn weights_follow_the_reference_truncation() {
        let mut r = stream_rng(9, 0);
        let n = 20_000;
        let noise = (0..n)
            .filter(|_| pick_primitive(&mut r, &Primitive::ALL) == Primitive::GaussianNoise)
            .count();
        // Expected 0.1 / 6.6.
        let f = noise as f64 / n as f64;
        assert!((f - 0.1 / 6.6).abs() < 0.004, "{f}");
    }
}
