//! Quick network/post-processing timing of sp-v1 on the shared 640x480 photo, per executor and
//! precision: `cargo run -p ssp-features --example forward_speed -- [threads] [iters] [filter]`
//! (`filter`: only cases whose `Backend Precision` label contains it). Prints the median and the
//! minimum wall time and the median CPU time of the process per forward pass (CPU time is less
//! sensitive to other processes on a shared machine). The full benchmark is `ssp bench extract`.

use std::time::Instant;

use ssp_features::nn::superpoint::{Backend, Precision, SuperPointExtractor, SuperPointOptions};
use ssp_features::weights::shared_superpoint_gguf;
use ssp_features::{GrayImage, PostConfig};

/// Keypoint budget of the post-processing timing (the figure).
const POST_TOP_K: usize = 1000;
/// Post-processing repetitions per network pass.
const POST_REPEATS: usize = 10;

/// CPU seconds used by this process so far (user + system), from `/proc/self/stat`.
fn cpu_seconds() -> f64 {
    /// Linux clock ticks per second (`sysconf(_SC_CLK_TCK)` on x86-64 Linux).
    const TICKS: f64 = 100.0;
    let stat = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let fields: Vec<&str> = stat
        .rsplit_once(')')
        .map(|(_, r)| r.split_whitespace().collect())
        .unwrap_or_default();
    let get = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<f64>().ok())
            .unwrap_or(0.0)
    };
    // Fields after the command name: utime is the 12th, stime the 13th (0-based 11, 12).
    (get(11) + get(12)) / TICKS
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let threads: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(2);
    let iters: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(5).max(1);
    let filter = args.get(3).cloned().unwrap_or_default();
    let gguf = shared_superpoint_gguf();
    let dog = GrayImage::load(&gguf.with_file_name("dog_color.jpg"))?;
    let kitti = ssp_testdata::data_dir().join("stereo/slambook2_kitti_like/left.png");
    let kitti = GrayImage::load(&kitti)?;
    for (backend, precision) in [
        (Backend::Eager, Precision::F32),
        (Backend::OneDnn, Precision::F32),
        (Backend::ChannelsLast, Precision::F32),
        (Backend::Eager, Precision::Bf16),
        (Backend::OneDnn, Precision::Bf16),
        (Backend::ChannelsLast, Precision::Bf16),
    ] {
        let label = format!("{backend:?} {precision:?}");
        if !label.contains(&filter) {
            continue;
        }
        let opts = SuperPointOptions {
            precision,
            backend,
            threads: Some(threads),
            ..SuperPointOptions::default()
        };
        let ex = SuperPointExtractor::from_file(&gguf, None, opts)?;
        let mut ex1k = SuperPointExtractor::from_file(&gguf, None, opts)?;
        ex1k.set_post(PostConfig {
            top_k: Some(POST_TOP_K),
            ..opts.post
        })?;
        for img in [&dog, &kitti] {
            let raw = ex.forward_raw(img)?;
            let mut net = Vec::new();
            let mut cpu = Vec::new();
            let mut post = Vec::new();
            let mut post1k = Vec::new();
            let mut n = 0;
            let mut n1k = 0;
            for _ in 0..iters {
                let c0 = cpu_seconds();
                let raw = ex.forward_raw(img)?;
                cpu.push((cpu_seconds() - c0) * 1e3);
                net.push(raw.network_seconds * 1e3);
                let t = Instant::now();
                n = ex.finish(raw.clone(), img.width(), img.height())?.len();
                post.push(t.elapsed().as_secs_f64() * 1e3);
                for _ in 0..POST_REPEATS {
                    let r = raw.clone();
                    let t = Instant::now();
                    n1k = ex1k.finish(r, img.width(), img.height())?.len();
                    post1k.push(t.elapsed().as_secs_f64() * 1e3);
                }
            }
            drop(raw);
            for v in [&mut net, &mut cpu, &mut post, &mut post1k] {
                v.sort_by(f64::total_cmp);
            }
            println!(
            "{label} {}x{}: network median {:.1} ms, min {:.1} ms, cpu {:.0} ms; post {:.2} ms (min {:.2}), {n} keypoints; top-{POST_TOP_K} post median {:.2} ms, max {:.2}, {n1k} keypoints",
            img.width(),
            img.height(),
            net[iters / 2],
            net[0],
            cpu[iters / 2],
            post[iters / 2],
            post[0],
            post1k[post1k.len() / 2],
            post1k[post1k.len() - 1],
        );
        }
    }
    Ok(())
}
