//! Helpers shared by the renderer's integration tests: tiny analytic volumes (independent of the
//! simulator's phantoms), scenes, and the GPU availability rule (skip with a printed reason when
//! no adapter exists, fail when `CI=true`).
#![allow(dead_code)]

use protocol::{Volume, Voxels};
use renderer::{BackendKind, Frame, Renderer, Scene};
use std::path::PathBuf;

/// An `n³` u8 volume whose voxel at unit-cube position `p` (corners at 0 and 1) is
/// `round(255·f(p))`.
pub fn field(n: u32, f: impl Fn([f32; 3]) -> f32) -> Volume {
    let e = n as f32 - 1.0;
    let mut v = Vec::with_capacity((n * n * n) as usize);
    for z in 0..n {
        for y in 0..n {
            for x in 0..n {
                let s = f([x as f32 / e, y as f32 / e, z as f32 / e]);
                v.push((s * 255.0).round() as u8);
            }
        }
    }
    Volume::new([n, n, n], Voxels::U8(v)).unwrap()
}

/// Sphere of radius 0.22 (fraction of the edge) centred above a slab ("plane") near the bottom.
pub fn sphere_plane(n: u32) -> Volume {
    field(n, |p| {
        let d = ((p[0] - 0.5).powi(2) + (p[1] - 0.6).powi(2) + (p[2] - 0.5).powi(2)).sqrt();
        let sphere =
            (1.0 - (d - 0.22) * 8.0).clamp(0.0, 1.0) * 0.5 + 0.25 * (d < 0.22) as u8 as f32;
        let plane = if (0.12..0.22).contains(&p[1]) {
            0.9
        } else {
            0.0
        };
        sphere.max(plane).min(1.0)
    })
}

/// Spherical shell with a smooth profile.
pub fn shell(n: u32) -> Volume {
    field(n, |p| {
        let r = ((p[0] - 0.5).powi(2) + (p[1] - 0.5).powi(2) + (p[2] - 0.5).powi(2)).sqrt();
        (1.0 - ((r - 0.32) / 0.06).powi(2)).max(0.0)
    })
}

/// Every voxel the same value.
pub fn constant(dims: [u32; 3], value: u8) -> Volume {
    let n = (dims[0] * dims[1] * dims[2]) as usize;
    Volume::new(dims, Voxels::U8(vec![value; n])).unwrap()
}

/// A small scene over `tf` preset with a viewport of `w × w`.
pub fn scene(method: renderer::Method, preset: &str, w: u32) -> Scene {
    let mut s = Scene::builtin("sphere-plane").unwrap();
    s.method = method;
    s.transfer_function = renderer::TransferFunction::preset(preset).unwrap();
    s.viewport = renderer::Viewport {
        width: w,
        height: w,
    };
    s
}

/// The production CPU path.
/// The sharp TF at `w × h`, `d = 0.5`, one sub-sample, its light from `dir`.
pub fn sharp_lit(method: renderer::Method, w: u32, h: u32, dir: [f32; 3]) -> Scene {
    let mut s = scene(method, "sharp", w);
    s.viewport.height = h;
    s.slice_distance = 0.5;
    s.subsamples = 1;
    if let Some(l) = s.lights.first_mut() {
        l.direction = dir;
    }
    s
}

/// Two half-intensity lights from opposite sides (a grazing one from the right, one from behind)
/// through chromatic tissue: two slicing passes, each with its own RGB light buffer.
pub fn two_lights_chromatic(s: &mut Scene) {
    if let Some(l) = s.lights.first_mut() {
        // Half the intensity each, so that the lit image stays within [0, 1].
        l.direction = [0.95, 0.2, 0.25];
        l.intensity *= 0.5;
        let mut fill = *l;
        fill.direction = [-0.5, 0.5, -0.7];
        s.lights.push(fill);
    }
    for p in &mut s.transfer_function.points {
        p.extinction = Some([0.2, 0.6, 1.0]);
    }
}

