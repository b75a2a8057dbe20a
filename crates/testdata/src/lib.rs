//! # ssp-testdata
//!
//! The one place where tests (and benchmarks) look for the real data they read: KITTI frames and
//! poses, HPatches, photos, CamVid, Magic Leap's weights, evo's trajectories.
//!
//! - The data folder is `$SSP_DATA_DIR` when set, else `<workspace>/../shared/data` (the layout
//!   of `datasets/README.md`).
//! - [`shared`] returns the path of a file or folder inside it. When it is missing, the test is
//!   skipped (the function prints why and returns `None`), unless `SSP_REQUIRE_DATA=1` is set,
//!   as `.ci/run` does: then a missing file fails the test, so a run without the data cannot pass
//!   while testing little.
//!
//! This crate is a dev-dependency of the others and never part of a library's API, so it may
//! panic: a panic is how a test fails.
#![warn(missing_docs)]

use std::path::{Path, PathBuf};

pub mod fixtures;
pub mod fuzz;

/// Environment variable naming the data folder.
pub const DATA_DIR_VAR: &str = "SSP_DATA_DIR";
/// Environment variable that turns a missing data file into a test failure (`1`).
pub const REQUIRE_VAR: &str = "SSP_REQUIRE_DATA";

/// The repository root (the workspace folder).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// The data folder: `$SSP_DATA_DIR`, else `<workspace>/../shared/data`.
pub fn data_dir() -> PathBuf {
    match std::env::var_os(DATA_DIR_VAR) {
        Some(dir) if !dir.is_empty() => PathBuf::from(dir),
        _ => repo_root().join("../shared/data"),
    }
}

/// Whether missing data fails the test (`SSP_REQUIRE_DATA=1`).
pub fn data_required() -> bool {
    std::env::var(REQUIRE_VAR).is_ok_and(|v| v == "1")
}

/// `rel` inside the data folder, if it exists.
///
/// When it does not: with `SSP_REQUIRE_DATA=1` this panics (the test fails, naming the path and
/// the variables), otherwise it prints `skipping: …` to stderr and returns `None`.
pub fn shared(rel: impl AsRef<Path>) -> Option<PathBuf> {
    existing(data_dir().join(rel))
}

/// `path` itself if it exists; if not, skip or fail as [`shared`] does. For data the tests
/// find elsewhere than the data folder (e.g. a tool on the PATH is not this: only files).
pub fn existing(path: PathBuf) -> Option<PathBuf> {
    if path.exists() {
        return Some(path);
    }
    if data_required() {
        panic!(
            "test data {} is missing ({REQUIRE_VAR}=1; set {DATA_DIR_VAR} to the folder laid \
             out as datasets/README.md says)",
            path.display()
        );
    }
    eprintln!(
        "skipping: test data {} is missing (set {DATA_DIR_VAR}; {REQUIRE_VAR}=1 makes this a failure)",
        path.display()
    );
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_file_that_exists_is_returned_and_a_missing_one_is_not_silently_found() {
        let me = Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml");
        assert_eq!(existing(me.clone()), Some(me));
        if !data_required() {
            assert_eq!(existing(PathBuf::from("/nonexistent/ssp-testdata")), None);
        }
    }

    #[test]
    fn the_data_dir_defaults_beside_the_workspace() {
        if std::env::var_os(DATA_DIR_VAR).is_none() {
            assert!(data_dir().ends_with("../shared/data"));
        }
    }
}
