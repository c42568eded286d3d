//! MetaImage (`.mha`, `.mhd` + data file): the header parser, its reading into a [`Layout`],
//! and the writer.
//!
//! Read: `Key = Value` lines (keys in any case) up to `ElementDataFile`, which is `LOCAL`
//! (data follows the header), one file name, `LIST` (names on the following lines), or a `%d`
//! pattern with min, max, step. `NDims` 3 or 4; `DimSize`; `ElementType` `MET_CHAR` …
//! `MET_DOUBLE` (`MET_LONG` is 32-bit, `MET_LONG_LONG` 64-bit, as in MetaIO);
//! `ElementNumberOfChannels` 1; `ElementSpacing` (else `ElementSize`); `Offset` (or `Position`,
//! `Origin`); `TransformMatrix` (or `Rotation`, `Orientation`: consecutive triples are the axis
//! directions, as ITK writes them); `BinaryData` (False: ASCII data);
//! `BinaryDataByteOrderMSB` / `ElementByteOrderMSB`; `CompressedData` (zlib); `HeaderSize`
//! (-1: data at the end); `ElementMin` / `ElementMax` as the file's intensity window. World
//! coordinates are LPS (ITK's convention). 4D: the 4th axis is frames, their times
//! `Offset[3] + k · ElementSpacing[3]` seconds, or PLUS's `Seq_Frame####_Timestamp` fields.
//!
//! Written: what SimpleITK writes (`ObjectType = Image` … `ElementDataFile`), little-endian,
//! raw or zlib-compressed, LPS (RAS volumes are converted), 4D with `Seq_Frame` timestamps.

use super::error::{FileErrorKind, axis_sizes, dimension, field, header_str, missing, rotation};
use super::sample::{SampleType, Window};
use super::{DataEncoding, Encoding, FileFormat, FileLimits, Layout};
use crate::{CoordinateFrame, IDENTITY_TRANSFORM, ScalarType, Volume};

/// A parsed MetaImage header: `Key = Value` fields in file order, and a `LIST` of data files.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MetaHeader {
    pub fields: Vec<(String, String)>,
    pub data_file_list: Vec<String>,
    /// Lower-case key → index of its first line in `fields`.
    index: std::collections::HashMap<String, usize>,
}

/// Keys that identify a MetaImage header on its first line.
const FIRST_KEYS: [&str; 6] = [
    "ObjectType",
    "NDims",
    "ObjectSubType",
    "Comment",
    "TransformType",
    "Name",
];

/// Whether `key` can start a MetaImage header.
pub(crate) fn is_header_key(key: &str) -> bool {
    FIRST_KEYS.iter().any(|k| k.eq_ignore_ascii_case(key))
}

const TYPES: &str = "MET_CHAR, MET_UCHAR, MET_SHORT, MET_USHORT, MET_INT, MET_UINT, MET_LONG, MET_ULONG, MET_LONG_LONG, MET_ULONG_LONG, MET_FLOAT, MET_DOUBLE";

/// Parses the header text (up to and including `ElementDataFile`, and its `LIST`).
pub fn parse_header(bytes: &[u8], limits: &FileLimits) -> Result<MetaHeader, FileErrorKind> {
    let text = header_str(bytes, limits)?;
    let mut h = MetaHeader::default();
    let mut in_list = false;
    for line in text.lines() {
        if in_list {
            // Blank lines inside the list are passed over.
            limits.list_data_file(&mut h.data_file_list, line)?;
            continue;
        }
        if line.trim().is_empty() {
            continue;
        }
        let Some((k, v)) = line.split_once('=') else {
            return Err(FileErrorKind::Header(format!(
                "line {:?} is not `Key = Value`",
                line.chars().take(60).collect::<String>()
            )));
        };
        let k = k.trim();
        if k.is_empty() {
            return Err(FileErrorKind::Header(
                "a line with `= value` and no key".into(),
            ));
        }
        let v = v.trim();
        if k.eq_ignore_ascii_case("ElementDataFile")
            && (v.eq_ignore_ascii_case("LIST") || v.to_ascii_uppercase().starts_with("LIST "))
        {
            in_list = true;
        }
        h.index
            .entry(k.to_ascii_lowercase())
            .or_insert(h.fields.len());
        h.fields.push((k.to_owned(), v.to_owned()));
        if k.eq_ignore_ascii_case("ElementDataFile") && !in_list {
            break;
        }
    }
    Ok(h)
}

fn numbers(name: &str, s: &str) -> Result<Vec<f64>, FileErrorKind> {
    s.split_whitespace()
        .map(|x| {
            x.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| field(name, format!("{x:?} is not a finite number")))
        })
        .collect()
}

