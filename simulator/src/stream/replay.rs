//! Replay of recorded volumes: a 3D file, a 4D file (`.seq.nrrd`, 4D `.mha`) or a folder of 3D
//! files, read through `protocol::file` into memory and streamed like the phantom — at the
//! file's own frame times ([`Replay::timeline`]) or at any schedule, once or looping.
//!
//! Folders: every `.nrrd`, `.nhdr`, `.mha`, `.mhd` file in it, in natural name order
//! (`frame2` before `frame10`); other files (detached data files) are skipped. Frame times come
//! from the files' timestamps (our NRRD `echo4d timestamp_us`) when every file has one and
//! they do not go back in time. Stored types that need a window (signed, wide, float outside
//! [0, 1]) get one window for the whole folder (the union of the files' stored ranges) unless
//! one is given, so the replay does not flicker.

use std::path::{Path, PathBuf};
use std::time::Duration;

use protocol::Volume;
use protocol::file::{
    self, FileError, FileLimits, FrameSelect, Intensity, IntensityMapping, ReadOptions, Window,
    WindowSource,
};

use super::schedule::{Schedule, Segment};

/// Default cap on the memory of the decoded frames of a replay: 2 GiB.
pub const DEFAULT_MAX_REPLAY_BYTES: u64 = 2 << 30;
/// Interval given to the last frame of a timeline with one frame (and so the loop period of a
/// one-frame file): 1/25 s.
pub const SINGLE_FRAME_INTERVAL: Duration = Duration::from_millis(40);

/// Why a replay could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ReplayError {
    #[error(transparent)]
    File(#[from] FileError),
    #[error("{}: {why}", path.display())]
    Folder { path: PathBuf, why: String },
    #[error("{}: the decoded frames take {value} bytes, over the limit of {limit} (--max-file-mib)", path.display())]
    TooLarge {
        path: PathBuf,
        value: u64,
        limit: u64,
    },
    #[error("{}: {count} frames, over the limit of {limit} (--max-file-frames)", path.display())]
    TooManyFrames {
        path: PathBuf,
        count: u64,
        limit: u64,
    },
}

/// What to load and its bounds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ReplayOptions {
    /// Bounds of each file read (`max_frames` also bounds a folder's file count).
    pub limits: FileLimits,
    /// Overrides the intensity rule (see `protocol::file::sample`).
    pub window: Option<Window>,
    /// Most bytes of decoded frames held in memory.
    pub max_bytes: u64,
}

impl Default for ReplayOptions {
    fn default() -> Self {
        ReplayOptions {
            limits: FileLimits {
                max_data_bytes: DEFAULT_MAX_REPLAY_BYTES,
                ..FileLimits::default()
            },
            window: None,
            max_bytes: DEFAULT_MAX_REPLAY_BYTES,
        }
    }
}

/// Frames in memory, with their times when the source has them.
#[derive(Debug, Clone, PartialEq)]
pub struct Replay {
    frames: Vec<Volume>,
    offsets: Option<Vec<Duration>>,
    description: String,
}

impl Replay {
    /// Frames and their offsets from the first (None: no times, replay at a rate). Offsets
    /// must be as many as the frames and never decrease.
    pub fn from_frames(
        frames: Vec<Volume>,
        offsets: Option<Vec<Duration>>,
        description: impl Into<String>,
    ) -> Result<Replay, String> {
        if frames.is_empty() {
            return Err("a replay needs at least one frame".into());
        }
        if let Some(o) = &offsets
            && (o.len() != frames.len() || o.windows(2).any(|w| w[1] < w[0]))
        {
            return Err("frame offsets must be one per frame and never decrease".into());
        }
        Ok(Replay {
            frames,
            offsets,
            description: description.into(),
        })
    }

    /// Loads a 3D or 4D file, or a folder of 3D files.
    pub fn load(path: &Path, opts: &ReplayOptions) -> Result<Replay, ReplayError> {
        if path.is_dir() {
            Self::load_folder(path, opts)
        } else {
            Self::load_file(path, opts)
        }
    }

