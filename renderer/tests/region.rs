//! A frame rendered in pieces (`Renderer::render_region`) equals the frame rendered whole: the
//! server renders its audit reference this way, between live frames. Metric: 8-bit sRGB display
//! values, every pixel of every piece against the whole frame.

mod common;

use common::{assert_valid, cpu, gpu, reference, sphere_plane};
use protocol::Volume;
use renderer::{Frame, Method, Region, Renderer, Scene};

/// Renders `scene` in horizontal bands of `rows` rows (and the last, shorter one) and pastes
/// them into one frame.
fn in_bands(r: &mut Renderer, vol: &Volume, scene: &Scene, rows: u32) -> Frame {
    let (w, h) = (scene.viewport.width, scene.viewport.height);
    let mut rgba = vec![0.0f32; (w * h * 4) as usize];
    let mut y = 0;
    while y < h {
        let n = rows.min(h - y);
        let f = r
            .render_region(vol, scene, Some(Region::rows(w, y, n)))
            .unwrap();
        assert_eq!((f.width, f.height), (w, n));
        let at = (y * w * 4) as usize;
        rgba[at..at + f.rgba.len()].copy_from_slice(&f.rgba);
        y += n;
    }
    Frame {
        width: w,
        height: h,
        rgba,
        stats: Default::default(),
    }
}

/// The sharp scene with a grazing light from the side (the largest shear of the light grid,
/// where a band's margin matters most) and from behind; two lights through chromatic tissue.
fn scenes(method: Method) -> Vec<(String, Scene)> {
    let mut out = Vec::new();
    for (name, dir) in [
        ("side", [0.95f32, 0.2, 0.25]),
        ("above", [0.1, 0.9, 0.4]),
        ("behind", [-0.5, 0.5, -0.7]),
    ] {
        out.push((
            format!("{method}-{name}"),
            common::sharp_lit(method, 48, 40, dir),
        ));
    }
    // Zoomed in until a light cell spans two pixels (a pixel of 69.3/(40·4) = 0.43 voxel): a
    // band starting on an odd row still reads the whole frame's cells.
    let mut s = common::sharp_lit(method, 48, 40, [0.95, 0.2, 0.25]);
    s.camera.zoom = 4.0;
    out.push((format!("{method}-side-light-cells-of-two"), s));
    // Two lights from opposite sides through chromatic tissue: each light's grid and the RGB
    // buffer follow the band.
    let mut s = common::scene(method, "sharp", 48);
    s.viewport.height = 40;
    s.slice_distance = 0.5;
    s.subsamples = 1;
    common::two_lights_chromatic(&mut s);
    out.push((format!("{method}-two-lights-chromatic"), s));
    out
}

fn assert_bands_equal_whole(r: &mut Renderer, vol: &Volume, name: &str, scene: &Scene) {
    let whole = r.render(vol, scene).unwrap();
    assert_valid(&whole, name);
    for rows in [1, 7, 16] {
        let pieces = in_bands(r, vol, scene, rows);
        let d = renderer::metrics::compare(whole.width, whole.height, &pieces.rgba, &whole.rgba)
            .unwrap();
        eprintln!(
            "{name} ({}) bands of {rows}: mean {:.4}/255 max {:.2}/255 covered {:.2}",
            r.kind(),
            d.mean_abs * 255.0,
            d.max_abs * 255.0,
            d.covered_fraction
        );
        assert!(d.covered_fraction > 0.1, "{name}: scene too empty");
        assert!(
            d.mean_abs <= 0.05 / 255.0 && d.max_abs <= 1.0 / 255.0,
            "{name} ({}) in bands of {rows}: mean {}/255 max {}/255",
            r.kind(),
            d.mean_abs * 255.0,
            d.max_abs * 255.0
        );
    }
}

#[test]
fn bands_equal_the_whole_frame_on_the_cpu_path_and_the_reference() {
    let vol = sphere_plane(40);
    for method in [
        Method::Ics,
        Method::Scs,
        Method::PiIcs,
        Method::RaycastPhong,
    ] {
        for (name, scene) in scenes(method) {
            assert_bands_equal_whole(&mut cpu(), &vol, &name, &scene);
        }
    }
    let (name, scene) = &scenes(Method::Ics)[0];
    assert_bands_equal_whole(&mut reference(), &vol, name, scene);
}

#[test]
fn bands_equal_the_whole_frame_on_the_gpu() {
    let Some(mut g) = gpu() else { return };
    let vol = sphere_plane(40);
    for method in [Method::Ics, Method::PiScs] {
        let (name, scene) = &scenes(method)[0];
        assert_bands_equal_whole(&mut g, &vol, name, scene);
    }
}

#[test]
fn a_region_off_the_viewport_or_of_a_perspective_frame_is_refused() {
    let vol = sphere_plane(16);
    let scene = common::scene(Method::Ics, "sharp", 32);
    let mut r = cpu();
    for bad in [
        Region::rows(32, 30, 3),
        Region::rows(32, 0, 0),
        Region {
            x: 1,
            y: 0,
            width: 32,
            height: 4,
        },
        Region {
            x: u32::MAX,
            y: 0,
            width: 2,
            height: 2,
        },
    ] {
        let e = r.render_region(&vol, &scene, Some(bad)).unwrap_err();
        assert!(e.to_string().contains("region"), "{bad:?}: {e}");
    }
    // Columns work as rows do.
    let whole = r.render(&vol, &scene).unwrap();
    let part = r
        .render_region(
            &vol,
            &scene,
            Some(Region {
                x: 5,
                y: 3,
                width: 9,
                height: 11,
            }),
        )
        .unwrap();
    for y in 0..11usize {
        for x in 0..9usize {
            for c in 0..4 {
                let a = part.rgba[(y * 9 + x) * 4 + c];
                let b = whole.rgba[((y + 3) * 32 + x + 5) * 4 + c];
                assert!((a - b).abs() < 2e-3, "({x}, {y}) channel {c}: {a} vs {b}");
            }
        }
    }
    let mut p = scene.clone();
    p.camera.projection = renderer::Projection::Perspective;
    let e = r
        .render_region(&vol, &p, Some(Region::rows(32, 0, 8)))
        .unwrap_err();
    assert!(e.to_string().contains("orthographic"), "{e}");
    // The whole viewport as a region is the frame itself, perspective or not.
    let f = r
        .render_region(&vol, &p, Some(Region::whole(32, 32)))
        .unwrap();
    assert_eq!(f.rgba, r.render(&vol, &p).unwrap().rgba);
}
