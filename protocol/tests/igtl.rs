//! OpenIGTLink: hand-built messages from the specification, the CRC-64 check value, geometry
//! conventions, scalar conversions, round trips, a malformed corpus and the codec.

use bytes::{BufMut, BytesMut};
use crc::{CRC_64_ECMA_182, Crc};
use proptest::prelude::*;
use protocol::igtl::{self, Header, HeaderVersion, Message, Outgoing, Status};
use protocol::{CodecError, CoordinateFrame, DecodeError, IgtlCodec, Limits, Volume, Voxels};
use tokio_util::codec::Decoder;

mod common;

const CRC64: Crc<u64> = Crc::<u64>::new(&CRC_64_ECMA_182);

/// A 58-byte header, field by field (big-endian), followed by the body.
fn message(version: u16, type_name: &[u8], device: &[u8], timestamp: u64, body: &[u8]) -> Vec<u8> {
    let mut b = Vec::new();
    b.extend_from_slice(&version.to_be_bytes()); // 0
    let mut t = [0u8; 12];
    t[..type_name.len()].copy_from_slice(type_name);
    b.extend_from_slice(&t); // 2
    let mut d = [0u8; 20];
    d[..device.len()].copy_from_slice(device);
    b.extend_from_slice(&d); // 14
    b.extend_from_slice(&timestamp.to_be_bytes()); // 34
    b.extend_from_slice(&(body.len() as u64).to_be_bytes()); // 42
    b.extend_from_slice(&CRC64.checksum(body).to_be_bytes()); // 50
    assert_eq!(b.len(), 58);
    b.extend_from_slice(body);
    b
}

/// An IMAGE content, field by field.
struct RawImage {
    components: u8,
    scalar: u8,
    endian: u8,
    coord: u8,
    size: [u16; 3],
    matrix: [f32; 12],
    sub_offset: [u16; 3],
    sub_size: [u16; 3],
    voxels: Vec<u8>,
}

impl RawImage {
    fn small() -> RawImage {
        RawImage {
            components: 1,
            scalar: 3,
            endian: 2,
            coord: 2,
            size: [3, 2, 1],
            // i axis 0.5 mm along x, j axis 1 mm along y, k axis 2 mm along z, centre (10, 20, 30).
            matrix: [
                0.5, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 2.0, 10.0, 20.0, 30.0,
            ],
            sub_offset: [0, 0, 0],
            sub_size: [3, 2, 1],
            voxels: vec![1, 2, 3, 4, 5, 6],
        }
    }

    /// [`RawImage::small`] with one `change`.
    fn small_with(change: impl FnOnce(&mut RawImage)) -> RawImage {
        let mut raw = RawImage::small();
        change(&mut raw);
        raw
    }

    fn content(&self) -> Vec<u8> {
        let mut b = Vec::new();
        b.extend_from_slice(&1u16.to_be_bytes()); // 0 version
        b.push(self.components); // 2
        b.push(self.scalar); // 3
        b.push(self.endian); // 4
        b.push(self.coord); // 5
        for s in self.size {
            b.extend_from_slice(&s.to_be_bytes()); // 6..12
        }
        for m in self.matrix {
            b.extend_from_slice(&m.to_be_bytes()); // 12..60
        }
        for o in self.sub_offset {
            b.extend_from_slice(&o.to_be_bytes()); // 60..66
        }
        for s in self.sub_size {
            b.extend_from_slice(&s.to_be_bytes()); // 66..72
        }
        assert_eq!(b.len(), 72);
        b.extend_from_slice(&self.voxels);
        b
    }

    fn v1(&self) -> Vec<u8> {
        message(1, b"IMAGE", b"Probe", 0, &self.content())
    }
}

/// A v3 body: extended header, content, metadata header and metadata, field by field.
fn v3_body(content: &[u8], message_id: u32, metadata: &[(&str, &str)]) -> Vec<u8> {
    let mut index = Vec::new();
    let mut data = Vec::new();
    if !metadata.is_empty() {
        index.extend_from_slice(&(metadata.len() as u16).to_be_bytes());
        for (k, v) in metadata {
            index.extend_from_slice(&(k.len() as u16).to_be_bytes());
            index.extend_from_slice(&3u16.to_be_bytes());
            index.extend_from_slice(&(v.len() as u32).to_be_bytes());
            data.extend_from_slice(k.as_bytes());
            data.extend_from_slice(v.as_bytes());
        }
    }
    let mut b = Vec::new();
    b.extend_from_slice(&12u16.to_be_bytes());
    b.extend_from_slice(&(index.len() as u16).to_be_bytes());
    b.extend_from_slice(&(data.len() as u32).to_be_bytes());
    b.extend_from_slice(&message_id.to_be_bytes());
    b.extend_from_slice(content);
    b.extend_from_slice(&index);
    b.extend_from_slice(&data);
    b
}

