//! `/ws`: the dashboard's live feed. Per client one task, one broadcast receiver.
//!
//! Server → client messages:
//! - text `{"type":"hello", ...}` once: the selected stream, the control options, the status;
//! - text `{"type":"frame","meta":{...},"mime":"image/jpeg","bytes":N}` immediately followed by
//!   one binary message with the encoded image (JPEG or PNG) of that frame;
//! - text `{"type":"stats", ...}` every stats interval: all streams' statistics, the server and
//!   HTTP status, the selected stream's recent controller decisions and review state (live or
//!   frozen, the cine cursor, the planes' settings), this client's counters;
//! - text `{"type":"planes","planes":{...}}` after a frame's image, when the client asked for
//!   slice planes: the frame's three planes (one base64 PNG and their geometry);
//! - text `{"type":"shutdown"}` and a close frame when the server stops.
//!
//! Client → server: text `{"select": "NAME"}` (or `null` for the first stream) switches the
//! stream whose frames are sent; `{"planes": true}` asks for the shown stream's slice planes
//! (computed while at least one client asks), `false` stops them. Anything else is ignored;
//! messages over the incoming limit close the connection.
//!
//! The render loop never waits here: it `send`s into the broadcast and goes on. A client whose
//! socket is slow falls behind in its own receiver, gets `Lagged(n)`, skips those frames and
//! counts them. A send that does not finish within the send timeout drops the client.

use std::sync::Arc;
use std::sync::atomic::Ordering;

use axum::extract::rejection::QueryRejection;
use axum::extract::ws::{
    Message, WebSocket, WebSocketUpgrade, rejection::WebSocketUpgradeRejection,
};
use axum::extract::{Query, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use tokio::sync::broadcast::error::RecvError;

use protocol::native::MAX_STREAM_NAME_LEN;

use super::bodies::{Options, StatusBody, StreamQuery, options_value, status_body};
use super::error::ApiError;
use super::state::{AppState, HttpCounters};
use crate::config::ImageFormat;
use crate::controller::Decision;
use crate::publish::{FrameMeta, PublishedFrame};
use crate::review::{PlaneSubscription, PublishedPlanes, ReviewStatus};
use crate::stats::StreamStats;

/// Decrements the client count when the client's task ends, however it ends.
#[derive(Debug)]
struct ClientSlot(Arc<HttpCounters>);

impl Drop for ClientSlot {
    fn drop(&mut self) {
        self.0.ws_clients.fetch_sub(1, Ordering::Relaxed);
    }
}

pub async fn upgrade(
    State(state): State<AppState>,
    q: Result<Query<StreamQuery>, QueryRejection>,
    ws: Result<WebSocketUpgrade, WebSocketUpgradeRejection>,
) -> Response {
    let ws = match ws {
        Ok(ws) => ws,
        Err(e) => {
            return ApiError::new(
                e.status(),
                format!("WebSocket upgrade needed: {}", e.body_text()),
            )
            .into_response();
        }
    };
    let stream = match q {
        Ok(Query(q)) => q.stream,
        Err(e) => return ApiError::from(e).into_response(),
    };
    if stream
        .as_ref()
        .is_some_and(|s| s.len() > MAX_STREAM_NAME_LEN)
    {
        return ApiError::new(StatusCode::BAD_REQUEST, "stream name too long").into_response();
    }
    let counters = state.counters.clone();
    let prev = counters.ws_clients.fetch_add(1, Ordering::Relaxed);
    let slot = ClientSlot(counters.clone());
    if prev >= state.cfg.max_ws_clients {
        drop(slot);
        counters.ws_refused_total.fetch_add(1, Ordering::Relaxed);
        return ApiError::new(
            StatusCode::SERVICE_UNAVAILABLE,
            format!(
                "at the limit of {} dashboard clients",
                state.cfg.max_ws_clients
            ),
        )
        .into_response();
    }
    counters
        .ws_connections_total
        .fetch_add(1, Ordering::Relaxed);
    ws.max_message_size(state.cfg.ws_max_incoming_bytes)
        .max_frame_size(state.cfg.ws_max_incoming_bytes)
        .on_upgrade(move |socket| async move {
            client(socket, state, stream).await;
            drop(slot);
        })
}

#[derive(Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
enum Outgoing<'a> {
    Hello {
        stream: Option<&'a str>,
        options: Options,
        status: StatusBody,
    },
    Frame {
        meta: &'a FrameMeta,
        mime: &'static str,
        bytes: usize,
    },
    Stats {
        /// The stream this client is shown (the selected one, or the first).
        stream: Option<&'a str>,
        streams: Vec<StreamStats>,
        status: StatusBody,
        decisions: Vec<Decision>,
        review: Option<Box<ReviewStatus>>,
        client: ClientCounters,
    },
    Planes {
        planes: &'a PublishedPlanes,
    },
    Shutdown,
}

/// This client's own numbers (the dashboard shows how many frames it skipped).
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct ClientCounters {
    pub frames_sent: u64,
    pub frames_skipped: u64,
}

#[derive(Deserialize)]
struct Incoming {
    /// Absent: no change; `null`: the first stream.
    #[serde(default, deserialize_with = "present")]
    select: Option<Option<String>>,
    planes: Option<bool>,
}

/// A field that is present, `null` or not.
fn present<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<Option<String>>, D::Error> {
    Option::<String>::deserialize(d).map(Some)
}

/// Keeps the client's plane subscription on the stream it is shown, while it wants planes (a
/// stream that does not exist yet is tried again at the next tick).
fn sync_planes(
    state: &AppState,
    sub: &mut Option<PlaneSubscription>,
    want: bool,
    shown: Option<&str>,
) {
    match (want, shown) {
        (true, Some(s)) if sub.as_ref().is_none_or(|p| p.stream() != s) => {
            *sub = state.handle.subscribe_planes(s);
        }
        (true, Some(_)) => {}
        _ => *sub = None,
    }
}

