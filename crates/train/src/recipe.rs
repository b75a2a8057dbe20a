//! Training recipes (TOML, `configs/train/*.toml`).
//!
//! A recipe names its `stage` (`magicpoint`, `joint`, `export-labels`) and holds the sections
//! that stage reads: `[run]` (seed, steps, batch size, checkpoint/log/eval periods, device,
//! threads), `[optim]` (learning-rate schedule), `[shapes]` (Synthetic Shapes stream),
//! `[joint]` and `[export]`. Unknown keys and unknown names (e.g. a loss balancing method) are
//! errors that name the file, line and column. The recipe hash (FNV-1a 64 of the file bytes) is
//! stored in checkpoints and weights.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::augment::PhotometricParams;
use crate::balance::BalanceKind;
use crate::data::ShapesParams;
use crate::error::{io_err, Result, TrainError};
use crate::losses::DescriptorParams;
use crate::optim::Schedule;
use crate::warp::HomographyParams;

/// FNV-1a 64 offset basis.
const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
/// FNV-1a 64 prime.
const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;

/// Training stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Stage {
    /// Detector on Synthetic Shapes.
    Magicpoint,
    /// Homographic adaptation label export.
    ExportLabels,
    /// Joint sp / ssp training.
    Joint,
}

/// Run-level settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunParams {
    /// Seed of every random choice.
    pub seed: u64,
    /// Total steps.
    pub steps: u64,
    /// Batch size.
    pub batch_size: usize,
    /// Checkpoint every K steps.
    pub checkpoint_every: u64,
    /// CSV log every N steps.
    pub log_every: u64,
    /// Evaluation every N steps (0: only at the end).
    pub eval_every: u64,
    /// Held-out evaluation batches.
    pub eval_batches: u64,
    /// `cpu`, `cuda`, `cuda:N`.
    pub device: String,
    /// libtorch intra-op threads (`None`: libtorch's default).
    pub threads: Option<usize>,
    /// Arithmetic of the forward pass: `f32`, or `bf16` (CPU mixed precision: autocast to
    /// bfloat16 with channels-last activations, f32 variables, gradients and optimiser state;
    /// [`crate::runner::TrainPrecision`]).
    pub precision: String,
}

impl Default for RunParams {
    fn default() -> Self {
        Self {
            seed: 0,
            steps: 1000,
            batch_size: 16,
            checkpoint_every: 100,
            log_every: 10,
            eval_every: 500,
            eval_batches: 4,
            device: "cpu".into(),
            threads: None,
            precision: "f32".into(),
        }
    }
}

/// Joint training settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointParams {
    /// `sp` or `ssp`.
    pub arch: String,
    /// Balancing method.
    pub balance: BalanceKind,
    /// Descriptor weight λ (`uniform`, `central-tensioner`).
    #[serde(default = "one")]
    pub lambda: f64,
    /// Folder of training images.
    pub images: PathBuf,
    /// Folder of pseudo-ground-truth keypoints (`<stem>.txt`, from `export-labels`).
    pub keypoints: PathBuf,
    /// Folder of semantic label PNGs (`<stem>.png`, class ids; `ssp` only).
    #[serde(default)]
    pub semantic: Option<PathBuf>,
    /// Number of classes.
    #[serde(default = "default_classes")]
    pub num_classes: usize,
    /// Ignored label value.
    #[serde(default = "default_ignore")]
    pub ignore_index: i64,
    /// Optional class weights (empty: none).
    #[serde(default)]
    pub class_weights: Vec<f64>,
    /// Initial weights (e.g. the MagicPoint), matched by tensor name.
    #[serde(default)]
    pub init: Option<PathBuf>,
    /// Training image height.
    #[serde(default = "default_h")]
    pub height: usize,
    /// Training image width.
    #[serde(default = "default_w")]
    pub width: usize,
    /// Warp of the second image.
    #[serde(default)]
    pub homography: HomographyParams,
    /// Photometric augmentation.
    #[serde(default)]
    pub photometric: PhotometricParams,
    /// Descriptor loss.
    #[serde(default)]
    pub descriptor: DescriptorParams,
    /// Folder of photos for the in-loop held-out evaluation ([`crate::evalhook`], every
    /// `run.eval_every` steps); none: no in-loop evaluation.
    #[serde(default)]
    pub eval_images: Option<PathBuf>,
    /// Pairs of the held-out evaluation set.
    #[serde(default = "default_eval_pairs")]
    pub eval_pairs: usize,
    /// Train on every `image_stride`-th image of the sorted listing only (1: all).
    #[serde(default = "default_stride")]
    pub image_stride: usize,
}

/// Held-out pairs of the in-loop evaluation (one per photo of `photos/skimage`).
fn default_eval_pairs() -> usize {
    16
}

/// Label export settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExportParams {
    /// Detector weights (safetensors).
    pub weights: PathBuf,
    /// Folder of images.
    pub images: PathBuf,
    /// Output folder of `<stem>.txt` keypoint files.
    pub out: PathBuf,
    /// Number of homographies N_h (including the identity).
    #[serde(default = "default_nh")]
    pub n_homographies: usize,
    /// Network batch (homographies per forward pass).
    #[serde(default = "default_chunk")]
    pub chunk: usize,
    /// Image height the labels are made at.
    #[serde(default = "default_h")]
    pub height: usize,
    /// Image width.
    #[serde(default = "default_w")]
    pub width: usize,
    /// Detection threshold on the aggregated heatmap.
    #[serde(default = "default_threshold")]
    pub threshold: f32,
    /// NMS radius.
    #[serde(default = "default_nms")]
    pub nms_radius: usize,
    /// Border removal.
    #[serde(default = "default_border")]
    pub border: usize,
    /// Homographies.
    #[serde(default)]
    pub homography: HomographyParams,
    /// Label every `stride`-th image of the sorted listing only (1: all).
    #[serde(default = "default_stride")]
    pub stride: usize,
}

