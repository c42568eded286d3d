//! Recording of incoming streams as 3D Slicer sequences: one writer thread per stream fed
//! through a bounded queue, so a slow disk drops recorded volumes (counted) instead of slowing
//! ingest.
//!
//! Files: `<record_dir>/<stream>/<stream>_<index:06>.seq.nrrd`, each a sequence Slicer opens
//! (and `simulator stream --file` replays), with its data in `<stream>_<index:06>.seq.raw`
//! beside it. A new segment starts when the current one holds `segment_frames` frames or
//! `segment_bytes` of data, or when a volume's grid, geometry or type changes (one sequence
//! holds one grid). Indices continue after the highest already in the folder: a restart never
//! overwrites a recording. The stream name is reduced to `[A-Za-z0-9_-]` so a sender cannot
//! choose a path.
//!
//! Crash safety is `protocol::file::nrrd::SequenceAppender`'s: every frame is on disk before
//! the header that describes it is renamed into place, so every `.seq.nrrd` on disk is
//! readable at every moment and a kill loses at most the frame being written. At start the
//! recorder trims the torn tail such a kill can leave in a segment's data file. A write error
//! (a full disk) stops the recording of that stream: logged, counted in
//! [`Recorder::write_errors`], its reason in [`Recorder::stopped`], later volumes counted as
//! dropped; the server goes on.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{SyncSender, TrySendError, sync_channel};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use protocol::Volume;

use crate::budget::{Charge, MemoryBudget, Use};
use crate::stats::RecordingStats;
use protocol::file::FileLimits;
use protocol::file::nrrd::{SequenceAppender, trim_data_file};

/// Default rotation by frame count: a new segment every 1000 frames (40 s at 25 volumes/s).
pub const DEFAULT_SEGMENT_FRAMES: u64 = 1000;
/// Largest rotation by frame count: keeps a header (its per-frame times and sequence numbers)
/// well under the 1 MiB readers accept by default.
pub const MAX_SEGMENT_FRAMES: u64 = 20_000;
/// Default rotation by size: a new segment before its data passes 1 GiB.
pub const DEFAULT_SEGMENT_BYTES: u64 = 1 << 30;

/// How a stream is recorded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordSettings {
    /// Volumes waiting to be written; further ones are dropped (counted).
    pub queue: usize,
    /// Most volumes recorded per stream (0 = no bound).
    pub max_volumes: u64,
    /// Frames per segment file.
    pub segment_frames: u64,
    /// Data bytes per segment file (a segment holds at least one frame).
    pub segment_bytes: u64,
    /// Flush every frame and header to disk before counting it written (power-cut safety).
    pub fsync: bool,
}

impl Default for RecordSettings {
    fn default() -> Self {
        RecordSettings {
            queue: 32,
            max_volumes: 10_000,
            segment_frames: DEFAULT_SEGMENT_FRAMES,
            segment_bytes: DEFAULT_SEGMENT_BYTES,
            fsync: true,
        }
    }
}

impl RecordSettings {
    /// The recorder settings of a server configuration.
    pub fn from_config(c: &crate::ServerConfig) -> RecordSettings {
        RecordSettings {
            queue: c.record_queue,
            max_volumes: c.record_max_volumes,
            segment_frames: c.record_segment_frames,
            segment_bytes: c.record_segment_mib.saturating_mul(1 << 20),
            fsync: c.record_fsync,
        }
    }
}

/// A stream name made safe as one path component.
pub fn safe_name(stream: &str) -> String {
    let s: String = stream
        .chars()
        .take(64)
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if s.is_empty() { "stream".to_owned() } else { s }
}

/// Counters shared with the writer thread.
#[derive(Debug, Default)]
struct Shared {
    written: AtomicU64,
    dropped: AtomicU64,
    write_errors: AtomicU64,
    segments: AtomicU64,
    stopped: AtomicBool,
    reason: Mutex<Option<String>>,
}

/// A copy waiting for the writer thread, with its memory in the budget (`None`: not charged).
type Queued = (Volume, Option<Charge>);

/// The recorder of one stream.
#[derive(Debug)]
pub struct Recorder {
    tx: Option<SyncSender<Queued>>,
    thread: Option<JoinHandle<()>>,
    shared: Arc<Shared>,
    offered: AtomicU64,
    max_volumes: u64,
    pub dir: PathBuf,
}

impl Recorder {
    /// Starts the writer thread for `stream` under `root` with the default rotation and fsync.
    /// `queue` bounds the volumes waiting to be written; `max_volumes` (0 = none) bounds the
    /// volumes recorded per stream.
    pub fn start(root: &Path, stream: &str, queue: usize, max_volumes: u64) -> Recorder {
        Recorder::start_with(
            root,
            stream,
            &RecordSettings {
                queue,
                max_volumes,
                ..RecordSettings::default()
            },
        )
    }

