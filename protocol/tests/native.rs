//! Native frame format: hand-built frames from the README table, round trips, a malformed
//! corpus, resynchronisation and the tokio-util codec.

use bytes::{BufMut, BytesMut};
use crc::{CRC_32_ISCSI, Crc};
use proptest::prelude::*;
use protocol::native::{self, Hello, NativeMessage, Stats};
use protocol::{
    AcousticGeometry, CodecError, CoordinateFrame, DecodeError, Limits, NativeCodec, Volume, Voxels,
};
use tokio_util::codec::Decoder;

mod common;

const CRC32C: Crc<u32> = Crc::<u32>::new(&CRC_32_ISCSI);

/// Fields of a hand-built volume frame, written in the README's order.
struct Raw {
    version: u8,
    kind: u8,
    flags: u16,
    stream_id: u32,
    sequence: u64,
    timestamp_us: u64,
    dims: [u32; 3],
    scalar: u8,
    frame: u8,
    spacing: [f32; 3],
    transform: [f32; 16],
    acoustic: [f32; 7],
    name: Vec<u8>,
    payload: Vec<u8>,
    /// Overrides the payload length field (else the payload's length).
    payload_len: Option<u64>,
}

impl Raw {
    fn small() -> Raw {
        Raw {
            version: 1,
            kind: 1,
            flags: 0,
            stream_id: 0x0102_0304,
            sequence: 42,
            timestamp_us: 1_700_000_000_123_456,
            dims: [2, 3, 1],
            scalar: 1,
            frame: 2,
            spacing: [0.5, 0.25, 2.0],
            transform: [
                1.0, 0.0, 0.0, 10.0, //
                0.0, 1.0, 0.0, -5.0, //
                0.0, 0.0, 1.0, 2.5, //
                0.0, 0.0, 0.0, 1.0,
            ],
            acoustic: [0.0; 7],
            name: b"probe".to_vec(),
            payload: vec![0, 1, 2, 3, 254, 255],
            payload_len: None,
        }
    }

    /// [`Raw::small`] with one `change`.
    fn small_with(change: impl FnOnce(&mut Raw)) -> Raw {
        let mut raw = Raw::small();
        change(&mut raw);
        raw
    }

    fn bytes(&self) -> Vec<u8> {
        let header_len = 164 + self.name.len() + 4;
        let mut b = Vec::new();
        b.extend_from_slice(b"E4DV"); // 0
        b.push(self.version); // 4
        b.push(self.kind); // 5
        b.extend_from_slice(&self.flags.to_le_bytes()); // 6
        b.extend_from_slice(&(header_len as u32).to_le_bytes()); // 8
        let plen = self.payload_len.unwrap_or(self.payload.len() as u64);
        b.extend_from_slice(&plen.to_le_bytes()); // 12
        b.extend_from_slice(&CRC32C.checksum(&self.payload).to_le_bytes()); // 20
        b.extend_from_slice(&self.stream_id.to_le_bytes()); // 24
        b.extend_from_slice(&self.sequence.to_le_bytes()); // 28
        b.extend_from_slice(&self.timestamp_us.to_le_bytes()); // 36
        for d in self.dims {
            b.extend_from_slice(&d.to_le_bytes()); // 44, 48, 52
        }
        b.push(self.scalar); // 56
        b.push(self.frame); // 57
        b.extend_from_slice(&(self.name.len() as u16).to_le_bytes()); // 58
        for s in self.spacing {
            b.extend_from_slice(&s.to_le_bytes()); // 60..72
        }
        for t in self.transform {
            b.extend_from_slice(&t.to_le_bytes()); // 72..136
        }
        for g in self.acoustic {
            b.extend_from_slice(&g.to_le_bytes()); // 136..164
        }
        b.extend_from_slice(&self.name); // 164
        assert_eq!(b.len(), header_len - 4);
        let crc = CRC32C.checksum(&b);
        b.extend_from_slice(&crc.to_le_bytes());
        b.extend_from_slice(&self.payload);
        b
    }
}

fn buf(b: &[u8]) -> BytesMut {
    BytesMut::from(b)
}

