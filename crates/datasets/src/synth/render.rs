//! Ray casting of the synthetic world.
//!
//! **Rays.** Pixel `(u, v)` (integer coordinates are pixel centres, OpenCV/KITTI convention) of
//! a camera with pose `T_g_c` casts the ray `o + t·d`, `o = t_g_c`,
//! `d = R_g_c · ((u − cx)/fx, (v − cy)/fy, 1)`. Because `d` has unit z in the camera frame, the
//! ray parameter `t` of a hit *is* its depth `z_c`, which the depth maps store.
//!
//! **Acceleration.** The ground `y = 0` is intersected analytically (`t = −o_y/d_y`). Objects are
//! found by walking the ray's (x, z) projection through a uniform 2-D grid of primitives
//! (Amanatides & Woo 1987, "A fast voxel traversal algorithm") and stopping at the first cell
//! whose exit lies beyond the closest hit; the walk is also cut where the ray rises above the
//! tallest object. Boxes are intersected with the slab test in their local frame, spheres by the
//! quadratic formula.
//!
//! **Shading.** Lambertian: `L = ρ · (A + S·max(0, n·l))` with albedo `ρ` from the material,
//! ambient `A`, sun strength `S` and sun direction `l`. The sensor value is
//! `clamp(255 · g · L + n, 0, 255)` with the frame's exposure gain `g` and Gaussian noise `n`
//! (hash-seeded per pixel, so renders are reproducible).
//!
//! **Anti-aliasing.** Textures are mip-mapped (trilinear); the footprint of a pixel on a surface
//! is `t‖d‖ / (fx √|cos θ|)` metres (a compromise between the isotropic `t‖d‖/fx` and the
//! grazing-angle `t‖d‖/(fx |cos θ|)`). Procedural patterns (windows, lane lines, slats, signs)
//! are box-filtered analytically over that footprint. Geometric edges — pixels whose primitive
//! differs from a 4-neighbour's — are re-rendered with four rotated-grid sub-samples.
//! Motion blur averages renders from poses interpolated on SE(3) over the shutter interval
//! (`T(s) = T_a · exp(s · log(T_a⁻¹ T_b))`).
//!
//! **Speed (partial).** About 0.27-0.31 CPU seconds per stereo frame at 1241x376 (≈ 250 ns
//! per ray, scalar f64; see docs/RESULTS.md): 6-7 stereo frames/s on two idle cores, short of
//! the 10 the issue asks for. Left to try: column-coherent traversal (for a level camera all
//! rays of an image column share their (x, z) direction, so the grid walk and the horizontal
//! slabs could be done once per column), SIMD ray packets, and f32 textures in u8/u16. A
//! 4x4-cell block skip for rays passing above low objects was tried and gave no measurable
//! gain under the machine's load, so it is not in.

use super::texture::fast_floor;
use super::world::{Class, MatKind, Material, Shape, TextureSet, World};
use super::world::{
    DASH_LENGTH_M, DASH_PERIOD_M, EDGE_LINE_M, KERB_M, LANE_LINE_M, LINE_WIDTH_M, PAVEMENT_M,
    ROAD_HALF_M,
};
use rayon::prelude::*;
use ssp_geometry::{PinholeCamera, Se3, Vec3};

/// Ambient light (fraction of full illumination on faces turned away from the sun).
const AMBIENT: f32 = 0.5;
/// Direct sun strength.
const SUN: f32 = 0.6;
/// Rays end this far (metres of depth); the ground is analytic and has no limit.
const FAR_M: f64 = 400.0;
/// Hits closer than this are ignored (self-intersection guard).
const T_EPS: f64 = 1e-6;
/// Smallest |cos θ| used in the footprint estimate.
const MIN_COS: f64 = 0.05;
/// Radiance step (about 5 grey levels) above which a primitive boundary is anti-aliased.
const EDGE_CONTRAST: f32 = 0.02;
/// Entries of the per-ray mailbox of tested primitives.
const MAILBOX: usize = 8;
/// Identifier of the ground in the primitive-id buffer.
const ID_GROUND: u32 = u32::MAX - 1;
/// Identifier of the sky.
const ID_SKY: u32 = u32::MAX;
/// Rotated-grid sub-sample offsets for edge anti-aliasing (pixels).
const RGSS: [(f64, f64); 4] = [
    (-0.125, -0.375),
    (0.375, -0.125),
    (0.125, 0.375),
    (-0.375, 0.125),
];

