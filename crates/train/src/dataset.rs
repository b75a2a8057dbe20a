//! Folders of real images with pseudo-ground-truth keypoints and optional semantic labels.
//!
//! Layout (documented for users; CamVid in `../shared/data/camvid/` fits it directly):
//! * `images/`: images (`png`, `jpg`, `jpeg`, `ppm`, `pgm`, `bmp`); sorted by file name;
//!   converted to grey as `0.299 R + 0.587 G + 0.114 B` in [0, 1] (`ssp-features`' `GrayImage`)
//!   and resized bilinearly to the training size. Unreadable files are skipped with a warning
//!   and counted.
//! * `keypoints/<stem>.txt`: one keypoint per line, `x y [score]`, in pixels of the training size
//!   (what `ssp train export-labels` writes at the same size); `#` starts a comment.
//! * `semantic/<stem>.png` (ssp): 8-bit class ids of the *original* image size (checked), resized
//!   by nearest neighbour; CamVid uses 0..10 and 11 = void. A COCO-style panoptic set is used by
//!   first converting its PNGs to such per-pixel class-id maps (133 classes as the SSp paper),
//!   and setting `num_classes = 133` and the void id as `ignore_index`.

use std::path::{Path, PathBuf};

use crate::error::{io_err, Result, TrainError};
use crate::warp::bilinear;

/// Image extensions read.
pub const IMAGE_EXTENSIONS: [&str; 7] = ["png", "jpg", "jpeg", "ppm", "pgm", "bmp", "pnm"];

/// One image of a folder data set.
#[derive(Debug, Clone, PartialEq)]
pub struct Item {
    /// File stem.
    pub stem: String,
    /// Grey pixels at the training size.
    pub image: Vec<f32>,
    /// Keypoints (training size).
    pub keypoints: Vec<(f32, f32)>,
    /// Class ids (training size).
    pub semantic: Option<Vec<u8>>,
}

/// Lists the image files of a folder, sorted.
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io_err(dir))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
        })
        .collect();
    v.sort();
    Ok(v)
}

/// Every `stride`-th file of [`list_images`] (indices 0, s, 2s, … of the sorted listing).
pub fn list_images_strided(dir: &Path, stride: usize) -> Result<Vec<PathBuf>> {
    if stride == 0 {
        return Err(TrainError::InvalidConfig {
            name: "stride",
            value: "0".into(),
            reason: "must be at least 1".into(),
        });
    }
    Ok(list_images(dir)?.into_iter().step_by(stride).collect())
}

/// Bilinear resize of a `sw x sh` image to `dw x dh` (pixel-centre aligned).
pub fn resize(src: &[f32], sw: usize, sh: usize, dw: usize, dh: usize) -> Vec<f32> {
    if sw == dw && sh == dh {
        return src.to_vec();
    }
    let (fx, fy) = (sw as f64 / dw as f64, sh as f64 / dh as f64);
    let mut out = vec![0.0f32; dw * dh];
    for y in 0..dh {
        for x in 0..dw {
            let sx = ((x as f64 + 0.5) * fx - 0.5).clamp(0.0, (sw - 1) as f64);
            let sy = ((y as f64 + 0.5) * fy - 0.5).clamp(0.0, (sh - 1) as f64);
            out[y * dw + x] = bilinear(src, sw, sh, sx, sy).unwrap_or(0.0);
        }
    }
    out
}

/// Nearest-neighbour resize of a class-id map.
pub fn resize_nearest(src: &[u8], sw: usize, sh: usize, dw: usize, dh: usize) -> Vec<u8> {
    let mut out = vec![0u8; dw * dh];
    for y in 0..dh {
        let sy = (((y as f64 + 0.5) * sh as f64 / dh as f64) as usize).min(sh - 1);
        for x in 0..dw {
            let sx = (((x as f64 + 0.5) * sw as f64 / dw as f64) as usize).min(sw - 1);
            out[y * dw + x] = src[sy * sw + sx];
        }
    }
    out
}

/// Loads a grey image resized to `w x h`; `Ok(None)` (with a warning) when it cannot be decoded.
pub fn load_gray(path: &Path, w: usize, h: usize) -> Result<Option<(Vec<f32>, usize, usize)>> {
    match ssp_features::GrayImage::load(path) {
        Ok(g) => Ok(Some((
            resize(g.data(), g.width(), g.height(), w, h),
            g.width(),
            g.height(),
        ))),
        Err(e) => {
            tracing::warn!("skipping {}: {e}", path.display());
            Ok(None)
        }
    }
}

/// Parses a keypoint file (`x y [score]` per line).
pub fn read_keypoints(path: &Path) -> Result<Vec<(f32, f32)>> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let l = line.split('#').next().unwrap_or("").trim();
        if l.is_empty() {
            continue;
        }
        let err = |reason: String| TrainError::LabelFile {
            path: path.to_path_buf(),
            line: i + 1,
            text: line.to_string(),
            reason,
        };
        let f: Vec<f32> = l
            .split_whitespace()
            .map(|s| s.parse::<f32>().map_err(|e| err(format!("`{s}`: {e}"))))
            .collect::<Result<_>>()?;
        if f.len() < 2 || f.len() > 3 || !f.iter().all(|v| v.is_finite()) {
            return Err(err("expected `x y [score]` with finite numbers".into()));
        }
        out.push((f[0], f[1]));
    }
    Ok(out)
}

