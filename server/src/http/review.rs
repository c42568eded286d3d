//! The review's HTTP API: slice planes (`/api/mpr`), freeze and cine (`/api/review`), refine,
//! exports. Writes follow the API's rules (JSON bodies, the bearer token when one is set);
//! every request is validated before anything changes, and a refused one changes nothing.

use axum::Router;
use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::{FromRequest, FromRequestParts, Query, Request, State};
use axum::http::request::Parts;
use axum::http::{HeaderMap, HeaderValue, StatusCode};
use axum::response::Response;
use axum::routing::{get, post, put};
use serde::Deserialize;
use serde::de::DeserializeOwned;

use super::bodies::StreamQuery;
use super::error::ApiError;
use super::routes::{blocking, bytes, is_json, json, resolve};
use super::state::AppState;
use crate::config::ImageFormat;
use crate::review::config::{MAX_RING_MIB, MAX_RING_S};
use crate::review::{
    CursorUpdate, FrameExport, MprUpdate, PickRequest, PublishedPlanes, RangeExport, ReviewError,
    RingUpdate,
};
use std::sync::Arc;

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

/// A query that names a stream (`?stream=`).
trait Streamed {
    fn stream(&self) -> Option<&str>;
}

macro_rules! streamed {
    ($($t:ty),*) => {
        $(impl Streamed for $t {
            fn stream(&self) -> Option<&str> {
                self.stream.as_deref()
            }
        })*
    };
}
streamed!(FrameQuery, ReviewQuery, RangeQuery, StreamQuery);

/// A read of one stream's review: its query `Q` and the stream it names, resolved (the first
/// stream when absent).
struct OnStream<Q> {
    state: AppState,
    stream: String,
    q: Q,
}

impl<Q: DeserializeOwned + Streamed + Send> FromRequestParts<AppState> for OnStream<Q> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        let Query(q) = Query::<Q>::try_from_uri(&parts.uri)?;
        let stream = resolve(state, q.stream())?;
        Ok(OnStream {
            state: state.clone(),
            stream,
            q,
        })
    }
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

/// A write on one stream's review: the stream (`?stream=`, resolved: the first stream when
/// absent) and the JSON body ([`body`]), checked in that order (a bad query, then a bad body,
/// then an unknown stream).
struct StreamWrite<T> {
    state: AppState,
    stream: String,
    body: T,
}

impl<T: DeserializeOwned + Send> FromRequest<AppState> for StreamWrite<T> {
    type Rejection = ApiError;

    async fn from_request(req: Request, state: &AppState) -> Result<Self, ApiError> {
        let Query(q) = Query::<StreamQuery>::try_from_uri(req.uri())?;
        let headers = req.headers().clone();
        let b = Bytes::from_request(req, state).await;
        let body = body(&headers, b)?;
        let stream = resolve(state, q.stream.as_deref())?;
        Ok(StreamWrite {
            state: state.clone(),
            stream,
            body,
        })
    }
}

/// An empty JSON object body (`{}`, or nothing) of the writes that take no fields.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Empty {}

/// Runs a blocking review call (resampling, encoding) off the async workers.
async fn off_workers<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, ReviewError> + Send + 'static,
) -> ApiResult<T> {
    blocking("review", f, review_error).await
}

async fn get_mpr(r: OnStream<StreamQuery>) -> ApiResult<Response> {
    Ok(json(&r.state.handle.mpr(&r.stream).map_err(review_error)?))
}

async fn put_mpr(w: StreamWrite<MprUpdate>) -> ApiResult<Response> {
    let mpr = w.state.handle.set_mpr(&w.stream, &w.body);
    Ok(json(&mpr.map_err(review_error)?))
}

async fn pick(w: StreamWrite<PickRequest>) -> ApiResult<Response> {
    let (handle, stream, req) = (w.state.handle, w.stream, w.body);
    Ok(json(
        &off_workers(move || handle.pick(&stream, &req)).await?,
    ))
}

async fn get_review(r: OnStream<ReviewQuery>) -> ApiResult<Response> {
    let review = r.state.handle.review(&r.stream, r.q.frames.unwrap_or(true));
    Ok(json(&review.map_err(review_error)?))
}

