//! Convolution-based volumetric illumination (ICS, SCS, PI-ICS, PI-SCS, plus ray-casting
//! baselines) on wgpu, with a CPU reference path, image metrics and PNG/EXR output, and the
//! slice planes (MPR, [`mpr`]) shown beside the 3D view, on the same view geometry ([`view`]).
//!
//! The model is `shared/design/ILLUMINATION.md`. [`plan::FramePlan`] holds everything about a
//! frame that is independent of the backend; [`cpu`], [`gpu`] and [`reference`] execute it stage by stage with
//! the same stage names. [`Renderer`] owns one backend and the caches (pre-integration table,
//! GPU pipelines and buffers) and is what the server and the CLI use.

pub mod cpu;
pub mod frontier;
pub mod gpu;
pub mod metrics;
pub mod mpr;
pub mod output;
pub mod plan;
pub mod preintegration;
pub mod reference;
pub mod scene;
pub mod tf_table;
pub mod view;

pub use plan::{LightBuffer, Pipeline};
pub use scene::{
    Camera, ControlPoint, CropBox, Fidelity, Light, Method, Phong, Projection, Scene, SceneError,
    Settings, TransferFunction, Viewport,
};

use plan::FramePlan;
pub use plan::Region;
use preintegration::PreintegrationCache;
use protocol::{Volume, Voxels};
use std::time::Instant;
use tf_table::TfTable;

/// Which backend a [`Renderer`] uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum BackendKind {
    /// wgpu compute shaders on the first adapter (hardware GPU, or lavapipe when asked for).
    Gpu,
    /// The production CPU path (f32), what machines without a hardware GPU run.
    Cpu,
    /// The f64 reference path: obviously right, slow; for tests and studies, never for users.
    Reference,
}

protocol::named_enum!(BackendKind, "backend" {
    Gpu => "gpu",
    Cpu => "cpu",
    Reference => "reference",
});

/// Why a frame could not be rendered.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("invalid scene field `{field}`: {message}")]
    InvalidScene { field: String, message: String },
    #[error("invalid volume: {0}")]
    InvalidVolume(String),
    #[error("device limit exceeded: {what} = {value}, limit {limit}")]
    DeviceLimit {
        what: String,
        value: u64,
        limit: u64,
    },
    #[error("no wgpu adapter available: {0}")]
    NoAdapter(String),
    #[error("GPU error: {0}")]
    Gpu(String),
    #[error("I/O: {0}")]
    Io(#[from] std::io::Error),
    #[error("output: {0}")]
    Output(#[from] output::OutputError),
}

impl From<SceneError> for RenderError {
    fn from(e: SceneError) -> Self {
        match e {
            SceneError::Invalid { field, message } => RenderError::InvalidScene { field, message },
            other => RenderError::InvalidScene {
                field: "scene".into(),
                message: other.to_string(),
            },
        }
    }
}

/// What a frame cost and what the renderer decided.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FrameStats {
    /// Light slices (steps) processed, over every slicing pass.
    pub slices: u32,
    /// Slabs of the lattice skipped as empty (leading, trailing and merged interior runs).
    pub slices_skipped: u32,
    /// Volume conversion and upload (s).
    pub upload_s: f64,
    /// Everything else up to the readback (s).
    pub render_s: f64,
    /// Whether some light was clamped to its θ_max.
    pub light_clamped: bool,
    /// The largest light angle from the view axis after the clamp (degrees; 0 without light).
    pub clamp_angle_deg: f32,
    pub preintegration_rebuilt: bool,
    pub preintegration_build_s: f64,
    /// f32 voxels that were NaN/Inf and were replaced by 0.
    pub non_finite_voxels: u64,
    /// Light buffer cells over every light (0 without light; an RGB buffer has three values
    /// per cell).
    pub light_cells: u64,
    /// The order of the first slicing pass (the only one unless lights come from both sides).
    pub front_to_back: bool,
    /// CPU path with stage timing on ([`Renderer::set_stage_timing`]): where the time went.
    pub stage_s: StageSeconds,
    /// What the frame modelled: the parts the scene needed and nothing else.
    pub pipeline: Pipeline,
}

/// CPU-seconds per stage of the CPU path, summed over its threads (zero unless measured).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageSeconds {
    /// `light_propagate`: the separable gather of the light buffer.
    pub gather: f64,
    /// `light_attenuate`: the slab's light transmittance.
    pub attenuate: f64,
    /// `eye_composite`: eye samples, shading, compositing.
    pub eye: f64,
    /// `raycast`: the ray-casting baselines.
    pub raycast: f64,
}

