//! The cine ring of one stream: its recent published frames, each with the scene it was
//! rendered with, its slice planes when they were computed, and — while memory allows — the
//! volume and the linear image, bounded by acquisition time and by bytes.
//!
//! Bounds, applied after every push:
//! - time: frames more than `ring_s` of acquisition before the newest go;
//! - bytes: while the ring holds more than `ring_bytes`, the oldest frame that still holds its
//!   volume and linear image gives them up (its published image and planes stay, so the cine
//!   still plays), and when no frame but the newest holds them any more the oldest frames go.
//!   The newest frame always stays whole: picking a point and recomputing planes need its
//!   volume, so the bound is `ring_bytes` plus one frame.

use std::collections::VecDeque;
use std::sync::Arc;

use protocol::Volume;
use renderer::{Frame, Scene};

use crate::budget::Charge;
use crate::publish::PublishedFrame;

use super::planes::PublishedPlanes;

/// Bytes counted for a frame beside its images (metadata, scene, bookkeeping).
const FRAME_OVERHEAD_BYTES: u64 = 4 << 10;

/// The volume and the linear image of a frame, held while memory allows.
#[derive(Debug, Clone)]
pub struct Held {
    pub volume: Arc<Volume>,
    pub rendered: Arc<Frame>,
    /// Their share of the memory budget, given back when the last clone goes (`None`: not
    /// under a budget, as in tests).
    pub charge: Option<Arc<Charge>>,
}

impl Held {
    /// What a frame's volume and linear image take.
    pub fn bytes_of(volume: &Volume, rendered: &Frame) -> u64 {
        volume.byte_len() as u64 + (rendered.rgba.len() * 4) as u64
    }

    fn bytes(&self) -> u64 {
        Held::bytes_of(&self.volume, &self.rendered)
    }
}

/// One frame of the ring.
#[derive(Debug, Clone)]
pub struct CineFrame {
    pub published: Arc<PublishedFrame>,
    /// The renderer scene the frame was rendered with (camera, TF, crop: what the image shows).
    pub scene: Arc<Scene>,
    pub planes: Option<Arc<PublishedPlanes>>,
    pub held: Option<Held>,
    /// The grid of the frame's volume (kept when the volume goes).
    pub dims: [u32; 3],
    /// The ring's time axis (µs from its first frame): the acquisition's timestamps where they
    /// advance, else the arrival gaps.
    pub t_us: u64,
}

impl CineFrame {
    /// A frame of a volume of grid `dims`, with the volume itself where memory allows,
    /// before the ring sets its time.
    pub fn new(
        published: Arc<PublishedFrame>,
        scene: Arc<Scene>,
        planes: Option<Arc<PublishedPlanes>>,
        dims: [u32; 3],
        held: Option<Held>,
    ) -> Self {
        CineFrame {
            published,
            scene,
            planes,
            dims,
            held,
            t_us: 0,
        }
    }

    fn light_bytes(&self) -> u64 {
        FRAME_OVERHEAD_BYTES
            + self.published.image.len() as u64
            + self.planes.as_ref().map_or(0, |p| p.bytes())
    }

    fn bytes(&self) -> u64 {
        self.light_bytes() + self.held.as_ref().map_or(0, Held::bytes)
    }

    pub fn frame(&self) -> u64 {
        self.published.meta.frame
    }

    pub fn timestamp_us(&self) -> u64 {
        self.published.meta.timestamp_us
    }
}

/// What pushing a frame did to the ring.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Evicted {
    /// Frames that left the ring.
    pub frames: u64,
    /// Frames that gave up their volume and linear image.
    pub volumes: u64,
}

/// The ring itself.
#[derive(Debug, Default)]
pub struct CineRing {
    frames: VecDeque<CineFrame>,
    bytes: u64,
    /// Server time (µs since the review started) of the newest frame's arrival.
    last_arrival_us: u64,
}

impl CineRing {
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    pub fn bytes(&self) -> u64 {
        self.bytes
    }

    pub fn get(&self, index: usize) -> Option<&CineFrame> {
        self.frames.get(index)
    }

    pub fn newest(&self) -> Option<&CineFrame> {
        self.frames.back()
    }

    pub fn iter(&self) -> impl Iterator<Item = &CineFrame> {
        self.frames.iter()
    }

