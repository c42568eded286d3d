//! Building the configured renderer on the render thread.

use protocol::Volume;
use renderer::{Frame, Renderer, Scene};

use crate::config::BackendChoice;
use crate::render::{FrameRenderer, RenderFailure, StepJob, Stepped, SyntheticRenderer};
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

    fn begin_steps(&mut self, volume: &Volume, scene: &Scene) -> Result<StepJob, RenderFailure> {
        Renderer::begin_steps(self, volume, scene)
            .map(|f| StepJob::stepped(scene, f))
            .map_err(|e| RenderFailure::Render(e.to_string()))
    }

    fn steps(&mut self, job: &mut StepJob, volume: &Volume, max_steps: u32) -> Stepped {
        let Some(frame) = job.frame_mut() else {
            return Err(RenderFailure::Render(
                "a stepped frame begun by another renderer".into(),
            ));
        };
        let out = Renderer::render_steps(self, frame, volume, max_steps)
            .map_err(|e| RenderFailure::Render(e.to_string()));
        job.sync();
        out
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
