//! NRRD files: 3D volumes and 4D sequences (3D Slicer's `.seq.nrrd` convention), raw encoding.
//!
//! Written files open in 3D Slicer: `space`, `space directions`, `space origin` and `kinds`
//! carry the geometry, and sequences add Slicer's custom fields (`DataNodeClassName`,
//! `axis 3 index type`, `axis 3 index values` — the per-frame timestamps in seconds). Our own
//! metadata (stream name, sequence numbers, the acoustic sector) rides in `echo4d …` key/value
//! pairs, which other readers ignore.
//!
//! Reading is bounded: the header size, every axis, the voxel count and the byte count are
//! checked against [`NrrdLimits`] before anything is allocated; a bad file is an error that
//! says why, never a panic. Reading accepts the list axis first (older Slicer files, frames
//! interleaved) or last (what we and current Slicer write).

use protocol::{AcousticGeometry, CoordinateFrame, ScalarType, Volume, Voxels};
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Read, Write};
use std::path::Path;

/// Bounds for reading a NRRD file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NrrdLimits {
    /// Largest header, bytes (the per-frame timestamps of long sequences live there).
    pub max_header_bytes: usize,
    /// Largest size of any spatial axis.
    pub max_axis: u64,
    /// Largest number of frames in a sequence.
    pub max_frames: u64,
    /// Largest data payload, bytes.
    pub max_data_bytes: u64,
}

/// Default largest header: 1 MiB (room for ~50 000 timestamps).
pub const DEFAULT_MAX_HEADER_BYTES: usize = 1 << 20;
/// Default largest axis: 4096 voxels.
pub const DEFAULT_MAX_AXIS: u64 = 4096;
/// Default largest sequence: 10 000 frames.
pub const DEFAULT_MAX_FRAMES: u64 = 10_000;
/// Default largest payload: 4 GiB.
pub const DEFAULT_MAX_DATA_BYTES: u64 = 4 << 30;

impl Default for NrrdLimits {
    fn default() -> Self {
        NrrdLimits {
            max_header_bytes: DEFAULT_MAX_HEADER_BYTES,
            max_axis: DEFAULT_MAX_AXIS,
            max_frames: DEFAULT_MAX_FRAMES,
            max_data_bytes: DEFAULT_MAX_DATA_BYTES,
        }
    }
}

/// Why a NRRD file could not be written or read.
#[derive(Debug, thiserror::Error)]
pub enum NrrdError {
    #[error("i/o: {0}")]
    Io(#[from] std::io::Error),
    #[error("not a NRRD file (first line {0:?})")]
    NotNrrd(String),
    #[error("invalid NRRD header: {0}")]
    Invalid(String),
    #[error("NRRD feature not supported: {0}")]
    NotSupported(String),
    #[error("{what} is {actual}, over the limit of {limit}")]
    TooLarge {
        what: &'static str,
        actual: u64,
        limit: u64,
    },
    #[error("data ends after {got} of {expected} bytes")]
    Truncated { expected: u64, got: u64 },
    #[error("frames of a sequence must share dims, scalar type and geometry: frame {0} differs")]
    MixedFrames(usize),
    #[error("a sequence needs at least one frame")]
    EmptySequence,
    #[error("invalid volume: {0}")]
    Volume(#[from] protocol::VolumeError),
}

fn type_name(s: ScalarType) -> &'static str {
    match s {
        ScalarType::U8 => "uint8",
        ScalarType::U16 => "uint16",
        ScalarType::F32 => "float",
    }
}

fn space_name(f: CoordinateFrame) -> &'static str {
    match f {
        CoordinateFrame::Ras => "right-anterior-superior",
        CoordinateFrame::Lps => "left-posterior-superior",
    }
}

