//! Client mode: connect to a receiver and send paced volumes (native frames or OpenIGTLink
//! IMAGE messages), with faults injected as planned, reconnecting after disconnects.
//!
//! A receiver may close an idle connection (the server does, after its read timeout). A write
//! into such a socket still succeeds locally and the volume is lost, so before each write the
//! client looks at the socket's read side without waiting: end of stream (or an error) means
//! the receiver has gone, and the client reconnects first. Bytes the receiver sends are read
//! there too (the server sends none on ingest connections; an OpenIGTLink receiver may send
//! STATUS and the like): they are decoded and logged, not taken for a close. At the end of a
//! stream the client shuts its write side and waits, at most `write_timeout`, for the receiver
//! to close in turn, which confirms that the receiver read everything; when it does not, the
//! connection's last frame is not counted as sent.

use super::fault::{self, Fault, Wire};
use super::source::{Producer, VolumeSource, wall_clock_us};
use super::{CineInfo, LATE_THRESHOLD, MAX_RECORDED_SENDS, StreamConfig, StreamError};
use bytes::BytesMut;
use protocol::igtl::{self, HeaderVersion, IgtlCodec, Message};
use protocol::native::{self, Hello, NativeMessage};
use protocol::{Volume, WireFormat};
use std::collections::BTreeMap;
use std::future::Future;
use std::pin::Pin;
use std::task::Poll;
use std::time::Duration;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::TcpStream;
use tokio::sync::mpsc;
use tokio::time::Instant;

/// Why a stream ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum StopReason {
    /// The schedule, count or duration ran out.
    #[default]
    Finished,
    /// The shutdown future completed.
    Shutdown,
    /// Disconnected and not allowed (or no longer able) to reconnect.
    Disconnected,
}

/// One frame as it went out.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SendRecord {
    pub sequence: u64,
    /// Scheduled send time from the start.
    pub scheduled: Duration,
    /// Actual send time from the start (tokio's clock).
    pub sent: Duration,
    pub fault: Option<Fault>,
}

/// What a stream did.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct StreamReport {
    /// Frames written (faulted ones included), less the last frame of each connection whose
    /// receiver did not confirm the end of stream (see `unconfirmed`).
    pub frames: u64,
    pub bytes: u64,
    pub connections: u32,
    pub disconnects: u32,
    /// Connections found closed by the receiver before a write (counted in `disconnects`
    /// too); the client reconnected before writing.
    pub peer_closes: u32,
    /// Frames not counted in `frames` because the receiver neither closed after our end of
    /// stream within `write_timeout` nor read it cleanly (a reset): they may have been lost.
    pub unconfirmed: u64,
    /// Bytes the receiver sent us (decoded and logged for OpenIGTLink, else dropped).
    pub received_bytes: u64,
    pub faults: BTreeMap<Fault, u64>,
    /// Frames sent more than [`LATE_THRESHOLD`] after their schedule.
    pub late_frames: u64,
    pub max_lateness: Duration,
    /// Set when volumes were replayed from a cine loop (and why).
    pub cine: Option<CineInfo>,
    /// From the first send to the end.
    pub elapsed: Duration,
    /// The first [`MAX_RECORDED_SENDS`] frames.
    pub sends: Vec<SendRecord>,
    pub stopped: StopReason,
}

impl StreamReport {
    /// Counts a frame written `sent_at` after the stream's start: its bytes, its fault, how
    /// late it went, its record (the first [`MAX_RECORDED_SENDS`]).
    fn count_sent(&mut self, out: &Outbound, sent_at: Duration) {
        self.frames += 1;
        self.bytes += out.wire.bytes.len() as u64;
        if let Some(f) = out.fault {
            *self.faults.entry(f).or_default() += 1;
        }
        let late = sent_at.saturating_sub(out.scheduled);
        self.max_lateness = self.max_lateness.max(late);
        if late > LATE_THRESHOLD {
            self.late_frames += 1;
        }
        if self.sends.len() < MAX_RECORDED_SENDS {
            self.sends.push(SendRecord {
                sequence: out.sequence,
                scheduled: out.scheduled,
                sent: sent_at,
                fault: out.fault,
            });
        }
        self.elapsed = sent_at;
    }

    /// Mean rate over the recorded sends (frames − 1 intervals between first and last).
    pub fn mean_rate_hz(&self) -> f64 {
        match (self.sends.first(), self.sends.last()) {
            (Some(a), Some(b)) if self.sends.len() > 1 && b.sent > a.sent => {
                (self.sends.len() - 1) as f64 / (b.sent - a.sent).as_secs_f64()
            }
            _ => 0.0,
        }
    }
}

