//! Native decoder: the stateless `decode` over the whole input, then the codec fed in chunks
//! (chunk size from the first byte; the rest is the stream) so partial frames and resynchronisation are exercised.
//! Must never panic, hang or allocate past the (small) limits.
#![no_main]

mod common;

use bytes::BytesMut;
use libfuzzer_sys::fuzz_target;
use protocol::{NativeCodec, native};

fuzz_target!(|data: &[u8]| {
    // The first byte sets the codec's chunk size; the rest is the stream.
    let Some((&chunk, data)) = data.split_first() else {
        return;
    };
    let limits = common::small_limits();
    let mut buf = BytesMut::from(data);
    // Every call that does not wait consumes at least one byte.
    for _ in 0..=data.len() {
        if let Ok(None) = native::decode(&mut buf, &limits) {
            break;
        }
    }
    common::feed_in_chunks(NativeCodec::new(limits), data, chunk);
});
