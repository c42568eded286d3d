//! End to end over loopback: simulator → server → frames, with the renderer's CPU path.
//!
//! - native and OpenIGTLink streams: every volume accounted for
//!   (received = rendered + skipped stale + rejected), and the last frame equals a direct render
//!   of the same volume with the settings the controller chose;
//! - a stream with faults (bad CRC, garbage, truncation) does not disturb a clean one;
//! - `connect` mode against the simulator's PLUS-style OpenIGTLink server.
//!
//! Sizes are small (32³–40³ volumes, 64² viewports) and every wait is bounded.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use bytes::BytesMut;
use protocol::native::{self, NativeMessage};
use protocol::{Volume, WireFormat};
use renderer::{BackendKind, Renderer};
use server::config::BackendChoice;
use server::connect::{ConnectOptions, RequestMode};
use server::stats::StreamStats;
use server::{Server, ServerConfig, ServerHandle};
use simulator::phantom::{PhantomKind, PhantomSpec};
use simulator::stream::{Fault, FaultPlan, StreamConfig, run_client, run_igtl_server};
use tests::TestServer;
use tokio::io::AsyncWriteExt;
use tokio::net::{TcpListener, TcpStream};

/// Longest any wait in these tests may take.
const WAIT: Duration = Duration::from_secs(60);

fn config() -> ServerConfig {
    let mut c = ServerConfig {
        backend: BackendChoice::Renderer(BackendKind::Cpu),
        read_timeout_s: 10.0,
        ..ServerConfig::default()
    };
    c.default_scene.viewport = [64, 64];
    c
}

async fn start() -> TestServer {
    TestServer::start(config(), None)
        .await
        .expect("server starts")
}

fn spec(stream: &str, n: u32) -> PhantomSpec {
    let mut s = PhantomSpec::new(PhantomKind::Heart, [n; 3]);
    s.stream = stream.to_owned();
    s
}

fn stream_config(addr: &str, format: WireFormat, stream: &str, count: u64) -> StreamConfig {
    let mut c = StreamConfig::new(addr, format, 25.0);
    c.spec = spec(stream, 32);
    c.device = stream.to_owned();
    c.count = Some(count);
    c.reconnect = false;
    c
}

/// Waits until the stream has taken `received` volumes and has nothing pending or in flight;
/// every volume is accounted for then.
async fn settled(h: &ServerHandle, stream: &str, received: u64) -> StreamStats {
    tests::settled(h, stream, received, WAIT).await
}

/// Sends one known volume and checks the frame the server publishes for it against a direct
/// render of the same volume with the same settings.
async fn check_frame_matches_direct_render(h: &ServerHandle, addr: &str, stream: &str) {
    let mut v: Volume = simulator::phantom::generate(&spec(stream, 32), 0.2, 99);
    v.sequence = 1_000_000;
    let mut buf = BytesMut::new();
    native::encode(&NativeMessage::Volume(v.clone()), &mut buf).unwrap();
    let mut s = TcpStream::connect(addr).await.unwrap();
    s.write_all(&buf).await.unwrap();
    let t0 = Instant::now();
    let frame = loop {
        if let Some(f) = h.latest_frame(stream)
            && f.meta.sequence == 1_000_000
        {
            break f;
        }
        assert!(t0.elapsed() < WAIT, "known volume never rendered");
        tokio::time::sleep(Duration::from_millis(20)).await;
    };
    let rendered = h.latest_rendered(stream).unwrap();
    let (w, hgt, served) = (rendered.width, rendered.height, &rendered.rgba);
    assert_eq!((w, hgt), (64, 64));
    let scene = h
        .scene(stream)
        .unwrap()
        .resolve(&frame.meta.settings)
        .unwrap();
    let direct = tokio::task::spawn_blocking(move || {
        let mut r = Renderer::new(BackendKind::Cpu).unwrap();
        r.render(&v, &scene).unwrap()
    })
    .await
    .unwrap();
    let diff = renderer::metrics::compare(w, hgt, served, &direct.rgba).unwrap();
    let max_abs = served
        .iter()
        .zip(&direct.rgba)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    // Same code path, same inputs, CPU backend: identical up to float reassociation.
    assert!(max_abs < 1e-4, "max abs difference {max_abs} ({diff:?})");
    // And the picture is not empty: the heart covers part of the frame.
    let covered = served.chunks_exact(4).filter(|p| p[3] > 0.05).count();
    assert!(covered > 64 * 64 / 20, "only {covered} covered pixels");
    // Snapshots of that frame decode.
    let png = h.snapshot_png(stream).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let exr = h.snapshot_exr(stream).unwrap();
    assert_eq!(&exr[..4], &[0x76, 0x2f, 0x31, 0x01]);
}