fn decode_all(bytes: &[u8]) -> Vec<Result<NativeMessage, DecodeError>> {
    let mut b = buf(bytes);
    let mut out = Vec::new();
    let limits = Limits::default();
    for _ in 0..10_000 {
        match native::decode(&mut b, &limits) {
            Ok(Some(m)) => out.push(Ok(m)),
            Ok(None) => break,
            Err(e) => out.push(Err(e)),
        }
    }
    out
}

fn one(bytes: &[u8]) -> Result<Option<NativeMessage>, DecodeError> {
    native::decode(&mut buf(bytes), &Limits::default())
}

fn sample_volume() -> Volume {
    let mut v = Volume::new([4, 3, 2], Voxels::U16((0..24).map(|i| i * 1000).collect())).unwrap();
    v.stream = "probe-1".into();
    v.sequence = 7;
    v.timestamp_us = 123_456_789;
    v.spacing = [0.3, 0.4, 0.5];
    v.frame = CoordinateFrame::Lps;
    v.acoustic = Some(AcousticGeometry {
        azimuth_rad: 1.0,
        elevation_rad: 0.5,
        depth_min_mm: 5.0,
        depth_max_mm: 120.0,
        apex_mm: [0.6, 0.4, -10.0],
    });
    v
}

fn encoded(v: &Volume) -> Vec<u8> {
    let mut b = BytesMut::new();
    native::encode(&NativeMessage::Volume(v.clone()), &mut b).unwrap();
    b.to_vec()
}

#[test]
fn hand_built_frame_decodes_field_by_field() {
    let raw = Raw::small();
    let bytes = raw.bytes();
    assert_eq!(bytes.len(), 168 + 5 + 6);
    let Some(NativeMessage::Volume(v)) = one(&bytes).unwrap() else {
        panic!("expected a volume")
    };
    assert_eq!(v.stream, "probe");
    assert_eq!(v.sequence, 42);
    assert_eq!(v.timestamp_us, 1_700_000_000_123_456);
    assert_eq!(v.dims, [2, 3, 1]);
    assert_eq!(v.frame, CoordinateFrame::Lps);
    assert_eq!(v.spacing, [0.5, 0.25, 2.0]);
    assert_eq!(v.transform[0][3], 10.0);
    assert_eq!(v.transform[1][3], -5.0);
    assert_eq!(v.transform[2][3], 2.5);
    assert_eq!(v.acoustic, None);
    assert_eq!(v.voxels, Voxels::U8(vec![0, 1, 2, 3, 254, 255]));
}

#[test]
fn encoder_writes_exactly_the_hand_built_bytes() {
    let raw = Raw::small();
    let mut v = Volume::new([2, 3, 1], Voxels::U8(raw.payload.clone())).unwrap();
    v.stream = "probe".into();
    v.sequence = 42;
    v.timestamp_us = raw.timestamp_us;
    v.spacing = raw.spacing;
    v.frame = CoordinateFrame::Lps;
    v.transform[0][3] = 10.0;
    v.transform[1][3] = -5.0;
    v.transform[2][3] = 2.5;
    let mut expect = Raw {
        stream_id: native::stream_id("probe"),
        ..Raw::small()
    }
    .bytes();
    assert_eq!(encoded(&v), expect);
    // A numeric stream name travels as the stream id alone.
    v.stream = "17".into();
    expect = Raw {
        stream_id: 17,
        name: vec![],
        ..Raw::small()
    }
    .bytes();
    assert_eq!(encoded(&v), expect);
    assert_eq!(native::stream_id("17"), 17);
    assert_eq!(native::stream_id("017"), CRC32C.checksum(b"017"));
    assert_eq!(native::stream_id("0"), CRC32C.checksum(b"0"));
    assert_eq!(native::stream_id(""), 0);
    // Every name comes back as it was sent.
    for name in ["", "0", "17", "017", "4294967295", "4294967296", "probe"] {
        v.stream = name.into();
        let Some(NativeMessage::Volume(got)) = one(&encoded(&v)).unwrap() else {
            panic!("no volume")
        };
        assert_eq!(got.stream, name);
    }
}

