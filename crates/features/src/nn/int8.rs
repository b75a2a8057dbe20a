//! INT8 CPU inference for the SuperPoint family (feature `nn`) on oneDNN's quantised
//! convolutions (AMX-INT8 / AVX-512 VNNI kernels where the CPU has them).
//!
//! # Maths
//!
//! Same network as [`crate::nn::onednn`] (BatchNorm folded, four head convolutions), with activations and
//! weights in 8 bits:
//! * activations, all post-ReLU (so zero points are 0): `q = clamp(round(x / s), 0, 255)`
//!   (uint8), `x ~ s q`. The input image (values in `[0, 1]`) has `s = 1/255`; the output of
//!   every ReLU convolution has the scale of its layer in the calibration file
//!   ([`Int8Scales`]), which is also the input scale of the next convolution (a 2x2 max-pool
//!   keeps the scale: the max of quantised values is the quantised max);
//! * weights, symmetric per output channel `o`: `s_w[o] = max |W[o]| / 127`,
//!   `Wq = clamp(round(W / s_w[o]), -127, 127)` (int8); biases stay f32;
//! * one convolution: `y[o] = s_x s_w[o] sum(Wq xq) + b[o]`, then ReLU and requantisation to
//!   the next scale (`onednn::qconv_pointwise` with `attr = "relu"`), or f32 output for the
//!   last 1x1 convolution of each head (`convPb`, `convDb`, `convSb`, `attr = "none"`), after
//!   which the post-processing is the float one;
//! * the heads stay separate convolutions (`Pa → Pb`, `Da → Db`), each `a` layer with its own
//!   output scale. Merged into one 3x3 and one block-diagonal 1x1 (as the executors did up to
//!   session 5), the 1x1 (512 → 321) took 2.2 ms at 640x480 against 0.5 ms for `Pb` and `Db`
//!   apart (twice the multiply-adds, and an f32 output of 321 channels), and the merged 3x3
//!   gained nothing (oneDNN verbose timings, docs/RESULTS.md "Session 6").
//!
//! # Calibration ([`calibrate`])
//!
//! The f32 network (same folded convolutions) runs over calibration images; for every ReLU
//! convolution a histogram of its outputs is kept in logarithmic bins (32 per octave, so a
//! bin is 2.2 % wide) plus the count of zeros; the clipping value is the `percentile`-th
//! percentile of all values of the layer over all images (zeros included), read as the upper
//! edge of its bin, and `s = value / 255`. A high percentile (99.999 by default) rather than
//! the maximum: a few outliers per layer would otherwise stretch the scale and leave most
//! activations with a few levels; rather than a mean-squared-error search, because it needs one
//! pass over the images and no tuning. Measured on sp-v1 (keypoints of f32 found within 1 px at
//! 640x480 / 1241x376): percentile 99.9: 88 / 89 %, 99.99: 95 / 95 %, 99.999: 96 / 97 %, the
//! maximum: 94 / 93 %, the Python prototype's PT2E histogram-observer scales: 96.5 / 97 %
//! (docs/RESULTS.md, "Session 5, int8").
//!
//! # Operators
//!
//! `onednn::qconv_prepack` (once per layer and input size: the prepacked weight depends on the
//! input shape), `onednn::qconv_pointwise`, `quantized::max_pool2d`, through the C++ shim
//! `csrc/shim.cpp` (tch 0.26 binds only `aten::` operators). Activations are plain uint8
//! channels-last tensors.

use std::collections::HashMap;
use std::ffi::CStr;
use std::os::raw::c_int;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use crate::error::{FeatureError, Result};
use crate::nn::net::NetOutput;
use crate::nn::onednn::{
    folded_convs, Conv, OneDnnNet, RawHeads, ENCODER_CONVS, HEAD_D, HEAD_P, HEAD_S,
};
use crate::nn::shim::{ffi, shim_error, take};
use crate::types::GrayImage;
use crate::weights::{Arch, WeightSet};

/// `format` field of a scales file.
pub const SCALES_FORMAT: &str = "ssp-int8-scales";
/// `version` field of a scales file.
pub const SCALES_VERSION: u32 = 1;
/// Scale of the input image (grey values in `[0, 1]`).
pub const INPUT_SCALE: f64 = 1.0 / 255.0;
/// Default calibration percentile.
pub const DEFAULT_PERCENTILE: f64 = 99.999;
/// Largest uint8 level.
const U8_LEVELS: f64 = 255.0;
/// Largest int8 weight level (symmetric).
const I8_LEVELS: f32 = 127.0;
/// Histogram: bins per octave.
const BINS_PER_OCTAVE: f64 = 32.0;
/// Histogram: smallest octave (values below `2^LOG2_MIN` share the first bin).
const LOG2_MIN: f64 = -24.0;
/// Histogram: number of octaves.
const OCTAVES: f64 = 40.0;
/// Max-pool window and stride.
const POOL: i64 = 2;

