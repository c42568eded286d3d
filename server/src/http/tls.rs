//! TLS for the dashboard, its API and its WebSocket: rustls (TLS 1.2 and 1.3, the ring
//! provider's safe defaults), a PEM certificate chain and private key, reloaded without a
//! restart.
//!
//! The certificate in use sits behind [`Certificates`], rustls's certificate resolver: every new
//! handshake takes the current one, so a reload (SIGHUP, or the files changing on disk, checked
//! every `tls.reload_poll_s`) applies to the next connection while open connections, the
//! render loop and ingest go on untouched. A reload that fails (a half-written file, a key that
//! does not match) keeps the old certificate, and is logged and counted.
//!
//! Handshakes run in their own tasks, bounded in number ([`MAX_PENDING_HANDSHAKES`]) and in
//! time (`tls.handshake_timeout_s`), so a client that opens a connection and says nothing holds
//! up no one; the finished streams are handed to `axum::serve` through [`TlsListener`].

use std::io;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, SystemTime};

use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use rustls::server::{ClientHello, ResolvesServerCert};
use rustls::sign::CertifiedKey;
use serde::{Deserialize, Serialize};
use thiserror::Error;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{Semaphore, mpsc};
use tokio_rustls::TlsAcceptor;
use tokio_rustls::server::TlsStream;
use tokio_util::sync::CancellationToken;

use super::state::HttpCounters;
use crate::config::read_bounded;

/// Default interval of the check for changed certificate files (seconds).
pub const DEFAULT_RELOAD_POLL_S: f64 = 5.0;
/// Default time a client has to complete the TLS handshake (seconds).
pub const DEFAULT_HANDSHAKE_TIMEOUT_S: f64 = 10.0;
/// Handshakes in progress at once; further connections wait in the kernel's accept queue.
pub const MAX_PENDING_HANDSHAKES: usize = 64;
/// Largest accepted PEM file (a chain of a few certificates is a few KiB).
pub const MAX_PEM_BYTES: u64 = 1 << 20;

/// The `[tls]` table of the config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TlsConfig {
    /// PEM certificate chain (server certificate first). With `key`, the dashboard, the API and
    /// the WebSocket are served over HTTPS only.
    pub cert: Option<PathBuf>,
    /// PEM private key (PKCS#8, PKCS#1 RSA or SEC1 EC) of the certificate.
    pub key: Option<PathBuf>,
    /// How often the files are checked for changes and reloaded (seconds; 0: only on SIGHUP).
    pub reload_poll_s: f64,
    /// A client that has not completed the handshake after this long is dropped (seconds).
    pub handshake_timeout_s: f64,
}

impl Default for TlsConfig {
    fn default() -> Self {
        TlsConfig {
            cert: None,
            key: None,
            reload_poll_s: DEFAULT_RELOAD_POLL_S,
            handshake_timeout_s: DEFAULT_HANDSHAKE_TIMEOUT_S,
        }
    }
}

impl TlsConfig {
    /// Checks that certificate and key come together and the times are in range.
    pub fn validate(&self) -> Result<(), String> {
        match (&self.cert, &self.key) {
            (Some(_), None) => {
                return Err("tls.cert (--tls-cert) is set but tls.key (--tls-key) is not".into());
            }
            (None, Some(_)) => {
                return Err("tls.key (--tls-key) is set but tls.cert (--tls-cert) is not".into());
            }
            _ => {}
        }
        if !(0.0..=3600.0).contains(&self.reload_poll_s) {
            return Err(format!(
                "tls.reload_poll_s (--tls-reload-poll) = {} must be in [0, 3600] seconds (0: reload \
                 on SIGHUP only)",
                self.reload_poll_s
            ));
        }
        if !(self.handshake_timeout_s > 0.0 && self.handshake_timeout_s <= 300.0) {
            return Err(format!(
                "tls.handshake_timeout_s (--tls-handshake-timeout) = {} must be in (0, 300] seconds",
                self.handshake_timeout_s
            ));
        }
        Ok(())
    }

    /// Whether TLS is configured.
    pub fn enabled(&self) -> bool {
        self.cert.is_some() && self.key.is_some()
    }
}

