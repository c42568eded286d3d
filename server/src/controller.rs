//! The slice-distance controller: the per-frame choice of method, slice distance and
//! sub-samples from the [frontier](crate::frontier), with the [cost model](crate::cost_model)'s
//! prediction of what each choice costs.
//!
//! Pure logic: no clock, no I/O, no renderer. The render thread owns one controller per stream
//! and, for every frame, asks it for the settings ([`Controller::decide`]), renders, and tells it
//! what the frame really took and how many slices it rendered ([`Controller::observe`]); tests
//! drive it on a virtual clock with a synthetic machine.
//!
//! How a decision is made:
//! 1. Candidates are the frontier's Pareto points that satisfy the user's constraints (method
//!    fixed or automatic, minimum accuracy = largest acceptable error, which bounds `d`). A
//!    point's error is the frontier's ([`renderer::metrics::ERROR_METRIC`]) corrected by the
//!    stream's audits ([`crate::calibration`]): the bound holds for the error the audit measures,
//!    not only for the one measured offline.
//! 2. The cost model predicts each candidate's frame time. Its slice count is the depth the
//!    stream's frames really rendered (slices × d of the frames so far; the volume diagonal
//!    before the first) over the candidate's `d`.
//! 3. The budget is `D · (1 − h) · share`, `D = min(inter-arrival period, latency budget)`
//!    and `share` the stream's fair share of the render thread. The headroom `h` is at least
//!    `headroom`, and grows with the measured spread of the frame times
//!    (`Controller::spread`): over the last frames held at one point, the `1 − miss_target` quantile
//!    `q` of measured / predicted time gives `h = 1 − 1/q` (at most `max_headroom`), so that a
//!    frame predicted to fit the budget misses its deadline in `miss_target` of frames.
//! 4. Hysteresis: the current point is kept while it is predicted to fit; a cheaper point is
//!    taken at once when it does not (or after two measured misses in a row); a more accurate
//!    point only after it has been predicted to fit with an extra margin for `upgrade_patience`
//!    consecutive frames. An upgrade that has to be undone soon doubles that patience.
//!
//! Every decision carries its reason in words; the first decision after an audit was applied
//! says what the audit measured and names its frame.

use serde::{Deserialize, Serialize};

use crate::calibration::{Applied, AuditOutcome, Calibration, CalibrationConfig};
use crate::cost_model::{CostModel, DEFAULT_COST_PRIOR, cost_features, diagonal_slices};
use crate::frontier::FrontierPoint;
use crate::scene::{MethodChoice, Settings};
use crate::stats::Window;

/// Weight of the newest frame in the stream's rendered depth (slices × d).
const DEPTH_WEIGHT: f64 = 0.5;

/// Tuning of the controller. Every field is a config-file key and a flag of `server serve`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ControllerConfig {
    /// Fraction of the deadline kept free for what the model does not predict, at least.
    pub headroom: f64,
    /// Fraction of frames allowed to miss their deadline: the headroom grows beyond `headroom`
    /// until the measured spread of frame times predicts no more misses than this (1: never).
    pub miss_target: f64,
    /// The largest headroom the frame-time spread may ask for (`headroom` where that is more).
    pub max_headroom: f64,
    /// Frames whose measured / predicted times make the spread.
    pub spread_window: usize,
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
    /// Decisions kept per stream for the statistics API (the render thread's board keeps them).
    pub decisions_kept: usize,
    /// The correction of the frontier's error from the audits.
    pub calibration: CalibrationConfig,
}

impl Default for ControllerConfig {
    fn default() -> Self {
        ControllerConfig {
            headroom: 0.15,
            miss_target: 0.01,
            max_headroom: 0.35,
            spread_window: 100,
            upgrade_margin: 0.10,
            upgrade_patience: 3,
            max_upgrade_patience: 48,
            forgetting: 0.85,
            cost_prior: DEFAULT_COST_PRIOR,
            min_slice_distance: 0.1,
            max_slice_distance: renderer::scene::MAX_SLICE_DISTANCE,
            decisions_kept: 256,
            calibration: CalibrationConfig::default(),
        }
    }
}

/// What the render loop knows before a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameRequest {
    /// `D = min(inter-arrival period, latency budget)`, seconds.
    pub deadline_s: f64,
    /// This stream's share of the render thread, in (0, 1] (1 / active streams).
    pub share: f64,
    /// The volume's size (voxels per axis).
    pub dims: [u32; 3],
    /// The image's pixel count.
    pub pixels: u64,
    pub method: MethodChoice,
    /// The minimum accuracy: the largest acceptable error
    /// ([`renderer::metrics::ERROR_METRIC`]), `None` for any.
    pub max_error_mad_covered: Option<f64>,
    /// [`crate::calibration::picture_key`] of the frame: a change of it makes the audits of the
    /// old picture count less.
    pub picture: u64,
}

/// What the render loop measured after a frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    pub settings: Settings,
    /// Slices the renderer processed (`renderer::FrameStats::slices`).
    pub slices: u32,
    pub pixels: u64,
    /// Render-thread time of the frame (seconds).
    pub measured_s: f64,
    /// What the decision predicted for it ([`Decision::predicted_s`]): their ratio is the
    /// frame-time spread.
    pub predicted_s: f64,
    /// The deadline the frame had; a measured time over it counts as a miss.
    pub deadline_s: f64,
}

