//! The render thread: owns the renderer (a GPU device belongs to one thread and wgpu polling
//! blocks) and one controller per stream. For the volume that has waited longest it decides the
//! settings, renders and encodes the frame, computes its slice planes when someone wants them
//! (part of the frame's time, so the controller accounts for them), tells the controller what
//! that took, and publishes the frame (to subscribers, the board and the review's cine ring).
//! Between frames it runs the review's refine requests (no deadline applies to them).
//!
//! It never waits on a subscriber (broadcast) and holds no lock while it renders. On shutdown
//! it finishes the frame in flight and returns.

use std::collections::BTreeMap;
use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use bytes::Bytes;
use renderer::{Frame, Scene};
use tokio::sync::broadcast;

use crate::board::{LatestFrame, Rendered};
use crate::controller::{Controller, Decision, FrameRequest, Observation};
use crate::publish::{self, FrameMeta, PublishedFrame};
use crate::render::{FrameRenderer, RenderFailure};
use crate::review::{self, CineFrame, Held, PublishedPlanes, RefineJob, Refined};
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
            if let Some(job) = self.shared.review.take_refine() {
                let result = self.refine(&job);
                self.shared.review.refine_finished(&job.stream, result);
            }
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

        let (scene, frame, image) = match self.render(job, &request, &decision) {
            Ok(f) => f,
            Err(reason) => return JobOutcome::Failed { reason },
        };
        let planes = self.planes(job, &scene, decision.frame);
        // The deadline is for the whole frame: upload, render, encoding and planes.
        let frame_s = t0.elapsed().as_secs_f64();
        self.control(&job.stream, &request).observe(&Observation {
            settings: decision.chosen,
            slices: frame.stats.slices,
            pixels,
            measured_s: frame_s,
            deadline_s: decision.deadline_s,
        });

        self.publish(job, &decision, scene, frame, image, planes, frame_s);
        JobOutcome::Rendered
    }

    /// The frame's slice planes, from the same volume, when someone wants them.
    fn planes(&self, job: &Job, scene: &Scene, frame: u64) -> Option<Arc<PublishedPlanes>> {
        let review = &self.shared.review;
        let settings = review.planes_wanted(&job.stream)?;
        let planes = review::planes::compute(&job.stream, frame, &job.volume, scene, &settings)
            .map_err(|e| tracing::warn!(stream = %job.stream, error = %e, "planes failed"))
            .ok();
        review.planes_done(&job.stream, planes.as_ref());
        planes.map(Arc::new)
    }

    /// A refine: the frozen frame's volume at the most accurate setting, encoded as PNG.
    fn refine(&mut self, job: &RefineJob) -> Result<Refined, String> {
        let t0 = Instant::now();
        let renderer = &mut *self.renderer;
        let frame = match std::panic::catch_unwind(AssertUnwindSafe(|| {
            renderer.render(&job.volume, &job.scene)
        })) {
            Ok(Ok(f)) => f,
            Ok(Err(e)) => return Err(format!("render failed: {e}")),
            Err(_) => return Err("the renderer panicked".into()),
        };
        let png = publish::encode(&frame, crate::config::ImageFormat::Png, 100)
            .map_err(|e| format!("encoding failed: {e}"))?;
        let render_s = t0.elapsed().as_secs_f64();
        tracing::info!(stream = %job.stream, frame = job.frame, settings = %job.settings, render_s, "refined");
        Ok(Refined {
            frame: job.frame,
            settings: job.settings,
            scene: Arc::new(job.scene.clone()),
            rendered: Arc::new(frame),
            png: Bytes::from(png),
            render_s,
        })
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
    ) -> Result<(Scene, Frame, Vec<u8>), String> {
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
        Ok((scene, frame, image))
    }

    /// Hands the frame to live subscribers, the board and the review's cine ring.
    #[allow(clippy::too_many_arguments)]
    fn publish(
        &self,
        job: &Job,
        decision: &Decision,
        scene: Scene,
        frame: Frame,
        image: Vec<u8>,
        planes: Option<Arc<PublishedPlanes>>,
        frame_s: f64,
    ) {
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
            planes_s: planes.as_ref().map_or(0.0, |p| p.compute_s),
        };
        let published = Arc::new(PublishedFrame {
            meta,
            image: Bytes::from(image),
            planes: planes.clone(),
        });
        let rendered = Arc::new(frame);
        self.shared.board.rendered(
            &job.stream,
            Rendered {
                latest: LatestFrame {
                    published: published.clone(),
                    rendered: rendered.clone(),
                },
                frame_s,
                latency_s,
                deadline_s: decision.deadline_s,
            },
        );
        self.shared.review.record(
            &job.stream,
            CineFrame::new(
                published.clone(),
                Arc::new(scene),
                planes,
                Held {
                    volume: job.volume.clone(),
                    rendered,
                },
            ),
        );
        // No subscribers is not an error; slow ones lag on their own receivers.
        let _ = self.frames.send(published);
    }
}
