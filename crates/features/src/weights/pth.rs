//! Import of PyTorch `torch.save(model.state_dict())` files (no Python, no libtorch needed).
//!
//! Such a file is a zip archive `NAME/data.pkl` + `NAME/data/KEY` (one raw little-endian storage
//! per key). `data.pkl` is a pickle (protocol 2) of an `OrderedDict` name -> tensor, where each
//! tensor is `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)` and each
//! storage a persistent id `('storage', torch.FloatStorage, KEY, location, numel)`. This module
//! interprets the small subset of pickle opcodes that these files use, gathers every tensor from
//! its storage by its strides, and converts F32/F16/BF16 (F64 too) to f32. Checkpoints that wrap
//! the state dict (`{"state_dict": ...}`, `{"model_state_dict": ...}`) are unwrapped; names are
//! mapped with [`crate::weights::map_state_dict_name`]; integer buffers
//! (`num_batches_tracked`) are skipped.

use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

use crate::error::{FeatureError, Result};
use crate::weights::gguf::f16_to_f32;
use crate::weights::{map_state_dict_name, Arch, NamedTensor, WeightMeta, WeightSet};

/// Bound on pickle memo/stack growth and storage sizes, to reject garbage.
const MAX_ITEMS: usize = 1 << 24;

#[derive(Debug, Clone)]
enum Val {
    None,
    Bool,
    Int(i64),
    Float,
    Str(String),
    Tuple(Vec<Val>),
    List(Vec<Val>),
    Dict(Vec<(Val, Val)>),
    Global(String),
    Storage {
        key: String,
        dtype: String,
    },
    Tensor {
        key: String,
        dtype: String,
        offset: usize,
        size: Vec<usize>,
        stride: Vec<usize>,
    },
    Mark,
    Opaque,
}

fn err(path: &Path, offset: usize, reason: impl Into<String>) -> FeatureError {
    FeatureError::WeightsFormat {
        path: path.to_path_buf(),
        format: "pth-state-dict",
        offset: offset as u64,
        reason: reason.into(),
    }
}

fn ints(v: &Val) -> Option<Vec<usize>> {
    match v {
        Val::Tuple(t) | Val::List(t) => t
            .iter()
            .map(|x| match x {
                Val::Int(i) if *i >= 0 => Some(*i as usize),
                _ => None,
            })
            .collect(),
        _ => None,
    }
}

