//! The Markdown report (`docs/tradeoff.md`): the analogues of the paper's Table 1, Figure 5 and
//! Figure 6, the aliasing-free settings under the stated threshold, the speed-ups over ICS, the
//! Pareto fronts, default vs `paper` mode at equal cost, the "model only what a scene requires"
//! savings, what lights and RGB light buffers cost, the stability table, and where the figures
//! agree with the paper and where not.
//! Every number in it comes from the measurements passed in.

use crate::analysis::{
    ERROR_LABEL, base_method, cheapest_under, default_gain_at_equal_cost, error, geomean,
    pareto_front, slope, speedup, subsample_cost,
};
use crate::grid::Setting;
use crate::light_costs::{LightCostRow, per_extra_light};
use crate::measure::{FrameError, Measurement};
use crate::savings::SavingRow;
use crate::stability::StabilityRow;
use renderer::{Fidelity, Method};
use std::fmt::Write as _;

/// A check of the converged reference itself.
#[derive(Debug, Clone, PartialEq)]
pub struct RefCheck {
    pub scene: String,
    pub what: String,
    pub mad: f64,
    pub mad_covered: f64,
    pub max: f64,
}

impl RefCheck {
    /// The check `what` on `scene`, with the error `e` it measured.
    pub fn new(scene: &str, what: String, e: &FrameError) -> RefCheck {
        RefCheck {
            scene: scene.to_owned(),
            what,
            mad: e.mean_abs,
            mad_covered: e.mean_abs_covered,
            max: e.max_abs,
        }
    }
}

/// An image strip written for the report.
#[derive(Debug, Clone, PartialEq)]
pub struct Strip {
    pub scene: String,
    pub file: String,
    pub caption: String,
}

/// Everything the report is made of.
#[derive(Debug)]
pub struct ReportInput<'a> {
    pub command: String,
    pub machine: String,
    pub backend: String,
    pub started: String,
    pub elapsed_s: f64,
    pub volume: u32,
    pub viewport: u32,
    pub views: u32,
    pub reference_d: f32,
    pub scenes: Vec<(String, String, String)>, // name, class, description
    pub ms: &'a [Measurement],
    pub threshold: f64,
    pub ref_checks: &'a [RefCheck],
    pub savings: &'a [SavingRow],
    pub light_costs: &'a [LightCostRow],
    pub stability: &'a [StabilityRow],
    pub strips: &'a [Strip],
    pub plots: &'a [(String, String)],
    pub backend_timings: &'a [(String, f64)],
    /// `/proc/loadavg` at the start and the end of the run (the machine is shared).
    pub load: (String, String),
    pub frontier_classes: Vec<(String, usize)>,
}

fn ms_fmt(s: f64) -> String {
    if s >= 10.0 {
        format!("{:.1} s", s)
    } else if s >= 1.0 {
        format!("{:.2} s", s)
    } else {
        format!("{:.0} ms", s * 1e3)
    }
}

fn pct(x: f64) -> String {
    if x.is_finite() {
        format!("{:+.0} %", x * 100.0)
    } else {
        "—".into()
    }
}

/// `t_ref / t − 1` in words: "+37 % faster" or "−26 % (35 % slower)".
fn faster(x: f64) -> String {
    if !x.is_finite() {
        "—".into()
    } else if x >= 0.0 {
        format!("{} faster", pct(x))
    } else {
        format!(
            "{} ({:.0} % slower)",
            pct(x),
            (1.0 / (1.0 + x) - 1.0) * 100.0
        )
    }
}

/// How a column of a [`Table`] aligns: words left, figures right.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Align {
    Left,
    Right,
}
use Align::{Left, Right};

/// A Markdown table being written: its heading and alignment rows at once, then one row a call,
/// each with as many cells as the heading has columns.
struct Table<'o> {
    o: &'o mut String,
    columns: usize,
}

impl<'o> Table<'o> {
    fn new<S: AsRef<str>>(o: &'o mut String, columns: &[(S, Align)]) -> Table<'o> {
        let _ = write!(o, "|");
        for (name, _) in columns {
            let _ = write!(o, " {} |", name.as_ref());
        }
        let _ = write!(o, "\n|");
        for (_, align) in columns {
            let _ = write!(o, "{}", if *align == Right { "---:|" } else { "---|" });
        }
        let _ = writeln!(o);
        Table {
            o,
            columns: columns.len(),
        }
    }

    /// One row; an empty cell is written as `| |`.
    fn row(&mut self, cells: &[&dyn std::fmt::Display]) {
        assert_eq!(
            cells.len(),
            self.columns,
            "a report table row must fill every column"
        );
        let _ = write!(self.o, "|");
        for cell in cells {
            let text = cell.to_string();
            if text.is_empty() {
                let _ = write!(self.o, " |");
            } else {
                let _ = write!(self.o, " {text} |");
            }
        }
        let _ = writeln!(self.o);
    }
}

fn find<'a>(
    ms: &'a [Measurement],
    scene: &str,
    m: Method,
    f: Fidelity,
    d: f32,
    n: u32,
) -> Option<&'a Measurement> {
    ms.iter().find(|x| {
        x.scene == scene
            && x.setting.method == m
            && x.setting.fidelity == f
            && (x.setting.d - d).abs() < 1e-6
            && x.setting.n == n
    })
}

