//! The test machine's own stalls, watched beside a scenario.
//!
//! The host of a virtual machine takes its CPUs away now and then: tens of milliseconds at a
//! time, in clusters, on the 2-core CI machines even when they are idle, and much longer in a
//! slow spell. A frame rendered across such a stall misses its deadline whatever the server
//! does, so the timing checks judge only the frames and volumes no stall touched (and say how
//! many that were).
//!
//! [`HostWatch`] runs a thread that sleeps [`WATCH_PERIOD`] at a time and records two things:
//! every wake-up later than the threshold, and every period in which a CPU's steal time
//! (`/proc/stat`, the time the hypervisor ran something else on it) advanced by at least
//! [`STEAL_MIN_TICKS`] ticks. Where the process may, the thread runs under `SCHED_FIFO`: the
//! server's own threads and the harness's load cannot delay it then, so a late wake-up is the
//! host's doing, and the threshold is [`STALL_MIN`]. Without the privilege it runs at normal
//! priority and the threshold is the larger [`STALL_MIN_UNPRIVILEGED`], beyond what the
//! process's own threads make it wait.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How long the watch sleeps between two looks at the clock and at `/proc/stat`.
pub const WATCH_PERIOD: Duration = Duration::from_millis(2);
/// A wake-up this much later than asked is a stall (realtime watch).
pub const STALL_MIN: Duration = Duration::from_millis(5);
/// A wake-up this much later than asked is a stall (normal-priority watch, which the
/// process's own runnable threads can delay by a scheduler slice or two).
pub const STALL_MIN_UNPRIVILEGED: Duration = Duration::from_millis(25);
/// Steal ticks (`/proc/stat` counts in `USER_HZ` = 100 per second on Linux) one CPU must
/// gain within one watch period to count as a stall: a single tick is often only sub-tick
/// steals adding up.
pub const STEAL_MIN_TICKS: u64 = 2;
/// One `/proc/stat` tick.
pub const STEAL_TICK: Duration = Duration::from_millis(10);
/// Stalls a watch keeps (the count beyond it is still reported).
pub const MAX_STALLS: usize = 100_000;
/// The watch stops by itself after this long, whatever happens to its owner.
pub const WATCH_LIMIT: Duration = Duration::from_secs(3600);

/// Which observation found a stall.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StallSource {
    /// The watch thread woke up late.
    Wakeup,
    /// A CPU's steal time advanced.
    Steal,
}

/// A stretch of time the host did not give the machine.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stall {
    pub start: Instant,
    pub end: Instant,
    pub source: StallSource,
}

/// What a watch saw.
#[derive(Debug, Clone, Default)]
pub struct HostStalls {
    /// Whether the watch ran under `SCHED_FIFO`.
    pub realtime: bool,
    /// The late-wake-up threshold it used; zero when no watch ran.
    pub threshold: Duration,
    /// Sorted by start.
    pub stalls: Vec<Stall>,
    /// Stalls beyond [`MAX_STALLS`], not kept.
    pub dropped: u64,
    /// How long the watch ran.
    pub watched: Duration,
}

impl HostStalls {
    /// Whether any stall overlaps `[from, to]`, or ended less than `after` before `from`
    /// (what a stall leaves behind: volumes that queued during it arrive back to back, and
    /// the server's rate estimate takes a few arrivals to forget them).
    pub fn touches(&self, from: Instant, to: Instant, after: Duration) -> bool {
        self.stalls
            .iter()
            .any(|s| s.start <= to && s.end + after >= from)
    }

    /// The time covered by stalls (overlaps counted once).
    pub fn total(&self) -> Duration {
        self.covered(self.stalls.iter().map(|s| (s.start, s.end)))
    }

    /// The time stalls covered within `[from, to]` (overlaps counted once).
    pub fn within(&self, from: Instant, to: Instant) -> Duration {
        self.covered(
            self.stalls
                .iter()
                .map(|s| (s.start.max(from), s.end.min(to)))
                .filter(|(a, b)| a < b),
        )
    }

    /// The length of the union of `spans`, which come sorted by start.
    fn covered(&self, spans: impl Iterator<Item = (Instant, Instant)>) -> Duration {
        let mut total = Duration::ZERO;
        let mut cover: Option<(Instant, Instant)> = None;
        for (start, end) in spans {
            cover = match cover {
                Some((a, b)) if start <= b => Some((a, b.max(end))),
                Some((a, b)) => {
                    total += b - a;
                    Some((start, end))
                }
                None => Some((start, end)),
            };
        }
        if let Some((a, b)) = cover {
            total += b - a;
        }
        total
    }