    /// Starts the writer thread for `stream` under `root`.
    pub fn start_with(root: &Path, stream: &str, settings: &RecordSettings) -> Recorder {
        let name = safe_name(stream);
        let dir = root.join(&name);
        let (tx, rx) = sync_channel::<Queued>(settings.queue.max(1));
        let shared = Arc::new(Shared::default());
        let s = shared.clone();
        let d = dir.clone();
        let cfg = *settings;
        let thread = std::thread::Builder::new()
            .name(format!("record-{name}"))
            .spawn(move || writer(&d, &name, cfg, &rx, &s))
            .map_err(|e| tracing::error!(error = %e, "cannot start the recorder thread"))
            .ok();
        Recorder {
            tx: Some(tx),
            thread,
            shared,
            offered: AtomicU64::new(0),
            max_volumes: settings.max_volumes,
            dir,
        }
    }

    /// Queues a copy of `v` for writing, or counts it dropped when the queue is full, the
    /// bound is reached or the recording has stopped. The copy is not charged to a memory
    /// budget (the server uses [`Recorder::offer_charged`]).
    pub fn offer(&self, v: &Volume) {
        self.queue(v, None);
    }

    /// As [`Recorder::offer`], with the copy's memory charged to `budget` until it is written;
    /// when the budget has no room now the copy is not made, and counted dropped.
    pub fn offer_charged(&self, v: &Volume, budget: &Arc<MemoryBudget>) {
        if !self.accepts() {
            self.queue(v, None);
            return;
        }
        match budget.try_charge(v.byte_len() as u64, Use::Volumes) {
            Ok(c) => self.queue(v, Some(c)),
            Err(_) => {
                self.offered.fetch_add(1, Ordering::Relaxed);
                self.shared.dropped.fetch_add(1, Ordering::Relaxed);
            }
        }
    }

    /// Whether a copy would be queued now (not over `max_volumes`, not stopped, room in the
    /// queue is tried when queueing).
    fn accepts(&self) -> bool {
        let n = self.offered.load(Ordering::Relaxed);
        !((self.max_volumes > 0 && n >= self.max_volumes)
            || self.shared.stopped.load(Ordering::Relaxed))
    }