#[test]
fn public_offsets_match_the_layout() {
    let bytes = Raw::small().bytes();
    assert_eq!(&bytes[native::OFFSET_MAGIC..4], b"E4DV");
    assert_eq!(bytes[native::OFFSET_KIND], native::KIND_VOLUME);
    assert_eq!(
        u32::from_le_bytes(
            bytes[native::OFFSET_DIMS..native::OFFSET_DIMS + 4]
                .try_into()
                .unwrap()
        ),
        2
    );
    assert_eq!(
        u64::from_le_bytes(
            bytes[native::OFFSET_PAYLOAD_LEN..native::OFFSET_PAYLOAD_LEN + 8]
                .try_into()
                .unwrap()
        ),
        6
    );
    assert_eq!(
        &bytes[native::OFFSET_NAME..native::OFFSET_NAME + 5],
        b"probe"
    );
    assert_eq!(native::HEADER_LEN, 168);
}

#[test]
fn control_messages_hand_built() {
    // Hello: payload = u16 version, u16 len + name, u16 count, (u16 len + capability)*.
    let mut p = Vec::new();
    p.extend_from_slice(&1u16.to_le_bytes());
    p.extend_from_slice(&3u16.to_le_bytes());
    p.extend_from_slice(b"sim");
    p.extend_from_slice(&2u16.to_le_bytes());
    p.extend_from_slice(&6u16.to_le_bytes());
    p.extend_from_slice(b"volume");
    p.extend_from_slice(&5u16.to_le_bytes());
    p.extend_from_slice(b"stats");
    let mut b = Vec::new();
    b.extend_from_slice(b"E4DV");
    b.push(1);
    b.push(2);
    b.extend_from_slice(&0u16.to_le_bytes());
    b.extend_from_slice(&28u32.to_le_bytes());
    b.extend_from_slice(&(p.len() as u64).to_le_bytes());
    b.extend_from_slice(&CRC32C.checksum(&p).to_le_bytes());
    let crc = CRC32C.checksum(&b);
    b.extend_from_slice(&crc.to_le_bytes());
    b.extend_from_slice(&p);
    let hello = Hello {
        protocol_version: 1,
        client: "sim".into(),
        capabilities: vec!["volume".into(), "stats".into()],
    };
    assert_eq!(one(&b).unwrap(), Some(NativeMessage::Hello(hello.clone())));
    let mut enc = BytesMut::new();
    native::encode(&NativeMessage::Hello(hello), &mut enc).unwrap();
    assert_eq!(enc.to_vec(), b);
}

#[test]
fn stats_and_bye_round_trip() {
    let msgs = [
        NativeMessage::Stats(Stats {
            entries: vec![("volumes_received".into(), 12.0), ("mb_per_s".into(), 33.5)],
        }),
        NativeMessage::Bye {
            reason: "shutting down".into(),
        },
        NativeMessage::Stats(Stats::default()),
    ];
    let mut b = BytesMut::new();
    for m in &msgs {
        native::encode(m, &mut b).unwrap();
    }
    let got: Vec<_> = decode_all(&b).into_iter().map(Result::unwrap).collect();
    assert_eq!(got, msgs);
}

#[test]
fn every_scalar_type_and_geometry_round_trips() {
    let v = sample_volume();
    for voxels in [
        Voxels::U8((0..24).collect()),
        Voxels::U16((0..24).map(|i| i * 2000).collect()),
        Voxels::F32((0..24).map(|i| i as f32 / 23.0).collect()),
    ] {
        let v = Volume {
            voxels,
            ..v.clone()
        };
        assert_eq!(one(&encoded(&v)).unwrap(), Some(NativeMessage::Volume(v)));
    }
}

#[test]
fn truncated_at_every_offset_waits_and_never_errors() {
    let bytes = encoded(&sample_volume());
    for cut in 0..bytes.len() {
        let mut b = buf(&bytes[..cut]);
        assert_eq!(
            native::decode(&mut b, &Limits::default()),
            Ok(None),
            "cut at {cut}"
        );
        assert_eq!(b.len(), cut, "nothing consumed at cut {cut}");
    }
    assert!(matches!(one(&bytes), Ok(Some(NativeMessage::Volume(_)))));
}

#[test]
fn corrupted_payload_is_a_checksum_error() {
    let mut bytes = encoded(&sample_volume());
    let last = bytes.len() - 1;
    bytes[last] ^= 0x40;
    assert!(matches!(one(&bytes), Err(DecodeError::Checksum { .. })));
}

