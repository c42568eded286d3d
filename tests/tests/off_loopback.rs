//! Off loopback, safely, over loopback sockets only: the dashboard over HTTPS and WSS with a
//! certificate made here (rcgen), certificate reloads (changed files, SIGHUP) while a WebSocket
//! stays connected, plain HTTP to the HTTPS port refused, bad certificate files refused at start
//! naming the flag; foreign origins refused for state changes and WebSocket upgrades (and
//! counted); the ingest allow-list (an address outside it closed at accept, counted; a stream
//! outside a sender's prefix dropped, counted); the memory budget (never exceeded, a message
//! larger than it refused while the connection goes on, waits and refusals in `/metrics`).
//!
//! Every socket is on 127.0.0.0/8; `127.0.0.2` stands for a second machine.

#[path = "../browser/support.rs"]
mod support;

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures::StreamExt;
use protocol::{Volume, Voxels, WireFormat};
use rustls::pki_types::{CertificateDer, ServerName};
use server::ServerConfig;
use server::budget::BudgetSetting;
use server::http::{HttpConfig, HttpError, TlsConfig};
use simulator::stream::client::encode_volume;
use support::{CertFiles, DemoOptions, Response, WAIT, parse_response, start_demo, wait_for};
use tests::TestServer;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpSocket, TcpStream};
use tokio_rustls::TlsConnector;
use tokio_rustls::client::TlsStream;
use tokio_tungstenite::tungstenite::Message;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;

/// A TLS client that trusts exactly `trusted` (and any other certificate when `trusted` is
/// empty, to see which certificate the server presents).
fn connector(trusted: &[&CertificateDer<'static>]) -> TlsConnector {
    let mut roots = rustls::RootCertStore::empty();
    for c in trusted {
        roots.add((*c).clone()).expect("root");
    }
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .expect("versions")
        .with_root_certificates(roots)
        .with_no_client_auth();
    TlsConnector::from(Arc::new(config))
}

async fn tls_connect(addr: SocketAddr, c: &TlsConnector) -> TlsStream<TcpStream> {
    let tcp = TcpStream::connect(addr).await.expect("connect");
    let name = ServerName::try_from("localhost").expect("name");
    tokio::time::timeout(WAIT, c.connect(name, tcp))
        .await
        .expect("handshake in time")
        .expect("handshake")
}

/// The certificate the server presents now, if `c` trusts it.
async fn presented(addr: SocketAddr, c: &TlsConnector) -> Option<Vec<u8>> {
    let tcp = TcpStream::connect(addr).await.ok()?;
    let s = c
        .connect(ServerName::try_from("localhost").ok()?, tcp)
        .await
        .ok()?;
    let certs = s.get_ref().1.peer_certificates()?;
    certs.first().map(|d| d.to_vec())
}

/// One HTTPS request (`Connection: close`), read to the end.
async fn https(
    addr: SocketAddr,
    c: &TlsConnector,
    method: &str,
    path: &str,
    headers: &[(&str, &str)],
    body: &str,
) -> Response {
    let mut s = tls_connect(addr, c).await;
    let mut req = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\nContent-Length: {}\r\n",
        body.len()
    );
    for (k, v) in headers {
        req.push_str(&format!("{k}: {v}\r\n"));
    }
    req.push_str("\r\n");
    req.push_str(body);
    s.write_all(req.as_bytes()).await.expect("send");
    let mut raw = Vec::new();
    tokio::time::timeout(WAIT, async {
        // A TLS peer may close without close_notify after the response: what was read counts.
        let _ = s.read_to_end(&mut raw).await;
    })
    .await
    .expect("response in time");
    parse_response(&raw)
}

/// The value of an unlabelled sample (or of the sample with these labels) in `/metrics`.
fn metric(text: &str, name_and_labels: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(name_and_labels)?.strip_prefix(' '))
        .and_then(|v| v.trim().parse().ok())
}

