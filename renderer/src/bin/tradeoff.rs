//! `tradeoff`: the speed–accuracy trade study. For each scene, method and grid point it
//! renders several viewpoints, times each frame and measures its error against the converged
//! reference of the same view and against the paper's reference; then it writes the CSVs, the
//! Markdown report with the analogues of the paper's Table 1 and Figures 5–6, PNG plots with the
//! Pareto fronts, image strips, the "model only what a scene requires" savings, what lights and
//! RGB light buffers cost, the stability table, and the frontier file the server's controller
//! loads.
//!
//! `cargo run --release -p renderer --bin tradeoff -- --help`

#[path = "tradeoff/analysis.rs"]
mod analysis;
#[path = "tradeoff/frontier.rs"]
mod frontier;
#[path = "tradeoff/grid.rs"]
mod grid;
#[path = "tradeoff/images.rs"]
mod images;
#[path = "tradeoff/light_costs.rs"]
mod light_costs;
#[path = "tradeoff/measure.rs"]
mod measure;
#[path = "tradeoff/plots.rs"]
mod plots;
#[path = "tradeoff/report.rs"]
mod report;
#[path = "tradeoff/run.rs"]
mod run;
#[path = "tradeoff/savings.rs"]
mod savings;
#[path = "tradeoff/scenes.rs"]
mod scenes;
#[path = "tradeoff/stability.rs"]
mod stability;

use analysis::{ERROR_LABEL, cheapest_under, error};
use anyhow::{Context, Result, bail};
use clap::Parser;
use grid::{GridPreset, GridSpec, Setting};
use indicatif::{ProgressBar, ProgressStyle};
use measure::{Measurement, csv, frame_header, frame_row, measurement_header, measurement_row};
use protocol::Volume;
use renderer::{BackendKind, Camera, Fidelity, Frame, Method, Renderer};
use report::{RefCheck, ReportInput, Strip};
use run::{
    RefKind, References, RunConfig, Views, cost_units, frame_error, frame_scene, render_timed,
};
use scenes::StudyScene;
use stability::StabilityRow;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Largest volume edge the study accepts (voxels): the CPU path at 256³ already takes seconds
/// per frame.
const MAX_VOLUME: u32 = 256;
/// Largest number of viewpoints per setting.
const MAX_VIEWS: u32 = 100;

/// `--backend`: a renderer backend, or `None` for `auto` ([`Renderer::new_auto`]'s choice).
type BackendOrAuto = Option<BackendKind>;

fn parse_backend(s: &str) -> Result<BackendOrAuto, protocol::UnknownName> {
    const CHOICES: [BackendOrAuto; 4] = [
        None,
        Some(BackendKind::Gpu),
        Some(BackendKind::Cpu),
        Some(BackendKind::Reference),
    ];
    protocol::parse_name(
        "backend",
        &CHOICES,
        |c| c.map_or("auto", BackendKind::name),
        s,
    )
}

