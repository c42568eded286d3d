//! The model's rules on small scenes: SCS n = 0 equals ICS; a transparent scene keeps L = 1
//! through 10,000 slices; light from the viewer's side and from behind; the θ_max clamp is
//! reported; "model only what a scene requires" (no light → no light buffer, PI table only for
//! PI methods and only rebuilt when TF or Δ change, empty-space skipping exact and cheaper).

mod common;
use common::*;
use protocol::{Volume, Voxels};
use renderer::metrics::compare;
use renderer::{Camera, Fidelity, Light, Method, Renderer, Scene, TransferFunction};

#[test]
fn scs_with_zero_subsamples_equals_ics() {
    let vol = sphere_plane(32);
    for r in &mut backends() {
        let mut s = scene(Method::Ics, "sharp", 32);
        let ics = render(r, &vol, &s);
        s.method = Method::Scs;
        s.subsamples = 0;
        let scs = render(r, &vol, &s);
        assert_eq!(ics.rgba, scs.rgba, "{}", r.backend_description());
    }
}

#[test]
fn transparent_scene_keeps_light_at_one_through_10000_slices() {
    // A 6×6×102 column, transparent under the TF, looked at along z with 10,000+ slices and a
    // blurred, sheared light (kernel passes and offsets both happen). The last light buffer must
    // still be 1 everywhere.
    let vol = Volume::new([6, 6, 102], Voxels::U8(vec![128; 6 * 6 * 102])).unwrap();
    let scene = Scene {
        method: Method::Ics,
        slice_distance: 0.01,
        viewport: renderer::Viewport {
            width: 8,
            height: 8,
        },
        camera: Camera {
            azimuth_deg: 0.0,
            elevation_deg: 0.0,
            zoom: 12.0,
            ..Camera::default()
        },
        transfer_function: TransferFunction::constant([1.0; 3], 0.0),
        lights: vec![Light {
            direction: [0.3, 0.2, 1.0],
            softness_deg: 30.0,
            ..Light::default()
        }],
        empty_space_skipping: false,
        ..Scene::default()
    };
    for r in &mut backends() {
        r.set_light_readback(true);
        let f = render(r, &vol, &scene);
        assert!(f.stats.slices >= 10_000, "only {} slices", f.stats.slices);
        let l = r.last_light_buffer().expect("light readback");
        assert!(l.len() > 64);
        let worst = l.iter().map(|v| (v - 1.0).abs()).fold(0.0f32, f32::max);
        eprintln!(
            "{}: max |L − 1| = {worst:e} after {} slices",
            r.backend_description(),
            f.stats.slices
        );
        assert!(
            worst <= 1e-6,
            "{}: max |L − 1| = {worst}",
            r.backend_description()
        );
    }
}

#[test]
fn empty_space_skipping_is_exact_and_cheaper() {
    let vol = sphere_plane(40);
    for r in &mut backends() {
        for method in [Method::Ics, Method::PiScs] {
            let mut s = scene(method, "sharp", 40);
            s.slice_distance = 0.5;
            let skip = render(r, &vol, &s);
            s.empty_space_skipping = false;
            let full = render(r, &vol, &s);
            assert!(
                skip.stats.slices < full.stats.slices,
                "{} vs {}",
                skip.stats.slices,
                full.stats.slices
            );
            assert!(skip.stats.slices_skipped > 0);
            let d = max_abs_diff(&skip.rgba, &full.rgba);
            assert!(
                d < 2e-5,
                "{} {method}: skipping changed the image by {d}",
                r.backend_description()
            );
        }
    }
}

/// The CPU path's pre-integrated methods leave segment ends in segment-free bricks unsampled:
/// the image is bit-identical to sampling them, for both fidelity modes, light from either
/// side, several lights and perspective.
#[test]
fn segment_skipping_is_exact() {
    // A ball in empty space: the corners are far from it.
    let vol = field(48, |p| {
        let d = ((p[0] - 0.5).powi(2) + (p[1] - 0.55).powi(2) + (p[2] - 0.5).powi(2)).sqrt();
        (1.0 - (d - 0.2) * 10.0).clamp(0.0, 1.0)
    });
    let mut c = cpu();
    for method in [Method::PiIcs, Method::PiScs] {
        for (fidelity, back, persp) in [
            (Fidelity::Default, false, false),
            (Fidelity::Paper, true, false),
            (Fidelity::Default, true, true),
        ] {
            let mut s = scene(method, "sharp", 40);
            s.slice_distance = 0.75;
            s.subsamples = 2;
            s.fidelity = fidelity;
            let side = light_side(&mut s, back);
            if persp {
                s.camera.projection = renderer::Projection::Perspective;
                s.camera.distance = 2.5;
                two_lights_chromatic(&mut s);
            }
            // The scene has segment-free bricks.
            let tf = renderer::tf_table::TfTable::new(&s.transfer_function);
            let plan = renderer::plan::FramePlan::new(&vol, &s, &tf).unwrap();
            assert!(plan.occupancy.segment_free.contains(&true));
            c.set_cpu_segment_skipping(true);
            let on = render(&mut c, &vol, &s);
            c.set_cpu_segment_skipping(false);
            let off = render(&mut c, &vol, &s);
            assert_eq!(
                on.rgba, off.rgba,
                "{method} {fidelity:?} {side} perspective={persp}: segment skipping changed the image"
            );
        }
    }
}

