//! Ray casting of the synthetic world.
//!
//! **Rays.** Pixel `(u, v)` (integer coordinates are pixel centres, OpenCV/KITTI convention) of
//! a camera with pose `T_g_c` casts the ray `o + t·d`, `o = t_g_c`,
//! `d = R_g_c · ((u − cx)/fx, (v − cy)/fy, 1)`. Because `d` has unit z in the camera frame, the
//! ray parameter `t` of a hit *is* its depth `z_c`, which the depth maps store.
//!
//! **Acceleration.** The ground `y = 0` is intersected analytically (`t = −o_y/d_y`). Objects
//! are binned per view into 8x8-pixel screen tiles ([`ViewBins`]): each primitive's bounding
//! box is projected (its 8 corners; a primitive reaching closer than 5 cm goes to every tile),
//! and the tiles that the convex hull of the projected corners may touch (the hull is the
//! primitive's exact image when every corner is in front of the camera) list it, nearest corner
//! depth `z_lo` first. A ray
//! tests only its tile's list, skips entries whose rectangle misses its image point, and stops
//! at the first entry with `z_lo ≥` the best hit so far (a hit's depth is at least `z_lo`).
//! Since every primary ray of a view starts at the camera centre `o`, the view-constant parts
//! of the ray–primitive tests are precomputed per view: a box's slab bounds minus the local
//! origin (slab test in the box's local frame, Kay & Kajiya 1986), a sphere's `o − c` and
//! `‖o − c‖² − r²`. The result is the closest hit over all primitives, exactly as a brute-force
//! loop would find it.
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
//! **Stereo.** [`render_stereo`] traces the two views of a rectified pair row by row together:
//! with one pose per view and equal rotations, a pixel's left and right rays have the same
//! direction, and the sky radiance depends on the direction alone, so a right ray that meets
//! nothing reuses the left pixel's sky value when the left ray met nothing either (the same
//! pixels as two [`render_view`] calls, tested).
//!
//! **Speed.** On the project's 2-core machine, a quiet window, all outputs written:
//! 11.7 (`loop`) and 12.3 (`kitti00`) stereo frames/s over 100 frames at 1241x376, and 10.1
//! over all 1000 frames of `kitti00`. See docs/RESULTS.md ("Synthetic sequences") and
//! `ssp synth --bench`. In a callgrind profile of rendering, the primary rays' box tests and
//! shading take about half of the instructions and texture sampling (mip level choice and
//! bilinear lookups) about a fifth; the procedural patterns and the per-pixel finishing pass
//! (edge detection, noise) share the rest. Filtered
//! patterns are evaluated only where their factor is not exactly 0, and their divisions are
//! multiplications by reciprocals computed once per pixel. The row loops (primary rays and the
//! edge pass) exist twice: compiled for baseline x86-64 and for x86-64-v3 (AVX2, FMA, BMI,
//! SSE4.1 `roundsd`), chosen at run time by CPUID, with the tracer inlined into each; both give
//! the same bytes (tested). With the branch-free mirror addressing of the textures, this cut
//! the instructions of rendering by 14 % (callgrind, 12 `loop` frames, docs/RESULTS.md). Not tried: SIMD ray packets, f32 ray arithmetic.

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
/// Side of the square screen tiles primitives are binned to (pixels).
const TILE_PX: usize = 8;
/// A primitive with a bounding-box corner closer than this (camera z, metres) is binned to every
/// tile: its projected corners no longer bound its image.
const Z_NEAR_M: f64 = 0.05;
/// Margin around a projected bounding box (pixels): a pixel's rays start within ½ px of its
/// centre (edge sub-samples within 0.375 px), plus slack for rounding.
const BIN_MARGIN_PX: f64 = 1.0;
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
/// (Divisions are multiplications by reciprocals computed once per pixel or call.)
#[inline]
fn pulse(x: f64, period: f64, start: f64, width: f64, fw: Footprint) -> f64 {
    let inv_period = 1.0 / period;
    let integral = |y: f64| {
        let k = fast_floor(y * inv_period);
        let r = y - k * period;
        k * width + (r - start).clamp(0.0, width)
    };
    if fw.width < MIN_FOOTPRINT_M {
        let r = x.rem_euclid(period);
        return if r >= start && r < start + width {
            1.0
        } else {
            0.0
        };
    }
    ((integral(x + fw.half) - integral(x - fw.half)) * fw.inv).clamp(0.0, 1.0)
}

/// Smallest filter footprint (metres); below it patterns are point-sampled.
const MIN_FOOTPRINT_M: f64 = 1e-9;

/// A box-filter footprint `fw` with its half and reciprocal (of `max(fw, MIN_FOOTPRINT_M)`),
/// computed once per pixel for all the patterns filtered there.
#[derive(Debug, Clone, Copy)]
struct Footprint {
    width: f64,
    half: f64,
    inv: f64,
}

impl Footprint {
    #[inline]
    fn new(fw: f64) -> Self {
        let w = fw.max(MIN_FOOTPRINT_M);
        Self {
            width: fw,
            half: 0.5 * w,
            inv: 1.0 / w,
        }
    }
}

