//! The deadline stress harness: starts a server in-process on 127.0.0.1 (an OS-chosen port),
//! measures the rate it sustains at full accuracy, runs every scenario (or the ones named) and
//! prints a report per scenario, then runs the memory-budget stress (`memory-budget`); `--report
//! FILE` also writes the results as Markdown (with only `--scenario memory-budget`, it replaces
//! just the memory-budget section of FILE).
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
use tests::stress::memory::{MemoryStressConfig, MemoryStressReport};
use tests::stress::{
    Scenario, ScenarioReport, StressConfig, calibrate, memory_bound_reason, run_scenario,
};

/// The name `--scenario` takes for the memory-budget stress.
const MEMORY_SCENARIO: &str = "memory-budget";
/// Its section in the Markdown report.
const MEMORY_HEADING: &str = "## Memory budget";

const USAGE: &str =
    "usage: stress [--short] [--cpu|--gpu] [--scenario NAME]... [--report FILE] [--list]

  --short          the CI configuration (32³ volumes, 64² frames, ~2.5 s per scenario);
                   default: the long run (64³ volumes, 128² frames, 20 s per scenario)
  --cpu / --gpu    render with the real renderer (CPU path / GPU) instead of the synthetic
                   cost-model renderer
  --scenario NAME  run only this scenario (repeatable; names from --list, and memory-budget)
  --report FILE    write the results as Markdown to FILE
  --list           list the scenarios and exit";

struct Args {
    short: bool,
    scenarios: Vec<Scenario>,
    /// Run the memory-budget stress.
    memory: bool,
    report: Option<String>,
    backend: Option<BackendChoice>,
}

fn parse() -> anyhow::Result<Option<Args>> {
    let mut a = Args {
        short: false,
        scenarios: Vec::new(),
        memory: false,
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
                        None if part.trim() == MEMORY_SCENARIO => a.memory = true,
                        None => bail!("unknown scenario {part:?} (see --list)"),
                    }
                }
            }
            "--report" => a.report = Some(it.next().context("--report needs a file")?),
            "--list" => {
                for s in Scenario::ALL {
                    println!("{:22} {}", s.name(), s.description());
                }
                println!(
                    "{MEMORY_SCENARIO:22} many large senders at once against the memory budget"
                );
                return Ok(None);
            }
            "-h" | "--help" => {
                println!("{USAGE}");
                return Ok(None);
            }
            other => bail!("unknown argument {other:?}\n{USAGE}"),
        }
    }
    if a.scenarios.is_empty() && !a.memory {
        a.scenarios = Scenario::ALL.to_vec();
        a.memory = true;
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
  more than was sent intact); the control stream is intact (0 rejects, all received) and
  unaffected (≥ 90 % rendered, p99 latency ≤ 500 ms); resident memory grows by less than the
  bound above. Plus each scenario's own (deadlines ≥ 90 % met under adaptable load; every fault
  counted and recovered from; slowloris cut by the message timeout and idle connections by the
  read timeout; the storm bounded with every connection served or refused; NaN/Inf replaced and
  counted, frames finite; subscribers and dashboard WebSocket clients never slow the render
  loop).
- *host stalls*: a thread of the harness (under `SCHED_FIFO` where it may, so that the process's
  own threads cannot delay it) sleeps 2 ms at a time and records every wake-up 5 ms or more late
  and every jump of a CPU's steal time in `/proc/stat`: the time the virtual machine's host did
  not give the machine. The timing checks take it out: a latency (the control stream's, the
  bursts') counts less the stalls during it; a frame over its deadline is set aside, not judged,
  when the stalls during it took its overrun or one fell in the inter-arrival period before it
  (which shortens its deadline); a skipped control volume is set aside when a stall fell before
  the next one came. Each check says how many it set aside. With fewer than 15 frames (8 control
  volumes) left to judge a check is *inconclusive*, neither passed nor failed: the CI tests run
  that scenario again, and after 3 inconclusive attempts pass with its timing reported as not
  judged (every other check still holds in every attempt).";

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

/// The memory-budget section of `docs/stress.md`.
fn memory_markdown(cfg: &MemoryStressConfig, r: &MemoryStressReport, cmd: &str) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "{MEMORY_HEADING}\n");
    let _ = writeln!(s, "Command: `{cmd}`  ");
    let _ = writeln!(
        s,
        "{} senders, each its own stream, push {}×{}×{} u8 OpenIGTLink images (each within \
         `--max-body-bytes`) as fast as loopback carries them for {:.0} s (2-core Debian VM, no \
         GPU, load average {} from other work), against a memory budget \
         of {} MiB (`--memory-budget`, wait {} s); a clean native control stream of {}³ volumes at \
         {} volumes/s runs beside them. Synthetic renderer (5 ms per frame). What they ask for at \
         once is each message's buffer and voxels and two held volumes per stream: {} MiB. \
         Resident memory: the process's peak (`VmHWM`, reset before the load) over its value \
         before the load; the bound is the budget plus {} MiB of stated overhead (64 KiB base \
         buffer per connection, the renderer's and encoder's working memory, thread stacks, the \
         allocator keeping freed blocks for reuse).\n",
        cfg.senders,
        cfg.dims[0],
        cfg.dims[1],
        cfg.dims[2],
        cfg.load.as_secs_f64(),
        r.loadavg,
        cfg.budget >> 20,
        cfg.wait_s,
        cfg.control_dims[0],
        cfg.control_rate_hz,
        cfg.demand() >> 20,
        cfg.overhead >> 20,
    );
    let _ = writeln!(s, "{}", MemoryStressReport::markdown_header());
    let _ = writeln!(s, "{}\n", r.markdown_row());
    let _ = writeln!(s, "```text\n{}```", r.text());
    s
}

