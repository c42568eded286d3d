//! Deadline tracking and statistics: inter-arrival EWMA and jitter, data rate, bounded sample
//! windows with percentiles, and the serialisable per-stream snapshot the handle returns.
//!
//! Times here are plain `f64` seconds on whatever clock the caller uses (`Instant` differences in
//! the server, a virtual clock in tests), so all of it is testable without sleeping.

use std::collections::{BTreeMap, VecDeque};
use std::sync::Mutex;

use serde::{Deserialize, Serialize};

use crate::budget::MemoryStatus;
use crate::controller::Decision;
use crate::scene::{SceneRequest, Settings};

/// Exponentially weighted moving average; the first sample initialises it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ewma {
    alpha: f64,
    value: Option<f64>,
}

impl Ewma {
    pub fn new(alpha: f64) -> Self {
        Ewma {
            alpha: alpha.clamp(1e-3, 1.0),
            value: None,
        }
    }

    pub fn push(&mut self, x: f64) -> f64 {
        let v = match self.value {
            None => x,
            Some(v) => v + self.alpha * (x - v),
        };
        self.value = Some(v);
        v
    }

    pub fn get(&self) -> Option<f64> {
        self.value
    }
}

/// p50 / p95 / p99 / max of a window of samples.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Percentiles {
    pub count: usize,
    pub p50: f64,
    pub p95: f64,
    pub p99: f64,
    pub max: f64,
}

/// The last `cap` samples, for percentiles. Bounded: one push never grows it past `cap`.
#[derive(Debug, Clone)]
pub struct Window {
    buf: VecDeque<f64>,
    cap: usize,
}

impl Window {
    pub fn new(cap: usize) -> Self {
        let cap = cap.max(1);
        Window {
            buf: VecDeque::with_capacity(cap.min(4096)),
            cap,
        }
    }

    pub fn push(&mut self, x: f64) {
        if !x.is_finite() {
            return;
        }
        if self.buf.len() == self.cap {
            self.buf.pop_front();
        }
        self.buf.push_back(x);
    }

    pub fn len(&self) -> usize {
        self.buf.len()
    }

    pub fn is_empty(&self) -> bool {
        self.buf.is_empty()
    }

    fn sorted(&self) -> Vec<f64> {
        let mut v: Vec<f64> = self.buf.iter().copied().collect();
        v.sort_by(f64::total_cmp);
        v
    }

    /// Nearest-rank percentiles.
    pub fn percentiles(&self) -> Percentiles {
        if self.buf.is_empty() {
            return Percentiles::default();
        }
        let v = self.sorted();
        Percentiles {
            count: v.len(),
            p50: nearest_rank(&v, 0.50),
            p95: nearest_rank(&v, 0.95),
            p99: nearest_rank(&v, 0.99),
            max: v[v.len() - 1],
        }
    }

    /// The nearest-rank `q` quantile (`None` while empty).
    pub fn quantile(&self, q: f64) -> Option<f64> {
        (!self.buf.is_empty()).then(|| nearest_rank(&self.sorted(), q))
    }
}

/// The nearest-rank `q` quantile of sorted, non-empty `v`.
fn nearest_rank(v: &[f64], q: f64) -> f64 {
    let r = (q.clamp(0.0, 1.0) * v.len() as f64).ceil() as usize;
    v[r.clamp(1, v.len()) - 1]
}

/// Inter-arrival tracking of one stream.
///
/// The period that sets the deadline is the mean inter-arrival time over the last `window`
/// arrivals: it ignores how arrivals are bunched (a sender or a loaded host delivering two
/// volumes back to back and then none), which would pull an EWMA of single gaps far below
/// the real period. The EWMA of single gaps and the jitter (EWMA of the absolute deviation
/// of a gap from the period, as RFC 3550 does for RTP) are reported alongside.
#[derive(Debug, Clone)]
pub struct ArrivalTracker {
    times: VecDeque<f64>,
    window: usize,
    gap: Ewma,
    jitter: Ewma,
    bytes_per_volume: Ewma,
}

/// A stream whose volumes arrive further apart than this is treated as having no rate (a pause,
/// a single snapshot): its deadline is the latency budget alone, until volumes flow again.
pub const MAX_TRACKED_PERIOD_S: f64 = 10.0;

/// Default number of arrivals the period is averaged over.
pub const DEFAULT_RATE_WINDOW: usize = 6;

impl ArrivalTracker {
    /// `alpha` is the EWMA weight of the newest gap; `window` (≥ 2) the arrivals the period is
    /// averaged over: 6 follows a rate step within 5 volumes.
    pub fn new(alpha: f64, window: usize) -> Self {
        let window = window.max(2);
        ArrivalTracker {
            times: VecDeque::with_capacity(window),
            window,
            gap: Ewma::new(alpha),
            jitter: Ewma::new(alpha.min(0.25)),
            bytes_per_volume: Ewma::new(alpha),
        }
    }

