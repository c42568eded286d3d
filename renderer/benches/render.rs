//! Frame-time benchmark of the renderer's backends, side by side in one run.
//!
//! For each volume size, viewport and method: frame time, ns per viewport pixel × slice, the
//! CPU path's stage shares (gather, attenuate, eye composite), slices stepped and skipped, and
//! the same frame on the f64 reference and on the GPU path (lavapipe here) with the ratio to the
//! CPU path. Then: what a sub-sample costs against a slice step, the live target (128³ heart at
//! 256²), the peer rows (VTK's shadowed GPU ray caster and its CPU fixed-point ray caster, when
//! `vtk` is installed for python3: `benches/vtk_peer.py`), what each part of the pipeline a scene
//! needs costs (skipping, light propagation, scalar vs RGB light buffers, each extra light, a
//! second pass for a light from behind, early termination), what light cells of several pixels
//! save and change at 512², and the pre-integration rebuild.
//!
//! `cargo bench -p renderer --bench render -- [--quick] [--sizes 128,256] [--viewports 256,512]
//!  [--methods ics,scs] [--backends cpu,reference,gpu] [--slow 128x256] [--frames N] [--d 1.0]
//!  [--no-extras] [--isa scalar|avx2|avx512]`
//!
//! The reference and lavapipe take seconds per frame, so they run only on the `--slow`
//! configurations (default `128x256`; `all` for every one); a hardware GPU runs everywhere.
//! `--quick`: 128³ at 256² only.

mod common;

use common::{load_average, median};
use protocol::Volume;
use renderer::{BackendKind, FrameStats, Method, Renderer, Scene, Viewport};
use std::path::Path;
use std::process::Command;
use std::time::Instant;

struct Args {
    sizes: Vec<u32>,
    viewports: Vec<u32>,
    methods: Vec<Method>,
    backends: Vec<BackendKind>,
    /// (volume edge, viewport edge) pairs where the slow backends run; empty = all.
    slow: Option<Vec<(u32, u32)>>,
    frames: u32,
    d: f32,
    extras: bool,
    /// The CPU path's kernels (default: what the CPU picks).
    isa: Option<renderer::cpu::Isa>,
}

