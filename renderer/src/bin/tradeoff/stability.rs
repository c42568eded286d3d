//! The stability table: the extremes of ILLUMINATION.md ("Stability at the extremes") run
//! through the renderer, one row each, with the NaN/Inf count, the value range and the error
//! against a reference of the same scene where one makes sense.

use crate::run::{frame_error, render_timed, value_stats};
use anyhow::Result;
use protocol::{Volume, Voxels};
use renderer::{
    ControlPoint, Fidelity, Frame, Light, Method, Renderer, Scene, TransferFunction, Viewport,
    scene::MAX_VIEWPORT,
};

/// One row of the table.
#[derive(Debug, Clone, PartialEq)]
pub struct StabilityRow {
    pub parameter: String,
    pub value: String,
    pub reference: String,
    pub ok: bool,
    /// `None` when the frame was (correctly) refused; the message is in `note`.
    pub non_finite: Option<u64>,
    pub min: f32,
    pub max: f32,
    /// Mean absolute difference against the row's reference (all pixels).
    pub error: Option<f64>,
    pub note: String,
}

impl StabilityRow {
    /// A row without a frame to measure (refused, or failed to render): `ok` says whether that
    /// was right, `note` what happened.
    fn without_frame(parameter: &str, value: &str, ok: bool, note: String) -> StabilityRow {
        StabilityRow {
            parameter: parameter.into(),
            value: value.into(),
            reference: String::new(),
            ok,
            non_finite: None,
            min: 0.0,
            max: 0.0,
            error: None,
            note,
        }
    }
}

/// Sizes of the stability runs (small: a row must not take more than a few seconds).
#[derive(Debug, Clone, Copy)]
pub struct StabilityConfig {
    /// Edge of the test volume (voxels).
    pub volume: u32,
    /// Edge of the viewport (pixels).
    pub viewport: u32,
    /// Converged-reference slice distance.
    pub reference_d: f32,
}

fn base_scene(cfg: &StabilityConfig) -> Scene {
    let mut s = Scene::builtin("sphere-plane").unwrap_or_default();
    s.viewport = Viewport {
        width: cfg.viewport,
        height: cfg.viewport,
    };
    s.method = Method::Ics;
    s.fidelity = Fidelity::Default;
    s.slice_distance = 1.0;
    s.subsamples = 0;
    s
}

fn finite_in_unit(non_finite: u64, lo: f32, hi: f32) -> bool {
    non_finite == 0 && lo >= -1e-6 && hi <= 1.0 + 1e-6
}

struct Ctx<'a> {
    r: &'a mut Renderer,
    rows: Vec<StabilityRow>,
}

impl Ctx<'_> {
    /// Renders `scene`; compares with `reference` (rendered here too) when given.
    fn row(
        &mut self,
        parameter: &str,
        value: &str,
        vol: &Volume,
        scene: &Scene,
        reference: Option<(&str, &Scene)>,
        note: &str,
    ) -> Result<Option<Frame>> {
        let (f, _) = match render_timed(self.r, vol, scene) {
            Ok(x) => x,
            Err(e) => {
                self.rows.push(StabilityRow::without_frame(
                    parameter,
                    value,
                    false,
                    format!("unexpected error: {e:#}"),
                ));
                return Ok(None);
            }
        };
        let (bad, lo, hi) = value_stats(&f.rgba);
        let (error, refname) = match reference {
            Some((name, rs)) => {
                let (rf, _) = render_timed(self.r, vol, rs)?;
                (Some(frame_error(&f, &rf)?.mean_abs), name.to_string())
            }
            None => (None, String::new()),
        };
        self.rows.push(StabilityRow {
            parameter: parameter.into(),
            value: value.into(),
            non_finite: Some(bad),
            min: lo,
            max: hi,
            error,
            reference: refname,
            ok: finite_in_unit(bad, lo, hi),
            note: note.into(),
        });
        Ok(Some(f))
    }

    /// A frame that must be refused with a clear error.
    fn refused(&mut self, parameter: &str, value: &str, vol: &Volume, scene: &Scene) {
        let res = self.r.render(vol, scene);
        let (ok, note) = match res {
            Ok(_) => (false, "rendered, but should have been refused".to_string()),
            Err(e) => (true, format!("refused: {e}")),
        };
        self.rows
            .push(StabilityRow::without_frame(parameter, value, ok, note));
    }
}

fn with(s: &Scene, f: impl FnOnce(&mut Scene)) -> Scene {
    let mut s = s.clone();
    f(&mut s);
    s
}

