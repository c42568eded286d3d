//! OpenIGTLink decoder: the stateless `decode` over the whole input (with and without the CRC
//! check, so bodies are parsed too), then the codec fed in chunks (chunk size from the first
//! byte; the rest is the stream). Must never panic, hang or allocate past the (small) limits.
#![no_main]

mod common;

use bytes::BytesMut;
use libfuzzer_sys::fuzz_target;
use protocol::{IgtlCodec, Limits, igtl};

fn limits(verify_igtl_crc: bool) -> Limits {
    Limits {
        verify_igtl_crc,
        ..common::small_limits()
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
    common::feed_in_chunks(IgtlCodec::new(limits(false)), data, chunk);
});
