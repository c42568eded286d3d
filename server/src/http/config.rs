//! The HTTP server's limits and write token: their defaults, the command-line flags and the
//! checks that refuse a dangerous combination (a non-loopback address without a token, or with
//! a token but neither TLS nor `--insecure-http`).

use std::net::SocketAddr;
use std::time::Duration;

use thiserror::Error;

use super::origin::Origin;
use super::tls::{TlsConfig, TlsError};
use crate::access::AccessConfig;
use crate::config::in_range;

/// Environment variable that supplies the write token when `--token` is not given.
pub const TOKEN_ENV: &str = "ECHO4D_TOKEN";

/// Largest accepted request body (a scene update is a few hundred bytes; 64 KiB leaves room
/// without letting a client make the server buffer megabytes).
pub const DEFAULT_BODY_LIMIT_BYTES: usize = 64 * 1024;

/// Most WebSocket clients served at once; further upgrades get 503. Each client costs one task
/// and one broadcast receiver (which holds at most `broadcast_capacity` frame references).
pub const DEFAULT_MAX_WS_CLIENTS: usize = 64;

/// How often a WebSocket client receives the statistics message (milliseconds).
pub const DEFAULT_WS_STATS_INTERVAL_MS: u64 = 500;

/// A WebSocket send that does not complete in this long drops the client (seconds): a client
/// that stopped reading must not keep a task and its socket buffers forever.
pub const DEFAULT_WS_SEND_TIMEOUT_S: f64 = 10.0;

/// Longest accepted WebSocket send timeout (seconds).
pub const MAX_WS_SEND_TIMEOUT_S: f64 = 3600.0;

/// Largest message a client may send on the WebSocket (it only sends small JSON commands).
pub const DEFAULT_WS_MAX_INCOMING_BYTES: usize = 4096;

/// Controller decisions sent per statistics message (the newest ones).
pub const DEFAULT_DECISIONS_SENT: usize = 20;

/// Shortest accepted write token: a guessable token protects nothing.
pub const MIN_TOKEN_LEN: usize = 8;

/// Why the HTTP server could not start.
#[derive(Debug, Error)]
pub enum HttpError {
    #[error(
        "refusing to serve HTTP on non-loopback address {0} without a write token \
         (pass --token or set {TOKEN_ENV})"
    )]
    TokenRequired(SocketAddr),
    #[error(
        "refusing to serve the write token over plain HTTP on non-loopback address {0}: anyone \
         on the network path could read it, and every frame. Give --tls-cert and --tls-key \
         (PEM), or, behind a TLS-terminating reverse proxy on this machine, pass --insecure-http"
    )]
    InsecureHttp(SocketAddr),
    #[error("TLS: {0}")]
    Tls(#[from] TlsError),
    #[error("the write token must be at least {MIN_TOKEN_LEN} characters")]
    TokenTooShort,
    #[error("HTTP limit out of range: {0}")]
    Range(String),
    #[error("HTTP I/O on {addr}: {source}")]
    Io {
        addr: SocketAddr,
        source: std::io::Error,
    },
}

/// Everything the HTTP server is configured with; see the `DEFAULT_*` constants for why each
/// default is what it is.
#[derive(Clone)]
pub struct HttpConfig {
    /// Bearer token that every write request (PUT/POST/DELETE) must carry. Required when the
    /// listener is not on a loopback address; enforced whenever it is set.
    pub token: Option<String>,
    pub body_limit_bytes: usize,
    pub max_ws_clients: usize,
    pub ws_stats_interval: Duration,
    pub ws_send_timeout: Duration,
    pub ws_max_incoming_bytes: usize,
    pub decisions_sent: usize,
    /// HTTPS with this certificate (`[tls]`); `None`: plain HTTP.
    pub tls: Option<TlsConfig>,
    /// Origins besides the server's own that may change state and open the WebSocket.
    pub allowed_origins: Vec<Origin>,
    /// Allow a token over plain HTTP off loopback (`--insecure-http`).
    pub insecure_http: bool,
}

