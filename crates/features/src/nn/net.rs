//! The SuperPoint networks on tch `nn` (feature `nn`).
//!
//! * `sp-v1` — Magic Leap's SuperPoint (DeTone, Malisiewicz, Rabinovich 2018, "SuperPoint:
//!   Self-Supervised Interest Point Detection and Description"): VGG-style encoder
//!   `conv1a..conv4b` (3x3, 64-64-64-64-128-128-128-128, ReLU), 2x2 max-pool after conv1b, conv2b
//!   and conv3b; detector head `convPa` 3x3 -> 256 + ReLU, `convPb` 1x1 -> 65; descriptor head
//!   `convDa` 3x3 -> 256 + ReLU, `convDb` 1x1 -> 256, then `d / ||d||_2` over channels.
//! * `sp` — the Semantic SuperPoint paper's baseline (Gama et al. 2022, built on
//!   pytorch-superpoint): encoder of U-Net `double_conv` blocks, each `2 x (conv3x3 - BN - ReLU)`,
//!   64-64, pool, 64-64, pool, 128-128, pool, 128-128; heads as above with BatchNorm after every
//!   conv (`conv3x3 -> 256 - BN - ReLU`, `conv1x1 -> 65 - BN`; `conv3x3 -> 256 - BN - ReLU`,
//!   `conv1x1 -> 256 - BN`, then L2 normalisation).
//! * `ssp` — `sp` plus a semantic head `conv3x3 -> 256 - BN - ReLU`, `conv1x1 -> C`, logits
//!   upsampled bilinearly (`align_corners=False`) to the input size. The head is evaluated only
//!   when asked for, so `ssp` without `--semantic` costs what `sp` costs.
//!
//! All convolutions have biases and "same" padding. BatchNorm uses PyTorch's defaults
//! (eps 1e-5, momentum 0.1); inference uses running statistics (`train = false`).

use tch::nn;
use tch::{Kind, Tensor};

use crate::error::{FeatureError, Result};
use crate::postprocess::DETECTOR_CHANNELS;
use crate::weights::{Arch, WeightSet, DESCRIPTOR_DIM};

/// Norm floor of the descriptor normalisation.
const NORM_EPS: f64 = 1e-12;
/// Max-pool window and stride.
const POOL: i64 = 2;

/// Raw network outputs.
#[derive(Debug)]
pub struct NetOutput {
    /// Detector logits `B x 65 x H/8 x W/8`.
    pub logits: Tensor,
    /// Unit descriptors `B x 256 x H/8 x W/8`.
    pub descriptors: Tensor,
    /// Semantic logits `B x C x H x W` when asked for (`ssp` only).
    pub semantic: Option<Tensor>,
}

/// A SuperPoint-family network.
pub trait SuperPointNet: Send {
    /// Forward pass of a `B x 1 x H x W` batch (`H`, `W` multiples of 8).
    fn forward(&self, x: &Tensor, train: bool, semantic: bool) -> NetOutput;
}

fn conv(p: nn::Path<'_>, i: i64, o: i64, k: i64) -> nn::Conv2D {
    let cfg = nn::ConvConfig {
        padding: k / 2,
        ..Default::default()
    };
    nn::conv2d(p, i, o, k, cfg)
}

fn l2_normalise(d: &Tensor) -> Tensor {
    let n = d
        .square()
        .sum_dim_intlist(1, true, d.kind())
        .sqrt()
        .clamp_min(NORM_EPS);
    d / n
}

/// Magic Leap's SuperPoint v1.
#[derive(Debug)]
pub struct SuperPointV1 {
    encoder: Vec<nn::Conv2D>,
    pa: nn::Conv2D,
    pb: nn::Conv2D,
    da: nn::Conv2D,
    db: nn::Conv2D,
}

impl SuperPointV1 {
    /// Creates the variables under `p`.
    pub fn new(p: &nn::Path<'_>) -> Self {
        let names = [
            "conv1a", "conv1b", "conv2a", "conv2b", "conv3a", "conv3b", "conv4a", "conv4b",
        ];
        let chans = [
            (1, 64),
            (64, 64),
            (64, 64),
            (64, 64),
            (64, 128),
            (128, 128),
            (128, 128),
            (128, 128),
        ];
        let encoder = names
            .iter()
            .zip(chans)
            .map(|(n, (i, o))| conv(p / *n, i, o, 3))
            .collect();
        Self {
            encoder,
            pa: conv(p / "convPa", 128, 256, 3),
            pb: conv(p / "convPb", 256, DETECTOR_CHANNELS as i64, 1),
            da: conv(p / "convDa", 128, 256, 3),
            db: conv(p / "convDb", 256, DESCRIPTOR_DIM as i64, 1),
        }
    }
}

