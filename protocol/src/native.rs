//! The native frame format, version 1: our own little-endian framing for volumes and for the
//! control messages between a sender and the server. The byte-by-byte layout is the table in
//! `protocol/README.md`; the `OFFSET_*` constants below are that table, public so that fault
//! injectors can corrupt exactly the field they mean to.
//!
//! Every frame is: a 24-byte prefix common to all kinds (magic, version, kind, flags, header
//! length, payload length, payload CRC), the rest of the kind's header, a CRC-32C over the whole
//! header, then the payload. The header CRC lets the decoder trust the length fields before it
//! waits for (or allocates) a payload, and lets it tell a real frame from a stray magic while it
//! resynchronises.
//!
//! Error recovery (see [`NativeCodec`]):
//! - header CRC valid, payload bad (payload CRC mismatch, payload length ≠ dims × scalar size,
//!   dims over the limits, bad geometry, unknown kind): the frame's extent is known, it is skipped
//!   exactly and the next frame decodes;
//! - header untrustworthy (wrong version, header length out of range, header CRC mismatch, a
//!   payload length over `max_body_bytes`): the decoder skips the magic and scans for the next
//!   one, allocating nothing;
//! - bytes without a magic are skipped (reported once per run of garbage).

use bytes::{Buf, BufMut, BytesMut};
use tokio_util::codec::Decoder;

use crate::checksum::{FUSED_CHUNK, crc32c, crc32c_digest};
use crate::wire::{Reader, text};
use crate::{
    AcousticGeometry, Announced, CodecError, CoordinateFrame, DecodeError, EncodeError, Limits,
    ScalarType, Volume, Voxels,
};

/// First four bytes of every native frame. The first byte is not 0x00, so a listener can tell a
/// native frame from an OpenIGTLink header (whose big-endian version starts with 0x00).
pub const MAGIC: [u8; 4] = *b"E4DV";
/// The frame format version this module reads and writes.
pub const VERSION: u8 = 1;
/// The protocol version a [`Hello`] announces.
pub const PROTOCOL_VERSION: u16 = 1;

pub const OFFSET_MAGIC: usize = 0;
pub const OFFSET_VERSION: usize = 4;
pub const OFFSET_KIND: usize = 5;
pub const OFFSET_FLAGS: usize = 6;
pub const OFFSET_HEADER_LEN: usize = 8;
pub const OFFSET_PAYLOAD_LEN: usize = 12;
pub const OFFSET_PAYLOAD_CRC: usize = 20;
/// Size of the prefix every kind shares.
pub const PREFIX_LEN: usize = 24;
pub const OFFSET_STREAM_ID: usize = 24;
pub const OFFSET_SEQUENCE: usize = 28;
pub const OFFSET_TIMESTAMP: usize = 36;
pub const OFFSET_DIMS: usize = 44;
pub const OFFSET_SCALAR_TYPE: usize = 56;
pub const OFFSET_FRAME: usize = 57;
pub const OFFSET_NAME_LEN: usize = 58;
pub const OFFSET_SPACING: usize = 60;
pub const OFFSET_TRANSFORM: usize = 72;
pub const OFFSET_ACOUSTIC: usize = 136;
/// Where the stream name starts in a volume header.
pub const OFFSET_NAME: usize = 164;
/// The header CRC is the last 4 bytes of the header, at `header_len - HEADER_CRC_LEN`.
pub const HEADER_CRC_LEN: usize = 4;
/// Header length of a volume frame with an empty stream name (add the name's length otherwise).
pub const HEADER_LEN: usize = OFFSET_NAME + HEADER_CRC_LEN;
/// Header length of the control kinds (`Hello`, `Stats`, `Bye`): the prefix and the CRC.
pub const CONTROL_HEADER_LEN: usize = PREFIX_LEN + HEADER_CRC_LEN;
/// Longest stream name a volume frame carries (bytes of UTF-8).
pub const MAX_STREAM_NAME_LEN: usize = 255;
/// Longest header of any kind the decoder waits for; a longer claim is garbage.
pub const MAX_HEADER_LEN: usize = 4096;

pub const KIND_VOLUME: u8 = 1;
pub const KIND_HELLO: u8 = 2;
pub const KIND_STATS: u8 = 3;
pub const KIND_BYE: u8 = 4;

/// Volume flag bit 0: the acoustic geometry fields are meaningful.
pub const FLAG_ACOUSTIC: u16 = 1;