fn buf(b: &[u8]) -> BytesMut {
    BytesMut::from(b)
}

fn one(bytes: &[u8]) -> Result<Option<(Header, Message)>, DecodeError> {
    igtl::decode(&mut buf(bytes), &Limits::default())
}

fn image(bytes: &[u8]) -> Volume {
    match one(bytes) {
        Ok(Some((_, Message::Image(v)))) => v,
        other => panic!("expected an image, got {other:?}"),
    }
}

fn close(a: f32, b: f32) -> bool {
    (a - b).abs() <= 1e-4 * (1.0 + a.abs().max(b.abs()))
}

#[test]
fn crc64_check_value() {
    assert_eq!(
        protocol::checksum::crc64_igtl(b"123456789"),
        0x6C40_DF5F_0B49_7347
    );
    assert_eq!(CRC64.checksum(b"123456789"), 0x6C40_DF5F_0B49_7347);
}

#[test]
fn hand_built_image_decodes_with_centre_convention() {
    let bytes = RawImage::small().v1();
    let (h, m) = one(&bytes).unwrap().unwrap();
    assert_eq!(h.version, HeaderVersion::V1);
    assert_eq!(h.type_name, "IMAGE");
    assert_eq!(h.device, "Probe");
    assert_eq!(h.body_size, 72 + 6);
    let Message::Image(v) = m else { panic!() };
    assert_eq!(v.stream, "Probe");
    assert_eq!(v.dims, [3, 2, 1]);
    assert_eq!(v.frame, CoordinateFrame::Lps);
    assert_eq!(v.spacing, [0.5, 1.0, 2.0]);
    assert_eq!(v.voxels, Voxels::U8(vec![1, 2, 3, 4, 5, 6]));
    // origin = centre − R·S·(size − 1)/2 = (10 − 0.5, 20 − 0.5, 30 − 0).
    assert_eq!(v.transform[0], [1.0, 0.0, 0.0, 9.5]);
    assert_eq!(v.transform[1], [0.0, 1.0, 0.0, 19.5]);
    assert_eq!(v.transform[2], [0.0, 0.0, 1.0, 30.0]);
}

#[test]
fn encoder_writes_the_hand_built_bytes() {
    let mut v = Volume::new([3, 2, 1], Voxels::U8(vec![1, 2, 3, 4, 5, 6])).unwrap();
    v.spacing = [0.5, 1.0, 2.0];
    v.frame = CoordinateFrame::Lps;
    v.transform[0][3] = 9.5;
    v.transform[1][3] = 19.5;
    v.transform[2][3] = 30.0;
    let mut b = BytesMut::new();
    igtl::encode(&Message::Image(v), "Probe", 0, HeaderVersion::V1, &mut b).unwrap();
    assert_eq!(b.to_vec(), RawImage::small().v1());
}

/// Messages packed by pyigtl 0.3.4 (an independent implementation; `tests/fixtures/make_pyigtl.py`).
#[test]
fn decodes_messages_packed_by_pyigtl() {
    let (h, m) = one(include_bytes!("fixtures/pyigtl_image_i16_v3.bin"))
        .unwrap()
        .unwrap();
    assert_eq!(h.version, HeaderVersion::V2);
    assert_eq!(h.device, "pyigtl-probe");
    assert_eq!(h.message_id, 42);
    assert_eq!(
        h.metadata,
        vec![
            ("Unit".to_string(), "mm".to_string()),
            ("Probe".into(), "C5-2".into())
        ]
    );
    let Message::Image(v) = m else {
        panic!("not an image")
    };
    assert_eq!(v.timestamp_us, 1_700_000_000_250_000);
    assert_eq!(v.sequence, 42);
    assert_eq!(v.dims, [4, 3, 2]);
    assert_eq!(v.frame, CoordinateFrame::Ras);
    // int16 → u16 by +32768; pyigtl's (k, j, i) array is stored i fastest, like ours.
    let expect: Vec<u16> = (0..24).map(|i| (i * 1000 - 12000 + 32768) as u16).collect();
    assert_eq!(v.voxels, Voxels::U16(expect));
    let (c, s) = (0.3f32.cos(), 0.3f32.sin());
    let want = [
        [c, -s, 0.0, 10.0],
        [s, c, 0.0, -20.0],
        [0.0, 0.0, 1.0, 30.0],
    ];
    for (got, want) in v.transform.iter().zip(&want) {
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-4, "{:?}", v.transform);
        }
    }
    for (a, b) in v.spacing.iter().zip([0.5, 0.75, 2.0]) {
        assert!((a - b).abs() < 1e-6, "{:?}", v.spacing);
    }

    // uint8, header version 1: decoded, and our encoder writes pyigtl's bytes exactly.
    let bytes = include_bytes!("fixtures/pyigtl_image_u8_v1.bin");
    let v = image(bytes);
    assert_eq!(v.dims, [3, 2, 1]);
    assert_eq!(v.voxels, Voxels::U8(vec![0, 40, 80, 120, 160, 200]));
    assert_eq!(v.frame, CoordinateFrame::Lps);
    assert_eq!(v.transform, protocol::IDENTITY_TRANSFORM);
    assert_eq!(v.timestamp_us, 12_500_000);
    let mut b = BytesMut::new();
    igtl::encode(
        &Message::Image(v),
        "u8",
        12_500_000,
        HeaderVersion::V1,
        &mut b,
    )
    .unwrap();
    assert_eq!(&b[..], &bytes[..]);
}

