//! The scenarios: what each one sends, how it is run, and what is asserted.
//!
//! Every scenario runs the same frame: a fresh server on `127.0.0.1:0` with the synthetic
//! cost-model renderer; a frame log (a subscriber that keeps up) and a memory sampler; a clean
//! control stream beside the scenario's own streams; the scenario's load, faults or attacks;
//! draining; a probe stream that must still render; shutdown. Then the common checks (server up,
//! nothing panicked, every volume accounted for, control stream unaffected, memory bound) and
//! the scenario's own.

use std::collections::{BTreeMap, BTreeSet};
use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use protocol::{ScalarType, WireFormat};
use server::ServerHandle;
use server::frontier::{Frontier, FrontierPoint};
use server::stats::{ServerStatus, StreamStats};
use simulator::stream::fault::{Fault, FaultPlan};
use simulator::stream::{Producer, Schedule, Segment};
use tokio_util::sync::CancellationToken;

use super::attacks::{self, Cut, StormReport};
use super::host::{HostStalls, HostWatch};
use super::observe::{
    FrameLog, FrameRecord, MemorySampler, SubscriberTally, Subscribers, percentile,
};
use super::report::{ScenarioReport, Verdict};
use super::sender::{self, SendLog, SenderSpec};
use super::ws::{self, WsTally};
use super::{StressConfig, StressError};
use crate::TestServer;

/// Smallest deadline-met ratio (after settling) accepted where the offered load is one the
/// controller can adapt to (steady rates up to 4× sustained, ramps, jitter, pauses, many
/// streams, subscribers). The controller keeps 15 % headroom; 10 % misses allows for a loaded
/// 2-core CI machine oversleeping.
pub const MIN_DEADLINE_MET: f64 = 0.90;
/// The clean control stream must get at least this fraction of its volumes rendered (it sends
/// at 5 volumes/s, far below what the render thread does between two of its volumes).
pub const CONTROL_MIN_RENDERED: f64 = 0.90;
/// The control stream's p99 latency bound: a few frame times, far below what a queue would
/// build up.
pub const CONTROL_MAX_LATENCY_S: f64 = 0.5;
/// p99 latency bound under bursts: latest-wins means a burst is skipped, never queued.
pub const MAX_BURST_LATENCY_S: f64 = 0.5;
/// Time beyond the configured timeout within which the server must cut an idle or trickling
/// connection (the timer, the task wake-up and the close).
pub const CUT_SLACK: Duration = Duration::from_millis(500);
/// Frames a timing check must have left once the host's stalls are set aside (see
/// [`super::host`]); with fewer the check is inconclusive and the short tests run the scenario
/// again.
pub const MIN_JUDGED_FRAMES: usize = 15;
/// Control volumes the control stream's timing check must have left, likewise.
pub const MIN_JUDGED_CONTROL: usize = 8;
/// Time before a frame's render in which a host stall still touches it (the decision before
/// the render clock starts, the hand-off to the frame log after it).
pub const STALL_PAD: Duration = Duration::from_millis(10);
/// Time after a stall in which the control stream's volumes still count as touched by it:
/// the render thread works off what the stall held up, oldest first, within a few frames.
pub const CONTROL_STALL_AFTERMATH: Duration = Duration::from_millis(100);
/// Volumes the probe stream sends after a scenario.
pub const PROBE_VOLUMES: u64 = 5;
/// How long the probe stream may take to get a frame rendered.
pub const PROBE_TIMEOUT: Duration = Duration::from_secs(5);
/// The first faulted sequence number, and the spacing of faults (a stream names itself with
/// its first volumes, so that rejects can be charged to it).
pub const FIRST_FAULT: u64 = 5;
pub const FAULT_SPACING: u64 = 10;
/// Subject-stream rate in the fault scenarios, as a fraction of the sustained rate.
pub const FAULT_LOAD: f64 = 0.5;

/// Inter-arrival periods added to [`StressConfig::max_recovery`]: a stream can only recover
/// with its next intact volume (two periods when the fault also cost the following frame, as a
/// truncated frame does).
pub const RECOVERY_PERIODS: f64 = 2.0;

/// The pause-and-resume scenario's pause as a fraction of the server's read timeout.
pub const PAUSE_OF_READ_TIMEOUT: f64 = 0.75;
/// A reconnect storm starts this long after the streams, so that they are connected: a
/// connection that arrives while the storm holds every slot is refused, by design.
pub const STORM_DELAY: Duration = Duration::from_millis(500);

/// The scenarios, in the order a full run goes through them.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Scenario {
    Steady1x,
    Steady2x,
    Steady4x,
    Ramp,
    Bursts,
    Jitter,
    PauseResume,
    EightStreams,
    SlowSubscribers,
    ManySubscribers,
    WrongCrc,
    Truncated,
    Garbage,
    OversizedHeader,
    OversizedDims,
    Slowloris,
    DisconnectMidFrame,
    ReconnectStorm,
    NanInf,
}

impl Scenario {
    pub const ALL: [Scenario; 19] = [
        Scenario::Steady1x,
        Scenario::Steady2x,
        Scenario::Steady4x,
        Scenario::Ramp,
        Scenario::Bursts,
        Scenario::Jitter,
        Scenario::PauseResume,
        Scenario::EightStreams,
        Scenario::SlowSubscribers,
        Scenario::ManySubscribers,
        Scenario::WrongCrc,
        Scenario::Truncated,
        Scenario::Garbage,
        Scenario::OversizedHeader,
        Scenario::OversizedDims,
        Scenario::Slowloris,
        Scenario::DisconnectMidFrame,
        Scenario::ReconnectStorm,
        Scenario::NanInf,
    ];

