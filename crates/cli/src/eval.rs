//! `ssp eval`: trajectory evaluation (APE, RPE, KITTI devkit metrics, repeated-run comparison).
//!
//! The metrics are those of `ssp_eval` (evo 1.38.1 definitions; see that crate's docs). This
//! module only parses arguments, pairs files, prints a table or one JSON object on stdout, and
//! writes plots:
//!
//! ```text
//! ssp eval ape GT EST [--format kitti|tum|euroc] [--gt-format ...] [--gt-times TIMES.txt]
//!                     [--align none|se3|sim3|scale] [--relation trans|angle_deg|rot|full] [--json] [--plot OUT.png|svg]
//! ssp eval rpe GT EST [--delta N] [--unit frames|meters] [--all-pairs] [--relation ...] [--align ...] [--json]
//! ssp eval kitti GT EST [--json]
//! ssp eval compare --gt GT [--gt-times TIMES.txt] --group NAME=GLOB [--group ...] [--metric ape|rpe]
//!                  [--align sim3] [--stat mean|rmse] [--json] [--plot OUT.png|svg]
//! ssp eval semantic --images DIR --labels DIR [--arch ssp] [--weights W] [--input-scale S]
//!                   [--ignore 11] [--movable Car,Pedestrian,Bicyclist] [--predictions DIR] [--json]
//! ```
//!
//! JSON: `ape`/`rpe` print `{"rmse","mean","median","std","min","max","sse","n","scale"}`;
//! `kitti` prints `{"t_rel","r_rel"}`; `compare` prints one entry per group (in the order given)
//! `{"NAME": {"runs": [per-run statistic...], "mean", "std", "p_value"}, ...}` where `p_value`
//! is the Kruskal–Wallis p-value between all groups (null with a single group). `semantic`
//! prints `{"images", "pixels", "classes": [{"id", "name", "iou", "truth_pixels",
//! "predicted_pixels"}], "miou", "pixel_accuracy", "union": {"classes", "iou", "rest_iou",
//! "miou"}, "input_scale", "per_image": [...], "seconds", "model"}` ([`ssp_app::semantic`]).

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use serde_json::json;
use ssp_app::evaluation::{
    compare_globs, comparison_json, comparison_text, error_plot_title, plot_comparison,
    relation_name,
};
use ssp_datasets::trajectory::{TrajectoryFormat, DEFAULT_MAX_TIME_DIFF};
use ssp_eval::compare::{CompareOptions, RunMetric, RunStat};
use ssp_eval::input::{load_ground_truth, pair_with, LoadOptions, Paired};
use ssp_eval::kitti::kitti_odometry;
use ssp_eval::metrics::{parse_alignment, DeltaUnit, PoseErrors, Relation, RpeOptions};
use ssp_eval::{ape, plot, rpe, AlignmentKind};
use std::path::PathBuf;

/// `ssp eval` subcommands.
#[derive(Debug, Subcommand)]
pub enum EvalCommand {
    /// Absolute pose error (evo_ape), optionally after Umeyama alignment.
    Ape(ApeArgs),
    /// Relative pose error (evo_rpe).
    Rpe(RpeArgs),
    /// KITTI odometry devkit metrics t_rel (%) and r_rel (deg/100 m).
    Kitti(KittiArgs),
    /// Repeated runs: per-run statistic, per-group mean ± std, Kruskal–Wallis p-value.
    Compare(CompareArgs),
    /// The semantic head against label PNGs: per-class IoU, mIoU, the movable classes' union.
    Semantic(SemanticArgs),
}

/// `ssp eval semantic`.
#[derive(Debug, Args)]
pub struct SemanticArgs {
    /// Folder of images (e.g. ../shared/data/camvid/val, or a rendered sequence's image_0).
    #[arg(long)]
    pub images: PathBuf,
    /// Folder of label PNGs, one per image with the same stem: single-channel class ids
    /// (e.g. ../shared/data/camvid/valannot, or a rendered sequence's semantic_0).
    #[arg(long)]
    pub labels: PathBuf,
    /// Weights (default: the shipped ssp model).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Models folder (default: SSP_MODELS, beside the executable, the source tree).
    #[arg(long)]
    pub models: Option<PathBuf>,
    /// Network input scale (1: the images' size; 0.6667 runs CamVid's 480x360 at the 320x240
    /// the shipped models were trained at). The labels are always scored at their own size.
    #[arg(long, default_value_t = 1.0)]
    pub input_scale: f32,
    /// Label id not counted (CamVid's void).
    #[arg(long, default_value_t = ssp_app::semantic::CAMVID_VOID)]
    pub ignore: u16,
    /// Classes scored together against the rest (comma-separated names).
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "Car,Pedestrian,Bicyclist"
    )]
    pub movable: Vec<String>,
    /// Write each prediction here (`STEM.png` class ids, `STEM_colour.png`).
    #[arg(long)]
    pub predictions: Option<PathBuf>,
    /// Only the first N images.
    #[arg(long)]
    pub limit: Option<usize>,
    /// Network precision (auto: bf16 on a CPU with AMX / AVX-512 BF16, else f32).
    #[arg(long, default_value = "auto")]
    pub precision: String,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Options shared by `ape` and `rpe` for reading and pairing the two files.