/// The (d, n) grid of the SCS family in a scene: d values and n values present.
fn scs_axes(ms: &[Measurement], scene: &str, family: Method) -> (Vec<f32>, Vec<u32>) {
    let base = base_method(family);
    let mut ds: Vec<f32> = ms
        .iter()
        .filter(|m| m.scene == scene && (m.setting.method == family || m.setting.method == base))
        .filter(|m| m.setting.d >= crate::grid::PAPER_REFERENCE_D)
        .map(|m| m.setting.d)
        .collect();
    ds.sort_by(f32::total_cmp);
    ds.dedup();
    let mut ns: Vec<u32> = ms
        .iter()
        .filter(|m| m.scene == scene && m.setting.method == family)
        .map(|m| m.setting.n)
        .collect();
    ns.push(0);
    ns.sort_unstable();
    ns.dedup();
    (ds, ns)
}

/// A d × n table of `cell` for the SCS (or PI-SCS) family, n = 0 from ICS (PI-ICS).
fn table_dn(
    out: &mut String,
    ms: &[Measurement],
    scene: &str,
    family: Method,
    fid: Fidelity,
    cell: &dyn Fn(&Measurement) -> String,
) {
    let base = base_method(family);
    let (ds, ns) = scs_axes(ms, scene, family);
    let columns: Vec<(String, Align)> = std::iter::once(("d \\ n".to_string(), Left))
        .chain(ns.iter().map(|n| (n.to_string(), Right)))
        .collect();
    let mut t = Table::new(out, &columns);
    for d in ds {
        let cells: Vec<String> = std::iter::once(d.to_string())
            .chain(ns.iter().map(|&n| {
                let m = if n == 0 {
                    find(ms, scene, base, fid, d, 0)
                } else {
                    find(ms, scene, family, fid, d, n)
                };
                m.map_or("—".to_string(), cell)
            }))
            .collect();
        t.row(&cells.iter().map(|c| c as _).collect::<Vec<_>>());
    }
    let _ = writeln!(out);
}

/// Renders the whole report.
/// The slice-based families the headline and the mode comparison weigh.
const FAMILIES: [Method; 4] = [Method::Ics, Method::Scs, Method::PiIcs, Method::PiScs];

/// What the headline found, for the closing comparison with the paper.
struct Headline {
    /// Geometric mean of `t_ICS / t_SCS` at equal error (not finite when not measurable).
    scs_over_ics: f64,
    /// Per scene: the cheapest setting under the threshold, and the cheapest ICS setting.
    best: Vec<(String, Option<Measurement>, Option<Measurement>)>,
}

/// The settings that are the converged reference itself (left out of every comparison).
fn excluded(inp: &ReportInput<'_>) -> impl Fn(&Setting) -> bool {
    let d_ref = inp.reference_d;
    move |s: &Setting| crate::grid::is_reference(s, d_ref)
}

fn scene_names<'a>(inp: &'a ReportInput<'_>) -> Vec<&'a str> {
    inp.scenes.iter().map(|s| s.0.as_str()).collect()
}

/// The report, section by section.
pub fn render(inp: &ReportInput<'_>) -> String {
    let mut o = String::new();
    header(&mut o, inp);
    scenes(&mut o, inp);
    let headline = headline(&mut o, inp);
    references(&mut o, inp);
    table_1(&mut o, inp);
    figure_5(&mut o, inp);
    strips(&mut o, inp);
    let (scs_cost, pi_scs_cost) = figure_6(&mut o, inp);
    pareto(&mut o, inp);
    default_against_paper(&mut o, inp);
    savings(&mut o, inp);
    light_costs(&mut o, inp);
    stability(&mut o, inp);
    agreement(&mut o, inp, &headline, &scs_cost, &pi_scs_cost);
    o
}

