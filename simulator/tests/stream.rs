//! The streamer: pacing on tokio's paused clock (rate, bursts, pauses, ramps, jitter), every
//! fault kind decoded by the protocol crate, byte-identical streams, the OpenIGTLink server's
//! GET/STT/STP handling, and a real TCP client.

use bytes::BytesMut;
use futures::StreamExt;
use protocol::igtl::{self, HeaderVersion, IgtlCodec, Message};
use protocol::native::{self, NativeCodec, NativeMessage};
use protocol::{DecodeError, Limits, Volume, WireFormat};
use simulator::phantom::{PhantomKind, PhantomSpec, generate};
use simulator::stream::client::encode_volume;
use simulator::stream::fault::{self, GARBAGE_LEN, OVERSIZED_CLAIM};
use simulator::stream::{
    CineMode, Fault, FaultPlan, Schedule, Segment, StopReason, StreamConfig, run_client, run_with,
};
mod common;

use common::{client_message, igtl_session, native_receiver, pipes};
use std::time::Duration;
use tokio::io::AsyncReadExt;
use tokio_util::codec::FramedRead;

fn small_config(format: WireFormat, rate: f64) -> StreamConfig {
    let mut c = StreamConfig::new("pipe", format, rate);
    c.spec = PhantomSpec::new(PhantomKind::Heart, [10, 10, 12]);
    c.cine = CineMode::Never;
    c.timestamp_base_us = Some(1_000_000);
    c
}

/// A listener on a loopback port, and a [`small_config`] for a real TCP client aimed at it.
async fn tcp_target(format: WireFormat, rate: f64) -> (tokio::net::TcpListener, StreamConfig) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let mut c = small_config(format, rate);
    c.target = listener.local_addr().unwrap().to_string();
    (listener, c)
}

#[tokio::test(start_paused = true)]
async fn steady_rate_on_a_virtual_clock_is_exact_to_one_percent() {
    let mut c = small_config(WireFormat::Native, 25.0);
    c.count = Some(101);
    let (connect, conns) = pipes();
    let rx = tokio::spawn(native_receiver(conns));
    let report = run_with(c, connect, std::future::pending()).await.unwrap();
    let (got, errors) = rx.await.unwrap();
    assert!(errors.is_empty(), "{errors:?}");
    assert_eq!(got.len(), 101);
    assert_eq!(report.frames, 101);
    assert_eq!(report.stopped, StopReason::Finished);
    assert!(report.cine.is_none());
    for (i, (_, v)) in got.iter().enumerate() {
        assert_eq!(v.sequence, i as u64);
        assert_eq!(v.timestamp_us, 1_000_000 + i as u64 * 40_000);
    }
    let span = (got[100].0 - got[0].0).as_secs_f64();
    let rate = 100.0 / span;
    assert!(
        (rate / 25.0 - 1.0).abs() < 0.01,
        "measured {rate} volumes/s"
    );
    assert!((report.mean_rate_hz() / 25.0 - 1.0).abs() < 0.01);
    assert_eq!(report.late_frames, 0);
}

