//! Extractor construction: which extractor a command uses ([`ExtractorArch`], [`ModelChoice`],
//! the shipped-model policy of [`default_model`]) and building it ([`ExtractorSpec::build`]):
//! SuperPoint (`sp-v1`, `sp`, `ssp`) on tch with its post-processing, or an OpenCV baseline
//! (`orb`, `sift`).
//!
//! A trained `sp`/`ssp` model is a folder of the [`ModelRegistry`] holding its weights
//! (`*.safetensors`), its SLAM operating point ([`MODEL_EXTRACTOR_SETTINGS`]) and its
//! bag-of-words vocabulary ([`MODEL_VOCABULARY`]); only a folder with a [`SHIPPED_MARKER`] is a
//! default.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use ssp_features::baselines::{OrbExtractor, SiftExtractor};
use ssp_features::int8::Int8Scales;
use ssp_features::postprocess::{
    GridSelection, PostConfig, Sampling, DEFAULT_BORDER, DEFAULT_NMS_RADIUS, DEFAULT_THRESHOLD,
};
use ssp_features::precision::{
    select_precision, CpuFeatures, Int8Readiness, PrecisionChoice, SelectedPrecision,
};
use ssp_features::superpoint::{
    Backend, DeviceChoice, Precision, SuperPointExtractor, SuperPointOptions, MIN_IMAGE_SIDE,
};
use ssp_features::{Arch, Descriptors, Extractor, Features, GrayImage};

use crate::registry::{data_path, ModelRegistry, RegistryRequest};
use crate::{bail, Context, Result};

/// Magic Leap's SuperPoint v1 weights, relative to the shared data folder (the default of
/// `--arch sp-v1`).
pub const SP_V1_WEIGHTS: &str = "weights/superpoint_v1/superpoint.gguf";
/// The int8 activation scales of Magic Leap's sp-v1 weights, relative to the models folder
/// (made by `ssp weights calibrate`, `models/int8/README.md`).
pub const SP_V1_INT8_SCALES: &str = "int8/sp-v1.scales.json";
/// The int8 activation scales of a trained model, beside its weights in the model folder
/// (`ssp weights calibrate`; validated for SLAM by `ssp weights int8-accept`).
pub const MODEL_INT8_SCALES: &str = "int8.scales.json";
/// Radius of the circles [`draw_keypoints`] draws, in pixels.
const DRAW_RADIUS: i32 = 3;
/// Colour of the drawn keypoints (green).
const DRAW_COLOUR: [u8; 3] = [0, 255, 0];

/// The default sp-v1 weights: [`SP_V1_WEIGHTS`] in the shared data folder.
pub fn default_sp_v1_weights() -> PathBuf {
    data_path(SP_V1_WEIGHTS)
}

/// The default sp-v1 int8 scales: [`SP_V1_INT8_SCALES`] in the models folder that the search
/// order of [`ModelRegistry`] finds.
pub fn default_sp_v1_int8_scales() -> Result<PathBuf> {
    Ok(ModelRegistry::resolve(&RegistryRequest::Search)?
        .models
        .join(SP_V1_INT8_SCALES))
}

/// The extractors of the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum ExtractorArch {
    /// Magic Leap's SuperPoint v1.
    #[serde(rename = "sp-v1")]
    SpV1,
    /// The SSp paper's SuperPoint.
    #[serde(rename = "sp")]
    Sp,
    /// Semantic SuperPoint.
    #[serde(rename = "ssp")]
    Ssp,
    /// OpenCV ORB (ORB-SLAM2 KITTI settings).
    #[serde(rename = "orb")]
    Orb,
    /// OpenCV SIFT.
    #[serde(rename = "sift")]
    Sift,
}

impl ExtractorArch {
    /// Every architecture, in the order the command line lists them.
    pub const ALL: [Self; 5] = [Self::SpV1, Self::Sp, Self::Ssp, Self::Orb, Self::Sift];

