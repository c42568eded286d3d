//! [`ServerHandle`]: the Rust API over a running server — statistics, scene changes, live frame
//! subscription, snapshots, the controller's decisions, shutdown. Cheap to clone; everything it
//! returns is serialisable so the dashboard can serve it as JSON unchanged.

use std::sync::Arc;

use renderer::Frame;
use thiserror::Error;
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;

use crate::board::LatestFrame;
use crate::config::{ImageFormat, ServerConfig};
use crate::controller::Decision;
use crate::frontier::FrontierPoint;
use crate::publish::{self, PublishedFrame};
use crate::scene::{SceneRequest, SceneUpdate, SceneUpdateError};
use crate::state::Shared;
use crate::stats::{ServerStatus, StreamStats};

/// Why a snapshot is not available.
#[derive(Debug, Error)]
pub enum SnapshotError {
    #[error("unknown stream {0:?}")]
    UnknownStream(String),
    #[error("stream {0:?} has no rendered frame yet")]
    NoFrame(String),
    #[error(transparent)]
    Encode(#[from] renderer::output::OutputError),
}

/// Handle on a running server.
#[derive(Debug, Clone)]
pub struct ServerHandle {
    pub(crate) shared: Arc<Shared>,
    pub(crate) frames: broadcast::Sender<Arc<PublishedFrame>>,
    pub(crate) cancel: CancellationToken,
}

impl ServerHandle {
    pub fn config(&self) -> &ServerConfig {
        &self.shared.config
    }

    /// Per-stream statistics, in stream-name order.
    pub fn streams(&self) -> Vec<StreamStats> {
        self.shared.all_stream_stats()
    }

    pub fn stream(&self, name: &str) -> Option<StreamStats> {
        self.shared.stream_stats(name)
    }

    /// The first stream's name (a default selection for a UI).
    pub fn first_stream(&self) -> Option<String> {
        self.shared.registry.first_stream()
    }

    pub fn status(&self) -> ServerStatus {
        self.shared.status()
    }

    /// The stream's scene request (`None`: no such stream).
    pub fn scene(&self, stream: &str) -> Option<SceneRequest> {
        self.shared
            .registry
            .contains(stream)
            .then(|| self.shared.scenes.get(stream))
    }

    /// Changes a stream's scene (validated; on error nothing changes). Takes effect at the
    /// stream's next frame.
    pub fn set_scene(
        &self,
        stream: &str,
        update: SceneUpdate,
    ) -> Result<SceneRequest, SceneUpdateError> {
        if !self.shared.registry.contains(stream) {
            return Err(SceneUpdateError::UnknownStream(stream.to_owned()));
        }
        self.shared.scenes.update(stream, &update)
    }

    /// Live frames of every stream. A receiver that falls more than `broadcast_capacity` frames
    /// behind gets `RecvError::Lagged(n)` and skips them; it never slows the render loop.
    pub fn subscribe_frames(&self) -> broadcast::Receiver<Arc<PublishedFrame>> {
        self.frames.subscribe()
    }

    /// The last published frame of a stream (encoded as configured for live frames).
    pub fn latest_frame(&self, stream: &str) -> Option<Arc<PublishedFrame>> {
        self.shared.board.latest(stream).map(|l| l.published)
    }

    /// The latest frame of `stream` as an sRGB PNG.
    pub fn snapshot_png(&self, stream: &str) -> Result<Vec<u8>, SnapshotError> {
        let l = self.latest_or_err(stream)?;
        if l.published.meta.format == ImageFormat::Png {
            return Ok(l.published.image.to_vec());
        }
        Ok(publish::encode(&l.rendered, ImageFormat::Png, 100)?)
    }

    /// The latest frame of `stream` as a linear f32 OpenEXR file.
    pub fn snapshot_exr(&self, stream: &str) -> Result<Vec<u8>, SnapshotError> {
        let l = self.latest_or_err(stream)?;
        Ok(renderer::output::encode_exr(&l.rendered)?)
    }

    /// The latest frame as the renderer returned it: linear RGBA f32 and its `FrameStats`.
    pub fn latest_rendered(&self, stream: &str) -> Option<Arc<Frame>> {
        self.shared.board.latest(stream).map(|l| l.rendered)
    }

    fn latest_or_err(&self, stream: &str) -> Result<LatestFrame, SnapshotError> {
        if !self.shared.registry.contains(stream) {
            return Err(SnapshotError::UnknownStream(stream.to_owned()));
        }
        self.shared
            .board
            .latest(stream)
            .ok_or_else(|| SnapshotError::NoFrame(stream.to_owned()))
    }

    /// The controller's recent decisions for a stream, oldest first.
    pub fn decisions(&self, stream: &str) -> Option<Vec<Decision>> {
        self.shared
            .registry
            .contains(stream)
            .then(|| self.shared.board.decisions(stream))
    }

    /// The frontier points the stream's controller chooses from (those of the stream's preset),
    /// most accurate first.
    pub fn frontier(&self, stream: &str) -> Option<Vec<FrontierPoint>> {
        let scene = self.scene(stream)?;
        Some(self.shared.frontiers.points_for(&scene.preset))
    }

    /// Hands a volume to the server as if it had arrived on a connection (in-process sources).
    pub fn offer_volume(&self, volume: protocol::Volume, source: &str) -> bool {
        crate::ingest::offer(&self.shared, volume, source, "in-process", None)
    }

    /// Asks the server to shut down (as Ctrl-C does).
    pub fn shutdown(&self) {
        self.cancel.cancel();
    }

    /// Fires when the server begins shutting down; tasks beside the server (the dashboard,
    /// `connect` clients) stop on it.
    pub fn shutdown_token(&self) -> CancellationToken {
        self.cancel.clone()
    }
}
