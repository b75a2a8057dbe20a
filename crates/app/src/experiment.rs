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
//! config = "configs/synthetic.toml"   # optional, for every sequence
//! align = "sim3"             # alignment of each run before APE / RPE (the paper: sim3)
//! [[sequence]]
//! name = "00"
//! path = "datasets/synth/sequences/00"
//! gt = "datasets/synth/poses/00.txt"  # optional: the layout's poses file
//! config = "..."                      # optional, overrides the recipe's
//! [[extractor]]
//! name = "orb"
//! arch = "orb"
//! [[extractor]]
//! name = "sp-v1"
//! arch = "sp-v1"
//! weights = "..."   # optional
//! top_k = 1000      # optional
//! config = "..."    # optional, overrides the sequence's and the recipe's
//! ```
//! Relative paths are relative to the recipe's folder.
//!
//! Layout of `OUT/`: `recipe.toml` (the recipe with absolute paths, which `collect` reads),
//! `runs/SEQ/EXTRACTOR/R/` (one `ssp run` output folder each, plus `run.log`; a run is
//! finished when its `stats.json` exists, which `ssp run` writes last and atomically, so an
//! interrupted experiment resumes where it stopped), and the table: `table2.md`, `table2.csv`,
//! `table2.json`, `plots/SEQ_ape.png`, `plots/SEQ_rpe.png`.
//!
//! The statistics are `ssp eval compare`'s ([`ssp_eval::compare`]): per run the mean APE
//! (translation, after the recipe's alignment of the KITTI trajectory onto the ground truth) or
//! the mean RPE (δ = 1 frame, translation), then per extractor the mean ± population std over
//! the runs, and per sequence the Kruskal–Wallis p-value between the extractors (null with one
//! extractor, or when every value is tied). `table2.json`:
//! `{"align", "runs", "sequences": {SEQ: {"ape": {EXTRACTOR: {"runs": [...], "mean", "std",
//! "p_value"}}, "rpe": {...}}}}` — each inner object exactly what `ssp eval compare --json`
//! prints for the same runs.
//!
//! `--emit slurm` writes `OUT/slurm/jobs.txt` (one `ssp run` command line per run),
//! `array.sbatch` (a job array over those lines), `collect.sbatch` (`ssp experiment collect
//! OUT`) and `submit.sh` (submits the array, then the collection with `afterok`), instead of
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
use crate::run::{run_sequence, RunSpec, Silent};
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
    /// Sequence folder.
    pub path: PathBuf,
    /// Ground-truth poses (default: the layout's).
    pub gt: Option<PathBuf>,
    /// Run config for this sequence.
    pub config: Option<PathBuf>,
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
    /// Run config for every sequence.
    pub config: Option<PathBuf>,
    /// Alignment before APE/RPE.
    #[serde(default = "default_align")]
    pub align: String,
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

impl Recipe {
    /// Reads a recipe and makes its paths absolute (relative to the recipe's folder).
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read recipe {}", path.display()))?;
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
            s.path = absolute(&base, &s.path);
            s.gt = s.gt.as_ref().map(|g| absolute(&base, g));
            s.config = s.config.as_ref().map(|c| absolute(&base, c));
        }
        for e in &mut r.extractors {
            e.weights = e.weights.as_ref().map(|w| absolute(&base, w));
            e.config = e.config.as_ref().map(|c| absolute(&base, c));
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
                spec.config = e
                    .config
                    .as_ref()
                    .or(s.config.as_ref())
                    .or(recipe.config.as_ref())
                    .cloned();
                spec.gt = s.gt.clone();
                spec.deterministic = recipe.deterministic;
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

fn finished(dir: &Path) -> bool {
    dir.join("stats.json").is_file()
}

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
    match result {
        Ok(_) if finished(&job.dir) => Ok(()),
        Ok(_) => bail!("{}: no stats.json after the run", job.dir.display()),
        Err(e) => Err(e).with_context(|| format!("{} failed", job.dir.display())),
    }
}

fn write_recipe(recipe: &Recipe, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let text = toml::to_string(recipe).context("cannot serialise the recipe")?;
    std::fs::write(out.join("recipe.toml"), text)
        .with_context(|| format!("cannot write {}", out.join("recipe.toml").display()))
}

