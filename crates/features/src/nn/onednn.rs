//! Fast CPU inference paths for the SuperPoint family (feature `nn`), both on libtorch's oneDNN.
//!
//! Same maths as [`crate::nn::net`], arranged for speed:
//! * BatchNorm folded into the preceding convolution (inference, running statistics):
//!   `s = gamma / sqrt(var + eps)`, `W' = s W` (per output channel), `b' = s (b - mean) + beta`;
//! * the heads as separate convolutions (`Pa → Pb`, `Da → Db`, and `Sa → Sb` for `ssp`). Merged
//!   into one `128 -> 512` 3x3 and one block-diagonal `512 -> 321` 1x1 they cost more, not less:
//!   the block-diagonal 1x1 does twice the multiply-adds and oneDNN's merged 3x3 was no faster
//!   than the two apart (bf16 at 640x480: 2.98 + 1.68 ms against 2 x 1.32 + 0.54 + 0.35 ms in
//!   PyTorch's four convolutions, oneDNN verbose timings, docs/RESULTS.md "Session 6");
//! * ReLU fused into the convolution as a oneDNN post-op (`mkldnn::_convolution_pointwise`
//!   through the C++ shim, [`crate::nn::shim`], the operator PyTorch's inductor uses), which saves
//!   a read and a write of every activation; without that operator, and in
//!   [`FastLayout::ChannelsLastUnfused`], ReLU runs in place after the convolution (on the pooled
//!   map where a max-pool follows: ReLU and max-pool commute), under `tch::no_grad` (set by the
//!   caller).
//!
//! Two activation layouts ([`FastLayout`]):
//! * [`FastLayout::ChannelsLast`] (the default): activations and weights in PyTorch's
//!   channels-last (NHWC) memory format. tch 0.26 has no `memory_format` argument, so the
//!   format is made by strides: `t.permute(0,2,3,1).contiguous().permute(0,3,1,2)` is an NCHW
//!   tensor whose memory is NHWC, which libtorch recognises (`suggest_memory_format`) and hands
//!   to oneDNN's NHWC kernels; in bf16 on a CPU with AMX these are the AMX brgemm convolutions.
//!   This is what PyTorch does for `model.to(memory_format=torch.channels_last)`.
//! * [`FastLayout::Blocked`]: activations in oneDNN's opaque blocked layout (`to_mkldnn`) and
//!   every weight reordered once per input size (`mkldnn_reorder_conv2d_weight`); the first
//!   convolution (one input channel) runs dense in f32. Kept selectable (`--backend onednn`)
//!   for comparison; it measured slower than channels-last in bf16 (see docs/RESULTS.md).
//!
//! Precision f32 or bf16 (`Kind::Float` / `Kind::BFloat16`). int8 is the separate executor of
//! [`crate::nn::int8`] (same folded convolutions, heads kept apart, oneDNN's quantised convolutions
//! through a small C++ shim, since tch 0.26 does not bind the `onednn::` / `quantized::`
//! operators).
//!
//! Both `sp-v1` and `sp`/`ssp` have 8 encoder convolutions with 2x2 max-pools after the 2nd, 4th
//! and 6th, and two-convolution heads at 1/8 resolution, so one executor serves all three.

use std::collections::HashMap;
use std::sync::Mutex;

use tch::{Kind, Tensor};

use crate::error::{FeatureError, Result};
use crate::nn::net::NetOutput;
use crate::weights::{Arch, NamedTensor, WeightSet};

/// PyTorch's default BatchNorm epsilon.
pub const BN_EPS: f32 = 1e-5;
/// Encoder convolutions.
pub(crate) const ENCODER_CONVS: usize = 8;
/// Index of the first detector-head convolution in the executor's list (then `Pb`, `Da`, `Db`,
/// and for `ssp` `Sa`, `Sb`).
pub(crate) const HEAD_P: usize = ENCODER_CONVS;
/// Index of the first descriptor-head convolution.
pub(crate) const HEAD_D: usize = ENCODER_CONVS + 2;
/// Index of the first semantic-head convolution (`ssp`).
pub(crate) const HEAD_S: usize = ENCODER_CONVS + 4;
/// Norm floor of the descriptor normalisation.
const NORM_EPS: f64 = 1e-12;
/// Max-pool window and stride.
const POOL: i64 = 2;

