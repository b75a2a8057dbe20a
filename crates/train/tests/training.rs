//! End-to-end checks of the training loops (seeded, small, CPU).

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use ssp_features::weights::Arch;
use ssp_train::balance::{BalanceKind, Tensioner};
use ssp_train::data::{shapes_batch, ShapesParams};
use ssp_train::losses::detector_loss;
use ssp_train::optim::Adam;
use ssp_train::runner::Model;
use tch::Device;

/// libtorch's generator is process-wide and the tests of this binary run in parallel threads:
/// each test that draws from it in this process holds this lock for its whole run (seeded 0), so that its initialisation and
/// its random draws are the same in every run of the binary (without it the bf16 test's
/// initialisation varied with the other tests' timing and its 0.8x bound failed one CI run of
/// two, at 0.804x).
static SEEDED: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Takes [`SEEDED`] (a test that panicked while holding it does not poison the others).
fn seeded() -> std::sync::MutexGuard<'static, ()> {
    let guard = SEEDED.lock().unwrap_or_else(|e| e.into_inner());
    tch::manual_seed(0);
    guard
}

/// A fixed batch of four 48x64 Synthetic Shapes with their labels (seed 3).
fn fixed_shapes_batch() -> ssp_train::data::DetectorBatch {
    let p = ShapesParams {
        height: 48,
        width: 64,
        ..Default::default()
    };
    shapes_batch(&p, 3, 0, 4, Device::Cpu).unwrap()
}

#[test]
fn twenty_steps_lower_the_detector_loss_on_a_fixed_batch() {
    let _seeded = seeded();
    tch::set_num_threads(1);
    let batch = fixed_shapes_batch();
    let model = Model::new(Arch::Sp, 0, Device::Cpu);
    let mut adam = Adam::new(model.trainable());
    let mut losses = Vec::new();
    for _ in 0..20 {
        let o = model.net.forward(&batch.images, true, false);
        let l = detector_loss(&o.logits, &batch.labels, &batch.valid).unwrap();
        adam.zero_grad();
        l.backward();
        adam.step(1e-3).unwrap();
        losses.push(l.double_value(&[]));
    }
    assert!(losses.iter().all(|v| v.is_finite()));
    // Starts near ln 65 ≈ 4.17 (random init) and must drop clearly on a batch it sees 20 times
    // (measured: 4.32 -> 3.11, decreasing at every step).
    assert!(losses[19] < 0.8 * losses[0], "{losses:?}");
    assert!(losses.windows(2).all(|w| w[1] < w[0]), "{losses:?}");
}

/// CPU mixed precision (`[run] precision = "bf16"`): on the same fixed batch from the same
/// initialisation, the bf16 run follows the f32 losses step by step, and its variables stay
/// f32 (channels-last) with f32 gradients.
#[test]
fn bf16_mixed_precision_follows_the_f32_losses() {
    use ssp_train::runner::TrainPrecision;
    tch::set_num_threads(1);
    let batch = fixed_shapes_batch();
    // One initialisation for both runs, copied (re-seeding between the two runs would repeat
    // it too, under the lock; the copy makes that explicit).
    let _seeded = seeded();
    let initial = Model::new(Arch::Sp, 0, Device::Cpu);
    let run = |precision: TrainPrecision| -> (Vec<f64>, Model) {
        let mut model = Model::new(Arch::Sp, 0, Device::Cpu);
        model.vs.copy(&initial.vs).unwrap();
        if precision == TrainPrecision::Bf16 {
            model.to_channels_last().unwrap();
        }
        let mut adam = Adam::new(model.trainable());
        let mut losses = Vec::new();
        for _ in 0..10 {
            let o = precision
                .forward(model.net.as_ref(), &batch.images, false)
                .unwrap();
            assert_eq!(o.logits.kind(), tch::Kind::Float);
            let l = detector_loss(&o.logits, &batch.labels, &batch.valid).unwrap();
            adam.zero_grad();
            l.backward();
            adam.step(1e-3).unwrap();
            losses.push(l.double_value(&[]));
        }
        (losses, model)
    };
    let (f32_losses, _) = run(TrainPrecision::F32);
    let (bf16_losses, model) = run(TrainPrecision::Bf16);
    // Measured once: 4.322 → 3.227 in f32, 4.317 → 3.332 in bf16 (bf16 rounding of the
    // gradients slows this tiny problem a little; the joint runs of the street set agree to
    // 0.3 %). The initialisation may differ between runs of the test binary, not between the
    // two runs here.
    for (a, b) in f32_losses.iter().zip(&bf16_losses) {
        assert!(
            (a - b).abs() < 0.05 * a,
            "f32 {f32_losses:?}\nbf16 {bf16_losses:?}"
        );
    }
    assert!(
        bf16_losses.windows(2).all(|w| w[1] < w[0]),
        "{bf16_losses:?}"
    );
    assert!(bf16_losses[9] < 0.8 * bf16_losses[0], "{bf16_losses:?}");
    for (name, v) in model.trainable() {
        assert_eq!(v.kind(), tch::Kind::Float, "{name}");
        // (The descriptor head gets no gradient from the detector loss.)
        let g = v.grad();
        if g.defined() {
            assert_eq!(g.kind(), tch::Kind::Float, "{name} gradient");
        }
        if v.dim() == 4 && v.size()[1] > 1 {
            let s = v.size();
            // Channels-last strides: the channel index moves fastest (one input channel, as
            // conv1a, has no layout to speak of).
            assert_eq!(v.stride()[1], 1, "{name} {s:?} strides {:?}", v.stride());
        }
    }
    assert!(TrainPrecision::parse("bf16", Device::Cuda(0)).is_err());
    assert!(TrainPrecision::parse("f16", Device::Cpu).is_err());
}

