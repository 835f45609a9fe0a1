//! Loader throughput in pairs/s on a 64×48 bank of the fixtures (6 frames, 10 views): one
//! batch of 32 pairs decoded on the calling thread, and through the prefetching loader with
//! 2 workers. `cargo bench -p viewbank-train --bench loader`.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use std::sync::Arc;
use viewbank_train::actions::ActionRepr;
use viewbank_train::bank::Bank;
use viewbank_train::data::{Normalizer, Split, TargetFrame, TargetSpec};
use viewbank_train::loader::{BatchMaker, Loader};
use viewbank_train::sampler::{EpochCache, Sampler};

const BATCH: usize = 32;

fn maker(dir: &std::path::Path) -> Arc<BatchMaker> {
    let fixtures = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/tabletop");
    let opts = viewbank::pipeline::GenerateOptions {
        resize: Some((64, 48)),
        ..viewbank::pipeline::GenerateOptions::new(fixtures, dir)
    }
    .checked()
    .unwrap_or_else(|e| panic!("bad options: {e}"));
    viewbank::pipeline::generate(
        &opts,
        &viewbank::geometry::DepthFiles,
        &viewbank::progress::NoProgress,
    )
    .unwrap_or_else(|e| panic!("generating the bench bank: {e}"));
    let bank = Arc::new(Bank::open(dir).unwrap_or_else(|e| panic!("{e}")));
    let split = Split::new(&bank, 0.0).unwrap_or_else(|e| panic!("{e}"));
    let spec = TargetSpec {
        frame: TargetFrame::Camera,
        repr: ActionRepr::Absolute,
        state_frame: TargetFrame::Camera,
    };
    let norm = Normalizer::fit(&bank, &split.train, &spec).unwrap_or_else(|e| panic!("{e}"));
    let sampler =
        Sampler::new(split.train, BATCH, bank.views(), 0).unwrap_or_else(|e| panic!("{e}"));
    Arc::new(BatchMaker {
        bank,
        sampler,
        spec,
        norm,
        mask_channel: false,
        hole_augment: viewbank_train::loader::HoleAugment::default(),
    })
}

fn bench(c: &mut Criterion) {
    let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let m = maker(dir.path());
    let mut g = c.benchmark_group("loader");
    g.throughput(Throughput::Elements(BATCH as u64));
    g.sample_size(20);
    let mut cache = EpochCache::default();
    let mut b = 0u64;
    g.bench_function("make_batch_1_thread", |bch| {
        bch.iter(|| {
            b += 1;
            m.make(b, &mut cache).unwrap_or_else(|e| panic!("{e}"))
        })
    });
    let mut loader = Loader::new(Arc::clone(&m), 0, 2, 4);
    g.bench_function("prefetch_2_workers", |bch| {
        bch.iter(|| loader.next_batch().unwrap_or_else(|e| panic!("{e}")))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