#[test]
fn corrupted_header_is_a_checksum_error() {
    let mut bytes = encoded(&sample_volume());
    bytes[native::OFFSET_SEQUENCE] ^= 1;
    let e = one(&bytes).unwrap_err();
    assert!(matches!(e, DecodeError::Checksum { .. }), "{e}");
}

#[test]
fn payload_length_not_dims_times_scalar_size() {
    let raw = Raw {
        payload: vec![0; 7],
        ..Raw::small()
    };
    let e = one(&raw.bytes()).unwrap_err();
    common::assert_invalid_naming(&e, "need 6 bytes");
}

#[test]
fn zero_dims_overflowing_dims_and_axis_limits() {
    let e = one(&Raw {
        dims: [2, 0, 3],
        payload: vec![],
        ..Raw::small()
    }
    .bytes())
    .unwrap_err();
    assert!(matches!(e, DecodeError::Invalid(_)), "{e}");

    // Product overflows u64 even with every per-axis limit lifted.
    let limits = Limits {
        max_axis: u32::MAX,
        max_voxels: u64::MAX - 1,
        ..Default::default()
    };
    let raw = Raw {
        dims: [u32::MAX; 3],
        payload: vec![],
        ..Raw::small()
    };
    let e = native::decode(&mut buf(&raw.bytes()), &limits).unwrap_err();
    assert!(
        matches!(
            e,
            DecodeError::LimitExceeded {
                what: "voxel count",
                value: u64::MAX,
                ..
            }
        ),
        "{e}"
    );

    let limits = Limits {
        max_axis: 4,
        ..Default::default()
    };
    let at = Raw {
        dims: [4, 1, 1],
        payload: vec![9; 4],
        ..Raw::small()
    };
    assert!(matches!(
        native::decode(&mut buf(&at.bytes()), &limits),
        Ok(Some(NativeMessage::Volume(_)))
    ));
    let past = Raw {
        dims: [1, 5, 1],
        payload: vec![9; 5],
        ..Raw::small()
    };
    assert_eq!(
        native::decode(&mut buf(&past.bytes()), &limits),
        Err(DecodeError::LimitExceeded {
            what: "y axis size",
            value: 5,
            limit: 4
        })
    );
}

#[test]
fn huge_payload_claim_is_refused_without_allocating() {
    let raw = Raw {
        payload: vec![],
        payload_len: Some(1 << 63),
        ..Raw::small()
    };
    let bytes = raw.bytes();
    let mut b = buf(&bytes);
    let cap = b.capacity();
    let e = native::decode(&mut b, &Limits::default()).unwrap_err();
    assert!(
        matches!(e, DecodeError::LimitExceeded { value, .. } if value == 1 << 63),
        "{e}"
    );
    assert!(
        b.capacity() <= cap,
        "buffer grew from {cap} to {}",
        b.capacity()
    );

    // The codec does not reserve for it either, and stays usable.
    let mut codec = NativeCodec::default();
    let mut b = buf(&bytes);
    let cap = b.capacity();
    assert!(matches!(
        codec.decode(&mut b),
        Err(CodecError::Frame(DecodeError::LimitExceeded { .. }))
    ));
    assert!(b.capacity() <= cap);
}

#[test]
fn codec_reserves_a_payload_only_after_the_header_checks() {
    // 512³ u8 = max_voxels: a legal claim, but no payload follows yet.
    let raw = Raw {
        dims: [512, 512, 512],
        payload: vec![],
        payload_len: Some(512 * 512 * 512),
        ..Raw::small()
    };
    let header = raw.bytes();
    let mut codec = NativeCodec::default();
    let mut b = buf(&header);
    assert!(matches!(codec.decode(&mut b), Ok(None)));
    assert!(
        b.capacity() >= 512 * 512 * 512,
        "verified frame: payload reserved"
    );

    // The same header with one flipped bit: a checksum error, nothing reserved.
    let mut bad = header.clone();
    bad[native::OFFSET_DIMS + 1] ^= 4;
    let mut codec = NativeCodec::default();
    let mut b = buf(&bad);
    let cap = b.capacity();
    assert!(matches!(
        codec.decode(&mut b),
        Err(CodecError::Frame(DecodeError::Checksum { .. }))
    ));
    assert!(matches!(codec.decode(&mut b), Ok(None)));
    assert!(b.capacity() <= cap.max(native::MAX_HEADER_LEN));

    // A header length claim is waited for only up to MAX_HEADER_LEN.
    let mut long = header.clone();
    long[native::OFFSET_HEADER_LEN..native::OFFSET_HEADER_LEN + 4]
        .copy_from_slice(&(native::MAX_HEADER_LEN as u32).to_le_bytes());
    let mut codec = NativeCodec::default();
    let mut b = buf(&long);
    assert!(matches!(codec.decode(&mut b), Ok(None)));
    assert!(b.capacity() <= native::MAX_HEADER_LEN * 2);
}

