//! The audit on a virtual clock: the render thread's loop (frames first, reference pieces in the
//! slack, the duty cycle) driven by a simulated machine, with the stream's real controller. The
//! images are either synthetic (an error chosen per setting) or the renderer's CPU path on a
//! scene where the frontier is known to be optimistic.

use super::*;
use crate::controller::{Controller, ControllerConfig, FrameRequest, Noise, Observation};
use crate::cost_model::cost_features;
use crate::frontier::{FrontierPoint, test_frontier};
use crate::render::FrameRenderer;
use crate::scene::MethodChoice;
use crate::stats::{ArrivalTracker, DEFAULT_RATE_WINDOW};
use protocol::Voxels;

const DIMS: [u32; 3] = [64, 64, 64];

/// The simulated machine and picture.
trait World {
    /// Viewport of the frames.
    fn viewport(&self) -> (u32, u32);
    /// The picture with the controller's settings applied.
    fn scene(&self, s: &Settings) -> Scene;
    fn volume(&self) -> &Volume;
    /// The frame the settings give, with the slices it walked.
    fn frame(&mut self, s: &Settings) -> Frame;
    /// Begins the reference's stepped frame.
    fn begin(&mut self, reference: &Scene) -> StepJob;
    /// At most `steps` more steps of it; the reference when they were its last.
    fn steps(&mut self, job: &mut StepJob, steps: u32) -> Option<Frame>;
    /// Virtual seconds of a frame of `slices` slices.
    fn frame_cost(&mut self, s: &Settings, slices: u32) -> f64;
    /// Virtual seconds of `steps` steps of a frame of `pixels` pixels.
    fn piece_cost(&mut self, steps: u32, pixels: u64) -> f64;
}

/// A frame as the simulation saw it.
#[derive(Debug, Clone)]
struct Clocked {
    arrival: f64,
    start: f64,
    end: f64,
    deadline: f64,
    /// An audit piece was running while this volume waited.
    waited_for_audit: bool,
    settings: Settings,
}

struct Run {
    frames: Vec<Clocked>,
    decisions: Vec<Decision>,
    audits: Vec<AuditRecord>,
    duty: DutyCycle,
    max_piece_s: f64,
    stats: AuditStats,
}

