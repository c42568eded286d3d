//! NRRD (`.nrrd`, `.nhdr` + data file): the header parser, its reading into a [`Layout`], the
//! writer, and [`SequenceAppender`].
//!
//! Read: magics `NRRD0001`–`NRRD0005`; field names in any case, with or without their spaces
//! (`data file` / `datafile`); every `type` spelling of the format; `encoding` raw, gzip,
//! ASCII (`txt`, `text`, `ascii`) and hex; `endian`; `space` (RAS, LPS, LAS — converted to
//! RAS —, `scanner-xyz` and the `3D-…-handed` spaces taken as RAS) or `space dimension: 3`;
//! `space directions` (orthogonal, any scale: anisotropic and oblique grids), `space origin`,
//! else `spacings` and `axis mins`; 4D files whose frame axis (`kinds` `list`, `time` or
//! another non-spatial kind of size 1, else the axis whose direction is `none`, else the last)
//! is the first (frames interleaved) or the last axis; `data file` as one name, `LIST`, or a
//! `%d` pattern with min, max, step; `line skip`, `byte skip` (-1 for raw data at the end);
//! `min` / `max` as the file's intensity window; Slicer's `axis N index values` (times when the
//! axis is a time axis: kind `time`, a label containing "time", or a time unit; `ms`, `us` and
//! `min` units are scaled to seconds) and our `echo4d …` keys.
//!
//! Written: what 3D Slicer writes for a volume and a sequence (`.seq.nrrd`, list axis last,
//! `DataNodeClassName`, `axis 3 index type/values` in seconds), raw or gzip, little-endian.

use std::fs::{File, OpenOptions};
use std::io::{Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use super::error::{
    FileError, FileErrorKind, axis_sizes, clip, dimension, field, header_str, missing, rotation,
};
use super::sample::{self, SampleType, Window};
use super::{DataEncoding, Encoding, FileFormat, FileLimits, Layout};
use crate::{AcousticGeometry, CoordinateFrame, IDENTITY_TRANSFORM, ScalarType, Volume};

/// Longest accepted NRRD dimension (Teem's `NRRD_DIM_MAX`).
pub const MAX_DIMENSION: usize = 16;

/// A parsed NRRD header: the fields (names normalised: lower case, no spaces) and key/value
/// pairs in file order, and a detached header's list of data files.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct NrrdHeader {
    /// The format version from the magic (1–5).
    pub version: u8,
    pub fields: Vec<(String, String)>,
    pub keys: Vec<(String, String)>,
    /// File names after `data file: LIST`.
    pub data_file_list: Vec<String>,
}

const TYPES: &str = "int8 (signed char), uint8 (uchar, unsigned char), int16 (short), uint16 (ushort), int32 (int), uint32 (uint), int64 (longlong), uint64 (ulonglong), float, double";

/// Parses the header text (magic to the blank line, or to the end of a detached header).
pub fn parse_header(bytes: &[u8], limits: &FileLimits) -> Result<NrrdHeader, FileErrorKind> {
    let text = header_str(bytes, limits)?;
    let mut lines = text.lines();
    let magic = lines.next().unwrap_or("").trim_end();
    let version = match magic.strip_prefix("NRRD000") {
        Some(d) if d.len() == 1 && ("1"..="5").contains(&d) => d.as_bytes()[0] - b'0',
        _ => {
            return Err(FileErrorKind::Header(format!(
                "magic {:?}: allowed NRRD0001 to NRRD0005",
                magic.chars().take(24).collect::<String>()
            )));
        }
    };
    let mut h = NrrdHeader {
        version,
        ..NrrdHeader::default()
    };
    let mut in_list = false;
    let mut seen = std::collections::HashSet::new();
    for line in lines {
        if in_list {
            // The list runs to the blank line that ends the header.
            if !limits.list_data_file(&mut h.data_file_list, line)? {
                break;
            }
            continue;
        }
        if line.is_empty() {
            break;
        }
        if line.starts_with('#') {
            continue;
        }
        if let Some((k, v)) = line.split_once(":=") {
            if k.is_empty() {
                return Err(FileErrorKind::Header(format!(
                    "line {:?}: a key/value pair needs a key",
                    clip(line)
                )));
            }
            h.keys.push((unescape(k), unescape(v)));
            continue;
        }
        let Some((name, value)) = line.split_once(": ") else {
            return Err(FileErrorKind::Header(format!(
                "line {:?} is neither `field: value`, `key:=value` nor a # comment",
                clip(line)
            )));
        };
        let norm: String = name
            .chars()
            .filter(|c| *c != ' ')
            .map(|c| c.to_ascii_lowercase())
            .collect();
        if !seen.insert(norm.clone()) {
            return Err(field(name, "appears twice: each field is given once"));
        }
        if norm == "datafile" && value.split_whitespace().next() == Some("LIST") {
            in_list = true;
        }
        h.fields.push((norm, value.trim().to_owned()));
    }
    Ok(h)
}

/// Key/value escapes of the format: `\n` and `\\`.
fn unescape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    let mut it = s.chars();
    while let Some(c) = it.next() {
        if c == '\\' {
            match it.next() {
                Some('n') => out.push('\n'),
                Some('\\') => out.push('\\'),
                Some(o) => {
                    out.push('\\');
                    out.push(o);
                }
                None => out.push('\\'),
            }
        } else {
            out.push(c);
        }
    }
    out
}

fn escape(s: &str) -> String {
    s.replace('\\', "\\\\").replace('\n', "\\n")
}

