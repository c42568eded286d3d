//! What the slice planes cost beside the 3D frame they go with, side by side in one run.
//!
//! For each heart volume size: the three planes through the centre (fast path, and the direct
//! f64 evaluation the tests hold it to), window/level, the outlines in the 3D view, one pick,
//! and a CPU-path 3D frame of the same volume (the built-in heart scene, SCS d = 6, n = 1 — what
//! the controller holds on a slow machine — at 256²) for the ratio. Times are medians.
//!
//! `cargo bench -p renderer --bench mpr -- [--sizes 64,128,256] [--reps N]`

mod common;

use common::{flag, flag_list, load_average, time};
use renderer::mpr::{self, PlaneAxes, Planes, WindowLevel};
use renderer::view::View;
use renderer::{BackendKind, Method, Renderer, Scene};

fn main() {
    let sizes = flag_list("--sizes", &[64, 128, 256]);
    let reps: usize = flag("--reps").and_then(|s| s.parse().ok()).unwrap_or(9);
    println!(
        "load average at start: {}; {} threads; medians of {reps}",
        load_average(),
        rayon::current_num_threads()
    );
    println!(
        "\n| volume | plane pixels | planes (fast) | planes (direct f64) | window/level | outlines | pick | 3D frame (CPU, SCS d=6 n=1, 256²) | planes / 3D |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|---:|");
    let mut renderer = Renderer::new(BackendKind::Cpu).expect("the CPU path");
    for n in sizes {
        let spec = simulator::PhantomSpec::new(simulator::PhantomKind::Heart, [n; 3]);
        let volume = simulator::Generator::new(&spec, 7).generate(0.1);
        let centre = volume.dims.map(|d| 0.5 * (f64::from(d) - 1.0));
        let planes = Planes::new(&volume, centre.into(), PlaneAxes::Volume).expect("planes");
        let pixels: usize = planes.planes.iter().map(|p| p.pixels()).sum();
        let mut out = Vec::new();
        let fast = time(reps, || {
            for p in &planes.planes {
                mpr::resample(&volume, p, &mut out);
            }
        });
        let direct = time(reps.min(3), || {
            planes
                .planes
                .iter()
                .map(|p| mpr::resample_direct(&volume, p).len())
                .sum::<usize>()
        });
        mpr::resample(&volume, &planes.planes[0], &mut out);
        let mut grey = Vec::new();
        let wl = time(reps, || WindowLevel::default().apply(&out, &mut grey));
        let mut scene = Scene::builtin("heart").expect("heart scene");
        scene.method = Method::Scs;
        scene.slice_distance = 6.0;
        scene.subsamples = 1;
        let view = View::new(volume.dims, volume.spacing, &scene);
        let outlines = time(reps, || {
            (0..3)
                .map(|k| mpr::outline(&view, &scene, &planes, k).len())
                .sum::<usize>()
        });
        let pick = time(reps.min(5), || mpr::pick(&volume, &scene, 128.0, 128.0));
        let frame = time(reps.min(5), || {
            renderer.render(&volume, &scene).map(|f| f.width)
        });
        let all = fast + wl * 3.0 + outlines;
        println!(
            "| {n}³ | {pixels} | {:.2} ms | {:.1} ms | {:.3} ms | {:.3} ms | {:.1} ms | {:.1} ms | {:.1} % |",
            fast * 1e3,
            direct * 1e3,
            wl * 1e3 * 3.0,
            outlines * 1e3,
            pick * 1e3,
            frame * 1e3,
            100.0 * all / frame
        );
    }
}
