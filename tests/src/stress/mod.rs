//! The deadline stress harness: scenarios that drive an in-process server on loopback
//! with simulator streams, under load and faults, and check what it must hold — it stays up,
//! other streams are unaffected, every volume is accounted for, memory stays under a bound,
//! nothing panics.
//!
//! This module owns the harness configuration ([`StressConfig`], `short` for CI and `long` for
//! the measured run) and its errors; [`sender`] is the paced, fault-injecting volume sender,
//! [`observe`] the frame log and the memory sampler, [`host`] the watch of the test machine's
//! own stalls, [`attacks`] the misbehaving connections (slowloris, reconnect storms, crafted
//! headers), [`scenarios`] the scenarios themselves and
//! [`report`] the per-scenario report and its checks; [`memory`] is the memory-budget stress
//! (many large senders against the server's memory budget); [`short`] runs the short scenarios
//! as the integration tests do.
//!
//! Everything binds `127.0.0.1` only, and every loop is bounded in count and time.

pub mod attacks;
pub mod host;
pub mod memory;
pub mod observe;
pub mod report;
pub mod scenarios;
pub mod sender;
pub mod short;
pub mod ws;

use std::time::Duration;

use server::ServerConfig;
use server::config::BackendChoice;
use thiserror::Error;

pub use report::{Check, ScenarioReport, Verdict};
pub use scenarios::{Calibration, Scenario, calibrate, run_scenario};