fn tls_demo(files: &CertFiles, reload_poll_s: f64) -> DemoOptions {
    DemoOptions {
        http: HttpConfig {
            tls: Some(files.config(reload_poll_s)),
            ..HttpConfig::default()
        },
        ..DemoOptions::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn https_and_wss_round_trips_origins_and_plain_http_refused() {
    let files = CertFiles::new();
    let demo = start_demo(tls_demo(&files, 0.0)).await;
    let a = demo.http;
    let trust = connector(&[&files.der]);

    let st = https(a, &trust, "GET", "/api/status", &[], "").await;
    assert_eq!(st.status, 200, "{}", st.text());
    assert_eq!(st.json()["http"]["tls"], true);
    let page = https(a, &trust, "GET", "/", &[], "").await;
    assert_eq!(page.status, 200);
    assert!(page.text().contains("app.js"));

    // A write from the page's own origin passes; from another origin it is refused, counted.
    let own = format!("https://{a}");
    let json = ("Content-Type", "application/json");
    let ok = https(
        a,
        &trust,
        "PUT",
        "/api/scene",
        &[json, ("Origin", &own)],
        r#"{"camera_azimuth_deg": 33}"#,
    )
    .await;
    assert_eq!(ok.status, 200, "{}", ok.text());
    for evil in [
        "http://evil.example",
        &format!("http://{a}"),
        "null",
        "https://127.0.0.1:1",
    ] {
        let r = https(
            a,
            &trust,
            "PUT",
            "/api/scene",
            &[json, ("Origin", evil)],
            r#"{"camera_azimuth_deg": 99}"#,
        )
        .await;
        assert_eq!(r.status, 403, "{evil}: {}", r.text());
        assert!(r.error().contains("cross-origin"), "{}", r.text());
    }
    let scene = https(a, &trust, "GET", "/api/scene", &[], "").await.json();
    assert_eq!(
        scene["camera_azimuth_deg"], 33.0,
        "a refused write changed nothing"
    );
    // CORS stays closed: a preflight gets no Access-Control-Allow-* header.
    let pre = https(
        a,
        &trust,
        "OPTIONS",
        "/api/scene",
        &[
            ("Origin", "http://evil.example"),
            ("Access-Control-Request-Method", "PUT"),
        ],
        "",
    )
    .await;
    assert!(
        pre.headers
            .iter()
            .all(|(k, _)| !k.to_ascii_lowercase().starts_with("access-control-")),
        "{:?}",
        pre.headers
    );

    // WSS: hello, then a frame; a foreign origin's upgrade is refused.
    let stream = tls_connect(a, &trust).await;
    let req = format!("wss://localhost:{}/ws", a.port())
        .into_client_request()
        .expect("request");
    let (mut ws, resp) = tokio_tungstenite::client_async(req, stream)
        .await
        .expect("WSS handshake");
    assert_eq!(resp.status(), 101);
    let mut saw_hello = false;
    let mut saw_image = false;
    tokio::time::timeout(WAIT, async {
        while let Some(Ok(m)) = ws.next().await {
            match m {
                Message::Text(t) if t.contains("\"type\":\"hello\"") => saw_hello = true,
                Message::Binary(b) if !b.is_empty() => {
                    saw_image = true;
                    break;
                }
                _ => {}
            }
        }
    })
    .await
    .expect("a frame over WSS");
    assert!(saw_hello && saw_image);
    let mut req = format!("wss://localhost:{}/ws", a.port())
        .into_client_request()
        .unwrap();
    req.headers_mut()
        .insert("Origin", "https://evil.example".parse().unwrap());
    let refused = tokio_tungstenite::client_async(req, tls_connect(a, &trust).await).await;
    match refused {
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => assert_eq!(r.status(), 403),
        other => panic!("foreign-origin WebSocket not refused: {other:?}"),
    }

    // Plain HTTP to the HTTPS port gets no HTTP answer; the failed handshake is counted.
    let plain = tokio::time::timeout(WAIT, async {
        let mut s = TcpStream::connect(a).await.unwrap();
        s.write_all(format!("GET /api/status HTTP/1.1\r\nHost: {a}\r\n\r\n").as_bytes())
            .await
            .unwrap();
        let mut out = Vec::new();
        let _ = s.read_to_end(&mut out).await;
        out
    })
    .await
    .expect("the server closes a plain-HTTP connection");
    assert!(!plain.starts_with(b"HTTP/1.1 200"), "plain HTTP was served");
    // A client that does not trust the certificate does not connect.
    let untrusted = connector(&[]);
    let tcp = TcpStream::connect(a).await.unwrap();
    assert!(
        untrusted
            .connect(ServerName::try_from("localhost").unwrap(), tcp)
            .await
            .is_err()
    );

    let m = https(a, &trust, "GET", "/metrics", &[], "").await.text();
    assert_eq!(metric(&m, "echo4d_http_tls"), Some(1.0));
    assert!(
        metric(&m, "echo4d_http_origin_refused_total") >= Some(5.0),
        "{m}"
    );
    assert!(metric(&m, "echo4d_http_tls_handshakes_total") >= Some(6.0));
    assert!(metric(&m, "echo4d_http_tls_handshake_failures_total") >= Some(2.0));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn certificates_reload_on_change_and_on_sighup_while_streams_go_on() {
    let files = CertFiles::new();
    let demo = start_demo(tls_demo(&files, 0.1)).await;
    let a = demo.http;
    let first = files.der.to_vec();
    // A client trusting only the certificate expected completes the handshake once it is served.
    assert_eq!(
        presented(a, &connector(&[&files.der])).await.as_deref(),
        Some(&first[..])
    );

    // A WebSocket open across the reloads keeps receiving frames.
    let stream = tls_connect(a, &connector(&[&files.der])).await;
    let req = format!("wss://localhost:{}/ws", a.port())
        .into_client_request()
        .unwrap();
    let (mut ws, _) = tokio_tungstenite::client_async(req, stream).await.unwrap();

    // Changed files: new handshakes get the new certificate.
    let second = files.renew();
    let trust2 = connector(&[&second]);
    let want = second.to_vec();
    let t0 = Instant::now();
    while presented(a, &trust2).await.as_deref() != Some(&want[..]) {
        assert!(t0.elapsed() < WAIT, "the new certificate was never served");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    let rendered_at_reload = demo.handle.status().frames_published;

    // A broken key file: the reload fails (counted), the certificate in use stays.
    std::fs::write(&files.key, "not a key").unwrap();
    let t0 = Instant::now();
    loop {
        let text = https(a, &trust2, "GET", "/metrics", &[], "").await.text();
        if metric(&text, "echo4d_http_tls_reload_failures_total") >= Some(1.0) {
            assert!(metric(&text, "echo4d_http_tls_reloads_total") >= Some(1.0));
            break;
        }
        assert!(t0.elapsed() < WAIT, "no failed reload counted:\n{text}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    assert_eq!(presented(a, &trust2).await.as_deref(), Some(&want[..]));

    // A second server that reloads on SIGHUP only: a file change alone changes nothing, SIGHUP
    // loads the new pair. (The first server's watcher, which has run since its reloads above,
    // holds the process's SIGHUP handler, so the signal cannot end the test process.)
    let hup_files = CertFiles::new();
    let hup = start_demo(tls_demo(&hup_files, 0.0)).await;
    let h = hup.http;
    let old = hup_files.der.clone();
    assert!(presented(h, &connector(&[&old])).await.is_some());
    let third = hup_files.renew();
    tokio::time::sleep(Duration::from_millis(300)).await;
    assert!(
        presented(h, &connector(&[&old])).await.is_some(),
        "reloaded without SIGHUP although tls.reload_poll_s = 0"
    );
    let trust3 = connector(&[&third]);
    let want3 = third.to_vec();
    let t0 = Instant::now();
    // Sent until it is seen: the watcher task may not have registered on the first one.
    while presented(h, &trust3).await.as_deref() != Some(&want3[..]) {
        assert!(
            t0.elapsed() < WAIT,
            "SIGHUP did not load the new certificate"
        );
        let status = std::process::Command::new("kill")
            .args(["-HUP", &std::process::id().to_string()])
            .status()
            .expect("kill runs");
        assert!(status.success());
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    drop(hup);

    // The WebSocket opened before the reloads still gets frames, and the render loop went on.
    let mut images = 0;
    tokio::time::timeout(WAIT, async {
        while let Some(Ok(m)) = ws.next().await {
            if matches!(m, Message::Binary(_)) {
                images += 1;
                if images >= 3 {
                    break;
                }
            }
        }
    })
    .await
    .expect("frames after the reloads on the old connection");
    assert!(demo.handle.status().frames_published > rendered_at_reload);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_certificate_files_and_clear_tokens_are_refused_at_start() {
    let files = CertFiles::new();
    let demo = start_demo(DemoOptions::default()).await;
    let handle = demo.handle.clone();
    let lo = SocketAddr::from(([127, 0, 0, 1], 0));
    let spawn = |tls: TlsConfig| {
        let handle = handle.clone();
        async move {
            server::http::spawn(
                handle,
                lo,
                HttpConfig {
                    tls: Some(tls),
                    ..HttpConfig::default()
                },
            )
            .await
            .map(|_| ())
        }
    };
    let missing = files.dir.join("missing.pem");
    let other = CertFiles::new();
    let garbage = files.dir.join("garbage.pem");
    std::fs::write(&garbage, "-----BEGIN NOTHING-----\nzz\n").unwrap();
    for (cert, key, says) in [
        (&files.cert, &missing, "--tls-key"),
        (&missing, &files.key, "--tls-cert"),
        (&files.cert, &other.key, "does not belong"),
        (&garbage, &files.key, "--tls-cert"),
        (&files.cert, &garbage, "--tls-key"),
    ] {
        let e = spawn(TlsConfig {
            cert: Some(cert.clone()),
            key: Some(key.clone()),
            ..TlsConfig::default()
        })
        .await
        .unwrap_err();
        let text = e.to_string();
        assert!(matches!(e, HttpError::Tls(_)), "{text}");
        assert!(text.contains(says), "{text}");
    }
    // A token off loopback needs TLS or --insecure-http (checked before anything is bound).
    let open = SocketAddr::from(([0, 0, 0, 0], 0));
    let token = HttpConfig {
        token: Some("0123456789abcdef".into()),
        ..HttpConfig::default()
    };
    let e = server::http::spawn(handle.clone(), open, token.clone())
        .await
        .map(|_| ())
        .unwrap_err();
    assert!(matches!(e, HttpError::InsecureHttp(_)), "{e}");
}

/// A native-format connection from `source` (an address on 127.0.0.0/8) to `to`.
async fn connect_from(source: [u8; 4], to: SocketAddr) -> TcpStream {
    let s = TcpSocket::new_v4().expect("socket");
    s.bind(SocketAddr::from((source, 0))).expect("bind source");
    s.connect(to).await.expect("connect")
}

fn volume(stream: &str, dims: [u32; 3], seq: u64) -> Volume {
    let n = dims.iter().map(|&d| d as usize).product();
    let mut v = Volume::new(dims, Voxels::U8(vec![(seq % 200) as u8 + 20; n])).unwrap();
    v.stream = stream.to_owned();
    v.sequence = seq;
    v.timestamp_us = 1_000_000 + seq * 40_000;
    v
}

fn frame(format: WireFormat, stream: &str, dims: [u32; 3], seq: u64) -> Vec<u8> {
    encode_volume(format, stream, &volume(stream, dims, seq)).expect("encode")
}

/// Whether the server closed `s` (reads end of stream or an error within the wait).
async fn closed_by_server(s: &mut TcpStream) -> bool {
    let mut b = [0u8; 16];
    matches!(
        tokio::time::timeout(WAIT, s.read(&mut b)).await,
        Ok(Ok(0) | Err(_))
    )
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ingest_allow_list_admits_by_address_and_binds_streams_to_senders() {
    let mut cfg = ServerConfig::default();
    cfg.access.ingest_allow = Some(vec![
        "127.0.0.2/32=cart-".parse().unwrap(),
        "127.0.0.3/32".parse().unwrap(),
    ]);
    let srv = TestServer::synthetic(cfg, [0.0; 3]).await.expect("server");
    let dims = [8, 8, 8];

    // 127.0.0.1 is outside the list: closed at accept, counted, nothing received.
    let mut outside = connect_from([127, 0, 0, 1], srv.addr).await;
    let _ = outside
        .write_all(&frame(WireFormat::Native, "cart-x", dims, 0))
        .await;
    assert!(closed_by_server(&mut outside).await);
    let st = wait_for("the refusal to be counted", || {
        let st = srv.handle.status();
        (st.connections_closed.not_allowed >= 1).then_some(st)
    })
    .await;
    assert_eq!(st.streams, 0);

    // 127.0.0.2 may send streams named cart-…: those stream, others are dropped and counted,
    // on the same connection, in both wire formats.
    let mut cart = connect_from([127, 0, 0, 2], srv.addr).await;
    for seq in 0..3 {
        cart.write_all(&frame(WireFormat::Native, "cart-1", dims, seq))
            .await
            .unwrap();
        cart.write_all(&frame(WireFormat::Native, "lab-1", dims, seq))
            .await
            .unwrap();
    }
    let mut cart_igtl = connect_from([127, 0, 0, 2], srv.addr).await;
    for seq in 0..2 {
        cart_igtl
            .write_all(&frame(WireFormat::OpenIgtLink, "cart-2", dims, seq))
            .await
            .unwrap();
        cart_igtl
            .write_all(&frame(WireFormat::OpenIgtLink, "lab-2", dims, seq))
            .await
            .unwrap();
    }
    // 127.0.0.3 may send any stream.
    let mut lab = connect_from([127, 0, 0, 3], srv.addr).await;
    lab.write_all(&frame(WireFormat::Native, "lab-9", dims, 0))
        .await
        .unwrap();
    tests::settled(&srv.handle, "cart-1", 3, WAIT).await;
    tests::settled(&srv.handle, "cart-2", 2, WAIT).await;
    tests::settled(&srv.handle, "lab-9", 1, WAIT).await;
    let st = wait_for("the refused streams to be counted", || {
        let st = srv.handle.status();
        (st.unattributed_rejects.get("stream_not_allowed") == Some(&5)).then_some(st)
    })
    .await;
    let names: Vec<String> = srv.handle.streams().into_iter().map(|s| s.stream).collect();
    assert_eq!(
        names,
        ["cart-1", "cart-2", "lab-9"],
        "no slot for a refused stream"
    );
    assert_eq!(st.connections_closed.not_allowed, 1);
    for s in srv.handle.streams() {
        assert_eq!(s.rejected, 0, "{s:?}");
    }
    drop((cart, cart_igtl, lab));
    assert!(srv.stop().await);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn memory_budget_is_never_exceeded_and_refusals_keep_the_connection() {
    let budget: u64 = 24 << 20;
    let mut cfg = ServerConfig::default();
    cfg.memory.budget = BudgetSetting::Bytes(budget);
    cfg.memory.wait_s = 1.0;
    // Slow frames, so big volumes stay held in their slots while others arrive.
    let srv = TestServer::synthetic(cfg, [0.05, 0.0, 0.0])
        .await
        .expect("server");
    let big = [256, 256, 64]; // 4 MiB u8: a message needs 8 MiB (its buffer and its voxels).
    let senders = 6;
    let per_sender = 3;
    let mut tasks = Vec::new();
    for k in 0..senders {
        let addr = srv.addr;
        tasks.push(tokio::spawn(async move {
            let mut s = TcpStream::connect(addr).await.unwrap();
            let name = format!("big-{k}");
            s.write_all(&frame(WireFormat::Native, &name, [8, 8, 8], 0))
                .await
                .unwrap();
            for seq in 1..=per_sender {
                s.write_all(&frame(WireFormat::Native, &name, big, seq))
                    .await
                    .unwrap();
            }
            // Larger than the whole budget: refused at once, dropped as it arrives; a small
            // volume after it on the same connection still arrives.
            s.write_all(&frame(WireFormat::Native, &name, [512, 256, 128], 99))
                .await
                .unwrap();
            s.write_all(&frame(WireFormat::Native, &name, [8, 8, 8], 100))
                .await
                .unwrap();
            s
        }));
    }
    let mut conns = Vec::new();
    for t in tasks {
        conns.push(t.await.unwrap());
    }
    let mut counted = 0;
    for k in 0..senders {
        let name = format!("big-{k}");
        let s = wait_for("the last small volume of each sender", || {
            srv.handle
                .stream(&name)
                .filter(|s| s.last_sequence == Some(100) && s.pending == 0 && s.in_flight == 0)
        })
        .await;
        counted += s.received;
    }
    // Every message is accounted for: received (rendered, skipped or refused against its
    // stream) or refused before its stream existed.
    let st = srv.handle.status();
    let unattributed = st
        .unattributed_rejects
        .get("memory_budget")
        .copied()
        .unwrap_or(0);
    assert_eq!(counted + unattributed, (per_sender + 3) * senders as u64);
    let m = st.memory;
    assert!(m.peak_bytes <= budget, "{m:?}");
    assert!(
        m.peak_bytes >= 16 << 20,
        "the budget was never under pressure: {m:?}"
    );
    assert_eq!(
        m.refused_total.get("larger_than_budget"),
        Some(&(senders as u64)),
        "{m:?}"
    );
    assert!(m.waits_total >= 1, "{m:?}");
    drop(conns);
    let (_, drained) = tests::drain(&srv.handle, Duration::from_millis(200), WAIT).await;
    assert!(drained);
    // Ingest gives everything back; what the cine rings keep stays within their share.
    let m = srv.handle.status().memory;
    assert_eq!(
        m.used_bytes - m.review_bytes,
        0,
        "memory not given back: {m:?}"
    );
    assert!(
        m.review_bytes as f64 <= m.budget_bytes as f64 * server::budget::REVIEW_SHARE,
        "{m:?}"
    );

    // /metrics shows the budget, its use and its refusals.
    let text = server::http::metrics::render(
        &srv.handle.status(),
        &srv.handle.streams(),
        &server::http::HttpCounters::default().snapshot(false, false),
    );
    assert_eq!(
        metric(&text, "echo4d_memory_budget_bytes"),
        Some(budget as f64)
    );
    assert_eq!(
        metric(&text, "echo4d_memory_used_bytes{use=\"volumes\"}"),
        Some(0.0)
    );
    assert!(metric(&text, "echo4d_memory_used_bytes{use=\"review\"}").is_some());
    assert!(
        metric(
            &text,
            "echo4d_memory_refused_total{reason=\"larger_than_budget\"}"
        ) >= Some(6.0)
    );
    assert!(metric(&text, "echo4d_memory_peak_bytes") <= Some(budget as f64));
    assert!(srv.stop().await);
}