impl StageSeconds {
    pub fn add(&mut self, o: &StageSeconds) {
        self.gather += o.gather;
        self.attenuate += o.attenuate;
        self.eye += o.eye;
        self.raycast += o.raycast;
    }

    pub fn total(&self) -> f64 {
        self.gather + self.attenuate + self.eye + self.raycast
    }
}

/// One rendered frame: linear RGBA with the background composited, top row first;
/// alpha is the coverage `1 − T`.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: u32,
    pub height: u32,
    pub rgba: Vec<f32>,
    pub stats: FrameStats,
}

/// The normalised, sanitised scalars of a volume (f32 volumes: NaN/Inf → 0, clamped to [0, 1]).
pub fn normalized_voxels(volume: &Volume) -> (Vec<f32>, u64) {
    match &volume.voxels {
        Voxels::F32(v) => {
            let mut bad = 0u64;
            let out = v
                .iter()
                .map(|&x| {
                    if x.is_finite() {
                        x.clamp(0.0, 1.0)
                    } else {
                        bad += 1;
                        0.0
                    }
                })
                .collect();
            (out, bad)
        }
        _ => (volume.to_normalized_f32(), 0),
    }
}

/// What a backend renders a frame from: the plan, the volume, the TF's table and its version
/// (the key of the backends' caches) and, for the pre-integrated methods, the table of the
/// frame's segment length.
#[derive(Debug, Clone, Copy)]
pub struct FrameInputs<'a> {
    pub plan: &'a FramePlan,
    pub volume: &'a Volume,
    pub tf: &'a TfTable,
    pub tf_version: u64,
    pub pi: Option<&'a preintegration::PreintegrationTable>,
}

/// Owns one backend and the per-scene caches.
#[derive(Debug)]
pub struct Renderer {
    backend: Backend,
    pi_cache: PreintegrationCache,
    tf_cache: Option<(u64, TfTable)>,
    light_readback: bool,
    last_light: Vec<Vec<f32>>,
}

#[derive(Debug)]
enum Backend {
    Cpu(Box<cpu::CpuBackend>),
    Reference,
    Gpu(Box<gpu::GpuBackend>),
}

impl Renderer {
    pub fn new(kind: BackendKind) -> Result<Renderer, RenderError> {
        let backend = match kind {
            BackendKind::Cpu => Backend::Cpu(Box::default()),
            BackendKind::Reference => Backend::Reference,
            BackendKind::Gpu => Backend::Gpu(Box::new(gpu::GpuBackend::new()?)),
        };
        Ok(Renderer {
            backend,
            pi_cache: PreintegrationCache::default(),
            tf_cache: None,
            light_readback: false,
            last_light: Vec::new(),
        })
    }

    /// A hardware GPU when the machine has one, else the CPU path; logs which and why.
    ///
    /// A software Vulkan adapter (Mesa lavapipe, wgpu's `DeviceType::Cpu`) is never chosen here:
    /// the CPU path is faster on the same cores. Adapters are only enumerated, so a machine
    /// without a GPU never opens a software device just to find that out.
    pub fn new_auto() -> Result<Renderer, RenderError> {
        let r = match gpu::hardware_adapter() {
            Some(name) => match Renderer::new(BackendKind::Gpu) {
                Ok(r) => r,
                Err(e) => {
                    tracing::warn!("GPU {name} could not be opened ({e}); using the CPU path");
                    Renderer::new(BackendKind::Cpu)?
                }
            },
            None => {
                tracing::info!("no hardware GPU adapter: using the CPU path");
                Renderer::new(BackendKind::Cpu)?
            }
        };
        tracing::info!("renderer backend: {}", r.backend_description());
        Ok(r)
    }

    pub fn kind(&self) -> BackendKind {
        match self.backend {
            Backend::Cpu(_) => BackendKind::Cpu,
            Backend::Reference => BackendKind::Reference,
            Backend::Gpu(_) => BackendKind::Gpu,
        }
    }

    pub fn backend_description(&self) -> String {
        match &self.backend {
            Backend::Cpu(c) => format!(
                "cpu: {} threads, {} kernels",
                rayon::current_num_threads(),
                c.isa().name()
            ),
            Backend::Reference => {
                format!("reference (f64): {} threads", rayon::current_num_threads())
            }
            Backend::Gpu(g) => format!("gpu: {}", g.description()),
        }
    }

