//! The short (CI) version of the load scenarios of the stress harness: steady rates at 1×, 2×
//! and 4× the measured full-accuracy rate, ramps, bursts, jitter, pause and resume, 8 streams,
//! slow and many live-frame subscribers. Each asserts the harness's checks (server up, nothing
//! panics, every volume accounted for, control stream unaffected, memory bound, deadlines met).
//!
//! Renderer: the server's synthetic cost-model renderer (32³ volumes, 64² frames), so the
//! figures measure the server, not the CPU. Scenarios run one at a time (they time things).

use protocol::{Volume, Voxels};
use server::render::SyntheticRenderer;
use server::scene::SceneRequest;
use tests::stress::scenarios::full_accuracy_point;
use tests::stress::short::{calibration, one_at_a_time, run};
use tests::stress::{Scenario, StressConfig};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calibration_matches_the_cost_model() {
    let _one = one_at_a_time().await;
    let cfg = StressConfig::short();
    let cal = calibration().await;
    // The most accurate point of the built-in frontier, as the calibration restricts it to.
    let point = full_accuracy_point().expect("a built-in frontier");
    assert_eq!(point.error_mad_covered, cal.full_accuracy_error);
    let v = Volume::new(cfg.dims, Voxels::U8(vec![0; cfg.volume_bytes() as usize])).unwrap();
    let scene = SceneRequest {
        viewport: cfg.viewport,
        ..SceneRequest::default()
    }
    .resolve(&point.settings())
    .unwrap();
    let modelled = SyntheticRenderer::new(cfg.cost).modelled_time(&v, &scene);
    let expected_hz = 1.0 / modelled;
    println!(
        "sustained {:.1}/s (frame {:.1} ms; host stalls over {:.0} % of the time), cost model says {:.1}/s",
        cal.sustained_hz,
        cal.frame_time_s * 1e3,
        cal.host_stalled * 100.0,
        expected_hz
    );
    // Rendering takes the modelled time plus encoding and hand-off: a little slower, never
    // faster; slower still by at most the share of the time the host's stalls took.
    let floor = expected_hz * 0.7 * (1.0 - cal.host_stalled);
    assert!(
        cal.sustained_hz <= expected_hz * 1.02 && cal.sustained_hz >= floor,
        "sustained {:.1}/s vs modelled {expected_hz:.1}/s",
        cal.sustained_hz
    );
    assert!(
        (cal.frame_time_s - modelled).abs() <= 0.25 * modelled,
        "{cal:?}"
    );
    assert!(cal.frames >= 20, "{cal:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn steady_1x() {
    run(Scenario::Steady1x).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn steady_2x() {
    run(Scenario::Steady2x).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn steady_4x() {
    run(Scenario::Steady4x).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn ramp() {
    run(Scenario::Ramp).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bursts() {
    run(Scenario::Bursts).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn jitter() {
    run(Scenario::Jitter).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pause_resume() {
    run(Scenario::PauseResume).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn eight_streams() {
    run(Scenario::EightStreams).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn slow_subscribers() {
    run(Scenario::SlowSubscribers).await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn many_subscribers() {
    run(Scenario::ManySubscribers).await;
}