pub const SCALAR_U8: u8 = 1;
pub const SCALAR_U16: u8 = 2;
pub const SCALAR_F32: u8 = 3;
pub const FRAME_RAS: u8 = 1;
pub const FRAME_LPS: u8 = 2;

/// A client introducing itself (first message on a connection).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Hello {
    pub protocol_version: u16,
    /// Who is talking ("simulator 0.1", "PLUS bridge").
    pub client: String,
    /// Free-form feature names, e.g. "volume", "stats".
    pub capabilities: Vec<String>,
}

/// Named figures the server reports back (counters and rates).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Stats {
    pub entries: Vec<(String, f64)>,
}

/// Everything a native connection carries.
#[derive(Debug, Clone, PartialEq)]
pub enum NativeMessage {
    Volume(Volume),
    Hello(Hello),
    Stats(Stats),
    /// The sender is closing the connection on purpose.
    Bye {
        reason: String,
    },
}

/// The numeric stream id written for a stream name: 0 for the empty name, the name itself when
/// it is a canonical decimal in 1..=u32::MAX ("7"; the name field then stays empty), otherwise
/// the CRC-32C of its UTF-8. Every name round-trips: the decoder takes the name field when it is
/// not empty, "" for id 0, and the id in decimal otherwise.
pub fn stream_id(name: &str) -> u32 {
    if name.is_empty() {
        return 0;
    }
    match canonical_u32(name) {
        Some(id) => id,
        None => crc32c(name.as_bytes()),
    }
}

/// `s` as a canonical decimal in 1..=u32::MAX (no sign, no leading zeros).
fn canonical_u32(s: &str) -> Option<u32> {
    let n: u32 = s.parse().ok()?;
    (n != 0 && n.to_string() == s).then_some(n)
}

/// Appends one encoded frame to `dst`.
pub fn encode(msg: &NativeMessage, dst: &mut BytesMut) -> Result<(), EncodeError> {
    match msg {
        NativeMessage::Volume(v) => encode_volume(v, dst),
        NativeMessage::Hello(h) => {
            let mut p = BytesMut::new();
            p.put_u16_le(h.protocol_version);
            put_str16(&mut p, &h.client, "client name")?;
            put_count16(&mut p, h.capabilities.len(), "capabilities")?;
            for c in &h.capabilities {
                put_str16(&mut p, c, "capability")?;
            }
            encode_control(KIND_HELLO, &p, dst);
            Ok(())
        }
        NativeMessage::Stats(s) => {
            let mut p = BytesMut::new();
            put_count16(&mut p, s.entries.len(), "stats entries")?;
            for (k, v) in &s.entries {
                put_str16(&mut p, k, "stats key")?;
                p.put_f64_le(*v);
            }
            encode_control(KIND_STATS, &p, dst);
            Ok(())
        }
        NativeMessage::Bye { reason } => {
            encode_control(KIND_BYE, reason.as_bytes(), dst);
            Ok(())
        }
    }
}

fn put_str16(p: &mut BytesMut, s: &str, what: &str) -> Result<(), EncodeError> {
    let len = u16::try_from(s.len())
        .map_err(|_| EncodeError::Invalid(format!("{what} is {} bytes, over 65535", s.len())))?;
    p.put_u16_le(len);
    p.put_slice(s.as_bytes());
    Ok(())
}

fn put_count16(p: &mut BytesMut, n: usize, what: &str) -> Result<(), EncodeError> {
    let n =
        u16::try_from(n).map_err(|_| EncodeError::Invalid(format!("{n} {what}, over 65535")))?;
    p.put_u16_le(n);
    Ok(())
}

fn put_prefix(dst: &mut BytesMut, kind: u8, flags: u16, header_len: usize, payload: &[u8]) {
    dst.put_slice(&MAGIC);
    dst.put_u8(VERSION);
    dst.put_u8(kind);
    dst.put_u16_le(flags);
    dst.put_u32_le(header_len as u32);
    dst.put_u64_le(payload.len() as u64);
    dst.put_u32_le(crc32c(payload));
}

fn encode_control(kind: u8, payload: &[u8], dst: &mut BytesMut) {
    dst.reserve(CONTROL_HEADER_LEN + payload.len());
    let start = dst.len();
    put_prefix(dst, kind, 0, CONTROL_HEADER_LEN, payload);
    let crc = crc32c(&dst[start..]);
    dst.put_u32_le(crc);
    dst.put_slice(payload);
}

