//! Atomic training checkpoints.
//!
//! One safetensors file holds every tensor of the run (network variables `model/…`, including
//! BatchNorm running statistics; Adam moments `adam_m/…`, `adam_v/…`; task parameters
//! `task/…`), all as f32, and a JSON metadata entry `state` ([`CheckpointState`]: step, seed,
//! Adam step count, recipe hash, balancing state such as the tensioner history). The random state
//! is the pair (seed, step): batches are pure functions of it (see [`crate::data`]).
//!
//! Atomicity: the file is written to `NAME.tmp` in the same folder, flushed and `fsync`ed, then
//! renamed over `NAME` (rename is atomic on POSIX file systems) and the folder is `fsync`ed. A
//! process killed at any point leaves either the previous complete checkpoint or the new one;
//! a stale `NAME.tmp` is ignored and overwritten by the next save.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use crate::error::{io_err, Result, TrainError};

/// Metadata key of the state JSON.
const STATE_KEY: &str = "state";
/// Format tag.
pub const CHECKPOINT_FORMAT: &str = "ssp-train-checkpoint-1";
/// Test hook: milliseconds to sleep half-way through writing the temporary file.
pub const PAUSE_ENV: &str = "SSP_TRAIN_CKPT_PAUSE_MS";

/// Scalar state of a run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CheckpointState {
    /// Format tag.
    pub format: String,
    /// Steps completed.
    pub step: u64,
    /// Run seed.
    pub seed: u64,
    /// Adam step count.
    pub adam_t: u64,
    /// Hash of the recipe the run was started with.
    pub recipe_hash: String,
    /// Stage-specific state (e.g. tensioner history).
    pub extra: serde_json::Value,
}

/// Path of the temporary file of `path`.
pub fn temp_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".tmp");
    PathBuf::from(s)
}

fn to_f32_bytes(t: &Tensor) -> Result<(Vec<usize>, Vec<u8>)> {
    let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
    let flat = t
        .detach()
        .to_kind(Kind::Float)
        .to_device(tch::Device::Cpu)
        .contiguous()
        .flatten(0, -1);
    let v = Vec::<f32>::try_from(&flat)?;
    Ok((shape, v.iter().flat_map(|x| x.to_le_bytes()).collect()))
}

/// Writes `tensors` and `state` to `path` atomically.
pub fn save(path: &Path, tensors: &[(String, Tensor)], state: &CheckpointState) -> Result<()> {
    let mut owned = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let (shape, bytes) = to_f32_bytes(t)?;
        owned.push((name.clone(), shape, bytes));
    }
    let views: Vec<(String, TensorView<'_>)> = owned
        .iter()
        .map(|(n, s, b)| {
            TensorView::new(Dtype::F32, s.clone(), b)
                .map(|v| (n.clone(), v))
                .map_err(|e| TrainError::Checkpoint {
                    path: path.to_path_buf(),
                    reason: format!("tensor {n}: {e}"),
                })
        })
        .collect::<Result<_>>()?;
    let json = serde_json::to_string(state).map_err(|e| TrainError::Checkpoint {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    let meta: HashMap<String, String> = [(STATE_KEY.to_string(), json)].into();
    let bytes = safetensors::serialize(views, &Some(meta)).map_err(|e| TrainError::Checkpoint {
        path: path.to_path_buf(),
        reason: e.to_string(),
    })?;
    let tmp = temp_path(path);
    {
        let mut f = std::fs::File::create(&tmp).map_err(io_err(&tmp))?;
        let half = bytes.len() / 2;
        f.write_all(&bytes[..half]).map_err(io_err(&tmp))?;
        if let Some(ms) = std::env::var(PAUSE_ENV)
            .ok()
            .and_then(|v| v.parse::<u64>().ok())
        {
            f.flush().map_err(io_err(&tmp))?;
            std::thread::sleep(std::time::Duration::from_millis(ms));
        }
        f.write_all(&bytes[half..]).map_err(io_err(&tmp))?;
        f.sync_all().map_err(io_err(&tmp))?;
    }
    std::fs::rename(&tmp, path).map_err(io_err(path))?;
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// A loaded checkpoint.
#[derive(Debug)]
pub struct Loaded {
    /// Tensors by name (CPU, f32).
    pub tensors: HashMap<String, Tensor>,
    /// State.
    pub state: CheckpointState,
}

/// Reads a checkpoint.
pub fn load(path: &Path) -> Result<Loaded> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    let bad = |reason: String| TrainError::Checkpoint {
        path: path.to_path_buf(),
        reason,
    };
    let (_, meta) =
        safetensors::SafeTensors::read_metadata(&bytes).map_err(|e| bad(e.to_string()))?;
    let json = meta
        .metadata()
        .as_ref()
        .and_then(|m| m.get(STATE_KEY))
        .ok_or_else(|| bad("no `state` metadata".into()))?;
    let state: CheckpointState =
        serde_json::from_str(json).map_err(|e| bad(format!("state: {e}")))?;
    if state.format != CHECKPOINT_FORMAT {
        return Err(bad(format!(
            "format `{}`, expected `{CHECKPOINT_FORMAT}`",
            state.format
        )));
    }
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| bad(e.to_string()))?;
    let mut tensors = HashMap::new();
    for (name, view) in st.tensors() {
        if view.dtype() != Dtype::F32 {
            return Err(bad(format!(
                "tensor {name} has dtype {:?}, expected F32",
                view.dtype()
            )));
        }
        let data: Vec<f32> = view
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
        tensors.insert(name, Tensor::from_slice(&data).reshape(&shape));
    }
    Ok(Loaded { tensors, state })
}

/// Copies `src` into the variable `dst` after checking its shape.
pub fn restore_into(path: &Path, name: &str, dst: &Tensor, src: Option<&Tensor>) -> Result<()> {
    let Some(src) = src else {
        return Err(TrainError::Checkpoint {
            path: path.to_path_buf(),
            reason: format!("tensor {name} is missing"),
        });
    };
    if src.size() != dst.size() {
        return Err(TrainError::Checkpoint {
            path: path.to_path_buf(),
            reason: format!(
                "tensor {name} has shape {:?}, the run expects {:?}",
                src.size(),
                dst.size()
            ),
        });
    }
    tch::no_grad(|| -> Result<()> {
        let mut d = dst.shallow_clone();
        d.f_copy_(&src.to_kind(dst.kind()).to_device(dst.device()))?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_stale_temp_is_ignored() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ckpt.safetensors");
        let t = Tensor::from_slice(&[1.0f32, 2.0, 3.0, 4.0]).view([2, 2]);
        let st = CheckpointState {
            format: CHECKPOINT_FORMAT.into(),
            step: 42,
            seed: 7,
            adam_t: 42,
            recipe_hash: "abc".into(),
            extra: serde_json::json!({"k": 1}),
        };
        std::fs::write(temp_path(&path), b"garbage from a killed writer").unwrap();
        save(&path, &[("model/w".into(), t.shallow_clone())], &st).unwrap();
        let l = load(&path).unwrap();
        assert_eq!(l.state, st);
        assert_eq!(l.tensors["model/w"], t);
        assert!(!temp_path(&path).exists());
        // A truncated file is a clear error, not a panic.
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        let e = load(&path).unwrap_err().to_string();
        assert!(e.contains("bad checkpoint"), "{e}");
    }
}
