//! Experiments: repeated SLAM runs over a grid (sequences × extractors × N repetitions)
//! and the Semantic SuperPoint paper's Table II from them.
//!
//! ```text
//! ssp experiment RECIPE.toml [--jobs J] [--out DIR] [--emit slurm] [--json]
//! ssp experiment collect DIR [--json]
//! ```
//!
//! Recipe (TOML):
//! ```toml
//! name = "table2"            # used in job names
//! out = "experiments/table2" # default: RECIPE's folder / RECIPE's stem
//! runs = 3                   # repetitions per (sequence, extractor)
//! jobs = 2                   # runs in parallel (local mode)
//! seed = 0                   # repetition r runs with --seed seed + r
//! deterministic = false      # the paper's setting: threaded local mapping
//! mode = "mono"              # ssp run --mode of every sequence: stereo (default) or mono
//! config = "configs/synthetic.toml"   # optional, for every sequence
//! align = "sim3"             # alignment of each run before APE / RPE (the paper: sim3)
//! trajectory = "keyframes"   # evaluate keyframes.txt (TUM, with the sequence's times.txt,
//!                            # the paper's protocol) instead of trajectory.txt ("frames")
//! threshold_jitter = [1.0, 0.9, 1.1]  # optional: repetition r of a learned extractor runs
//!                            # at its detection threshold x jitter[r % 3]
//! [[sequence]]
//! name = "00"
//! path = "datasets/synth/sequences/00"
//! gt = "datasets/synth/poses/00.txt"  # optional: the layout's poses file
//! config = "..."                      # optional, overrides the recipe's
//! mode = "stereo"                     # optional, overrides the recipe's
//! [[sequence]]
//! name = "kitti06-mono"
//! mode = "mono"
//! # instead of `path`: rendered by `ssp synth` into OUT/synth/ before the runs (reused when
//! # complete; sequences with the same options share one render); gt = its poses.
//! synth = { preset = "kitti06", seed = 11, frames = 300, stride = 2, width = 620, height = 188 }
//! [[extractor]]
//! name = "orb"
//! arch = "orb"
//! [[extractor]]
//! name = "sp-v1"
//! arch = "sp-v1"
//! weights = "..."   # optional
//! top_k = 1000      # optional
//! config = "..."    # optional, overrides the sequence's and the recipe's
//! precision = "int8"             # optional: ssp run --precision (default auto)
//! int8_scales = "..."            # optional: ssp run --int8-scales
//! detection_threshold = 0.001    # optional: ssp run --detection-threshold
//! allow_unvalidated_int8 = true  # optional: ssp run --allow-unvalidated-int8
//! semantic_filter = "off"        # optional: ssp run --semantic-filter (off | dynamic)
//! ```
//! Relative paths are relative to the recipe's folder. `${NAME}` anywhere in the recipe is
//! replaced by the value of `ssp experiment --set NAME=VALUE`, else of the environment
//! variable `NAME` (e.g. `path = "${KITTI_ROOT}/sequences/00"`).
//!
//! Layout of `OUT/`: `recipe.toml` (the recipe with absolute paths, which `collect` reads),
//! `runs/SEQ/EXTRACTOR/R/` (one `ssp run` output folder each, plus `run.log`; a run is
//! finished when its `stats.json` exists, which `ssp run` writes last and atomically, so an
//! interrupted experiment resumes where it stopped; a run that ended in an error leaves
//! `failed.json` and is counted, not retried), and the table: `table2.md`, `table2.csv`,
//! `table2.json`, `plots/SEQ_ape.png`, `plots/SEQ_rpe.png`.
//!
//! The statistics are `ssp eval compare`'s ([`ssp_eval::compare`]): per run the mean APE
//! (translation, after the recipe's alignment of the KITTI trajectory onto the ground truth) or
//! the mean RPE (δ = 1 frame, translation), then per extractor the mean ± population std over
//! the runs, and per sequence the Kruskal–Wallis p-value between the extractors (null with one
//! extractor, or when every value is tied). `table2.json`:
//! `{"align", "runs", "sequences": {SEQ: {"ape": {EXTRACTOR: {"runs": [...], "mean", "std",
//! "p_value"}}, "rpe": {...}}}, "run_status": {SEQ: {EXTRACTOR: {"finished", "frames_lost":
//! [...], "crashed": [{"run", "error"}]}}}}` — each inner object of `sequences` exactly what
//! `ssp eval compare --json` prints for the same runs (the finished ones: a crashed run is
//! counted in `run_status` and listed under the Markdown table, never dropped silently).
//!
//! `--emit slurm` writes `OUT/slurm/jobs.txt` (one `ssp run` command line per run),
//! `array.sbatch` (a job array over those lines), `collect.sbatch` (`ssp experiment collect
//! OUT`) and `submit.sh` (submits the array, then the collection with `afterany`: it runs when
//! every task has ended, and when some failed it fails itself naming each missing run and the
//! last line of its `run.log`, [`unfinished_runs`]), instead of
//! running locally; the folder layout is the same.
//!
//! Locally, each run is a call of [`crate::run::run_sequence`] (threads of this process, `jobs`
//! at a time); its `run.log` holds the run's summary line or its error.

use serde::{Deserialize, Serialize};
use serde_json::json;
use ssp_eval::compare::{compare, CompareOptions, GroupResult, RunMetric, RunStat};
use ssp_eval::input::{load_ground_truth, LoadOptions};
use ssp_eval::kruskal::kruskal_wallis;
use ssp_eval::metrics::{parse_alignment, Relation};
use ssp_eval::{plot, AlignmentKind};
use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use crate::extractor::ExtractorArch;
use crate::run::{run_sequence, Mode, RunSpec, Silent};
use crate::{bail, AppError, Context, Result};

/// Default repetitions per (sequence, extractor).
const DEFAULT_RUNS: usize = 3;
/// Default parallel runs.
const DEFAULT_JOBS: usize = 1;
/// CPUs requested per Slurm array task (tracking + local mapping threads).
const SLURM_CPUS_PER_TASK: usize = 2;

/// Job scripts an experiment can write instead of running.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Emit {
    /// A Slurm job array plus a collection job.
    Slurm,
}

/// How to run an experiment (`ssp experiment`'s options over the recipe's).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ExperimentOptions {
    /// Runs in parallel (default: the recipe's `jobs`, else 1).
    pub jobs: Option<usize>,
    /// Output folder (default: the recipe's `out`).
    pub out: Option<PathBuf>,
    /// Write a job script for a cluster instead of running locally.
    pub emit: Option<Emit>,
    /// Values of the recipe's `${NAME}` variables (`--set NAME=VALUE`), before the environment.
    pub vars: Vec<(String, String)>,
    /// What the emitted Slurm scripts ask the cluster for.
    pub slurm: SlurmOptions,
}

/// The cluster's side of `--emit slurm`: partition, account, time limit, CPUs per task and the
/// environment modules each task loads (`--slurm-partition`, `--slurm-account`,
/// `--slurm-time`, `--slurm-cpus`, `--slurm-module`).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct SlurmOptions {
    /// `#SBATCH --partition` (default: the cluster's default partition).
    pub partition: Option<String>,
    /// `#SBATCH --account`.
    pub account: Option<String>,
    /// `#SBATCH --time` of each run, e.g. `02:00:00`.
    pub time: Option<String>,
    /// `#SBATCH --cpus-per-task` (default 2: tracking and local mapping).
    pub cpus_per_task: Option<usize>,
    /// `module load M` before each run, in order.
    pub modules: Vec<String>,
}

impl SlurmOptions {
    /// The `#SBATCH` lines (each ending in a newline) and the `module load` lines.
    fn lines(&self) -> Result<(String, String)> {
        let check = |what: &str, v: &str| -> Result<()> {
            let ok = !v.is_empty()
                && v.chars()
                    .all(|c| c.is_ascii_alphanumeric() || "-_.:/+=,@".contains(c));
            if !ok {
                bail!("--slurm-{what} {v:?}: only letters, digits and -_.:/+=,@ are allowed");
            }
            Ok(())
        };
        let mut sbatch = String::new();
        for (what, v) in [
            ("partition", &self.partition),
            ("account", &self.account),
            ("time", &self.time),
        ] {
            if let Some(v) = v {
                check(what, v)?;
                sbatch.push_str(&format!("#SBATCH --{what}={v}\n"));
            }
        }
        let mut modules = String::new();
        for m in &self.modules {
            check("module", m)?;
            modules.push_str(&format!("module load {m}\n"));
        }
        Ok((sbatch, modules))
    }
}

