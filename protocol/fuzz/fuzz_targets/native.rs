//! Native decoder: the stateless `decode` over the whole input, then the codec fed in chunks
//! (chunk size from the first byte; the rest is the stream) so partial frames and resynchronisation are exercised.
//! Must never panic, hang or allocate past the (small) limits.
#![no_main]

use bytes::BytesMut;
use libfuzzer_sys::fuzz_target;
use protocol::{CodecError, Limits, NativeCodec, native};
use tokio_util::codec::Decoder;

fn limits() -> Limits {
    Limits {
        max_axis: 64,
        max_voxels: 64 * 64 * 64,
        max_body_bytes: 1 << 20,
        max_metadata_bytes: 4096,
        max_resync_bytes: 1 << 20,
        ..Limits::default()
    }
}

fuzz_target!(|data: &[u8]| {
    // The first byte sets the codec's chunk size; the rest is the stream.
    let Some((&chunk, data)) = data.split_first() else {
        return;
    };
    let limits = limits();
    let mut buf = BytesMut::from(data);
    // Every call that does not wait consumes at least one byte.
    for _ in 0..=data.len() {
        if let Ok(None) = native::decode(&mut buf, &limits) {
            break;
        }
    }

    let mut codec = NativeCodec::new(limits);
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
});
