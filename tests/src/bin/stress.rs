//! The deadline stress harness: starts a server in-process on 127.0.0.1 (an OS-chosen port),
//! measures the rate it sustains at full accuracy, runs every scenario (or the ones named) and
//! prints a report per scenario; `--report FILE` also writes the results as Markdown.
//!
//! ```text
//! cargo run --release -p tests --bin stress -- [--short] [--scenario NAME]... [--report docs/stress.md] [--list]
//! ```
//!
//! Exit status 1 when a check failed, 2 on a usage error.

use std::fmt::Write as _;
use std::time::Instant;

use anyhow::{Context, bail};
use renderer::BackendKind;
use server::config::BackendChoice;
use tests::stress::{
    Scenario, ScenarioReport, StressConfig, calibrate, memory_bound_reason, run_scenario,
};

const USAGE: &str =
    "usage: stress [--short] [--cpu|--gpu] [--scenario NAME]... [--report FILE] [--list]

  --short          the CI configuration (32³ volumes, 64² frames, ~2.5 s per scenario);
                   default: the long run (64³ volumes, 128² frames, 20 s per scenario)
  --cpu / --gpu    render with the real renderer (CPU path / GPU) instead of the synthetic
                   cost-model renderer
  --scenario NAME  run only this scenario (repeatable; names from --list)
  --report FILE    write the results as Markdown to FILE
  --list           list the scenarios and exit";

struct Args {
    short: bool,
    scenarios: Vec<Scenario>,
    report: Option<String>,
    backend: Option<BackendChoice>,
}

fn parse() -> anyhow::Result<Option<Args>> {
    let mut a = Args {
        short: false,
        scenarios: Vec::new(),
        report: None,
        backend: None,
    };
    let mut it = std::env::args().skip(1);
    while let Some(arg) = it.next() {
        match arg.as_str() {
            "--short" => a.short = true,
            "--cpu" => a.backend = Some(BackendChoice::Renderer(BackendKind::Cpu)),
            "--gpu" => a.backend = Some(BackendChoice::Renderer(BackendKind::Gpu)),
            "--scenario" => {
                let n = it.next().context("--scenario needs a name")?;
                for part in n.split(',') {
                    match Scenario::parse(part.trim()) {
                        Some(s) => a.scenarios.push(s),
                        None => bail!("unknown scenario {part:?} (see --list)"),
                    }
                }
            }
            "--report" => a.report = Some(it.next().context("--report needs a file")?),
            "--list" => {
                for s in Scenario::ALL {
                    println!("{:22} {}", s.name(), s.description());
                }
                return Ok(None);
            }
            "-h" | "--help" => {
                println!("{USAGE}");
                return Ok(None);
            }
            other => bail!("unknown argument {other:?}\n{USAGE}"),
        }
    }
    if a.scenarios.is_empty() {
        a.scenarios = Scenario::ALL.to_vec();
    }
    Ok(Some(a))
}

/// The part of `docs/stress.md` that does not change between runs.
const HOW_TO_READ: &str = "## How to read this

Each scenario starts a fresh server in-process on `127.0.0.1` (OS-chosen port), subscribes a frame
log to its live frames, samples the process's resident memory (`/proc/self/status`, every 20 ms),
runs a clean **control stream** (native, 5 volumes/s) beside the scenario's own streams, drains the
server afterwards, then sends a **probe** stream on a fresh connection that must render. Rates are
multiples of the sustained full-accuracy rate measured first (one stream flooding the server with
the accuracy bound set to the most accurate frontier point).

- *deadline met*: frames of the scenario's streams, rendered after the settling time, whose
  render-thread time fitted the deadline `D = min(inter-arrival period, latency budget)`
  (the server's own `deadline_misses` counter).
- *latency*: arrival of the volume to frame ready, over the frames after settling.
- *rendered / skipped / rejected*: the server's per-stream counters of the scenario's streams
  (rejected includes rejects on connections that never named a stream).
- *recovery*: from the end of a fault (its last byte written, or the disconnect) to the first
  published frame of a later volume of the faulted stream; for pause-resume, the first frame
  after the pause, arrival to frame.
- *checks* (all scenarios): the server stays up (probe renders, clean shutdown); nothing panics
  (a panic hook counts every panic, also ones caught by the render thread); every volume
  accounted for (`received = rendered + skipped stale + rejected` per stream after draining, and
  from the senders' side: clean streams received exactly what was sent, faulted streams never
  more than was sent intact); the control stream is unaffected (0 rejects, all received, ≥ 90 %
  rendered, p99 latency ≤ 500 ms); resident memory grows by less than the bound above. Plus each
  scenario's own (deadlines ≥ 90 % met under adaptable load; every fault counted and recovered
  from; slowloris cut by the message timeout and idle connections by the read timeout; the storm
  bounded with every connection served or refused; NaN/Inf replaced and counted, frames finite;
  subscribers and dashboard WebSocket clients never slow the render loop).";

