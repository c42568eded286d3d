//! What the streamer's tests share: an in-memory connector and a native receiver.

use futures::StreamExt;
use protocol::native::{NativeCodec, NativeMessage};
use protocol::{DecodeError, Limits, Volume};
use tokio::io::DuplexStream;
use tokio::sync::mpsc;
use tokio::time::Instant;
use tokio_util::codec::FramedRead;

/// An in-memory connector: each connection's server side goes to the returned receiver.
pub fn pipes() -> (
    impl FnMut() -> std::future::Ready<std::io::Result<DuplexStream>>,
    mpsc::UnboundedReceiver<DuplexStream>,
) {
    let (tx, rx) = mpsc::unbounded_channel();
    let connect = move || {
        let (a, b) = tokio::io::duplex(1 << 20);
        let _ = tx.send(b);
        std::future::ready(Ok(a))
    };
    (connect, rx)
}

/// Reads every connection in turn with the native codec; returns (arrival time, volume) and the
/// decode errors.
pub async fn native_receiver(
    mut conns: mpsc::UnboundedReceiver<DuplexStream>,
) -> (Vec<(Instant, Volume)>, Vec<DecodeError>) {
    let mut got = Vec::new();
    let mut errors = Vec::new();
    while let Some(c) = conns.recv().await {
        let mut frames = FramedRead::new(c, NativeCodec::new(Limits::default()));
        // tokio-util's FramedRead yields one `None` after an error item; keep reading then.
        let mut after_error = false;
        loop {
            match frames.next().await {
                Some(Ok(NativeMessage::Volume(v))) => got.push((Instant::now(), v)),
                Some(Ok(_)) => {}
                Some(Err(e)) => {
                    if let Some(d) = e.decode_error() {
                        errors.push(d.clone());
                    }
                    if !e.is_recoverable() {
                        break;
                    }
                    after_error = true;
                    continue;
                }
                None if after_error => {}
                None => break,
            }
            after_error = false;
        }
    }
    (got, errors)
}
