//! The streamer (feature `stream`): paced, optionally faulty volume streams over TCP, as a
//! client in the native format or OpenIGTLink ([`run_client`]) and as an OpenIGTLink server
//! that pushes IMAGE to every client and answers GET_IMAGE / STT_IMAGE / STP_IMAGE like PLUS
//! ([`run_igtl_server`]); the volumes come from the phantom or from recorded files
//! ([`Replay`]).
//!
//! Pacing runs on tokio's clock (`tokio::time::Instant`, `sleep_until`), so tests can pause
//! and auto-advance time and check the schedule exactly; generation runs on a blocking thread
//! ahead of the send times.

pub mod client;
pub mod fault;
pub mod replay;
pub mod schedule;
pub mod server;
pub mod source;

pub use client::{StopReason, StreamReport, run_client, run_with};
pub use fault::{Fault, FaultPlan, Wire};
pub use replay::{Replay, ReplayError, ReplayOptions};
pub use schedule::{Pacer, Schedule, ScheduleError, Segment, Tick};
pub use server::{ServeReport, run_igtl_server};
pub use source::{CineInfo, CineLimits, CineMode, Producer, Scheduled, VolumeSource};

use crate::phantom::PhantomSpec;
use protocol::WireFormat;
use std::sync::Arc;
use std::time::Duration;

/// Volumes generated ahead of their send time (bounds the memory of the prefetch queue).
pub const DEFAULT_PREFETCH: usize = 4;
/// Default connect timeout.
pub const DEFAULT_CONNECT_TIMEOUT: Duration = Duration::from_secs(5);
/// Default timeout for writing one frame (a receiver that stops reading ends the stream).
pub const DEFAULT_WRITE_TIMEOUT: Duration = Duration::from_secs(10);
/// Default number of reconnections after a disconnect (injected or not).
pub const DEFAULT_MAX_RECONNECTS: u32 = 100;
/// Default pause before reconnecting.
pub const DEFAULT_RECONNECT_DELAY: Duration = Duration::from_millis(100);
/// Default connection cap of the OpenIGTLink server.
pub const DEFAULT_MAX_CONNECTIONS: usize = 8;
/// Most per-frame send records kept in a report.
pub const MAX_RECORDED_SENDS: usize = 100_000;
/// A frame sent more than this after its scheduled time counts as late.
pub const LATE_THRESHOLD: Duration = Duration::from_millis(5);
/// Longest OpenIGTLink device name.
pub const MAX_DEVICE_LEN: usize = protocol::igtl::DEVICE_LEN;

/// Everything a stream needs.
#[derive(Debug, Clone)]
pub struct StreamConfig {
    /// `HOST:PORT` to connect to (client mode).
    pub target: String,
    pub format: WireFormat,
    pub schedule: Schedule,
    /// Largest deviation of a send time from its schedule (uniform, seeded).
    pub jitter: Duration,
    pub faults: FaultPlan,
    /// The phantom (unused when `replay` is set).
    pub spec: PhantomSpec,
    /// Recorded frames to send instead of the phantom.
    pub replay: Option<Arc<Replay>>,
    /// Replay: start again after the last frame (else the stream ends there).
    pub replay_loop: bool,
    pub seed: u64,
    /// Stop after this many volumes.
    pub count: Option<u64>,
    /// Stop after this much stream time.
    pub duration: Option<Duration>,
    pub cine: CineMode,
    pub cine_limits: CineLimits,
    /// Timestamp of the first volume, µs since the epoch; `None`: the wall clock at start.
    /// Set it for a byte-identical stream.
    pub timestamp_base_us: Option<u64>,
    /// Sequence number of the first volume.
    pub first_sequence: u64,
    /// Stream / OpenIGTLink device name (at most 20 bytes for OpenIGTLink).
    pub device: String,
    /// Reconnect after a disconnect, up to `max_reconnects` times.
    pub reconnect: bool,
    pub max_reconnects: u32,
    pub reconnect_delay: Duration,
    pub connect_timeout: Duration,
    pub write_timeout: Duration,
    /// Volumes generated ahead of their send time.
    pub prefetch: usize,
    /// Native only: send Hello first and Bye at the end.
    pub hello: bool,
    /// OpenIGTLink server only: connection cap.
    pub max_connections: usize,
    /// OpenIGTLink server only: push IMAGE to every client from its connection on, as
    /// PlusServer does with its default client info (STP_IMAGE stops it, STT_IMAGE restarts
    /// it). Off: images only on GET_IMAGE / STT_IMAGE.
    pub push: bool,
}

