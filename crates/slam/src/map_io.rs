//! Saving and loading a [`Map`]: a versioned binary file with a checksum (version 1),
//! little-endian throughout.
//!
//! ```text
//! 0    8           magic "SSPMAP\0\0"
//! 8    4   u32     format version (1)
//! 12   1   u8      descriptor kind (0 = float / L2, 1 = binary / Hamming)
//! 13   3           reserved (0)
//! 16   4   u32     descriptor length D (floats or bytes)
//! 20   8   f64     pyramid scale factor s
//! 28   4   u32     pyramid levels L
//! 32   4   u32     number of keyframes K
//! 36   4   u32     number of map points P
//! 40   4+E         extractor name (u32 length, UTF-8), e.g. "orb", "sp-v1"
//! ..   4+V         vocabulary name (u32 length, UTF-8; empty = none)
//! ..   K ×         keyframe: u32 id, u64 frame index, f64 timestamp, 12 f64 `T_c_w` (R row-major,
//!                  then t), u32 N, N × (f32 x, f32 y, f32 score, u8 octave, u16 class
//!                  [0xFFFF = none], u8 stereo flag, f64 u_right, f64 depth), N × D descriptor
//!                  values, N × u32 map point id [0xFFFF_FFFF = none]
//! ..   P ×         map point: u32 id, 3 f64 p_w, 3 f64 normal, f64 d_min, f64 d_max,
//!                  u32 first keyframe, u32 reference keyframe, u32 visible, u32 found, D values
//! end−8 8  u64     FNV-1a 64 of every preceding byte
//! ```
//!
//! The observations are not stored twice: keyframe `k` observes point `m` at keypoint `i` ⇔
//! the `i`-th map point id of `k` is `m` (the map's own invariant). Loading checks the magic,
//! version, checksum, that every id referenced exists, then rebuilds the map through the
//! [`Map`] API in keyframe id order (ids are renumbered densely): keyframe `k` is inserted with
//! its observations and connected, so that its spanning-tree parent is its strongest covisible
//! *earlier* keyframe (ORB-SLAM2's rule at insertion); the saved point attributes (normal, depth
//! range, medoid descriptor, visibility counters) are then restored and every keyframe's
//! covisibility recomputed. The spanning tree is therefore rebuilt, not copied: after keyframe
//! culling it may differ from the tree of the run that saved the map.
//! A point's first or reference keyframe that was culled is saved as the earliest keyframe
//! still observing the point.
//!
//! [`check_compatible`] refuses a map made with another extractor, descriptor or vocabulary.

use crate::bow::io::fnv1a64;
use crate::descriptor::{Descriptor, Descriptors, Keypoint};
use crate::map::{FrameFeatures, KeyFrameId, Map, MapPointId, ScalePyramid, StereoMatch};
use crate::{DescriptorKind, Result, SlamError};
use ssp_geometry::{Mat3, Se3, Vec3};
use std::collections::BTreeMap;
use std::path::Path;

/// File magic.
pub const MAGIC: &[u8; 8] = b"SSPMAP\0\0";
/// Current format version.
pub const VERSION: u32 = 1;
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
    fn descriptor_row(&mut self, d: &Descriptor) {
        match d {
            Descriptor::Float(v) => v.iter().for_each(|&x| self.f32(x)),
            Descriptor::Binary(v) => self.0.extend_from_slice(v),
        }
    }
}

/// Serialises a map (see the module doc for the layout).
pub fn to_bytes(map: &Map, header: &MapHeader) -> Result<Vec<u8>> {
    let mut w = Writer(Vec::new());
    w.0.extend_from_slice(MAGIC);
    w.u32(VERSION);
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
        w.descriptor_row(&mp.descriptor);
    }
    let sum = fnv1a64(&w.0);
    w.u64(sum);
    Ok(w.0)
}

/// Writes a map file atomically (a temporary file renamed into place).
pub fn save(path: &Path, map: &Map, header: &MapHeader) -> Result<()> {
    let bytes = to_bytes(map, header)?;
    let p = path.display().to_string();
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, &bytes).map_err(|e| err(&p, format!("cannot write: {e}")))?;
    std::fs::rename(&tmp, path).map_err(|e| err(&p, format!("cannot rename into place: {e}")))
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
    fn descriptor_values(&mut self, kind: DescriptorKind, n: usize, what: &str) -> Result<Vec<u8>> {
        let unit = match kind {
            DescriptorKind::Float => 4,
            DescriptorKind::Binary => 1,
        };
        let len = n
            .checked_mul(unit)
            .ok_or_else(|| err(self.name, format!("{what}: size overflow")))?;
        Ok(self.take(len, what)?.to_vec())
    }
}

