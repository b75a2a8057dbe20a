//! Magic Leap's `sp-v1` weights carried into the `sp` / `ssp` architecture, as the starting
//! point of a fine-tuning run (`ssp weights from-v1`).
//!
//! The two architectures have the same convolutions: `sp-v1`'s `conv1a, conv1b, …, conv4b` are
//! `sp`'s `enc1.conv1, enc1.conv2, …, enc4.conv2` (same shapes, pools at the same places), and the
//! heads `convPa, convPb, convDa, convDb` have the same names and shapes. `sp` adds a BatchNorm
//! after every one of them. Each BatchNorm is set so that it is the identity on the data:
//! with `y` the output of the convolution before it, over a batch of calibration images, and
//! `μ_c`, `σ²_c` the per-channel mean and (biased) variance of `y`,
//!
//! `BN(y) = γ (y − μ) / √(σ² + ε) + β` with `γ = √(σ² + ε)`, `β = μ`, running mean `μ`,
//! running variance `σ²`,
//!
//! so `BN(y) = y` exactly at inference (running statistics) and, on the calibration batch, in
//! training mode too (batch statistics); on other batches of similar images it is close to it.
//! The layers are calibrated in order, each on the outputs of the already-calibrated layers
//! before it. The converted network therefore computes `sp-v1`'s logits and descriptors, and a
//! joint training run starts from `sp-v1`'s detector and descriptor instead of from scratch. The
//! semantic head of `ssp` has no counterpart: it keeps tch's default initialisation (seeded).
//!
//! **Licence.** The result is a derivative of Magic Leap's weights, which are licensed for
//! non-commercial research only and whose derivatives may not be distributed: it is for a
//! licensee's own experiments (e.g. whether the semantic head and the multi-task balancing
//! improve a pretrained SuperPoint when fine-tuned). The project ships no such weights
//! (docs/ARCHITECTURE.md, decision 30).

use tch::{nn, Kind, Tensor};

use crate::error::{FeatureError, Result};
use crate::nn::net;
use crate::types::GrayImage;
use crate::weights::{Arch, WeightMeta, WeightSet};

/// BatchNorm epsilon (PyTorch's default, as the `net` module's BatchNorms).
const BN_EPS: f64 = 1e-5;

/// `sp-v1` convolution → (`sp` convolution, the BatchNorm after it), in network order.
pub const V1_TO_SP: [(&str, &str, &str); 12] = [
    ("conv1a", "enc1.conv1", "enc1.bn1"),
    ("conv1b", "enc1.conv2", "enc1.bn2"),
    ("conv2a", "enc2.conv1", "enc2.bn1"),
    ("conv2b", "enc2.conv2", "enc2.bn2"),
    ("conv3a", "enc3.conv1", "enc3.bn1"),
    ("conv3b", "enc3.conv2", "enc3.bn2"),
    ("conv4a", "enc4.conv1", "enc4.bn1"),
    ("conv4b", "enc4.conv2", "enc4.bn2"),
    ("convPa", "convPa", "bnPa"),
    ("convPb", "convPb", "bnPb"),
    ("convDa", "convDa", "bnDa"),
    ("convDb", "convDb", "bnDb"),
];