/// What a parsed space means for our frames: the frame, and a sign per world axis that turns
/// the file's coordinates into that frame's.
fn parse_space(v: &str) -> Result<(CoordinateFrame, [f64; 3]), FileErrorKind> {
    let s = v.trim().to_ascii_lowercase();
    Ok(match s.as_str() {
        "right-anterior-superior" | "ras" => (CoordinateFrame::Ras, [1.0, 1.0, 1.0]),
        "left-posterior-superior" | "lps" => (CoordinateFrame::Lps, [1.0, 1.0, 1.0]),
        "left-anterior-superior" | "las" => (CoordinateFrame::Ras, [-1.0, 1.0, 1.0]),
        "scanner-xyz" | "3d-right-handed" | "3d-left-handed" => {
            (CoordinateFrame::Ras, [1.0, 1.0, 1.0])
        }
        _ => {
            return Err(field(
                "space",
                format!(
                    "{v:?}: allowed right-anterior-superior (RAS), left-posterior-superior (LPS), left-anterior-superior (LAS), scanner-xyz, 3D-right-handed, 3D-left-handed (spaces with a time axis are not read)"
                ),
            ));
        }
    })
}

fn parse_type(v: &str) -> Result<SampleType, FileErrorKind> {
    let t = v.trim();
    Ok(match t {
        "signed char" | "int8" | "int8_t" => SampleType::I8,
        "uchar" | "unsigned char" | "uint8" | "uint8_t" => SampleType::U8,
        "short" | "short int" | "signed short" | "signed short int" | "int16" | "int16_t" => {
            SampleType::I16
        }
        "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => {
            SampleType::U16
        }
        "int" | "signed int" | "int32" | "int32_t" => SampleType::I32,
        "uint" | "unsigned int" | "uint32" | "uint32_t" => SampleType::U32,
        "longlong"
        | "long long"
        | "long long int"
        | "signed long long"
        | "signed long long int"
        | "int64"
        | "int64_t" => SampleType::I64,
        "ulonglong" | "unsigned long long" | "unsigned long long int" | "uint64" | "uint64_t" => {
            SampleType::U64
        }
        "float" => SampleType::F32,
        "double" => SampleType::F64,
        "block" => {
            return Err(field(
                "type",
                format!("\"block\" (opaque blocks) holds no scalars; allowed: {TYPES}"),
            ));
        }
        _ => {
            return Err(field(
                "type",
                format!("{t:?} is not a NRRD type; allowed: {TYPES}"),
            ));
        }
    })
}

/// `(a,b,c)` → three finite numbers.
fn parse_vector(name: &str, s: &str) -> Result<[f64; 3], FileErrorKind> {
    let s = s.trim();
    let inner = s
        .strip_prefix('(')
        .and_then(|s| s.strip_suffix(')'))
        .ok_or_else(|| field(name, format!("{:?} is not a vector (x,y,z)", clip(s))))?;
    let v: Vec<f64> = inner
        .split(',')
        .map(|c| c.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| field(name, format!("{:?}: {e}", clip(s))))?;
    match v.as_slice() {
        [a, b, c] if v.iter().all(|x| x.is_finite()) => Ok([*a, *b, *c]),
        _ => Err(field(
            name,
            format!(
                "{:?} needs three finite components (space dimension 3)",
                clip(s)
            ),
        )),
    }
}

/// A `space directions` value: one `(x,y,z)` or `none` per axis.
fn parse_directions(s: &str) -> Result<Vec<Option<[f64; 3]>>, FileErrorKind> {
    let mut out = Vec::new();
    let mut rest = s.trim();
    while !rest.is_empty() {
        if out.len() > MAX_DIMENSION {
            return Err(field("space directions", "more vectors than axes"));
        }
        if let Some(r) = rest.strip_prefix("none") {
            out.push(None);
            rest = r.trim_start();
        } else if rest.starts_with('(') {
            let end = rest
                .find(')')
                .ok_or_else(|| field("space directions", "a vector is not closed with ')'"))?;
            out.push(Some(parse_vector("space directions", &rest[..=end])?));
            rest = rest[end + 1..].trim_start();
        } else {
            return Err(field(
                "space directions",
                format!(
                    "unexpected {:?}: allowed (x,y,z) or none per axis",
                    clip(rest)
                ),
            ));
        }
    }
    Ok(out)
}

/// Where a header puts its voxels: the patient frame, the spacing (mm) and the index-to-world
/// transform.
struct Placement {
    frame: CoordinateFrame,
    spacing: [f32; 3],
    transform: [[f32; 4]; 4],
}

/// `n` entries of a per-axis field `name` for a header of dimension `dim`.
fn entries_per_axis(name: &str, n: usize, dim: usize) -> Result<(), FileErrorKind> {
    if n == dim {
        Ok(())
    } else {
        Err(field(name, format!("{n} entries for dimension {dim}")))
    }
}

/// The frame axis of a 4D file (`None` for 3D): the one axis whose kind is not spatial, else
/// the one without a direction, else the last; only the first or the last may be it.
fn frame_axis(
    dim: usize,
    kinds: &[String],
    directions: &[Option<[f64; 3]>],
    sizes: &[u64],
) -> Result<Option<usize>, FileErrorKind> {
    let spatial_kind = |k: &str| matches!(k, "domain" | "space" | "???" | "none");
    if dim == 3 {
        return Ok(None);
    }
    let by_kind: Vec<usize> = (0..4)
        .filter(|&i| kinds.get(i).is_some_and(|k| !spatial_kind(k)))
        .collect();
    let by_dir: Vec<usize> = (0..4)
        .filter(|&i| directions.get(i).is_some_and(Option::is_none))
        .collect();
    let axis = if !kinds.is_empty() {
        match by_kind.as_slice() {
            [a] => *a,
            [] if by_dir.len() == 1 => by_dir[0],
            [] => 3,
            _ => {
                return Err(field(
                    "kinds",
                    format!(
                        "{:?}: a 4D file has three spatial axes (domain, space) and one frame axis",
                        kinds.join(" ")
                    ),
                ));
            }
        }
    } else if by_dir.len() == 1 {
        by_dir[0]
    } else {
        3
    };
    if axis != 0 && axis != 3 {
        return Err(field(
            "kinds",
            format!("the frame axis is axis {axis}: allowed the first (0) or the last (3)"),
        ));
    }
    if let Some(k) = kinds.get(axis) {
        let frames_kind = matches!(k.as_str(), "list" | "time" | "point" | "stub" | "scalar");
        if !frames_kind && sizes[axis] > 1 {
            return Err(field(
                "kinds",
                format!(
                    "axis {axis} is {k:?} of size {}: voxels with several components are not read; allowed: one scalar per voxel, the 4th axis a list or time of frames",
                    sizes[axis]
                ),
            ));
        }
    }
    Ok(Some(axis))
}

