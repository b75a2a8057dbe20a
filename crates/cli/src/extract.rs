//! `ssp extract`: keypoints and descriptors of one image with SuperPoint (`sp-v1`, `sp`, `ssp`)
//! or an OpenCV baseline (`orb`, `sift`); prints a summary, or JSON with `--json`
//! (`{"width", "height", "keypoints": [[x, y, score], ...], "descriptors": [[...], ...]}`,
//! keypoints by decreasing score), and draws the keypoints with `--draw OUT.png`.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use ssp_features::baselines::{OrbExtractor, SiftExtractor};
use ssp_features::int8::Int8Scales;
use ssp_features::postprocess::{
    GridSelection, PostConfig, Sampling, DEFAULT_BORDER, DEFAULT_NMS_RADIUS, DEFAULT_THRESHOLD,
};
use ssp_features::superpoint::{
    Backend, DeviceChoice, Precision, SuperPointExtractor, SuperPointOptions, MIN_IMAGE_SIDE,
};
use ssp_features::{Arch, Descriptors, Extractor, Features, GrayImage};

/// Magic Leap's SuperPoint v1 weights in the shared data (default for `--arch sp-v1`), relative
/// to the project root.
pub const DEFAULT_SP_V1_WEIGHTS: &str = "../shared/data/weights/superpoint_v1/superpoint.gguf";
/// The int8 activation scales of Magic Leap's sp-v1 weights (default for `--arch sp-v1
/// --precision int8`), relative to the project root; made by `ssp weights calibrate`
/// (models/int8/README.md).
pub const DEFAULT_SP_V1_INT8_SCALES: &str = "models/int8/sp-v1.scales.json";
/// Radius of the circles drawn by `--draw`, in pixels.
const DRAW_RADIUS: i32 = 3;
/// Colour of the drawn keypoints (green).
const DRAW_COLOUR: [u8; 3] = [0, 255, 0];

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
    /// Network precision: f32, bf16 (CPU AMX/AVX-512 or CUDA), f16 (CUDA), int8 (CPU, oneDNN;
    /// needs --int8-scales except for sp-v1 with its default weights).
    #[arg(long, default_value = "f32")]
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
    /// The post-processing configuration.
    pub fn post(&self) -> PostConfig {
        PostConfig {
            threshold: self.threshold,
            nms_radius: self.nms,
            border: self.border,
            top_k: self.top_k,
            subpixel: self.subpixel,
            sampling: if self.bilinear {
                Sampling::Bilinear
            } else {
                Sampling::Bicubic
            },
            grid: self.grid.map(|cell| GridSelection { cell }),
        }
    }

    /// SuperPoint options.
    pub fn sp_options(&self) -> Result<SuperPointOptions> {
        Ok(SuperPointOptions {
            device: DeviceChoice::parse(&self.device)?,
            precision: Precision::parse(&self.precision)?,
            threads: self.threads,
            post: self.post(),
            semantic: self.semantic,
            backend: Backend::parse(&self.backend)?,
        })
    }

    /// The SuperPoint architecture, if it is one.
    pub fn sp_arch(&self) -> Option<Arch> {
        match self.arch {
            ArchArg::SpV1 => Some(Arch::SpV1),
            ArchArg::Sp => Some(Arch::Sp),
            ArchArg::Ssp => Some(Arch::Ssp),
            ArchArg::Orb | ArchArg::Sift => None,
        }
    }

    /// Builds the SuperPoint extractor (`arch` must be sp-v1, sp or ssp).
    pub fn superpoint(&self) -> Result<SuperPointExtractor> {
        let Some(arch) = self.sp_arch() else {
            bail!("--arch {:?} is not a SuperPoint network", self.arch);
        };
        let path = match (&self.weights, arch) {
            (Some(p), _) => p.clone(),
            (None, Arch::SpV1) => PathBuf::from(DEFAULT_SP_V1_WEIGHTS),
            (None, a) => bail!("--arch {} needs --weights FILE.safetensors", a.name()),
        };
        let options = self.sp_options()?;
        let scales = if options.precision == Precision::Int8 {
            let sp = match (&self.int8_scales, arch) {
                (Some(p), _) => p.clone(),
                (None, Arch::SpV1) => PathBuf::from(DEFAULT_SP_V1_INT8_SCALES),
                (None, a) => bail!(
                    "--precision int8 with --arch {} needs --int8-scales FILE (make one with `ssp weights calibrate`)",
                    a.name()
                ),
            };
            let s = Int8Scales::load(&sp, arch)
                .with_context(|| format!("cannot use int8 scales {}", sp.display()))?;
            Some((s, sp))
        } else {
            None
        };
        let w = ssp_features::weights::read_weights(&path, Some(arch)).with_context(|| {
            format!(
                "cannot load {} weights from {}",
                arch.name(),
                path.display()
            )
        })?;
        SuperPointExtractor::with_int8_scales(
            &w,
            options,
            scales.as_ref().map(|(s, p)| (s, p.as_path())),
        )
        .with_context(|| {
            format!(
                "cannot build the {} {} extractor from {}",
                arch.name(),
                options.precision.name(),
                path.display()
            )
        })
    }

    /// Builds the extractor.
    pub fn build(&self) -> Result<Box<dyn Extractor>> {
        if self.semantic && self.arch != ArchArg::Ssp {
            bail!("--semantic needs --arch ssp");
        }
        Ok(match self.arch {
            ArchArg::Orb => Box::new(OrbExtractor::orb_slam2_kitti()?),
            ArchArg::Sift => Box::new(SiftExtractor::new()?),
            _ => Box::new(self.superpoint()?),
        })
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
}

