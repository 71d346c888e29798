//! Criterion benchmark of place recognition with the built-in vocabulary
//! ([`densa::place`]): loading it from the bytes built into densa, transforming 1000
//! descriptors, and one database query at 1000 and 10000 keyframes of 700 random descriptors
//! each (`densa bench place` times the same on perturbed ORB descriptors of TUM frames:
//! [`densa::app::bench::place`]).

use criterion::{Criterion, criterion_group, criterion_main};
use densa::app::bench::place::{
    DescriptorSource, TRANSFORM_DESCRIPTORS, base_descriptors, synthetic_bows,
};
use densa::place::vocab::BUILTIN_BYTES;
use densa::place::{PlaceDatabase, Vocabulary};
use std::hint::black_box;

/// Descriptors per synthetic keyframe.
const DESCRIPTORS: usize = 700;
/// Database sizes, keyframes.
const SIZES: [usize; 2] = [1000, 10_000];

fn bench_place(c: &mut Criterion) {
    let vocabulary = match Vocabulary::from_bytes(BUILTIN_BYTES) {
        Ok(v) => v,
        Err(e) => panic!("the built-in vocabulary must parse: {e}"),
    };
    let bases = match base_descriptors(DescriptorSource::Random, TRANSFORM_DESCRIPTORS) {
        Ok(b) => b,
        Err(e) => panic!("random descriptors need no data: {e}"),
    };
    let mut group = c.benchmark_group("place");
    group.sample_size(10);
    group.bench_function("load_builtin_bytes", |b| {
        b.iter(|| black_box(Vocabulary::from_bytes(black_box(BUILTIN_BYTES))))
    });
    group.bench_function("transform_1000", |b| {
        b.iter(|| black_box(vocabulary.transform(black_box(&bases[0]), 0)))
    });
    let bases = match base_descriptors(DescriptorSource::Random, DESCRIPTORS) {
        Ok(b) => b,
        Err(e) => panic!("random descriptors need no data: {e}"),
    };
    for n in SIZES {
        let mut db = PlaceDatabase::new(vocabulary.n_words());
        for (k, bow) in synthetic_bows(&vocabulary, &bases, 0..n as u64)
            .into_iter()
            .enumerate()
        {
            db.add(k, bow);
        }
        let query = synthetic_bows(&vocabulary, &bases, n as u64..n as u64 + 1);
        group.bench_function(format!("query_{n}"), |b| {
            b.iter(|| black_box(db.query(black_box(&query[0]), &|_| false)))
        });
    }
    group.finish();
}

criterion_group!(benches, bench_place);
criterion_main!(benches);