/// A frame ready to go.
#[derive(Debug)]
struct Outbound {
    wire: Wire,
    scheduled: Duration,
    sequence: u64,
    fault: Option<Fault>,
}

#[derive(Debug)]
enum FromProducer {
    Ready(Option<CineInfo>),
    Frame(Outbound),
}

/// Encodes one volume in `format` (OpenIGTLink: IMAGE, header version 1).
pub fn encode_volume(
    format: WireFormat,
    device: &str,
    volume: &Volume,
) -> Result<Vec<u8>, protocol::EncodeError> {
    let mut buf = BytesMut::with_capacity(volume.byte_len() + 512);
    match format {
        WireFormat::Native => {
            // The native encoder takes the message by reference; the clone is of the header
            // fields and the voxel vector, the price of the shared message type.
            native::encode(&NativeMessage::Volume(volume.clone()), &mut buf)?;
        }
        WireFormat::OpenIgtLink => igtl::encode(
            &Message::Image(volume.clone()),
            device,
            volume.timestamp_us,
            HeaderVersion::V1,
            &mut buf,
        )?,
    }
    Ok(buf.to_vec())
}

fn spawn_producer(config: &StreamConfig) -> mpsc::Receiver<Result<FromProducer, StreamError>> {
    let (tx, rx) = mpsc::channel(config.prefetch);
    let cfg = config.clone();
    std::thread::Builder::new()
        .name("simulator-producer".into())
        .spawn(move || {
            let producer = Producer::for_config(&cfg);
            if tx
                .blocking_send(Ok(FromProducer::Ready(producer.cine().cloned())))
                .is_err()
            {
                return;
            }
            let base = cfg.timestamp_base_us.unwrap_or_else(wall_clock_us);
            let source = VolumeSource::new(
                producer,
                cfg.schedule.clone(),
                cfg.jitter,
                cfg.seed,
                cfg.count,
                cfg.duration,
                base,
                cfg.first_sequence,
                cfg.device.clone(),
            );
            for s in source {
                let seq = s.volume.sequence;
                let item = encode_volume(cfg.format, &cfg.device, &s.volume).map(|bytes| {
                    let f = cfg.faults.fault_for(cfg.seed, seq);
                    FromProducer::Frame(Outbound {
                        wire: fault::apply(f, cfg.format, bytes, cfg.seed, seq),
                        scheduled: s.tick.send,
                        sequence: seq,
                        fault: f,
                    })
                });
                let failed = item.is_err();
                if tx.blocking_send(item.map_err(StreamError::from)).is_err() || failed {
                    return;
                }
            }
        })
        .map_err(|e| tracing::error!("cannot start the producer thread: {e}"))
        .ok();
    rx
}

/// Chunk read per look at the receiving side.
const INBOX_CHUNK: usize = 4096;
/// Most chunks read per look before writing anyway (bounds the time a chatty receiver can
/// hold a send).
const INBOX_MAX_READS: usize = 16;

/// What the receiver sent us: counted, and for OpenIGTLink decoded and logged.
#[derive(Debug)]
struct Inbox {
    igtl: Option<(IgtlCodec, BytesMut)>,
    bytes: u64,
}

impl Inbox {
    fn new(format: WireFormat) -> Self {
        Inbox {
            igtl: (format == WireFormat::OpenIgtLink)
                .then(|| (IgtlCodec::default(), BytesMut::new())),
            bytes: 0,
        }
    }

    /// A new connection starts a new message stream.
    fn reset(&mut self) {
        if let Some((codec, buf)) = self.igtl.as_mut() {
            *codec = IgtlCodec::default();
            buf.clear();
        }
    }

    fn take(&mut self, bytes: &[u8]) {
        use tokio_util::codec::Decoder;
        self.bytes += bytes.len() as u64;
        let Some((codec, buf)) = self.igtl.as_mut() else {
            tracing::debug!("receiver sent {} bytes (ignored)", bytes.len());
            return;
        };
        buf.extend_from_slice(bytes);
        loop {
            match codec.decode(buf) {
                Ok(None) => break,
                Ok(Some((header, Message::Status(st)))) => tracing::info!(
                    device = %header.device,
                    code = st.code,
                    message = %st.message,
                    "receiver sent STATUS"
                ),
                Ok(Some((header, _))) => tracing::info!(
                    device = %header.device,
                    type_name = %header.type_name,
                    "receiver sent a message (ignored)"
                ),
                Err(e) => {
                    tracing::warn!("cannot decode what the receiver sent: {e}");
                    if !e.is_recoverable() {
                        buf.clear();
                        *codec = IgtlCodec::default();
                        break;
                    }
                }
            }
        }
    }
}

