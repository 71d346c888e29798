//! The place database: an inverted index from words to the entries (keyframes) whose
//! bag-of-words vectors hold them, a query that scores only entries sharing words with the
//! query, candidate grouping and the consistency test of loop detection (ORB-SLAM T-RO 2015
//! §VII-A; `KeyFrameDatabase::DetectLoopCandidates`, `LoopClosing::DetectLoop`).
//!
//! - **Score** of an entry: DBoW2's L1 score ([`BowVector::score`]), accumulated word by word
//!   from the inverted lists, so a query costs the length of the lists of its words. The lists
//!   hold *slots* (dense indices of the entries, reused after a removal), so that the scores
//!   accumulate in an array rather than a map.
//! - **Candidates** ([`PlaceDatabase::candidates`]): the entries that share at least
//!   `min_common_ratio` of the most words any entry shares with the query and score at least
//!   `min_score` (the caller passes the lowest score of the query's own neighbours, ORB-SLAM's
//!   normalisation by the best neighbour); each is scored with its neighbours that are
//!   candidates too (its *group*), and the groups within `group_ratio` of the best group score
//!   give their best entry.
//! - **Consistency** ([`Consistency`]): a candidate is accepted once its group has overlapped a
//!   candidate group of each of the previous `required` queries in a row.

use super::vocab::{BowVector, WordId};
use std::collections::{BTreeMap, BTreeSet};

/// An entry's identifier (the caller's keyframe id).
pub type EntryId = usize;

/// A scored entry.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PlaceMatch {
    /// The entry.
    pub entry: EntryId,
    /// L1 score in `[0, 1]`.
    pub score: f64,
    /// Words it shares with the query.
    pub common_words: usize,
}

/// Parameters of [`PlaceDatabase::candidates`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CandidateParams {
    /// Least score (the caller's normalisation, e.g. the lowest score of the query's
    /// neighbours).
    pub min_score: f64,
    /// Least fraction of the most words shared by any entry (ORB-SLAM: 0.8).
    pub min_common_ratio: f64,
    /// Fraction of the best group score a group needs (ORB-SLAM: 0.75).
    pub group_ratio: f64,
}

impl Default for CandidateParams {
    fn default() -> Self {
        Self {
            min_score: 0.0,
            min_common_ratio: 0.8,
            group_ratio: 0.75,
        }
    }
}

/// A dense index of an entry in the inverted lists.
type Slot = u32;

/// The inverted index over the entries' bag-of-words vectors.
#[derive(Clone, Debug, Default)]
pub struct PlaceDatabase {
    /// Per word, the slots holding it with their values.
    inverted: Vec<Vec<(Slot, f32)>>,
    /// Per entry, its slot and vector.
    bows: BTreeMap<EntryId, (Slot, BowVector)>,
    /// The entry of each slot (meaningful while the slot is in use).
    slots: Vec<EntryId>,
    /// Slots free for reuse.
    free: Vec<Slot>,
}

impl PlaceDatabase {
    /// An empty database for a vocabulary of `n_words` words.
    pub fn new(n_words: usize) -> Self {
        Self {
            inverted: vec![Vec::new(); n_words],
            bows: BTreeMap::new(),
            slots: Vec::new(),
            free: Vec::new(),
        }
    }

    /// The number of entries.
    pub fn len(&self) -> usize {
        self.bows.len()
    }

    /// No entries.
    pub fn is_empty(&self) -> bool {
        self.bows.is_empty()
    }

    /// The vector of `entry`.
    pub fn bow(&self, entry: EntryId) -> Option<&BowVector> {
        self.bows.get(&entry).map(|b| &b.1)
    }

    /// Adds (or replaces) `entry` with vector `bow`.
    pub fn add(&mut self, entry: EntryId, bow: BowVector) {
        self.remove(entry);
        let slot = match self.free.pop() {
            Some(s) => {
                self.slots[s as usize] = entry;
                s
            }
            None => {
                self.slots.push(entry);
                (self.slots.len() - 1) as Slot
            }
        };
        for &(w, v) in &bow.0 {
            let w = w as usize;
            if w >= self.inverted.len() {
                self.inverted.resize(w + 1, Vec::new());
            }
            self.inverted[w].push((slot, v));
        }
        self.bows.insert(entry, (slot, bow));
    }

    /// Removes `entry` (nothing if absent).
    pub fn remove(&mut self, entry: EntryId) {
        if let Some((slot, bow)) = self.bows.remove(&entry) {
            for &(w, _) in &bow.0 {
                self.inverted[w as usize].retain(|e| e.0 != slot);
            }
            self.free.push(slot);
        }
    }

