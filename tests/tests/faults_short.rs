//! The short (CI) version of the fault scenarios of the stress harness: wrong CRC, truncated
//! frames, garbage, oversized length and dimension claims, slowloris, disconnects mid-frame,
//! reconnect storms and f32 volumes full of NaN/Inf — each beside a clean control stream that
//! must not notice. Synthetic cost-model renderer, 32³ volumes, 64² frames, sub-second read and
//! message timeouts (so slowloris is cut quickly). Scenarios run one at a time.

use bytes::BytesMut;
use protocol::native::{NativeCodec, NativeMessage};
use protocol::{DecodeError, Limits, ScalarType, WireFormat};
use tests::stress::Scenario;
use tests::stress::sender::{self, DIMS_CLAIM};
use tests::stress::short::run;
use tokio_util::codec::Decoder;

/// The harness's own dimension-claim fault is what it says: a trusted header whose dims exceed
/// the limits, rejected before any allocation, and the next frame decodes.
#[test]
fn dimension_claim_is_rejected_and_skipped_exactly() {
    let p = sender::producer([16; 3], ScalarType::U8);
    let mut v = p.volume_at(std::time::Duration::ZERO);
    v.stream = "x".into();
    let good = simulator::stream::client::encode_volume(WireFormat::Native, "x", &v).unwrap();
    let mut bad = good.clone();
    sender::claim_dims(&mut bad, DIMS_CLAIM);
    assert_ne!(bad, good);
    let mut buf = BytesMut::new();
    buf.extend_from_slice(&bad);
    buf.extend_from_slice(&good);
    let mut codec = NativeCodec::new(Limits::default());
    match codec.decode(&mut buf) {
        Err(e) => assert!(
            matches!(e.decode_error(), Some(DecodeError::LimitExceeded { .. })),
            "{e}"
        ),
        Ok(m) => panic!("claim accepted: {m:?}"),
    }
    match codec.decode(&mut buf) {
        Ok(Some(NativeMessage::Volume(back))) => assert_eq!(back.voxels, v.voxels),
        other => panic!("next frame lost: {other:?}"),
    }
    assert!(buf.is_empty());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn wrong_crc() {
    run(Scenario::WrongCrc).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn truncated() {
    run(Scenario::Truncated).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn garbage() {
    run(Scenario::Garbage).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_header() {
    run(Scenario::OversizedHeader).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn oversized_dims() {
    run(Scenario::OversizedDims).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slowloris() {
    run(Scenario::Slowloris).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn disconnect_mid_frame() {
    run(Scenario::DisconnectMidFrame).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn reconnect_storm() {
    run(Scenario::ReconnectStorm).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn nan_inf() {
    run(Scenario::NanInf).await;
}
