//! Writes seed corpora (valid messages of every kind) to `corpus/native` and `corpus/igtl`, so
//! the fuzzers start past the CRC checks, and volume files (ours in every encoding, the
//! third-party fixtures and the damaged corpus) to `corpus/nrrd` and `corpus/metaimage`:
//! `cargo run --example seeds` in `protocol/fuzz`.

use std::fs;

use bytes::BytesMut;
use protocol::file::{self, Encoding, WriteOptions};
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
    file_seeds()?;
    Ok(())
}

/// Volume files: ours (3D and 4D, raw and gzip, attached) and the committed fixtures.
fn file_seeds() -> std::io::Result<()> {
    fs::create_dir_all("corpus/nrrd")?;
    fs::create_dir_all("corpus/metaimage")?;
    let tmp = std::env::temp_dir().join(format!("fuzz-seeds-{}", std::process::id()));
    fs::create_dir_all(&tmp)?;
    let mut n = 0;
    for (i, v) in volumes().into_iter().enumerate() {
        for (j, encoding) in [Encoding::Raw, Encoding::Gzip].into_iter().enumerate() {
            let o = WriteOptions { encoding };
            for (ext, dir) in [("nrrd", "corpus/nrrd"), ("mha", "corpus/metaimage")] {
                let p = tmp.join(format!("v.{ext}"));
                file::write_volume(&p, &v, &o).map_err(std::io::Error::other)?;
                fs::copy(&p, format!("{dir}/ours-3d-{i}-{j}.{ext}"))?;
                let q = tmp.join(format!("s.{ext}"));
                file::write_sequence(&q, &[v.clone(), v.clone()], &o)
                    .map_err(std::io::Error::other)?;
                fs::copy(&q, format!("{dir}/ours-4d-{i}-{j}.{ext}"))?;
                n += 2;
            }
        }
    }
    for dir in ["../tests/fixtures/files", "../tests/fixtures/files/damaged"] {
        for e in fs::read_dir(dir)? {
            let p = e?.path();
            let name = p.file_name().and_then(|s| s.to_str()).unwrap_or("").to_owned();
            let to = if name.ends_with(".nrrd") || name.ends_with(".nhdr") {
                "corpus/nrrd"
            } else if name.ends_with(".mha") || name.ends_with(".mhd") {
                "corpus/metaimage"
            } else {
                continue;
            };
            fs::copy(&p, format!("{to}/fixture-{name}"))?;
            n += 1;
        }
    }
    let _ = fs::remove_dir_all(&tmp);
    println!("{n} volume-file seeds");
    Ok(())
}