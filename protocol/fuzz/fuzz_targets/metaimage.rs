//! MetaImage header parser and reader: `metaimage::parse_header` on the input, then the whole
//! input read as a `.mha`. Must never panic, hang or allocate past the (small) limits.
#![no_main]

use libfuzzer_sys::fuzz_target;
use protocol::file::{self, FileLimits, ReadOptions, metaimage};

fn limits() -> FileLimits {
    FileLimits {
        max_header_bytes: 16 << 10,
        max_axis: 64,
        max_frames: 16,
        max_data_bytes: 1 << 20,
        max_data_files: 16,
    }
}

fuzz_target!(|data: &[u8]| {
    let limits = limits();
    let _ = metaimage::parse_header(data, &limits);
    let opts = ReadOptions {
        limits,
        ..ReadOptions::default()
    };
    let _ = file::read_bytes(data, "fuzz.mha", &opts);
});