async fn freeze(w: StreamWrite<Empty>) -> ApiResult<Response> {
    Ok(json(
        &w.state.handle.freeze(&w.stream).map_err(review_error)?,
    ))
}

async fn live(w: StreamWrite<Empty>) -> ApiResult<Response> {
    Ok(json(
        &w.state.handle.go_live(&w.stream).map_err(review_error)?,
    ))
}

async fn cursor(w: StreamWrite<CursorUpdate>) -> ApiResult<Response> {
    let review = w.state.handle.review_cursor(&w.stream, &w.body);
    Ok(json(&review.map_err(review_error)?))
}

async fn refine(w: StreamWrite<Empty>) -> ApiResult<Response> {
    let status = w.state.handle.refine(&w.stream).map_err(review_error)?;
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

fn mime(f: ImageFormat) -> &'static str {
    match f {
        ImageFormat::Jpeg => "image/jpeg",
        ImageFormat::Png => "image/png",
    }
}

async fn frame_image(r: OnStream<FrameQuery>) -> ApiResult<Response> {
    let img = r
        .state
        .handle
        .review_image(&r.stream, r.q.index)
        .map_err(review_error)?;
    let mut resp = bytes(img.bytes.to_vec(), mime(img.format), None);
    resp.headers_mut().insert(
        "x-echo4d-refined",
        HeaderValue::from_static(if img.refined { "true" } else { "false" }),
    );
    Ok(resp)
}

/// The slice planes of a ring frame (resampled off the async workers).
async fn ring_planes(r: OnStream<FrameQuery>) -> ApiResult<Arc<PublishedPlanes>> {
    let (handle, stream, index) = (r.state.handle, r.stream, r.q.index);
    off_workers(move || handle.review_planes(&stream, index)).await
}

async fn planes(r: OnStream<FrameQuery>) -> ApiResult<Response> {
    Ok(json(&*ring_planes(r).await?))
}

async fn planes_png(r: OnStream<FrameQuery>) -> ApiResult<Response> {
    Ok(bytes(ring_planes(r).await?.png(), "image/png", None))
}

/// The `Content-Disposition` of an export of `stream`: a download named `{stream}_{what}`.
fn attachment(stream: &str, what: &str) -> String {
    let name = crate::record::safe_name(stream);
    format!("attachment; filename=\"{name}_{what}\"")
}

async fn export_frame(r: OnStream<FrameQuery>, format: FrameExport) -> ApiResult<Response> {
    let (handle, stream, index) = (r.state.handle, r.stream, r.q.index);
    let name = stream.clone();
    let data = off_workers(move || handle.export_frame(&name, index, format)).await?;
    Ok(match format {
        FrameExport::Png => bytes(data, "image/png", Some(attachment(&stream, "frame.png"))),
        FrameExport::Exr => bytes(data, "image/x-exr", Some(attachment(&stream, "frame.exr"))),
    })
}

async fn export_png(r: OnStream<FrameQuery>) -> ApiResult<Response> {
    export_frame(r, FrameExport::Png).await
}

async fn export_exr(r: OnStream<FrameQuery>) -> ApiResult<Response> {
    export_frame(r, FrameExport::Exr).await
}

/// A range of the ring as one file, made off the async workers.
async fn export_range(r: OnStream<RangeQuery>, format: RangeExport) -> ApiResult<Response> {
    let (handle, stream, q) = (r.state.handle, r.stream, r.q);
    let name = stream.clone();
    let data = off_workers(move || handle.export_range(&name, q.from, q.to, format)).await?;
    let (ctype, what) = match format {
        RangeExport::SeqNrrd => ("application/octet-stream", "ring.seq.nrrd"),
        RangeExport::PngTar => ("application/x-tar", "ring.tar"),
    };
    Ok(bytes(data, ctype, Some(attachment(&stream, what))))
}

async fn export_seq(r: OnStream<RangeQuery>) -> ApiResult<Response> {
    export_range(r, RangeExport::SeqNrrd).await
}

async fn export_tar(r: OnStream<RangeQuery>) -> ApiResult<Response> {
    export_range(r, RangeExport::PngTar).await
}
