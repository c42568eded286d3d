//! Shared helpers of the HTTP API, slow-client and browser tests: an in-process demo server
//! (server + HTTP + a paced heart-phantom feeder), a raw HTTP/1.1 client (raw, so tests can send
//! exactly the bytes they mean: path tricks, huge bodies, missing headers) with its JSON requests
//! and the checks of their answers, a WebSocket client that completes the handshake and then
//! never reads (the slow client), and a self-signed certificate in PEM files for the HTTPS tests.

#![allow(dead_code)]

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use rustls::pki_types::CertificateDer;
use server::ServerConfig;
use server::config::{BackendChoice, ImageFormat};
use server::http::{HttpConfig, TlsConfig};
use server::render::SyntheticRenderer;
use server::{Server, ServerHandle};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::task::JoinHandle;

/// Every wait in these tests is bounded by this.
pub const WAIT: Duration = Duration::from_secs(30);

/// Largest response a test reads (a snapshot of a small viewport is far below).
pub const MAX_RESPONSE_BYTES: usize = 64 << 20;

/// Where the demo's volumes come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Feed {
    /// Precomputed heart phases handed to the server in-process (`offer_volume`): cheap and
    /// exactly paced, for rate measurements.
    InProcess,
    /// `server demo`'s own source: the simulator's streamer sending the heart over loopback in
    /// the native format (`server::demo::DemoSource`); the volume is `dims[0]`³.
    Simulator,
}

/// How the demo renders.
#[derive(Debug, Clone, Copy)]
pub enum Renderer {
    /// The server's configured backend (`server demo`'s picture).
    Configured(BackendChoice),
    /// The synthetic cost-model renderer with `[a, b, c]` (deterministic frame time).
    Synthetic([f64; 3]),
}

#[derive(Debug, Clone)]
pub struct DemoOptions {
    pub renderer: Renderer,
    pub viewport: [u32; 2],
    pub publish_format: ImageFormat,
    pub jpeg_quality: u8,
    pub feed: Feed,
    pub stream: String,
    pub dims: [u32; 3],
    pub rate_hz: f64,
    /// Phases of the heart cycle generated up front and cycled (generation off the hot path).
    pub phases: usize,
    pub http: HttpConfig,
    /// HTTP address (port 0 picks one).
    pub http_listen: SocketAddr,
}

impl Default for DemoOptions {
    fn default() -> Self {
        DemoOptions {
            renderer: Renderer::Synthetic([0.0; 3]),
            feed: Feed::InProcess,
            dims: [48, 48, 48],
            viewport: [96, 96],
            rate_hz: 20.0,
            stream: "heart".into(),
            publish_format: ImageFormat::Jpeg,
            jpeg_quality: 85,
            http: HttpConfig::default(),
            http_listen: SocketAddr::from(([127, 0, 0, 1], 0)),
            phases: 12,
        }
    }
}

/// A running in-process demo. Dropping it shuts the server down.
#[derive(Debug)]
pub struct Demo {
    pub handle: ServerHandle,
    pub http: SocketAddr,
    pub ingest: SocketAddr,
    pub stream: String,
    server_task: Option<JoinHandle<()>>,
    http_task: Option<server::http::HttpTask>,
    feeder: Option<JoinHandle<()>>,
}

impl Drop for Demo {
    fn drop(&mut self) {
        self.handle.shutdown();
        for t in [self.server_task.take(), self.feeder.take()]
            .into_iter()
            .flatten()
        {
            t.abort();
        }
        if let Some(t) = self.http_task.take() {
            t.abort();
        }
    }
}

/// Heart-phantom volumes over one cardiac cycle.
pub fn heart_phases(dims: [u32; 3], phases: usize, stream: &str) -> Vec<protocol::Volume> {
    let mut spec = simulator::PhantomSpec::new(simulator::PhantomKind::Heart, dims);
    spec.stream = stream.to_owned();
    let period = 60.0 / spec.heart.heart_rate_bpm;
    let generator = simulator::Generator::new(&spec, 7);
    (0..phases.max(1))
        .map(|i| generator.generate(period * i as f64 / phases.max(1) as f64))
        .collect()
}

