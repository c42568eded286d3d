//! Publish: the frame as subscribers receive it (encoded image + the numbers that go with it),
//! and the image encodings (sRGB JPEG/PNG for live frames and snapshots, linear EXR).
//!
//! Frames go out through a `tokio::sync::broadcast` of `Arc<PublishedFrame>`: a slow subscriber
//! lags and skips (its receiver reports how many), the render thread never waits for anyone.

use std::io::Cursor;

use bytes::Bytes;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::config::ImageFormat;
use crate::scene::Settings;

/// The numbers that travel with a published frame (the dashboard's per-frame JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameMeta {
    pub stream: String,
    /// Frames rendered for this stream so far, this one included.
    pub frame: u64,
    /// Sequence number and acquisition time of the volume, from the sender.
    pub sequence: u64,
    pub timestamp_us: u64,
    pub width: u32,
    pub height: u32,
    pub format: ImageFormat,
    pub settings: Settings,
    pub predicted_s: f64,
    /// Render-thread time of the whole frame (upload, render, encode).
    pub frame_time_s: f64,
    pub upload_s: f64,
    pub render_s: f64,
    /// Slices the renderer processed (`renderer::FrameStats::slices`).
    #[serde(default)]
    pub slices: u32,
    /// Arrival of the volume to frame ready.
    pub latency_s: f64,
    pub deadline_s: f64,
    pub error_mad: f64,
    pub reason: String,
}

/// One frame for live subscribers.
#[derive(Debug, Clone, PartialEq)]
pub struct PublishedFrame {
    pub meta: FrameMeta,
    /// JPEG or PNG bytes (sRGB), per `meta.format`.
    pub image: Bytes,
}

/// Why an image could not be encoded.
#[derive(Debug, Error)]
pub enum EncodeError {
    #[error("frame buffer holds {got} floats, {width}×{height} RGBA needs {need}")]
    Size {
        width: u32,
        height: u32,
        got: usize,
        need: usize,
    },
    #[error("image encoding failed: {0}")]
    Image(#[from] image::ImageError),
    #[error("EXR encoding failed: {0}")]
    Exr(#[from] exr::error::Error),
}

fn check(width: u32, height: u32, rgba: &[f32]) -> Result<(), EncodeError> {
    let need = width as usize * height as usize * 4;
    if rgba.len() == need && width > 0 && height > 0 {
        Ok(())
    } else {
        Err(EncodeError::Size {
            width,
            height,
            got: rgba.len(),
            need,
        })
    }
}

/// Linear → sRGB transfer, 8 bits.
pub fn linear_to_srgb8(x: f32) -> u8 {
    let x = if x.is_nan() { 0.0 } else { x.clamp(0.0, 1.0) };
    let s = if x <= 0.003_130_8 {
        12.92 * x
    } else {
        1.055 * x.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0 + 0.5) as u8
}

/// Linear RGBA f32 → sRGB RGB8 (alpha dropped: frames are composited over the background).
pub fn to_srgb_rgb8(width: u32, height: u32, rgba: &[f32]) -> Result<Vec<u8>, EncodeError> {
    check(width, height, rgba)?;
    Ok(rgba
        .chunks_exact(4)
        .flat_map(|p| [p[0], p[1], p[2]].map(linear_to_srgb8))
        .collect())
}

/// Encodes a linear RGBA frame as sRGB PNG or JPEG.
pub fn encode(
    width: u32,
    height: u32,
    rgba: &[f32],
    format: ImageFormat,
    jpeg_quality: u8,
) -> Result<Vec<u8>, EncodeError> {
    let rgb = to_srgb_rgb8(width, height, rgba)?;
    let mut out = Vec::new();
    match format {
        ImageFormat::Png => {
            use image::ImageEncoder;
            image::codecs::png::PngEncoder::new(&mut out).write_image(
                &rgb,
                width,
                height,
                image::ExtendedColorType::Rgb8,
            )?;
        }
        ImageFormat::Jpeg => {
            image::codecs::jpeg::JpegEncoder::new_with_quality(
                &mut out,
                jpeg_quality.clamp(1, 100),
            )
            .encode(&rgb, width, height, image::ExtendedColorType::Rgb8)?;
        }
    }
    Ok(out)
}

/// Encodes a linear RGBA frame as an OpenEXR file (f32, linear, as rendered).
pub fn encode_exr(width: u32, height: u32, rgba: &[f32]) -> Result<Vec<u8>, EncodeError> {
    use exr::prelude::*;
    check(width, height, rgba)?;
    let w = width as usize;
    let channels = SpecificChannels::rgba(|Vec2(x, y): Vec2<usize>| {
        let i = (y * w + x) * 4;
        (rgba[i], rgba[i + 1], rgba[i + 2], rgba[i + 3])
    });
    let mut out = Cursor::new(Vec::new());
    Image::from_channels((w, height as usize), channels)
        .write()
        .to_buffered(&mut out)?;
    Ok(out.into_inner())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn srgb_transfer_endpoints() {
        assert_eq!(linear_to_srgb8(0.0), 0);
        assert_eq!(linear_to_srgb8(1.0), 255);
        assert_eq!(linear_to_srgb8(0.5), 188);
        assert_eq!(linear_to_srgb8(f32::NAN), 0);
        assert_eq!(linear_to_srgb8(7.0), 255);
    }

    #[test]
    fn encodings_decode_back() {
        let (w, h) = (5u32, 3u32);
        let rgba: Vec<f32> = (0..w * h)
            .flat_map(|i| [i as f32 / 15.0, 0.5, 0.0, 1.0])
            .collect();
        let png = encode(w, h, &rgba, ImageFormat::Png, 90).unwrap();
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (5, 3));
        assert_eq!(img.get_pixel(0, 0).0, [0, 188, 0]);
        let jpg = encode(w, h, &rgba, ImageFormat::Jpeg, 90).unwrap();
        assert_eq!(&jpg[..2], &[0xFF, 0xD8]);
        let exr = encode_exr(w, h, &rgba).unwrap();
        assert_eq!(&exr[..4], &[0x76, 0x2f, 0x31, 0x01]);
        assert!(encode(w, h, &rgba[..8], ImageFormat::Png, 90).is_err());
    }
}
