//! The dashboard in real headless Chromium (Debian's `chromium` + `chromium-driver`), driven
//! over WebDriver: the live image changes, the charts fill, the light sliders and a drag on the
//! image change the server's scene, the connection badge recovers when the server restarts.
//! A screenshot is kept in `target/test-artifacts/dashboard.png`. The same page over HTTPS (a
//! certificate made in the test, which Chromium is told to accept): live over WSS, and its
//! writes pass the origin check.
//!
//! Without Chromium or chromedriver the test prints why and passes, except under `CI=true`,
//! where it fails. Set `ECHO4D_DOCS_SCREENSHOT=PATH` to also write the screenshot to PATH (how
//! `server/docs/dashboard.png` is made).

#[path = "../browser/support.rs"]
mod support;
#[path = "../browser/webdriver.rs"]
mod webdriver;

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use serde_json::Value;
use server::scene::SceneRequest;
use support::{DemoOptions, WAIT, start_demo};
use webdriver::{
    CONN, FRAMES, IMAGE_HASH, browser_tools, js, keep_screenshot, server_demo_options, session,
    start_driver, wait_js,
};

/// Defines `set(id, v)` for the scripts after it: sets an input's value as a user would, with
/// its `input` and `change` events.
const SET_INPUT: &str = r#"
const set = (id, v) => {
    const el = document.getElementById(id);
    el.value = String(v);
    el.dispatchEvent(new Event('input', { bubbles: true }));
    el.dispatchEvent(new Event('change', { bubbles: true }));
};
"#;

fn points(id: &str) -> String {
    format!("return Number(document.getElementById('{id}').dataset.points)")
}

/// The page's light-direction convention (azimuth about +y from +z towards +x, elevation
/// towards +y).
fn light_dir(az_deg: f32, el_deg: f32) -> [f32; 3] {
    let (a, e) = (az_deg.to_radians(), el_deg.to_radians());
    [e.cos() * a.sin(), e.sin(), e.cos() * a.cos()]
}

/// Whether two directions agree to 1e-3 in every component.
fn same_dir(a: [f32; 3], b: [f32; 3]) -> bool {
    a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-3)
}

