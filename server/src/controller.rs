//! The slice-distance controller: the measured speed/accuracy trade (the *frontier*), the online
//! cost model, and the per-frame choice of method, slice distance and sub-samples.
//!
//! Pure logic: no clock, no I/O besides loading a frontier file, no renderer. The render loop
//! tells it the deadline and the workload shape before a frame ([`Controller::decide`]) and the
//! time the frame really took afterwards ([`Controller::observe`]); tests drive it on a virtual
//! clock with a synthetic cost model.
//!
//! How a decision is made:
//! 1. Candidates are the frontier's Pareto points that satisfy the user's constraints (method
//!    fixed or automatic, minimum accuracy = largest acceptable error, which bounds `d`).
//! 2. The cost model predicts each candidate's frame time: `t ≈ a + b·S·P + c·S·P·k`, where `S`
//!    is the number of slices (volume diagonal / d), `P` the pixel count and `k` the method's
//!    light-sample factor (SCS: n sub-samples; ICS: 1; ray casting: 0). `a, b, c` are fitted by
//!    recursive least squares with forgetting on every frame actually rendered.
//! 3. The budget is `D · (1 − headroom) · share`, `D = min(inter-arrival period, latency budget)`
//!    and `share` the stream's fair share of the render thread.
//! 4. Hysteresis: the current point is kept while it is predicted to fit; a cheaper point is
//!    taken at once when it does not (or after two measured misses in a row); a more accurate
//!    point only after it has been predicted to fit with an extra margin for `upgrade_patience`
//!    consecutive frames. An upgrade that has to be undone soon doubles that patience.
//!
//! Every decision is kept (a bounded ring) with the reason in words.

use std::collections::VecDeque;
use std::path::Path;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::params::{Method, MethodChoice, Settings};

/// Version of the frontier file schema this server reads (documented in `server/README.md`).
pub const FRONTIER_SCHEMA_VERSION: u32 = 1;

/// Largest accepted frontier file: a frontier is a few dozen points, not megabytes.
pub const MAX_FRONTIER_FILE_BYTES: u64 = 1 << 20;

/// Largest slice distance the controller will ever choose, in voxels (the renderer's bound).
pub const MAX_SLICE_DISTANCE: f32 = 8.0;

/// Largest `subsamples` accepted from a frontier file: tissue samples per slab, the renderer's
/// `n ≤ 16` extra samples plus the slab's own.
pub const MAX_SUBSAMPLES: u32 = 17;