/// Checks that this libtorch registers the three operators.
pub fn available() -> Result<()> {
    let mut err = std::ptr::null_mut();
    // SAFETY: `err` is a valid out-pointer.
    if unsafe { ffi::ssp_int8_available(&mut err) } == 1 {
        Ok(())
    } else {
        Err(FeatureError::DeviceUnavailable(format!(
            "int8 executor: {}",
            shim_error(err)
        )))
    }
}

const ONES: [i64; 2] = [1, 1];

fn qconv_prepack(
    w: &Tensor,
    w_scale: &Tensor,
    x_scale: f64,
    pad: i64,
    x_shape: &[i64],
) -> Result<Tensor> {
    let padding = [pad, pad];
    let mut err = std::ptr::null_mut();
    // SAFETY: tensors are borrowed for the call; the arrays outlive it.
    let p = unsafe {
        ffi::ssp_qconv_prepack(
            w.as_ptr(),
            w_scale.as_ptr(),
            x_scale,
            0,
            ONES.as_ptr(),
            padding.as_ptr(),
            ONES.as_ptr(),
            2,
            1,
            x_shape.as_ptr(),
            x_shape.len(),
            &mut err,
        )
    };
    take(p, err)
}

fn max_pool(q: &Tensor) -> Result<Tensor> {
    let (k, z) = ([POOL, POOL], [0i64, 0]);
    let mut err = std::ptr::null_mut();
    // SAFETY: as above.
    let p = unsafe {
        ffi::ssp_quantized_max_pool2d(
            q.as_ptr(),
            k.as_ptr(),
            k.as_ptr(),
            z.as_ptr(),
            ONES.as_ptr(),
            2,
            0,
            &mut err,
        )
    };
    take(p, err)
}

/// One quantised convolution.
#[derive(Debug)]
struct QConv {
    /// int8 weights `out x inp x k x k`.
    w: Tensor,
    /// Per-output-channel weight scales (f32).
    w_scale: Tensor,
    /// Weight zero points (int64 zeros).
    w_zp: Tensor,
    /// f32 biases.
    bias: Tensor,
    /// Input scale.
    x_scale: f64,
    /// Output scale after ReLU (uint8 output), or `None`: no ReLU, f32 output.
    out_scale: Option<f64>,
    pad: i64,
    inp: i64,
    /// Resolution divisor of the input.
    div: i64,
}

impl QConv {
    fn new(c: &Conv, x_scale: f64, out_scale: Option<f64>, div: i64) -> Result<Self> {
        let per = c.inp * c.k * c.k;
        let mut wq = vec![0i8; c.w.len()];
        let mut scales = vec![0f32; c.out];
        for o in 0..c.out {
            let row = &c.w[o * per..(o + 1) * per];
            let m = row.iter().fold(0f32, |a, v| a.max(v.abs()));
            let s = if m > 0.0 { m / I8_LEVELS } else { 1.0 };
            scales[o] = s;
            for (q, v) in wq[o * per..(o + 1) * per].iter_mut().zip(row) {
                *q = (v / s).round().clamp(-I8_LEVELS, I8_LEVELS) as i8;
            }
        }
        Ok(Self {
            w: Tensor::f_from_slice(&wq)?.f_reshape(c.dims())?,
            w_scale: Tensor::f_from_slice(&scales)?,
            w_zp: Tensor::f_zeros([c.out as i64], (Kind::Int64, tch::Device::Cpu))?,
            bias: Tensor::f_from_slice(&c.b)?,
            x_scale,
            out_scale,
            pad: c.pad(),
            inp: c.inp as i64,
            div,
        })
    }

    fn prepack(&self, h8: i64, w8: i64) -> Result<Tensor> {
        let shape = [1, self.inp, h8 / self.div, w8 / self.div];
        qconv_prepack(&self.w, &self.w_scale, self.x_scale, self.pad, &shape)
    }

