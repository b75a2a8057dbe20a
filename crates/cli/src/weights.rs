//! `ssp weights import|info`: convert network weights to the project's safetensors format (with
//! metadata: architecture, classes, training recipe hash) and describe a weights file.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use ssp_features::weights::{self, Arch, WeightMeta, DEFAULT_NUM_CLASSES};

/// Input formats of `ssp weights import`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FromFormat {
    /// GGUF v3 (Magic Leap's SuperPoint v1 as shipped in the shared data).
    Gguf,
    /// safetensors (re-checked, metadata rewritten).
    Safetensors,
    /// A PyTorch `torch.save(model.state_dict())` file (zip archive).
    PthStateDict,
}

/// `ssp weights` subcommands.
#[derive(Debug, Subcommand)]
pub enum WeightsCommand {
    /// Import weights into a checked safetensors file with metadata.
    Import(ImportArgs),
    /// Describe a weights file (metadata, tensors, parameter count).
    Info(InfoArgs),
    /// Calibrate the int8 activation scales of a SuperPoint network on a folder of images.
    Calibrate(CalibrateArgs),
    /// Record in a scales file how int8 compared with bf16 in SLAM (an experiment's
    /// table2.json, e.g. configs/experiments/int8-validation.toml); `ssp run` takes int8, and
    /// `--precision auto` picks it, only with scales whose record passes.
    Int8Accept(Int8AcceptArgs),
    /// Carry sp-v1's weights into `sp` or `ssp` (BatchNorms calibrated to the identity on a
    /// folder of images): the starting point of a fine-tuning run (`[joint] init`). The output
    /// is a derivative of Magic Leap's weights: non-commercial research use under their
    /// licence, not for distribution.
    FromV1(FromV1Args),
}

/// Arguments of `ssp weights from-v1`.
#[derive(Debug, Args)]
pub struct FromV1Args {
    /// Target architecture: sp or ssp.
    #[arg(long)]
    pub arch: String,
    /// sp-v1 weights (GGUF or safetensors; default
    /// ../shared/data/weights/superpoint_v1/superpoint.gguf).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Folder of calibration images (searched recursively, sorted by path).
    #[arg(long)]
    pub images: PathBuf,
    /// At most this many calibration images (one batch), evenly spaced over the sorted listing.
    #[arg(long, default_value_t = 64)]
    pub max_images: usize,
    /// Width the calibration images are resized to (use the training size).
    #[arg(long, default_value_t = 160)]
    pub width: u32,
    /// Height the calibration images are resized to.
    #[arg(long, default_value_t = 120)]
    pub height: u32,
    /// Number of semantic classes (ssp; default 11, CamVid).
    #[arg(long)]
    pub classes: Option<usize>,
    /// Class names, comma-separated.
    #[arg(long, value_delimiter = ',')]
    pub class_names: Vec<String>,
    /// Seed of the semantic head's initialisation.
    #[arg(long, default_value_t = 0)]
    pub seed: i64,
    /// Output safetensors file.
    #[arg(long)]
    pub out: PathBuf,
}

/// Arguments of `ssp weights calibrate`.
#[derive(Debug, Args)]
pub struct CalibrateArgs {
    /// Architecture: sp-v1, sp, ssp.
    #[arg(long)]
    pub arch: String,
    /// Weights file (default for sp-v1: ../shared/data/weights/superpoint_v1/superpoint.gguf).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Folder of calibration images (searched recursively; PNG, JPEG, PNM; sorted by path).
    #[arg(long)]
    pub images: PathBuf,
    /// Output scales file (JSON).
    #[arg(long)]
    pub out: PathBuf,
    /// Percentile of the post-ReLU outputs that maps to 255.
    #[arg(long, default_value_t = ssp_features::int8::DEFAULT_PERCENTILE)]
    pub percentile: f64,
    /// Width the images are resized to (the extractor's benchmark size).
    #[arg(long, default_value_t = 640)]
    pub width: u32,
    /// Height the images are resized to.
    #[arg(long, default_value_t = 480)]
    pub height: u32,
    /// libtorch intra-op threads.
    #[arg(long)]
    pub threads: Option<usize>,
}

