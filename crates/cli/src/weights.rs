//! `ssp weights import|info`: convert network weights to the project's safetensors format (with
//! metadata: architecture, classes, training recipe hash) and describe a weights file.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand, ValueEnum};
use ssp_features::weights::{self, Arch, WeightMeta, DEFAULT_NUM_CLASSES};

/// Input formats of `ssp weights import`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum FromFormat {
    /// GGUF v3 (Magic Leap's SuperPoint v1 as shipped in the shared data).
    Gguf,
    /// safetensors (re-checked, metadata rewritten).
    Safetensors,
    /// A PyTorch `torch.save(model.state_dict())` file (zip archive).
    PthStateDict,
}

/// `ssp weights` subcommands.
#[derive(Debug, Subcommand)]
pub enum WeightsCommand {
    /// Import weights into a checked safetensors file with metadata.
    Import(ImportArgs),
    /// Describe a weights file (metadata, tensors, parameter count).
    Info(InfoArgs),
}

/// Arguments of `ssp weights import`.
#[derive(Debug, Args)]
pub struct ImportArgs {
    /// Input format.
    #[arg(long = "from", value_enum)]
    pub from: FromFormat,
    /// Input file.
    pub input: PathBuf,
    /// Architecture: sp-v1, sp, ssp.
    #[arg(long)]
    pub arch: String,
    /// Output safetensors file.
    #[arg(long)]
    pub out: PathBuf,
    /// Number of semantic classes (ssp; default 11, CamVid).
    #[arg(long)]
    pub classes: Option<usize>,
    /// Class names, comma-separated.
    #[arg(long, value_delimiter = ',')]
    pub class_names: Vec<String>,
    /// Hash of the training recipe that produced the weights.
    #[arg(long)]
    pub recipe_hash: Option<String>,
}

