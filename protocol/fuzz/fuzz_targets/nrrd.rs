//! NRRD header parser and reader: `nrrd::parse_header` on the input, then the whole input read
//! as an attached file. Must never panic, hang or allocate past the (small) limits.
#![no_main]

mod common;

use libfuzzer_sys::fuzz_target;
use protocol::file::nrrd;

fuzz_target!(|data: &[u8]| {
    common::header_then_file(data, "fuzz.nrrd", nrrd::parse_header);
});
