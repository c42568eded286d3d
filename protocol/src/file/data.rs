//! Reading a file's data as its [`Layout`] describes it: the header bytes (bounded), then the
//! samples from the attached data or the detached data files, through the encoding, frame by
//! frame, and the intensity rule that turns them into [`Volume`]s.

use std::fs::File;
use std::io::{BufRead, BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use super::error::{FileError, FileErrorKind};
use super::sample::{self, SampleType};
use super::{
    DataEncoding, FileFormat, FileLimits, FrameSelect, Layout, ReadOptions, Source, VolumeFile,
};
use crate::Volume;

/// Reads the header: NRRD up to the blank line (or the end of a detached header), MetaImage up
/// to and including the `ElementDataFile` line (and a `LIST` of files after it). At most
/// `max_header_bytes`; the reader is left at the first data byte.
pub(crate) fn read_header_bytes(
    r: &mut dyn Source,
    format: FileFormat,
    limits: &FileLimits,
) -> Result<Vec<u8>, FileErrorKind> {
    let mut out = Vec::new();
    let mut line = Vec::new();
    let mut in_list = false;
    loop {
        line.clear();
        let room = limits.max_header_bytes.saturating_sub(out.len() as u64);
        let n = r
            .take(room + 1)
            .read_until(b'\n', &mut line)
            .map_err(FileErrorKind::Io)?;
        limits.check_header_bytes(out.len() as u64 + n as u64)?;
        if n == 0 {
            return Ok(out);
        }
        let text = trim_eol(&line);
        match format {
            FileFormat::Nrrd => {
                if text.is_empty() && !out.is_empty() {
                    return Ok(out);
                }
            }
            FileFormat::MetaImage => {
                if !in_list && let Some(rest) = strip_key(text, b"ElementDataFile") {
                    out.extend_from_slice(&line);
                    if !rest.eq_ignore_ascii_case(b"LIST")
                        && !starts_with_ignore_case(rest, b"LIST ")
                    {
                        return Ok(out);
                    }
                    in_list = true;
                    continue;
                }
            }
        }
        out.extend_from_slice(&line);
    }
}

fn trim_eol(line: &[u8]) -> &[u8] {
    let mut l = line;
    while let [rest @ .., b'\n' | b'\r'] = l {
        l = rest;
    }
    l
}

fn starts_with_ignore_case(s: &[u8], p: &[u8]) -> bool {
    s.len() >= p.len() && s[..p.len()].eq_ignore_ascii_case(p)
}

/// The value of a `Key = value` line when its key is `key` (any case), trimmed.
fn strip_key<'a>(line: &'a [u8], key: &[u8]) -> Option<&'a [u8]> {
    let eq = line.iter().position(|&b| b == b'=')?;
    if !line[..eq].trim_ascii().eq_ignore_ascii_case(key) {
        return None;
    }
    Some(line[eq + 1..].trim_ascii())
}

/// Decodes the data a layout describes into a [`VolumeFile`].
pub(crate) fn decode(
    layout: Layout,
    attached: Box<dyn Source>,
    header_path: &Path,
    base: Option<&Path>,
    opts: &ReadOptions,
) -> Result<VolumeFile, FileError> {
    let frame_bytes = layout
        .check(&opts.limits)
        .map_err(|k| FileError::new(header_path, k))?;
    if let FrameSelect::One(k) = opts.frames
        && k >= layout.frames
    {
        return Err(FileError::new(
            header_path,
            FileErrorKind::NoSuchFrame {
                index: k,
                frames: layout.frames,
            },
        ));
    }
    let wanted = |f: u64| match opts.frames {
        FrameSelect::All => true,
        FrameSelect::One(k) => f == k,
    };
    let big = layout.big_endian && layout.encoding != DataEncoding::Ascii;
    let need_range = sample::needs_range(layout.sample, opts.window, layout.file_window);
    let mut data = DataReader::new(&layout, attached, header_path, base, frame_bytes)?;
    let mut range = None;
    let mut kept: Vec<(u64, Vec<u8>)> = Vec::new();
    if layout.interleaved && layout.frames > 1 {
        // Frame index fastest: every frame needs the whole data.
        let total = frame_bytes * layout.frames;
        let mut all = Vec::new();
        data.read_into(&mut all, total)?;
        if need_range {
            range = sample::stored_range(layout.sample, &all, big);
        }
        let size = layout.sample.size();
        let step = size * layout.frames as usize;
        for f in (0..layout.frames).filter(|&f| wanted(f)) {
            let off = f as usize * size;
            let mut one = Vec::with_capacity(frame_bytes as usize);
            for v in all.chunks_exact(step) {
                one.extend_from_slice(&v[off..off + size]);
            }
            kept.push((f, one));
        }
    } else {
        for f in 0..layout.frames {
            if !need_range && !wanted(f) {
                data.skip(frame_bytes)?;
                continue;
            }
            let mut buf = Vec::new();
            data.read_into(&mut buf, frame_bytes)?;
            if need_range {
                range = sample::merge_range(range, sample::stored_range(layout.sample, &buf, big));
            }
            if wanted(f) {
                kept.push((f, buf));
            }
            if !need_range && matches!(opts.frames, FrameSelect::One(k) if f >= k) {
                break;
            }
        }
    }
    let mapping = sample::choose(layout.sample, opts.window, layout.file_window, range);
    let mut frames = Vec::with_capacity(kept.len());
    let mut indices = Vec::with_capacity(kept.len());
    for (f, raw) in kept {
        let i = f as usize;
        let timestamp_us = match (&layout.timestamps_us, &layout.times_s) {
            (Some(t), _) => t[i],
            (None, Some(t)) if t[i].is_finite() && t[i] >= 0.0 && t[i] < 1.8e13 => {
                (t[i] * 1e6).round() as u64
            }
            _ => 0,
        };
        let v = Volume {
            stream: layout.stream.clone(),
            sequence: layout.sequences.as_ref().map_or(f, |s| s[i]),
            timestamp_us,
            dims: layout.dims,
            spacing: layout.spacing,
            transform: layout.transform,
            frame: layout.frame,
            acoustic: layout.acoustic,
            voxels: sample::to_voxels(&mapping, raw, big),
        };
        v.validate()
            .map_err(|e| FileError::new(header_path, FileErrorKind::Volume(e)))?;
        frames.push(v);
        indices.push(f);
    }
    Ok(VolumeFile {
        format: layout.format,
        frames,
        indices,
        frame_count: layout.frames,
        is_sequence: layout.is_sequence,
        times_s: layout.times_s.clone(),
        mapping,
    })
}