fn encode_volume(v: &Volume, dst: &mut BytesMut) -> Result<(), EncodeError> {
    v.validate()
        .map_err(|e| EncodeError::Invalid(format!("volume is not well formed: {e}")))?;
    let id = stream_id(&v.stream);
    let name = if canonical_u32(&v.stream).is_some() {
        ""
    } else {
        v.stream.as_str()
    };
    if name.len() > MAX_STREAM_NAME_LEN {
        return Err(EncodeError::Invalid(format!(
            "stream name is {} bytes, over {MAX_STREAM_NAME_LEN}",
            name.len()
        )));
    }
    let header_len = HEADER_LEN + name.len();
    let payload_len = v.byte_len();
    dst.reserve(header_len + payload_len);
    let start = dst.len();
    let flags = if v.acoustic.is_some() {
        FLAG_ACOUSTIC
    } else {
        0
    };
    // Prefix with a zero payload CRC; patched once the payload is written.
    dst.put_slice(&MAGIC);
    dst.put_u8(VERSION);
    dst.put_u8(KIND_VOLUME);
    dst.put_u16_le(flags);
    dst.put_u32_le(header_len as u32);
    dst.put_u64_le(payload_len as u64);
    dst.put_u32_le(0);
    dst.put_u32_le(id);
    dst.put_u64_le(v.sequence);
    dst.put_u64_le(v.timestamp_us);
    for d in v.dims {
        dst.put_u32_le(d);
    }
    dst.put_u8(match v.scalar_type() {
        ScalarType::U8 => SCALAR_U8,
        ScalarType::U16 => SCALAR_U16,
        ScalarType::F32 => SCALAR_F32,
    });
    dst.put_u8(match v.frame {
        CoordinateFrame::Ras => FRAME_RAS,
        CoordinateFrame::Lps => FRAME_LPS,
    });
    dst.put_u16_le(name.len() as u16);
    for s in v.spacing {
        dst.put_f32_le(s);
    }
    for x in v.transform.iter().flatten() {
        dst.put_f32_le(*x);
    }
    // Zeros without a geometry (the flag says which).
    for x in v.acoustic.map_or([0.0; 7], |g| g.fields()) {
        dst.put_f32_le(x);
    }
    dst.put_slice(name.as_bytes());
    dst.put_u32_le(0); // header CRC, patched below
    let payload_start = dst.len();
    put_voxels_le(&v.voxels, dst);
    let payload_crc = crc32c(&dst[payload_start..]);
    dst[start + OFFSET_PAYLOAD_CRC..start + OFFSET_PAYLOAD_CRC + 4]
        .copy_from_slice(&payload_crc.to_le_bytes());
    let crc_at = start + header_len - HEADER_CRC_LEN;
    let header_crc = crc32c(&dst[start..crc_at]);
    dst[crc_at..crc_at + 4].copy_from_slice(&header_crc.to_le_bytes());
    Ok(())
}

/// Writes voxels little-endian (one memcpy on little-endian machines).
pub(crate) fn put_voxels_le(voxels: &Voxels, dst: &mut BytesMut) {
    match voxels {
        Voxels::U8(v) => dst.put_slice(v),
        Voxels::U16(v) => {
            if cfg!(target_endian = "little") {
                dst.put_slice(bytemuck::cast_slice(v));
            } else {
                v.iter().for_each(|x| dst.put_u16_le(*x));
            }
        }
        Voxels::F32(v) => {
            if cfg!(target_endian = "little") {
                dst.put_slice(bytemuck::cast_slice(v));
            } else {
                v.iter().for_each(|x| dst.put_f32_le(*x));
            }
        }
    }
}

/// Recomputes both CRCs of an encoded frame in place, after a field was changed on purpose (a
/// fault injector that wants a well-checksummed frame with impossible dims). Returns false when
/// `frame` is not one complete frame.
pub fn reseal(frame: &mut [u8]) -> bool {
    if frame.len() < PREFIX_LEN || frame[..4] != MAGIC {
        return false;
    }
    let header_len = read_u32(frame, OFFSET_HEADER_LEN) as usize;
    let payload_len = read_u64(frame, OFFSET_PAYLOAD_LEN);
    if !(CONTROL_HEADER_LEN..=frame.len()).contains(&header_len)
        || (frame.len() - header_len) as u64 != payload_len
    {
        return false;
    }
    let payload_crc = crc32c(&frame[header_len..]);
    frame[OFFSET_PAYLOAD_CRC..OFFSET_PAYLOAD_CRC + 4].copy_from_slice(&payload_crc.to_le_bytes());
    let crc_at = header_len - HEADER_CRC_LEN;
    let header_crc = crc32c(&frame[..crc_at]);
    frame[crc_at..header_len].copy_from_slice(&header_crc.to_le_bytes());
    true
}

