//! `densa bench place`: the costs of place recognition ([`crate::place`]) with the built-in
//! vocabulary: loading it (from the bytes built into densa, and from its file
//! [`BUILTIN_PATH`]), transforming 1000 descriptors into a bag-of-words vector, and one
//! database query ([`PlaceDatabase::query`], every entry sharing a word, scored) at each
//! database size.
//!
//! # Synthetic keyframes
//! A database of `n` keyframes holds `n` bag-of-words vectors of `descriptors` descriptors
//! each. With [`DescriptorSource::Tum`] (the default) they are ORB descriptors of the first
//! [`TUM_FRAMES`] frames of `${DENSA_DATA}/tum_rgbd_fr1_xyz/rgb` ([`super::orb`]'s default
//! extractor), keyframe `k` taking frame `k mod TUM_FRAMES`'s with
//! [`FLIPPED_BITS`] of the 256 bits of each descriptor flipped at random, so that the
//! vectors share words as a real map's do; with [`DescriptorSource::Random`] they are uniform
//! random descriptors (no data needed). The queries are vectors made the same way from seeds
//! the database does not hold. Each figure is the median of `repeats` timed runs after one
//! untimed run.

use super::orb::DEFAULT_FRAME_DIR;
use crate::app::batch::suite::expand_data;
use crate::place::vocab::{BUILTIN_BYTES, BUILTIN_PATH};
use crate::place::{BowVector, PlaceDatabase, Vocabulary};
use crate::sparse::{Descriptor, OrbConfig, OrbExtractor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Milliseconds per second.
const MS_PER_SEC: f64 = 1e3;
/// TUM frames whose descriptors seed the synthetic keyframes.
pub const TUM_FRAMES: usize = 8;
/// Bits flipped per descriptor of a synthetic keyframe (of 256).
pub const FLIPPED_BITS: usize = 12;
/// Descriptors transformed for the transform figure.
pub const TRANSFORM_DESCRIPTORS: usize = 1000;
/// Seed of the synthetic keyframes.
const SEED: u64 = 7;
/// Bits per descriptor.
const DESCRIPTOR_BITS: usize = 8 * std::mem::size_of::<Descriptor>();

/// Errors of the place benchmark.
#[derive(Debug, thiserror::Error)]
pub enum PlaceBenchError {
    /// A setting is out of range, or the data is missing.
    #[error("place bench: {0}")]
    Options(String),
    /// The vocabulary file could not be loaded.
    #[error(transparent)]
    Vocab(#[from] crate::place::VocabError),
}

/// Where the synthetic keyframes' descriptors come from (module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DescriptorSource {
    /// ORB descriptors of TUM fr1/xyz frames with random bit flips.
    Tum,
    /// Uniform random descriptors.
    Random,
}

/// What to run.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PlaceBenchOptions {
    /// Database sizes, keyframes (default 1000 and 10000).
    pub sizes: Vec<usize>,
    /// Descriptors per keyframe (default 700).
    pub descriptors: usize,
    /// Where the descriptors come from (default [`DescriptorSource::Tum`]).
    pub source: DescriptorSource,
    /// The vocabulary file timed (default [`BUILTIN_PATH`], relative to the working folder).
    pub vocab_file: PathBuf,
    /// Timed runs per figure, ≥ 1 (default 31).
    pub repeats: usize,
}

impl Default for PlaceBenchOptions {
    fn default() -> Self {
        Self {
            sizes: vec![1000, 10_000],
            descriptors: 700,
            source: DescriptorSource::Tum,
            vocab_file: PathBuf::from(BUILTIN_PATH),
            repeats: 31,
        }
    }
}

/// Query time at one database size.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PlaceQueryRow {
    /// Keyframes in the database.
    pub keyframes: usize,
    /// Mean words per keyframe vector.
    pub mean_words: f64,
    /// Mean entries a query scored (those sharing a word with it).
    pub mean_matches: f64,
    /// Seconds to build the database (vectors and inverted index), untimed otherwise.
    pub build_s: f64,
    /// Median query time, ms.
    pub median_ms: f64,
    /// Fastest query, ms.
    pub min_ms: f64,
}