/// Activation layout of the fast executor.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FastLayout {
    /// PyTorch channels-last strides, oneDNN NHWC kernels, ReLU fused into the convolutions
    /// (oneDNN post-op, `mkldnn::_convolution_pointwise`) where libtorch registers that operator,
    /// else as [`FastLayout::ChannelsLastUnfused`].
    #[default]
    ChannelsLast,
    /// Channels-last with the ReLU as its own in-place pass (`aten::conv2d` then `relu_`), as
    /// eager PyTorch runs it; kept for comparison.
    ChannelsLastUnfused,
    /// oneDNN's blocked layout with weights reordered per input size.
    Blocked,
}

/// A convolution with BatchNorm folded in (dense f32 data, `out x inp x k x k`).
#[derive(Debug, Clone)]
pub(crate) struct Conv {
    /// Weights, `out x inp x k x k` row-major.
    pub(crate) w: Vec<f32>,
    /// Biases, `out`.
    pub(crate) b: Vec<f32>,
    /// Output channels.
    pub(crate) out: usize,
    /// Input channels.
    pub(crate) inp: usize,
    /// Kernel side.
    pub(crate) k: usize,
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
        let [out, inp, k, k2] = wt.shape[..] else {
            return Err(FeatureError::ShapeMismatch {
                path: w.meta.source.clone().into(),
                arch: w.meta.arch.name().into(),
                name: format!("{conv}.weight"),
                expected: vec![0, 0, 0, 0],
                found: wt.shape.clone(),
            });
        };
        if k != k2 || bt.data.len() != out || wt.data.len() != out * inp * k * k {
            return Err(FeatureError::ShapeMismatch {
                path: w.meta.source.clone().into(),
                arch: w.meta.arch.name().into(),
                name: format!("{conv}.bias"),
                expected: vec![out],
                found: bt.shape.clone(),
            });
        }
        let mut weights = wt.data.clone();
        let mut bias = bt.data.clone();
        if let Some(bn) = bn {
            let g = get(format!("{bn}.weight"))?;
            let be = get(format!("{bn}.bias"))?;
            let m = get(format!("{bn}.running_mean"))?;
            let v = get(format!("{bn}.running_var"))?;
            for t in [g, be, m, v] {
                if t.data.len() != out {
                    return Err(FeatureError::ShapeMismatch {
                        path: w.meta.source.clone().into(),
                        arch: w.meta.arch.name().into(),
                        name: t.name.clone(),
                        expected: vec![out],
                        found: t.shape.clone(),
                    });
                }
            }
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
            out,
            inp,
            k,
        })
    }

    pub(crate) fn dims(&self) -> [i64; 4] {
        [self.out, self.inp, self.k, self.k].map(|d| d as i64)
    }

    pub(crate) fn pad(&self) -> i64 {
        (self.k / 2) as i64
    }

    pub(crate) fn dense(&self) -> Result<(Tensor, Tensor)> {
        Ok((
            Tensor::f_from_slice(&self.w)?.f_reshape(self.dims())?,
            Tensor::f_from_slice(&self.b)?,
        ))
    }
}

/// The network's convolutions with BatchNorm folded in, unmerged: the 8 encoder convolutions,
/// then `Pa`, `Pb`, `Da`, `Db`, and for `ssp` `Sa`, `Sb` (see [`HEAD_P`], [`HEAD_D`], [`HEAD_S`]).
pub(crate) fn folded_convs(w: &WeightSet) -> Result<Vec<Conv>> {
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
    Ok(convs)
}

/// An NCHW tensor whose memory is NHWC (PyTorch's channels-last format, made by strides).
fn channels_last(t: &Tensor) -> Result<Tensor> {
    Ok(t.f_permute([0, 2, 3, 1])?
        .f_contiguous()?
        .f_permute([0, 3, 1, 2])?)
}