/// Runs the pickle program and returns the top-level object.
fn unpickle(path: &Path, b: &[u8]) -> Result<Val> {
    let mut stack: Vec<Val> = Vec::new();
    let mut memo: HashMap<u32, Val> = HashMap::new();
    let mut pos = 0usize;
    let take = |pos: &mut usize, n: usize| -> Result<&[u8]> {
        let end = pos
            .checked_add(n)
            .filter(|&e| e <= b.len())
            .ok_or_else(|| err(path, *pos, "truncated pickle"))?;
        let s = &b[*pos..end];
        *pos = end;
        Ok(s)
    };
    let u32le = |s: &[u8]| u32::from_le_bytes([s[0], s[1], s[2], s[3]]);
    let pop = |stack: &mut Vec<Val>, at: usize| {
        stack
            .pop()
            .ok_or_else(|| err(path, at, "pickle stack underflow"))
    };
    let pop_mark = |stack: &mut Vec<Val>, at: usize| -> Result<Vec<Val>> {
        let m = stack
            .iter()
            .rposition(|v| matches!(v, Val::Mark))
            .ok_or_else(|| err(path, at, "pickle MARK missing"))?;
        let items = stack.split_off(m + 1);
        stack.pop();
        Ok(items)
    };
    loop {
        let at = pos;
        let op = take(&mut pos, 1)?[0];
        match op {
            0x80 => {
                take(&mut pos, 1)?;
            }
            0x95 => {
                take(&mut pos, 8)?;
            }
            b'}' => stack.push(Val::Dict(Vec::new())),
            b']' => stack.push(Val::List(Vec::new())),
            b')' => stack.push(Val::Tuple(Vec::new())),
            b'(' => stack.push(Val::Mark),
            b'N' => stack.push(Val::None),
            0x88 => stack.push(Val::Bool),
            0x89 => stack.push(Val::Bool),
            b'K' => stack.push(Val::Int(i64::from(take(&mut pos, 1)?[0]))),
            b'M' => {
                let s = take(&mut pos, 2)?;
                stack.push(Val::Int(i64::from(u16::from_le_bytes([s[0], s[1]]))));
            }
            b'J' => {
                let s = take(&mut pos, 4)?;
                stack.push(Val::Int(i64::from(i32::from_le_bytes([
                    s[0], s[1], s[2], s[3],
                ]))));
            }
            0x8a => {
                let n = take(&mut pos, 1)?[0] as usize;
                let s = take(&mut pos, n)?;
                if n > 8 {
                    return Err(err(path, at, "pickle LONG1 wider than 64 bits"));
                }
                let mut v: i64 = 0;
                for (i, &byte) in s.iter().enumerate() {
                    v |= i64::from(byte) << (8 * i);
                }
                if n > 0 && n < 8 && s[n - 1] & 0x80 != 0 {
                    v -= 1i64 << (8 * n);
                }
                stack.push(Val::Int(v));
            }
            b'G' => {
                take(&mut pos, 8)?;
                stack.push(Val::Float);
            }
            b'X' | b'T' => {
                let n = u32le(take(&mut pos, 4)?) as usize;
                let s = take(&mut pos, n)?;
                stack.push(Val::Str(String::from_utf8_lossy(s).into_owned()));
            }
            0x8c | b'U' => {
                let n = take(&mut pos, 1)?[0] as usize;
                let s = take(&mut pos, n)?;
                stack.push(Val::Str(String::from_utf8_lossy(s).into_owned()));
            }
            b'c' => {
                let line = |pos: &mut usize| -> Result<String> {
                    let start = *pos;
                    let end = b[start..]
                        .iter()
                        .position(|&c| c == b'\n')
                        .ok_or_else(|| err(path, start, "unterminated GLOBAL"))?;
                    *pos = start + end + 1;
                    Ok(String::from_utf8_lossy(&b[start..start + end]).into_owned())
                };
                let module = line(&mut pos)?;
                let name = line(&mut pos)?;
                stack.push(Val::Global(format!("{module}.{name}")));
            }
            0x93 => {
                let name = pop(&mut stack, at)?;
                let module = pop(&mut stack, at)?;
                match (module, name) {
                    (Val::Str(m), Val::Str(n)) => stack.push(Val::Global(format!("{m}.{n}"))),
                    _ => return Err(err(path, at, "STACK_GLOBAL of non-strings")),
                }
            }
            b'q' => {
                let k = u32::from(take(&mut pos, 1)?[0]);
                let top = stack
                    .last()
                    .cloned()
                    .ok_or_else(|| err(path, at, "BINPUT on empty stack"))?;
                memo.insert(k, top);
            }
            b'r' => {
                let k = u32le(take(&mut pos, 4)?);
                let top = stack
                    .last()
                    .cloned()
                    .ok_or_else(|| err(path, at, "BINPUT on empty stack"))?;
                memo.insert(k, top);
            }
            0x94 => {
                let k = memo.len() as u32;
                let top = stack
                    .last()
                    .cloned()
                    .ok_or_else(|| err(path, at, "MEMOIZE on empty stack"))?;
                memo.insert(k, top);
            }
            b'h' | b'j' => {
                let k = if op == b'h' {
                    u32::from(take(&mut pos, 1)?[0])
                } else {
                    u32le(take(&mut pos, 4)?)
                };
                let v = memo
                    .get(&k)
                    .cloned()
                    .ok_or_else(|| err(path, at, format!("memo {k} missing")))?;
                stack.push(v);
            }
            b't' => {
                let items = pop_mark(&mut stack, at)?;
                stack.push(Val::Tuple(items));
            }
            b'l' => {
                let items = pop_mark(&mut stack, at)?;
                stack.push(Val::List(items));
            }
            b'd' => {
                let items = pop_mark(&mut stack, at)?;
                let mut d = Vec::new();
                for kv in items.chunks(2) {
                    if let [k, v] = kv {
                        d.push((k.clone(), v.clone()));
                    }
                }
                stack.push(Val::Dict(d));
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                if stack.len() < n {
                    return Err(err(path, at, "pickle stack underflow"));
                }
                let items = stack.split_off(stack.len() - n);
                stack.push(Val::Tuple(items));
            }
            b'a' => {
                let v = pop(&mut stack, at)?;
                if let Some(Val::List(l)) = stack.last_mut() {
                    l.push(v);
                }
            }
            b'e' => {
                let items = pop_mark(&mut stack, at)?;
                if let Some(Val::List(l)) = stack.last_mut() {
                    l.extend(items);
                }
            }
            b's' => {
                let v = pop(&mut stack, at)?;
                let k = pop(&mut stack, at)?;
                if let Some(Val::Dict(d)) = stack.last_mut() {
                    d.push((k, v));
                }
            }
            b'u' => {
                let items = pop_mark(&mut stack, at)?;
                if let Some(Val::Dict(d)) = stack.last_mut() {
                    for kv in items.chunks(2) {
                        if let [k, v] = kv {
                            d.push((k.clone(), v.clone()));
                        }
                    }
                }
            }
            b'b' => {
                // BUILD: object state (e.g. the state dict's `_metadata`) carries no tensors.
                pop(&mut stack, at)?;
            }
            b'Q' => {
                let pid = pop(&mut stack, at)?;
                let v = match pid {
                    Val::Tuple(t) if t.len() >= 3 => match (&t[0], &t[1], &t[2]) {
                        (Val::Str(tag), Val::Global(g), Val::Str(key)) if tag == "storage" => {
                            Val::Storage {
                                key: key.clone(),
                                dtype: g.rsplit('.').next().unwrap_or_default().to_string(),
                            }
                        }
                        _ => Val::Opaque,
                    },
                    _ => Val::Opaque,
                };
                stack.push(v);
            }
            b'R' | 0x81 => {
                let args = pop(&mut stack, at)?;
                let callable = pop(&mut stack, at)?;
                let v = match (callable, args) {
                    (Val::Global(g), Val::Tuple(a))
                        if g == "torch._utils._rebuild_tensor_v2"
                            || g == "torch._utils._rebuild_tensor" =>
                    {
                        match (
                            a.first(),
                            a.get(1),
                            a.get(2).and_then(ints),
                            a.get(3).and_then(ints),
                        ) {
                            (
                                Some(Val::Storage { key, dtype }),
                                Some(Val::Int(off)),
                                Some(size),
                                Some(stride),
                            ) => Val::Tensor {
                                key: key.clone(),
                                dtype: dtype.clone(),
                                offset: (*off).max(0) as usize,
                                size,
                                stride,
                            },
                            _ => return Err(err(path, at, "malformed _rebuild_tensor arguments")),
                        }
                    }
                    (Val::Global(g), Val::Tuple(a)) if g == "torch._utils._rebuild_parameter" => {
                        a.into_iter().next().unwrap_or(Val::None)
                    }
                    (Val::Global(g), _) if g == "collections.OrderedDict" => Val::Dict(Vec::new()),
                    _ => Val::Opaque,
                };
                stack.push(v);
            }
            b'.' => return pop(&mut stack, at),
            other => {
                return Err(err(
                    path,
                    at,
                    format!("unsupported pickle opcode 0x{other:02x}"),
                ))
            }
        }
        if stack.len() > MAX_ITEMS || memo.len() > MAX_ITEMS {
            return Err(err(path, at, "pickle too large"));
        }
    }
}

