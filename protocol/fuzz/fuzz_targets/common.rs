//! What the fuzz targets share: small limits, feeding a codec the stream in chunks, and reading
//! a volume file after its header.
#![allow(dead_code)] // each target uses part of it

use bytes::BytesMut;
use protocol::file::{self, FileLimits, ReadOptions};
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

/// File limits small enough that no input can make a reader allocate much.
pub fn small_file_limits() -> FileLimits {
    FileLimits {
        max_header_bytes: 16 << 10,
        max_axis: 64,
        max_frames: 16,
        max_data_bytes: 1 << 20,
        max_data_files: 16,
    }
}

/// `parse_header` on the input, then the whole input read as a file called `name` (whose
/// extension picks the format), both under [`small_file_limits`].
pub fn header_then_file<T, E>(
    data: &[u8],
    name: &str,
    parse_header: impl Fn(&[u8], &FileLimits) -> Result<T, E>,
) {
    let limits = small_file_limits();
    let _ = parse_header(data, &limits);
    let opts = ReadOptions {
        limits,
        ..ReadOptions::default()
    };
    let _ = file::read_bytes(data, name, &opts);
}
