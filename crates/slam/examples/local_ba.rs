//! Times one local bundle adjustment of the size ORB-SLAM2 runs after each keyframe
//! (10 keyframes, 3000 points, ~3.5 observations per point) on a seeded synthetic problem.
//!
//! `cargo run -p ssp-slam --release --example local_ba [POSES POINTS MAX_TRACK]`
//!
//! With arguments it times a problem of that size instead, e.g. `50 10000 9` for the local BA
//! of a learned-feature stereo map on the `kitti00` render (50 free keyframes, 10 000 points,
//! ~4.5 observations per point: the sizes `ssp run -vv` logs as "local BA").

use ssp_slam::optim::{bundle_adjust, BaOptions};
use ssp_slam::testing::synthetic::{synthetic_problem, LOCAL_BA_MAX_TRACK};

const RUNS: usize = 20;

fn main() -> Result<(), ssp_slam::SlamError> {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| {
            a.parse()
                .expect("arguments: POSES POINTS MAX_TRACK (integers)")
        })
        .collect();
    let (poses, points, track) = match args[..] {
        [p, n, t] => (p, n, t),
        _ => (10, 3000, LOCAL_BA_MAX_TRACK),
    };
    let (truth, problem) = synthetic_problem(5, poses, points, 1.0, track);
    let mut times = Vec::with_capacity(RUNS);
    let mut last = None;
    for _ in 0..RUNS {
        let mut p = problem.clone();
        let t0 = std::time::Instant::now();
        let report = bundle_adjust(&mut p, &BaOptions::default())?;
        times.push(t0.elapsed().as_secs_f64() * 1e3);
        last = Some((report, p));
    }
    times.sort_by(f64::total_cmp);
    println!(
        "local BA: {} poses (1 fixed), {} points, {} observations, {} LM iterations, {} rayon threads",
        problem.poses.len(),
        problem.points.len(),
        problem.observations.len(),
        BaOptions::default().max_iterations,
        rayon::current_num_threads()
    );
    println!(
        "ms per local BA over {RUNS} runs: median {:.2}, min {:.2}, max {:.2}",
        times[RUNS / 2],
        times[0],
        times[RUNS - 1]
    );
    if let Some((report, p)) = last {
        let max_t = p
            .poses
            .iter()
            .zip(&truth.poses)
            .map(|(a, b)| (a.translation - b.translation).norm())
            .fold(0.0, f64::max);
        println!(
            "cost {:.1} -> {:.1}; max pose translation error vs ground truth {:.4} m",
            report.initial_cost, report.final_cost, max_t
        );
    }
    Ok(())
}