async fn stream_end_to_end(format: WireFormat, stream: &str) {
    let srv = start().await;
    let (h, addr) = (srv.handle.clone(), srv.addr.to_string());
    let count = 40;
    let report = run_client(
        stream_config(&addr, format, stream, count),
        std::future::pending(),
    )
    .await
    .unwrap();
    assert_eq!(report.frames, count);
    let s = settled(&h, stream, count).await;
    assert_eq!(s.received, count);
    assert_eq!(s.rejected, 0, "{s:?}");
    assert!(s.rendered >= 1);
    assert!(s.render.current.is_some() && s.render.estimated_error_mad_covered.is_some());
    assert!(!h.decisions(stream).unwrap().is_empty());
    assert_eq!(
        s.format,
        match format {
            WireFormat::Native => "native",
            WireFormat::OpenIgtLink => "igtl",
        }
    );
    check_frame_matches_direct_render(&h, &addr, stream).await;
    let s = settled(&h, stream, count + 1).await;
    assert_eq!(s.received, count + 1);
    assert!(srv.stop().await, "server did not stop cleanly");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn native_stream_end_to_end() {
    stream_end_to_end(WireFormat::Native, "nat").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn openigtlink_stream_end_to_end() {
    stream_end_to_end(WireFormat::OpenIgtLink, "igt").await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_faulty_stream_does_not_disturb_a_clean_one() {
    let srv = start().await;
    let (h, addr) = (srv.handle.clone(), srv.addr.to_string());
    let count = 30;
    let clean = stream_config(&addr, WireFormat::Native, "clean", count);
    let mut faulty = stream_config(&addr, WireFormat::Native, "faulty", count);
    // Recoverable faults only, at fixed frames (frame 0 stays good so the stream has a name).
    faulty.faults = FaultPlan {
        at: BTreeMap::from([
            (3, Fault::WrongCrc),
            (7, Fault::Garbage),
            (11, Fault::WrongCrc),
            (15, Fault::Garbage),
            (20, Fault::WrongCrc),
        ]),
        ..FaultPlan::default()
    };
    let (a, b) = tokio::join!(
        run_client(clean, std::future::pending()),
        run_client(faulty, std::future::pending()),
    );
    let (a, b) = (a.unwrap(), b.unwrap());
    assert_eq!(a.frames, count);
    assert_eq!(b.frames, count);
    let c = settled(&h, "clean", count).await;
    assert_eq!(c.received, count);
    assert_eq!(c.rejected, 0, "{c:?}");
    let f = settled(&h, "faulty", count - 5).await;
    assert!(f.rejected >= 5, "{f:?}");
    assert!(
        f.rejected_by_reason.get("checksum").copied().unwrap_or(0) >= 3,
        "{f:?}"
    );
    // Every good frame of the faulty stream got through.
    assert!(f.received - f.rejected >= count - 5, "{f:?}");
    assert!(srv.stop().await, "server did not stop cleanly");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connect_mode_against_the_simulators_igtl_server() {
    // The simulator plays PLUS: an OpenIGTLink server answering STT_IMAGE / GET_IMAGE.
    let plus = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let plus_addr = plus.local_addr().unwrap().to_string();
    let mut sim = StreamConfig::new(&plus_addr, WireFormat::OpenIgtLink, 25.0);
    sim.spec = spec("plus", 32);
    sim.device = "plus".into();
    let sim_stop = tokio_util::sync::CancellationToken::new();
    let s2 = sim_stop.clone();
    let sim_task = tokio::spawn(async move {
        run_igtl_server(plus, sim, async move { s2.cancelled().await }).await
    });

    let server = tokio::task::spawn_blocking(|| Server::start(config()))
        .await
        .unwrap()
        .unwrap();
    let h = server.handle();
    let run = tokio::spawn(async move {
        server
            .run_without_listener(std::future::pending::<()>())
            .await
            .unwrap()
    });
    for (mode, stream_min) in [
        (RequestMode::Stream, 8u64),
        (RequestMode::Poll { interval_s: 0.05 }, 4u64),
    ] {
        let cancel = tokio_util::sync::CancellationToken::new();
        let opts = ConnectOptions {
            addr: plus_addr.clone(),
            device: "plus".into(),
            mode,
            ..ConnectOptions::default()
        };
        let before = h.stream("plus").map_or(0, |s| s.received);
        let client = tokio::spawn(server::connect::run_client(h.clone(), opts, cancel.clone()));
        let s = settled(&h, "plus", before + stream_min).await;
        assert_eq!(s.rejected, 0, "{s:?}");
        assert_eq!(s.format, "igtl");
        cancel.cancel();
        let images = tokio::time::timeout(WAIT, client).await.unwrap().unwrap();
        assert!(images >= stream_min, "{mode:?}: {images} images");
    }
    let s = settled(&h, "plus", 12).await;
    assert!(s.rendered >= 2);
    h.shutdown();
    tokio::time::timeout(WAIT, run).await.unwrap().unwrap();
    sim_stop.cancel();
    let report = tokio::time::timeout(WAIT, sim_task)
        .await
        .unwrap()
        .unwrap()
        .unwrap();
    assert!(report.start_requests >= 1, "{report:?}");
    assert!(report.get_requests >= 1, "{report:?}");
}