/// Per-axis quoted strings (`labels`, `units`): `"a" "b c" ""`.
fn parse_quoted(name: &str, s: &str) -> Result<Vec<String>, FileErrorKind> {
    let mut out = Vec::new();
    let mut it = s.trim().chars().peekable();
    while let Some(c) = it.next() {
        if c.is_whitespace() {
            continue;
        }
        if c != '"' {
            return Err(field(name, "each entry is a string in double quotes"));
        }
        let mut cur = String::new();
        loop {
            match it.next() {
                Some('\\') => {
                    if let Some(n) = it.next() {
                        cur.push(n);
                    }
                }
                Some('"') => break,
                Some(c) => cur.push(c),
                None => return Err(field(name, "a string is not closed with '\"'")),
            }
        }
        out.push(cur);
        if out.len() > MAX_DIMENSION {
            return Err(field(name, "more entries than axes"));
        }
    }
    Ok(out)
}

fn numbers(name: &str, s: &str) -> Result<Vec<f64>, FileErrorKind> {
    s.split_whitespace()
        .map(|x| {
            x.parse::<f64>()
                .map_err(|e| field(name, format!("{:?} is not a number ({e})", clip(x))))
        })
        .collect()
}

impl NrrdHeader {
    fn get(&self, norm: &str) -> Option<&str> {
        self.fields
            .iter()
            .find(|(n, _)| n == norm)
            .map(|(_, v)| v.as_str())
    }

    /// The value of a field the header must have; `why` says why, in the error.
    fn require(&self, field: &'static str, why: &str) -> Result<&str, FileErrorKind> {
        self.get(field).ok_or_else(|| missing(field, why))
    }

    /// The value of key `k`.
    pub fn key(&self, k: &str) -> Option<&str> {
        self.keys
            .iter()
            .rev()
            .find(|(kk, _)| kk == k)
            .map(|(_, v)| v.as_str())
    }

    /// The header's layout: geometry, frames, data location, checked for consistency (the
    /// sizes against the limits are checked when the data is read).
    pub(crate) fn layout(&self, limits: &FileLimits) -> Result<Layout, FileErrorKind> {
        let sample = parse_type(self.require("type", "every NRRD header names its scalar type")?)?;
        let dim_s = self.require("dimension", "every NRRD header gives its dimension")?;
        let dim = dimension("dimension", dim_s)?;
        let sizes_s = self.require("sizes", "every NRRD header gives the size of each axis")?;
        let sizes = axis_sizes("sizes", sizes_s, dim, "dimension")?;
        let per_axis = |name: &str, n: usize| entries_per_axis(name, n, dim);
        let kinds: Vec<String> = match self.get("kinds") {
            Some(k) => {
                let k: Vec<String> = k.split_whitespace().map(str::to_ascii_lowercase).collect();
                per_axis("kinds", k.len())?;
                k
            }
            None => Vec::new(),
        };
        let directions = match self.get("spacedirections") {
            Some(d) => {
                let d = parse_directions(d)?;
                per_axis("space directions", d.len())?;
                d
            }
            None => Vec::new(),
        };
        let frame_axis = frame_axis(dim, &kinds, &directions, &sizes)?;
        let spatial: [usize; 3] = match frame_axis {
            Some(0) => [1, 2, 3],
            _ => [0, 1, 2],
        };
        let mut dims = [0u32; 3];
        for (a, &ax) in spatial.iter().enumerate() {
            let n = sizes[ax];
            if n == 0 {
                return Err(field("sizes", format!("axis {ax} has size 0")));
            }
            limits.check_axis(a, n)?;
            dims[a] = n as u32;
        }
        let frames = frame_axis.map_or(1, |a| sizes[a]);
        // Before the per-frame times are built.
        limits.check_frames(frames)?;
        let big_endian = self.big_endian()?;
        let encoding = self.encoding()?;
        if sample.size() > 1
            && self.get("endian").is_none()
            && matches!(
                encoding,
                DataEncoding::Raw | DataEncoding::Gzip | DataEncoding::Hex
            )
        {
            return Err(missing(
                "endian",
                &format!(
                    "{} samples in {} encoding need a byte order: little or big",
                    sample,
                    encoding.name()
                ),
            ));
        }
        let int = |name: &str, norm: &str| -> Result<i64, FileErrorKind> {
            match self.get(norm) {
                None => Ok(0),
                Some(v) => v
                    .parse::<i64>()
                    .map_err(|_| field(name, format!("{v:?} is not a whole number"))),
            }
        };
        let line_skip = int("line skip", "lineskip")?;
        if line_skip < 0 {
            return Err(field("line skip", format!("{line_skip}: allowed ≥ 0")));
        }
        let byte_skip = int("byte skip", "byteskip")?;
        let data_files = self.data_files(limits)?;
        let Placement {
            frame,
            spacing,
            transform,
        } = self.geometry(&directions, spatial, frame_axis, dim)?;
        // Frames: times and our keys.
        let times_s = match frame_axis {
            Some(a) => self.frame_times(a, &kinds, frames)?,
            None => None,
        };
        let sequences = self.per_frame("echo4d sequence")?;
        let timestamps_us = self.per_frame("echo4d timestamp_us")?;
        let acoustic = self.acoustic()?;
        let file_window = self.window()?;
        Ok(Layout {
            format: FileFormat::Nrrd,
            sample,
            dims,
            frames,
            is_sequence: dim == 4,
            interleaved: frame_axis == Some(0),
            big_endian,
            encoding,
            data_files,
            line_skip: line_skip as u64,
            byte_skip,
            spacing,
            transform,
            frame,
            times_s,
            timestamps_us,
            sequences,
            stream: self.key("echo4d stream").unwrap_or("").to_owned(),
            acoustic,
            file_window,
        })
    }