/// Command-line flags of [`TlsConfig`], for `#[command(flatten)]` in the server binary.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct TlsArgs {
    /// Serve the dashboard, API and WebSocket over HTTPS with this PEM certificate chain
    /// (with --tls-key). Reloaded on SIGHUP and when the file changes.
    #[arg(long, value_name = "FILE")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of --tls-cert (PKCS#8, PKCS#1 RSA or SEC1 EC).
    #[arg(long, value_name = "FILE")]
    pub tls_key: Option<PathBuf>,
    /// Check the certificate files for changes every this many seconds (0: only on SIGHUP)
    /// [default: 5].
    #[arg(long, value_name = "SECONDS")]
    pub tls_reload_poll: Option<f64>,
    /// Drop a client that has not completed the TLS handshake after this long (seconds)
    /// [default: 10].
    #[arg(long, value_name = "SECONDS")]
    pub tls_handshake_timeout: Option<f64>,
}

impl TlsArgs {
    /// Puts the flags that were given over the config file's values.
    pub fn apply(&self, c: &mut TlsConfig) {
        crate::set_given!(c.cert, self.tls_cert.clone().map(Some));
        crate::set_given!(c.key, self.tls_key.clone().map(Some));
        crate::set_given!(c.reload_poll_s, self.tls_reload_poll);
        crate::set_given!(c.handshake_timeout_s, self.tls_handshake_timeout);
    }
}

/// Why a certificate or key could not be used; each names the flag and the file.
#[derive(Debug, Error)]
pub enum TlsError {
    #[error("{flag} {path}: {reason}")]
    File {
        flag: &'static str,
        path: String,
        reason: String,
    },
    #[error("--tls-key {key} does not belong to the certificate in --tls-cert {cert}: {reason}")]
    Mismatch {
        cert: String,
        key: String,
        reason: String,
    },
    #[error("TLS listener on {addr}: {source}")]
    Io { addr: SocketAddr, source: io::Error },
}

fn file_error(flag: &'static str, path: &Path, reason: impl ToString) -> TlsError {
    TlsError::File {
        flag,
        path: path.display().to_string(),
        reason: reason.to_string(),
    }
}

/// Reads and checks a certificate chain and its key.
pub fn load_certified_key(cert: &Path, key: &Path) -> Result<Arc<CertifiedKey>, TlsError> {
    let cert_pem =
        read_bounded(cert, MAX_PEM_BYTES).map_err(|e| file_error("--tls-cert", cert, e))?;
    let chain = CertificateDer::pem_slice_iter(cert_pem.as_bytes())
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| file_error("--tls-cert", cert, format!("not PEM: {e}")))?;
    if chain.is_empty() {
        return Err(file_error(
            "--tls-cert",
            cert,
            "no CERTIFICATE block in the PEM file",
        ));
    }
    let key_pem = read_bounded(key, MAX_PEM_BYTES).map_err(|e| file_error("--tls-key", key, e))?;
    let private = PrivateKeyDer::from_pem_slice(key_pem.as_bytes()).map_err(|e| {
        file_error(
            "--tls-key",
            key,
            format!("no PRIVATE KEY, RSA PRIVATE KEY or EC PRIVATE KEY block ({e})"),
        )
    })?;
    CertifiedKey::from_der(chain, private, &provider())
        .map(Arc::new)
        .map_err(|e| TlsError::Mismatch {
            cert: cert.display().to_string(),
            key: key.display().to_string(),
            reason: e.to_string(),
        })
}

/// The crypto provider: *ring*'s, with rustls's default cipher suites and key exchange groups
/// (X25519, P-256, P-384). rustls marks it deprecated because it has no post-quantum key
/// exchange (that needs the aws-lc-rs provider, a much heavier C build); it is what builds on
/// every machine this project targets with nothing but a C compiler.
#[allow(deprecated)]
fn provider() -> rustls::crypto::CryptoProvider {
    rustls::crypto::ring::default_provider()
}

/// Modification time and length of a file, to notice a change.
type Stamp = Option<(SystemTime, u64)>;

fn stamp(p: &Path) -> Stamp {
    let m = std::fs::metadata(p).ok()?;
    Some((m.modified().ok()?, m.len()))
}

/// The certificate new handshakes use, swapped by [`Certificates::reload`].
#[derive(Debug)]
pub struct Certificates {
    current: RwLock<Arc<CertifiedKey>>,
    cert: PathBuf,
    key: PathBuf,
    stamps: Mutex<(Stamp, Stamp)>,
}

