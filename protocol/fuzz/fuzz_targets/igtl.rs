//! OpenIGTLink decoder: the stateless `decode` over the whole input (with and without the CRC
//! check, so bodies are parsed too), then the codec fed in chunks (chunk size from the first
//! byte; the rest is the stream). Must never panic, hang or allocate past the (small) limits.
#![no_main]

use bytes::BytesMut;
use libfuzzer_sys::fuzz_target;
use protocol::{CodecError, IgtlCodec, Limits, igtl};
use tokio_util::codec::Decoder;

fn limits(verify_igtl_crc: bool) -> Limits {
    Limits {
        max_axis: 64,
        max_voxels: 64 * 64 * 64,
        max_body_bytes: 1 << 20,
        max_metadata_bytes: 4096,
        verify_igtl_crc,
        ..Limits::default()
    }
}

fuzz_target!(|data: &[u8]| {
    // The first byte sets the codec's chunk size; the rest is the stream.
    let Some((&chunk, data)) = data.split_first() else {
        return;
    };
    for verify in [true, false] {
        let limits = limits(verify);
        let mut buf = BytesMut::from(data);
        loop {
            let before = buf.len();
            match igtl::decode(&mut buf, &limits) {
                Ok(None) => break,
                // A header error consumes nothing: the stream cannot go on.
                _ if buf.len() == before => break,
                _ => {}
            }
        }
    }

    // CRC off so that random bodies reach the content parsers through the codec as well.
    let mut codec = IgtlCodec::new(limits(false));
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
