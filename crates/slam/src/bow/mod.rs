//! Bag of visual words for place recognition (Gálvez-López & Tardós, "Bags of Binary Words for
//! Fast Place Recognition in Image Sequences", T-RO 2012 — DBoW2, as used by ORB-SLAM2).
//!
//! - [`vocabulary`]: a vocabulary tree built by hierarchical k-means (branching k, depth L,
//!   k-means++ seeding, fixed seed, rayon-parallel), for float descriptors (Euclidean distance,
//!   arithmetic-mean centroids: the SuperPoint family) and binary descriptors (Hamming distance,
//!   bit-wise k-majority centroids: ORB). Leaves are the words; each word carries its inverse
//!   document frequency `idf(w) = ln(N / n_w)` (N training images, n_w of them containing w).
//!   Transforming an image's descriptors descends the tree greedily (nearest child at each
//!   level) and gives the TF-IDF [`BowVector`] `v_w = (n_w,I / n_I) · idf(w)`, L1-normalised,
//!   and the [`FeatureVector`] (direct index: the features under each node of a chosen level).
//! - The **L1 score** of DBoW2: `s(v, w) = 1 − ½ ‖v/‖v‖₁ − w/‖w‖₁‖₁ ∈ [0, 1]`, computed over
//!   the common words only as `−½ Σ (|vᵢ − wᵢ| − |vᵢ| − |wᵢ|)`.
//! - [`database`]: an inverted index word → (entry, weight) for keyframe queries.
//! - [`matching`]: descriptor matching restricted to features under the same node
//!   (ORB-SLAM2's `SearchByBoW`).
//! - [`io`]: the compact versioned binary file format (magic, version, descriptor kind,
//!   extractor name, FNV-1a checksum).
//!
//! Descriptors come in as plain row-major slices ([`DescriptorRows`], the features crate's
//! view; `Descriptors::rows()` borrows one). No tch, no OpenCV.

pub mod database;
pub mod io;
pub mod matching;
pub mod vocabulary;

pub use database::{BowDatabase, QueryOptions, QueryResult};
pub use matching::{search_by_bow, BowMatch};
pub use vocabulary::{Vocabulary, VocabularyParams};

use std::collections::BTreeMap;

/// Index of a word (a leaf of the vocabulary tree), dense from 0.
pub type WordId = u32;
/// Index of a node of the vocabulary tree (0 is the root).
pub type NodeId = u32;

/// The borrowed descriptor view is the features crate's one (one definition for matching, the
/// bag of words and the HPatches metrics); `Descriptors::rows()` borrows a frame's descriptors.
pub use ssp_features::DescriptorRows;

/// A sparse, L1-normalised TF-IDF vector over words (sorted by word id).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct BowVector {
    entries: BTreeMap<WordId, f64>,
}

impl BowVector {
    /// Builds from (word, value) pairs; repeated words add up. Not normalised.
    pub fn from_pairs(pairs: impl IntoIterator<Item = (WordId, f64)>) -> Self {
        let mut entries = BTreeMap::new();
        for (w, v) in pairs {
            *entries.entry(w).or_insert(0.0) += v;
        }
        Self { entries }
    }

    /// Adds `value` to `word`.
    pub fn add(&mut self, word: WordId, value: f64) {
        *self.entries.entry(word).or_insert(0.0) += value;
    }

    /// Scales to unit L1 norm (no-op for an empty vector).
    pub fn normalise_l1(&mut self) {
        let norm: f64 = self.entries.values().map(|v| v.abs()).sum();
        if norm > 0.0 {
            self.entries.values_mut().for_each(|v| *v /= norm);
        }
    }

    /// The (word, value) pairs in word order.
    pub fn iter(&self) -> impl Iterator<Item = (WordId, f64)> + '_ {
        self.entries.iter().map(|(&w, &v)| (w, v))
    }

    /// The value of one word (0 if absent).
    pub fn get(&self, word: WordId) -> f64 {
        self.entries.get(&word).copied().unwrap_or(0.0)
    }

    /// Number of non-zero words.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when no word is present.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// DBoW2's L1 score of two L1-normalised vectors, in [0, 1] (1 = identical).
    pub fn l1_score(&self, other: &BowVector) -> f64 {
        let (small, large) = if self.len() <= other.len() {
            (self, other)
        } else {
            (other, self)
        };
        let mut acc = 0.0;
        for (w, vi) in small.iter() {
            if let Some(&wi) = large.entries.get(&w) {
                acc += (vi - wi).abs() - vi.abs() - wi.abs();
            }
        }
        -0.5 * acc
    }
}

/// Direct index: for each node of one tree level, the indices of the features under it
/// (ORB-SLAM2 matches only features that share a node, `SearchByBoW`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FeatureVector {
    entries: BTreeMap<NodeId, Vec<usize>>,
}

impl FeatureVector {
    /// Records feature `index` under `node`.
    pub fn add(&mut self, node: NodeId, index: usize) {
        self.entries.entry(node).or_default().push(index);
    }

    /// (node, feature indices) in node order.
    pub fn iter(&self) -> impl Iterator<Item = (NodeId, &[usize])> + '_ {
        self.entries.iter().map(|(&n, v)| (n, v.as_slice()))
    }

    /// The features under one node.
    pub fn get(&self, node: NodeId) -> &[usize] {
        self.entries.get(&node).map_or(&[], |v| v.as_slice())
    }

    /// Number of nodes with features.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Pairs of feature indices `(i in self, j in other)` that share a node: the candidate
    /// matches of ORB-SLAM2's `SearchByBoW` (the caller then compares descriptors).
    pub fn candidate_pairs(&self, other: &FeatureVector) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        for (node, a) in self.iter() {
            for &i in a {
                for &j in other.get(node) {
                    out.push((i, j));
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::DescriptorKind;

    #[test]
    fn l1_score_matches_the_definition() {
        let mut a = BowVector::from_pairs([(1, 2.0), (2, 1.0), (5, 1.0)]);
        let mut b = BowVector::from_pairs([(2, 1.0), (5, 3.0), (7, 4.0)]);
        a.normalise_l1();
        b.normalise_l1();
        // Direct definition over the union: 1 − ½ Σ|aᵢ − bᵢ|.
        let words = [1, 2, 5, 7];
        let direct = 1.0
            - 0.5
                * words
                    .iter()
                    .map(|&w| (a.get(w) - b.get(w)).abs())
                    .sum::<f64>();
        assert!((a.l1_score(&b) - direct).abs() < 1e-12);
        assert!((a.l1_score(&b) - 0.375).abs() < 1e-12);
        assert!((a.l1_score(&a) - 1.0).abs() < 1e-12);
        assert_eq!(a.l1_score(&BowVector::default()), 0.0);
    }

    #[test]
    fn rows_are_checked() {
        assert!(DescriptorRows::float(4, &[0.0; 7]).is_err());
        assert!(DescriptorRows::binary(0, &[]).is_err());
        let r = DescriptorRows::binary(32, &[0u8; 64]).unwrap();
        assert_eq!(
            (r.len(), r.dim(), r.kind()),
            (2, 32, DescriptorKind::Binary)
        );
    }

    #[test]
    fn feature_vector_pairs_share_a_node() {
        let mut a = FeatureVector::default();
        let mut b = FeatureVector::default();
        a.add(3, 0);
        a.add(3, 1);
        a.add(4, 2);
        b.add(3, 7);
        b.add(9, 8);
        assert_eq!(a.candidate_pairs(&b), vec![(0, 7), (1, 7)]);
    }
}
