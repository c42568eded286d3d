//! The router and the JSON API handlers.
//!
//! Every error is a JSON object `{"error": "..."}` with a 4xx/5xx status, including the
//! extractor rejections axum would otherwise answer in plain text (bad query, body too large),
//! unknown paths and wrong methods. Scene updates are validated completely before anything is
//! applied, so a refused update leaves the running scene exactly as it was.

use std::sync::atomic::Ordering;

use axum::Router;
use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{DefaultBodyLimit, Query, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::middleware;
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use axum::{Json, http::Uri};
use serde::{Deserialize, Serialize};

use super::{AppState, HttpStatus, assets, auth, metrics, ws};
use crate::handle::SnapshotError;
use crate::params::{MAX_LATENCY_BUDGET_S, MAX_VIEWPORT_SIDE, Method, SceneError, SceneUpdate};
use crate::stats::ServerStatus;

/// Longest accepted stream name in a query (stream names come from senders; this bounds what a
/// request can make the server compare and echo back).
pub const MAX_STREAM_NAME_LEN: usize = 256;

/// Most decisions `GET /api/decisions` returns.
pub const MAX_DECISIONS_LIMIT: usize = 1000;

/// Camera elevation accepted from the API, degrees (the pole itself is degenerate for an
/// orbit camera; the server clamps to ±89).
pub const MAX_CAMERA_ELEVATION_DEG: f32 = 90.0;

/// Camera azimuth accepted from the API, degrees (the page sends it wrapped to [0, 360)).
pub const MAX_CAMERA_AZIMUTH_DEG: f32 = 360.0;

/// Largest accepted minimum-accuracy bound (mean absolute difference of linear RGB in 0..1).
pub const MAX_ERROR_MAD: f64 = 1.0;

/// An API error: a status and a message, sent as `{"error": message}`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ApiError {
    pub status: StatusCode,
    pub message: String,
}

impl ApiError {
    pub fn new(status: StatusCode, message: impl Into<String>) -> Self {
        ApiError {
            status,
            message: message.into(),
        }
    }

    fn bad_request(message: impl Into<String>) -> Self {
        ApiError::new(StatusCode::BAD_REQUEST, message)
    }

    fn unprocessable(message: impl Into<String>) -> Self {
        ApiError::new(StatusCode::UNPROCESSABLE_ENTITY, message)
    }
}

#[derive(Serialize)]
struct ErrorBody<'a> {
    error: &'a str,
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let mut r = (
            self.status,
            Json(ErrorBody {
                error: &self.message,
            }),
        )
            .into_response();
        r.headers_mut()
            .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
        r
    }
}

impl From<QueryRejection> for ApiError {
    fn from(r: QueryRejection) -> Self {
        ApiError::bad_request(format!("bad query string: {}", r.body_text()))
    }
}

impl From<BytesRejection> for ApiError {
    fn from(r: BytesRejection) -> Self {
        let status = r.status();
        if status == StatusCode::PAYLOAD_TOO_LARGE {
            ApiError::new(status, "request body is larger than the server's limit")
        } else {
            ApiError::new(
                status,
                format!("cannot read request body: {}", r.body_text()),
            )
        }
    }
}

type ApiResult<T> = Result<T, ApiError>;

