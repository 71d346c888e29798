//! Criterion benchmark of DROID-SLAM's networks on ONNX Runtime's CPU provider: fnet, cnet and
//! one update iteration per frame, for the committed tiny models and, when
//! `DENSA_DROID_WEIGHTS` names a real-size export, the real architecture at 384x512.
//! Prints "skipping: ..." without ONNX Runtime.

use criterion::{Criterion, criterion_group, criterion_main};
use densa::app::bench::net::{REAL_SIZE_PX, REAL_WEIGHTS_ENV};
use densa::net::DroidNetworks;
use densa::net::session::SessionOptions;
use std::path::PathBuf;

fn bench_set(c: &mut Criterion, name: &str, dir: &std::path::Path, (h, w): (usize, usize)) {
    let mut nets = match DroidNetworks::open(dir, &SessionOptions::default()) {
        Ok(n) => n,
        Err(e) => {
            eprintln!("skipping {name}: {e}");
            return;
        }
    };
    let image = image::RgbImage::from_fn(w as u32, h as u32, |x, y| {
        image::Rgb([(x % 251) as u8, (y % 241) as u8, ((x + y) % 239) as u8])
    });
    let mut g = c.benchmark_group(format!("net/{name}/{w}x{h}"));
    g.sample_size(10);
    g.bench_function("fnet", |b| b.iter(|| nets.fnet.run(&[&image]).unwrap()));
    g.bench_function("cnet", |b| b.iter(|| nets.cnet.run(&[&image]).unwrap()));
    let (gh, gw) = (h / 8, w / 8);
    let u = &mut nets.update;
    let hw = gh * gw;
    let net = vec![0.1f32; u.hidden_dim() * hw];
    let inp = vec![0.2f32; u.context_dim() * hw];
    let corr = vec![0.05f32; u.corr_channels() * hw];
    let flow = vec![0.5f32; 4 * hw];
    g.bench_function("update_1_edge", |b| {
        b.iter(|| {
            u.run(&densa::net::UpdateNetInput {
                edges: 1,
                height: gh,
                width: gw,
                net: &net,
                inp: &inp,
                corr: &corr,
                flow: &flow,
                ii: &[0],
            })
            .unwrap()
        })
    });
    g.finish();
}

fn benches(c: &mut Criterion) {
    if let Err(e) = densa::net::runtime::init() {
        eprintln!("skipping: {e}");
        return;
    }
    let tiny = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/net");
    bench_set(c, "tiny", &tiny, (48, 64));
    bench_set(c, "tiny", &tiny, REAL_SIZE_PX);
    match std::env::var_os(REAL_WEIGHTS_ENV) {
        Some(dir) => bench_set(c, "droid", &PathBuf::from(dir), REAL_SIZE_PX),
        None => eprintln!("droid {REAL_SIZE_PX:?}: not available (set {REAL_WEIGHTS_ENV})"),
    }
}

criterion_group!(net, benches);
criterion_main!(net);
