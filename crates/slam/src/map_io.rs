//! Saving and loading a [`Map`]: a versioned binary file with a checksum, little-endian
//! throughout. This build writes format version 2 and reads versions 1 and 2.
//!
//! ```text
//! 0    8           magic "SSPMAP\0\0"
//! 8    4   u32     format version (2)
//! 12   1   u8      descriptor kind (0 = float / L2, 1 = binary / Hamming)
//! 13   1   u8      descriptor encoding of float descriptors (0 = f32, 1 = f16, 2 = q8; always 0
//!                  for binary descriptors, which are stored as their raw bytes)
//! 14   1   u8      flags: bit 0 = UNIT (every float descriptor of the map had unit L2 norm,
//!                  |‖x‖₂ − 1| ≤ 1e-4, when it was saved); other bits 0
//! 15   1           reserved (0)
//! 16   4   u32     descriptor length D (floats or bytes)
//! 20   8   f64     pyramid scale factor s
//! 28   4   u32     pyramid levels L
//! 32   4   u32     number of keyframes K
//! 36   4   u32     number of map points P
//! 40   4+E         extractor name (u32 length, UTF-8), e.g. "orb", "sp-v1"
//! ..   4+V         vocabulary name (u32 length, UTF-8; empty = none)
//! ..   K ×         keyframe: u32 id, u64 frame index, f64 timestamp, 12 f64 `T_c_w` (R row-major,
//!                  then t), u32 N, N × (f32 x, f32 y, f32 score, u8 octave, u16 class
//!                  [0xFFFF = none], u8 stereo flag, f64 u_right, f64 depth), N × descriptor,
//!                  N × u32 map point id [0xFFFF_FFFF = none]
//! ..   P ×         map point: u32 id, 3 f64 p_w, 3 f64 normal, f64 d_min, f64 d_max,
//!                  u32 first keyframe, u32 reference keyframe, u32 visible, u32 found,
//!                  descriptor
//! end−8 8  u64     FNV-1a 64 of every preceding byte
//! ```
//!
//! One descriptor, by kind and encoding:
//!
//! | kind   | encoding | bytes   | content                                  |
//! |--------|----------|---------|------------------------------------------|
//! | binary | (any)    | D       | the bit string                           |
//! | float  | `f32`    | 4 D     | D × f32                                  |
//! | float  | `f16`    | 2 D     | D × IEEE 754 binary16                    |
//! | float  | `q8`     | 4 + D   | f32 scale s, then D × i8 q               |
//!
//! Version 1 is the same layout with bytes 13–15 reserved: its float descriptors are f32.
//!
//! ## Float descriptor encodings ([`DescriptorEncoding`])
//!
//! * `f32`: exact.
//! * `f16`: each value rounded to the nearest binary16 (relative error ≤ 2⁻¹¹ for
//!   |x| ≥ 2⁻¹⁴, absolute error ≤ 2⁻²⁵ below); a value that has no finite binary16
//!   (|x| > 65504, non-finite) is refused when saving.
//! * `q8`: per-descriptor symmetric int8 quantisation of x ∈ ℝᴰ:
//!   `s = max_i |x_i| / 127`, `q_i = round(x_i / s)` ∈ [−127, 127] (s = 0 and q = 0 for
//!   x = 0); decoding gives `x̂_i = q_i · s`. Each component is off by at most s/2, so
//!   ‖x̂ − x‖₂ ≤ √D · s / 2 = √D · max|x_i| / 254; a non-finite x is refused when saving.
//!
//! When the UNIT flag is set (SuperPoint descriptors are L2-normalised), a decoded `f16` or
//! `q8` descriptor is re-normalised, `x̂ ← x̂ / ‖x̂‖₂` (x̂ = 0 is kept), so that it is a unit
//! vector again; for a unit x this at most doubles the error bound above
//! (‖x̂/‖x̂‖ − x‖ ≤ |1 − ‖x̂‖| + ‖x̂ − x‖ ≤ 2 ‖x̂ − x‖). Descriptors that are not unit vectors
//! (SIFT's, test fixtures with noise) leave the flag clear and are decoded as `q_i · s` or
//! the binary16 value, without re-normalisation.
//!
//! A keypoint of a 256-D float map takes 32 bytes (keypoint, stereo) + its descriptor + 4
//! (point id): 1060 bytes in `f32`, 548 in `f16`, 296 in `q8` (0.28 × `f32`).
//!
//! The default for writing is `q8`, because it keeps the reload accuracy. Measured on the
//! demo's map (the shipped `ssp` model, 280 keyframes, 173 342 unit 256-D descriptors whose
//! largest component is 0.25 on average): `q8` moves a descriptor by ‖x̂ − x‖ = 0.009 on
//! average (0.018 at most), and the L2 distance between two descriptors, which is what the
//! matcher compares with its thresholds (0.7 / 0.9) and ratios, by 0.0005 on average (0.003
//! at most); `f16`: 0.0002 and 0.0001 (`cargo run -p ssp-slam --example map_encode -- IN OUT
//! q8` re-encodes a map file and prints these errors). Reloaded with `ssp run --load-map`, a
//! `q8` map relocalises the first frame and tracks like the `f32` one: in localisation-only
//! mode within 1e-14 m on the 16-frame `tiny` sequence and within 1.2 mm over 100 frames of
//! the demo; continuing to map on `tiny`, within 4 mm (any change of a descriptor may flip a
//! match). The file is 0.28 × the `f32` file (the demo's: 52 MB instead of 184 MB).
//!
//! ## Loading
//!
//! The observations are not stored twice: keyframe `k` observes point `m` at keypoint `i` ⇔
//! the `i`-th map point id of `k` is `m` (the map's own invariant). Loading checks the magic,
//! version, checksum, header fields, that every id referenced exists, then rebuilds the map
//! through the [`Map`] API in keyframe id order (ids are renumbered densely): keyframe `k` is
//! inserted with its observations and connected, so that its spanning-tree parent is its
//! strongest covisible *earlier* keyframe (ORB-SLAM2's rule at insertion); the saved point
//! attributes (normal, depth range, medoid descriptor, visibility counters) are then restored
//! and every keyframe's covisibility recomputed. The spanning tree is therefore rebuilt, not
//! copied: after keyframe culling it may differ from the tree of the run that saved the map.
//! A point's first or reference keyframe that was culled is saved as the earliest keyframe
//! still observing the point.
//!
//! [`check_compatible`] refuses a map made with another extractor, descriptor or vocabulary.

use crate::bow::io::fnv1a64;
use crate::descriptor::{Descriptor, Descriptors, Keypoint};
use crate::map::{FrameFeatures, KeyFrameId, Map, MapPointId, ScalePyramid, StereoMatch};
use crate::{DescriptorKind, Result, SlamError};
use half::f16;
use serde::{Deserialize, Serialize};
use ssp_geometry::{Mat3, Se3, Vec3};
use std::collections::BTreeMap;
use std::fmt;
use std::path::Path;
use std::str::FromStr;

/// File magic.
pub const MAGIC: &[u8; 8] = b"SSPMAP\0\0";
/// Format version written by this build.
pub const VERSION: u32 = 2;
/// Oldest format version this build reads.
pub const OLDEST_VERSION: u32 = 1;
/// Flag bit: every float descriptor had unit L2 norm when the map was saved.
const FLAG_UNIT: u8 = 1;
/// Tolerance on `‖x‖₂ − 1` for a float descriptor to count as a unit vector.
const UNIT_TOLERANCE: f64 = 1e-4;
/// Largest magnitude of a `q8` value.
const Q8_MAX: f32 = 127.0;
/// No semantic class.
const NO_CLASS: u16 = u16::MAX;
/// No map point.
const NO_POINT: u32 = u32::MAX;
const CHECKSUM_LEN: usize = 8;
/// Longest accepted name (extractor, vocabulary).
const MAX_NAME_LEN: u32 = 1024;
/// Tolerance on the rotation's orthonormality when reading `T_c_w`.
const ROTATION_TOL: f64 = 1e-6;

/// What a map was made with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MapHeader {
    /// Extractor name (`Extractor::name`).
    pub extractor: String,
    /// Descriptor kind.
    pub descriptor_kind: DescriptorKind,
    /// Descriptor length (floats or bytes).
    pub descriptor_dim: usize,
    /// Bag-of-words vocabulary (file name or id), if the run used one.
    pub vocabulary: Option<String>,
}