/// Puts the scene's first light behind the volume when `back` (else leaves it in front) and
/// names the side, for test case names.
pub fn light_side(s: &mut Scene, back: bool) -> &'static str {
    if !back {
        return "front";
    }
    if let Some(l) = s.lights.first_mut() {
        l.direction = [0.3, 0.4, -0.8];
    }
    "back"
}

/// Every backend this machine has: the reference, the CPU path and, where an adapter exists,
/// the GPU path.
pub fn backends() -> Vec<Renderer> {
    let mut b = vec![reference(), cpu()];
    b.extend(gpu());
    b
}

/// The largest absolute difference of two equally long sets of values (linear RGBA images,
/// light buffers).
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

pub fn cpu() -> Renderer {
    Renderer::new(BackendKind::Cpu).unwrap()
}

/// The f64 reference path every other path is held to.
pub fn reference() -> Renderer {
    Renderer::new(BackendKind::Reference).unwrap()
}

/// Renders `s` with both renderers and asserts the agreement every path owes the reference:
/// mean absolute difference ≤ 0.5/255 and maximum ≤ 4/255 on 8-bit sRGB display values, on a
/// scene that covers at least `min_covered` of the frame. On failure both images are written
/// to target/test-artifacts/.
pub fn assert_agree(
    test: &mut Renderer,
    reference: &mut Renderer,
    vol: &Volume,
    s: &Scene,
    name: &str,
    min_covered: f64,
) {
    let ft = render(test, vol, s);
    let fr = render(reference, vol, s);
    assert_valid(&ft, &format!("{name} ({})", test.kind()));
    assert_valid(&fr, &format!("{name} ({})", reference.kind()));
    let d = renderer::metrics::compare(ft.width, ft.height, &ft.rgba, &fr.rgba).unwrap();
    let linear_max = max_abs_diff(&ft.rgba, &fr.rgba);
    eprintln!(
        "{name}: mean {:.3}/255 max {:.2}/255 (linear max {linear_max:.1e}) covered {:.2}",
        d.mean_abs * 255.0,
        d.max_abs * 255.0,
        d.covered_fraction
    );
    assert!(
        d.covered_fraction >= min_covered,
        "{name}: scene too empty ({})",
        d.covered_fraction
    );
    if d.mean_abs > 0.5 / 255.0 || d.max_abs > 4.0 / 255.0 {
        let dir = artifacts_dir();
        let file = |who: &str| dir.join(format!("{name}-{who}.png"));
        renderer::output::write_png(&ft, &file(test.kind().name())).unwrap();
        renderer::output::write_png(&fr, &file("reference")).unwrap();
        panic!(
            "{name}: mean {} max {} (×255)",
            d.mean_abs * 255.0,
            d.max_abs * 255.0
        );
    }
}

/// The GPU renderer, or `None` (printing why) when no adapter exists. Panics under `CI=true`.
pub fn gpu() -> Option<Renderer> {
    match Renderer::new(BackendKind::Gpu) {
        Ok(r) => Some(r),
        Err(e) => {
            if std::env::var("CI").is_ok_and(|v| v == "true") {
                panic!("CI=true but no GPU adapter: {e}");
            }
            eprintln!("SKIPPED: no wgpu adapter ({e})");
            None
        }
    }
}

pub fn render(r: &mut Renderer, v: &Volume, s: &Scene) -> Frame {
    r.render(v, s).unwrap()
}

pub fn artifacts_dir() -> PathBuf {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/test-artifacts");
    std::fs::create_dir_all(&p).unwrap();
    p
}

/// Asserts finite values in [0, 1] on every channel.
pub fn assert_valid(f: &Frame, what: &str) {
    for (i, &v) in f.rgba.iter().enumerate() {
        assert!(
            v.is_finite() && (0.0..=1.0 + 1e-6).contains(&v),
            "{what}: value {v} at {i}"
        );
    }
}

pub fn luminance_at(f: &Frame, x: u32, y: u32) -> f32 {
    let i = ((y * f.width + x) * 4) as usize;
    0.2126 * f.rgba[i] + 0.7152 * f.rgba[i + 1] + 0.0722 * f.rgba[i + 2]
}
