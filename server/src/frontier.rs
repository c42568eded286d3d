//! The frontier the server was started with: the configured file, or the built-in one. The
//! schema, its checks and the Pareto set are the renderer's ([`renderer::frontier`]); this module
//! reads the file (bounded in size) and picks a stream's frontier by its scene preset.

use std::path::Path;

use thiserror::Error;

use crate::config::{TextFileError, read_bounded};
#[cfg(test)]
use renderer::{Method, metrics::ERROR_METRIC};

pub use renderer::frontier::{FRONTIER_SCHEMA_VERSION, Frontier, FrontierError, FrontierPoint};

/// Largest accepted frontier file: a frontier is a few dozen points, not megabytes.
pub const MAX_FRONTIER_FILE_BYTES: u64 = 1 << 20;

/// Why the configured frontier file was not loaded.
#[derive(Debug, Error)]
pub enum FrontierLoadError {
    #[error("frontier file: {0}")]
    File(#[from] TextFileError),
    #[error(transparent)]
    Invalid(#[from] FrontierError),
}

/// The built-in frontier, measured on this project's CI-class machine (see `server/README.md`).
const BUILTIN_FRONTIER_JSON: &str = include_str!("../config/frontier-default.json");

/// Loads a frontier file from disk, bounded in size.
pub fn load_all(path: &Path) -> Result<Vec<Frontier>, FrontierLoadError> {
    Ok(Frontier::parse_all(&read_bounded(
        path,
        MAX_FRONTIER_FILE_BYTES,
    )?)?)
}

/// The built-in measured defaults.
pub fn builtin() -> Vec<Frontier> {
    // The built-in file is part of the source and checked by a unit test; failing here would be
    // a build defect, not an input error.
    Frontier::parse_all(BUILTIN_FRONTIER_JSON).unwrap_or_default()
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
    pub fn load(file: Option<&Path>) -> Result<Frontiers, FrontierLoadError> {
        match file {
            Some(path) => Ok(Frontiers {
                all: load_all(path)?,
                source: format!("file {}", path.display()),
            }),
            None => {
                let all = builtin();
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

    /// The reference slice distance the errors of `preset`'s frontier were measured at.
    pub fn reference_slice_distance(&self, preset: &str) -> Option<f32> {
        Frontier::select(&self.all, preset).map(|f| f.reference_slice_distance)
    }
}

/// A synthetic frontier shaped like the measured one, for tests: for PI-SCS (n = 1) and ICS a
/// ladder of d from 0.25 to 4, PI-SCS dearer and twice as accurate; its Pareto points.
#[cfg(test)]
pub(crate) fn test_frontier() -> Vec<FrontierPoint> {
    let ladder = [0.25f32, 0.35, 0.5, 0.7, 1.0, 1.4, 2.0, 2.8, 4.0];
    // (method, n, cost × d, error / d)
    let methods = [
        (Method::PiScs, 1, 3.25, 0.002),
        (Method::Ics, 0, 2.0, 0.004),
    ];
    let points = ladder
        .iter()
        .enumerate()
        .flat_map(|(k, &d)| {
            methods.map(|(method, subsamples, cost, error)| FrontierPoint {
                method,
                slice_distance: d,
                subsamples,
                relative_cost: cost / f64::from(d),
                error_mad_covered: error * f64::from(d) + 0.0001 * k as f64,
            })
        })
        .collect();
    test_heart(points).pareto()
}

/// A heart-class frontier of `points` (reference d = 0.125), for tests.
#[cfg(test)]
pub(crate) fn test_heart(points: Vec<FrontierPoint>) -> Frontier {
    Frontier::new("heart", "test", 0.125, points)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn builtin_frontier_parses_and_is_valid() {
        let all = builtin();
        assert!(!all.is_empty(), "built-in frontier failed to parse");
        for f in &all {
            assert_eq!(f.schema_version, FRONTIER_SCHEMA_VERSION);
            assert_eq!(f.error_metric, ERROR_METRIC);
            f.validate().unwrap();
            assert!(
                f.pareto().len() >= 4,
                "{} has too few points",
                f.scene_class
            );
        }
    }

    #[test]
    fn a_file_too_large_or_missing_is_refused_by_name() {
        let dir = std::env::temp_dir().join(format!("frontier-load-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let big = dir.join("big.json");
        std::fs::write(&big, vec![b' '; MAX_FRONTIER_FILE_BYTES as usize + 1]).unwrap();
        assert!(matches!(load_all(&big), Err(FrontierLoadError::File(_))));
        assert!(matches!(
            load_all(&dir.join("missing.json")),
            Err(FrontierLoadError::File(_))
        ));
        let bad = dir.join("bad.json");
        std::fs::write(&bad, "[]").unwrap();
        assert!(matches!(
            load_all(&bad),
            Err(FrontierLoadError::Invalid(FrontierError::NoFrontier))
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
