//! When each volume is sent: a schedule of segments (steady rate, ramp, burst, pause, frames at
//! given times), a pure
//! [`Pacer`] that turns it into send offsets from the start, and deterministic jitter.
//!
//! The pacer is pure arithmetic on offsets, so it is exact and testable without a clock; the
//! client sleeps until `start + offset` on tokio's clock, which tests pause and advance.

use crate::noise::{hash3, unit_f64};
use std::time::Duration;

/// Largest rate accepted anywhere in a schedule (volumes/s).
pub const MAX_RATE_HZ: f64 = 10_000.0;

/// One part of a schedule.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum Segment {
    /// `rate_hz` volumes per second for `duration_s` seconds (forever when absent).
    Steady {
        rate_hz: f64,
        #[serde(default)]
        duration_s: Option<f64>,
    },
    /// Rate changing linearly from `from_hz` to `to_hz` over `duration_s`.
    Ramp {
        from_hz: f64,
        to_hz: f64,
        duration_s: f64,
    },
    /// `count` volumes back to back at `rate_hz`.
    Burst { count: u32, rate_hz: f64 },
    /// Nothing sent for `duration_s`.
    Pause { duration_s: f64 },
    /// Frames at given offsets from the segment start (seconds, never decreasing, each below
    /// `duration_s`): a recording's own frame times.
    Frames {
        offsets_s: Vec<f64>,
        duration_s: f64,
    },
}

/// Why a schedule is unusable.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScheduleError {
    #[error("schedule has no segments")]
    Empty,
    #[error("segment {index}: {why}")]
    Segment { index: usize, why: String },
    #[error("schedule file: {0}")]
    Parse(String),
    #[error(
        "a repeating schedule must send at least one volume per cycle and last a positive time"
    )]
    EmptyCycle,
}

/// Segments in order; with `repeat` the list starts again after the last segment.
#[derive(Debug, Clone, PartialEq, serde::Deserialize, serde::Serialize)]
pub struct Schedule {
    #[serde(rename = "segment")]
    pub segments: Vec<Segment>,
    #[serde(default)]
    pub repeat: bool,
}

impl Schedule {
    /// A constant rate forever.
    pub fn steady(rate_hz: f64) -> Schedule {
        Schedule {
            segments: vec![Segment::Steady {
                rate_hz,
                duration_s: None,
            }],
            repeat: false,
        }
    }

    /// Parses a TOML schedule file:
    ///
    /// ```toml
    /// repeat = true
    /// [[segment]]
    /// kind = "steady"
    /// rate_hz = 25
    /// duration_s = 2
    /// [[segment]]
    /// kind = "burst"
    /// count = 10
    /// rate_hz = 200
    /// [[segment]]
    /// kind = "pause"
    /// duration_s = 0.5
    /// [[segment]]
    /// kind = "ramp"
    /// from_hz = 10
    /// to_hz = 40
    /// duration_s = 3
    /// [[segment]]
    /// kind = "frames"
    /// offsets_s = [0, 0.03, 0.08]
    /// duration_s = 0.12
    /// ```
    pub fn from_toml(text: &str) -> Result<Schedule, ScheduleError> {
        let s: Schedule = toml::from_str(text).map_err(|e| ScheduleError::Parse(e.to_string()))?;
        s.validate()?;
        Ok(s)
    }