    /// `endian`: big-endian samples (little when the header does not say).
    fn big_endian(&self) -> Result<bool, FileErrorKind> {
        Ok(match self.get("endian") {
            Some("little") => false,
            Some("big") => true,
            Some(e) => return Err(field("endian", format!("{e:?}: allowed little, big"))),
            None => false,
        })
    }

    /// `encoding`, which every header must name.
    fn encoding(&self) -> Result<DataEncoding, FileErrorKind> {
        Ok(match self.get("encoding") {
            None => {
                return Err(missing(
                    "encoding",
                    "every NRRD header names its data encoding",
                ));
            }
            Some(e) => match e.to_ascii_lowercase().as_str() {
                "raw" => DataEncoding::Raw,
                "gz" | "gzip" => DataEncoding::Gzip,
                "txt" | "text" | "ascii" => DataEncoding::Ascii,
                "hex" => DataEncoding::Hex,
                _ => {
                    return Err(field(
                        "encoding",
                        format!(
                            "{e:?}: allowed raw, gzip (gz), ascii (txt, text), hex (bzip2 and zrl are not read)"
                        ),
                    ));
                }
            },
        })
    }

    /// Orientation and position: the frame of the `space`, the spacing (the lengths of the
    /// spatial axes' `space directions`, else `spacings`) and the index-to-world transform
    /// (the directions' rotation and the `space origin`, else `axis mins`), in the frame's
    /// own axes.
    fn geometry(
        &self,
        directions: &[Option<[f64; 3]>],
        spatial: [usize; 3],
        frame_axis: Option<usize>,
        dim: usize,
    ) -> Result<Placement, FileErrorKind> {
        let per_axis = |name: &str, n: usize| entries_per_axis(name, n, dim);
        let (frame, sign) = match self.get("space") {
            Some(s) => parse_space(s)?,
            None => {
                if let Some(sd) = self.get("spacedimension")
                    && sd.trim() != "3"
                {
                    return Err(field("space dimension", format!("{sd}: allowed 3")));
                }
                (CoordinateFrame::Ras, [1.0; 3])
            }
        };
        let mut transform = IDENTITY_TRANSFORM;
        let mut spacing = [1.0f32; 3];
        let mut origin = [0.0f64; 3];
        if !directions.is_empty() {
            if let Some(fa) = frame_axis
                && directions[fa].is_some()
            {
                return Err(field(
                    "space directions",
                    format!("the frame axis {fa} has a direction: allowed none"),
                ));
            }
            let mut cols = [[0.0f64; 3]; 3];
            for (a, &ax) in spatial.iter().enumerate() {
                let d = directions[ax].ok_or_else(|| {
                    field(
                        "space directions",
                        format!("spatial axis {ax} is none: each spatial axis needs (x,y,z)"),
                    )
                })?;
                let d = [d[0] * sign[0], d[1] * sign[1], d[2] * sign[2]];
                let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                if !(n > 0.0 && n.is_finite() && (n as f32).is_normal()) {
                    return Err(field(
                        "space directions",
                        format!("axis {ax} has length {n}: each direction needs a positive length"),
                    ));
                }
                spacing[a] = n as f32;
                cols[a] = [d[0] / n, d[1] / n, d[2] / n];
            }
            let rot = rotation("space directions", &cols, spatial)?;
            for (t, r) in transform.iter_mut().zip(rot) {
                t[..3].copy_from_slice(&r);
            }
        } else if let Some(s) = self.get("spacings") {
            let s = numbers_or_nan("spacings", s)?;
            per_axis("spacings", s.len())?;
            for (a, &ax) in spatial.iter().enumerate() {
                if s[ax].is_finite() && s[ax] > 0.0 {
                    spacing[a] = s[ax] as f32;
                }
            }
        }
        if let Some(o) = self.get("spaceorigin") {
            let o = parse_vector("space origin", o)?;
            origin = [o[0] * sign[0], o[1] * sign[1], o[2] * sign[2]];
        } else if directions.is_empty()
            && let Some(m) = self.get("axismins")
        {
            let m = numbers_or_nan("axis mins", m)?;
            per_axis("axis mins", m.len())?;
            for (a, &ax) in spatial.iter().enumerate() {
                if m[ax].is_finite() {
                    origin[a] = m[ax];
                }
            }
        }
        for r in 0..3 {
            transform[r][3] = origin[r] as f32;
        }
        if transform.iter().flatten().any(|v| !v.is_finite()) {
            return Err(field(
                "space origin",
                "the origin does not fit 32-bit floats",
            ));
        }
        Ok(Placement {
            frame,
            spacing,
            transform,
        })
    }

    /// Key `k` of our own: one whole number per frame.
    fn per_frame(&self, k: &str) -> Result<Option<Vec<u64>>, FileErrorKind> {
        self.key(k)
            .map(|s| {
                s.split_whitespace()
                    .map(|x| x.parse::<u64>())
                    .collect::<Result<Vec<u64>, _>>()
                    .map_err(|_| field(k, "whole numbers ≥ 0, one per frame"))
            })
            .transpose()
    }

