//! Recording of incoming streams to NRRD sequences: one writer thread per stream fed through a
//! bounded queue, so a slow disk drops recorded volumes (counted) instead of slowing ingest.
//!
//! Files: `<record_dir>/<stream>/<stream>_<index:06>.nrrd`, one volume each, in arrival order.
//! The stream name is reduced to `[A-Za-z0-9_-]` so a sender cannot choose a path.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{SyncSender, TrySendError, sync_channel};
use std::thread::JoinHandle;

use protocol::Volume;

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

/// Writes one volume as NRRD with the simulator's writer (the format the simulator reads back
/// and replays), through a temporary name so a reader never sees half a file.
fn write_volume(path: &Path, v: &Volume) -> std::io::Result<()> {
    let tmp = path.with_extension("nrrd.part");
    simulator::nrrd::write_volume(&tmp, v).map_err(|e| std::io::Error::other(e.to_string()))?;
    std::fs::rename(&tmp, path)
}

/// The recorder of one stream.
#[derive(Debug)]
pub struct Recorder {
    tx: Option<SyncSender<Volume>>,
    thread: Option<JoinHandle<()>>,
    written: Arc<AtomicU64>,
    dropped: Arc<AtomicU64>,
    offered: AtomicU64,
    max_volumes: u64,
    pub dir: PathBuf,
}

impl Recorder {
    /// Starts the writer thread for `stream` under `root`. `queue` bounds the volumes waiting to
    /// be written; `max_volumes` (0 = none) bounds the files per stream.
    pub fn start(root: &Path, stream: &str, queue: usize, max_volumes: u64) -> Recorder {
        let name = safe_name(stream);
        let dir = root.join(&name);
        let (tx, rx) = sync_channel::<Volume>(queue.max(1));
        let written = Arc::new(AtomicU64::new(0));
        let w = written.clone();
        let d = dir.clone();
        let thread = std::thread::Builder::new()
            .name(format!("record-{name}"))
            .spawn(move || {
                if let Err(e) = std::fs::create_dir_all(&d) {
                    tracing::warn!(dir = %d.display(), error = %e, "cannot create recording folder");
                    return;
                }
                let mut index = 0u64;
                while let Ok(v) = rx.recv() {
                    let path = d.join(format!("{name}_{index:06}.nrrd"));
                    match write_volume(&path, &v) {
                        Ok(()) => {
                            w.fetch_add(1, Ordering::Relaxed);
                        }
                        Err(e) => {
                            tracing::warn!(path = %path.display(), error = %e, "recording failed")
                        }
                    }
                    index += 1;
                }
            })
            .ok();
        Recorder {
            tx: Some(tx),
            thread,
            written,
            dropped: Arc::new(AtomicU64::new(0)),
            offered: AtomicU64::new(0),
            max_volumes,
            dir,
        }
    }

    /// Queues a copy of `v` for writing, or counts it dropped when the queue is full.
    pub fn offer(&self, v: &Volume) {
        let n = self.offered.fetch_add(1, Ordering::Relaxed);
        if self.max_volumes > 0 && n >= self.max_volumes {
            self.dropped.fetch_add(1, Ordering::Relaxed);
            return;
        }
        if let Some(tx) = &self.tx {
            match tx.try_send(v.clone()) {
                Ok(()) => {}
                Err(TrySendError::Full(_) | TrySendError::Disconnected(_)) => {
                    self.dropped.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
    }

    pub fn written(&self) -> u64 {
        self.written.load(Ordering::Relaxed)
    }

    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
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

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::Voxels;

    #[test]
    fn safe_names_cannot_escape() {
        assert_eq!(safe_name("../../etc"), "______etc");
        assert_eq!(safe_name(""), "stream");
        assert_eq!(safe_name("Probe-1_a"), "Probe-1_a");
    }

    #[test]
    fn records_every_volume_until_the_bound() {
        let root = std::env::temp_dir().join(format!("server-record-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let r = Recorder::start(&root, "s/1", 64, 3);
        let v = Volume::new([2, 2, 2], Voxels::U8((0..8).collect())).unwrap();
        for _ in 0..5 {
            r.offer(&v);
        }
        let dir = r.dir.clone();
        let dropped = r.dropped();
        r.finish();
        let files = std::fs::read_dir(&dir).unwrap().count();
        assert_eq!(files, 3);
        assert_eq!(dropped, 2);
        // The simulator reads the recording back voxel for voxel.
        let back = simulator::nrrd::read_volume(dir.join("s_1_000000.nrrd")).unwrap();
        assert_eq!(back.dims, v.dims);
        assert_eq!(back.voxels, v.voxels);
        let _ = std::fs::remove_dir_all(&root);
    }
}