    /// Frames that hold their volume.
    pub fn volumes_held(&self) -> usize {
        self.frames.iter().filter(|f| f.held.is_some()).count()
    }

    /// Acquisition time from the first frame to the last (µs).
    pub fn span_us(&self) -> u64 {
        match (self.frames.front(), self.frames.back()) {
            (Some(a), Some(b)) => b.t_us - a.t_us,
            _ => 0,
        }
    }

    /// Appends a frame that arrived at `arrival_us` (server clock) and applies the bounds.
    pub fn push(
        &mut self,
        mut frame: CineFrame,
        arrival_us: u64,
        ring_s: f64,
        ring_bytes: u64,
    ) -> Evicted {
        frame.t_us = match self.frames.back() {
            None => 0,
            Some(prev) => {
                let acq = frame.timestamp_us().checked_sub(prev.timestamp_us());
                let gap = match acq {
                    Some(g) if g > 0 => g,
                    // No acquisition time, or it went back (the sender restarted): arrival.
                    _ => arrival_us.saturating_sub(self.last_arrival_us).max(1),
                };
                prev.t_us + gap
            }
        };
        self.last_arrival_us = arrival_us;
        self.bytes += frame.bytes();
        self.frames.push_back(frame);
        self.apply_bounds(ring_s, ring_bytes)
    }

    /// Applies (new) bounds now.
    pub fn apply_bounds(&mut self, ring_s: f64, ring_bytes: u64) -> Evicted {
        let mut ev = Evicted::default();
        let Some(newest) = self.frames.back().map(|f| f.t_us) else {
            return ev;
        };
        let keep_us = (ring_s * 1e6) as u64;
        while self.frames.len() > 1
            && self
                .frames
                .front()
                .is_some_and(|f| newest - f.t_us > keep_us)
        {
            self.pop_front();
            ev.frames += 1;
        }
        while self.bytes > ring_bytes && self.frames.len() > 1 {
            let last = self.frames.len() - 1;
            if let Some(f) = self.frames.range_mut(..last).find(|f| f.held.is_some()) {
                let freed = f.held.take().map_or(0, |h| h.bytes());
                self.bytes -= freed;
                ev.volumes += 1;
            } else {
                self.pop_front();
                ev.frames += 1;
            }
        }
        ev
    }

    fn pop_front(&mut self) {
        if let Some(f) = self.frames.pop_front() {
            self.bytes -= f.bytes();
        }
    }

    /// The index of the frame shown at ring time `t_us` (the last frame at or before it).
    pub fn index_at(&self, t_us: u64) -> usize {
        let first = self.frames.front().map_or(0, |f| f.t_us);
        let t = first + t_us;
        self.frames
            .partition_point(|f| f.t_us <= t)
            .saturating_sub(1)
    }

    /// The ring time of frame `index` (µs from the first frame).
    pub fn time_of(&self, index: usize) -> Option<u64> {
        let first = self.frames.front()?.t_us;
        self.frames.get(index).map(|f| f.t_us - first)
    }