    /// Whether frames are rendered by a software rasteriser posing as a GPU (lavapipe).
    pub fn is_software_gpu(&self) -> bool {
        matches!(&self.backend, Backend::Gpu(g) if g.is_software())
    }

    /// The adapter's largest 2-D texture edge (viewport limit), or the scene limit on the CPU.
    pub fn max_viewport(&self) -> u32 {
        match &self.backend {
            Backend::Cpu(_) | Backend::Reference => scene::MAX_VIEWPORT,
            Backend::Gpu(g) => g.max_texture_2d().min(scene::MAX_VIEWPORT),
        }
    }

    /// Measure the CPU path's stages ([`FrameStats::stage_s`]; a clock read per band and stage).
    pub fn set_stage_timing(&mut self, on: bool) {
        if let Backend::Cpu(c) = &mut self.backend {
            c.set_stage_timing(on);
        }
    }

    /// The CPU path's kernels (benchmarks compare them; [`cpu::Isa::detect`] picks the fastest
    /// this CPU runs). Other backends ignore it.
    pub fn set_cpu_isa(&mut self, isa: cpu::Isa) {
        if let Backend::Cpu(c) = &mut self.backend {
            c.set_isa(isa);
        }
    }

    /// The CPU path's segment-end skipping in the pre-integrated methods
    /// ([`cpu::CpuBackend::set_segment_skipping`]); other backends ignore it.
    pub fn set_cpu_segment_skipping(&mut self, on: bool) {
        if let Backend::Cpu(c) = &mut self.backend {
            c.set_segment_skipping(on);
        }
    }

    /// Keep a copy of the last light buffer of each frame (tests and diagnostics; costs a
    /// readback on the GPU).
    pub fn set_light_readback(&mut self, on: bool) {
        self.light_readback = on;
    }

    /// The last light buffer `L_q` of the previous frame's first light (grid cells, row-major;
    /// an RGB buffer has its three values per cell together), if enabled.
    pub fn last_light_buffer(&self) -> Option<&[f32]> {
        self.last_light.first().map(Vec::as_slice)
    }

    /// [`Self::last_light_buffer`] of every light, pass by pass in the plan's order.
    pub fn last_light_buffers(&self) -> &[Vec<f32>] {
        &self.last_light
    }

    /// Renders one frame of `volume` with `scene`.
    pub fn render(&mut self, volume: &Volume, scene: &Scene) -> Result<Frame, RenderError> {
        self.render_region(volume, scene, None)
    }

    /// Renders `region` of the frame of `volume` with `scene` (the whole frame for `None`): a
    /// `region.width × region.height` frame whose pixels are the whole frame's there
    /// ([`FramePlan::new_region`]). The pieces of a long frame can so be rendered one at a
    /// time, between other frames.
    pub fn render_region(
        &mut self,
        volume: &Volume,
        scene: &Scene,
        region: Option<Region>,
    ) -> Result<Frame, RenderError> {
        let t0 = Instant::now();
        let (plan, mut stats, version) = self.prepare(volume, scene, region)?;
        let Some((_, tf)) = &self.tf_cache else {
            return Err(RenderError::Gpu("TF cache empty".into()));
        };
        let pi = preintegration_for(&mut self.pi_cache, &plan, tf, version, &mut stats);
        let inputs = FrameInputs {
            plan: &plan,
            volume,
            tf,
            tf_version: version,
            pi,
        };
        let (rgba, light) = execute(&mut self.backend, &inputs, self.light_readback, &mut stats)?;
        self.last_light = light;
        stats.render_s = t0.elapsed().as_secs_f64() - stats.upload_s;
        Ok(Frame {
            width: plan.view.width,
            height: plan.view.height,
            rgba,
            stats,
        })
    }

