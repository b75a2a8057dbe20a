//! A small reader of GGUF v3 files (the llama.cpp/ggml container), enough to import Magic Leap's
//! SuperPoint weights.
//!
//! Layout (little endian): magic `"GGUF"`, `u32` version (3), `u64` tensor count, `u64`
//! metadata count; metadata pairs (`string` key, `u32` value type, value); tensor infos
//! (`string` name, `u32` number of dimensions, `u64` dims `ne[0..n]` with `ne[0]` the fastest
//! varying, `u32` ggml type, `u64` offset into the data section); the data section starts at the
//! next multiple of `general.alignment` (default 32). Strings are a `u64` length and UTF-8 bytes.
//! The row-major ("numpy") shape of a tensor is the dims reversed. Supported tensor types: F32
//! (0) and F16 (1, IEEE binary16, converted to f32 exactly).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{FeatureError, Result};

const MAGIC: &[u8; 4] = b"GGUF";
const SUPPORTED_VERSION: u32 = 3;
const DEFAULT_ALIGNMENT: u64 = 32;
const GGML_TYPE_F32: u32 = 0;
const GGML_TYPE_F16: u32 = 1;
/// Upper bound on dimensions, strings and counts, to reject garbage before allocating.
const MAX_DIMS: u32 = 8;
const MAX_STRING: u64 = 1 << 20;
const MAX_COUNT: u64 = 1 << 24;

/// A metadata value.
#[derive(Debug, Clone, PartialEq)]
pub enum GgufValue {
    /// Any integer type.
    Int(i64),
    /// `u64` values that do not fit `i64`.
    UInt(u64),
    /// f32 or f64.
    Float(f64),
    /// Boolean.
    Bool(bool),
    /// UTF-8 string.
    Str(String),
    /// Array of values.
    Array(Vec<GgufValue>),
}

/// One tensor, converted to f32.
#[derive(Debug, Clone, PartialEq)]
pub struct GgufTensor {
    /// Tensor name.
    pub name: String,
    /// Row-major shape (GGUF dims reversed).
    pub shape: Vec<usize>,
    /// Values, row-major.
    pub data: Vec<f32>,
}

/// A parsed GGUF file.
#[derive(Debug, Clone, PartialEq)]
pub struct GgufFile {
    /// Format version.
    pub version: u32,
    /// Metadata key/value pairs.
    pub metadata: BTreeMap<String, GgufValue>,
    /// Tensors in file order.
    pub tensors: Vec<GgufTensor>,
}

/// Converts an IEEE 754 binary16 value to f32 (exact).
pub fn f16_to_f32(h: u16) -> f32 {
    let sign = u32::from(h >> 15) << 31;
    let exp = u32::from((h >> 10) & 0x1F);
    let frac = u32::from(h & 0x3FF);
    let bits = match (exp, frac) {
        (0, 0) => sign,
        (0, f) => {
            // Subnormal: value = f * 2^-24.
            let v = f as f32 * (-24f32).exp2();
            return if sign != 0 { -v } else { v };
        }
        (0x1F, 0) => sign | 0x7F80_0000,
        (0x1F, f) => sign | 0x7F80_0000 | (f << 13),
        (e, f) => sign | ((e + 127 - 15) << 23) | (f << 13),
    };
    f32::from_bits(bits)
}

