//! The vocabulary tree: hierarchical k-means (Nistér & Stewénius, CVPR 2006) as in DBoW2.
//!
//! **Build.** All training descriptors start in the root. A node at depth d < L with more than
//! one descriptor is split by k-means into at most k children: k-means++ seeding (Arthur &
//! Vassilvitskii 2007: the first centre uniformly, each next one with probability ∝ D², the
//! squared distance to the nearest chosen centre), then Lloyd iterations (assign each descriptor
//! to the nearest centre, recompute centres) until no assignment changes or
//! [`VocabularyParams::max_iterations`]. A node with at most k descriptors gets one child per
//! descriptor (DBoW2). Centres: the arithmetic mean for float descriptors (Euclidean distance),
//! the bit-wise majority for binary descriptors (Hamming distance; a bit is set when at least
//! half the members have it, DBoW2's `meanValue`). Children of a node are stored contiguously,
//! level by level; every node's k-means uses its own RNG seeded from (seed, node id), so the tree
//! is identical whatever the number of rayon threads.
//!
//! **Weights.** The leaves are the words; `idf(w) = ln(N / n_w)` over the N training images
//! (DBoW2's TF-IDF weighting).
//!
//! **Transform.** Each descriptor descends greedily to the nearest child until a leaf;
//! `v_w += idf(w)` then the vector is L1-normalised (so `v_w = tf · idf`). Words of zero weight
//! (present in every training image) carry no information and are skipped, as in DBoW2.

use super::{BowVector, DescriptorRows, FeatureVector, NodeId, WordId};
use crate::{DescriptorKind, Result, SlamError};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

/// Marks a node that is not a word.
pub const NO_WORD: WordId = WordId::MAX;
/// DBoW2/ORB-SLAM2's vocabulary: k = 10, L = 6 (`ORBvoc.txt`); ours default to L = 5.
pub const DEFAULT_K: usize = 10;
/// Default depth.
pub const DEFAULT_LEVELS: usize = 5;
/// Cap on Lloyd iterations (DBoW2 iterates until convergence; the cap bounds build time).
pub const DEFAULT_MAX_ITERATIONS: usize = 25;
/// Descriptor sets at least this large are assigned in parallel.
const PARALLEL_MIN: usize = 4096;

/// Parameters of [`Vocabulary::build`].
#[derive(Debug, Clone, PartialEq)]
pub struct VocabularyParams {
    /// Branching factor k (≥ 2).
    pub k: usize,
    /// Depth L (≥ 1).
    pub levels: usize,
    /// Seed of the k-means++ seeding.
    pub seed: u64,
    /// Maximum Lloyd iterations per node.
    pub max_iterations: usize,
}

impl Default for VocabularyParams {
    fn default() -> Self {
        Self {
            k: DEFAULT_K,
            levels: DEFAULT_LEVELS,
            seed: 0,
            max_iterations: DEFAULT_MAX_ITERATIONS,
        }
    }
}

/// One node of the tree.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Node {
    /// Index of the first child (children are contiguous); 0 for a leaf.
    pub first_child: NodeId,
    /// Number of children (0 for a leaf).
    pub n_children: u32,
    /// Word id for a leaf, [`NO_WORD`] otherwise.
    pub word: WordId,
    /// IDF weight (leaves).
    pub weight: f32,
    /// Depth (root = 0).
    pub depth: u32,
}

/// Node centres, one row per node (the root's row is zeros).
#[derive(Debug, Clone, PartialEq)]
pub enum Centroids {
    /// Float rows of `dim` values.
    Float(Vec<f32>),
    /// Binary rows of `dim` bytes.
    Binary(Vec<u8>),
}

/// A vocabulary tree with its weights and the extractor it was trained for.
#[derive(Debug, Clone, PartialEq)]
pub struct Vocabulary {
    pub(crate) kind: DescriptorKind,
    pub(crate) dim: usize,
    pub(crate) k: usize,
    pub(crate) levels: usize,
    pub(crate) extractor: String,
    pub(crate) n_training_images: u32,
    pub(crate) nodes: Vec<Node>,
    pub(crate) centroids: Centroids,
    pub(crate) words: Vec<NodeId>,
}

/// A descriptor element type with its distance and centroid.
pub(crate) trait Element: Copy + Send + Sync + Default + 'static {
    /// Squared distance for k-means (L2² or Hamming²) — monotone in the distance.
    fn dist2(a: &[Self], b: &[Self]) -> f64;
    /// Centre of the members.
    fn centre(members: &[&[Self]], dim: usize) -> Vec<Self>;
}

