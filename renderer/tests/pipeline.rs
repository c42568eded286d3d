//! The pipeline is derived from the scene, and it is exact where two pipelines overlap, on the
//! reference, the CPU path and the GPU path alike: an achromatic scene rendered with RGB light
//! buffers equals the scalar-buffer image (≤ 1e-6 in linear RGB); two lights at half intensity
//! in the same direction equal one light; a light of intensity 0 equals no light (and is left
//! out); lights from both hemispheres add up (two passes: the image is linear in the light);
//! chromatic extinction reddens the light with depth.

mod common;
use common::*;
use renderer::{Frame, LightBuffer, Method, Renderer, Scene};

/// Asserts that `a` and `b` differ by at most `tol` in linear RGBA (printing the difference).
fn assert_linear_close(r: &Renderer, what: &str, a: &Frame, b: &Frame, tol: f32) {
    let d = max_abs_diff(&a.rgba, &b.rgba);
    eprintln!("{} {what}: {d:e}", r.backend_description());
    assert!(
        d <= tol,
        "{} {what}: differs by {d}, over {tol}",
        r.backend_description()
    );
}

/// Scenes that cover the kernels: orthographic ICS and SCS (the vectorised composite), PI and
/// perspective (the per-pixel loop), paper SCS (the lerp), a back light.
fn cases() -> Vec<(String, Scene)> {
    let mut out = Vec::new();
    for (method, fidelity, perspective, back) in [
        (Method::Ics, renderer::Fidelity::Default, false, false),
        (Method::Scs, renderer::Fidelity::Default, false, true),
        (Method::Scs, renderer::Fidelity::Paper, false, false),
        (Method::PiIcs, renderer::Fidelity::Default, true, false),
        (Method::PiScs, renderer::Fidelity::Default, false, true),
    ] {
        let mut s = scene(method, "sharp", 40);
        s.slice_distance = 1.25;
        s.subsamples = 2;
        s.fidelity = fidelity;
        if perspective {
            s.camera.projection = renderer::Projection::Perspective;
        }
        if back {
            s.lights[0].direction = [0.3, 0.4, -0.8];
        }
        s.lights[0].color = [1.0, 0.7, 0.4];
        out.push((
            format!("{method}-{fidelity:?}-persp={perspective}-back={back}"),
            s,
        ));
    }
    out
}

#[test]
fn achromatic_scene_with_rgb_buffers_equals_scalar_buffers() {
    let vol = sphere_plane(32);
    for r in &mut backends() {
        for (name, mut s) in cases() {
            // Two lights, so the several-light kernels take part too.
            let mut fill = s.lights[0];
            fill.direction = [0.5, -0.3, 0.8 * fill.direction[2].signum()];
            fill.intensity = 0.4;
            for lights in [1, 2] {
                s.lights.truncate(1);
                if lights == 2 {
                    s.lights.push(fill);
                }
                s.rgb_light_buffer = false;
                let scalar = render(r, &vol, &s);
                s.rgb_light_buffer = true;
                let rgb = render(r, &vol, &s);
                assert_eq!(scalar.stats.pipeline.light_buffer, LightBuffer::Scalar);
                assert_eq!(rgb.stats.pipeline.light_buffer, LightBuffer::Rgb);
                let what = format!("{name} lights={lights}: RGB buffer vs scalar");
                assert_linear_close(r, &what, &scalar, &rgb, 1e-6);
            }
        }
    }
}

#[test]
fn two_half_lights_equal_one_light() {
    let vol = sphere_plane(32);
    for r in &mut backends() {
        for (name, mut s) in cases() {
            let one = render(r, &vol, &s);
            let mut half = s.lights[0];
            half.intensity *= 0.5;
            s.lights = vec![half, half];
            let two = render(r, &vol, &s);
            assert_eq!(
                (one.stats.pipeline.lights, two.stats.pipeline.lights),
                (1, 2)
            );
            let what = format!("{name}: two lights at half intensity vs one");
            assert_linear_close(r, &what, &one, &two, 1e-6);
        }
    }
}

#[test]
fn a_light_of_intensity_zero_equals_no_light() {
    let vol = sphere_plane(32);
    for r in &mut backends() {
        for (name, mut s) in cases() {
            s.lights[0].intensity = 0.0;
            let dark = render(r, &vol, &s);
            // Also beside a light that shines: only the dark one is left out.
            let mut lit = s.clone();
            lit.lights.push(renderer::Light::default());
            let with = render(r, &vol, &lit);
            s.lights.clear();
            let none = render(r, &vol, &s);
            lit.lights.remove(0);
            let without = render(r, &vol, &lit);
            assert_eq!(dark.stats.pipeline.lights, 0, "{name}");
            assert_eq!(dark.stats.pipeline.light_buffer, LightBuffer::None);
            assert_eq!(dark.stats.light_cells, 0);
            assert_eq!(dark.rgba, none.rgba, "{} {name}", r.backend_description());
            assert_eq!(with.stats.pipeline.lights, 1);
            assert_eq!(
                with.rgba,
                without.rgba,
                "{} {name}",
                r.backend_description()
            );
        }
    }
}