    pub const fn name(self) -> &'static str {
        match self {
            Scenario::Steady1x => "steady-1x",
            Scenario::Steady2x => "steady-2x",
            Scenario::Steady4x => "steady-4x",
            Scenario::Ramp => "ramp",
            Scenario::Bursts => "bursts",
            Scenario::Jitter => "jitter",
            Scenario::PauseResume => "pause-resume",
            Scenario::EightStreams => "eight-streams",
            Scenario::SlowSubscribers => "slow-subscribers",
            Scenario::ManySubscribers => "many-subscribers",
            Scenario::WrongCrc => "wrong-crc",
            Scenario::Truncated => "truncated",
            Scenario::Garbage => "garbage",
            Scenario::OversizedHeader => "oversized-header",
            Scenario::OversizedDims => "oversized-dims",
            Scenario::Slowloris => "slowloris",
            Scenario::DisconnectMidFrame => "disconnect-mid-frame",
            Scenario::ReconnectStorm => "reconnect-storm",
            Scenario::NanInf => "nan-inf",
        }
    }

    pub fn parse(s: &str) -> Option<Scenario> {
        Scenario::ALL.into_iter().find(|x| x.name() == s)
    }

    pub fn description(self) -> &'static str {
        match self {
            Scenario::Steady1x => "steady rate at the sustained full-accuracy rate",
            Scenario::Steady2x => "steady rate at 2× the sustained full-accuracy rate",
            Scenario::Steady4x => "steady rate at 4× the sustained full-accuracy rate",
            Scenario::Ramp => "rate ramp 0.5× → 4× → 0.5×",
            Scenario::Bursts => "0.5× with bursts of 10 volumes at 10×",
            Scenario::Jitter => "1× with ±40 % inter-arrival jitter",
            Scenario::PauseResume => "1×, a pause (¾ of the read timeout), 1× again",
            Scenario::EightStreams => "8 concurrent streams (native and OpenIGTLink), 1× in all",
            Scenario::SlowSubscribers => "1× with live-frame subscribers that read slowly",
            Scenario::ManySubscribers => "1× with many live-frame subscribers",
            Scenario::WrongCrc => "wrong CRC every 10th frame (native + OpenIGTLink)",
            Scenario::Truncated => "truncated frame every 10th frame (native + OpenIGTLink)",
            Scenario::Garbage => "garbage bytes before every 10th frame (native + OpenIGTLink)",
            Scenario::OversizedHeader => {
                "1 TiB length claim every 10th frame (native + OpenIGTLink)"
            }
            Scenario::OversizedDims => "2⁶⁰-voxel dimension claim every 10th frame (native)",
            Scenario::Slowloris => "senders trickling a frame byte by byte, and an idle connection",
            Scenario::DisconnectMidFrame => {
                "disconnect mid-frame every 10th frame, then reconnect (native + OpenIGTLink)"
            }
            Scenario::ReconnectStorm => {
                "reconnect storm: many short connections, more at once than the cap"
            }
            Scenario::NanInf => "f32 volumes full of NaN / ±Inf (native + OpenIGTLink)",
        }
    }

    fn fault(self) -> Option<Fault> {
        match self {
            Scenario::WrongCrc => Some(Fault::WrongCrc),
            Scenario::Truncated => Some(Fault::Truncated),
            Scenario::Garbage => Some(Fault::Garbage),
            Scenario::OversizedHeader => Some(Fault::OversizedHeader),
            Scenario::DisconnectMidFrame => Some(Fault::DisconnectMidFrame),
            _ => None,
        }
    }
}

/// The measured full-accuracy rate the steady scenarios are sized by.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    /// Volumes per second rendered at the most accurate frontier point while flooded.
    pub sustained_hz: f64,
    /// Median frame time at that point (s).
    pub frame_time_s: f64,
    /// The most accurate frontier point's error (mad-covered).
    pub full_accuracy_error: f64,
    pub frames: usize,
    /// The share of the measured frames' time the host's stalls covered (see `super::host`):
    /// a renderer that computes loses that share of its rate, one that sleeps (the synthetic
    /// renderer) only part of it.
    pub host_stalled: f64,
}

/// The most accurate point of the built-in frontier for the default stream preset.
pub fn full_accuracy_point() -> Option<FrontierPoint> {
    let all = server::frontier::builtin();
    let preset = server::scene::SceneRequest::default().preset;
    Frontier::select(&all, &preset)?
        .pareto()
        .into_iter()
        .min_by(|a, b| a.error_mad_covered.total_cmp(&b.error_mad_covered))
}

/// Error (mad-covered) of [`full_accuracy_point`] (0 when there is no frontier).
pub fn full_accuracy_error() -> f64 {
    full_accuracy_point().map_or(0.0, |p| p.error_mad_covered)
}

async fn build_producer(cfg: &StressConfig, scalar: ScalarType) -> Result<Producer, StressError> {
    let dims = cfg.dims;
    tokio::task::spawn_blocking(move || sender::producer(dims, scalar))
        .await
        .map_err(|e| StressError::Task(e.to_string()))
}

/// Measures the sustained rate at full accuracy: the scene's accuracy bound admits only the
/// most accurate frontier point, one stream floods the server, and the rate of rendered frames
/// after the first quarter is the figure.
pub async fn calibrate(cfg: &StressConfig) -> Result<Calibration, StressError> {
    let err = full_accuracy_error();
    let mut sc = cfg.server_config();
    sc.default_scene.max_error_mad_covered = Some(err * 1.0001 + 1e-12);
    // The bound selects the frontier's most accurate point here; the audits' correction of
    // the synthetic renderer's error would move it.
    sc.audit.enabled = false;
    let srv = TestServer::start(sc, cfg.synthetic_cost()).await?;
    let producer = build_producer(cfg, ScalarType::U8).await?;
    let log = FrameLog::start(&srv.handle);
    let watch = HostWatch::start();
    // Far above what full accuracy renders: the slot always holds a fresh volume.
    let flood = SenderSpec::steady("calibrate", WireFormat::Native, 400.0, cfg.calibrate);
    let cancel = CancellationToken::new();
    let sent = sender::send(flood, producer, srv.addr, cancel).await?;
    let _ = crate::drain(&srv.handle, Duration::from_millis(100), cfg.drain_timeout).await;
    let (frames, _) = log.finish().await;
    let host = watch.finish();
    srv.stop().await;
    let skip = frames.len() / 4;
    let tail = &frames[skip.min(frames.len())..];
    let (rate, stalled) = match (tail.first(), tail.last()) {
        (Some(a), Some(b)) if tail.len() > 2 && b.at > a.at => {
            let span = (b.at - a.at).as_secs_f64();
            let stalled = host.within(a.at, b.at).as_secs_f64() / span;
            ((tail.len() - 1) as f64 / span, stalled)
        }
        _ => (0.0, 0.0),
    };
    let mut ft: Vec<f64> = tail.iter().map(|f| f.frame_time_s).collect();
    if rate <= 0.0 {
        return Err(StressError::Task(format!(
            "calibration rendered {} frames of {} sent",
            frames.len(),
            sent.frames()
        )));
    }
    Ok(Calibration {
        sustained_hz: rate,
        frame_time_s: percentile(&mut ft, 0.5),
        full_accuracy_error: err,
        frames: frames.len(),
        host_stalled: stalled,
    })
}

/// What runs beside the streams.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Attack {
    None,
    Slowloris,
    Storm,
}

#[derive(Debug)]
struct Plan {
    subjects: Vec<SenderSpec>,
    scalar: ScalarType,
    extra_subscribers: Option<(usize, Duration)>,
    /// Dashboard WebSocket clients: how many, and whether they stall.
    ws_clients: Option<(usize, bool)>,
    attack: Attack,
}

/// What a run produced, for the checks.
#[derive(Debug, Default)]
struct Outcome {
    logs: Vec<SendLog>,
    control: Option<SendLog>,
    probe: Option<SendLog>,
    settled: Vec<StreamStats>,
    end: Vec<StreamStats>,
    drained: bool,
    status: Option<ServerStatus>,
    frames: Vec<FrameRecord>,
    log_lagged: u64,
    subscribers: SubscriberTally,
    ws: Vec<WsTally>,
    ws_started: bool,
    rss_start: u64,
    rss_peak: u64,
    panics: u64,
    probe_rendered: bool,
    stopped_cleanly: bool,
    cuts: Vec<Cut>,
    idle_cut: Option<Cut>,
    storm: Option<StormReport>,
    connections_settled: bool,
    /// Latest frame of each subject stream has only finite pixels.
    finite_frames: BTreeMap<String, bool>,
    settle_at: Option<Instant>,
    load_s: f64,
    /// What the host-stall watch saw from the start of the load to the end of the run.
    host: HostStalls,
}

