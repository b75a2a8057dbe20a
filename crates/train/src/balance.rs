//! Multi-task balancing of the detector, descriptor and semantic losses.
//!
//! * `uniform`: `L = L_d1 + L_d2 + λ L_desc + L_s1 + L_s2`.
//! * `uncertainty` (Kendall, Gal & Cipolla 2018, with the SSp paper's parametrisation
//!   η_i = 2 log σ_i, Eq. 9): `L = Σ_i e^{−η_i} L_i + η_i / 2` over the tasks
//!   i ∈ {detector (L_d1 + L_d2), descriptor (L_desc), semantic (L_s1 + L_s2)}, η learned with the
//!   network, initial (η_d, η_desc, η_s) = (1, 2, 1). (`e^{−η} = 1/σ²`, `η/2 = log σ`: Kendall's
//!   classification form.) At the optimum of η alone, `η_i = log(2 L_i)`.
//! * `central-tensioner` (Nakamura, Grassi & Wolf 2022, "Leveraging convergence behavior to
//!   balance conflicting tasks in multi-task learning"): per-task gradients `g_i` of the task
//!   losses on the shared encoder parameters; the central direction is the min-norm convex
//!   combination ([`crate::minnorm`]) of the normalised gradients `ĝ_i = g_i / ‖g_i‖`,
//!   `c = Σ w_i ĝ_i`; the tensioner watches each task's gradient-norm history over the last
//!   T = 10 iterations and, when a task diverges, pulls the direction toward it:
//!   `d = (1 − α) c + α ĝ_k`, α = 0.3. The encoder update is `d · mean_i ‖g_i‖` (the
//!   normalisation removes the scale, this restores a typical one); the heads keep their own
//!   gradients. *Interpretation (the authors' code is not public):* a task is "diverging" when
//!   the least-squares slope of its gradient norm over the last T iterations (including the
//!   current one) is positive; among diverging tasks the one with the largest relative slope
//!   (slope / mean norm) is chosen; with fewer than T iterations of history the tensioner is off.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use crate::error::{Result, TrainError};
use crate::minnorm::min_norm_combination;

/// Initial η of the uncertainty weighting (detector, descriptor, semantic), as the SSp paper.
pub const ETA_INIT: [f64; 3] = [1.0, 2.0, 1.0];
/// Tensioner history length T (SSp paper / Nakamura et al.).
pub const TENSIONER_HISTORY: usize = 10;
/// Tensioner pull α.
pub const TENSIONER_ALPHA: f64 = 0.3;
/// Floor of gradient norms before normalisation.
const NORM_EPS: f64 = 1e-12;

/// Prefix of the shared-encoder variable names in `ssp-features`' `sp` / `ssp` networks.
pub const SHARED_PREFIX: &str = "enc";

/// Whether a variable belongs to the shared encoder.
pub fn is_shared(name: &str) -> bool {
    name.starts_with(SHARED_PREFIX)
}

/// The balancing method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum BalanceKind {
    /// Fixed weights.
    Uniform,
    /// Learned homoscedastic uncertainty.
    Uncertainty,
    /// Central direction + tensioner.
    CentralTensioner,
}

impl BalanceKind {
    /// Parses `uniform`, `uncertainty`, `central-tensioner`.
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "uniform" => Ok(Self::Uniform),
            "uncertainty" => Ok(Self::Uncertainty),
            "central-tensioner" => Ok(Self::CentralTensioner),
            other => Err(TrainError::InvalidConfig {
                name: "balance",
                value: other.into(),
                reason: "expected uniform, uncertainty or central-tensioner".into(),
            }),
        }
    }
}

/// Task losses of one step (scalars).
#[derive(Debug)]
pub struct TaskLosses {
    /// Detector, both images: `L_d1 + L_d2`.
    pub detector: Tensor,
    /// Descriptor `L_desc` (already multiplied by λ for `uniform` and `central-tensioner`).
    pub descriptor: Tensor,
    /// Semantic, both images: `L_s1 + L_s2` (`ssp` only).
    pub semantic: Option<Tensor>,
}

