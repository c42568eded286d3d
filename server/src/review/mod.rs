//! Review: the slice planes of each stream, its cine ring, freeze and cine replay, refining a
//! frozen frame, and exports.
//!
//! - The render thread computes a stream's planes ([`planes`]) beside each 3D frame from the
//!   same volume, inside the frame's time (the controller sees their cost), when someone wants
//!   them: a dashboard that asked over its WebSocket, or an HTTP request in the last
//!   `plane_interest_s`. Otherwise they are skipped and counted.
//! - Every published frame goes into the stream's cine ring ([`ring`]) with its scene, planes,
//!   volume and linear image, bounded by MiB and seconds.
//! - Freezing a stream stops its view: the ring stops taking frames, while ingest, rendering and
//!   the statistics go on (a frozen stream's volumes are still received and counted). A cursor
//!   over the ring is moved by seeking or by playing, at the acquisition's own timing
//!   (optionally faster or slower), looping. While frozen, the planes of any frame that still
//!   holds its volume are recomputed at the current point, and the frame under the cursor can be
//!   refined: the render thread renders its volume again with the stream's current scene at the
//!   most accurate point of its frontier (no deadline applies).
//! - [`export`]: the frame under the cursor as PNG or EXR; the ring as a `.seq.nrrd` of its
//!   volumes where they are held, or as a tar of PNGs.
//!
//! [`Review`] is the shared state (one mutex, held for bookkeeping only: resampling, encoding
//! and rendering happen outside it on `Arc`s taken out). Every change is validated before
//! anything is applied: a refused request changes nothing.

pub mod config;
pub mod export;
mod handle;
pub mod planes;
pub mod ring;

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use bytes::Bytes;
use glam::DVec3;
use protocol::Volume;
use renderer::mpr::MprError;
use renderer::{Frame, Scene};
use serde::{Deserialize, Serialize};
use thiserror::Error;

pub use config::{ReviewArgs, ReviewConfig};
pub use handle::{FrameExport, PickOn, PickRequest, PlaneSubscription, RangeExport, ReviewImage};
pub use planes::{MprSettings, MprUpdate, PublishedPlanes};
pub use ring::{CineFrame, CineRing, Held};

use crate::frontier::FrontierPoint;
use crate::scene::{MethodChoice, Settings};

/// Slowest cine replay (fraction of the acquisition's speed).
pub const MIN_PLAY_SPEED: f64 = 0.05;
/// Fastest cine replay.
pub const MAX_PLAY_SPEED: f64 = 8.0;

/// Why a review request was refused (nothing changed).
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ReviewError {
    #[error("unknown stream {0:?}")]
    UnknownStream(String),
    #[error("stream {0:?} has no frame in its ring yet")]
    NoFrame(String),
    #[error("stream {0:?} is live: freeze it first")]
    NotFrozen(String),
    #[error("index {index} is past the ring, which holds {count} frames (indices 0 to {last})", last = count.saturating_sub(1))]
    IndexOutOfRange { index: usize, count: usize },
    #[error("time_s {t_s} is outside the ring, which spans 0 to {span_s} s")]
    TimeOutOfRange { t_s: f64, span_s: f64 },
    #[error(transparent)]
    Mpr(#[from] MprError),
    #[error("{0}")]
    Invalid(String),
    /// What a request needs is no longer held (a frame's volume dropped for memory).
    #[error("{0}")]
    Gone(String),
    #[error("nothing to pick at ({x}, {y}) in the 3D view: the ray meets no visible tissue")]
    NothingThere { x: f64, y: f64 },
    #[error("an export is running; try again when it is done")]
    Busy,
    #[error("encoding failed: {0}")]
    Encode(String),
}

/// A frame taken out of a ring for a request (its parts are shared, not copied).
#[derive(Debug, Clone)]
struct Taken {
    index: usize,
    frame: CineFrame,
    refined: Option<Arc<Refined>>,
    mpr: MprSettings,
}

/// The ring's two bounds, changeable while the server runs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RingBounds {
    pub ring_mib: u64,
    pub ring_s: f64,
}

