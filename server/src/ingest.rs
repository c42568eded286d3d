//! Ingest: one task per connection. It tells the wire format from the first bytes (native and
//! OpenIGTLink share the port), decodes with the protocol crate's codecs, hands volumes to the
//! registry's latest-wins slots ([`offer`]), and counts every rejected message by reason.
//!
//! [`offer`] does a volume's O(volume) work (replacing non-finite voxels, the recorder's copy)
//! before the registry's lock is taken, so ingest never holds up the render thread's hand-off.
//!
//! Bounds: the connection cap is a semaphore in `server.rs`; here a connection that sends
//! nothing for `read_timeout_s` is closed, and so is one whose current message is not complete
//! `message_timeout_s` after its first byte (a trickling sender). The buffer never holds more than
//! one message, whose size the decoder checked against the limits before reserving it.
//!
//! A bad message is counted against the connection's stream (the last stream it named) and
//! skipped when the decoder can resynchronise; the connection is closed when it cannot.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bytes::BytesMut;
use protocol::igtl::{IgtlCodec, Message};
use protocol::native::{NativeCodec, NativeMessage};
use protocol::{DecodeError, Limits, Volume, WireFormat, sniff};
use thiserror::Error;
use tokio::io::{AsyncRead, AsyncReadExt};
use tokio_util::codec::Decoder;
use tokio_util::sync::CancellationToken;

use crate::config::{LimitsConfig, ServerConfig};
use crate::record::{RecordSettings, Recorder};
use crate::state::Shared;
use crate::stats::{CloseReason, StreamStats};
use crate::streams::Arrival;

/// Name given to volumes that arrive without a stream / device name.
pub const DEFAULT_STREAM: &str = "default";

/// Short, stable key of a decode error for the per-reason counters.
pub fn reason_key(e: &DecodeError) -> &'static str {
    match e {
        DecodeError::Invalid(_) => "invalid",
        DecodeError::Unsupported(_) => "unsupported",
        DecodeError::LimitExceeded { .. } => "limit_exceeded",
        DecodeError::Checksum { .. } => "checksum",
    }
}

/// The stream a volume belongs to: its own name, or [`DEFAULT_STREAM`].
fn stream_name(v: &Volume) -> String {
    if v.stream.is_empty() {
        DEFAULT_STREAM.to_owned()
    } else {
        v.stream.clone()
    }
}

/// Counts a message the decoder refused against the connection's stream; `Err` when the
/// decoder cannot find the next message (the connection must close).
fn skip_bad_message(
    e: &protocol::CodecError,
    stream: Option<&str>,
    shared: &Shared,
    peer: &str,
) -> Result<(), IngestError> {
    shared
        .registry
        .reject(stream, e.decode_error().map_or("io", reason_key));
    if !e.is_recoverable() {
        return Err(IngestError::Fatal(e.to_string()));
    }
    tracing::debug!(%peer, error = %e, "bad message skipped");
    Ok(())
}

/// Hands a decoded volume to its stream's latest-wins slot. `false` when it was refused
/// (counted: an invalid volume against its stream, a stream over `max_streams` server-wide).
pub fn offer(shared: &Shared, mut volume: Volume, format: &str, peer: &str) -> bool {
    if volume.stream.is_empty() {
        volume.stream = stream_name(&volume);
    }
    if !shared.registry.admit(&volume.stream, format, peer) {
        return false;
    }
    let bytes = volume.byte_len();
    if let Err(e) = volume.validate() {
        tracing::debug!(stream = %volume.stream, error = %e, "volume rejected");
        shared
            .registry
            .reject_volume(&volume.stream, bytes, "invalid_volume");
        return false;
    }
    // O(volume), outside every lock: the renderer never sees NaN / Inf (counted), and the
    // recorder takes its own copy.
    let non_finite = volume.sanitize_non_finite() as u64;
    shared.recorders.offer(&volume);
    let arrival = Arrival {
        format,
        peer,
        bytes,
        non_finite,
    };
    shared.registry.offer(volume, arrival)
}

/// One recorder per admitted stream when recording is configured (`record_dir`).
#[derive(Debug)]
pub struct Recorders {
    dir: Option<PathBuf>,
    settings: RecordSettings,
    by_stream: Mutex<BTreeMap<String, Arc<Recorder>>>,
}

