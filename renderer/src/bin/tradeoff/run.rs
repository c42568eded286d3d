//! Runs the grid on one scene: renders the references of every view, then every setting from
//! every view, timing each frame and comparing it with the converged reference of the same view
//! and with the paper's reference.

use crate::grid::{Setting, paper_reference};
use crate::measure::{FrameError, FrameRecord, Measurement, Outcome};
use crate::scenes::StudyScene;
use anyhow::{Context, Result};
use indicatif::ProgressBar;
use protocol::Volume;
use renderer::metrics::{compare, reference_scene};
use renderer::{Camera, Fidelity, Frame, Method, Renderer, Scene, Viewport};
use std::time::Instant;

/// Which converged reference a method is compared with. The ICS family (ICS, SCS, PI-ICS,
/// PI-SCS) converges to one image as d → 0 in default mode, so it shares one reference;
/// the two ray casters converge to their own images.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RefKind {
    Raycast,
    RaycastPhong,
    Illuminated,
}

impl RefKind {
    pub fn of(m: Method) -> RefKind {
        match renderer::metrics::reference_method(m) {
            Method::Raycast => RefKind::Raycast,
            Method::RaycastPhong => RefKind::RaycastPhong,
            _ => RefKind::Illuminated,
        }
    }
    pub fn method(self) -> Method {
        match self {
            RefKind::Raycast => Method::Raycast,
            RefKind::RaycastPhong => Method::RaycastPhong,
            RefKind::Illuminated => Method::Ics,
        }
    }
}

/// The scene of one measurement: the study scene with the setting, camera and viewport applied.
pub fn frame_scene(base: &Scene, s: &Setting, camera: &Camera, viewport: u32) -> Scene {
    Scene {
        method: s.method,
        slice_distance: s.d,
        subsamples: s.n,
        fidelity: s.fidelity,
        camera: *camera,
        viewport: Viewport {
            width: viewport,
            height: viewport,
        },
        ..base.clone()
    }
}

/// One study scene measured from the same views at one setting, for every variant of it (the
/// savings, the light costs and the backend comparison).
pub struct Views<'a> {
    pub scene: &'a StudyScene,
    pub vol: &'a Volume,
    pub cams: Vec<Camera>,
    /// Viewport edge (pixels, square).
    pub viewport: u32,
    pub setting: Setting,
}

impl<'a> Views<'a> {
    /// `scene` from `count` of the study's viewpoints around its camera
    /// ([`crate::grid::viewpoints`]).
    pub fn new(
        scene: &'a StudyScene,
        vol: &'a Volume,
        count: u32,
        viewport: u32,
        setting: Setting,
    ) -> Views<'a> {
        Views {
            scene,
            vol,
            cams: crate::grid::viewpoints(&scene.scene.camera, count),
            viewport,
            setting,
        }
    }

    /// The median time and the frames of `base` at the setting, edited by `edit`, over the views.
    pub fn median_frames(
        &self,
        r: &mut Renderer,
        base: &Scene,
        edit: &dyn Fn(&mut Scene),
    ) -> Result<(f64, Vec<Frame>)> {
        let mut times = Vec::new();
        let mut frames = Vec::new();
        for cam in &self.cams {
            let mut sc = frame_scene(base, &self.setting, cam, self.viewport);
            edit(&mut sc);
            let (f, t) = render_timed(r, self.vol, &sc)?;
            times.push(t);
            frames.push(f);
        }
        Ok((crate::measure::quantile(&times, 0.5), frames))
    }
}

/// Renders and times one frame (wall time of `Renderer::render`).
pub fn render_timed(r: &mut Renderer, vol: &Volume, scene: &Scene) -> Result<(Frame, f64)> {
    let t0 = Instant::now();
    let f = r.render(vol, scene).with_context(|| {
        format!(
            "render {} d={} n={}",
            scene.method, scene.slice_distance, scene.subsamples
        )
    })?;
    Ok((f, t0.elapsed().as_secs_f64()))
}

