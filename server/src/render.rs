//! The render step as the render loop sees it: a [`FrameRenderer`] turns a volume and the
//! frame's parameters into a linear RGBA image.
//!
//! The server holds no rendering math: [`RendererBackend`] adapts the `renderer` crate, and
//! [`SyntheticRenderer`] is a cost-model stand-in (a maximum-intensity projection that takes
//! as long as a configured cost model says) for tests of the server's own logic and for
//! machines where the renderer cannot start.

use std::time::{Duration, Instant};

use protocol::Volume;
use thiserror::Error;

use crate::controller::{WorkloadShape, cost_features};
use crate::params::{Presets, Settings, StreamScene};

/// Everything a frame is rendered with: the controller's settings and the stream's scene.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderParams {
    pub settings: Settings,
    pub scene: StreamScene,
}

/// One rendered image, linear RGBA f32 (row-major, top row first), with its timings.
#[derive(Debug, Clone, PartialEq)]
pub struct RenderedFrame {
    pub width: u32,
    pub height: u32,
    pub rgba: Vec<f32>,
    /// Volume upload time (seconds), as the renderer measured it.
    pub upload_s: f64,
    /// Render time without the upload (seconds).
    pub render_s: f64,
}

/// Why a frame could not be rendered.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum RenderFailure {
    #[error("renderer could not start: {0}")]
    Init(String),
    #[error("scene is invalid for the renderer: {0}")]
    Scene(String),
    #[error("render failed: {0}")]
    Render(String),
}

/// What the render thread owns. Created on the render thread (a GPU device belongs to it).
pub trait FrameRenderer {
    /// Backend in words, for the status page ("wgpu Vulkan llvmpipe", "CPU", "synthetic").
    fn describe(&self) -> String;
    /// The scene and transfer-function presets this renderer knows.
    fn presets(&self) -> Presets;
    fn render(
        &mut self,
        volume: &Volume,
        params: &RenderParams,
    ) -> Result<RenderedFrame, RenderFailure>;
}

/// Maximum-intensity projection along z with the frame's slice distance, taking as long as the
/// cost model `time = a + b·S·P + c·S·P·k` (the controller's own structure) says.
#[derive(Debug, Clone)]
pub struct SyntheticRenderer {
    /// `[a, b, c]` in the units of [`cost_features`]; `[0; 3]` renders as fast as it can.
    pub cost: [f64; 3],
}

impl SyntheticRenderer {
    pub fn new(cost: [f64; 3]) -> Self {
        SyntheticRenderer { cost }
    }

    /// The time a frame should take under the cost model.
    pub fn modelled_time(&self, volume: &Volume, params: &RenderParams) -> f64 {
        let [w, h] = params.scene.viewport;
        let phi = cost_features(
            &params.settings,
            &WorkloadShape {
                dims: volume.dims,
                pixels: u64::from(w) * u64::from(h),
            },
        );
        (0..3).map(|i| self.cost[i] * phi[i]).sum::<f64>().max(0.0)
    }

    /// The image alone (deterministic in the volume and parameters).
    pub fn project(volume: &Volume, params: &RenderParams) -> Vec<f32> {
        let [w, h] = params.scene.viewport;
        let [nx, ny, nz] = volume.dims;
        let step = params.settings.slice_distance.max(0.05);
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

    fn presets(&self) -> Presets {
        Presets::default()
    }

    fn render(
        &mut self,
        volume: &Volume,
        params: &RenderParams,
    ) -> Result<RenderedFrame, RenderFailure> {
        let t0 = Instant::now();
        let rgba = SyntheticRenderer::project(volume, params);
        let target = self.modelled_time(volume, params);
        let spent = t0.elapsed().as_secs_f64();
        if target > spent {
            std::thread::sleep(Duration::from_secs_f64(target - spent));
        }
        Ok(RenderedFrame {
            width: params.scene.viewport[0],
            height: params.scene.viewport[1],
            rgba,
            upload_s: 0.0,
            render_s: t0.elapsed().as_secs_f64(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::params::Method;
    use protocol::Voxels;

    #[test]
    fn synthetic_projects_and_takes_its_modelled_time() {
        let mut v = vec![0u8; 8 * 8 * 8];
        v[3 + 8 * (4 + 8 * 5)] = 255;
        let vol = Volume::new([8, 8, 8], Voxels::U8(v)).unwrap();
        let params = RenderParams {
            settings: Settings {
                method: Method::Ics,
                slice_distance: 1.0,
                subsamples: 1,
            },
            scene: StreamScene {
                viewport: [8, 8],
                ..Default::default()
            },
        };
        let mut r = SyntheticRenderer::new([0.02, 0.0, 0.0]);
        let f = r.render(&vol, &params).unwrap();
        assert_eq!((f.width, f.height, f.rgba.len()), (8, 8, 256));
        assert_eq!(f.rgba[(4 * 8 + 3) * 4], 1.0);
        assert_eq!(f.rgba.iter().step_by(4).filter(|&&x| x > 0.0).count(), 1);
        assert!(f.render_s >= 0.02, "{}", f.render_s);
    }
}
