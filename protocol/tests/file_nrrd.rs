//! NRRD: round trips (3D, sequences, raw and gzip, attached and detached) with the header
//! fields 3D Slicer reads; every scalar type in both byte orders through the intensity rule;
//! ASCII and hex data; detached lists and patterns, skips; geometry; bounded reading of bad
//! files; the growing sequence of the recorder.

mod common;

use common::{Scratch, frame, frames, nrrd_header, volume};
use protocol::file::{
    self, Encoding, FileErrorKind, FileFormat, FileLimits, FrameSelect, Intensity, ReadOptions,
    SampleType, Window, WindowSource, WriteOptions, nrrd,
};
use protocol::{CoordinateFrame, ScalarType, Voxels};

fn opts() -> ReadOptions {
    ReadOptions::default()
}

fn read_mem(bytes: &[u8]) -> Result<file::VolumeFile, file::FileError> {
    file::read_bytes(bytes, "mem.nrrd", &opts())
}

#[test]
fn volume_round_trip_keeps_voxels_geometry_and_metadata() {
    let dir = Scratch::new("nrrd-3d");
    for scalar in [ScalarType::U8, ScalarType::U16, ScalarType::F32] {
        for enc in [Encoding::Raw, Encoding::Gzip] {
            for name in ["v.nrrd", "v.nhdr"] {
                let v = volume([20, 18, 22], scalar, 12);
                let p = dir.path(name);
                file::write_volume(&p, &v, &WriteOptions { encoding: enc }).unwrap();
                let back = file::read(&p, &opts()).unwrap();
                assert_eq!(back.format, FileFormat::Nrrd);
                assert!(!back.is_sequence);
                assert_eq!(back.frames, vec![v.clone()], "{scalar} {enc:?} {name}");
                assert_eq!(back.mapping.intensity, Intensity::AsStored);
            }
        }
    }
    // The header lines Slicer reads.
    let v = volume([20, 18, 22], ScalarType::U16, 12);
    let p = dir.path("h.nrrd");
    file::write_volume(&p, &v, &WriteOptions::default()).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    let h = nrrd_header(&bytes);
    assert!(h.starts_with("NRRD0004\n"));
    for line in [
        "type: uint16",
        "dimension: 3",
        "space: left-posterior-superior",
        "sizes: 20 18 22",
        "space directions: (0,0.5,0) (-0.75,0,0) (0,0,1.25)",
        "kinds: domain domain domain",
        "endian: little",
        "encoding: raw",
        "space origin: (10.5,-3.25,7)",
        "echo4d sequence:=12",
        "echo4d timestamp_us:=1700000000603456",
        "echo4d stream:=probe 1",
    ] {
        assert!(h.lines().any(|l| l == line), "missing {line:?} in\n{h}");
    }
    // Detached: header + data file, the data is exactly the voxels.
    let d = std::fs::read(dir.path("v.raw.gz")).unwrap();
    assert_eq!(&d[..2], &[0x1f, 0x8b], "gzip magic");
}