    /// The command-line name.
    pub fn name(self) -> &'static str {
        match self {
            Self::SpV1 => "sp-v1",
            Self::Sp => "sp",
            Self::Ssp => "ssp",
            Self::Orb => "orb",
            Self::Sift => "sift",
        }
    }

    /// The SuperPoint network, if it is one.
    pub fn network(self) -> Option<Arch> {
        match self {
            Self::SpV1 => Some(Arch::SpV1),
            Self::Sp => Some(Arch::Sp),
            Self::Ssp => Some(Arch::Ssp),
            Self::Orb | Self::Sift => None,
        }
    }
}

impl std::fmt::Display for ExtractorArch {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for ExtractorArch {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        Self::ALL
            .into_iter()
            .find(|a| a.name() == s)
            .ok_or_else(|| {
                let names: Vec<&str> = Self::ALL.iter().map(|a| a.name()).collect();
                format!("unknown extractor '{s}' (known: {})", names.join(", "))
            })
    }
}

/// Everything that builds an extractor (what `ssp extract`, `ssp bench extract`, `ssp vocab`
/// and `ssp run` share).
#[derive(Debug, Clone, PartialEq)]
pub struct ExtractorSpec {
    /// Extractor.
    pub arch: ExtractorArch,
    /// Weights file (safetensors, or Magic Leap's .gguf for sp-v1); sp-v1 defaults to
    /// [`default_sp_v1_weights`].
    pub weights: Option<PathBuf>,
    /// Detection threshold on the softmax probability.
    pub threshold: f32,
    /// NMS radius in pixels.
    pub nms: usize,
    /// Border in pixels where keypoints are dropped.
    pub border: usize,
    /// Keep at most K keypoints (best scores).
    pub top_k: Option<usize>,
    /// Bilinear descriptor sampling (Magic Leap's convention) instead of bicubic.
    pub bilinear: bool,
    /// Sub-pixel refinement (soft-argmax in a 5x5 window).
    pub subpixel: bool,
    /// Spatially uniform selection of the top-k over cells of this many pixels.
    pub grid: Option<usize>,
    /// Device: cpu, cuda, cuda:N.
    pub device: String,
    /// Network precision: auto (the default: [`select_precision`]), f32, bf16, f16, int8.
    pub precision: String,
    /// Activation scales for int8 (sp-v1 defaults to [`default_sp_v1_int8_scales`]).
    pub int8_scales: Option<PathBuf>,
    /// libtorch intra-op threads.
    pub threads: Option<usize>,
    /// Run the semantic head (ssp).
    pub semantic: bool,
    /// With `semantic`: the dense label map too (`false`: only the keypoints' classes, the
    /// cheaper path SLAM takes; [`SuperPointOptions::label_map`]).
    pub label_map: bool,
    /// Network executor: auto, channels-last, channels-last-unfused, onednn, eager.
    pub backend: String,
}

impl ExtractorSpec {
    /// The command line's defaults for `arch`.
    pub fn new(arch: ExtractorArch) -> Self {
        Self {
            arch,
            weights: None,
            threshold: DEFAULT_THRESHOLD,
            nms: DEFAULT_NMS_RADIUS,
            border: DEFAULT_BORDER,
            top_k: None,
            bilinear: false,
            subpixel: false,
            grid: None,
            device: "cpu".into(),
            precision: "auto".into(),
            int8_scales: None,
            threads: None,
            semantic: false,
            label_map: true,
            backend: "auto".into(),
        }
    }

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

    /// The precision the network runs at: `auto` resolved for the device, this CPU and the
    /// model's int8 scales ([`Self::int8_readiness`]).
    pub fn selected_precision(&self) -> Result<SelectedPrecision> {
        let choice = PrecisionChoice::parse(&self.precision)?;
        let readiness = match choice {
            PrecisionChoice::Auto => self.int8_readiness(),
            PrecisionChoice::Fixed(_) => Int8Readiness::NotValidated,
        };
        Ok(select_precision(
            choice,
            DeviceChoice::parse(&self.device)?,
            CpuFeatures::detect(),
            &readiness,
        ))
    }

    /// The int8 scales file this extractor would use: `--int8-scales`, else sp-v1's default
    /// ([`default_sp_v1_int8_scales`]), else the model folder's
    /// [`MODEL_INT8_SCALES`] beside the weights when it exists.
    pub fn int8_scales_path(&self) -> Result<Option<PathBuf>> {
        Ok(match (&self.int8_scales, self.sp_arch(), &self.weights) {
            (Some(p), _, _) => Some(p.clone()),
            (None, Some(Arch::SpV1), _) => Some(default_sp_v1_int8_scales()?),
            (None, Some(_), Some(w)) => {
                Some(w.with_file_name(MODEL_INT8_SCALES)).filter(|p| p.is_file())
            }
            _ => None,
        })
    }

