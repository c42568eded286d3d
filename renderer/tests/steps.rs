//! A frame rendered a few steps at a time (`Renderer::begin_steps` / `render_steps`) equals the
//! frame rendered whole, bit for bit, whatever the pieces and whatever the renderer renders
//! between them: the server renders its audit references this way, between live frames.

mod common;

use common::{cpu, reference, sphere_plane};
use protocol::Volume;
use renderer::{Method, Projection, Renderer, Scene};

/// Renders `scene` in pieces of `sizes` steps (cycled), rendering `between` whole after each.
fn in_steps(
    r: &mut Renderer,
    vol: &Volume,
    scene: &Scene,
    sizes: &[u32],
    between: &Scene,
) -> (renderer::Frame, u32) {
    let mut job = r.begin_steps(vol, scene).unwrap();
    let total = job.steps();
    assert!(total >= 1);
    let mut pieces = 0;
    for &n in sizes.iter().cycle() {
        let before = job.steps_done();
        let out = r.render_steps(&mut job, vol, n).unwrap();
        pieces += 1;
        assert_eq!(job.steps_done(), (before + n).min(total));
        if let Some(f) = out {
            assert!(job.is_done());
            return (f, pieces);
        }
        r.render(vol, between).unwrap();
    }
    unreachable!()
}

fn scenes(method: Method) -> Vec<(String, Scene)> {
    let mut out = Vec::new();
    for (name, dir) in [
        ("side", [0.95f32, 0.2, 0.25]),
        ("behind", [-0.5, 0.5, -0.7]),
    ] {
        out.push((
            format!("{method}-{name}"),
            common::sharp_lit(method, 40, 40, dir),
        ));
    }
    // Lights on both sides (two passes) through chromatic tissue, in perspective.
    let mut s = common::scene(method, "sharp", 40);
    s.slice_distance = 0.5;
    s.camera.projection = Projection::Perspective;
    common::two_lights_chromatic(&mut s);
    out.push((format!("{method}-two-sides-chromatic-perspective"), s));
    // No light: the eye slabs alone.
    let mut s = common::scene(method, "sharp", 40);
    s.lights.clear();
    out.push((format!("{method}-unlit"), s));
    out
}

#[test]
fn steps_equal_the_whole_frame_on_the_cpu_path() {
    let vol = sphere_plane(32);
    for method in Method::ALL {
        for (name, scene) in scenes(method) {
            let mut r = cpu();
            let whole = r.render(&vol, &scene).unwrap();
            // Another frame between the pieces: other settings, another TF.
            let mut other = scene.clone();
            other.slice_distance = 2.0;
            other.transfer_function = renderer::TransferFunction::preset("soft").unwrap();
            for sizes in [&[1u32][..], &[3, 1, 7], &[u32::MAX]] {
                let (f, pieces) = in_steps(&mut r, &vol, &scene, sizes, &other);
                assert_eq!((f.width, f.height), (whole.width, whole.height));
                assert!(
                    f.rgba == whole.rgba,
                    "{name} in pieces of {sizes:?} differs from the whole frame"
                );
                assert_eq!(f.stats.slices, whole.stats.slices, "{name}");
                if sizes == [1] && method.is_slice_based() {
                    assert!(pieces > 10, "{name}: {pieces} pieces");
                }
            }
        }
    }
}

#[test]
fn the_reference_renders_a_stepped_frame_in_one_step() {
    let vol = sphere_plane(16);
    let scene = common::scene(Method::Ics, "sharp", 24);
    let mut r = reference();
    let whole = r.render(&vol, &scene).unwrap();
    let mut job = r.begin_steps(&vol, &scene).unwrap();
    assert_eq!(job.steps(), 1);
    let f = r
        .render_steps(&mut job, &vol, 1)
        .unwrap()
        .expect("one step is the frame");
    assert!(f.rgba == whole.rgba);
}

#[test]
fn a_stepped_frame_refuses_another_volume_and_more_steps_after_its_last() {
    let vol = sphere_plane(16);
    let scene = common::scene(Method::Ics, "sharp", 24);
    let mut r = cpu();
    let mut job = r.begin_steps(&vol, &scene).unwrap();
    let e = r.render_steps(&mut job, &sphere_plane(12), 1).unwrap_err();
    assert!(e.to_string().contains("volume"), "{e}");
    while r.render_steps(&mut job, &vol, 5).unwrap().is_none() {}
    let e = r.render_steps(&mut job, &vol, 1).unwrap_err();
    assert!(e.to_string().contains("finished"), "{e}");
}

#[test]
fn an_f32_volume_in_steps_equals_it_whole_and_counts_its_non_finite_voxels() {
    let u8_vol = sphere_plane(24);
    let protocol::Voxels::U8(v) = &u8_vol.voxels else {
        unreachable!("sphere_plane is u8")
    };
    let mut data: Vec<f32> = v.iter().map(|&x| f32::from(x) / 255.0).collect();
    for (i, x) in data.iter_mut().enumerate().filter(|(i, _)| i % 997 == 0) {
        *x = if i % 2 == 0 { f32::NAN } else { f32::INFINITY };
    }
    let vol = Volume::new(u8_vol.dims, protocol::Voxels::F32(data)).unwrap();
    let scene = common::sharp_lit(Method::Ics, 32, 32, [0.95, 0.2, 0.25]);
    let mut r = cpu();
    let whole = r.render(&vol, &scene).unwrap();
    assert!(whole.stats.non_finite_voxels > 0);
    let (f, pieces) = in_steps(&mut r, &vol, &scene, &[2], &scene);
    assert!(pieces > 5);
    assert!(f.rgba == whole.rgba);
    assert_eq!(f.stats.non_finite_voxels, whole.stats.non_finite_voxels);
}