fn write_header(w: &mut impl Write, v: &Volume, frames: Option<&[Volume]>) -> std::io::Result<()> {
    let t = &v.transform;
    writeln!(w, "NRRD0004")?;
    writeln!(w, "# Complete NRRD file format specification at:")?;
    writeln!(w, "# http://teem.sourceforge.net/nrrd/format.html")?;
    writeln!(w, "# written by the echo4d simulator")?;
    writeln!(w, "type: {}", type_name(v.scalar_type()))?;
    writeln!(w, "dimension: {}", if frames.is_some() { 4 } else { 3 })?;
    writeln!(w, "space: {}", space_name(v.frame))?;
    let [nx, ny, nz] = v.dims;
    let dirs: Vec<String> = (0..3)
        .map(|a| {
            let s = v.spacing[a];
            format!("({},{},{})", t[0][a] * s, t[1][a] * s, t[2][a] * s)
        })
        .collect();
    match frames {
        Some(f) => {
            writeln!(w, "sizes: {nx} {ny} {nz} {}", f.len())?;
            writeln!(w, "space directions: {} none", dirs.join(" "))?;
            writeln!(w, "kinds: domain domain domain list")?;
            writeln!(w, "labels: \"\" \"\" \"\" \"time\"")?;
        }
        None => {
            writeln!(w, "sizes: {nx} {ny} {nz}")?;
            writeln!(w, "space directions: {}", dirs.join(" "))?;
            writeln!(w, "kinds: domain domain domain")?;
        }
    }
    writeln!(w, "endian: little")?;
    writeln!(w, "encoding: raw")?;
    writeln!(w, "space origin: ({},{},{})", t[0][3], t[1][3], t[2][3])?;
    if let Some(f) = frames {
        writeln!(w, "DataNodeClassName:=vtkMRMLScalarVolumeNode")?;
        writeln!(w, "axis 3 index type:=numeric")?;
        let ts: Vec<String> = f
            .iter()
            .map(|v| format!("{:.6}", v.timestamp_us as f64 / 1e6))
            .collect();
        writeln!(w, "axis 3 index values:={}", ts.join(" "))?;
        let seq: Vec<String> = f.iter().map(|v| v.sequence.to_string()).collect();
        writeln!(w, "echo4d sequence:={}", seq.join(" "))?;
    } else {
        writeln!(w, "echo4d sequence:={}", v.sequence)?;
        writeln!(w, "echo4d timestamp_us:={}", v.timestamp_us)?;
    }
    if !v.stream.is_empty() && !v.stream.contains(['\n', '\r']) {
        writeln!(w, "echo4d stream:={}", v.stream)?;
    }
    if let Some(g) = &v.acoustic {
        writeln!(
            w,
            "echo4d acoustic:={} {} {} {} {} {} {}",
            g.azimuth_rad,
            g.elevation_rad,
            g.depth_min_mm,
            g.depth_max_mm,
            g.apex_mm[0],
            g.apex_mm[1],
            g.apex_mm[2]
        )?;
    }
    writeln!(w)
}

fn write_voxels(w: &mut impl Write, v: &Voxels) -> std::io::Result<()> {
    match v {
        Voxels::U8(d) => w.write_all(d),
        Voxels::U16(d) => {
            let b: Vec<u8> = d.iter().flat_map(|x| x.to_le_bytes()).collect();
            w.write_all(&b)
        }
        Voxels::F32(d) => {
            let b: Vec<u8> = d.iter().flat_map(|x| x.to_le_bytes()).collect();
            w.write_all(&b)
        }
    }
}

/// Writes one volume as a 3D NRRD.
pub fn write_volume_to(w: &mut impl Write, v: &Volume) -> Result<(), NrrdError> {
    v.validate()?;
    write_header(w, v, None)?;
    write_voxels(w, &v.voxels)?;
    Ok(())
}

/// Writes one volume to `path` as a 3D NRRD.
pub fn write_volume(path: impl AsRef<Path>, v: &Volume) -> Result<(), NrrdError> {
    let mut w = BufWriter::new(File::create(path)?);
    write_volume_to(&mut w, v)?;
    w.flush()?;
    Ok(())
}

/// Writes frames (same dims, type and geometry) as a 4D `.seq.nrrd`, list axis last.
pub fn write_sequence_to(w: &mut impl Write, frames: &[Volume]) -> Result<(), NrrdError> {
    let first = frames.first().ok_or(NrrdError::EmptySequence)?;
    for (i, f) in frames.iter().enumerate() {
        f.validate()?;
        if f.dims != first.dims
            || f.scalar_type() != first.scalar_type()
            || f.spacing != first.spacing
            || f.transform != first.transform
            || f.frame != first.frame
        {
            return Err(NrrdError::MixedFrames(i));
        }
    }
    write_header(w, first, Some(frames))?;
    for f in frames {
        write_voxels(w, &f.voxels)?;
    }
    Ok(())
}

/// Writes frames as a 4D `.seq.nrrd` at `path`.
pub fn write_sequence(path: impl AsRef<Path>, frames: &[Volume]) -> Result<(), NrrdError> {
    let mut w = BufWriter::new(File::create(path)?);
    write_sequence_to(&mut w, frames)?;
    w.flush()?;
    Ok(())
}

