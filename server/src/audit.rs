//! The audit: the server checks its own accuracy claim while it runs.
//!
//! Every frame carries an estimated error: the frontier's, measured offline by the trade study,
//! corrected by the stream's calibration. The audit takes a recently rendered volume with the
//! exact scene and settings of its published frame, renders its converged reference (the same
//! family at the frontier's reference slice distance, default mode; [`reference_scene`]) with
//! the same renderer, and measures the frame's error by the product's one measure
//! ([`renderer::metrics::error`], [`renderer::metrics::ERROR_METRIC`]). The result goes to the
//! stream's controller, which corrects its estimates ([`crate::calibration`]), and to the API,
//! `/metrics` and the dashboard ([`AuditStats`]).
//!
//! A reference frame costs many live frames (at `d = 0.125` it walks 8 to 48 times the slices
//! of a live frame), so the render thread never renders it in one go. It renders it a few
//! slices at a time ([`crate::render::StepJob`]: the reference keeps its light buffers and its
//! accumulated image between pieces, so no piece repeats another's work) in the time it has
//! left between frames:
//!
//! - **Slack** ([`slack_s`]): a piece may start only if it ends before the next frame must
//!   start to meet its deadline: before the next expected volume (the stream's period after
//!   its last arrival, less three jitters) plus what that volume's deadline leaves after the
//!   predicted frame times of every active stream. A piece is sized ([`PiecePlanner`]) to use
//!   at most `slack_fraction` of it, with a cost model of its own fitted on the pieces rendered.
//! - **Duty cycle** ([`DutyCycle`]): audit time is at most `duty_cycle` of render time: every
//!   rendered frame earns `duty_cycle × its time` of credit, every piece spends its time, and a
//!   piece starts only on positive credit, so after any run
//!   `audit time ≤ duty_cycle × render time + one piece`.
//!
//! One audit runs at a time, server-wide; streams take turns. Memory: the audited volume and
//! its reference image (one volume and one frame, server-wide).

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, MutexGuard};

use protocol::Volume;
use renderer::metrics::{ERROR_METRIC, reference_scene};
use renderer::{Frame, Scene};
use serde::{Deserialize, Serialize};

use crate::calibration::{Applied, AuditOutcome};
use crate::config::in_range;
use crate::controller::Decision;
use crate::cost_model::{COST_NOISE_S, CostModel};
use crate::render::StepJob;
use crate::scene::Settings;
use crate::stats::StreamStats;

/// The credit a long run without audits can save up: `duty_cycle` times this much render time
/// (so a burst of audit work after a quiet spell stays bounded).
pub const DUTY_WINDOW_S: f64 = 30.0;

/// A stream's next volume is expected this many jitters (EWMA of the inter-arrival deviation)
/// before its period is over.
pub const JITTER_MARGIN: f64 = 3.0;

/// Tuning of the audit (`[audit]` in the config file). Every field is also a flag of
/// `server serve` ([`AuditArgs`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AuditConfig {
    /// Audit the live frames at all.
    pub enabled: bool,
    /// Largest share of the render thread's time spent on audits, as a fraction of the time
    /// spent rendering frames ((0, 1]).
    pub duty_cycle: f64,
    /// A piece of a reference frame may use at most this fraction of the slack before the next
    /// frame must start ((0, 1]).
    pub slack_fraction: f64,
    /// Slice distance of the references (voxels); absent: the frontier's
    /// `reference_slice_distance`, the one its errors were measured at.
    pub reference_slice_distance: Option<f32>,
    /// Audits kept per stream for the API and the dashboard (1–10000).
    pub records_kept: usize,
    /// An audit not finished this long after it started is abandoned (and counted), so that a
    /// stream whose render thread never has slack does not hold a volume forever (seconds).
    pub max_age_s: f64,
}

impl Default for AuditConfig {
    fn default() -> Self {
        AuditConfig {
            enabled: true,
            duty_cycle: 0.05,
            slack_fraction: 0.5,
            reference_slice_distance: None,
            records_kept: 64,
            max_age_s: 120.0,
        }
    }
}