#[test]
fn rotated_axes_centre_is_the_middle_voxel() {
    // i along +y (0.3 mm), j along −x (0.6 mm), k along +z (1.5 mm), size 5 × 4 × 3.
    let raw = RawImage {
        size: [5, 4, 3],
        sub_size: [5, 4, 3],
        matrix: [0.0, 0.3, 0.0, -0.6, 0.0, 0.0, 0.0, 0.0, 1.5, 1.0, 2.0, 3.0],
        voxels: vec![0; 60],
        ..RawImage::small()
    };
    let v = image(&raw.v1());
    assert_eq!(v.spacing, [0.3, 0.6, 1.5]);
    // The world position of continuous voxel index (size − 1)/2 is the centre.
    let mid = [2.0 * 0.3, 1.5 * 0.6, 1.0 * 1.5];
    let t = v.transform;
    let world: Vec<f32> = (0..3)
        .map(|r| t[r][0] * mid[0] + t[r][1] * mid[1] + t[r][2] * mid[2] + t[r][3])
        .collect();
    assert!(
        close(world[0], 1.0) && close(world[1], 2.0) && close(world[2], 3.0),
        "{world:?}"
    );
    // origin = centre − (2·(0, 0.3, 0) + 1.5·(−0.6, 0, 0) + 1·(0, 0, 1.5)).
    assert!(
        close(t[0][3], 1.9) && close(t[1][3], 1.4) && close(t[2][3], 1.5),
        "{t:?}"
    );
    assert_eq!([t[0][0], t[1][0], t[2][0]], [0.0, 1.0, 0.0]);
    assert_eq!([t[0][1], t[1][1], t[2][1]], [-1.0, 0.0, 0.0]);
}

#[test]
fn subvolume_is_placed_at_its_offset() {
    let raw = RawImage {
        size: [4, 4, 1],
        sub_offset: [1, 2, 0],
        sub_size: [2, 2, 1],
        matrix: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0],
        voxels: vec![7, 8, 9, 10],
        ..RawImage::small()
    };
    let v = image(&raw.v1());
    assert_eq!(v.dims, [2, 2, 1]);
    // Full grid origin (−1.5, −1.5, 0); the subvolume's first voxel is (1, 2, 0) of it.
    assert_eq!(
        [v.transform[0][3], v.transform[1][3], v.transform[2][3]],
        [-0.5, 0.5, 0.0]
    );
    let outside = RawImage {
        sub_offset: [3, 0, 0],
        ..raw
    };
    assert!(matches!(one(&outside.v1()), Err(DecodeError::Invalid(_))));
}

#[test]
fn every_scalar_type_both_endians() {
    type Case = (u8, Vec<u8>, Vec<u8>, Voxels);
    let cases: Vec<Case> = vec![
        (
            2,
            vec![0x80, 0x00, 0x7f],
            vec![0x80, 0x00, 0x7f],
            Voxels::U8(vec![0, 128, 255]),
        ),
        (
            3,
            vec![0, 9, 255],
            vec![0, 9, 255],
            Voxels::U8(vec![0, 9, 255]),
        ),
        (
            4,
            vec![0x80, 0x00, 0x00, 0x00, 0x7f, 0xff],
            vec![0x00, 0x80, 0x00, 0x00, 0xff, 0x7f],
            Voxels::U16(vec![0, 32768, 65535]),
        ),
        (
            5,
            vec![0x12, 0x34, 0x00, 0x01, 0xff, 0xff],
            vec![0x34, 0x12, 0x01, 0x00, 0xff, 0xff],
            Voxels::U16(vec![0x1234, 1, 65535]),
        ),
        (
            6,
            [i32::MIN, 0, i32::MAX]
                .iter()
                .flat_map(|v| v.to_be_bytes())
                .collect(),
            [i32::MIN, 0, i32::MAX]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
            Voxels::F32(vec![0.0, 0.5, 1.0]),
        ),
        (
            7,
            [0u32, u32::MAX / 4, u32::MAX]
                .iter()
                .flat_map(|v| v.to_be_bytes())
                .collect(),
            [0u32, u32::MAX / 4, u32::MAX]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
            Voxels::F32(vec![0.0, 0.25, 1.0]),
        ),
        (
            10,
            [0.25f32, -1.0, 3.5]
                .iter()
                .flat_map(|v| v.to_be_bytes())
                .collect(),
            [0.25f32, -1.0, 3.5]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
            Voxels::F32(vec![0.25, -1.0, 3.5]),
        ),
        (
            11,
            [0.125f64, 1e-3, -2.0]
                .iter()
                .flat_map(|v| v.to_be_bytes())
                .collect(),
            [0.125f64, 1e-3, -2.0]
                .iter()
                .flat_map(|v| v.to_le_bytes())
                .collect(),
            Voxels::F32(vec![0.125, 1e-3, -2.0]),
        ),
    ];
    for (scalar, big, little, expect) in cases {
        for (endian, voxels) in [(1u8, big.clone()), (2u8, little.clone())] {
            let raw = RawImage {
                scalar,
                endian,
                size: [3, 1, 1],
                sub_size: [3, 1, 1],
                voxels,
                ..RawImage::small()
            };
            let v = image(&raw.v1());
            match (&v.voxels, &expect) {
                (Voxels::F32(a), Voxels::F32(b)) => {
                    assert!(
                        a.iter().zip(b).all(|(x, y)| close(*x, *y)),
                        "type {scalar}: {a:?} vs {b:?}"
                    )
                }
                (a, b) => assert_eq!(a, b, "type {scalar} endian {endian}"),
            }
        }
    }
}

