//! The short (CI) scenarios as the integration tests run them: one at a time in a test process
//! (they time things), against one calibration of [`StressConfig::short`] measured on first use.

use tokio::sync::{Mutex, MutexGuard, OnceCell};

use super::{Calibration, Scenario, StressConfig, calibrate, run_scenario};

static ONE_AT_A_TIME: Mutex<()> = Mutex::const_new(());
static CALIBRATION: OnceCell<Calibration> = OnceCell::const_new();

/// Waits until no other short scenario of this process runs; it runs alone while the guard
/// lives.
pub async fn one_at_a_time() -> MutexGuard<'static, ()> {
    ONE_AT_A_TIME.lock().await
}

/// The calibration of [`StressConfig::short`], measured the first time this process asks.
pub async fn calibration() -> &'static Calibration {
    CALIBRATION
        .get_or_init(|| async {
            calibrate(&StressConfig::short())
                .await
                .expect("calibration ran")
        })
        .await
}

/// Attempts a short scenario gets when host stalls leave a timing check too little to judge.
pub const MAX_ATTEMPTS: usize = 3;

/// Runs `s` in the short configuration, alone, prints its report and asserts its checks pass.
/// A failed check fails at once. A scenario whose timing checks were inconclusive (the host's
/// stalls left too few frames to judge, see [`super::host`]) runs again, up to
/// [`MAX_ATTEMPTS`] times; when every attempt was, the test passes with its timing not judged
/// and says so: the machine was measured, not the server (every other check held in every
/// attempt).
pub async fn run(s: Scenario) {
    let _one = one_at_a_time().await;
    let cfg = StressConfig::short();
    let cal = calibration().await;
    for attempt in 1..=MAX_ATTEMPTS {
        let r = run_scenario(s, &cfg, cal).await.expect("scenario ran");
        println!("attempt {attempt} of {MAX_ATTEMPTS}:\n{}", r.text());
        assert!(!r.failed(), "{} failed:\n{}", s.name(), r.text());
        if r.passed() {
            return;
        }
    }
    println!(
        "{}: TIMING NOT JUDGED: the host's stalls left its timing checks inconclusive in all \
         {MAX_ATTEMPTS} attempts (every other check passed in each)",
        s.name()
    );
}