/// `PUT /api/review/ring`: either bound, or both.
#[derive(Debug, Clone, Copy, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RingUpdate {
    pub ring_mib: Option<u64>,
    pub ring_s: Option<f64>,
}

/// `PUT /api/review/cursor`: seek (by index or by time), play or pause, replay speed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CursorUpdate {
    pub index: Option<usize>,
    /// Ring time in seconds from its first frame.
    pub time_s: Option<f64>,
    pub playing: Option<bool>,
    /// Replay speed relative to the acquisition, [`MIN_PLAY_SPEED`] to [`MAX_PLAY_SPEED`].
    pub speed: Option<f64>,
}

/// Per-stream counters of the review.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct ReviewCounters {
    pub frames_recorded: u64,
    /// Frames published while the stream was frozen (the ring keeps what was frozen).
    pub frames_not_recorded_frozen: u64,
    pub frames_evicted: u64,
    /// Frames that gave up their volume and linear image for memory.
    pub volumes_dropped: u64,
    /// Frames recorded without their volume and linear image: the review's share of the
    /// memory budget was full.
    pub volumes_not_kept: u64,
    pub planes_computed: u64,
    /// Frames rendered without planes: nobody wanted them, or the stream was frozen.
    pub planes_skipped: u64,
    pub refines: u64,
}

/// A refine for the render thread.
#[derive(Debug, Clone)]
pub struct RefineJob {
    pub stream: String,
    /// The ring frame refined (its `frame` number).
    pub frame: u64,
    pub volume: Arc<Volume>,
    pub scene: Scene,
    pub settings: Settings,
}

/// A refined frame.
#[derive(Debug, Clone)]
pub struct Refined {
    pub frame: u64,
    pub settings: Settings,
    pub scene: Arc<Scene>,
    pub rendered: Arc<Frame>,
    /// sRGB PNG of it.
    pub png: Bytes,
    pub render_s: f64,
}

#[derive(Debug, Clone)]
enum RefineState {
    Idle,
    Queued(Box<RefineJob>),
    Running { frame: u64, settings: Settings },
    Done(Arc<Refined>),
    Failed { frame: u64, reason: String },
}

/// Where a refine stands, for the API.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct RefineStatus {
    /// `idle`, `queued`, `running`, `done` or `failed`.
    pub state: &'static str,
    pub frame: Option<u64>,
    pub settings: Option<Settings>,
    pub render_s: Option<f64>,
    pub reason: Option<String>,
}

impl RefineState {
    fn status(&self) -> RefineStatus {
        let mut s = RefineStatus {
            state: "idle",
            frame: None,
            settings: None,
            render_s: None,
            reason: None,
        };
        match self {
            RefineState::Idle => {}
            RefineState::Queued(j) => {
                s.state = "queued";
                s.frame = Some(j.frame);
                s.settings = Some(j.settings);
            }
            RefineState::Running { frame, settings } => {
                s.state = "running";
                s.frame = Some(*frame);
                s.settings = Some(*settings);
            }
            RefineState::Done(r) => {
                s.state = "done";
                s.frame = Some(r.frame);
                s.settings = Some(r.settings);
                s.render_s = Some(r.render_s);
            }
            RefineState::Failed { frame, reason } => {
                s.state = "failed";
                s.frame = Some(*frame);
                s.reason = Some(reason.clone());
            }
        }
        s
    }

