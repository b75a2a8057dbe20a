//! Sub-pixel keypoint refinement by soft-argmax, as pytorch-superpoint's
//! `soft_argmax_points(patch_size=5)` used by the paper's evaluation.
//!
//! For an integer detection `(x₀, y₀)` and the detector heatmap `p` (probabilities after the
//! softmax and depth-to-space), the 5x5 patch around it (zero outside the image) is normalised
//! to `q = p / Σ p`; the reference then takes `softmax(log q) = q` and the expectation of the
//! position: `x* = Σ q(x, y) x`, `y* = Σ q(x, y) y`. The descriptors stay sampled at the integer
//! detections (the reference samples them before refining).

/// Half side of the soft-argmax window (5x5, pytorch-superpoint `patch_size = 5`).
pub const SOFT_ARGMAX_RADIUS: usize = 2;

/// Refines `points` (integer `(x, y)` detections, any score) on a row-major heatmap of
/// `width x height` with row stride `stride` (≥ width). Points whose window sums to 0 stay put.
pub fn soft_argmax_refine(
    heat: &[f32],
    stride: usize,
    width: usize,
    height: usize,
    points: &mut [[f64; 3]],
) {
    let r = SOFT_ARGMAX_RADIUS as i64;
    for p in points.iter_mut() {
        let (x0, y0) = (p[0].round() as i64, p[1].round() as i64);
        let (mut sw, mut sx, mut sy) = (0.0f64, 0.0f64, 0.0f64);
        for y in (y0 - r)..=(y0 + r) {
            for x in (x0 - r)..=(x0 + r) {
                if x < 0 || y < 0 || x >= width as i64 || y >= height as i64 {
                    continue;
                }
                let Some(&v) = heat.get(y as usize * stride + x as usize) else {
                    continue;
                };
                let v = f64::from(v.max(0.0));
                sw += v;
                sx += v * x as f64;
                sy += v * y as f64;
            }
        }
        if sw > 0.0 {
            p[0] = sx / sw;
            p[1] = sy / sw;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expectation_over_the_window() {
        // 10x10 heatmap: 0.6 at (4, 4), 0.2 at (5, 4) and 0.2 at (4, 6); 0.9 far away at (8, 8)
        // is outside the 5x5 window of (4, 4).
        let mut heat = vec![0.0f32; 100];
        heat[4 * 10 + 4] = 0.6;
        heat[4 * 10 + 5] = 0.2;
        heat[6 * 10 + 4] = 0.2;
        heat[8 * 10 + 8] = 0.9;
        let mut pts = [[4.0, 4.0, 0.6], [0.0, 0.0, 0.1]];
        soft_argmax_refine(&heat, 10, 10, 10, &mut pts);
        assert!((pts[0][0] - 4.2).abs() < 1e-6, "{:?}", pts[0]);
        assert!((pts[0][1] - 4.4).abs() < 1e-6, "{:?}", pts[0]);
        assert_eq!(pts[0][2], 0.6);
        // Empty window: unchanged.
        assert_eq!(pts[1], [0.0, 0.0, 0.1]);
    }
}
