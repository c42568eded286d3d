//! The frontier file the server's controller loads (`docs/frontier.json`).
//!
//! The schema is the server's (`server::controller::Frontier`, schema version 1): a JSON array
//! with one object per scene class, each with the Pareto-optimal `(method, slice_distance,
//! subsamples)` points, their `relative_cost` and measured `error_mad`. The renderer crate cannot
//! depend on the server (the server depends on the renderer), so the types are mirrored here;
//! a test parses the output back with exactly the field names and ranges the server checks.
//!
//! Mapping onto the server's vocabulary:
//! - `method`: snake_case (`pi_scs`), the server's `params::Method`.
//! - `subsamples`: tissue samples per slab, `n + 1` (the server counts ICS as 1 and requires
//!   ≥ 1); the renderer's `Scene::subsamples` is `n` (extra samples).
//! - `relative_cost`: median frame time over the viewpoints divided by that of ICS at `d = 1`,
//!   default mode, same scene.
//! - `error_mad`: mean absolute difference over all pixels and RGB channels against the
//!   converged reference, on 8-bit sRGB values scaled to [0, 1] (the paper's measure).
//! - Only default-mode points of the ICS family: the server renders default mode, and the ray
//!   casters are measured against their own (unshadowed) references, which is not the same image.
//! - Scenes of the same class are merged conservatively: per setting the largest error and the
//!   largest relative cost over the scenes.

use crate::analysis::pareto_front;
use crate::grid::Setting;
use crate::measure::Measurement;
use renderer::{Fidelity, Method};
use serde::{Deserialize, Serialize};

/// The server's frontier schema version.
pub const FRONTIER_SCHEMA_VERSION: u32 = 1;

/// The reference configuration of `relative_cost`: ICS at this d, default mode.
pub const COST_REFERENCE_D: f32 = 1.0;

/// One point, field for field the server's `FrontierPoint`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrontierPoint {
    pub method: String,
    pub slice_distance: f32,
    pub subsamples: u32,
    pub relative_cost: f64,
    pub error_mad: f64,
}

/// One scene class, field for field the server's `Frontier`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frontier {
    pub schema_version: u32,
    pub scene_class: String,
    pub source: String,
    pub points: Vec<FrontierPoint>,
}

/// The server's name of a method.
pub fn server_method_name(m: Method) -> &'static str {
    match m {
        Method::Raycast => "raycast",
        Method::RaycastPhong => "raycast_phong",
        Method::Ics => "ics",
        Method::Scs => "scs",
        Method::PiIcs => "pi_ics",
        Method::PiScs => "pi_scs",
    }
}

/// Builds the frontier of each scene class. `classes` maps scene name → class; `excluded`
/// drops settings (the converged references, whose zero error is by construction).
pub fn build(
    ms: &[Measurement],
    classes: &[(String, String)],
    source: &str,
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
                let err = m.err_conv.mean_abs;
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
                    method: server_method_name(s.method).to_string(),
                    slice_distance: s.d,
                    subsamples: s.n + 1,
                    relative_cost: (rel * 1e4).round() / 1e4,
                    error_mad: (err * 1e6).round() / 1e6,
                }
            })
            .collect();
        // Most accurate first, as the server's `Frontier::pareto` orders them.
        points.reverse();
        if points.is_empty() {
            continue;
        }
        out.push(Frontier {
            schema_version: FRONTIER_SCHEMA_VERSION,
            scene_class: class.to_string(),
            source: format!("{source}; scenes: {}", scenes.join(", ")),
            points,
        });
    }
    out
}

/// The checks the server applies when it loads a frontier (`Frontier::validate`), so a file that
/// passes here also loads there.
pub fn validate(all: &[Frontier]) -> Result<(), String> {
    if all.is_empty() {
        return Err("no frontier".into());
    }
    for f in all {
        if f.schema_version != FRONTIER_SCHEMA_VERSION {
            return Err(format!(
                "{}: schema_version {}",
                f.scene_class, f.schema_version
            ));
        }
        if f.points.is_empty() {
            return Err(format!("{}: no points", f.scene_class));
        }
        for (i, p) in f.points.iter().enumerate() {
            let ok = p.slice_distance.is_finite()
                && p.slice_distance > 0.0
                && p.slice_distance <= 16.0
                && (1..=64).contains(&p.subsamples)
                && p.relative_cost.is_finite()
                && p.relative_cost > 0.0
                && p.error_mad.is_finite()
                && p.error_mad >= 0.0
                && ["raycast", "raycast_phong", "ics", "scs", "pi_ics", "pi_scs"]
                    .contains(&p.method.as_str());
            if !ok {
                return Err(format!("{} point {i} out of range: {p:?}", f.scene_class));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::analysis::tests::synth;

    #[test]
    fn frontier_is_pareto_in_server_schema() {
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
        let f = build(&ms, &classes, "test", &excl);
        assert_eq!(f.len(), 1);
        let f0 = &f[0];
        assert_eq!(f0.scene_class, "heart");
        // Merged (max over scenes): ics1 (1.0, 0.03), ics.5 (2.0, 0.01), scs1/1 (1.1, 0.008),
        // scs2/3 (1.0, 0.012). Front: scs2/3 (1.0, 0.012) → scs1/1 (1.1, 0.008); ICS d=1 ties
        // on cost with worse error, ICS 0.5 is dominated.
        let got: Vec<(&str, f32, u32)> = f0
            .points
            .iter()
            .map(|p| (p.method.as_str(), p.slice_distance, p.subsamples))
            .collect();
        assert_eq!(got, vec![("scs", 1.0, 2), ("scs", 2.0, 4)]);
        assert_eq!(f0.points[1].relative_cost, 1.0);
        assert!((f0.points[0].relative_cost - 1.1).abs() < 1e-9);
        validate(&f).unwrap();
        // Round trip through JSON with the server's field names.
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
            "error_mad",
        ] {
            assert!(json.contains(&format!("\"{key}\"")), "{key}");
        }
        let back: Vec<Frontier> = serde_json::from_str(&json).unwrap();
        assert_eq!(back, f);
    }

    #[test]
    fn validate_rejects_what_the_server_rejects() {
        let good = Frontier {
            schema_version: 1,
            scene_class: "x".into(),
            source: String::new(),
            points: vec![FrontierPoint {
                method: "ics".into(),
                slice_distance: 1.0,
                subsamples: 1,
                relative_cost: 1.0,
                error_mad: 0.0,
            }],
        };
        validate(std::slice::from_ref(&good)).unwrap();
        let mut bad = good.clone();
        bad.points[0].subsamples = 0;
        assert!(validate(&[bad]).is_err());
        let mut bad = good.clone();
        bad.points[0].method = "pi-scs".into();
        assert!(validate(&[bad]).is_err());
        let mut bad = good;
        bad.schema_version = 2;
        assert!(validate(&[bad]).is_err());
        assert!(validate(&[]).is_err());
    }
}