    /// This extractor's int8 scales file ([`Self::int8_scales_path`]) when it loads and
    /// carries a passing SLAM validation; else why not (no file, unreadable, or the failing
    /// sequences), with the file when there is one.
    pub fn int8_validation(&self) -> std::result::Result<PathBuf, (Option<PathBuf>, String)> {
        let path = self.int8_scales_path().map_err(|e| (None, e.to_string()))?;
        let (Some(path), Some(arch)) = (path, self.sp_arch()) else {
            return Err((None, "no int8 scales file".into()));
        };
        match Int8Scales::load(&path, arch).map(|s| s.slam_ready()) {
            Ok(Ok(())) => Ok(path),
            Ok(Err(why)) => Err((Some(path), why)),
            Err(e) => Err((Some(path), e.to_string())),
        }
    }

    /// [`Self::int8_validation`] as the precision rule reads it.
    pub fn int8_readiness(&self) -> Int8Readiness {
        match self.int8_validation() {
            Ok(path) => Int8Readiness::Validated(path.display().to_string()),
            Err(_) => Int8Readiness::NotValidated,
        }
    }

    /// SuperPoint options.
    pub fn sp_options(&self) -> Result<SuperPointOptions> {
        Ok(SuperPointOptions {
            device: DeviceChoice::parse(&self.device)?,
            precision: self.selected_precision()?.precision,
            threads: self.threads,
            post: self.post(),
            semantic: self.semantic,
            label_map: self.label_map,
            backend: Backend::parse(&self.backend)?,
        })
    }

    /// The SuperPoint architecture, if it is one.
    pub fn sp_arch(&self) -> Option<Arch> {
        self.arch.network()
    }

    /// Builds the SuperPoint extractor (`arch` must be sp-v1, sp or ssp).
    pub fn superpoint(&self) -> Result<SuperPointExtractor> {
        let Some(arch) = self.sp_arch() else {
            bail!("--arch {} is not a SuperPoint network", self.arch);
        };
        let path = match (&self.weights, arch) {
            (Some(p), _) => p.clone(),
            (None, Arch::SpV1) => default_sp_v1_weights(),
            (None, a) => bail!("--arch {} needs --weights FILE.safetensors", a.name()),
        };
        let options = self.sp_options()?;
        let scales = if options.precision == Precision::Int8 {
            let Some(sp) = self.int8_scales_path()? else {
                bail!(
                    "--precision int8 with --arch {} needs --int8-scales FILE or a model folder \
                     with {MODEL_INT8_SCALES} (make one with `ssp weights calibrate`)",
                    arch.name()
                );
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
        if self.semantic && self.arch != ExtractorArch::Ssp {
            bail!("--semantic needs --arch ssp");
        }
        Ok(match self.arch {
            ExtractorArch::Orb => Box::new(OrbExtractor::orb_slam2_kitti()?),
            ExtractorArch::Sift => Box::new(SiftExtractor::new()?),
            _ => Box::new(self.superpoint()?),
        })
    }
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

/// JSON of features, keys in the order width, height, keypoints, descriptors (plus `classes`
/// when semantic classes exist): `ssp extract --json`'s contract.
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
pub fn draw_keypoints(image_path: &Path, f: &Features, out: &Path) -> Result<()> {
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

/// The extractor a run uses and why.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ModelChoice {
    /// Architecture.
    pub arch: ExtractorArch,
    /// Weights file (none for ORB).
    pub weights: Option<PathBuf>,
    /// Where the choice came from, for the user.
    pub source: String,
}

/// Marker file of a model folder whose weights are released for use (one line: which run, and
/// its evaluation). Training writes weight snapshots into its folder while it runs; only a
/// folder holding this marker counts as shipped, so a run in progress is never the default.
pub const SHIPPED_MARKER: &str = "SHIPPED";

/// The trained weights shipped under `models_dir` for an architecture: the first
/// `*.safetensors` (not a training checkpoint) in the folders `models_dir/<arch>*` that hold a
/// [`SHIPPED_MARKER`], taking the folder named exactly `<arch>` first, then the others in name
/// order.
pub fn shipped_weights(models_dir: &Path, arch: &str) -> Option<PathBuf> {
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(models_dir)
        .ok()?
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.join(SHIPPED_MARKER).is_file()
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with(arch))
        })
        .collect();
    dirs.sort_by_key(|d| {
        (
            d.file_name().and_then(|n| n.to_str()) != Some(arch),
            d.clone(),
        )
    });
    dirs.into_iter().find_map(|d| {
        let mut files: Vec<PathBuf> = std::fs::read_dir(&d)
            .ok()?
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.extension().is_some_and(|e| e == "safetensors")
                    && p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| !n.starts_with("checkpoint"))
            })
            .collect();
        files.sort();
        files.into_iter().next()
    })
}