/// One measured point of the speed/accuracy trade.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrontierPoint {
    pub method: Method,
    /// Slice distance in voxel units.
    pub slice_distance: f32,
    /// Tissue samples per slab: `n + 1` for SCS / PI-SCS (renderer `Scene::subsamples = n`),
    /// 1 for the other methods.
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
    #[error("cannot read frontier file {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("frontier file is {0} bytes, more than the {MAX_FRONTIER_FILE_BYTES} accepted")]
    TooLarge(u64),
    #[error("frontier JSON is invalid: {0}")]
    Json(#[from] serde_json::Error),
    #[error(
        "frontier schema_version {0} is not supported (this server reads {FRONTIER_SCHEMA_VERSION})"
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
    pub fn parse_all(json: &str) -> Result<Vec<Frontier>, FrontierError> {
        let all = match serde_json::from_str::<FrontierFile>(json)? {
            FrontierFile::One(f) => vec![f],
            FrontierFile::Many(v) => v,
        };
        if all.is_empty() {
            return Err(FrontierError::NoFrontier);
        }
        for f in &all {
            f.validate()?;
        }
        Ok(all)
    }

    /// Loads a frontier file from disk, bounded in size.
    pub fn load_all(path: &Path) -> Result<Vec<Frontier>, FrontierError> {
        let io = |source| FrontierError::Io {
            path: path.display().to_string(),
            source,
        };
        let len = std::fs::metadata(path).map_err(io)?.len();
        if len > MAX_FRONTIER_FILE_BYTES {
            return Err(FrontierError::TooLarge(len));
        }
        let text = std::fs::read_to_string(path).map_err(io)?;
        Frontier::parse_all(&text)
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

    pub fn validate(&self) -> Result<(), FrontierError> {
        if self.schema_version != FRONTIER_SCHEMA_VERSION {
            return Err(FrontierError::SchemaVersion(self.schema_version));
        }
        if self.points.is_empty() {
            return Err(FrontierError::Empty(self.scene_class.clone()));
        }
        for (index, p) in self.points.iter().enumerate() {
            let reason = if !(p.slice_distance.is_finite()
                && p.slice_distance > 0.0
                && p.slice_distance <= MAX_SLICE_DISTANCE)
            {
                Some(format!(
                    "slice_distance {} not in (0, {MAX_SLICE_DISTANCE}]",
                    p.slice_distance
                ))
            } else if p.subsamples == 0 || p.subsamples > MAX_SUBSAMPLES {
                Some(format!(
                    "subsamples {} not in [1, {MAX_SUBSAMPLES}]",
                    p.subsamples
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

/// What a frame costs besides its settings: the volume's size and the image's size.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WorkloadShape {
    pub dims: [u32; 3],
    pub pixels: u64,
}

/// Light-sample work factor of a method per slice and pixel (see the module comment).
fn light_factor(s: &Settings) -> f64 {
    let base = match s.method {
        Method::Raycast | Method::RaycastPhong => 0.0,
        Method::Ics | Method::PiIcs => 1.0,
        Method::Scs | Method::PiScs => f64::from(s.subsamples.max(1)),
    };
    // Pre-integration adds a table lookup per sample and light sample.
    if s.method.pre_integrated() {
        base + 0.25
    } else {
        base
    }
}

/// Number of slices a frame with slice distance `d` takes through a volume (its diagonal).
pub fn slice_count(dims: [u32; 3], d: f32) -> f64 {
    let diag = dims
        .iter()
        .map(|&x| f64::from(x) * f64::from(x))
        .sum::<f64>()
        .sqrt();
    (diag / f64::from(d.max(1e-3))).ceil().max(1.0)
}

/// The cost model's regressors `[1, S·P, S·P·k]`, slice-pixels in millions.
pub fn cost_features(s: &Settings, shape: &WorkloadShape) -> [f64; 3] {
    let sp = slice_count(shape.dims, s.slice_distance) * shape.pixels as f64 * 1e-6;
    [1.0, sp, sp * light_factor(s)]
}

/// Typical frame-time noise (scheduling, caches) the cost model assumes: 1 ms.
pub const COST_NOISE_S: f64 = 1e-3;

/// Online linear cost model fitted by recursive least squares with exponential forgetting.
///
/// The covariance is capped at its prior size so that a long run at one operating point (no
/// excitation in the other directions) cannot wind it up.
#[derive(Debug, Clone, Serialize)]
pub struct CostModel {
    /// `[a (s), b (s per million slice-pixels), c (s per million light samples)]`. Not
    /// constrained to be positive (that would bias the least-squares fit); predictions are.
    pub theta: [f64; 3],
    p: [[f64; 3]; 3],
    p_trace_cap: f64,
    lambda: f64,
    pub updates: u64,
}

impl CostModel {
    /// `prior` is the starting guess; its standard deviation is twice its own size, in units
    /// of [`COST_NOISE_S`] (RLS's covariance is relative to the measurement noise), so a few
    /// frames outweigh it.
    pub fn new(prior: [f64; 3], forgetting: f64) -> Self {
        let mut p = [[0.0; 3]; 3];
        for (i, row) in p.iter_mut().enumerate() {
            let s = (2.0 * prior[i]).abs().max(1e-4) / COST_NOISE_S;
            row[i] = s * s;
        }
        let p_trace_cap = p[0][0] + p[1][1] + p[2][2];
        CostModel {
            theta: prior,
            p,
            p_trace_cap,
            lambda: forgetting.clamp(0.5, 1.0),
            updates: 0,
        }
    }

    pub fn predict_features(&self, phi: &[f64; 3]) -> f64 {
        let t: f64 = (0..3).map(|i| self.theta[i] * phi[i]).sum();
        t.max(1e-6)
    }

    pub fn predict(&self, s: &Settings, shape: &WorkloadShape) -> f64 {
        self.predict_features(&cost_features(s, shape))
    }

    /// One RLS step with the measured frame time `y` (seconds).
    pub fn update(&mut self, phi: &[f64; 3], y: f64) {
        if !(y.is_finite() && y >= 0.0) {
            return;
        }
        let p_phi: [f64; 3] = std::array::from_fn(|i| (0..3).map(|j| self.p[i][j] * phi[j]).sum());
        let denom = self.lambda + (0..3).map(|i| phi[i] * p_phi[i]).sum::<f64>();
        if !(denom.is_finite() && denom > 0.0) {
            return;
        }
        let k: [f64; 3] = std::array::from_fn(|i| p_phi[i] / denom);
        let err = y - (0..3).map(|i| self.theta[i] * phi[i]).sum::<f64>();
        for (t, ki) in self.theta.iter_mut().zip(&k) {
            *t += ki * err;
        }
        // P = (P − k·(Pφ)ᵀ) / λ   (P symmetric, so φᵀP = (Pφ)ᵀ)
        for (row, ki) in self.p.iter_mut().zip(&k) {
            for (pij, pj) in row.iter_mut().zip(&p_phi) {
                *pij = (*pij - ki * pj) / self.lambda;
            }
        }
        let tr = self.p[0][0] + self.p[1][1] + self.p[2][2];
        if tr > self.p_trace_cap {
            let s = self.p_trace_cap / tr;
            self.p.iter_mut().flatten().for_each(|v| *v *= s);
        }
        self.updates += 1;
    }
}

/// Tuning of the controller. Every field is a config-file key and a flag of `server serve`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ControllerConfig {
    /// Fraction of the deadline kept free for what the model does not predict.
    pub headroom: f64,
    /// Extra fraction a more accurate point must fit by before the controller moves up.
    pub upgrade_margin: f64,
    /// Consecutive frames a more accurate point must fit before the controller moves up.
    pub upgrade_patience: u32,
    /// Upper bound of the patience after failed upgrades doubled it.
    pub max_upgrade_patience: u32,
    /// RLS forgetting factor of the cost model, in [0.5, 1]; lower follows changes faster.
    pub forgetting: f64,
    /// Starting guess of the cost model `[a, b, c]` (see the module comment).
    pub cost_prior: [f64; 3],
    /// Smallest slice distance the controller may choose (voxels).
    pub min_slice_distance: f32,
    /// Largest slice distance the controller may choose (voxels).
    pub max_slice_distance: f32,
    /// Decisions kept per stream for the statistics API.
    pub decisions_kept: usize,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        ControllerConfig {
            headroom: 0.15,
            upgrade_margin: 0.10,
            upgrade_patience: 3,
            max_upgrade_patience: 48,
            forgetting: 0.85,
            cost_prior: DEFAULT_COST_PRIOR,
            min_slice_distance: 0.1,
            max_slice_distance: MAX_SLICE_DISTANCE,
            decisions_kept: 256,
        }
    }
}

/// Cost-model prior `[a, b, c]`, from the renderer's CPU path on the 2-core CI VM: ICS at
/// d = 6 took 60 ms for 96³ at 128² (0.46 M slice-pixels) and 342 ms for 128³ at 256²
/// (2.4 M), i.e. b + c ≈ 0.13 s per million slice-pixels (see `server/README.md`). The model
/// re-fits itself within a few frames, so another machine only changes the first frames.
pub const DEFAULT_COST_PRIOR: [f64; 3] = [0.004, 0.065, 0.065];

/// What the render loop knows before a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameRequest {
    /// `D = min(inter-arrival period, latency budget)`, seconds.
    pub deadline_s: f64,
    /// This stream's share of the render thread, in (0, 1] (1 / active streams).
    pub share: f64,
    pub shape: WorkloadShape,
    pub method: MethodChoice,
    pub max_error_mad: Option<f64>,
}

/// One decision, as shown on the dashboard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    pub frame: u64,
    pub chosen: Settings,
    pub predicted_s: f64,
    pub deadline_s: f64,
    pub budget_s: f64,
    /// Frontier error of the chosen point.
    pub error_mad: f64,
    /// Whether the settings differ from the previous frame's.
    pub changed: bool,
    pub reason: String,
}

/// The per-stream controller.
#[derive(Debug, Clone)]
pub struct Controller {
    cfg: ControllerConfig,
    /// Pareto points, most accurate first.
    points: Vec<FrontierPoint>,
    pub model: CostModel,
    current: Option<usize>,
    upgrade_streak: u32,
    patience: u32,
    frame: u64,
    last_upgrade_frame: Option<u64>,
    stable_since: u64,
    consecutive_misses: u32,
    decisions: VecDeque<Decision>,
    changes: u64,
}

fn ms(s: f64) -> String {
    format!("{:.1} ms", s * 1e3)
}

impl Controller {
    pub fn new(cfg: ControllerConfig, frontier: &Frontier) -> Self {
        let model = CostModel::new(cfg.cost_prior, cfg.forgetting);
        let patience = cfg.upgrade_patience.max(1);
        Controller {
            points: frontier.pareto(),
            model,
            current: None,
            upgrade_streak: 0,
            patience,
            frame: 0,
            last_upgrade_frame: None,
            stable_since: 0,
            consecutive_misses: 0,
            decisions: VecDeque::new(),
            changes: 0,
            cfg,
        }
    }

    pub fn config(&self) -> &ControllerConfig {
        &self.cfg
    }

    /// The Pareto points in use, most accurate first.
    pub fn points(&self) -> &[FrontierPoint] {
        &self.points
    }

    /// Replaces the frontier (a new file, or another scene class); the cost model is kept.
    pub fn set_frontier(&mut self, frontier: &Frontier) {
        let cur = self.current.map(|i| self.points[i]);
        self.points = frontier.pareto();
        self.current = cur.and_then(|c| self.points.iter().position(|p| *p == c));
    }

    pub fn current(&self) -> Option<FrontierPoint> {
        self.current.map(|i| self.points[i])
    }

    /// How many times the settings changed since the start.
    pub fn changes(&self) -> u64 {
        self.changes
    }

    pub fn decisions(&self) -> impl Iterator<Item = &Decision> {
        self.decisions.iter()
    }

    fn allowed(&self, req: &FrameRequest, p: &FrontierPoint) -> bool {
        let method_ok = match req.method {
            MethodChoice::Auto => true,
            MethodChoice::Fixed(m) => p.method == m,
        };
        let d_ok = p.slice_distance >= self.cfg.min_slice_distance
            && p.slice_distance <= self.cfg.max_slice_distance;
        let acc_ok = req.max_error_mad.is_none_or(|e| p.error_mad <= e);
        method_ok && d_ok && acc_ok
    }

    /// Chooses the settings of the next frame.
    pub fn decide(&mut self, req: &FrameRequest) -> Decision {
        self.frame += 1;
        let deadline = if req.deadline_s.is_finite() && req.deadline_s > 0.0 {
            req.deadline_s
        } else {
            1.0
        };
        let share = if req.share.is_finite() {
            req.share.clamp(1e-3, 1.0)
        } else {
            1.0
        };
        let budget = deadline * (1.0 - self.cfg.headroom.clamp(0.0, 0.9)) * share;
        let upgrade_budget = budget * (1.0 - self.cfg.upgrade_margin.clamp(0.0, 0.9));

        let mut allowed: Vec<usize> = (0..self.points.len())
            .filter(|&i| self.allowed(req, &self.points[i]))
            .collect();
        let mut note = String::new();
        if allowed.is_empty() {
            // The constraints exclude everything (e.g. a fixed method with no point as accurate
            // as asked): keep the method constraint, drop the accuracy bound, say so.
            let relaxed = FrameRequest {
                max_error_mad: None,
                ..*req
            };
            allowed = (0..self.points.len())
                .filter(|&i| self.allowed(&relaxed, &self.points[i]))
                .collect();
            note = "; no point meets the minimum accuracy with this method, bound ignored".into();
        }
        if allowed.is_empty() {
            allowed = (0..self.points.len()).collect();
            note = "; no frontier point for this method, using all methods".into();
        }
        let pred = |i: usize| self.model.predict(&self.points[i].settings(), &req.shape);
        // `allowed` is most accurate first; the first that fits is the best choice.
        let best_fit = allowed.iter().copied().find(|&i| pred(i) <= budget);
        let best_upgrade = allowed.iter().copied().find(|&i| pred(i) <= upgrade_budget);
        let cheapest = *allowed.last().unwrap_or(&0);

        let prev = self.current;
        let (choice, reason) = match self.current {
            None => match best_fit {
                Some(i) => (
                    i,
                    format!(
                        "initial: most accurate point predicted to fit ({} ≤ budget {})",
                        ms(pred(i)),
                        ms(budget)
                    ),
                ),
                None => (
                    cheapest,
                    format!(
                        "initial: nothing fits, cheapest allowed point predicted {} > budget {}",
                        ms(pred(cheapest)),
                        ms(budget)
                    ),
                ),
            },
            Some(c) if !allowed.contains(&c) => {
                let i = best_fit.unwrap_or(cheapest);
                (
                    i,
                    format!(
                        "constraints changed: {} no longer allowed; {} predicted {}",
                        self.points[c].settings(),
                        self.points[i].settings(),
                        ms(pred(i))
                    ),
                )
            }
            Some(c) if pred(c) > budget || self.consecutive_misses >= 2 => {
                let why = if pred(c) > budget {
                    format!("predicted {} > budget {}", ms(pred(c)), ms(budget))
                } else {
                    format!("{} measured misses in a row", self.consecutive_misses)
                };
                // Must go down: the most accurate cheaper point that fits, else the cheapest.
                let pos = allowed.iter().position(|&i| i == c).unwrap_or(0);
                let cheaper = &allowed[(pos + 1).min(allowed.len())..];
                match cheaper.iter().copied().find(|&i| pred(i) <= budget) {
                    Some(i) => (
                        i,
                        format!(
                            "downgrade: {why}; {} predicted {} is the most accurate that fits",
                            self.points[i].settings(),
                            ms(pred(i))
                        ),
                    ),
                    None if c != cheapest => (
                        cheapest,
                        format!(
                            "downgrade: {why}; nothing fits, cheapest allowed point predicted {}",
                            ms(pred(cheapest))
                        ),
                    ),
                    None => (
                        c,
                        format!(
                            "hold at cheapest allowed point: {why}; the deadline cannot be met within the minimum accuracy"
                        ),
                    ),
                }
            }
            Some(c) => match best_upgrade {
                Some(u) if u < c => {
                    self.upgrade_streak += 1;
                    if self.upgrade_streak >= self.patience {
                        (
                            u,
                            format!(
                                "upgrade after {} frames: {} predicted {} ≤ {} (budget {} less margin)",
                                self.upgrade_streak,
                                self.points[u].settings(),
                                ms(pred(u)),
                                ms(upgrade_budget),
                                ms(budget)
                            ),
                        )
                    } else {
                        (
                            c,
                            format!(
                                "hold: {} predicted {} ≤ budget {}; a more accurate point fits ({}/{} frames)",
                                self.points[c].settings(),
                                ms(pred(c)),
                                ms(budget),
                                self.upgrade_streak,
                                self.patience
                            ),
                        )
                    }
                }
                _ => {
                    self.upgrade_streak = 0;
                    (
                        c,
                        format!(
                            "hold: {} predicted {} ≤ budget {}",
                            self.points[c].settings(),
                            ms(pred(c)),
                            ms(budget)
                        ),
                    )
                }
            },
        };

        let changed = prev.is_some_and(|p| p != choice);
        if changed {
            self.changes += 1;
            self.upgrade_streak = 0;
            self.consecutive_misses = 0;
            let is_upgrade = prev.is_some_and(|p| choice < p);
            if is_upgrade {
                self.last_upgrade_frame = Some(self.frame);
            } else if let Some(u) = self.last_upgrade_frame
                && self.frame - u <= 20
            {
                // The last upgrade did not hold: wait longer before trying again.
                self.patience = (self.patience * 2).min(self.cfg.max_upgrade_patience.max(1));
                self.last_upgrade_frame = None;
            }
            self.stable_since = self.frame;
        } else if self.frame - self.stable_since > 200 {
            self.patience = self.cfg.upgrade_patience.max(1);
        }
        self.current = Some(choice);
        let p = self.points[choice];
        let decision = Decision {
            frame: self.frame,
            chosen: p.settings(),
            predicted_s: pred(choice),
            deadline_s: deadline,
            budget_s: budget,
            error_mad: p.error_mad,
            changed,
            reason: reason + &note,
        };
        if changed || prev.is_none() {
            tracing::debug!(frame = self.frame, reason = %decision.reason, "controller");
        }
        if self.decisions.len() >= self.cfg.decisions_kept.max(1) {
            self.decisions.pop_front();
        }
        self.decisions.push_back(decision.clone());
        decision
    }

    /// Feeds the measured time of a frame rendered with `settings` back into the cost model.
    /// `deadline_s` is the deadline the frame had; a measured time over it counts as a miss.
    pub fn observe(
        &mut self,
        settings: &Settings,
        shape: &WorkloadShape,
        measured_s: f64,
        deadline_s: f64,
    ) {
        self.model
            .update(&cost_features(settings, shape), measured_s);
        if measured_s > deadline_s {
            self.consecutive_misses += 1;
        } else {
            self.consecutive_misses = 0;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stats::ArrivalTracker;

    /// A synthetic frontier shaped like the measured one: for each method a ladder of d.
    fn test_frontier() -> Frontier {
        let mut points = Vec::new();
        for (k, &d) in [0.25f32, 0.35, 0.5, 0.7, 1.0, 1.4, 2.0, 2.8, 4.0]
            .iter()
            .enumerate()
        {
            points.push(FrontierPoint {
                method: Method::PiScs,
                slice_distance: d,
                subsamples: 2,
                relative_cost: 3.25 / f64::from(d),
                error_mad: 0.002 * f64::from(d) + 0.0001 * k as f64,
            });
            points.push(FrontierPoint {
                method: Method::Ics,
                slice_distance: d,
                subsamples: 1,
                relative_cost: 2.0 / f64::from(d),
                error_mad: 0.004 * f64::from(d) + 0.0001 * k as f64,
            });
        }
        Frontier {
            schema_version: 1,
            scene_class: "heart".into(),
            source: "test".into(),
            points,
        }
    }

    /// Ground truth of the synthetic machine: same structure as the model, other constants.
    fn true_cost(s: &Settings, shape: &WorkloadShape, scale: f64) -> f64 {
        let phi = cost_features(s, shape);
        scale * (0.004 * phi[0] + 0.0016 * phi[1] + 0.0012 * phi[2])
    }

    /// Deterministic pseudo-random numbers in [-1, 1) (xorshift), so tests need no rand crate.
    struct Noise(u64);
    impl Noise {
        fn next(&mut self) -> f64 {
            self.0 ^= self.0 << 13;
            self.0 ^= self.0 >> 7;
            self.0 ^= self.0 << 17;
            (self.0 >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
        }
    }

    const SHAPE: WorkloadShape = WorkloadShape {
        dims: [64, 64, 64],
        pixels: 128 * 128,
    };

    struct FrameLog {
        start: f64,
        settings: Settings,
        measured: f64,
        deadline: f64,
        error: f64,
    }

    /// Virtual-clock simulation: volumes arrive at the given times; the render loop renders
    /// the newest volume whenever it is idle (latest wins); the deadline comes from the same
    /// [`ArrivalTracker`] the server uses, capped by a 1 s latency budget.
    fn simulate(
        ctl: &mut Controller,
        arrivals: &[f64],
        noise: &mut Noise,
        cost_noise: f64,
    ) -> Vec<FrameLog> {
        let mut log = Vec::new();
        let mut tracker = ArrivalTracker::new(0.5, crate::stats::DEFAULT_RATE_WINDOW);
        let mut busy_until = 0.0f64;
        let mut pending = false;
        let mut i = 0;
        loop {
            let next_arrival = arrivals.get(i).copied();
            let render_at = pending.then_some(busy_until);
            let now = match (next_arrival, render_at) {
                (None, None) => break,
                (Some(a), Some(r)) if r < a => r,
                (Some(a), _) => {
                    tracker.arrive(a, 1000);
                    // A volume that arrives while one waits replaces it (skipped stale).
                    pending = true;
                    busy_until = busy_until.max(a);
                    i += 1;
                    continue;
                }
                (None, Some(r)) => r,
            };
            pending = false;
            let deadline = tracker.deadline_s(1.0);
            let d = ctl.decide(&FrameRequest {
                deadline_s: deadline,
                share: 1.0,
                shape: SHAPE,
                method: MethodChoice::Auto,
                max_error_mad: None,
            });
            let t = true_cost(&d.chosen, &SHAPE, 1.0) * (1.0 + cost_noise * noise.next());
            ctl.observe(&d.chosen, &SHAPE, t, deadline);
            busy_until = now + t;
            log.push(FrameLog {
                start: now,
                settings: d.chosen,
                measured: t,
                deadline,
                error: d.error_mad,
            });
        }
        log
    }

    fn arrivals(periods: &[(usize, f64)], jitter: f64, noise: &mut Noise) -> Vec<f64> {
        let mut t = 0.0;
        let mut out = Vec::new();
        for &(n, p) in periods {
            for _ in 0..n {
                t += p * (1.0 + jitter * noise.next());
                out.push(t);
            }
        }
        out
    }

    fn changes(log: &[FrameLog]) -> usize {
        log.windows(2)
            .filter(|w| w[0].settings != w[1].settings)
            .count()
    }

    fn met(log: &[FrameLog]) -> f64 {
        log.iter().filter(|f| f.measured <= f.deadline).count() as f64 / log.len() as f64
    }

    #[test]
    fn builtin_frontier_parses_and_is_valid() {
        let all = Frontier::builtin();
        assert!(!all.is_empty(), "built-in frontier failed to parse");
        for f in &all {
            f.validate().unwrap();
            assert!(
                f.pareto().len() >= 4,
                "{} has too few points",
                f.scene_class
            );
        }
    }

    #[test]
    fn frontier_rejects_bad_files() {
        assert!(matches!(
            Frontier::parse_all(r#"{"schema_version":2,"scene_class":"x","points":[]}"#),
            Err(FrontierError::SchemaVersion(2))
        ));
        assert!(matches!(
            Frontier::parse_all(r#"{"schema_version":1,"scene_class":"x","points":[]}"#),
            Err(FrontierError::Empty(_))
        ));
        let bad_d = r#"{"schema_version":1,"scene_class":"x","points":[
            {"method":"scs","slice_distance":-1,"subsamples":2,"relative_cost":1,"error_mad":0.1}]}"#;
        assert!(matches!(
            Frontier::parse_all(bad_d),
            Err(FrontierError::BadPoint { index: 0, .. })
        ));
        assert!(Frontier::parse_all("[]").is_err());
        assert!(Frontier::parse_all("not json").is_err());
        let two = r#"[{"schema_version":1,"scene_class":"a","points":[
            {"method":"ics","slice_distance":1,"subsamples":1,"relative_cost":1,"error_mad":0.1}]},
            {"schema_version":1,"scene_class":"b","points":[
            {"method":"scs","slice_distance":1,"subsamples":2,"relative_cost":1,"error_mad":0.1}]}]"#;
        let all = Frontier::parse_all(two).unwrap();
        assert_eq!(Frontier::select(&all, "b").unwrap().scene_class, "b");
        assert_eq!(Frontier::select(&all, "zzz").unwrap().scene_class, "a");
    }

    #[test]
    fn pareto_drops_dominated_points() {
        let mut f = test_frontier();
        // Dearer and less accurate than many others.
        f.points.push(FrontierPoint {
            method: Method::Raycast,
            slice_distance: 0.5,
            subsamples: 1,
            relative_cost: 100.0,
            error_mad: 0.5,
        });
        let p = f.pareto();
        // Every kept point is strictly cheaper and strictly less accurate than the one before.
        for w in p.windows(2) {
            assert!(w[1].relative_cost > 0.0);
            assert!(w[1].relative_cost <= w[0].relative_cost);
            assert!(w[1].error_mad > w[0].error_mad);
        }
        assert!(p.len() < f.points.len());
    }

    #[test]
    fn rls_learns_the_true_constants() {
        let mut m = CostModel::new([0.01, 0.01, 0.01], 0.95);
        let f = test_frontier();
        let mut noise = Noise(7);
        for k in 0..200 {
            let s = f.points[k % f.points.len()].settings();
            let y = true_cost(&s, &SHAPE, 1.0) * (1.0 + 0.02 * noise.next());
            m.update(&cost_features(&s, &SHAPE), y);
        }
        for p in &f.points {
            let s = p.settings();
            let t = true_cost(&s, &SHAPE, 1.0);
            let e = (m.predict(&s, &SHAPE) - t).abs() / t;
            assert!(e < 0.05, "{s}: relative prediction error {e}");
        }
    }

    #[test]
    fn steady_rate_meets_deadlines_and_holds_settings() {
        let mut noise = Noise(42);
        let mut ctl = Controller::new(ControllerConfig::default(), &test_frontier());
        // 25 volumes/s with ±10 % jitter, 600 volumes.
        let arr = arrivals(&[(600, 0.040)], 0.10, &mut noise);
        let log = simulate(&mut ctl, &arr, &mut noise, 0.05);
        assert!(log.len() > 300, "only {} frames", log.len());
        let settle = 30;
        let steady = &log[settle..];
        let m = met(steady);
        assert!(m >= 0.99, "deadline met ratio {m}");
        for chunk in steady.chunks(100) {
            let c = changes(chunk);
            assert!(c <= 2, "{c} setting changes in 100 frames");
        }
        // It does not sit at the cheapest point: it uses the budget.
        let used =
            steady.iter().map(|f| f.measured / f.deadline).sum::<f64>() / steady.len() as f64;
        assert!(used > 0.45, "uses only {used} of the deadline");
    }

    #[test]
    fn rate_steps_settle_quickly_and_accuracy_returns() {
        let mut noise = Noise(3);
        let mut ctl = Controller::new(ControllerConfig::default(), &test_frontier());
        // 10/s → 40/s → 10/s, with ±5 % jitter.
        let arr = arrivals(
            &[(150, 0.100), (600, 0.025), (150, 0.100)],
            0.05,
            &mut noise,
        );
        let (t1, t2) = (arr[149], arr[749]);
        let log = simulate(&mut ctl, &arr, &mut noise, 0.03);
        let slow1: Vec<&FrameLog> = log.iter().filter(|f| f.start <= t1).collect();
        let fast: Vec<&FrameLog> = log
            .iter()
            .filter(|f| f.start > t1 && f.start <= t2)
            .collect();
        let slow2: Vec<&FrameLog> = log.iter().filter(|f| f.start > t2).collect();
        assert!(slow1.len() > 100 && fast.len() > 300 && slow2.len() > 100);
        for (name, ph) in [("fast", &fast), ("slow again", &slow2)] {
            let lc = (1..ph.len())
                .rev()
                .find(|&i| ph[i].settings != ph[i - 1].settings)
                .unwrap_or(0);
            assert!(lc <= 10, "{name}: last change at frame {lc} of the phase");
            let after = &ph[10..];
            let m = after.iter().filter(|f| f.measured <= f.deadline).count() as f64
                / after.len() as f64;
            assert!(m >= 0.99, "{name}: met {m}");
        }
        let err = |ph: &[&FrameLog]| ph[ph.len() - 1].error;
        assert!(
            err(&fast) > err(&slow1),
            "the fast phase must trade accuracy"
        );
        assert_eq!(err(&slow2), err(&slow1), "accuracy must come back");
    }

    #[test]
    fn bursts_do_not_thrash_settings() {
        let mut noise = Noise(11);
        let mut ctl = Controller::new(ControllerConfig::default(), &test_frontier());
        // Bursts of 4 volumes 5 ms apart every 160 ms: 25 volumes/s on average.
        let mut periods = Vec::new();
        for _ in 0..150 {
            periods.push((3, 0.005));
            periods.push((1, 0.145));
        }
        let arr = arrivals(&periods, 0.0, &mut noise);
        let log = simulate(&mut ctl, &arr, &mut noise, 0.03);
        let steady = &log[30..];
        for chunk in steady.chunks(100) {
            assert!(changes(chunk) <= 2, "{} changes", changes(chunk));
        }
        assert!(met(steady) >= 0.95, "met {}", met(steady));
    }

    #[test]
    fn minimum_accuracy_bounds_d_and_fixed_method_is_respected() {
        let f = test_frontier();
        let mut ctl = Controller::new(ControllerConfig::default(), &f);
        let req = FrameRequest {
            deadline_s: 0.001, // impossible
            share: 1.0,
            shape: SHAPE,
            method: MethodChoice::Fixed(Method::Ics),
            max_error_mad: Some(0.0045),
        };
        for _ in 0..5 {
            let d = ctl.decide(&req);
            assert_eq!(d.chosen.method, Method::Ics);
            assert!(d.error_mad <= 0.0045, "{}", d.error_mad);
            assert!(d.chosen.slice_distance <= 1.0);
        }
        let last = ctl.decisions().last().unwrap();
        assert!(last.reason.contains("cannot be met"), "{}", last.reason);
        // Easing the deadline lets it choose the most accurate ICS point eventually.
        let easy = FrameRequest {
            deadline_s: 10.0,
            ..req
        };
        let mut last = None;
        for _ in 0..10 {
            last = Some(ctl.decide(&easy));
        }
        let last = last.unwrap();
        assert_eq!(last.chosen.slice_distance, 0.25);
        assert_eq!(last.chosen.method, Method::Ics);
    }

    #[test]
    fn share_halves_the_budget() {
        let f = test_frontier();
        // A prior equal to the synthetic machine, so the first decision is already informed.
        let cfg = ControllerConfig {
            cost_prior: [0.004, 0.0016, 0.0012],
            ..Default::default()
        };
        let mut a = Controller::new(cfg.clone(), &f);
        let mut b = Controller::new(cfg, &f);
        let req = FrameRequest {
            deadline_s: 0.04,
            share: 1.0,
            shape: SHAPE,
            method: MethodChoice::Auto,
            max_error_mad: None,
        };
        let da = a.decide(&req);
        let db = b.decide(&FrameRequest { share: 0.5, ..req });
        assert!((db.budget_s - da.budget_s / 2.0).abs() < 1e-12);
        assert!(db.predicted_s <= db.budget_s);
        assert!(db.error_mad >= da.error_mad);
    }

    #[test]
    fn decisions_ring_is_bounded() {
        let cfg = ControllerConfig {
            decisions_kept: 16,
            ..Default::default()
        };
        let mut ctl = Controller::new(cfg, &test_frontier());
        let req = FrameRequest {
            deadline_s: 0.04,
            share: 1.0,
            shape: SHAPE,
            method: MethodChoice::Auto,
            max_error_mad: None,
        };
        for _ in 0..100 {
            ctl.decide(&req);
        }
        assert_eq!(ctl.decisions().count(), 16);
        assert_eq!(ctl.decisions().last().unwrap().frame, 100);
    }
}
