//! Network weights: the architectures' parameter lists, safetensors files with metadata, and
//! import from Magic Leap's GGUF file (and, with the `nn` feature, PyTorch state dicts).
//!
//! A weights file is a safetensors file (8-byte little-endian header length, JSON header with
//! dtype/shape/offsets per tensor and a `__metadata__` string map, raw little-endian data). This
//! crate writes F32 tensors and reads F32, F16 and BF16. Metadata keys:
//! `arch` (`sp-v1` | `sp` | `ssp`), `num_classes`, `class_names` (JSON array of strings),
//! `recipe_hash` (hash of the training recipe that produced the weights, or `none`), `source`
//! (free text: where the weights came from), `format` ([`FORMAT_TAG`]).
//!
//! Every load is checked against the architecture's parameter list ([`Arch::parameters`]): a
//! missing tensor, an extra tensor or a shape mismatch is an error naming the tensor and both
//! shapes.
//!
//! Files of this folder, below the networks ([`crate::nn`] loads what they read):
//! * this module: the parameter lists of the architectures ([`Arch`]), [`WeightSet`] and
//!   safetensors reading and writing with metadata ([`WeightMeta`]);
//! * [`gguf`]: the GGUF v3 reader (Magic Leap's weights);
//! * [`pth`]: PyTorch zip state dicts.

pub mod gguf;
pub mod pth;

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use crate::error::{FeatureError, Result};

/// Value of the `format` metadata key.
pub const FORMAT_TAG: &str = "ssp-features-weights-1";
/// Default number of semantic classes of `ssp` (CamVid's 11 classes, as in the SSp paper's
/// training set).
pub const DEFAULT_NUM_CLASSES: usize = 11;
/// CamVid's class names (SegNet's 11-class split, ids 0..10; 11 = void): the classes of the
/// shipped `ssp` models and of the synthetic renderer's labels.
pub const CAMVID_CLASS_NAMES: [&str; DEFAULT_NUM_CLASSES] = [
    "Sky",
    "Building",
    "Pole",
    "Road",
    "Pavement",
    "Tree",
    "SignSymbol",
    "Fence",
    "Car",
    "Pedestrian",
    "Bicyclist",
];
/// Descriptor length of every SuperPoint variant.
pub const DESCRIPTOR_DIM: usize = 256;
/// Magic Leap's GGUF layer names, in order: `l{i}_weights` / `l{i}_biases`.
const GGUF_LAYERS: [&str; 12] = [
    "conv1a", "conv1b", "conv2a", "conv2b", "conv3a", "conv3b", "conv4a", "conv4b", "convPa",
    "convPb", "convDa", "convDb",
];

/// The network architectures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Arch {
    /// Magic Leap's SuperPoint v1 (VGG encoder, no BatchNorm).
    SpV1,
    /// The SSp paper's SuperPoint baseline (U-Net double-conv encoder with BatchNorm).
    Sp,
    /// Semantic SuperPoint: `Sp` plus a semantic segmentation head.
    Ssp,
}

