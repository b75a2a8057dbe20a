//! Descriptor matching (no tch).
//!
//! * Float descriptors: Euclidean distance, computed from dot products
//!   `||a - b||^2 = ||a||^2 + ||b||^2 - 2 a.b` in cache-sized blocks (queries x train tiles), in
//!   parallel over query blocks with rayon. Nearest neighbour per query, with optional
//!   - mutual check: `j = NN(i)` and `i = NN(j)`;
//!   - ratio test (Lowe 2004): `d1 / d2 < ratio`;
//!   - distance threshold: `d1 <= max_distance` (default 0.7, Magic Leap's demo `nn_thresh` on
//!     unit descriptors).
//! * Binary descriptors: Hamming distance (popcount of XOR over 64-bit words), same options.
//! * Projection-guided matching for SLAM ([`match_guided`]): for each query (a map point with a
//!   predicted image position), the best descriptor among the keypoints within `radius` pixels,
//!   optionally restricted to a range of pyramid levels and to one semantic class; candidates
//!   come from a [`KeypointGrid`] (ORB-SLAM2's `GetFeaturesInArea`). Guided matching does not
//!   enforce one-to-one assignment; the caller resolves conflicts.

use std::ops::RangeInclusive;

use rayon::prelude::*;

use crate::error::{FeatureError, Result};
pub use crate::types::distance::{dot, hamming, l2_squared};
use crate::types::{DescriptorRef, Descriptors, Keypoint};

/// Default distance threshold for unit float descriptors (Magic Leap's demo `nn_thresh`).
pub const DEFAULT_L2_THRESHOLD: f32 = 0.7;
/// ORB-SLAM2's strict Hamming threshold for ORB (`ORBmatcher::TH_LOW`).
pub const ORB_HAMMING_LOW: f32 = 50.0;
/// ORB-SLAM2's loose Hamming threshold for ORB (`ORBmatcher::TH_HIGH`).
pub const ORB_HAMMING_HIGH: f32 = 100.0;
/// Queries per block.
const QUERY_BLOCK: usize = 16;
/// Train descriptors per tile.
const TRAIN_TILE: usize = 64;

/// One correspondence.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    /// Index in the first (query) set.
    pub query: usize,
    /// Index in the second (train) set.
    pub train: usize,
    /// Distance (L2 or Hamming).
    pub distance: f32,
}

/// Options of brute-force matching.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MatchOptions {
    /// Keep only mutual nearest neighbours.
    pub mutual: bool,
    /// Lowe's ratio test threshold on `d1 / d2`.
    pub ratio: Option<f32>,
    /// Maximum accepted distance.
    pub max_distance: Option<f32>,
}

impl Default for MatchOptions {
    fn default() -> Self {
        Self {
            mutual: true,
            ratio: None,
            max_distance: Some(DEFAULT_L2_THRESHOLD),
        }
    }
}

/// Best and second-best of a query, and best query per train column within a block.
#[derive(Debug, Clone, Copy)]
struct Best {
    d1: f32,
    i1: usize,
    d2: f32,
}

const NONE: Best = Best {
    d1: f32::INFINITY,
    i1: usize::MAX,
    d2: f32::INFINITY,
};

impl Best {
    fn push(&mut self, d: f32, i: usize) {
        if d < self.d1 {
            self.d2 = self.d1;
            self.d1 = d;
            self.i1 = i;
        } else if d < self.d2 {
            self.d2 = d;
        }
    }
}

/// Row bests of a query block and its column bests `(distance, query)`.
type BlockBests = (Vec<Best>, Vec<(f32, usize)>);

