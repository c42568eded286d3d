//! The frontier: the measured speed/accuracy trade of the renderer's settings, as the trade study
//! (`renderer`'s `tradeoff` binary) writes it and the controller chooses from.
//!
//! The file is JSON, one frontier object or an array of them (one per scene class); its schema is
//! in `server/README.md`. Schema 2 speaks the renderer's vocabulary: `subsamples` is the
//! renderer's `n`. Schema 1 files (where `subsamples` counted the tissue samples of a slab,
//! `n + 1`, and 1 for the methods without subsamples) are converted once, when read.

use std::path::Path;

use renderer::Method;
use renderer::scene::{MAX_SLICE_DISTANCE, MAX_SUBSAMPLES, MIN_SLICE_DISTANCE};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::config::{FileError, read_bounded};
use crate::scene::{Settings, method_json};

/// Version of the frontier file schema this server writes and reads natively.
pub const FRONTIER_SCHEMA_VERSION: u32 = 2;

/// The oldest schema version still read (converted to [`FRONTIER_SCHEMA_VERSION`] on load).
pub const OLDEST_FRONTIER_SCHEMA_VERSION: u32 = 1;

/// Largest accepted frontier file: a frontier is a few dozen points, not megabytes.
pub const MAX_FRONTIER_FILE_BYTES: u64 = 1 << 20;

/// One measured point of the speed/accuracy trade.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrontierPoint {
    #[serde(with = "method_json")]
    pub method: Method,
    /// Slice distance in voxel units.
    pub slice_distance: f32,
    /// The renderer's `n` (0 for the methods that ignore it).
    pub subsamples: u32,
    /// Frame time relative to the study's reference configuration (dimensionless).
    pub relative_cost: f64,
    /// Mean absolute difference to the reference render (linear RGB, 0..1).
    pub error_mad: f64,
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
pub struct Frontier {
    pub schema_version: u32,
    /// The scene preset the points were measured on (matched against the stream's preset).
    pub scene_class: String,
    /// Where the numbers come from (machine, command, date); free text.
    #[serde(default)]
    pub source: String,
    pub points: Vec<FrontierPoint>,
}

/// Why a frontier file was not accepted.
#[derive(Debug, Error)]
pub enum FrontierError {
    #[error("frontier file: {0}")]
    File(#[from] FileError),
    #[error("frontier JSON is invalid: {0}")]
    Json(#[from] serde_json::Error),
    #[error(
        "frontier schema_version {0} is not supported (this server reads \
         {OLDEST_FRONTIER_SCHEMA_VERSION} to {FRONTIER_SCHEMA_VERSION})"
    )]
    SchemaVersion(u32),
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

#[derive(Deserialize)]
#[serde(untagged)]
enum FrontierFile {
    One(Frontier),
    Many(Vec<Frontier>),
}

/// The built-in frontier, measured on this project's CI-class machine (see `server/README.md`).
const BUILTIN_FRONTIER_JSON: &str = include_str!("../config/frontier-default.json");

impl Frontier {
    /// Parses a frontier file: one frontier object, or an array of them (one per scene class).
    /// Older schemas come back converted to the current one.
    pub fn parse_all(json: &str) -> Result<Vec<Frontier>, FrontierError> {
        let mut all = match serde_json::from_str::<FrontierFile>(json)? {
            FrontierFile::One(f) => vec![f],
            FrontierFile::Many(v) => v,
        };
        if all.is_empty() {
            return Err(FrontierError::NoFrontier);
        }
        for f in &mut all {
            f.upgrade()?;
            f.validate()?;
        }
        Ok(all)
    }

    /// Loads a frontier file from disk, bounded in size.
    pub fn load_all(path: &Path) -> Result<Vec<Frontier>, FrontierError> {
        Frontier::parse_all(&read_bounded(path, MAX_FRONTIER_FILE_BYTES)?)
    }

    /// The built-in measured defaults.
    pub fn builtin() -> Vec<Frontier> {
        // The built-in file is part of the source and checked by a unit test; failing here
        // would be a build defect, not an input error.
        Frontier::parse_all(BUILTIN_FRONTIER_JSON).unwrap_or_default()
    }