impl AuditConfig {
    /// Range checks, naming the config key.
    pub fn validate(&self) -> Result<(), String> {
        let unit = |key: &str, v: f64| {
            if v > 0.0 && v <= 1.0 {
                Ok(())
            } else {
                Err(format!("{key} = {v} must be in (0, 1]"))
            }
        };
        unit("audit.duty_cycle", self.duty_cycle)?;
        unit("audit.slack_fraction", self.slack_fraction)?;
        if let Some(d) = self.reference_slice_distance {
            in_range(
                "audit.reference_slice_distance",
                d,
                renderer::scene::MIN_SLICE_DISTANCE,
                renderer::scene::MAX_SLICE_DISTANCE,
            )?;
        }
        in_range("audit.records_kept", self.records_kept, 1, 10_000)?;
        if !(self.max_age_s > 0.0 && self.max_age_s <= 86_400.0) {
            return Err(format!(
                "audit.max_age_s = {} must be in (0, 86400] seconds",
                self.max_age_s
            ));
        }
        Ok(())
    }
}

/// The audit's command-line flags (`#[command(flatten)]` in the server binary); each overrides
/// its `[audit]` key.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct AuditArgs {
    /// Do not audit the live frames (config `audit.enabled = false`).
    #[arg(long)]
    pub no_audit: bool,
    /// Audit time as a fraction of render time, (0, 1] [default: 0.05].
    #[arg(long, value_name = "FRACTION")]
    pub audit_duty_cycle: Option<f64>,
    /// Fraction of the slack before the next frame an audit piece may use, (0, 1] [default: 0.5].
    #[arg(long, value_name = "FRACTION")]
    pub audit_slack_fraction: Option<f64>,
    /// Slice distance of the audit's references (voxels) [default: the frontier's].
    #[arg(long, value_name = "VOXELS")]
    pub audit_reference_d: Option<f32>,
    /// Audits kept per stream for the API and the dashboard [default: 64].
    #[arg(long)]
    pub audit_records_kept: Option<usize>,
    /// Abandon an audit not finished this long after it started (seconds) [default: 120].
    #[arg(long, value_name = "SECONDS")]
    pub audit_max_age: Option<f64>,
}

impl AuditArgs {
    /// Writes the flags that were given into `cfg`.
    pub fn apply(&self, cfg: &mut AuditConfig) {
        if self.no_audit {
            cfg.enabled = false;
        }
        crate::set_given!(cfg.duty_cycle, self.audit_duty_cycle);
        crate::set_given!(cfg.slack_fraction, self.audit_slack_fraction);
        crate::set_given!(
            cfg.reference_slice_distance,
            self.audit_reference_d.map(Some)
        );
        crate::set_given!(cfg.records_kept, self.audit_records_kept);
        crate::set_given!(cfg.max_age_s, self.audit_max_age);
    }
}

/// What the render thread knows of one stream when it has time to spare.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Outlook {
    /// Seconds since the stream's last volume arrived (`None`: none yet).
    pub since_arrival_s: Option<f64>,
    /// The stream's inter-arrival period (`None`: no rate, a volume may come at any time).
    pub period_s: Option<f64>,
    pub jitter_s: f64,
    /// The deadline of the stream's next frame.
    pub deadline_s: f64,
    /// The predicted render-thread time of the stream's next frame.
    pub predicted_s: f64,
}

/// How long the render thread may spend on other work before a frame that has to meet its
/// deadline must start: for each stream, the time to its next expected volume plus what the
/// deadline leaves after every stream's next frame, at the tightest stream. A stream whose
/// frames cannot meet the deadline gets no more than the time to its next volume: an audit
/// never makes a late frame later.
pub fn slack_s(streams: &[Outlook]) -> f64 {
    let busy: f64 = streams.iter().map(|s| s.predicted_s.max(0.0)).sum();
    streams
        .iter()
        .map(|s| {
            let until_next = match (s.period_s, s.since_arrival_s) {
                (Some(p), Some(t)) => (p - t - JITTER_MARGIN * s.jitter_s).max(0.0),
                _ => 0.0,
            };
            until_next + (s.deadline_s - busy).max(0.0)
        })
        .fold(f64::INFINITY, f64::min)
}