    /// Our key `echo4d acoustic`: the sector the volume was scanned in.
    fn acoustic(&self) -> Result<Option<AcousticGeometry>, FileErrorKind> {
        Ok(match self.key("echo4d acoustic") {
            Some(s) => {
                let v = numbers("echo4d acoustic", s)?;
                match v.as_slice() {
                    &[az, el, d0, d1, x, y, z] => Some(AcousticGeometry::from_fields(
                        [az, el, d0, d1, x, y, z].map(|v| v as f32),
                    )),
                    _ => {
                        return Err(field(
                            "echo4d acoustic",
                            "7 numbers: azimuth, elevation (rad), depth min, max (mm), apex x y z (mm)",
                        ));
                    }
                }
            }
            None => None,
        })
    }

    /// `min` and `max`: the sample window the file declares (both, or none).
    fn window(&self) -> Result<Option<Window>, FileErrorKind> {
        Ok(match (self.get("min"), self.get("max")) {
            (Some(lo), Some(hi)) => {
                let p = |n: &str, v: &str| {
                    v.parse::<f64>()
                        .map_err(|_| field(n, format!("{v:?} is not a number")))
                };
                Window::new(p("min", lo)?, p("max", hi)?).ok()
            }
            _ => None,
        })
    }

    /// The detached data files, in order (empty for attached data).
    fn data_files(&self, limits: &FileLimits) -> Result<Vec<String>, FileErrorKind> {
        let Some(v) = self.get("datafile") else {
            return Ok(Vec::new());
        };
        let parts: Vec<&str> = v.split_whitespace().collect();
        if parts.first() == Some(&"LIST") {
            if self.data_file_list.is_empty() {
                return Err(field("data file", "LIST is followed by no file names"));
            }
            return Ok(self.data_file_list.clone());
        }
        if parts.len() >= 4 && v.contains('%') {
            // `data file: <format> <min> <max> <step> [<subdim>]`.
            let (min, step, count) = pattern_range("data file", &parts, limits)?;
            let pattern = Pattern::parse(parts[0])?;
            return Ok((0..count)
                .map(|i| pattern.render(i128::from(min) + i128::from(i) * i128::from(step)))
                .collect());
        }
        Ok(vec![v.to_owned()])
    }

    /// Frame times in seconds from Slicer's `axis N index values` (on a time axis) or the
    /// axis spacing.
    fn frame_times(
        &self,
        axis: usize,
        kinds: &[String],
        frames: u64,
    ) -> Result<Option<Vec<f64>>, FileErrorKind> {
        let labels = match self.get("labels") {
            Some(l) => parse_quoted("labels", l)?,
            None => Vec::new(),
        };
        let units = match self.get("units") {
            Some(u) => parse_quoted("units", u)?,
            None => Vec::new(),
        };
        let unit = units
            .get(axis)
            .filter(|u| !u.is_empty())
            .cloned()
            .or_else(|| {
                self.key(&format!("axis {axis} index unit"))
                    .map(str::to_owned)
            })
            .or_else(|| self.key(&format!("axis {axis} unit")).map(str::to_owned));
        let scale = unit.as_deref().and_then(time_unit_scale);
        let is_time = kinds.get(axis).is_some_and(|k| k == "time")
            || labels
                .get(axis)
                .is_some_and(|l| l.to_ascii_lowercase().contains("time"))
            || scale.is_some()
            || self
                .key(&format!("axis {axis} quantity"))
                .is_some_and(|q| q.eq_ignore_ascii_case("time"));
        if !is_time {
            return Ok(None);
        }
        let scale = scale.unwrap_or(1.0);
        let key = format!("axis {axis} index values");
        if let Some(values) = self.key(&key) {
            if self
                .key(&format!("axis {axis} index type"))
                .is_some_and(|t| t.trim().eq_ignore_ascii_case("text"))
            {
                return Ok(None);
            }
            let v = numbers(&key, values)?;
            if v.len() as u64 != frames {
                return Err(field(
                    &key,
                    format!("{} values for {frames} frames", v.len()),
                ));
            }
            if v.iter().any(|t| !t.is_finite()) {
                return Err(field(&key, "every time must be a finite number"));
            }
            return Ok(Some(v.into_iter().map(|t| t * scale).collect()));
        }
        if let Some(s) = self.get("spacings") {
            let s = numbers_or_nan("spacings", s)?;
            if let Some(&dt) = s.get(axis)
                && dt.is_finite()
                && dt > 0.0
            {
                let t0 = self
                    .get("axismins")
                    .and_then(|m| numbers_or_nan("axis mins", m).ok())
                    .and_then(|m| m.get(axis).copied())
                    .filter(|t| t.is_finite())
                    .unwrap_or(0.0);
                return Ok(Some(
                    (0..frames).map(|k| (t0 + k as f64 * dt) * scale).collect(),
                ));
            }
        }
        Ok(None)
    }
}

fn numbers_or_nan(name: &str, s: &str) -> Result<Vec<f64>, FileErrorKind> {
    s.split_whitespace()
        .map(|x| {
            if x.eq_ignore_ascii_case("nan") {
                Ok(f64::NAN)
            } else {
                x.parse::<f64>()
                    .map_err(|e| field(name, format!("{:?} is not a number ({e})", clip(x))))
            }
        })
        .collect()
}

/// Seconds per unit for the time units files use.
fn time_unit_scale(u: &str) -> Option<f64> {
    match u.trim().to_ascii_lowercase().as_str() {
        "s" | "sec" | "secs" | "second" | "seconds" => Some(1.0),
        "ms" | "msec" | "millisecond" | "milliseconds" => Some(1e-3),
        "us" | "µs" | "usec" | "microsecond" | "microseconds" => Some(1e-6),
        "min" | "minute" | "minutes" => Some(60.0),
        _ => None,
    }
}

