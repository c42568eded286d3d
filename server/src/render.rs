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
    /// Backend in words, for the status page ("gpu: NVIDIA …", "cpu: 2 threads", "synthetic …").
    fn describe(&self) -> String;
    fn render(&mut self, volume: &Volume, scene: &Scene) -> Result<Frame, RenderFailure>;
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

    fn render(&mut self, volume: &Volume, scene: &Scene) -> Result<Frame, RenderFailure> {
        let t0 = Instant::now();
        let rgba = SyntheticRenderer::project(volume, scene);
        let target = self.modelled_time(volume, scene);
        let spent = t0.elapsed().as_secs_f64();
        if target > spent {
            std::thread::sleep(Duration::from_secs_f64(target - spent));
        }
        Ok(Frame {
            width: scene.viewport.width,
            height: scene.viewport.height,
            rgba,
            stats: FrameStats {
                slices: Self::slices(volume, scene) as u32,
                render_s: t0.elapsed().as_secs_f64(),
                ..FrameStats::default()
            },
        })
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
    }
}
