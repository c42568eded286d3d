//! The review view in real headless Chromium, driven over WebDriver against an in-process
//! `server demo` (the configured renderer, the simulator streaming the heart): the slice planes
//! are drawn with their outlines over the 3D view; a click on freeze stops the image while the
//! stream goes on being received; scrubbing shows other frames; clicks in a plane and in the 3D
//! view move the planes' point (the server's point and the other planes' pictures change);
//! play moves through the ring; refine replaces the frame by its refined image; live resumes.
//! A screenshot of the frozen review is kept in `target/test-artifacts/review.png`
//! (`ECHO4D_REVIEW_SCREENSHOT=PATH` also writes it to PATH: how `server/docs/review.png` can be
//! made).
//!
//! Without Chromium or chromedriver the test prints why and passes, except under `CI=true`.

#[path = "../browser/support.rs"]
mod support;
#[path = "../browser/webdriver.rs"]
mod webdriver;

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use fantoccini::Locator;
use support::{WAIT, start_demo, wait_for};
use webdriver::{
    CONN, FRAMES, IMAGE_HASH, browser_tools, js, keep_screenshot, server_demo_options, session,
    start_driver, wait_js,
};

/// A hash of a canvas's pixels (null while it is empty).
fn canvas_hash(id: &str) -> String {
    format!(
        r#"
const c = document.getElementById('{id}');
if (!c || !c.width || !c.height) return null;
const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
let h = 2166136261, lit = 0;
for (let i = 0; i < d.length; i++) {{ h ^= d[i]; h = Math.imul(h, 16777619) >>> 0; }}
for (let i = 3; i < d.length; i += 4) if (d[i]) lit++;
return lit ? h : null;
"#
    )
}

/// Pixels drawn on the 3D view's overlay (the planes' outlines).
const OVERLAY_LIT: &str = r#"
const c = document.getElementById('mpr-overlay');
if (!c.width || !c.height) return 0;
const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
let lit = 0;
for (let i = 3; i < d.length; i += 4) if (d[i]) lit++;
return lit;
"#;

const MODE: &str = "return document.getElementById('review-bar').dataset.mode";
const SHOWN: &str = "return Number(document.getElementById('review-bar').dataset.index)";

/// Clicks a canvas at a fraction of its size (a `click` event where the user would click).
fn click_canvas(id: &str, fx: f64, fy: f64) -> String {
    format!(
        r#"
const el = document.getElementById('{id}');
const r = el.getBoundingClientRect();
el.dispatchEvent(new MouseEvent('click', {{ bubbles: true,
    clientX: r.left + r.width * {fx}, clientY: r.top + r.height * {fy} }}));
return true;
"#
    )
}

/// Scrubs to ring index `i` as a user dragging the slider would.
fn scrub(i: usize) -> String {
    format!(
        r#"
const el = document.getElementById('rv-scrub');
el.value = '{i}';
el.dispatchEvent(new Event('input', {{ bubbles: true }}));
return true;
"#
    )
}