    /// The refined frame `frame`, if that is what is done.
    fn done_for(&self, frame: u64) -> Option<Arc<Refined>> {
        match self {
            RefineState::Done(r) if r.frame == frame => Some(r.clone()),
            _ => None,
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Play {
    since: Instant,
    /// Ring time (µs) at `since`.
    from_us: u64,
    speed: f64,
}

#[derive(Debug, Clone, Copy)]
enum Mode {
    Live,
    Frozen {
        cursor: usize,
        play: Option<Play>,
        speed: f64,
    },
}

#[derive(Debug)]
struct StreamReview {
    ring: CineRing,
    mode: Mode,
    mpr: MprSettings,
    ws_interest: usize,
    interest_until: Option<Instant>,
    counters: ReviewCounters,
    last_planes_s: f64,
    refine: RefineState,
}

impl StreamReview {
    /// The index shown now: the cursor (moving while playing) when frozen, the newest live.
    fn shown(&self, now: Instant) -> Option<usize> {
        if self.ring.is_empty() {
            return None;
        }
        Some(match self.mode {
            Mode::Live => self.ring.len() - 1,
            Mode::Frozen {
                play: None, cursor, ..
            } => cursor.min(self.ring.len() - 1),
            Mode::Frozen { play: Some(p), .. } => {
                let elapsed = now.saturating_duration_since(p.since).as_secs_f64();
                let t = p.from_us as f64 + elapsed * 1e6 * p.speed;
                let lp = self.ring.loop_us().max(1);
                self.ring.index_at((t as u64) % lp)
            }
        })
    }

    fn frame(&self, index: usize) -> Result<&CineFrame, ReviewError> {
        self.ring.get(index).ok_or(ReviewError::IndexOutOfRange {
            index,
            count: self.ring.len(),
        })
    }

    /// The frame at `index`, or the one shown when `None`.
    fn frame_or_shown(
        &self,
        index: Option<usize>,
        stream: &str,
    ) -> Result<(usize, &CineFrame), ReviewError> {
        let i = match index {
            Some(i) => i,
            None => self
                .shown(Instant::now())
                .ok_or_else(|| ReviewError::NoFrame(stream.to_owned()))?,
        };
        Ok((i, self.frame(i)?))
    }

    fn is_frozen(&self) -> bool {
        matches!(self.mode, Mode::Frozen { .. })
    }
}

/// One frame of the ring as the API lists it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CineFrameInfo {
    pub index: usize,
    pub frame: u64,
    pub sequence: u64,
    pub timestamp_us: u64,
    /// Ring time from its first frame (seconds): the replay's clock.
    pub t_s: f64,
    pub settings: Settings,
    pub width: u32,
    pub height: u32,
    pub has_volume: bool,
    pub has_planes: bool,
}

/// A stream's review, for the API (`GET /api/review`) and the dashboard.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReviewStatus {
    pub stream: String,
    /// `live` or `frozen`.
    pub mode: &'static str,
    pub playing: bool,
    pub speed: f64,
    /// The frame shown (the cursor when frozen, the newest when live).
    pub index: Option<usize>,
    pub count: usize,
    pub span_s: f64,
    /// One loop of the replay (span plus one frame period).
    pub loop_s: f64,
    pub bytes: u64,
    pub volumes_held: usize,
    /// The first index from which every later frame holds its volume (a `.seq.nrrd` export
    /// can start there); `null` when none does.
    pub volumes_from: Option<usize>,
    pub bounds: RingBounds,
    pub counters: ReviewCounters,
    /// Whether the render thread computes planes for this stream now.
    pub planes_wanted: bool,
    pub last_planes_s: f64,
    pub mpr: MprSettings,
    pub refine: RefineStatus,
    /// Every frame of the ring (`GET /api/review`; not in the WebSocket's stats).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub frames: Option<Vec<CineFrameInfo>>,
}

/// Every stream's review.
#[derive(Debug)]
pub struct Review {
    bounds: Mutex<RingBounds>,
    default_axes: renderer::mpr::PlaneAxes,
    plane_interest: Duration,
    started: Instant,
    streams: Mutex<BTreeMap<String, StreamReview>>,
    exporting: AtomicBool,
}

impl Review {
    pub fn new(cfg: &ReviewConfig) -> Self {
        Review {
            bounds: Mutex::new(RingBounds {
                ring_mib: cfg.ring_mib,
                ring_s: cfg.ring_s,
            }),
            default_axes: cfg.mpr_axes,
            plane_interest: Duration::from_secs_f64(cfg.plane_interest_s),
            started: Instant::now(),
            streams: Mutex::new(BTreeMap::new()),
            exporting: AtomicBool::new(false),
        }
    }