impl Arch {
    /// The name used on the command line and in metadata.
    pub fn name(self) -> &'static str {
        match self {
            Self::SpV1 => "sp-v1",
            Self::Sp => "sp",
            Self::Ssp => "ssp",
        }
    }

    /// Parses `sp-v1`, `sp`, `ssp`.
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "sp-v1" => Ok(Self::SpV1),
            "sp" => Ok(Self::Sp),
            "ssp" => Ok(Self::Ssp),
            other => Err(FeatureError::UnknownArch(other.to_string())),
        }
    }

    /// Every parameter and buffer (name, shape) of the architecture; `num_classes` matters only
    /// for `Ssp`. Names are those of the tch `VarStore` built by the `net` module.
    pub fn parameters(self, num_classes: usize) -> Vec<(String, Vec<usize>)> {
        let mut p = Vec::new();
        let conv =
            |p: &mut Vec<(String, Vec<usize>)>, name: &str, out: usize, inp: usize, k: usize| {
                p.push((format!("{name}.weight"), vec![out, inp, k, k]));
                p.push((format!("{name}.bias"), vec![out]));
            };
        let bn = |p: &mut Vec<(String, Vec<usize>)>, name: &str, c: usize| {
            for t in ["weight", "bias", "running_mean", "running_var"] {
                p.push((format!("{name}.{t}"), vec![c]));
            }
        };
        match self {
            Self::SpV1 => {
                let chans = [
                    (64, 1),
                    (64, 64),
                    (64, 64),
                    (64, 64),
                    (128, 64),
                    (128, 128),
                    (128, 128),
                    (128, 128),
                ];
                for (name, (o, i)) in GGUF_LAYERS.iter().zip(chans) {
                    conv(&mut p, name, o, i, 3);
                }
                conv(&mut p, "convPa", 256, 128, 3);
                conv(
                    &mut p,
                    "convPb",
                    crate::postprocess::DETECTOR_CHANNELS,
                    256,
                    1,
                );
                conv(&mut p, "convDa", 256, 128, 3);
                conv(&mut p, "convDb", DESCRIPTOR_DIM, 256, 1);
            }
            Self::Sp | Self::Ssp => {
                for (blk, (o, i)) in [(64, 1), (64, 64), (128, 64), (128, 128)]
                    .into_iter()
                    .enumerate()
                {
                    let b = format!("enc{}", blk + 1);
                    conv(&mut p, &format!("{b}.conv1"), o, i, 3);
                    bn(&mut p, &format!("{b}.bn1"), o);
                    conv(&mut p, &format!("{b}.conv2"), o, o, 3);
                    bn(&mut p, &format!("{b}.bn2"), o);
                }
                conv(&mut p, "convPa", 256, 128, 3);
                bn(&mut p, "bnPa", 256);
                conv(
                    &mut p,
                    "convPb",
                    crate::postprocess::DETECTOR_CHANNELS,
                    256,
                    1,
                );
                bn(&mut p, "bnPb", crate::postprocess::DETECTOR_CHANNELS);
                conv(&mut p, "convDa", 256, 128, 3);
                bn(&mut p, "bnDa", 256);
                conv(&mut p, "convDb", DESCRIPTOR_DIM, 256, 1);
                bn(&mut p, "bnDb", DESCRIPTOR_DIM);
                if self == Self::Ssp {
                    conv(&mut p, "convSa", 256, 128, 3);
                    bn(&mut p, "bnSa", 256);
                    conv(&mut p, "convSb", num_classes, 256, 1);
                }
            }
        }
        p
    }
}

/// Metadata stored with the weights.
#[derive(Debug, Clone, PartialEq)]
pub struct WeightMeta {
    /// Architecture.
    pub arch: Arch,
    /// Semantic classes (0 for `sp-v1` and `sp`).
    pub num_classes: usize,
    /// Class names (may be empty).
    pub class_names: Vec<String>,
    /// Hash of the training recipe, if known.
    pub recipe_hash: Option<String>,
    /// Where the weights came from.
    pub source: String,
}

/// One named f32 tensor.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedTensor {
    /// Name (as in [`Arch::parameters`]).
    pub name: String,
    /// Row-major shape.
    pub shape: Vec<usize>,
    /// Values.
    pub data: Vec<f32>,
}

/// A complete, checked set of weights.
#[derive(Debug, Clone, PartialEq)]
pub struct WeightSet {
    /// Metadata.
    pub meta: WeightMeta,
    /// Tensors in [`Arch::parameters`] order.
    pub tensors: Vec<NamedTensor>,
}

