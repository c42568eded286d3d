//! The server's own logic over loopback with the synthetic renderer: accounting, isolation of a
//! bad stream, both wire formats, the connection cap, the read timeout, shutdown.
//! (Cross-crate end-to-end tests with the real renderer live in `tests/tests/server_e2e.rs`.)

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use bytes::BytesMut;
use protocol::igtl::{self, HeaderVersion, Message};
use protocol::native::{self, NativeMessage};
use protocol::{Volume, Voxels};
use server::render::{FrameRenderer, RenderFailure, SyntheticRenderer};
use server::stats::StreamStats;
use server::{Server, ServerConfig, ServerHandle};
use tokio::io::AsyncWriteExt;
use tokio::net::{TcpListener, TcpStream};

fn volume(stream: &str, seq: u64, n: u32) -> Volume {
    let voxels = (0..n * n * n)
        .map(|i| ((i as u64 * 7 + seq) % 251) as u8)
        .collect();
    let mut v = Volume::new([n, n, n], Voxels::U8(voxels)).unwrap();
    v.stream = stream.to_owned();
    v.sequence = seq;
    v
}

fn native_bytes(v: &Volume) -> BytesMut {
    let mut b = BytesMut::new();
    native::encode(&NativeMessage::Volume(v.clone()), &mut b).unwrap();
    b
}

fn igtl_bytes(v: &Volume) -> BytesMut {
    let mut b = BytesMut::new();
    igtl::encode(
        &Message::Image(v.clone()),
        &v.stream,
        v.timestamp_us,
        HeaderVersion::V1,
        &mut b,
    )
    .unwrap();
    b
}

fn small_config() -> ServerConfig {
    let mut c = ServerConfig::default();
    c.default_scene.viewport = [32, 32];
    c.read_timeout_s = 5.0;
    c
}

async fn start(
    cfg: ServerConfig,
    cost: [f64; 3],
) -> (ServerHandle, SocketAddr, tokio::task::JoinHandle<()>) {
    start_with(cfg, SyntheticRenderer::new(cost)).await
}

async fn start_with(
    cfg: ServerConfig,
    renderer: impl FrameRenderer + Send + 'static,
) -> (ServerHandle, SocketAddr, tokio::task::JoinHandle<()>) {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let server =
        Server::start_with_renderer(cfg, Box::new(move || Ok(Box::new(renderer) as _))).unwrap();
    let handle = server.handle();
    let task = tokio::spawn(async move {
        server
            .run(listener, std::future::pending::<()>())
            .await
            .unwrap();
    });
    (handle, addr, task)
}