/// The concatenated data of every source (the attached data, or each data file), each source
/// holding the same share of the samples.
struct DataReader<'a> {
    layout: &'a Layout,
    attached: Option<Box<dyn Source>>,
    header_path: &'a Path,
    base: Option<&'a Path>,
    next_file: usize,
    current: Option<(PathBuf, Box<dyn Read + 'a>)>,
    /// Bytes still to come from the current source.
    left_in_source: u64,
    per_source: u64,
}

impl<'a> DataReader<'a> {
    fn new(
        layout: &'a Layout,
        attached: Box<dyn Source>,
        header_path: &'a Path,
        base: Option<&'a Path>,
        frame_bytes: u64,
    ) -> Result<DataReader<'a>, FileError> {
        let sources = layout.data_files.len().max(1) as u64;
        Ok(DataReader {
            layout,
            attached: Some(attached),
            header_path,
            base,
            next_file: 0,
            current: None,
            left_in_source: 0,
            per_source: frame_bytes * layout.frames / sources,
        })
    }

    /// Opens the next source; false when there is none.
    fn open_next(&mut self) -> Result<bool, FileError> {
        let (path, r): (PathBuf, Box<dyn Source>) = if self.layout.data_files.is_empty() {
            match self.attached.take() {
                Some(r) => (self.header_path.to_path_buf(), r),
                None => return Ok(false),
            }
        } else {
            let Some(name) = self.layout.data_files.get(self.next_file) else {
                return Ok(false);
            };
            self.next_file += 1;
            let p = Path::new(name);
            let path = if p.is_absolute() {
                p.to_path_buf()
            } else {
                match self.base {
                    Some(b) => b.join(p),
                    None => {
                        return Err(FileError::new(
                            self.header_path,
                            super::error::field(
                                "data file",
                                format!(
                                    "{name:?} is a detached data file, and a header read from memory has no folder to find it in"
                                ),
                            ),
                        ));
                    }
                }
            };
            let f = File::open(&path).map_err(|e| FileError::io(&path, e))?;
            (path, Box::new(BufReader::new(f)))
        };
        let reader =
            prepare(r, self.layout, self.per_source).map_err(|k| FileError::new(&path, k))?;
        self.current = Some((path, reader));
        self.left_in_source = self.per_source;
        Ok(true)
    }

    /// Appends exactly `n` bytes to `out` (growing it as the data arrives for compressed and
    /// text encodings; at once for raw data, whose presence `prepare` has checked).
    fn read_into(&mut self, out: &mut Vec<u8>, n: u64) -> Result<(), FileError> {
        if self.layout.encoding == DataEncoding::Raw {
            out.reserve_exact(n as usize);
        } else {
            out.reserve(n.min(1 << 20) as usize);
        }
        self.pump(n, |r, want| {
            r.take(want).read_to_end(out).map(|got| got as u64)
        })
    }

    /// Reads and drops `n` bytes.
    fn skip(&mut self, n: u64) -> Result<(), FileError> {
        self.pump(n, |r, want| {
            std::io::copy(&mut r.take(want), &mut std::io::sink())
        })
    }

    /// Moves `n` bytes out of the data sources, opening the next when one is used up:
    /// `take(reader, want)` takes at most `want` bytes and says how many it took; fewer than
    /// `want` is a truncated source.
    fn pump(
        &mut self,
        mut n: u64,
        mut take: impl FnMut(&mut (dyn Read + 'a), u64) -> std::io::Result<u64>,
    ) -> Result<(), FileError> {
        while n > 0 {
            if self.left_in_source == 0 || self.current.is_none() {
                self.current = None;
                if !self.open_next()? {
                    return Err(self.truncated(n));
                }
            }
            let want = n.min(self.left_in_source);
            let (path, r) = self.current.as_mut().expect("opened above");
            let got = take(r.as_mut(), want).map_err(|e| data_error(path, self.layout, e))?;
            if got < want {
                return Err(FileError::new(
                    path.clone(),
                    FileErrorKind::Truncated {
                        expected: self.per_source,
                        got: self.per_source - self.left_in_source + got,
                    },
                ));
            }
            self.left_in_source -= got;
            n -= got;
        }
        Ok(())
    }

    fn truncated(&self, missing: u64) -> FileError {
        let total = self.per_source * self.layout.data_files.len().max(1) as u64;
        FileError::new(
            self.header_path,
            FileErrorKind::Truncated {
                expected: total,
                got: total.saturating_sub(missing),
            },
        )
    }
}

fn data_error(path: &Path, layout: &Layout, e: std::io::Error) -> FileError {
    let kind = match e.kind() {
        std::io::ErrorKind::InvalidData | std::io::ErrorKind::InvalidInput => {
            FileErrorKind::Decode {
                encoding: layout.encoding.name(),
                problem: e.to_string(),
            }
        }
        std::io::ErrorKind::UnexpectedEof => FileErrorKind::Decode {
            encoding: layout.encoding.name(),
            problem: format!("the stream ends early ({e})"),
        },
        _ => FileErrorKind::Io(e),
    };
    FileError::new(path, kind)
}

/// Skips the line and byte skips of one source, checks that raw data is all there, and wraps
/// the decoder of the encoding.
fn prepare<'a>(
    mut r: Box<dyn Source>,
    layout: &Layout,
    per_source: u64,
) -> Result<Box<dyn Read + 'a>, FileErrorKind> {
    for _ in 0..layout.line_skip {
        if !skip_line(&mut r)? {
            break;
        }
    }
    let io = FileErrorKind::Io;
    match layout.encoding {
        DataEncoding::Raw | DataEncoding::Ascii | DataEncoding::Hex => {
            if layout.byte_skip == -1 {
                let end = r.seek(SeekFrom::End(0)).map_err(io)?;
                if end < per_source {
                    return Err(FileErrorKind::Truncated {
                        expected: per_source,
                        got: end,
                    });
                }
                r.seek(SeekFrom::Start(end - per_source)).map_err(io)?;
            } else if layout.byte_skip > 0 {
                r.seek(SeekFrom::Current(layout.byte_skip)).map_err(io)?;
            }
        }
        DataEncoding::Gzip | DataEncoding::Zlib => {}
    }
    Ok(match layout.encoding {
        DataEncoding::Raw => {
            let pos = r.stream_position().map_err(io)?;
            let end = r.seek(SeekFrom::End(0)).map_err(io)?;
            r.seek(SeekFrom::Start(pos)).map_err(io)?;
            let have = end.saturating_sub(pos);
            if have < per_source {
                return Err(FileErrorKind::Truncated {
                    expected: per_source,
                    got: have,
                });
            }
            Box::new(r)
        }
        DataEncoding::Gzip => {
            skip_decoded(Box::new(flate2::bufread::MultiGzDecoder::new(r)), layout)?
        }
        DataEncoding::Zlib => skip_decoded(Box::new(flate2::bufread::ZlibDecoder::new(r)), layout)?,
        DataEncoding::Ascii => Box::new(TextSamples::new(r, layout.sample, false)),
        DataEncoding::Hex => Box::new(TextSamples::new(r, layout.sample, true)),
    })
}

