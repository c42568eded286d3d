//! Ingest: one task per connection. It tells the wire format from the first bytes (native and
//! OpenIGTLink share the port), decodes with the protocol crate's codecs, hands volumes to the
//! registry's latest-wins slots ([`offer`]), and counts every rejected message by reason.
//!
//! [`offer`] does a volume's O(volume) work (replacing non-finite voxels, the recorder's copy)
//! before the registry's lock is taken, so ingest never holds up the render thread's hand-off.
//!
//! Bounds: the connection cap is a semaphore in `server.rs`; here a connection that sends
//! nothing for `read_timeout_s` is closed, and so is one whose current message is not complete
//! `message_timeout_s` after its first byte (a trickling sender). Each connection reads into an
//! [`Inbox`]: a base buffer of [`RECEIVE_BUFFER_BYTES`] holds headers and small messages; a larger
//! message gets a buffer of exactly its size, and every message is decoded only once the memory
//! budget ([`crate::budget`]) granted its buffer and the voxels it decodes to, which its verified
//! header announced (`protocol::Announced`). A message the budget refuses after its wait, or for
//! a stream the sender may not send (the ingest allow-list's prefixes, [`crate::access`]), is
//! dropped as it arrives, never buffered, and counted.
//!
//! A bad message is counted against the connection's stream (the last stream it named) and
//! skipped when the decoder can resynchronise; the connection is closed when it cannot.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use bytes::{Buf, BytesMut};
use protocol::igtl::{Header, IgtlCodec, Message};
use protocol::native::{NativeCodec, NativeMessage};
use protocol::{Announced, CodecError, DecodeError, Limits, Volume, WireFormat, sniff};
use thiserror::Error;
use tokio::io::{AsyncRead, AsyncReadExt};
use tokio_util::codec::Decoder;
use tokio_util::sync::CancellationToken;

use crate::access::StreamPermit;
use crate::budget::{Charge, MemoryBudget, Use, format_bytes};
use crate::config::ServerConfig;
use crate::record::{RecordSettings, Recorder};
use crate::state::Shared;
use crate::stats::{CloseReason, StreamStats};
use crate::streams::Arrival;

/// Name given to volumes that arrive without a stream / device name.
pub const DEFAULT_STREAM: &str = "default";

/// The buffer every connection reads into and keeps between messages: headers, control
/// messages and volumes up to this size are received in it. Not charged to the memory budget:
/// it is the per-connection overhead (`max_connections` × this).
pub const RECEIVE_BUFFER_BYTES: usize = 64 * 1024;

/// Room a read or a header needs in the base buffer: a native header is at most this long.
const MIN_ROOM: usize = protocol::native::MAX_HEADER_LEN;

/// Reject reason of a message the memory budget refused (counted against its stream).
pub const REFUSED_MEMORY: &str = "memory_budget";
/// Reject reason of a message for a stream its sender may not send (counted server-wide).
pub const REFUSED_STREAM: &str = "stream_not_allowed";

/// The stream a volume belongs to: its own name, or [`DEFAULT_STREAM`].
fn stream_name(v: &Volume) -> String {
    named(&v.stream).to_owned()
}

/// A stream name as sent, or [`DEFAULT_STREAM`] for none.
fn named(stream: &str) -> &str {
    if stream.is_empty() {
        DEFAULT_STREAM
    } else {
        stream
    }
}

/// Counts a message the decoder refused against the connection's stream; `Err` when the
/// decoder cannot find the next message (the connection must close).
fn skip_bad_message(
    e: &CodecError,
    stream: Option<&str>,
    shared: &Shared,
    peer: &str,
) -> Result<(), IngestError> {
    shared
        .registry
        .reject(stream, e.decode_error().map_or("io", DecodeError::key));
    if !e.is_recoverable() {
        return Err(IngestError::Fatal(e.to_string()));
    }
    tracing::debug!(%peer, error = %e, "bad message skipped");
    Ok(())
}

