//! The router and the JSON API handlers.
//!
//! Every error is a JSON object `{"error": "..."}` with a 4xx/5xx status, including the
//! extractor rejections axum would otherwise answer in plain text (bad query, body too large),
//! unknown paths and wrong methods. Scene updates are validated completely (by
//! `SceneRequest::updated`) before anything is applied, so a refused update leaves the running
//! scene exactly as it was.

use std::sync::atomic::Ordering;

use axum::Router;
use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{DefaultBodyLimit, FromRequestParts, Query, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::middleware;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, http::Uri};
use protocol::native::MAX_STREAM_NAME_LEN;
use serde::{Deserialize, Serialize};

use super::bodies::{StreamQuery, options_value, status_body};
use super::error::ApiError;
use super::state::AppState;
use super::{assets, auth, metrics, origin, review, ws};
use crate::handle::SnapshotError;
use crate::scene::{SceneUpdate, SceneUpdateError};

/// Most decisions `GET /api/decisions` returns.
pub const MAX_DECISIONS_LIMIT: usize = 1000;

type ApiResult<T> = Result<T, ApiError>;

/// JSON with `Cache-Control: no-store` (live numbers must not be cached).
pub(super) fn json<T: Serialize + ?Sized>(v: &T) -> Response {
    let mut r = Json(v).into_response();
    r.headers_mut()
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    r
}

/// Bytes with a content type, not cached (the live frame and the ring move on), with the
/// `Content-Disposition` `disposition` when one is given and is a valid header value.
pub(super) fn bytes(data: Vec<u8>, ctype: &'static str, disposition: Option<String>) -> Response {
    let mut r = (StatusCode::OK, data).into_response();
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(ctype));
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    if let Some(v) = disposition.and_then(|d| HeaderValue::from_str(&d).ok()) {
        h.insert(header::CONTENT_DISPOSITION, v);
    }
    r
}

/// Runs a blocking call (resampling, encoding) off the async workers: its error goes through
/// `error`; a task that failed is an internal error naming `what`.
pub(super) async fn blocking<T, E>(
    what: &str,
    f: impl FnOnce() -> Result<T, E> + Send + 'static,
    error: impl FnOnce(E) -> ApiError,
) -> ApiResult<T>
where
    T: Send + 'static,
    E: Send + 'static,
{
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| {
            ApiError::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                format!("{what} task failed: {e}"),
            )
        })?
        .map_err(error)
}

/// The whole HTTP application.
pub fn router(state: AppState) -> Router {
    let limit = state.cfg.body_limit_bytes;
    let mut r = Router::new()
        .route("/api/streams", get(streams))
        .route("/api/status", get(status))
        .route("/api/options", get(options))
        .route("/api/decisions", get(decisions))
        .route("/api/frontier", get(frontier))
        .route("/api/snapshot.png", get(snapshot_png))
        .route("/api/snapshot.exr", get(snapshot_exr))
        .route("/api/scene", get(get_scene).put(put_scene))
        .route("/metrics", get(metrics_text))
        .route("/ws", get(ws::upgrade))
        .merge(review::routes());
    for a in assets::ASSETS {
        r = r.route(a.path, get(move || async move { assets::response(a) }));
    }
    r.fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(limit))
        .layer(middleware::from_fn_with_state(state.clone(), auth::guard))
        .layer(middleware::from_fn_with_state(state.clone(), origin::guard))
        .with_state(state)
}

async fn not_found(uri: Uri) -> ApiError {
    let path: String = uri.path().chars().take(200).collect();
    ApiError::new(StatusCode::NOT_FOUND, format!("no such path: {path}"))
}

async fn method_not_allowed() -> ApiError {
    ApiError::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method not allowed on this path",
    )
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecisionsQuery {
    pub stream: Option<String>,
    pub limit: Option<usize>,
}

/// The stream a request is about: `?stream=NAME` resolved to an existing stream, or the first
/// stream when the query names none.
struct Selected(String);

impl FromRequestParts<AppState> for Selected {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> ApiResult<Self> {
        let Query(q) = Query::<StreamQuery>::from_request_parts(parts, state).await?;
        resolve(state, q.stream.as_deref()).map(Selected)
    }
}

/// Resolves a requested stream name to an existing stream.
pub(super) fn resolve(state: &AppState, stream: Option<&str>) -> ApiResult<String> {
    match stream {
        Some(s) if s.len() > MAX_STREAM_NAME_LEN => Err(ApiError::bad_request(format!(
            "stream name longer than {MAX_STREAM_NAME_LEN} bytes"
        ))),
        Some(s) => {
            if state.handle.scene(s).is_some() {
                Ok(s.to_owned())
            } else {
                Err(ApiError::new(
                    StatusCode::NOT_FOUND,
                    format!("unknown stream {s:?}"),
                ))
            }
        }
        None => state
            .handle
            .first_stream()
            .ok_or_else(|| ApiError::new(StatusCode::NOT_FOUND, "no stream has sent a volume yet")),
    }
}

