//! The vocabulary file format (version 1), little-endian throughout:
//!
//! ```text
//! offset  size            field
//! 0       8               magic "SSPVOCAB"
//! 8       4   u32         format version (1)
//! 12      1   u8          descriptor kind (0 = float / L2, 1 = binary / Hamming)
//! 13      3               reserved (0)
//! 16      4   u32         descriptor length D (floats or bytes)
//! 20      4   u32         branching factor k
//! 24      4   u32         depth L
//! 28      4   u32         number of training images
//! 32      4   u32         number of nodes M (root included)
//! 36      4   u32         length E of the extractor name
//! 40      E               extractor name (UTF-8, e.g. "orb", "sp-v1")
//! 40+E    20·M            nodes: first_child u32, n_children u32, word u32, weight f32, depth u32
//! ...     M·D·(4 or 1)    node centres (f32 or bytes), root row included
//! end−8   8   u64         FNV-1a 64 of every preceding byte
//! ```
//!
//! Loading reads the file at once, checks the size implied by the header (truncated or trailing
//! bytes), the checksum, then the tree structure (children after their parent and in range,
//! depths, weights finite): parsing is a straight copy, well under a second for any
//! vocabulary that fits the repository.

use super::vocabulary::{Centroids, Node, Vocabulary, NO_WORD};
use crate::{DescriptorKind, Result, SlamError};
use std::path::Path;

/// File magic.
pub const MAGIC: &[u8; 8] = b"SSPVOCAB";
/// Current format version.
pub const VERSION: u32 = 1;
const HEADER_LEN: usize = 40;
const NODE_LEN: usize = 20;
const CHECKSUM_LEN: usize = 8;
/// Longest accepted extractor name.
const MAX_NAME_LEN: usize = 256;

/// FNV-1a, 64 bits.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    bytes
        .iter()
        .fold(OFFSET, |h, &b| (h ^ b as u64).wrapping_mul(PRIME))
}

