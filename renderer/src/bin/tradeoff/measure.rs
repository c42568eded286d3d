//! Measurements: one frame ([`FrameRecord`]), one setting aggregated over the viewpoints
//! ([`Measurement`]), their CSV rows, and the statistics (median, quartiles) used for them.

use crate::grid::Setting;
use renderer::metrics::ImageDiff;
use std::fmt::Write as _;

/// Error of one frame against one reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameError {
    pub mean_abs: f64,
    pub mean_abs_covered: f64,
    pub psnr: f64,
    pub ssim: f64,
    pub max_abs: f64,
}

impl From<ImageDiff> for FrameError {
    fn from(d: ImageDiff) -> Self {
        FrameError {
            mean_abs: d.mean_abs,
            mean_abs_covered: d.mean_abs_covered,
            psnr: d.psnr,
            ssim: d.ssim,
            max_abs: d.max_abs,
        }
    }
}

impl FrameError {
    /// No difference at all (an image against itself).
    pub const ZERO: FrameError = FrameError {
        mean_abs: 0.0,
        mean_abs_covered: 0.0,
        psnr: f64::INFINITY,
        ssim: 1.0,
        max_abs: 0.0,
    };

    /// Mean of the per-view errors (PSNR: mean of the finite values, infinite if all are);
    /// the maximum is the maximum over views.
    pub fn aggregate(errs: &[FrameError]) -> FrameError {
        if errs.is_empty() {
            return FrameError::ZERO;
        }
        let n = errs.len() as f64;
        let mean = |f: fn(&FrameError) -> f64| errs.iter().map(f).sum::<f64>() / n;
        let finite: Vec<f64> = errs
            .iter()
            .map(|e| e.psnr)
            .filter(|p| p.is_finite())
            .collect();
        FrameError {
            mean_abs: mean(|e| e.mean_abs),
            mean_abs_covered: mean(|e| e.mean_abs_covered),
            psnr: if finite.is_empty() {
                f64::INFINITY
            } else {
                finite.iter().sum::<f64>() / finite.len() as f64
            },
            ssim: mean(|e| e.ssim),
            max_abs: errs.iter().map(|e| e.max_abs).fold(0.0, f64::max),
        }
    }
}

/// What one rendered frame measured.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRecord {
    pub scene: String,
    pub setting: Setting,
    pub view: u32,
    /// Wall time of `Renderer::render` (s).
    pub frame_s: f64,
    pub slices: u32,
    pub slices_skipped: u32,
    pub outcome: Outcome,
}

/// What a frame came out as, besides its time: the pre-integration build it paid, its values
/// (how many are not finite, the range of the others) and its errors against the converged
/// and the paper-mode references.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outcome {
    pub preint_build_s: f64,
    pub non_finite: u64,
    pub min: f32,
    pub max: f32,
    pub err_conv: FrameError,
    pub err_paper: FrameError,
}

impl Outcome {
    /// Over several frames: the longest build, every non-finite value, the widest range and
    /// the errors aggregated ([`FrameError::aggregate`]).
    pub fn aggregate(of: &[Outcome]) -> Outcome {
        let conv: Vec<FrameError> = of.iter().map(|o| o.err_conv).collect();
        let paper: Vec<FrameError> = of.iter().map(|o| o.err_paper).collect();
        Outcome {
            preint_build_s: of.iter().map(|o| o.preint_build_s).fold(0.0, f64::max),
            non_finite: of.iter().map(|o| o.non_finite).sum(),
            min: of.iter().map(|o| o.min).fold(f32::INFINITY, f32::min),
            max: of.iter().map(|o| o.max).fold(f32::NEG_INFINITY, f32::max),
            err_conv: FrameError::aggregate(&conv),
            err_paper: FrameError::aggregate(&paper),
        }
    }
}

/// One setting of one scene over all viewpoints.
#[derive(Debug, Clone, PartialEq)]
pub struct Measurement {
    pub scene: String,
    pub setting: Setting,
    pub views: u32,
    pub time_median_s: f64,
    pub time_p25_s: f64,
    pub time_p75_s: f64,
    pub time_min_s: f64,
    pub time_max_s: f64,
    pub slices: f64,
    pub slices_skipped: f64,
    /// Over the views ([`Outcome::aggregate`]).
    pub outcome: Outcome,
}

/// Linear-interpolated quantile `q ∈ [0, 1]` of `values` (NaN-free; 0 for an empty slice).
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut v = values.to_vec();
    v.sort_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (v.len() - 1) as f64;
    let (lo, hi) = (pos.floor() as usize, pos.ceil() as usize);
    v[lo] + (pos - lo as f64) * (v[hi] - v[lo])
}

impl Measurement {
    /// Aggregates the frames of one setting (all with the same scene and setting).
    pub fn from_frames(frames: &[FrameRecord]) -> Option<Measurement> {
        let first = frames.first()?;
        let times: Vec<f64> = frames.iter().map(|f| f.frame_s).collect();
        let slices: Vec<f64> = frames.iter().map(|f| f64::from(f.slices)).collect();
        let skipped: Vec<f64> = frames.iter().map(|f| f64::from(f.slices_skipped)).collect();
        let outcomes: Vec<Outcome> = frames.iter().map(|f| f.outcome).collect();
        Some(Measurement {
            scene: first.scene.clone(),
            setting: first.setting,
            views: frames.len() as u32,
            time_median_s: quantile(&times, 0.5),
            time_p25_s: quantile(&times, 0.25),
            time_p75_s: quantile(&times, 0.75),
            time_min_s: quantile(&times, 0.0),
            time_max_s: quantile(&times, 1.0),
            slices: quantile(&slices, 0.5),
            slices_skipped: quantile(&skipped, 0.5),
            outcome: Outcome::aggregate(&outcomes),
        })
    }