/// Loads an image and checks that SuperPoint can run on it.
pub fn load_image(path: &Path) -> Result<GrayImage> {
    let img =
        GrayImage::load(path).with_context(|| format!("cannot read image {}", path.display()))?;
    if img.width() < MIN_IMAGE_SIDE || img.height() < MIN_IMAGE_SIDE {
        bail!(
            "{}: image is {}x{}, need at least {MIN_IMAGE_SIDE}x{MIN_IMAGE_SIDE}",
            path.display(),
            img.width(),
            img.height()
        );
    }
    Ok(img)
}

/// JSON of features, as the issue specifies, keys in the order width, height, keypoints,
/// descriptors (plus `classes` when semantic classes exist).
pub fn features_json(f: &Features) -> Result<String> {
    let kps: Vec<[f32; 3]> = f.keypoints.iter().map(|k| [k.x, k.y, k.score]).collect();
    // Serialised from the f32 / u8 slices directly (shortest round-trip f32 text).
    let descs = match &f.descriptors {
        Descriptors::Float { dim, data } => {
            serde_json::to_string(&data.chunks(*dim.max(&1)).collect::<Vec<&[f32]>>())?
        }
        Descriptors::Binary { bytes, data } => {
            serde_json::to_string(&data.chunks(*bytes.max(&1)).collect::<Vec<&[u8]>>())?
        }
    };
    let mut out = format!(
        "{{\"width\":{},\"height\":{},\"keypoints\":{},\"descriptors\":{}",
        f.width,
        f.height,
        serde_json::to_string(&kps)?,
        descs
    );
    if f.keypoints.iter().any(|k| k.class.is_some()) {
        let classes: Vec<Option<u16>> = f.keypoints.iter().map(|k| k.class).collect();
        out.push_str(&format!(
            ",\"classes\":{}",
            serde_json::to_string(&classes)?
        ));
    }
    out.push('}');
    Ok(out)
}