    /// Every entry sharing a word with `bow`, except those `exclude` names, with its score and
    /// the number of shared words, by increasing entry.
    pub fn query(&self, bow: &BowVector, exclude: &dyn Fn(EntryId) -> bool) -> Vec<PlaceMatch> {
        // Per slot: the score sum and the shared words (a free slot is in no list). With the
        // values of both vectors non-negative (TF-IDF), `|a| + |b| − |a − b| = 2 min(a, b)`,
        // so the score is the sum of the minima.
        let mut acc: Vec<(f32, u32)> = vec![(0.0, 0); self.slots.len()];
        for &(w, q) in &bow.0 {
            let Some(list) = self.inverted.get(w as usize) else {
                continue;
            };
            let q = q.abs();
            for &(slot, v) in list {
                let a = &mut acc[slot as usize];
                a.0 += q.min(v.abs());
                a.1 += 1;
            }
        }
        let mut out: Vec<PlaceMatch> = acc
            .into_iter()
            .zip(&self.slots)
            .filter(|(a, e)| a.1 > 0 && !exclude(**e))
            .map(|((s, common_words), &entry)| PlaceMatch {
                entry,
                score: f64::from(s),
                common_words: common_words as usize,
            })
            .collect();
        out.sort_unstable_by_key(|m| m.entry);
        out
    }

    /// The best `n` entries by score (ties by increasing entry), except those `exclude` names.
    pub fn best(
        &self,
        bow: &BowVector,
        n: usize,
        exclude: &dyn Fn(EntryId) -> bool,
    ) -> Vec<PlaceMatch> {
        let mut all = self.query(bow, exclude);
        all.sort_by(|a, b| b.score.total_cmp(&a.score).then(a.entry.cmp(&b.entry)));
        all.truncate(n);
        all
    }

    /// Loop or relocalisation candidates of `bow` (module docs): `exclude` names the entries
    /// not to consider (the query's own neighbours), `neighbours(e)` an entry's best
    /// neighbours for the group score. By decreasing group score.
    pub fn candidates(
        &self,
        bow: &BowVector,
        params: &CandidateParams,
        exclude: &dyn Fn(EntryId) -> bool,
        neighbours: &dyn Fn(EntryId) -> Vec<EntryId>,
    ) -> Vec<PlaceMatch> {
        let all = self.query(bow, exclude);
        let max_common = all.iter().map(|m| m.common_words).max().unwrap_or(0);
        let min_common = (params.min_common_ratio * max_common as f64).ceil() as usize;
        let kept: BTreeMap<EntryId, PlaceMatch> = all
            .into_iter()
            .filter(|m| m.common_words >= min_common.max(1) && m.score >= params.min_score)
            .map(|m| (m.entry, m))
            .collect();
        let mut groups: Vec<(f64, PlaceMatch)> = kept
            .values()
            .map(|m| {
                let mut total = m.score;
                let mut best = *m;
                for n in neighbours(m.entry) {
                    if let Some(o) = kept.get(&n)
                        && n != m.entry
                    {
                        total += o.score;
                        if o.score > best.score {
                            best = *o;
                        }
                    }
                }
                (total, best)
            })
            .collect();
        let best_total = groups.iter().map(|g| g.0).fold(0.0, f64::max);
        groups.retain(|g| g.0 >= params.group_ratio * best_total);
        groups.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.entry.cmp(&b.1.entry)));
        let mut seen = BTreeSet::new();
        groups
            .into_iter()
            .filter(|g| seen.insert(g.1.entry))
            .map(|g| g.1)
            .collect()
    }

    /// The words of the vocabulary the database was made for.
    pub fn n_words(&self) -> usize {
        self.inverted.len()
    }

    /// The entries holding `word`, with their values.
    pub fn entries_with(&self, word: WordId) -> impl Iterator<Item = (EntryId, f32)> + '_ {
        self.inverted
            .get(word as usize)
            .into_iter()
            .flatten()
            .map(|&(slot, v)| (self.slots[slot as usize], v))
    }
}

/// The consistency test of loop detection (module docs): groups of candidates that persist
/// over `required` consecutive queries.
#[derive(Clone, Debug)]
pub struct Consistency {
    required: usize,
    groups: Vec<(BTreeSet<EntryId>, usize)>,
}

impl Consistency {
    /// A test that accepts a candidate whose group overlapped one of each of the previous
    /// `required` queries (ORB-SLAM: 3).
    pub fn new(required: usize) -> Self {
        Self {
            required,
            groups: Vec::new(),
        }
    }

