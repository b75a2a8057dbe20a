//! Joint training of `sp` / `ssp` (SuperPoint §5, SSp paper §III): pairs (image, random
//! homographic warp of it), photometric augmentation on both, detector loss on both images
//! against the pseudo labels, descriptor hinge loss with correspondences from the known warp,
//! semantic cross-entropy on both images (`ssp`, label map warped by nearest neighbour), and
//! multi-task balancing ([`crate::balance`]).
//!
//! Batches: `B` pairs are stacked as `2B` images (first the originals, then the warps) in one
//! forward pass. Each pair is drawn from its own stream `(seed, step, index)` like the shapes.
//! `H_2_1 = H_out_in` maps image-1 pixels to image-2 pixels.
//!
//! Loop: [`crate::runner::run_loop`] (batches prefetched on a second thread). Every
//! `eval_every` steps, when the recipe names `joint.eval_images`, the HPatches-style held-out
//! evaluation of [`crate::evalhook`] (repeatability, homography estimation at ε = 3, NN mAP,
//! keypoint count, dense cell accuracy) is logged next to every loss and the task weights (CSV,
//! PNG plot per column, refreshed at every checkpoint).

use std::path::{Path, PathBuf};

use rand::Rng;
use rayon::prelude::*;
use ssp_features::weights::Arch;
use tch::{Device, Kind, Tensor};

use crate::augment::{cell_labels, cell_valid, photometric};
use crate::balance::{
    central_direction, is_shared, uncertainty_total, BalanceKind, TaskLosses, Tensioner, ETA_INIT,
    TENSIONER_ALPHA, TENSIONER_HISTORY,
};
use crate::dataset::{load_folder_strided, Item};
use crate::error::{Result, TrainError};
use crate::evalhook::HeldOut;
use crate::log::{plot_log, CsvLog};
use crate::losses::{descriptor_loss, detector_loss, semantic_loss};
use crate::optim::Adam;
use crate::raster::Canvas;
use crate::recipe::{JointParams, Recipe};
use crate::rng::{sample_stream, stream_rng};
use crate::runner::{
    maybe_resume, run_loop, save_checkpoint, setup, BatchSource, LoopPlan, Model, RunOptions,
    RunSummary, StepScalars, TrainPrecision, Trainer, CHECKPOINT_FILE, LOG_FILE,
};
use crate::warp::{invert, sample_homography, warp_image, warp_keypoints, warp_labels};

/// CamVid class names (SegNet split, ids 0..10; 11 = void).
pub use ssp_features::weights::CAMVID_CLASS_NAMES as CAMVID_CLASSES;
/// Log columns of the training step (then [`EVAL_COLUMNS`], then `seconds`).
const TRAIN_COLUMNS: [&str; 11] = [
    "step", "lr", "loss", "det", "desc", "desc_pos", "desc_neg", "sem", "w_det", "w_desc", "w_sem",
];
/// Log columns of the in-loop evaluation ([`crate::evalhook`]).
const EVAL_COLUMNS: [&str; crate::evalhook::COLUMNS.len()] = crate::evalhook::COLUMNS;
/// Plotted log columns (one PNG each).
const PLOTTED: [&str; 13] = [
    "loss",
    "det",
    "desc",
    "sem",
    "w_det",
    "w_desc",
    "w_sem",
    "lr",
    "eval_rep",
    "eval_h3",
    "eval_mAP",
    "eval_kps",
    "eval_cell",
];

/// One training batch of pairs.
#[derive(Debug)]
pub struct PairBatch {
    /// `2B x 1 x H x W`.
    pub images: Tensor,
    /// `2B x Hc x Wc` cell labels.
    pub labels: Tensor,
    /// `2B x Hc x Wc` cell validity.
    pub valid: Tensor,
    /// `B x 3 x 3`.
    pub H_2_1: Tensor,
    /// `2B x H x W` class ids (`ssp`).
    pub semantic: Option<Tensor>,
}

struct Pair {
    img: [Vec<f32>; 2],
    labels: [Vec<i64>; 2],
    valid: [Vec<f32>; 2],
    h: [f32; 9],
    sem: Option<[Vec<u8>; 2]>,
}