#[test]
fn v3_metadata_and_message_id() {
    let status_content = {
        let mut c = Vec::new();
        c.extend_from_slice(&1u16.to_be_bytes());
        c.extend_from_slice(&0x200i64.to_be_bytes());
        let mut name = [0u8; 20];
        name[..2].copy_from_slice(b"OK");
        c.extend_from_slice(&name);
        c.extend_from_slice(b"all good\0");
        c
    };
    let body = v3_body(&status_content, 77, &[("Unit", "mm"), ("Probe", "C5-2")]);
    let bytes = message(2, b"STATUS", b"Tracker", 5 << 32, &body);
    let (h, m) = one(&bytes).unwrap().unwrap();
    assert_eq!(h.version, HeaderVersion::V2);
    assert_eq!(h.message_id, 77);
    assert_eq!(h.timestamp_us(), 5_000_000);
    assert_eq!(
        h.metadata,
        vec![
            ("Unit".to_string(), "mm".to_string()),
            ("Probe".into(), "C5-2".into())
        ]
    );
    assert_eq!(
        m,
        Message::Status(Status {
            code: 1,
            subcode: 0x200,
            error_name: "OK".into(),
            message: "all good".into()
        })
    );
    // The encoder writes the same bytes.
    let out = Outgoing {
        message: m,
        device: "Tracker".into(),
        timestamp_us: 5_000_000,
        version: HeaderVersion::V2,
        message_id: 77,
        metadata: h.metadata.clone(),
    };
    let mut b = BytesMut::new();
    igtl::encode_outgoing(&out, &mut b).unwrap();
    assert_eq!(b.to_vec(), bytes);
}

#[test]
fn control_messages_round_trip_in_both_header_versions() {
    let msgs = [
        Message::GetImage,
        Message::StartImage,
        Message::StopImage,
        Message::RtsImage { status: 1 },
        Message::Status(Status::ok("ready")),
    ];
    for version in [HeaderVersion::V1, HeaderVersion::V2] {
        let mut b = BytesMut::new();
        for m in &msgs {
            igtl::encode(m, "Server", 1_500_000, version, &mut b).unwrap();
        }
        for m in &msgs {
            let (h, got) = igtl::decode(&mut b, &Limits::default()).unwrap().unwrap();
            assert_eq!(&got, m);
            assert_eq!(h.timestamp_us(), 1_500_000);
        }
        assert!(b.is_empty());
    }
    // A v3 message without metadata still carries the metadata index count (header size 2).
    let mut b = BytesMut::new();
    igtl::encode(&Message::GetImage, "S", 0, HeaderVersion::V2, &mut b).unwrap();
    assert_eq!(b.len(), 58 + 12 + 2);
    assert_eq!(&b[58..70], &[0, 12, 0, 2, 0, 0, 0, 0, 0, 0, 0, 0]);
    assert_eq!(&b[70..72], &[0, 0]);
    // Both forms of "no metadata" decode.
    let bytes = message(2, b"GET_IMAGE", b"", 0, &v3_body(&[], 0, &[]));
    assert_eq!(one(&bytes).unwrap().unwrap().1, Message::GetImage);

    // GET_IMAGE with an empty body, as the spec has it.
    let bytes = message(1, b"GET_IMAGE", b"", 0, &[]);
    assert_eq!(one(&bytes).unwrap().unwrap().1, Message::GetImage);
}