fn point(demo: &support::Demo) -> Option<[f64; 3]> {
    demo.handle
        .mpr(&demo.stream)
        .ok()?
        .point
        .map(|p| p.to_array())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn review_in_headless_chromium() {
    let Some((chromium, chromedriver)) = browser_tools() else {
        return;
    };
    let demo = start_demo(server_demo_options(SocketAddr::from(([127, 0, 0, 1], 0)))).await;
    let stream = demo.stream.clone();
    let driver = start_driver(&chromedriver).await;
    let c = session(&driver, &chromium, &[]).await;
    c.goto(&format!("http://{}/", demo.http))
        .await
        .expect("page loads");

    // Live: the page asked for planes; they are drawn, and outlined over the 3D view.
    wait_js(&c, "the live badge", CONN, |v| v == "live").await;
    for k in 0..3 {
        wait_js(
            &c,
            "a drawn plane",
            &canvas_hash(&format!("plane-{k}")),
            |v| v.is_u64(),
        )
        .await;
    }
    wait_js(&c, "outlines over the 3D view", OVERLAY_LIT, |v| {
        v.as_u64() > Some(50)
    })
    .await;
    let st = demo.handle.review(&stream, false).unwrap();
    assert!(st.planes_wanted && st.counters.planes_computed > 0);

    // Freeze (a real click): the image stops, frames still arrive and are counted.
    wait_for("a ring of 8 frames", || {
        (demo.handle.review(&stream, false).ok()?.count >= 8).then_some(())
    })
    .await;
    c.find(Locator::Id("rv-freeze"))
        .await
        .expect("freeze button")
        .click()
        .await
        .expect("click freeze");
    wait_js(&c, "the frozen mode", MODE, |v| v == "frozen").await;
    let st = wait_for("the server frozen", || {
        let s = demo.handle.review(&stream, true).ok()?;
        (s.mode == "frozen").then_some(s)
    })
    .await;
    let count = st.count;
    let last = count - 1;
    wait_js(&c, "the newest frame shown", SHOWN, |v| {
        v.as_u64() == Some(last as u64)
    })
    .await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let frozen_hash = wait_js(&c, "the frozen image", IMAGE_HASH, |v| v.is_u64()).await;
    let received = demo.handle.stream(&stream).unwrap().received;
    let counted = js(&c, FRAMES).await.as_f64().unwrap_or(0.0);
    wait_js(&c, "live frames still counted", FRAMES, |v| {
        v.as_f64() > Some(counted + 2.0)
    })
    .await;
    assert_eq!(
        js(&c, IMAGE_HASH).await,
        frozen_hash,
        "the frozen view moved"
    );
    assert!(demo.handle.stream(&stream).unwrap().received > received);
    assert_eq!(demo.handle.review(&stream, false).unwrap().count, count);

    // Scrub: another frame, another image, and the server's cursor follows. (Two frames of the
    // same heart phase may look alike: try frames spread over the ring.)
    let mut changed_at = None;
    for i in [0, count / 3, count / 2, 2 * count / 3, 1] {
        js(&c, &scrub(i)).await;
        wait_js(&c, "the scrubbed frame shown", SHOWN, |v| {
            v.as_u64() == Some(i as u64)
        })
        .await;
        wait_for("the server's cursor", || {
            (demo.handle.review(&stream, false).ok()?.index == Some(i)).then_some(())
        })
        .await;
        // The image of frame i has loaded when the hash settles.
        tokio::time::sleep(Duration::from_millis(400)).await;
        let h = js(&c, IMAGE_HASH).await;
        if h.is_u64() && h != frozen_hash {
            changed_at = Some(i);
            break;
        }
    }
    let shown = changed_at.expect("no scrubbed frame looked different from the newest");
    println!("scrubbed to frame {shown} of {count}");

    // A click in plane C moves the point: the server's point changes, and so does plane A
    // (it now cuts the volume elsewhere).
    let p0 = point(&demo);
    let a0 = js(&c, &canvas_hash("plane-0")).await;
    js(&c, &click_canvas("plane-2", 0.25, 0.3)).await;
    let p1 = wait_for("the point to move", || {
        let p = point(&demo)?;
        (Some(p) != p0).then_some(p)
    })
    .await;
    assert!(
        p1[2] == p0.map_or(31.5, |p| p[2]),
        "a click in C keeps k: {p1:?}"
    );
    wait_js(&c, "plane A redrawn", &canvas_hash("plane-0"), |v| {
        v.is_u64() && *v != a0
    })
    .await;
    let shown_point = wait_js(
        &c,
        "the page's point",
        "return document.getElementById('review').dataset.point",
        |v| {
            v.as_str().is_some_and(|s| {
                s.split(',')
                    .filter_map(|x| x.parse::<f64>().ok())
                    .zip(p1)
                    .all(|(a, b)| (a - b).abs() < 1e-9)
            })
        },
    )
    .await;
    println!("point after the plane click: {shown_point}");

    // A click on the 3D view moves the point onto the tissue seen there.
    let b0 = js(&c, &canvas_hash("plane-1")).await;
    js(
        &c,
        r#"
        const el = document.getElementById('image-wrap');
        const r = el.getBoundingClientRect();
        const x = r.left + r.width * 0.5, y = r.top + r.height * 0.45;
        const ev = (type) => el.dispatchEvent(new PointerEvent(type,
            { bubbles: true, pointerId: 2, clientX: x, clientY: y, isPrimary: true }));
        ev('pointerdown'); ev('pointerup');
        return true;
    "#,
    )
    .await;
    let p2 = wait_for("the point to move on the view click", || {
        let p = point(&demo)?;
        (p != p1).then_some(p)
    })
    .await;
    println!("point after the view click: {p2:?}");
    wait_js(&c, "plane B redrawn", &canvas_hash("plane-1"), |v| {
        v.is_u64() && *v != b0
    })
    .await;

    // Play moves through the ring; pause stops it.
    let click = |id: &'static str| {
        let c = c.clone();
        async move {
            c.find(Locator::Id(id))
                .await
                .expect("button")
                .click()
                .await
                .expect("click");
        }
    };
    let before = js(&c, SHOWN).await;
    click("rv-play").await;
    wait_js(&c, "the cine to play", SHOWN, |v| *v != before).await;
    let t0 = Instant::now();
    let mut seen = std::collections::BTreeSet::new();
    while seen.len() < 3 && t0.elapsed() < WAIT {
        seen.insert(js(&c, SHOWN).await.as_u64());
        tokio::time::sleep(Duration::from_millis(60)).await;
    }
    assert!(seen.len() >= 3, "play showed only {seen:?}");
    click("rv-play").await;
    wait_for("the server paused", || {
        (!demo.handle.review(&stream, false).ok()?.playing).then_some(())
    })
    .await;

    // Refine the frame shown: the refined image replaces it.
    let unrefined = js(&c, IMAGE_HASH).await;
    click("rv-refine").await;
    wait_js(
        &c,
        "the refined frame",
        "return document.getElementById('review-bar').dataset.refined || null",
        |v| v.is_string(),
    )
    .await;
    let refined = wait_js(&c, "the refined image", IMAGE_HASH, |v| {
        v.is_u64() && *v != unrefined
    })
    .await;
    assert_ne!(refined, unrefined);
    let st = demo.handle.review(&stream, false).unwrap();
    assert_eq!(st.refine.state, "done");
    println!(
        "refined at {:?} in {:.2} s",
        st.refine.settings,
        st.refine.render_s.unwrap_or(f64::NAN)
    );
    // Let the refined frame's planes be redrawn, then keep the screenshot of the review.
    tokio::time::sleep(Duration::from_millis(800)).await;
    let png = c.screenshot().await.expect("screenshot");
    image::load_from_memory(&png).expect("screenshot is an image");
    keep_screenshot(
        &png,
        "review.png",
        std::env::var_os("ECHO4D_REVIEW_SCREENSHOT").as_deref(),
    );

    // Live again: the image moves on.
    click("rv-freeze").await;
    wait_js(&c, "the live mode", MODE, |v| v == "live").await;
    let live = js(&c, IMAGE_HASH).await;
    wait_js(&c, "live images again", IMAGE_HASH, |v| {
        v.is_u64() && *v != live
    })
    .await;
    assert_eq!(demo.handle.review(&stream, false).unwrap().mode, "live");

    c.close().await.expect("session closes");
    drop(driver);
}