impl Element for f32 {
    fn dist2(a: &[f32], b: &[f32]) -> f64 {
        // Lane-parallel sum (vectorised): the descent of a 256-float descriptor through the
        // tree was the largest cost of loop detection as a sequential sum (19 ms per keyframe
        // of ~1900 keypoints, docs/RESULTS.md "Loop detection").
        f64::from(ssp_features::types::distance::l2_squared(a, b))
    }
    fn centre(members: &[&[f32]], dim: usize) -> Vec<f32> {
        let mut acc = vec![0.0f64; dim];
        for m in members {
            for (a, &v) in acc.iter_mut().zip(m.iter()) {
                *a += v as f64;
            }
        }
        let n = members.len().max(1) as f64;
        acc.into_iter().map(|a| (a / n) as f32).collect()
    }
}

impl Element for u8 {
    fn dist2(a: &[u8], b: &[u8]) -> f64 {
        let h = f64::from(ssp_features::types::distance::hamming(a, b));
        h * h
    }
    fn centre(members: &[&[u8]], dim: usize) -> Vec<u8> {
        let mut counts = vec![0usize; dim * 8];
        for m in members {
            for (byte, &v) in m.iter().enumerate() {
                for bit in 0..8 {
                    if v & (1 << bit) != 0 {
                        counts[byte * 8 + bit] += 1;
                    }
                }
            }
        }
        let n = members.len();
        (0..dim)
            .map(|byte| {
                (0..8).fold(0u8, |acc, bit| {
                    if 2 * counts[byte * 8 + bit] >= n {
                        acc | (1 << bit)
                    } else {
                        acc
                    }
                })
            })
            .collect()
    }
}

fn nearest<T: Element>(x: &[T], centres: &[Vec<T>]) -> usize {
    let mut best = (0, f64::INFINITY);
    for (i, c) in centres.iter().enumerate() {
        let d = T::dist2(x, c);
        if d < best.1 {
            best = (i, d);
        }
    }
    best.0
}