/// Arguments of `ssp weights info`.
#[derive(Debug, Args)]
pub struct InfoArgs {
    /// A safetensors or GGUF file.
    pub file: PathBuf,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Runs `ssp weights`.
pub fn run(cmd: WeightsCommand) -> Result<()> {
    match cmd {
        WeightsCommand::Import(a) => import(a),
        WeightsCommand::Info(a) => info(a),
    }
}

fn import(a: ImportArgs) -> Result<()> {
    let arch = Arch::parse(&a.arch)?;
    let num_classes = match (arch, a.classes) {
        (Arch::Ssp, Some(c)) => c,
        (Arch::Ssp, None) if !a.class_names.is_empty() => a.class_names.len(),
        (Arch::Ssp, None) => DEFAULT_NUM_CLASSES,
        (_, Some(c)) if c > 0 => bail!("--classes is only for --arch ssp"),
        _ => 0,
    };
    if !a.class_names.is_empty() && a.class_names.len() != num_classes {
        bail!(
            "--class-names lists {} names but there are {num_classes} classes",
            a.class_names.len()
        );
    }
    let ctx = || format!("cannot import {}", a.input.display());
    let mut w = match a.from {
        FromFormat::Gguf => {
            if arch != Arch::SpV1 {
                bail!(
                    "GGUF import holds Magic Leap's sp-v1 only, not {}",
                    arch.name()
                );
            }
            weights::import_gguf(&a.input).with_context(ctx)?
        }
        FromFormat::Safetensors => {
            weights::read_safetensors(&a.input, Some(arch)).with_context(ctx)?
        }
        FromFormat::PthStateDict => {
            ssp_features::pth::import_state_dict(&a.input, arch, num_classes).with_context(ctx)?
        }
    };
    if w.meta.arch == Arch::Ssp && w.meta.num_classes != num_classes {
        bail!(
            "{} has {} classes but --classes says {num_classes}",
            a.input.display(),
            w.meta.num_classes
        );
    }
    w.meta = WeightMeta {
        arch,
        num_classes,
        class_names: if a.class_names.is_empty() {
            w.meta.class_names
        } else {
            a.class_names
        },
        recipe_hash: a.recipe_hash.or(w.meta.recipe_hash),
        source: if w.meta.source.is_empty() {
            format!("import of {}", a.input.display())
        } else {
            w.meta.source
        },
    };
    weights::write_safetensors(&a.out, &w)
        .with_context(|| format!("cannot write {}", a.out.display()))?;
    println!(
        "wrote {} ({}, {} tensors, {} parameters)",
        a.out.display(),
        arch.name(),
        w.tensors.len(),
        w.num_values()
    );
    Ok(())
}

fn info(a: InfoArgs) -> Result<()> {
    let ctx = || format!("cannot read weights {}", a.file.display());
    let w = weights::read_weights(&a.file, None).with_context(ctx)?;
    let meta_map = match weights::WeightFormat::of(&a.file) {
        weights::WeightFormat::Gguf => Default::default(),
        weights::WeightFormat::Safetensors => {
            weights::read_safetensors_metadata(&a.file).with_context(ctx)?
        }
    };
    if a.json {
        let tensors: Vec<_> = w
            .tensors
            .iter()
            .map(|t| serde_json::json!({"name": t.name, "shape": t.shape}))
            .collect();
        let v = serde_json::json!({
            "file": a.file.display().to_string(),
            "arch": w.meta.arch.name(),
            "num_classes": w.meta.num_classes,
            "class_names": w.meta.class_names,
            "recipe_hash": w.meta.recipe_hash,
            "source": w.meta.source,
            "parameters": w.num_values(),
            "metadata": meta_map,
            "tensors": tensors,
        });
        println!("{}", serde_json::to_string_pretty(&v)?);
        return Ok(());
    }
    println!("file:        {}", a.file.display());
    println!("arch:        {}", w.meta.arch.name());
    println!(
        "classes:     {} {:?}",
        w.meta.num_classes, w.meta.class_names
    );
    println!(
        "recipe hash: {}",
        w.meta.recipe_hash.as_deref().unwrap_or("none")
    );
    println!("source:      {}", w.meta.source);
    println!("tensors:     {}", w.tensors.len());
    println!("parameters:  {}", w.num_values());
    for t in &w.tensors {
        println!("  {:<28} {:?}", t.name, t.shape);
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn import_gguf_then_info_and_errors() {
        let gguf = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../../shared/data/weights/superpoint_v1/superpoint.gguf");
        if !gguf.exists() {
            eprintln!("skipping: {} is missing", gguf.display());
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("sp.safetensors");
        run(WeightsCommand::Import(ImportArgs {
            from: FromFormat::Gguf,
            input: gguf.clone(),
            arch: "sp-v1".into(),
            out: out.clone(),
            classes: None,
            class_names: Vec::new(),
            recipe_hash: Some("abc123".into()),
        }))
        .unwrap();
        let meta = weights::read_safetensors_metadata(&out).unwrap();
        assert_eq!(meta["arch"], "sp-v1");
        assert_eq!(meta["recipe_hash"], "abc123");
        run(WeightsCommand::Info(InfoArgs {
            file: out.clone(),
            json: true,
        }))
        .unwrap();
        // Another architecture, and GGUF for a non-sp-v1 architecture: errors.
        let e = run(WeightsCommand::Import(ImportArgs {
            from: FromFormat::Safetensors,
            input: out.clone(),
            arch: "ssp".into(),
            out: dir.path().join("x.safetensors"),
            classes: None,
            class_names: Vec::new(),
            recipe_hash: None,
        }))
        .unwrap_err();
        assert!(format!("{e:#}").contains("not ssp"), "{e:#}");
        let e = run(WeightsCommand::Import(ImportArgs {
            from: FromFormat::Gguf,
            input: gguf,
            arch: "sp".into(),
            out: dir.path().join("y.safetensors"),
            classes: None,
            class_names: Vec::new(),
            recipe_hash: None,
        }))
        .unwrap_err();
        assert!(format!("{e:#}").contains("sp-v1"), "{e:#}");
    }
}
