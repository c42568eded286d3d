//! What every request handler shares: the server handle, the HTTP configuration and the HTTP
//! side's counters.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};

use serde::Serialize;

use super::config::HttpConfig;
use crate::handle::ServerHandle;

/// Counters of the HTTP side, served in `/api/status` and `/metrics`.
#[derive(Debug, Default)]
pub struct HttpCounters {
    pub ws_clients: AtomicUsize,
    pub ws_connections_total: AtomicU64,
    pub ws_refused_total: AtomicU64,
    pub ws_frames_sent_total: AtomicU64,
    /// Frames a client's receiver skipped because it lagged (slow client).
    pub ws_frames_skipped_total: AtomicU64,
    /// Clients dropped because a send took longer than the send timeout.
    pub ws_send_timeouts_total: AtomicU64,
    pub unauthorized_total: AtomicU64,
    pub scene_updates_total: AtomicU64,
    pub scene_updates_refused_total: AtomicU64,
    /// State changes and WebSocket upgrades refused for a foreign `Origin`.
    pub origin_refused_total: AtomicU64,
    pub tls_handshakes_total: AtomicU64,
    /// Handshakes that failed or timed out (plain HTTP to the HTTPS port, scanners, old clients).
    pub tls_handshake_failures_total: AtomicU64,
    pub tls_reloads_total: AtomicU64,
    /// Reloads that failed (the previous certificate stayed in use).
    pub tls_reload_failures_total: AtomicU64,
}

/// A copy of [`HttpCounters`] for JSON.
#[derive(Debug, Clone, Serialize, PartialEq, Eq)]
pub struct HttpStatus {
    pub ws_clients: usize,
    pub ws_connections_total: u64,
    pub ws_refused_total: u64,
    pub ws_frames_sent_total: u64,
    pub ws_frames_skipped_total: u64,
    pub ws_send_timeouts_total: u64,
    pub unauthorized_total: u64,
    pub scene_updates_total: u64,
    pub scene_updates_refused_total: u64,
    pub origin_refused_total: u64,
    pub tls_handshakes_total: u64,
    pub tls_handshake_failures_total: u64,
    pub tls_reloads_total: u64,
    pub tls_reload_failures_total: u64,
    /// Whether write requests need the bearer token.
    pub token_required: bool,
    /// Whether the dashboard is served over HTTPS.
    pub tls: bool,
}

impl HttpCounters {
    pub fn snapshot(&self, token_required: bool, tls: bool) -> HttpStatus {
        let g = |a: &AtomicU64| a.load(Ordering::Relaxed);
        HttpStatus {
            ws_clients: self.ws_clients.load(Ordering::Relaxed),
            ws_connections_total: g(&self.ws_connections_total),
            ws_refused_total: g(&self.ws_refused_total),
            ws_frames_sent_total: g(&self.ws_frames_sent_total),
            ws_frames_skipped_total: g(&self.ws_frames_skipped_total),
            ws_send_timeouts_total: g(&self.ws_send_timeouts_total),
            unauthorized_total: g(&self.unauthorized_total),
            scene_updates_total: g(&self.scene_updates_total),
            scene_updates_refused_total: g(&self.scene_updates_refused_total),
            origin_refused_total: g(&self.origin_refused_total),
            tls_handshakes_total: g(&self.tls_handshakes_total),
            tls_handshake_failures_total: g(&self.tls_handshake_failures_total),
            tls_reloads_total: g(&self.tls_reloads_total),
            tls_reload_failures_total: g(&self.tls_reload_failures_total),
            token_required,
            tls,
        }
    }
}

/// What every request handler shares.
#[derive(Debug, Clone)]
pub struct AppState {
    pub handle: ServerHandle,
    pub cfg: Arc<HttpConfig>,
    pub counters: Arc<HttpCounters>,
    /// Whether the listener is on a loopback address (the Host check applies then).
    pub loopback: bool,
}

impl AppState {
    pub fn new(handle: ServerHandle, cfg: HttpConfig, loopback: bool) -> Self {
        AppState {
            handle,
            cfg: Arc::new(cfg),
            counters: Arc::new(HttpCounters::default()),
            loopback,
        }
    }

    pub fn http_status(&self) -> HttpStatus {
        self.counters
            .snapshot(self.cfg.token.is_some(), self.cfg.tls.is_some())
    }
}