/// The run: command, machine, sizes, references, threshold, backend timings.
fn header(o: &mut String, inp: &ReportInput<'_>) {
    let th = inp.threshold;

    let _ = writeln!(o, "# Speed–accuracy trade study\n");
    let _ = writeln!(
        o,
        "Generated by the `tradeoff` command from an actual run; every number below comes from \
         `docs/tradeoff/measurements.csv` (one row per scene and setting) and \
         `docs/tradeoff/frames.csv` (one row per rendered frame).\n"
    );
    let _ = writeln!(o, "- **Command:** `{}`", inp.command);
    let _ = writeln!(o, "- **Machine:** {}", inp.machine);
    let _ = writeln!(o, "- **Backend:** {}", inp.backend);
    let _ = writeln!(
        o,
        "- **Run:** started {}, {:.0} s wall ({:.1} min)",
        inp.started,
        inp.elapsed_s,
        inp.elapsed_s / 60.0
    );
    let _ = writeln!(
        o,
        "- **Load average** (1, 5, 15 min; the machine is shared with other work, which \
         inflates and spreads the times): start {}, end {}",
        inp.load.0, inp.load.1
    );
    let _ = writeln!(
        o,
        "- **Sizes:** volumes {v}³ voxels, viewport {p}×{p}, {n} viewpoints per setting \
         (azimuth in equal steps over 360°, elevation ±25°); time = median wall time of \
         `Renderer::render` over the viewpoints, spread = interquartile range",
        v = inp.volume,
        p = inp.viewport,
        n = inp.views
    );
    let _ = writeln!(
        o,
        "- **References:** converged = the same family at d_ref = {} voxel, default mode \
         (ICS for the ICS family, each ray caster for itself); paper's = ICS at d = 0.25, \
         `paper` mode. Errors on 8-bit sRGB values scaled to [0, 1], mean over the viewpoints \
         (max: maximum over them).",
        inp.reference_d
    );
    let _ = writeln!(
        o,
        "- **Error threshold for \"aliasing-free\":** {} ≤ {} against the converged reference \
         (justified by the image strips below).\n",
        ERROR_LABEL, th
    );
    if !inp.backend_timings.is_empty() {
        let _ = writeln!(
            o,
            "Backend choice (same frame, ICS d = 1, median of the views):\n"
        );
        let mut t = Table::new(o, &[("backend", Left), ("frame time", Right)]);
        for (b, s) in inp.backend_timings {
            t.row(&[b, &ms_fmt(*s)]);
        }
        let _ = writeln!(o);
    }
}

/// The scenes and their server classes.
fn scenes(o: &mut String, inp: &ReportInput<'_>) {
    let _ = writeln!(o, "## Scenes\n");
    let mut t = Table::new(
        o,
        &[("scene", Left), ("server class", Left), ("what", Left)],
    );
    for (n, c, d) in &inp.scenes {
        t.row(&[n, c, d]);
    }
    let _ = writeln!(o);
}

/// SCS over ICS at equal error and the best method per scene.
fn headline(o: &mut String, inp: &ReportInput<'_>) -> Headline {
    let ms = inp.ms;
    let th = inp.threshold;
    let excl = &excluded(inp);
    let scene_names = scene_names(inp);
    let _ = writeln!(o, "## Headline\n");
    let mut scs_sp = Vec::new();
    let mut best_rows = Vec::new();
    for s in &scene_names {
        let sm: Vec<Measurement> = ms.iter().filter(|m| m.scene == *s).cloned().collect();
        let pick = |m: Method| cheapest_under(&sm, m, Fidelity::Default, th, excl);
        let ics = pick(Method::Ics);
        if let (Some(i), Some(x)) = (ics, pick(Method::Scs)) {
            scs_sp.push(i.time_median_s / x.time_median_s);
        }
        let best = FAMILIES
            .iter()
            .filter_map(|&m| pick(m))
            .min_by(|a, b| a.time_median_s.total_cmp(&b.time_median_s));
        best_rows.push((s.to_string(), best.cloned(), ics.cloned()));
    }
    let g = geomean(&scs_sp);
    if g.is_finite() {
        let _ = writeln!(
            o,
            "- **SCS over ICS at equal error** ({} ≤ {th}, default mode): SCS is **{}** \
             on the geometric mean of {} scenes (per scene, t_ICS / t_SCS − 1: {}). The paper: \
             +137 % on average, +90 % worst, over +200 % with sharp TFs.",
            ERROR_LABEL,
            faster(g - 1.0),
            scs_sp.len(),
            scs_sp
                .iter()
                .map(|x| pct(x - 1.0))
                .collect::<Vec<_>>()
                .join(", ")
        );
    } else {
        let _ = writeln!(
            o,
            "- **SCS over ICS at equal error:** not measurable at this threshold (one of the two \
             never reaches it)."
        );
    }
    let _ = writeln!(
        o,
        "- **Best method per scene** (cheapest under the threshold):"
    );
    for (s, best, ics) in &best_rows {
        match best {
            Some(b) => {
                let sp = ics
                    .as_ref()
                    .map(|i| speedup(i.time_median_s, b.time_median_s))
                    .unwrap_or(f64::NAN);
                let _ = writeln!(
                    o,
                    "  - {s}: **{}** d = {}, n = {} — {} per frame, error {:.4}, {} vs ICS",
                    b.setting.method,
                    b.setting.d,
                    b.setting.n,
                    ms_fmt(b.time_median_s),
                    error(b),
                    pct(sp)
                );
            }
            None => {
                let _ = writeln!(
                    o,
                    "  - {s}: no setting of the ICS family reaches the threshold"
                );
            }
        }
    }
    let _ = writeln!(o);
    Headline {
        scs_over_ics: g,
        best: best_rows,
    }
}

