//! The review's HTTP API: slice planes (`/api/mpr`), freeze and cine (`/api/review`), refine,
//! exports. Writes follow the API's rules (JSON bodies, the bearer token when one is set);
//! every request is validated before anything changes, and a refused one changes nothing.

use axum::Router;
use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Query, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post, put};
use serde::Deserialize;
use serde::de::DeserializeOwned;

use super::error::ApiError;
use super::routes::{is_json, json, resolve};
use super::state::AppState;
use crate::config::ImageFormat;
use crate::review::config::{MAX_RING_MIB, MAX_RING_S};
use crate::review::{CursorUpdate, FrameExport, MprUpdate, PickRequest, ReviewError, RingUpdate};

type ApiResult<T> = Result<T, ApiError>;

/// The review's routes, merged into the API's router.
pub fn routes() -> Router<AppState> {
    Router::new()
        .route("/api/mpr", get(get_mpr).put(put_mpr))
        .route("/api/mpr/pick", post(pick))
        .route("/api/review", get(get_review))
        .route("/api/review/freeze", post(freeze))
        .route("/api/review/live", post(live))
        .route("/api/review/cursor", put(cursor))
        .route("/api/review/refine", post(refine))
        .route("/api/review/ring", get(get_ring).put(put_ring))
        .route("/api/review/frame", get(frame_image))
        .route("/api/review/planes", get(planes))
        .route("/api/review/planes.png", get(planes_png))
        .route("/api/review/export.png", get(export_png))
        .route("/api/review/export.exr", get(export_exr))
        .route("/api/review/export.seq.nrrd", get(export_seq))
        .route("/api/review/export.tar", get(export_tar))
}

fn review_error(e: ReviewError) -> ApiError {
    let status = match &e {
        ReviewError::UnknownStream(_) => StatusCode::NOT_FOUND,
        ReviewError::NoFrame(_) | ReviewError::Busy => StatusCode::SERVICE_UNAVAILABLE,
        ReviewError::NotFrozen(_) | ReviewError::Gone(_) => StatusCode::CONFLICT,
        ReviewError::Encode(_) => StatusCode::INTERNAL_SERVER_ERROR,
        ReviewError::IndexOutOfRange { .. }
        | ReviewError::TimeOutOfRange { .. }
        | ReviewError::Mpr(_)
        | ReviewError::Invalid(_)
        | ReviewError::NothingThere { .. } => StatusCode::UNPROCESSABLE_ENTITY,
    };
    ApiError::new(status, e.to_string())
}

/// `?stream=&index=`
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FrameQuery {
    pub stream: Option<String>,
    pub index: Option<usize>,
}

/// `?stream=&frames=` for `GET /api/review`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReviewQuery {
    pub stream: Option<String>,
    /// List every frame of the ring (default true).
    pub frames: Option<bool>,
}

/// `?stream=&from=&to=` for the ring exports.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RangeQuery {
    pub stream: Option<String>,
    pub from: Option<usize>,
    pub to: Option<usize>,
}

/// `?stream=` alone.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StreamOnly {
    pub stream: Option<String>,
}

/// A JSON body of a write (`Content-Type: application/json`); an empty body is `{}`.
fn body<T: DeserializeOwned>(
    headers: &HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<T> {
    let body = body?;
    if !is_json(headers) {
        return Err(ApiError::new(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            "review requests must be sent as Content-Type: application/json",
        ));
    }
    let text: &[u8] = if body.iter().all(u8::is_ascii_whitespace) {
        b"{}"
    } else {
        &body
    };
    serde_json::from_slice(text).map_err(|e| ApiError::bad_request(format!("invalid body: {e}")))
}

/// An empty JSON object body (`{}`, or nothing) of the writes that take no fields.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Empty {}

/// Runs a blocking review call (resampling, encoding) off the async workers.
async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, ReviewError> + Send + 'static,
) -> ApiResult<T> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| {
            ApiError::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                format!("review task failed: {e}"),
            )
        })?
        .map_err(review_error)
}

