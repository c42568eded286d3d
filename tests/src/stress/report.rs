//! The per-scenario report: the load, the figures (deadline-met ratio after settling, latency
//! percentiles, skipped and rejected counts, peak memory, recovery time) and the checks with
//! their verdicts; printed as text and as a Markdown table for `docs/stress.md`.

use std::collections::BTreeMap;
use std::fmt::Write as _;

/// What a check found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    Passed,
    Failed,
    /// A timing check with too little left to judge once the host's stalls were set aside
    /// (see [`super::host`]): neither passed nor failed; the short tests run the scenario again.
    Inconclusive,
}

impl Verdict {
    pub fn of(passed: bool) -> Verdict {
        if passed {
            Verdict::Passed
        } else {
            Verdict::Failed
        }
    }

    /// The tag a report prints before the check.
    pub fn tag(self) -> &'static str {
        match self {
            Verdict::Passed => "ok",
            Verdict::Failed => "FAILED",
            Verdict::Inconclusive => "inconclusive",
        }
    }
}

/// One assertion on a scenario's figures.
#[derive(Debug, Clone, PartialEq)]
pub struct Check {
    pub name: &'static str,
    pub verdict: Verdict,
    /// The figures the verdict was taken on, in words.
    pub detail: String,
}

impl Check {
    pub fn passed(&self) -> bool {
        self.verdict == Verdict::Passed
    }
}

/// Everything measured in one scenario.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ScenarioReport {
    pub scenario: &'static str,
    pub description: String,
    /// Streams driven by the scenario (the control and probe streams not included).
    pub streams: usize,
    pub dims: [u32; 3],
    /// Volumes per second offered by the scenario's streams (sent frames / load time).
    pub offered_hz: f64,
    /// Volumes per second rendered for them (rendered / load time).
    pub rendered_hz: f64,
    /// Rate in units of the measured sustained full-accuracy rate.
    pub load_factor: f64,
    pub sent: u64,
    pub received: u64,
    pub rendered: u64,
    pub skipped_stale: u64,
    pub rejected: u64,
    pub rejected_by_reason: BTreeMap<String, u64>,
    /// Rejects on connections that never named a stream.
    pub unattributed_rejects: u64,
    /// Deadline-met ratio of the scenario's streams after the settling time; `None` when no
    /// frame was rendered after it.
    pub deadline_met: Option<f64>,
    pub latency_p50_s: f64,
    pub latency_p99_s: f64,
    /// Mean frontier error (MAD) of the frames after settling: the accuracy the controller chose.
    pub mean_error_mad_covered: f64,
    /// Resident memory at the start and the peak during the scenario (bytes).
    pub rss_start: u64,
    pub rss_peak: u64,
    /// The process's peak resident set size so far (`VmHWM`) at the end of the scenario.
    pub rss_hwm: u64,
    /// Panics counted during the scenario (the render thread's caught ones included).
    pub panics: u64,
    /// Clean control stream: sent, received, rendered, rejected, latency p99.
    pub control: Option<[u64; 4]>,
    pub control_latency_p99_s: f64,
    /// Recovery: end of a fault to the next good rendered frame of the faulted stream.
    pub faults: u64,
    pub recovery_max_s: Option<f64>,
    pub recovery_mean_s: Option<f64>,
    /// Scenario-specific figures, in words.
    pub notes: Vec<String>,
    pub checks: Vec<Check>,
    pub wall_s: f64,
}

impl ScenarioReport {
    /// Every check passed.
    pub fn passed(&self) -> bool {
        self.checks.iter().all(Check::passed)
    }

    /// Some check failed (an inconclusive one is not a failure).
    pub fn failed(&self) -> bool {
        self.checks.iter().any(|c| c.verdict == Verdict::Failed)
    }

    pub fn check(&mut self, name: &'static str, passed: bool, detail: impl Into<String>) {
        self.judge(name, Verdict::of(passed), detail);
    }

    pub fn judge(&mut self, name: &'static str, verdict: Verdict, detail: impl Into<String>) {
        self.checks.push(Check {
            name,
            verdict,
            detail: detail.into(),
        });
    }

    /// The checks that did not pass (failed or inconclusive).
    pub fn failures(&self) -> Vec<&Check> {
        self.checks.iter().filter(|c| !c.passed()).collect()
    }

