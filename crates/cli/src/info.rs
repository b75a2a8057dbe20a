//! `ssp info SEQUENCE_DIR`: what a sequence folder holds (camera, baseline, frames, duration,
//! ground truth), after full validation of the layout ([`ssp_app::info::describe`]).

use anyhow::Result;
use clap::Args;
use std::path::PathBuf;

/// Arguments of `ssp info`.
#[derive(Debug, Args)]
pub struct InfoArgs {
    /// Sequence folder: KITTI odometry (`sequences/NN` with image_0/, calib.txt, times.txt) or the
    /// KITTI raw monocular layout (jpg frames, cam.txt, poses.txt).
    pub sequence: PathBuf,
    /// Ground-truth poses file (KITTI format), if not at the layout's default place.
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Runs `ssp info`.
pub fn run(args: InfoArgs) -> Result<()> {
    let (json, text) = ssp_app::info::describe(&args.sequence, args.gt.as_deref())?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&json)?);
    } else {
        print!("{text}");
    }
    Ok(())
}
