//! Volume files: NRRD (3D Slicer, Teem, pynrrd) and MetaImage (ITK, ITK-SNAP, SimpleITK), read
//! and written, 3D volumes and 4D sequences.
//!
//! This module owns the file formats and the rule that brings a file's stored scalar type to
//! the product's voxel types ([`sample`]): everything that reads or writes a volume file — the
//! renderer's CLI, the simulator's replay and `generate`/`record`, the server's recorder — goes
//! through it.
//!
//! Reading is bounded: the header is read up to [`FileLimits::max_header_bytes`]; every axis,
//! the frame count, the number of data files and the declared data size are checked against
//! [`FileLimits`] before anything is allocated for them, and raw data must be present in the
//! file (its length is checked) before its buffer is allocated. Compressed and text data are
//! read as they decode, never past the declared size. A bad file is a [`FileError`] naming the
//! file, the field and the allowed values; never a panic.
//!
//! - [`nrrd`]: attached and detached headers, raw / gzip / ASCII / hex encodings, every scalar
//!   type, both endiannesses, `space` / `space directions` / `space origin`, 4D with a `list`
//!   or `time` axis first or last, Slicer's sequence fields; writing 3D and `.seq.nrrd`, raw or
//!   gzip, and [`nrrd::SequenceAppender`] (a sequence that grows frame by frame and is readable
//!   at every moment).
//! - [`metaimage`]: `.mha`, `.mhd` + data file, `MET_CHAR` … `MET_DOUBLE`, `ElementSpacing`,
//!   `Offset`, `TransformMatrix`, `CompressedData`, 3D and 4D.

mod data;
mod error;
pub mod metaimage;
pub mod nrrd;
pub mod sample;

use std::borrow::Borrow;
use std::fs::File;
use std::io::{BufRead, BufReader, Cursor, Seek, Write};
use std::path::{Path, PathBuf};

use crate::{AcousticGeometry, CoordinateFrame, Volume};

pub use error::{FileError, FileErrorKind};
pub use sample::{Intensity, IntensityMapping, SampleType, Window, WindowSource};

/// Default largest header: 1 MiB (room for the timestamps of ~50 000 frames).
pub const DEFAULT_MAX_HEADER_BYTES: u64 = 1 << 20;
/// Default largest axis of a volume in a file: 4096 voxels.
pub const DEFAULT_MAX_FILE_AXIS: u32 = 4096;
/// Default largest number of frames in one file (or folder of files): 10 000.
pub const DEFAULT_MAX_FRAMES: u64 = 10_000;
/// Default largest declared data size of one file, all frames, as stored: 4 GiB.
pub const DEFAULT_MAX_DATA_BYTES: u64 = 4 << 30;
/// Default largest number of detached data files one header may list: 10 000.
pub const DEFAULT_MAX_DATA_FILES: u64 = 10_000;

/// Bounds on what reading a file may cost. Construct with `FileLimits::default()` and override
/// fields with struct-update syntax.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FileLimits {
    /// Largest header (bytes), including a detached header's list of data files.
    pub max_header_bytes: u64,
    /// Largest size of any spatial axis (voxels).
    pub max_axis: u32,
    /// Largest number of frames (the 4th axis).
    pub max_frames: u64,
    /// Largest declared data size (bytes as stored, every frame): the most a read allocates
    /// for samples.
    pub max_data_bytes: u64,
    /// Largest number of detached data files (`data file: LIST`, `ElementDataFile = LIST`).
    pub max_data_files: u64,
}

impl FileLimits {
    /// A header of `n` bytes is within [`FileLimits::max_header_bytes`].
    pub(crate) fn check_header_bytes(&self, n: u64) -> Result<(), FileErrorKind> {
        over(
            "header size (bytes)",
            n,
            self.max_header_bytes,
            "FileLimits::max_header_bytes",
        )
    }

