//! A oneDNN (MKL-DNN) inference path for the SuperPoint family on the CPU (feature `nn`).
//!
//! Same maths as [`crate::net`], arranged for speed:
//! * BatchNorm folded into the preceding convolution (inference, running statistics):
//!   `s = gamma / sqrt(var + eps)`, `W' = s W` (per output channel), `b' = s (b - mean) + beta`;
//! * activations kept in oneDNN's blocked layout (`to_mkldnn`) between layers, and every
//!   convolution's weights reordered once per input size to the layout oneDNN's kernel wants
//!   (`mkldnn_reorder_conv2d_weight`), so no per-call reorders remain;
//! * precision f32 or bf16; with bf16 on a CPU with AMX, oneDNN runs the convolutions on the
//!   AMX tiles (`brg_conv_fwd:..._amx` in `ONEDNN_VERBOSE=1` output);
//! * the first convolution (1 input channel, which AMX handles badly) runs dense in f32.
//!
//! Both `sp-v1` and `sp`/`ssp` have 8 encoder convolutions with 2x2 max-pools after the 2nd, 4th
//! and 6th, and two-convolution heads at 1/8 resolution, so one executor serves all three.

use std::collections::HashMap;
use std::sync::Mutex;

use tch::{Kind, Tensor};

use crate::error::{FeatureError, Result};
use crate::net::NetOutput;
use crate::weights::{Arch, NamedTensor, WeightSet};

/// PyTorch's default BatchNorm epsilon.
pub const BN_EPS: f32 = 1e-5;
/// Encoder convolutions.
const ENCODER_CONVS: usize = 8;
/// Norm floor of the descriptor normalisation.
const NORM_EPS: f64 = 1e-12;

/// A convolution with BatchNorm folded in (dense f32 data).
#[derive(Debug, Clone)]
struct Conv {
    w: Vec<f32>,
    b: Vec<f32>,
    out: i64,
    inp: i64,
    k: i64,
}

impl Conv {
    fn from_set(w: &WeightSet, conv: &str, bn: Option<&str>) -> Result<Self> {
        let get = |n: String| -> Result<&NamedTensor> {
            w.get(&n).ok_or_else(|| FeatureError::MissingTensor {
                path: w.meta.source.clone().into(),
                arch: w.meta.arch.name().into(),
                name: n,
                expected: Vec::new(),
            })
        };
        let wt = get(format!("{conv}.weight"))?;
        let bt = get(format!("{conv}.bias"))?;
        let (out, inp, k) = (wt.shape[0], wt.shape[1], wt.shape[2]);
        let mut weights = wt.data.clone();
        let mut bias = bt.data.clone();
        if let Some(bn) = bn {
            let g = get(format!("{bn}.weight"))?;
            let be = get(format!("{bn}.bias"))?;
            let m = get(format!("{bn}.running_mean"))?;
            let v = get(format!("{bn}.running_var"))?;
            let per = inp * k * k;
            for o in 0..out {
                let s = g.data[o] / (v.data[o] + BN_EPS).sqrt();
                weights[o * per..(o + 1) * per]
                    .iter_mut()
                    .for_each(|x| *x *= s);
                bias[o] = s * (bias[o] - m.data[o]) + be.data[o];
            }
        }
        Ok(Self {
            w: weights,
            b: bias,
            out: out as i64,
            inp: inp as i64,
            k: k as i64,
        })
    }

    fn dense(&self) -> (Tensor, Tensor) {
        (
            Tensor::from_slice(&self.w).reshape([self.out, self.inp, self.k, self.k]),
            Tensor::from_slice(&self.b),
        )
    }
}

/// Weights reordered for one input size.
type Prepared = Vec<(Tensor, Tensor)>;

/// The oneDNN executor.
pub struct OneDnnNet {
    convs: Vec<Conv>,
    /// Index of the first semantic-head convolution, if any.
    semantic: Option<usize>,
    kind: Kind,
    first: (Tensor, Tensor),
    prepared: Mutex<HashMap<(i64, i64), Prepared>>,
}

