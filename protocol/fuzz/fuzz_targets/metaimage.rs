//! MetaImage header parser and reader: `metaimage::parse_header` on the input, then the whole
//! input read as a `.mha`. Must never panic, hang or allocate past the (small) limits.
#![no_main]

mod common;

use libfuzzer_sys::fuzz_target;
use protocol::file::metaimage;

fuzz_target!(|data: &[u8]| {
    common::header_then_file(data, "fuzz.mha", metaimage::parse_header);
});