/// The duty-cycle bound: audit time ≤ `fraction` × render time (+ one piece).
#[derive(Debug, Clone, PartialEq)]
pub struct DutyCycle {
    fraction: f64,
    credit_s: f64,
    /// Seconds spent on audits and on frames since the start.
    pub audit_s: f64,
    pub render_s: f64,
}

impl DutyCycle {
    pub fn new(fraction: f64) -> Self {
        DutyCycle {
            fraction: fraction.clamp(0.0, 1.0),
            credit_s: 0.0,
            audit_s: 0.0,
            render_s: 0.0,
        }
    }

    /// A frame took `secs` of the render thread.
    pub fn rendered(&mut self, secs: f64) {
        if secs.is_finite() && secs > 0.0 {
            self.render_s += secs;
            self.credit_s =
                (self.credit_s + self.fraction * secs).min(self.fraction * DUTY_WINDOW_S);
        }
    }

    /// Whether audit work may start now.
    pub fn has_credit(&self) -> bool {
        self.credit_s > 0.0
    }

    /// Audit work took `secs`.
    pub fn spent(&mut self, secs: f64) {
        if secs.is_finite() && secs > 0.0 {
            self.audit_s += secs;
            self.credit_s -= secs;
        }
    }

    /// Audit time over render time so far.
    pub fn measured(&self) -> f64 {
        if self.render_s > 0.0 {
            self.audit_s / self.render_s
        } else {
            0.0
        }
    }
}

/// The cost of a piece of a reference frame: `t ≈ a + b·S + c·S·P` (`S` steps, i.e. slices,
/// of the reference, `P` its pixels), the controller's [`CostModel`] (RLS with forgetting) on
/// regressors of its own: a piece pays a fixed cost (the call, one fork-join per slice on the
/// CPU path) besides its slices.
#[derive(Debug, Clone)]
pub struct PiecePlanner {
    model: CostModel,
}

/// Forgetting of the piece cost model: reference pieces are few, keep most of what they said.
const PIECE_FORGETTING: f64 = 0.95;

fn piece_features(steps: u32, pixels: u64) -> [f64; 3] {
    let s = f64::from(steps.max(1));
    [1.0, s * 1e-3, s * pixels as f64 * 1e-6]
}

impl PiecePlanner {
    /// `per_slice_pixel_s`: seconds per million slice-pixels to start from (the stream's own
    /// cost model knows it for live frames).
    pub fn new(per_slice_pixel_s: f64) -> Self {
        // 1 ms a piece and 10 µs a slice before anything is measured: pessimistic on a fast
        // machine, so the first piece is small; each piece refits.
        let prior = [1e-3, 1e-2, per_slice_pixel_s.max(COST_NOISE_S * 1e-3)];
        PiecePlanner {
            model: CostModel::new(prior, PIECE_FORGETTING),
        }
    }

    /// Predicted seconds of `steps` steps of a frame of `pixels` pixels.
    pub fn predict(&self, steps: u32, pixels: u64) -> f64 {
        self.model.predict(&piece_features(steps, pixels))
    }

    /// The most steps (at most `steps_left`) of a frame of `pixels` pixels predicted to take at
    /// most `allowed_s`; `None` when not even one is.
    pub fn steps_within(&self, allowed_s: f64, steps_left: u32, pixels: u64) -> Option<u32> {
        let fits = |steps: u32| self.predict(steps, pixels) <= allowed_s;
        if steps_left == 0 || !fits(1) {
            return None;
        }
        let (mut lo, mut hi) = (1u32, steps_left);
        while lo < hi {
            let mid = lo + (hi - lo).div_ceil(2);
            if fits(mid) {
                lo = mid;
            } else {
                hi = mid - 1;
            }
        }
        Some(lo)
    }

    /// `steps` steps of a frame of `pixels` pixels took `secs`.
    pub fn learn(&mut self, steps: u32, pixels: u64, secs: f64) {
        self.model.update(&piece_features(steps, pixels), secs);
    }
}

/// A frame the render thread offers for audit: the volume it rendered, the scene it rendered it
/// with (the controller's settings applied), the frame as published and the decision it was
/// rendered under.
#[derive(Debug, Clone)]
pub struct Candidate {
    pub stream: String,
    pub volume: Arc<Volume>,
    pub scene: Scene,
    pub frame: Arc<Frame>,
    pub decision: Decision,
    /// The stream's minimum accuracy when the frame was rendered.
    pub bound: Option<f64>,
    /// [`crate::calibration::picture_key`] of the frame.
    pub picture: u64,
    pub sequence: u64,
}

