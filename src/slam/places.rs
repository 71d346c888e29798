//! Image retrieval over the keyframe buffer: each keyframe's bag-of-words vector (ORB
//! descriptors of its image through a vocabulary, [`crate::place`]) in a place database that
//! follows the buffer's indexing, and the retrieval pairs of a global pass.
//!
//! # Retrieval pairs (DPV-SLAM, Lipson, Teed & Deng 2024, §3.3 "classical loop closure")
//! Frame distance finds a revisit only while the current poses put the two keyframes near each
//! other; after drift they do not. Images do not drift: for keyframe `i` of the active range
//! the database returns the keyframes `j` scoring
//!
//! ```text
//! s(i, j) ≥ max(s_min, ρ · min_{0 < |i − k| ≤ 2} s(i, k)),   |i − j| ≥ g
//! ```
//!
//! with `s` DBoW2's L1 score ([`crate::place::BowVector::score`]), `s_min` the absolute floor
//! (`backend.retrieval_min_score`), `ρ` `backend.retrieval_neighbour_factor` (ORB-SLAM's
//! normalisation by the neighbours, T-RO 2015 §VII-A, has `ρ = 1`) and `g` the least gap (the
//! neighbourhood's `radius + 2`), the best `backend.retrieval_per_keyframe` of them. Each
//! unordered pair is kept once, with its better score.
//!
//! # Indexing
//! Entries carry ids of their own, increasing with the buffer's order, so that removing
//! keyframe `k` ([`KeyframePlaces::remove`]) shifts the later keyframes down by one, as
//! [`super::video::KeyframeBuffer::remove`] does, without touching the inverted index.

use super::SlamError;
use crate::place::{BowVector, EntryId, PlaceDatabase, Vocabulary};
use crate::sparse::{OrbConfig, OrbExtractor};
use image::GrayImage;
use std::sync::Arc;

/// Levels above the words of the feature vector [`Vocabulary::transform`] is asked for (unused
/// here: only the bag-of-words vector is kept).
const FEATURE_VECTOR_LEVELS_UP: usize = 0;

/// A keyframe's temporal neighbours for the score normalisation: `i ± 1 ..= i ± 2`.
pub(crate) const NEIGHBOUR_SPAN: usize = 2;

/// Bag-of-words vectors of images: ORB at input resolution through a vocabulary.
pub(crate) struct PlaceEncoder {
    vocabulary: Arc<Vocabulary>,
    orb: OrbExtractor,
}

impl PlaceEncoder {
    /// An encoder of `n_features` ORB features per image through `vocabulary`.
    pub fn new(vocabulary: Arc<Vocabulary>, n_features: usize) -> Result<Self, SlamError> {
        let orb = OrbExtractor::new(OrbConfig {
            n_features,
            ..OrbConfig::default()
        })
        .map_err(|e| SlamError::Input(format!("backend.retrieval_features: {e}")))?;
        Ok(Self { vocabulary, orb })
    }

    /// The words of the vocabulary.
    pub fn n_words(&self) -> usize {
        self.vocabulary.n_words()
    }

    /// The bag-of-words vector of `image`.
    pub fn encode(&self, image: &GrayImage) -> Result<BowVector, SlamError> {
        let features = self
            .orb
            .extract(image)
            .map_err(|e| SlamError::Input(format!("retrieval features: {e}")))?;
        Ok(self
            .vocabulary
            .transform(&features.descriptors, FEATURE_VECTOR_LEVELS_UP)
            .0)
    }
}

/// Settings of [`KeyframePlaces::retrieval_pairs`] (module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct RetrievalParams {
    /// `s_min`.
    pub min_score: f64,
    /// `ρ`.
    pub neighbour_factor: f64,
    /// Pairs kept per keyframe at most.
    pub per_keyframe: usize,
    /// `g`: the least `|i − j|`.
    pub min_gap: usize,
}

/// A retrieval pair `i < j` and its score.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct RetrievalPair {
    /// The older keyframe.
    pub i: usize,
    /// The newer keyframe.
    pub j: usize,
    /// `s(i, j)`.
    pub score: f64,
}

/// The place database of the keyframe buffer, indexed like it (module docs).
#[derive(Clone, Debug, Default)]
pub(crate) struct KeyframePlaces {
    database: PlaceDatabase,
    /// Per keyframe, its entry id (in the database only when it has a vector), increasing.
    entries: Vec<EntryId>,
    next_entry: EntryId,
}