/// The depth (slices × d, voxels) a stream's frames really render, per volume size.
#[derive(Debug, Clone, Copy, PartialEq)]
struct RenderedDepth {
    dims: [u32; 3],
    voxels: f64,
}

impl RenderedDepth {
    fn slices(&self, d: f32) -> f64 {
        (self.voxels / f64::from(d.max(1e-3))).ceil().max(1.0)
    }
}

/// One decision, as shown on the dashboard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    pub frame: u64,
    pub chosen: Settings,
    pub predicted_s: f64,
    pub deadline_s: f64,
    pub budget_s: f64,
    /// The fraction of the deadline kept free: `headroom`, or more for the frame-time spread.
    #[serde(default)]
    pub headroom: f64,
    /// The estimated error of the chosen point ([`renderer::metrics::ERROR_METRIC`]): the
    /// frontier's, times `error_scale`.
    pub error_mad_covered: f64,
    /// The frontier's error of the chosen point, as measured by the trade study.
    pub frontier_error_mad_covered: f64,
    /// The audits' correction of the frontier's error for the chosen point (1: none yet).
    pub error_scale: f64,
    /// The frame whose audit was applied just before this decision (its reason says what the
    /// audit measured).
    pub audit_frame: Option<u64>,
    /// Whether the settings differ from the previous frame's.
    pub changed: bool,
    pub reason: String,
}

/// Frames held at one point before their times count in the spread (the cost model's
/// prediction for a point it has just moved to is still an extrapolation).
pub const SPREAD_SETTLE_FRAMES: u32 = 2;
/// Frames the spread needs before it may raise the headroom.
pub const MIN_SPREAD_FRAMES: usize = 20;

/// The per-stream controller.
#[derive(Debug, Clone)]
pub struct Controller {
    cfg: ControllerConfig,
    /// Pareto points, most accurate first.
    points: Vec<FrontierPoint>,
    pub model: CostModel,
    depth: Option<RenderedDepth>,
    current: Option<usize>,
    upgrade_streak: u32,
    patience: u32,
    frame: u64,
    last_upgrade_frame: Option<u64>,
    /// The frame the current settings were chosen at (the spread counts frames from it).
    stable_since: u64,
    consecutive_misses: u32,
    /// The last frame's measured time (what a probe compares with the budget).
    last_measured_s: Option<f64>,
    /// Frames held with no upgrade predicted to fit while the frames took far less than the
    /// budget (see [`PROBE_IDLE`]).
    probe_streak: u32,
    calibration: Calibration,
    /// An applied audit not yet reported by a decision: its frame and what it measured.
    audit_note: Option<(u64, String)>,
    /// The spread of the frame times around the cost model's predictions: measured /
    /// predicted of the last frames held at one point. What the model cannot predict (the
    /// machine's jitter, a competing process, the host's stalls) shows here; the headroom keeps
    /// room for it.
    spread: Window,
}

/// A held point whose frames take at most this share of the upgrade budget, while the cost
/// model predicts that no more accurate point fits, is probed upwards (the model's prediction
/// for points it has not seen lately is stale).
pub const PROBE_IDLE: f64 = 0.5;

/// Frames of such holding before a probe, in units of the upgrade patience.
pub const PROBE_PATIENCE: u32 = 4;

/// What one decision weighs: the points it may choose (indices into the frontier, most
/// accurate first), every point's predicted frame time, and the budgets (seconds).
struct Weighing {
    allowed: Vec<usize>,
    predicted: Vec<f64>,
    budget: f64,
    /// The budget less the upgrade margin: what a more accurate point must fit.
    upgrade_budget: f64,
}

impl Weighing {
    fn pred(&self, i: usize) -> f64 {
        self.predicted[i]
    }

    /// The most accurate allowed point predicted within `budget`.
    fn within(&self, budget: f64) -> Option<usize> {
        self.allowed
            .iter()
            .copied()
            .find(|&i| self.pred(i) <= budget)
    }

    fn cheapest(&self) -> usize {
        *self.allowed.last().unwrap_or(&0)
    }

    /// Where `c` stands in the allowed points (0 when it is not among them).
    fn position(&self, c: usize) -> usize {
        self.allowed.iter().position(|&i| i == c).unwrap_or(0)
    }
}

fn ms(s: f64) -> String {
    format!("{:.1} ms", s * 1e3)
}

impl Controller {
    /// `points` are the frontier's Pareto points, most accurate first
    /// ([`crate::frontier::Frontier::pareto`]).
    pub fn new(cfg: ControllerConfig, points: Vec<FrontierPoint>) -> Self {
        let model = CostModel::new(cfg.cost_prior, cfg.forgetting);
        let patience = cfg.upgrade_patience.max(1);
        Controller {
            points,
            model,
            depth: None,
            current: None,
            upgrade_streak: 0,
            patience,
            frame: 0,
            last_upgrade_frame: None,
            last_measured_s: None,
            probe_streak: 0,
            stable_since: 0,
            consecutive_misses: 0,
            calibration: Calibration::new(cfg.calibration.clone()),
            audit_note: None,
            spread: Window::new(cfg.spread_window),
            cfg,
        }
    }

    /// The stream's correction of the frontier's error.
    pub fn calibration(&self) -> &Calibration {
        &self.calibration
    }

    /// The calibrated error estimate of `p`.
    pub fn estimate(&self, p: &FrontierPoint) -> f64 {
        self.calibration.estimate(p)
    }