#[test]
fn sequence_round_trip_in_slicer_seq_nrrd_convention() {
    let dir = Scratch::new("nrrd-seq");
    let frames = frames([16, 12, 8], ScalarType::U8, 5);
    for enc in [Encoding::Raw, Encoding::Gzip] {
        let p = dir.path("cycle.seq.nrrd");
        file::write_sequence(&p, &frames, &WriteOptions { encoding: enc }).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let h = nrrd_header(&bytes);
        for line in [
            "dimension: 4",
            "sizes: 16 12 8 5",
            "kinds: domain domain domain list",
            "labels: \"\" \"\" \"\" \"time\"",
            "units: \"\" \"\" \"\" \"s\"",
            "DataNodeClassName:=vtkMRMLScalarVolumeNode",
            "axis 3 index type:=numeric",
            "axis 3 index values:=1700000000.000000 1700000000.040000 1700000000.080000 1700000000.120000 1700000000.160000",
            "echo4d sequence:=100 101 102 103 104",
        ] {
            assert!(h.lines().any(|l| l == line), "missing {line:?} in\n{h}");
        }
        assert!(
            h.lines()
                .any(|l| l.starts_with("space directions: (") && l.ends_with(") none"))
        );
        if enc == Encoding::Raw {
            assert_eq!(bytes.len() - h.len() - 2, 5 * 16 * 12 * 8);
        }
        let back = file::read(&p, &opts()).unwrap();
        assert!(back.is_sequence);
        assert_eq!(back.frame_count, 5);
        assert_eq!(back.frames, frames);
        let t = back.times_s.unwrap();
        assert!((t[1] - t[0] - 0.04).abs() < 1e-6, "{t:?}");
        // One frame of it.
        let one = file::read(
            &p,
            &ReadOptions {
                frames: FrameSelect::One(3),
                ..opts()
            },
        )
        .unwrap();
        assert_eq!(
            (one.indices.as_slice(), &one.frames[0]),
            (&[3][..], &frames[3])
        );
        let e = file::read(
            &p,
            &ReadOptions {
                frames: FrameSelect::One(5),
                ..opts()
            },
        )
        .unwrap_err();
        assert!(
            matches!(
                e.kind,
                FileErrorKind::NoSuchFrame {
                    index: 5,
                    frames: 5
                }
            ),
            "{e}"
        );
    }
    // In memory: the same bytes as the file, read back whole.
    let p = dir.path("mem.seq.nrrd");
    file::write_sequence(&p, &frames, &WriteOptions::default()).unwrap();
    let mem = file::encode_sequence(
        &frames,
        FileFormat::Nrrd,
        &WriteOptions::default(),
        "mem.seq.nrrd",
    )
    .unwrap();
    assert_eq!(mem, std::fs::read(&p).unwrap());
    assert_eq!(read_mem(&mem).unwrap().frames, frames);
    // Frames of different grids do not make one sequence.
    let mut odd = frames.clone();
    odd[2] = frame([16, 12, 9], ScalarType::U8, 2);
    let e =
        file::write_sequence(dir.path("x.seq.nrrd"), &odd, &WriteOptions::default()).unwrap_err();
    assert!(
        matches!(
            e.kind,
            FileErrorKind::MixedFrames {
                index: 2,
                what: "dimensions"
            }
        ),
        "{e}"
    );
    assert!(!dir.path("x.seq.nrrd").exists());
    let e =
        file::encode_sequence(&odd, FileFormat::Nrrd, &WriteOptions::default(), "x").unwrap_err();
    assert!(
        matches!(e.kind, FileErrorKind::MixedFrames { index: 2, .. }),
        "{e}"
    );
}

#[test]
fn list_axis_first_layout_of_older_slicer_files() {
    // 2 frames of 2×1×1 u8, frames interleaved (list axis fastest), times in ms.
    let mut f = b"NRRD0005\ntype: uint8\ndimension: 4\nspace: right-anterior-superior\nsizes: 2 2 1 1\nspace directions: none (2,0,0) (0,3,0) (0,0,4)\nkinds: list domain domain domain\nlabels: \"time\" \"\" \"\" \"\"\nunits: \"ms\" \"\" \"\" \"\"\nendian: little\nencoding: raw\nspace origin: (1,2,3)\naxis 0 index type:=numeric\naxis 0 index values:=500 1500\n\n".to_vec();
    f.extend_from_slice(&[10, 20, 11, 21]);
    let r = read_mem(&f).unwrap();
    assert_eq!(r.frames.len(), 2);
    assert_eq!(r.frames[0].voxels, Voxels::U8(vec![10, 11]));
    assert_eq!(r.frames[1].voxels, Voxels::U8(vec![20, 21]));
    assert_eq!(r.times_s, Some(vec![0.5, 1.5]));
    assert_eq!(r.frames[1].timestamp_us, 1_500_000);
    assert_eq!(r.frames[0].spacing, [2.0, 3.0, 4.0]);
    assert_eq!(r.frames[0].transform[1][3], 2.0);
    // A "frame" index that is no time is no timestamp (cardiac phases 0, 1, 2, …).
    let g = String::from_utf8_lossy(&f)
        .replace("labels: \"time\"", "labels: \"frame\"")
        .replace("units: \"ms\" \"\" \"\" \"\"\n", "")
        .into_bytes();
    let mut g = g[..g.len() - 4].to_vec();
    g.extend_from_slice(&[10, 20, 11, 21]);
    assert_eq!(read_mem(&g).unwrap().times_s, None);
}

