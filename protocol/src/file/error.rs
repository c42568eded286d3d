//! Why a volume file could not be read or written: always the file, then what in it.

use std::path::{Path, PathBuf};

use thiserror::Error;

/// A failure on one file. `file` is the file the problem is in: the header, or the detached
/// data file the header points to.
#[derive(Debug, Error)]
#[error("{}: {kind}", file.display())]
pub struct FileError {
    pub file: PathBuf,
    pub kind: FileErrorKind,
}

impl FileError {
    pub fn new(file: impl Into<PathBuf>, kind: FileErrorKind) -> FileError {
        FileError {
            file: file.into(),
            kind,
        }
    }

    pub(crate) fn io(file: &Path, e: std::io::Error) -> FileError {
        FileError::new(file, FileErrorKind::Io(e))
    }
}

/// What is wrong, by cause. Messages name the field and, for a value out of its set, the
/// allowed values.
#[derive(Debug, Error)]
pub enum FileErrorKind {
    #[error("{0}")]
    Io(#[source] std::io::Error),
    /// Neither a NRRD magic nor a MetaImage header.
    #[error(
        "not a NRRD or MetaImage file (starts with {start:?}; NRRD starts with \"NRRD000\", MetaImage with `Key = Value` lines such as `ObjectType = Image` or `NDims = 3`); allowed extensions: .nrrd, .nhdr, .mha, .mhd"
    )]
    UnknownFormat { start: String },
    /// The header's structure is broken (no blank line, not text, a line that is no field).
    #[error("header: {0}")]
    Header(String),
    /// A field that must be there is not.
    #[error("field `{field}` is missing: {why}")]
    Missing { field: &'static str, why: String },
    /// A field's value is out of its range or set.
    #[error("field `{field}`: {problem}")]
    Field { field: String, problem: String },
    /// A declared size is over the configured [`crate::file::FileLimits`].
    #[error("{what} is {value}, over the limit of {limit} ({flag})")]
    Limit {
        what: &'static str,
        value: u64,
        limit: u64,
        /// Which setting raises the limit.
        flag: &'static str,
    },
    /// Fewer data bytes than the header declares.
    #[error("the data ends after {got} of the {expected} bytes the header declares")]
    Truncated { expected: u64, got: u64 },
    /// The data does not decode in its encoding (a broken gzip stream, a bad ASCII number).
    #[error("{encoding} data: {problem}")]
    Decode {
        encoding: &'static str,
        problem: String,
    },
    #[error("the volume is not well formed: {0}")]
    Volume(#[from] crate::VolumeError),
    /// Frames of one sequence file must share their grid and type.
    #[error(
        "frame {index} differs from frame 0 in its {what}: one sequence file holds one grid, one geometry and one scalar type"
    )]
    MixedFrames { index: usize, what: &'static str },
    #[error("a sequence needs at least one frame")]
    EmptySequence,
    #[error("frame {index} was asked for, the file holds {frames} frame(s) (0 to {})", frames.saturating_sub(1))]
    NoSuchFrame { index: u64, frames: u64 },
    /// Writing: a file name this module does not know how to write.
    #[error("cannot write {0}")]
    Unwritable(String),
}

/// A required header field that is not there, and why a header needs it.
pub(crate) fn missing(name: &'static str, why: &str) -> FileErrorKind {
    FileErrorKind::Missing {
        field: name,
        why: why.to_owned(),
    }
}

/// At most the first 60 characters of a header value, for an error message.
pub(crate) fn clip(s: &str) -> String {
    s.chars().take(60).collect()
}

/// The number of dimensions in header field `name`: 3 (a volume) or 4 (a sequence).
pub(crate) fn dimension(name: &str, s: &str) -> Result<usize, FileErrorKind> {
    let n: usize = s
        .parse()
        .map_err(|_| field(name, format!("{:?} is not a whole number", clip(s))))?;
    if n == 3 || n == 4 {
        Ok(n)
    } else {
        Err(field(
            name,
            format!("{n}: allowed 3 (a volume) or 4 (a sequence of volumes)"),
        ))
    }
}

/// The `n` axis sizes in header field `name` (`dim_name` names the dimension field).
pub(crate) fn axis_sizes(
    name: &str,
    s: &str,
    n: usize,
    dim_name: &str,
) -> Result<Vec<u64>, FileErrorKind> {
    let sizes: Vec<u64> = s
        .split_whitespace()
        .map(str::parse::<u64>)
        .collect::<Result<_, _>>()
        .map_err(|_| {
            field(
                name,
                format!("{:?}: whole numbers ≥ 1, one per axis", clip(s)),
            )
        })?;
    if sizes.len() != n {
        return Err(field(
            name,
            format!("{} sizes for {dim_name} {n}", sizes.len()),
        ));
    }
    Ok(sizes)
}

/// A header's bytes as text, within [`super::FileLimits::max_header_bytes`].
pub(crate) fn header_str<'a>(
    bytes: &'a [u8],
    limits: &super::FileLimits,
) -> Result<&'a str, FileErrorKind> {
    limits.check_header_bytes(bytes.len() as u64)?;
    std::str::from_utf8(bytes).map_err(|e| FileErrorKind::Header(format!("not UTF-8 text ({e})")))
}

/// The rotation whose columns are the unit axis directions `cols` (header field `name`; axis
/// `a` is called `axis[a]` in messages): sheared grids are refused.
pub(crate) fn rotation(
    name: &str,
    cols: &[[f64; 3]; 3],
    axis: [usize; 3],
) -> Result<[[f32; 3]; 3], FileErrorKind> {
    for a in 0..3 {
        for b in (a + 1)..3 {
            let dot: f64 = (0..3).map(|r| cols[a][r] * cols[b][r]).sum();
            if dot.abs() > 1e-4 {
                return Err(field(
                    name,
                    format!(
                        "axes {} and {} are not orthogonal (cosine {dot:.4}): sheared grids are not read",
                        axis[a], axis[b]
                    ),
                ));
            }
        }
    }
    Ok(std::array::from_fn(|r| {
        std::array::from_fn(|a| cols[a][r] as f32)
    }))
}

/// Shorthand for the common "field out of range" error.
pub(crate) fn field(name: &str, problem: impl Into<String>) -> FileErrorKind {
    FileErrorKind::Field {
        field: name.to_owned(),
        problem: problem.into(),
    }
}