impl TaskLosses {
    /// The losses as a list (detector, descriptor[, semantic]).
    pub fn list(&self) -> Vec<&Tensor> {
        let mut v = vec![&self.detector, &self.descriptor];
        if let Some(s) = &self.semantic {
            v.push(s);
        }
        v
    }
}

/// Uncertainty-weighted total `Σ e^{−η_i} L_i + η_i/2` (`eta` has ≥ as many entries as tasks).
pub fn uncertainty_total(losses: &[&Tensor], eta: &Tensor) -> Tensor {
    let mut total: Option<Tensor> = None;
    for (i, l) in losses.iter().enumerate() {
        let e = eta.get(i as i64);
        let term = (-&e).exp() * *l + &e * 0.5;
        total = Some(match total {
            Some(t) => t + term,
            None => term,
        });
    }
    total.unwrap_or_else(|| eta.sum(Kind::Float) * 0.0)
}

/// Tensioner state: per-task gradient-norm histories.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Tensioner {
    /// History length T.
    pub history_len: usize,
    /// Pull α.
    pub alpha: f64,
    /// Norm histories (oldest first).
    pub history: Vec<VecDeque<f64>>,
}

impl Tensioner {
    /// A tensioner for `tasks` tasks.
    pub fn new(tasks: usize, history_len: usize, alpha: f64) -> Self {
        Self {
            history_len,
            alpha,
            history: vec![VecDeque::new(); tasks],
        }
    }

    /// Records this step's gradient norms and returns the task to pull toward, if any.
    pub fn update(&mut self, norms: &[f64]) -> Option<usize> {
        if self.history.len() != norms.len() {
            self.history = vec![VecDeque::new(); norms.len()];
        }
        for (h, &n) in self.history.iter_mut().zip(norms) {
            h.push_back(n);
            while h.len() > self.history_len {
                h.pop_front();
            }
        }
        let mut best: Option<(usize, f64)> = None;
        for (i, h) in self.history.iter().enumerate() {
            if h.len() < self.history_len || self.history_len < 2 {
                return None;
            }
            let n = h.len() as f64;
            let mx = (n - 1.0) / 2.0;
            let my = h.iter().sum::<f64>() / n;
            let (mut sxy, mut sxx) = (0.0, 0.0);
            for (t, y) in h.iter().enumerate() {
                sxy += (t as f64 - mx) * (y - my);
                sxx += (t as f64 - mx).powi(2);
            }
            let rel = sxy / sxx / my.max(NORM_EPS);
            if rel > 0.0 && best.is_none_or(|(_, b)| rel > b) {
                best = Some((i, rel));
            }
        }
        best.map(|(i, _)| i)
    }
}

/// Result of the central-direction computation.
#[derive(Debug, Clone, PartialEq)]
pub struct CentralDirection {
    /// The combined encoder gradient.
    pub direction: Vec<f64>,
    /// Min-norm weights of the normalised task gradients.
    pub weights: Vec<f64>,
    /// Task gradient norms.
    pub norms: Vec<f64>,
    /// Task the tensioner pulled toward.
    pub pulled: Option<usize>,
}