/// The render thread's loop of `render_loop.rs` on a virtual clock: a waiting volume is
/// rendered first (latest wins); otherwise, with audit work and credit, one piece that fits the
/// slack; otherwise idle until the next volume.
fn simulate(
    world: &mut impl World,
    frontier: &[FrontierPoint],
    arrivals: &[f64],
    latency_budget_s: f64,
    bound: Option<f64>,
    cfg: AuditConfig,
) -> Run {
    let (w, h) = world.viewport();
    let pixels = u64::from(w) * u64::from(h);
    let mut ctl = Controller::new(ControllerConfig::default(), frontier.to_vec());
    let audits = Audits::new(&cfg);
    let mut auditor = Auditor::new(cfg);
    let mut tracker = ArrivalTracker::new(0.5, DEFAULT_RATE_WINDOW);
    let (mut now, mut i) = (0.0f64, 0usize);
    let mut pending: Option<f64> = None;
    let mut last_arrival = 0.0;
    let mut last_piece_end = f64::NEG_INFINITY;
    let mut blocked = false;
    let mut next_frame: Option<(f64, f64)> = None;
    let mut run = Run {
        frames: Vec::new(),
        decisions: Vec::new(),
        audits: Vec::new(),
        duty: DutyCycle::new(0.0),
        max_piece_s: 0.0,
        stats: AuditStats::default(),
    };
    loop {
        while i < arrivals.len() && arrivals[i] <= now {
            tracker.arrive(arrivals[i], 1000);
            pending = Some(arrivals[i]);
            last_arrival = arrivals[i];
            i += 1;
        }
        if let Some(arrival) = pending.take() {
            let deadline = tracker.deadline_s(latency_budget_s);
            let req = FrameRequest {
                deadline_s: deadline,
                share: 1.0,
                dims: DIMS,
                pixels,
                method: MethodChoice::Auto,
                max_error_mad_covered: bound,
                picture: 1,
            };
            let d = ctl.decide(&req);
            let frame = world.frame(&d.chosen);
            let cost = world.frame_cost(&d.chosen, frame.stats.slices);
            ctl.observe(&Observation {
                settings: d.chosen,
                slices: frame.stats.slices,
                pixels,
                measured_s: cost,
                predicted_s: d.predicted_s,
                deadline_s: deadline,
            });
            let start = now;
            now += cost;
            run.frames.push(Clocked {
                arrival,
                start,
                end: now,
                deadline,
                waited_for_audit: last_piece_end > arrival,
                settings: d.chosen,
            });
            next_frame = ctl
                .current()
                .map(|p| (deadline, ctl.predict(&p.settings(), &req)));
            auditor.rendered(cost, &audits);
            blocked = false;
            let stream = "s".to_owned();
            if auditor.wants(&stream, std::slice::from_ref(&stream)) {
                let t = ctl.model.theta;
                auditor.start(
                    Candidate {
                        stream,
                        volume: std::sync::Arc::new(world.volume().clone()),
                        scene: world.scene(&d.chosen),
                        frame: Arc::new(frame),
                        decision: d.clone(),
                        bound,
                        picture: 1,
                        sequence: run.frames.len() as u64,
                    },
                    0.125,
                    t[1] + t[2],
                    now,
                    &audits,
                );
            }
            run.decisions.push(d);
            continue;
        }
        if auditor.has_work() && !blocked {
            auditor.give_up(now, false, &audits);
            let (deadline_s, predicted_s) = next_frame.unwrap_or((latency_budget_s, 0.0));
            let outlook = [Outlook {
                since_arrival_s: Some(now - last_arrival),
                period_s: tracker.period_s(),
                jitter_s: tracker.jitter_s(),
                deadline_s,
                predicted_s,
            }];
            if let Some((_, reference)) = auditor.to_begin() {
                let reference = reference.clone();
                auditor.begun(world.begin(&reference));
            }
            match auditor.next_piece(slack_s(&outlook)) {
                Ok(piece) => {
                    let (_, job) = auditor.stepping().unwrap();
                    let before = job.steps_done();
                    let reference = world.steps(job, piece.steps);
                    let steps = job.steps_done() - before;
                    assert!(steps >= 1 && steps <= piece.steps);
                    let secs = world.piece_cost(steps, job.pixels());
                    now += secs;
                    last_piece_end = now;
                    run.max_piece_s = run.max_piece_s.max(secs);
                    if let Some(done) =
                        auditor.piece_done(steps, reference.as_ref(), secs, now, &audits)
                    {
                        let a = ctl.calibrate(&done.outcome);
                        let scale = ctl.calibration().scale(&done.outcome.settings);
                        run.audits
                            .push(auditor.applied(done, Some(a), scale, &audits));
                    }
                    continue;
                }
                Err(_) => blocked = true,
            }
        }
        match arrivals.get(i) {
            Some(&t) => now = now.max(t),
            None => break,
        }
    }
    run.duty = auditor.duty.clone();
    let mut s = StreamStats::default();
    audits.fill("s", &mut s);
    run.stats = s.audit;
    run
}

/// Linear value whose 8-bit sRGB display value is `level`.
fn linear_of(level: u8) -> f32 {
    let s = f64::from(level) / 255.0;
    let l = if s <= 0.04045 {
        s / 12.92
    } else {
        ((s + 0.055) / 1.055).powf(2.4)
    };
    l as f32
}

/// Synthetic pictures: the reference is one grey, a frame differs from it by 8 levels on as
/// many pixels as make its error `true_error(settings)`; costs follow the controller's model
/// structure with fixed constants and noise.
struct Synthetic {
    w: u32,
    h: u32,
    volume: Volume,
    /// measured / frontier error, per slice distance.
    optimism: fn(f32) -> f64,
    frontier: Vec<FrontierPoint>,
    /// `[a, b, c]` of the frame cost (the controller's regressors).
    frame_cost: [f64; 3],
    noise: Noise,
    cost_noise: f64,
    /// Slices of the reference, and seconds per piece, per slice, per slice-pixel.
    reference_slices: u32,
    piece_cost: [f64; 3],
}

impl Synthetic {
    const REFERENCE_LEVEL: u8 = 120;
    const STEP: u8 = 8;

    fn true_error(&self, s: &Settings) -> f64 {
        let e = self
            .frontier
            .iter()
            .find(|p| p.settings() == *s)
            .map_or(0.0, |p| p.error_mad_covered);
        e * (self.optimism)(s.slice_distance)
    }
}