    /// Spatial axis `axis` (0 = x, 1 = y, 2 = z) of `n` voxels is within
    /// [`FileLimits::max_axis`].
    pub(crate) fn check_axis(&self, axis: usize, n: u64) -> Result<(), FileErrorKind> {
        const AXES: [&str; 3] = ["x axis size", "y axis size", "z axis size"];
        over(
            AXES[axis],
            n,
            u64::from(self.max_axis),
            "FileLimits::max_axis",
        )
    }

    /// `n` frames are within [`FileLimits::max_frames`].
    pub(crate) fn check_frames(&self, n: u64) -> Result<(), FileErrorKind> {
        over("frame count", n, self.max_frames, "FileLimits::max_frames")
    }

    /// A data size (`what`) of `n` bytes is within [`FileLimits::max_data_bytes`].
    pub(crate) fn check_data_bytes(&self, what: &'static str, n: u64) -> Result<(), FileErrorKind> {
        over(what, n, self.max_data_bytes, "FileLimits::max_data_bytes")
    }

    /// `n` data files are within [`FileLimits::max_data_files`].
    pub(crate) fn check_data_files(&self, n: u64) -> Result<(), FileErrorKind> {
        over(
            "number of data files",
            n,
            self.max_data_files,
            "FileLimits::max_data_files",
        )
    }

    /// One line of a header's list of data files: a name is added to `list` within
    /// [`FileLimits::max_data_files`]; a blank line is not, and returns `false`.
    pub(crate) fn list_data_file(
        &self,
        list: &mut Vec<String>,
        line: &str,
    ) -> Result<bool, FileErrorKind> {
        let name = line.trim();
        if name.is_empty() {
            return Ok(false);
        }
        self.check_data_files(list.len() as u64 + 1)?;
        list.push(name.to_owned());
        Ok(true)
    }
}

/// `value` over `limit` is [`FileErrorKind::Limit`], naming the setting (`flag`) that raises it.
fn over(
    what: &'static str,
    value: u64,
    limit: u64,
    flag: &'static str,
) -> Result<(), FileErrorKind> {
    if value <= limit {
        return Ok(());
    }
    Err(FileErrorKind::Limit {
        what,
        value,
        limit,
        flag,
    })
}

impl Default for FileLimits {
    fn default() -> Self {
        FileLimits {
            max_header_bytes: DEFAULT_MAX_HEADER_BYTES,
            max_axis: DEFAULT_MAX_FILE_AXIS,
            max_frames: DEFAULT_MAX_FRAMES,
            max_data_bytes: DEFAULT_MAX_DATA_BYTES,
            max_data_files: DEFAULT_MAX_DATA_FILES,
        }
    }
}

/// The two formats.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum FileFormat {
    Nrrd,
    MetaImage,
}

impl FileFormat {
    pub const fn name(self) -> &'static str {
        match self {
            FileFormat::Nrrd => "NRRD",
            FileFormat::MetaImage => "MetaImage",
        }
    }

    /// The format and whether the header is detached, from a file name's extension
    /// (`.nrrd`, `.nhdr`, `.mha`, `.mhd`, any case).
    pub fn from_extension(path: &Path) -> Option<(FileFormat, bool)> {
        let ext = path.extension()?.to_str()?.to_ascii_lowercase();
        match ext.as_str() {
            "nrrd" => Some((FileFormat::Nrrd, false)),
            "nhdr" => Some((FileFormat::Nrrd, true)),
            "mha" => Some((FileFormat::MetaImage, false)),
            "mhd" => Some((FileFormat::MetaImage, true)),
            _ => None,
        }
    }

    /// The format from a file's first bytes: the NRRD magic, or a first line that is a
    /// MetaImage `Key = Value` field.
    pub fn sniff(first: &[u8]) -> Option<FileFormat> {
        if first.starts_with(b"NRRD") {
            return Some(FileFormat::Nrrd);
        }
        let line = first.split(|&b| b == b'\n').next().unwrap_or_default();
        let line = std::str::from_utf8(line).ok()?;
        let (key, _) = line.split_once('=')?;
        metaimage::is_header_key(key.trim()).then_some(FileFormat::MetaImage)
    }
}