#[derive(Debug, Parser)]
#[command(about = "Speed–accuracy trade study of the illumination methods")]
struct Args {
    /// Scene names (file stems in --scene-dir) or paths; default: every scene file there.
    #[arg(long, value_delimiter = ',')]
    scenes: Vec<String>,
    /// Directory of the study's scene files.
    #[arg(long, default_value = concat!(env!("CARGO_MANIFEST_DIR"), "/scenes/tradeoff"))]
    scene_dir: PathBuf,
    /// Methods (raycast, raycast-phong, ics, scs, pi-ics, pi-scs); default: the grid's.
    #[arg(long, value_delimiter = ',')]
    methods: Vec<String>,
    /// Grid preset.
    #[arg(long, value_enum, default_value_t = GridPreset::Standard)]
    grid: GridPreset,
    /// Slice distances (voxels), replacing the preset's.
    #[arg(long, value_delimiter = ',')]
    d_values: Vec<f32>,
    /// Subsample counts n (SCS family), replacing the preset's.
    #[arg(long, value_delimiter = ',')]
    n_values: Vec<u32>,
    /// Fidelity modes (default, paper), replacing the preset's.
    #[arg(long, value_delimiter = ',')]
    fidelity: Vec<String>,
    /// Viewpoints per setting (the paper used 100).
    #[arg(long, default_value_t = 8)]
    viewpoints: u32,
    /// gpu, cpu, reference, or auto (a hardware GPU if there is one, else cpu).
    #[arg(long, value_parser = parse_backend, default_value = "auto")]
    backend: BackendOrAuto,
    /// Viewport edge (pixels, square).
    #[arg(long, default_value_t = 128)]
    viewport: u32,
    /// Volume edge (voxels, cubic phantoms).
    #[arg(long, default_value_t = 64)]
    volume: u32,
    /// Slice distance of the converged reference (ILLUMINATION.md: 1/16).
    #[arg(long, default_value_t = renderer::metrics::DEFAULT_REFERENCE_SLICE_DISTANCE)]
    reference_d: f32,
    /// Also render view 0 at this finer d and report the reference's own error against it.
    #[arg(long)]
    check_reference_d: Option<f32>,
    /// "Aliasing-free" threshold of the product's error (mean abs. difference over covered
    /// pixels, 8-bit sRGB in [0, 1]) against the converged reference; the Pareto fronts and the
    /// frontier file use the same error.
    #[arg(long, default_value_t = 0.02)]
    threshold: f64,
    /// Output directory: tradeoff.md, frontier.json and tradeoff/ go here.
    #[arg(long, default_value = "docs")]
    out: PathBuf,
    /// The CI configuration: one scene, three settings, two viewpoints, small sizes.
    #[arg(long)]
    tiny: bool,
    #[arg(long)]
    no_stability: bool,
    /// Skip the savings and the light-cost measurements.
    #[arg(long)]
    no_savings: bool,
    #[arg(long)]
    no_plots: bool,
    /// Scenes for the savings and light-cost measurements (default: the first two scenes).
    #[arg(long, value_delimiter = ',')]
    savings_scenes: Vec<String>,
    /// Volume edge of the stability runs (voxels).
    #[arg(long, default_value_t = 32)]
    stability_volume: u32,
    /// Viewport edge of the stability runs (pixels).
    #[arg(long, default_value_t = 64)]
    stability_viewport: u32,
    /// Time ICS d = 1 on the first scene on both backends (where a GPU adapter exists).
    #[arg(long)]
    compare_backends: bool,
    /// Print a 20-bin histogram of each scene's normalised voxel values (for TF design) and exit.
    #[arg(long)]
    describe_volumes: bool,
    /// Hide the progress bar.
    #[arg(long)]
    quiet: bool,
}

impl Args {
    /// `--tiny`: the CI configuration (one scene, three settings, two viewpoints, small sizes).
    fn apply_tiny(&mut self) {
        if !self.tiny {
            return;
        }
        if self.scenes.is_empty() {
            self.scenes = vec!["sphere-plane".into()];
        }
        self.grid = GridPreset::Tiny;
        self.viewpoints = 2;
        self.viewport = 32;
        self.volume = 24;
        self.reference_d = 0.25;
        self.stability_volume = 8;
        self.stability_viewport = 16;
        if self.backend.is_none() {
            self.backend = Some(BackendKind::Cpu);
        }
    }

    /// Refuses sizes out of range, naming the flag.
    fn check(&self) -> Result<()> {
        if !(2..=MAX_VOLUME).contains(&self.volume) {
            bail!("--volume must be in [2, {MAX_VOLUME}], got {}", self.volume);
        }
        let max_viewport = renderer::scene::MAX_VIEWPORT;
        if !(1..=max_viewport).contains(&self.viewport) {
            bail!(
                "--viewport must be in [1, {max_viewport}], got {}",
                self.viewport
            );
        }
        if !(1..=MAX_VIEWS).contains(&self.viewpoints) {
            bail!(
                "--viewpoints must be in [1, {MAX_VIEWS}], got {}",
                self.viewpoints
            );
        }
        Ok(())
    }

    /// The grid preset with the axes the flags replace.
    fn grid_spec(&self) -> Result<GridSpec> {
        let mut spec: GridSpec = self.grid.spec();
        if !self.methods.is_empty() {
            spec.methods = parse_list::<Method>(&self.methods)?;
        }
        if !self.d_values.is_empty() {
            spec.d_values = self.d_values.clone();
        }
        if !self.n_values.is_empty() {
            spec.n_values = self.n_values.clone();
        }
        if !self.fidelity.is_empty() {
            spec.fidelities = parse_list::<Fidelity>(&self.fidelity)?;
        }
        Ok(spec)
    }
}

