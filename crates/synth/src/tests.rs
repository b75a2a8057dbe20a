//! End-to-end tests of the synthetic sequence generator: they write sequences into temp folders
//! and check the written files only (calib, poses, depth, images), as any KITTI reader would.

use super::*;
use ssp_geometry::Vec2;

/// The shared data folder (whether or not it exists).
fn shared() -> PathBuf {
    ssp_testdata::data_dir()
}

/// Photos when the shared folder is there (it is in CI), else procedural textures.
fn textures() -> TextureSource {
    let dir = shared().join("photos");
    if dir.is_dir() {
        TextureSource::Photos(dir)
    } else {
        eprintln!(
            "shared photos missing at {}: using procedural textures",
            dir.display()
        );
        TextureSource::Procedural
    }
}

fn tiny(out: &Path, frames: usize) -> SynthOptions {
    let mut o = SynthOptions::new(
        PathSource::Preset(Preset::Tiny),
        out.to_path_buf(),
        3,
        textures(),
    );
    o.frames = Some(frames);
    o.seed = 7;
    o
}

fn always(_: usize, _: usize) -> bool {
    true
}

struct Written {
    seq: PathBuf,
    P0: [f64; 12],
    P1: [f64; 12],
    poses: Vec<Se3>,
}

fn read_written(root: &Path, seq: u32) -> Written {
    let seq_dir = root.join("sequences").join(format!("{seq:02}"));
    let calib = std::fs::read_to_string(seq_dir.join("calib.txt")).unwrap();
    let row = |name: &str| -> [f64; 12] {
        let line = calib.lines().find(|l| l.starts_with(name)).unwrap();
        let v: Vec<f64> = line[3..]
            .split_whitespace()
            .map(|t| t.parse().unwrap())
            .collect();
        v.try_into().unwrap()
    };
    let poses = path::read_kitti_poses(&root.join("poses").join(format!("{seq:02}.txt"))).unwrap();
    Written {
        seq: seq_dir,
        P0: row("P0:"),
        P1: row("P1:"),
        poses,
    }
}

fn depth_png(p: &Path) -> (u32, u32, Vec<f64>) {
    let img = image::open(p).unwrap();
    assert_eq!(img.color(), image::ColorType::L16, "{}", p.display());
    let img = img.to_luma16();
    let (w, h) = img.dimensions();
    (
        w,
        h,
        img.as_raw().iter().map(|&v| v as f64 / 1000.0).collect(),
    )
}

fn grey_png(p: &Path) -> Vec<f64> {
    let img = image::open(p).unwrap();
    assert_eq!(img.color(), image::ColorType::L8, "{}", p.display());
    img.to_luma8().as_raw().iter().map(|&v| v as f64).collect()
}

/// Bilinear sample; `None` outside or where a corner is 0 (no depth) in `valid`.
fn bilinear(img: &[f64], w: u32, h: u32, x: f64, y: f64, valid: Option<&[f64]>) -> Option<f64> {
    if x < 0.0 || y < 0.0 || x >= (w - 1) as f64 || y >= (h - 1) as f64 {
        return None;
    }
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (ax, ay) = (x - x0 as f64, y - y0 as f64);
    let w = w as usize;
    let idx = [
        y0 * w + x0,
        y0 * w + x0 + 1,
        (y0 + 1) * w + x0,
        (y0 + 1) * w + x0 + 1,
    ];
    if let Some(v) = valid {
        let d: Vec<f64> = idx.iter().map(|&i| v[i]).collect();
        let (lo, hi) = d
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(a, b), &z| (a.min(z), b.max(z)));
        if lo <= 0.0 || hi > lo * 1.02 {
            return None;
        }
    }
    let v = |i: usize| img[idx[i]];
    Some((v(0) * (1.0 - ax) + v(1) * ax) * (1.0 - ay) + (v(2) * (1.0 - ax) + v(3) * ax) * ay)
}