#[test]
fn unknown_types_are_skipped_by_body_size() {
    let transform = message(1, b"TRANSFORM", b"Tool", 0, &[0x3f; 48]);
    let img = RawImage::small().v1();
    let bytes = [transform.clone(), img.clone()].concat();
    let mut b = buf(&bytes);
    let (_, m) = igtl::decode(&mut b, &Limits::default()).unwrap().unwrap();
    assert_eq!(
        m,
        Message::Unknown {
            type_name: "TRANSFORM".into(),
            device: "Tool".into(),
            body_size: 48
        }
    );
    assert!(matches!(
        igtl::decode(&mut b, &Limits::default()),
        Ok(Some((_, Message::Image(_))))
    ));

    // The codec drops an unknown body as it arrives, never buffering it.
    let big_unknown = message(1, b"VIDEO", b"Cam", 0, &vec![7u8; 100_000]);
    let stream = [big_unknown, img].concat();
    let mut codec = IgtlCodec::default();
    let mut b = BytesMut::new();
    let mut got = Vec::new();
    for chunk in stream.chunks(4096) {
        b.put_slice(chunk);
        while let Some((_, m)) = codec.decode(&mut b).unwrap() {
            got.push(m);
        }
        assert!(b.len() <= 4096 + 58 + 78, "buffered {}", b.len());
    }
    assert_eq!(got.len(), 2);
    assert!(matches!(
        got[0],
        Message::Unknown {
            body_size: 100_000,
            ..
        }
    ));
    assert!(matches!(got[1], Message::Image(_)));
    assert_eq!(codec.skipped_unknown(), 1);
}

#[test]
fn truncated_at_every_offset_waits() {
    let v1 = RawImage::small().v1();
    let v3 = message(
        2,
        b"IMAGE",
        b"P",
        0,
        &v3_body(&RawImage::small().content(), 1, &[("k", "v")]),
    );
    for bytes in [v1, v3] {
        for cut in 0..bytes.len() {
            let mut b = buf(&bytes[..cut]);
            assert_eq!(
                igtl::decode(&mut b, &Limits::default()),
                Ok(None),
                "cut {cut}"
            );
            assert_eq!(b.len(), cut);
            let mut codec = IgtlCodec::default();
            assert!(
                matches!(codec.decode(&mut buf(&bytes[..cut])), Ok(None)),
                "codec cut {cut}"
            );
        }
        assert!(matches!(one(&bytes), Ok(Some((_, Message::Image(_))))));
    }
}

#[test]
fn wrong_crc_and_the_switch_to_skip_it() {
    let mut bytes = RawImage::small().v1();
    bytes[igtl::OFFSET_CRC + 7] ^= 1;
    assert!(matches!(one(&bytes), Err(DecodeError::Checksum { .. })));
    let lax = Limits {
        verify_igtl_crc: false,
        ..Default::default()
    };
    assert!(matches!(
        igtl::decode(&mut buf(&bytes), &lax),
        Ok(Some((_, Message::Image(_))))
    ));
    // A corrupted voxel is caught too, and wins over the structural check it may break.
    let mut bytes = RawImage::small().v1();
    let last = bytes.len() - 1;
    bytes[last] ^= 0x10;
    assert!(matches!(one(&bytes), Err(DecodeError::Checksum { .. })));
}

#[test]
fn malformed_image_contents() {
    let wrong_len = RawImage {
        voxels: vec![0; 5],
        ..RawImage::small()
    };
    let e = one(&wrong_len.v1()).unwrap_err();
    common::assert_invalid_naming(&e, "needs 6");
    for (what, raw, kind) in [
        (
            "vector",
            RawImage::small_with(|r| r.components = 3),
            "unsupported",
        ),
        (
            "scalar type 9",
            RawImage::small_with(|r| r.scalar = 9),
            "unsupported",
        ),
        (
            "zero size",
            RawImage::small_with(|r| r.size = [3, 0, 1]),
            "invalid",
        ),
        (
            "endian 3",
            RawImage::small_with(|r| r.endian = 3),
            "invalid",
        ),
        (
            "flat matrix",
            RawImage::small_with(|r| r.matrix = [0.0; 12]),
            "invalid",
        ),
    ] {
        let e = one(&raw.v1()).unwrap_err();
        assert_eq!(e.key(), kind, "{what}: {e}");
    }
    let mut truncated = vec![0u8; 40];
    // Version 1, 1 component, u8, little-endian, RAS, then 34 of the 66 remaining header bytes.
    truncated[..6].copy_from_slice(&[0, 1, 1, 3, 2, 1]);
    let short = message(1, b"IMAGE", b"P", 0, &truncated);
    assert!(matches!(one(&short), Err(DecodeError::Invalid(_))));
}

