//! MetaImage: round trips (.mha, .mhd + data, raw and compressed, 3D and 4D), hand-made
//! headers for every element type and byte order, detached lists and patterns, bad headers.

mod common;

use common::{Scratch, frames, volume};
use protocol::file::{
    self, Encoding, FileErrorKind, FileFormat, FileLimits, ReadOptions, SampleType, WriteOptions,
};
use protocol::{CoordinateFrame, ScalarType, Volume, Voxels};

fn opts() -> ReadOptions {
    ReadOptions::default()
}

/// World position (mm, in the volume's frame converted to LPS) of voxel `ijk`.
fn world_lps(v: &Volume, ijk: [f32; 3]) -> [f32; 3] {
    let t = &v.transform;
    let p: [f32; 3] = std::array::from_fn(|r| {
        (0..3).map(|a| t[r][a] * ijk[a] * v.spacing[a]).sum::<f32>() + t[r][3]
    });
    match v.frame {
        CoordinateFrame::Lps => p,
        CoordinateFrame::Ras => [-p[0], -p[1], p[2]],
    }
}

#[test]
fn round_trips_keep_voxels_and_world_geometry() {
    let dir = Scratch::new("mha-rt");
    for scalar in [ScalarType::U8, ScalarType::U16, ScalarType::F32] {
        for enc in [Encoding::Raw, Encoding::Gzip] {
            for name in ["v.mha", "v.mhd"] {
                for frame_kind in [CoordinateFrame::Lps, CoordinateFrame::Ras] {
                    let mut v = volume([7, 6, 5], scalar, 3);
                    v.frame = frame_kind;
                    let p = dir.path(name);
                    file::write_volume(&p, &v, &WriteOptions { encoding: enc }).unwrap();
                    let back = file::read(&p, &opts()).unwrap();
                    assert_eq!(back.format, FileFormat::MetaImage);
                    let b = &back.frames[0];
                    assert_eq!(b.voxels, v.voxels, "{scalar} {enc:?} {name}");
                    assert_eq!(
                        (b.dims, b.spacing, b.frame),
                        (v.dims, v.spacing, CoordinateFrame::Lps)
                    );
                    for ijk in [[0.0, 0.0, 0.0], [6.0, 5.0, 4.0], [1.0, 2.0, 3.0]] {
                        let (a, w) = (world_lps(b, ijk), world_lps(&v, ijk));
                        assert!(
                            a.iter().zip(w).all(|(x, y)| (x - y).abs() < 1e-4),
                            "{a:?} {w:?}"
                        );
                    }
                }
            }
        }
    }
    let text = std::fs::read_to_string(dir.path("v.mhd")).unwrap();
    for line in [
        "ObjectType = Image",
        "NDims = 3",
        "CompressedData = True",
        "ElementType = MET_FLOAT",
        "ElementDataFile = v.zraw",
    ] {
        assert!(text.lines().any(|l| l == line), "{line:?} not in\n{text}");
    }
}

#[test]
fn four_d_round_trip_with_frame_times() {
    let dir = Scratch::new("mha-4d");
    let frames = frames([5, 4, 3], ScalarType::U16, 4);
    for enc in [Encoding::Raw, Encoding::Gzip] {
        let p = dir.path("s.mha");
        file::write_sequence(&p, &frames, &WriteOptions { encoding: enc }).unwrap();
        let back = file::read(&p, &opts()).unwrap();
        assert!(back.is_sequence);
        assert_eq!(back.frames.len(), 4);
        for (b, f) in back.frames.iter().zip(&frames) {
            assert_eq!(b.voxels, f.voxels);
            assert_eq!(b.timestamp_us, f.timestamp_us);
        }
        let t = back.times_s.unwrap();
        assert!((t[3] - t[0] - 0.12).abs() < 1e-6, "{t:?}");
    }
}

fn header(ty: &str, extra: &str) -> String {
    format!(
        "ObjectType = Image\nNDims = 3\nDimSize = 4 1 1\nElementSpacing = 1 2 3\n{extra}ElementType = {ty}\nElementDataFile = LOCAL\n"
    )
}

