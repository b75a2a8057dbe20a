//! `ssp hpatches`: HPatches-style evaluation of extractors (`eval`, `table`) and the synthetic
//! HPatches-format generator (`synth`).
//!
//! * `ssp hpatches eval --root DIR --arch ARCH [--weights FILE] [--protocol paper|gt]
//!   [--subpixel on|off] [--repo-grey] [--resize 240x320|none] [--top-k N] [--split i|v|all]
//!   [--json] [--per-sequence]` prints the Markdown row `ε=1, ε=3, ε=5, Rep., MLE, NN mAP, M.S.`
//!   (and the time per pair); `--json` prints `{"pairs", "h_eps1", "h_eps3", "h_eps5",
//!   "h_eps10", "h_eps20", "h_eps50", "repeatability", "mle", "nn_map", "matching_score", ...}`.
//! * `ssp hpatches table --root DIR --arch orb,sift,sp-v1,...` prints the paper's Table I layout
//!   with one row per extractor.
//! * `ssp hpatches synth --photos DIR --out DIR --seed S` writes `v_<photo>` and `i_<photo>`.
//!
//! Learned extractors run as the paper's evaluation configures them: threshold 0.015, NMS 4,
//! border 4, descriptors sampled at the integer detections (`--sampling auto`: Magic Leap's
//! bilinear `align_corners=True` convention for sp-v1, the SSp paper's cell-centred bicubic for
//! sp/ssp, the convention they are trained with), then optional soft-argmax sub-pixel
//! refinement of the positions (on by default). ORB (ORB-SLAM2 KITTI settings) and SIFT (OpenCV defaults) run unchanged.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use ssp_datasets::hpatches::{self, Split};
use ssp_eval::hpatches::cv::Prepared;
use ssp_eval::hpatches::pipeline::{self, ImageFeatures};
use ssp_eval::hpatches::subpixel::soft_argmax_refine;
use ssp_eval::hpatches::{DescriptorRows, EvalConfig, Protocol, Report, Resize, Summary};
use ssp_features::baselines::{OrbExtractor, SiftExtractor};
use ssp_features::postprocess::{self, PostConfig, Sampling, CELL};
use ssp_features::precision::{select_precision, CpuFeatures, Int8Readiness, PrecisionChoice};
use ssp_features::superpoint::{DeviceChoice, SuperPointExtractor, SuperPointOptions};
use ssp_features::{Arch, Descriptors, Extractor, Features, GrayImage};

use crate::extract::ArchArg;

/// Detection threshold of the paper's evaluation (pytorch-superpoint `detection_threshold`).
const EVAL_THRESHOLD: f32 = 0.015;
/// NMS radius of the paper's evaluation.
const EVAL_NMS: usize = 4;
/// Border removal of the paper's evaluation.
const EVAL_BORDER: usize = 4;

/// `ssp hpatches ...`.
#[derive(Debug, Subcommand)]
pub enum HpatchesCommand {
    /// Evaluate one extractor: homography estimation, repeatability, MLE, NN mAP, matching score.
    Eval(EvalArgs),
    /// The paper's Table I for several extractors side by side.
    Table(TableArgs),
    /// Write HPatches-format synthetic sequences (v_* and i_*) from photographs.
    Synth(SynthArgs),
}

/// On / off switch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum OnOff {
    /// Enabled.
    On,
    /// Disabled.
    Off,
}

/// `--sampling` of the HPatches commands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SamplingArg {
    /// Bilinear for sp-v1, bicubic for sp/ssp.
    Auto,
    /// Magic Leap's bilinear, `align_corners=True`.
    Bilinear,
    /// Cell-centred bicubic (the SSp paper).
    Bicubic,
}

