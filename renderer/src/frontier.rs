//! The frontier: the measured speed/accuracy trade of the renderer's settings. The trade study
//! (the `tradeoff` binary) writes it; the server's controller chooses from it.
//!
//! The file is JSON, one frontier object or an array of them (one per scene class), each naming
//! its error measure and reference and holding the Pareto-optimal `(method, slice_distance,
//! subsamples)` points with their `relative_cost` and measured `error_mad_covered`. Schema 3
//! speaks the renderer's vocabulary (`subsamples` is the renderer's `n`) and the product's one
//! error measure, [`ERROR_METRIC`] (mean absolute difference over covered pixels), named in the
//! file with the slice distance of the reference it was measured against. Methods are written
//! in snake_case ([`Method::snake_name`], as the server's JSON API writes them) and read in
//! either spelling. Older schemas measured the error over all pixels, which cannot be turned
//! into the covered-pixel error without each view's coverage: they are refused with a message
//! that says how to regenerate the file.

use crate::Method;
use crate::metrics::ERROR_METRIC;
use crate::scene::{
    MAX_SLICE_DISTANCE, MAX_SUBSAMPLES, MIN_SLICE_DISTANCE, Settings, snake_case_method,
};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Version of the frontier file schema the trade study writes and the server reads.
pub const FRONTIER_SCHEMA_VERSION: u32 = 3;

/// How to make a current frontier file, for the messages that refuse an old one.
pub const REGENERATE_HINT: &str = "regenerate it with the trade study: \
     `cargo run --release -p renderer --bin tradeoff -- --out DIR` (writes DIR/frontier.json)";

/// One measured point of the speed/accuracy trade.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrontierPoint {
    #[serde(with = "snake_case_method")]
    pub method: Method,
    /// Slice distance in voxel units.
    pub slice_distance: f32,
    /// The renderer's `n` (0 for the methods that ignore it).
    pub subsamples: u32,
    /// Frame time relative to the study's reference configuration (dimensionless).
    pub relative_cost: f64,
    /// The product's error ([`ERROR_METRIC`]) against the converged reference of the family at
    /// the frontier's `reference_slice_distance`, mean over the study's views.
    pub error_mad_covered: f64,
}

impl FrontierPoint {
    pub fn settings(&self) -> Settings {
        Settings {
            method: self.method,
            slice_distance: self.slice_distance,
            subsamples: self.subsamples,
        }
    }
}

/// The Pareto-optimal points of one scene class, as the trade study writes them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Frontier {
    pub schema_version: u32,
    /// The scene preset the points were measured on (matched against the stream's preset).
    pub scene_class: String,
    /// Where the numbers come from (machine, command, date); free text.
    #[serde(default)]
    pub source: String,
    /// The error measure of `error_mad_covered`: must be [`ERROR_METRIC`].
    pub error_metric: String,
    /// Slice distance of the converged reference the errors were measured against (voxels);
    /// the server's audit renders its references at this `d`.
    pub reference_slice_distance: f32,
    pub points: Vec<FrontierPoint>,
}

/// Why a frontier was not accepted.
#[derive(Debug, Error)]
pub enum FrontierError {
    #[error("frontier JSON is invalid: {0}")]
    Json(#[from] serde_json::Error),
    #[error(
        "frontier schema_version {0} measured `error_mad` over all pixels; this server's error \
         is `{ERROR_METRIC}` (mean abs. difference over covered pixels, schema \
         {FRONTIER_SCHEMA_VERSION}), which cannot be computed from it; {REGENERATE_HINT}"
    )]
    AllPixelError(u32),
    #[error(
        "frontier schema_version {0} is not supported (this server reads \
         {FRONTIER_SCHEMA_VERSION}); {REGENERATE_HINT}"
    )]
    SchemaVersion(u32),
    #[error(
        "frontier for {scene_class:?} measured error {metric:?}; this server's error is \
         {ERROR_METRIC:?}; {REGENERATE_HINT}"
    )]
    ErrorMetric { scene_class: String, metric: String },
    #[error(
        "frontier for {scene_class:?}: reference_slice_distance {d} not in \
         [{MIN_SLICE_DISTANCE}, {MAX_SLICE_DISTANCE}]"
    )]
    ReferenceDistance { scene_class: String, d: f32 },
    #[error("frontier for {0:?} has no points")]
    Empty(String),
    #[error("frontier point {index} of {scene_class:?} is invalid: {reason}")]
    BadPoint {
        scene_class: String,
        index: usize,
        reason: String,
    },
    #[error("frontier file has no frontier")]
    NoFrontier,
}

