//! The analysis of the measurements: Pareto fronts, the aliasing-free (cheapest under an error
//! threshold) setting of each method, speed-ups over ICS, the cost of each extra subsample
//! (the paper's Figure 6), and default mode against `paper` mode at equal cost.

use crate::grid::Setting;
use crate::measure::Measurement;
use renderer::{Fidelity, Method};

/// The product's error of a measurement against the converged reference
/// ([`renderer::metrics::ERROR_METRIC`], mean over the viewpoints): what the threshold, the
/// Pareto fronts and the frontier file are taken on.
pub fn error(m: &Measurement) -> f64 {
    m.outcome.err_conv.mean_abs_covered
}

/// [`error`] in words, for axes and captions.
pub const ERROR_LABEL: &str = "mean abs. difference (covered pixels)";

/// Indices of the Pareto-optimal points of `(cost, error)` pairs, cheapest first: a point is
/// kept unless another is no more expensive and no less accurate, and better in one of them.
/// Among exact duplicates the first is kept.
pub fn pareto_front(points: &[(f64, f64)]) -> Vec<usize> {
    let mut idx: Vec<usize> = (0..points.len())
        .filter(|&i| points[i].0.is_finite() && points[i].1.is_finite())
        .collect();
    idx.sort_by(|&a, &b| {
        points[a]
            .0
            .total_cmp(&points[b].0)
            .then(points[a].1.total_cmp(&points[b].1))
            .then(a.cmp(&b))
    });
    let mut front = Vec::new();
    let mut best = f64::INFINITY;
    for i in idx {
        if points[i].1 < best {
            best = points[i].1;
            front.push(i);
        }
    }
    front
}

/// The cheapest setting of `method` in `fidelity` whose error is at most `threshold`
/// (the analogue of the paper's "aliasing-free" setting).
pub fn cheapest_under<'a>(
    ms: &'a [Measurement],
    method: Method,
    fidelity: Fidelity,
    threshold: f64,
    exclude: &dyn Fn(&Setting) -> bool,
) -> Option<&'a Measurement> {
    ms.iter()
        .filter(|m| m.setting.method == method && m.setting.fidelity == fidelity)
        .filter(|m| !exclude(&m.setting))
        .filter(|m| error(m) <= threshold)
        .min_by(|a, b| a.time_median_s.total_cmp(&b.time_median_s))
}

/// `t_ref / t − 1`: how much faster (as a fraction) `t` is than `t_ref` (the paper's
/// "137 % faster").
pub fn speedup(t_ref: f64, t: f64) -> f64 {
    if t > 0.0 { t_ref / t - 1.0 } else { f64::NAN }
}

/// The `n = 0` member of a subsample family: PI-ICS for PI-SCS, ICS for SCS.
pub fn base_method(family: Method) -> Method {
    match family {
        Method::PiScs => Method::PiIcs,
        _ => Method::Ics,
    }
}

/// Frame time of the family (SCS or PI-SCS) with `n` subsamples relative to `n = 0`
/// (ICS / PI-ICS) at the same `d`, fidelity and scene, averaged over the `d` values where both
/// exist. Index `n` of the result; `None` where nothing was measured.
pub fn subsample_cost(
    ms: &[Measurement],
    family: Method,
    fidelity: Fidelity,
    n_max: u32,
) -> Vec<Option<f64>> {
    let base = base_method(family);
    (0..=n_max)
        .map(|n| {
            let ratios: Vec<f64> = ms
                .iter()
                .filter(|b| b.setting.method == base && b.setting.fidelity == fidelity)
                .filter_map(|b| {
                    if n == 0 {
                        return Some(1.0);
                    }
                    ms.iter()
                        .find(|m| {
                            m.scene == b.scene
                                && m.setting.method == family
                                && m.setting.fidelity == fidelity
                                && m.setting.n == n
                                && (m.setting.d - b.setting.d).abs() < 1e-6
                        })
                        .map(|m| m.time_median_s / b.time_median_s)
                })
                .collect();
            (!ratios.is_empty()).then(|| ratios.iter().sum::<f64>() / ratios.len() as f64)
        })
        .collect()
}