/// A hand-made attached NRRD of `n` samples of `ty` along x.
fn one_axis(ty: &str, endian: &str, enc: &str, extra: &str, data: &[u8]) -> Vec<u8> {
    let n = 4;
    let extra = if extra.is_empty() {
        String::new()
    } else {
        format!("{extra}\n")
    };
    let mut f = format!(
        "NRRD0004\ntype: {ty}\ndimension: 3\nsizes: {n} 1 1\nendian: {endian}\nencoding: {enc}\n{extra}\n"
    )
    .into_bytes();
    f.extend_from_slice(data);
    f
}

#[test]
fn every_scalar_type_in_both_byte_orders_follows_the_intensity_rule() {
    // Values −2, −1, 5, 13 (or 0, 1, 5, 13 unsigned): the stored range maps to 0 … max.
    macro_rules! case {
        ($t:ty, $name:expr, $vals:expr) => {{
            let vals: [$t; 4] = $vals;
            let mut out = Vec::new();
            for (endian, big) in [("little", false), ("big", true)] {
                let data: Vec<u8> = vals
                    .iter()
                    .flat_map(|v| {
                        if big {
                            v.to_be_bytes()
                        } else {
                            v.to_le_bytes()
                        }
                    })
                    .collect();
                let r = read_mem(&one_axis($name, endian, "raw", "", &data)).unwrap();
                let v = &r.frames[0].voxels;
                let norm: Vec<f32> = (0..4).map(|i| v.normalized(i)).collect();
                out.push((r.mapping, norm));
            }
            out
        }};
    }
    let lin = |lo: f32, hi: f32, x: [f32; 4]| x.map(|v| (v - lo) / (hi - lo));
    let check = |results: Vec<(protocol::file::IntensityMapping, Vec<f32>)>,
                 want: [f32; 4],
                 ty: SampleType,
                 target: ScalarType| {
        assert_eq!(results.len(), 2);
        for (m, norm) in results {
            assert_eq!(m.stored, ty);
            assert_eq!(m.target, target, "{ty}");
            for (a, b) in norm.iter().zip(want) {
                assert!((a - b).abs() < 2e-3, "{ty}: {norm:?} vs {want:?}");
            }
        }
    };
    let signed = lin(-2.0, 13.0, [-2.0, -1.0, 5.0, 13.0]);
    let unsigned = lin(0.0, 13.0, [0.0, 1.0, 5.0, 13.0]);
    check(
        case!(i8, "int8", [-2, -1, 5, 13]),
        signed,
        SampleType::I8,
        ScalarType::U8,
    );
    check(
        case!(i16, "short", [-2, -1, 5, 13]),
        signed,
        SampleType::I16,
        ScalarType::U16,
    );
    check(
        case!(i32, "int", [-2, -1, 5, 13]),
        signed,
        SampleType::I32,
        ScalarType::U16,
    );
    check(
        case!(u32, "uint", [0, 1, 5, 13]),
        unsigned,
        SampleType::U32,
        ScalarType::U16,
    );
    check(
        case!(i64, "int64", [-2, -1, 5, 13]),
        signed,
        SampleType::I64,
        ScalarType::U16,
    );
    check(
        case!(u64, "ulonglong", [0, 1, 5, 13]),
        unsigned,
        SampleType::U64,
        ScalarType::U16,
    );
    check(
        case!(f64, "double", [-2.0, -1.0, 5.0, 13.0]),
        signed,
        SampleType::F64,
        ScalarType::F32,
    );
    check(
        case!(f32, "float", [-2.0, -1.0, 5.0, 13.0]),
        signed,
        SampleType::F32,
        ScalarType::F32,
    );
    // Kept as stored: u8, u16, and floats within [0, 1].
    check(
        case!(u8, "uchar", [0, 1, 5, 255]),
        [0.0, 1.0 / 255.0, 5.0 / 255.0, 1.0],
        SampleType::U8,
        ScalarType::U8,
    );
    check(
        case!(u16, "ushort", [0, 1, 5, 65535]),
        [0.0, 1.0 / 65535.0, 5.0 / 65535.0, 1.0],
        SampleType::U16,
        ScalarType::U16,
    );
    check(
        case!(f64, "double", [0.0, 0.25, 0.5, 1.0]),
        [0.0, 0.25, 0.5, 1.0],
        SampleType::F64,
        ScalarType::F32,
    );
}

