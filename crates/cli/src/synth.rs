//! `ssp synth`: render a synthetic KITTI-format stereo sequence with ground truth.
//!
//! Thin wrapper over [`ssp_synth::generate`]: resolves the default data folders
//! (`../shared/data/...` relative to the project root), shows a progress bar and prints the
//! rendering speed (stereo frames per second, including PNG writing). `--bench` times the
//! phases separately ([`ssp_synth::bench`]): rendering alone, PNG encoding alone
//! and rendering + writing, each as wall-clock stereo frames/s and CPU seconds per frame.

use anyhow::{bail, Context, Result};
use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};
use ssp_synth::{self as synth, PathSource, Preset, SynthOptions, TextureSource};
use std::path::PathBuf;

/// Arguments of `ssp synth`.
#[derive(Debug, Args)]
pub struct SynthArgs {
    /// Built-in camera path: loop, kitti00, kitti06, straight, eight, tiny.
    #[arg(long, conflicts_with = "path", required_unless_present = "path")]
    preset: Option<String>,
    /// A KITTI poses file to drive along (camera poses, y down, z forward).
    #[arg(long)]
    path: Option<PathBuf>,
    /// Dataset root: writes ROOT/sequences/NN/ and ROOT/poses/NN.txt.
    #[arg(long)]
    out: PathBuf,
    /// Sequence number (two digits, 00..99).
    #[arg(long)]
    seq: String,
    /// Number of frames (default: the preset's, or every pose of the file from --start).
    #[arg(long)]
    frames: Option<usize>,
    /// First pose of the path.
    #[arg(long, default_value_t = 0)]
    start: usize,
    /// Take every S-th pose.
    #[arg(long, default_value_t = 1)]
    stride: usize,
    /// Seed of the world, the noise and the exposure walk.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Image width (default 1241, 620 for tiny); intrinsics scale with it.
    #[arg(long)]
    width: Option<u32>,
    /// Image height (default 376, 188 for tiny).
    #[arg(long)]
    height: Option<u32>,
    /// Faults, e.g. "black:10,frozen:20-22,drop:30-40,swap:50-52,exposure:60-64x0.3" (path
    /// frame numbers; exposure's gain defaults to 2.5).
    #[arg(long)]
    faults: Option<String>,
    /// Folder of photographs for the textures [default: <project>/../shared/data/photos].
    #[arg(long)]
    photos: Option<PathBuf>,
    /// Use procedural noise textures instead of photographs.
    #[arg(long, conflicts_with = "photos")]
    procedural_textures: bool,
    /// Poses file of the kitti00 or kitti06 preset [default:
    /// <project>/../shared/data/kitti/poses/00.txt or 06.txt].
    #[arg(long)]
    kitti_poses: Option<PathBuf>,
    /// Sensor noise, standard deviation in grey levels.
    #[arg(long, default_value_t = 1.0)]
    noise: f32,
    /// Exposure changes: random-walk step of the log gain per frame (0 = constant).
    #[arg(long, default_value_t = 0.0)]
    exposure_sigma: f64,
    /// Motion blur: odd number of sub-frame renders (1 = off).
    #[arg(long, default_value_t = 1)]
    motion_blur: usize,
    /// Shutter time as a fraction of the frame interval (with --motion-blur).
    #[arg(long, default_value_t = 0.3)]
    shutter: f64,
    /// Turn off the sub-sampling of geometric edges.
    #[arg(long)]
    no_edge_aa: bool,
    /// Fill the open ground within 70 m of the path with building blocks: on or off (default:
    /// on for kitti06, whose U-turn otherwise looks over empty ground; off for the others).
    #[arg(long, value_parser = parse_on_off)]
    blocks: Option<bool>,
    /// Also write synth_frame.png and synth_semantic.png (coloured) of frame --preview-frame
    /// into this folder.
    #[arg(long)]
    preview: Option<PathBuf>,
    /// Frame of the preview.
    #[arg(long, default_value_t = 0)]
    preview_frame: usize,
    /// Benchmark: time the setup, the rendering alone (nothing written), PNG encoding alone
    /// (one thread) and then the full run (which writes the sequence to --out as usual), and
    /// print stereo frames/s and CPU seconds per stereo frame of each, with the load average.
    #[arg(long)]
    bench: bool,
}

/// `on` / `off`.
fn parse_on_off(s: &str) -> std::result::Result<bool, String> {
    match s {
        "on" => Ok(true),
        "off" => Ok(false),
        _ => Err(format!("'{s}' is not on or off")),
    }
}

/// The 1-, 5- and 15-minute load averages (`/proc/loadavg`), or "unknown".
fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|s| s.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

