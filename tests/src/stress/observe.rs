//! Watching a server under stress from outside: the log of every published frame (a live-frame
//! subscriber that keeps up), subscribers that read slowly or in numbers (the dashboard's
//! situation), and the process memory sampler.

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use server::ServerHandle;
use server::publish::PublishedFrame;
use tokio::sync::broadcast;
use tokio::sync::broadcast::error::RecvError;
use tokio_util::sync::CancellationToken;

/// Frames the frame log keeps (a bound on its memory: ~100 bytes each).
pub const MAX_FRAME_RECORDS: usize = 200_000;
/// How often the memory sampler reads `/proc/self/status`.
pub const MEMORY_SAMPLE_INTERVAL: Duration = Duration::from_millis(20);
/// The sampler stops by itself after this long, whatever happens to its owner.
pub const MEMORY_SAMPLER_LIMIT: Duration = Duration::from_secs(3600);

/// One published frame as a subscriber saw it.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameRecord {
    pub stream: String,
    pub sequence: u64,
    pub timestamp_us: u64,
    /// Arrival of the volume to frame ready (the server's figure).
    pub latency_s: f64,
    pub frame_time_s: f64,
    pub deadline_s: f64,
    pub error_mad_covered: f64,
    /// When the subscriber received it.
    pub at: Instant,
}

/// A subscriber that records every frame. It reads as fast as frames come, so a lag here means
/// the harness itself fell behind (counted in `lagged`).
#[derive(Debug)]
pub struct FrameLog {
    records: Arc<Mutex<Vec<FrameRecord>>>,
    lagged: Arc<AtomicU64>,
    task: tokio::task::JoinHandle<()>,
    cancel: CancellationToken,
}

impl FrameLog {
    pub fn start(handle: &ServerHandle) -> FrameLog {
        let rx = handle.subscribe_frames();
        let records = Arc::new(Mutex::new(Vec::new()));
        let lagged = Arc::new(AtomicU64::new(0));
        let cancel = CancellationToken::new();
        let (r, l, c) = (records.clone(), lagged.clone(), cancel.clone());
        let task = tokio::spawn(async move {
            let record = |f: Arc<PublishedFrame>| {
                let mut v = r.lock().unwrap_or_else(|p| p.into_inner());
                if v.len() < MAX_FRAME_RECORDS {
                    v.push(FrameRecord {
                        stream: f.meta.stream.clone(),
                        sequence: f.meta.sequence,
                        timestamp_us: f.meta.timestamp_us,
                        latency_s: f.meta.latency_s,
                        frame_time_s: f.meta.frame_time_s,
                        deadline_s: f.meta.deadline_s,
                        error_mad_covered: f.meta.error_mad_covered,
                        at: Instant::now(),
                    });
                }
            };
            let lag = |n| {
                l.fetch_add(n, Ordering::Relaxed);
            };
            read_frames(rx, &c, Duration::ZERO, record, lag).await;
        });
        FrameLog {
            records,
            lagged,
            task,
            cancel,
        }
    }

    /// Stops the subscriber and returns what it saw and how many frames it missed.
    pub async fn finish(self) -> (Vec<FrameRecord>, u64) {
        self.cancel.cancel();
        let _ = tokio::time::timeout(Duration::from_secs(2), self.task).await;
        let v = std::mem::take(&mut *self.records.lock().unwrap_or_else(|p| p.into_inner()));
        (v, self.lagged.load(Ordering::Relaxed))
    }
}

/// Frames a group of extra subscribers received and skipped.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SubscriberTally {
    pub subscribers: usize,
    /// Frames received, per subscriber.
    pub received: Vec<u64>,
    /// Frames skipped because the subscriber fell behind, per subscriber.
    pub lagged: Vec<u64>,
}

/// Extra live-frame subscribers (dashboard clients seen from the server): each reads its own
/// receiver and sleeps `delay` per frame (zero: reads at full speed).
#[derive(Debug)]
pub struct Subscribers {
    tasks: Vec<tokio::task::JoinHandle<(u64, u64)>>,
    cancel: CancellationToken,
}

