//! "Stability at the extremes" (ILLUMINATION.md), one test per item. Small sizes: these run on
//! lavapipe in CI.

mod common;
use common::*;
use protocol::{Volume, Voxels};
use renderer::metrics::compare;
use renderer::{
    Camera, ControlPoint, Light, Method, RenderError, Scene, TransferFunction, Viewport,
};

fn step_tf() -> TransferFunction {
    let cp = |s, a| ControlPoint::new(s, [0.9, 0.8, 0.7], a);
    TransferFunction {
        name: "custom".into(),
        points: vec![cp(0.0, 0.0), cp(0.5, 0.0), cp(0.5, 1.0), cp(1.0, 1.0)],
    }
}

#[test]
fn slice_distance_from_0_01_to_8_is_finite_and_in_range() {
    let vol = sphere_plane(16);
    let mut c = cpu();
    let mut g = gpu();
    for method in [
        Method::Ics,
        Method::Scs,
        Method::PiScs,
        Method::RaycastPhong,
    ] {
        for d in [0.01, 0.1, 1.0, 8.0] {
            let mut s = scene(method, "sharp", 16);
            s.slice_distance = d;
            let f = render(&mut c, &vol, &s);
            assert_valid(&f, &format!("cpu {method} d={d}"));
            assert!(
                f.rgba.iter().skip(3).step_by(4).any(|&a| a > 0.1),
                "{method} d={d}: empty"
            );
            // The GPU pays ~4 ms per slice on lavapipe: the smallest d for one method only.
            if let Some(g) = &mut g
                && (d >= 0.1 || method == Method::Ics)
            {
                assert_valid(&render(g, &vol, &s), &format!("gpu {method} d={d}"));
            }
        }
    }
}

#[test]
fn error_against_converged_reference_does_not_increase_as_d_shrinks() {
    let vol = sphere_plane(32);
    let mut c = cpu();
    for method in [Method::Ics, Method::PiIcs] {
        let mut s = scene(method, "soft", 32);
        s.slice_distance = 1.0 / 16.0;
        let reference = render(&mut c, &vol, &s);
        let mut prev = f64::INFINITY;
        for d in [4.0, 2.0, 1.0, 0.5, 0.25] {
            s.slice_distance = d;
            let f = render(&mut c, &vol, &s);
            let e = compare(32, 32, &f.rgba, &reference.rgba).unwrap().mean_abs;
            eprintln!("{method} d={d}: mean abs error {e:.5}");
            assert!(
                e <= prev + 1e-4,
                "{method}: error rose from {prev} to {e} at d={d}"
            );
            prev = e;
        }
    }
}

#[test]
fn alpha_ref_zero_and_one_regions_and_tf_steps_at_d_0_01() {
    let vol = sphere_plane(12);
    let mut s = scene(Method::Ics, "sharp", 12);
    s.transfer_function = step_tf();
    s.slice_distance = 0.01;
    let mut c = cpu();
    let fc = render(&mut c, &vol, &s);
    assert_valid(&fc, "cpu");
    if let Some(mut g) = gpu() {
        let fg = render(&mut g, &vol, &s);
        assert_valid(&fg, "gpu");
        let m = max_abs_diff(&fc.rgba, &fg.rgba);
        eprintln!("f32 (gpu) vs f64 (cpu) max {m:e}");
        // Measured 2.1e-4: f32 trilinear next to a TF step flips a few samples across it.
        assert!(m < 1e-3, "f32 vs f64 max {m}");
    }
    for method in [Method::PiIcs, Method::PiScs] {
        s.method = method;
        s.slice_distance = 0.05;
        assert_valid(&render(&mut c, &vol, &s), "pi steps");
    }
}

