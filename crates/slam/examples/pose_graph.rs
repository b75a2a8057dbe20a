//! Times the essential-graph optimisation of a loop closed at the end of a long drive: an SE(3)
//! pose graph of N keyframes on a circle, with the spanning tree, covisibility edges to the next
//! five keyframes (the essential graph of the full KITTI 00 path had 5 per keyframe), one loop
//! edge, and a systematic odometry bias, with the dense and the sparse solver.
//!
//! `cargo run -p ssp-slam --release --example pose_graph [N ...]` (default 779 1231 2156, the
//! sizes of the four loops of the full KITTI 00 path but the first; the dense solver only up to
//! 1500).

use ssp_geometry::{so3, Se3, Vec3};
use ssp_slam::optim::pose_graph::{
    optimize_pose_graph, sim3_of, PoseGraph, PoseGraphEdge, PoseGraphOptions,
};
use std::time::Instant;

fn graph(n: usize) -> PoseGraph {
    let radius = n as f64 * 1.6 / (2.0 * std::f64::consts::PI);
    let truth: Vec<Se3> = (0..n)
        .map(|k| {
            let a = 2.0 * std::f64::consts::PI * k as f64 / n as f64;
            Se3::new(
                so3::exp(&Vec3::new(0.0, -a, 0.0)),
                Vec3::new(radius * a.cos(), 0.0, radius * a.sin()),
            )
            .inverse()
        })
        .collect();
    // Odometry with a bias: each relative pose rotated by a little extra yaw.
    let bias = Se3::new(
        so3::exp(&Vec3::new(0.0, 2e-4, 0.0)),
        Vec3::new(0.002, 0.0, 0.0),
    );
    let mut drifted = vec![truth[0]];
    for k in 1..n {
        let rel = truth[k].compose(&truth[k - 1].inverse());
        let prev = drifted[k - 1];
        drifted.push(bias.compose(&rel).compose(&prev));
    }
    let measure = |i: usize, j: usize, p: &[Se3]| PoseGraphEdge {
        i,
        j,
        S_ij: sim3_of(&p[i].compose(&p[j].inverse())),
        weight: 1.0,
    };
    let mut edges = Vec::new();
    for i in 0..n {
        for d in 1..=5 {
            if i + d < n {
                edges.push(measure(i + d, i, &drifted));
            }
        }
    }
    edges.push(measure(n - 1, 0, &truth));
    let mut fixed = vec![false; n];
    fixed[0] = true;
    PoseGraph {
        poses: drifted.iter().map(sim3_of).collect(),
        fixed,
        edges,
        fix_scale: true,
        translation_unit: 1.0,
    }
}

fn main() -> Result<(), ssp_slam::SlamError> {
    let sizes: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse().expect("arguments: vertex counts"))
        .collect();
    let sizes = if sizes.is_empty() {
        vec![779, 1231, 2156]
    } else {
        sizes
    };
    for n in sizes {
        let g = graph(n);
        for (name, max_dense) in [("dense", usize::MAX), ("sparse", 0)] {
            if name == "dense" && n > 1500 {
                continue;
            }
            let mut g = g.clone();
            let options = PoseGraphOptions {
                max_dense_vertices: max_dense,
                ..PoseGraphOptions::default()
            };
            let t = Instant::now();
            let r = optimize_pose_graph(&mut g, &options)?;
            println!(
                "{n} vertices, {} edges, {name}: {:.0} ms, {} iterations, cost {:.3e} -> {:.3e}",
                g.edges.len(),
                t.elapsed().as_secs_f64() * 1e3,
                r.iterations,
                r.initial_cost,
                r.final_cost
            );
        }
    }
    Ok(())
}
