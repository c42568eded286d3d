//! The render step as the render thread sees it: a [`FrameRenderer`] turns a volume and the
//! renderer's [`Scene`] into a [`Frame`].
//!
//! The server holds no rendering math: the `renderer` crate's [`renderer::Renderer`] is one
//! (`backend.rs`), and [`SyntheticRenderer`] is a cost-model stand-in (a maximum-intensity
//! projection that takes as long as a configured cost model says) for tests of the server's own
//! logic and for machines where the renderer cannot start.

use std::time::{Duration, Instant};

use protocol::Volume;
use renderer::{Frame, FrameStats, Region, Scene};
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
    /// `region` of the frame (`renderer::Renderer::render_region`): the audit renders its
    /// references in bands between live frames. This default renders the whole frame and
    /// crops it (right, but each band costs a whole frame); the real renderer renders the
    /// region alone.
    fn render_region(
        &mut self,
        volume: &Volume,
        scene: &Scene,
        region: Region,
    ) -> Result<Frame, RenderFailure> {
        let whole = self.render(volume, scene)?;
        crop(&whole, region)
    }
}

/// `region` of `frame`, as a frame of its own.
pub fn crop(frame: &Frame, region: Region) -> Result<Frame, RenderFailure> {
    let (w, h) = (frame.width, frame.height);
    if region.width == 0
        || region.height == 0
        || region.x.saturating_add(region.width) > w
        || region.y.saturating_add(region.height) > h
        || frame.rgba.len() != w as usize * h as usize * 4
    {
        return Err(RenderFailure::Render(format!(
            "region {region:?} leaves the {w}x{h} frame"
        )));
    }
    let mut rgba = Vec::with_capacity(region.pixels() as usize * 4);
    for y in region.y..region.y + region.height {
        let row = (y as usize * w as usize + region.x as usize) * 4;
        rgba.extend_from_slice(&frame.rgba[row..row + region.width as usize * 4]);
    }
    Ok(Frame {
        width: region.width,
        height: region.height,
        rgba,
        stats: frame.stats.clone(),
    })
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
        self.modelled_pixels_time(volume, scene, pixels)
    }

    fn modelled_pixels_time(&self, volume: &Volume, scene: &Scene, pixels: u64) -> f64 {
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
        let whole = Region::whole(scene.viewport.width, scene.viewport.height);
        self.render_region(volume, scene, whole)
    }

    /// The rows and columns of `region` of the projection, in the modelled time of its pixels.
    fn render_region(
        &mut self,
        volume: &Volume,
        scene: &Scene,
        region: Region,
    ) -> Result<Frame, RenderFailure> {
        let t0 = Instant::now();
        let whole = Frame {
            width: scene.viewport.width,
            height: scene.viewport.height,
            rgba: SyntheticRenderer::project(volume, scene),
            stats: FrameStats {
                slices: Self::slices(volume, scene) as u32,
                ..FrameStats::default()
            },
        };
        let mut part = crop(&whole, region)?;
        let target = self.modelled_pixels_time(volume, scene, region.pixels());
        let spent = t0.elapsed().as_secs_f64();
        if target > spent {
            std::thread::sleep(Duration::from_secs_f64(target - spent));
        }
        part.stats.render_s = t0.elapsed().as_secs_f64();
        Ok(part)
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
        // A region is the frame's pixels there, in the time of its pixels.
        let band = r
            .render_region(&vol, &scene, Region::rows(8, 3, 2))
            .unwrap();
        assert_eq!((band.width, band.height), (8, 2));
        assert_eq!(band.rgba[..], f.rgba[3 * 8 * 4..5 * 8 * 4]);
        assert!(
            r.render_region(&vol, &scene, Region::rows(8, 7, 2))
                .is_err()
        );
        let c = crop(
            &f,
            Region {
                x: 3,
                y: 4,
                width: 1,
                height: 1,
            },
        )
        .unwrap();
        assert_eq!(c.rgba, vec![1.0, 1.0, 1.0, 1.0]);
    }
}
