//! The render thread: owns the renderer (a GPU device belongs to one thread and wgpu polling
//! blocks) and one controller per stream. For the volume that has waited longest it decides the
//! settings, renders and encodes the frame, tells the controller what that took, and publishes
//! the frame.
//!
//! It never waits on a subscriber (broadcast) and holds no lock while it renders. On shutdown
//! it finishes the frame in flight and returns.

use std::collections::BTreeMap;
use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use bytes::Bytes;
use renderer::Frame;
use tokio::sync::broadcast;

use crate::board::{LatestFrame, Rendered};
use crate::controller::{Controller, Decision, FrameRequest, Observation};
use crate::publish::{self, FrameMeta, PublishedFrame};
use crate::render::{FrameRenderer, RenderFailure};
use crate::scene::SceneRequest;
use crate::state::Shared;
use crate::stats::deadline_s;
use crate::streams::{Job, JobOutcome};

/// Builds the renderer on the render thread.
pub type RendererFactory =
    Box<dyn FnOnce() -> Result<Box<dyn FrameRenderer>, RenderFailure> + Send + 'static>;

/// How often an idle render thread re-checks for shutdown.
const IDLE_POLL: Duration = Duration::from_millis(100);

/// Starts the render thread. `ready` receives the backend description or the init error once
/// the renderer is built.
pub fn spawn(
    shared: Arc<Shared>,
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
            let _ = shared.backend.set(desc.clone());
            let _ = ready.send(Ok(desc));
            RenderThread {
                shared: &shared,
                renderer: renderer.as_mut(),
                frames: &frames,
                controls: BTreeMap::new(),
            }
            .run();
        })
}

/// A stream's controller and the preset whose frontier it chooses from.
struct StreamControl {
    preset: String,
    controller: Controller,
}

struct RenderThread<'a> {
    shared: &'a Shared,
    renderer: &'a mut dyn FrameRenderer,
    frames: &'a broadcast::Sender<Arc<PublishedFrame>>,
    controls: BTreeMap<String, StreamControl>,
}

impl RenderThread<'_> {
    fn run(&mut self) {
        loop {
            let Some(job) = self.shared.registry.next_job(IDLE_POLL) else {
                if self.shared.registry.is_shutting_down() {
                    return;
                }
                continue;
            };
            let outcome = self.frame(&job);
            self.shared.registry.finish(&job, &outcome);
        }
    }

    /// One frame: decide → render (and encode) → observe → publish.
    fn frame(&mut self, job: &Job) -> JobOutcome {
        let t0 = Instant::now();
        let request = self.shared.scenes.get(&job.stream);
        let pixels = u64::from(request.viewport[0]) * u64::from(request.viewport[1]);
        let frame_request = FrameRequest {
            deadline_s: deadline_s(job.period_s, request.latency_budget_s),
            share: job.share,
            dims: job.volume.dims,
            pixels,
            method: request.method,
            max_error_mad: request.max_error_mad,
        };
        let decision = self.control(&job.stream, &request).decide(&frame_request);
        self.shared.board.decided(&job.stream, &decision);

        let (frame, image) = match self.render(job, &request, &decision) {
            Ok(f) => f,
            Err(reason) => return JobOutcome::Failed { reason },
        };
        // The deadline is for the whole frame: upload, render and encoding.
        let frame_s = t0.elapsed().as_secs_f64();
        self.control(&job.stream, &request).observe(&Observation {
            settings: decision.chosen,
            slices: frame.stats.slices,
            pixels,
            measured_s: frame_s,
            deadline_s: decision.deadline_s,
        });

        self.publish(job, &decision, frame, image, frame_s);
        JobOutcome::Rendered
    }

    /// The stream's controller, following the request's preset to its frontier.
    fn control(&mut self, stream: &str, request: &SceneRequest) -> &mut Controller {
        let shared = self.shared;
        let c = self
            .controls
            .entry(stream.to_owned())
            .or_insert_with(|| StreamControl {
                preset: request.preset.clone(),
                controller: Controller::new(
                    shared.config.controller.clone(),
                    shared.frontiers.points_for(&request.preset),
                ),
            });
        if c.preset != request.preset {
            c.controller
                .set_points(shared.frontiers.points_for(&request.preset));
            c.preset.clone_from(&request.preset);
        }
        &mut c.controller
    }

    /// Renders the job's volume with the decided settings and encodes the image for live
    /// subscribers. `Err` is the failure's counter key.
    fn render(
        &mut self,
        job: &Job,
        request: &SceneRequest,
        decision: &Decision,
    ) -> Result<(Frame, Vec<u8>), String> {
        let scene = request.resolve(&decision.chosen).map_err(|e| {
            tracing::warn!(stream = %job.stream, error = %e, "scene refused by the renderer");
            "render_error".to_owned()
        })?;
        let renderer = &mut *self.renderer;
        let frame = match std::panic::catch_unwind(AssertUnwindSafe(|| {
            renderer.render(&job.volume, &scene)
        })) {
            Ok(Ok(f)) => f,
            Ok(Err(e)) => {
                tracing::warn!(stream = %job.stream, error = %e, "render failed");
                return Err("render_error".into());
            }
            Err(_) => {
                tracing::error!(stream = %job.stream, "renderer panicked");
                return Err("render_panic".into());
            }
        };
        let cfg = &self.shared.config;
        let image = publish::encode(&frame, cfg.publish_format, cfg.jpeg_quality).map_err(|e| {
            tracing::warn!(stream = %job.stream, error = %e, "encode failed");
            "encode_error".to_owned()
        })?;
        Ok((frame, image))
    }

    /// Hands the frame to live subscribers and the board.
    fn publish(&self, job: &Job, decision: &Decision, frame: Frame, image: Vec<u8>, frame_s: f64) {
        let cfg = &self.shared.config;
        let latency_s = job.arrived.elapsed().as_secs_f64();
        let meta = FrameMeta {
            stream: job.stream.clone(),
            frame: decision.frame,
            sequence: job.volume.sequence,
            timestamp_us: job.volume.timestamp_us,
            width: frame.width,
            height: frame.height,
            format: cfg.publish_format,
            settings: decision.chosen,
            predicted_s: decision.predicted_s,
            frame_time_s: frame_s,
            upload_s: frame.stats.upload_s,
            render_s: frame.stats.render_s,
            slices: frame.stats.slices,
            latency_s,
            deadline_s: decision.deadline_s,
            error_mad: decision.error_mad,
            reason: decision.reason.clone(),
        };
        let published = Arc::new(PublishedFrame {
            meta,
            image: Bytes::from(image),
        });
        self.shared.board.rendered(
            &job.stream,
            Rendered {
                latest: LatestFrame {
                    published: published.clone(),
                    rendered: Arc::new(frame),
                },
                frame_s,
                latency_s,
                deadline_s: decision.deadline_s,
            },
        );
        // No subscribers is not an error; slow ones lag on their own receivers.
        let _ = self.frames.send(published);
    }
}
