//! The descriptor-distance abstraction and the medoid descriptor.
//!
//! The SLAM core never looks inside a descriptor except through
//! [`ssp_features::DescriptorDistance`] (re-exported here): binary descriptors (ORB, 256 bits)
//! use the Hamming distance `popcount(a ⊕ b)`, float descriptors (SuperPoint, 256-D,
//! L2-normalised) the Euclidean distance `‖a − b‖₂`.
//! A map point's representative descriptor is the *medoid* of its observations: the one whose
//! median distance to the others is smallest (ORB-SLAM2's `ComputeDistinctiveDescriptors`, which
//! takes the element at `⌊(N−1)/2⌋` of each sorted distance row, the zero self-distance
//! included).

pub use ssp_features::{
    Descriptor, DescriptorDistance, DescriptorKind, DescriptorRef, Descriptors, Keypoint,
};

/// Distance of two descriptors, `f32::INFINITY` when they cannot be compared.
pub fn distance<D: DescriptorDistance>(a: &D, b: &D) -> f32 {
    a.distance_to(b).unwrap_or(f32::INFINITY)
}

/// Index of the medoid of `descriptors`: the element with the smallest median distance to
/// all the others (ties: the first). `None` for an empty slice.
pub fn medoid<D: DescriptorDistance>(descriptors: &[D]) -> Option<usize> {
    let n = descriptors.len();
    if n == 0 {
        return None;
    }
    let mut dist = vec![0.0_f32; n * n];
    for i in 0..n {
        for j in i + 1..n {
            let d = distance(&descriptors[i], &descriptors[j]);
            dist[i * n + j] = d;
            dist[j * n + i] = d;
        }
    }
    let mut best = (0, f32::INFINITY);
    let mut row = vec![0.0_f32; n];
    for i in 0..n {
        row.copy_from_slice(&dist[i * n..(i + 1) * n]);
        row.sort_by(f32::total_cmp);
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
    fn hamming_and_l2_through_the_trait() {
        let a = Descriptor::Binary(vec![0b1010_1010, 0xff]);
        let b = Descriptor::Binary(vec![0b0000_1010, 0x0f]);
        assert_eq!(distance(&a, &b), 6.0);
        let c = Descriptor::Float(vec![1.0, 0.0]);
        let d = Descriptor::Float(vec![0.0, 1.0]);
        assert!((distance(&c, &d) - 2.0_f32.sqrt()).abs() < 1e-6);
        assert_eq!(distance(&a, &c), f32::INFINITY);
    }

    #[test]
    fn medoid_is_the_central_descriptor() {
        let ds: Vec<Descriptor> = [0.0_f32, 0.9, 1.0, 1.1, 5.0]
            .iter()
            .map(|&x| Descriptor::Float(vec![x]))
            .collect();
        assert_eq!(medoid(&ds), Some(2));
        assert_eq!(medoid::<Descriptor>(&[]), None);
    }
}