impl std::fmt::Display for FileFormat {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Which frames of a file to decode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum FrameSelect {
    #[default]
    All,
    /// One frame (0-based) of a 4D file; frame 0 is the volume of a 3D file.
    One(u64),
}

/// How to read.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ReadOptions {
    pub limits: FileLimits,
    /// A window that overrides the rule of [`sample`] for every stored type.
    pub window: Option<Window>,
    pub frames: FrameSelect,
}

/// What a file held.
#[derive(Debug, Clone, PartialEq)]
pub struct VolumeFile {
    pub format: FileFormat,
    /// The decoded frames (all, or the one selected), in file order.
    pub frames: Vec<Volume>,
    /// Their index in the file.
    pub indices: Vec<u64>,
    /// Frames in the file.
    pub frame_count: u64,
    /// Whether the file is 4D (a sequence), even with one frame.
    pub is_sequence: bool,
    /// Acquisition time of every frame of the file in seconds, when the file has a time axis
    /// (Slicer's `axis N index values` on a time axis, MetaImage's 4th axis); None otherwise.
    pub times_s: Option<Vec<f64>>,
    /// How the stored samples became voxels.
    pub mapping: IntensityMapping,
}

/// Reads a NRRD or MetaImage file (the format from its first bytes).
pub fn read(path: impl AsRef<Path>, opts: &ReadOptions) -> Result<VolumeFile, FileError> {
    let path = path.as_ref();
    let f = File::open(path).map_err(|e| FileError::io(path, e))?;
    let mut r = BufReader::new(f);
    let first = r.fill_buf().map_err(|e| FileError::io(path, e))?.to_vec();
    let format = FileFormat::sniff(&first).ok_or_else(|| {
        FileError::new(
            path,
            FileErrorKind::UnknownFormat {
                start: String::from_utf8_lossy(&first[..first.len().min(16)]).into_owned(),
            },
        )
    })?;
    let base = path.parent().map(Path::to_path_buf).unwrap_or_default();
    read_from(format, Box::new(r), path, Some(&base), opts)
}

/// Reads a file held in memory (attached data only: a detached data file is an error, there
/// is no folder to look in). `name` labels errors.
pub fn read_bytes(bytes: &[u8], name: &str, opts: &ReadOptions) -> Result<VolumeFile, FileError> {
    let format = FileFormat::sniff(bytes).ok_or_else(|| {
        FileError::new(
            name,
            FileErrorKind::UnknownFormat {
                start: String::from_utf8_lossy(&bytes[..bytes.len().min(16)]).into_owned(),
            },
        )
    })?;
    read_from(
        format,
        Box::new(Cursor::new(bytes.to_vec())),
        Path::new(name),
        None,
        opts,
    )
}

/// A seekable buffered reader (a file, or bytes in memory).
pub(crate) trait Source: BufRead + Seek {}
impl<T: BufRead + Seek> Source for T {}

fn read_from(
    format: FileFormat,
    mut r: Box<dyn Source>,
    path: &Path,
    base: Option<&Path>,
    opts: &ReadOptions,
) -> Result<VolumeFile, FileError> {
    let err = |kind| FileError::new(path, kind);
    let header = data::read_header_bytes(&mut r, format, &opts.limits).map_err(err)?;
    let layout = match format {
        FileFormat::Nrrd => nrrd::parse_header(&header, &opts.limits)
            .and_then(|h| h.layout(&opts.limits))
            .map_err(err)?,
        FileFormat::MetaImage => metaimage::parse_header(&header, &opts.limits)
            .and_then(|h| h.layout(&opts.limits))
            .map_err(err)?,
    };
    data::decode(layout, r, path, base, opts)
}

/// How to write.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct WriteOptions {
    pub encoding: Encoding,
}