/// What [`run_experiment`] did.
#[derive(Debug)]
pub enum ExperimentOutcome {
    /// Every run finished and the table was built (and written, [`write_report`]).
    Table {
        /// The experiment folder.
        dir: PathBuf,
        /// The table.
        table: Table,
        /// Runs that were already finished and kept.
        kept: usize,
    },
    /// Job scripts were written (`emit`).
    Emitted {
        /// The experiment folder.
        dir: PathBuf,
        /// Runs in the job array.
        runs: usize,
    },
}

/// Progress of the local runner.
pub trait ExperimentProgress: Sync {
    /// The runs to do (`todo` of `total`, the others already finished).
    fn start(&self, _todo: usize, _total: usize) {}
    /// A run starts.
    fn run_started(&self, _dir: &Path) {}
    /// A run ended (well or not).
    fn run_done(&self, _dir: &Path) {}
}

impl ExperimentProgress for crate::run::Silent {}

/// One sequence of a recipe.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SequenceEntry {
    /// Name (a folder name under runs/ and a table row).
    pub name: String,
    /// Sequence folder (empty with `synth`: the rendered sequence's, set when it is rendered).
    #[serde(default)]
    pub path: PathBuf,
    /// Instead of `path`: a sequence `ssp synth` renders into `OUT/synth/` before the runs.
    pub synth: Option<SynthEntry>,
    /// Ground-truth poses (default: the layout's).
    pub gt: Option<PathBuf>,
    /// Run config for this sequence.
    pub config: Option<PathBuf>,
    /// `ssp run --mode` for this sequence (default: the recipe's `mode`). A sequence run in
    /// both modes is listed twice, under two names.
    pub mode: Option<Mode>,
}

/// Which trajectory of a run [`collect`] evaluates (the recipe's `trajectory`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum EvaluatedTrajectory {
    /// `trajectory.txt`: one KITTI pose per frame.
    #[default]
    Frames,
    /// `keyframes.txt`: the keyframes' TUM poses.
    Keyframes,
}

/// A rendered sequence of a recipe (`ssp synth` options; rendering is part of the experiment).
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SynthEntry {
    /// `--preset`: loop, kitti00, kitti06, straight, eight, tiny.
    pub preset: String,
    /// `--seed` (world and noise).
    #[serde(default)]
    pub seed: u64,
    /// `--frames` (default: the preset's).
    pub frames: Option<usize>,
    /// `--start`.
    #[serde(default)]
    pub start: usize,
    /// `--stride`.
    #[serde(default = "default_stride")]
    pub stride: usize,
    /// `--width` (default: KITTI's 1241, half for `tiny`).
    pub width: Option<u32>,
    /// `--height`.
    pub height: Option<u32>,
    /// `--procedural-textures` instead of the shared photographs.
    #[serde(default)]
    pub procedural_textures: bool,
    /// `--blocks on|off` (default: the preset's; on for kitti06).
    pub blocks: Option<bool>,
}

fn default_stride() -> usize {
    1
}

impl SynthEntry {
    /// The folder under `OUT/synth/` this render goes to: one per distinct set of options, so
    /// that two sequences of a recipe on the same render (e.g. mono and stereo) share it.
    fn key(&self) -> String {
        let size = match (self.width, self.height) {
            (None, None) => "default".to_string(),
            (w, h) => format!(
                "{}x{}",
                w.map_or("d".into(), |v| v.to_string()),
                h.map_or("d".into(), |v| v.to_string())
            ),
        };
        format!(
            "{}-seed{}-start{}-frames{}-stride{}-{size}{}{}",
            self.preset,
            self.seed,
            self.start,
            self.frames.map_or("default".into(), |f| f.to_string()),
            self.stride,
            if self.procedural_textures {
                "-procedural"
            } else {
                ""
            },
            if self.blocks() { "-blocks" } else { "" }
        )
    }

    /// Whether the render has building blocks (`blocks`, else the preset's default).
    fn blocks(&self) -> bool {
        self.blocks.unwrap_or_else(|| {
            ssp_synth::Preset::from_name(&self.preset).is_some_and(|p| p.default_blocks())
        })
    }

    /// Renders into `root` (the KITTI odometry layout, sequence 00) unless a complete sequence
    /// is there already; returns the sequence folder and its ground truth.
    fn render(&self, root: &Path) -> Result<(PathBuf, PathBuf)> {
        use ssp_synth::{PathSource, Preset, SynthOptions, TextureSource};
        let seq = root.join("sequences").join("00");
        let gt = root.join("poses").join("00.txt");
        if ssp_datasets::kitti::KittiSequence::open(&seq, Some(&gt)).is_ok() {
            tracing::info!("reusing the rendered sequence {}", seq.display());
            return Ok((seq, gt));
        }
        if root.exists() {
            std::fs::remove_dir_all(root)
                .with_context(|| format!("cannot clear the partial render {}", root.display()))?;
        }
        let preset = Preset::from_name(&self.preset).with_context(|| {
            format!(
                "unknown preset '{}' (known: {})",
                self.preset,
                Preset::NAMES.join(", ")
            )
        })?;
        let textures = if self.procedural_textures {
            TextureSource::Procedural
        } else {
            let photos = crate::registry::data_path("photos");
            if !photos.is_dir() {
                bail!(
                    "photo folder {} is missing: set SSP_DATA_DIR, or procedural_textures = true",
                    photos.display()
                );
            }
            TextureSource::Photos(photos)
        };
        let mut opt =
            SynthOptions::new(PathSource::Preset(preset), root.to_path_buf(), 0, textures);
        opt.blocks = self.blocks;
        opt.use_kitti_poses_in(&crate::registry::data_dir());
        opt.seed = self.seed;
        opt.frames = self.frames;
        opt.start = self.start;
        opt.stride = self.stride;
        opt.width = self.width;
        opt.height = self.height;
        tracing::info!("rendering {} into {}", self.key(), root.display());
        ssp_synth::generate(&opt, &|_, _| true)
            .with_context(|| format!("rendering {} into {}", self.key(), root.display()))?;
        Ok((seq, gt))
    }
}

/// One extractor of a recipe.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ExtractorEntry {
    /// Name (a folder name under runs/SEQ/ and a table column).
    pub name: String,
    /// `ssp run --arch`.
    pub arch: String,
    /// `ssp run --weights`.
    pub weights: Option<PathBuf>,
    /// `ssp run --top-k`.
    pub top_k: Option<usize>,
    /// Run config for this extractor (overrides the sequence's and the recipe's), e.g. ORB
    /// with another `n_features`.
    pub config: Option<PathBuf>,
    /// `ssp run --precision` (default `auto`), e.g. `bf16` beside `int8`.
    pub precision: Option<String>,
    /// `ssp run --int8-scales`.
    pub int8_scales: Option<PathBuf>,
    /// `ssp run --detection-threshold`.
    pub detection_threshold: Option<f32>,
    /// `ssp run --allow-unvalidated-int8` (the int8 validation's own runs).
    #[serde(default)]
    pub allow_unvalidated_int8: bool,
    /// `ssp run --semantic-filter`: `"off"` or `"dynamic"` (default: the run's default).
    pub semantic_filter: Option<crate::config::SemanticFilterName>,
}

/// A recipe.
#[derive(Debug, Clone, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct Recipe {
    /// Experiment name.
    #[serde(default = "default_name")]
    pub name: String,
    /// Output folder.
    pub out: Option<PathBuf>,
    /// Repetitions.
    #[serde(default = "default_runs")]
    pub runs: usize,
    /// Parallel runs.
    pub jobs: Option<usize>,
    /// Base seed.
    #[serde(default)]
    pub seed: u64,
    /// `ssp run --deterministic`.
    #[serde(default)]
    pub deterministic: bool,
    /// `ssp run --mode` of every sequence: `"stereo"` (the default) or `"mono"` (the paper's
    /// Table II protocol).
    #[serde(default)]
    pub mode: Mode,
    /// Run config for every sequence.
    pub config: Option<PathBuf>,
    /// Alignment before APE/RPE.
    #[serde(default = "default_align")]
    pub align: String,
    /// The trajectory each run is evaluated on: `"frames"` (the default: `trajectory.txt`, a
    /// pose per frame) or `"keyframes"` (`keyframes.txt`, TUM, associated with the ground
    /// truth through the sequence's KITTI `times.txt`: the paper's Table II protocol).
    #[serde(default)]
    pub trajectory: EvaluatedTrajectory,
    /// Factors on the learned extractors' detection threshold, one per repetition in turn
    /// (repetition r uses `threshold_jitter[r % len]`; empty, the default: every run at the
    /// threshold). Deterministic runs are identical; a jittered operating point gives them the
    /// spread of a model's sensitivity to its threshold (how `int8-validation.toml` compares
    /// precisions). ORB runs ignore it.
    #[serde(default)]
    pub threshold_jitter: Vec<f32>,
    /// Sequences.
    #[serde(rename = "sequence")]
    pub sequences: Vec<SequenceEntry>,
    /// Extractors.
    #[serde(rename = "extractor")]
    pub extractors: Vec<ExtractorEntry>,
}