fn write_pair_dataset(dir: &Path) -> (std::path::PathBuf, std::path::PathBuf, std::path::PathBuf) {
    let (img, kp, sem) = (dir.join("img"), dir.join("kp"), dir.join("sem"));
    for d in [&img, &kp, &sem] {
        std::fs::create_dir_all(d).unwrap();
    }
    let p = ShapesParams {
        height: 48,
        width: 64,
        homography: None,
        ..Default::default()
    };
    for i in 0..3u64 {
        let s = ssp_train::data::shapes_sample(&p, 1, 0, i).unwrap();
        let g = image::GrayImage::from_fn(64, 48, |x, y| {
            image::Luma([(s.image.data[(y * 64 + x) as usize] * 255.0) as u8])
        });
        g.save(img.join(format!("{i}.png"))).unwrap();
        let k: Vec<(f32, f32, f32)> = s.keypoints.iter().map(|&(x, y)| (x, y, 1.0)).collect();
        ssp_train::dataset::write_keypoints(&kp.join(format!("{i}.txt")), &k).unwrap();
        // Class = bright (1) / dark (0) with a void band (11).
        let l = image::GrayImage::from_fn(64, 48, |x, y| {
            let v = s.image.data[(y * 64 + x) as usize];
            image::Luma([if y < 4 {
                11
            } else if v > 0.5 {
                1
            } else {
                0
            }])
        });
        l.save(sem.join(format!("{i}.png"))).unwrap();
    }
    (img, kp, sem)
}

#[test]
fn joint_ssp_runs_with_each_balancing_and_resumes() {
    let _seeded = seeded();
    let dir = tempfile::tempdir().unwrap();
    let (img, kp, sem) = write_pair_dataset(dir.path());
    for (k, bal) in ["uniform", "uncertainty", "central-tensioner"]
        .iter()
        .enumerate()
    {
        let text = format!(
            "stage = \"joint\"\n[run]\nseed = 1\nsteps = 4\nbatch_size = 2\ncheckpoint_every = 2\nlog_every = 1\nthreads = 1\n\
             [joint]\narch = \"ssp\"\nbalance = \"{bal}\"\nimages = {:?}\nkeypoints = {:?}\nsemantic = {:?}\nnum_classes = 2\n\
             ignore_index = 11\nheight = 48\nwidth = 64\nlambda = 1.0\n[joint.descriptor]\nlambda_d = 1.0\n",
            img, kp, sem
        );
        let recipe = ssp_train::recipe::Recipe::parse(&text, Path::new("t.toml")).unwrap();
        let out = dir.path().join(format!("run{k}"));
        // The central-tensioner run (per-task gradients on the encoder) in bf16.
        let precision = (*bal == "central-tensioner").then(|| "bf16".to_string());
        let opts = ssp_train::runner::RunOptions {
            out: out.clone(),
            quiet: true,
            steps: Some(2),
            precision,
            ..Default::default()
        };
        let s = ssp_train::joint::train(&recipe, "h", &opts).unwrap();
        assert_eq!(s.step, 2);
        assert!(s.last_loss.is_finite(), "{bal}: {}", s.last_loss);
        let resumed = ssp_train::joint::train(
            &recipe,
            "h",
            &ssp_train::runner::RunOptions {
                resume: true,
                steps: None,
                ..opts
            },
        )
        .unwrap();
        assert_eq!((resumed.start_step, resumed.step), (2, 4), "{bal}");
        let w =
            ssp_features::weights::read_safetensors(&out.join("ssp.safetensors"), None).unwrap();
        assert_eq!(w.meta.arch, Arch::Ssp);
        let log = std::fs::read_to_string(out.join("log.csv")).unwrap();
        assert_eq!(log.lines().count(), 1 + 4, "{bal}: {log}");
    }
    let _ = (BalanceKind::Uniform, Tensioner::new(1, 1, 0.0));
}