/// Data encoding when writing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Encoding {
    #[default]
    Raw,
    /// NRRD `gzip`; MetaImage `CompressedData = True` (zlib).
    Gzip,
}

impl std::str::FromStr for Encoding {
    type Err = String;
    fn from_str(s: &str) -> Result<Encoding, String> {
        match s {
            "raw" => Ok(Encoding::Raw),
            "gzip" => Ok(Encoding::Gzip),
            _ => Err(format!("encoding {s:?}: allowed raw, gzip")),
        }
    }
}

/// Writes one volume as a 3D file; the format from the extension (`.nrrd`, `.nhdr`, `.mha`,
/// `.mhd`). The file appears whole or not at all (written under a temporary name, renamed).
pub fn write_volume(
    path: impl AsRef<Path>,
    v: &Volume,
    opts: &WriteOptions,
) -> Result<(), FileError> {
    write_frames(path.as_ref(), std::slice::from_ref(v), false, opts)
}

/// Writes frames sharing one grid as a 4D sequence (`.seq.nrrd` is what Slicer opens as a
/// sequence; `.mha` / `.mhd` as a 4D image).
pub fn write_sequence(
    path: impl AsRef<Path>,
    frames: &[Volume],
    opts: &WriteOptions,
) -> Result<(), FileError> {
    write_frames(path.as_ref(), frames, true, opts)
}

/// Encodes frames sharing one grid (owned or shared: `&[Volume]`, `&[Arc<Volume>]`) as an
/// attached 4D file in memory: a `.seq.nrrd` (what
/// Slicer opens as a sequence; `FileFormat::Nrrd`) or a 4D `.mha` (`FileFormat::MetaImage`),
/// exactly the bytes [`write_sequence`] writes to such a path. For answers that are not files
/// (an HTTP download). `name` labels errors.
pub fn encode_sequence<V: Borrow<Volume>>(
    frames: &[V],
    format: FileFormat,
    opts: &WriteOptions,
    name: &str,
) -> Result<Vec<u8>, FileError> {
    let path = Path::new(name);
    check_frames(frames).map_err(|kind| FileError::new(path, kind))?;
    let mut data = Vec::new();
    let compressed = encode_data(frames, format, opts.encoding, &mut data)
        .map_err(|e| FileError::io(path, e))?;
    let header = header_text(frames, format, true, opts, compressed, None);
    let mut out = Vec::with_capacity(header.len() + data.len());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(&data);
    Ok(out)
}

/// The header of `frames` in `format`; `data_name` is the detached data file, if any.
fn header_text<V: Borrow<Volume>>(
    frames: &[V],
    format: FileFormat,
    sequence: bool,
    opts: &WriteOptions,
    compressed: u64,
    data_name: Option<&str>,
) -> String {
    match format {
        FileFormat::Nrrd => nrrd::header_text(frames, sequence, opts.encoding, data_name),
        FileFormat::MetaImage => {
            metaimage::header_text(frames, sequence, opts.encoding, compressed, data_name)
        }
    }
}

fn write_frames(
    path: &Path,
    frames: &[Volume],
    sequence: bool,
    opts: &WriteOptions,
) -> Result<(), FileError> {
    let err = |kind| FileError::new(path, kind);
    let (format, detached) = FileFormat::from_extension(path).ok_or_else(|| {
        err(FileErrorKind::Unwritable(
            "this extension: allowed .nrrd, .nhdr, .mha, .mhd".into(),
        ))
    })?;
    check_frames(frames).map_err(err)?;
    let data_name = if detached {
        let stem = path.file_stem().and_then(|s| s.to_str()).ok_or_else(|| {
            err(FileErrorKind::Unwritable(
                "a file name that is not UTF-8".into(),
            ))
        })?;
        let ext = match (format, opts.encoding) {
            (FileFormat::Nrrd, Encoding::Raw) | (FileFormat::MetaImage, Encoding::Raw) => "raw",
            (FileFormat::Nrrd, Encoding::Gzip) => "raw.gz",
            (FileFormat::MetaImage, Encoding::Gzip) => "zraw",
        };
        Some(format!("{stem}.{ext}"))
    } else {
        None
    };
    let mut data = Vec::new();
    let compressed = encode_data(frames, format, opts.encoding, &mut data)
        .map_err(|e| FileError::io(path, e))?;
    let header = header_text(
        frames,
        format,
        sequence,
        opts,
        compressed,
        data_name.as_deref(),
    );
    match &data_name {
        Some(name) => {
            let dir = path.parent().unwrap_or(Path::new(""));
            write_atomic(&dir.join(name), &[&data])?;
            write_atomic(path, &[header.as_bytes()])
        }
        None => write_atomic(path, &[header.as_bytes(), &data]),
    }
}