    /// Human-readable block for the terminal.
    pub fn text(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "== {} — {} [{}]",
            self.scenario,
            self.description,
            if self.passed() {
                "PASS"
            } else if self.failed() {
                "FAIL"
            } else {
                "INCONCLUSIVE"
            }
        );
        let _ = writeln!(
            s,
            "   load: {} stream(s) of {}³ u8, {:.1} volumes/s offered ({:.2}× sustained), {:.1} rendered/s",
            self.streams, self.dims[0], self.offered_hz, self.load_factor, self.rendered_hz
        );
        let _ = writeln!(
            s,
            "   volumes: sent {} received {} rendered {} skipped-stale {} rejected {} {:?} unattributed {}",
            self.sent,
            self.received,
            self.rendered,
            self.skipped_stale,
            self.rejected,
            self.rejected_by_reason,
            self.unattributed_rejects
        );
        let _ = writeln!(
            s,
            "   deadline met after settling: {}  latency p50 {:.1} ms p99 {:.1} ms  mean error {:.4}",
            fmt_ratio(self.deadline_met),
            self.latency_p50_s * 1e3,
            self.latency_p99_s * 1e3,
            self.mean_error_mad_covered
        );
        let _ = writeln!(
            s,
            "   memory: RSS {:.1} MiB at start, peak {:.1} MiB (+{:.1} MiB), process VmHWM {:.1} MiB  panics {}",
            mib(self.rss_start),
            mib(self.rss_peak),
            mib(self.rss_peak.saturating_sub(self.rss_start)),
            mib(self.rss_hwm),
            self.panics
        );
        if self.faults > 0 || self.recovery_max_s.is_some() {
            let _ = writeln!(
                s,
                "   recovery after {} fault(s): mean {} max {}",
                self.faults,
                fmt_ms(self.recovery_mean_s),
                fmt_ms(self.recovery_max_s)
            );
        }
        if let Some([sent, rec, ren, rej]) = self.control {
            let _ = writeln!(
                s,
                "   control stream: sent {sent} received {rec} rendered {ren} rejected {rej} latency p99 {:.1} ms",
                self.control_latency_p99_s * 1e3
            );
        }
        for n in &self.notes {
            let _ = writeln!(s, "   {n}");
        }
        for c in &self.checks {
            let _ = writeln!(s, "   [{}] {}: {}", c.verdict.tag(), c.name, c.detail);
        }
        let _ = writeln!(s, "   ({:.1} s)", self.wall_s);
        s
    }

    /// The header of [`ScenarioReport::markdown_row`].
    pub fn markdown_header() -> &'static str {
        "| scenario | load (vol/s, × sustained) | streams | deadline met | p50 / p99 latency (ms) | rendered / skipped / rejected | peak RSS (MiB, +growth) | recovery max (ms) | control (sent/rendered/rejected) | checks |\n\
         |---|---|---|---|---|---|---|---|---|---|"
    }

    pub fn markdown_row(&self) -> String {
        let control = self.control.map_or("—".to_owned(), |[s, _, ren, rej]| {
            format!("{s}/{ren}/{rej}")
        });
        format!(
            "| {} | {:.1} ({:.2}×) | {} | {} | {:.1} / {:.1} | {} / {} / {} | {:.0} (+{:.1}) | {} | {} | {} |",
            self.scenario,
            self.offered_hz,
            self.load_factor,
            self.streams,
            fmt_ratio(self.deadline_met),
            self.latency_p50_s * 1e3,
            self.latency_p99_s * 1e3,
            self.rendered,
            self.skipped_stale,
            self.rejected + self.unattributed_rejects,
            mib(self.rss_peak),
            mib(self.rss_peak.saturating_sub(self.rss_start)),
            fmt_ms(self.recovery_max_s),
            control,
            if self.passed() {
                format!("{} ok", self.checks.len())
            } else {
                let f: Vec<String> = self
                    .failures()
                    .iter()
                    .map(|c| format!("{} ({})", c.name, c.verdict.tag()))
                    .collect();
                format!("not passed: {}", f.join(", "))
            }
        )
    }
}

fn mib(b: u64) -> f64 {
    b as f64 / f64::from(1u32 << 20)
}

fn fmt_ratio(r: Option<f64>) -> String {
    r.map_or("—".to_owned(), |r| format!("{:.1} %", r * 100.0))
}

fn fmt_ms(s: Option<f64>) -> String {
    s.map_or("—".to_owned(), |s| format!("{:.0}", s * 1e3))
}
