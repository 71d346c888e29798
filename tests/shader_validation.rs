//! Every shader composes and validates with naga (no adapter needed), and every WGSL file on
//! disk has its `ShaderId` / `Prelude`.

use densa::gpu::shaders::{banner, validate_source};
use densa::gpu::{GpuError, Prelude, ShaderId, compose_source, validate};
use std::collections::BTreeSet;
use std::path::PathBuf;

fn shaders_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("shaders")
}

fn wgsl_files_in(dir: &std::path::Path) -> BTreeSet<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_file() && p.extension().is_some_and(|x| x == "wgsl"))
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect()
}

#[test]
fn every_shader_composes_and_validates() {
    for id in ShaderId::ALL {
        let source = compose_source(id);
        // Banners for every prelude, in order, then the shader itself.
        let mut last = 0;
        for prelude in id.preludes() {
            let at = source
                .find(&banner(prelude.file_name()))
                .unwrap_or_else(|| panic!("{id:?}: no banner for {}", prelude.file_name()));
            assert!(at >= last, "{id:?}: preludes out of order");
            last = at;
        }
        let own = source.find(&banner(id.file_name())).unwrap();
        assert!(
            own >= last,
            "{id:?}: the shader must come after its preludes"
        );
        let module = validate(id).unwrap_or_else(|e| panic!("{e}"));
        assert!(
            !module.entry_points.is_empty(),
            "{}: no entry point",
            id.file_name()
        );
    }
}

#[test]
fn preludes_validate_on_their_own() {
    for prelude in Prelude::ALL {
        let (module, _) = validate_source(prelude.file_name(), prelude.source())
            .unwrap_or_else(|e| panic!("{e}"));
        // Workgroup scratch (the reduction preludes) is allowed; resource bindings are not.
        assert!(
            module.entry_points.is_empty()
                && module
                    .global_variables
                    .iter()
                    .all(|(_, v)| v.binding.is_none()),
            "{}: preludes must be include-only (no entry points or bindings)",
            prelude.file_name()
        );
    }
}

#[test]
fn every_wgsl_file_has_an_id() {
    let top: BTreeSet<String> = wgsl_files_in(&shaders_dir());
    let ids: BTreeSet<String> = ShaderId::ALL
        .iter()
        .map(|id| id.file_name().to_string())
        .collect();
    assert_eq!(top, ids, "shaders/*.wgsl on disk vs ShaderId::ALL");

    let common: BTreeSet<String> = wgsl_files_in(&shaders_dir().join("common"))
        .into_iter()
        .map(|f| format!("common/{f}"))
        .collect();
    let preludes: BTreeSet<String> = Prelude::ALL
        .iter()
        .map(|p| p.file_name().to_string())
        .collect();
    assert_eq!(
        common, preludes,
        "shaders/common/*.wgsl on disk vs Prelude::ALL"
    );

    // The embedded sources are the files on disk.
    for id in ShaderId::ALL {
        let disk = std::fs::read_to_string(shaders_dir().join(id.file_name())).unwrap();
        assert_eq!(disk, id.source(), "{}", id.file_name());
    }
}

#[test]
fn parse_error_names_file_and_line() {
    let source = format!(
        "{}{}fn broken( -> f32 {{ return 1.0; }}\n",
        banner("common/se3.wgsl"),
        Prelude::Se3.source()
    );
    let err = validate_source("broken.wgsl", &source).unwrap_err();
    let GpuError::Shader { file, message } = &err else {
        panic!("expected GpuError::Shader, got {err:?}");
    };
    assert_eq!(file, "broken.wgsl");
    let last_line = Prelude::Se3.source().lines().count() + 1;
    assert!(
        message.contains(&format!("common/se3.wgsl:{last_line}")),
        "message should locate the error: {message}"
    );
}

#[test]
fn f64_and_atomics_are_rejected() {
    let f64_src = "@compute @workgroup_size(1) fn main() { var x: f64 = 1.0lf; x = x + 1.0lf; }";
    assert!(matches!(
        validate_source("f64.wgsl", f64_src),
        Err(GpuError::Shader { .. })
    ));
    let atomic_src = "@group(0) @binding(0) var<storage, read_write> a: atomic<u32>;\n\
                      @compute @workgroup_size(1) fn main() { atomicAdd(&a, 1u); }";
    let err = validate_source("atomic.wgsl", atomic_src).unwrap_err();
    assert!(err.to_string().contains("atomics"), "{err}");
}