async fn get_mpr(
    State(state): State<AppState>,
    q: Result<Query<StreamOnly>, QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) = q?;
    let stream = resolve(&state, q.stream.as_deref())?;
    Ok(json(&state.handle.mpr(&stream).map_err(review_error)?))
}

async fn put_mpr(
    State(state): State<AppState>,
    q: Result<Query<StreamOnly>, QueryRejection>,
    headers: HeaderMap,
    b: Result<Bytes, BytesRejection>,
) -> ApiResult<Response> {
    let Query(q) = q?;
    let u: MprUpdate = body(&headers, b)?;
    let stream = resolve(&state, q.stream.as_deref())?;
    Ok(json(
        &state.handle.set_mpr(&stream, &u).map_err(review_error)?,
    ))
}

async fn pick(
    State(state): State<AppState>,
    q: Result<Query<StreamOnly>, QueryRejection>,
    headers: HeaderMap,
    b: Result<Bytes, BytesRejection>,
) -> ApiResult<Response> {
    let Query(q) = q?;
    let req: PickRequest = body(&headers, b)?;
    let stream = resolve(&state, q.stream.as_deref())?;
    let handle = state.handle.clone();
    Ok(json(&blocking(move || handle.pick(&stream, &req)).await?))
}

async fn get_review(
    State(state): State<AppState>,
    q: Result<Query<ReviewQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) = q?;
    let stream = resolve(&state, q.stream.as_deref())?;
    let frames = q.frames.unwrap_or(true);
    Ok(json(
        &state.handle.review(&stream, frames).map_err(review_error)?,
    ))
}

async fn freeze(
    State(state): State<AppState>,
    q: Result<Query<StreamOnly>, QueryRejection>,
    headers: HeaderMap,
    b: Result<Bytes, BytesRejection>,
) -> ApiResult<Response> {
    let Query(q) = q?;
    let Empty {} = body(&headers, b)?;
    let stream = resolve(&state, q.stream.as_deref())?;
    Ok(json(&state.handle.freeze(&stream).map_err(review_error)?))
}

async fn live(
    State(state): State<AppState>,
    q: Result<Query<StreamOnly>, QueryRejection>,
    headers: HeaderMap,
    b: Result<Bytes, BytesRejection>,
) -> ApiResult<Response> {
    let Query(q) = q?;
    let Empty {} = body(&headers, b)?;
    let stream = resolve(&state, q.stream.as_deref())?;
    Ok(json(&state.handle.go_live(&stream).map_err(review_error)?))
}

async fn cursor(
    State(state): State<AppState>,
    q: Result<Query<StreamOnly>, QueryRejection>,
    headers: HeaderMap,
    b: Result<Bytes, BytesRejection>,
) -> ApiResult<Response> {
    let Query(q) = q?;
    let u: CursorUpdate = body(&headers, b)?;
    let stream = resolve(&state, q.stream.as_deref())?;
    Ok(json(
        &state
            .handle
            .review_cursor(&stream, &u)
            .map_err(review_error)?,
    ))
}

async fn refine(
    State(state): State<AppState>,
    q: Result<Query<StreamOnly>, QueryRejection>,
    headers: HeaderMap,
    b: Result<Bytes, BytesRejection>,
) -> ApiResult<Response> {
    let Query(q) = q?;
    let Empty {} = body(&headers, b)?;
    let stream = resolve(&state, q.stream.as_deref())?;
    let status = state.handle.refine(&stream).map_err(review_error)?;
    let mut r = json(&status);
    *r.status_mut() = StatusCode::ACCEPTED;
    Ok(r)
}

/// The ring's bounds with their limits.
#[derive(Debug, serde::Serialize)]
struct RingBody {
    ring_mib: u64,
    ring_s: f64,
    max_ring_mib: u64,
    max_ring_s: f64,
}

fn ring_body(state: &AppState) -> Response {
    let b = state.handle.ring_bounds();
    json(&RingBody {
        ring_mib: b.ring_mib,
        ring_s: b.ring_s,
        max_ring_mib: MAX_RING_MIB,
        max_ring_s: MAX_RING_S,
    })
}

async fn get_ring(State(state): State<AppState>) -> Response {
    ring_body(&state)
}

