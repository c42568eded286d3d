//! The production CPU path agrees with the f64 reference: mean absolute difference ≤ 0.5/255
//! and maximum ≤ 4/255 on 8-bit sRGB display values, for every method, fidelity mode, light
//! side, projection, crop, voxel type and the awkward geometry (a crop face exactly on voxel
//! centres seen along an axis, anisotropic spacing, non-square viewports).

mod common;
use common::*;
use protocol::{Volume, Voxels};
use renderer::{CropBox, Fidelity, Method, Projection};

const METHODS: [Method; 6] = Method::ALL;

#[test]
fn every_method_fidelity_and_light_side() {
    let (mut c, mut r) = (cpu(), reference());
    let vol = sphere_plane(40);
    for method in METHODS {
        for fidelity in [Fidelity::Default, Fidelity::Paper] {
            for back in [false, true] {
                let preset = if back { "soft" } else { "sharp" };
                let mut s = scene(method, preset, 48);
                s.slice_distance = if method.is_slice_based() { 1.5 } else { 1.0 };
                s.subsamples = 2;
                s.fidelity = fidelity;
                let name = format!("{method}-{fidelity:?}-{}", light_side(&mut s, back));
                assert_agree(&mut c, &mut r, &vol, &s, &name, 0.1);
            }
        }
    }
}

#[test]
fn perspective_and_crop_front_and_back() {
    let (mut c, mut r) = (cpu(), reference());
    let vol = sphere_plane(40);
    for method in METHODS {
        for back in [false, true] {
            let mut s = scene(method, "tissue", 48);
            s.camera.projection = Projection::Perspective;
            s.camera.distance = 2.5;
            s.crop = CropBox {
                min: [0.1, 0.0, 0.2],
                max: [0.8, 1.0, 0.9],
            };
            s.subsamples = 3;
            let name = format!("{method}-perspective-crop-{}", light_side(&mut s, back));
            assert_agree(&mut c, &mut r, &vol, &s, &name, 0.1);
        }
    }
}

/// The heart scene's crop face (x = 0.5 of a 40-voxel edge: exactly between voxel centres 19
/// and 20) seen head-on and along the axes, where sample positions fall on the face.
#[test]
fn crop_face_on_the_lattice_and_axis_aligned_views() {
    let (mut c, mut r) = (cpu(), reference());
    let vol = sphere_plane(40);
    for (az, el) in [(90.0, 0.0), (0.0, 0.0), (90.0, 20.0), (180.0, 0.0)] {
        for method in [Method::Ics, Method::Scs, Method::PiIcs, Method::Raycast] {
            let mut s = scene(method, "sharp", 40);
            s.crop = CropBox {
                min: [0.0, 0.0, 0.0],
                max: [0.5, 1.0, 1.0],
            };
            s.camera.azimuth_deg = az;
            s.camera.elevation_deg = el;
            s.slice_distance = 1.0;
            assert_agree(
                &mut c,
                &mut r,
                &vol,
                &s,
                &format!("{method}-axis-{az}-{el}"),
                0.02,
            );
        }
    }
}

fn to_u16(v: &Volume) -> Volume {
    let Voxels::U8(d) = &v.voxels else {
        unreachable!()
    };
    Volume::new(
        v.dims,
        Voxels::U16(d.iter().map(|&x| u16::from(x) * 257).collect()),
    )
    .unwrap()
}

fn to_f32_with_non_finite(v: &Volume) -> Volume {
    let Voxels::U8(d) = &v.voxels else {
        unreachable!()
    };
    let mut f: Vec<f32> = d.iter().map(|&x| f32::from(x) / 255.0).collect();
    for (i, x) in f.iter_mut().enumerate() {
        match i % 997 {
            0 => *x = f32::NAN,
            1 => *x = f32::INFINITY,
            2 => *x = 1.5,
            3 => *x = -0.25,
            _ => {}
        }
    }
    Volume::new(v.dims, Voxels::F32(f)).unwrap()
}

#[test]
fn u16_and_f32_volumes() {
    let (mut c, mut r) = (cpu(), reference());
    let base = sphere_plane(32);
    for (kind, vol) in [
        ("u16", to_u16(&base)),
        ("f32", to_f32_with_non_finite(&base)),
    ] {
        for method in [Method::Ics, Method::PiScs, Method::RaycastPhong] {
            let mut s = scene(method, "sharp", 40);
            s.slice_distance = 1.25;
            assert_agree(&mut c, &mut r, &vol, &s, &format!("{method}-{kind}"), 0.1);
        }
    }
    let f = render(
        &mut c,
        &to_f32_with_non_finite(&base),
        &scene(Method::Ics, "sharp", 16),
    );
    assert!(f.stats.non_finite_voxels > 0);
}