/// The converged references checked against finer ones.
fn references(o: &mut String, inp: &ReportInput<'_>) {
    if !inp.ref_checks.is_empty() {
        let _ = writeln!(o, "## The references themselves\n");
        let _ = writeln!(
            o,
            "Measured on view 0 of each scene (mean abs. difference all pixels / covered / max):\n"
        );
        let mut t = Table::new(
            o,
            &[
                ("scene", Left),
                ("comparison", Left),
                ("MAD", Right),
                ("MAD covered", Right),
                ("max", Right),
            ],
        );
        for r in inp.ref_checks {
            t.row(&[
                &r.scene,
                &r.what,
                &format!("{:.5}", r.mad),
                &format!("{:.5}", r.mad_covered),
                &format!("{:.4}", r.max),
            ]);
        }
        let _ = writeln!(o);
    }
}

/// The paper's Table 1: SCS over slice distance × subsamples.
fn table_1(o: &mut String, inp: &ReportInput<'_>) {
    let ms = inp.ms;
    let scene_names = scene_names(inp);
    let _ = writeln!(
        o,
        "## Table 1 analogue: SCS over slice distance × subsamples\n"
    );
    let _ = writeln!(
        o,
        "As the paper's Table 1 (their Figure 4 scene, ICS/SCS, 512², Quadro K5000): frame time, \
         then the mean absolute difference to the paper's reference (ICS d = 0.25, `paper` \
         mode) in `paper` mode — the paper's own analysis — and to the converged reference in \
         default mode. The n = 0 column is ICS. Paper: 569 ms at d = 0.2 → 180 ms at d = 0.8 \
         (time almost independent of n up to 3); errors 0.0030–0.0187.\n"
    );
    for s in &scene_names {
        let _ = writeln!(o, "### {s}\n");
        let _ = writeln!(
            o,
            "Frame time, default mode (median; ± half the interquartile range):\n"
        );
        table_dn(o, ms, s, Method::Scs, Fidelity::Default, &|m| {
            format!(
                "{} ±{:.0}%",
                ms_fmt(m.time_median_s),
                50.0 * m.time_iqr_rel()
            )
        });
        let _ = writeln!(
            o,
            "Error vs the paper's reference, `paper` mode (the paper's Table 1):\n"
        );
        table_dn(o, ms, s, Method::Scs, Fidelity::Paper, &|m| {
            format!("{:.4}", m.outcome.err_paper.mean_abs)
        });
        let _ = writeln!(o, "Error vs the converged reference, default mode:\n");
        table_dn(o, ms, s, Method::Scs, Fidelity::Default, &|m| {
            format!("{:.4}", m.outcome.err_conv.mean_abs)
        });
        let _ = writeln!(
            o,
            "PI-SCS error vs the converged reference, default mode (n = 0: PI-ICS):\n"
        );
        table_dn(o, ms, s, Method::PiScs, Fidelity::Default, &|m| {
            format!("{:.4}", m.outcome.err_conv.mean_abs)
        });
    }
}

