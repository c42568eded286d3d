//! The harness's volume sender: simulator volumes (a precomputed cine loop of the beating heart,
//! `simulator::stream::Producer`), paced by a simulator schedule (`Pacer` via `VolumeSource`:
//! steady, ramps, bursts, pauses, jitter), encoded by the simulator's encoder and broken by its
//! fault injector (`simulator::stream::fault::apply`) — plus two faults the simulator does not
//! make: oversized dimension claims and f32 volumes full of NaN/Inf.
//!
//! It exists beside `simulator::stream::run_client` because the harness needs the exact instant
//! each fault ended (for recovery times) and a log of what was sent, to check every volume is
//! accounted for on the server.

use std::collections::{BTreeMap, BTreeSet};
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use bytes::BytesMut;
use protocol::native::{self, Hello, NativeMessage};
use protocol::{ScalarType, Voxels, WireFormat};
use simulator::stream::client::encode_volume;
use simulator::stream::fault::{self, Fault, FaultPlan};
use simulator::stream::{CineLimits, CineMode, Producer, Schedule, VolumeSource};
use simulator::{PhantomKind, PhantomSpec};
use tokio::io::AsyncWriteExt;
use tokio::net::TcpStream;
use tokio_util::sync::CancellationToken;

use super::StressError;

/// Phases of the cine loop every sender replays: enough for visible motion, few enough that a
/// 64³ loop is 6 MiB.
pub const CINE_PHASES: usize = 24;
/// Connecting to the server takes at most this long.
pub const CONNECT_TIMEOUT: Duration = Duration::from_secs(2);
/// Writing one frame takes at most this long (a server that stops reading ends the frame).
pub const WRITE_TIMEOUT: Duration = Duration::from_secs(2);
/// Dimensions an oversized-dimension claim writes into a native header: 2²⁰ per axis, 2⁶⁰
/// voxels, which no limit accepts.
pub const DIMS_CLAIM: [u32; 3] = [1 << 20; 3];
/// Timestamp of sequence 0 (µs). Fixed, so timestamps identify volumes in both wire formats
/// (OpenIGTLink IMAGE has no sequence number).
pub const TIMESTAMP_BASE_US: u64 = 1_000_000;

/// Builds the shared volume source for one size and scalar type (blocking: it generates the
/// cine loop).
pub fn producer(dims: [u32; 3], scalar: ScalarType) -> Producer {
    let mut spec = PhantomSpec::new(PhantomKind::Heart, dims);
    spec.scalar = scalar;
    let limits = CineLimits {
        max_frames: CINE_PHASES,
        ..CineLimits::default()
    };
    // The rate only sizes the loop (clamped to CINE_PHASES).
    Producer::new(&spec, 1, 1000.0, CineMode::Always, limits)
}

/// What one sender sends.
#[derive(Debug, Clone)]
pub struct SenderSpec {
    /// Stream name (native) / device name (OpenIGTLink, ≤ 20 bytes).
    pub stream: String,
    pub format: WireFormat,
    pub seed: u64,
    pub schedule: Schedule,
    pub jitter: Duration,
    /// Hard bound on the sending time.
    pub duration: Duration,
    /// Stop after this many volumes.
    pub count: Option<u64>,
    pub faults: FaultPlan,
    /// Sequences whose native header claims [`DIMS_CLAIM`] (header CRC resealed).
    pub dims_claims: BTreeSet<u64>,
    /// Replace every voxel by NaN, +Inf or −Inf (f32 volumes only).
    pub non_finite: bool,
}

impl SenderSpec {
    /// A clean steady stream.
    pub fn steady(stream: &str, format: WireFormat, rate_hz: f64, duration: Duration) -> Self {
        SenderSpec {
            stream: stream.to_owned(),
            format,
            schedule: Schedule::steady(rate_hz),
            jitter: Duration::ZERO,
            duration,
            count: None,
            faults: FaultPlan::default(),
            dims_claims: BTreeSet::new(),
            non_finite: false,
            seed: 7,
        }
    }
}

/// The end of one injected fault.
#[derive(Debug, Clone, PartialEq)]
pub struct FaultEnd {
    /// Fault name (the simulator's, or "oversized-dims").
    pub kind: String,
    pub sequence: u64,
    pub timestamp_us: u64,
    /// When its last byte was written (or the connection closed).
    pub at: Instant,
}

/// One intact volume written completely.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sent {
    pub sequence: u64,
    /// When its last byte was written.
    pub at: Instant,
}

