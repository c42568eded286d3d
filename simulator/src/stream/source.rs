//! Where streamed volumes come from: a [`Producer`] (the phantom generator, a precomputed cine
//! loop when generation cannot keep up with the rate, or a [`Replay`] of recorded files) and a
//! [`VolumeSource`] that pairs it with a [`Pacer`] and yields `(volume, schedule tick)` in
//! order. The server's `demo` uses `VolumeSource` in-process; the network client and the
//! OpenIGTLink server use it too.

use super::StreamConfig;
use super::replay::Replay;
use super::schedule::{Pacer, Schedule, Tick};
use crate::phantom::{Generator, PhantomKind, PhantomSpec};
use protocol::Volume;
use rayon::prelude::*;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// Default cap on the phases of a cine loop (one cycle at 72 bpm and 25 volumes/s is 21).
pub const DEFAULT_MAX_CINE_FRAMES: usize = 256;
/// Default cap on the memory of a cine loop: 2 GiB.
pub const DEFAULT_MAX_CINE_BYTES: u64 = 2 << 30;
/// Auto mode goes live only when the slowest of [`CINE_PROBE_VOLUMES`] timed generations
/// fits this fraction of the interval: the rest absorbs other load on the machine.
pub const CINE_HEADROOM: f64 = 0.7;
/// Generations timed by auto mode before it decides.
pub const CINE_PROBE_VOLUMES: u32 = 3;

/// When to replay a precomputed cine loop instead of generating every volume.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum CineMode {
    /// Time a few generations; use the cine loop when the slowest takes more than
    /// [`CINE_HEADROOM`] of the interval the schedule's peak rate allows.
    #[default]
    Auto,
    Always,
    Never,
}

/// Bounds of the cine cache.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CineLimits {
    pub max_frames: usize,
    pub max_bytes: u64,
}

impl Default for CineLimits {
    fn default() -> Self {
        CineLimits {
            max_frames: DEFAULT_MAX_CINE_FRAMES,
            max_bytes: DEFAULT_MAX_CINE_BYTES,
        }
    }
}

/// Why and how a cine loop is used.
#[derive(Debug, Clone, PartialEq)]
pub struct CineInfo {
    /// Phases in the loop.
    pub frames: usize,
    /// Time one live generation took when measured (zero when not measured).
    pub generation_time: Duration,
    /// The interval the peak rate allows.
    pub budget: Duration,
    pub reason: String,
}

/// One cardiac cycle of precomputed phases.
#[derive(Debug)]
struct CineLoop {
    phases: Vec<Volume>,
    /// Length of the loop in phantom time (one heart cycle; 0 for a static scene).
    period_s: f64,
}

/// Makes the volume for a scheduled frame: generated live, from the cine loop, or replayed.
#[derive(Debug, Clone)]
pub struct Producer {
    kind: Kind,
    info: Option<CineInfo>,
}

#[derive(Debug, Clone)]
enum Kind {
    Phantom {
        generator: Arc<Generator>,
        cine: Option<Arc<CineLoop>>,
    },
    Replay {
        replay: Arc<Replay>,
        looped: bool,
    },
}

impl Producer {
    /// Builds the generator and decides on the cine loop for a schedule whose peak rate is
    /// `peak_rate_hz`. May take a while: it generates one volume to time it, and the whole
    /// loop when one is needed (in parallel on the rayon pool).
    pub fn new(
        spec: &PhantomSpec,
        seed: u64,
        peak_rate_hz: f64,
        mode: CineMode,
        limits: CineLimits,
    ) -> Producer {
        let generator = Arc::new(Generator::new(spec, seed));
        let budget = Duration::from_secs_f64(1.0 / peak_rate_hz.max(1e-3));
        let frame_bytes = (generator
            .spec()
            .dims
            .iter()
            .map(|&d| u64::from(d))
            .product::<u64>()
            * generator.spec().scalar.size() as u64)
            .max(1);
        let max_frames = limits
            .max_frames
            .min((limits.max_bytes / frame_bytes) as usize)
            .max(1);
        let period = generator.spec().heart.period_s();
        let build = |frames: usize, period_s: f64| -> CineLoop {
            let phases = (0..frames)
                .into_par_iter()
                .map(|j| generator.generate(period_s * j as f64 / frames as f64))
                .collect();
            CineLoop { phases, period_s }
        };
        let cycle_frames = ((period * peak_rate_hz).round() as usize).clamp(1, max_frames);
        let (cine, info) = if spec.kind != PhantomKind::Heart {
            // Nothing moves: one volume, replayed.
            let c = build(1, 0.0);
            let info = CineInfo {
                frames: 1,
                generation_time: Duration::ZERO,
                budget,
                reason: format!("{} is static: one volume replayed", spec.kind),
            };
            (Some(c), Some(info))
        } else {
            match mode {
                CineMode::Never => (None, None),
                CineMode::Always => {
                    let info = CineInfo {
                        frames: cycle_frames,
                        generation_time: Duration::ZERO,
                        budget,
                        reason: format!(
                            "cine loop requested: {cycle_frames} phases of one cycle, precomputed"
                        ),
                    };
                    (Some(build(cycle_frames, period)), Some(info))
                }
                CineMode::Auto => {
                    let took = (0..CINE_PROBE_VOLUMES)
                        .map(|i| {
                            let t0 = Instant::now();
                            std::hint::black_box(generator.generate(0.1 * f64::from(i)));
                            t0.elapsed()
                        })
                        .max()
                        .unwrap_or_default();
                    if took.as_secs_f64() > CINE_HEADROOM * budget.as_secs_f64() {
                        let info = CineInfo {
                            frames: cycle_frames,
                            generation_time: took,
                            budget,
                            reason: format!(
                                "generating one volume takes up to {:.1} ms, over {:.0} % of the {:.1} ms the rate allows: replaying a precomputed cine loop of {cycle_frames} phases",
                                took.as_secs_f64() * 1e3,
                                CINE_HEADROOM * 100.0,
                                budget.as_secs_f64() * 1e3
                            ),
                        };
                        (Some(build(cycle_frames, period)), Some(info))
                    } else {
                        (None, None)
                    }
                }
            }
        };
        // A fallback the machine forced is worth a warning; a loop asked for is not.
        match &info {
            Some(i) if !i.generation_time.is_zero() => {
                tracing::warn!(frames = i.frames, "{}", i.reason);
            }
            Some(i) => tracing::info!(frames = i.frames, "{}", i.reason),
            None => {}
        }
        Producer {
            kind: Kind::Phantom {
                generator,
                cine: cine.map(Arc::new),
            },
            info,
        }
    }