fn default_name() -> String {
    "experiment".into()
}
fn default_runs() -> usize {
    DEFAULT_RUNS
}
fn default_align() -> String {
    "sim3".into()
}

fn absolute(base: &Path, p: &Path) -> PathBuf {
    if p.is_absolute() {
        p.to_path_buf()
    } else {
        base.join(p)
    }
}

fn valid_name(what: &str, name: &str, path: &Path) -> Result<()> {
    let ok = !name.is_empty()
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.'))
        && name != "."
        && name != "..";
    if !ok {
        bail!(
            "{}: {what} name '{name}' must be non-empty ASCII letters, digits, '-', '_' or '.'",
            path.display()
        );
    }
    Ok(())
}

/// Replaces each `${NAME}` of a recipe's text by its value: from `vars` (`--set NAME=VALUE`)
/// first, then the environment variable `NAME`. Comment lines are left as they are. An unknown
/// variable or an unclosed `${` is an error naming the recipe, the line and the variable.
pub fn expand_variables(path: &Path, text: &str, vars: &[(String, String)]) -> Result<String> {
    let mut out = String::with_capacity(text.len());
    for (i, line) in text.lines().enumerate() {
        if line.trim_start().starts_with('#') {
            out.push_str(line);
            out.push('\n');
            continue;
        }
        let mut rest = line;
        while let Some(start) = rest.find("${") {
            out.push_str(&rest[..start]);
            let after = &rest[start + 2..];
            let Some(end) = after.find('}') else {
                bail!("{}:{}: unclosed ${{ in {line:?}", path.display(), i + 1);
            };
            let name = &after[..end];
            let value = vars
                .iter()
                .rev()
                .find(|(k, _)| k == name)
                .map(|(_, v)| v.clone())
                .or_else(|| std::env::var(name).ok());
            let Some(value) = value else {
                bail!(
                    "{}:{}: ${{{name}}} is not set: give --set {name}=VALUE or set the \
                     environment variable {name}",
                    path.display(),
                    i + 1
                );
            };
            if value.contains(['"', '\\', '\n']) {
                bail!(
                    "{}:{}: the value of {name} ({value:?}) holds a quote, backslash or newline",
                    path.display(),
                    i + 1
                );
            }
            out.push_str(&value);
            rest = &after[end + 1..];
        }
        out.push_str(rest);
        out.push('\n');
    }
    Ok(out)
}

impl Recipe {
    /// Reads a recipe and makes its paths absolute (relative to the recipe's folder); its
    /// `${NAME}` variables come from the environment.
    pub fn read(path: &Path) -> Result<Self> {
        Self::read_with(path, &[])
    }

    /// [`Recipe::read`] with values for its `${NAME}` variables ([`expand_variables`]).
    pub fn read_with(path: &Path, vars: &[(String, String)]) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read recipe {}", path.display()))?;
        let text = expand_variables(path, &text, vars)?;
        let mut r: Recipe =
            toml::from_str(&text).with_context(|| format!("invalid recipe {}", path.display()))?;
        let base = path
            .parent()
            .map(Path::to_path_buf)
            .unwrap_or_else(|| PathBuf::from("."));
        let base = std::fs::canonicalize(&base).unwrap_or(base);
        if r.runs == 0 {
            bail!("{}: runs = 0", path.display());
        }
        if r.sequences.is_empty() || r.extractors.is_empty() {
            bail!(
                "{}: a recipe needs at least one [[sequence]] and one [[extractor]]",
                path.display()
            );
        }
        parse_alignment(&r.align).map_err(|e| {
            AppError::msg(format!("{}: align = '{}': {e}", path.display(), r.align))
        })?;
        for (i, s) in r.sequences.iter().enumerate() {
            valid_name("sequence", &s.name, path)?;
            match (&s.synth, s.path.as_os_str().is_empty()) {
                (None, true) => bail!(
                    "{}: sequence '{}' needs a path or a synth table",
                    path.display(),
                    s.name
                ),
                (Some(_), false) => bail!(
                    "{}: sequence '{}' has both a path and a synth table",
                    path.display(),
                    s.name
                ),
                (Some(y), true) => {
                    if ssp_synth::Preset::from_name(&y.preset).is_none() {
                        bail!(
                            "{}: sequence '{}': unknown synth preset '{}' (known: {})",
                            path.display(),
                            s.name,
                            y.preset,
                            ssp_synth::Preset::NAMES.join(", ")
                        );
                    }
                }
                (None, false) => {}
            }
            if r.sequences[..i].iter().any(|o| o.name == s.name) {
                bail!("{}: sequence '{}' is listed twice", path.display(), s.name);
            }
        }
        for (i, e) in r.extractors.iter().enumerate() {
            valid_name("extractor", &e.name, path)?;
            if r.extractors[..i].iter().any(|o| o.name == e.name) {
                bail!("{}: extractor '{}' is listed twice", path.display(), e.name);
            }
            e.arch.parse::<ExtractorArch>().map_err(|m| {
                AppError::msg(format!("{}: extractor '{}': {m}", path.display(), e.name))
            })?;
        }
        let stem = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_else(|| "experiment".into());
        r.out = Some(absolute(
            &base,
            r.out.as_deref().unwrap_or(Path::new(&stem)),
        ));
        r.config = r.config.map(|c| absolute(&base, &c));
        for s in &mut r.sequences {
            if s.synth.is_none() {
                s.path = absolute(&base, &s.path);
            }
            s.gt = s.gt.as_ref().map(|g| absolute(&base, g));
            s.config = s.config.as_ref().map(|c| absolute(&base, c));
        }
        for e in &mut r.extractors {
            e.weights = e.weights.as_ref().map(|w| absolute(&base, w));
            e.config = e.config.as_ref().map(|c| absolute(&base, c));
            e.int8_scales = e.int8_scales.as_ref().map(|c| absolute(&base, c));
        }
        if let Some(f) = r
            .threshold_jitter
            .iter()
            .find(|f| !(f.is_finite() && **f > 0.0))
        {
            bail!(
                "{}: threshold_jitter {f}: factors must be positive numbers",
                path.display()
            );
        }
        Ok(r)
    }
}

/// One run of the grid.
#[derive(Debug, Clone)]
struct RunJob {
    dir: PathBuf,
    spec: RunSpec,
}

fn run_dir(out: &Path, seq: &str, ex: &str, r: usize) -> PathBuf {
    out.join("runs").join(seq).join(ex).join(r.to_string())
}

fn jobs(recipe: &Recipe, out: &Path) -> Result<Vec<RunJob>> {
    let mut v = Vec::new();
    for s in &recipe.sequences {
        for e in &recipe.extractors {
            let arch: ExtractorArch = e
                .arch
                .parse()
                .map_err(|m| AppError::msg(format!("extractor '{}': {m}", e.name)))?;
            for r in 0..recipe.runs {
                let dir = run_dir(out, &s.name, &e.name, r);
                let mut spec = RunSpec::new(&s.path, &dir);
                spec.arch = Some(arch);
                spec.seed = recipe.seed + r as u64;
                spec.weights = e.weights.clone();
                spec.top_k = e.top_k;
                if let Some(p) = &e.precision {
                    spec.precision = p.clone();
                }
                spec.int8_scales = e.int8_scales.clone();
                spec.allow_unvalidated_int8 = e.allow_unvalidated_int8;
                spec.semantic_filter = e.semantic_filter;
                spec.detection_threshold = e.detection_threshold;
                if arch.network().is_some() && !recipe.threshold_jitter.is_empty() {
                    spec.threshold_factor =
                        recipe.threshold_jitter[r % recipe.threshold_jitter.len()];
                }
                spec.config = e
                    .config
                    .as_ref()
                    .or(s.config.as_ref())
                    .or(recipe.config.as_ref())
                    .cloned();
                spec.gt = s.gt.clone();
                spec.deterministic = recipe.deterministic;
                spec.mode = s.mode.unwrap_or(recipe.mode);
                v.push(RunJob { dir, spec });
            }
        }
    }
    Ok(v)
}

/// The `ssp` command line of a job (`-q` and the run's arguments).
fn job_argv(job: &RunJob) -> Vec<String> {
    std::iter::once("-q".to_string())
        .chain(job.spec.to_args())
        .collect()
}