/// Detector logits, raw descriptors and semantic logits at `H/8` (f32).
type Heads = (Tensor, Tensor, Option<Tensor>);

/// The outputs of a fast executor before the descriptor normalisation.
#[derive(Debug)]
pub struct RawHeads {
    /// Detector logits `1 x 65 x H/8 x W/8`.
    pub logits: Tensor,
    /// Descriptors `1 x D x H/8 x W/8`, unit length only when `descriptors_normalised`.
    pub descriptors: Tensor,
    /// Whether `descriptors` are already unit vectors.
    pub descriptors_normalised: bool,
    /// Semantic logits `1 x C x H/8 x W/8` (at the cells) when asked for.
    pub semantic: Option<Tensor>,
}

impl RawHeads {
    /// The network output with unit descriptors, `d / max(|d|, eps)` over the channels (one
    /// fused `norm` reduction and a division), and the semantic logits upsampled bilinearly
    /// (`align_corners = false`) to the input size, as the eager network gives them.
    pub fn normalised(self) -> Result<NetOutput> {
        let semantic = match &self.semantic {
            Some(s) => {
                let size = s.size();
                let (hc, wc) = (size[2], size[3]);
                Some(s.f_upsample_bilinear2d([8 * hc, 8 * wc], false, None, None)?)
            }
            None => None,
        };
        let descriptors = if self.descriptors_normalised {
            self.descriptors
        } else {
            let n = self
                .descriptors
                .f_norm_scalaropt_dim(2.0, [1i64].as_slice(), true)?
                .f_clamp_min(NORM_EPS)?;
            self.descriptors.f_div(&n)?
        };
        Ok(NetOutput {
            logits: self.logits,
            descriptors,
            semantic,
        })
    }
}

/// Scales every `dim`-long row of `v` (one cell's descriptor) to unit length,
/// `d / max(|d|, eps)`, in place: the normalisation of [`RawHeads::normalised`] done in the copy
/// to the host instead of two more passes over the map in libtorch.
pub fn unit_cells(v: &mut [f32], dim: usize) {
    if dim == 0 {
        return;
    }
    for cell in v.chunks_exact_mut(dim) {
        let n = cell
            .iter()
            .map(|x| x * x)
            .sum::<f32>()
            .sqrt()
            .max(NORM_EPS as f32);
        let inv = 1.0 / n;
        cell.iter_mut().for_each(|x| *x *= inv);
    }
}

/// Weights reordered for one input size (blocked layout).
type Prepared = Vec<(Tensor, Tensor)>;

/// The fast executor.
pub struct OneDnnNet {
    /// The folded convolutions of [`folded_convs`]: encoder, `Pa`, `Pb`, `Da`, `Db`, and for
    /// `ssp` `Sa`, `Sb`.
    convs: Vec<Conv>,
    /// Whether the semantic head is present.
    has_semantic: bool,
    kind: Kind,
    layout: FastLayout,
    /// The first convolution, dense f32 (blocked layout).
    first: (Tensor, Tensor),
    /// Channels-last weights and biases in `kind`, one per convolution.
    cl: Vec<(Tensor, Tensor)>,
    /// ReLU fused into the channels-last convolutions.
    fused: bool,
    /// Blocked-layout weights per input size.
    prepared: Mutex<HashMap<(i64, i64), Prepared>>,
}

impl std::fmt::Debug for OneDnnNet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OneDnnNet")
            .field("convs", &self.convs.len())
            .field("kind", &self.kind)
            .field("layout", &self.layout)
            .finish()
    }
}