/// The record of frame `f` of `setting` from view `view`, rendered in `frame_s`, with its error
/// against the converged reference `conv` and the paper-mode reference `paper`.
fn record(
    scene: &str,
    setting: Setting,
    view: usize,
    frame_s: f64,
    f: &Frame,
    conv: &Frame,
    paper: &Frame,
) -> Result<FrameRecord> {
    let (non_finite, min, max) = value_stats(&f.rgba);
    Ok(FrameRecord {
        scene: scene.to_owned(),
        setting,
        view: view as u32,
        frame_s,
        slices: f.stats.slices,
        slices_skipped: f.stats.slices_skipped,
        outcome: Outcome {
            preint_build_s: f.stats.preintegration_build_s,
            non_finite,
            min,
            max,
            err_conv: frame_error(f, conv)?,
            err_paper: frame_error(f, paper)?,
        },
    })
}

/// Non-finite values and the range of the finite ones.
pub fn value_stats(rgba: &[f32]) -> (u64, f32, f32) {
    let mut bad = 0u64;
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for &v in rgba {
        if v.is_finite() {
            lo = lo.min(v);
            hi = hi.max(v);
        } else {
            bad += 1;
        }
    }
    if lo > hi {
        (bad, 0.0, 0.0)
    } else {
        (bad, lo, hi)
    }
}

/// Relative work of a setting, for the progress bar's ETA: slices ∝ 1/d, samples ∝ n + 1.
pub fn cost_units(s: &Setting) -> u64 {
    let samples = 1.0 + 0.6 * f64::from(s.n);
    (100.0 * samples / f64::from(s.d)).ceil() as u64
}

/// Study parameters that apply to every scene.
#[derive(Debug, Clone)]
pub struct RunConfig {
    pub viewport: u32,
    pub reference_d: f32,
}

/// Everything measured on one scene.
#[derive(Debug)]
pub struct SceneResult {
    pub measurements: Vec<Measurement>,
    pub frames: Vec<FrameRecord>,
    /// View-0 frames of every setting (for the image strips), in `measurements` order.
    pub view0: Vec<Frame>,
    /// View-0 converged references (raycast, raycast-phong, illuminated).
    pub view0_refs: Vec<(RefKind, Frame)>,
}

/// The reference frames of a scene: per view the converged reference of each kind and the
/// paper's reference.
#[derive(Debug)]
pub struct References {
    /// Per kind: the frames of every view and their render times (s).
    pub conv: Vec<(RefKind, Vec<Frame>, Vec<f64>)>,
    pub paper: Vec<Frame>,
}

impl References {
    pub fn conv(&self, k: RefKind) -> Option<&[Frame]> {
        self.conv
            .iter()
            .find(|(kk, _, _)| *kk == k)
            .map(|(_, v, _)| v.as_slice())
    }
}

/// The settings that produce the references.
pub fn reference_settings(cfg: &RunConfig, kinds: &[RefKind]) -> Vec<Setting> {
    kinds
        .iter()
        .map(|k| Setting::new(k.method(), cfg.reference_d, 0, Fidelity::Default))
        .collect()
}

/// Renders the references of every view.
pub fn render_references(
    r: &mut Renderer,
    scene: &StudyScene,
    vol: &Volume,
    cams: &[Camera],
    cfg: &RunConfig,
    kinds: &[RefKind],
    pb: &ProgressBar,
) -> Result<References> {
    let mut conv = Vec::new();
    for (k, s) in kinds.iter().zip(reference_settings(cfg, kinds)) {
        pb.set_message(format!("{} reference {}", scene.name, k.method()));
        let (mut frames, mut times) = (Vec::new(), Vec::new());
        for cam in cams {
            // The converged reference as the server's audit has it (a light cell per pixel).
            let sc = reference_scene(
                &frame_scene(&scene.scene, &s, cam, cfg.viewport),
                cfg.reference_d,
            );
            let (f, t) = render_timed(r, vol, &sc)?;
            frames.push(f);
            times.push(t);
            pb.inc(cost_units(&s));
        }
        conv.push((*k, frames, times));
    }
    let p = paper_reference();
    pb.set_message(format!("{} paper reference", scene.name));
    let mut paper = Vec::new();
    for cam in cams {
        let (f, _) = render_timed(r, vol, &frame_scene(&scene.scene, &p, cam, cfg.viewport))?;
        paper.push(f);
        pb.inc(cost_units(&p));
    }
    Ok(References { conv, paper })
}

