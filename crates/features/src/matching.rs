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
/// Independent accumulator lanes in the dot product (lets the compiler vectorise).
const LANES: usize = 16;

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

/// Dot product with `LANES` independent partial sums.
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..LANES {
            acc[l] += x[l] * y[l];
        }
    }
    let tail: f32 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    acc.iter().sum::<f32>() + tail
}

/// Squared Euclidean distance.
pub fn l2_squared(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for l in 0..LANES {
            let d = x[l] - y[l];
            acc[l] += d * d;
        }
    }
    let tail: f32 = ra.iter().zip(rb).map(|(x, y)| (x - y) * (x - y)).sum();
    acc.iter().sum::<f32>() + tail
}

/// Hamming distance between two bit strings of equal length.
pub fn hamming(a: &[u8], b: &[u8]) -> u32 {
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    let mut n = 0u32;
    for (x, y) in ca.zip(cb) {
        let mut wx = [0u8; 8];
        let mut wy = [0u8; 8];
        wx.copy_from_slice(x);
        wy.copy_from_slice(y);
        n += (u64::from_le_bytes(wx) ^ u64::from_le_bytes(wy)).count_ones();
    }
    n + ra
        .iter()
        .zip(rb)
        .map(|(x, y)| (x ^ y).count_ones())
        .sum::<u32>()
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
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn unit_rows(rng: &mut ChaCha8Rng, n: usize, dim: usize) -> Vec<f32> {
        let mut v: Vec<f32> = (0..n * dim).map(|_| rng.random::<f32>() - 0.5).collect();
        for r in v.chunks_mut(dim) {
            let s = dot(r, r).sqrt();
            r.iter_mut().for_each(|x| *x /= s);
        }
        v
    }

    /// Reference: the plain double loop.
    fn naive(a: &[f32], b: &[f32], dim: usize) -> Vec<(usize, f32)> {
        a.chunks(dim)
            .map(|q| {
                b.chunks(dim)
                    .enumerate()
                    .map(|(j, t)| (j, l2_squared(q, t).sqrt()))
                    .min_by(|x, y| x.1.total_cmp(&y.1))
                    .unwrap()
            })
            .collect()
    }

    #[test]
    fn blocked_matcher_equals_naive_loop() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let dim = 256;
        let a = unit_rows(&mut rng, 150, dim);
        let b = unit_rows(&mut rng, 133, dim);
        let opts = MatchOptions {
            mutual: false,
            ratio: None,
            max_distance: None,
        };
        let m = match_float(&a, &b, dim, &opts).unwrap();
        let r = naive(&a, &b, dim);
        assert_eq!(m.len(), 150);
        for x in &m {
            assert_eq!(x.train, r[x.query].0);
            assert!((x.distance - r[x.query].1).abs() < 1e-4);
        }
    }

    #[test]
    fn perturbed_copies_match_back_mutually() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let dim = 256;
        let a = unit_rows(&mut rng, 300, dim);
        // b = a permuted (reverse) plus small noise.
        let mut b = Vec::with_capacity(a.len());
        for r in a.chunks(dim).rev() {
            b.extend(r.iter().map(|x| x + 0.01 * (rng.random::<f32>() - 0.5)));
        }
        let m = match_float(&a, &b, dim, &MatchOptions::default()).unwrap();
        assert_eq!(m.len(), 300);
        assert!(m
            .iter()
            .all(|x| x.train == 299 - x.query && x.distance < 0.2));
        // A ratio of 0 rejects everything; a threshold below the noise rejects everything.
        let none = MatchOptions {
            ratio: Some(0.0),
            ..MatchOptions::default()
        };
        assert!(match_float(&a, &b, dim, &none).unwrap().is_empty());
        let tight = MatchOptions {
            max_distance: Some(1e-4),
            ..MatchOptions::default()
        };
        assert!(match_float(&a, &b, dim, &tight).unwrap().is_empty());
    }

    #[test]
    fn mutual_check_removes_many_to_one() {
        // Two queries both nearest to train 0; only the closer survives the mutual check.
        let a = vec![1.0, 0.0, 0.9, 0.1];
        let b = vec![1.0, 0.0, -1.0, 0.0];
        let opts = MatchOptions {
            mutual: true,
            ratio: None,
            max_distance: None,
        };
        let m = match_float(&a, &b, 2, &opts).unwrap();
        assert_eq!(m.len(), 1);
        assert_eq!((m[0].query, m[0].train), (0, 0));
    }

    #[test]
    fn hamming_matching() {
        assert_eq!(hamming(&[0xFF; 32], &[0x00; 32]), 256);
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let a: Vec<u8> = (0..32 * 50).map(|_| rng.random()).collect();
        let mut b = a.clone();
        for r in b.chunks_mut(32) {
            r[0] ^= 0b101; // flip 2 bits
        }
        let opts = MatchOptions {
            max_distance: Some(ORB_HAMMING_LOW),
            ..MatchOptions::default()
        };
        let m = match_binary(&a, &b, 32, &opts).unwrap();
        assert_eq!(m.len(), 50);
        assert!(m.iter().all(|x| x.query == x.train && x.distance == 2.0));
        let fa = Descriptors::Float {
            dim: 2,
            data: vec![0.0; 2],
        };
        let bb = Descriptors::Binary { bytes: 32, data: b };
        assert!(match_descriptors(&fa, &bb, &opts).is_err());
    }

    #[test]
    fn guided_matching_respects_radius_and_class() {
        let kp = |x: f32, y: f32, class: Option<u16>| Keypoint {
            x,
            y,
            score: 1.0,
            octave: 0,
            class,
        };
        let keypoints = vec![
            kp(10.0, 10.0, Some(1)),
            kp(50.0, 10.0, Some(2)),
            kp(13.0, 14.0, Some(2)),
        ];
        let descriptors = Descriptors::Float {
            dim: 2,
            data: vec![1.0, 0.0, 1.0, 0.0, 0.8, 0.6],
        };
        let grid = KeypointGrid::new(&keypoints, 64, 32, 8.0).unwrap();
        assert_eq!(grid.within(&keypoints, 11.0, 11.0, 5.0).len(), 2);
        let q = [1.0f32, 0.0];
        let mk = |x: f32, radius: f32, class: Option<u16>| GuidedQuery {
            x,
            y: 10.0,
            radius,
            descriptor: DescriptorRef::Float(&q),
            octaves: None,
            class,
        };
        let m = match_guided(
            &[
                mk(11.0, 6.0, None),
                mk(11.0, 6.0, Some(2)),
                mk(30.0, 3.0, None),
            ],
            &keypoints,
            &descriptors,
            &grid,
            0.7,
            None,
        )
        .unwrap();
        assert_eq!(m[0].map(|x| x.train), Some(0));
        assert_eq!(m[1].map(|x| x.train), Some(2));
        assert!(m[2].is_none());
    }
}