impl OneDnnNet {
    /// Builds the executor from checked weights; `kind` is `Float` or `BFloat16`.
    pub fn new(w: &WeightSet, kind: Kind, layout: FastLayout) -> Result<Self> {
        if !tch::utils::has_mkldnn() {
            return Err(FeatureError::DeviceUnavailable(
                "oneDNN (mkldnn) CPU backend".into(),
            ));
        }
        if !matches!(kind, Kind::Float | Kind::BFloat16) {
            return Err(FeatureError::InvalidConfig {
                name: "precision",
                value: format!("{kind:?}"),
                reason: "the oneDNN executors run f32 or bf16".into(),
            });
        }
        let convs = folded_convs(w)?;
        let has_semantic = convs.len() > HEAD_S;
        let first = convs[0].dense()?;
        let cl = match layout {
            FastLayout::ChannelsLast | FastLayout::ChannelsLastUnfused => convs
                .iter()
                .map(|c| -> Result<(Tensor, Tensor)> {
                    let (wt, b) = c.dense()?;
                    Ok((channels_last(&wt.f_to_kind(kind)?)?, b.f_to_kind(kind)?))
                })
                .collect::<Result<Vec<_>>>()?,
            FastLayout::Blocked => Vec::new(),
        };
        Ok(Self {
            convs,
            has_semantic,
            kind,
            layout,
            first,
            cl,
            fused: layout == FastLayout::ChannelsLast && crate::nn::shim::fused_conv_available(),
            prepared: Mutex::new(HashMap::new()),
        })
    }

    /// The layout.
    pub fn layout(&self) -> FastLayout {
        self.layout
    }

