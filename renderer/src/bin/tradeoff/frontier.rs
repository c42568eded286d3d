//! The frontier file the server's controller loads (`docs/frontier.json`), in the schema of
//! [`renderer::frontier`] (version [`FRONTIER_SCHEMA_VERSION`]): what the study measured, reduced
//! to the Pareto-optimal settings of each scene class.
//!
//! - `error_metric`: [`renderer::metrics::ERROR_METRIC`], the product's one error measure.
//! - `reference_slice_distance`: the `d` of the converged reference the errors are against (the
//!   server's audit renders its references at this `d`).
//! - `subsamples`: the renderer's `Scene::subsamples`, `n` (0 for the methods that ignore it).
//! - `relative_cost`: median frame time over the viewpoints divided by that of ICS at `d = 1`,
//!   default mode, same scene.
//! - `error_mad_covered`: [`renderer::metrics::ERROR_METRIC`] against the converged reference,
//!   mean over the viewpoints.
//! - Only default-mode points of the ICS family: the server renders default mode, and the ray
//!   casters are measured against their own (unshadowed) references, which is not the same image.
//! - Scenes of the same class are merged conservatively: per setting the largest error and the
//!   largest relative cost over the scenes.

use crate::analysis::{error, pareto_front};
use crate::grid::Setting;
use crate::measure::Measurement;
pub use renderer::frontier::{FRONTIER_SCHEMA_VERSION, Frontier, FrontierPoint};
use renderer::{Fidelity, Method};

/// The reference configuration of `relative_cost`: ICS at this d, default mode.
pub const COST_REFERENCE_D: f32 = 1.0;

