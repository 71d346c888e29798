//! The vocabulary tree: hierarchical k-majority clustering of binary descriptors with TF-IDF
//! word weights (Gálvez-López & Tardós 2012, §III; DBoW2's `TemplatedVocabulary`).
//!
//! - **Training** clusters the descriptors of a set of training images into `k` groups by
//!   k-majority (k-means with the Hamming distance; a centre is the bitwise majority of its
//!   members) seeded by k-means++, then each group again, down to `levels` levels. The leaves
//!   are the *words*. A word's weight is its inverse document frequency
//!   `idf(w) = ln(N / n_w)`: `N` training images, `n_w` of them containing `w`.
//! - **Transform** takes a descriptor from the root down, to the nearest child at each level
//!   (least Hamming distance, the first on ties), to its word. An image's bag-of-words vector
//!   is `v_w = tf(w) · idf(w)` with `tf(w)` the fraction of its descriptors that fall in `w`,
//!   L1-normalised (DBoW2's TF-IDF with L1 scoring). The *feature vector* (DBoW2's direct
//!   index) groups the descriptors by their ancestor `levels_up` levels above the word, which
//!   narrows descriptor matching between two images to descriptors under the same node.
//! - Training is deterministic: each node's clustering draws from its own seeded stream, so the
//!   tree does not depend on the number of threads.
//!
//! # File format (`.bin`, little-endian)
//! `"DNSAVOC1"`, `k: u32`, `levels: u32`, `n_nodes: u32`, then per node in breadth-first order:
//! `first_child: u32`, `n_children: u32` (0 for a word), `weight: f32`, `descriptor: [u8; 32]`.
//! Node 0 is the root (its descriptor unused); a node's children are contiguous.
//! ORB-SLAM's text vocabulary (`ORBvoc.txt`) loads with [`Vocabulary::load_orbslam_txt`].

use crate::sparse::Descriptor;
use crate::sparse::hamming_distance;
use rand::{Rng, SeedableRng};
use rayon::prelude::*;
use std::collections::BTreeMap;
use std::path::Path;

const MAGIC: &[u8; 8] = b"DNSAVOC1";
const NODE_BYTES: usize = 4 + 4 + 4 + 32;
/// Iterations of k-majority per node at most.
const MAX_KMEANS_ITERATIONS: usize = 25;

/// A word's index, `0..n_words`.
pub type WordId = u32;
/// A node's index in the tree, `0..n_nodes` (0 is the root).
pub type NodeId = u32;

/// Errors of the vocabulary.
#[derive(Debug, thiserror::Error)]
pub enum VocabError {
    /// Reading or writing a file.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The file is not a vocabulary of the expected format.
    #[error("{path}: {what}")]
    Format {
        /// The file.
        path: String,
        /// What was wrong, with what was expected.
        what: String,
    },
    /// Training parameters or data out of range.
    #[error("vocabulary training: {0}")]
    Training(String),
}

/// Training parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VocabParams {
    /// Branching factor `k` (≥ 2).
    pub k: usize,
    /// Levels `L` below the root (≥ 1): at most `k^L` words.
    pub levels: usize,
    /// Seed of the k-means++ draws.
    pub seed: u64,
}