/// Every frame valid, all sharing the first frame's grid, geometry and type.
pub(crate) fn check_frames<V: Borrow<Volume>>(frames: &[V]) -> Result<(), FileErrorKind> {
    let first = frames.first().ok_or(FileErrorKind::EmptySequence)?.borrow();
    for (index, f) in frames.iter().map(Borrow::borrow).enumerate() {
        f.validate()?;
        let what = if f.dims != first.dims {
            "dimensions"
        } else if f.scalar_type() != first.scalar_type() {
            "scalar type"
        } else if f.spacing != first.spacing || f.transform != first.transform {
            "geometry"
        } else if f.frame != first.frame {
            "coordinate frame"
        } else {
            continue;
        };
        return Err(FileErrorKind::MixedFrames { index, what });
    }
    Ok(())
}

/// The data section of a file: frames one after the other, little-endian, raw or compressed.
/// Returns the compressed size (MetaImage writes it into its header).
fn encode_data<V: Borrow<Volume>>(
    frames: &[V],
    format: FileFormat,
    encoding: Encoding,
    out: &mut Vec<u8>,
) -> std::io::Result<u64> {
    match encoding {
        Encoding::Raw => {
            for f in frames {
                sample::extend_voxel_bytes(out, &f.borrow().voxels);
            }
        }
        Encoding::Gzip => {
            let level = flate2::Compression::default();
            match format {
                FileFormat::Nrrd => {
                    let mut e = flate2::write::GzEncoder::new(std::mem::take(out), level);
                    write_voxel_bytes(frames, &mut e)?;
                    *out = e.finish()?;
                }
                FileFormat::MetaImage => {
                    let mut e = flate2::write::ZlibEncoder::new(std::mem::take(out), level);
                    write_voxel_bytes(frames, &mut e)?;
                    *out = e.finish()?;
                }
            }
        }
    }
    Ok(out.len() as u64)
}

/// Writes the voxels of `frames` to `w` (a compressor), one frame's little-endian bytes at a
/// time.
fn write_voxel_bytes<V: Borrow<Volume>>(frames: &[V], w: &mut impl Write) -> std::io::Result<()> {
    let mut raw = Vec::new();
    for f in frames {
        raw.clear();
        sample::extend_voxel_bytes(&mut raw, &f.borrow().voxels);
        w.write_all(&raw)?;
    }
    Ok(())
}