/// Waits (up to [`WAIT`]) until the server's scene of the demo's stream satisfies `ok`, and
/// returns it; fails saying `what` and the last scene otherwise.
async fn scene_reaches(
    demo: &support::Demo,
    what: &str,
    ok: impl Fn(&SceneRequest) -> bool,
) -> SceneRequest {
    let t0 = Instant::now();
    loop {
        let s = demo.handle.scene(&demo.stream).expect("stream");
        if ok(&s) {
            return s;
        }
        assert!(t0.elapsed() < WAIT, "{what}: {s:?}");
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// Waits until the server's scene of the demo's stream has light direction `want`.
async fn light_reaches_the_server(demo: &support::Demo, want: [f32; 3], what: &str) {
    scene_reaches(demo, &format!("{what} (want {want:?})"), |s| {
        same_dir(s.light_dir.unwrap_or_default(), want)
    })
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_in_headless_chromium() {
    let Some((chromium, chromedriver)) = browser_tools() else {
        return;
    };

    let demo = start_demo(server_demo_options(SocketAddr::from(([127, 0, 0, 1], 0)))).await;
    let http = demo.http;
    let driver = start_driver(&chromedriver).await;
    let c = session(&driver, &chromium, &[]).await;
    c.goto(&format!("http://{http}/"))
        .await
        .expect("page loads");

    // Connected, frames arriving, the image changes (the heart beats).
    wait_js(&c, "the live badge", CONN, |v| v == "live").await;
    wait_js(&c, "two frames", FRAMES, |v| v.as_f64() >= Some(2.0)).await;
    let first = wait_js(&c, "a decoded image", IMAGE_HASH, |v| v.is_u64()).await;
    let n0 = js(&c, FRAMES).await.as_f64().unwrap_or(0.0);
    let changed = wait_js(&c, "a different image", IMAGE_HASH, |v| {
        v.is_u64() && *v != first
    })
    .await;
    assert_ne!(changed, first);
    // The image read above may be one the counter already counted: wait for the next one.
    wait_js(&c, "the frame counter to advance", FRAMES, |v| {
        v.as_f64() > Some(n0)
    })
    .await;

    // The charts fill.
    let p0 = wait_js(
        &c,
        "frame-time chart points",
        &points("chart-frametime"),
        |v| v.as_f64() > Some(0.0),
    )
    .await;
    let r0 = wait_js(&c, "rate chart points", &points("chart-rate"), |v| {
        v.as_f64() > Some(0.0)
    })
    .await;
    wait_js(
        &c,
        "more frame-time chart points",
        &points("chart-frametime"),
        |v| v.as_f64() > p0.as_f64(),
    )
    .await;
    wait_js(&c, "more rate chart points", &points("chart-rate"), |v| {
        v.as_f64() > r0.as_f64()
    })
    .await;
    let decisions = wait_js(
        &c,
        "decision rows",
        "return document.querySelectorAll('#decisions tr').length",
        |v| v.as_f64() > Some(0.0),
    )
    .await;
    println!("decision rows shown: {decisions}");

    // The light direction through the sliders.
    js(
        &c,
        &format!("{SET_INPUT} set('light-az', 120); set('light-el', -20); return true;"),
    )
    .await;
    let want = light_dir(120.0, -20.0);
    light_reaches_the_server(&demo, want, "light direction never reached the server").await;
    let api = support::get(http, "/api/scene").await.json();
    let api_dir: Vec<f64> = api["light_dir"]
        .as_array()
        .unwrap()
        .iter()
        .filter_map(Value::as_f64)
        .collect();
    assert!(
        api_dir
            .iter()
            .zip(want)
            .all(|(g, w)| (*g as f32 - w).abs() < 1e-3),
        "{api_dir:?}"
    );

    // A fill light and the light extinction through the lights controls (lights.js); the
    // pipeline the renderer chose is shown.
    js(
        &c,
        &format!(
            r#"{SET_INPUT}
        const fill = document.getElementById('fill-on');
        fill.checked = true;
        fill.dispatchEvent(new Event('change', {{ bubbles: true }}));
        set('fill-int', 0.6);
        set('ext-r', 0.5);
        return true;
    "#
        ),
    )
    .await;
    let s = scene_reaches(&demo, "lights never reached the server", |s| {
        let lights = s.lights.as_deref().unwrap_or_default();
        let fill_ok = lights.len() == 2 && (lights[1].intensity - 0.6).abs() < 1e-6;
        fill_ok && s.extinction == Some([0.5, 1.0, 1.0])
    })
    .await;
    // The key light keeps the direction the sliders gave it.
    let key = s.lights.unwrap_or_default()[0].direction;
    assert!(same_dir(key, want), "{key:?}");
    wait_js(
        &c,
        "the pipeline shown",
        "return document.getElementById('now-pipeline').textContent",
        |v| v.as_str().is_some_and(|t| t != "–" && t.contains("light")),
    )
    .await;

    // Orbit by dragging on the image: 60 px to the left is +30° of azimuth.
    // The page shows the preset's azimuth while the stream leaves it unset.
    let az0 = js(&c, "return Number(document.getElementById('cam-az').value)")
        .await
        .as_f64()
        .unwrap_or(0.0) as f32;
    js(
        &c,
        r#"
        const el = document.getElementById('image-wrap');
        const r = el.getBoundingClientRect();
        const x = r.left + r.width / 2, y = r.top + r.height / 2;
        const ev = (type, dx) => el.dispatchEvent(new PointerEvent(type,
            { bubbles: true, pointerId: 1, clientX: x + dx, clientY: y, isPrimary: true }));
        ev('pointerdown', 0); ev('pointermove', -30); ev('pointermove', -60); ev('pointerup', -60);
        return true;
    "#,
    )
    .await;
    let want_az = (az0 + 30.0).rem_euclid(360.0).round();
    scene_reaches(
        &demo,
        &format!("drag did not orbit the camera (from {az0}, want {want_az})"),
        |s| (s.camera_azimuth_deg.unwrap_or(f32::NAN) - want_az).abs() < 1.01,
    )
    .await;

    // Let the charts fill with more frames (many more for the README's picture), then keep a
    // screenshot.
    let docs = std::env::var_os("ECHO4D_DOCS_SCREENSHOT");
    let more = if docs.is_some() { 120.0 } else { 10.0 };
    let shown = js(&c, FRAMES).await.as_f64().unwrap_or(0.0);
    wait_js(&c, "more frames on the page", FRAMES, |v| {
        v.as_f64() >= Some(shown + more)
    })
    .await;
    let png = c.screenshot().await.expect("screenshot");
    let img = image::load_from_memory(&png).expect("screenshot is an image");
    assert!(
        img.width() >= 800 && img.height() >= 600,
        "{}x{}",
        img.width(),
        img.height()
    );
    keep_screenshot(&png, "dashboard.png", docs.as_deref());

    // The server restarts on the same port: the badge goes down, then live again, and frames
    // come again.
    drop(demo);
    wait_js(&c, "the badge leaving live", CONN, |v| v != "live").await;
    let before = js(&c, FRAMES).await.as_f64().unwrap_or(0.0);
    let demo = start_demo(server_demo_options(http)).await;
    wait_js(&c, "the live badge after the restart", CONN, |v| {
        v == "live"
    })
    .await;
    wait_js(&c, "frames after the restart", FRAMES, |v| {
        v.as_f64() > Some(before + 2.0)
    })
    .await;
    drop(demo);

    c.close().await.expect("session closes");
    drop(driver);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn dashboard_over_https_in_headless_chromium() {
    let Some((chromium, chromedriver)) = browser_tools() else {
        return;
    };
    let files = support::CertFiles::new();
    let demo = start_demo(DemoOptions {
        http: server::http::HttpConfig {
            tls: Some(files.config(0.0)),
            ..server::http::HttpConfig::default()
        },
        ..DemoOptions::default()
    })
    .await;
    let https = demo.http;
    let driver = start_driver(&chromedriver).await;
    // The test's certificate is self-signed: Chromium is told to accept it.
    let c = session(&driver, &chromium, &["--ignore-certificate-errors"]).await;
    c.goto(&format!("https://{https}/"))
        .await
        .expect("page loads over HTTPS");
    assert_eq!(js(&c, "return location.protocol").await, "https:");
    // Live over WSS: the badge, frames, a decoded image.
    wait_js(&c, "the live badge over WSS", CONN, |v| v == "live").await;
    wait_js(&c, "two frames over WSS", FRAMES, |v| {
        v.as_f64() >= Some(2.0)
    })
    .await;
    wait_js(&c, "a decoded image", IMAGE_HASH, |v| v.is_u64()).await;
    // A write from the page (its own https origin) passes the origin check.
    js(
        &c,
        &format!("{SET_INPUT} set('light-az', 75); return true;"),
    )
    .await;
    let want = light_dir(
        75.0,
        js(
            &c,
            "return Number(document.getElementById('light-el').value)",
        )
        .await
        .as_f64()
        .unwrap_or(0.0) as f32,
    );
    light_reaches_the_server(
        &demo,
        want,
        "the page's write over HTTPS never reached the server",
    )
    .await;
    let st = demo.handle.status();
    assert!(st.frames_published >= 2);
    c.close().await.expect("session closes");
    drop(driver);
}
