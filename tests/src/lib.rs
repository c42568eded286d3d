//! Shared helpers for the cross-crate integration tests under `tests/tests/` and the stress
//! harness (`src/bin/stress.rs`, scenarios in [`stress`]).
//!
//! This module owns the small, reusable pieces: starting an in-process server on loopback
//! ([`TestServer`]), waiting for a server to drain, the accounting identity, process memory
//! (`/proc/self/status`) and a panic counter.

pub mod stress;

use std::net::SocketAddr;
use std::sync::Once;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use server::render::SyntheticRenderer;
use server::stats::StreamStats;
use server::{Server, ServerConfig, ServerError, ServerHandle};
use tokio::net::TcpListener;

/// How long [`TestServer::stop`] waits for the server task after asking it to shut down.
pub const STOP_TIMEOUT: Duration = Duration::from_secs(10);

/// A server running in-process on `127.0.0.1:0` (loopback only, an OS-chosen port).
#[derive(Debug)]
pub struct TestServer {
    pub handle: ServerHandle,
    pub addr: SocketAddr,
    task: tokio::task::JoinHandle<Result<(), ServerError>>,
}

impl TestServer {
    /// Starts a server with the synthetic cost-model renderer (`cost` = `[a, b, c]` of
    /// `server::render::SyntheticRenderer`).
    pub async fn synthetic(
        config: ServerConfig,
        cost: [f64; 3],
    ) -> Result<TestServer, ServerError> {
        TestServer::start(config, Some(cost)).await
    }

    /// Starts a server with the renderer the config names (`None`) or the synthetic one.
    pub async fn start(
        config: ServerConfig,
        synthetic_cost: Option<[f64; 3]>,
    ) -> Result<TestServer, ServerError> {
        let listener = TcpListener::bind(SocketAddr::from(([127, 0, 0, 1], 0))).await?;
        let addr = listener.local_addr()?;
        // Building a renderer may block (GPU start-up): not on the runtime.
        let server = tokio::task::spawn_blocking(move || match synthetic_cost {
            Some(cost) => Server::start_with_renderer(
                config,
                Box::new(move || Ok(Box::new(SyntheticRenderer::new(cost)) as _)),
            ),
            None => Server::start(config),
        })
        .await
        .map_err(|_| ServerError::RenderThread)??;
        let handle = server.handle();
        let task = tokio::spawn(server.run(listener, std::future::pending::<()>()));
        Ok(TestServer { handle, addr, task })
    }

    /// Shuts the server down and waits (bounded by [`STOP_TIMEOUT`]) for it to finish.
    /// `false` when it did not finish in time or ended with an error or a panic.
    pub async fn stop(self) -> bool {
        self.handle.shutdown();
        matches!(
            tokio::time::timeout(STOP_TIMEOUT, self.task).await,
            Ok(Ok(Ok(())))
        )
    }

    /// Whether the server task is still running.
    pub fn is_running(&self) -> bool {
        !self.task.is_finished()
    }
}

/// `received = rendered + skipped_stale + rejected + pending + in_flight`: the server's
/// accounting identity for one stream.
pub fn identity_holds(s: &StreamStats) -> bool {
    s.received == s.rendered + s.skipped_stale + s.rejected + s.pending + s.in_flight
}

/// After draining: nothing waits or renders, and every volume received was rendered, skipped as
/// stale or rejected.
pub fn fully_accounted(s: &StreamStats) -> bool {
    s.pending == 0 && s.in_flight == 0 && s.received == s.rendered + s.skipped_stale + s.rejected
}

/// Waits (at most `timeout`) until no stream has a volume waiting or in flight and the counters
/// have not moved for `quiet`. Returns the final per-stream statistics and whether it drained.
pub async fn drain(
    handle: &ServerHandle,
    quiet: Duration,
    timeout: Duration,
) -> (Vec<StreamStats>, bool) {
    let t0 = Instant::now();
    let key = |v: &[StreamStats]| -> Vec<(u64, u64, u64, u64)> {
        v.iter()
            .map(|s| (s.received, s.rendered, s.skipped_stale, s.rejected))
            .collect()
    };
    let mut last = handle.streams();
    let mut still_since = Instant::now();
    loop {
        tokio::time::sleep(Duration::from_millis(10)).await;
        let now = handle.streams();
        let idle = now.iter().all(|s| s.pending == 0 && s.in_flight == 0);
        if key(&now) != key(&last) || !idle {
            still_since = Instant::now();
        }
        last = now;
        if idle && still_since.elapsed() >= quiet {
            return (last, true);
        }
        if t0.elapsed() >= timeout {
            return (last, false);
        }
    }
}

/// Polls `f` until it returns `Some` (every 25 ms, at most `timeout`); panics naming `what`
/// otherwise. The condition is the value, never the time taken.
pub async fn wait_for<T>(what: &str, timeout: Duration, mut f: impl FnMut() -> Option<T>) -> T {
    let t0 = Instant::now();
    loop {
        if let Some(v) = f() {
            return v;
        }
        assert!(
            t0.elapsed() < timeout,
            "timed out after {timeout:?} waiting for {what}"
        );
        tokio::time::sleep(Duration::from_millis(25)).await;
    }
}

/// Waits (at most `timeout`) until `stream` has received at least `received` volumes and has
/// none waiting or in flight; checks the accounting identity then.
pub async fn settled(
    handle: &ServerHandle,
    stream: &str,
    received: u64,
    timeout: Duration,
) -> StreamStats {
    let what = format!("stream {stream} to settle at {received} volumes");
    let s = wait_for(&what, timeout, || {
        handle
            .stream(stream)
            .filter(|s| s.received >= received && s.pending == 0 && s.in_flight == 0)
    })
    .await;
    assert!(identity_holds(&s), "accounting broken: {s:?}");
    s
}

/// One reading of the process's memory, bytes (from `/proc/self/status`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Memory {
    /// Resident set size now (`VmRSS`).
    pub rss: u64,
    /// Peak resident set size of the process so far (`VmHWM`).
    pub hwm: u64,
}

/// Reads `VmRSS` and `VmHWM`; `None` where `/proc` is not available (not Linux).
pub fn memory() -> Option<Memory> {
    let text = std::fs::read_to_string("/proc/self/status").ok()?;
    let field = |name: &str| Some(server::budget::proc_kib_field(&text, name)? * 1024);
    Some(Memory {
        rss: field("VmRSS:")?,
        hwm: field("VmHWM:")?,
    })
}

static PANICS: AtomicU64 = AtomicU64::new(0);
static HOOK: Once = Once::new();

/// Installs (once per process) a panic hook that counts every panic — also the ones caught by
/// `catch_unwind` in the render thread or swallowed by a finished tokio task — and then runs
/// the previous hook.
pub fn install_panic_counter() {
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            PANICS.fetch_add(1, Ordering::SeqCst);
            previous(info);
        }));
    });
}

/// Panics counted since [`install_panic_counter`].
pub fn panics() -> u64 {
    PANICS.load(Ordering::SeqCst)
}