/// `--describe-volumes`: a 20-bin histogram of each scene's normalised voxel values.
fn describe_volumes(scenes: &[StudyScene], edge: u32) -> Result<()> {
    for sc in scenes {
        let vol = sc.volume(edge)?;
        let (v, _) = renderer::normalized_voxels(&vol);
        let mut h = [0usize; 20];
        for x in &v {
            h[((x * 20.0) as usize).min(19)] += 1;
        }
        println!("{} ({}³, {:?}):", sc.name, edge, vol.scalar_type());
        for (i, c) in h.iter().enumerate() {
            println!(
                "  [{:.2}, {:.2}) {:>8} {:.4}",
                i as f32 / 20.0,
                (i + 1) as f32 / 20.0,
                c,
                *c as f64 / v.len() as f64
            );
        }
    }
    Ok(())
}

/// The progress bar over `total` relative work units (hidden with `--quiet`).
fn progress_bar(quiet: bool, total: u64) -> ProgressBar {
    let pb = if quiet {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(total)
    };
    pb.set_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {percent:>3}% ETA {eta_precise} {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    pb
}

/// The references' own error on view 0: the paper's reference against the converged one,
/// PI-ICS against ICS at the reference distance, and (`--check-reference-d`) the converged
/// reference against a finer one.
fn reference_checks(
    renderer: &mut Renderer,
    sc: &StudyScene,
    vol: &Volume,
    cams: &[Camera],
    cfg: &RunConfig,
    refs: &References,
    check_d: Option<f32>,
) -> Result<Vec<RefCheck>> {
    let reference_d = cfg.reference_d;
    let mut ref_checks = Vec::new();
    if let Some(conv) = refs.conv(RefKind::Illuminated) {
        let r0 = &conv[0];
        // View 0 of the scene at another setting.
        let mut view0 = |s: Setting| -> Result<Frame> {
            let scene = frame_scene(&sc.scene, &s, &cams[0], cfg.viewport);
            Ok(render_timed(renderer, vol, &scene)?.0)
        };
        ref_checks.push(RefCheck::new(
            &sc.name,
            format!("paper's reference (ICS d = 0.25, paper) vs converged (d = {reference_d})"),
            &frame_error(&refs.paper[0], r0)?,
        ));
        let pi_ics = Setting::new(Method::PiIcs, reference_d, 0, Fidelity::Default);
        let pi = view0(pi_ics)?;
        ref_checks.push(RefCheck::new(
            &sc.name,
            format!("PI-ICS vs ICS, both at d = {reference_d} (shared reference)"),
            &frame_error(&pi, r0)?,
        ));
        if let Some(dc) = check_d {
            let fine = view0(Setting::new(Method::Ics, dc, 0, Fidelity::Default))?;
            ref_checks.push(RefCheck::new(
                &sc.name,
                format!("converged reference (ICS d = {reference_d}) vs ICS d = {dc}"),
                &frame_error(r0, &fine)?,
            ));
        }
    }
    Ok(ref_checks)
}

/// Per scene: name, view-0 frames (in measurement order), view-0 references, first index.
type View0 = (String, Vec<Frame>, Vec<(RefKind, Frame)>, usize);

/// The image strips of every scene: an ICS d sweep, and each method at its aliasing-free
/// setting, beside the converged reference.
fn write_strips(
    sub: &Path,
    view0_by_scene: &[View0],
    all: &[Measurement],
    threshold: f64,
    excluded: &dyn Fn(&Setting) -> bool,
) -> Result<Vec<Strip>> {
    let mut strips = Vec::new();
    for (name, view0, refs0, start) in view0_by_scene {
        let Some((_, reference)) = refs0.iter().find(|(k, _)| *k == RefKind::Illuminated) else {
            continue;
        };
        let n_meas = view0.len();
        let mine = &all[*start..*start + n_meas];
        let frame_of = |m: &Measurement| -> Option<&Frame> {
            mine.iter()
                .position(|x| x.setting.same(&m.setting))
                .map(|i| &view0[i])
        };
        let mut sweep: Vec<&Measurement> = mine
            .iter()
            .filter(|m| m.setting.method == Method::Ics && m.setting.fidelity == Fidelity::Default)
            .collect();
        sweep.sort_by(|a, b| a.setting.d.total_cmp(&b.setting.d));
        // A strip of the measurements' view-0 frames beside the reference, with its caption.
        let mut strip = |kind: &str, ms: &[&Measurement], caption: String| -> Result<()> {
            if ms.is_empty() {
                return Ok(());
            }
            let frames: Vec<&Frame> = ms.iter().filter_map(|m| frame_of(m)).collect();
            let file = format!("strip-{name}-{kind}.png");
            images::write_strip(&sub.join(&file), &frames, reference)?;
            strips.push(Strip {
                scene: name.clone(),
                file,
                caption,
            });
            Ok(())
        };
        let list = |ms: &[&Measurement], item: &dyn Fn(&Measurement) -> String, sep: &str| {
            ms.iter().map(|m| item(m)).collect::<Vec<_>>().join(sep)
        };
        strip(
            "ics-sweep",
            &sweep,
            format!(
                "ICS, default mode, left to right d = {} (errors {} = {})",
                list(&sweep, &|m| m.setting.d.to_string(), ", "),
                ERROR_LABEL,
                list(&sweep, &|m| format!("{:.4}", error(m)), ", ")
            ),
        )?;
        let chosen: Vec<&Measurement> = [Method::Ics, Method::Scs, Method::PiIcs, Method::PiScs]
            .iter()
            .filter_map(|&m| cheapest_under(mine, m, Fidelity::Default, threshold, excluded))
            .collect();
        strip(
            "chosen",
            &chosen,
            format!(
                "each method at its setting under the threshold: {}",
                list(
                    &chosen,
                    &|m| format!(
                        "{} d={} n={} ({:.4})",
                        m.setting.method,
                        m.setting.d,
                        m.setting.n,
                        error(m)
                    ),
                    "; "
                )
            ),
        )?;
    }
    Ok(strips)
}

/// `--compare-backends`: ICS d = 1 on the first scene on every backend there is.
fn compare_backends(
    scenes: &[StudyScene],
    volumes: &[Volume],
    args: &Args,
    ics1: Setting,
) -> Result<Vec<(String, f64)>> {
    let mut backend_timings = Vec::new();
    if let (Some(sc), Some(vol)) = (scenes.first(), volumes.first()) {
        let views = Views::new(sc, vol, args.viewpoints, args.viewport, ics1);
        for kind in [BackendKind::Cpu, BackendKind::Gpu] {
            match Renderer::new(kind) {
                Ok(mut r) => {
                    let (t, _) = views.median_frames(&mut r, &sc.scene, &|_| {})?;
                    backend_timings.push((r.backend_description(), t));
                }
                Err(e) => eprintln!("backend {kind:?} unavailable: {e}"),
            }
        }
    }
    Ok(backend_timings)
}

/// The stability runs (sphere over plane, at the extremes of every parameter).
fn stability_rows(renderer: &mut Renderer, args: &Args) -> Result<Vec<StabilityRow>> {
    let sp = scenes::StudyScene::from_toml_str(
        "name = \"stability\"\nscene_class = \"sphere-plane\"\nphantom = \"sphere-plane\"\n[scene]\n",
    )?;
    let vol = sp.volume(args.stability_volume)?;
    let scfg = stability::StabilityConfig {
        volume: args.stability_volume,
        viewport: args.stability_viewport,
        reference_d: args.reference_d.max(0.0625),
    };
    stability::run(renderer, &vol, &scfg)
}

fn parse_list<T: std::str::FromStr>(v: &[String]) -> Result<Vec<T>>
where
    T::Err: std::fmt::Display,
{
    v.iter()
        .map(|s| s.parse::<T>().map_err(|e| anyhow::anyhow!("{e}")))
        .collect()
}

fn machine() -> String {
    let cpu = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|s| s.trim().to_string())
        })
        .unwrap_or_else(|| "unknown CPU".into());
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let os = std::fs::read_to_string("/etc/os-release")
        .ok()
        .and_then(|t| {
            t.lines().find(|l| l.starts_with("PRETTY_NAME=")).map(|l| {
                l.trim_start_matches("PRETTY_NAME=")
                    .trim_matches('"')
                    .to_string()
            })
        })
        .unwrap_or_default();
    format!("{cores}-core {os} VM ({cpu}), no GPU")
}