fn make_pair(items: &[Item], j: &JointParams, seed: u64, step: u64, index: u64) -> Result<Pair> {
    let mut rng = stream_rng(seed, sample_stream(step, index));
    let it = &items[rng.random_range(0..items.len())];
    let (w, h) = (j.width, j.height);
    let H_in_out = sample_homography(&mut rng, &j.homography, w, h)?;
    let H_out_in = invert(&H_in_out)?;
    let (img2, valid2px) = warp_image(&it.image, w, h, &H_in_out);
    let k2: Vec<(f32, f32)> = warp_keypoints(&it.keypoints, &H_out_in, w, h, 0.0)
        .into_iter()
        .filter(|&(x, y)| {
            valid2px[(y.round() as usize).min(h - 1) * w + (x.round() as usize).min(w - 1)] == 1
        })
        .collect();
    let ignore = u8::try_from(j.ignore_index).unwrap_or(u8::MAX);
    let sem = it
        .semantic
        .as_ref()
        .map(|s| [s.clone(), warp_labels(s, w, h, &H_in_out, ignore)]);
    let mut c1 = Canvas {
        w,
        h,
        data: it.image.clone(),
    };
    let mut c2 = Canvas { w, h, data: img2 };
    photometric(&mut rng, &mut c1, &j.photometric);
    photometric(&mut rng, &mut c2, &j.photometric);
    let l1 = cell_labels(&mut rng, &it.keypoints, w, h);
    let l2 = cell_labels(&mut rng, &k2, w, h);
    let v1 = vec![1.0f32; l1.len()];
    let v2 = cell_valid(&valid2px, w, h);
    let n = H_out_in / H_out_in[(2, 2)];
    let hm = [
        n[(0, 0)],
        n[(0, 1)],
        n[(0, 2)],
        n[(1, 0)],
        n[(1, 1)],
        n[(1, 2)],
        n[(2, 0)],
        n[(2, 1)],
        n[(2, 2)],
    ]
    .map(|v| v as f32);
    Ok(Pair {
        img: [c1.data, c2.data],
        labels: [l1, l2],
        valid: [v1, v2],
        h: hm,
        sem,
    })
}

/// Builds batch `step`.
pub fn pair_batch(
    items: &[Item],
    j: &JointParams,
    seed: u64,
    step: u64,
    batch: usize,
    device: Device,
) -> Result<PairBatch> {
    let pairs: Vec<Pair> = (0..batch as u64)
        .into_par_iter()
        .map(|i| make_pair(items, j, seed, step, i))
        .collect::<Result<_>>()?;
    let b = batch as i64;
    let (w, h) = (j.width as i64, j.height as i64);
    let (wc, hc) = (w / 8, h / 8);
    let cat_f = |f: &dyn Fn(&Pair, usize) -> &[f32]| -> Vec<f32> {
        (0..2)
            .flat_map(|k| pairs.iter().flat_map(move |p| f(p, k).iter().copied()))
            .collect()
    };
    let images = cat_f(&|p, k| &p.img[k]);
    let valid = cat_f(&|p, k| &p.valid[k]);
    let labels: Vec<i64> = (0..2)
        .flat_map(|k| pairs.iter().flat_map(move |p| p.labels[k].iter().copied()))
        .collect();
    let hs: Vec<f32> = pairs.iter().flat_map(|p| p.h).collect();
    let semantic = if pairs.iter().all(|p| p.sem.is_some()) {
        let s: Vec<i64> = (0..2)
            .flat_map(|k| {
                pairs.iter().flat_map(move |p| {
                    p.sem
                        .iter()
                        .flat_map(move |s| s[k].iter().map(|&c| i64::from(c)))
                })
            })
            .collect();
        Some(Tensor::from_slice(&s).view([2 * b, h, w]).to_device(device))
    } else {
        None
    };
    Ok(PairBatch {
        images: Tensor::from_slice(&images)
            .view([2 * b, 1, h, w])
            .to_device(device),
        labels: Tensor::from_slice(&labels)
            .view([2 * b, hc, wc])
            .to_device(device),
        valid: Tensor::from_slice(&valid)
            .view([2 * b, hc, wc])
            .to_device(device),
        H_2_1: Tensor::from_slice(&hs).view([b, 3, 3]).to_device(device),
        semantic,
    })
}

/// Scalars of one step for the log.
#[derive(Debug, Clone, Copy, Default)]
struct StepLog {
    loss: f64,
    det: f64,
    desc: f64,
    pos: f64,
    neg: f64,
    sem: f64,
    w: [f64; 3],
}

