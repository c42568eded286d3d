//! OpenIGTLink: what acquisition software (PLUS, 3D Slicer, pyigtl) speaks.
//!
//! Owns the 58-byte big-endian header (header version 1 for protocol v1/v2, header version 2 for
//! protocol v3 with its extended header and metadata), the CRC-64 check, and the message types
//! the product uses: IMAGE, STATUS, GET_IMAGE, STT_IMAGE, STP_IMAGE, RTS_IMAGE. Other types are
//! skipped by their body size and surface as [`Message::Unknown`].
//!
//! Conventions (see `protocol/README.md` for the reasoning):
//! - IMAGE geometry: the wire's 12 floats are the i, j, k axes scaled by the spacing and the
//!   position of the volume **centre**. As in 3D Slicer / OpenIGTLinkIO, the centre is
//!   `origin + R·S·(size − 1)/2`, where `origin` is the centre of voxel (0, 0, 0).
//! - A subvolume (offset/size smaller than the image) decodes to a [`Volume`] holding just the
//!   subvolume's voxels, placed where they belong: its origin is voxel `offset` of the full grid.
//! - Scalar types `Volume` does not hold are converted: i8 → u8 by +128, i16 → u16 by +32768,
//!   i32 and u32 → f32 mapped linearly from the type's full range onto [0, 1], f64 → f32 by value.
//! - Header errors are fatal (the protocol has no way to find the next message); body errors
//!   (CRC, unsupported or invalid content) skip that one message.

// Axis loops index several per-axis arrays at once; iterators would hide that.
#![allow(clippy::needless_range_loop)]

use bytes::{Buf, BufMut, BytesMut};
use crc_fast::Digest;
use tokio_util::codec::Decoder;

use crate::checksum::{FUSED_CHUNK, crc64_digest, crc64_igtl};
use crate::wire::{Reader, text};
use crate::{
    Announced, CodecError, CoordinateFrame, DecodeError, EncodeError, Limits, ScalarType, Volume,
    Voxels,
};

/// OpenIGTLink's registered port.
pub const DEFAULT_PORT: u16 = 18944;
/// Size of the message header.
pub const HEADER_LEN: usize = 58;
pub const OFFSET_VERSION: usize = 0;
pub const OFFSET_TYPE: usize = 2;
pub const TYPE_LEN: usize = 12;
pub const OFFSET_DEVICE: usize = 14;
pub const DEVICE_LEN: usize = 20;
pub const OFFSET_TIMESTAMP: usize = 34;
pub const OFFSET_BODY_SIZE: usize = 42;
pub const OFFSET_CRC: usize = 50;
/// Size of the v3 extended header at the start of the body.
pub const EXT_HEADER_LEN: usize = 12;
/// Size of the IMAGE content header; voxels follow it.
pub const IMAGE_HEADER_LEN: usize = 72;
/// Offsets inside the IMAGE content header.
pub const IMAGE_OFFSET_COMPONENTS: usize = 2;
pub const IMAGE_OFFSET_SCALAR_TYPE: usize = 3;
pub const IMAGE_OFFSET_ENDIAN: usize = 4;
pub const IMAGE_OFFSET_COORD: usize = 5;
pub const IMAGE_OFFSET_SIZE: usize = 6;
pub const IMAGE_OFFSET_MATRIX: usize = 12;
pub const IMAGE_OFFSET_SUBVOLUME_OFFSET: usize = 60;
pub const IMAGE_OFFSET_SUBVOLUME_SIZE: usize = 66;
/// Size of the fixed part of a STATUS body (code, subcode, error name).
pub const STATUS_HEADER_LEN: usize = 30;
/// IANA MIBenum of US-ASCII and UTF-8, the metadata value encodings written.
pub const ENCODING_US_ASCII: u16 = 3;
pub const ENCODING_UTF8: u16 = 106;

/// The header's version field.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum HeaderVersion {
    /// 1: protocol versions 1 and 2, the body is the content.
    V1 = 1,
    /// 2: protocol version 3, the body is extended header + content + metadata.
    V2 = 2,
}

/// Everything a message carries besides its content.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Header {
    pub version: HeaderVersion,
    pub type_name: String,
    pub device: String,
    /// OpenIGTLink fixed point: high 32 bits seconds, low 32 bits fraction of 2⁻³² s.
    pub timestamp: u64,
    pub body_size: u64,
    pub crc: u64,
    /// Header version 2 only: the extended header's message id (0 otherwise).
    pub message_id: u32,
    /// Header version 2 only: the metadata, in wire order (filled once the body is read).
    pub metadata: Vec<(String, String)>,
}

impl Header {
    pub fn timestamp_us(&self) -> u64 {
        timestamp_to_us(self.timestamp)
    }
}

/// OpenIGTLink timestamp → microseconds since the epoch (rounded to the nearest µs).
pub fn timestamp_to_us(ts: u64) -> u64 {
    let secs = ts >> 32;
    let frac = ts & 0xFFFF_FFFF;
    let us = (frac * 1_000_000 + (1 << 31)) >> 32;
    secs * 1_000_000 + us
}