impl KeyframePlaces {
    /// An empty database for a vocabulary of `n_words` words.
    pub fn new(n_words: usize) -> Self {
        Self {
            database: PlaceDatabase::new(n_words),
            entries: Vec::new(),
            next_entry: 0,
        }
    }

    /// Keyframes followed (with or without a vector).
    #[cfg(test)]
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Appends the next keyframe with its vector, if it has one.
    pub fn push(&mut self, bow: Option<BowVector>) {
        let e = self.next_entry;
        self.next_entry += 1;
        if let Some(bow) = bow {
            self.database.add(e, bow);
        }
        self.entries.push(e);
    }

    /// Removes keyframe `k`; later keyframes shift down by one (nothing if `k` is beyond the
    /// keyframes followed).
    pub fn remove(&mut self, k: usize) {
        if k < self.entries.len() {
            let e = self.entries.remove(k);
            self.database.remove(e);
        }
    }

    /// The vector of keyframe `k`.
    pub fn bow(&self, k: usize) -> Option<&BowVector> {
        self.entries.get(k).and_then(|&e| self.database.bow(e))
    }

    /// The keyframe of `entry`: entries increase with the keyframe index.
    fn keyframe_of(&self, entry: EntryId) -> Option<usize> {
        self.entries.binary_search(&entry).ok()
    }

    /// The keyframes scoring with `k`'s vector, except those `exclude` names, with their
    /// scores, by increasing keyframe.
    pub fn query(&self, k: usize, exclude: &dyn Fn(usize) -> bool) -> Vec<(usize, f64)> {
        let Some(bow) = self.bow(k) else {
            return Vec::new();
        };
        let mut out: Vec<(usize, f64)> = self
            .database
            .query(bow, &|_| false)
            .into_iter()
            .filter_map(|m| self.keyframe_of(m.entry).map(|j| (j, m.score)))
            .filter(|&(j, _)| j != k && !exclude(j))
            .collect();
        out.sort_by_key(|m| m.0);
        out
    }

    /// The retrieval pairs among keyframes `start..end` (module docs), by decreasing score
    /// (ties by increasing `(i, j)`).
    pub fn retrieval_pairs(
        &self,
        start: usize,
        end: usize,
        params: &RetrievalParams,
    ) -> Vec<RetrievalPair> {
        let end = end.min(self.entries.len());
        let mut best: std::collections::BTreeMap<(usize, usize), f64> =
            std::collections::BTreeMap::new();
        for i in start..end {
            let Some(bow) = self.bow(i) else {
                continue;
            };
            let lo = i.saturating_sub(NEIGHBOUR_SPAN);
            let hi = (i + NEIGHBOUR_SPAN + 1).min(self.entries.len());
            let reference = (lo..hi)
                .filter(|&k| k != i)
                .filter_map(|k| self.bow(k).map(|b| bow.score(b)))
                .fold(f64::INFINITY, f64::min);
            if !reference.is_finite() {
                continue;
            }
            let threshold = params.min_score.max(params.neighbour_factor * reference);
            let mut found = self.query(i, &|j| {
                j < start || j >= end || i.abs_diff(j) < params.min_gap
            });
            found.retain(|m| m.1 >= threshold);
            found.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
            for &(j, score) in found.iter().take(params.per_keyframe) {
                let key = (i.min(j), i.max(j));
                let s = best.entry(key).or_insert(score);
                *s = s.max(score);
            }
        }
        let mut pairs: Vec<RetrievalPair> = best
            .into_iter()
            .map(|((i, j), score)| RetrievalPair { i, j, score })
            .collect();
        pairs.sort_by(|a, b| {
            b.score
                .total_cmp(&a.score)
                .then((a.i, a.j).cmp(&(b.i, b.j)))
        });
        pairs
    }

