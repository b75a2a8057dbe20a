//! Adam (Kingma & Ba 2015) with state that can be checkpointed, and learning-rate schedules.
//!
//! `m ← β₁ m + (1 − β₁) g`, `v ← β₂ v + (1 − β₂) g²`,
//! `θ ← θ − lr · m̂ / (√v̂ + ε)` with `m̂ = m / (1 − β₁ᵗ)`, `v̂ = v / (1 − β₂ᵗ)`; PyTorch's defaults
//! β = (0.9, 0.999), ε = 1e-8. Parameters without a gradient this step are left untouched.
//! Schedules: fixed, or polynomial decay `lr(t) = (lr₀ − lr_end)(1 − t/T)^p + lr_end` (the SSp
//! recipe: 0.0025 → 0.001, p = 2).

use serde::{Deserialize, Serialize};
use tch::Tensor;

use crate::error::{Result, TrainError};

/// β₁.
pub const BETA1: f64 = 0.9;
/// β₂.
pub const BETA2: f64 = 0.999;
/// ε.
pub const EPS: f64 = 1e-8;

/// Learning-rate schedule.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "schedule", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Schedule {
    /// Constant.
    Fixed {
        /// Learning rate.
        lr: f64,
    },
    /// Polynomial decay over the run.
    Poly {
        /// Initial rate.
        lr: f64,
        /// Final rate.
        lr_end: f64,
        /// Power.
        power: f64,
    },
}

impl Default for Schedule {
    fn default() -> Self {
        Schedule::Fixed { lr: 1e-3 }
    }
}

impl Schedule {
    /// Rate at step `t` of `total`.
    pub fn lr(&self, t: u64, total: u64) -> f64 {
        match *self {
            Schedule::Fixed { lr } => lr,
            Schedule::Poly { lr, lr_end, power } => {
                let f = if total == 0 {
                    1.0
                } else {
                    (t.min(total) as f64 / total as f64).clamp(0.0, 1.0)
                };
                (lr - lr_end) * (1.0 - f).powf(power) + lr_end
            }
        }
    }

    /// Checks the values.
    pub fn validate(&self) -> Result<()> {
        let (lr, end) = match *self {
            Schedule::Fixed { lr } => (lr, lr),
            Schedule::Poly { lr, lr_end, .. } => (lr, lr_end),
        };
        if !(lr > 0.0 && lr.is_finite() && end > 0.0 && end.is_finite()) {
            return Err(TrainError::InvalidConfig {
                name: "lr",
                value: format!("{lr} / {end}"),
                reason: "learning rates must be positive and finite".into(),
            });
        }
        Ok(())
    }
}

/// Adam over named parameters.
#[derive(Debug)]
pub struct Adam {
    /// Parameters (name, tensor), sorted by name.
    pub params: Vec<(String, Tensor)>,
    /// First moments.
    pub m: Vec<Tensor>,
    /// Second moments.
    pub v: Vec<Tensor>,
    /// Steps taken.
    pub t: u64,
}

impl Adam {
    /// Adam over `params` (sorted by name for a deterministic order).
    pub fn new(mut params: Vec<(String, Tensor)>) -> Self {
        params.sort_by(|a, b| a.0.cmp(&b.0));
        let m = params
            .iter()
            .map(|(_, p)| p.zeros_like().detach())
            .collect();
        let v = params
            .iter()
            .map(|(_, p)| p.zeros_like().detach())
            .collect();
        Self { params, m, v, t: 0 }
    }

    /// Clears the gradients.
    pub fn zero_grad(&mut self) {
        for (_, p) in &mut self.params {
            p.zero_grad();
        }
    }

    /// One update with rate `lr`.
    pub fn step(&mut self, lr: f64) -> Result<()> {
        self.t += 1;
        let t = self.t as i32;
        let bc1 = 1.0 - BETA1.powi(t);
        let bc2 = 1.0 - BETA2.powi(t);
        tch::no_grad(|| -> Result<()> {
            for (i, (_, p)) in self.params.iter_mut().enumerate() {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                let m_new = &self.m[i] * BETA1 + &g * (1.0 - BETA1);
                let v_new = &self.v[i] * BETA2 + g.square() * (1.0 - BETA2);
                self.m[i].f_copy_(&m_new)?;
                self.v[i].f_copy_(&v_new)?;
                let upd = (&m_new / bc1) / ((&v_new / bc2).sqrt() + EPS) * lr;
                let newp = &*p - upd;
                p.f_copy_(&newp)?;
            }
            Ok(())
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    #[test]
    fn poly_schedule_endpoints() {
        let s = Schedule::Poly {
            lr: 0.0025,
            lr_end: 0.001,
            power: 2.0,
        };
        assert!((s.lr(0, 100) - 0.0025).abs() < 1e-15);
        assert!((s.lr(100, 100) - 0.001).abs() < 1e-15);
        assert!((s.lr(50, 100) - (0.0015 * 0.25 + 0.001)).abs() < 1e-15);
    }

    #[test]
    fn first_adam_step_moves_by_lr_times_sign() {
        let p = Tensor::from_slice(&[1.0f32, -2.0]).set_requires_grad(true);
        let mut opt = Adam::new(vec![("p".into(), p.shallow_clone())]);
        let loss = (&p * Tensor::from_slice(&[3.0f32, -0.5])).sum(Kind::Float);
        loss.backward();
        opt.step(0.1).unwrap();
        let v = Vec::<f32>::try_from(&p.detach()).unwrap();
        // m̂ = g, v̂ = g² -> step = lr · sign(g).
        assert!(
            (v[0] - 0.9).abs() < 1e-6 && (v[1] + 1.9).abs() < 1e-6,
            "{v:?}"
        );
    }
}