/// `YYYY-MM-DD HH:MM UTC` of now.
fn utc_now() -> String {
    let t = time::OffsetDateTime::now_utc();
    format!(
        "{:04}-{:02}-{:02} {:02}:{:02} UTC",
        t.year(),
        u8::from(t.month()),
        t.day(),
        t.hour(),
        t.minute()
    )
}

/// The first three fields of `/proc/loadavg`.
fn loadavg() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .map(|t| t.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into())
}

fn main() -> Result<()> {
    let mut args = Args::parse();
    let load_start = loadavg();
    let started = utc_now();
    let t_start = Instant::now();
    let command = std::iter::once("tradeoff".to_string())
        .chain(std::env::args().skip(1))
        .collect::<Vec<_>>()
        .join(" ");
    args.apply_tiny();
    args.check()?;
    let spec = args.grid_spec()?;
    let reference_d = args.reference_d;
    let settings: Vec<Setting> = spec
        .settings()
        .into_iter()
        .filter(|s| {
            !((s.d - reference_d).abs() < 1e-6 && s.n == 0 && s.fidelity == Fidelity::Default)
        })
        .collect();
    let scenes = scenes::load_scenes(&args.scene_dir, &args.scenes)?;
    if args.describe_volumes {
        return describe_volumes(&scenes, args.volume);
    }
    let mut renderer = match args.backend {
        Some(kind) => Renderer::new(kind)?,
        None => Renderer::new_auto()?,
    };
    let backend = renderer.backend_description();
    let cfg = RunConfig {
        viewport: args.viewport,
        reference_d,
    };
    let kinds: Vec<RefKind> = {
        let mut k = Vec::new();
        for s in &settings {
            let rk = RefKind::of(s.method);
            if !k.contains(&rk) {
                k.push(rk);
            }
        }
        k
    };
    let excluded = move |s: &Setting| grid::is_reference(s, reference_d);

    let out = args.out.clone();
    let sub = out.join("tradeoff");
    std::fs::create_dir_all(&sub).with_context(|| format!("create {}", sub.display()))?;

    // Progress in relative work units, so the ETA accounts for cheap and expensive settings.
    let per_view: u64 = settings.iter().map(cost_units).sum::<u64>()
        + run::reference_settings(&cfg, &kinds)
            .iter()
            .map(cost_units)
            .sum::<u64>()
        + cost_units(&grid::paper_reference());
    let total = per_view * u64::from(args.viewpoints) * scenes.len() as u64;
    let pb = progress_bar(args.quiet, total);

    let mut all: Vec<Measurement> = Vec::new();
    let mut frames_csv: Vec<String> = Vec::new();
    let mut ref_checks: Vec<RefCheck> = Vec::new();
    let mut view0_by_scene: Vec<View0> = Vec::new();
    let mut volumes = Vec::new();
    for sc in &scenes {
        let vol = sc.volume(args.volume)?;
        let cams = grid::viewpoints(&sc.scene.camera, args.viewpoints);
        let refs = run::render_references(&mut renderer, sc, &vol, &cams, &cfg, &kinds, &pb)?;
        ref_checks.extend(reference_checks(
            &mut renderer,
            sc,
            &vol,
            &cams,
            &cfg,
            &refs,
            args.check_reference_d,
        )?);
        let res = run::run_scene(&mut renderer, sc, &vol, &cams, &cfg, &settings, &refs, &pb)?;
        frames_csv.extend(res.frames.iter().map(frame_row));
        let start = all.len();
        all.extend(res.measurements);
        view0_by_scene.push((sc.name.clone(), res.view0, res.view0_refs, start));
        volumes.push(vol);
    }
    pb.finish_and_clear();

    // CSVs.
    std::fs::write(
        sub.join("measurements.csv"),
        csv(&measurement_header(), all.iter().map(measurement_row)),
    )?;
    std::fs::write(sub.join("frames.csv"), csv(&frame_header(), frames_csv))?;

    let strips = write_strips(&sub, &view0_by_scene, &all, args.threshold, &excluded)?;

    // Plots.
    let mut plot_files = Vec::new();
    if !args.no_plots {
        for sc in &scenes {
            let file = format!("error-vs-time-{}.png", sc.name);
            plots::error_vs_time(&sub.join(&file), &sc.name, &all, &excluded)?;
            plot_files.push((sc.name.clone(), file));
        }
    }

    // The setting of the savings, the light costs and the backend comparison.
    let ics1 = Setting::new(Method::Ics, 1.0, 0, Fidelity::Default);

    // Savings, and what lights and RGB buffers cost.
    let mut savings_rows = Vec::new();
    let mut light_cost_rows = Vec::new();
    if !args.no_savings {
        let names: Vec<String> = if args.savings_scenes.is_empty() {
            scenes.iter().take(2).map(|s| s.name.clone()).collect()
        } else {
            args.savings_scenes.clone()
        };
        for (sc, vol) in scenes.iter().zip(&volumes) {
            if !names.contains(&sc.name) {
                continue;
            }
            let views = Views::new(sc, vol, args.viewpoints, cfg.viewport, ics1);
            savings_rows.extend(savings::run(&mut renderer, &views)?);
            light_cost_rows.extend(light_costs::run(&mut renderer, &views)?);
        }
    }

    let backend_timings = if args.compare_backends {
        compare_backends(&scenes, &volumes, &args, ics1)?
    } else {
        Vec::new()
    };

    let stability_rows = if args.no_stability {
        Vec::new()
    } else {
        stability_rows(&mut renderer, &args)?
    };

    // Frontier.
    let classes: Vec<(String, String)> = scenes
        .iter()
        .map(|s| (s.name.clone(), s.scene_class.clone()))
        .collect();
    let source = format!(
        "tradeoff study {started}, {}; {backend}; volume {}^3, viewport {}^2, {} views; \
         relative_cost vs ICS d=1 default mode; error_mad_covered = {} vs the converged \
         reference at d={reference_d}; subsamples = n (renderer)",
        machine(),
        args.volume,
        args.viewport,
        args.viewpoints,
        renderer::metrics::ERROR_METRIC_DESCRIPTION,
    );
    let fr = frontier::build(&all, &classes, &source, reference_d, &excluded);
    std::fs::write(
        out.join("frontier.json"),
        serde_json::to_string_pretty(&fr)? + "\n",
    )?;

    // Report.
    let inp = ReportInput {
        command,
        machine: machine(),
        backend: backend.clone(),
        started,
        elapsed_s: t_start.elapsed().as_secs_f64(),
        volume: args.volume,
        viewport: args.viewport,
        views: args.viewpoints,
        reference_d,
        scenes: scenes
            .iter()
            .map(|s| (s.name.clone(), s.scene_class.clone(), s.description.clone()))
            .collect(),
        ms: &all,
        threshold: args.threshold,
        ref_checks: &ref_checks,
        savings: &savings_rows,
        light_costs: &light_cost_rows,
        stability: &stability_rows,
        strips: &strips,
        plots: &plot_files,
        backend_timings: &backend_timings,
        load: (load_start, loadavg()),
        frontier_classes: fr
            .iter()
            .map(|f| (f.scene_class.clone(), f.points.len()))
            .collect(),
    };
    std::fs::write(out.join("tradeoff.md"), report::render(&inp))?;
    eprintln!(
        "tradeoff: {} measurements in {:.0} s → {}",
        all.len(),
        t_start.elapsed().as_secs_f64(),
        Path::new(&out).join("tradeoff.md").display()
    );
    Ok(())
}

#[cfg(test)]
mod cli_tests {
    use super::*;

    #[test]
    fn backend_is_auto_or_a_renderer_backend() {
        assert_eq!(parse_backend("auto"), Ok(None));
        assert_eq!(parse_backend("Auto"), Ok(None));
        assert_eq!(parse_backend("cpu"), Ok(Some(BackendKind::Cpu)));
        let e = parse_backend("vulkan").unwrap_err();
        assert!(
            e.to_string()
                .ends_with("allowed: auto, gpu, cpu, reference"),
            "{e}"
        );
    }
}