    /// Takes an audit into the calibration; the next decision reports it.
    pub fn calibrate(&mut self, a: &AuditOutcome) -> Applied {
        let applied = self.calibration.apply(a);
        if let Applied::Calibrated { scale } = applied {
            self.audit_note = Some((
                a.frame,
                format!(
                    "audit of frame {}: {} measured {:.4} against the frontier's {:.4}, \
                     error scale ×{scale:.2}",
                    a.frame, a.settings, a.measured_error, a.frontier_error
                ),
            ));
        }
        applied
    }

    pub fn config(&self) -> &ControllerConfig {
        &self.cfg
    }

    /// The headroom the next decision keeps, and the spread quantile that asked for more than
    /// `headroom` (if it did).
    pub fn headroom(&self) -> (f64, Option<f64>) {
        let min = self.cfg.headroom.clamp(0.0, 0.9);
        let max = self.cfg.max_headroom.clamp(min, 0.9);
        if self.cfg.miss_target >= 1.0 {
            return (min, None);
        }
        let q = (self.spread.len() >= MIN_SPREAD_FRAMES)
            .then(|| {
                self.spread
                    .quantile(1.0 - self.cfg.miss_target.clamp(0.0, 1.0))
            })
            .flatten();
        match q {
            Some(q) if q > 1.0 && 1.0 - 1.0 / q > min => ((1.0 - 1.0 / q).min(max), Some(q)),
            _ => (min, None),
        }
    }

    /// The Pareto points in use, most accurate first.
    pub fn points(&self) -> &[FrontierPoint] {
        &self.points
    }

    /// Replaces the frontier's points (another scene class); the cost model is kept.
    pub fn set_points(&mut self, points: Vec<FrontierPoint>) {
        let cur = self.current.map(|i| self.points[i]);
        self.points = points;
        self.current = cur.and_then(|c| self.points.iter().position(|p| *p == c));
    }

    pub fn current(&self) -> Option<FrontierPoint> {
        self.current.map(|i| self.points[i])
    }

    /// Predicted frame time of `settings` for a frame of `req`'s shape (seconds).
    pub fn predict(&self, settings: &Settings, req: &FrameRequest) -> f64 {
        let slices = match self.depth {
            Some(depth) if depth.dims == req.dims => depth.slices(settings.slice_distance),
            _ => diagonal_slices(req.dims, settings.slice_distance),
        };
        self.model
            .predict(&cost_features(settings, slices, req.pixels))
    }

    fn allowed(&self, req: &FrameRequest, p: &FrontierPoint) -> bool {
        let method_ok = match req.method {
            MethodChoice::Auto => true,
            MethodChoice::Fixed(m) => p.method == m,
        };
        let d_ok = p.slice_distance >= self.cfg.min_slice_distance
            && p.slice_distance <= self.cfg.max_slice_distance;
        let acc_ok = req
            .max_error_mad_covered
            .is_none_or(|e| self.estimate(p) <= e);
        method_ok && d_ok && acc_ok
    }

    /// Why the current point `c` left the allowed set, in words.
    fn why_not_allowed(&self, req: &FrameRequest, c: &FrontierPoint) -> String {
        let unbounded = FrameRequest {
            max_error_mad_covered: None,
            ..*req
        };
        match req.max_error_mad_covered {
            Some(bound) if self.allowed(&unbounded, c) => format!(
                "{} no longer meets the minimum accuracy (estimated {:.4} > {bound})",
                c.settings(),
                self.estimate(c)
            ),
            _ => format!("constraints changed: {} no longer allowed", c.settings()),
        }
    }

    /// Chooses the settings of the next frame: which points are allowed and what each is
    /// predicted to take, then the move from the current point (initial, leave a point no
    /// longer allowed, downgrade, upgrade, probe or hold), then the streaks that pace upgrades.
    pub fn decide(&mut self, req: &FrameRequest) -> Decision {
        self.frame += 1;
        self.calibration.picture(req.picture);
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
        let (headroom, spread_q) = self.headroom();
        let budget = deadline * (1.0 - headroom) * share;
        let (allowed, note) = self.allowed_points(req);
        let w = Weighing {
            allowed,
            predicted: self
                .points
                .iter()
                .map(|p| self.predict(&p.settings(), req))
                .collect(),
            budget,
            upgrade_budget: budget * (1.0 - self.cfg.upgrade_margin.clamp(0.0, 0.9)),
        };

        let prev = self.current;
        let (choice, reason) = match prev {
            None => self.initial(&w),
            Some(c) if !w.allowed.contains(&c) => {
                let i = w.within(w.budget).unwrap_or(w.cheapest());
                let why = self.why_not_allowed(req, &self.points[c]);
                let then = format!("{} predicted {}", self.points[i].settings(), ms(w.pred(i)));
                (i, format!("{why}; {then}"))
            }
            Some(c) if w.pred(c) > w.budget || self.consecutive_misses >= 2 => {
                self.downgrade(&w, c)
            }
            Some(c) => match w.within(w.upgrade_budget) {
                Some(u) if u < c => self.upgrade_or_hold(&w, c, u),
                _ => self.hold_or_probe(&w, c),
            },
        };
        let changed = self.settle(prev, choice);

        let p = self.points[choice];
        let audit = self.audit_note.take();
        let spread_note = spread_q.map_or(String::new(), |q| {
            format!(
                "; headroom {:.0} % for the frame-time spread (measured up to {q:.2}× predicted in {:.0} % of the last {} frames)",
                headroom * 100.0,
                (1.0 - self.cfg.miss_target) * 100.0,
                self.spread.len()
            )
        });
        let reason = match &audit {
            Some((_, what)) => format!("{what}; {reason}{note}{spread_note}"),
            None => reason + note + &spread_note,
        };
        let decision = Decision {
            frame: self.frame,
            chosen: p.settings(),
            predicted_s: w.pred(choice),
            deadline_s: deadline,
            budget_s: budget,
            headroom,
            error_mad_covered: self.estimate(&p),
            frontier_error_mad_covered: p.error_mad_covered,
            error_scale: self.calibration.scale(&p.settings()),
            audit_frame: audit.map(|(f, _)| f),
            changed,
            reason,
        };
        if changed || prev.is_none() {
            tracing::debug!(frame = self.frame, reason = %decision.reason, "controller");
        }
        if self.depth.is_some_and(|d| d.dims != req.dims) {
            // Another volume size: what the old one rendered says nothing about this one.
            self.depth = None;
        }
        if self.depth.is_none() {
            self.depth = Some(RenderedDepth {
                dims: req.dims,
                voxels: diagonal_slices(req.dims, 1.0),
            });
        }
        decision
    }

