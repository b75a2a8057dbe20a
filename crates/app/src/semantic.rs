//! The semantic head measured: `ssp eval semantic` (a folder of images against a folder of
//! label PNGs: per-class IoU, mIoU, pixel accuracy and the movable classes' union, maths in
//! [`ssp_eval::semantic`]) and the label-map files of `ssp extract --semantic`.
//!
//! Labels are single-channel PNGs of class ids (8 or 16 bit) of the image's own size, paired
//! with the images by file stem: CamVid's SegNet split (`val/` with `valannot/`, ids 0..10 and
//! 11 = void) and the renderer's `image_0/` with `semantic_0/` fit directly. The network runs
//! on the image scaled by `input_scale` (area average, [`ssp_features::ScaledInput`]); its
//! label map comes back to the label size by nearest neighbour, so the metric is always taken
//! at the labels' resolution.

use std::path::{Path, PathBuf};

use serde::Serialize;
use ssp_eval::semantic::{Confusion, SemanticReport};
use ssp_features::{Extractor, LabelMap, ScaledInput};

use crate::extractor::load_image;
use crate::{bail, Context, Result};

/// The movable classes of CamVid (and of the renderer): what dynamic-point filtering removes.
pub const DEFAULT_MOVABLE: [&str; 3] = ["Car", "Pedestrian", "Bicyclist"];

/// CamVid's void id (SegNet split): labelled "unknown", not counted.
pub const CAMVID_VOID: u16 = 11;

/// How `ssp eval semantic` runs.
#[derive(Debug, Clone, PartialEq)]
pub struct SemanticEvalOptions {
    /// Network input scale (1: the images' own size).
    pub input_scale: f32,
    /// Label id that is not counted.
    pub ignore: u16,
    /// Class names of the union scored against the rest (case-insensitive).
    pub movable: Vec<String>,
    /// Write each prediction here: `<stem>.png` (class ids) and `<stem>_colour.png`.
    pub predictions: Option<PathBuf>,
    /// Evaluate only the first N images (sorted by name).
    pub limit: Option<usize>,
}

impl Default for SemanticEvalOptions {
    fn default() -> Self {
        Self {
            input_scale: 1.0,
            ignore: CAMVID_VOID,
            movable: DEFAULT_MOVABLE.iter().map(|s| s.to_string()).collect(),
            predictions: None,
            limit: None,
        }
    }
}

/// One image's figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ImageScore {
    /// File stem.
    pub stem: String,
    /// Labelled pixels.
    pub pixels: u64,
    /// Pixel accuracy.
    pub pixel_accuracy: Option<f64>,
    /// IoU of the movable union in this image (`null` when neither labelled nor predicted).
    pub movable_iou: Option<f64>,
}

/// What `ssp eval semantic` reports.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SemanticEvaluation {
    /// The whole set.
    #[serde(flatten)]
    pub report: SemanticReport,
    /// The network's input scale.
    pub input_scale: f32,
    /// Per image.
    pub per_image: Vec<ImageScore>,
    /// Network plus post-processing seconds, summed.
    pub seconds: f64,
}

/// A label image: class ids, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelImage {
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
    /// Class ids.
    pub labels: Vec<u16>,
}

