//! Shared fixture of the feature-level SLAM tests (not an extractor): seeded 3-D points, each
//! with a unique random 32-D unit descriptor, and the helpers that turn projected points into
//! [`Features`]. Each test projects the points along its own trajectory and adds its own noise.
#![allow(dead_code, non_snake_case)]

use nalgebra::Vector6;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use ssp_features::{Descriptors, Features, Keypoint};
use ssp_geometry::{Se3, Vec3};

/// Descriptor length.
pub const DIM: usize = 32;

/// The points and their descriptors.
pub struct World {
    pub points: Vec<Vec3>,
    pub descriptors: Vec<[f32; DIM]>,
}

/// A random unit descriptor (components uniform in [−1, 1), then normalised).
pub fn unit(rng: &mut ChaCha8Rng) -> [f32; DIM] {
    let mut d = [0.0_f32; DIM];
    for v in d.iter_mut() {
        *v = rng.random_range(-1.0..1.0);
    }
    let n = d.iter().map(|v| v * v).sum::<f32>().sqrt();
    d.iter_mut().for_each(|v| *v /= n);
    d
}

/// `n` points drawn by `point` from a generator seeded with `seed`, then one unit descriptor
/// per point from the same generator.
pub fn world_of(seed: u64, n: usize, mut point: impl FnMut(&mut ChaCha8Rng) -> Vec3) -> World {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let points = (0..n).map(|_| point(&mut rng)).collect();
    let descriptors = (0..n).map(|_| unit(&mut rng)).collect();
    World {
        points,
        descriptors,
    }
}

/// `n` points uniform in the box x ∈ [−30, 30), y ∈ [−5, 2), z ∈ [−5, 170) m.
pub fn box_world(seed: u64, n: usize) -> World {
    world_of(seed, n, |rng| {
        Vec3::new(
            rng.random_range(-30.0..30.0),
            rng.random_range(-5.0..2.0),
            rng.random_range(-5.0..170.0),
        )
    })
}

/// Camera → world pose at frame `t` of the weaving drive: 1 m per frame forward, yaw
/// 0.15 sin(t/15) rad, lateral offset 4 cos(t/15) − 4 m.
pub fn weave_pose(t: usize) -> Se3 {
    let t = t as f64;
    let yaw = 0.15 * (t / 15.0).sin();
    let r = Se3::exp(&Vector6::new(0.0, 0.0, 0.0, 0.0, yaw, 0.0));
    Se3::new(r.rotation, Vec3::new(4.0 * (t / 15.0).cos() - 4.0, 0.0, t))
}

/// A keypoint at `(x, y)` of score 1 on octave 0.
pub fn keypoint(x: f32, y: f32) -> Keypoint {
    Keypoint {
        x,
        y,
        score: 1.0,
        octave: 0,
        class: None,
    }
}

/// The features of a `width` × `height` image with float descriptors of length [`DIM`].
pub fn float_features(
    width: usize,
    height: usize,
    keypoints: Vec<Keypoint>,
    data: Vec<f32>,
) -> Features {
    Features {
        width,
        height,
        keypoints,
        descriptors: Descriptors::Float { dim: DIM, data },
        labels: None,
    }
}