#[test]
fn no_light_anisotropic_spacing_and_odd_viewports() {
    let (mut c, mut r) = (cpu(), reference());
    let mut vol = sphere_plane(32);
    vol.spacing = [0.5, 1.0, 2.0];
    for method in [Method::Ics, Method::Scs, Method::PiScs] {
        for (w, h) in [(61, 37), (23, 70)] {
            let mut s = scene(method, "tissue", 48);
            s.viewport = renderer::Viewport {
                width: w,
                height: h,
            };
            s.slice_distance = 0.75;
            assert_agree(
                &mut c,
                &mut r,
                &vol,
                &s,
                &format!("{method}-aniso-{w}x{h}"),
                0.02,
            );
            s.lights.clear();
            assert_agree(
                &mut c,
                &mut r,
                &vol,
                &s,
                &format!("{method}-nolight-{w}x{h}"),
                0.02,
            );
        }
    }
}

/// The light buffer itself, not only the image: the last `L_q` agrees cell by cell.
#[test]
fn last_light_buffer_agrees() {
    let (mut c, mut r) = (cpu(), reference());
    c.set_light_readback(true);
    r.set_light_readback(true);
    let vol = sphere_plane(32);
    for method in [Method::Ics, Method::Scs, Method::PiIcs] {
        let mut s = scene(method, "sharp", 40);
        s.slice_distance = 0.8;
        render(&mut c, &vol, &s);
        render(&mut r, &vol, &s);
        let (lc, lr) = (
            c.last_light_buffer().unwrap(),
            r.last_light_buffer().unwrap(),
        );
        assert_eq!(lc.len(), lr.len());
        let worst = max_abs_diff(lc, lr);
        assert!(worst < 2e-3, "{method}: light buffers differ by {worst}");
        assert!(
            lr.iter().any(|&v| v < 0.5),
            "{method}: no shadow in the buffer"
        );
    }
}

/// A TF with an α_ref step (τ from 0 to 1e4 within one table entry) at a small slice distance:
/// the classification is the reference's (optical depth interpolated, then `1 − e^(−τΔ)`).
#[test]
fn opacity_step_at_small_slice_distance() {
    let (mut c, mut r) = (cpu(), reference());
    let vol = sphere_plane(24);
    let point = |s, alpha| renderer::ControlPoint::new(s, [0.9, 0.8, 0.7], alpha);
    for method in [Method::Ics, Method::Scs, Method::Raycast] {
        let mut s = scene(method, "sharp", 32);
        s.transfer_function = renderer::TransferFunction {
            name: "custom".into(),
            points: vec![
                point(0.0, 0.0),
                point(0.5, 0.0),
                point(0.5, 1.0),
                point(1.0, 1.0),
            ],
        };
        s.slice_distance = 0.05;
        assert_agree(
            &mut c,
            &mut r,
            &vol,
            &s,
            &format!("{method}-alpha-step"),
            0.05,
        );
    }
}

/// Several lights (both hemispheres: two passes), coloured lights, chromatic extinction (RGB
/// buffers), every method and both fidelity modes, orthographic and perspective. The lights'
/// intensities add up to at most 1, so every value stays in [0, 1].
#[test]
fn several_lights_and_chromatic_extinction() {
    let (mut c, mut r) = (cpu(), reference());
    let vol = sphere_plane(36);
    let light =
        |direction: [f32; 3], color: [f32; 3], intensity: f32, softness_deg: f32| renderer::Light {
            direction,
            color,
            intensity,
            softness_deg,
            ..renderer::Light::default()
        };
    let key = light([-0.4, 0.5, 0.77], [1.0, 0.9, 0.8], 0.5, 20.0);
    let fill = light([0.7, -0.1, 0.7], [0.6, 0.7, 1.0], 0.25, 40.0);
    let rim = light([0.2, 0.6, -0.75], [1.0; 3], 0.25, 10.0);
    let quarter = |l: renderer::Light| renderer::Light {
        intensity: 0.25,
        ..l
    };
    let top = light([0.1, -0.7, 0.7], [1.0; 3], 0.25, 25.0);
    for method in METHODS {
        for fidelity in [Fidelity::Default, Fidelity::Paper] {
            for (what, lights, chromatic, perspective) in [
                ("key-fill", vec![key, fill], false, false),
                ("key-fill-rim", vec![key, fill, rim], true, false),
                ("rim-chromatic", vec![rim], true, true),
                (
                    "four",
                    vec![quarter(key), fill, quarter(rim), top],
                    true,
                    false,
                ),
            ] {
                let mut s = scene(method, "tissue", 40);
                s.slice_distance = if method.is_slice_based() { 1.5 } else { 1.0 };
                s.subsamples = 2;
                s.fidelity = fidelity;
                s.lights = lights;
                if chromatic {
                    s.transfer_function = renderer::TransferFunction::preset("skin").unwrap();
                }
                if perspective {
                    s.camera.projection = Projection::Perspective;
                    s.camera.distance = 2.5;
                }
                let name = format!("{method}-{fidelity:?}-{what}");
                assert_agree(&mut c, &mut r, &vol, &s, &name, 0.1);
            }
        }
    }
}