    pub fn longest(&self) -> Duration {
        self.stalls
            .iter()
            .map(|s| s.end - s.start)
            .max()
            .unwrap_or_default()
    }

    /// One line for a report.
    pub fn summary(&self) -> String {
        if self.threshold.is_zero() {
            return "host stalls: not watched".into();
        }
        let steal = self
            .stalls
            .iter()
            .filter(|s| s.source == StallSource::Steal)
            .count();
        format!(
            "host stalls: {} in {:.1} s ({} from steal time), {:.0} ms in all, longest {:.0} ms ({} watch, wake-ups ≥ {} ms late, steal ≥ {} ticks)",
            self.stalls.len() as u64 + self.dropped,
            self.watched.as_secs_f64(),
            steal,
            self.total().as_secs_f64() * 1e3,
            self.longest().as_secs_f64() * 1e3,
            if self.realtime {
                "SCHED_FIFO"
            } else {
                "normal-priority"
            },
            self.threshold.as_millis(),
            STEAL_MIN_TICKS
        )
    }

    /// Records what one watch period saw: asleep from `from`, awake at `woke` after asking
    /// for `period`, the largest steal-tick gain of any CPU since the last look.
    fn sample(&mut self, from: Instant, woke: Instant, period: Duration, steal_ticks: u64) {
        let late = (woke - from).saturating_sub(period);
        if late >= self.threshold {
            self.push(Stall {
                start: from + period,
                end: woke,
                source: StallSource::Wakeup,
            });
        }
        if steal_ticks >= STEAL_MIN_TICKS {
            // Steal is accounted at the next tick of the CPU that lost the time: it lies in
            // the ticks before now.
            let span = STEAL_TICK * (steal_ticks as u32 + 1);
            self.push(Stall {
                start: woke.checked_sub(span).unwrap_or(from),
                end: woke,
                source: StallSource::Steal,
            });
        }
    }

    fn push(&mut self, s: Stall) {
        if self.stalls.len() < MAX_STALLS {
            // Samples come in time order; a steal stall may start earlier than the last one.
            let at = self.stalls.partition_point(|x| x.start <= s.start);
            self.stalls.insert(at, s);
        } else {
            self.dropped += 1;
        }
    }
}

/// Per-CPU steal ticks from `/proc/stat` (empty where it cannot be read).
fn steal_ticks() -> Vec<u64> {
    let Ok(text) = std::fs::read_to_string("/proc/stat") else {
        return Vec::new();
    };
    text.lines()
        .filter(|l| l.starts_with("cpu") && !l.starts_with("cpu "))
        .map(|l| l.split_whitespace().nth(8).and_then(|x| x.parse().ok()))
        .map(Option::unwrap_or_default)
        .collect()
}

/// The running watch; [`HostWatch::finish`] stops it and returns what it saw.
#[derive(Debug)]
pub struct HostWatch {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<HostStalls>>,
}

impl HostWatch {
    pub fn start() -> HostWatch {
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let thread = std::thread::Builder::new()
            .name("host-watch".into())
            .spawn(move || watch(&s))
            .ok();
        HostWatch { stop, thread }
    }

    pub fn finish(mut self) -> HostStalls {
        self.stop.store(true, Ordering::Relaxed);
        self.thread
            .take()
            .and_then(|t| t.join().ok())
            .unwrap_or_default()
    }
}

impl Drop for HostWatch {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}