/// One read that does not wait: `None` when nothing is ready.
async fn read_now<R: AsyncRead + Unpin>(
    r: &mut R,
    chunk: &mut [u8],
) -> Option<std::io::Result<usize>> {
    std::future::poll_fn(|cx| {
        let mut rb = ReadBuf::new(chunk);
        match Pin::new(&mut *r).poll_read(cx, &mut rb) {
            Poll::Pending => Poll::Ready(None),
            Poll::Ready(Ok(())) => Poll::Ready(Some(Ok(rb.filled().len()))),
            Poll::Ready(Err(e)) => Poll::Ready(Some(Err(e))),
        }
    })
    .await
}

/// Whether the receiver has closed the connection (end of stream or an error is readable).
/// Reads, without waiting, what the receiver sent into `inbox`.
async fn peer_closed<R: AsyncRead + Unpin>(r: &mut R, inbox: &mut Inbox) -> bool {
    let mut chunk = [0u8; INBOX_CHUNK];
    for _ in 0..INBOX_MAX_READS {
        match read_now(r, &mut chunk).await {
            None => return false,
            Some(Ok(0)) => return true,
            Some(Ok(n)) => inbox.take(&chunk[..n]),
            Some(Err(e)) => {
                tracing::debug!("receiving side of the connection: {e}");
                return true;
            }
        }
    }
    false
}

/// Ends a connection: flush, shut the write side, then wait at most `wait` for the receiver
/// to close in turn. `true` when it did (it read everything we sent).
async fn close_confirmed<W: AsyncRead + AsyncWrite + Unpin>(
    w: &mut W,
    inbox: &mut Inbox,
    wait: Duration,
) -> bool {
    if w.flush().await.is_err() || w.shutdown().await.is_err() {
        return false;
    }
    let drain = async {
        let mut chunk = [0u8; INBOX_CHUNK];
        loop {
            match w.read(&mut chunk).await {
                Ok(0) => return true,
                Ok(n) => inbox.take(&chunk[..n]),
                // A reset: the receiver closed without reading everything.
                Err(_) => return false,
            }
        }
    };
    tokio::time::timeout(wait, drain).await.unwrap_or(false)
}

fn control_bytes(msg: &NativeMessage) -> Vec<u8> {
    let mut b = BytesMut::new();
    // Hello and Bye with short ASCII strings always encode.
    if native::encode(msg, &mut b).is_err() {
        return Vec::new();
    }
    b.to_vec()
}

fn hello() -> NativeMessage {
    NativeMessage::Hello(Hello {
        protocol_version: native::PROTOCOL_VERSION,
        client: format!("simulator {}", env!("CARGO_PKG_VERSION")),
        capabilities: vec!["volume".into()],
    })
}

/// Streams to `config.target` over TCP until the schedule ends or `shutdown` completes.
pub async fn run_client(
    config: StreamConfig,
    shutdown: impl Future<Output = ()>,
) -> Result<StreamReport, StreamError> {
    let target = config.target.clone();
    let timeout = config.connect_timeout;
    run_with(
        config,
        move || {
            let t = target.clone();
            async move {
                let s = tokio::time::timeout(timeout, TcpStream::connect(&t))
                    .await
                    .map_err(|_| {
                        std::io::Error::new(std::io::ErrorKind::TimedOut, "connect timed out")
                    })??;
                s.set_nodelay(true)?;
                Ok(s)
            }
        },
        shutdown,
    )
    .await
}

