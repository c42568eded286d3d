//! The render thread: owns the renderer (a GPU device belongs to one thread and wgpu polling
//! blocks) and one controller per stream. For the volume that has waited longest it decides the
//! settings, renders and encodes the frame, computes its slice planes when someone wants them
//! (part of the frame's time, so the controller accounts for them), tells the controller what
//! that took, and publishes the frame (to subscribers, the board and the review's cine ring).
//! Between frames it runs the review's refine requests (no deadline applies to them). In the
//! time left before the next frame must start it audits a recent frame, a few slices of its
//! reference at a time ([`crate::audit`]), and gives what the audit measured to that stream's
//! controller.
//!
//! It never waits on a subscriber (broadcast) and holds no lock while it renders. On shutdown
//! it finishes the frame (or audit piece) in flight and returns.

use std::collections::BTreeMap;
use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use bytes::Bytes;
use renderer::{Frame, Scene};
use tokio::sync::broadcast;

use crate::audit::{Auditor, Candidate, Finished, Outlook, slack_s};
use crate::board::{LatestFrame, Rendered};
use crate::calibration::picture_key;
use crate::controller::{Controller, Decision, FrameRequest, Observation};
use crate::publish::{self, FrameMeta, PublishedFrame};
use crate::render::{FrameRenderer, RenderFailure};
use crate::review::{self, CineFrame, Held, PublishedPlanes, RefineJob, Refined};
use crate::scene::{SceneRequest, Settings};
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
                auditor: Auditor::new(shared.config.audit.clone()),
                shared: &shared,
                renderer: renderer.as_mut(),
                frames: &frames,
                controls: BTreeMap::new(),
                audit_blocked: false,
            }
            .run();
        })
}

/// A stream's controller, the preset whose frontier it chooses from, and its last decision's
/// deadline and prediction (what the audit leaves room for).
struct StreamControl {
    preset: String,
    controller: Controller,
    next_frame: Option<(f64, f64)>,
}

/// A frame as rendered, for the audit.
struct RenderedFrame {
    scene: Scene,
    frame: Arc<Frame>,
    decision: Decision,
    bound: Option<f64>,
    picture: u64,
}

struct RenderThread<'a> {
    shared: &'a Shared,
    renderer: &'a mut dyn FrameRenderer,
    frames: &'a broadcast::Sender<Arc<PublishedFrame>>,
    controls: BTreeMap<String, StreamControl>,
    auditor: Auditor,
    /// No audit piece fitted the slack since the last frame: wait for the next volume.
    audit_blocked: bool,
}

/// Settings the picture's scene is resolved with before the controller decides (its key
/// ignores them).
const NEUTRAL: Settings = Settings {
    method: renderer::Method::Ics,
    slice_distance: 1.0,
    subsamples: 0,
};

