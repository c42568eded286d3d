//! The render thread's board: per stream, what it last rendered and decided, for the handle to
//! read (snapshots, the decisions list, frame-time and latency percentiles). Only the render
//! thread writes here; readers copy out under a short lock and never wait on a frame.

use std::collections::{BTreeMap, VecDeque};
use std::sync::{Arc, Mutex, MutexGuard};

use renderer::Frame;

use crate::controller::Decision;
use crate::publish::PublishedFrame;
use crate::stats::{RenderStats, StreamStats, Window};

/// The last frame of a stream, kept for snapshots.
#[derive(Debug, Clone)]
pub struct LatestFrame {
    pub published: Arc<PublishedFrame>,
    /// The frame as rendered (linear RGBA f32), for PNG and EXR snapshots.
    pub rendered: Arc<Frame>,
}

/// What the render thread measured of a rendered frame.
#[derive(Debug, Clone)]
pub struct Rendered {
    pub latest: LatestFrame,
    /// Render-thread time of the whole frame (upload, render, encode), seconds.
    pub frame_s: f64,
    /// Arrival of the volume to frame ready, seconds.
    pub latency_s: f64,
    pub deadline_s: f64,
}

#[derive(Debug)]
struct StreamBoard {
    latest: Option<LatestFrame>,
    decisions: VecDeque<Decision>,
    changes: u64,
    frame_time: Window,
    latency: Window,
    misses: u64,
    measured_last: Option<f64>,
}

/// Every stream's render results.
#[derive(Debug)]
pub struct Board {
    streams: Mutex<BTreeMap<String, StreamBoard>>,
    decisions_kept: usize,
    stats_window: usize,
}

impl Board {
    /// `decisions_kept` decisions and `stats_window` frame samples are kept per stream.
    pub fn new(decisions_kept: usize, stats_window: usize) -> Self {
        Board {
            streams: Mutex::new(BTreeMap::new()),
            decisions_kept: decisions_kept.max(1),
            stats_window,
        }
    }

    fn lock(&self) -> MutexGuard<'_, BTreeMap<String, StreamBoard>> {
        // Whole values are replaced or pushed: nothing is left half-written by a panic.
        self.streams.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn with<R>(&self, stream: &str, f: impl FnOnce(&mut StreamBoard) -> R) -> R {
        let mut g = self.lock();
        let b = g.entry(stream.to_owned()).or_insert_with(|| StreamBoard {
            latest: None,
            decisions: VecDeque::new(),
            changes: 0,
            frame_time: Window::new(self.stats_window),
            latency: Window::new(self.stats_window),
            misses: 0,
            measured_last: None,
        });
        f(b)
    }

    /// The controller decided the next frame of `stream`.
    pub fn decided(&self, stream: &str, decision: &Decision) {
        let kept = self.decisions_kept;
        self.with(stream, |b| {
            if b.decisions.len() >= kept {
                b.decisions.pop_front();
            }
            b.decisions.push_back(decision.clone());
            b.changes += u64::from(decision.changed);
        });
    }

    /// A frame of `stream` was rendered and published.
    pub fn rendered(&self, stream: &str, frame: Rendered) {
        self.with(stream, |b| {
            b.frame_time.push(frame.frame_s);
            b.latency.push(frame.latency_s);
            b.measured_last = Some(frame.frame_s);
            b.misses += u64::from(frame.frame_s > frame.deadline_s);
            b.latest = Some(frame.latest);
        });
    }

    pub fn latest(&self, stream: &str) -> Option<LatestFrame> {
        self.lock().get(stream).and_then(|b| b.latest.clone())
    }

    /// The stream's recent decisions, oldest first.
    pub fn decisions(&self, stream: &str) -> Vec<Decision> {
        self.lock()
            .get(stream)
            .map(|b| b.decisions.iter().cloned().collect())
            .unwrap_or_default()
    }

    /// Writes the stream's render statistics into `stats`.
    pub fn fill(&self, stream: &str, stats: &mut StreamStats) {
        let g = self.lock();
        let Some(b) = g.get(stream) else { return };
        let last = b.decisions.back();
        stats.render = RenderStats {
            deadline_misses: b.misses,
            frame_time_s: b.frame_time.percentiles(),
            latency_s: b.latency.percentiles(),
            current: last.map(|d| d.chosen),
            predicted_s: last.map(|d| d.predicted_s),
            measured_s: b.measured_last,
            estimated_error_mad_covered: last.map(|d| d.error_mad_covered),
            frontier_error_mad_covered: last.map(|d| d.frontier_error_mad_covered),
            error_scale: last.map(|d| d.error_scale),
            settings_changes: b.changes,
            last_decision: last.cloned(),
            pipeline: b.latest.as_ref().map(|l| l.rendered.stats.pipeline),
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::Settings;

    fn decision(frame: u64, changed: bool) -> Decision {
        Decision {
            frame,
            chosen: Settings {
                method: renderer::Method::Ics,
                slice_distance: 1.0,
                subsamples: 0,
            },
            predicted_s: 0.01,
            deadline_s: 0.04,
            budget_s: 0.03,
            headroom: 0.15,
            error_mad_covered: 0.01,
            frontier_error_mad_covered: 0.01,
            error_scale: 1.0,
            audit_frame: None,
            changed,
            reason: "test".into(),
        }
    }

    #[test]
    fn decisions_ring_is_bounded_and_changes_are_counted() {
        let board = Board::new(16, 8);
        for frame in 1..=100 {
            board.decided("s", &decision(frame, frame % 10 == 0));
        }
        let d = board.decisions("s");
        assert_eq!(d.len(), 16);
        assert_eq!(d.last().map(|d| d.frame), Some(100));
        let mut stats = StreamStats::default();
        board.fill("s", &mut stats);
        assert_eq!(stats.render.settings_changes, 10);
        assert_eq!(stats.render.last_decision.map(|d| d.frame), Some(100));
        assert!(board.decisions("other").is_empty());
    }
}
