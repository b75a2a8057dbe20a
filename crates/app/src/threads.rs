//! The thread pools of a run, sized so that the pipeline's stages do not oversubscribe the CPU.
//!
//! A run has two busy stages at once: the feed thread runs the network on frame t+1 (libtorch's
//! OpenMP pool) while the SLAM threads track and map frame t (their parallel loops — stereo rows,
//! bundle adjustment, faer's Cholesky — share rayon's global pool). With both pools as wide as
//! the machine, `2 · cores` threads compete for `cores` cores, and each pool's threads spin or
//! yield while waiting for the others. Measured on the 2-core machine of docs/RESULTS.md
//! (150 frames of the `kitti00` render at 1241x376, shipped `ssp` model, bf16): rayon on 2 threads
//! gave 3.58 frames/s threaded and 3.42 deterministic, rayon on 1 thread 4.14 and 4.55 (local BA
//! 320 → 209 ms per keyframe threaded); libtorch on 1 thread instead was slower (3.76
//! deterministic). So libtorch keeps every core and rayon gets half of them.
//!
//! `RAYON_NUM_THREADS`, when set, wins (rayon reads it itself). The setting is process-wide and
//! can be made once: when rayon's pool already exists, [`configure_thread_pools`] reports the
//! size it has.

use serde::Serialize;

/// The pool sizes a run uses (`stats.json` `threads`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ThreadPlan {
    /// Cores the process may use (`std::thread::available_parallelism`).
    pub cores: usize,
    /// libtorch's intra-op (OpenMP) threads, for the network.
    pub torch: usize,
    /// rayon's global pool, for the SLAM threads' parallel loops.
    pub rayon: usize,
    /// How the rayon size was chosen.
    pub rayon_source: &'static str,
}

/// rayon's share of `cores` while the network runs beside it: half, at least one.
pub fn rayon_threads_for(cores: usize) -> usize {
    (cores / 2).max(1)
}

/// Sizes rayon's global pool for a run (once per process) and reports both pools.
pub fn configure_thread_pools() -> ThreadPlan {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let torch = usize::try_from(tch::get_num_threads()).unwrap_or(1).max(1);
    let from_env = std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.trim().parse::<usize>().ok())
        .is_some_and(|n| n > 0);
    let rayon_source = if from_env {
        // rayon sizes its pool from the variable on first use.
        "RAYON_NUM_THREADS"
    } else {
        match rayon::ThreadPoolBuilder::new()
            .num_threads(rayon_threads_for(cores))
            .build_global()
        {
            Ok(()) => "half the cores (the network runs beside it)",
            Err(_) => "already set in this process",
        }
    };
    ThreadPlan {
        cores,
        torch,
        rayon: rayon::current_num_threads(),
        rayon_source,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rayon_gets_half_the_cores_and_at_least_one() {
        assert_eq!(rayon_threads_for(1), 1);
        assert_eq!(rayon_threads_for(2), 1);
        assert_eq!(rayon_threads_for(3), 1);
        assert_eq!(rayon_threads_for(16), 8);
    }

    #[test]
    fn the_plan_reports_the_pools_in_use() {
        let plan = configure_thread_pools();
        assert_eq!(plan.rayon, rayon::current_num_threads());
        assert!(plan.torch >= 1 && plan.cores >= 1);
        // A second call cannot resize the pool and says so.
        let again = configure_thread_pools();
        assert_eq!(again.rayon, plan.rayon);
        if std::env::var_os("RAYON_NUM_THREADS").is_none() {
            assert_eq!(again.rayon_source, "already set in this process");
        }
    }
}