/// Whether the depth around a pixel is smooth (all 8 neighbours valid, within 1 %).
fn smooth_at(depth: &[f64], w: usize, x: usize, y: usize) -> bool {
    let z = depth[y * w + x];
    if z <= 0.0 {
        return false;
    }
    for dy in [-1i64, 0, 1] {
        for dx in [-1i64, 0, 1] {
            let v = depth[(y as i64 + dy) as usize * w + (x as i64 + dx) as usize];
            if v <= 0.0 || (v - z).abs() > 0.01 * z {
                return false;
            }
        }
    }
    true
}

#[test]
fn ground_truth_reprojects_sub_pixel_and_stereo_matches_disparity() {
    let dir = tempfile::tempdir().unwrap();
    let mut opt = tiny(dir.path(), 17);
    opt.noise_sigma = 0.0;
    let summary = generate(&opt, &always).unwrap();
    assert_eq!(summary.frames_written, 17);
    let wr = read_written(dir.path(), 3);
    assert_eq!(wr.poses.len(), 17);
    let (fx, cx, fy, cy) = (wr.P0[0], wr.P0[2], wr.P0[5], wr.P0[6]);
    assert!((fx - KITTI_FX / 2.0).abs() < 1e-9 && (cy - KITTI_CY / 2.0).abs() < 1e-9);
    // P1 holds −fx·b in its 4th element.
    let bf = -wr.P1[3];
    assert!(
        (bf / fx - KITTI_BASELINE_M).abs() < 1e-9,
        "baseline {}",
        bf / fx
    );
    let cam = PinholeCamera::new(fx, fy, cx, cy, 620, 188).unwrap();

    // 1. Temporal: points seen in frame 10 (depth map) land, in frame 16 (which has turned into
    //    the bend), where frame 16's depth map says they are.
    let (i, j) = (10usize, 16usize);
    let name = |k: usize| format!("{k:06}.png");
    let (w, h, depth_i) = depth_png(&wr.seq.join("depth_0").join(name(i)));
    let (_, _, depth_j) = depth_png(&wr.seq.join("depth_0").join(name(j)));
    let grey_i = grey_png(&wr.seq.join("image_0").join(name(i)));
    let grey_j = grey_png(&wr.seq.join("image_0").join(name(j)));
    let T_cj_ci = wr.poses[j].inverse().compose(&wr.poses[i]);
    let angle = T_cj_ci.rotation_angle().to_degrees();
    assert!(angle > 5.0, "the pair should include a turn, got {angle}°");
    let (mut checked, mut good, mut photo_err) = (0usize, 0usize, 0.0f64);
    let mut rel_errors = Vec::new();
    for y in (2..h as usize - 2).step_by(5) {
        for x in (2..w as usize - 2).step_by(5) {
            if !smooth_at(&depth_i, w as usize, x, y) {
                continue;
            }
            let z = depth_i[y * w as usize + x];
            let p_ci = cam.unproject(&Vec2::new(x as f64, y as f64), z);
            let p_cj = T_cj_ci.transform_point(&p_ci);
            let Some(uv) = cam.project(&p_cj) else {
                continue;
            };
            let Some(zj) = bilinear(&depth_j, w, h, uv.x, uv.y, Some(&depth_j)) else {
                continue;
            };
            checked += 1;
            let rel = (zj - p_cj.z).abs() / p_cj.z;
            // Millimetre quantisation plus 0.2 %: on the road at 10 m a 0.1 px shift is 0.17 %.
            if (zj - p_cj.z).abs() < 0.002 * p_cj.z + 0.002 {
                good += 1;
                rel_errors.push(rel);
                let gj = bilinear(&grey_j, w, h, uv.x, uv.y, None).unwrap();
                photo_err += (gj - grey_i[y * w as usize + x]).abs();
            }
        }
    }
    assert!(checked > 1000, "only {checked} points checked");
    let frac = good as f64 / checked as f64;
    assert!(
        frac > 0.9,
        "only {good}/{checked} points agree with the depth of frame {j}"
    );
    rel_errors.sort_by(f64::total_cmp);
    let median = rel_errors[rel_errors.len() / 2];
    assert!(median < 5e-4, "median relative depth error {median}");
    let photo = photo_err / good as f64;
    assert!(photo < 6.0, "mean photometric error after warping {photo}");

    // 2. Stereo: the right image shows the left pixel at u − fx·b/z, and it fits best there.
    let right = grey_png(&wr.seq.join("image_1").join(name(i)));
    let mut err = [0.0f64; 3];
    let mut n = 0usize;
    for y in (2..h as usize - 2).step_by(3) {
        for x in (2..w as usize - 2).step_by(3) {
            if !smooth_at(&depth_i, w as usize, x, y) {
                continue;
            }
            let z = depth_i[y * w as usize + x];
            let d = bf / z;
            let samples: Vec<Option<f64>> = [-1.0, 0.0, 1.0]
                .iter()
                .map(|off| bilinear(&right, w, h, x as f64 - d + off, y as f64, None))
                .collect();
            if samples.iter().all(Option::is_some) {
                let l = grey_i[y * w as usize + x];
                for k in 0..3 {
                    err[k] += (samples[k].unwrap_or(0.0) - l).abs();
                }
                n += 1;
            }
        }
    }
    assert!(n > 1000);
    let err: Vec<f64> = err.iter().map(|e| e / n as f64).collect();
    assert!(err[1] < 4.0, "stereo photometric error {err:?}");
    assert!(
        err[1] < err[0] && err[1] < err[2],
        "GT disparity is not the best fit: {err:?}"
    );

    // 3. Semantic labels: the street classes are all present, ids within 0..=10.
    let sem = grey_png(&wr.seq.join("semantic_0").join(name(i)));
    let mut hist = [0usize; 12];
    for &c in &sem {
        hist[c as usize] += 1;
    }
    for class in [Class::Sky, Class::Building, Class::Road, Class::Pavement] {
        assert!(
            hist[class as usize] > 500,
            "class {class:?} has {} px: {hist:?}",
            hist[class as usize]
        );
    }
    // Sky has no depth, everything else has.
    let mut no_depth = 0usize;
    for (k, &c) in sem.iter().enumerate() {
        if c == Class::Sky as u8 as f64 {
            assert_eq!(depth_i[k], 0.0, "sky pixel {k} has a depth");
        } else if depth_i[k] == 0.0 {
            no_depth += 1; // farther than 65.535 m
        }
    }
    assert!(
        no_depth < sem.len() / 50,
        "{no_depth} non-sky pixels without depth"
    );
    // Times at 10 Hz in KITTI's format.
    let times = std::fs::read_to_string(wr.seq.join("times.txt")).unwrap();
    let lines: Vec<&str> = times.lines().collect();
    assert_eq!(lines[0], "0.000000e+00");
    assert_eq!(lines[16], "1.600000e+00");
    let world: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(wr.seq.join("world.json")).unwrap()).unwrap();
    assert_eq!(world["complete"], true);
    assert_eq!(world["seed"], 7);
}