/// Builds the frontier of each scene class. `classes` maps scene name → class; `excluded`
/// drops settings (the converged references, whose zero error is by construction).
pub fn build(
    ms: &[Measurement],
    classes: &[(String, String)],
    source: &str,
    reference_d: f32,
    excluded: &dyn Fn(&Setting) -> bool,
) -> Vec<Frontier> {
    let mut class_names: Vec<&str> = classes.iter().map(|(_, c)| c.as_str()).collect();
    class_names.dedup();
    let mut seen = Vec::new();
    let mut out = Vec::new();
    for class in class_names {
        if seen.contains(&class) {
            continue;
        }
        seen.push(class);
        let scenes: Vec<&str> = classes
            .iter()
            .filter(|(_, c)| c == class)
            .map(|(s, _)| s.as_str())
            .collect();
        // Per setting: (setting, relative cost, error), merged over the scenes of the class.
        let mut merged: Vec<(Setting, f64, f64, usize)> = Vec::new();
        for scene in &scenes {
            let Some(base) = ms.iter().find(|m| {
                m.scene == *scene
                    && m.setting.method == Method::Ics
                    && m.setting.fidelity == Fidelity::Default
                    && (m.setting.d - COST_REFERENCE_D).abs() < 1e-6
            }) else {
                continue;
            };
            for m in ms.iter().filter(|m| {
                m.scene == *scene
                    && m.setting.fidelity == Fidelity::Default
                    && m.setting.method.is_slice_based()
                    && !excluded(&m.setting)
            }) {
                let rel = m.time_median_s / base.time_median_s;
                let err = error(m);
                match merged.iter_mut().find(|x| x.0.same(&m.setting)) {
                    Some(x) => {
                        x.1 = x.1.max(rel);
                        x.2 = x.2.max(err);
                        x.3 += 1;
                    }
                    None => merged.push((m.setting, rel, err, 1)),
                }
            }
        }
        // Only settings measured on every scene of the class.
        merged.retain(|x| x.3 == scenes.len());
        let pts: Vec<(f64, f64)> = merged.iter().map(|x| (x.1, x.2)).collect();
        let mut points: Vec<FrontierPoint> = pareto_front(&pts)
            .into_iter()
            .filter(|&i| merged[i].1 > 0.0)
            .map(|i| {
                let (s, rel, err, _) = merged[i];
                FrontierPoint {
                    method: s.method,
                    slice_distance: s.d,
                    subsamples: s.method.effective_subsamples(s.n),
                    relative_cost: (rel * 1e4).round() / 1e4,
                    error_mad_covered: (err * 1e6).round() / 1e6,
                }
            })
            .collect();
        // Most accurate first, as the server's `Frontier::pareto` orders them.
        points.reverse();
        if points.is_empty() {
            continue;
        }
        out.push(Frontier::new(
            class,
            &format!("{source}; scenes: {}", scenes.join(", ")),
            reference_d,
            points,
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::analysis::tests::synth;

    #[test]
    fn frontier_is_pareto_and_round_trips() {
        let d = Fidelity::Default;
        let ms = vec![
            synth("hs", Method::Ics, 1.0, 0, d, 1.0, 0.02),
            synth("hs", Method::Ics, 0.5, 0, d, 2.0, 0.01),
            synth("hs", Method::Scs, 1.0, 1, d, 1.1, 0.008),
            synth("hs", Method::Scs, 2.0, 3, d, 0.9, 0.012),
            synth("hs", Method::Ics, 0.0625, 0, d, 16.0, 0.0), // the reference: excluded
            synth("hs", Method::Ics, 0.5, 0, Fidelity::Paper, 0.5, 0.001), // paper mode: not used
            synth("hs", Method::Raycast, 1.0, 0, d, 0.1, 0.001), // own reference: not used
            synth("hx", Method::Ics, 1.0, 0, d, 2.0, 0.03),
            synth("hx", Method::Ics, 0.5, 0, d, 4.0, 0.005),
            synth("hx", Method::Scs, 1.0, 1, d, 2.0, 0.004),
            synth("hx", Method::Scs, 2.0, 3, d, 2.0, 0.001),
        ];
        let classes = vec![
            ("hs".to_string(), "heart".to_string()),
            ("hx".to_string(), "heart".to_string()),
        ];
        let excl = |s: &Setting| s.d < 0.2;
        let f = build(&ms, &classes, "test", 0.0625, &excl);
        assert_eq!(f.len(), 1);
        let f0 = &f[0];
        assert_eq!(f0.scene_class, "heart");
        // Merged (max over scenes; `synth`'s covered-pixel error is 3× the numbers here): ics1
        // (1.0, 0.03), ics.5 (2.0, 0.01), scs1/1 (1.1, 0.008), scs2/3 (1.0, 0.012). Front: scs2/3 (1.0, 0.012) → scs1/1 (1.1, 0.008); ICS d=1 ties
        // on cost with worse error, ICS 0.5 is dominated.
        let got: Vec<(Method, f32, u32)> = f0
            .points
            .iter()
            .map(|p| (p.method, p.slice_distance, p.subsamples))
            .collect();
        assert_eq!(got, vec![(Method::Scs, 1.0, 1), (Method::Scs, 2.0, 3)]);
        assert_eq!(f0.points[1].relative_cost, 1.0);
        assert!((f0.points[0].relative_cost - 1.1).abs() < 1e-9);
        assert_eq!(f0.schema_version, FRONTIER_SCHEMA_VERSION);
        assert_eq!(f0.error_metric, "mad-covered");
        assert_eq!(f0.reference_slice_distance, 0.0625);
        // The error is the product's, covered pixels: SCS d=1 n=1 had 0.004 and 0.008 (×3).
        assert!((f0.points[0].error_mad_covered - 0.024).abs() < 1e-9);
        // Round trip through JSON, read back as the server reads it.
        let json = serde_json::to_string_pretty(&f).unwrap();
        for key in [
            "schema_version",
            "scene_class",
            "source",
            "points",
            "method",
            "slice_distance",
            "subsamples",
            "relative_cost",
            "error_mad_covered",
            "error_metric",
            "reference_slice_distance",
        ] {
            assert!(json.contains(&format!("\"{key}\"")), "{key}");
        }
        let back: Vec<Frontier> = serde_json::from_str(&json).unwrap();
        assert_eq!(back, f);
        assert_eq!(Frontier::parse_all(&json).unwrap(), f);
    }
}
