//! What the streamer's tests share: an in-memory connector, a native receiver, and an
//! OpenIGTLink server with one client.
#![allow(dead_code)] // each test binary uses part of it

use bytes::BytesMut;
use futures::StreamExt;
use protocol::igtl::{self, HeaderVersion, IgtlCodec, Message};
use protocol::native::{NativeCodec, NativeMessage};
use protocol::{DecodeError, Limits, Volume};
use simulator::stream::{ServeReport, StreamConfig, StreamError, run_igtl_server};
use tokio::io::DuplexStream;
use tokio::net::tcp::{OwnedReadHalf, OwnedWriteHalf};
use tokio::sync::{mpsc, oneshot};
use tokio::task::JoinHandle;
use tokio::time::Instant;
use tokio_util::codec::FramedRead;

/// An OpenIGTLink server (as PlusServer is) of `config` on a loopback port, with one client
/// connected: the client's message reader and write half, the server's stop signal and task.
pub async fn igtl_session(
    config: StreamConfig,
) -> (
    FramedRead<OwnedReadHalf, IgtlCodec>,
    OwnedWriteHalf,
    oneshot::Sender<()>,
    JoinHandle<Result<ServeReport, StreamError>>,
) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (stop, stop_rx) = oneshot::channel::<()>();
    let server = tokio::spawn(run_igtl_server(listener, config, async {
        let _ = stop_rx.await;
    }));
    let sock = tokio::net::TcpStream::connect(addr).await.unwrap();
    let (rd, wr) = sock.into_split();
    (FramedRead::new(rd, IgtlCodec::default()), wr, stop, server)
}

/// `m` as a client (device "client") sends it.
pub fn client_message(m: Message) -> BytesMut {
    let mut b = BytesMut::new();
    igtl::encode(&m, "client", 0, HeaderVersion::V1, &mut b).unwrap();
    b
}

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