    /// How long one loop of the cine takes (µs): the span plus one mean frame period, so the
    /// last frame shows as long as the others.
    pub fn loop_us(&self) -> u64 {
        let n = self.frames.len() as u64;
        if n < 2 {
            return 1;
        }
        let span = self.span_us();
        span + span / (n - 1)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::publish::FrameMeta;
    use crate::scene::Settings;
    use bytes::Bytes;
    use protocol::Voxels;

    pub(crate) fn frame(n: u64, ts_us: u64, voxels: usize, image: usize) -> CineFrame {
        let meta = FrameMeta {
            stream: "s".into(),
            frame: n,
            sequence: n,
            timestamp_us: ts_us,
            width: 4,
            height: 4,
            format: crate::config::ImageFormat::Jpeg,
            settings: Settings {
                method: renderer::Method::Ics,
                slice_distance: 1.0,
                subsamples: 0,
            },
            predicted_s: 0.0,
            frame_time_s: 0.0,
            upload_s: 0.0,
            render_s: 0.0,
            slices: 0,
            latency_s: 0.0,
            deadline_s: 0.0,
            error_mad_covered: 0.0,
            reason: String::new(),
            planes_s: 0.0,
        };
        let published = Arc::new(PublishedFrame {
            meta,
            image: Bytes::from(vec![0u8; image]),
            planes: None,
        });
        let volume = Volume::new([voxels as u32, 1, 1], Voxels::U8(vec![0; voxels])).unwrap();
        let rendered = Frame {
            width: 1,
            height: 1,
            rgba: vec![0.0; 4],
            stats: renderer::FrameStats::default(),
        };
        CineFrame::new(
            published,
            Arc::new(Scene::default()),
            None,
            volume.dims,
            Some(Held {
                volume: Arc::new(volume),
                rendered: Arc::new(rendered),
                charge: None,
            }),
        )
    }

    #[test]
    fn time_bound_keeps_the_last_seconds_of_acquisition() {
        let mut r = CineRing::default();
        let mut evicted = 0;
        for k in 0..100u64 {
            // 25 volumes/s.
            evicted += r
                .push(frame(k, 1_000_000 + k * 40_000, 10, 10), k, 1.0, u64::MAX)
                .frames;
        }
        // 1 s at 40 ms: frames 74..=99 (26 frames, span exactly 1 s).
        assert_eq!(r.len(), 26);
        assert_eq!(evicted, 74);
        assert_eq!(r.get(0).map(CineFrame::frame), Some(74));
        assert_eq!(r.span_us(), 1_000_000);
        assert_eq!(r.index_at(0), 0);
        assert_eq!(r.index_at(39_999), 0);
        assert_eq!(r.index_at(40_000), 1);
        assert_eq!(r.index_at(10_000_000), 25);
        assert_eq!(r.time_of(25), Some(1_000_000));
        assert_eq!(r.loop_us(), 1_040_000);
    }

    #[test]
    fn byte_bound_drops_volumes_first_then_frames_and_keeps_the_newest_whole() {
        let mut r = CineRing::default();
        const VOXELS: usize = 100_000;
        let light = frame(0, 0, VOXELS, 500).light_bytes();
        let heavy = frame(0, 0, VOXELS, 500).bytes() - light;
        assert!(heavy > 20 * light);
        // Room for 10 light frames and 3 heavy parts.
        let budget = 10 * light + 3 * heavy;
        for k in 0..6u64 {
            r.push(frame(k, k * 40_000, VOXELS, 500), k, 100.0, budget);
        }
        assert_eq!(r.len(), 6);
        assert_eq!(r.volumes_held(), 3, "the oldest gave up their volumes");
        assert!(r.get(0).unwrap().held.is_none() && r.newest().unwrap().held.is_some());
        assert!(r.bytes() <= budget);
        for k in 6..40u64 {
            r.push(frame(k, k * 40_000, VOXELS, 500), k, 100.0, budget);
        }
        // 40 light frames leave room for one volume: the newest's.
        assert!(r.bytes() <= budget, "{} > {budget}", r.bytes());
        assert_eq!((r.len(), r.volumes_held()), (40, 1));
        assert!(r.newest().unwrap().held.is_some());
        for k in 40..200u64 {
            r.push(frame(k, k * 40_000, VOXELS, 500), k, 100.0, budget);
        }
        // Then frames go, oldest first.
        assert!(r.bytes() <= budget && r.len() < 200 - 40);
        assert_eq!(r.newest().map(CineFrame::frame), Some(199));
        // A frame larger than the whole budget stays, alone and whole.
        let ev = r.push(frame(200, 200 * 40_000, 1 << 20, 500), 200, 100.0, budget);
        assert_eq!(r.len(), 1);
        assert!(ev.frames > 0);
        assert!(r.newest().unwrap().held.is_some());
        // Bytes are accounted exactly.
        let sum: u64 = r.iter().map(CineFrame::bytes).sum();
        assert_eq!(sum, r.bytes());
    }

    #[test]
    fn times_follow_the_acquisition_or_the_arrivals() {
        let mut r = CineRing::default();
        r.push(frame(0, 5_000_000, 1, 1), 100, 10.0, u64::MAX);
        r.push(frame(1, 5_030_000, 1, 1), 200, 10.0, u64::MAX);
        // No timestamps (0) or a clock that went back: the arrival gap (µs) counts.
        r.push(frame(2, 0, 1, 1), 50_200, 10.0, u64::MAX);
        r.push(frame(3, 0, 1, 1), 50_300, 10.0, u64::MAX);
        let t: Vec<u64> = r.iter().map(|f| f.t_us).collect();
        assert_eq!(t, vec![0, 30_000, 80_000, 80_100]);
    }
}