impl World for Synthetic {
    fn viewport(&self) -> (u32, u32) {
        (self.w, self.h)
    }
    fn scene(&self, s: &Settings) -> Scene {
        let mut scene = Scene::default();
        scene.viewport.width = self.w;
        scene.viewport.height = self.h;
        s.apply(&mut scene);
        scene
    }
    fn volume(&self) -> &Volume {
        &self.volume
    }
    fn frame(&mut self, s: &Settings) -> Frame {
        let n = (self.w * self.h) as usize;
        let step = f64::from(Self::STEP) / 255.0;
        let differing = ((self.true_error(s) / step) * n as f64).round() as usize;
        let (r, f) = (
            linear_of(Self::REFERENCE_LEVEL),
            linear_of(Self::REFERENCE_LEVEL + Self::STEP),
        );
        let rgba = (0..n)
            .flat_map(|i| {
                let v = if i < differing { f } else { r };
                [v, v, v, 1.0]
            })
            .collect();
        Frame {
            width: self.w,
            height: self.h,
            rgba,
            stats: renderer::FrameStats {
                slices: (110.0 / s.slice_distance).ceil() as u32,
                ..Default::default()
            },
        }
    }
    fn begin(&mut self, reference: &Scene) -> StepJob {
        StepJob::counted(reference, self.reference_slices)
    }
    fn steps(&mut self, job: &mut StepJob, steps: u32) -> Option<Frame> {
        job.advance(steps);
        let r = linear_of(Self::REFERENCE_LEVEL);
        job.is_done().then(|| Frame {
            width: self.w,
            height: self.h,
            rgba: (0..self.w * self.h).flat_map(|_| [r, r, r, 1.0]).collect(),
            stats: renderer::FrameStats {
                slices: self.reference_slices,
                ..Default::default()
            },
        })
    }
    fn frame_cost(&mut self, s: &Settings, slices: u32) -> f64 {
        let phi = cost_features(s, f64::from(slices), u64::from(self.w * self.h));
        let t: f64 = (0..3).map(|i| self.frame_cost[i] * phi[i]).sum();
        t * (1.0 + self.cost_noise * self.noise.next())
    }
    fn piece_cost(&mut self, steps: u32, pixels: u64) -> f64 {
        let s = f64::from(steps);
        let [a, b, c] = self.piece_cost;
        (a + b * s + c * s * pixels as f64) * (1.0 + self.cost_noise * self.noise.next())
    }
}

fn synthetic(optimism: fn(f32) -> f64, frame_cost: [f64; 3]) -> Synthetic {
    Synthetic {
        w: 128,
        h: 96,
        volume: Volume::new([2, 2, 2], Voxels::U8(vec![0; 8])).unwrap(),
        optimism,
        frontier: test_frontier(),
        frame_cost,
        noise: Noise(99),
        cost_noise: 0.1,
        reference_slices: 900,
        // A whole 128×96 reference: 0.5 ms + 4.5 ms + 900·12288·6 ns = 71 ms, several frames.
        piece_cost: [5e-4, 5e-6, 6e-9],
    }
}

#[test]
fn the_slack_is_the_time_to_the_next_volume_plus_what_its_deadline_leaves() {
    let s = Outlook {
        since_arrival_s: Some(0.010),
        period_s: Some(0.050),
        jitter_s: 0.002,
        deadline_s: 0.050,
        predicted_s: 0.030,
    };
    // 50 − 10 − 3·2 ms to the next volume, plus 50 − 30 ms the deadline leaves.
    assert!((slack_s(&[s]) - 0.054).abs() < 1e-12);
    // A frame predicted over its deadline leaves nothing after the volume arrives.
    let late = Outlook {
        predicted_s: 0.080,
        ..s
    };
    assert!((slack_s(&[late]) - 0.034).abs() < 1e-12);
    // No rate: a volume may come now.
    let unknown = Outlook {
        period_s: None,
        ..s
    };
    assert!((slack_s(&[unknown]) - 0.020).abs() < 1e-12);
    // Two streams: both next frames count against each deadline, the tightest stream wins.
    let other = Outlook {
        since_arrival_s: Some(0.0),
        period_s: Some(0.2),
        deadline_s: 0.1,
        predicted_s: 0.01,
        jitter_s: 0.0,
    };
    let both = slack_s(&[s, other]);
    assert!((both - (0.034 + 0.010)).abs() < 1e-12, "{both}");
    assert_eq!(slack_s(&[]), f64::INFINITY);
}