#[test]
fn unsupported_version_kind_and_flags() {
    for (raw, kind) in [
        (Raw::small_with(|r| r.version = 2), "unsupported"),
        (Raw::small_with(|r| r.kind = 9), "unsupported"),
        (Raw::small_with(|r| r.flags = 0x8000), "unsupported"),
        (Raw::small_with(|r| r.scalar = 7), "unsupported"),
        (Raw::small_with(|r| r.frame = 3), "invalid"),
    ] {
        let e = one(&raw.bytes()).unwrap_err();
        assert_eq!(e.key(), kind, "{e}");
    }
}

#[test]
fn bad_geometry_and_names_are_invalid() {
    for (what, raw) in [
        ("negative spacing", Raw::small_with(|r| r.spacing[1] = -1.0)),
        // The last row must be 0 0 0 1.
        (
            "transform's last row",
            Raw::small_with(|r| r.transform[12] = 1.0),
        ),
        (
            "azimuth over π",
            Raw::small_with(|r| {
                r.flags = 1;
                r.acoustic = [4.0, 0.5, 5.0, 100.0, 0.0, 0.0, 0.0];
            }),
        ),
        (
            "name not UTF-8",
            Raw::small_with(|r| r.name = vec![0xff, 0xfe]),
        ),
        (
            "control character in the name",
            Raw::small_with(|r| r.name = b"a\nb".to_vec()),
        ),
    ] {
        assert!(
            matches!(one(&raw.bytes()), Err(DecodeError::Invalid(_))),
            "{what}"
        );
    }
}

#[test]
fn control_payload_over_metadata_limit() {
    let big = NativeMessage::Bye {
        reason: "x".repeat(100),
    };
    let mut b = BytesMut::new();
    native::encode(&big, &mut b).unwrap();
    let limits = Limits {
        max_metadata_bytes: 99,
        ..Default::default()
    };
    assert_eq!(
        native::decode(&mut b, &limits),
        Err(DecodeError::LimitExceeded {
            what: "control payload length",
            value: 100,
            limit: 99
        })
    );
    let many = NativeMessage::Stats(Stats {
        entries: (0..5).map(|i| (format!("k{i}"), 1.0)).collect(),
    });
    let mut b = BytesMut::new();
    native::encode(&many, &mut b).unwrap();
    let limits = Limits {
        max_metadata_entries: 4,
        ..Default::default()
    };
    assert!(matches!(
        native::decode(&mut b, &limits),
        Err(DecodeError::LimitExceeded {
            what: "stats entries",
            value: 5,
            ..
        })
    ));
}

#[test]
fn reseal_makes_a_deliberately_wrong_field_pass_the_crc() {
    let mut bytes = encoded(&sample_volume());
    bytes[native::OFFSET_DIMS] = 5; // 5 × 3 × 2 u16 ≠ payload length
    assert!(native::reseal(&mut bytes));
    let e = one(&bytes).unwrap_err();
    assert!(matches!(e, DecodeError::Invalid(_)), "{e}");
}

#[test]
fn garbage_then_good_frame_resynchronises() {
    let good = encoded(&sample_volume());
    let mut bytes = b"HTTP/1.1 garbage E4 E4D E4DX \x00\x01".to_vec();
    bytes.extend_from_slice(&good);
    let out = decode_all(&bytes);
    assert_eq!(out.len(), 2, "{out:?}");
    assert!(matches!(out[0], Err(DecodeError::Invalid(_))));
    assert_eq!(out[1], Ok(NativeMessage::Volume(sample_volume())));
}