impl std::fmt::Debug for HttpConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print the token.
        f.debug_struct("HttpConfig")
            .field("token", &self.token.as_ref().map(|_| "<set>"))
            .field("body_limit_bytes", &self.body_limit_bytes)
            .field("max_ws_clients", &self.max_ws_clients)
            .field("ws_stats_interval", &self.ws_stats_interval)
            .field("ws_send_timeout", &self.ws_send_timeout)
            .field("ws_max_incoming_bytes", &self.ws_max_incoming_bytes)
            .field("decisions_sent", &self.decisions_sent)
            .field("tls", &self.tls)
            .field("allowed_origins", &self.allowed_origins)
            .field("insecure_http", &self.insecure_http)
            .finish()
    }
}

impl Default for HttpConfig {
    fn default() -> Self {
        HttpConfig {
            token: None,
            body_limit_bytes: DEFAULT_BODY_LIMIT_BYTES,
            max_ws_clients: DEFAULT_MAX_WS_CLIENTS,
            ws_stats_interval: Duration::from_millis(DEFAULT_WS_STATS_INTERVAL_MS),
            ws_send_timeout: Duration::from_secs_f64(DEFAULT_WS_SEND_TIMEOUT_S),
            ws_max_incoming_bytes: DEFAULT_WS_MAX_INCOMING_BYTES,
            decisions_sent: DEFAULT_DECISIONS_SENT,
            tls: None,
            allowed_origins: Vec::new(),
            insecure_http: false,
        }
    }
}

/// Command-line flags of the HTTP server, for `#[command(flatten)]` in the server binary.
/// (The address itself is the server's `http_listen` setting.)
#[derive(Debug, Clone, clap::Args)]
pub struct HttpArgs {
    /// Bearer token required by every write endpoint (PUT /api/scene). Mandatory when the HTTP
    /// address is not loopback; when set it is enforced on loopback too.
    #[arg(long, env = TOKEN_ENV, hide_env_values = true)]
    pub token: Option<String>,
    /// Largest accepted HTTP request body in bytes (larger requests get 413).
    #[arg(long, default_value_t = DEFAULT_BODY_LIMIT_BYTES)]
    pub http_body_limit: usize,
    /// Most dashboard WebSocket clients at once (further ones get 503).
    #[arg(long, default_value_t = DEFAULT_MAX_WS_CLIENTS)]
    pub ws_max_clients: usize,
    /// Interval of the statistics messages on the WebSocket, milliseconds.
    #[arg(long, default_value_t = DEFAULT_WS_STATS_INTERVAL_MS)]
    pub ws_stats_interval_ms: u64,
    /// Seconds a WebSocket send may take before the client is dropped.
    #[arg(long, default_value_t = DEFAULT_WS_SEND_TIMEOUT_S)]
    pub ws_send_timeout_s: f64,
}

impl HttpArgs {
    pub fn to_config(&self) -> Result<HttpConfig, HttpError> {
        let cfg = HttpConfig {
            token: self.token.clone().filter(|t| !t.is_empty()),
            body_limit_bytes: self.http_body_limit,
            max_ws_clients: self.ws_max_clients,
            ws_stats_interval: Duration::from_millis(self.ws_stats_interval_ms),
            ws_send_timeout: if self.ws_send_timeout_s > 0.0
                && self.ws_send_timeout_s <= MAX_WS_SEND_TIMEOUT_S
            {
                Duration::from_secs_f64(self.ws_send_timeout_s)
            } else {
                return Err(HttpError::Range(format!(
                    "--ws-send-timeout-s = {} must be in (0, {MAX_WS_SEND_TIMEOUT_S}] seconds",
                    self.ws_send_timeout_s
                )));
            },
            ..HttpConfig::default()
        };
        cfg.validate()?;
        Ok(cfg)
    }
}