#[test]
fn the_duty_cycle_bounds_audit_time_by_render_time() {
    let mut d = DutyCycle::new(0.05);
    assert!(!d.has_credit());
    d.rendered(0.1);
    assert!(d.has_credit());
    d.spent(0.2);
    assert!(!d.has_credit());
    // 0.005 s earned, 0.2 s spent: no credit until 3.9 s more of frames.
    d.rendered(3.8);
    assert!(!d.has_credit());
    d.rendered(0.2);
    assert!(d.has_credit());
    // Credit saved up is capped.
    d.rendered(1e6);
    d.spent(0.05 * DUTY_WINDOW_S + 1e-9);
    assert!(!d.has_credit());
}

#[test]
fn pieces_are_sized_to_the_slack_and_the_model_learns_them() {
    let mut p = PiecePlanner::new(0.005);
    let pixels = 256 * 256;
    let steps = p.steps_within(0.02, 1000, pixels);
    // Whatever the prior, more time never gives fewer steps, and steps are within [1, left].
    let more = p.steps_within(0.2, 1000, pixels);
    assert!(steps.unwrap_or(0) <= more.unwrap_or(0));
    assert!(more.unwrap_or(0) <= 1000);
    assert_eq!(p.steps_within(1e-9, 1000, pixels), None);
    assert_eq!(p.steps_within(10.0, 7, pixels), Some(7));
    assert_eq!(p.steps_within(10.0, 0, pixels), None);
    // The true machine: 1 ms a piece + 4 µs a slice + 3 ns a slice-pixel.
    let truth = |s: u32, px: u64| 1e-3 + 4e-6 * f64::from(s) + 3e-9 * f64::from(s) * px as f64;
    for k in 0..30u32 {
        let s = 1 + (k * 37) % 64;
        p.learn(s, pixels, truth(s, pixels));
    }
    let n = p.steps_within(0.02, 1000, pixels).unwrap();
    let t = truth(n, pixels);
    assert!(t <= 0.02 * 1.05, "{n} steps take {t}");
    assert!(truth(n + 2, pixels) > 0.02, "{n} steps is too few");
}

#[test]
fn audits_never_delay_a_frame_past_its_deadline_and_stay_within_the_duty_cycle() {
    // 25 volumes/s with ±10 % jitter for 60 s; frames and pieces with ±10 % cost noise.
    let mut noise = Noise(5);
    let arr = noise.arrivals(&[(1500, 0.040)], 0.10);
    let mut world = synthetic(|_| 1.5, [0.004, 0.0016, 0.0012]);
    let cfg = AuditConfig {
        duty_cycle: 0.05,
        ..AuditConfig::default()
    };
    let run = simulate(&mut world, &test_frontier(), &arr, 1.0, None, cfg);
    let frames = &run.frames;
    assert!(frames.len() > 1000, "{} frames", frames.len());
    let waited: Vec<&Clocked> = frames.iter().filter(|f| f.waited_for_audit).collect();
    // The pieces do use the deadline's slack (volumes do wait for them), and never so long that
    // a frame finishes late.
    assert!(
        !waited.is_empty(),
        "no volume ever waited for a piece: the test tests nothing"
    );
    for f in &waited {
        assert!(
            f.end - f.arrival <= f.deadline,
            "a frame waited {:.1} ms for an audit piece and finished {:.1} ms after arrival, \
             deadline {:.1} ms",
            (f.start - f.arrival) * 1e3,
            (f.end - f.arrival) * 1e3,
            f.deadline * 1e3
        );
    }
    // The duty cycle: audit time ≤ 5 % of render time, plus at most one piece.
    let d = &run.duty;
    assert!(d.audit_s > 0.0);
    assert!(
        d.audit_s <= 0.05 * d.render_s + run.max_piece_s,
        "audits {:.3} s against {:.3} s of frames",
        d.audit_s,
        d.render_s
    );
    assert!(d.measured() > 0.02, "duty cycle used {}", d.measured());
    // And they get done: a 71 ms reference in pieces of a few ms, about one audit every 1.5 s
    // at 5 % of 25 frames/s of about 30 ms.
    assert!(run.audits.len() >= 10, "{} audits", run.audits.len());
    // The first frames have the latency budget (1 s) as deadline, no rate being known yet:
    // their audit fits whole. From then on a reference takes several pieces.
    assert!(
        run.audits.iter().skip(1).all(|a| a.pieces >= 4),
        "{:?}",
        run.audits
    );
    assert_eq!(run.stats.audited, run.audits.len() as u64);
    assert!((run.stats.seconds - d.audit_s).abs() < 1e-9);
    // Measured 1.5 × the frontier, as the synthetic pictures were made.
    for a in &run.audits {
        let r = a.measured_error_mad_covered / a.frontier_error_mad_covered;
        assert!((r - 1.5).abs() < 0.05, "{a:?}");
    }
    // Without a bound the audits correct the estimate, not the choice of settings: the
    // estimate the frames claim converges to what the audit measures.
    let last = run.audits.last().unwrap();
    assert!((last.ratio - 1.0).abs() < 0.05, "{last:?}");
}

