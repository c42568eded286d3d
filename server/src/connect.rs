//! `connect` mode: the server as an OpenIGTLink *client* of an image server (PLUS serves data
//! this way). It asks for a stream with STT_IMAGE, or polls with GET_IMAGE, feeds the images into
//! the same latest-wins slots as the listener does, and reconnects with exponential backoff when
//! the connection fails or goes silent.

use std::time::{Duration, Instant};

use bytes::BytesMut;
use protocol::igtl::{self, HeaderVersion, Message};
use serde::{Deserialize, Serialize};
use tokio::io::AsyncWriteExt;
use tokio::net::TcpStream;
use tokio_util::sync::CancellationToken;

use crate::handle::ServerHandle;
use crate::ingest::{Flow, IgtlIngest, Inbox, IngestError};
use crate::state::Shared;

/// How to ask the image server for images.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RequestMode {
    /// STT_IMAGE once; the server pushes images (STP_IMAGE on the way out).
    Stream,
    /// GET_IMAGE every `interval_s` seconds.
    Poll { interval_s: f64 },
}

/// Longest reconnect delay, connect timeout or poll interval (seconds): an hour.
pub const MAX_WAIT_S: f64 = 3600.0;

/// Shortest poll interval (seconds): a GET_IMAGE a millisecond.
pub const MIN_POLL_INTERVAL_S: f64 = 0.001;

/// Options of `server connect`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConnectOptions {
    /// `HOST:PORT` of the OpenIGTLink image server.
    pub addr: String,
    /// Device name put in the requests (PLUS selects the channel by it; empty asks for any).
    pub device: String,
    pub mode: RequestMode,
    /// First reconnect delay; doubled after every failed attempt up to `backoff_max_s`.
    pub backoff_min_s: f64,
    pub backoff_max_s: f64,
    /// Time allowed for the TCP connect.
    pub connect_timeout_s: f64,
}

impl Default for ConnectOptions {
    fn default() -> Self {
        ConnectOptions {
            addr: format!("127.0.0.1:{}", igtl::DEFAULT_PORT),
            device: String::new(),
            mode: RequestMode::Stream,
            backoff_min_s: 0.5,
            backoff_max_s: 10.0,
            connect_timeout_s: 5.0,
        }
    }
}

fn request(msg: Message, device: &str) -> BytesMut {
    let mut b = BytesMut::new();
    // Requests have empty bodies: encoding cannot fail for a device name that fits, and a
    // name that does not fit was refused when the options were parsed.
    if let Err(e) = igtl::encode(&msg, device, 0, HeaderVersion::V1, &mut b) {
        tracing::warn!(error = %e, "cannot encode request");
    }
    b
}

/// Checks the options before the first attempt.
pub fn validate(opts: &ConnectOptions) -> Result<(), String> {
    if opts.device.len() > igtl::DEVICE_LEN {
        return Err(format!(
            "device name {:?} is longer than OpenIGTLink's {} bytes",
            opts.device,
            igtl::DEVICE_LEN
        ));
    }
    let ok = |v: f64| v.is_finite() && v > 0.0 && v <= MAX_WAIT_S;
    if !ok(opts.backoff_min_s) || !ok(opts.backoff_max_s) || opts.backoff_min_s > opts.backoff_max_s
    {
        return Err(format!(
            "backoff must satisfy 0 < min ≤ max ≤ {MAX_WAIT_S} s"
        ));
    }
    if !ok(opts.connect_timeout_s) {
        return Err(format!("connect timeout must be in (0, {MAX_WAIT_S}] s"));
    }
    if let RequestMode::Poll { interval_s } = opts.mode
        && !(interval_s.is_finite() && (MIN_POLL_INTERVAL_S..=MAX_WAIT_S).contains(&interval_s))
    {
        return Err(format!(
            "poll interval must be in [{MIN_POLL_INTERVAL_S}, {MAX_WAIT_S}] s"
        ));
    }
    Ok(())
}

/// Runs the client until `cancel` fires. Returns the number of images received.
pub async fn run_client(
    handle: ServerHandle,
    opts: ConnectOptions,
    cancel: CancellationToken,
) -> u64 {
    let mut backoff = opts.backoff_min_s;
    let mut total = 0;
    loop {
        if cancel.is_cancelled() {
            return total;
        }
        let t0 = Instant::now();
        let result = session(&handle, &opts, &cancel).await;
        let (images, err) = match result {
            Ok(n) => (n, None),
            Err((n, e)) => (n, Some(e)),
        };
        total += images;
        if cancel.is_cancelled() {
            return total;
        }
        match err {
            Some(e) => {
                tracing::warn!(addr = %opts.addr, error = %e, images, "connection to image server lost")
            }
            None => tracing::info!(addr = %opts.addr, images, "image server closed the connection"),
        }
        // A session that delivered images and lasted resets the backoff.
        if images > 0 && t0.elapsed() > Duration::from_secs_f64(opts.backoff_max_s) {
            backoff = opts.backoff_min_s;
        }
        tracing::info!(delay_s = backoff, "reconnecting");
        tokio::select! {
            _ = tokio::time::sleep(Duration::from_secs_f64(backoff)) => {}
            _ = cancel.cancelled() => return total,
        }
        backoff = if images > 0 {
            opts.backoff_min_s
        } else {
            (backoff * 2.0).min(opts.backoff_max_s)
        };
    }
}