/// Options shared by `eval` and `table`.
#[derive(Debug, Clone, Args)]
pub struct CommonArgs {
    /// A root of i_*/v_* sequence folders, or one sequence folder (1.ppm..6.ppm, H_1_2..H_1_6).
    #[arg(long)]
    pub root: PathBuf,
    /// paper: RANSAC inliers decide correct matches (pytorch-superpoint); gt: the ground-truth
    /// homography within 3 px.
    #[arg(long, default_value = "paper")]
    pub protocol: String,
    /// Soft-argmax sub-pixel refinement of learned keypoints (the paper's config: on).
    #[arg(long, value_enum, default_value = "on")]
    pub subpixel: OnOff,
    /// Descriptor sampling of learned extractors: `auto` is Magic Leap's bilinear
    /// (`align_corners=True`) for sp-v1 and the cell-centred bicubic of the SSp paper for sp/ssp
    /// (the convention `ssp train joint` trains with: cell `j` belongs to pixel `8 j + 3.5`).
    #[arg(long, value_enum, default_value = "auto")]
    pub sampling: SamplingArg,
    /// Grey as the reference code computes it from BGR data (0.299 B + 0.587 G + 0.114 R).
    #[arg(long)]
    pub repo_grey: bool,
    /// Reproduce the reference's (y, x) mix-up in the matching-score denominator.
    #[arg(long)]
    pub repo_ms_denominator: bool,
    /// HEIGHTxWIDTH of the evaluation images, or none for native resolution.
    #[arg(long, default_value = "240x320")]
    pub resize: String,
    /// Keep at most N keypoints per image at detection (default: all).
    #[arg(long)]
    pub top_k: Option<usize>,
    /// Sequences: i (illumination), v (viewpoint) or all.
    #[arg(long, default_value = "all")]
    pub split: String,
    /// Device of the learned extractors: cpu, cuda, cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Network precision: auto (bf16 on a CPU with AMX/AVX-512 BF16, else f32; f16 on CUDA),
    /// f32, bf16, f16 (CUDA).
    #[arg(long, default_value = "auto")]
    pub precision: String,
    /// libtorch intra-op threads.
    #[arg(long)]
    pub threads: Option<usize>,
}

impl CommonArgs {
    fn config(&self) -> Result<EvalConfig> {
        Ok(EvalConfig {
            protocol: Protocol::parse(&self.protocol)?,
            resize: Resize::parse(&self.resize)?,
            repo_grey: self.repo_grey,
            repo_ms_denominator: self.repo_ms_denominator,
            ..EvalConfig::default()
        })
    }

    fn sequences(&self) -> Result<Vec<hpatches::Sequence>> {
        let split = Split::parse(&self.split)?;
        let seqs = hpatches::read_root(&self.root, split)?;
        if seqs.is_empty() {
            bail!(
                "{}: no sequence of split `{}` to evaluate",
                self.root.display(),
                self.split
            );
        }
        Ok(seqs)
    }
}

/// Arguments of `ssp hpatches eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    #[command(flatten)]
    pub common: CommonArgs,
    /// Extractor.
    #[arg(long, value_enum)]
    pub arch: ArchArg,
    /// Weights (sp-v1 defaults to ../shared/data/weights/superpoint_v1/superpoint.gguf).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Print JSON instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Also one row (or JSON entry) per sequence.
    #[arg(long)]
    pub per_sequence: bool,
}

/// Arguments of `ssp hpatches table`.
#[derive(Debug, Args)]
pub struct TableArgs {
    #[command(flatten)]
    pub common: CommonArgs,
    /// Comma-separated extractors (orb, sift, sp-v1, sp, ssp).
    #[arg(long, value_delimiter = ',', value_enum, required = true)]
    pub arch: Vec<ArchArg>,
    /// Weights of sp / ssp (and optionally sp-v1), as ARCH=FILE; repeat for several.
    #[arg(long)]
    pub weights: Vec<String>,
    /// Print JSON (one summary per extractor) instead of the table.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `ssp hpatches synth`.
#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Folder of photographs (searched recursively).
    #[arg(long)]
    pub photos: PathBuf,
    /// Output root (v_<name> and i_<name> folders are written into it).
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of every random choice.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

fn arch_name(a: ArchArg) -> &'static str {
    ssp_app::ExtractorArch::from(a).name()
}

type ExtractFn = Box<dyn FnMut(&Prepared) -> std::result::Result<ImageFeatures, String>>;