/// Intact volumes a [`SendLog`] lists one by one (a bound on its memory); the counts go on.
pub const MAX_SENT_RECORDS: usize = 100_000;

/// What a sender did.
#[derive(Debug, Clone, Default)]
pub struct SendLog {
    pub stream: String,
    pub format: Option<WireFormat>,
    /// When the first and the last frame were written.
    pub first: Option<Instant>,
    pub last: Option<Instant>,
    /// Intact frames written completely.
    pub clean: u64,
    /// Faulted frames written, by fault name. A garbage fault still carries its intact frame.
    pub faulted: BTreeMap<String, u64>,
    /// Frames written before a write error (the server may or may not have them).
    pub uncertain: u64,
    /// Frames not sent because no connection could be made.
    pub unsent: u64,
    pub bytes: u64,
    pub connections: u32,
    pub write_errors: u32,
    /// Connections found closed by the server before a write (and replaced).
    pub peer_closes: u32,
    pub fault_ends: Vec<FaultEnd>,
    /// The first [`MAX_SENT_RECORDS`] intact volumes written, in order.
    pub sent: Vec<Sent>,
    /// Non-finite voxels sent.
    pub non_finite_voxels: u64,
}

impl SendLog {
    pub fn faults(&self) -> u64 {
        self.faulted.values().sum()
    }

    /// Frames that carried an intact volume (clean + garbage-prefixed).
    pub fn intact(&self) -> u64 {
        self.clean
            + self
                .faulted
                .get(Fault::Garbage.name())
                .copied()
                .unwrap_or(0)
    }

    pub fn frames(&self) -> u64 {
        self.clean + self.faults()
    }

    /// Mean send rate over the log.
    pub fn rate_hz(&self) -> f64 {
        match (self.first, self.last) {
            (Some(a), Some(b)) if self.frames() > 1 && b > a => {
                (self.frames() - 1) as f64 / (b - a).as_secs_f64()
            }
            _ => 0.0,
        }
    }
}

fn hello_bytes() -> Vec<u8> {
    let mut b = BytesMut::new();
    let msg = NativeMessage::Hello(Hello {
        protocol_version: native::PROTOCOL_VERSION,
        client: "stress harness".into(),
        capabilities: vec!["volume".into()],
    });
    if native::encode(&msg, &mut b).is_err() {
        return Vec::new();
    }
    b.to_vec()
}

/// Rewrites the dims of an encoded native volume frame and reseals its header CRC, so the
/// receiver trusts a header that claims an impossible volume.
pub fn claim_dims(frame: &mut [u8], dims: [u32; 3]) {
    let hl = native::OFFSET_HEADER_LEN;
    if frame.len() < native::HEADER_LEN {
        return;
    }
    let header_len =
        u32::from_le_bytes([frame[hl], frame[hl + 1], frame[hl + 2], frame[hl + 3]]) as usize;
    if header_len < native::OFFSET_DIMS + 12 || header_len > frame.len() {
        return;
    }
    for (i, d) in dims.iter().enumerate() {
        let at = native::OFFSET_DIMS + 4 * i;
        frame[at..at + 4].copy_from_slice(&d.to_le_bytes());
    }
    let crc_at = header_len - native::HEADER_CRC_LEN;
    let crc = protocol::checksum::crc32c(&frame[..crc_at]);
    frame[crc_at..header_len].copy_from_slice(&crc.to_le_bytes());
}

/// Whether the server has closed `s` (end of stream or an error is readable).
fn peer_closed(s: &TcpStream) -> bool {
    let mut one = [0u8; 1];
    match s.try_read(&mut one) {
        Ok(0) => true,
        Ok(_) => false,
        Err(e) => e.kind() != std::io::ErrorKind::WouldBlock,
    }
}

async fn connect(addr: SocketAddr) -> std::io::Result<TcpStream> {
    let s = tokio::time::timeout(CONNECT_TIMEOUT, TcpStream::connect(addr))
        .await
        .map_err(|_| std::io::Error::new(std::io::ErrorKind::TimedOut, "connect timed out"))??;
    s.set_nodelay(true)?;
    Ok(s)
}