/// A parsed header: the fields we use.
#[derive(Debug, Default)]
struct Header {
    scalar: Option<ScalarType>,
    dimension: Option<usize>,
    sizes: Vec<u64>,
    space: Option<CoordinateFrame>,
    directions: Vec<Option<[f64; 3]>>,
    spacings: Vec<f64>,
    origin: Option<[f64; 3]>,
    kinds: Vec<String>,
    big_endian: bool,
    encoding: Option<String>,
    keys: Vec<(String, String)>,
}

impl Header {
    fn key(&self, k: &str) -> Option<&str> {
        self.keys
            .iter()
            .find(|(kk, _)| kk == k)
            .map(|(_, v)| v.as_str())
    }
}

fn invalid(s: impl Into<String>) -> NrrdError {
    NrrdError::Invalid(s.into())
}

fn parse_vector(s: &str) -> Result<Option<[f64; 3]>, NrrdError> {
    let s = s.trim();
    if s == "none" {
        return Ok(None);
    }
    let inner = s
        .strip_prefix('(')
        .and_then(|s| s.strip_suffix(')'))
        .ok_or_else(|| invalid(format!("vector {s:?} is not (x,y,z)")))?;
    let v: Vec<f64> = inner
        .split(',')
        .map(|c| c.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| invalid(format!("vector {s:?}: {e}")))?;
    match v.as_slice() {
        [a, b, c] if v.iter().all(|x| x.is_finite()) => Ok(Some([*a, *b, *c])),
        _ => Err(invalid(format!(
            "vector {s:?} needs three finite components"
        ))),
    }
}

/// Splits a `space directions` value into its vectors (`(a,b,c)` or `none`).
fn split_vectors(s: &str) -> Result<Vec<Option<[f64; 3]>>, NrrdError> {
    let mut out = Vec::new();
    let mut rest = s.trim();
    while !rest.is_empty() {
        if let Some(r) = rest.strip_prefix("none") {
            out.push(None);
            rest = r.trim_start();
        } else if rest.starts_with('(') {
            let end = rest
                .find(')')
                .ok_or_else(|| invalid("unclosed vector in space directions"))?;
            out.push(parse_vector(&rest[..=end])?);
            rest = rest[end + 1..].trim_start();
        } else {
            return Err(invalid(format!("space directions: unexpected {rest:?}")));
        }
    }
    Ok(out)
}

fn parse_type(s: &str) -> Result<ScalarType, NrrdError> {
    match s.trim() {
        "uchar" | "unsigned char" | "uint8" | "uint8_t" => Ok(ScalarType::U8),
        "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => {
            Ok(ScalarType::U16)
        }
        "float" => Ok(ScalarType::F32),
        other => Err(NrrdError::NotSupported(format!(
            "type {other:?} (only uint8, uint16 and float are read)"
        ))),
    }
}

fn parse_space(s: &str) -> Result<CoordinateFrame, NrrdError> {
    match s.trim() {
        "right-anterior-superior" | "RAS" => Ok(CoordinateFrame::Ras),
        "left-posterior-superior" | "LPS" => Ok(CoordinateFrame::Lps),
        other => Err(NrrdError::NotSupported(format!("space {other:?}"))),
    }
}