    /// Checks every rate and duration: finite, positive, rates ≤ [`MAX_RATE_HZ`]; only the
    /// last segment of a non-repeating schedule may be an endless steady rate.
    pub fn validate(&self) -> Result<(), ScheduleError> {
        if self.segments.is_empty() {
            return Err(ScheduleError::Empty);
        }
        let rate_ok = |r: f64| r.is_finite() && r > 0.0 && r <= MAX_RATE_HZ;
        let dur_ok = |d: f64| d.is_finite() && d > 0.0;
        let last = self.segments.len() - 1;
        for (index, seg) in self.segments.iter().enumerate() {
            let bad = |why: &str| {
                Err(ScheduleError::Segment {
                    index,
                    why: why.to_string(),
                })
            };
            match *seg {
                Segment::Steady {
                    rate_hz,
                    duration_s,
                } => {
                    if !rate_ok(rate_hz) {
                        return bad("rate must be in (0, 10000] volumes/s");
                    }
                    match duration_s {
                        Some(d) if !dur_ok(d) => return bad("duration must be positive"),
                        None if index != last || self.repeat => {
                            return bad(
                                "only the last segment of a non-repeating schedule may last forever",
                            );
                        }
                        _ => {}
                    }
                }
                Segment::Ramp {
                    from_hz,
                    to_hz,
                    duration_s,
                } => {
                    if !(rate_ok(from_hz) && rate_ok(to_hz)) {
                        return bad("ramp rates must be in (0, 10000] volumes/s");
                    }
                    if !dur_ok(duration_s) {
                        return bad("duration must be positive");
                    }
                }
                Segment::Burst { count, rate_hz } => {
                    if count == 0 || !rate_ok(rate_hz) {
                        return bad("a burst needs a count ≥ 1 and a rate in (0, 10000]");
                    }
                }
                Segment::Pause { duration_s } => {
                    if !dur_ok(duration_s) {
                        return bad("duration must be positive");
                    }
                }
                Segment::Frames {
                    ref offsets_s,
                    duration_s,
                } => {
                    if !dur_ok(duration_s) {
                        return bad("duration must be positive");
                    }
                    if offsets_s.is_empty() {
                        return bad("frames need at least one offset");
                    }
                    let ordered = offsets_s.windows(2).all(|w| w[1] >= w[0]);
                    let inside = offsets_s
                        .iter()
                        .all(|&t| t.is_finite() && t >= 0.0 && t < duration_s);
                    if !(ordered && inside) {
                        return bad("frame offsets must never decrease and lie in [0, duration)");
                    }
                }
            }
        }
        if self.repeat {
            let sends = self
                .segments
                .iter()
                .any(|s| !matches!(s, Segment::Pause { .. }));
            if !sends {
                return Err(ScheduleError::EmptyCycle);
            }
        }
        Ok(())
    }

    /// Largest instantaneous rate of the schedule (what the generator must keep up with).
    pub fn peak_rate_hz(&self) -> f64 {
        self.segments
            .iter()
            .map(|s| match *s {
                Segment::Steady { rate_hz, .. } | Segment::Burst { rate_hz, .. } => rate_hz,
                Segment::Ramp { from_hz, to_hz, .. } => from_hz.max(to_hz),
                Segment::Pause { .. } => 0.0,
                Segment::Frames {
                    ref offsets_s,
                    duration_s,
                } => {
                    // The shortest positive gap (back-to-back frames count at the cap).
                    let gap = offsets_s
                        .windows(2)
                        .map(|w| w[1] - w[0])
                        .chain(std::iter::once(
                            duration_s - offsets_s.last().copied().unwrap_or(0.0),
                        ))
                        .fold(f64::INFINITY, f64::min);
                    if gap > 0.0 {
                        (1.0 / gap).min(MAX_RATE_HZ)
                    } else {
                        MAX_RATE_HZ
                    }
                }
            })
            .fold(0.0, f64::max)
    }
}