/// Why a client's loop ended (for the log).
#[derive(Debug)]
enum End {
    ClientClosed,
    SendFailed,
    SendTimeout,
    Shutdown,
    FeedClosed,
}

async fn send(state: &AppState, socket: &mut WebSocket, msg: Message) -> Result<(), End> {
    match tokio::time::timeout(state.cfg.ws_send_timeout, socket.send(msg)).await {
        Ok(Ok(())) => Ok(()),
        Ok(Err(_)) => Err(End::SendFailed),
        Err(_) => {
            state
                .counters
                .ws_send_timeouts_total
                .fetch_add(1, Ordering::Relaxed);
            Err(End::SendTimeout)
        }
    }
}

async fn send_json(state: &AppState, socket: &mut WebSocket, v: &Outgoing<'_>) -> Result<(), End> {
    // Serialising these plain structs cannot fail; an empty object keeps the protocol intact.
    let text = serde_json::to_string(v).unwrap_or_else(|_| "{}".to_owned());
    send(state, socket, Message::Text(text.into())).await
}

fn stats_message<'a>(
    state: &AppState,
    shown: Option<&'a str>,
    client: ClientCounters,
) -> Outgoing<'a> {
    let decisions = shown
        .and_then(|s| state.handle.decisions(s))
        .map(|mut d| {
            let start = d.len().saturating_sub(state.cfg.decisions_sent);
            d.drain(..start);
            d
        })
        .unwrap_or_default();
    Outgoing::Stats {
        stream: shown,
        streams: state.handle.streams(),
        status: status_body(state),
        decisions,
        review: shown.and_then(|s| state.handle.review(s, false).ok().map(Box::new)),
        client,
    }
}

async fn client(mut socket: WebSocket, state: AppState, selected: Option<String>) {
    let mut counters = ClientCounters::default();
    let Err(end) = run_client(&mut socket, &state, selected, &mut counters).await;
    tracing::debug!(reason = ?end, sent = counters.frames_sent, skipped = counters.frames_skipped, "dashboard client ended");
}

/// The client's loop; it only ends with the reason.
async fn run_client(
    socket: &mut WebSocket,
    state: &AppState,
    mut selected: Option<String>,
    counters: &mut ClientCounters,
) -> Result<std::convert::Infallible, End> {
    let mut rx = state.handle.subscribe_frames();
    let (mut want_planes, mut planes_sub) = (false, None);
    let cancel = state.handle.shutdown_token();
    let mut ticker = tokio::time::interval(state.cfg.ws_stats_interval);
    ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    send_json(
        state,
        socket,
        &Outgoing::Hello {
            stream: selected.as_deref(),
            options: options_value(state),
            status: status_body(state),
        },
    )
    .await?;
    loop {
        tokio::select! {
            _ = cancel.cancelled() => {
                let _ = send_json(state, socket, &Outgoing::Shutdown).await;
                let _ = send(state, socket, Message::Close(None)).await;
                return Err(End::Shutdown);
            }
            incoming = socket.recv() => match incoming {
                None | Some(Err(_)) | Some(Ok(Message::Close(_))) => return Err(End::ClientClosed),
                Some(Ok(Message::Text(t))) => {
                    if let Ok(cmd) = serde_json::from_str::<Incoming>(t.as_str()) {
                        if let Some(p) = cmd.planes {
                            want_planes = p;
                        }
                        if let Some(sel) = cmd.select {
                            selected = sel.filter(|s| s.len() <= MAX_STREAM_NAME_LEN);
                        }
                        let shown = selected.clone().or_else(|| state.handle.first_stream());
                        sync_planes(state, &mut planes_sub, want_planes, shown.as_deref());
                        send_json(state, socket, &stats_message(state, shown.as_deref(), *counters)).await?;
                    }
                }
                // Pings are answered by the WebSocket layer; binary and pongs are ignored.
                Some(Ok(_)) => {}
            },
            frame = rx.recv() => match frame {
                Ok(f) => {
                    let shown = match &selected {
                        Some(s) => s == &f.meta.stream,
                        None => state.handle.first_stream().as_deref() == Some(f.meta.stream.as_str()),
                    };
                    if shown {
                        send_frame(state, socket, &f).await?;
                        counters.frames_sent += 1;
                        state.counters.ws_frames_sent_total.fetch_add(1, Ordering::Relaxed);
                        if let (true, Some(p)) = (want_planes, &f.planes) {
                            send_json(state, socket, &Outgoing::Planes { planes: p }).await?;
                        }
                    }
                }
                Err(RecvError::Lagged(n)) => {
                    counters.frames_skipped += n;
                    state.counters.ws_frames_skipped_total.fetch_add(n, Ordering::Relaxed);
                }
                Err(RecvError::Closed) => return Err(End::FeedClosed),
            },
            _ = ticker.tick() => {
                let shown = selected.clone().or_else(|| state.handle.first_stream());
                sync_planes(state, &mut planes_sub, want_planes, shown.as_deref());
                send_json(state, socket, &stats_message(state, shown.as_deref(), *counters)).await?;
            }
        }
    }
}

async fn send_frame(
    state: &AppState,
    socket: &mut WebSocket,
    f: &PublishedFrame,
) -> Result<(), End> {
    let mime = match f.meta.format {
        ImageFormat::Jpeg => "image/jpeg",
        ImageFormat::Png => "image/png",
    };
    send_json(
        state,
        socket,
        &Outgoing::Frame {
            meta: &f.meta,
            mime,
            bytes: f.image.len(),
        },
    )
    .await?;
    send(state, socket, Message::Binary(f.image.clone())).await
}