#[test]
fn same_seed_gives_byte_identical_files() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    generate(&tiny(a.path(), 3), &always).unwrap();
    // A different thread count must not change anything.
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    pool.install(|| generate(&tiny(b.path(), 3), &always))
        .unwrap();
    let mut files = Vec::new();
    for sub in ["image_0", "image_1", "semantic_0", "depth_0"] {
        for k in 0..3 {
            files.push(format!("sequences/03/{sub}/{k:06}.png"));
        }
    }
    for f in [
        "sequences/03/calib.txt",
        "sequences/03/times.txt",
        "sequences/03/world.json",
        "poses/03.txt",
    ] {
        files.push(f.to_string());
    }
    for f in &files {
        let x = std::fs::read(a.path().join(f)).unwrap();
        let y = std::fs::read(b.path().join(f)).unwrap();
        assert!(x == y, "{f} differs between two runs");
    }
    // Another seed: another world and other images.
    let c = tempfile::tempdir().unwrap();
    let mut opt = tiny(c.path(), 3);
    opt.seed = 8;
    generate(&opt, &always).unwrap();
    let x = std::fs::read(a.path().join("sequences/03/image_0/000000.png")).unwrap();
    let y = std::fs::read(c.path().join("sequences/03/image_0/000000.png")).unwrap();
    assert!(x != y);
}

