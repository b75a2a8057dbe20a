//! `ssp`: the command-line tool of ssp-slam.
//!
//! Each subcommand lives in its own module; `main` only parses arguments, sets up logging and
//! dispatches.

use anyhow::Result;
use clap::{Parser, Subcommand};

mod eval;
mod info;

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
    /// Describe a sequence folder (KITTI odometry or KITTI raw layout).
    Info(info::InfoArgs),
    /// Trajectory evaluation: APE, RPE, KITTI devkit metrics, repeated-run comparison.
    #[command(subcommand)]
    Eval(eval::EvalCommand),
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    init_logging(cli.verbose, cli.quiet);
    let result: Result<()> = match cli.command {
        Command::Info(args) => info::run(args),
        Command::Eval(cmd) => eval::run(cmd),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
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