fn read_u32(b: &[u8], at: usize) -> u32 {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[at..at + 4]);
    u32::from_le_bytes(a)
}

fn read_u64(b: &[u8], at: usize) -> u64 {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[at..at + 8]);
    u64::from_le_bytes(a)
}

/// How far to skip after a bad frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Skip {
    /// The header was verified: skip exactly this many bytes (may be more than is buffered).
    Frame(u64),
    /// The header cannot be trusted: skip the magic and scan for the next one.
    Scan,
}

#[derive(Debug)]
enum Step {
    /// At least this many bytes (from the magic) are needed.
    NeedMore(usize),
    /// A decoded frame (boxed: a volume header is large) and its length in bytes.
    Frame(Box<NativeMessage>, usize),
    Bad(DecodeError, Skip),
}

/// Where the next full magic starts, or `Err(keep)`: no full magic, and bytes from `keep` on
/// may be the start of one.
fn find_magic(buf: &[u8]) -> Result<usize, usize> {
    let mut i = 0;
    while let Some(p) = buf[i..].iter().position(|&b| b == MAGIC[0]) {
        let at = i + p;
        let rest = &buf[at..];
        if rest.len() >= MAGIC.len() {
            if rest[..MAGIC.len()] == MAGIC {
                return Ok(at);
            }
        } else if MAGIC.starts_with(rest) {
            return Err(at);
        }
        i = at + 1;
    }
    Err(buf.len())
}

/// The header fields of a volume frame, checked against the limits.
struct VolumeHeader {
    stream: String,
    sequence: u64,
    timestamp_us: u64,
    dims: [u32; 3],
    scalar: ScalarType,
    frame: CoordinateFrame,
    spacing: [f32; 3],
    transform: [[f32; 4]; 4],
    acoustic: Option<AcousticGeometry>,
}

fn parse_volume_header(
    h: &[u8],
    flags: u16,
    payload_len: u64,
    limits: &Limits,
) -> Result<VolumeHeader, DecodeError> {
    if flags & !FLAG_ACOUSTIC != 0 {
        return Err(DecodeError::Unsupported(format!(
            "volume flags {flags:#06x} set bits other than bit 0 (acoustic geometry)"
        )));
    }
    let mut r = Reader::new(&h[OFFSET_STREAM_ID..], "volume header");
    let id = r.le::<u32>()?;
    let sequence = r.le::<u64>()?;
    let timestamp_us = r.le::<u64>()?;
    let dims = [r.le::<u32>()?, r.le::<u32>()?, r.le::<u32>()?];
    let scalar = match r.u8()? {
        SCALAR_U8 => ScalarType::U8,
        SCALAR_U16 => ScalarType::U16,
        SCALAR_F32 => ScalarType::F32,
        other => {
            return Err(DecodeError::Unsupported(format!(
                "scalar type code {other} (known: 1 u8, 2 u16, 3 f32)"
            )));
        }
    };
    let frame = match r.u8()? {
        FRAME_RAS => CoordinateFrame::Ras,
        FRAME_LPS => CoordinateFrame::Lps,
        other => {
            return Err(DecodeError::Invalid(format!(
                "coordinate frame code {other} (known: 1 RAS, 2 LPS)"
            )));
        }
    };
    let name_len = usize::from(r.le::<u16>()?);
    if name_len > MAX_STREAM_NAME_LEN || h.len() != HEADER_LEN + name_len {
        return Err(DecodeError::Invalid(format!(
            "stream name length {name_len} does not fit header length {} (expected {} + name, name ≤ {MAX_STREAM_NAME_LEN})",
            h.len(),
            HEADER_LEN
        )));
    }
    let spacing = [r.le::<f32>()?, r.le::<f32>()?, r.le::<f32>()?];
    let mut transform = [[0f32; 4]; 4];
    for row in &mut transform {
        for x in row.iter_mut() {
            *x = r.le::<f32>()?;
        }
    }
    let mut g = [0f32; 7];
    for x in &mut g {
        *x = r.le::<f32>()?;
    }
    let acoustic = (flags & FLAG_ACOUSTIC != 0).then_some(AcousticGeometry::from_fields(g));
    let name = text(r.take(name_len)?, "stream name")?;
    let count = limits.check_dims(dims)?;
    let expected = count
        .checked_mul(scalar.size() as u64)
        .ok_or_else(|| DecodeError::Invalid("voxel payload size overflows".into()))?;
    if payload_len != expected {
        return Err(DecodeError::Invalid(format!(
            "payload length {payload_len} but dims {dims:?} of {scalar} need {expected} bytes"
        )));
    }
    Ok(VolumeHeader {
        stream: match (name.is_empty(), id) {
            (false, _) => name,
            (true, 0) => String::new(),
            (true, id) => id.to_string(),
        },
        sequence,
        timestamp_us,
        dims,
        scalar,
        frame,
        spacing,
        transform,
        acoustic,
    })
}