/// Arguments of `ssp weights int8-accept`.
#[derive(Debug, Args)]
pub struct Int8AcceptArgs {
    /// The scales file to record the validation in (rewritten in place).
    #[arg(long)]
    pub scales: PathBuf,
    /// The experiment's table2.json (its folder is also accepted).
    #[arg(long)]
    pub table: PathBuf,
    /// The experiment's extractor name of the bf16 runs.
    #[arg(long, default_value = "bf16")]
    pub bf16: String,
    /// The experiment's extractor name of the int8 runs.
    #[arg(long, default_value = "int8")]
    pub int8: String,
    /// How the table was made (recorded; default: the table's recipe).
    #[arg(long)]
    pub command: Option<String>,
}

/// Arguments of `ssp weights import`.
#[derive(Debug, Args)]
pub struct ImportArgs {
    /// Input format.
    #[arg(long = "from", value_enum)]
    pub from: FromFormat,
    /// Input file.
    pub input: PathBuf,
    /// Architecture: sp-v1, sp, ssp.
    #[arg(long)]
    pub arch: String,
    /// Output safetensors file.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of semantic classes (ssp; default 11, CamVid).
    #[arg(long)]
    pub classes: Option<usize>,
    /// Class names, comma-separated.
    #[arg(long, value_delimiter = ',')]
    pub class_names: Vec<String>,
    /// Hash of the training recipe that produced the weights.
    #[arg(long)]
    pub recipe_hash: Option<String>,
}