    /// Updates the test with the candidate groups of one query (each candidate with its
    /// group: the candidate and its neighbours) and returns the candidates accepted, in the
    /// order given. A query without candidates resets the test.
    pub fn update(&mut self, candidates: &[(EntryId, BTreeSet<EntryId>)]) -> Vec<EntryId> {
        let mut next: Vec<(BTreeSet<EntryId>, usize)> = Vec::new();
        let mut accepted = Vec::new();
        let mut extended = vec![false; self.groups.len()];
        for (entry, group) in candidates {
            let mut consistent_with_any = false;
            let mut count_best = 0;
            for (g, (prev, count)) in self.groups.iter().enumerate() {
                if prev.intersection(group).next().is_some() {
                    consistent_with_any = true;
                    let c = count + 1;
                    count_best = count_best.max(c);
                    if !extended[g] {
                        next.push((group.clone(), c));
                        extended[g] = true;
                    }
                }
            }
            if !consistent_with_any {
                next.push((group.clone(), 0));
            }
            if count_best >= self.required && !accepted.contains(entry) {
                accepted.push(*entry);
            }
        }
        self.groups = next;
        accepted
    }

    /// Forgets every group (after a loop is closed).
    pub fn reset(&mut self) {
        self.groups.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bow(words: &[(u32, f32)]) -> BowVector {
        let s: f32 = words.iter().map(|w| w.1).sum();
        BowVector(words.iter().map(|&(w, v)| (w, v / s)).collect())
    }

    #[test]
    fn query_scores_match_the_direct_score() {
        let mut db = PlaceDatabase::new(10);
        let a = bow(&[(0, 1.0), (3, 2.0), (7, 1.0)]);
        let b = bow(&[(1, 1.0), (3, 1.0)]);
        let c = bow(&[(5, 1.0)]);
        db.add(10, a.clone());
        db.add(11, b.clone());
        db.add(12, c);
        let q = bow(&[(3, 1.0), (7, 1.0), (9, 1.0)]);
        let m = db.query(&q, &|_| false);
        assert_eq!(m.len(), 2);
        assert_eq!((m[0].entry, m[0].common_words), (10, 2));
        assert!((m[0].score - q.score(&a)).abs() < 1e-6);
        assert!((m[1].score - q.score(&b)).abs() < 1e-6);
        assert_eq!(db.query(&q, &|e| e == 10).len(), 1);
        db.remove(10);
        assert_eq!(db.query(&q, &|_| false).len(), 1);
        assert_eq!(db.len(), 2);
        assert!(db.entries_with(0).next().is_none());
        // A freed slot is reused and the new entry scores as its own vector.
        db.add(13, a.clone());
        let m = db.query(&q, &|_| false);
        assert_eq!(m.iter().map(|m| m.entry).collect::<Vec<_>>(), vec![11, 13]);
        assert!((m[1].score - q.score(&a)).abs() < 1e-6);
        assert_eq!(
            db.entries_with(3).map(|e| e.0).collect::<Vec<_>>(),
            vec![11, 13]
        );
    }

    #[test]
    fn candidates_come_from_the_best_group() {
        let mut db = PlaceDatabase::new(8);
        // 1, 2 and 3 are one place (neighbours), 5 another that shares fewer words.
        db.add(1, bow(&[(0, 1.0), (1, 1.0), (2, 1.0), (3, 1.0)]));
        db.add(2, bow(&[(0, 1.0), (1, 1.0), (2, 1.0), (4, 1.0)]));
        db.add(3, bow(&[(0, 1.0), (1, 1.0), (2, 1.0), (3, 1.0), (4, 1.0)]));
        db.add(5, bow(&[(0, 1.0), (6, 1.0)]));
        let q = bow(&[(0, 1.0), (1, 1.0), (2, 1.0), (3, 1.0)]);
        let neighbours = |e: EntryId| match e {
            1 => vec![2, 3],
            2 => vec![1, 3],
            3 => vec![1, 2],
            _ => vec![],
        };
        let c = db.candidates(&q, &CandidateParams::default(), &|_| false, &neighbours);
        assert_eq!(c.iter().map(|m| m.entry).collect::<Vec<_>>(), vec![1]);
        let strict = CandidateParams {
            min_score: 1.1,
            ..Default::default()
        };
        assert!(
            db.candidates(&q, &strict, &|_| false, &neighbours)
                .is_empty()
        );
    }

    #[test]
    fn consistency_needs_consecutive_overlapping_groups() {
        let g = |v: &[usize]| v.iter().copied().collect::<BTreeSet<_>>();
        let mut c = Consistency::new(3);
        assert!(c.update(&[(5, g(&[4, 5, 6]))]).is_empty());
        assert!(c.update(&[(6, g(&[5, 6, 7]))]).is_empty());
        assert!(c.update(&[(6, g(&[6, 7]))]).is_empty());
        assert_eq!(c.update(&[(7, g(&[7, 8]))]), vec![7]);
        // A query without candidates breaks the chain.
        assert!(c.update(&[]).is_empty());
        assert!(c.update(&[(7, g(&[7, 8]))]).is_empty());
        // A group that jumps elsewhere starts over.
        let mut c = Consistency::new(2);
        c.update(&[(5, g(&[5]))]);
        c.update(&[(5, g(&[5]))]);
        assert!(c.update(&[(50, g(&[50]))]).is_empty());
    }
}
