//! The render step as the render thread sees it: a [`FrameRenderer`] turns a volume and the
//! renderer's [`Scene`] into a [`Frame`].
//!
//! The server holds no rendering math: the `renderer` crate's [`renderer::Renderer`] is one
//! (`backend.rs`), and [`SyntheticRenderer`] is a cost-model stand-in (a maximum-intensity
//! projection that takes as long as a configured cost model says) for tests of the server's own
//! logic and for machines where the renderer cannot start.

use std::time::{Duration, Instant};

use protocol::Volume;
use renderer::{Frame, FrameStats, Scene};
use thiserror::Error;

use crate::cost_model::{cost_features, diagonal_slices};
use crate::scene::Settings;

/// Why a frame could not be rendered.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum RenderFailure {
    #[error("renderer could not start: {0}")]
    Init(String),
    #[error("render failed: {0}")]
    Render(String),
}

/// What the render thread owns. Created on the render thread (a GPU device belongs to it).
pub trait FrameRenderer {
    /// Backend in words, for the status page ("gpu: NVIDIA …", "cpu: 2 threads, avx2+fma
    /// kernels", "synthetic …").
    fn describe(&self) -> String;
    fn render(&mut self, volume: &Volume, scene: &Scene) -> Result<Frame, RenderFailure>;
    /// Starts `scene`'s frame of `volume` to be rendered a few steps at a time
    /// ([`FrameRenderer::render_steps`]): the audit renders its converged references so, in
    /// the time left between live frames. This default makes one step of the whole frame.
    fn begin_steps(&mut self, volume: &Volume, scene: &Scene) -> Result<StepJob, RenderFailure> {
        let _ = volume;
        Ok(StepJob::whole(scene))
    }

    /// Renders at most `max_steps` more steps of `job` and returns the frame when its last
    /// step is done; nothing when no step is asked for or the job is done.
    fn render_steps(&mut self, job: &mut StepJob, volume: &Volume, max_steps: u32) -> Stepped {
        if max_steps == 0 || job.is_done() {
            return Ok(None);
        }
        self.steps(job, volume, max_steps)
    }

    /// [`FrameRenderer::render_steps`] with at least one step to do. This default renders the
    /// whole frame in the first call.
    fn steps(&mut self, job: &mut StepJob, volume: &Volume, max_steps: u32) -> Stepped {
        let _ = max_steps;
        let f = self.render(volume, &job.scene)?;
        job.done = job.steps;
        Ok(Some(f))
    }
}

/// What a call of [`FrameRenderer::render_steps`] gives: the frame once its last step is done.
pub type Stepped = Result<Option<Frame>, RenderFailure>;

/// A frame rendered a few steps at a time between other frames ([`FrameRenderer::begin_steps`]).
/// A step is a slice of the frame on the renderer's CPU path; `granular: false` means the
/// renderer renders the whole frame in one call (a GPU: fast enough for that).
#[derive(Debug)]
pub struct StepJob {
    scene: Scene,
    steps: u32,
    done: u32,
    pixels: u64,
    granular: bool,
    /// The renderer's own stepped frame (`None`: the steps are only counted).
    frame: Option<Box<renderer::SteppedFrame>>,
}

impl StepJob {
    /// One step: the whole frame.
    pub fn whole(scene: &Scene) -> Self {
        StepJob {
            scene: scene.clone(),
            steps: 1,
            done: 0,
            pixels: u64::from(scene.viewport.width) * u64::from(scene.viewport.height),
            granular: false,
            frame: None,
        }
    }

    /// `steps` steps that the caller counts off ([`StepJob::advance`]): stand-in renderers.
    pub fn counted(scene: &Scene, steps: u32) -> Self {
        StepJob {
            steps: steps.max(1),
            granular: true,
            ..StepJob::whole(scene)
        }
    }

    /// The renderer's stepped frame of `scene`.
    pub fn stepped(scene: &Scene, frame: renderer::SteppedFrame) -> Self {
        StepJob {
            steps: frame.steps().max(1),
            pixels: frame.pixels(),
            granular: frame.is_granular(),
            frame: Some(Box::new(frame)),
            ..StepJob::whole(scene)
        }
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// Steps of the whole frame.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    pub fn steps_done(&self) -> u32 {
        self.done
    }

    pub fn steps_left(&self) -> u32 {
        self.steps - self.done
    }

    /// Viewport pixels of the frame.
    pub fn pixels(&self) -> u64 {
        self.pixels
    }

    /// Whether a call renders the steps asked for (else the whole frame at once).
    pub fn is_granular(&self) -> bool {
        self.granular
    }

    pub fn is_done(&self) -> bool {
        self.done >= self.steps
    }

    /// Counts off at most `n` steps; the steps counted.
    pub fn advance(&mut self, n: u32) -> u32 {
        let k = n.min(self.steps_left());
        self.done += k;
        k
    }

    /// The renderer's stepped frame, for the renderer that began it.
    pub(crate) fn frame_mut(&mut self) -> Option<&mut renderer::SteppedFrame> {
        self.frame.as_deref_mut()
    }

    /// Takes the renderer's count after a call.
    pub(crate) fn sync(&mut self) {
        if let Some(f) = &self.frame {
            self.done = f.steps_done().min(self.steps);
        }
    }
}

/// Maximum-intensity projection along z with the frame's slice distance, taking as long as the
/// cost model `time = a + b·S·P + c·S·P·k` (the controller's own structure, `S` the volume's
/// diagonal over `d`) says.
#[derive(Debug, Clone)]
pub struct SyntheticRenderer {
    /// `[a, b, c]` in the units of [`cost_features`]; `[0; 3]` renders as fast as it can.
    pub cost: [f64; 3],
}