/// One connection: connect, request, read until it fails or `cancel`.
async fn session(
    handle: &ServerHandle,
    opts: &ConnectOptions,
    cancel: &CancellationToken,
) -> Result<u64, (u64, IngestError)> {
    let shared = handle.shared.clone();
    let connect = tokio::time::timeout(
        Duration::from_secs_f64(opts.connect_timeout_s),
        TcpStream::connect(&opts.addr),
    );
    let mut socket = tokio::select! {
        r = connect => match r {
            Ok(Ok(s)) => s,
            Ok(Err(e)) => return Err((0, e.into())),
            Err(_) => return Err((0, IngestError::Io(std::io::Error::new(
                std::io::ErrorKind::TimedOut, "connect timed out")))),
        },
        _ = cancel.cancelled() => return Ok(0),
    };
    let _ = socket.set_nodelay(true);
    tracing::info!(addr = %opts.addr, mode = ?opts.mode, "connected to image server");
    shared.connections.opened();
    let r = read_loop(&mut socket, &shared, opts, cancel).await;
    shared.connections.closed();
    r
}

async fn read_loop(
    socket: &mut TcpStream,
    shared: &Shared,
    opts: &ConnectOptions,
    cancel: &CancellationToken,
) -> Result<u64, (u64, IngestError)> {
    let cfg = &shared.config;
    let mut st = IgtlIngest::new(cfg.limits, opts.addr.clone());
    let first = match opts.mode {
        RequestMode::Stream => Message::StartImage,
        RequestMode::Poll { .. } => Message::GetImage,
    };
    if let Err(e) = socket.write_all(&request(first, &opts.device)).await {
        return Err((0, e.into()));
    }
    let poll = match opts.mode {
        RequestMode::Poll { interval_s } => Some(Duration::from_secs_f64(interval_s)),
        RequestMode::Stream => None,
    };
    let mut next_poll = poll.map(|p| tokio::time::Instant::now() + p);
    let mut inbox = Inbox::new();
    loop {
        // A shutdown while a message waited for memory ends in the select below.
        match inbox.process(&mut st, shared, cancel).await {
            Ok(Flow::NeedBytes | Flow::Shutdown) => {}
            Ok(Flow::Bye) => return Ok(st.images),
            Err(e) => return Err((st.images, e)),
        }
        let poll_at =
            next_poll.unwrap_or_else(|| tokio::time::Instant::now() + Duration::from_secs(3600));
        tokio::select! {
            r = inbox.read(socket, cfg) => match r {
                Ok(true) => {}
                Ok(false) => return Ok(st.images),
                Err(e) => return Err((st.images, e)),
            },
            _ = tokio::time::sleep_until(poll_at), if next_poll.is_some() => {
                if let Err(e) = socket.write_all(&request(Message::GetImage, &opts.device)).await {
                    return Err((st.images, e.into()));
                }
                next_poll = poll.map(|p| tokio::time::Instant::now() + p);
            }
            _ = cancel.cancelled() => {
                if opts.mode == RequestMode::Stream {
                    let stop = request(Message::StopImage, &opts.device);
                    let _ = tokio::time::timeout(Duration::from_millis(500), socket.write_all(&stop)).await;
                }
                return Ok(st.images);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn options_out_of_range_are_refused_and_the_limits_accepted() {
        validate(&ConnectOptions::default()).unwrap();
        let at_limits = ConnectOptions {
            backoff_min_s: MAX_WAIT_S,
            backoff_max_s: MAX_WAIT_S,
            connect_timeout_s: MAX_WAIT_S,
            mode: RequestMode::Poll {
                interval_s: MIN_POLL_INTERVAL_S,
            },
            device: "d".repeat(igtl::DEVICE_LEN),
            ..ConnectOptions::default()
        };
        validate(&at_limits).unwrap();
        let bad: [fn(&mut ConnectOptions); 8] = [
            |o| o.backoff_min_s = 0.0,
            |o| o.backoff_max_s = MAX_WAIT_S * 2.0,
            |o| (o.backoff_min_s, o.backoff_max_s) = (5.0, 1.0),
            |o| o.connect_timeout_s = f64::NAN,
            |o| o.connect_timeout_s = MAX_WAIT_S + 1.0,
            |o| {
                o.mode = RequestMode::Poll {
                    interval_s: MIN_POLL_INTERVAL_S / 2.0,
                }
            },
            |o| {
                o.mode = RequestMode::Poll {
                    interval_s: MAX_WAIT_S + 1.0,
                }
            },
            |o| o.device = "d".repeat(igtl::DEVICE_LEN + 1),
        ];
        for change in bad {
            let mut o = ConnectOptions::default();
            change(&mut o);
            assert!(validate(&o).is_err(), "{o:?}");
        }
    }
}
