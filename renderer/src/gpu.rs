//! The wgpu path: executes a [`FramePlan`] with compute shaders (`renderer/shaders/`).
//!
//! Stages (one WGSL file each, compiled after `common.wgsl`): `slice_step.wgsl` (one dispatch
//! per light slice and light: `light_propagate.wgsl` for that light's grid cells,
//! `eye_composite.wgsl` for the pixels of the slab whose light is complete) and `raycast.wgsl`.
//! All dispatches of a frame (every slicing pass, each with its pipeline and frame uniforms) are
//! recorded in one command encoder and one submission; per-dispatch parameters live in one
//! storage buffer bound with dynamic offsets. The volume is uploaded each frame to a 3-D texture
//! (u8 → R8Unorm, u16 → R16Unorm when the adapter has it, else R32Float, f32 → R32Float after
//! sanitising) and sampled with `textureLoad` + manual trilinear, so the result is independent of
//! the adapter's filtering precision and of format filterability. Pipelines are cached per scene
//! shape (override constants: subsamples, PI, paper, order, lights of the pass, light-buffer
//! channels, own light extinction, Phong).

use crate::plan::{EyeJob, FramePlan, Pass};
use crate::preintegration::PreintegrationTable;
use crate::scene::MAX_LIGHTS;
use crate::scene::{Fidelity, Method};
use crate::tf_table::TfTable;
use crate::{FrameInputs, FrameStats, RenderError};
use bytemuck::{Pod, Zeroable};
use glam::DVec3;
use protocol::{Volume, Voxels};
use std::collections::HashMap;
use std::time::Instant;

/// The shader sources, embedded at build time.
pub const COMMON_WGSL: &str = include_str!("../shaders/common.wgsl");
pub const LIGHT_PROPAGATE_WGSL: &str = include_str!("../shaders/light_propagate.wgsl");
pub const EYE_COMPOSITE_WGSL: &str = include_str!("../shaders/eye_composite.wgsl");
pub const SLICE_STEP_WGSL: &str = include_str!("../shaders/slice_step.wgsl");
pub const RAYCAST_WGSL: &str = include_str!("../shaders/raycast.wgsl");

/// Full source of the slice-step pipeline.
pub fn slice_step_source() -> String {
    [
        COMMON_WGSL,
        LIGHT_PROPAGATE_WGSL,
        EYE_COMPOSITE_WGSL,
        SLICE_STEP_WGSL,
    ]
    .join("\n")
}
/// Full source of the ray-casting pipeline.
pub fn raycast_source() -> String {
    [COMMON_WGSL, RAYCAST_WGSL].join("\n")
}

/// Alignment of per-dispatch parameters in the step buffer (WebGPU's minimum uniform offset
/// alignment is at most 256 on every adapter).
const STEP_STRIDE: u64 = 256;
/// Largest number of 1-2-1 passes one dispatch applies (5×5 taps); more go to extra dispatches.
pub const MAX_PASSES_PER_DISPATCH: u32 = 2;
/// Poll timeout for a frame (lavapipe can be slow on large frames).
const FRAME_TIMEOUT_S: u64 = 600;

// Flags, keep in sync with FLAG_* in shaders/common.wgsl.
const FLAG_LIGHT: i32 = 1;
const FLAG_PROPAGATE: i32 = 2;
const FLAG_ATTENUATE: i32 = 4;
const FLAG_EYE: i32 = 8;
const FLAG_EYE_NEXT: i32 = 16;
const FLAG_BLUR_ONLY: i32 = 32;

/// One light of a pass. Keep in sync with `LightU` in shaders/common.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct LightGpu {
    /// xyz direction to the light (view space), w = path scale.
    pub dir: [f32; 4],
    pub radiance: [f32; 4],
    /// xy = shift per slab (cells), zw = plane-pixel position of the corner of cell (0, 0).
    pub delta: [f32; 4],
    /// x = plane pixels per cell, y unused, zw = nx, ny of the light's grid.
    pub grid: [i32; 4],
}
const _: () = assert!(std::mem::size_of::<LightGpu>() == 64);

/// Keep in sync with `FrameU` in shaders/common.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct FrameGpu {
    pub idx_o: [f32; 4],
    pub idx_ax: [f32; 4],
    pub idx_ay: [f32; 4],
    pub idx_az: [f32; 4],
    pub box_lo: [f32; 4],
    pub box_hi: [f32; 4],
    pub idx_per_world: [f32; 4],
    pub basis_u: [f32; 4],
    pub basis_w: [f32; 4],
    pub basis_v: [f32; 4],
    /// Ambient term of the pass, `1 − k_a`, ε_T, travel sign.
    pub shade: [f32; 4],
    /// d, Δ.
    pub lattice: [f32; 4],
    pub cam: [f32; 4],
    pub phong: [f32; 4],
    pub dims: [u32; 4],
    /// Width, height, lights of the pass, first accumulator entry of the pass.
    pub view: [u32; 4],
    pub lights: [LightGpu; MAX_LIGHTS],
}
const _: () = assert!(std::mem::size_of::<FrameGpu>() == 512);
/// Distance between the passes' frame uniforms in their buffer (a multiple of 256, WebGPU's
/// largest minimum uniform offset alignment).
const FRAME_STRIDE: u64 = 512;
const _: () = assert!(std::mem::size_of::<FrameGpu>() as u64 <= FRAME_STRIDE);
/// Slicing passes a frame has at most (one per travel order).
const MAX_PASSES: u64 = 2;

/// Keep in sync with `StepU` in shaders/common.wgsl.
#[repr(C)]
#[derive(Debug, Clone, Copy, Pod, Zeroable)]
pub struct StepGpu {
    pub z: [f32; 4],
    /// xy = fractional shear of the light plane of this dispatch's light.
    pub frac: [f32; 4],
    pub off: [i32; 4],
    /// Source L', destination L, destination L' (value offsets), this dispatch's light.
    pub buf: [u32; 4],
    /// Per light: eye plane's fractional shear (xy), the next plane's (zw).
    pub eye_frac: [[f32; 4]; MAX_LIGHTS],
    /// Per light: offsets of the eye plane's L (x) and the next plane's (y).
    pub eye_buf: [[u32; 4]; MAX_LIGHTS],
    /// yz = the ray casters' slab range.
    pub range: [u32; 4],
}
const _: () = assert!(std::mem::size_of::<StepGpu>() == 208);
const _: () = assert!(std::mem::size_of::<StepGpu>() as u64 <= STEP_STRIDE);

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
struct PipelineKey {
    raycast: bool,
    n_sub: u32,
    pi: bool,
    paper: bool,
    ftb: bool,
    lights: u32,
    channels: u32,
    own_extinction: bool,
    phong: bool,
}

