//! Where a run finds the project's models, vocabularies and the shared data.
//!
//! The **model registry** is a folder of model folders (`models/`, each shipped model with its
//! weights, `extractor.toml` and `vocab.bin`) and, beside it, the project's vocabularies
//! (`vocab/orb.bin`, `vocab/sp-v1.bin`). It is looked up, first found wins:
//!
//! 1. `--models DIR` (a [`RegistryRequest::Explicit`]);
//! 2. the `SSP_MODELS` environment variable;
//! 3. beside the executable: `<prefix>/share/ssp-slam/models` for `<prefix>/bin/ssp` (what
//!    `scripts/install.sh` lays out after `cargo install --root <prefix>`);
//! 4. the source tree this binary was built from (`<repo>/models`), when it still exists.
//!
//! Vocabularies are `DIR/../vocab` of the chosen models folder (or `DIR/vocab` when that
//! exists). The choice is printed by `ssp run` and written to `stats.json` (`registry`), so a
//! binary built in one clone can no longer use another clone's models without saying so.
//!
//! The shared data folder (Magic Leap's sp-v1 weights, photos for the renderer's textures,
//! KITTI poses, the paper's runs) is `$SSP_DATA_DIR`, else `../shared/data` from the current
//! folder, else beside the source tree ([`data_dir`]).

use serde::Serialize;
use std::path::{Path, PathBuf};

/// Environment variable naming the models folder.
pub const MODELS_VAR: &str = "SSP_MODELS";
/// Environment variable naming the shared data folder.
pub const DATA_VAR: &str = "SSP_DATA_DIR";
/// The source tree this binary was built from (two levels above this crate's manifest).
pub const SOURCE_TREE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../..");
/// Installed layout: `<prefix>/bin/ssp` and `<prefix>/share/ssp-slam/{models,vocab}`.
pub const INSTALL_SHARE: &str = "share/ssp-slam";

/// How the registry was asked for.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub enum RegistryRequest {
    /// The search order of the module doc (`SSP_MODELS`, beside the executable, source tree).
    #[default]
    Search,
    /// `--models DIR`.
    Explicit(PathBuf),
}

/// Which rule found the registry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RegistryOrigin {
    /// `--models DIR`.
    CommandLine,
    /// `SSP_MODELS`.
    Environment,
    /// `<prefix>/share/ssp-slam/models` beside the executable.
    BesideExecutable,
    /// The source tree of this build.
    SourceTree,
    /// None found: only extractors that need no model files work (ORB without a vocabulary).
    NotFound,
}

impl RegistryOrigin {
    /// For messages.
    pub fn describe(self) -> &'static str {
        match self {
            Self::CommandLine => "--models",
            Self::Environment => MODELS_VAR,
            Self::BesideExecutable => "beside the executable",
            Self::SourceTree => "the source tree of this build",
            Self::NotFound => "none found",
        }
    }
}

/// The models and vocabularies a run uses.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct ModelRegistry {
    /// Folder of model folders.
    pub models: PathBuf,
    /// Folder of the project's vocabularies (`orb.bin`, `sp-v1.bin`).
    pub vocab: PathBuf,
    /// Which rule found it.
    pub origin: RegistryOrigin,
}

impl ModelRegistry {
    /// Resolves the registry (module doc). A `--models DIR` or `SSP_MODELS` that is not a
    /// folder is an error naming it, never silently skipped.
    pub fn resolve(request: &RegistryRequest) -> crate::Result<Self> {
        if let RegistryRequest::Explicit(dir) = request {
            return Self::at(dir, RegistryOrigin::CommandLine, "--models");
        }
        if let Some(dir) = std::env::var_os(MODELS_VAR).filter(|v| !v.is_empty()) {
            return Self::at(Path::new(&dir), RegistryOrigin::Environment, MODELS_VAR);
        }
        if let Some(share) = std::env::current_exe()
            .ok()
            .and_then(|exe| exe.parent()?.parent().map(|p| p.join(INSTALL_SHARE)))
            .filter(|s| s.join("models").is_dir())
        {
            return Ok(Self::from_models(
                share.join("models"),
                RegistryOrigin::BesideExecutable,
            ));
        }
        let tree = Path::new(SOURCE_TREE).join("models");
        if tree.is_dir() {
            return Ok(Self::from_models(tree, RegistryOrigin::SourceTree));
        }
        Ok(Self {
            models: PathBuf::from("models"),
            vocab: PathBuf::from("vocab"),
            origin: RegistryOrigin::NotFound,
        })
    }

    fn at(dir: &Path, origin: RegistryOrigin, what: &str) -> crate::Result<Self> {
        if !dir.is_dir() {
            crate::bail!("{what} {}: not a folder of models", dir.display());
        }
        Ok(Self::from_models(dir.to_path_buf(), origin))
    }

    /// The registry whose models folder is `models` (vocabularies beside it).
    pub fn from_models(models: PathBuf, origin: RegistryOrigin) -> Self {
        let inner = models.join("vocab");
        let vocab = if inner.is_dir() {
            inner
        } else {
            models
                .parent()
                .map_or_else(|| PathBuf::from("vocab"), |p| p.join("vocab"))
        };
        Self {
            models,
            vocab,
            origin,
        }
    }

    /// One line for the user: where the models come from and why.
    pub fn describe(&self) -> String {
        format!(
            "models: {} ({}); vocabularies: {}",
            self.models.display(),
            self.origin.describe(),
            self.vocab.display()
        )
    }
}

/// The shared data folder: `$SSP_DATA_DIR`, else `../shared/data` from the current folder when
/// it exists, else `<source tree>/../shared/data`.
pub fn data_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os(DATA_VAR).filter(|v| !v.is_empty()) {
        return PathBuf::from(dir);
    }
    let here = PathBuf::from("../shared/data");
    if here.is_dir() {
        return here;
    }
    Path::new(SOURCE_TREE).join("../shared/data")
}

/// `rel` inside the shared data folder.
pub fn data_path(rel: &str) -> PathBuf {
    data_dir().join(rel)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_explicit_models_folder_wins_and_a_missing_one_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let models = dir.path().join("models");
        std::fs::create_dir_all(&models).unwrap();
        let r = ModelRegistry::resolve(&RegistryRequest::Explicit(models.clone())).unwrap();
        assert_eq!(r.models, models);
        assert_eq!(r.vocab, dir.path().join("vocab"));
        assert_eq!(r.origin, RegistryOrigin::CommandLine);
        std::fs::create_dir_all(models.join("vocab")).unwrap();
        let r = ModelRegistry::from_models(models.clone(), RegistryOrigin::CommandLine);
        assert_eq!(r.vocab, models.join("vocab"));
        let e = ModelRegistry::resolve(&RegistryRequest::Explicit(dir.path().join("nope")))
            .unwrap_err()
            .to_string();
        assert!(e.contains("--models") && e.contains("nope"), "{e}");
    }

    #[test]
    fn the_source_tree_is_the_last_resort() {
        if std::env::var_os(MODELS_VAR).is_none() {
            let r = ModelRegistry::resolve(&RegistryRequest::Search).unwrap();
            assert_eq!(r.origin, RegistryOrigin::SourceTree, "{r:?}");
            assert!(r.models.join("README.md").is_file());
        }
    }
}