/// How a map file stores float descriptors (binary descriptors are always stored as their raw
/// bytes). See the module doc for the maths and the default.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DescriptorEncoding {
    /// 4 bytes per value, exact.
    F32,
    /// IEEE 754 binary16: 2 bytes per value.
    F16,
    /// Per-descriptor symmetric int8 quantisation: an f32 scale, then 1 byte per value.
    #[default]
    Q8,
}

impl DescriptorEncoding {
    /// Every encoding, in the order of their codes in the file.
    pub const ALL: [Self; 3] = [Self::F32, Self::F16, Self::Q8];

    /// Name, as accepted by [`FromStr`]: `f32`, `f16`, `q8`.
    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::F16 => "f16",
            Self::Q8 => "q8",
        }
    }

    /// Bytes of one stored float descriptor of length `dim` (`None` on overflow).
    pub fn descriptor_bytes(self, dim: usize) -> Option<usize> {
        match self {
            Self::F32 => dim.checked_mul(4),
            Self::F16 => dim.checked_mul(2),
            Self::Q8 => dim.checked_add(4),
        }
    }

    fn code(self) -> u8 {
        match self {
            Self::F32 => 0,
            Self::F16 => 1,
            Self::Q8 => 2,
        }
    }

    fn from_code(code: u8) -> Option<Self> {
        Self::ALL.into_iter().find(|e| e.code() == code)
    }
}

impl fmt::Display for DescriptorEncoding {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for DescriptorEncoding {
    type Err = SlamError;

    fn from_str(s: &str) -> Result<Self> {
        Self::ALL
            .into_iter()
            .find(|e| e.name() == s)
            .ok_or_else(|| {
                SlamError::BadInput(format!(
                    "map descriptor encoding '{s}' (expected f32, f16 or q8)"
                ))
            })
    }
}

/// The format of a map file, as read from its first bytes (see [`file_format`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FileFormat {
    /// Format version.
    pub version: u32,
    /// Descriptor kind.
    pub descriptor_kind: DescriptorKind,
    /// Encoding of the float descriptors (`F32` for binary descriptors and version 1 files).
    pub encoding: DescriptorEncoding,
    /// Whether every float descriptor had unit norm when saved (the lossy encodings are then
    /// re-normalised when read); always false in version 1 files and for binary descriptors.
    pub unit_descriptors: bool,
}

/// `x` has unit L2 norm (within [`UNIT_TOLERANCE`]).
fn is_unit(x: &[f32]) -> bool {
    (norm(x) - 1.0).abs() <= UNIT_TOLERANCE
}

fn norm(x: &[f32]) -> f64 {
    x.iter()
        .map(|&v| f64::from(v) * f64::from(v))
        .sum::<f64>()
        .sqrt()
}

/// Why `x` cannot be stored in `encoding`, if it cannot.
fn unencodable(x: &[f32], encoding: DescriptorEncoding) -> Option<String> {
    let bad = match encoding {
        DescriptorEncoding::F32 => None,
        DescriptorEncoding::F16 => x.iter().position(|&v| !f16::from_f32(v).is_finite()),
        DescriptorEncoding::Q8 => x.iter().position(|v| !v.is_finite()),
    }?;
    Some(format!(
        "descriptor value {} (component {bad}) cannot be stored in {encoding}",
        x[bad]
    ))
}

/// Appends float descriptor `x` in `encoding` (checked by [`unencodable`] first).
fn encode_float(out: &mut Vec<u8>, x: &[f32], encoding: DescriptorEncoding) {
    match encoding {
        DescriptorEncoding::F32 => x
            .iter()
            .for_each(|v| out.extend_from_slice(&v.to_le_bytes())),
        DescriptorEncoding::F16 => x
            .iter()
            .for_each(|&v| out.extend_from_slice(&f16::from_f32(v).to_le_bytes())),
        DescriptorEncoding::Q8 => {
            let s = x.iter().fold(0.0_f32, |m, v| m.max(v.abs())) / Q8_MAX;
            out.extend_from_slice(&s.to_le_bytes());
            for &v in x {
                let q = if s > 0.0 {
                    (v / s).round().clamp(-Q8_MAX, Q8_MAX) as i8
                } else {
                    0
                };
                out.extend_from_slice(&q.to_le_bytes());
            }
        }
    }
}

/// Decodes one float descriptor (`bytes` holds exactly one) onto `out`; `unit`: re-normalise
/// a lossy encoding (the UNIT flag). The error is the reason, without the context.
fn decode_float(
    bytes: &[u8],
    encoding: DescriptorEncoding,
    unit: bool,
    out: &mut Vec<f32>,
) -> std::result::Result<(), String> {
    let start = out.len();
    match encoding {
        DescriptorEncoding::F32 => {
            out.extend(
                bytes
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
            );
            return Ok(());
        }
        DescriptorEncoding::F16 => {
            for (i, c) in bytes.chunks_exact(2).enumerate() {
                let v = f16::from_le_bytes([c[0], c[1]]);
                if !v.is_finite() {
                    return Err(format!("non-finite f16 value {v} (component {i})"));
                }
                out.push(v.to_f32());
            }
        }
        DescriptorEncoding::Q8 => {
            let s = f32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]);
            if !(s.is_finite() && s >= 0.0) {
                return Err(format!("q8 scale {s} (expected finite and ≥ 0)"));
            }
            out.extend(bytes[4..].iter().map(|&q| f32::from(q as i8) * s));
        }
    }
    if unit {
        let row = &mut out[start..];
        let n = norm(row);
        if n > 0.0 {
            row.iter_mut().for_each(|v| *v = (f64::from(*v) / n) as f32);
        }
    }
    Ok(())
}

fn err(path: &str, reason: impl Into<String>) -> SlamError {
    SlamError::BadInput(format!("map file {path}: {}", reason.into()))
}

/// Refuses a map made with another extractor, descriptor or vocabulary than the current run's.
pub fn check_compatible(saved: &MapHeader, current: &MapHeader, path: &str) -> Result<()> {
    if saved.extractor != current.extractor {
        return Err(err(
            path,
            format!(
                "made with extractor '{}', this run uses '{}'",
                saved.extractor, current.extractor
            ),
        ));
    }
    if saved.descriptor_kind != current.descriptor_kind
        || saved.descriptor_dim != current.descriptor_dim
    {
        return Err(err(
            path,
            format!(
                "descriptors are {:?} × {}, this run's are {:?} × {}",
                saved.descriptor_kind,
                saved.descriptor_dim,
                current.descriptor_kind,
                current.descriptor_dim
            ),
        ));
    }
    if saved.vocabulary != current.vocabulary {
        let name = |v: &Option<String>| v.clone().unwrap_or_else(|| "none".into());
        return Err(err(
            path,
            format!(
                "made with vocabulary '{}', this run uses '{}'",
                name(&saved.vocabulary),
                name(&current.vocabulary)
            ),
        ));
    }
    Ok(())
}

struct Writer(Vec<u8>);

impl Writer {
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u16(&mut self, v: u16) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn len_u32(&mut self, n: usize, what: &str) -> Result<()> {
        let v = u32::try_from(n)
            .map_err(|_| SlamError::BadInput(format!("map: {what} = {n} exceeds u32")))?;
        self.u32(v);
        Ok(())
    }
    fn name(&mut self, s: &str) -> Result<()> {
        self.len_u32(s.len(), "name length")?;
        self.0.extend_from_slice(s.as_bytes());
        Ok(())
    }
    /// Float descriptors `data` (rows of `dim`) in `encoding`; `what` names them in errors.
    fn floats(
        &mut self,
        data: &[f32],
        dim: usize,
        encoding: DescriptorEncoding,
        what: &dyn Fn(usize) -> String,
    ) -> Result<()> {
        for (i, row) in data.chunks_exact(dim).enumerate() {
            if let Some(reason) = unencodable(row, encoding) {
                return Err(SlamError::BadInput(format!("map: {}: {reason}", what(i))));
            }
            encode_float(&mut self.0, row, encoding);
        }
        Ok(())
    }
}

/// Whether every float descriptor of `map` is a unit vector (false for binary descriptors).
fn all_unit(map: &Map) -> bool {
    let kfs = map.keyframes().all(|kf| match &kf.features.descriptors {
        Descriptors::Float { dim, data } => *dim > 0 && data.chunks_exact(*dim).all(is_unit),
        Descriptors::Binary { .. } => false,
    });
    kfs && map.map_points().all(|mp| match &mp.descriptor {
        Descriptor::Float(v) => is_unit(v),
        Descriptor::Binary(_) => false,
    })
}