    /// The points `req` allows, most accurate first, and what was relaxed to have any.
    fn allowed_points(&self, req: &FrameRequest) -> (Vec<usize>, &'static str) {
        let allowed = |req: &FrameRequest| -> Vec<usize> {
            (0..self.points.len())
                .filter(|&i| self.allowed(req, &self.points[i]))
                .collect()
        };
        let strict = allowed(req);
        if !strict.is_empty() {
            return (strict, "");
        }
        // The constraints exclude everything (e.g. a fixed method with no point as accurate as
        // asked): keep the method constraint, drop the accuracy bound, say so.
        let relaxed = allowed(&FrameRequest {
            max_error_mad_covered: None,
            ..*req
        });
        if !relaxed.is_empty() {
            return (
                relaxed,
                "; no point meets the minimum accuracy with this method, bound ignored",
            );
        }
        (
            (0..self.points.len()).collect(),
            "; no frontier point for this method, using all methods",
        )
    }

    /// The first decision of a stream: the most accurate point that fits, else the cheapest.
    fn initial(&self, w: &Weighing) -> (usize, String) {
        match w.within(w.budget) {
            Some(i) => (
                i,
                format!(
                    "initial: most accurate point predicted to fit ({} ≤ budget {})",
                    ms(w.pred(i)),
                    ms(w.budget)
                ),
            ),
            None => {
                let cheapest = w.cheapest();
                (
                    cheapest,
                    format!(
                        "initial: nothing fits, cheapest allowed point predicted {} > budget {}",
                        ms(w.pred(cheapest)),
                        ms(w.budget)
                    ),
                )
            }
        }
    }