impl WeightSet {
    /// Checks `tensors` against `meta.arch`'s parameter list and orders them; `path` is only used
    /// in error messages.
    pub fn checked(path: &Path, meta: WeightMeta, tensors: Vec<NamedTensor>) -> Result<Self> {
        let arch = meta.arch;
        let mut by_name: HashMap<String, NamedTensor> =
            tensors.into_iter().map(|t| (t.name.clone(), t)).collect();
        let mut ordered = Vec::new();
        for (name, expected) in arch.parameters(meta.num_classes) {
            let t = by_name
                .remove(&name)
                .ok_or_else(|| FeatureError::MissingTensor {
                    path: path.to_path_buf(),
                    arch: arch.name().into(),
                    name: name.clone(),
                    expected: expected.clone(),
                })?;
            if t.shape != expected {
                return Err(FeatureError::ShapeMismatch {
                    path: path.to_path_buf(),
                    arch: arch.name().into(),
                    name,
                    expected,
                    found: t.shape,
                });
            }
            ordered.push(t);
        }
        if let Some(extra) = by_name.keys().min() {
            return Err(FeatureError::UnexpectedTensor {
                path: path.to_path_buf(),
                arch: arch.name().into(),
                name: extra.clone(),
            });
        }
        Ok(Self {
            meta,
            tensors: ordered,
        })
    }

    /// Number of scalar parameters and buffers.
    pub fn num_values(&self) -> usize {
        self.tensors.iter().map(|t| t.data.len()).sum()
    }

    /// Looks a tensor up by name.
    pub fn get(&self, name: &str) -> Option<&NamedTensor> {
        self.tensors.iter().find(|t| t.name == name)
    }
}

fn format_err(path: &Path, offset: u64, reason: impl Into<String>) -> FeatureError {
    FeatureError::WeightsFormat {
        path: path.to_path_buf(),
        format: "safetensors",
        offset,
        reason: reason.into(),
    }
}

fn read_bytes(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|err| FeatureError::Io {
        path: path.to_path_buf(),
        err,
    })
}

/// Reads a safetensors file's metadata map (no tensor data is converted).
pub fn read_safetensors_metadata(path: &Path) -> Result<BTreeMap<String, String>> {
    let bytes = read_bytes(path)?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| format_err(path, 0, e.to_string()))?;
    Ok(meta
        .metadata()
        .clone()
        .unwrap_or_default()
        .into_iter()
        .collect())
}

fn parse_meta(
    path: &Path,
    map: &BTreeMap<String, String>,
    arch_override: Option<Arch>,
) -> Result<WeightMeta> {
    let arch = match (arch_override, map.get("arch")) {
        (Some(a), _) => a,
        (None, Some(s)) => Arch::parse(s)?,
        (None, None) => {
            return Err(format_err(
                path,
                0,
                "no `arch` in the metadata; pass the architecture explicitly",
            ))
        }
    };
    let num_classes = match map.get("num_classes") {
        Some(s) => s.parse::<usize>().map_err(|_| {
            format_err(
                path,
                0,
                format!("metadata num_classes = {s:?} is not a count"),
            )
        })?,
        None if arch == Arch::Ssp => DEFAULT_NUM_CLASSES,
        None => 0,
    };
    let class_names = match map.get("class_names") {
        Some(s) => serde_json::from_str::<Vec<String>>(s).map_err(|e| {
            format_err(
                path,
                0,
                format!("metadata class_names is not a JSON string array: {e}"),
            )
        })?,
        None => Vec::new(),
    };
    Ok(WeightMeta {
        arch,
        num_classes,
        class_names,
        recipe_hash: map
            .get("recipe_hash")
            .filter(|s| s.as_str() != "none")
            .cloned(),
        source: map.get("source").cloned().unwrap_or_default(),
    })
}

