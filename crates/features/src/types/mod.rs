//! Plain data types shared by every extractor and by the SLAM crate (no tch, no OpenCV).
//!
//! * [`GrayImage`]: a row-major grey image with intensities in `[0, 1]`. Colour images are
//!   converted with the ITU-R BT.601 luma weights `Y = 0.299 R + 0.587 G + 0.114 B` and divided by
//!   255 (the convention of Magic Leap's SuperPoint demo).
//! * [`Keypoint`]: position `(x, y)` in pixels of the original image (pixel centres at integer
//!   coordinates, origin at the top-left pixel), detector score, pyramid level (`octave`, 0 for
//!   single-scale SuperPoint) and an optional semantic class.
//! * [`Descriptors`]: either float descriptors (`N x D`, compared with the Euclidean distance
//!   `||a - b||_2`, unit length for SuperPoint so that `||a - b||^2 = 2 - 2 a.b`) or binary
//!   descriptors (`N x B` bytes, compared with the Hamming distance, ORB: `B = 32`).
//! * [`Extractor`]: the trait every feature extractor (SuperPoint, SSp, ORB, SIFT) implements.
//! * [`distance`]: the distances of descriptor rows (dot product, squared L2, Hamming), which
//!   [`DescriptorRef::distance`] and the matchers use.
//!
//! This is the lowest layer of the crate: it imports only [`crate::error`].

pub mod distance;
pub mod scaled;

use std::path::Path;

use crate::error::{FeatureError, Result};

/// ITU-R BT.601 luma weight of red (grey = 0.299 R + 0.587 G + 0.114 B).
pub const LUMA_R: f32 = 0.299;
/// ITU-R BT.601 luma weight of green.
pub const LUMA_G: f32 = 0.587;
/// ITU-R BT.601 luma weight of blue.
pub const LUMA_B: f32 = 0.114;
/// 8-bit intensity scale.
const U8_MAX: f32 = 255.0;

/// A grey image, row-major, intensities in `[0, 1]`.
#[derive(Debug, Clone, PartialEq)]
pub struct GrayImage {
    width: usize,
    height: usize,
    data: Vec<f32>,
}

impl GrayImage {
    /// An image from a row-major buffer of `width * height` intensities in `[0, 1]`.
    pub fn new(width: usize, height: usize, data: Vec<f32>) -> Result<Self> {
        if data.len() != width * height {
            return Err(FeatureError::ImageBufferSize {
                width,
                height,
                len: data.len(),
            });
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// An image from 8-bit grey values (divided by 255).
    pub fn from_u8(width: usize, height: usize, data: &[u8]) -> Result<Self> {
        Self::new(
            width,
            height,
            data.iter().map(|&v| f32::from(v) / U8_MAX).collect(),
        )
    }

    /// Grey conversion of 8-bit interleaved RGB: `(0.299 R + 0.587 G + 0.114 B) / 255`.
    pub fn from_rgb8(width: usize, height: usize, rgb: &[u8]) -> Result<Self> {
        if rgb.len() != 3 * width * height {
            return Err(FeatureError::ImageBufferSize {
                width: 3 * width,
                height,
                len: rgb.len(),
            });
        }
        let data = rgb
            .chunks_exact(3)
            .map(|p| {
                (LUMA_R * f32::from(p[0]) + LUMA_G * f32::from(p[1]) + LUMA_B * f32::from(p[2]))
                    / U8_MAX
            })
            .collect();
        Self::new(width, height, data)
    }

    /// Reads an image file (PNG, JPEG, PNM); colour is converted to grey as above.
    pub fn load(path: &Path) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|err| FeatureError::Io {
            path: path.to_path_buf(),
            err,
        })?;
        let img = image::load_from_memory(&bytes).map_err(|e| FeatureError::ImageDecode {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
        let (w, h) = (img.width() as usize, img.height() as usize);
        if w == 0 || h == 0 {
            return Err(FeatureError::ImageTooSmall {
                what: path.display().to_string(),
                width: w,
                height: h,
                min_width: 1,
                min_height: 1,
            });
        }
        if img.color().has_color() {
            let rgb = img.to_rgb8();
            Self::from_rgb8(w, h, rgb.as_raw())
        } else {
            let g = img.to_luma8();
            Self::from_u8(w, h, g.as_raw())
        }
    }

    /// Width in pixels.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Row-major intensities.
    pub fn data(&self) -> &[f32] {
        &self.data
    }

    /// Intensity at `(x, y)`, `None` outside the image.
    pub fn get(&self, x: usize, y: usize) -> Option<f32> {
        (x < self.width && y < self.height).then(|| self.data[y * self.width + x])
    }

    /// 8-bit copy (rounded, clamped), as OpenCV-based extractors need.
    pub fn to_u8(&self) -> Vec<u8> {
        self.data
            .iter()
            .map(|&v| (v * U8_MAX).round().clamp(0.0, U8_MAX) as u8)
            .collect()
    }
}

/// A detected keypoint.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Keypoint {
    /// Column in pixels of the original image (pixel centres at integers).
    pub x: f32,
    /// Row in pixels of the original image.
    pub y: f32,
    /// Detector score (SuperPoint: probability after softmax; ORB: Harris response).
    pub score: f32,
    /// Pyramid level (0 = full resolution; SuperPoint is single-scale).
    pub octave: u8,
    /// Semantic class index when the extractor has a semantic head and it was asked for.
    pub class: Option<u16>,
}

/// Kind of descriptor, which fixes the distance used to compare two of them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum DescriptorKind {
    /// Float vectors compared by Euclidean (L2) distance.
    Float,
    /// Bit strings compared by Hamming distance.
    Binary,
}

