//! Descriptor-training probe: does the joint stage's descriptor loss make the descriptors
//! discriminative, and on which images? It measures the dense cell nearest-neighbour accuracy
//! ([`ssp_train::losses::cell_nn_accuracy`]: the fraction of image-1 cells whose nearest image-2
//! cell by descriptor dot product is a positive of the known warp) on
//! * `train`: the fixed batch of step 0 of the recipe's pair stream,
//! * `held`: 16 other pairs of the recipe's images (stream seed 7, step 1 000 000),
//! * `other`: 16 pairs of the folder and size in `PROBE_HELD=DIR:WxH` (optional; no labels
//!   needed), e.g. photos at the evaluation size,
//!
//! while training (Adam, the recipe's detector and descriptor losses, `sp` from the recipe's
//! `init`) on the fixed batch (`overfit`) or on the recipe's stream (`stream`); `eval` only
//! measures a weights file. Session 7 used it to find that CamVid-only training improved
//! `held` but not `other` (docs/RESULTS.md, "Session 7").
//!
//! ```text
//! cargo run --release -p ssp-train --example desc_probe -- RECIPE overfit|stream STEPS LR [desc-only]
//! cargo run --release -p ssp-train --example desc_probe -- RECIPE eval ARCH WEIGHTS
//! ```
//! `PROBE_THREADS` sets libtorch's threads (default 2); `PROBE_BN_BATCH=1` measures with
//! BatchNorm on batch statistics instead of the running ones (a check of the running
//! statistics). `eval` also prints the median L2 distance from a held-out cell to its nearest
//! positive and its nearest negative cell (and, with `PROBE_ALL_NEGATIVES=1`, over all negative
//! pairs); training runs print the first two at every report.
use std::error::Error;
use std::path::Path;

use ssp_features::weights::Arch;
use ssp_train::joint::{pair_batch, PairBatch};
use ssp_train::losses::{
    cell_nn_accuracy, closest_positive_negative, correspondences, descriptor_loss, detector_loss,
};
use ssp_train::optim::Adam;
use ssp_train::recipe::{JointParams, Recipe};
use ssp_train::runner::Model;
use tch::{Device, Kind, Tensor};

type Res<T> = Result<T, Box<dyn Error>>;

/// Pairs per held-out batch.
const HELD_PAIRS: usize = 16;
/// Stream seed and step of the held-out batches (never a training step).
const HELD_STREAM: (u64, u64) = (7, 1_000_000);

/// `PROBE_BN_BATCH` set: BatchNorm on batch statistics (training mode) in the measurements.
fn bn_batch() -> bool {
    std::env::var_os("PROBE_BN_BATCH").is_some()
}

/// What the probe reports of one batch of `n` pairs, from one forward pass (evaluation mode
/// unless `PROBE_BN_BATCH`).
struct Measures {
    /// Cell accuracy; NaN when undefined.
    accuracy: f64,
    /// Median L2 distance from a cell to its closest positive / negative cell (unit descriptors:
    /// `‖a − b‖ = √(2 − 2 aᵀb)`): where a matching threshold such as the SLAM matcher's
    /// 0.7 / 0.9 falls for these descriptors.
    closest: (f64, f64),
}

fn measure(model: &Model, b: &PairBatch, n: i64, label: &str) -> Res<Measures> {
    let o = tch::no_grad(|| model.net.forward(&b.images, bn_batch(), false));
    let d = &o.descriptors;
    let (d1, d2) = (d.narrow(0, 0, n), d.narrow(0, n, n));
    let (v1, v2) = (b.valid.narrow(0, 0, n), b.valid.narrow(0, n, n));
    let accuracy = cell_nn_accuracy(&d1, &d2, &b.H_2_1, &v1, &v2, 8.0)?.unwrap_or(f64::NAN);
    let (pos, neg) = closest_positive_negative(&d1, &d2, &b.H_2_1, &v1, &v2, 8.0)?;
    let median = |t: &Tensor| t.to_kind(Kind::Double).median().double_value(&[]);
    if std::env::var_os("PROBE_ALL_NEGATIVES").is_some() {
        let s = d1.size();
        let cells = s[2] * s[3];
        let dot = d1
            .reshape([n, s[1], cells])
            .transpose(1, 2)
            .bmm(&d2.reshape([n, s[1], cells]));
        let neg_pairs =
            (-correspondences(&b.H_2_1, s[2], s[3], 8.0)? + 1.0) * v2.reshape([n, 1, cells]);
        let all = dot.masked_select(&neg_pairs.gt(0.5));
        println!(
            "{label}: median L2 distance over all negative pairs {:.3}",
            median(&(-(all * 2.0) + 2.0).clamp_min(0.0).sqrt())
        );
    }
    Ok(Measures {
        accuracy,
        closest: (median(&pos), median(&neg)),
    })
}

/// The recipe's images with their labels, and its held-out batch.
fn recipe_sets(j: &JointParams) -> Res<(Vec<ssp_train::dataset::Item>, PairBatch)> {
    let (items, _) = ssp_train::dataset::load_folder_strided(
        &j.images,
        Some(&j.keypoints),
        None,
        j.width,
        j.height,
        j.image_stride,
    )?;
    let held = pair_batch(
        &items,
        j,
        HELD_STREAM.0,
        HELD_STREAM.1,
        HELD_PAIRS,
        Device::Cpu,
    )?;
    Ok((items, held))
}