/// For compressed data the byte skip counts decompressed bytes (as Teem and pynrrd do).
fn skip_decoded<'a>(
    mut d: Box<dyn Read + 'a>,
    layout: &Layout,
) -> Result<Box<dyn Read + 'a>, FileErrorKind> {
    if layout.byte_skip > 0 {
        let want = layout.byte_skip as u64;
        let got = std::io::copy(&mut (&mut d).take(want), &mut std::io::sink()).map_err(|e| {
            FileErrorKind::Decode {
                encoding: layout.encoding.name(),
                problem: e.to_string(),
            }
        })?;
        if got < want {
            return Err(FileErrorKind::Truncated {
                expected: want,
                got,
            });
        }
    }
    Ok(d)
}

/// Skips one line; false at the end of the file.
fn skip_line(r: &mut dyn Source) -> Result<bool, FileErrorKind> {
    loop {
        let buf = r.fill_buf().map_err(FileErrorKind::Io)?;
        if buf.is_empty() {
            return Ok(false);
        }
        match buf.iter().position(|&b| b == b'\n') {
            Some(i) => {
                r.consume(i + 1);
                return Ok(true);
            }
            None => {
                let n = buf.len();
                r.consume(n);
            }
        }
    }
}

/// Longest token of ASCII data: a number never needs more.
const MAX_TOKEN: usize = 64;