#[test]
fn a_given_or_declared_window_clamps_instead_of_wrapping() {
    let data: Vec<u8> = [-3000i16, -1024, 1000, 3071]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    // Declared in the file (NRRD min/max).
    let f = one_axis("int16", "little", "raw", "min: -1024\nmax: 3071", &data);
    let r = read_mem(&f).unwrap();
    assert_eq!(
        r.mapping.intensity,
        Intensity::Window {
            window: Window::new(-1024.0, 3071.0).unwrap(),
            source: WindowSource::File
        }
    );
    let Voxels::U16(v) = &r.frames[0].voxels else {
        panic!()
    };
    assert_eq!((v[0], v[1], v[3]), (0, 0, 65535));
    assert_eq!(v[2], (2024.0f64 / 4095.0 * 65535.0).round() as u16);
    // Given: wins over the file, and applies to u8 too.
    let w = Window::new(0.0, 1000.0).unwrap();
    let o = ReadOptions {
        window: Some(w),
        ..opts()
    };
    let r = file::read_bytes(&f, "m", &o).unwrap();
    let Voxels::U16(v) = &r.frames[0].voxels else {
        panic!()
    };
    assert_eq!((v[0], v[2], v[3]), (0, 65535, 65535));
    let u8f = one_axis("uint8", "little", "raw", "", &[0, 100, 200, 255]);
    let r = file::read_bytes(
        &u8f,
        "m",
        &ReadOptions {
            window: Some(Window::new(100.0, 200.0).unwrap()),
            ..opts()
        },
    )
    .unwrap();
    assert_eq!(r.frames[0].voxels, Voxels::U8(vec![0, 0, 255, 255]));
    assert!(
        r.mapping.to_string().contains("window [100, 200] (given)"),
        "{}",
        r.mapping
    );
}

#[test]
fn ascii_and_hex_encodings() {
    let r = read_mem(&one_axis("short", "big", "ascii", "", b"-2 -1\n5,13\n")).unwrap();
    assert_eq!(r.mapping.stored, SampleType::I16);
    let Voxels::U16(v) = &r.frames[0].voxels else {
        panic!()
    };
    assert_eq!((v[0], v[3]), (0, 65535));
    let r = read_mem(&one_axis(
        "ushort",
        "big",
        "hex",
        "",
        b"0001 00ff\n0100 FFFF",
    ))
    .unwrap();
    assert_eq!(r.frames[0].voxels, Voxels::U16(vec![1, 255, 256, 65535]));
    let e = read_mem(&one_axis("uchar", "little", "ascii", "", b"1 2 300 4")).unwrap_err();
    assert!(e.to_string().contains("\"300\" is not a uint8"), "{e}");
    let e = read_mem(&one_axis("uchar", "little", "ascii", "", b"1 2")).unwrap_err();
    assert!(
        matches!(
            e.kind,
            FileErrorKind::Truncated {
                expected: 4,
                got: 2
            }
        ),
        "{e}"
    );
}