/// Why a scenario could not be run at all (a failed check is not an error: it is in the
/// report).
#[derive(Debug, Error)]
pub enum StressError {
    #[error("server: {0}")]
    Server(#[from] server::ServerError),
    #[error("I/O: {0}")]
    Io(#[from] std::io::Error),
    #[error("encoding a volume: {0}")]
    Encode(#[from] protocol::EncodeError),
    #[error("unknown scenario {0:?} (see --list)")]
    UnknownScenario(String),
    #[error("a harness task failed: {0}")]
    Task(String),
    #[error("volume: {0}")]
    Volume(#[from] protocol::VolumeError),
}

/// Cost model `[a, b, c]` of the synthetic renderer in the short (CI) configuration: with 32³
/// volumes and a 64² viewport the most accurate frontier point (PI-SCS, d = 0.25, n = 2) takes
/// about 40 ms (≈ 24 volumes/s sustained at full accuracy) and the cheapest (ICS, d = 4) about
/// 4 ms, so 4× the sustained rate is reachable by adapting — as on a real renderer, whose
/// frame time scales the same way with slices × pixels.
pub const SHORT_COST: [f64; 3] = [0.002, 0.020, 0.010];

/// The long run's cost model: 64³ volumes and a 128² viewport have 8× the slice-pixels of the
/// short configuration, so the coefficients are an eighth, keeping the same frame times while
/// the server moves and checks 8× the bytes per volume.
pub const LONG_COST: [f64; 3] = [0.002, 0.0025, 0.00125];

/// Bound on the growth of resident memory during one short scenario: the server holds at most
/// 2 volumes per stream (latest-wins slot + the one rendering), one message per connection and
/// `broadcast_capacity` frames per subscriber — a few MiB at 32³ — so 64 MiB leaves room for
/// allocator slack, thread stacks and the senders' cine loops, and still fails at once if a
/// 1 TiB length claim were honoured or volumes were queued (≈ 25 volumes/s × 32 KiB per second
/// of backlog per stream, for minutes).
pub const SHORT_MAX_RSS_GROWTH: u64 = 64 << 20;
/// The same bound for the long run's 64³ volumes (8× the bytes per volume, 2 MiB per stream at
/// most held by the server).
pub const LONG_MAX_RSS_GROWTH: u64 = 128 << 20;

/// Everything a stress run is sized by. Every bound on time or memory is a field here, with the
/// value `short` and `long` give it.
#[derive(Debug, Clone, PartialEq)]
pub struct StressConfig {
    /// Name of the configuration ("short" or "long").
    pub name: &'static str,
    /// Volume size (voxels per axis).
    pub dims: [u32; 3],
    /// Rendered image size.
    pub viewport: [u32; 2],
    /// Synthetic renderer cost model.
    pub cost: [f64; 3],
    /// A real renderer backend instead of the synthetic one (`--cpu`, `--gpu`); `None`: the
    /// synthetic cost-model renderer.
    pub backend: Option<BackendChoice>,
    /// How long each scenario's load runs.
    pub load: Duration,
    /// The first part of the load during which the controller settles; deadline-met ratios and
    /// latency percentiles are taken after it.
    pub settle: Duration,
    /// How long the sustained-rate measurement floods the server.
    pub calibrate: Duration,
    /// Rate of the clean control stream that runs beside every scenario (volumes/s).
    pub control_rate_hz: f64,
    /// Server read timeout (s): an idle connection is cut after this.
    pub read_timeout_s: f64,
    /// Server message timeout (s): a trickling sender is cut after this.
    pub message_timeout_s: f64,
    /// Server connection cap.
    pub max_connections: usize,
    /// Connections a reconnect storm makes in all.
    pub storm_connections: usize,
    /// Connections a reconnect storm keeps in flight at once (more than the cap on purpose).
    pub storm_concurrency: usize,
    /// Trickling (slowloris) connections opened at once.
    pub slowloris_connections: usize,
    /// Live-frame subscribers in the "many subscribers" scenario.
    pub many_subscribers: usize,
    /// Slow subscribers in the "slow subscribers" scenario, and how long each sleeps per frame.
    pub slow_subscribers: usize,
    pub slow_subscriber_delay: Duration,
    /// Dashboard WebSocket clients (`/ws`) reading everything in "many subscribers", and
    /// stalled ones (never reading) in "slow subscribers". Below the dashboard's client cap.
    pub ws_clients: usize,
    pub stalled_ws_clients: usize,
    /// The longest accepted time from the end of a fault to the next good frame of the
    /// faulted stream.
    pub max_recovery: Duration,
    /// Growth of the process's resident memory over its value at the scenario's start that
    /// fails the memory check (see [`memory_bound_reason`]).
    pub max_rss_growth: u64,
    /// Bound on draining after the load (all slots empty, counters still).
    pub drain_timeout: Duration,
}

/// The review's cine ring per stream in the scenarios (`review.ring_mib`, MiB): the least the
/// server takes. At its default (256 MiB) the ring keeps every volume of a 20 s scenario, which
/// is the ring doing its job, not the growth the memory check looks for; its own bound is
/// tested with the review (`server/src/review/ring.rs`).
pub const STRESS_RING_MIB: u64 = 1;

/// Why the memory bound is what it is (printed in the report).
pub fn memory_bound_reason(c: &StressConfig) -> String {
    format!(
        "the server holds at most 2 volumes per stream (latest-wins slot + the one rendering), one \
         message per connection ({} connections), {} frames per subscriber and a cine ring of \
         {} MiB per stream (`review.ring_mib`); with {}³ volumes that is a few MiB. {} MiB over \
         the start of the scenario leaves room for allocator slack, thread stacks and the \
         senders' cine loops, and fails at once if a 1 TiB header claim or a queue of volumes \
         were honoured",
        c.max_connections,
        ServerConfig::default().broadcast_capacity,
        STRESS_RING_MIB,
        c.dims[0],
        c.max_rss_growth >> 20
    )
}

impl StressConfig {
    /// The CI configuration: 32³ volumes, 64² frames, ~3 s of load per scenario, sub-second
    /// timeouts so slowloris is cut quickly.
    pub fn short() -> StressConfig {
        StressConfig {
            name: "short",
            dims: [32; 3],
            viewport: [64, 64],
            cost: SHORT_COST,
            backend: None,
            load: Duration::from_millis(2500),
            settle: Duration::from_millis(1000),
            calibrate: Duration::from_millis(1500),
            control_rate_hz: 5.0,
            read_timeout_s: 0.8,
            message_timeout_s: 0.8,
            max_connections: 32,
            storm_connections: 200,
            storm_concurrency: 48,
            slowloris_connections: 8,
            many_subscribers: 64,
            slow_subscribers: 8,
            slow_subscriber_delay: Duration::from_millis(200),
            ws_clients: 32,
            stalled_ws_clients: 8,
            max_recovery: Duration::from_millis(1500),
            max_rss_growth: SHORT_MAX_RSS_GROWTH,
            drain_timeout: Duration::from_secs(10),
        }
    }

    /// The measured run: 64³ volumes, 128² frames, 20 s of load per scenario.
    pub fn long() -> StressConfig {
        StressConfig {
            name: "long",
            dims: [64; 3],
            viewport: [128, 128],
            cost: LONG_COST,
            backend: None,
            load: Duration::from_secs(20),
            settle: Duration::from_secs(3),
            calibrate: Duration::from_secs(5),
            control_rate_hz: 5.0,
            read_timeout_s: 5.0,
            message_timeout_s: 2.0,
            max_connections: 32,
            storm_connections: 2000,
            storm_concurrency: 64,
            slowloris_connections: 16,
            many_subscribers: 256,
            slow_subscribers: 16,
            slow_subscriber_delay: Duration::from_millis(200),
            ws_clients: 48,
            stalled_ws_clients: 16,
            max_recovery: Duration::from_millis(1500),
            max_rss_growth: LONG_MAX_RSS_GROWTH,
            drain_timeout: Duration::from_secs(20),
        }
    }

    /// The server configuration a scenario runs with.
    pub fn server_config(&self) -> ServerConfig {
        let mut c = ServerConfig::default();
        c.default_scene.viewport = self.viewport;
        c.read_timeout_s = self.read_timeout_s;
        c.message_timeout_s = self.message_timeout_s;
        c.max_connections = self.max_connections;
        c.shutdown_grace_s = 2.0;
        c.review.ring_mib = STRESS_RING_MIB;
        if let Some(b) = self.backend {
            c.backend = b;
        }
        c
    }

    /// The synthetic renderer's cost model, unless a real backend was asked for.
    pub fn synthetic_cost(&self) -> Option<[f64; 3]> {
        self.backend.is_none().then_some(self.cost)
    }

    /// The renderer in words, for reports.
    pub fn renderer_name(&self) -> String {
        match self.backend {
            None => format!(
                "synthetic cost-model renderer (`server::render::SyntheticRenderer`, cost {:?})",
                self.cost
            ),
            Some(b) => format!("the real renderer, backend `{}`", b.name()),
        }
    }

    /// Bytes of one u8 volume.
    pub fn volume_bytes(&self) -> u64 {
        self.dims.iter().map(|&d| u64::from(d)).product()
    }
}