#[tokio::test(start_paused = true)]
async fn bursts_pauses_and_ramps_arrive_as_scheduled() {
    let mut c = small_config(WireFormat::Native, 20.0);
    c.schedule = Schedule {
        segments: vec![
            Segment::Steady {
                rate_hz: 20.0,
                duration_s: Some(0.5),
            },
            Segment::Burst {
                count: 5,
                rate_hz: 100.0,
            },
            Segment::Pause { duration_s: 0.75 },
            Segment::Ramp {
                from_hz: 10.0,
                to_hz: 50.0,
                duration_s: 1.0,
            },
        ],
        repeat: true,
    };
    // One cycle: 10 steady + 5 burst + 30 ramp = 45 volumes; two cycles.
    c.count = Some(90);
    let expected: Vec<f64> = simulator::stream::Pacer::new(c.schedule.clone(), Duration::ZERO, 0)
        .take(90)
        .map(|t| t.nominal.as_secs_f64())
        .collect();
    let (connect, conns) = pipes();
    let rx = tokio::spawn(native_receiver(conns));
    let report = run_with(c, connect, std::future::pending()).await.unwrap();
    let (got, _) = rx.await.unwrap();
    assert_eq!(got.len(), 90);
    let t0 = got[0].0;
    for (i, ((t, _), want)) in got.iter().zip(&expected).enumerate() {
        let at = (*t - t0).as_secs_f64();
        // tokio's timer has millisecond resolution.
        assert!(
            (at - want).abs() <= 0.0011,
            "volume {i}: at {at:.4} s, scheduled {want:.4} s"
        );
    }
    // The shape, in numbers: burst gaps 10 ms, the pause 0.75 s + one burst gap, the cycle
    // length 0.5 + 0.05 + 0.75 + 1.0 = 2.3 s.
    let gap = |i: usize| (got[i + 1].0 - got[i].0).as_secs_f64();
    assert!((gap(10) - 0.010).abs() < 0.0011);
    assert!((gap(14) - 0.760).abs() < 0.0011, "pause gap {}", gap(14));
    assert!(((got[45].0 - t0).as_secs_f64() - 2.3).abs() < 0.0011);
    // Ramp: 10 → 50 volumes/s, so its gaps shrink from about 100 ms to about 20 ms.
    assert!(gap(15) > 0.08 && gap(43) < 0.025, "{} {}", gap(15), gap(43));
    assert_eq!(report.late_frames, 0);
}

#[tokio::test(start_paused = true)]
async fn jitter_moves_sends_but_not_the_rate() {
    let mut c = small_config(WireFormat::Native, 50.0);
    c.count = Some(201);
    c.jitter = Duration::from_millis(4);
    let (connect, conns) = pipes();
    let rx = tokio::spawn(native_receiver(conns));
    run_with(c, connect, std::future::pending()).await.unwrap();
    let (got, _) = rx.await.unwrap();
    let t0 = got[0].0;
    let devs: Vec<f64> = got
        .iter()
        .enumerate()
        .map(|(i, (t, _))| (*t - t0).as_secs_f64() - i as f64 * 0.02)
        .collect();
    let max = devs.iter().fold(0.0f64, |m, d| m.max(d.abs()));
    // ±4 ms jitter (+1 ms timer resolution, and the first send is the origin).
    assert!(max <= 0.0091 && max > 0.002, "max deviation {max}");
    let rate = 200.0 / (got[200].0 - t0).as_secs_f64();
    assert!((rate / 50.0 - 1.0).abs() < 0.01, "{rate}");
}

fn encoded(format: WireFormat, seq: u64) -> (Volume, Vec<u8>) {
    let mut v = generate(&PhantomSpec::new(PhantomKind::Heart, [8, 8, 8]), 0.1, 1);
    v.sequence = seq;
    v.stream = "sim".into();
    let b = encode_volume(format, "sim", &v).unwrap();
    (v, b)
}