impl Certificates {
    /// Loads the files, or fails naming the flag and the file.
    pub fn load(cert: &Path, key: &Path) -> Result<Certificates, TlsError> {
        let stamps = (stamp(cert), stamp(key));
        Ok(Certificates {
            current: RwLock::new(load_certified_key(cert, key)?),
            cert: cert.to_owned(),
            key: key.to_owned(),
            stamps: Mutex::new(stamps),
        })
    }

    /// Reads the files again; on success new handshakes use them, on failure the old
    /// certificate stays.
    pub fn reload(&self) -> Result<(), TlsError> {
        *self.stamps.lock().unwrap_or_else(|p| p.into_inner()) =
            (stamp(&self.cert), stamp(&self.key));
        let fresh = load_certified_key(&self.cert, &self.key)?;
        *self.current.write().unwrap_or_else(|p| p.into_inner()) = fresh;
        Ok(())
    }

    /// Whether either file changed since it was last read.
    pub fn changed_on_disk(&self) -> bool {
        let now = (stamp(&self.cert), stamp(&self.key));
        *self.stamps.lock().unwrap_or_else(|p| p.into_inner()) != now
    }

    /// The DER of the certificate now in use (its first in the chain).
    pub fn current_der(&self) -> Vec<u8> {
        let c = self.current.read().unwrap_or_else(|p| p.into_inner());
        c.cert.first().map(|d| d.to_vec()).unwrap_or_default()
    }
}

impl ResolvesServerCert for Certificates {
    fn resolve(&self, _hello: ClientHello<'_>) -> Option<Arc<CertifiedKey>> {
        Some(
            self.current
                .read()
                .unwrap_or_else(|p| p.into_inner())
                .clone(),
        )
    }
}

/// A configured TLS side: the certificates, the acceptor built on them and the timing.
#[derive(Clone)]
pub struct Tls {
    pub certificates: Arc<Certificates>,
    acceptor: TlsAcceptor,
    handshake_timeout: Duration,
    reload_poll: Option<Duration>,
}

impl std::fmt::Debug for Tls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Tls")
            .field("certificates", &self.certificates)
            .field("handshake_timeout", &self.handshake_timeout)
            .field("reload_poll", &self.reload_poll)
            .finish_non_exhaustive()
    }
}

impl Tls {
    /// Loads the configured certificate; `None` when TLS is not configured.
    pub fn load(c: &TlsConfig) -> Result<Option<Tls>, TlsError> {
        let (Some(cert), Some(key)) = (&c.cert, &c.key) else {
            return Ok(None);
        };
        let certificates = Arc::new(Certificates::load(cert, key)?);
        let mut config = rustls::ServerConfig::builder_with_provider(Arc::new(provider()))
            .with_safe_default_protocol_versions()
            .map_err(|e| file_error("--tls-cert", cert, e))?
            .with_no_client_auth()
            .with_cert_resolver(certificates.clone());
        // axum serves HTTP/1.1 (the WebSocket upgrade needs it).
        config.alpn_protocols = vec![b"http/1.1".to_vec()];
        Ok(Some(Tls {
            certificates,
            acceptor: TlsAcceptor::from(Arc::new(config)),
            handshake_timeout: Duration::from_secs_f64(c.handshake_timeout_s),
            reload_poll: (c.reload_poll_s > 0.0).then(|| Duration::from_secs_f64(c.reload_poll_s)),
        }))
    }

    /// Reloads and counts (and logs) the outcome.
    fn reload(&self, why: &str, counters: &HttpCounters) {
        match self.certificates.reload() {
            Ok(()) => {
                counters.tls_reloads_total.fetch_add(1, Ordering::Relaxed);
                tracing::info!(cert = %self.certificates.cert.display(), %why, "TLS certificate reloaded");
            }
            Err(e) => {
                counters
                    .tls_reload_failures_total
                    .fetch_add(1, Ordering::Relaxed);
                tracing::error!(error = %e, %why, "TLS certificate reload failed; the previous certificate stays in use");
            }
        }
    }