fn read_header(r: &mut impl BufRead, limits: &NrrdLimits) -> Result<Header, NrrdError> {
    let mut used = 0usize;
    let mut line = Vec::new();
    let mut next_line = |r: &mut dyn BufRead, line: &mut Vec<u8>| -> Result<bool, NrrdError> {
        line.clear();
        let room = limits.max_header_bytes.saturating_sub(used);
        let n = r.take(room as u64 + 1).read_until(b'\n', line)?;
        used += n;
        if used > limits.max_header_bytes {
            return Err(NrrdError::TooLarge {
                what: "header",
                actual: used as u64,
                limit: limits.max_header_bytes as u64,
            });
        }
        Ok(n > 0)
    };
    if !next_line(r, &mut line)? {
        return Err(NrrdError::NotNrrd(String::new()));
    }
    let magic = String::from_utf8_lossy(&line).trim_end().to_string();
    if !(magic.len() == 8 && magic.starts_with("NRRD000")) {
        return Err(NrrdError::NotNrrd(magic.chars().take(40).collect()));
    }
    let mut h = Header::default();
    loop {
        if !next_line(r, &mut line)? {
            return Err(invalid(
                "header ends without the blank line before the data",
            ));
        }
        let text = std::str::from_utf8(&line).map_err(|_| invalid("header is not UTF-8"))?;
        let text = text.trim_end_matches(['\n', '\r']);
        if text.is_empty() {
            break;
        }
        if text.starts_with('#') {
            continue;
        }
        if let Some((k, v)) = text.split_once(":=") {
            h.keys.push((k.to_string(), v.to_string()));
            continue;
        }
        let (field, value) = text
            .split_once(": ")
            .ok_or_else(|| invalid(format!("line {text:?} is neither a field nor a key")))?;
        match field {
            "type" => h.scalar = Some(parse_type(value)?),
            "dimension" => {
                h.dimension = Some(value.trim().parse().map_err(|_| invalid("dimension"))?)
            }
            "sizes" => {
                h.sizes = value
                    .split_whitespace()
                    .map(|s| s.parse::<u64>())
                    .collect::<Result<_, _>>()
                    .map_err(|_| invalid(format!("sizes {value:?}")))?
            }
            "space" => h.space = Some(parse_space(value)?),
            "space dimension" if value.trim() != "3" => {
                return Err(NrrdError::NotSupported(format!("space dimension {value}")));
            }
            "space directions" => h.directions = split_vectors(value)?,
            "space origin" => h.origin = parse_vector(value)?,
            "spacings" => {
                h.spacings = value
                    .split_whitespace()
                    .map(|s| s.parse::<f64>().unwrap_or(f64::NAN))
                    .collect()
            }
            "kinds" => h.kinds = value.split_whitespace().map(str::to_string).collect(),
            "endian" => h.big_endian = value.trim() == "big",
            "encoding" => h.encoding = Some(value.trim().to_string()),
            "data file" | "datafile" => {
                return Err(NrrdError::NotSupported("detached data files".into()));
            }
            "line skip" | "byte skip" if value.trim() != "0" => {
                return Err(NrrdError::NotSupported(format!("{field} {value}")));
            }
            _ => {} // labels, units, measurement frame, content, …: not needed
        }
    }
    Ok(h)
}

/// Where the list (frame) axis is, if any.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ListAxis {
    None,
    First,
    Last,
}

struct Parsed {
    template: Volume,
    frames: u64,
    list: ListAxis,
    header: Header,
}