    /// Relative spread of the frame time: (p75 − p25) / median.
    pub fn time_iqr_rel(&self) -> f64 {
        if self.time_median_s > 0.0 {
            (self.time_p75_s - self.time_p25_s) / self.time_median_s
        } else {
            0.0
        }
    }
}

fn err_cols(prefix: &str) -> String {
    ["mad", "mad_covered", "psnr_db", "ssim", "max"]
        .map(|c| format!("{prefix}_{c}"))
        .join(",")
}

fn err_vals(e: &FrameError) -> String {
    format!(
        "{:.6},{:.6},{:.3},{:.5},{:.5}",
        e.mean_abs, e.mean_abs_covered, e.psnr, e.ssim, e.max_abs
    )
}

/// The columns of an [`Outcome`].
fn outcome_cols() -> String {
    format!(
        "preint_build_s,non_finite,min,max,{},{}",
        err_cols("conv"),
        err_cols("paper")
    )
}

fn outcome_vals(o: &Outcome) -> String {
    format!(
        "{:.6},{},{:.6},{:.6},{},{}",
        o.preint_build_s,
        o.non_finite,
        o.min,
        o.max,
        err_vals(&o.err_conv),
        err_vals(&o.err_paper)
    )
}

fn setting_vals(s: &Setting) -> String {
    format!(
        "{},{},{},{},{}",
        s.method.name(),
        s.d,
        s.n,
        s.fidelity.name(),
        s.tissue_step()
    )
}

/// Header of `measurements.csv` (one row per scene and setting).
pub fn measurement_header() -> String {
    format!(
        "scene,method,d,n,fidelity,tissue_step,views,time_median_s,time_p25_s,time_p75_s,time_min_s,time_max_s,slices,slices_skipped,{}",
        outcome_cols()
    )
}

pub fn measurement_row(m: &Measurement) -> String {
    format!(
        "{},{},{},{:.6},{:.6},{:.6},{:.6},{:.6},{},{},{}",
        m.scene,
        setting_vals(&m.setting),
        m.views,
        m.time_median_s,
        m.time_p25_s,
        m.time_p75_s,
        m.time_min_s,
        m.time_max_s,
        m.slices,
        m.slices_skipped,
        outcome_vals(&m.outcome)
    )
}

/// Header of `frames.csv` (one row per rendered frame).
pub fn frame_header() -> String {
    format!(
        "scene,method,d,n,fidelity,tissue_step,view,frame_s,slices,slices_skipped,{}",
        outcome_cols()
    )
}

pub fn frame_row(f: &FrameRecord) -> String {
    format!(
        "{},{},{},{:.6},{},{},{}",
        f.scene,
        setting_vals(&f.setting),
        f.view,
        f.frame_s,
        f.slices,
        f.slices_skipped,
        outcome_vals(&f.outcome)
    )
}

/// Whole CSV text from a header and rows.
pub fn csv(header: &str, rows: impl IntoIterator<Item = String>) -> String {
    let mut out = String::new();
    let _ = writeln!(out, "{header}");
    for r in rows {
        let _ = writeln!(out, "{r}");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use renderer::{Fidelity, Method};

    fn rec(view: u32, t: f64, mad: f64) -> FrameRecord {
        FrameRecord {
            scene: "s".into(),
            setting: Setting::new(Method::Ics, 1.0, 0, Fidelity::Default),
            view,
            frame_s: t,
            slices: 100,
            slices_skipped: 10,
            outcome: Outcome {
                preint_build_s: 0.0,
                non_finite: 0,
                min: 0.0,
                max: 0.5,
                err_conv: FrameError {
                    mean_abs: mad,
                    max_abs: 2.0 * mad,
                    ..FrameError::ZERO
                },
                err_paper: FrameError::ZERO,
            },
        }
    }

    #[test]
    fn quantiles() {
        assert_eq!(quantile(&[3.0, 1.0, 2.0], 0.5), 2.0);
        assert_eq!(quantile(&[1.0, 2.0, 3.0, 4.0], 0.5), 2.5);
        assert_eq!(quantile(&[1.0, 2.0, 3.0, 4.0], 0.25), 1.75);
        assert_eq!(quantile(&[], 0.5), 0.0);
    }

    #[test]
    fn aggregates_over_views() {
        let frames = [rec(0, 0.1, 0.01), rec(1, 0.3, 0.03), rec(2, 0.2, 0.02)];
        let m = Measurement::from_frames(&frames).unwrap();
        assert_eq!(m.views, 3);
        assert_eq!(m.time_median_s, 0.2);
        assert_eq!((m.time_min_s, m.time_max_s), (0.1, 0.3));
        assert!((m.outcome.err_conv.mean_abs - 0.02).abs() < 1e-12);
        assert!((m.outcome.err_conv.max_abs - 0.06).abs() < 1e-12);
        assert!(m.outcome.err_paper.psnr.is_infinite());
        assert!(Measurement::from_frames(&[]).is_none());
        let row = measurement_row(&m);
        assert_eq!(
            row.split(',').count(),
            measurement_header().split(',').count()
        );
        assert_eq!(
            frame_row(&frames[0]).split(',').count(),
            frame_header().split(',').count()
        );
    }
}