async fn streams(State(state): State<AppState>) -> Response {
    json(&state.handle.streams())
}

async fn status(State(state): State<AppState>) -> Response {
    json(&status_body(&state))
}

async fn options(State(state): State<AppState>) -> Response {
    json(&options_value(&state))
}

async fn decisions(
    State(state): State<AppState>,
    q: Result<Query<DecisionsQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) = q?;
    let stream = resolve(&state, q.stream.as_deref())?;
    let limit = q.limit.unwrap_or(50);
    if !(1..=MAX_DECISIONS_LIMIT).contains(&limit) {
        return Err(ApiError::bad_request(format!(
            "limit {limit} must be in [1, {MAX_DECISIONS_LIMIT}]"
        )));
    }
    let all = state.handle.decisions(&stream).unwrap_or_default();
    let start = all.len().saturating_sub(limit);
    Ok(json(&all.get(start..).unwrap_or_default()))
}

async fn frontier(State(state): State<AppState>, Selected(stream): Selected) -> Response {
    json(&state.handle.frontier(&stream).unwrap_or_default())
}

fn snapshot_error(e: SnapshotError) -> ApiError {
    match e {
        SnapshotError::UnknownStream(s) => {
            ApiError::new(StatusCode::NOT_FOUND, format!("unknown stream {s:?}"))
        }
        SnapshotError::NoFrame(s) => ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            format!("stream {s:?} has no rendered frame yet"),
        ),
        SnapshotError::Encode(e) => ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("snapshot encoding failed: {e}"),
        ),
    }
}

#[derive(Debug, Clone, Copy)]
enum SnapshotKind {
    Png,
    Exr,
}

async fn snapshot(state: AppState, stream: String, kind: SnapshotKind) -> ApiResult<Response> {
    let handle = state.handle.clone();
    let name = stream.clone();
    // Encoding a large frame takes milliseconds: off the async workers.
    let encode = move || match kind {
        SnapshotKind::Png => handle.snapshot_png(&name),
        SnapshotKind::Exr => handle.snapshot_exr(&name),
    };
    let data = blocking("snapshot", encode, snapshot_error).await?;
    let (ctype, ext) = match kind {
        SnapshotKind::Png => ("image/png", "png"),
        SnapshotKind::Exr => ("image/x-exr", "exr"),
    };
    let safe = crate::record::safe_name(&stream);
    let disposition = format!("inline; filename=\"{safe}.{ext}\"");
    Ok(bytes(data, ctype, Some(disposition)))
}

async fn snapshot_png(State(state): State<AppState>, Selected(s): Selected) -> ApiResult<Response> {
    snapshot(state, s, SnapshotKind::Png).await
}

async fn snapshot_exr(State(state): State<AppState>, Selected(s): Selected) -> ApiResult<Response> {
    snapshot(state, s, SnapshotKind::Exr).await
}

async fn get_scene(
    State(state): State<AppState>,
    Selected(stream): Selected,
) -> ApiResult<Response> {
    let scene = state.handle.scene(&stream).ok_or_else(|| {
        ApiError::new(StatusCode::NOT_FOUND, format!("unknown stream {stream:?}"))
    })?;
    Ok(json(&scene))
}

fn scene_error(e: SceneUpdateError) -> ApiError {
    match e {
        SceneUpdateError::UnknownStream(s) => {
            ApiError::new(StatusCode::NOT_FOUND, format!("unknown stream {s:?}"))
        }
        other => ApiError::unprocessable(other.to_string()),
    }
}

pub(super) fn is_json(headers: &HeaderMap) -> bool {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split(';').next())
        .is_some_and(|m| m.trim().eq_ignore_ascii_case("application/json"))
}

async fn put_scene(
    State(state): State<AppState>,
    selected: Result<Selected, ApiError>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<Response> {
    let refused = |e: ApiError| {
        state
            .counters
            .scene_updates_refused_total
            .fetch_add(1, Ordering::Relaxed);
        e
    };
    let body = body.map_err(|e| refused(e.into()))?;
    let Selected(stream) = selected.map_err(refused)?;
    if !is_json(&headers) {
        return Err(refused(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "scene updates must be sent as Content-Type: application/json",
        )));
    }
    let update: SceneUpdate = serde_json::from_slice(&body)
        .map_err(|e| refused(ApiError::bad_request(format!("invalid scene update: {e}"))))?;
    let scene = state
        .handle
        .set_scene(&stream, update)
        .map_err(|e| refused(scene_error(e)))?;
    state
        .counters
        .scene_updates_total
        .fetch_add(1, Ordering::Relaxed);
    Ok(json(&scene))
}

async fn metrics_text(State(state): State<AppState>) -> Response {
    let text = metrics::render(
        &state.handle.status(),
        &state.handle.streams(),
        &state.http_status(),
    );
    let mut r = (StatusCode::OK, text).into_response();
    r.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static(metrics::CONTENT_TYPE),
    );
    r
}