/// A run is over when it has its `stats.json` (`ssp run` writes it last, atomically) or its
/// `failed.json` (the local runner's record of a run that ended in an error: a result the
/// table counts, not one it retries; delete the file to run it again).
fn finished(dir: &Path) -> bool {
    dir.join("stats.json").is_file() || crashed(dir).is_some()
}

/// The error of a run that ended in one, if it did: its `failed.json` (the local runner's
/// record), or a `stats.json` with status `failed` (`ssp run` writes the outputs of the frames
/// before an error part-way, e.g. a Slurm task's run).
fn crashed(dir: &Path) -> Option<String> {
    if let Ok(text) = std::fs::read_to_string(dir.join(FAILED_FILE)) {
        let v: serde_json::Value = serde_json::from_str(&text).unwrap_or_default();
        return Some(v["error"].as_str().unwrap_or("unknown error").to_string());
    }
    let text = std::fs::read_to_string(dir.join("stats.json")).ok()?;
    let v: serde_json::Value = serde_json::from_str(&text).ok()?;
    (v["status"] == "failed").then(|| {
        let warnings = v["warnings"].as_array().cloned().unwrap_or_default();
        warnings
            .iter()
            .filter_map(|w| w.as_str())
            .find(|w| w.contains("failed"))
            .unwrap_or("failed part-way (stats.json status \"failed\")")
            .to_string()
    })
}

/// The file a crashed run leaves in its folder: `{"error": "..."}`.
const FAILED_FILE: &str = "failed.json";

fn shell_quote(s: &str) -> String {
    if s.chars()
        .all(|c| c.is_ascii_alphanumeric() || "-_./=:+,".contains(c))
    {
        s.to_string()
    } else {
        format!("'{}'", s.replace('\'', "'\\''"))
    }
}

/// Runs one job in this process ([`run_sequence`]); its summary line or error goes to
/// `run.log` in its folder.
fn run_job(job: &RunJob) -> Result<()> {
    std::fs::create_dir_all(&job.dir)
        .with_context(|| format!("cannot create {}", job.dir.display()))?;
    let log_path = job.dir.join("run.log");
    let result = run_sequence(&job.spec, &mut Silent);
    let line = match &result {
        Ok(o) => format!(
            "{} frames, {} keyframes, {} lost, {} not initialised, {:.1} fps\n",
            o.stats.frames,
            o.stats.keyframes,
            o.stats.frames_lost,
            o.stats.frames_not_initialized,
            o.stats.fps
        ),
        Err(e) => format!("error: {}\n", crate::error_chain(e)),
    };
    std::fs::write(&log_path, line)
        .with_context(|| format!("cannot write {}", log_path.display()))?;
    if let Err(e) = &result {
        let record = json!({ "error": crate::error_chain(e) });
        crate::run::write_atomic(&job.dir.join(FAILED_FILE), &format!("{record}\n"))?;
    }
    match result {
        Ok(_) if finished(&job.dir) => Ok(()),
        Ok(_) => bail!("{}: no stats.json after the run", job.dir.display()),
        Err(e) => Err(e).with_context(|| format!("{} failed", job.dir.display())),
    }
}

fn write_recipe(recipe: &Recipe, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let text = toml::to_string(recipe).context("cannot serialise the recipe")?;
    crate::run::write_atomic(&out.join("recipe.toml"), &text)
}

fn emit_slurm(
    recipe: &Recipe,
    out: &Path,
    all: &[RunJob],
    jobs: usize,
    exe: &Path,
    slurm: &SlurmOptions,
) -> Result<()> {
    let (sbatch_lines, module_lines) = slurm.lines()?;
    let cpus = slurm.cpus_per_task.unwrap_or(SLURM_CPUS_PER_TASK).max(1);
    let dir = out.join("slurm");
    std::fs::create_dir_all(dir.join("logs"))
        .with_context(|| format!("cannot create {}", dir.display()))?;
    let lines: Vec<String> = all
        .iter()
        .map(|j| {
            std::iter::once(exe.display().to_string())
                .chain(job_argv(j))
                .map(|a| shell_quote(&a))
                .collect::<Vec<_>>()
                .join(" ")
        })
        .collect();
    std::fs::write(dir.join("jobs.txt"), lines.join("\n") + "\n")?;
    let q = |p: &Path| shell_quote(&p.display().to_string());
    let array = format!(
        "#!/bin/bash\n\
         # ssp experiment '{name}': one array task per run ({n} runs, at most {jobs} at once).\n\
         # Each task skips a run whose stats.json exists (resumable), like the local runner.\n\
         #SBATCH --job-name=ssp-{name}\n\
         #SBATCH --array=0-{last}%{jobs}\n\
         #SBATCH --cpus-per-task={cpus}\n\
         #SBATCH --output={logs}/%A_%a.out\n\
         {sbatch_lines}\
         set -euo pipefail\n\
         {module_lines}\
         line=$(sed -n \"$((SLURM_ARRAY_TASK_ID + 1))p\" {jobs_txt})\n\
         out=$(printf '%s\\n' \"$line\" | sed -E 's/.* --out ([^ ]+).*/\\1/')\n\
         if [ -f \"$out/stats.json\" ]; then echo \"finished: $out\"; exit 0; fi\n\
         mkdir -p \"$out\"\n\
         eval \"$line\" > \"$out/run.log\" 2>&1\n",
        name = recipe.name,
        n = all.len(),
        last = all.len().saturating_sub(1),
        logs = q(&dir.join("logs")),
        jobs_txt = q(&dir.join("jobs.txt")),
    );
    std::fs::write(dir.join("array.sbatch"), array)?;
    let collect = format!(
        "#!/bin/bash\n\
         #SBATCH --job-name=ssp-{name}-collect\n\
         #SBATCH --output={logs}/collect.out\n\
         {sbatch_lines}\
         set -euo pipefail\n\
         {module_lines}\
         {exe} experiment collect {out}\n",
        name = recipe.name,
        logs = q(&dir.join("logs")),
        exe = q(exe),
        out = q(out),
    );
    std::fs::write(dir.join("collect.sbatch"), collect)?;
    let submit = format!(
        "#!/bin/bash\n\
         # Submits the runs, then the table once every task has ended (it names the runs\n\
         # that failed, if any, in logs/collect.out).\n\
         set -euo pipefail\n\
         array=$(sbatch --parsable {array})\n\
         sbatch --dependency=afterany:\"$array\" {collect}\n",
        array = q(&dir.join("array.sbatch")),
        collect = q(&dir.join("collect.sbatch")),
    );
    std::fs::write(dir.join("submit.sh"), submit)?;
    Ok(())
}

/// Renders the recipe's `synth` sequences into `OUT/synth/` (a complete render is reused) and
/// points their `path` and `gt` at the result.
fn render_sequences(recipe: &mut Recipe, out: &Path) -> Result<()> {
    for s in &mut recipe.sequences {
        let Some(y) = &s.synth else { continue };
        let (seq, gt) = y
            .render(&out.join("synth").join(y.key()))
            .with_context(|| format!("sequence '{}'", s.name))?;
        s.path = seq;
        if s.gt.is_none() {
            s.gt = Some(gt);
        }
    }
    Ok(())
}

/// Fails before any run when a sequence folder does not open or an extractor's weights file
/// is missing, naming the recipe's entry.
fn check_inputs(recipe: &Recipe) -> Result<()> {
    for s in &recipe.sequences {
        ssp_datasets::kitti::KittiSequence::open(&s.path, s.gt.as_deref())
            .with_context(|| format!("sequence '{}': {}", s.name, s.path.display()))?;
    }
    for e in &recipe.extractors {
        if let Some(w) = e.weights.as_ref().filter(|w| !w.is_file()) {
            bail!(
                "extractor '{}': weights file {} does not exist",
                e.name,
                w.display()
            );
        }
        if let Some(w) = e.int8_scales.as_ref().filter(|w| !w.is_file()) {
            bail!(
                "extractor '{}': int8 scales file {} does not exist",
                e.name,
                w.display()
            );
        }
        if let Some(p) = &e.precision {
            ssp_features::precision::PrecisionChoice::parse(p)
                .with_context(|| format!("extractor '{}'", e.name))?;
        }
    }
    Ok(())
}