#[test]
fn bad_options_get_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    // Zero frames.
    let mut opt = tiny(dir.path(), 1);
    opt.frames = Some(0);
    let e = generate(&opt, &always).unwrap_err().to_string();
    assert!(e.contains("--frames must be at least 1"), "{e}");
    // A poses file with NaN names the file and line.
    let poses = dir.path().join("nan_poses.txt");
    std::fs::write(
        &poses,
        "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 1\n1 0 0 0 0 1 0 NaN 0 0 1 2\n",
    )
    .unwrap();
    let opt = SynthOptions::new(
        PathSource::PosesFile(poses.clone()),
        dir.path().join("o"),
        0,
        TextureSource::Procedural,
    );
    let e = generate(&opt, &always).unwrap_err().to_string();
    assert!(
        e.contains("nan_poses.txt:3") && e.contains("non-finite value 'NaN'"),
        "{e}"
    );
    // More frames than the file holds.
    std::fs::write(&poses, "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 1\n").unwrap();
    let mut opt = opt;
    opt.frames = Some(5);
    let e = generate(&opt, &always).unwrap_err().to_string();
    assert!(e.contains("holds only 2"), "{e}");
    // Faults outside the sequence and malformed specs.
    assert!(parse_faults("black:3,frozen:0").is_err());
    assert!(parse_faults("smoke:3")
        .unwrap_err()
        .to_string()
        .contains("unknown kind"));
    assert!(parse_faults("drop:9-2").is_err());
    let mut opt = tiny(dir.path(), 4);
    opt.faults = parse_faults("drop:2-7").unwrap();
    let e = generate(&opt, &always).unwrap_err().to_string();
    assert!(e.contains("reaches frame 7"), "{e}");
    // An output folder that already holds the sequence.
    let opt = tiny(dir.path(), 1);
    generate(&opt, &always).unwrap();
    let e = generate(&opt, &always).unwrap_err().to_string();
    assert!(e.contains("already holds this sequence"), "{e}");
    // --out pointing at a sequence folder itself.
    let mut inner = tiny(&dir.path().join("sequences/03"), 1);
    inner.seq = 4;
    let e = generate(&inner, &always).unwrap_err().to_string();
    assert!(e.contains("looks like a sequence folder"), "{e}");
    // Missing photo folder.
    let mut opt = tiny(&dir.path().join("x"), 1);
    opt.textures = TextureSource::Photos(dir.path().join("no_photos_here"));
    let e = generate(&opt, &always).unwrap_err().to_string();
    assert!(e.contains("photo folder does not exist"), "{e}");
    // Even motion blur.
    let mut opt = tiny(&dir.path().join("y"), 1);
    opt.motion_blur = 2;
    assert!(generate(&opt, &always)
        .unwrap_err()
        .to_string()
        .contains("odd"));
}

#[test]
fn interrupted_run_never_reads_complete_and_rerun_recovers() {
    let dir = tempfile::tempdir().unwrap();
    let mut opt = tiny(dir.path(), 6);
    opt.textures = TextureSource::Procedural;
    let e = generate(&opt, &|done, _| done < 2).unwrap_err().to_string();
    assert!(e.contains("interrupted"), "{e}");
    assert!(!dir.path().join("sequences/03").exists());
    assert!(!dir.path().join("poses/03.txt").exists());
    assert!(dir.path().join("sequences/03.partial").is_dir());
    assert!(!dir.path().join("sequences/03.partial/world.json").exists());
    // A run that died after moving its poses file: the rerun still recovers.
    std::fs::write(dir.path().join("poses/03.txt"), "stale").unwrap();
    let s = generate(&opt, &always).unwrap();
    assert_eq!(s.frames_written, 6);
    assert!(dir.path().join("sequences/03/world.json").exists());
    assert!(!dir.path().join("sequences/03.partial").exists());
    assert_eq!(read_written(dir.path(), 3).poses.len(), 6);
}

