//! Inverted-index database of bags of words (DBoW2's `Database`, ORB-SLAM2's
//! `KeyFrameDatabase`).
//!
//! For every word the index lists the entries (keyframes) whose vector contains it. A query
//! walks only the lists of its own words, counting the words each entry shares with it; as in
//! ORB-SLAM2's `DetectLoopCandidates` / `DetectRelocalizationCandidates`, only entries that
//! share at least `min_common_ratio` (0.8) of the largest shared-word count are scored, with
//! the L1 score `s = −½ Σ_common (|vᵢ − wᵢ| − |vᵢ| − |wᵢ|)`. Results are sorted by decreasing
//! score, ties by increasing entry id, so queries are deterministic.

use super::{BowVector, WordId};
use std::collections::{BTreeMap, HashMap};

/// ORB-SLAM2's keyframe database keeps candidates sharing ≥ 80 % of the best common-word count.
pub const MIN_COMMON_WORDS_RATIO: f64 = 0.8;

/// Options of [`BowDatabase::query`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QueryOptions {
    /// At most this many results (0 = all).
    pub max_results: usize,
    /// Drop results scoring below this.
    pub min_score: f64,
    /// Score only entries sharing at least this fraction of the best shared-word count.
    pub min_common_ratio: f64,
}

impl Default for QueryOptions {
    fn default() -> Self {
        Self {
            max_results: 0,
            min_score: 0.0,
            min_common_ratio: MIN_COMMON_WORDS_RATIO,
        }
    }
}

/// One query result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QueryResult {
    /// The entry id given to [`BowDatabase::add`].
    pub id: u64,
    /// L1 score in [0, 1].
    pub score: f64,
    /// Number of words shared with the query.
    pub common_words: usize,
}

/// The database.
#[derive(Debug, Clone, Default)]
pub struct BowDatabase {
    inverted: HashMap<WordId, Vec<(u64, f64)>>,
    entries: BTreeMap<u64, BowVector>,
}

impl BowDatabase {
    /// Empty database.
    pub fn new() -> Self {
        Self::default()
    }

    /// Number of entries.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when empty.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Adds (or replaces) entry `id`.
    pub fn add(&mut self, id: u64, bow: BowVector) {
        self.erase(id);
        for (w, v) in bow.iter() {
            self.inverted.entry(w).or_default().push((id, v));
        }
        self.entries.insert(id, bow);
    }

    /// Removes entry `id` (a culled keyframe); returns whether it was present.
    pub fn erase(&mut self, id: u64) -> bool {
        let Some(bow) = self.entries.remove(&id) else {
            return false;
        };
        for (w, _) in bow.iter() {
            if let Some(list) = self.inverted.get_mut(&w) {
                list.retain(|(e, _)| *e != id);
                if list.is_empty() {
                    self.inverted.remove(&w);
                }
            }
        }
        true
    }

    /// The stored vector of an entry.
    pub fn get(&self, id: u64) -> Option<&BowVector> {
        self.entries.get(&id)
    }

    /// Entries most similar to `bow`, skipping those for which `exclude(id)` is true (e.g. the
    /// covisible keyframes of the query in loop detection).
    pub fn query(
        &self,
        bow: &BowVector,
        options: &QueryOptions,
        exclude: &dyn Fn(u64) -> bool,
    ) -> Vec<QueryResult> {
        // Shared-word counts and partial L1 sums in one pass over the inverted lists.
        let mut acc: HashMap<u64, (usize, f64)> = HashMap::new();
        for (w, qv) in bow.iter() {
            if let Some(list) = self.inverted.get(&w) {
                for &(id, ev) in list {
                    if exclude(id) {
                        continue;
                    }
                    let e = acc.entry(id).or_insert((0, 0.0));
                    e.0 += 1;
                    e.1 += (qv - ev).abs() - qv.abs() - ev.abs();
                }
            }
        }
        let max_common = acc.values().map(|(c, _)| *c).max().unwrap_or(0);
        let min_common = (options.min_common_ratio * max_common as f64).ceil() as usize;
        let mut out: Vec<QueryResult> = acc
            .into_iter()
            .filter(|(_, (c, _))| *c >= min_common)
            .map(|(id, (c, s))| QueryResult {
                id,
                score: -0.5 * s,
                common_words: c,
            })
            .filter(|r| r.score >= options.min_score)
            .collect();
        out.sort_by(|a, b| b.score.total_cmp(&a.score).then(a.id.cmp(&b.id)));
        if options.max_results > 0 {
            out.truncate(options.max_results);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bow(pairs: &[(WordId, f64)]) -> BowVector {
        let mut b = BowVector::from_pairs(pairs.iter().copied());
        b.normalise_l1();
        b
    }

    #[test]
    fn query_ranks_by_l1_score_and_respects_exclusions() {
        let mut db = BowDatabase::new();
        let a = bow(&[(1, 1.0), (2, 1.0), (3, 1.0)]);
        let b = bow(&[(1, 1.0), (2, 1.0), (9, 1.0)]);
        let c = bow(&[(7, 1.0), (8, 1.0)]);
        db.add(10, a.clone());
        db.add(11, b.clone());
        db.add(12, c);
        let all = QueryOptions {
            min_common_ratio: 0.0,
            ..Default::default()
        };
        let r = db.query(&a, &all, &|_| false);
        assert_eq!(r.len(), 2, "entry 12 shares no word");
        assert_eq!((r[0].id, r[1].id), (10, 11));
        assert!((r[0].score - 1.0).abs() < 1e-12);
        assert!((r[1].score - a.l1_score(&b)).abs() < 1e-12);
        assert_eq!(r[1].common_words, 2);
        // The 0.8 common-word filter drops entry 11 (2 < 0.8 · 3).
        let r = db.query(&a, &QueryOptions::default(), &|_| false);
        assert_eq!(r.iter().map(|x| x.id).collect::<Vec<_>>(), vec![10]);
        let r = db.query(&a, &all, &|id| id == 10);
        assert_eq!(r[0].id, 11);
        assert!(db.erase(11));
        assert!(!db.erase(11));
        assert_eq!(db.query(&a, &all, &|id| id == 10).len(), 0);
        assert_eq!(db.len(), 2);
    }
}
