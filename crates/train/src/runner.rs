//! Shared machinery of the training loops: device and threads, the network (from
//! `ssp-features`), trainable parameters, checkpoint save/restore, final weights, progress bar,
//! and the step loop itself ([`run_loop`]).
//!
//! The loop, for `t = start .. total`: batch `t` (a pure function of `(seed, t)`, built by a
//! [`BatchSource`] on a prefetch thread one step ahead, so that data generation overlaps the
//! network's forward/backward), `lr = schedule(t, total)`, one optimisation step
//! ([`Trainer::train_step`]); then, with `t' = t + 1`: the held-out evaluation when
//! `eval_every | t'` or `t' = total`, a CSV row `step, lr, loss, <train columns>, <eval
//! columns>, seconds` when `log_every | t'` or the evaluation ran, and an atomic checkpoint when
//! `checkpoint_every | t'` or `t' = total`. Because batch `t` depends only on `(seed, t)`, the
//! prefetching changes no number: a resumed or prefetched run draws the same batches.

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use ssp_features::nn::net::{self, SuperPointNet};
use ssp_features::nn::superpoint::DeviceChoice;
use ssp_features::weights::{self, Arch, WeightMeta};
use tch::{nn, Device, Tensor};

use crate::checkpoint::{self, CheckpointState, CHECKPOINT_FORMAT};
use crate::error::{io_err, Result, TrainError};
use crate::log::CsvLog;
use crate::optim::{Adam, Schedule};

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
    /// Precision override (`f32`, `bf16`): like the device and the threads, how a recipe is
    /// computed, not what it is, so its hash (and `--resume`) is unaffected.
    pub precision: Option<String>,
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
    /// Seconds this invocation waited for batches (data generation not hidden by the prefetch).
    pub data_wait_seconds: f64,
    /// Seconds in optimisation steps (forward, backward, optimiser).
    pub step_seconds: f64,
    /// The weights written.
    pub weights: Option<PathBuf>,
}

impl RunSummary {
    /// Summary of a loop that started at `start_step`.
    pub fn from_loop(stats: &LoopStats, start_step: u64, weights: Option<PathBuf>) -> Self {
        Self {
            step: stats.step,
            start_step,
            last_loss: stats.last_loss,
            steps_per_second: stats.steps_per_second(start_step),
            data_wait_seconds: stats.data_wait_seconds,
            step_seconds: stats.step_seconds,
            weights,
        }
    }
}

/// Restores `path` into the model, Adam and `extra` when `resume` and the file exists (a
/// warning when it was made with another recipe); returns the checkpoint state, `None` for a
/// fresh start.
pub fn maybe_resume(
    resume: bool,
    path: &Path,
    hash: &str,
    model: &Model,
    adam: &mut Adam,
    extra: &[(String, Tensor)],
) -> Result<Option<CheckpointState>> {
    if !(resume && path.exists()) {
        return Ok(None);
    }
    let st = restore_checkpoint(path, model, adam, extra)?;
    if st.recipe_hash != hash {
        tracing::warn!(
            "{}: checkpoint was made with recipe {} (now {hash})",
            path.display(),
            st.recipe_hash
        );
    }
    tracing::info!("resumed {} at step {}", path.display(), st.step);
    Ok(Some(st))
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

/// Arithmetic of the training forward pass (`[run] precision`).
///
/// `Bf16` is CPU mixed precision as PyTorch's `torch.autocast("cpu", dtype=torch.bfloat16)`:
/// inside the network's forward pass, libtorch's autocast runs convolutions in bfloat16
/// (oneDNN's AMX / AVX-512 kernels); the outputs are cast back to f32 and the losses computed
/// in f32 outside the autocast region ([`TrainPrecision::forward`]); the variables, their
/// gradients and Adam's moments stay f32 (the backward pass of each cast returns f32
/// gradients). Weights and inputs are held channels-last (NHWC memory), the
/// layout of oneDNN's fast bf16 kernels. bfloat16 has f32's exponent range, so no loss scaling
/// is needed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TrainPrecision {
    /// f32 everywhere.
    F32,
    /// bf16 autocast on the CPU.
    Bf16,
}

