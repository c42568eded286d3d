//! The review's HTTP API over real sockets, on an in-process demo (synthetic renderer, the heart
//! phantom at 20 volumes/s): slice planes computed only while wanted and counted otherwise,
//! following the point and window/level; picking in a plane and in the 3D view; freeze (ingest
//! goes on, the ring stands still), scrubbing, playing at the acquisition's timing, refine,
//! exports (PNG, EXR, `.seq.nrrd` read back, tar of PNGs), the ring's bounds; every kind of
//! bad input answered with a clear JSON error and no change; the write token.

#[path = "../browser/support.rs"]
mod support;

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use futures::{SinkExt, StreamExt};
use server::http::HttpConfig;
use support::{
    DemoOptions, get, json_ok, post_json, put_json, refused, request, start_demo, wait_for,
};
use tokio_tungstenite::tungstenite::Message;

/// The tests of this file run one at a time (two cores).
static SERIAL: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

const TOKEN: &str = "review-token-0123456789";

async fn review(a: SocketAddr) -> serde_json::Value {
    json_ok(get(a, "/api/review?stream=heart").await)
}

/// The decoded planes PNG of a planes JSON.
fn planes_image(p: &serde_json::Value) -> image::GrayAlphaImage {
    use base64::Engine;
    let b64 = p["png_base64"].as_str().expect("png_base64");
    let png = base64::engine::general_purpose::STANDARD
        .decode(b64)
        .expect("base64");
    image::load_from_memory(&png)
        .expect("planes PNG")
        .to_luma_alpha8()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn planes_are_computed_when_wanted_and_follow_the_point() {
    let _g = SERIAL.lock().await;
    let demo = start_demo(DemoOptions::default()).await;
    let a = demo.http;
    // Nobody wants planes yet: skipped, counted, none computed, no cost in the frames.
    let st = wait_for("skipped planes", || {
        let s = demo.handle.review("heart", false).ok()?;
        (s.counters.planes_skipped >= 3).then_some(s)
    })
    .await;
    assert_eq!(st.counters.planes_computed, 0);
    assert_eq!(
        demo.handle.latest_frame("heart").unwrap().meta.planes_s,
        0.0
    );

    // An HTTP request for planes returns them (from the newest frame's volume) and turns them
    // on for the live frames: computed in the render thread, part of the frame time.
    let p = json_ok(get(a, "/api/review/planes?stream=heart").await);
    assert_eq!(p["axes"], "volume");
    assert_eq!(p["dims"], serde_json::json!([48, 48, 48]));
    let names: Vec<&str> = p["planes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["A", "B", "C"]);
    // The heart's voxels are anisotropic (a sector's box over a cubic grid): each plane has
    // square pixels of the smallest spacing, so its size follows the volume's extent.
    let sp = support::heart_phases([48; 3], 1, "heart")[0]
        .spacing
        .map(f64::from);
    let smin = sp.iter().cloned().fold(f64::INFINITY, f64::min);
    let px = |a: usize| (48.0 * sp[a] / smin - 1e-9).ceil() as u64;
    let want = [[px(0), px(2)], [px(1), px(2)], [px(0), px(1)]];
    for (k, w) in want.iter().enumerate() {
        let r = &p["planes"][k]["rect"];
        assert_eq!(
            [r[2].as_u64().unwrap(), r[3].as_u64().unwrap()],
            *w,
            "plane {k}"
        );
    }
    let img = planes_image(&p);
    assert_eq!(
        u64::from(img.width()),
        want.iter().map(|w| w[0]).sum::<u64>()
    );
    // The point starts at the centre; each plane shows it (where the other two cross) at its
    // own centre.
    assert_eq!(p["point"], serde_json::json!([23.5, 23.5, 23.5]));
    for (k, w) in want.iter().enumerate() {
        let at = &p["planes"][k]["point"];
        for c in 0..2 {
            let v = at[c].as_f64().unwrap();
            assert!((v - w[c] as f64 / 2.0).abs() < 1e-6, "plane {k}: {at}");
        }
    }
    wait_for("planes on live frames", || {
        let f = demo.handle.latest_frame("heart")?;
        (f.planes.is_some() && f.meta.planes_s > 0.0 && f.meta.frame_time_s >= f.meta.planes_s)
            .then_some(())
    })
    .await;
    let computed = review(a).await["counters"]["planes_computed"]
        .as_u64()
        .unwrap();
    assert!(computed > 0);

    // Moving the point moves the planes.
    let before_mpr = json_ok(get(a, "/api/mpr?stream=heart").await);
    let r = put_json(a, "/api/mpr?stream=heart", r#"{"point":[10,20,30]}"#, None).await;
    let m = json_ok(r);
    assert_eq!(m["point"], serde_json::json!([10.0, 20.0, 30.0]));
    let q = json_ok(get(a, "/api/review/planes?stream=heart").await);
    assert_eq!(q["point"], serde_json::json!([10.0, 20.0, 30.0]));
    // In plane C (constant k) the point is at i = 10, j = 20: left of and above the centre.
    let c = &q["planes"][2]["point"];
    assert!(c[0].as_f64().unwrap() < want[2][0] as f64 / 2.0);
    assert!(c[1].as_f64().unwrap() < want[2][1] as f64 / 2.0);
    // Plane A cuts at j = 20 now, not 23.5: a different picture.
    let (a0, a1) = (planes_image(&p), planes_image(&q));
    let (aw, ah) = (want[0][0] as u32, want[0][1] as u32);
    let differ = (0..ah)
        .flat_map(|y| (0..aw).map(move |x| (x, y)))
        .filter(|&(x, y)| a0.get_pixel(x, y) != a1.get_pixel(x, y))
        .count();
    assert!(differ > 100, "only {differ} pixels of plane A changed");
    assert_ne!(before_mpr["point"], m["point"]);

    // Window/level: a narrow window makes a harder picture.
    let m = json_ok(
        put_json(
            a,
            "/api/mpr?stream=heart",
            r#"{"window":0.2,"level":0.3}"#,
            None,
        )
        .await,
    );
    assert!((m["window"].as_f64().unwrap() - 0.2).abs() < 1e-6, "{m}");
    assert!((m["level"].as_f64().unwrap() - 0.3).abs() < 1e-6, "{m}");
    let w = json_ok(get(a, "/api/review/planes?stream=heart").await);
    let (hist_wide, hist_narrow) = (planes_image(&q), planes_image(&w));
    let extremes = |img: &image::GrayAlphaImage| {
        img.pixels()
            .filter(|p| p.0[1] == 255 && (p.0[0] == 0 || p.0[0] == 255))
            .count()
    };
    assert!(extremes(&hist_narrow) > extremes(&hist_wide));

    // Bad input: a clear error, nothing changes.
    let now = json_ok(get(a, "/api/mpr?stream=heart").await);
    for (body, status, needle) in [
        (r#"{"point":[10,20,48.2]}"#, 422, "outside the volume"),
        (r#"{"point":[-1,0,0]}"#, 422, "outside the volume"),
        (r#"{"window":0}"#, 422, "window"),
        (r#"{"level":1.5}"#, 422, "level"),
        (r#"{"axes":"sideways"}"#, 400, "unknown variant"),
        (r#"{"pointe":[1,2,3]}"#, 400, "unknown field"),
        (r#"{"point":[1,2]}"#, 400, "invalid body"),
    ] {
        let r = put_json(a, "/api/mpr?stream=heart", body, None).await;
        refused(&r, status, needle);
        assert_eq!(
            json_ok(get(a, "/api/mpr?stream=heart").await),
            now,
            "{body}"
        );
    }
    let r = request(
        a,
        "PUT",
        "/api/mpr?stream=heart",
        &[("Content-Type", "text/plain")],
        b"{}",
    )
    .await;
    refused(&r, 415, "application/json");
    refused(&get(a, "/api/mpr?stream=nope").await, 404, "unknown stream");

    // Picking in plane C (constant k) moves i and j, keeps k: the point is where the click
    // was.
    let m = json_ok(
        post_json(
            a,
            "/api/mpr/pick?stream=heart",
            r#"{"on":"plane","plane":2,"x":5.5,"y":9.5}"#,
            None,
        )
        .await,
    );
    let picked = m["point"].clone();
    assert_eq!(picked[2], 30.0);
    assert!(
        picked[0].as_f64().unwrap() < 10.0 && picked[1].as_f64().unwrap() < 20.0,
        "{m}"
    );
    let q = json_ok(get(a, "/api/review/planes?stream=heart").await);
    let c = &q["planes"][2]["point"];
    assert!(
        (c[0].as_f64().unwrap() - 5.5).abs() < 1e-6 && (c[1].as_f64().unwrap() - 9.5).abs() < 1e-6,
        "{c}"
    );
    // A click in the 3D view moves the point onto the tissue seen there.
    let before = picked.clone();
    let m = json_ok(
        post_json(
            a,
            "/api/mpr/pick?stream=heart",
            r#"{"on":"view","x":48,"y":48}"#,
            None,
        )
        .await,
    );
    assert_ne!(m["point"], before);
    let picked = m["point"].clone();
    for (body, needle) in [
        (
            r#"{"on":"plane","plane":2,"x":600,"y":4}"#,
            "outside plane 2",
        ),
        (r#"{"on":"plane","plane":3,"x":1,"y":1}"#, "outside plane 3"),
        (r#"{"on":"plane","x":1,"y":1}"#, "names it"),
        (r#"{"on":"view","x":-5,"y":4}"#, "outside the 3D image"),
    ] {
        let r = post_json(a, "/api/mpr/pick?stream=heart", body, None).await;
        refused(&r, 422, needle);
    }
    assert_eq!(
        json_ok(get(a, "/api/mpr?stream=heart").await)["point"],
        picked
    );

    // The WebSocket: a client that asks gets the planes after each frame image.
    let (mut ws, _) = tokio_tungstenite::connect_async(format!("ws://{a}/ws?stream=heart"))
        .await
        .expect("ws connects");
    ws.send(Message::Text(r#"{"planes":true}"#.into()))
        .await
        .unwrap();
    let t0 = Instant::now();
    let mut planes = 0;
    let mut review_in_stats = false;
    while planes < 2 || !review_in_stats {
        assert!(t0.elapsed() < support::WAIT, "no planes over the WebSocket");
        let msg = tokio::time::timeout(support::WAIT, ws.next())
            .await
            .expect("message in time")
            .expect("open")
            .expect("valid");
        if let Message::Text(t) = msg {
            let v: serde_json::Value = serde_json::from_str(t.as_str()).unwrap();
            match v["type"].as_str() {
                Some("planes") => {
                    planes += 1;
                    assert_eq!(v["planes"]["stream"], "heart");
                    assert_eq!(v["planes"]["point"], picked);
                    assert_eq!(v["planes"]["planes"].as_array().map(Vec::len), Some(3));
                }
                Some("stats") => {
                    review_in_stats |=
                        v["review"]["mode"] == "live" && v["review"]["planes_wanted"] == true;
                }
                _ => {}
            }
        }
    }
    drop(ws);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn freeze_scrub_play_refine_export_and_live() {
    let _g = SERIAL.lock().await;
    let demo = start_demo(DemoOptions::default()).await;
    let a = demo.http;
    // Seeking a live stream is refused.
    let r = put_json(a, "/api/review/cursor?stream=heart", r#"{"index":0}"#, None).await;
    refused(&r, 409, "freeze it first");
    // A second of frames, then freeze.
    wait_for("a ring of 20 frames", || {
        let s = demo.handle.review("heart", false).ok()?;
        (s.count >= 20).then_some(())
    })
    .await;
    let st = json_ok(post_json(a, "/api/review/freeze?stream=heart", "", None).await);
    assert_eq!(st["mode"], "frozen");
    let count = st["count"].as_u64().unwrap() as usize;
    assert_eq!(st["index"], count - 1);
    // Ingest and rendering go on, the ring stands still.
    let received = demo.handle.stream("heart").unwrap().received;
    wait_for("volumes received while frozen", || {
        let s = demo.handle.stream("heart")?;
        (s.received >= received + 5).then_some(())
    })
    .await;
    let st = review(a).await;
    assert_eq!(st["count"], count);
    assert!(
        st["counters"]["frames_not_recorded_frozen"]
            .as_u64()
            .unwrap()
            > 0
    );
    let frames = st["frames"].as_array().unwrap().clone();
    assert_eq!(frames.len(), count);
    let t: Vec<f64> = frames.iter().map(|f| f["t_s"].as_f64().unwrap()).collect();
    assert!(t.windows(2).all(|w| w[1] > w[0]), "{t:?}");
    // The ring's clock is the acquisition's.
    let ts: Vec<u64> = frames
        .iter()
        .map(|f| f["timestamp_us"].as_u64().unwrap())
        .collect();
    for i in 0..count {
        assert!(
            (t[i] - (ts[i] - ts[0]) as f64 * 1e-6).abs() < 1e-9,
            "frame {i}"
        );
    }
    // Two frames as far apart in the heart cycle (the feed cycles through 12 phases) as the
    // ring holds, at least a quarter cycle: on a loaded machine latest-wins skips volumes, so
    // the ring's sequence numbers need not be consecutive.
    let seq: Vec<u64> = frames
        .iter()
        .map(|f| f["sequence"].as_u64().unwrap())
        .collect();
    let phase_gap = |a: u64, b: u64| {
        let d = a.abs_diff(b) % 12;
        d.min(12 - d)
    };
    let (near, far) = (0..count)
        .flat_map(|i| (0..count).map(move |k| (i, k)))
        .max_by_key(|&(i, k)| phase_gap(seq[i], seq[k]))
        .unwrap();
    assert!(
        phase_gap(seq[near], seq[far]) >= 3,
        "no two frames of the ring a quarter cycle apart: {seq:?}"
    );

    // Scrubbing shows another frame: another image.
    let other = get(a, &format!("/api/review/frame?stream=heart&index={far}")).await;
    assert_eq!(other.status, 200);
    assert_eq!(other.header("content-type"), Some("image/jpeg"));
    let st = json_ok(
        put_json(
            a,
            "/api/review/cursor?stream=heart",
            &format!(r#"{{"index":{near}}}"#),
            None,
        )
        .await,
    );
    assert_eq!(st["index"], near);
    let shown = get(a, "/api/review/frame?stream=heart").await;
    assert_ne!(
        shown.body, other.body,
        "frames a quarter cycle or more apart look alike"
    );
    // Bad seeks: clear errors, the cursor stays.
    for (body, needle) in [
        (
            format!(r#"{{"index":{count}}}"#),
            "past the ring".to_owned(),
        ),
        (
            r#"{"time_s":1000}"#.to_owned(),
            "outside the ring".to_owned(),
        ),
        (r#"{"time_s":-1}"#.to_owned(), "outside the ring".to_owned()),
        (
            r#"{"index":1,"time_s":0.1}"#.to_owned(),
            "not both".to_owned(),
        ),
        (r#"{"speed":100}"#.to_owned(), "speed".to_owned()),
    ] {
        let r = put_json(a, "/api/review/cursor?stream=heart", &body, None).await;
        refused(&r, 422, &needle);
        assert_eq!(review(a).await["index"], near, "{body}");
    }
    refused(
        &get(
            a,
            &format!("/api/review/frame?stream=heart&index={}", count + 5),
        )
        .await,
        422,
        "past the ring",
    );
    // Seek by time: 0.1 s of ring is frame 2 at 50 ms per frame (within one frame).
    let st = json_ok(
        put_json(
            a,
            "/api/review/cursor?stream=heart",
            r#"{"time_s":0.1}"#,
            None,
        )
        .await,
    );
    let i = st["index"].as_u64().unwrap() as usize;
    assert!(
        t[i] <= 0.1 + 1e-9 && (i + 1 == count || t[i + 1] > 0.1),
        "{i}"
    );

    // Play at the acquisition's speed until the cursor has moved on, then pause there.
    json_ok(
        put_json(
            a,
            "/api/review/cursor?stream=heart",
            r#"{"index":0,"playing":true}"#,
            None,
        )
        .await,
    );
    let t0 = Instant::now();
    while review(a).await["index"].as_u64() == Some(0) {
        assert!(
            t0.elapsed() < support::WAIT,
            "the cursor did not move while playing"
        );
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
    let st = json_ok(
        put_json(
            a,
            "/api/review/cursor?stream=heart",
            r#"{"playing":false}"#,
            None,
        )
        .await,
    );
    // (The timing itself is the review's unit test; here only that it moves.)
    let moved = st["index"].as_u64().unwrap();
    assert!(moved > 0, "paused back at the first frame");
    assert_eq!(st["playing"], false);

    // Planes of a frozen frame, at any point.
    json_ok(put_json(a, "/api/mpr?stream=heart", r#"{"point":[20,20,20]}"#, None).await);
    let p = json_ok(get(a, &format!("/api/review/planes?stream=heart&index={near}")).await);
    assert_eq!(p["frame"], frames[near]["frame"]);
    assert_eq!(p["point"], serde_json::json!([20.0, 20.0, 20.0]));
    let p2 = json_ok(get(a, &format!("/api/review/planes?stream=heart&index={far}")).await);
    assert_ne!(
        p["png_base64"], p2["png_base64"],
        "the heart did not move in a quarter cycle or more"
    );

    // Exports of the frame under the cursor and of the ring.
    let png = get(a, "/api/review/export.png?stream=heart").await;
    assert_eq!(png.status, 200);
    let img = image::load_from_memory(&png.body).unwrap();
    assert_eq!((img.width(), img.height()), (96, 96));
    let exr = get(a, "/api/review/export.exr?stream=heart").await;
    assert_eq!(&exr.body[..4], &[0x76, 0x2f, 0x31, 0x01]);
    let seq = get(a, "/api/review/export.seq.nrrd?stream=heart").await;
    assert_eq!(seq.status, 200, "{}", seq.text());
    let file = protocol::file::read_bytes(&seq.body, "ring.seq.nrrd", &Default::default()).unwrap();
    assert!(file.is_sequence);
    assert_eq!(file.frame_count as usize, count);
    let file_ts: Vec<u64> = file.frames.iter().map(|v| v.timestamp_us).collect();
    assert_eq!(file_ts, ts);
    assert_eq!(file.frames[0].dims, [48, 48, 48]);
    let part = get(a, "/api/review/export.seq.nrrd?stream=heart&from=2&to=4").await;
    let file = protocol::file::read_bytes(&part.body, "x.seq.nrrd", &Default::default()).unwrap();
    assert_eq!(file.frame_count, 3);
    refused(
        &get(a, "/api/review/export.seq.nrrd?stream=heart&from=4&to=2").await,
        422,
        "after",
    );
    refused(
        &get(
            a,
            &format!("/api/review/export.tar?stream=heart&to={count}"),
        )
        .await,
        422,
        "past the ring",
    );
    let tar = get(a, "/api/review/export.tar?stream=heart&from=0&to=2").await;
    assert_eq!(tar.status, 200);
    assert_eq!(tar.header("content-type"), Some("application/x-tar"));
    assert!(tar.body.len() > 3 * 512 && tar.body.len() % 512 == 0);
    assert_eq!(&tar.body[..15], b"frame_00000.png");

    // Refine the frame under the cursor: the render thread renders it at the most accurate
    // point; the refined image is what the frame shows and exports then.
    let r = post_json(a, "/api/review/refine?stream=heart", "{}", None).await;
    assert_eq!(r.status, 202, "{}", r.text());
    let settings = r.json()["refine"]["settings"].clone();
    assert!(
        settings["slice_distance"].as_f64().unwrap() <= 0.5,
        "{settings}"
    );
    let done = wait_for("the refine", || {
        let s = demo.handle.review("heart", false).ok()?;
        (s.refine.state == "done").then_some(s)
    })
    .await;
    assert!(done.refine.render_s.unwrap() > 0.0);
    let refined = get(a, "/api/review/frame?stream=heart").await;
    assert_eq!(refined.header("x-echo4d-refined"), Some("true"));
    assert_eq!(refined.header("content-type"), Some("image/png"));

    // Back to live: the ring takes frames again.
    let st = json_ok(post_json(a, "/api/review/live?stream=heart", "{}", None).await);
    assert_eq!(st["mode"], "live");
    assert_eq!(st["refine"]["state"], "idle");
    let recorded = st["counters"]["frames_recorded"].as_u64().unwrap();
    wait_for("frames recorded again", || {
        let s = demo.handle.review("heart", false).ok()?;
        (s.counters.frames_recorded > recorded + 2).then_some(())
    })
    .await;
    refused(
        &post_json(a, "/api/review/refine?stream=heart", "{}", None).await,
        409,
        "freeze it first",
    );
    refused(
        &post_json(a, "/api/review/freeze?stream=heart", "{\"x\":1}", None).await,
        400,
        "unknown field",
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ring_bounds_have_limits_and_drop_volumes_before_frames() {
    let _g = SERIAL.lock().await;
    let demo = start_demo(DemoOptions::default()).await;
    let a = demo.http;
    let ring = json_ok(get(a, "/api/review/ring").await);
    assert_eq!(
        (ring["ring_mib"].as_u64(), ring["ring_s"].as_f64()),
        (Some(256), Some(10.0))
    );
    for (body, needle) in [
        (r#"{"ring_mib":16385}"#, "review.ring_mib"),
        (r#"{"ring_mib":0}"#, "review.ring_mib"),
        (r#"{"ring_s":601}"#, "review.ring_s"),
        (r#"{"ring_s":0}"#, "review.ring_s"),
    ] {
        refused(
            &put_json(a, "/api/review/ring", body, None).await,
            422,
            needle,
        );
        assert_eq!(json_ok(get(a, "/api/review/ring").await), ring, "{body}");
    }
    // 1 MiB holds a few 48³ volumes (110 KiB each) but many more published images.
    wait_for("30 frames", || {
        let s = demo.handle.review("heart", false).ok()?;
        (s.count >= 30).then_some(())
    })
    .await;
    json_ok(put_json(a, "/api/review/ring", r#"{"ring_mib":1}"#, None).await);
    let st = wait_for("volumes dropped", || {
        let s = demo.handle.review("heart", false).ok()?;
        (s.counters.volumes_dropped > 0 && s.count > s.volumes_held).then_some(s)
    })
    .await;
    // The bound, plus the newest frame, which always stays whole.
    assert!(st.bytes <= (1 << 20) + (512 << 10), "{} bytes", st.bytes);
    assert!(st.volumes_held >= 1);
    json_ok(post_json(a, "/api/review/freeze?stream=heart", "{}", None).await);
    let st = review(a).await;
    let from = st["volumes_from"].as_u64().unwrap();
    assert!(from > 0);
    // The whole ring no longer holds every volume: .seq.nrrd refused with where to start,
    // the PNGs still come; from `volumes_from` on, the sequence exports.
    let r = get(a, "/api/review/export.seq.nrrd?stream=heart").await;
    refused(&r, 409, &format!("from index {from}"));
    let tar = get(a, "/api/review/export.tar?stream=heart").await;
    assert_eq!(tar.status, 200);
    let seq = get(
        a,
        &format!("/api/review/export.seq.nrrd?stream=heart&from={from}"),
    )
    .await;
    assert_eq!(seq.status, 200, "{}", seq.text());
    // A frame without its volume: EXR and planes are gone, PNG still comes (from its JPEG).
    refused(
        &get(a, "/api/review/export.exr?stream=heart&index=0").await,
        409,
        "no longer holds",
    );
    let png = get(a, "/api/review/export.png?stream=heart&index=0").await;
    assert_eq!(png.status, 200);
    image::load_from_memory(&png.body).unwrap();
    refused(
        &get(a, "/api/review/planes?stream=heart&index=0").await,
        409,
        "neither its volume nor planes",
    );
    refused(
        &post_json(
            a,
            "/api/mpr/pick?stream=heart",
            r#"{"on":"plane","plane":0,"x":1,"y":1,"index":0}"#,
            None,
        )
        .await,
        409,
        "no longer holds its volume",
    );
    json_ok(post_json(a, "/api/review/live?stream=heart", "{}", None).await);
    json_ok(
        put_json(
            a,
            "/api/review/ring",
            r#"{"ring_s":0.5,"ring_mib":256}"#,
            None,
        )
        .await,
    );
    let st = wait_for("a half-second ring", || {
        let s = demo.handle.review("heart", false).ok()?;
        (s.span_s <= 0.5 + 1e-9 && s.count > 1).then_some(s)
    })
    .await;
    assert!(
        st.count <= 12,
        "{} frames in half a second at 20/s",
        st.count
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn review_writes_and_exports_need_the_token_other_reads_do_not() {
    let _g = SERIAL.lock().await;
    let demo = start_demo(DemoOptions {
        http: HttpConfig {
            token: Some(TOKEN.into()),
            ..HttpConfig::default()
        },
        ..DemoOptions::default()
    })
    .await;
    let a = demo.http;
    for path in [
        "/api/review/freeze?stream=heart",
        "/api/review/live?stream=heart",
        "/api/review/refine?stream=heart",
        "/api/mpr/pick?stream=heart",
    ] {
        refused(&post_json(a, path, "{}", None).await, 401, "token");
    }
    for path in [
        "/api/mpr?stream=heart",
        "/api/review/cursor?stream=heart",
        "/api/review/ring",
    ] {
        refused(&put_json(a, path, "{}", None).await, 401, "token");
    }
    assert_eq!(review(a).await["mode"], "live");
    assert_eq!(get(a, "/api/review/planes?stream=heart").await.status, 200);
    let st = json_ok(post_json(a, "/api/review/freeze?stream=heart", "{}", Some(TOKEN)).await);
    assert_eq!(st["mode"], "frozen");
    // Exports hand out the acquired data: the token, as for writes.
    let bearer = format!("Bearer {TOKEN}");
    for path in [
        "/api/review/export.png?stream=heart",
        "/api/review/export.seq.nrrd?stream=heart",
    ] {
        refused(&get(a, path).await, 401, "token");
        let r = request(a, "GET", path, &[("Authorization", bearer.as_str())], b"").await;
        assert_eq!(r.status, 200, "{path}: {}", r.text());
        assert!(!r.body.is_empty(), "{path}");
    }
}
