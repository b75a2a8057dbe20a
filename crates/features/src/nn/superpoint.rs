//! The SuperPoint / SSp extractor: image -> network (tch) -> post-processing (Rust).
//!
//! The grey image is padded on the right and bottom to a multiple of 8 by replicating its last
//! column and row (so no artificial edge appears at the padding); keypoints are only taken inside
//! the original image and reported in its pixel coordinates (see [`crate::postprocess`]).
//!
//! Precision: `f32` (default), `bf16` (weights and activations in bfloat16; on CPUs with AVX-512
//! BF16 / AMX, oneDNN runs the convolutions on those units), `f16` (CUDA only), `int8` (CPU
//! only: the executor of [`crate::nn::int8`], uint8 activations with calibrated scales, int8
//! weights; needs an [`Int8Scales`] file, see [`SuperPointExtractor::with_int8_scales`]).
//! Outputs are converted to `f32` before post-processing.
//!
//! Executors ([`Backend`]): on the CPU the default is the channels-last oneDNN executor of
//! [`crate::nn::onednn`] (BatchNorm folded, heads merged; the fastest measured, docs/RESULTS.md);
//! `onednn` selects the same executor with oneDNN's blocked layout, `eager` the tch `nn`
//! modules of [`crate::nn::net`] (the training path, and the only one on CUDA). The CUDA path
//! (`--device cuda`, f16/bf16) is written but untested: no GPU was available during development.

use std::path::Path;
use std::time::Instant;

use tch::{nn, Device, Kind};

use crate::error::{FeatureError, Result};
use crate::nn::input::padded_input;
use crate::nn::int8::{Int8Net, Int8Scales};
use crate::nn::net::{self, SuperPointNet};
use crate::nn::onednn::{unit_cells, FastLayout, OneDnnNet, RawHeads};
use crate::postprocess::{self, padded_size, PostConfig, RawMaps, CELL};
use crate::types::{DescriptorKind, Descriptors, Extractor, Features, GrayImage, LabelMap};
use crate::weights::{self, Arch, WeightMeta, WeightSet};

/// Smallest accepted image side: one 8x8 SuperPoint cell.
pub const MIN_IMAGE_SIDE: usize = CELL;

/// Arithmetic precision of the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// 32-bit floats.
    #[default]
    F32,
    /// bfloat16 (CPU with AVX-512 BF16 / AMX, or CUDA).
    Bf16,
    /// IEEE half (CUDA only).
    F16,
    /// uint8 activations and int8 weights (CPU only, calibrated scales).
    Int8,
}

impl Precision {
    /// Parses `f32`, `bf16`, `f16`, `int8`.
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "f32" | "fp32" => Ok(Self::F32),
            "bf16" => Ok(Self::Bf16),
            "f16" | "fp16" | "half" => Ok(Self::F16),
            "int8" | "i8" => Ok(Self::Int8),
            other => Err(FeatureError::InvalidConfig {
                name: "precision",
                value: other.into(),
                reason: "expected f32, bf16, f16 or int8".into(),
            }),
        }
    }

    /// The name `parse` accepts.
    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
            Self::F16 => "f16",
            Self::Int8 => "int8",
        }
    }

    /// Kind of the float network (the int8 executor keeps f32 weights for the eager modules).
    fn kind(self) -> Kind {
        match self {
            Self::F32 | Self::Int8 => Kind::Float,
            Self::Bf16 => Kind::BFloat16,
            Self::F16 => Kind::Half,
        }
    }
}

/// Which executor runs the network.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Backend {
    /// On the CPU with oneDNN: the channels-last executor; otherwise tch eager.
    #[default]
    Auto,
    /// tch `nn` modules, eager (any device; the training path).
    Eager,
    /// The oneDNN executor of [`crate::nn::onednn`] with oneDNN's blocked layout (CPU only).
    OneDnn,
    /// The oneDNN executor of [`crate::nn::onednn`] with channels-last tensors (CPU only), ReLU
    /// fused into the convolutions.
    ChannelsLast,
    /// As [`Backend::ChannelsLast`] with the ReLU as its own pass (for comparison).
    ChannelsLastUnfused,
}

