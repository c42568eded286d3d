//! Choosing and building the renderer for the render thread, and the adapter from the server's
//! [`RenderParams`] to the `renderer` crate's `Scene`.

use protocol::Volume;
use renderer::{BackendKind, Renderer, Scene, TransferFunction};

use crate::config::BackendChoice;
use crate::params::{Method, Presets};
use crate::render::{FrameRenderer, RenderFailure, RenderParams, RenderedFrame, SyntheticRenderer};
use crate::render_loop::RendererFactory;

/// Cost model of the synthetic renderer when chosen from the command line.
pub const SYNTHETIC_COST: [f64; 3] = [0.002, 0.0006, 0.0004];

/// The renderer crate's method for ours.
pub fn renderer_method(m: Method) -> renderer::Method {
    match m {
        Method::Raycast => renderer::Method::Raycast,
        Method::RaycastPhong => renderer::Method::RaycastPhong,
        Method::Ics => renderer::Method::Ics,
        Method::Scs => renderer::Method::Scs,
        Method::PiIcs => renderer::Method::PiIcs,
        Method::PiScs => renderer::Method::PiScs,
    }
}

/// The renderer `Scene` a frame is rendered with: the stream's preset, overridden by the
/// stream's scene and the controller's settings. Public so tests can render "the same volume
/// with the same settings" directly.
pub fn renderer_scene(p: &RenderParams) -> Result<Scene, RenderFailure> {
    let mut scene = Scene::builtin(&p.scene.preset)
        .ok_or_else(|| RenderFailure::Scene(format!("unknown preset {:?}", p.scene.preset)))?;
    if let Some(tf) = &p.scene.transfer_function {
        scene.transfer_function = TransferFunction::preset(tf)
            .ok_or_else(|| RenderFailure::Scene(format!("unknown transfer function {tf:?}")))?;
    }
    scene.method = renderer_method(p.settings.method);
    scene.slice_distance = p.settings.slice_distance.clamp(
        renderer::scene::MIN_SLICE_DISTANCE,
        renderer::scene::MAX_SLICE_DISTANCE,
    );
    // Ours counts tissue samples per slab (n + 1); the renderer counts the extra ones (n).
    scene.subsamples = if p.settings.method.uses_subsamples() {
        p.settings
            .subsamples
            .saturating_sub(1)
            .min(renderer::scene::MAX_SUBSAMPLES)
    } else {
        0
    };
    scene.viewport = renderer::Viewport {
        width: p.scene.viewport[0],
        height: p.scene.viewport[1],
    };
    if let Some(a) = p.scene.camera_azimuth_deg {
        scene.camera.azimuth_deg = a;
    }
    if let Some(e) = p.scene.camera_elevation_deg {
        scene.camera.elevation_deg = e;
    }
    if let (Some(d), Some(light)) = (p.scene.light_dir, scene.light.as_mut()) {
        light.direction = d;
    }
    scene
        .validate()
        .map_err(|e| RenderFailure::Scene(e.to_string()))?;
    Ok(scene)
}

/// The `renderer` crate behind the [`FrameRenderer`] trait.
#[derive(Debug)]
pub struct RendererBackend {
    pub renderer: Renderer,
}

impl FrameRenderer for RendererBackend {
    fn describe(&self) -> String {
        self.renderer.backend_description()
    }

    fn presets(&self) -> Presets {
        Presets {
            scenes: Some(Scene::BUILTINS.iter().map(|s| s.to_string()).collect()),
            transfer_functions: Some(
                TransferFunction::PRESETS
                    .iter()
                    .map(|s| s.to_string())
                    .collect(),
            ),
        }
    }

    fn render(
        &mut self,
        volume: &Volume,
        params: &RenderParams,
    ) -> Result<RenderedFrame, RenderFailure> {
        let scene = renderer_scene(params)?;
        let f = self
            .renderer
            .render(volume, &scene)
            .map_err(|e| RenderFailure::Render(e.to_string()))?;
        Ok(RenderedFrame {
            width: f.width,
            height: f.height,
            rgba: f.rgba,
            upload_s: f.stats.upload_s,
            render_s: f.stats.render_s,
        })
    }
}

/// Whether a wgpu adapter description names a software rasteriser (lavapipe / llvmpipe report
/// wgpu's `DeviceType::Cpu`, which the renderer's description prints as `(Cpu, …)`).
pub fn is_software_adapter(description: &str) -> bool {
    description.contains("(Cpu,") || description.contains("llvmpipe")
}

/// `auto`: a hardware GPU when there is one; otherwise the renderer's CPU path, which measured
/// about 4× faster than lavapipe on the 2-core CI VM (server/README.md, "Backends"), and
/// lavapipe only if the CPU path cannot start.
pub fn auto_renderer() -> Result<Renderer, renderer::RenderError> {
    match Renderer::new(BackendKind::Gpu) {
        Ok(r) if !is_software_adapter(&r.backend_description()) => Ok(r),
        Ok(soft) => {
            tracing::info!(
                adapter = %soft.backend_description(),
                "software GPU adapter: using the renderer's CPU path instead (faster here)"
            );
            drop(soft);
            Renderer::new(BackendKind::Cpu)
        }
        Err(e) => {
            tracing::info!(error = %e, "no GPU adapter: using the renderer's CPU path");
            Renderer::new(BackendKind::Cpu)
        }
    }
}

/// A factory for the configured backend, run on the render thread.
pub fn factory(choice: BackendChoice) -> RendererFactory {
    Box::new(move || {
        let init = |r: Result<Renderer, renderer::RenderError>| {
            r.map(|renderer| Box::new(RendererBackend { renderer }) as Box<dyn FrameRenderer>)
                .map_err(|e| RenderFailure::Init(e.to_string()))
        };
        match choice {
            BackendChoice::Synthetic => Ok(Box::new(SyntheticRenderer::new(SYNTHETIC_COST)) as _),
            BackendChoice::Auto => init(auto_renderer()),
            BackendChoice::Gpu => init(Renderer::new(BackendKind::Gpu)),
            BackendChoice::Cpu => init(Renderer::new(BackendKind::Cpu)),
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn software_adapters_are_recognised() {
        assert!(is_software_adapter(
            "gpu: llvmpipe (LLVM 15.0.6, 256 bits) (Cpu, Vulkan)"
        ));
        assert!(!is_software_adapter(
            "gpu: NVIDIA H100 80GB HBM3 (DiscreteGpu, Vulkan)"
        ));
    }
}