/// Copies little-endian voxel bytes into a new voxel vector and checksums them in the same
/// pass (chunk by chunk, while each chunk is in cache). Returns the voxels and the CRC-32C.
fn copy_voxels_le(payload: &[u8], scalar: ScalarType) -> (Voxels, u32) {
    let mut digest = crc32c_digest();
    let n = payload.len() / scalar.size();
    let mut fill = |dst: &mut [u8]| {
        for (s, d) in payload.chunks(FUSED_CHUNK).zip(dst.chunks_mut(FUSED_CHUNK)) {
            digest.update(s);
            d.copy_from_slice(s);
        }
    };
    let voxels = match scalar {
        ScalarType::U8 => {
            // No zero-fill: the vector is written once, by the copy.
            let mut v = Vec::with_capacity(n);
            for s in payload.chunks(FUSED_CHUNK) {
                digest.update(s);
                v.extend_from_slice(s);
            }
            Voxels::U8(v)
        }
        ScalarType::U16 => {
            let mut v = vec![0u16; n];
            fill(bytemuck::cast_slice_mut(&mut v));
            if cfg!(target_endian = "big") {
                v.iter_mut().for_each(|x| *x = u16::from_le(*x));
            }
            Voxels::U16(v)
        }
        ScalarType::F32 => {
            let mut v = vec![0f32; n];
            fill(bytemuck::cast_slice_mut(&mut v));
            if cfg!(target_endian = "big") {
                v.iter_mut()
                    .for_each(|x| *x = f32::from_bits(u32::from_le(x.to_bits())));
            }
            Voxels::F32(v)
        }
    };
    (voxels, digest.finalize() as u32)
}

fn parse_control(kind: u8, p: &[u8], limits: &Limits) -> Result<NativeMessage, DecodeError> {
    let mut r = Reader::new(p, "control payload");
    let check_count = |n: u16, what: &'static str| {
        if u32::from(n) > limits.max_metadata_entries {
            Err(DecodeError::LimitExceeded {
                what,
                value: u64::from(n),
                limit: u64::from(limits.max_metadata_entries),
            })
        } else {
            Ok(())
        }
    };
    let msg = match kind {
        KIND_HELLO => {
            let protocol_version = r.le::<u16>()?;
            let n = usize::from(r.le::<u16>()?);
            let client = text(r.take(n)?, "client name")?;
            let count = r.le::<u16>()?;
            check_count(count, "hello capabilities")?;
            let mut capabilities = Vec::with_capacity(usize::from(count));
            for _ in 0..count {
                let n = usize::from(r.le::<u16>()?);
                capabilities.push(text(r.take(n)?, "capability")?);
            }
            NativeMessage::Hello(Hello {
                protocol_version,
                client,
                capabilities,
            })
        }
        KIND_STATS => {
            let count = r.le::<u16>()?;
            check_count(count, "stats entries")?;
            let mut entries = Vec::with_capacity(usize::from(count));
            for _ in 0..count {
                let n = usize::from(r.le::<u16>()?);
                let key = text(r.take(n)?, "stats key")?;
                entries.push((key, r.le::<f64>()?));
            }
            NativeMessage::Stats(Stats { entries })
        }
        _ => {
            let n = r.remaining();
            NativeMessage::Bye {
                reason: text(r.take(n)?, "bye reason")?,
            }
        }
    };
    if r.remaining() != 0 {
        return Err(DecodeError::Invalid(format!(
            "{} bytes left over after the control message",
            r.remaining()
        )));
    }
    Ok(msg)
}