    /// The current point `c` is predicted over the budget, or missed twice in a row: the most
    /// accurate cheaper point that fits, else the cheapest (or a hold there).
    fn downgrade(&self, w: &Weighing, c: usize) -> (usize, String) {
        let why = if w.pred(c) > w.budget {
            format!("predicted {} > budget {}", ms(w.pred(c)), ms(w.budget))
        } else {
            format!("{} measured misses in a row", self.consecutive_misses)
        };
        let pos = w.position(c);
        let cheaper = &w.allowed[(pos + 1).min(w.allowed.len())..];
        let cheapest = w.cheapest();
        match cheaper.iter().copied().find(|&i| w.pred(i) <= w.budget) {
            Some(i) => (
                i,
                format!(
                    "downgrade: {why}; {} predicted {} is the most accurate that fits",
                    self.points[i].settings(),
                    ms(w.pred(i))
                ),
            ),
            None if c != cheapest => (
                cheapest,
                format!(
                    "downgrade: {why}; nothing fits, cheapest allowed point predicted {}",
                    ms(w.pred(cheapest))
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

    /// A more accurate point `u` fits the upgrade budget: take it once it has for `patience`
    /// frames in a row.
    fn upgrade_or_hold(&mut self, w: &Weighing, c: usize, u: usize) -> (usize, String) {
        self.upgrade_streak += 1;
        if self.upgrade_streak >= self.patience {
            (
                u,
                format!(
                    "upgrade after {} frames: {} predicted {} ≤ {} (budget {} less margin)",
                    self.upgrade_streak,
                    self.points[u].settings(),
                    ms(w.pred(u)),
                    ms(w.upgrade_budget),
                    ms(w.budget)
                ),
            )
        } else {
            (
                c,
                format!(
                    "{}; a more accurate point fits ({}/{} frames)",
                    self.hold(w, c),
                    self.upgrade_streak,
                    self.patience
                ),
            )
        }
    }

    /// Nothing more accurate is predicted to fit: hold, or probe the next more accurate point.
    ///
    /// The cost model learns only from the settings it sees: held at one point, it cannot
    /// correct what it predicts for the others (after a slow spell, say). When the frames take
    /// far less than the budget and yet no upgrade is predicted to fit, try the next more
    /// accurate point to measure it; if it does not hold, the patience doubles as after any
    /// undone upgrade.
    fn hold_or_probe(&mut self, w: &Weighing, c: usize) -> (usize, String) {
        self.upgrade_streak = 0;
        let next = w.position(c).checked_sub(1).map(|k| w.allowed[k]);
        let idle = self
            .last_measured_s
            .filter(|&m| m <= PROBE_IDLE * w.upgrade_budget);
        if let (Some(u), Some(m)) = (next, idle) {
            self.probe_streak += 1;
            if self.probe_streak >= PROBE_PATIENCE * self.patience {
                self.probe_streak = 0;
                return (
                    u,
                    format!(
                        "probe: {} measured {} ≤ {:.0} % of the upgrade budget {}, yet {} is predicted {}; trying it to measure it",
                        self.points[c].settings(),
                        ms(m),
                        PROBE_IDLE * 100.0,
                        ms(w.upgrade_budget),
                        self.points[u].settings(),
                        ms(w.pred(u))
                    ),
                );
            }
            return (
                c,
                format!(
                    "{}; measured {}, a probe of {} in {} frames",
                    self.hold(w, c),
                    ms(m),
                    self.points[u].settings(),
                    PROBE_PATIENCE * self.patience - self.probe_streak
                ),
            );
        }
        self.probe_streak = 0;
        // Say what keeps the next more accurate point out: that it is the question the
        // dashboard's reader asks of a hold.
        let why_not = match next {
            Some(u) => format!(
                "; the next more accurate, {}, predicted {} > {} (budget less margin)",
                self.points[u].settings(),
                ms(w.pred(u)),
                ms(w.upgrade_budget)
            ),
            None => "; the most accurate point allowed".to_owned(),
        };
        (c, self.hold(w, c) + &why_not)
    }

    /// What a hold at point `c` says first.
    fn hold(&self, w: &Weighing, c: usize) -> String {
        format!(
            "hold: {} predicted {} ≤ budget {}",
            self.points[c].settings(),
            ms(w.pred(c)),
            ms(w.budget)
        )
    }

    /// Takes `choice` as the current point after `prev`: resets the streaks on a change, and
    /// doubles the upgrade patience when an upgrade is undone within 20 frames (restored after
    /// 200 stable ones). Whether the settings changed.
    fn settle(&mut self, prev: Option<usize>, choice: usize) -> bool {
        let changed = prev.is_some_and(|p| p != choice);
        if changed {
            self.upgrade_streak = 0;
            self.probe_streak = 0;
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
        if prev.is_none() {
            self.stable_since = self.frame;
        }
        self.current = Some(choice);
        changed
    }

    /// Feeds what a frame really took back: its time into the cost model, with the slices the
    /// renderer processed, and those slices into the stream's rendered depth.
    pub fn observe(&mut self, o: &Observation) {
        // The spread compares with what was predicted before the model learns from the frame.
        if self.frame - self.stable_since >= u64::from(SPREAD_SETTLE_FRAMES)
            && o.predicted_s > 0.0
            && o.measured_s > 0.0
        {
            self.spread.push(o.measured_s / o.predicted_s);
        }
        let slices = f64::from(o.slices.max(1));
        self.model
            .update(&cost_features(&o.settings, slices, o.pixels), o.measured_s);
        if let Some(depth) = &mut self.depth {
            let seen = slices * f64::from(o.settings.slice_distance);
            depth.voxels += DEPTH_WEIGHT * (seen - depth.voxels);
        }
        self.last_measured_s = Some(o.measured_s);
        if o.measured_s > o.deadline_s {
            self.consecutive_misses += 1;
        } else {
            self.consecutive_misses = 0;
        }
    }
}

/// Deterministic pseudo-random numbers in [-1, 1) (xorshift) for the simulated machines of the
/// tests (the controller's and the audit's), so tests need no rand crate.
#[cfg(test)]
pub(crate) struct Noise(pub u64);

#[cfg(test)]
impl Noise {
    pub fn next(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    }

    /// Arrival times (seconds) of volumes sent in runs of `(count, period)`, each gap off its
    /// period by up to ± `jitter` of it.
    pub fn arrivals(&mut self, runs: &[(usize, f64)], jitter: f64) -> Vec<f64> {
        let mut t = 0.0;
        let mut out = Vec::new();
        for &(n, p) in runs {
            for _ in 0..n {
                t += p * (1.0 + jitter * self.next());
                out.push(t);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frontier::test_frontier;
    use crate::stats::ArrivalTracker;
    use renderer::Method;

    fn controller(cfg: ControllerConfig) -> Controller {
        Controller::new(cfg, test_frontier())
    }

    /// A prior equal to the synthetic machine, so the first decision is already informed.
    fn informed() -> ControllerConfig {
        ControllerConfig {
            cost_prior: [0.004, 0.0016, 0.0012],
            ..Default::default()
        }
    }

    const DIMS: [u32; 3] = [64, 64, 64];
    const PIXELS: u64 = 128 * 128;

    /// Slices the synthetic renderer takes at `d`: through the whole volume unless told
    /// otherwise.
    fn slices(s: &Settings, depth_fraction: f64) -> u32 {
        (diagonal_slices(DIMS, s.slice_distance) * depth_fraction).ceil() as u32
    }

    /// Ground truth of the synthetic machine: same structure as the model, other constants.
    fn true_cost(s: &Settings, slices: u32) -> f64 {
        let phi = cost_features(s, f64::from(slices), PIXELS);
        0.004 * phi[0] + 0.0016 * phi[1] + 0.0012 * phi[2]
    }

    fn request(deadline_s: f64, share: f64, method: MethodChoice) -> FrameRequest {
        FrameRequest {
            deadline_s,
            share,
            dims: DIMS,
            pixels: PIXELS,
            method,
            max_error_mad_covered: None,
            picture: 0,
        }
    }

    /// One frame on the synthetic machine: the controller decides for `req`, the frame walks
    /// `depth_fraction` of the volume and takes `took(true cost, slices)` seconds, and the
    /// controller observes that. The decision and the seconds.
    fn one_frame(
        ctl: &mut Controller,
        req: &FrameRequest,
        depth_fraction: f64,
        took: impl FnOnce(f64, u32) -> f64,
    ) -> (Decision, f64) {
        let d = ctl.decide(req);
        let n = slices(&d.chosen, depth_fraction);
        let t = took(true_cost(&d.chosen, n), n);
        ctl.observe(&Observation {
            settings: d.chosen,
            slices: n,
            pixels: PIXELS,
            measured_s: t,
            predicted_s: d.predicted_s,
            deadline_s: req.deadline_s,
        });
        (d, t)
    }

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
            let req = request(deadline, 1.0, MethodChoice::Auto);
            let (d, t) = one_frame(ctl, &req, 1.0, |cost, _| {
                cost * (1.0 + cost_noise * noise.next())
            });
            busy_until = now + t;
            log.push(FrameLog {
                start: now,
                settings: d.chosen,
                measured: t,
                deadline,
                error: d.error_mad_covered,
            });
        }
        log
    }

    fn changes(log: &[FrameLog]) -> usize {
        log.windows(2)
            .filter(|w| w[0].settings != w[1].settings)
            .count()
    }

    fn met(log: &[FrameLog]) -> f64 {
        log.iter().filter(|f| f.measured <= f.deadline).count() as f64 / log.len() as f64
    }

    /// After a slow spell (another process took the machine, every slice costing a
    /// millisecond more) the controller sits at the cheapest point. The spell's frames at the
    /// finer points it left are remembered, but what the cheapest point measures once the
    /// spell is over corrects the slope they share: it climbs back one point at a time and
    /// ends where an informed controller settles, within a few dozen frames, with no misses.
    #[test]
    fn after_a_slow_spell_the_controller_climbs_back_to_the_points_that_fit() {
        let mut ctl = controller(informed());
        let deadline = 0.040;
        let req = request(deadline, 1.0, MethodChoice::Auto);
        let run = |ctl: &mut Controller, frames: usize, per_slice_s: f64| {
            let mut log = Vec::new();
            for _ in 0..frames {
                log.push(one_frame(ctl, &req, 1.0, |cost, n| {
                    cost + per_slice_s * f64::from(n)
                }));
            }
            log
        };
        let slow = run(&mut ctl, 40, 1e-3);
        let cheapest = slow.last().unwrap().0.chosen;
        let log = run(&mut ctl, 600, 0.0);
        // It ends where an informed controller settles: the most accurate point that fits.
        let mut fresh = controller(informed());
        let settled = (0..50).map(|_| fresh.decide(&req)).last().unwrap();
        let near = |d: &Decision| d.error_mad_covered <= settled.error_mad_covered * 1.5;
        let back = log
            .iter()
            .position(|(d, _)| near(d))
            .unwrap_or_else(|| panic!("never near {}", settled.chosen));
        assert!(back <= 60, "near {} after {back} frames", settled.chosen);
        assert!(log[back..].iter().all(|(d, _)| near(d)));
        assert_ne!(settled.chosen, cheapest);
        let misses = log.iter().filter(|(_, t)| *t > deadline).count();
        assert_eq!(misses, 0, "{misses} misses in 600 frames");
    }

    /// Where the machine's cost is not of the model's form (here it grows with the square root
    /// of the slices, as when a cache starts to hold a frame's working set), what the model
    /// learns at a coarse point (the cheapest, after a slow spell) over-predicts the finer
    /// ones. Held there while its frames take under half the budget, the controller probes the
    /// next finer point to measure it, and climbs to points the model alone would not take.
    #[test]
    fn a_probe_measures_the_points_the_model_over_predicts() {
        let mut ctl = controller(informed());
        let deadline = 0.040;
        let req = request(deadline, 1.0, MethodChoice::Fixed(Method::Ics));
        // A slow spell first, so that it starts at the cheapest point.
        for _ in 0..40 {
            one_frame(&mut ctl, &req, 1.0, |cost, n| cost + 1e-3 * f64::from(n));
        }
        let took = |_: f64, n: u32| 0.002 + 0.0012 * f64::from(n).sqrt();
        let log: Vec<(Decision, f64)> = (0..600)
            .map(|_| one_frame(&mut ctl, &req, 1.0, took))
            .collect();
        let probes: Vec<&Decision> = log
            .iter()
            .map(|(d, _)| d)
            .filter(|d| d.reason.starts_with("probe:"))
            .collect();
        assert!(!probes.is_empty(), "no probe");
        // Measured, the probed point corrects the model, which then climbs on its own, to
        // d = 0.35 (23 ms; d = 0.25 takes 27 ms, over the upgrade budget as predicted).
        let last = &log.last().unwrap().0;
        assert_eq!(last.chosen.slice_distance, 0.35, "{}", last.reason);
        assert!(probes.len() <= 3, "{} probes", probes.len());
        let misses = log.iter().filter(|(_, t)| *t > deadline).count();
        assert_eq!(misses, 0);
    }

    #[test]
    fn steady_rate_meets_deadlines_and_holds_settings() {
        let mut noise = Noise(42);
        let mut ctl = controller(ControllerConfig::default());
        // 25 volumes/s with ±10 % jitter, 600 volumes.
        let arr = noise.arrivals(&[(600, 0.040)], 0.10);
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
        let mut ctl = controller(ControllerConfig::default());
        // 10/s → 40/s → 10/s, with ±5 % jitter.
        let arr = noise.arrivals(&[(150, 0.100), (600, 0.025), (150, 0.100)], 0.05);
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
        let mut ctl = controller(ControllerConfig::default());
        // Bursts of 4 volumes 5 ms apart every 160 ms: 25 volumes/s on average.
        let mut periods = Vec::new();
        for _ in 0..150 {
            periods.push((3, 0.005));
            periods.push((1, 0.145));
        }
        let arr = noise.arrivals(&periods, 0.0);
        let log = simulate(&mut ctl, &arr, &mut noise, 0.03);
        let steady = &log[30..];
        for chunk in steady.chunks(100) {
            assert!(changes(chunk) <= 2, "{} changes", changes(chunk));
        }
        assert!(met(steady) >= 0.95, "met {}", met(steady));
    }

    #[test]
    fn minimum_accuracy_bounds_d_and_fixed_method_is_respected() {
        let mut ctl = controller(ControllerConfig::default());
        let req = FrameRequest {
            max_error_mad_covered: Some(0.0045),
            // An impossible deadline.
            ..request(0.001, 1.0, MethodChoice::Fixed(Method::Ics))
        };
        let mut last = None;
        for _ in 0..5 {
            let d = ctl.decide(&req);
            assert_eq!(d.chosen.method, Method::Ics);
            assert!(d.error_mad_covered <= 0.0045, "{}", d.error_mad_covered);
            assert!(d.chosen.slice_distance <= 1.0);
            last = Some(d);
        }
        let last = last.unwrap();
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

    /// A hold says what keeps the next more accurate point out, with the numbers that decide
    /// it; at the most accurate point it says there is nothing finer to take.
    #[test]
    fn a_hold_names_the_point_it_does_not_take() {
        let mut ctl = controller(informed());
        let req = request(0.04, 1.0, MethodChoice::Auto);
        for _ in 0..60 {
            one_frame(&mut ctl, &req, 1.0, |cost, _| cost);
        }
        let d = ctl.decide(&req);
        assert!(d.reason.starts_with("hold: "), "{}", d.reason);
        let pos = ctl.points().iter().position(|p| p.settings() == d.chosen);
        let finer = ctl.points()[pos.unwrap() - 1].settings();
        let upgrade_budget = d.budget_s * (1.0 - ctl.config().upgrade_margin);
        let predicted = ctl.predict(&finer, &req);
        assert!(predicted > upgrade_budget, "{finer} fits: {predicted}");
        let said = format!(
            "the next more accurate, {finer}, predicted {} > {} (budget less margin)",
            ms(predicted),
            ms(upgrade_budget)
        );
        assert!(
            d.reason.ends_with(&said),
            "{} does not end with {said}",
            d.reason
        );

        let mut easy = controller(informed());
        let slow = request(10.0, 1.0, MethodChoice::Auto);
        let top = (0..10).map(|_| easy.decide(&slow)).last().unwrap();
        assert_eq!(top.chosen, easy.points()[0].settings());
        assert!(
            top.reason.ends_with("; the most accurate point allowed"),
            "{}",
            top.reason
        );
    }

    #[test]
    fn share_halves_the_budget() {
        let mut a = controller(informed());
        let mut b = controller(informed());
        let da = a.decide(&request(0.04, 1.0, MethodChoice::Auto));
        let db = b.decide(&request(0.04, 0.5, MethodChoice::Auto));
        assert!((db.budget_s - da.budget_s / 2.0).abs() < 1e-12);
        assert!(db.predicted_s <= db.budget_s);
        assert!(db.error_mad_covered >= da.error_mad_covered);
    }

    #[test]
    fn predictions_follow_the_slices_the_renderer_reports() {
        // A renderer that skips two thirds of every frame's slices (empty space, a crop box):
        // a model that counted the diagonal would think every point three times dearer.
        let mut ctl = controller(informed());
        let req = request(0.04, 1.0, MethodChoice::Auto);
        let mut last = None;
        for _ in 0..60 {
            last = Some(one_frame(&mut ctl, &req, 1.0 / 3.0, |cost, _| cost));
        }
        let (d, t) = last.unwrap();
        assert!(
            (d.predicted_s - t).abs() <= 0.05 * t,
            "predicted {} vs took {t}",
            d.predicted_s
        );
        // It spends the budget the skipped slices leave on accuracy.
        let full = controller(informed()).decide(&req);
        assert!(
            d.error_mad_covered < full.error_mad_covered,
            "{d:?} vs {full:?}"
        );
        // Another volume size starts again from its diagonal.
        let other = FrameRequest {
            dims: [32, 32, 32],
            ..req
        };
        let s = d.chosen;
        let expected = ctl.model.predict(&cost_features(
            &s,
            diagonal_slices(other.dims, s.slice_distance),
            PIXELS,
        ));
        assert_eq!(ctl.predict(&s, &other), expected);
    }

    /// The spread raises the headroom only from [`MIN_SPREAD_FRAMES`] frames on, and only
    /// for its own window's frames.
    #[test]
    fn the_spread_waits_for_enough_frames_and_keeps_the_newest() {
        let mut ctl = controller(informed());
        for _ in 0..(MIN_SPREAD_FRAMES - 1) {
            ctl.spread.push(1.3);
        }
        assert_eq!(ctl.headroom(), (0.15, None), "too few frames");
        ctl.spread.push(1.3);
        let (h, q) = ctl.headroom();
        assert_eq!(q, Some(1.3));
        assert!((h - (1.0 - 1.0 / 1.3)).abs() < 1e-12, "{h}");
        // The window (100) keeps the newest: 100 frames as predicted forget the slow ones.
        for _ in 0..100 {
            ctl.spread.push(1.0);
        }
        assert_eq!(ctl.headroom(), (0.15, None));
    }

    /// 1000 frames at a fixed `deadline_s` on a machine whose frame times scatter around the
    /// truth by ± `jitter` (uniform) and, in a `spike` share of frames, take `factor` times
    /// as long. The misses and the decisions.
    fn jittery_run(
        cfg: ControllerConfig,
        deadline_s: f64,
        jitter: f64,
        spike: f64,
        factor: f64,
    ) -> (usize, Vec<Decision>) {
        let mut ctl = controller(cfg);
        let mut noise = Noise(11);
        let req = request(deadline_s, 1.0, MethodChoice::Auto);
        let mut misses = 0;
        let mut decisions = Vec::new();
        for _ in 0..1000 {
            let (d, t) = one_frame(&mut ctl, &req, 1.0, |cost, _| {
                let spiked = (noise.next() + 1.0) / 2.0 < spike;
                cost * (1.0 + jitter * noise.next()) * if spiked { factor } else { 1.0 }
            });
            misses += usize::from(t > req.deadline_s);
            decisions.push(d);
        }
        (misses, decisions)
    }

    /// On a machine whose frames scatter (±10 %, and 3 % of them half as long again: another
    /// process, the host) or scatter widely (±30 %), a fixed 15 % headroom misses 2 % of the
    /// deadlines where the most accurate point that fits sits near the budget; the headroom
    /// taken from the measured spread keeps room for the scatter and meets the 1 % target, at
    /// the price of a coarser point.
    #[test]
    fn the_headroom_grows_with_the_frame_time_spread_to_meet_the_miss_target() {
        let fixed = ControllerConfig {
            miss_target: 1.0,
            ..informed()
        };
        for (deadline, jitter, spike) in [(0.035, 0.1, 0.03), (0.045, 0.3, 0.0)] {
            let (fixed_misses, fixed_d) = jittery_run(fixed.clone(), deadline, jitter, spike, 1.5);
            let (misses, d) = jittery_run(informed(), deadline, jitter, spike, 1.5);
            let case = format!("D {deadline}, ±{jitter}, spikes {spike}");
            assert!(
                fixed_misses >= 20,
                "{case}: fixed headroom missed only {fixed_misses}"
            );
            assert!(
                misses <= 10,
                "{case}: spread headroom missed {misses} of 1000"
            );
            assert!(fixed_d.iter().all(|d| d.headroom == 0.15));
            let last = d.last().unwrap();
            assert!(
                last.headroom > 0.2 && last.headroom <= 0.5,
                "{case}: headroom {}",
                last.headroom
            );
            assert!(
                last.reason.contains("for the frame-time spread"),
                "{}",
                last.reason
            );
            let mean_error = |v: &[Decision]| {
                v[200..].iter().map(|d| d.error_mad_covered).sum::<f64>() / (v.len() - 200) as f64
            };
            assert!(
                mean_error(&d) >= mean_error(&fixed_d),
                "{case}: the spread headroom is not coarser"
            );
        }
    }

    /// The spread raises the headroom up to `max_headroom`, and a configured `headroom` above
    /// that is kept as it is.
    #[test]
    fn the_spread_headroom_is_bounded_by_max_headroom() {
        let mut ctl = controller(informed());
        assert_eq!(ctl.headroom(), (0.15, None), "no spread yet");
        for _ in 0..100 {
            ctl.spread.push(3.0);
        }
        let (h, q) = ctl.headroom();
        assert_eq!((h, q), (0.35, Some(3.0)));
        let mut high = controller(ControllerConfig {
            headroom: 0.5,
            ..informed()
        });
        for _ in 0..100 {
            high.spread.push(1.2);
        }
        assert_eq!(high.headroom(), (0.5, None));
    }

    /// Where frame times are as predicted (±3 %), the spread asks for less than `headroom`:
    /// every decision is the one a fixed headroom makes.
    #[test]
    fn a_quiet_machine_keeps_the_configured_headroom() {
        let fixed = ControllerConfig {
            miss_target: 1.0,
            ..informed()
        };
        let (fm, fd) = jittery_run(fixed, 0.033, 0.03, 0.0, 1.0);
        let (m, d) = jittery_run(informed(), 0.033, 0.03, 0.0, 1.0);
        assert_eq!((fm, m), (0, 0));
        for (a, b) in fd.iter().zip(&d) {
            assert_eq!((a.chosen, a.budget_s), (b.chosen, b.budget_s));
            assert_eq!(b.headroom, 0.15);
            assert!(!b.reason.contains("spread"), "{}", b.reason);
        }
    }
}