impl Default for VocabParams {
    fn default() -> Self {
        Self {
            k: 10,
            levels: 5,
            seed: 0,
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
struct Node {
    descriptor: Descriptor,
    first_child: u32,
    n_children: u32,
    /// IDF weight (words only).
    weight: f32,
    parent: u32,
    /// Word id, for words.
    word: Option<WordId>,
    level: u8,
}

/// A sparse bag-of-words vector: `(word, value)` by increasing word, L1-normalised.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct BowVector(pub Vec<(WordId, f32)>);

impl BowVector {
    /// The number of distinct words.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// No words.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }

    /// DBoW2's L1 score `1 − ½‖a − b‖₁` of two L1-normalised vectors, in `[0, 1]` (1: the
    /// same vector), from the words they share: `½ Σ (|a_w| + |b_w| − |a_w − b_w|)`.
    pub fn score(&self, other: &BowVector) -> f64 {
        let (a, b) = (&self.0, &other.0);
        let (mut i, mut j) = (0, 0);
        let mut s = 0.0f64;
        while i < a.len() && j < b.len() {
            match a[i].0.cmp(&b[j].0) {
                std::cmp::Ordering::Less => i += 1,
                std::cmp::Ordering::Greater => j += 1,
                std::cmp::Ordering::Equal => {
                    let (x, y) = (f64::from(a[i].1), f64::from(b[j].1));
                    s += x.abs() + y.abs() - (x - y).abs();
                    i += 1;
                    j += 1;
                }
            }
        }
        0.5 * s
    }
}

/// DBoW2's direct index: descriptor indices grouped by their ancestor node, by increasing node.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FeatureVector(pub BTreeMap<NodeId, Vec<usize>>);

impl FeatureVector {
    /// Pairs of descriptor-index lists under the same node of `self` and `other`.
    pub fn common<'a>(
        &'a self,
        other: &'a FeatureVector,
    ) -> impl Iterator<Item = (&'a [usize], &'a [usize])> + 'a {
        self.0
            .iter()
            .filter_map(move |(n, a)| other.0.get(n).map(|b| (a.as_slice(), b.as_slice())))
    }
}

/// A vocabulary tree with TF-IDF weights (module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct Vocabulary {
    k: usize,
    levels: usize,
    nodes: Vec<Node>,
    /// Node of each word.
    words: Vec<NodeId>,
}

/// The default vocabulary's file, relative to the repository (models/README.md).
pub const BUILTIN_PATH: &str = "models/vocab/densa_orb_k10_l4.bin";

/// The default vocabulary's bytes ([`BUILTIN_PATH`]), built into densa.
pub const BUILTIN_BYTES: &[u8] = include_bytes!("../../models/vocab/densa_orb_k10_l4.bin");

static BUILTIN: std::sync::LazyLock<std::sync::Arc<Vocabulary>> = std::sync::LazyLock::new(|| {
    std::sync::Arc::new(
        Vocabulary::from_bytes(BUILTIN_BYTES).expect("the committed vocabulary parses"),
    )
});

impl Vocabulary {
    /// The default vocabulary built into densa ([`BUILTIN_PATH`], models/README.md).
    pub fn builtin() -> std::sync::Arc<Vocabulary> {
        BUILTIN.clone()
    }

