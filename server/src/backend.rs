//! Building the configured renderer on the render thread.

use protocol::Volume;
use renderer::{Frame, Region, Renderer, Scene};

use crate::config::BackendChoice;
use crate::render::{FrameRenderer, RenderFailure, SyntheticRenderer};
use crate::render_loop::RendererFactory;

/// Cost model of the synthetic renderer when chosen from the command line.
pub const SYNTHETIC_COST: [f64; 3] = [0.002, 0.0006, 0.0004];

impl FrameRenderer for Renderer {
    fn describe(&self) -> String {
        self.backend_description()
    }

    fn render(&mut self, volume: &Volume, scene: &Scene) -> Result<Frame, RenderFailure> {
        Renderer::render(self, volume, scene).map_err(|e| RenderFailure::Render(e.to_string()))
    }

    fn render_region(
        &mut self,
        volume: &Volume,
        scene: &Scene,
        region: Region,
    ) -> Result<Frame, RenderFailure> {
        Renderer::render_region(self, volume, scene, Some(region))
            .map_err(|e| RenderFailure::Render(e.to_string()))
    }
}

/// A factory for the configured backend, run on the render thread.
pub fn factory(choice: BackendChoice) -> RendererFactory {
    Box::new(move || {
        let renderer = match choice {
            BackendChoice::Synthetic => {
                return Ok(Box::new(SyntheticRenderer::new(SYNTHETIC_COST)) as _);
            }
            BackendChoice::Auto => Renderer::new_auto(),
            BackendChoice::Renderer(kind) => Renderer::new(kind),
        };
        renderer
            .map(|r| Box::new(r) as Box<dyn FrameRenderer>)
            .map_err(|e| RenderFailure::Init(e.to_string()))
    })
}