/// Streams over connections made by `connect` (TCP in [`run_client`]; an in-memory pipe in
/// tests). A new connection is made after each disconnect while reconnects are allowed, and
/// before a write when the receiver has closed the connection.
pub async fn run_with<C, F, W>(
    config: StreamConfig,
    mut connect: C,
    shutdown: impl Future<Output = ()>,
) -> Result<StreamReport, StreamError>
where
    C: FnMut() -> F,
    F: Future<Output = std::io::Result<W>>,
    W: AsyncRead + AsyncWrite + Unpin,
{
    config.validate()?;
    let native_hello = config.format == WireFormat::Native && config.hello;
    let mut report = StreamReport::default();
    tokio::pin!(shutdown);
    let mut rx = spawn_producer(&config);
    // Wait for the generator (and a cine loop) before connecting and starting the clock.
    let ready = tokio::select! {
        biased;
        _ = &mut shutdown => { report.stopped = StopReason::Shutdown; return Ok(report); }
        r = rx.recv() => r,
    };
    match ready {
        Some(Ok(FromProducer::Ready(info))) => report.cine = info,
        Some(Err(e)) => return Err(e),
        _ => return Err(StreamError::Producer),
    }
    let open = |connect: &mut C| connect();
    let mut conn = Some(
        open(&mut connect)
            .await
            .map_err(|source| StreamError::Connect {
                target: config.target.clone(),
                source,
            })?,
    );
    report.connections = 1;
    if native_hello && let Some(w) = conn.as_mut() {
        w.write_all(&control_bytes(&hello())).await?;
    }
    let mut inbox = Inbox::new(config.format);
    // Whether a frame was counted on the current connection (its delivery is confirmed at
    // the end of the stream).
    let mut counted_on_conn = false;
    let mut start: Option<Instant> = None;
    let mut failed_reconnects = 0u32;
    loop {
        let item = tokio::select! {
            biased;
            _ = &mut shutdown => { report.stopped = StopReason::Shutdown; break; }
            r = rx.recv() => r,
        };
        let out = match item {
            None => break,
            Some(Err(e)) => return Err(e),
            Some(Ok(FromProducer::Frame(o))) => o,
            Some(Ok(FromProducer::Ready(_))) => continue,
        };
        let t0 = *start.get_or_insert_with(|| Instant::now() - out.scheduled);
        tokio::select! {
            biased;
            _ = &mut shutdown => { report.stopped = StopReason::Shutdown; break; }
            _ = tokio::time::sleep_until(t0 + out.scheduled) => {}
        }
        if let Some(w) = conn.as_mut()
            && peer_closed(w, &mut inbox).await
        {
            tracing::info!("{} closed the connection: reconnecting", config.target);
            report.peer_closes += 1;
            report.disconnects += 1;
            conn = None;
        }
        if conn.is_none() {
            // Reconnect (after an injected or real disconnect).
            if !config.reconnect || report.connections + failed_reconnects > config.max_reconnects {
                report.stopped = StopReason::Disconnected;
                break;
            }
            tokio::time::sleep(config.reconnect_delay).await;
            match open(&mut connect).await {
                Ok(mut w) => {
                    report.connections += 1;
                    inbox.reset();
                    counted_on_conn = false;
                    if native_hello {
                        w.write_all(&control_bytes(&hello())).await?;
                    }
                    conn = Some(w);
                }
                Err(e) => {
                    tracing::warn!("reconnecting to {}: {e}", config.target);
                    failed_reconnects += 1;
                    continue;
                }
            }
        }
        let Some(w) = conn.as_mut() else { continue };
        let sent_at = Instant::now() - t0;
        let write = tokio::time::timeout(config.write_timeout, w.write_all(&out.wire.bytes)).await;
        match write {
            Err(_) => return Err(StreamError::WriteTimeout(config.write_timeout)),
            Ok(Err(e)) => {
                tracing::warn!("write to {} failed: {e}", config.target);
                report.disconnects += 1;
                conn = None;
                continue;
            }
            Ok(Ok(())) => {}
        }
        report.count_sent(&out, sent_at);
        counted_on_conn = true;
        if out.wire.disconnect {
            if let Some(mut w) = conn.take() {
                let _ = w.flush().await;
                let _ = w.shutdown().await;
            }
            report.disconnects += 1;
        }
    }
    if let Some(mut w) = conn.take() {
        if native_hello {
            let bye = NativeMessage::Bye {
                reason: match report.stopped {
                    StopReason::Shutdown => "shutdown".into(),
                    _ => "finished".into(),
                },
            };
            let _ = w.write_all(&control_bytes(&bye)).await;
        }
        if !close_confirmed(&mut w, &mut inbox, config.write_timeout).await && counted_on_conn {
            tracing::warn!(
                "{} did not confirm the end of the stream within {:?}: its last frame may be lost",
                config.target,
                config.write_timeout
            );
            report.frames -= 1;
            report.unconfirmed += 1;
        }
    }
    report.received_bytes = inbox.bytes;
    Ok(report)
}