#[test]
fn every_native_fault_is_decoded_as_specified() {
    let limits = Limits::default();
    let (_, good) = encoded(WireFormat::Native, 1);
    let (next_v, next) = encoded(WireFormat::Native, 2);
    let decode_all = |bytes: Vec<u8>| {
        let mut buf = BytesMut::from(&bytes[..]);
        let mut out = Vec::new();
        for _ in 0..10 {
            match native::decode(&mut buf, &limits) {
                Ok(None) => break,
                r => out.push(r),
            }
        }
        (out, buf.len())
    };
    let faulted = |f: Fault| fault::apply(Some(f), WireFormat::Native, good.clone(), 3, 1);

    // Wrong CRC: the payload CRC field is inverted, the header CRC is valid, so the frame is
    // skipped exactly and the next frame decodes.
    let w = faulted(Fault::WrongCrc);
    assert_eq!(w.bytes.len(), good.len());
    let at = native::OFFSET_PAYLOAD_CRC;
    assert_eq!(
        u32::from_le_bytes(w.bytes[at..at + 4].try_into().unwrap()),
        !u32::from_le_bytes(good[at..at + 4].try_into().unwrap())
    );
    let (r, left) = decode_all([w.bytes.clone(), next.clone()].concat());
    assert!(matches!(r[0], Err(DecodeError::Checksum { .. })), "{r:?}");
    assert_eq!(r[1], Ok(Some(NativeMessage::Volume(next_v.clone()))));
    assert_eq!((r.len(), left), (2, 0));

    // Truncated: exactly the first half; alone it is an incomplete frame.
    let w = faulted(Fault::Truncated);
    assert_eq!(w.bytes, good[..good.len() / 2]);
    assert!(!w.disconnect);
    assert_eq!(decode_all(w.bytes.clone()).0.len(), 0);
    // Followed by more frames, the stateful codec reports the damage and recovers.
    let mut codec_buf =
        BytesMut::from(&[w.bytes.clone(), next.clone(), next.clone(), next.clone()].concat()[..]);
    let mut codec = NativeCodec::new(limits);
    let (mut errs, mut vols) = (0, Vec::new());
    for _ in 0..20 {
        match tokio_util::codec::Decoder::decode(&mut codec, &mut codec_buf) {
            Ok(Some(NativeMessage::Volume(v))) => vols.push(v),
            Ok(Some(_)) => {}
            Ok(None) => break,
            Err(e) => {
                assert!(e.is_recoverable(), "{e}");
                errs += 1;
            }
        }
    }
    assert!(errs >= 1, "a truncated frame must be reported");
    assert!(
        !vols.is_empty() && vols.iter().all(|v| *v == next_v),
        "the codec resynchronises on a later frame: {} volumes",
        vols.len()
    );

    // Oversized header: the payload length claims 1 TiB under a valid header CRC.
    let w = faulted(Fault::OversizedHeader);
    let at = native::OFFSET_PAYLOAD_LEN;
    assert_eq!(
        u64::from_le_bytes(w.bytes[at..at + 8].try_into().unwrap()),
        OVERSIZED_CLAIM
    );
    let (r, _) = decode_all([w.bytes.clone(), next.clone()].concat());
    assert!(
        matches!(r[0], Err(DecodeError::LimitExceeded { value, .. }) if value == OVERSIZED_CLAIM),
        "{r:?}"
    );
    assert!(r.contains(&Ok(Some(NativeMessage::Volume(next_v.clone())))));

    // Garbage: 1000 bytes without a magic, then the intact frame.
    let w = faulted(Fault::Garbage);
    assert_eq!(w.bytes.len(), GARBAGE_LEN + good.len());
    assert_eq!(w.bytes[GARBAGE_LEN..], good[..]);
    let (r, left) = decode_all(w.bytes.clone());
    assert!(
        matches!(&r[0], Err(DecodeError::Invalid(m)) if m.contains("1000 bytes")),
        "{r:?}"
    );
    assert!(matches!(&r[1], Ok(Some(NativeMessage::Volume(v))) if v.sequence == 1));
    assert_eq!(left, 0);

    // Disconnect mid-frame: the first half, then the connection closes.
    let w = faulted(Fault::DisconnectMidFrame);
    assert!(w.disconnect);
    assert_eq!(w.bytes, good[..good.len() / 2]);
    assert_eq!(decode_all(w.bytes).0.len(), 0);
}

#[test]
fn every_openigtlink_fault_is_decoded_as_specified() {
    let limits = Limits::default();
    let (v, good) = encoded(WireFormat::OpenIgtLink, 1);
    let decode = |b: &[u8]| igtl::decode(&mut BytesMut::from(b), &limits);
    assert!(matches!(decode(&good), Ok(Some((_, Message::Image(x)))) if x.voxels == v.voxels));
    let faulted = |f: Fault| fault::apply(Some(f), WireFormat::OpenIgtLink, good.clone(), 3, 1);
    assert!(matches!(
        decode(&faulted(Fault::WrongCrc).bytes),
        Err(DecodeError::Checksum { .. })
    ));
    assert!(matches!(
        decode(&faulted(Fault::OversizedHeader).bytes),
        Err(DecodeError::LimitExceeded { value, .. }) if value == OVERSIZED_CLAIM
    ));
    assert!(decode(&faulted(Fault::Garbage).bytes).is_err());
    let t = faulted(Fault::Truncated);
    assert_eq!(t.bytes, good[..good.len() / 2]);
    assert_eq!(decode(&t.bytes), Ok(None));
    let d = faulted(Fault::DisconnectMidFrame);
    assert!(d.disconnect && decode(&d.bytes) == Ok(None));
}