/// Microseconds since the epoch → OpenIGTLink timestamp (seconds saturate at 2³² − 1, the year
/// 2106). Exact inverse of [`timestamp_to_us`] for every µs value below that.
pub fn timestamp_from_us(us: u64) -> u64 {
    let secs = (us / 1_000_000).min(u64::from(u32::MAX));
    let rem = us % 1_000_000;
    let frac = (rem << 32) / 1_000_000;
    (secs << 32) | frac
}

/// A STATUS message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Status {
    /// 1 OK, 2 unknown error, … (OpenIGTLink's status code list).
    pub code: u16,
    pub subcode: i64,
    /// At most 20 bytes on the wire.
    pub error_name: String,
    pub message: String,
}

impl Status {
    pub const CODE_OK: u16 = 1;

    pub fn ok(message: impl Into<String>) -> Self {
        Status {
            code: Self::CODE_OK,
            subcode: 0,
            error_name: String::new(),
            message: message.into(),
        }
    }
}

/// The OpenIGTLink messages this crate understands.
#[derive(Debug, Clone, PartialEq)]
pub enum Message {
    Image(Volume),
    Status(Status),
    /// GET_IMAGE: ask for one image (empty content).
    GetImage,
    /// STT_IMAGE: ask for a stream of images (empty content).
    StartImage,
    /// STP_IMAGE: stop the stream (empty content).
    StopImage,
    /// RTS_IMAGE: the answer to STT/STP; status 0 = success, 1 = error.
    RtsImage {
        status: u8,
    },
    /// Any other type, skipped by its body size without being read.
    Unknown {
        type_name: String,
        device: String,
        body_size: u64,
    },
}

impl Message {
    /// The type name on the wire (`None` for [`Message::Unknown`], which cannot be sent).
    pub fn type_name(&self) -> Option<&'static str> {
        Some(match self {
            Message::Image(_) => "IMAGE",
            Message::Status(_) => "STATUS",
            Message::GetImage => "GET_IMAGE",
            Message::StartImage => "STT_IMAGE",
            Message::StopImage => "STP_IMAGE",
            Message::RtsImage { .. } => "RTS_IMAGE",
            Message::Unknown { .. } => return None,
        })
    }
}

fn is_known_type(t: &str) -> bool {
    matches!(
        t,
        "IMAGE" | "STATUS" | "GET_IMAGE" | "STT_IMAGE" | "STP_IMAGE" | "RTS_IMAGE"
    )
}

/// OpenIGTLink IMAGE scalar types.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum IgtlScalar {
    I8 = 2,
    U8 = 3,
    I16 = 4,
    U16 = 5,
    I32 = 6,
    U32 = 7,
    F32 = 10,
    F64 = 11,
}

impl IgtlScalar {
    pub fn from_code(c: u8) -> Option<Self> {
        Some(match c {
            2 => IgtlScalar::I8,
            3 => IgtlScalar::U8,
            4 => IgtlScalar::I16,
            5 => IgtlScalar::U16,
            6 => IgtlScalar::I32,
            7 => IgtlScalar::U32,
            10 => IgtlScalar::F32,
            11 => IgtlScalar::F64,
            _ => return None,
        })
    }

    pub const fn size(self) -> usize {
        match self {
            IgtlScalar::I8 | IgtlScalar::U8 => 1,
            IgtlScalar::I16 | IgtlScalar::U16 => 2,
            IgtlScalar::I32 | IgtlScalar::U32 | IgtlScalar::F32 => 4,
            IgtlScalar::F64 => 8,
        }
    }

    /// The in-memory type it is converted to.
    pub const fn target(self) -> ScalarType {
        match self {
            IgtlScalar::I8 | IgtlScalar::U8 => ScalarType::U8,
            IgtlScalar::I16 | IgtlScalar::U16 => ScalarType::U16,
            _ => ScalarType::F32,
        }
    }
}

/// Parses the 58-byte header. The type name must be printable ASCII (it decides how the body is
/// read); the device name is taken as UTF-8 with anything unprintable replaced.
pub fn parse_header(b: &[u8; HEADER_LEN]) -> Result<Header, DecodeError> {
    let mut r = Reader::new(b, "OpenIGTLink header");
    let version = match r.be::<u16>()? {
        1 => HeaderVersion::V1,
        2 => HeaderVersion::V2,
        v => {
            return Err(DecodeError::Unsupported(format!(
                "OpenIGTLink header version {v} (known: 1, 2)"
            )));
        }
    };
    let type_raw = r.take(TYPE_LEN)?;
    let type_bytes = until_nul(type_raw);
    if type_bytes.is_empty() || !type_bytes.iter().all(|b| (0x20..=0x7E).contains(b)) {
        return Err(DecodeError::Invalid(format!(
            "message type name {:?} is empty or not printable ASCII",
            String::from_utf8_lossy(type_bytes)
        )));
    }
    let type_name = String::from_utf8_lossy(type_bytes).into_owned();
    let device: String = String::from_utf8_lossy(until_nul(r.take(DEVICE_LEN)?))
        .chars()
        .map(|c| if c.is_control() { '\u{FFFD}' } else { c })
        .collect();
    Ok(Header {
        version,
        type_name,
        device,
        timestamp: r.be::<u64>()?,
        body_size: r.be::<u64>()?,
        crc: r.be::<u64>()?,
        message_id: 0,
        metadata: Vec::new(),
    })
}