fn plain(f: Features, top_k: Option<usize>) -> ImageFeatures {
    let n = top_k.map_or(f.keypoints.len(), |k| k.min(f.keypoints.len()));
    let keypoints = f.keypoints[..n]
        .iter()
        .map(|k| [f64::from(k.x), f64::from(k.y), f64::from(k.score)])
        .collect();
    let descriptors = match f.descriptors {
        Descriptors::Float { dim, mut data } => {
            data.truncate(n * dim);
            DescriptorRows::Float { dim, data }
        }
        Descriptors::Binary { bytes, mut data } => {
            data.truncate(n * bytes);
            DescriptorRows::Binary { bytes, data }
        }
    };
    ImageFeatures {
        width: f.width,
        height: f.height,
        keypoints,
        descriptors,
    }
}

fn grey(p: &Prepared) -> std::result::Result<GrayImage, String> {
    GrayImage::from_u8(p.width, p.height, &p.grey).map_err(|e| e.to_string())
}

fn build_extractor(
    arch: ArchArg,
    weights: Option<PathBuf>,
    common: &CommonArgs,
) -> Result<ExtractFn> {
    let top_k = common.top_k;
    let sp_arch = match arch {
        ArchArg::Orb => {
            let mut e = OrbExtractor::orb_slam2_kitti()?;
            return Ok(Box::new(move |p| {
                let f = e.extract(&grey(p)?).map_err(|e| e.to_string())?;
                Ok(plain(f, top_k))
            }));
        }
        ArchArg::Sift => {
            let mut e = SiftExtractor::new()?;
            return Ok(Box::new(move |p| {
                let f = e.extract(&grey(p)?).map_err(|e| e.to_string())?;
                Ok(plain(f, top_k))
            }));
        }
        ArchArg::SpV1 => Arch::SpV1,
        ArchArg::Sp => Arch::Sp,
        ArchArg::Ssp => Arch::Ssp,
    };
    let path = match (weights, sp_arch) {
        (Some(p), _) => p,
        (None, Arch::SpV1) => ssp_app::extractor::default_sp_v1_weights(),
        (None, a) => bail!("--arch {} needs weights (--weights FILE)", a.name()),
    };
    let options = SuperPointOptions {
        device: DeviceChoice::parse(&common.device)?,
        precision: select_precision(
            PrecisionChoice::parse(&common.precision)?,
            DeviceChoice::parse(&common.device)?,
            CpuFeatures::detect(),
            // HPatches evaluates the float network: this command has no int8 executor, so
            // `auto` never resolves to int8 here (docs/RESULTS.md, "HPatches").
            &Int8Readiness::NotValidated,
        )
        .precision,
        threads: common.threads,
        post: PostConfig {
            threshold: EVAL_THRESHOLD,
            nms_radius: EVAL_NMS,
            border: EVAL_BORDER,
            top_k,
            // Descriptors at the integer detections; positions refined below.
            subpixel: false,
            sampling: match (common.sampling, sp_arch) {
                (SamplingArg::Bilinear, _) | (SamplingArg::Auto, Arch::SpV1) => Sampling::Bilinear,
                (SamplingArg::Bicubic, _) | (SamplingArg::Auto, _) => Sampling::Bicubic,
            },
            grid: None,
        },
        semantic: false,
        label_map: true,
        ..SuperPointOptions::default()
    };
    let ext = SuperPointExtractor::from_file(&path, Some(sp_arch), options).with_context(|| {
        format!(
            "cannot load {} weights from {}",
            sp_arch.name(),
            path.display()
        )
    })?;
    let subpixel = common.subpixel == OnOff::On;
    Ok(Box::new(move |p| {
        let img = grey(p)?;
        let raw = ext.forward_raw(&img).map_err(|e| e.to_string())?;
        let (hc, wc) = (raw.maps.hc, raw.maps.wc);
        let heat = subpixel.then(|| postprocess::heatmap(&raw.maps.logits, hc, wc));
        let f = ext
            .finish(raw, p.width, p.height)
            .map_err(|e| e.to_string())?;
        let mut out = plain(f, None);
        if let Some(heat) = heat {
            soft_argmax_refine(&heat, wc * CELL, p.width, p.height, &mut out.keypoints);
        }
        Ok(out)
    }))
}

