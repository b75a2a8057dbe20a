//! `ssp demo`: the README's first command, the clap layer over [`ssp_app::demo::run_demo`]
//! (render a synthetic stereo loop, draw keypoints, stereo SLAM with the default model,
//! APE/RPE and plots, the saved map and a Rerun recording when built with the `rerun`
//! feature, the paper's Table II from its published runs, a summary), all in `demo-out/`.

use anyhow::Result;
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use ssp_app::demo::{run_demo, summary_text, DemoIo, DemoSpec};
use ssp_app::RegistryRequest;
use std::path::PathBuf;

use crate::run::CliObserver;
use crate::viz::Target;

/// Arguments of `ssp demo`.
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Output folder.
    #[arg(long, default_value = "demo-out")]
    pub out: PathBuf,
    /// The shared data folder (photos, KITTI poses, paper runs, pretrained weights) [default:
    /// $SSP_DATA_DIR, else ../shared/data here or beside the source tree].
    #[arg(long)]
    pub shared: Option<PathBuf>,
    /// Folder of model folders (default: $SSP_MODELS, beside the executable, the source tree).
    #[arg(long, value_name = "DIR")]
    pub models: Option<PathBuf>,
    /// Synthetic preset to render (it should contain a loop).
    #[arg(long, default_value = "loop")]
    pub preset: String,
    /// Frames to render.
    #[arg(long, default_value_t = 300)]
    pub frames: usize,
    /// Take every S-th pose of the preset's path.
    #[arg(long, default_value_t = 2)]
    pub stride: usize,
    /// Image width (intrinsics scale with it).
    #[arg(long, default_value_t = 620)]
    pub width: u32,
    /// Image height.
    #[arg(long, default_value_t = 188)]
    pub height: u32,
    /// Print the summary as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

/// Runs the demo.
pub fn run(args: DemoArgs, quiet: bool) -> Result<()> {
    let talk = !quiet && !args.json;
    let rerun_built = cfg!(feature = "rerun");
    let recording = rerun_built.then(|| args.out.join("run.rrd"));
    let spec = DemoSpec {
        out: args.out.clone(),
        shared: args
            .shared
            .clone()
            .unwrap_or_else(ssp_app::registry::data_dir),
        preset: args.preset.clone(),
        frames: args.frames,
        stride: args.stride,
        width: args.width,
        height: args.height,
        models: match &args.models {
            Some(d) => RegistryRequest::Explicit(d.clone()),
            None => RegistryRequest::Search,
        },
        recording: recording.clone(),
    };
    let bar = if talk {
        let bar = ProgressBar::new(0);
        bar.set_style(
            ProgressStyle::with_template("{msg} [{bar:40}] {pos}/{len} frames (eta {eta})")
                .unwrap_or_else(|_| ProgressStyle::default_bar())
                .progress_chars("=> "),
        );
        bar.set_message("rendering");
        bar
    } else {
        ProgressBar::hidden()
    };
    let progress = |done: usize, total: usize| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
        if done == total {
            bar.finish_and_clear();
        }
        true
    };
    let mut say = |text: &str| {
        if talk {
            println!("{text}");
        }
    };
    let mut observer = CliObserver::new(talk, recording.clone().map(Target::File));
    let summary = run_demo(
        &spec,
        DemoIo {
            say: &mut say,
            synth_progress: &progress,
            observer: &mut observer,
        },
    )?;
    if args.json {
        println!("{summary}");
        return Ok(());
    }
    if quiet {
        return Ok(());
    }
    println!("\n=== summary");
    println!("{}", summary_text(&summary, &args.out));
    match &recording {
        Some(r) => println!(
            "open the recording: rerun {}   (viewer: pip install rerun-sdk==0.36.3, or bash \
             scripts/setup-rerun.sh)",
            r.display()
        ),
        None => println!(
            "no recording: this ssp was built without the `rerun` feature (scripts/demo.sh \
             builds with it)"
        ),
    }
    Ok(())
}