impl Recorders {
    pub fn new(config: &ServerConfig) -> Self {
        Recorders {
            dir: config.record_dir.clone(),
            settings: RecordSettings::from_config(config),
            by_stream: Mutex::new(BTreeMap::new()),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, BTreeMap<String, Arc<Recorder>>> {
        // The map only gains whole entries: a panic elsewhere cannot corrupt it.
        self.by_stream.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Queues a copy of `volume` for its stream's recorder (started on the stream's first
    /// volume). The copy is made after this map's lock is released.
    fn offer(&self, volume: &Volume) {
        let Some(dir) = &self.dir else { return };
        let recorder = self
            .lock()
            .entry(volume.stream.clone())
            .or_insert_with(|| Arc::new(Recorder::start_with(dir, &volume.stream, &self.settings)))
            .clone();
        recorder.offer(volume);
    }

    /// Writes whether the stream is recorded, how many volumes are on disk, how many were not
    /// recorded and why the recording stopped.
    pub fn fill(&self, stream: &str, stats: &mut StreamStats) {
        if let Some(r) = self.lock().get(stream) {
            stats.recording = true;
            stats.recorded = r.written();
            stats.record_dropped = r.dropped();
            stats.record_errors = r.write_errors();
            stats.record_stopped = r.stopped();
        }
    }

    /// Stops every recorder and waits for their files to be written.
    pub fn finish(&self) {
        let all = std::mem::take(&mut *self.lock());
        for r in all.into_values() {
            // After shutdown nobody else holds one; were one still held, its drop would wait
            // for the files in the same way.
            if let Ok(r) = Arc::try_unwrap(r) {
                r.finish();
            }
        }
    }
}

/// How a connection ended without an error.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ended {
    /// End of stream or a native Bye.
    PeerClosed,
    /// The server's shutdown (the cancellation token).
    Shutdown,
}

impl From<Ended> for CloseReason {
    fn from(e: Ended) -> Self {
        match e {
            Ended::PeerClosed => CloseReason::PeerClosed,
            Ended::Shutdown => CloseReason::Shutdown,
        }
    }
}

impl IngestError {
    /// The close counter this error goes to.
    pub fn close_reason(&self) -> CloseReason {
        match self {
            IngestError::Io(_) => CloseReason::Io,
            IngestError::ReadTimeout(_) => CloseReason::ReadTimeout,
            IngestError::MessageTimeout(_) => CloseReason::MessageTimeout,
            IngestError::UnknownFormat(_) => CloseReason::UnknownFormat,
            IngestError::Fatal(_) => CloseReason::FatalDecode,
        }
    }
}

/// Why a connection ended (besides a clean end of stream).
#[derive(Debug, Error)]
pub enum IngestError {
    #[error("I/O error: {0}")]
    Io(#[from] std::io::Error),
    #[error("no bytes for {0:?}: read timeout")]
    ReadTimeout(Duration),
    #[error("message not complete after {0:?}: message timeout")]
    MessageTimeout(Duration),
    #[error("first bytes are neither the native format nor OpenIGTLink: {0:02x?}")]
    UnknownFormat(Vec<u8>),
    #[error("stream cannot be decoded further: {0}")]
    Fatal(String),
}

/// The protocol limits a config asks for.
pub fn protocol_limits(l: &LimitsConfig) -> Limits {
    Limits {
        max_axis: l.max_axis,
        max_voxels: l.max_voxels,
        max_body_bytes: l.max_body_bytes,
        max_metadata_entries: l.max_metadata_entries,
        max_metadata_bytes: l.max_metadata_bytes,
        max_resync_bytes: l.max_resync_bytes,
        verify_igtl_crc: l.verify_igtl_crc,
    }
}

/// Wire format name used in the statistics.
pub fn format_name(f: WireFormat) -> &'static str {
    match f {
        WireFormat::Native => "native",
        WireFormat::OpenIgtLink => "igtl",
    }
}

/// Reads into `buf` with both timeouts. `Ok(false)` at end of stream.
pub(crate) async fn read_some<R: AsyncRead + Unpin>(
    r: &mut R,
    buf: &mut BytesMut,
    cfg: &ServerConfig,
    partial_since: &mut Option<Instant>,
) -> Result<bool, IngestError> {
    // `partial_since` marks when the bytes now waiting in `buf` started to wait; callers reset
    // it whenever decoding consumed bytes, so only a message that stays incomplete times out.
    let now = Instant::now();
    if buf.is_empty() {
        *partial_since = None;
    } else if partial_since.is_none() {
        *partial_since = Some(now);
    }
    let mut wait = cfg.read_timeout();
    let mut is_message_timeout = false;
    if let Some(start) = *partial_since {
        let left = cfg.message_timeout().saturating_sub(now - start);
        if left < wait {
            wait = left;
            is_message_timeout = true;
        }
    }
    if buf.capacity() - buf.len() < 64 * 1024 {
        buf.reserve(64 * 1024);
    }
    match tokio::time::timeout(wait, r.read_buf(buf)).await {
        Ok(Ok(0)) => Ok(false),
        Ok(Ok(_)) => Ok(true),
        Ok(Err(e)) => Err(e.into()),
        Err(_) if is_message_timeout => Err(IngestError::MessageTimeout(cfg.message_timeout())),
        Err(_) => Err(IngestError::ReadTimeout(cfg.read_timeout())),
    }
}

/// Decoding state of one OpenIGTLink connection (server side or `connect` client).
#[derive(Debug)]
pub struct IgtlIngest {
    codec: IgtlCodec,
    /// The device name of the last image, to charge body errors to.
    pub stream: Option<String>,
    pub peer: String,
    pub images: u64,
}

impl IgtlIngest {
    pub fn new(limits: Limits, peer: String) -> Self {
        IgtlIngest {
            codec: IgtlCodec::new(limits),
            stream: None,
            peer,
            images: 0,
        }
    }

    /// Decodes every complete message in `buf`; `Err` when the connection must close.
    pub fn drain(&mut self, buf: &mut BytesMut, shared: &Shared) -> Result<(), IngestError> {
        loop {
            match self.codec.decode(buf) {
                Ok(None) => return Ok(()),
                Ok(Some((header, msg))) => match msg {
                    Message::Image(mut v) => {
                        if v.stream.is_empty() {
                            v.stream = header.device.clone();
                        }
                        self.stream = Some(stream_name(&v));
                        // OpenIGTLink IMAGE has no sequence number: number the images of
                        // the connection so frames can be matched to volumes.
                        if v.sequence == 0 {
                            v.sequence = self.images;
                        }
                        self.images += 1;
                        offer(shared, v, "igtl", &self.peer);
                    }
                    Message::Status(s) => {
                        tracing::debug!(peer = %self.peer, code = s.code, message = %s.message, "STATUS");
                    }
                    Message::RtsImage { status } => {
                        tracing::debug!(peer = %self.peer, status, "RTS_IMAGE");
                    }
                    Message::GetImage | Message::StartImage | Message::StopImage => {
                        // This server consumes images; it does not serve them.
                        tracing::debug!(peer = %self.peer, type_name = %header.type_name, "request ignored");
                    }
                    Message::Unknown { type_name, .. } => {
                        tracing::debug!(peer = %self.peer, %type_name, "unknown message skipped");
                    }
                },
                Err(e) => skip_bad_message(&e, self.stream.as_deref(), shared, &self.peer)?,
            }
        }
    }
}

/// Decoding state of one native connection.
#[derive(Debug)]
pub struct NativeIngest {
    codec: NativeCodec,
    pub stream: Option<String>,
    pub peer: String,
    /// The sender said goodbye.
    pub bye: bool,
}

impl NativeIngest {
    pub fn new(limits: Limits, peer: String) -> Self {
        NativeIngest {
            codec: NativeCodec::new(limits),
            stream: None,
            peer,
            bye: false,
        }
    }

    pub fn drain(&mut self, buf: &mut BytesMut, shared: &Shared) -> Result<(), IngestError> {
        loop {
            match self.codec.decode(buf) {
                Ok(None) => return Ok(()),
                Ok(Some(NativeMessage::Volume(v))) => {
                    self.stream = Some(stream_name(&v));
                    offer(shared, v, "native", &self.peer);
                }
                Ok(Some(NativeMessage::Hello(h))) => {
                    tracing::info!(peer = %self.peer, client = %h.client, "native hello");
                }
                Ok(Some(NativeMessage::Stats(_))) => {}
                Ok(Some(NativeMessage::Bye { reason })) => {
                    tracing::info!(peer = %self.peer, %reason, "native bye");
                    self.bye = true;
                    return Ok(());
                }
                Err(e) => skip_bad_message(&e, self.stream.as_deref(), shared, &self.peer)?,
            }
        }
    }
}

/// Serves one accepted connection until it ends, fails, or `cancel` fires.
pub async fn serve_connection<S: AsyncRead + Unpin>(
    mut socket: S,
    peer: SocketAddr,
    shared: Arc<Shared>,
    cancel: CancellationToken,
) -> Result<Ended, IngestError> {
    let cfg = &shared.config;
    let limits = protocol_limits(&cfg.limits);
    let mut buf = BytesMut::with_capacity(64 * 1024);
    let mut partial = None;
    // Sniff: wait for the first bytes.
    let format = loop {
        if buf.len() >= protocol::SNIFF_LEN {
            match sniff(&buf) {
                Some(f) => break f,
                None => {
                    shared.registry.reject(None, "unknown_format");
                    let head = buf[..buf.len().min(8)].to_vec();
                    return Err(IngestError::UnknownFormat(head));
                }
            }
        }
        let more = tokio::select! {
            r = read_some(&mut socket, &mut buf, cfg, &mut partial) => r?,
            _ = cancel.cancelled() => return Ok(Ended::Shutdown),
        };
        if !more {
            return Ok(Ended::PeerClosed);
        }
    };
    tracing::debug!(%peer, format = format_name(format), "connection");
    let peer = peer.to_string();
    let mut conn = Connection {
        socket,
        buf,
        partial,
        shared: &shared,
        cancel: &cancel,
    };
    match format {
        WireFormat::Native => conn.pump(NativeIngest::new(limits, peer)).await,
        WireFormat::OpenIgtLink => conn.pump(IgtlIngest::new(limits, peer)).await,
    }
}

/// A connection's decoding state, one per wire format.
trait Decoding {
    /// Decodes every complete message in `buf`; `Err` when the connection must close.
    fn drain(&mut self, buf: &mut BytesMut, shared: &Shared) -> Result<(), IngestError>;
    /// The stream of the connection's last volume, to charge errors to.
    fn stream(&self) -> Option<&str>;
    /// The sender said it is done.
    fn said_bye(&self) -> bool {
        false
    }
}

impl Decoding for NativeIngest {
    fn drain(&mut self, buf: &mut BytesMut, shared: &Shared) -> Result<(), IngestError> {
        NativeIngest::drain(self, buf, shared)
    }
    fn stream(&self) -> Option<&str> {
        self.stream.as_deref()
    }
    fn said_bye(&self) -> bool {
        self.bye
    }
}

impl Decoding for IgtlIngest {
    fn drain(&mut self, buf: &mut BytesMut, shared: &Shared) -> Result<(), IngestError> {
        IgtlIngest::drain(self, buf, shared)
    }
    fn stream(&self) -> Option<&str> {
        self.stream.as_deref()
    }
}

/// An accepted connection past its first bytes.
struct Connection<'a, S> {
    socket: S,
    buf: BytesMut,
    /// Since when the bytes in `buf` have waited to become a message (the message timeout).
    partial: Option<Instant>,
    shared: &'a Shared,
    cancel: &'a CancellationToken,
}

impl<S: AsyncRead + Unpin> Connection<'_, S> {
    /// Reads and decodes until the sender is done, the connection fails, or shutdown.
    async fn pump(&mut self, mut decoding: impl Decoding) -> Result<Ended, IngestError> {
        loop {
            let before = self.buf.len();
            decoding.drain(&mut self.buf, self.shared)?;
            if self.buf.len() < before {
                // A message (or a skipped bad one) completed: the message timer restarts.
                self.partial = None;
            }
            if decoding.said_bye() {
                return Ok(Ended::PeerClosed);
            }
            let cfg = &self.shared.config;
            let more = tokio::select! {
                r = read_some(&mut self.socket, &mut self.buf, cfg, &mut self.partial) => r?,
                _ = self.cancel.cancelled() => return Ok(Ended::Shutdown),
            };
            if !more {
                return end_of_stream(&self.buf, decoding.stream(), self.shared);
            }
        }
    }
}

/// A connection that ends in the middle of a message loses that message: count it.
fn end_of_stream(
    buf: &BytesMut,
    stream: Option<&str>,
    shared: &Shared,
) -> Result<Ended, IngestError> {
    if !buf.is_empty() {
        shared.registry.reject(stream, "truncated");
    }
    Ok(Ended::PeerClosed)
}