    fn run(&self, q: &Tensor, packed: &Tensor) -> Result<Tensor> {
        let padding = [self.pad, self.pad];
        let (attr, out_scale, out_float): (&CStr, f64, c_int) = match self.out_scale {
            Some(s) => (c"relu", s, 0),
            None => (c"none", 1.0, 1),
        };
        let mut err = std::ptr::null_mut();
        // SAFETY: tensors and arrays are borrowed for the call.
        let p = unsafe {
            ffi::ssp_qconv_pointwise(
                q.as_ptr(),
                self.x_scale,
                0,
                packed.as_ptr(),
                self.w_scale.as_ptr(),
                self.w_zp.as_ptr(),
                self.bias.as_ptr(),
                ONES.as_ptr(),
                padding.as_ptr(),
                ONES.as_ptr(),
                2,
                1,
                out_scale,
                0,
                out_float,
                attr.as_ptr(),
                &mut err,
            )
        };
        take(p, err)
    }
}

/// One layer of a scales file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LayerScale {
    /// Convolution name (`conv1a`, `enc1.conv1`, `convPa`, ...).
    pub name: String,
    /// Scale of its post-ReLU output (`clip value / 255`).
    pub out_scale: f64,
    /// Largest output seen in calibration (for information).
    pub max: f64,
}

/// Activation scales of every ReLU convolution of an architecture (a calibration file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Int8Scales {
    /// [`SCALES_FORMAT`].
    pub format: String,
    /// [`SCALES_VERSION`].
    pub version: u32,
    /// Architecture name (`sp-v1`, `sp`, `ssp`).
    pub arch: String,
    /// How the scales were chosen.
    pub statistic: String,
    /// Input size of the calibration (`[width, height]`).
    pub size: [usize; 2],
    /// Calibration images.
    pub images: Vec<String>,
    /// Scale of the input image.
    pub input_scale: f64,
    /// The ReLU convolutions in network order (encoder, `convPa`, `convDa`, `convSa`).
    pub layers: Vec<LayerScale>,
    /// The SLAM validation of these scales ([`SlamValidation`], written by `ssp weights
    /// int8-accept`); without it `ssp run` refuses int8 with these scales.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub slam_validation: Option<SlamValidation>,
}

/// Largest ratio of int8's mean ATE to bf16's, on every validation sequence, at which int8 is
/// accurate enough for SLAM (issue #23: "within 1.2x of bf16 on the validation sequences").
pub const INT8_MAX_ATE_RATIO: f64 = 1.2;

/// How int8 with a scales file compared with bf16 in SLAM: per validation sequence the ATE of
/// the same runs (deterministic, one per detection-threshold jitter) at both precisions.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SlamValidation {
    /// The command (or recipe) that made the runs.
    pub command: String,
    /// The experiment's table the figures come from.
    pub table: String,
    /// One entry per validation sequence.
    pub sequences: Vec<ValidationSequence>,
}

/// One validation sequence of a [`SlamValidation`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValidationSequence {
    /// Sequence name in the experiment.
    pub name: String,
    /// Mean APE per run in bf16, metres.
    pub bf16_ate_m: Vec<f64>,
    /// Mean APE per run in int8, metres (same runs otherwise).
    pub int8_ate_m: Vec<f64>,
    /// Frames lost over the int8 runs.
    pub int8_frames_lost: usize,
    /// Frames lost over the bf16 runs.
    pub bf16_frames_lost: usize,
}

impl ValidationSequence {
    /// Mean int8 ATE over mean bf16 ATE (infinite when bf16's is zero and int8's is not).
    pub fn ratio(&self) -> f64 {
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
        let (b, i) = (mean(&self.bf16_ate_m), mean(&self.int8_ate_m));
        if b > 0.0 {
            i / b
        } else if i > 0.0 {
            f64::INFINITY
        } else {
            1.0
        }
    }

    /// Why this sequence fails the bar, if it does: a ratio above [`INT8_MAX_ATE_RATIO`],
    /// runs missing on one side, or more frames lost in int8 than in bf16.
    pub fn failure(&self) -> Option<String> {
        if self.bf16_ate_m.is_empty() || self.bf16_ate_m.len() != self.int8_ate_m.len() {
            return Some(format!(
                "{}: {} bf16 runs against {} int8 runs",
                self.name,
                self.bf16_ate_m.len(),
                self.int8_ate_m.len()
            ));
        }
        if self.int8_frames_lost > self.bf16_frames_lost {
            return Some(format!(
                "{}: int8 lost {} frames, bf16 {}",
                self.name, self.int8_frames_lost, self.bf16_frames_lost
            ));
        }
        let r = self.ratio();
        (r.is_nan() || r > INT8_MAX_ATE_RATIO).then(|| {
            format!(
                "{}: int8's mean ATE is {r:.2}x bf16's (the bar is {INT8_MAX_ATE_RATIO}x)",
                self.name
            )
        })
    }
}