fn until_nul(b: &[u8]) -> &[u8] {
    match b.iter().position(|&c| c == 0) {
        Some(n) => &b[..n],
        None => b,
    }
}

/// Where the content lies in a body, and the v3 envelope around it.
struct Envelope {
    content: std::ops::Range<usize>,
    message_id: u32,
    metadata: Vec<(String, String)>,
}

fn parse_envelope(
    version: HeaderVersion,
    body: &[u8],
    limits: &Limits,
) -> Result<Envelope, DecodeError> {
    if version == HeaderVersion::V1 {
        return Ok(Envelope {
            content: 0..body.len(),
            message_id: 0,
            metadata: Vec::new(),
        });
    }
    let mut r = Reader::new(body, "extended header");
    let ext_len = usize::from(r.be::<u16>()?);
    let meta_header_len = usize::from(r.be::<u16>()?);
    let meta_len = u64::from(r.be::<u32>()?);
    let message_id = r.be::<u32>()?;
    if ext_len < EXT_HEADER_LEN || ext_len > body.len() {
        return Err(DecodeError::Invalid(format!(
            "extended header size {ext_len} (must be ≥ {EXT_HEADER_LEN} and within the {}-byte body)",
            body.len()
        )));
    }
    if meta_len > limits.max_metadata_bytes {
        return Err(DecodeError::LimitExceeded {
            what: "metadata size",
            value: meta_len,
            limit: limits.max_metadata_bytes,
        });
    }
    let content_len = (body.len() as u64)
        .checked_sub(ext_len as u64 + meta_header_len as u64 + meta_len)
        .ok_or_else(|| {
            DecodeError::Invalid(format!(
                "metadata header size {meta_header_len} and metadata size {meta_len} point past the {}-byte body",
                body.len()
            ))
        })? as usize;
    let meta_start = ext_len + content_len;
    let metadata = parse_metadata(
        &body[meta_start..meta_start + meta_header_len],
        &body[meta_start + meta_header_len..],
        limits,
    )?;
    Ok(Envelope {
        content: ext_len..meta_start,
        message_id,
        metadata,
    })
}

fn parse_metadata(
    index: &[u8],
    data: &[u8],
    limits: &Limits,
) -> Result<Vec<(String, String)>, DecodeError> {
    if index.is_empty() {
        if !data.is_empty() {
            return Err(DecodeError::Invalid(format!(
                "{} bytes of metadata but no metadata header",
                data.len()
            )));
        }
        return Ok(Vec::new());
    }
    let mut r = Reader::new(index, "metadata header");
    let count = r.be::<u16>()?;
    if u32::from(count) > limits.max_metadata_entries {
        return Err(DecodeError::LimitExceeded {
            what: "metadata entries",
            value: u64::from(count),
            limit: u64::from(limits.max_metadata_entries),
        });
    }
    if index.len() != 2 + 8 * usize::from(count) {
        return Err(DecodeError::Invalid(format!(
            "metadata header size {} does not match {count} entries (2 + 8 × count)",
            index.len()
        )));
    }
    let mut sizes = Vec::with_capacity(usize::from(count));
    let mut total = 0u64;
    for _ in 0..count {
        let key = usize::from(r.be::<u16>()?);
        let _encoding = r.be::<u16>()?;
        let value = r.be::<u32>()? as usize;
        total += key as u64 + value as u64;
        sizes.push((key, value));
    }
    if total != data.len() as u64 {
        return Err(DecodeError::Invalid(format!(
            "metadata entries claim {total} bytes, the metadata section holds {}",
            data.len()
        )));
    }
    let mut d = Reader::new(data, "metadata");
    let mut out = Vec::with_capacity(sizes.len());
    for (k, v) in sizes {
        let key = text(d.take(k)?, "metadata key")?;
        let value = String::from_utf8_lossy(d.take(v)?).into_owned();
        out.push((key, value));
    }
    Ok(out)
}

/// The checked IMAGE content header.
struct ImageHeader {
    scalar: IgtlScalar,
    big_endian: bool,
    frame: CoordinateFrame,
    size: [u32; 3],
    matrix: [f32; 12],
    sub_offset: [u32; 3],
    sub_size: [u32; 3],
}

