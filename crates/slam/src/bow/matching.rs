//! Descriptor matching accelerated by the direct index (ORB-SLAM2's `ORBmatcher::SearchByBoW`,
//! used by relocalisation and loop closing).
//!
//! Only features that fall under the same vocabulary node (at the direct-index depth) are
//! compared. For each feature `i` of image A, the best and second-best distances `d₁ ≤ d₂` to
//! the features of image B under the same node are found; the match `i → j` is kept when
//! `d₁ ≤ max_distance` and `d₁ < ratio · d₂` (Lowe's ratio test; ORB-SLAM2 uses 0.75 for
//! relocalisation and loop closing, and `TH_LOW = 50` bits for ORB). A feature of B matched by
//! several features of A keeps only the closest (one-to-one result). Distances: Hamming for
//! binary descriptors, Euclidean for float descriptors.

use super::{DescriptorRows, FeatureVector};
use crate::{Result, SlamError};

/// ORB-SLAM2's `TH_LOW` for ORB (bits).
pub const ORB_TH_LOW: f32 = 50.0;
/// ORB-SLAM2's ratio for `SearchByBoW` in relocalisation and loop closing.
pub const BOW_MATCH_RATIO: f32 = 0.75;

/// One match between image A (`a`) and image B (`b`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BowMatch {
    /// Feature index in A.
    pub a: usize,
    /// Feature index in B.
    pub b: usize,
    /// Descriptor distance.
    pub distance: f32,
}

fn row_distance(rows: &DescriptorRows, i: usize, other: &DescriptorRows, j: usize) -> Option<f32> {
    match (rows, other) {
        (DescriptorRows::Float { dim, data }, DescriptorRows::Float { dim: d2, data: o })
            if dim == d2 =>
        {
            let a = data.get(i * dim..(i + 1) * dim)?;
            let b = o.get(j * dim..(j + 1) * dim)?;
            Some(ssp_features::types::distance::l2_squared(a, b).sqrt())
        }
        (DescriptorRows::Binary { bytes, data }, DescriptorRows::Binary { bytes: b2, data: o })
            if bytes == b2 =>
        {
            let a = data.get(i * bytes..(i + 1) * bytes)?;
            let b = o.get(j * bytes..(j + 1) * bytes)?;
            Some(ssp_features::types::distance::hamming(a, b) as f32)
        }
        _ => None,
    }
}

/// Matches the features of A and B that share a direct-index node.
pub fn search_by_bow(
    fv_a: &FeatureVector,
    rows_a: &DescriptorRows,
    fv_b: &FeatureVector,
    rows_b: &DescriptorRows,
    max_distance: f32,
    ratio: f32,
) -> Result<Vec<BowMatch>> {
    if rows_a.kind() != rows_b.kind() || rows_a.dim() != rows_b.dim() {
        return Err(SlamError::BadInput(format!(
            "search_by_bow: {:?} descriptors of length {} vs {:?} of length {}",
            rows_a.kind(),
            rows_a.dim(),
            rows_b.kind(),
            rows_b.dim()
        )));
    }
    // best[b] = the closest match of A for feature b of B.
    let mut best: std::collections::BTreeMap<usize, BowMatch> = std::collections::BTreeMap::new();
    for (node, feats_a) in fv_a.iter() {
        let feats_b = fv_b.get(node);
        if feats_b.is_empty() {
            continue;
        }
        for &i in feats_a {
            let mut d1 = (usize::MAX, f32::INFINITY);
            let mut d2 = f32::INFINITY;
            for &j in feats_b {
                let Some(d) = row_distance(rows_a, i, rows_b, j) else {
                    return Err(SlamError::BadInput(format!(
                        "search_by_bow: feature index {i} or {j} outside the descriptor rows"
                    )));
                };
                if d < d1.1 {
                    d2 = d1.1;
                    d1 = (j, d);
                } else if d < d2 {
                    d2 = d;
                }
            }
            if d1.0 != usize::MAX && d1.1 <= max_distance && d1.1 < ratio * d2 {
                let m = BowMatch {
                    a: i,
                    b: d1.0,
                    distance: d1.1,
                };
                match best.get(&d1.0) {
                    Some(prev) if prev.distance <= m.distance => {}
                    _ => {
                        best.insert(d1.0, m);
                    }
                }
            }
        }
    }
    let mut out: Vec<BowMatch> = best.into_values().collect();
    out.sort_by_key(|m| m.a);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::super::{Vocabulary, VocabularyParams};
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn matches_perturbed_copies_one_to_one() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let a: Vec<u8> = (0..32 * 300).map(|_| rng.random()).collect();
        // B = A shuffled by a known permutation, each descriptor with 5 bits flipped.
        let perm: Vec<usize> = (0..300).map(|i| (i * 7 + 3) % 300).collect();
        let mut b = vec![0u8; a.len()];
        for (i, &p) in perm.iter().enumerate() {
            b[p * 32..(p + 1) * 32].copy_from_slice(&a[i * 32..(i + 1) * 32]);
            for _ in 0..5 {
                let k = rng.random_range(0..32);
                b[p * 32 + k] ^= 1 << rng.random_range(0..8);
            }
        }
        let ra = DescriptorRows::binary(32, &a).unwrap();
        let rb = DescriptorRows::binary(32, &b).unwrap();
        let voc = Vocabulary::build(
            &[ra, rb],
            "orb",
            &VocabularyParams {
                k: 4,
                levels: 3,
                ..Default::default()
            },
            &|_, _| {},
        )
        .unwrap();
        let (_, fa) = voc.transform(&ra, 1).unwrap();
        let (_, fb) = voc.transform(&rb, 1).unwrap();
        let m = search_by_bow(&fa, &ra, &fb, &rb, ORB_TH_LOW, BOW_MATCH_RATIO).unwrap();
        // Random 256-bit strings are ~128 bits apart, copies ≤ 5: every match is right, and the
        // descriptors that descend to the same node (most of them) are found.
        assert!(m.iter().all(|x| perm[x.a] == x.b && x.distance <= 5.0));
        assert!(m.len() >= 200, "{} matches", m.len());
        let mut bs: Vec<usize> = m.iter().map(|x| x.b).collect();
        bs.sort_unstable();
        bs.dedup();
        assert_eq!(bs.len(), m.len());
        // A ratio of 0 rejects everything (d₁ < 0 · d₂ never holds).
        assert!(search_by_bow(&fa, &ra, &fb, &rb, ORB_TH_LOW, 0.0)
            .unwrap()
            .is_empty());
        // Mixed kinds are an error.
        let f = vec![0f32; 8];
        let rf = DescriptorRows::float(8, &f).unwrap();
        assert!(search_by_bow(&fa, &ra, &fb, &rf, 50.0, 0.75).is_err());
    }
}