/// The joint trainer's state.
struct Joint<'a> {
    j: &'a JointParams,
    precision: TrainPrecision,
    model: Model,
    adam: Adam,
    eta: Option<Tensor>,
    tensioner: Tensioner,
    class_weights: Option<Tensor>,
}

impl Joint<'_> {
    fn losses(&self, b: &PairBatch, n: i64) -> Result<(TaskLosses, f64, f64, f64)> {
        let ssp = self.model.arch == Arch::Ssp;
        // bf16: the network under autocast, its outputs back in f32 for the losses.
        let o = self
            .precision
            .forward(self.model.net.as_ref(), &b.images, ssp)?;
        let lg = |k: i64| o.logits.narrow(0, k * n, n);
        let lb = |k: i64| b.labels.narrow(0, k * n, n);
        let vb = |k: i64| b.valid.narrow(0, k * n, n);
        let det = detector_loss(&lg(0), &lb(0), &vb(0))? + detector_loss(&lg(1), &lb(1), &vb(1))?;
        let d = descriptor_loss(
            &o.descriptors.narrow(0, 0, n),
            &o.descriptors.narrow(0, n, n),
            &b.H_2_1,
            &vb(0),
            &vb(1),
            &self.j.descriptor,
        )?;
        let sem = match (&o.semantic, &b.semantic) {
            (Some(s), Some(l)) => {
                let cw = self.class_weights.as_ref();
                let ig = self.j.ignore_index;
                Some(
                    semantic_loss(&s.narrow(0, 0, n), &l.narrow(0, 0, n), cw, ig)?
                        + semantic_loss(&s.narrow(0, n, n), &l.narrow(0, n, n), cw, ig)?,
                )
            }
            (Some(_), None) => {
                return Err(TrainError::InvalidConfig {
                    name: "joint.semantic",
                    value: "none".into(),
                    reason: "ssp needs semantic labels".into(),
                })
            }
            _ => None,
        };
        let sem_v = sem.as_ref().map_or(f64::NAN, |s| s.double_value(&[]));
        let pos = d.positive.double_value(&[]);
        let neg = d.negative.double_value(&[]);
        let _ = sem_v;
        Ok((
            TaskLosses {
                detector: det,
                descriptor: d.total,
                semantic: sem,
            },
            pos,
            neg,
            sem_v,
        ))
    }

    fn step(&mut self, b: &PairBatch, n: i64, lr: f64) -> Result<StepLog> {
        let (t, pos, neg, sem_v) = self.losses(b, n)?;
        let det_v = t.detector.double_value(&[]);
        let desc_v = t.descriptor.double_value(&[]);
        let lam = self.j.lambda;
        self.adam.zero_grad();
        let mut log = StepLog {
            det: det_v,
            desc: desc_v,
            pos,
            neg,
            sem: sem_v,
            ..Default::default()
        };
        match self.j.balance {
            BalanceKind::Uniform => {
                let mut total = &t.detector + &t.descriptor * lam;
                if let Some(s) = &t.semantic {
                    total += s;
                }
                total.f_backward()?;
                log.loss = total.double_value(&[]);
                log.w = [1.0, lam, if t.semantic.is_some() { 1.0 } else { f64::NAN }];
            }
            BalanceKind::Uncertainty => {
                let eta = self
                    .eta
                    .as_ref()
                    .ok_or_else(|| TrainError::Geometry("uncertainty without η".into()))?;
                let total = uncertainty_total(&t.list(), eta);
                total.f_backward()?;
                log.loss = total.double_value(&[]);
                let e = Vec::<f64>::try_from(eta.detach().to_kind(Kind::Double))?;
                log.w = [
                    (-e[0]).exp(),
                    (-e[1]).exp(),
                    if t.semantic.is_some() {
                        (-e[2]).exp()
                    } else {
                        f64::NAN
                    },
                ];
            }
            BalanceKind::CentralTensioner => {
                let desc = &t.descriptor * lam;
                let mut tasks = vec![t.detector.shallow_clone(), desc];
                if let Some(s) = &t.semantic {
                    tasks.push(s.shallow_clone());
                }
                let shared: Vec<Tensor> = self
                    .adam
                    .params
                    .iter()
                    .filter(|(nm, _)| is_shared(nm))
                    .map(|(_, p)| p.shallow_clone())
                    .collect();
                let mut grads = Vec::with_capacity(tasks.len());
                for task in &tasks {
                    let g = Tensor::f_run_backward(&[task], &shared, true, false)?;
                    let flat =
                        Tensor::cat(&g.iter().map(|x| x.flatten(0, -1)).collect::<Vec<_>>(), 0);
                    grads.push(Vec::<f64>::try_from(
                        flat.to_kind(Kind::Double).to_device(Device::Cpu),
                    )?);
                }
                let cd = central_direction(&grads, &mut self.tensioner);
                let total = tasks
                    .iter()
                    .skip(1)
                    .fold(tasks[0].shallow_clone(), |a, b| a + b);
                total.f_backward()?;
                // Replace the encoder gradients by the central direction.
                let dir = Tensor::from_slice(&cd.direction).to_kind(Kind::Float);
                let mut off = 0i64;
                tch::no_grad(|| -> Result<()> {
                    for p in &shared {
                        let n = p.numel() as i64;
                        let mut g = p.grad();
                        g.f_copy_(
                            &dir.narrow(0, off, n)
                                .view(p.size().as_slice())
                                .to_device(p.device()),
                        )?;
                        off += n;
                    }
                    Ok(())
                })?;
                log.loss = total.double_value(&[]);
                log.w = [
                    cd.weights[0],
                    cd.weights[1],
                    cd.weights.get(2).copied().unwrap_or(f64::NAN),
                ];
            }
        }
        self.adam.step(lr)?;
        Ok(log)
    }
}

