//! Start-up, the accept loop and shutdown.
//!
//! [`Server::start`] loads the frontier, builds the shared state and starts the render thread;
//! [`Server::run`] takes a bound listener (tests bind `127.0.0.1:0`) and a shutdown future,
//! accepts connections from the addresses the ingest allow-list admits under a semaphore, and
//! on shutdown stops accepting, closes the connections, lets the render thread finish the frame
//! in flight and flushes the recordings.

use std::future::Future;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use thiserror::Error;
use tokio::net::TcpListener;
use tokio::sync::{Semaphore, broadcast};
use tokio::task::{JoinError, JoinSet};
use tokio_util::sync::CancellationToken;

use crate::access::IngestAllow;
use crate::budget::format_bytes;
use crate::config::{ConfigError, ServerConfig};
use crate::frontier::{FrontierLoadError, Frontiers};
use crate::handle::ServerHandle;
use crate::ingest;
use crate::render::RenderFailure;
use crate::render_loop::{self, RendererFactory};
use crate::state::Shared;
use crate::stats::Connections;

/// Why the server could not start or run.
#[derive(Debug, Error)]
pub enum ServerError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Frontier(#[from] FrontierLoadError),
    #[error("renderer: {0}")]
    Renderer(#[from] RenderFailure),
    #[error("I/O: {0}")]
    Io(#[from] std::io::Error),
    #[error("render thread ended before reporting its backend")]
    RenderThread,
}

/// A started server: the render thread runs, the listener is not yet served.
#[derive(Debug)]
pub struct Server {
    handle: ServerHandle,
    render_thread: Option<JoinHandle<()>>,
}

impl Server {
    /// Starts the render thread with the renderer the config names.
    pub fn start(config: ServerConfig) -> Result<Server, ServerError> {
        let factory = crate::backend::factory(config.backend);
        Server::start_with_renderer(config, factory)
    }

    /// Starts the render thread with a caller-supplied renderer (tests, benchmarks).
    pub fn start_with_renderer(
        config: ServerConfig,
        factory: RendererFactory,
    ) -> Result<Server, ServerError> {
        config.validate()?;
        let frontiers = Frontiers::load(config.frontier.as_deref())?;
        let (frames, _) = broadcast::channel(config.broadcast_capacity);
        let shared = Arc::new(Shared::new(config, frontiers));
        let b = &shared.budget;
        tracing::info!(
            budget = %format_bytes(b.limit()),
            source = %shared.budget_source,
            wait_s = shared.config.memory.wait_s,
            "memory budget over message bodies and volumes held"
        );
        let largest = shared
            .config
            .limits
            .max_body_bytes
            .saturating_mul(2)
            .saturating_add(crate::ingest::RECEIVE_BUFFER_BYTES as u64);
        if largest > b.limit() {
            tracing::warn!(
                budget = %format_bytes(b.limit()),
                "messages over about {} (half the memory budget: a message needs its buffer and its \
                 voxels) will be refused; --max-body-bytes allows up to {}",
                format_bytes(b.limit() / 2),
                format_bytes(shared.config.limits.max_body_bytes)
            );
        }
        let (tx, rx) = std::sync::mpsc::channel();
        let thread = render_loop::spawn(shared.clone(), factory, frames.clone(), tx)?;
        match rx.recv() {
            Ok(Ok(desc)) => tracing::info!(backend = %desc, "renderer ready"),
            Ok(Err(e)) => {
                let _ = thread.join();
                return Err(e.into());
            }
            Err(_) => {
                let _ = thread.join();
                return Err(ServerError::RenderThread);
            }
        }
        Ok(Server {
            handle: ServerHandle {
                shared,
                frames,
                cancel: CancellationToken::new(),
            },
            render_thread: Some(thread),
        })
    }

    pub fn handle(&self) -> ServerHandle {
        self.handle.clone()
    }

    /// Serves `listener` until `shutdown` completes or [`ServerHandle::shutdown`] is called.
    pub async fn run(
        self,
        listener: TcpListener,
        shutdown: impl Future<Output = ()>,
    ) -> Result<(), ServerError> {
        self.serve(Some(listener), shutdown).await
    }

    /// Runs without accepting connections (volumes come from `connect` clients or
    /// [`ServerHandle::offer_volume`]) until `shutdown`, then shuts down as [`Server::run`] does.
    pub async fn run_without_listener(
        self,
        shutdown: impl Future<Output = ()>,
    ) -> Result<(), ServerError> {
        self.serve(None, shutdown).await
    }

    async fn serve(
        mut self,
        listener: Option<TcpListener>,
        shutdown: impl Future<Output = ()>,
    ) -> Result<(), ServerError> {
        let shared = self.handle.shared.clone();
        let cfg = &shared.config;
        let mut allow = IngestAllow::for_listener(cfg.access.ingest_allow.as_deref(), cfg.listen).0;
        if let Some(a) = listener.as_ref().and_then(|l| l.local_addr().ok()) {
            let _ = shared.listen.set(a.to_string());
            let (list, narrowed) = IngestAllow::for_listener(cfg.access.ingest_allow.as_deref(), a);
            if let Some(msg) = narrowed {
                tracing::warn!("{msg}");
            }
            tracing::info!(addr = %a, admits = %list.describe(), "listening (native + OpenIGTLink)");
            allow = list;
        }
        let cancel = self.handle.cancel.clone();
        let permits = Arc::new(Semaphore::new(cfg.max_connections));
        let mut tasks = JoinSet::new();
        tokio::pin!(shutdown);
        loop {
            tokio::select! {
                _ = &mut shutdown => break,
                _ = cancel.cancelled() => break,
                // Reap finished connection tasks so the set stays small.
                Some(r) = tasks.join_next(), if !tasks.is_empty() => reap(&shared.connections, r),
                accepted = accept(listener.as_ref()) => {
                    let (socket, peer) = match accepted {
                        Ok(x) => x,
                        Err(e) => {
                            // Out of file descriptors and the like: back off briefly.
                            tracing::warn!(error = %e, "accept failed");
                            tokio::time::sleep(Duration::from_millis(50)).await;
                            continue;
                        }
                    };
                    let Some(streams) = allow.check(peer.ip()) else {
                        let n = shared.connections.not_allowed();
                        // Logged at the 1st, 2nd, 4th, 8th… refusal: a scanner cannot flood the log.
                        if n.is_power_of_two() {
                            tracing::warn!(%peer, refused = n, "connection refused: address outside the ingest allow-list (--ingest-allow)");
                        }
                        drop(socket);
                        continue;
                    };
                    let Ok(permit) = permits.clone().try_acquire_owned() else {
                        shared.connections.refused();
                        tracing::warn!(%peer, max = cfg.max_connections, "connection refused: at the connection limit");
                        drop(socket);
                        continue;
                    };
                    let _ = socket.set_nodelay(true);
                    let sh = shared.clone();
                    let child = cancel.child_token();
                    shared.connections.opened();
                    tasks.spawn(async move {
                        // Dropped on return and on a panic's unwinding alike, so a panicking
                        // task still gives back its slot and its count.
                        let _open = OpenConnection { shared: sh.clone(), _permit: permit };
                        let r = ingest::serve_connection(socket, peer, streams, sh.clone(), child).await;
                        let reason = match &r {
                            Ok(ended) => (*ended).into(),
                            Err(e) => {
                                tracing::info!(%peer, error = %e, "connection closed");
                                e.close_reason()
                            }
                        };
                        sh.connections.ended(reason);
                    });
                }
            }
        }
        tracing::info!("shutting down");
        cancel.cancel();
        drop(listener);
        let grace = Duration::from_secs_f64(cfg.shutdown_grace_s);
        let _ = tokio::time::timeout(grace, async {
            while let Some(r) = tasks.join_next().await {
                reap(&shared.connections, r);
            }
        })
        .await;
        tasks.abort_all();
        self.stop_render_thread().await;
        let sh = shared.clone();
        let _ = tokio::task::spawn_blocking(move || sh.recorders.finish()).await;
        Ok(())
    }

    async fn stop_render_thread(&mut self) {
        self.handle.shared.registry.begin_shutdown();
        if let Some(t) = self.render_thread.take() {
            // Finishing the frame in flight may block for a frame time: not on the runtime.
            let _ = tokio::task::spawn_blocking(move || t.join()).await;
        }
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        // A server dropped without `run` (a failed test, an early return) still stops its
        // render thread.
        self.handle.shared.registry.begin_shutdown();
        if let Some(t) = self.render_thread.take() {
            let _ = t.join();
        }
    }
}

/// An open ingest connection: counted open and holding a connection slot until dropped.
#[derive(Debug)]
struct OpenConnection {
    shared: Arc<Shared>,
    _permit: tokio::sync::OwnedSemaphorePermit,
}

impl Drop for OpenConnection {
    fn drop(&mut self) {
        self.shared.connections.closed();
    }
}

/// Looks at a finished connection task: a panic is logged with its message and counted
/// (`ServerStatus::connection_task_panics`); it must not vanish in the reaping.
fn reap(connections: &Connections, r: Result<(), JoinError>) {
    let Err(e) = r else { return };
    if e.is_panic() {
        let payload = e.into_panic();
        let msg = payload
            .downcast_ref::<&str>()
            .map(|s| (*s).to_owned())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "(no message)".to_owned());
        tracing::error!(panic = %msg, "connection task panicked");
        connections.task_panicked();
    } else {
        tracing::debug!(error = %e, "connection task cancelled");
    }
}

/// Accepts on `listener`, or never completes without one.
async fn accept(
    listener: Option<&TcpListener>,
) -> std::io::Result<(tokio::net::TcpStream, std::net::SocketAddr)> {
    match listener {
        Some(l) => l.accept().await,
        None => std::future::pending().await,
    }
}

/// Starts the configured server on `listener` and runs it until `shutdown`.
pub async fn run(
    listener: TcpListener,
    config: ServerConfig,
    shutdown: impl Future<Output = ()>,
) -> Result<(), ServerError> {
    Server::start(config)?.run(listener, shutdown).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_panicking_connection_task_is_counted_and_gives_back_its_slot() {
        let shared = Arc::new(Shared::new(
            ServerConfig::default(),
            Frontiers::load(None).unwrap(),
        ));
        let permits = Arc::new(Semaphore::new(1));
        let mut tasks = JoinSet::new();
        let sh = shared.clone();
        let permit = permits.clone().try_acquire_owned().unwrap();
        shared.connections.opened();
        tasks.spawn(async move {
            let _open = OpenConnection {
                shared: sh,
                _permit: permit,
            };
            panic!("decoder bug");
        });
        tasks.spawn(async {});
        while let Some(r) = tasks.join_next().await {
            reap(&shared.connections, r);
        }
        let st = shared.status();
        assert_eq!(st.connection_task_panics, 1);
        assert_eq!(st.connections_open, 0);
        assert_eq!(permits.available_permits(), 1);
    }
}
