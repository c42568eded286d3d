//! WebDriver helpers of the browser tests: finding Chromium and chromedriver (skipping, or
//! failing under `CI=true`, without them), a chromedriver on a free port with a fresh profile,
//! a headless session, scripts and bounded polls, the page probes the tests share, the demo they
//! drive and where their screenshots are kept.

#![allow(dead_code)]

use std::ffi::OsStr;
use std::net::{SocketAddr, TcpListener as StdListener};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use fantoccini::{Client, ClientBuilder};
use serde_json::{Value, json};
use server::config::BackendChoice;

use crate::support::{DemoOptions, Feed, Renderer, WAIT};

/// The Chromium flags of a reproducible headless run (no first-run UI, no background traffic).
pub const CHROMIUM_ARGS: &[&str] = &[
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-dev-shm-usage",
    "--window-size=1500,1100",
];

pub fn which(names: &[&str]) -> Option<PathBuf> {
    let path = std::env::var_os("PATH")?;
    for dir in std::env::split_paths(&path) {
        for n in names {
            let p = dir.join(n);
            if p.is_file() {
                return Some(p);
            }
        }
    }
    None
}

/// chromedriver, killed when dropped; its profile directory removed.
pub struct Driver {
    child: Child,
    port: u16,
    profile: PathBuf,
}

impl Drop for Driver {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_dir_all(&self.profile);
    }
}

pub fn free_port() -> u16 {
    StdListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map(|a| a.port())
        .expect("a free port")
}

pub async fn start_driver(chromedriver: &Path) -> Driver {
    let port = free_port();
    let profile = std::env::temp_dir().join(format!(
        "echo4d-chromium-{}-{}",
        std::process::id(),
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos())
    ));
    std::fs::create_dir_all(&profile).expect("profile dir");
    let child = Command::new(chromedriver)
        .arg(format!("--port={port}"))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .expect("chromedriver starts");
    let driver = Driver {
        child,
        port,
        profile,
    };
    let t0 = Instant::now();
    while tokio::net::TcpStream::connect(("127.0.0.1", port))
        .await
        .is_err()
    {
        assert!(
            t0.elapsed() < WAIT,
            "chromedriver did not listen within {WAIT:?}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    driver
}

/// A WebDriver session of Chromium with [`CHROMIUM_ARGS`] and `extra` flags.
pub async fn session(driver: &Driver, chromium: &Path, extra: &[&str]) -> Client {
    let mut args: Vec<String> = CHROMIUM_ARGS
        .iter()
        .chain(extra)
        .map(|s| s.to_string())
        .collect();
    args.push(format!("--user-data-dir={}", driver.profile.display()));
    let mut caps = serde_json::Map::new();
    caps.insert(
        "goog:chromeOptions".into(),
        json!({ "binary": chromium.display().to_string(), "args": args }),
    );
    let connector = hyper_util::client::legacy::connect::HttpConnector::new();
    tokio::time::timeout(
        WAIT,
        ClientBuilder::new(connector)
            .capabilities(caps)
            .connect(&format!("http://127.0.0.1:{}", driver.port)),
    )
    .await
    .expect("WebDriver session in time")
    .expect("WebDriver session")
}

pub async fn js(c: &Client, script: &str) -> Value {
    c.execute(script, vec![]).await.expect("script runs")
}

/// Polls a script until `ok` accepts its value (bounded by [`WAIT`]).
pub async fn wait_js(c: &Client, what: &str, script: &str, ok: impl Fn(&Value) -> bool) -> Value {
    let t0 = Instant::now();
    loop {
        let v = js(c, script).await;
        if ok(&v) {
            return v;
        }
        assert!(
            t0.elapsed() < WAIT,
            "timed out waiting for {what}; last value {v}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

pub const FRAMES: &str = "return Number(document.getElementById('frames-count').textContent)";
pub const CONN: &str = "return document.getElementById('conn').dataset.state";
/// A hash of the displayed image's pixels (null until one is decoded).
pub const IMAGE_HASH: &str = r#"
const img = document.getElementById('frame');
if (!img.complete || !img.naturalWidth) return null;
const c = document.createElement('canvas');
c.width = img.naturalWidth; c.height = img.naturalHeight;
const g = c.getContext('2d');
g.drawImage(img, 0, 0);
const d = g.getImageData(0, 0, c.width, c.height).data;
let h = 2166136261;
for (let i = 0; i < d.length; i++) { h ^= d[i]; h = Math.imul(h, 16777619) >>> 0; }
return h;
"#;

pub fn artifacts_dir() -> PathBuf {
    let target = std::env::var_os("CARGO_TARGET_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../target"));
    target.join("test-artifacts")
}

/// Writes a screenshot to `name` in [`artifacts_dir`] (and says where), and also to `also`
/// where that is given.
pub fn keep_screenshot(png: &[u8], name: &str, also: Option<&OsStr>) {
    let dir = artifacts_dir();
    std::fs::create_dir_all(&dir).expect("artifacts dir");
    std::fs::write(dir.join(name), png).expect("write screenshot");
    println!("screenshot: {}", dir.join(name).display());
    if let Some(p) = also {
        std::fs::write(p, png).expect("write docs screenshot");
    }
}

/// `server demo` as the browser tests drive it: its own renderer choice (the real picture where
/// the renderer runs), the simulator streaming a 64³ heart at 20 volumes/s, 192² frames; HTTP
/// on `http_listen`.
pub fn server_demo_options(http_listen: SocketAddr) -> DemoOptions {
    DemoOptions {
        renderer: Renderer::Configured(BackendChoice::Auto),
        feed: Feed::Simulator,
        stream: server::demo::DEMO_STREAM.into(),
        dims: [64, 64, 64],
        viewport: [192, 192],
        rate_hz: 20.0,
        http_listen,
        ..DemoOptions::default()
    }
}

/// Chromium and chromedriver, or `None` (printed) where they are missing; under `CI=true`
/// missing tools fail the test instead.
pub fn browser_tools() -> Option<(PathBuf, PathBuf)> {
    let ci = std::env::var("CI").is_ok_and(|v| v == "true");
    let chromium = which(&["chromium", "chromium-browser", "google-chrome"]);
    let chromedriver = which(&["chromedriver"]);
    match (chromium.clone(), chromedriver.clone()) {
        (Some(a), Some(b)) => Some((a, b)),
        _ => {
            let msg = format!(
                "browser test skipped: chromium {chromium:?}, chromedriver {chromedriver:?} (apt-get install chromium chromium-driver)"
            );
            assert!(!ci, "{msg} — required under CI=true");
            println!("{msg}");
            None
        }
    }
}