impl TrainPrecision {
    /// Parses `f32` / `bf16`; bf16 needs the CPU (`device`).
    pub fn parse(s: &str, device: Device) -> Result<Self> {
        match s {
            "f32" => Ok(Self::F32),
            "bf16" if device == Device::Cpu => Ok(Self::Bf16),
            "bf16" => Err(TrainError::InvalidConfig {
                name: "run.precision",
                value: s.into(),
                reason: "bf16 mixed precision is implemented for the CPU only".into(),
            }),
            other => Err(TrainError::InvalidConfig {
                name: "run.precision",
                value: other.into(),
                reason: "expected f32 or bf16".into(),
            }),
        }
    }

    /// The autocast region of a forward pass (none for f32); drop it before the losses and the
    /// backward pass.
    pub fn autocast(self) -> Option<ssp_features::nn::shim::CpuAutocastBf16> {
        (self == Self::Bf16).then(ssp_features::nn::shim::CpuAutocastBf16::enter)
    }

    /// The training forward pass of `net` on `x` in this precision: for bf16 under autocast,
    /// its outputs cast back to f32, so that the losses (and their matrix products, e.g. the
    /// descriptor loss's cell-to-cell dot products) are computed in f32 outside the autocast
    /// region. The casts are part of the graph: gradients flow back through them in bf16.
    pub fn forward(
        self,
        net: &dyn SuperPointNet,
        x: &Tensor,
        semantic: bool,
    ) -> Result<ssp_features::nn::net::NetOutput> {
        let x = self.input(x)?;
        let o = {
            let _autocast = self.autocast();
            net.forward(&x, true, semantic)
        };
        if self == Self::F32 {
            return Ok(o);
        }
        let f32 = |t: &Tensor| t.f_to_kind(tch::Kind::Float);
        Ok(ssp_features::nn::net::NetOutput {
            logits: f32(&o.logits)?,
            descriptors: f32(&o.descriptors)?,
            semantic: o.semantic.as_ref().map(f32).transpose()?,
        })
    }

    /// A network input in the layout of this precision (channels-last strides for bf16).
    pub fn input(self, x: &Tensor) -> Result<Tensor> {
        Ok(match self {
            Self::F32 => x.shallow_clone(),
            Self::Bf16 => channels_last(x)?,
        })
    }
}

/// `x` (4-D) with channels-last strides: `permute(0,2,3,1).contiguous().permute(0,3,1,2)`, an
/// NCHW-indexed tensor whose memory is NHWC (tch has no `memory_format` argument).
fn channels_last(x: &Tensor) -> Result<Tensor> {
    Ok(x.f_permute([0, 2, 3, 1])?
        .f_contiguous()?
        .f_permute([0, 3, 1, 2])?)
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

    /// Re-lays every 4-D variable (the convolution weights) out channels-last in place (same
    /// values, same variables; for [`TrainPrecision::Bf16`]). Call before the optimiser takes
    /// the variables, so that its moment buffers get the same layout.
    pub fn to_channels_last(&mut self) -> Result<()> {
        tch::no_grad(|| -> Result<()> {
            for (_, mut v) in self.vs.variables() {
                if v.dim() == 4 {
                    let cl = channels_last(&v)?;
                    v.f_set_data(&cl)?;
                }
            }
            Ok(())
        })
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

/// Builds the batch of a step (on the prefetch thread).
pub trait BatchSource: Sync {
    /// One training batch.
    type Batch: Send;
    /// Batch of step `step` (deterministic in `(seed, step)`).
    fn batch(&self, step: u64) -> Result<Self::Batch>;
}

/// Scalars of one optimisation step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepScalars {
    /// Total (balanced) training loss.
    pub loss: f64,
    /// The stage's further log columns, in order.
    pub columns: Vec<f64>,
}

/// One training stage driven by [`run_loop`].
pub trait Trainer {
    /// The batch type of its [`BatchSource`].
    type Batch;
    /// One optimisation step on `batch` at learning rate `lr`.
    fn train_step(&mut self, batch: Self::Batch, lr: f64) -> Result<StepScalars>;
    /// Number of evaluation columns of the log.
    fn eval_width(&self) -> usize;
    /// Held-out evaluation after step `step` (`eval_width` values).
    fn evaluate(&mut self, step: u64) -> Result<Vec<f64>>;
    /// Atomic checkpoint (and weights, plots) after step `step`.
    fn checkpoint(&mut self, step: u64) -> Result<()>;
}

/// Schedule of a [`run_loop`].
#[derive(Debug, Clone, Copy)]
pub struct LoopPlan<'a> {
    /// First step (0 or the checkpoint's).
    pub start: u64,
    /// Total steps.
    pub total: u64,
    /// CSV row every N steps.
    pub log_every: u64,
    /// Evaluation every N steps (0: only at the end).
    pub eval_every: u64,
    /// Checkpoint every K steps.
    pub checkpoint_every: u64,
    /// Learning-rate schedule.
    pub schedule: &'a Schedule,
    /// No progress bar.
    pub quiet: bool,
}