impl Backend {
    /// Parses `auto`, `eager`, `onednn` (alias `blocked`), `channels-last` (alias `cl`),
    /// `channels-last-unfused` (alias `cl-unfused`).
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "auto" => Ok(Self::Auto),
            "eager" => Ok(Self::Eager),
            "onednn" | "mkldnn" | "blocked" => Ok(Self::OneDnn),
            "channels-last" | "cl" => Ok(Self::ChannelsLast),
            "channels-last-unfused" | "cl-unfused" => Ok(Self::ChannelsLastUnfused),
            other => Err(FeatureError::InvalidConfig {
                name: "backend",
                value: other.into(),
                reason: "expected auto, eager, onednn, channels-last or channels-last-unfused"
                    .into(),
            }),
        }
    }
}

/// Where the network runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceChoice {
    /// CPU.
    #[default]
    Cpu,
    /// CUDA device `n`.
    Cuda(usize),
}

impl DeviceChoice {
    /// Parses `cpu`, `cuda`, `cuda:N`.
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda(0)),
            other => other
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(Self::Cuda)
                .ok_or_else(|| FeatureError::InvalidConfig {
                    name: "device",
                    value: other.into(),
                    reason: "expected cpu, cuda or cuda:N".into(),
                }),
        }
    }

    /// The tch device, or an error if libtorch has no such device.
    pub fn to_tch(self) -> Result<Device> {
        match self {
            Self::Cpu => Ok(Device::Cpu),
            Self::Cuda(n) => {
                if tch::Cuda::is_available() && (n as i64) < tch::Cuda::device_count() {
                    Ok(Device::Cuda(n))
                } else {
                    Err(FeatureError::DeviceUnavailable(format!(
                        "cuda:{n} (CUDA available: {}, devices: {})",
                        tch::Cuda::is_available(),
                        tch::Cuda::device_count()
                    )))
                }
            }
        }
    }
}

/// Options of the SuperPoint extractor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SuperPointOptions {
    /// Device.
    pub device: DeviceChoice,
    /// Precision.
    pub precision: Precision,
    /// Intra-op threads of libtorch (global setting; `None` keeps libtorch's default).
    pub threads: Option<usize>,
    /// Post-processing.
    pub post: PostConfig,
    /// Run the semantic head (`ssp` only): per-keypoint classes and the label map.
    pub semantic: bool,
    /// With `semantic`: also the dense label map of the image (`true`, the default). `false`
    /// gives only the keypoints' classes, sampled from the head's logits at the cells
    /// ([`CellClasses`]), which skips the full-size upsampling and argmax (what SLAM needs).
    pub label_map: bool,
    /// Executor.
    pub backend: Backend,
}

impl Default for SuperPointOptions {
    fn default() -> Self {
        Self {
            device: DeviceChoice::Cpu,
            precision: Precision::F32,
            threads: None,
            post: PostConfig::default(),
            semantic: false,
            label_map: true,
            backend: Backend::Auto,
        }
    }
}

/// Network output of one image as plain arrays.
#[derive(Debug, Clone, PartialEq)]
pub struct RawOutput {
    /// Detector logits and coarse descriptors.
    pub maps: RawMaps,
    /// Label map of the original image size (semantic head).
    pub labels: Option<LabelMap>,
    /// The semantic logits at the cells, when the label map was not asked for.
    pub class_cells: Option<CellClasses>,
    /// Seconds spent in the network (including tensor transfers).
    pub network_seconds: f64,
}

/// The semantic head's logits at the cells (`C x H/8 x W/8`, class-major), from which a
/// pixel's class is taken as the dense label map would give it: the logits interpolated
/// bilinearly as `upsample_bilinear2d(align_corners = false)` does (source coordinate
/// `u = (x + ½)/8 − ½`, clamped at 0, neighbours `⌊u⌋` and `min(⌊u⌋ + 1, W/8 − 1)`), then the
/// first largest.
#[derive(Debug, Clone, PartialEq)]
pub struct CellClasses {
    /// Classes.
    pub classes: usize,
    /// Cell rows.
    pub hc: usize,
    /// Cell columns.
    pub wc: usize,
    /// Logits, `classes x hc x wc`.
    pub logits: Vec<f32>,
}