/// Reads every tensor of a `torch.save` state dict (names as stored, not mapped).
pub fn read_state_dict(path: &Path) -> Result<Vec<NamedTensor>> {
    // Read at once: the archive's directory search seeks backwards from the end, which on an
    // unbuffered file is a system call per step (a mutated 40 kB file took tens of ms).
    let bytes = std::fs::read(path).map_err(|e| FeatureError::Io {
        path: path.to_path_buf(),
        err: e,
    })?;
    let mut zip = zip::ZipArchive::new(std::io::Cursor::new(bytes))
        .map_err(|e| err(path, 0, format!("not a torch.save zip archive: {e}")))?;
    let names: Vec<String> = zip.file_names().map(str::to_string).collect();
    let pkl = names
        .iter()
        .find(|n| n.ends_with("/data.pkl") || n.as_str() == "data.pkl")
        .cloned()
        .ok_or_else(|| {
            err(
                path,
                0,
                "no data.pkl in the archive (legacy, non-zip torch.save files are not supported)",
            )
        })?;
    let prefix = pkl.trim_end_matches("data.pkl").to_string();
    let mut read_entry = |name: &str| -> Result<Vec<u8>> {
        let mut f = zip
            .by_name(name)
            .map_err(|e| err(path, 0, format!("entry {name}: {e}")))?;
        let mut v = Vec::new();
        f.read_to_end(&mut v)
            .map_err(|e| err(path, 0, format!("entry {name}: {e}")))?;
        Ok(v)
    };
    let top = unpickle(path, &read_entry(&pkl)?)?;
    let mut dict = match top {
        Val::Dict(d) => d,
        _ => return Err(err(path, 0, "the pickle is not a dict of tensors")),
    };
    // Unwrap checkpoints.
    for wrapper in ["state_dict", "model_state_dict", "model"] {
        let inner = dict.iter().find_map(|(k, v)| match (k, v) {
            (Val::Str(s), Val::Dict(d)) if s == wrapper => Some(d.clone()),
            _ => None,
        });
        if let Some(d) = inner {
            dict = d;
            break;
        }
    }
    let mut storages: HashMap<String, Vec<u8>> = HashMap::new();
    let mut out = Vec::new();
    for (k, v) in dict {
        let (
            Val::Str(name),
            Val::Tensor {
                key,
                dtype,
                offset,
                size,
                stride,
            },
        ) = (k, v)
        else {
            continue;
        };
        let elem = match dtype.as_str() {
            "FloatStorage" => 4,
            "HalfStorage" | "BFloat16Storage" => 2,
            "DoubleStorage" => 8,
            // Integer buffers (num_batches_tracked) carry no weights.
            _ => continue,
        };
        if !storages.contains_key(&key) {
            let bytes = read_entry(&format!("{prefix}data/{key}"))?;
            storages.insert(key.clone(), bytes);
        }
        let raw = &storages[&key];
        let n_elems = raw.len() / elem;
        let count: usize = size.iter().product();
        if size.len() != stride.len() || count > MAX_ITEMS {
            return Err(err(
                path,
                0,
                format!("tensor `{name}`: size {size:?} / stride {stride:?}"),
            ));
        }
        let mut data = Vec::with_capacity(count);
        let mut idx = vec![0usize; size.len()];
        for _ in 0..count {
            let e = offset + idx.iter().zip(&stride).map(|(i, s)| i * s).sum::<usize>();
            if e >= n_elems {
                return Err(err(
                    path,
                    0,
                    format!("tensor `{name}` reads past its storage ({e} >= {n_elems})"),
                ));
            }
            let s = &raw[e * elem..(e + 1) * elem];
            data.push(match dtype.as_str() {
                "FloatStorage" => f32::from_le_bytes([s[0], s[1], s[2], s[3]]),
                "HalfStorage" => f16_to_f32(u16::from_le_bytes([s[0], s[1]])),
                "BFloat16Storage" => {
                    f32::from_bits(u32::from(u16::from_le_bytes([s[0], s[1]])) << 16)
                }
                _ => f64::from_le_bytes([s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7]]) as f32,
            });
            for d in (0..idx.len()).rev() {
                idx[d] += 1;
                if idx[d] < size[d] {
                    break;
                }
                idx[d] = 0;
            }
        }
        out.push(NamedTensor {
            name,
            shape: size,
            data,
        });
    }
    Ok(out)
}