impl SuperPointNet for SuperPointV1 {
    fn forward(&self, x: &Tensor, train: bool, _semantic: bool) -> NetOutput {
        let mut h = x.shallow_clone();
        for (i, c) in self.encoder.iter().enumerate() {
            h = h.apply_t(c, train).relu();
            if i % 2 == 1 && i < 7 {
                h = h.max_pool2d([POOL, POOL], [POOL, POOL], [0, 0], [1, 1], false);
            }
        }
        let logits = h.apply_t(&self.pa, train).relu().apply_t(&self.pb, train);
        let descriptors = l2_normalise(&h.apply_t(&self.da, train).relu().apply_t(&self.db, train));
        NetOutput {
            logits,
            descriptors,
            semantic: None,
        }
    }
}

/// `2 x (conv3x3 - BN - ReLU)`.
#[derive(Debug)]
struct DoubleConv {
    c1: nn::Conv2D,
    b1: nn::BatchNorm,
    c2: nn::Conv2D,
    b2: nn::BatchNorm,
}

impl DoubleConv {
    fn new(p: &nn::Path<'_>, i: i64, o: i64) -> Self {
        Self {
            c1: conv(p / "conv1", i, o, 3),
            b1: nn::batch_norm2d(p / "bn1", o, Default::default()),
            c2: conv(p / "conv2", o, o, 3),
            b2: nn::batch_norm2d(p / "bn2", o, Default::default()),
        }
    }

    fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        x.apply_t(&self.c1, train)
            .apply_t(&self.b1, train)
            .relu()
            .apply_t(&self.c2, train)
            .apply_t(&self.b2, train)
            .relu()
    }
}

/// A `conv3x3 - BN - ReLU - conv1x1 (- BN)` head.
#[derive(Debug)]
struct Head {
    ca: nn::Conv2D,
    ba: nn::BatchNorm,
    cb: nn::Conv2D,
    bb: Option<nn::BatchNorm>,
}

impl Head {
    fn new(p: &nn::Path<'_>, tag: &str, out: i64, final_bn: bool) -> Self {
        Self {
            ca: conv(p / format!("conv{tag}a"), 128, 256, 3),
            ba: nn::batch_norm2d(p / format!("bn{tag}a"), 256, Default::default()),
            cb: conv(p / format!("conv{tag}b"), 256, out, 1),
            bb: final_bn
                .then(|| nn::batch_norm2d(p / format!("bn{tag}b"), out, Default::default())),
        }
    }

    fn forward(&self, x: &Tensor, train: bool) -> Tensor {
        let h = x
            .apply_t(&self.ca, train)
            .apply_t(&self.ba, train)
            .relu()
            .apply_t(&self.cb, train);
        match &self.bb {
            Some(b) => h.apply_t(b, train),
            None => h,
        }
    }
}

/// The SSp paper's SuperPoint (`sp`) and Semantic SuperPoint (`ssp`).
#[derive(Debug)]
pub struct SemanticSuperPoint {
    encoder: Vec<DoubleConv>,
    det: Head,
    desc: Head,
    sem: Option<Head>,
}

impl SemanticSuperPoint {
    /// Creates the variables under `p`; `num_classes = None` builds `sp` (no semantic head).
    pub fn new(p: &nn::Path<'_>, num_classes: Option<usize>) -> Self {
        let chans = [(1, 64), (64, 64), (64, 128), (128, 128)];
        let encoder = chans
            .iter()
            .enumerate()
            .map(|(b, &(i, o))| DoubleConv::new(&(p / format!("enc{}", b + 1)), i, o))
            .collect();
        Self {
            encoder,
            det: Head::new(p, "P", DETECTOR_CHANNELS as i64, true),
            desc: Head::new(p, "D", DESCRIPTOR_DIM as i64, true),
            sem: num_classes.map(|c| Head::new(p, "S", c as i64, false)),
        }
    }
}

impl SuperPointNet for SemanticSuperPoint {
    fn forward(&self, x: &Tensor, train: bool, semantic: bool) -> NetOutput {
        let mut h = x.shallow_clone();
        for (i, blk) in self.encoder.iter().enumerate() {
            if i > 0 {
                h = h.max_pool2d([POOL, POOL], [POOL, POOL], [0, 0], [1, 1], false);
            }
            h = blk.forward(&h, train);
        }
        let logits = self.det.forward(&h, train);
        let descriptors = l2_normalise(&self.desc.forward(&h, train));
        let semantic = match (&self.sem, semantic) {
            (Some(s), true) => {
                let size = x.size();
                let small = s.forward(&h, train);
                Some(small.upsample_bilinear2d([size[2], size[3]], false, None, None))
            }
            _ => None,
        };
        NetOutput {
            logits,
            descriptors,
            semantic,
        }
    }
}