    fn read_options(opts: &ReplayOptions, window: Option<Window>) -> ReadOptions {
        ReadOptions {
            limits: opts.limits,
            window,
            frames: FrameSelect::All,
        }
    }

    fn load_file(path: &Path, opts: &ReplayOptions) -> Result<Replay, ReplayError> {
        let f = file::read(path, &Self::read_options(opts, opts.window))?;
        let bytes: u64 = f.frames.iter().map(|v| v.byte_len() as u64).sum();
        if bytes > opts.max_bytes {
            return Err(ReplayError::TooLarge {
                path: path.to_path_buf(),
                value: bytes,
                limit: opts.max_bytes,
            });
        }
        let offsets = f.times_s.as_deref().and_then(|t| match offsets_from_seconds(t) {
            Some(o) => Some(o),
            None => {
                tracing::warn!(file = %path.display(), "frame times go back in time or do not move: replaying at the rate instead");
                None
            }
        });
        let description = format!(
            "{} ({} {}, {} frame(s) of {:?}, {}{})",
            path.display(),
            f.format,
            if f.is_sequence { "sequence" } else { "volume" },
            f.frames.len(),
            f.frames[0].dims,
            f.mapping,
            if offsets.is_some() {
                ", with frame times"
            } else {
                ""
            }
        );
        Replay::from_frames(f.frames, offsets, description).map_err(|why| ReplayError::Folder {
            path: path.to_path_buf(),
            why,
        })
    }

