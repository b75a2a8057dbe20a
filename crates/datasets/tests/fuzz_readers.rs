//! Fuzzing the readers of outside data in `ssp-datasets` (issue #22, item 1): KITTI
//! `calib.txt`, KITTI poses, `times.txt`, TUM and EuRoC trajectories (and the format
//! detection), ORB-SLAM2 settings YAML and HPatches homography files. Each harness mutates a
//! real file (from `../shared/data`, or one written by the project's own writer) with the
//! seeded edits of [`ssp_testdata::fuzz`] and calls the reader on the result: `Ok` or an `Err`,
//! never a panic. The other crates' readers (maps, vocabularies, weights, scales, configs,
//! recipes, images) are fuzzed in `tests/fuzz_files.rs`.

use ssp_datasets::kitti::{read_calib, write_calib};
use ssp_datasets::settings::read_orbslam_settings;
use ssp_datasets::trajectory::{
    detect_format, read_euroc, read_kitti_poses, read_times, read_trajectory, read_tum,
};
use ssp_geometry::{PinholeCamera, StereoRig};
use ssp_testdata::fuzz::{fuzz, shared_head};

#[test]
fn kitti_poses_and_times() {
    if let Some(poses) = shared_head("kitti/poses/00.txt", 40) {
        fuzz("00.txt", &poses, &|p| {
            let _ = read_kitti_poses(p);
            let _ = detect_format(p);
            let _ = read_trajectory(p, None);
        });
    }
    if let Some(times) = shared_head("kitti/poses/00_times.txt", 40) {
        fuzz("times.txt", &times, &|p| {
            let _ = read_times(p);
        });
    }
}

#[test]
fn tum_and_euroc_trajectories() {
    if let Some(tum) = shared_head("evo/fr2_desk_ORB.txt", 40) {
        fuzz("traj.tum", &tum, &|p| {
            let _ = read_tum(p);
            let _ = read_trajectory(p, None);
        });
    }
    if let Some(euroc) = shared_head("evo/V102_groundtruth.csv", 40) {
        fuzz("data.csv", &euroc, &|p| {
            let _ = read_euroc(p);
            let _ = read_trajectory(p, None);
        });
    }
}

#[test]
fn kitti_calib() {
    // A calib.txt as the project writes it (KITTI's layout: P0..P3, Tr).
    let dir = tempfile::tempdir().unwrap();
    let calib = dir.path().join("calib.txt");
    let cam = PinholeCamera::new(718.856, 718.856, 607.1928, 185.2157, 1241, 376).unwrap();
    write_calib(&calib, &StereoRig::new(cam, 0.537).unwrap()).unwrap();
    let bytes = std::fs::read(&calib).unwrap();
    fuzz("calib.txt", &bytes, &|p| {
        let _ = read_calib(p);
    });
}

#[test]
fn orbslam_settings_yaml() {
    let Some(p) = ssp_testdata::shared("kitti/settings/KITTI00-02.yaml") else {
        return;
    };
    let bytes = std::fs::read(p).unwrap();
    fuzz("KITTI00-02.yaml", &bytes, &|p| {
        let _ = read_orbslam_settings(p);
    });
}

#[test]
fn hpatches_homography() {
    let Some(p) = ssp_testdata::shared("hpatches/v_churchill/H_1_2") else {
        return;
    };
    let bytes = std::fs::read(p).unwrap();
    fuzz("H_1_2", &bytes, &|p| {
        let _ = ssp_datasets::hpatches::read_homography(p);
    });
}
