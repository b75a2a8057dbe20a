//! MagicPoint: the `sp` encoder + detector head trained on Synthetic Shapes with the detector
//! loss (SuperPoint §4; the descriptor head is built but gets no gradient and is not trained).
//!
//! Loop ([`crate::runner::run_loop`]): for step t, batch = f(seed, t) ([`crate::data::shapes_batch`], prefetched); forward in training mode
//! (BatchNorm uses batch statistics and updates its running statistics); `L_p`
//! ([`crate::losses::detector_loss`]); Adam step with the scheduled rate. Every `log_every` steps a
//! CSV row, every `checkpoint_every` steps an atomic checkpoint, every `eval_every` steps (and at
//! the end) the held-out evaluation: detector loss, and cell-level precision / recall of the
//! arg-max class (a cell predicted as a keypoint position is correct when it equals the label) on
//! `eval_batches` batches of a separate seed, in evaluation mode.

use std::path::{Path, PathBuf};

use ssp_features::weights::Arch;
use tch::{Device, Kind, Tensor};

use crate::augment::DUSTBIN;
use crate::data::{shapes_batch, DetectorBatch, ShapesParams};
use crate::error::Result;
use crate::log::{plot_log, CsvLog};
use crate::losses::detector_loss;
use crate::optim::Adam;
use crate::recipe::Recipe;
use crate::runner::{
    maybe_resume, run_loop, save_checkpoint, setup, BatchSource, LoopPlan, Model, RunOptions,
    RunSummary, StepScalars, TrainPrecision, Trainer, CHECKPOINT_FILE, LOG_FILE,
};

/// Salt of the held-out evaluation seed.
const EVAL_SALT: u64 = 0xe7a1_0000_0000_0001;
/// File name of the trained weights.
pub const WEIGHTS_FILE: &str = "magicpoint.safetensors";
/// Plotted log columns.
const PLOTTED: [&str; 5] = ["loss", "eval_loss", "eval_precision", "eval_recall", "lr"];
/// Log columns.
const COLUMNS: [&str; 7] = [
    "step",
    "lr",
    "loss",
    "eval_loss",
    "eval_precision",
    "eval_recall",
    "seconds",
];

/// Held-out evaluation: (loss, precision, recall).
pub fn evaluate(
    model: &Model,
    shapes: &ShapesParams,
    seed: u64,
    batches: u64,
    batch: usize,
) -> Result<(f64, f64, f64)> {
    let dev = model.vs.device();
    let (mut loss, mut tp, mut np, mut nl) = (0.0, 0.0, 0.0, 0.0);
    for b in 0..batches.max(1) {
        let batch = shapes_batch(shapes, seed ^ EVAL_SALT, b, batch, dev)?;
        let (l, t, p, n) = tch::no_grad(|| -> Result<(f64, f64, f64, f64)> {
            let o = model.net.forward(&batch.images, false, false);
            let l = detector_loss(&o.logits, &batch.labels, &batch.valid)?.double_value(&[]);
            let pred = o.logits.argmax(1, false);
            let v = batch.valid.gt(0.5);
            let is_pred = pred.ne(DUSTBIN).logical_and(&v);
            let is_lab = batch.labels.ne(DUSTBIN).logical_and(&v);
            let hit = pred.eq_tensor(&batch.labels).logical_and(&is_lab);
            let c = |t: &Tensor| t.to_kind(Kind::Double).sum(Kind::Double).double_value(&[]);
            Ok((l, c(&hit), c(&is_pred), c(&is_lab)))
        })?;
        loss += l;
        tp += t;
        np += p;
        nl += n;
    }
    let nb = batches.max(1) as f64;
    Ok((
        loss / nb,
        if np > 0.0 { tp / np } else { 0.0 },
        if nl > 0.0 { tp / nl } else { 0.0 },
    ))
}

/// Synthetic Shapes batches of a run.
struct ShapesSource<'a> {
    shapes: &'a ShapesParams,
    seed: u64,
    batch: usize,
    device: Device,
}

impl BatchSource for ShapesSource<'_> {
    type Batch = DetectorBatch;
    fn batch(&self, step: u64) -> Result<DetectorBatch> {
        shapes_batch(self.shapes, self.seed, step, self.batch, self.device)
    }
}

