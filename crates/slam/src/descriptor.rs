//! Keypoints, descriptors and the descriptor-distance abstraction.
//!
//! The SLAM core never looks inside a descriptor except through [`DescriptorDistance`]:
//! binary descriptors (ORB, 256 bits) use the Hamming distance `popcount(a ⊕ b)`, float
//! descriptors (SuperPoint, 256-D, L2-normalised) the Euclidean distance `‖a − b‖₂`.
//! A map point's representative descriptor is the *medoid* of its observations: the one whose
//! median distance to the others is smallest (ORB-SLAM2's `ComputeDistinctiveDescriptors`).
//!
//! `ssp-features` (issue 4) was not available when this module was written, so the trait and
//! the [`Descriptor`] enum live here; an adaptor from the features crate's types is a thin
//! conversion.

use serde::{Deserialize, Serialize};

/// A distance between two descriptors of the same kind (smaller = more similar).
pub trait DescriptorDistance {
    /// The distance; `f32::INFINITY` for descriptors that cannot be compared.
    fn distance(&self, other: &Self) -> f32;
}

/// A keypoint in the left image.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct KeyPoint {
    /// Column (pixels).
    pub x: f64,
    /// Row (pixels).
    pub y: f64,
    /// Pyramid level (0 for single-scale extractors such as SuperPoint).
    pub octave: u32,
    /// Detector response.
    pub score: f32,
}

/// What kind of descriptor an extractor produces (decides the matching thresholds).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum DescriptorKind {
    /// Bit strings compared by Hamming distance.
    Binary,
    /// Real vectors compared by Euclidean distance.
    Float,
}

/// One descriptor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Descriptor {
    /// Packed bits (ORB: 32 bytes).
    Binary(Vec<u8>),
    /// Real vector (SuperPoint: 256 floats, unit norm).
    Float(Vec<f32>),
}

impl Descriptor {
    /// The kind of this descriptor.
    pub fn kind(&self) -> DescriptorKind {
        match self {
            Descriptor::Binary(_) => DescriptorKind::Binary,
            Descriptor::Float(_) => DescriptorKind::Float,
        }
    }
}

impl DescriptorDistance for Descriptor {
    fn distance(&self, other: &Self) -> f32 {
        match (self, other) {
            (Descriptor::Binary(a), Descriptor::Binary(b)) if a.len() == b.len() => a
                .iter()
                .zip(b)
                .map(|(x, y)| (x ^ y).count_ones())
                .sum::<u32>() as f32,
            (Descriptor::Float(a), Descriptor::Float(b)) if a.len() == b.len() => a
                .iter()
                .zip(b)
                .map(|(x, y)| (x - y) * (x - y))
                .sum::<f32>()
                .sqrt(),
            _ => f32::INFINITY,
        }
    }
}

/// Index of the medoid of `descriptors`: the element with the smallest median distance to
/// all the others (ties: the first). `None` for an empty slice.
pub fn medoid<D: DescriptorDistance>(descriptors: &[&D]) -> Option<usize> {
    let n = descriptors.len();
    if n == 0 {
        return None;
    }
    let mut dist = vec![0.0_f32; n * n];
    for i in 0..n {
        for j in i + 1..n {
            let d = descriptors[i].distance(descriptors[j]);
            dist[i * n + j] = d;
            dist[j * n + i] = d;
        }
    }
    let mut best = (0, f32::INFINITY);
    for i in 0..n {
        let mut row = dist[i * n..(i + 1) * n].to_vec();
        row.sort_by(f32::total_cmp);
        // ORB-SLAM2 takes the element at 0.5·(N−1) of the sorted row.
        let median = row[(n - 1) / 2];
        if median < best.1 {
            best = (i, median);
        }
    }
    Some(best.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hamming_and_l2() {
        let a = Descriptor::Binary(vec![0b1010_1010, 0xff]);
        let b = Descriptor::Binary(vec![0b0000_1010, 0x0f]);
        assert_eq!(a.distance(&b), 6.0);
        let c = Descriptor::Float(vec![1.0, 0.0]);
        let d = Descriptor::Float(vec![0.0, 1.0]);
        assert!((c.distance(&d) - 2.0_f32.sqrt()).abs() < 1e-6);
        assert_eq!(a.distance(&c), f32::INFINITY);
    }

    #[test]
    fn medoid_is_the_central_descriptor() {
        let ds: Vec<Descriptor> = [0.0_f32, 0.9, 1.0, 1.1, 5.0]
            .iter()
            .map(|&x| Descriptor::Float(vec![x]))
            .collect();
        let refs: Vec<&Descriptor> = ds.iter().collect();
        assert_eq!(medoid(&refs), Some(2));
        assert_eq!(medoid::<Descriptor>(&[]), None);
    }
}