fn markdown(
    cfg: &StressConfig,
    cal: &tests::stress::Calibration,
    reports: &[ScenarioReport],
    cmd: &str,
    wall_s: f64,
) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# Deadline stress results ({} run)\n", cfg.name);
    let _ = writeln!(s, "Command: `{cmd}`  ");
    let _ = writeln!(
        s,
        "Machine: 2-core Debian VM, no GPU; renderer: {}.  ",
        cfg.renderer_name()
    );
    let _ = writeln!(
        s,
        "Volumes {}³ u8 (beating-heart cine loop from the simulator), frames {}×{}, {:.1} s of load per scenario ({:.1} s settling), control stream {} volumes/s, read/message timeout {} / {} s, connection cap {}.  ",
        cfg.dims[0],
        cfg.viewport[0],
        cfg.viewport[1],
        cfg.load.as_secs_f64(),
        cfg.settle.as_secs_f64(),
        cfg.control_rate_hz,
        cfg.read_timeout_s,
        cfg.message_timeout_s,
        cfg.max_connections
    );
    let _ = writeln!(
        s,
        "Sustained rate at full accuracy (most accurate frontier point, error {:.4}): **{:.1} volumes/s** (median frame {:.1} ms, {} frames).  ",
        cal.full_accuracy_error,
        cal.sustained_hz,
        cal.frame_time_s * 1e3,
        cal.frames
    );
    let _ = writeln!(s, "Memory bound: {}.  ", memory_bound_reason(cfg));
    let passed = reports.iter().filter(|r| r.passed()).count();
    let _ = writeln!(
        s,
        "Result: {passed} of {} scenarios passed every check; {:.0} s in all.\n",
        reports.len(),
        wall_s
    );
    let _ = writeln!(s, "{}", ScenarioReport::markdown_header());
    for r in reports {
        let _ = writeln!(s, "{}", r.markdown_row());
    }
    let _ = writeln!(s, "\n{HOW_TO_READ}");
    let _ = writeln!(s, "\n## Scenarios\n");
    for sc in Scenario::ALL {
        let _ = writeln!(s, "- `{}`: {}", sc.name(), sc.description());
    }
    let _ = writeln!(s, "\n## Per scenario\n");
    for r in reports {
        let _ = writeln!(s, "```text\n{}```\n", r.text());
    }
    s
}

fn main() -> anyhow::Result<()> {
    let args = match parse() {
        Ok(Some(a)) => a,
        Ok(None) => return Ok(()),
        Err(e) => {
            eprintln!("{e:#}");
            std::process::exit(2);
        }
    };
    let mut cfg = if args.short {
        StressConfig::short()
    } else {
        StressConfig::long()
    };
    cfg.backend = args.backend;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let t0 = Instant::now();
    let (cal, reports) = rt.block_on(async {
        let cal = calibrate(&cfg).await?;
        println!(
            "sustained at full accuracy: {:.1} volumes/s (median frame {:.1} ms)",
            cal.sustained_hz,
            cal.frame_time_s * 1e3
        );
        let mut reports = Vec::new();
        for s in &args.scenarios {
            let r = run_scenario(*s, &cfg, &cal).await?;
            print!("{}", r.text());
            reports.push(r);
        }
        anyhow::Ok((cal, reports))
    })?;
    let wall = t0.elapsed().as_secs_f64();
    println!("\n{}", ScenarioReport::markdown_header());
    for r in &reports {
        println!("{}", r.markdown_row());
    }
    if let Some(path) = &args.report {
        let cmd = format!(
            "cargo run --release -p tests --bin stress -- {}",
            std::env::args().skip(1).collect::<Vec<_>>().join(" ")
        );
        std::fs::write(path, markdown(&cfg, &cal, &reports, &cmd, wall))
            .with_context(|| format!("writing {path}"))?;
        println!("report written to {path}");
    }
    // The runtime may hold connection tasks of a failed scenario: do not wait on them.
    rt.shutdown_timeout(std::time::Duration::from_secs(2));
    if reports.iter().any(|r| !r.passed()) {
        std::process::exit(1);
    }
    Ok(())
}