/// Central direction + tensioner for flattened task gradients `grads` (one per task).
pub fn central_direction(grads: &[Vec<f64>], tensioner: &mut Tensioner) -> CentralDirection {
    let norms: Vec<f64> = grads
        .iter()
        .map(|g| g.iter().map(|v| v * v).sum::<f64>().sqrt())
        .collect();
    let unit: Vec<Vec<f64>> = grads
        .iter()
        .zip(&norms)
        .map(|(g, n)| g.iter().map(|v| v / n.max(NORM_EPS)).collect())
        .collect();
    let (weights, mut c) = min_norm_combination(&unit);
    let pulled = tensioner.update(&norms);
    if let Some(k) = pulled {
        let a = tensioner.alpha;
        for (ci, uk) in c.iter_mut().zip(&unit[k]) {
            *ci = (1.0 - a) * *ci + a * uk;
        }
    }
    let scale = if norms.is_empty() {
        0.0
    } else {
        norms.iter().sum::<f64>() / norms.len() as f64
    };
    c.iter_mut().for_each(|v| *v *= scale);
    CentralDirection {
        direction: c,
        weights,
        norms,
        pulled,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_rejects_unknown_names() {
        assert_eq!(
            BalanceKind::parse("uncertainty").unwrap(),
            BalanceKind::Uncertainty
        );
        let e = BalanceKind::parse("gradnorm").unwrap_err().to_string();
        assert!(
            e.contains("gradnorm") && e.contains("central-tensioner"),
            "{e}"
        );
    }

    #[test]
    fn uncertainty_weighting_value_and_eta_gradient() {
        let eta = Tensor::from_slice(&ETA_INIT).set_requires_grad(true);
        let l = [
            Tensor::from(2.0f64),
            Tensor::from(3.0f64),
            Tensor::from(0.5f64),
        ];
        let refs: Vec<&Tensor> = l.iter().collect();
        let total = uncertainty_total(&refs, &eta);
        let want =
            (-1f64).exp() * 2.0 + 0.5 + (-2f64).exp() * 3.0 + 1.0 + (-1f64).exp() * 0.5 + 0.5;
        assert!((total.double_value(&[]) - want).abs() < 1e-12);
        total.backward();
        let g = Vec::<f64>::try_from(eta.grad()).unwrap();
        // dL/dη = −e^{−η} L + 1/2.
        let want_g = [
            -(-1f64).exp() * 2.0 + 0.5,
            -(-2f64).exp() * 3.0 + 0.5,
            -(-1f64).exp() * 0.5 + 0.5,
        ];
        for (a, b) in g.iter().zip(want_g) {
            assert!((a - b).abs() < 1e-12);
        }
        // Stationary at η = log(2L).
        let eta = Tensor::from_slice(&[(4.0f64).ln()]).set_requires_grad(true);
        uncertainty_total(&[&l[0]], &eta).backward();
        assert!(eta.grad().double_value(&[0]).abs() < 1e-12);
    }

    #[test]
    fn tensioner_activates_only_on_a_diverging_task_with_full_history() {
        let mut t = Tensioner::new(2, TENSIONER_HISTORY, TENSIONER_ALPHA);
        // Task 0 converging (falling norm), task 1 flat for 9 steps: no history yet, then none.
        for s in 0..9 {
            assert_eq!(t.update(&[10.0 - s as f64, 1.0]), None);
        }
        assert_eq!(t.update(&[1.0, 1.0]), None, "flat / falling: no pull");
        // Task 1 starts growing: its slope becomes positive -> pulled.
        let mut pulled = None;
        for s in 0..5 {
            pulled = t.update(&[1.0, 1.0 + s as f64]);
        }
        assert_eq!(pulled, Some(1));
    }

    #[test]
    fn central_direction_with_and_without_pull() {
        // Orthogonal gradients of norms 2 and 4: c = (ĝ1 + ĝ2)/2 scaled by mean norm 3.
        let g = vec![vec![2.0, 0.0], vec![0.0, 4.0]];
        let mut t = Tensioner::new(2, TENSIONER_HISTORY, TENSIONER_ALPHA);
        let d = central_direction(&g, &mut t);
        assert_eq!(d.pulled, None);
        assert!((d.direction[0] - 1.5).abs() < 1e-12 && (d.direction[1] - 1.5).abs() < 1e-12);
        // Fill the history with task 1 growing: d = ((1−α) c + α ĝ2) · 3.
        let mut t = Tensioner::new(2, 3, TENSIONER_ALPHA);
        t.update(&[2.0, 1.0]);
        t.update(&[2.0, 2.0]);
        let d = central_direction(&g, &mut t);
        assert_eq!(d.pulled, Some(1));
        let (cx, cy) = (0.7 * 0.5, 0.7 * 0.5 + 0.3);
        assert!(
            (d.direction[0] - 3.0 * cx).abs() < 1e-12 && (d.direction[1] - 3.0 * cy).abs() < 1e-12
        );
    }
}