    /// Bytes of the vectors and the inverted index.
    pub fn memory_bytes(&self) -> usize {
        // Each word of a vector is held twice: in the vector and in its inverted list.
        let per_word = std::mem::size_of::<(u32, f32)>() + std::mem::size_of::<(EntryId, f32)>();
        (0..self.entries.len())
            .filter_map(|k| self.bow(k))
            .map(|b| b.len() * per_word)
            .sum::<usize>()
            + self.entries.len() * std::mem::size_of::<EntryId>()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A vector of the given words, equal weights.
    fn bow(words: &[u32]) -> BowVector {
        let v = 1.0 / words.len() as f32;
        BowVector(words.iter().map(|&w| (w, v)).collect())
    }

    #[test]
    fn the_database_follows_keyframe_removal() {
        let mut places = KeyframePlaces::new(16);
        // Keyframes 0..5; 1 has no vector; 4 sees the place of 0.
        places.push(Some(bow(&[0, 1, 2, 3])));
        places.push(None);
        places.push(Some(bow(&[4, 5, 6])));
        places.push(Some(bow(&[7, 8, 9])));
        places.push(Some(bow(&[0, 1, 2, 10])));
        assert_eq!(places.len(), 5);
        let q = places.query(4, &|_| false);
        assert_eq!(q.len(), 1);
        assert_eq!(q[0].0, 0);
        assert!((q[0].1 - 0.75).abs() < 1e-6, "{}", q[0].1);
        // Removing keyframe 2 shifts 3 and 4 down by one.
        places.remove(2);
        assert_eq!(places.len(), 4);
        assert_eq!(places.bow(2), Some(&bow(&[7, 8, 9])));
        assert_eq!(places.bow(3), Some(&bow(&[0, 1, 2, 10])));
        assert_eq!(places.query(3, &|_| false)[0].0, 0);
        assert_eq!(places.query(0, &|_| false)[0].0, 3);
        // Removing the keyframe without a vector shifts too, and the old words are gone.
        places.remove(1);
        assert_eq!(places.query(0, &|_| false)[0].0, 2);
        places.remove(0);
        assert!(places.query(1, &|_| false).is_empty());
        assert_eq!(places.len(), 2);
        // Beyond the end: nothing.
        places.remove(7);
        assert_eq!(places.len(), 2);
    }

    #[test]
    fn retrieval_pairs_pass_the_neighbour_normalised_threshold_beyond_the_gap() {
        let mut places = KeyframePlaces::new(256);
        // Out along a corridor of places (keyframe k sees words 2k..2k+8, its neighbours share
        // 6 or 4 of them) and back: keyframe 10 − m revisits m's place, one word changed.
        let place = |k: u32| (2 * k..2 * k + 8).collect::<Vec<u32>>();
        for k in 0..6 {
            places.push(Some(bow(&place(k))));
        }
        for k in 6..11u32 {
            let mut words = place(10 - k);
            words.pop();
            words.push(200 + k);
            places.push(Some(bow(&words)));
        }
        let params = RetrievalParams {
            min_score: 0.05,
            neighbour_factor: 1.0,
            per_keyframe: 1,
            min_gap: 4,
        };
        let pairs = |p: &RetrievalParams, start: usize| {
            places
                .retrieval_pairs(start, 11, p)
                .iter()
                .map(|p| (p.i, p.j))
                .collect::<Vec<_>>()
        };
        // The revisits (score 7/8), then 6's best beyond the gap: 2 (1/2), which passes 6's
        // lowest neighbour score (3/8); with factor 1.4 (6's threshold 0.525, 2's 0.7) it
        // does not.
        assert_eq!(
            pairs(&params, 0),
            vec![(0, 10), (1, 9), (2, 8), (3, 7), (2, 6)]
        );
        let stricter = RetrievalParams {
            neighbour_factor: 1.4,
            ..params
        };
        assert_eq!(pairs(&stricter, 0), vec![(0, 10), (1, 9), (2, 8), (3, 7)]);
        // Two per keyframe: more pairs, none within the gap.
        let two = pairs(
            &RetrievalParams {
                per_keyframe: 2,
                ..params
            },
            0,
        );
        assert!(
            two.len() > 5 && two.iter().all(|p| p.1 - p.0 >= 4),
            "{two:?}"
        );
        // A floor above every score keeps none; a range from 3 on keeps only pairs inside it.
        let floor = RetrievalParams {
            min_score: 0.9,
            ..params
        };
        assert!(pairs(&floor, 0).is_empty());
        let late = pairs(&params, 3);
        assert!(
            !late.is_empty() && late.iter().all(|p| p.0 >= 3),
            "{late:?}"
        );
    }
}