/// `text` with its `heading` section (up to the next `## ` heading) replaced by `section`, or
/// with `section` appended when it has none.
fn replace_section(text: &str, heading: &str, section: &str) -> String {
    let Some(start) = text.find(&format!("\n{heading}\n")).map(|i| i + 1) else {
        return format!("{}\n\n{section}", text.trim_end());
    };
    let rest = &text[start + heading.len()..];
    let end = rest
        .find("\n## ")
        .map_or(text.len(), |i| start + heading.len() + i + 1);
    format!("{}{section}\n{}", &text[..start], &text[end..])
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
    let mem_cfg = if args.short {
        MemoryStressConfig::short()
    } else {
        MemoryStressConfig::long()
    };
    let t0 = Instant::now();
    let (cal, reports, memory) = rt.block_on(async {
        let mut cal = None;
        let mut reports = Vec::new();
        if !args.scenarios.is_empty() {
            let c = calibrate(&cfg).await?;
            println!(
                "sustained at full accuracy: {:.1} volumes/s (median frame {:.1} ms)",
                c.sustained_hz,
                c.frame_time_s * 1e3
            );
            for s in &args.scenarios {
                let r = run_scenario(*s, &cfg, &c).await?;
                print!("{}", r.text());
                reports.push(r);
            }
            cal = Some(c);
        }
        let memory = if args.memory {
            let r = tests::stress::memory::run(&mem_cfg).await?;
            print!("{}", r.text());
            Some(r)
        } else {
            None
        };
        anyhow::Ok((cal, reports, memory))
    })?;
    let wall = t0.elapsed().as_secs_f64();
    if !reports.is_empty() {
        println!("\n{}", ScenarioReport::markdown_header());
        for r in &reports {
            println!("{}", r.markdown_row());
        }
    }
    if let Some(path) = &args.report {
        // The command as run: the profile it was built with, and its arguments.
        let release = if cfg!(debug_assertions) {
            ""
        } else {
            "--release "
        };
        let cmd = format!(
            "cargo run {release}-p tests --bin stress -- {}",
            std::env::args().skip(1).collect::<Vec<_>>().join(" ")
        );
        let mem_section = memory.as_ref().map(|r| memory_markdown(&mem_cfg, r, &cmd));
        let text = match &cal {
            Some(cal) => {
                let main = markdown(&cfg, cal, &reports, &cmd, wall);
                match &mem_section {
                    Some(m) => format!("{}\n\n{m}", main.trim_end()),
                    None => main,
                }
            }
            // Only the memory-budget stress: replace its section, keep the rest of the file.
            None => {
                let old = std::fs::read_to_string(path).unwrap_or_default();
                replace_section(&old, MEMORY_HEADING, mem_section.as_deref().unwrap_or(""))
            }
        };
        std::fs::write(path, text).with_context(|| format!("writing {path}"))?;
        println!("report written to {path}");
    }
    // The runtime may hold connection tasks of a failed scenario: do not wait on them.
    rt.shutdown_timeout(std::time::Duration::from_secs(2));
    if reports.iter().any(|r| !r.passed()) || memory.as_ref().is_some_and(|r| !r.passed()) {
        std::process::exit(1);
    }
    Ok(())
}

#[cfg(test)]
mod report_tests {
    use super::*;

    #[test]
    fn only_the_memory_section_is_replaced() {
        let old = "# Title\n\n## A\na\n\n## Memory budget\nold\n\n## B\nb\n";
        let new = replace_section(old, MEMORY_HEADING, "## Memory budget\n\nnew\n");
        assert_eq!(
            new,
            "# Title\n\n## A\na\n\n## Memory budget\n\nnew\n\n## B\nb\n"
        );
        let last = "# T\n\n## Memory budget\nold\n";
        assert_eq!(
            replace_section(last, MEMORY_HEADING, "## Memory budget\n\nnew\n"),
            "# T\n\n## Memory budget\n\nnew\n\n"
        );
        assert_eq!(
            replace_section("# T\n", MEMORY_HEADING, "## Memory budget\n"),
            "# T\n\n## Memory budget\n"
        );
    }
}
