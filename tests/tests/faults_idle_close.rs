//! A sender that pauses longer than the server's read timeout has its connection closed by the
//! server (by design: an idle connection must not hold a slot). What happens to the next
//! volume depends on the sender noticing the close.
//!
//! - The harness's sender checks for the close before writing and reconnects: nothing is lost.
//! - `simulator::stream::run_client` does the same (it used to write into the closed socket: the
//!   write succeeded locally, the volume was lost and the report counted it as sent).

use std::time::Duration;

use protocol::{ScalarType, WireFormat};
use server::ServerConfig;
use simulator::stream::{CineMode, Schedule, Segment, StreamConfig, run_client};
use simulator::{PhantomKind, PhantomSpec};
use tests::stress::sender::{self, SenderSpec};
use tests::{TestServer, drain};
use tokio_util::sync::CancellationToken;

const READ_TIMEOUT_S: f64 = 0.4;

fn config() -> ServerConfig {
    let mut c = ServerConfig::default();
    c.default_scene.viewport = [16, 16];
    c.read_timeout_s = READ_TIMEOUT_S;
    c.message_timeout_s = READ_TIMEOUT_S;
    c
}

/// 5 volumes, a pause of twice the read timeout, 5 volumes.
fn schedule() -> Schedule {
    Schedule {
        segments: vec![
            Segment::Steady {
                rate_hz: 20.0,
                duration_s: Some(0.25),
            },
            Segment::Pause {
                duration_s: 2.0 * READ_TIMEOUT_S,
            },
            Segment::Steady {
                rate_hz: 20.0,
                duration_s: Some(0.25),
            },
        ],
        repeat: false,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn harness_sender_reconnects_after_an_idle_close_and_loses_nothing() {
    let srv = TestServer::synthetic(config(), [0.001, 0.0, 0.0])
        .await
        .unwrap();
    let producer = tokio::task::spawn_blocking(|| sender::producer([16; 3], ScalarType::U8))
        .await
        .unwrap();
    let mut spec = SenderSpec::steady("pausing", WireFormat::Native, 20.0, Duration::from_secs(3));
    spec.schedule = schedule();
    let log = sender::send(spec, producer, srv.addr, CancellationToken::new())
        .await
        .unwrap();
    let (streams, drained) = drain(
        &srv.handle,
        Duration::from_millis(100),
        Duration::from_secs(5),
    )
    .await;
    assert!(drained);
    let s = streams.iter().find(|s| s.stream == "pausing").unwrap();
    assert_eq!(log.clean, 10, "{log:?}");
    assert_eq!(
        log.peer_closes, 1,
        "the server closed the idle connection once: {log:?}"
    );
    assert_eq!(log.connections, 2);
    assert_eq!(s.received, 10, "{s:?}");
    assert_eq!(s.rejected, 0);
    assert!(srv.stop().await);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn simulator_client_loses_nothing_after_an_idle_close() {
    let srv = TestServer::synthetic(config(), [0.001, 0.0, 0.0])
        .await
        .unwrap();
    let mut sc = StreamConfig::new(srv.addr.to_string(), WireFormat::Native, 20.0);
    sc.schedule = schedule();
    sc.spec = PhantomSpec::new(PhantomKind::Heart, [16; 3]);
    sc.cine = CineMode::Always;
    sc.device = "pausing".into();
    let report = run_client(sc, std::future::pending::<()>()).await.unwrap();
    let (streams, _) = drain(
        &srv.handle,
        Duration::from_millis(100),
        Duration::from_secs(5),
    )
    .await;
    let received = streams
        .iter()
        .find(|s| s.stream == "pausing")
        .map_or(0, |s| s.received);
    assert!(srv.stop().await);
    assert_eq!(
        received, report.frames,
        "the client reports {} frames sent ({} connections), the server received {received}",
        report.frames, report.connections
    );
}