/// A frame with lights on both sides is the sum of what each side adds to the ambient image:
/// `I(A + B) = I(A) + (I(B) − I(B₀))`, `B₀` the back light at an intensity too faint to change a
/// value (its frame is the back-to-front ambient image: the pre-integrated segments that cross
/// the box's faces are taken by the end inside the box, so the two orders' ambient images differ
/// there), without early termination, which only the front pass could apply.
#[test]
fn lights_from_both_hemispheres_add_up() {
    let vol = sphere_plane(32);
    for r in &mut backends() {
        for method in [Method::Ics, Method::Scs, Method::PiScs] {
            let mut s = scene(method, "sharp", 40);
            s.early_termination = 0.0;
            s.slice_distance = 1.25;
            let front = renderer::Light {
                direction: [-0.4, 0.5, 0.77],
                color: [1.0, 0.8, 0.6],
                ..renderer::Light::default()
            };
            let back = renderer::Light {
                direction: [0.3, 0.4, -0.8],
                color: [0.5, 0.7, 1.0],
                intensity: 0.8,
                ..renderer::Light::default()
            };
            let mut at = |lights: Vec<renderer::Light>| {
                s.lights = lights;
                render(r, &vol, &s)
            };
            let both = at(vec![back, front]);
            let a = at(vec![front]);
            let b = at(vec![back]);
            let none = at(vec![renderer::Light {
                intensity: 1e-20,
                ..back
            }]);
            assert!(!none.stats.front_to_back && none.stats.pipeline.lights == 1);
            assert_eq!(both.stats.pipeline.passes, 2);
            assert!(both.stats.front_to_back, "the front pass comes first");
            assert_eq!((a.stats.pipeline.passes, b.stats.pipeline.passes), (1, 1));
            let mut worst = 0.0f32;
            for i in 0..both.rgba.len() {
                if i % 4 == 3 {
                    // Coverage is the first (front-to-back) pass's.
                    worst = worst.max((both.rgba[i] - a.rgba[i]).abs());
                    continue;
                }
                let sum = a.rgba[i] + b.rgba[i] - none.rgba[i];
                worst = worst.max((both.rgba[i] - sum).abs());
            }
            eprintln!(
                "{} {method}: both vs sum {worst:e}",
                r.backend_description()
            );
            assert!(
                worst <= 1e-5,
                "{} {method}: {worst}",
                r.backend_description()
            );
            // And both sides are visible in the image.
            assert!(max_abs_diff(&both.rgba, &a.rgba) > 0.01);
            assert!(max_abs_diff(&both.rgba, &b.rgba) > 0.01);
        }
    }
}

/// Red light travels further through tissue whose extinction is chromatic: behind the sphere
/// the light buffer is redder than blue, and the image is redder than with achromatic tissue.
#[test]
fn chromatic_extinction_reddens_the_light() {
    let vol = sphere_plane(32);
    for r in &mut backends() {
        r.set_light_readback(true);
        let mut s = scene(Method::Ics, "sharp", 40);
        s.slice_distance = 1.0;
        for p in &mut s.transfer_function.points {
            p.extinction = Some([0.2, 0.6, 1.0]);
        }
        let f = render(r, &vol, &s);
        assert_eq!(f.stats.pipeline.light_buffer, LightBuffer::Rgb);
        let l = r.last_light_buffer().expect("light readback").to_vec();
        assert_eq!(l.len() as u64, 3 * f.stats.light_cells);
        let cells: Vec<&[f32]> = l.chunks(3).collect();
        assert!(
            cells
                .iter()
                .all(|c| c[0] >= c[1] - 1e-6 && c[1] >= c[2] - 1e-6)
        );
        assert!(
            cells.iter().any(|c| c[0] > 0.5 && c[2] < 0.2),
            "{}: no reddened shadow",
            r.backend_description()
        );
        let grey = {
            let mut g = s.clone();
            for p in &mut g.transfer_function.points {
                p.extinction = None;
            }
            render(r, &vol, &g)
        };
        let redness = |f: &renderer::Frame| -> f64 {
            f.rgba
                .chunks(4)
                .map(|p| f64::from(p[0]) - f64::from(p[2]))
                .sum()
        };
        assert!(redness(&f) > redness(&grey) + 1.0);
    }
}