/// Reads a single-channel 8- or 16-bit PNG of class ids.
pub fn read_label_png(path: &Path) -> Result<LabelImage> {
    let img = image::ImageReader::open(path)
        .with_context(|| format!("cannot open label image {}", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("cannot read label image {}", path.display()))?
        .decode()
        .with_context(|| format!("cannot decode label image {}", path.display()))?;
    let (width, height) = (img.width() as usize, img.height() as usize);
    let labels: Vec<u16> = match img {
        image::DynamicImage::ImageLuma8(b) => b.into_raw().into_iter().map(u16::from).collect(),
        image::DynamicImage::ImageLuma16(b) => b.into_raw(),
        other => bail!(
            "{}: a label image must hold one channel of class ids (8 or 16 bit), this one is \
             {:?} (a colour-coded label PNG must be converted to ids first)",
            path.display(),
            other.color()
        ),
    };
    Ok(LabelImage {
        width,
        height,
        labels,
    })
}

/// Writes a label map as an 8-bit PNG of class ids (ids above 255 are an error).
pub fn write_label_png(path: &Path, map: &LabelMap) -> Result<()> {
    let ids = map
        .labels
        .iter()
        .map(|&c| u8::try_from(c))
        .collect::<std::result::Result<Vec<u8>, _>>()
        .map_err(|_| {
            crate::AppError::msg(format!(
                "{}: class ids above 255 do not fit an 8-bit label PNG",
                path.display()
            ))
        })?;
    let buf = image::GrayImage::from_raw(map.width as u32, map.height as u32, ids)
        .context("label map size does not match its pixels")?;
    buf.save(path)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// The colour of class `c` in previews: the SegNet CamVid palette of the renderer
/// ([`ssp_synth::CLASS_COLOURS`]; void and classes beyond it black).
pub fn class_colour(c: u16) -> [u8; 3] {
    ssp_synth::CLASS_COLOURS
        .get(usize::from(c))
        .copied()
        .unwrap_or([0, 0, 0])
}

/// Writes a label map coloured by class.
pub fn write_label_colour_png(path: &Path, map: &LabelMap) -> Result<()> {
    let rgb: Vec<u8> = map.labels.iter().flat_map(|&c| class_colour(c)).collect();
    let buf = image::RgbImage::from_raw(map.width as u32, map.height as u32, rgb)
        .context("label map size does not match its pixels")?;
    buf.save(path)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// The colour preview's path beside a class-id PNG: `a/b.png` → `a/b_colour.png`.
pub fn colour_path(ids: &Path) -> PathBuf {
    let stem = ids
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    ids.with_file_name(format!("{stem}_colour.png"))
}

/// The images of `images` (sorted by name) with the label file of the same stem in `labels`
/// (`.png`); an image without its label is an error naming both.
pub fn pair_images(images: &Path, labels: &Path) -> Result<Vec<(String, PathBuf, PathBuf)>> {
    let files = ssp_datasets::image_io::list_images(images)
        .with_context(|| format!("cannot list the images in {}", images.display()))?;
    files
        .into_iter()
        .map(|p| {
            let stem = p
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            let l = labels.join(format!("{stem}.png"));
            if !l.is_file() {
                bail!(
                    "{} has no label image: {} does not exist",
                    p.display(),
                    l.display()
                );
            }
            Ok((stem, p, l))
        })
        .collect()
}

/// The class ids of `names` among `classes` (case-insensitive); an unknown name is an error
/// listing the known ones.
pub fn class_ids(names: &[String], classes: &[String]) -> Result<Vec<usize>> {
    names
        .iter()
        .map(|n| {
            classes
                .iter()
                .position(|c| c.eq_ignore_ascii_case(n))
                .with_context(|| {
                    format!(
                        "class {n:?} is not one of the model's classes ({})",
                        classes.join(", ")
                    )
                })
        })
        .collect()
}

/// Evaluates `extractor`'s semantic head (it must run it: `semantic = true`) on the image /
/// label pairs of two folders.
pub fn evaluate_semantic(
    extractor: Box<dyn Extractor>,
    images: &Path,
    labels: &Path,
    opts: &SemanticEvalOptions,
) -> Result<SemanticEvaluation> {
    let mut pairs = pair_images(images, labels)?;
    if let Some(n) = opts.limit {
        pairs.truncate(n);
    }
    let mut ex: Box<dyn Extractor> = if opts.input_scale == 1.0 {
        extractor
    } else {
        Box::new(
            ScaledInput::new(extractor, opts.input_scale)
                .with_context(|| format!("input scale {} is not usable", opts.input_scale))?,
        )
    };
    if let Some(dir) = &opts.predictions {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    }
    let mut total: Option<(Confusion, Vec<String>, Vec<usize>)> = None;
    let mut per_image = Vec::with_capacity(pairs.len());
    let mut seconds = 0.0;
    for (stem, image_path, label_path) in &pairs {
        let truth = read_label_png(label_path)?;
        let image = load_image(image_path)?;
        if (image.width(), image.height()) != (truth.width, truth.height) {
            bail!(
                "{} is {}x{} but its labels {} are {}x{}",
                image_path.display(),
                image.width(),
                image.height(),
                label_path.display(),
                truth.width,
                truth.height
            );
        }
        let t0 = std::time::Instant::now();
        let f = ex
            .extract(&image)
            .with_context(|| format!("extraction failed on {}", image_path.display()))?;
        seconds += t0.elapsed().as_secs_f64();
        let Some(pred) = f.labels else {
            bail!(
                "{} gives no label map: the model has no semantic head (only ssp has one)",
                ex.name()
            );
        };
        let (confusion, _, union) = match &mut total {
            Some(t) => t,
            None => {
                let names = if pred.class_names.is_empty() {
                    CAMVID_CLASS_NAMES.iter().map(|s| s.to_string()).collect()
                } else {
                    pred.class_names.clone()
                };
                let union = class_ids(&opts.movable, &names)?;
                total.insert((Confusion::new(names.len()), names, union))
            }
        };
        let classes = confusion.classes();
        if let Some((i, &v)) = truth
            .labels
            .iter()
            .enumerate()
            .find(|&(_, &v)| v != opts.ignore && usize::from(v) >= classes)
        {
            bail!(
                "{}: pixel ({}, {}) has label {v}, outside the model's {classes} classes and not \
                 the ignore id {}",
                label_path.display(),
                i % truth.width,
                i / truth.width,
                opts.ignore
            );
        }
        let mut one = Confusion::new(classes);
        one.add(&truth.labels, &pred.labels, opts.ignore);
        confusion.merge(&one);
        per_image.push(ImageScore {
            stem: stem.clone(),
            pixels: one.total(),
            pixel_accuracy: one.pixel_accuracy(),
            movable_iou: one.union_iou(union).0,
        });
        if let Some(dir) = &opts.predictions {
            let ids = dir.join(format!("{stem}.png"));
            write_label_png(&ids, &pred)?;
            write_label_colour_png(&colour_path(&ids), &pred)?;
        }
        tracing::debug!(
            "{stem}: pixel accuracy {:.3}",
            one.pixel_accuracy().unwrap_or(0.0)
        );
    }
    let Some((confusion, names, union)) = total else {
        bail!("no image evaluated in {}", images.display());
    };
    Ok(SemanticEvaluation {
        report: SemanticReport::new(&confusion, pairs.len(), &names, &union),
        input_scale: opts.input_scale,
        per_image,
        seconds,
    })
}

/// CamVid's class names (SegNet split), for weights that carry none.
pub use ssp_features::weights::CAMVID_CLASS_NAMES;

/// The report as a table for the terminal.
pub fn semantic_text(e: &SemanticEvaluation) -> String {
    let fmt = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.3}"));
    let r = &e.report;
    let mut s = format!(
        "{} images, {} labelled pixels, input scale {}\n\n| class | IoU | labelled px | predicted px |\n|---|---|---|---|\n",
        r.images, r.pixels, e.input_scale
    );
    for c in &r.classes {
        s.push_str(&format!(
            "| {} | {} | {} | {} |\n",
            c.name,
            fmt(c.iou),
            c.truth_pixels,
            c.predicted_pixels
        ));
    }
    s.push_str(&format!(
        "\nmIoU {} · pixel accuracy {}\nmovable ({}) against the rest: IoU {} · rest {} · binary mIoU {}\n",
        fmt(r.miou),
        fmt(r.pixel_accuracy),
        r.union.classes.join(" + "),
        fmt(r.union.iou),
        fmt(r.union.rest_iou),
        fmt(r.union.miou)
    ));
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn label_pngs_round_trip_and_colour_ones_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let map = LabelMap {
            width: 3,
            height: 2,
            labels: vec![0, 1, 2, 8, 9, 11],
            class_names: vec![],
        };
        let p = dir.path().join("a.png");
        write_label_png(&p, &map).unwrap();
        let back = read_label_png(&p).unwrap();
        assert_eq!((back.width, back.height), (3, 2));
        assert_eq!(back.labels, map.labels);
        let c = colour_path(&p);
        assert_eq!(c, dir.path().join("a_colour.png"));
        write_label_colour_png(&c, &map).unwrap();
        let e = read_label_png(&c).unwrap_err().to_string();
        assert!(e.contains("one channel of class ids"), "{e}");
        let rgb = image::open(&c).unwrap().to_rgb8();
        assert_eq!(rgb.get_pixel(0, 1).0, ssp_synth::CLASS_COLOURS[8]);
    }

    #[test]
    fn images_without_labels_and_unknown_classes_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let (im, lb) = (dir.path().join("im"), dir.path().join("lb"));
        std::fs::create_dir_all(&im).unwrap();
        std::fs::create_dir_all(&lb).unwrap();
        image::GrayImage::new(8, 8).save(im.join("x.png")).unwrap();
        let e = pair_images(&im, &lb).unwrap_err().to_string();
        assert!(e.contains("x.png has no label image"), "{e}");
        let names: Vec<String> = CAMVID_CLASS_NAMES.iter().map(|s| s.to_string()).collect();
        assert_eq!(
            class_ids(&["car".into(), "Bicyclist".into()], &names).unwrap(),
            vec![8, 10]
        );
        let e = class_ids(&["Truck".into()], &names)
            .unwrap_err()
            .to_string();
        assert!(e.contains("\"Truck\" is not one of"), "{e}");
    }
}