/// One audited frame, as the API serves it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AuditRecord {
    /// The decision frame of the audited frame (the `frame` of its published metadata).
    pub frame: u64,
    /// The volume's sequence number.
    pub sequence: u64,
    pub settings: Settings,
    /// The error the audit measured ([`ERROR_METRIC`]) against the reference.
    pub measured_error_mad_covered: f64,
    /// The error the frame was published with: the frontier's, as calibrated then.
    pub estimated_error_mad_covered: f64,
    /// The frontier's error of the settings.
    pub frontier_error_mad_covered: f64,
    /// `measured / estimated`: above 1, the frame was worse than it claimed.
    pub ratio: f64,
    /// The minimum accuracy when the frame was rendered.
    pub bound: Option<f64>,
    /// Whether the measured error exceeded the bound.
    pub exceeded: bool,
    /// Whether the controller's calibration took it (not when the stream's picture had changed
    /// since the frame).
    pub applied: bool,
    /// The audits' correction of the frontier's error for these settings after this audit.
    pub error_scale_after: f64,
    pub reference_slice_distance: f32,
    /// Pieces the reference was rendered in, and their total render-thread time.
    pub pieces: u32,
    pub cost_s: f64,
    /// Server uptime when the audit started and when it finished (seconds).
    pub started_s: f64,
    pub finished_s: f64,
}

/// An audit under way, as the API serves it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AuditProgress {
    pub frame: u64,
    /// Steps (slices) of the reference rendered, of `steps`.
    pub steps_done: u32,
    pub steps: u32,
    pub pieces: u32,
}

/// One stream's audits (in `StreamStats::audit`, `/api/streams`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AuditStats {
    /// The error measure of every error here: [`ERROR_METRIC`].
    pub error_metric: String,
    /// Frames audited.
    pub audited: u64,
    /// Audits whose measured error exceeded the stream's minimum accuracy.
    pub exceeded: u64,
    /// Audits given up (too old, or the renderer refused the reference).
    pub abandoned: u64,
    /// Render-thread seconds spent on this stream's audits.
    pub seconds: f64,
    /// Geometric mean of `measured / estimated` over the kept audits.
    pub mean_ratio: Option<f64>,
    pub last: Option<AuditRecord>,
    pub in_progress: Option<AuditProgress>,
    /// The newest audits, oldest first (`audit.records_kept`).
    pub recent: Vec<AuditRecord>,
}

impl Default for AuditStats {
    fn default() -> Self {
        AuditStats {
            error_metric: ERROR_METRIC.to_owned(),
            audited: 0,
            exceeded: 0,
            abandoned: 0,
            seconds: 0.0,
            mean_ratio: None,
            last: None,
            in_progress: None,
            recent: Vec::new(),
        }
    }
}

/// The render thread's time on audits against its time on frames (in `ServerStatus::audit`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct AuditTotals {
    pub enabled: bool,
    /// The configured bound (`audit.duty_cycle`).
    pub duty_cycle: f64,
    /// `audit_s / render_s` so far.
    pub measured_duty_cycle: f64,
    pub audit_s: f64,
    pub render_s: f64,
}

#[derive(Debug, Default)]
struct AuditsInner {
    streams: BTreeMap<String, AuditStats>,
    totals: AuditTotals,
}

/// Every stream's audits: the render thread writes, the handle reads (short lock, copies out).
#[derive(Debug)]
pub struct Audits {
    inner: Mutex<AuditsInner>,
    kept: usize,
}

impl Audits {
    pub fn new(cfg: &AuditConfig) -> Self {
        Audits {
            inner: Mutex::new(AuditsInner {
                streams: BTreeMap::new(),
                totals: AuditTotals {
                    enabled: cfg.enabled,
                    duty_cycle: cfg.duty_cycle,
                    ..AuditTotals::default()
                },
            }),
            kept: cfg.records_kept.max(1),
        }
    }

