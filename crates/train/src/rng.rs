//! Seeded random numbers: ChaCha8 streams derived from `(seed, stream)` so that every sample of
//! every step can be regenerated exactly (resuming a run regenerates the same batches), plus
//! the few distributions the recipes need.
//!
//! * Normal deviates by the Box–Muller transform `z = √(−2 ln u₁) cos(2π u₂)`.
//! * Truncated normal `N(μ, σ²)` restricted to `[μ − 2σ, μ + 2σ]` by rejection (TensorFlow's
//!   `truncated_normal`, which SuperPoint's homography sampler uses).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Truncation of the truncated normal, in standard deviations (TensorFlow's convention).
pub const TRUNCATION_SIGMAS: f64 = 2.0;

/// A ChaCha8 generator for `(seed, stream)`; different streams are independent.
pub fn stream_rng(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::seed_from_u64(seed);
    r.set_stream(stream);
    r
}

/// Stream id of sample `index` of step `step` (a bijection for `index < 2^20`).
pub fn sample_stream(step: u64, index: u64) -> u64 {
    (step << 20) | (index & 0xF_FFFF)
}

/// A standard normal deviate (Box–Muller).
pub fn normal<R: Rng + ?Sized>(rng: &mut R) -> f64 {
    let u1: f64 = rng.random::<f64>().max(f64::MIN_POSITIVE);
    let u2: f64 = rng.random::<f64>();
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// A deviate of `N(mean, std²)` truncated to `mean ± 2 std`.
pub fn truncated_normal<R: Rng + ?Sized>(rng: &mut R, mean: f64, std: f64) -> f64 {
    if std <= 0.0 {
        return mean;
    }
    loop {
        let z = normal(rng);
        if z.abs() <= TRUNCATION_SIGMAS {
            return mean + std * z;
        }
    }
}

/// Uniform in `[lo, hi)` (returns `lo` when the interval is empty).
pub fn uniform<R: Rng + ?Sized>(rng: &mut R, lo: f64, hi: f64) -> f64 {
    if hi <= lo {
        lo
    } else {
        rng.random_range(lo..hi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_reproducible_and_distinct() {
        let a: Vec<u32> = (0..4).map(|_| stream_rng(7, 3).random()).collect();
        let mut r1 = stream_rng(7, 3);
        let mut r2 = stream_rng(7, 3);
        let mut r3 = stream_rng(7, 4);
        let x1: u64 = r1.random();
        assert_eq!(x1, r2.random::<u64>());
        assert_ne!(x1, r3.random::<u64>());
        assert!(a.iter().all(|&v| v == a[0]));
    }

    #[test]
    fn truncated_normal_stays_within_two_sigmas_and_has_right_spread() {
        let mut r = stream_rng(1, 0);
        let n = 20_000;
        let xs: Vec<f64> = (0..n).map(|_| truncated_normal(&mut r, 1.0, 0.1)).collect();
        assert!(xs.iter().all(|x| (x - 1.0).abs() <= 0.2 + 1e-12));
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        // Variance of a normal truncated at ±2σ is 0.7737 σ².
        assert!((mean - 1.0).abs() < 0.003, "{mean}");
        assert!((var / 0.01 - 0.7737).abs() < 0.03, "{var}");
    }
}
