//! Write protection: the bearer token on every write request, and the Host check that keeps a
//! loopback-only dashboard out of reach of DNS-rebinding pages.
//!
//! Reads (the page, GET endpoints, the WebSocket) stay open: they show pictures and numbers.
//! Writes change what the operator sees, so off loopback they need the token, which the server
//! refuses to start without ([`super::config::HttpConfig::check_bind`]).

use std::sync::atomic::Ordering;

use axum::extract::{Request, State};
use axum::http::{HeaderMap, Method, StatusCode, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::error::ApiError;
use super::state::AppState;

/// Whether a request method changes state.
pub(super) fn is_write(m: &Method) -> bool {
    !matches!(*m, Method::GET | Method::HEAD | Method::OPTIONS)
}

/// Compares without an early exit, so the time taken says nothing about how much of a guess
/// was right (the length is not secret: it is in the config).
fn same_secret(a: &[u8], b: &[u8]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The token of an `Authorization: Bearer …` header.
pub fn bearer(headers: &HeaderMap) -> Option<&str> {
    let v = headers.get(header::AUTHORIZATION)?.to_str().ok()?;
    let (scheme, token) = v.trim().split_once(' ')?;
    scheme.eq_ignore_ascii_case("bearer").then(|| token.trim())
}

/// Whether a Host header names this machine's loopback interface (`localhost`, `127.x.x.x`,
/// `[::1]`, with or without a port).
pub fn is_loopback_host(host: &str) -> bool {
    let host = host.trim();
    let name = if let Some(rest) = host.strip_prefix('[') {
        // [v6]:port
        match rest.split_once(']') {
            Some((ip, _)) => ip,
            None => return false,
        }
    } else {
        host.rsplit_once(':').map_or(host, |(h, _)| h)
    };
    if name.eq_ignore_ascii_case("localhost") || name.to_ascii_lowercase().ends_with(".localhost") {
        return true;
    }
    name.parse::<std::net::IpAddr>()
        .is_ok_and(|ip| ip.is_loopback())
}

/// Reads that hand out what was acquired, not only what is shown: the review's exports (a
/// `.seq.nrrd` of the ring's volumes, the frames as PNG/EXR/tar). They need the token as writes
/// do, so that reaching the port is not enough to download patient data.
pub(super) fn is_export(path: &str) -> bool {
    path.starts_with("/api/review/export")
}

/// Middleware: Host check on loopback listeners, bearer token on writes and exports when one is
/// set.
pub async fn guard(State(state): State<AppState>, req: Request, next: Next) -> Response {
    if state.loopback
        && let Some(host) = req.headers().get(header::HOST)
    {
        let ok = host.to_str().is_ok_and(is_loopback_host);
        if !ok {
            return ApiError::new(
                StatusCode::FORBIDDEN,
                "this server listens on loopback only; the Host header must name localhost",
            )
            .into_response();
        }
    }
    if (is_write(req.method()) || is_export(req.uri().path()))
        && let Some(expected) = &state.cfg.token
    {
        let ok =
            bearer(req.headers()).is_some_and(|t| same_secret(t.as_bytes(), expected.as_bytes()));
        if !ok {
            state
                .counters
                .unauthorized_total
                .fetch_add(1, Ordering::Relaxed);
            let mut r = ApiError::new(
                StatusCode::UNAUTHORIZED,
                "write requests and exports need the server's token: Authorization: Bearer <token>",
            )
            .into_response();
            r.headers_mut().insert(
                header::WWW_AUTHENTICATE,
                header::HeaderValue::from_static("Bearer"),
            );
            return r;
        }
    }
    next.run(req).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hosts() {
        for h in [
            "localhost",
            "localhost:8080",
            "127.0.0.1:1",
            "127.1.2.3",
            "[::1]:80",
            "a.localhost",
        ] {
            assert!(is_loopback_host(h), "{h}");
        }
        for h in [
            "evil.example:8080",
            "10.0.0.1",
            "[::2]:80",
            "[::1",
            "localhost.evil.com",
        ] {
            assert!(!is_loopback_host(h), "{h}");
        }
    }

    #[test]
    fn bearer_and_compare() {
        let mut h = HeaderMap::new();
        assert_eq!(bearer(&h), None);
        h.insert(header::AUTHORIZATION, "Bearer  abc ".parse().unwrap());
        assert_eq!(bearer(&h), Some("abc"));
        h.insert(header::AUTHORIZATION, "Basic abc".parse().unwrap());
        assert_eq!(bearer(&h), None);
        assert!(same_secret(b"abc", b"abc"));
        assert!(!same_secret(b"abc", b"abd"));
        assert!(!same_secret(b"abc", b"abcd"));
    }
}
