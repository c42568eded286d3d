//! The committed corpus of damaged files (`fixtures/files/damaged/`, made by
//! `fixtures/files/make_damaged.py`): every file is an error naming the file and saying why
//! (the text listed in `damaged/EXPECTED`), never a panic; every file of the folder is listed.

use std::collections::BTreeMap;
use std::path::Path;

use protocol::file::{self, FileLimits, ReadOptions};

#[test]
fn every_damaged_file_is_a_clear_error() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/files/damaged");
    let expected: BTreeMap<String, String> = std::fs::read_to_string(dir.join("EXPECTED"))
        .unwrap()
        .lines()
        .filter_map(|l| l.split_once(": "))
        .map(|(k, v)| (k.to_owned(), v.to_owned()))
        .collect();
    let opts = ReadOptions {
        limits: FileLimits {
            max_header_bytes: 64 << 10,
            max_data_files: 1000,
            ..FileLimits::default()
        },
        ..ReadOptions::default()
    };
    let mut seen = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().into_owned();
        if name == "EXPECTED" {
            continue;
        }
        let want = expected
            .get(&name)
            .unwrap_or_else(|| panic!("{name} is not listed in EXPECTED"));
        let got = std::panic::catch_unwind(|| file::read(&path, &opts));
        let err = match got {
            Err(_) => panic!("{name}: panicked"),
            Ok(Ok(f)) => panic!(
                "{name}: read {} frame(s), expected an error",
                f.frames.len()
            ),
            Ok(Err(e)) => e.to_string(),
        };
        assert!(
            err.contains(want.as_str()),
            "{name}: {want:?} not in {err:?}"
        );
        assert!(
            err.contains(".raw") || err.contains(&name),
            "{name}: the error names no file: {err}"
        );
        // The same bytes from memory (no folder): an error too.
        let bytes = std::fs::read(&path).unwrap();
        assert!(
            file::read_bytes(&bytes, &name, &opts).is_err(),
            "{name} from memory"
        );
        seen += 1;
    }
    assert_eq!(seen, expected.len(), "files listed in EXPECTED are missing");
}