fn boolean(name: &str, s: &str) -> Result<bool, FileErrorKind> {
    match s.to_ascii_lowercase().as_str() {
        "true" | "1" => Ok(true),
        "false" | "0" => Ok(false),
        _ => Err(field(name, format!("{s:?}: allowed True, False"))),
    }
}

impl MetaHeader {
    /// The value of `key` (any case).
    pub fn get(&self, key: &str) -> Option<&str> {
        let i = *self.index.get(&key.to_ascii_lowercase())?;
        self.fields.get(i).map(|(_, v)| v.as_str())
    }

    /// The value of a field the header must have; `why` says why, in the error.
    fn require(&self, field: &'static str, why: &str) -> Result<&str, FileErrorKind> {
        self.get(field).ok_or_else(|| missing(field, why))
    }

    /// The first of `keys` (aliases) present, with the alias found.
    fn any(&self, keys: &[&'static str]) -> Option<(&'static str, &str)> {
        keys.iter().find_map(|k| self.get(k).map(|v| (*k, v)))
    }

    pub(crate) fn layout(&self, limits: &FileLimits) -> Result<Layout, FileErrorKind> {
        if let Some(t) = self.get("ObjectType")
            && !t.eq_ignore_ascii_case("Image")
        {
            return Err(field("ObjectType", format!("{t:?}: allowed Image")));
        }
        let nd_s = self.require("NDims", "a MetaImage header gives its number of dimensions")?;
        let nd = dimension("NDims", nd_s)?;
        let size_s = self.require("DimSize", "a MetaImage header gives the size of each axis")?;
        let sizes = axis_sizes("DimSize", size_s, nd, "NDims")?;
        let mut dims = [0u32; 3];
        for a in 0..3 {
            if sizes[a] == 0 {
                return Err(field("DimSize", format!("axis {a} has size 0")));
            }
            limits.check_axis(a, sizes[a])?;
            dims[a] = sizes[a] as u32;
        }
        let frames = if nd == 4 { sizes[3] } else { 1 };
        // Before the per-frame times are looked up.
        limits.check_frames(frames)?;
        let sample = self.element_type()?;
        let binary = match self.get("BinaryData") {
            Some(b) => boolean("BinaryData", b)?,
            None => true,
        };
        let compressed = match self.get("CompressedData") {
            Some(b) => boolean("CompressedData", b)?,
            None => false,
        };
        let msb = match self.any(&["BinaryDataByteOrderMSB", "ElementByteOrderMSB"]) {
            Some((k, v)) => boolean(k, v)?,
            None => false,
        };
        let encoding = match (binary, compressed) {
            (_, true) => DataEncoding::Zlib,
            (true, false) => DataEncoding::Raw,
            (false, false) => DataEncoding::Ascii,
        };
        let header_size: i64 = match self.get("HeaderSize") {
            Some(s) => s
                .parse()
                .map_err(|_| field("HeaderSize", format!("{s:?}: a whole number ≥ -1")))?,
            None => 0,
        };
        // Geometry (LPS).
        let per_axis = |name: &str, v: &[f64]| -> Result<(), FileErrorKind> {
            if v.len() >= 3 && v.len() <= nd {
                Ok(())
            } else {
                Err(field(name, format!("{} values for NDims {nd}", v.len())))
            }
        };
        let mut spacing = [1.0f32; 3];
        let mut time_step = None;
        if let Some((k, s)) = self.any(&["ElementSpacing", "ElementSize"]) {
            let s = numbers(k, s)?;
            per_axis(k, &s)?;
            for a in 0..3 {
                if !(s[a] > 0.0 && (s[a] as f32).is_normal()) {
                    return Err(field(k, format!("{}: each spacing must be positive", s[a])));
                }
                spacing[a] = s[a] as f32;
            }
            time_step = s.get(3).copied();
        }
        let mut transform = IDENTITY_TRANSFORM;
        let mut t0 = 0.0;
        if let Some((k, o)) = self.any(&["Offset", "Position", "Origin"]) {
            let o = numbers(k, o)?;
            per_axis(k, &o)?;
            for r in 0..3 {
                transform[r][3] = o[r] as f32;
            }
            t0 = o.get(3).copied().unwrap_or(0.0);
        }
        if let Some((k, m)) = self.any(&["TransformMatrix", "Rotation", "Orientation"]) {
            let m = numbers(k, m)?;
            if m.len() != nd * nd {
                return Err(field(
                    k,
                    format!("{} values: NDims² = {} expected", m.len(), nd * nd),
                ));
            }
            // Consecutive groups of NDims are the directions of axes 0, 1, 2 (ITK's order).
            let mut cols = [[0.0f64; 3]; 3];
            for (a, col) in cols.iter_mut().enumerate() {
                let d = [m[a * nd], m[a * nd + 1], m[a * nd + 2]];
                let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                if n.is_nan() || n <= 1e-6 {
                    return Err(field(k, format!("axis {a} has a zero direction")));
                }
                *col = [d[0] / n, d[1] / n, d[2] / n];
            }
            let rot = rotation(k, &cols, [0, 1, 2])?;
            for (t, r) in transform.iter_mut().zip(rot) {
                t[..3].copy_from_slice(&r);
            }
        }
        let data_files = self.data_files(limits)?;
        let times_s = if nd == 4 {
            self.frame_times(frames, time_step, t0)
        } else {
            None
        };
        let file_window = self.window()?;
        Ok(Layout {
            format: FileFormat::MetaImage,
            sample,
            dims,
            frames,
            is_sequence: nd == 4,
            interleaved: false,
            big_endian: msb,
            encoding,
            data_files,
            line_skip: 0,
            byte_skip: header_size,
            spacing,
            transform,
            frame: CoordinateFrame::Lps,
            times_s,
            timestamps_us: None,
            sequences: None,
            stream: String::new(),
            acoustic: None,
            file_window,
        })
    }

    /// `ElementType`: one scalar per voxel (`ElementNumberOfChannels` 1).
    fn element_type(&self) -> Result<SampleType, FileErrorKind> {
        let et = self.require("ElementType", "a MetaImage header names its voxel type")?;
        let sample = match et.to_ascii_uppercase().as_str() {
            "MET_CHAR" => SampleType::I8,
            "MET_UCHAR" => SampleType::U8,
            "MET_SHORT" => SampleType::I16,
            "MET_USHORT" => SampleType::U16,
            "MET_INT" | "MET_LONG" => SampleType::I32,
            "MET_UINT" | "MET_ULONG" => SampleType::U32,
            "MET_LONG_LONG" => SampleType::I64,
            "MET_ULONG_LONG" => SampleType::U64,
            "MET_FLOAT" => SampleType::F32,
            "MET_DOUBLE" => SampleType::F64,
            other if other.ends_with("_ARRAY") => {
                return Err(field(
                    "ElementType",
                    format!("{et:?}: vector voxels are not read; allowed: {TYPES}"),
                ));
            }
            _ => return Err(field("ElementType", format!("{et:?}: allowed {TYPES}"))),
        };
        if let Some(c) = self.get("ElementNumberOfChannels")
            && c.trim() != "1"
        {
            return Err(field(
                "ElementNumberOfChannels",
                format!("{c}: allowed 1 (one scalar per voxel)"),
            ));
        }
        Ok(sample)
    }

    /// `ElementDataFile`: none for `LOCAL` (the data follows the header), the list after
    /// `LIST`, a numbered pattern, or one file.
    fn data_files(&self, limits: &FileLimits) -> Result<Vec<String>, FileErrorKind> {
        let df = self.require(
            "ElementDataFile",
            "the last field of a MetaImage header says where the data is (LOCAL or a file name)",
        )?;
        let files = if df.eq_ignore_ascii_case("LOCAL") {
            Vec::new()
        } else if df.eq_ignore_ascii_case("LIST") || df.to_ascii_uppercase().starts_with("LIST ") {
            if self.data_file_list.is_empty() {
                return Err(field(
                    "ElementDataFile",
                    "LIST is followed by no file names",
                ));
            }
            self.data_file_list.clone()
        } else {
            let parts: Vec<&str> = df.split_whitespace().collect();
            if parts.len() >= 4 && parts[0].contains('%') {
                pattern_files(&parts, limits)?
            } else {
                vec![df.to_owned()]
            }
        };
        Ok(files)
    }

    /// The times of a 4D file's frames: PLUS's per-frame timestamps, else the 4th spacing from
    /// the 4th offset.
    fn frame_times(&self, frames: u64, time_step: Option<f64>, t0: f64) -> Option<Vec<f64>> {
        let plus: Option<Vec<f64>> = (0..frames)
            .map(|k| {
                self.get(&format!("Seq_Frame{k:04}_Timestamp"))
                    .and_then(|t| t.trim().parse::<f64>().ok())
                    .filter(|t| t.is_finite())
            })
            .collect();
        match (plus, time_step) {
            (Some(t), _) => Some(t),
            (None, Some(dt)) if dt > 0.0 => Some((0..frames).map(|k| t0 + k as f64 * dt).collect()),
            _ => None,
        }
    }

    /// `ElementMin` and `ElementMax`: the sample window the file declares (both, or none).
    fn window(&self) -> Result<Option<Window>, FileErrorKind> {
        Ok(match (self.get("ElementMin"), self.get("ElementMax")) {
            (Some(lo), Some(hi)) => match (lo.parse::<f64>(), hi.parse::<f64>()) {
                (Ok(lo), Ok(hi)) => Window::new(lo, hi).ok(),
                _ => return Err(field("ElementMin", "ElementMin and ElementMax are numbers")),
            },
            _ => None,
        })
    }
}

/// `ElementDataFile = name%03d.raw min max step`.
fn pattern_files(parts: &[&str], limits: &FileLimits) -> Result<Vec<String>, FileErrorKind> {
    let (min, step, count) = super::nrrd::pattern_range("ElementDataFile", parts, limits)?;
    let pat = parts[0];
    let i = pat.find('%').unwrap_or(0);
    let rest = &pat[i + 1..];
    let digits: String = rest.chars().take_while(char::is_ascii_digit).collect();
    let conv = rest[digits.len()..].chars().next();
    if !matches!(conv, Some('d' | 'i' | 'u')) || digits.len() > 2 {
        return Err(field(
            "ElementDataFile",
            format!("{pat:?}: the pattern needs one %d (as %d, %03d)"),
        ));
    }
    let width: usize = digits.parse().unwrap_or(0);
    let zero = digits.starts_with('0');
    let suffix = &rest[digits.len() + 1..];
    Ok((0..count)
        .map(|k| {
            let n = i128::from(min) + i128::from(k) * i128::from(step);
            let num = if zero {
                format!("{n:0width$}")
            } else {
                format!("{n:width$}")
            };
            format!("{}{num}{suffix}", &pat[..i])
        })
        .collect())
}

fn met_type(s: ScalarType) -> &'static str {
    match s {
        ScalarType::U8 => "MET_UCHAR",
        ScalarType::U16 => "MET_USHORT",
        ScalarType::F32 => "MET_FLOAT",
    }
}