impl HttpConfig {
    /// Checks every limit's range.
    pub fn validate(&self) -> Result<(), HttpError> {
        let ms = |d: Duration| d.as_millis();
        [
            in_range("--http-body-limit", self.body_limit_bytes, 256, 64 << 20),
            in_range("--ws-max-clients", self.max_ws_clients, 1, 10_000),
            in_range(
                "--ws-stats-interval-ms",
                ms(self.ws_stats_interval),
                50,
                60_000,
            ),
            in_range(
                "ws send timeout (ms)",
                ms(self.ws_send_timeout),
                1,
                u128::MAX,
            ),
            in_range(
                "ws incoming message limit",
                self.ws_max_incoming_bytes,
                64,
                1 << 20,
            ),
        ]
        .into_iter()
        .collect::<Result<(), String>>()
        .map_err(HttpError::Range)?;
        if let Some(t) = &self.token
            && t.chars().count() < MIN_TOKEN_LEN
        {
            return Err(HttpError::TokenTooShort);
        }
        Ok(())
    }

    /// Takes TLS, the allowed origins and `insecure_http` from the server's config (`[tls]`,
    /// `[access]`, or their flags).
    pub fn with_access(
        mut self,
        tls: &TlsConfig,
        access: &AccessConfig,
    ) -> Result<Self, HttpError> {
        tls.validate().map_err(HttpError::Range)?;
        self.tls = tls.enabled().then(|| tls.clone());
        self.allowed_origins = access
            .allowed_origins
            .iter()
            .map(|o| {
                Origin::parse(o).map_err(|e| HttpError::Range(format!("--allowed-origin {e}")))
            })
            .collect::<Result<_, _>>()?;
        self.insecure_http = access.insecure_http;
        Ok(self)
    }

    /// Refuses a non-loopback address without a token, and a token in clear off loopback
    /// unless `insecure_http` says so.
    pub fn check_bind(&self, addr: SocketAddr) -> Result<(), HttpError> {
        self.validate()?;
        if addr.ip().is_loopback() {
            return Ok(());
        }
        if self.token.is_none() {
            return Err(HttpError::TokenRequired(addr));
        }
        if self.tls.is_none() && !self.insecure_http {
            return Err(HttpError::InsecureHttp(addr));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_loopback_needs_a_token() {
        let open: SocketAddr = "0.0.0.0:8080".parse().unwrap();
        let lo: SocketAddr = "127.0.0.1:8080".parse().unwrap();
        let lo6: SocketAddr = "[::1]:8080".parse().unwrap();
        let cfg = HttpConfig::default();
        assert!(matches!(
            cfg.check_bind(open),
            Err(HttpError::TokenRequired(_))
        ));
        cfg.check_bind(lo).unwrap();
        cfg.check_bind(lo6).unwrap();
        let with = HttpConfig {
            token: Some("0123456789abcdef".into()),
            ..HttpConfig::default()
        };
        // A token in clear off loopback needs TLS or an explicit --insecure-http.
        let e = with.check_bind(open).unwrap_err();
        assert!(matches!(e, HttpError::InsecureHttp(_)), "{e}");
        assert!(e.to_string().contains("--insecure-http"), "{e}");
        let insecure = HttpConfig {
            insecure_http: true,
            ..with.clone()
        };
        insecure.check_bind(open).unwrap();
        let tls = HttpConfig {
            tls: Some(TlsConfig {
                cert: Some("c.pem".into()),
                key: Some("k.pem".into()),
                ..TlsConfig::default()
            }),
            ..with.clone()
        };
        tls.check_bind(open).unwrap();
        with.check_bind(lo).unwrap();
        let short = HttpConfig {
            token: Some("abc".into()),
            ..HttpConfig::default()
        };
        assert!(matches!(
            short.check_bind(lo),
            Err(HttpError::TokenTooShort)
        ));
        assert!(!format!("{with:?}").contains("0123456789abcdef"));
    }

    #[test]
    fn limits_are_range_checked() {
        let bad: [fn(&mut HttpConfig); 3] = [
            |c| c.body_limit_bytes = 10,
            |c| c.max_ws_clients = 0,
            |c| c.ws_stats_interval = Duration::from_millis(1),
        ];
        for set in bad {
            let mut c = HttpConfig::default();
            set(&mut c);
            assert!(c.validate().is_err(), "{c:?}");
        }
        HttpConfig::default().validate().unwrap();
    }
}