fn parse_image_header(content: &[u8], limits: &Limits) -> Result<ImageHeader, DecodeError> {
    let mut r = Reader::new(content, "IMAGE header");
    let version = r.be::<u16>()?;
    if !(1..=2).contains(&version) {
        return Err(DecodeError::Unsupported(format!(
            "IMAGE header version {version} (known: 1, 2)"
        )));
    }
    let components = r.u8()?;
    if components != 1 {
        return Err(DecodeError::Unsupported(format!(
            "IMAGE with {components} components (only scalar images, 1 component)"
        )));
    }
    let code = r.u8()?;
    let scalar = IgtlScalar::from_code(code).ok_or_else(|| {
        DecodeError::Unsupported(format!(
            "IMAGE scalar type {code} (known: 2 i8, 3 u8, 4 i16, 5 u16, 6 i32, 7 u32, 10 f32, 11 f64)"
        ))
    })?;
    let big_endian = match r.u8()? {
        1 => true,
        2 => false,
        e => {
            return Err(DecodeError::Invalid(format!(
                "IMAGE endian {e} (1 big, 2 little)"
            )));
        }
    };
    let frame = match r.u8()? {
        1 => CoordinateFrame::Ras,
        2 => CoordinateFrame::Lps,
        c => {
            return Err(DecodeError::Invalid(format!(
                "IMAGE coordinate system {c} (1 RAS, 2 LPS)"
            )));
        }
    };
    let size = [r.be::<u16>()?, r.be::<u16>()?, r.be::<u16>()?].map(u32::from);
    let mut matrix = [0f32; 12];
    for m in &mut matrix {
        *m = r.be::<f32>()?;
    }
    let sub_offset = [r.be::<u16>()?, r.be::<u16>()?, r.be::<u16>()?].map(u32::from);
    let sub_size = [r.be::<u16>()?, r.be::<u16>()?, r.be::<u16>()?].map(u32::from);
    limits.check_dims(size)?;
    for a in 0..3 {
        if sub_size[a] == 0 || sub_offset[a] + sub_size[a] > size[a] {
            return Err(DecodeError::Invalid(format!(
                "subvolume offset {sub_offset:?} size {sub_size:?} does not lie inside the image size {size:?}"
            )));
        }
    }
    let count = limits.check_dims(sub_size)?;
    let expected = count * scalar.size() as u64;
    let actual = (content.len() - IMAGE_HEADER_LEN) as u64;
    if actual != expected {
        return Err(DecodeError::Invalid(format!(
            "IMAGE holds {actual} bytes of voxels, subvolume {sub_size:?} of {scalar:?} needs {expected}"
        )));
    }
    Ok(ImageHeader {
        scalar,
        big_endian,
        frame,
        size,
        matrix,
        sub_offset,
        sub_size,
    })
}

/// IMAGE matrix → (spacing, volume transform with the origin at voxel `sub_offset`).
fn image_geometry(h: &ImageHeader) -> Result<([f32; 3], [[f32; 4]; 4]), DecodeError> {
    let m = h.matrix.map(f64::from);
    if !m.iter().all(|x| x.is_finite()) {
        return Err(DecodeError::Invalid(format!(
            "IMAGE matrix is not finite: {:?}",
            h.matrix
        )));
    }
    let col = |a: usize| [m[3 * a], m[3 * a + 1], m[3 * a + 2]];
    let cols = [col(0), col(1), col(2)];
    let centre = col(3);
    let mut spacing = [0f64; 3];
    for a in 0..3 {
        let c = cols[a];
        spacing[a] = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
        if spacing[a] <= 0.0 || !spacing[a].is_finite() {
            return Err(DecodeError::Invalid(format!(
                "IMAGE axis {a} has zero length (the matrix's columns carry the spacing): {:?}",
                h.matrix
            )));
        }
    }
    let mut origin = centre;
    for a in 0..3 {
        // Full-grid origin, then shifted to the subvolume's first voxel.
        let steps = f64::from(h.sub_offset[a]) - (f64::from(h.size[a]) - 1.0) / 2.0;
        for (o, c) in origin.iter_mut().zip(cols[a]) {
            *o += c * steps;
        }
    }
    let mut t = crate::IDENTITY_TRANSFORM;
    for r in 0..3 {
        for a in 0..3 {
            t[r][a] = (cols[a][r] / spacing[a]) as f32;
        }
        t[r][3] = origin[r] as f32;
    }
    Ok((spacing.map(|s| s as f32), t))
}

type Crc64Digest = Digest;