/// The numbers of a data-file name pattern, `parts[1..4]` = `min max step` (whole numbers, the
/// step going from min to max): `(min, step, count)`, the count checked against the data-file
/// limit. `key` names the header field in the errors.
pub(crate) fn pattern_range(
    key: &str,
    parts: &[&str],
    limits: &FileLimits,
) -> Result<(i64, i64, u64), FileErrorKind> {
    let p = |s: &str| {
        s.parse::<i64>()
            .map_err(|_| field(key, format!("{s:?}: min, max and step are whole numbers")))
    };
    let (min, max, step) = (p(parts[1])?, p(parts[2])?, p(parts[3])?);
    let count = pattern_count(min, max, step).ok_or_else(|| {
        field(
            key,
            format!("min {min}, max {max}, step {step}: the step must go from min to max"),
        )
    })?;
    limits.check_data_files(count)?;
    Ok((min, step, count))
}

/// How many names `min, min + step, …` up to `max` gives (None: a zero step or one pointing
/// away from `max`). Computed wide: no overflow for any i64 inputs.
fn pattern_count(min: i64, max: i64, step: i64) -> Option<u64> {
    let span = i128::from(max) - i128::from(min);
    if step == 0 || span.signum() * i128::from(step.signum()) < 0 {
        return None;
    }
    // More than u64 names saturate: the data-file limit refuses them by count.
    Some(
        u64::try_from(span.unsigned_abs() / i128::from(step).unsigned_abs() + 1)
            .unwrap_or(u64::MAX),
    )
}

/// A `data file` name pattern with one `%d` (`%i`, `%u`; optional `0` flag and width).
#[derive(Debug)]
struct Pattern {
    prefix: String,
    suffix: String,
    zero: bool,
    width: usize,
}

impl Pattern {
    fn parse(p: &str) -> Result<Pattern, FileErrorKind> {
        let bad = || {
            field(
                "data file",
                format!(
                    "{:?}: the pattern needs exactly one %d (as %d, %03d, %5d)",
                    clip(p)
                ),
            )
        };
        let i = p.find('%').ok_or_else(bad)?;
        let rest = &p[i + 1..];
        let digits: String = rest.chars().take_while(char::is_ascii_digit).collect();
        let conv = rest[digits.len()..].chars().next().ok_or_else(bad)?;
        if !matches!(conv, 'd' | 'i' | 'u') {
            return Err(bad());
        }
        let suffix = &rest[digits.len() + 1..];
        if suffix.contains('%') || p[..i].contains('%') {
            return Err(bad());
        }
        let width: usize = if digits.is_empty() {
            0
        } else {
            digits.parse().map_err(|_| bad())?
        };
        if width > 32 {
            return Err(bad());
        }
        Ok(Pattern {
            prefix: p[..i].to_owned(),
            suffix: suffix.to_owned(),
            zero: digits.starts_with('0'),
            width,
        })
    }

    fn render(&self, n: i128) -> String {
        let num = if self.zero {
            format!("{n:0w$}", w = self.width)
        } else {
            format!("{n:w$}", w = self.width)
        };
        format!("{}{num}{}", self.prefix, self.suffix)
    }
}

/// What a header describes, independent of holding the voxels (the appender keeps no frames).
#[derive(Debug, Clone)]
pub(crate) struct HeaderInfo<'a> {
    pub scalar: ScalarType,
    pub dims: [u32; 3],
    pub spacing: [f32; 3],
    pub transform: [[f32; 4]; 4],
    pub frame: CoordinateFrame,
    pub stream: &'a str,
    pub acoustic: Option<AcousticGeometry>,
    pub timestamps_us: &'a [u64],
    pub sequences: &'a [u64],
    pub sequence: bool,
    pub encoding: Encoding,
    pub data_file: Option<&'a str>,
}

fn space_name(f: CoordinateFrame) -> &'static str {
    match f {
        CoordinateFrame::Ras => "right-anterior-superior",
        CoordinateFrame::Lps => "left-posterior-superior",
    }
}

/// The header of frames that [`super::check_frames`] accepted.
pub(crate) fn header_text<V: std::borrow::Borrow<Volume>>(
    frames: &[V],
    sequence: bool,
    encoding: Encoding,
    data_file: Option<&str>,
) -> String {
    let first = frames[0].borrow();
    let ts: Vec<u64> = frames.iter().map(|f| f.borrow().timestamp_us).collect();
    let seq: Vec<u64> = frames.iter().map(|f| f.borrow().sequence).collect();
    render(&HeaderInfo {
        scalar: first.scalar_type(),
        dims: first.dims,
        spacing: first.spacing,
        transform: first.transform,
        frame: first.frame,
        stream: &first.stream,
        acoustic: first.acoustic,
        timestamps_us: &ts,
        sequences: &seq,
        sequence,
        encoding,
        data_file,
    })
}

fn join<T: std::fmt::Display>(v: &[T]) -> String {
    v.iter()
        .map(ToString::to_string)
        .collect::<Vec<_>>()
        .join(" ")
}

