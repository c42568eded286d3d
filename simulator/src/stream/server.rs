//! Server mode: an OpenIGTLink server in the manner of the PLUS toolkit's PlusServer. Every
//! client gets IMAGE messages at the configured schedule from its connection on, as PlusServer
//! pushes its default messages (`StreamConfig::push`; a client that sends nothing — 3D
//! Slicer's OpenIGTLinkIF, a plain pyigtl client — still receives images). A client sends
//! GET_IMAGE for one image, STT_IMAGE to (re)start a stream (answered by RTS_IMAGE with status
//! 0, then IMAGE messages at the schedule), STP_IMAGE to stop it (answered by RTS_IMAGE).
//! Other messages are read and ignored. Faults apply to the IMAGE messages as in client mode.

use super::client::encode_volume;
use super::fault;
use super::schedule::{Pacer, Schedule, Tick};
use super::source::{Producer, wall_clock_us};
use super::{StreamConfig, StreamError};
use futures::StreamExt;
use protocol::igtl::{HeaderVersion, IgtlCodec, Message};
use protocol::{Limits, WireFormat};
use std::future::Future;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;
use tokio::io::AsyncWriteExt;
use tokio::net::TcpListener;
use tokio::net::tcp::OwnedWriteHalf;
use tokio::sync::Semaphore;
use tokio::time::Instant;
use tokio_util::codec::FramedRead;
use tokio_util::sync::CancellationToken;

/// Largest message body accepted from a client: requests are empty or tiny, so 1 MiB is
/// generous and keeps a hostile client from making us buffer a gigabyte.
pub const MAX_REQUEST_BODY: u64 = 1 << 20;

/// What the server did.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ServeReport {
    pub connections: u64,
    /// Connections closed at once because the cap was reached.
    pub refused: u64,
    pub get_requests: u64,
    pub start_requests: u64,
    pub stop_requests: u64,
    /// Connections that got images pushed without asking.
    pub pushed: u64,
    pub images_sent: u64,
    /// Set when images come from a cine loop.
    pub cine: bool,
}

#[derive(Debug, Default)]
struct Counters {
    get: AtomicU64,
    start: AtomicU64,
    stop: AtomicU64,
    pushed: AtomicU64,
    images: AtomicU64,
}

/// Serves OpenIGTLink on `listener` until `shutdown` completes; then closes every connection.
pub async fn run_igtl_server(
    listener: TcpListener,
    config: StreamConfig,
    shutdown: impl Future<Output = ()>,
) -> Result<ServeReport, StreamError> {
    let config = StreamConfig {
        format: WireFormat::OpenIgtLink,
        ..config
    };
    config.validate()?;
    let cfg = config.clone();
    let producer = tokio::task::spawn_blocking(move || Producer::for_config(&cfg))
        .await
        .map_err(|_| StreamError::Producer)?;
    let mut report = ServeReport {
        cine: producer.cine().is_some(),
        ..ServeReport::default()
    };
    let producer = Arc::new(producer);
    let config = Arc::new(config);
    let counters = Arc::new(Counters::default());
    let cancel = CancellationToken::new();
    let slots = Arc::new(Semaphore::new(config.max_connections));
    let mut tasks = tokio::task::JoinSet::new();
    tokio::pin!(shutdown);
    loop {
        let accepted = tokio::select! {
            biased;
            _ = &mut shutdown => break,
            a = listener.accept() => a,
        };
        let (socket, peer) = match accepted {
            Ok(a) => a,
            Err(e) => {
                tracing::warn!("accept: {e}");
                continue;
            }
        };
        let Ok(permit) = slots.clone().try_acquire_owned() else {
            report.refused += 1;
            tracing::warn!(%peer, "connection refused: {} connections open", config.max_connections);
            drop(socket);
            continue;
        };
        report.connections += 1;
        let _ = socket.set_nodelay(true);
        let (p, c, k, t) = (
            producer.clone(),
            config.clone(),
            counters.clone(),
            cancel.child_token(),
        );
        tasks.spawn(async move {
            if let Err(e) = serve_connection(socket, p, c, k, t).await {
                tracing::info!(%peer, "connection ended: {e}");
            }
            drop(permit);
        });
        // Reap finished connections so the set does not grow.
        while tasks.try_join_next().is_some() {}
    }
    cancel.cancel();
    while tasks.join_next().await.is_some() {}
    report.get_requests = counters.get.load(Ordering::Relaxed);
    report.start_requests = counters.start.load(Ordering::Relaxed);
    report.stop_requests = counters.stop.load(Ordering::Relaxed);
    report.pushed = counters.pushed.load(Ordering::Relaxed);
    report.images_sent = counters.images.load(Ordering::Relaxed);
    Ok(report)
}

/// A running STT_IMAGE stream on one connection.
#[derive(Debug)]
struct Session {
    pacer: Pacer,
    start: Instant,
    next: Tick,
    sent: u64,
}

async fn write(w: &mut OwnedWriteHalf, bytes: &[u8], timeout: Duration) -> Result<(), StreamError> {
    match tokio::time::timeout(timeout, w.write_all(bytes)).await {
        Err(_) => Err(StreamError::WriteTimeout(timeout)),
        Ok(r) => Ok(r?),
    }
}

