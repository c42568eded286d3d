//! Frame output: linear RGBA f32 → sRGB 8-bit (PNG, JPEG) and linear EXR.

use crate::Frame;
use std::io::Cursor;
use std::path::Path;

/// Why an image could not be written or encoded.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("image encoding: {0}")]
    Image(#[from] image::ImageError),
    #[error("EXR: {0}")]
    Exr(String),
    #[error("frame of {width}x{height} holds {got} floats, expected {expected}")]
    BadFrame {
        width: u32,
        height: u32,
        got: usize,
        expected: usize,
    },
}

/// Linear [0, 1] → sRGB-encoded byte (NaN → 0).
pub fn linear_to_srgb8(v: f32) -> u8 {
    let v = if v.is_nan() { 0.0 } else { v.clamp(0.0, 1.0) };
    let s = if v <= 0.003_130_8 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0 + 0.5).floor().clamp(0.0, 255.0) as u8
}

fn check(frame: &Frame) -> Result<(), OutputError> {
    let expected = frame.width as usize * frame.height as usize * 4;
    if frame.rgba.len() != expected {
        return Err(OutputError::BadFrame {
            width: frame.width,
            height: frame.height,
            got: frame.rgba.len(),
            expected,
        });
    }
    Ok(())
}

/// sRGB 8-bit RGBA (alpha linear).
pub fn to_srgb8(frame: &Frame) -> Vec<u8> {
    frame
        .rgba
        .chunks_exact(4)
        .flat_map(|p| {
            let [r, g, b] = srgb8(p);
            [r, g, b, (p[3].clamp(0.0, 1.0) * 255.0 + 0.5) as u8]
        })
        .collect()
}

/// sRGB 8-bit RGB without alpha (the background is already composited).
fn to_srgb8_rgb(frame: &Frame) -> Vec<u8> {
    frame.rgba.chunks_exact(4).flat_map(srgb8).collect()
}

/// The sRGB 8-bit colour of one linear RGBA pixel.
fn srgb8(p: &[f32]) -> [u8; 3] {
    [
        linear_to_srgb8(p[0]),
        linear_to_srgb8(p[1]),
        linear_to_srgb8(p[2]),
    ]
}

/// PNG bytes (RGB, sRGB).
pub fn encode_png(frame: &Frame) -> Result<Vec<u8>, OutputError> {
    check(frame)?;
    let mut out = Vec::new();
    image::write_buffer_with_format(
        &mut Cursor::new(&mut out),
        &to_srgb8_rgb(frame),
        frame.width,
        frame.height,
        image::ExtendedColorType::Rgb8,
        image::ImageFormat::Png,
    )?;
    Ok(out)
}

/// JPEG bytes at `quality` (1–100).
pub fn encode_jpeg(frame: &Frame, quality: u8) -> Result<Vec<u8>, OutputError> {
    check(frame)?;
    let mut out = Vec::new();
    let mut enc =
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, quality.clamp(1, 100));
    enc.encode(
        &to_srgb8_rgb(frame),
        frame.width,
        frame.height,
        image::ExtendedColorType::Rgb8,
    )?;
    Ok(out)
}

pub fn write_png(frame: &Frame, path: &Path) -> Result<(), OutputError> {
    let bytes = encode_png(frame)?;
    std::fs::write(path, bytes).map_err(|e| OutputError::Image(image::ImageError::IoError(e)))
}

/// Linear RGBA f32 EXR.
pub fn write_exr(frame: &Frame, path: &Path) -> Result<(), OutputError> {
    check(frame)?;
    let w = frame.width as usize;
    let px = |x: usize, y: usize| {
        let i = (y * w + x) * 4;
        let p = &frame.rgba[i..i + 4];
        (p[0], p[1], p[2], p[3])
    };
    exr::prelude::write_rgba_file(path, w, frame.height as usize, px)
        .map_err(|e| OutputError::Exr(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn srgb_endpoints() {
        assert_eq!(linear_to_srgb8(0.0), 0);
        assert_eq!(linear_to_srgb8(1.0), 255);
        assert_eq!(linear_to_srgb8(f32::NAN), 0);
        assert_eq!(linear_to_srgb8(0.2159), 128); // sRGB mid-grey
        assert_eq!(linear_to_srgb8(0.2140), 127);
    }
}