fn run_one(
    arch: ArchArg,
    weights: Option<PathBuf>,
    common: &CommonArgs,
    seqs: &[hpatches::Sequence],
) -> Result<Report> {
    let cfg = common.config()?;
    let extract = build_extractor(arch, weights, common)?;
    tracing::info!(
        "evaluating {} on {} sequences ({} pairs)",
        arch_name(arch),
        seqs.len(),
        seqs.len() * hpatches::PAIRS_PER_SEQUENCE
    );
    Ok(pipeline::evaluate(seqs, &cfg, extract)?)
}

fn fmt_opt(v: Option<f64>) -> String {
    v.map_or_else(|| "–".to_string(), |v| format!("{v:.3}"))
}

const TABLE_HEADER: &str =
    "| Extractor | ε=1 | ε=3 | ε=5 | Rep. | MLE | NN mAP | M.S. | pairs | flagged | ms/pair |\n\
|---|---|---|---|---|---|---|---|---|---|---|";

fn table_row(name: &str, s: &Summary, ms_per_pair: Option<f64>) -> String {
    format!(
        "| {name} | {:.3} | {:.3} | {:.3} | {:.3} | {} | {:.3} | {:.3} | {} | {} | {} |",
        s.h_eps1,
        s.h_eps3,
        s.h_eps5,
        s.repeatability,
        fmt_opt(s.mle),
        s.nn_map,
        s.matching_score,
        s.pairs,
        s.flagged_pairs,
        ms_per_pair.map_or_else(|| "".to_string(), |v| format!("{v:.1}")),
    )
}

fn caption(common: &CommonArgs) -> String {
    format!(
        "HPatches, protocol `{}`, root `{}`, split `{}`, resize `{}`, sub-pixel {}, grey {}",
        common.protocol,
        common.root.display(),
        common.split,
        common.resize,
        if common.subpixel == OnOff::On {
            "on"
        } else {
            "off"
        },
        if common.repo_grey {
            "BGR-as-RGB (reference)"
        } else {
            "BT.601"
        },
    )
}

fn summary_json(arch: &str, r: &Report, per_sequence: bool) -> Result<serde_json::Value> {
    let mut v = serde_json::to_value(&r.summary)?;
    if let Some(o) = v.as_object_mut() {
        o.insert("arch".into(), arch.into());
        o.insert("protocol".into(), r.config.protocol.name().into());
        o.insert("timing".into(), serde_json::to_value(r.timing)?);
        if per_sequence {
            let per: serde_json::Map<String, serde_json::Value> = r
                .per_sequence()
                .into_iter()
                .map(|(n, s)| Ok((n, serde_json::to_value(s)?)))
                .collect::<Result<_>>()?;
            o.insert("per_sequence".into(), per.into());
        }
    }
    Ok(v)
}

fn run_eval(a: EvalArgs) -> Result<()> {
    let seqs = a.common.sequences()?;
    let report = run_one(a.arch, a.weights.clone(), &a.common, &seqs)?;
    let name = arch_name(a.arch);
    if a.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&summary_json(name, &report, a.per_sequence)?)?
        );
        return Ok(());
    }
    println!("{}\n", caption(&a.common));
    println!("{TABLE_HEADER}");
    println!(
        "{}",
        table_row(name, &report.summary, Some(report.timing.wall_ms_per_pair))
    );
    if a.per_sequence {
        for (seq, s) in report.per_sequence() {
            println!("{}", table_row(&format!("{name} / {seq}"), &s, None));
        }
    }
    println!(
        "\nTime: {:.1} ms per pair (wall), extraction {:.1} ms per image, metrics {:.1} ms per pair.",
        report.timing.wall_ms_per_pair,
        report.timing.extract_ms_per_image,
        report.timing.metric_ms_per_pair
    );
    Ok(())
}

fn weights_for(arch: ArchArg, weights: &[String]) -> Result<Option<PathBuf>> {
    let name = arch_name(arch);
    for w in weights {
        match w.split_once('=') {
            Some((a, f)) if a == name => return Ok(Some(PathBuf::from(f))),
            Some(_) => {}
            None => bail!("--weights `{w}`: expected ARCH=FILE (e.g. ssp=models/ssp.safetensors)"),
        }
    }
    Ok(None)
}

