//! The render thread: owns the renderer (a GPU device belongs to one thread and wgpu polling
//! blocks), takes the newest volume of whichever stream has waited longest, renders it with the
//! controller's settings, encodes it and publishes it.
//!
//! It never waits on a subscriber (broadcast) and never holds the registry lock while rendering.
//! On shutdown it finishes the frame in flight and returns.

use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use bytes::Bytes;
use tokio::sync::broadcast;

use crate::publish::{self, FrameMeta, PublishedFrame};
use crate::render::{FrameRenderer, RenderFailure, RenderParams};
use crate::streams::{Job, JobOutcome, LatestFrame, Registry};

/// Builds the renderer on the render thread.
pub type RendererFactory =
    Box<dyn FnOnce() -> Result<Box<dyn FrameRenderer>, RenderFailure> + Send + 'static>;

/// How often an idle render thread re-checks for shutdown.
const IDLE_POLL: Duration = Duration::from_millis(100);

/// Starts the render thread. `ready` receives the backend description or the init error once
/// the renderer is built.
pub fn spawn(
    registry: Arc<Registry>,
    factory: RendererFactory,
    frames: broadcast::Sender<Arc<PublishedFrame>>,
    ready: std::sync::mpsc::Sender<Result<String, RenderFailure>>,
) -> std::io::Result<JoinHandle<()>> {
    std::thread::Builder::new()
        .name("render".into())
        .spawn(move || {
            let mut renderer = match factory() {
                Ok(r) => r,
                Err(e) => {
                    let _ = ready.send(Err(e));
                    return;
                }
            };
            let desc = renderer.describe();
            registry.set_backend(desc.clone(), renderer.presets());
            let _ = ready.send(Ok(desc));
            run(&registry, renderer.as_mut(), &frames);
        })
}

fn run(
    registry: &Registry,
    renderer: &mut dyn FrameRenderer,
    frames: &broadcast::Sender<Arc<PublishedFrame>>,
) {
    let cfg = registry.config().clone();
    loop {
        let Some(job) = registry.next_job(IDLE_POLL) else {
            if registry.is_shutting_down() {
                return;
            }
            continue;
        };
        let t0 = Instant::now();
        let (outcome, published) = render_one(renderer, &job, &cfg, t0);
        registry.finish(&job, outcome);
        if let Some(p) = published {
            // No subscribers is not an error; slow ones lag on their own receivers.
            let _ = frames.send(p);
        }
    }
}

fn render_one(
    renderer: &mut dyn FrameRenderer,
    job: &Job,
    cfg: &crate::config::ServerConfig,
    t0: Instant,
) -> (JobOutcome, Option<Arc<PublishedFrame>>) {
    let params = RenderParams {
        settings: job.decision.chosen,
        scene: job.scene.clone(),
    };
    let result =
        std::panic::catch_unwind(AssertUnwindSafe(|| renderer.render(&job.volume, &params)));
    let frame = match result {
        Ok(Ok(f)) => f,
        Ok(Err(e)) => {
            tracing::warn!(stream = %job.stream, error = %e, "render failed");
            return (
                JobOutcome::Failed {
                    reason: "render_error".into(),
                },
                None,
            );
        }
        Err(_) => {
            tracing::error!(stream = %job.stream, "renderer panicked");
            return (
                JobOutcome::Failed {
                    reason: "render_panic".into(),
                },
                None,
            );
        }
    };
    let image = match publish::encode(
        frame.width,
        frame.height,
        &frame.rgba,
        cfg.publish_format,
        cfg.jpeg_quality,
    ) {
        Ok(b) => b,
        Err(e) => {
            tracing::warn!(stream = %job.stream, error = %e, "encode failed");
            return (
                JobOutcome::Failed {
                    reason: "encode_error".into(),
                },
                None,
            );
        }
    };
    let frame_s = t0.elapsed().as_secs_f64();
    let meta = FrameMeta {
        stream: job.stream.clone(),
        frame: job.decision.frame,
        sequence: job.volume.sequence,
        timestamp_us: job.volume.timestamp_us,
        width: frame.width,
        height: frame.height,
        format: cfg.publish_format,
        settings: job.decision.chosen,
        predicted_s: job.decision.predicted_s,
        frame_time_s: frame_s,
        upload_s: frame.upload_s,
        render_s: frame.render_s,
        latency_s: job.arrived.elapsed().as_secs_f64(),
        deadline_s: job.decision.deadline_s,
        error_mad: job.decision.error_mad,
        reason: job.decision.reason.clone(),
    };
    let published = Arc::new(PublishedFrame {
        meta,
        image: Bytes::from(image),
    });
    let latest = LatestFrame {
        published: published.clone(),
        linear: Arc::new(frame.rgba),
    };
    (JobOutcome::Rendered { frame_s, latest }, Some(published))
}
