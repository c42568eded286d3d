//! The per-stream state and the latest-wins hand-off between ingest and the render thread.
//!
//! One [`Registry`] holds every stream behind one mutex (held for microseconds: counters, a slot
//! swap, a controller decision) and a condition variable that wakes the render thread. Each
//! stream has a one-volume slot: a new volume replaces a waiting one, which is counted as
//! skipped-stale. Nothing is ever queued, so memory per stream is bounded by two volumes (one
//! waiting, one being rendered).
//!
//! Accounting, per stream: `received = rendered + skipped_stale + rejected + pending + in_flight`.

use std::collections::BTreeMap;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use protocol::{DecodeError, Volume};

use crate::config::ServerConfig;
use crate::controller::{Controller, Decision, FrameRequest, Frontier, WorkloadShape};
use crate::params::{Presets, SceneError, SceneUpdate, StreamScene};
use crate::publish::PublishedFrame;
use crate::record::{RecordSettings, Recorder};
use crate::stats::{
    ArrivalTracker, CloseReason, ConnectionCloses, ServerStatus, StreamStats, Window,
};

/// Name given to volumes that arrive without a stream / device name.
pub const DEFAULT_STREAM: &str = "default";

/// Short, stable key of a decode error for the per-reason counters.
pub fn reason_key(e: &DecodeError) -> &'static str {
    match e {
        DecodeError::Invalid(_) => "invalid",
        DecodeError::Unsupported(_) => "unsupported",
        DecodeError::LimitExceeded { .. } => "limit_exceeded",
        DecodeError::Checksum { .. } => "checksum",
    }
}

/// A volume waiting in a stream's slot.
#[derive(Debug)]
struct Pending {
    volume: Volume,
    arrived: Instant,
}

/// The last frame of a stream, kept for snapshots.
#[derive(Debug, Clone)]
pub struct LatestFrame {
    pub published: Arc<PublishedFrame>,
    /// Linear RGBA f32 of the frame, for EXR snapshots.
    pub linear: Arc<Vec<f32>>,
}

#[derive(Debug)]
struct StreamState {
    format: String,
    peer: String,
    scene: StreamScene,
    slot: Option<Pending>,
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
    scalar: Option<String>,
    tracker: ArrivalTracker,
    last_arrival: Option<Instant>,
    frame_time: Window,
    latency: Window,
    misses: u64,
    controller: Controller,
    last_decision: Option<Decision>,
    measured_last: Option<f64>,
    latest: Option<LatestFrame>,
    recorder: Option<Recorder>,
}

impl StreamState {
    fn stats(&self, name: &str, now: Instant) -> StreamStats {
        let _ = now;
        StreamStats {
            stream: name.to_owned(),
            format: self.format.clone(),
            peer: self.peer.clone(),
            received: self.received,
            rendered: self.rendered,
            skipped_stale: self.skipped_stale,
            rejected: self.rejected,
            rejected_by_reason: self.rejected_by_reason.clone(),
            pending: u64::from(self.slot.is_some()),
            in_flight: u64::from(self.in_flight),
            bytes: self.bytes,
            non_finite_voxels: self.non_finite,
            last_sequence: self.last_sequence,
            dims: self.dims,
            scalar_type: self.scalar.clone(),
            volumes_per_s: self.tracker.volumes_per_s(),
            mb_per_s: self.tracker.mb_per_s(),
            inter_arrival_s: self.tracker.period_s(),
            inter_arrival_ewma_s: self.tracker.gap_ewma_s(),
            jitter_s: self.tracker.jitter_s(),
            deadline_s: self.tracker.deadline_s(self.scene.latency_budget_s),
            frame_time_s: self.frame_time.percentiles(),
            latency_s: self.latency.percentiles(),
            deadline_misses: self.misses,
            current: self.last_decision.as_ref().map(|d| d.chosen),
            predicted_s: self.last_decision.as_ref().map(|d| d.predicted_s),
            measured_s: self.measured_last,
            estimated_error_mad: self.last_decision.as_ref().map(|d| d.error_mad),
            settings_changes: self.controller.changes(),
            last_decision: self.last_decision.clone(),
            recording: self.recorder.is_some(),
            recorded: self.recorder.as_ref().map_or(0, |r| r.written()),
            scene: self.scene.clone(),
        }
    }