/// What a [`run_loop`] measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopStats {
    /// Step reached.
    pub step: u64,
    /// Last training loss.
    pub last_loss: f64,
    /// Wall time of the loop.
    pub seconds: f64,
    /// Wall time the trainer waited for batches (data generation not hidden by the prefetch).
    pub data_wait_seconds: f64,
    /// Wall time of the optimisation steps.
    pub step_seconds: f64,
    /// Wall time of the evaluations.
    pub eval_seconds: f64,
}

impl LoopStats {
    /// Training steps per second of the loop.
    pub fn steps_per_second(&self, start: u64) -> f64 {
        if self.seconds > 0.0 {
            (self.step - start) as f64 / self.seconds
        } else {
            0.0
        }
    }
}

/// Every multiple of `every` (0: never).
fn due(step: u64, every: u64) -> bool {
    every > 0 && step.is_multiple_of(every)
}

/// Runs the step loop of `plan` (see the module doc), logging into `log`.
pub fn run_loop<S, T>(
    plan: &LoopPlan<'_>,
    source: &S,
    trainer: &mut T,
    log: &mut CsvLog,
) -> Result<LoopStats>
where
    S: BatchSource,
    T: Trainer<Batch = S::Batch>,
{
    let pb = progress(plan.total, plan.start, plan.quiet);
    let t0 = Instant::now();
    let mut stats = LoopStats {
        step: plan.start,
        last_loss: f64::NAN,
        seconds: 0.0,
        data_wait_seconds: 0.0,
        step_seconds: 0.0,
        eval_seconds: 0.0,
    };
    let (start, total) = (plan.start, plan.total);
    std::thread::scope(|scope| -> Result<()> {
        // Capacity 1: at most one batch waits while the trainer works on the current one.
        let (tx, rx) = mpsc::sync_channel::<Result<S::Batch>>(1);
        scope.spawn(move || {
            for t in start..total {
                let b = source.batch(t);
                let failed = b.is_err();
                if tx.send(b).is_err() || failed {
                    break;
                }
            }
        });
        for t in start..total {
            let w = Instant::now();
            let batch = rx.recv().map_err(|_| TrainError::InvalidConfig {
                name: "prefetch",
                value: format!("step {t}"),
                reason: "the batch thread stopped".into(),
            })??;
            stats.data_wait_seconds += w.elapsed().as_secs_f64();
            let lr = plan.schedule.lr(t, total);
            let s0 = Instant::now();
            let sc = trainer.train_step(batch, lr)?;
            stats.step_seconds += s0.elapsed().as_secs_f64();
            let step = t + 1;
            stats.step = step;
            stats.last_loss = sc.loss;
            pb.set_position(step);
            pb.set_message(format!("loss {:.4}", sc.loss));
            let do_eval = step == total || due(step, plan.eval_every);
            let ev = if do_eval {
                let e0 = Instant::now();
                let v = trainer.evaluate(step)?;
                stats.eval_seconds += e0.elapsed().as_secs_f64();
                v
            } else {
                vec![f64::NAN; trainer.eval_width()]
            };
            if due(step, plan.log_every) || do_eval {
                let mut row = vec![step as f64, lr, sc.loss];
                row.extend_from_slice(&sc.columns);
                row.extend_from_slice(&ev);
                row.push(t0.elapsed().as_secs_f64());
                log.row(&row)?;
            }
            if due(step, plan.checkpoint_every) || step == total {
                trainer.checkpoint(step)?;
            }
        }
        // Dropping the receiver ends the prefetch thread at its next send.
        drop(rx);
        Ok(())
    })?;
    pb.finish();
    stats.seconds = t0.elapsed().as_secs_f64();
    tracing::info!(
        "{} steps in {:.1} s: {:.1} s waiting for data, {:.1} s in steps, {:.1} s evaluating",
        stats.step - start,
        stats.seconds,
        stats.data_wait_seconds,
        stats.step_seconds,
        stats.eval_seconds
    );
    Ok(stats)
}