    /// Replays recorded frames: frame `k` of the schedule is file frame `k mod len`.
    /// `looped` only matters for [`Producer::volume_at`] (what GET_IMAGE sends).
    pub fn replay(replay: Arc<Replay>, looped: bool) -> Producer {
        Producer {
            kind: Kind::Replay { replay, looped },
            info: None,
        }
    }

    /// The producer a stream configuration asks for: its replay, else its phantom (timed
    /// against the schedule's peak rate for the cine decision).
    pub fn for_config(c: &StreamConfig) -> Producer {
        match &c.replay {
            Some(r) => Producer::replay(r.clone(), c.replay_loop),
            None => Producer::new(
                &c.spec,
                c.seed,
                c.schedule.peak_rate_hz(),
                c.cine,
                c.cine_limits,
            ),
        }
    }

    /// Whether volumes come from a cine loop, and why.
    pub fn cine(&self) -> Option<&CineInfo> {
        self.info.as_ref()
    }

    /// The phantom, when volumes are generated.
    pub fn spec(&self) -> Option<&PhantomSpec> {
        match &self.kind {
            Kind::Phantom { generator, .. } => Some(generator.spec()),
            Kind::Replay { .. } => None,
        }
    }

    /// The replay, when volumes are replayed.
    pub fn replayed(&self) -> Option<&Replay> {
        match &self.kind {
            Kind::Replay { replay, .. } => Some(replay),
            Kind::Phantom { .. } => None,
        }
    }

    /// The volume acquired at stream time `t` (sequence and timestamp left for the caller):
    /// the phantom at `t`, or the replayed frame shown at `t` (the file's own times; frame
    /// `fallback` when the replay has none).
    pub fn volume_at_or(&self, t: Duration, fallback: u64) -> Volume {
        match &self.kind {
            Kind::Phantom { generator, cine } => match cine {
                Some(c) => {
                    let n = c.phases.len();
                    let j = if c.period_s > 0.0 {
                        let p = t.as_secs_f64() / c.period_s * n as f64;
                        (p.round() as usize) % n
                    } else {
                        0
                    };
                    c.phases[j].clone()
                }
                None => generator.generate(t.as_secs_f64()),
            },
            Kind::Replay { replay, looped } => replay
                .frame_at(t, *looped)
                .unwrap_or_else(|| replay.frame(fallback))
                .clone(),
        }
    }

    /// The volume acquired at stream time `t` (see [`Producer::volume_at_or`]; frame 0 of a
    /// replay without times).
    pub fn volume_at(&self, t: Duration) -> Volume {
        self.volume_at_or(t, 0)
    }

    /// The volume of a scheduled frame: the phantom at its nominal time, or replayed frame
    /// `tick.frame`.
    pub fn volume_for(&self, tick: &Tick) -> Volume {
        match &self.kind {
            Kind::Replay { replay, .. } => replay.frame(tick.frame).clone(),
            Kind::Phantom { .. } => self.volume_at(tick.nominal),
        }
    }
}

/// A volume and when to send it.
#[derive(Debug, Clone)]
pub struct Scheduled {
    pub volume: Volume,
    pub tick: Tick,
}

