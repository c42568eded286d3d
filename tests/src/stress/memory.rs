//! The memory-budget stress: many senders push large OpenIGTLink images at once, each within
//! `--max-body-bytes`, together asking for many times the server's memory budget, while a clean
//! native control stream of small volumes runs beside them.
//!
//! It shows, on an in-process server with the synthetic renderer:
//! - the budget's own peak never over the budget (exact: the server's accounting);
//! - the process's resident memory (`VmHWM`, reset before the load through
//!   `/proc/self/clear_refs`) growing by less than the budget plus [`MemoryStressConfig::overhead`];
//! - every complete message sent received or refused and counted (nothing lost unaccounted);
//! - the control stream received in full with no rejects, and rendered.
//!
//! The senders write one shared image body (only their 58-byte headers differ), so the harness
//! itself adds one body to the process's memory, measured in the baseline.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use protocol::igtl;
use protocol::{Volume, Voxels, WireFormat};
use server::ServerConfig;
use server::budget::{BudgetSetting, format_bytes};
use simulator::stream::client::encode_volume;
use tokio::io::AsyncWriteExt;
use tokio::net::TcpStream;

use super::StressError;
use super::report::{Check, Verdict};
use crate::TestServer;

/// Offset and length of the device name in an OpenIGTLink header.
const DEVICE_AT: usize = 14;
const DEVICE_LEN: usize = 20;

/// Everything the memory-budget stress is sized by.
#[derive(Debug, Clone, PartialEq)]
pub struct MemoryStressConfig {
    pub name: &'static str,
    /// Connections sending large images at once, each its own stream.
    pub senders: usize,
    /// Size of each large image (u8).
    pub dims: [u32; 3],
    /// The server's memory budget (bytes).
    pub budget: u64,
    /// The server's memory wait (seconds).
    pub wait_s: f64,
    /// How long the senders send.
    pub load: Duration,
    /// Growth of resident memory allowed beyond the budget: the base receive buffers
    /// (64 KiB per connection), the renderer's and encoder's working memory, thread stacks,
    /// and the allocator keeping freed large blocks for reuse.
    pub overhead: u64,
    /// The clean control stream: volume size and rate.
    pub control_dims: [u32; 3],
    pub control_rate_hz: f64,
}

impl MemoryStressConfig {
    /// The CI version: 12 senders of 6 MiB images against a 64 MiB budget, 3 s.
    pub fn short() -> MemoryStressConfig {
        MemoryStressConfig {
            name: "short",
            senders: 12,
            dims: [256, 256, 96],
            budget: 64 << 20,
            wait_s: 0.5,
            load: Duration::from_secs(3),
            overhead: 64 << 20,
            control_dims: [32, 32, 32],
            control_rate_hz: 5.0,
        }
    }

    /// The measured run: 32 senders of 48 MiB images against a 512 MiB budget, 20 s.
    pub fn long() -> MemoryStressConfig {
        MemoryStressConfig {
            name: "long",
            senders: 32,
            dims: [512, 512, 192],
            budget: 512 << 20,
            wait_s: 2.0,
            load: Duration::from_secs(20),
            overhead: 128 << 20,
            control_dims: [64, 64, 64],
            control_rate_hz: 5.0,
        }
    }

    /// Bytes of one large image's voxels.
    pub fn image_bytes(&self) -> u64 {
        self.dims.iter().map(|&d| u64::from(d)).product()
    }

    /// What all senders ask for at once: each message's buffer and its voxels, plus two held
    /// volumes (waiting and rendering) per stream.
    pub fn demand(&self) -> u64 {
        self.senders as u64 * self.image_bytes() * 4
    }
}

/// What the memory stress measured, and its checks.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MemoryStressReport {
    pub config: String,
    pub senders: usize,
    pub image_bytes: u64,
    pub budget: u64,
    pub demand: u64,
    pub overhead: u64,
    /// Resident memory before the load and its peak during it (bytes).
    pub rss_baseline: u64,
    pub rss_peak: u64,
    /// How the peak was taken (`VmHWM after clear_refs`, or the 20 ms sampler).
    pub rss_method: &'static str,
    /// The budget's own peak (bytes granted at once).
    pub budget_peak: u64,
    pub sent: u64,
    /// Messages the server counted: received (rendered, skipped, refused against their stream)
    /// or refused before their stream existed.
    pub received: u64,
    pub rendered: u64,
    pub skipped_stale: u64,
    pub refused: u64,
    pub refused_by_reason: Vec<(String, u64)>,
    /// Messages refused before their stream existed for reasons other than the budget.
    pub other_rejects: Vec<(String, u64)>,
    pub waits: u64,
    pub waited_s: f64,
    /// Control stream: sent, received, rendered, rejected.
    pub control: [u64; 4],
    pub load_s: f64,
    /// The machine's load average (1, 5, 15 min) when the load started, as `/proc/loadavg` says.
    pub loadavg: String,
    pub checks: Vec<Check>,
}

