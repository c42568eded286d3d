//! Sustained throughput with adaptation on: a sender streams the beating heart at a live-echo
//! rate into a real server over loopback (native format), the controller adapts, and we report
//! what the server sustained — frames rendered per second, volumes received, skipped and
//! rejected, deadline misses after settling, latency — and the settings and frontier error the
//! controller settled on.
//!
//! `cargo bench -p server --bench sustained` (release). Environment:
//! - `SUSTAINED_SECONDS` (default 20): measuring time per configuration;
//! - `SUSTAINED_SIZES` (default `128,256`): volume edge lengths;
//! - `SUSTAINED_RATE` (default 25): volumes per second sent;
//! - `SUSTAINED_BACKEND` (default `auto`): a `--backend` value (auto, gpu, cpu, reference,
//!   synthetic);
//! - `SUSTAINED_VIEWPORT` (default 256): square viewport edge.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use bytes::BytesMut;
use protocol::native::{self, NativeMessage};
use server::ServerConfig;
use server::config::BackendChoice;
use simulator::phantom::{PhantomKind, PhantomSpec};
use tokio::io::AsyncWriteExt;
use tokio::net::TcpStream;

mod common;
use common::{PHASES, env};

/// Seconds at the start of each run not counted (controller settling, caches).
const WARMUP_S: f64 = 4.0;

fn main() {
    let seconds: f64 = env("SUSTAINED_SECONDS", 20.0);
    let rate: f64 = env("SUSTAINED_RATE", 25.0);
    let viewport: u32 = env("SUSTAINED_VIEWPORT", 256);
    let sizes: Vec<u32> = std::env::var("SUSTAINED_SIZES")
        .unwrap_or_else(|_| "128,256".into())
        .split(',')
        .filter_map(|s| s.trim().parse().ok())
        .collect();
    let backend: BackendChoice = env("SUSTAINED_BACKEND", BackendChoice::Auto);
    let rt = tokio::runtime::Runtime::new().expect("tokio runtime");
    println!(
        "sustained: {rate} volumes/s sent, viewport {viewport}², {seconds} s per size after {WARMUP_S} s warm-up"
    );
    for size in sizes {
        rt.block_on(run(size, rate, viewport, seconds, backend));
    }
}

async fn run(size: u32, rate: f64, viewport: u32, seconds: f64, backend: BackendChoice) {
    let mut spec = PhantomSpec::new(PhantomKind::Heart, [size; 3]);
    spec.stream = "heart".into();
    let t_gen = Instant::now();
    let phases = tokio::task::spawn_blocking(move || common::phases(&spec))
        .await
        .expect("phantom generation");
    let gen_s = t_gen.elapsed().as_secs_f64();

    let mut cfg = ServerConfig {
        backend,
        ..ServerConfig::default()
    };
    cfg.default_scene.viewport = [viewport, viewport];
    cfg.default_scene.latency_budget_s = 0.5;
    let (h, addr, run) = common::serve(cfg).await;
    let backend_desc = h.status().backend;

    // Encode once per phase; patch nothing per send but the sequence (re-encode is cheap
    // relative to the render, and keeps the CRCs right).
    let mut socket = TcpStream::connect(addr).await.expect("connect");
    socket.set_nodelay(true).ok();
    let period = Duration::from_secs_f64(1.0 / rate);
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    let t0 = Instant::now();
    let mut seq = 0u64;
    let mut at_warmup = None;
    let total = WARMUP_S + seconds;
    while t0.elapsed().as_secs_f64() < total {
        tick.tick().await;
        let mut v = phases[(seq % u64::from(PHASES)) as usize].clone();
        v.sequence = seq;
        let mut buf = BytesMut::new();
        native::encode(&NativeMessage::Volume(v), &mut buf).expect("encode");
        socket.write_all(&buf).await.expect("send");
        seq += 1;
        if at_warmup.is_none() && t0.elapsed().as_secs_f64() >= WARMUP_S {
            at_warmup = Some((Instant::now(), h.stream("heart").expect("stream")));
        }
    }
    let (t_w, s0) = at_warmup.expect("warm-up snapshot");
    let s1 = h.stream("heart").expect("stream");
    let dt = t_w.elapsed().as_secs_f64();
    let decisions = h.decisions("heart").unwrap_or_default();
    // The settings the controller used most in the measured part, and how often it changed.
    let measured: Vec<_> = decisions.iter().filter(|d| d.frame > s0.rendered).collect();
    let mut counts: BTreeMap<String, (usize, f64)> = BTreeMap::new();
    for d in &measured {
        let e = counts
            .entry(d.chosen.to_string())
            .or_insert((0, d.error_mad_covered));
        e.0 += 1;
    }
    let settled = counts
        .iter()
        .max_by_key(|(_, (n, _))| *n)
        .map(|(k, (n, e))| format!("{k} ({n}/{} frames, frontier error {e:.4})", measured.len()))
        .unwrap_or_else(|| "-".into());
    let changes = measured.iter().filter(|d| d.changed).count();
    let rendered = s1.rendered - s0.rendered;
    let received = s1.received - s0.received;
    let misses = s1.render.deadline_misses - s0.render.deadline_misses;
    println!(
        "{size}³ u8 ({:.1} MB/volume, {PHASES} phases generated in {gen_s:.1} s) on {backend_desc}:",
        phases[0].byte_len() as f64 * 1e-6
    );
    println!(
        "  sustained {:.2} frames/s rendered of {:.2} volumes/s received ({} skipped stale, {} rejected) over {dt:.1} s",
        rendered as f64 / dt,
        received as f64 / dt,
        s1.skipped_stale - s0.skipped_stale,
        s1.rejected - s0.rejected,
    );
    println!(
        "  frame time p50 {:.1} ms p99 {:.1} ms; latency p50 {:.1} ms p99 {:.1} ms; deadline {:.1} ms; misses {misses}/{rendered}; setting changes {changes}",
        s1.render.frame_time_s.p50 * 1e3,
        s1.render.frame_time_s.p99 * 1e3,
        s1.render.latency_s.p50 * 1e3,
        s1.render.latency_s.p99 * 1e3,
        s1.deadline_s * 1e3,
    );
    println!("  settled on {settled}");
    if let Some(d) = decisions.last() {
        println!("  last decision: {}", d.reason);
    }
    let model = h
        .decisions("heart")
        .and_then(|d| d.last().map(|d| (d.predicted_s, s1.render.measured_s)));
    if let Some((p, m)) = model {
        println!(
            "  predicted {:.1} ms vs measured {:.1} ms",
            p * 1e3,
            m.unwrap_or(f64::NAN) * 1e3
        );
    }
    h.shutdown();
    let _ = run.await;
}