/// Waits (bounded) until the stream has settled, then checks that everything received is
/// accounted for: `received = rendered + skipped_stale + rejected` with nothing pending.
async fn settled(h: &ServerHandle, stream: &str, received: u64) -> StreamStats {
    let t0 = Instant::now();
    let s = loop {
        match h.stream(stream) {
            Some(s) if s.received >= received && s.pending + s.in_flight == 0 => break s,
            other => assert!(
                t0.elapsed() < Duration::from_secs(20),
                "stream {stream} did not settle: {other:?}"
            ),
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    };
    assert_eq!(
        s.received,
        s.rendered + s.skipped_stale + s.rejected,
        "{s:?}"
    );
    s
}

/// Shuts the server down and waits (bounded) for it.
async fn stop(h: &ServerHandle, task: tokio::task::JoinHandle<()>) {
    h.shutdown();
    tokio::time::timeout(Duration::from_secs(10), task)
        .await
        .expect("server stops in time")
        .expect("server task");
}

#[tokio::test]
async fn native_and_igtl_volumes_are_all_accounted_for() {
    let (h, addr, task) = start(small_config(), [0.004, 0.0, 0.0]).await;
    let mut a = TcpStream::connect(addr).await.unwrap();
    let mut b = TcpStream::connect(addr).await.unwrap();
    for seq in 0..30 {
        a.write_all(&native_bytes(&volume("nat", seq, 12)))
            .await
            .unwrap();
        b.write_all(&igtl_bytes(&volume("igt", seq, 12)))
            .await
            .unwrap();
    }
    let sa = settled(&h, "nat", 30).await;
    let sb = settled(&h, "igt", 30).await;
    for s in [&sa, &sb] {
        assert_eq!(s.received, 30);
        assert_eq!(s.rejected, 0);
        assert!(s.rendered >= 1);
        assert_eq!(s.last_sequence, Some(29));
    }
    assert_eq!(sa.format, "native");
    assert_eq!(sb.format, "igtl");
    // The newest volume is always rendered last (latest wins, never a stale one after it).
    let f = h.latest_frame("nat").unwrap();
    assert_eq!(f.meta.sequence, 29);
    assert!(!h.snapshot_png("nat").unwrap().is_empty());
    assert!(!h.snapshot_exr("igt").unwrap().is_empty());
    assert!(!h.decisions("nat").unwrap().is_empty());
    stop(&h, task).await;
}

#[tokio::test]
async fn a_bad_stream_does_not_disturb_a_good_one() {
    let (h, addr, task) = start(small_config(), [0.001, 0.0, 0.0]).await;
    let mut good = TcpStream::connect(addr).await.unwrap();
    let mut bad = TcpStream::connect(addr).await.unwrap();
    for seq in 0..10 {
        good.write_all(&native_bytes(&volume("good", seq, 10)))
            .await
            .unwrap();
        // The bad sender: a good volume, a frame with a corrupted payload, garbage, a good one.
        let mut frame = native_bytes(&volume("bad", 2 * seq, 10));
        bad.write_all(&frame).await.unwrap();
        let n = frame.len();
        frame[n - 1] ^= 0xFF;
        bad.write_all(&frame).await.unwrap();
        bad.write_all(b"garbage garbage garbage").await.unwrap();
        bad.write_all(&native_bytes(&volume("bad", 2 * seq + 1, 10)))
            .await
            .unwrap();
        // NaN voxels in an f32 volume are sanitised and counted, not rejected.
        let mut f = Volume::new([4, 4, 4], Voxels::F32(vec![f32::NAN; 64])).unwrap();
        f.stream = "good".into();
        f.sequence = 1000 + seq;
        good.write_all(&native_bytes(&f)).await.unwrap();
    }
    let g = settled(&h, "good", 20).await;
    let b = settled(&h, "bad", 40).await;
    assert_eq!(g.received, 20);
    assert_eq!(g.rejected, 0);
    assert_eq!(g.non_finite_voxels, 640);
    assert_eq!(b.received, 40, "{b:?}");
    assert_eq!(b.rejected, 20, "{b:?}");
    assert_eq!(b.rejected_by_reason.get("checksum"), Some(&10));
    assert_eq!(b.rejected_by_reason.get("invalid"), Some(&10));
    stop(&h, task).await;
}

#[tokio::test]
async fn connection_cap_and_read_timeout() {
    let mut cfg = small_config();
    cfg.max_connections = 1;
    cfg.read_timeout_s = 0.3;
    let (h, addr, task) = start(cfg, [0.0; 3]).await;
    let opened = Instant::now();
    let _first = TcpStream::connect(addr).await.unwrap();
    tokio::time::sleep(Duration::from_millis(50)).await;
    let mut second = TcpStream::connect(addr).await.unwrap();
    // The second is closed at once: reading gives end of stream.
    let mut buf = [0u8; 1];
    let n = tokio::time::timeout(
        Duration::from_secs(5),
        tokio::io::AsyncReadExt::read(&mut second, &mut buf),
    )
    .await
    .unwrap()
    .unwrap_or(0);
    assert_eq!(n, 0);
    assert_eq!(h.status().connections_refused, 1);
    // The silent first one is closed by the read timeout, not before it.
    let t0 = Instant::now();
    while h.status().connections_open > 0 {
        assert!(
            t0.elapsed() < Duration::from_secs(20),
            "read timeout did not close"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(opened.elapsed() >= Duration::from_millis(300));
    let closes = h.status().connections_closed;
    assert_eq!(closes.refused_at_cap, 1, "{closes:?}");
    assert_eq!(closes.read_timeout, 1, "{closes:?}");
    assert_eq!(closes.total(), 2, "{closes:?}");
    // Unknown protocols are refused and counted.
    let mut http = TcpStream::connect(addr).await.unwrap();
    http.write_all(b"GET / HTTP/1.1\r\n\r\n").await.unwrap();
    let t0 = Instant::now();
    while !h
        .status()
        .unattributed_rejects
        .contains_key("unknown_format")
    {
        assert!(t0.elapsed() < Duration::from_secs(5));
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // The reject is counted before the connection task ends.
    let t0 = Instant::now();
    while h.status().connections_closed.unknown_format == 0 {
        assert!(t0.elapsed() < Duration::from_secs(5));
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert_eq!(h.status().connections_closed.total(), 3);
    stop(&h, task).await;
}

/// A renderer that holds each frame until the test lets it go: what arrives meanwhile is up to
/// the test, not to how fast the machine is.
struct GatedRenderer {
    started: std::sync::mpsc::Sender<u64>,
    go: std::sync::mpsc::Receiver<()>,
}

impl FrameRenderer for GatedRenderer {
    fn describe(&self) -> String {
        "gated".into()
    }

    fn render(
        &mut self,
        volume: &Volume,
        scene: &renderer::Scene,
    ) -> Result<renderer::Frame, RenderFailure> {
        let _ = self.started.send(volume.sequence);
        self.go
            .recv()
            .map_err(|_| RenderFailure::Render("test ended".into()))?;
        SyntheticRenderer::new([0.0; 3]).render(volume, scene)
    }
}

#[tokio::test]
async fn volumes_arriving_during_a_frame_are_skipped_stale_and_the_newest_wins() {
    let (started_tx, started) = std::sync::mpsc::channel();
    let (go, go_rx) = std::sync::mpsc::channel();
    let gated = GatedRenderer {
        started: started_tx,
        go: go_rx,
    };
    // The audit would render in this renderer too, and take the test's go-aheads.
    let mut cfg = small_config();
    cfg.audit.enabled = false;
    let (h, addr, task) = start_with(cfg, gated).await;
    let mut a = TcpStream::connect(addr).await.unwrap();
    a.write_all(&native_bytes(&volume("s", 0, 8)))
        .await
        .unwrap();
    // The render thread holds volume 0 while 1..39 arrive: one slot, so 38 of them are
    // replaced by a newer one before it is free again.
    let first = tokio::task::spawn_blocking(move || {
        let seq = started.recv_timeout(Duration::from_secs(60));
        (seq, started)
    });
    let (seq, started) = first.await.unwrap();
    assert_eq!(seq, Ok(0));
    for seq in 1..40 {
        a.write_all(&native_bytes(&volume("s", seq, 8)))
            .await
            .unwrap();
    }
    let t0 = Instant::now();
    while h.stream("s").is_none_or(|s| s.received < 40) {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "{:?}",
            h.stream("s")
        );
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    go.send(()).unwrap();
    let second = tokio::task::spawn_blocking(move || started.recv_timeout(Duration::from_secs(60)));
    assert_eq!(second.await.unwrap(), Ok(39));
    go.send(()).unwrap();
    let s = settled(&h, "s", 40).await;
    assert_eq!((s.rendered, s.skipped_stale), (2, 38), "{s:?}");
    assert_eq!(h.latest_frame("s").unwrap().meta.sequence, 39);
    drop(go);
    stop(&h, task).await;
}

#[tokio::test]
async fn message_timeout_stops_tricklers_but_not_busy_senders() {
    // Long against the busy sender's 20 ms between writes, so a loaded machine's late wake-ups
    // cannot make its messages look stuck.
    let mut cfg = small_config();
    cfg.message_timeout_s = 1.0;
    let (h, addr, task) = start(cfg, [0.0; 3]).await;
    // A busy sender whose buffer is never empty between reads (each write ends mid-frame): it
    // stays connected.
    let mut busy = TcpStream::connect(addr).await.unwrap();
    let frames: Vec<BytesMut> = (0..30)
        .map(|s| native_bytes(&volume("busy", s, 8)))
        .collect();
    let mut stream = Vec::new();
    for f in &frames {
        stream.extend_from_slice(f);
    }
    let chunk = frames[0].len() * 2 / 3;
    for part in stream.chunks(chunk) {
        busy.write_all(part).await.unwrap();
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let s = settled(&h, "busy", 30).await;
    assert_eq!(s.received, 30);
    // A trickler that starts a frame and never finishes it is closed after the timeout.
    let mut slow = TcpStream::connect(addr).await.unwrap();
    let f = native_bytes(&volume("slow", 0, 8));
    let t0 = Instant::now();
    slow.write_all(&f[..100]).await.unwrap();
    let mut one = [0u8; 1];
    // Keep trickling single bytes, each well within the read timeout.
    let mut i = 100;
    let closed = loop {
        if slow.write_all(&f[i..i + 1]).await.is_err() {
            break true;
        }
        i += 1;
        match tokio::time::timeout(
            Duration::from_millis(50),
            tokio::io::AsyncReadExt::read(&mut slow, &mut one),
        )
        .await
        {
            Ok(Ok(0)) | Ok(Err(_)) => break true,
            _ => {}
        }
        // Never the whole frame: it must stay incomplete.
        if t0.elapsed() > Duration::from_secs(30) || i + 1 >= f.len() {
            break false;
        }
    };
    assert!(closed, "trickler not closed");
    // Closed by the message timeout, not before it.
    assert!(t0.elapsed() >= Duration::from_secs(1), "{:?}", t0.elapsed());
    let t0 = Instant::now();
    while h.status().connections_closed.message_timeout == 0 {
        assert!(t0.elapsed() < Duration::from_secs(5));
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    // A sender that says nothing more and closes its end is a peer close.
    let quiet = TcpStream::connect(addr).await.unwrap();
    let mut last = TcpStream::connect(addr).await.unwrap();
    last.write_all(&native_bytes(&volume("last", 0, 8)))
        .await
        .unwrap();
    drop(last);
    let t0 = Instant::now();
    while h.status().connections_closed.peer_closed == 0 {
        assert!(t0.elapsed() < Duration::from_secs(5));
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    stop(&h, task).await;
    // `busy` and `quiet` were still open: closed by the shutdown.
    let closes = h.status().connections_closed;
    assert_eq!(
        (
            closes.message_timeout,
            closes.peer_closed,
            closes.shutdown,
            closes.read_timeout
        ),
        (1, 1, 2, 0),
        "{closes:?}"
    );
    assert_eq!(closes.total(), 4, "{closes:?}");
    drop((busy, quiet));
}

/// The real render loop with the audit on: volumes arrive at a live rate, frames are published,
/// and in the time between them the audit renders references in bands and records what it
/// measured, within its duty cycle.
#[tokio::test]
async fn the_render_loop_audits_live_frames_within_the_duty_cycle() {
    let mut cfg = small_config();
    cfg.audit.duty_cycle = 0.5;
    // 4 ms a frame plus a cost per slice: a reference (d = 0.125) takes many live frames.
    let (h, _addr, task) = start(cfg, [0.004, 0.0, 2e-4]).await;
    let t0 = Instant::now();
    let mut seq = 0;
    let stats = loop {
        h.offer_volume(volume("s", seq, 16), "test");
        seq += 1;
        tokio::time::sleep(Duration::from_millis(40)).await;
        if let Some(s) = h.stream("s")
            && s.audit.audited >= 2
        {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "no two audits in 60 s: {:?}",
            h.stream("s").map(|s| s.audit)
        );
    };
    let a = &stats.audit;
    let last = a.last.as_ref().expect("the last audit");
    assert!(last.measured_error_mad_covered.is_finite());
    assert!(last.pieces >= 1 && last.cost_s > 0.0, "{last:?}");
    assert_eq!(a.recent.len() as u64, a.audited);
    assert!(stats.rendered >= 2);
    let totals = h.status().audit;
    assert!(totals.enabled);
    assert!(
        totals.audit_s <= 0.5 * totals.render_s + 0.1,
        "audits {:.3} s against {:.3} s of frames",
        totals.audit_s,
        totals.render_s
    );
    h.shutdown();
    let _ = task.await;
}