/// The descriptors of one image, one row per keypoint.
#[derive(Debug, Clone, PartialEq)]
pub enum Descriptors {
    /// `N x dim` floats, row-major.
    Float {
        /// Length of one descriptor.
        dim: usize,
        /// `N * dim` values.
        data: Vec<f32>,
    },
    /// `N x bytes` bit strings, row-major.
    Binary {
        /// Bytes per descriptor (ORB: 32).
        bytes: usize,
        /// `N * bytes` values.
        data: Vec<u8>,
    },
}

impl Descriptors {
    /// The borrowed view of the rows.
    pub fn rows(&self) -> DescriptorRows<'_> {
        match self {
            Self::Float { dim, data } => DescriptorRows::Float { dim: *dim, data },
            Self::Binary { bytes, data } => DescriptorRows::Binary {
                bytes: *bytes,
                data,
            },
        }
    }

    /// Number of descriptors.
    pub fn len(&self) -> usize {
        self.rows().len()
    }

    /// True when there are no descriptors.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Their kind.
    pub fn kind(&self) -> DescriptorKind {
        self.rows().kind()
    }

    /// True for bit strings.
    pub fn is_binary(&self) -> bool {
        self.kind() == DescriptorKind::Binary
    }

    /// Length of one descriptor in its unit (floats or bytes).
    pub fn dim(&self) -> usize {
        self.rows().dim()
    }

    /// Descriptor `i`, `None` if out of range.
    pub fn row(&self, i: usize) -> Option<DescriptorRef<'_>> {
        match self {
            Self::Float { dim, data } => data.get(i * dim..(i + 1) * dim).map(DescriptorRef::Float),
            Self::Binary { bytes, data } => data
                .get(i * bytes..(i + 1) * bytes)
                .map(DescriptorRef::Binary),
        }
    }

    /// Keeps the rows whose indices are listed, in that order.
    pub fn select(&self, indices: &[usize]) -> Self {
        match self {
            Self::Float { dim, data } => Self::Float {
                dim: *dim,
                data: indices
                    .iter()
                    .flat_map(|&i| data[i * dim..(i + 1) * dim].iter().copied())
                    .collect(),
            },
            Self::Binary { bytes, data } => Self::Binary {
                bytes: *bytes,
                data: indices
                    .iter()
                    .flat_map(|&i| data[i * bytes..(i + 1) * bytes].iter().copied())
                    .collect(),
            },
        }
    }
}