impl SlamValidation {
    /// `Ok` when every sequence passes ([`ValidationSequence::failure`]), else the reasons.
    pub fn verdict(&self) -> std::result::Result<(), String> {
        if self.sequences.is_empty() {
            return Err("the validation has no sequences".into());
        }
        let fails: Vec<String> = self.sequences.iter().filter_map(|s| s.failure()).collect();
        if fails.is_empty() {
            Ok(())
        } else {
            Err(fails.join("; "))
        }
    }
}

/// The ReLU convolutions of `arch`, in the order of a scales file.
pub fn relu_layers(arch: Arch) -> Vec<String> {
    let mut v: Vec<String> = match arch {
        Arch::SpV1 => [
            "conv1a", "conv1b", "conv2a", "conv2b", "conv3a", "conv3b", "conv4a", "conv4b",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect(),
        Arch::Sp | Arch::Ssp => (1..=4)
            .flat_map(|b| (1..=2).map(move |c| format!("enc{b}.conv{c}")))
            .collect(),
    };
    v.push("convPa".into());
    v.push("convDa".into());
    if arch == Arch::Ssp {
        v.push("convSa".into());
    }
    v
}

impl Int8Scales {
    /// Reads and checks a scales file for `arch`.
    pub fn load(path: &Path, arch: Arch) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|err| FeatureError::Io {
            path: path.into(),
            err,
        })?;
        let s: Self = serde_json::from_str(&text).map_err(|e| FeatureError::Int8Scales {
            path: path.into(),
            reason: format!("not a scales file: {e}"),
        })?;
        s.check(path, arch)?;
        Ok(s)
    }

    /// Checks format, architecture, layer names and that every scale is finite and positive.
    pub fn check(&self, path: &Path, arch: Arch) -> Result<()> {
        let bad = |reason: String| FeatureError::Int8Scales {
            path: path.into(),
            reason,
        };
        if self.format != SCALES_FORMAT || self.version != SCALES_VERSION {
            return Err(bad(format!(
                "format {} version {}, expected {SCALES_FORMAT} version {SCALES_VERSION}",
                self.format, self.version
            )));
        }
        if self.arch != arch.name() {
            return Err(bad(format!(
                "scales for architecture {}, not {}",
                self.arch,
                arch.name()
            )));
        }
        let want = relu_layers(arch);
        if self.layers.len() != want.len() {
            return Err(bad(format!(
                "{} layers, architecture {} has {} ReLU convolutions",
                self.layers.len(),
                arch.name(),
                want.len()
            )));
        }
        if !(self.input_scale.is_finite() && self.input_scale > 0.0) {
            return Err(bad(format!("input_scale = {}", self.input_scale)));
        }
        for (l, n) in self.layers.iter().zip(&want) {
            if &l.name != n {
                return Err(bad(format!("layer `{}` where `{n}` was expected", l.name)));
            }
            if !(l.out_scale.is_finite() && l.out_scale > 0.0) {
                return Err(bad(format!(
                    "layer {}: out_scale = {} (must be finite and positive)",
                    l.name, l.out_scale
                )));
            }
        }
        Ok(())
    }

    /// Whether these scales are validated for SLAM: `Ok` when their [`SlamValidation`] passes,
    /// else why not (no validation, or the sequences that fail it).
    pub fn slam_ready(&self) -> std::result::Result<(), String> {
        match &self.slam_validation {
            None => {
                Err("the scales file has no SLAM validation (`ssp weights int8-accept`)".into())
            }
            Some(v) => v.verdict(),
        }
    }

    /// Output scale of ReLU layer `i`.
    fn out(&self, i: usize) -> f64 {
        self.layers.get(i).map_or(1.0, |l| l.out_scale)
    }
}

/// Prepacked weights for one input size.
type Packed = Vec<Tensor>;

/// The int8 executor.
pub struct Int8Net {
    /// Encoder convolutions, `Pa`, `Pb`, `Da`, `Db`, then for `ssp` `Sa`, `Sb`.
    convs: Vec<QConv>,
    has_semantic: bool,
    input_scale: f64,
    packed: Mutex<HashMap<(i64, i64), Packed>>,
}

impl std::fmt::Debug for Int8Net {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Int8Net")
            .field("convs", &self.convs.len())
            .field("has_semantic", &self.has_semantic)
            .finish()
    }
}

/// Position of the detector head's 3x3 convolution (`convPb` follows it).
const DETECTOR_A: usize = ENCODER_CONVS;
/// Position of the descriptor head's 3x3 convolution (`convDb` follows it).
const DESCRIPTOR_A: usize = ENCODER_CONVS + 2;
/// Position of the semantic head.
const SEMANTIC_A: usize = ENCODER_CONVS + 4;

