//! Ingest: one task per connection. It tells the wire format from the first bytes (native and
//! OpenIGTLink share the port), decodes with the protocol crate's codecs, hands volumes to the
//! registry's latest-wins slots, and counts every rejected message by reason.
//!
//! Bounds: the connection cap is a semaphore in `server.rs`; here a connection that sends
//! nothing for `read_timeout_s` is closed, and so is one whose current message is not complete
//! `message_timeout_s` after its first byte (a trickling sender). The buffer never holds more than
//! one message, whose size the decoder checked against the limits before reserving it.
//!
//! A bad message is counted against the connection's stream (the last stream it named) and
//! skipped when the decoder can resynchronise; the connection is closed when it cannot.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use bytes::BytesMut;
use protocol::igtl::{IgtlCodec, Message};
use protocol::native::{NativeCodec, NativeMessage};
use protocol::{Limits, WireFormat, sniff};
use thiserror::Error;
use tokio::io::{AsyncRead, AsyncReadExt};
use tokio_util::codec::Decoder;
use tokio_util::sync::CancellationToken;

use crate::config::{LimitsConfig, ServerConfig};
use crate::stats::CloseReason;
use crate::streams::{Registry, reason_key};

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
    pub fn drain(&mut self, buf: &mut BytesMut, registry: &Registry) -> Result<(), IngestError> {
        loop {
            match self.codec.decode(buf) {
                Ok(None) => return Ok(()),
                Ok(Some((header, msg))) => match msg {
                    Message::Image(mut v) => {
                        if v.stream.is_empty() {
                            v.stream = header.device.clone();
                        }
                        self.stream = Some(if v.stream.is_empty() {
                            crate::streams::DEFAULT_STREAM.to_owned()
                        } else {
                            v.stream.clone()
                        });
                        // OpenIGTLink IMAGE has no sequence number: number the images of
                        // the connection so frames can be matched to volumes.
                        if v.sequence == 0 {
                            v.sequence = self.images;
                        }
                        self.images += 1;
                        registry.offer(v, "igtl", &self.peer);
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
                Err(e) => {
                    let key = e.decode_error().map_or("io", reason_key);
                    registry.reject(self.stream.as_deref(), key);
                    if !e.is_recoverable() {
                        return Err(IngestError::Fatal(e.to_string()));
                    }
                    tracing::debug!(peer = %self.peer, error = %e, "bad OpenIGTLink message skipped");
                }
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

    pub fn drain(&mut self, buf: &mut BytesMut, registry: &Registry) -> Result<(), IngestError> {
        loop {
            match self.codec.decode(buf) {
                Ok(None) => return Ok(()),
                Ok(Some(NativeMessage::Volume(v))) => {
                    self.stream = Some(if v.stream.is_empty() {
                        crate::streams::DEFAULT_STREAM.to_owned()
                    } else {
                        v.stream.clone()
                    });
                    registry.offer(v, "native", &self.peer);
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
                Err(e) => {
                    let key = e.decode_error().map_or("io", reason_key);
                    registry.reject(self.stream.as_deref(), key);
                    if !e.is_recoverable() {
                        return Err(IngestError::Fatal(e.to_string()));
                    }
                    tracing::debug!(peer = %self.peer, error = %e, "bad native frame skipped");
                }
            }
        }
    }
}

/// Serves one accepted connection until it ends, fails, or `cancel` fires.
pub async fn serve_connection<S: AsyncRead + Unpin>(
    mut socket: S,
    peer: SocketAddr,
    registry: Arc<Registry>,
    cancel: CancellationToken,
) -> Result<Ended, IngestError> {
    let cfg = registry.config().clone();
    let limits = protocol_limits(&cfg.limits);
    let mut buf = BytesMut::with_capacity(64 * 1024);
    let mut partial = None;
    // Sniff: wait for the first bytes.
    let format = loop {
        if buf.len() >= protocol::SNIFF_LEN {
            match sniff(&buf) {
                Some(f) => break f,
                None => {
                    registry.reject(None, "unknown_format");
                    let head = buf[..buf.len().min(8)].to_vec();
                    return Err(IngestError::UnknownFormat(head));
                }
            }
        }
        let more = tokio::select! {
            r = read_some(&mut socket, &mut buf, &cfg, &mut partial) => r?,
            _ = cancel.cancelled() => return Ok(Ended::Shutdown),
        };
        if !more {
            return Ok(Ended::PeerClosed);
        }
    };
    tracing::debug!(%peer, format = format_name(format), "connection");
    let peer_s = peer.to_string();
    match format {
        WireFormat::Native => {
            let mut st = NativeIngest::new(limits, peer_s);
            loop {
                let before = buf.len();
                st.drain(&mut buf, &registry)?;
                if buf.len() < before {
                    // A message (or a skipped bad one) completed: the message timer restarts.
                    partial = None;
                }
                if st.bye {
                    return Ok(Ended::PeerClosed);
                }
                let more = tokio::select! {
                    r = read_some(&mut socket, &mut buf, &cfg, &mut partial) => r?,
                    _ = cancel.cancelled() => return Ok(Ended::Shutdown),
                };
                if !more {
                    return end_of_stream(&buf, st.stream.as_deref(), &registry);
                }
            }
        }
        WireFormat::OpenIgtLink => {
            let mut st = IgtlIngest::new(limits, peer_s);
            loop {
                let before = buf.len();
                st.drain(&mut buf, &registry)?;
                if buf.len() < before {
                    partial = None;
                }
                let more = tokio::select! {
                    r = read_some(&mut socket, &mut buf, &cfg, &mut partial) => r?,
                    _ = cancel.cancelled() => return Ok(Ended::Shutdown),
                };
                if !more {
                    return end_of_stream(&buf, st.stream.as_deref(), &registry);
                }
            }
        }
    }
}

/// A connection that ends in the middle of a message loses that message: count it.
fn end_of_stream(
    buf: &BytesMut,
    stream: Option<&str>,
    registry: &Registry,
) -> Result<Ended, IngestError> {
    if !buf.is_empty() {
        registry.reject(stream, "truncated");
    }
    Ok(Ended::PeerClosed)
}