fn fault_sequences(rate_hz: f64, load: Duration) -> BTreeSet<u64> {
    let expected = (rate_hz * load.as_secs_f64()) as u64;
    (FIRST_FAULT..expected.saturating_sub(5))
        .step_by(FAULT_SPACING as usize)
        .collect()
}

/// The pause of the pause-and-resume scenario: a third of the load, but shorter than the read
/// timeout (a longer silence closes the connection, by design; see the disconnect scenarios).
fn pause_s(cfg: &StressConfig) -> f64 {
    (cfg.load.as_secs_f64() / 3.0).min(PAUSE_OF_READ_TIMEOUT * cfg.read_timeout_s)
}

fn plan(s: Scenario, cfg: &StressConfig, cal: &Calibration) -> Plan {
    let r = cal.sustained_hz;
    let load = cfg.load;
    let steady = |name: &str, fmt, k: f64| SenderSpec::steady(name, fmt, k * r, load);
    // The subject stream on a schedule of its own.
    let scheduled = |segments: Vec<Segment>, repeat: bool| SenderSpec {
        schedule: Schedule { segments, repeat },
        ..steady("subject", WireFormat::Native, 1.0)
    };
    let mut p = Plan {
        subjects: Vec::new(),
        scalar: ScalarType::U8,
        extra_subscribers: None,
        ws_clients: None,
        attack: Attack::None,
    };
    let secs = load.as_secs_f64();
    match s {
        Scenario::Steady1x | Scenario::Steady2x | Scenario::Steady4x => {
            let k = match s {
                Scenario::Steady1x => 1.0,
                Scenario::Steady2x => 2.0,
                _ => 4.0,
            };
            p.subjects.push(steady("subject", WireFormat::Native, k));
        }
        Scenario::Ramp => {
            let up_and_down = vec![
                Segment::Ramp {
                    from_hz: 0.5 * r,
                    to_hz: 4.0 * r,
                    duration_s: secs / 2.0,
                },
                Segment::Ramp {
                    from_hz: 4.0 * r,
                    to_hz: 0.5 * r,
                    duration_s: secs / 2.0,
                },
            ];
            p.subjects.push(scheduled(up_and_down, false));
        }
        Scenario::Bursts => {
            let trickle_then_burst = vec![
                Segment::Steady {
                    rate_hz: 0.5 * r,
                    duration_s: Some(0.5),
                },
                Segment::Burst {
                    count: 10,
                    rate_hz: 10.0 * r,
                },
            ];
            p.subjects.push(scheduled(trickle_then_burst, true));
        }
        Scenario::Jitter => {
            let mut spec = steady("subject", WireFormat::Native, 1.0);
            spec.jitter = Duration::from_secs_f64(0.4 / r);
            p.subjects.push(spec);
        }
        Scenario::PauseResume => {
            let third = Segment::Steady {
                rate_hz: r,
                duration_s: Some(secs / 3.0),
            };
            let pause = Segment::Pause {
                duration_s: pause_s(cfg),
            };
            p.subjects
                .push(scheduled(vec![third.clone(), pause, third], false));
        }
        Scenario::EightStreams => {
            for i in 0..8 {
                let fmt = if i % 2 == 0 {
                    WireFormat::Native
                } else {
                    WireFormat::OpenIgtLink
                };
                let mut spec = steady(&format!("s{i}"), fmt, 1.0 / 8.0);
                spec.seed = 100 + i;
                p.subjects.push(spec);
            }
        }
        Scenario::SlowSubscribers => {
            p.subjects.push(steady("subject", WireFormat::Native, 1.0));
            p.extra_subscribers = Some((cfg.slow_subscribers, cfg.slow_subscriber_delay));
            p.ws_clients = Some((cfg.stalled_ws_clients, true));
        }
        Scenario::ManySubscribers => {
            p.subjects.push(steady("subject", WireFormat::Native, 1.0));
            p.extra_subscribers = Some((cfg.many_subscribers, Duration::ZERO));
            p.ws_clients = Some((cfg.ws_clients, false));
        }
        Scenario::WrongCrc
        | Scenario::Truncated
        | Scenario::Garbage
        | Scenario::OversizedHeader
        | Scenario::DisconnectMidFrame => {
            let fault = s.fault().unwrap_or(Fault::WrongCrc);
            let at = fault_sequences(FAULT_LOAD * r, load);
            for (name, fmt) in [
                ("subject-nat", WireFormat::Native),
                ("subject-igt", WireFormat::OpenIgtLink),
            ] {
                let mut spec = steady(name, fmt, FAULT_LOAD);
                spec.faults = FaultPlan {
                    at: at.iter().map(|&q| (q, fault)).collect(),
                    rate: 0.0,
                    kinds: Vec::new(),
                };
                p.subjects.push(spec);
            }
        }
        Scenario::OversizedDims => {
            let mut spec = steady("subject-nat", WireFormat::Native, FAULT_LOAD);
            spec.dims_claims = fault_sequences(FAULT_LOAD * r, load);
            p.subjects.push(spec);
        }
        Scenario::Slowloris => {
            p.subjects
                .push(steady("subject", WireFormat::Native, FAULT_LOAD));
            p.attack = Attack::Slowloris;
        }
        Scenario::ReconnectStorm => {
            p.subjects
                .push(steady("subject", WireFormat::Native, FAULT_LOAD));
            p.attack = Attack::Storm;
        }
        Scenario::NanInf => {
            p.scalar = ScalarType::F32;
            for (name, fmt) in [
                ("subject-nat", WireFormat::Native),
                ("subject-igt", WireFormat::OpenIgtLink),
            ] {
                let mut spec = steady(name, fmt, FAULT_LOAD);
                spec.non_finite = true;
                p.subjects.push(spec);
            }
        }
    }
    p
}

/// A clean native volume frame (for the storm and the trickling senders).
fn clean_frame(producer: &Producer, stream: &str) -> Result<Vec<u8>, StressError> {
    let mut v = producer.volume_at(Duration::ZERO);
    v.stream = stream.to_owned();
    Ok(simulator::stream::client::encode_volume(
        WireFormat::Native,
        stream,
        &v,
    )?)
}

