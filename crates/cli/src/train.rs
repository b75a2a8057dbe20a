//! `ssp train`: the training pipeline of `ssp-train` (Synthetic Shapes preview, MagicPoint,
//! homographic-adaptation label export, joint sp / ssp training). Recipes live in
//! `configs/train/`; paths inside them are relative to the working directory (run from the
//! project root).

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use ssp_train::recipe::{Recipe, Stage};
use ssp_train::runner::{RunOptions, RunSummary};

/// `ssp train` subcommands.
#[derive(Debug, Subcommand)]
pub enum TrainCommand {
    /// Write Synthetic Shapes samples (raw and augmented) with their labels drawn.
    ShapesPreview(PreviewArgs),
    /// Train MagicPoint on Synthetic Shapes.
    Magicpoint(RunArgs),
    /// Homographic adaptation: pseudo ground-truth keypoints for a folder of images.
    ExportLabels(RunArgs),
    /// Joint sp / ssp training with multi-task balancing.
    Joint(RunArgs),
}

/// Options of `shapes-preview`.
#[derive(Debug, Args)]
pub struct PreviewArgs {
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Recipe whose `[shapes]` section is used (defaults otherwise).
    #[arg(long)]
    pub recipe: Option<PathBuf>,
    /// Samples per primitive.
    #[arg(long, default_value_t = 4)]
    pub count: usize,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Pixel magnification of the written PNGs.
    #[arg(long, default_value_t = 3)]
    pub scale: usize,
}

/// Options of a training stage.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// Recipe (TOML, see configs/train/).
    #[arg(long)]
    pub recipe: PathBuf,
    /// Output folder (checkpoint, log, plots, weights; for export-labels: the label folder,
    /// default the recipe's `export.out`).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue from the checkpoint in the output folder.
    #[arg(long)]
    pub resume: bool,
    /// Device: cpu, cuda, cuda:N (overrides the recipe).
    #[arg(long)]
    pub device: Option<String>,
    /// Total steps (overrides the recipe).
    #[arg(long)]
    pub steps: Option<u64>,
    /// libtorch threads (overrides the recipe).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Forward-pass arithmetic: f32, or bf16 (CPU mixed precision, ≈ 2x faster on AMX;
    /// overrides the recipe's `[run] precision`; magicpoint, joint and export-labels).
    #[arg(long)]
    pub precision: Option<String>,
}

fn load(args: &RunArgs, want: Stage) -> Result<(Recipe, String)> {
    let (r, h) = Recipe::load(&args.recipe)?;
    if r.stage != want {
        bail!(
            "{}: recipe is for stage {:?}, not {:?}",
            args.recipe.display(),
            r.stage,
            want
        );
    }
    Ok((r, h))
}

fn options(args: &RunArgs, quiet: bool, needs_out: bool) -> Result<RunOptions> {
    let out = match (&args.out, needs_out) {
        (Some(o), _) => o.clone(),
        (None, false) => PathBuf::new(),
        (None, true) => bail!("--out DIR is required"),
    };
    Ok(RunOptions {
        out,
        resume: args.resume,
        device: args.device.clone(),
        steps: args.steps,
        threads: args.threads,
        precision: args.precision.clone(),
        quiet,
    })
}

/// One line per finished training invocation (stdout).
fn print_summary(stage: &str, s: &RunSummary) {
    println!(
        "{stage}: step {} (from {}), loss {:.4}, {:.3} steps/s ({:.1} s in steps, {:.1} s waiting \
         for data), weights {}",
        s.step,
        s.start_step,
        s.last_loss,
        s.steps_per_second,
        s.step_seconds,
        s.data_wait_seconds,
        s.weights
            .as_ref()
            .map(|p| p.display().to_string())
            .unwrap_or_default()
    );
}

/// Runs a `ssp train` subcommand.
pub fn run(cmd: TrainCommand, quiet: bool) -> Result<()> {
    match cmd {
        TrainCommand::ShapesPreview(a) => {
            let shapes = match &a.recipe {
                Some(p) => Recipe::load(p)?.0.shapes,
                None => ssp_train::data::ShapesParams::default(),
            };
            let files = ssp_train::data::shapes_preview(&a.out, &shapes, a.seed, a.count, a.scale)
                .with_context(|| format!("writing previews to {}", a.out.display()))?;
            println!("wrote {} previews to {}", files.len(), a.out.display());
        }
        TrainCommand::Magicpoint(a) => {
            let (r, h) = load(&a, Stage::Magicpoint)?;
            let s = ssp_train::magicpoint::train(&r, &h, &options(&a, quiet, true)?)?;
            print_summary("magicpoint", &s);
        }
        TrainCommand::ExportLabels(a) => {
            let (r, _) = load(&a, Stage::ExportLabels)?;
            let s = ssp_train::export::export(&r, &options(&a, quiet, false)?)?;
            println!(
                "export-labels: {} labelled, {} already present, {} unreadable skipped",
                s.labelled, s.existing, s.skipped
            );
        }
        TrainCommand::Joint(a) => {
            let (r, h) = load(&a, Stage::Joint)?;
            let s = ssp_train::joint::train(&r, &h, &options(&a, quiet, true)?)?;
            print_summary("joint", &s);
        }
    }
    Ok(())
}