/// Box filter of the indicator of `[a, b]` over `[x − fw/2, x + fw/2]`.
#[inline]
fn band(x: f64, a: f64, b: f64, fw: Footprint) -> f64 {
    let lo = (x - fw.half).max(a);
    let hi = (x + fw.half).min(b);
    ((hi - lo) * fw.inv).clamp(0.0, 1.0)
}

#[inline]
fn lerp(a: f64, b: f64, t: f64) -> f64 {
    a + (b - a) * t
}

impl Tracer<'_> {
    #[inline(always)]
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
    #[inline(always)]
    fn albedo(&self, m: &Material, u: f64, v: f64, fw: f64) -> f64 {
        let base = self.tex_value(m, u, v, fw);
        let ff = Footprint::new(fw);
        match m.kind {
            MatKind::Plain => base,
            MatKind::Glass => base * 0.8,
            MatKind::Facade => {
                let [floor, spacing, ww, wh] = m.params.map(f64::from);
                // Each filtered pattern is evaluated only where its factor can matter: a
                // product with a factor that is exactly 0 is 0 (all factors are finite), so
                // skipping it leaves every value bit for bit the same.
                let upper = band(v, floor, f64::INFINITY, ff);
                let (cu, cv, fu, fv) = if upper > 0.0 {
                    let cv = pulse(v, floor, 0.45 * (floor - wh), wh, ff);
                    let cu = if cv != 0.0 {
                        pulse(u, spacing, 0.5 * (spacing - ww), ww, ff)
                    } else {
                        0.0
                    };
                    // Window frames: a thin lighter rim around the glass.
                    let fv = pulse(v, floor, 0.45 * (floor - wh) - 0.08, wh + 0.16, ff);
                    let fu = if fv != 0.0 {
                        pulse(u, spacing, 0.5 * (spacing - ww) - 0.08, ww + 0.16, ff)
                    } else {
                        0.0
                    };
                    (cu, cv, fu, fv)
                } else {
                    (0.0, 0.0, 0.0, 0.0)
                };
                // The ground floor has wide shop windows.
                let shop = if upper < 1.0 {
                    let b = band(v, 0.4, 0.75 * floor, ff);
                    if b != 0.0 {
                        b * pulse(u, spacing, 0.1 * spacing, 0.8 * spacing, ff)
                    } else {
                        0.0
                    }
                } else {
                    0.0
                };
                let glass_mask = upper * cu * cv + (1.0 - upper) * shop;
                let frame_mask = (upper * fu * fv - upper * cu * cv).max(0.0);
                // Glass: dark, with a reflection derived from the wall texture's value.
                let glass = 0.08 + 0.3 * (base / m.albedo.max(0.05) as f64 - 1.0).abs();
                let wall = base * (1.0 - frame_mask) + 0.85 * frame_mask;
                lerp(wall, glass, glass_mask)
            }
            MatKind::Fence => {
                let period = m.params[0] as f64;
                let slat = pulse(u, period, 0.0, 0.65 * period, ff);
                lerp(0.05, base, slat)
            }
            MatKind::Sign => {
                // u across the panel (centre 0), v height (panel 1.9..2.7, centre 2.3).
                let (x, y) = (u - m.offset[0] as f64, v - 2.3);
                let r = x.hypot(y);
                match m.params[0] as u32 {
                    0 => {
                        let ring = band(r, 0.27, 0.37, ff);
                        let bar = band(y, -0.05, 0.05, ff) * band(x, -0.2, 0.2, ff);
                        lerp(lerp(0.9, 0.2, ring), 0.15, bar * (1.0 - ring))
                    }
                    1 => {
                        // Triangle: inside if below the two slanted edges.
                        let edge = (y + 0.3) - (0.55 - 1.6 * x.abs());
                        let inside = band(-edge, 0.0, 1.0, ff) * band(y, -0.3, 0.4, ff);
                        let inner = band(-edge - 0.1, 0.0, 1.0, ff) * band(y, -0.2, 0.4, ff);
                        lerp(0.4, lerp(0.2, 0.9, inner), inside)
                    }
                    2 => {
                        let arrow = band(x, -0.06, 0.06, ff) * band(y, -0.25, 0.15, ff)
                            + band(y - 0.15 + 1.2 * x.abs(), 0.0, 0.12, ff) * band(y, 0.0, 0.3, ff);
                        lerp(0.25, 0.95, arrow.min(1.0))
                    }
                    _ => {
                        let stripes = pulse(x + y, 0.2, 0.0, 0.1, ff);
                        lerp(0.9, 0.15, stripes)
                    }
                }
            }
        }
    }

    /// Closest object hit along `o + t d` (`o` the view's centre, which the candidates' geometry
    /// holds) for `t ∈ (T_EPS, t_max)` among the candidates of the ray's screen tile (nearest
    /// depth bound first): (t, primitive, normal in G).
    #[inline(always)]
    fn intersect(
        &self,
        d: &Vec3,
        t_max: f64,
        candidates: &[Candidate],
        uv: [f32; 2],
    ) -> Option<(f64, u32, Vec3)> {
        let mut best: Option<(f64, u32, Vec3)> = None;
        let mut best_t = t_max;
        let mut cache = RayCache {
            axis: [f64::NAN, f64::NAN],
            ld: [0.0; 2],
            inv: [0.0; 2],
            inv_y: if d.y.abs() < 1e-15 { 0.0 } else { 1.0 / d.y },
        };
        for c in candidates {
            // `t` is the hit's camera depth, bounded below by the primitive's nearest corner:
            // nothing further down the list can beat the best hit.
            if c.z_lo >= best_t {
                break;
            }
            let r = &c.rect;
            if uv[0] < r[0] || uv[0] > r[2] || uv[1] < r[1] || uv[1] > r[3] {
                continue;
            }
            if let Some((t, n)) = Self::hit_candidate(c, d, best_t, &mut cache) {
                best_t = t;
                best = Some((t, c.prim, n));
            }
        }
        best
    }

    /// Ray–primitive test against a candidate's view-constant geometry (the ray starts at the
    /// view's centre): (t, outward normal in G) with `T_EPS < t < t_max`.
    #[inline(always)]
    fn hit_candidate(
        c: &Candidate,
        d: &Vec3,
        t_max: f64,
        cache: &mut RayCache,
    ) -> Option<(f64, Vec3)> {
        match c.geom {
            CandGeom::Box {
                axis,
                slab_lo,
                slab_hi,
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
                // Local axes: a = (ax, az), b = (−az, ax). The vertical slab first: it rejects
                // most rays that pass above low objects.
                let ld = [d.y, cache.ld[0], cache.ld[1]];
                let invs = [cache.inv_y, cache.inv[0], cache.inv[1]];
                let mut t_near = f64::NEG_INFINITY;
                let mut t_far = f64::INFINITY;
                let mut near_axis = 0usize;
                for k in 0..3 {
                    if ld[k].abs() < 1e-15 {
                        // Parallel to the slab: inside it or never.
                        if slab_lo[k] > 0.0 || slab_hi[k] < 0.0 {
                            return None;
                        }
                        continue;
                    }
                    let inv = invs[k];
                    let (mut ta, mut tb) = (slab_lo[k] * inv, slab_hi[k] * inv);
                    if ta > tb {
                        std::mem::swap(&mut ta, &mut tb);
                    }
                    if ta > t_near {
                        t_near = ta;
                        near_axis = k;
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
            CandGeom::Sphere { oc, c: cc, radius } => {
                let oc = Vec3::new(oc[0], oc[1], oc[2]);
                let a = d.norm_squared();
                let b = oc.dot(d);
                let disc = b * b - a * cc;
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

    /// Traces one ray; `pixel_angle` is the angle of one pixel (1/fx); `candidates` are the
    /// primitives binned to the ray's screen tile ([`ViewBins::at`]) and `uv` the ray's image
    /// point (pixels). `sky`, if given, is the radiance of the sky in direction `d` (known from
    /// another ray with the same direction), used instead of evaluating it.
    #[inline(always)]
    pub fn trace(
        &self,
        o: &Vec3,
        d: &Vec3,
        pixel_angle: f64,
        candidates: &[Candidate],
        uv: [f32; 2],
        sky: Option<f32>,
    ) -> Sample {
        let t_ground = if d.y < 0.0 { -o.y / d.y } else { f64::INFINITY };
        let hit = self.intersect(d, t_ground.min(FAR_M), candidates, uv);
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
            radiance: sky.unwrap_or_else(|| self.sky(&(d / d_norm), pixel_angle)),
            class: Class::Sky as u8,
            depth: 0.0,
            id: ID_SKY,
        }
    }

    /// Albedo and class of the ground at (x, z).
    #[inline(always)]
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
            let ff = Footprint::new(fw);
            let half = 0.5 * LINE_WIDTH_M;
            // The dash pattern only matters across the lane line (exactly 0 elsewhere).
            let across = band(d, LANE_LINE_M - half, LANE_LINE_M + half, ff);
            let lane = if across != 0.0 {
                across * pulse(s, DASH_PERIOD_M, 0.0, DASH_LENGTH_M, ff)
            } else {
                0.0
            };
            let edge = band(d, EDGE_LINE_M - half, EDGE_LINE_M + half, ff);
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
    #[inline(always)]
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

/// The primitives that may be hit by the rays of each screen tile of one view, nearest first.
///
/// Every primitive's world bounding box (a box's 8 corners, a sphere's enclosing cube) is
/// transformed into the camera (`p_c = R_g_cᵀ (p_g − t_g_c)`). As all corners lie in front of
/// the camera, the projected corners' rectangle contains the primitive's image (perspective
/// projection keeps convex hulls), and the nearest corner depth `z_lo` bounds the depth of any
/// hit from below. The primitive is appended to the tiles its rectangle (grown by
/// [`BIN_MARGIN_PX`]) overlaps and whose rays' image points (grown likewise) are not wholly
/// outside one edge of the convex hull of the projected corners (a separating axis; the hull is
/// the primitive's exact image), in increasing `z_lo`; a primitive reaching closer than
/// [`Z_NEAR_M`] goes to every tile, one wholly behind the camera or beyond [`FAR_M`] to none.
/// The result equals testing every primitive (no hit is missed); building the bins (a few
/// hundred primitives × 8 corners) costs ≈ 1 % of a view (perf profile of this session).
#[derive(Debug, Clone)]
pub struct ViewBins {
    tiles_x: usize,
    starts: Vec<u32>,
    items: Vec<Candidate>,
}

/// View-constant geometry of a candidate for rays from the view's centre `o`.
#[derive(Debug, Clone, Copy)]
enum CandGeom {
    /// A box in its local frame (`y`, along `a = axis`, along `b = (−az, ax)`): the slab bounds
    /// minus the local ray origin, `lo_b − o_l` and `hi_b − o_l`, so that the slab entry and
    /// exit parameters are `(lo_b − o_l) / d_l` and `(hi_b − o_l) / d_l`.
    Box {
        axis: [f64; 2],
        slab_lo: [f64; 3],
        slab_hi: [f64; 3],
    },
    /// A sphere: `oc = o − centre`, `c = ‖oc‖² − r²` of the quadratic `a t² + 2 b t + c = 0`.
    Sphere { oc: [f64; 3], c: f64, radius: f64 },
}

/// A primitive binned to a tile.
#[derive(Debug, Clone, Copy)]
pub struct Candidate {
    /// Ray–primitive geometry for this view.
    geom: CandGeom,
    /// Lower bound of the camera depth of any hit (nearest bounding-box corner).
    z_lo: f64,
    /// Image rectangle `[u0, v0, u1, v1]` (pixels, grown by [`BIN_MARGIN_PX`]) outside which
    /// no ray hits the primitive.
    rect: [f32; 4],
    /// Primitive index.
    prim: u32,
}

impl ViewBins {
    /// Bins the primitives of `world` for camera `cam` at pose `T_g_c`.
    pub fn build(world: &World, cam: &PinholeCamera, T_g_c: &Se3) -> Self {
        let (w, h) = (cam.width as usize, cam.height as usize);
        let tiles_x = w.div_ceil(TILE_PX).max(1);
        let tiles_y = h.div_ceil(TILE_PX).max(1);
        let R_c_g = T_g_c.rotation.transpose();
        let t_g_c = T_g_c.translation;
        // (candidate, its range in `tile_ids`)
        let mut spans: Vec<(Candidate, std::ops::Range<usize>)> =
            Vec::with_capacity(world.prims.len());
        // Tiles each candidate is binned to, span after span.
        let mut tile_ids: Vec<u32> = Vec::new();
        for (k, prim) in world.prims.iter().enumerate() {
            let corners = bounding_corners(&prim.shape);
            let mut z_lo = f64::INFINITY;
            let mut z_hi = f64::NEG_INFINITY;
            let mut uv_lo = [f64::INFINITY; 2];
            let mut uv_hi = [f64::NEG_INFINITY; 2];
            let mut uv = [[0.0f64; 2]; 8];
            for (p_g, q) in corners.iter().zip(uv.iter_mut()) {
                let p_c = R_c_g * (p_g - t_g_c);
                z_lo = z_lo.min(p_c.z);
                z_hi = z_hi.max(p_c.z);
                if p_c.z > 0.0 {
                    let u = cam.fx * p_c.x / p_c.z + cam.cx;
                    let v = cam.fy * p_c.y / p_c.z + cam.cy;
                    uv_lo = [uv_lo[0].min(u), uv_lo[1].min(v)];
                    uv_hi = [uv_hi[0].max(u), uv_hi[1].max(v)];
                    *q = [u, v];
                }
            }
            if z_hi <= T_EPS || z_lo >= FAR_M {
                continue;
            }
            let first = tile_ids.len();
            let rect = if z_lo < Z_NEAR_M {
                let all = f32::INFINITY;
                tile_ids.extend(0..(tiles_x * tiles_y) as u32);
                [-all, -all, all, all]
            } else {
                let x0 = uv_lo[0] - BIN_MARGIN_PX;
                let y0 = uv_lo[1] - BIN_MARGIN_PX;
                let x1 = uv_hi[0] + BIN_MARGIN_PX;
                let y1 = uv_hi[1] + BIN_MARGIN_PX;
                if x1 < 0.0 || y1 < 0.0 || x0 > (w - 1) as f64 || y0 > (h - 1) as f64 {
                    continue;
                }
                let px = |x: f64, n: usize| (x.max(0.0) as usize).min(n - 1) / TILE_PX;
                let (tx0, ty0, tx1, ty1) = (px(x0, w), px(y0, h), px(x1, w), px(y1, h));
                // Every corner is in front of the camera: the image is the convex hull of the
                // projected corners, and a tile that hull misses needs no test.
                let hull = ConvexHull::new(&uv);
                for ty in ty0..=ty1 {
                    for tx in tx0..=tx1 {
                        if hull.may_touch(&tile_rect(tx, ty)) {
                            tile_ids.push((ty * tiles_x + tx) as u32);
                        }
                    }
                }
                [x0 as f32, y0 as f32, x1 as f32, y1 as f32]
            };
            let c = Candidate {
                geom: candidate_geometry(&prim.shape, &t_g_c),
                z_lo,
                rect,
                prim: k as u32,
            };
            spans.push((c, first..tile_ids.len()));
        }
        spans.sort_by(|a, b| a.0.z_lo.total_cmp(&b.0.z_lo).then(a.0.prim.cmp(&b.0.prim)));
        let mut counts = vec![0u32; tiles_x * tiles_y + 1];
        for &t in &tile_ids {
            counts[t as usize + 1] += 1;
        }
        for i in 1..counts.len() {
            counts[i] += counts[i - 1];
        }
        let starts = counts;
        let mut fill = starts.clone();
        let mut items = Vec::new();
        if let Some(first) = spans.first() {
            items.resize(starts[starts.len() - 1] as usize, first.0);
        }
        for (cand, range) in &spans {
            for &t in &tile_ids[range.clone()] {
                let c = t as usize;
                items[fill[c] as usize] = *cand;
                fill[c] += 1;
            }
        }
        Self {
            tiles_x,
            starts,
            items,
        }
    }

    /// Candidates of pixel `(x, y)` (nearest depth bound first).
    #[inline]
    pub fn at(&self, x: usize, y: usize) -> &[Candidate] {
        let c = (y / TILE_PX) * self.tiles_x + x / TILE_PX;
        &self.items[self.starts[c] as usize..self.starts[c + 1] as usize]
    }
}

/// Image rectangle `[u0, v0, u1, v1]` (pixels) of the points that rays of tile `(tx, ty)` pass
/// through (pixel centres ± ½ px), grown by [`BIN_MARGIN_PX`].
fn tile_rect(tx: usize, ty: usize) -> [f64; 4] {
    let grow = 0.5 + BIN_MARGIN_PX;
    let (x0, y0) = ((tx * TILE_PX) as f64, (ty * TILE_PX) as f64);
    let last = (TILE_PX - 1) as f64;
    [x0 - grow, y0 - grow, x0 + last + grow, y0 + last + grow]
}

/// Convex hull of (up to) 8 image points, counter-clockwise in (u, v) (Andrew's monotone
/// chain, 1979): the interior lies where `cross(q − p, x − p) ≥ 0` for every edge `p → q`.
struct ConvexHull {
    pts: [[f64; 2]; 16],
    n: usize,
}

/// `cross(b − a, c − a)`: positive when `a → b → c` turns counter-clockwise.
#[inline]
fn cross(a: &[f64; 2], b: &[f64; 2], c: &[f64; 2]) -> f64 {
    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
}

impl ConvexHull {
    fn new(points: &[[f64; 2]; 8]) -> Self {
        let mut p = *points;
        p.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
        let mut pts = [[0.0f64; 2]; 16];
        let mut n = 0usize;
        // Lower chain left to right, then upper chain right to left.
        for pass in 0..2 {
            let floor = n;
            for i in 0..p.len() {
                let q = if pass == 0 { p[i] } else { p[p.len() - 1 - i] };
                while n >= floor + 2 && cross(&pts[n - 2], &pts[n - 1], &q) <= 0.0 {
                    n -= 1;
                }
                pts[n] = q;
                n += 1;
            }
            // The last point of a chain starts the next one.
            n -= 1;
        }
        Self { pts, n: n.max(1) }
    }

    /// False only if the rectangle `[u0, v0, u1, v1]` lies wholly outside one hull edge (a
    /// separating axis), i.e. no point of it is in the hull.
    fn may_touch(&self, r: &[f64; 4]) -> bool {
        let corners = [[r[0], r[1]], [r[2], r[1]], [r[2], r[3]], [r[0], r[3]]];
        for i in 0..self.n {
            let (a, b) = (&self.pts[i], &self.pts[(i + 1) % self.n]);
            if corners.iter().all(|c| cross(a, b, c) < 0.0) {
                return false;
            }
        }
        true
    }
}

/// The view-constant part of the ray–primitive tests for rays from `o`.
fn candidate_geometry(shape: &Shape, o: &Vec3) -> CandGeom {
    match *shape {
        Shape::Box {
            centre,
            axis,
            half,
            y0,
            y1,
        } => {
            let (rx, rz) = (o.x - centre[0], o.z - centre[1]);
            let lo = [
                o.y,
                rx * axis[0] + rz * axis[1],
                -rx * axis[1] + rz * axis[0],
            ];
            let lo_b = [y0, -half[0], -half[1]];
            let hi_b = [y1, half[0], half[1]];
            CandGeom::Box {
                axis,
                slab_lo: [0, 1, 2].map(|k| lo_b[k] - lo[k]),
                slab_hi: [0, 1, 2].map(|k| hi_b[k] - lo[k]),
            }
        }
        Shape::Sphere { centre, radius } => {
            let oc = Vec3::new(o.x - centre[0], o.y - centre[1], o.z - centre[2]);
            CandGeom::Sphere {
                oc: [oc.x, oc.y, oc.z],
                c: oc.norm_squared() - radius * radius,
                radius,
            }
        }
    }
}

/// The 8 corners of a primitive's bounding box in G.
fn bounding_corners(shape: &Shape) -> [Vec3; 8] {
    let mut out = [Vec3::zeros(); 8];
    match *shape {
        Shape::Box {
            centre,
            axis,
            half,
            y0,
            y1,
        } => {
            for (i, c) in out.iter_mut().enumerate() {
                let sa = if i & 1 == 0 { -half[0] } else { half[0] };
                let sb = if i & 2 == 0 { -half[1] } else { half[1] };
                let y = if i & 4 == 0 { y0 } else { y1 };
                // Local axes a = (ax, az), b = (−az, ax).
                *c = Vec3::new(
                    centre[0] + sa * axis[0] - sb * axis[1],
                    y,
                    centre[1] + sa * axis[1] + sb * axis[0],
                );
            }
        }
        Shape::Sphere { centre, radius } => {
            for (i, c) in out.iter_mut().enumerate() {
                let s = |bit: usize| if i & bit == 0 { -radius } else { radius };
                *c = Vec3::new(centre[0] + s(1), centre[1] + s(2), centre[2] + s(4));
            }
        }
    }
    out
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
    let view = ViewSetup::new(tracer, cam, poses_g_c);
    let mut first = Primary::new(cam, opt.ground_truth);
    first
        .rows_mut(cam.width as usize)
        .enumerate()
        .for_each(|(y, mut row)| view.primary_row(y, &mut row, None));
    view.finish(&first, opt)
}

/// Renders a rectified stereo pair: left from `poses_l` with `opt_l`, right from `poses_r` with
/// `opt_r` (as two [`render_view`] calls would, with the same pixels).
///
/// The two views are traced row by row together so that the right view reuses the left one's
/// sky: the sky radiance is a function of the ray direction alone, and when both views have one
/// pose with the same rotation (a rectified pair: the right camera is the left one translated
/// along its x axis) a pixel's two rays have the same direction bit for bit. A right ray that
/// meets nothing takes the left pixel's sky value when the left ray met nothing either.
pub fn render_stereo(
    tracer: &Tracer,
    cam: &PinholeCamera,
    poses_l: &[Se3],
    opt_l: &ViewOptions,
    poses_r: &[Se3],
    opt_r: &ViewOptions,
) -> (View, View) {
    let share_sky =
        poses_l.len() == 1 && poses_r.len() == 1 && poses_l[0].rotation == poses_r[0].rotation;
    let (left, right) = rayon::join(
        || ViewSetup::new(tracer, cam, poses_l),
        || ViewSetup::new(tracer, cam, poses_r),
    );
    let w = cam.width as usize;
    let mut first_l = Primary::new(cam, opt_l.ground_truth);
    let mut first_r = Primary::new(cam, opt_r.ground_truth);
    first_l
        .rows_mut(w)
        .zip(first_r.rows_mut(w))
        .enumerate()
        .for_each(|(y, (mut row_l, mut row_r))| {
            left.primary_row(y, &mut row_l, None);
            let sky = share_sky.then_some((&*row_l.id, &*row_l.rad));
            right.primary_row(y, &mut row_r, sky);
        });
    rayon::join(
        || left.finish(&first_l, opt_l),
        || right.finish(&first_r, opt_r),
    )
}

/// What the primary rays of a view saw, per pixel (row-major).
struct Primary {
    radiance: Vec<f32>,
    ids: Vec<u32>,
    /// Class ids and depths (empty without ground truth).
    semantic: Vec<u8>,
    depth_mm: Vec<u16>,
}

/// One row of a [`Primary`].
struct PrimaryRow<'a> {
    rad: &'a mut [f32],
    id: &'a mut [u32],
    sem: &'a mut [u8],
    dep: &'a mut [u16],
}

impl Primary {
    fn new(cam: &PinholeCamera, ground_truth: bool) -> Self {
        let n = cam.width as usize * cam.height as usize;
        let gt = if ground_truth { n } else { 0 };
        Self {
            radiance: vec![0.0; n],
            ids: vec![0; n],
            semantic: vec![0; gt],
            depth_mm: vec![0; gt],
        }
    }

    /// The rows, in parallel (without ground truth, rows get empty class and depth slices).
    fn rows_mut(&mut self, w: usize) -> impl IndexedParallelIterator<Item = PrimaryRow<'_>> + '_ {
        let rows = self
            .radiance
            .par_chunks_mut(w)
            .zip(self.ids.par_chunks_mut(w));
        if self.semantic.is_empty() {
            rayon::iter::Either::Left(rows.map(|(rad, id)| PrimaryRow {
                rad,
                id,
                sem: &mut [],
                dep: &mut [],
            }))
        } else {
            let gt = self
                .semantic
                .par_chunks_mut(w)
                .zip(self.depth_mm.par_chunks_mut(w));
            rayon::iter::Either::Right(rows.zip(gt).map(|((rad, id), (sem, dep))| PrimaryRow {
                rad,
                id,
                sem,
                dep,
            }))
        }
    }
}

/// Whether [`has_x86_64_v3`] may choose the x86-64-v3 copy of the tracer (on by default;
/// [`use_fast_copy`] turns it off, e.g. for a test that compares the two copies).
static FAST_COPY: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Allows (default) or forbids the x86-64-v3 copy of the tracer; both copies give the same
/// pixels, so this only changes the speed.
pub fn use_fast_copy(allowed: bool) {
    FAST_COPY.store(allowed, std::sync::atomic::Ordering::Relaxed);
}

/// Whether the CPU has the x86-64-v3 features the tracer's fast copy is compiled for (std
/// caches the CPUID answer, so this is a few loads).
#[cfg(target_arch = "x86_64")]
#[inline]
fn has_x86_64_v3() -> bool {
    FAST_COPY.load(std::sync::atomic::Ordering::Relaxed)
        && is_x86_feature_detected!("avx2")
        && is_x86_feature_detected!("fma")
        && is_x86_feature_detected!("bmi1")
        && is_x86_feature_detected!("bmi2")
        && is_x86_feature_detected!("lzcnt")
        && is_x86_feature_detected!("popcnt")
        && is_x86_feature_detected!("sse4.2")
}

/// Per-view constants: poses, their tile bins and the camera-frame ray directions.
struct ViewSetup<'a> {
    tracer: &'a Tracer<'a>,
    cam: &'a PinholeCamera,
    poses_g_c: &'a [Se3],
    bins: Vec<ViewBins>,
    /// `(u − cx)/fx` of each column's pixel centres.
    col_x: Vec<f64>,
}

impl<'a> ViewSetup<'a> {
    fn new(tracer: &'a Tracer<'a>, cam: &'a PinholeCamera, poses_g_c: &'a [Se3]) -> Self {
        let bins = poses_g_c
            .iter()
            .map(|T| ViewBins::build(tracer.world, cam, T))
            .collect();
        let col_x = (0..cam.width as usize)
            .map(|x| (x as f64 - cam.cx) / cam.fx)
            .collect();
        Self {
            tracer,
            cam,
            poses_g_c,
            bins,
            col_x,
        }
    }

    /// Ray `(o, d)` of pose `T` through image point `(u, v)`.
    #[inline]
    fn ray(&self, T: &Se3, u: f64, v: f64) -> (Vec3, Vec3) {
        let cam = self.cam;
        let d_c = Vec3::new((u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0);
        (T.translation, T.rotation * d_c)
    }

    /// Traces the pixel centres of row `y`. `sky`: ids and radiances of the same row of a view
    /// whose rays have the same directions (see [`render_stereo`]), whose sky values are reused.
    ///
    /// Dispatches to a copy of the tracer compiled for x86-64-v3 (AVX2, FMA, BMI, SSE4.1's
    /// `roundsd` for the many floors) when the CPU has it ([`has_x86_64_v3`]); the baseline
    /// build stays portable. Both copies compute the same values: Rust never contracts `a·b + c`
    /// into an FMA on its own, and every operation is IEEE-exact in both instruction sets.
    fn primary_row(&self, y: usize, row: &mut PrimaryRow, sky: Option<(&[u32], &[f32])>) {
        #[cfg(target_arch = "x86_64")]
        if has_x86_64_v3() {
            // SAFETY: the CPU supports every feature `primary_row_v3` is compiled for.
            return unsafe { self.primary_row_v3(y, row, sky) };
        }
        self.primary_row_impl(y, row, sky)
    }

    /// [`Self::primary_row_impl`] compiled for x86-64-v3.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma,bmi1,bmi2,lzcnt,popcnt,sse4.1,sse4.2")]
    fn primary_row_v3(&self, y: usize, row: &mut PrimaryRow, sky: Option<(&[u32], &[f32])>) {
        self.primary_row_impl(y, row, sky)
    }

    #[inline(always)]
    fn primary_row_impl(&self, y: usize, row: &mut PrimaryRow, sky: Option<(&[u32], &[f32])>) {
        let cam = self.cam;
        let pixel_angle = 1.0 / cam.fx;
        let mid = self.poses_g_c.len() / 2;
        let blur = self.poses_g_c.len() as f32;
        let row_y = (y as f64 - cam.cy) / cam.fy;
        let T_mid = &self.poses_g_c[mid];
        for (x, &col_x) in self.col_x.iter().enumerate() {
            let d_c = Vec3::new(col_x, row_y, 1.0);
            let uv = [x as f32, y as f32];
            let (o, d) = (T_mid.translation, T_mid.rotation * d_c);
            let sky_value = sky.and_then(|(ids, rad)| (ids[x] == ID_SKY).then(|| rad[x]));
            let s = self
                .tracer
                .trace(&o, &d, pixel_angle, self.bins[mid].at(x, y), uv, sky_value);
            let mut acc = s.radiance;
            for (k, T) in self.poses_g_c.iter().enumerate() {
                if k != mid {
                    let (o, d) = (T.translation, T.rotation * d_c);
                    acc += self
                        .tracer
                        .trace(&o, &d, pixel_angle, self.bins[k].at(x, y), uv, None)
                        .radiance;
                }
            }
            row.rad[x] = acc / blur;
            row.id[x] = s.id;
            if !row.sem.is_empty() {
                row.sem[x] = s.class;
                let mm = s.depth * 1000.0 + 0.5;
                row.dep[x] = if s.depth > 0.0 && mm < MAX_DEPTH_MM + 0.5 {
                    mm as u16
                } else {
                    0
                };
            }
        }
    }

    /// Edge anti-aliasing, exposure, noise and conversion to 8 bits.
    fn finish(&self, first: &Primary, opt: &ViewOptions) -> View {
        let (w, h) = (self.cam.width as usize, self.cam.height as usize);
        let mut grey = vec![0u8; w * h];
        grey.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            #[cfg(target_arch = "x86_64")]
            if has_x86_64_v3() {
                // SAFETY: the CPU supports every feature `finish_row_v3` is compiled for.
                return unsafe { self.finish_row_v3(first, opt, y, row) };
            }
            self.finish_row(first, opt, y, row)
        });
        View {
            grey,
            semantic: first.semantic.clone(),
            depth_mm: first.depth_mm.clone(),
        }
    }

    /// [`Self::finish_row`] compiled for x86-64-v3 (see [`Self::primary_row`]).
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma,bmi1,bmi2,lzcnt,popcnt,sse4.1,sse4.2")]
    fn finish_row_v3(&self, first: &Primary, opt: &ViewOptions, y: usize, row: &mut [u8]) {
        self.finish_row(first, opt, y, row)
    }

    /// Edge anti-aliasing, exposure, noise and conversion to 8 bits of row `y`.
    #[inline(always)]
    fn finish_row(&self, first: &Primary, opt: &ViewOptions, y: usize, row: &mut [u8]) {
        let w = self.cam.width as usize;
        let h = self.cam.height as usize;
        let pixel_angle = 1.0 / self.cam.fx;
        let blur = self.poses_g_c.len() as f32;
        let (ids, radiance) = (&first.ids, &first.radiance);
        {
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
                        for (T, b) in self.poses_g_c.iter().zip(&self.bins) {
                            let (u, v) = (x as f64 + dx, y as f64 + dy);
                            let (o, d) = self.ray(T, u, v);
                            let uv = [u as f32, v as f32];
                            acc += self
                                .tracer
                                .trace(&o, &d, pixel_angle, b.at(x, y), uv, None)
                                .radiance;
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
        }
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
        let f = Footprint::new;
        // Period 1, pulse on [0.25, 0.75): average over a whole period is 0.5.
        assert!((pulse(0.3, 1.0, 0.25, 0.5, f(1.0)) - 0.5).abs() < 1e-12);
        assert!((pulse(0.5, 1.0, 0.25, 0.5, f(0.1)) - 1.0).abs() < 1e-12);
        assert!((pulse(0.0, 1.0, 0.25, 0.5, f(0.1))).abs() < 1e-12);
        // Half the footprint inside: 0.5.
        assert!((pulse(0.25, 1.0, 0.25, 0.5, f(0.1)) - 0.5).abs() < 1e-9);
        assert!((band(1.0, 0.0, 1.0, f(0.2)) - 0.5).abs() < 1e-12);
        // A point footprint samples the pattern.
        assert_eq!(pulse(0.3, 1.0, 0.25, 0.5, f(0.0)), 1.0);
        assert_eq!(pulse(0.8, 1.0, 0.25, 0.5, f(0.0)), 0.0);
        assert!((gaussian(splitmix(3)) as f64).abs() < 4.0);
    }

    #[test]
    fn hull_rejects_only_rectangles_outside_it() {
        // A diamond |u − 10| + |v − 10| ≤ 5 given as 8 points (with repeats and an inner one).
        let pts = [
            [15.0, 10.0],
            [10.0, 15.0],
            [5.0, 10.0],
            [10.0, 5.0],
            [10.0, 10.0],
            [15.0, 10.0],
            [12.0, 10.0],
            [10.0, 5.0],
        ];
        let hull = ConvexHull::new(&pts);
        assert_eq!(hull.n, 4);
        // Inside, straddling an edge, and containing the whole diamond.
        assert!(hull.may_touch(&[9.0, 9.0, 11.0, 11.0]));
        assert!(hull.may_touch(&[12.0, 12.0, 14.0, 14.0]));
        assert!(hull.may_touch(&[0.0, 0.0, 20.0, 20.0]));
        // Inside the bounding rectangle [5, 15]² but beyond the diamond's corner edge.
        assert!(!hull.may_touch(&[13.5, 13.5, 15.0, 15.0]));
        assert!(!hull.may_touch(&[5.0, 5.0, 6.0, 6.0]));
        // Degenerate hulls (a segment, a point) never reject a rectangle through them.
        let seg = ConvexHull::new(&[
            [0.0, 0.0],
            [4.0, 4.0],
            [2.0, 2.0],
            [0.0, 0.0],
            [1.0, 1.0],
            [3.0, 3.0],
            [4.0, 4.0],
            [2.0, 2.0],
        ]);
        assert!(seg.may_touch(&[1.5, 1.5, 2.5, 2.5]));
        assert!(!seg.may_touch(&[3.0, 0.0, 4.0, 1.0]));
        let point = ConvexHull::new(&[[1.0, 1.0]; 8]);
        assert!(point.may_touch(&[0.0, 0.0, 2.0, 2.0]));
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