    fn queue(&self, v: &Volume, held: Option<Charge>) {
        let n = self.offered.fetch_add(1, Ordering::Relaxed);
        if (self.max_volumes > 0 && n >= self.max_volumes)
            || self.shared.stopped.load(Ordering::Relaxed)
        {
            self.shared.dropped.fetch_add(1, Ordering::Relaxed);
            return;
        }
        if let Some(tx) = &self.tx {
            match tx.try_send((v.clone(), held)) {
                Ok(()) => {}
                Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                    self.shared.dropped.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    }

    /// Volumes on disk, each described by its segment's header.
    pub fn written(&self) -> u64 {
        self.shared.written.load(Ordering::Relaxed)
    }

    /// Volumes not recorded: queue full, over `max_volumes`, or after the recording stopped.
    pub fn dropped(&self) -> u64 {
        self.shared.dropped.load(Ordering::Relaxed)
    }

    /// Write errors (a full disk, a failing folder); the first one stops the recording.
    pub fn write_errors(&self) -> u64 {
        self.shared.write_errors.load(Ordering::Relaxed)
    }

    /// Segment files started.
    pub fn segments(&self) -> u64 {
        self.shared.segments.load(Ordering::Relaxed)
    }

    /// Why the recording stopped, when a write error stopped it.
    pub fn stopped(&self) -> Option<String> {
        self.shared
            .reason
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .clone()
    }

    /// The recording's counters, as the stream's statistics show them.
    pub fn stats(&self) -> RecordingStats {
        RecordingStats {
            recording: true,
            recorded: self.written(),
            record_dropped: self.dropped(),
            record_errors: self.write_errors(),
            record_stopped: self.stopped(),
        }
    }

    /// Closes the queue and waits until every queued volume is on disk.
    pub fn finish(mut self) {
        self.tx.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        self.tx.take();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The segment index in a file name `<name>_<index>.seq.nrrd` / `.seq.raw`.
fn segment_index(file: &str, name: &str) -> Option<u64> {
    let rest = file.strip_prefix(name)?.strip_prefix('_')?;
    let num = rest
        .strip_suffix(".seq.nrrd")
        .or_else(|| rest.strip_suffix(".seq.raw"))?;
    num.parse().ok()
}

/// Trims torn tails left by a kill, and returns the first free segment index.
fn prepare_folder(dir: &Path, name: &str) -> std::io::Result<u64> {
    std::fs::create_dir_all(dir)?;
    let mut next = 0;
    for e in std::fs::read_dir(dir)? {
        let path = e?.path();
        let Some(file) = path.file_name().and_then(|f| f.to_str()) else {
            continue;
        };
        let Some(i) = segment_index(file, name) else {
            continue;
        };
        next = next.max(i + 1);
        if file.ends_with(".seq.nrrd") {
            match trim_data_file(&path, &FileLimits::default()) {
                Ok(0) => {}
                Ok(n) => {
                    tracing::warn!(file = %path.display(), bytes = n, "trimmed the torn tail of an interrupted recording")
                }
                Err(e) => tracing::warn!(error = %e, "cannot check an earlier recording"),
            }
        }
    }
    Ok(next)
}

fn writer(
    dir: &Path,
    name: &str,
    cfg: RecordSettings,
    rx: &std::sync::mpsc::Receiver<Queued>,
    s: &Shared,
) {
    let stop = |why: String| {
        tracing::error!(stream = %name, "recording stopped: {why}");
        s.write_errors.fetch_add(1, Ordering::Relaxed);
        s.stopped.store(true, Ordering::Relaxed);
        *s.reason
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner) = Some(why);
    };
    let mut index = match prepare_folder(dir, name) {
        Ok(i) => i,
        Err(e) => {
            stop(format!("cannot prepare {}: {e}", dir.display()));
            0
        }
    };
    let mut current: Option<SequenceAppender> = None;
    // Each copy's memory goes back to the budget when it is dropped, after its write.
    while let Ok((v, _held)) = rx.recv() {
        if s.stopped.load(Ordering::Relaxed) {
            s.dropped.fetch_add(1, Ordering::Relaxed);
            continue;
        }
        let rotate = current.as_ref().is_some_and(|a| {
            a.frames() >= cfg.segment_frames
                || a.data_bytes() + v.byte_len() as u64 > cfg.segment_bytes
                || !a.fits(&v)
        });
        if rotate {
            current = None;
        }
        let result = match current.as_mut() {
            Some(a) => a.append(&v),
            None => {
                let path = dir.join(format!("{name}_{index:06}.seq.nrrd"));
                index += 1;
                SequenceAppender::create(&path, &v, cfg.fsync).map(|a| {
                    s.segments.fetch_add(1, Ordering::Relaxed);
                    tracing::info!(file = %path.display(), "recording segment started");
                    current = Some(a);
                })
            }
        };
        match result {
            Ok(()) => {
                s.written.fetch_add(1, Ordering::Relaxed);
            }
            Err(e) => {
                s.dropped.fetch_add(1, Ordering::Relaxed);
                current = None;
                stop(e.to_string());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::Voxels;
    use protocol::file::{self, ReadOptions};

    fn vol(seq: u64, dims: [u32; 3]) -> Volume {
        let n = dims.iter().product::<u32>() as usize;
        let mut v = Volume::new(
            dims,
            Voxels::U8((0..n).map(|i| (i as u64 + seq) as u8).collect()),
        )
        .unwrap();
        v.stream = "s/1".into();
        v.sequence = seq;
        v.timestamp_us = 1_000_000 + seq * 40_000;
        v
    }

    /// A recorder of stream `s` under `root` (no fsync) that was offered frames 0, 1, 2.
    fn three_frames(root: &Path) -> Recorder {
        let settings = RecordSettings {
            fsync: false,
            ..RecordSettings::default()
        };
        let r = Recorder::start_with(root, "s", &settings);
        for k in 0..3 {
            r.offer(&vol(k, [2, 2, 2]));
        }
        r
    }

    fn scratch(tag: &str) -> PathBuf {
        let root = std::env::temp_dir().join(format!("server-record-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        root
    }

    /// The segments' headers in `dir`, in segment order.
    fn headers(dir: &Path) -> Vec<PathBuf> {
        let mut headers: Vec<PathBuf> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.to_string_lossy().ends_with(".seq.nrrd"))
            .collect();
        headers.sort();
        headers
    }

    /// Every frame of every segment, in segment order.
    fn read_all(dir: &Path) -> Vec<Volume> {
        headers(dir)
            .iter()
            .flat_map(|h| file::read(h, &ReadOptions::default()).unwrap().frames)
            .collect()
    }

    /// Bytes in the data file of stream `s`'s first segment.
    fn first_data_len(dir: &Path) -> u64 {
        std::fs::metadata(dir.join("s_000000.seq.raw"))
            .unwrap()
            .len()
    }

    #[test]
    fn safe_names_cannot_escape() {
        assert_eq!(safe_name("../../etc"), "______etc");
        assert_eq!(safe_name(""), "stream");
        assert_eq!(safe_name("Probe-1_a"), "Probe-1_a");
    }

    #[test]
    fn records_sequences_rotating_by_count_size_and_grid_until_the_bound() {
        let root = scratch("rotate");
        let settings = RecordSettings {
            queue: 64,
            max_volumes: 9,
            segment_frames: 3,
            segment_bytes: 8 * 4 + 1,
            fsync: false,
        };
        let r = Recorder::start_with(&root, "s/1", &settings);
        // 4 frames of 2×2×2 (4 fit by size, 3 by count), then a grid change, then 2 more.
        for k in 0..4 {
            r.offer(&vol(k, [2, 2, 2]));
        }
        r.offer(&vol(4, [3, 2, 2]));
        for k in 5..11 {
            r.offer(&vol(k, [2, 2, 2]));
        }
        let dir = r.dir.clone();
        assert_eq!(r.dropped(), 2, "over max_volumes");
        r.finish();
        let back = read_all(&dir);
        let seqs: Vec<u64> = back.iter().map(|v| v.sequence).collect();
        assert_eq!(seqs, (0..9).collect::<Vec<_>>());
        for v in &back {
            assert_eq!(v.voxels, vol(v.sequence, v.dims).voxels);
            assert_eq!(v.timestamp_us, 1_000_000 + v.sequence * 40_000);
            assert_eq!(v.stream, "s/1");
        }
        // Segments: [0 1 2] (count) [3] (grid) [4] (grid) [5 6 7] [8].
        let sizes: Vec<u64> = headers(&dir)
            .iter()
            .map(|p| file::read(p, &ReadOptions::default()).unwrap().frame_count)
            .collect();
        assert_eq!(sizes, vec![3, 1, 1, 3, 1]);
        // A restart continues after the highest index instead of overwriting.
        let r = Recorder::start_with(&root, "s/1", &settings);
        r.offer(&vol(100, [2, 2, 2]));
        r.finish();
        assert!(dir.join("s_1_000005.seq.nrrd").exists());
        assert_eq!(read_all(&dir).len(), 10);
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn a_restart_trims_the_torn_tail_of_a_killed_recording() {
        use std::io::Write;
        let root = scratch("torn");
        let r = three_frames(&root);
        let dir = r.dir.clone();
        r.finish();
        let mut d = std::fs::OpenOptions::new()
            .append(true)
            .open(dir.join("s_000000.seq.raw"))
            .unwrap();
        d.write_all(&[1, 2, 3]).unwrap();
        drop(d);
        Recorder::start_with(&root, "s", &RecordSettings::default()).finish();
        assert_eq!(first_data_len(&dir), 3 * 8);
        let _ = std::fs::remove_dir_all(&root);
    }

    /// A full disk: the header write of the 4th frame fails with ENOSPC (/dev/full). The
    /// recording stops, counted and with its reason; the first 3 frames stay readable.
    #[cfg(target_os = "linux")]
    #[test]
    fn a_full_disk_stops_the_recording_and_keeps_what_was_written() {
        let root = scratch("full");
        let r = three_frames(&root);
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
        while r.written() < 3 {
            assert!(std::time::Instant::now() < deadline, "3 frames not written");
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        // The temporary header of the next rewrite is /dev/full.
        let tmp = r
            .dir
            .join(format!(".s_000000.seq.nrrd.tmp-{}", std::process::id()));
        std::os::unix::fs::symlink("/dev/full", &tmp).unwrap();
        for k in 3..6 {
            r.offer(&vol(k, [2, 2, 2]));
        }
        while r.write_errors() == 0 {
            assert!(std::time::Instant::now() < deadline, "no write error");
            std::thread::sleep(std::time::Duration::from_millis(5));
        }
        r.offer(&vol(6, [2, 2, 2]));
        let dir = r.dir.clone();
        let (written, errors, reason) = (r.written(), r.write_errors(), r.stopped());
        r.finish();
        assert_eq!((written, errors), (3, 1));
        assert!(
            reason
                .as_deref()
                .is_some_and(|s| s.contains("No space left")),
            "{reason:?}"
        );
        let _ = std::fs::remove_file(&tmp);
        let back = read_all(&dir);
        assert_eq!(
            back.iter().map(|v| v.sequence).collect::<Vec<_>>(),
            vec![0, 1, 2]
        );
        // The data file was cut back to the frames the header describes.
        assert_eq!(first_data_len(&dir), 3 * 8);
        let _ = std::fs::remove_dir_all(&root);
    }
}