#[derive(Debug)]
struct VolumeTex {
    dims: [u32; 3],
    format: wgpu::TextureFormat,
    view: wgpu::TextureView,
    texture: wgpu::Texture,
}

#[derive(Debug)]
struct Buffers {
    /// Light-buffer values (every light's slots).
    light_values: u64,
    /// Accumulator entries (pixels × passes).
    acc: u64,
    steps: u64,
    light: wgpu::Buffer,
    acc_buf: wgpu::Buffer,
    staging: wgpu::Buffer,
    step: wgpu::Buffer,
}

/// One adapter, its device and the caches of a renderer.
#[derive(Debug)]
pub struct GpuBackend {
    device: wgpu::Device,
    queue: wgpu::Queue,
    info: wgpu::AdapterInfo,
    limits: wgpu::Limits,
    norm16: bool,
    layout: wgpu::BindGroupLayout,
    pipeline_layout: wgpu::PipelineLayout,
    step_module: wgpu::ShaderModule,
    raycast_module: wgpu::ShaderModule,
    pipelines: HashMap<PipelineKey, wgpu::ComputePipeline>,
    frame_buf: wgpu::Buffer,
    volume: Option<VolumeTex>,
    tf_tex: Option<(u64, wgpu::Texture, wgpu::TextureView)>,
    pi_tex: Option<((u64, u64), wgpu::Texture, wgpu::TextureView)>,
    dummy_pi: (wgpu::Texture, wgpu::TextureView),
    buffers: Option<Buffers>,
}

fn gpu_err(e: impl std::fmt::Display) -> RenderError {
    RenderError::Gpu(e.to_string())
}

/// The instance every probe and backend uses (validation layers off: Debian's old layers
/// misreport SPIR-V).
fn instance() -> wgpu::Instance {
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle();
    desc.backends = wgpu::Backends::all();
    desc.flags = wgpu::InstanceFlags::empty();
    wgpu::Instance::new(desc)
}

/// The name of the first hardware GPU adapter (integrated, discrete or virtual), if any.
/// Software rasterisers (`DeviceType::Cpu`, e.g. lavapipe) and unknown types do not count.
///
/// On Linux a hardware Vulkan driver needs a DRM render node (`/dev/dri/renderD*`, Mesa's
/// drivers) or an NVIDIA device node (`/dev/nvidia*`); without either the Vulkan loader is not
/// even asked, so a machine without a GPU neither pays for loading lavapipe nor prints its
/// start-up noise.
pub fn hardware_adapter() -> Option<String> {
    if !gpu_device_nodes_present() {
        return None;
    }
    let adapters = pollster::block_on(instance().enumerate_adapters(wgpu::Backends::all()));
    adapters.iter().map(|a| a.get_info()).find_map(|info| {
        matches!(
            info.device_type,
            wgpu::DeviceType::DiscreteGpu
                | wgpu::DeviceType::IntegratedGpu
                | wgpu::DeviceType::VirtualGpu
        )
        .then_some(info.name)
    })
}

/// Whether the machine has a device node a hardware GPU driver could use (always true off
/// Linux, where the loader is asked directly).
fn gpu_device_nodes_present() -> bool {
    if !cfg!(target_os = "linux") {
        return true;
    }
    let has = |dir: &str, prefix: &str| {
        std::fs::read_dir(dir).is_ok_and(|entries| {
            entries
                .filter_map(Result::ok)
                .any(|e| e.file_name().to_string_lossy().starts_with(prefix))
        })
    };
    has("/dev/dri", "renderD") || has("/dev", "nvidia")
}