    fn lock(&self) -> MutexGuard<'_, BTreeMap<String, StreamReview>> {
        // Every change is a whole value or a counter: a panic elsewhere leaves nothing torn.
        self.streams.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn bounds(&self) -> RingBounds {
        *self.bounds.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn with<R>(&self, stream: &str, f: impl FnOnce(&mut StreamReview) -> R) -> R {
        let mut g = self.lock();
        let axes = self.default_axes;
        let s = g.entry(stream.to_owned()).or_insert_with(|| StreamReview {
            ring: CineRing::default(),
            mode: Mode::Live,
            mpr: MprSettings::new(axes),
            ws_interest: 0,
            interest_until: None,
            counters: ReviewCounters::default(),
            last_planes_s: 0.0,
            refine: RefineState::Idle,
        });
        f(s)
    }

    // ---------- the render thread's side ----------

    /// The planes settings when the render thread should compute planes for `stream`'s next
    /// frame; `None` (counted as skipped) when nobody wants them or the stream is frozen.
    pub fn planes_wanted(&self, stream: &str) -> Option<MprSettings> {
        let now = Instant::now();
        self.with(stream, |s| {
            let wanted =
                !s.is_frozen() && (s.ws_interest > 0 || s.interest_until.is_some_and(|t| t > now));
            if wanted {
                Some(s.mpr)
            } else {
                s.counters.planes_skipped += 1;
                None
            }
        })
    }

    /// The render thread computed planes (`None`: they failed, counted as skipped).
    pub fn planes_done(&self, stream: &str, planes: Option<&PublishedPlanes>) {
        self.with(stream, |s| match planes {
            Some(p) => {
                s.counters.planes_computed += 1;
                s.last_planes_s = p.compute_s;
            }
            None => s.counters.planes_skipped += 1,
        });
    }

    /// A published frame for the ring (not taken while the stream is frozen).
    pub fn record(&self, stream: &str, frame: CineFrame) {
        let b = self.bounds();
        let arrival_us = self.started.elapsed().as_micros() as u64;
        self.with(stream, |s| {
            if s.is_frozen() {
                s.counters.frames_not_recorded_frozen += 1;
                return;
            }
            if frame.held.is_none() {
                s.counters.volumes_not_kept += 1;
            }
            let ev = s.ring.push(frame, arrival_us, b.ring_s, b.ring_mib << 20);
            s.counters.frames_recorded += 1;
            s.counters.frames_evicted += ev.frames;
            s.counters.volumes_dropped += ev.volumes;
        });
    }

    /// The next refine for the render thread (marked running).
    pub fn take_refine(&self) -> Option<RefineJob> {
        let mut g = self.lock();
        for s in g.values_mut() {
            if let RefineState::Queued(job) = &s.refine {
                let job = (**job).clone();
                s.refine = RefineState::Running {
                    frame: job.frame,
                    settings: job.settings,
                };
                return Some(job);
            }
        }
        None
    }

    /// The render thread finished a refine. A result for a stream that went live meanwhile,
    /// or whose refine was asked again, is dropped.
    pub fn refine_finished(&self, stream: &str, result: Result<Refined, String>) {
        self.with(stream, |s| {
            let RefineState::Running { frame, .. } = s.refine else {
                return;
            };
            s.refine = match result {
                Ok(r) if r.frame == frame && s.is_frozen() => {
                    s.counters.refines += 1;
                    RefineState::Done(Arc::new(r))
                }
                Ok(_) => RefineState::Idle,
                Err(reason) => RefineState::Failed { frame, reason },
            };
        });
    }

    // ---------- interest ----------

    /// A dashboard wants `stream`'s planes until the returned count goes back down.
    pub(crate) fn add_ws_interest(&self, stream: &str, delta: isize) {
        self.with(stream, |s| {
            s.ws_interest = s.ws_interest.saturating_add_signed(delta);
        });
    }

    /// An HTTP request for `stream`'s planes: keep computing them for a while.
    fn touch_interest(&self, s: &mut StreamReview) {
        s.interest_until = Some(Instant::now() + self.plane_interest);
    }

    // ---------- the API's side ----------

    /// The stream's review status; with `frames`, every frame of the ring.
    pub fn status(&self, stream: &str, frames: bool) -> ReviewStatus {
        let bounds = self.bounds();
        let now = Instant::now();
        self.with(stream, |s| {
            let (playing, speed) = match s.mode {
                Mode::Live => (false, 1.0),
                Mode::Frozen { play, speed, .. } => (play.is_some(), speed),
            };
            let first_missing = s
                .ring
                .iter()
                .enumerate()
                .filter(|(_, f)| f.held.is_none())
                .map(|(i, _)| i + 1)
                .last()
                .unwrap_or(0);
            let list = frames.then(|| {
                let t0 = s.ring.get(0).map_or(0, |f| f.t_us);
                s.ring
                    .iter()
                    .enumerate()
                    .map(|(index, f)| {
                        let m = &f.published.meta;
                        CineFrameInfo {
                            index,
                            frame: m.frame,
                            sequence: m.sequence,
                            timestamp_us: m.timestamp_us,
                            t_s: (f.t_us - t0) as f64 * 1e-6,
                            settings: m.settings,
                            width: m.width,
                            height: m.height,
                            has_volume: f.held.is_some(),
                            has_planes: f.planes.is_some() || f.held.is_some(),
                        }
                    })
                    .collect()
            });
            ReviewStatus {
                stream: stream.to_owned(),
                mode: if s.is_frozen() { "frozen" } else { "live" },
                playing,
                speed,
                index: s.shown(now),
                count: s.ring.len(),
                span_s: s.ring.span_us() as f64 * 1e-6,
                loop_s: if s.ring.len() > 1 {
                    s.ring.loop_us() as f64 * 1e-6
                } else {
                    0.0
                },
                bytes: s.ring.bytes(),
                volumes_held: s.ring.volumes_held(),
                volumes_from: (first_missing < s.ring.len()).then_some(first_missing),
                bounds,
                counters: s.counters,
                planes_wanted: !s.is_frozen()
                    && (s.ws_interest > 0 || s.interest_until.is_some_and(|t| t > now)),
                last_planes_s: s.last_planes_s,
                mpr: s.mpr,
                refine: s.refine.status(),
                frames: list,
            }
        })
    }

    /// Freezes the stream's view on its newest frame (already frozen: nothing changes).
    pub fn freeze(&self, stream: &str) -> Result<(), ReviewError> {
        self.with(stream, |s| {
            if s.is_frozen() {
                return Ok(());
            }
            let n = s.ring.len();
            if n == 0 {
                return Err(ReviewError::NoFrame(stream.to_owned()));
            }
            s.mode = Mode::Frozen {
                cursor: n - 1,
                play: None,
                speed: 1.0,
            };
            Ok(())
        })
    }

    /// Back to the live view; the ring takes frames again, a refined frame is dropped.
    pub fn live(&self, stream: &str) {
        let b = self.bounds();
        self.with(stream, |s| {
            s.mode = Mode::Live;
            if !matches!(s.refine, RefineState::Running { .. }) {
                s.refine = RefineState::Idle;
            }
            let ev = s.ring.apply_bounds(b.ring_s, b.ring_mib << 20);
            s.counters.frames_evicted += ev.frames;
            s.counters.volumes_dropped += ev.volumes;
        });
    }

    /// Seeks, plays or pauses the frozen stream's cursor.
    pub fn cursor(&self, stream: &str, u: &CursorUpdate) -> Result<(), ReviewError> {
        if u.index.is_some() && u.time_s.is_some() {
            return Err(ReviewError::Invalid(
                "give index or time_s, not both".to_owned(),
            ));
        }
        if let Some(v) = u.speed
            && !(v.is_finite() && (MIN_PLAY_SPEED..=MAX_PLAY_SPEED).contains(&v))
        {
            return Err(ReviewError::Invalid(format!(
                "speed: must be in [{MIN_PLAY_SPEED}, {MAX_PLAY_SPEED}], got {v}"
            )));
        }
        let now = Instant::now();
        self.with(stream, |s| {
            let Mode::Frozen { speed, .. } = s.mode else {
                return Err(ReviewError::NotFrozen(stream.to_owned()));
            };
            let count = s.ring.len();
            let span_s = s.ring.span_us() as f64 * 1e-6;
            let target = match (u.index, u.time_s) {
                (Some(index), _) if index >= count => {
                    return Err(ReviewError::IndexOutOfRange { index, count });
                }
                (Some(index), _) => Some(index),
                (_, Some(t_s)) if !(t_s.is_finite() && (0.0..=span_s).contains(&t_s)) => {
                    return Err(ReviewError::TimeOutOfRange { t_s, span_s });
                }
                (_, Some(t_s)) => Some(s.ring.index_at((t_s * 1e6).round() as u64)),
                _ => None,
            };
            let speed = u.speed.unwrap_or(speed);
            let was_playing = matches!(s.mode, Mode::Frozen { play: Some(_), .. });
            let cursor = target.unwrap_or_else(|| s.shown(now).unwrap_or(0));
            let playing = u.playing.unwrap_or(was_playing);
            let play = playing.then(|| Play {
                since: now,
                from_us: s.ring.time_of(cursor).unwrap_or(0),
                speed,
            });
            s.mode = Mode::Frozen {
                cursor,
                play,
                speed,
            };
            Ok(())
        })
    }

    /// Changes the ring's bounds for every stream (frozen rings keep what they hold until they
    /// go live).
    pub fn set_bounds(&self, u: &RingUpdate) -> Result<RingBounds, ReviewError> {
        let mut b = self.bounds.lock().unwrap_or_else(|p| p.into_inner());
        let next = RingBounds {
            ring_mib: u.ring_mib.unwrap_or(b.ring_mib),
            ring_s: u.ring_s.unwrap_or(b.ring_s),
        };
        config::check_ring(next.ring_mib, next.ring_s).map_err(ReviewError::Invalid)?;
        *b = next;
        drop(b);
        let mut g = self.lock();
        for s in g.values_mut().filter(|s| !s.is_frozen()) {
            let ev = s.ring.apply_bounds(next.ring_s, next.ring_mib << 20);
            s.counters.frames_evicted += ev.frames;
            s.counters.volumes_dropped += ev.volumes;
        }
        Ok(next)
    }

    /// A frame of the ring (`None`: the one shown), with the refined version of it if there is
    /// one; touches the planes interest when `planes`.
    fn take(&self, stream: &str, index: Option<usize>, planes: bool) -> Result<Taken, ReviewError> {
        self.with(stream, |s| {
            if planes {
                self.touch_interest(s);
            }
            let (index, f) = s.frame_or_shown(index, stream)?;
            Ok(Taken {
                index,
                frame: f.clone(),
                refined: s.refine.done_for(f.frame()),
                mpr: s.mpr,
            })
        })
    }

    /// Sets the planes' settings; a point is checked against the grid of the frame shown.
    pub fn set_mpr(&self, stream: &str, u: &MprUpdate) -> Result<MprSettings, ReviewError> {
        self.with(stream, |s| {
            let (_, f) = s.frame_or_shown(None, stream)?;
            let next = s.mpr.updated(u, f.dims)?;
            s.mpr = next;
            Ok(next)
        })
    }

    /// Moves the point to `p`, checked against a frame of `dims`.
    fn set_point(
        &self,
        stream: &str,
        p: DVec3,
        dims: [u32; 3],
    ) -> Result<MprSettings, ReviewError> {
        let u = MprUpdate {
            point: Some(p.to_array()),
            ..MprUpdate::default()
        };
        self.with(stream, |s| {
            let next = s.mpr.updated(&u, dims)?;
            s.mpr = next;
            Ok(next)
        })
    }

    /// Queues a refine of the frame shown (replacing one still queued).
    fn queue_refine(&self, stream: &str, job: RefineJob) {
        self.with(stream, |s| s.refine = RefineState::Queued(Box::new(job)));
    }

    /// Runs `f` as the only export at a time.
    fn exclusive<R>(&self, f: impl FnOnce() -> Result<R, ReviewError>) -> Result<R, ReviewError> {
        if self
            .exporting
            .compare_exchange(false, true, Ordering::AcqRel, Ordering::Acquire)
            .is_err()
        {
            return Err(ReviewError::Busy);
        }
        struct Release<'a>(&'a AtomicBool);
        impl Drop for Release<'_> {
            fn drop(&mut self) {
                self.0.store(false, Ordering::Release);
            }
        }
        let _release = Release(&self.exporting);
        f()
    }