impl Int8Net {
    /// Quantises the weights of `w` with the activation scales `s` (checked for `w`'s
    /// architecture; `path` names the scales file in errors).
    pub fn new(w: &WeightSet, s: &Int8Scales, path: &Path) -> Result<Self> {
        available()?;
        s.check(path, w.meta.arch)?;
        let convs = folded_convs(w)?;
        let has_semantic = convs.len() > HEAD_S;
        let mut q = Vec::with_capacity(ENCODER_CONVS + 6);
        let mut x_scale = s.input_scale;
        for (i, c) in convs[..ENCODER_CONVS].iter().enumerate() {
            q.push(QConv::new(c, x_scale, Some(s.out(i)), 1 << (i / 2))?);
            x_scale = s.out(i);
        }
        let (sp, sd) = (s.out(ENCODER_CONVS), s.out(ENCODER_CONVS + 1));
        q.push(QConv::new(&convs[HEAD_P], x_scale, Some(sp), 8)?);
        q.push(QConv::new(&convs[HEAD_P + 1], sp, None, 8)?);
        q.push(QConv::new(&convs[HEAD_D], x_scale, Some(sd), 8)?);
        q.push(QConv::new(&convs[HEAD_D + 1], sd, None, 8)?);
        if has_semantic {
            let ss = s.out(ENCODER_CONVS + 2);
            q.push(QConv::new(&convs[HEAD_S], x_scale, Some(ss), 8)?);
            q.push(QConv::new(&convs[HEAD_S + 1], ss, None, 8)?);
        }
        Ok(Self {
            convs: q,
            has_semantic,
            input_scale: s.input_scale,
            packed: Mutex::new(HashMap::new()),
        })
    }

    /// Forward pass of a dense f32 `1 x 1 x H8 x W8` input in `[0, 1]`; call under
    /// `tch::no_grad`.
    pub fn forward(&self, x: &Tensor, semantic: bool) -> Result<NetOutput> {
        // One input channel: NCHW and NHWC are the same memory.
        let q = x
            .f_mul_scalar(1.0 / self.input_scale)?
            .f_round()?
            .f_clamp(0.0, U8_LEVELS)?
            .f_to_kind(Kind::Uint8)?;
        self.forward_quantised(q, semantic)?.normalised()
    }

    /// Forward pass of an image (padded to a multiple of 8 as [`crate::nn::superpoint`] pads);
    /// the same as [`Self::forward`] of its padded float tensor, with the input quantised in
    /// one pass ([`quantised_input`]) and the descriptors not yet normalised. Call under
    /// `tch::no_grad`.
    pub fn forward_image(&self, image: &GrayImage, semantic: bool) -> Result<RawHeads> {
        let (q, w8, h8) = quantised_input(image, self.input_scale);
        let q = Tensor::f_from_slice(&q)?.f_view([1, 1, h8 as i64, w8 as i64])?;
        self.forward_quantised(q, semantic)
    }

    /// The network on a quantised `1 x 1 x H8 x W8` uint8 input.
    fn forward_quantised(&self, q: Tensor, semantic: bool) -> Result<RawHeads> {
        let size = q.size();
        let (h8, w8) = (size[2], size[3]);
        // The lock is held for the whole pass: the executor is used by one thread at a time.
        let mut cache = self
            .packed
            .lock()
            .map_err(|_| FeatureError::DeviceUnavailable("int8 weight cache poisoned".into()))?;
        if let std::collections::hash_map::Entry::Vacant(e) = cache.entry((h8, w8)) {
            let p = self
                .convs
                .iter()
                .map(|c| c.prepack(h8, w8))
                .collect::<Result<Vec<_>>>()?;
            e.insert(p);
        }
        let Some(packed) = cache.get(&(h8, w8)) else {
            return Err(FeatureError::DeviceUnavailable("int8 weight cache".into()));
        };
        let conv = |h: &Tensor, i: usize| self.convs[i].run(h, &packed[i]);
        let mut h = q;
        for i in 0..ENCODER_CONVS {
            h = conv(&h, i)?;
            if i % 2 == 1 && i < ENCODER_CONVS - 1 {
                h = max_pool(&h)?;
            }
        }
        let logits = conv(&conv(&h, DETECTOR_A)?, DETECTOR_A + 1)?;
        let descriptors = conv(&conv(&h, DESCRIPTOR_A)?, DESCRIPTOR_A + 1)?;
        let sem = if semantic && self.has_semantic {
            Some(conv(&conv(&h, SEMANTIC_A)?, SEMANTIC_A + 1)?)
        } else {
            None
        };
        OneDnnNet::raw_heads(logits, descriptors, sem)
    }
}