/// Runs the experiment of a recipe: every unfinished run (finished ones are kept), then the
/// table; or, with `emit`, writes the job scripts (whose lines call `exe`, the `ssp` binary).
pub fn run_experiment(
    recipe_path: &Path,
    options: &ExperimentOptions,
    exe: &Path,
    progress: &dyn ExperimentProgress,
) -> Result<ExperimentOutcome> {
    let mut recipe = Recipe::read_with(recipe_path, &options.vars)?;
    if let Some(o) = &options.out {
        recipe.out = Some(o.clone());
    }
    let out = recipe
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("experiment"));
    render_sequences(&mut recipe, &out)?;
    check_inputs(&recipe)?;
    write_recipe(&recipe, &out)?;
    let all = jobs(&recipe, &out)?;
    let n_jobs = options.jobs.or(recipe.jobs).unwrap_or(DEFAULT_JOBS).max(1);
    if options.emit == Some(Emit::Slurm) {
        emit_slurm(&recipe, &out, &all, n_jobs, exe, &options.slurm)?;
        return Ok(ExperimentOutcome::Emitted {
            dir: out,
            runs: all.len(),
        });
    }
    let todo: VecDeque<RunJob> = all.iter().filter(|j| !finished(&j.dir)).cloned().collect();
    let kept = all.len() - todo.len();
    tracing::info!(
        "{} runs, {kept} already finished, {n_jobs} in parallel",
        all.len()
    );
    progress.start(todo.len(), all.len());
    let queue = Mutex::new(todo);
    let failures = Mutex::new(Vec::new());
    std::thread::scope(|scope| {
        for _ in 0..n_jobs {
            scope.spawn(|| loop {
                let job = match queue.lock() {
                    Ok(mut q) => q.pop_front(),
                    Err(_) => None,
                };
                let Some(job) = job else { break };
                progress.run_started(&job.dir);
                if let Err(e) = run_job(&job) {
                    if let Ok(mut f) = failures.lock() {
                        f.push(crate::error_chain(&e));
                    }
                }
                progress.run_done(&job.dir);
            });
        }
    });
    let failures = failures.into_inner().unwrap_or_default();
    if !failures.is_empty() {
        // A crashed run is a result: counted and listed in the table, never dropped.
        tracing::warn!(
            "{} of {} runs ended in an error (counted in the table; delete a run's {FAILED_FILE} \
             to run it again):\n  {}",
            failures.len(),
            all.len(),
            failures.join("\n  ")
        );
    }
    let table = collect(&out)?;
    write_report(&out, &table)?;
    Ok(ExperimentOutcome::Table {
        dir: out,
        table,
        kept,
    })
}

/// The table of one sequence and metric.
#[derive(Debug, Clone)]
struct Row {
    sequence: String,
    metric: &'static str,
    groups: Vec<GroupResult>,
    p_value: Option<f64>,
}

/// The whole table (Table II of the paper, per sequence and metric).
#[derive(Debug, Clone)]
pub struct Table {
    align: String,
    runs: usize,
    extractors: Vec<String>,
    rows: Vec<Row>,
    cells: Vec<CellStatus>,
}

/// How the runs of one (sequence, extractor) cell ended.
#[derive(Debug, Clone)]
struct CellStatus {
    sequence: String,
    extractor: String,
    /// Per run that finished: its frames and the frames it lost (`stats.json`).
    tracked: Vec<(usize, u64, u64)>,
    /// Per run that ended in an error: the run and the error.
    crashed: Vec<(usize, String)>,
}

/// Why a run folder has no `stats.json`: the last line of its `run.log` (the local runner's
/// error, or the end of a Slurm task's output), else that it never started.
fn why_unfinished(run: &Path) -> String {
    match std::fs::read_to_string(run.join("run.log")) {
        Ok(text) => match text.lines().rev().find(|l| !l.trim().is_empty()) {
            Some(last) => format!("run.log: {}", last.trim()),
            None => "started, run.log empty (killed?)".into(),
        },
        Err(_) if run.is_dir() => "started, no run.log".into(),
        Err(_) => "not started".into(),
    }
}

/// Per (sequence, extractor) cell with unfinished runs: how many of its runs are finished,
/// and each missing run with why ([`why_unfinished`]). Empty when every run is finished.
pub fn unfinished_runs(recipe: &Recipe, dir: &Path) -> Result<Vec<String>> {
    let mut cells = Vec::new();
    for s in &recipe.sequences {
        for e in &recipe.extractors {
            let missing: Vec<String> = (0..recipe.runs)
                .map(|r| (r, run_dir(dir, &s.name, &e.name, r)))
                .filter(|(_, d)| !finished(d))
                .map(|(r, d)| format!("run {r} ({})", why_unfinished(&d)))
                .collect();
            if !missing.is_empty() {
                cells.push(format!(
                    "sequence '{}', extractor '{}': {} of {} finished; missing {}",
                    s.name,
                    e.name,
                    recipe.runs - missing.len(),
                    recipe.runs,
                    missing.join(", ")
                ));
            }
        }
    }
    Ok(cells)
}

/// Builds the table from the runs of an experiment folder (every run must be finished).
pub fn collect(dir: &Path) -> Result<Table> {
    let recipe_path = dir.join("recipe.toml");
    let text = std::fs::read_to_string(&recipe_path).with_context(|| {
        format!(
            "{}: not an experiment folder (no recipe.toml)",
            dir.display()
        )
    })?;
    let recipe: Recipe =
        toml::from_str(&text).with_context(|| format!("invalid {}", recipe_path.display()))?;
    let align: AlignmentKind = parse_alignment(&recipe.align)
        .map_err(|e| AppError::msg(format!("{}: align: {e}", recipe_path.display())))?;
    let missing = unfinished_runs(&recipe, dir)?;
    if !missing.is_empty() {
        bail!(
            "{}: runs are not finished (no stats.json), per cell:\n  {}",
            dir.display(),
            missing.join("\n  ")
        );
    }
    let mut rows = Vec::new();
    for s in &recipe.sequences {
        let (file, load) = match recipe.trajectory {
            EvaluatedTrajectory::Frames => ("trajectory.txt", LoadOptions::default()),
            EvaluatedTrajectory::Keyframes => {
                let times = s.path.join("times.txt");
                if !times.is_file() {
                    bail!(
                        "sequence '{}': trajectory = \"keyframes\" needs the sequence's KITTI \
                         times.txt ({} is missing)",
                        s.name,
                        times.display()
                    );
                }
                let load = LoadOptions {
                    gt_times: Some(times),
                    ..LoadOptions::default()
                };
                ("keyframes.txt", load)
            }
        };
        let gt_path = match &s.gt {
            Some(g) => g.clone(),
            None => ssp_datasets::kitti::KittiSequence::open(&s.path, None)
                .ok()
                .and_then(|q| q.ground_truth_path)
                .with_context(|| {
                    format!(
                        "sequence '{}' ({}): no ground-truth poses; give `gt` in the recipe",
                        s.name,
                        s.path.display()
                    )
                })?,
        };
        let gt = load_ground_truth(&gt_path, &load)
            .with_context(|| format!("reading ground truth {}", gt_path.display()))?;
        for (metric, run_metric) in [("ape", RunMetric::Ape), ("rpe", RunMetric::Rpe)] {
            let opts = CompareOptions {
                metric: run_metric,
                align,
                stat: RunStat::Mean,
                relation: Relation::Trans,
            };
            let mut groups = Vec::new();
            for e in &recipe.extractors {
                // Crashed runs have no trajectory: they are counted in `cells`, not averaged.
                let files: Vec<PathBuf> = (0..recipe.runs)
                    .map(|r| run_dir(dir, &s.name, &e.name, r))
                    .filter(|d| crashed(d).is_none())
                    .map(|d| d.join(file))
                    .collect();
                if files.is_empty() {
                    continue;
                }
                let c = compare(&gt, &[(e.name.clone(), files)], &load, &opts)
                    .with_context(|| format!("sequence '{}', extractor '{}'", s.name, e.name))?;
                groups.extend(c.groups);
            }
            // Kruskal–Wallis between the extractors (as `ssp eval compare`); undefined with
            // one extractor or when every run value is tied.
            let p_value = if groups.len() >= 2 {
                let refs: Vec<&[f64]> = groups.iter().map(|g| g.runs.as_slice()).collect();
                match kruskal_wallis(&refs) {
                    Ok(t) => Some(t.p_value),
                    Err(e) => {
                        tracing::warn!("{} {metric}: no Kruskal-Wallis test: {e}", s.name);
                        None
                    }
                }
            } else {
                None
            };
            rows.push(Row {
                sequence: s.name.clone(),
                metric,
                groups,
                p_value,
            });
        }
    }
    let mut cells = Vec::new();
    for s in &recipe.sequences {
        for e in &recipe.extractors {
            let mut cell = CellStatus {
                sequence: s.name.clone(),
                extractor: e.name.clone(),
                tracked: Vec::new(),
                crashed: Vec::new(),
            };
            for r in 0..recipe.runs {
                let d = run_dir(dir, &s.name, &e.name, r);
                if let Some(why) = crashed(&d) {
                    cell.crashed.push((r, why));
                    continue;
                }
                let stats: serde_json::Value = std::fs::read_to_string(d.join("stats.json"))
                    .ok()
                    .and_then(|t| serde_json::from_str(&t).ok())
                    .unwrap_or_default();
                let n = |k: &str| stats[k].as_u64().unwrap_or(0);
                cell.tracked.push((r, n("frames"), n("frames_lost")));
            }
            cells.push(cell);
        }
    }
    Ok(Table {
        align: recipe.align.clone(),
        runs: recipe.runs,
        extractors: recipe.extractors.iter().map(|e| e.name.clone()).collect(),
        rows,
        cells,
    })
}