#[derive(Debug, Args)]
pub struct PairArgs {
    /// Ground-truth trajectory file.
    pub gt: PathBuf,
    /// Estimated trajectory file.
    pub est: PathBuf,
    #[command(flatten)]
    pub formats: FormatArgs,
    /// KITTI times.txt of the ground truth: the estimate is a TUM keyframe trajectory, GT is
    /// sampled at its timestamps (match within 1e-5 s) and compared by index.
    #[arg(long)]
    pub gt_times: Option<PathBuf>,
    /// Maximum timestamp difference for TUM/EuRoC association, seconds (evo's default).
    #[arg(long, default_value_t = DEFAULT_MAX_TIME_DIFF)]
    pub t_max_diff: f64,
    /// Time offset added to the estimate's timestamps before association, seconds.
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    pub t_offset: f64,
    /// Alignment of the estimate onto the ground truth (Umeyama on positions).
    #[arg(long, default_value = "none", value_parser = parse_alignment)]
    pub align: AlignmentKind,
    /// Which error: translation (m), rotation angle (deg), ‖R−I‖_F, ‖E−I‖_F.
    #[arg(long, default_value = "trans", value_parser = parse_relation)]
    pub relation: Relation,
    #[command(flatten)]
    pub output: OutputArgs,
}

/// Formats of the two trajectory files (`ape`, `rpe`, `kitti`, `compare`).
#[derive(Debug, Args)]
pub struct FormatArgs {
    /// Format of the estimate(s) (default: detected from the file).
    #[arg(long, value_parser = parse_format)]
    pub format: Option<TrajectoryFormat>,
    /// Format of the ground truth (default: detected from the file).
    #[arg(long, value_parser = parse_format)]
    pub gt_format: Option<TrajectoryFormat>,
}

impl FormatArgs {
    /// Load options with these formats and the given pairing parameters.
    fn load_options(&self, gt_times: Option<PathBuf>, max_diff: f64, offset: f64) -> LoadOptions {
        LoadOptions {
            est_format: self.format,
            gt_format: self.gt_format,
            gt_times,
            max_diff,
            offset,
        }
    }
}

