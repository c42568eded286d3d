//! The dashboard's HTTP server: the page, its live WebSocket, the JSON API, `/metrics`.
//!
//! This module owns everything a browser or a scraper sees on the HTTP port: the embedded
//! dashboard files ([`assets`]), the REST API over [`ServerHandle`] ([`routes`], its JSON bodies
//! in [`bodies`], its errors in [`error`]; the review's slice planes, freeze and cine in
//! [`review`]), the live frame and statistics feed ([`ws`]), the
//! Prometheus text exposition ([`metrics`]) and the write protection ([`auth`]: bearer token,
//! Host check against DNS rebinding; [`origin`]: no state changes or live feed for foreign
//! origins); [`tls`] serves all of it over HTTPS; [`config`] holds its limits, [`state`] what the
//! handlers share.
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
pub mod origin;
pub mod review;
pub mod routes;
pub mod state;
pub mod tls;
pub mod ws;

use std::net::SocketAddr;

use tokio::net::TcpListener;

pub use config::{
    DEFAULT_BODY_LIMIT_BYTES, DEFAULT_DECISIONS_SENT, DEFAULT_MAX_WS_CLIENTS,
    DEFAULT_WS_MAX_INCOMING_BYTES, DEFAULT_WS_SEND_TIMEOUT_S, DEFAULT_WS_STATS_INTERVAL_MS,
    HttpArgs, HttpConfig, HttpError, MIN_TOKEN_LEN, TOKEN_ENV,
};
pub use state::{AppState, HttpCounters, HttpStatus};
pub use tls::{Tls, TlsArgs, TlsConfig, TlsError};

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
/// ([`ServerHandle::shutdown_token`]), over HTTPS when `cfg.tls` is set. Open WebSockets are
/// closed on shutdown.
pub async fn serve(
    handle: ServerHandle,
    listener: TcpListener,
    cfg: HttpConfig,
) -> Result<(), HttpError> {
    let tls = cfg.tls.as_ref().map(Tls::load).transpose()?.flatten();
    serve_with(handle, listener, cfg, tls).await
}

async fn serve_with(
    handle: ServerHandle,
    listener: TcpListener,
    cfg: HttpConfig,
    tls: Option<Tls>,
) -> Result<(), HttpError> {
    let addr = listener
        .local_addr()
        .map_err(io_on(SocketAddr::from(([0, 0, 0, 0], 0))))?;
    cfg.check_bind(addr)?;
    if tls.is_none() && !addr.ip().is_loopback() {
        tracing::warn!(
            %addr,
            "serving the dashboard over plain HTTP (--insecure-http): the write token and every \
             frame cross the network unencrypted; this is safe only behind a TLS-terminating \
             reverse proxy on this machine or on a network trusted with the token"
        );
    }
    let state = AppState::new(handle.clone(), cfg, addr.ip().is_loopback());
    let cancel = handle.shutdown_token();
    let app = routes::router(state.clone());
    match tls {
        None => {
            tracing::info!(%addr, "dashboard on http://{addr}/");
            axum::serve(listener, app)
                .with_graceful_shutdown(cancel.cancelled_owned())
                .await
                .map_err(io_on(addr))
        }
        Some(tls) => {
            tracing::info!(%addr, "dashboard on https://{addr}/");
            let listener = tls.listen(listener, state.counters.clone(), cancel.clone())?;
            axum::serve(listener, app)
                .with_graceful_shutdown(cancel.cancelled_owned())
                .await
                .map_err(io_on(addr))
        }
    }
}

/// The dashboard's task, once its listener is bound.
pub type HttpTask = tokio::task::JoinHandle<Result<(), HttpError>>;

/// Binds `addr`, loads the TLS certificate when one is configured, and spawns the server on
/// the current runtime; returns the bound address (useful with port 0) and the task. A bad
/// certificate or key fails here, before anything is served.
pub async fn spawn(
    handle: ServerHandle,
    addr: SocketAddr,
    cfg: HttpConfig,
) -> Result<(SocketAddr, HttpTask), HttpError> {
    let tls = cfg.tls.as_ref().map(Tls::load).transpose()?.flatten();
    let listener = bind(addr, &cfg).await?;
    let local = listener.local_addr().map_err(io_on(addr))?;
    Ok((local, tokio::spawn(serve_with(handle, listener, cfg, tls))))
}

/// Starts the dashboard of a running server on its configured `http_listen` address with the
/// binary's flags and the server's `[tls]` and `[access]` settings. Fails (and the binary with
/// it) when the address is not loopback and no token is set, when a token would cross the
/// network in clear, when the certificate cannot be used, or the port cannot be bound.
pub async fn start(
    handle: ServerHandle,
    args: &HttpArgs,
) -> Result<(SocketAddr, HttpTask), HttpError> {
    let c = handle.config();
    let cfg = args.to_config()?.with_access(&c.tls, &c.access)?;
    let addr = c.http_listen;
    spawn(handle, addr, cfg).await
}
