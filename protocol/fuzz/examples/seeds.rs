//! Writes seed corpora (valid messages of every kind) to `corpus/native` and `corpus/igtl`, so
//! the fuzzers start past the CRC checks: `cargo run --example seeds` in `protocol/fuzz`.

use std::fs;

use bytes::BytesMut;
use protocol::igtl::{self, HeaderVersion, Message, Outgoing, Status};
use protocol::native::{self, Hello, NativeMessage, Stats};
use protocol::{AcousticGeometry, Volume, Voxels};

fn volumes() -> Vec<Volume> {
    let mut a = Volume::new([3, 2, 2], Voxels::U8((0..12).collect())).expect("volume");
    a.stream = "probe".into();
    a.acoustic = Some(AcousticGeometry {
        azimuth_rad: 1.0,
        elevation_rad: 0.8,
        depth_min_mm: 1.0,
        depth_max_mm: 50.0,
        apex_mm: [1.0, 0.5, -3.0],
    });
    let b = Volume::new([2, 2, 1], Voxels::U16(vec![1, 500, 65535, 0])).expect("volume");
    let c = Volume::new([1, 3, 1], Voxels::F32(vec![0.0, 0.5, 1.0])).expect("volume");
    vec![a, b, c]
}

fn main() -> std::io::Result<()> {
    fs::create_dir_all("corpus/native")?;
    fs::create_dir_all("corpus/igtl")?;
    let mut natives: Vec<NativeMessage> =
        volumes().into_iter().map(NativeMessage::Volume).collect();
    natives.push(NativeMessage::Hello(Hello {
        protocol_version: 1,
        client: "seed".into(),
        capabilities: vec!["volume".into()],
    }));
    natives.push(NativeMessage::Stats(Stats {
        entries: vec![("frames".into(), 3.0)],
    }));
    natives.push(NativeMessage::Bye {
        reason: "done".into(),
    });
    for (i, m) in natives.iter().enumerate() {
        let mut b = BytesMut::new();
        b.extend_from_slice(&[16]); // the chunk-size byte the target reads first
        native::encode(m, &mut b).expect("encode");
        fs::write(format!("corpus/native/seed-{i}"), &b)?;
    }
    let mut msgs: Vec<Message> = volumes().into_iter().map(Message::Image).collect();
    msgs.extend([
        Message::Status(Status::ok("ready")),
        Message::GetImage,
        Message::StartImage,
        Message::StopImage,
        Message::RtsImage { status: 0 },
    ]);
    for (i, m) in msgs.into_iter().enumerate() {
        for version in [HeaderVersion::V1, HeaderVersion::V2] {
            let v3 = version == HeaderVersion::V2;
            let out = Outgoing {
                version,
                message_id: if v3 { 9 } else { 0 },
                metadata: if v3 {
                    vec![("Unit".into(), "mm".into())]
                } else {
                    vec![]
                },
                ..Outgoing::new(m.clone(), "Seed")
            };
            let mut b = BytesMut::new();
            b.extend_from_slice(&[16]);
            igtl::encode_outgoing(&out, &mut b).expect("encode");
            fs::write(format!("corpus/igtl/seed-{i}-v{}", version as u16), &b)?;
        }
    }
    Ok(())
}