/// Converts voxel bytes to the in-memory type, checksumming them in the same pass.
fn convert_voxels(
    src: &[u8],
    scalar: IgtlScalar,
    big: bool,
    digest: &mut Option<Crc64Digest>,
) -> Voxels {
    fn fused<T: Copy + Default>(
        src: &[u8],
        elem: usize,
        digest: &mut Option<Crc64Digest>,
        mut conv: impl FnMut(&[u8], &mut [T]),
    ) -> Vec<T> {
        let mut out = vec![T::default(); src.len() / elem];
        for (s, d) in src
            .chunks(FUSED_CHUNK)
            .zip(out.chunks_mut(FUSED_CHUNK / elem))
        {
            if let Some(dg) = digest.as_mut() {
                dg.update(s);
            }
            conv(s, d);
        }
        out
    }
    let native_order = big == cfg!(target_endian = "big");
    fn u16s(b: &[u8], big: bool) -> impl Iterator<Item = u16> + '_ {
        b.chunks_exact(2).map(move |c| {
            let a = [c[0], c[1]];
            if big {
                u16::from_be_bytes(a)
            } else {
                u16::from_le_bytes(a)
            }
        })
    }
    fn u32s(b: &[u8], big: bool) -> impl Iterator<Item = u32> + '_ {
        b.chunks_exact(4).map(move |c| {
            let a = [c[0], c[1], c[2], c[3]];
            if big {
                u32::from_be_bytes(a)
            } else {
                u32::from_le_bytes(a)
            }
        })
    }
    const U32_RANGE: f64 = u32::MAX as f64;
    match scalar {
        IgtlScalar::U8 => {
            // No zero-fill: the vector is written once, by the copy.
            let mut v = Vec::with_capacity(src.len());
            for s in src.chunks(FUSED_CHUNK) {
                if let Some(dg) = digest.as_mut() {
                    dg.update(s);
                }
                v.extend_from_slice(s);
            }
            Voxels::U8(v)
        }
        IgtlScalar::I8 => Voxels::U8(fused(src, 1, digest, |s, d| {
            d.iter_mut().zip(s).for_each(|(d, s)| *d = s ^ 0x80)
        })),
        IgtlScalar::U16 => Voxels::U16(fused(src, 2, digest, |s, d: &mut [u16]| {
            if native_order {
                bytemuck::cast_slice_mut(d).copy_from_slice(s);
            } else {
                d.iter_mut().zip(u16s(s, big)).for_each(|(d, v)| *d = v);
            }
        })),
        IgtlScalar::I16 => Voxels::U16(fused(src, 2, digest, |s, d: &mut [u16]| {
            d.iter_mut()
                .zip(u16s(s, big))
                .for_each(|(d, v)| *d = v ^ 0x8000)
        })),
        IgtlScalar::U32 => Voxels::F32(fused(src, 4, digest, |s, d: &mut [f32]| {
            d.iter_mut()
                .zip(u32s(s, big))
                .for_each(|(d, v)| *d = (f64::from(v) / U32_RANGE) as f32)
        })),
        IgtlScalar::I32 => Voxels::F32(fused(src, 4, digest, |s, d: &mut [f32]| {
            d.iter_mut().zip(u32s(s, big)).for_each(|(d, v)| {
                // Two's complement bits ^ sign bit = value + 2³¹, as unsigned.
                *d = (f64::from(v ^ 0x8000_0000) / U32_RANGE) as f32
            })
        })),
        IgtlScalar::F32 => Voxels::F32(fused(src, 4, digest, |s, d: &mut [f32]| {
            if native_order {
                bytemuck::cast_slice_mut(d).copy_from_slice(s);
            } else {
                d.iter_mut()
                    .zip(u32s(s, big))
                    .for_each(|(d, v)| *d = f32::from_bits(v));
            }
        })),
        IgtlScalar::F64 => Voxels::F32(fused(src, 8, digest, |s, d: &mut [f32]| {
            d.iter_mut().zip(s.chunks_exact(8)).for_each(|(d, c)| {
                let mut a = [0u8; 8];
                a.copy_from_slice(c);
                let v = if big {
                    f64::from_be_bytes(a)
                } else {
                    f64::from_le_bytes(a)
                };
                *d = v as f32;
            })
        })),
    }
}

/// Decodes a complete body for a known type. Errors here leave the stream in step.
fn decode_body(header: &mut Header, body: &[u8], limits: &Limits) -> Result<Message, DecodeError> {
    let verify = limits.verify_igtl_crc;
    let expected = header.crc;
    let crc_error = || {
        if !verify {
            return None;
        }
        let actual = crc64_igtl(body);
        (actual != expected).then_some(DecodeError::Checksum { expected, actual })
    };
    // A checksum mismatch explains any structural error, so it is reported instead.
    let explain = |e: DecodeError| crc_error().unwrap_or(e);
    let env = match parse_envelope(header.version, body, limits) {
        Ok(env) => env,
        Err(e) => return Err(explain(e)),
    };
    header.message_id = env.message_id;
    header.metadata = env.metadata;
    let content = &body[env.content.clone()];
    if header.type_name == "IMAGE" {
        let ih = match parse_image_header(content, limits) {
            Ok(h) => h,
            Err(e) => return Err(explain(e)),
        };
        let voxel_start = env.content.start + IMAGE_HEADER_LEN;
        let voxel_end = env.content.end;
        let mut digest = verify.then(crc64_digest);
        if let Some(d) = digest.as_mut() {
            d.update(&body[..voxel_start]);
        }
        let voxels = convert_voxels(
            &body[voxel_start..voxel_end],
            ih.scalar,
            ih.big_endian,
            &mut digest,
        );
        if let Some(mut d) = digest {
            d.update(&body[voxel_end..]);
            let actual = d.finalize();
            if actual != expected {
                return Err(DecodeError::Checksum { expected, actual });
            }
        }
        let (spacing, transform) = image_geometry(&ih)?;
        let v = Volume {
            stream: header.device.clone(),
            sequence: u64::from(header.message_id),
            timestamp_us: header.timestamp_us(),
            dims: ih.sub_size,
            spacing,
            transform,
            frame: ih.frame,
            acoustic: None,
            voxels,
        };
        v.validate()
            .map_err(|e| DecodeError::Invalid(format!("IMAGE: {e}")))?;
        return Ok(Message::Image(v));
    }
    if let Some(e) = crc_error() {
        return Err(e);
    }
    let mut r = Reader::new(content, "message content");
    Ok(match header.type_name.as_str() {
        "STATUS" => {
            let code = r.be::<u16>()?;
            let subcode = r.be::<u64>()? as i64;
            let name = until_nul(r.take(20)?);
            let rest = r.take(r.remaining())?;
            Status {
                code,
                subcode,
                error_name: String::from_utf8_lossy(name).into_owned(),
                message: String::from_utf8_lossy(until_nul(rest)).into_owned(),
            }
            .into()
        }
        "GET_IMAGE" => Message::GetImage,
        "STT_IMAGE" => Message::StartImage,
        "STP_IMAGE" => Message::StopImage,
        "RTS_IMAGE" => Message::RtsImage { status: r.u8()? },
        other => Message::Unknown {
            type_name: other.to_owned(),
            device: header.device.clone(),
            body_size: header.body_size,
        },
    })
}