#[test]
fn light_from_viewer_side_and_from_behind() {
    let vol = sphere_plane(40);
    let mut c = cpu();
    let mut s = scene(Method::Ics, "sharp", 48);
    let front = render(&mut c, &vol, &s);
    assert!(front.stats.front_to_back);
    if let Some(l) = s.lights.first_mut() {
        l.direction = [0.5, 0.3, -0.8];
    }
    let back = render(&mut c, &vol, &s);
    assert!(!back.stats.front_to_back);
    assert_valid(&front, "front");
    assert_valid(&back, "back");
    // The lit side faces the viewer in one case only: the images differ clearly.
    let d = compare(48, 48, &front.rgba, &back.rgba).unwrap();
    assert!(
        d.mean_abs_covered > 0.02,
        "front and back light look the same: {d:?}"
    );
    // Unshaded (k_a = 1) the slicing order must not matter: back to front equals front to back
    // (without early termination, which only the front-to-back order can apply).
    s.ambient = 1.0;
    s.early_termination = 0.0;
    let b2f = render(&mut c, &vol, &s);
    if let Some(l) = s.lights.first_mut() {
        l.direction = [0.5, 0.3, 0.8];
    }
    let f2b = render(&mut c, &vol, &s);
    assert!(!b2f.stats.front_to_back && f2b.stats.front_to_back);
    let m = max_abs_diff(&b2f.rgba, &f2b.rgba);
    assert!(m < 1e-6, "back-to-front vs front-to-back unshaded: {m}");
    if let Some(mut g) = gpu() {
        let gb = render(&mut g, &vol, &s);
        assert!(max_abs_diff(&gb.rgba, &f2b.rgba) < 1e-4);
    }
}

#[test]
fn clamp_angle_is_reported() {
    let vol = sphere_plane(24);
    let mut c = cpu();
    let mut s = scene(Method::Ics, "sharp", 24);
    let f = render(&mut c, &vol, &s);
    assert!(!f.stats.light_clamped);
    if let Some(l) = s.lights.first_mut() {
        l.direction = [1.0, 0.0, 0.01];
    }
    let f = render(&mut c, &vol, &s);
    assert!(f.stats.light_clamped);
    assert!(
        (f.stats.clamp_angle_deg - 80.0).abs() < 1e-3,
        "{}",
        f.stats.clamp_angle_deg
    );
    assert_valid(&f, "clamped");
    if let Some(l) = s.lights.first_mut() {
        l.direction = [1.0, 0.0, -0.01];
        l.max_angle_deg = 70.0;
    }
    let f = render(&mut c, &vol, &s);
    assert!(f.stats.light_clamped && !f.stats.front_to_back);
    assert!((f.stats.clamp_angle_deg - 70.0).abs() < 1e-3);
}

#[test]
fn only_what_the_scene_requires() {
    let vol = sphere_plane(24);
    let mut r: Renderer = cpu();
    let mut s = scene(Method::Ics, "sharp", 24);
    s.lights.clear();
    let f = render(&mut r, &vol, &s);
    assert_eq!(f.stats.light_cells, 0, "no light, no light buffer");
    assert!(!f.stats.preintegration_rebuilt, "ICS builds no PI table");
    s.lights = vec![Light::default()];
    assert!(render(&mut r, &vol, &s).stats.light_cells > 0);
    s.method = Method::PiIcs;
    assert!(render(&mut r, &vol, &s).stats.preintegration_rebuilt);
    assert!(
        !render(&mut r, &vol, &s).stats.preintegration_rebuilt,
        "same TF and Δ: cached"
    );
    s.camera.azimuth_deg += 10.0;
    assert!(
        !render(&mut r, &vol, &s).stats.preintegration_rebuilt,
        "camera moves do not rebuild"
    );
    s.slice_distance = 0.75;
    assert!(
        render(&mut r, &vol, &s).stats.preintegration_rebuilt,
        "Δ changed"
    );
    s.transfer_function = TransferFunction::preset("soft").unwrap();
    assert!(
        render(&mut r, &vol, &s).stats.preintegration_rebuilt,
        "TF changed"
    );
}