fn interpret(h: Header, limits: &NrrdLimits) -> Result<Parsed, NrrdError> {
    let scalar = h.scalar.ok_or_else(|| invalid("no type field"))?;
    let dim = h.dimension.ok_or_else(|| invalid("no dimension field"))?;
    if h.sizes.len() != dim {
        return Err(invalid(format!(
            "{} sizes for dimension {dim}",
            h.sizes.len()
        )));
    }
    let list = match dim {
        3 => ListAxis::None,
        4 => {
            let is_list = |k: Option<&String>| {
                matches!(k.map(String::as_str), Some("list" | "time" | "vector"))
            };
            let dir_none = |i: usize| h.directions.get(i).is_some_and(Option::is_none);
            if is_list(h.kinds.get(3)) || (h.kinds.is_empty() && dir_none(3)) {
                ListAxis::Last
            } else if is_list(h.kinds.first()) || (h.kinds.is_empty() && dir_none(0)) {
                ListAxis::First
            } else {
                return Err(invalid("4D file without a list axis (kinds) first or last"));
            }
        }
        _ => return Err(NrrdError::NotSupported(format!("dimension {dim}"))),
    };
    match h.encoding.as_deref() {
        Some("raw") => {}
        Some(e) => return Err(NrrdError::NotSupported(format!("encoding {e} (only raw)"))),
        None => return Err(invalid("no encoding field")),
    }
    let (spatial, frames): (Vec<usize>, u64) = match list {
        ListAxis::None => (vec![0, 1, 2], 1),
        ListAxis::Last => (vec![0, 1, 2], h.sizes[3]),
        ListAxis::First => (vec![1, 2, 3], h.sizes[0]),
    };
    let mut dims = [0u32; 3];
    for (a, &ax) in spatial.iter().enumerate() {
        let n = h.sizes[ax];
        if n == 0 || n > limits.max_axis {
            return Err(NrrdError::TooLarge {
                what: "axis size",
                actual: n,
                limit: limits.max_axis,
            });
        }
        dims[a] = n as u32;
    }
    if frames == 0 || frames > limits.max_frames {
        return Err(NrrdError::TooLarge {
            what: "frame count",
            actual: frames,
            limit: limits.max_frames,
        });
    }
    let voxels: u64 = dims.iter().map(|&d| u64::from(d)).product();
    let bytes = voxels
        .saturating_mul(frames)
        .saturating_mul(scalar.size() as u64);
    if bytes > limits.max_data_bytes {
        return Err(NrrdError::TooLarge {
            what: "data size",
            actual: bytes,
            limit: limits.max_data_bytes,
        });
    }
    // Geometry: directions (or spacings) → rotation columns × spacing.
    let mut transform = protocol::IDENTITY_TRANSFORM;
    let mut spacing = [1.0f32; 3];
    if !h.directions.is_empty() {
        if h.directions.len() != dim {
            return Err(invalid("space directions count differs from dimension"));
        }
        for (a, &ax) in spatial.iter().enumerate() {
            let d = h.directions[ax].ok_or_else(|| invalid("a spatial axis has no direction"))?;
            let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            if !(n > 0.0 && n.is_finite()) {
                return Err(invalid("zero-length space direction"));
            }
            spacing[a] = n as f32;
            for (r, row) in transform.iter_mut().take(3).enumerate() {
                row[a] = (d[r] / n) as f32;
            }
        }
        // Our volumes carry a rigid transform: reject sheared or mirrored-scaled axes.
        for a in 0..3 {
            for b in 0..3 {
                let dot: f32 = (0..3).map(|r| transform[r][a] * transform[r][b]).sum();
                let want = if a == b { 1.0 } else { 0.0 };
                if (dot - want).abs() > 1e-3 {
                    return Err(NrrdError::NotSupported(
                        "non-orthogonal space directions (sheared grid)".into(),
                    ));
                }
            }
        }
    } else if !h.spacings.is_empty() {
        for (a, &ax) in spatial.iter().enumerate() {
            let s = h.spacings.get(ax).copied().unwrap_or(1.0);
            if s.is_finite() && s > 0.0 {
                spacing[a] = s as f32;
            }
        }
    }
    if let Some(o) = h.origin {
        for r in 0..3 {
            transform[r][3] = o[r] as f32;
        }
    }
    let acoustic = match h.key("echo4d acoustic") {
        Some(s) => {
            let v: Vec<f32> = s
                .split_whitespace()
                .map(|x| x.parse::<f32>())
                .collect::<Result<_, _>>()
                .map_err(|_| invalid("echo4d acoustic"))?;
            match v.as_slice() {
                [az, el, d0, d1, ax, ay, az2] => Some(AcousticGeometry {
                    azimuth_rad: *az,
                    elevation_rad: *el,
                    depth_min_mm: *d0,
                    depth_max_mm: *d1,
                    apex_mm: [*ax, *ay, *az2],
                }),
                _ => return Err(invalid("echo4d acoustic needs 7 numbers")),
            }
        }
        None => None,
    };
    let template = Volume {
        stream: h.key("echo4d stream").unwrap_or("").to_string(),
        sequence: 0,
        timestamp_us: 0,
        dims,
        spacing,
        transform,
        frame: h.space.unwrap_or_default(),
        acoustic,
        voxels: match scalar {
            ScalarType::U8 => Voxels::U8(Vec::new()),
            ScalarType::U16 => Voxels::U16(Vec::new()),
            ScalarType::F32 => Voxels::F32(Vec::new()),
        },
    };
    Ok(Parsed {
        template,
        frames,
        list,
        header: h,
    })
}

fn read_data(r: &mut impl Read, bytes: u64) -> Result<Vec<u8>, NrrdError> {
    let mut buf = Vec::new();
    let got = r.take(bytes).read_to_end(&mut buf)? as u64;
    if got < bytes {
        return Err(NrrdError::Truncated {
            expected: bytes,
            got,
        });
    }
    Ok(buf)
}

fn to_voxels(scalar: ScalarType, raw: &[u8], big: bool) -> Voxels {
    match scalar {
        ScalarType::U8 => Voxels::U8(raw.to_vec()),
        ScalarType::U16 => Voxels::U16(
            raw.chunks_exact(2)
                .map(|c| {
                    let b = [c[0], c[1]];
                    if big {
                        u16::from_be_bytes(b)
                    } else {
                        u16::from_le_bytes(b)
                    }
                })
                .collect(),
        ),
        ScalarType::F32 => Voxels::F32(
            raw.chunks_exact(4)
                .map(|c| {
                    let b = [c[0], c[1], c[2], c[3]];
                    if big {
                        f32::from_be_bytes(b)
                    } else {
                        f32::from_le_bytes(b)
                    }
                })
                .collect(),
        ),
    }
}