/// Converts `v1` (`sp-v1` weights) into `arch` (`sp` or `ssp` with `num_classes` classes),
/// calibrating the BatchNorms on `images` (see the module doc; all of one size, at least 8x8,
/// e.g. the training size). The semantic head is initialised from `seed`. The metadata names
/// the source; `class_names` may be empty.
pub fn sp_from_v1(
    v1: &WeightSet,
    arch: Arch,
    num_classes: usize,
    class_names: Vec<String>,
    images: &[GrayImage],
    seed: i64,
) -> Result<WeightSet> {
    if v1.meta.arch != Arch::SpV1 {
        return Err(FeatureError::ArchMismatch {
            path: v1.meta.source.clone().into(),
            found: v1.meta.arch.name().into(),
            wanted: Arch::SpV1.name().into(),
        });
    }
    if arch == Arch::SpV1 {
        return Err(FeatureError::InvalidConfig {
            name: "arch",
            value: arch.name().into(),
            reason: "the target must be sp or ssp".into(),
        });
    }
    let batch = calibration_batch(images)?;
    tch::manual_seed(seed);
    let vs = nn::VarStore::new(tch::Device::Cpu);
    let _net = net::build(&vs, arch, num_classes);
    let vars = vs.variables();
    let var = |name: &str| -> Result<&Tensor> {
        vars.get(name).ok_or_else(|| FeatureError::MissingTensor {
            path: "<VarStore>".into(),
            arch: arch.name().into(),
            name: name.to_string(),
            expected: vec![],
        })
    };
    let source = |name: &str| -> Result<Tensor> {
        let t = v1.tensors.iter().find(|t| t.name == name).ok_or_else(|| {
            FeatureError::MissingTensor {
                path: v1.meta.source.clone().into(),
                arch: Arch::SpV1.name().into(),
                name: name.to_string(),
                expected: vec![],
            }
        })?;
        let shape: Vec<i64> = t.shape.iter().map(|&d| d as i64).collect();
        Ok(Tensor::f_from_slice(&t.data)?.f_reshape(&shape)?)
    };
    tch::no_grad(|| -> Result<()> {
        for (from, to, _) in V1_TO_SP {
            for p in ["weight", "bias"] {
                let mut v = var(&format!("{to}.{p}"))?.shallow_clone();
                v.f_copy_(&source(&format!("{from}.{p}"))?)?;
            }
        }
        // Calibration forward pass, layer by layer (the network order of `net`).
        let conv = |x: &Tensor, name: &str| -> Result<Tensor> {
            let w = var(&format!("{name}.weight"))?;
            let b = var(&format!("{name}.bias"))?;
            let pad = w.size()[2] / 2;
            Ok(x.f_conv2d(w, Some(b), [1, 1], [pad, pad], [1, 1], 1)?)
        };
        let calibrate = |y: &Tensor, bn: &str| -> Result<()> {
            let mean = y.f_mean_dim([0i64, 2, 3].as_slice(), false, Kind::Float)?;
            let var2 = y.f_var_correction([0i64, 2, 3].as_slice(), 0, false)?;
            var(&format!("{bn}.weight"))?
                .shallow_clone()
                .f_copy_(&(&var2 + BN_EPS).f_sqrt()?)?;
            var(&format!("{bn}.bias"))?.shallow_clone().f_copy_(&mean)?;
            var(&format!("{bn}.running_mean"))?
                .shallow_clone()
                .f_copy_(&mean)?;
            var(&format!("{bn}.running_var"))?
                .shallow_clone()
                .f_copy_(&var2)?;
            Ok(())
        };
        let mut h = batch.shallow_clone();
        for (k, (_, to, bn)) in V1_TO_SP[..8].iter().enumerate() {
            if k > 0 && k % 2 == 0 {
                h = h.f_max_pool2d([2, 2], [2, 2], [0, 0], [1, 1], false)?;
            }
            let y = conv(&h, to)?;
            calibrate(&y, bn)?;
            h = y.f_relu()?;
        }
        for head in [&V1_TO_SP[8..10], &V1_TO_SP[10..12]] {
            let (_, a, bn_a) = head[0];
            let (_, b, bn_b) = head[1];
            let ya = conv(&h, a)?;
            calibrate(&ya, bn_a)?;
            let yb = conv(&ya.f_relu()?, b)?;
            calibrate(&yb, bn_b)?;
        }
        Ok(())
    })?;
    let meta = WeightMeta {
        arch,
        num_classes: if arch == Arch::Ssp { num_classes } else { 0 },
        class_names,
        recipe_hash: None,
        source: format!(
            "sp-v1 ({}) carried into {} by `ssp weights from-v1`, BatchNorms calibrated on {} \
             images of {}x{}",
            v1.meta.source,
            arch.name(),
            images.len(),
            images[0].width(),
            images[0].height()
        ),
    };
    net::weights_from_varstore(&vs, meta)
}

/// The images as one `B x 1 x H x W` batch.
fn calibration_batch(images: &[GrayImage]) -> Result<Tensor> {
    let Some(first) = images.first() else {
        return Err(FeatureError::InvalidConfig {
            name: "calibration images",
            value: "0".into(),
            reason: "need at least one image".into(),
        });
    };
    let (w, h) = (first.width(), first.height());
    if w < 8 || h < 8 {
        return Err(FeatureError::ImageTooSmall {
            what: "for BatchNorm calibration".into(),
            width: w,
            height: h,
            min_width: 8,
            min_height: 8,
        });
    }
    let mut data = Vec::with_capacity(images.len() * w * h);
    for (i, im) in images.iter().enumerate() {
        if im.width() != w || im.height() != h {
            return Err(FeatureError::InvalidConfig {
                name: "calibration images",
                value: format!("image {i} is {}x{}", im.width(), im.height()),
                reason: format!("all must have the size of the first, {w}x{h}"),
            });
        }
        data.extend_from_slice(im.data());
    }
    Ok(Tensor::f_from_slice(&data)?.f_view([images.len() as i64, 1, h as i64, w as i64])?)
}