/// A borrowed set of descriptors, one row each: the one view that matching, the bag of words
/// (slam) and the HPatches metrics (eval) read descriptors through. Rows are row-major; a
/// trailing partial row (a length that is not a multiple of the row length) is not counted —
/// [`DescriptorRows::float`] and [`DescriptorRows::binary`] refuse such buffers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DescriptorRows<'a> {
    /// `n x dim` floats, row-major (compared by L2).
    Float {
        /// Floats per descriptor.
        dim: usize,
        /// The values.
        data: &'a [f32],
    },
    /// `n x bytes` bit strings, row-major (compared by Hamming distance; ORB: 32 bytes).
    Binary {
        /// Bytes per descriptor.
        bytes: usize,
        /// The values.
        data: &'a [u8],
    },
}

impl<'a> DescriptorRows<'a> {
    /// Float rows; `dim > 0` and `data.len()` a multiple of `dim`.
    pub fn float(dim: usize, data: &'a [f32]) -> Result<Self> {
        check_rows(dim, data.len())?;
        Ok(Self::Float { dim, data })
    }

    /// Binary rows; `bytes > 0` and `data.len()` a multiple of `bytes`.
    pub fn binary(bytes: usize, data: &'a [u8]) -> Result<Self> {
        check_rows(bytes, data.len())?;
        Ok(Self::Binary { bytes, data })
    }

    /// Number of (complete) rows.
    pub fn len(&self) -> usize {
        match self {
            Self::Float { dim, data } => data.len().checked_div(*dim).unwrap_or(0),
            Self::Binary { bytes, data } => data.len().checked_div(*bytes).unwrap_or(0),
        }
    }

    /// True when there are no rows.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Their kind.
    pub fn kind(&self) -> DescriptorKind {
        match self {
            Self::Float { .. } => DescriptorKind::Float,
            Self::Binary { .. } => DescriptorKind::Binary,
        }
    }

    /// True for bit strings.
    pub fn is_binary(&self) -> bool {
        self.kind() == DescriptorKind::Binary
    }

    /// Row length in its unit (floats or bytes).
    pub fn dim(&self) -> usize {
        match self {
            Self::Float { dim, .. } => *dim,
            Self::Binary { bytes, .. } => *bytes,
        }
    }

    /// Row `i`, `None` if out of range.
    pub fn row(&self, i: usize) -> Option<DescriptorRef<'a>> {
        if i >= self.len() {
            return None;
        }
        match *self {
            Self::Float { dim, data } => data.get(i * dim..(i + 1) * dim).map(DescriptorRef::Float),
            Self::Binary { bytes, data } => data
                .get(i * bytes..(i + 1) * bytes)
                .map(DescriptorRef::Binary),
        }
    }
}

impl<'a> From<&'a Descriptors> for DescriptorRows<'a> {
    fn from(d: &'a Descriptors) -> Self {
        d.rows()
    }
}

fn check_rows(dim: usize, len: usize) -> Result<()> {
    if dim == 0 || !len.is_multiple_of(dim) {
        return Err(FeatureError::DescriptorMismatch(format!(
            "descriptor rows: {len} values is not a multiple of the row length {dim}"
        )));
    }
    Ok(())
}

/// A borrowed descriptor.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum DescriptorRef<'a> {
    /// Float vector.
    Float(&'a [f32]),
    /// Bit string.
    Binary(&'a [u8]),
}

impl DescriptorRef<'_> {
    /// Distance to another descriptor of the same kind and length: L2 for floats, Hamming (as
    /// `f32`) for bit strings; `None` when they cannot be compared.
    pub fn distance(&self, other: &DescriptorRef<'_>) -> Option<f32> {
        match (self, other) {
            (DescriptorRef::Float(a), DescriptorRef::Float(b)) if a.len() == b.len() => {
                Some(distance::l2_squared(a, b).sqrt())
            }
            (DescriptorRef::Binary(a), DescriptorRef::Binary(b)) if a.len() == b.len() => {
                Some(distance::hamming(a, b) as f32)
            }
            _ => None,
        }
    }

    /// Owned copy.
    pub fn to_owned_descriptor(&self) -> Descriptor {
        match self {
            Self::Float(a) => Descriptor::Float(a.to_vec()),
            Self::Binary(a) => Descriptor::Binary(a.to_vec()),
        }
    }
}