/// Reads and checks a safetensors weights file. `arch` overrides the metadata's architecture
/// (needed for files without metadata); a file of another architecture is an error.
pub fn read_safetensors(path: &Path, arch: Option<Arch>) -> Result<WeightSet> {
    let bytes = read_bytes(path)?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| {
        format_err(
            path,
            0,
            format!("{e} (truncated or not a safetensors file?)"),
        )
    })?;
    let (_, m) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| format_err(path, 0, e.to_string()))?;
    let map: BTreeMap<String, String> = m
        .metadata()
        .clone()
        .unwrap_or_default()
        .into_iter()
        .collect();
    if let (Some(a), Some(s)) = (arch, map.get("arch")) {
        let file_arch = Arch::parse(s)?;
        if file_arch != a {
            return Err(FeatureError::ArchMismatch {
                path: path.to_path_buf(),
                found: file_arch.name().into(),
                wanted: a.name().into(),
            });
        }
    }
    let meta = parse_meta(path, &map, arch)?;
    let mut tensors = Vec::new();
    for (name, view) in st.tensors() {
        let raw = view.data();
        let data: Vec<f32> = match view.dtype() {
            safetensors::Dtype::F32 => raw
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
            safetensors::Dtype::F16 => raw
                .chunks_exact(2)
                .map(|b| gguf::f16_to_f32(u16::from_le_bytes([b[0], b[1]])))
                .collect(),
            safetensors::Dtype::BF16 => raw
                .chunks_exact(2)
                .map(|b| f32::from_bits(u32::from(u16::from_le_bytes([b[0], b[1]])) << 16))
                .collect(),
            // Integer buffers such as BatchNorm's num_batches_tracked carry no weights.
            safetensors::Dtype::I64 if name.ends_with("num_batches_tracked") => continue,
            other => {
                return Err(format_err(
                    path,
                    0,
                    format!("tensor `{name}` has dtype {other:?}; expected F32, F16 or BF16"),
                ))
            }
        };
        tensors.push(NamedTensor {
            name,
            shape: view.shape().to_vec(),
            data,
        });
    }
    WeightSet::checked(path, meta, tensors)
}

/// Writes weights as F32 safetensors with metadata.
pub fn write_safetensors(path: &Path, w: &WeightSet) -> Result<()> {
    let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = w
        .tensors
        .iter()
        .map(|t| {
            (
                t.name.clone(),
                t.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
                t.shape.clone(),
            )
        })
        .collect();
    let mut views = Vec::with_capacity(bytes.len());
    for (name, data, shape) in &bytes {
        let v = safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), data)
            .map_err(|e| format_err(path, 0, format!("tensor `{name}`: {e}")))?;
        views.push((name.clone(), v));
    }
    let mut meta = HashMap::new();
    meta.insert("format".to_string(), FORMAT_TAG.to_string());
    meta.insert("arch".to_string(), w.meta.arch.name().to_string());
    meta.insert("num_classes".to_string(), w.meta.num_classes.to_string());
    meta.insert(
        "class_names".to_string(),
        serde_json::to_string(&w.meta.class_names).unwrap_or_else(|_| "[]".into()),
    );
    meta.insert(
        "recipe_hash".to_string(),
        w.meta.recipe_hash.clone().unwrap_or_else(|| "none".into()),
    );
    meta.insert("source".to_string(), w.meta.source.clone());
    safetensors::serialize_to_file(views, &Some(meta), path).map_err(|e| match e {
        safetensors::SafeTensorError::IoError(err) => FeatureError::Io {
            path: path.to_path_buf(),
            err,
        },
        other => format_err(path, 0, other.to_string()),
    })
}