/// A frame header verified by its CRC, its lengths checked against the limits: from here on
/// the lengths are the sender's and can be trusted.
struct Head {
    header_len: usize,
    /// Header and payload, bytes.
    total: usize,
    payload_len: u64,
    payload_crc: u32,
    /// The volume header of a volume frame; `None` for control frames.
    volume: Option<VolumeHeader>,
}

/// Verifies the header of the frame at the front of `buf` (which starts with a full magic):
/// `Err` is the step to take instead (more bytes, or a bad frame and how far to skip it).
fn head(buf: &[u8], limits: &Limits) -> Result<Head, Step> {
    if buf.len() < PREFIX_LEN {
        return Err(Step::NeedMore(PREFIX_LEN));
    }
    let version = buf[OFFSET_VERSION];
    if version != VERSION {
        return Err(Step::Bad(
            DecodeError::Unsupported(format!(
                "native frame version {version} (this build reads version {VERSION})"
            )),
            Skip::Scan,
        ));
    }
    let header_len = read_u32(buf, OFFSET_HEADER_LEN) as usize;
    if !(CONTROL_HEADER_LEN..=MAX_HEADER_LEN).contains(&header_len) {
        return Err(Step::Bad(
            DecodeError::Invalid(format!(
                "header length {header_len} outside {CONTROL_HEADER_LEN}..={MAX_HEADER_LEN}"
            )),
            Skip::Scan,
        ));
    }
    if buf.len() < header_len {
        return Err(Step::NeedMore(header_len));
    }
    let crc_at = header_len - HEADER_CRC_LEN;
    let stored = read_u32(buf, crc_at);
    let actual = crc32c(&buf[..crc_at]);
    if stored != actual {
        return Err(Step::Bad(
            DecodeError::Checksum {
                expected: u64::from(stored),
                actual: u64::from(actual),
            },
            Skip::Scan,
        ));
    }
    // From here on the header is the sender's: its lengths can be trusted.
    let kind = buf[OFFSET_KIND];
    let flags = u16::from_le_bytes([buf[OFFSET_FLAGS], buf[OFFSET_FLAGS + 1]]);
    let payload_len = read_u64(buf, OFFSET_PAYLOAD_LEN);
    let payload_crc = read_u32(buf, OFFSET_PAYLOAD_CRC);
    if let Err(e) = limits.check_body("native payload length", payload_len) {
        // An absurd length: skipping it exactly could mean waiting forever.
        return Err(Step::Bad(e, Skip::Scan));
    }
    let Some(total) = (header_len as u64)
        .checked_add(payload_len)
        .and_then(|t| usize::try_from(t).ok())
    else {
        return Err(Step::Bad(
            DecodeError::LimitExceeded {
                what: "native frame length",
                value: payload_len,
                limit: usize::MAX as u64,
            },
            Skip::Scan,
        ));
    };
    let skip = Skip::Frame(total as u64);
    let header = &buf[..header_len];
    let volume = match kind {
        KIND_VOLUME => match parse_volume_header(header, flags, payload_len, limits) {
            Ok(h) => Some(h),
            Err(e) => return Err(Step::Bad(e, skip)),
        },
        KIND_HELLO | KIND_STATS | KIND_BYE => {
            if header_len != CONTROL_HEADER_LEN || flags != 0 {
                return Err(Step::Bad(
                    DecodeError::Invalid(format!(
                        "control frame kind {kind} with header length {header_len} and flags {flags:#x} (expected {CONTROL_HEADER_LEN} and 0)"
                    )),
                    skip,
                ));
            }
            if payload_len > limits.max_metadata_bytes {
                return Err(Step::Bad(
                    DecodeError::LimitExceeded {
                        what: "control payload length",
                        value: payload_len,
                        limit: limits.max_metadata_bytes,
                    },
                    skip,
                ));
            }
            None
        }
        other => {
            return Err(Step::Bad(
                DecodeError::Unsupported(format!("native message kind {other}")),
                skip,
            ));
        }
    };
    Ok(Head {
        header_len,
        total,
        payload_len,
        payload_crc,
        volume,
    })
}

