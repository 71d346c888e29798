//! `densa::app::bench::ba::run` on one small case: the report is complete and serialises.

use densa::app::bench::ba::{BaBenchCase, BaBenchOptions, run};

#[test]
fn bench_report_has_the_required_fields() {
    let options = BaBenchOptions {
        cases: vec![BaBenchCase {
            frames: 6,
            width: 16,
            height: 12,
        }],
        iterations: 1,
        repeats: 1,
        gpu: true,
    };
    let report = run(&options).unwrap();
    assert_eq!(report.cases.len(), 1);
    assert_eq!(report.cases[0].edges, 24);
    assert!(report.cases[0].cpu_ms_per_iter > 0.0);
    let json = serde_json::to_value(&report).unwrap();
    for key in [
        "adapter",
        "cpu_ms_per_iter",
        "gpu_ms_per_iter",
        "linearize_ms",
        "reduce_ms",
        "solve_ms",
        "backsub_ms",
    ] {
        assert!(json.get(key).is_some(), "missing `{key}` in {json}");
    }
    assert!(json["cases"][0]["linearize_ms"].as_f64().unwrap() > 0.0);
    assert!(report.table().contains("16x12"));
    // With an adapter the GPU columns are filled, without one they say why.
    match report.cases[0].gpu_ms_per_iter {
        Some(ms) => assert!(ms > 0.0 && report.cases[0].gpu_split.is_some()),
        None => assert!(report.adapter.starts_with("none"), "{}", report.adapter),
    }
}
