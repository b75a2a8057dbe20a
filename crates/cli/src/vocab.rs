//! `ssp vocab`: build, describe and try bag-of-words vocabularies.
//!
//! - `ssp vocab build --arch ARCH [--weights W] --images DIR|SEQUENCE ... --k 10 --levels 5
//!   --out vocab/NAME.bin`: extracts features of every image (a folder of images, or a KITTI
//!   sequence folder whose `image_0`/`image_2`/`image_02/data` is used), keeps the
//!   `--max-features` strongest per image, and builds a vocabulary tree by hierarchical k-means
//!   (see `ssp_slam::bow::vocabulary`), in parallel with rayon.
//! - `ssp vocab info FILE`: header, size and load time of a vocabulary file.
//! - `ssp vocab score --vocab FILE --arch ARCH IMAGE...`: the matrix of DBoW2 L1 scores between
//!   the images' bags of words (place-recognition check).

use crate::extract::{load_image, ExtractorArgs};
use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use ssp_features::{Descriptors, Extractor};
use ssp_slam::bow::{BowVector, DescriptorRows, Vocabulary, VocabularyParams};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Image file extensions read from a folder.
/// Sub-folders tried, in order, when `--images` names a sequence folder (KITTI odometry left
/// grey, left colour, KITTI raw left colour).
const SEQUENCE_SUBDIRS: &[&str] = &["image_0", "image_2", "image_02/data", "image_00/data"];
/// Default number of features kept per training image (ORB-SLAM2 extracts 1000–2000 per frame).
const DEFAULT_MAX_FEATURES: usize = 1000;
/// Depth of the direct index used by `vocab score` (ORB-SLAM2: 4 levels above the leaves of 6).
const SCORE_DI_DEPTH: u32 = 2;

/// `ssp vocab` subcommands.
#[derive(Debug, Subcommand)]
pub enum VocabCommand {
    /// Build a vocabulary from the features of a set of images.
    Build(BuildArgs),
    /// Describe a vocabulary file (and time its loading).
    Info(InfoArgs),
    /// L1 scores between the bags of words of images.
    Score(ScoreArgs),
}

/// Arguments of `ssp vocab build`.
#[derive(Debug, Args)]
pub struct BuildArgs {
    #[command(flatten)]
    pub extractor: ExtractorArgs,
    /// Image folders or sequence folders (repeatable).
    #[arg(long, num_args = 1.., required = true)]
    pub images: Vec<PathBuf>,
    /// Branching factor.
    #[arg(long, default_value_t = ssp_slam::bow::vocabulary::DEFAULT_K)]
    pub k: usize,
    /// Depth of the tree.
    #[arg(long, default_value_t = ssp_slam::bow::vocabulary::DEFAULT_LEVELS)]
    pub levels: usize,
    /// Output file.
    #[arg(long)]
    pub out: PathBuf,
    /// Strongest features kept per image.
    #[arg(long, default_value_t = DEFAULT_MAX_FEATURES)]
    pub max_features: usize,
    /// Use every N-th image of each folder.
    #[arg(long, default_value_t = 1)]
    pub step: usize,
    /// At most this many images in total (after --step).
    #[arg(long)]
    pub max_images: Option<usize>,
    /// Seed of the k-means++ seeding.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Maximum Lloyd iterations per node.
    #[arg(long, default_value_t = ssp_slam::bow::vocabulary::DEFAULT_MAX_ITERATIONS)]
    pub max_iterations: usize,
}

