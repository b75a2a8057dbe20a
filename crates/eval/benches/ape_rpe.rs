//! Benchmark: APE (Sim3 alignment, trans) + RPE (δ = 1 frame, trans) on evo's 4541-pose
//! KITTI 00 ORB-SLAM trajectory. Run: `cargo bench -p ssp-eval --bench ape_rpe`.
use criterion::{criterion_group, criterion_main, Criterion};
use ssp_datasets::trajectory::read_kitti_poses;
use ssp_eval::{ape, rpe, AlignmentKind, Relation, RpeOptions};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let root = ssp_testdata::data_dir().join("evo");
    if !root.exists() {
        eprintln!("skipping benchmark: {} missing", root.display());
        return;
    }
    let gt = read_kitti_poses(root.join("KITTI_00_gt.txt")).expect("ground truth");
    let est = read_kitti_poses(root.join("KITTI_00_ORB.txt")).expect("estimate");
    c.bench_function("ape_sim3+rpe_kitti00_4541", |b| {
        b.iter(|| {
            let a = ape(
                black_box(&gt),
                black_box(&est),
                AlignmentKind::Sim3,
                Relation::Trans,
            )
            .expect("ape");
            let r = rpe(black_box(&gt), black_box(&est), &RpeOptions::default()).expect("rpe");
            black_box((a.stats.rmse, r.stats.rmse))
        })
    });
    c.bench_function("rpe_angle_deg_kitti00_4541", |b| {
        let opts = RpeOptions {
            relation: Relation::AngleDeg,
            ..RpeOptions::default()
        };
        b.iter(|| {
            black_box(
                rpe(black_box(&gt), black_box(&est), &opts)
                    .expect("rpe")
                    .stats
                    .rmse,
            )
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
