//! Every `gpu_data` mirror has the size, alignment and field offsets naga computes for its WGSL
//! struct.

use densa::gpu::gpu_data::layouts;
use densa::gpu::{ShaderId, validate};

fn module_declaring(file: &str) -> naga::Module {
    // Preludes are validated as part of a shader that includes them.
    let id = ShaderId::ALL
        .into_iter()
        .find(|id| id.file_name() == file || id.preludes().iter().any(|p| p.file_name() == file))
        .unwrap_or_else(|| panic!("no shader declares or includes {file}"));
    validate(id).unwrap_or_else(|e| panic!("{e}"))
}

#[test]
fn mirrors_match_naga_layout() {
    let all = layouts();
    assert!(
        all.len() >= 4,
        "expected at least the geometry_check structs and Se3"
    );
    for mirror in all {
        let module = module_declaring(mirror.file);
        let mut layouter = naga::proc::Layouter::default();
        layouter.update(module.to_ctx()).unwrap();
        let (handle, ty) = module
            .types
            .iter()
            .find(|(_, t)| t.name.as_deref() == Some(mirror.wgsl_name))
            .unwrap_or_else(|| panic!("struct {} not in {}", mirror.wgsl_name, mirror.file));
        let naga::TypeInner::Struct { members, span } = &ty.inner else {
            panic!("{} is not a struct", mirror.wgsl_name);
        };
        let layout = &layouter[handle];
        let name = mirror.wgsl_name;
        assert_eq!(mirror.size, *span as usize, "{name}: size");
        assert_eq!(mirror.size, layout.size as usize, "{name}: layouter size");
        assert_eq!(
            mirror.align,
            layout.alignment.round_up(1) as usize,
            "{name}: alignment"
        );
        let wgsl_fields: Vec<(String, usize)> = members
            .iter()
            .map(|m| (m.name.clone().unwrap_or_default(), m.offset as usize))
            .collect();
        let rust_fields: Vec<(String, usize)> = mirror
            .fields
            .iter()
            .map(|(n, o)| (n.to_string(), *o))
            .collect();
        assert_eq!(rust_fields, wgsl_fields, "{name}: field names and offsets");
    }
}

#[test]
fn storage_array_strides_equal_rust_size() {
    // `array<T>` bindings: naga's stride must equal `size_of::<T>()`, or `GpuBuffer<T>` would
    // misplace every element after the first.
    let mut checked = 0;
    for mirror in layouts() {
        let module = module_declaring(mirror.file);
        for (_, ty) in module.types.iter() {
            let naga::TypeInner::Array { base, stride, .. } = ty.inner else {
                continue;
            };
            if module.types[base].name.as_deref() == Some(mirror.wgsl_name) {
                assert_eq!(
                    stride as usize, mirror.size,
                    "array<{}> stride",
                    mirror.wgsl_name
                );
                checked += 1;
            }
        }
    }
    assert!(
        checked >= 2,
        "expected the geometry_check input/output arrays, found {checked}"
    );
}