pub(crate) fn render(h: &HeaderInfo<'_>) -> String {
    use std::fmt::Write as _;
    let mut s = String::new();
    let t = &h.transform;
    let [nx, ny, nz] = h.dims;
    let dirs: Vec<String> = (0..3)
        .map(|a| {
            let sp = h.spacing[a];
            format!("({},{},{})", t[0][a] * sp, t[1][a] * sp, t[2][a] * sp)
        })
        .collect();
    let n = h.timestamps_us.len();
    // Writing to a String cannot fail.
    let _ = writeln!(s, "NRRD0004");
    let _ = writeln!(s, "# Complete NRRD file format specification at:");
    let _ = writeln!(s, "# http://teem.sourceforge.net/nrrd/format.html");
    let _ = writeln!(s, "# written by echo4d");
    let _ = writeln!(s, "type: {}", SampleType::of(h.scalar).name());
    let _ = writeln!(s, "dimension: {}", if h.sequence { 4 } else { 3 });
    let _ = writeln!(s, "space: {}", space_name(h.frame));
    if h.sequence {
        let _ = writeln!(s, "sizes: {nx} {ny} {nz} {n}");
        let _ = writeln!(s, "space directions: {} none", dirs.join(" "));
        let _ = writeln!(s, "kinds: domain domain domain list");
        let _ = writeln!(s, "labels: \"\" \"\" \"\" \"time\"");
        let _ = writeln!(s, "units: \"\" \"\" \"\" \"s\"");
    } else {
        let _ = writeln!(s, "sizes: {nx} {ny} {nz}");
        let _ = writeln!(s, "space directions: {}", dirs.join(" "));
        let _ = writeln!(s, "kinds: domain domain domain");
    }
    let _ = writeln!(s, "endian: little");
    let _ = writeln!(
        s,
        "encoding: {}",
        match h.encoding {
            Encoding::Raw => "raw",
            Encoding::Gzip => "gzip",
        }
    );
    let _ = writeln!(s, "space origin: ({},{},{})", t[0][3], t[1][3], t[2][3]);
    if let Some(d) = h.data_file {
        let _ = writeln!(s, "data file: {d}");
    }
    if h.sequence {
        let _ = writeln!(s, "DataNodeClassName:=vtkMRMLScalarVolumeNode");
        let _ = writeln!(s, "axis 3 index type:=numeric");
        let times: Vec<String> = h
            .timestamps_us
            .iter()
            .map(|&t| format!("{:.6}", t as f64 / 1e6))
            .collect();
        let _ = writeln!(s, "axis 3 index values:={}", times.join(" "));
        let _ = writeln!(s, "echo4d sequence:={}", join(h.sequences));
    } else {
        let _ = writeln!(s, "echo4d sequence:={}", join(h.sequences));
        let _ = writeln!(s, "echo4d timestamp_us:={}", join(h.timestamps_us));
    }
    if !h.stream.is_empty() {
        let _ = writeln!(s, "echo4d stream:={}", escape(h.stream));
    }
    if let Some(g) = &h.acoustic {
        let _ = writeln!(s, "echo4d acoustic:={}", join(&g.fields()));
    }
    let _ = writeln!(s);
    s
}

/// A `.seq.nrrd` that grows one frame at a time and is readable at every moment: a detached
/// header (`X.seq.nrrd`, with `data file: X.seq.raw`) and its raw data file.
///
/// Each [`append`](SequenceAppender::append) writes the frame at the end of the data file
/// (flushed to disk with `sync` on), then writes the new header under a temporary name,
/// flushes it and renames it over the old one (then flushes the folder). So at every moment the
/// header on disk describes frames that are all on disk; a crash during an append leaves at
/// most that frame's bytes after the described data, which readers that read the declared
/// size (this module, Teem / 3D Slicer, ITK) ignore, and [`trim_data_file`] removes for
/// readers that refuse trailing bytes (pynrrd).
#[derive(Debug)]
pub struct SequenceAppender {
    header_path: PathBuf,
    data_path: PathBuf,
    data_name: String,
    data: File,
    first: Volume,
    frame_bytes: u64,
    timestamps_us: Vec<u64>,
    sequences: Vec<u64>,
    scratch: Vec<u8>,
    sync: bool,
    broken: bool,
}

/// The data file name of a sequence header: `X.seq.nrrd` → `X.seq.raw`.
pub fn data_file_for(header: &Path) -> PathBuf {
    header.with_extension("raw")
}

