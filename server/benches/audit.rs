//! The live audit on real scenes: a real server with the configured renderer (auto: the CPU
//! path without a GPU), volumes offered in-process at a live rate, the audit on. For each
//! scene it prints the setting the controller settled on, the error the frontier claims for
//! it, what the first audit measured (before calibration), and after calibration what the
//! frames claim and what the audits measure; with a minimum accuracy, the setting the
//! controller moved to. The figures of `server/README.md` ("Audit") come from here.
//!
//! `cargo bench -p server --bench audit` (release). Environment:
//! - `AUDIT_SECONDS` (default 60): time per scene;
//! - `AUDIT_SIZE` (default 128): volume edge (the demo's);
//! - `AUDIT_VIEWPORT` (default 256): square viewport edge (the demo's);
//! - `AUDIT_DUTY` (default: the server's 0.05): `audit.duty_cycle`;
//! - `AUDIT_BACKEND` (default `auto`);
//! - `AUDIT_SCENES` (default all): comma-separated names of the table below.

use std::time::{Duration, Instant};

use server::ServerConfig;
use server::audit::AuditRecord;
use server::config::BackendChoice;
use server::scene::SceneUpdate;
use simulator::phantom::{PhantomKind, PhantomSpec};

mod common;
use common::env;

/// One measured configuration.
struct Case {
    name: &'static str,
    phantom: PhantomKind,
    /// Volumes per second.
    rate: f64,
    update: SceneUpdate,
}

fn cases() -> Vec<Case> {
    let sharp_grazing = SceneUpdate {
        transfer_function: Some("sharp".into()),
        light_dir: Some([0.94, 0.25, 0.23]),
        ..SceneUpdate::default()
    };
    vec![
        Case {
            name: "demo",
            phantom: PhantomKind::Heart,
            rate: 20.0,
            update: SceneUpdate::default(),
        },
        Case {
            name: "heart-sharp-grazing",
            phantom: PhantomKind::Heart,
            rate: 5.0,
            update: sharp_grazing.clone(),
        },
        Case {
            name: "sphere-plane",
            phantom: PhantomKind::SpherePlane,
            rate: 5.0,
            update: SceneUpdate {
                preset: Some("sphere-plane".into()),
                ..SceneUpdate::default()
            },
        },
        Case {
            name: "heart-sharp-grazing-bound",
            phantom: PhantomKind::Heart,
            rate: 5.0,
            update: SceneUpdate {
                max_error_mad_covered: Some(Some(0.03)),
                ..sharp_grazing
            },
        },
    ]
}

fn main() {
    let seconds: f64 = env("AUDIT_SECONDS", 60.0);
    let size: u32 = env("AUDIT_SIZE", 128);
    let viewport: u32 = env("AUDIT_VIEWPORT", 256);
    let backend: BackendChoice = env("AUDIT_BACKEND", BackendChoice::Auto);
    let duty: f64 = env(
        "AUDIT_DUTY",
        server::audit::AuditConfig::default().duty_cycle,
    );
    let only: Vec<String> = std::env::var("AUDIT_SCENES")
        .map(|v| v.split(',').map(str::to_owned).collect())
        .unwrap_or_default();
    println!(
        "audit: {size}³, {viewport}², {seconds} s per scene, duty cycle {duty}, load {}",
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    );
    println!(
        "| scene | settled on | frontier error | 1st audit: measured | after calibration: claimed | measured (mean of later audits) | audits | audit cost | duty used | frames/s | deadlines missed |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    let rt = tokio::runtime::Runtime::new().expect("tokio runtime");
    for case in cases() {
        if !only.is_empty() && !only.iter().any(|n| n == case.name) {
            continue;
        }
        rt.block_on(run(&case, size, viewport, seconds, backend, duty));
    }
}

async fn run(
    case: &Case,
    size: u32,
    viewport: u32,
    seconds: f64,
    backend: BackendChoice,
    duty: f64,
) {
    let mut spec = PhantomSpec::new(case.phantom, [size; 3]);
    spec.stream = "s".into();
    let phases = common::phases(&spec);
    let mut cfg = ServerConfig {
        backend,
        ..ServerConfig::default()
    };
    cfg.default_scene.viewport = [viewport, viewport];
    cfg.audit.duty_cycle = duty;
    let (h, _, serve) = common::serve(cfg).await;
    let t0 = Instant::now();
    let period = Duration::from_secs_f64(1.0 / case.rate);
    let mut seq = 0u64;
    let mut applied = false;
    while t0.elapsed().as_secs_f64() < seconds {
        let mut v = phases[seq as usize % phases.len()].clone();
        v.sequence = seq;
        v.timestamp_us = t0.elapsed().as_micros() as u64;
        h.offer_volume(v, "bench");
        seq += 1;
        if !applied && h.stream("s").is_some() {
            h.set_scene("s", case.update.clone()).expect("scene update");
            applied = true;
        }
        tokio::time::sleep(period).await;
    }
    let s = h.stream("s").expect("stream");
    let a = &s.audit;
    let cur = s
        .render
        .current
        .map_or_else(|| "-".into(), |c| c.to_string());
    let first = a.recent.first();
    let later: Vec<&AuditRecord> = a
        .recent
        .iter()
        .skip(1)
        .filter(|r| Some(r.settings) == s.render.current)
        .collect();
    let mean = |v: &[&AuditRecord]| {
        (!v.is_empty())
            .then(|| v.iter().map(|r| r.measured_error_mad_covered).sum::<f64>() / v.len() as f64)
    };
    let f4 = |v: Option<f64>| v.map_or_else(|| "–".into(), |v| format!("{v:.4}"));
    let totals = h.status().audit;
    println!(
        "| {} | {cur} | {} | {} ({}) | {} | {} ({} audits) | {} | {} | {:.3} | {:.1} | {} of {} |",
        case.name,
        f4(s.render.frontier_error_mad_covered),
        f4(first.map(|r| r.measured_error_mad_covered)),
        first.map_or_else(|| "–".into(), |r| r.settings.to_string()),
        f4(s.render.estimated_error_mad_covered),
        f4(mean(&later)),
        later.len(),
        a.audited,
        if a.recent.is_empty() {
            "–".to_owned()
        } else {
            format!(
                "{:.0} ms",
                a.recent.iter().map(|r| r.cost_s).sum::<f64>() / a.recent.len() as f64 * 1e3
            )
        },
        totals.measured_duty_cycle,
        s.rendered as f64 / seconds,
        s.render.deadline_misses,
        s.rendered,
    );
    for r in &a.recent {
        eprintln!(
            "  {} frame {} {}: measured {:.4} claimed {:.4} (frontier {:.4}) bound {:?} {} pieces {:.0} ms {}",
            case.name,
            r.frame,
            r.settings,
            r.measured_error_mad_covered,
            r.estimated_error_mad_covered,
            r.frontier_error_mad_covered,
            r.bound,
            r.pieces,
            r.cost_s * 1e3,
            if r.exceeded { "EXCEEDED" } else { "" }
        );
    }
    h.shutdown();
    let _ = serve.await;
}