#[test]
fn faults_black_frozen_and_dropped_frames() {
    let dir = tempfile::tempdir().unwrap();
    let mut opt = tiny(dir.path(), 9);
    opt.textures = TextureSource::Procedural;
    opt.faults = parse_faults("black:1,frozen:3-4,drop:6-7").unwrap();
    let s = generate(&opt, &always).unwrap();
    assert_eq!(s.frames_written, 7);
    let wr = read_written(dir.path(), 3);
    assert_eq!(wr.poses.len(), 7);
    let img = |k: usize| std::fs::read(wr.seq.join("image_0").join(format!("{k:06}.png"))).unwrap();
    assert!(grey_png(&wr.seq.join("image_0/000001.png"))
        .iter()
        .all(|&v| v == 0.0));
    assert!(grey_png(&wr.seq.join("image_1/000001.png"))
        .iter()
        .all(|&v| v == 0.0));
    assert_eq!(img(3), img(2));
    assert_eq!(img(4), img(2));
    assert_ne!(img(5), img(2));
    // Ground truth keeps moving: the depth maps of frozen frames differ.
    let d2 = std::fs::read(wr.seq.join("depth_0/000002.png")).unwrap();
    let d3 = std::fs::read(wr.seq.join("depth_0/000003.png")).unwrap();
    assert_ne!(d2, d3);
    // Output 6 is path frame 8: time jumps from 0.5 to 0.8 s, and the poses follow.
    let times = std::fs::read_to_string(wr.seq.join("times.txt")).unwrap();
    let t: Vec<&str> = times.lines().collect();
    assert_eq!(t.len(), 7);
    assert_eq!(t[5], "5.000000e-01");
    assert_eq!(t[6], "8.000000e-01");
    let gap = (wr.poses[6].translation - wr.poses[5].translation).norm();
    assert!((gap - 3.0 * 0.8).abs() < 0.01, "{gap}");
}

/// `swap` exchanges the two images of a frame (ground truth unchanged) and `exposure` scales
/// the gain of its frames; every other frame is byte-identical to the sequence without faults.
#[test]
fn faults_swapped_views_and_exposure_jumps() {
    assert_eq!(
        parse_faults("swap:1-2,exposure:3x0.5,exposure:4").unwrap(),
        vec![
            Fault::Swap { from: 1, to: 2 },
            Fault::Exposure {
                from: 3,
                to: 3,
                gain: 0.5
            },
            Fault::Exposure {
                from: 4,
                to: 4,
                gain: DEFAULT_EXPOSURE_JUMP
            },
        ]
    );
    for bad in [
        "exposure:3x-1",
        "exposure:3x0",
        "exposure:3xq",
        "swap:3x2",
        "swap:4-2",
    ] {
        assert!(parse_faults(bad).is_err(), "{bad}");
    }
    let clean_dir = tempfile::tempdir().unwrap();
    let mut opt = tiny(clean_dir.path(), 6);
    opt.textures = TextureSource::Procedural;
    generate(&opt, &always).unwrap();
    let fault_dir = tempfile::tempdir().unwrap();
    let mut faulty = opt.clone();
    faulty.out_root = fault_dir.path().to_path_buf();
    faulty.faults = parse_faults("swap:2,exposure:4x0.5").unwrap();
    generate(&faulty, &always).unwrap();
    let (a, b) = (
        read_written(clean_dir.path(), 3),
        read_written(fault_dir.path(), 3),
    );
    let file = |seq: &Path, cam: &str, k: usize| {
        std::fs::read(seq.join(cam).join(format!("{k:06}.png"))).unwrap()
    };
    for k in [0, 1, 3, 5] {
        assert_eq!(
            file(&a.seq, "image_0", k),
            file(&b.seq, "image_0", k),
            "frame {k}"
        );
        assert_eq!(
            file(&a.seq, "image_1", k),
            file(&b.seq, "image_1", k),
            "frame {k}"
        );
    }
    assert_eq!(file(&b.seq, "image_0", 2), file(&a.seq, "image_1", 2));
    assert_eq!(file(&b.seq, "image_1", 2), file(&a.seq, "image_0", 2));
    assert_eq!(file(&b.seq, "depth_0", 2), file(&a.seq, "depth_0", 2));
    let mean = |p: &Path| {
        let v = grey_png(p);
        v.iter().sum::<f64>() / v.len() as f64
    };
    let (m0, m1) = (
        mean(&a.seq.join("image_0/000004.png")),
        mean(&b.seq.join("image_0/000004.png")),
    );
    // Half the gain: half the grey levels, up to the sensor noise's rounding.
    assert!((m1 / m0 - 0.5).abs() < 0.03, "{m0} -> {m1}");
    let world: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(b.seq.join("world.json")).unwrap()).unwrap();
    let g = world["options"]["exposure_gain_of_image"]
        .as_array()
        .unwrap();
    assert!(
        (g[4].as_f64().unwrap() - 0.5 * g[3].as_f64().unwrap()).abs() < 1e-6,
        "{g:?}"
    );
}