    /// A vocabulary from `path`: densa's binary format, or ORB-SLAM's text format for a
    /// `.txt` file.
    pub fn load_any(path: &Path) -> Result<Self, VocabError> {
        if path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("txt"))
        {
            Self::load_orbslam_txt(path)
        } else {
            Self::load(path)
        }
    }

    /// Branching factor.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Levels below the root.
    pub fn levels(&self) -> usize {
        self.levels
    }

    /// The number of words.
    pub fn n_words(&self) -> usize {
        self.words.len()
    }

    /// The number of nodes, root included.
    pub fn n_nodes(&self) -> usize {
        self.nodes.len()
    }

    /// The IDF weight of `word`.
    pub fn word_weight(&self, word: WordId) -> f32 {
        self.nodes[self.words[word as usize] as usize].weight
    }

    /// Trains a vocabulary on `images` (each a set of descriptors); `progress` is told the
    /// fraction done (clustering of the top-level groups) as it goes.
    pub fn train(
        images: &[Vec<Descriptor>],
        params: VocabParams,
        progress: &(dyn Fn(f64) + Sync),
    ) -> Result<Self, VocabError> {
        if params.k < 2 || params.k > 255 {
            return Err(VocabError::Training(format!(
                "k = {} (expected 2..=255)",
                params.k
            )));
        }
        if params.levels == 0 || params.levels > 8 {
            return Err(VocabError::Training(format!(
                "levels = {} (expected 1..=8)",
                params.levels
            )));
        }
        let all: Vec<&Descriptor> = images.iter().flatten().collect();
        if all.len() < params.k {
            return Err(VocabError::Training(format!(
                "{} descriptors in {} images: at least k = {} are needed",
                all.len(),
                images.len(),
                params.k
            )));
        }
        // The tree is built as nested clusters, then flattened breadth-first.
        let top = kmajority(&all, params.k, params.seed, 0);
        let done = std::sync::atomic::AtomicUsize::new(0);
        let n_top = top.len();
        let subtrees: Vec<Cluster> = top
            .into_par_iter()
            .enumerate()
            .map(|(i, (centre, members))| {
                let c = build(centre, members, &params, 1, (i as u64 + 1) * 7919);
                let d = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                progress(d as f64 / n_top as f64);
                c
            })
            .collect();
        let root = Cluster {
            centre: [0; 32],
            children: subtrees,
        };
        let mut vocab = flatten(&root, params.k, params.levels);
        vocab.set_idf(images);
        Ok(vocab)
    }

    fn set_idf(&mut self, images: &[Vec<Descriptor>]) {
        let n_images = images.len().max(1) as f64;
        let mut containing = vec![0usize; self.words.len()];
        let mut seen = vec![usize::MAX; self.words.len()];
        for (i, image) in images.iter().enumerate() {
            for d in image {
                let w = self.word_of(d).0 as usize;
                if seen[w] != i {
                    seen[w] = i;
                    containing[w] += 1;
                }
            }
        }
        for (w, &node) in self.words.iter().enumerate() {
            // A word no training image contains (possible after majority centres) gets the
            // weight of one that a single image contains.
            let n = containing[w].max(1) as f64;
            self.nodes[node as usize].weight = (n_images / n).ln() as f32;
        }
    }

    /// The word of descriptor `d` and its ancestor `levels_up` levels above the word (the word
    /// itself for 0, never above the root's children).
    pub fn word_of_with_node(&self, d: &Descriptor, levels_up: usize) -> (WordId, NodeId) {
        let mut path: [u32; 9] = [0; 9];
        let mut depth = 0;
        let mut node = 0u32;
        loop {
            let n = &self.nodes[node as usize];
            if n.n_children == 0 {
                break;
            }
            let mut best = (u32::MAX, n.first_child);
            for c in n.first_child..n.first_child + n.n_children {
                let dist = hamming_distance(d, &self.nodes[c as usize].descriptor);
                if dist < best.0 {
                    best = (dist, c);
                }
            }
            node = best.1;
            depth += 1;
            path[depth] = node;
        }
        let word = self.nodes[node as usize].word.unwrap_or(0);
        let up_level = depth.saturating_sub(levels_up).max(1).min(depth);
        (word, path[up_level])
    }

    /// The word of descriptor `d` and its weight.
    pub fn word_of(&self, d: &Descriptor) -> (WordId, f32) {
        let (w, _) = self.word_of_with_node(d, 0);
        (w, self.word_weight(w))
    }

    /// The bag-of-words vector of `descriptors` and their feature vector at `levels_up` levels
    /// above the words (module docs).
    pub fn transform(
        &self,
        descriptors: &[Descriptor],
        levels_up: usize,
    ) -> (BowVector, FeatureVector) {
        let mut bow: BTreeMap<WordId, f32> = BTreeMap::new();
        let mut fv = FeatureVector::default();
        for (i, d) in descriptors.iter().enumerate() {
            let (w, node) = self.word_of_with_node(d, levels_up);
            let weight = self.word_weight(w);
            if weight > 0.0 {
                *bow.entry(w).or_insert(0.0) += weight;
                fv.0.entry(node).or_default().push(i);
            }
        }
        let sum: f32 = bow.values().map(|v| v.abs()).sum();
        let mut v = BowVector(bow.into_iter().collect());
        if sum > 0.0 {
            for e in &mut v.0 {
                e.1 /= sum;
            }
        }
        (v, fv)
    }

    /// Writes the vocabulary in densa's binary format (module docs).
    pub fn save(&self, path: &Path) -> Result<(), VocabError> {
        let mut out = Vec::with_capacity(20 + self.nodes.len() * NODE_BYTES);
        out.extend_from_slice(MAGIC);
        for v in [self.k as u32, self.levels as u32, self.nodes.len() as u32] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        for n in &self.nodes {
            out.extend_from_slice(&n.first_child.to_le_bytes());
            out.extend_from_slice(&n.n_children.to_le_bytes());
            out.extend_from_slice(&n.weight.to_le_bytes());
            out.extend_from_slice(&n.descriptor);
        }
        crate::fsutil::write_atomic(path, |w| w.write_all(&out)).map_err(|source| VocabError::Io {
            path: path.display().to_string(),
            source,
        })
    }

    /// Reads a vocabulary in densa's binary format (module docs).
    pub fn load(path: &Path) -> Result<Self, VocabError> {
        let bytes = std::fs::read(path).map_err(|source| VocabError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_bytes(&bytes).map_err(|what| VocabError::Format {
            path: path.display().to_string(),
            what,
        })
    }

    /// Parses densa's binary format; the error says what was expected.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, String> {
        if bytes.len() < 20 || &bytes[..8] != MAGIC {
            return Err("not a densa vocabulary (expected the header \"DNSAVOC1\")".into());
        }
        let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().expect("4 bytes"));
        let (k, levels, n) = (u32_at(8) as usize, u32_at(12) as usize, u32_at(16) as usize);
        if !(2..=255).contains(&k) || !(1..=8).contains(&levels) {
            return Err(format!(
                "k = {k}, levels = {levels} (expected 2..=255, 1..=8)"
            ));
        }
        if bytes.len() != 20 + n * NODE_BYTES {
            return Err(format!(
                "{} bytes for {n} nodes (expected {})",
                bytes.len(),
                20 + n * NODE_BYTES
            ));
        }
        let mut raw = Vec::with_capacity(n);
        for i in 0..n {
            let o = 20 + i * NODE_BYTES;
            let mut descriptor = [0u8; 32];
            descriptor.copy_from_slice(&bytes[o + 12..o + 44]);
            raw.push((
                u32_at(o),
                u32_at(o + 4),
                f32::from_le_bytes(bytes[o + 8..o + 12].try_into().expect("4 bytes")),
                descriptor,
            ));
        }
        Self::from_raw(k, levels, raw)
    }

    /// A vocabulary from breadth-first `(first_child, n_children, weight, descriptor)` rows,
    /// checked to be a tree whose children follow their parent.
    fn from_raw(
        k: usize,
        levels: usize,
        raw: Vec<(u32, u32, f32, Descriptor)>,
    ) -> Result<Self, String> {
        let n = raw.len();
        if n < 2 {
            return Err(format!("{n} nodes (expected a root with children)"));
        }
        let mut nodes: Vec<Node> = raw
            .into_iter()
            .map(|(first_child, n_children, weight, descriptor)| Node {
                descriptor,
                first_child,
                n_children,
                weight,
                parent: u32::MAX,
                word: None,
                level: 0,
            })
            .collect();
        let mut words = Vec::new();
        for i in 0..n {
            let (fc, nc) = (nodes[i].first_child as usize, nodes[i].n_children as usize);
            if nc == 0 {
                if i == 0 {
                    return Err("the root has no children".into());
                }
                nodes[i].word = Some(words.len() as WordId);
                words.push(i as NodeId);
                continue;
            }
            if nc > k || fc <= i || fc + nc > n {
                return Err(format!(
                    "node {i}: children {fc}..{} (expected at most k = {k} after the node, \
                     within {n} nodes)",
                    fc + nc
                ));
            }
            let level = nodes[i].level + 1;
            if level as usize > levels {
                return Err(format!("node {i}: deeper than {levels} levels"));
            }
            for (c, child) in nodes.iter_mut().enumerate().skip(fc).take(nc) {
                if child.parent != u32::MAX {
                    return Err(format!("node {c} has two parents"));
                }
                child.parent = i as u32;
                child.level = level;
            }
            if !nodes[i].weight.is_finite() {
                return Err(format!(
                    "node {i}: weight {} is not finite",
                    nodes[i].weight
                ));
            }
        }
        if let Some(c) = (1..n).find(|&c| nodes[c].parent == u32::MAX) {
            return Err(format!("node {c} has no parent"));
        }
        if let Some(&w) = words
            .iter()
            .find(|&&w| !nodes[w as usize].weight.is_finite() || nodes[w as usize].weight < 0.0)
        {
            return Err(format!(
                "word node {w}: weight {} (expected finite, ≥ 0)",
                nodes[w as usize].weight
            ));
        }
        Ok(Self {
            k,
            levels,
            nodes,
            words,
        })
    }

    /// Reads ORB-SLAM's text vocabulary (`ORBvoc.txt`, DBoW2's text format with TF-IDF and L1
    /// scoring): a header line `k L scoring weighting`, then one line per node after the root,
    /// `parent is_leaf d0 … d31 weight`, parents before children.
    pub fn load_orbslam_txt(path: &Path) -> Result<Self, VocabError> {
        let fmt = |what: String| VocabError::Format {
            path: path.display().to_string(),
            what,
        };
        let text = std::fs::read_to_string(path).map_err(|source| VocabError::Io {
            path: path.display().to_string(),
            source,
        })?;
        let mut lines = text.lines();
        let header: Vec<i64> = lines
            .next()
            .unwrap_or("")
            .split_whitespace()
            .map(|t| t.parse::<i64>())
            .collect::<Result<_, _>>()
            .map_err(|e| fmt(format!("line 1: {e} (expected `k L scoring weighting`)")))?;
        if header.len() != 4 {
            return Err(fmt("line 1: expected `k L scoring weighting`".into()));
        }
        let (k, levels) = (header[0] as usize, header[1] as usize);
        if header[2] != 0 || header[3] != 0 {
            return Err(fmt(format!(
                "line 1: scoring {} weighting {} (expected 0 0: L1 scoring, TF-IDF)",
                header[2], header[3]
            )));
        }
        // Parent of each node, in file order (node 0 is the root).
        let mut parent: Vec<usize> = vec![usize::MAX];
        let mut desc: Vec<Descriptor> = vec![[0; 32]];
        let mut weight: Vec<f32> = vec![0.0];
        for (ln, line) in lines.enumerate() {
            let t: Vec<&str> = line.split_whitespace().collect();
            if t.is_empty() {
                continue;
            }
            if t.len() != 35 {
                return Err(fmt(format!(
                    "line {}: {} fields (expected parent, is_leaf, 32 descriptor bytes, weight)",
                    ln + 2,
                    t.len()
                )));
            }
            let bad = |what: &str| fmt(format!("line {}: bad {what}", ln + 2));
            let p: usize = t[0].parse().map_err(|_| bad("parent"))?;
            if p >= parent.len() {
                return Err(bad("parent (expected an earlier node)"));
            }
            let mut d = [0u8; 32];
            for (b, s) in d.iter_mut().zip(&t[2..34]) {
                *b = s.parse().map_err(|_| bad("descriptor byte"))?;
            }
            parent.push(p);
            desc.push(d);
            weight.push(t[34].parse().map_err(|_| bad("weight"))?);
        }
        // Renumber breadth-first so that children are contiguous.
        let n = parent.len();
        let mut children: Vec<Vec<usize>> = vec![Vec::new(); n];
        for (c, &p) in parent.iter().enumerate().skip(1) {
            children[p].push(c);
        }
        let mut order = vec![0usize];
        let mut i = 0;
        while i < order.len() {
            let c = children[order[i]].clone();
            order.extend(c);
            i += 1;
        }
        let mut new_id = vec![0u32; n];
        for (ni, &old) in order.iter().enumerate() {
            new_id[old] = ni as u32;
        }
        let raw = order
            .iter()
            .map(|&old| {
                let ch = &children[old];
                let first = ch.first().map(|&c| new_id[c]).unwrap_or(0);
                (first, ch.len() as u32, weight[old], desc[old])
            })
            .collect();
        Self::from_raw(k, levels, raw).map_err(fmt)
    }
}