/// Imports a PyTorch state dict as checked weights of `arch`.
pub fn import_state_dict(path: &Path, arch: Arch, num_classes: usize) -> Result<WeightSet> {
    let tensors = read_state_dict(path)?
        .into_iter()
        .filter(|t| !t.name.ends_with("num_batches_tracked"))
        .map(|mut t| {
            t.name = map_state_dict_name(&t.name);
            t
        })
        .collect();
    let meta = WeightMeta {
        arch,
        num_classes: if arch == Arch::Ssp { num_classes } else { 0 },
        class_names: Vec::new(),
        recipe_hash: None,
        source: format!("PyTorch state dict {}", path.display()),
    };
    WeightSet::checked(path, meta, tensors)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Writes `ssp_testdata::fixtures::torch_state_dict` (a `torch.save` of
    /// `{"conv1a.weight": arange(6).view(2, 3).t()}`).
    fn fake_state_dict(path: &Path) {
        std::fs::write(path, ssp_testdata::fixtures::torch_state_dict()).unwrap();
    }

    #[test]
    fn reads_a_strided_tensor_and_checks_the_architecture() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("sd.pth");
        fake_state_dict(&p);
        let t = read_state_dict(&p).unwrap();
        assert_eq!(t.len(), 1);
        assert_eq!(t[0].name, "conv1a.weight");
        assert_eq!(t[0].shape, vec![3, 2]);
        // Transposed view of 0..6 laid out as 2x3: rows (0, 3), (1, 4), (2, 5).
        assert_eq!(t[0].data, vec![0.0, 3.0, 1.0, 4.0, 2.0, 5.0]);
        let e = import_state_dict(&p, Arch::SpV1, 0)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("conv1a.weight") && e.contains("[3, 2]") && e.contains("[64, 1, 3, 3]"),
            "{e}"
        );
        std::fs::write(&p, b"PK\x03\x04garbage").unwrap();
        assert!(read_state_dict(&p)
            .unwrap_err()
            .to_string()
            .contains("sd.pth"));
    }
}