impl Frontier {
    /// A frontier of the current schema and the product's error measure.
    pub fn new(
        scene_class: &str,
        source: &str,
        reference_slice_distance: f32,
        points: Vec<FrontierPoint>,
    ) -> Frontier {
        Frontier {
            schema_version: FRONTIER_SCHEMA_VERSION,
            scene_class: scene_class.to_owned(),
            source: source.to_owned(),
            error_metric: ERROR_METRIC.to_owned(),
            reference_slice_distance,
            points,
        }
    }

    /// Parses a frontier file: one frontier object, or an array of them (one per scene class).
    /// The schema version is read first, so that an old file is refused for what it is rather
    /// than for its field names.
    pub fn parse_all(json: &str) -> Result<Vec<Frontier>, FrontierError> {
        let values = match serde_json::from_str::<serde_json::Value>(json)? {
            serde_json::Value::Array(v) => v,
            one => vec![one],
        };
        if values.is_empty() {
            return Err(FrontierError::NoFrontier);
        }
        values
            .into_iter()
            .map(|v| {
                match v.get("schema_version").and_then(serde_json::Value::as_u64) {
                    Some(version @ (1 | 2)) => {
                        return Err(FrontierError::AllPixelError(version as u32));
                    }
                    Some(version) if version != u64::from(FRONTIER_SCHEMA_VERSION) => {
                        return Err(FrontierError::SchemaVersion(
                            u32::try_from(version).unwrap_or(u32::MAX),
                        ));
                    }
                    _ => {}
                }
                let f: Frontier = serde_json::from_value(v)?;
                f.validate()?;
                Ok(f)
            })
            .collect()
    }