/// The paper's Figure 5: each method at its aliasing-free setting, and where the threshold
/// sits.
fn figure_5(o: &mut String, inp: &ReportInput<'_>) {
    let ms = inp.ms;
    let th = inp.threshold;
    let excl = &excluded(inp);
    let scene_names = scene_names(inp);
    let _ = writeln!(
        o,
        "## Figure 5 analogue: each method at its aliasing-free setting\n"
    );
    let _ = writeln!(
        o,
        "The cheapest setting of each method whose {} against the converged reference is at \
         most {th} (default mode; the ray casters against their own converged images), its \
         median frame time, and the speed-up over ICS at the same threshold \
         (t_ICS / t − 1, the paper's \"137 % faster\").\n",
        ERROR_LABEL
    );
    let mut t = Table::new(
        o,
        &[
            ("scene", Left),
            ("method", Left),
            ("d", Right),
            ("n", Right),
            ("frame time", Right),
            ("error", Right),
            ("PSNR (dB)", Right),
            ("SSIM", Right),
            ("max", Right),
            ("vs ICS", Right),
        ],
    );
    let mut per_method_sp: Vec<(Method, Vec<f64>)> = [Method::Scs, Method::PiIcs, Method::PiScs]
        .iter()
        .map(|&m| (m, Vec::new()))
        .collect();
    for s in &scene_names {
        let sm: Vec<Measurement> = ms.iter().filter(|m| m.scene == *s).cloned().collect();
        let ics = cheapest_under(&sm, Method::Ics, Fidelity::Default, th, excl);
        for m in Method::ALL {
            match cheapest_under(&sm, m, Fidelity::Default, th, excl) {
                Some(x) => {
                    let d_max = sm
                        .iter()
                        .filter(|y| {
                            y.setting.method == m && y.setting.fidelity == Fidelity::Default
                        })
                        .map(|y| y.setting.d)
                        .fold(0.0f32, f32::max);
                    let limit = if x.setting.d >= d_max {
                        " (grid limit)"
                    } else {
                        ""
                    };
                    let sp = ics.map_or(f64::NAN, |i| speedup(i.time_median_s, x.time_median_s));
                    if let Some(v) = per_method_sp.iter_mut().find(|v| v.0 == m)
                        && sp.is_finite()
                    {
                        v.1.push(sp + 1.0);
                    }
                    let e = &x.outcome.err_conv;
                    t.row(&[
                        s,
                        &m,
                        &format!("{}{limit}", x.setting.d),
                        &x.setting.n,
                        &ms_fmt(x.time_median_s),
                        &format!("{:.4}", error(x)),
                        &format!("{:.1}", e.psnr),
                        &format!("{:.4}", e.ssim),
                        &format!("{:.3}", e.max_abs),
                        &if m.is_slice_based() {
                            pct(sp)
                        } else {
                            "(own ref.)".into()
                        },
                    ]);
                }
                None => {
                    let none = format!("none under {th}");
                    t.row(&[s, &m, &"—", &"—", &none, &"", &"", &"", &"", &""]);
                }
            }
        }
    }
    let _ = writeln!(o);
    let _ = writeln!(
        o,
        "Speed-up over ICS at the threshold, geometric mean over the scenes where both reach it:\n"
    );
    let mut t = Table::new(
        o,
        &[
            ("method", Left),
            ("speed-up over ICS", Right),
            ("scenes", Right),
            ("paper", Left),
        ],
    );
    for (m, v) in &per_method_sp {
        let paper = match m {
            Method::Scs => "+137 % (90 %–>200 %)",
            Method::PiIcs => "\"slightly lower\" than SCS",
            _ => "best in most scenes",
        };
        t.row(&[m, &pct(geomean(v) - 1.0), &v.len(), &paper]);
    }
    let _ = writeln!(o);

    let _ = writeln!(
        o,
        "How the threshold sits in each scene (ICS, default mode): the coarsest d under it and \
         the next coarser d measured, which is over it. Compare with the ICS strips below: the \
         first is where the ×10 difference row turns from faint noise into visible structure \
         (rings on Marschner–Lobb, blotches on the sharp heart, moiré on the plate).\n"
    );
    for s in &scene_names {
        let mut ics: Vec<&Measurement> = ms
            .iter()
            .filter(|m| {
                m.scene == *s
                    && m.setting.method == Method::Ics
                    && m.setting.fidelity == Fidelity::Default
                    && !excl(&m.setting)
            })
            .collect();
        ics.sort_by(|a, b| a.setting.d.total_cmp(&b.setting.d));
        let pass = ics.iter().rev().find(|m| error(m) <= th);
        let fail = pass.and_then(|p| ics.iter().find(|m| m.setting.d > p.setting.d));
        let _ = writeln!(
            o,
            "- {s}: {}; {}",
            pass.map_or("no d passes".into(), |p| format!(
                "d = {} passes ({:.4}, max {:.3})",
                p.setting.d,
                error(p),
                p.outcome.err_conv.max_abs
            )),
            fail.map_or("no coarser d measured (grid limit)".into(), |f| format!(
                "d = {} fails ({:.4}, max {:.3})",
                f.setting.d,
                error(f),
                f.outcome.err_conv.max_abs
            ))
        );
    }
    let _ = writeln!(o);
}

/// The image strips behind the threshold.
fn strips(o: &mut String, inp: &ReportInput<'_>) {
    if !inp.strips.is_empty() {
        let _ = writeln!(o, "### Images behind the threshold\n");
        let _ = writeln!(
            o,
            "View 0 of each scene. Top row: the frames; bottom row: |frame − converged \
             reference| ×10 on the 8-bit sRGB values (as the paper's Figure 4d).\n"
        );
        for st in inp.strips {
            let _ = writeln!(
                o,
                "**{}** — {}\n\n![{}](tradeoff/{})\n",
                st.scene, st.caption, st.scene, st.file
            );
        }
    }
}

