//! Choosing and building the renderer for the render thread.

use crate::config::BackendChoice;
use crate::render::{FrameRenderer, SyntheticRenderer};
use crate::render_loop::RendererFactory;

/// Cost model of the synthetic renderer when chosen from the command line: about 20 ms for a
/// 128³ volume at 256² with ICS at d = 1.
pub const SYNTHETIC_COST: [f64; 3] = [0.002, 0.0006, 0.0004];

/// A factory for the configured backend, run on the render thread.
pub fn factory(choice: BackendChoice) -> RendererFactory {
    Box::new(move || {
        let r: Box<dyn FrameRenderer> = match choice {
            BackendChoice::Synthetic
            | BackendChoice::Auto
            | BackendChoice::Gpu
            | BackendChoice::Cpu => Box::new(SyntheticRenderer::new(SYNTHETIC_COST)),
        };
        Ok(r)
    })
}