    fn reject(&mut self, reason: &str) {
        self.received += 1;
        self.rejected += 1;
        *self
            .rejected_by_reason
            .entry(reason.to_owned())
            .or_default() += 1;
    }
}

/// A frame the render thread is to render.
#[derive(Debug)]
pub struct Job {
    pub stream: String,
    pub volume: Volume,
    pub arrived: Instant,
    pub decision: Decision,
    pub scene: StreamScene,
    pub shape: WorkloadShape,
}

/// What the render thread reports back after a job.
#[derive(Debug)]
pub enum JobOutcome {
    Rendered {
        /// Render-thread time of the whole frame (upload, render, encode), seconds.
        frame_s: f64,
        latest: LatestFrame,
    },
    Failed {
        reason: String,
    },
}

#[derive(Debug, Default)]
struct Inner {
    streams: BTreeMap<String, StreamState>,
    unattributed: BTreeMap<String, u64>,
    shutting_down: bool,
    frames_published: u64,
    backend: String,
    presets: Presets,
    connections_open: usize,
    connections_total: u64,
    connections_refused: u64,
    connection_task_panics: u64,
    closes: ConnectionCloses,
    listen: String,
}

/// Every stream of the server; shared by ingest tasks, the render thread and the handle.
#[derive(Debug)]
pub struct Registry {
    inner: Mutex<Inner>,
    work: Condvar,
    config: ServerConfig,
    frontiers: Vec<Frontier>,
    frontier_source: String,
    started: Instant,
}

impl Registry {
    pub fn new(config: ServerConfig, frontiers: Vec<Frontier>, frontier_source: String) -> Self {
        Registry {
            inner: Mutex::new(Inner::default()),
            work: Condvar::new(),
            config,
            frontiers,
            frontier_source,
            started: Instant::now(),
        }
    }

    pub fn config(&self) -> &ServerConfig {
        &self.config
    }