impl GpuBackend {
    /// Opens the first adapter (validation layers off: Debian's old layers misreport SPIR-V).
    pub fn new() -> Result<GpuBackend, RenderError> {
        let instance = instance();
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            force_fallback_adapter: false,
            compatible_surface: None,
            apply_limit_buckets: false,
        }))
        .map_err(|e| RenderError::NoAdapter(e.to_string()))?;
        let info = adapter.get_info();
        let features = adapter.features();
        let norm16 = features.contains(wgpu::Features::TEXTURE_FORMAT_16BIT_NORM);
        let required_features = if norm16 {
            wgpu::Features::TEXTURE_FORMAT_16BIT_NORM
        } else {
            wgpu::Features::empty()
        };
        let limits = adapter.limits();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("renderer"),
            required_features,
            required_limits: limits.clone(),
            ..Default::default()
        }))
        .map_err(gpu_err)?;

        let tex_entry =
            |binding: u32, dim: wgpu::TextureViewDimension| wgpu::BindGroupLayoutEntry {
                binding,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Texture {
                    sample_type: wgpu::TextureSampleType::Float { filterable: false },
                    view_dimension: dim,
                    multisampled: false,
                },
                count: None,
            };
        let buf_entry = |binding: u32, ty: wgpu::BufferBindingType, dynamic: bool, size: u64| {
            wgpu::BindGroupLayoutEntry {
                binding,
                visibility: wgpu::ShaderStages::COMPUTE,
                ty: wgpu::BindingType::Buffer {
                    ty,
                    has_dynamic_offset: dynamic,
                    min_binding_size: std::num::NonZeroU64::new(size),
                },
                count: None,
            }
        };
        let layout = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("renderer"),
            entries: &[
                buf_entry(
                    0,
                    wgpu::BufferBindingType::Uniform,
                    false,
                    std::mem::size_of::<FrameGpu>() as u64,
                ),
                buf_entry(
                    1,
                    wgpu::BufferBindingType::Storage { read_only: true },
                    true,
                    std::mem::size_of::<StepGpu>() as u64,
                ),
                tex_entry(2, wgpu::TextureViewDimension::D3),
                tex_entry(3, wgpu::TextureViewDimension::D2),
                tex_entry(4, wgpu::TextureViewDimension::D2),
                buf_entry(
                    5,
                    wgpu::BufferBindingType::Storage { read_only: false },
                    false,
                    4,
                ),
                buf_entry(
                    6,
                    wgpu::BufferBindingType::Storage { read_only: false },
                    false,
                    16,
                ),
            ],
        });
        let pipeline_layout = device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some("renderer"),
            bind_group_layouts: &[Some(&layout)],
            immediate_size: 0,
        });
        let scope = device.push_error_scope(wgpu::ErrorFilter::Validation);
        let step_module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("slice_step"),
            source: wgpu::ShaderSource::Wgsl(slice_step_source().into()),
        });
        let raycast_module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("raycast"),
            source: wgpu::ShaderSource::Wgsl(raycast_source().into()),
        });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(RenderError::Gpu(format!("shader compilation: {e}")));
        }
        let frame_buf = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("frame uniforms"),
            size: FRAME_STRIDE * MAX_PASSES,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let dummy_pi = Self::make_tex2d(&device, 2, 2, "dummy pi");
        Ok(GpuBackend {
            device,
            queue,
            info,
            limits,
            norm16,
            layout,
            pipeline_layout,
            step_module,
            raycast_module,
            pipelines: HashMap::new(),
            frame_buf,
            volume: None,
            tf_tex: None,
            pi_tex: None,
            dummy_pi,
            buffers: None,
        })
    }

    /// e.g. "llvmpipe (LLVM 15.0.6, 256 bits) (Cpu, Vulkan)".
    pub fn description(&self) -> String {
        format!(
            "{} ({:?}, {:?})",
            self.info.name, self.info.device_type, self.info.backend
        )
    }

    /// Whether the adapter is a software rasteriser (lavapipe / llvmpipe).
    pub fn is_software(&self) -> bool {
        self.info.device_type == wgpu::DeviceType::Cpu
    }

    pub fn max_texture_2d(&self) -> u32 {
        self.limits.max_texture_dimension_2d
    }

    fn make_tex2d(
        device: &wgpu::Device,
        w: u32,
        h: u32,
        label: &str,
    ) -> (wgpu::Texture, wgpu::TextureView) {
        let t = device.create_texture(&wgpu::TextureDescriptor {
            label: Some(label),
            size: wgpu::Extent3d {
                width: w,
                height: h,
                depth_or_array_layers: 1,
            },
            mip_level_count: 1,
            sample_count: 1,
            dimension: wgpu::TextureDimension::D2,
            format: wgpu::TextureFormat::Rgba32Float,
            usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
            view_formats: &[],
        });
        let v = t.create_view(&wgpu::TextureViewDescriptor::default());
        (t, v)
    }

    fn write_tex2d(&self, tex: &wgpu::Texture, w: u32, h: u32, data: &[[f32; 4]]) {
        self.queue.write_texture(
            wgpu::TexelCopyTextureInfo {
                texture: tex,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            bytemuck::cast_slice(data),
            wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(w * 16),
                rows_per_image: Some(h),
            },
            wgpu::Extent3d {
                width: w,
                height: h,
                depth_or_array_layers: 1,
            },
        );
    }

    fn pipeline(&mut self, key: PipelineKey) -> Result<wgpu::ComputePipeline, RenderError> {
        if let Some(p) = self.pipelines.get(&key) {
            return Ok(p.clone());
        }
        let b = |v: bool| if v { 1.0 } else { 0.0 };
        let mut constants: Vec<(&str, f64)> = vec![
            ("USE_PI", b(key.pi)),
            ("FTB", b(key.ftb)),
            ("N_LIGHTS", f64::from(key.lights)),
        ];
        let module = if key.raycast {
            constants.push(("PHONG", b(key.phong)));
            &self.raycast_module
        } else {
            constants.push(("N_SUB", f64::from(key.n_sub)));
            constants.push(("PAPER", b(key.paper)));
            constants.push(("CH", f64::from(key.channels)));
            constants.push(("OWN_EXT", b(key.own_extinction)));
            &self.step_module
        };
        // Only the overrides a module uses may be given: raycast.wgsl does not use N_SUB, PAPER,
        // CH or OWN_EXT, slice_step does not use PHONG; naga drops unused overrides, so pass
        // only used ones.
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        let p = self
            .device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(if key.raycast { "raycast" } else { "slice_step" }),
                layout: Some(&self.pipeline_layout),
                module,
                entry_point: Some("main"),
                compilation_options: wgpu::PipelineCompilationOptions {
                    constants: &constants,
                    zero_initialize_workgroup_memory: false,
                },
                cache: None,
            });
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(RenderError::Gpu(format!("pipeline {key:?}: {e}")));
        }
        self.pipelines.insert(key, p.clone());
        Ok(p)
    }

    fn upload_volume(
        &mut self,
        volume: &Volume,
        stats: &mut FrameStats,
    ) -> Result<(), RenderError> {
        let dims = volume.dims;
        let max3 = self.limits.max_texture_dimension_3d;
        if let Some(&v) = dims.iter().find(|&&v| v > max3) {
            return Err(RenderError::DeviceLimit {
                what: "volume dimension (3-D texture size)".into(),
                value: u64::from(v),
                limit: u64::from(max3),
            });
        }
        let (format, bytes): (wgpu::TextureFormat, std::borrow::Cow<'_, [u8]>) =
            match &volume.voxels {
                Voxels::U8(v) => (wgpu::TextureFormat::R8Unorm, v.as_slice().into()),
                Voxels::U16(v) if self.norm16 => (
                    wgpu::TextureFormat::R16Unorm,
                    bytemuck::cast_slice::<u16, u8>(v).to_vec().into(),
                ),
                Voxels::U16(_) | Voxels::F32(_) => {
                    let (data, bad) = crate::normalized_voxels(volume);
                    stats.non_finite_voxels = bad;
                    (
                        wgpu::TextureFormat::R32Float,
                        bytemuck::cast_slice::<f32, u8>(&data).to_vec().into(),
                    )
                }
            };
        let fresh = self
            .volume
            .as_ref()
            .is_some_and(|t| t.dims == dims && t.format == format);
        if !fresh {
            let texture = self.device.create_texture(&wgpu::TextureDescriptor {
                label: Some("volume"),
                size: wgpu::Extent3d {
                    width: dims[0],
                    height: dims[1],
                    depth_or_array_layers: dims[2],
                },
                mip_level_count: 1,
                sample_count: 1,
                dimension: wgpu::TextureDimension::D3,
                format,
                usage: wgpu::TextureUsages::TEXTURE_BINDING | wgpu::TextureUsages::COPY_DST,
                view_formats: &[],
            });
            let view = texture.create_view(&wgpu::TextureViewDescriptor::default());
            self.volume = Some(VolumeTex {
                dims,
                format,
                view,
                texture,
            });
        }
        let Some(vt) = &self.volume else {
            return Err(RenderError::Gpu("volume texture missing".into()));
        };
        let bpp = match format {
            wgpu::TextureFormat::R8Unorm => 1,
            wgpu::TextureFormat::R16Unorm => 2,
            _ => 4,
        };
        self.queue.write_texture(
            wgpu::TexelCopyTextureInfo {
                texture: &vt.texture,
                mip_level: 0,
                origin: wgpu::Origin3d::ZERO,
                aspect: wgpu::TextureAspect::All,
            },
            &bytes,
            wgpu::TexelCopyBufferLayout {
                offset: 0,
                bytes_per_row: Some(dims[0] * bpp),
                rows_per_image: Some(dims[1]),
            },
            wgpu::Extent3d {
                width: dims[0],
                height: dims[1],
                depth_or_array_layers: dims[2],
            },
        );
        Ok(())
    }

    /// Buffers for `light_values` light-buffer values, `acc` accumulator entries (pixels ×
    /// passes) and `steps` dispatches.
    fn ensure_buffers(
        &mut self,
        light_values: u64,
        acc: u64,
        steps: u64,
    ) -> Result<(), RenderError> {
        let max_bind = self.limits.max_storage_buffer_binding_size;
        let max_buf = self.limits.max_buffer_size;
        let light_bytes = light_values * 4;
        let acc_bytes = acc * 16;
        for (what, v) in [
            ("light buffer bytes", light_bytes),
            ("accumulator bytes", acc_bytes),
        ] {
            if v > max_bind.min(max_buf) {
                return Err(RenderError::DeviceLimit {
                    what: what.into(),
                    value: v,
                    limit: max_bind.min(max_buf),
                });
            }
        }
        if steps * STEP_STRIDE > max_buf {
            return Err(RenderError::DeviceLimit {
                what: "step parameter bytes".into(),
                value: steps * STEP_STRIDE,
                limit: max_buf,
            });
        }
        let fits = self
            .buffers
            .as_ref()
            .is_some_and(|b| b.light_values >= light_values && b.acc == acc && b.steps >= steps);
        if fits {
            return Ok(());
        }
        let mk = |label: &str, size: u64, usage: wgpu::BufferUsages| {
            self.device.create_buffer(&wgpu::BufferDescriptor {
                label: Some(label),
                size,
                usage,
                mapped_at_creation: false,
            })
        };
        use wgpu::BufferUsages as U;
        let steps = steps.next_power_of_two().max(64);
        self.buffers = Some(Buffers {
            light_values,
            acc,
            steps,
            light: mk("light", light_bytes.max(16), U::STORAGE | U::COPY_SRC),
            acc_buf: mk(
                "accumulator",
                acc_bytes,
                U::STORAGE | U::COPY_SRC | U::COPY_DST,
            ),
            staging: mk("readback", acc_bytes, U::MAP_READ | U::COPY_DST),
            step: mk("steps", steps * STEP_STRIDE, U::STORAGE | U::COPY_DST),
        });
        Ok(())
    }

    /// Renders `plan`; returns linear RGBA (finalised with [`FramePlan::finalize_pixel`]) and, when
    /// `light_readback`, the last light buffer of every light.
    pub fn render(
        &mut self,
        inputs: &FrameInputs<'_>,
        light_readback: bool,
        stats: &mut FrameStats,
    ) -> Result<(Vec<f32>, Vec<Vec<f32>>), RenderError> {
        let (plan, volume, tf) = (inputs.plan, inputs.volume, inputs.tf);
        let (tf_version, pi) = (inputs.tf_version, inputs.pi);
        let max2 = self.limits.max_texture_dimension_2d;
        for v in [plan.view.width, plan.view.height] {
            if v > max2 {
                return Err(RenderError::DeviceLimit {
                    what: "viewport edge (2-D texture size)".into(),
                    value: u64::from(v),
                    limit: u64::from(max2),
                });
            }
        }
        let tu = Instant::now();
        self.upload_volume(volume, stats)?;
        stats.upload_s = tu.elapsed().as_secs_f64();
        self.upload_tables(tf, tf_version, pi);

        let layout = LightLayout::of(plan);
        let frames: Vec<FrameGpu> = (0..plan.passes.len())
            .map(|p| frame_uniforms(plan, p, tf.entries.len() as u32))
            .collect();
        let passes = dispatches(plan);
        let pixels = u64::from(plan.view.width) * u64::from(plan.view.height);
        let total: usize = passes.iter().map(Vec::len).sum();
        self.ensure_buffers(
            layout.values,
            pixels * plan.passes.len() as u64,
            total.max(1) as u64,
        )?;
        let mut pipelines = Vec::with_capacity(plan.passes.len());
        for pass in &plan.passes {
            pipelines.push(self.pipeline(PipelineKey {
                raycast: !plan.method.is_slice_based(),
                n_sub: plan.n_sub,
                pi: pi.is_some(),
                paper: plan.fidelity == Fidelity::Paper,
                ftb: pass.front_to_back,
                // Phong ray casting is lit by the scene's lights too (without propagating them).
                lights: pass.lights.len() as u32,
                channels: plan.channels.max(1) as u32,
                own_extinction: plan.light_extinction,
                phong: plan.method == Method::RaycastPhong,
            })?);
        }
        self.upload_frame(&frames, &passes, pixels * plan.passes.len() as u64)?;
        let binds: Vec<wgpu::BindGroup> = (0..plan.passes.len())
            .map(|p| self.bind_group(p, pi.is_some()))
            .collect::<Result<_, _>>()?;
        // The last L_q of every light: (first value, values).
        let readback: Vec<(u64, u64)> = if light_readback {
            plan.passes
                .iter()
                .enumerate()
                .filter(|(_, pass)| pass.has_light())
                .flat_map(|(p, pass)| {
                    let last = pass.steps.len().checked_sub(1);
                    let layout = &layout;
                    (0..pass.lights.len()).filter_map(move |li| {
                        let last = last?;
                        let l = layout.light(p, li);
                        Some((l.slot(last), l.values))
                    })
                })
                .collect()
        } else {
            Vec::new()
        };
        let submitted = self.encode_and_submit(
            plan, &pipelines, &binds, &passes, pixels, &layout, &readback,
        )?;
        self.read_back(plan, pixels, submitted)
    }

    /// The TF table (two rows: colour and τ, the light's τ per channel), and the
    /// pre-integration table when the method uses it (with its light plane below it when the TF
    /// has one), each uploaded only when its key changed.
    fn upload_tables(&mut self, tf: &TfTable, tf_version: u64, pi: Option<&PreintegrationTable>) {
        let k = tf.entries.len() as u32;
        if self
            .tf_tex
            .as_ref()
            .is_none_or(|(v, _, _)| *v != tf_version)
        {
            let (t, v) = Self::make_tex2d(&self.device, k, 2, "tf");
            let mut rows = tf.to_f32();
            rows.extend(tf.light_to_f32());
            self.write_tex2d(&t, k, 2, &rows);
            self.tf_tex = Some((tf_version, t, v));
        }
        if let Some(p) = pi {
            let key = (p.tf_version, p.delta.to_bits());
            if self.pi_tex.as_ref().is_none_or(|(kk, _, _)| *kk != key) {
                let n = p.size as u32;
                let (t, v) = match &p.light {
                    None => {
                        let (t, v) = Self::make_tex2d(&self.device, n, n, "preintegration");
                        self.write_tex2d(&t, n, n, &p.data);
                        (t, v)
                    }
                    Some(light) => {
                        let (t, v) = Self::make_tex2d(&self.device, n, 2 * n, "preintegration");
                        let mut rows = p.data.clone();
                        rows.extend_from_slice(light);
                        self.write_tex2d(&t, n, 2 * n, &rows);
                        (t, v)
                    }
                };
                self.pi_tex = Some((key, t, v));
            }
        }
    }

    /// Every pass's frame uniforms, every dispatch's parameters at their dynamic offsets, and the
    /// initial accumulators `[C = 0, T = 1]` (`acc` entries: pixels × passes).
    fn upload_frame(
        &self,
        frames: &[FrameGpu],
        passes: &[Vec<StepGpu>],
        acc: u64,
    ) -> Result<(), RenderError> {
        let Some(bufs) = &self.buffers else {
            return Err(RenderError::Gpu("buffers missing".into()));
        };
        for (p, frame) in frames.iter().enumerate() {
            self.queue.write_buffer(
                &self.frame_buf,
                p as u64 * FRAME_STRIDE,
                bytemuck::bytes_of(frame),
            );
        }
        let total: usize = passes.iter().map(Vec::len).sum();
        let mut step_bytes = vec![0u8; total * STEP_STRIDE as usize];
        for (i, s) in passes.iter().flatten().enumerate() {
            let o = i * STEP_STRIDE as usize;
            step_bytes[o..o + std::mem::size_of::<StepGpu>()]
                .copy_from_slice(bytemuck::bytes_of(s));
        }
        if !step_bytes.is_empty() {
            self.queue.write_buffer(&bufs.step, 0, &step_bytes);
        }
        let init: Vec<[f32; 4]> = vec![[0.0, 0.0, 0.0, 1.0]; acc as usize];
        self.queue
            .write_buffer(&bufs.acc_buf, 0, bytemuck::cast_slice(&init));
        Ok(())
    }

    /// The bind group of pass `pass` (its frame uniforms).
    fn bind_group(&self, pass: usize, preintegrated: bool) -> Result<wgpu::BindGroup, RenderError> {
        let Some(bufs) = &self.buffers else {
            return Err(RenderError::Gpu("buffers missing".into()));
        };
        let (Some(vt), Some((_, _, tf_view))) = (&self.volume, &self.tf_tex) else {
            return Err(RenderError::Gpu("textures missing".into()));
        };
        let pi_view = match (&self.pi_tex, preintegrated) {
            (Some((_, _, v)), true) => v,
            _ => &self.dummy_pi.1,
        };
        fn texture(binding: u32, view: &wgpu::TextureView) -> wgpu::BindGroupEntry<'_> {
            wgpu::BindGroupEntry {
                binding,
                resource: wgpu::BindingResource::TextureView(view),
            }
        }
        Ok(self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("renderer"),
            layout: &self.layout,
            entries: &[
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &self.frame_buf,
                        offset: pass as u64 * FRAME_STRIDE,
                        size: std::num::NonZeroU64::new(std::mem::size_of::<FrameGpu>() as u64),
                    }),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &bufs.step,
                        offset: 0,
                        size: std::num::NonZeroU64::new(std::mem::size_of::<StepGpu>() as u64),
                    }),
                },
                texture(2, &vt.view),
                texture(3, tf_view),
                texture(4, pi_view),
                wgpu::BindGroupEntry {
                    binding: 5,
                    resource: bufs.light.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 6,
                    resource: bufs.acc_buf.as_entire_binding(),
                },
            ],
        }))
    }

    /// Records every dispatch of every pass in one compute pass, the copies to the read-back
    /// buffers, and submits.
    #[allow(clippy::too_many_arguments)]
    fn encode_and_submit(
        &self,
        plan: &FramePlan,
        pipelines: &[wgpu::ComputePipeline],
        binds: &[wgpu::BindGroup],
        passes: &[Vec<StepGpu>],
        pixels: u64,
        layout: &LightLayout,
        readback: &[(u64, u64)],
    ) -> Result<Submitted, RenderError> {
        let Some(bufs) = &self.buffers else {
            return Err(RenderError::Gpu("buffers missing".into()));
        };
        let t_enc = Instant::now();
        let mut enc = self
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("frame"),
            });
        let mut dispatched = 0usize;
        {
            let mut cp = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("slices"),
                timestamp_writes: None,
            });
            for (p, steps) in passes.iter().enumerate() {
                cp.set_pipeline(&pipelines[p]);
                let lit = plan.passes[p].has_light();
                for s in steps {
                    let o = (dispatched as u64 * STEP_STRIDE) as u32;
                    cp.set_bind_group(0, &binds[p], &[o]);
                    // Eye-only dispatches need the viewport only, light-only ones the grid.
                    let eye = s.off[3] & FLAG_EYE != 0 || !plan.method.is_slice_based();
                    let (mut x, mut y) = if eye {
                        (plan.view.width, plan.view.height)
                    } else {
                        (0, 0)
                    };
                    if lit && s.off[3] & FLAG_LIGHT != 0 {
                        let g = layout.light(p, s.buf[3] as usize).grid;
                        x = x.max(g.nx);
                        y = y.max(g.ny);
                    }
                    cp.dispatch_workgroups(x.div_ceil(8).max(1), y.div_ceil(8).max(1), 1);
                    dispatched += 1;
                }
            }
        }
        let acc_bytes = pixels * plan.passes.len() as u64 * 16;
        enc.copy_buffer_to_buffer(&bufs.acc_buf, 0, &bufs.staging, 0, acc_bytes);
        let light: Vec<wgpu::Buffer> = readback
            .iter()
            .map(|&(first, values)| {
                let bytes = values * 4;
                let b = self.device.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("light readback"),
                    size: bytes,
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                });
                enc.copy_buffer_to_buffer(&bufs.light, first * 4, &b, 0, bytes);
                b
            })
            .collect();
        let scope = self.device.push_error_scope(wgpu::ErrorFilter::Validation);
        self.queue.submit([enc.finish()]);
        if let Some(e) = pollster::block_on(scope.pop()) {
            return Err(RenderError::Gpu(format!("frame submission: {e}")));
        }
        tracing::debug!(
            dispatches = dispatched,
            encode_s = t_enc.elapsed().as_secs_f64(),
            "gpu frame submitted"
        );
        Ok(Submitted { light })
    }

    /// Waits for the frame and reads back the finalised image (the passes' colours added, the
    /// first pass's transmittance) and, if asked for, the lights.
    fn read_back(
        &self,
        plan: &FramePlan,
        pixels: u64,
        submitted: Submitted,
    ) -> Result<(Vec<f32>, Vec<Vec<f32>>), RenderError> {
        let Some(bufs) = &self.buffers else {
            return Err(RenderError::Gpu("buffers missing".into()));
        };
        let t_wait = Instant::now();
        let n = pixels as usize;
        let rgba: Vec<f32> = self.map_read(&bufs.staging, |bytes| {
            let data: &[[f32; 4]] = bytemuck::cast_slice(bytes);
            (0..n)
                .flat_map(|i| {
                    let mut c = [0.0f64; 3];
                    for p in 0..plan.passes.len() {
                        let a = data[p * n + i];
                        for k in 0..3 {
                            c[k] += f64::from(a[k]);
                        }
                    }
                    plan.finalize_pixel(c, f64::from(data[i][3]))
                })
                .collect()
        })?;
        tracing::debug!(execute_s = t_wait.elapsed().as_secs_f64(), "gpu frame done");
        let light = submitted
            .light
            .iter()
            .map(|b| self.map_read(b, |bytes| bytemuck::cast_slice::<u8, f32>(bytes).to_vec()))
            .collect::<Result<_, _>>()?;
        Ok((rgba, light))
    }

    /// Maps `buffer` (after the submission that fills it), hands its bytes to `read`, unmaps.
    fn map_read<R>(
        &self,
        buffer: &wgpu::Buffer,
        read: impl FnOnce(&[u8]) -> R,
    ) -> Result<R, RenderError> {
        let slice = buffer.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device
            .poll(wgpu::PollType::Wait {
                submission_index: None,
                timeout: Some(std::time::Duration::from_secs(FRAME_TIMEOUT_S)),
            })
            .map_err(gpu_err)?;
        rx.recv().map_err(gpu_err)?.map_err(gpu_err)?;
        let out = {
            let view = slice.get_mapped_range().map_err(gpu_err)?;
            read(&view)
        };
        buffer.unmap();
        Ok(out)
    }
}

