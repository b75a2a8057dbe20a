//! Summary statistics of an error vector, with evo 1.38.1's definitions
//! (`evo.core.metrics.PE.get_statistic`):
//!
//! - `rmse = sqrt(Σ eᵢ² / n)`, `sse = Σ eᵢ²`, `mean = Σ eᵢ / n`
//! - `median`: the middle value, or the mean of the two middle values for even `n` (numpy)
//! - `std`: population standard deviation `sqrt(Σ (eᵢ − mean)² / n)` (numpy ddof = 0)
//! - `min`, `max`, and `n` the number of errors.
//!
//! Also [`mean_std`] (population std) used for the across-runs summary.

use crate::{EvalError, Result};
use serde::Serialize;

/// Summary statistics of a set of errors.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Statistics {
    /// Root mean square.
    pub rmse: f64,
    /// Arithmetic mean.
    pub mean: f64,
    /// Median (numpy convention for even counts).
    pub median: f64,
    /// Population standard deviation (ddof = 0).
    pub std: f64,
    /// Minimum.
    pub min: f64,
    /// Maximum.
    pub max: f64,
    /// Sum of squared errors.
    pub sse: f64,
    /// Number of errors.
    pub n: usize,
}

impl Statistics {
    /// Statistics of `errors`; an empty or non-finite input is an error.
    pub fn from_errors(errors: &[f64]) -> Result<Self> {
        if errors.is_empty() {
            return Err(EvalError::Invalid(
                "no errors to summarise (empty error vector)".into(),
            ));
        }
        if let Some(index) = errors.iter().position(|e| !e.is_finite()) {
            return Err(EvalError::NonFinite {
                what: "pose error",
                index,
            });
        }
        let n = errors.len();
        let nf = n as f64;
        let sse: f64 = errors.iter().map(|e| e * e).sum();
        let (mean, std) = mean_std(errors)?;
        let mut sorted = errors.to_vec();
        sorted.sort_by(f64::total_cmp);
        let median = if n % 2 == 1 {
            sorted[n / 2]
        } else {
            0.5 * (sorted[n / 2 - 1] + sorted[n / 2])
        };
        Ok(Self {
            rmse: (sse / nf).sqrt(),
            mean,
            median,
            std,
            min: sorted[0],
            max: sorted[n - 1],
            sse,
            n,
        })
    }
}

/// Mean and population standard deviation (ddof = 0) of finite values.
pub fn mean_std(values: &[f64]) -> Result<(f64, f64)> {
    if values.is_empty() {
        return Err(EvalError::Invalid("mean of an empty set".into()));
    }
    if let Some(index) = values.iter().position(|e| !e.is_finite()) {
        return Err(EvalError::NonFinite {
            what: "value",
            index,
        });
    }
    let nf = values.len() as f64;
    let mean = values.iter().sum::<f64>() / nf;
    let var = values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / nf;
    Ok((mean, var.sqrt()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_numpy_definitions() {
        // numpy: e = [3, 1, 4, 1, 5, 9]; mean 3.8333333333333335, median 3.5,
        // std 2.733536577809454 (ddof 0), rmse sqrt(133/6) = 4.708148963941845.
        let s = Statistics::from_errors(&[3.0, 1.0, 4.0, 1.0, 5.0, 9.0]).unwrap();
        assert!((s.mean - 3.8333333333333335).abs() < 1e-15);
        assert_eq!(s.median, 3.5);
        assert!((s.std - 2.733536577809454).abs() < 1e-14);
        assert!((s.rmse - 4.708148963941845).abs() < 1e-14);
        assert_eq!((s.min, s.max, s.sse, s.n), (1.0, 9.0, 133.0, 6));
        let odd = Statistics::from_errors(&[2.0, 7.0, 1.0]).unwrap();
        assert_eq!(odd.median, 2.0);
    }

    #[test]
    fn empty_and_nan_are_errors() {
        assert!(matches!(
            Statistics::from_errors(&[]),
            Err(EvalError::Invalid(_))
        ));
        assert!(matches!(
            Statistics::from_errors(&[1.0, f64::NAN]),
            Err(EvalError::NonFinite { index: 1, .. })
        ));
    }
}