/// Builds the network of `arch` in `vs` (classes only matter for `ssp`).
pub fn build(vs: &nn::VarStore, arch: Arch, num_classes: usize) -> Box<dyn SuperPointNet> {
    let root = vs.root();
    match arch {
        Arch::SpV1 => Box::new(SuperPointV1::new(&root)),
        Arch::Sp => Box::new(SemanticSuperPoint::new(&root, None)),
        Arch::Ssp => Box::new(SemanticSuperPoint::new(&root, Some(num_classes))),
    }
}

/// Copies `w` into the variables of `vs` (checking every name and shape).
pub fn load_into(vs: &mut nn::VarStore, w: &WeightSet) -> Result<()> {
    let vars = vs.variables();
    let device = vs.device();
    tch::no_grad(|| -> Result<()> {
        for t in &w.tensors {
            let Some(var) = vars.get(&t.name) else {
                return Err(FeatureError::UnexpectedTensor {
                    path: w.meta.source.clone().into(),
                    arch: w.meta.arch.name().into(),
                    name: t.name.clone(),
                });
            };
            let want: Vec<usize> = var.size().iter().map(|&d| d as usize).collect();
            if want != t.shape {
                return Err(FeatureError::ShapeMismatch {
                    path: w.meta.source.clone().into(),
                    arch: w.meta.arch.name().into(),
                    name: t.name.clone(),
                    expected: want,
                    found: t.shape.clone(),
                });
            }
            let shape: Vec<i64> = t.shape.iter().map(|&d| d as i64).collect();
            let src = Tensor::f_from_slice(&t.data)?
                .f_reshape(&shape)?
                .f_to_kind(var.kind())?
                .f_to_device(device)?;
            let mut var = var.shallow_clone();
            var.f_copy_(&src)?;
        }
        Ok(())
    })?;
    if vars.len() != w.tensors.len() {
        return Err(FeatureError::InvalidConfig {
            name: "weights",
            value: format!("{} tensors", w.tensors.len()),
            reason: format!("the network has {} variables", vars.len()),
        });
    }
    Ok(())
}

/// Reads the variables of `vs` back into a [`WeightSet`] (f32), e.g. to save trained weights.
pub fn weights_from_varstore(
    vs: &nn::VarStore,
    meta: crate::weights::WeightMeta,
) -> Result<WeightSet> {
    let vars = vs.variables();
    let mut tensors = Vec::with_capacity(vars.len());
    for (name, shape) in meta.arch.parameters(meta.num_classes) {
        let Some(v) = vars.get(&name) else {
            return Err(FeatureError::MissingTensor {
                path: "<VarStore>".into(),
                arch: meta.arch.name().into(),
                name,
                expected: shape,
            });
        };
        let flat = v
            .f_to_kind(Kind::Float)?
            .f_to_device(tch::Device::Cpu)?
            .f_flatten(0, -1)?;
        let data = Vec::<f32>::try_from(&flat)?;
        tensors.push(crate::weights::NamedTensor { name, shape, data });
    }
    WeightSet::checked(std::path::Path::new("<VarStore>"), meta, tensors)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn varstore_matches_parameter_lists() {
        for (arch, c) in [(Arch::SpV1, 0), (Arch::Sp, 0), (Arch::Ssp, 5)] {
            let vs = nn::VarStore::new(tch::Device::Cpu);
            let _net = build(&vs, arch, c);
            let mut got: Vec<(String, Vec<usize>)> = vs
                .variables()
                .into_iter()
                .map(|(n, t)| (n, t.size().iter().map(|&d| d as usize).collect()))
                .collect();
            got.sort();
            let mut want = arch.parameters(c);
            want.sort();
            assert_eq!(got, want, "{arch:?}");
        }
    }

    #[test]
    fn output_shapes() {
        let vs = nn::VarStore::new(tch::Device::Cpu);
        let net = build(&vs, Arch::Ssp, 3);
        let x = Tensor::zeros([1, 1, 32, 48], (Kind::Float, tch::Device::Cpu));
        let o = tch::no_grad(|| net.forward(&x, false, true));
        assert_eq!(o.logits.size(), vec![1, 65, 4, 6]);
        assert_eq!(o.descriptors.size(), vec![1, 256, 4, 6]);
        assert_eq!(o.semantic.map(|s| s.size()), Some(vec![1, 3, 32, 48]));
    }
}