fn default_stride() -> usize {
    1
}

fn one() -> f64 {
    1.0
}
fn default_classes() -> usize {
    ssp_features::weights::DEFAULT_NUM_CLASSES
}
fn default_ignore() -> i64 {
    11
}
fn default_h() -> usize {
    240
}
fn default_w() -> usize {
    320
}
fn default_nh() -> usize {
    100
}
fn default_chunk() -> usize {
    10
}
fn default_threshold() -> f32 {
    ssp_features::postprocess::DEFAULT_THRESHOLD
}
fn default_nms() -> usize {
    ssp_features::postprocess::DEFAULT_NMS_RADIUS
}
fn default_border() -> usize {
    ssp_features::postprocess::DEFAULT_BORDER
}

/// A recipe.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Recipe {
    /// Stage.
    pub stage: Stage,
    /// Run settings.
    #[serde(default)]
    pub run: RunParams,
    /// Learning rate schedule.
    #[serde(default)]
    pub optim: Schedule,
    /// Synthetic Shapes stream (`magicpoint`, and the held-out evaluation set).
    #[serde(default)]
    pub shapes: ShapesParams,
    /// Joint training.
    #[serde(default)]
    pub joint: Option<JointParams>,
    /// Label export.
    #[serde(default)]
    pub export: Option<ExportParams>,
}

impl Recipe {
    /// Parses recipe text (`path` for messages).
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let r: Recipe = toml::from_str(text).map_err(|e| TrainError::Recipe {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        r.validate(path)?;
        Ok(r)
    }

    /// Reads and parses a recipe file; returns it with its hash.
    pub fn load(path: &Path) -> Result<(Self, String)> {
        let text = std::fs::read_to_string(path).map_err(io_err(path))?;
        Ok((Self::parse(&text, path)?, hash_text(&text)))
    }

    fn validate(&self, path: &Path) -> Result<()> {
        let bad = |reason: String| TrainError::Recipe {
            path: path.to_path_buf(),
            reason,
        };
        if self.run.batch_size == 0 {
            return Err(bad("run.batch_size must be ≥ 1".into()));
        }
        if self.run.checkpoint_every == 0 || self.run.log_every == 0 {
            return Err(bad(
                "run.checkpoint_every and run.log_every must be ≥ 1".into()
            ));
        }
        self.optim.validate()?;
        match self.stage {
            Stage::Magicpoint => self.shapes.validate()?,
            Stage::Joint => {
                let j = self
                    .joint
                    .as_ref()
                    .ok_or_else(|| bad("stage joint needs a [joint] section".into()))?;
                if j.arch != "sp" && j.arch != "ssp" {
                    return Err(bad(format!(
                        "joint.arch = `{}`: expected sp or ssp",
                        j.arch
                    )));
                }
                if j.arch == "ssp" && j.semantic.is_none() {
                    return Err(bad(
                        "joint.arch = ssp needs joint.semantic (label folder)".into()
                    ));
                }
                if !j.class_weights.is_empty() && j.class_weights.len() != j.num_classes {
                    return Err(bad(format!(
                        "joint.class_weights has {} entries for {} classes",
                        j.class_weights.len(),
                        j.num_classes
                    )));
                }
                crate::data::check_size(j.width, j.height)?;
                j.homography.validate()?;
            }
            Stage::ExportLabels => {
                let e = self
                    .export
                    .as_ref()
                    .ok_or_else(|| bad("stage export-labels needs an [export] section".into()))?;
                if e.n_homographies == 0 || e.chunk == 0 {
                    return Err(bad(
                        "export.n_homographies and export.chunk must be ≥ 1".into()
                    ));
                }
                crate::data::check_size(e.width, e.height)?;
                e.homography.validate()?;
            }
        }
        Ok(())
    }
}

/// FNV-1a 64 of a text, as 16 hex digits.
pub fn hash_text(text: &str) -> String {
    let mut h = FNV_OFFSET;
    for b in text.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(FNV_PRIME);
    }
    format!("{h:016x}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shipped_recipes_parse() {
        let dir = ssp_testdata::repo_root().join("configs/train");
        let mut n = 0;
        for e in std::fs::read_dir(&dir).unwrap() {
            let p = e.unwrap().path();
            if p.extension().is_some_and(|x| x == "toml") {
                Recipe::load(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
                n += 1;
            }
        }
        assert!(n >= 3, "{n} recipes");
    }

    #[test]
    fn unknown_balance_name_is_a_clear_error() {
        let text = "stage = \"joint\"\n[joint]\narch = \"sp\"\nbalance = \"gradnorm\"\nimages = \"a\"\nkeypoints = \"b\"\n";
        let e = Recipe::parse(text, Path::new("r.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("r.toml") && e.contains("gradnorm") && e.contains("line 4"),
            "{e}"
        );
    }

    #[test]
    fn unknown_key_is_an_error() {
        let e = Recipe::parse(
            "stage = \"magicpoint\"\n[run]\nsteps = 3\nbatchsize = 2\n",
            Path::new("x.toml"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("batchsize"), "{e}");
    }
}