#[test]
fn bad_crc_frame_then_good_frame() {
    let good = encoded(&sample_volume());
    let mut bad = good.clone();
    let last = bad.len() - 1;
    bad[last] ^= 1;
    let bytes = [bad.clone(), good.clone()].concat();
    let out = decode_all(&bytes);
    assert_eq!(out.len(), 2, "{out:?}");
    assert!(matches!(out[0], Err(DecodeError::Checksum { .. })));
    assert!(matches!(out[1], Ok(NativeMessage::Volume(_))));

    // A broken header: scanned past silently by the codec, good frame after it.
    let mut bad_header = good.clone();
    bad_header[native::OFFSET_TIMESTAMP] ^= 0xff;
    let bytes = [bad_header, good.clone(), bad, good].concat();
    let mut codec = NativeCodec::default();
    let mut b = buf(&bytes);
    let mut results = Vec::new();
    for _ in 0..10 {
        match codec.decode(&mut b) {
            Ok(None) => break,
            r => results.push(r),
        }
    }
    assert_eq!(results.len(), 4, "{results:?}");
    assert!(matches!(
        results[0],
        Err(CodecError::Frame(DecodeError::Checksum { .. }))
    ));
    assert!(matches!(results[1], Ok(Some(NativeMessage::Volume(_)))));
    assert!(matches!(
        results[2],
        Err(CodecError::Frame(DecodeError::Checksum { .. }))
    ));
    assert!(matches!(results[3], Ok(Some(NativeMessage::Volume(_)))));
    let c = codec.counters();
    assert_eq!(c.bad_frames, 1);
    assert_eq!(c.garbage_runs, 1);
    assert_eq!(c.bytes as usize, 2 * encoded(&sample_volume()).len());
}

#[test]
fn codec_skips_a_bad_frame_arriving_in_pieces() {
    let good = encoded(&sample_volume());
    let mut bad = good.clone();
    bad[native::OFFSET_PAYLOAD_CRC] ^= 1;
    let stream = [bad, good].concat();
    let mut codec = NativeCodec::default();
    let mut b = BytesMut::new();
    let mut errors = 0;
    let mut volumes = 0;
    for chunk in stream.chunks(7) {
        b.put_slice(chunk);
        loop {
            match codec.decode(&mut b) {
                Ok(Some(_)) => volumes += 1,
                Ok(None) => break,
                Err(e) => {
                    assert!(e.is_recoverable());
                    errors += 1;
                }
            }
        }
    }
    assert_eq!((errors, volumes), (1, 1));
}

#[test]
fn codec_gives_up_after_the_resync_budget() {
    let limits = Limits {
        max_resync_bytes: 1000,
        ..Default::default()
    };
    let mut codec = NativeCodec::new(limits);
    let mut b = buf(&[0x55u8; 600]);
    assert!(matches!(codec.decode(&mut b), Err(CodecError::Frame(_))));
    assert!(matches!(codec.decode(&mut b), Ok(None)));
    b.put_slice(&[0x55u8; 600]);
    let e = codec.decode(&mut b).unwrap_err();
    assert!(!e.is_recoverable());
    assert!(matches!(codec.decode(&mut b), Err(CodecError::Fatal(_))));
}

#[test]
fn framed_read_over_a_byte_slice() {
    use futures::StreamExt;
    let good = encoded(&sample_volume());
    let mut bad = good.clone();
    let last = bad.len() - 1;
    bad[last] ^= 1;
    let bytes = [good.clone(), bad, good].concat();
    let reader = tokio_util::codec::FramedRead::new(&bytes[..], NativeCodec::default());
    let items: Vec<_> = futures::executor::block_on(reader.collect::<Vec<_>>());
    // FramedRead ends the stream after an error item; the first good frame and the error come
    // through, and polling a fresh FramedRead on the rest would go on.
    assert!(matches!(items[0], Ok(NativeMessage::Volume(_))));
    assert!(matches!(&items[1], Err(e) if e.is_recoverable()));
}