async fn wait_connections_closed(h: &ServerHandle, timeout: Duration) -> bool {
    let t0 = Instant::now();
    while t0.elapsed() < timeout {
        if h.status().connections_open == 0 {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    false
}

async fn execute(cfg: &StressConfig, plan: &Plan) -> Result<Outcome, StressError> {
    crate::install_panic_counter();
    let panics0 = crate::panics();
    let mut out = Outcome {
        rss_start: crate::memory().map_or(0, |m| m.rss),
        load_s: cfg.load.as_secs_f64(),
        ..Outcome::default()
    };
    let sampler = MemorySampler::start();
    let host = HostWatch::start();
    let srv = TestServer::start(cfg.server_config(), cfg.synthetic_cost()).await?;
    let h = srv.handle.clone();
    let producer = build_producer(cfg, plan.scalar).await?;
    let u8_producer = if plan.scalar == ScalarType::U8 {
        producer.clone()
    } else {
        build_producer(cfg, ScalarType::U8).await?
    };
    let frame_log = FrameLog::start(&h);
    let extra = plan
        .extra_subscribers
        .map(|(n, d)| Subscribers::start(&h, n, d));
    let cancel = CancellationToken::new();
    let mut ws_tasks = Vec::new();
    if let Some((n, stall)) = plan.ws_clients {
        let http = server::http::spawn(
            h.clone(),
            SocketAddr::from(([127, 0, 0, 1], 0)),
            server::http::HttpConfig::default(),
        )
        .await;
        if let Ok((http_addr, _task)) = http {
            out.ws_started = true;
            let stream = plan
                .subjects
                .first()
                .map_or("subject".to_owned(), |s| s.stream.clone());
            for _ in 0..n {
                ws_tasks.push(tokio::spawn(ws::client(
                    http_addr,
                    stream.clone(),
                    stall,
                    cancel.clone(),
                    cfg.load + Duration::from_secs(15),
                )));
            }
        }
    }

    // The control stream, then the scenario's streams and attacks, all at once.
    let control = SenderSpec::steady(
        "control",
        WireFormat::Native,
        cfg.control_rate_hz,
        cfg.load + Duration::from_millis(500),
    );
    let control_task = tokio::spawn(sender::send(
        control,
        u8_producer.clone(),
        srv.addr,
        cancel.clone(),
    ));
    let t_load = Instant::now();
    let subject_tasks: Vec<_> = plan
        .subjects
        .iter()
        .map(|s| {
            tokio::spawn(sender::send(
                s.clone(),
                producer.clone(),
                srv.addr,
                cancel.clone(),
            ))
        })
        .collect();
    let attack_task = match plan.attack {
        Attack::None => None,
        Attack::Slowloris => {
            let frame = clean_frame(&u8_producer, "slowloris")?;
            let addr = srv.addr;
            let mt = Duration::from_secs_f64(cfg.message_timeout_s);
            let rt = Duration::from_secs_f64(cfg.read_timeout_s);
            let n = cfg.slowloris_connections;
            Some(tokio::spawn(async move {
                // Bytes come 4× faster than the read timeout: only the message timeout cuts.
                let trickles: Vec<_> = (0..n)
                    .map(|_| {
                        tokio::spawn(attacks::trickle(
                            addr,
                            frame.clone(),
                            mt / 4,
                            4 * mt + Duration::from_secs(2),
                        ))
                    })
                    .collect();
                let idle =
                    attacks::trickle(addr, Vec::new(), rt, 4 * rt + Duration::from_secs(2)).await;
                let mut cuts = Vec::new();
                for t in trickles {
                    if let Ok(c) = t.await {
                        cuts.push(c);
                    }
                }
                (cuts, Some(idle), None)
            }))
        }
        Attack::Storm => {
            let frame = Arc::new(clean_frame(&u8_producer, "storm")?);
            let (addr, total, conc) = (srv.addr, cfg.storm_connections, cfg.storm_concurrency);
            let limit = cfg.load + Duration::from_secs(10);
            Some(tokio::spawn(async move {
                tokio::time::sleep(STORM_DELAY).await;
                let r = attacks::storm(addr, total, conc, frame, limit).await;
                (Vec::new(), None, Some(r))
            }))
        }
    };

    // Settling: the controller's first decisions are not what is measured.
    tokio::time::sleep(cfg.settle).await;
    out.settle_at = Some(Instant::now());
    out.settled = h.streams();

    let bound = cfg.load + Duration::from_secs(15);
    for t in subject_tasks {
        match tokio::time::timeout(bound, t).await {
            Ok(Ok(Ok(l))) => out.logs.push(l),
            Ok(Ok(Err(e))) => return Err(e),
            _ => return Err(StressError::Task("a sender did not finish".into())),
        }
    }
    out.load_s = t_load.elapsed().as_secs_f64().max(1e-3);
    if let Some(t) = attack_task
        && let Ok(Ok((cuts, idle, storm))) = tokio::time::timeout(bound, t).await
    {
        out.cuts = cuts;
        out.idle_cut = idle;
        out.storm = storm;
    }
    if let Ok(Ok(Ok(l))) = tokio::time::timeout(bound, control_task).await {
        out.control = Some(l);
    }
    cancel.cancel();
    for t in ws_tasks {
        if let Ok(Ok(w)) = tokio::time::timeout(Duration::from_secs(5), t).await {
            out.ws.push(w);
        }
    }
    let _ = crate::drain(&h, Duration::from_millis(100), cfg.drain_timeout).await;

    // The probe: a fresh stream on a fresh connection must still render.
    let mut probe = SenderSpec::steady("probe", WireFormat::Native, 20.0, Duration::from_secs(2));
    probe.count = Some(PROBE_VOLUMES);
    out.probe = Some(sender::send(probe, u8_producer, srv.addr, CancellationToken::new()).await?);
    let t0 = Instant::now();
    while t0.elapsed() < PROBE_TIMEOUT {
        if h.stream("probe").is_some_and(|s| s.rendered > 0) {
            out.probe_rendered = true;
            break;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    let (end, drained) = crate::drain(&h, Duration::from_millis(100), cfg.drain_timeout).await;
    out.end = end;
    out.drained = drained;
    out.connections_settled = wait_connections_closed(&h, Duration::from_secs(5)).await;
    out.status = Some(h.status());
    for s in &plan.subjects {
        let finite = h
            .latest_rendered(&s.stream)
            .map(|f| f.rgba.iter().all(|x| x.is_finite()));
        if let Some(f) = finite {
            out.finite_frames.insert(s.stream.clone(), f);
        }
    }
    let running = srv.is_running();
    if let Some(x) = extra {
        out.subscribers = x.finish().await;
    }
    let (frames, lagged) = frame_log.finish().await;
    out.frames = frames;
    out.log_lagged = lagged;
    out.stopped_cleanly = running && srv.stop().await;
    out.rss_peak = sampler.finish();
    out.host = host.finish();
    out.panics = crate::panics() - panics0;
    Ok(out)
}

/// A stream's intact volumes as its timing checks judge them, given the latency of each one
/// rendered (by sequence): a rendered volume with its latency less the host's stalls between
/// its writing and its frame (`Some`), a skipped one (replaced by the next before it was
/// rendered) as `None` — unless a host stall fell between its writing and the next one's
/// (the latency bound, for the last), which sets it aside.
fn judged_volumes(
    log: &SendLog,
    rendered: &BTreeMap<u64, f64>,
    host: &HostStalls,
) -> Vec<Option<f64>> {
    log.sent
        .iter()
        .enumerate()
        .filter_map(|(i, v)| {
            let from = v.at.checked_sub(STALL_PAD).unwrap_or(v.at);
            match rendered.get(&v.sequence) {
                Some(&l) => {
                    let l = l.clamp(0.0, 3600.0);
                    let end = v.at + Duration::from_secs_f64(l) + STALL_PAD;
                    Some(Some((l - host.within(from, end).as_secs_f64()).max(0.0)))
                }
                None => {
                    let until = log
                        .sent
                        .get(i + 1)
                        .map_or(v.at + Duration::from_secs_f64(CONTROL_MAX_LATENCY_S), |n| {
                            n.at
                        });
                    let touched = host.touches(from, until + STALL_PAD, CONTROL_STALL_AFTERMATH);
                    (!touched).then_some(None)
                }
            }
        })
        .collect()
}

/// The latency of each frame of `stream` in the frame log, by sequence.
fn latencies(frames: &[FrameRecord], stream: &str) -> BTreeMap<u64, f64> {
    frames
        .iter()
        .filter(|f| f.stream == stream)
        .map(|f| (f.sequence, f.latency_s))
        .collect()
}

fn stats<'a>(v: &'a [StreamStats], name: &str) -> Option<&'a StreamStats> {
    v.iter().find(|s| s.stream == name)
}

/// Runs one scenario and returns its report with every check's verdict.
pub async fn run_scenario(
    s: Scenario,
    cfg: &StressConfig,
    cal: &Calibration,
) -> Result<ScenarioReport, StressError> {
    let wall = Instant::now();
    let plan = plan(s, cfg, cal);
    let out = execute(cfg, &plan).await?;
    let mut r = ScenarioReport {
        scenario: s.name(),
        description: s.description().to_owned(),
        streams: plan.subjects.len(),
        dims: cfg.dims,
        rss_start: out.rss_start,
        rss_peak: out.rss_peak,
        rss_hwm: crate::memory().map_or(0, |m| m.hwm),
        panics: out.panics,
        ..ScenarioReport::default()
    };
    let judge = Judge {
        s,
        cfg,
        cal,
        plan: &plan,
        out: &out,
        subjects: plan.subjects.iter().map(|s| s.stream.as_str()).collect(),
        settle_at: out.settle_at.unwrap_or(wall),
    };
    judge.figures(&mut r);
    let unrecovered = judge.recovery(&mut r);
    judge.common_checks(&mut r);
    judge.own_checks(&mut r, unrecovered);
    r.wall_s = wall.elapsed().as_secs_f64();
    Ok(r)
}

/// What a scenario's report is made from: the scenario, its configuration and plan, and what
/// the run recorded.
struct Judge<'a> {
    s: Scenario,
    cfg: &'a StressConfig,
    cal: &'a Calibration,
    plan: &'a Plan,
    out: &'a Outcome,
    /// The streams the scenario is about (not the control or probe streams).
    subjects: Vec<&'a str>,
    /// Frames from here on are judged: the server has settled.
    settle_at: Instant,
}

impl Judge<'_> {
    fn is_subject(&self, name: &str) -> bool {
        self.subjects.contains(&name)
    }

    /// The subjects' frames after settling.
    fn after(&self) -> Vec<&FrameRecord> {
        self.out
            .frames
            .iter()
            .filter(|f| self.is_subject(&f.stream) && f.at >= self.settle_at)
            .collect()
    }

    /// The sending period of `stream` (seconds; 0 when it sent at no rate).
    fn period_of(&self, stream: &str) -> f64 {
        self.out
            .logs
            .iter()
            .find(|l| l.stream == stream)
            .map(SendLog::rate_hz)
            .filter(|r| *r > 0.0)
            .map_or(0.0, |r| 1.0 / r)
    }

    /// What the host's stalls took (see `super::host`): a frame's time, or its volume's wait
    /// when `span_s` is its latency, less the stalls between its start (`span_s` before it
    /// reached the log) and then, which is what it would have taken had the host left the
    /// machine alone; and whether a stall fell in the inter-arrival period before its start
    /// (the volume the stall held up arrives late and the next on time: that gap, and the
    /// server's deadline with it, is short).
    fn host_free(&self, f: &FrameRecord, span_s: f64) -> (f64, bool) {
        let span_s = span_s.clamp(0.0, 3600.0);
        let start =
            f.at.checked_sub(Duration::from_secs_f64(span_s) + STALL_PAD)
                .unwrap_or(f.at);
        let stalled = self.out.host.within(start, f.at).as_secs_f64();
        let before = Duration::from_secs_f64(self.period_of(&f.stream));
        let after_stall = self.out.host.touches(
            start.checked_sub(before).unwrap_or(start),
            start,
            Duration::ZERO,
        );
        ((span_s - stalled).max(0.0), after_stall)
    }

    /// The figures: what was sent, received, rendered and rejected, the deadline share met
    /// after settling, the latency and the error.
    fn figures(&self, r: &mut ScenarioReport) {
        let (out, cal, subjects) = (self.out, self.cal, &self.subjects[..]);
        r.sent = out.logs.iter().map(SendLog::frames).sum();
        r.offered_hz = r.sent as f64 / out.load_s;
        r.load_factor = r.offered_hz / cal.sustained_hz;
        let (mut d_rendered, mut d_misses) = (0u64, 0u64);
        for name in subjects {
            if let Some(e) = stats(&out.end, name) {
                r.received += e.received;
                r.rendered += e.rendered;
                r.skipped_stale += e.skipped_stale;
                r.rejected += e.rejected;
                for (k, v) in &e.rejected_by_reason {
                    *r.rejected_by_reason.entry(k.clone()).or_default() += v;
                }
                let (r0, m0) = stats(&out.settled, name)
                    .map_or((0, 0), |s| (s.rendered, s.render.deadline_misses));
                d_rendered += e.rendered.saturating_sub(r0);
                d_misses += e.render.deadline_misses.saturating_sub(m0);
            }
        }
        r.rendered_hz = r.rendered as f64 / out.load_s;
        r.unattributed_rejects = out
            .status
            .as_ref()
            .map_or(0, |st| st.unattributed_rejects.values().sum());
        r.deadline_met = (d_rendered > 0).then(|| 1.0 - d_misses as f64 / d_rendered as f64);
        let after = self.after();
        r.notes.push(out.host.summary());
        let mut lat: Vec<f64> = after.iter().map(|f| f.latency_s).collect();
        r.latency_p50_s = percentile(&mut lat, 0.5);
        r.latency_p99_s = percentile(&mut lat, 0.99);
        if !after.is_empty() {
            r.mean_error_mad_covered =
                after.iter().map(|f| f.error_mad_covered).sum::<f64>() / after.len() as f64;
        }
    }

    /// Each fault's recovery (its end to the next frame of a later volume of the same stream;
    /// for a pause, the first frame after it); returns the faults never recovered from.
    fn recovery(&self, r: &mut ScenarioReport) -> u64 {
        let (s, out) = (self.s, self.out);
        let is_subject = |name: &str| self.is_subject(name);
        let mut recoveries = Vec::new();
        let mut unrecovered = 0u64;
        for log in &out.logs {
            for fe in &log.fault_ends {
                r.faults += 1;
                let next = out.frames.iter().find(|f| {
                    f.stream == log.stream && f.timestamp_us > fe.timestamp_us + 500 && f.at > fe.at
                });
                match next {
                    Some(f) => recoveries.push((f.at - fe.at).as_secs_f64()),
                    None => unrecovered += 1,
                }
            }
        }
        if s == Scenario::PauseResume {
            // The pause is the fault: the first frame after the longest gap, arrival to frame.
            let subj: Vec<&FrameRecord> = out
                .frames
                .iter()
                .filter(|f| is_subject(&f.stream))
                .collect();
            if let Some(i) = (1..subj.len())
                .max_by(|&a, &b| (subj[a].at - subj[a - 1].at).cmp(&(subj[b].at - subj[b - 1].at)))
            {
                r.faults = 1;
                recoveries.push(subj[i].latency_s);
                r.notes.push(format!(
                    "pause seen by the frame log: {:.0} ms without a frame",
                    (subj[i].at - subj[i - 1].at).as_secs_f64() * 1e3
                ));
            }
        }
        if !recoveries.is_empty() {
            r.recovery_max_s = Some(recoveries.iter().copied().fold(0.0, f64::max));
            r.recovery_mean_s = Some(recoveries.iter().sum::<f64>() / recoveries.len() as f64);
        }
        unrecovered
    }

    /// The checks every scenario passes: the server stays up, nothing panics, every volume is
    /// accounted for on both sides, the control stream is unaffected, memory stays bounded.
    fn common_checks(&self, r: &mut ScenarioReport) {
        let (cfg, out) = (self.cfg, self.out);
        // Common checks.
        r.check(
            "server stays up",
            out.probe_rendered && out.stopped_cleanly,
            format!(
                "probe stream rendered: {}; server ran to the end and shut down cleanly: {}",
                out.probe_rendered, out.stopped_cleanly
            ),
        );
        r.check(
            "nothing panics",
            out.panics == 0,
            format!("{} panic(s) counted by the hook", out.panics),
        );
        let unbalanced: Vec<String> = out
            .end
            .iter()
            .filter(|s| !crate::fully_accounted(s))
            .map(|s| {
                format!(
                    "{}: received {} ≠ rendered {} + skipped {} + rejected {} (pending {}, in flight {})",
                    s.stream, s.received, s.rendered, s.skipped_stale, s.rejected, s.pending, s.in_flight
                )
            })
            .collect();
        r.check(
            "every volume accounted for (server)",
            out.drained && unbalanced.is_empty(),
            if unbalanced.is_empty() {
                format!(
                    "received = rendered + skipped stale + rejected for all {} streams after draining",
                    out.end.len()
                )
            } else {
                unbalanced.join("; ")
            },
        );
        // Sender side: nothing accepted that was not sent; clean streams lose nothing.
        let mut sender_issues = Vec::new();
        let clean_logs = out
            .control
            .iter()
            .chain(out.probe.iter())
            .chain(out.logs.iter().filter(|l| l.faults() == 0));
        for l in clean_logs {
            match stats(&out.end, &l.stream) {
                // A write that failed (the server refused the connection at its cap, or closed
                // it) may or may not have delivered its frame.
                Some(st)
                    if st.received >= l.clean
                        && st.received <= l.clean + l.uncertain
                        && st.rejected == 0 => {}
                Some(st) => sender_issues.push(format!(
                    "{}: sent {} clean, server received {} rejected {} (uncertain writes {})",
                    l.stream, l.clean, st.received, st.rejected, l.uncertain
                )),
                None if l.clean == 0 => {}
                None => sender_issues.push(format!("{}: server never saw it", l.stream)),
            }
        }
        for l in out.logs.iter().filter(|l| l.faults() > 0) {
            if let Some(st) = stats(&out.end, &l.stream) {
                let accepted = st.received - st.rejected;
                if accepted > l.intact() + l.uncertain {
                    sender_issues.push(format!(
                        "{}: server accepted {accepted} volumes, only {} intact were sent",
                        l.stream,
                        l.intact()
                    ));
                }
                r.notes.push(format!(
                    "{}: sent {} intact + {} faulted ({} uncertain, {} unsent, {} connections), server accepted {} rejected {} {:?}",
                    l.stream,
                    l.clean,
                    l.faults(),
                    l.uncertain,
                    l.unsent,
                    l.connections,
                    accepted,
                    st.rejected,
                    st.rejected_by_reason
                ));
            }
        }
        r.check(
            "every volume accounted for (senders)",
            sender_issues.is_empty(),
            if sender_issues.is_empty() {
                "clean streams: received = sent, 0 rejected; faulted streams: accepted ≤ intact sent"
                    .to_owned()
            } else {
                sender_issues.join("; ")
            },
        );
        if let Some(c) = &out.control {
            let st = stats(&out.end, "control");
            let (rec, ren, rej) = st.map_or((0, 0, 0), |s| (s.received, s.rendered, s.rejected));
            let mut cl: Vec<f64> = out
                .frames
                .iter()
                .filter(|f| f.stream == "control")
                .map(|f| f.latency_s)
                .collect();
            r.control_latency_p99_s = percentile(&mut cl, 0.99);
            r.control = Some([c.frames(), rec, ren, rej]);
            r.check(
                "control stream intact",
                rej == 0 && rec == c.clean,
                format!(
                    "sent {} at {:.1}/s, received {rec}, rejected {rej}",
                    c.clean,
                    c.rate_hz()
                ),
            );
            // Timing, with the host's stalls taken out (see `judged_volumes`).
            let judged = judged_volumes(c, &latencies(&out.frames, "control"), &out.host);
            let judged_rendered = judged.iter().flatten().count();
            let mut jl: Vec<f64> = judged.iter().flatten().copied().collect();
            let judged_p99 = percentile(&mut jl, 0.99);
            let set_aside = c.sent.len() - judged.len();
            let verdict = if judged.len() < MIN_JUDGED_CONTROL {
                Verdict::Inconclusive
            } else {
                Verdict::of(
                    judged_rendered as f64 >= CONTROL_MIN_RENDERED * judged.len() as f64
                        && judged_p99 <= CONTROL_MAX_LATENCY_S,
                )
            };
            r.judge(
                "control stream unaffected",
                verdict,
                format!(
                    "{judged_rendered} of {} control volumes rendered (≥ {:.0} % needed), latency p99 {:.1} ms less the host's stalls (≤ {:.0} ms); {set_aside} skipped ones set aside, a host stall fell before the next{}",
                    judged.len(),
                    CONTROL_MIN_RENDERED * 100.0,
                    judged_p99 * 1e3,
                    CONTROL_MAX_LATENCY_S * 1e3,
                    if verdict == Verdict::Inconclusive {
                        format!(" (at least {MIN_JUDGED_CONTROL} needed to judge)")
                    } else {
                        String::new()
                    }
                ),
            );
        } else {
            r.check(
                "control stream unaffected",
                false,
                "the control sender did not finish",
            );
        }
        let growth = out.rss_peak.saturating_sub(out.rss_start);
        r.check(
            "memory under bound",
            growth <= cfg.max_rss_growth,
            format!(
                "peak RSS {:.1} MiB, {:.1} MiB over the start; bound +{} MiB (StressConfig::max_rss_growth: at most 2 volumes per stream, one message per connection, bounded subscriber queues, a cine ring of STRESS_RING_MIB per stream)",
                out.rss_peak as f64 / 1048576.0,
                growth as f64 / 1048576.0,
                cfg.max_rss_growth >> 20,
            ),
        );
    }

    /// The scenario's own checks: deadlines (for the load scenarios), then what the scenario
    /// is about.
    fn own_checks(&self, r: &mut ScenarioReport, unrecovered: u64) {
        let (s, cal) = (self.s, self.cal);
        if matches!(
            s,
            Scenario::Steady1x
                | Scenario::Steady2x
                | Scenario::Steady4x
                | Scenario::Ramp
                | Scenario::Jitter
                | Scenario::PauseResume
                | Scenario::EightStreams
                | Scenario::SlowSubscribers
                | Scenario::ManySubscribers
        ) {
            self.deadlines(r);
        }
        match s {
            Scenario::Steady4x | Scenario::Steady2x => {
                r.notes.push(format!(
                    "controller settled on mean error {:.4} (full accuracy {:.4})",
                    r.mean_error_mad_covered, cal.full_accuracy_error
                ));
            }
            Scenario::Bursts => self.bursts(r),
            Scenario::PauseResume => {
                r.check(
                    "rendering resumes after the pause",
                    r.recovery_max_s.is_some_and(|x| x <= self.recovery_bound()),
                    format!(
                        "first frame after the pause {} ms after its volume arrived",
                        r.recovery_max_s
                            .map_or("—".into(), |x| format!("{:.0}", x * 1e3))
                    ),
                );
            }
            Scenario::EightStreams => self.every_stream_renders(r),
            Scenario::SlowSubscribers | Scenario::ManySubscribers => self.subscribers(r),
            Scenario::WrongCrc
            | Scenario::Truncated
            | Scenario::Garbage
            | Scenario::OversizedHeader
            | Scenario::OversizedDims
            | Scenario::DisconnectMidFrame => self.faults_recover(r, unrecovered),
            Scenario::Slowloris => self.slowloris(r),
            Scenario::ReconnectStorm => self.reconnect_storm(r),
            Scenario::NanInf => self.non_finite(r),
            _ => {}
        }
    }

    /// The load scenarios: the deadlines met after settling, no rejects on clean streams.
    ///
    /// A frame over its deadline is set aside, not judged, when the host's stalls account for
    /// the overrun (without them it would have fitted, or a stall just before it shortened its
    /// deadline).
    fn deadlines(&self, r: &mut ScenarioReport) {
        let cfg = self.cfg;
        let after = self.after();
        let (mut judged, mut judged_met, mut set_aside) = (0usize, 0usize, 0usize);
        for f in &after {
            if f.frame_time_s <= f.deadline_s {
                judged += 1;
                judged_met += 1;
                continue;
            }
            let (free, after_stall) = self.host_free(f, f.frame_time_s);
            if free <= f.deadline_s || after_stall {
                set_aside += 1;
            } else {
                judged += 1;
            }
        }
        let met = judged_met as f64 / judged.max(1) as f64;
        let verdict = if judged < MIN_JUDGED_FRAMES {
            Verdict::Inconclusive
        } else {
            Verdict::of(met >= MIN_DEADLINE_MET)
        };
        r.judge(
            "deadlines met after settling",
            verdict,
            format!(
                "{:.1} % of {judged} frames after {:.1} s met their deadline (≥ {:.0} % needed); {set_aside} misses set aside, the host's stalls took their overrun{}",
                met * 100.0,
                cfg.settle.as_secs_f64(),
                MIN_DEADLINE_MET * 100.0,
                if verdict == Verdict::Inconclusive {
                    format!(" (at least {MIN_JUDGED_FRAMES} needed to judge)")
                } else {
                    String::new()
                }
            ),
        );
        let rejected: u64 = r.rejected + r.unattributed_rejects;
        r.check(
            "no rejects on clean streams",
            rejected == 0,
            format!("{rejected} rejected"),
        );
    }

    /// How long a recovery may take: the configured time plus [`RECOVERY_PERIODS`]
    /// inter-arrival periods of the slowest faulted stream (recovery waits for the next volume
    /// at least).
    fn recovery_bound(&self) -> f64 {
        let slowest_period = self
            .out
            .logs
            .iter()
            .map(|l| l.rate_hz())
            .filter(|r| *r > 0.0)
            .map(|r| 1.0 / r)
            .fold(0.0, f64::max);
        self.cfg.max_recovery.as_secs_f64() + RECOVERY_PERIODS * slowest_period
    }

    /// Bursts: stale volumes are skipped, not queued, and the latency stays bounded.
    fn bursts(&self, r: &mut ScenarioReport) {
        let after = self.after();
        let host_free = |f: &FrameRecord, span_s: f64| self.host_free(f, span_s);
        // Latency less the host's stalls during the volume's wait.
        let mut lat: Vec<f64> = after.iter().map(|f| host_free(f, f.latency_s).0).collect();
        let n = lat.len();
        let p99 = percentile(&mut lat, 0.99);
        let verdict = if r.skipped_stale == 0 {
            Verdict::Failed
        } else if n < MIN_JUDGED_FRAMES {
            Verdict::Inconclusive
        } else {
            Verdict::of(p99 <= MAX_BURST_LATENCY_S)
        };
        r.judge(
            "bursts are skipped, not queued",
            verdict,
            format!(
                "{} stale volumes skipped, latency p99 {:.1} ms less the host's stalls (≤ {:.0} ms) over {n} frames",
                r.skipped_stale,
                p99 * 1e3,
                MAX_BURST_LATENCY_S * 1e3,
            ),
        );
    }

    /// Eight streams: every stream gets its share of the render thread.
    fn every_stream_renders(&self, r: &mut ScenarioReport) {
        let out = self.out;
        let subjects = &self.subjects[..];
        let shares: Vec<(&str, usize, usize)> = subjects
            .iter()
            .map(|&n| {
                let judged = out
                    .logs
                    .iter()
                    .find(|l| l.stream == n)
                    .map_or_else(Vec::new, |l| {
                        judged_volumes(l, &latencies(&out.frames, n), &out.host)
                    });
                (n, judged.iter().flatten().count(), judged.len())
            })
            .collect();
        let per: Vec<String> = shares
            .iter()
            .map(|(n, ren, judged)| format!("{n} {ren}/{judged}"))
            .collect();
        let all = shares.iter().all(|&(_, ren, judged)| {
            judged > 0 && ren as f64 >= CONTROL_MIN_RENDERED * judged as f64
        });
        r.check(
            "every stream renders",
            all,
            format!(
                "rendered/judged volumes per stream: {} (≥ {:.0} % each; skipped volumes a host stall fell before the next of are set aside)",
                per.join(", "),
                CONTROL_MIN_RENDERED * 100.0
            ),
        );
    }

    /// Slow or many subscribers (frame subscribers and dashboard WebSocket clients): they are
    /// served, and they never slow the render loop.
    fn subscribers(&self, r: &mut ScenarioReport) {
        let (s, plan, out) = (self.s, self.plan, self.out);
        let t = &out.subscribers;
        let fastest = t.received.iter().copied().max().unwrap_or(0);
        let slowest = t.received.iter().copied().min().unwrap_or(0);
        let lagged: u64 = t.lagged.iter().sum();
        let published = out.status.as_ref().map_or(0, |s| s.frames_published);
        r.notes.push(format!(
            "{} subscribers: frames received min {slowest} max {fastest}, skipped by lagging {lagged}; frames published {published}; the frame log missed {}",
            t.subscribers, out.log_lagged
        ));
        let complete = t.received.len() == t.subscribers;
        let ok = if s == Scenario::SlowSubscribers {
            // Slow ones fall behind and skip; the render loop does not wait for them.
            complete && lagged > 0 && out.log_lagged == 0
        } else {
            // Fast ones get (nearly) every frame.
            complete && slowest as f64 >= 0.9 * out.frames.len() as f64
        };
        let subject_frames = out.frames.iter().filter(|f| f.stream == "subject").count() as u64;
        let (want, stall) = plan.ws_clients.unwrap_or((0, false));
        let upgraded = out.ws.iter().filter(|w| w.upgraded).count();
        let ws_min = out.ws.iter().map(|w| w.frames).min().unwrap_or(0);
        let ws_max = out.ws.iter().map(|w| w.frames).max().unwrap_or(0);
        r.notes.push(format!(
            "{upgraded} of {want} dashboard WebSocket clients upgraded ({}), frames received min {ws_min} max {ws_max} of {subject_frames} rendered for the stream",
            if stall { "stalled: never reading" } else { "reading everything" }
        ));
        let ws_ok = out.ws_started
            && upgraded == want
            && (stall || ws_min as f64 >= 0.9 * subject_frames as f64);
        r.check(
            "dashboard WebSocket clients served",
            ws_ok,
            format!(
                "{upgraded} of {want} upgraded; {} (≥ 90 % of {subject_frames} frames needed for reading clients)",
                if stall { "stalled clients are not read from".to_owned() } else { format!("each got ≥ {ws_min}") }
            ),
        );
        r.check(
            "subscribers never slow the render loop",
            ok,
            format!(
                "{} of {} subscribers reported; the frame log got {} frames and missed {}",
                t.received.len(),
                t.subscribers,
                out.frames.len(),
                out.log_lagged
            ),
        );
    }

    /// Faulted messages: every fault is rejected and counted, and the stream recovers.
    fn faults_recover(&self, r: &mut ScenarioReport, unrecovered: u64) {
        let recovery_bound = self.recovery_bound();
        let rejects = r.rejected + r.unattributed_rejects;
        r.check(
            "every fault is rejected and counted",
            r.faults > 0 && rejects >= r.faults,
            format!(
                "{} faults sent, {rejects} rejects counted {:?}",
                r.faults, r.rejected_by_reason
            ),
        );
        r.check(
            "faulted streams recover",
            unrecovered == 0 && r.recovery_max_s.is_some_and(|x| x <= recovery_bound),
            format!(
                "{} of {} faults followed by a good frame; recovery max {} ms (≤ {} ms)",
                r.faults - unrecovered,
                r.faults,
                r.recovery_max_s
                    .map_or("—".into(), |x| format!("{:.0}", x * 1e3)),
                (recovery_bound * 1e3) as u64
            ),
        );
    }

    /// Trickling and idle connections are cut by their timeouts, and their slots come back.
    fn slowloris(&self, r: &mut ScenarioReport) {
        let (cfg, out) = (self.cfg, self.out);
        let mt = Duration::from_secs_f64(cfg.message_timeout_s) + CUT_SLACK;
        let rt = Duration::from_secs_f64(cfg.read_timeout_s) + CUT_SLACK;
        let worst = out.cuts.iter().map(|c| c.after).max().flatten();
        let all_cut = out.cuts.len() == cfg.slowloris_connections
            && out.cuts.iter().all(|c| c.after.is_some_and(|a| a <= mt));
        let sent: u64 = out.cuts.iter().map(|c| c.bytes_sent).sum();
        r.check(
            "trickling senders are cut by the message timeout",
            all_cut,
            format!(
                "{} of {} cut, the last after {} ms (≤ {} ms), {sent} bytes trickled in all",
                out.cuts.iter().filter(|c| c.after.is_some()).count(),
                cfg.slowloris_connections,
                worst.map_or("—".into(), |d| d.as_millis().to_string()),
                mt.as_millis()
            ),
        );
        let idle = out.idle_cut.and_then(|c| c.after);
        r.check(
            "an idle connection is cut by the read timeout",
            idle.is_some_and(|a| a <= rt && a.as_secs_f64() >= 0.5 * cfg.read_timeout_s),
            format!(
                "cut after {} ms (read timeout {} ms)",
                idle.map_or("—".into(), |d| d.as_millis().to_string()),
                (cfg.read_timeout_s * 1e3) as u64
            ),
        );
        r.check(
            "connection slots come back",
            out.connections_settled,
            format!(
                "open connections at the end: {}",
                out.status.as_ref().map_or(0, |s| s.connections_open)
            ),
        );
    }

    /// A storm of connections stays bounded, every connection is accounted for, and the slots
    /// come back.
    fn reconnect_storm(&self, r: &mut ScenarioReport) {
        let (cfg, out) = (self.cfg, self.out);
        let storm = out.storm.unwrap_or_default();
        let st = out.status.as_ref();
        let seen = st.map_or(0, |s| s.connections_total + s.connections_refused);
        let ours: u64 = out
            .logs
            .iter()
            .chain(out.control.iter())
            .chain(out.probe.iter())
            .map(|l| u64::from(l.connections))
            .sum::<u64>()
            + storm.connected;
        r.notes.push(format!(
            "storm: {} attempts, {} connected, {} failed, {:.2} s; server: {} served, {} refused at the cap",
            storm.attempts,
            storm.connected,
            storm.connect_failures,
            storm.elapsed.as_secs_f64(),
            st.map_or(0, |s| s.connections_total),
            st.map_or(0, |s| s.connections_refused)
        ));
        r.check(
            "storm is bounded and every connection accounted for",
            storm.attempts == cfg.storm_connections as u64
                && storm.finished == storm.attempts
                && seen == ours,
            format!(
                "{} of {} attempts finished; server saw {seen} connections (served + refused), the harness made {ours}",
                storm.finished, cfg.storm_connections
            ),
        );
        r.check(
            "connection slots come back",
            out.connections_settled,
            format!(
                "open connections at the end: {}",
                st.map_or(0, |s| s.connections_open)
            ),
        );
    }

    /// NaN and infinite voxels are replaced and counted, and the frames stay finite.
    fn non_finite(&self, r: &mut ScenarioReport) {
        let out = self.out;
        let subjects = &self.subjects[..];
        let sent: u64 = out.logs.iter().map(|l| l.non_finite_voxels).sum();
        let counted: u64 = subjects
            .iter()
            .filter_map(|n| stats(&out.end, n))
            .map(|s| s.non_finite_voxels)
            .sum();
        let finite = !out.finite_frames.is_empty() && out.finite_frames.values().all(|&f| f);
        r.check(
            "non-finite voxels are replaced and counted",
            sent > 0 && counted == sent && r.rejected == 0,
            format!(
                "{sent} non-finite voxels sent, {counted} counted by the server, {} rejected",
                r.rejected
            ),
        );
        r.check(
            "frames stay finite",
            finite && r.rendered > 0,
            format!(
                "latest frames all finite: {:?}; {} rendered",
                out.finite_frames, r.rendered
            ),
        );
    }
}