    fn lock(&self) -> MutexGuard<'_, AuditsInner> {
        // Whole values are replaced or pushed: a panic cannot leave one half-written.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn with<R>(&self, stream: &str, f: impl FnOnce(&mut AuditStats) -> R) -> R {
        let mut g = self.lock();
        f(g.streams.entry(stream.to_owned()).or_default())
    }

    fn progress(&self, stream: &str, p: Option<AuditProgress>, secs: f64) {
        self.with(stream, |s| {
            s.in_progress = p;
            s.seconds += secs;
        });
    }

    fn completed(&self, stream: &str, r: AuditRecord) {
        let kept = self.kept;
        self.with(stream, |s| {
            s.audited += 1;
            s.exceeded += u64::from(r.exceeded);
            s.in_progress = None;
            if s.recent.len() >= kept {
                s.recent.remove(0);
            }
            s.last = Some(r.clone());
            s.recent.push(r);
            let logs: Vec<f64> = s
                .recent
                .iter()
                .filter(|r| r.ratio > 0.0 && r.ratio.is_finite())
                .map(|r| r.ratio.ln())
                .collect();
            s.mean_ratio =
                (!logs.is_empty()).then(|| (logs.iter().sum::<f64>() / logs.len() as f64).exp());
        });
    }

    fn abandoned(&self, stream: &str, secs: f64) {
        self.with(stream, |s| {
            s.abandoned += 1;
            s.seconds += secs;
            s.in_progress = None;
        });
    }

    fn totals(&self, duty: &DutyCycle) {
        let mut g = self.lock();
        g.totals.audit_s = duty.audit_s;
        g.totals.render_s = duty.render_s;
        g.totals.measured_duty_cycle = duty.measured();
    }

    /// Writes the stream's audit figures into `stats`.
    pub fn fill(&self, stream: &str, stats: &mut StreamStats) {
        if let Some(s) = self.lock().streams.get(stream) {
            stats.audit = s.clone();
        }
    }

    pub fn totals_now(&self) -> AuditTotals {
        self.lock().totals.clone()
    }
}

/// A piece of the reference to render now: its next `steps` steps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Piece {
    pub steps: u32,
}

/// An audit under way.
#[derive(Debug)]
struct Job {
    cand: Candidate,
    reference: Scene,
    reference_d: f32,
    /// The reference's stepped frame (begun by the render thread at the first piece).
    steps: Option<StepJob>,
    /// The reference's slices, estimated from the frame's depth (what a renderer that renders
    /// a frame only whole is modelled with).
    slices: u32,
    pieces: u32,
    cost_s: f64,
    started_s: f64,
}

impl Job {
    fn progress(&self) -> AuditProgress {
        let (steps_done, steps) = self
            .steps
            .as_ref()
            .map_or((0, 0), |s| (s.steps_done(), s.steps()));
        AuditProgress {
            frame: self.cand.decision.frame,
            steps_done,
            steps,
            pieces: self.pieces,
        }
    }
}

/// What a finished audit gives back: the record and what the calibration takes.
#[derive(Debug, Clone, PartialEq)]
pub struct Finished {
    pub stream: String,
    pub outcome: AuditOutcome,
    pub record: AuditRecord,
}

/// Why [`Auditor::next_piece`] returned nothing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Idle {
    /// No audit under way.
    NoJob,
    /// The duty cycle is spent until more frames are rendered.
    NoCredit,
    /// Not even one step fits in the slack now.
    NoSlack,
}

/// The render thread's audit state: the duty cycle, the piece cost model, the audit under way
/// and whose turn is next. Pure bookkeeping: the caller renders the pieces and keeps the clock,
/// so the scheduling is tested on a virtual clock.
#[derive(Debug)]
pub struct Auditor {
    cfg: AuditConfig,
    pub duty: DutyCycle,
    planner: Option<PiecePlanner>,
    job: Option<Job>,
    /// Audits started per stream (whose turn is next).
    started: BTreeMap<String, u64>,
}

impl Auditor {
    pub fn new(cfg: AuditConfig) -> Self {
        Auditor {
            duty: DutyCycle::new(cfg.duty_cycle),
            cfg,
            planner: None,
            job: None,
            started: BTreeMap::new(),
        }
    }

    pub fn config(&self) -> &AuditConfig {
        &self.cfg
    }