    /// Serves TLS on `tcp` until `cancel`: accepts, runs the handshakes (bounded), watches the
    /// certificate files and SIGHUP.
    pub fn listen(
        self,
        tcp: TcpListener,
        counters: Arc<HttpCounters>,
        cancel: CancellationToken,
    ) -> Result<TlsListener, TlsError> {
        let local = tcp.local_addr().map_err(|source| TlsError::Io {
            addr: SocketAddr::from(([0, 0, 0, 0], 0)),
            source,
        })?;
        let (tx, rx) = mpsc::channel(MAX_PENDING_HANDSHAKES);
        let tls = Arc::new(self);
        tokio::spawn(accept_loop(
            tcp,
            tls.clone(),
            tx,
            counters.clone(),
            cancel.clone(),
        ));
        tokio::spawn(watch(tls, counters, cancel));
        Ok(TlsListener { rx, local })
    }
}

async fn accept_loop(
    tcp: TcpListener,
    tls: Arc<Tls>,
    tx: mpsc::Sender<(TlsStream<TcpStream>, SocketAddr)>,
    counters: Arc<HttpCounters>,
    cancel: CancellationToken,
) {
    let pending = Arc::new(Semaphore::new(MAX_PENDING_HANDSHAKES));
    loop {
        let permit = tokio::select! {
            _ = cancel.cancelled() => return,
            p = pending.clone().acquire_owned() => match p {
                Ok(p) => p,
                Err(_) => return,
            },
        };
        let (socket, peer) = tokio::select! {
            _ = cancel.cancelled() => return,
            r = tcp.accept() => match r {
                Ok(x) => x,
                Err(e) => {
                    tracing::warn!(error = %e, "HTTPS accept failed");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
        };
        let (tls, tx, counters) = (tls.clone(), tx.clone(), counters.clone());
        tokio::spawn(async move {
            let _permit = permit;
            let _ = socket.set_nodelay(true);
            match tokio::time::timeout(tls.handshake_timeout, tls.acceptor.accept(socket)).await {
                Ok(Ok(stream)) => {
                    counters
                        .tls_handshakes_total
                        .fetch_add(1, Ordering::Relaxed);
                    let _ = tx.send((stream, peer)).await;
                }
                Ok(Err(e)) => {
                    counters
                        .tls_handshake_failures_total
                        .fetch_add(1, Ordering::Relaxed);
                    tracing::debug!(%peer, error = %e, "TLS handshake failed");
                }
                Err(_) => {
                    counters
                        .tls_handshake_failures_total
                        .fetch_add(1, Ordering::Relaxed);
                    tracing::debug!(%peer, "TLS handshake timed out");
                }
            }
        });
    }
}

/// Reloads on SIGHUP and when the files change, until `cancel`.
async fn watch(tls: Arc<Tls>, counters: Arc<HttpCounters>, cancel: CancellationToken) {
    #[cfg(unix)]
    let mut hup = match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::hangup()) {
        Ok(s) => Some(s),
        Err(e) => {
            tracing::warn!(error = %e, "no SIGHUP handler: the certificate reloads only when its files change");
            None
        }
    };
    let poll = tls.reload_poll;
    loop {
        #[cfg(unix)]
        let hangup = async {
            match hup.as_mut() {
                Some(s) => {
                    s.recv().await;
                }
                None => std::future::pending::<()>().await,
            }
        };
        #[cfg(not(unix))]
        let hangup = std::future::pending::<()>();
        let tick = async {
            match poll {
                Some(p) => tokio::time::sleep(p).await,
                None => std::future::pending::<()>().await,
            }
        };
        tokio::select! {
            _ = cancel.cancelled() => return,
            _ = hangup => tls.reload("SIGHUP", &counters),
            _ = tick => {
                if tls.certificates.changed_on_disk() {
                    tls.reload("files changed", &counters);
                }
            }
        }
    }
}

/// The finished TLS connections, as `axum::serve` takes them.
#[derive(Debug)]
pub struct TlsListener {
    rx: mpsc::Receiver<(TlsStream<TcpStream>, SocketAddr)>,
    local: SocketAddr,
}

impl axum::serve::Listener for TlsListener {
    type Io = TlsStream<TcpStream>;
    type Addr = SocketAddr;

    async fn accept(&mut self) -> (Self::Io, Self::Addr) {
        match self.rx.recv().await {
            Some(c) => c,
            // The accept loop ended (shutdown): axum's graceful shutdown finishes the rest.
            None => std::future::pending().await,
        }
    }

    fn local_addr(&self) -> io::Result<Self::Addr> {
        Ok(self.local)
    }
}