/// Prints a benchmark report.
fn print_bench(r: &synth::BenchReport, load_before: &str) {
    println!(
        "bench: {} stereo frames {}x{}, {} primitives, {} rayon threads; load average before: {load_before}",
        r.render.frames, r.width, r.height, r.primitives, r.threads
    );
    let cpu = |p: &synth::PhaseTiming| {
        p.cpu_per_frame()
            .map_or("CPU time unavailable".to_string(), |c| {
                format!(
                    "{c:.4} CPU s per stereo frame (= {:.1} stereo frames/s on {} idle cores)",
                    r.threads as f64 / c.max(1e-9),
                    r.threads
                )
            })
    };
    println!(
        "setup (textures + world): {:.2} s wall, {} CPU s",
        r.setup.wall_s,
        r.setup.cpu_s.map_or("?".into(), |c| format!("{c:.2}"))
    );
    println!(
        "render only (left + right + ground truth): {:.2} s wall = {:.1} stereo frames/s; {}",
        r.render.wall_s,
        r.render.frames_per_s(),
        cpu(&r.render)
    );
    println!(
        "PNG encoding alone (4 images per frame, 1 thread, {} frames): {}",
        r.encode.frames,
        r.encode
            .cpu_per_frame()
            .map_or("CPU time unavailable".to_string(), |c| format!(
                "{c:.4} CPU s per stereo frame ({:.4} s wall)",
                r.encode.wall_s / r.encode.frames.max(1) as f64
            ))
    );
    println!(
        "render + write all outputs: {:.2} s wall = {:.1} stereo frames/s; {}",
        r.render_write.wall_s,
        r.render_write.frames_per_s(),
        cpu(&r.render_write)
    );
    println!("load average after: {}", load_average());
}

/// The shared data folder ([`ssp_app::registry::data_dir`]: `$SSP_DATA_DIR`, else
/// `../shared/data` here or beside the source tree).
fn shared_data() -> PathBuf {
    ssp_app::registry::data_dir()
}

/// Runs `ssp synth`.
pub fn run(args: SynthArgs, quiet: bool) -> Result<()> {
    let seq: u32 = match args.seq.parse() {
        Ok(v) if v <= 99 => v,
        _ => bail!("--seq '{}' is not a sequence number 00..99", args.seq),
    };
    let source = match (&args.preset, &args.path) {
        (Some(name), None) => PathSource::Preset(Preset::from_name(name).with_context(|| {
            format!(
                "unknown preset '{name}' (known: {})",
                Preset::NAMES.join(", ")
            )
        })?),
        (None, Some(p)) => PathSource::PosesFile(p.clone()),
        _ => bail!("give exactly one of --preset and --path"),
    };
    let textures = if args.procedural_textures {
        TextureSource::Procedural
    } else {
        let dir = args
            .photos
            .clone()
            .unwrap_or_else(|| shared_data().join("photos"));
        if !dir.is_dir() {
            bail!(
                "photo folder {} is missing: give --photos DIR, or --procedural-textures for \
                 noise textures",
                dir.display()
            );
        }
        TextureSource::Photos(dir)
    };
    let mut opt = SynthOptions::new(source, args.out.clone(), seq, textures);
    opt.use_kitti_poses_in(&shared_data());
    if let Some(f) = &args.kitti_poses {
        // The one file of whichever KITTI preset is chosen.
        opt.kitti00_poses = f.clone();
        opt.kitti06_poses = f.clone();
    }
    opt.frames = args.frames;
    opt.start = args.start;
    opt.stride = args.stride;
    opt.seed = args.seed;
    opt.width = args.width;
    opt.height = args.height;
    opt.faults = match &args.faults {
        Some(spec) => synth::parse_faults(spec)?,
        None => Vec::new(),
    };
    opt.noise_sigma = args.noise;
    opt.exposure_sigma = args.exposure_sigma;
    opt.motion_blur = args.motion_blur;
    opt.shutter = args.shutter;
    opt.aa_edges = !args.no_edge_aa;
    opt.blocks = args.blocks;

    if args.bench {
        let load_before = load_average();
        let report = synth::bench(&opt)
            .with_context(|| format!("ssp synth --bench into {}", args.out.display()))?;
        print_bench(&report, &load_before);
        return Ok(());
    }

    let bar = if quiet {
        ProgressBar::hidden()
    } else {
        let bar = ProgressBar::new(0);
        bar.set_style(
            ProgressStyle::with_template(
                "{msg} [{bar:40}] {pos}/{len} frames ({per_sec}, eta {eta})",
            )
            .context("progress bar template")?
            .progress_chars("=> "),
        );
        bar.set_message("rendering");
        bar
    };
    let summary = synth::generate(&opt, &|done, total| {
        bar.set_length(total as u64);
        bar.set_position(done as u64);
        true
    })
    .with_context(|| format!("ssp synth into {}", args.out.display()))?;
    bar.finish_and_clear();
    println!(
        "wrote {} stereo frames {}x{} ({} primitives) to {} and {} in {:.2} s: {:.1} stereo frames/s",
        summary.frames_written,
        summary.width,
        summary.height,
        summary.primitives,
        summary.sequence_dir.display(),
        summary.poses_file.display(),
        summary.seconds,
        summary.frames_written as f64 / summary.seconds.max(1e-9)
    );
    if let Some(dir) = &args.preview {
        let (a, b) = synth::write_preview(&summary.sequence_dir, args.preview_frame, dir)?;
        println!("preview: {} {}", a.display(), b.display());
    }
    Ok(())
}