/// One decoding step over a buffer that starts with a full magic.
fn step(buf: &[u8], limits: &Limits) -> Step {
    let Head {
        header_len,
        total,
        payload_crc,
        volume: volume_header,
        ..
    } = match head(buf, limits) {
        Ok(h) => h,
        Err(step) => return step,
    };
    let kind = buf[OFFSET_KIND];
    let skip = Skip::Frame(total as u64);
    if buf.len() < total {
        return Step::NeedMore(total);
    }
    let payload = &buf[header_len..total];
    let mismatch = |actual: u32| DecodeError::Checksum {
        expected: u64::from(payload_crc),
        actual: u64::from(actual),
    };
    let msg = match volume_header {
        Some(h) => {
            let (voxels, actual) = copy_voxels_le(payload, h.scalar);
            if actual != payload_crc {
                return Step::Bad(mismatch(actual), skip);
            }
            let v = Volume {
                stream: h.stream,
                sequence: h.sequence,
                timestamp_us: h.timestamp_us,
                dims: h.dims,
                spacing: h.spacing,
                transform: h.transform,
                frame: h.frame,
                acoustic: h.acoustic,
                voxels,
            };
            if let Err(e) = v.validate() {
                return Step::Bad(DecodeError::Invalid(format!("volume: {e}")), skip);
            }
            NativeMessage::Volume(v)
        }
        None => {
            let actual = crc32c(payload);
            if actual != payload_crc {
                return Step::Bad(mismatch(actual), skip);
            }
            match parse_control(kind, payload, limits) {
                Ok(m) => m,
                Err(e) => return Step::Bad(e, skip),
            }
        }
    };
    Step::Frame(Box::new(msg), total)
}

/// Skips to the next magic in `src` (or to a possible partial magic at its end). Returns how
/// many bytes were dropped.
fn skip_to_magic(src: &mut BytesMut) -> usize {
    let n = match find_magic(src) {
        Ok(k) | Err(k) => k,
    };
    src.advance(n);
    n
}

/// Decodes one frame from the front of `src`, stateless.
///
/// `Ok(None)`: more bytes are needed (nothing consumed unless garbage was dropped — see below).
/// `Ok(Some)`: one frame, consumed. `Err`: a bad frame or garbage was consumed; call again to
/// go on with the next frame. Bytes before a magic are dropped and reported as
/// [`DecodeError::Invalid`]. A bad frame is skipped as far as the buffer allows; when its
/// remaining payload arrives later it shows up as garbage (the stateful [`NativeCodec`] skips
/// it silently instead).
pub fn decode(src: &mut BytesMut, limits: &Limits) -> Result<Option<NativeMessage>, DecodeError> {
    if src.is_empty() {
        return Ok(None);
    }
    let dropped = skip_to_magic(src);
    if dropped > 0 {
        return Err(DecodeError::Invalid(format!(
            "{dropped} bytes without a frame magic skipped"
        )));
    }
    if src.len() < MAGIC.len() {
        return Ok(None);
    }
    match step(src, limits) {
        Step::NeedMore(_) => Ok(None),
        Step::Frame(m, n) => {
            src.advance(n);
            Ok(Some(*m))
        }
        Step::Bad(e, skip) => {
            match skip {
                Skip::Frame(n) => {
                    src.advance(usize::try_from(n).unwrap_or(usize::MAX).min(src.len()))
                }
                Skip::Scan => {
                    src.advance(1);
                    skip_to_magic(src);
                }
            }
            Err(e)
        }
    }
}

/// Counters of what a [`NativeCodec`] has thrown away.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SkipCounters {
    /// Frames with a verified header that failed a later check.
    pub bad_frames: u64,
    /// Runs of bytes that did not form a frame (garbage, or a frame with a broken header).
    pub garbage_runs: u64,
    /// All bytes dropped, for either reason.
    pub bytes: u64,
}

/// tokio-util codec for native frames, with resynchronisation.
///
/// A bad frame gives one [`CodecError::Frame`]; the bytes are skipped (exactly, when the header
/// could be verified; by scanning for the next magic otherwise, silently and without
/// allocating) and the next good frame decodes. If more than [`Limits::max_resync_bytes`] are
/// scanned without a good frame the codec gives up with [`CodecError::Fatal`] and keeps
/// returning it.
///
/// With `FramedRead`: after any `Err` item the stream yields `None` once and then goes on
/// reading (tokio-util's behaviour); keep polling after a recoverable error.
#[derive(Debug, Clone)]
pub struct NativeCodec {
    limits: Limits,
    /// Bytes of a known-length bad frame still to drop.
    discard: u64,
    /// Scanning for a magic after an error was reported: stay silent until a good frame.
    resyncing: bool,
    scanned: u64,
    poisoned: Option<DecodeError>,
    counters: SkipCounters,
}