    /// Records an arrival at time `t_s` of a volume of `bytes` payload bytes.
    pub fn arrive(&mut self, t_s: f64, bytes: usize) {
        self.bytes_per_volume.push(bytes as f64);
        if let Some(&last) = self.times.back() {
            let dt = (t_s - last).max(0.0);
            if dt > MAX_TRACKED_PERIOD_S {
                self.times.clear();
            } else {
                let before = self.period_s().unwrap_or(dt);
                self.gap.push(dt);
                self.jitter.push((dt - before).abs());
            }
        }
        if self.times.len() == self.window {
            self.times.pop_front();
        }
        self.times.push_back(t_s);
    }

    /// Mean inter-arrival time over the window, once two volumes arrived.
    pub fn period_s(&self) -> Option<f64> {
        let (first, last) = (self.times.front()?, self.times.back()?);
        let n = self.times.len();
        (n >= 2 && last > first).then(|| (last - first) / (n - 1) as f64)
    }

    /// EWMA of single inter-arrival gaps.
    pub fn gap_ewma_s(&self) -> Option<f64> {
        self.gap.get()
    }

    pub fn jitter_s(&self) -> f64 {
        self.jitter.get().unwrap_or(0.0)
    }

    pub fn volumes_per_s(&self) -> f64 {
        self.period_s().map_or(0.0, |p| 1.0 / p)
    }

    pub fn mb_per_s(&self) -> f64 {
        self.bytes_per_volume.get().unwrap_or(0.0) * self.volumes_per_s() * 1e-6
    }

    /// `D = min(inter-arrival period, latency budget)`.
    pub fn deadline_s(&self, latency_budget_s: f64) -> f64 {
        deadline_s(self.period_s(), latency_budget_s)
    }
}

/// A frame's deadline `D = min(inter-arrival period, latency budget)`; the budget alone while
/// the stream has no rate.
pub fn deadline_s(period_s: Option<f64>, latency_budget_s: f64) -> f64 {
    period_s.map_or(latency_budget_s, |p| p.min(latency_budget_s))
}

/// The per-stream numbers the statistics API serves (JSON for the dashboard).
///
/// Accounting identity: `received = rendered + skipped_stale + rejected + pending + in_flight`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StreamStats {
    pub stream: String,
    /// Wire format of the last volume ("native" or "igtl").
    pub format: String,
    pub peer: String,
    pub received: u64,
    pub rendered: u64,
    pub skipped_stale: u64,
    pub rejected: u64,
    pub rejected_by_reason: BTreeMap<String, u64>,
    /// 1 when a volume waits in the latest-wins slot.
    pub pending: u64,
    /// 1 while the render thread renders a volume of this stream.
    pub in_flight: u64,
    pub bytes: u64,
    /// Non-finite f32 voxels replaced by 0 at ingest.
    pub non_finite_voxels: u64,
    /// The recorder's part (`recording`, `recorded`, `record_*`).
    #[serde(flatten)]
    pub recording: RecordingStats,
    pub last_sequence: Option<u64>,
    pub dims: Option<[u32; 3]>,
    pub scalar_type: Option<String>,
    pub volumes_per_s: f64,
    pub mb_per_s: f64,
    /// Mean inter-arrival time over the rate window (what the deadline uses).
    pub inter_arrival_s: Option<f64>,
    /// EWMA of single inter-arrival gaps.
    pub inter_arrival_ewma_s: Option<f64>,
    pub jitter_s: f64,
    pub deadline_s: f64,
    /// The render thread's part: its frame times, misses and decisions.
    #[serde(flatten)]
    pub render: RenderStats,
    /// What the audit measured of this stream's frames.
    pub audit: crate::audit::AuditStats,
    pub scene: SceneRequest,
}

/// What the render thread measured and decided for a stream (flattened into [`StreamStats`];
/// written by [`crate::board::Board::fill`]).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RenderStats {
    pub deadline_misses: u64,
    /// Render-thread time per frame (upload, render, encode).
    pub frame_time_s: Percentiles,
    /// Arrival to frame ready.
    pub latency_s: Percentiles,
    pub current: Option<Settings>,
    pub predicted_s: Option<f64>,
    pub measured_s: Option<f64>,
    /// The estimated error of the current settings ([`renderer::metrics::ERROR_METRIC`]): the
    /// frontier's times `error_scale`.
    pub estimated_error_mad_covered: Option<f64>,
    /// The frontier's error of the current settings.
    pub frontier_error_mad_covered: Option<f64>,
    /// The audits' correction of the frontier's error for the current settings.
    pub error_scale: Option<f64>,
    pub settings_changes: u64,
    pub last_decision: Option<Decision>,
    /// What the renderer modelled for the last frame (lights, light buffer, passes, early
    /// termination, skipping, crop, pre-integration); `None` before the first frame.
    #[serde(default)]
    pub pipeline: Option<renderer::Pipeline>,
}