/// The paper's Figure 6: the frame time with n subsamples relative to n = 0 (SCS, PI-SCS).
fn figure_6(o: &mut String, inp: &ReportInput<'_>) -> (Vec<Option<f64>>, Vec<Option<f64>>) {
    let ms = inp.ms;
    let _ = writeln!(o, "## Figure 6 analogue: cost of each extra subsample\n");
    let _ = writeln!(
        o,
        "Frame time with n subsamples relative to n = 0 (ICS resp. PI-ICS) at the same d, \
         averaged over every d and scene, default mode. Paper: supersampling \"almost for free \
         for up to 3–4 subsamples\"; pre-integration drops much faster.\n"
    );
    let sc = subsample_cost(ms, Method::Scs, Fidelity::Default, 5);
    let pc = subsample_cost(ms, Method::PiScs, Fidelity::Default, 5);
    let mut t = Table::new(o, &[("n", Right), ("SCS", Right), ("PI-SCS", Right)]);
    for n in 0..=5usize {
        let f = |v: &Option<f64>| v.map_or("—".to_string(), |x| format!("{x:.2}×"));
        t.row(&[&n, &f(&sc[n]), &f(&pc[n])]);
    }
    // Least-squares slope of the relative frame time over n, on the measured n only.
    let per_subsample = |v: &[Option<f64>]| -> f64 {
        let pts: Vec<(f64, f64)> = v
            .iter()
            .enumerate()
            .filter_map(|(n, x)| x.map(|x| (n as f64, x)))
            .collect();
        slope(&pts).unwrap_or(f64::NAN)
    };
    let _ = writeln!(
        o,
        "\nLeast-squares cost per extra subsample: SCS {}, PI-SCS {} of the n = 0 frame time.\n",
        pct(per_subsample(&sc)),
        pct(per_subsample(&pc))
    );
    (sc, pc)
}