impl From<Status> for Message {
    fn from(s: Status) -> Self {
        Message::Status(s)
    }
}

/// Decodes one message from the front of `src`, stateless; the whole body is awaited, also for
/// unknown types (the codec skips those without buffering).
///
/// `Ok(None)`: more bytes needed, nothing consumed. A header error (bad version, type name,
/// body size over the limit) consumes nothing and is fatal: the connection cannot be read on.
/// A body error consumes the message; the next call decodes the next one.
pub fn decode(
    src: &mut BytesMut,
    limits: &Limits,
) -> Result<Option<(Header, Message)>, DecodeError> {
    let Some(mut header) = peek_header(src, limits)? else {
        return Ok(None);
    };
    let total = HEADER_LEN + header.body_size as usize;
    if src.len() < total {
        return Ok(None);
    }
    let result = if is_known_type(&header.type_name) {
        decode_body(&mut header, &src[HEADER_LEN..total], limits)
    } else {
        Ok(Message::Unknown {
            type_name: header.type_name.clone(),
            device: header.device.clone(),
            body_size: header.body_size,
        })
    };
    src.advance(total);
    result.map(|m| Some((header, m)))
}

/// Parses and checks the header at the front of `src` without consuming anything.
fn peek_header(src: &[u8], limits: &Limits) -> Result<Option<Header>, DecodeError> {
    let Some(raw) = src.first_chunk::<HEADER_LEN>() else {
        return Ok(None);
    };
    let header = parse_header(raw)?;
    limits.check_body("OpenIGTLink body size", header.body_size)?;
    usize::try_from(header.body_size)
        .ok()
        .and_then(|b| b.checked_add(HEADER_LEN))
        .ok_or(DecodeError::LimitExceeded {
            what: "OpenIGTLink body size",
            value: header.body_size,
            limit: usize::MAX as u64,
        })?;
    Ok(Some(header))
}

/// A message to send, with its envelope.
#[derive(Debug, Clone, PartialEq)]
pub struct Outgoing {
    pub message: Message,
    /// Device name, at most 20 bytes.
    pub device: String,
    pub timestamp_us: u64,
    pub version: HeaderVersion,
    /// Header version 2 only.
    pub message_id: u32,
    /// Header version 2 only.
    pub metadata: Vec<(String, String)>,
}

impl Outgoing {
    /// A header-version-1 message; an image keeps its own timestamp.
    pub fn new(message: Message, device: impl Into<String>) -> Self {
        let timestamp_us = match &message {
            Message::Image(v) => v.timestamp_us,
            _ => 0,
        };
        Outgoing {
            message,
            device: device.into(),
            timestamp_us,
            version: HeaderVersion::V1,
            message_id: 0,
            metadata: Vec::new(),
        }
    }
}

/// Appends one message (no metadata, message id 0) to `dst`.
pub fn encode(
    msg: &Message,
    device: &str,
    timestamp_us: u64,
    version: HeaderVersion,
    dst: &mut BytesMut,
) -> Result<(), EncodeError> {
    encode_parts(msg, device, timestamp_us, version, 0, &[], dst)
}

/// Appends one message with its full envelope to `dst`.
pub fn encode_outgoing(out: &Outgoing, dst: &mut BytesMut) -> Result<(), EncodeError> {
    encode_parts(
        &out.message,
        &out.device,
        out.timestamp_us,
        out.version,
        out.message_id,
        &out.metadata,
        dst,
    )
}