pub async fn start_demo(opts: DemoOptions) -> Demo {
    let mut config = ServerConfig {
        listen: SocketAddr::from(([127, 0, 0, 1], 0)),
        publish_format: opts.publish_format,
        jpeg_quality: opts.jpeg_quality,
        ..ServerConfig::default()
    };
    config.default_scene.viewport = opts.viewport;
    config.http_listen = opts.http_listen;
    let server = match opts.renderer {
        Renderer::Configured(b) => {
            config.backend = b;
            Server::start(config.clone()).expect("server starts")
        }
        Renderer::Synthetic(cost) => Server::start_with_renderer(
            config.clone(),
            Box::new(move || Ok(Box::new(SyntheticRenderer::new(cost)) as Box<_>)),
        )
        .expect("server starts"),
    };
    let handle = server.handle();
    let listener = TcpListener::bind(config.listen).await.expect("bind ingest");
    let ingest = listener.local_addr().expect("ingest addr");
    let server_task = tokio::spawn(async move {
        let _ = server.run(listener, std::future::pending()).await;
    });
    let (http, http_task) =
        server::http::spawn(handle.clone(), opts.http_listen, opts.http.clone())
            .await
            .expect("HTTP server starts");
    let feeder = match opts.feed {
        Feed::InProcess => {
            let volumes = Arc::new(heart_phases(opts.dims, opts.phases, &opts.stream));
            let handle = handle.clone();
            let cancel = handle.shutdown_token();
            let period = Duration::from_secs_f64(1.0 / opts.rate_hz);
            tokio::spawn(async move {
                let mut tick = tokio::time::interval(period);
                tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
                let t0 = Instant::now();
                for seq in 0u64.. {
                    tokio::select! {
                        _ = cancel.cancelled() => return,
                        _ = tick.tick() => {}
                    }
                    let mut v = volumes[seq as usize % volumes.len()].clone();
                    v.sequence = seq;
                    v.timestamp_us = t0.elapsed().as_micros() as u64;
                    handle.offer_volume(v, "demo-test");
                }
            })
        }
        Feed::Simulator => {
            assert_eq!(
                opts.stream,
                server::demo::DEMO_STREAM,
                "the simulator feed names its stream"
            );
            let source = server::demo::DemoSource {
                rate: opts.rate_hz,
                size: opts.dims[0],
                igtl: false,
                addr: ingest,
            };
            let stop = handle.shutdown_token();
            tokio::spawn(async move {
                let _ = source.run(stop).await;
            })
        }
    };
    let demo = Demo {
        handle,
        http,
        ingest,
        stream: opts.stream.clone(),
        server_task: Some(server_task),
        http_task: Some(http_task),
        feeder: Some(feeder),
    };
    // Ready once the stream has a frame (bounded).
    let t0 = Instant::now();
    while demo.handle.latest_frame(&demo.stream).is_none() {
        assert!(
            t0.elapsed() < WAIT,
            "demo produced no frame within {WAIT:?}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    demo
}

/// A parsed HTTP response.
#[derive(Debug, Clone)]
pub struct Response {
    pub status: u16,
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Response {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }

    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }

    pub fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {}", self.text()))
    }

    /// The `error` message of a JSON error body.
    pub fn error(&self) -> String {
        assert_eq!(
            self.header("content-type"),
            Some("application/json"),
            "error response is not JSON: {} {}",
            self.status,
            self.text()
        );
        self.json()["error"]
            .as_str()
            .unwrap_or_else(|| panic!("no \"error\" string in {}", self.text()))
            .to_owned()
    }
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

fn dechunk(mut body: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    while let Some(eol) = find(body, b"\r\n") {
        let size_text = String::from_utf8_lossy(&body[..eol]);
        let size = usize::from_str_radix(size_text.split(';').next().unwrap_or("0").trim(), 16)
            .unwrap_or(0);
        body = &body[eol + 2..];
        if size == 0 || body.len() < size {
            break;
        }
        out.extend_from_slice(&body[..size]);
        body = &body[(size + 2).min(body.len())..];
    }
    out
}

/// Parses a complete HTTP/1.1 response (head + body, connection closed by the server).
pub fn parse_response(raw: &[u8]) -> Response {
    let head_end = find(raw, b"\r\n\r\n").expect("response has a head");
    let head = String::from_utf8_lossy(&raw[..head_end]).into_owned();
    let mut lines = head.split("\r\n");
    let status_line = lines.next().unwrap_or_default();
    let status: u16 = status_line
        .split(' ')
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("bad status line {status_line:?}"));
    let headers: Vec<(String, String)> = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_owned(), v.trim().to_owned()))
        .collect();
    let mut body = raw[head_end + 4..].to_vec();
    let chunked = headers
        .iter()
        .any(|(k, v)| k.eq_ignore_ascii_case("transfer-encoding") && v.contains("chunked"));
    if chunked {
        body = dechunk(&body);
    }
    Response {
        status,
        headers,
        body,
    }
}