/// A cluster of the training tree before flattening.
struct Cluster {
    centre: Descriptor,
    children: Vec<Cluster>,
}

fn build(
    centre: Descriptor,
    members: Vec<&Descriptor>,
    params: &VocabParams,
    level: usize,
    stream: u64,
) -> Cluster {
    if level >= params.levels || members.len() <= 1 {
        return Cluster {
            centre,
            children: Vec::new(),
        };
    }
    let groups = kmajority(&members, params.k, params.seed, stream);
    if groups.len() <= 1 {
        return Cluster {
            centre,
            children: Vec::new(),
        };
    }
    let children = groups
        .into_iter()
        .enumerate()
        .map(|(i, (c, m))| build(c, m, params, level + 1, stream * 31 + i as u64 + 1))
        .collect();
    Cluster { centre, children }
}

fn flatten(root: &Cluster, k: usize, levels: usize) -> Vocabulary {
    let mut raw: Vec<(u32, u32, f32, Descriptor)> = Vec::new();
    let mut queue: std::collections::VecDeque<&Cluster> = std::collections::VecDeque::new();
    queue.push_back(root);
    let mut next = 1u32;
    while let Some(c) = queue.pop_front() {
        raw.push((next, c.children.len() as u32, 0.0, c.centre));
        next += c.children.len() as u32;
        for ch in &c.children {
            queue.push_back(ch);
        }
    }
    for r in &mut raw {
        if r.1 == 0 {
            r.0 = 0;
        }
    }
    Vocabulary::from_raw(k, levels, raw).expect("a tree built by training is well formed")
}