impl CellClasses {
    /// The class at pixel `(x, y)` of the (padded) image; `None` outside it or without classes.
    pub fn class_at(&self, x: usize, y: usize) -> Option<u16> {
        if self.classes == 0 || x >= 8 * self.wc || y >= 8 * self.hc {
            return None;
        }
        let source = |p: usize, n: usize| {
            let u = ((p as f32 + 0.5) / 8.0 - 0.5).max(0.0);
            let i0 = (u.floor() as usize).min(n - 1);
            let i1 = (i0 + 1).min(n - 1);
            let l1 = u - i0 as f32;
            (i0, i1, 1.0 - l1, l1)
        };
        let (x0, x1, wx0, wx1) = source(x, self.wc);
        let (y0, y1, wy0, wy1) = source(y, self.hc);
        let plane = self.hc * self.wc;
        let mut best: Option<(usize, f32)> = None;
        for c in 0..self.classes {
            // A logit vector shorter than its dimensions say has no class (never indexed out).
            let m = self.logits.get(c * plane..(c + 1) * plane)?;
            let at = |yy: usize, xx: usize| m[yy * self.wc + xx];
            let v = wy0 * (wx0 * at(y0, x0) + wx1 * at(y0, x1))
                + wy1 * (wx0 * at(y1, x0) + wx1 * at(y1, x1));
            if best.is_none_or(|(_, b)| v > b) {
                best = Some((c, v));
            }
        }
        best.map(|(c, _)| c.min(usize::from(u16::MAX)) as u16)
    }
}

/// SuperPoint / SSp extractor.
pub struct SuperPointExtractor {
    arch: Arch,
    meta: WeightMeta,
    net: Box<dyn SuperPointNet>,
    _vs: nn::VarStore,
    fast: Option<OneDnnNet>,
    int8: Option<Int8Net>,
    device: Device,
    options: SuperPointOptions,
}

impl std::fmt::Debug for SuperPointExtractor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SuperPointExtractor")
            .field("arch", &self.arch)
            .field("device", &self.device)
            .field("options", &self.options)
            .finish()
    }
}

/// Reads weights from `.gguf` (Magic Leap's file) or safetensors; `arch` checks the file's
/// architecture. Same as [`weights::read_weights`] (kept here for existing callers).
pub fn load_weights(path: &Path, arch: Option<Arch>) -> Result<WeightSet> {
    weights::read_weights(path, arch)
}

impl SuperPointExtractor {
    /// Builds the network for `w` and loads it (`Precision::Int8` needs
    /// [`Self::with_int8_scales`]).
    pub fn new(w: &WeightSet, options: SuperPointOptions) -> Result<Self> {
        Self::with_int8_scales(w, options, None)
    }

    /// Builds the network for `w`; `scales` (with the path of their file, for messages) are the
    /// activation scales of the int8 executor, required with `Precision::Int8`, ignored
    /// otherwise.
    pub fn with_int8_scales(
        w: &WeightSet,
        options: SuperPointOptions,
        scales: Option<(&Int8Scales, &Path)>,
    ) -> Result<Self> {
        options.post.validate()?;
        let device = options.device.to_tch()?;
        if options.precision == Precision::F16 && device == Device::Cpu {
            return Err(FeatureError::InvalidConfig {
                name: "precision",
                value: "f16".into(),
                reason: "half precision needs CUDA; use bf16 on the CPU".into(),
            });
        }
        if let Some(t) = options.threads {
            if t == 0 {
                return Err(FeatureError::InvalidConfig {
                    name: "threads",
                    value: "0".into(),
                    reason: "need at least one thread".into(),
                });
            }
            tch::set_num_threads(t as i32);
        }
        if options.semantic && w.meta.arch != Arch::Ssp {
            return Err(FeatureError::InvalidConfig {
                name: "semantic",
                value: w.meta.arch.name().into(),
                reason: "only ssp has a semantic head".into(),
            });
        }
        let mut vs = nn::VarStore::new(device);
        let net = net::build(&vs, w.meta.arch, w.meta.num_classes);
        net::load_into(&mut vs, w)?;
        match options.precision {
            Precision::F32 => {}
            Precision::Bf16 => vs.bfloat16(),
            Precision::F16 => vs.half(),
            Precision::Int8 => {}
        }
        vs.freeze();
        let int8 = if options.precision == Precision::Int8 {
            if device != Device::Cpu
                || !matches!(options.backend, Backend::Auto | Backend::ChannelsLast)
            {
                return Err(FeatureError::InvalidConfig {
                    name: "precision",
                    value: "int8".into(),
                    reason: format!(
                        "the int8 executor runs on the CPU with backend auto or channels-last, not {:?} on {:?}",
                        options.backend, options.device
                    ),
                });
            }
            let Some((s, path)) = scales else {
                return Err(FeatureError::InvalidConfig {
                    name: "precision",
                    value: "int8".into(),
                    reason: format!(
                        "int8 needs activation scales for {} (a file made by `ssp weights calibrate`, --int8-scales FILE)",
                        w.meta.arch.name()
                    ),
                });
            };
            Some(Int8Net::new(w, s, path)?)
        } else {
            None
        };
        let layout = match options.backend {
            Backend::Eager => None,
            Backend::Auto => (device == Device::Cpu && tch::utils::has_mkldnn())
                .then_some(FastLayout::ChannelsLast),
            Backend::OneDnn | Backend::ChannelsLast | Backend::ChannelsLastUnfused => {
                if device != Device::Cpu {
                    return Err(FeatureError::InvalidConfig {
                        name: "backend",
                        value: format!("{:?}", options.backend),
                        reason: "the oneDNN executors run on the CPU only".into(),
                    });
                }
                Some(match options.backend {
                    Backend::OneDnn => FastLayout::Blocked,
                    Backend::ChannelsLastUnfused => FastLayout::ChannelsLastUnfused,
                    _ => FastLayout::ChannelsLast,
                })
            }
        };
        let fast = match layout {
            Some(l) if int8.is_none() => Some(OneDnnNet::new(w, options.precision.kind(), l)?),
            _ => None,
        };
        Ok(Self {
            arch: w.meta.arch,
            meta: w.meta.clone(),
            net,
            _vs: vs,
            fast,
            int8,
            device,
            options,
        })
    }