/// File name of a trained model's own vocabulary, beside its weights.
pub const MODEL_VOCABULARY: &str = "vocab.bin";

/// The default vocabulary of a run: for `sp`/`ssp`, whose descriptors depend on the weights,
/// the model folder's [`MODEL_VOCABULARY`] (built with those weights); for `orb` and `sp-v1`
/// the registry's `vocab/<arch>.bin`. `None` when that file does not exist.
pub fn default_vocabulary(model: &ModelChoice, registry: &ModelRegistry) -> Option<PathBuf> {
    let p = match (model.arch, &model.weights) {
        (ExtractorArch::Sp | ExtractorArch::Ssp, Some(w)) => w.parent()?.join(MODEL_VOCABULARY),
        (ExtractorArch::Sp | ExtractorArch::Ssp, None) => return None,
        (a, _) => registry.vocab.join(format!("{}.bin", a.name())),
    };
    p.is_file().then_some(p)
}

/// File name of a trained model's SLAM operating point, beside its weights.
pub const MODEL_EXTRACTOR_SETTINGS: &str = "extractor.toml";

/// A trained model's `extractor.toml`: the keypoint settings its SLAM runs use unless the
/// command line overrides them. Why a file per model: a network's confidence scale depends on
/// its training (our short CPU runs give flatter heatmaps than Magic Leap's sp-v1, so its
/// 0.015 keeps too few points on weakly textured frames), as ORB-SLAM2's FAST thresholds are
/// per detector.
#[derive(Debug, Clone, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct ModelExtractorSettings {
    /// Keypoint confidence threshold (the `--detection-threshold` default).
    pub detection_threshold: Option<f32>,
    /// Why these values (free text, for the reader).
    pub note: Option<String>,
}

impl ModelExtractorSettings {
    /// The settings beside a trained `sp`/`ssp` model's weights; default (none) when the
    /// model has no such file, and for `orb` / `sp-v1`. Errors name the file and the value.
    pub fn for_model(model: &ModelChoice) -> Result<Self> {
        let path = match (model.arch, &model.weights) {
            (ExtractorArch::Sp | ExtractorArch::Ssp, Some(w)) => match w.parent() {
                Some(d) => d.join(MODEL_EXTRACTOR_SETTINGS),
                None => return Ok(Self::default()),
            },
            _ => return Ok(Self::default()),
        };
        if !path.is_file() {
            return Ok(Self::default());
        }
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        let s: Self =
            toml::from_str(&text).with_context(|| format!("invalid {}", path.display()))?;
        if let Some(t) = s.detection_threshold {
            if !(t > 0.0 && t < 1.0) {
                bail!(
                    "{}: detection_threshold = {t}: must be in (0, 1)",
                    path.display()
                );
            }
        }
        Ok(s)
    }
}