/// Per-ray cache of the ray direction in the local frame of the last box axis tested.
struct RayCache {
    axis: [f64; 2],
    ld: [f64; 2],
    inv: [f64; 2],
    inv_y: f64,
}

/// What one ray sees.
#[derive(Debug, Clone, Copy)]
pub struct Sample {
    /// Linear radiance (about 0..1).
    pub radiance: f32,
    /// CamVid class id.
    pub class: u8,
    /// Depth along the camera z axis (0 = sky).
    pub depth: f64,
    /// Primitive id (ground and sky have their own).
    pub id: u32,
}

/// Renders rays against a world with its textures.
pub struct Tracer<'a> {
    /// The world.
    pub world: &'a World,
    /// Its textures.
    pub tex: &'a TextureSet,
}

/// Box filter of the periodic pulse train `1[(x mod p) ∈ [start, start + width)]` over
/// `[x − fw/2, x + fw/2]`, exactly, via its integral
/// `I(x) = ⌊x/p⌋·w + clamp((x mod p) − start, 0, w)`.
#[inline]
fn pulse(x: f64, period: f64, start: f64, width: f64, fw: f64) -> f64 {
    let integral = |y: f64| {
        let k = fast_floor(y / period);
        let r = y - k * period;
        k * width + (r - start).clamp(0.0, width)
    };
    if fw < 1e-9 {
        let r = x.rem_euclid(period);
        return if r >= start && r < start + width {
            1.0
        } else {
            0.0
        };
    }
    ((integral(x + 0.5 * fw) - integral(x - 0.5 * fw)) / fw).clamp(0.0, 1.0)
}

/// Box filter of the indicator of `[a, b]` over `[x − fw/2, x + fw/2]`.
#[inline]
fn band(x: f64, a: f64, b: f64, fw: f64) -> f64 {
    let fw = fw.max(1e-9);
    let lo = (x - 0.5 * fw).max(a);
    let hi = (x + 0.5 * fw).min(b);
    ((hi - lo) / fw).clamp(0.0, 1.0)
}

#[inline]
fn lerp(a: f64, b: f64, t: f64) -> f64 {
    a + (b - a) * t
}