    /// Starts a frame of `volume` with `scene` to be rendered a few steps at a time
    /// ([`Renderer::render_steps`]), so that a frame far longer than the time between two
    /// others (a converged reference, say) can be rendered in the gaps. The frame keeps its
    /// own plan and tables, and on the CPU path its own buffers: frames rendered between its
    /// pieces do not disturb it.
    pub fn begin_steps(
        &mut self,
        volume: &Volume,
        scene: &Scene,
    ) -> Result<SteppedFrame, RenderError> {
        let (plan, mut stats, version) = self.prepare(volume, scene, None)?;
        let Some((_, tf)) = &self.tf_cache else {
            return Err(RenderError::Gpu("TF cache empty".into()));
        };
        let pi = preintegration_for(&mut self.pi_cache, &plan, tf, version, &mut stats).cloned();
        let steps = match &self.backend {
            Backend::Cpu(_) => cpu::CpuBackend::units(&plan),
            Backend::Reference | Backend::Gpu(_) => 1,
        };
        Ok(SteppedFrame {
            tf: tf.clone(),
            tf_version: version,
            pi,
            stats,
            cpu: None,
            cursor: cpu::Cursor::default(),
            backend_kind: self.kind(),
            steps,
            done: 0,
            render_s: 0.0,
            plan,
        })
    }

    /// Renders at most `max_steps` more steps of `frame` ([`Renderer::begin_steps`]) and returns
    /// the frame when its last step is done. `volume` must be the one the frame was begun
    /// with. The CPU path renders exactly the steps asked for; the other backends render the
    /// whole frame in the first call (one step).
    pub fn render_steps(
        &mut self,
        frame: &mut SteppedFrame,
        volume: &Volume,
        max_steps: u32,
    ) -> Result<Option<Frame>, RenderError> {
        if volume.dims != frame.plan.view.dims {
            return Err(RenderError::InvalidVolume(format!(
                "a stepped frame of a {:?} volume continued with a {:?} one",
                frame.plan.view.dims, volume.dims
            )));
        }
        if frame.done >= frame.steps {
            return Err(RenderError::InvalidScene {
                field: "steps".into(),
                message: "the stepped frame is already finished".into(),
            });
        }
        let t0 = Instant::now();
        let rgba = match &self.backend {
            Backend::Cpu(own) => {
                let isa = own.isa();
                let mut cpu = frame.cpu.take().unwrap_or_else(|| {
                    let mut c = Box::new(cpu::CpuBackend::new());
                    c.set_isa(isa);
                    c
                });
                let mut cursor = std::mem::take(&mut frame.cursor);
                let out = cpu.render_units(&frame.inputs(volume), false, &mut cursor, max_steps);
                frame.cpu = Some(cpu);
                frame.cursor = cursor;
                frame.done = frame.cursor.done();
                match out? {
                    Some(f) => {
                        frame.stats.non_finite_voxels = f.non_finite_voxels;
                        frame.stats.upload_s += f.upload_s;
                        Some(f.rgba)
                    }
                    None => None,
                }
            }
            Backend::Reference | Backend::Gpu(_) => {
                let inputs = frame.inputs(volume);
                let mut stats = frame.stats.clone();
                let (rgba, _) = execute(&mut self.backend, &inputs, false, &mut stats)?;
                frame.stats = stats;
                frame.done = frame.steps;
                Some(rgba)
            }
        };
        frame.render_s += t0.elapsed().as_secs_f64();
        Ok(rgba.map(|rgba| {
            // Drop the frame's own buffers with the frame: they were for this frame only.
            frame.cpu = None;
            let mut stats = frame.stats.clone();
            stats.render_s = frame.render_s - stats.upload_s;
            Frame {
                width: frame.plan.view.width,
                height: frame.plan.view.height,
                rgba,
                stats,
            }
        }))
    }

    /// The plan of `region` of a frame of `volume` with `scene`, the statistics the plan
    /// decides, and the TF version (the TF cache holds its table).
    fn prepare(
        &mut self,
        volume: &Volume,
        scene: &Scene,
        region: Option<Region>,
    ) -> Result<(FramePlan, FrameStats, u64), RenderError> {
        scene.validate()?;
        let version = scene.transfer_function.version();
        if self.tf_cache.as_ref().is_none_or(|(v, _)| *v != version) {
            self.tf_cache = Some((version, TfTable::new(&scene.transfer_function)));
        }
        let Some((_, tf)) = &self.tf_cache else {
            return Err(RenderError::Gpu("TF cache empty".into()));
        };
        let plan = FramePlan::new_region(volume, scene, tf, region)?;
        let stats = FrameStats {
            slices: plan.total_steps() as u32,
            slices_skipped: plan.n_slabs.saturating_sub(plan.occupied_steps()),
            light_clamped: plan.lights().any(|l| l.clamped),
            clamp_angle_deg: plan
                .lights()
                .map(|l| l.angle_deg as f32)
                .fold(0.0, f32::max),
            light_cells: if plan.has_light() {
                plan.lights().map(|l| l.grid.cells() as u64).sum()
            } else {
                0
            },
            front_to_back: plan.first_pass().front_to_back,
            pipeline: plan.pipeline,
            ..FrameStats::default()
        };
        Ok((plan, stats, version))
    }
}