fn emit_slurm(recipe: &Recipe, out: &Path, all: &[RunJob], jobs: usize, exe: &Path) -> Result<()> {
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
         set -euo pipefail\n\
         line=$(sed -n \"$((SLURM_ARRAY_TASK_ID + 1))p\" {jobs_txt})\n\
         out=$(printf '%s\\n' \"$line\" | sed -E 's/.* --out ([^ ]+).*/\\1/')\n\
         if [ -f \"$out/stats.json\" ]; then echo \"finished: $out\"; exit 0; fi\n\
         mkdir -p \"$out\"\n\
         eval \"$line\" > \"$out/run.log\" 2>&1\n",
        name = recipe.name,
        n = all.len(),
        last = all.len().saturating_sub(1),
        cpus = SLURM_CPUS_PER_TASK,
        logs = q(&dir.join("logs")),
        jobs_txt = q(&dir.join("jobs.txt")),
    );
    std::fs::write(dir.join("array.sbatch"), array)?;
    let collect = format!(
        "#!/bin/bash\n\
         #SBATCH --job-name=ssp-{name}-collect\n\
         #SBATCH --output={logs}/collect.out\n\
         set -euo pipefail\n\
         {exe} experiment collect {out}\n",
        name = recipe.name,
        logs = q(&dir.join("logs")),
        exe = q(exe),
        out = q(out),
    );
    std::fs::write(dir.join("collect.sbatch"), collect)?;
    let submit = format!(
        "#!/bin/bash\n\
         # Submits the runs, then the table once every run succeeded.\n\
         set -euo pipefail\n\
         array=$(sbatch --parsable {array})\n\
         sbatch --dependency=afterok:\"$array\" {collect}\n",
        array = q(&dir.join("array.sbatch")),
        collect = q(&dir.join("collect.sbatch")),
    );
    std::fs::write(dir.join("submit.sh"), submit)?;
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
    let mut recipe = Recipe::read(recipe_path)?;
    if let Some(o) = &options.out {
        recipe.out = Some(o.clone());
    }
    let out = recipe
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from("experiment"));
    write_recipe(&recipe, &out)?;
    let all = jobs(&recipe, &out)?;
    let n_jobs = options.jobs.or(recipe.jobs).unwrap_or(DEFAULT_JOBS).max(1);
    if options.emit == Some(Emit::Slurm) {
        emit_slurm(&recipe, &out, &all, n_jobs, exe)?;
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
        bail!(
            "{} of {} runs failed (finished runs are kept; rerun to resume):\n  {}",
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
    let missing: Vec<String> = jobs(&recipe, dir)?
        .iter()
        .filter(|j| !finished(&j.dir))
        .map(|j| j.dir.display().to_string())
        .collect();
    if !missing.is_empty() {
        bail!(
            "{}: {} runs are not finished (no stats.json): {}",
            dir.display(),
            missing.len(),
            missing.join(", ")
        );
    }
    let load = LoadOptions::default();
    let mut rows = Vec::new();
    for s in &recipe.sequences {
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
                let files: Vec<PathBuf> = (0..recipe.runs)
                    .map(|r| run_dir(dir, &s.name, &e.name, r).join("trajectory.txt"))
                    .collect();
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
    Ok(Table {
        align: recipe.align.clone(),
        runs: recipe.runs,
        extractors: recipe.extractors.iter().map(|e| e.name.clone()).collect(),
        rows,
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
        json!({"align": self.align, "runs": self.runs, "extractors": self.extractors,
               "sequences": seqs})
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
            for g in &r.groups {
                s.push_str(&format!(" {:.4} ± {:.4} |", g.mean, g.std));
            }
            match r.p_value {
                Some(p) => s.push_str(&format!(" {p:.3e} |\n")),
                None => s.push_str(" – |\n"),
            }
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
    let w = |name: &str, text: String| -> Result<()> {
        let p = dir.join(name);
        std::fs::write(&p, text).with_context(|| format!("cannot write {}", p.display()))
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
    fn shell_quoting() {
        assert_eq!(shell_quote("/a/b-c_d.txt"), "/a/b-c_d.txt");
        assert_eq!(shell_quote("a b"), "'a b'");
        assert_eq!(shell_quote("it's"), "'it'\\''s'");
    }
}