fn parse() -> Args {
    let mut a = Args {
        sizes: vec![128, 256],
        viewports: vec![256, 512],
        methods: Method::ALL.to_vec(),
        backends: vec![BackendKind::Cpu, BackendKind::Reference, BackendKind::Gpu],
        slow: Some(vec![(128, 256)]),
        frames: 5,
        d: 1.0,
        extras: true,
        isa: None,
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
                a.frames = 3;
                i += 1;
                continue;
            }
            "--no-extras" => {
                a.extras = false;
                i += 1;
                continue;
            }
            "--sizes" => a.sizes = list(&val).iter().filter_map(|v| v.parse().ok()).collect(),
            "--viewports" => {
                a.viewports = list(&val).iter().filter_map(|v| v.parse().ok()).collect()
            }
            "--methods" => a.methods = list(&val).iter().filter_map(|v| v.parse().ok()).collect(),
            "--backends" => a.backends = list(&val).iter().filter_map(|v| v.parse().ok()).collect(),
            "--slow" => {
                a.slow = (val != "all").then(|| {
                    list(&val)
                        .iter()
                        .filter_map(|c| {
                            let (v, w) = c.split_once('x')?;
                            Some((v.parse().ok()?, w.parse().ok()?))
                        })
                        .collect()
                })
            }
            "--frames" => a.frames = val.parse().unwrap_or(1).max(1),
            "--d" => a.d = val.parse().unwrap_or(1.0),
            "--isa" => a.isa = renderer::cpu::Isa::parse(&val),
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

fn heart(method: Method, d: f32, w: u32) -> Scene {
    let mut s = Scene::builtin("heart").expect("builtin");
    s.method = method;
    s.slice_distance = d;
    s.subsamples = 2;
    s.viewport = Viewport {
        width: w,
        height: w,
    };
    s
}

/// One measurement: median frame time (render, without the volume upload), median upload,
/// and the stats of the last frame.
struct Timing {
    render_s: f64,
    upload_s: f64,
    stats: FrameStats,
}

/// Median of `frames` timed frames after one warm-up (the warm-up builds tables and buffers).
fn time(r: &mut Renderer, vol: &Volume, s: &Scene, frames: u32) -> Timing {
    r.render(vol, s).expect("render");
    let mut t = Vec::new();
    let mut up = Vec::new();
    let mut stats = FrameStats::default();
    for _ in 0..frames {
        let t0 = Instant::now();
        let f = r.render(vol, s).expect("render");
        let total = t0.elapsed().as_secs_f64();
        t.push(total - f.stats.upload_s);
        up.push(f.stats.upload_s);
        stats = f.stats;
    }
    Timing {
        render_s: median(t),
        upload_s: median(up),
        stats,
    }
}

fn ns_per_pixel_slice(t: f64, w: u32, slices: u32) -> f64 {
    t * 1e9 / (f64::from(w) * f64::from(w) * f64::from(slices.max(1)))
}

fn main() {
    let a = parse();
    println!("load average at start: {}", load_average());
    let mut renderers: Vec<(BackendKind, Renderer)> = Vec::new();
    for &k in &a.backends {
        match Renderer::new(k) {
            Ok(mut r) => {
                println!("backend {k}: {}", r.backend_description());
                r.set_stage_timing(k == BackendKind::Cpu);
                if let Some(isa) = a.isa {
                    r.set_cpu_isa(isa);
                }
                renderers.push((k, r));
            }
            Err(e) => println!("backend {k}: unavailable ({e})"),
        }
    }
    let other_kinds: Vec<BackendKind> = renderers
        .iter()
        .map(|(k, _)| *k)
        .filter(|k| *k != BackendKind::Cpu)
        .collect();
    println!(
        "\nheart phantom, built-in heart scene (long-axis cut), d = {}, SCS/PI-SCS n = 2; times are \
         medians of {} frames; stage shares are CPU-seconds of the CPU path's stages\n",
        a.d, a.frames
    );
    println!(
        "| volume | viewport | method | slices (skipped) | cpu ms | cpu ns/px·slice | gather | attenuate | eye | {} |",
        other_kinds
            .iter()
            .map(|k| format!("{k} ms | {k} ÷ cpu"))
            .collect::<Vec<_>>()
            .join(" | ")
    );
    println!(
        "|---|---|---|---|---|---|---|---|---|{}",
        "---|".repeat(2 * other_kinds.len())
    );
    for &n in &a.sizes {
        let vol = phantom(n);
        for &w in &a.viewports {
            let slow = a.slow.as_ref().is_none_or(|l| l.contains(&(n, w)));
            for &m in &a.methods {
                let s = heart(m, a.d, w);
                let mut cpu: Option<Timing> = None;
                let mut others: Vec<Option<Timing>> = Vec::new();
                for (k, r) in &mut renderers {
                    if *k == BackendKind::Cpu {
                        cpu = Some(time(r, &vol, &s, a.frames));
                        continue;
                    }
                    let is_slow = *k == BackendKind::Reference || r.is_software_gpu();
                    others.push(
                        (!is_slow || slow)
                            .then(|| time(r, &vol, &s, if is_slow { 1 } else { a.frames })),
                    );
                }
                let cols: Vec<String> = others
                    .iter()
                    .map(|t| match (t, &cpu) {
                        (Some(t), Some(c)) => {
                            let ratio = t.render_s / c.render_s;
                            let ratio = if ratio >= 10.0 {
                                format!("{ratio:.0}×")
                            } else {
                                format!("{ratio:.2}×")
                            };
                            format!("{:.1} | {ratio}", t.render_s * 1e3)
                        }
                        (Some(t), None) => format!("{:.1} | —", t.render_s * 1e3),
                        (None, _) => "— | —".to_string(),
                    })
                    .collect();
                let Some(c) = cpu else { continue };
                let st = c.stats.stage_s;
                let tot = st.total().max(1e-12);
                let share = |x: f64| format!("{:.0} %", 100.0 * x / tot);
                let (g, at, e) = if m.is_slice_based() {
                    (share(st.gather), share(st.attenuate), share(st.eye))
                } else {
                    ("—".into(), "—".into(), "ray cast".into())
                };
                println!(
                    "| {n}³ | {w}² | {m} | {} ({}) | {:.1} | {:.2} | {g} | {at} | {e} | {} |",
                    c.stats.slices,
                    c.stats.slices_skipped,
                    c.render_s * 1e3,
                    ns_per_pixel_slice(c.render_s, w, c.stats.slices),
                    cols.join(" | ")
                );
                let _ = c.upload_s;
            }
        }
    }
    if !a.extras {
        return;
    }
    let Some((_, cpu)) = renderers.iter_mut().find(|(k, _)| *k == BackendKind::Cpu) else {
        return;
    };
    let n = a.sizes[0];
    let vol = phantom(n);
    subsample_cost(cpu, &vol, n, a.frames);
    live_target(cpu, a.frames);
    kernels(cpu, a.frames);
    peers(cpu, a.frames);
    savings(cpu, &vol, n, a.viewports[0], a.d, a.frames);
    light_cells(cpu, &vol, n, a.frames);
    let tf = renderer::tf_table::TfTable::new(&heart(Method::Ics, 1.0, 8).transfer_function);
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

/// What a tissue sub-sample costs against a slice step (the paper's argument for SCS): SCS at
/// slice distance `d` with `n` sub-samples against ICS at `d/(n + 1)`, which takes the same eye
/// samples but also `n + 1` times the light steps.
fn subsample_cost(r: &mut Renderer, vol: &Volume, n: u32, frames: u32) {
    let w = 512;
    println!("\nsub-sample vs slice step ({n}³, {w}², d = 1, CPU path)\n");
    println!("| setting | slices | ms | gather | attenuate | eye |");
    println!("|---|---|---|---|---|---|");
    let row = |label: String, t: &Timing| {
        let st = t.stats.stage_s;
        println!(
            "| {label} | {} | {:.1} | {:.1} | {:.1} | {:.1} |",
            t.stats.slices,
            t.render_s * 1e3,
            st.gather * 1e3,
            st.attenuate * 1e3,
            st.eye * 1e3
        );
    };
    let ics = time(r, vol, &heart(Method::Ics, 1.0, w), frames);
    row("ICS d = 1".into(), &ics);
    let mut per_sub = Vec::new();
    for sub in [1u32, 3] {
        let mut s = heart(Method::Scs, 1.0, w);
        s.subsamples = sub;
        let scs = time(r, vol, &s, frames);
        row(format!("SCS d = 1, n = {sub}"), &scs);
        let fine = time(
            r,
            vol,
            &heart(Method::Ics, 1.0 / (sub + 1) as f32, w),
            frames,
        );
        row(format!("ICS d = 1/{}", sub + 1), &fine);
        // Per extra eye-and-light sample: SCS adds n sub-samples per slab, fine ICS adds n
        // slice steps per slab (each with its gather, attenuation and eye sample).
        let sub_cost = (scs.render_s - ics.render_s) / f64::from(sub);
        let step_cost = (fine.render_s - ics.render_s) / f64::from(sub);
        per_sub.push(sub_cost / step_cost);
    }
    println!(
        "\na sub-sample costs {} of a slice step (n = 1, n = 3)",
        per_sub
            .iter()
            .map(|f| format!("{:.0} %", f * 100.0))
            .collect::<Vec<_>>()
            .join(", ")
    );
}

/// What light cells of several pixels save and change where a pixel is under half a voxel:
/// the default frame against the same frame with a light cell per pixel (`pixel_light_cells`),
/// and both against a converged frame (d = 1/16, a cell per pixel), on 8-bit sRGB values.
fn light_cells(r: &mut Renderer, vol: &Volume, n: u32, frames: u32) {
    let w = 512;
    println!(
        "\nlight cells ({n}³ heart, {w}², CPU path; image differences on 8-bit sRGB, mean over the covered pixels / max)\n"
    );
    println!("| setting | pipeline | light cells | ms | vs a cell per pixel | vs converged |");
    println!("|---|---|---|---|---|---|");
    let mut converged = heart(Method::Ics, 1.0 / 16.0, w);
    converged.pixel_light_cells = true;
    let truth = r.render(vol, &converged).expect("render");
    let diff = |a: &renderer::Frame, b: &renderer::Frame| {
        let d = renderer::metrics::compare(a.width, a.height, &a.rgba, &b.rgba).expect("compare");
        format!(
            "{:.2} / {:.0}",
            d.mean_abs_covered * 255.0,
            d.max_abs * 255.0
        )
    };
    for (m, d) in [(Method::Ics, 0.5), (Method::Ics, 1.0), (Method::Scs, 1.0)] {
        let mut per_pixel = heart(m, d, w);
        per_pixel.pixel_light_cells = true;
        let fine = r.render(vol, &per_pixel).expect("render");
        let cells = heart(m, d, w);
        for (label, s) in [("default", &cells), ("a cell per pixel", &per_pixel)] {
            let t = time(r, vol, s, frames);
            let f = r.render(vol, s).expect("render");
            println!(
                "| {m} d = {d}, {label} | {} | {} | {:.1} | {} | {} |",
                t.stats.pipeline,
                t.stats.light_cells,
                t.render_s * 1e3,
                diff(&f, &fine),
                diff(&f, &truth)
            );
        }
    }
}

/// The live target: the demo's 128³ heart at 256², ICS d = 1 and the controller's range.
fn live_target(r: &mut Renderer, frames: u32) {
    let vol = phantom(128);
    println!("\nlive: 128³ heart at 256² (CPU path)\n");
    println!("| setting | ms | frames/s |");
    println!("|---|---|---|");
    for (m, d) in [
        (Method::Ics, 1.0),
        (Method::Ics, 1.5),
        (Method::Ics, 0.5),
        (Method::Scs, 1.5),
    ] {
        let t = time(r, &vol, &heart(m, d, 256), frames);
        let label = if m == Method::Scs {
            format!("{m} d = {d}, n = 2")
        } else {
            format!("{m} d = {d}")
        };
        println!(
            "| {label} | {:.1} | {:.0} |",
            t.render_s * 1e3,
            1.0 / t.render_s
        );
    }
}

/// The CPU path's kernels side by side on the live target (128³ heart at 256², ICS d = 1):
/// the scalar kernels against AVX2 + FMA and AVX-512 (where the CPU has them); then back to
/// the ones [`renderer::cpu::Isa::detect`] picks.
fn kernels(r: &mut Renderer, frames: u32) {
    use renderer::cpu::Isa;
    let vol = phantom(128);
    let s = heart(Method::Ics, 1.0, 256);
    println!(
        "\nkernels: 128³ heart at 256², ICS d = 1 (CPU path; this CPU picks {})\n",
        Isa::detect().name()
    );
    println!("| kernels | ms | ÷ picked |");
    println!("|---|---|---|");
    let mut rows = Vec::new();
    for isa in [Isa::Scalar, Isa::Avx2, Isa::Avx512] {
        if !isa.supported() {
            continue;
        }
        r.set_cpu_isa(isa);
        rows.push((isa, time(r, &vol, &s, frames).render_s));
    }
    r.set_cpu_isa(Isa::detect());
    let picked = rows
        .iter()
        .find(|(i, _)| *i == Isa::detect())
        .map_or(f64::NAN, |r| r.1);
    for (isa, t) in rows {
        println!("| {} | {:.1} | {:.2}× |", isa.name(), t * 1e3, t / picked);
    }
}

/// The peer rows: the same 128³ volume, whole (no crop), 512², sample distance 0.5 voxel,
/// rendered by VTK when python3 has `vtk`; ours beside it.
fn peers(r: &mut Renderer, frames: u32) {
    let (n, w, d) = (128u32, 512u32, 0.5f32);
    let vol = phantom(n);
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/vtk_peer.py");
    let raw = std::env::temp_dir().join(format!("echo4d-peer-{}.raw", std::process::id()));
    let protocol::Voxels::U8(data) = &vol.voxels else {
        return;
    };
    if std::fs::write(&raw, data).is_err() {
        return;
    }
    let whole = |m: Method| {
        let mut s = heart(m, d, w);
        s.crop = renderer::CropBox::default();
        s
    };
    let ics = time(r, &vol, &whole(Method::Ics), frames);
    let ray = time(r, &vol, &whole(Method::Raycast), frames);
    println!("\npeer: {n}³ heart, whole volume, {w}², sample distance {d} voxel\n");
    println!("| renderer | ms | ours ÷ peer |");
    println!("|---|---|---|");
    println!(
        "| ours: ICS (shadows), CPU path | {:.1} | |",
        ics.render_s * 1e3
    );
    println!(
        "| ours: raycast (unshaded), CPU path | {:.1} | |",
        ray.render_s * 1e3
    );
    let out = Command::new("python3")
        .arg(&script)
        .args(["--raw", &raw.display().to_string()])
        .args(["--dims", &format!("{n},{n},{n}")])
        .args([
            "--size",
            &w.to_string(),
            "--sample-distance",
            &d.to_string(),
        ])
        .args(["--threads", &rayon::current_num_threads().to_string()])
        .output();
    let _ = std::fs::remove_file(&raw);
    let text = match out {
        Ok(o) if o.status.success() => String::from_utf8_lossy(&o.stdout).to_string(),
        Ok(o) => {
            println!(
                "| VTK | not run: {} | |",
                String::from_utf8_lossy(&o.stderr)
                    .lines()
                    .last()
                    .unwrap_or("failed")
            );
            return;
        }
        Err(e) => {
            println!("| VTK | not run: python3: {e} | |");
            return;
        }
    };
    // Lines "name<TAB>seconds" from the script.
    for line in text.lines() {
        let Some((name, secs)) = line.split_once('\t') else {
            continue;
        };
        let Ok(secs) = secs.trim().parse::<f64>() else {
            continue;
        };
        let ours = if name.contains("shadow") { &ics } else { &ray };
        println!(
            "| {name} | {:.1} | {:.2} |",
            secs * 1e3,
            ours.render_s / secs
        );
    }
}

/// What each part of the pipeline costs on the CPU path: the base frame (ICS, one white light,
/// scalar buffer) against the same frame with one scene property changed.
fn savings(r: &mut Renderer, vol: &Volume, n: u32, w: u32, d: f32, frames: u32) {
    println!(
        "
| pipeline part ({n}³, {w}², ICS d = {d}, CPU path) | variant | pipeline | ms | slices |"
    );
    println!("|---|---|---|---|---|");
    let base = heart(Method::Ics, d, w);
    let key = base.lights[0];
    let light = |direction: [f32; 3]| renderer::Light { direction, ..key };
    let front = [[0.6, -0.2, 0.77], [-0.1, -0.7, 0.7], [0.5, 0.6, 0.6]];
    let with = |edit: &dyn Fn(&mut Scene)| {
        let mut s = base.clone();
        edit(&mut s);
        s
    };
    let chromatic = |s: &mut Scene| {
        for p in &mut s.transfer_function.points {
            p.extinction = Some([0.35, 0.7, 1.0]);
        }
    };
    let variants: Vec<(&str, String, Scene)> = vec![
        ("empty-space skipping", "on".into(), base.clone()),
        (
            "empty-space skipping",
            "off".into(),
            with(&|s| s.empty_space_skipping = false),
        ),
        ("light propagation", "one light".into(), base.clone()),
        (
            "light propagation",
            "no light (ambient only)".into(),
            with(&|s| s.lights.clear()),
        ),
        (
            "light propagation",
            "a light of intensity 0 (left out)".into(),
            with(&|s| s.lights[0].intensity = 0.0),
        ),
        ("light buffer", "scalar (white light)".into(), base.clone()),
        (
            "light buffer",
            "scalar (coloured light)".into(),
            with(&|s| s.lights[0].color = [1.0, 0.8, 0.6]),
        ),
        (
            "light buffer",
            "RGB (asked for: the same image)".into(),
            with(&|s| s.rgb_light_buffer = true),
        ),
        (
            "light buffer",
            "RGB (chromatic extinction)".into(),
            with(&chromatic),
        ),
        (
            "lights",
            "2, viewer's side".into(),
            with(&|s| s.lights = vec![key, light(front[0])]),
        ),
        (
            "lights",
            "3, viewer's side".into(),
            with(&|s| s.lights = vec![key, light(front[0]), light(front[1])]),
        ),
        (
            "lights",
            "4, viewer's side".into(),
            with(&|s| s.lights = vec![key, light(front[0]), light(front[1]), light(front[2])]),
        ),
        (
            "lights",
            "2, one from behind (two passes)".into(),
            with(&|s| s.lights = vec![key, light([0.3, 0.4, -0.85])]),
        ),
        ("early termination", "on (ε = 1/512)".into(), base.clone()),
        (
            "early termination",
            "off".into(),
            with(&|s| s.early_termination = 0.0),
        ),
    ];
    for (what, variant, s) in variants {
        let t = time(r, vol, &s, frames);
        println!(
            "| {what} | {variant} | {} | {:.1} | {} |",
            t.stats.pipeline,
            t.render_s * 1e3,
            t.stats.slices
        );
    }
}