/// The MagicPoint trainer's state.
struct MagicPoint<'a> {
    recipe: &'a Recipe,
    hash: &'a str,
    precision: TrainPrecision,
    model: Model,
    adam: Adam,
    out: &'a Path,
    log_path: PathBuf,
}

impl Trainer for MagicPoint<'_> {
    type Batch = DetectorBatch;

    fn train_step(&mut self, batch: DetectorBatch, lr: f64) -> Result<StepScalars> {
        // bf16: the network under autocast, its logits back in f32 for the loss.
        let o = self
            .precision
            .forward(self.model.net.as_ref(), &batch.images, false)?;
        let loss = detector_loss(&o.logits, &batch.labels, &batch.valid)?;
        self.adam.zero_grad();
        loss.f_backward()?;
        self.adam.step(lr)?;
        Ok(StepScalars {
            loss: loss.double_value(&[]),
            columns: Vec::new(),
        })
    }

    fn eval_width(&self) -> usize {
        3
    }

    fn evaluate(&mut self, _step: u64) -> Result<Vec<f64>> {
        let run = &self.recipe.run;
        let (l, p, r) = evaluate(
            &self.model,
            &self.recipe.shapes,
            run.seed,
            run.eval_batches,
            run.batch_size,
        )?;
        Ok(vec![l, p, r])
    }

    fn checkpoint(&mut self, step: u64) -> Result<()> {
        let run = &self.recipe.run;
        save_checkpoint(
            &self.out.join(CHECKPOINT_FILE),
            &self.model,
            &self.adam,
            &[],
            step,
            run.seed,
            self.hash,
            serde_json::Value::Null,
        )?;
        // Usable weights and plots at every checkpoint, so a partial run ships something.
        self.model
            .save_weights(&self.out.join(WEIGHTS_FILE), self.hash, Vec::new())?;
        plot_log(&self.log_path, self.out, &PLOTTED)?;
        Ok(())
    }
}

/// Trains a MagicPoint per `recipe` (with its hash) into `opts.out`.
pub fn train(recipe: &Recipe, hash: &str, opts: &RunOptions) -> Result<RunSummary> {
    let run = &recipe.run;
    let device = setup(
        opts.device.as_deref().unwrap_or(&run.device),
        opts.threads.or(run.threads),
        run.seed,
    )?;
    std::fs::create_dir_all(&opts.out).map_err(crate::error::io_err(&opts.out))?;
    let total = opts.steps.unwrap_or(run.steps);
    let precision =
        TrainPrecision::parse(opts.precision.as_deref().unwrap_or(&run.precision), device)?;
    let mut model = Model::new(Arch::Sp, 0, device);
    if precision == TrainPrecision::Bf16 {
        model.to_channels_last()?;
    }
    let mut adam = Adam::new(model.trainable());
    let ckpt = opts.out.join(CHECKPOINT_FILE);
    let start =
        maybe_resume(opts.resume, &ckpt, hash, &model, &mut adam, &[])?.map_or(0, |s| s.step);
    let log_path = opts.out.join(LOG_FILE);
    let mut log = CsvLog::open(&log_path, &COLUMNS, opts.resume.then_some(start))?;
    let source = ShapesSource {
        shapes: &recipe.shapes,
        seed: run.seed,
        batch: run.batch_size,
        device,
    };
    let mut mp = MagicPoint {
        recipe,
        hash,
        precision,
        model,
        adam,
        out: &opts.out,
        log_path,
    };
    let plan = LoopPlan {
        start,
        total,
        log_every: run.log_every,
        eval_every: run.eval_every,
        checkpoint_every: run.checkpoint_every,
        schedule: &recipe.optim,
        quiet: opts.quiet,
    };
    let stats = run_loop(&plan, &source, &mut mp, &mut log)?;
    let weights = opts.out.join(WEIGHTS_FILE);
    if stats.step == start {
        // Nothing to do (already at `total`): still write the weights of the checkpoint.
        mp.model.save_weights(&weights, hash, Vec::new())?;
    }
    Ok(RunSummary::from_loop(&stats, start, Some(weights)))
}