#[test]
fn kitti_presets_follow_the_real_paths() {
    for (preset, file) in [
        (Preset::Kitti00, "kitti/poses/00.txt"),
        (Preset::Kitti06, "kitti/poses/06.txt"),
    ] {
        let Some(poses_file) = ssp_testdata::shared(file) else {
            return;
        };
        let dir = tempfile::tempdir().unwrap();
        let mut opt = SynthOptions::new(
            PathSource::Preset(preset),
            dir.path().to_path_buf(),
            0,
            TextureSource::Procedural,
        );
        // Each preset reads its own file: the other one points nowhere.
        opt.kitti00_poses = dir.path().join("missing-00.txt");
        opt.kitti06_poses = dir.path().join("missing-06.txt");
        match preset {
            Preset::Kitti00 => opt.kitti00_poses = poses_file.clone(),
            _ => opt.kitti06_poses = poses_file.clone(),
        }
        opt.frames = Some(3);
        opt.start = 100;
        opt.stride = 50;
        opt.width = Some(160);
        opt.height = Some(48);
        generate(&opt, &always).unwrap();
        let real = path::read_kitti_poses(&poses_file).unwrap();
        let wr = read_written(dir.path(), 0);
        assert_eq!(wr.poses.len(), 3);
        for (k, src) in [100usize, 150, 200].iter().enumerate() {
            let expected = real[100].inverse().compose(&real[*src]);
            let err = (expected.translation - wr.poses[k].translation).norm();
            assert!(err < 1e-3, "{preset:?} frame {k}: {err}");
        }
        // Intrinsics scale with the image size.
        assert!((wr.P0[0] - KITTI_FX * 160.0 / 1241.0).abs() < 1e-9);
        // kitti06 renders the whole sequence by default, kitti00 its first 1000 frames.
        match preset {
            Preset::Kitti06 => assert_eq!(preset.default_frames(), real.len()),
            _ => assert!(preset.default_frames() < real.len()),
        }
    }
    assert_eq!(Preset::Kitti06.kitti_sequence(), Some("06"));
    assert_eq!(Preset::from_name("kitti06"), Some(Preset::Kitti06));
}

/// The joint stereo renderer (which reuses the left view's sky in the right view) gives exactly
/// the pixels of two separate [`render_view`] calls, with one pose per view and with motion blur.
#[test]
fn stereo_rendering_equals_two_separate_views() {
    let preset = Preset::Tiny;
    let poses = path::rebase_and_round(&path::procedural_poses(preset, 12)).unwrap();
    let tex = TextureSet::procedural(0);
    let world = build_world(&poses, 0, &tex, false).unwrap();
    let rig = stereo_rig(preset.image_scale(), None, None).unwrap();
    let tracer = Tracer {
        world: &world,
        tex: &tex,
    };
    let T_cl_cr = Se3::new(
        ssp_geometry::Mat3::identity(),
        Vec3::new(rig.baseline, 0.0, 0.0),
    );
    let opt = |seed: u64, gt: bool| ViewOptions {
        noise_sigma: 1.0,
        gain: 1.1,
        noise_seed: seed,
        ground_truth: gt,
        aa_edges: true,
    };
    for ks in [vec![6usize], vec![5, 6, 7]] {
        let left: Vec<Se3> = ks.iter().map(|&k| world.T_g_w.compose(&poses[k])).collect();
        let right: Vec<Se3> = ks
            .iter()
            .map(|&k| world.T_g_w.compose(&poses[k].compose(&T_cl_cr)))
            .collect();
        let (l, r) = render::render_stereo(
            &tracer,
            &rig.left,
            &left,
            &opt(1, true),
            &right,
            &opt(2, false),
        );
        let l1 = render_view(&tracer, &rig.left, &left, &opt(1, true));
        let r1 = render_view(&tracer, &rig.left, &right, &opt(2, false));
        assert!(l.grey == l1.grey && r.grey == r1.grey, "poses {ks:?}");
        assert!(l.semantic == l1.semantic && l.depth_mm == l1.depth_mm);
        assert!(r.semantic.is_empty() && r.depth_mm.is_empty());
        // The scene is a street with sky: the right view is not a copy of the left one.
        assert!(l.grey != r.grey);
        assert!(l.semantic.contains(&(Class::Sky as u8)));
    }
}