/// A stream's recording (flattened into [`StreamStats`]; written by
/// [`crate::record::Recorder::stats`]). All zero while the stream is not recorded.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RecordingStats {
    pub recording: bool,
    /// Volumes on disk.
    pub recorded: u64,
    /// Volumes the recorder did not write: its queue was full, the volume bound was reached, or
    /// the recording had stopped.
    pub record_dropped: u64,
    /// Recorder write errors (a full disk, a failing folder); the first one stops the recording.
    pub record_errors: u64,
    /// Why the recording stopped, when a write error stopped it.
    pub record_stopped: Option<String>,
}

/// Why an ingest connection ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CloseReason {
    /// End of stream or a native Bye from the sender.
    PeerClosed,
    /// Nothing received for `read_timeout_s` (an idle sender).
    ReadTimeout,
    /// A message still incomplete `message_timeout_s` after its first byte (a trickler).
    MessageTimeout,
    /// The decoder could not resynchronise.
    FatalDecode,
    /// The first bytes were neither format (an HTTP client on the ingest port, say).
    UnknownFormat,
    /// A socket error.
    Io,
    /// Refused at once: the connection cap was reached.
    RefusedAtCap,
    /// Refused at once: the address is outside the ingest allow-list.
    NotAllowed,
    /// Closed by the server's shutdown.
    Shutdown,
    /// The connection task panicked.
    Panicked,
}

/// Ingest connections closed, by reason (serialised as one counter per reason).
#[derive(Debug, Clone, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default)]
pub struct ConnectionCloses {
    pub peer_closed: u64,
    pub read_timeout: u64,
    pub message_timeout: u64,
    pub fatal_decode: u64,
    pub unknown_format: u64,
    pub io_error: u64,
    pub refused_at_cap: u64,
    pub not_allowed: u64,
    pub shutdown: u64,
    pub panicked: u64,
}

impl ConnectionCloses {
    pub fn count(&mut self, reason: CloseReason) {
        let c = match reason {
            CloseReason::PeerClosed => &mut self.peer_closed,
            CloseReason::ReadTimeout => &mut self.read_timeout,
            CloseReason::MessageTimeout => &mut self.message_timeout,
            CloseReason::FatalDecode => &mut self.fatal_decode,
            CloseReason::UnknownFormat => &mut self.unknown_format,
            CloseReason::Io => &mut self.io_error,
            CloseReason::RefusedAtCap => &mut self.refused_at_cap,
            CloseReason::NotAllowed => &mut self.not_allowed,
            CloseReason::Shutdown => &mut self.shutdown,
            CloseReason::Panicked => &mut self.panicked,
        };
        *c += 1;
    }

    /// `(reason, count)` pairs with the serialised names (for `/metrics`).
    pub fn by_reason(&self) -> [(&'static str, u64); 10] {
        [
            ("peer_closed", self.peer_closed),
            ("read_timeout", self.read_timeout),
            ("message_timeout", self.message_timeout),
            ("fatal_decode", self.fatal_decode),
            ("unknown_format", self.unknown_format),
            ("io_error", self.io_error),
            ("refused_at_cap", self.refused_at_cap),
            ("not_allowed", self.not_allowed),
            ("shutdown", self.shutdown),
            ("panicked", self.panicked),
        ]
    }

    pub fn total(&self) -> u64 {
        self.by_reason().iter().map(|(_, n)| n).sum()
    }
}

/// Whole-server numbers.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ServerStatus {
    pub version: String,
    pub uptime_s: f64,
    pub listen: String,
    pub backend: String,
    pub connections_open: usize,
    pub connections_total: u64,
    pub connections_refused: u64,
    /// Connection tasks that panicked (each is logged with its message; a panic is a bug,
    /// never a reaction to input).
    #[serde(default)]
    pub connection_task_panics: u64,
    /// Ingest connections closed (or refused), by why.
    #[serde(default)]
    pub connections_closed: ConnectionCloses,
    /// Decode errors on connections that never named a stream.
    pub unattributed_rejects: BTreeMap<String, u64>,
    pub streams: usize,
    pub frames_published: u64,
    pub frontier_source: String,
    /// The audit's time against render time.
    #[serde(default)]
    pub audit: crate::audit::AuditTotals,
    pub shutting_down: bool,
    /// The memory budget: its size, what it grants now, waits and refusals.
    #[serde(default)]
    pub memory: MemoryStatus,
}

#[derive(Debug, Default)]
struct ConnectionTally {
    open: usize,
    total: u64,
    refused: u64,
    task_panics: u64,
    closes: ConnectionCloses,
}