fn arb_volume() -> impl Strategy<Value = Volume> {
    (
        common::arb_dims(),
        "[a-z0-9_-]{0,12}",
        any::<(u64, u64)>(),
        any::<(bool, bool)>(),
    )
        .prop_flat_map(|(dims, name, (seq, ts), (lps, sector))| {
            let n = dims.iter().product::<u32>() as usize;
            (
                common::arb_voxels(n),
                prop::array::uniform3(0.01f32..10.0),
                prop::array::uniform3(-500f32..500.0),
                -3.0f32..3.0,
            )
                .prop_map(move |(voxels, spacing, origin, angle)| Volume {
                    stream: name.clone(),
                    sequence: seq,
                    timestamp_us: ts,
                    dims,
                    spacing,
                    transform: common::rotation(2, angle, origin),
                    frame: common::coordinate_frame(lps),
                    acoustic: sector.then_some(AcousticGeometry {
                        azimuth_rad: 1.2,
                        elevation_rad: 0.7,
                        depth_min_mm: 3.0,
                        depth_max_mm: 90.0,
                        apex_mm: origin,
                    }),
                    voxels,
                })
        })
}

proptest! {
    #[test]
    fn round_trip(v in arb_volume()) {
        let bytes = encoded(&v);
        let mut b = buf(&bytes);
        let got = native::decode(&mut b, &Limits::default()).unwrap();
        prop_assert!(b.is_empty());
        prop_assert_eq!(got, Some(NativeMessage::Volume(v)));
    }

    #[test]
    fn random_bytes_never_panic(data in prop::collection::vec(any::<u8>(), 0..600)) {
        let _ = decode_all(&data);
        let mut codec = NativeCodec::default();
        let mut b = buf(&data);
        for _ in 0..100 {
            if let Ok(None) | Err(CodecError::Fatal(_)) = codec.decode(&mut b) { break }
        }
    }

    #[test]
    fn flipped_bit_is_always_detected(
        v in arb_volume(), at in any::<prop::sample::Index>(), bit in 0u8..8
    ) {
        let mut bytes = encoded(&v);
        let i = at.index(bytes.len());
        bytes[i] ^= 1 << bit;
        // CRC-32C catches every single-bit error: nothing decodes, something is reported.
        let out = decode_all(&bytes);
        // A flip in the header length may only make the decoder wait for a longer header.
        let in_header_len = (native::OFFSET_HEADER_LEN..native::OFFSET_HEADER_LEN + 4).contains(&i);
        prop_assert!(!out.is_empty() || in_header_len, "nothing reported for a flip at {}", i);
        prop_assert!(out.iter().all(|r| r.is_err()), "{:?}", out);
    }
}

#[test]
fn announced_gives_the_frame_size_before_its_payload_is_buffered() {
    let mut v = Volume::new([16, 8, 4], Voxels::U16(vec![7; 16 * 8 * 4])).unwrap();
    v.stream = "probe-a".into();
    let mut frame = BytesMut::new();
    native::encode(&NativeMessage::Volume(v.clone()), &mut frame).unwrap();
    let codec = NativeCodec::new(Limits::default());
    let header_len = frame.len() - v.byte_len();
    // An incomplete header announces nothing; a verified one announces the whole frame.
    assert_eq!(codec.announced(&frame[..header_len - 1]), None);
    let a = codec
        .announced(&frame[..header_len])
        .expect("header complete");
    assert_eq!(a.wire_bytes, frame.len());
    assert_eq!(a.voxel_bytes, v.byte_len() as u64);
    assert_eq!(a.stream, "probe-a");
    assert_eq!(codec.announced(&frame), Some(a));
    // A damaged header (its CRC fails) and garbage in front announce nothing.
    let mut bad = frame.to_vec();
    bad[native::OFFSET_SEQUENCE] ^= 1;
    assert_eq!(codec.announced(&bad), None);
    let mut junk = b"xx".to_vec();
    junk.extend_from_slice(&frame);
    assert_eq!(codec.announced(&junk), None);
    // A control frame carries no voxels.
    let mut hello = BytesMut::new();
    native::encode(
        &NativeMessage::Hello(Hello {
            protocol_version: native::PROTOCOL_VERSION,
            client: "t".into(),
            capabilities: vec![],
        }),
        &mut hello,
    )
    .unwrap();
    let a = codec.announced(&hello).expect("control header");
    assert_eq!((a.wire_bytes, a.voxel_bytes), (hello.len(), 0));
    // Announcing does not consume: the codec still decodes the frame.
    let mut c = NativeCodec::new(Limits::default());
    let mut b = frame.clone();
    assert!(matches!(
        c.decode(&mut b),
        Ok(Some(NativeMessage::Volume(_)))
    ));
}