/// The read-back buffers of a submitted frame beyond the accumulator.
struct Submitted {
    light: Vec<wgpu::Buffer>,
}

/// Slots of a light's buffer: `L_q` of step `s` lives in slot `s mod 3` (an eye job reads the
/// light of at most the two steps before the dispatch that runs it), the outgoing light `L'`
/// ping-pongs between slots 3 and 4.
const L_SLOTS: usize = 3;
/// Slots per light: the `L_q` ring and the `L'` ping-pong.
const SLOTS: u64 = L_SLOTS as u64 + 2;

/// Where one light's slots live in the light buffer (offsets in values).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LightSlots {
    /// First value of the light's slot 0.
    pub base: u64,
    /// Values per slot: cells × channels.
    pub values: u64,
    pub grid: crate::plan::Grid,
}

impl LightSlots {
    /// Offset of step `s`'s `L_q`.
    pub fn slot(&self, s: usize) -> u64 {
        self.base + (s % L_SLOTS) as u64 * self.values
    }
    /// Offset of `L'` ping-pong slot `i`.
    pub fn out(&self, i: u32) -> u64 {
        self.base + (L_SLOTS as u64 + u64::from(i)) * self.values
    }
}

/// Every light's slots, pass by pass, one after the other in one buffer.
#[derive(Debug, Clone, PartialEq)]
pub struct LightLayout {
    /// Per pass, per light.
    pub lights: Vec<Vec<LightSlots>>,
    /// Values of the whole buffer (at least 1).
    pub values: u64,
}