fn with_viewport(s: &Scene, width: u32, height: u32) -> Scene {
    with(s, |s| s.viewport = Viewport { width, height })
}

fn light_at(angle_deg: f32, back: bool) -> Light {
    let a = angle_deg.to_radians();
    let z = if back { -a.cos() } else { a.cos() };
    Light {
        direction: [a.sin(), 0.0, z],
        ..Light::default()
    }
}

fn tf_step() -> TransferFunction {
    let cp = |s, a| ControlPoint::new(s, [0.9, 0.8, 0.7], a);
    TransferFunction {
        name: "custom".into(),
        points: vec![cp(0.0, 0.0), cp(0.5, 0.0), cp(0.5, 1.0), cp(1.0, 1.0)],
    }
}

/// Runs every row. `sphere` is the sphere-over-plane volume of `cfg.volume`³.
pub fn run(r: &mut Renderer, sphere: &Volume, cfg: &StabilityConfig) -> Result<Vec<StabilityRow>> {
    let base = base_scene(cfg);
    let reference = with(&base, |s| s.slice_distance = cfg.reference_d);
    let refname = format!("ICS d={}", cfg.reference_d);
    let mut c = Ctx {
        r,
        rows: Vec::new(),
    };
    let rr = Some((refname.as_str(), &reference));

    // Slice distance extremes and monotone convergence.
    for d in [0.01f32, 8.0] {
        let s = with(&base, |s| s.slice_distance = d);
        c.row("slice distance d", &format!("{d}"), sphere, &s, rr, "")?;
    }
    let (rf, _) = render_timed(c.r, sphere, &reference)?;
    let mut errs = Vec::new();
    let mut sweep: Vec<f32> = vec![8.0, 4.0, 2.0, 1.0, 0.5, 4.0 * cfg.reference_d];
    sweep.retain(|&d| d >= 4.0 * cfg.reference_d);
    sweep.sort_by(|a, b| b.total_cmp(a));
    sweep.dedup();
    for d in sweep {
        let (f, _) = render_timed(c.r, sphere, &with(&base, |s| s.slice_distance = d))?;
        errs.push((d, frame_error(&f, &rf)?.mean_abs));
    }
    let monotone = errs.windows(2).all(|w| w[1].1 <= w[0].1 + 1e-4);
    c.rows.push(StabilityRow {
        parameter: "error non-increasing as d shrinks".into(),
        value: errs
            .iter()
            .map(|(d, _)| format!("{d}"))
            .collect::<Vec<_>>()
            .join(" → "),
        non_finite: Some(0),
        min: 0.0,
        max: 0.0,
        error: errs.last().map(|e| e.1),
        reference: refname.clone(),
        ok: monotone,
        note: errs
            .iter()
            .map(|(_, e)| format!("{e:.4}"))
            .collect::<Vec<_>>()
            .join(" → "),
    });

    // Opacity extremes at d = 0.01.
    let tf0 = with(&base, |s| {
        s.slice_distance = 0.01;
        s.transfer_function = TransferFunction::constant([1.0; 3], 0.0);
    });
    if let Some(f) = c.row("α_ref = 0 everywhere", "d = 0.01", sphere, &tf0, None, "")? {
        let lit = f.rgba.chunks_exact(4).filter(|p| p[3] > 0.0).count();
        if let Some(row) = c.rows.last_mut() {
            row.note = format!("{lit} pixels with coverage > 0 (expected 0)");
            row.ok &= lit == 0;
        }
    }
    let tf1 = with(&base, |s| {
        s.slice_distance = 0.01;
        s.transfer_function = TransferFunction::constant([1.0; 3], 1.0);
    });
    c.row("α_ref = 1 everywhere", "d = 0.01", sphere, &tf1, None, "")?;
    for m in [Method::Ics, Method::PiIcs, Method::PiScs] {
        let s = with(&base, |s| {
            s.method = m;
            s.subsamples = if m == Method::PiScs { 3 } else { 0 };
            s.transfer_function = tf_step();
        });
        let rs = with(&s, |s| {
            s.method = Method::Ics;
            s.subsamples = 0;
            s.slice_distance = cfg.reference_d;
        });
        c.row(
            "TF step 0 → 1 at s = 0.5",
            &format!("{m} d = 1"),
            sphere,
            &s,
            Some((&format!("ICS d={}", cfg.reference_d), &rs)),
            "",
        )?;
    }
    // Maximum subsamples.
    let s = with(&base, |s| {
        s.method = Method::PiScs;
        s.subsamples = renderer::scene::MAX_SUBSAMPLES;
        s.slice_distance = 3.0;
    });
    c.row(
        "PI-SCS subsamples",
        &format!("n = {}, d = 3", renderer::scene::MAX_SUBSAMPLES),
        sphere,
        &s,
        rr,
        "",
    )?;

    // Light directions.
    for (what, angle, back) in [
        ("light along the view", 0.0f32, false),
        ("light at the clamp angle", 80.0, false),
        ("light beyond the clamp angle", 88.0, false),
        ("light from the back hemisphere", 30.0, true),
        ("light from behind, along the view", 0.0, true),
    ] {
        let s = with(&base, |s| s.lights = vec![light_at(angle, back)]);
        let rs = with(&s, |s| s.slice_distance = cfg.reference_d);
        let f = c.row(
            what,
            &format!("{angle}°{}", if back { " back" } else { "" }),
            sphere,
            &s,
            Some((&refname, &rs)),
            "",
        )?;
        if let (Some(f), Some(row)) = (f, c.rows.last_mut()) {
            row.note = format!(
                "clamped: {}, angle after clamp {:.1}°, {}",
                f.stats.light_clamped,
                f.stats.clamp_angle_deg,
                if f.stats.front_to_back {
                    "front to back"
                } else {
                    "back to front"
                }
            );
        }
    }
    // Back-to-front unshaded (k_a = 1: S = 1 whatever the light) against front-to-back (no light).
    let btf = with(&base, |s| {
        s.ambient = 1.0;
        s.lights = vec![light_at(30.0, true)];
    });
    let ftb = with(&base, |s| {
        s.ambient = 1.0;
        s.lights.clear();
    });
    c.row(
        "unshaded back to front vs front to back",
        "k_a = 1, d = 1",
        sphere,
        &btf,
        Some(("same, no light (front to back)", &ftb)),
        "",
    )?;

    // Volume shapes and types.
    let n = cfg.volume;
    let shapes: Vec<(&str, String, Volume)> = vec![
        (
            "volume",
            "1×1×1".into(),
            Volume::new([1, 1, 1], Voxels::U8(vec![200]))?,
        ),
        (
            "volume",
            "2×2×2".into(),
            Volume::new(
                [2, 2, 2],
                Voxels::U8(vec![0, 255, 128, 64, 255, 0, 200, 100]),
            )?,
        ),
        (
            "volume",
            format!("1×{n}×{n}"),
            Volume::new(
                [1, n, n],
                Voxels::U8((0..n * n).map(|i| ((i * 37) % 256) as u8).collect()),
            )?,
        ),
        ("volume", "spacing 1 × 1 × 4".into(), {
            let mut v = sphere.clone();
            v.spacing = [1.0, 1.0, 4.0];
            v
        }),
        ("volume", "u16 full range".into(), {
            let len = sphere.voxel_count() as usize;
            let vox: Vec<u16> = (0..len)
                .map(|i| if i % 2 == 0 { u16::MAX } else { 0 })
                .collect();
            Volume::new(sphere.dims, Voxels::U16(vox))?
        }),
        ("volume", "f32 with NaN/Inf".into(), {
            let len = sphere.voxel_count() as usize;
            let vox: Vec<f32> = (0..len)
                .map(|i| match i % 7 {
                    0 => f32::NAN,
                    1 => f32::INFINITY,
                    2 => f32::NEG_INFINITY,
                    3 => 0.75,
                    _ => 0.3,
                })
                .collect();
            Volume::new(sphere.dims, Voxels::F32(vox))?
        }),
    ];
    for (p, v, vol) in &shapes {
        let rs = with(&base, |s| s.slice_distance = cfg.reference_d);
        let f = c.row(p, v, vol, &base, Some((&refname, &rs)), "")?;
        if let (Some(f), Some(row)) = (f, c.rows.last_mut())
            && f.stats.non_finite_voxels > 0
        {
            row.note = format!("{} non-finite voxels sanitised", f.stats.non_finite_voxels);
        }
    }
    // Viewports: 1×1, and too wide for the renderer (and for the device where its limit is lower).
    let one = with_viewport(&base, 1, 1);
    c.row("viewport", "1×1", sphere, &one, None, "")?;
    let mut too_wide = vec![("viewport", MAX_VIEWPORT + 1)];
    let max_vp = c.r.max_viewport();
    if max_vp < MAX_VIEWPORT {
        too_wide.push(("viewport over the device limit", max_vp + 1));
    }
    for (parameter, width) in too_wide {
        let s = with_viewport(&base, width, 1);
        c.refused(parameter, &format!("{width}×1"), sphere, &s);
    }
    Ok(c.rows)
}