/// Error of `f` against `reference` (both from the same view).
pub fn frame_error(f: &Frame, reference: &Frame) -> Result<FrameError> {
    Ok(compare(f.width, f.height, &f.rgba, &reference.rgba)?.into())
}

/// Mean absolute difference (all pixels) of the frames `a` against the frames `b` of the same
/// views, averaged over the views.
pub fn mean_diff(a: &[Frame], b: &[Frame]) -> Result<f64> {
    let mut sum = 0.0;
    for (x, y) in a.iter().zip(b) {
        sum += frame_error(x, y)?.mean_abs;
    }
    Ok(sum / a.len().max(1) as f64)
}

/// Measures every setting of `settings` (the reference settings included: their error against
/// themselves is computed, not assumed) on one scene.
#[allow(clippy::too_many_arguments)]
pub fn run_scene(
    r: &mut Renderer,
    scene: &StudyScene,
    vol: &Volume,
    cams: &[Camera],
    cfg: &RunConfig,
    settings: &[Setting],
    refs: &References,
    pb: &ProgressBar,
) -> Result<SceneResult> {
    let mut measurements = Vec::new();
    let mut frames_all = Vec::new();
    let mut view0 = Vec::new();
    for s in settings {
        pb.set_message(format!(
            "{} {} {} d={} n={}",
            scene.name,
            s.method,
            s.fidelity.name(),
            s.d,
            s.n
        ));
        let conv_refs = refs
            .conv(RefKind::of(s.method))
            .context("missing converged reference")?;
        let mut frames = Vec::new();
        for (v, cam) in cams.iter().enumerate() {
            let (f, wall) = render_timed(r, vol, &frame_scene(&scene.scene, s, cam, cfg.viewport))?;
            frames.push(record(
                &scene.name,
                *s,
                v,
                wall,
                &f,
                &conv_refs[v],
                &refs.paper[v],
            )?);
            if v == 0 {
                view0.push(f);
            }
            pb.inc(cost_units(s));
        }
        if let Some(m) = Measurement::from_frames(&frames) {
            measurements.push(m);
        }
        frames_all.extend(frames);
    }
    // The references as measurements of their own settings: their error against themselves is
    // computed like every other (0 unless the comparison is broken).
    for (k, frames, times) in &refs.conv {
        let s = Setting::new(k.method(), cfg.reference_d, 0, Fidelity::Default);
        let mut recs = Vec::new();
        for (v, (f, t)) in frames.iter().zip(times).enumerate() {
            recs.push(record(
                &scene.name,
                s,
                v,
                *t,
                f,
                &frames[v],
                &refs.paper[v],
            )?);
        }
        if let Some(m) = Measurement::from_frames(&recs) {
            measurements.push(m);
        }
        if let Some(f) = frames.first() {
            view0.push(f.clone());
        }
        frames_all.extend(recs);
    }
    let view0_refs = refs
        .conv
        .iter()
        .filter_map(|(k, v, _)| v.first().map(|f| (*k, f.clone())))
        .collect();
    Ok(SceneResult {
        measurements,
        frames: frames_all,
        view0,
        view0_refs,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn value_stats_counts_non_finite() {
        let (bad, lo, hi) = value_stats(&[0.5, f32::NAN, -0.0, 1.0, f32::INFINITY]);
        assert_eq!(bad, 2);
        assert_eq!((lo, hi), (-0.0, 1.0));
        assert_eq!(value_stats(&[f32::NAN]), (1, 0.0, 0.0));
    }

    #[test]
    fn cost_units_grow_with_samples_and_shrink_with_d() {
        let a = cost_units(&Setting::new(Method::Ics, 1.0, 0, Fidelity::Default));
        let b = cost_units(&Setting::new(Method::Ics, 0.5, 0, Fidelity::Default));
        let c = cost_units(&Setting::new(Method::Scs, 1.0, 3, Fidelity::Default));
        assert_eq!(b, 2 * a);
        assert!(c > a);
        assert_eq!(RefKind::of(Method::PiScs), RefKind::Illuminated);
        assert_eq!(RefKind::Illuminated.method(), Method::Ics);
    }
}
