//! Small anti-aliased rasteriser for the Synthetic Shapes (own code, no drawing crate).
//!
//! Why not a crate: the shapes need only filled polygons, thick segments (as quadrilaterals) and
//! filled ellipses on a single grey channel, with exact control over the sub-pixel geometry so that
//! the corner labels sit exactly at the drawn corners; a ~150-line coverage rasteriser does that
//! and adds no dependency (`imageproc` and `tiny-skia` would bring RGBA canvases and their own
//! pixel-centre conventions).
//!
//! Coverage: each pixel (centre at integer coordinates, area `[x−½, x+½]×[y−½, y+½]`) is
//! sampled on a regular `S×S` grid (`S = 4`); the covered fraction `a` blends the colour,
//! `I ← (1 − a) I + a c`. Inside tests: even–odd crossing rule for polygons, the implicit
//! equation `(u/a)² + (v/b)² ≤ 1` in the rotated frame for ellipses. Gaussian blur is separable
//! with a kernel of radius `⌈3σ⌉`, borders replicated.

/// Sub-samples per pixel side.
const SUPERSAMPLE: usize = 4;
/// Gaussian kernel half-width in standard deviations.
const BLUR_SIGMAS: f64 = 3.0;

/// A grey image with values in `[0, 1]`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Canvas {
    /// Width.
    pub w: usize,
    /// Height.
    pub h: usize,
    /// Pixels.
    pub data: Vec<f32>,
}

impl Canvas {
    /// A canvas filled with `value`.
    pub fn new(w: usize, h: usize, value: f32) -> Self {
        Self {
            w,
            h,
            data: vec![value; w * h],
        }
    }

    /// Mean intensity.
    pub fn mean(&self) -> f32 {
        if self.data.is_empty() {
            return 0.0;
        }
        self.data.iter().sum::<f32>() / self.data.len() as f32
    }

    /// Fills the region `inside` (tested at sub-pixel samples) within the pixel bounding box
    /// `[x0, x1] × [y0, y1]` with `color`.
    fn fill_region(
        &mut self,
        bbox: (f64, f64, f64, f64),
        color: f32,
        inside: impl Fn(f64, f64) -> bool,
    ) {
        let (bx0, by0, bx1, by1) = bbox;
        if !(bx0.is_finite() && by0.is_finite() && bx1.is_finite() && by1.is_finite()) {
            return;
        }
        let x0 = (bx0.floor() - 1.0).max(0.0) as usize;
        let y0 = (by0.floor() - 1.0).max(0.0) as usize;
        let x1 = ((bx1.ceil() + 1.0).max(0.0) as usize).min(self.w.saturating_sub(1));
        let y1 = ((by1.ceil() + 1.0).max(0.0) as usize).min(self.h.saturating_sub(1));
        if x0 > x1 || y0 > y1 {
            return;
        }
        let s = SUPERSAMPLE as f64;
        let total = (SUPERSAMPLE * SUPERSAMPLE) as f32;
        for y in y0..=y1 {
            for x in x0..=x1 {
                let mut n = 0usize;
                for j in 0..SUPERSAMPLE {
                    let sy = y as f64 - 0.5 + (j as f64 + 0.5) / s;
                    for i in 0..SUPERSAMPLE {
                        let sx = x as f64 - 0.5 + (i as f64 + 0.5) / s;
                        if inside(sx, sy) {
                            n += 1;
                        }
                    }
                }
                if n > 0 {
                    let a = n as f32 / total;
                    let p = &mut self.data[y * self.w + x];
                    *p = (1.0 - a) * *p + a * color;
                }
            }
        }
    }

    /// Fills a polygon (even–odd rule).
    pub fn fill_polygon(&mut self, pts: &[(f64, f64)], color: f32) {
        if pts.len() < 3 {
            return;
        }
        let bbox = bbox_of(pts);
        self.fill_region(bbox, color, |x, y| point_in_polygon(pts, x, y));
    }

    /// Draws a segment of the given thickness as a filled rectangle.
    pub fn draw_segment(&mut self, a: (f64, f64), b: (f64, f64), thickness: f64, color: f32) {
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let len = (dx * dx + dy * dy).sqrt();
        if len <= f64::EPSILON {
            return;
        }
        let (nx, ny) = (-dy / len * thickness / 2.0, dx / len * thickness / 2.0);
        let quad = [
            (a.0 + nx, a.1 + ny),
            (b.0 + nx, b.1 + ny),
            (b.0 - nx, b.1 - ny),
            (a.0 - nx, a.1 - ny),
        ];
        self.fill_polygon(&quad, color);
    }

