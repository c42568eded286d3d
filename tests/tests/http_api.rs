//! The dashboard's HTTP API over real sockets: every endpoint, bad input (4xx with a JSON
//! message and no change to the running scene), body limits, path tricks, the write token,
//! the Host check, `/metrics` parsing, the WebSocket feed, and that slow WebSocket clients do
//! not slow the render loop.

#[path = "../browser/support.rs"]
mod support;

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use futures::{SinkExt, StreamExt};
use server::config::ImageFormat;
use server::http::{HttpConfig, HttpError};
use support::{
    DemoOptions, Renderer, get, json_ok, put_json, refused, request, start_demo, wait_for,
};
use tokio_tungstenite::tungstenite::Message;

/// The tests of this file share two CPU cores; the slow-client test measures a rate, so run
/// them one at a time.
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

const TOKEN: &str = "test-token-0123456789";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_files_and_path_tricks() {
    let _g = SERIAL.lock().await;
    let demo = start_demo(DemoOptions::default()).await;
    let a = demo.http;

    let page = get(a, "/").await;
    assert_eq!(page.status, 200);
    assert_eq!(
        page.header("content-type"),
        Some("text/html; charset=utf-8")
    );
    assert!(
        page.header("content-security-policy")
            .is_some_and(|c| c.contains("default-src 'self'"))
    );
    let html = page.text();
    assert!(html.contains("vendor/uPlot.iife.min.js") && html.contains("app.js"));
    for (path, ctype, needle) in [
        ("/app.js", "text/javascript; charset=utf-8", "WebSocket"),
        (
            "/lights.js",
            "text/javascript; charset=utf-8",
            "echo4dHooks",
        ),
        ("/app.css", "text/css; charset=utf-8", "#image-wrap"),
        (
            "/vendor/uPlot.iife.min.js",
            "text/javascript; charset=utf-8",
            "uPlot",
        ),
        ("/vendor/uPlot.min.css", "text/css; charset=utf-8", ".uplot"),
        (
            "/vendor/uPlot.LICENSE",
            "text/plain; charset=utf-8",
            "MIT License",
        ),
    ] {
        let r = get(a, path).await;
        assert_eq!(r.status, 200, "{path}");
        assert_eq!(r.header("content-type"), Some(ctype), "{path}");
        assert!(r.text().contains(needle), "{path} lacks {needle:?}");
    }

    for path in [
        "/../Cargo.toml",
        "/%2e%2e/Cargo.toml",
        "/%2E%2E%2FCargo.toml",
        "/..%2f..%2fCargo.toml",
        "/vendor/../../Cargo.toml",
        "/vendor/..%2f..%2fserver%2fCargo.toml",
        "/vendor/%2e%2e/%2e%2e/Cargo.toml",
        "//etc/passwd",
        "/app.js/../../Cargo.toml",
        "/index.html",
        "/dashboard/app.js",
        "/vendor/",
        "/src/http/mod.rs",
    ] {
        let r = get(a, path).await;
        assert_eq!(r.status, 404, "{path}: {}", r.text());
        let msg = r.error();
        assert!(msg.contains("no such path"), "{path}: {msg}");
        let body = r.text();
        assert!(
            !body.contains("[package]") && !body.contains("[workspace]") && !body.contains("root:")
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn streams_status_options_decisions_frontier() {
    let _g = SERIAL.lock().await;
    let demo = start_demo(DemoOptions::default()).await;
    let a = demo.http;

    let r = get(a, "/api/streams").await;
    assert_eq!(r.status, 200);
    assert_eq!(r.header("cache-control"), Some("no-store"));
    let v = r.json();
    let list = v.as_array().expect("array");
    assert_eq!(list.len(), 1);
    let s = &list[0];
    assert_eq!(s["stream"], "heart");
    assert!(s["received"].as_u64().unwrap() >= 1);
    assert!(s["rendered"].as_u64().unwrap() >= 1);
    for key in [
        "skipped_stale",
        "rejected",
        "rejected_by_reason",
        "bytes",
        "volumes_per_s",
        "mb_per_s",
        "frame_time_s",
        "latency_s",
        "deadline_misses",
        "current",
        "predicted_s",
        "measured_s",
        "estimated_error_mad_covered",
        "frontier_error_mad_covered",
        "error_scale",
        "audit",
        "scene",
    ] {
        assert!(s.get(key).is_some(), "stream stats lack {key}");
    }
    assert!(s["frame_time_s"]["p95"].as_f64().unwrap() > 0.0);

    let st = get(a, "/api/status").await.json();
    assert!(st["frames_published"].as_u64().unwrap() >= 1);
    assert_eq!(st["streams"], 1);
    assert_eq!(st["http"]["token_required"], false);
    assert!(st["backend"].as_str().unwrap().contains("synthetic"));

    let o = get(a, "/api/options").await.json();
    let presets: Vec<&str> = o["presets"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|p| p.as_str())
        .collect();
    assert!(presets.contains(&"heart"), "{presets:?}");
    assert!(
        o["transfer_functions"]
            .as_array()
            .unwrap()
            .iter()
            .any(|t| t == "myocardium")
    );
    assert!(o["preset_defaults"]["heart"]["camera_azimuth_deg"].is_number());
    // The API's method names: snake_case, one per renderer method.
    let methods: Vec<&str> = o["methods"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|m| m.as_str())
        .collect();
    assert_eq!(methods.len(), renderer::Method::ALL.len());
    assert!(methods.contains(&"pi_scs") && methods.contains(&"raycast_phong"));
    assert_eq!(
        o["max_viewport_side"].as_u64(),
        Some(u64::from(renderer::scene::MAX_VIEWPORT))
    );

    let d = get(a, "/api/decisions?stream=heart&limit=5").await;
    assert_eq!(d.status, 200);
    let d = d.json();
    let d = d.as_array().unwrap();
    assert!(!d.is_empty() && d.len() <= 5);
    assert!(!d[0]["reason"].as_str().unwrap().is_empty());
    assert_eq!(get(a, "/api/decisions?limit=0").await.status, 400);
    assert_eq!(get(a, "/api/decisions?limit=abc").await.status, 400);
    let f = get(a, "/api/frontier?stream=heart").await;
    assert_eq!(f.status, 200);
    assert!(!f.json().as_array().unwrap().is_empty());

    let bad = get(a, "/api/streams/../status").await;
    assert_eq!(bad.status, 404);
    refused(
        &get(a, "/api/decisions?stream=nope").await,
        404,
        "unknown stream",
    );
    let unknown_param = get(a, "/api/scene?stream=heart&bogus=1").await;
    assert_eq!(unknown_param.status, 400);
    unknown_param.error();
    let wrong_method = request(a, "POST", "/api/streams", &[], b"{}").await;
    assert_eq!(wrong_method.status, 405);
    wrong_method.error();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn snapshots_png_and_exr() {
    let _g = SERIAL.lock().await;
    let demo = start_demo(DemoOptions {
        viewport: [80, 60],
        ..DemoOptions::default()
    })
    .await;
    let a = demo.http;
    for path in ["/api/snapshot.png?stream=heart", "/api/snapshot.png"] {
        let r = get(a, path).await;
        assert_eq!(r.status, 200, "{path}: {}", r.text());
        assert_eq!(r.header("content-type"), Some("image/png"));
        let img = image::load_from_memory(&r.body)
            .expect("PNG decodes")
            .to_rgb8();
        assert_eq!(img.dimensions(), (80, 60));
        // The heart is in the picture: not a blank frame.
        let max = img.pixels().map(|p| p.0[0]).max().unwrap_or(0);
        assert!(max > 40, "snapshot is dark (max {max})");
    }
    let exr = get(a, "/api/snapshot.exr?stream=heart").await;
    assert_eq!(exr.status, 200);
    assert_eq!(exr.header("content-type"), Some("image/x-exr"));
    assert_eq!(&exr.body[..4], &[0x76, 0x2f, 0x31, 0x01]);

    refused(
        &get(a, "/api/snapshot.png?stream=nope").await,
        404,
        "unknown stream",
    );
    let long = format!("/api/snapshot.exr?stream={}", "x".repeat(300));
    let r = get(a, &long).await;
    assert_eq!(r.status, 400);
    r.error();
}

/// The scene as the API and the handle report it.
async fn scene_now(a: SocketAddr) -> serde_json::Value {
    json_ok(get(a, "/api/scene?stream=heart").await)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn scene_updates_and_bad_input_change_nothing() {
    let _g = SERIAL.lock().await;
    let demo = start_demo(DemoOptions::default()).await;
    let a = demo.http;
    let before = scene_now(a).await;
    assert_eq!(before["preset"], "heart");

    // Fix a method the stream's frontier offers, other than the one running now.
    let running = demo
        .handle
        .latest_frame("heart")
        .unwrap()
        .meta
        .settings
        .method;
    let running = running.snake_name();
    let frontier = get(a, "/api/frontier?stream=heart").await.json();
    let fixed = frontier
        .as_array()
        .unwrap()
        .iter()
        .filter_map(|p| p["method"].as_str())
        .find(|m| *m != running)
        .unwrap_or(running)
        .to_owned();
    // A good update: every knob at once.
    let good = format!(
        r#"{{"preset":"shell","light_dir":[0,0,2],"camera_azimuth_deg":90,
        "camera_elevation_deg":-30,"transfer_function":"soft","method":{{"mode":"fixed","method":"{fixed}"}},
        "latency_budget_s":0.25,"max_error_mad_covered":0.5}}"#
    );
    let s = json_ok(put_json(a, "/api/scene?stream=heart", &good, None).await);
    assert_eq!(s["light_dir"], serde_json::json!([0.0, 0.0, 1.0]));
    assert_eq!(s["preset"], "shell");
    assert_eq!(
        s["method"],
        serde_json::json!({"mode":"fixed","method":fixed})
    );
    let now = scene_now(a).await;
    assert_eq!(now, s);
    let h = demo.handle.scene("heart").unwrap();
    assert_eq!(h.camera_azimuth_deg, Some(90.0));
    assert_eq!(h.camera_elevation_deg, Some(-30.0));
    assert_eq!(h.transfer_function.as_deref(), Some("soft"));
    assert_eq!(h.latency_budget_s, 0.25);
    assert_eq!(h.max_error_mad_covered, Some(0.5));
    // The render loop picks the fixed method up.
    wait_for("a frame rendered with the fixed method", || {
        demo.handle
            .latest_frame("heart")
            .filter(|f| f.meta.settings.method.snake_name() == fixed)
    })
    .await;
    // Back to automatic and no accuracy bound.
    let r = put_json(
        a,
        "/api/scene?stream=heart",
        r#"{"method":{"mode":"auto"},"max_error_mad_covered":null}"#,
        None,
    )
    .await;
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(
        demo.handle.scene("heart").unwrap().max_error_mad_covered,
        None
    );
    // Several lights and chromatic extinction; the stream reports its pipeline.
    let r = put_json(
        a,
        "/api/scene?stream=heart",
        r#"{"lights":[{"direction":[0,3,4]},{"direction":[0,0,-1],"intensity":0.5}],"extinction":[0.4,0.8,1]}"#,
        None,
    )
    .await;
    let s = json_ok(r);
    assert_eq!(
        s["lights"][0]["direction"],
        serde_json::json!([0.0, 0.6, 0.8])
    );
    assert_eq!(s["lights"][1]["intensity"], 0.5);
    assert_eq!(s["extinction"], serde_json::json!([0.4, 0.8, 1.0]));
    assert_eq!(demo.handle.scene("heart").unwrap().lights.unwrap().len(), 2);
    let streams = get(a, "/api/streams").await.json();
    assert!(
        streams[0].as_object().unwrap().contains_key("pipeline"),
        "{streams}"
    );
    let r = put_json(
        a,
        "/api/scene?stream=heart",
        r#"{"lights":null,"extinction":null}"#,
        None,
    )
    .await;
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(demo.handle.scene("heart").unwrap().lights, None);

    let reference = scene_now(a).await;
    let cases: &[(&str, u16, &str)] = &[
        (
            r#"{"preset":"no-such-preset"}"#,
            422,
            "unknown scene preset",
        ),
        (
            r#"{"transfer_function":"rainbow"}"#,
            422,
            "unknown transfer-function preset",
        ),
        (
            r#"{"camera_elevation_deg":120}"#,
            422,
            "camera_elevation_deg",
        ),
        (r#"{"camera_azimuth_deg":1e9}"#, 422, "camera_azimuth_deg"),
        (r#"{"latency_budget_s":-1}"#, 422, "latency budget"),
        (r#"{"latency_budget_s":100}"#, 422, "latency budget"),
        (r#"{"latency_budget_s":0}"#, 422, "latency budget"),
        (
            r#"{"max_error_mad_covered":5}"#,
            422,
            "max_error_mad_covered",
        ),
        (
            r#"{"max_error_mad_covered":0}"#,
            422,
            "max_error_mad_covered",
        ),
        // The all-pixel bound of before is refused by name.
        (r#"{"max_error_mad":0.02}"#, 400, "max_error_mad"),
        (r#"{"light_dir":[0,0,0]}"#, 422, "light_dir"),
        (r#"{"lights":[{},{},{},{},{}]}"#, 422, "lights"),
        (r#"{"lights":[{"direction":[0,0,0]}]}"#, 422, "lights"),
        (r#"{"extinction":[-1,1,1]}"#, 422, "extinction"),
        (
            r#"{"lights":[{"intensty":1}]}"#,
            400,
            "invalid scene update",
        ),
        (r#"{"viewport":[0,64]}"#, 422, "viewport"),
        (r#"{"viewport":[64,100000]}"#, 422, "viewport"),
        (
            r#"{"method":{"mode":"fixed","method":"magic"}}"#,
            400,
            "invalid scene update",
        ),
        (r#"{"light_dir":[1,2]}"#, 400, "invalid scene update"),
        (
            r#"{"latency_budget_s":"fast"}"#,
            400,
            "invalid scene update",
        ),
        (r#"{"bogus_field":1}"#, 400, "invalid scene update"),
        (r#"not json"#, 400, "invalid scene update"),
        (r#""#, 400, "invalid scene update"),
        // A valid field next to an invalid one: nothing of it is applied.
        (
            r#"{"light_dir":[1,0,0],"preset":"nope"}"#,
            422,
            "unknown scene preset",
        ),
        (
            r#"{"camera_azimuth_deg":10,"latency_budget_s":99}"#,
            422,
            "latency budget",
        ),
    ];
    for (body, status, needle) in cases {
        let r = put_json(a, "/api/scene?stream=heart", body, None).await;
        assert_eq!(r.status, *status, "{body}: {}", r.text());
        let msg = r.error();
        assert!(
            msg.contains(needle),
            "{body}: message {msg:?} lacks {needle:?}"
        );
        assert_eq!(scene_now(a).await, reference, "{body} changed the scene");
    }

    // Wrong content type, unknown stream, wrong method.
    let r = request(
        a,
        "PUT",
        "/api/scene?stream=heart",
        &[("Content-Type", "text/plain")],
        br#"{"preset":"heart"}"#,
    )
    .await;
    assert_eq!(r.status, 415);
    r.error();
    let r = put_json(a, "/api/scene?stream=nope", r#"{"preset":"heart"}"#, None).await;
    refused(&r, 404, "unknown stream");
    let r = request(a, "DELETE", "/api/scene?stream=heart", &[], b"").await;
    assert_eq!(r.status, 405);
    r.error();

    // A huge body (1 MiB, limit 64 KiB) is refused with 413 before it is parsed.
    let huge = format!(r#"{{"preset":"{}"}}"#, "x".repeat(1 << 20));
    let r = put_json(a, "/api/scene?stream=heart", &huge, None).await;
    refused(&r, 413, "limit");
    // Also when the client does not announce the length (chunked).
    let mut raw = format!(
        "PUT /api/scene?stream=heart HTTP/1.1\r\nHost: {a}\r\nConnection: close\r\n\
         Content-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n"
    )
    .into_bytes();
    for _ in 0..20 {
        raw.extend_from_slice(format!("{:x}\r\n", 8192).as_bytes());
        raw.extend_from_slice(&[b' '; 8192]);
        raw.extend_from_slice(b"\r\n");
    }
    raw.extend_from_slice(b"0\r\n\r\n");
    let r = support::raw_request(a, &raw).await;
    assert_eq!(r.status, 413, "{}", r.text());
    r.error();
    assert_eq!(scene_now(a).await, reference);

    let st = get(a, "/api/status").await.json();
    assert!(st["http"]["scene_updates_refused_total"].as_u64().unwrap() >= cases.len() as u64);
    assert_eq!(st["http"]["scene_updates_total"], 4);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn write_token_and_host_check() {
    let _g = SERIAL.lock().await;
    // Non-loopback without a token: refused at start.
    let any: SocketAddr = "0.0.0.0:0".parse().unwrap();
    let e = server::http::bind(any, &HttpConfig::default())
        .await
        .unwrap_err();
    assert!(matches!(e, HttpError::TokenRequired(_)), "{e}");
    assert!(e.to_string().contains("ECHO4D_TOKEN"));

    // Non-loopback with a token (over plain HTTP, said so): writes need it, reads do not.
    let demo = start_demo(DemoOptions {
        http_listen: any,
        http: HttpConfig {
            token: Some(TOKEN.into()),
            insecure_http: true,
            ..HttpConfig::default()
        },
        ..DemoOptions::default()
    })
    .await;
    let a = SocketAddr::from(([127, 0, 0, 1], demo.http.port()));
    let before = scene_now(a).await;
    let body = r#"{"camera_azimuth_deg":123}"#;
    let r = put_json(a, "/api/scene?stream=heart", body, None).await;
    assert_eq!(r.status, 401);
    assert_eq!(r.header("www-authenticate"), Some("Bearer"));
    assert!(r.error().contains("token"));
    let r = put_json(
        a,
        "/api/scene?stream=heart",
        body,
        Some("wrong-token-0123456789"),
    )
    .await;
    assert_eq!(r.status, 401);
    r.error();
    let r = request(
        a,
        "PUT",
        "/api/scene?stream=heart",
        &[
            ("Authorization", &format!("Basic {TOKEN}")),
            ("Content-Type", "application/json"),
        ],
        body.as_bytes(),
    )
    .await;
    assert_eq!(r.status, 401);
    assert_eq!(
        scene_now(a).await,
        before,
        "an unauthorised write changed the scene"
    );
    // No Host check off loopback (the token protects writes there).
    let r = request(
        a,
        "GET",
        "/api/status",
        &[("Host", "echo.example:8080")],
        b"",
    )
    .await;
    assert_eq!(r.status, 200);
    assert_eq!(r.json()["http"]["token_required"], true);
    assert_eq!(r.json()["http"]["unauthorized_total"], 3);
    let r = put_json(a, "/api/scene?stream=heart", body, Some(TOKEN)).await;
    assert_eq!(r.status, 200, "{}", r.text());
    assert_eq!(
        demo.handle.scene("heart").unwrap().camera_azimuth_deg,
        Some(123.0)
    );
    drop(demo);

    // Loopback: a page on another host name (DNS rebinding) is refused, localhost names pass.
    let demo = start_demo(DemoOptions::default()).await;
    let a = demo.http;
    for host in ["evil.example", "evil.example:8080", "10.1.2.3"] {
        // A raw request: the helpers send their own Host header.
        let raw = format!("GET /api/status HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n");
        let r = support::raw_request(a, raw.as_bytes()).await;
        assert_eq!(r.status, 403, "{host}");
        assert!(r.error().contains("Host"));
    }
    for host in ["localhost:8080", "127.0.0.1", "[::1]:9"] {
        let raw = format!("GET /api/status HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n");
        let r = support::raw_request(a, raw.as_bytes()).await;
        assert_eq!(r.status, 200, "{host}");
    }
    // Loopback without a token: writes are open.
    let r = put_json(a, "/api/scene?stream=heart", body, None).await;
    assert_eq!(r.status, 200, "{}", r.text());
}

/// Parses the exposition: returns (family → type, samples as (name, labels, value)).
type Sample = (String, Vec<(String, String)>, f64);

fn parse_metrics(text: &str) -> (std::collections::HashMap<String, String>, Vec<Sample>) {
    let mut types = std::collections::HashMap::new();
    let mut helps = std::collections::HashSet::new();
    let mut samples = Vec::new();
    let valid_name = |n: &str| {
        !n.is_empty()
            && n.chars().enumerate().all(|(i, c)| {
                c.is_ascii_alphabetic() || c == '_' || c == ':' || (i > 0 && c.is_ascii_digit())
            })
    };
    for line in text.lines() {
        if let Some(rest) = line.strip_prefix("# HELP ") {
            let (name, help) = rest.split_once(' ').expect("HELP has text");
            assert!(valid_name(name) && !help.is_empty(), "{line}");
            assert!(helps.insert(name.to_owned()), "HELP twice: {line}");
            continue;
        }
        if let Some(rest) = line.strip_prefix("# TYPE ") {
            let (name, kind) = rest.split_once(' ').expect("TYPE has a kind");
            assert!(valid_name(name), "{line}");
            assert!(
                ["counter", "gauge", "summary", "histogram", "untyped"].contains(&kind),
                "{line}"
            );
            assert!(
                types.insert(name.to_owned(), kind.to_owned()).is_none(),
                "TYPE twice: {line}"
            );
            continue;
        }
        assert!(
            !line.starts_with('#') && !line.is_empty(),
            "unexpected line {line:?}"
        );
        let (name, labels, value) = match line.find('{') {
            Some(i) => {
                let end = line.rfind('}').expect("labels close");
                let mut labels = Vec::new();
                let mut rest = &line[i + 1..end];
                while !rest.is_empty() {
                    let (k, r) = rest.split_once("=\"").expect("label has =\"");
                    // Value up to the next unescaped quote.
                    let mut v = String::new();
                    let mut chars = r.char_indices();
                    let mut close = None;
                    while let Some((j, c)) = chars.next() {
                        match c {
                            '\\' => {
                                let (_, e) = chars.next().expect("escape");
                                v.push(match e {
                                    'n' => '\n',
                                    o => o,
                                });
                            }
                            '"' => {
                                close = Some(j);
                                break;
                            }
                            o => v.push(o),
                        }
                    }
                    let j = close.expect("label value closes");
                    assert!(valid_name(k), "{line}");
                    labels.push((k.to_owned(), v));
                    rest = r[j + 1..].strip_prefix(',').unwrap_or(&r[j + 1..]);
                }
                (&line[..i], labels, line[end + 1..].trim())
            }
            None => {
                let (n, v) = line.split_once(' ').expect("name value");
                (n, Vec::new(), v.trim())
            }
        };
        assert!(valid_name(name), "{line}");
        let value: f64 = match value {
            "NaN" => f64::NAN,
            "+Inf" => f64::INFINITY,
            "-Inf" => f64::NEG_INFINITY,
            v => v
                .parse()
                .unwrap_or_else(|_| panic!("bad value in {line:?}")),
        };
        assert!(types.contains_key(name), "sample before its TYPE: {line}");
        samples.push((name.to_owned(), labels, value));
    }
    (types, samples)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_parse_as_prometheus_text() {
    let _g = SERIAL.lock().await;
    let demo = start_demo(DemoOptions::default()).await;
    let a = demo.http;
    // Make sure some frames are counted.
    wait_for("3 frames", || {
        demo.handle.stream("heart").filter(|s| s.rendered >= 3)
    })
    .await;
    let r = get(a, "/metrics").await;
    assert_eq!(r.status, 200);
    assert!(
        r.header("content-type")
            .unwrap()
            .starts_with("text/plain; version=0.0.4")
    );
    let (types, samples) = parse_metrics(&r.text());
    let value = |name: &str, labels: &[(&str, &str)]| {
        samples
            .iter()
            .find(|(n, l, _)| {
                n == name
                    && labels
                        .iter()
                        .all(|(k, v)| l.iter().any(|(a, b)| a == k && b == v))
            })
            .map(|s| s.2)
            .unwrap_or_else(|| panic!("no sample {name} {labels:?}"))
    };
    assert_eq!(types["echo4d_volumes_rendered_total"], "counter");
    assert_eq!(types["echo4d_deadline_seconds"], "gauge");
    assert!(value("echo4d_volumes_rendered_total", &[("stream", "heart")]) >= 3.0);
    assert!(value("echo4d_volumes_received_total", &[("stream", "heart")]) >= 3.0);
    assert!(
        value(
            "echo4d_frame_time_seconds",
            &[("stream", "heart"), ("quantile", "0.95")]
        ) > 0.0
    );
    assert!(value("echo4d_slice_distance_voxels", &[("stream", "heart")]) > 0.0);
    assert_eq!(value("echo4d_method", &[("stream", "heart")]), 1.0);
    assert!(value("echo4d_frames_published_total", &[]) >= 3.0);
    assert!(value("echo4d_uptime_seconds", &[]) > 0.0);
    let received = value("echo4d_volumes_received_total", &[("stream", "heart")]);
    let rendered = value("echo4d_volumes_rendered_total", &[("stream", "heart")]);
    assert!(received >= rendered);

    // A label value that needs escaping round-trips.
    let text = server::http::metrics::escape_label("a\"b\\c\nd");
    let (_, s) = parse_metrics(&format!("# TYPE x gauge\nx{{l=\"{text}\"}} 1\n"));
    assert_eq!(s[0].1[0].1, "a\"b\\c\nd");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_feed_carries_frames_and_statistics() {
    let _g = SERIAL.lock().await;
    let demo = start_demo(DemoOptions {
        publish_format: ImageFormat::Png,
        ..DemoOptions::default()
    })
    .await;
    let a = demo.http;
    let no_upgrade = get(a, "/ws").await;
    assert!(
        (400..500).contains(&no_upgrade.status),
        "{}",
        no_upgrade.status
    );
    no_upgrade.error();

    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{a}/ws?stream=heart"))
        .await
        .expect("ws connects");
    let mut hello = false;
    let mut frames = 0;
    let mut stats = 0;
    let mut awaiting_image: Option<serde_json::Value> = None;
    let t0 = Instant::now();
    while frames < 3 || stats < 2 {
        assert!(
            t0.elapsed() < support::WAIT,
            "feed too slow: {frames} frames, {stats} stats"
        );
        let msg = tokio::time::timeout(support::WAIT, ws.next())
            .await
            .expect("message in time")
            .expect("stream open")
            .expect("valid message");
        match msg {
            Message::Text(t) => {
                let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
                assert!(
                    awaiting_image.is_none(),
                    "frame JSON not followed by its image"
                );
                match v["type"].as_str().unwrap() {
                    "hello" => {
                        hello = true;
                        assert_eq!(v["stream"], "heart");
                        assert!(v["options"]["presets"].is_array());
                    }
                    "frame" => {
                        assert_eq!(v["meta"]["stream"], "heart");
                        assert_eq!(v["mime"], "image/png");
                        awaiting_image = Some(v);
                    }
                    "stats" => {
                        stats += 1;
                        assert_eq!(v["stream"], "heart");
                        assert_eq!(v["streams"][0]["stream"], "heart");
                        assert!(v["status"]["http"]["ws_clients"].as_u64().unwrap() >= 1);
                        assert!(v["decisions"].is_array());
                    }
                    other => panic!("unexpected message type {other}"),
                }
            }
            Message::Binary(b) => {
                let meta = awaiting_image.take().expect("image after its frame JSON");
                assert_eq!(b.len() as u64, meta["bytes"].as_u64().unwrap());
                let img = image::load_from_memory(&b)
                    .expect("frame decodes")
                    .to_rgb8();
                assert_eq!(img.width() as u64, meta["meta"]["width"].as_u64().unwrap());
                frames += 1;
            }
            _ => {}
        }
    }
    assert!(hello, "no hello first");
    // Selecting an unknown stream stops the frames but not the statistics: two statistics
    // messages for it (one stats interval apart at least) and no frame but the one that may
    // have been in flight when the command arrived.
    ws.send(Message::Text(r#"{"select":"other"}"#.into()))
        .await
        .unwrap();
    let t1 = Instant::now();
    let mut stats_after = 0;
    let mut images_after = 0;
    while stats_after < 2 {
        assert!(
            t1.elapsed() < support::WAIT,
            "no statistics for the selected stream"
        );
        if let Ok(Some(Ok(m))) = tokio::time::timeout(Duration::from_millis(200), ws.next()).await {
            match m {
                Message::Text(t)
                    if t.as_str().contains("\"type\":\"stats\"")
                        && t.as_str().contains("\"stream\":\"other\"") =>
                {
                    stats_after += 1;
                }
                Message::Binary(_) => images_after += 1,
                _ => {}
            }
        }
    }
    assert!(images_after <= 1, "{images_after} images after deselecting");

    // A second stream appears; selecting it brings its frames.
    let second = support::heart_phases([32, 32, 32], 2, "second");
    let handle = demo.handle.clone();
    let offer = tokio::spawn(async move {
        for seq in 0..200u64 {
            let mut v = second[seq as usize % second.len()].clone();
            v.sequence = seq;
            handle.offer_volume(v, "test");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    });
    wait_for("the second stream", || demo.handle.scene("second")).await;
    ws.send(Message::Text(r#"{"select":"second"}"#.into()))
        .await
        .unwrap();
    let got = tokio::time::timeout(support::WAIT, async {
        loop {
            if let Some(Ok(Message::Text(t))) = ws.next().await
                && t.as_str().contains("\"type\":\"frame\"")
            {
                let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
                if v["meta"]["stream"] == "second" {
                    return v;
                }
            }
        }
    })
    .await
    .expect("a frame of the selected stream");
    assert_eq!(got["meta"]["width"], 96);
    let streams = get(a, "/api/streams").await.json();
    assert_eq!(streams.as_array().unwrap().len(), 2);
    offer.abort();
    drop(ws);

    // The client limit: with max 1 client, a second upgrade gets 503.
    drop(demo);
    let demo = start_demo(DemoOptions {
        http: HttpConfig {
            max_ws_clients: 1,
            ..HttpConfig::default()
        },
        ..DemoOptions::default()
    })
    .await;
    let url = format!("ws://{}/ws", demo.http);
    let (_first, _) = tokio_tungstenite::connect_async(&url)
        .await
        .expect("first client");
    let second = tokio_tungstenite::connect_async(&url).await;
    match second {
        Err(tokio_tungstenite::tungstenite::Error::Http(r)) => assert_eq!(r.status().as_u16(), 503),
        other => panic!("second client not refused: {:?}", other.map(|_| ())),
    }
}

/// Frames the WebSocket clients skipped because they lagged.
async fn skipped(a: SocketAddr) -> u64 {
    get(a, "/api/status").await.json()["http"]["ws_frames_skipped_total"]
        .as_u64()
        .unwrap_or(0)
}

/// Frames rendered for the demo stream so far.
fn rendered(demo: &support::Demo) -> u64 {
    demo.handle.stream("heart").map_or(0, |s| s.rendered)
}

/// Waits (bounded by [`support::WAIT`]) until the render loop has rendered `frames` more frames;
/// returns the rate it did so at, for the log.
async fn render_on(demo: &support::Demo, frames: u64, what: &str) -> f64 {
    let n0 = rendered(demo);
    let t0 = Instant::now();
    while rendered(demo) < n0 + frames {
        assert!(
            t0.elapsed() < support::WAIT,
            "the render loop stopped {what}: {} of {frames} frames in {:?}",
            rendered(demo) - n0,
            support::WAIT
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    frames as f64 / t0.elapsed().as_secs_f64()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_websocket_clients_do_not_slow_the_render_loop() {
    let _g = SERIAL.lock().await;
    // A saturated render loop: volumes arrive at 200/s and a frame takes ≥ 25 ms. Large frames
    // (JPEG at quality 100) so a client that does not read fills its socket buffers within
    // seconds; a send timeout longer than the test so the slow clients stay connected
    // throughout. Everything below is counted frames with a deadline, never a rate.
    const FRAMES: u64 = 40;
    let demo = start_demo(DemoOptions {
        renderer: Renderer::Synthetic([0.025, 0.0, 0.0]),
        viewport: [256, 256],
        rate_hz: 200.0,
        publish_format: ImageFormat::Jpeg,
        jpeg_quality: 100,
        http: HttpConfig {
            ws_send_timeout: Duration::from_secs(120),
            ..HttpConfig::default()
        },
        ..DemoOptions::default()
    })
    .await;
    let a = demo.http;
    let alone = render_on(&demo, FRAMES, "with no client").await;

    // Slow clients: they read nothing at first (their socket buffers fill and their server-side
    // sends block), then, when told, trickle 32 KiB every 100 ms (a fraction of the frames'
    // byte rate, so they fall behind and skip).
    const SLOW_CLIENTS: usize = 4;
    let (trickle_tx, trickle_rx) = tokio::sync::watch::channel(false);
    let mut slow = Vec::new();
    for _ in 0..SLOW_CLIENTS {
        let mut s = support::slow_ws_client(a, "/ws?stream=heart").await;
        let mut go = trickle_rx.clone();
        slow.push(tokio::spawn(async move {
            use tokio::io::AsyncReadExt;
            if go.wait_for(|g| *g).await.is_err() {
                return;
            }
            let mut buf = vec![0u8; 32 * 1024];
            loop {
                match s.read(&mut buf).await {
                    Ok(0) | Err(_) => return,
                    Ok(_) => tokio::time::sleep(Duration::from_millis(100)).await,
                }
            }
        }));
    }
    let sent = |v: serde_json::Value| v["http"]["ws_frames_sent_total"].as_u64().unwrap_or(0);
    // Wait until all of them are stalled: no frame reaches them while frames are rendered.
    let t0 = Instant::now();
    let mut last = sent(get(a, "/api/status").await.json());
    loop {
        render_on(&demo, 5, "while the clients' buffers filled").await;
        let now = sent(get(a, "/api/status").await.json());
        if now == last {
            break;
        }
        last = now;
        assert!(
            t0.elapsed() < support::WAIT,
            "slow clients' buffers never filled"
        );
    }
    let frame_bytes = demo
        .handle
        .latest_frame("heart")
        .map_or(0, |f| f.image.len());
    println!(
        "slow clients stalled after {:.1} s, {last} frames of ~{frame_bytes} bytes buffered for them",
        t0.elapsed().as_secs_f64()
    );
    // While they read nothing (their sends are blocked), the loop renders on.
    let sent0 = sent(get(a, "/api/status").await.json());
    let rendered0 = rendered(&demo);
    let stalled = render_on(&demo, FRAMES, "with stalled clients").await;
    let sent_stalled = sent(get(a, "/api/status").await.json()) - sent0;
    let rendered_stalled = rendered(&demo) - rendered0;
    // Proof that they were stalled: they did not get the frames rendered meanwhile.
    assert!(
        sent_stalled < rendered_stalled,
        "clients were not stalled: {sent_stalled} frames sent to them, {rendered_stalled} rendered"
    );
    // Then while they trickle: their receivers lag and skip frames, and the loop renders on.
    trickle_tx.send_replace(true);
    let t0 = Instant::now();
    loop {
        let s = skipped(a).await;
        if s >= 10 {
            break;
        }
        assert!(
            t0.elapsed() < support::WAIT,
            "slow clients never lagged ({s} skipped)"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    let trickling = render_on(&demo, FRAMES, "with trickling clients").await;
    let skipped_total = skipped(a).await;
    // The slow clients were connected all along (not simply dropped).
    let st = get(a, "/api/status").await.json();
    assert_eq!(
        st["http"]["ws_clients"].as_u64().unwrap(),
        SLOW_CLIENTS as u64
    );
    for t in slow {
        t.abort();
    }
    println!(
        "render rate (for the log; the load of the machine moves it): {alone:.1}/s alone, \
         {stalled:.1}/s with {SLOW_CLIENTS} stalled WebSocket clients ({sent_stalled} frames \
         reached them of {rendered_stalled} rendered), {trickling:.1}/s while they trickle; \
         frames the slow clients skipped: {skipped_total}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn stalled_client_is_dropped_after_the_send_timeout_and_big_messages_close() {
    let _g = SERIAL.lock().await;
    let demo = start_demo(DemoOptions {
        viewport: [256, 256],
        rate_hz: 100.0,
        publish_format: ImageFormat::Png,
        http: HttpConfig {
            ws_send_timeout: Duration::from_secs(1),
            ..HttpConfig::default()
        },
        ..DemoOptions::default()
    })
    .await;
    let a = demo.http;

    // A client message over the incoming limit (4 KiB) closes that connection.
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{a}/ws"))
        .await
        .expect("ws connects");
    let big = format!(r#"{{"select":"{}"}}"#, "x".repeat(8 * 1024));
    ws.send(Message::Text(big.into())).await.expect("send");
    let closed = tokio::time::timeout(support::WAIT, async {
        loop {
            match ws.next().await {
                None | Some(Err(_)) | Some(Ok(Message::Close(_))) => return true,
                Some(Ok(_)) => {}
            }
        }
    })
    .await
    .expect("closed in time");
    assert!(closed);

    // A client that stops reading is dropped once one send blocks for longer than 1 s.
    let stalled = support::slow_ws_client(a, "/ws").await;
    let status = |v: serde_json::Value, k: &str| v["http"][k].as_u64().unwrap_or(0);
    let t0 = Instant::now();
    loop {
        let st = get(a, "/api/status").await.json();
        if status(st.clone(), "ws_send_timeouts_total") >= 1 && status(st, "ws_clients") == 0 {
            break;
        }
        assert!(t0.elapsed() < support::WAIT, "stalled client never dropped");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    println!(
        "stalled client dropped after {:.1} s",
        t0.elapsed().as_secs_f64()
    );
    drop(stalled);
}