    fn lock(&self) -> MutexGuard<'_, Inner> {
        // A panic while holding the lock leaves counters, not invariants that matter for
        // memory safety; keep serving rather than cascading the panic.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn new_stream(&self, name: &str, format: &str, peer: &str) -> StreamState {
        let scene = self.config.default_scene.clone();
        let frontier = Frontier::select(&self.frontiers, &scene.preset);
        let controller = match frontier {
            Some(f) => Controller::new(self.config.controller.clone(), f),
            None => Controller::new(
                self.config.controller.clone(),
                &Frontier {
                    schema_version: crate::controller::FRONTIER_SCHEMA_VERSION,
                    scene_class: String::new(),
                    source: String::new(),
                    points: Vec::new(),
                },
            ),
        };
        let recorder =
            self.config.record_dir.as_ref().map(|dir| {
                Recorder::start_with(dir, name, &RecordSettings::from_config(&self.config))
            });
        StreamState {
            format: format.to_owned(),
            peer: peer.to_owned(),
            scene,
            slot: None,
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
            tracker: ArrivalTracker::new(self.config.rate_ewma_alpha, self.config.rate_window),
            last_arrival: None,
            frame_time: Window::new(self.config.stats_window),
            latency: Window::new(self.config.stats_window),
            misses: 0,
            controller,
            last_decision: None,
            measured_last: None,
            latest: None,
            recorder,
        }
    }

    /// Hands a decoded volume to its stream's latest-wins slot. Returns `false` when it was
    /// rejected (counted; the reason is in the statistics).
    pub fn offer(&self, mut volume: Volume, format: &str, peer: &str) -> bool {
        let now = Instant::now();
        if volume.stream.is_empty() {
            volume.stream = DEFAULT_STREAM.to_owned();
        }
        let mut g = self.lock();
        if g.shutting_down {
            return false;
        }
        let name = volume.stream.clone();
        if !g.streams.contains_key(&name) {
            if g.streams.len() >= self.config.max_streams {
                *g.unattributed
                    .entry("too_many_streams".to_owned())
                    .or_default() += 1;
                return false;
            }
            let st = self.new_stream(&name, format, peer);
            g.streams.insert(name.clone(), st);
        }
        let Some(st) = g.streams.get_mut(&name) else {
            return false;
        };
        st.format = format.to_owned();
        st.peer = peer.to_owned();
        let bytes = volume.byte_len();
        st.bytes += bytes as u64;
        if let Err(e) = volume.validate() {
            tracing::debug!(stream = %name, error = %e, "volume rejected");
            st.reject("invalid_volume");
            return false;
        }
        // Replace NaN / Inf by 0 before the renderer sees them (counted).
        st.non_finite += volume.sanitize_non_finite() as u64;
        st.received += 1;
        st.tracker
            .arrive(now.duration_since(self.started).as_secs_f64(), bytes);
        st.last_arrival = Some(now);
        st.last_sequence = Some(volume.sequence);
        st.dims = Some(volume.dims);
        st.scalar = Some(volume.scalar_type().name().to_owned());
        if let Some(r) = &st.recorder {
            r.offer(&volume);
        }
        if st
            .slot
            .replace(Pending {
                volume,
                arrived: now,
            })
            .is_some()
        {
            st.skipped_stale += 1;
        }
        drop(g);
        self.work.notify_one();
        true
    }

    /// Counts a message that could not be decoded. `stream` is the connection's stream when one
    /// is known; otherwise the reject is counted server-wide.
    pub fn reject(&self, stream: Option<&str>, reason: &str) {
        let mut g = self.lock();
        match stream.and_then(|s| g.streams.get_mut(s)) {
            Some(st) => st.reject(reason),
            None => *g.unattributed.entry(reason.to_owned()).or_default() += 1,
        }
    }

    /// Blocks the render thread until a volume waits (or shutdown, or `timeout`), then takes the
    /// one that has waited longest and makes its controller decision.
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
                .filter_map(|(n, s)| s.slot.as_ref().map(|p| (p.arrived, n.clone())))
                .min();
            if let Some((_, name)) = oldest {
                let now = Instant::now();
                let active_window = Duration::from_secs_f64(self.config.stream_active_s);
                let active = g
                    .streams
                    .values()
                    .filter(|s| s.last_arrival.is_some_and(|t| now - t <= active_window))
                    .count()
                    .max(1);
                let st = g.streams.get_mut(&name)?;
                let pending = st.slot.take()?;
                st.in_flight = true;
                let [w, h] = st.scene.viewport;
                let shape = WorkloadShape {
                    dims: pending.volume.dims,
                    pixels: u64::from(w) * u64::from(h),
                };
                let decision = st.controller.decide(&FrameRequest {
                    deadline_s: st.tracker.deadline_s(st.scene.latency_budget_s),
                    share: 1.0 / active as f64,
                    shape,
                    method: st.scene.method,
                    max_error_mad: st.scene.max_error_mad,
                });
                st.last_decision = Some(decision.clone());
                return Some(Job {
                    stream: name,
                    volume: pending.volume,
                    arrived: pending.arrived,
                    decision,
                    scene: st.scene.clone(),
                    shape,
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

    /// Records the outcome of a job; returns the latency (arrival → frame ready) of a rendered
    /// frame.
    pub fn finish(&self, job: &Job, outcome: JobOutcome) -> Option<f64> {
        let mut g = self.lock();
        let st = g.streams.get_mut(&job.stream)?;
        st.in_flight = false;
        match outcome {
            JobOutcome::Rendered { frame_s, latest } => {
                let latency = job.arrived.elapsed().as_secs_f64();
                st.rendered += 1;
                st.frame_time.push(frame_s);
                st.latency.push(latency);
                st.measured_last = Some(frame_s);
                if frame_s > job.decision.deadline_s {
                    st.misses += 1;
                }
                st.controller.observe(
                    &job.decision.chosen,
                    &job.shape,
                    frame_s,
                    job.decision.deadline_s,
                );
                st.latest = Some(latest);
                g.frames_published += 1;
                Some(latency)
            }
            JobOutcome::Failed { reason } => {
                st.rejected += 1;
                *st.rejected_by_reason.entry(reason).or_default() += 1;
                None
            }
        }
    }

    /// Stops handing out jobs and wakes the render thread.
    pub fn begin_shutdown(&self) {
        self.lock().shutting_down = true;
        self.work.notify_all();
    }

    pub fn is_shutting_down(&self) -> bool {
        self.lock().shutting_down
    }

    /// Stops every recorder and waits for their files to be written.
    pub fn flush_recordings(&self) {
        let recorders: Vec<Recorder> = {
            let mut g = self.lock();
            g.streams
                .values_mut()
                .filter_map(|s| s.recorder.take())
                .collect()
        };
        for r in recorders {
            r.finish();
        }
    }

    pub fn set_backend(&self, description: String, presets: Presets) {
        let mut g = self.lock();
        g.backend = description;
        g.presets = presets;
    }

    pub fn set_listen(&self, addr: String) {
        self.lock().listen = addr;
    }

    pub fn connection_opened(&self) {
        let mut g = self.lock();
        g.connections_open += 1;
        g.connections_total += 1;
    }

    pub fn connection_closed(&self) {
        let mut g = self.lock();
        g.connections_open = g.connections_open.saturating_sub(1);
    }

    pub fn connection_refused(&self) {
        let mut g = self.lock();
        g.connections_refused += 1;
        g.closes.count(CloseReason::RefusedAtCap);
    }

    /// An ingest connection ended for `reason` (the open count drops separately, on the
    /// connection's drop guard).
    pub fn connection_ended(&self, reason: CloseReason) {
        self.lock().closes.count(reason);
    }

    /// A connection task panicked (its connection was closed by the unwinding).
    pub fn connection_task_panicked(&self) {
        let mut g = self.lock();
        g.connection_task_panics += 1;
        g.closes.count(CloseReason::Panicked);
    }

    pub fn streams(&self) -> Vec<StreamStats> {
        let now = Instant::now();
        self.lock()
            .streams
            .iter()
            .map(|(n, s)| s.stats(n, now))
            .collect()
    }

    pub fn stream(&self, name: &str) -> Option<StreamStats> {
        self.lock()
            .streams
            .get(name)
            .map(|s| s.stats(name, Instant::now()))
    }

    pub fn status(&self) -> ServerStatus {
        let g = self.lock();
        ServerStatus {
            version: env!("CARGO_PKG_VERSION").to_owned(),
            uptime_s: self.started.elapsed().as_secs_f64(),
            listen: g.listen.clone(),
            backend: g.backend.clone(),
            connections_open: g.connections_open,
            connections_total: g.connections_total,
            connections_refused: g.connections_refused,
            connection_task_panics: g.connection_task_panics,
            connections_closed: g.closes.clone(),
            unattributed_rejects: g.unattributed.clone(),
            streams: g.streams.len(),
            frames_published: g.frames_published,
            frontier_source: self.frontier_source.clone(),
            shutting_down: g.shutting_down,
        }
    }

    pub fn scene(&self, stream: &str) -> Option<StreamScene> {
        self.lock().streams.get(stream).map(|s| s.scene.clone())
    }

    /// Applies a scene update to one stream; on error nothing changes.
    pub fn set_scene(&self, stream: &str, update: &SceneUpdate) -> Result<StreamScene, SceneError> {
        let mut g = self.lock();
        let presets = g.presets.clone();
        let st = g
            .streams
            .get_mut(stream)
            .ok_or_else(|| SceneError::UnknownStream(stream.to_owned()))?;
        let new = st.scene.updated(update, &presets)?;
        if new.preset != st.scene.preset
            && let Some(f) = Frontier::select(&self.frontiers, &new.preset)
        {
            st.controller.set_frontier(f);
        }
        st.scene = new.clone();
        Ok(new)
    }

    pub fn latest(&self, stream: &str) -> Option<LatestFrame> {
        self.lock()
            .streams
            .get(stream)
            .and_then(|s| s.latest.clone())
    }

    pub fn decisions(&self, stream: &str) -> Option<Vec<Decision>> {
        self.lock()
            .streams
            .get(stream)
            .map(|s| s.controller.decisions().cloned().collect())
    }

    pub fn frontier_points(&self, stream: &str) -> Option<Vec<crate::controller::FrontierPoint>> {
        self.lock()
            .streams
            .get(stream)
            .map(|s| s.controller.points().to_vec())
    }

    /// The first stream's name (the dashboard's default selection).
    pub fn first_stream(&self) -> Option<String> {
        self.lock().streams.keys().next().cloned()
    }
}

/// Shared pointer type used across the server.
pub type SharedRegistry = Arc<Registry>;