impl Tracer<'_> {
    #[inline]
    fn tex_value(&self, m: &Material, u: f64, v: f64, fw: f64) -> f64 {
        let t = &self.tex.textures[m.texture as usize];
        let tpm = t.width() as f64 / m.metres_per_tile as f64;
        let x = (u + m.offset[0] as f64) * tpm;
        let y = (v + m.offset[1] as f64) * tpm;
        let texel = t.sample(x, y, fw * tpm) as f64;
        let c = m.contrast as f64;
        m.albedo as f64 * (1.0 - c + 2.0 * c * texel)
    }

    /// Albedo of a material at surface coordinates (u along, v up; metres), footprint fw.
    fn albedo(&self, m: &Material, u: f64, v: f64, fw: f64) -> f64 {
        let base = self.tex_value(m, u, v, fw);
        match m.kind {
            MatKind::Plain => base,
            MatKind::Glass => base * 0.8,
            MatKind::Facade => {
                let [floor, spacing, ww, wh] = m.params.map(f64::from);
                let cu = pulse(u, spacing, 0.5 * (spacing - ww), ww, fw);
                let cv = pulse(v, floor, 0.45 * (floor - wh), wh, fw);
                // The ground floor has wide shop windows.
                let shop = band(v, 0.4, 0.75 * floor, fw)
                    * pulse(u, spacing, 0.1 * spacing, 0.8 * spacing, fw);
                let upper = band(v, floor, f64::INFINITY, fw);
                let glass_mask = upper * cu * cv + (1.0 - upper) * shop;
                // Window frames: a thin lighter rim around the glass.
                let fu = pulse(u, spacing, 0.5 * (spacing - ww) - 0.08, ww + 0.16, fw);
                let fv = pulse(v, floor, 0.45 * (floor - wh) - 0.08, wh + 0.16, fw);
                let frame_mask = (upper * fu * fv - upper * cu * cv).max(0.0);
                // Glass: dark, with a reflection derived from the wall texture's value.
                let glass = 0.08 + 0.3 * (base / m.albedo.max(0.05) as f64 - 1.0).abs();
                let wall = base * (1.0 - frame_mask) + 0.85 * frame_mask;
                lerp(wall, glass, glass_mask)
            }
            MatKind::Fence => {
                let period = m.params[0] as f64;
                let slat = pulse(u, period, 0.0, 0.65 * period, fw);
                lerp(0.05, base, slat)
            }
            MatKind::Sign => {
                // u across the panel (centre 0), v height (panel 1.9..2.7, centre 2.3).
                let (x, y) = (u - m.offset[0] as f64, v - 2.3);
                let r = x.hypot(y);
                match m.params[0] as u32 {
                    0 => {
                        let ring = band(r, 0.27, 0.37, fw);
                        let bar = band(y, -0.05, 0.05, fw) * band(x, -0.2, 0.2, fw);
                        lerp(lerp(0.9, 0.2, ring), 0.15, bar * (1.0 - ring))
                    }
                    1 => {
                        // Triangle: inside if below the two slanted edges.
                        let edge = (y + 0.3) - (0.55 - 1.6 * x.abs());
                        let inside = band(-edge, 0.0, 1.0, fw) * band(y, -0.3, 0.4, fw);
                        let inner = band(-edge - 0.1, 0.0, 1.0, fw) * band(y, -0.2, 0.4, fw);
                        lerp(0.4, lerp(0.2, 0.9, inner), inside)
                    }
                    2 => {
                        let arrow = band(x, -0.06, 0.06, fw) * band(y, -0.25, 0.15, fw)
                            + band(y - 0.15 + 1.2 * x.abs(), 0.0, 0.12, fw) * band(y, 0.0, 0.3, fw);
                        lerp(0.25, 0.95, arrow.min(1.0))
                    }
                    _ => {
                        let stripes = pulse(x + y, 0.2, 0.0, 0.1, fw);
                        lerp(0.9, 0.15, stripes)
                    }
                }
            }
        }
    }

    /// Closest object hit along `o + t d` for `t ∈ (T_EPS, t_max)`: (t, primitive, normal in G).
    fn intersect(&self, o: &Vec3, d: &Vec3, t_max: f64) -> Option<(f64, u32, Vec3)> {
        let g = &self.world.prim_grid;
        if g.nx == 0 {
            return None;
        }
        let mut t_max = t_max;
        // Cut where the ray rises above the tallest object.
        if d.y > 0.0 {
            t_max = t_max.min((self.world.max_height - o.y) / d.y);
        }
        let (gx0, gz0) = (g.origin[0], g.origin[1]);
        let (gx1, gz1) = (gx0 + g.nx as f64 * g.cell, gz0 + g.nz as f64 * g.cell);
        // Clip the (x, z) ray to the grid.
        let mut t0 = 0.0f64;
        let mut t1 = t_max;
        for (oc, dc, lo, hi) in [(o.x, d.x, gx0, gx1), (o.z, d.z, gz0, gz1)] {
            if dc.abs() < 1e-15 {
                if oc < lo || oc > hi {
                    return None;
                }
            } else {
                let (a, b) = ((lo - oc) / dc, (hi - oc) / dc);
                t0 = t0.max(a.min(b));
                t1 = t1.min(a.max(b));
            }
        }
        if t0 > t1 {
            return None;
        }
        let px = o.x + d.x * t0;
        let pz = o.z + d.z * t0;
        let mut i = (fast_floor((px - gx0) / g.cell) as i64).clamp(0, g.nx as i64 - 1);
        let mut j = (fast_floor((pz - gz0) / g.cell) as i64).clamp(0, g.nz as i64 - 1);
        let (step_i, dt_i, mut next_i) = if d.x > 0.0 {
            (1, g.cell / d.x, (gx0 + (i + 1) as f64 * g.cell - o.x) / d.x)
        } else if d.x < 0.0 {
            (-1, -g.cell / d.x, (gx0 + i as f64 * g.cell - o.x) / d.x)
        } else {
            (0, f64::INFINITY, f64::INFINITY)
        };
        let (step_j, dt_j, mut next_j) = if d.z > 0.0 {
            (1, g.cell / d.z, (gz0 + (j + 1) as f64 * g.cell - o.z) / d.z)
        } else if d.z < 0.0 {
            (-1, -g.cell / d.z, (gz0 + j as f64 * g.cell - o.z) / d.z)
        } else {
            (0, f64::INFINITY, f64::INFINITY)
        };
        let mut best: Option<(f64, u32, Vec3)> = None;
        let mut best_t = t_max;
        let mut cache = RayCache {
            axis: [f64::NAN, f64::NAN],
            ld: [0.0; 2],
            inv: [0.0; 2],
            inv_y: if d.y.abs() < 1e-15 { 0.0 } else { 1.0 / d.y },
        };
        let mut enter = t0;
        let mut mailbox = [u32::MAX; MAILBOX];
        let mut mail_next = 0usize;
        loop {
            let exit = next_i.min(next_j);
            // Skip the cell when the ray passes above everything in it.
            let cell = j as usize * g.nx + i as usize;
            let y_low = (o.y + d.y * enter).min(o.y + d.y * exit.min(t1));
            if y_low <= self.world.cell_top[cell] {
                for &k in g.cell_items(i as usize, j as usize) {
                    // Mailbox: a primitive spanning several cells is tested once per ray.
                    if mailbox.contains(&k) {
                        continue;
                    }
                    mailbox[mail_next % MAILBOX] = k;
                    mail_next += 1;
                    if let Some((t, n)) = self.hit_prim(k, o, d, best_t, &mut cache) {
                        best_t = t;
                        best = Some((t, k, n));
                    }
                }
            }
            enter = exit;
            if best_t <= exit || exit > t1 {
                break;
            }
            if next_i < next_j {
                i += step_i;
                next_i += dt_i;
                if i < 0 || i >= g.nx as i64 {
                    break;
                }
            } else {
                j += step_j;
                next_j += dt_j;
                if j < 0 || j >= g.nz as i64 {
                    break;
                }
            }
        }
        best
    }

    /// Ray–primitive test: (t, outward normal in G) with `T_EPS < t < t_max`.
    #[inline]
    fn hit_prim(
        &self,
        k: u32,
        o: &Vec3,
        d: &Vec3,
        t_max: f64,
        cache: &mut RayCache,
    ) -> Option<(f64, Vec3)> {
        match self.world.prims[k as usize].shape {
            Shape::Box {
                centre,
                axis,
                half,
                y0,
                y1,
            } => {
                // Objects along one straight street share their axis: reuse the local ray.
                if axis != cache.axis {
                    cache.axis = axis;
                    cache.ld = [
                        d.x * axis[0] + d.z * axis[1],
                        -d.x * axis[1] + d.z * axis[0],
                    ];
                    cache.inv = cache
                        .ld
                        .map(|v| if v.abs() < 1e-15 { 0.0 } else { 1.0 / v });
                }
                let (rx, rz) = (o.x - centre[0], o.z - centre[1]);
                // Local axes: a = (ax, az), b = (−az, ax). The vertical slab first: it rejects
                // most rays that pass above low objects.
                let lo = [
                    o.y,
                    rx * axis[0] + rz * axis[1],
                    -rx * axis[1] + rz * axis[0],
                ];
                let ld = [d.y, cache.ld[0], cache.ld[1]];
                let invs = [cache.inv_y, cache.inv[0], cache.inv[1]];
                let lo_b = [y0, -half[0], -half[1]];
                let hi_b = [y1, half[0], half[1]];
                let mut t_near = f64::NEG_INFINITY;
                let mut t_far = f64::INFINITY;
                let mut near_axis = 0usize;
                for c in 0..3 {
                    if ld[c].abs() < 1e-15 {
                        if lo[c] < lo_b[c] || lo[c] > hi_b[c] {
                            return None;
                        }
                        continue;
                    }
                    let inv = invs[c];
                    let (mut ta, mut tb) = ((lo_b[c] - lo[c]) * inv, (hi_b[c] - lo[c]) * inv);
                    if ta > tb {
                        std::mem::swap(&mut ta, &mut tb);
                    }
                    if ta > t_near {
                        t_near = ta;
                        near_axis = c;
                    }
                    t_far = t_far.min(tb);
                    if t_near > t_far || t_far < T_EPS || t_near >= t_max {
                        return None;
                    }
                }
                if t_near <= T_EPS {
                    return None;
                }
                let s = -ld[near_axis].signum();
                let n = match near_axis {
                    0 => Vec3::new(0.0, s, 0.0),
                    1 => Vec3::new(s * axis[0], 0.0, s * axis[1]),
                    _ => Vec3::new(-s * axis[1], 0.0, s * axis[0]),
                };
                Some((t_near, n))
            }
            Shape::Sphere { centre, radius } => {
                let oc = Vec3::new(o.x - centre[0], o.y - centre[1], o.z - centre[2]);
                let a = d.norm_squared();
                let b = oc.dot(d);
                let c = oc.norm_squared() - radius * radius;
                let disc = b * b - a * c;
                if disc < 0.0 {
                    return None;
                }
                let t = (-b - disc.sqrt()) / a;
                if t <= T_EPS || t >= t_max {
                    return None;
                }
                let n = (oc + d * t) / radius;
                Some((t, n))
            }
        }
    }

    /// Traces one ray; `pixel_angle` is the angle of one pixel (1/fx).
    pub fn trace(&self, o: &Vec3, d: &Vec3, pixel_angle: f64) -> Sample {
        let t_ground = if d.y < 0.0 { -o.y / d.y } else { f64::INFINITY };
        let hit = self.intersect(o, d, t_ground.min(FAR_M));
        let d_norm = d.norm();
        let sun = &self.world.sun_g;
        if let Some((t, k, n)) = hit {
            let prim = &self.world.prims[k as usize];
            let p = o + d * t;
            let cos = (n.dot(d) / d_norm).abs().max(MIN_COS);
            let fw = t * d_norm * pixel_angle / cos.sqrt();
            let (u, v) = match prim.shape {
                Shape::Box { centre, axis, .. } => {
                    let (rx, rz) = (p.x - centre[0], p.z - centre[1]);
                    let lx = rx * axis[0] + rz * axis[1];
                    let lz = -rx * axis[1] + rz * axis[0];
                    let along_x = (n.x * axis[0] + n.z * axis[1]).abs() > 0.5;
                    if n.y.abs() > 0.5 {
                        (lx, lz)
                    } else if along_x {
                        (lz, p.y)
                    } else {
                        (lx, p.y)
                    }
                }
                Shape::Sphere { centre, radius } => {
                    let az = (p.x - centre[0]).atan2(p.z - centre[2]);
                    (az * radius, p.y)
                }
            };
            let albedo = self.albedo(&prim.material, u, v, fw) as f32;
            let light = AMBIENT + SUN * (n.dot(sun) as f32).max(0.0);
            return Sample {
                radiance: albedo * light,
                class: prim.class as u8,
                depth: t,
                id: k,
            };
        }
        if t_ground.is_finite() {
            let p = o + d * t_ground;
            let cos = (d.y / d_norm).abs().max(MIN_COS);
            let fw = t_ground * d_norm * pixel_angle / cos.sqrt();
            let (albedo, class) = self.ground(p.x, p.z, fw);
            let light = AMBIENT + SUN * (sun.y as f32).max(0.0);
            return Sample {
                radiance: albedo as f32 * light,
                class: class as u8,
                depth: t_ground,
                id: ID_GROUND,
            };
        }
        Sample {
            radiance: self.sky(&(d / d_norm), pixel_angle),
            class: Class::Sky as u8,
            depth: 0.0,
            id: ID_SKY,
        }
    }

    /// Albedo and class of the ground at (x, z).
    fn ground(&self, x: f64, z: f64, fw: f64) -> (f64, Class) {
        let tex = self.tex;
        let stains = Material {
            kind: MatKind::Plain,
            albedo: 1.0,
            contrast: 0.25,
            texture: tex.stains,
            metres_per_tile: 23.0,
            offset: [0.0, 0.0],
            params: [0.0; 4],
        };
        let q = self.world.road_at([x, z]);
        let d = q.map_or(f64::INFINITY, |q| q.d);
        if d < ROAD_HALF_M {
            let asphalt = Material {
                albedo: 0.32,
                contrast: 0.55,
                texture: tex.road,
                metres_per_tile: 2.3,
                ..stains
            };
            let mut a = self.tex_value(&asphalt, x, z, fw) * self.tex_value(&stains, x, z, fw);
            let s = q.map_or(0.0, |q| q.s);
            let half = 0.5 * LINE_WIDTH_M;
            let lane = band(d, LANE_LINE_M - half, LANE_LINE_M + half, fw)
                * pulse(s, DASH_PERIOD_M, 0.0, DASH_LENGTH_M, fw);
            let edge = band(d, EDGE_LINE_M - half, EDGE_LINE_M + half, fw);
            let paint = (lane + edge).min(1.0);
            a = lerp(a, 0.75, paint);
            (a, Class::Road)
        } else if d < KERB_M {
            let kerb = Material {
                albedo: 0.6,
                contrast: 0.3,
                texture: tex.grain,
                metres_per_tile: 1.5,
                ..stains
            };
            (self.tex_value(&kerb, x, z, fw), Class::Pavement)
        } else if d < PAVEMENT_M {
            let paving = Material {
                albedo: 0.5,
                contrast: 0.7,
                texture: tex.paving,
                metres_per_tile: 3.1,
                ..stains
            };
            (
                self.tex_value(&paving, x, z, fw) * self.tex_value(&stains, x, z, fw),
                Class::Pavement,
            )
        } else {
            let grass = Material {
                albedo: 0.3,
                contrast: 0.8,
                texture: tex.grass,
                metres_per_tile: 2.7,
                ..stains
            };
            (
                self.tex_value(&grass, x, z, fw) * self.tex_value(&stains, x, z, fw),
                Class::Tree,
            )
        }
    }

    /// Sky radiance in unit direction `dn` (G, y up): a gradient and clouds at infinity.
    fn sky(&self, dn: &Vec3, pixel_angle: f64) -> f32 {
        let e = dn.y.max(0.0);
        let base = 0.9 - 0.3 * e;
        let h = e + 0.15;
        let clouds = Material {
            kind: MatKind::Plain,
            albedo: 1.0,
            contrast: 1.0,
            texture: self.tex.clouds,
            metres_per_tile: 3.0,
            offset: [0.0, 0.0],
            params: [0.0; 4],
        };
        let c = self.tex_value(&clouds, dn.x / h, dn.z / h, pixel_angle / (h * h));
        (base + 0.08 * (c - 1.0)) as f32
    }
}