impl MemoryStressReport {
    pub fn passed(&self) -> bool {
        self.checks.iter().all(Check::passed)
    }

    fn check(&mut self, name: &'static str, passed: bool, detail: String) {
        self.checks.push(Check {
            name,
            verdict: Verdict::of(passed),
            detail,
        });
    }

    pub fn text(&self) -> String {
        let mib = |b: u64| b as f64 / f64::from(1 << 20);
        let mut s = format!(
            "== memory-budget ({}) [{}]\n   load: {} senders × {:.0} MiB images for {:.1} s, \
             demand {:.0} MiB against a {:.0} MiB budget (load average {})\n   memory: budget peak {:.1} MiB; \
             resident {:.1} → {:.1} MiB (+{:.1}, bound budget + {:.0} MiB; {})\n   messages: sent {} \
             counted {} rendered {} skipped-stale {} refused {} {:?}; {} waits ({:.1} s)\n   \
             control: sent {} received {} rendered {} rejected {}\n",
            self.config,
            if self.passed() { "PASS" } else { "FAIL" },
            self.senders,
            mib(self.image_bytes),
            self.load_s,
            mib(self.demand),
            mib(self.budget),
            self.loadavg,
            mib(self.budget_peak),
            mib(self.rss_baseline),
            mib(self.rss_peak),
            mib(self.rss_peak.saturating_sub(self.rss_baseline)),
            mib(self.overhead),
            self.rss_method,
            self.sent,
            self.received,
            self.rendered,
            self.skipped_stale,
            self.refused,
            self.refused_by_reason,
            self.waits,
            self.waited_s,
            self.control[0],
            self.control[1],
            self.control[2],
            self.control[3],
        );
        for c in &self.checks {
            s.push_str(&format!(
                "   [{}] {}: {}\n",
                c.verdict.tag(),
                c.name,
                c.detail
            ));
        }
        s
    }

    /// One Markdown table row (header: [`MemoryStressReport::markdown_header`]).
    pub fn markdown_row(&self) -> String {
        let mib = |b: u64| b as f64 / f64::from(1 << 20);
        format!(
            "| {} | {} × {:.0} MiB | {:.0} MiB | {:.0} MiB | {:.1} MiB | +{:.1} MiB (≤ {:.0} + {:.0}) | {} / {} / {} | {} | {}/{}/{} | {} |",
            self.config,
            self.senders,
            mib(self.image_bytes),
            mib(self.demand),
            mib(self.budget),
            mib(self.budget_peak),
            mib(self.rss_peak.saturating_sub(self.rss_baseline)),
            mib(self.budget),
            mib(self.overhead),
            self.sent,
            self.received,
            self.refused,
            self.waits,
            self.control[0],
            self.control[2],
            self.control[3],
            if self.passed() { "pass" } else { "FAIL" }
        )
    }

    pub fn markdown_header() -> &'static str {
        "| run | senders × image | demand | budget | budget peak | resident growth (bound) | sent / received / refused | waits | control sent/rendered/rejected | checks |\n|---|---|---|---|---|---|---|---|---|---|"
    }
}

/// Resets the process's peak resident set size (`VmHWM`) to the current one; `false` where the
/// kernel does not let it.
fn reset_peak_rss() -> bool {
    std::fs::write("/proc/self/clear_refs", "5").is_ok()
}

/// Sends the shared image body under this sender's header until `stop`; returns the complete
/// messages written.
async fn big_sender(
    addr: std::net::SocketAddr,
    header: Vec<u8>,
    body: Arc<Vec<u8>>,
    stop: Arc<AtomicBool>,
) -> u64 {
    let Ok(mut s) = TcpStream::connect(addr).await else {
        return 0;
    };
    let _ = s.set_nodelay(true);
    let mut sent = 0;
    while !stop.load(Ordering::Relaxed) {
        if s.write_all(&header).await.is_err() || s.write_all(&body).await.is_err() {
            break;
        }
        sent += 1;
    }
    sent
}

