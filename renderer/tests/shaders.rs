//! Every `.wgsl` file parses and validates with naga as part of the pipeline it belongs to, the
//! WGSL uniform structs have the sizes of their Rust twins, and the shaders' lattice bound is
//! the renderer's (keep in sync both sides).

use renderer::gpu::{self, FrameGpu, StepGpu};

fn validate(name: &str, src: &str) -> (naga::Module, naga::valid::ModuleInfo) {
    let module = naga::front::wgsl::parse_str(src)
        .unwrap_or_else(|e| panic!("{name}: parse error:\n{}", e.emit_to_string(src)));
    let info = naga::valid::Validator::new(
        naga::valid::ValidationFlags::all(),
        naga::valid::Capabilities::default(),
    )
    .validate(&module)
    .unwrap_or_else(|e| panic!("{name}: validation error: {e:?}"));
    (module, info)
}

#[test]
fn every_wgsl_file_validates() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("shaders");
    let mut seen = Vec::new();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "wgsl") {
            seen.push(path.file_name().unwrap().to_string_lossy().to_string());
        }
    }
    seen.sort();
    assert_eq!(
        seen,
        [
            "common.wgsl",
            "eye_composite.wgsl",
            "light_propagate.wgsl",
            "raycast.wgsl",
            "slice_step.wgsl"
        ],
        "a new shader file must be added to a pipeline and to this test"
    );
    validate("common.wgsl", gpu::COMMON_WGSL);
    validate(
        "slice_step (common + light_propagate + eye_composite + slice_step)",
        &gpu::slice_step_source(),
    );
    validate("raycast (common + raycast)", &gpu::raycast_source());
}

#[test]
fn uniform_struct_sizes_match_rust() {
    let (module, _) = validate("slice_step", &gpu::slice_step_source());
    let mut layouter = naga::proc::Layouter::default();
    layouter.update(module.to_ctx()).unwrap();
    let size_of = |name: &str| {
        let (h, _) = module
            .types
            .iter()
            .find(|(_, t)| t.name.as_deref() == Some(name))
            .unwrap_or_else(|| panic!("struct {name} not in WGSL"));
        layouter[h].size as usize
    };
    assert_eq!(size_of("FrameU"), std::mem::size_of::<FrameGpu>());
    assert_eq!(size_of("StepU"), std::mem::size_of::<StepGpu>());
}

/// The shaders' per-slab sample arrays hold the lattice of the most subsamples a scene may ask
/// for: `MAX_SUBSAMPLES + 1` segment fronts and, pre-integrated, one back end more.
#[test]
fn lattice_bound_matches_max_subsamples() {
    let (module, _) = validate("common.wgsl", gpu::COMMON_WGSL);
    let (_, c) = module
        .constants
        .iter()
        .find(|(_, c)| c.name.as_deref() == Some("MAX_LATTICE"))
        .expect("MAX_LATTICE in common.wgsl");
    let value = match module.global_expressions[c.init] {
        naga::Expression::Literal(naga::Literal::U32(v)) => v,
        ref e => panic!("MAX_LATTICE is not a u32 literal: {e:?}"),
    };
    assert_eq!(value, renderer::scene::MAX_SUBSAMPLES + 2);
}