#[test]
fn every_element_type_and_byte_order() {
    macro_rules! case {
        ($t:ty, $met:expr, $st:expr, $vals:expr) => {{
            let vals: [$t; 4] = $vals;
            for msb in [false, true] {
                let mut f = header(
                    $met,
                    &format!(
                        "BinaryDataByteOrderMSB = {}\n",
                        if msb { "True" } else { "False" }
                    ),
                )
                .into_bytes();
                for v in vals {
                    f.extend_from_slice(&if msb {
                        v.to_be_bytes()
                    } else {
                        v.to_le_bytes()
                    });
                }
                let r = file::read_bytes(&f, "t.mha", &opts()).unwrap();
                assert_eq!(r.mapping.stored, $st, "{}", $met);
                let v = &r.frames[0].voxels;
                let n: Vec<f32> = (0..4).map(|i| v.normalized(i)).collect();
                assert_eq!(n[0], 0.0, "{} {n:?}", $met);
                assert_eq!(n[3], 1.0, "{} {n:?}", $met);
                assert!(n[1] < n[2], "{} {n:?}", $met);
            }
        }};
    }
    case!(i8, "MET_CHAR", SampleType::I8, [-100, -1, 5, 100]);
    case!(u8, "MET_UCHAR", SampleType::U8, [0, 1, 5, 255]);
    case!(i16, "MET_SHORT", SampleType::I16, [-1024, -1, 5, 3071]);
    case!(u16, "MET_USHORT", SampleType::U16, [0, 1, 5, 65535]);
    case!(i32, "MET_INT", SampleType::I32, [-7, -1, 5, 9]);
    case!(i32, "MET_LONG", SampleType::I32, [-7, -1, 5, 9]);
    case!(u32, "MET_UINT", SampleType::U32, [2, 3, 5, 9]);
    case!(u32, "MET_ULONG", SampleType::U32, [2, 3, 5, 9]);
    case!(i64, "MET_LONG_LONG", SampleType::I64, [-7, -1, 5, 9]);
    case!(u64, "MET_ULONG_LONG", SampleType::U64, [2, 3, 5, 9]);
    case!(f32, "MET_FLOAT", SampleType::F32, [-7.0, -1.0, 5.0, 9.0]);
    case!(f64, "MET_DOUBLE", SampleType::F64, [-7.0, -1.0, 5.0, 9.0]);
}

#[test]
fn declared_window_ascii_data_header_size_and_lists() {
    // ElementMin / ElementMax as the window.
    let mut f = header("MET_SHORT", "ElementMin = 0\nElementMax = 100\n").into_bytes();
    for v in [-50i16, 0, 50, 200] {
        f.extend_from_slice(&v.to_le_bytes());
    }
    let r = file::read_bytes(&f, "w.mha", &opts()).unwrap();
    assert_eq!(r.frames[0].voxels, Voxels::U16(vec![0, 0, 32768, 65535]));
    // BinaryData = False: ASCII numbers.
    let f = header("MET_UCHAR", "BinaryData = False\n") + "1 2\n3 4\n";
    let r = file::read_bytes(f.as_bytes(), "a.mha", &opts()).unwrap();
    assert_eq!(r.frames[0].voxels, Voxels::U8(vec![1, 2, 3, 4]));
    // HeaderSize, LIST and patterns of detached files.
    let dir = Scratch::new("mha-detached");
    std::fs::write(dir.path("a.raw"), b"HDR\x01\x02").unwrap();
    std::fs::write(dir.path("b.raw"), b"HDR\x03\x04").unwrap();
    let h = "ObjectType = Image\nNDims = 3\nDimSize = 2 1 2\nHeaderSize = 3\nElementType = MET_UCHAR\nElementDataFile = LIST\na.raw\nb.raw\n";
    std::fs::write(dir.path("l.mhd"), h).unwrap();
    let r = file::read(dir.path("l.mhd"), &opts()).unwrap();
    assert_eq!(r.frames[0].voxels, Voxels::U8(vec![1, 2, 3, 4]));
    std::fs::write(dir.path("s01.raw"), [9u8, 8]).unwrap();
    std::fs::write(dir.path("s02.raw"), [7u8, 6]).unwrap();
    let h = "NDims = 3\nDimSize = 2 1 2\nHeaderSize = -1\nElementType = MET_UCHAR\nElementDataFile = s%02d.raw 1 2 1\n";
    std::fs::write(dir.path("p.mhd"), h).unwrap();
    let r = file::read(dir.path("p.mhd"), &opts()).unwrap();
    assert_eq!(r.frames[0].voxels, Voxels::U8(vec![9, 8, 7, 6]));
}

