//! Image strips for the report: a row of frames (view 0) and under it their absolute
//! differences to the reference, amplified (as the paper's Figure 4d, ×10), so the threshold
//! can be judged by eye.

use anyhow::{Result, bail};
use image::{Rgb, RgbImage};
use renderer::Frame;
use renderer::output::linear_to_srgb8;
use std::path::Path;

/// Gap between tiles (pixels).
const GAP: u32 = 2;
/// Tiles are enlarged (nearest neighbour) to at least this edge so the artefacts can be seen.
pub const MIN_TILE: u32 = 192;
/// Amplification of the difference row.
pub const DIFF_GAIN: f32 = 10.0;

fn srgb(f: &Frame, x: u32, y: u32) -> [u8; 3] {
    let i = ((y * f.width + x) * 4) as usize;
    [
        linear_to_srgb8(f.rgba[i]),
        linear_to_srgb8(f.rgba[i + 1]),
        linear_to_srgb8(f.rgba[i + 2]),
    ]
}

/// Writes `frames` side by side (first row) and `|frame − reference| × DIFF_GAIN` (second row).
pub fn write_strip(path: &Path, frames: &[&Frame], reference: &Frame) -> Result<()> {
    let Some(first) = frames.first() else {
        bail!("empty strip");
    };
    let (w, h) = (first.width, first.height);
    if frames
        .iter()
        .any(|f| f.width != w || f.height != h || f.rgba.len() != (w * h * 4) as usize)
        || reference.width != w
        || reference.height != h
    {
        bail!("strip frames differ in size");
    }
    let z = MIN_TILE.div_ceil(w.min(h).max(1)).max(1);
    let (tw, th) = (w * z, h * z);
    let n = frames.len() as u32;
    let mut img = RgbImage::from_pixel(n * (tw + GAP) - GAP, 2 * th + GAP, Rgb([128, 128, 128]));
    for (k, f) in frames.iter().enumerate() {
        let ox = k as u32 * (tw + GAP);
        for y in 0..th {
            for x in 0..tw {
                let a = srgb(f, x / z, y / z);
                let b = srgb(reference, x / z, y / z);
                img.put_pixel(ox + x, y, Rgb(a));
                let d = std::array::from_fn(|c| {
                    ((f32::from(a[c]) - f32::from(b[c])).abs() * DIFF_GAIN).min(255.0) as u8
                });
                img.put_pixel(ox + x, th + GAP + y, Rgb(d));
            }
        }
    }
    img.save(path)?;
    Ok(())
}