/// Sends `raw` request bytes and reads the response until the server closes (bounded).
pub async fn raw_request(addr: SocketAddr, raw: &[u8]) -> Response {
    let fut = async {
        let mut s = TcpStream::connect(addr).await.expect("connect");
        // The server may answer (413) and close before the whole body is written: a write
        // error then is expected; the response is what matters.
        let _ = s.write_all(raw).await;
        let mut out = Vec::new();
        let mut buf = vec![0u8; 64 * 1024];
        loop {
            match s.read(&mut buf).await {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    out.extend_from_slice(&buf[..n]);
                    assert!(out.len() <= MAX_RESPONSE_BYTES, "response too large");
                }
            }
        }
        out
    };
    let raw = tokio::time::timeout(WAIT, fut)
        .await
        .expect("response in time");
    parse_response(&raw)
}

/// One request with `Connection: close`.
pub async fn request(
    addr: SocketAddr,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &[u8],
) -> Response {
    let mut req = format!("{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n");
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    if !body.is_empty() || method == "PUT" || method == "POST" {
        req.push_str(&format!("Content-Length: {}\r\n", body.len()));
    }
    req.push_str("\r\n");
    let mut raw = req.into_bytes();
    raw.extend_from_slice(body);
    raw_request(addr, &raw).await
}

pub async fn get(addr: SocketAddr, path: &str) -> Response {
    request(addr, "GET", path, &[], b"").await
}

/// A JSON body sent with `method`, with `Authorization: Bearer <token>` where a token is given.
async fn send_json(
    addr: SocketAddr,
    method: &str,
    path: &str,
    body: &str,
    token: Option<&str>,
) -> Response {
    let auth = token.map(|t| format!("Bearer {t}"));
    let mut headers = vec![("Content-Type", "application/json")];
    if let Some(a) = &auth {
        headers.push(("Authorization", a.as_str()));
    }
    request(addr, method, path, &headers, body.as_bytes()).await
}

pub async fn put_json(addr: SocketAddr, path: &str, body: &str, token: Option<&str>) -> Response {
    send_json(addr, "PUT", path, body, token).await
}

pub async fn post_json(addr: SocketAddr, path: &str, body: &str, token: Option<&str>) -> Response {
    send_json(addr, "POST", path, body, token).await
}

/// The JSON body of a 200 response (asserts the status).
pub fn json_ok(r: Response) -> serde_json::Value {
    assert_eq!(r.status, 200, "{}", r.text());
    r.json()
}