fn encode_parts(
    msg: &Message,
    device: &str,
    timestamp_us: u64,
    version: HeaderVersion,
    message_id: u32,
    metadata: &[(String, String)],
    dst: &mut BytesMut,
) -> Result<(), EncodeError> {
    let type_name = msg
        .type_name()
        .ok_or_else(|| EncodeError::Invalid("an Unknown message cannot be encoded".into()))?;
    if device.len() > DEVICE_LEN {
        return Err(EncodeError::Invalid(format!(
            "device name {device:?} is {} bytes, over {DEVICE_LEN}",
            device.len()
        )));
    }
    if version == HeaderVersion::V1 && (!metadata.is_empty() || message_id != 0) {
        return Err(EncodeError::Invalid(
            "metadata and message ids need header version 2".into(),
        ));
    }
    let start = dst.len();
    dst.put_u16(version as u16);
    put_fixed(dst, type_name.as_bytes(), TYPE_LEN);
    put_fixed(dst, device.as_bytes(), DEVICE_LEN);
    dst.put_u64(timestamp_from_us(timestamp_us));
    dst.put_u64(0); // body size, patched
    dst.put_u64(0); // CRC, patched
    let body_start = dst.len();
    let mut meta_index = BytesMut::new();
    let mut meta_data = BytesMut::new();
    if version == HeaderVersion::V2 {
        if metadata.len() > usize::from(u16::MAX) {
            return Err(EncodeError::Invalid("over 65535 metadata entries".into()));
        }
        // The index count is written even with no metadata (header size 2), as the
        // OpenIGTLink library and pyigtl write it.
        meta_index.put_u16(metadata.len() as u16);
        for (k, v) in metadata {
            let key_len = u16::try_from(k.len())
                .map_err(|_| EncodeError::Invalid(format!("metadata key of {} bytes", k.len())))?;
            let value_len = u32::try_from(v.len()).map_err(|_| {
                EncodeError::Invalid(format!("metadata value of {} bytes", v.len()))
            })?;
            meta_index.put_u16(key_len);
            meta_index.put_u16(if v.is_ascii() {
                ENCODING_US_ASCII
            } else {
                ENCODING_UTF8
            });
            meta_index.put_u32(value_len);
            meta_data.put_slice(k.as_bytes());
            meta_data.put_slice(v.as_bytes());
        }
        let index_len = u16::try_from(meta_index.len())
            .map_err(|_| EncodeError::Invalid("metadata header over 65535 bytes".into()))?;
        let data_len = u32::try_from(meta_data.len())
            .map_err(|_| EncodeError::Invalid("metadata over 4 GiB".into()))?;
        dst.put_u16(EXT_HEADER_LEN as u16);
        dst.put_u16(index_len);
        dst.put_u32(data_len);
        dst.put_u32(message_id);
    }
    let content = encode_content(msg, dst);
    if let Err(e) = content {
        dst.truncate(start);
        return Err(e);
    }
    dst.put_slice(&meta_index);
    dst.put_slice(&meta_data);
    let body_len = (dst.len() - body_start) as u64;
    let crc = crc64_igtl(&dst[body_start..]);
    dst[start + OFFSET_BODY_SIZE..start + OFFSET_BODY_SIZE + 8]
        .copy_from_slice(&body_len.to_be_bytes());
    dst[start + OFFSET_CRC..start + OFFSET_CRC + 8].copy_from_slice(&crc.to_be_bytes());
    Ok(())
}

fn put_fixed(dst: &mut BytesMut, s: &[u8], len: usize) {
    dst.put_slice(s);
    dst.put_bytes(0, len - s.len());
}

fn encode_content(msg: &Message, dst: &mut BytesMut) -> Result<(), EncodeError> {
    match msg {
        Message::Image(v) => encode_image(v, dst),
        Message::Status(s) => {
            if s.error_name.len() > 20 {
                return Err(EncodeError::Invalid(format!(
                    "status error name {:?} is over 20 bytes",
                    s.error_name
                )));
            }
            dst.put_u16(s.code);
            dst.put_i64(s.subcode);
            put_fixed(dst, s.error_name.as_bytes(), 20);
            dst.put_slice(s.message.as_bytes());
            dst.put_u8(0);
            Ok(())
        }
        Message::GetImage | Message::StartImage | Message::StopImage => Ok(()),
        Message::RtsImage { status } => {
            dst.put_u8(*status);
            Ok(())
        }
        Message::Unknown { .. } => Err(EncodeError::Invalid(
            "an Unknown message cannot be encoded".into(),
        )),
    }
}

