//! Fuzzing the readers of the project's own files and of images (issue #22, item 1, second
//! part), with the seeded mutations of [`ssp_testdata::fuzz`]: `.sspmap` map files (a map
//! `ssp run --save-map` wrote), `vocab.bin` vocabularies (one `ssp vocab build` wrote), int8
//! scales files, the run-config and experiment-recipe TOML files of `configs/`, SuperPoint
//! weights (Magic Leap's GGUF, our safetensors) and PNG / PGM / JPEG frames. Each reader must
//! return `Ok` or an error, never panic; a header claiming 10^12 elements (the harness
//! overwrites 4- and 8-byte fields with extreme integers) must be refused before allocating.
//!
//! Budget: `SSP_FUZZ_CASES` per reader (default 300); the readers of multi-megabyte files
//! (weights, the KITTI frame) get a fiftieth and a fifth of it, at least 10.
//! `scripts/fuzz.sh` runs these with the dataset readers' harness.

mod common;

use common::{ok, render_tiny, s};
use ssp_testdata::fuzz::{cases, fuzz, fuzz_n};
use std::path::Path;

/// A fraction of the budget, at least 10 cases.
fn fraction(div: usize) -> usize {
    (cases() / div).max(10)
}

#[test]
fn map_and_vocabulary_files() {
    let dir = tempfile::tempdir().unwrap();
    let (seq, _) = render_tiny(&dir.path().join("tiny"), "00", &["--frames", "3"]);
    // A small ORB map: 300 features, 3 frames.
    let cfg = dir.path().join("small.toml");
    std::fs::write(&cfg, "[orb]\nn_features = 300\n").unwrap();
    let map = dir.path().join("m.sspmap");
    let out = dir.path().join("run");
    ok(&[
        "-q",
        "run",
        s(&seq),
        "--arch",
        "orb",
        "--config",
        s(&cfg),
        "--deterministic",
        "--no-loop-closing",
        "--out",
        s(&out),
        "--save-map",
        s(&map),
    ]);
    let bytes = std::fs::read(&map).unwrap();
    fuzz("m.sspmap", &bytes, &|p| {
        let _ = ssp_slam::map_io::load(p);
    });
    // Behind the checksum: each mutated body gets its FNV-1a checksum recomputed (the last 8
    // bytes of the file), so that the parser itself sees the edits, not only the check.
    fuzz("resealed.sspmap", &bytes, &|p| {
        let mut b = std::fs::read(p).unwrap();
        if b.len() >= 8 {
            b.truncate(b.len() - 8);
            let sum = ssp_slam::bow::io::fnv1a64(&b);
            b.extend_from_slice(&sum.to_le_bytes());
        }
        let _ = ssp_slam::map_io::from_bytes(&b, "resealed.sspmap");
    });
    // A small ORB vocabulary from the same frames.
    let vocab = dir.path().join("v.bin");
    ok(&[
        "-q",
        "vocab",
        "build",
        "--arch",
        "orb",
        "--images",
        s(&seq),
        "--k",
        "4",
        "--levels",
        "2",
        "--max-features",
        "200",
        "--out",
        s(&vocab),
    ]);
    let bytes = std::fs::read(&vocab).unwrap();
    fuzz("v.bin", &bytes, &|p| {
        let _ = ssp_slam::bow::Vocabulary::load(p);
    });
}

#[test]
fn int8_scales_files() {
    let root = ssp_testdata::repo_root();
    for (rel, arch) in [
        ("models/int8/sp-v1.scales.json", ssp_features::Arch::SpV1),
        (
            "models/ssp-uncertainty-240x320/int8.scales.json",
            ssp_features::Arch::Ssp,
        ),
    ] {
        let bytes = std::fs::read(root.join(rel)).unwrap();
        fuzz("scales.json", &bytes, &|p| {
            if let Ok(s) = ssp_features::int8::Int8Scales::load(p, arch) {
                let _ = s.slam_ready();
            }
        });
    }
}

#[test]
fn run_configs_and_recipes() {
    let root = ssp_testdata::repo_root();
    for rel in ["configs/KITTI00-02.toml", "configs/synthetic.toml"] {
        let bytes = std::fs::read(root.join(rel)).unwrap();
        fuzz("config.toml", &bytes, &|p| {
            let _ = ssp_app::config::RunConfig::read(p);
        });
    }
    for rel in [
        "configs/experiments/table2-synthetic.toml",
        "configs/experiments/int8-validation.toml",
    ] {
        let bytes = std::fs::read(root.join(rel)).unwrap();
        fuzz("recipe.toml", &bytes, &|p| {
            let _ = ssp_app::experiment::Recipe::read(p);
        });
    }
}

#[test]
fn weights_files() {
    let root = ssp_testdata::repo_root();
    let safetensors = std::fs::read(root.join("models/magicpoint/magicpoint.safetensors")).unwrap();
    fuzz_n("w.safetensors", &safetensors, fraction(50), &|p| {
        let _ = ssp_features::weights::read_weights(p, None);
    });
    // PyTorch state dicts: no `.pth` in the shared data, so the hand-written `torch.save`
    // archive of the reader's own tests (a zip of a pickle and a storage).
    fuzz("w.pth", &ssp_testdata::fixtures::torch_state_dict(), &|p| {
        let _ = ssp_features::weights::pth::read_state_dict(p);
    });
    if let Some(gguf) = ssp_testdata::shared("weights/superpoint_v1/superpoint.gguf") {
        let bytes = std::fs::read(gguf).unwrap();
        fuzz_n("w.gguf", &bytes, fraction(50), &|p| {
            let _ = ssp_features::weights::read_weights(p, None);
        });
    }
}

#[test]
fn image_files() {
    let load = |p: &Path| {
        let _ = ssp_features::GrayImage::load(p);
    };
    if let Some(png) = ssp_testdata::shared("kitti/frames/kitti06-01.png") {
        fuzz_n(
            "frame.png",
            &std::fs::read(png).unwrap(),
            fraction(5),
            &load,
        );
    }
    if let Some(jpg) = ssp_testdata::shared("weights/superpoint_v1/dog_color.jpg") {
        fuzz_n(
            "frame.jpg",
            &std::fs::read(jpg).unwrap(),
            fraction(5),
            &load,
        );
    }
    // A small PGM (binary, 8 bits), its header text mutated too.
    let mut pgm = b"P5\n64 48\n255\n".to_vec();
    pgm.extend((0..64 * 48).map(|i| (i % 251) as u8));
    fuzz("frame.pgm", &pgm, &load);
    // Headers claiming huge images are refused without allocating them.
    let dir = tempfile::tempdir().unwrap();
    for (name, bytes) in [
        ("huge.pgm", b"P5\n1000000 1000000\n255\n\0\0\0".to_vec()),
        ("zero.pgm", b"P5\n0 0\n255\n".to_vec()),
        ("depth16.pgm", b"P5\n2 2\n65535\n\0\0\0\0\0\0\0\0".to_vec()),
    ] {
        let p = dir.path().join(name);
        std::fs::write(&p, bytes).unwrap();
        let r = ssp_features::GrayImage::load(&p);
        if name != "depth16.pgm" {
            let e = r.unwrap_err().to_string();
            assert!(e.contains(name), "{name}: {e}");
        }
    }
}
