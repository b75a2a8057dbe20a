//! Fuzzing the readers of outside data (issue #22, item 1, first part): KITTI `calib.txt`,
//! KITTI poses, `times.txt`, TUM and EuRoC trajectories (and the format detection), and
//! ORB-SLAM2 settings YAML. Each harness mutates a real file (from `../shared/data`, or one
//! written by the project's own writer) with seeded random edits — flipped, inserted and
//! deleted bytes, truncation, repeated or dropped lines, numbers replaced by extreme or
//! non-finite tokens — and calls the reader on the result. The reader must return `Ok` or an
//! `Err`, never panic. A panicking input is written to `target/fuzz-failures/` for a
//! regression test and the harness fails.
//!
//! Budget: `SSP_FUZZ_CASES` mutated inputs per reader (default 300, a few seconds in the
//! default test run); `scripts/fuzz.sh` runs 200 000. Seed: `SSP_FUZZ_SEED` (default 22).
//! Written by hand on stable Rust: cargo-fuzz needs nightly; the mutations are the classic
//! byte-level ones plus a few aimed at number parsing.

use ssp_datasets::kitti::{read_calib, write_calib};
use ssp_datasets::settings::read_orbslam_settings;
use ssp_datasets::trajectory::{
    detect_format, read_euroc, read_kitti_poses, read_times, read_trajectory, read_tum,
};
use ssp_geometry::{PinholeCamera, StereoRig};
use std::path::{Path, PathBuf};

/// A small seeded generator (xorshift64*): the harness needs no `rand` dependency.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next() % n as u64) as usize
        }
    }
}

/// Tokens a number may be replaced with.
const TOKENS: [&str; 12] = [
    "nan",
    "-inf",
    "inf",
    "1e309",
    "-1e309",
    "1e-400",
    "0",
    "-0",
    "99999999999999999999",
    "",
    "1.2.3",
    "e",
];
/// Bytes worth inserting into a text file.
const BYTES: [u8; 14] = [
    b'0', b'9', b'-', b'.', b'e', b' ', b'\t', b'\n', b'\r', b',', b':', b'#', 0, 0xff,
];

/// One random edit of `data`.
fn mutate(rng: &mut Rng, data: &mut Vec<u8>) {
    match rng.below(8) {
        0 if !data.is_empty() => {
            let i = rng.below(data.len());
            data[i] ^= 1 << rng.below(8);
        }
        1 => {
            let i = rng.below(data.len() + 1);
            data.insert(i, BYTES[rng.below(BYTES.len())]);
        }
        2 if !data.is_empty() => {
            let i = rng.below(data.len());
            let n = 1 + rng.below(16.min(data.len() - i));
            data.drain(i..i + n);
        }
        3 => {
            let n = rng.below(data.len() + 1);
            data.truncate(n);
        }
        4 => {
            // Replace one whitespace-separated token by an extreme or broken number.
            let text = String::from_utf8_lossy(data).into_owned();
            let spans: Vec<(usize, usize)> = token_spans(&text);
            if let Some(&(a, b)) = spans.get(rng.below(spans.len())) {
                let mut t = text.clone();
                t.replace_range(a..b, TOKENS[rng.below(TOKENS.len())]);
                *data = t.into_bytes();
            }
        }
        5 => {
            // Repeat or drop a line.
            let mut lines: Vec<Vec<u8>> = data.split(|&c| c == b'\n').map(<[u8]>::to_vec).collect();
            let i = rng.below(lines.len());
            if rng.below(2) == 0 {
                let l = lines[i].clone();
                lines.insert(i, l);
            } else {
                lines.remove(i);
            }
            *data = lines.join(&b'\n');
        }
        6 => {
            // A very long line (a reader must not assume a short one).
            let i = rng.below(data.len() + 1);
            let long = vec![b'7'; 1 + rng.below(100_000)];
            data.splice(i..i, long);
        }
        _ => data.clear(),
    }
}

fn token_spans(text: &str) -> Vec<(usize, usize)> {
    let mut spans = Vec::new();
    let mut start = None;
    for (i, c) in text.char_indices() {
        match (c.is_whitespace() || c == ',', start) {
            (false, None) => start = Some(i),
            (true, Some(s)) => {
                spans.push((s, i));
                start = None;
            }
            _ => {}
        }
    }
    if let Some(s) = start {
        spans.push((s, text.len()));
    }
    spans
}

fn cases() -> usize {
    std::env::var("SSP_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(300)
}

fn seed() -> u64 {
    std::env::var("SSP_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(22)
}

/// Runs `read` on `cases()` mutations of `seed_bytes` (1–4 edits each), written to a file
/// named `name` in a temporary folder; fails on the first panic, keeping its input.
fn fuzz(name: &str, seed_bytes: &[u8], read: &dyn Fn(&Path)) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join(name);
    // The unmutated file must be read without a panic too.
    std::fs::write(&path, seed_bytes).unwrap();
    read(&path);
    let mut rng = Rng(seed()
        ^ name.bytes().fold(0x9e37_79b9_7f4a_7c15_u64, |h, b| {
            h.rotate_left(5) ^ u64::from(b)
        }));
    let n = cases();
    for case in 0..n {
        let mut data = seed_bytes.to_vec();
        for _ in 0..1 + rng.below(4) {
            mutate(&mut rng, &mut data);
        }
        std::fs::write(&path, &data).unwrap();
        let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| read(&path)));
        if outcome.is_err() {
            let keep = failure_dir().join(format!("{name}.case{case}"));
            let _ = std::fs::create_dir_all(failure_dir());
            let _ = std::fs::write(&keep, &data);
            panic!(
                "{name}: case {case} of {n} panicked; input kept in {}",
                keep.display()
            );
        }
    }
}

fn failure_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../target/fuzz-failures")
}

/// The first `n` lines of a shared data file, or `None` (skip) when the data are missing.
fn shared_head(rel: &str, n: usize) -> Option<Vec<u8>> {
    let p = ssp_testdata::shared(rel)?;
    let text = std::fs::read_to_string(p).unwrap();
    Some(
        text.lines()
            .take(n)
            .map(|l| format!("{l}\n"))
            .collect::<String>()
            .into_bytes(),
    )
}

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
