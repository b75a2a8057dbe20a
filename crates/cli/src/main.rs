//! `ssp`: the command-line tool of ssp-slam.
//!
//! Each subcommand lives in its own module, a clap layer over the application library
//! (`ssp-app`) and the crates below it; `main` only parses arguments, sets up logging and
//! dispatches.

use anyhow::Result;
use clap::{Parser, Subcommand};

mod bench;
mod bench_slam;
mod demo;
mod eval;
mod experiment;
mod extract;
mod heap;
mod hpatches;
mod info;
mod recorder;
#[cfg(feature = "rerun")]
mod rerun_log;
mod run;
mod synth;
mod train;
mod view;
mod viz;
mod vocab;
mod weights;

/// ssp-slam: ORB-SLAM2-style visual SLAM with learned (Semantic) SuperPoint features.
#[derive(Debug, Parser)]
#[command(name = "ssp", version, about, long_about = None)]
struct Cli {
    /// More log output (-v info, -vv debug, -vvv trace).
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    verbose: u8,
    /// No progress bars and no log output below warnings.
    #[arg(short, long, global = true)]
    quiet: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the demo: the parts of the system end to end on the embedded defaults (demo-out/).
    Demo(demo::DemoArgs),
    /// Describe a sequence folder (KITTI odometry or KITTI raw layout).
    Info(info::InfoArgs),
    /// Trajectory evaluation: APE, RPE, KITTI devkit metrics, repeated-run comparison.
    #[command(subcommand)]
    Eval(eval::EvalCommand),
    /// Render a synthetic KITTI-format stereo sequence with ground truth (semantic, depth).
    Synth(synth::SynthArgs),
    /// Keypoints and descriptors of one image (SuperPoint, SSp, ORB, SIFT).
    Extract(extract::ExtractArgs),
    /// Import or describe network weights (safetensors with metadata).
    #[command(subcommand)]
    Weights(weights::WeightsCommand),
    /// Benchmarks (extractor speed, side by side with PyTorch).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// HPatches-style extractor evaluation (homography estimation, repeatability, MLE, NN mAP,
    /// matching score) and synthetic HPatches-format sequences.
    #[command(subcommand)]
    Hpatches(hpatches::HpatchesCommand),
    /// Bag-of-words vocabularies: build (hierarchical k-means), info, score images.
    #[command(subcommand)]
    Vocab(vocab::VocabCommand),
    /// Training: Synthetic Shapes, MagicPoint, homographic adaptation, joint sp/ssp.
    #[command(subcommand)]
    Train(train::TrainCommand),
    /// Stereo SLAM over a KITTI-format sequence: trajectory.txt, keyframes.txt, stats.json.
    Run(run::RunArgs),
    /// Repeated-run experiments: sequences × extractors × N runs, then the paper's Table II.
    Experiment(experiment::ExperimentArgs),
    /// Turn a finished run folder into a Rerun recording (needs the `rerun` feature).
    View(view::ViewArgs),
}

/// Output piped into a reader that stops early (`ssp eval ape ... | head`) ends the process
/// quietly, as it does for the Unix tools: the Rust runtime ignores SIGPIPE, so every
/// `println!` after the reader left would panic ("failed printing to stdout").
fn default_sigpipe() {
    // SAFETY: restoring a signal's default disposition at the start of `main`, before any
    // other thread exists, has no preconditions.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() -> std::process::ExitCode {
    default_sigpipe();
    heap::keep_large_blocks();
    let cli = Cli::parse();
    init_logging(cli.verbose, cli.quiet);
    let quiet = cli.quiet;
    let result = dispatch(cli.command, quiet);
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

/// Runs one parsed command.
fn dispatch(command: Command, quiet: bool) -> Result<()> {
    match command {
        Command::Demo(args) => demo::run(args, quiet),
        Command::Info(args) => info::run(args),
        Command::Eval(cmd) => eval::run(cmd),
        Command::Synth(args) => synth::run(args, quiet),
        Command::Extract(args) => extract::run(args),
        Command::Weights(cmd) => weights::run(cmd),
        Command::Bench(cmd) => bench::run(cmd),
        Command::Hpatches(cmd) => hpatches::run(cmd),
        Command::Vocab(cmd) => vocab::run(cmd, quiet),
        Command::Train(cmd) => train::run(cmd, quiet),
        Command::Run(args) => run::run(args, quiet),
        Command::Experiment(args) => experiment::run(args, quiet),
        Command::View(args) => view::run(args, quiet),
    }
}

fn init_logging(verbose: u8, quiet: bool) {
    let level = if quiet {
        "warn"
    } else {
        match verbose {
            0 => "warn",
            1 => "info",
            2 => "debug",
            _ => "trace",
        }
    };
    let filter = tracing_subscriber::EnvFilter::try_from_env("SSP_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(level));
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .init();
}