/// Output options of the commands that print results (`ape`, `rpe`, `compare`).
#[derive(Debug, Args)]
pub struct OutputArgs {
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Write a figure (`ape`/`rpe`: top view coloured by error and error over time;
    /// `compare`: box plot of the per-run statistics); `.png` or `.svg`. May be repeated.
    #[arg(long)]
    pub plot: Vec<PathBuf>,
}

/// `ssp eval ape`.
#[derive(Debug, Args)]
pub struct ApeArgs {
    #[command(flatten)]
    pub pair: PairArgs,
}

/// `ssp eval rpe`.
#[derive(Debug, Args)]
pub struct RpeArgs {
    #[command(flatten)]
    pub pair: PairArgs,
    /// Pair distance δ.
    #[arg(long, default_value_t = 1.0)]
    pub delta: f64,
    /// Unit of δ.
    #[arg(long, default_value = "frames", value_parser = parse_unit)]
    pub unit: DeltaUnit,
    /// Use all pairs at distance δ instead of consecutive ones.
    #[arg(long)]
    pub all_pairs: bool,
}

/// `ssp eval kitti`.
#[derive(Debug, Args)]
pub struct KittiArgs {
    /// Ground-truth KITTI poses file.
    pub gt: PathBuf,
    /// Estimated KITTI poses file (one pose per ground-truth pose).
    pub est: PathBuf,
    #[command(flatten)]
    pub formats: FormatArgs,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// `ssp eval compare`.
#[derive(Debug, Args)]
pub struct CompareArgs {
    /// Ground-truth trajectory file.
    #[arg(long)]
    pub gt: PathBuf,
    /// KITTI times.txt of the ground truth (the runs are TUM keyframe trajectories).
    #[arg(long)]
    pub gt_times: Option<PathBuf>,
    /// A group of runs: NAME=GLOB (quote the glob). Repeat for each group.
    #[arg(long = "group", required = true, value_parser = parse_group)]
    pub groups: Vec<(String, String)>,
    /// Metric of each run.
    #[arg(long, default_value = "ape", value_parser = parse_metric)]
    pub metric: RunMetric,
    /// Alignment of each run (the paper: sim3).
    #[arg(long, default_value = "sim3", value_parser = parse_alignment)]
    pub align: AlignmentKind,
    /// Statistic kept per run.
    #[arg(long, default_value = "mean", value_parser = parse_stat)]
    pub stat: RunStat,
    /// Which error.
    #[arg(long, default_value = "trans", value_parser = parse_relation)]
    pub relation: Relation,
    #[command(flatten)]
    pub formats: FormatArgs,
    /// Maximum timestamp difference for TUM/EuRoC association, seconds.
    #[arg(long, default_value_t = DEFAULT_MAX_TIME_DIFF)]
    pub t_max_diff: f64,
    #[command(flatten)]
    pub output: OutputArgs,
}

fn parse_format(s: &str) -> std::result::Result<TrajectoryFormat, String> {
    s.parse()
}
fn parse_relation(s: &str) -> std::result::Result<Relation, String> {
    s.parse()
}
fn parse_unit(s: &str) -> std::result::Result<DeltaUnit, String> {
    s.parse()
}
fn parse_metric(s: &str) -> std::result::Result<RunMetric, String> {
    s.parse()
}
fn parse_stat(s: &str) -> std::result::Result<RunStat, String> {
    s.parse()
}
fn parse_group(s: &str) -> std::result::Result<(String, String), String> {
    match s.split_once('=') {
        Some((name, pattern)) if !name.is_empty() && !pattern.is_empty() => {
            Ok((name.to_string(), pattern.to_string()))
        }
        _ => Err(format!("expected NAME=GLOB, got '{s}'")),
    }
}

/// Runs an `ssp eval` subcommand.
pub fn run(cmd: EvalCommand) -> Result<()> {
    match cmd {
        EvalCommand::Ape(a) => run_ape(a),
        EvalCommand::Rpe(a) => run_rpe(a),
        EvalCommand::Kitti(a) => run_kitti(a),
        EvalCommand::Compare(a) => run_compare(a),
        EvalCommand::Semantic(a) => run_semantic(a),
    }
}

fn load(p: &PairArgs) -> Result<Paired> {
    let opts = p
        .formats
        .load_options(p.gt_times.clone(), p.t_max_diff, p.t_offset);
    let gt = load_ground_truth(&p.gt, &opts)
        .with_context(|| format!("reading ground truth {}", p.gt.display()))?;
    pair_with(&gt, &p.est, &opts)
        .with_context(|| format!("pairing {} with {}", p.est.display(), p.gt.display()))
}

fn print_errors(kind: &str, p: &PairArgs, r: &PoseErrors, json: bool) {
    let s = &r.stats;
    if json {
        let v = json!({
            "rmse": s.rmse, "mean": s.mean, "median": s.median, "std": s.std,
            "min": s.min, "max": s.max, "sse": s.sse, "n": s.n, "scale": r.scale(),
        });
        println!("{v}");
        return;
    }
    println!(
        "{kind} w.r.t. {} ({:?} alignment)",
        relation_name(p.relation),
        p.align
    );
    println!("  reference: {}", p.gt.display());
    println!("  estimate:  {}", p.est.display());
    if p.align == AlignmentKind::Sim3 || p.align == AlignmentKind::Scale {
        println!("  scale correction: {:.10}", r.scale());
    }
    for (name, v) in [
        ("rmse", s.rmse),
        ("mean", s.mean),
        ("median", s.median),
        ("std", s.std),
        ("min", s.min),
        ("max", s.max),
        ("sse", s.sse),
    ] {
        println!("  {name:>8} {v:>14.6}");
    }
    println!("  {:>8} {:>14}", "n", s.n);
}

fn write_plots(
    plots: &[PathBuf],
    paired: &Paired,
    r: &PoseErrors,
    title: &str,
    unit: &str,
) -> Result<()> {
    for path in plots {
        plot::plot_ape(
            path,
            &paired.reference,
            r,
            paired.timestamps.as_deref(),
            title,
            unit,
        )?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}

fn plot_title(kind: &str, p: &PairArgs, r: &PoseErrors) -> String {
    error_plot_title(kind, &p.est, p.align, p.relation, r)
}

fn run_ape(a: ApeArgs) -> Result<()> {
    let p = &a.pair;
    let paired = load(p)?;
    let r = ape(&paired.reference, &paired.estimate, p.align, p.relation)
        .with_context(|| format!("APE of {} against {}", p.est.display(), p.gt.display()))?;
    print_errors("APE", p, &r, p.output.json);
    write_plots(
        &p.output.plot,
        &paired,
        &r,
        &plot_title("APE", p, &r),
        p.relation.unit(),
    )
}

fn run_rpe(a: RpeArgs) -> Result<()> {
    let p = &a.pair;
    let paired = load(p)?;
    let opts = RpeOptions {
        delta: a.delta,
        unit: a.unit,
        all_pairs: a.all_pairs,
        relation: p.relation,
        align: p.align,
    };
    let r = rpe(&paired.reference, &paired.estimate, &opts)
        .with_context(|| format!("RPE of {} against {}", p.est.display(), p.gt.display()))?;
    print_errors("RPE", p, &r, p.output.json);
    write_plots(
        &p.output.plot,
        &paired,
        &r,
        &plot_title("RPE", p, &r),
        p.relation.unit(),
    )
}

fn run_kitti(a: KittiArgs) -> Result<()> {
    let opts = a.formats.load_options(None, DEFAULT_MAX_TIME_DIFF, 0.0);
    let gt = load_ground_truth(&a.gt, &opts)
        .with_context(|| format!("reading ground truth {}", a.gt.display()))?;
    let paired = pair_with(&gt, &a.est, &opts)?;
    let m = kitti_odometry(&paired.reference, &paired.estimate).with_context(|| {
        format!(
            "KITTI metrics of {} against {}",
            a.est.display(),
            a.gt.display()
        )
    })?;
    if a.json {
        println!("{}", json!({ "t_rel": m.t_rel, "r_rel": m.r_rel }));
    } else {
        println!(
            "KITTI odometry devkit metrics ({} segments of 100..800 m)",
            m.segments
        );
        println!("  t_rel {:>10.4} %", m.t_rel);
        println!("  r_rel {:>10.4} deg/100 m", m.r_rel);
    }
    Ok(())
}

fn run_compare(a: CompareArgs) -> Result<()> {
    let load = a
        .formats
        .load_options(a.gt_times.clone(), a.t_max_diff, 0.0);
    let opts = CompareOptions {
        metric: a.metric,
        align: a.align,
        stat: a.stat,
        relation: a.relation,
    };
    let c = compare_globs(&a.gt, &a.groups, &load, &opts)?;
    if a.output.json {
        println!("{}", comparison_json(&c));
    } else {
        print!("{}", comparison_text(&c, &opts));
    }
    for path in &a.output.plot {
        plot_comparison(path, &c, &opts)?;
        eprintln!("wrote {}", path.display());
    }
    Ok(())
}

fn run_semantic(a: SemanticArgs) -> Result<()> {
    use ssp_app::semantic::{evaluate_semantic, semantic_text, SemanticEvalOptions};
    use ssp_app::{ExtractorArch, ExtractorSpec, ModelRegistry, RegistryRequest};
    let registry = ModelRegistry::resolve(&match &a.models {
        Some(d) => RegistryRequest::Explicit(d.clone()),
        None => RegistryRequest::Search,
    })?;
    let model = ssp_app::default_model(Some(ExtractorArch::Ssp), a.weights.clone(), &registry)?;
    let spec = ExtractorSpec {
        weights: model.weights.clone(),
        precision: a.precision.clone(),
        semantic: true,
        ..ExtractorSpec::new(ExtractorArch::Ssp)
    };
    let precision = spec.selected_precision()?;
    let opts = SemanticEvalOptions {
        input_scale: a.input_scale,
        ignore: a.ignore,
        movable: a.movable.clone(),
        predictions: a.predictions.clone(),
        limit: a.limit,
    };
    let e = evaluate_semantic(spec.build()?, &a.images, &a.labels, &opts)?;
    let weights = model
        .weights
        .as_ref()
        .map(|w| w.display().to_string())
        .unwrap_or_default();
    if a.json {
        let mut v = serde_json::to_value(&e)?;
        v["model"] =
            json!({"arch": "ssp", "weights": weights, "precision": precision.precision.name()});
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!(
            "ssp ({weights}, {}), {} on {}\n",
            precision.precision.name(),
            a.images.display(),
            a.labels.display()
        );
        print!("{}", semantic_text(&e));
        println!("{:.1} s of network and post-processing", e.seconds);
    }
    Ok(())
}