/// Brute-force nearest neighbours with a generic distance on a blocked, parallel loop.
/// `dist(qi, tj)` returns the (squared, for L2) distance; `finish` maps it to the reported one.
fn brute_force<F, G>(nq: usize, nt: usize, opts: &MatchOptions, dist: F, finish: G) -> Vec<Match>
where
    F: Fn(usize, usize) -> f32 + Sync,
    G: Fn(f32) -> f32 + Sync,
{
    if nq == 0 || nt == 0 {
        return Vec::new();
    }
    // Per block: row bests and the block's column bests (d, query).
    let blocks: Vec<BlockBests> = (0..nq.div_ceil(QUERY_BLOCK))
        .into_par_iter()
        .map(|b| {
            let q0 = b * QUERY_BLOCK;
            let q1 = (q0 + QUERY_BLOCK).min(nq);
            let mut rows = vec![NONE; q1 - q0];
            let mut cols = vec![(f32::INFINITY, usize::MAX); nt];
            for t0 in (0..nt).step_by(TRAIN_TILE) {
                let t1 = (t0 + TRAIN_TILE).min(nt);
                for (qi, row) in (q0..q1).zip(rows.iter_mut()) {
                    for (tj, col) in (t0..t1).zip(cols[t0..t1].iter_mut()) {
                        let d = dist(qi, tj);
                        row.push(d, tj);
                        if d < col.0 {
                            *col = (d, qi);
                        }
                    }
                }
            }
            (rows, cols)
        })
        .collect();
    let mut col_best = vec![(f32::INFINITY, usize::MAX); nt];
    for (_, cols) in &blocks {
        for (acc, c) in col_best.iter_mut().zip(cols) {
            if c.0 < acc.0 {
                *acc = *c;
            }
        }
    }
    let mut out = Vec::new();
    for (b, (rows, _)) in blocks.iter().enumerate() {
        for (k, best) in rows.iter().enumerate() {
            let qi = b * QUERY_BLOCK + k;
            if best.i1 == usize::MAX {
                continue;
            }
            let d1 = finish(best.d1);
            if opts.mutual && col_best[best.i1].1 != qi {
                continue;
            }
            if let Some(r) = opts.ratio {
                if best.d2.is_finite() && d1 >= r * finish(best.d2) {
                    continue;
                }
            }
            if let Some(m) = opts.max_distance {
                if d1 > m {
                    continue;
                }
            }
            out.push(Match {
                query: qi,
                train: best.i1,
                distance: d1,
            });
        }
    }
    out
}

/// Brute-force L2 matching of `N x dim` float sets `a` (queries) and `b` (train).
pub fn match_float(a: &[f32], b: &[f32], dim: usize, opts: &MatchOptions) -> Result<Vec<Match>> {
    if dim == 0 || !a.len().is_multiple_of(dim) || !b.len().is_multiple_of(dim) {
        return Err(FeatureError::DescriptorMismatch(format!(
            "buffers of {} and {} floats are not multiples of dim {dim}",
            a.len(),
            b.len()
        )));
    }
    let (na, nb) = (a.len() / dim, b.len() / dim);
    let norm = |m: &[f32], n: usize| -> Vec<f32> {
        (0..n)
            .into_par_iter()
            .map(|i| {
                let r = &m[i * dim..(i + 1) * dim];
                dot(r, r)
            })
            .collect()
    };
    let (sa, sb) = (norm(a, na), norm(b, nb));
    Ok(brute_force(
        na,
        nb,
        opts,
        |i, j| {
            let d =
                sa[i] + sb[j] - 2.0 * dot(&a[i * dim..(i + 1) * dim], &b[j * dim..(j + 1) * dim]);
            d.max(0.0)
        },
        f32::sqrt,
    ))
}

/// Brute-force Hamming matching of `N x bytes` bit-string sets.
pub fn match_binary(a: &[u8], b: &[u8], bytes: usize, opts: &MatchOptions) -> Result<Vec<Match>> {
    if bytes == 0 || !a.len().is_multiple_of(bytes) || !b.len().is_multiple_of(bytes) {
        return Err(FeatureError::DescriptorMismatch(format!(
            "buffers of {} and {} bytes are not multiples of {bytes}",
            a.len(),
            b.len()
        )));
    }
    let (na, nb) = (a.len() / bytes, b.len() / bytes);
    Ok(brute_force(
        na,
        nb,
        opts,
        |i, j| {
            hamming(
                &a[i * bytes..(i + 1) * bytes],
                &b[j * bytes..(j + 1) * bytes],
            ) as f32
        },
        |d| d,
    ))
}

/// Brute-force matching of two descriptor sets of the same kind and length.
pub fn match_descriptors(
    a: &Descriptors,
    b: &Descriptors,
    opts: &MatchOptions,
) -> Result<Vec<Match>> {
    match (a, b) {
        (Descriptors::Float { dim: da, data: x }, Descriptors::Float { dim: db, data: y })
            if da == db =>
        {
            match_float(x, y, *da, opts)
        }
        (
            Descriptors::Binary { bytes: ba, data: x },
            Descriptors::Binary { bytes: bb, data: y },
        ) if ba == bb => match_binary(x, y, *ba, opts),
        _ => Err(FeatureError::DescriptorMismatch(format!(
            "cannot match {:?} x {} with {:?} x {}",
            a.kind(),
            a.dim(),
            b.kind(),
            b.dim()
        ))),
    }
}

/// A uniform grid over keypoint positions for radius queries.
#[derive(Debug, Clone)]
pub struct KeypointGrid {
    cell: f32,
    cols: usize,
    rows: usize,
    cells: Vec<Vec<u32>>,
}