#[test]
fn detached_lists_patterns_and_skips() {
    let dir = Scratch::new("nrrd-detached");
    // Two frames in two files named by a pattern, each with a 3-line, 2-byte preamble.
    for k in 0..2u8 {
        let mut d = b"junk\nmore junk\nlast\nXY".to_vec();
        d.extend_from_slice(&[k, k + 10, k + 20, k + 30]);
        std::fs::write(dir.path(&format!("f{k:02}.raw")), d).unwrap();
    }
    let h = "NRRD0004\ntype: uchar\ndimension: 4\nsizes: 2 2 1 2\nencoding: raw\nline skip: 3\nbyte skip: 2\ndata file: f%02d.raw 0 1 1 3\n";
    std::fs::write(dir.path("p.nhdr"), h).unwrap();
    let r = file::read(dir.path("p.nhdr"), &opts()).unwrap();
    assert_eq!(r.frames[1].voxels, Voxels::U8(vec![1, 11, 21, 31]));
    // The same as a LIST, in the other order.
    let h = "NRRD0004\ntype: uchar\ndimension: 4\nsizes: 2 2 1 2\nencoding: raw\nline skip: 3\nbyte skip: 2\ndata file: LIST 3\nf01.raw\nf00.raw\n";
    std::fs::write(dir.path("l.nhdr"), h).unwrap();
    let r = file::read(dir.path("l.nhdr"), &opts()).unwrap();
    assert_eq!(r.frames[0].voxels, Voxels::U8(vec![1, 11, 21, 31]));
    // byte skip -1: the data is the end of the file.
    std::fs::write(dir.path("tail.raw"), b"whatever header\x01\x02\x03\x04").unwrap();
    let h = "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 1 1\nencoding: raw\nbyte skip: -1\ndata file: tail.raw\n";
    std::fs::write(dir.path("t.nhdr"), h).unwrap();
    assert_eq!(
        file::read(dir.path("t.nhdr"), &opts()).unwrap().frames[0].voxels,
        Voxels::U8(vec![1, 2, 3, 4])
    );
    // A missing data file names that file.
    let h = "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 1 1\nencoding: raw\ndata file: nowhere.raw\n";
    std::fs::write(dir.path("m.nhdr"), h).unwrap();
    let e = file::read(dir.path("m.nhdr"), &opts()).unwrap_err();
    assert!(e.file.ends_with("nowhere.raw"), "{e}");
    // From memory, a detached header cannot be followed.
    let e = file::read_bytes(h.as_bytes(), "m", &opts()).unwrap_err();
    assert!(e.to_string().contains("no folder"), "{e}");
}

#[test]
fn geometry_oblique_las_and_spacings() {
    // Oblique: 30° about z, anisotropic spacing 0.8 / 0.9 / 1.5.
    let (c, s) = (30f64.to_radians().cos(), 30f64.to_radians().sin());
    let h = format!(
        "NRRD0004\ntype: uchar\ndimension: 3\nspace: left-anterior-superior\nsizes: 1 1 1\nspace directions: ({},{},0) ({},{},0) (0,0,1.5)\nspace origin: (5,6,7)\nendian: little\nencoding: raw\n\n\x2a",
        0.8 * c,
        0.8 * s,
        -0.9 * s,
        0.9 * c
    );
    let v = &read_mem(h.as_bytes()).unwrap().frames[0];
    assert_eq!(v.frame, CoordinateFrame::Ras);
    let sp = v.spacing;
    assert!((sp[0] - 0.8).abs() < 1e-6 && (sp[1] - 0.9).abs() < 1e-6 && sp[2] == 1.5);
    // LAS → RAS flips x.
    assert!((v.transform[0][0] + c as f32).abs() < 1e-6);
    assert!((v.transform[1][0] - s as f32).abs() < 1e-6);
    assert_eq!(v.transform[0][3], -5.0);
    // Without space: spacings and axis mins.
    let h = "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 1 1 1\nspacings: 2 3 nan\naxis mins: 1 -1 nan\nencoding: raw\n\n\x01";
    let v = &read_mem(h.as_bytes()).unwrap().frames[0];
    assert_eq!(v.spacing, [2.0, 3.0, 1.0]);
    assert_eq!((v.transform[0][3], v.transform[1][3]), (1.0, -1.0));
    // Sheared grids are refused by name.
    let h = "NRRD0004\ntype: uchar\ndimension: 3\nsizes: 1 1 1\nspace: RAS\nspace directions: (1,0,0) (0.5,1,0) (0,0,1)\nencoding: raw\n\n\x01";
    let e = read_mem(h.as_bytes()).unwrap_err();
    assert!(e.to_string().contains("not orthogonal"), "{e}");
}

