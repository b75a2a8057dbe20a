//! Shared machinery of the training loops: device and threads, the network (from
//! `ssp-features`), trainable parameters, checkpoint save/restore, final weights, progress bar.

use std::path::{Path, PathBuf};

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use ssp_features::net::{self, SuperPointNet};
use ssp_features::superpoint::DeviceChoice;
use ssp_features::weights::{self, Arch, WeightMeta};
use tch::{nn, Device, Tensor};

use crate::checkpoint::{self, CheckpointState, CHECKPOINT_FORMAT};
use crate::error::{io_err, Result, TrainError};
use crate::optim::Adam;

/// File name of the run checkpoint inside the output folder.
pub const CHECKPOINT_FILE: &str = "checkpoint.safetensors";
/// File name of the CSV log.
pub const LOG_FILE: &str = "log.csv";

/// Command-line options of a training run (override the recipe).
#[derive(Debug, Clone, Default)]
pub struct RunOptions {
    /// Output folder (checkpoint, log, plots, weights).
    pub out: PathBuf,
    /// Continue from the checkpoint in `out`.
    pub resume: bool,
    /// Device override.
    pub device: Option<String>,
    /// Total steps override.
    pub steps: Option<u64>,
    /// Threads override.
    pub threads: Option<usize>,
    /// No progress bar.
    pub quiet: bool,
}

/// Summary of a finished (or stopped) run.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSummary {
    /// Step reached.
    pub step: u64,
    /// Step the run started from (0 or the checkpoint's).
    pub start_step: u64,
    /// Last training loss.
    pub last_loss: f64,
    /// Training steps per second of this invocation.
    pub steps_per_second: f64,
    /// The weights written.
    pub weights: Option<PathBuf>,
}

/// Resolves the device and sets the thread count.
pub fn setup(device: &str, threads: Option<usize>, seed: u64) -> Result<Device> {
    if let Some(t) = threads {
        if t == 0 {
            return Err(TrainError::InvalidConfig {
                name: "threads",
                value: "0".into(),
                reason: "need at least one thread".into(),
            });
        }
        tch::set_num_threads(t as i32);
    }
    tch::manual_seed(seed as i64);
    Ok(DeviceChoice::parse(device)?.to_tch()?)
}

/// A network with its variables.
pub struct Model {
    /// Variables.
    pub vs: nn::VarStore,
    /// The network.
    pub net: Box<dyn SuperPointNet>,
    /// Architecture.
    pub arch: Arch,
    /// Classes (`ssp`).
    pub num_classes: usize,
}

impl std::fmt::Debug for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Model")
            .field("arch", &self.arch)
            .field("num_classes", &self.num_classes)
            .finish()
    }
}

impl Model {
    /// Builds `arch` on `device` (initialised by tch's defaults, seeded by [`setup`]).
    pub fn new(arch: Arch, num_classes: usize, device: Device) -> Self {
        let vs = nn::VarStore::new(device);
        let net = net::build(&vs, arch, num_classes);
        Self {
            vs,
            net,
            arch,
            num_classes,
        }
    }

