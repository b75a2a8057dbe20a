//! Kruskal–Wallis H-test (tie-corrected, as `scipy.stats.kruskal`) and the chi-square survival
//! function it needs.
//!
//! For k groups with nᵢ values each (N in total), all values are ranked together (ties get the
//! mean of their ranks); with Rᵢ the rank sum of group i:
//! `H = 12 / (N (N + 1)) · Σ Rᵢ² / nᵢ − 3 (N + 1)`, corrected for ties by
//! `C = 1 − Σ (t³ − t) / (N³ − N)` over the tie groups of size t: `H ← H / C`.
//! The p-value is the chi-square survival function with k − 1 degrees of freedom,
//! `p = Q((k − 1)/2, H/2)`, Q the regularised upper incomplete gamma function.
//!
//! Q is written here by hand (series for x < a + 1, Lentz continued fraction otherwise, log-Γ
//! by the Lanczos approximation with g = 7, 9 terms) instead of pulling in `statrs`: it is ~60
//! lines, and `statrs` would bring a second `nalgebra` version into the workspace. Accuracy is
//! ~1e-14 relative for the arguments met here (checked against scipy in the tests).

use crate::{EvalError, Result};

/// Convergence threshold of the series / continued fraction (relative).
const GAMMA_EPS: f64 = 1e-16;
/// Iteration cap of the series / continued fraction.
const GAMMA_MAX_ITER: usize = 10_000;
/// Smallest representable magnitude guard for Lentz's method.
const LENTZ_TINY: f64 = 1e-300;
/// Lanczos approximation parameter g and coefficients (g = 7, n = 9; Godfrey's values).
const LANCZOS_G: f64 = 7.0;
const LANCZOS_COEF: [f64; 9] = [
    0.999_999_999_999_809_9,
    676.520_368_121_885_1,
    -1_259.139_216_722_402_8,
    771.323_428_777_653_1,
    -176.615_029_162_140_6,
    12.507_343_278_686_905,
    -0.138_571_095_265_720_12,
    9.984_369_578_019_572e-6,
    1.505_632_735_149_311_6e-7,
];