/// An owned descriptor (e.g. the representative descriptor of a SLAM map point).
#[derive(Debug, Clone, PartialEq)]
pub enum Descriptor {
    /// Float vector.
    Float(Vec<f32>),
    /// Bit string.
    Binary(Vec<u8>),
}

impl Descriptor {
    /// Borrowed view.
    pub fn as_ref(&self) -> DescriptorRef<'_> {
        match self {
            Self::Float(a) => DescriptorRef::Float(a),
            Self::Binary(a) => DescriptorRef::Binary(a),
        }
    }
}

/// The distance abstraction the SLAM crate uses without knowing the descriptor type.
pub trait DescriptorDistance {
    /// Distance between two descriptors (L2 or Hamming); `None` if they cannot be compared.
    fn distance_to(&self, other: &Self) -> Option<f32>;
}

impl DescriptorDistance for Descriptor {
    fn distance_to(&self, other: &Self) -> Option<f32> {
        self.as_ref().distance(&other.as_ref())
    }
}

impl DescriptorDistance for DescriptorRef<'_> {
    fn distance_to(&self, other: &Self) -> Option<f32> {
        self.distance(other)
    }
}

/// A dense per-pixel label map (semantic head output, argmax over classes).
#[derive(Debug, Clone, PartialEq)]
pub struct LabelMap {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Row-major class indices.
    pub labels: Vec<u16>,
    /// Class names when the weights carry them.
    pub class_names: Vec<String>,
}

/// What an extractor returns for one image.
#[derive(Debug, Clone, PartialEq)]
pub struct Features {
    /// Width of the image the features were extracted from.
    pub width: usize,
    /// Height of that image.
    pub height: usize,
    /// Keypoints, sorted by decreasing score.
    pub keypoints: Vec<Keypoint>,
    /// One descriptor per keypoint, same order.
    pub descriptors: Descriptors,
    /// Semantic label map, when asked for and available.
    pub labels: Option<LabelMap>,
}

impl Features {
    /// Number of keypoints.
    pub fn len(&self) -> usize {
        self.keypoints.len()
    }

    /// True when nothing was detected.
    pub fn is_empty(&self) -> bool {
        self.keypoints.is_empty()
    }

    /// How well `other` (e.g. a reduced-precision run) reproduces these features: the fraction
    /// of this set's keypoints with a keypoint of `other` within 1 px (the nearest one), and
    /// the median cosine of the descriptor pairs so found (the upper median; 0 without pairs).
    /// `None` unless both sets carry float descriptors.
    pub fn agreement(&self, other: &Features) -> Option<(f64, f64)> {
        let (Descriptors::Float { dim, data: dr }, Descriptors::Float { data: d2, .. }) =
            (&self.descriptors, &other.descriptors)
        else {
            return None;
        };
        let dim = *dim;
        let mut cos = Vec::new();
        for (i, k) in self.keypoints.iter().enumerate() {
            let best = other
                .keypoints
                .iter()
                .enumerate()
                .map(|(j, o)| (j, (o.x - k.x).hypot(o.y - k.y)))
                .min_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((j, d)) = best {
                if d <= 1.0 {
                    let c: f32 = dr[i * dim..(i + 1) * dim]
                        .iter()
                        .zip(&d2[j * dim..(j + 1) * dim])
                        .map(|(a, b)| a * b)
                        .sum();
                    cos.push(f64::from(c));
                }
            }
        }
        let within = cos.len() as f64 / self.keypoints.len().max(1) as f64;
        cos.sort_by(f64::total_cmp);
        Some((within, cos.get(cos.len() / 2).copied().unwrap_or(0.0)))
    }
}

/// A feature extractor: keypoints and descriptors of a grey image.
pub trait Extractor: Send {
    /// Short name (`sp-v1`, `sp`, `ssp`, `orb`, `sift`).
    fn name(&self) -> &str;
    /// Kind of the descriptors it produces.
    fn descriptor_kind(&self) -> DescriptorKind;
    /// Extracts features; keypoints sorted by decreasing score, coordinates in `image` pixels.
    fn extract(&mut self, image: &GrayImage) -> Result<Features>;
}

#[cfg(test)]
mod tests;