#[test]
fn axis_sizes_at_and_past_the_limit() {
    let limits = Limits {
        max_axis: 3,
        ..Default::default()
    };
    let at = RawImage::small();
    assert!(igtl::decode(&mut buf(&at.v1()), &limits).unwrap().is_some());
    let past = RawImage {
        size: [4, 2, 1],
        sub_size: [4, 2, 1],
        voxels: vec![0; 8],
        ..RawImage::small()
    };
    assert_eq!(
        igtl::decode(&mut buf(&past.v1()), &limits),
        Err(DecodeError::LimitExceeded {
            what: "x axis size",
            value: 4,
            limit: 3
        })
    );
    let voxels = Limits {
        max_voxels: 5,
        ..Default::default()
    };
    assert!(matches!(
        igtl::decode(&mut buf(&RawImage::small().v1()), &voxels),
        Err(DecodeError::LimitExceeded {
            what: "voxel count",
            value: 6,
            limit: 5
        })
    ));
}

#[test]
fn body_size_two_to_the_63_is_refused_without_allocating() {
    let mut bytes = message(1, b"IMAGE", b"P", 0, &[]);
    bytes[igtl::OFFSET_BODY_SIZE..igtl::OFFSET_BODY_SIZE + 8]
        .copy_from_slice(&(1u64 << 63).to_be_bytes());
    let mut b = buf(&bytes);
    let cap = b.capacity();
    let e = igtl::decode(&mut b, &Limits::default()).unwrap_err();
    assert!(
        matches!(e, DecodeError::LimitExceeded { value, .. } if value == 1 << 63),
        "{e}"
    );
    assert_eq!(b.capacity(), cap);
    let mut codec = IgtlCodec::default();
    let mut b = buf(&bytes);
    let e = codec.decode(&mut b).unwrap_err();
    assert!(!e.is_recoverable());
    assert!(b.capacity() <= cap);
    // Poisoned: the stream cannot be followed any more.
    assert!(matches!(codec.decode(&mut b), Err(CodecError::Fatal(_))));
}

#[test]
fn type_names_must_be_printable_ascii() {
    for name in [&b"IM\xc3\xa9GE"[..], b"IMA\x01GE", b"", b"\x7f"] {
        let bytes = message(1, name, b"P", 0, &[]);
        let e = one(&bytes).unwrap_err();
        assert!(matches!(e, DecodeError::Invalid(_)), "{name:?}: {e}");
    }
    let bytes = message(3, b"IMAGE", b"P", 0, &[]);
    assert!(matches!(one(&bytes), Err(DecodeError::Unsupported(_))));
}

#[test]
fn metadata_sizes_pointing_past_the_body() {
    let content = RawImage::small().content();
    let good = v3_body(&content, 1, &[("key", "value")]);
    // Metadata size field (bytes 4..8 of the body) claims far more than there is.
    let mut body = good.clone();
    body[4..8].copy_from_slice(&60_000u32.to_be_bytes());
    let e = one(&message(2, b"IMAGE", b"P", 0, &body)).unwrap_err();
    common::assert_invalid_naming(&e, "past");
    let assert_invalid = |what: &str, corrupt: &dyn Fn(&mut [u8])| {
        let mut body = good.clone();
        corrupt(&mut body);
        assert!(
            matches!(
                one(&message(2, b"IMAGE", b"P", 0, &body)),
                Err(DecodeError::Invalid(_))
            ),
            "{what}"
        );
    };
    assert_invalid("metadata header size not 2 + 8 × count", &|body| {
        body[2..4].copy_from_slice(&9u16.to_be_bytes());
        body[4..8].copy_from_slice(&7u32.to_be_bytes());
    });
    assert_invalid(
        "entry sizes that do not add up to the metadata size",
        &|body| {
            let index_at = body.len() - 8 - 10;
            body[index_at + 2..index_at + 4].copy_from_slice(&4u16.to_be_bytes()); // key size 3 → 4
        },
    );
    assert_invalid("extended header size larger than the body", &|body| {
        body[0..2].copy_from_slice(&60_000u16.to_be_bytes());
    });
    // Too many entries, too many bytes.
    let many: Vec<(String, String)> = (0..5).map(|i| (format!("k{i}"), "v".into())).collect();
    let refs: Vec<(&str, &str)> = many.iter().map(|(k, v)| (k.as_str(), v.as_str())).collect();
    let bytes = message(2, b"IMAGE", b"P", 0, &v3_body(&content, 1, &refs));
    for (l, limit_what, limit_value) in [
        (
            Limits {
                max_metadata_entries: 4,
                ..Default::default()
            },
            "metadata entries",
            5,
        ),
        (
            Limits {
                max_metadata_bytes: 10,
                ..Default::default()
            },
            "metadata size",
            15,
        ),
    ] {
        let e = igtl::decode(&mut buf(&bytes), &l).unwrap_err();
        assert!(
            matches!(e, DecodeError::LimitExceeded { what, value, .. }
                if what == limit_what && value == limit_value),
            "{e}"
        );
    }
    assert!(one(&message(2, b"IMAGE", b"P", 0, &good)).is_ok());
}

