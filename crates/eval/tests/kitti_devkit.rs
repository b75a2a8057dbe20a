//! KITTI devkit metrics on evo's KITTI 00 files.
//!
//! Reference values: an independent numpy transcription of the devkit's
//! `evaluate_odometry.cpp` (step 10, lengths 100..800 m, `np.linalg.inv` as the devkit's
//! `Matrix::inv`, `acos(clamp(0.5 (tr R − 1)))`), run on the same files. The ORB-SLAM2 paper
//! (Mur-Artal & Tardós 2017, Table II, stereo KITTI 00) prints t_rel 0.70 %, r_rel 0.25 deg/100 m
//! for the trajectory that `KITTI_00_ORB.txt` is.

use ssp_datasets::trajectory::read_kitti_poses;
use ssp_eval::kitti::kitti_odometry;

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs()
}

#[test]
fn kitti00_orb_and_sptam() {
    let Some(d) = ssp_testdata::shared("evo") else {
        return;
    };
    let gt = read_kitti_poses(d.join("KITTI_00_gt.txt")).unwrap();
    let orb = kitti_odometry(&gt, &read_kitti_poses(d.join("KITTI_00_ORB.txt")).unwrap()).unwrap();
    assert_eq!(orb.segments, 3283);
    assert!(rel(orb.t_rel, 0.699728663858329) < 1e-6, "{orb:?}");
    assert!(rel(orb.r_rel, 0.2533302348329912) < 1e-6, "{orb:?}");
    // The ORB-SLAM2 paper's row, to its two printed decimals.
    assert_eq!(format!("{:.2} {:.2}", orb.t_rel, orb.r_rel), "0.70 0.25");
    let sptam = kitti_odometry(
        &gt,
        &read_kitti_poses(d.join("KITTI_00_SPTAM.txt")).unwrap(),
    )
    .unwrap();
    assert!(rel(sptam.t_rel, 1.486960657425263) < 1e-6, "{sptam:?}");
    assert!(rel(sptam.r_rel, 0.5577059247660183) < 1e-6, "{sptam:?}");
}