fn run_table(a: TableArgs) -> Result<()> {
    let seqs = a.common.sequences()?;
    let mut rows = Vec::new();
    for &arch in &a.arch {
        let w = weights_for(arch, &a.weights)?;
        let r = run_one(arch, w, &a.common, &seqs)
            .with_context(|| format!("evaluating {}", arch_name(arch)))?;
        rows.push((arch_name(arch), r));
    }
    if a.json {
        let v: Vec<serde_json::Value> = rows
            .iter()
            .map(|(n, r)| summary_json(n, r, false))
            .collect::<Result<_>>()?;
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!("{}\n", caption(&a.common));
    println!("{TABLE_HEADER}");
    for (n, r) in &rows {
        println!(
            "{}",
            table_row(n, &r.summary, Some(r.timing.wall_ms_per_pair))
        );
    }
    Ok(())
}

fn run_synth(a: SynthArgs) -> Result<()> {
    let r = hpatches::generate_synthetic(&a.photos, &a.out, a.seed)?;
    for (p, why) in &r.skipped {
        eprintln!("skipped {}: {why}", p.display());
    }
    println!(
        "wrote {} sequences ({} pairs) to {}",
        r.sequences.len(),
        r.sequences.len() * hpatches::PAIRS_PER_SEQUENCE,
        a.out.display()
    );
    Ok(())
}

/// Runs an `ssp hpatches` command.
pub fn run(cmd: HpatchesCommand) -> Result<()> {
    match cmd {
        HpatchesCommand::Eval(a) => run_eval(a),
        HpatchesCommand::Table(a) => run_table(a),
        HpatchesCommand::Synth(a) => run_synth(a),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn common(root: &Path) -> CommonArgs {
        CommonArgs {
            root: root.to_path_buf(),
            protocol: "paper".into(),
            subpixel: OnOff::On,
            sampling: SamplingArg::Auto,
            repo_grey: false,
            repo_ms_denominator: false,
            resize: "240x320".into(),
            top_k: None,
            split: "all".into(),
            device: "cpu".into(),
            precision: "f32".into(),
            threads: None,
        }
    }

    #[test]
    fn weights_are_given_per_architecture() {
        let w = vec![
            "ssp=a.safetensors".to_string(),
            "sp=b.safetensors".to_string(),
        ];
        assert_eq!(
            weights_for(ArchArg::Sp, &w).unwrap(),
            Some(PathBuf::from("b.safetensors"))
        );
        assert_eq!(weights_for(ArchArg::SpV1, &w).unwrap(), None);
        assert!(weights_for(ArchArg::Sp, &["plain.safetensors".to_string()]).is_err());
        let e = build_extractor(ArchArg::Ssp, None, &common(Path::new(".")))
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("needs weights"), "{e}");
    }

    /// The SuperPoint paper's finding on the two real sequences: sp-v1 beats ORB on homography
    /// estimation at ε = 3 and on matching score. About 20 s in the dev profile:
    /// `cargo test -p ssp-cli hpatches -- --ignored`.
    #[test]
    #[ignore]
    fn sp_v1_beats_orb_on_the_real_sequences() {
        let Some(data) = ssp_testdata::shared("") else {
            return;
        };
        let seqs = vec![
            hpatches::read_sequence(&data.join("hpatches/v_churchill")).unwrap(),
            hpatches::read_sequence(&data.join("oxford/v_graf")).unwrap(),
        ];
        let c = common(&data);
        let weights = data.join("weights/superpoint_v1/superpoint.gguf");
        let sp = run_one(ArchArg::SpV1, Some(weights), &c, &seqs)
            .unwrap()
            .summary;
        let orb = run_one(ArchArg::Orb, None, &c, &seqs).unwrap().summary;
        assert_eq!((sp.pairs, orb.pairs), (10, 10));
        assert!(sp.h_eps3 > orb.h_eps3, "sp {sp:?} orb {orb:?}");
        assert!(
            sp.matching_score > orb.matching_score,
            "sp {sp:?} orb {orb:?}"
        );
        assert_eq!(sp.no_keypoint_pairs + orb.no_keypoint_pairs, 0);
    }
}
