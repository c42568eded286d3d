//! The GPU path agrees with the f64 reference: mean absolute difference ≤ 0.5/255 and maximum
//! ≤ 4/255 on 8-bit sRGB display values, for every method, on small scenes (lavapipe in CI).

mod common;
use common::*;
use renderer::{Fidelity, Method};

fn check(method: Method, fidelity: Fidelity, light_back: bool, preset: &str, d: f32) {
    let Some(mut g) = gpu() else { return };
    let mut r = reference();
    let vol = sphere_plane(40);
    let mut s = scene(method, preset, 48);
    s.slice_distance = d;
    s.subsamples = 2;
    s.fidelity = fidelity;
    let name = format!(
        "gpu-{method}-{fidelity:?}-{}",
        light_side(&mut s, light_back)
    );
    assert_agree(&mut g, &mut r, &vol, &s, &name, 0.1);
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
    let mut r = reference();
    let vol = sphere_plane(40);
    for method in [Method::Ics, Method::PiScs, Method::RaycastPhong] {
        let mut s = scene(method, "tissue", 48);
        s.camera.projection = renderer::Projection::Perspective;
        s.camera.distance = 2.5;
        s.crop = renderer::CropBox {
            min: [0.1, 0.0, 0.2],
            max: [0.8, 1.0, 0.9],
        };
        assert_agree(
            &mut g,
            &mut r,
            &vol,
            &s,
            &format!("gpu-{method}-perspective-crop"),
            0.1,
        );
    }
}

/// Several lights from both hemispheres (two passes), chromatic extinction (RGB buffers); the
/// intensities add up to 1.
#[test]
fn several_lights_and_chromatic_extinction() {
    let Some(mut g) = gpu() else { return };
    let mut r = reference();
    let vol = sphere_plane(40);
    let lights = vec![
        renderer::Light {
            direction: [-0.4, 0.5, 0.77],
            color: [1.0, 0.9, 0.8],
            intensity: 0.5,
            ..renderer::Light::default()
        },
        renderer::Light {
            direction: [0.7, -0.1, 0.7],
            color: [0.6, 0.7, 1.0],
            intensity: 0.25,
            softness_deg: 40.0,
            ..renderer::Light::default()
        },
        renderer::Light {
            direction: [0.2, 0.6, -0.75],
            intensity: 0.25,
            softness_deg: 10.0,
            ..renderer::Light::default()
        },
    ];
    for (method, fidelity) in [
        (Method::Ics, Fidelity::Default),
        (Method::Scs, Fidelity::Paper),
        (Method::PiScs, Fidelity::Default),
        (Method::RaycastPhong, Fidelity::Default),
    ] {
        let mut s = scene(method, "skin", 48);
        s.slice_distance = 1.5;
        s.subsamples = 2;
        s.fidelity = fidelity;
        s.lights = lights.clone();
        assert_agree(
            &mut g,
            &mut r,
            &vol,
            &s,
            &format!("gpu-{method}-{fidelity:?}-three-lights-chromatic"),
            0.1,
        );
    }
}
/// Zoomed in until a light cell spans two pixels: the shaders place and read the cells as the
/// reference does, orthographic and perspective.
#[test]
fn light_cells_of_several_pixels() {
    let Some(mut g) = gpu() else { return };
    let mut r = reference();
    let vol = sphere_plane(40);
    for (method, back, perspective) in [
        (Method::Ics, false, false),
        (Method::Scs, true, false),
        (Method::PiIcs, false, false),
        (Method::Ics, true, true),
    ] {
        let mut s = scene(method, if back { "soft" } else { "sharp" }, 48);
        s.camera.zoom = 3.0;
        if perspective {
            s.camera.projection = renderer::Projection::Perspective;
            s.camera.distance = 2.5;
        }
        s.slice_distance = 1.0;
        s.subsamples = 2;
        let name = format!(
            "gpu-{method}-zoom3-persp{perspective}-{}",
            light_side(&mut s, back)
        );
        assert_agree(&mut g, &mut r, &vol, &s, &name, 0.1);
    }
}