    /// Loads weights from a file (see [`load_weights`]) and builds the extractor.
    pub fn from_file(path: &Path, arch: Option<Arch>, options: SuperPointOptions) -> Result<Self> {
        Self::new(&load_weights(path, arch)?, options)
    }

    /// The architecture.
    pub fn arch(&self) -> Arch {
        self.arch
    }

    /// The options.
    pub fn options(&self) -> &SuperPointOptions {
        &self.options
    }

    /// Changes the post-processing parameters.
    pub fn set_post(&mut self, post: PostConfig) -> Result<()> {
        post.validate()?;
        self.options.post = post;
        Ok(())
    }

    /// Runs the network on `image` (padded to a multiple of 8) and returns its raw maps.
    pub fn forward_raw(&self, image: &GrayImage) -> Result<RawOutput> {
        let (w, h) = (image.width(), image.height());
        if w < MIN_IMAGE_SIDE || h < MIN_IMAGE_SIDE {
            return Err(FeatureError::ImageTooSmall {
                what: "input".into(),
                width: w,
                height: h,
                min_width: MIN_IMAGE_SIDE,
                min_height: MIN_IMAGE_SIDE,
            });
        }
        let t0 = Instant::now();
        let (w8, h8) = padded_size(w, h);
        let kind = self.options.precision.kind();
        let semantic = self.options.semantic;
        let out = tch::no_grad(|| -> Result<_> {
            // The fast executors leave the descriptors unnormalised: that is done below, in
            // the copy to the host (`unit_cells`).
            // The fast executors give the semantic logits at the cells, the eager network
            // upsampled to the input size.
            let at_cells = self.int8.is_some() || self.fast.is_some();
            let o = match (&self.int8, &self.fast) {
                (Some(q), _) => q.forward_image(image, semantic)?,
                (None, Some(f)) => f.forward_heads(&padded_input(image)?, semantic)?,
                (None, None) => {
                    let x = padded_input(image)?
                        .f_to_device(self.device)?
                        .f_to_kind(kind)?;
                    let o = self.net.forward(&x, false, semantic);
                    RawHeads {
                        logits: o.logits,
                        descriptors: o.descriptors,
                        descriptors_normalised: true,
                        semantic: o.semantic,
                    }
                }
            };
            let logits = o
                .logits
                .f_to_kind(Kind::Float)?
                .f_to_device(Device::Cpu)?
                .f_contiguous()?
                .f_flatten(0, -1)?;
            // `B x 256 x Hc x Wc` -> cell-major `Hc x Wc x 256` (a no-op copy for the
            // channels-last executor, whose memory is already in this order).
            let desc = o
                .descriptors
                .f_permute([0, 2, 3, 1])?
                .f_to_kind(Kind::Float)?
                .f_to_device(Device::Cpu)?
                .f_contiguous()?
                .f_flatten(0, -1)?;
            let (semantic, cells) = match o.semantic {
                Some(s) if at_cells && !self.options.label_map => {
                    let size = s.size();
                    let logits = s
                        .f_to_kind(Kind::Float)?
                        .f_to_device(Device::Cpu)?
                        .f_contiguous()?
                        .f_flatten(0, -1)?;
                    let cells = CellClasses {
                        classes: size[1] as usize,
                        hc: size[2] as usize,
                        wc: size[3] as usize,
                        logits: Vec::<f32>::try_from(&logits)?,
                    };
                    (None, Some(cells))
                }
                Some(s) if at_cells => (
                    Some(s.f_upsample_bilinear2d([h8 as i64, w8 as i64], false, None, None)?),
                    None,
                ),
                s => (s, None),
            };
            let labels = match semantic {
                Some(s) => {
                    let lab = s
                        .f_argmax(1, false)?
                        .f_narrow(1, 0, h as i64)?
                        .f_narrow(2, 0, w as i64)?
                        .f_to_device(Device::Cpu)?
                        .f_contiguous()?
                        .f_flatten(0, -1)?;
                    Some(Vec::<i64>::try_from(&lab)?)
                }
                None => None,
            };
            let mut desc = Vec::<f32>::try_from(&desc)?;
            if !o.descriptors_normalised {
                unit_cells(&mut desc, weights::DESCRIPTOR_DIM);
            }
            Ok((Vec::<f32>::try_from(&logits)?, desc, labels, cells))
        })?;
        let (logits, descriptors, labels, class_cells) = out;
        let maps = RawMaps {
            hc: h8 / CELL,
            wc: w8 / CELL,
            logits,
            dim: weights::DESCRIPTOR_DIM,
            descriptors,
        };
        let labels = labels.map(|l| LabelMap {
            width: w,
            height: h,
            labels: l
                .into_iter()
                .map(|v| v.clamp(0, i64::from(u16::MAX)) as u16)
                .collect(),
            class_names: self.meta.class_names.clone(),
        });
        Ok(RawOutput {
            maps,
            labels,
            class_cells,
            network_seconds: t0.elapsed().as_secs_f64(),
        })
    }