/// ASCII data (numbers separated by white space or commas) as little-endian sample bytes, or
/// hex data (two hex digits per byte, white space ignored) as the bytes they spell.
struct TextSamples<R> {
    r: R,
    sample: SampleType,
    hex: bool,
    out: Vec<u8>,
    pos: usize,
    token: Vec<u8>,
}

impl<R: BufRead> TextSamples<R> {
    fn new(r: R, sample: SampleType, hex: bool) -> Self {
        TextSamples {
            r,
            sample,
            hex,
            out: Vec::new(),
            pos: 0,
            token: Vec::new(),
        }
    }

    /// Fills `out` with the next chunk; false at the end of the data.
    fn refill(&mut self) -> std::io::Result<bool> {
        self.out.clear();
        self.pos = 0;
        while self.out.len() < 4096 {
            if self.hex {
                let mut pair = [0u8; 2];
                let mut n = 0;
                while n < 2 {
                    match self.next_byte()? {
                        None if n == 0 => return Ok(!self.out.is_empty()),
                        None => return Err(bad("hex data ends in the middle of a byte")),
                        Some(b) if b.is_ascii_whitespace() => {}
                        Some(b) => {
                            pair[n] = b;
                            n += 1;
                        }
                    }
                }
                let s = std::str::from_utf8(&pair).map_err(|_| bad("hex data is not text"))?;
                let b = u8::from_str_radix(s, 16)
                    .map_err(|_| bad(format!("{s:?} is not two hex digits")))?;
                self.out.push(b);
            } else {
                if !self.next_token()? {
                    return Ok(!self.out.is_empty());
                }
                let t =
                    std::str::from_utf8(&self.token).map_err(|_| bad("ASCII data is not text"))?;
                encode_number(t, self.sample, &mut self.out)?;
            }
        }
        Ok(true)
    }

    fn next_byte(&mut self) -> std::io::Result<Option<u8>> {
        let buf = self.r.fill_buf()?;
        let Some(&b) = buf.first() else {
            return Ok(None);
        };
        self.r.consume(1);
        Ok(Some(b))
    }

    fn next_token(&mut self) -> std::io::Result<bool> {
        self.token.clear();
        loop {
            match self.next_byte()? {
                None => return Ok(!self.token.is_empty()),
                Some(b) if b.is_ascii_whitespace() || b == b',' => {
                    if !self.token.is_empty() {
                        return Ok(true);
                    }
                }
                Some(b) => {
                    if self.token.len() >= MAX_TOKEN {
                        return Err(bad(format!("a number longer than {MAX_TOKEN} characters")));
                    }
                    self.token.push(b);
                }
            }
        }
    }
}

fn bad(msg: impl Into<String>) -> std::io::Error {
    std::io::Error::new(std::io::ErrorKind::InvalidData, msg.into())
}

fn encode_number(t: &str, s: SampleType, out: &mut Vec<u8>) -> std::io::Result<()> {
    let not = |e: &dyn std::fmt::Display| bad(format!("{t:?} is not a {} ({e})", s.name()));
    macro_rules! int {
        ($ty:ty) => {
            out.extend_from_slice(&t.parse::<$ty>().map_err(|e| not(&e))?.to_le_bytes())
        };
    }
    match s {
        SampleType::I8 => int!(i8),
        SampleType::U8 => int!(u8),
        SampleType::I16 => int!(i16),
        SampleType::U16 => int!(u16),
        SampleType::I32 => int!(i32),
        SampleType::U32 => int!(u32),
        SampleType::I64 => int!(i64),
        SampleType::U64 => int!(u64),
        SampleType::F32 => int!(f32),
        SampleType::F64 => int!(f64),
    }
    Ok(())
}

impl<R: BufRead> Read for TextSamples<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        if self.pos == self.out.len() && !self.refill()? {
            return Ok(0);
        }
        let n = buf.len().min(self.out.len() - self.pos);
        buf[..n].copy_from_slice(&self.out[self.pos..self.pos + n]);
        self.pos += n;
        Ok(n)
    }
}
