//! Misbehaving connections that are not a volume stream: senders that trickle a frame byte by
//! byte (slowloris), connections that say nothing, and reconnect storms. Every one is bounded
//! in count and time and connects to the given loopback address only.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;
use tokio::sync::Semaphore;
use tokio::task::JoinSet;

use super::sender::CONNECT_TIMEOUT;

/// How one trickling or idle connection ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cut {
    /// Time from the connect to the server closing the connection; `None`: still open at the
    /// harness's limit (the server failed to cut it).
    pub after: Option<Duration>,
    /// Bytes the connection got to send.
    pub bytes_sent: u64,
}

/// Opens a connection and writes `frame` one byte every `interval` (nothing at all when
/// `frame` is empty) until the server closes it or `limit` passes.
pub async fn trickle(addr: SocketAddr, frame: Vec<u8>, interval: Duration, limit: Duration) -> Cut {
    let t0 = Instant::now();
    let Ok(Ok(s)) = tokio::time::timeout(CONNECT_TIMEOUT, TcpStream::connect(addr)).await else {
        return Cut {
            after: Some(Duration::ZERO),
            bytes_sent: 0,
        };
    };
    let _ = s.set_nodelay(true);
    let (mut rd, mut wr) = s.into_split();
    let mut sent = 0u64;
    let mut scratch = [0u8; 64];
    let deadline = tokio::time::Instant::now() + limit;
    let mut next = tokio::time::Instant::now();
    loop {
        tokio::select! {
            // The server never sends on an ingest connection: a read returns at its close.
            r = rd.read(&mut scratch) => {
                if matches!(r, Ok(0) | Err(_)) {
                    return Cut { after: Some(t0.elapsed()), bytes_sent: sent };
                }
            }
            _ = tokio::time::sleep_until(deadline) => {
                return Cut { after: None, bytes_sent: sent };
            }
            _ = tokio::time::sleep_until(next), if (sent as usize) < frame.len() => {
                if wr.write_all(&frame[sent as usize..sent as usize + 1]).await.is_err() {
                    return Cut { after: Some(t0.elapsed()), bytes_sent: sent };
                }
                sent += 1;
                next += interval;
            }
        }
    }
}

/// What a reconnect storm did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StormReport {
    pub attempts: u64,
    pub connected: u64,
    pub connect_failures: u64,
    /// Attempts that finished (connected or not) before the harness's limit.
    pub finished: u64,
    pub elapsed: Duration,
}

/// Makes `total` connections, at most `concurrency` at once. Connection `i` sends, by `i % 3`:
/// nothing; the first half of `frame`; `frame` whole — and closes at once.
pub async fn storm(
    addr: SocketAddr,
    total: usize,
    concurrency: usize,
    frame: Arc<Vec<u8>>,
    limit: Duration,
) -> StormReport {
    let t0 = Instant::now();
    let permits = Arc::new(Semaphore::new(concurrency.max(1)));
    let mut set = JoinSet::new();
    let mut spawned = 0u64;
    for i in 0..total {
        let Ok(permit) = permits.clone().acquire_owned().await else {
            break;
        };
        let frame = frame.clone();
        set.spawn(async move {
            let _permit = permit;
            let c = tokio::time::timeout(CONNECT_TIMEOUT, TcpStream::connect(addr)).await;
            let Ok(Ok(mut s)) = c else { return false };
            let part = match i % 3 {
                0 => &frame[..0],
                1 => &frame[..frame.len() / 2],
                _ => &frame[..],
            };
            let _ = tokio::time::timeout(CONNECT_TIMEOUT, s.write_all(part)).await;
            let _ = s.shutdown().await;
            true
        });
        spawned += 1;
        if t0.elapsed() > limit {
            break;
        }
    }
    let mut r = StormReport {
        attempts: spawned,
        ..StormReport::default()
    };
    let rest = limit.saturating_sub(t0.elapsed()) + CONNECT_TIMEOUT;
    let _ = tokio::time::timeout(rest, async {
        while let Some(res) = set.join_next().await {
            r.finished += 1;
            match res {
                Ok(true) => r.connected += 1,
                _ => r.connect_failures += 1,
            }
        }
    })
    .await;
    set.abort_all();
    r.elapsed = t0.elapsed();
    r
}