/// The pre-integration table of `plan`'s segment length (`None` unless its method is
/// pre-integrated), from `cache`; records in `stats` whether it was rebuilt.
fn preintegration_for<'c>(
    cache: &'c mut PreintegrationCache,
    plan: &FramePlan,
    tf: &TfTable,
    version: u64,
    stats: &mut FrameStats,
) -> Option<&'c preintegration::PreintegrationTable> {
    if !plan.method.is_preintegrated() {
        return None;
    }
    let delta = plan.d / f64::from(plan.n_sub + 1);
    let (t, rebuilt, secs) = cache.get(tf, version, delta);
    stats.preintegration_rebuilt = rebuilt;
    stats.preintegration_build_s = secs;
    Some(t)
}

/// Runs a frame on `backend`: linear RGBA and, with `light_readback`, the last light buffers.
fn execute(
    backend: &mut Backend,
    inputs: &FrameInputs<'_>,
    light_readback: bool,
    stats: &mut FrameStats,
) -> Result<(Vec<f32>, Vec<Vec<f32>>), RenderError> {
    let (plan, volume) = (inputs.plan, inputs.volume);
    match backend {
        Backend::Cpu(c) => {
            let f = c.render(inputs, light_readback)?;
            stats.non_finite_voxels = f.non_finite_voxels;
            stats.upload_s = f.upload_s;
            stats.stage_s = f.stage_s;
            Ok((f.rgba, f.light))
        }
        Backend::Reference => {
            let tu = Instant::now();
            let (data, bad) = normalized_voxels(volume);
            stats.non_finite_voxels = bad;
            stats.upload_s = tu.elapsed().as_secs_f64();
            let vol = reference::CpuVolume {
                dims: volume.dims,
                data: &data,
            };
            let (rgba, light) = reference::render_with_light(plan, &vol, inputs.tf, inputs.pi);
            let light = if light_readback {
                light
                    .iter()
                    .map(|l| l.iter().map(|&v| v as f32).collect())
                    .collect()
            } else {
                Vec::new()
            };
            Ok((rgba, light))
        }
        Backend::Gpu(g) => g.render(inputs, light_readback, stats),
    }
}

/// A frame rendered a few steps at a time ([`Renderer::begin_steps`]): a step is one slice of
/// a slicing pass (an eye slab of a pass without light) or a row band of a ray-cast frame on
/// the CPU path, the whole frame on the other backends.
#[derive(Debug)]
pub struct SteppedFrame {
    plan: FramePlan,
    tf: TfTable,
    tf_version: u64,
    pi: Option<preintegration::PreintegrationTable>,
    stats: FrameStats,
    /// The CPU path's buffers of this frame (made at its first step, dropped at its last).
    cpu: Option<Box<cpu::CpuBackend>>,
    cursor: cpu::Cursor,
    backend_kind: BackendKind,
    steps: u32,
    done: u32,
    render_s: f64,
}

impl SteppedFrame {
    fn inputs<'a>(&'a self, volume: &'a Volume) -> FrameInputs<'a> {
        FrameInputs {
            plan: &self.plan,
            volume,
            tf: &self.tf,
            tf_version: self.tf_version,
            pi: self.pi.as_ref(),
        }
    }

    /// Steps of the whole frame.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// Steps rendered so far.
    pub fn steps_done(&self) -> u32 {
        self.done
    }

    /// Viewport pixels of the frame (what one step of a slicing pass walks at most).
    pub fn pixels(&self) -> u64 {
        u64::from(self.plan.view.width) * u64::from(self.plan.view.height)
    }

    /// Whether a call renders the steps asked for (the CPU path), rather than the whole frame.
    pub fn is_granular(&self) -> bool {
        matches!(self.backend_kind, BackendKind::Cpu)
    }

    /// Whether every step is rendered.
    pub fn is_done(&self) -> bool {
        self.done >= self.steps
    }
}

// The server moves a renderer into its render thread.
const _: fn() = || {
    fn assert_send<T: Send>() {}
    assert_send::<Renderer>();
};