impl NativeCodec {
    pub fn new(limits: Limits) -> Self {
        NativeCodec {
            limits,
            discard: 0,
            resyncing: false,
            scanned: 0,
            poisoned: None,
            counters: SkipCounters::default(),
        }
    }

    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    pub fn counters(&self) -> SkipCounters {
        self.counters
    }

    /// The frame at the front of `src` once its header is verified and before `decode`
    /// buffers its payload: its size, the voxel bytes it can decode to and its stream.
    /// `None` while the header is incomplete or bad, while the rest of a skipped frame is
    /// being dropped, or when `src` does not start with a frame (garbage is dropped unbuffered).
    pub fn announced(&self, src: &[u8]) -> Option<Announced> {
        if self.poisoned.is_some() || self.discard > 0 || !src.starts_with(&MAGIC) {
            return None;
        }
        let h = head(src, &self.limits).ok()?;
        Some(Announced {
            wire_bytes: h.total,
            voxel_bytes: if h.volume.is_some() { h.payload_len } else { 0 },
            stream: h.volume.map(|v| v.stream).unwrap_or_default(),
        })
    }

    /// Accounts for scanned-over bytes; `Err` when the resync budget is spent.
    fn scanned(&mut self, n: usize) -> Result<(), CodecError> {
        self.counters.bytes += n as u64;
        self.scanned += n as u64;
        if self.scanned > self.limits.max_resync_bytes {
            let e = DecodeError::LimitExceeded {
                what: "bytes scanned without finding a good frame",
                value: self.scanned,
                limit: self.limits.max_resync_bytes,
            };
            self.poisoned = Some(e.clone());
            return Err(CodecError::Fatal(e));
        }
        Ok(())
    }
}

impl Default for NativeCodec {
    fn default() -> Self {
        NativeCodec::new(Limits::default())
    }
}

impl Decoder for NativeCodec {
    type Item = NativeMessage;
    type Error = CodecError;

    fn decode(&mut self, src: &mut BytesMut) -> Result<Option<NativeMessage>, CodecError> {
        if let Some(e) = &self.poisoned {
            return Err(CodecError::Fatal(e.clone()));
        }
        loop {
            self.counters.bytes += crate::wire::discard(&mut self.discard, src);
            if self.discard > 0 {
                return Ok(None);
            }
            if src.is_empty() {
                return Ok(None);
            }
            let dropped = skip_to_magic(src);
            if dropped > 0 {
                self.scanned(dropped)?;
                if !self.resyncing {
                    self.resyncing = true;
                    self.counters.garbage_runs += 1;
                    return Err(CodecError::Frame(DecodeError::Invalid(format!(
                        "{dropped} bytes without a frame magic skipped"
                    ))));
                }
            }
            if src.len() < MAGIC.len() {
                return Ok(None);
            }
            match step(src, &self.limits) {
                Step::NeedMore(total) => {
                    // Bounded: either a header (≤ MAX_HEADER_LEN) or a verified frame whose
                    // payload passed the limits.
                    src.reserve(total.saturating_sub(src.len()));
                    return Ok(None);
                }
                Step::Frame(m, n) => {
                    src.advance(n);
                    self.resyncing = false;
                    self.scanned = 0;
                    return Ok(Some(*m));
                }
                Step::Bad(e, Skip::Frame(n)) => {
                    let now = usize::try_from(n).unwrap_or(usize::MAX).min(src.len());
                    src.advance(now);
                    self.discard = n - now as u64;
                    self.counters.bytes += now as u64;
                    self.counters.bad_frames += 1;
                    self.resyncing = false;
                    self.scanned = 0;
                    return Err(CodecError::Frame(e));
                }
                Step::Bad(e, Skip::Scan) => {
                    src.advance(1);
                    self.scanned(1)?;
                    if !self.resyncing {
                        self.resyncing = true;
                        self.counters.garbage_runs += 1;
                        return Err(CodecError::Frame(e));
                    }
                    // A stray magic inside garbage: keep scanning silently.
                }
            }
        }
    }

    fn decode_eof(&mut self, src: &mut BytesMut) -> Result<Option<NativeMessage>, CodecError> {
        match self.decode(src)? {
            Some(m) => Ok(Some(m)),
            // Bytes skipped while looking for the next frame are not a frame cut short.
            None if self.resyncing => {
                src.clear();
                Ok(None)
            }
            None => CodecError::at_end(src, "frame"),
        }
    }
}

crate::error::encoders!(NativeCodec, NativeMessage, encode);