/// k-majority of `members` into at most `k` non-empty groups, by first member order.
fn kmajority<'a>(
    members: &[&'a Descriptor],
    k: usize,
    seed: u64,
    stream: u64,
) -> Vec<(Descriptor, Vec<&'a Descriptor>)> {
    let mut unique: Vec<&Descriptor> = members.to_vec();
    unique.sort_unstable();
    unique.dedup();
    if unique.len() <= k {
        return unique
            .into_iter()
            .map(|u| (*u, members.iter().copied().filter(|m| *m == u).collect()))
            .collect();
    }
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ stream.wrapping_mul(0x9e37_79b9));
    // k-means++ seeding: each next centre drawn with probability ∝ squared distance.
    let mut centres: Vec<Descriptor> = vec![*members[rng.random_range(0..members.len())]];
    let mut nearest: Vec<u32> = members
        .iter()
        .map(|m| hamming_distance(m, &centres[0]))
        .collect();
    while centres.len() < k {
        let total: f64 = nearest.iter().map(|&d| f64::from(d * d)).sum();
        if total == 0.0 {
            break;
        }
        let mut r = rng.random::<f64>() * total;
        let mut pick = members.len() - 1;
        for (i, &d) in nearest.iter().enumerate() {
            r -= f64::from(d * d);
            if r <= 0.0 {
                pick = i;
                break;
            }
        }
        let c = *members[pick];
        for (n, m) in nearest.iter_mut().zip(members) {
            *n = (*n).min(hamming_distance(m, &c));
        }
        centres.push(c);
    }
    let mut assign = vec![usize::MAX; members.len()];
    for _ in 0..MAX_KMEANS_ITERATIONS {
        let mut changed = false;
        for (a, m) in assign.iter_mut().zip(members) {
            let mut best = (u32::MAX, 0);
            for (j, c) in centres.iter().enumerate() {
                let d = hamming_distance(m, c);
                if d < best.0 {
                    best = (d, j);
                }
            }
            if *a != best.1 {
                *a = best.1;
                changed = true;
            }
        }
        if !changed {
            break;
        }
        let mut counts = vec![[0u32; 256]; centres.len()];
        let mut sizes = vec![0u32; centres.len()];
        for (&a, m) in assign.iter().zip(members) {
            sizes[a] += 1;
            for (bit, c) in counts[a].iter_mut().enumerate() {
                *c += u32::from((m[bit / 8] >> (7 - bit % 8)) & 1);
            }
        }
        for (j, centre) in centres.iter_mut().enumerate() {
            if sizes[j] == 0 {
                continue;
            }
            let mut d = [0u8; 32];
            for (bit, &c) in counts[j].iter().enumerate() {
                if 2 * c > sizes[j] {
                    d[bit / 8] |= 1 << (7 - bit % 8);
                }
            }
            *centre = d;
        }
    }
    let mut groups: Vec<(Descriptor, Vec<&Descriptor>)> =
        centres.iter().map(|c| (*c, Vec::new())).collect();
    for (&a, m) in assign.iter().zip(members) {
        groups[a].1.push(m);
    }
    groups.retain(|g| !g.1.is_empty());
    groups
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Descriptors in `n_clusters` tight clusters around random centres, `per` each, with up to
    /// `flip` random bits flipped.
    fn clustered(n_clusters: usize, per: usize, flip: usize, seed: u64) -> Vec<Vec<Descriptor>> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let centres: Vec<Descriptor> = (0..n_clusters).map(|_| rng.random()).collect();
        (0..per)
            .map(|_| {
                centres
                    .iter()
                    .map(|c| {
                        let mut d = *c;
                        for _ in 0..rng.random_range(0..=flip) {
                            let b = rng.random_range(0..256);
                            d[b / 8] ^= 1 << (b % 8);
                        }
                        d
                    })
                    .collect()
            })
            .collect()
    }

    #[test]
    fn training_separates_clusters_and_is_deterministic() {
        let images = clustered(9, 20, 6, 1);
        let p = VocabParams {
            k: 3,
            levels: 3,
            seed: 5,
        };
        let v = Vocabulary::train(&images, p, &|_| {}).unwrap();
        let again = Vocabulary::train(&images, p, &|_| {}).unwrap();
        assert_eq!(v, again);
        assert!(
            v.n_words() >= 9 && v.n_words() <= 27,
            "{} words",
            v.n_words()
        );
        // Each image holds one descriptor of each cluster: the 9 clusters fall in distinct
        // words.
        let words: std::collections::BTreeSet<WordId> =
            images[0].iter().map(|d| v.word_of(d).0).collect();
        assert_eq!(words.len(), 9);
    }

    #[test]
    fn scores_are_one_for_the_same_image_and_lower_for_another() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let images: Vec<Vec<Descriptor>> = (0..30)
            .map(|_| (0..200).map(|_| rng.random()).collect())
            .collect();
        let v = Vocabulary::train(
            &images,
            VocabParams {
                k: 8,
                levels: 3,
                seed: 0,
            },
            &|_| {},
        )
        .unwrap();
        let (a, fa) = v.transform(&images[0], 1);
        let (b, _) = v.transform(&images[1], 1);
        assert!((a.score(&a) - 1.0).abs() < 1e-5);
        let s = a.score(&b);
        assert!((0.0..0.5).contains(&s), "{s}");
        let sum: f32 = a.0.iter().map(|e| e.1).sum();
        assert!((sum - 1.0).abs() < 1e-5);
        assert!(a.0.windows(2).all(|w| w[0].0 < w[1].0));
        let n: usize = fa.0.values().map(|v| v.len()).sum();
        assert!(n <= 200 && n > 150, "{n}");
    }

    #[test]
    fn the_binary_format_round_trips_and_bad_files_are_named() {
        let images = clustered(12, 10, 8, 3);
        let v = Vocabulary::train(
            &images,
            VocabParams {
                k: 4,
                levels: 2,
                seed: 1,
            },
            &|_| {},
        )
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v.bin");
        v.save(&path).unwrap();
        assert_eq!(Vocabulary::load(&path).unwrap(), v);
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 3]).unwrap();
        let e = Vocabulary::load(&path).unwrap_err().to_string();
        assert!(e.contains("v.bin") && e.contains("bytes"), "{e}");
        std::fs::write(&path, b"hello").unwrap();
        let e = Vocabulary::load(&path).unwrap_err().to_string();
        assert!(e.contains("DNSAVOC1"), "{e}");
    }

    #[test]
    fn the_builtin_vocabulary_loads_and_has_weights() {
        let t = std::time::Instant::now();
        let v = Vocabulary::load(
            Path::new(env!("CARGO_MANIFEST_DIR"))
                .join(BUILTIN_PATH)
                .as_path(),
        )
        .unwrap();
        assert!(t.elapsed().as_secs_f64() < 1.0);
        assert_eq!(&v, Vocabulary::builtin().as_ref());
        assert_eq!((v.k(), v.levels(), v.n_words()), (10, 4, 10_000));
        let positive = (0..v.n_words() as u32)
            .filter(|&w| v.word_weight(w) > 0.0)
            .count();
        assert!(positive > 9_000, "{positive}");
    }

    #[test]
    fn orbslam_text_vocabularies_load() {
        // A root with two words under one inner node and one word under the root.
        let d = |b: u8| {
            std::iter::repeat_n(b.to_string(), 32)
                .collect::<Vec<_>>()
                .join(" ")
        };
        let text = format!(
            "2 2 0 0\n0 0 {} 0\n0 1 {} 0.7\n1 1 {} 0.5\n1 1 {} 0.25\n",
            d(0),
            d(255),
            d(1),
            d(3)
        );
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ORBvoc.txt");
        std::fs::write(&path, text).unwrap();
        let v = Vocabulary::load_orbslam_txt(&path).unwrap();
        assert_eq!((v.k(), v.levels(), v.n_words(), v.n_nodes()), (2, 2, 3, 5));
        let (w, weight) = v.word_of(&[255; 32]);
        assert!((weight - 0.7).abs() < 1e-6, "{w} {weight}");
        let (_, weight) = v.word_of(&[2; 32]);
        assert!((weight - 0.25).abs() < 1e-6 || (weight - 0.5).abs() < 1e-6);
        std::fs::write(&path, "2 2 1 0\n").unwrap();
        let e = Vocabulary::load_orbslam_txt(&path).unwrap_err().to_string();
        assert!(e.contains("ORBvoc.txt") && e.contains("scoring"), "{e}");
    }
}
