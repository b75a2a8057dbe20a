//! `ssp info SEQUENCE_DIR`: what a sequence folder holds (camera, baseline, frames, duration,
//! ground truth), after full validation of the layout.

use anyhow::{Context, Result};
use clap::Args;
use ssp_datasets::kitti::KittiSequence;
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
    let seq = KittiSequence::open(&args.sequence, args.gt.as_deref())
        .with_context(|| format!("cannot read sequence {}", args.sequence.display()))?;
    let c = &seq.camera;
    let baseline = seq.rig.map(|r| r.baseline);
    let gt_len = seq.ground_truth_length();
    if args.json {
        let v = serde_json::json!({
            "path": seq.dir,
            "layout": seq.layout,
            "frames": seq.len(),
            "width": c.width,
            "height": c.height,
            "fx": c.fx, "fy": c.fy, "cx": c.cx, "cy": c.cy,
            "stereo": seq.rig.is_some(),
            "baseline": baseline,
            "duration_s": seq.duration(),
            "ground_truth": seq.ground_truth.is_some(),
            "ground_truth_path": seq.ground_truth_path,
            "path_length_m": gt_len,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!("sequence      {}", seq.dir.display());
    println!("layout        {:?}", seq.layout);
    println!("frames        {}", seq.len());
    println!("image size    {}x{}", c.width, c.height);
    println!(
        "camera        fx {:.4}  fy {:.4}  cx {:.4}  cy {:.4}",
        c.fx, c.fy, c.cx, c.cy
    );
    match baseline {
        Some(b) => println!(
            "stereo        yes, baseline {b:.4} m (bf = {:.4})",
            b * c.fx
        ),
        None => println!("stereo        no (monocular)"),
    }
    println!("duration      {:.3} s", seq.duration());
    match (&seq.ground_truth_path, gt_len) {
        (Some(p), Some(len)) => {
            println!("ground truth  {} ({len:.1} m path)", p.display())
        }
        _ => println!("ground truth  none"),
    }
    Ok(())
}
