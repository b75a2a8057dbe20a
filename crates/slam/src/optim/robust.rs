//! Huber robust kernel on the squared error.
//!
//! With `s = χ² = rᵀ Ω r` and threshold `δ`: `ρ(s) = s` for `s ≤ δ²` and `ρ(s) = 2δ√s − δ²`
//! otherwise (g2o's `RobustKernelHuber`, which ORB-SLAM2 uses with `δ² = χ²₉₅`). Minimising
//! `Σ ρ(sᵢ)` by Gauss–Newton weights each observation's normal equations by `ρ'(s) = min(1, δ/√s)`
//! (iteratively reweighted least squares).

/// The Huber kernel with threshold `delta` on the (Mahalanobis) residual norm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Huber {
    /// Threshold on `√χ²` where the kernel turns from quadratic to linear.
    pub delta: f64,
}

impl Huber {
    /// A Huber kernel with threshold `delta` (on `√χ²`).
    pub fn new(delta: f64) -> Self {
        Self { delta }
    }

    /// `ρ(s)` for the squared error `s`.
    pub fn rho(&self, s: f64) -> f64 {
        let d2 = self.delta * self.delta;
        if s <= d2 {
            s
        } else {
            2.0 * self.delta * s.sqrt() - d2
        }
    }

    /// `ρ'(s)`, the IRLS weight for the squared error `s`.
    pub fn weight(&self, s: f64) -> f64 {
        if s <= self.delta * self.delta {
            1.0
        } else {
            self.delta / s.sqrt()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn huber_is_continuous_and_its_weight_is_the_derivative() {
        let h = Huber::new(5.991_f64.sqrt());
        let d2 = h.delta * h.delta;
        assert!((h.rho(d2 - 1e-9) - h.rho(d2 + 1e-9)).abs() < 1e-6);
        for s in [0.5, 3.0, 10.0, 100.0] {
            let eps = 1e-6;
            let fd = (h.rho(s + eps) - h.rho(s - eps)) / (2.0 * eps);
            assert!((fd - h.weight(s)).abs() < 1e-6, "s = {s}");
        }
        assert_eq!(h.rho(100.0), 2.0 * h.delta * 10.0 - d2);
    }
}