    /// Whether ReLU runs fused into the convolutions.
    pub fn is_fused(&self) -> bool {
        self.fused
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
            let (w, b) = c.dense()?;
            let s = Self::scale(i);
            let p = c.pad();
            let w = w
                .f_to_kind(self.kind)?
                .f_to_mkldnn(self.kind)?
                .f_mkldnn_reorder_conv2d_weight(
                    [p, p],
                    [1, 1],
                    [1, 1],
                    1,
                    Some([1, c.inp as i64, h8 / s, w8 / s].as_slice()),
                )?;
            v.push((w, b.f_to_kind(self.kind)?));
        }
        Ok(v)
    }

    /// Forward pass of a dense f32 `1 x 1 x H8 x W8` input; call under `tch::no_grad`.
    pub fn forward(&self, x: &Tensor, semantic: bool) -> Result<NetOutput> {
        self.forward_heads(x, semantic)?.normalised()
    }

    /// The heads as computed, descriptors not normalised (the extractor normalises them in
    /// its copy to the host, [`unit_cells`]); the semantic logits at the cells (`H/8`): the
    /// extractor upsamples them only for a dense label map, and otherwise samples them at the
    /// keypoints (`superpoint::cell_classes`).
    pub(crate) fn raw_heads(
        logits: Tensor,
        descriptors: Tensor,
        semantic: Option<Tensor>,
    ) -> Result<RawHeads> {
        Ok(RawHeads {
            logits,
            descriptors,
            descriptors_normalised: false,
            semantic,
        })
    }

    /// [`Self::forward`] without the descriptor normalisation.
    pub fn forward_heads(&self, x: &Tensor, semantic: bool) -> Result<RawHeads> {
        let (logits, d, sem) = match self.layout {
            FastLayout::ChannelsLast | FastLayout::ChannelsLastUnfused => {
                self.forward_cl(x, semantic)?
            }
            FastLayout::Blocked => self.forward_blocked(x, semantic)?,
        };
        Self::raw_heads(logits, d, sem)
    }

    fn forward_cl(&self, x: &Tensor, semantic: bool) -> Result<Heads> {
        let conv = |h: &Tensor, i: usize| -> Result<Tensor> {
            let (w, b) = &self.cl[i];
            let p = self.convs[i].pad();
            Ok(h.f_conv2d(w, Some(b), [1, 1], [p, p], [1, 1], 1)?)
        };
        // relu(conv(h)): one fused oneDNN primitive, or the convolution then an in-place ReLU.
        let conv_relu = |h: &Tensor, i: usize| -> Result<Tensor> {
            if self.fused {
                let (w, b) = &self.cl[i];
                crate::nn::shim::conv_pointwise(h, w, b, self.convs[i].pad(), true)
            } else {
                Ok(conv(h, i)?.f_relu_()?)
            }
        };
        let size = x.size();
        let (h8, w8) = (size[2], size[3]);
        // conv1a reads a one-channel image, whose NCHW and NHWC memory are the same; seen with
        // channels-last strides `(H W, 1, W, 1)` oneDNN runs its channels-last kernel and
        // returns NHWC. With NCHW strides it picks a slow reference path and an NCHW output
        // (49–66 ms against 2.2 ms at 640x480 in bf16, PyTorch 2.13, docs/RESULTS.md "Session
        // 6"), and the `im2col` + matrix product used before cost 10.6 ms.
        let mut h = x.f_to_kind(self.kind)?.f_as_strided(
            [1, 1, h8, w8],
            [h8 * w8, 1, w8, 1],
            None::<i64>,
        )?;
        h = conv_relu(&h, 0)?;
        for i in 1..ENCODER_CONVS {
            let pool = i % 2 == 1 && i < ENCODER_CONVS - 1;
            if self.fused || !pool {
                h = conv_relu(&h, i)?;
                if pool {
                    h = h.f_max_pool2d([POOL, POOL], [POOL, POOL], [0, 0], [1, 1], false)?;
                }
            } else {
                // max-pool and ReLU commute (ReLU is monotone): ReLU on the pooled map is a
                // quarter of the work.
                h = conv(&h, i)?
                    .f_max_pool2d([POOL, POOL], [POOL, POOL], [0, 0], [1, 1], false)?
                    .f_relu_()?;
            }
        }
        let head = |a: usize| -> Result<Tensor> {
            let t = conv_relu(&h, a)?;
            Ok(conv(&t, a + 1)?.f_to_kind(Kind::Float)?)
        };
        let sem = if semantic && self.has_semantic {
            Some(head(HEAD_S)?)
        } else {
            None
        };
        Ok((head(HEAD_P)?, head(HEAD_D)?, sem))
    }

    fn forward_blocked(&self, x: &Tensor, semantic: bool) -> Result<Heads> {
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
            let p = self.convs[i].pad();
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
            .f_relu()?
            .f_to_kind(self.kind)?
            .f_to_mkldnn(self.kind)?;
        for i in 1..ENCODER_CONVS {
            h = conv(&h, i)?.f_relu()?;
            if i % 2 == 1 && i < ENCODER_CONVS - 1 {
                h = h.f_max_pool2d([POOL, POOL], [POOL, POOL], [0, 0], [1, 1], false)?;
            }
        }
        let head = |a: usize| -> Result<Tensor> {
            let t = conv(&conv(&h, a)?.f_relu()?, a + 1)?;
            Ok(t.f_to_dense(Kind::Float, false)?)
        };
        let sem = if semantic && self.has_semantic {
            Some(head(HEAD_S)?)
        } else {
            None
        };
        Ok((head(HEAD_P)?, head(HEAD_D)?, sem))
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::nn::net;
    use crate::weights::{NamedTensor, WeightMeta};
    use rand::{Rng, SeedableRng};
    use tch::nn;

    /// Random weights of `arch` (fixed seed) with non-trivial BatchNorm statistics.
    pub(crate) fn random_weights(arch: Arch, classes: usize) -> WeightSet {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let tensors = arch
            .parameters(classes)
            .into_iter()
            .map(|(name, shape)| {
                let n: usize = shape.iter().product();
                let fan_in: usize = shape.iter().skip(1).product::<usize>().max(1);
                let scale = (2.0 / fan_in as f32).sqrt();
                let data = (0..n)
                    .map(|_| {
                        let u: f32 = rng.random_range(-1.0..1.0);
                        if name.ends_with("running_var") {
                            0.5 + u.abs()
                        } else if name.ends_with(".weight") && shape.len() == 1 {
                            1.0 + 0.3 * u
                        } else if shape.len() == 1 {
                            0.1 * u
                        } else {
                            scale * u
                        }
                    })
                    .collect();
                NamedTensor { name, shape, data }
            })
            .collect();
        let meta = WeightMeta {
            arch,
            num_classes: classes,
            class_names: Vec::new(),
            recipe_hash: None,
            source: "<test>".into(),
        };
        WeightSet::checked(std::path::Path::new("<test>"), meta, tensors).unwrap()
    }

    fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
        (a.to_kind(Kind::Float) - b.to_kind(Kind::Float))
            .abs()
            .max()
            .double_value(&[])
    }

    /// Every layout (folded BatchNorm, conv1a on channels-last strides, ReLU fused or after the
    /// pools) computes what the eager tch modules compute, for every architecture.
    #[test]
    fn fast_executors_match_eager_modules() {
        // The libtorch of this project registers oneDNN's fused convolution: the default
        // layout must use it (else the fused path would go untested).
        assert!(crate::nn::shim::fused_conv_available());
        // A deterministic image-like input in [0, 1].
        let x = ((Tensor::arange(40 * 56, (Kind::Float, tch::Device::Cpu)) * 0.37).sin() * 0.5
            + 0.5)
            .view([1, 1, 40, 56]);
        for (arch, classes) in [(Arch::SpV1, 0), (Arch::Sp, 0), (Arch::Ssp, 4)] {
            let w = random_weights(arch, classes);
            let mut vs = nn::VarStore::new(tch::Device::Cpu);
            let eager = net::build(&vs, arch, classes);
            net::load_into(&mut vs, &w).unwrap();
            let want = tch::no_grad(|| eager.forward(&x, false, true));
            for layout in [
                FastLayout::ChannelsLast,
                FastLayout::ChannelsLastUnfused,
                FastLayout::Blocked,
            ] {
                let fast = OneDnnNet::new(&w, Kind::Float, layout).unwrap();
                assert_eq!(fast.is_fused(), layout == FastLayout::ChannelsLast);
                let got = tch::no_grad(|| fast.forward(&x, true)).unwrap();
                assert_eq!(got.logits.size(), want.logits.size());
                assert_eq!(got.descriptors.size(), want.descriptors.size());
                let dl = max_abs(&got.logits, &want.logits);
                let dd = max_abs(&got.descriptors, &want.descriptors);
                assert!(dl < 1e-3 && dd < 1e-4, "{arch:?} {layout:?}: {dl} {dd}");
                match (&got.semantic, &want.semantic) {
                    (Some(g), Some(e)) => {
                        let ds = max_abs(g, e);
                        assert!(ds < 1e-3, "{arch:?} {layout:?} semantic: {ds}");
                    }
                    (None, None) => {}
                    _ => panic!("{arch:?} {layout:?}: semantic head presence differs"),
                }
            }
            // bf16: same maths with an 8-bit mantissa.
            for layout in [FastLayout::ChannelsLast, FastLayout::ChannelsLastUnfused] {
                let fast = OneDnnNet::new(&w, Kind::BFloat16, layout).unwrap();
                let got = tch::no_grad(|| fast.forward(&x, false)).unwrap();
                let cos = (&got.descriptors * &want.descriptors)
                    .sum_dim_intlist(1, false, Kind::Float)
                    .min()
                    .double_value(&[]);
                assert!(
                    cos > 0.98,
                    "{arch:?} {layout:?} bf16 worst descriptor cosine {cos}"
                );
                assert!(got.semantic.is_none());
            }
        }
    }

    #[test]
    fn unit_cells_normalises_each_descriptor() {
        let mut v = vec![3.0, 4.0, 0.0, 0.0, -1.0, 0.0];
        unit_cells(&mut v, 2);
        assert_eq!(v, vec![0.6, 0.8, 0.0, 0.0, -1.0, 0.0]);
    }

    #[test]
    fn half_precision_is_refused() {
        let w = random_weights(Arch::SpV1, 0);
        assert!(OneDnnNet::new(&w, Kind::Half, FastLayout::ChannelsLast).is_err());
    }
}