/// Arguments of `ssp weights info`.
#[derive(Debug, Args)]
pub struct InfoArgs {
    /// A safetensors or GGUF file.
    pub file: PathBuf,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `ssp weights`.
pub fn run(cmd: WeightsCommand) -> Result<()> {
    match cmd {
        WeightsCommand::Import(a) => import(a),
        WeightsCommand::Info(a) => info(a),
        WeightsCommand::Calibrate(a) => calibrate(a),
        WeightsCommand::Int8Accept(a) => int8_accept(a),
        WeightsCommand::FromV1(a) => from_v1(a),
    }
}

/// The classes of `ssp` from `--classes` / `--class-names` (0 for the other architectures).
fn class_count(arch: Arch, classes: Option<usize>, names: &[String]) -> Result<usize> {
    let n = match (arch, classes) {
        (Arch::Ssp, Some(c)) => c,
        (Arch::Ssp, None) if !names.is_empty() => names.len(),
        (Arch::Ssp, None) => DEFAULT_NUM_CLASSES,
        (_, Some(c)) if c > 0 => bail!("--classes is only for --arch ssp"),
        _ => 0,
    };
    if !names.is_empty() && names.len() != n {
        bail!(
            "--class-names lists {} names but there are {n} classes",
            names.len()
        );
    }
    Ok(n)
}

/// At most `max` images under `dir` (evenly spaced over the sorted listing), resized to `width x height`, grey.
fn load_resized(
    dir: &Path,
    max: usize,
    width: u32,
    height: u32,
) -> Result<Vec<(String, ssp_features::GrayImage)>> {
    let files = image_files(dir)?;
    if files.is_empty() {
        bail!("{}: no images (png, jpg, pnm) found", dir.display());
    }
    // Evenly spaced over the sorted listing when there are more than `max`.
    let n = files.len().min(max);
    let mut images = Vec::with_capacity(n);
    for f in (0..n).map(|k| &files[k * files.len() / n]) {
        let img = image::open(f).with_context(|| format!("cannot read image {}", f.display()))?;
        let img = img.resize_exact(width, height, image::imageops::FilterType::Triangle);
        let rgb = img.to_rgb8();
        let g = ssp_features::GrayImage::from_rgb8(width as usize, height as usize, rgb.as_raw())?;
        let name = f.strip_prefix(dir).unwrap_or(f).display().to_string();
        images.push((name, g));
    }
    Ok(images)
}

fn from_v1(a: FromV1Args) -> Result<()> {
    let arch = Arch::parse(&a.arch)?;
    if arch == Arch::SpV1 {
        bail!("--arch must be sp or ssp (the target of sp-v1's weights)");
    }
    if a.max_images == 0 {
        bail!("--max-images must be at least 1");
    }
    let num_classes = class_count(arch, a.classes, &a.class_names)?;
    let path = a
        .weights
        .clone()
        .unwrap_or_else(ssp_app::extractor::default_sp_v1_weights);
    let v1 = weights::read_weights(&path, Some(Arch::SpV1))
        .with_context(|| format!("cannot load sp-v1 weights from {}", path.display()))?;
    let images = load_resized(&a.images, a.max_images, a.width, a.height)?;
    let grey: Vec<_> = images.into_iter().map(|(_, g)| g).collect();
    let w = ssp_features::transplant::sp_from_v1(
        &v1,
        arch,
        num_classes,
        a.class_names.clone(),
        &grey,
        a.seed,
    )?;
    weights::write_safetensors(&a.out, &w)
        .with_context(|| format!("cannot write {}", a.out.display()))?;
    println!(
        "wrote {} ({} from sp-v1 {}, BatchNorms calibrated on {} images of {}x{} from {}); \
         a derivative of Magic Leap's weights: their licence applies (non-commercial research, \
         no distribution)",
        a.out.display(),
        arch.name(),
        path.display(),
        grey.len(),
        a.width,
        a.height,
        a.images.display()
    );
    Ok(())
}

fn import(a: ImportArgs) -> Result<()> {
    let arch = Arch::parse(&a.arch)?;
    let num_classes = class_count(arch, a.classes, &a.class_names)?;
    let ctx = || format!("cannot import {}", a.input.display());
    let mut w = match a.from {
        FromFormat::Gguf => {
            if arch != Arch::SpV1 {
                bail!(
                    "GGUF import holds Magic Leap's sp-v1 only, not {}",
                    arch.name()
                );
            }
            weights::import_gguf(&a.input).with_context(ctx)?
        }
        FromFormat::Safetensors => {
            weights::read_safetensors(&a.input, Some(arch)).with_context(ctx)?
        }
        FromFormat::PthStateDict => {
            ssp_features::pth::import_state_dict(&a.input, arch, num_classes).with_context(ctx)?
        }
    };
    if w.meta.arch == Arch::Ssp && w.meta.num_classes != num_classes {
        bail!(
            "{} has {} classes but --classes says {num_classes}",
            a.input.display(),
            w.meta.num_classes
        );
    }
    w.meta = WeightMeta {
        arch,
        num_classes,
        class_names: if a.class_names.is_empty() {
            w.meta.class_names
        } else {
            a.class_names
        },
        recipe_hash: a.recipe_hash.or(w.meta.recipe_hash),
        source: if w.meta.source.is_empty() {
            format!("import of {}", a.input.display())
        } else {
            w.meta.source
        },
    };
    weights::write_safetensors(&a.out, &w)
        .with_context(|| format!("cannot write {}", a.out.display()))?;
    println!(
        "wrote {} ({}, {} tensors, {} parameters)",
        a.out.display(),
        arch.name(),
        w.tensors.len(),
        w.num_values()
    );
    Ok(())
}

/// Image files under `dir` (recursive), sorted by path.
fn image_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let entries =
            std::fs::read_dir(&d).with_context(|| format!("cannot read folder {}", d.display()))?;
        for e in entries {
            let p = e
                .with_context(|| format!("cannot read folder {}", d.display()))?
                .path();
            if p.is_dir() {
                stack.push(p);
            } else if p
                .extension()
                .and_then(|x| x.to_str())
                .map(|x| x.to_ascii_lowercase())
                .is_some_and(|x| ["png", "jpg", "jpeg", "pgm", "ppm", "pnm"].contains(&x.as_str()))
            {
                out.push(p);
            }
        }
    }
    out.sort();
    Ok(out)
}