/// Asserts a refusal: `status`, with a JSON error message containing `needle`.
pub fn refused(r: &Response, status: u16, needle: &str) {
    assert_eq!(r.status, status, "{}", r.text());
    let e = r.error();
    assert!(e.contains(needle), "{e:?} does not mention {needle:?}");
}

/// A WebSocket client that completes the upgrade and then never reads: the server's writes
/// fill the socket buffers and block that client's task, nothing else.
pub async fn slow_ws_client(addr: SocketAddr, path: &str) -> TcpStream {
    // Small receive buffer so it fills quickly (the kernel may round it up).
    let socket = tokio::net::TcpSocket::new_v4().expect("socket");
    socket.set_recv_buffer_size(16 * 1024).expect("SO_RCVBUF");
    let mut s = socket.connect(addr).await.expect("connect");
    let req = format!(
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
         Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
    );
    s.write_all(req.as_bytes()).await.expect("send upgrade");
    // Read just the 101 head, byte by byte (the frames after it stay unread).
    let mut head = Vec::new();
    let mut b = [0u8; 1];
    tokio::time::timeout(WAIT, async {
        while find(&head, b"\r\n\r\n").is_none() {
            let n = s.read(&mut b).await.expect("read upgrade");
            assert!(n == 1, "closed during upgrade");
            head.push(b[0]);
        }
    })
    .await
    .expect("upgrade in time");
    let head = String::from_utf8_lossy(&head);
    assert!(head.starts_with("HTTP/1.1 101"), "upgrade refused: {head}");
    s
}

/// Polls `f` until it returns `Some`, at most [`WAIT`].
pub async fn wait_for<T>(what: &str, f: impl FnMut() -> Option<T>) -> T {
    tests::wait_for(what, WAIT, f).await
}

/// A certificate for `localhost` and `127.0.0.1`, written as PEM files in a fresh folder.
pub struct CertFiles {
    pub dir: PathBuf,
    pub cert: PathBuf,
    pub key: PathBuf,
    pub der: CertificateDer<'static>,
}

impl Drop for CertFiles {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.dir);
    }
}

pub fn fresh_dir(what: &str) -> PathBuf {
    static N: AtomicU64 = AtomicU64::new(0);
    let dir = std::env::temp_dir().join(format!(
        "echo4d-{what}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).expect("temp dir");
    dir
}

/// A new self-signed certificate and key (PEM strings, DER of the certificate).
pub fn self_signed() -> (String, String, CertificateDer<'static>) {
    let c =
        rcgen::generate_simple_self_signed(vec!["localhost".to_owned(), "127.0.0.1".to_owned()])
            .expect("rcgen");
    (
        c.cert.pem(),
        c.signing_key.serialize_pem(),
        c.cert.der().clone(),
    )
}

impl CertFiles {
    pub fn new() -> CertFiles {
        let dir = fresh_dir("tls");
        let (cert_pem, key_pem, der) = self_signed();
        let f = CertFiles {
            cert: dir.join("cert.pem"),
            key: dir.join("key.pem"),
            dir,
            der,
        };
        f.write(&cert_pem, &key_pem);
        f
    }

    /// Replaces both files, each by a rename (as certificate tools do).
    pub fn write(&self, cert_pem: &str, key_pem: &str) {
        for (path, text) in [(&self.key, key_pem), (&self.cert, cert_pem)] {
            let tmp = path.with_extension("tmp");
            std::fs::write(&tmp, text).expect("write PEM");
            std::fs::rename(&tmp, path).expect("rename PEM");
        }
    }

    /// Writes a new certificate and key; returns the new certificate's DER.
    pub fn renew(&self) -> CertificateDer<'static> {
        let (c, k, der) = self_signed();
        self.write(&c, &k);
        der
    }

    pub fn config(&self, reload_poll_s: f64) -> TlsConfig {
        TlsConfig {
            cert: Some(self.cert.clone()),
            key: Some(self.key.clone()),
            reload_poll_s,
            ..TlsConfig::default()
        }
    }
}
