//! The latest-wins hand-off between ingest and the render thread, and its accounting.
//!
//! One [`Registry`] holds a one-volume slot per stream behind one mutex (held for microseconds:
//! counters and a slot swap; every O(volume) step happens before it is taken) and a condition
//! variable that wakes the render thread. A new volume replaces a waiting one, which is counted
//! as skipped-stale. Nothing is ever queued, so memory per stream is bounded by two volumes (one
//! waiting, one being rendered); each holds its memory budget [`Charge`] until it is dropped
//! (replaced, rendered or refused), so the latest-wins slots count against the global budget.
//!
//! Accounting, per stream: `received = rendered + skipped_stale + rejected + pending + in_flight`.

use std::collections::BTreeMap;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use protocol::Volume;

use crate::budget::Charge;
use crate::config::ServerConfig;
use crate::stats::{ArrivalTracker, ServerStatus, StreamStats};

/// A volume waiting in a stream's slot.
#[derive(Debug)]
struct Pending {
    volume: Arc<Volume>,
    arrived: Instant,
    held: Charge,
}

/// Where a volume came from and what ingest already did to it.
#[derive(Debug, Clone, Copy)]
pub struct Arrival<'a> {
    /// Wire format name ("native", "igtl") or the in-process source's name.
    pub format: &'a str,
    pub peer: &'a str,
    /// Payload bytes as received.
    pub bytes: usize,
    /// f32 voxels that were NaN / Inf and were replaced by 0.
    pub non_finite: u64,
}

/// One stream: its slot and its counters.
#[derive(Debug)]
struct Slot {
    format: String,
    peer: String,
    pending: Option<Pending>,
    in_flight: bool,
    received: u64,
    rendered: u64,
    skipped_stale: u64,
    rejected: u64,
    rejected_by_reason: BTreeMap<String, u64>,
    bytes: u64,
    non_finite: u64,
    last_sequence: Option<u64>,
    dims: Option<[u32; 3]>,
    scalar: Option<&'static str>,
    tracker: ArrivalTracker,
    last_arrival: Option<Instant>,
}

impl Slot {
    fn reject(&mut self, reason: &str) {
        self.received += 1;
        self.rejected += 1;
        *self
            .rejected_by_reason
            .entry(reason.to_owned())
            .or_default() += 1;
    }

    /// The accounting half of a stream's statistics.
    fn fill(&self, s: &mut StreamStats) {
        s.format.clone_from(&self.format);
        s.peer.clone_from(&self.peer);
        s.received = self.received;
        s.rendered = self.rendered;
        s.skipped_stale = self.skipped_stale;
        s.rejected = self.rejected;
        s.rejected_by_reason.clone_from(&self.rejected_by_reason);
        s.pending = u64::from(self.pending.is_some());
        s.in_flight = u64::from(self.in_flight);
        s.bytes = self.bytes;
        s.non_finite_voxels = self.non_finite;
        s.last_sequence = self.last_sequence;
        s.dims = self.dims;
        s.scalar_type = self.scalar.map(str::to_owned);
        s.volumes_per_s = self.tracker.volumes_per_s();
        s.mb_per_s = self.tracker.mb_per_s();
        s.inter_arrival_s = self.tracker.period_s();
        s.inter_arrival_ewma_s = self.tracker.gap_ewma_s();
        s.jitter_s = self.tracker.jitter_s();
    }
}

/// A volume the render thread is to render.
#[derive(Debug)]
pub struct Job {
    pub stream: String,
    /// Shared, so that the review's cine ring keeps the volume the frame was rendered from
    /// without a copy.
    pub volume: Arc<Volume>,
    pub arrived: Instant,
    /// The stream's inter-arrival period when the job was taken (what the deadline uses).
    pub period_s: Option<f64>,
    /// The stream's share of the render thread, in (0, 1]: 1 / active streams.
    pub share: f64,
    /// The volume's memory in the budget, given back when the job is dropped.
    pub held: Charge,
}

/// When an active stream's next volume is due, as the render thread plans its spare time.
#[derive(Debug, Clone, PartialEq)]
pub struct ArrivalOutlook {
    pub stream: String,
    /// Seconds since the stream's last volume arrived.
    pub since_arrival_s: f64,
    /// The inter-arrival period (`None`: no rate yet).
    pub period_s: Option<f64>,
    pub jitter_s: f64,
}