/// Frame offset (seconds) from segment start of frame `k` of a segment, or `None` when the
/// segment has ended; and the segment's length.
fn segment_frame(seg: &Segment, k: u64) -> Option<f64> {
    let kf = k as f64;
    match *seg {
        Segment::Steady {
            rate_hz,
            duration_s,
        } => {
            let t = kf / rate_hz;
            match duration_s {
                Some(d) if t >= d - 1e-12 => None,
                _ => Some(t),
            }
        }
        Segment::Ramp {
            from_hz,
            to_hz,
            duration_s,
        } => {
            // Frames where the integral of the rate, from·t + (to − from)·t²/(2D), reaches k.
            let a = (to_hz - from_hz) / duration_s;
            let t = if a.abs() < 1e-12 {
                kf / from_hz
            } else {
                (-from_hz + (from_hz * from_hz + 2.0 * a * kf).max(0.0).sqrt()) / a
            };
            (t < duration_s - 1e-12).then_some(t)
        }
        Segment::Burst { count, rate_hz } => (k < u64::from(count)).then(|| kf / rate_hz),
        Segment::Pause { .. } => None,
        Segment::Frames { ref offsets_s, .. } => usize::try_from(k)
            .ok()
            .and_then(|i| offsets_s.get(i).copied()),
    }
}

fn segment_length(seg: &Segment) -> f64 {
    match *seg {
        Segment::Steady { duration_s, .. } => duration_s.unwrap_or(f64::INFINITY),
        Segment::Ramp { duration_s, .. }
        | Segment::Pause { duration_s }
        | Segment::Frames { duration_s, .. } => duration_s,
        Segment::Burst { count, rate_hz } => f64::from(count) / rate_hz,
    }
}

/// Key for jitter hashing.
const JITTER_KEY: u64 = 0x4A17_7E55;

/// Turns a [`Schedule`] into nominal offsets (the acquisition times) and send offsets (nominal
/// plus jitter) for frame 0, 1, 2, …
#[derive(Debug, Clone)]
pub struct Pacer {
    schedule: Schedule,
    jitter_s: f64,
    seed: u64,
    segment: usize,
    segment_start: f64,
    k: u64,
    frame: u64,
    last_send: f64,
}

/// One scheduled frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tick {
    pub frame: u64,
    /// Acquisition time from the start (what the volume's time and timestamp are).
    pub nominal: Duration,
    /// When to send it, from the start: nominal ± jitter, never before the previous send.
    pub send: Duration,
}

impl Pacer {
    /// `jitter` is the largest deviation of a send time from its nominal time (uniform in
    /// `±jitter`, hashed from `seed` and the frame number).
    pub fn new(schedule: Schedule, jitter: Duration, seed: u64) -> Pacer {
        Pacer {
            schedule,
            jitter_s: jitter.as_secs_f64(),
            seed,
            segment: 0,
            segment_start: 0.0,
            k: 0,
            frame: 0,
            last_send: 0.0,
        }
    }

    fn next_nominal(&mut self) -> Option<f64> {
        let n = self.schedule.segments.len();
        // Bounded: a validated repeating cycle sends something every pass.
        for _ in 0..2 * n + 2 {
            if self.segment >= n {
                if !self.schedule.repeat {
                    return None;
                }
                self.segment = 0;
            }
            let seg = &self.schedule.segments[self.segment];
            if let Some(t) = segment_frame(seg, self.k) {
                self.k += 1;
                return Some(self.segment_start + t);
            }
            self.segment_start += segment_length(seg);
            self.segment += 1;
            self.k = 0;
        }
        None
    }
}

impl Iterator for Pacer {
    type Item = Tick;