/// The tracer's x86-64-v3 copy (AVX2/FMA/SSE4.1, chosen at run time) and its baseline copy
/// give the same bytes on a full-resolution frame of the `loop` street (textured photos,
/// edges, noise, ground truth). Other tests may run meanwhile with either copy: they agree.
#[test]
fn fast_and_baseline_tracer_copies_agree() {
    let preset = Preset::Loop;
    let poses = path::rebase_and_round(&path::procedural_poses(preset, 20)).unwrap();
    let tex = match textures() {
        TextureSource::Photos(d) => TextureSet::from_photos(&d, 0).unwrap(),
        TextureSource::Procedural => TextureSet::procedural(0),
    };
    let world = build_world(&poses, 0, &tex, false).unwrap();
    let rig = stereo_rig(preset.image_scale(), None, None).unwrap();
    let tracer = Tracer {
        world: &world,
        tex: &tex,
    };
    let T = [world.T_g_w.compose(&poses[15])];
    let opt = ViewOptions {
        noise_sigma: 1.0,
        gain: 1.0,
        noise_seed: 3,
        ground_truth: true,
        aa_edges: true,
    };
    render::use_fast_copy(true);
    let fast = render_view(&tracer, &rig.left, &T, &opt);
    render::use_fast_copy(false);
    let base = render_view(&tracer, &rig.left, &T, &opt);
    render::use_fast_copy(true);
    assert!(fast.grey == base.grey, "grey images differ");
    assert!(fast.semantic == base.semantic && fast.depth_mm == base.depth_mm);
    // A street, not an empty frame: several classes are in view.
    let classes: std::collections::BTreeSet<u8> = base.semantic.iter().copied().collect();
    assert!(classes.len() >= 4, "classes {classes:?}");
}

/// Renders full-resolution frames of a preset for looking at (`SSP_PREVIEW_PRESET`,
/// `SSP_PREVIEW_FRAMES` comma-separated, output in `SSP_PREVIEW_DIR`, default
/// /tmp/ssp_synth_preview): the world is built from the whole preset path.
#[test]
#[ignore]
fn preview_for_eyes() {
    let preset = std::env::var("SSP_PREVIEW_PRESET").unwrap_or_else(|_| "loop".into());
    let frames: Vec<usize> = std::env::var("SSP_PREVIEW_FRAMES")
        .unwrap_or_else(|_| "0".into())
        .split(',')
        .map(|v| v.parse().unwrap())
        .collect();
    let out = PathBuf::from(
        std::env::var("SSP_PREVIEW_DIR").unwrap_or_else(|_| "/tmp/ssp_synth_preview".into()),
    );
    std::fs::create_dir_all(&out).unwrap();
    let preset = Preset::from_name(&preset).unwrap();
    let poses = match preset {
        Preset::Kitti00 => {
            path::read_kitti_poses(&shared().join("kitti/poses/00.txt")).unwrap()[..1000].to_vec()
        }
        p => path::procedural_poses(p, p.default_frames()),
    };
    let poses = path::rebase_and_round(&poses).unwrap();
    let tex = match textures() {
        TextureSource::Photos(d) => TextureSet::from_photos(&d, 0).unwrap(),
        TextureSource::Procedural => TextureSet::procedural(0),
    };
    let t0 = std::time::Instant::now();
    let world = build_world(&poses, 0, &tex, false).unwrap();
    eprintln!(
        "world: {} primitives, {} segments, {:?} in {:.2} s",
        world.prims.len(),
        world.segments.len(),
        world.object_counts,
        t0.elapsed().as_secs_f64()
    );
    let rig = stereo_rig(preset.image_scale(), None, None).unwrap();
    let tracer = Tracer {
        world: &world,
        tex: &tex,
    };
    for k in frames {
        let t0 = std::time::Instant::now();
        let v = render_view(
            &tracer,
            &rig.left,
            &[world.T_g_w.compose(&poses[k])],
            &ViewOptions {
                noise_sigma: 1.0,
                gain: 1.0,
                noise_seed: 1,
                ground_truth: true,
                aa_edges: std::env::var("SSP_PREVIEW_NOAA").is_err(),
            },
        );
        eprintln!("frame {k}: {:.3} s", t0.elapsed().as_secs_f64());
        let (w, h) = (rig.left.width, rig.left.height);
        write_grey_png(&out.join(format!("frame_{k}.png")), w, h, &v.grey).unwrap();
        write_rgb_png(
            &out.join(format!("semantic_{k}.png")),
            w,
            h,
            &render::colour_semantic(&v.semantic),
        )
        .unwrap();
    }
}