struct Cursor<'a> {
    path: &'a Path,
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Cursor<'a> {
    fn err(&self, reason: impl Into<String>) -> FeatureError {
        FeatureError::WeightsFormat {
            path: self.path.to_path_buf(),
            format: "GGUF",
            offset: self.pos as u64,
            reason: reason.into(),
        }
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.bytes.len())
            .ok_or_else(|| self.err(format!("truncated: need {n} more bytes")))?;
        let s = &self.bytes[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N]> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }

    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.array()?))
    }

    fn count(&mut self, what: &str) -> Result<u64> {
        let n = self.u64()?;
        if n > MAX_COUNT {
            return Err(self.err(format!("implausible {what} count {n}")));
        }
        Ok(n)
    }

    fn string(&mut self) -> Result<String> {
        let n = self.u64()?;
        if n > MAX_STRING {
            return Err(self.err(format!("implausible string length {n}")));
        }
        let b = self.take(n as usize)?;
        String::from_utf8(b.to_vec()).map_err(|_| self.err("string is not UTF-8"))
    }

    fn value(&mut self, ty: u32, depth: u32) -> Result<GgufValue> {
        Ok(match ty {
            0 => GgufValue::Int(i64::from(self.array::<1>()?[0])),
            1 => GgufValue::Int(i64::from(i8::from_le_bytes(self.array()?))),
            2 => GgufValue::Int(i64::from(u16::from_le_bytes(self.array()?))),
            3 => GgufValue::Int(i64::from(i16::from_le_bytes(self.array()?))),
            4 => GgufValue::Int(i64::from(self.u32()?)),
            5 => GgufValue::Int(i64::from(i32::from_le_bytes(self.array()?))),
            6 => GgufValue::Float(f64::from(f32::from_le_bytes(self.array()?))),
            7 => GgufValue::Bool(self.array::<1>()?[0] != 0),
            8 => GgufValue::Str(self.string()?),
            9 => {
                if depth > 2 {
                    return Err(self.err("nested arrays too deep"));
                }
                let ety = self.u32()?;
                let n = self.count("array")?;
                let mut v = Vec::with_capacity(n as usize);
                for _ in 0..n {
                    v.push(self.value(ety, depth + 1)?);
                }
                GgufValue::Array(v)
            }
            10 => {
                let u = self.u64()?;
                i64::try_from(u).map_or(GgufValue::UInt(u), GgufValue::Int)
            }
            11 => GgufValue::Int(i64::from_le_bytes(self.array()?)),
            12 => GgufValue::Float(f64::from_le_bytes(self.array()?)),
            t => return Err(self.err(format!("unknown metadata value type {t}"))),
        })
    }
}

/// Parses GGUF bytes (`path` is only used in error messages).
pub fn parse(path: &Path, bytes: &[u8]) -> Result<GgufFile> {
    let mut c = Cursor {
        path,
        bytes,
        pos: 0,
    };
    if c.take(4)? != MAGIC {
        c.pos = 0;
        return Err(c.err("not a GGUF file (bad magic)"));
    }
    let version = c.u32()?;
    if version != SUPPORTED_VERSION {
        return Err(c.err(format!("unsupported GGUF version {version} (need 3)")));
    }
    let n_tensors = c.count("tensor")?;
    let n_kv = c.count("metadata")?;
    let mut metadata = BTreeMap::new();
    for _ in 0..n_kv {
        let key = c.string()?;
        let ty = c.u32()?;
        let v = c.value(ty, 0)?;
        metadata.insert(key, v);
    }
    let alignment = match metadata.get("general.alignment") {
        Some(GgufValue::Int(a)) if *a > 0 => *a as u64,
        Some(_) => return Err(c.err("general.alignment is not a positive integer")),
        None => DEFAULT_ALIGNMENT,
    };
    struct Info {
        name: String,
        dims: Vec<u64>,
        ty: u32,
        offset: u64,
        at: usize,
    }
    let mut infos = Vec::with_capacity(n_tensors as usize);
    for _ in 0..n_tensors {
        let at = c.pos;
        let name = c.string()?;
        let nd = c.u32()?;
        if nd == 0 || nd > MAX_DIMS {
            return Err(c.err(format!("tensor `{name}` has {nd} dimensions")));
        }
        let mut dims = Vec::with_capacity(nd as usize);
        for _ in 0..nd {
            dims.push(c.u64()?);
        }
        let ty = c.u32()?;
        let offset = c.u64()?;
        infos.push(Info {
            name,
            dims,
            ty,
            offset,
            at,
        });
    }
    let data_start = (c.pos as u64).div_ceil(alignment) * alignment;
    let mut tensors = Vec::with_capacity(infos.len());
    for info in infos {
        c.pos = info.at;
        let count = info
            .dims
            .iter()
            .try_fold(1u64, |a, &d| a.checked_mul(d))
            .filter(|&n| n <= MAX_COUNT * 16)
            .ok_or_else(|| {
                c.err(format!(
                    "tensor `{}` dims {:?} too large",
                    info.name, info.dims
                ))
            })? as usize;
        let elem = match info.ty {
            GGML_TYPE_F32 => 4,
            GGML_TYPE_F16 => 2,
            t => {
                return Err(c.err(format!(
                    "tensor `{}` has ggml type {t}; only F32 (0) and F16 (1) are supported",
                    info.name
                )))
            }
        };
        let start = data_start
            .checked_add(info.offset)
            .ok_or_else(|| c.err("tensor offset overflows"))?;
        c.pos = usize::try_from(start).map_err(|_| c.err("tensor offset overflows"))?;
        if c.pos > bytes.len() {
            return Err(c.err(format!(
                "truncated: tensor `{}` starts at byte {start} beyond the end ({})",
                info.name,
                bytes.len()
            )));
        }
        let raw = c.take(count * elem).map_err(|_| {
            c.err(format!(
                "truncated: tensor `{}` needs {} bytes from byte {start}, file has {}",
                info.name,
                count * elem,
                bytes.len()
            ))
        })?;
        let data: Vec<f32> = if info.ty == GGML_TYPE_F32 {
            raw.chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect()
        } else {
            raw.chunks_exact(2)
                .map(|b| f16_to_f32(u16::from_le_bytes([b[0], b[1]])))
                .collect()
        };
        tensors.push(GgufTensor {
            name: info.name,
            shape: info.dims.iter().rev().map(|&d| d as usize).collect(),
            data,
        });
    }
    Ok(GgufFile {
        version,
        metadata,
        tensors,
    })
}