async fn put_ring(
    State(state): State<AppState>,
    headers: HeaderMap,
    b: Result<Bytes, BytesRejection>,
) -> ApiResult<Response> {
    let u: RingUpdate = body(&headers, b)?;
    state.handle.set_ring_bounds(&u).map_err(review_error)?;
    Ok(ring_body(&state))
}

/// Bytes with a content type, not cached (the ring moves on while live).
fn bytes(data: Vec<u8>, ctype: &'static str, filename: Option<String>) -> Response {
    let mut r = (StatusCode::OK, data).into_response();
    let h = r.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(ctype));
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    if let Some(v) =
        filename.and_then(|f| HeaderValue::from_str(&format!("attachment; filename=\"{f}\"")).ok())
    {
        h.insert(header::CONTENT_DISPOSITION, v);
    }
    r
}

fn mime(f: ImageFormat) -> &'static str {
    match f {
        ImageFormat::Jpeg => "image/jpeg",
        ImageFormat::Png => "image/png",
    }
}

async fn frame_image(
    State(state): State<AppState>,
    q: Result<Query<FrameQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) = q?;
    let stream = resolve(&state, q.stream.as_deref())?;
    let img = state
        .handle
        .review_image(&stream, q.index)
        .map_err(review_error)?;
    let mut r = bytes(img.bytes.to_vec(), mime(img.format), None);
    r.headers_mut().insert(
        "x-echo4d-refined",
        HeaderValue::from_static(if img.refined { "true" } else { "false" }),
    );
    Ok(r)
}

async fn planes(
    State(state): State<AppState>,
    q: Result<Query<FrameQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) = q?;
    let stream = resolve(&state, q.stream.as_deref())?;
    let handle = state.handle.clone();
    let p = blocking(move || handle.review_planes(&stream, q.index)).await?;
    Ok(json(&*p))
}

async fn planes_png(
    State(state): State<AppState>,
    q: Result<Query<FrameQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) = q?;
    let stream = resolve(&state, q.stream.as_deref())?;
    let handle = state.handle.clone();
    let p = blocking(move || handle.review_planes(&stream, q.index)).await?;
    Ok(bytes(p.png(), "image/png", None))
}

fn file_name(stream: &str, what: &str) -> String {
    format!("{}_{what}", crate::record::safe_name(stream))
}

async fn export_frame(state: AppState, q: FrameQuery, format: FrameExport) -> ApiResult<Response> {
    let stream = resolve(&state, q.stream.as_deref())?;
    let handle = state.handle.clone();
    let name = stream.clone();
    let data = blocking(move || handle.export_frame(&name, q.index, format)).await?;
    Ok(match format {
        FrameExport::Png => bytes(data, "image/png", Some(file_name(&stream, "frame.png"))),
        FrameExport::Exr => bytes(data, "image/x-exr", Some(file_name(&stream, "frame.exr"))),
    })
}

async fn export_png(
    State(state): State<AppState>,
    q: Result<Query<FrameQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) = q?;
    export_frame(state, q, FrameExport::Png).await
}

async fn export_exr(
    State(state): State<AppState>,
    q: Result<Query<FrameQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) = q?;
    export_frame(state, q, FrameExport::Exr).await
}

async fn export_seq(
    State(state): State<AppState>,
    q: Result<Query<RangeQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) = q?;
    let stream = resolve(&state, q.stream.as_deref())?;
    let handle = state.handle.clone();
    let name = stream.clone();
    let data = blocking(move || handle.export_sequence(&name, q.from, q.to)).await?;
    Ok(bytes(
        data,
        "application/octet-stream",
        Some(file_name(&stream, "ring.seq.nrrd")),
    ))
}

async fn export_tar(
    State(state): State<AppState>,
    q: Result<Query<RangeQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) = q?;
    let stream = resolve(&state, q.stream.as_deref())?;
    let handle = state.handle.clone();
    let name = stream.clone();
    let data = blocking(move || handle.export_pngs(&name, q.from, q.to)).await?;
    Ok(bytes(
        data,
        "application/x-tar",
        Some(file_name(&stream, "ring.tar")),
    ))
}
