//! MagicPoint: the `sp` encoder + detector head trained on Synthetic Shapes with the detector
//! loss (SuperPoint §4; the descriptor head is built but gets no gradient and is not trained).
//!
//! Loop: for step t, batch = f(seed, t) ([`crate::data::shapes_batch`]); forward in training mode
//! (BatchNorm uses batch statistics and updates its running statistics); `L_p`
//! ([`crate::losses::detector_loss`]); Adam step with the scheduled rate. Every `log_every` steps a
//! CSV row, every `checkpoint_every` steps an atomic checkpoint, every `eval_every` steps (and at
//! the end) the held-out evaluation: detector loss, and cell-level precision / recall of the
//! arg-max class (a cell predicted as a keypoint position is correct when it equals the label) on
//! `eval_batches` batches of a separate seed, in evaluation mode.

use std::time::Instant;

use ssp_features::weights::Arch;
use tch::{Kind, Tensor};

use crate::augment::DUSTBIN;
use crate::data::{shapes_batch, ShapesParams};
use crate::error::Result;
use crate::log::{plot_log, CsvLog};
use crate::losses::detector_loss;
use crate::optim::Adam;
use crate::recipe::Recipe;
use crate::runner::{
    progress, restore_checkpoint, save_checkpoint, setup, Model, RunOptions, RunSummary,
    CHECKPOINT_FILE, LOG_FILE,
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
    let model = Model::new(Arch::Sp, 0, device);
    let mut adam = Adam::new(model.trainable());
    let ckpt = opts.out.join(CHECKPOINT_FILE);
    let mut start = 0;
    if opts.resume && ckpt.exists() {
        let st = restore_checkpoint(&ckpt, &model, &mut adam, &[])?;
        if st.recipe_hash != hash {
            tracing::warn!(
                "{}: checkpoint was made with recipe {} (now {hash})",
                ckpt.display(),
                st.recipe_hash
            );
        }
        start = st.step;
        tracing::info!("resumed {} at step {start}", ckpt.display());
    }
    let mut log = CsvLog::open(
        &opts.out.join(LOG_FILE),
        &COLUMNS,
        opts.resume.then_some(start),
    )?;
    let pb = progress(total, start, opts.quiet);
    let t0 = Instant::now();
    let mut last = f64::NAN;
    let mut step = start;
    while step < total {
        let lr = recipe.optim.lr(step, total);
        let batch = shapes_batch(&recipe.shapes, run.seed, step, run.batch_size, device)?;
        let o = model.net.forward(&batch.images, true, false);
        let loss = detector_loss(&o.logits, &batch.labels, &batch.valid)?;
        adam.zero_grad();
        loss.f_backward()?;
        adam.step(lr)?;
        last = loss.double_value(&[]);
        step += 1;
        pb.set_position(step);
        pb.set_message(format!("loss {last:.4}"));
        let do_eval = step == total || (run.eval_every > 0 && step % run.eval_every == 0);
        let (el, ep, er) = if do_eval {
            evaluate(
                &model,
                &recipe.shapes,
                run.seed,
                run.eval_batches,
                run.batch_size,
            )?
        } else {
            (f64::NAN, f64::NAN, f64::NAN)
        };
        if step % run.log_every == 0 || do_eval {
            log.row(&[
                step as f64,
                lr,
                last,
                el,
                ep,
                er,
                t0.elapsed().as_secs_f64(),
            ])?;
        }
        if step % run.checkpoint_every == 0 || step == total {
            save_checkpoint(
                &ckpt,
                &model,
                &adam,
                &[],
                step,
                run.seed,
                hash,
                serde_json::Value::Null,
            )?;
            // Usable weights and plots at every checkpoint, so a partial run ships something.
            model.save_weights(&opts.out.join(WEIGHTS_FILE), hash, Vec::new())?;
            plot_log(log.path(), &opts.out, &PLOTTED)?;
        }
    }
    pb.finish();
    let secs = t0.elapsed().as_secs_f64();
    let weights = opts.out.join(WEIGHTS_FILE);
    model.save_weights(&weights, hash, Vec::new())?;
    plot_log(log.path(), &opts.out, &PLOTTED)?;
    Ok(RunSummary {
        step,
        start_step: start,
        last_loss: last,
        steps_per_second: if secs > 0.0 {
            (step - start) as f64 / secs
        } else {
            0.0
        },
        weights: Some(weights),
    })
}