/// Arguments of `ssp vocab info`.
#[derive(Debug, Args)]
pub struct InfoArgs {
    /// The vocabulary file.
    pub file: PathBuf,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `ssp vocab score`.
#[derive(Debug, Args)]
pub struct ScoreArgs {
    /// The vocabulary file.
    #[arg(long)]
    pub vocab: PathBuf,
    #[command(flatten)]
    pub extractor: ExtractorArgs,
    /// Strongest features kept per image.
    #[arg(long, default_value_t = DEFAULT_MAX_FEATURES)]
    pub max_features: usize,
    /// Images to compare (at least two).
    #[arg(required = true, num_args = 2..)]
    pub images: Vec<PathBuf>,
}

/// Runs `ssp vocab`.
pub fn run(cmd: VocabCommand, quiet: bool) -> Result<()> {
    match cmd {
        VocabCommand::Build(a) => build(a, quiet),
        VocabCommand::Info(a) => info(a),
        VocabCommand::Score(a) => score(a),
    }
}

/// The images of a folder (sorted), or of the image sub-folder of a sequence folder.
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>> {
    if !dir.is_dir() {
        bail!("{}: not a folder", dir.display());
    }
    let folder = SEQUENCE_SUBDIRS
        .iter()
        .map(|s| dir.join(s))
        .find(|d| d.is_dir())
        .unwrap_or_else(|| dir.to_path_buf());
    Ok(ssp_datasets::image_io::list_images(&folder)?)
}

/// Extracts the strongest `max_features` descriptors of an image.
pub fn image_descriptors(
    extractor: &mut dyn Extractor,
    path: &Path,
    max_features: usize,
) -> Result<Descriptors> {
    let img = load_image(path)?;
    let f = extractor
        .extract(&img)
        .with_context(|| format!("feature extraction failed on {}", path.display()))?;
    // Keypoints are sorted by decreasing score (Extractor contract).
    let keep: Vec<usize> = (0..f.len().min(max_features)).collect();
    Ok(f.descriptors.select(&keep))
}

fn bar(len: u64, quiet: bool, msg: &str) -> ProgressBar {
    if quiet {
        return ProgressBar::hidden();
    }
    let pb = ProgressBar::new(len);
    if let Ok(style) =
        ProgressStyle::with_template("{msg} [{elapsed_precise}] {bar:40} {pos}/{len} ({eta})")
    {
        pb.set_style(style);
    }
    pb.set_message(msg.to_string());
    pb
}

fn build(a: BuildArgs, quiet: bool) -> Result<()> {
    if a.step == 0 {
        bail!("--step must be at least 1");
    }
    let mut images = Vec::new();
    for dir in &a.images {
        images.extend(list_images(dir)?.into_iter().step_by(a.step));
    }
    if let Some(m) = a.max_images {
        images.truncate(m);
    }
    if images.is_empty() {
        bail!("no training images (--max-images 0?)");
    }
    let mut extractor = a.extractor.build()?;
    let name = extractor.name().to_string();
    let t0 = Instant::now();
    let pb = bar(images.len() as u64, quiet, "extracting");
    let mut all = Vec::with_capacity(images.len());
    for path in &images {
        all.push(image_descriptors(extractor.as_mut(), path, a.max_features)?);
        pb.inc(1);
    }
    pb.finish_and_clear();
    let extract_s = t0.elapsed().as_secs_f64();
    let rows: Vec<DescriptorRows> = all.iter().map(|d| d.rows()).collect();
    let n_desc: usize = rows.iter().map(|r| r.len()).sum();
    let params = VocabularyParams {
        k: a.k,
        levels: a.levels,
        seed: a.seed,
        max_iterations: a.max_iterations,
    };
    let t1 = Instant::now();
    let pb = bar(a.levels as u64, quiet, "k-means levels");
    let progress = |level: usize, _levels: usize| pb.set_position(level as u64);
    let voc = Vocabulary::build(&rows, &name, &params, &progress)
        .with_context(|| format!("building the vocabulary for {}", a.out.display()))?;
    pb.finish_and_clear();
    let build_s = t1.elapsed().as_secs_f64();
    if let Some(parent) = a.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("cannot create {}", parent.display()))?;
    }
    voc.save(&a.out)?;
    let size = std::fs::metadata(&a.out).map(|m| m.len()).unwrap_or(0);
    println!(
        "{}: {} vocabulary, k = {}, L = {}, {} words, {} nodes, from {} images / {} descriptors; \
         extraction {:.1} s, k-means {:.1} s, {:.2} MB",
        a.out.display(),
        name,
        voc.k(),
        voc.levels(),
        voc.n_words(),
        voc.n_nodes(),
        images.len(),
        n_desc,
        extract_s,
        build_s,
        size as f64 / 1e6
    );
    Ok(())
}