#[test]
fn light_along_view_at_clamp_and_from_behind() {
    let vol = sphere_plane(20);
    let mut c = cpu();
    let mut g = gpu();
    for dir in [
        [0.0, 0.0, 1.0],
        [1.0, 0.0, 0.01],
        [0.0, 0.0, -1.0],
        [0.2, -0.1, -1.0],
        [-1.0, 0.3, -0.02],
    ] {
        for method in [Method::Ics, Method::Scs, Method::PiIcs, Method::PiScs] {
            let mut s = scene(method, "tissue", 20);
            if let Some(l) = s.lights.first_mut() {
                l.direction = dir;
            }
            let fc = render(&mut c, &vol, &s);
            assert_valid(&fc, &format!("cpu {method} {dir:?}"));
            if let Some(g) = &mut g {
                let fg = render(g, &vol, &s);
                assert_valid(&fg, &format!("gpu {method} {dir:?}"));
                let d = compare(20, 20, &fg.rgba, &fc.rgba).unwrap();
                assert!(
                    d.mean_abs <= 0.5 / 255.0 && d.max_abs <= 4.0 / 255.0,
                    "{method} {dir:?}: {d:?}"
                );
            }
        }
    }
}

/// Receiver plate at the back, a half-plate occluder 13 voxels in front, light 30° off the view
/// axis: the 10–90 % width (voxels) of the shadow edge on the receiver.
fn shadow_edge_width(d: f32, width: u32) -> f64 {
    let (nx, ny, nz) = (48u32, 48u32, 24u32);
    let mut v = vec![0u8; (nx * ny * nz) as usize];
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                let recv = z <= 2;
                let occl = (14..=16).contains(&z) && x < 24;
                if recv || occl {
                    v[(x + nx * (y + ny * z)) as usize] = 255;
                }
            }
        }
    }
    let vol = Volume::new([nx, ny, nz], Voxels::U8(v)).unwrap();
    let s = Scene {
        method: Method::Ics,
        slice_distance: d,
        viewport: Viewport { width, height: 8 },
        // zoom is relative to the short edge (8 px): width/4 makes the viewport 36 voxels wide.
        camera: Camera {
            azimuth_deg: 0.0,
            elevation_deg: 0.0,
            zoom: width as f32 / 4.0,
            ..Camera::default()
        },
        transfer_function: step_tf(),
        lights: vec![Light {
            direction: [-0.5, 0.0, 0.866],
            ..Light::default()
        }],
        ..Scene::default()
    };
    let mut c = cpu();
    let f = render(&mut c, &vol, &s);
    // Pixel size in voxels: 2R/(short·zoom) with R = 36.
    let px = 72.0 / (8.0 * f64::from(s.camera.zoom));
    let row: Vec<f64> = (0..width)
        .map(|x| f64::from(luminance_at(&f, x, 4)))
        .collect();
    // World x of pixel centre i: (i + 0.5 − W/2)·px; index x = world + 23.5. Profile over index x 25..41.
    let xs: Vec<(f64, f64)> = (0..width)
        .map(|i| {
            (
                (f64::from(i) + 0.5 - f64::from(width) / 2.0) * px + 23.5,
                row[i as usize],
            )
        })
        .filter(|(x, _)| (25.0..=41.0).contains(x))
        .collect();
    let lo = xs.iter().map(|p| p.1).fold(f64::INFINITY, f64::min);
    let hi = xs.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max);
    assert!(hi - lo > 0.1, "no shadow edge: {lo}..{hi}");
    let cross = |level: f64| -> f64 {
        let t = lo + level * (hi - lo);
        for w in xs.windows(2) {
            if w[0].1 < t && w[1].1 >= t {
                return w[0].0 + (t - w[0].1) / (w[1].1 - w[0].1) * (w[1].0 - w[0].0);
            }
        }
        panic!("profile never crosses {level}: {xs:?}");
    };
    cross(0.9) - cross(0.1)
}

#[test]
fn shadow_edge_width_is_independent_of_d_and_resolution() {
    let widths: Vec<f64> = [0.125, 0.5, 2.0]
        .iter()
        .map(|&d| shadow_edge_width(d, 64))
        .collect();
    eprintln!("edge widths (voxels) d = 0.125, 0.5, 2: {widths:?}");
    let (mn, mx) = widths
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(a, b), &w| (a.min(w), b.max(w)));
    assert!(mx / mn <= 1.2, "edge width depends on d: {widths:?}");
    let hi_res = shadow_edge_width(0.5, 128);
    eprintln!("edge width at 128 px: {hi_res}");
    assert!(
        (hi_res / widths[1] - 1.0).abs() <= 0.2,
        "edge width depends on resolution: {} vs {hi_res}",
        widths[1]
    );
}