impl SyntheticRenderer {
    pub fn new(cost: [f64; 3]) -> Self {
        SyntheticRenderer { cost }
    }

    /// The slices a frame takes: through the whole volume.
    fn slices(volume: &Volume, scene: &Scene) -> f64 {
        diagonal_slices(volume.dims, scene.slice_distance)
    }

    /// The time a frame should take under the cost model.
    pub fn modelled_time(&self, volume: &Volume, scene: &Scene) -> f64 {
        let pixels = u64::from(scene.viewport.width) * u64::from(scene.viewport.height);
        let phi = cost_features(&Settings::of(scene), Self::slices(volume, scene), pixels);
        (0..3).map(|i| self.cost[i] * phi[i]).sum::<f64>().max(0.0)
    }

    /// The image alone (deterministic in the volume and the scene).
    pub fn project(volume: &Volume, scene: &Scene) -> Vec<f32> {
        let (w, h) = (scene.viewport.width, scene.viewport.height);
        let [nx, ny, nz] = volume.dims;
        let step = scene.slice_distance.max(0.05);
        let mut rgba = Vec::with_capacity(w as usize * h as usize * 4);
        for py in 0..h {
            let y = ((f64::from(py) + 0.5) / f64::from(h) * f64::from(ny)) as u32;
            for px in 0..w {
                let x = ((f64::from(px) + 0.5) / f64::from(w) * f64::from(nx)) as u32;
                let mut m = 0.0f32;
                let mut z = 0.0f32;
                while z < nz as f32 {
                    let zi = (z as u32).min(nz - 1);
                    m = m.max(volume.normalized_at(x.min(nx - 1), y.min(ny - 1), zi));
                    z += step;
                }
                rgba.extend_from_slice(&[m, m, m, 1.0]);
            }
        }
        rgba
    }
}

impl FrameRenderer for SyntheticRenderer {
    fn describe(&self) -> String {
        format!("synthetic (MIP, cost model {:?})", self.cost)
    }

    /// The projection, in the modelled time.
    fn render(&mut self, volume: &Volume, scene: &Scene) -> Result<Frame, RenderFailure> {
        let t0 = Instant::now();
        let target = self.modelled_time(volume, scene);
        let mut f = Self::frame(volume, scene);
        Self::sleep_until(t0, target);
        f.stats.render_s = t0.elapsed().as_secs_f64();
        Ok(f)
    }

    /// One step a slice: each piece takes its share of the modelled time.
    fn begin_steps(&mut self, volume: &Volume, scene: &Scene) -> Result<StepJob, RenderFailure> {
        Ok(StepJob::counted(scene, Self::slices(volume, scene) as u32))
    }

    fn steps(&mut self, job: &mut StepJob, volume: &Volume, max_steps: u32) -> Stepped {
        let t0 = Instant::now();
        let k = job.advance(max_steps);
        let share = f64::from(k) / f64::from(job.steps());
        let target = self.modelled_time(volume, job.scene()) * share;
        let out = (k > 0 && job.is_done()).then(|| Self::frame(volume, job.scene()));
        Self::sleep_until(t0, target);
        Ok(out)
    }
}

impl SyntheticRenderer {
    fn frame(volume: &Volume, scene: &Scene) -> Frame {
        Frame {
            width: scene.viewport.width,
            height: scene.viewport.height,
            rgba: SyntheticRenderer::project(volume, scene),
            stats: FrameStats {
                slices: Self::slices(volume, scene) as u32,
                ..FrameStats::default()
            },
        }
    }

    fn sleep_until(t0: Instant, target_s: f64) {
        let spent = t0.elapsed().as_secs_f64();
        if target_s > spent {
            std::thread::sleep(Duration::from_secs_f64(target_s - spent));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::Voxels;

    #[test]
    fn synthetic_projects_and_takes_its_modelled_time() {
        let mut v = vec![0u8; 8 * 8 * 8];
        v[3 + 8 * (4 + 8 * 5)] = 255;
        let vol = Volume::new([8, 8, 8], Voxels::U8(v)).unwrap();
        let mut scene = Scene::default();
        scene.viewport.width = 8;
        scene.viewport.height = 8;
        scene.slice_distance = 1.0;
        let mut r = SyntheticRenderer::new([0.02, 0.0, 0.0]);
        let f = r.render(&vol, &scene).unwrap();
        assert_eq!((f.width, f.height, f.rgba.len()), (8, 8, 256));
        assert_eq!(f.rgba[(4 * 8 + 3) * 4], 1.0);
        assert_eq!(f.rgba.iter().step_by(4).filter(|&&x| x > 0.0).count(), 1);
        assert!(f.stats.render_s >= 0.02, "{}", f.stats.render_s);
        // ⌈√(3·8²)⌉ = 14 slices through the volume at d = 1.
        assert_eq!(f.stats.slices, 14);
        // In steps: one a slice, each piece its share of the time, the frame at the last.
        let mut job = r.begin_steps(&vol, &scene).unwrap();
        assert_eq!((job.steps(), job.is_granular()), (14, true));
        let t0 = Instant::now();
        assert!(r.render_steps(&mut job, &vol, 7).unwrap().is_none());
        assert!(t0.elapsed().as_secs_f64() >= 0.01);
        assert_eq!(job.steps_done(), 7);
        let last = r.render_steps(&mut job, &vol, 100).unwrap().unwrap();
        assert_eq!(last.rgba, f.rgba);
        assert!(job.is_done());
        assert!(r.render_steps(&mut job, &vol, 1).unwrap().is_none());
    }
}