/// Serialises a map with the default descriptor encoding (see the module doc for the layout).
pub fn to_bytes(map: &Map, header: &MapHeader) -> Result<Vec<u8>> {
    to_bytes_with(map, header, DescriptorEncoding::default())
}

/// Serialises a map, float descriptors in `encoding` (binary descriptors are stored as they
/// are, whatever `encoding`).
pub fn to_bytes_with(
    map: &Map,
    header: &MapHeader,
    encoding: DescriptorEncoding,
) -> Result<Vec<u8>> {
    if header.descriptor_dim == 0 {
        return Err(SlamError::BadInput("map: descriptor length 0".into()));
    }
    let float = header.descriptor_kind == DescriptorKind::Float;
    let encoding = if float {
        encoding
    } else {
        DescriptorEncoding::F32
    };
    let mut w = Writer(Vec::new());
    w.0.extend_from_slice(MAGIC);
    w.u32(VERSION);
    w.u8(match header.descriptor_kind {
        DescriptorKind::Float => 0,
        DescriptorKind::Binary => 1,
    });
    w.u8(encoding.code());
    w.u8(if float && all_unit(map) { FLAG_UNIT } else { 0 });
    w.u8(0);
    w.len_u32(header.descriptor_dim, "descriptor length")?;
    w.f64(map.pyramid.scale_factor);
    w.u32(map.pyramid.n_levels);
    w.len_u32(map.num_keyframes(), "keyframes")?;
    w.len_u32(map.num_map_points(), "map points")?;
    w.name(&header.extractor)?;
    w.name(header.vocabulary.as_deref().unwrap_or(""))?;
    for kf in map.keyframes() {
        let f = &kf.features;
        if f.descriptors.kind() != header.descriptor_kind
            || f.descriptors.dim() != header.descriptor_dim
        {
            return Err(SlamError::BadInput(format!(
                "map: keyframe {:?} has {:?} × {} descriptors, the header says {:?} × {}",
                kf.id,
                f.descriptors.kind(),
                f.descriptors.dim(),
                header.descriptor_kind,
                header.descriptor_dim
            )));
        }
        w.u32(kf.id.0);
        w.u64(kf.frame_index as u64);
        w.f64(kf.timestamp);
        for r in 0..3 {
            for c in 0..3 {
                w.f64(kf.T_c_w.rotation[(r, c)]);
            }
        }
        (0..3).for_each(|i| w.f64(kf.T_c_w.translation[i]));
        w.len_u32(f.len(), "keypoints")?;
        for (k, s) in f.keypoints.iter().zip(&f.stereo) {
            w.f32(k.x);
            w.f32(k.y);
            w.f32(k.score);
            w.u8(k.octave);
            w.u16(k.class.unwrap_or(NO_CLASS));
            match s {
                Some(s) => {
                    w.u8(1);
                    w.f64(s.u_right);
                    w.f64(s.depth);
                }
                None => {
                    w.u8(0);
                    w.f64(0.0);
                    w.f64(0.0);
                }
            }
        }
        match &f.descriptors {
            Descriptors::Float { dim, data } => w.floats(data, *dim, encoding, &|i| {
                format!("keyframe {:?} keypoint {i}", kf.id)
            })?,
            Descriptors::Binary { data, .. } => w.0.extend_from_slice(data),
        }
        for m in kf.map_points() {
            w.u32(m.map_or(NO_POINT, |m| m.0));
        }
    }
    for mp in map.map_points() {
        w.u32(mp.id.0);
        (0..3).for_each(|i| w.f64(mp.p_w[i]));
        (0..3).for_each(|i| w.f64(mp.normal[i]));
        w.f64(mp.min_distance);
        w.f64(mp.max_distance);
        // Keyframe culling may leave a point's first (or reference) keyframe id pointing at a
        // culled keyframe, as in ORB-SLAM2 (`mnFirstKFid` is only an id); the file stores the
        // earliest keyframe still observing the point instead, so that every id it holds exists.
        let live = |k: KeyFrameId| map.keyframe(k).is_ok();
        let earliest = mp.observations().keys().next().copied();
        let first_kf = Some(mp.first_kf).filter(|&k| live(k)).or(earliest);
        let ref_kf = Some(mp.ref_kf).filter(|&k| live(k)).or(earliest);
        w.u32(first_kf.map_or(NO_POINT, |k| k.0));
        w.u32(ref_kf.map_or(NO_POINT, |k| k.0));
        w.u32(mp.visible);
        w.u32(mp.found);
        let (kind, len) = match &mp.descriptor {
            Descriptor::Float(v) => (DescriptorKind::Float, v.len()),
            Descriptor::Binary(v) => (DescriptorKind::Binary, v.len()),
        };
        if kind != header.descriptor_kind || len != header.descriptor_dim {
            return Err(SlamError::BadInput(format!(
                "map: point {:?} has a {kind:?} × {len} descriptor, the header says {:?} × {}",
                mp.id, header.descriptor_kind, header.descriptor_dim
            )));
        }
        match &mp.descriptor {
            Descriptor::Float(v) => {
                w.floats(v, len, encoding, &|_| format!("point {:?}", mp.id))?
            }
            Descriptor::Binary(v) => w.0.extend_from_slice(v),
        }
    }
    let sum = fnv1a64(&w.0);
    w.u64(sum);
    Ok(w.0)
}

/// Writes a map file atomically ([`crate::atomic_file`]: a temporary file, fsync, rename),
/// float descriptors in the default encoding.
pub fn save(path: &Path, map: &Map, header: &MapHeader) -> Result<()> {
    save_with(path, map, header, DescriptorEncoding::default())
}

/// [`save`] with float descriptors in `encoding`.
pub fn save_with(
    path: &Path,
    map: &Map,
    header: &MapHeader,
    encoding: DescriptorEncoding,
) -> Result<()> {
    let bytes = to_bytes_with(map, header, encoding)?;
    crate::atomic_file::write_atomic(path, &bytes).map_err(|e| SlamError::Write {
        path: format!("map file {}", path.display()),
        reason: e.to_string(),
    })
}

/// Reads a map file.
pub fn load(path: &Path) -> Result<(MapHeader, Map)> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|e| err(&p, format!("cannot read: {e}")))?;
    from_bytes(&bytes, &p)
}

struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
    name: &'a str,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        let end = self.pos.checked_add(n);
        match end.and_then(|e| self.bytes.get(self.pos..e)) {
            Some(s) => {
                self.pos += n;
                Ok(s)
            }
            None => Err(err(
                self.name,
                format!(
                    "truncated: {what} at byte {} needs {n} more bytes",
                    self.pos
                ),
            )),
        }
    }
    fn array<const N: usize>(&mut self, what: &str) -> Result<[u8; N]> {
        let s = self.take(N, what)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }
    fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.array::<1>(what)?[0])
    }
    fn u16(&mut self, what: &str) -> Result<u16> {
        Ok(u16::from_le_bytes(self.array(what)?))
    }
    fn u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }
    fn u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.array(what)?))
    }
    fn f32(&mut self, what: &str) -> Result<f32> {
        Ok(f32::from_le_bytes(self.array(what)?))
    }
    fn f64(&mut self, what: &str) -> Result<f64> {
        let v = f64::from_le_bytes(self.array(what)?);
        if v.is_finite() {
            Ok(v)
        } else {
            Err(err(
                self.name,
                format!("{what}: non-finite value {v} at byte {}", self.pos - 8),
            ))
        }
    }
    fn name(&mut self, what: &str) -> Result<String> {
        let n = self.u32(what)?;
        if n > MAX_NAME_LEN {
            return Err(err(self.name, format!("{what}: length {n} is implausible")));
        }
        let s = self.take(n as usize, what)?;
        String::from_utf8(s.to_vec()).map_err(|_| err(self.name, format!("{what} is not UTF-8")))
    }
    /// `n` binary descriptors of `dim` bytes.
    fn binaries(&mut self, n: usize, dim: usize, what: &str) -> Result<Vec<u8>> {
        let len = n
            .checked_mul(dim)
            .ok_or_else(|| err(self.name, format!("{what}: size overflow")))?;
        Ok(self.take(len, what)?.to_vec())
    }
    /// `n` float descriptors of length `dim` (see [`decode_float`]).
    fn floats(&mut self, n: usize, dim: usize, f: &FileFormat, what: &str) -> Result<Vec<f32>> {
        let row = f
            .encoding
            .descriptor_bytes(dim)
            .filter(|&r| r > 0)
            .ok_or_else(|| err(self.name, format!("{what}: size overflow")))?;
        let len = n
            .checked_mul(row)
            .ok_or_else(|| err(self.name, format!("{what}: size overflow")))?;
        let start = self.pos;
        let bytes = self.take(len, what)?;
        let mut out = Vec::with_capacity(n * dim);
        for (i, b) in bytes.chunks_exact(row).enumerate() {
            decode_float(b, f.encoding, f.unit_descriptors, &mut out).map_err(|e| {
                err(
                    self.name,
                    format!("{what}: descriptor {i} at byte {}: {e}", start + i * row),
                )
            })?;
        }
        Ok(out)
    }
    /// One descriptor of the file's kind.
    fn descriptor(&mut self, dim: usize, f: &FileFormat, what: &str) -> Result<Descriptor> {
        Ok(match f.descriptor_kind {
            DescriptorKind::Float => Descriptor::Float(self.floats(1, dim, f, what)?),
            DescriptorKind::Binary => Descriptor::Binary(self.binaries(1, dim, what)?),
        })
    }
}