#[test]
fn degenerate_and_odd_volumes() {
    let mut c = cpu();
    let mut g = gpu();
    let mut vols = vec![
        ("1x1x1", constant([1, 1, 1], 200)),
        (
            "2x2x2",
            Volume::new(
                [2, 2, 2],
                Voxels::U8(vec![0, 255, 40, 200, 255, 0, 90, 130]),
            )
            .unwrap(),
        ),
        (
            "1xNxN",
            Volume::new(
                [1, 16, 16],
                Voxels::U8((0..256).map(|i| (i % 251) as u8).collect()),
            )
            .unwrap(),
        ),
        (
            "u16 full range",
            Volume::new(
                [16, 16, 16],
                Voxels::U16((0..4096u32).map(|i| ((i * 65535) / 4095) as u16).collect()),
            )
            .unwrap(),
        ),
    ];
    let mut aniso = sphere_plane(16);
    aniso.spacing = [0.25, 1.0, 6.0];
    vols.push(("anisotropic", aniso));
    let mut f32v: Vec<f32> = (0..4096).map(|i| (i % 97) as f32 / 96.0).collect();
    f32v[5] = f32::NAN;
    f32v[77] = f32::INFINITY;
    f32v[999] = f32::NEG_INFINITY;
    vols.push((
        "f32 NaN/Inf",
        Volume::new([16, 16, 16], Voxels::F32(f32v)).unwrap(),
    ));
    for (name, vol) in &vols {
        for method in [Method::Ics, Method::PiScs, Method::RaycastPhong] {
            let mut s = scene(method, "tissue", 16);
            s.slice_distance = 0.5;
            let fc = render(&mut c, vol, &s);
            assert_valid(&fc, &format!("cpu {name} {method}"));
            if name.starts_with("f32") {
                assert_eq!(fc.stats.non_finite_voxels, 3, "NaN/Inf are counted");
            }
            if let Some(g) = &mut g {
                let fg = render(g, vol, &s);
                assert_valid(&fg, &format!("gpu {name} {method}"));
                let d = compare(16, 16, &fg.rgba, &fc.rgba).unwrap();
                assert!(
                    d.mean_abs <= 0.5 / 255.0 && d.max_abs <= 4.0 / 255.0,
                    "{name} {method}: {d:?}"
                );
            }
        }
    }
}

#[test]
fn viewports_from_1x1_to_the_device_maximum_and_over_it() {
    let vol = sphere_plane(16);
    let mut c = cpu();
    let mut s = scene(Method::Ics, "sharp", 1);
    assert_valid(&render(&mut c, &vol, &s), "cpu 1x1");
    if let Some(mut g) = gpu() {
        assert_valid(&render(&mut g, &vol, &s), "gpu 1x1");
        let max = g.max_viewport();
        s.viewport = Viewport {
            width: max,
            height: 1,
        };
        let f = render(&mut g, &vol, &s);
        assert_eq!(f.rgba.len(), max as usize * 4);
        assert_valid(&f, "gpu max x 1");
        s.viewport = Viewport {
            width: max + 1,
            height: 1,
        };
        match g.render(&vol, &s) {
            Err(RenderError::DeviceLimit { .. }) | Err(RenderError::InvalidScene { .. }) => {}
            other => panic!("viewport over the maximum must be a clear error, got {other:?}"),
        }
        let msg = g.render(&vol, &s).unwrap_err().to_string();
        assert!(
            msg.contains("viewport") && msg.contains(&max.to_string()),
            "{msg}"
        );
    }
    s.viewport = Viewport {
        width: renderer::scene::MAX_VIEWPORT + 1,
        height: 1,
    };
    let msg = c.render(&vol, &s).unwrap_err().to_string();
    assert!(msg.contains("viewport.width"), "{msg}");
}