/// The image quantised to the input scale, `q = min(floor(v / scale + 1/2), 255)` (rounding
/// half up: the grey values are non-negative), padded to `w8 x h8` as
/// [`crate::nn::input::padded_input`] pads ([`crate::nn::input::padded_map`]). One pass over
/// the image, instead of the float tensor plus four element-wise passes (scale, round, clamp,
/// cast).
pub(crate) fn quantised_input(image: &GrayImage, scale: f64) -> (Vec<u8>, usize, usize) {
    let inv = (1.0 / scale) as f32;
    crate::nn::input::padded_map(image, |v| {
        (v * inv + 0.5).clamp(0.0, U8_LEVELS as f32) as u8
    })
}

/// Log-binned histogram of non-negative values.
#[derive(Debug, Clone)]
struct Histogram {
    counts: Vec<u64>,
    zeros: u64,
    total: u64,
    max: f64,
}

impl Histogram {
    fn bins() -> usize {
        (OCTAVES * BINS_PER_OCTAVE) as usize
    }

    fn new() -> Self {
        Self {
            counts: vec![0; Self::bins()],
            zeros: 0,
            total: 0,
            max: 0.0,
        }
    }

    fn add(&mut self, t: &Tensor) -> Result<()> {
        let v = t.f_flatten(0, -1)?;
        let n = v.size().first().copied().unwrap_or(0).max(0) as u64;
        let pos = v.f_masked_select(&v.f_gt(0.0)?)?;
        let np = pos.size().first().copied().unwrap_or(0).max(0) as u64;
        self.total += n;
        self.zeros += n - np;
        if np == 0 {
            return Ok(());
        }
        self.max = self.max.max(pos.f_max()?.f_double_value(&[])?);
        let nb = Self::bins() as i64;
        let idx = pos
            .f_log2()?
            .f_sub_scalar(LOG2_MIN)?
            .f_mul_scalar(BINS_PER_OCTAVE)?
            .f_floor()?
            .f_clamp(0.0, (nb - 1) as f64)?
            .f_to_kind(Kind::Int64)?;
        let counts = Vec::<i64>::try_from(&idx.f_bincount(None::<Tensor>, nb)?)?;
        for (c, k) in self.counts.iter_mut().zip(counts) {
            *c += k.max(0) as u64;
        }
        Ok(())
    }

    /// The `p`-th percentile (upper edge of its bin; the maximum if it is higher).
    fn percentile(&self, p: f64) -> f64 {
        let target = ((p / 100.0) * self.total as f64).ceil() as u64;
        let mut cum = self.zeros;
        if cum >= target {
            return 0.0;
        }
        for (b, c) in self.counts.iter().enumerate() {
            cum += c;
            if cum >= target {
                let edge = (LOG2_MIN + (b as f64 + 1.0) / BINS_PER_OCTAVE).exp2();
                return edge.min(self.max);
            }
        }
        self.max
    }
}

/// Calibrates the activation scales of `w` on `images` (name, image; all of one size, e.g.
/// resized to 640x480 by the caller): the `percentile`-th percentile of each ReLU
/// convolution's outputs (see the module documentation). Runs the f32 network; call with the
/// thread count fixed for reproducible output.
pub fn calibrate(
    w: &WeightSet,
    images: &[(String, GrayImage)],
    percentile: f64,
) -> Result<Int8Scales> {
    if !(percentile > 0.0 && percentile <= 100.0) {
        return Err(FeatureError::InvalidConfig {
            name: "percentile",
            value: percentile.to_string(),
            reason: "must be in (0, 100]".into(),
        });
    }
    let Some((_, first)) = images.first() else {
        return Err(FeatureError::InvalidConfig {
            name: "images",
            value: "0".into(),
            reason: "calibration needs at least one image".into(),
        });
    };
    let size = [first.width(), first.height()];
    let convs = folded_convs(w)?;
    let dense = convs
        .iter()
        .map(|c| c.dense())
        .collect::<Result<Vec<_>>>()?;
    let names = relu_layers(w.meta.arch);
    let mut hists = vec![Histogram::new(); names.len()];
    tch::no_grad(|| -> Result<()> {
        for (name, img) in images {
            if [img.width(), img.height()] != size {
                return Err(FeatureError::InvalidConfig {
                    name: "images",
                    value: name.clone(),
                    reason: format!(
                        "{}x{}, calibration images must all be {}x{}",
                        img.width(),
                        img.height(),
                        size[0],
                        size[1]
                    ),
                });
            }
            let conv = |h: &Tensor, i: usize| -> Result<Tensor> {
                let (wt, b) = &dense[i];
                let p = convs[i].pad();
                Ok(h.f_conv2d(wt, Some(b), [1, 1], [p, p], [1, 1], 1)?)
            };
            let mut h = crate::nn::input::padded_input(img)?;
            for (i, hist) in hists.iter_mut().enumerate().take(ENCODER_CONVS) {
                h = conv(&h, i)?.f_relu()?;
                hist.add(&h)?;
                if i % 2 == 1 && i < ENCODER_CONVS - 1 {
                    h = h.f_max_pool2d([POOL, POOL], [POOL, POOL], [0, 0], [1, 1], false)?;
                }
            }
            for (k, head) in [HEAD_P, HEAD_D, HEAD_S].iter().enumerate() {
                if ENCODER_CONVS + k < names.len() {
                    let a = conv(&h, *head)?.f_relu()?;
                    hists[ENCODER_CONVS + k].add(&a)?;
                }
            }
        }
        Ok(())
    })?;
    let layers = names
        .into_iter()
        .zip(&hists)
        .map(|(name, h)| {
            let v = h.percentile(percentile);
            let v = if v > 0.0 { v } else { h.max };
            LayerScale {
                name,
                out_scale: if v > 0.0 { v / U8_LEVELS } else { 1.0 },
                max: h.max,
            }
        })
        .collect();
    Ok(Int8Scales {
        format: SCALES_FORMAT.into(),
        version: SCALES_VERSION,
        arch: w.meta.arch.name().into(),
        statistic: format!(
            "percentile {percentile} of the post-ReLU outputs (log histogram, {BINS_PER_OCTAVE} bins per octave), scale = value / 255"
        ),
        size,
        images: images.iter().map(|(n, _)| n.clone()).collect(),
        input_scale: INPUT_SCALE,
        layers,
        slam_validation: None,
    })
}

