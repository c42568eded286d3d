//! Frame-time benchmark: per method, frame time at 256² and 512² for 128³ and 256³ volumes
//! (the simulator's heart phantom), slices per frame, ns per pixel-slice, upload time
//! separately, GPU and CPU side by side; then what "model only what a scene requires" saves.
//!
//! `cargo bench -p renderer --bench render -- [--quick] [--sizes 128,256] [--viewports 256,512]
//!  [--methods ics,scs] [--backends gpu,cpu] [--frames N] [--d 1.0] [--no-savings]`
//! `--quick` = 128³, 256², one timed frame, both backends, all methods.

use protocol::Volume;
use renderer::{BackendKind, Method, Renderer, Scene, Viewport};
use std::time::Instant;

struct Args {
    sizes: Vec<u32>,
    viewports: Vec<u32>,
    methods: Vec<Method>,
    backends: Vec<BackendKind>,
    frames: u32,
    d: f32,
    savings: bool,
}

fn parse() -> Args {
    let mut a = Args {
        sizes: vec![128, 256],
        viewports: vec![256, 512],
        methods: Method::ALL.to_vec(),
        backends: vec![BackendKind::Gpu, BackendKind::Cpu],
        frames: 3,
        d: 1.0,
        savings: true,
    };
    let argv: Vec<String> = std::env::args().skip(1).collect();
    let list = |s: &str| -> Vec<String> { s.split(',').map(|x| x.trim().to_string()).collect() };
    let mut i = 0;
    while i < argv.len() {
        let val = argv.get(i + 1).cloned().unwrap_or_default();
        match argv[i].as_str() {
            "--quick" => {
                a.sizes = vec![128];
                a.viewports = vec![256];
                a.frames = 1;
                i += 1;
                continue;
            }
            "--no-savings" => {
                a.savings = false;
                i += 1;
                continue;
            }
            "--sizes" => a.sizes = list(&val).iter().filter_map(|v| v.parse().ok()).collect(),
            "--viewports" => {
                a.viewports = list(&val).iter().filter_map(|v| v.parse().ok()).collect()
            }
            "--methods" => a.methods = list(&val).iter().filter_map(|v| v.parse().ok()).collect(),
            "--backends" => a.backends = list(&val).iter().filter_map(|v| v.parse().ok()).collect(),
            "--frames" => a.frames = val.parse().unwrap_or(1).max(1),
            "--d" => a.d = val.parse().unwrap_or(1.0),
            // cargo bench passes --bench; ignore unknown flags.
            _ => {
                i += 1;
                continue;
            }
        }
        i += 2;
    }
    a
}

fn phantom(n: u32) -> Volume {
    let spec = simulator::phantom::PhantomSpec::new(simulator::phantom::PhantomKind::Heart, [n; 3]);
    simulator::phantom::generate(&spec, 0.1, 7)
}

/// Median render time, upload time, slices of `frames` timed frames after one warm-up.
fn time(r: &mut Renderer, vol: &Volume, s: &Scene, frames: u32) -> (f64, f64, u32, f64) {
    let warm = r.render(vol, s).expect("render");
    let pi_build = warm.stats.preintegration_build_s;
    let mut t = Vec::new();
    let mut up = Vec::new();
    let mut slices = 0;
    for _ in 0..frames {
        let t0 = Instant::now();
        let f = r.render(vol, s).expect("render");
        let total = t0.elapsed().as_secs_f64();
        t.push(total - f.stats.upload_s);
        up.push(f.stats.upload_s);
        slices = f.stats.slices;
    }
    t.sort_by(f64::total_cmp);
    up.sort_by(f64::total_cmp);
    (t[t.len() / 2], up[up.len() / 2], slices, pi_build)
}

fn main() {
    let a = parse();
    let mut renderers: Vec<(BackendKind, Renderer)> = Vec::new();
    for &k in &a.backends {
        match Renderer::new(k) {
            Ok(r) => {
                println!("backend {k:?}: {}", r.backend_description());
                renderers.push((k, r));
            }
            Err(e) => println!("backend {k:?}: unavailable ({e})"),
        }
    }
    println!(
        "\n| volume | viewport | method | slices | {} |",
        renderers
            .iter()
            .map(|(k, _)| format!("{k:?} ms | {k:?} ns/px·slice | {k:?} upload ms"))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    println!("|---|---|---|---|{}", "---|".repeat(3 * renderers.len()));
    for &n in &a.sizes {
        let vol = phantom(n);
        for &w in &a.viewports {
            for &m in &a.methods {
                let mut s = Scene::builtin("heart").expect("builtin");
                s.method = m;
                s.slice_distance = a.d;
                s.subsamples = 2;
                s.viewport = Viewport {
                    width: w,
                    height: w,
                };
                let mut cols = Vec::new();
                let mut sl = 0;
                for (_, r) in &mut renderers {
                    let (t, up, slices, _) = time(r, &vol, &s, a.frames);
                    sl = slices;
                    let ns = t * 1e9 / (f64::from(w) * f64::from(w) * f64::from(slices.max(1)));
                    cols.push(format!("{:.1} | {:.1} | {:.2}", t * 1e3, ns, up * 1e3));
                }
                println!("| {n}³ | {w}² | {m} | {sl} | {} |", cols.join(" | "));
            }
        }
    }
    if !a.savings {
        return;
    }
    // What "model only what a scene requires" saves (first size and viewport, ICS / PI-ICS).
    let n = a.sizes[0];
    let w = a.viewports[0];
    let vol = phantom(n);
    println!(
        "\n| saving ({n}³, {w}²) | variant | {} |",
        renderers
            .iter()
            .map(|(k, _)| format!("{k:?} ms"))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    println!("|---|---|{}", "---|".repeat(renderers.len()));
    let base = {
        let mut s = Scene::builtin("heart").expect("builtin");
        s.method = Method::Ics;
        s.slice_distance = a.d;
        s.viewport = Viewport {
            width: w,
            height: w,
        };
        s
    };
    let variants: Vec<(&str, &str, Scene)> = vec![
        ("empty-space skipping", "on", base.clone()),
        (
            "empty-space skipping",
            "off",
            Scene {
                empty_space_skipping: false,
                ..base.clone()
            },
        ),
        ("light propagation", "light", base.clone()),
        (
            "light propagation",
            "no light (ambient only)",
            Scene {
                light: None,
                ..base.clone()
            },
        ),
    ];
    for (what, variant, s) in variants {
        let cols: Vec<String> = renderers
            .iter_mut()
            .map(|(_, r)| {
                let (t, _, slices, _) = time(r, &vol, &s, a.frames);
                format!("{:.1} ({slices} slices)", t * 1e3)
            })
            .collect();
        println!("| {what} | {variant} | {} |", cols.join(" | "));
    }
    // Pre-integration table rebuild (only for PI methods, only when TF or Δ change).
    let tf = renderer::tf_table::TfTable::new(&base.transfer_function);
    let t0 = Instant::now();
    let reps = 5;
    for i in 0..reps {
        let _ =
            renderer::preintegration::PreintegrationTable::build(&tf, 0, 1.0 + f64::from(i) * 0.01);
    }
    println!(
        "\npre-integration table rebuild (256², f64): {:.1} ms (mean of {reps})",
        t0.elapsed().as_secs_f64() * 1e3 / f64::from(reps)
    );
}