/// Runs the memory-budget stress.
pub async fn run(cfg: &MemoryStressConfig) -> Result<MemoryStressReport, StressError> {
    let mut sc = ServerConfig::default();
    sc.memory.budget = BudgetSetting::Bytes(cfg.budget);
    sc.memory.wait_s = cfg.wait_s;
    sc.max_connections = cfg.senders + 8;
    sc.max_streams = cfg.senders + 8;
    sc.default_scene.viewport = [64, 64];
    // 5 ms per frame: the render loop frees held volumes quickly, so what is measured is the
    // budget, not a slow renderer.
    let srv = TestServer::synthetic(sc, [0.005, 0.0, 0.0]).await?;
    let addr = srv.addr;

    // One image body for every sender; each sender's header names its own stream.
    let n = usize::try_from(cfg.image_bytes()).unwrap_or(usize::MAX);
    let mut image = Volume::new(cfg.dims, Voxels::U8(vec![0; n]))?;
    if let Voxels::U8(v) = &mut image.voxels {
        for (i, x) in v.iter_mut().enumerate() {
            *x = (i % 251) as u8;
        }
    }
    let wire = encode_volume(WireFormat::OpenIgtLink, "big-00", &image)?;
    drop(image);
    let body = Arc::new(wire[igtl::HEADER_LEN..].to_vec());
    let headers: Vec<Vec<u8>> = (0..cfg.senders)
        .map(|k| {
            let mut h = wire[..igtl::HEADER_LEN].to_vec();
            let mut name = [0u8; DEVICE_LEN];
            let text = format!("big-{k:02}");
            name[..text.len()].copy_from_slice(text.as_bytes());
            h[DEVICE_AT..DEVICE_AT + DEVICE_LEN].copy_from_slice(&name);
            h
        })
        .collect();
    drop(wire);

    let rss_baseline = crate::memory().map_or(0, |m| m.rss);
    let loadavg = std::fs::read_to_string("/proc/loadavg")
        .map(|t| t.split_whitespace().take(3).collect::<Vec<_>>().join(" "))
        .unwrap_or_else(|_| "unknown".into());
    let hwm_reset = reset_peak_rss();
    let sampler = super::observe::MemorySampler::start();
    let stop = Arc::new(AtomicBool::new(false));
    let t0 = Instant::now();
    let senders: Vec<_> = headers
        .into_iter()
        .map(|h| tokio::spawn(big_sender(addr, h, body.clone(), stop.clone())))
        .collect();

    // The clean control stream, beside them.
    let control_sent = Arc::new(AtomicU64::new(0));
    let control = {
        let (stop, sent, dims, rate, load) = (
            stop.clone(),
            control_sent.clone(),
            cfg.control_dims,
            cfg.control_rate_hz,
            cfg.load,
        );
        tokio::spawn(async move {
            let mut s = TcpStream::connect(addr).await?;
            let n = dims.iter().map(|&d| d as usize).product();
            let mut tick = tokio::time::interval(Duration::from_secs_f64(1.0 / rate));
            let t0 = Instant::now();
            for seq in 0u64.. {
                tick.tick().await;
                if stop.load(Ordering::Relaxed) || t0.elapsed() >= load {
                    break;
                }
                let mut v = Volume::new(dims, Voxels::U8(vec![(seq % 200) as u8 + 20; n]))?;
                v.stream = "control".into();
                v.sequence = seq;
                v.timestamp_us = 1_000_000 + seq * 200_000;
                s.write_all(&encode_volume(WireFormat::Native, "control", &v)?)
                    .await?;
                sent.fetch_add(1, Ordering::Relaxed);
            }
            Ok::<_, StressError>(s)
        })
    };

    tokio::time::sleep(cfg.load).await;
    stop.store(true, Ordering::Relaxed);
    let mut sent = 0;
    for t in senders {
        sent += t.await.map_err(|e| StressError::Task(e.to_string()))?;
    }
    let control_conn = control
        .await
        .map_err(|e| StressError::Task(e.to_string()))??;
    let load_s = t0.elapsed().as_secs_f64();
    // Quiet for longer than a message can wait for memory: nothing is still on its way.
    let quiet = Duration::from_secs_f64(cfg.wait_s + 0.5);
    let (_, drained) = crate::drain(&srv.handle, quiet, Duration::from_secs(60)).await;
    let sampled_peak = sampler.finish();
    let rss_peak = match (hwm_reset, crate::memory()) {
        (true, Some(m)) => m.hwm,
        _ => sampled_peak,
    };
    drop(control_conn);

    let status = srv.handle.status();
    let streams = srv.handle.streams();
    let mem = status.memory.clone();
    let mut r = MemoryStressReport {
        config: cfg.name.to_owned(),
        senders: cfg.senders,
        image_bytes: cfg.image_bytes(),
        budget: cfg.budget,
        demand: cfg.demand(),
        overhead: cfg.overhead,
        rss_baseline,
        rss_peak,
        rss_method: if hwm_reset {
            "VmHWM after clear_refs"
        } else {
            "sampled every 20 ms"
        },
        budget_peak: mem.peak_bytes,
        sent,
        waits: mem.waits_total,
        waited_s: mem.waited_seconds_total,
        refused_by_reason: mem.refused_total.clone().into_iter().collect(),
        load_s,
        loadavg,
        ..MemoryStressReport::default()
    };
    let mut control = [control_sent.load(Ordering::Relaxed), 0, 0, 0];
    let mut truncated = 0;
    for s in &streams {
        if s.stream == "control" {
            control[1] = s.received;
            control[2] = s.rendered;
            control[3] = s.rejected;
            continue;
        }
        truncated += s.rejected_by_reason.get("truncated").copied().unwrap_or(0);
        r.received += s.received;
        r.rendered += s.rendered;
        r.skipped_stale += s.skipped_stale;
        r.refused += s
            .rejected_by_reason
            .get("memory_budget")
            .copied()
            .unwrap_or(0);
    }
    // Refused before their stream existed: by the budget, or for any other reason (which the
    // accounting check then shows).
    let unattributed: u64 = status.unattributed_rejects.values().sum();
    r.refused += status
        .unattributed_rejects
        .get("memory_budget")
        .copied()
        .unwrap_or(0);
    r.received += unattributed;
    r.other_rejects = status
        .unattributed_rejects
        .iter()
        .filter(|(k, _)| k.as_str() != "memory_budget")
        .map(|(k, v)| (k.clone(), *v))
        .collect();
    r.control = control;

    r.check(
        "budget never exceeded",
        mem.peak_bytes <= cfg.budget,
        format!(
            "peak {} of {}",
            format_bytes(mem.peak_bytes),
            format_bytes(cfg.budget)
        ),
    );
    let growth = rss_peak.saturating_sub(rss_baseline);
    r.check(
        "resident memory under budget + overhead",
        growth <= cfg.budget + cfg.overhead,
        format!(
            "+{} ≤ {} + {}",
            format_bytes(growth),
            format_bytes(cfg.budget),
            format_bytes(cfg.overhead)
        ),
    );
    r.check(
        "under pressure",
        cfg.demand() > cfg.budget && mem.waits_total > 0,
        format!(
            "demand {} > budget, {} waits",
            format_bytes(cfg.demand()),
            mem.waits_total
        ),
    );
    r.check(
        "every message accounted for",
        r.received == sent && truncated == 0 && r.other_rejects.is_empty(),
        format!(
            "sent {sent}, received or refused {} ({} refused by the budget), {truncated} \
             truncated, other refusals {:?}",
            r.received, r.refused, r.other_rejects
        ),
    );
    r.check(
        "control stream served",
        control[1] == control[0] && control[3] == 0 && control[2] * 2 >= control[0],
        format!(
            "sent {} received {} rendered {} rejected {}",
            control[0], control[1], control[2], control[3]
        ),
    );
    // What the review's cine rings keep after the load stays theirs (within their share of
    // the budget); everything ingest took comes back.
    let after = srv.handle.status().memory;
    let ingest_left = after.used_bytes - after.review_bytes;
    r.check(
        "memory given back",
        drained
            && ingest_left == 0
            && after.review_bytes as f64 <= cfg.budget as f64 * server::budget::REVIEW_SHARE,
        format!(
            "drained {drained}, {} still granted to ingest; the cine rings keep {} (at most {} of \
             the budget)",
            format_bytes(ingest_left),
            format_bytes(after.review_bytes),
            server::budget::REVIEW_SHARE
        ),
    );
    r.check("server stops cleanly", srv.stop().await, String::new());
    Ok(r)
}
