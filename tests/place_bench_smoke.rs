//! `densa bench place` with small sizes: the report is complete, serialises, and its figures
//! are measured.

use std::process::Command;

#[test]
fn bench_place_runs_with_small_sizes() {
    let out = Command::new(env!("CARGO_BIN_EXE_densa"))
        .args([
            "bench",
            "place",
            "--json",
            "--random",
            "--sizes",
            "20,50",
            "--descriptors",
            "100",
            "--repeats",
            "3",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "densa bench place failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for key in ["load_bytes_ms", "load_file_ms", "transform_ms"] {
        let ms = json[key].as_f64();
        assert!(ms.is_some_and(|ms| ms > 0.0), "`{key}` in {json}");
    }
    assert_eq!(json["words"].as_u64(), Some(10_000), "{json}");
    let queries = json["queries"].as_array().unwrap();
    assert_eq!(queries.len(), 2);
    for (row, n) in queries.iter().zip([20, 50]) {
        assert_eq!(row["keyframes"].as_u64(), Some(n));
        assert!(row["median_ms"].as_f64().unwrap() > 0.0, "{row}");
        // Random descriptors of one base set: every query shares words with every entry.
        assert!(row["mean_matches"].as_f64().unwrap() > 0.0, "{row}");
        assert!(row["mean_words"].as_f64().unwrap() > 10.0, "{row}");
    }
}
