//! The dashboard's HTTP server: the page, its live WebSocket, the JSON API, `/metrics`.
//!
//! This module owns everything a browser or a scraper sees on the HTTP port: the embedded
//! dashboard files ([`assets`]), the REST API over [`ServerHandle`] ([`routes`], its JSON bodies
//! in [`bodies`], its errors in [`error`]; the review's slice planes, freeze and cine in
//! [`review`]), the live frame and statistics feed ([`ws`]), the
//! Prometheus text exposition ([`metrics`]) and the write protection ([`auth`]: bearer token,
//! Host check against DNS rebinding); [`config`] holds its limits, [`state`] what the handlers
//! share.
//!
//! It is a pure consumer of the handle: it never touches the render thread. Each WebSocket
//! client has its own task reading its own broadcast receiver, so a slow or stalled client
//! lags and skips frames (counted) while the render loop goes on at its own pace.

pub mod assets;
pub mod auth;
pub mod bodies;
pub mod config;
pub mod error;
pub mod metrics;
pub mod review;
pub mod routes;
pub mod state;
pub mod ws;

use std::net::SocketAddr;

use tokio::net::TcpListener;

pub use config::{
    DEFAULT_BODY_LIMIT_BYTES, DEFAULT_DECISIONS_SENT, DEFAULT_MAX_WS_CLIENTS,
    DEFAULT_WS_MAX_INCOMING_BYTES, DEFAULT_WS_SEND_TIMEOUT_S, DEFAULT_WS_STATS_INTERVAL_MS,
    HttpArgs, HttpConfig, HttpError, MIN_TOKEN_LEN, TOKEN_ENV,
};
pub use state::{AppState, HttpCounters, HttpStatus};

use crate::handle::ServerHandle;

/// The I/O error of the listener on `addr`.
fn io_on(addr: SocketAddr) -> impl FnOnce(std::io::Error) -> HttpError {
    move |source| HttpError::Io { addr, source }
}

/// Binds the HTTP listener after checking that the address is allowed with this config.
pub async fn bind(addr: SocketAddr, cfg: &HttpConfig) -> Result<TcpListener, HttpError> {
    cfg.check_bind(addr)?;
    TcpListener::bind(addr).await.map_err(io_on(addr))
}

/// Serves the dashboard and the API on `listener` until the server shuts down
/// ([`ServerHandle::shutdown_token`]). Open WebSockets are closed on shutdown.
pub async fn serve(
    handle: ServerHandle,
    listener: TcpListener,
    cfg: HttpConfig,
) -> Result<(), HttpError> {
    let addr = listener
        .local_addr()
        .map_err(io_on(SocketAddr::from(([0, 0, 0, 0], 0))))?;
    cfg.check_bind(addr)?;
    let state = AppState::new(handle.clone(), cfg, addr.ip().is_loopback());
    tracing::info!(%addr, "dashboard on http://{addr}/");
    let cancel = handle.shutdown_token();
    axum::serve(listener, routes::router(state))
        .with_graceful_shutdown(cancel.cancelled_owned())
        .await
        .map_err(io_on(addr))
}

/// The dashboard's task, once its listener is bound.
pub type HttpTask = tokio::task::JoinHandle<Result<(), HttpError>>;

/// Binds `addr` and spawns [`serve`] on the current runtime; returns the bound address (useful
/// with port 0) and the task.
pub async fn spawn(
    handle: ServerHandle,
    addr: SocketAddr,
    cfg: HttpConfig,
) -> Result<(SocketAddr, HttpTask), HttpError> {
    let listener = bind(addr, &cfg).await?;
    let local = listener.local_addr().map_err(io_on(addr))?;
    Ok((local, tokio::spawn(serve(handle, listener, cfg))))
}

/// Starts the dashboard of a running server on its configured `http_listen` address with the
/// binary's flags. Fails (and the binary with it) when the address is not loopback and no
/// token is set, or the port cannot be bound.
pub async fn start(
    handle: ServerHandle,
    args: &HttpArgs,
) -> Result<(SocketAddr, HttpTask), HttpError> {
    let cfg = args.to_config()?;
    let addr = handle.config().http_listen;
    spawn(handle, addr, cfg).await
}