    fn load_folder(dir: &Path, opts: &ReplayOptions) -> Result<Replay, ReplayError> {
        let folder = |why: String| ReplayError::Folder {
            path: dir.to_path_buf(),
            why,
        };
        let mut names: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| folder(format!("cannot list the folder: {e}")))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.is_file() && file::FileFormat::from_extension(p).is_some())
            .filter(|p| {
                !p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with('.'))
            })
            .collect();
        if names.is_empty() {
            return Err(folder(
                "no volume file in the folder (allowed extensions .nrrd, .nhdr, .mha, .mhd)".into(),
            ));
        }
        if names.len() as u64 > opts.limits.max_frames {
            return Err(ReplayError::TooManyFrames {
                path: dir.to_path_buf(),
                count: names.len() as u64,
                limit: opts.limits.max_frames,
            });
        }
        names.sort_by(|a, b| natural_cmp(&a.to_string_lossy(), &b.to_string_lossy()));
        let mut frames = Vec::with_capacity(names.len());
        let mut mappings: Vec<IntensityMapping> = Vec::with_capacity(names.len());
        let mut bytes = 0u64;
        for p in &names {
            let f = file::read(p, &Self::read_options(opts, opts.window))?;
            if f.is_sequence {
                return Err(folder(format!(
                    "{} is a sequence: a folder holds 3D files, one frame each (replay the sequence file itself)",
                    p.display()
                )));
            }
            let v = f
                .frames
                .into_iter()
                .next()
                .ok_or_else(|| folder(format!("{} holds no frame", p.display())))?;
            bytes += v.byte_len() as u64;
            if bytes > opts.max_bytes {
                return Err(ReplayError::TooLarge {
                    path: dir.to_path_buf(),
                    value: bytes,
                    limit: opts.max_bytes,
                });
            }
            frames.push(v);
            mappings.push(f.mapping);
        }
        // One window for the whole folder where the files used their own stored ranges.
        let windowed: Vec<Window> = mappings
            .iter()
            .filter_map(|m| match m.intensity {
                Intensity::Window {
                    window,
                    source: WindowSource::StoredRange,
                } => Some(window),
                _ => None,
            })
            .collect();
        if opts.window.is_none() && !windowed.is_empty() {
            let mut lo = windowed.iter().map(|w| w.lo).fold(f64::INFINITY, f64::min);
            let mut hi = windowed
                .iter()
                .map(|w| w.hi)
                .fold(f64::NEG_INFINITY, f64::max);
            if mappings
                .iter()
                .any(|m| m.intensity == Intensity::AsStored && m.stored.is_float())
            {
                lo = lo.min(0.0);
                hi = hi.max(1.0);
            }
            let union = Window::from_range(lo, hi);
            for (i, p) in names.iter().enumerate() {
                let own = match mappings[i].intensity {
                    Intensity::Window { window, .. } => Some(window),
                    Intensity::AsStored => None,
                };
                if own != Some(union) {
                    let f = file::read(p, &Self::read_options(opts, Some(union)))?;
                    if let Some(v) = f.frames.into_iter().next() {
                        frames[i] = v;
                    }
                }
            }
            tracing::info!(folder = %dir.display(), "one window {union} (the union of the files' stored ranges) for every file");
        }
        let stamps: Vec<u64> = frames.iter().map(|v| v.timestamp_us).collect();
        let moving = stamps.len() == 1 || stamps.last() > stamps.first();
        let offsets =
            if moving && stamps.iter().all(|&t| t > 0) && stamps.windows(2).all(|w| w[1] >= w[0]) {
                Some(
                    stamps
                        .iter()
                        .map(|&t| Duration::from_micros(t - stamps[0]))
                        .collect(),
                )
            } else {
                None
            };
        let description = format!(
            "{} (folder of {} volume files of {:?}, {}{})",
            dir.display(),
            frames.len(),
            frames[0].dims,
            mappings[0],
            if offsets.is_some() {
                ", with frame times"
            } else {
                ""
            }
        );
        Replay::from_frames(frames, offsets, description).map_err(folder)
    }

    pub fn len(&self) -> usize {
        self.frames.len()
    }

    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    pub fn frames(&self) -> &[Volume] {
        &self.frames
    }

    /// Offsets of the frames from the first, when the source has times.
    pub fn offsets(&self) -> Option<&[Duration]> {
        self.offsets.as_deref()
    }

    /// What was loaded, for logs.
    pub fn description(&self) -> &str {
        &self.description
    }

    /// Frame `k` of the stream: file frame `k mod len`.
    pub fn frame(&self, k: u64) -> &Volume {
        &self.frames[(k % self.frames.len() as u64) as usize]
    }

    /// Length of one pass at the file's own times: the last offset plus the mean interval.
    pub fn period(&self) -> Option<Duration> {
        let o = self.offsets.as_ref()?;
        let last = *o.last()?;
        let step = if o.len() > 1 {
            last / (o.len() as u32 - 1)
        } else {
            SINGLE_FRAME_INTERVAL
        };
        Some(last + step.max(Duration::from_micros(1)))
    }

    /// The frame shown at time `t` of a replay at the file's own times (looping when
    /// `looped`, else the last frame after the end).
    pub fn frame_at(&self, t: Duration, looped: bool) -> Option<&Volume> {
        let o = self.offsets.as_ref()?;
        let period = self.period()?;
        let t = if looped {
            Duration::from_nanos((t.as_nanos() % period.as_nanos().max(1)) as u64)
        } else {
            t
        };
        let i = o.partition_point(|&x| x <= t).saturating_sub(1);
        self.frames.get(i)
    }

    /// The schedule that sends the frames at the file's own times (repeating when `looped`).
    pub fn timeline(&self, looped: bool) -> Option<Schedule> {
        let o = self.offsets.as_ref()?;
        let period = self.period()?;
        Some(Schedule {
            segments: vec![Segment::Frames {
                offsets_s: o.iter().map(Duration::as_secs_f64).collect(),
                duration_s: period.as_secs_f64(),
            }],
            repeat: looped,
        })
    }
}

