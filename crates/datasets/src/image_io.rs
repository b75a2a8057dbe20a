//! Image loading with validation.
//!
//! Colour images are converted to grey with the ITU-R BT.601 luma weights used by OpenCV's
//! `cvtColor(RGB2GRAY)` and by the SuperPoint reference code: `Y = 0.299 R + 0.587 G + 0.114 B`
//! (the `image` crate's own `to_luma8` uses BT.709 weights, which would change detections).
//!
//! [`list_photos`] lists the photographs of a folder (the textures of the synthetic renderer and
//! the sources of the HPatches-style sequences); [`list_images`] the images of one folder (a
//! vocabulary's training images, an evaluation's frames).

use crate::{DatasetError, Result};
use image::{DynamicImage, GrayImage, RgbImage};
use std::path::{Path, PathBuf};

/// BT.601 luma weights (R, G, B).
pub const LUMA_BT601: [f32; 3] = [0.299, 0.587, 0.114];
/// Image file extensions loaded from a photo folder ([`list_photos`]).
const PHOTO_EXTENSIONS: [&str; 4] = ["png", "jpg", "jpeg", "ppm"];

/// Loads an image file and converts it to 8-bit grey (BT.601). Errors name the file.
pub fn load_gray(path: &Path) -> Result<GrayImage> {
    let img = open(path)?;
    Ok(to_gray(&img))
}

/// Loads an image file as 8-bit RGB.
pub fn load_rgb(path: &Path) -> Result<RgbImage> {
    Ok(open(path)?.to_rgb8())
}

/// Opens and decodes an image, rejecting zero-size images.
pub fn open(path: &Path) -> Result<DynamicImage> {
    if !path.exists() {
        return Err(DatasetError::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "image file not found"),
        ));
    }
    let img = image::ImageReader::open(path)
        .map_err(|e| DatasetError::io(path, e))?
        .with_guessed_format()
        .map_err(|e| DatasetError::io(path, e))?
        .decode()
        .map_err(|e| DatasetError::Image {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    if img.width() == 0 || img.height() == 0 {
        return Err(DatasetError::Image {
            path: path.to_path_buf(),
            message: format!("zero-size image ({}x{})", img.width(), img.height()),
        });
    }
    Ok(img)
}

/// Converts any decoded image to 8-bit grey with BT.601 weights (rounded to nearest).
pub fn to_gray(img: &DynamicImage) -> GrayImage {
    match img {
        DynamicImage::ImageLuma8(g) => g.clone(),
        DynamicImage::ImageLuma16(_)
        | DynamicImage::ImageLumaA8(_)
        | DynamicImage::ImageLumaA16(_) => img.to_luma8(),
        _ => rgb_to_gray(&img.to_rgb8()),
    }
}

/// BT.601 grey of an RGB image.
pub fn rgb_to_gray(rgb: &RgbImage) -> GrayImage {
    let mut out = GrayImage::new(rgb.width(), rgb.height());
    for (o, p) in out.pixels_mut().zip(rgb.pixels()) {
        let y =
            LUMA_BT601[0] * p[0] as f32 + LUMA_BT601[1] * p[1] as f32 + LUMA_BT601[2] * p[2] as f32;
        o[0] = y.round().clamp(0.0, 255.0) as u8;
    }
    out
}

/// Reads only the dimensions of an image file (no decoding).
pub fn dimensions(path: &Path) -> Result<(u32, u32)> {
    image::image_dimensions(path).map_err(|e| DatasetError::Image {
        path: path.to_path_buf(),
        message: e.to_string(),
    })
}

/// Image file extensions of [`list_images`].
pub const IMAGE_EXTENSIONS: [&str; 6] = ["png", "jpg", "jpeg", "ppm", "pgm", "bmp"];

/// The image files ([`IMAGE_EXTENSIONS`], any case) directly in `dir`, sorted by path; a
/// missing folder or one without images is an error naming it.
pub fn list_images(dir: &Path) -> Result<Vec<PathBuf>> {
    if !dir.is_dir() {
        return Err(DatasetError::invalid(dir, "not a folder"));
    }
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| DatasetError::io(dir, e))? {
        let p = entry.map_err(|e| DatasetError::io(dir, e))?.path();
        if p.is_file()
            && p.extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
        {
            out.push(p);
        }
    }
    out.sort();
    if out.is_empty() {
        return Err(DatasetError::invalid(
            dir,
            format!("no images ({}) in the folder", IMAGE_EXTENSIONS.join(", ")),
        ));
    }
    Ok(out)
}

/// Lists the photographs of a folder (recursively, sorted by path for determinism).
pub fn list_photos(dir: &Path) -> Result<Vec<PathBuf>> {
    if !dir.is_dir() {
        return Err(DatasetError::invalid(
            dir,
            "the photo folder does not exist (give --photos DIR, or ask for procedural textures \
             with --procedural-textures)",
        ));
    }
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let entries = std::fs::read_dir(&d).map_err(|e| DatasetError::io(&d, e))?;
        for entry in entries {
            let entry = entry.map_err(|e| DatasetError::io(&d, e))?;
            let p = entry.path();
            if p.is_dir() {
                stack.push(p);
            } else if p
                .extension()
                .and_then(|e| e.to_str())
                .is_some_and(|e| PHOTO_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
            {
                out.push(p);
            }
        }
    }
    out.sort();
    if out.is_empty() {
        return Err(DatasetError::invalid(
            dir,
            "the photo folder holds no .png/.jpg/.ppm image",
        ));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn list_images_is_flat_sorted_and_names_an_empty_folder() {
        let dir = tempfile::tempdir().unwrap();
        let e = list_images(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("no images (png, jpg, jpeg, ppm, pgm, bmp)"),
            "{e}"
        );
        for name in ["b.PNG", "a.jpg", "notes.txt"] {
            std::fs::write(dir.path().join(name), b"x").unwrap();
        }
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        std::fs::write(dir.path().join("sub/c.png"), b"x").unwrap();
        let names: Vec<String> = list_images(dir.path())
            .unwrap()
            .iter()
            .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names, vec!["a.jpg", "b.PNG"]);
        let missing = dir.path().join("none");
        assert!(list_images(&missing)
            .unwrap_err()
            .to_string()
            .contains("not a folder"));
    }

    #[test]
    fn luma_weights() {
        let mut rgb = RgbImage::new(1, 1);
        rgb.put_pixel(0, 0, image::Rgb([200, 100, 50]));
        let g = rgb_to_gray(&rgb);
        // 0.299·200 + 0.587·100 + 0.114·50 = 124.2
        assert_eq!(g.get_pixel(0, 0)[0], 124);
    }

    #[test]
    fn errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let bad = dir.path().join("bad.png");
        std::fs::write(&bad, b"not a png").unwrap();
        let e = load_gray(&bad).unwrap_err().to_string();
        assert!(e.contains("bad.png"), "{e}");
        let missing = dir.path().join("missing.png");
        let e = load_gray(&missing).unwrap_err().to_string();
        assert!(e.contains("missing.png") && e.contains("not found"), "{e}");
    }
}