async fn reply(
    w: &mut OwnedWriteHalf,
    cfg: &StreamConfig,
    msg: Message,
) -> Result<(), StreamError> {
    let mut b = bytes::BytesMut::new();
    protocol::igtl::encode(
        &msg,
        &cfg.device,
        wall_clock_us(),
        HeaderVersion::V1,
        &mut b,
    )?;
    write(w, &b, cfg.write_timeout).await
}

/// Which image to send.
#[derive(Debug, Clone, Copy)]
enum Pick {
    /// Frame of a stream session (the phantom at its time, or replayed frame `tick.frame`).
    Tick(Tick),
    /// What GET_IMAGE asks for: the image of stream time `t` (a replay without frame times:
    /// its frame `n`, the number of images this connection asked for before).
    Now(u64),
}

/// Generates (off the runtime) and sends an image whose timestamp is `base_us + t`. Returns
/// false when a fault closed the connection.
#[allow(clippy::too_many_arguments)]
async fn send_image(
    w: &mut OwnedWriteHalf,
    producer: &Arc<Producer>,
    cfg: &StreamConfig,
    pick: Pick,
    t: Duration,
    sequence: u64,
    base_us: u64,
) -> Result<bool, StreamError> {
    let p = producer.clone();
    let mut v = tokio::task::spawn_blocking(move || match pick {
        Pick::Tick(tick) => p.volume_for(&tick),
        Pick::Now(n) => p.volume_at_or(t, n),
    })
    .await
    .map_err(|_| StreamError::Producer)?;
    v.sequence = sequence;
    v.timestamp_us = base_us + t.as_micros() as u64;
    v.stream.clone_from(&cfg.device);
    let bytes = encode_volume(WireFormat::OpenIgtLink, &cfg.device, &v)?;
    let f = cfg.faults.fault_for(cfg.seed, sequence);
    let wire = fault::apply(f, WireFormat::OpenIgtLink, bytes, cfg.seed, sequence);
    write(w, &wire.bytes, cfg.write_timeout).await?;
    if wire.disconnect {
        let _ = w.shutdown().await;
        return Ok(false);
    }
    Ok(true)
}

async fn serve_connection(
    socket: tokio::net::TcpStream,
    producer: Arc<Producer>,
    cfg: Arc<StreamConfig>,
    counters: Arc<Counters>,
    cancel: CancellationToken,
) -> Result<(), StreamError> {
    let (rd, mut wr) = socket.into_split();
    let limits = Limits {
        max_body_bytes: MAX_REQUEST_BODY,
        ..Limits::default()
    };
    let mut requests = FramedRead::new(rd, IgtlCodec::new(limits));
    let origin = Instant::now();
    let base_us = cfg.timestamp_base_us.unwrap_or_else(wall_clock_us);
    let mut sequence = cfg.first_sequence;
    let mut gets = 0u64;
    let start_session = |schedule: &Schedule| {
        let mut pacer = Pacer::new(schedule.clone(), cfg.jitter, cfg.seed);
        pacer.next().map(|next| Session {
            pacer,
            start: Instant::now(),
            next,
            sent: 0,
        })
    };
    let mut session: Option<Session> = None;
    if cfg.push {
        counters.pushed.fetch_add(1, Ordering::Relaxed);
        session = start_session(&cfg.schedule);
    }
    loop {
        let deadline = session.as_ref().map(|s| s.start + s.next.send);
        let due = async {
            match deadline {
                Some(d) => tokio::time::sleep_until(d).await,
                None => std::future::pending().await,
            }
        };
        tokio::select! {
            biased;
            _ = cancel.cancelled() => return Ok(()),
            _ = due => {
                let Some(s) = session.as_mut() else { continue };
                let t = (s.start - origin) + s.next.nominal;
                let open = send_image(&mut wr, &producer, &cfg, Pick::Tick(s.next), t, sequence, base_us).await?;
                counters.images.fetch_add(1, Ordering::Relaxed);
                sequence += 1;
                s.sent += 1;
                if !open {
                    return Ok(());
                }
                let next = s.pacer.next();
                match next {
                    Some(n)
                        if cfg.count.is_none_or(|c| s.sent < c)
                            && cfg.duration.is_none_or(|d| n.nominal < d) =>
                    {
                        s.next = n;
                    }
                    _ => session = None,
                }
            }
            msg = requests.next() => match msg {
                None => return Ok(()),
                Some(Ok((_, Message::GetImage))) => {
                    counters.get.fetch_add(1, Ordering::Relaxed);
                    let open = send_image(&mut wr, &producer, &cfg, Pick::Now(gets), origin.elapsed(), sequence, base_us).await?;
                    gets += 1;
                    counters.images.fetch_add(1, Ordering::Relaxed);
                    sequence += 1;
                    if !open {
                        return Ok(());
                    }
                }
                Some(Ok((_, Message::StartImage))) => {
                    counters.start.fetch_add(1, Ordering::Relaxed);
                    reply(&mut wr, &cfg, Message::RtsImage { status: 0 }).await?;
                    session = start_session(&cfg.schedule);
                }
                Some(Ok((_, Message::StopImage))) => {
                    counters.stop.fetch_add(1, Ordering::Relaxed);
                    session = None;
                    reply(&mut wr, &cfg, Message::RtsImage { status: 0 }).await?;
                }
                Some(Ok(_)) => {}
                Some(Err(e)) if e.is_recoverable() => {
                    tracing::debug!("skipped a bad request: {e}");
                }
                Some(Err(e)) => {
                    tracing::warn!("closing a connection: {e}");
                    return Ok(());
                }
            }
        }
    }
}