/// Offsets from the first time, rounded to the microsecond (the resolution of timestamps;
/// epoch seconds in a double are only good to a quarter of one), or None when the times go
/// back or several frames all share one time (no timing to follow).
fn offsets_from_seconds(t: &[f64]) -> Option<Vec<Duration>> {
    let t0 = *t.first()?;
    if t.windows(2).any(|w| w[1] < w[0]) || t.iter().any(|x| !x.is_finite()) {
        return None;
    }
    if t.len() > 1 && t[t.len() - 1] == t0 {
        return None;
    }
    Some(
        t.iter()
            .map(|&x| Duration::from_micros(((x - t0) * 1e6).round() as u64))
            .collect(),
    )
}

/// Compares names with digit runs as numbers: `f2` < `f10`.
fn natural_cmp(a: &str, b: &str) -> std::cmp::Ordering {
    use std::cmp::Ordering;
    let (mut x, mut y) = (a.as_bytes(), b.as_bytes());
    loop {
        match (x.first(), y.first()) {
            (None, None) => return Ordering::Equal,
            (None, _) => return Ordering::Less,
            (_, None) => return Ordering::Greater,
            (Some(p), Some(q)) if p.is_ascii_digit() && q.is_ascii_digit() => {
                let dx = x.iter().take_while(|c| c.is_ascii_digit()).count();
                let dy = y.iter().take_while(|c| c.is_ascii_digit()).count();
                let (nx, ny) = (&x[..dx], &y[..dy]);
                let tx = nx.iter().skip_while(|&&c| c == b'0').count();
                let ty = ny.iter().skip_while(|&&c| c == b'0').count();
                let o = tx
                    .cmp(&ty)
                    .then_with(|| nx[dx - tx..].cmp(&ny[dy - ty..]))
                    .then_with(|| dx.cmp(&dy));
                if o != Ordering::Equal {
                    return o;
                }
                x = &x[dx..];
                y = &y[dy..];
            }
            (Some(p), Some(q)) => {
                if p != q {
                    return p.cmp(q);
                }
                x = &x[1..];
                y = &y[1..];
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::Voxels;

    #[test]
    fn natural_order() {
        let mut v = vec!["f10.nrrd", "f2.nrrd", "f1.nrrd", "f02b.nrrd", "e.nrrd"];
        v.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(
            v,
            vec!["e.nrrd", "f1.nrrd", "f2.nrrd", "f02b.nrrd", "f10.nrrd"]
        );
    }

    #[test]
    fn timeline_period_and_frame_at() {
        let f = |x: u8| Volume::new([1, 1, 1], Voxels::U8(vec![x])).unwrap();
        let ms = Duration::from_millis;
        let r = Replay::from_frames(
            vec![f(0), f(1), f(2)],
            Some(vec![ms(0), ms(30), ms(80)]),
            "t",
        )
        .unwrap();
        assert_eq!(r.period(), Some(ms(120)));
        for (at_ms, looped, want) in [
            (29, true, 0),
            (85, true, 2),
            (125, true, 0),
            (500, false, 2),
        ] {
            assert_eq!(
                r.frame_at(ms(at_ms), looped).unwrap().voxels,
                Voxels::U8(vec![want]),
                "{at_ms} ms, looped {looped}"
            );
        }
        assert_eq!(r.frame(4).voxels, Voxels::U8(vec![1]));
        let s = r.timeline(true).unwrap();
        s.validate().unwrap();
        let ticks: Vec<f64> = super::super::Pacer::new(s, Duration::ZERO, 0)
            .take(6)
            .map(|t| t.nominal.as_secs_f64())
            .collect();
        let want = [0.0, 0.03, 0.08, 0.12, 0.15, 0.2];
        assert!(
            ticks.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-9),
            "{ticks:?}"
        );
        assert!(Replay::from_frames(vec![f(0), f(1)], Some(vec![ms(5), ms(1)]), "x").is_err());
        assert!(Replay::from_frames(vec![], None, "x").is_err());
    }
}