/// JSON with `Cache-Control: no-store` (live numbers must not be cached).
fn json<T: Serialize + ?Sized>(v: &T) -> Response {
    let mut r = Json(v).into_response();
    r.headers_mut()
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    r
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
        .route("/ws", get(ws::upgrade));
    for a in assets::ASSETS {
        r = r.route(a.path, get(move || async move { assets::response(a) }));
    }
    r.fallback(not_found)
        .method_not_allowed_fallback(method_not_allowed)
        .layer(DefaultBodyLimit::max(limit))
        .layer(middleware::from_fn_with_state(state.clone(), auth::guard))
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

/// `?stream=NAME`; absent means the first stream.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamQuery {
    pub stream: Option<String>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DecisionsQuery {
    pub stream: Option<String>,
    pub limit: Option<usize>,
}

/// Resolves a requested stream name to an existing stream.
fn resolve(state: &AppState, stream: Option<&str>) -> ApiResult<String> {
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

/// `GET /api/status`: the server's status with the HTTP side's counters.
#[derive(Debug, Serialize)]
pub struct StatusBody {
    #[serde(flatten)]
    pub server: ServerStatus,
    pub http: HttpStatus,
}

async fn status(State(state): State<AppState>) -> Response {
    json(&StatusBody {
        server: state.handle.status(),
        http: state.http_status(),
    })
}

/// What a scene preset brings for the fields a stream leaves unset (`null` in its scene).
#[derive(Debug, Clone, Serialize)]
pub struct PresetDefaults {
    pub transfer_function: String,
    /// `null`: the preset renders without a light (ambient only).
    pub light_dir: Option<[f32; 3]>,
    pub camera_azimuth_deg: f32,
    pub camera_elevation_deg: f32,
}

/// `GET /api/options`: what the controls may be set to.
#[derive(Debug, Serialize)]
pub struct Options {
    /// Scene presets (`renderer::Scene::builtin`).
    pub presets: Vec<&'static str>,
    /// Transfer-function presets (`renderer::TransferFunction::preset`).
    pub transfer_functions: Vec<&'static str>,
    pub preset_defaults: std::collections::BTreeMap<&'static str, PresetDefaults>,
    pub methods: Vec<&'static str>,
    pub max_latency_budget_s: f64,
    pub max_viewport_side: u32,
    pub max_camera_elevation_deg: f32,
    pub max_camera_azimuth_deg: f32,
    pub max_error_mad: f64,
    pub body_limit_bytes: usize,
    pub token_required: bool,
}

pub fn options_value(state: &AppState) -> Options {
    Options {
        presets: renderer::Scene::BUILTINS.to_vec(),
        transfer_functions: renderer::TransferFunction::PRESETS.to_vec(),
        preset_defaults: renderer::Scene::BUILTINS
            .iter()
            .filter_map(|&name| {
                let s = renderer::Scene::builtin(name)?;
                Some((
                    name,
                    PresetDefaults {
                        transfer_function: s.transfer_function.name.clone(),
                        light_dir: s.light.map(|l| l.direction),
                        camera_azimuth_deg: s.camera.azimuth_deg,
                        camera_elevation_deg: s.camera.elevation_deg,
                    },
                ))
            })
            .collect(),
        methods: Method::ALL.iter().map(|m| m.name()).collect(),
        max_latency_budget_s: MAX_LATENCY_BUDGET_S,
        max_viewport_side: MAX_VIEWPORT_SIDE,
        max_camera_elevation_deg: MAX_CAMERA_ELEVATION_DEG,
        max_camera_azimuth_deg: MAX_CAMERA_AZIMUTH_DEG,
        max_error_mad: MAX_ERROR_MAD,
        body_limit_bytes: state.cfg.body_limit_bytes,
        token_required: state.cfg.token.is_some(),
    }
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

async fn frontier(
    State(state): State<AppState>,
    q: Result<Query<StreamQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) = q?;
    let stream = resolve(&state, q.stream.as_deref())?;
    Ok(json(&state.handle.frontier(&stream).unwrap_or_default()))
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

async fn snapshot(
    state: AppState,
    q: Result<Query<StreamQuery>, QueryRejection>,
    kind: SnapshotKind,
) -> ApiResult<Response> {
    let Query(q) = q?;
    let stream = resolve(&state, q.stream.as_deref())?;
    let handle = state.handle.clone();
    let name = stream.clone();
    // Encoding a large frame takes milliseconds: off the async workers.
    let bytes = tokio::task::spawn_blocking(move || match kind {
        SnapshotKind::Png => handle.snapshot_png(&name),
        SnapshotKind::Exr => handle.snapshot_exr(&name),
    })
    .await
    .map_err(|e| {
        ApiError::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("snapshot task failed: {e}"),
        )
    })?
    .map_err(snapshot_error)?;
    let (ctype, ext) = match kind {
        SnapshotKind::Png => ("image/png", "png"),
        SnapshotKind::Exr => ("image/x-exr", "exr"),
    };
    let safe: String = stream
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    let mut r = (StatusCode::OK, bytes).into_response();
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(ctype));
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    if let Ok(v) = HeaderValue::from_str(&format!("inline; filename=\"{safe}.{ext}\"")) {
        h.insert(header::CONTENT_DISPOSITION, v);
    }
    Ok(r)
}

async fn snapshot_png(
    State(state): State<AppState>,
    q: Result<Query<StreamQuery>, QueryRejection>,
) -> ApiResult<Response> {
    snapshot(state, q, SnapshotKind::Png).await
}

async fn snapshot_exr(
    State(state): State<AppState>,
    q: Result<Query<StreamQuery>, QueryRejection>,
) -> ApiResult<Response> {
    snapshot(state, q, SnapshotKind::Exr).await
}

async fn get_scene(
    State(state): State<AppState>,
    q: Result<Query<StreamQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) = q?;
    let stream = resolve(&state, q.stream.as_deref())?;
    let scene = state.handle.scene(&stream).ok_or_else(|| {
        ApiError::new(StatusCode::NOT_FOUND, format!("unknown stream {stream:?}"))
    })?;
    Ok(json(&scene))
}