/// A path for error messages of scales built in memory.
pub fn in_memory() -> PathBuf {
    PathBuf::from("<in-memory scales>")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::onednn::tests::random_weights;
    use crate::nn::onednn::FastLayout;

    /// Relative max error `max |a - b| / max |a|`.
    fn rel(a: &Tensor, b: &Tensor) -> f64 {
        let d = (a - b).abs().max().double_value(&[]);
        d / a.abs().max().double_value(&[]).max(1e-12)
    }

    #[test]
    fn the_operators_are_registered() {
        available().unwrap();
    }

    /// Quantised executor (all heads, the semantic one included) against the f32
    /// executor on random weights of every architecture, calibrated on the input itself.
    #[test]
    fn int8_tracks_f32_on_every_architecture() {
        let (w8, h8) = (64usize, 48usize);
        // Values on the 1/255 grid, so the input itself is quantised exactly.
        let data: Vec<f32> = (0..w8 * h8)
            .map(|i| {
                let v = ((i % w8) as f32 * 0.37).sin() * ((i / w8) as f32 * 0.23).cos() * 0.5 + 0.5;
                (v * 255.0).round() / 255.0
            })
            .collect();
        let img = GrayImage::new(w8, h8, data.clone()).unwrap();
        let x = Tensor::from_slice(&data).view([1, 1, h8 as i64, w8 as i64]);
        for (arch, classes) in [(Arch::SpV1, 0), (Arch::Sp, 0), (Arch::Ssp, 4)] {
            let w = random_weights(arch, classes);
            let s = calibrate(&w, &[("pattern".into(), img.clone())], 100.0).unwrap();
            s.check(&in_memory(), arch).unwrap();
            let q = Int8Net::new(&w, &s, &in_memory()).unwrap();
            let f = OneDnnNet::new(&w, Kind::Float, FastLayout::ChannelsLast).unwrap();
            let want = tch::no_grad(|| f.forward(&x, true)).unwrap();
            let got = tch::no_grad(|| q.forward(&x, true)).unwrap();
            assert_eq!(got.logits.size(), want.logits.size());
            assert_eq!(got.descriptors.size(), want.descriptors.size());
            let rl = rel(&want.logits, &got.logits);
            let cos = (&got.descriptors * &want.descriptors)
                .sum_dim_intlist(1, false, Kind::Float)
                .min()
                .double_value(&[]);
            eprintln!("{arch:?}: logits rel. error {rl:.4}, worst descriptor cosine {cos:.4}");
            assert!(rl < 0.03, "{arch:?} logits {rl}");
            assert!(cos > 0.995, "{arch:?} descriptors {cos}");
            match (&got.semantic, &want.semantic) {
                (Some(g), Some(e)) => {
                    let rs = rel(e, g);
                    assert!(rs < 0.03, "{arch:?} semantic {rs}");
                }
                (None, None) => {}
                _ => panic!("{arch:?}: semantic head presence differs"),
            }
        }
    }

    #[test]
    fn the_image_path_quantises_and_pads_like_the_tensor_path() {
        // 13 x 10: padded to 16 x 16 by repeating the last column and row.
        let (w, h) = (13usize, 10usize);
        let data: Vec<f32> = (0..w * h)
            .map(|i| ((i * 7919 % 256) as f32) / 255.0)
            .collect();
        let image = GrayImage::new(w, h, data).unwrap();
        let (q, w8, h8) = quantised_input(&image, INPUT_SCALE);
        assert_eq!((w8, h8), (16, 16));
        let x = crate::nn::input::padded_input(&image).unwrap();
        let want = Vec::<u8>::try_from(
            &(&x * 255.0)
                .round()
                .clamp(0.0, 255.0)
                .to_kind(Kind::Uint8)
                .flatten(0, -1),
        )
        .unwrap();
        assert_eq!(q, want);
        assert_eq!(q[15], q[12]);
        assert_eq!(&q[15 * 16..16 * 16], &q[9 * 16..10 * 16]);
    }

    #[test]
    fn a_slam_validation_passes_only_within_the_bar_on_every_sequence() {
        let seq =
            |name: &str, bf16: &[f64], int8: &[f64], lost: (usize, usize)| ValidationSequence {
                name: name.into(),
                bf16_ate_m: bf16.to_vec(),
                int8_ate_m: int8.to_vec(),
                bf16_frames_lost: lost.0,
                int8_frames_lost: lost.1,
            };
        // Means 0.2 and 0.23: ratio 1.15, within 1.2.
        let a = seq("a", &[0.1, 0.3], &[0.2, 0.26], (0, 0));
        assert!((a.ratio() - 1.15).abs() < 1e-12 && a.failure().is_none());
        let v = |s: Vec<ValidationSequence>| SlamValidation {
            command: "c".into(),
            table: "t".into(),
            sequences: s,
        };
        assert!(v(vec![a.clone()]).verdict().is_ok());
        // One sequence above the bar fails the whole validation, naming it and the ratio.
        let b = seq("b", &[0.1], &[0.125], (0, 0));
        let e = v(vec![a.clone(), b]).verdict().unwrap_err();
        assert!(
            e.contains("b:") && e.contains("1.25x") && !e.contains("a:"),
            "{e}"
        );
        // More frames lost in int8, unequal run counts, no sequences, NaN: failures.
        assert!(seq("c", &[0.1], &[0.1], (0, 3))
            .failure()
            .unwrap()
            .contains("lost 3"));
        assert!(seq("d", &[0.1, 0.1], &[0.1], (0, 0)).failure().is_some());
        assert!(seq("e", &[0.1], &[f64::NAN], (0, 0)).failure().is_some());
        assert!(v(vec![]).verdict().is_err());
        // A scales file without the field still loads (files written before it), and the
        // field round-trips.
        let mut s = Int8Scales {
            format: SCALES_FORMAT.into(),
            version: SCALES_VERSION,
            arch: "sp-v1".into(),
            statistic: "x".into(),
            size: [640, 480],
            images: vec![],
            input_scale: INPUT_SCALE,
            layers: relu_layers(Arch::SpV1)
                .into_iter()
                .map(|name| LayerScale {
                    name,
                    out_scale: 0.01,
                    max: 1.0,
                })
                .collect(),
            slam_validation: None,
        };
        let text = serde_json::to_string(&s).unwrap();
        assert!(!text.contains("slam_validation"));
        let back: Int8Scales = serde_json::from_str(&text).unwrap();
        assert!(back
            .slam_ready()
            .unwrap_err()
            .contains("no SLAM validation"));
        s.slam_validation = Some(v(vec![a]));
        let back: Int8Scales = serde_json::from_str(&serde_json::to_string(&s).unwrap()).unwrap();
        assert_eq!(back, s);
        assert!(back.slam_ready().is_ok());
    }

    #[test]
    fn percentile_reads_the_histogram() {
        let mut h = Histogram::new();
        let v: Vec<f32> = (0..1000)
            .map(|i| if i < 500 { 0.0 } else { i as f32 })
            .collect();
        h.add(&Tensor::from_slice(&v)).unwrap();
        assert_eq!((h.total, h.zeros, h.max), (1000, 500, 999.0));
        assert_eq!(h.percentile(40.0), 0.0);
        assert_eq!(h.percentile(100.0), 999.0);
        // The 75th percentile is 749: its bin's upper edge is within one bin width (2.2 %).
        let p = h.percentile(75.0);
        assert!((749.0..749.0 * 1.022).contains(&p), "{p}");
    }
}
