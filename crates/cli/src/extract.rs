//! `ssp extract`: keypoints and descriptors of one image with SuperPoint (`sp-v1`, `sp`, `ssp`)
//! or an OpenCV baseline (`orb`, `sift`); prints a summary, or JSON with `--json`
//! (`{"width", "height", "keypoints": [[x, y, score], ...], "descriptors": [[...], ...]}`,
//! keypoints by decreasing score, plus `"classes"` with `--semantic`), and draws the keypoints
//! with `--draw OUT.png`. With `--semantic` (ssp) it prints the classes' shares of the image
//! and of the keypoints, and `--semantic-out LABELS.png` writes the label map (8-bit class ids)
//! and `LABELS_colour.png`.
//!
//! The clap layer of the extractor options shared by the commands ([`ExtractorArgs`] →
//! [`ssp_app::ExtractorSpec`]); building and drawing live in [`ssp_app::extractor`].

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
pub use ssp_app::extractor::load_image;
use ssp_app::extractor::{draw_keypoints, features_json};
use ssp_app::{ExtractorArch, ExtractorSpec};
use ssp_features::postprocess::{DEFAULT_BORDER, DEFAULT_NMS_RADIUS, DEFAULT_THRESHOLD};
use ssp_features::superpoint::SuperPointExtractor;
use ssp_features::{Arch, Extractor};

/// Extractor architectures of the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ArchArg {
    /// Magic Leap's SuperPoint v1.
    #[value(name = "sp-v1")]
    SpV1,
    /// The SSp paper's SuperPoint.
    Sp,
    /// Semantic SuperPoint.
    Ssp,
    /// OpenCV ORB (ORB-SLAM2 KITTI settings).
    Orb,
    /// OpenCV SIFT.
    Sift,
}

impl From<ArchArg> for ExtractorArch {
    fn from(a: ArchArg) -> Self {
        match a {
            ArchArg::SpV1 => Self::SpV1,
            ArchArg::Sp => Self::Sp,
            ArchArg::Ssp => Self::Ssp,
            ArchArg::Orb => Self::Orb,
            ArchArg::Sift => Self::Sift,
        }
    }
}

/// Options shared by `ssp extract` and `ssp bench extract`.
#[derive(Debug, Clone, Args)]
pub struct ExtractorArgs {
    /// Extractor.
    #[arg(long, value_enum, default_value = "sp-v1")]
    pub arch: ArchArg,
    /// Weights file (safetensors, or Magic Leap's .gguf for sp-v1). Default for sp-v1:
    /// ../shared/data/weights/superpoint_v1/superpoint.gguf.
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Detection threshold on the softmax probability.
    #[arg(long, default_value_t = DEFAULT_THRESHOLD)]
    pub threshold: f32,
    /// NMS radius in pixels.
    #[arg(long, default_value_t = DEFAULT_NMS_RADIUS)]
    pub nms: usize,
    /// Border in pixels where keypoints are dropped.
    #[arg(long, default_value_t = DEFAULT_BORDER)]
    pub border: usize,
    /// Keep at most K keypoints (best scores).
    #[arg(long)]
    pub top_k: Option<usize>,
    /// Bilinear descriptor sampling (Magic Leap's convention) instead of bicubic.
    #[arg(long)]
    pub bilinear: bool,
    /// Sub-pixel refinement (soft-argmax in a 5x5 window).
    #[arg(long)]
    pub subpixel: bool,
    /// Spatially uniform selection of the top-k over cells of this many pixels.
    #[arg(long, requires = "top_k")]
    pub grid: Option<usize>,
    /// Device: cpu, cuda, cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: String,
    /// Network precision: auto (bf16 on a CPU with AMX/AVX-512 BF16, else f32; f16 on CUDA),
    /// f32, bf16, f16 (CUDA), int8 (CPU, oneDNN; needs --int8-scales except for sp-v1 with its
    /// default weights).
    #[arg(long, default_value = "auto")]
    pub precision: String,
    /// Activation scales for --precision int8 (from `ssp weights calibrate`). Default for
    /// sp-v1: models/int8/sp-v1.scales.json.
    #[arg(long)]
    pub int8_scales: Option<PathBuf>,
    /// libtorch intra-op threads.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Run the semantic head (ssp): per-keypoint classes and the label map.
    #[arg(long)]
    pub semantic: bool,
    /// Network executor: auto (channels-last oneDNN on the CPU), channels-last (ReLU fused
    /// into the convolutions), channels-last-unfused (ReLU as its own pass), onednn (oneDNN
    /// blocked layout), eager (tch nn).
    #[arg(long, default_value = "auto")]
    pub backend: String,
}

