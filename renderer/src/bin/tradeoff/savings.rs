//! What each "model only what a scene requires" choice saves (ILLUMINATION.md), measured as the
//! median frame time over the viewpoints with the choice and without it, same scene and views.
//!
//! The renderer's scene exposes: `rgb_light_buffer` (RGB light buffers where the scalar one is
//! exact: the same image), no lights, and the TF (occupancy skipping is driven by τ > 0 per
//! brick, so a TF whose opacity floor is a tiny positive value marks every brick occupied: that
//! is how skipping is switched off here, at an image change we measure).
//! The pre-integration table cache is measured through the frame statistics (build time of a
//! new table vs a cached one).

use crate::grid::Setting;
use crate::run::{Views, frame_error, frame_scene, mean_diff, render_timed};
use anyhow::Result;
use renderer::{Method, Renderer, Scene};

/// Opacity floor (α_ref per voxel at every scalar) that defeats occupancy skipping.
pub const OCCUPANCY_DEFEAT_ALPHA: f32 = 1e-5;

/// One comparison.
#[derive(Debug, Clone, PartialEq)]
pub struct SavingRow {
    pub scene: String,
    pub choice: String,
    /// Median frame time with the cheaper model (s).
    pub with_s: f64,
    /// Median frame time with the general model (s).
    pub without_s: f64,
    /// Mean absolute difference between the two images (view-averaged, all pixels).
    pub image_diff: f64,
    pub note: String,
}

impl SavingRow {
    /// Fraction of the general model's time saved.
    pub fn saved(&self) -> f64 {
        if self.without_s > 0.0 {
            1.0 - self.with_s / self.without_s
        } else {
            0.0
        }
    }
}

/// Measures every choice on `views` (ICS family).
pub fn run(r: &mut Renderer, views: &Views<'_>) -> Result<Vec<SavingRow>> {
    let Views {
        scene,
        vol,
        viewport,
        ..
    } = *views;
    let base = &scene.scene;
    let mut rows = Vec::new();
    let white = |s: &mut Scene| {
        if let Some(l) = s.lights.first_mut() {
            l.color = [1.0; 3];
        }
        for p in &mut s.transfer_function.points {
            p.extinction = None;
        }
    };
    let (t_white, f_white) = views.median_frames(r, base, &white)?;
    let (t_rgb, f_rgb) = views.median_frames(r, base, &|s: &mut Scene| {
        white(s);
        s.rgb_light_buffer = true;
    })?;
    rows.push(SavingRow {
        scene: scene.name.clone(),
        choice: "scalar light buffer (achromatic absorption) vs RGB light buffer".into(),
        with_s: t_white,
        without_s: t_rgb,
        image_diff: mean_diff(&f_white, &f_rgb)?,
        note: "the same image: with achromatic extinction the RGB buffer is colour × the scalar \
               one, so the renderer keeps the scalar buffer unless the TF is chromatic"
            .into(),
    });
    let (t_none, f_none) = views.median_frames(r, base, &|s: &mut Scene| {
        s.lights.clear();
    })?;
    rows.push(SavingRow {
        scene: scene.name.clone(),
        choice: "no light (ambient only) vs one white light".into(),
        with_s: t_none,
        without_s: t_white,
        image_diff: mean_diff(&f_none, &f_white)?,
        note: "no light buffer, no propagation or attenuation passes".into(),
    });
    let floor = |s: &mut Scene| {
        white(s);
        for p in &mut s.transfer_function.points {
            p.alpha = p.alpha.max(OCCUPANCY_DEFEAT_ALPHA);
        }
    };
    let (t_all, f_all) = views.median_frames(r, base, &floor)?;
    rows.push(SavingRow {
        scene: scene.name.clone(),
        choice: "occupancy-based slice skipping vs every slab occupied".into(),
        with_s: t_white,
        without_s: t_all,
        image_diff: mean_diff(&f_white, &f_all)?,
        note: format!(
            "skipping switched off by an opacity floor α_ref ≥ {OCCUPANCY_DEFEAT_ALPHA}; \
             slabs skipped with it: {} of {}",
            f_white.first().map_or(0, |f| f.stats.slices_skipped),
            f_white
                .first()
                .map_or(0, |f| f.stats.slices + f.stats.slices_skipped)
        ),
    });
    // Pre-integration table: a new Δ forces a rebuild; the same Δ is cached.
    let s = views.setting;
    let pi = Setting::new(Method::PiIcs, s.d * 1.01, 0, s.fidelity);
    let cam = views.cams.first().copied().unwrap_or_default();
    let (f_new, t_new) = render_timed(r, vol, &frame_scene(base, &pi, &cam, viewport))?;
    let (f_cached, t_cached) = render_timed(r, vol, &frame_scene(base, &pi, &cam, viewport))?;
    rows.push(SavingRow {
        scene: scene.name.clone(),
        choice: "pre-integration table cached vs rebuilt every frame".into(),
        with_s: t_cached,
        without_s: t_new,
        image_diff: frame_error(&f_new, &f_cached)?.mean_abs,
        note: format!(
            "build {:.1} ms (rebuilt: {}), cached frame rebuilt: {}; one view",
            f_new.stats.preintegration_build_s * 1e3,
            f_new.stats.preintegration_rebuilt,
            f_cached.stats.preintegration_rebuilt
        ),
    });
    Ok(rows)
}
