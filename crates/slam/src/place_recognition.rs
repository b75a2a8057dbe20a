//! Place recognition: ORB-SLAM2's `KeyFrameDatabase`, the keyframe database that serves both
//! loop detection ([`crate::loop_closing`]) and relocalisation ([`crate::relocalisation`]).
//!
//! **Place recognition** ([`PlaceRecognition`]): every keyframe gets its TF-IDF bag of words
//! and direct index (depth [`DIRECT_INDEX_DEPTH`]) from the vocabulary. A query scores the
//! database entries sharing ≥ 80 % of the best shared-word count (L1 score, see
//! [`crate::bow`]); as ORB-SLAM2's `DetectLoopCandidates`, each candidate's score is
//! accumulated over its 10 best covisible keyframes that were also scored, the best keyframe of
//! each group represents it, and groups whose accumulated score is > 0.75 of the best are kept.
//!
//! With `s(a, b)` the L1 score of two bags of words, a query `q` against the database gives
//! the scored entries `S = {(k, s(q, k))}`; the group of candidate `k` scores
//! `A(k) = s(q, k) + Σ_{n ∈ N₁₀(k) ∩ S} s(q, n)` (`N₁₀` its 10 best covisibles) and is
//! represented by its best-scoring member; groups with `A > 0.75 · max A` are returned, best
//! first (ties by keyframe id).

use crate::bow::{BowDatabase, BowVector, FeatureVector};
use crate::bow::{QueryOptions, Vocabulary};
use crate::descriptor::Descriptors;
use crate::map::{KeyFrameId, Map};
use crate::Result;
use std::collections::{BTreeMap, BTreeSet};
use std::sync::Arc;

/// Depth of the direct index from the root (ORB-SLAM2: 4 levels up from the leaves of its
/// L = 6 tree, i.e. depth 2).
pub const DIRECT_INDEX_DEPTH: u32 = 2;
/// Covisible keyframes over which a candidate's score is accumulated (ORB-SLAM2: 10).
const ACCUMULATION_NEIGHBOURS: usize = 10;
/// Groups kept: accumulated score above this fraction of the best (ORB-SLAM2: 0.75).
const ACCUMULATED_RATIO: f64 = 0.75;

/// Bags of words of the keyframes and the inverted-index database.
#[derive(Debug, Clone)]
pub struct PlaceRecognition {
    vocabulary: Arc<Vocabulary>,
    database: BowDatabase,
    bows: BTreeMap<KeyFrameId, (BowVector, FeatureVector)>,
}

/// Bag of words and direct index (depth [`DIRECT_INDEX_DEPTH`]) of a descriptor set.
pub fn bag_of_words(
    vocabulary: &Vocabulary,
    descriptors: &Descriptors,
) -> Result<(BowVector, FeatureVector)> {
    vocabulary.transform(&descriptors.rows(), DIRECT_INDEX_DEPTH)
}

impl PlaceRecognition {
    /// Empty, around a vocabulary.
    pub fn new(vocabulary: Arc<Vocabulary>) -> Self {
        Self {
            vocabulary,
            database: BowDatabase::new(),
            bows: BTreeMap::new(),
        }
    }

    /// The vocabulary.
    pub fn vocabulary(&self) -> &Vocabulary {
        &self.vocabulary
    }

    /// Bag of words and direct index of a descriptor set.
    pub fn transform(&self, descriptors: &Descriptors) -> Result<(BowVector, FeatureVector)> {
        bag_of_words(&self.vocabulary, descriptors)
    }

    /// The vocabulary, shared (to transform descriptors outside the locks that guard `self`).
    pub fn shared_vocabulary(&self) -> Arc<Vocabulary> {
        Arc::clone(&self.vocabulary)
    }

    /// Whether the bag of words of `kf` is computed.
    pub fn has(&self, kf: KeyFrameId) -> bool {
        self.bows.contains_key(&kf)
    }

    /// Records the bag of words of `kf` computed elsewhere (by [`PlaceRecognition::transform`]
    /// of its descriptors with this vocabulary).
    pub fn set(&mut self, kf: KeyFrameId, bow: (BowVector, FeatureVector)) {
        self.bows.insert(kf, bow);
    }

    /// Computes (once) the bag of words of keyframe `kf`.
    pub fn compute(&mut self, map: &Map, kf: KeyFrameId) -> Result<()> {
        if !self.bows.contains_key(&kf) {
            let bv = self.transform(&map.keyframe(kf)?.features.descriptors)?;
            self.bows.insert(kf, bv);
        }
        Ok(())
    }

    /// Adds keyframe `kf` to the database (computing its bag of words if needed).
    pub fn insert(&mut self, map: &Map, kf: KeyFrameId) -> Result<()> {
        self.compute(map, kf)?;
        if let Some((bow, _)) = self.bows.get(&kf) {
            self.database.add(u64::from(kf.0), bow.clone());
        }
        Ok(())
    }

    /// Bag of words and direct index of a keyframe, if computed.
    pub fn get(&self, kf: KeyFrameId) -> Option<&(BowVector, FeatureVector)> {
        self.bows.get(&kf)
    }

    /// Number of keyframes in the database.
    pub fn len(&self) -> usize {
        self.database.len()
    }

    /// Whether the database is empty.
    pub fn is_empty(&self) -> bool {
        self.database.is_empty()
    }

    /// Candidates for `bow` among the live keyframes not in `exclude`, scoring ≥ `min_score`,
    /// grouped by covisibility with accumulated scores (see the module doc); best first.
    pub fn candidates(
        &self,
        map: &Map,
        bow: &BowVector,
        exclude: &BTreeSet<KeyFrameId>,
        min_score: f64,
    ) -> Vec<KeyFrameId> {
        let skip = |id: u64| {
            let k = KeyFrameId(id as u32);
            exclude.contains(&k) || map.keyframe(k).is_err()
        };
        let results = self.database.query(bow, &QueryOptions::default(), &skip);
        let scored: BTreeMap<KeyFrameId, f64> = results
            .iter()
            .map(|r| (KeyFrameId(r.id as u32), r.score))
            .collect();
        let mut groups: Vec<(f64, KeyFrameId)> = Vec::new();
        for r in results.iter().filter(|r| r.score >= min_score) {
            let k = KeyFrameId(r.id as u32);
            let Ok(kf) = map.keyframe(k) else { continue };
            let mut acc = r.score;
            let mut best = (r.score, k);
            for n in kf.best_covisibles(ACCUMULATION_NEIGHBOURS) {
                if let Some(&s) = scored.get(&n) {
                    acc += s;
                    if s > best.0 {
                        best = (s, n);
                    }
                }
            }
            groups.push((acc, best.1));
        }
        let best_acc = groups.iter().map(|g| g.0).fold(0.0, f64::max);
        groups.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)));
        let mut out = Vec::new();
        for (acc, k) in groups {
            if acc > ACCUMULATED_RATIO * best_acc && !out.contains(&k) {
                out.push(k);
            }
        }
        out
    }
}