    /// Fills an ellipse of centre `c`, semi-axes `(a, b)`, rotated by `angle`.
    pub fn fill_ellipse(&mut self, c: (f64, f64), a: f64, b: f64, angle: f64, color: f32) {
        if a <= 0.0 || b <= 0.0 {
            return;
        }
        let r = a.max(b);
        let (s, co) = angle.sin_cos();
        self.fill_region((c.0 - r, c.1 - r, c.0 + r, c.1 + r), color, |x, y| {
            let (dx, dy) = (x - c.0, y - c.1);
            let u = co * dx + s * dy;
            let v = -s * dx + co * dy;
            (u / a).powi(2) + (v / b).powi(2) <= 1.0
        });
    }

    /// Separable Gaussian blur of standard deviation `sigma` (pixels); no-op for `sigma ≤ 0`.
    pub fn blur(&mut self, sigma: f64) {
        self.data = gaussian_blur(&self.data, self.w, self.h, sigma);
    }
}

/// Separable Gaussian blur of a `w x h` image (borders replicated).
pub fn gaussian_blur(img: &[f32], w: usize, h: usize, sigma: f64) -> Vec<f32> {
    if sigma <= 0.0 || w == 0 || h == 0 {
        return img.to_vec();
    }
    let r = (BLUR_SIGMAS * sigma).ceil() as isize;
    let k: Vec<f32> = (-r..=r)
        .map(|i| (-(i as f64).powi(2) / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let norm: f32 = k.iter().sum();
    let k: Vec<f32> = k.iter().map(|v| v / norm).collect();
    let mut tmp = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (j, kv) in k.iter().enumerate() {
                let sx = (x as isize + j as isize - r).clamp(0, w as isize - 1) as usize;
                acc += kv * img[y * w + sx];
            }
            tmp[y * w + x] = acc;
        }
    }
    let mut out = vec![0.0f32; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (j, kv) in k.iter().enumerate() {
                let sy = (y as isize + j as isize - r).clamp(0, h as isize - 1) as usize;
                acc += kv * tmp[sy * w + x];
            }
            out[y * w + x] = acc;
        }
    }
    out
}

/// Bounding box `(x0, y0, x1, y1)` of points.
pub fn bbox_of(pts: &[(f64, f64)]) -> (f64, f64, f64, f64) {
    pts.iter().fold(
        (
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        ),
        |(a, b, c, d), &(x, y)| (a.min(x), b.min(y), c.max(x), d.max(y)),
    )
}

/// Even–odd point-in-polygon test.
pub fn point_in_polygon(pts: &[(f64, f64)], x: f64, y: f64) -> bool {
    let mut inside = false;
    let n = pts.len();
    let mut j = n - 1;
    for i in 0..n {
        let (xi, yi) = pts[i];
        let (xj, yj) = pts[j];
        if (yi > y) != (yj > y) && x < (xj - xi) * (y - yi) / (yj - yi) + xi {
            inside = !inside;
        }
        j = i;
    }
    inside
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn square_coverage_is_exact_on_pixel_boundaries_and_half_on_edges() {
        let mut c = Canvas::new(10, 10, 0.0);
        // Square covering pixels 2..=5 fully, and half of column 6.
        c.fill_polygon(&[(1.5, 1.5), (6.0, 1.5), (6.0, 5.5), (1.5, 5.5)], 1.0);
        assert_eq!(c.data[3 * 10 + 3], 1.0);
        assert_eq!(c.data[3 * 10 + 6], 0.5);
        assert_eq!(c.data[3 * 10 + 7], 0.0);
        assert_eq!(c.data[8 * 10 + 3], 0.0);
        // Total mass = area (4.5 x 4).
        let mass: f32 = c.data.iter().sum();
        assert!((mass - 18.0).abs() < 1e-4, "{mass}");
    }

    #[test]
    fn ellipse_area_matches_pi_ab() {
        let mut c = Canvas::new(64, 64, 0.0);
        c.fill_ellipse((32.0, 32.0), 20.0, 10.0, 0.7, 1.0);
        let mass: f64 = c.data.iter().map(|&v| f64::from(v)).sum();
        let area = std::f64::consts::PI * 200.0;
        assert!((mass - area).abs() / area < 0.01, "{mass} vs {area}");
    }

    #[test]
    fn blur_preserves_mass_and_spreads() {
        let mut c = Canvas::new(21, 21, 0.0);
        c.data[10 * 21 + 10] = 1.0;
        c.blur(1.5);
        let mass: f32 = c.data.iter().sum();
        assert!((mass - 1.0).abs() < 1e-4);
        assert!(c.data[10 * 21 + 10] < 0.1);
        assert!((c.data[10 * 21 + 11] - c.data[10 * 21 + 9]).abs() < 1e-6);
    }
}