fn watch(stop: &AtomicBool) -> HostStalls {
    use thread_priority::{
        RealtimeThreadSchedulePolicy, ThreadPriority, ThreadSchedulePolicy,
        set_thread_priority_and_policy, thread_native_id,
    };
    let realtime = set_thread_priority_and_policy(
        thread_native_id(),
        ThreadPriority::Min,
        ThreadSchedulePolicy::Realtime(RealtimeThreadSchedulePolicy::Fifo),
    )
    .is_ok();
    let mut seen = HostStalls {
        realtime,
        threshold: if realtime {
            STALL_MIN
        } else {
            STALL_MIN_UNPRIVILEGED
        },
        ..HostStalls::default()
    };
    let t0 = Instant::now();
    let mut steal = steal_ticks();
    let mut last = Instant::now();
    while !stop.load(Ordering::Relaxed) && t0.elapsed() < WATCH_LIMIT {
        std::thread::sleep(WATCH_PERIOD);
        let now = Instant::now();
        let next = steal_ticks();
        let gained = next
            .iter()
            .zip(&steal)
            .map(|(n, o)| n.saturating_sub(*o))
            .max()
            .unwrap_or(0);
        steal = next;
        seen.sample(last, now, WATCH_PERIOD, gained);
        last = now;
    }
    seen.watched = t0.elapsed();
    seen
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(x: u64) -> Duration {
        Duration::from_millis(x)
    }

    fn watched() -> HostStalls {
        HostStalls {
            realtime: true,
            threshold: STALL_MIN,
            ..HostStalls::default()
        }
    }

    #[test]
    fn a_late_wake_up_is_a_stall_from_when_it_should_have_woken() {
        let t0 = Instant::now();
        let mut h = watched();
        h.sample(t0, t0 + ms(2) + ms(4), ms(2), 0);
        assert!(h.stalls.is_empty(), "4 ms late is under the threshold");
        h.sample(t0 + ms(6), t0 + ms(6) + ms(2) + ms(40), ms(2), 0);
        assert_eq!(h.stalls.len(), 1);
        let s = h.stalls[0];
        assert_eq!((s.start, s.end), (t0 + ms(8), t0 + ms(48)));
        assert_eq!(s.source, StallSource::Wakeup);
        assert_eq!(h.total(), ms(40));
        assert_eq!(h.longest(), ms(40));
    }

    #[test]
    fn steal_time_is_a_stall_in_the_ticks_before_the_look() {
        let t0 = Instant::now() + ms(1000);
        let mut h = watched();
        h.sample(t0, t0 + ms(2), ms(2), 1);
        assert!(h.stalls.is_empty(), "one tick is noise");
        h.sample(t0 + ms(2), t0 + ms(4), ms(2), 5);
        assert_eq!(h.stalls.len(), 1);
        let s = h.stalls[0];
        assert_eq!(s.source, StallSource::Steal);
        assert_eq!(s.end, t0 + ms(4));
        assert_eq!(s.end - s.start, ms(60));
    }

    #[test]
    fn touches_overlaps_and_the_aftermath_only() {
        let t0 = Instant::now();
        let mut h = watched();
        h.push(Stall {
            start: t0 + ms(100),
            end: t0 + ms(150),
            source: StallSource::Wakeup,
        });
        // Before, overlapping, inside, after.
        assert!(!h.touches(t0, t0 + ms(99), ms(0)));
        assert!(h.touches(t0 + ms(90), t0 + ms(110), ms(0)));
        assert!(h.touches(t0 + ms(120), t0 + ms(130), ms(0)));
        assert!(!h.touches(t0 + ms(151), t0 + ms(200), ms(0)));
        // A window soon after it is touched through the aftermath; a later one is not.
        assert!(h.touches(t0 + ms(180), t0 + ms(200), ms(50)));
        assert!(!h.touches(t0 + ms(201), t0 + ms(220), ms(50)));
    }

    #[test]
    fn overlapping_stalls_count_once_and_stay_sorted() {
        let t0 = Instant::now() + ms(1000);
        let mut h = watched();
        h.sample(t0, t0 + ms(32), ms(2), 0); // wake-up stall [2, 32]
        h.sample(t0 + ms(32), t0 + ms(34), ms(2), 3); // steal stall [-6, 34]
        h.sample(t0 + ms(100), t0 + ms(122), ms(2), 0); // [102, 122]
        let starts: Vec<Instant> = h.stalls.iter().map(|s| s.start).collect();
        assert!(starts.windows(2).all(|w| w[0] <= w[1]), "{starts:?}");
        assert_eq!(h.total(), ms(40) + ms(20));
        assert_eq!(h.within(t0 + ms(30), t0 + ms(110)), ms(4) + ms(8));
        assert_eq!(h.within(t0 + ms(40), t0 + ms(100)), Duration::ZERO);
        assert!(h.summary().contains("3 in"), "{}", h.summary());
    }

    #[test]
    fn the_watch_runs_and_stops() {
        let w = HostWatch::start();
        std::thread::sleep(ms(30));
        let h = w.finish();
        assert!(h.watched >= ms(30), "{h:?}");
        assert!(!h.threshold.is_zero());
        assert!(h.summary().starts_with("host stalls: "), "{}", h.summary());
    }
}
