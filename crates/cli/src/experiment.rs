//! `ssp experiment`: repeated SLAM runs over a grid (sequences × extractors × N repetitions)
//! and the Semantic SuperPoint paper's Table II from them; the clap layer over
//! [`ssp_app::experiment`] (recipe format, folder layout and statistics are documented there).
//!
//! ```text
//! ssp experiment RECIPE.toml [--jobs J] [--out DIR] [--emit slurm] [--set NAME=VALUE] [--json]
//! ssp experiment collect DIR [--json]
//! ```

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use ssp_app::experiment::{
    collect, run_experiment, write_report, ExperimentOptions, ExperimentOutcome,
    ExperimentProgress, Table,
};
use std::path::{Path, PathBuf};

/// `ssp experiment`.
#[derive(Debug, Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct ExperimentArgs {
    #[command(subcommand)]
    pub command: Option<ExperimentCommand>,
    /// The recipe (TOML).
    #[arg(required = true)]
    pub recipe: Option<PathBuf>,
    /// Runs in parallel (default: the recipe's `jobs`, else 1).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Output folder (default: the recipe's `out`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Write a job script for a cluster instead of running locally.
    #[arg(long, value_enum)]
    pub emit: Option<Emit>,
    /// Print the table as JSON on stdout.
    #[arg(long)]
    pub json: bool,
    /// A value for the recipe's `${NAME}` (repeatable; the environment variable NAME
    /// otherwise), e.g. `--set KITTI_ROOT=/data/kitti/dataset`.
    #[arg(long = "set", value_name = "NAME=VALUE", value_parser = parse_var)]
    pub vars: Vec<(String, String)>,
    /// With --emit slurm: the partition the jobs go to (default: the cluster's default).
    #[arg(long, value_name = "NAME")]
    pub slurm_partition: Option<String>,
    /// With --emit slurm: the account the jobs are charged to.
    #[arg(long, value_name = "NAME")]
    pub slurm_account: Option<String>,
    /// With --emit slurm: the time limit of each run, e.g. 02:00:00.
    #[arg(long, value_name = "TIME")]
    pub slurm_time: Option<String>,
    /// With --emit slurm: CPUs per run (default 2: tracking and local mapping).
    #[arg(long, value_name = "N")]
    pub slurm_cpus: Option<usize>,
    /// With --emit slurm: an environment module each task loads first (repeatable).
    #[arg(long, value_name = "MODULE")]
    pub slurm_module: Vec<String>,
}

fn parse_var(s: &str) -> std::result::Result<(String, String), String> {
    match s.split_once('=') {
        Some((k, v)) if !k.is_empty() => Ok((k.to_string(), v.to_string())),
        _ => Err(format!("{s:?}: expected NAME=VALUE")),
    }
}

/// Subcommands of `ssp experiment`.
#[derive(Debug, Subcommand)]
pub enum ExperimentCommand {
    /// Build the table from the finished runs of an experiment folder.
    Collect(CollectArgs),
}

/// `ssp experiment collect`.
#[derive(Debug, Args)]
pub struct CollectArgs {
    /// Experiment folder (holds recipe.toml and runs/).
    pub dir: PathBuf,
    /// Print the table as JSON on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Job scripts `--emit` can write.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Emit {
    /// A Slurm job array plus a collection job.
    Slurm,
}

/// A progress bar over the runs, with an ETA.
struct Bar(ProgressBar);

impl ExperimentProgress for Bar {
    fn start(&self, todo: usize, total: usize) {
        self.0.set_length(todo as u64);
        if total > todo {
            self.0
                .println(format!("{} finished runs kept", total - todo));
        }
    }
    fn run_started(&self, dir: &Path) {
        self.0.set_message(dir.display().to_string());
    }
    fn run_done(&self, _dir: &Path) {
        self.0.inc(1);
    }
}

/// Runs an `ssp experiment` command.
pub fn run(args: ExperimentArgs, quiet: bool) -> Result<()> {
    if let Some(ExperimentCommand::Collect(c)) = args.command {
        let table = collect(&c.dir)?;
        write_report(&c.dir, &table)?;
        return report(&c.dir, &table, c.json, quiet);
    }
    let Some(recipe_path) = args.recipe else {
        bail!("ssp experiment needs RECIPE.toml (or `collect DIR`)");
    };
    let options = ExperimentOptions {
        jobs: args.jobs,
        out: args.out,
        emit: args
            .emit
            .map(|Emit::Slurm| ssp_app::experiment::Emit::Slurm),
        vars: args.vars,
        slurm: ssp_app::experiment::SlurmOptions {
            partition: args.slurm_partition,
            account: args.slurm_account,
            time: args.slurm_time,
            cpus_per_task: args.slurm_cpus,
            modules: args.slurm_module,
        },
    };
    let exe = std::env::current_exe().context("cannot locate the ssp binary")?;
    let bar = if quiet || args.json {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(0)
    };
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} runs eta {eta} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let progress = Bar(bar);
    let outcome = run_experiment(&recipe_path, &options, &exe, &progress);
    progress.0.finish_and_clear();
    match outcome? {
        ExperimentOutcome::Emitted { dir, runs } => {
            if !quiet {
                println!(
                    "{runs} runs written to {}; submit with `bash {}`; the table then comes from \
                     `ssp experiment collect {}`",
                    dir.join("slurm/jobs.txt").display(),
                    dir.join("slurm/submit.sh").display(),
                    dir.display()
                );
            }
            Ok(())
        }
        ExperimentOutcome::Table { dir, table, .. } => report(&dir, &table, args.json, quiet),
    }
}

/// Prints the table (or its JSON) that [`write_report`] wrote.
fn report(dir: &Path, table: &Table, json_out: bool, quiet: bool) -> Result<()> {
    if json_out {
        println!("{}", table.to_json());
    } else if !quiet {
        println!("{}", table.to_markdown());
        println!(
            "table: {}, {}, {}; box plots in {}",
            dir.join("table2.md").display(),
            dir.join("table2.csv").display(),
            dir.join("table2.json").display(),
            dir.join("plots").display()
        );
    }
    Ok(())
}