#[test]
fn held_out_evaluation_is_perfect_on_identical_pairs_and_logged_by_joint_training() {
    let _seeded = seeded();
    tch::set_num_threads(1);
    let dir = tempfile::tempdir().unwrap();
    let (img, kp, sem) = write_pair_dataset(dir.path());
    // Identity warps: image 2 = image 1, so the same keypoints and descriptors come out of both
    // images; every metric must then be exactly 1 (an untrained net still fires: its softmax is
    // near 1/65 ≈ 0.0154 everywhere, above the 0.015 threshold).
    let identity = ssp_train::warp::HomographyParams {
        perspective: false,
        scaling: false,
        rotation: false,
        translation: false,
        patch_ratio: 1.0,
        ..Default::default()
    };
    let held = ssp_train::evalhook::HeldOut::build(&img, 64, 48, 3, &identity, 0).unwrap();
    assert_eq!(held.len(), 3);
    let model = Model::new(Arch::Sp, 0, Device::Cpu);
    let m = held.evaluate(&model, 0).unwrap();
    assert!(m.keypoints >= 4.0, "{m:?}");
    assert_eq!(
        (m.repeatability, m.homography_3, m.nn_map, m.cell_accuracy),
        (1.0, 1.0, 1.0, 1.0),
        "{m:?}"
    );
    // Real warps: the figures are fractions, and a random net is far from perfect.
    let warped =
        ssp_train::evalhook::HeldOut::build(&img, 64, 48, 3, &Default::default(), 0).unwrap();
    let r = warped.evaluate(&model, 0).unwrap();
    for v in [r.repeatability, r.homography_3, r.nn_map, r.cell_accuracy] {
        assert!((0.0..=1.0).contains(&v), "{r:?}");
    }
    // Joint training logs the five evaluation columns at the evaluation steps only.
    let text = format!(
        "stage = \"joint\"\n[run]\nseed = 1\nsteps = 4\nbatch_size = 2\ncheckpoint_every = 2\nlog_every = 1\n\
         eval_every = 2\nthreads = 1\n[joint]\narch = \"sp\"\nbalance = \"uniform\"\nimages = {:?}\nkeypoints = {:?}\n\
         height = 48\nwidth = 64\neval_images = {:?}\neval_pairs = 2\n[joint.descriptor]\nlambda_d = 1.0\n",
        img, kp, img
    );
    let _ = sem;
    let recipe = ssp_train::recipe::Recipe::parse(&text, Path::new("t.toml")).unwrap();
    let out = dir.path().join("eval-run");
    let opts = ssp_train::runner::RunOptions {
        out: out.clone(),
        quiet: true,
        ..Default::default()
    };
    ssp_train::joint::train(&recipe, "h", &opts).unwrap();
    let (cols, rows) = ssp_train::log::read_csv(&out.join("log.csv")).unwrap();
    let c = cols.iter().position(|n| n == "eval_rep").unwrap();
    assert_eq!(
        cols[c..c + 5],
        ["eval_rep", "eval_h3", "eval_mAP", "eval_kps", "eval_cell"]
    );
    assert_eq!(rows.len(), 4);
    assert!(
        rows[0][c].is_nan() && rows[2][c].is_nan(),
        "evaluation at steps 2 and 4 only"
    );
    for r in [&rows[1], &rows[3]] {
        assert!((0.0..=1.0).contains(&r[c]) && r[c + 3] > 0.0, "{r:?}");
        assert!((0.0..=1.0).contains(&r[c + 4]), "{r:?}");
    }
    assert!(out.join("eval_h3.png").exists() && out.join("w_desc.png").exists());
}