fn err(path: &str, reason: impl Into<String>) -> SlamError {
    SlamError::Vocabulary {
        path: path.to_string(),
        reason: reason.into(),
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize) -> Option<&[u8]> {
        let s = self.bytes.get(self.pos..self.pos.checked_add(n)?)?;
        self.pos += n;
        Some(s)
    }
    fn u32(&mut self) -> Option<u32> {
        self.take(4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
}

impl Vocabulary {
    /// Serialises to bytes (see the module doc for the layout).
    pub fn to_bytes(&self) -> Vec<u8> {
        let dim = self.dim;
        let unit = match self.kind {
            DescriptorKind::Float => 4,
            DescriptorKind::Binary => 1,
        };
        let name = self.extractor.as_bytes();
        let mut out = Vec::with_capacity(
            HEADER_LEN + name.len() + self.nodes.len() * (NODE_LEN + dim * unit) + CHECKSUM_LEN,
        );
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&VERSION.to_le_bytes());
        out.push(match self.kind {
            DescriptorKind::Float => 0,
            DescriptorKind::Binary => 1,
        });
        out.extend_from_slice(&[0, 0, 0]);
        for v in [
            dim as u32,
            self.k as u32,
            self.levels as u32,
            self.n_training_images,
            self.nodes.len() as u32,
            name.len() as u32,
        ] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(name);
        for n in &self.nodes {
            out.extend_from_slice(&n.first_child.to_le_bytes());
            out.extend_from_slice(&n.n_children.to_le_bytes());
            out.extend_from_slice(&n.word.to_le_bytes());
            out.extend_from_slice(&n.weight.to_le_bytes());
            out.extend_from_slice(&n.depth.to_le_bytes());
        }
        match &self.centroids {
            Centroids::Float(c) => c
                .iter()
                .for_each(|v| out.extend_from_slice(&v.to_le_bytes())),
            Centroids::Binary(c) => out.extend_from_slice(c),
        }
        let sum = fnv1a64(&out);
        out.extend_from_slice(&sum.to_le_bytes());
        out
    }

    /// Writes the vocabulary to `path` atomically ([`crate::atomic_file`]).
    pub fn save(&self, path: &Path) -> Result<()> {
        crate::atomic_file::write_atomic(path, &self.to_bytes())
            .map_err(|e| err(&path.display().to_string(), format!("cannot write: {e}")))
    }

    /// Reads a vocabulary file.
    pub fn load(path: &Path) -> Result<Self> {
        let name = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|e| err(&name, format!("cannot read: {e}")))?;
        Self::from_bytes(&bytes, &name)
    }

    /// Reads a vocabulary file and checks that it was built for `kind` descriptors of length
    /// `dim` (and, when given, for `extractor`).
    pub fn load_for(
        path: &Path,
        kind: DescriptorKind,
        dim: usize,
        extractor: Option<&str>,
    ) -> Result<Self> {
        let v = Self::load(path)?;
        let name = path.display().to_string();
        if v.kind != kind || v.dim != dim {
            return Err(err(
                &name,
                format!(
                    "built for {:?} descriptors of length {} (extractor {}), but {:?} descriptors of length {dim} were asked for",
                    v.kind, v.dim, v.extractor, kind
                ),
            ));
        }
        if let Some(x) = extractor {
            if x != v.extractor {
                return Err(err(
                    &name,
                    format!("built for extractor {:?}, not {x:?}", v.extractor),
                ));
            }
        }
        Ok(v)
    }

    /// Parses bytes; `name` labels the errors (a path or `<memory>`).
    pub fn from_bytes(bytes: &[u8], name: &str) -> Result<Self> {
        if bytes.len() < HEADER_LEN + CHECKSUM_LEN {
            if bytes.len() >= 8 && &bytes[..8] != MAGIC {
                return Err(err(name, "not a vocabulary file (bad magic)"));
            }
            return Err(err(
                name,
                format!(
                    "truncated: {} bytes, a header needs {}",
                    bytes.len(),
                    HEADER_LEN + CHECKSUM_LEN
                ),
            ));
        }
        let mut r = Reader { bytes, pos: 0 };
        let magic = r.take(8).unwrap_or_default();
        if magic != MAGIC {
            return Err(err(
                name,
                format!(
                    "not a vocabulary file (magic {:?}, expected \"SSPVOCAB\")",
                    String::from_utf8_lossy(magic)
                ),
            ));
        }
        let trunc = || err(name, "truncated header");
        let version = r.u32().ok_or_else(trunc)?;
        if version != VERSION {
            return Err(err(
                name,
                format!("format version {version}, this build reads {VERSION}"),
            ));
        }
        let kind_byte = r.take(4).ok_or_else(trunc)?[0];
        let kind = match kind_byte {
            0 => DescriptorKind::Float,
            1 => DescriptorKind::Binary,
            other => {
                return Err(err(
                    name,
                    format!("unknown descriptor kind {other} at offset 12"),
                ))
            }
        };
        let dim = r.u32().ok_or_else(trunc)? as usize;
        let k = r.u32().ok_or_else(trunc)? as usize;
        let levels = r.u32().ok_or_else(trunc)? as usize;
        let n_images = r.u32().ok_or_else(trunc)?;
        let n_nodes = r.u32().ok_or_else(trunc)? as usize;
        let name_len = r.u32().ok_or_else(trunc)? as usize;
        if dim == 0 || n_nodes == 0 || name_len > MAX_NAME_LEN {
            return Err(err(
                name,
                format!("corrupt header: descriptor length {dim}, {n_nodes} nodes, name length {name_len}"),
            ));
        }
        let unit = match kind {
            DescriptorKind::Float => 4,
            DescriptorKind::Binary => 1,
        };
        let expected = (n_nodes as u128) * (NODE_LEN as u128 + dim as u128 * unit as u128)
            + (HEADER_LEN + name_len + CHECKSUM_LEN) as u128;
        if (bytes.len() as u128) < expected {
            return Err(err(
                name,
                format!(
                    "truncated: {} bytes, the header announces {expected}",
                    bytes.len()
                ),
            ));
        }
        if (bytes.len() as u128) > expected {
            return Err(err(
                name,
                format!(
                    "{} trailing bytes after the announced {expected}",
                    bytes.len() as u128 - expected
                ),
            ));
        }
        let body = &bytes[..bytes.len() - CHECKSUM_LEN];
        let mut sum = [0u8; 8];
        sum.copy_from_slice(&bytes[bytes.len() - CHECKSUM_LEN..]);
        let stored = u64::from_le_bytes(sum);
        let computed = fnv1a64(body);
        if stored != computed {
            return Err(err(name, format!("checksum mismatch (stored {stored:016x}, computed {computed:016x}): the file is corrupt")));
        }
        let extractor = std::str::from_utf8(r.take(name_len).ok_or_else(trunc)?)
            .map_err(|_| err(name, "extractor name is not UTF-8"))?
            .to_string();
        let mut nodes = Vec::with_capacity(n_nodes);
        for _ in 0..n_nodes {
            let f = r.take(NODE_LEN).ok_or_else(trunc)?;
            let u = |i: usize| u32::from_le_bytes([f[i], f[i + 1], f[i + 2], f[i + 3]]);
            nodes.push(Node {
                first_child: u(0),
                n_children: u(4),
                word: u(8),
                weight: f32::from_bits(u(12)),
                depth: u(16),
            });
        }
        let rest = r.take(n_nodes * dim * unit).ok_or_else(trunc)?;
        let centroids = match kind {
            DescriptorKind::Float => Centroids::Float(
                rest.chunks_exact(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect(),
            ),
            DescriptorKind::Binary => Centroids::Binary(rest.to_vec()),
        };
        let mut voc = Vocabulary {
            kind,
            dim,
            k,
            levels,
            extractor,
            n_training_images: n_images,
            nodes,
            centroids,
            words: Vec::new(),
        };
        validate(&voc, name)?;
        let stored_words: Vec<u32> = voc.nodes.iter().map(|n| n.word).collect();
        voc.index_words();
        if voc
            .nodes
            .iter()
            .zip(&stored_words)
            .any(|(n, &w)| n.word != w)
        {
            return Err(err(name, "word ids are not the leaves in node order"));
        }
        Ok(voc)
    }
}

fn validate(v: &Vocabulary, name: &str) -> Result<()> {
    let m = v.nodes.len();
    for (i, n) in v.nodes.iter().enumerate() {
        if n.n_children > 0 {
            let first = n.first_child as usize;
            let end = first + n.n_children as usize;
            if first <= i || end > m || n.n_children as usize > v.k {
                return Err(err(
                    name,
                    format!(
                        "node {i}: children {first}..{end} invalid ({m} nodes, k = {})",
                        v.k
                    ),
                ));
            }
            for c in first..end {
                if v.nodes[c].depth != n.depth + 1 {
                    return Err(err(
                        name,
                        format!(
                            "node {c}: depth {} under a node of depth {}",
                            v.nodes[c].depth, n.depth
                        ),
                    ));
                }
            }
        } else if i != 0 && n.word == NO_WORD {
            return Err(err(name, format!("leaf {i} has no word id")));
        }
        if n.depth as usize > v.levels || !n.weight.is_finite() {
            return Err(err(
                name,
                format!("node {i}: depth {} / weight {}", n.depth, n.weight),
            ));
        }
    }
    if v.nodes[0].depth != 0 {
        return Err(err(name, "root depth is not 0"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::{DescriptorRows, VocabularyParams};
    use super::*;
    use rand::{Rng, SeedableRng};

    fn small(kind: DescriptorKind) -> Vocabulary {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let p = VocabularyParams {
            k: 4,
            levels: 3,
            seed: 1,
            ..Default::default()
        };
        match kind {
            DescriptorKind::Binary => {
                let d: Vec<Vec<u8>> = (0..5)
                    .map(|_| (0..32 * 100).map(|_| rng.random()).collect())
                    .collect();
                let rows: Vec<DescriptorRows> = d
                    .iter()
                    .map(|x| DescriptorRows::binary(32, x).unwrap())
                    .collect();
                Vocabulary::build(&rows, "orb", &p, &|_, _| {}).unwrap()
            }
            DescriptorKind::Float => {
                let d: Vec<Vec<f32>> = (0..5)
                    .map(|_| (0..16 * 100).map(|_| rng.random()).collect())
                    .collect();
                let rows: Vec<DescriptorRows> = d
                    .iter()
                    .map(|x| DescriptorRows::float(16, x).unwrap())
                    .collect();
                Vocabulary::build(&rows, "sp-v1", &p, &|_, _| {}).unwrap()
            }
        }
    }

    #[test]
    fn round_trip_both_kinds() {
        let dir = tempfile_dir();
        for kind in [DescriptorKind::Binary, DescriptorKind::Float] {
            let v = small(kind);
            let path = dir.join(format!("{kind:?}.bin"));
            v.save(&path).unwrap();
            let back = Vocabulary::load(&path).unwrap();
            assert_eq!(back, v);
            let dim = v.dim();
            assert_eq!(
                Vocabulary::load_for(&path, kind, dim, Some(v.extractor())).unwrap(),
                v
            );
        }
    }

    fn tempfile_dir() -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("ssp-bow-io-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn truncated_foreign_corrupt_and_mismatched_files_are_clear_errors() {
        let v = small(DescriptorKind::Binary);
        let bytes = v.to_bytes();
        let e = Vocabulary::from_bytes(&bytes[..bytes.len() - 100], "t.bin").unwrap_err();
        assert!(
            e.to_string().contains("t.bin") && e.to_string().contains("truncated"),
            "{e}"
        );
        let e = Vocabulary::from_bytes(&bytes[..20], "t.bin").unwrap_err();
        assert!(e.to_string().contains("truncated"), "{e}");
        let e = Vocabulary::from_bytes(
            b"# ORB vocabulary text file, DBoW2 format\n10 6 0 0\n",
            "ORBvoc.txt",
        )
        .unwrap_err();
        assert!(e.to_string().contains("not a vocabulary file"), "{e}");
        let mut bad = bytes.clone();
        let mid = bad.len() / 2;
        bad[mid] ^= 0x10;
        let e = Vocabulary::from_bytes(&bad, "c.bin").unwrap_err();
        assert!(e.to_string().contains("checksum"), "{e}");
        let mut longer = bytes.clone();
        longer.push(0);
        assert!(Vocabulary::from_bytes(&longer, "l.bin")
            .unwrap_err()
            .to_string()
            .contains("trailing"));
        let mut v2 = bytes.clone();
        v2[8] = 2;
        assert!(Vocabulary::from_bytes(&v2, "v.bin")
            .unwrap_err()
            .to_string()
            .contains("version 2"));
        // A binary (ORB) vocabulary asked for float SuperPoint descriptors.
        let dir = tempfile_dir();
        let path = dir.join("orb.bin");
        v.save(&path).unwrap();
        let e = Vocabulary::load_for(&path, DescriptorKind::Float, 256, Some("sp-v1")).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("orb.bin") && msg.contains("Binary") && msg.contains("orb"),
            "{msg}"
        );
        let e = Vocabulary::load_for(&path, DescriptorKind::Binary, 32, Some("sift")).unwrap_err();
        assert!(e.to_string().contains("extractor"), "{e}");
        let e = Vocabulary::load(&dir.join("missing.bin")).unwrap_err();
        assert!(
            e.to_string().contains("missing.bin") && e.to_string().contains("cannot read"),
            "{e}"
        );
    }
}