impl Table {
    /// `table2.json`.
    pub fn to_json(&self) -> serde_json::Value {
        let mut seqs = serde_json::Map::new();
        for r in &self.rows {
            let entry = seqs.entry(r.sequence.clone()).or_insert_with(|| json!({}));
            let groups: serde_json::Map<String, serde_json::Value> = r
                .groups
                .iter()
                .map(|g| {
                    (
                        g.name.clone(),
                        json!({"runs": g.runs, "mean": g.mean, "std": g.std, "p_value": r.p_value}),
                    )
                })
                .collect();
            entry[r.metric] = serde_json::Value::Object(groups);
        }
        // How each cell's runs ended: finished (with the frames each lost) or crashed.
        let mut status = serde_json::Map::new();
        for c in &self.cells {
            let entry = status
                .entry(c.sequence.clone())
                .or_insert_with(|| json!({}));
            entry[c.extractor.as_str()] = json!({
                "finished": c.tracked.len(),
                "frames_lost": c.tracked.iter().map(|t| t.2).collect::<Vec<_>>(),
                "crashed": c.crashed.iter().map(|(r, e)| json!({"run": r, "error": e}))
                    .collect::<Vec<_>>(),
            });
        }
        json!({"align": self.align, "runs": self.runs, "extractors": self.extractors,
               "sequences": seqs, "run_status": status})
    }

    /// Cells whose runs crashed or lost frames, one line each (`table2.md`).
    fn status_lines(&self) -> Vec<String> {
        self.cells
            .iter()
            .filter(|c| !c.crashed.is_empty() || c.tracked.iter().any(|t| t.2 > 0))
            .map(|c| {
                let lost: Vec<String> = c.tracked.iter().map(|t| t.2.to_string()).collect();
                let frames = c.tracked.first().map_or(0, |t| t.1);
                let mut line = format!(
                    "- {} / {}: {} of {} runs finished; frames lost per run (of {frames}): {}",
                    c.sequence,
                    c.extractor,
                    c.tracked.len(),
                    self.runs,
                    if lost.is_empty() {
                        "–".into()
                    } else {
                        lost.join(", ")
                    }
                );
                for (r, e) in &c.crashed {
                    line.push_str(&format!("; run {r} crashed: {e}"));
                }
                line
            })
            .collect()
    }

    /// `table2.md`.
    pub fn to_markdown(&self) -> String {
        let mut s = format!(
            "Per sequence: mean ± std over {} runs of each run's mean error (translation, m; \
             {} alignment; RPE δ = 1 frame), and the Kruskal–Wallis p-value between the \
             extractors.\n\n| sequence | metric |",
            self.runs, self.align
        );
        for e in &self.extractors {
            s.push_str(&format!(" {e} |"));
        }
        s.push_str(" p |\n|---|---|");
        s.push_str(&"---|".repeat(self.extractors.len() + 1));
        s.push('\n');
        for r in &self.rows {
            s.push_str(&format!("| {} | {} |", r.sequence, r.metric.to_uppercase()));
            for e in &self.extractors {
                match r.groups.iter().find(|g| &g.name == e) {
                    Some(g) => s.push_str(&format!(" {:.4} ± {:.4} |", g.mean, g.std)),
                    None => s.push_str(" – (every run crashed) |"),
                }
            }
            match r.p_value {
                Some(p) => s.push_str(&format!(" {p:.3e} |\n")),
                None => s.push_str(" – |\n"),
            }
        }
        let status = self.status_lines();
        if status.is_empty() {
            s.push_str("\nEvery run finished and lost no frame.\n");
        } else {
            s.push_str(
                "\nRuns that crashed or lost frames (means are over the finished runs):\n\n",
            );
            s.push_str(&(status.join("\n") + "\n"));
        }
        s
    }

    /// `table2.csv`.
    pub fn to_csv(&self) -> String {
        let mut s = String::from("sequence,metric,extractor,n,mean,std,p_value,runs\n");
        for r in &self.rows {
            for g in &r.groups {
                let runs: Vec<String> = g.runs.iter().map(|v| format!("{v:.17e}")).collect();
                s.push_str(&format!(
                    "{},{},{},{},{:.17e},{:.17e},{},{}\n",
                    r.sequence,
                    r.metric,
                    g.name,
                    g.runs.len(),
                    g.mean,
                    g.std,
                    r.p_value.map(|p| format!("{p:.17e}")).unwrap_or_default(),
                    runs.join(";")
                ));
            }
        }
        s
    }
}

/// Writes the table files (`table2.md`, `table2.csv`, `table2.json`) and the box plots
/// (`plots/SEQ_METRIC.png`) into the experiment folder.
pub fn write_report(dir: &Path, table: &Table) -> Result<()> {
    // Atomic: a run killed while writing leaves the previous table, never part of one.
    let w = |name: &str, text: String| -> Result<()> {
        crate::run::write_atomic(&dir.join(name), &text)
    };
    w("table2.md", table.to_markdown())?;
    w("table2.csv", table.to_csv())?;
    let j = table.to_json();
    w("table2.json", serde_json::to_string_pretty(&j)? + "\n")?;
    let plots = dir.join("plots");
    std::fs::create_dir_all(&plots)
        .with_context(|| format!("cannot create {}", plots.display()))?;
    for r in &table.rows {
        let data: Vec<(String, Vec<f64>)> = r
            .groups
            .iter()
            .map(|g| (g.name.clone(), g.runs.clone()))
            .collect();
        let title = match r.p_value {
            Some(p) => format!(
                "{} {}: per-run mean ({} aligned), Kruskal-Wallis p = {p:.3e}",
                r.sequence,
                r.metric.to_uppercase(),
                table.align
            ),
            None => format!(
                "{} {}: per-run mean ({} aligned)",
                r.sequence,
                r.metric.to_uppercase(),
                table.align
            ),
        };
        let path = plots.join(format!("{}_{}.png", r.sequence, r.metric));
        plot::plot_box(
            &path,
            &data,
            &format!("{} mean [m]", r.metric.to_uppercase()),
            &title,
        )?;
    }
    Ok(())
}