/// Speed at KITTI resolution, phase by phase ([`bench`]; the same as `ssp synth --bench`):
/// `cargo test --release -p ssp-datasets --lib synth::tests::bench_synth -- --ignored --nocapture`
/// (`SSP_BENCH_PRESET`, default loop; `SSP_BENCH_FRAMES`, default 100; `SSP_BENCH_PROCEDURAL`
/// and `SSP_BENCH_NOAA` switch to procedural textures and off edge anti-aliasing;
/// `SSP_BENCH_BASELINE` uses the baseline x86-64 copy of the tracer). Figures go to
/// docs/RESULTS.md, not into assertions.
#[test]
#[ignore]
fn bench_synth() {
    let preset = std::env::var("SSP_BENCH_PRESET").unwrap_or_else(|_| "loop".into());
    let frames: usize = std::env::var("SSP_BENCH_FRAMES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(100);
    let dir = tempfile::tempdir().unwrap();
    let mut opt = SynthOptions::new(
        PathSource::Preset(Preset::from_name(&preset).unwrap()),
        dir.path().to_path_buf(),
        0,
        textures(),
    );
    opt.kitti00_poses = shared().join("kitti/poses/00.txt");
    opt.frames = Some(frames);
    // Knobs for finding where the time goes (not used for the RESULTS figures).
    if std::env::var("SSP_BENCH_PROCEDURAL").is_ok() {
        opt.textures = TextureSource::Procedural;
    }
    if std::env::var("SSP_BENCH_NOAA").is_ok() {
        opt.aa_edges = false;
    }
    // The baseline x86-64 copy of the tracer instead of the x86-64-v3 one (same pixels).
    if std::env::var("SSP_BENCH_BASELINE").is_ok() {
        render::use_fast_copy(false);
    }
    let load = std::fs::read_to_string("/proc/loadavg").unwrap_or_default();
    let r = bench(&opt).unwrap();
    let cpu = |p: &PhaseTiming| p.cpu_per_frame().unwrap_or(f64::NAN);
    eprintln!(
        "bench_synth: preset {preset}, {} stereo frames {}x{}, {} primitives, {} threads, load \
         before {}: setup {:.2} s; render only {:.2} stereo frames/s wall, {:.4} CPU s/frame; \
         PNG encoding {:.4} CPU s/frame (1 thread); render+write {:.2} stereo frames/s wall, \
         {:.4} CPU s/frame; load after {}",
        r.render.frames,
        r.width,
        r.height,
        r.primitives,
        r.threads,
        load.trim(),
        r.setup.wall_s,
        r.render.frames_per_s(),
        cpu(&r.render),
        cpu(&r.encode),
        r.render_write.frames_per_s(),
        cpu(&r.render_write),
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim(),
    );
}