/// One rendered view.
#[derive(Debug, Clone, Default)]
pub struct View {
    /// 8-bit grey image, row-major.
    pub grey: Vec<u8>,
    /// Class ids (left view only, else empty).
    pub semantic: Vec<u8>,
    /// Depth in millimetres, 0 = none (left view only, else empty).
    pub depth_mm: Vec<u16>,
}

/// Rendering options of a view.
#[derive(Debug, Clone, Copy)]
pub struct ViewOptions {
    /// Sensor noise standard deviation (grey levels).
    pub noise_sigma: f32,
    /// Exposure gain.
    pub gain: f32,
    /// Seed of the noise field of this view.
    pub noise_seed: u64,
    /// Whether to write semantic and depth.
    pub ground_truth: bool,
    /// Edge anti-aliasing by sub-samples.
    pub aa_edges: bool,
}

/// SplitMix64 (Steele et al. 2014): a fast, well-mixing 64-bit hash.
#[inline]
fn splitmix(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// Approximately standard normal from a hash: Irwin–Hall sum of four 16-bit uniforms,
/// centred and scaled to unit variance (variance of the sum is 4/12).
#[inline]
fn gaussian(h: u64) -> f32 {
    let s: u32 = (0..4).map(|k| ((h >> (16 * k)) & 0xFFFF) as u32).sum();
    let u = s as f32 / 65535.0;
    (u - 2.0) * (3.0f32).sqrt()
}

/// Maximum depth representable in the 16-bit millimetre maps.
pub const MAX_DEPTH_MM: f64 = 65535.0;

/// Renders a view from one or more poses `T_g_c` (several = motion blur; ground truth comes
/// from the middle one).
pub fn render_view(
    tracer: &Tracer,
    cam: &PinholeCamera,
    poses_g_c: &[Se3],
    opt: &ViewOptions,
) -> View {
    let (w, h) = (cam.width as usize, cam.height as usize);
    let pixel_angle = 1.0 / cam.fx;
    let mid = poses_g_c.len() / 2;
    let ray = |T: &Se3, u: f64, v: f64| -> (Vec3, Vec3) {
        let d_c = Vec3::new((u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0);
        (T.translation, T.rotation * d_c)
    };
    let n = w * h;
    let mut radiance = vec![0.0f32; n];
    let mut ids = vec![0u32; n];
    let mut semantic = if opt.ground_truth {
        vec![0u8; n]
    } else {
        Vec::new()
    };
    let mut depth_mm = if opt.ground_truth {
        vec![0u16; n]
    } else {
        Vec::new()
    };
    let blur = poses_g_c.len() as f32;
    let row_pass = |y: usize, rad: &mut [f32], id: &mut [u32], sem: &mut [u8], dep: &mut [u16]| {
        for x in 0..w {
            let (u, v) = (x as f64, y as f64);
            let (o, d) = ray(&poses_g_c[mid], u, v);
            let s = tracer.trace(&o, &d, pixel_angle);
            let mut acc = s.radiance;
            for (k, T) in poses_g_c.iter().enumerate() {
                if k != mid {
                    let (o, d) = ray(T, u, v);
                    acc += tracer.trace(&o, &d, pixel_angle).radiance;
                }
            }
            rad[x] = acc / blur;
            id[x] = s.id;
            if !sem.is_empty() {
                sem[x] = s.class;
                let mm = s.depth * 1000.0 + 0.5;
                dep[x] = if s.depth > 0.0 && mm < MAX_DEPTH_MM + 0.5 {
                    mm as u16
                } else {
                    0
                };
            }
        }
    };
    if opt.ground_truth {
        radiance
            .par_chunks_mut(w)
            .zip(ids.par_chunks_mut(w))
            .zip(semantic.par_chunks_mut(w).zip(depth_mm.par_chunks_mut(w)))
            .enumerate()
            .for_each(|(y, ((r, i), (s, d)))| row_pass(y, r, i, s, d));
    } else {
        radiance
            .par_chunks_mut(w)
            .zip(ids.par_chunks_mut(w))
            .enumerate()
            .for_each(|(y, (r, i))| row_pass(y, r, i, &mut [], &mut []));
    }
    // Edge anti-aliasing and conversion to 8 bits.
    let mut grey = vec![0u8; n];
    grey.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, out) in row.iter_mut().enumerate() {
            let i = y * w + x;
            let id = ids[i];
            let r0 = radiance[i];
            // An edge: a 4-neighbour shows another primitive and differs visibly.
            let differs = |k: usize| ids[k] != id && (radiance[k] - r0).abs() > EDGE_CONTRAST;
            let edge = opt.aa_edges
                && ((x > 0 && differs(i - 1))
                    || (x + 1 < w && differs(i + 1))
                    || (y > 0 && differs(i - w))
                    || (y + 1 < h && differs(i + w)));
            let mut r = radiance[i];
            if edge {
                let mut acc = 0.0f32;
                for (dx, dy) in RGSS {
                    for T in poses_g_c {
                        let (o, d) = ray(T, x as f64 + dx, y as f64 + dy);
                        acc += tracer.trace(&o, &d, pixel_angle).radiance;
                    }
                }
                r = acc / (RGSS.len() as f32 * blur);
            }
            let noise = if opt.noise_sigma > 0.0 {
                opt.noise_sigma
                    * gaussian(splitmix(
                        opt.noise_seed ^ (i as u64).wrapping_mul(0x2545_F491_4F6C_DD1D),
                    ))
            } else {
                0.0
            };
            let value = 255.0 * opt.gain * r + noise;
            // Round half up (positive after the clamp) without a libm call.
            *out = (value.clamp(0.0, 255.0) + 0.5) as u8;
        }
    });
    View {
        grey,
        semantic,
        depth_mm,
    }
}