fn check_version(version: u32, name: &str) -> Result<()> {
    if (OLDEST_VERSION..=VERSION).contains(&version) {
        return Ok(());
    }
    Err(err(
        name,
        format!(
            "format version {version}, this build reads versions {OLDEST_VERSION} to {VERSION}"
        ),
    ))
}

/// Reads the format of a map file from its first 16 bytes (magic, version, descriptor kind,
/// encoding and flags), without checking the rest; `name` is used in errors.
pub fn file_format(bytes: &[u8], name: &str) -> Result<FileFormat> {
    if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
        return Err(err(name, "not an ssp-slam map (bad magic)"));
    }
    let mut r = Reader {
        bytes,
        pos: MAGIC.len(),
        name,
    };
    let version = r.u32("version")?;
    check_version(version, name)?;
    let descriptor_kind = match r.u8("descriptor kind")? {
        0 => DescriptorKind::Float,
        1 => DescriptorKind::Binary,
        v => return Err(err(name, format!("descriptor kind {v} (expected 0 or 1)"))),
    };
    let [code, flags, reserved] = r.array::<3>("descriptor encoding, flags")?;
    if version == 1 {
        // Reserved bytes in version 1: f32 descriptors, no flags.
        return Ok(FileFormat {
            version,
            descriptor_kind,
            encoding: DescriptorEncoding::F32,
            unit_descriptors: false,
        });
    }
    let encoding = DescriptorEncoding::from_code(code).ok_or_else(|| {
        err(
            name,
            format!("descriptor encoding {code} (expected 0 = f32, 1 = f16 or 2 = q8)"),
        )
    })?;
    if descriptor_kind == DescriptorKind::Binary && encoding != DescriptorEncoding::F32 {
        return Err(err(
            name,
            format!("descriptor encoding {code} for binary descriptors (expected 0)"),
        ));
    }
    if flags & !FLAG_UNIT != 0 {
        return Err(err(
            name,
            format!("flags {flags:#04x} (expected only bit 0)"),
        ));
    }
    if reserved != 0 {
        return Err(err(
            name,
            format!("reserved byte 15 is {reserved} (expected 0)"),
        ));
    }
    Ok(FileFormat {
        version,
        descriptor_kind,
        encoding,
        unit_descriptors: flags & FLAG_UNIT != 0 && descriptor_kind == DescriptorKind::Float,
    })
}

/// One keyframe as read, before the map is rebuilt.
struct KeyFrameRecord {
    id: u32,
    frame_index: usize,
    timestamp: f64,
    T_c_w: Se3,
    features: FrameFeatures,
    points: Vec<u32>,
}

/// One map point as read.
struct PointRecord {
    id: u32,
    p_w: Vec3,
    normal: Vec3,
    min_distance: f64,
    max_distance: f64,
    first_kf: u32,
    ref_kf: u32,
    visible: u32,
    found: u32,
    descriptor: Descriptor,
}

/// Parses a map file's bytes (format version 1 or 2); `name` is used in errors.
pub fn from_bytes(bytes: &[u8], name: &str) -> Result<(MapHeader, Map)> {
    if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
        return Err(err(name, "not an ssp-slam map (bad magic)"));
    }
    if bytes.len() < MAGIC.len() + 4 + CHECKSUM_LEN {
        return Err(err(name, format!("truncated: {} bytes", bytes.len())));
    }
    let body = &bytes[..bytes.len() - CHECKSUM_LEN];
    let mut r = Reader {
        bytes: body,
        pos: MAGIC.len(),
        name,
    };
    let version = r.u32("version")?;
    check_version(version, name)?;
    let mut sum = [0u8; CHECKSUM_LEN];
    sum.copy_from_slice(&bytes[bytes.len() - CHECKSUM_LEN..]);
    let stored = u64::from_le_bytes(sum);
    let computed = fnv1a64(body);
    if stored != computed {
        return Err(err(
            name,
            format!(
                "checksum mismatch (stored {stored:#018x}, computed {computed:#018x}): the file is \
                 truncated or corrupt"
            ),
        ));
    }
    let format = file_format(body, name)?;
    let kind = format.descriptor_kind;
    r.take(4, "descriptor kind, encoding, flags")?;
    let dim = r.u32("descriptor length")? as usize;
    if dim == 0 {
        return Err(err(name, "descriptor length 0"));
    }
    let scale = r.f64("pyramid scale")?;
    let levels = r.u32("pyramid levels")?;
    let pyramid =
        ScalePyramid::new(scale, levels).map_err(|e| err(name, format!("pyramid: {e}")))?;
    let n_kf = r.u32("keyframe count")? as usize;
    let n_mp = r.u32("point count")? as usize;
    let extractor = r.name("extractor name")?;
    let vocabulary = Some(r.name("vocabulary name")?).filter(|v| !v.is_empty());
    let header = MapHeader {
        extractor,
        descriptor_kind: kind,
        descriptor_dim: dim,
        vocabulary,
    };

    let mut kfs = Vec::with_capacity(n_kf.min(bytes.len()));
    for _ in 0..n_kf {
        let id = r.u32("keyframe id")?;
        let frame_index = r.u64("frame index")? as usize;
        let timestamp = r.f64("timestamp")?;
        let mut rot = Mat3::zeros();
        for row in 0..3 {
            for col in 0..3 {
                rot[(row, col)] = r.f64("rotation")?;
            }
        }
        let t = Vec3::new(
            r.f64("translation")?,
            r.f64("translation")?,
            r.f64("translation")?,
        );
        let T_c_w = Se3::try_from_rt(rot, t, ROTATION_TOL)
            .map_err(|e| err(name, format!("keyframe {id}: pose: {e}")))?;
        let n = r.u32("keypoint count")? as usize;
        let mut keypoints = Vec::with_capacity(n.min(bytes.len()));
        let mut stereo = Vec::with_capacity(n.min(bytes.len()));
        for _ in 0..n {
            let x = r.f32("keypoint x")?;
            let y = r.f32("keypoint y")?;
            let score = r.f32("keypoint score")?;
            let octave = r.u8("octave")?;
            let class = Some(r.u16("class")?).filter(|&c| c != NO_CLASS);
            let has = r.u8("stereo flag")?;
            let (u_right, depth) = (r.f64("u_right")?, r.f64("depth")?);
            keypoints.push(Keypoint {
                x,
                y,
                score,
                octave,
                class,
            });
            stereo.push(match has {
                0 => None,
                1 => Some(StereoMatch { u_right, depth }),
                v => {
                    return Err(err(
                        name,
                        format!("keyframe {id}: stereo flag {v} (expected 0 or 1)"),
                    ))
                }
            });
        }
        let what = format!("keyframe {id} descriptors");
        let descriptors = match kind {
            DescriptorKind::Float => Descriptors::Float {
                dim,
                data: r.floats(n, dim, &format, &what)?,
            },
            DescriptorKind::Binary => Descriptors::Binary {
                bytes: dim,
                data: r.binaries(n, dim, &what)?,
            },
        };
        let mut points = Vec::with_capacity(n.min(bytes.len()));
        for _ in 0..n {
            points.push(r.u32("map point id")?);
        }
        kfs.push(KeyFrameRecord {
            id,
            frame_index,
            timestamp,
            T_c_w,
            features: FrameFeatures {
                keypoints,
                descriptors,
                stereo,
            },
            points,
        });
    }
    let mut mps = Vec::with_capacity(n_mp.min(bytes.len()));
    for _ in 0..n_mp {
        let id = r.u32("map point id")?;
        let v3 = |r: &mut Reader, what: &str| -> Result<Vec3> {
            Ok(Vec3::new(r.f64(what)?, r.f64(what)?, r.f64(what)?))
        };
        let p_w = v3(&mut r, "point position")?;
        let normal = v3(&mut r, "point normal")?;
        let min_distance = r.f64("min distance")?;
        let max_distance = r.f64("max distance")?;
        let first_kf = r.u32("first keyframe")?;
        let ref_kf = r.u32("reference keyframe")?;
        let visible = r.u32("visible")?;
        let found = r.u32("found")?;
        let descriptor = r.descriptor(dim, &format, &format!("map point {id} descriptor"))?;
        mps.push(PointRecord {
            id,
            p_w,
            normal,
            min_distance,
            max_distance,
            first_kf,
            ref_kf,
            visible,
            found,
            descriptor,
        });
    }
    if r.pos != body.len() {
        return Err(err(
            name,
            format!("{} trailing bytes after the map", body.len() - r.pos),
        ));
    }
    let map = rebuild(name, pyramid, kfs, mps)?;
    Ok((header, map))
}