/// The benchmark's result.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct PlaceBenchReport {
    /// Words of the vocabulary.
    pub words: usize,
    /// Rayon threads (set with `RAYON_NUM_THREADS`); the timed calls are single-threaded.
    pub threads: usize,
    /// Timed runs per figure.
    pub repeats: usize,
    /// Where the descriptors came from.
    pub source: DescriptorSource,
    /// Descriptors per keyframe.
    pub descriptors: usize,
    /// Median load time from the built-in bytes, ms.
    pub load_bytes_ms: f64,
    /// The vocabulary file timed.
    pub vocab_file: PathBuf,
    /// Median load time from the file (reading included), ms.
    pub load_file_ms: f64,
    /// Median time to transform [`TRANSFORM_DESCRIPTORS`] descriptors, ms.
    pub transform_ms: f64,
    /// One row per database size.
    pub queries: Vec<PlaceQueryRow>,
}

impl PlaceBenchReport {
    /// A plain-text table.
    pub fn table(&self) -> String {
        let mut s = format!(
            "place bench: {} words, {} threads, median of {} runs, {} descriptors per \
             keyframe ({:?})\nload from bytes {:.1} ms, from {} {:.1} ms; transform of {} \
             descriptors {:.3} ms\n{:>10} {:>8} {:>9} {:>8} {:>10} {:>8}\n",
            self.words,
            self.threads,
            self.repeats,
            self.descriptors,
            self.source,
            self.load_bytes_ms,
            self.vocab_file.display(),
            self.load_file_ms,
            TRANSFORM_DESCRIPTORS,
            self.transform_ms,
            "keyframes",
            "words",
            "matches",
            "build s",
            "median ms",
            "min ms"
        );
        for r in &self.queries {
            s.push_str(&format!(
                "{:>10} {:>8.0} {:>9.0} {:>8.2} {:>10.3} {:>8.3}\n",
                r.keyframes, r.mean_words, r.mean_matches, r.build_s, r.median_ms, r.min_ms
            ));
        }
        s
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// Median wall time of `f` over `repeats` runs after one untimed run, ms.
fn time_ms<T>(repeats: usize, mut f: impl FnMut() -> T) -> f64 {
    std::hint::black_box(f());
    median(
        (0..repeats)
            .map(|_| {
                let start = Instant::now();
                std::hint::black_box(f());
                start.elapsed().as_secs_f64() * MS_PER_SEC
            })
            .collect(),
    )
}

/// The descriptor sets the synthetic keyframes perturb: ORB of the first [`TUM_FRAMES`]
/// frames of fr1/xyz, or one set of random descriptors.
pub fn base_descriptors(
    source: DescriptorSource,
    descriptors: usize,
) -> Result<Vec<Vec<Descriptor>>, PlaceBenchError> {
    match source {
        DescriptorSource::Random => {
            let mut rng = ChaCha8Rng::seed_from_u64(SEED);
            Ok(vec![(0..descriptors).map(|_| rng.random()).collect()])
        }
        DescriptorSource::Tum => {
            let dir = expand_data(DEFAULT_FRAME_DIR).map_err(PlaceBenchError::Options)?;
            let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
                .map_err(|e| PlaceBenchError::Options(format!("{dir}: {e} (set DENSA_DATA)")))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.is_file())
                .collect();
            files.sort();
            let orb = OrbExtractor::new(OrbConfig {
                n_features: descriptors,
                ..OrbConfig::default()
            })
            .map_err(|e| PlaceBenchError::Options(e.to_string()))?;
            let sets: Vec<Vec<Descriptor>> = files
                .iter()
                .take(TUM_FRAMES)
                .map(|p| {
                    let image = image::open(p)
                        .map_err(|e| PlaceBenchError::Options(format!("{}: {e}", p.display())))?
                        .to_luma8();
                    orb.extract(&image)
                        .map(|f| f.descriptors)
                        .map_err(|e| PlaceBenchError::Options(e.to_string()))
                })
                .collect::<Result<_, _>>()?;
            if sets.is_empty() {
                return Err(PlaceBenchError::Options(format!("{dir}: no frames")));
            }
            Ok(sets)
        }
    }
}

/// The descriptors of synthetic keyframe `seed`: base set `seed mod bases.len()` with
/// [`FLIPPED_BITS`] random bits of each descriptor flipped (module docs).
pub fn perturbed(bases: &[Vec<Descriptor>], seed: u64) -> Vec<Descriptor> {
    let mut rng = ChaCha8Rng::seed_from_u64(SEED ^ seed.wrapping_mul(0x9E37_79B9_7F4A_7C15));
    bases[seed as usize % bases.len()]
        .iter()
        .map(|d| {
            let mut d = *d;
            for _ in 0..FLIPPED_BITS {
                let b = rng.random_range(0..DESCRIPTOR_BITS);
                d[b / 8] ^= 1 << (b % 8);
            }
            d
        })
        .collect()
}

/// The bag-of-words vectors of synthetic keyframes `seeds` (in parallel).
pub fn synthetic_bows(
    vocabulary: &Vocabulary,
    bases: &[Vec<Descriptor>],
    seeds: std::ops::Range<u64>,
) -> Vec<BowVector> {
    seeds
        .into_par_iter()
        .map(|s| vocabulary.transform(&perturbed(bases, s), 0).0)
        .collect()
}

/// Runs the benchmark.
pub fn run(options: &PlaceBenchOptions) -> Result<PlaceBenchReport, PlaceBenchError> {
    if options.repeats == 0 || options.sizes.is_empty() || options.descriptors == 0 {
        return Err(PlaceBenchError::Options(
            "need at least one size, one descriptor and one timed run".into(),
        ));
    }
    let repeats = options.repeats;
    let load_bytes_ms = time_ms(repeats, || Vocabulary::from_bytes(BUILTIN_BYTES));
    let vocabulary = Vocabulary::from_bytes(BUILTIN_BYTES).map_err(PlaceBenchError::Options)?;
    Vocabulary::load(&options.vocab_file)?;
    let load_file_ms = time_ms(repeats, || Vocabulary::load(Path::new(&options.vocab_file)));
    let bases = base_descriptors(options.source, options.descriptors)?;
    let mut rng = ChaCha8Rng::seed_from_u64(SEED);
    let thousand: Vec<Descriptor> = (0..TRANSFORM_DESCRIPTORS)
        .map(|i| {
            let set = &bases[i % bases.len()];
            if set.is_empty() {
                rng.random()
            } else {
                set[i % set.len()]
            }
        })
        .collect();
    let transform_ms = time_ms(repeats, || vocabulary.transform(&thousand, 0));
    let largest = options.sizes.iter().copied().max().unwrap_or(0) as u64;
    // Queries from seeds past every database's entries.
    let queries = synthetic_bows(&vocabulary, &bases, largest..largest + repeats as u64 + 1);
    let mut rows = Vec::with_capacity(options.sizes.len());
    for &n in &options.sizes {
        let start = Instant::now();
        let bows = synthetic_bows(&vocabulary, &bases, 0..n as u64);
        let mean_words = bows.iter().map(BowVector::len).sum::<usize>() as f64 / n.max(1) as f64;
        let mut db = PlaceDatabase::new(vocabulary.n_words());
        for (k, b) in bows.into_iter().enumerate() {
            db.add(k, b);
        }
        let build_s = start.elapsed().as_secs_f64();
        std::hint::black_box(db.query(&queries[0], &|_| false));
        let mut times = Vec::with_capacity(repeats);
        let mut matches = 0usize;
        for q in &queries[1..] {
            let t = Instant::now();
            let found = db.query(q, &|_| false);
            times.push(t.elapsed().as_secs_f64() * MS_PER_SEC);
            matches += found.len();
        }
        rows.push(PlaceQueryRow {
            keyframes: n,
            mean_words,
            mean_matches: matches as f64 / repeats as f64,
            build_s,
            min_ms: times.iter().copied().fold(f64::INFINITY, f64::min),
            median_ms: median(times),
        });
    }
    Ok(PlaceBenchReport {
        words: vocabulary.n_words(),
        threads: rayon::current_num_threads(),
        repeats,
        source: options.source,
        descriptors: options.descriptors,
        load_bytes_ms,
        vocab_file: options.vocab_file.clone(),
        load_file_ms,
        transform_ms,
        queries: rows,
    })
}