/// Every light's last light buffer, RGB ones included, agrees cell by cell.
#[test]
fn every_light_buffer_agrees() {
    let (mut c, mut r) = (cpu(), reference());
    c.set_light_readback(true);
    r.set_light_readback(true);
    let vol = sphere_plane(32);
    for method in [Method::Ics, Method::Scs, Method::PiIcs] {
        let mut s = scene(method, "skin", 40);
        s.slice_distance = 0.8;
        s.lights.push(renderer::Light {
            direction: [0.3, 0.4, -0.8],
            ..renderer::Light::default()
        });
        s.lights.push(renderer::Light {
            direction: [0.6, 0.1, 0.7],
            softness_deg: 45.0,
            ..renderer::Light::default()
        });
        render(&mut c, &vol, &s);
        render(&mut r, &vol, &s);
        let (lc, lr) = (c.last_light_buffers(), r.last_light_buffers());
        assert_eq!(lc.len(), 3);
        assert_eq!(lc.len(), lr.len());
        for (i, (a, b)) in lc.iter().zip(lr).enumerate() {
            assert_eq!(a.len(), b.len());
            let worst = max_abs_diff(a, b);
            assert!(
                worst < 2e-3,
                "{method} light {i}: buffers differ by {worst}"
            );
            assert!(b.iter().any(|&v| v < 0.5), "{method} light {i}: no shadow");
        }
    }
}

/// The scalar kernels (what a CPU without AVX2 + FMA runs, with no row pairs made) agree with
/// the reference too, and one CPU backend switched between the kernel sets (every one this CPU
/// has) keeps agreeing: the SIMD kernels read the u8 volume's row pairs, the scalar ones do not
/// need them.
#[test]
fn scalar_kernels_and_switching_kernel_sets() {
    use renderer::cpu::Isa;
    let (mut c, mut r) = (cpu(), reference());
    let vol = sphere_plane(40);
    let simd = [Isa::Avx2, Isa::Avx512]
        .into_iter()
        .filter(|i| i.supported());
    for isa in std::iter::once(Isa::Scalar)
        .chain(simd)
        .chain(std::iter::once(Isa::Scalar))
    {
        c.set_cpu_isa(isa);
        for method in [Method::Ics, Method::Scs, Method::Raycast] {
            let mut s = scene(method, "sharp", 48);
            s.subsamples = 2;
            let name = format!("{method}-{}", isa.name());
            assert_agree(&mut c, &mut r, &vol, &s, &name, 0.1);
        }
    }
}

/// Zoomed in until a plane pixel is under half a voxel, a light cell spans several pixels
/// (two at zoom 3, three at zoom 5): the eye reads the coarser light buffer between its cells,
/// orthographic (the vectorised row reads) and perspective (the per-pixel reads).
#[test]
fn light_cells_of_several_pixels() {
    let (mut c, mut r) = (cpu(), reference());
    let vol = sphere_plane(40);
    for (zoom, cell) in [(3.0, 2), (5.0, 3)] {
        for method in [Method::Ics, Method::Scs, Method::PiIcs, Method::PiScs] {
            for perspective in [false, true] {
                for back in [false, true] {
                    let mut s = scene(method, if back { "soft" } else { "sharp" }, 48);
                    s.camera.zoom = zoom;
                    if perspective {
                        s.camera.projection = Projection::Perspective;
                        s.camera.distance = 2.5;
                    }
                    s.slice_distance = 1.0;
                    s.subsamples = 2;
                    let plan = renderer::plan::FramePlan::new(
                        &vol,
                        &s,
                        &renderer::tf_table::TfTable::new(&s.transfer_function),
                    )
                    .unwrap();
                    let side = light_side(&mut s, back);
                    if !perspective {
                        assert!(
                            plan.lights().all(|l| l.cell == f64::from(cell)),
                            "zoom {zoom}: cells of {cell} pixels expected"
                        );
                    }
                    let name = format!("{method}-zoom{zoom}-persp{perspective}-{side}");
                    assert_agree(&mut c, &mut r, &vol, &s, &name, 0.1);
                }
            }
        }
    }
    // Two lights through chromatic tissue (an RGB buffer, the general shading) on cells of two.
    let mut s = scene(Method::Ics, "sharp", 48);
    s.camera.zoom = 3.0;
    s.slice_distance = 0.5;
    two_lights_chromatic(&mut s);
    assert_agree(
        &mut c,
        &mut r,
        &vol,
        &s,
        "ics-zoom3-two-lights-chromatic",
        0.1,
    );
}
