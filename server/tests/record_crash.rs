//! A server process killed (SIGKILL) in the middle of a recording: every frame it had counted
//! as recorded (`recorded` in `/api/streams`) is read back from its `.seq.nrrd` segments,
//! voxel for voxel, while a sender was still streaming into it.

use std::io::{Read, Write};
use std::net::{TcpListener, TcpStream};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use bytes::BytesMut;
use protocol::file::{self, ReadOptions};
use protocol::native::{self, NativeMessage};
use protocol::{Volume, Voxels};

/// How long the server may take to start and to record the frames the test waits for.
const DEADLINE: Duration = Duration::from_secs(120);
/// Frames recorded before the kill.
const ACKED_BEFORE_KILL: u64 = 30;
const STREAM: &str = "crash";

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free loopback port")
}

fn volume(seq: u64) -> Volume {
    let v: Vec<u8> = (0..16 * 16 * 16u64)
        .map(|i| (i.wrapping_mul(31) ^ seq.wrapping_mul(131)) as u8)
        .collect();
    let mut vol = Volume::new([16, 16, 16], Voxels::U8(v)).expect("volume");
    vol.stream = STREAM.into();
    vol.sequence = seq;
    vol.timestamp_us = 1_700_000_000_000_000 + seq * 20_000;
    vol
}

/// `recorded` of the stream from `GET /api/streams`, when the server answers.
fn recorded(http: u16) -> Option<u64> {
    let mut s = TcpStream::connect(("127.0.0.1", http)).ok()?;
    s.set_read_timeout(Some(Duration::from_secs(5))).ok()?;
    s.write_all(b"GET /api/streams HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
        .ok()?;
    let mut text = String::new();
    s.read_to_string(&mut text).ok()?;
    let body = text.split_once("\r\n\r\n")?.1;
    let v: serde_json::Value = serde_json::from_str(body).ok()?;
    v.as_array()?
        .iter()
        .find(|s| s["stream"] == STREAM)?
        .get("recorded")?
        .as_u64()
}

fn segments(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|d| d.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    v.retain(|p| p.to_string_lossy().ends_with(".seq.nrrd"));
    v.sort();
    v
}

#[test]
fn a_killed_server_keeps_every_frame_it_had_recorded() {
    let root = std::env::temp_dir().join(format!("server-crash-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    let (ingest, http) = (free_port(), free_port());
    let log = std::fs::File::create(root.join("server.log")).unwrap();
    let mut child = Command::new(env!("CARGO_BIN_EXE_server"))
        .args(["serve", "--backend", "synthetic"])
        .args(["--listen", &format!("127.0.0.1:{ingest}")])
        .args(["--http-listen", &format!("127.0.0.1:{http}")])
        .arg("--record-dir")
        .arg(root.join("rec"))
        .args(["--record-segment-frames", "7", "--record-queue", "1024"])
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .expect("server binary starts");
    let start = Instant::now();
    let sock = loop {
        match TcpStream::connect(("127.0.0.1", ingest)) {
            Ok(s) => break s,
            Err(_) if start.elapsed() < DEADLINE => std::thread::sleep(Duration::from_millis(50)),
            Err(e) => {
                let _ = child.kill();
                panic!("server did not listen: {e}");
            }
        }
    };
    // A sender that keeps streaming until told to stop (or the server is gone).
    let stop = Arc::new(AtomicBool::new(false));
    let s2 = stop.clone();
    let sender = std::thread::spawn(move || {
        let mut sock = sock;
        let mut seq = 0u64;
        while !s2.load(Ordering::Relaxed) && seq < 100_000 {
            let mut b = BytesMut::new();
            native::encode(&NativeMessage::Volume(volume(seq)), &mut b).expect("encode");
            if sock.write_all(&b).is_err() {
                break;
            }
            seq += 1;
            std::thread::sleep(Duration::from_millis(5));
        }
        seq
    });
    let acked = loop {
        if let Some(n) = recorded(http)
            && n >= ACKED_BEFORE_KILL
        {
            break n;
        }
        if start.elapsed() > DEADLINE {
            let _ = child.kill();
            panic!("the server did not record {ACKED_BEFORE_KILL} frames in {DEADLINE:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    // SIGKILL while frames keep arriving: no shutdown, no flush.
    child.kill().expect("kill");
    let _ = child.wait();
    // The sender notices the dead peer by itself (its writes fail); stop it at the latest
    // after a while.
    let t = Instant::now();
    while !sender.is_finished() && t.elapsed() < Duration::from_secs(5) {
        std::thread::sleep(Duration::from_millis(10));
    }
    let by_itself = sender.is_finished();
    stop.store(true, Ordering::Relaxed);
    let sent = sender.join().expect("sender");
    assert!(
        by_itself,
        "the sender was not streaming into the server when it was killed"
    );
    assert!(sent >= acked, "{sent} sent, {acked} acknowledged");

    let dir = root.join("rec").join(STREAM);
    let segs = segments(&dir);
    assert!(segs.len() >= 4, "rotation every 7 frames: {segs:?}");
    let mut frames = Vec::new();
    for s in &segs {
        let f = file::read(s, &ReadOptions::default())
            .unwrap_or_else(|e| panic!("a segment on disk is unreadable after the kill: {e}"));
        assert!(f.frame_count <= 7);
        frames.extend(f.frames);
    }
    assert!(
        frames.len() as u64 >= acked,
        "{} frames on disk, {acked} acknowledged",
        frames.len()
    );
    for (i, f) in frames.iter().enumerate() {
        let want = volume(f.sequence);
        assert_eq!(f.voxels, want.voxels, "frame {i} (sequence {})", f.sequence);
        assert_eq!(f.timestamp_us, want.timestamp_us);
    }
    let seqs: Vec<u64> = frames.iter().map(|f| f.sequence).collect();
    assert!(seqs.windows(2).all(|w| w[0] < w[1]), "in order: {seqs:?}");
    // The queue (1024) never filled: the acknowledged frames are the first ones, without a gap.
    assert_eq!(seqs[..acked as usize], (0..acked).collect::<Vec<_>>()[..]);
    let _ = std::fs::remove_dir_all(&root);
}
