//! The dashboard's files, embedded in the binary at compile time.
//!
//! Serving is a lookup in a fixed table of exact paths: there is no filesystem access at run
//! time, so no request path (`/../Cargo.toml`, `/%2e%2e/…`, `/vendor/..%2fx`) can reach a file
//! that is not in [`ASSETS`]; anything else is a 404.

use axum::http::{HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};

/// One embedded file.
#[derive(Debug, Clone, Copy)]
pub struct Asset {
    /// Request path, exactly.
    pub path: &'static str,
    pub content_type: &'static str,
    pub body: &'static [u8],
}

const HTML: &str = "text/html; charset=utf-8";
const JS: &str = "text/javascript; charset=utf-8";
const CSS: &str = "text/css; charset=utf-8";
const TEXT: &str = "text/plain; charset=utf-8";

const fn asset(path: &'static str, content_type: &'static str, body: &'static [u8]) -> Asset {
    Asset {
        path,
        content_type,
        body,
    }
}

/// Every file the dashboard serves.
pub const ASSETS: &[Asset] = &[
    asset("/", HTML, include_bytes!("../../dashboard/index.html")),
    asset("/app.js", JS, include_bytes!("../../dashboard/app.js")),
    asset(
        "/lights.js",
        JS,
        include_bytes!("../../dashboard/lights.js"),
    ),
    asset("/app.css", CSS, include_bytes!("../../dashboard/app.css")),
    asset("/audit.js", JS, include_bytes!("../../dashboard/audit.js")),
    asset(
        "/review.js",
        JS,
        include_bytes!("../../dashboard/review.js"),
    ),
    asset(
        "/review.css",
        CSS,
        include_bytes!("../../dashboard/review.css"),
    ),
    asset(
        "/vendor/uPlot.iife.min.js",
        JS,
        include_bytes!("../../dashboard/vendor/uPlot.iife.min.js"),
    ),
    asset(
        "/vendor/uPlot.min.css",
        CSS,
        include_bytes!("../../dashboard/vendor/uPlot.min.css"),
    ),
    asset(
        "/vendor/uPlot.LICENSE",
        TEXT,
        include_bytes!("../../dashboard/vendor/uPlot.LICENSE"),
    ),
];

/// The page's Content-Security-Policy: everything from this origin only, frames as blob URLs,
/// the WebSocket back to this host; no inline scripts.
pub const CSP: &str = "default-src 'self'; script-src 'self'; style-src 'self' 'unsafe-inline'; \
     img-src 'self' blob: data:; connect-src 'self' ws: wss:; frame-ancestors 'none'; \
     base-uri 'none'; form-action 'none'";

pub fn find(path: &str) -> Option<&'static Asset> {
    ASSETS.iter().find(|a| a.path == path)
}

/// The response for an embedded file.
pub fn response(asset: &Asset) -> Response {
    let mut r = (StatusCode::OK, asset.body).into_response();
    let h = r.headers_mut();
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static(asset.content_type),
    );
    h.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CSP),
    );
    h.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    // The files change with the binary only; a restart with a new binary must not show a stale
    // page, so revalidate (they are small).
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    r
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_is_complete_and_exact() {
        assert!(find("/").is_some());
        assert!(find("/app.js").is_some());
        assert!(find("/index.html").is_none());
        assert!(find("/../Cargo.toml").is_none());
        assert!(find("/vendor/../app.js").is_none());
        for a in ASSETS {
            assert!(!a.body.is_empty(), "{} is empty", a.path);
        }
        let html = std::str::from_utf8(find("/").unwrap().body).unwrap();
        for a in ASSETS
            .iter()
            .filter(|a| a.path.ends_with(".js") || a.path.ends_with(".css"))
        {
            assert!(
                html.contains(&a.path[1..]),
                "index.html does not load {}",
                a.path
            );
        }
    }
}