/// Sends `spec` to `addr` until its schedule, count or duration ends or `cancel` fires.
/// Reconnects (on the next frame) after a disconnect or a write error.
pub async fn send(
    spec: SenderSpec,
    producer: Producer,
    addr: SocketAddr,
    cancel: CancellationToken,
) -> Result<SendLog, StressError> {
    let mut log = SendLog {
        stream: spec.stream.clone(),
        format: Some(spec.format),
        ..SendLog::default()
    };
    let source = VolumeSource::new(
        producer,
        spec.schedule.clone(),
        spec.jitter,
        spec.seed,
        spec.count,
        Some(spec.duration),
        TIMESTAMP_BASE_US,
        0,
        spec.stream.clone(),
    );
    let hello = spec.format == WireFormat::Native;
    let mut conn: Option<TcpStream> = None;
    let start = tokio::time::Instant::now();
    let hard_end = start + spec.duration + Duration::from_secs(1);
    for item in source {
        let when = start + item.tick.send;
        if when > hard_end {
            break;
        }
        tokio::select! {
            _ = cancel.cancelled() => break,
            _ = tokio::time::sleep_until(when) => {}
        }
        if conn.is_none() {
            match connect(addr).await {
                Ok(mut s) => {
                    log.connections += 1;
                    if hello && s.write_all(&hello_bytes()).await.is_err() {
                        log.write_errors += 1;
                        log.unsent += 1;
                        continue;
                    }
                    conn = Some(s);
                }
                Err(_) => {
                    log.unsent += 1;
                    continue;
                }
            }
        }
        let mut volume = item.volume;
        let seq = volume.sequence;
        if spec.non_finite
            && let Voxels::F32(v) = &mut volume.voxels
        {
            for (i, x) in v.iter_mut().enumerate() {
                *x = match i % 3 {
                    0 => f32::NAN,
                    1 => f32::INFINITY,
                    _ => f32::NEG_INFINITY,
                };
            }
        }
        let non_finite = if spec.non_finite {
            volume.voxels.len() as u64
        } else {
            0
        };
        let timestamp_us = volume.timestamp_us;
        let mut bytes = encode_volume(spec.format, &spec.stream, &volume)?;
        let (kind, wire) = if spec.dims_claims.contains(&seq) && spec.format == WireFormat::Native {
            claim_dims(&mut bytes, DIMS_CLAIM);
            (
                Some("oversized-dims".to_owned()),
                fault::Wire {
                    bytes,
                    disconnect: false,
                },
            )
        } else {
            let f = spec.faults.fault_for(spec.seed, seq);
            (
                f.map(|f| f.name().to_owned()),
                fault::apply(f, spec.format, bytes, spec.seed, seq),
            )
        };
        // The server never writes on an ingest connection: a readable socket means it closed
        // it (a read timeout, a fatal decode error, the connection cap). Reconnect rather than
        // write a frame into a closed socket, where it would be lost without an error.
        if conn.as_ref().is_some_and(peer_closed) {
            conn = None;
            log.peer_closes += 1;
            if let Ok(mut s) = connect(addr).await {
                log.connections += 1;
                if !hello || s.write_all(&hello_bytes()).await.is_ok() {
                    conn = Some(s);
                }
            }
        }
        let Some(w) = conn.as_mut() else {
            log.unsent += 1;
            continue;
        };
        let now = Instant::now();
        log.first.get_or_insert(now);
        match tokio::time::timeout(WRITE_TIMEOUT, w.write_all(&wire.bytes)).await {
            Ok(Ok(())) => {}
            _ => {
                log.write_errors += 1;
                log.uncertain += 1;
                conn = None;
                continue;
            }
        }
        let written = Instant::now();
        log.last = Some(written);
        log.bytes += wire.bytes.len() as u64;
        log.non_finite_voxels += non_finite;
        if wire.disconnect
            && let Some(mut w) = conn.take()
        {
            let _ = w.shutdown().await;
        }
        match kind {
            Some(k) => {
                *log.faulted.entry(k.clone()).or_default() += 1;
                log.fault_ends.push(FaultEnd {
                    kind: k,
                    sequence: seq,
                    timestamp_us,
                    at: Instant::now(),
                });
            }
            None => {
                log.clean += 1;
                if log.sent.len() < MAX_SENT_RECORDS {
                    log.sent.push(Sent {
                        sequence: seq,
                        at: written,
                    });
                }
            }
        }
    }
    if let Some(mut w) = conn.take() {
        if hello {
            let mut b = BytesMut::new();
            let bye = NativeMessage::Bye {
                reason: "finished".into(),
            };
            if native::encode(&bye, &mut b).is_ok() {
                let _ = tokio::time::timeout(WRITE_TIMEOUT, w.write_all(&b)).await;
            }
        }
        let _ = w.shutdown().await;
    }
    Ok(log)
}