/// Hands a decoded volume to its stream's latest-wins slot, with the memory the budget granted
/// for its voxels (`held`; `None`: charged here, without waiting). `false` when it was refused
/// (counted: an invalid volume or one the budget has no room for against its stream, a stream
/// over `max_streams` server-wide).
pub fn offer(
    shared: &Shared,
    mut volume: Volume,
    format: &str,
    peer: &str,
    held: Option<Charge>,
) -> bool {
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
    let mut held = match held {
        Some(c) => c,
        None => match shared.budget.try_charge(bytes as u64, Use::Volumes) {
            Ok(c) => c,
            Err(why) => {
                tracing::debug!(stream = %volume.stream, reason = why.key(), "volume refused: memory budget");
                shared
                    .registry
                    .reject_volume(&volume.stream, bytes, REFUSED_MEMORY);
                return false;
            }
        },
    };
    // The grant was the header's bound; the volume may be smaller (converted scalar types).
    held.shrink_to(bytes as u64);
    // O(volume), outside every lock: the renderer never sees NaN / Inf (counted), and the
    // recorder takes its own copy (charged to the budget, or not made).
    let non_finite = volume.sanitize_non_finite() as u64;
    shared.recorders.offer(&volume, &shared.budget);
    let arrival = Arrival {
        format,
        peer,
        bytes,
        non_finite,
    };
    shared.registry.offer(volume, arrival, held)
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
    /// volume), charged to `budget`. The copy is made after this map's lock is released.
    fn offer(&self, volume: &Volume, budget: &Arc<MemoryBudget>) {
        let Some(dir) = &self.dir else { return };
        let recorder = self
            .lock()
            .entry(volume.stream.clone())
            .or_insert_with(|| Arc::new(Recorder::start_with(dir, &volume.stream, &self.settings)))
            .clone();
        recorder.offer_charged(volume, budget);
    }

    /// Writes whether the stream is recorded, how many volumes are on disk, how many were not
    /// recorded and why the recording stopped.
    pub fn fill(&self, stream: &str, stats: &mut StreamStats) {
        if let Some(r) = self.lock().get(stream) {
            stats.recording = r.stats();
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

/// Wire format name used in the statistics.
pub fn format_name(f: WireFormat) -> &'static str {
    match f {
        WireFormat::Native => "native",
        WireFormat::OpenIgtLink => "igtl",
    }
}

/// Reads into the room `buf` has (it never grows it) with both timeouts. `Ok(false)` at end of
/// stream.
async fn read_some<R: AsyncRead + Unpin>(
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
    match tokio::time::timeout(wait, r.read_buf(buf)).await {
        Ok(Ok(0)) => Ok(false),
        Ok(Ok(_)) => Ok(true),
        Ok(Err(e)) => Err(e.into()),
        Err(_) if is_message_timeout => Err(IngestError::MessageTimeout(cfg.message_timeout())),
        Err(_) => Err(IngestError::ReadTimeout(cfg.read_timeout())),
    }
}

/// What [`Inbox::process`] stopped for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Flow {
    /// Every complete message was decoded: read more.
    NeedBytes,
    /// The sender said goodbye.
    Bye,
    /// The server is shutting down (while a message waited for memory).
    Shutdown,
}

/// The memory the budget granted for the message at the front of an inbox.
#[derive(Debug)]
struct Grant {
    /// Its buffer beyond the base buffer (0 bytes when it fits the base buffer).
    _buffer: Charge,
    /// The voxels it decodes to, handed to the volume by [`offer`].
    voxels: Option<Charge>,
}

/// One connection's incoming bytes: the buffer, the memory granted for the message at its
/// front, and what is left to drop of a refused message.
///
/// The buffer is either the base buffer ([`RECEIVE_BUFFER_BYTES`], uncharged) or, while a larger
/// message arrives, a buffer of exactly that message's size, charged. Nothing here grows a
/// buffer otherwise: reads fill the room there is, and a codec's `reserve` finds the room
/// already made.
#[derive(Debug)]
pub(crate) struct Inbox {
    buf: BytesMut,
    /// Since when the bytes in `buf` have waited to become a message (the message timeout).
    partial: Option<Instant>,
    grant: Option<Grant>,
    /// Bytes of a refused message still to drop as they arrive.
    discard: u64,
    /// A refused stream was already logged on this connection (further ones are only counted).
    logged_refusal: bool,
}

impl Inbox {
    pub(crate) fn new() -> Self {
        Inbox {
            buf: BytesMut::with_capacity(RECEIVE_BUFFER_BYTES),
            partial: None,
            grant: None,
            discard: 0,
            logged_refusal: false,
        }
    }

    /// The bytes received and not yet decoded.
    pub(crate) fn bytes(&self) -> &[u8] {
        &self.buf
    }

    /// A fresh buffer of `capacity` holding the bytes now waiting (the old one is freed).
    fn rebuffer(&mut self, capacity: usize) {
        let mut b = BytesMut::with_capacity(capacity.max(self.buf.len()));
        b.extend_from_slice(&self.buf);
        self.buf = b;
    }

    /// Reads more bytes into the room the buffer has. `Ok(false)` at end of stream.
    pub(crate) async fn read<R: AsyncRead + Unpin>(
        &mut self,
        r: &mut R,
        cfg: &ServerConfig,
    ) -> Result<bool, IngestError> {
        let room = self.buf.capacity() - self.buf.len();
        if self.buf.capacity() > RECEIVE_BUFFER_BYTES {
            // A granted message's own buffer: it is complete (and decoded) before it is full.
            if room == 0 {
                return Err(IngestError::Fatal(
                    "a message's buffer is full but the message did not decode".into(),
                ));
            }
        } else if room < MIN_ROOM {
            if self.buf.len() + MIN_ROOM > RECEIVE_BUFFER_BYTES {
                return Err(IngestError::Fatal(format!(
                    "{} bytes received without a complete message header",
                    self.buf.len()
                )));
            }
            self.rebuffer(RECEIVE_BUFFER_BYTES);
        }
        read_some(r, &mut self.buf, cfg, &mut self.partial).await
    }

    /// Drops the bytes of a refused message: those here now, the rest as they arrive.
    fn refuse(&mut self, wire_bytes: usize) {
        let now = wire_bytes.min(self.buf.len());
        self.buf.advance(now);
        self.discard = (wire_bytes - now) as u64;
        self.partial = None;
    }

    /// Asks the budget for the announced message's memory (waiting at most the budget's wait)
    /// unless its sender may not send that stream; on a refusal the message is dropped.
    async fn admit<D: Decoding>(
        &mut self,
        a: &Announced,
        d: &D,
        shared: &Shared,
        cancel: &CancellationToken,
    ) -> Flow {
        let stream = named(&a.stream);
        if !d.sender().permit.allows(stream) {
            shared.registry.reject(None, REFUSED_STREAM);
            if !std::mem::replace(&mut self.logged_refusal, true) {
                tracing::warn!(peer = %d.sender().peer, %stream, allowed = %d.sender().permit, "message refused: this sender may not send this stream (further ones on this connection are only counted)");
            }
            self.refuse(a.wire_bytes);
            return Flow::NeedBytes;
        }
        let own_buffer = a.wire_bytes > RECEIVE_BUFFER_BYTES;
        let buffer_bytes = if own_buffer { a.wire_bytes as u64 } else { 0 };
        let need = buffer_bytes.saturating_add(a.voxel_bytes);
        let t0 = Instant::now();
        let granted = tokio::select! {
            r = shared.budget.charge(need, Use::Receiving) => r,
            _ = cancel.cancelled() => return Flow::Shutdown,
        };
        match granted {
            Ok(mut c) => {
                let voxels = (a.voxel_bytes > 0).then(|| c.split(a.voxel_bytes, Use::Volumes));
                if own_buffer {
                    self.rebuffer(a.wire_bytes);
                } else if self.buf.capacity() < a.wire_bytes {
                    self.rebuffer(RECEIVE_BUFFER_BYTES);
                }
                if self.partial.is_some() && t0.elapsed() > Duration::from_millis(1) {
                    // The wait was the server's, not a slow sender's: the message timer restarts.
                    self.partial = Some(Instant::now());
                }
                self.grant = Some(Grant { _buffer: c, voxels });
            }
            Err(why) => {
                shared.registry.reject(Some(stream), REFUSED_MEMORY);
                let st = shared.budget.status();
                tracing::warn!(
                    peer = %d.sender().peer,
                    %stream,
                    message = %format_bytes(a.wire_bytes as u64),
                    needs = %format_bytes(need),
                    used = %format_bytes(st.used_bytes),
                    budget = %format_bytes(st.budget_bytes),
                    reason = why.key(),
                    "message refused: no room in the memory budget (dropped as it arrives)"
                );
                self.refuse(a.wire_bytes);
            }
        }
        Flow::NeedBytes
    }

    /// Decodes what the inbox holds, one message at a time, each once the budget granted its
    /// memory; returns when more bytes are needed, the sender said goodbye, or shutdown.
    pub(crate) async fn process<D: Decoding>(
        &mut self,
        d: &mut D,
        shared: &Shared,
        cancel: &CancellationToken,
    ) -> Result<Flow, IngestError> {
        loop {
            if self.discard > 0 {
                let n = usize::try_from(self.discard)
                    .unwrap_or(usize::MAX)
                    .min(self.buf.len());
                self.buf.advance(n);
                self.discard -= n as u64;
                if self.discard > 0 {
                    return Ok(Flow::NeedBytes);
                }
            }
            if self.grant.is_none() {
                if let Some(a) = d.announced(&self.buf) {
                    let before = self.buf.len();
                    if self.admit(&a, d, shared, cancel).await == Flow::Shutdown {
                        return Ok(Flow::Shutdown);
                    }
                    if self.grant.is_none() || self.buf.len() < before {
                        // Refused (dropped): look at what follows.
                        continue;
                    }
                } else if self.buf.capacity() < MIN_ROOM {
                    // A header may need up to MIN_ROOM bytes: make the room, so the codec never
                    // grows the buffer itself.
                    self.rebuffer(RECEIVE_BUFFER_BYTES);
                }
            }
            let before = self.buf.len();
            let mut none = None;
            let voxels = match self.grant.as_mut() {
                Some(g) => &mut g.voxels,
                None => &mut none,
            };
            let progressed = d.decode_one(&mut self.buf, shared, voxels)?;
            if !progressed {
                return Ok(Flow::NeedBytes);
            }
            if self.buf.len() < before {
                // A message (or a skipped bad one) completed: the message timer restarts.
                self.partial = None;
            }
            if self.grant.take().is_some() && self.buf.capacity() > RECEIVE_BUFFER_BYTES {
                // The message's own buffer goes back with its grant.
                self.rebuffer(RECEIVE_BUFFER_BYTES);
            }
            if d.said_bye() {
                return Ok(Flow::Bye);
            }
        }
    }
}

/// Decoding state of one OpenIGTLink connection (server side or `connect` client).
#[derive(Debug)]
pub struct IgtlIngest {
    codec: IgtlCodec,
    pub sender: Sender,
    pub images: u64,
}

impl IgtlIngest {
    pub fn new(limits: Limits, peer: String) -> Self {
        IgtlIngest {
            codec: IgtlCodec::new(limits),
            sender: Sender::new(peer),
            images: 0,
        }
    }
}

/// Who is sending on a connection: its address, the stream of its last volume (an OpenIGTLink
/// device name), to charge errors to, and the streams it may send.
#[derive(Debug)]
pub struct Sender {
    pub peer: String,
    pub stream: Option<String>,
    pub permit: StreamPermit,
}

impl Sender {
    /// A sender at `peer` that may send any stream.
    pub fn new(peer: String) -> Sender {
        Sender {
            peer,
            stream: None,
            permit: StreamPermit::Any,
        }
    }
}

/// Decoding state of one native connection.
#[derive(Debug)]
pub struct NativeIngest {
    codec: NativeCodec,
    pub sender: Sender,
    /// The sender said goodbye.
    pub bye: bool,
}

impl NativeIngest {
    pub fn new(limits: Limits, peer: String) -> Self {
        NativeIngest {
            codec: NativeCodec::new(limits),
            sender: Sender::new(peer),
            bye: false,
        }
    }
}

/// A connection's decoding state, one per wire format.
pub(crate) trait Decoding {
    /// A message of the wire format.
    type Message;
    /// The message at the front of `buf` once its header is verified (`protocol::Announced`).
    fn announced(&self, buf: &[u8]) -> Option<Announced>;
    /// The format's codec on `buf`: a message, `None` when it needs more bytes (it may still
    /// have consumed some), or the error of a bad one.
    fn decode(&mut self, buf: &mut BytesMut) -> Result<Option<Self::Message>, CodecError>;
    /// Acts on a decoded message; a volume goes to [`offer`] with `voxels`, the memory granted
    /// for it.
    fn received(&mut self, msg: Self::Message, shared: &Shared, voxels: &mut Option<Charge>);
    /// Who sends on the connection.
    fn sender(&self) -> &Sender;
    /// The sender said it is done.
    fn said_bye(&self) -> bool {
        false
    }

    /// Decodes at most one message from `buf` and acts on it. `Ok(true)` when bytes were
    /// consumed; `Err` when the connection must close.
    fn decode_one(
        &mut self,
        buf: &mut BytesMut,
        shared: &Shared,
        voxels: &mut Option<Charge>,
    ) -> Result<bool, IngestError> {
        let before = buf.len();
        match self.decode(buf) {
            Ok(None) => return Ok(buf.len() < before),
            Ok(Some(msg)) => self.received(msg, shared, voxels),
            Err(e) => {
                let sender = self.sender();
                skip_bad_message(&e, sender.stream.as_deref(), shared, &sender.peer)?
            }
        }
        Ok(true)
    }
}

impl Decoding for NativeIngest {
    type Message = NativeMessage;

    fn announced(&self, buf: &[u8]) -> Option<Announced> {
        self.codec.announced(buf)
    }

    fn decode(&mut self, buf: &mut BytesMut) -> Result<Option<NativeMessage>, CodecError> {
        self.codec.decode(buf)
    }

    fn received(&mut self, msg: NativeMessage, shared: &Shared, voxels: &mut Option<Charge>) {
        match msg {
            NativeMessage::Volume(v) => {
                self.sender.stream = Some(stream_name(&v));
                offer(shared, v, "native", &self.sender.peer, voxels.take());
            }
            NativeMessage::Hello(h) => {
                tracing::info!(peer = %self.sender.peer, client = %h.client, "native hello");
            }
            NativeMessage::Stats(_) => {}
            NativeMessage::Bye { reason } => {
                tracing::info!(peer = %self.sender.peer, %reason, "native bye");
                self.bye = true;
            }
        }
    }

    fn sender(&self) -> &Sender {
        &self.sender
    }

    fn said_bye(&self) -> bool {
        self.bye
    }
}

impl Decoding for IgtlIngest {
    type Message = (Header, Message);

    fn announced(&self, buf: &[u8]) -> Option<Announced> {
        self.codec.announced(buf)
    }

    fn decode(&mut self, buf: &mut BytesMut) -> Result<Option<(Header, Message)>, CodecError> {
        self.codec.decode(buf)
    }

    fn received(
        &mut self,
        (header, msg): (Header, Message),
        shared: &Shared,
        voxels: &mut Option<Charge>,
    ) {
        match msg {
            Message::Image(mut v) => {
                if v.stream.is_empty() {
                    v.stream = header.device.clone();
                }
                self.sender.stream = Some(stream_name(&v));
                // OpenIGTLink IMAGE has no sequence number: number the images of
                // the connection so frames can be matched to volumes.
                if v.sequence == 0 {
                    v.sequence = self.images;
                }
                self.images += 1;
                offer(shared, v, "igtl", &self.sender.peer, voxels.take());
            }
            Message::Status(s) => {
                tracing::debug!(peer = %self.sender.peer, code = s.code, message = %s.message, "STATUS");
            }
            Message::RtsImage { status } => {
                tracing::debug!(peer = %self.sender.peer, status, "RTS_IMAGE");
            }
            Message::GetImage | Message::StartImage | Message::StopImage => {
                // This server consumes images; it does not serve them.
                tracing::debug!(peer = %self.sender.peer, type_name = %header.type_name, "request ignored");
            }
            Message::Unknown { type_name, .. } => {
                tracing::debug!(peer = %self.sender.peer, %type_name, "unknown message skipped");
            }
        }
    }

    fn sender(&self) -> &Sender {
        &self.sender
    }
}

/// Serves one accepted connection until it ends, fails, or `cancel` fires. `permit` is what
/// the ingest allow-list lets this sender send.
pub async fn serve_connection<S: AsyncRead + Unpin>(
    mut socket: S,
    peer: SocketAddr,
    permit: StreamPermit,
    shared: Arc<Shared>,
    cancel: CancellationToken,
) -> Result<Ended, IngestError> {
    let cfg = &shared.config;
    let limits = cfg.limits;
    let mut inbox = Inbox::new();
    // Sniff: wait for the first bytes.
    let format = loop {
        if inbox.bytes().len() >= protocol::SNIFF_LEN {
            match sniff(inbox.bytes()) {
                Some(f) => break f,
                None => {
                    shared.registry.reject(None, "unknown_format");
                    let head = inbox.bytes()[..inbox.bytes().len().min(8)].to_vec();
                    return Err(IngestError::UnknownFormat(head));
                }
            }
        }
        let more = tokio::select! {
            r = inbox.read(&mut socket, cfg) => r?,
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
        inbox,
        shared: &shared,
        cancel: &cancel,
    };
    match format {
        WireFormat::Native => {
            let mut d = NativeIngest::new(limits, peer);
            d.sender.permit = permit;
            conn.pump(d).await
        }
        WireFormat::OpenIgtLink => {
            let mut d = IgtlIngest::new(limits, peer);
            d.sender.permit = permit;
            conn.pump(d).await
        }
    }
}

/// An accepted connection past its first bytes.
struct Connection<'a, S> {
    socket: S,
    inbox: Inbox,
    shared: &'a Shared,
    cancel: &'a CancellationToken,
}

impl<S: AsyncRead + Unpin> Connection<'_, S> {
    /// Reads and decodes until the sender is done, the connection fails, or shutdown.
    async fn pump(&mut self, mut decoding: impl Decoding) -> Result<Ended, IngestError> {
        loop {
            match self
                .inbox
                .process(&mut decoding, self.shared, self.cancel)
                .await?
            {
                Flow::Bye => return Ok(Ended::PeerClosed),
                Flow::Shutdown => return Ok(Ended::Shutdown),
                Flow::NeedBytes => {}
            }
            let cfg = &self.shared.config;
            let more = tokio::select! {
                r = self.inbox.read(&mut self.socket, cfg) => r?,
                _ = self.cancel.cancelled() => return Ok(Ended::Shutdown),
            };
            if !more {
                return end_of_stream(
                    self.inbox.bytes(),
                    decoding.sender().stream.as_deref(),
                    self.shared,
                );
            }
        }
    }
}

/// A connection that ends in the middle of a message loses that message: count it.
fn end_of_stream(buf: &[u8], stream: Option<&str>, shared: &Shared) -> Result<Ended, IngestError> {
    if !buf.is_empty() {
        shared.registry.reject(stream, "truncated");
    }
    Ok(Ended::PeerClosed)
}
