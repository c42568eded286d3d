//! Small golden images (48×48, committed under tests/golden/) of three methods on an analytic
//! scene. Tolerance: mean absolute difference ≤ 0.5/255 and maximum ≤ 4/255 on 8-bit sRGB (the
//! GPU-vs-CPU tolerance), for the CPU and the GPU path. On failure the actual image and a ×8
//! difference image are written to target/test-artifacts/. `RENDERER_UPDATE_GOLDEN=1`
//! rewrites the goldens from the reference path.

mod common;
use common::*;
use renderer::{Frame, Method, Renderer};
use std::path::PathBuf;

fn golden_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/golden")
        .join(format!("{name}.png"))
}

fn cases() -> Vec<(&'static str, renderer::Scene)> {
    let mut ics = scene(Method::Ics, "sharp", 48);
    ics.slice_distance = 0.5;
    let mut piscs = scene(Method::PiScs, "soft", 48);
    piscs.slice_distance = 2.0;
    piscs.subsamples = 2;
    let phong = scene(Method::RaycastPhong, "sharp", 48);
    vec![
        ("sphere-plane-ics", ics),
        ("sphere-plane-pi-scs", piscs),
        ("sphere-plane-phong", phong),
    ]
}

fn check(r: &mut Renderer, name: &str, frame: &Frame) {
    let path = golden_path(name);
    let actual = renderer::output::to_srgb8(frame);
    if std::env::var("RENDERER_UPDATE_GOLDEN").is_ok_and(|v| v == "1")
        && r.kind() == renderer::BackendKind::Reference
    {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        renderer::output::write_png(frame, &path).unwrap();
        return;
    }
    let golden = image::open(&path)
        .unwrap_or_else(|e| {
            panic!(
                "{}: {e} (run with RENDERER_UPDATE_GOLDEN=1)",
                path.display()
            )
        })
        .to_rgb8();
    assert_eq!(
        (golden.width(), golden.height()),
        (frame.width, frame.height)
    );
    let (mut sum, mut max) = (0.0f64, 0u8);
    let mut diff = Vec::with_capacity(actual.len() / 4 * 3);
    for (p, g) in actual.chunks_exact(4).zip(golden.pixels()) {
        for (a, b) in p[..3].iter().zip(g.0) {
            let d = a.abs_diff(b);
            sum += f64::from(d);
            max = max.max(d);
            diff.push(d.saturating_mul(8));
        }
    }
    let mean = sum / diff.len() as f64;
    let who = r
        .backend_description()
        .replace([' ', ':', '(', ')', ','], "_");
    if mean > 0.5 || max > 4 {
        let dir = artifacts_dir();
        renderer::output::write_png(frame, &dir.join(format!("golden-{name}-{who}-actual.png")))
            .unwrap();
        image::save_buffer(
            dir.join(format!("golden-{name}-{who}-diff.png")),
            &diff,
            frame.width,
            frame.height,
            image::ExtendedColorType::Rgb8,
        )
        .unwrap();
        panic!(
            "{name} ({who}): mean {mean:.3}/255, max {max}/255 against {}",
            path.display()
        );
    }
}

#[test]
fn golden_images() {
    let vol = sphere_plane(40);
    for r in &mut backends() {
        for (name, s) in cases() {
            let f = render(r, &vol, &s);
            check(r, name, &f);
        }
    }
    for (name, _) in cases() {
        let len = std::fs::metadata(golden_path(name)).unwrap().len();
        assert!(len <= 64 * 1024, "{name}: golden is {len} bytes");
    }
}
