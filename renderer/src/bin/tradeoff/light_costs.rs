//! What lights and light buffers cost: a scene's base setting (ICS family) with one white light
//! and a scalar light buffer, against the same frames with RGB buffers (asked for with
//! `rgb_light_buffer`, so the image is the same; and with the TF's extinction made chromatic),
//! with 2, 3 and 4 lights on the viewer's side, and with a second light from behind (two
//! slicing passes). Median frame time over the viewpoints, same views for every variant.

use crate::analysis::slope;
use crate::run::{Views, mean_diff};
use anyhow::Result;
use renderer::{Frame, Light, LightBuffer, Renderer, Scene};

/// The extra lights' directions (view space): on the viewer's side, spread around the view axis.
const EXTRA_FRONT: [[f32; 3]; 3] = [[0.6, -0.2, 0.77], [-0.1, -0.7, 0.7], [0.5, 0.6, 0.6]];
/// A light from behind the volume.
const BACK: [f32; 3] = [0.3, 0.4, -0.85];
/// The chromatic variant's extinction per channel (red goes about three times as far as blue).
pub const CHROMATIC_EXTINCTION: [f32; 3] = [0.35, 0.7, 1.0];

/// One variant of the base frame.
#[derive(Debug, Clone, PartialEq)]
pub struct LightCostRow {
    pub scene: String,
    pub variant: String,
    /// What the renderer modelled (from the frame statistics).
    pub lights: u32,
    pub buffer: LightBuffer,
    pub passes: u32,
    /// Median frame time (s).
    pub time_s: f64,
    /// Median frame time of the base (one white light, scalar buffer).
    pub base_s: f64,
    /// Mean absolute difference to the base image, where the variant should not change it.
    pub image_diff: Option<f64>,
}

impl LightCostRow {
    /// Time relative to the base frame.
    pub fn relative(&self) -> f64 {
        self.time_s / self.base_s
    }
}

/// Measures every variant on `views`.
pub fn run(r: &mut Renderer, views: &Views<'_>) -> Result<Vec<LightCostRow>> {
    let scene = views.scene;
    let key = Light {
        color: [1.0; 3],
        ..scene.scene.lights.first().copied().unwrap_or_default()
    };
    let achromatic = |s: &mut Scene| {
        for p in &mut s.transfer_function.points {
            p.extinction = None;
        }
    };
    let base_scene = {
        let mut s = scene.scene.clone();
        achromatic(&mut s);
        s.lights = vec![key];
        s
    };
    let with_lights = move |n: usize| {
        let mut v = vec![key];
        v.extend(EXTRA_FRONT.iter().take(n - 1).map(|&d| Light {
            direction: d,
            ..key
        }));
        v
    };
    type Edit = Box<dyn Fn(&mut Scene)>;
    let variants: Vec<(String, Edit, bool)> = vec![
        (
            "one white light, scalar buffer".into(),
            Box::new(|_| {}),
            false,
        ),
        (
            "one light, RGB buffer (asked for: the same image)".into(),
            Box::new(|s| s.rgb_light_buffer = true),
            true,
        ),
        (
            format!("one light, chromatic extinction {CHROMATIC_EXTINCTION:?} (RGB buffer)"),
            Box::new(|s| {
                for p in &mut s.transfer_function.points {
                    p.extinction = Some(CHROMATIC_EXTINCTION);
                }
            }),
            false,
        ),
        (
            "two lights, viewer's side".into(),
            Box::new(move |s| s.lights = with_lights(2)),
            false,
        ),
        (
            "three lights, viewer's side".into(),
            Box::new(move |s| s.lights = with_lights(3)),
            false,
        ),
        (
            "four lights, viewer's side".into(),
            Box::new(move |s| s.lights = with_lights(4)),
            false,
        ),
        (
            "two lights, one from behind (two passes)".into(),
            Box::new(move |s| {
                s.lights = vec![
                    key,
                    Light {
                        direction: BACK,
                        ..key
                    },
                ]
            }),
            false,
        ),
    ];
    let mut rows = Vec::new();
    let mut base: Option<(f64, Vec<Frame>)> = None;
    for (variant, edit, same_image) in variants {
        let (t, frames) = views.median_frames(r, &base_scene, &*edit)?;
        let (base_s, image_diff) = match &base {
            None => (t, None),
            Some((bt, bf)) => {
                let diff = if same_image {
                    Some(mean_diff(&frames, bf)?)
                } else {
                    None
                };
                (*bt, diff)
            }
        };
        let st = frames.first().map(|f| f.stats.pipeline).unwrap_or_default();
        rows.push(LightCostRow {
            scene: scene.name.clone(),
            variant,
            lights: st.lights,
            buffer: st.light_buffer,
            passes: st.passes,
            time_s: t,
            base_s,
            image_diff,
        });
        if base.is_none() {
            base = Some((t, frames));
        }
    }
    Ok(rows)
}

/// The cost of each light after the first, relative to the one-light frame: the least-squares
/// slope of relative time over 1–4 lights on the viewer's side.
pub fn per_extra_light(rows: &[LightCostRow]) -> Option<f64> {
    let pts: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| r.passes == 1 && r.buffer == LightBuffer::Scalar)
        .map(|r| (f64::from(r.lights), r.relative()))
        .collect();
    slope(&pts)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(lights: u32, buffer: LightBuffer, passes: u32, t: f64) -> LightCostRow {
        LightCostRow {
            scene: "s".into(),
            variant: String::new(),
            lights,
            buffer,
            passes,
            time_s: t,
            base_s: 2.0,
            image_diff: None,
        }
    }

    #[test]
    fn extra_light_cost_is_the_slope_of_the_scalar_one_pass_rows() {
        let rows = [
            row(1, LightBuffer::Scalar, 1, 2.0),
            row(1, LightBuffer::Rgb, 1, 3.0),
            row(2, LightBuffer::Scalar, 1, 2.8),
            row(3, LightBuffer::Scalar, 1, 3.6),
            row(4, LightBuffer::Scalar, 1, 4.4),
            row(2, LightBuffer::Scalar, 2, 5.0),
        ];
        let s = per_extra_light(&rows).unwrap();
        assert!((s - 0.4).abs() < 1e-12, "{s}");
        assert_eq!(per_extra_light(&rows[..1]), None);
    }
}