#[test]
fn with_a_minimum_accuracy_the_controller_refines_until_the_audit_is_within_it() {
    // 2 volumes/s, 50 ms latency budget: the coarse end of the ladder fits, so the bound
    // decides. The frontier is optimistic: 2× at d ≥ 1.4, 1.25× finer.
    let mut noise = Noise(8);
    let arr = noise.arrivals(&[(240, 0.5)], 0.05);
    let mut world = synthetic(
        |d| if d >= 1.4 { 2.0 } else { 1.25 },
        // PI-SCS d = 2.8 takes 40 ms, d = 2 takes 55 ms.
        [0.004, 0.03, 0.02],
    );
    let bound = 0.0075;
    let cfg = AuditConfig {
        duty_cycle: 0.2,
        ..AuditConfig::default()
    };
    let run = simulate(&mut world, &test_frontier(), &arr, 0.05, Some(bound), cfg);
    for a in &run.audits {
        eprintln!(
            "audit frame {:3} {}: measured {:.4} estimated {:.4} exceeded {}",
            a.frame,
            a.settings,
            a.measured_error_mad_covered,
            a.estimated_error_mad_covered,
            a.exceeded
        );
    }
    let last = &run.frames.last().unwrap().settings;
    assert!(
        run.audits.len() >= 4,
        "{} audits: {:?}",
        run.audits.len(),
        run.audits
    );
    // It settled (held for at least 3 frames) on a point the frontier says meets the bound and
    // the audit says does not.
    let held = |s: &Settings| run.frames.iter().filter(|f| f.settings == *s).count();
    let a0 = run
        .audits
        .iter()
        .find(|a| a.exceeded && held(&a.settings) >= 3)
        .expect("no audit found a settled point optimistic");
    let first = &a0.settings;
    assert!(a0.estimated_error_mad_covered <= bound, "{a0:?}");
    assert!(a0.measured_error_mad_covered > bound, "{a0:?}");
    assert!(run.stats.exceeded >= 1);
    // Then refined: finer settings, whose audits are within the bound.
    assert!(
        last.slice_distance < first.slice_distance,
        "{first} → {last}"
    );
    let tail: Vec<&AuditRecord> = run.audits.iter().filter(|a| a.settings == *last).collect();
    assert!(!tail.is_empty(), "the settled setting was never audited");
    for a in &tail {
        assert!(
            a.measured_error_mad_covered <= bound && !a.exceeded,
            "settled {last}, audit measured {} > bound {bound}",
            a.measured_error_mad_covered
        );
    }
    // The frames after the last change claim what the audit measures.
    let claim = run.decisions.last().unwrap();
    let truth = world.true_error(last);
    assert!(
        (claim.error_mad_covered - truth).abs() <= 0.01 * truth + 1.0 / 255.0 / 100.0,
        "claims {} for {last}, measured {truth}",
        claim.error_mad_covered
    );
    // The decision that left the optimistic point says why, naming the audited frame.
    let moved = run
        .decisions
        .iter()
        .find(|d| d.changed && d.audit_frame == Some(a0.frame))
        .expect("no decision changed by the audit that found the settled point optimistic");
    for what in ["audit of frame", "no longer meets the minimum accuracy"] {
        assert!(moved.reason.contains(what), "{}", moved.reason);
    }
}

/// The renderer's CPU path on the heart with a sharp transfer function and a grazing light,
/// against the built-in frontier (measured on other volumes and views): the pictures and
/// errors are real, the clock is virtual.
struct Rendered {
    renderer: renderer::Renderer,
    volume: Volume,
    base: Scene,
    frame_cost: [f64; 3],
}