/// The ingest connections' counters (listener and `connect` clients alike).
#[derive(Debug, Default)]
pub struct Connections {
    tally: Mutex<ConnectionTally>,
}

impl Connections {
    fn lock(&self) -> std::sync::MutexGuard<'_, ConnectionTally> {
        // Counters only: a panic elsewhere cannot leave them inconsistent enough to matter.
        self.tally.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn opened(&self) {
        let mut t = self.lock();
        t.open += 1;
        t.total += 1;
    }

    pub fn closed(&self) {
        let mut t = self.lock();
        t.open = t.open.saturating_sub(1);
    }

    pub fn refused(&self) {
        let mut t = self.lock();
        t.refused += 1;
        t.closes.count(CloseReason::RefusedAtCap);
    }

    /// A connection from outside the ingest allow-list was closed at accept; returns how many
    /// have been so far.
    pub fn not_allowed(&self) -> u64 {
        let mut t = self.lock();
        t.closes.count(CloseReason::NotAllowed);
        t.closes.not_allowed
    }

    /// A connection ended for `reason` (the open count drops separately, on the connection's
    /// drop guard).
    pub fn ended(&self, reason: CloseReason) {
        self.lock().closes.count(reason);
    }

    /// A connection task panicked (its connection was closed by the unwinding).
    pub fn task_panicked(&self) {
        let mut t = self.lock();
        t.task_panics += 1;
        t.closes.count(CloseReason::Panicked);
    }

    /// Writes the connection counters into `status`.
    pub fn fill(&self, status: &mut ServerStatus) {
        let t = self.lock();
        status.connections_open = t.open;
        status.connections_total = t.total;
        status.connections_refused = t.refused;
        status.connection_task_panics = t.task_panics;
        status.connections_closed = t.closes.clone();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_nearest_rank() {
        let mut w = Window::new(100);
        for i in 1..=100 {
            w.push(f64::from(i));
        }
        let p = w.percentiles();
        assert_eq!(
            (p.count, p.p50, p.p95, p.p99, p.max),
            (100, 50.0, 95.0, 99.0, 100.0)
        );
        // Bounded: pushing more keeps only the last 100.
        for i in 101..=150 {
            w.push(f64::from(i));
        }
        assert_eq!(w.len(), 100);
        assert_eq!(w.percentiles().p50, 100.0);
        w.push(f64::NAN);
        assert_eq!(w.len(), 100);
        assert_eq!(Window::new(0).percentiles(), Percentiles::default());
        // Any quantile by the same rank; none of an empty window.
        assert_eq!(w.quantile(0.5), Some(100.0));
        assert_eq!(w.quantile(0.99), Some(w.percentiles().p99));
        assert_eq!(w.quantile(0.0), Some(51.0));
        assert_eq!(w.quantile(7.0), Some(150.0));
        assert_eq!(Window::new(10).quantile(0.5), None);
    }

    #[test]
    fn arrival_tracker_follows_a_rate_step() {
        let mut a = ArrivalTracker::new(0.5, DEFAULT_RATE_WINDOW);
        assert_eq!(a.deadline_s(0.1), 0.1);
        let mut t = 0.0;
        for _ in 0..20 {
            t += 0.05;
            a.arrive(t, 1_000_000);
        }
        assert!((a.period_s().unwrap() - 0.05).abs() < 1e-9);
        assert!((a.volumes_per_s() - 20.0).abs() < 1e-6);
        assert!((a.mb_per_s() - 20.0).abs() < 1e-6);
        assert!(a.jitter_s() < 1e-9);
        assert!((a.deadline_s(0.1) - 0.05).abs() < 1e-9);
        assert_eq!(a.deadline_s(0.03), 0.03);
        for _ in 0..5 {
            t += 0.025;
            a.arrive(t, 1_000_000);
        }
        // After a full window the period is the new one.
        let p = a.period_s().unwrap();
        assert!((p - 0.025).abs() < 1e-9, "period {p}");
        assert!(a.jitter_s() > 0.0);
        // Bunched arrivals (pairs 1 ms apart every 100 ms) give about the mean period, 50 ms
        // (within one gap over the window: 40–60 ms), where single gaps say 1 ms or 99 ms.
        let mut b = ArrivalTracker::new(0.5, DEFAULT_RATE_WINDOW);
        for k in 0..20 {
            b.arrive(f64::from(k) * 0.1, 1);
            b.arrive(f64::from(k) * 0.1 + 0.001, 1);
        }
        let pb = b.period_s().unwrap();
        assert!((0.039..=0.061).contains(&pb), "bunched period {pb}");
        // A long pause is not a rate: the deadline falls back to the budget.
        a.arrive(t + 60.0, 10);
        assert_eq!(a.period_s(), None);
        assert_eq!(a.deadline_s(0.1), 0.1);
    }
}