impl KeypointGrid {
    /// Buckets `keypoints` of a `width x height` image into cells of `cell` pixels.
    pub fn new(keypoints: &[Keypoint], width: usize, height: usize, cell: f32) -> Result<Self> {
        if !(cell.is_finite() && cell > 0.0) {
            return Err(FeatureError::InvalidConfig {
                name: "grid cell",
                value: cell.to_string(),
                reason: "must be a positive number of pixels".into(),
            });
        }
        let cols = ((width as f32 / cell).ceil() as usize).max(1);
        let rows = ((height as f32 / cell).ceil() as usize).max(1);
        let mut cells = vec![Vec::new(); cols * rows];
        for (i, k) in keypoints.iter().enumerate() {
            let c = ((k.x / cell).floor().max(0.0) as usize).min(cols - 1);
            let r = ((k.y / cell).floor().max(0.0) as usize).min(rows - 1);
            cells[r * cols + c].push(i as u32);
        }
        Ok(Self {
            cell,
            cols,
            rows,
            cells,
        })
    }

    /// Indices of keypoints within `radius` pixels (Euclidean) of `(x, y)`.
    pub fn within(&self, keypoints: &[Keypoint], x: f32, y: f32, radius: f32) -> Vec<usize> {
        let mut out = Vec::new();
        if !(x.is_finite() && y.is_finite() && radius >= 0.0) {
            return out;
        }
        let lo = |v: f32, n: usize| (((v - radius) / self.cell).floor().max(0.0) as usize).min(n);
        let hi = |v: f32, n: usize| {
            let h = ((v + radius) / self.cell).floor();
            if h < 0.0 {
                None
            } else {
                Some((h as usize).min(n - 1))
            }
        };
        let (Some(c1), Some(r1)) = (hi(x, self.cols), hi(y, self.rows)) else {
            return out;
        };
        let (c0, r0) = (lo(x, self.cols), lo(y, self.rows));
        let r2 = radius * radius;
        for r in r0..=r1 {
            for c in c0..=c1 {
                for &i in &self.cells[r * self.cols + c] {
                    let k = &keypoints[i as usize];
                    let (dx, dy) = (k.x - x, k.y - y);
                    if dx * dx + dy * dy <= r2 {
                        out.push(i as usize);
                    }
                }
            }
        }
        out
    }
}

/// A projection-guided query: a descriptor and where it should appear.
#[derive(Debug, Clone)]
pub struct GuidedQuery<'a> {
    /// Predicted column.
    pub x: f32,
    /// Predicted row.
    pub y: f32,
    /// Search radius in pixels.
    pub radius: f32,
    /// The query descriptor.
    pub descriptor: DescriptorRef<'a>,
    /// Accept only keypoints whose pyramid level lies in this range.
    pub octaves: Option<RangeInclusive<u8>>,
    /// Accept only keypoints of this semantic class.
    pub class: Option<u16>,
}

/// For each query, the best keypoint within its radius (after level/class filters), if its
/// distance is `<= max_distance` and it passes the ratio test (when given) against the second
/// best candidate.
pub fn match_guided(
    queries: &[GuidedQuery<'_>],
    keypoints: &[Keypoint],
    descriptors: &Descriptors,
    grid: &KeypointGrid,
    max_distance: f32,
    ratio: Option<f32>,
) -> Result<Vec<Option<Match>>> {
    if descriptors.len() != keypoints.len() {
        return Err(FeatureError::DescriptorMismatch(format!(
            "{} keypoints but {} descriptors",
            keypoints.len(),
            descriptors.len()
        )));
    }
    Ok(queries
        .par_iter()
        .enumerate()
        .map(|(qi, q)| {
            let mut best = NONE;
            for j in grid.within(keypoints, q.x, q.y, q.radius) {
                let k = &keypoints[j];
                if let Some(r) = &q.octaves {
                    if !r.contains(&k.octave) {
                        continue;
                    }
                }
                if q.class.is_some() && k.class != q.class {
                    continue;
                }
                let Some(d) = descriptors.row(j).and_then(|r| q.descriptor.distance(&r)) else {
                    continue;
                };
                best.push(d, j);
            }
            if best.i1 == usize::MAX || best.d1 > max_distance {
                return None;
            }
            if let Some(r) = ratio {
                if best.d2.is_finite() && best.d1 >= r * best.d2 {
                    return None;
                }
            }
            Some(Match {
                query: qi,
                train: best.i1,
                distance: best.d1,
            })
        })
        .collect())
}

#[cfg(test)]
mod tests;