/// The one place that decides the model of a run (and of the demo): `arch`/`weights` when
/// given; otherwise the project's default learned model, the shipped `ssp` model in the
/// registry's `ssp*/` folders, falling back to `sp-v1` with Magic Leap's shared weights while
/// no trained `ssp` model is shipped.
pub fn default_model(
    arch: Option<ExtractorArch>,
    weights: Option<PathBuf>,
    registry: &ModelRegistry,
) -> Result<ModelChoice> {
    let models = &registry.models;
    Ok(match (arch, weights) {
        (Some(ExtractorArch::Orb), _) => ModelChoice {
            arch: ExtractorArch::Orb,
            weights: None,
            source: "--arch orb (OpenCV ORB, ORB-SLAM2's KITTI settings)".into(),
        },
        (Some(a), Some(w)) => ModelChoice {
            arch: a,
            weights: Some(w),
            source: "--arch and --weights".into(),
        },
        (Some(ExtractorArch::SpV1), None) => ModelChoice {
            arch: ExtractorArch::SpV1,
            weights: Some(default_sp_v1_weights()),
            source: "--arch sp-v1 with Magic Leap's shared weights".into(),
        },
        (Some(a), None) => match shipped_weights(models, a.name()) {
            Some(w) => ModelChoice {
                arch: a,
                weights: Some(w),
                source: format!("--arch {a} with the shipped model"),
            },
            None => bail!(
                "--arch {a} needs --weights FILE.safetensors: no shipped model in {}/{a}*/ (a \
                 folder holding a {SHIPPED_MARKER} file)",
                models.display(),
            ),
        },
        (None, w) => match (shipped_weights(models, "ssp"), w) {
            (_, Some(w)) => bail!("--weights {} needs --arch (sp-v1, sp or ssp)", w.display()),
            (Some(w), None) => ModelChoice {
                arch: ExtractorArch::Ssp,
                weights: Some(w),
                source: "default: the project's shipped ssp model".into(),
            },
            (None, None) => ModelChoice {
                arch: ExtractorArch::SpV1,
                weights: Some(default_sp_v1_weights()),
                source: format!(
                    "default: no trained ssp model in {}/ssp*/ yet, so sp-v1 with Magic Leap's \
                     shared weights (non-commercial licence)",
                    models.display()
                ),
            },
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registry::RegistryOrigin;
    use ssp_features::Keypoint;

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
        let e = crate::error_chain(&load_image(&tiny).unwrap_err());
        assert!(e.contains("tiny.png") && e.contains("7x7"), "{e}");
        let empty = dir.path().join("empty.png");
        std::fs::write(&empty, b"").unwrap();
        let e = crate::error_chain(&load_image(&empty).unwrap_err());
        assert!(e.contains("empty.png"), "{e}");
    }

    #[test]
    fn architecture_names_round_trip() {
        for a in ExtractorArch::ALL {
            assert_eq!(a.name().parse::<ExtractorArch>(), Ok(a));
        }
        let e = "surf".parse::<ExtractorArch>().unwrap_err();
        assert!(e.contains("surf") && e.contains("sp-v1"), "{e}");
    }

    #[test]
    fn int8_extract_and_its_errors() {
        let Some(img) = ssp_testdata::shared("weights/superpoint_v1/dog_color.jpg") else {
            return;
        };
        let Some(w) = ssp_testdata::shared(SP_V1_WEIGHTS) else {
            return;
        };
        let scales = ssp_testdata::repo_root()
            .join("models")
            .join(SP_V1_INT8_SCALES);
        let spec = |arch, backend: &str, int8_scales: Option<PathBuf>| ExtractorSpec {
            weights: Some(w.clone()),
            border: 10,
            top_k: Some(100),
            bilinear: true,
            precision: "int8".into(),
            int8_scales,
            backend: backend.into(),
            ..ExtractorSpec::new(arch)
        };
        let mut ex = spec(ExtractorArch::SpV1, "auto", Some(scales.clone()))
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
        let chain = |s: ExtractorSpec| crate::error_chain(&s.build().err().unwrap());
        let e = chain(spec(ExtractorArch::Sp, "auto", None));
        assert!(e.contains("--int8-scales"), "{e}");
        let e = chain(spec(ExtractorArch::Sp, "auto", Some(scales.clone())));
        assert!(
            e.contains("sp-v1.scales.json") && e.contains("not sp"),
            "{e}"
        );
        let dir = tempfile::tempdir().unwrap();
        let e = chain(spec(
            ExtractorArch::SpV1,
            "auto",
            Some(dir.path().join("missing.json")),
        ));
        assert!(e.contains("missing.json"), "{e}");
        let e = chain(spec(ExtractorArch::SpV1, "onednn", Some(scales)));
        assert!(e.contains("int8") && e.contains("channels-last"), "{e}");
    }

    #[test]
    fn extract_sp_v1_and_orb_on_the_shared_photo() {
        let Some(img) = ssp_testdata::shared("weights/superpoint_v1/dog_color.jpg") else {
            return;
        };
        let Some(w) = ssp_testdata::shared(SP_V1_WEIGHTS) else {
            return;
        };
        let spec = |arch| ExtractorSpec {
            weights: (arch == ExtractorArch::SpV1).then(|| w.clone()),
            border: 10,
            top_k: Some(100),
            bilinear: true,
            // Magic Leap's reference is f32 (the default `auto` is bf16 on a CPU with AMX).
            precision: "f32".into(),
            ..ExtractorSpec::new(arch)
        };
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("kp.png");
        let mut ex = spec(ExtractorArch::SpV1).build().unwrap();
        let f = ex.extract(&load_image(&img).unwrap()).unwrap();
        assert_eq!(f.len(), 100);
        draw_keypoints(&img, &f, &out).unwrap();
        let drawn = image::open(&out).unwrap();
        assert_eq!((drawn.width(), drawn.height()), (640, 480));
        // Magic Leap's reference strongest point is (547, 297) with score 0.738.
        assert_eq!((f.keypoints[0].x, f.keypoints[0].y), (547.0, 297.0));
        assert!((f.keypoints[0].score - 0.738).abs() < 2e-3);
        let mut orb = spec(ExtractorArch::Orb).build().unwrap();
        assert!(orb.extract(&load_image(&img).unwrap()).unwrap().len() > 500);
        // Wrong combinations are refused.
        let mut bad = spec(ExtractorArch::Orb);
        bad.semantic = true;
        assert!(bad.build().is_err());
        let mut bad = spec(ExtractorArch::Sp);
        bad.weights = None;
        let e = crate::error_chain(&bad.build().err().unwrap());
        assert!(e.contains("--weights"), "{e}");
    }

    #[test]
    fn trained_models_read_the_extractor_settings_beside_their_weights() {
        let dir = tempfile::tempdir().unwrap();
        let w = dir.path().join("ssp-x/ssp.safetensors");
        std::fs::create_dir_all(w.parent().unwrap()).unwrap();
        let model = |arch| ModelChoice {
            arch,
            weights: Some(w.clone()),
            source: String::new(),
        };
        // No file: no settings.
        let none = ModelExtractorSettings::for_model(&model(ExtractorArch::Ssp)).unwrap();
        assert_eq!(none.detection_threshold, None);
        let settings = w.with_file_name(MODEL_EXTRACTOR_SETTINGS);
        std::fs::write(&settings, "detection_threshold = 0.002\nnote = \"x\"\n").unwrap();
        let s = ModelExtractorSettings::for_model(&model(ExtractorArch::Ssp)).unwrap();
        assert_eq!(s.detection_threshold, Some(0.002));
        // sp-v1 ignores a folder's file: its threshold is Magic Leap's.
        let v1 = ModelExtractorSettings::for_model(&model(ExtractorArch::SpV1)).unwrap();
        assert_eq!(v1.detection_threshold, None);
        std::fs::write(&settings, "detection_threshold = 1.5\n").unwrap();
        let e = crate::error_chain(
            &ModelExtractorSettings::for_model(&model(ExtractorArch::Ssp)).unwrap_err(),
        );
        assert!(e.contains("extractor.toml") && e.contains("1.5"), "{e}");
        std::fs::write(&settings, "threshold = 0.002\n").unwrap();
        let e = crate::error_chain(
            &ModelExtractorSettings::for_model(&model(ExtractorArch::Ssp)).unwrap_err(),
        );
        assert!(
            e.contains("extractor.toml") && e.contains("threshold"),
            "{e}"
        );
    }

    #[test]
    fn trained_models_use_the_vocabulary_beside_their_weights() {
        let dir = tempfile::tempdir().unwrap();
        let w = dir.path().join("ssp-x/ssp.safetensors");
        std::fs::create_dir_all(w.parent().unwrap()).unwrap();
        std::fs::write(&w, b"x").unwrap();
        let registry = ModelRegistry::from_models(
            ssp_testdata::repo_root().join("models"),
            RegistryOrigin::CommandLine,
        );
        let model = |arch, weights: Option<PathBuf>| ModelChoice {
            arch,
            weights,
            source: String::new(),
        };
        // No vocab.bin beside the weights: none, not the registry's vocab/ssp.bin.
        assert_eq!(
            default_vocabulary(&model(ExtractorArch::Ssp, Some(w.clone())), &registry),
            None
        );
        std::fs::write(dir.path().join("ssp-x/vocab.bin"), b"x").unwrap();
        assert_eq!(
            default_vocabulary(&model(ExtractorArch::Ssp, Some(w.clone())), &registry),
            Some(dir.path().join("ssp-x/vocab.bin"))
        );
        assert_eq!(
            default_vocabulary(&model(ExtractorArch::Sp, Some(w)), &registry),
            Some(dir.path().join("ssp-x/vocab.bin"))
        );
        // sp-v1 and ORB: the registry's vocabularies.
        let v1 = default_vocabulary(
            &model(ExtractorArch::SpV1, Some(dir.path().join("any.gguf"))),
            &registry,
        );
        assert_eq!(v1, Some(registry.vocab.join("sp-v1.bin")));
        let orb = default_vocabulary(&model(ExtractorArch::Orb, None), &registry);
        assert_eq!(orb, Some(registry.vocab.join("orb.bin")));
    }

    #[test]
    fn default_model_falls_back_to_sp_v1_and_prefers_a_shipped_ssp() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(shipped_weights(dir.path(), "ssp"), None);
        std::fs::create_dir_all(dir.path().join("ssp-uncertainty")).unwrap();
        std::fs::write(
            dir.path().join("ssp-uncertainty/checkpoint.safetensors"),
            b"x",
        )
        .unwrap();
        std::fs::write(dir.path().join("ssp-uncertainty/SHIPPED"), b"x").unwrap();
        assert_eq!(
            shipped_weights(dir.path(), "ssp"),
            None,
            "checkpoints are not models"
        );
        std::fs::remove_file(dir.path().join("ssp-uncertainty/SHIPPED")).unwrap();
        std::fs::write(dir.path().join("ssp-uncertainty/b.safetensors"), b"x").unwrap();
        assert_eq!(
            shipped_weights(dir.path(), "ssp"),
            None,
            "a training run in progress is not shipped"
        );
        std::fs::write(dir.path().join("ssp-uncertainty/SHIPPED"), b"x").unwrap();
        assert_eq!(
            shipped_weights(dir.path(), "ssp"),
            Some(dir.path().join("ssp-uncertainty/b.safetensors"))
        );
        std::fs::create_dir_all(dir.path().join("ssp")).unwrap();
        std::fs::write(dir.path().join("ssp/a.safetensors"), b"x").unwrap();
        std::fs::write(dir.path().join("ssp/SHIPPED"), b"x").unwrap();
        assert_eq!(
            shipped_weights(dir.path(), "ssp"),
            Some(dir.path().join("ssp/a.safetensors")),
            "the folder named exactly after the architecture comes first"
        );
        assert_eq!(shipped_weights(dir.path(), "sp"), None);

        let empty =
            ModelRegistry::from_models(dir.path().join("empty"), RegistryOrigin::CommandLine);
        let orb = default_model(Some(ExtractorArch::Orb), None, &empty).unwrap();
        assert_eq!((orb.arch, orb.weights), (ExtractorArch::Orb, None));
        let d = default_model(None, None, &empty).unwrap();
        assert_eq!(d.arch, ExtractorArch::SpV1);
        assert!(d.weights.unwrap().ends_with("superpoint.gguf"));
        assert!(d.source.contains("no trained ssp model"), "{}", d.source);
        let tree = ModelRegistry::from_models(
            ssp_testdata::repo_root().join("models"),
            RegistryOrigin::SourceTree,
        );
        let d = default_model(None, None, &tree).unwrap();
        let shipped = shipped_weights(&tree.models, "ssp").unwrap();
        assert_eq!((d.arch, d.weights), (ExtractorArch::Ssp, Some(shipped)));
        assert!(default_model(None, Some("w.safetensors".into()), &tree).is_err());
    }
}