fn info(a: InfoArgs) -> Result<()> {
    let t0 = Instant::now();
    let voc = Vocabulary::load(&a.file)?;
    let load_ms = t0.elapsed().as_secs_f64() * 1e3;
    let size = std::fs::metadata(&a.file).map(|m| m.len()).unwrap_or(0);
    if a.json {
        let v = serde_json::json!({
            "file": a.file.display().to_string(),
            "extractor": voc.extractor(),
            "descriptor_kind": format!("{:?}", voc.kind()).to_lowercase(),
            "descriptor_length": voc.dim(),
            "k": voc.k(),
            "levels": voc.levels(),
            "words": voc.n_words(),
            "nodes": voc.n_nodes(),
            "training_images": voc.n_training_images(),
            "bytes": size,
            "load_ms": load_ms,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
    } else {
        println!("file               {}", a.file.display());
        println!("extractor          {}", voc.extractor());
        println!("descriptors        {:?}, length {}", voc.kind(), voc.dim());
        println!("k, L               {}, {}", voc.k(), voc.levels());
        println!("words / nodes      {} / {}", voc.n_words(), voc.n_nodes());
        println!("training images    {}", voc.n_training_images());
        println!("size               {:.2} MB", size as f64 / 1e6);
        println!("load time          {load_ms:.1} ms");
    }
    Ok(())
}

/// Bags of words of images with `voc`, checking the extractor matches the vocabulary.
pub fn image_bows(
    voc: &Vocabulary,
    extractor: &mut dyn Extractor,
    images: &[PathBuf],
    max_features: usize,
) -> Result<Vec<BowVector>> {
    if extractor.name() != voc.extractor() {
        bail!(
            "the vocabulary was built for extractor {}, not {}",
            voc.extractor(),
            extractor.name()
        );
    }
    images
        .iter()
        .map(|p| {
            let d = image_descriptors(extractor, p, max_features)?;
            let rows = d.rows();
            Ok(voc.transform(&rows, SCORE_DI_DEPTH)?.0)
        })
        .collect()
}

fn score(a: ScoreArgs) -> Result<()> {
    let voc = Vocabulary::load(&a.vocab)?;
    let mut extractor = a.extractor.build()?;
    let bows = image_bows(&voc, extractor.as_mut(), &a.images, a.max_features)?;
    let names: Vec<String> = a
        .images
        .iter()
        .map(|p| {
            p.file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default()
        })
        .collect();
    print!("{:>16}", "");
    for n in &names {
        print!(" {n:>14}");
    }
    println!();
    for (i, bi) in bows.iter().enumerate() {
        print!("{:>16}", names[i]);
        for bj in &bows {
            print!(" {:>14.4}", bi.l1_score(bj));
        }
        println!();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::extract::ArchArg;
    use clap::Parser;

    fn root() -> PathBuf {
        ssp_testdata::repo_root()
    }

    #[derive(Debug, Parser)]
    struct Wrap {
        #[command(flatten)]
        e: ExtractorArgs,
    }

    fn extractor(arch: &str) -> Box<dyn Extractor> {
        let weights = ssp_testdata::data_dir().join("weights/superpoint_v1/superpoint.gguf");
        let w = weights.to_string_lossy().into_owned();
        let args = Wrap::parse_from(["x", "--arch", arch, "--weights", &w]).e;
        assert!(matches!(args.arch, ArchArg::Orb | ArchArg::SpV1));
        args.build().unwrap()
    }

    /// Place recognition on real images: KITTI 06 frames 435 and 436 (same place) score higher
    /// against each other than against frames 01, 12 and 13 (elsewhere).
    fn kitti06_place_recognition(vocab: &str, arch: &str) {
        let Some(frames) = ssp_testdata::shared("kitti/frames") else {
            return;
        };
        let voc = Vocabulary::load(&root().join("vocab").join(vocab)).unwrap();
        let mut ex = extractor(arch);
        let names = [
            "kitti06-435",
            "kitti06-436",
            "kitti06-01",
            "kitti06-12",
            "kitti06-13",
        ];
        let paths: Vec<PathBuf> = names
            .iter()
            .map(|n| frames.join(format!("{n}.png")))
            .collect();
        let b = image_bows(&voc, ex.as_mut(), &paths, DEFAULT_MAX_FEATURES).unwrap();
        let same = b[0].l1_score(&b[1]);
        for (j, other) in b.iter().enumerate().skip(2) {
            let s0 = b[0].l1_score(other);
            let s1 = b[1].l1_score(other);
            assert!(
                same > s0 && same > s1,
                "{arch}: s(435, 436) = {same:.4} vs s(435, {n}) = {s0:.4}, s(436, {n}) = {s1:.4}",
                n = names[j]
            );
        }
    }

    #[test]
    fn kitti06_place_recognition_orb() {
        kitti06_place_recognition("orb.bin", "orb");
    }

    #[test]
    fn kitti06_place_recognition_sp_v1() {
        kitti06_place_recognition("sp-v1.bin", "sp-v1");
    }

    #[test]
    fn shipped_vocabularies_load_fast_and_name_their_extractor() {
        for (file, name, kind) in [
            ("orb.bin", "orb", ssp_features::DescriptorKind::Binary),
            ("sp-v1.bin", "sp-v1", ssp_features::DescriptorKind::Float),
        ] {
            let path = root().join("vocab").join(file);
            let v = Vocabulary::load(&path).unwrap();
            assert_eq!((v.extractor(), v.kind()), (name, kind));
            assert!(std::fs::metadata(&path).unwrap().len() < 20_000_000);
        }
        // A vocabulary of the other descriptor kind is refused with a clear error.
        let e = Vocabulary::load_for(
            &root().join("vocab/orb.bin"),
            ssp_features::DescriptorKind::Float,
            256,
            Some("sp-v1"),
        )
        .unwrap_err();
        assert!(e.to_string().contains("orb.bin"), "{e}");
    }

    #[test]
    fn empty_image_folder_is_a_clear_error() {
        let dir = std::env::temp_dir().join(format!("ssp-vocab-empty-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("notes.txt"), "not an image").unwrap();
        let e = list_images(&dir).unwrap_err();
        assert!(e.to_string().contains("no images"), "{e}");
        assert!(e.to_string().contains(&dir.display().to_string()), "{e}");
        let e = list_images(&dir.join("missing")).unwrap_err();
        assert!(e.to_string().contains("not a folder"), "{e}");
    }
}
