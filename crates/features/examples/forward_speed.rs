//! Quick network/post-processing timing of sp-v1 on the shared 640x480 photo, per precision:
//! `cargo run -p ssp-features --example forward_speed -- [threads] [iters]`.
//! (The full benchmark is `ssp bench extract`.)

use std::time::Instant;

use ssp_features::superpoint::{Backend, Precision, SuperPointExtractor, SuperPointOptions};
use ssp_features::weights::shared_superpoint_gguf;
use ssp_features::GrayImage;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let threads: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(2);
    let iters: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(5);
    let gguf = shared_superpoint_gguf();
    let img = GrayImage::load(&gguf.with_file_name("dog_color.jpg"))?;
    for (backend, precision) in [
        (Backend::Eager, Precision::F32),
        (Backend::OneDnn, Precision::F32),
        (Backend::Eager, Precision::Bf16),
        (Backend::OneDnn, Precision::Bf16),
    ] {
        let opts = SuperPointOptions {
            precision,
            backend,
            threads: Some(threads),
            ..SuperPointOptions::default()
        };
        let ex = SuperPointExtractor::from_file(&gguf, None, opts)?;
        let raw = ex.forward_raw(&img)?;
        let mut net = Vec::new();
        let mut post = Vec::new();
        let mut n = 0;
        for _ in 0..iters {
            let raw = ex.forward_raw(&img)?;
            net.push(raw.network_seconds * 1e3);
            let t = Instant::now();
            n = ex.finish(raw, img.width(), img.height())?.len();
            post.push(t.elapsed().as_secs_f64() * 1e3);
        }
        drop(raw);
        net.sort_by(f64::total_cmp);
        post.sort_by(f64::total_cmp);
        println!(
            "{backend:?} {precision:?}: network {:.1} ms, post {:.2} ms, {n} keypoints",
            net[iters / 2],
            post[iters / 2]
        );
    }
    Ok(())
}
