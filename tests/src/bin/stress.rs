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
            "--cpu" => a.backend = Some(BackendChoice::Cpu),
            "--gpu" => a.backend = Some(BackendChoice::Gpu),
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