    /// The frontier for `scene_class` from `all`, else the first one.
    pub fn select<'a>(all: &'a [Frontier], scene_class: &str) -> Option<&'a Frontier> {
        all.iter()
            .find(|f| f.scene_class == scene_class)
            .or_else(|| all.first())
    }

    /// Converts an older schema in place: schema 1 counted `n + 1` tissue samples per slab
    /// for SCS / PI-SCS and 1 for every other method.
    fn upgrade(&mut self) -> Result<(), FrontierError> {
        match self.schema_version {
            FRONTIER_SCHEMA_VERSION => Ok(()),
            1 => {
                for (index, p) in self.points.iter_mut().enumerate() {
                    if !(1..=MAX_SUBSAMPLES + 1).contains(&p.subsamples) {
                        return Err(FrontierError::BadPoint {
                            scene_class: self.scene_class.clone(),
                            index,
                            reason: format!(
                                "schema 1 subsamples {} not in [1, {}]",
                                p.subsamples,
                                MAX_SUBSAMPLES + 1
                            ),
                        });
                    }
                    p.subsamples = p.method.effective_subsamples(p.subsamples - 1);
                }
                self.schema_version = FRONTIER_SCHEMA_VERSION;
                Ok(())
            }
            v => Err(FrontierError::SchemaVersion(v)),
        }
    }

    /// Checks a current-schema frontier: every point within the renderer's ranges.
    pub fn validate(&self) -> Result<(), FrontierError> {
        if self.schema_version != FRONTIER_SCHEMA_VERSION {
            return Err(FrontierError::SchemaVersion(self.schema_version));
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
                } else if !(p.error_mad.is_finite() && p.error_mad >= 0.0) {
                    Some(format!("error_mad {} not non-negative", p.error_mad))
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
                .then(a.error_mad.total_cmp(&b.error_mad))
        });
        let mut kept: Vec<FrontierPoint> = Vec::new();
        for p in pts {
            if kept.last().is_none_or(|k| p.error_mad < k.error_mad) {
                kept.push(p);
            }
        }
        kept.reverse();
        kept
    }
}

/// The frontiers the server was started with and where they came from.
#[derive(Debug, Clone)]
pub struct Frontiers {
    pub all: Vec<Frontier>,
    /// "file PATH" or "built-in (…)", for the status page.
    pub source: String,
}

impl Frontiers {
    /// The configured frontier file, or the built-in one.
    pub fn load(file: Option<&Path>) -> Result<Frontiers, FrontierError> {
        match file {
            Some(path) => Ok(Frontiers {
                all: Frontier::load_all(path)?,
                source: format!("file {}", path.display()),
            }),
            None => {
                let all = Frontier::builtin();
                let source = all
                    .first()
                    .map(|f| format!("built-in ({})", f.source))
                    .unwrap_or_else(|| "built-in".into());
                Ok(Frontiers { all, source })
            }
        }
    }