fn numbers<T: std::str::FromStr>(s: Option<&str>) -> Vec<T> {
    s.map(|s| {
        s.split_whitespace()
            .filter_map(|x| x.parse().ok())
            .collect()
    })
    .unwrap_or_default()
}

/// Reads a 4D sequence (or a 3D volume as a one-frame sequence) from a reader.
pub fn read_sequence_from(
    r: &mut impl BufRead,
    limits: &NrrdLimits,
) -> Result<Vec<Volume>, NrrdError> {
    let h = read_header(r, limits)?;
    let p = interpret(h, limits)?;
    let scalar = p.template.scalar_type();
    let frame_bytes = p.template.voxel_count() * scalar.size() as u64;
    let big = p.header.big_endian;
    let mut frames = Vec::with_capacity(p.frames as usize);
    match p.list {
        ListAxis::None | ListAxis::Last => {
            for _ in 0..p.frames {
                let raw = read_data(r, frame_bytes)?;
                frames.push(Volume {
                    voxels: to_voxels(scalar, &raw, big),
                    ..p.template.clone()
                });
            }
        }
        ListAxis::First => {
            // Frames interleaved: frame index fastest.
            let raw = read_data(r, frame_bytes * p.frames)?;
            let sz = scalar.size();
            let n = p.frames as usize;
            for f in 0..n {
                let mut one = Vec::with_capacity(frame_bytes as usize);
                for v in raw.chunks_exact(sz * n) {
                    one.extend_from_slice(&v[f * sz..(f + 1) * sz]);
                }
                frames.push(Volume {
                    voxels: to_voxels(scalar, &one, big),
                    ..p.template.clone()
                });
            }
        }
    }
    let h = &p.header;
    if p.list == ListAxis::None {
        let f = &mut frames[0];
        f.sequence = numbers::<u64>(h.key("echo4d sequence"))
            .first()
            .copied()
            .unwrap_or(0);
        f.timestamp_us = numbers::<u64>(h.key("echo4d timestamp_us"))
            .first()
            .copied()
            .unwrap_or(0);
    } else {
        let axis = if p.list == ListAxis::Last { 3 } else { 0 };
        let times: Vec<f64> = numbers(h.key(&format!("axis {axis} index values")));
        let seqs: Vec<u64> = numbers(h.key("echo4d sequence"));
        for (i, f) in frames.iter_mut().enumerate() {
            f.timestamp_us = times
                .get(i)
                .filter(|t| t.is_finite() && **t >= 0.0)
                .map_or(0, |t| (t * 1e6).round() as u64);
            f.sequence = seqs.get(i).copied().unwrap_or(i as u64);
        }
    }
    for f in &frames {
        f.validate()?;
    }
    Ok(frames)
}

/// Reads a 3D volume from a reader (a 4D file is an error: use [`read_sequence_from`]).
pub fn read_volume_from(r: &mut impl BufRead, limits: &NrrdLimits) -> Result<Volume, NrrdError> {
    let h = read_header(r, limits)?;
    if h.dimension != Some(3) {
        return Err(NrrdError::Invalid(format!(
            "expected a 3D volume, got dimension {:?} (read it as a sequence)",
            h.dimension
        )));
    }
    let p = interpret(h, limits)?;
    let scalar = p.template.scalar_type();
    let raw = read_data(r, p.template.voxel_count() * scalar.size() as u64)?;
    let mut v = Volume {
        voxels: to_voxels(scalar, &raw, p.header.big_endian),
        ..p.template
    };
    v.sequence = numbers::<u64>(p.header.key("echo4d sequence"))
        .first()
        .copied()
        .unwrap_or(0);
    v.timestamp_us = numbers::<u64>(p.header.key("echo4d timestamp_us"))
        .first()
        .copied()
        .unwrap_or(0);
    v.validate()?;
    Ok(v)
}

/// Reads a 3D NRRD volume from `path` with the default limits.
pub fn read_volume(path: impl AsRef<Path>) -> Result<Volume, NrrdError> {
    read_volume_from(
        &mut BufReader::new(File::open(path)?),
        &NrrdLimits::default(),
    )
}

/// Reads a 4D `.seq.nrrd` (or a 3D file as one frame) from `path` with the default limits.
pub fn read_sequence(path: impl AsRef<Path>) -> Result<Vec<Volume>, NrrdError> {
    read_sequence_from(
        &mut BufReader::new(File::open(path)?),
        &NrrdLimits::default(),
    )
}
