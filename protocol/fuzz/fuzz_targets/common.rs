//! What both fuzz targets share: small limits, and feeding a codec the stream in chunks.

use bytes::BytesMut;
use protocol::{CodecError, Limits};
use tokio_util::codec::Decoder;

/// Limits small enough that no input can make a decoder allocate much.
pub fn small_limits() -> Limits {
    Limits {
        max_axis: 64,
        max_voxels: 64 * 64 * 64,
        max_body_bytes: 1 << 20,
        max_metadata_bytes: 4096,
        max_resync_bytes: 1 << 20,
        ..Limits::default()
    }
}

/// Feeds `data` to `codec` `chunk` bytes at a time (so partial messages and resynchronisation
/// are exercised), decoding everything each piece completes, then the end of the stream.
pub fn feed_in_chunks<C: Decoder<Error = CodecError>>(mut codec: C, data: &[u8], chunk: u8) {
    let mut buf = BytesMut::new();
    for piece in data.chunks(usize::from(chunk).max(1)) {
        buf.extend_from_slice(piece);
        loop {
            match codec.decode(&mut buf) {
                Ok(Some(_)) | Err(CodecError::Frame(_)) => {}
                Ok(None) | Err(_) => break,
            }
        }
    }
    let _ = codec.decode_eof(&mut buf);
}