/// Draws keypoints as circles on the colour image and writes a PNG.
fn draw(image_path: &Path, f: &Features, out: &Path) -> Result<()> {
    let mut rgb = image::open(image_path)
        .with_context(|| format!("cannot read image {}", image_path.display()))?
        .to_rgb8();
    let (w, h) = (rgb.width() as i32, rgb.height() as i32);
    for k in &f.keypoints {
        let (cx, cy) = (k.x.round() as i32, k.y.round() as i32);
        // Midpoint-style circle outline: pixels whose distance to the centre rounds to r.
        for dy in -DRAW_RADIUS - 1..=DRAW_RADIUS + 1 {
            for dx in -DRAW_RADIUS - 1..=DRAW_RADIUS + 1 {
                let d = f64::from(dx * dx + dy * dy).sqrt();
                if (d - f64::from(DRAW_RADIUS)).abs() < 0.5 {
                    let (x, y) = (cx + dx, cy + dy);
                    if (0..w).contains(&x) && (0..h).contains(&y) {
                        rgb.put_pixel(x as u32, y as u32, image::Rgb(DRAW_COLOUR));
                    }
                }
            }
        }
    }
    rgb.save_with_format(out, image::ImageFormat::Png)
        .with_context(|| format!("cannot write {}", out.display()))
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
        draw(&args.image, &f, out)?;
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
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ssp_features::{Descriptors, Keypoint};

    fn shared(rel: &str) -> Option<PathBuf> {
        let p = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../..")
            .join(rel);
        if p.exists() {
            Some(p)
        } else {
            eprintln!("skipping: shared data {} is missing", p.display());
            None
        }
    }

    #[test]
    fn json_has_the_contract_keys_in_order() {
        let f = Features {
            width: 10,
            height: 8,
            keypoints: vec![Keypoint {
                x: 1.5,
                y: 2.0,
                score: 0.5,
                octave: 0,
                class: None,
            }],
            descriptors: Descriptors::Float {
                dim: 2,
                data: vec![0.6, 0.8],
            },
            labels: None,
        };
        let s = features_json(&f).unwrap();
        assert_eq!(
            s,
            r#"{"width":10,"height":8,"keypoints":[[1.5,2.0,0.5]],"descriptors":[[0.6,0.8]]}"#
        );
    }

    #[test]
    fn bad_images_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let tiny = dir.path().join("tiny.png");
        image::GrayImage::new(7, 7).save(&tiny).unwrap();
        let e = format!("{:#}", load_image(&tiny).unwrap_err());
        assert!(e.contains("tiny.png") && e.contains("7x7"), "{e}");
        let empty = dir.path().join("empty.png");
        std::fs::write(&empty, b"").unwrap();
        let e = format!("{:#}", load_image(&empty).unwrap_err());
        assert!(e.contains("empty.png"), "{e}");
    }

    #[test]
    fn int8_extract_and_its_errors() {
        let Some(img) = shared("../shared/data/weights/superpoint_v1/dog_color.jpg") else {
            return;
        };
        let Some(w) = shared(DEFAULT_SP_V1_WEIGHTS) else {
            return;
        };
        let scales = shared(DEFAULT_SP_V1_INT8_SCALES).unwrap();
        let args = |arch: ArchArg, backend: &str, int8_scales: Option<PathBuf>| ExtractorArgs {
            arch,
            weights: Some(w.clone()),
            threshold: DEFAULT_THRESHOLD,
            nms: DEFAULT_NMS_RADIUS,
            border: 10,
            top_k: Some(100),
            bilinear: true,
            subpixel: false,
            grid: None,
            device: "cpu".into(),
            precision: "int8".into(),
            int8_scales,
            threads: None,
            semantic: false,
            backend: backend.into(),
        };
        let mut ex = args(ArchArg::SpV1, "auto", Some(scales.clone()))
            .build()
            .unwrap();
        let f = ex.extract(&load_image(&img).unwrap()).unwrap();
        assert_eq!(f.len(), 100);
        // The f32 strongest point (547, 297) is among int8's strongest few.
        assert!(f.keypoints[..5]
            .iter()
            .any(|k| (k.x - 547.0).hypot(k.y - 297.0) <= 1.0));
        // Other architectures need a scales file; a file of another architecture is refused
        // with its name; the blocked backend has no int8 executor.
        let e = format!(
            "{:#}",
            args(ArchArg::Sp, "auto", None).build().err().unwrap()
        );
        assert!(e.contains("--int8-scales"), "{e}");
        let e = format!(
            "{:#}",
            args(ArchArg::Sp, "auto", Some(scales.clone()))
                .build()
                .err()
                .unwrap()
        );
        assert!(
            e.contains("sp-v1.scales.json") && e.contains("not sp"),
            "{e}"
        );
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("missing.json");
        let e = format!(
            "{:#}",
            args(ArchArg::SpV1, "auto", Some(missing))
                .build()
                .err()
                .unwrap()
        );
        assert!(e.contains("missing.json"), "{e}");
        let e = format!(
            "{:#}",
            args(ArchArg::SpV1, "onednn", Some(scales))
                .build()
                .err()
                .unwrap()
        );
        assert!(e.contains("int8") && e.contains("channels-last"), "{e}");
    }

    #[test]
    fn extract_sp_v1_and_orb_on_the_shared_photo() {
        let Some(img) = shared("../shared/data/weights/superpoint_v1/dog_color.jpg") else {
            return;
        };
        let Some(w) = shared(DEFAULT_SP_V1_WEIGHTS) else {
            return;
        };
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("kp.png");
        let args = |arch: ArchArg| ExtractArgs {
            image: img.clone(),
            extractor: ExtractorArgs {
                arch,
                weights: (arch == ArchArg::SpV1).then(|| w.clone()),
                threshold: DEFAULT_THRESHOLD,
                nms: DEFAULT_NMS_RADIUS,
                border: 10,
                top_k: Some(100),
                bilinear: true,
                subpixel: false,
                grid: None,
                device: "cpu".into(),
                precision: "f32".into(),
                int8_scales: None,
                threads: None,
                semantic: false,
                backend: "auto".into(),
            },
            json: false,
            draw: Some(out.clone()),
        };
        run(args(ArchArg::SpV1)).unwrap();
        let drawn = image::open(&out).unwrap();
        assert_eq!((drawn.width(), drawn.height()), (640, 480));
        let mut ex = args(ArchArg::SpV1).extractor.build().unwrap();
        let f = ex.extract(&load_image(&img).unwrap()).unwrap();
        assert_eq!(f.len(), 100);
        // Magic Leap's reference strongest point is (547, 297) with score 0.738.
        assert_eq!((f.keypoints[0].x, f.keypoints[0].y), (547.0, 297.0));
        assert!((f.keypoints[0].score - 0.738).abs() < 2e-3);
        let mut orb = args(ArchArg::Orb).extractor.build().unwrap();
        assert!(orb.extract(&load_image(&img).unwrap()).unwrap().len() > 500);
        // Wrong combinations are refused.
        let mut bad = args(ArchArg::Orb);
        bad.extractor.semantic = true;
        assert!(bad.extractor.build().is_err());
        let mut bad = args(ArchArg::Sp);
        bad.extractor.weights = None;
        let e = format!("{:#}", bad.extractor.build().err().unwrap());
        assert!(e.contains("--weights"), "{e}");
    }
}