/// Paced volumes: an iterator of [`Scheduled`] (each with its sequence number and timestamp
/// set), ending at the count or duration limit or with the schedule.
#[derive(Debug, Clone)]
pub struct VolumeSource {
    producer: Producer,
    pacer: Pacer,
    count: Option<u64>,
    duration: Option<Duration>,
    timestamp_base_us: u64,
    first_sequence: u64,
    stream: String,
}

impl VolumeSource {
    /// `timestamp_base_us`: the timestamp of a volume is this plus its acquisition offset
    /// (pass the wall clock for a live stream, a constant for a byte-identical one).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        producer: Producer,
        schedule: Schedule,
        jitter: Duration,
        seed: u64,
        count: Option<u64>,
        duration: Option<Duration>,
        timestamp_base_us: u64,
        first_sequence: u64,
        stream: String,
    ) -> VolumeSource {
        VolumeSource {
            producer,
            pacer: Pacer::new(schedule, jitter, seed),
            count,
            duration,
            timestamp_base_us,
            first_sequence,
            stream,
        }
    }

    pub fn producer(&self) -> &Producer {
        &self.producer
    }
}

impl Iterator for VolumeSource {
    type Item = Scheduled;

    fn next(&mut self) -> Option<Scheduled> {
        let tick = self.pacer.next()?;
        if self.count.is_some_and(|c| tick.frame >= c)
            || self.duration.is_some_and(|d| tick.nominal >= d)
        {
            return None;
        }
        let mut volume = self.producer.volume_for(&tick);
        volume.sequence = self.first_sequence + tick.frame;
        volume.timestamp_us = self.timestamp_base_us + tick.nominal.as_micros() as u64;
        volume.stream.clone_from(&self.stream);
        Some(Scheduled { volume, tick })
    }
}

/// Microseconds since the Unix epoch now (0 if the clock is before 1970).
pub fn wall_clock_us() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cine_loop_replays_one_cycle() {
        let spec = PhantomSpec::new(PhantomKind::Heart, [12, 12, 12]);
        let p = Producer::new(&spec, 1, 24.0, CineMode::Always, CineLimits::default());
        let info = p.cine().unwrap();
        // 72 bpm → 0.833 s × 24 volumes/s = 20 phases.
        assert_eq!(info.frames, 20);
        let period = Duration::from_secs_f64(60.0 / 72.0);
        assert_eq!(p.volume_at(Duration::ZERO), p.volume_at(period));
        let Kind::Phantom { generator, .. } = &p.kind else {
            panic!("a phantom producer")
        };
        assert_eq!(
            p.volume_at(Duration::ZERO).voxels,
            generator.generate(0.0).voxels
        );
        assert_ne!(p.volume_at(Duration::ZERO), p.volume_at(period / 2));
        // Bounded by the byte cap.
        let tiny = CineLimits {
            max_frames: 100,
            max_bytes: 3 * 12 * 12 * 12,
        };
        let p = Producer::new(&spec, 1, 24.0, CineMode::Always, tiny);
        assert_eq!(p.cine().unwrap().frames, 3);
    }

    #[test]
    fn auto_mode_uses_the_loop_only_when_generation_is_too_slow() {
        let spec = PhantomSpec::new(PhantomKind::Heart, [12, 12, 12]);
        // 12³ generates in well under a second: live at 1 volume/s.
        let live = Producer::new(&spec, 1, 1.0, CineMode::Auto, CineLimits::default());
        assert!(live.cine().is_none());
        // Nothing generates in under 0.1 µs: cine at 10 MHz (capped phases).
        let cine = Producer::new(&spec, 1, 1e7, CineMode::Auto, CineLimits::default());
        let info = cine.cine().unwrap();
        assert_eq!(info.frames, DEFAULT_MAX_CINE_FRAMES);
        assert!(info.reason.contains("cine loop"));
        // Static phantoms are generated once.
        let shell = PhantomSpec::new(PhantomKind::Shell, [12, 12, 12]);
        let s = Producer::new(&shell, 1, 25.0, CineMode::Never, CineLimits::default());
        assert_eq!(s.cine().unwrap().frames, 1);
    }

    #[test]
    fn source_sets_sequence_timestamp_and_stops_at_limits() {
        let spec = PhantomSpec::new(PhantomKind::Shell, [8, 8, 8]);
        let p = Producer::new(&spec, 1, 10.0, CineMode::Auto, CineLimits::default());
        let src = VolumeSource::new(
            p.clone(),
            Schedule::steady(10.0),
            Duration::ZERO,
            1,
            Some(5),
            None,
            1_000,
            7,
            "s".into(),
        );
        let v: Vec<_> = src.collect();
        assert_eq!(v.len(), 5);
        assert_eq!(v[4].volume.sequence, 11);
        assert_eq!(v[4].volume.timestamp_us, 1_000 + 400_000);
        assert_eq!(v[4].volume.stream, "s");
        let by_time = VolumeSource::new(
            p,
            Schedule::steady(10.0),
            Duration::ZERO,
            1,
            None,
            Some(Duration::from_millis(1000)),
            0,
            0,
            "s".into(),
        );
        assert_eq!(by_time.count(), 10);
    }
}