impl OneDnnNet {
    /// Builds the executor from checked weights; `kind` is `Float` or `BFloat16`.
    pub fn new(w: &WeightSet, kind: Kind) -> Result<Self> {
        if !tch::utils::has_mkldnn() {
            return Err(FeatureError::DeviceUnavailable(
                "oneDNN (mkldnn) CPU backend".into(),
            ));
        }
        let mut convs = Vec::new();
        match w.meta.arch {
            Arch::SpV1 => {
                for n in [
                    "conv1a", "conv1b", "conv2a", "conv2b", "conv3a", "conv3b", "conv4a", "conv4b",
                    "convPa", "convPb", "convDa", "convDb",
                ] {
                    convs.push(Conv::from_set(w, n, None)?);
                }
            }
            Arch::Sp | Arch::Ssp => {
                for b in 1..=4 {
                    for c in 1..=2 {
                        convs.push(Conv::from_set(
                            w,
                            &format!("enc{b}.conv{c}"),
                            Some(&format!("enc{b}.bn{c}")),
                        )?);
                    }
                }
                for t in ["P", "D"] {
                    convs.push(Conv::from_set(
                        w,
                        &format!("conv{t}a"),
                        Some(&format!("bn{t}a")),
                    )?);
                    convs.push(Conv::from_set(
                        w,
                        &format!("conv{t}b"),
                        Some(&format!("bn{t}b")),
                    )?);
                }
                if w.meta.arch == Arch::Ssp {
                    convs.push(Conv::from_set(w, "convSa", Some("bnSa"))?);
                    convs.push(Conv::from_set(w, "convSb", None)?);
                }
            }
        }
        let semantic = (convs.len() > ENCODER_CONVS + 4).then_some(ENCODER_CONVS + 4);
        let first = convs[0].dense();
        Ok(Self {
            convs,
            semantic,
            kind,
            first,
            prepared: Mutex::new(HashMap::new()),
        })
    }

    /// Resolution divisor of convolution `i`.
    fn scale(i: usize) -> i64 {
        if i < ENCODER_CONVS {
            1 << (i / 2)
        } else {
            8
        }
    }

    fn prepare(&self, h8: i64, w8: i64) -> Result<Prepared> {
        let mut v = Vec::with_capacity(self.convs.len());
        for (i, c) in self.convs.iter().enumerate() {
            let (w, b) = c.dense();
            let s = Self::scale(i);
            let p = c.k / 2;
            let w = w
                .to_kind(self.kind)
                .f_to_mkldnn(self.kind)?
                .f_mkldnn_reorder_conv2d_weight(
                    [p, p],
                    [1, 1],
                    [1, 1],
                    1,
                    Some([1, c.inp, h8 / s, w8 / s].as_slice()),
                )?;
            v.push((w, b.to_kind(self.kind)));
        }
        Ok(v)
    }

    /// Forward pass of a dense f32 `1 x 1 x H8 x W8` input.
    pub fn forward(&self, x: &Tensor, semantic: bool) -> Result<NetOutput> {
        let size = x.size();
        let (h8, w8) = (size[2], size[3]);
        // The lock is held for the whole pass: the executor is used by one thread at a time.
        let mut cache = self
            .prepared
            .lock()
            .map_err(|_| FeatureError::DeviceUnavailable("oneDNN weight cache poisoned".into()))?;
        if let std::collections::hash_map::Entry::Vacant(e) = cache.entry((h8, w8)) {
            e.insert(self.prepare(h8, w8)?);
        }
        let Some(prep) = cache.get(&(h8, w8)) else {
            return Err(FeatureError::DeviceUnavailable(
                "oneDNN weight cache".into(),
            ));
        };
        let conv = |h: &Tensor, i: usize| -> Result<Tensor> {
            let (w, b) = &prep[i];
            let p = self.convs[i].k / 2;
            Ok(h.f_mkldnn_convolution(w, Some(b), [p, p], [1, 1], [1, 1], 1)?)
        };
        let mut h = x
            .f_conv2d(
                &self.first.0,
                Some(&self.first.1),
                [1, 1],
                [1, 1],
                [1, 1],
                1,
            )?
            .relu()
            .to_kind(self.kind)
            .f_to_mkldnn(self.kind)?;
        for i in 1..ENCODER_CONVS {
            h = conv(&h, i)?.f_relu()?;
            if i % 2 == 1 && i < ENCODER_CONVS - 1 {
                h = h.f_max_pool2d([2, 2], [2, 2], [0, 0], [1, 1], false)?;
            }
        }
        let head = |a: usize| -> Result<Tensor> {
            let t = conv(&conv(&h, a)?.f_relu()?, a + 1)?;
            Ok(t.f_to_dense(Kind::Float, false)?)
        };
        let logits = head(ENCODER_CONVS)?;
        let d = head(ENCODER_CONVS + 2)?;
        let n = d
            .square()
            .sum_dim_intlist(1, true, Kind::Float)
            .sqrt()
            .clamp_min(NORM_EPS);
        let descriptors = d / n;
        let semantic = match (self.semantic, semantic) {
            (Some(a), true) => Some(head(a)?.upsample_bilinear2d([h8, w8], false, None, None)),
            _ => None,
        };
        Ok(NetOutput {
            logits,
            descriptors,
            semantic,
        })
    }
}