    fn next(&mut self) -> Option<Tick> {
        let nominal = self.next_nominal()?;
        if !nominal.is_finite() {
            return None;
        }
        let jitter = if self.jitter_s > 0.0 {
            (2.0 * unit_f64(hash3(self.seed, self.frame, JITTER_KEY)) - 1.0) * self.jitter_s
        } else {
            0.0
        };
        let send = (nominal + jitter).max(self.last_send).max(0.0);
        self.last_send = send;
        let tick = Tick {
            frame: self.frame,
            nominal: Duration::from_secs_f64(nominal),
            send: Duration::from_secs_f64(send),
        };
        self.frame += 1;
        Some(tick)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn offsets(s: Schedule, n: usize) -> Vec<f64> {
        Pacer::new(s, Duration::ZERO, 0)
            .take(n)
            .map(|t| t.nominal.as_secs_f64())
            .collect()
    }

    #[test]
    fn steady_burst_pause_repeat() {
        let s = Schedule {
            segments: vec![
                Segment::Steady {
                    rate_hz: 10.0,
                    duration_s: Some(0.3),
                },
                Segment::Burst {
                    count: 2,
                    rate_hz: 100.0,
                },
                Segment::Pause { duration_s: 1.0 },
            ],
            repeat: true,
        };
        s.validate().unwrap();
        let o = offsets(s, 7);
        let want = [0.0, 0.1, 0.2, 0.3, 0.31, 1.32, 1.42];
        for (a, b) in o.iter().zip(want) {
            assert!((a - b).abs() < 1e-9, "{o:?}");
        }
    }

    #[test]
    fn ramp_integrates_the_rate() {
        let s = Schedule {
            segments: vec![
                Segment::Ramp {
                    from_hz: 10.0,
                    to_hz: 30.0,
                    duration_s: 2.0,
                },
                Segment::Steady {
                    rate_hz: 30.0,
                    duration_s: None,
                },
            ],
            repeat: false,
        };
        // ∫ rate over the ramp = (10 + 30) / 2 · 2 = 40 frames.
        let o = offsets(s, 45);
        let in_ramp = o.iter().filter(|&&t| t < 2.0).count();
        assert_eq!(in_ramp, 40);
        // Intervals shrink from 1/10 to about 1/30.
        assert!((o[1] - o[0] - (120f64.sqrt() - 10.0) / 10.0).abs() < 1e-8);
        assert!((o[44] - o[43] - 1.0 / 30.0).abs() < 1e-8);
    }

    #[test]
    fn jitter_stays_within_bounds_and_keeps_order() {
        let p = Pacer::new(Schedule::steady(100.0), Duration::from_millis(3), 9);
        let ticks: Vec<Tick> = p.take(1000).collect();
        let mut prev = Duration::ZERO;
        let mut max_dev = 0.0f64;
        for t in &ticks {
            assert!(t.send >= prev);
            prev = t.send;
            let dev = t.send.as_secs_f64() - t.nominal.as_secs_f64();
            max_dev = max_dev.max(dev.abs());
        }
        assert!(max_dev <= 0.003 + 1e-9 && max_dev > 0.002, "{max_dev}");
        // Jitter does not change the long-run rate.
        let rate = 999.0 / (ticks[999].send - ticks[0].send).as_secs_f64();
        assert!((rate / 100.0 - 1.0).abs() < 0.001, "{rate}");
    }

    #[test]
    fn invalid_schedules_are_refused() {
        assert_eq!(
            Schedule {
                segments: vec![],
                repeat: false
            }
            .validate(),
            Err(ScheduleError::Empty)
        );
        assert!(Schedule::steady(0.0).validate().is_err());
        assert!(Schedule::steady(f64::NAN).validate().is_err());
        let endless_repeat = Schedule {
            repeat: true,
            ..Schedule::steady(5.0)
        };
        assert!(endless_repeat.validate().is_err());
        let only_pause = Schedule {
            segments: vec![Segment::Pause { duration_s: 1.0 }],
            repeat: true,
        };
        assert_eq!(only_pause.validate(), Err(ScheduleError::EmptyCycle));
    }

    #[test]
    fn toml_file_round_trip() {
        let s = Schedule::from_toml(
            "repeat = true\n[[segment]]\nkind = \"steady\"\nrate_hz = 25\nduration_s = 2\n[[segment]]\nkind = \"pause\"\nduration_s = 0.5\n",
        )
        .unwrap();
        assert!(s.repeat);
        assert_eq!(s.segments[1], Segment::Pause { duration_s: 0.5 });
        assert!(Schedule::from_toml("[[segment]]\nkind = \"warp\"\n").is_err());
    }
}