/// Pair batches of a run.
struct PairSource<'a> {
    items: &'a [Item],
    j: &'a JointParams,
    seed: u64,
    batch: usize,
    device: Device,
}

impl BatchSource for PairSource<'_> {
    type Batch = PairBatch;
    fn batch(&self, step: u64) -> Result<PairBatch> {
        pair_batch(self.items, self.j, self.seed, step, self.batch, self.device)
    }
}

/// Everything [`Trainer::checkpoint`] and [`Trainer::evaluate`] need besides the state.
struct RunCtx<'a> {
    hash: &'a str,
    seed: u64,
    ckpt: PathBuf,
    weights: PathBuf,
    names: Vec<String>,
    out: &'a Path,
    log_path: PathBuf,
    extra: Vec<(String, Tensor)>,
    held_out: Option<HeldOut>,
    n: i64,
}

/// [`Joint`] with its run context.
struct JointRun<'a> {
    st: Joint<'a>,
    ctx: RunCtx<'a>,
}

impl Trainer for JointRun<'_> {
    type Batch = PairBatch;

    fn train_step(&mut self, b: PairBatch, lr: f64) -> Result<StepScalars> {
        let l = self.st.step(&b, self.ctx.n, lr)?;
        Ok(StepScalars {
            loss: l.loss,
            columns: vec![l.det, l.desc, l.pos, l.neg, l.sem, l.w[0], l.w[1], l.w[2]],
        })
    }

    fn eval_width(&self) -> usize {
        EVAL_COLUMNS.len()
    }

    fn evaluate(&mut self, _step: u64) -> Result<Vec<f64>> {
        match &self.ctx.held_out {
            Some(h) => Ok(h.evaluate(&self.st.model, self.ctx.seed)?.columns()),
            None => Ok(vec![f64::NAN; EVAL_COLUMNS.len()]),
        }
    }

    fn checkpoint(&mut self, step: u64) -> Result<()> {
        let c = &self.ctx;
        let state =
            serde_json::to_value(&self.st.tensioner).map_err(|e| TrainError::Checkpoint {
                path: c.ckpt.clone(),
                reason: format!("tensioner state: {e}"),
            })?;
        save_checkpoint(
            &c.ckpt,
            &self.st.model,
            &self.st.adam,
            &c.extra,
            step,
            c.seed,
            c.hash,
            state,
        )?;
        self.st
            .model
            .save_weights(&c.weights, c.hash, c.names.clone())?;
        plot_log(&c.log_path, c.out, &PLOTTED)?;
        Ok(())
    }
}

