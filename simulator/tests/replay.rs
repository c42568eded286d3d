//! Replay of recorded files: a `.seq.nrrd` at its own frame times (paused clock), a folder of
//! signed MetaImage files looping at a rate with a fault, folder order and timestamps, the
//! OpenIGTLink server pushing a replay to a client that asks for nothing, and the CLI.

use futures::StreamExt;
use protocol::file::{self, ReadOptions, Window, WriteOptions};
use protocol::igtl::{self, Message};
use protocol::native::{NativeCodec, NativeMessage};
use protocol::{DecodeError, Volume, Voxels, WireFormat};
use simulator::stream::{
    Fault, FaultPlan, Replay, ReplayOptions, Schedule, StopReason, StreamConfig, run_with,
};
mod common;

use common::{client_message, igtl_session, native_receiver, pipes};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;
use tokio_util::codec::FramedRead;

struct Scratch(PathBuf);

impl Scratch {
    fn new(name: &str) -> Scratch {
        let p = std::env::temp_dir().join(format!("sim-replay-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        Scratch(p)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn frame(k: u64, t_us: u64) -> Volume {
    let mut v = Volume::new(
        [6, 5, 4],
        Voxels::U8((0..120).map(|i| (i as u64 * 7 + k * 31) as u8).collect()),
    )
    .unwrap();
    v.spacing = [0.5, 0.6, 0.7];
    v.sequence = k;
    v.timestamp_us = t_us;
    v
}

fn config(format: WireFormat) -> StreamConfig {
    let mut c = StreamConfig::new("pipe", format, 25.0);
    c.timestamp_base_us = Some(5_000_000);
    c.device = "replay".into();
    c
}

#[tokio::test(start_paused = true)]
async fn a_seq_nrrd_replays_at_its_own_frame_times_once() {
    let dir = Scratch::new("seq");
    let times_ms = [0u64, 30, 80, 90, 150];
    let frames: Vec<Volume> = times_ms
        .iter()
        .enumerate()
        .map(|(k, &t)| frame(k as u64, 1_700_000_000_000_000 + t * 1000))
        .collect();
    let p = dir.0.join("rec.seq.nrrd");
    file::write_sequence(&p, &frames, &WriteOptions::default()).unwrap();
    let r = Arc::new(Replay::load(&p, &ReplayOptions::default()).unwrap());
    assert_eq!(r.len(), 5);
    let c = config(WireFormat::Native).with_replay(r, false, None);
    let (connect, conns) = pipes();
    let rx = tokio::spawn(native_receiver(conns));
    let report = run_with(c, connect, std::future::pending()).await.unwrap();
    let (got, errors) = rx.await.unwrap();
    assert!(errors.is_empty(), "{errors:?}");
    assert_eq!((report.frames, report.stopped), (5, StopReason::Finished));
    for (k, (at, v)) in got.iter().enumerate() {
        assert_eq!(v.voxels, frames[k].voxels, "frame {k}");
        assert_eq!((v.dims, v.spacing), (frames[k].dims, frames[k].spacing));
        assert_eq!(v.sequence, k as u64);
        assert_eq!(v.stream, "replay");
        // Timestamps: the base plus the file's own offsets.
        assert_eq!(v.timestamp_us, 5_000_000 + times_ms[k] * 1000);
        let gap = (*at - got[0].0).as_secs_f64() * 1e3;
        assert!(
            (gap - times_ms[k] as f64).abs() < 1.1,
            "frame {k} sent at {gap} ms"
        );
    }
}

#[tokio::test(start_paused = true)]
async fn a_folder_of_signed_files_loops_at_a_rate_with_one_window_and_faults() {
    let dir = Scratch::new("folder");
    // Three int16 MetaImage files with different ranges: one window for all.
    let ranges = [(-1000i16, 0i16), (-200, 500), (0, 3000)];
    for (k, (lo, hi)) in ranges.iter().enumerate() {
        let vals: Vec<i16> = (0..8)
            .map(|i| (i32::from(*lo) + (i32::from(*hi) - i32::from(*lo)) * i / 7) as i16)
            .collect();
        let mut text = b"ObjectType = Image\nNDims = 3\nDimSize = 2 2 2\nElementType = MET_SHORT\nElementDataFile = LOCAL\n".to_vec();
        for v in vals {
            text.extend_from_slice(&v.to_le_bytes());
        }
        std::fs::write(dir.0.join(format!("vol{}.mha", k + 1)), text).unwrap();
    }
    std::fs::write(dir.0.join("notes.txt"), "not a volume").unwrap();
    let r = Arc::new(Replay::load(&dir.0, &ReplayOptions::default()).unwrap());
    assert_eq!(r.len(), 3);
    assert!(r.offsets().is_none(), "MetaImage 3D files carry no times");
    // The common window is the union of the stored ranges: -1000 … 3000.
    let union = Window::new(-1000.0, 3000.0).unwrap();
    for (k, f) in r.frames().iter().enumerate() {
        let direct = file::read(
            dir.0.join(format!("vol{}.mha", k + 1)),
            &ReadOptions {
                window: Some(union),
                ..ReadOptions::default()
            },
        )
        .unwrap();
        assert_eq!(f.voxels, direct.frames[0].voxels);
    }
    let mut c =
        config(WireFormat::Native).with_replay(r.clone(), true, Some(Schedule::steady(50.0)));
    c.count = Some(7);
    c.faults = FaultPlan {
        at: [(4, Fault::WrongCrc)].into_iter().collect(),
        ..FaultPlan::default()
    };
    let (connect, conns) = pipes();
    let rx = tokio::spawn(native_receiver(conns));
    let report = run_with(c, connect, std::future::pending()).await.unwrap();
    let (got, errors) = rx.await.unwrap();
    assert_eq!(report.frames, 7);
    assert!(
        matches!(errors.as_slice(), [DecodeError::Checksum { .. }]),
        "{errors:?}"
    );
    let seqs: Vec<u64> = got.iter().map(|(_, v)| v.sequence).collect();
    assert_eq!(seqs, vec![0, 1, 2, 3, 5, 6]);
    for (_, v) in &got {
        assert_eq!(v.voxels, r.frame(v.sequence).voxels);
        assert_eq!(v.timestamp_us, 5_000_000 + v.sequence * 20_000);
    }
}

#[test]
fn folder_order_and_file_timestamps() {
    let dir = Scratch::new("order");
    for (name, k, t) in [
        ("f10.nrrd", 2u64, 300u64),
        ("f2.nrrd", 1, 100),
        ("f1.nrrd", 0, 0),
    ] {
        file::write_volume(
            dir.0.join(name),
            &frame(k, 1_700_000_000_000_000 + t * 1000),
            &WriteOptions::default(),
        )
        .unwrap();
    }
    let r = Replay::load(&dir.0, &ReplayOptions::default()).unwrap();
    let seq: Vec<u64> = r.frames().iter().map(|v| v.sequence).collect();
    assert_eq!(seq, vec![0, 1, 2], "natural order f1, f2, f10");
    assert_eq!(
        r.offsets().unwrap(),
        &[
            Duration::ZERO,
            Duration::from_millis(100),
            Duration::from_millis(300)
        ]
    );
    // A folder with a sequence in it, and the memory bound, are clear errors.
    file::write_sequence(
        dir.0.join("s.seq.nrrd"),
        &[frame(0, 1), frame(1, 2)],
        &WriteOptions::default(),
    )
    .unwrap();
    let e = Replay::load(&dir.0, &ReplayOptions::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("is a sequence"), "{e}");
    std::fs::remove_file(dir.0.join("s.seq.nrrd")).unwrap();
    let tight = ReplayOptions {
        max_bytes: 200,
        ..ReplayOptions::default()
    };
    let e = Replay::load(&dir.0, &tight).unwrap_err().to_string();
    assert!(e.contains("over the limit of 200 (--max-file-mib)"), "{e}");
}

#[tokio::test]
async fn serve_pushes_a_replay_to_a_silent_client_and_honours_stop_get_start() {
    use tokio::io::AsyncWriteExt;
    let frames: Vec<Volume> = (0..3).map(|k| frame(k, 0)).collect();
    let r = Arc::new(Replay::from_frames(frames.clone(), None, "three frames").unwrap());
    let c = config(WireFormat::OpenIgtLink).with_replay(r, true, Some(Schedule::steady(50.0)));
    let (mut msgs, mut wr, stop_tx, server) = igtl_session(c).await;
    let next =
        |m: Option<Result<(igtl::Header, Message), protocol::CodecError>>| m.unwrap().unwrap();
    // Nothing sent: images arrive anyway, the replay in order, looping.
    for k in 0..5u64 {
        let (h, m) = next(msgs.next().await);
        assert_eq!(h.type_name, "IMAGE");
        let Message::Image(v) = m else {
            panic!("{m:?}")
        };
        assert_eq!(
            v.voxels,
            frames[(k % 3) as usize].voxels,
            "pushed image {k}"
        );
    }
    wr.write_all(&client_message(Message::StopImage))
        .await
        .unwrap();
    loop {
        let (h, _) = next(msgs.next().await);
        if h.type_name == "RTS_IMAGE" {
            break;
        }
    }
    let quiet = tokio::time::timeout(Duration::from_millis(200), msgs.next()).await;
    assert!(quiet.is_err(), "images after STP_IMAGE");
    wr.write_all(&client_message(Message::GetImage))
        .await
        .unwrap();
    let (h, m) = next(msgs.next().await);
    assert_eq!(h.type_name, "IMAGE");
    assert!(matches!(m, Message::Image(_)));
    wr.write_all(&client_message(Message::StartImage))
        .await
        .unwrap();
    let (h, _) = next(msgs.next().await);
    assert_eq!(h.type_name, "RTS_IMAGE");
    let (h, m) = next(msgs.next().await);
    assert_eq!(h.type_name, "IMAGE");
    let Message::Image(v) = m else { panic!() };
    assert_eq!(
        v.voxels, frames[0].voxels,
        "STT_IMAGE starts the replay again"
    );
    stop_tx.send(()).unwrap();
    let report = server.await.unwrap().unwrap();
    assert_eq!(
        (
            report.pushed,
            report.stop_requests,
            report.get_requests,
            report.start_requests
        ),
        (1, 1, 1, 1)
    );
}

/// The CLI: `simulator stream --file` sends the file's frames to a receiver; `--file` with a
/// phantom option is refused.
#[tokio::test]
async fn cli_streams_a_file_and_refuses_phantom_options_beside_it() {
    let dir = Scratch::new("cli");
    let frames: Vec<Volume> = (0..3)
        .map(|k| frame(k, 1_700_000_000_000_000 + k * 10_000))
        .collect();
    let p = dir.0.join("c.seq.nrrd");
    file::write_sequence(&p, &frames, &WriteOptions::default()).unwrap();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let recv = tokio::spawn(async move {
        let (s, _) = listener.accept().await.unwrap();
        let mut f = FramedRead::new(s, NativeCodec::default());
        let mut got = Vec::new();
        while let Some(Ok(m)) = f.next().await {
            if let NativeMessage::Volume(v) = m {
                got.push(v);
            }
        }
        got
    });
    let exe = env!("CARGO_BIN_EXE_simulator");
    let out = tokio::process::Command::new(exe)
        .args(["stream", "--to", &addr, "--file"])
        .arg(&p)
        .output()
        .await
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let got = tokio::time::timeout(Duration::from_secs(20), recv)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(got.len(), 3);
    assert!(got.iter().zip(&frames).all(|(a, b)| a.voxels == b.voxels));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("replaying") && err.contains("with frame times"),
        "{err}"
    );
    let out = std::process::Command::new(exe)
        .args(["stream", "--to", &addr, "--phantom", "shell", "--file"])
        .arg(&p)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("cannot be used with"));
    let out = std::process::Command::new(exe)
        .args(["stream", "--to", &addr, "--file"])
        .arg(Path::new("/nonexistent/x.nrrd"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/x.nrrd"));
}