/// Checks the parts of an update the server's own validation leaves lenient (it wraps and
/// clamps angles; the API refuses values outside the documented ranges instead, so a client
/// bug shows up as an error rather than as a silently different picture).
pub fn validate_update(u: &SceneUpdate) -> Result<(), ApiError> {
    if let Some(p) = &u.preset
        && renderer::Scene::builtin(p).is_none()
    {
        return Err(ApiError::unprocessable(format!(
            "unknown scene preset {p:?}; known: {}",
            renderer::Scene::BUILTINS.join(", ")
        )));
    }
    if let Some(t) = &u.transfer_function
        && renderer::TransferFunction::preset(t).is_none()
    {
        return Err(ApiError::unprocessable(format!(
            "unknown transfer-function preset {t:?}; known: {}",
            renderer::TransferFunction::PRESETS.join(", ")
        )));
    }
    if let Some(a) = u.camera_azimuth_deg
        && !(a.is_finite() && a.abs() <= MAX_CAMERA_AZIMUTH_DEG)
    {
        return Err(ApiError::unprocessable(format!(
            "camera_azimuth_deg {a} must be in [-{MAX_CAMERA_AZIMUTH_DEG}, {MAX_CAMERA_AZIMUTH_DEG}]"
        )));
    }
    if let Some(e) = u.camera_elevation_deg
        && !(e.is_finite() && e.abs() <= MAX_CAMERA_ELEVATION_DEG)
    {
        return Err(ApiError::unprocessable(format!(
            "camera_elevation_deg {e} must be in [-{MAX_CAMERA_ELEVATION_DEG}, {MAX_CAMERA_ELEVATION_DEG}]"
        )));
    }
    if let Some(l) = u.light_dir
        && l.iter().any(|c| !c.is_finite())
    {
        return Err(ApiError::unprocessable(format!(
            "light_dir {l:?} must be finite"
        )));
    }
    if let Some(Some(e)) = u.max_error_mad
        && !(e.is_finite() && e > 0.0 && e <= MAX_ERROR_MAD)
    {
        return Err(ApiError::unprocessable(format!(
            "max_error_mad {e} must be in (0, {MAX_ERROR_MAD}] or null"
        )));
    }
    Ok(())
}

fn scene_error(e: SceneError) -> ApiError {
    match e {
        SceneError::UnknownStream(s) => {
            ApiError::new(StatusCode::NOT_FOUND, format!("unknown stream {s:?}"))
        }
        other => ApiError::unprocessable(other.to_string()),
    }
}

fn is_json(headers: &HeaderMap) -> bool {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split(';').next())
        .is_some_and(|m| m.trim().eq_ignore_ascii_case("application/json"))
}

async fn put_scene(
    State(state): State<AppState>,
    q: Result<Query<StreamQuery>, QueryRejection>,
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
    let Query(q) = q.map_err(|e| refused(e.into()))?;
    let stream = resolve(&state, q.stream.as_deref()).map_err(refused)?;
    if !is_json(&headers) {
        return Err(refused(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "scene updates must be sent as Content-Type: application/json",
        )));
    }
    let update: SceneUpdate = serde_json::from_slice(&body)
        .map_err(|e| refused(ApiError::bad_request(format!("invalid scene update: {e}"))))?;
    validate_update(&update).map_err(refused)?;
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn update_checks() {
        let ok = SceneUpdate {
            preset: Some("heart".into()),
            transfer_function: Some("sharp".into()),
            camera_azimuth_deg: Some(359.0),
            camera_elevation_deg: Some(-45.0),
            max_error_mad: Some(None),
            ..Default::default()
        };
        validate_update(&ok).unwrap();
        let bad = [
            SceneUpdate {
                preset: Some("nope".into()),
                ..Default::default()
            },
            SceneUpdate {
                transfer_function: Some("rainbow".into()),
                ..Default::default()
            },
            SceneUpdate {
                camera_elevation_deg: Some(91.0),
                ..Default::default()
            },
            SceneUpdate {
                camera_azimuth_deg: Some(1e6),
                ..Default::default()
            },
            SceneUpdate {
                max_error_mad: Some(Some(2.0)),
                ..Default::default()
            },
            SceneUpdate {
                light_dir: Some([f32::INFINITY, 0.0, 0.0]),
                ..Default::default()
            },
        ];
        for u in &bad {
            let e = validate_update(u).unwrap_err();
            assert_eq!(e.status, StatusCode::UNPROCESSABLE_ENTITY, "{u:?}");
        }
    }
}