/// Records the SLAM validation of an experiment's table in a scales file; fails (after
/// writing the record) when int8 does not pass, naming the sequences.
pub fn int8_accept(a: Int8AcceptArgs) -> Result<()> {
    let table = if a.table.is_dir() {
        a.table.join("table2.json")
    } else {
        a.table.clone()
    };
    let text = std::fs::read_to_string(&a.scales)
        .with_context(|| format!("cannot read {}", a.scales.display()))?;
    let mut scales: ssp_features::int8::Int8Scales = serde_json::from_str(&text)
        .with_context(|| format!("{}: not an int8 scales file", a.scales.display()))?;
    scales.check(&a.scales, Arch::parse(&scales.arch)?)?;
    let command = a.command.clone().unwrap_or_else(|| {
        format!(
            "ssp experiment {}",
            table.with_file_name("recipe.toml").display()
        )
    });
    let v = ssp_app::experiment::int8_validation_from_table(&table, &a.bf16, &a.int8, &command)?;
    println!("| sequence | bf16 ATE m (runs) | int8 ATE m (runs) | int8 / bf16 | frames lost bf16 / int8 |");
    println!("|---|---|---|---|---|");
    let fmt = |v: &[f64]| {
        v.iter()
            .map(|x| format!("{x:.3}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    for s in &v.sequences {
        println!(
            "| {} | {} | {} | {:.2} | {} / {} |",
            s.name,
            fmt(&s.bf16_ate_m),
            fmt(&s.int8_ate_m),
            s.ratio(),
            s.bf16_frames_lost,
            s.int8_frames_lost
        );
    }
    let verdict = v.verdict();
    scales.slam_validation = Some(v);
    let text = serde_json::to_string_pretty(&scales)? + "\n";
    ssp_app::run::write_atomic(&a.scales, &text)?;
    match verdict {
        Ok(()) => {
            println!(
                "{}: int8 validated for SLAM (within {}x of bf16 on every sequence)",
                a.scales.display(),
                ssp_features::int8::INT8_MAX_ATE_RATIO
            );
            Ok(())
        }
        Err(why) => bail!(
            "{}: the record is written, but int8 stays refused in SLAM: {why}",
            a.scales.display()
        ),
    }
}

/// Calibrates int8 scales and writes them to `a.out`.
pub fn calibrate(a: CalibrateArgs) -> Result<()> {
    let arch = Arch::parse(&a.arch)?;
    let path = match (&a.weights, arch) {
        (Some(p), _) => p.clone(),
        (None, Arch::SpV1) => ssp_app::extractor::default_sp_v1_weights(),
        (None, a) => bail!("--arch {} needs --weights FILE.safetensors", a.name()),
    };
    if let Some(t) = a.threads {
        tch::set_num_threads(t.max(1) as i32);
    }
    let w = weights::read_weights(&path, Some(arch)).with_context(|| {
        format!(
            "cannot load {} weights from {}",
            arch.name(),
            path.display()
        )
    })?;
    let images = load_resized(&a.images, usize::MAX, a.width, a.height)?;
    let s = ssp_features::int8::calibrate(&w, &images, a.percentile)?;
    let text = serde_json::to_string_pretty(&s)? + "\n";
    ssp_app::run::write_atomic(&a.out, &text)?;
    println!(
        "{}: int8 scales of {} from {} images ({}x{}), percentile {}",
        a.out.display(),
        arch.name(),
        images.len(),
        a.width,
        a.height,
        a.percentile
    );
    for l in &s.layers {
        println!(
            "  {:<12} scale {:.6} (max {:.3})",
            l.name, l.out_scale, l.max
        );
    }
    Ok(())
}

fn info(a: InfoArgs) -> Result<()> {
    let ctx = || format!("cannot read weights {}", a.file.display());
    let w = weights::read_weights(&a.file, None).with_context(ctx)?;
    let meta_map = match weights::WeightFormat::of(&a.file) {
        weights::WeightFormat::Gguf => Default::default(),
        weights::WeightFormat::Safetensors => {
            weights::read_safetensors_metadata(&a.file).with_context(ctx)?
        }
    };
    if a.json {
        let tensors: Vec<_> = w
            .tensors
            .iter()
            .map(|t| serde_json::json!({"name": t.name, "shape": t.shape}))
            .collect();
        let v = serde_json::json!({
            "file": a.file.display().to_string(),
            "arch": w.meta.arch.name(),
            "num_classes": w.meta.num_classes,
            "class_names": w.meta.class_names,
            "recipe_hash": w.meta.recipe_hash,
            "source": w.meta.source,
            "parameters": w.num_values(),
            "metadata": meta_map,
            "tensors": tensors,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!("file:        {}", a.file.display());
    println!("arch:        {}", w.meta.arch.name());
    println!(
        "classes:     {} {:?}",
        w.meta.num_classes, w.meta.class_names
    );
    println!(
        "recipe hash: {}",
        w.meta.recipe_hash.as_deref().unwrap_or("none")
    );
    println!("source:      {}", w.meta.source);
    println!("tensors:     {}", w.tensors.len());
    println!("parameters:  {}", w.num_values());
    for t in &w.tensors {
        println!("  {:<28} {:?}", t.name, t.shape);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    /// `ssp weights calibrate` on two small images (one in a sub-folder, one not an image
    /// file next to them): the same file twice, loadable as sp-v1 scales.
    #[test]
    fn int8_accept_writes_the_record_and_fails_when_int8_does_not_pass() {
        let shipped =
            ssp_testdata::repo_root().join("models/ssp-uncertainty-240x320/int8.scales.json");
        let dir = tempfile::tempdir().unwrap();
        let scales = dir.path().join("s.json");
        std::fs::copy(&shipped, &scales).unwrap();
        let table = dir.path().join("table2.json");
        let write_table = |int8: [f64; 2]| {
            let t = serde_json::json!({"sequences": {"seq": {"ape": {
                "bf16": {"runs": [0.1, 0.2]}, "int8": {"runs": int8}}}}});
            std::fs::write(&table, t.to_string()).unwrap();
        };
        let args = || Int8AcceptArgs {
            scales: scales.clone(),
            table: dir.path().to_path_buf(),
            bf16: "bf16".into(),
            int8: "int8".into(),
            command: Some("test".into()),
        };
        // Mean 0.2 against 0.15: 1.33x, refused, and the record says so.
        write_table([0.2, 0.2]);
        let e = format!("{:#}", run(WeightsCommand::Int8Accept(args())).unwrap_err());
        assert!(e.contains("stays refused") && e.contains("1.33x"), "{e}");
        let s = ssp_features::int8::Int8Scales::load(&scales, Arch::Ssp).unwrap();
        assert!(s.slam_ready().unwrap_err().contains("seq"));
        // Mean 0.16: 1.07x, accepted.
        write_table([0.16, 0.16]);
        run(WeightsCommand::Int8Accept(args())).unwrap();
        let s = ssp_features::int8::Int8Scales::load(&scales, Arch::Ssp).unwrap();
        assert!(s.slam_ready().is_ok());
        assert_eq!(s.slam_validation.unwrap().command, "test");
    }

    #[test]
    fn calibrate_writes_the_same_scales_twice() {
        let Some(gguf) = ssp_testdata::shared("weights/superpoint_v1/superpoint.gguf") else {
            return;
        };
        let Some(dog) = ssp_testdata::shared("weights/superpoint_v1/dog_color.jpg") else {
            return;
        };
        let dir = tempfile::tempdir().unwrap();
        let imgs = dir.path().join("imgs");
        std::fs::create_dir_all(imgs.join("sub")).unwrap();
        std::fs::copy(&dog, imgs.join("sub/dog.jpg")).unwrap();
        let mut g = image::GrayImage::new(96, 64);
        for (x, y, p) in g.enumerate_pixels_mut() {
            *p = image::Luma([((x * 7 + y * 13) % 256) as u8]);
        }
        g.save(imgs.join("ramp.png")).unwrap();
        std::fs::write(imgs.join("notes.txt"), "not an image").unwrap();
        let args = |out: &Path| CalibrateArgs {
            arch: "sp-v1".into(),
            weights: Some(gguf.clone()),
            images: imgs.clone(),
            out: out.to_path_buf(),
            percentile: ssp_features::int8::DEFAULT_PERCENTILE,
            width: 160,
            height: 120,
            threads: Some(2),
        };
        let (a, b) = (dir.path().join("a.json"), dir.path().join("b.json"));
        run(WeightsCommand::Calibrate(args(&a))).unwrap();
        run(WeightsCommand::Calibrate(args(&b))).unwrap();
        let (ta, tb) = (
            std::fs::read_to_string(&a).unwrap(),
            std::fs::read_to_string(&b).unwrap(),
        );
        assert_eq!(ta, tb);
        let s = ssp_features::int8::Int8Scales::load(&a, Arch::SpV1).unwrap();
        assert_eq!(
            s.images,
            vec!["ramp.png".to_string(), "sub/dog.jpg".to_string()]
        );
        assert_eq!(s.size, [160, 120]);
        // No images, and an architecture without default weights, are refused.
        let mut bad = args(&a);
        bad.images = imgs.join("sub/none");
        assert!(calibrate(bad).is_err());
        let mut bad = args(&a);
        bad.arch = "sp".into();
        bad.weights = None;
        let e = format!("{:#}", calibrate(bad).unwrap_err());
        assert!(e.contains("--weights"), "{e}");
    }

    #[test]
    fn import_gguf_then_info_and_errors() {
        let Some(gguf) = ssp_testdata::shared("weights/superpoint_v1/superpoint.gguf") else {
            return;
        };
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("sp.safetensors");
        run(WeightsCommand::Import(ImportArgs {
            from: FromFormat::Gguf,
            input: gguf.clone(),
            arch: "sp-v1".into(),
            out: out.clone(),
            classes: None,
            class_names: Vec::new(),
            recipe_hash: Some("abc123".into()),
        }))
        .unwrap();
        let meta = weights::read_safetensors_metadata(&out).unwrap();
        assert_eq!(meta["arch"], "sp-v1");
        assert_eq!(meta["recipe_hash"], "abc123");
        run(WeightsCommand::Info(InfoArgs {
            file: out.clone(),
            json: true,
        }))
        .unwrap();
        // Another architecture, and GGUF for a non-sp-v1 architecture: errors.
        let e = run(WeightsCommand::Import(ImportArgs {
            from: FromFormat::Safetensors,
            input: out.clone(),
            arch: "ssp".into(),
            out: dir.path().join("x.safetensors"),
            classes: None,
            class_names: Vec::new(),
            recipe_hash: None,
        }))
        .unwrap_err();
        assert!(format!("{e:#}").contains("not ssp"), "{e:#}");
        let e = run(WeightsCommand::Import(ImportArgs {
            from: FromFormat::Gguf,
            input: gguf,
            arch: "sp".into(),
            out: dir.path().join("y.safetensors"),
            classes: None,
            class_names: Vec::new(),
            recipe_hash: None,
        }))
        .unwrap_err();
        assert!(format!("{e:#}").contains("sp-v1"), "{e:#}");
    }
}