/// Default mode against `paper` mode at equal cost: for each point of the paper-mode front of
/// `method` (cost, error), the smallest default-mode error of the same method at no more than
/// that cost; returns `(paper_error / default_error)` per point where a default point exists.
pub fn default_gain_at_equal_cost(ms: &[Measurement], method: Method) -> Vec<(f64, f64, f64)> {
    let of = |f: Fidelity| -> Vec<&Measurement> {
        ms.iter()
            .filter(|m| m.setting.method == method && m.setting.fidelity == f)
            .collect()
    };
    let (paper, default) = (of(Fidelity::Paper), of(Fidelity::Default));
    let pts: Vec<(f64, f64)> = paper.iter().map(|m| (m.time_median_s, error(m))).collect();
    pareto_front(&pts)
        .into_iter()
        .filter_map(|i| {
            let (t, e_paper) = pts[i];
            default
                .iter()
                .filter(|m| m.time_median_s <= t * 1.05)
                .map(|m| error(m))
                .min_by(f64::total_cmp)
                .map(|e_def| (t, e_paper, e_def))
        })
        .collect()
}

/// Least-squares slope of `y` over `x` of the points `(x, y)`; `None` for fewer than two points
/// or when every `x` is the same.
pub fn slope(pts: &[(f64, f64)]) -> Option<f64> {
    if pts.len() < 2 {
        return None;
    }
    let n = pts.len() as f64;
    let (mx, my) = (
        pts.iter().map(|p| p.0).sum::<f64>() / n,
        pts.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let sxx: f64 = pts.iter().map(|p| (p.0 - mx).powi(2)).sum();
    let sxy: f64 = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    (sxx > 0.0).then(|| sxy / sxx)
}

/// Geometric mean of positive values (NaN for none).
pub fn geomean(v: &[f64]) -> f64 {
    let pos: Vec<f64> = v
        .iter()
        .copied()
        .filter(|x| *x > 0.0 && x.is_finite())
        .collect();
    if pos.is_empty() {
        return f64::NAN;
    }
    (pos.iter().map(|x| x.ln()).sum::<f64>() / pos.len() as f64).exp()
}

#[cfg(test)]
pub mod tests {
    use super::*;
    use crate::measure::{FrameError, Outcome};

    /// A synthetic measurement with a given time and error.
    pub fn synth(
        scene: &str,
        method: Method,
        d: f32,
        n: u32,
        f: Fidelity,
        t: f64,
        e: f64,
    ) -> Measurement {
        let err = FrameError {
            mean_abs: e,
            mean_abs_covered: 3.0 * e,
            psnr: -20.0 * e.max(1e-9).log10(),
            ssim: 1.0 - e,
            max_abs: 10.0 * e,
        };
        Measurement {
            scene: scene.into(),
            setting: Setting::new(method, d, n, f),
            views: 8,
            time_median_s: t,
            time_p25_s: t * 0.9,
            time_p75_s: t * 1.1,
            time_min_s: t * 0.8,
            time_max_s: t * 1.2,
            slices: 100.0 / f64::from(d),
            slices_skipped: 0.0,
            outcome: Outcome {
                preint_build_s: 0.0,
                non_finite: 0,
                min: 0.0,
                max: 1.0,
                err_conv: err,
                err_paper: err,
            },
        }
    }

    #[test]
    fn pareto_keeps_only_non_dominated() {
        let pts = [
            (1.0, 0.10), // 0: cheapest
            (2.0, 0.05), // 1
            (2.0, 0.08), // 2: dominated by 1
            (3.0, 0.06), // 3: dominated by 1
            (4.0, 0.01), // 4
            (f64::NAN, 0.0),
            (4.0, 0.01), // 6: duplicate of 4
        ];
        assert_eq!(pareto_front(&pts), vec![0, 1, 4]);
        assert!(pareto_front(&[]).is_empty());
    }

    #[test]
    fn cheapest_under_threshold_and_speedup() {
        let d = Fidelity::Default;
        let ms = vec![
            synth("a", Method::Ics, 0.25, 0, d, 4.0, 0.002),
            synth("a", Method::Ics, 0.5, 0, d, 2.0, 0.006),
            synth("a", Method::Ics, 1.0, 0, d, 1.0, 0.02),
            synth("a", Method::Scs, 1.0, 1, d, 1.2, 0.007),
            synth("a", Method::Scs, 2.0, 3, d, 0.8, 0.009),
            synth("a", Method::Scs, 3.0, 5, d, 0.7, 0.03),
        ];
        let none = |_: &Setting| false;
        // The error is the covered-pixel one, 3× the all-pixel figure in `synth`.
        let ics = cheapest_under(&ms, Method::Ics, d, 0.03, &none).unwrap();
        assert_eq!(ics.setting.d, 0.5);
        let scs = cheapest_under(&ms, Method::Scs, d, 0.03, &none).unwrap();
        assert_eq!((scs.setting.d, scs.setting.n), (2.0, 3));
        assert!((speedup(ics.time_median_s, scs.time_median_s) - 1.5).abs() < 1e-12);
        // A threshold of 0.01: nothing of SCS passes, ICS d = 0.25 does.
        let ics_c = cheapest_under(&ms, Method::Ics, d, 0.01, &none).unwrap();
        assert_eq!(ics_c.setting.d, 0.25);
        assert!(cheapest_under(&ms, Method::Scs, d, 0.01, &none).is_none());
        // Excluding a setting (the reference itself) moves the choice.
        let no_half = |s: &Setting| s.d == 0.5;
        let ics2 = cheapest_under(&ms, Method::Ics, d, 0.03, &no_half).unwrap();
        assert_eq!(ics2.setting.d, 0.25);
    }

    #[test]
    fn subsample_cost_relative_to_n0() {
        let d = Fidelity::Default;
        let ms = vec![
            synth("a", Method::Ics, 1.0, 0, d, 1.0, 0.0),
            synth("a", Method::Scs, 1.0, 1, d, 1.2, 0.0),
            synth("a", Method::Scs, 1.0, 2, d, 1.4, 0.0),
            synth("a", Method::Ics, 2.0, 0, d, 0.5, 0.0),
            synth("a", Method::Scs, 2.0, 1, d, 0.7, 0.0),
        ];
        let c = subsample_cost(&ms, Method::Scs, d, 3);
        assert_eq!(c[0], Some(1.0));
        assert!((c[1].unwrap() - 1.3).abs() < 1e-12);
        assert!((c[2].unwrap() - 1.4).abs() < 1e-12);
        assert_eq!(c[3], None);
        assert!(
            subsample_cost(&ms, Method::PiScs, d, 1)
                .iter()
                .all(Option::is_none)
        );
    }

    #[test]
    fn default_gain_compares_at_equal_cost() {
        let ms = vec![
            synth("a", Method::Ics, 1.0, 0, Fidelity::Paper, 1.0, 0.04),
            synth("a", Method::Ics, 0.5, 0, Fidelity::Paper, 2.0, 0.03),
            synth("a", Method::Ics, 1.0, 0, Fidelity::Default, 1.02, 0.01),
            synth("a", Method::Ics, 0.5, 0, Fidelity::Default, 2.0, 0.005),
        ];
        let g = default_gain_at_equal_cost(&ms, Method::Ics);
        // Covered-pixel errors: 3× the all-pixel ones `synth` was given.
        assert_eq!(
            g,
            vec![
                (1.0, 3.0 * 0.04, 3.0 * 0.01),
                (2.0, 3.0 * 0.03, 3.0 * 0.005)
            ]
        );
        assert!((geomean(&[2.0, 8.0]) - 4.0).abs() < 1e-12);
        assert!(geomean(&[]).is_nan());
    }
}