impl Subscribers {
    pub fn start(handle: &ServerHandle, count: usize, delay: Duration) -> Subscribers {
        let cancel = CancellationToken::new();
        let tasks = (0..count)
            .map(|_| {
                let rx = handle.subscribe_frames();
                let c = cancel.clone();
                tokio::spawn(async move {
                    let (mut got, mut lagged) = (0u64, 0u64);
                    read_frames(rx, &c, delay, |_| got += 1, |n| lagged += n).await;
                    (got, lagged)
                })
            })
            .collect();
        Subscribers { tasks, cancel }
    }

    pub async fn finish(self) -> SubscriberTally {
        self.cancel.cancel();
        let mut t = SubscriberTally {
            subscribers: self.tasks.len(),
            ..SubscriberTally::default()
        };
        for task in self.tasks {
            if let Ok(Ok((g, l))) = tokio::time::timeout(Duration::from_secs(2), task).await {
                t.received.push(g);
                t.lagged.push(l);
            }
        }
        t
    }
}

/// Reads `rx` until `cancel` or until the channel closes: `on_frame` with each frame, then a
/// sleep of `delay` (none when zero; `cancel` cuts it short); `on_lag` with the number of frames
/// skipped each time the receiver fell behind.
async fn read_frames<T: Clone>(
    mut rx: broadcast::Receiver<T>,
    cancel: &CancellationToken,
    delay: Duration,
    mut on_frame: impl FnMut(T),
    mut on_lag: impl FnMut(u64),
) {
    loop {
        let got = tokio::select! {
            _ = cancel.cancelled() => return,
            got = rx.recv() => got,
        };
        match got {
            Ok(f) => {
                on_frame(f);
                if !delay.is_zero() {
                    tokio::select! {
                        _ = cancel.cancelled() => return,
                        _ = tokio::time::sleep(delay) => {}
                    }
                }
            }
            Err(RecvError::Lagged(n)) => on_lag(n),
            Err(RecvError::Closed) => return,
        }
    }
}

/// Samples the process's resident memory on its own thread until stopped.
#[derive(Debug)]
pub struct MemorySampler {
    stop: Arc<AtomicBool>,
    peak: Arc<AtomicU64>,
    thread: Option<JoinHandle<()>>,
}

impl MemorySampler {
    pub fn start() -> MemorySampler {
        let stop = Arc::new(AtomicBool::new(false));
        let peak = Arc::new(AtomicU64::new(crate::memory().map_or(0, |m| m.rss)));
        let (s, p) = (stop.clone(), peak.clone());
        let thread = std::thread::Builder::new()
            .name("rss-sampler".into())
            .spawn(move || {
                let t0 = Instant::now();
                while !s.load(Ordering::Relaxed) && t0.elapsed() < MEMORY_SAMPLER_LIMIT {
                    if let Some(m) = crate::memory() {
                        p.fetch_max(m.rss, Ordering::Relaxed);
                    }
                    std::thread::sleep(MEMORY_SAMPLE_INTERVAL);
                }
            })
            .ok();
        MemorySampler { stop, peak, thread }
    }

    /// Stops sampling; the peak resident set size seen (bytes).
    pub fn finish(mut self) -> u64 {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        if let Some(m) = crate::memory() {
            self.peak.fetch_max(m.rss, Ordering::Relaxed);
        }
        self.peak.load(Ordering::Relaxed)
    }
}

/// Nearest-rank percentile of `v` (sorted in place); 0 for an empty slice.
pub fn percentile(v: &mut [f64], q: f64) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    let r = (q * v.len() as f64).ceil() as usize;
    v[r.clamp(1, v.len()) - 1]
}

/// Frames per stream in a log.
pub fn frames_per_stream(records: &[FrameRecord]) -> BTreeMap<String, u64> {
    let mut m = BTreeMap::new();
    for r in records {
        *m.entry(r.stream.clone()).or_default() += 1;
    }
    m
}