    /// Post-processes raw maps of an image of `width x height`.
    pub fn finish(&self, raw: RawOutput, width: usize, height: usize) -> Result<Features> {
        let (mut keypoints, desc) =
            postprocess::postprocess(&raw.maps, width, height, &self.options.post)?;
        let pixel = |k: &crate::types::Keypoint| {
            (
                (k.x.round().max(0.0) as usize).min(width - 1),
                (k.y.round().max(0.0) as usize).min(height - 1),
            )
        };
        if let Some(l) = &raw.labels {
            for k in &mut keypoints {
                let (x, y) = pixel(k);
                k.class = l.labels.get(y * width + x).copied();
            }
        } else if let Some(c) = &raw.class_cells {
            for k in &mut keypoints {
                let (x, y) = pixel(k);
                k.class = c.class_at(x, y);
            }
        }
        Ok(Features {
            width,
            height,
            keypoints,
            descriptors: Descriptors::Float {
                dim: raw.maps.dim,
                data: desc,
            },
            labels: raw.labels,
        })
    }
}

impl Extractor for SuperPointExtractor {
    fn name(&self) -> &str {
        self.arch.name()
    }

    fn descriptor_kind(&self) -> DescriptorKind {
        DescriptorKind::Float
    }

    fn extract(&mut self, image: &GrayImage) -> Result<Features> {
        let raw = self.forward_raw(image)?;
        self.finish(raw, image.width(), image.height())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Tensor;

    /// The class taken from the cells is the argmax of libtorch's bilinear upsampling
    /// (`align_corners = false`) at every pixel.
    #[test]
    fn cell_classes_match_the_upsampled_argmax() {
        tch::manual_seed(7);
        let (c, hc, wc) = (5i64, 4i64, 6i64);
        let logits = Tensor::randn([1, c, hc, wc], (Kind::Float, Device::Cpu));
        let labels = logits
            .upsample_bilinear2d([8 * hc, 8 * wc], false, None, None)
            .argmax(1, false)
            .flatten(0, -1);
        let labels = Vec::<i64>::try_from(&labels).unwrap();
        let cells = CellClasses {
            classes: c as usize,
            hc: hc as usize,
            wc: wc as usize,
            logits: Vec::<f32>::try_from(&logits.flatten(0, -1)).unwrap(),
        };
        let w = 8 * wc as usize;
        let differ = labels
            .iter()
            .enumerate()
            .filter(|&(i, &l)| cells.class_at(i % w, i / w) != Some(l as u16))
            .count();
        assert_eq!(differ, 0, "of {}", labels.len());
        assert_eq!(cells.class_at(w, 0), None);
        let short = CellClasses {
            logits: vec![0.0; 3],
            ..cells
        };
        assert_eq!(short.class_at(0, 0), None);
    }
}