/// Trains `sp` / `ssp` per `recipe` into `opts.out`.
pub fn train(recipe: &Recipe, hash: &str, opts: &RunOptions) -> Result<RunSummary> {
    let run = &recipe.run;
    let j = recipe
        .joint
        .as_ref()
        .ok_or_else(|| TrainError::InvalidConfig {
            name: "joint",
            value: "missing".into(),
            reason: "stage joint needs a [joint] section".into(),
        })?;
    let device = setup(
        opts.device.as_deref().unwrap_or(&run.device),
        opts.threads.or(run.threads),
        run.seed,
    )?;
    std::fs::create_dir_all(&opts.out).map_err(crate::error::io_err(&opts.out))?;
    let arch = Arch::parse(&j.arch)?;
    let ssp = arch == Arch::Ssp;
    let (items, skipped) = load_folder_strided(
        &j.images,
        Some(&j.keypoints),
        if ssp { j.semantic.as_deref() } else { None },
        j.width,
        j.height,
        j.image_stride,
    )?;
    tracing::info!("{} training images ({skipped} skipped)", items.len());
    let held_out = match &j.eval_images {
        Some(dir) => Some(HeldOut::build(
            dir,
            j.width,
            j.height,
            j.eval_pairs,
            &j.homography,
            run.seed,
        )?),
        None => None,
    };
    let precision =
        TrainPrecision::parse(opts.precision.as_deref().unwrap_or(&run.precision), device)?;
    let mut model = Model::new(arch, j.num_classes, device);
    if let Some(init) = &j.init {
        let n = model.init_from(init)?;
        tracing::info!("initialised {n} tensors from {}", init.display());
    }
    if precision == TrainPrecision::Bf16 {
        model.to_channels_last()?;
    }
    let mut params = model.trainable();
    let eta = (j.balance == BalanceKind::Uncertainty).then(|| {
        let k = if ssp { 3 } else { 2 };
        Tensor::from_slice(&ETA_INIT[..k])
            .to_kind(Kind::Float)
            .to_device(device)
            .set_requires_grad(true)
    });
    if let Some(e) = &eta {
        params.push(("task.eta".into(), e.shallow_clone()));
    }
    let adam = Adam::new(params);
    let class_weights = (!j.class_weights.is_empty()).then(|| {
        Tensor::from_slice(&j.class_weights)
            .to_kind(Kind::Float)
            .to_device(device)
    });
    let mut st = Joint {
        j,
        precision,
        model,
        adam,
        eta,
        tensioner: Tensioner::new(if ssp { 3 } else { 2 }, TENSIONER_HISTORY, TENSIONER_ALPHA),
        class_weights,
    };
    let extra: Vec<(String, Tensor)> = st
        .eta
        .iter()
        .map(|e| ("eta".to_string(), e.shallow_clone()))
        .collect();
    let ckpt = opts.out.join(CHECKPOINT_FILE);
    let total = opts.steps.unwrap_or(run.steps);
    let mut start = 0;
    if let Some(s) = maybe_resume(opts.resume, &ckpt, hash, &st.model, &mut st.adam, &extra)? {
        if let Ok(t) = serde_json::from_value::<Tensioner>(s.extra.clone()) {
            st.tensioner = t;
        }
        start = s.step;
    }
    let columns: Vec<&str> = TRAIN_COLUMNS
        .iter()
        .chain(EVAL_COLUMNS.iter())
        .chain(std::iter::once(&"seconds"))
        .copied()
        .collect();
    let log_path = opts.out.join(LOG_FILE);
    let mut log = CsvLog::open(&log_path, &columns, opts.resume.then_some(start))?;
    let weights = opts.out.join(format!("{}.safetensors", arch.name()));
    let names: Vec<String> = if ssp && j.num_classes == CAMVID_CLASSES.len() {
        CAMVID_CLASSES.iter().map(|s| s.to_string()).collect()
    } else {
        Vec::new()
    };
    let source = PairSource {
        items: &items,
        j,
        seed: run.seed,
        batch: run.batch_size,
        device,
    };
    let mut jr = JointRun {
        st,
        ctx: RunCtx {
            hash,
            seed: run.seed,
            ckpt,
            weights: weights.clone(),
            names,
            out: &opts.out,
            log_path,
            extra,
            held_out,
            n: run.batch_size as i64,
        },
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
    let stats = run_loop(&plan, &source, &mut jr, &mut log)?;
    if stats.step == start {
        let c = &jr.ctx;
        jr.st
            .model
            .save_weights(&c.weights, c.hash, c.names.clone())?;
    }
    Ok(RunSummary::from_loop(&stats, start, Some(weights)))
}