impl LightLayout {
    pub fn of(plan: &FramePlan) -> LightLayout {
        let ch = plan.channels.max(1) as u64;
        let mut base = 0u64;
        let lights = plan
            .passes
            .iter()
            .map(|pass| {
                if !pass.has_light() {
                    return Vec::new();
                }
                pass.lights
                    .iter()
                    .map(|l| {
                        let values = l.grid.cells() as u64 * ch;
                        let s = LightSlots {
                            base,
                            values,
                            grid: l.grid,
                        };
                        base += SLOTS * values;
                        s
                    })
                    .collect()
            })
            .collect();
        LightLayout {
            lights,
            values: base.max(1),
        }
    }

    pub fn light(&self, pass: usize, light: usize) -> LightSlots {
        self.lights[pass][light]
    }
}

/// The frame uniforms of pass `p` (keep in sync with `FrameU` in shaders/common.wgsl).
pub fn frame_uniforms(plan: &FramePlan, p: usize, tf_entries: u32) -> FrameGpu {
    let pass = &plan.passes[p];
    let f = |v: f64| v as f32;
    let v3 = |a: DVec3, w: f64| a.extend(w).as_vec4().to_array();
    let mut lights = [LightGpu::zeroed(); MAX_LIGHTS];
    for (o, l) in lights.iter_mut().zip(&pass.lights) {
        *o = LightGpu {
            dir: v3(l.dir, l.path_scale),
            radiance: v3(l.radiance.into(), 0.0),
            delta: [f(l.delta[0]), f(l.delta[1]), f(l.origin[0]), f(l.origin[1])],
            grid: [l.cell as i32, 0, l.grid.nx as i32, l.grid.ny as i32],
        };
    }
    let pixels = plan.view.width * plan.view.height;
    FrameGpu {
        idx_o: v3(plan.view.idx_o, 0.0),
        idx_ax: v3(plan.view.idx_ax, 0.0),
        idx_ay: v3(plan.view.idx_ay, 0.0),
        idx_az: v3(plan.view.idx_az, 0.0),
        box_lo: v3(plan.box_lo, 0.0),
        box_hi: v3(plan.box_hi, 0.0),
        idx_per_world: v3(plan.view.idx_per_world, 0.0),
        basis_u: v3(plan.view.basis[0], 0.0),
        basis_w: v3(plan.view.basis[1], 0.0),
        basis_v: v3(plan.view.basis[2], 0.0),
        shade: [
            if pass.ambient { f(plan.ambient) } else { 0.0 },
            f(1.0 - plan.ambient),
            f(plan.eps_t),
            f(pass.travel_sign()),
        ],
        lattice: [f(plan.d), f(plan.d / f64::from(plan.n_sub + 1)), 0.0, 0.0],
        cam: [
            f(plan.view.cam_dist),
            if plan.view.perspective { 1.0 } else { 0.0 },
            f(f64::from(plan.view.width) * 0.5),
            f(f64::from(plan.view.height) * 0.5),
        ],
        phong: v3(plan.phong.into(), 0.0),
        dims: [
            plan.view.dims[0],
            plan.view.dims[1],
            plan.view.dims[2],
            tf_entries,
        ],
        view: [
            plan.view.width,
            plan.view.height,
            pass.lights.len() as u32,
            p as u32 * pixels,
        ],
        lights,
    }
}

