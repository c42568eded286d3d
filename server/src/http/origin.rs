//! The origin check: a browser page from another origin must not change the server's state or
//! open its live feed, whatever the page's JavaScript tries.
//!
//! Browsers send `Origin` on every cross-origin request and on every WebSocket handshake, and a
//! page cannot forge it. State-changing requests (anything but GET/HEAD/OPTIONS) and WebSocket
//! upgrades that carry an `Origin` other than the server's own (the scheme this listener serves
//! with the request's `Host`) or one configured in `access.allowed_origins` are answered 403 and
//! counted (`echo4d_http_origin_refused_total`). Requests without `Origin` (curl, scripts, the
//! Prometheus scraper) are not browsers' and pass on to the token check. No response carries
//! CORS headers: cross-origin reads stay closed.

use std::fmt;
use std::sync::atomic::Ordering;

use axum::extract::{Request, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::auth::is_write;
use super::error::ApiError;
use super::state::AppState;

/// A web origin: scheme, host and port (the scheme's default port when none is written).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Origin {
    scheme: &'static str,
    host: String,
    port: u16,
}

fn default_port(scheme: &str) -> u16 {
    if scheme == "https" { 443 } else { 80 }
}

/// Splits `host[:port]` / `[v6][:port]`; the port, when written, must be a number.
fn split_authority(a: &str) -> Option<(&str, Option<u16>)> {
    if a.is_empty() {
        return None;
    }
    let (host, port) = if a.starts_with('[') {
        let end = a.find(']')?;
        let (h, rest) = a.split_at(end + 1);
        match rest {
            "" => (h, None),
            r => (h, Some(r.strip_prefix(':')?)),
        }
    } else {
        match a.rsplit_once(':') {
            Some((h, p)) => (h, Some(p)),
            None => (a, None),
        }
    };
    if host.is_empty() || host.contains(['/', '?', '#', '@', ' ']) {
        return None;
    }
    let port = match port {
        None => None,
        Some(p) => Some(p.parse().ok()?),
    };
    Some((host, port))
}

impl Origin {
    /// Parses `http(s)://host[:port]` (no path, as browsers send it).
    pub fn parse(s: &str) -> Result<Origin, String> {
        let bad = || format!("{s:?} is not an origin (scheme://host[:port], no path)");
        let (scheme, rest) = s.split_once("://").ok_or_else(bad)?;
        let scheme = match scheme.to_ascii_lowercase().as_str() {
            "http" => "http",
            "https" => "https",
            _ => return Err(format!("{s:?}: an origin's scheme is http or https")),
        };
        let (host, port) = split_authority(rest).ok_or_else(bad)?;
        Ok(Origin {
            scheme,
            host: host.to_ascii_lowercase(),
            port: port.unwrap_or_else(|| default_port(scheme)),
        })
    }

    /// The origin a page of this server has: `scheme` and the request's `Host` header.
    pub fn own(scheme: &'static str, host: &str) -> Option<Origin> {
        let (h, port) = split_authority(host.trim())?;
        Some(Origin {
            scheme,
            host: h.to_ascii_lowercase(),
            port: port.unwrap_or_else(|| default_port(scheme)),
        })
    }
}

impl fmt::Display for Origin {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.port == default_port(self.scheme) {
            write!(f, "{}://{}", self.scheme, self.host)
        } else {
            write!(f, "{}://{}:{}", self.scheme, self.host, self.port)
        }
    }
}

/// Whether the request is a WebSocket handshake.
fn is_upgrade(h: &HeaderMap) -> bool {
    h.get(header::UPGRADE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.eq_ignore_ascii_case("websocket"))
}

/// Whether `origin` (the header's text) may change state on a server reached as `host` over
/// `scheme`.
pub fn allowed(origin: &str, scheme: &'static str, host: Option<&str>, listed: &[Origin]) -> bool {
    let Ok(o) = Origin::parse(origin) else {
        // `null` (sandboxed frames, file: pages) and anything unparsable.
        return false;
    };
    if host.and_then(|h| Origin::own(scheme, h)).as_ref() == Some(&o) {
        return true;
    }
    listed.contains(&o)
}

/// Middleware: refuses state changes and WebSocket upgrades from foreign origins.
pub async fn guard(State(state): State<AppState>, req: Request, next: Next) -> Response {
    let h = req.headers();
    if !(is_write(req.method()) || is_upgrade(h)) {
        return next.run(req).await;
    }
    let Some(origin) = h.get(header::ORIGIN) else {
        return next.run(req).await;
    };
    let origin = origin.to_str().unwrap_or("(not text)");
    let scheme = if state.cfg.tls.is_some() {
        "https"
    } else {
        "http"
    };
    let host = h.get(header::HOST).and_then(|v| v.to_str().ok());
    if allowed(origin, scheme, host, &state.cfg.allowed_origins) {
        return next.run(req).await;
    }
    state
        .counters
        .origin_refused_total
        .fetch_add(1, Ordering::Relaxed);
    let own = host
        .and_then(|h| Origin::own(scheme, h))
        .map_or_else(|| "(no Host)".to_owned(), |o| o.to_string());
    let what = if is_upgrade(h) {
        "WebSocket connections"
    } else {
        "requests that change state"
    };
    let origin: String = origin.chars().take(200).collect();
    tracing::warn!(%origin, "cross-origin request refused");
    ApiError::new(
        StatusCode::FORBIDDEN,
        format!(
            "cross-origin {what} are refused: Origin {origin} is neither this server's own \
             ({own}) nor one of --allowed-origin"
        ),
    )
    .into_response()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn origins_parse_and_compare_with_default_ports() {
        let o = Origin::parse("https://Echo.Example.org").unwrap();
        assert_eq!(o, Origin::parse("https://echo.example.org:443").unwrap());
        assert_eq!(o.to_string(), "https://echo.example.org");
        assert_eq!(
            Origin::parse("http://[::1]:8080").unwrap().to_string(),
            "http://[::1]:8080"
        );
        for bad in [
            "null",
            "echo.example.org",
            "ftp://x",
            "https://x/path",
            "https://x:port",
            "https://",
            "https://a@b",
        ] {
            assert!(Origin::parse(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn own_listed_and_foreign_origins() {
        let listed = vec![Origin::parse("https://proxy.example.org").unwrap()];
        let host = Some("127.0.0.1:8080");
        assert!(allowed("http://127.0.0.1:8080", "http", host, &[]));
        assert!(
            !allowed("https://127.0.0.1:8080", "http", host, &[]),
            "scheme"
        );
        assert!(!allowed("http://127.0.0.1:8081", "http", host, &[]), "port");
        assert!(!allowed("http://evil.example", "http", host, &[]));
        assert!(!allowed("null", "http", host, &[]));
        assert!(allowed("https://proxy.example.org", "http", host, &listed));
        assert!(allowed(
            "https://proxy.example.org:443",
            "http",
            host,
            &listed
        ));
        assert!(!allowed("http://proxy.example.org", "http", host, &listed));
        assert!(allowed(
            "https://localhost",
            "https",
            Some("LOCALHOST:443"),
            &[]
        ));
        assert!(!allowed("http://127.0.0.1:8080", "http", None, &[]));
    }
}