#[tokio::test(start_paused = true)]
async fn faults_at_given_sequences_reach_the_receiver() {
    let mut c = small_config(WireFormat::Native, 100.0);
    c.count = Some(14);
    c.faults = FaultPlan {
        at: [
            (2, Fault::WrongCrc),
            (4, Fault::OversizedHeader),
            (6, Fault::Garbage),
            (9, Fault::DisconnectMidFrame),
        ]
        .into_iter()
        .collect(),
        ..FaultPlan::default()
    };
    let (connect, conns) = pipes();
    let rx = tokio::spawn(native_receiver(conns));
    let report = run_with(c, connect, std::future::pending()).await.unwrap();
    let (got, errors) = rx.await.unwrap();
    let seqs: Vec<u64> = got.iter().map(|(_, v)| v.sequence).collect();
    // Lost: 2 (CRC), 4 (oversized), 9 (cut); 6 arrives after its garbage.
    assert_eq!(seqs, vec![0, 1, 3, 5, 6, 7, 8, 10, 11, 12, 13]);
    assert!(
        errors
            .iter()
            .any(|e| matches!(e, DecodeError::Checksum { .. }))
    );
    assert!(errors.iter().any(
        |e| matches!(e, DecodeError::LimitExceeded { value, .. } if *value == OVERSIZED_CLAIM)
    ));
    assert!(errors.iter().any(|e| matches!(e, DecodeError::Invalid(_))));
    assert_eq!(report.connections, 2);
    assert_eq!(report.disconnects, 1);
    assert_eq!(report.faults.values().sum::<u64>(), 4);
    assert_eq!(report.faults[&Fault::DisconnectMidFrame], 1);
}

/// Collects every byte sent over all connections.
async fn raw_bytes(config: StreamConfig) -> Vec<u8> {
    let (connect, mut conns) = pipes();
    let rx = tokio::spawn(async move {
        let mut all = Vec::new();
        while let Some(mut c) = conns.recv().await {
            c.read_to_end(&mut all).await.unwrap();
        }
        all
    });
    run_with(config, connect, std::future::pending())
        .await
        .unwrap();
    rx.await.unwrap()
}

#[tokio::test(start_paused = true)]
async fn same_seed_gives_a_byte_identical_stream() {
    for format in [WireFormat::Native, WireFormat::OpenIgtLink] {
        let mut c = small_config(format, 30.0);
        c.count = Some(12);
        c.jitter = Duration::from_millis(2);
        c.faults.rate = 0.3;
        c.faults.kinds = vec![Fault::WrongCrc, Fault::Garbage];
        let a = raw_bytes(c.clone()).await;
        let b = raw_bytes(c.clone()).await;
        assert!(a.len() > 12 * 1200);
        assert_eq!(a, b, "{format:?}");
        c.seed = 2;
        assert_ne!(a, raw_bytes(c).await);
    }
}

#[tokio::test(start_paused = true)]
async fn cine_loop_is_reported_and_streamed() {
    let mut c = small_config(WireFormat::Native, 25.0);
    c.cine = CineMode::Always;
    c.count = Some(30);
    let (connect, conns) = pipes();
    let rx = tokio::spawn(native_receiver(conns));
    let report = run_with(c, connect, std::future::pending()).await.unwrap();
    let (got, _) = rx.await.unwrap();
    let info = report.cine.expect("cine flag in the report");
    assert_eq!(info.frames, 21); // round(0.8333 s × 25 /s)
    assert_eq!(got.len(), 30);
    // Phase 0 again one cycle (21 volumes) later.
    assert_eq!(got[0].1.voxels, got[21].1.voxels);
    assert_ne!(got[0].1.voxels, got[10].1.voxels);
}