#[test]
fn sigkill_during_checkpoint_loses_at_most_k_steps_and_never_corrupts() {
    let exe = env!("CARGO_BIN_EXE_ssp-train-probe");
    let dir = tempfile::tempdir().unwrap();
    let k = 3u64;
    let recipe = dir.path().join("r.toml");
    std::fs::write(
        &recipe,
        format!(
            "stage = \"magicpoint\"\n[run]\nseed = 2\nsteps = 12\nbatch_size = 2\ncheckpoint_every = {k}\nlog_every = 1\neval_every = 0\neval_batches = 1\n\
             [shapes]\nheight = 32\nwidth = 32\n"
        ),
    )
    .unwrap();
    let out = dir.path().join("out");
    let ckpt = out.join("checkpoint.safetensors");
    let tmp = out.join("checkpoint.safetensors.tmp");
    let mut child = Command::new(exe)
        .args(["train", recipe.to_str().unwrap(), out.to_str().unwrap()])
        .env(ssp_train::checkpoint::PAUSE_ENV, "2000")
        .stdout(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // Wait for the *second* checkpoint to be half-written (the first one is complete by then).
    let t0 = Instant::now();
    loop {
        if ckpt.exists() && tmp.exists() {
            break;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "probe never reached a second checkpoint"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
    // The complete checkpoint is intact and is the last one before the kill.
    let st = ssp_train::checkpoint::load(&ckpt).unwrap().state;
    assert_eq!(st.step, k, "killed while writing step {}", 2 * k);
    assert!(tmp.exists(), "partial temp file left behind, ignored");
    // Resume: starts at the checkpoint, so at most K steps were lost.
    let o = Command::new(exe)
        .args([
            "train",
            recipe.to_str().unwrap(),
            out.to_str().unwrap(),
            "--resume",
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout} {}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        stdout.contains(&format!("start {k}")) && stdout.contains("done 12"),
        "{stdout}"
    );
    assert_eq!(ssp_train::checkpoint::load(&ckpt).unwrap().state.step, 12);
    assert!(!tmp.exists());
    // The log holds each step exactly once.
    let log = std::fs::read_to_string(out.join("log.csv")).unwrap();
    let steps: Vec<u64> = log
        .lines()
        .skip(1)
        .map(|l| l.split(',').next().unwrap().parse().unwrap())
        .collect();
    assert_eq!(steps, (1..=12).collect::<Vec<_>>());
}

#[test]
fn export_labels_is_resumable_and_skips_corrupt_images() {
    let _seeded = seeded();
    let dir = tempfile::tempdir().unwrap();
    // A (1-step) MagicPoint to run the adaptation with.
    let mp = "stage = \"magicpoint\"\n[run]\nsteps = 1\nbatch_size = 1\neval_every = 0\neval_batches = 1\nthreads = 1\n[shapes]\nheight = 32\nwidth = 32\n";
    let recipe = ssp_train::recipe::Recipe::parse(mp, Path::new("mp.toml")).unwrap();
    let out = dir.path().join("mp");
    let opts = ssp_train::runner::RunOptions {
        out: out.clone(),
        quiet: true,
        ..Default::default()
    };
    let s = ssp_train::magicpoint::train(&recipe, "h", &opts).unwrap();
    let weights = s.weights.unwrap();
    let imgs = dir.path().join("imgs");
    std::fs::create_dir_all(&imgs).unwrap();
    for i in 0..2u32 {
        image::GrayImage::from_fn(40, 30, |x, y| {
            image::Luma([((x * 7 + y * 3 * (i + 1)) % 256) as u8])
        })
        .save(imgs.join(format!("{i}.png")))
        .unwrap();
    }
    std::fs::write(imgs.join("broken.jpg"), b"\xff\xd8 truncated").unwrap();
    let labels = dir.path().join("labels");
    let text = format!(
        "stage = \"export-labels\"\n[run]\nthreads = 1\n[export]\nweights = {weights:?}\nimages = {imgs:?}\nout = {labels:?}\n\
         n_homographies = 3\nchunk = 2\nheight = 32\nwidth = 32\nthreshold = 0.0\n"
    );
    let r = ssp_train::recipe::Recipe::parse(&text, Path::new("ex.toml")).unwrap();
    let quiet = ssp_train::runner::RunOptions {
        quiet: true,
        ..Default::default()
    };
    let s = ssp_train::export::export(&r, &quiet).unwrap();
    assert_eq!((s.labelled, s.existing, s.skipped), (2, 0, 1));
    let k = ssp_train::dataset::read_keypoints(&labels.join("0.txt")).unwrap();
    // Threshold 0 keeps an NMS-thinned grid: points at least NMS radius + 1 apart, inside the border.
    assert!(!k.is_empty());
    assert!(k
        .iter()
        .all(|&(x, y)| (4.0..28.0).contains(&x) && (4.0..28.0).contains(&y)));
    let again = ssp_train::export::export(&r, &quiet).unwrap();
    assert_eq!((again.labelled, again.existing, again.skipped), (0, 2, 1));
}