/// What became of a job.
#[derive(Debug, Clone, PartialEq)]
pub enum JobOutcome {
    Rendered,
    /// Counted as rejected, under `reason`.
    Failed {
        reason: String,
    },
}

#[derive(Debug, Default)]
struct Inner {
    streams: BTreeMap<String, Slot>,
    unattributed: BTreeMap<String, u64>,
    shutting_down: bool,
    frames_published: u64,
}

/// The per-stream latest-wins slots; shared by ingest tasks, the render thread and the handle.
#[derive(Debug)]
pub struct Registry {
    inner: Mutex<Inner>,
    work: Condvar,
    max_streams: usize,
    rate_ewma_alpha: f64,
    rate_window: usize,
    stream_active: Duration,
    started: Instant,
}

impl Registry {
    pub fn new(config: &ServerConfig) -> Self {
        Registry {
            inner: Mutex::new(Inner::default()),
            work: Condvar::new(),
            max_streams: config.max_streams,
            rate_ewma_alpha: config.rate_ewma_alpha,
            rate_window: config.rate_window,
            stream_active: Duration::from_secs_f64(config.stream_active_s),
            started: Instant::now(),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        // A panic while holding the lock leaves counters, not invariants that matter for
        // memory safety; keep serving rather than cascading the panic.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Makes sure `stream` has a slot. `false` when the server is shutting down, or the stream
    /// is new and `max_streams` are already known (counted server-wide as `too_many_streams`).
    pub fn admit(&self, stream: &str, format: &str, peer: &str) -> bool {
        let mut g = self.lock();
        if g.shutting_down {
            return false;
        }
        if let Some(slot) = g.streams.get_mut(stream) {
            if slot.format != format {
                slot.format = format.to_owned();
            }
            if slot.peer != peer {
                slot.peer = peer.to_owned();
            }
            return true;
        }
        if g.streams.len() >= self.max_streams {
            *g.unattributed
                .entry("too_many_streams".to_owned())
                .or_default() += 1;
            return false;
        }
        let slot = Slot {
            format: format.to_owned(),
            peer: peer.to_owned(),
            pending: None,
            in_flight: false,
            received: 0,
            rendered: 0,
            skipped_stale: 0,
            rejected: 0,
            rejected_by_reason: BTreeMap::new(),
            bytes: 0,
            non_finite: 0,
            last_sequence: None,
            dims: None,
            scalar: None,
            tracker: ArrivalTracker::new(self.rate_ewma_alpha, self.rate_window),
            last_arrival: None,
        };
        g.streams.insert(stream.to_owned(), slot);
        true
    }

    /// Puts a valid volume of an admitted stream into its slot (a volume still waiting there is
    /// skipped as stale, and its memory given back). `false` when the stream has no slot or the
    /// server is shutting down.
    pub fn offer(&self, volume: Volume, arrival: Arrival<'_>, held: Charge) -> bool {
        let volume = Arc::new(volume);
        let now = Instant::now();
        let mut g = self.lock();
        if g.shutting_down {
            return false;
        }
        let Some(slot) = g.streams.get_mut(&volume.stream) else {
            return false;
        };
        slot.bytes += arrival.bytes as u64;
        slot.non_finite += arrival.non_finite;
        slot.received += 1;
        slot.tracker.arrive(
            now.duration_since(self.started).as_secs_f64(),
            arrival.bytes,
        );
        slot.last_arrival = Some(now);
        slot.last_sequence = Some(volume.sequence);
        slot.dims = Some(volume.dims);
        slot.scalar = Some(volume.scalar_type().name());
        let pending = Pending {
            volume,
            arrived: now,
            held,
        };
        let stale = slot.pending.replace(pending);
        if stale.is_some() {
            slot.skipped_stale += 1;
        }
        drop(g);
        // The stale volume is freed (and its memory given back) outside the lock.
        drop(stale);
        self.work.notify_one();
        true
    }

    /// Counts a volume of an admitted stream that was refused as it arrived (`bytes` received).
    pub fn reject_volume(&self, stream: &str, bytes: usize, reason: &str) {
        let mut g = self.lock();
        if let Some(slot) = g.streams.get_mut(stream) {
            slot.bytes += bytes as u64;
            slot.reject(reason);
        }
    }

    /// Counts a message that could not be decoded. `stream` is the connection's stream when one
    /// is known; otherwise the reject is counted server-wide.
    pub fn reject(&self, stream: Option<&str>, reason: &str) {
        let mut g = self.lock();
        match stream.and_then(|s| g.streams.get_mut(s)) {
            Some(slot) => slot.reject(reason),
            None => *g.unattributed.entry(reason.to_owned()).or_default() += 1,
        }
    }

    /// Blocks the render thread until a volume waits (or shutdown, or `timeout`), then takes the
    /// one that has waited longest.
    pub fn next_job(&self, timeout: Duration) -> Option<Job> {
        let mut g = self.lock();
        let deadline = Instant::now() + timeout;
        loop {
            if g.shutting_down {
                return None;
            }
            let oldest = g
                .streams
                .iter()
                .filter_map(|(n, s)| s.pending.as_ref().map(|p| (p.arrived, n.clone())))
                .min();
            if let Some((_, name)) = oldest {
                let now = Instant::now();
                let active = g
                    .streams
                    .values()
                    .filter(|s| {
                        s.last_arrival
                            .is_some_and(|t| now - t <= self.stream_active)
                    })
                    .count()
                    .max(1);
                let slot = g.streams.get_mut(&name)?;
                let pending = slot.pending.take()?;
                slot.in_flight = true;
                return Some(Job {
                    stream: name,
                    volume: pending.volume,
                    arrived: pending.arrived,
                    period_s: slot.tracker.period_s(),
                    share: 1.0 / active as f64,
                    held: pending.held,
                });
            }
            let now = Instant::now();
            if now >= deadline {
                return None;
            }
            g = self
                .work
                .wait_timeout(g, deadline - now)
                .unwrap_or_else(|p| p.into_inner())
                .0;
        }
    }

    /// Counts the outcome of a job taken with [`Registry::next_job`].
    pub fn finish(&self, job: &Job, outcome: &JobOutcome) {
        let mut g = self.lock();
        let Some(slot) = g.streams.get_mut(&job.stream) else {
            return;
        };
        slot.in_flight = false;
        match outcome {
            JobOutcome::Rendered => {
                slot.rendered += 1;
                g.frames_published += 1;
            }
            JobOutcome::Failed { reason } => {
                slot.rejected += 1;
                *slot.rejected_by_reason.entry(reason.clone()).or_default() += 1;
            }
        }
    }

    /// Stops handing out jobs and taking volumes, and wakes the render thread.
    pub fn begin_shutdown(&self) {
        self.lock().shutting_down = true;
        self.work.notify_all();
    }

    pub fn is_shutting_down(&self) -> bool {
        self.lock().shutting_down
    }

    pub fn contains(&self, stream: &str) -> bool {
        self.lock().streams.contains_key(stream)
    }

    /// The streams that had a volume within `stream_active_s`, with when their next is due.
    pub fn outlook(&self) -> Vec<ArrivalOutlook> {
        let now = Instant::now();
        self.lock()
            .streams
            .iter()
            .filter_map(|(name, s)| {
                let since = now.duration_since(s.last_arrival?);
                (since <= self.stream_active).then(|| ArrivalOutlook {
                    stream: name.clone(),
                    since_arrival_s: since.as_secs_f64(),
                    period_s: s.tracker.period_s(),
                    jitter_s: s.tracker.jitter_s(),
                })
            })
            .collect()
    }

    /// Stream names in order.
    pub fn names(&self) -> Vec<String> {
        self.lock().streams.keys().cloned().collect()
    }

    /// The first stream's name (the dashboard's default selection).
    pub fn first_stream(&self) -> Option<String> {
        self.lock().streams.keys().next().cloned()
    }

    /// Writes the stream's counters into `stats`; `false` for an unknown stream.
    pub fn fill_stream(&self, stream: &str, stats: &mut StreamStats) -> bool {
        match self.lock().streams.get(stream) {
            Some(slot) => {
                slot.fill(stats);
                true
            }
            None => false,
        }
    }

    /// Writes the server-wide counters into `status`.
    pub fn fill_status(&self, status: &mut ServerStatus) {
        let g = self.lock();
        status.unattributed_rejects.clone_from(&g.unattributed);
        status.streams = g.streams.len();
        status.frames_published = g.frames_published;
        status.shutting_down = g.shutting_down;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::Voxels;

    fn volume(stream: &str, seq: u64) -> Volume {
        let mut v = Volume::new([2, 2, 2], Voxels::U8(vec![0; 8])).unwrap();
        v.stream = stream.to_owned();
        v.sequence = seq;
        v
    }

    const IN: Arrival<'static> = Arrival {
        format: "native",
        peer: "test",
        bytes: 8,
        non_finite: 0,
    };

    fn held() -> Charge {
        let b = crate::budget::MemoryBudget::new(1 << 30, Duration::ZERO);
        b.try_charge(8, crate::budget::Use::Volumes).unwrap()
    }

    fn stats(r: &Registry, stream: &str) -> StreamStats {
        let mut s = StreamStats::default();
        assert!(r.fill_stream(stream, &mut s));
        s
    }

    #[test]
    fn latest_wins_and_every_volume_is_accounted_for() {
        let r = Registry::new(&ServerConfig::default());
        assert!(r.admit("a", "native", "test"));
        for seq in 0..5 {
            assert!(r.offer(volume("a", seq), IN, held()));
        }
        // Nothing admitted, nothing taken.
        assert!(!r.offer(volume("b", 0), IN, held()));
        let job = r.next_job(Duration::ZERO).unwrap();
        assert_eq!(job.volume.sequence, 4);
        let s = stats(&r, "a");
        assert_eq!(
            (s.received, s.skipped_stale, s.pending, s.in_flight),
            (5, 4, 0, 1)
        );
        r.finish(&job, &JobOutcome::Rendered);
        r.offer(volume("a", 5), IN, held());
        let job = r.next_job(Duration::ZERO).unwrap();
        r.finish(
            &job,
            &JobOutcome::Failed {
                reason: "render_error".into(),
            },
        );
        r.reject_volume("a", 8, "invalid_volume");
        let s = stats(&r, "a");
        assert_eq!(
            s.received,
            s.rendered + s.skipped_stale + s.rejected + s.pending + s.in_flight
        );
        assert_eq!((s.rendered, s.rejected), (1, 2));
        assert!(r.next_job(Duration::ZERO).is_none());
    }

    #[test]
    fn held_volumes_count_against_the_budget_until_dropped() {
        use crate::budget::{MemoryBudget, Use};
        let b = MemoryBudget::new(100, Duration::ZERO);
        let r = Registry::new(&ServerConfig::default());
        assert!(r.admit("a", "native", "test"));
        for seq in 0..3 {
            let c = b.try_charge(40, Use::Volumes).unwrap();
            assert!(r.offer(volume("a", seq), IN, c));
        }
        // Two stale volumes were replaced and gave their memory back; one waits.
        assert_eq!(b.status().volumes_bytes, 40);
        let job = r.next_job(Duration::ZERO).unwrap();
        // Rendering: still held, beside a new waiting volume.
        assert!(r.offer(volume("a", 3), IN, b.try_charge(40, Use::Volumes).unwrap()));
        assert_eq!(b.status().volumes_bytes, 80);
        assert!(b.try_charge(40, Use::Volumes).is_err());
        r.finish(&job, &JobOutcome::Rendered);
        drop(job);
        assert_eq!(b.status().volumes_bytes, 40);
        r.begin_shutdown();
    }

    #[test]
    fn streams_beyond_the_limit_are_refused_and_counted() {
        let cfg = ServerConfig {
            max_streams: 2,
            ..ServerConfig::default()
        };
        let r = Registry::new(&cfg);
        assert!(r.admit("a", "native", "p"));
        assert!(r.admit("b", "native", "p"));
        assert!(!r.admit("c", "native", "p"));
        assert!(r.admit("a", "igtl", "q"));
        let mut st = ServerStatus::default();
        r.fill_status(&mut st);
        assert_eq!(st.streams, 2);
        assert_eq!(st.unattributed_rejects.get("too_many_streams"), Some(&1));
        assert_eq!(stats(&r, "a").format, "igtl");
        r.begin_shutdown();
        assert!(!r.admit("a", "native", "p"));
        assert!(r.next_job(Duration::from_secs(60)).is_none());
    }
}