/// Rebuilds the map through its API (see the module doc).
fn rebuild(
    name: &str,
    pyramid: ScalePyramid,
    kfs: Vec<KeyFrameRecord>,
    mps: Vec<PointRecord>,
) -> Result<Map> {
    let mut map = Map::new(pyramid);
    let points: BTreeMap<u32, &PointRecord> = mps.iter().map(|p| (p.id, p)).collect();
    if points.len() != mps.len() {
        return Err(err(name, "duplicate map point ids"));
    }
    let mut kf_ids: BTreeMap<u32, KeyFrameId> = BTreeMap::new();
    let mut mp_ids: BTreeMap<u32, MapPointId> = BTreeMap::new();
    for kf in kfs {
        let new_kf = map.add_keyframe(kf.frame_index, kf.timestamp, kf.T_c_w, kf.features)?;
        if kf_ids.insert(kf.id, new_kf).is_some() {
            return Err(err(name, format!("duplicate keyframe id {}", kf.id)));
        }
        for (index, &m) in kf.points.iter().enumerate() {
            if m == NO_POINT {
                continue;
            }
            let Some(p) = points.get(&m) else {
                return Err(err(
                    name,
                    format!(
                        "keyframe {} keypoint {index} observes map point {m}, which is not in \
                         the file",
                        kf.id
                    ),
                ));
            };
            match mp_ids.get(&m) {
                Some(&id) => map.add_observation(new_kf, index, id)?,
                None => {
                    let id = map.add_map_point(p.p_w, new_kf, index)?;
                    mp_ids.insert(m, id);
                }
            }
        }
        map.update_connections(new_kf)?;
    }
    for p in &mps {
        let Some(&id) = mp_ids.get(&p.id) else {
            return Err(err(
                name,
                format!("map point {} is observed by no keyframe", p.id),
            ));
        };
        let kf = |k: u32, what: &str| {
            kf_ids.get(&k).copied().ok_or_else(|| {
                err(
                    name,
                    format!("map point {}: {what} keyframe {k} is not in the file", p.id),
                )
            })
        };
        let (first_kf, ref_kf) = (kf(p.first_kf, "first")?, kf(p.ref_kf, "reference")?);
        let mp = map.map_point_mut(id)?;
        mp.normal = p.normal;
        mp.min_distance = p.min_distance;
        mp.max_distance = p.max_distance;
        mp.first_kf = first_kf;
        mp.ref_kf = ref_kf;
        mp.visible = p.visible;
        mp.found = p.found;
        mp.descriptor = p.descriptor.clone();
    }
    let ids: Vec<KeyFrameId> = map.keyframes().map(|k| k.id).collect();
    for k in ids {
        map.update_connections(k)?;
    }
    Ok(map)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Keypoints per keyframe of the test maps.
    const N: usize = 40;
    /// Length of the float descriptors of the test maps (SuperPoint's).
    const D: usize = 256;

    /// A random unit vector of length `dim` (components uniform in [−1, 1), then normalised).
    fn unit(rng: &mut ChaCha8Rng, dim: usize) -> Vec<f32> {
        let mut v: Vec<f32> = (0..dim).map(|_| rng.random_range(-1.0..1.0)).collect();
        let n = norm(&v) as f32;
        v.iter_mut().for_each(|x| *x /= n);
        v
    }

    /// Three keyframes 1 m apart along z observing a row of points; `descriptors(k)` gives the
    /// descriptors of keyframe `k`'s keypoints.
    fn map_with(descriptors: impl Fn(usize) -> Descriptors) -> Map {
        let mut map = Map::new(ScalePyramid::new(1.2, 8).unwrap());
        let mut kfs = Vec::new();
        for k in 0..3 {
            let T_c_w = Se3::new(Mat3::identity(), Vec3::new(0.0, 0.0, -(k as f64)));
            let keypoints: Vec<Keypoint> = (0..N)
                .map(|i| Keypoint {
                    x: 10.0 + i as f32,
                    y: 20.0 + k as f32,
                    score: 0.5,
                    octave: (i % 3) as u8,
                    class: (i % 2 == 0).then_some((i % 11) as u16),
                })
                .collect();
            let stereo = (0..N)
                .map(|i| {
                    (i % 4 != 0).then_some(StereoMatch {
                        u_right: 5.0 + i as f64,
                        depth: 10.0 + i as f64 * 0.1,
                    })
                })
                .collect();
            let f = FrameFeatures {
                keypoints,
                descriptors: descriptors(k),
                stereo,
            };
            kfs.push(map.add_keyframe(k * 5, k as f64 * 0.5, T_c_w, f).unwrap());
        }
        for i in 0..N {
            let p = map
                .add_map_point(Vec3::new(i as f64 * 0.1, 0.5, 10.0), kfs[0], i)
                .unwrap();
            for &k in &kfs[1..] {
                if i % 5 != 0 {
                    map.add_observation(k, i, p).unwrap();
                }
            }
            map.update_normal_and_depth(p).unwrap();
            map.compute_descriptor(p).unwrap();
        }
        for &k in &kfs {
            map.update_connections(k).unwrap();
        }
        map
    }

    /// [`map_with`] binary (ORB-like, 32-byte) descriptors.
    fn small_map() -> Map {
        map_with(|k| Descriptors::Binary {
            bytes: 32,
            data: (0..N * 32).map(|j| ((j * 7 + k) % 251) as u8).collect(),
        })
    }

    /// [`map_with`] unit 256-D float descriptors (SuperPoint-like): each point has its own
    /// random descriptor, each keyframe sees it with a little noise (then re-normalised), so
    /// that the points' medoids are real choices; every descriptor is scaled by `norm`.
    fn float_map(norm: f32) -> Map {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let base: Vec<Vec<f32>> = (0..N).map(|_| unit(&mut rng, D)).collect();
        let rows: Vec<Vec<f32>> = (0..3)
            .map(|_| {
                base.iter()
                    .flat_map(|b| {
                        let noisy: Vec<f32> = b
                            .iter()
                            .map(|x| x + rng.random_range(-0.01..0.01))
                            .collect();
                        let n = super::norm(&noisy) as f32;
                        noisy.into_iter().map(move |x| x / n * norm)
                    })
                    .collect()
            })
            .collect();
        map_with(|k| Descriptors::Float {
            dim: D,
            data: rows[k].clone(),
        })
    }

    fn header() -> MapHeader {
        MapHeader {
            extractor: "orb".into(),
            descriptor_kind: DescriptorKind::Binary,
            descriptor_dim: 32,
            vocabulary: Some("orb.bin".into()),
        }
    }

    fn float_header() -> MapHeader {
        MapHeader {
            extractor: "sp-v1".into(),
            descriptor_kind: DescriptorKind::Float,
            descriptor_dim: D,
            vocabulary: Some("sp-v1.bin".into()),
        }
    }

    /// Everything but the float descriptors is identical; returns every float descriptor of
    /// `a` with its counterpart in `b` (keyframe rows, then point descriptors).
    fn same_structure<'m>(a: &'m Map, b: &'m Map) -> Vec<(&'m [f32], &'m [f32])> {
        assert_eq!(a.num_keyframes(), b.num_keyframes());
        assert_eq!(a.num_map_points(), b.num_map_points());
        let mut pairs = Vec::new();
        for (a, b) in a.keyframes().zip(b.keyframes()) {
            assert_eq!(a.T_c_w, b.T_c_w);
            assert_eq!((a.frame_index, a.timestamp), (b.frame_index, b.timestamp));
            assert_eq!(a.features.keypoints, b.features.keypoints);
            assert_eq!(a.features.stereo, b.features.stereo);
            assert_eq!(a.features.descriptors.kind(), b.features.descriptors.kind());
            assert_eq!(a.features.descriptors.dim(), b.features.descriptors.dim());
            assert_eq!(a.features.descriptors.len(), b.features.descriptors.len());
            assert_eq!(a.map_points(), b.map_points());
            assert_eq!(a.covisibles(), b.covisibles());
            assert_eq!(a.parent(), b.parent());
            match (&a.features.descriptors, &b.features.descriptors) {
                (Descriptors::Float { dim, data: x }, Descriptors::Float { data: y, .. }) => {
                    pairs.extend(x.chunks_exact(*dim).zip(y.chunks_exact(*dim)))
                }
                (x, y) => assert_eq!(x, y),
            }
        }
        for (a, b) in a.map_points().zip(b.map_points()) {
            assert_eq!(a.p_w, b.p_w);
            assert_eq!(a.normal, b.normal);
            assert_eq!(a.observations(), b.observations());
            assert_eq!(
                (a.min_distance, a.max_distance, a.first_kf, a.ref_kf),
                (b.min_distance, b.max_distance, b.first_kf, b.ref_kf)
            );
            assert_eq!((a.visible, a.found), (b.visible, b.found));
            match (&a.descriptor, &b.descriptor) {
                (Descriptor::Float(x), Descriptor::Float(y)) => {
                    pairs.push((x.as_slice(), y.as_slice()))
                }
                (x, y) => assert_eq!(x, y),
            }
        }
        pairs
    }

    fn l2(a: &[f32], b: &[f32]) -> f64 {
        f64::from(ssp_features::types::distance::l2_squared(a, b)).sqrt()
    }

    #[test]
    fn round_trip_keeps_the_map() {
        let map = small_map();
        let bytes = to_bytes(&map, &header()).unwrap();
        let (h, back) = from_bytes(&bytes, "mem").unwrap();
        assert_eq!(h, header());
        assert_eq!(back.num_keyframes(), 3);
        let pairs = same_structure(&map, &back);
        assert!(pairs.is_empty());
        for (a, b) in map.map_points().zip(back.map_points()) {
            assert_eq!(a.descriptor, b.descriptor);
        }
        // Saving the loaded map gives the same bytes.
        assert_eq!(to_bytes(&back, &header()).unwrap(), bytes);
    }

    #[test]
    fn binary_descriptors_are_stored_as_they_are_whatever_the_encoding() {
        let map = small_map();
        let f32_bytes = to_bytes_with(&map, &header(), DescriptorEncoding::F32).unwrap();
        for e in DescriptorEncoding::ALL {
            let bytes = to_bytes_with(&map, &header(), e).unwrap();
            assert_eq!(bytes, f32_bytes, "{e}");
        }
        let f = file_format(&f32_bytes, "mem").unwrap();
        assert_eq!(
            f,
            FileFormat {
                version: 2,
                descriptor_kind: DescriptorKind::Binary,
                encoding: DescriptorEncoding::F32,
                unit_descriptors: false,
            }
        );
    }

    /// Largest L2 error ‖x̂ − x‖ of a reloaded unit 256-D descriptor, by encoding.
    fn max_error(e: DescriptorEncoding) -> f64 {
        match e {
            DescriptorEncoding::F32 => 0.0,
            DescriptorEncoding::F16 => 1e-3,
            DescriptorEncoding::Q8 => 0.01,
        }
    }

    #[test]
    fn each_encoding_round_trips_a_float_map_within_its_error_bound() {
        let map = float_map(1.0);
        let mut sizes = Vec::new();
        for e in DescriptorEncoding::ALL {
            let bytes = to_bytes_with(&map, &float_header(), e).unwrap();
            sizes.push(bytes.len());
            assert_eq!(
                file_format(&bytes, "mem").unwrap(),
                FileFormat {
                    version: VERSION,
                    descriptor_kind: DescriptorKind::Float,
                    encoding: e,
                    unit_descriptors: true,
                }
            );
            let (h, back) = from_bytes(&bytes, "mem").unwrap();
            assert_eq!(h, float_header());
            let pairs = same_structure(&map, &back);
            assert_eq!(pairs.len(), 3 * N + N);
            let (mut worst, mut worst_dist) = (0.0_f64, 0.0_f64);
            for (i, (x, y)) in pairs.iter().enumerate() {
                let err = l2(x, y);
                worst = worst.max(err);
                if e == DescriptorEncoding::F32 {
                    assert_eq!(x, y);
                } else {
                    // Re-normalised: unit vectors again.
                    assert!((norm(y) - 1.0).abs() < 1e-5, "{e}: |x̂| = {}", norm(y));
                }
                // The bound of the module doc, doubled by the re-normalisation.
                let max_abs = x.iter().fold(0.0_f32, |m, v| m.max(v.abs()));
                if e == DescriptorEncoding::Q8 {
                    let bound = 2.0 * (D as f64).sqrt() * f64::from(max_abs) / 254.0;
                    assert!(err <= bound + 1e-6, "{e}: {err} > {bound}");
                }
                // Distances between descriptors (what the matcher sees) barely move.
                let (u, v) = pairs[(i + 7) % pairs.len()];
                worst_dist = worst_dist.max((l2(x, u) - l2(y, v)).abs());
            }
            eprintln!(
                "{e}: {} bytes, largest L2 error {worst:.2e}, distance error {worst_dist:.2e}",
                bytes.len()
            );
            assert!(worst <= max_error(e), "{e}: L2 error {worst}");
            assert!(
                worst_dist <= 2.0 * max_error(e),
                "{e}: distance error {worst_dist}"
            );
            // Saving the loaded map again keeps its keyframes' descriptors within the bound.
            let again = to_bytes_with(&back, &float_header(), e).unwrap();
            let (_, back2) = from_bytes(&again, "mem").unwrap();
            for (x, y) in same_structure(&map, &back2) {
                assert!(l2(x, y) <= max_error(e), "{e}: second round trip");
            }
        }
        // f32 ≈ 1060, f16 ≈ 548, q8 ≈ 296 bytes per keypoint.
        let ratio = |e: DescriptorEncoding| sizes[e.code() as usize] as f64 / sizes[0] as f64;
        assert!(
            ratio(DescriptorEncoding::Q8) <= 0.3,
            "q8 / f32 = {}",
            ratio(DescriptorEncoding::Q8)
        );
        assert!(
            ratio(DescriptorEncoding::F16) <= 0.55,
            "f16 / f32 = {}",
            ratio(DescriptorEncoding::F16)
        );
    }

    /// q8 on unit 256-D vectors: flat ones (components uniform, then normalised: max |x_i| ≈ 0.11)
    /// and peaky ones (one component raised: max |x_i| ≈ 0.33, like SuperPoint's, whose
    /// max |x_i| is 0.24 on average).
    #[test]
    fn q8_errors_on_unit_256d_vectors_are_within_their_bounds() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let decode = |x: &[f32]| {
            let mut bytes = Vec::new();
            encode_float(&mut bytes, x, DescriptorEncoding::Q8);
            assert_eq!(bytes.len(), 4 + D);
            let mut out = Vec::new();
            decode_float(&bytes, DescriptorEncoding::Q8, true, &mut out).unwrap();
            out
        };
        for (peaky, max_l2_error) in [(false, 0.01), (true, 0.02)] {
            let xs: Vec<Vec<f32>> = (0..1000)
                .map(|i| {
                    let mut v = unit(&mut rng, D);
                    if peaky {
                        v[i % D] += 0.3;
                        let n = norm(&v) as f32;
                        v.iter_mut().for_each(|x| *x /= n);
                    }
                    v
                })
                .collect();
            let ys: Vec<Vec<f32>> = xs.iter().map(|x| decode(x)).collect();
            let mut worst = 0.0_f64;
            for (x, y) in xs.iter().zip(&ys) {
                let err = l2(x, y);
                // The bound of the module doc, doubled by the re-normalisation.
                let max_abs = x.iter().fold(0.0_f32, |m, v| m.max(v.abs()));
                let bound = 2.0 * (D as f64).sqrt() * f64::from(max_abs) / 254.0;
                assert!(err <= bound, "{err} > {bound}");
                assert!((norm(y) - 1.0).abs() < 1e-5);
                worst = worst.max(err);
            }
            // What the matcher sees: the L2 distance between two descriptors.
            let worst_dist = (0..xs.len())
                .map(|i| {
                    let j = (i * 31 + 1) % xs.len();
                    (l2(&xs[i], &xs[j]) - l2(&ys[i], &ys[j])).abs()
                })
                .fold(0.0, f64::max);
            eprintln!(
                "q8, peaky {peaky}: largest L2 error {worst:.2e}, distance error {worst_dist:.2e}"
            );
            assert!(
                worst < max_l2_error,
                "peaky {peaky}: largest L2 error {worst}"
            );
            assert!(
                worst_dist < 0.01,
                "peaky {peaky}: largest distance error {worst_dist}"
            );
        }
        // The zero vector stays zero (s = 0).
        assert_eq!(decode(&[0.0; D]), vec![0.0; D]);
    }

    #[test]
    fn descriptors_that_are_not_unit_vectors_are_not_renormalised() {
        // SIFT-like magnitudes (norm 300): the UNIT flag is clear, q8 keeps the scale.
        let map = float_map(300.0);
        let bytes = to_bytes_with(&map, &float_header(), DescriptorEncoding::Q8).unwrap();
        assert!(!file_format(&bytes, "mem").unwrap().unit_descriptors);
        let (_, back) = from_bytes(&bytes, "mem").unwrap();
        for (x, y) in same_structure(&map, &back) {
            let max_abs = x.iter().fold(0.0_f32, |m, v| m.max(v.abs()));
            let bound = (D as f64).sqrt() * f64::from(max_abs) / 254.0;
            assert!(l2(x, y) <= bound * 1.0001, "{} > {bound}", l2(x, y));
            assert!((norm(y) - 300.0).abs() < 3.0, "{}", norm(y));
        }
    }

    #[test]
    fn values_an_encoding_cannot_hold_are_refused_when_saving() {
        let mut map = float_map(1.0);
        let kf = map.keyframes().nth(1).unwrap().id;
        if let Descriptors::Float { data, .. } =
            &mut map.keyframe_mut(kf).unwrap().features.descriptors
        {
            data[3 * D + 5] = 1e6;
        }
        let e = to_bytes_with(&map, &float_header(), DescriptorEncoding::F16)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("keypoint 3") && e.contains("1000000") && e.contains("f16"),
            "{e}"
        );
        // q8 holds it (not a unit vector any more: no re-normalisation), f32 too.
        to_bytes_with(&map, &float_header(), DescriptorEncoding::Q8).unwrap();
        if let Descriptors::Float { data, .. } =
            &mut map.keyframe_mut(kf).unwrap().features.descriptors
        {
            data[3 * D + 5] = f32::NAN;
        }
        let e = to_bytes_with(&map, &float_header(), DescriptorEncoding::Q8)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("keypoint 3") && e.contains("NaN") && e.contains("q8"),
            "{e}"
        );
    }

    /// The version 1 layout of commit ea83e6d, kept as it was (but for the version constant;
    /// the little-endian primitives are the module's [`Writer`]'s): it writes the version 1
    /// files that loading must still read.
    mod v1 {
        use crate::bow::io::fnv1a64;
        use crate::descriptor::{Descriptor, Descriptors};
        use crate::map::{KeyFrameId, Map};
        use crate::map_io::{MapHeader, Writer, MAGIC, NO_CLASS, NO_POINT};
        use crate::{DescriptorKind, Result, SlamError};

        /// A descriptor row as version 1 stored it (floats as f32, bits as bytes).
        fn descriptor_row(w: &mut Writer, d: &Descriptor) {
            match d {
                Descriptor::Float(v) => v.iter().for_each(|&x| w.f32(x)),
                Descriptor::Binary(v) => w.0.extend_from_slice(v),
            }
        }

        /// Serialises a map in format version 1.
        pub(super) fn to_bytes(map: &Map, header: &MapHeader) -> Result<Vec<u8>> {
            let mut w = Writer(Vec::new());
            w.0.extend_from_slice(MAGIC);
            w.u32(1);
            w.u8(match header.descriptor_kind {
                DescriptorKind::Float => 0,
                DescriptorKind::Binary => 1,
            });
            w.0.extend_from_slice(&[0, 0, 0]);
            w.len_u32(header.descriptor_dim, "descriptor length")?;
            w.f64(map.pyramid.scale_factor);
            w.u32(map.pyramid.n_levels);
            w.len_u32(map.num_keyframes(), "keyframes")?;
            w.len_u32(map.num_map_points(), "map points")?;
            w.name(&header.extractor)?;
            w.name(header.vocabulary.as_deref().unwrap_or(""))?;
            for kf in map.keyframes() {
                let f = &kf.features;
                if f.descriptors.kind() != header.descriptor_kind
                    || f.descriptors.dim() != header.descriptor_dim
                {
                    return Err(SlamError::BadInput(format!(
                        "map: keyframe {:?} has {:?} × {} descriptors, the header says {:?} × {}",
                        kf.id,
                        f.descriptors.kind(),
                        f.descriptors.dim(),
                        header.descriptor_kind,
                        header.descriptor_dim
                    )));
                }
                w.u32(kf.id.0);
                w.u64(kf.frame_index as u64);
                w.f64(kf.timestamp);
                for r in 0..3 {
                    for c in 0..3 {
                        w.f64(kf.T_c_w.rotation[(r, c)]);
                    }
                }
                (0..3).for_each(|i| w.f64(kf.T_c_w.translation[i]));
                w.len_u32(f.len(), "keypoints")?;
                for (k, s) in f.keypoints.iter().zip(&f.stereo) {
                    w.f32(k.x);
                    w.f32(k.y);
                    w.f32(k.score);
                    w.u8(k.octave);
                    w.u16(k.class.unwrap_or(NO_CLASS));
                    match s {
                        Some(s) => {
                            w.u8(1);
                            w.f64(s.u_right);
                            w.f64(s.depth);
                        }
                        None => {
                            w.u8(0);
                            w.f64(0.0);
                            w.f64(0.0);
                        }
                    }
                }
                match &f.descriptors {
                    Descriptors::Float { data, .. } => data.iter().for_each(|&x| w.f32(x)),
                    Descriptors::Binary { data, .. } => w.0.extend_from_slice(data),
                }
                for m in kf.map_points() {
                    w.u32(m.map_or(NO_POINT, |m| m.0));
                }
            }
            for mp in map.map_points() {
                w.u32(mp.id.0);
                (0..3).for_each(|i| w.f64(mp.p_w[i]));
                (0..3).for_each(|i| w.f64(mp.normal[i]));
                w.f64(mp.min_distance);
                w.f64(mp.max_distance);
                // Keyframe culling may leave a point's first (or reference) keyframe id pointing at a
                // culled keyframe, as in ORB-SLAM2 (`mnFirstKFid` is only an id); the file stores the
                // earliest keyframe still observing the point instead, so that every id it holds exists.
                let live = |k: KeyFrameId| map.keyframe(k).is_ok();
                let earliest = mp.observations().keys().next().copied();
                let first_kf = Some(mp.first_kf).filter(|&k| live(k)).or(earliest);
                let ref_kf = Some(mp.ref_kf).filter(|&k| live(k)).or(earliest);
                w.u32(first_kf.map_or(NO_POINT, |k| k.0));
                w.u32(ref_kf.map_or(NO_POINT, |k| k.0));
                w.u32(mp.visible);
                w.u32(mp.found);
                let (kind, len) = match &mp.descriptor {
                    Descriptor::Float(v) => (DescriptorKind::Float, v.len()),
                    Descriptor::Binary(v) => (DescriptorKind::Binary, v.len()),
                };
                if kind != header.descriptor_kind || len != header.descriptor_dim {
                    return Err(SlamError::BadInput(format!(
                        "map: point {:?} has a {kind:?} × {len} descriptor, the header says {:?} × {}",
                        mp.id, header.descriptor_kind, header.descriptor_dim
                    )));
                }
                descriptor_row(&mut w, &mp.descriptor);
            }
            let sum = fnv1a64(&w.0);
            w.u64(sum);
            Ok(w.0)
        }
    }

    #[test]
    fn a_version_1_file_still_loads() {
        for (map, h) in [(float_map(1.0), float_header()), (small_map(), header())] {
            let bytes = v1::to_bytes(&map, &h).unwrap();
            let f = file_format(&bytes, "old.sspmap").unwrap();
            assert_eq!((f.version, f.encoding), (1, DescriptorEncoding::F32));
            let (back_h, back) = from_bytes(&bytes, "old.sspmap").unwrap();
            assert_eq!(back_h, h);
            // f32 descriptors: everything exact.
            for (x, y) in same_structure(&map, &back) {
                assert_eq!(x, y);
            }
            for (a, b) in map.map_points().zip(back.map_points()) {
                assert_eq!(a.descriptor, b.descriptor);
            }
            // Saved again, it is a version 2 file whose f32 body is the version 1 body.
            let v2 = to_bytes_with(&back, &h, DescriptorEncoding::F32).unwrap();
            assert_eq!(v2.len(), bytes.len());
            assert_eq!(&v2[16..v2.len() - 8], &bytes[16..bytes.len() - 8]);
        }
    }

    /// `bytes` with `edit` applied and the checksum recomputed.
    fn resealed(bytes: &[u8], edit: impl FnOnce(&mut Vec<u8>)) -> Vec<u8> {
        let mut b = bytes[..bytes.len() - CHECKSUM_LEN].to_vec();
        edit(&mut b);
        let sum = fnv1a64(&b);
        b.extend_from_slice(&sum.to_le_bytes());
        b
    }

    /// Offset of keyframe 0's first descriptor in a file of [`float_map`].
    fn first_descriptor_offset(h: &MapHeader) -> usize {
        40 + 4
            + h.extractor.len()
            + 4
            + h.vocabulary.as_ref().map_or(0, |v| v.len())
            + 4
            + 8
            + 8
            + 12 * 8
            + 4
            + N * 32
    }

    #[test]
    fn truncated_or_corrupted_version_2_files_are_clear_errors() {
        let h = float_header();
        let bytes = to_bytes_with(&float_map(1.0), &h, DescriptorEncoding::Q8).unwrap();
        let e = from_bytes(&bytes[..bytes.len() / 2], "m.map")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("m.map") && e.contains("checksum mismatch"),
            "{e}"
        );
        let mut bad = bytes.clone();
        bad[bytes.len() / 3] ^= 0x40;
        let e = from_bytes(&bad, "m.map").unwrap_err().to_string();
        assert!(
            e.contains("m.map") && e.contains("checksum mismatch"),
            "{e}"
        );

        // Header fields, checksum intact.
        let cases: [(usize, u8, &str); 4] = [
            (
                13,
                7,
                "descriptor encoding 7 (expected 0 = f32, 1 = f16 or 2 = q8)",
            ),
            (14, 0x03, "flags 0x03"),
            (15, 9, "reserved byte 15 is 9"),
            (12, 5, "descriptor kind 5"),
        ];
        for (at, v, what) in cases {
            let b = resealed(&bytes, |b| b[at] = v);
            let e = from_bytes(&b, "m.map").unwrap_err().to_string();
            assert!(e.contains("m.map") && e.contains(what), "{e}");
        }
        let orb = to_bytes(&small_map(), &header()).unwrap();
        let b = resealed(&orb, |b| b[13] = 2);
        let e = from_bytes(&b, "o.map").unwrap_err().to_string();
        assert!(e.contains("encoding 2 for binary descriptors"), "{e}");

        // A negative q8 scale: the field, the keyframe and the byte are named.
        let at = first_descriptor_offset(&h);
        let b = resealed(&bytes, |b| {
            b[at..at + 4].copy_from_slice(&(-1.0_f32).to_le_bytes())
        });
        let e = from_bytes(&b, "m.map").unwrap_err().to_string();
        assert!(
            e.contains("m.map")
                && e.contains("keyframe 0 descriptors: descriptor 0")
                && e.contains(&format!("at byte {at}"))
                && e.contains("q8 scale -1"),
            "{e}"
        );
        // A non-finite f16 value.
        let f16_bytes = to_bytes_with(&float_map(1.0), &h, DescriptorEncoding::F16).unwrap();
        let b = resealed(&f16_bytes, |b| {
            b[at + 2 * D + 4..at + 2 * D + 6].copy_from_slice(&f16::INFINITY.to_le_bytes())
        });
        let e = from_bytes(&b, "m.map").unwrap_err().to_string();
        assert!(
            e.contains("keyframe 0 descriptors: descriptor 1")
                && e.contains("non-finite f16 value inf (component 2)"),
            "{e}"
        );
        // Cut inside the descriptors of a keyframe, resealed: the truncation is named.
        let b = resealed(&bytes, |b| b.truncate(at + 100));
        let e = from_bytes(&b, "m.map").unwrap_err().to_string();
        assert!(e.contains("truncated: keyframe 0 descriptors"), "{e}");
        // A version from the future.
        let b = resealed(&bytes, |b| b[8] = 3);
        let e = from_bytes(&b, "m.map").unwrap_err().to_string();
        assert!(
            e.contains("format version 3, this build reads versions 1 to 2"),
            "{e}"
        );
    }

    #[test]
    fn truncated_corrupt_foreign_and_mismatched_files_are_clear_errors() {
        let bytes = to_bytes(&small_map(), &header()).unwrap();
        let e = from_bytes(&bytes[..bytes.len() / 2], "m.map").unwrap_err();
        assert!(
            e.to_string().contains("m.map") && e.to_string().contains("checksum"),
            "{e}"
        );
        let mut bad = bytes.clone();
        bad[100] ^= 0x40;
        let e = from_bytes(&bad, "m.map").unwrap_err().to_string();
        assert!(e.contains("checksum mismatch"), "{e}");
        let e = from_bytes(b"SSPVOCAB........", "v.bin")
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad magic"), "{e}");
        let mut v9 = bytes.clone();
        v9[8] = 9;
        let e = from_bytes(&v9, "m.map").unwrap_err().to_string();
        assert!(e.contains("version 9"), "{e}");

        let sp = float_header();
        let e = check_compatible(&header(), &sp, "m.map")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("m.map") && e.contains("'orb'") && e.contains("'sp-v1'"),
            "{e}"
        );
        let other_vocab = MapHeader {
            vocabulary: None,
            ..header()
        };
        let e = check_compatible(&header(), &other_vocab, "m.map")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("vocabulary 'orb.bin'") && e.contains("'none'"),
            "{e}"
        );
        check_compatible(&header(), &header(), "m.map").unwrap();
    }

    #[test]
    fn encoding_names() {
        for e in DescriptorEncoding::ALL {
            assert_eq!(e.name().parse::<DescriptorEncoding>().unwrap(), e);
            assert_eq!(e.to_string(), e.name());
            assert_eq!(DescriptorEncoding::from_code(e.code()), Some(e));
        }
        assert_eq!(DescriptorEncoding::default(), DescriptorEncoding::Q8);
        let e = "q4".parse::<DescriptorEncoding>().unwrap_err().to_string();
        assert!(e.contains("'q4'") && e.contains("f32, f16 or q8"), "{e}");
        assert_eq!(DescriptorEncoding::Q8.descriptor_bytes(256), Some(260));
        assert_eq!(DescriptorEncoding::F16.descriptor_bytes(256), Some(512));
        assert_eq!(DescriptorEncoding::F32.descriptor_bytes(256), Some(1024));
    }

    #[test]
    fn save_and_load_a_file() {
        let dir = std::env::temp_dir().join(format!("ssp-map-io-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.sspmap");
        save(&path, &small_map(), &header()).unwrap();
        let (_, m) = load(&path).unwrap();
        assert_eq!(m.num_keyframes(), 3);
        for e in DescriptorEncoding::ALL {
            save_with(&path, &float_map(1.0), &float_header(), e).unwrap();
            let bytes = std::fs::read(&path).unwrap();
            assert_eq!(file_format(&bytes, "a").unwrap().encoding, e);
            let (h, m) = load(&path).unwrap();
            assert_eq!((h, m.num_keyframes()), (float_header(), 3));
        }
        let e = load(&dir.join("missing.sspmap")).unwrap_err().to_string();
        assert!(
            e.contains("missing.sspmap") && e.contains("cannot read"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