fn encode_image(v: &Volume, dst: &mut BytesMut) -> Result<(), EncodeError> {
    v.validate()
        .map_err(|e| EncodeError::Invalid(format!("volume is not well formed: {e}")))?;
    let mut size = [0u16; 3];
    for a in 0..3 {
        size[a] = u16::try_from(v.dims[a]).map_err(|_| {
            EncodeError::Invalid(format!(
                "dims {:?}: OpenIGTLink IMAGE axes are at most 65535",
                v.dims
            ))
        })?;
    }
    let code = match v.scalar_type() {
        ScalarType::U8 => IgtlScalar::U8,
        ScalarType::U16 => IgtlScalar::U16,
        ScalarType::F32 => IgtlScalar::F32,
    } as u8;
    dst.reserve(IMAGE_HEADER_LEN + v.byte_len());
    dst.put_u16(1);
    dst.put_u8(1);
    dst.put_u8(code);
    dst.put_u8(2); // little-endian voxels
    dst.put_u8(match v.frame {
        CoordinateFrame::Ras => 1,
        CoordinateFrame::Lps => 2,
    });
    for s in size {
        dst.put_u16(s);
    }
    let t = v.transform.map(|r| r.map(f64::from));
    let mut centre = [t[0][3], t[1][3], t[2][3]];
    for a in 0..3 {
        let half = f64::from(v.spacing[a]) * (f64::from(v.dims[a]) - 1.0) / 2.0;
        for (r, c) in centre.iter_mut().enumerate() {
            *c += t[r][a] * half;
        }
    }
    for a in 0..3 {
        for row in &t[..3] {
            dst.put_f32((row[a] * f64::from(v.spacing[a])) as f32);
        }
    }
    for c in centre {
        dst.put_f32(c as f32);
    }
    for _ in 0..3 {
        dst.put_u16(0);
    }
    for s in size {
        dst.put_u16(s);
    }
    crate::native::put_voxels_le(&v.voxels, dst);
    Ok(())
}

/// tokio-util codec for OpenIGTLink. Item: the header (with v3 metadata) and the message.
///
/// Unknown types are returned as [`Message::Unknown`] as soon as their header is in, and their
/// body is dropped as it arrives, never buffered. Body errors give [`CodecError::Frame`] and the
/// next message decodes; header errors give [`CodecError::Fatal`], returned again on every call.
#[derive(Debug, Clone)]
pub struct IgtlCodec {
    limits: Limits,
    discard: u64,
    poisoned: Option<DecodeError>,
    skipped_unknown: u64,
}

impl IgtlCodec {
    pub fn new(limits: Limits) -> Self {
        IgtlCodec {
            limits,
            discard: 0,
            poisoned: None,
            skipped_unknown: 0,
        }
    }

    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// The message at the front of `src` once its header is verified and before `decode`
    /// buffers its body: its size, the voxel bytes it can decode to (IMAGE: at most its body)
    /// and its device name. `None` while the header is incomplete, after a fatal header error,
    /// while a skipped body is being dropped, and for unknown types (dropped unbuffered).
    pub fn announced(&self, src: &[u8]) -> Option<Announced> {
        if self.poisoned.is_some() || self.discard > 0 {
            return None;
        }
        let h = peek_header(src, &self.limits).ok()??;
        if !is_known_type(&h.type_name) {
            return None;
        }
        Some(Announced {
            wire_bytes: HEADER_LEN.checked_add(usize::try_from(h.body_size).ok()?)?,
            voxel_bytes: if h.type_name == "IMAGE" {
                h.body_size
            } else {
                0
            },
            stream: h.device,
        })
    }

    /// Messages of unknown type skipped so far.
    pub fn skipped_unknown(&self) -> u64 {
        self.skipped_unknown
    }
}

impl Default for IgtlCodec {
    fn default() -> Self {
        IgtlCodec::new(Limits::default())
    }
}

impl Decoder for IgtlCodec {
    type Item = (Header, Message);
    type Error = CodecError;

    fn decode(&mut self, src: &mut BytesMut) -> Result<Option<(Header, Message)>, CodecError> {
        if let Some(e) = &self.poisoned {
            return Err(CodecError::Fatal(e.clone()));
        }
        crate::wire::discard(&mut self.discard, src);
        if self.discard > 0 {
            return Ok(None);
        }
        let mut header = match peek_header(src, &self.limits) {
            Ok(Some(h)) => h,
            Ok(None) => return Ok(None),
            Err(e) => {
                self.poisoned = Some(e.clone());
                return Err(CodecError::Fatal(e));
            }
        };
        let body = header.body_size as usize;
        if !is_known_type(&header.type_name) {
            let now = body.min(src.len() - HEADER_LEN);
            src.advance(HEADER_LEN + now);
            self.discard = (body - now) as u64;
            self.skipped_unknown += 1;
            let m = Message::Unknown {
                type_name: header.type_name.clone(),
                device: header.device.clone(),
                body_size: header.body_size,
            };
            return Ok(Some((header, m)));
        }
        let total = HEADER_LEN + body;
        if src.len() < total {
            // The body size passed the limits: reserving it is bounded.
            src.reserve(total - src.len());
            return Ok(None);
        }
        let result = decode_body(&mut header, &src[HEADER_LEN..total], &self.limits);
        src.advance(total);
        match result {
            Ok(m) => Ok(Some((header, m))),
            Err(e) => Err(CodecError::Frame(e)),
        }
    }

    fn decode_eof(&mut self, src: &mut BytesMut) -> Result<Option<(Header, Message)>, CodecError> {
        match self.decode(src)? {
            Some(m) => Ok(Some(m)),
            None => CodecError::at_end(src, "message"),
        }
    }
}

crate::error::encoders!(IgtlCodec, Outgoing, encode_outgoing);