/// Imports Magic Leap's SuperPoint v1 weights from their GGUF file (tensors `l0..l11`
/// `_weights`/`_biases`, biases stored as `1 x C x 1 x 1`).
pub fn import_gguf(path: &Path) -> Result<WeightSet> {
    let f = gguf::read(path)?;
    let mut tensors = Vec::with_capacity(f.tensors.len());
    for t in f.tensors {
        let (layer, kind) =
            t.name
                .split_once('_')
                .ok_or_else(|| FeatureError::UnexpectedTensor {
                    path: path.to_path_buf(),
                    arch: Arch::SpV1.name().into(),
                    name: t.name.clone(),
                })?;
        let idx: Option<usize> = layer.strip_prefix('l').and_then(|s| s.parse().ok());
        let Some(base) = idx.and_then(|i| GGUF_LAYERS.get(i)) else {
            return Err(FeatureError::UnexpectedTensor {
                path: path.to_path_buf(),
                arch: Arch::SpV1.name().into(),
                name: t.name,
            });
        };
        let (name, shape) = match kind {
            "weights" => (format!("{base}.weight"), t.shape),
            // 1 x C x 1 x 1 -> C
            "biases" => (format!("{base}.bias"), vec![t.data.len()]),
            _ => {
                return Err(FeatureError::UnexpectedTensor {
                    path: path.to_path_buf(),
                    arch: Arch::SpV1.name().into(),
                    name: t.name,
                })
            }
        };
        tensors.push(NamedTensor {
            name,
            shape,
            data: t.data,
        });
    }
    let meta = WeightMeta {
        arch: Arch::SpV1,
        num_classes: 0,
        class_names: Vec::new(),
        recipe_hash: None,
        source: format!(
            "Magic Leap SuperPoint v1 (GGUF import of {})",
            path.file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default()
        ),
    };
    WeightSet::checked(path, meta, tensors)
}

/// True when `path` names a GGUF file (extension `.gguf`, any case); everything else is read
/// as safetensors.
pub fn is_gguf(path: &Path) -> bool {
    path.extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("gguf"))
}

/// The format of a weights file, from its name (see [`is_gguf`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WeightFormat {
    /// Magic Leap's GGUF file (sp-v1 only).
    Gguf,
    /// The project's safetensors with metadata.
    Safetensors,
}

impl WeightFormat {
    /// The format of `path`.
    pub fn of(path: &Path) -> Self {
        if is_gguf(path) {
            Self::Gguf
        } else {
            Self::Safetensors
        }
    }
}

/// Reads weights from `.gguf` (Magic Leap's file) or safetensors, by file name; `arch`, when
/// given, must be the file's architecture (a clear error names both otherwise).
pub fn read_weights(path: &Path, arch: Option<Arch>) -> Result<WeightSet> {
    let w = match WeightFormat::of(path) {
        WeightFormat::Gguf => import_gguf(path)?,
        WeightFormat::Safetensors => read_safetensors(path, arch)?,
    };
    if let Some(a) = arch {
        if a != w.meta.arch {
            return Err(FeatureError::ArchMismatch {
                path: path.to_path_buf(),
                found: w.meta.arch.name().into(),
                wanted: a.name().into(),
            });
        }
    }
    Ok(w)
}

/// Maps a PyTorch state-dict name of a SuperPoint model to this crate's names: Magic Leap's
/// `SuperPointNet` names are kept as they are; pytorch-superpoint's U-Net style names
/// (`inc.conv.conv.{0,1,3,4}`, `down{1,2,3}.mpconv.1.conv.{0,1,3,4}`) map to
/// `enc{1..4}.{conv1,bn1,conv2,bn2}`; a leading `module.` (DataParallel) is dropped.
pub fn map_state_dict_name(name: &str) -> String {
    let name = name.strip_prefix("module.").unwrap_or(name);
    let sub = |rest: &str, block: usize| -> Option<String> {
        let (idx, tail) = rest.split_once('.')?;
        let layer = match idx {
            "0" => "conv1",
            "1" => "bn1",
            "3" => "conv2",
            "4" => "bn2",
            _ => return None,
        };
        Some(format!("enc{block}.{layer}.{tail}"))
    };
    if let Some(rest) = name.strip_prefix("inc.conv.conv.") {
        if let Some(s) = sub(rest, 1) {
            return s;
        }
    }
    for d in 1..=3 {
        if let Some(rest) = name.strip_prefix(&format!("down{d}.mpconv.1.conv.")) {
            if let Some(s) = sub(rest, d + 1) {
                return s;
            }
        }
    }
    name.to_string()
}

/// Path of the shared Magic Leap GGUF file relative to this crate (for tests and benches).
pub fn shared_superpoint_gguf() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../../shared/data/weights/superpoint_v1/superpoint.gguf")
}

#[cfg(test)]
mod tests;