/// k-means with k-means++ seeding on `members` (indices into `rows`). Returns the non-empty
/// clusters as (centre, member indices).
fn kmeans<T: Element>(
    rows: &[&[T]],
    members: &[u32],
    k: usize,
    dim: usize,
    max_iterations: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<(Vec<T>, Vec<u32>)> {
    if members.len() <= k {
        return members
            .iter()
            .map(|&m| (rows[m as usize].to_vec(), vec![m]))
            .collect();
    }
    // k-means++ seeding.
    let mut centres: Vec<Vec<T>> = Vec::with_capacity(k);
    let first = members[rng.random_range(0..members.len())];
    centres.push(rows[first as usize].to_vec());
    let mut d2: Vec<f64> = members
        .iter()
        .map(|&m| T::dist2(rows[m as usize], &centres[0]))
        .collect();
    while centres.len() < k {
        let total: f64 = d2.iter().sum();
        if total <= 0.0 {
            break; // all remaining descriptors coincide with a centre
        }
        let mut target = rng.random_range(0.0..total);
        let mut pick = members.len() - 1;
        for (i, &d) in d2.iter().enumerate() {
            if target < d {
                pick = i;
                break;
            }
            target -= d;
        }
        let c = rows[members[pick] as usize].to_vec();
        for (i, &m) in members.iter().enumerate() {
            let d = T::dist2(rows[m as usize], &c);
            if d < d2[i] {
                d2[i] = d;
            }
        }
        centres.push(c);
    }
    // Lloyd iterations.
    let mut assign: Vec<usize> = vec![usize::MAX; members.len()];
    for _ in 0..max_iterations.max(1) {
        let new: Vec<usize> = if members.len() >= PARALLEL_MIN {
            members
                .par_iter()
                .map(|&m| nearest(rows[m as usize], &centres))
                .collect()
        } else {
            members
                .iter()
                .map(|&m| nearest(rows[m as usize], &centres))
                .collect()
        };
        let changed = new != assign;
        assign = new;
        if !changed {
            break;
        }
        let mut groups: Vec<Vec<&[T]>> = vec![Vec::new(); centres.len()];
        for (i, &m) in members.iter().enumerate() {
            groups[assign[i]].push(rows[m as usize]);
        }
        for (c, g) in centres.iter_mut().zip(&groups) {
            if !g.is_empty() {
                *c = T::centre(g, dim);
            }
        }
    }
    let mut clusters: Vec<Vec<u32>> = vec![Vec::new(); centres.len()];
    for (i, &m) in members.iter().enumerate() {
        clusters[assign[i]].push(m);
    }
    centres
        .into_iter()
        .zip(clusters)
        .filter(|(_, m)| !m.is_empty())
        .collect()
}

/// SplitMix64 step, to derive per-node seeds.
fn mix(seed: u64, node: u64) -> u64 {
    let mut z = seed ^ node.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

struct Built<T> {
    nodes: Vec<Node>,
    centres: Vec<T>,
}

fn build_tree<T: Element>(
    rows: &[&[T]],
    dim: usize,
    params: &VocabularyParams,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Built<T> {
    let mut nodes = vec![Node {
        first_child: 0,
        n_children: 0,
        word: NO_WORD,
        weight: 0.0,
        depth: 0,
    }];
    let mut centres: Vec<T> = vec![T::default(); dim];
    // (node id, members) of the current level.
    let mut level: Vec<(NodeId, Vec<u32>)> = vec![(0, (0..rows.len() as u32).collect())];
    for depth in 0..params.levels {
        progress(depth, params.levels);
        let splits: Vec<Vec<(Vec<T>, Vec<u32>)>> = level
            .par_iter()
            .map(|(id, members)| {
                if members.len() <= 1 {
                    return Vec::new();
                }
                let mut rng = ChaCha8Rng::seed_from_u64(mix(params.seed, *id as u64));
                kmeans(
                    rows,
                    members,
                    params.k,
                    dim,
                    params.max_iterations,
                    &mut rng,
                )
            })
            .collect();
        let mut next = Vec::new();
        for ((id, _), children) in level.into_iter().zip(splits) {
            if children.is_empty() {
                continue;
            }
            let first = nodes.len() as NodeId;
            nodes[id as usize].first_child = first;
            nodes[id as usize].n_children = children.len() as u32;
            for (c, members) in children {
                let child = nodes.len() as NodeId;
                nodes.push(Node {
                    first_child: 0,
                    n_children: 0,
                    word: NO_WORD,
                    weight: 0.0,
                    depth: depth as u32 + 1,
                });
                centres.extend_from_slice(&c);
                next.push((child, members));
            }
        }
        level = next;
    }
    progress(params.levels, params.levels);
    Built { nodes, centres }
}

impl Vocabulary {
    /// Builds a vocabulary from the descriptors of N training images (one entry per image).
    /// `progress(level, levels)` is called as each level starts.
    pub fn build(
        training: &[DescriptorRows],
        extractor: &str,
        params: &VocabularyParams,
        progress: &(dyn Fn(usize, usize) + Sync),
    ) -> Result<Self> {
        if params.k < 2 {
            return Err(SlamError::Config {
                field: "k",
                value: params.k.to_string(),
                reason: "the branching factor must be at least 2",
            });
        }
        if params.levels == 0 || params.levels > u8::MAX as usize {
            return Err(SlamError::Config {
                field: "levels",
                value: params.levels.to_string(),
                reason: "the depth must be between 1 and 255",
            });
        }
        let Some(first) = training.iter().find(|t| !t.is_empty()) else {
            return Err(SlamError::BadInput(format!(
                "vocabulary: no training descriptors in {} images",
                training.len()
            )));
        };
        let (kind, dim) = (first.kind(), first.dim());
        for (i, t) in training.iter().enumerate() {
            if !t.is_empty() && (t.kind() != kind || t.dim() != dim) {
                return Err(SlamError::BadInput(format!(
                    "vocabulary: image {i} has {:?} descriptors of length {}, image 0 has {:?} of length {}",
                    t.kind(),
                    t.dim(),
                    kind,
                    dim
                )));
            }
        }
        let (nodes, centroids) = match kind {
            DescriptorKind::Float => {
                let rows: Vec<&[f32]> = training
                    .iter()
                    .flat_map(|t| match t {
                        DescriptorRows::Float { dim, data } => data.chunks_exact(*dim).collect(),
                        DescriptorRows::Binary { .. } => Vec::new(),
                    })
                    .collect();
                let b = build_tree(&rows, dim, params, progress);
                (b.nodes, Centroids::Float(b.centres))
            }
            DescriptorKind::Binary => {
                let rows: Vec<&[u8]> = training
                    .iter()
                    .flat_map(|t| match t {
                        DescriptorRows::Binary { bytes, data } => {
                            data.chunks_exact(*bytes).collect()
                        }
                        DescriptorRows::Float { .. } => Vec::new(),
                    })
                    .collect();
                let b = build_tree(&rows, dim, params, progress);
                (b.nodes, Centroids::Binary(b.centres))
            }
        };
        let mut voc = Self {
            kind,
            dim,
            k: params.k,
            levels: params.levels,
            extractor: extractor.to_string(),
            n_training_images: training.len() as u32,
            nodes,
            centroids,
            words: Vec::new(),
        };
        voc.index_words();
        // IDF: in how many training images does each word occur?
        let n_words = voc.words.len();
        let per_image: Vec<Vec<WordId>> = training
            .par_iter()
            .map(|t| {
                let mut w: Vec<WordId> = voc.words_of(t).unwrap_or_default();
                w.sort_unstable();
                w.dedup();
                w
            })
            .collect();
        let mut df = vec![0u32; n_words];
        for ws in &per_image {
            for &w in ws {
                df[w as usize] += 1;
            }
        }
        let n = training.len() as f64;
        for (w, &node) in voc.words.iter().enumerate() {
            let idf = if df[w] > 0 {
                (n / df[w] as f64).ln()
            } else {
                0.0
            };
            voc.nodes[node as usize].weight = idf as f32;
        }
        Ok(voc)
    }

    /// Assigns word ids to the leaves in node order.
    pub(crate) fn index_words(&mut self) {
        self.words.clear();
        for (i, node) in self.nodes.iter_mut().enumerate() {
            if i != 0 && node.n_children == 0 {
                node.word = self.words.len() as WordId;
                self.words.push(i as NodeId);
            } else {
                node.word = NO_WORD;
            }
        }
    }

    /// Descriptor kind the vocabulary was trained on.
    pub fn kind(&self) -> DescriptorKind {
        self.kind
    }

    /// Descriptor length (floats or bytes).
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Branching factor.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Depth.
    pub fn levels(&self) -> usize {
        self.levels
    }

    /// Name of the extractor it was trained for (`orb`, `sp-v1`, ...).
    pub fn extractor(&self) -> &str {
        &self.extractor
    }

    /// Number of training images.
    pub fn n_training_images(&self) -> u32 {
        self.n_training_images
    }

    /// Number of words (leaves).
    pub fn n_words(&self) -> usize {
        self.words.len()
    }

    /// Number of nodes, root included.
    pub fn n_nodes(&self) -> usize {
        self.nodes.len()
    }

    /// The nodes.
    pub fn nodes(&self) -> &[Node] {
        &self.nodes
    }

    /// IDF weight of a word.
    pub fn word_weight(&self, word: WordId) -> Option<f32> {
        let node = *self.words.get(word as usize)?;
        Some(self.nodes[node as usize].weight)
    }

    /// Fails unless `rows` are descriptors this vocabulary can take.
    pub fn check_rows(&self, rows: &DescriptorRows) -> Result<()> {
        if rows.is_empty() {
            return Ok(());
        }
        if rows.kind() != self.kind || rows.dim() != self.dim {
            return Err(SlamError::BadInput(format!(
                "vocabulary for {:?} descriptors of length {} (extractor {}) given {:?} descriptors of length {}",
                self.kind,
                self.dim,
                self.extractor,
                rows.kind(),
                rows.dim()
            )));
        }
        Ok(())
    }

    /// Word and direct-index node (at depth `di_depth`, clamped to the leaf) of each row.
    fn descend<T: Element>(
        &self,
        centres: &[T],
        rows: &[T],
        di_depth: u32,
    ) -> Vec<(WordId, NodeId)> {
        rows.chunks_exact(self.dim)
            .map(|x| {
                let mut id: NodeId = 0;
                let mut di = 0;
                loop {
                    let node = self.nodes[id as usize];
                    if node.depth == di_depth {
                        di = id;
                    }
                    if node.n_children == 0 {
                        if node.depth < di_depth {
                            di = id;
                        }
                        return (node.word, di);
                    }
                    let mut best = (node.first_child, f64::INFINITY);
                    for c in node.first_child..node.first_child + node.n_children {
                        let off = c as usize * self.dim;
                        let d = T::dist2(x, &centres[off..off + self.dim]);
                        if d < best.1 {
                            best = (c, d);
                        }
                    }
                    id = best.0;
                }
            })
            .collect()
    }

    fn assign(&self, rows: &DescriptorRows, di_depth: u32) -> Result<Vec<(WordId, NodeId)>> {
        self.check_rows(rows)?;
        Ok(match (rows, &self.centroids) {
            (DescriptorRows::Float { data, .. }, Centroids::Float(c)) => {
                self.descend(c, data, di_depth)
            }
            (DescriptorRows::Binary { data, .. }, Centroids::Binary(c)) => {
                self.descend(c, data, di_depth)
            }
            _ => Vec::new(),
        })
    }

    /// The word of each descriptor.
    pub fn words_of(&self, rows: &DescriptorRows) -> Result<Vec<WordId>> {
        Ok(self.assign(rows, 0)?.into_iter().map(|(w, _)| w).collect())
    }

    /// The TF-IDF bag of words and the direct index at depth `di_depth` (from the root; ORB-SLAM2
    /// uses 4 levels up from the leaves of its L = 6 tree, i.e. depth 2).
    pub fn transform(
        &self,
        rows: &DescriptorRows,
        di_depth: u32,
    ) -> Result<(BowVector, FeatureVector)> {
        let mut bow = BowVector::default();
        let mut fv = FeatureVector::default();
        for (i, (w, node)) in self.assign(rows, di_depth)?.into_iter().enumerate() {
            let weight = self.word_weight(w).unwrap_or(0.0);
            if weight > 0.0 {
                bow.add(w, weight as f64);
            }
            fv.add(node, i);
        }
        bow.normalise_l1();
        Ok((bow, fv))
    }

    /// L1 score of two bags of words (see [`BowVector::l1_score`]).
    pub fn score(&self, a: &BowVector, b: &BowVector) -> f64 {
        a.l1_score(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `n_places` random binary "places"; each image of a place = its descriptors with a few
    /// bits flipped.
    fn binary_images(
        n_places: usize,
        per_place: usize,
        feats: usize,
        seed: u64,
    ) -> (Vec<Vec<u8>>, Vec<usize>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let places: Vec<Vec<u8>> = (0..n_places)
            .map(|_| (0..feats * 32).map(|_| rng.random()).collect())
            .collect();
        let mut images = Vec::new();
        let mut labels = Vec::new();
        for (p, base) in places.iter().enumerate() {
            for _ in 0..per_place {
                let mut d = base.clone();
                for _ in 0..feats * 4 {
                    let i = rng.random_range(0..d.len());
                    d[i] ^= 1 << rng.random_range(0..8);
                }
                images.push(d);
                labels.push(p);
            }
        }
        (images, labels)
    }

    #[test]
    fn binary_vocabulary_recognises_places() {
        let (images, labels) = binary_images(6, 3, 200, 1);
        let rows: Vec<DescriptorRows> = images
            .iter()
            .map(|d| DescriptorRows::binary(32, d).unwrap())
            .collect();
        let params = VocabularyParams {
            k: 8,
            levels: 3,
            seed: 5,
            ..Default::default()
        };
        let voc = Vocabulary::build(&rows, "orb", &params, &|_, _| {}).unwrap();
        assert_eq!(voc.kind(), DescriptorKind::Binary);
        assert!(
            voc.n_words() > 100 && voc.n_words() <= 512,
            "{} words",
            voc.n_words()
        );
        let bows: Vec<BowVector> = rows
            .iter()
            .map(|r| voc.transform(r, 1).unwrap().0)
            .collect();
        for i in 0..bows.len() {
            let (best, _) = (0..bows.len())
                .filter(|&j| j != i)
                .map(|j| (j, bows[i].l1_score(&bows[j])))
                .fold((0, -1.0), |a, b| if b.1 > a.1 { b } else { a });
            assert_eq!(labels[best], labels[i], "image {i} matched {best}");
        }
        // Same seed → same tree.
        let voc2 = Vocabulary::build(&rows, "orb", &params, &|_, _| {}).unwrap();
        assert_eq!(voc, voc2);
    }

    #[test]
    fn float_kmeans_separates_clusters_and_idf_is_ln_n_over_df() {
        // Four well separated 2-D blobs; image i holds blobs {i, (i+1) mod 4}.
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let centres = [(0.0f32, 0.0f32), (10.0, 0.0), (0.0, 10.0), (10.0, 10.0)];
        let images: Vec<Vec<f32>> = (0..4)
            .map(|i| {
                let mut v = Vec::new();
                for b in [i, (i + 1) % 4] {
                    for _ in 0..50 {
                        v.push(centres[b].0 + rng.random_range(-0.5..0.5));
                        v.push(centres[b].1 + rng.random_range(-0.5..0.5));
                    }
                }
                v
            })
            .collect();
        let rows: Vec<DescriptorRows> = images
            .iter()
            .map(|d| DescriptorRows::float(2, d).unwrap())
            .collect();
        let params = VocabularyParams {
            k: 4,
            levels: 1,
            seed: 3,
            ..Default::default()
        };
        let voc = Vocabulary::build(&rows, "sp-v1", &params, &|_, _| {}).unwrap();
        assert_eq!(voc.n_words(), 4);
        // Every blob is in 2 of 4 images: idf = ln 2.
        for w in 0..4 {
            assert!((voc.word_weight(w).unwrap() - 2f32.ln()).abs() < 1e-6);
        }
        // Each word's centre is one blob centre.
        let Centroids::Float(c) = &voc.centroids else {
            panic!()
        };
        for node in 1..5 {
            let (x, y) = (c[node * 2], c[node * 2 + 1]);
            assert!(
                centres
                    .iter()
                    .any(|&(a, b)| (a - x).abs() < 0.2 && (b - y).abs() < 0.2),
                "({x}, {y})"
            );
        }
        // Images 0 = {0,1} and 1 = {1,2} share one blob of two: score ½; 0 and 2 share none.
        let b: Vec<BowVector> = rows
            .iter()
            .map(|r| voc.transform(r, 1).unwrap().0)
            .collect();
        assert!((b[0].l1_score(&b[1]) - 0.5).abs() < 1e-9);
        assert!(b[0].l1_score(&b[2]).abs() < 1e-12);
    }

    #[test]
    fn direct_index_nodes_are_ancestors_at_the_requested_depth_and_threads_do_not_matter() {
        let (images, _) = binary_images(4, 2, 300, 7);
        let rows: Vec<DescriptorRows> = images
            .iter()
            .map(|d| DescriptorRows::binary(32, d).unwrap())
            .collect();
        let params = VocabularyParams {
            k: 6,
            levels: 4,
            seed: 1,
            ..Default::default()
        };
        let build_with = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| Vocabulary::build(&rows, "orb", &params, &|_, _| {}).unwrap())
        };
        let voc = build_with(1);
        assert_eq!(voc, build_with(2));
        let words = voc.words_of(&rows[0]).unwrap();
        let (_, fv) = voc.transform(&rows[0], 2).unwrap();
        let mut seen = 0;
        for (node, feats) in fv.iter() {
            let n = voc.nodes()[node as usize];
            for &f in feats {
                seen += 1;
                let leaf = voc.words[words[f] as usize];
                // The leaf lies in the subtree of `node` (children are numbered after parents).
                let mut stack = vec![node];
                let mut found = false;
                while let Some(x) = stack.pop() {
                    let nx = voc.nodes()[x as usize];
                    if x == leaf {
                        found = true;
                        break;
                    }
                    stack.extend(nx.first_child..nx.first_child + nx.n_children);
                }
                assert!(
                    found,
                    "feature {f}: node {node} is not an ancestor of its word"
                );
                assert!(n.depth == 2 || (n.n_children == 0 && n.depth < 2));
            }
        }
        assert_eq!(seen, rows[0].len());
    }

    #[test]
    fn k_majority_centroid() {
        let a = [0b1100_0000u8];
        let b = [0b1010_0000u8];
        let c = [0b1001_0001u8];
        let m = u8::centre(&[&a, &b, &c], 1);
        assert_eq!(m, vec![0b1000_0000]);
    }

    #[test]
    fn bad_training_sets_are_errors() {
        let p = VocabularyParams::default();
        let err = Vocabulary::build(&[], "orb", &p, &|_, _| {}).unwrap_err();
        assert!(err.to_string().contains("no training descriptors"), "{err}");
        let d = vec![0u8; 64];
        let f = vec![0f32; 8];
        let mixed = [
            DescriptorRows::binary(32, &d).unwrap(),
            DescriptorRows::float(4, &f).unwrap(),
        ];
        assert!(Vocabulary::build(&mixed, "orb", &p, &|_, _| {}).is_err());
        let bad_k = VocabularyParams {
            k: 1,
            ..Default::default()
        };
        assert!(matches!(
            Vocabulary::build(&mixed[..1], "orb", &bad_k, &|_, _| {}),
            Err(SlamError::Config { field: "k", .. })
        ));
        let voc = Vocabulary::build(
            &mixed[..1],
            "orb",
            &VocabularyParams { levels: 1, ..p },
            &|_, _| {},
        )
        .unwrap();
        let err = voc.transform(&mixed[1], 1).unwrap_err();
        assert!(err.to_string().contains("Binary"), "{err}");
    }
}