/// The `PROBE_HELD=DIR:WxH` batch, if asked for.
fn other_set(j: &JointParams) -> Res<Option<PairBatch>> {
    let Ok(v) = std::env::var("PROBE_HELD") else {
        return Ok(None);
    };
    let bad = || format!("PROBE_HELD={v}: expected DIR:WIDTHxHEIGHT");
    let (dir, size) = v.split_once(':').ok_or_else(bad)?;
    let (w, h) = size.split_once('x').ok_or_else(bad)?;
    let mut jj = j.clone();
    jj.width = w.parse().map_err(|_| bad())?;
    jj.height = h.parse().map_err(|_| bad())?;
    let (items, _) = ssp_train::dataset::load_folder_strided(
        Path::new(dir),
        None,
        None,
        jj.width,
        jj.height,
        1,
    )?;
    let b = pair_batch(
        &items,
        &jj,
        HELD_STREAM.0,
        HELD_STREAM.1,
        HELD_PAIRS,
        Device::Cpu,
    )?;
    Ok(Some(b))
}

fn other_accuracy(model: &Model, other: &Option<PairBatch>) -> Res<f64> {
    match other {
        Some(b) => Ok(measure(model, b, HELD_PAIRS as i64, "other")?.accuracy),
        None => Ok(f64::NAN),
    }
}

fn eval_only(j: &JointParams, arch: &str, weights: &str) -> Res<()> {
    let (_, held) = recipe_sets(j)?;
    let other = other_set(j)?;
    let arch = Arch::parse(arch)?;
    let mut model = Model::new(arch, j.num_classes, Device::Cpu);
    let w = ssp_features::weights::read_weights(Path::new(weights), Some(arch))?;
    ssp_features::nn::net::load_into(&mut model.vs, &w)?;
    let m = measure(&model, &held, HELD_PAIRS as i64, "held")?;
    println!(
        "{weights}: held_acc {:.3} other_acc {:.3}",
        m.accuracy,
        other_accuracy(&model, &other)?
    );
    println!(
        "held: median L2 distance to the nearest positive {:.3}, to the nearest negative {:.3}",
        m.closest.0, m.closest.1
    );
    Ok(())
}

fn train(recipe: &Recipe, j: &JointParams, args: &[String]) -> Res<()> {
    let usage = "usage: desc_probe RECIPE overfit|stream STEPS LR [desc-only]";
    let steps: u64 = args.get(3).ok_or(usage)?.parse()?;
    let lr: f64 = args.get(4).ok_or(usage)?.parse()?;
    let overfit = args[2] == "overfit";
    let desc_only = args.get(5).is_some_and(|a| a == "desc-only");
    tch::manual_seed(0);
    let (items, held) = recipe_sets(j)?;
    let other = other_set(j)?;
    let batch = recipe.run.batch_size;
    let n = batch as i64;
    let fixed = pair_batch(&items, j, 0, 0, batch, Device::Cpu)?;
    let mut model = Model::new(Arch::Sp, 0, Device::Cpu);
    if let Some(init) = &j.init {
        model.init_from(init)?;
    }
    let mut adam = Adam::new(model.trainable());
    let report = |model: &Model| -> Res<String> {
        let h = measure(model, &held, HELD_PAIRS as i64, "held")?;
        Ok(format!(
            "train_acc {:.3} held_acc {:.3} other_acc {:.3} held_pos_l2 {:.3} held_neg_l2 {:.3}",
            measure(model, &fixed, n, "train")?.accuracy,
            h.accuracy,
            other_accuracy(model, &other)?,
            h.closest.0,
            h.closest.1
        ))
    };
    println!("step 0 {}", report(&model)?);
    for step in 1..=steps {
        let stream;
        let b = if overfit {
            &fixed
        } else {
            stream = pair_batch(&items, j, 0, step, batch, Device::Cpu)?;
            &stream
        };
        let o = model.net.forward(&b.images, true, false);
        let part = |t: &tch::Tensor, k: i64| t.narrow(0, k * n, n);
        let det = detector_loss(&part(&o.logits, 0), &part(&b.labels, 0), &part(&b.valid, 0))?
            + detector_loss(&part(&o.logits, 1), &part(&b.labels, 1), &part(&b.valid, 1))?;
        let d = descriptor_loss(
            &part(&o.descriptors, 0),
            &part(&o.descriptors, 1),
            &b.H_2_1,
            &part(&b.valid, 0),
            &part(&b.valid, 1),
            &j.descriptor,
        )?;
        let total = if desc_only {
            d.total.shallow_clone()
        } else {
            &det + &d.total * j.lambda
        };
        adam.zero_grad();
        total.f_backward()?;
        adam.step(lr)?;
        if step % 25 == 0 || step == steps {
            println!(
                "step {step} det {:.3} pos {:.3} neg {:.3} {}",
                det.double_value(&[]),
                d.positive.double_value(&[]),
                d.negative.double_value(&[]),
                report(&model)?
            );
        }
    }
    Ok(())
}

fn main() -> Res<()> {
    let args: Vec<String> = std::env::args().collect();
    let usage = "usage: desc_probe RECIPE overfit|stream|eval ...";
    let (recipe, _) = Recipe::load(Path::new(args.get(1).ok_or(usage)?))?;
    let j = recipe
        .joint
        .as_ref()
        .ok_or("the recipe has no [joint] section")?;
    let threads = std::env::var("PROBE_THREADS").map_or(Ok(2), |v| v.parse())?;
    tch::set_num_threads(threads);
    match args.get(2).map(String::as_str) {
        Some("eval") => eval_only(
            j,
            args.get(3)
                .ok_or("usage: desc_probe RECIPE eval ARCH WEIGHTS")?,
            args.get(4)
                .ok_or("usage: desc_probe RECIPE eval ARCH WEIGHTS")?,
        ),
        Some("overfit" | "stream") => train(&recipe, j, &args),
        _ => Err(usage.into()),
    }
}