/// Error against time with the Pareto fronts, and what the frontier file holds.
fn pareto(o: &mut String, inp: &ReportInput<'_>) {
    let ms = inp.ms;
    let excl = &excluded(inp);
    let _ = writeln!(o, "## Error against time, with the Pareto front\n");
    for (s, file) in inp.plots {
        let _ = writeln!(o, "![{s}](tradeoff/{file})\n");
        let fam: Vec<&Measurement> = ms
            .iter()
            .filter(|m| {
                m.scene == *s
                    && m.setting.method.is_slice_based()
                    && m.setting.fidelity == Fidelity::Default
                    && !excl(&m.setting)
            })
            .collect();
        let pts: Vec<(f64, f64)> = fam.iter().map(|m| (m.time_median_s, error(m))).collect();
        let front = pareto_front(&pts);
        let _ = writeln!(
            o,
            "Pareto front of {s} (ICS family, default mode), cheapest first: {}\n",
            front
                .iter()
                .map(|&i| {
                    let m = fam[i];
                    format!(
                        "{} d={} n={} ({}, {:.4})",
                        m.setting.method,
                        m.setting.d,
                        m.setting.n,
                        ms_fmt(m.time_median_s),
                        error(m)
                    )
                })
                .collect::<Vec<_>>()
                .join(" → ")
        );
    }
    if !inp.frontier_classes.is_empty() {
        let _ = writeln!(
            o,
            "The frontier file `docs/frontier.json` (server schema version {}) holds: {}. \
             `method` and `subsamples` there are the renderer's (`subsamples` = n), \
             `relative_cost` is relative to ICS d = 1 default mode of the same scene, \
             `error_mad_covered` is the product's error `{}` ({}) at \
             `reference_slice_distance`; scenes of one class are merged by the largest error \
             and cost.\n",
            crate::frontier::FRONTIER_SCHEMA_VERSION,
            renderer::metrics::ERROR_METRIC,
            renderer::metrics::ERROR_METRIC_DESCRIPTION,
            inp.frontier_classes
                .iter()
                .map(|(c, n)| format!("{c} ({n} points)"))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
}

/// Default mode against `paper` mode at equal cost.
fn default_against_paper(o: &mut String, inp: &ReportInput<'_>) {
    let ms = inp.ms;
    let excl = &excluded(inp);
    let scene_names = scene_names(inp);
    let _ = writeln!(o, "## Default mode against `paper` mode at equal cost\n");
    let _ = writeln!(
        o,
        "For each point of the `paper`-mode Pareto front (time, error against the converged \
         reference), the lowest default-mode error of the same method at no more than that \
         time (+5 % timing tolerance). Ratio = paper-mode error / default-mode error \
         (> 1: the default mode is more accurate at the same cost).\n"
    );
    let mut t = Table::new(
        o,
        &[
            ("scene", Left),
            ("method", Left),
            ("front points", Right),
            ("error ratio (geo. mean)", Right),
            ("range", Left),
        ],
    );
    for s in &scene_names {
        let sm: Vec<Measurement> = ms
            .iter()
            .filter(|m| m.scene == *s && !excl(&m.setting))
            .cloned()
            .collect();
        for m in FAMILIES {
            let g = default_gain_at_equal_cost(&sm, m);
            if g.is_empty() {
                continue;
            }
            let ratios: Vec<f64> = g.iter().filter(|x| x.2 > 0.0).map(|x| x.1 / x.2).collect();
            let lo = ratios.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = ratios.iter().copied().fold(0.0, f64::max);
            t.row(&[
                s,
                &m,
                &g.len(),
                &format!("{:.2}×", geomean(&ratios)),
                &format!("{lo:.2}–{hi:.2}"),
            ]);
        }
    }
    let _ = writeln!(o);
}

/// What modelling only what a scene requires saves.
fn savings(o: &mut String, inp: &ReportInput<'_>) {
    if !inp.savings.is_empty() {
        let _ = writeln!(o, "## What \"model only what a scene requires\" saves\n");
        let mut t = Table::new(
            o,
            &[
                ("scene", Left),
                ("choice", Left),
                ("with", Right),
                ("without", Right),
                ("saved", Right),
                ("image difference", Right),
                ("note", Left),
            ],
        );
        for r in inp.savings {
            t.row(&[
                &r.scene,
                &r.choice,
                &ms_fmt(r.with_s),
                &ms_fmt(r.without_s),
                &pct(r.saved()),
                &format!("{:.5}", r.image_diff),
                &r.note,
            ]);
        }
        let _ = writeln!(o);
    }
}

/// What lights and RGB light buffers cost.
fn light_costs(o: &mut String, inp: &ReportInput<'_>) {
    if !inp.light_costs.is_empty() {
        let _ = writeln!(o, "## What lights and RGB light buffers cost\n");
        let _ = writeln!(
            o,
            "The savings' setting, median over the viewpoints, against the same frames with one \
             white light and a scalar light buffer. \"lights\", \"buffer\" and \"passes\" are \
             what the renderer modelled (its frame statistics).\n"
        );
        let mut t = Table::new(
            o,
            &[
                ("scene", Left),
                ("variant", Left),
                ("lights", Right),
                ("buffer", Left),
                ("passes", Right),
                ("time", Right),
                ("× one light", Right),
                ("image difference", Right),
            ],
        );
        for r in inp.light_costs {
            let buffer = match r.buffer {
                renderer::LightBuffer::None => "none",
                renderer::LightBuffer::Scalar => "scalar",
                renderer::LightBuffer::Rgb => "RGB",
            };
            t.row(&[
                &r.scene,
                &r.variant,
                &r.lights,
                &buffer,
                &r.passes,
                &ms_fmt(r.time_s),
                &format!("{:.2}×", r.relative()),
                &r.image_diff.map_or("—".into(), |d| format!("{d:.6}")),
            ]);
        }
        let _ = writeln!(o);
        let mut scenes: Vec<&str> = inp.light_costs.iter().map(|r| r.scene.as_str()).collect();
        scenes.dedup();
        for sc in scenes {
            let rows: Vec<LightCostRow> = inp
                .light_costs
                .iter()
                .filter(|r| r.scene == sc)
                .cloned()
                .collect();
            let rgb = rows
                .iter()
                .find(|r| r.buffer == renderer::LightBuffer::Rgb && r.lights == 1)
                .map(|r| r.relative() - 1.0);
            let _ = writeln!(
                o,
                "- {sc}: RGB light buffers cost {} over the scalar buffer; each light after the first \
                 costs {} of the one-light frame.",
                rgb.map_or("—".into(), pct),
                per_extra_light(&rows).map_or("—".into(), pct),
            );
        }
        let _ = writeln!(o);
    }
}

/// Stability at the extremes.
fn stability(o: &mut String, inp: &ReportInput<'_>) {
    if !inp.stability.is_empty() {
        let _ = writeln!(o, "## Stability at the extremes\n");
        let _ = writeln!(
            o,
            "Sphere over plane, sharp TF, ICS unless stated. \"ok\": no NaN/Inf and every \
             channel in [0, 1] (or a clear refusal where one is required).\n"
        );
        let mut t = Table::new(
            o,
            &[
                ("parameter", Left),
                ("value", Left),
                ("NaN/Inf", Right),
                ("min", Right),
                ("max", Right),
                ("error vs reference", Right),
                ("reference", Left),
                ("ok", Left),
                ("note", Left),
            ],
        );
        for r in inp.stability {
            // Min and max mean something only where the frame was rendered.
            let range = |x: f32| r.non_finite.map_or("—".to_string(), |_| format!("{x:.4}"));
            t.row(&[
                &r.parameter,
                &r.value,
                &r.non_finite.map_or("—".into(), |x| x.to_string()),
                &range(r.min),
                &range(r.max),
                &r.error.map_or("—".into(), |e| format!("{e:.5}")),
                &r.reference,
                &if r.ok { "yes" } else { "**no**" },
                &r.note,
            ]);
        }
        let _ = writeln!(o);
    }
}

/// Where the run agrees with the paper and where not, and why the figures differ.
fn agreement(
    o: &mut String,
    inp: &ReportInput<'_>,
    headline: &Headline,
    sc: &[Option<f64>],
    pc: &[Option<f64>],
) {
    let ms = inp.ms;
    let (g, best_rows) = (headline.scs_over_ics, &headline.best);
    let _ = writeln!(o, "## Where we agree with the paper and where not\n");
    let mut agree = Vec::new();
    let mut differ = Vec::new();
    if g.is_finite() {
        let line = format!(
            "SCS over ICS at equal error: {} here (geometric mean) vs +137 % in the paper.",
            faster(g - 1.0)
        );
        if g - 1.0 > 0.5 {
            agree.push(format!(
                "{line} SCS is clearly faster than ICS at equal error."
            ));
        } else {
            differ.push(line);
        }
    }
    if let (Some(s3), Some(p3)) = (sc.get(3).copied().flatten(), pc.get(3).copied().flatten()) {
        let line = format!(
            "Three extra subsamples cost {} (SCS) and {} (PI-SCS) of an ICS / PI-ICS frame.",
            pct(s3 - 1.0),
            pct(p3 - 1.0)
        );
        if s3 < 1.3 {
            agree.push(format!("{line} As in the paper, supersampling is cheap."));
        } else {
            differ.push(format!(
                "{line} The paper found subsamples almost free: on its GPU a slice costs \
                 mostly fill rate and light-buffer bandwidth, so extra texture fetches hide; on \
                 {} every tissue sample is arithmetic on the same cores, so the cost is closer \
                 to proportional.",
                inp.backend
            ));
        }
        if p3 > 1.1 * s3 {
            agree.push(
                "Pre-integrated subsamples cost more than plain ones (the paper's Figure 6)."
                    .into(),
            );
        } else {
            differ.push(format!(
                "Pre-integrated subsamples cost about the same as plain ones here ({p3:.2}× vs \
                 {s3:.2}× at n = 3; paper: much costlier): on the CPU a 2-D table lookup is about \
                 as cheap as the 1-D TF lookup, while a GPU pays for the extra texture fetch."
            ));
        }
    }
    let best_pi = best_rows
        .iter()
        .filter(|(_, b, _)| {
            b.as_ref()
                .is_some_and(|b| b.setting.method == Method::PiScs)
        })
        .count();
    let line = format!(
        "PI-SCS is the cheapest method under the threshold in {best_pi} of {} scenes (paper: \
         \"almost always\" the best).",
        best_rows.len()
    );
    if 2 * best_pi >= best_rows.len() {
        agree.push(line);
    } else {
        differ.push(line);
    }
    let _ = writeln!(o, "Agrees:\n");
    for a in &agree {
        let _ = writeln!(o, "- {a}");
    }
    let _ = writeln!(o, "\nDiffers:\n");
    for d in &differ {
        let _ = writeln!(o, "- {d}");
    }
    let _ = writeln!(
        o,
        "\nWhy the figures differ in general: the paper timed a GPU (Quadro K5000) at 512² on \
         CT/ultrasound data sets with its own TFs; this run is {} on {} at {}² with {}³ \
         phantoms, so absolute times are not comparable and the balance between per-slice \
         work (light propagation, one pass per slice) and per-sample work (tissue samples) is \
         different. The paper's errors (0.003–0.019) are against ICS d = 0.33 in its own mode; \
         our `paper`-mode table above is the same measurement, while the converged-reference \
         errors include what the paper's reference itself gets wrong (its bias is the \
         \"paper reference vs converged\" row of the reference table).\n",
        inp.backend, inp.machine, inp.viewport, inp.volume
    );
    let _ = writeln!(
        o,
        "Measured settings: {} (scenes × settings); fidelity modes: {}.",
        ms.len(),
        [Fidelity::Default, Fidelity::Paper]
            .iter()
            .filter(|f| ms.iter().any(|m| m.setting.fidelity == **f))
            .map(|f| f.name())
            .collect::<Vec<_>>()
            .join(", ")
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_writes_heading_alignment_and_rows() {
        let mut o = String::new();
        let mut t = Table::new(&mut o, &[("scene", Left), ("time", Right), ("note", Left)]);
        t.row(&[&"heart", &format!("{:.1} ms", 12.34), &""]);
        t.row(&[&"plate", &7, &"grid limit"]);
        assert_eq!(
            o,
            "| scene | time | note |\n|---|---:|---|\n| heart | 12.3 ms | |\n| plate | 7 | grid limit |\n"
        );
    }

    #[test]
    #[should_panic(expected = "must fill every column")]
    fn a_short_row_is_refused() {
        let mut o = String::new();
        Table::new(&mut o, &[("a", Left), ("b", Right)]).row(&[&1]);
    }
}