#[test]
fn bad_headers_name_the_field_and_the_allowed_values() {
    let limits = FileLimits {
        max_header_bytes: 1024,
        max_axis: 32,
        max_frames: 4,
        max_data_bytes: 1 << 16,
        max_data_files: 3,
    };
    let cases: Vec<(String, &str)> = vec![
        (header("MET_STRING", ""), "allowed MET_CHAR, MET_UCHAR"),
        (header("MET_FLOAT_ARRAY", ""), "vector voxels"),
        (header("MET_UCHAR", "ElementNumberOfChannels = 3\n"), "allowed 1"),
        (header("MET_UCHAR", "CompressedData = maybe\n"), "allowed True, False"),
        (header("MET_UCHAR", "TransformMatrix = 1 0 0 1 0 0 0 0 1\n"), "not orthogonal"),
        (header("MET_UCHAR", "TransformMatrix = 1 0 0\n"), "NDims² = 9 expected"),
        ("NDims = 3\nDimSize = 4 1 1\nElementSpacing = 1 0 1\nElementType = MET_UCHAR\nElementDataFile = LOCAL\n".into(), "must be positive"),
        (header("MET_UCHAR", "Offset = 1 nan 2\n"), "not a finite number"),
        ("ObjectType = Mesh\nNDims = 3\nElementDataFile = LOCAL\n".into(), "allowed Image"),
        ("ObjectType = Image\nNDims = 2\nElementDataFile = LOCAL\n".into(), "allowed 3 (a volume)"),
        ("NDims = 3\nDimSize = 33 1 1\nElementType = MET_UCHAR\nElementDataFile = LOCAL\n".into(), "x axis size is 33"),
        ("NDims = 4\nDimSize = 2 2 2 5\nElementType = MET_UCHAR\nElementDataFile = LOCAL\n".into(), "frame count is 5"),
        ("NDims = 4\nDimSize = 1 1 1 1000000000000\nElementSpacing = 1 1 1 0.1\nElementType = MET_UCHAR\nElementDataFile = LOCAL\n".into(), "frame count is 1000000000000"),
        ("NDims = 3\nDimSize = 1 1 1\nElementType = MET_UCHAR\nElementDataFile = f%d.raw -9223372036854775808 9223372036854775807 1\n".into(), "number of data files is 18446744073709551615"),
        ("NDims = 3\nDimSize = 32 32 32\nElementType = MET_DOUBLE\nElementDataFile = LOCAL\n".into(), "declared data size"),
        ("NDims = 3\nDimSize = 2 2\nElementType = MET_UCHAR\nElementDataFile = LOCAL\n".into(), "2 sizes for NDims 3"),
        ("NDims = 3\nDimSize = 2 2 2\nElementDataFile = LOCAL\n".into(), "field `ElementType` is missing"),
        ("NDims = 3\nDimSize = 2 2 2\nElementType = MET_UCHAR\nElementDataFile = x%d.raw 1 9 1\n".into(), "number of data files is 9"),
        ("NDims = 3\nDimSize = 2 2 2\nElementType = MET_UCHAR\nElementDataFile = LOCAL\n\x01".into(), "the data ends after 1 of the 8 bytes"),
        ("NDims = 3\nDimSize = 2 2 2\nElementType = MET_UCHAR\nCompressedData = True\nElementDataFile = LOCAL\nxx".into(), "zlib data"),
        ("NDims = 3\nno equals sign\n".into(), "not `Key = Value`"),
        (format!("NDims = 3\nComment = {}\n", "c".repeat(2000)), "header size (bytes)"),
    ];
    for (text, want) in cases {
        let e = file::read_bytes(
            text.as_bytes(),
            "bad.mha",
            &ReadOptions { limits, ..opts() },
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains(want), "{want:?} not in {e:?}");
    }
    let e = file::read_bytes(
        b"NDims = 3\nDimSize = 1 1 1\nElementType = MET_UCHAR\nElementDataFile = LOCAL\n",
        "x",
        &opts(),
    );
    assert!(matches!(
        e.unwrap_err().kind,
        FileErrorKind::Truncated {
            expected: 1,
            got: 0
        }
    ));
}