/// Writes `parts` to `path` through a temporary file in the same folder, flushed to disk and
/// renamed over `path`: a reader sees the old file or the whole new one.
pub(crate) fn write_atomic(path: &Path, parts: &[&[u8]]) -> Result<(), FileError> {
    let tmp = temp_name(path);
    let io = |e| FileError::io(path, e);
    let result = (|| {
        let mut f = File::create(&tmp)?;
        for p in parts {
            f.write_all(p)?;
        }
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(io)
}

/// `dir/.name.tmp-PID`: hidden, and never a name this module reads.
pub(crate) fn temp_name(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("volume");
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// A format-neutral description of a file's data, what the two header parsers produce.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Layout {
    pub format: FileFormat,
    pub sample: SampleType,
    pub dims: [u32; 3],
    pub frames: u64,
    /// Whether the file is 4D.
    pub is_sequence: bool,
    /// Frame index fastest (NRRD with the list axis first): frames interleaved voxel by voxel.
    pub interleaved: bool,
    pub big_endian: bool,
    pub encoding: DataEncoding,
    /// Data files named by a detached header, in order (empty: attached data).
    pub data_files: Vec<String>,
    pub line_skip: u64,
    /// Bytes skipped before the data of each data file (after decompression for compressed
    /// encodings); -1: the data is at the end of the file (raw only).
    pub byte_skip: i64,
    pub spacing: [f32; 3],
    pub transform: [[f32; 4]; 4],
    pub frame: CoordinateFrame,
    /// Per-frame times from the file, seconds.
    pub times_s: Option<Vec<f64>>,
    /// Exact per-frame timestamps (our own files), µs since the epoch.
    pub timestamps_us: Option<Vec<u64>>,
    pub sequences: Option<Vec<u64>>,
    pub stream: String,
    pub acoustic: Option<AcousticGeometry>,
    pub file_window: Option<Window>,
}

/// How the data bytes are encoded in the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum DataEncoding {
    Raw,
    Gzip,
    Zlib,
    Ascii,
    Hex,
}

impl DataEncoding {
    pub const fn name(self) -> &'static str {
        match self {
            DataEncoding::Raw => "raw",
            DataEncoding::Gzip => "gzip",
            DataEncoding::Zlib => "zlib",
            DataEncoding::Ascii => "ASCII",
            DataEncoding::Hex => "hex",
        }
    }
}

impl Layout {
    /// Checks the declared sizes against the limits; returns the bytes of one frame.
    pub fn check(&self, limits: &FileLimits) -> Result<u64, FileErrorKind> {
        for (a, &d) in self.dims.iter().enumerate() {
            if d == 0 {
                return Err(error::field(
                    "sizes",
                    format!("axis {a} has size 0: every axis needs at least one sample"),
                ));
            }
            limits.check_axis(a, u64::from(d))?;
        }
        if self.frames == 0 {
            return Err(error::field("sizes", "the frame axis has size 0"));
        }
        limits.check_frames(self.frames)?;
        let frame_bytes = self
            .dims
            .iter()
            .map(|&d| u64::from(d))
            .product::<u64>()
            .saturating_mul(self.sample.size() as u64);
        let total = frame_bytes.saturating_mul(self.frames);
        limits.check_data_bytes("declared data size (bytes)", total)?;
        let files = self.data_files.len() as u64;
        limits.check_data_files(files)?;
        let samples = total / self.sample.size() as u64;
        if files > 1 && !samples.is_multiple_of(files) {
            return Err(error::field(
                "data file",
                format!(
                    "{files} data files cannot share {samples} samples equally: each file holds the same number of samples"
                ),
            ));
        }
        if self.byte_skip < -1 {
            return Err(error::field(
                "byte skip",
                format!(
                    "{} is not allowed: -1 (data at the end) or ≥ 0",
                    self.byte_skip
                ),
            ));
        }
        // A negative skip (-1: the data is the file's last bytes) skips nothing up front.
        if self.byte_skip > 0 {
            limits.check_data_bytes("byte skip", self.byte_skip as u64)?;
        }
        if self.byte_skip == -1 && self.encoding != DataEncoding::Raw {
            return Err(error::field(
                "byte skip",
                format!(
                    "-1 (data at the end of the file) needs raw encoding, not {}",
                    self.encoding.name()
                ),
            ));
        }
        for (name, list) in [
            ("time values", self.times_s.as_ref().map(Vec::len)),
            ("timestamps", self.timestamps_us.as_ref().map(Vec::len)),
            ("sequence numbers", self.sequences.as_ref().map(Vec::len)),
        ] {
            if let Some(n) = list
                && n as u64 != self.frames
            {
                return Err(error::field(
                    name,
                    format!("{n} values for {} frames", self.frames),
                ));
            }
        }
        Ok(frame_bytes)
    }
}