impl StreamConfig {
    /// A steady stream of the default heart at `rate_hz` to `target`.
    pub fn new(target: impl Into<String>, format: WireFormat, rate_hz: f64) -> StreamConfig {
        StreamConfig {
            target: target.into(),
            format,
            schedule: Schedule::steady(rate_hz),
            jitter: Duration::ZERO,
            faults: FaultPlan::default(),
            spec: PhantomSpec::default(),
            replay: None,
            replay_loop: false,
            seed: 1,
            count: None,
            duration: None,
            cine: CineMode::Auto,
            cine_limits: CineLimits::default(),
            timestamp_base_us: None,
            first_sequence: 0,
            device: "simulator".into(),
            reconnect: true,
            max_reconnects: DEFAULT_MAX_RECONNECTS,
            reconnect_delay: DEFAULT_RECONNECT_DELAY,
            connect_timeout: DEFAULT_CONNECT_TIMEOUT,
            write_timeout: DEFAULT_WRITE_TIMEOUT,
            prefetch: DEFAULT_PREFETCH,
            hello: true,
            max_connections: DEFAULT_MAX_CONNECTIONS,
            push: true,
        }
    }

    /// Replays `replay` (once, or looping): at its own frame times unless `schedule` is given,
    /// and for one pass (`count` frames at most) unless looping.
    pub fn with_replay(
        mut self,
        replay: Arc<Replay>,
        looped: bool,
        schedule: Option<Schedule>,
    ) -> Self {
        let own = replay.timeline(looped);
        self.schedule = match (schedule, own) {
            (Some(s), _) => s,
            (None, Some(t)) => t,
            (None, None) => self.schedule,
        };
        if !looped {
            let n = replay.len() as u64;
            self.count = Some(self.count.map_or(n, |c| c.min(n)));
        }
        self.replay = Some(replay);
        self.replay_loop = looped;
        self
    }

    /// Checks the parts that can be wrong: schedule, device name, fault rate, prefetch.
    pub fn validate(&self) -> Result<(), StreamError> {
        self.schedule.validate()?;
        if self.format == WireFormat::OpenIgtLink && self.device.len() > MAX_DEVICE_LEN {
            return Err(StreamError::Config(format!(
                "OpenIGTLink device name {:?} is over {MAX_DEVICE_LEN} bytes",
                self.device
            )));
        }
        if !(0.0..=1.0).contains(&self.faults.rate) {
            return Err(StreamError::Config("fault rate must be in [0, 1]".into()));
        }
        if self.prefetch == 0 || self.max_connections == 0 {
            return Err(StreamError::Config(
                "prefetch and max connections must be at least 1".into(),
            ));
        }
        Ok(())
    }
}

/// Why a stream stopped with an error.
#[derive(Debug, thiserror::Error)]
pub enum StreamError {
    #[error("invalid configuration: {0}")]
    Config(String),
    #[error(transparent)]
    Schedule(#[from] ScheduleError),
    #[error("connecting to {target}: {source}")]
    Connect {
        target: String,
        source: std::io::Error,
    },
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    #[error("writing a frame took over {0:?}: the receiver stopped reading")]
    WriteTimeout(Duration),
    #[error("encoding: {0}")]
    Encode(#[from] protocol::EncodeError),
    #[error("the volume generator stopped unexpectedly")]
    Producer,
}