/// The dispatches of every pass, in order. Per step, each light of the pass has its own light
/// part: it gathers its `L_q` into its slot `s mod 3` (after extra blur-only dispatches where
/// it needs more than [`MAX_PASSES_PER_DISPATCH`] kernel passes) and attenuates it into its `L'`
/// ping-pong; each of the plan's eye jobs runs in the first dispatch after the one that
/// completes its light for every light (so no dispatch reads what it writes, and one dispatch
/// per slice and light needs no barrier); jobs still waiting at the end get eye-only
/// dispatches. Pure data: tested without a GPU.
pub fn dispatches(plan: &FramePlan) -> Vec<Vec<StepGpu>> {
    let layout = LightLayout::of(plan);
    plan.passes
        .iter()
        .enumerate()
        .map(|(p, pass)| pass_dispatches(plan, pass, &layout.lights[p]))
        .collect()
}

fn pass_dispatches(plan: &FramePlan, pass: &Pass, slots: &[LightSlots]) -> Vec<StepGpu> {
    let f = |v: f64| v as f32;
    let empty = StepGpu::zeroed();
    let mut out: Vec<StepGpu> = Vec::new();
    if !plan.method.is_slice_based() {
        if let (Some(a), Some(b)) = (pass.steps.first(), pass.steps.last()) {
            out.push(StepGpu {
                z: [f(plan.z_front), 0.0, 0.0, 0.0],
                range: [0, a.q, b.q, 0],
                ..empty
            });
        }
        return out;
    }
    if !pass.has_light() {
        for job in &pass.eye_jobs {
            out.push(StepGpu {
                z: [0.0, f(pass.plane_z(job.q)), 0.0, 0.0],
                off: [0, 0, 0, FLAG_EYE],
                ..empty
            });
        }
        return out;
    }
    let eye = |job: &EyeJob, st: &mut StepGpu| {
        st.z[1] = f(pass.plane_z(job.q));
        st.off[3] |= FLAG_EYE;
        for (li, l) in pass.lights.iter().enumerate() {
            let fq = l.frac(job.q);
            st.eye_frac[li][0] = f(fq[0]);
            st.eye_frac[li][1] = f(fq[1]);
            st.eye_buf[li][0] = slots[li].slot(job.light) as u32;
            if let Some(n) = job.next {
                let fnx = l.frac(pass.steps[n].q);
                st.eye_frac[li][2] = f(fnx[0]);
                st.eye_frac[li][3] = f(fnx[1]);
                st.eye_buf[li][1] = slots[li].slot(n) as u32;
            }
        }
        if job.next.is_some() {
            st.off[3] |= FLAG_EYE_NEXT;
        }
    };
    let mut jobs = pass.eye_jobs.iter().peekable();
    // Per light: the L' slot the next step reads.
    let mut pc = [0u32; MAX_LIGHTS];
    for (s, step) in pass.steps.iter().enumerate() {
        for (li, l) in pass.lights.iter().enumerate() {
            let sl = &slots[li];
            let gather = step.gather[li];
            let mut remaining = gather.passes;
            let mut src = pc[li];
            if !step.first {
                while remaining > MAX_PASSES_PER_DISPATCH {
                    out.push(StepGpu {
                        off: [
                            0,
                            0,
                            MAX_PASSES_PER_DISPATCH as i32,
                            FLAG_LIGHT | FLAG_PROPAGATE | FLAG_BLUR_ONLY,
                        ],
                        buf: [sl.out(src) as u32, 0, sl.out(1 - src) as u32, li as u32],
                        ..empty
                    });
                    src = 1 - src;
                    remaining -= MAX_PASSES_PER_DISPATCH;
                }
            }
            let fq = l.frac(step.q);
            let mut flags = FLAG_LIGHT;
            if !step.first {
                flags |= FLAG_PROPAGATE;
            }
            if step.occupied {
                flags |= FLAG_ATTENUATE;
            }
            let mut st = StepGpu {
                z: [f(pass.plane_z(step.q)), 0.0, 0.0, 0.0],
                frac: [f(fq[0]), f(fq[1]), 0.0, 0.0],
                off: [gather.offset[0], gather.offset[1], remaining as i32, flags],
                buf: [
                    sl.out(src) as u32,
                    sl.slot(s) as u32,
                    sl.out(1 - src) as u32,
                    li as u32,
                ],
                ..empty
            };
            if li == 0
                && let Some(job) = jobs.next_if(|j| j.ready + 1 == s)
            {
                eye(job, &mut st);
            }
            out.push(st);
            pc[li] = 1 - src;
        }
    }
    for job in jobs {
        let mut st = empty;
        eye(job, &mut st);
        out.push(st);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Fidelity, Light, Method, Scene};
    use protocol::{Volume, Voxels};

    /// Replays the dispatch list on every light's slot ring: every eye job runs exactly once,
    /// after the dispatches that wrote its light for every light of the pass and before those
    /// slots are written again, and never in a dispatch that writes a slot it reads.
    #[test]
    fn eye_jobs_read_complete_light_that_is_still_there() {
        let n = 24u32;
        let mut data = vec![0u8; (n * n * n) as usize];
        // Two slabs of tissue with empty space between: skipped runs with many passes.
        for (i, v) in data.iter_mut().enumerate() {
            let z = i as u32 / (n * n);
            if (3..6).contains(&z) || (17..19).contains(&z) {
                *v = 200;
            }
        }
        let vol = Volume::new([n; 3], Voxels::U8(data)).unwrap();
        let mut blur_only = false;
        for method in [Method::Ics, Method::Scs, Method::PiScs] {
            for fidelity in [Fidelity::Default, Fidelity::Paper] {
                for lights in [0usize, 1, 3] {
                    let mut s = Scene::builtin("sphere-plane").unwrap();
                    s.method = method;
                    s.fidelity = fidelity;
                    s.slice_distance = 0.5;
                    s.camera.azimuth_deg = 0.0;
                    s.camera.elevation_deg = 0.0;
                    let base = s.lights[0];
                    // One soft light from the front, a second from the front, one from behind.
                    s.lights = [
                        Light {
                            softness_deg: 60.0,
                            ..base
                        },
                        Light {
                            direction: [0.5, -0.2, 0.8],
                            softness_deg: 10.0,
                            ..base
                        },
                        Light {
                            direction: [0.2, 0.3, -0.9],
                            ..base
                        },
                    ][..lights]
                        .to_vec();
                    let tf = TfTable::new(&s.transfer_function);
                    let plan = FramePlan::new(&vol, &s, &tf).unwrap();
                    let layout = LightLayout::of(&plan);
                    let list = dispatches(&plan);
                    assert_eq!(list.len(), plan.passes.len());
                    for (p, (pass, list)) in plan.passes.iter().zip(&list).enumerate() {
                        let what = format!("{method} {fidelity:?} lights={lights} pass {p}");
                        // Which step's light each slot holds, as the dispatches run.
                        let mut holds: HashMap<u32, usize> = HashMap::new();
                        let mut step = vec![0usize; pass.lights.len()];
                        let mut seen = Vec::new();
                        for d in list {
                            if d.off[3] & FLAG_EYE != 0 {
                                let z = d.z[1];
                                let job = pass
                                    .eye_jobs
                                    .iter()
                                    .find(|j| (pass.plane_z(j.q) as f32 - z).abs() < 1e-4)
                                    .expect("an eye dispatch of a job");
                                seen.push(job.q);
                                if pass.has_light() {
                                    for li in 0..pass.lights.len() {
                                        assert_eq!(
                                            holds.get(&d.eye_buf[li][0]),
                                            Some(&job.light),
                                            "{what} light {li}"
                                        );
                                        if let Some(nx) = job.next {
                                            assert_ne!(d.off[3] & FLAG_EYE_NEXT, 0);
                                            assert_eq!(holds.get(&d.eye_buf[li][1]), Some(&nx));
                                        }
                                    }
                                }
                            }
                            let main_light =
                                d.off[3] & FLAG_LIGHT != 0 && d.off[3] & FLAG_BLUR_ONLY == 0;
                            if main_light {
                                // Written after this dispatch's eye reads (which use older slots).
                                if d.off[3] & FLAG_EYE != 0 {
                                    for li in 0..pass.lights.len() {
                                        assert_ne!(
                                            d.buf[1], d.eye_buf[li][0],
                                            "{what}: an eye reads the slot its dispatch writes"
                                        );
                                    }
                                }
                                let li = d.buf[3] as usize;
                                // Slots of different lights never overlap.
                                let sl = layout.light(p, li);
                                assert!(d.buf[1] as u64 >= sl.base);
                                assert!((d.buf[1] as u64) < sl.base + SLOTS * sl.values);
                                holds.insert(d.buf[1], step[li]);
                                step[li] += 1;
                            }
                        }
                        let want: Vec<u32> = pass.eye_jobs.iter().map(|j| j.q).collect();
                        assert_eq!(seen, want, "{what}");
                        assert!(!want.is_empty());
                        blur_only |= list.iter().any(|d| d.off[3] & FLAG_BLUR_ONLY != 0);
                    }
                }
            }
        }
        assert!(
            blur_only,
            "no step needed more passes than one dispatch applies"
        );
    }
}