/// Writes keypoints `x y score` atomically (temp file + rename).
pub fn write_keypoints(path: &Path, kps: &[(f32, f32, f32)]) -> Result<()> {
    let mut s = String::from("# x y score (pixels of the label size)\n");
    for (x, y, c) in kps {
        s.push_str(&format!("{x:.2} {y:.2} {c:.5}\n"));
    }
    let tmp = crate::checkpoint::temp_path(path);
    std::fs::write(&tmp, s).map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io_err(path))
}

/// Reads a class-id PNG and checks its size against the image's.
pub fn read_semantic(
    path: &Path,
    image_w: usize,
    image_h: usize,
    w: usize,
    h: usize,
) -> Result<Vec<u8>> {
    let img = image::open(path).map_err(|e| TrainError::Image {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    let l = img.to_luma8();
    let (lw, lh) = (l.width() as usize, l.height() as usize);
    if lw != image_w || lh != image_h {
        return Err(TrainError::LabelSize {
            path: path.to_path_buf(),
            label_w: lw,
            label_h: lh,
            image_w,
            image_h,
        });
    }
    Ok(resize_nearest(l.as_raw(), lw, lh, w, h))
}

/// Loads a folder data set (see the module doc); returns the items and the skipped count.
pub fn load_folder(
    images: &Path,
    keypoints: Option<&Path>,
    semantic: Option<&Path>,
    w: usize,
    h: usize,
) -> Result<(Vec<Item>, usize)> {
    load_folder_strided(images, keypoints, semantic, w, h, 1)
}

/// [`load_folder`] on every `stride`-th image of the sorted listing (indices 0, s, 2s, …; a
/// stride of 0 is an error).
pub fn load_folder_strided(
    images: &Path,
    keypoints: Option<&Path>,
    semantic: Option<&Path>,
    w: usize,
    h: usize,
    stride: usize,
) -> Result<(Vec<Item>, usize)> {
    let files = list_images_strided(images, stride)?;
    let mut items = Vec::new();
    let mut skipped = 0;
    for f in files {
        let stem = f
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("")
            .to_string();
        let Some((image, ow, oh)) = load_gray(&f, w, h)? else {
            skipped += 1;
            continue;
        };
        let kps = match keypoints {
            Some(d) => read_keypoints(&d.join(format!("{stem}.txt")))?,
            None => Vec::new(),
        };
        let sem = match semantic {
            Some(d) => Some(read_semantic(&d.join(format!("{stem}.png")), ow, oh, w, h)?),
            None => None,
        };
        items.push(Item {
            stem,
            image,
            keypoints: kps,
            semantic: sem,
        });
    }
    if items.is_empty() {
        return Err(TrainError::EmptyDataset {
            path: images.to_path_buf(),
            skipped,
        });
    }
    if skipped > 0 {
        tracing::warn!(
            "{}: {skipped} unreadable image(s) skipped",
            images.display()
        );
    }
    Ok((items, skipped))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn corrupt_image_is_skipped_and_counted() {
        let dir = tempfile::tempdir().unwrap();
        let good = image::GrayImage::from_fn(16, 8, |x, _| image::Luma([(x * 10) as u8]));
        good.save(dir.path().join("a.png")).unwrap();
        std::fs::write(dir.path().join("b.png"), b"not a png").unwrap();
        let (items, skipped) = load_folder(dir.path(), None, None, 16, 8).unwrap();
        assert_eq!((items.len(), skipped), (1, 1));
        assert_eq!(items[0].stem, "a");
        std::fs::remove_file(dir.path().join("a.png")).unwrap();
        let e = load_folder(dir.path(), None, None, 16, 8)
            .unwrap_err()
            .to_string();
        assert!(e.contains("no usable images (1 skipped"), "{e}");
    }

    #[test]
    fn label_map_of_another_size_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let img = dir.path().join("img");
        let sem = dir.path().join("sem");
        std::fs::create_dir_all(&img).unwrap();
        std::fs::create_dir_all(&sem).unwrap();
        image::GrayImage::new(16, 8)
            .save(img.join("x.png"))
            .unwrap();
        image::GrayImage::new(8, 8).save(sem.join("x.png")).unwrap();
        let e = load_folder(&img, None, Some(&sem), 16, 8)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("x.png") && e.contains("8x8") && e.contains("16x8"),
            "{e}"
        );
    }

    #[test]
    fn keypoint_file_errors_name_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("k.txt");
        std::fs::write(&p, "# c\n1 2 0.5\n3 x\n").unwrap();
        let e = read_keypoints(&p).unwrap_err().to_string();
        assert!(e.contains("k.txt:3") && e.contains("`x`"), "{e}");
        write_keypoints(&p, &[(1.0, 2.0, 0.5)]).unwrap();
        assert_eq!(read_keypoints(&p).unwrap(), vec![(1.0, 2.0)]);
    }

    #[test]
    fn camvid_labels_resize_keeps_ids() {
        let Some(root) = ssp_testdata::shared("camvid") else {
            return;
        };
        let f = list_images(&root.join("train")).unwrap();
        let stem = f[0].file_stem().unwrap().to_str().unwrap().to_string();
        let s = read_semantic(
            &root.join("trainannot").join(format!("{stem}.png")),
            480,
            360,
            320,
            240,
        )
        .unwrap();
        assert_eq!(s.len(), 320 * 240);
        assert!(s.iter().all(|&c| c <= 11));
        assert!(s.iter().filter(|&&c| c == 3).count() > 1000, "road present");
    }
}