impl World for Rendered {
    fn viewport(&self) -> (u32, u32) {
        (self.base.viewport.width, self.base.viewport.height)
    }
    fn scene(&self, s: &Settings) -> Scene {
        let mut scene = self.base.clone();
        s.apply(&mut scene);
        scene
    }
    fn volume(&self) -> &Volume {
        &self.volume
    }
    fn frame(&mut self, s: &Settings) -> Frame {
        let scene = self.scene(s);
        self.renderer.render(&self.volume, &scene).unwrap()
    }
    fn begin(&mut self, reference: &Scene) -> StepJob {
        FrameRenderer::begin_steps(&mut self.renderer, &self.volume, reference).unwrap()
    }
    fn steps(&mut self, job: &mut StepJob, steps: u32) -> Option<Frame> {
        FrameRenderer::render_steps(&mut self.renderer, job, &self.volume, steps).unwrap()
    }
    fn frame_cost(&mut self, s: &Settings, slices: u32) -> f64 {
        let phi = cost_features(
            s,
            f64::from(slices),
            u64::from(self.viewport().0 * self.viewport().1),
        );
        (0..3).map(|i| self.frame_cost[i] * phi[i]).sum()
    }
    fn piece_cost(&mut self, steps: u32, pixels: u64) -> f64 {
        1e-3 + 4e-6 * f64::from(steps) + 3e-9 * f64::from(steps) * pixels as f64
    }
}

#[test]
fn on_a_sharp_tf_with_a_grazing_light_the_measured_error_settles_within_the_bound() {
    let spec =
        simulator::phantom::PhantomSpec::new(simulator::phantom::PhantomKind::Heart, [48; 3]);
    let volume = simulator::phantom::generate(&spec, 0.1, 1);
    let mut base = Scene::builtin("heart").unwrap();
    base.transfer_function = renderer::TransferFunction::preset("sharp").unwrap();
    if let Some(l) = base.lights.first_mut() {
        l.direction = [0.94, 0.25, 0.23];
    }
    base.viewport.width = 64;
    base.viewport.height = 64;
    let frontier = crate::frontier::Frontiers::load(None)
        .unwrap()
        .points_for("heart");
    let mut world = Rendered {
        renderer: renderer::Renderer::new(renderer::BackendKind::Cpu).unwrap(),
        volume,
        base,
        // Only the coarsest settings fit 50 ms: the bound decides.
        frame_cost: [0.004, 0.2, 0.1],
    };
    let mut noise = Noise(3);
    let arr = noise.arrivals(&[(120, 0.5)], 0.05);
    let bound = 0.03;
    let cfg = AuditConfig {
        duty_cycle: 1.0,
        ..AuditConfig::default()
    };
    let run = simulate(&mut world, &frontier, &arr, 0.05, Some(bound), cfg);
    for a in &run.audits {
        eprintln!(
            "audit frame {:>3} {}: measured {:.4} estimated {:.4} frontier {:.4} scale {:.2}",
            a.frame,
            a.settings,
            a.measured_error_mad_covered,
            a.estimated_error_mad_covered,
            a.frontier_error_mad_covered,
            a.error_scale_after
        );
    }
    // The frontier is optimistic here: the first audit (of the first frame, the most accurate
    // point, no cost being known yet) measures well above it.
    let first = &run.audits[0];
    assert!(
        first.measured_error_mad_covered > 1.5 * first.frontier_error_mad_covered,
        "the frontier is not optimistic here: {first:?}"
    );
    let last = run.frames.last().unwrap().settings;
    let settled: Vec<&AuditRecord> = run.audits.iter().filter(|a| a.settings == last).collect();
    assert!(
        !settled.is_empty(),
        "settled on {last} without an audit of it"
    );
    assert!(
        settled
            .iter()
            .all(|a| a.measured_error_mad_covered <= bound),
        "settled on {last}: {settled:?}"
    );
    // Wherever the calibrated controller settled on a point the audit then found over the
    // bound, it refined from there. (With the first audit's stream-wide scale it may also pick
    // a point within the bound at once.)
    if let Some(a0) = run
        .audits
        .iter()
        .find(|a| a.estimated_error_mad_covered <= bound && a.exceeded)
    {
        assert!(
            last.slice_distance < a0.settings.slice_distance
                || last.subsamples > a0.settings.subsamples,
            "settled on {last} after {a0:?}"
        );
    }
    // The settled frames claim what their audits measure: the frontier's figure times the
    // audits' scale, not the frontier's alone.
    let claim = settled.last().unwrap();
    assert!(
        (claim.estimated_error_mad_covered - claim.measured_error_mad_covered).abs()
            <= 0.05 * claim.measured_error_mad_covered,
        "{claim:?}"
    );
    assert!(claim.measured_error_mad_covered > 1.5 * claim.frontier_error_mad_covered);
}