    /// The Pareto points a stream showing `preset` chooses from, most accurate first.
    pub fn points_for(&self, preset: &str) -> Vec<FrontierPoint> {
        Frontier::select(&self.all, preset).map_or_else(Vec::new, Frontier::pareto)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_frontier_parses_and_is_valid() {
        let all = Frontier::builtin();
        assert!(!all.is_empty(), "built-in frontier failed to parse");
        for f in &all {
            assert_eq!(f.schema_version, FRONTIER_SCHEMA_VERSION);
            f.validate().unwrap();
            assert!(
                f.pareto().len() >= 4,
                "{} has too few points",
                f.scene_class
            );
        }
    }

    #[test]
    fn the_studys_committed_schema_1_file_is_converted() {
        // Written by `tradeoff` before schema 2: subsamples there are n + 1.
        let all = Frontier::parse_all(include_str!("../../docs/frontier.json")).unwrap();
        assert!(!all.is_empty());
        for f in &all {
            assert_eq!(f.schema_version, FRONTIER_SCHEMA_VERSION);
            for p in &f.points {
                if matches!(p.method, Method::Ics | Method::PiIcs) {
                    assert_eq!(p.subsamples, 0, "{p:?}");
                }
            }
        }
    }

    #[test]
    fn schema_1_subsamples_become_the_renderers_n() {
        let v1 = r#"{"schema_version":1,"scene_class":"x","points":[
            {"method":"pi_scs","slice_distance":1,"subsamples":3,"relative_cost":2,"error_mad":0.1},
            {"method":"ics","slice_distance":1,"subsamples":1,"relative_cost":1,"error_mad":0.2}]}"#;
        let v2 = r#"{"schema_version":2,"scene_class":"x","points":[
            {"method":"pi-scs","slice_distance":1,"subsamples":2,"relative_cost":2,"error_mad":0.1},
            {"method":"ics","slice_distance":1,"subsamples":0,"relative_cost":1,"error_mad":0.2}]}"#;
        let a = Frontier::parse_all(v1).unwrap();
        let b = Frontier::parse_all(v2).unwrap();
        assert_eq!(a, b);
        assert_eq!(a[0].points[0].settings().subsamples, 2);
        // Schema 1 never had 0 samples per slab.
        let zero = v1.replace("\"subsamples\":1", "\"subsamples\":0");
        assert!(matches!(
            Frontier::parse_all(&zero),
            Err(FrontierError::BadPoint { index: 1, .. })
        ));
    }

    #[test]
    fn frontier_rejects_bad_files() {
        assert!(matches!(
            Frontier::parse_all(r#"{"schema_version":3,"scene_class":"x","points":[]}"#),
            Err(FrontierError::SchemaVersion(3))
        ));
        assert!(matches!(
            Frontier::parse_all(r#"{"schema_version":2,"scene_class":"x","points":[]}"#),
            Err(FrontierError::Empty(_))
        ));
        for bad in [
            r#"{"method":"scs","slice_distance":-1,"subsamples":2,"relative_cost":1,"error_mad":0.1}"#,
            r#"{"method":"scs","slice_distance":9,"subsamples":2,"relative_cost":1,"error_mad":0.1}"#,
            r#"{"method":"scs","slice_distance":1,"subsamples":17,"relative_cost":1,"error_mad":0.1}"#,
            r#"{"method":"ics","slice_distance":1,"subsamples":2,"relative_cost":1,"error_mad":0.1}"#,
            r#"{"method":"ics","slice_distance":1,"subsamples":0,"relative_cost":0,"error_mad":0.1}"#,
        ] {
            let file = format!(r#"{{"schema_version":2,"scene_class":"x","points":[{bad}]}}"#);
            assert!(
                matches!(
                    Frontier::parse_all(&file),
                    Err(FrontierError::BadPoint { index: 0, .. })
                ),
                "{bad}"
            );
        }
        assert!(Frontier::parse_all("[]").is_err());
        assert!(Frontier::parse_all("not json").is_err());
        let two = r#"[{"schema_version":2,"scene_class":"a","points":[
            {"method":"ics","slice_distance":1,"subsamples":0,"relative_cost":1,"error_mad":0.1}]},
            {"schema_version":2,"scene_class":"b","points":[
            {"method":"scs","slice_distance":1,"subsamples":1,"relative_cost":1,"error_mad":0.1}]}]"#;
        let all = Frontier::parse_all(two).unwrap();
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
                    error_mad: e * f64::from(d) + 0.0001 * k as f64,
                });
            }
        }
        // Dearer and less accurate than many others.
        points.push(FrontierPoint {
            method: Method::Raycast,
            slice_distance: 0.5,
            subsamples: 0,
            relative_cost: 100.0,
            error_mad: 0.5,
        });
        let f = Frontier {
            schema_version: FRONTIER_SCHEMA_VERSION,
            scene_class: "heart".into(),
            source: "test".into(),
            points,
        };
        let p = f.pareto();
        // Every kept point is strictly cheaper and strictly less accurate than the one before.
        for w in p.windows(2) {
            assert!(w[1].relative_cost > 0.0);
            assert!(w[1].relative_cost <= w[0].relative_cost);
            assert!(w[1].error_mad > w[0].error_mad);
        }
        assert!(p.len() < f.points.len());
    }
}
