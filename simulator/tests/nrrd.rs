//! NRRD round trips (3D and 4D) with the header fields 3D Slicer reads, and bounded reading of
//! bad files.

use protocol::{CoordinateFrame, ScalarType, Volume, Voxels};
use simulator::nrrd::{
    NrrdError, NrrdLimits, read_sequence_from, read_volume_from, write_sequence_to, write_volume_to,
};
use simulator::phantom::{PhantomKind, PhantomSpec, generate};

fn header_of(bytes: &[u8]) -> String {
    let end = bytes.windows(2).position(|w| w == b"\n\n").unwrap();
    String::from_utf8(bytes[..end].to_vec()).unwrap()
}

#[test]
fn volume_round_trip_keeps_voxels_geometry_and_metadata() {
    for scalar in [ScalarType::U8, ScalarType::U16, ScalarType::F32] {
        let spec = PhantomSpec {
            scalar,
            ..PhantomSpec::new(PhantomKind::Heart, [20, 18, 22])
        };
        let mut v = generate(&spec, 0.2, 7);
        v.sequence = 12;
        v.timestamp_us = 1_700_000_000_123_456;
        // A rotated frame (90° about z) and LPS, to check the direction columns.
        v.frame = CoordinateFrame::Lps;
        v.transform = [
            [0.0, -1.0, 0.0, 10.5],
            [1.0, 0.0, 0.0, -3.25],
            [0.0, 0.0, 1.0, 7.0],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let mut buf = Vec::new();
        write_volume_to(&mut buf, &v).unwrap();
        let h = header_of(&buf);
        assert!(h.starts_with("NRRD0004\n"));
        for line in [
            "dimension: 3",
            "space: left-posterior-superior",
            "sizes: 20 18 22",
            "kinds: domain domain domain",
            "endian: little",
            "encoding: raw",
            "space origin: (10.5,-3.25,7)",
        ] {
            assert!(h.lines().any(|l| l == line), "missing {line:?} in\n{h}");
        }
        let s = v.spacing;
        let dirs = format!(
            "space directions: ({},{},{}) ({},{},{}) (0,0,{})",
            0.0, s[0], 0.0, -s[1], 0.0, 0.0, s[2]
        );
        // f32 zero prints as "0", negative zero as "-0": normalise for the comparison.
        let got = h
            .lines()
            .find(|l| l.starts_with("space directions:"))
            .unwrap()
            .replace("-0,", "0,")
            .replace("-0)", "0)");
        assert_eq!(got, dirs.replace("-0,", "0,"));
        let back = read_volume_from(&mut buf.as_slice(), &NrrdLimits::default()).unwrap();
        assert_eq!(back, v, "{scalar}");
    }
}

#[test]
fn sequence_round_trip_in_slicer_seq_nrrd_convention() {
    let spec = PhantomSpec::new(PhantomKind::Heart, [16, 16, 16]);
    let frames: Vec<Volume> = (0..5u64)
        .map(|i| {
            let mut v = generate(&spec, i as f64 * 0.04, 1);
            v.sequence = 100 + i;
            v.timestamp_us = 1_700_000_000_000_000 + i * 40_000;
            v
        })
        .collect();
    let mut buf = Vec::new();
    write_sequence_to(&mut buf, &frames).unwrap();
    let h = header_of(&buf);
    for line in [
        "dimension: 4",
        "space: right-anterior-superior",
        "sizes: 16 16 16 5",
        "kinds: domain domain domain list",
        "labels: \"\" \"\" \"\" \"time\"",
        "DataNodeClassName:=vtkMRMLScalarVolumeNode",
        "axis 3 index type:=numeric",
        "axis 3 index values:=1700000000.000000 1700000000.040000 1700000000.080000 1700000000.120000 1700000000.160000",
    ] {
        assert!(h.lines().any(|l| l == line), "missing {line:?} in\n{h}");
    }
    assert!(
        h.lines()
            .any(|l| l.starts_with("space directions: (") && l.ends_with(") none")),
        "{h}"
    );
    assert_eq!(buf.len() - h.len() - 2, 5 * 16 * 16 * 16);
    let back = read_sequence_from(&mut buf.as_slice(), &NrrdLimits::default()).unwrap();
    assert_eq!(back, frames);
}

#[test]
fn reads_the_list_axis_first_layout_of_older_slicer_files() {
    // 2 frames of 2×1×1 u8, frames interleaved (list axis fastest).
    let mut file = b"NRRD0005\ntype: uint8\ndimension: 4\nspace: right-anterior-superior\nsizes: 2 2 1 1\nspace directions: none (2,0,0) (0,3,0) (0,0,4)\nkinds: list domain domain domain\nendian: little\nencoding: raw\nspace origin: (1,2,3)\naxis 0 index type:=numeric\naxis 0 index values:=0.5 1.5\n\n".to_vec();
    file.extend_from_slice(&[10, 20, 11, 21]);
    let f = read_sequence_from(&mut file.as_slice(), &NrrdLimits::default()).unwrap();
    assert_eq!(f.len(), 2);
    assert_eq!(f[0].voxels, Voxels::U8(vec![10, 11]));
    assert_eq!(f[1].voxels, Voxels::U8(vec![20, 21]));
    assert_eq!(f[1].timestamp_us, 1_500_000);
    assert_eq!(f[0].spacing, [2.0, 3.0, 4.0]);
    assert_eq!(f[0].transform[1][3], 2.0);
}

#[test]
fn bad_files_are_clear_errors() {
    let limits = NrrdLimits {
        max_header_bytes: 512,
        max_axis: 64,
        max_frames: 4,
        max_data_bytes: 1 << 20,
    };
    let head = |sizes: &str, extra: &str| {
        format!("NRRD0004\ntype: uint8\ndimension: 3\nsizes: {sizes}\nencoding: raw\n{extra}\n")
            .into_bytes()
    };
    let err = |bytes: &[u8]| read_volume_from(&mut &bytes[..], &limits).unwrap_err();
    assert!(matches!(err(b"P5\n2 2\n255\n"), NrrdError::NotNrrd(_)));
    assert!(matches!(
        err(&head("65 2 2", "")),
        NrrdError::TooLarge {
            what: "axis size",
            actual: 65,
            limit: 64
        }
    ));
    // Header without its blank line, growing past the limit.
    let mut long = b"NRRD0004\n".to_vec();
    long.extend(std::iter::repeat_n(b"# comment\n".as_slice(), 100).flatten());
    assert!(matches!(
        err(&long),
        NrrdError::TooLarge { what: "header", .. }
    ));
    // Data shorter than the header claims.
    let mut short = head("4 4 4", "");
    short.extend_from_slice(&[0; 10]);
    assert!(matches!(
        err(&short),
        NrrdError::Truncated {
            expected: 64,
            got: 10
        }
    ));
    assert!(matches!(
        err(&head("4 4 4", "data file: x.raw\n")),
        NrrdError::NotSupported(_)
    ));
    assert!(matches!(err(&head("4 4", "")), NrrdError::Invalid(_)));
    let gz = b"NRRD0004\ntype: uint8\ndimension: 3\nsizes: 1 1 1\nencoding: gzip\n\n".to_vec();
    assert!(matches!(err(&gz), NrrdError::NotSupported(_)));
    let sheared = head(
        "1 1 1",
        "space: RAS\nspace directions: (1,0,0) (1,1,0) (0,0,1)\n",
    );
    assert!(matches!(err(&sheared), NrrdError::NotSupported(_)));
    let i16 = b"NRRD0004\ntype: short\ndimension: 3\nsizes: 1 1 1\nencoding: raw\n\n\0\0".to_vec();
    assert!(matches!(err(&i16), NrrdError::NotSupported(_)));
    // Too many frames.
    let seq = b"NRRD0004\ntype: uint8\ndimension: 4\nsizes: 1 1 1 5\nkinds: domain domain domain list\nencoding: raw\n\n\0\0\0\0\0".to_vec();
    assert!(matches!(
        read_sequence_from(&mut seq.as_slice(), &limits).unwrap_err(),
        NrrdError::TooLarge {
            what: "frame count",
            actual: 5,
            ..
        }
    ));
}

#[test]
fn write_then_read_files_on_disk() {
    let dir = std::env::temp_dir().join(format!("sim-nrrd-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let v = generate(
        &PhantomSpec::clean(PhantomKind::MarschnerLobb, [9, 9, 9]),
        0.0,
        0,
    );
    let p = dir.join("ml.nrrd");
    simulator::nrrd::write_volume(&p, &v).unwrap();
    assert_eq!(simulator::nrrd::read_volume(&p).unwrap(), v);
    let q = dir.join("ml.seq.nrrd");
    simulator::nrrd::write_sequence(&q, &[v.clone(), v.clone()]).unwrap();
    assert_eq!(simulator::nrrd::read_sequence(&q).unwrap().len(), 2);
    // Mixed frames are refused.
    let other = generate(&PhantomSpec::clean(PhantomKind::Shell, [8, 9, 9]), 0.0, 0);
    assert!(matches!(
        simulator::nrrd::write_sequence(&q, &[v, other]),
        Err(NrrdError::MixedFrames(1))
    ));
    std::fs::remove_dir_all(&dir).unwrap();
}
