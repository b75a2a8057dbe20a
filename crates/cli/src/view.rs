//! `ssp view RUN_DIR`: turns a finished `ssp run` output folder into a Rerun recording.
//!
//! ```text
//! ssp view RUN_DIR [--rerun FILE.rrd | --rerun-connect ADDR | --spawn] [--sequence DIR]
//!                  [--gt FILE] [--image-stride N]
//! ```
//!
//! Reads `trajectory.txt` (one `T_w_c` per frame), `stats.json` (the sequence folder, the
//! ground-truth file, the saved map), `frames.csv` (per-frame state and timings) when present,
//! `keyframes.txt`, and the saved map when the run wrote one. It logs, on the same entity layout
//! as a live `ssp run --rerun` ([`crate::rerun_log`]): the camera and its frustum at every frame,
//! the estimated trajectory growing with it and the ground truth (relative to the first frame),
//! the left images every `--image-stride` frames while the sequence folder still exists, the
//! per-frame timings, and at the last frame the map (points, keyframes, covisibility) from the
//! saved map, else the keyframe centres from `keyframes.txt`.
//!
//! **Partial**: a finished run does not store per-frame keypoints or matches, so those two
//! layers only exist in live recordings (`ssp run --rerun`). Default output: `RUN_DIR/view.rrd`.

#![allow(non_snake_case)]

use crate::viz::{self, FrameRecord, MapSnapshot, Target};
use anyhow::{bail, Context, Result};
use clap::Args;
use ssp_datasets::kitti::KittiSequence;
use ssp_datasets::trajectory::{read_kitti_poses, read_trajectory, TrajectoryFormat};
use ssp_slam::FrameTiming;
use std::path::{Path, PathBuf};

/// Arguments of `ssp view`.
#[derive(Debug, Args)]
pub struct ViewArgs {
    /// Output folder of `ssp run`.
    pub run_dir: PathBuf,
    /// Write the recording here (default: RUN_DIR/view.rrd).
    #[arg(long, value_name = "FILE.rrd", conflicts_with_all = ["rerun_connect", "spawn"])]
    pub rerun: Option<PathBuf>,
    /// Stream to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy.
    #[arg(long, value_name = "ADDR", conflicts_with = "spawn")]
    pub rerun_connect: Option<String>,
    /// Spawn the `rerun` viewer on PATH.
    #[arg(long)]
    pub spawn: bool,
    /// Sequence folder (default: the one recorded in stats.json).
    #[arg(long)]
    pub sequence: Option<PathBuf>,
    /// Ground-truth poses (default: the one recorded in stats.json).
    #[arg(long)]
    pub gt: Option<PathBuf>,
    /// Log the left image every N frames (0 = never).
    #[arg(long, default_value_t = 1)]
    pub image_stride: usize,
}

/// One line of `frames.csv`.
struct FrameLine {
    state: String,
    timing: FrameTiming,
}

fn read_frames_csv(path: &Path) -> Result<Vec<FrameLine>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != 10 {
            bail!(
                "{}:{}: expected 10 comma-separated fields, got {}",
                path.display(),
                n + 1,
                f.len()
            );
        }
        let num = |i: usize| -> Result<f64> {
            f[i].parse::<f64>().with_context(|| {
                format!("{}:{}: field {}: '{}'", path.display(), n + 1, i + 1, f[i])
            })
        };
        out.push(FrameLine {
            state: f[2].to_string(),
            timing: FrameTiming {
                extraction_ms: num(5)?,
                stereo_ms: num(6)?,
                tracking_ms: num(7)?,
                local_map_ms: num(8)?,
                local_ba_ms: num(9)?,
            },
        });
    }
    Ok(out)
}

fn json_path(stats: &serde_json::Value, key: &str) -> Option<PathBuf> {
    stats.get(key).and_then(|v| v.as_str()).map(PathBuf::from)
}