fn join(v: impl IntoIterator<Item = impl std::fmt::Display>) -> String {
    v.into_iter()
        .map(|x| x.to_string())
        .collect::<Vec<_>>()
        .join(" ")
}

/// The header of frames that [`super::check_frames`] accepted.
pub(crate) fn header_text<V: std::borrow::Borrow<Volume>>(
    frames: &[V],
    sequence: bool,
    encoding: Encoding,
    compressed_size: u64,
    data_file: Option<&str>,
) -> String {
    use std::fmt::Write as _;
    let f = frames[0].borrow();
    // MetaImage is LPS: RAS x and y flip.
    let sign = match f.frame {
        CoordinateFrame::Ras => [-1.0f32, -1.0, 1.0],
        CoordinateFrame::Lps => [1.0; 3],
    };
    let t = &f.transform;
    let col = |a: usize| [t[0][a] * sign[0], t[1][a] * sign[1], t[2][a] * sign[2]];
    let origin = [t[0][3] * sign[0], t[1][3] * sign[1], t[2][3] * sign[2]];
    let nd = if sequence { 4 } else { 3 };
    let mut m: Vec<f32> = Vec::new();
    for a in 0..nd {
        if a < 3 {
            m.extend_from_slice(&col(a));
            if sequence {
                m.push(0.0);
            }
        } else {
            m.extend_from_slice(&[0.0, 0.0, 0.0, 1.0]);
        }
    }
    let times: Vec<f64> = frames
        .iter()
        .map(|v| v.borrow().timestamp_us as f64 / 1e6)
        .collect();
    let dt = if times.len() > 1 {
        ((times[times.len() - 1] - times[0]) / (times.len() - 1) as f64).max(1e-6)
    } else {
        1.0
    };
    let mut s = String::new();
    let _ = writeln!(s, "ObjectType = Image");
    let _ = writeln!(s, "NDims = {nd}");
    let _ = writeln!(s, "BinaryData = True");
    let _ = writeln!(s, "BinaryDataByteOrderMSB = False");
    match encoding {
        Encoding::Raw => {
            let _ = writeln!(s, "CompressedData = False");
        }
        Encoding::Gzip => {
            let _ = writeln!(s, "CompressedData = True");
            let _ = writeln!(s, "CompressedDataSize = {compressed_size}");
        }
    }
    let _ = writeln!(s, "TransformMatrix = {}", join(&m));
    if sequence {
        let _ = writeln!(s, "Offset = {} {}", join(origin), times[0]);
        let _ = writeln!(s, "ElementSpacing = {} {dt}", join(f.spacing));
        let _ = writeln!(s, "DimSize = {} {}", join(f.dims), frames.len());
        for (k, t) in times.iter().enumerate() {
            let _ = writeln!(s, "Seq_Frame{k:04}_Timestamp = {t:.6}");
        }
    } else {
        let _ = writeln!(s, "Offset = {}", join(origin));
        let _ = writeln!(s, "ElementSpacing = {}", join(f.spacing));
        let _ = writeln!(s, "DimSize = {}", join(f.dims));
    }
    let _ = writeln!(s, "ElementType = {}", met_type(f.scalar_type()));
    let _ = writeln!(s, "ElementDataFile = {}", data_file.unwrap_or("LOCAL"));
    s
}