#[test]
fn codec_recovers_from_a_body_error() {
    let mut bad = RawImage::small().v1();
    let last = bad.len() - 1;
    bad[last] ^= 1;
    let good = RawImage::small().v1();
    let mut b = buf(&[bad, good].concat());
    let mut codec = IgtlCodec::default();
    let e = codec.decode(&mut b).unwrap_err();
    assert!(e.is_recoverable(), "{e}");
    assert!(matches!(
        e.decode_error(),
        Some(DecodeError::Checksum { .. })
    ));
    assert!(matches!(
        codec.decode(&mut b),
        Ok(Some((_, Message::Image(_))))
    ));
    assert!(b.is_empty());
}

#[test]
fn encoder_refuses_what_the_wire_cannot_carry() {
    let v = Volume::new([70_000, 1, 1], Voxels::U8(vec![0; 70_000])).unwrap();
    let mut b = BytesMut::new();
    assert!(igtl::encode(&Message::Image(v), "P", 0, HeaderVersion::V1, &mut b).is_err());
    assert!(
        igtl::encode(
            &Message::GetImage,
            "a-device-name-over-20",
            0,
            HeaderVersion::V1,
            &mut b
        )
        .is_err()
    );
    assert!(b.is_empty());
}

fn arb_volume() -> impl Strategy<Value = Volume> {
    (
        common::arb_dims(),
        "[A-Za-z0-9_]{0,20}",
        0u64..(u64::from(u32::MAX) * 1_000_000),
    )
        .prop_flat_map(|(dims, name, ts)| {
            let n = dims.iter().product::<u32>() as usize;
            (
                common::arb_voxels(n),
                prop::array::uniform3(0.05f32..5.0),
                prop::array::uniform3(-300f32..300.0),
                -3.0f32..3.0,
                any::<bool>(),
            )
                .prop_map(move |(voxels, spacing, origin, angle, lps)| Volume {
                    stream: name.clone(),
                    sequence: 0,
                    timestamp_us: ts,
                    dims,
                    spacing,
                    transform: common::rotation(1, angle, origin),
                    frame: common::coordinate_frame(lps),
                    acoustic: None,
                    voxels,
                })
        })
}

