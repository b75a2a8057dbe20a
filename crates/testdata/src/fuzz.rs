//! Mutation fuzzing of file readers on stable Rust (issue #22, item 1): the harness the fuzz
//! tests of every crate share.
//!
//! [`fuzz`] mutates a real file's bytes with seeded random edits — flipped, inserted and
//! deleted bytes, truncation, repeated or dropped lines, numbers replaced by extreme or
//! non-finite tokens, very long lines, and 4- or 8-byte fields overwritten by extreme integers
//! (a header claiming 10^12 elements) — writes each result to a file and calls the reader on
//! it. The reader must return (`Ok` or an error), never panic. A panicking input is written to
//! `target/fuzz-failures/` for a regression test and the harness fails.
//!
//! Budget: [`cases`] inputs per reader (`SSP_FUZZ_CASES`, default 300, a few seconds in the
//! default test run; `scripts/fuzz.sh` runs 200 000). Seed: `SSP_FUZZ_SEED` (default 22).
//! Written by hand: cargo-fuzz needs a nightly toolchain; the mutations are the classic
//! byte-level ones plus a few aimed at number parsing and length fields.

use std::path::{Path, PathBuf};

/// A small seeded generator (xorshift64*): the harness needs no `rand` dependency.
pub struct Rng(pub u64);

impl Rng {
    /// The next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    /// A number in `0..n` (0 when `n` is 0).
    pub fn below(&mut self, n: usize) -> usize {
        if n == 0 {
            0
        } else {
            (self.next_u64() % n as u64) as usize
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
pub fn mutate(rng: &mut Rng, data: &mut Vec<u8>) {
    match rng.below(9) {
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
        7 if data.len() >= 8 => {
            // A length or count field overwritten by an extreme integer (little-endian).
            const HUGE: [u64; 4] = [u64::MAX, 1 << 40, 0x7fff_ffff, 1_000_000_000_000];
            let i = rng.below(data.len() - 7);
            let v = HUGE[rng.below(HUGE.len())].to_le_bytes();
            let n = if rng.below(2) == 0 { 4 } else { 8 };
            data[i..i + n].copy_from_slice(&v[..n]);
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

/// Mutated inputs per reader: `SSP_FUZZ_CASES`, default 300.
pub fn cases() -> usize {
    std::env::var("SSP_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(300)
}

/// The base seed: `SSP_FUZZ_SEED`, default 22.
pub fn seed() -> u64 {
    std::env::var("SSP_FUZZ_SEED")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(22)
}

/// Runs `read` on `cases()` mutations of `seed_bytes` (1–4 edits each), written to a file
/// named `name` in a scratch folder under `target/`; fails on the first panic, keeping its
/// input.
pub fn fuzz(name: &str, seed_bytes: &[u8], read: &dyn Fn(&Path)) {
    fuzz_n(name, seed_bytes, cases(), read);
}

/// [`fuzz`] with an explicit number of cases (for readers of large files, a fraction).
pub fn fuzz_n(name: &str, seed_bytes: &[u8], n: usize, read: &dyn Fn(&Path)) {
    let dir = scratch_dir(name);
    let path = dir.join(name);
    // The unmutated file must be read without a panic too.
    std::fs::write(&path, seed_bytes).unwrap();
    read(&path);
    let mut rng = Rng(seed()
        ^ name.bytes().fold(0x9e37_79b9_7f4a_7c15_u64, |h, b| {
            h.rotate_left(5) ^ u64::from(b)
        }));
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
    let _ = std::fs::remove_dir_all(&dir);
}

fn failure_dir() -> PathBuf {
    crate::repo_root().join("target/fuzz-failures")
}

/// A fresh folder for one harness (its name and the process id keep parallel tests apart).
fn scratch_dir(name: &str) -> PathBuf {
    let dir = crate::repo_root()
        .join("target/fuzz-scratch")
        .join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The first `n` lines of a shared data file, or `None` (skip) when the data are missing.
pub fn shared_head(rel: &str, n: usize) -> Option<Vec<u8>> {
    let p = crate::shared(rel)?;
    let text = std::fs::read_to_string(p).unwrap();
    Some(
        text.lines()
            .take(n)
            .map(|l| format!("{l}\n"))
            .collect::<String>()
            .into_bytes(),
    )
}