/// Colours a class-id image with [`super::world::CLASS_COLOURS`] (RGB, row-major).
pub fn colour_semantic(semantic: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(semantic.len() * 3);
    for &c in semantic {
        let rgb = super::world::CLASS_COLOURS[(c as usize).min(11)];
        out.extend_from_slice(&rgb);
    }
    out
}

/// Interpolates on SE(3): `T_a · exp(s · log(T_a⁻¹ T_b))`.
pub fn interpolate(T_a: &Se3, T_b: &Se3, s: f64) -> Se3 {
    let delta = T_a.inverse().compose(T_b).log();
    T_a.compose(&Se3::exp(&(delta * s)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pulse_filter_is_exact_box_average() {
        // Period 1, pulse on [0.25, 0.75): average over a whole period is 0.5.
        assert!((pulse(0.3, 1.0, 0.25, 0.5, 1.0) - 0.5).abs() < 1e-12);
        assert!((pulse(0.5, 1.0, 0.25, 0.5, 0.1) - 1.0).abs() < 1e-12);
        assert!((pulse(0.0, 1.0, 0.25, 0.5, 0.1)).abs() < 1e-12);
        // Half the footprint inside: 0.5.
        assert!((pulse(0.25, 1.0, 0.25, 0.5, 0.1) - 0.5).abs() < 1e-9);
        assert!((band(1.0, 0.0, 1.0, 0.2) - 0.5).abs() < 1e-12);
        assert!((gaussian(splitmix(3)) as f64).abs() < 4.0);
    }

    #[test]
    fn noise_has_unit_variance() {
        let n = 200_000u64;
        let (mut s, mut s2) = (0.0f64, 0.0f64);
        for i in 0..n {
            let g = gaussian(splitmix(i)) as f64;
            s += g;
            s2 += g * g;
        }
        let mean = s / n as f64;
        let var = s2 / n as f64 - mean * mean;
        assert!(
            mean.abs() < 0.01 && (var - 1.0).abs() < 0.02,
            "{mean} {var}"
        );
    }
}
