//! Unit tests of [`super`].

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