    /// Trainable variables, sorted by name.
    pub fn trainable(&self) -> Vec<(String, Tensor)> {
        let mut v: Vec<(String, Tensor)> = self
            .vs
            .variables()
            .into_iter()
            .filter(|(_, t)| t.requires_grad())
            .collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// All variables (with BatchNorm statistics), sorted by name.
    pub fn all(&self) -> Vec<(String, Tensor)> {
        let mut v: Vec<(String, Tensor)> = self.vs.variables().into_iter().collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// Copies the tensors of a weights file whose names and shapes match (e.g. a MagicPoint into an
    /// `ssp`); returns how many were copied. Tensors of the file that the network lacks are an error.
    pub fn init_from(&mut self, path: &Path) -> Result<usize> {
        let w = weights::read_safetensors(path, None)?;
        let vars = self.vs.variables();
        let mut n = 0;
        for t in &w.tensors {
            let Some(v) = vars.get(&t.name) else {
                return Err(TrainError::Checkpoint {
                    path: path.to_path_buf(),
                    reason: format!("tensor {} is not part of {}", t.name, self.arch.name()),
                });
            };
            let shape: Vec<i64> = t.shape.iter().map(|&d| d as i64).collect();
            let src = Tensor::from_slice(&t.data).reshape(&shape);
            checkpoint::restore_into(path, &t.name, v, Some(&src))?;
            n += 1;
        }
        Ok(n)
    }

    /// Writes the weights (safetensors with metadata) atomically.
    pub fn save_weights(
        &self,
        path: &Path,
        recipe_hash: &str,
        class_names: Vec<String>,
    ) -> Result<()> {
        let meta = WeightMeta {
            arch: self.arch,
            num_classes: if self.arch == Arch::Ssp {
                self.num_classes
            } else {
                0
            },
            class_names,
            recipe_hash: Some(recipe_hash.to_string()),
            source: format!("ssp-train ({})", self.arch.name()),
        };
        let w = net::weights_from_varstore(&self.vs, meta)?;
        let tmp = checkpoint::temp_path(path);
        weights::write_safetensors(&tmp, &w)?;
        std::fs::rename(&tmp, path).map_err(io_err(path))
    }
}

/// Saves a run checkpoint: model variables, Adam moments and `extra` tensors.
#[allow(clippy::too_many_arguments)]
pub fn save_checkpoint(
    path: &Path,
    model: &Model,
    adam: &Adam,
    extra: &[(String, Tensor)],
    step: u64,
    seed: u64,
    recipe_hash: &str,
    state: serde_json::Value,
) -> Result<()> {
    let mut t: Vec<(String, Tensor)> = model
        .all()
        .into_iter()
        .map(|(n, v)| (format!("model/{n}"), v))
        .collect();
    for (i, (n, _)) in adam.params.iter().enumerate() {
        t.push((format!("adam_m/{n}"), adam.m[i].shallow_clone()));
        t.push((format!("adam_v/{n}"), adam.v[i].shallow_clone()));
    }
    for (n, v) in extra {
        t.push((format!("task/{n}"), v.shallow_clone()));
    }
    let st = CheckpointState {
        format: CHECKPOINT_FORMAT.into(),
        step,
        seed,
        adam_t: adam.t,
        recipe_hash: recipe_hash.to_string(),
        extra: state,
    };
    checkpoint::save(path, &t, &st)
}

/// Restores a run checkpoint into the model, Adam and `extra`; returns its state.
pub fn restore_checkpoint(
    path: &Path,
    model: &Model,
    adam: &mut Adam,
    extra: &[(String, Tensor)],
) -> Result<CheckpointState> {
    let l = checkpoint::load(path)?;
    for (n, v) in model.all() {
        let k = format!("model/{n}");
        checkpoint::restore_into(path, &k, &v, l.tensors.get(&k))?;
    }
    for (i, (n, _)) in adam.params.iter().enumerate() {
        let km = format!("adam_m/{n}");
        let kv = format!("adam_v/{n}");
        checkpoint::restore_into(path, &km, &adam.m[i], l.tensors.get(&km))?;
        checkpoint::restore_into(path, &kv, &adam.v[i], l.tensors.get(&kv))?;
    }
    for (n, v) in extra {
        let k = format!("task/{n}");
        checkpoint::restore_into(path, &k, v, l.tensors.get(&k))?;
    }
    adam.t = l.state.adam_t;
    Ok(l.state)
}

/// A progress bar with its/s and ETA (hidden when `quiet`).
pub fn progress(total: u64, start: u64, quiet: bool) -> ProgressBar {
    let pb = ProgressBar::new(total);
    if quiet {
        pb.set_draw_target(ProgressDrawTarget::hidden());
    }
    if let Ok(s) = ProgressStyle::with_template(
        "{bar:30} {pos}/{len} [{elapsed_precise} < {eta_precise}, {per_sec}] {msg}",
    ) {
        pb.set_style(s);
    }
    pb.set_position(start);
    pb.reset_eta();
    pb
}