/// Reads and parses a GGUF file.
pub fn read(path: &Path) -> Result<GgufFile> {
    let bytes = std::fs::read(path).map_err(|err| FeatureError::Io {
        path: PathBuf::from(path),
        err,
    })?;
    parse(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn f16_conversion() {
        assert_eq!(f16_to_f32(0x3C00), 1.0);
        assert_eq!(f16_to_f32(0xC000), -2.0);
        assert_eq!(f16_to_f32(0x3555), 0.333_251_95);
        assert_eq!(f16_to_f32(0x0001), 5.960_464_5e-8);
        assert_eq!(f16_to_f32(0x7BFF), 65504.0);
        assert!(f16_to_f32(0x7C00).is_infinite());
        assert!(f16_to_f32(0x7E00).is_nan());
    }

    fn shared(name: &str) -> Option<PathBuf> {
        ssp_testdata::shared(Path::new("weights/superpoint_v1").join(name))
    }

    #[test]
    fn reads_magic_leap_superpoint() {
        let Some(p) = shared("superpoint.gguf") else {
            return;
        };
        let f = read(&p).unwrap();
        assert_eq!(f.version, 3);
        assert_eq!(
            f.metadata.get("general.architecture"),
            Some(&GgufValue::Str("superpoint".into()))
        );
        assert_eq!(f.tensors.len(), 24);
        let total: usize = f.tensors.iter().map(|t| t.data.len()).sum();
        assert_eq!(total, 1_300_865);
        assert_eq!(f.tensors[0].name, "l0_weights");
        assert_eq!(f.tensors[0].shape, vec![64, 1, 3, 3]);
        assert_eq!(f.tensors[19].shape, vec![1, 65, 1, 1]);
        // Means from the listing beside the file.
        let mean = |t: &GgufTensor| {
            t.data.iter().map(|&v| f64::from(v)).sum::<f64>() / t.data.len() as f64
        };
        assert!((mean(&f.tensors[1]) - -0.00051).abs() < 1e-5);
        assert!((mean(&f.tensors[18]) - -0.35160).abs() < 1e-5);
    }

    #[test]
    fn truncated_and_garbage_files_are_errors() {
        let Some(p) = shared("superpoint.gguf") else {
            return;
        };
        let bytes = std::fs::read(&p).unwrap();
        let e = parse(&p, &bytes[..bytes.len() / 2])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("truncated") && e.contains("superpoint.gguf"),
            "{e}"
        );
        let e = parse(&p, &bytes[..100]).unwrap_err().to_string();
        assert!(e.contains("truncated"), "{e}");
        let e = parse(&p, b"GGML\x03\0\0\0").unwrap_err().to_string();
        assert!(e.contains("bad magic"), "{e}");
    }
}