#[tokio::test(start_paused = true)]
async fn shutdown_stops_an_endless_stream() {
    let c = small_config(WireFormat::Native, 10.0);
    let (connect, mut conns) = pipes();
    // The receiver asks for the stop after 11 volumes (a timer as the shutdown would let the
    // paused clock jump ahead while the producer thread works in real time).
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let rx = tokio::spawn(async move {
        let c = conns.recv().await.unwrap();
        let mut frames = FramedRead::new(c, NativeCodec::default());
        let mut n = 0;
        let mut stop = Some(stop_tx);
        while let Some(Ok(m)) = frames.next().await {
            if matches!(m, NativeMessage::Volume(_)) {
                n += 1;
                if n == 11 {
                    let _ = stop.take().map(|s| s.send(()));
                }
            }
            if let NativeMessage::Bye { reason } = m {
                return (n, reason);
            }
        }
        (n, String::new())
    });
    let report = run_with(c, connect, async {
        let _ = stop_rx.await;
    })
    .await
    .unwrap();
    let (n, bye) = rx.await.unwrap();
    assert_eq!(report.stopped, StopReason::Shutdown);
    assert!((11..=12).contains(&n), "{n}");
    assert_eq!(report.frames, n);
    assert_eq!(bye, "shutdown");
}

#[tokio::test]
async fn tcp_client_feeds_a_listening_socket() {
    let (listener, mut c) = tcp_target(WireFormat::Native, 100.0).await;
    let rx = tokio::spawn(async move {
        let (s, _) = listener.accept().await.unwrap();
        read_volumes(s, None).await
    });
    c.count = Some(8);
    let report = run_client(c, std::future::pending()).await.unwrap();
    assert_eq!(report.frames, 8);
    assert_eq!(rx.await.unwrap(), 8);
}

#[tokio::test]
async fn igtl_server_answers_get_start_and_stop_like_plus() {
    let mut c = small_config(WireFormat::OpenIgtLink, 50.0);
    c.device = "Image_Reference".into();
    // Request-only: what each request sends, without the push of new connections.
    c.push = false;
    let (mut msgs, mut wr, stop_tx, server) = igtl_session(c).await;
    use tokio::io::AsyncWriteExt;
    wr.write_all(&client_message(Message::GetImage))
        .await
        .unwrap();
    let (h, m) = msgs.next().await.unwrap().unwrap();
    assert_eq!(h.type_name, "IMAGE");
    assert_eq!(h.device, "Image_Reference");
    let Message::Image(v) = m else {
        panic!("{m:?}")
    };
    assert_eq!(v.dims, [10, 10, 12]);
    assert_eq!(v.sequence, 0);

    wr.write_all(&client_message(Message::StartImage))
        .await
        .unwrap();
    let (h, m) = msgs.next().await.unwrap().unwrap();
    assert_eq!(
        (h.type_name.as_str(), m),
        ("RTS_IMAGE", Message::RtsImage { status: 0 })
    );
    let t0 = std::time::Instant::now();
    let mut stamps = Vec::new();
    for _ in 0..10 {
        let (h, m) = msgs.next().await.unwrap().unwrap();
        let Message::Image(v) = m else {
            panic!("{m:?}")
        };
        assert_eq!(v.timestamp_us, h.timestamp_us());
        stamps.push(v.timestamp_us);
    }
    let took = t0.elapsed().as_secs_f64();
    // OpenIGTLink v1 carries no sequence number; the timestamps step by the 20 ms schedule.
    let steps: Vec<u64> = stamps.windows(2).map(|w| w[1] - w[0]).collect();
    assert_eq!(steps, vec![20_000; 9]);
    // 10 images at 50/s: the 10th is not sent before it is due, 0.18 s after the first (a
    // loaded machine only makes it later).
    assert!(took > 0.15, "{took}");

    wr.write_all(&client_message(Message::StopImage))
        .await
        .unwrap();
    // Images already in flight may precede the RTS.
    loop {
        let (h, m) = msgs.next().await.unwrap().unwrap();
        if h.type_name == "RTS_IMAGE" {
            assert_eq!(m, Message::RtsImage { status: 0 });
            break;
        }
    }
    // Silence after the stop.
    let more = tokio::time::timeout(Duration::from_millis(200), msgs.next()).await;
    assert!(more.is_err(), "images after STP_IMAGE: {more:?}");
    stop_tx.send(()).unwrap();
    let report = server.await.unwrap().unwrap();
    assert_eq!(
        (
            report.get_requests,
            report.start_requests,
            report.stop_requests
        ),
        (1, 1, 1)
    );
    assert!(report.images_sent >= 11);
    assert_eq!(report.connections, 1);
}