impl SequenceAppender {
    /// Starts a sequence at `header_path` with `first` as frame 0. Neither the header nor the
    /// data file may exist (a recording is never overwritten). `sync`: flush every frame and
    /// header to disk before `append` returns (power-cut safety, at the price of a few fsyncs
    /// per frame).
    pub fn create(
        header_path: impl Into<PathBuf>,
        first: &Volume,
        sync: bool,
    ) -> Result<SequenceAppender, FileError> {
        let header_path = header_path.into();
        first
            .validate()
            .map_err(|e| FileError::new(&header_path, FileErrorKind::Volume(e)))?;
        let data_path = data_file_for(&header_path);
        let data_name = data_path
            .file_name()
            .and_then(|n| n.to_str())
            .ok_or_else(|| {
                FileError::new(
                    &header_path,
                    FileErrorKind::Unwritable("a file name that is not UTF-8".into()),
                )
            })?
            .to_owned();
        if header_path.exists() {
            return Err(FileError::io(
                &header_path,
                std::io::Error::new(std::io::ErrorKind::AlreadyExists, "the header exists"),
            ));
        }
        let data = OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&data_path)
            .map_err(|e| FileError::io(&data_path, e))?;
        let mut template = first.clone();
        template.voxels = match first.scalar_type() {
            ScalarType::U8 => crate::Voxels::U8(Vec::new()),
            ScalarType::U16 => crate::Voxels::U16(Vec::new()),
            ScalarType::F32 => crate::Voxels::F32(Vec::new()),
        };
        let mut a = SequenceAppender {
            header_path,
            data_path,
            data_name,
            data,
            first: template,
            frame_bytes: first.byte_len() as u64,
            timestamps_us: Vec::new(),
            sequences: Vec::new(),
            scratch: Vec::new(),
            sync,
            broken: false,
        };
        if let Err(e) = a.append(first) {
            // Nothing was described: leave no empty data file behind.
            let _ = std::fs::remove_file(&a.data_path);
            return Err(e);
        }
        Ok(a)
    }

    /// Whether `v` can join this sequence (same grid, geometry, frame, scalar type, sector).
    pub fn fits(&self, v: &Volume) -> bool {
        let f = &self.first;
        v.dims == f.dims
            && v.scalar_type() == f.scalar_type()
            && v.spacing == f.spacing
            && v.transform == f.transform
            && v.frame == f.frame
            && v.acoustic == f.acoustic
    }

    /// Appends a frame; on return it is described by the header on disk. After an error the
    /// appender refuses further frames (the files on disk stay as they were before the call).
    pub fn append(&mut self, v: &Volume) -> Result<(), FileError> {
        if self.broken {
            return Err(FileError::new(
                &self.header_path,
                FileErrorKind::Unwritable("a sequence after a failed write".into()),
            ));
        }
        if !self.fits(v) {
            return Err(FileError::new(
                &self.header_path,
                FileErrorKind::MixedFrames {
                    index: self.timestamps_us.len(),
                    what: "grid, geometry or scalar type",
                },
            ));
        }
        v.validate()
            .map_err(|e| FileError::new(&self.header_path, FileErrorKind::Volume(e)))?;
        let old_len = self.frame_bytes * self.timestamps_us.len() as u64;
        self.scratch.clear();
        sample::extend_voxel_bytes(&mut self.scratch, &v.voxels);
        let written = (|| {
            self.data.write_all(&self.scratch)?;
            if self.sync {
                self.data.sync_data()?;
            }
            Ok(())
        })();
        if let Err(e) = written {
            self.broken = true;
            // Give the space back and leave the data file as the header describes it.
            let _ = self.data.set_len(old_len);
            let _ = self.data.seek(SeekFrom::Start(old_len));
            return Err(FileError::io(&self.data_path, e));
        }
        self.timestamps_us.push(v.timestamp_us);
        self.sequences.push(v.sequence);
        if let Err(e) = self.write_header() {
            self.broken = true;
            self.timestamps_us.pop();
            self.sequences.pop();
            let _ = self.data.set_len(old_len);
            return Err(e);
        }
        Ok(())
    }

    fn write_header(&self) -> Result<(), FileError> {
        let f = &self.first;
        let text = render(&HeaderInfo {
            scalar: f.scalar_type(),
            dims: f.dims,
            spacing: f.spacing,
            transform: f.transform,
            frame: f.frame,
            stream: &f.stream,
            acoustic: f.acoustic,
            timestamps_us: &self.timestamps_us,
            sequences: &self.sequences,
            sequence: true,
            encoding: Encoding::Raw,
            data_file: Some(&self.data_name),
        });
        let tmp = super::temp_name(&self.header_path);
        let io = |e| FileError::io(&self.header_path, e);
        let result = (|| {
            let mut h = File::create(&tmp)?;
            h.write_all(text.as_bytes())?;
            if self.sync {
                h.sync_all()?;
            }
            std::fs::rename(&tmp, &self.header_path)?;
            if self.sync
                && let Some(dir) = self.header_path.parent()
            {
                let dir = if dir.as_os_str().is_empty() {
                    Path::new(".")
                } else {
                    dir
                };
                File::open(dir)?.sync_all()?;
            }
            Ok(())
        })();
        if result.is_err() {
            let _ = std::fs::remove_file(&tmp);
        }
        result.map_err(io)
    }

    /// Frames on disk.
    pub fn frames(&self) -> u64 {
        self.timestamps_us.len() as u64
    }

    /// Bytes of the data file.
    pub fn data_bytes(&self) -> u64 {
        self.frame_bytes * self.frames()
    }

    pub fn header_path(&self) -> &Path {
        &self.header_path
    }

    pub fn data_path(&self) -> &Path {
        &self.data_path
    }
}

/// Cuts a sequence's raw data file to the size its header declares (what a crash in the
/// middle of [`SequenceAppender::append`] can leave longer). Returns the bytes removed.
pub fn trim_data_file(header_path: &Path, limits: &FileLimits) -> Result<u64, FileError> {
    let err = |k| FileError::new(header_path, k);
    let bytes = std::fs::read(header_path).map_err(|e| FileError::io(header_path, e))?;
    let end = bytes
        .windows(2)
        .position(|w| w == b"\n\n")
        .map_or(bytes.len(), |p| p + 1);
    let layout = parse_header(&bytes[..end], limits)
        .and_then(|h| h.layout(limits))
        .map_err(err)?;
    let frame_bytes = layout.check(limits).map_err(err)?;
    let [name] = layout.data_files.as_slice() else {
        return Ok(0);
    };
    if layout.encoding != DataEncoding::Raw || layout.line_skip != 0 || layout.byte_skip != 0 {
        return Ok(0);
    }
    let base = header_path.parent().unwrap_or(Path::new(""));
    let data = base.join(name);
    let want = frame_bytes * layout.frames;
    let f = OpenOptions::new()
        .write(true)
        .open(&data)
        .map_err(|e| FileError::io(&data, e))?;
    let len = f.metadata().map_err(|e| FileError::io(&data, e))?.len();
    if len > want {
        f.set_len(want).map_err(|e| FileError::io(&data, e))?;
        f.sync_all().map_err(|e| FileError::io(&data, e))?;
        return Ok(len - want);
    }
    Ok(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patterns() {
        let p = Pattern::parse("frame%03d.raw").unwrap();
        assert_eq!(p.render(7), "frame007.raw");
        assert_eq!(Pattern::parse("f%d").unwrap().render(12), "f12");
        assert!(Pattern::parse("f%s").is_err());
        assert!(Pattern::parse("f%d%d").is_err());
        assert!(Pattern::parse("nopattern").is_err());
    }

    #[test]
    fn quoted_lists_and_escapes() {
        assert_eq!(
            parse_quoted("labels", r#""" "a b" "time""#).unwrap(),
            vec!["", "a b", "time"]
        );
        assert!(parse_quoted("labels", "\"open").is_err());
        assert_eq!(unescape(r"a\nb\\c"), "a\nb\\c");
        assert_eq!(escape("a\nb\\c"), r"a\nb\\c");
    }

    #[test]
    fn type_names() {
        assert_eq!(parse_type("short").unwrap(), SampleType::I16);
        assert_eq!(
            parse_type("unsigned long long int").unwrap(),
            SampleType::U64
        );
        let e = parse_type("int128").unwrap_err().to_string();
        assert!(e.contains("int16 (short)"), "{e}");
    }
}
