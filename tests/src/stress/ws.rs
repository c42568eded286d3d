//! Real dashboard clients for the subscriber scenarios: a minimal WebSocket client (RFC 6455
//! handshake and frame reader, no extensions) for the server's `/ws` feed, so that the stress
//! harness needs no WebSocket dependency. A client either reads everything (counting frames)
//! or stalls (never reads after the handshake, as a frozen browser tab would).

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio_util::sync::CancellationToken;

use super::sender::CONNECT_TIMEOUT;

/// Largest WebSocket message payload the client accepts (a frame of a 4096² PNG is below).
pub const MAX_WS_PAYLOAD: u64 = 64 << 20;
/// Largest HTTP response head accepted during the handshake.
pub const MAX_HANDSHAKE_BYTES: usize = 16 * 1024;

/// What one WebSocket client saw.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct WsTally {
    /// The upgrade succeeded (HTTP 101).
    pub upgraded: bool,
    /// Binary messages (encoded frames).
    pub frames: u64,
    /// Text messages (hello, frame metadata, statistics).
    pub texts: u64,
    /// The server closed the connection (close frame or end of stream) before the client
    /// stopped.
    pub closed_by_server: bool,
}

async fn handshake(addr: SocketAddr, stream: &str) -> std::io::Result<TcpStream> {
    let mut s = tokio::time::timeout(CONNECT_TIMEOUT, TcpStream::connect(addr))
        .await
        .map_err(|_| std::io::Error::new(std::io::ErrorKind::TimedOut, "connect timed out"))??;
    let req = format!(
        "GET /ws?stream={stream} HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\n\
         Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\
         Sec-WebSocket-Version: 13\r\n\r\n"
    );
    s.write_all(req.as_bytes()).await?;
    // Read the response head byte by byte: nothing of the first message is consumed.
    let mut head = Vec::new();
    let mut b = [0u8; 1];
    while !head.ends_with(b"\r\n\r\n") {
        if head.len() >= MAX_HANDSHAKE_BYTES || s.read(&mut b).await? == 0 {
            return Err(std::io::Error::other("handshake ended early"));
        }
        head.push(b[0]);
    }
    if !head.starts_with(b"HTTP/1.1 101") {
        return Err(std::io::Error::other(format!(
            "upgrade refused: {}",
            String::from_utf8_lossy(&head[..head.len().min(80)])
        )));
    }
    Ok(s)
}

/// Reads one message's frame header and payload; `Ok(None)` at the end of the stream.
async fn read_frame(s: &mut TcpStream) -> std::io::Result<Option<(u8, u64)>> {
    let mut h = [0u8; 2];
    if s.read_exact(&mut h).await.is_err() {
        return Ok(None);
    }
    let opcode = h[0] & 0x0F;
    let masked = h[1] & 0x80 != 0;
    let mut len = u64::from(h[1] & 0x7F);
    if len == 126 {
        let mut e = [0u8; 2];
        s.read_exact(&mut e).await?;
        len = u64::from(u16::from_be_bytes(e));
    } else if len == 127 {
        let mut e = [0u8; 8];
        s.read_exact(&mut e).await?;
        len = u64::from_be_bytes(e);
    }
    if masked {
        let mut m = [0u8; 4];
        s.read_exact(&mut m).await?;
    }
    if len > MAX_WS_PAYLOAD {
        return Err(std::io::Error::other(format!(
            "{len}-byte WebSocket message"
        )));
    }
    let mut left = len;
    let mut buf = [0u8; 16 * 1024];
    while left > 0 {
        let n = (left as usize).min(buf.len());
        s.read_exact(&mut buf[..n]).await?;
        left -= n as u64;
    }
    Ok(Some((opcode, len)))
}

/// A client of `/ws?stream=NAME` that reads every message until `cancel` fires, `limit` passes
/// or the server closes; `stall`: it reads nothing after the handshake.
pub async fn client(
    addr: SocketAddr,
    stream: String,
    stall: bool,
    cancel: CancellationToken,
    limit: Duration,
) -> WsTally {
    let mut t = WsTally::default();
    let Ok(mut s) = handshake(addr, &stream).await else {
        return t;
    };
    t.upgraded = true;
    let end = Instant::now() + limit;
    if stall {
        tokio::select! {
            _ = cancel.cancelled() => {}
            _ = tokio::time::sleep_until(end.into()) => {}
        }
        return t;
    }
    loop {
        let r = tokio::select! {
            _ = cancel.cancelled() => return t,
            _ = tokio::time::sleep_until(end.into()) => return t,
            r = read_frame(&mut s) => r,
        };
        match r {
            Ok(Some((2, _))) => t.frames += 1,
            Ok(Some((1, _))) => t.texts += 1,
            Ok(Some((8, _))) | Ok(None) | Err(_) => {
                t.closed_by_server = true;
                return t;
            }
            Ok(Some(_)) => {}
        }
    }
}