proptest! {
    #[test]
    fn image_round_trip(
        v in arb_volume(),
        v3 in any::<bool>(),
        id in any::<u32>(),
        meta in prop::collection::vec(("[a-z]{1,8}", "[ -~]{0,16}"), 0..4),
    ) {
        let out = Outgoing {
            message: Message::Image(v.clone()),
            device: v.stream.clone(),
            timestamp_us: v.timestamp_us,
            version: if v3 { HeaderVersion::V2 } else { HeaderVersion::V1 },
            message_id: if v3 { id } else { 0 },
            metadata: if v3 { meta.clone() } else { vec![] },
        };
        let mut b = BytesMut::new();
        igtl::encode_outgoing(&out, &mut b).unwrap();
        let (h, m) = igtl::decode(&mut b, &Limits::default()).unwrap().unwrap();
        prop_assert!(b.is_empty());
        prop_assert_eq!(&h.metadata, &out.metadata);
        let Message::Image(got) = m else { panic!("not an image") };
        prop_assert_eq!(&got.voxels, &v.voxels);
        prop_assert_eq!(got.dims, v.dims);
        prop_assert_eq!(got.frame, v.frame);
        prop_assert_eq!(&got.stream, &v.stream);
        prop_assert_eq!(got.timestamp_us, v.timestamp_us);
        prop_assert_eq!(got.sequence, u64::from(out.message_id));
        for a in 0..3 {
            prop_assert!(close(got.spacing[a], v.spacing[a]), "{:?} {:?}", got.spacing, v.spacing);
        }
        for r in 0..4 {
            for c in 0..4 {
                let tol = if c == 3 { 2e-3 } else { 1e-5 };
                prop_assert!((got.transform[r][c] - v.transform[r][c]).abs() <= tol,
                    "{:?} vs {:?}", got.transform, v.transform);
            }
        }
    }

    #[test]
    fn scalar_conversion_rule(
        code in prop::sample::select(vec![2u8, 3, 4, 5, 6, 7, 10, 11]),
        big in any::<bool>(),
        raw in prop::collection::vec(any::<u64>(), 1..6),
    ) {
        // Wire values from random bits (floats kept finite), and the documented rule.
        let mut bytes = Vec::new();
        let mut expect = Vec::new();
        for r in &raw {
            macro_rules! put {
                ($v:expr) => {{
                    let v = $v;
                    bytes.extend_from_slice(&if big { v.to_be_bytes() } else { v.to_le_bytes() });
                }};
            }
            match code {
                2 => { let v = *r as i8; put!(v); expect.push(f64::from(i16::from(v) + 128)); }
                3 => { let v = *r as u8; put!(v); expect.push(f64::from(v)); }
                4 => { let v = *r as i16; put!(v); expect.push(f64::from(i32::from(v) + 32768)); }
                5 => { let v = *r as u16; put!(v); expect.push(f64::from(v)); }
                6 => { let v = *r as i32; put!(v); expect.push((f64::from(v) + 2f64.powi(31)) / f64::from(u32::MAX)); }
                7 => { let v = *r as u32; put!(v); expect.push(f64::from(v) / f64::from(u32::MAX)); }
                10 => { let v = (*r as u32 >> 9) as f32 / 1000.0 - 4000.0; put!(v); expect.push(f64::from(v)); }
                _ => { let v = (*r >> 11) as f64 / 1e9 - 4e6; put!(v); expect.push(f64::from(v as f32)); }
            }
        }
        let n = raw.len() as u16;
        let img = RawImage {
            scalar: code,
            endian: if big { 1 } else { 2 },
            size: [n, 1, 1],
            sub_size: [n, 1, 1],
            voxels: bytes,
            ..RawImage::small()
        };
        let v = image(&img.v1());
        let got: Vec<f64> = match &v.voxels {
            Voxels::U8(x) => x.iter().map(|&x| f64::from(x)).collect(),
            Voxels::U16(x) => x.iter().map(|&x| f64::from(x)).collect(),
            Voxels::F32(x) => x.iter().map(|&x| f64::from(x)).collect(),
        };
        let target = match code { 2 | 3 => protocol::ScalarType::U8, 4 | 5 => protocol::ScalarType::U16, _ => protocol::ScalarType::F32 };
        prop_assert_eq!(v.scalar_type(), target);
        for (g, e) in got.iter().zip(&expect) {
            prop_assert!((g - e).abs() <= 1e-6 * (1.0 + e.abs()), "type {}: {} vs {}", code, g, e);
        }
    }

    #[test]
    fn timestamp_round_trip(us in 0u64..(u64::from(u32::MAX) * 1_000_000)) {
        prop_assert_eq!(igtl::timestamp_to_us(igtl::timestamp_from_us(us)), us);
    }

    #[test]
    fn random_bytes_never_panic(data in prop::collection::vec(any::<u8>(), 0..400)) {
        let mut b = buf(&data);
        for _ in 0..50 {
            match igtl::decode(&mut b, &Limits::default()) {
                Ok(Some(_)) => {}
                _ => break,
            }
        }
        let mut codec = IgtlCodec::default();
        let mut b = buf(&data);
        for _ in 0..50 {
            match codec.decode(&mut b) {
                Ok(Some(_)) | Err(CodecError::Frame(_)) => {}
                _ => break,
            }
        }
    }

    #[test]
    fn random_bodies_behind_a_valid_header_never_panic(
        t in prop::sample::select(vec!["IMAGE", "STATUS", "RTS_IMAGE", "GET_IMAGE"]),
        v3 in any::<bool>(),
        body in prop::collection::vec(any::<u8>(), 0..300),
    ) {
        let bytes = message(if v3 { 2 } else { 1 }, t.as_bytes(), b"P", 0, &body);
        let _ = one(&bytes);
    }
}

#[test]
fn announced_gives_the_message_size_before_its_body_is_buffered() {
    let v = Volume::new([8, 8, 8], Voxels::U8(vec![3; 512])).unwrap();
    let mut wire = BytesMut::new();
    igtl::encode_outgoing(&Outgoing::new(Message::Image(v), "Probe1"), &mut wire).unwrap();
    let codec = IgtlCodec::new(Limits::default());
    assert_eq!(codec.announced(&wire[..igtl::HEADER_LEN - 1]), None);
    let a = codec
        .announced(&wire[..igtl::HEADER_LEN])
        .expect("header complete");
    assert_eq!(a.wire_bytes, wire.len());
    assert_eq!(a.voxel_bytes, (wire.len() - igtl::HEADER_LEN) as u64);
    assert!(a.voxel_bytes >= 512);
    assert_eq!(a.stream, "Probe1");
    // Known types without voxels, and unknown types (dropped unbuffered: nothing announced).
    let status = message(1, b"STATUS", b"dev", 0, &[0u8; 30]);
    let a = codec.announced(&status).expect("STATUS");
    assert_eq!((a.wire_bytes, a.voxel_bytes), (status.len(), 0));
    let unknown = message(1, b"POINT", b"dev", 0, &[0u8; 10]);
    assert_eq!(codec.announced(&unknown), None);
}