    /// A frame took `secs` of the render thread: it earns audit credit, and the totals the API
    /// shows follow (also between audits, and with auditing off).
    pub fn rendered(&mut self, secs: f64, audits: &Audits) {
        self.duty.rendered(secs);
        audits.totals(&self.duty);
    }

    /// The stream whose audit is under way.
    pub fn busy_with(&self) -> Option<&str> {
        self.job.as_ref().map(|j| j.cand.stream.as_str())
    }

    /// Whether there is audit work the render thread could do now (an audit under way and
    /// credit left).
    pub fn has_work(&self) -> bool {
        self.job.is_some() && self.duty.has_credit()
    }

    /// Whether a frame of `stream` just rendered should be audited: auditing is on, nothing is
    /// under way, there is credit, and among the `active` streams none has had fewer audits.
    pub fn wants(&self, stream: &str, active: &[String]) -> bool {
        if !self.cfg.enabled || self.job.is_some() || !self.duty.has_credit() {
            return false;
        }
        let count = |s: &str| self.started.get(s).copied().unwrap_or(0);
        let mine = count(stream);
        active.iter().all(|s| s == stream || count(s) >= mine)
    }

    /// Starts auditing `cand` at reference distance `reference_d`. `per_slice_pixel_s` seeds
    /// the piece cost model the first time (the stream's cost model for live frames).
    pub fn start(
        &mut self,
        cand: Candidate,
        reference_d: f32,
        per_slice_pixel_s: f64,
        now_s: f64,
        audits: &Audits,
    ) {
        let reference = reference_scene(&cand.scene, reference_d);
        // The depth the frame walked, at the reference's d.
        let depth =
            f64::from(cand.frame.stats.slices.max(1)) * f64::from(cand.scene.slice_distance);
        let slices = (depth / f64::from(reference_d.max(1e-3)))
            .ceil()
            .clamp(1.0, 1e6) as u32;
        if self.planner.is_none() {
            self.planner = Some(PiecePlanner::new(per_slice_pixel_s));
        }
        *self.started.entry(cand.stream.clone()).or_default() += 1;
        self.job = Some(Job {
            reference,
            reference_d,
            steps: None,
            slices,
            pieces: 0,
            cost_s: 0.0,
            started_s: now_s,
            cand,
        });
        if let Some((stream, p)) = self.progress() {
            audits.progress(&stream, Some(p), 0.0);
        }
    }

    /// The audit under way, as the API shows it.
    pub fn progress(&self) -> Option<(String, AuditProgress)> {
        self.job
            .as_ref()
            .map(|j| (j.cand.stream.clone(), j.progress()))
    }

    /// The reference still to be begun ([`Auditor::begun`]): its volume and scene.
    pub fn to_begin(&self) -> Option<(&Volume, &Scene)> {
        self.job
            .as_ref()
            .filter(|j| j.steps.is_none())
            .map(|j| (&*j.cand.volume, &j.reference))
    }

    /// The renderer began the reference's stepped frame.
    pub fn begun(&mut self, steps: StepJob) {
        if let Some(j) = &mut self.job {
            j.steps = Some(steps);
        }
    }

    /// The next piece to render within `slack_s`, or why there is none now. A renderer that
    /// renders a frame only whole ([`StepJob::is_granular`]) gets it only when it all fits.
    pub fn next_piece(&self, slack_s: f64) -> Result<Piece, Idle> {
        let job = self.job.as_ref().ok_or(Idle::NoJob)?;
        let steps = job.steps.as_ref().ok_or(Idle::NoJob)?;
        if !self.duty.has_credit() {
            return Err(Idle::NoCredit);
        }
        let planner = self.planner.as_ref().ok_or(Idle::NoJob)?;
        let allowed = slack_s * self.cfg.slack_fraction;
        let left = steps.steps_left();
        let n = if steps.is_granular() {
            planner.steps_within(allowed, left, steps.pixels())
        } else {
            (planner.predict(job.slices, steps.pixels()) <= allowed).then_some(left)
        };
        n.map(|steps| Piece { steps }).ok_or(Idle::NoSlack)
    }

    /// The volume and the stepped frame the next piece is rendered from.
    pub fn stepping(&mut self) -> Option<(&Volume, &mut StepJob)> {
        let j = self.job.as_mut()?;
        let steps = j.steps.as_mut()?;
        Some((&*j.cand.volume, steps))
    }