impl RenderThread<'_> {
    fn run(&mut self) {
        loop {
            if let Some(job) = self.shared.review.take_refine() {
                let result = self.refine(&job);
                self.shared.review.refine_finished(&job.stream, result);
            }
            let audit_now = self.auditor.has_work() && !self.audit_blocked;
            let wait = if audit_now { Duration::ZERO } else { IDLE_POLL };
            let Some(job) = self.shared.registry.next_job(wait) else {
                if self.shared.registry.is_shutting_down() {
                    return;
                }
                if audit_now {
                    self.audit_piece();
                } else {
                    self.auditor
                        .give_up(self.shared.uptime_s(), false, &self.shared.audits);
                }
                continue;
            };
            let (outcome, rendered) = self.frame(&job);
            self.shared.registry.finish(&job, &outcome);
            self.audit_blocked = false;
            if let Some(r) = rendered {
                self.offer(job, r);
            }
        }
    }

    /// One frame: decide → render (and encode) → observe → publish.
    fn frame(&mut self, job: &Job) -> (JobOutcome, Option<RenderedFrame>) {
        let t0 = Instant::now();
        let request = self.shared.scenes.get(&job.stream);
        let failed = |reason: String| (JobOutcome::Failed { reason }, None);
        let base = match request.resolve(&NEUTRAL) {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!(stream = %job.stream, error = %e, "scene refused by the renderer");
                return failed("render_error".into());
            }
        };
        let picture = picture_key(&base, job.volume.dims);
        let pixels = u64::from(request.viewport[0]) * u64::from(request.viewport[1]);
        let frame_request = FrameRequest {
            deadline_s: deadline_s(job.period_s, request.latency_budget_s),
            share: job.share,
            dims: job.volume.dims,
            pixels,
            method: request.method,
            max_error_mad_covered: request.max_error_mad_covered,
            picture,
        };
        let decision = self.control(&job.stream, &request).decide(&frame_request);
        self.shared.board.decided(&job.stream, &decision);

        let mut scene = base;
        decision.chosen.apply(&mut scene);
        let (frame, image) = match self.render(job, &scene) {
            Ok(f) => f,
            Err(reason) => return failed(reason),
        };
        let planes = self.planes(job, &scene, decision.frame);
        // The deadline is for the whole frame: upload, render, encoding and planes.
        let frame_s = t0.elapsed().as_secs_f64();
        let control = self.control_entry(&job.stream, &request);
        control.controller.observe(&Observation {
            settings: decision.chosen,
            slices: frame.stats.slices,
            pixels,
            measured_s: frame_s,
            predicted_s: decision.predicted_s,
            deadline_s: decision.deadline_s,
        });
        let current = control.controller.current();
        control.next_frame = current.map(|p| {
            (
                decision.deadline_s,
                control.controller.predict(&p.settings(), &frame_request),
            )
        });
        self.auditor.rendered(frame_s, &self.shared.audits);

        let frame = self.publish(job, &decision, scene.clone(), frame, image, planes, frame_s);
        let rendered = RenderedFrame {
            scene,
            frame,
            bound: request.max_error_mad_covered,
            picture,
            decision,
        };
        (JobOutcome::Rendered, Some(rendered))
    }

    /// Hands a rendered frame to the audit when it is this stream's turn.
    fn offer(&mut self, job: Job, r: RenderedFrame) {
        let active: Vec<String> = self
            .shared
            .registry
            .outlook()
            .into_iter()
            .map(|a| a.stream)
            .collect();
        if !self.auditor.wants(&job.stream, &active) {
            return;
        }
        let preset = self.shared.scenes.get(&job.stream).preset;
        let reference_d = self
            .shared
            .config
            .audit
            .reference_slice_distance
            .or_else(|| self.shared.frontiers.reference_slice_distance(&preset))
            .unwrap_or(renderer::metrics::DEFAULT_REFERENCE_SLICE_DISTANCE);
        // Seconds per million slice-pixels of an ICS sample with its light, from the stream's
        // own cost model of live frames.
        let per_slice_pixel_s = self.controls.get(&job.stream).map_or(0.0, |c| {
            let t = c.controller.model.theta;
            t[1] + t[2]
        });
        let now = self.shared.uptime_s();
        self.auditor.start(
            Candidate {
                sequence: job.volume.sequence,
                stream: job.stream,
                volume: job.volume,
                scene: r.scene,
                frame: r.frame,
                decision: r.decision,
                bound: r.bound,
                picture: r.picture,
            },
            reference_d,
            per_slice_pixel_s,
            now,
            &self.shared.audits,
        );
    }

    /// What the render thread knows of every active stream's next frame (and of the audited
    /// stream's, active or not).
    fn outlook(&self) -> Vec<Outlook> {
        let next = |stream: &str| {
            self.controls
                .get(stream)
                .and_then(|c| c.next_frame)
                .unwrap_or_else(|| (self.shared.scenes.get(stream).latency_budget_s, 0.0))
        };
        let mut v: Vec<Outlook> = Vec::new();
        let mut audited_listed = false;
        for a in self.shared.registry.outlook() {
            let (deadline_s, predicted_s) = next(&a.stream);
            audited_listed |= self.auditor.busy_with() == Some(a.stream.as_str());
            v.push(Outlook {
                since_arrival_s: Some(a.since_arrival_s),
                period_s: a.period_s,
                jitter_s: a.jitter_s,
                deadline_s,
                predicted_s,
            });
        }
        if let Some(s) = self.auditor.busy_with()
            && !audited_listed
        {
            let (deadline_s, predicted_s) = next(s);
            v.push(Outlook {
                since_arrival_s: None,
                period_s: None,
                jitter_s: 0.0,
                deadline_s,
                predicted_s,
            });
        }
        v
    }

    /// One piece of the audit's reference, if one fits in the slack now.
    fn audit_piece(&mut self) {
        let audits = &self.shared.audits;
        if self.auditor.give_up(self.shared.uptime_s(), false, audits) {
            return;
        }
        if let Some((volume, scene)) = self.auditor.to_begin() {
            // Planning the reference's frame is cheap (no slices are rendered).
            let renderer = &mut *self.renderer;
            match std::panic::catch_unwind(AssertUnwindSafe(|| renderer.begin_steps(volume, scene)))
            {
                Ok(Ok(job)) => self.auditor.begun(job),
                Ok(Err(e)) => {
                    tracing::warn!(error = %e, "audit reference refused by the renderer");
                    self.auditor.give_up(0.0, true, audits);
                    return;
                }
                Err(_) => {
                    tracing::error!("renderer panicked planning an audit reference");
                    self.auditor.give_up(0.0, true, audits);
                    return;
                }
            }
        }
        let piece = match self.auditor.next_piece(slack_s(&self.outlook())) {
            Ok(p) => p,
            Err(_) => {
                self.audit_blocked = true;
                return;
            }
        };
        let Some((volume, job)) = self.auditor.stepping() else {
            return;
        };
        let renderer = &mut *self.renderer;
        let before = job.steps_done();
        let t0 = Instant::now();
        let result = std::panic::catch_unwind(AssertUnwindSafe(|| {
            renderer.render_steps(job, volume, piece.steps)
        }));
        let steps = job.steps_done().saturating_sub(before);
        let secs = t0.elapsed().as_secs_f64();
        match result {
            Ok(Ok(reference)) => {
                let now = self.shared.uptime_s();
                if let Some(done) =
                    self.auditor
                        .piece_done(steps, reference.as_ref(), secs, now, audits)
                {
                    self.finish_audit(done);
                }
            }
            Ok(Err(e)) => {
                tracing::warn!(error = %e, "audit reference refused by the renderer");
                self.auditor.duty.spent(secs);
                self.auditor.give_up(0.0, true, audits);
            }
            Err(_) => {
                tracing::error!("renderer panicked on an audit reference");
                self.auditor.duty.spent(secs);
                self.auditor.give_up(0.0, true, audits);
            }
        }
    }

    /// Gives a finished audit to its stream's controller and records it.
    fn finish_audit(&mut self, done: Finished) {
        let (applied, scale) = match self.controls.get_mut(&done.stream) {
            Some(c) => {
                let a = c.controller.calibrate(&done.outcome);
                (
                    Some(a),
                    c.controller.calibration().scale(&done.outcome.settings),
                )
            }
            None => (None, 1.0),
        };
        let stream = done.stream.clone();
        let r = self
            .auditor
            .applied(done, applied, scale, &self.shared.audits);
        tracing::info!(
            stream = %stream,
            frame = r.frame,
            settings = %r.settings,
            measured = r.measured_error_mad_covered,
            estimated = r.estimated_error_mad_covered,
            pieces = r.pieces,
            cost_s = r.cost_s,
            "audit"
        );
    }

    /// The stream's controller, following the request's preset to its frontier.
    fn control(&mut self, stream: &str, request: &SceneRequest) -> &mut Controller {
        &mut self.control_entry(stream, request).controller
    }

    fn control_entry(&mut self, stream: &str, request: &SceneRequest) -> &mut StreamControl {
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
                next_frame: None,
            });
        if c.preset != request.preset {
            c.controller
                .set_points(shared.frontiers.points_for(&request.preset));
            c.preset.clone_from(&request.preset);
        }
        c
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

    /// Renders the job's volume with the decided scene and encodes the image for live
    /// subscribers. `Err` is the failure's counter key.
    fn render(&mut self, job: &Job, scene: &Scene) -> Result<(Frame, Vec<u8>), String> {
        scene.validate().map_err(|e| {
            tracing::warn!(stream = %job.stream, error = %e, "scene refused by the renderer");
            "render_error".to_owned()
        })?;
        let renderer = &mut *self.renderer;
        let frame = match std::panic::catch_unwind(AssertUnwindSafe(|| {
            renderer.render(&job.volume, scene)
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

    /// Hands the frame to live subscribers, the board and the review's cine ring; returns the
    /// frame as rendered.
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
    ) -> Arc<Frame> {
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
            error_mad_covered: decision.error_mad_covered,
            reason: decision.reason.clone(),
            planes_s: planes.as_ref().map_or(0.0, |p| p.compute_s),
        };
        tracing::debug!(
            stream = %meta.stream,
            frame = meta.frame,
            settings = %meta.settings,
            slices = meta.slices,
            predicted_ms = meta.predicted_s * 1e3,
            frame_ms = frame_s * 1e3,
            upload_ms = meta.upload_s * 1e3,
            render_ms = meta.render_s * 1e3,
            latency_ms = latency_s * 1e3,
            deadline_ms = meta.deadline_s * 1e3,
            "frame"
        );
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
        // The ring keeps the volume and linear image only within the review's share of the
        // memory budget; otherwise the frame's images alone.
        let held = self
            .shared
            .budget
            .try_charge_review(Held::bytes_of(&job.volume, &rendered))
            .map(|charge| Held {
                volume: job.volume.clone(),
                rendered: rendered.clone(),
                charge: Some(Arc::new(charge)),
            });
        self.shared.review.record(
            &job.stream,
            CineFrame::new(
                published.clone(),
                Arc::new(scene),
                planes,
                job.volume.dims,
                held,
            ),
        );
        // No subscribers is not an error; slow ones lag on their own receivers.
        let _ = self.frames.send(published);
        rendered
    }
}