/// The SLAM validation of int8 scales from an experiment's `table2.json`: for every sequence
/// where both extractors ran, the per-run mean APE of `bf16` (the float runs) and of `int8`
/// (the same runs with `--precision int8`) and the frames each lost
/// ([`ssp_features::int8::SlamValidation`]). `command` says how the table was made.
pub fn int8_validation_from_table(
    table_path: &Path,
    bf16: &str,
    int8: &str,
    command: &str,
) -> Result<ssp_features::int8::SlamValidation> {
    use ssp_features::int8::{SlamValidation, ValidationSequence};
    let text = std::fs::read_to_string(table_path)
        .with_context(|| format!("cannot read {}", table_path.display()))?;
    let t: serde_json::Value = serde_json::from_str(&text)
        .with_context(|| format!("{}: not an experiment table", table_path.display()))?;
    let Some(seqs) = t["sequences"].as_object() else {
        bail!("{}: no `sequences` object", table_path.display());
    };
    let runs = |seq: &serde_json::Value, ex: &str| -> Option<Vec<f64>> {
        seq["ape"][ex]["runs"]
            .as_array()
            .map(|a| a.iter().filter_map(|v| v.as_f64()).collect())
    };
    let lost = |name: &str, ex: &str| -> usize {
        t["run_status"][name][ex]["frames_lost"]
            .as_array()
            .map_or(0, |a| {
                a.iter().filter_map(|v| v.as_u64()).sum::<u64>() as usize
            })
    };
    let mut sequences = Vec::new();
    for (name, seq) in seqs {
        let (Some(b), Some(i)) = (runs(seq, bf16), runs(seq, int8)) else {
            continue;
        };
        sequences.push(ValidationSequence {
            name: name.clone(),
            bf16_ate_m: b,
            int8_ate_m: i,
            int8_frames_lost: lost(name, int8),
            bf16_frames_lost: lost(name, bf16),
        });
    }
    if sequences.is_empty() {
        bail!(
            "{}: no sequence has runs of both '{bf16}' and '{int8}'",
            table_path.display()
        );
    }
    Ok(SlamValidation {
        command: command.into(),
        table: table_path.display().to_string(),
        sequences,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recipe_paths_defaults_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r.toml");
        std::fs::write(
            &p,
            "[[sequence]]\nname = \"00\"\npath = \"seq/00\"\n[[extractor]]\nname = \"orb\"\n\
             arch = \"orb\"\n",
        )
        .unwrap();
        let r = Recipe::read(&p).unwrap();
        let base = std::fs::canonicalize(dir.path()).unwrap();
        assert_eq!(r.runs, DEFAULT_RUNS);
        assert_eq!(r.align, "sim3");
        assert_eq!(r.out, Some(base.join("r")));
        assert_eq!(r.sequences[0].path, base.join("seq/00"));
        let js = jobs(&r, &base.join("r")).unwrap();
        assert_eq!(js.len(), 3);
        assert_eq!(js[2].dir, base.join("r/runs/00/orb/2"));
        let argv = job_argv(&js[2]);
        let seed = argv.iter().position(|a| a == "--seed").unwrap();
        assert_eq!(argv[seed + 1], "2");
        assert_eq!(&argv[..2], ["-q", "run"]);

        std::fs::write(&p, "runs = 2\n[[sequence]]\nname = \"a b\"\npath = \"x\"\n[[extractor]]\nname = \"orb\"\narch = \"orb\"\n").unwrap();
        let e = crate::error_chain(&Recipe::read(&p).unwrap_err());
        assert!(e.contains("'a b'"), "{e}");
        std::fs::write(&p, "runs = 2\nsequences = 3\n").unwrap();
        let e = crate::error_chain(&Recipe::read(&p).unwrap_err());
        assert!(e.contains("r.toml"), "{e}");
        std::fs::write(&p, "[[sequence]]\nname = \"00\"\npath = \"x\"\n[[extractor]]\nname = \"surf\"\narch = \"surf\"\n").unwrap();
        let e = crate::error_chain(&Recipe::read(&p).unwrap_err());
        assert!(e.contains("'surf'") && e.contains("r.toml"), "{e}");
    }

    #[test]
    fn a_recipe_runs_its_sequences_in_the_mode_it_names() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r.toml");
        std::fs::write(
            &p,
            "runs = 1\nmode = \"mono\"\n[[sequence]]\nname = \"00\"\npath = \"s\"\n\
             [[sequence]]\nname = \"00-stereo\"\npath = \"s\"\nmode = \"stereo\"\n\
             [[extractor]]\nname = \"orb\"\narch = \"orb\"\n",
        )
        .unwrap();
        let r = Recipe::read(&p).unwrap();
        assert_eq!(r.mode, Mode::Mono);
        let js = jobs(&r, dir.path()).unwrap();
        assert_eq!(js[0].spec.mode, Mode::Mono);
        assert_eq!(js[1].spec.mode, Mode::Stereo);
        let argv = job_argv(&js[0]);
        let m = argv.iter().position(|a| a == "--mode").unwrap();
        assert_eq!(argv[m + 1], "mono");
        assert!(!job_argv(&js[1]).contains(&"--mode".to_string()));
        // Without `mode` every sequence is stereo; an unknown mode names the recipe.
        std::fs::write(&p, "[[sequence]]\nname = \"00\"\npath = \"s\"\n[[extractor]]\nname = \"orb\"\narch = \"orb\"\n").unwrap();
        assert_eq!(Recipe::read(&p).unwrap().mode, Mode::Stereo);
        std::fs::write(&p, "mode = \"rgbd\"\n[[sequence]]\nname = \"00\"\npath = \"s\"\n[[extractor]]\nname = \"orb\"\narch = \"orb\"\n").unwrap();
        let e = crate::error_chain(&Recipe::read(&p).unwrap_err());
        assert!(e.contains("r.toml") && e.contains("rgbd"), "{e}");
    }

    #[test]
    fn a_synth_sequence_is_rendered_once_and_bad_entries_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r.toml");
        let synth = "synth = { preset = \"tiny\", frames = 3, procedural_textures = true }";
        std::fs::write(
            &p,
            format!(
                "runs = 1\n[[sequence]]\nname = \"a\"\n{synth}\n[[sequence]]\nname = \"b\"\n\
                 mode = \"mono\"\n{synth}\n[[extractor]]\nname = \"orb\"\narch = \"orb\"\n"
            ),
        )
        .unwrap();
        let mut r = Recipe::read(&p).unwrap();
        let out = dir.path().join("out");
        render_sequences(&mut r, &out).unwrap();
        check_inputs(&r).unwrap();
        // Both entries share one render, in the KITTI layout, with its poses as ground truth.
        assert_eq!(r.sequences[0].path, r.sequences[1].path);
        let renders = std::fs::read_dir(out.join("synth")).unwrap().count();
        assert_eq!(renders, 1);
        let seq = ssp_datasets::kitti::KittiSequence::open(
            &r.sequences[0].path,
            r.sequences[0].gt.as_deref(),
        )
        .unwrap();
        assert_eq!(seq.len(), 3);
        assert_eq!(seq.ground_truth.map(|g| g.len()), Some(3));
        // A second call reuses the complete render.
        let first = std::fs::metadata(r.sequences[0].path.join("times.txt"))
            .unwrap()
            .modified()
            .unwrap();
        let mut again = Recipe::read(&p).unwrap();
        render_sequences(&mut again, &out).unwrap();
        let second = std::fs::metadata(again.sequences[0].path.join("times.txt"))
            .unwrap()
            .modified()
            .unwrap();
        assert_eq!(first, second);

        let bad = |body: &str, needles: &[&str]| {
            std::fs::write(&p, body).unwrap();
            let e = crate::error_chain(&Recipe::read(&p).unwrap_err());
            assert!(needles.iter().all(|n| e.contains(n)), "{e}");
        };
        let ex = "[[extractor]]\nname = \"orb\"\narch = \"orb\"\n";
        bad(
            &format!("[[sequence]]\nname = \"s\"\n{ex}"),
            &["r.toml", "'s'", "needs a path or a synth table"],
        );
        bad(
            &format!("[[sequence]]\nname = \"s\"\npath = \"x\"\n{synth}\n{ex}"),
            &["'s'", "both a path and a synth table"],
        );
        bad(
            &format!("[[sequence]]\nname = \"s\"\nsynth = {{ preset = \"kitti99\" }}\n{ex}"),
            &["'s'", "kitti99", "kitti06"],
        );
        // A missing sequence folder or weights file fails before any run, naming the entry.
        std::fs::write(
            &p,
            format!("[[sequence]]\nname = \"gone\"\npath = \"nowhere\"\n{ex}"),
        )
        .unwrap();
        let e = crate::error_chain(&check_inputs(&Recipe::read(&p).unwrap()).unwrap_err());
        assert!(e.contains("'gone'") && e.contains("nowhere"), "{e}");
        let mut r = Recipe::read(&p).unwrap();
        r.sequences = again.sequences.clone();
        r.extractors[0].weights = Some(dir.path().join("no.safetensors"));
        let e = crate::error_chain(&check_inputs(&r).unwrap_err());
        assert!(e.contains("'orb'") && e.contains("no.safetensors"), "{e}");
    }

    #[test]
    fn recipe_variables_come_from_set_then_the_environment() {
        let p = Path::new("r.toml");
        let vars = vec![("ROOT".to_string(), "/data/kitti".to_string())];
        let t = expand_variables(
            p,
            "# ${NOT_SET} in a comment\npath = \"${ROOT}/sequences/00\"\n",
            &vars,
        )
        .unwrap();
        assert_eq!(
            t,
            "# ${NOT_SET} in a comment\npath = \"/data/kitti/sequences/00\"\n"
        );
        // The last --set wins; the environment comes after.
        let two = vec![
            ("ROOT".to_string(), "/a".to_string()),
            ("ROOT".to_string(), "/b".to_string()),
        ];
        assert_eq!(
            expand_variables(p, "x = \"${ROOT}\"", &two).unwrap(),
            "x = \"/b\"\n"
        );
        let home = std::env::var("PATH").unwrap();
        assert_eq!(
            expand_variables(p, "x = \"${PATH}\"", &[]).unwrap(),
            format!("x = \"{home}\"\n")
        );
        let e = crate::error_chain(
            &expand_variables(p, "a = 1\nx = \"${SSP_SURELY_UNSET_VAR}\"", &[]).unwrap_err(),
        );
        assert!(
            e.contains("r.toml:2") && e.contains("--set SSP_SURELY_UNSET_VAR=VALUE"),
            "{e}"
        );
        let e = crate::error_chain(&expand_variables(p, "x = \"${ROOT\"", &vars).unwrap_err());
        assert!(e.contains("unclosed"), "{e}");
        let q = vec![("ROOT".to_string(), "a\"b".to_string())];
        assert!(expand_variables(p, "x = \"${ROOT}\"", &q).is_err());
    }

    #[test]
    fn the_shipped_recipes_read_and_name_what_is_missing() {
        let dir = ssp_testdata::repo_root().join("configs/experiments");
        let vars = vec![("KITTI_ROOT".to_string(), "/nowhere/kitti".to_string())];
        let kitti = Recipe::read_with(&dir.join("table2-kitti.toml"), &vars).unwrap();
        assert_eq!(kitti.mode, Mode::Mono);
        assert_eq!(kitti.trajectory, EvaluatedTrajectory::Keyframes);
        assert_eq!((kitti.runs, kitti.align.as_str()), (10, "sim3"));
        assert_eq!(kitti.sequences.len(), 11);
        assert_eq!(
            kitti.sequences[3].path,
            PathBuf::from("/nowhere/kitti/sequences/03")
        );
        assert!(kitti.sequences[3]
            .config
            .as_ref()
            .unwrap()
            .ends_with("configs/experiments/../KITTI03.toml"));
        let names: Vec<&str> = kitti.extractors.iter().map(|e| e.name.as_str()).collect();
        assert_eq!(names, ["orb", "sp", "ssp"]);
        // A root that does not hold the sequences fails before any run, naming the first.
        let e = crate::error_chain(&check_inputs(&kitti).unwrap_err());
        assert!(
            e.contains("sequence '00'") && e.contains("/nowhere/kitti"),
            "{e}"
        );
        let synthetic = Recipe::read(&dir.join("table2-synthetic.toml")).unwrap();
        assert_eq!(synthetic.sequences.len(), 4);
        assert!(synthetic.sequences.iter().all(|s| s.synth.is_some()));
        let modes: Vec<Mode> = synthetic
            .sequences
            .iter()
            .map(|s| s.mode.unwrap_or(synthetic.mode))
            .collect();
        assert_eq!(modes, [Mode::Mono, Mode::Mono, Mode::Stereo, Mode::Stereo]);
        assert_eq!(synthetic.extractors.len(), 4);
    }

    #[test]
    fn the_int8_validation_recipe_jitters_thresholds_and_its_table_makes_the_record() {
        let dir = ssp_testdata::repo_root().join("configs/experiments");
        let r = Recipe::read(&dir.join("int8-validation.toml")).unwrap();
        assert!(r.deterministic && r.runs == 3 && r.threshold_jitter == [1.0, 0.9, 1.1]);
        let names: Vec<&str> = r.sequences.iter().map(|s| s.name.as_str()).collect();
        assert_eq!(names, ["kitti00-stereo", "demo-stereo", "kitti-raw-mono"]);
        let out = tempfile::tempdir().unwrap();
        let js = jobs(&r, out.path()).unwrap();
        // 3 sequences x 2 extractors x 3 runs; repetition r at jitter[r], int8 allowed to run.
        assert_eq!(js.len(), 18);
        let factors: Vec<f32> = js[..3].iter().map(|j| j.spec.threshold_factor).collect();
        assert_eq!(factors, [1.0, 0.9, 1.1]);
        assert_eq!(js[0].spec.precision, "bf16");
        assert!(!js[0].spec.allow_unvalidated_int8);
        let int8 = &js[3];
        assert_eq!(int8.spec.precision, "int8");
        assert!(int8.spec.allow_unvalidated_int8);
        let argv = job_argv(&js[4]);
        let f = argv
            .iter()
            .position(|a| a == "--detection-threshold-factor")
            .unwrap();
        assert_eq!(argv[f + 1], "0.9");
        assert!(argv.contains(&"--allow-unvalidated-int8".to_string()));
        // ORB ignores the jitter; a factor that is not positive names the recipe.
        let p = out.path().join("r.toml");
        std::fs::write(&p, "runs = 2\nthreshold_jitter = [1.0, 1.2]\n[[sequence]]\nname = \"00\"\npath = \"s\"\n[[extractor]]\nname = \"orb\"\narch = \"orb\"\n").unwrap();
        let js = jobs(&Recipe::read(&p).unwrap(), out.path()).unwrap();
        assert!(js.iter().all(|j| j.spec.threshold_factor == 1.0));
        std::fs::write(&p, "threshold_jitter = [0.0]\n[[sequence]]\nname = \"00\"\npath = \"s\"\n[[extractor]]\nname = \"orb\"\narch = \"orb\"\n").unwrap();
        let e = crate::error_chain(&Recipe::read(&p).unwrap_err());
        assert!(
            e.contains("r.toml") && e.contains("threshold_jitter"),
            "{e}"
        );
        // The record from a table: per sequence both precisions' runs and frames lost.
        let table = out.path().join("table2.json");
        std::fs::write(
            &table,
            serde_json::json!({
                "sequences": {
                    "a": {"ape": {"bf16": {"runs": [0.2, 0.1]}, "int8": {"runs": [0.2, 0.2]}}},
                    "b": {"ape": {"bf16": {"runs": [1.0]}}}
                },
                "run_status": {"a": {"int8": {"frames_lost": [0, 2]}, "bf16": {"frames_lost": [0, 0]}}}
            })
            .to_string(),
        )
        .unwrap();
        let v = int8_validation_from_table(&table, "bf16", "int8", "cmd").unwrap();
        assert_eq!(v.sequences.len(), 1);
        let a = &v.sequences[0];
        assert_eq!((a.int8_frames_lost, a.bf16_frames_lost), (2, 0));
        assert!((a.ratio() - 4.0 / 3.0).abs() < 1e-12);
        assert!(v.verdict().unwrap_err().contains("lost 2"));
        let e = crate::error_chain(
            &int8_validation_from_table(&table, "bf16", "fp8", "c").unwrap_err(),
        );
        assert!(e.contains("fp8") && e.contains("table2.json"), "{e}");
    }

    /// A run whose `stats.json` says `failed` (written by `ssp run` on an error part-way, as
    /// a Slurm task leaves it) is a crashed run, with its reason, not a finished one.
    #[test]
    fn a_run_that_failed_part_way_counts_as_crashed() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::write(d.join("stats.json"), r#"{"status": "ok", "warnings": []}"#).unwrap();
        assert_eq!(crashed(d), None);
        assert!(finished(d));
        std::fs::write(
            d.join("stats.json"),
            r#"{"status": "failed", "warnings": ["s: the run failed after 12 frames: disk"]}"#,
        )
        .unwrap();
        assert_eq!(
            crashed(d).as_deref(),
            Some("s: the run failed after 12 frames: disk")
        );
        assert!(finished(d));
    }

    #[test]
    fn collect_names_each_cell_with_missing_runs_and_why() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r.toml");
        std::fs::write(
            &p,
            "runs = 3\n[[sequence]]\nname = \"00\"\npath = \"s\"\n[[extractor]]\n\
             name = \"orb\"\narch = \"orb\"\n",
        )
        .unwrap();
        let r = Recipe::read(&p).unwrap();
        let out = dir.path().join("out");
        write_recipe(&r, &out).unwrap();
        let run = |i: usize| run_dir(&out, "00", "orb", i);
        std::fs::create_dir_all(run(0)).unwrap();
        std::fs::write(run(0).join("stats.json"), "{}").unwrap();
        std::fs::create_dir_all(run(1)).unwrap();
        std::fs::write(
            run(1).join("run.log"),
            "tracking...\nerror: frame 7: bad PNG\n",
        )
        .unwrap();
        let e = crate::error_chain(&collect(&out).unwrap_err());
        assert!(
            e.contains("sequence '00', extractor 'orb': 1 of 3 finished")
                && e.contains("run 1 (run.log: error: frame 7: bad PNG)")
                && e.contains("run 2 (not started)"),
            "{e}"
        );
    }

    #[test]
    fn shell_quoting() {
        assert_eq!(shell_quote("/a/b-c_d.txt"), "/a/b-c_d.txt");
        assert_eq!(shell_quote("a b"), "'a b'");
        assert_eq!(shell_quote("it's"), "'it'\\''s'");
    }
}