    /// A piece was rendered in `secs` (`done`: `steps` steps, and the reference when they were
    /// its last); when it was the last, the audit's result. The result is also recorded in
    /// `audits`; the caller gives `outcome` to the stream's controller and reports what it did
    /// with [`Auditor::applied`].
    pub fn piece_done(
        &mut self,
        steps: u32,
        reference: Option<&Frame>,
        secs: f64,
        now_s: f64,
        audits: &Audits,
    ) -> Option<Finished> {
        self.duty.spent(secs);
        audits.totals(&self.duty);
        let job = self.job.as_mut()?;
        let Some(job_steps) = &job.steps else {
            return self.abandon(audits, secs);
        };
        let pixels = job_steps.pixels();
        let modelled = if job_steps.is_granular() {
            steps
        } else {
            job.slices
        };
        job.pieces += 1;
        job.cost_s += secs;
        if let Some(p) = self.planner.as_mut()
            && steps > 0
        {
            p.learn(modelled, pixels, secs);
        }
        let stream = job.cand.stream.clone();
        let progress = job.progress();
        let Some(reference) = reference else {
            audits.progress(&stream, Some(progress), secs);
            return None;
        };
        audits.progress(&stream, None, secs);
        let job = self.job.take()?;
        let f = &job.cand.frame;
        let measured = match renderer::metrics::error(f.width, f.height, &f.rgba, &reference.rgba) {
            Ok(e) => e,
            Err(e) => {
                tracing::warn!(stream = %stream, error = %e, "audit: frame and reference differ in size");
                audits.abandoned(&stream, 0.0);
                return None;
            }
        };
        let d = &job.cand.decision;
        let estimated = d.error_mad_covered;
        let record = AuditRecord {
            frame: d.frame,
            sequence: job.cand.sequence,
            settings: d.chosen,
            measured_error_mad_covered: measured,
            estimated_error_mad_covered: estimated,
            frontier_error_mad_covered: d.frontier_error_mad_covered,
            ratio: if estimated > 0.0 {
                measured / estimated
            } else {
                f64::INFINITY
            },
            bound: job.cand.bound,
            exceeded: job.cand.bound.is_some_and(|b| measured > b),
            applied: false,
            error_scale_after: d.error_scale,
            reference_slice_distance: job.reference_d,
            pieces: job.pieces,
            cost_s: job.cost_s,
            started_s: job.started_s,
            finished_s: now_s,
        };
        Some(Finished {
            outcome: AuditOutcome {
                frame: d.frame,
                settings: d.chosen,
                frontier_error: d.frontier_error_mad_covered,
                measured_error: measured,
                picture: job.cand.picture,
            },
            record,
            stream,
        })
    }

    /// Records a finished audit with what the stream's controller did with it (`None`: the
    /// stream has no controller any more) and the scale it has now for the audited settings.
    pub fn applied(
        &self,
        mut done: Finished,
        applied: Option<Applied>,
        scale_after: f64,
        audits: &Audits,
    ) -> AuditRecord {
        done.record.applied = matches!(applied, Some(Applied::Calibrated { .. }));
        done.record.error_scale_after = scale_after;
        audits.completed(&done.stream, done.record.clone());
        done.record
    }

    /// Gives the audit under way up when it is older than `max_age_s` (or at once with
    /// `force`, e.g. the renderer refused its reference).
    pub fn give_up(&mut self, now_s: f64, force: bool, audits: &Audits) -> bool {
        let old = self
            .job
            .as_ref()
            .is_some_and(|j| force || now_s - j.started_s > self.cfg.max_age_s);
        if old {
            if let Some(j) = &self.job {
                tracing::info!(stream = %j.cand.stream, frame = j.cand.decision.frame, "audit abandoned");
            }
            self.abandon(audits, 0.0);
        }
        old
    }

    fn abandon(&mut self, audits: &Audits, secs: f64) -> Option<Finished> {
        if let Some(j) = self.job.take() {
            audits.abandoned(&j.cand.stream, secs);
        }
        None
    }
}

pub(crate) mod metrics;

#[cfg(test)]
mod tests;