    /// The frontier for `scene_class` from `all`, else the first one.
    pub fn select<'a>(all: &'a [Frontier], scene_class: &str) -> Option<&'a Frontier> {
        all.iter()
            .find(|f| f.scene_class == scene_class)
            .or_else(|| all.first())
    }

    /// Checks a current-schema frontier: its error measure, its reference and every point
    /// within the renderer's ranges.
    pub fn validate(&self) -> Result<(), FrontierError> {
        if self.schema_version != FRONTIER_SCHEMA_VERSION {
            return Err(FrontierError::SchemaVersion(self.schema_version));
        }
        if self.error_metric != ERROR_METRIC {
            return Err(FrontierError::ErrorMetric {
                scene_class: self.scene_class.clone(),
                metric: self.error_metric.clone(),
            });
        }
        let d = self.reference_slice_distance;
        if !(d.is_finite() && (MIN_SLICE_DISTANCE..=MAX_SLICE_DISTANCE).contains(&d)) {
            return Err(FrontierError::ReferenceDistance {
                scene_class: self.scene_class.clone(),
                d,
            });
        }
        if self.points.is_empty() {
            return Err(FrontierError::Empty(self.scene_class.clone()));
        }
        for (index, p) in self.points.iter().enumerate() {
            let d = p.slice_distance;
            let reason =
                if !(d.is_finite() && (MIN_SLICE_DISTANCE..=MAX_SLICE_DISTANCE).contains(&d)) {
                    Some(format!(
                        "slice_distance {d} not in [{MIN_SLICE_DISTANCE}, {MAX_SLICE_DISTANCE}]"
                    ))
                } else if p.subsamples > MAX_SUBSAMPLES {
                    Some(format!(
                        "subsamples {} not in [0, {MAX_SUBSAMPLES}]",
                        p.subsamples
                    ))
                } else if p.method.effective_subsamples(p.subsamples) != p.subsamples {
                    Some(format!(
                        "subsamples {} given for {}, which has none",
                        p.subsamples, p.method
                    ))
                } else if !(p.relative_cost.is_finite() && p.relative_cost > 0.0) {
                    Some(format!("relative_cost {} not positive", p.relative_cost))
                } else if !(p.error_mad_covered.is_finite() && p.error_mad_covered >= 0.0) {
                    Some(format!(
                        "error_mad_covered {} not non-negative",
                        p.error_mad_covered
                    ))
                } else {
                    None
                };
            if let Some(reason) = reason {
                return Err(FrontierError::BadPoint {
                    scene_class: self.scene_class.clone(),
                    index,
                    reason,
                });
            }
        }
        Ok(())
    }

    /// The Pareto-optimal subset, most accurate first (and so most expensive first): a point is
    /// dropped when another is both cheaper-or-equal and at least as accurate.
    pub fn pareto(&self) -> Vec<FrontierPoint> {
        let mut pts = self.points.clone();
        pts.sort_by(|a, b| {
            a.relative_cost
                .total_cmp(&b.relative_cost)
                .then(a.error_mad_covered.total_cmp(&b.error_mad_covered))
        });
        let mut kept: Vec<FrontierPoint> = Vec::new();
        for p in pts {
            if kept
                .last()
                .is_none_or(|k| p.error_mad_covered < k.error_mad_covered)
            {
                kept.push(p);
            }
        }
        kept.reverse();
        kept
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A schema-3 file of one class with the given points (JSON objects).
    fn file(class: &str, points: &[&str]) -> String {
        format!(
            r#"{{"schema_version":3,"scene_class":"{class}","error_metric":"mad-covered",
            "reference_slice_distance":0.125,"points":[{}]}}"#,
            points.join(",")
        )
    }

    #[test]
    fn the_committed_study_output_loads() {
        // `server demo --frontier docs/frontier.json` is what the READMEs suggest.
        let all = Frontier::parse_all(include_str!("../../docs/frontier.json")).unwrap();
        assert!(all.len() >= 4, "{} scene classes", all.len());
        for f in &all {
            assert_eq!(f.error_metric, ERROR_METRIC);
            assert!(f.pareto().len() >= 4, "{}", f.scene_class);
        }
    }

    #[test]
    fn older_schemas_are_refused_with_what_to_do() {
        // Files of schema 1 (the study's n + 1 sub-sample count) and 2: both measured the error
        // over all pixels.
        let v1 = r#"[{"schema_version":1,"scene_class":"heart","points":[
            {"method":"scs","slice_distance":2,"subsamples":3,"relative_cost":1,"error_mad":0.01}]}]"#;
        let v2 = r#"{"schema_version":2,"scene_class":"x","points":[
            {"method":"ics","slice_distance":1,"subsamples":0,"relative_cost":1,"error_mad":0.2}]}"#;
        for old in [v1, v2] {
            let e = Frontier::parse_all(old).unwrap_err();
            assert!(matches!(e, FrontierError::AllPixelError(1 | 2)), "{e}");
            let msg = e.to_string();
            for what in ["all pixels", "mad-covered", "covered pixels", "tradeoff"] {
                assert!(msg.contains(what), "{msg} lacks {what}");
            }
        }
        let point = r#"{"method":"ics","slice_distance":1,"subsamples":0,"relative_cost":1,"error_mad_covered":0.2}"#;
        let good = file("x", &[point]);
        let f = &Frontier::parse_all(&good).unwrap()[0];
        assert_eq!(f.reference_slice_distance, 0.125);
        assert_eq!(f.points[0].error_mad_covered, 0.2);
        let other_metric = good.replace("\"mad-covered\"", "\"mad\"");
        let e = Frontier::parse_all(&other_metric).unwrap_err();
        assert!(matches!(e, FrontierError::ErrorMetric { .. }), "{e}");
        let bad_ref = good.replace("0.125", "0");
        assert!(matches!(
            Frontier::parse_all(&bad_ref),
            Err(FrontierError::ReferenceDistance { .. })
        ));
        let no_metric = good.replace(r#""error_metric":"mad-covered","#, "");
        assert!(matches!(
            Frontier::parse_all(&no_metric),
            Err(FrontierError::Json(_))
        ));
    }

    #[test]
    fn frontier_rejects_bad_files() {
        assert!(matches!(
            Frontier::parse_all(&file("x", &[]).replace(":3,", ":4,")),
            Err(FrontierError::SchemaVersion(4))
        ));
        assert!(matches!(
            Frontier::parse_all(&file("x", &[])),
            Err(FrontierError::Empty(_))
        ));
        for bad in [
            r#"{"method":"scs","slice_distance":-1,"subsamples":2,"relative_cost":1,"error_mad_covered":0.1}"#,
            r#"{"method":"scs","slice_distance":9,"subsamples":2,"relative_cost":1,"error_mad_covered":0.1}"#,
            r#"{"method":"scs","slice_distance":1,"subsamples":17,"relative_cost":1,"error_mad_covered":0.1}"#,
            r#"{"method":"ics","slice_distance":1,"subsamples":2,"relative_cost":1,"error_mad_covered":0.1}"#,
            r#"{"method":"ics","slice_distance":1,"subsamples":0,"relative_cost":0,"error_mad_covered":0.1}"#,
            r#"{"method":"ics","slice_distance":1,"subsamples":0,"relative_cost":1,"error_mad_covered":-0.1}"#,
        ] {
            assert!(
                matches!(
                    Frontier::parse_all(&file("x", &[bad])),
                    Err(FrontierError::BadPoint { index: 0, .. })
                ),
                "{bad}"
            );
        }
        assert!(Frontier::parse_all("[]").is_err());
        assert!(Frontier::parse_all("not json").is_err());
        let two = format!(
            "[{}, {}]",
            file(
                "a",
                &[
                    r#"{"method":"ics","slice_distance":1,"subsamples":0,"relative_cost":1,"error_mad_covered":0.1}"#
                ]
            ),
            file(
                "b",
                &[
                    r#"{"method":"scs","slice_distance":1,"subsamples":1,"relative_cost":1,"error_mad_covered":0.1}"#
                ]
            )
        );
        let all = Frontier::parse_all(&two).unwrap();
        assert_eq!(Frontier::select(&all, "b").unwrap().scene_class, "b");
        assert_eq!(Frontier::select(&all, "zzz").unwrap().scene_class, "a");
    }

    #[test]
    fn pareto_drops_dominated_points() {
        let mut points = Vec::new();
        for (k, &d) in [0.25f32, 0.5, 1.0, 2.0, 4.0].iter().enumerate() {
            for (method, n, c, e) in [
                (Method::PiScs, 1, 3.25, 0.002),
                (Method::Ics, 0, 2.0, 0.004),
            ] {
                points.push(FrontierPoint {
                    method,
                    slice_distance: d,
                    subsamples: n,
                    relative_cost: c / f64::from(d),
                    error_mad_covered: e * f64::from(d) + 0.0001 * k as f64,
                });
            }
        }
        // Dearer and less accurate than many others.
        points.push(FrontierPoint {
            method: Method::Raycast,
            slice_distance: 0.5,
            subsamples: 0,
            relative_cost: 100.0,
            error_mad_covered: 0.5,
        });
        let f = Frontier::new("heart", "test", 0.125, points);
        let p = f.pareto();
        // Every kept point is strictly cheaper and strictly less accurate than the one before.
        for w in p.windows(2) {
            assert!(w[1].relative_cost > 0.0);
            assert!(w[1].relative_cost <= w[0].relative_cost);
            assert!(w[1].error_mad_covered > w[0].error_mad_covered);
        }
        assert!(p.len() < f.points.len());
    }
}