#[test]
fn bad_files_are_clear_errors_before_any_allocation() {
    let small = FileLimits {
        max_header_bytes: 512,
        max_axis: 64,
        max_frames: 8,
        max_data_bytes: 1 << 20,
        max_data_files: 4,
    };
    let read = |b: &[u8]| {
        file::read_bytes(
            b,
            "bad.nrrd",
            &ReadOptions {
                limits: small,
                ..opts()
            },
        )
        .unwrap_err()
        .to_string()
    };
    let base = |extra: &str| format!("NRRD0004\n{extra}\n\n").into_bytes();
    let cases: Vec<(Vec<u8>, &str)> = vec![
        (b"P6 not nrrd".to_vec(), "not a NRRD or MetaImage"),
        (b"NRRD0009\n\n".to_vec(), "allowed NRRD0001 to NRRD0005"),
        (base("type: int128\ndimension: 3\nsizes: 1 1 1\nencoding: raw"), "int16 (short)"),
        (base("type: uchar\ndimension: 2\nsizes: 1 1\nencoding: raw"), "allowed 3 (a volume) or 4"),
        (base("type: uchar\ndimension: 3\nsizes: 65 1 1\nencoding: raw"), "x axis size is 65, over the limit of 64"),
        (base("type: uchar\ndimension: 4\nsizes: 1 1 1 9\nencoding: raw"), "frame count is 9"),
        (base("type: double\ndimension: 3\nsizes: 64 64 64\nendian: little\nencoding: raw"), "declared data size"),
        (base("type: uchar\ndimension: 3\nsizes: 18446744073709551615 1 1\nencoding: raw"), "over the limit"),
        (base("type: uchar\ndimension: 3\nsizes: 1 1 1\nencoding: bzip2"), "allowed raw, gzip"),
        (base("type: short\ndimension: 3\nsizes: 1 1 1\nencoding: raw"), "field `endian` is missing"),
        (base("type: uchar\ndimension: 3\nsizes: 1 1\nencoding: raw"), "2 sizes for dimension 3"),
        (base("type: uchar\ndimension: 3\nsizes: 1 1 1"), "field `encoding` is missing"),
        (base("type: uchar\ntype: uchar\ndimension: 3\nsizes: 1 1 1\nencoding: raw"), "appears twice"),
        (base("type: uchar\ndimension: 3\nsizes: 1 1 1\nencoding: raw\nspace: martian"), "allowed right-anterior-superior"),
        (base("type: uchar\ndimension: 4\nsizes: 3 4 4 4\nkinds: RGB-color domain domain domain\nencoding: raw"), "one scalar per voxel"),
        (base("type: uchar\ndimension: 4\nsizes: 4 4 2 4\nkinds: domain domain list domain\nencoding: raw"), "allowed the first (0) or the last (3)"),
        (base("type: uchar\ndimension: 3\nsizes: 1 1 1\nencoding: raw\nspace: RAS\nspace directions: (0,0,0) (0,1,0) (0,0,1)"), "positive length"),
        (base("type: uchar\ndimension: 3\nsizes: 1 1 1\nencoding: raw\nbyte skip: -2"), "-1 (data at the end) or ≥ 0"),
        (base("type: uchar\ndimension: 3\nsizes: 1 1 1\nencoding: gzip\nbyte skip: -1"), "needs raw encoding"),
        (base("type: uchar\ndimension: 3\nsizes: 4 1 1\nencoding: raw\ndata file: f%d 0 9 1"), "number of data files is 10"),
        (base("type: uchar\ndimension: 4\nsizes: 1 1 1 2\nencoding: raw\nlabels: \"\" \"\" \"\" \"time\"\naxis 3 index values:=0 1 2"), "3 values for 2 frames"),
        (format!("NRRD0004\n# {}\n\n", "x".repeat(600)).into_bytes(), "header size (bytes)"),
        (b"NRRD0004\ntype: uchar\n".to_vec(), "field `dimension` is missing"),
        (base("type: uchar\ndimension: 3\nsizes: 4 1 1\nencoding: raw\ndata file: f%d -9223372036854775808 9223372036854775807 1"), "number of data files is 18446744073709551615"),
        (base("type: uchar\ndimension: 3\nsizes: 4 1 1\nencoding: raw\nbyte skip: 9223372036854775807"), "byte skip is 9223372036854775807"),
        (base("type: uchar\ndimension: 4\nsizes: 1 1 1 1000000000000\nencoding: raw\nspacings: nan nan nan 1\nlabels: \"\" \"\" \"\" \"time\""), "frame count is 1000000000000"),
        (b"NRRD0004\nthis is no field\n\n".to_vec(), "neither `field: value`"),
        (b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 4 4\nencoding: raw\n\n\x01\x02".to_vec(), "the data ends after 2 of the 64 bytes"),
        (b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 4 4\nencoding: gzip\n\n\x1f\x8b\x08\x00garbage".to_vec(), "gzip data"),
        (b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 4 4\nencoding: raw\n\xff\xfe: x\n\n".to_vec(), "not UTF-8"),
    ];
    for (bytes, want) in cases {
        let e = read(&bytes);
        assert!(e.contains(want), "{want:?} not in {e:?}");
        assert!(e.starts_with("bad.nrrd: "), "{e}");
    }
    // A line skip far past the end of the file ends at the end of the file.
    let f = b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4 1 1\nencoding: raw\nline skip: 9223372036854775807\n\nabcd";
    let e = read(f);
    assert!(e.contains("the data ends after 0 of the 4 bytes"), "{e}");
    // A declared size far over the data is an error of the data, not a 1 GiB allocation.
    let big = FileLimits {
        max_data_bytes: 8 << 30,
        max_axis: 4096,
        ..FileLimits::default()
    };
    let f =
        b"NRRD0004\ntype: uchar\ndimension: 3\nsizes: 4096 4096 64\nencoding: raw\n\n0123456789";
    let e = file::read_bytes(
        f,
        "huge.nrrd",
        &ReadOptions {
            limits: big,
            ..opts()
        },
    )
    .unwrap_err();
    assert!(
        matches!(
            e.kind,
            FileErrorKind::Truncated {
                expected: 1_073_741_824,
                got: 10
            }
        ),
        "{e}"
    );
}

#[test]
fn appender_is_readable_after_every_frame_and_trims_a_torn_tail() {
    let dir = Scratch::new("nrrd-append");
    let frames = frames([6, 5, 4], ScalarType::U16, 4);
    let hp = dir.path("s_000000.seq.nrrd");
    let mut a = nrrd::SequenceAppender::create(&hp, &frames[0], true).unwrap();
    assert_eq!(a.data_path(), dir.path("s_000000.seq.raw"));
    for k in 1..4 {
        let back = file::read(&hp, &opts()).unwrap();
        assert_eq!(back.frames, frames[..k], "after {k} frames");
        a.append(&frames[k]).unwrap();
    }
    assert_eq!((a.frames(), a.data_bytes()), (4, 4 * 6 * 5 * 4 * 2));
    assert_eq!(file::read(&hp, &opts()).unwrap().frames, frames);
    // Another grid does not fit; the appender says so and the file is unchanged.
    let other = frame([6, 5, 3], ScalarType::U16, 9);
    assert!(!a.fits(&other));
    assert!(matches!(
        a.append(&other).unwrap_err().kind,
        FileErrorKind::MixedFrames { .. }
    ));
    drop(a);
    // A torn append: half a frame after the described data. Still readable; trimmed on demand.
    use std::io::Write;
    let mut d = std::fs::OpenOptions::new()
        .append(true)
        .open(dir.path("s_000000.seq.raw"))
        .unwrap();
    d.write_all(&[7u8; 100]).unwrap();
    drop(d);
    assert_eq!(file::read(&hp, &opts()).unwrap().frames, frames);
    assert_eq!(
        nrrd::trim_data_file(&hp, &FileLimits::default()).unwrap(),
        100
    );
    assert_eq!(
        nrrd::trim_data_file(&hp, &FileLimits::default()).unwrap(),
        0
    );
    // Never overwrites.
    assert!(nrrd::SequenceAppender::create(&hp, &frames[0], false).is_err());
    // No temporary file is left behind.
    let names: Vec<String> = std::fs::read_dir(&dir.0)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names.len(), 2, "{names:?}");
}

#[test]
fn write_refuses_unknown_extensions_and_empty_sequences() {
    let dir = Scratch::new("nrrd-write-bad");
    let v = volume([2, 2, 2], ScalarType::U8, 0);
    let e = file::write_volume(dir.path("v.png"), &v, &WriteOptions::default()).unwrap_err();
    assert!(
        e.to_string().contains("allowed .nrrd, .nhdr, .mha, .mhd"),
        "{e}"
    );
    let e =
        file::write_sequence(dir.path("v.seq.nrrd"), &[], &WriteOptions::default()).unwrap_err();
    assert!(matches!(e.kind, FileErrorKind::EmptySequence));
}