    /// The frames `from..=to` of the ring (whole ring by default), checked.
    fn range(
        &self,
        stream: &str,
        from: Option<usize>,
        to: Option<usize>,
    ) -> Result<Vec<CineFrame>, ReviewError> {
        self.with(stream, |s| {
            let count = s.ring.len();
            if count == 0 {
                return Err(ReviewError::NoFrame(stream.to_owned()));
            }
            let (a, b) = (from.unwrap_or(0), to.unwrap_or(count - 1));
            for index in [a, b] {
                if index >= count {
                    return Err(ReviewError::IndexOutOfRange { index, count });
                }
            }
            if a > b {
                return Err(ReviewError::Invalid(format!(
                    "from = {a} is after to = {b}"
                )));
            }
            Ok(s.ring.iter().skip(a).take(b - a + 1).cloned().collect())
        })
    }
}

/// The refine settings: the most accurate frontier point the stream's method choice allows
/// (no deadline applies). A fixed method without points of its own takes the frontier's finest
/// slice distance and most subsamples. `None` without any point.
pub fn refine_settings(points: &[FrontierPoint], method: MethodChoice) -> Option<Settings> {
    let best = points
        .iter()
        .filter(|p| match method {
            MethodChoice::Auto => true,
            MethodChoice::Fixed(m) => p.method == m,
        })
        .min_by(|a, b| a.error_mad_covered.total_cmp(&b.error_mad_covered))
        .map(FrontierPoint::settings);
    match (best, method) {
        (Some(s), _) => Some(s),
        (None, MethodChoice::Auto) => None,
        (None, MethodChoice::Fixed(m)) => {
            let d = points.iter().map(|p| p.slice_distance).reduce(f32::min)?;
            let n = points.iter().map(|p| p.subsamples).max().unwrap_or(0);
            Some(Settings {
                method: m,
                slice_distance: d,
                subsamples: m.effective_subsamples(n),
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::ring::tests::frame;
    use super::*;

    fn review_with(frames: u64) -> Review {
        let r = Review::new(&ReviewConfig::default());
        for k in 0..frames {
            r.record("s", frame(k, 1_000_000 + k * 40_000, 64, 64));
        }
        r
    }

    #[test]
    fn freeze_scrub_play_and_live() {
        let r = review_with(10);
        assert_eq!(
            r.cursor("s", &CursorUpdate::default()),
            Err(ReviewError::NotFrozen("s".into()))
        );
        assert_eq!(r.freeze("x"), Err(ReviewError::NoFrame("x".into())));
        r.freeze("s").unwrap();
        let st = r.status("s", true);
        assert_eq!((st.mode, st.index, st.count), ("frozen", Some(9), 10));
        // Frozen: new frames are counted, not kept.
        r.record("s", frame(10, 1_400_000, 64, 64));
        let st = r.status("s", false);
        assert_eq!(st.count, 10);
        assert_eq!(st.counters.frames_not_recorded_frozen, 1);
        // Bad seeks change nothing.
        for bad in [
            CursorUpdate {
                index: Some(10),
                ..CursorUpdate::default()
            },
            CursorUpdate {
                time_s: Some(0.4),
                ..CursorUpdate::default()
            },
            CursorUpdate {
                index: Some(1),
                time_s: Some(0.1),
                ..CursorUpdate::default()
            },
            CursorUpdate {
                index: Some(1),
                speed: Some(0.0),
                ..CursorUpdate::default()
            },
        ] {
            let e = r.cursor("s", &bad).unwrap_err();
            assert!(!e.to_string().is_empty());
            assert_eq!(r.status("s", false).index, Some(9), "{bad:?}");
        }
        let e = r
            .cursor(
                "s",
                &CursorUpdate {
                    index: Some(10),
                    ..CursorUpdate::default()
                },
            )
            .unwrap_err();
        assert_eq!(
            e.to_string(),
            "index 10 is past the ring, which holds 10 frames (indices 0 to 9)"
        );
        r.cursor(
            "s",
            &CursorUpdate {
                time_s: Some(0.13),
                ..CursorUpdate::default()
            },
        )
        .unwrap();
        assert_eq!(r.status("s", false).index, Some(3));
        // Playing at 8×: 0.36 s of ring (the loop is 0.4 s) pass in 45 ms.
        r.cursor(
            "s",
            &CursorUpdate {
                index: Some(0),
                playing: Some(true),
                speed: Some(8.0),
                ..CursorUpdate::default()
            },
        )
        .unwrap();
        let st = r.status("s", false);
        assert!(st.playing && st.speed == 8.0);
        std::thread::sleep(Duration::from_millis(60));
        let moved = r.status("s", false).index.unwrap();
        assert!(moved > 0, "the cursor did not move while playing");
        r.cursor(
            "s",
            &CursorUpdate {
                playing: Some(false),
                ..CursorUpdate::default()
            },
        )
        .unwrap();
        let paused = r.status("s", false).index;
        std::thread::sleep(Duration::from_millis(30));
        assert_eq!(r.status("s", false).index, paused);
        r.live("s");
        r.record("s", frame(11, 1_440_000, 64, 64));
        let st = r.status("s", false);
        assert_eq!((st.mode, st.count, st.index), ("live", 11, Some(10)));
    }

    #[test]
    fn ring_bounds_are_checked_and_applied() {
        let r = review_with(30);
        let e = r
            .set_bounds(&RingUpdate {
                ring_mib: Some(config::MAX_RING_MIB + 1),
                ring_s: Some(1.0),
            })
            .unwrap_err();
        assert!(e.to_string().contains("review.ring_mib"), "{e}");
        assert_eq!(r.bounds().ring_s, config::DEFAULT_RING_S);
        assert_eq!(r.status("s", false).count, 30);
        r.set_bounds(&RingUpdate {
            ring_s: Some(0.2),
            ..RingUpdate::default()
        })
        .unwrap();
        // 0.2 s at 40 ms: 6 frames.
        let st = r.status("s", false);
        assert_eq!(st.count, 6);
        assert_eq!(st.counters.frames_evicted, 24);
    }

    #[test]
    fn refine_picks_the_most_accurate_allowed_point() {
        let p = |method, d: f32, err| FrontierPoint {
            method,
            slice_distance: d,
            subsamples: 0,
            relative_cost: 1.0 / f64::from(d),
            error_mad_covered: err,
        };
        use renderer::Method::*;
        let pts = [p(Ics, 0.25, 0.001), p(Scs, 0.5, 0.0008), p(Ics, 2.0, 0.02)];
        assert_eq!(
            refine_settings(&pts, MethodChoice::Auto).map(|s| s.method),
            Some(Scs)
        );
        assert_eq!(
            refine_settings(&pts, MethodChoice::Fixed(Ics)).map(|s| s.slice_distance),
            Some(0.25)
        );
        let fallback = refine_settings(&pts, MethodChoice::Fixed(PiIcs)).unwrap();
        assert_eq!((fallback.method, fallback.slice_distance), (PiIcs, 0.25));
        assert_eq!(refine_settings(&[], MethodChoice::Fixed(PiScs)), None);
    }
}
