//! The GPU path and the CPU path agree: mean absolute difference ≤ 0.5/255 and maximum
//! ≤ 4/255 on 8-bit sRGB display values, for every method, on small scenes.

mod common;
use common::*;
use renderer::metrics::compare;
use renderer::{Fidelity, Method};

fn check(method: Method, fidelity: Fidelity, light_back: bool, preset: &str, d: f32) {
    let Some(mut g) = gpu() else { return };
    let mut c = cpu();
    let vol = sphere_plane(40);
    let mut s = scene(method, preset, 48);
    s.slice_distance = d;
    s.subsamples = 2;
    s.fidelity = fidelity;
    if let (true, Some(l)) = (light_back, &mut s.light) {
        l.direction = [0.3, 0.4, -0.8];
    }
    let fg = render(&mut g, &vol, &s);
    let fc = render(&mut c, &vol, &s);
    assert_valid(&fg, "gpu");
    assert_valid(&fc, "cpu");
    let diff = compare(fg.width, fg.height, &fg.rgba, &fc.rgba).unwrap();
    let name = format!(
        "{method}-{fidelity:?}-{}",
        if light_back { "back" } else { "front" }
    );
    eprintln!(
        "{name}: mean {:.3}/255 max {:.1}/255 covered {:.2}",
        diff.mean_abs * 255.0,
        diff.max_abs * 255.0,
        diff.covered_fraction
    );
    assert!(
        diff.covered_fraction > 0.1,
        "{name}: scene too empty ({})",
        diff.covered_fraction
    );
    if diff.mean_abs > 0.5 / 255.0 || diff.max_abs > 4.0 / 255.0 {
        let dir = artifacts_dir();
        renderer::output::write_png(&fg, &dir.join(format!("gpu_vs_cpu-{name}-gpu.png"))).unwrap();
        renderer::output::write_png(&fc, &dir.join(format!("gpu_vs_cpu-{name}-cpu.png"))).unwrap();
        panic!(
            "{name}: mean {} max {} (×255)",
            diff.mean_abs * 255.0,
            diff.max_abs * 255.0
        );
    }
}

#[test]
fn raycast() {
    check(Method::Raycast, Fidelity::Default, false, "sharp", 1.0);
}
#[test]
fn raycast_phong() {
    check(Method::RaycastPhong, Fidelity::Default, false, "sharp", 1.0);
}
#[test]
fn ics_front_and_back() {
    check(Method::Ics, Fidelity::Default, false, "sharp", 1.0);
    check(Method::Ics, Fidelity::Default, true, "soft", 1.0);
}
#[test]
fn scs_default_and_paper() {
    check(Method::Scs, Fidelity::Default, false, "sharp", 1.5);
    check(Method::Scs, Fidelity::Paper, false, "sharp", 1.5);
    check(Method::Scs, Fidelity::Paper, true, "tissue", 1.5);
}
#[test]
fn pi_ics() {
    check(Method::PiIcs, Fidelity::Default, false, "sharp", 1.5);
    check(Method::PiIcs, Fidelity::Default, true, "tissue", 1.5);
}
#[test]
fn pi_scs() {
    check(Method::PiScs, Fidelity::Default, false, "sharp", 2.0);
    check(Method::PiScs, Fidelity::Paper, false, "soft", 2.0);
}

/// Perspective camera and a crop box, with the light from behind: same agreement.
#[test]
fn perspective_and_crop() {
    let Some(mut g) = gpu() else { return };
    let mut c = cpu();
    let vol = sphere_plane(40);
    for method in [Method::Ics, Method::PiScs, Method::RaycastPhong] {
        let mut s = scene(method, "tissue", 48);
        s.camera.projection = renderer::Projection::Perspective;
        s.camera.distance = 2.5;
        s.crop = renderer::CropBox {
            min: [0.1, 0.0, 0.2],
            max: [0.8, 1.0, 0.9],
        };
        let fg = render(&mut g, &vol, &s);
        let fc = render(&mut c, &vol, &s);
        assert_valid(&fc, "cpu perspective");
        let d = compare(48, 48, &fg.rgba, &fc.rgba).unwrap();
        eprintln!(
            "{method} perspective+crop: mean {:.3}/255 max {:.1}/255 covered {:.2}",
            d.mean_abs * 255.0,
            d.max_abs * 255.0,
            d.covered_fraction
        );
        assert!(d.covered_fraction > 0.1);
        assert!(
            d.mean_abs <= 0.5 / 255.0 && d.max_abs <= 4.0 / 255.0,
            "{method}: {d:?}"
        );
    }
}