/// Runs `ssp view`.
pub fn run(args: ViewArgs, quiet: bool) -> Result<()> {
    let dir = &args.run_dir;
    let stats_path = dir.join("stats.json");
    let stats: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(&stats_path)
            .with_context(|| format!("{}: not a finished run (no stats.json)", dir.display()))?,
    )
    .with_context(|| format!("invalid JSON in {}", stats_path.display()))?;
    let poses = read_kitti_poses(dir.join("trajectory.txt"))
        .with_context(|| format!("cannot read {}", dir.join("trajectory.txt").display()))?;
    if poses.is_empty() {
        bail!("{}: the trajectory is empty", dir.display());
    }
    let frames_csv = dir.join("frames.csv");
    let frames = if frames_csv.is_file() {
        let f = read_frames_csv(&frames_csv)?;
        if f.len() != poses.len() {
            bail!(
                "{}: {} lines for {} poses in trajectory.txt",
                frames_csv.display(),
                f.len(),
                poses.len()
            );
        }
        Some(f)
    } else {
        None
    };
    let seq_dir = args
        .sequence
        .clone()
        .or_else(|| json_path(&stats, "sequence"));
    let seq = seq_dir
        .as_ref()
        .and_then(|d| KittiSequence::open(d, args.gt.as_deref()).ok());
    let gt = match (&args.gt, json_path(&stats, "gt_poses"), &seq) {
        (Some(g), _, _) => Some(read_kitti_poses(g)?),
        (None, _, Some(s)) if s.ground_truth.is_some() => s.ground_truth.clone(),
        (None, Some(g), _) if g.is_file() => Some(read_kitti_poses(&g)?),
        _ => None,
    }
    .map(|g| viz::relative_to_first(&g));
    let map_file = json_path(&stats, "map_saved")
        .map(|p| {
            if p.is_relative() && !p.exists() {
                dir.join(p)
            } else {
                p
            }
        })
        .filter(|p| p.is_file());

    let target = match (&args.rerun, &args.rerun_connect, args.spawn) {
        (Some(f), _, _) => Target::File(f.clone()),
        (None, Some(a), _) => Target::Connect(a.clone()),
        (None, None, true) => Target::Spawn,
        (None, None, false) => Target::File(dir.join("view.rrd")),
    };
    let name = format!(
        "{} {}",
        dir.display(),
        stats.get("arch").and_then(|a| a.as_str()).unwrap_or("")
    );
    let mut v = crate::recorder::open(&target, &name)?;
    let Some(seq) = seq else {
        bail!(
            "{}: the sequence folder {} is needed for the camera model; pass --sequence DIR",
            dir.display(),
            seq_dir
                .map(|d| d.display().to_string())
                .unwrap_or_else(|| "(none recorded)".into())
        );
    };
    let rig = match &seq.rig {
        Some(r) => *r,
        None => bail!("{}: calib.txt has no stereo rig", seq.dir.display()),
    };
    v.setup(&rig, gt.as_deref())?;
    let n = poses.len().min(seq.len());
    for (i, T) in poses.iter().enumerate().take(n) {
        let image = if args.image_stride > 0 && i % args.image_stride == 0 {
            Some(seq.left_image(i)?)
        } else {
            None
        };
        let blank = image::GrayImage::new(0, 0);
        let line = frames.as_ref().and_then(|f| f.get(i));
        let state = line.map_or("Ok", |l| l.state.as_str());
        v.frame(&FrameRecord {
            index: i,
            timestamp: seq.times[i],
            image: image.as_ref().unwrap_or(&blank),
            keypoints: &[],
            tracked: None,
            matches: &[],
            T_w_c: (state == "Ok").then_some(*T),
            gt_T_w_c: gt.as_ref().and_then(|g| g.get(i).copied()),
            timing: line.map(|l| l.timing).unwrap_or_default(),
            state,
            keyframes: 0,
            map_points: 0,
        })?;
    }
    let snap = match &map_file {
        Some(p) => {
            let (_, map) = ssp_slam::map_io::load(p)?;
            MapSnapshot::of(&map)
        }
        None => {
            let kf = read_trajectory(dir.join("keyframes.txt"), Some(TrajectoryFormat::Tum))
                .with_context(|| format!("cannot read {}", dir.join("keyframes.txt").display()))?;
            MapSnapshot {
                keyframes: kf.poses,
                ..MapSnapshot::default()
            }
        }
    };
    v.map(n - 1, &snap)?;
    v.trajectory(n - 1, &poses[..n])?;
    v.finish()?;
    if !quiet {
        match &target {
            Target::File(f) => println!(
                "recording of {} frames written to {} (open with `rerun {}`)",
                n,
                f.display(),
                f.display()
            ),
            t => println!("{n} frames streamed to {t:?}"),
        }
    }
    Ok(())
}