fn floats(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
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

/// Parses a map file's bytes; `name` is used in errors.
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
    if version != VERSION {
        return Err(err(
            name,
            format!("format version {version}, this build reads version {VERSION}"),
        ));
    }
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
    let kind = match r.u8("descriptor kind")? {
        0 => DescriptorKind::Float,
        1 => DescriptorKind::Binary,
        v => return Err(err(name, format!("descriptor kind {v} (expected 0 or 1)"))),
    };
    r.take(3, "reserved")?;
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
        let values = r.descriptor_values(kind, n * dim, "descriptors")?;
        let descriptors = match kind {
            DescriptorKind::Float => Descriptors::Float {
                dim,
                data: floats(&values),
            },
            DescriptorKind::Binary => Descriptors::Binary {
                bytes: dim,
                data: values,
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
        let values = r.descriptor_values(kind, dim, "point descriptor")?;
        let descriptor = match kind {
            DescriptorKind::Float => Descriptor::Float(floats(&values)),
            DescriptorKind::Binary => Descriptor::Binary(values),
        };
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

    /// Three keyframes 1 m apart along z observing a grid of points; binary descriptors.
    fn small_map() -> Map {
        let mut map = Map::new(ScalePyramid::new(1.2, 8).unwrap());
        let n = 40;
        let mut kfs = Vec::new();
        for k in 0..3 {
            let T_c_w = Se3::new(Mat3::identity(), Vec3::new(0.0, 0.0, -(k as f64)));
            let keypoints: Vec<Keypoint> = (0..n)
                .map(|i| Keypoint {
                    x: 10.0 + i as f32,
                    y: 20.0 + k as f32,
                    score: 0.5,
                    octave: (i % 3) as u8,
                    class: (i % 2 == 0).then_some((i % 11) as u16),
                })
                .collect();
            let data: Vec<u8> = (0..n * 32).map(|j| ((j * 7 + k) % 251) as u8).collect();
            let stereo = (0..n)
                .map(|i| {
                    (i % 4 != 0).then_some(StereoMatch {
                        u_right: 5.0 + i as f64,
                        depth: 10.0 + i as f64 * 0.1,
                    })
                })
                .collect();
            let f = FrameFeatures {
                keypoints,
                descriptors: Descriptors::Binary { bytes: 32, data },
                stereo,
            };
            kfs.push(map.add_keyframe(k * 5, k as f64 * 0.5, T_c_w, f).unwrap());
        }
        for i in 0..n {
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

    fn header() -> MapHeader {
        MapHeader {
            extractor: "orb".into(),
            descriptor_kind: DescriptorKind::Binary,
            descriptor_dim: 32,
            vocabulary: Some("orb.bin".into()),
        }
    }

    #[test]
    fn round_trip_keeps_the_map() {
        let map = small_map();
        let bytes = to_bytes(&map, &header()).unwrap();
        let (h, back) = from_bytes(&bytes, "mem").unwrap();
        assert_eq!(h, header());
        assert_eq!(back.num_keyframes(), 3);
        assert_eq!(back.num_map_points(), map.num_map_points());
        for (a, b) in map.keyframes().zip(back.keyframes()) {
            assert_eq!(a.T_c_w, b.T_c_w);
            assert_eq!(a.features, b.features);
            assert_eq!(a.map_points(), b.map_points());
            assert_eq!(a.covisibles(), b.covisibles());
            assert_eq!(a.parent(), b.parent());
        }
        for (a, b) in map.map_points().zip(back.map_points()) {
            assert_eq!(a.p_w, b.p_w);
            assert_eq!(a.normal, b.normal);
            assert_eq!(a.descriptor, b.descriptor);
            assert_eq!(a.observations(), b.observations());
            assert_eq!(
                (a.min_distance, a.max_distance),
                (b.min_distance, b.max_distance)
            );
        }
        // Saving the loaded map gives the same bytes.
        assert_eq!(to_bytes(&back, &header()).unwrap(), bytes);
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
        let mut v2 = bytes.clone();
        v2[8] = 2;
        let e = from_bytes(&v2, "m.map").unwrap_err().to_string();
        assert!(e.contains("version 2"), "{e}");

        let sp = MapHeader {
            extractor: "sp-v1".into(),
            descriptor_kind: DescriptorKind::Float,
            descriptor_dim: 256,
            vocabulary: Some("sp-v1.bin".into()),
        };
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
    fn save_and_load_a_file() {
        let dir = std::env::temp_dir().join(format!("ssp-map-io-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("a.sspmap");
        save(&path, &small_map(), &header()).unwrap();
        let (_, m) = load(&path).unwrap();
        assert_eq!(m.num_keyframes(), 3);
        let e = load(&dir.join("missing.sspmap")).unwrap_err().to_string();
        assert!(
            e.contains("missing.sspmap") && e.contains("cannot read"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