/// Reads native volumes from `s` until `stop_after` of them (or the end), then drops it.
async fn read_volumes(s: tokio::net::TcpStream, stop_after: Option<u64>) -> u64 {
    let mut frames = FramedRead::new(s, NativeCodec::default());
    let mut n = 0;
    while let Some(Ok(m)) = frames.next().await {
        if matches!(m, NativeMessage::Volume(_)) {
            n += 1;
            if Some(n) == stop_after {
                break;
            }
        }
    }
    n
}

/// 3 volumes at 20/s, a 0.3 s pause (the receiver closes then), 3 more.
fn pausing_schedule() -> Schedule {
    Schedule {
        segments: vec![
            Segment::Steady {
                rate_hz: 20.0,
                duration_s: Some(0.15),
            },
            Segment::Pause { duration_s: 0.3 },
            Segment::Steady {
                rate_hz: 20.0,
                duration_s: Some(0.15),
            },
        ],
        repeat: false,
    }
}

#[tokio::test]
async fn a_receiver_closing_during_a_pause_costs_no_volume() {
    let (listener, mut c) = tcp_target(WireFormat::Native, 20.0).await;
    let rx = tokio::spawn(async move {
        // The first connection is closed by the receiver after 3 volumes (an idle close).
        let (s, _) = listener.accept().await.unwrap();
        let first = read_volumes(s, Some(3)).await;
        let (s, _) = listener.accept().await.unwrap();
        (first, read_volumes(s, None).await)
    });
    c.schedule = pausing_schedule();
    c.reconnect_delay = Duration::from_millis(10);
    let report = run_client(c, std::future::pending()).await.unwrap();
    let (first, second) = rx.await.unwrap();
    assert_eq!((first, second), (3, 3));
    assert_eq!(report.frames, 6, "{report:?}");
    assert_eq!(report.peer_closes, 1);
    assert_eq!(report.connections, 2);
    assert_eq!(report.unconfirmed, 0);
}

#[tokio::test]
async fn a_receiver_that_never_confirms_the_end_leaves_the_last_volume_uncounted() {
    let (listener, mut c) = tcp_target(WireFormat::OpenIgtLink, 100.0).await;
    let (done_tx, done_rx) = tokio::sync::oneshot::channel::<()>();
    let rx = tokio::spawn(async move {
        // Accepts and holds the socket open without reading until the client is done.
        let (s, _) = listener.accept().await.unwrap();
        let _ = done_rx.await;
        drop(s);
    });
    c.count = Some(4);
    c.write_timeout = Duration::from_millis(300);
    let t0 = std::time::Instant::now();
    let report = run_client(c, std::future::pending()).await.unwrap();
    let took = t0.elapsed();
    done_tx.send(()).unwrap();
    rx.await.unwrap();
    assert_eq!(report.frames, 3, "{report:?}");
    assert_eq!(report.unconfirmed, 1);
    // The wait for the close is bounded by the write timeout.
    assert!(
        took >= Duration::from_millis(300) && took < Duration::from_secs(3),
        "{took:?}"
    );
}

#[tokio::test]
async fn status_messages_from_an_igtl_receiver_are_read_not_taken_for_a_close() {
    let (listener, mut c) = tcp_target(WireFormat::OpenIgtLink, 50.0).await;
    let rx = tokio::spawn(async move {
        use tokio::io::AsyncWriteExt;
        let (s, _) = listener.accept().await.unwrap();
        let (rd, mut wr) = s.into_split();
        let mut b = BytesMut::new();
        let st = Message::Status(igtl::Status::ok("ready"));
        igtl::encode(&st, "receiver", 0, HeaderVersion::V1, &mut b).unwrap();
        wr.write_all(&b).await.unwrap();
        let mut msgs = FramedRead::new(rd, IgtlCodec::default());
        let mut n = 0u64;
        while let Some(Ok((h, _))) = msgs.next().await {
            if h.type_name == "IMAGE" {
                n += 1;
            }
        }
        (n, b.len() as u64)
    });
    c.count = Some(5);
    let report = run_client(c, std::future::pending()).await.unwrap();
    let (n, status_len) = rx.await.unwrap();
    assert_eq!(n, 5);
    assert_eq!(report.frames, 5, "{report:?}");
    assert_eq!(report.connections, 1);
    assert_eq!(report.peer_closes, 0);
    assert_eq!(report.received_bytes, status_len);
}