/// ln Γ(x) for x > 0 (Lanczos; reflection is not needed for the positive arguments used here).
pub fn ln_gamma(x: f64) -> f64 {
    if x < 0.5 {
        // Γ(x) Γ(1 − x) = π / sin(πx)
        let pi = std::f64::consts::PI;
        return (pi / (pi * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = LANCZOS_COEF[0];
    let t = x + LANCZOS_G + 0.5;
    for (i, c) in LANCZOS_COEF.iter().enumerate().skip(1) {
        a += c / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// Regularised upper incomplete gamma function Q(a, x) = Γ(a, x) / Γ(a), a > 0, x ≥ 0.
pub fn gamma_q(a: f64, x: f64) -> Result<f64> {
    let valid = a > 0.0 && a.is_finite() && x >= 0.0; // false for NaN too
    if !valid {
        return Err(EvalError::Invalid(format!(
            "gamma_q: need a > 0 and x >= 0, got a = {a}, x = {x}"
        )));
    }
    if x == 0.0 {
        return Ok(1.0);
    }
    if x.is_infinite() {
        return Ok(0.0);
    }
    let log_prefactor = -x + a * x.ln() - ln_gamma(a);
    if x < a + 1.0 {
        // P(a, x) = e^{−x} x^a / Γ(a + 1) · Σ_n x^n / ((a + 1)…(a + n))
        let mut term = 1.0 / a;
        let mut sum = term;
        let mut ap = a;
        for _ in 0..GAMMA_MAX_ITER {
            ap += 1.0;
            term *= x / ap;
            sum += term;
            if term.abs() < sum.abs() * GAMMA_EPS {
                return Ok((1.0 - sum * log_prefactor.exp()).clamp(0.0, 1.0));
            }
        }
        Err(EvalError::Invalid(format!(
            "gamma_q series did not converge (a = {a}, x = {x})"
        )))
    } else {
        // Q(a, x) = e^{−x} x^a / Γ(a) · 1/(x + 1 − a − 1·(1 − a)/(x + 3 − a − …)) (modified Lentz)
        let mut b = x + 1.0 - a;
        let mut c = 1.0 / LENTZ_TINY;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..GAMMA_MAX_ITER {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < LENTZ_TINY {
                d = LENTZ_TINY;
            }
            c = b + an / c;
            if c.abs() < LENTZ_TINY {
                c = LENTZ_TINY;
            }
            d = 1.0 / d;
            let delta = d * c;
            h *= delta;
            if (delta - 1.0).abs() < GAMMA_EPS {
                return Ok((log_prefactor.exp() * h).clamp(0.0, 1.0));
            }
        }
        Err(EvalError::Invalid(format!(
            "gamma_q continued fraction did not converge (a = {a}, x = {x})"
        )))
    }
}

/// Chi-square survival function P(X > x) with `dof` degrees of freedom.
pub fn chi2_sf(x: f64, dof: usize) -> Result<f64> {
    if dof == 0 {
        return Err(EvalError::Invalid(
            "chi-square with 0 degrees of freedom".into(),
        ));
    }
    gamma_q(dof as f64 / 2.0, x.max(0.0) / 2.0)
}

/// Result of the Kruskal–Wallis test.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct KruskalWallis {
    /// The tie-corrected H statistic.
    pub h: f64,
    /// p-value (chi-square with k − 1 degrees of freedom).
    pub p_value: f64,
    /// Degrees of freedom k − 1.
    pub dof: usize,
}

/// Kruskal–Wallis H-test of two or more groups, tie-corrected like `scipy.stats.kruskal`.
pub fn kruskal_wallis(groups: &[&[f64]]) -> Result<KruskalWallis> {
    if groups.len() < 2 {
        return Err(EvalError::Invalid(format!(
            "Kruskal-Wallis needs at least 2 groups, got {}",
            groups.len()
        )));
    }
    if let Some(i) = groups.iter().position(|g| g.is_empty()) {
        return Err(EvalError::Invalid(format!(
            "Kruskal-Wallis: group {i} is empty"
        )));
    }
    let mut all: Vec<(f64, usize)> = Vec::new();
    for (gi, g) in groups.iter().enumerate() {
        for (index, &v) in g.iter().enumerate() {
            if !v.is_finite() {
                return Err(EvalError::NonFinite {
                    what: "Kruskal-Wallis value",
                    index,
                });
            }
            all.push((v, gi));
        }
    }
    all.sort_by(|a, b| a.0.total_cmp(&b.0));
    let n = all.len();
    let nf = n as f64;
    let mut rank_sums = vec![0.0; groups.len()];
    let mut tie_sum = 0.0;
    let mut i = 0;
    while i < n {
        let mut j = i + 1;
        while j < n && all[j].0 == all[i].0 {
            j += 1;
        }
        // Ranks i+1..=j share their mean.
        let rank = 0.5 * ((i + 1) + j) as f64;
        for item in &all[i..j] {
            rank_sums[item.1] += rank;
        }
        let t = (j - i) as f64;
        tie_sum += t * t * t - t;
        i = j;
    }
    let correction = 1.0 - tie_sum / (nf * nf * nf - nf);
    if correction <= 0.0 {
        return Err(EvalError::Invalid(
            "Kruskal-Wallis: all values are identical".into(),
        ));
    }
    let h0: f64 = rank_sums
        .iter()
        .zip(groups)
        .map(|(r, g)| r * r / g.len() as f64)
        .sum::<f64>()
        * 12.0
        / (nf * (nf + 1.0))
        - 3.0 * (nf + 1.0);
    let h = h0 / correction;
    let dof = groups.len() - 1;
    Ok(KruskalWallis {
        h,
        p_value: chi2_sf(h, dof)?,
        dof,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rel(a: f64, b: f64) -> f64 {
        (a - b).abs() / b.abs()
    }

    #[test]
    fn chi2_sf_matches_scipy() {
        // scipy.stats.chi2.sf(x, df)
        let cases = [
            (3.0, 1, 0.08326451666355042),
            (0.5, 2, 0.7788007830714049),
            (10.0, 3, 0.01856613546304325),
            (25.0, 4, 5.0309817823062075e-05),
            (1.2, 5, 0.9448773650021219),
            (60.0, 2, 9.357622968840163e-14),
        ];
        for (x, k, want) in cases {
            let got = chi2_sf(x, k).unwrap();
            assert!(rel(got, want) < 1e-12, "x {x} k {k}: {got} vs {want}");
        }
    }

    #[test]
    fn kruskal_matches_scipy() {
        // scipy.stats.kruskal([1, 2, 3, 4, 5], [2.5, 3.5, 6, 7, 8])
        //   -> statistic 2.4545454545454533, pvalue 0.11718508719813842 (no ties)
        let r = kruskal_wallis(&[&[1.0, 2.0, 3.0, 4.0, 5.0], &[2.5, 3.5, 6.0, 7.0, 8.0]]).unwrap();
        assert!(rel(r.h, 2.4545454545454533) < 1e-12);
        assert!(rel(r.p_value, 0.11718508719813842) < 1e-10);
        assert_eq!(r.dof, 1);
        // Ties within and across groups:
        // scipy.stats.kruskal([1, 2, 2, 3, 3, 3], [3, 4, 4, 5], [1, 1, 5, 6, 6, 6, 7])
        //   -> statistic 4.4523510032944, pvalue 0.10794045984097043
        let r = kruskal_wallis(&[
            &[1.0, 2.0, 2.0, 3.0, 3.0, 3.0],
            &[3.0, 4.0, 4.0, 5.0],
            &[1.0, 1.0, 5.0, 6.0, 6.0, 6.0, 7.0],
        ])
        .unwrap();
        assert!(rel(r.h, 4.4523510032944) < 1e-12, "{r:?}");
        assert!(rel(r.p_value, 0.10794045984097043) < 1e-10, "{r:?}");
        assert_eq!(r.dof, 2);
    }

    #[test]
    fn kruskal_bad_inputs() {
        assert!(kruskal_wallis(&[&[1.0, 2.0]]).is_err());
        assert!(kruskal_wallis(&[&[1.0, 2.0], &[]]).is_err());
        assert!(kruskal_wallis(&[&[1.0, 1.0], &[1.0]]).is_err());
        assert!(kruskal_wallis(&[&[1.0, f64::NAN], &[2.0]]).is_err());
    }
}