impl ExtractorArgs {
    /// The extractor specification these options describe.
    pub fn spec(&self) -> ExtractorSpec {
        ExtractorSpec {
            arch: self.arch.into(),
            weights: self.weights.clone(),
            threshold: self.threshold,
            nms: self.nms,
            border: self.border,
            top_k: self.top_k,
            bilinear: self.bilinear,
            subpixel: self.subpixel,
            grid: self.grid,
            device: self.device.clone(),
            precision: self.precision.clone(),
            int8_scales: self.int8_scales.clone(),
            threads: self.threads,
            semantic: self.semantic,
            label_map: true,
            backend: self.backend.clone(),
        }
    }

    /// The post-processing configuration.
    pub fn post(&self) -> ssp_features::PostConfig {
        self.spec().post()
    }

    /// The SuperPoint architecture, if it is one.
    pub fn sp_arch(&self) -> Option<Arch> {
        ExtractorArch::from(self.arch).network()
    }

    /// Builds the SuperPoint extractor (`arch` must be sp-v1, sp or ssp).
    pub fn superpoint(&self) -> Result<SuperPointExtractor> {
        Ok(self.spec().superpoint()?)
    }

    /// Builds the extractor.
    pub fn build(&self) -> Result<Box<dyn Extractor>> {
        Ok(self.spec().build()?)
    }
}

/// Arguments of `ssp extract`.
#[derive(Debug, Args)]
pub struct ExtractArgs {
    /// The image (PNG, JPEG, PNM; colour is converted to grey).
    pub image: PathBuf,
    #[command(flatten)]
    pub extractor: ExtractorArgs,
    /// Print JSON: width, height, keypoints [[x, y, score], ...], descriptors.
    #[arg(long)]
    pub json: bool,
    /// Write the image with the keypoints drawn to this PNG.
    #[arg(long)]
    pub draw: Option<PathBuf>,
    /// With --semantic: write the label map to this PNG (8-bit class ids, the image's size)
    /// and a coloured copy beside it (`NAME_colour.png`, the CamVid palette).
    #[arg(long, requires = "semantic")]
    pub semantic_out: Option<PathBuf>,
}

/// Runs `ssp extract`.
pub fn run(args: ExtractArgs) -> Result<()> {
    let img = load_image(&args.image)?;
    let mut ex = args.extractor.build()?;
    let t0 = Instant::now();
    let f = ex
        .extract(&img)
        .with_context(|| format!("extraction failed on {}", args.image.display()))?;
    let secs = t0.elapsed().as_secs_f64();
    if let Some(out) = &args.draw {
        draw_keypoints(&args.image, &f, out)?;
    }
    if let Some(out) = &args.semantic_out {
        let Some(labels) = &f.labels else {
            anyhow::bail!("--semantic-out: {} gave no label map", ex.name());
        };
        ssp_app::semantic::write_label_png(out, labels)?;
        ssp_app::semantic::write_label_colour_png(&ssp_app::semantic::colour_path(out), labels)?;
    }
    if args.json {
        println!("{}", features_json(&f)?);
    } else {
        println!(
            "{}: {}x{}, {} keypoints ({}), {:.1} ms",
            args.image.display(),
            f.width,
            f.height,
            f.len(),
            ex.name(),
            1e3 * secs
        );
        if let Some(l) = &f.labels {
            println!("{}", class_summary(&f, l));
        }
    }
    Ok(())
}

/// One line per class present: its share of the pixels and of the keypoints.
fn class_summary(f: &ssp_features::Features, l: &ssp_features::LabelMap) -> String {
    let n = l.labels.len().max(1) as f64;
    let k = f.keypoints.len().max(1) as f64;
    let classes = l
        .labels
        .iter()
        .copied()
        .max()
        .map_or(0, |m| usize::from(m) + 1);
    let mut pixels = vec![0usize; classes];
    for &c in &l.labels {
        pixels[usize::from(c)] += 1;
    }
    let mut kps = vec![0usize; classes];
    for c in f.keypoints.iter().filter_map(|kp| kp.class) {
        if let Some(v) = kps.get_mut(usize::from(c)) {
            *v += 1;
        }
    }
    let name = |c: usize| {
        l.class_names
            .get(c)
            .cloned()
            .unwrap_or_else(|| format!("class {c}"))
    };
    let mut s = String::from("class: % of pixels, % of keypoints");
    for c in (0..classes).filter(|&c| pixels[c] > 0) {
        s.push_str(&format!(
            "\n  {:<11} {:5.1} {:5.1}",
            name(c),
            100.0 * pixels[c] as f64 / n,
            100.0 * kps[c] as f64 / k
        ));
    }
    s
}
