//! Frame output: linear RGBA f32 → sRGB 8-bit (PNG, JPEG) and linear EXR.

use crate::Frame;
use std::io::Cursor;
use std::path::Path;

/// Why an image could not be written or encoded.
#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("image encoding: {0}")]
    Image(#[from] image::ImageError),
    #[error("JPEG encoding: {0}")]
    Jpeg(#[from] jpeg_encoder::EncodingError),
    #[error("JPEG holds at most 65535 pixels a side; the frame is {width}x{height}")]
    JpegSize { width: u32, height: u32 },
    #[error("EXR: {0}")]
    Exr(String),
    #[error("writing {path}: {source}")]
    Write {
        path: String,
        source: std::io::Error,
    },
    #[error("frame of {width}x{height} has no pixels")]
    Empty { width: u32, height: u32 },
    #[error("frame of {width}x{height} holds {got} floats, expected {expected}")]
    BadFrame {
        width: u32,
        height: u32,
        got: usize,
        expected: usize,
    },
}

/// Linear [0, 1] → sRGB-encoded byte (NaN → 0): the sRGB transfer curve rounded to the
/// nearest code, [`srgb8_curve`], evaluated exactly from a table.
///
/// The curve's steepest slope (12.92 × 255 codes per unit, on its linear toe) is below the
/// table's [`SRGB_BUCKETS`] buckets per unit, so no bucket holds more than one code boundary:
/// the code is the bucket's first code, plus one past the boundary. Two loads instead of a
/// `powf`; the output of every frame goes through it.
pub fn linear_to_srgb8(v: f32) -> u8 {
    srgb_table().code(v)
}

/// Buckets of [`linear_to_srgb8`]'s table over linear [0, 1].
const SRGB_BUCKETS: usize = 4096;

/// The sRGB curve rounded to a byte, by its formula (NaN → 0). [`linear_to_srgb8`] is the same
/// function, evaluated from a table built from this one.
pub fn srgb8_curve(v: f32) -> u8 {
    let v = if v.is_nan() { 0.0 } else { v.clamp(0.0, 1.0) };
    let s = if v <= 0.003_130_8 {
        12.92 * v
    } else {
        1.055 * v.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0 + 0.5).floor().clamp(0.0, 255.0) as u8
}

struct SrgbTable {
    /// The code at each bucket's lower edge.
    first: [u8; SRGB_BUCKETS],
    /// `boundary[c]`: the smallest linear value whose code exceeds `c` (∞ for 255).
    boundary: [f32; 256],
}

impl SrgbTable {
    #[inline]
    fn code(&self, v: f32) -> u8 {
        // NaN stays NaN here, lands in bucket 0 (the cast saturates) and is past no boundary.
        let x = v.clamp(0.0, 1.0);
        let b = ((x * SRGB_BUCKETS as f32) as usize).min(SRGB_BUCKETS - 1);
        let c = self.first[b];
        c + u8::from(x >= self.boundary[usize::from(c)])
    }

    #[inline]
    fn rgb(&self, p: &[f32]) -> [u8; 3] {
        [self.code(p[0]), self.code(p[1]), self.code(p[2])]
    }
}

fn srgb_table() -> &'static SrgbTable {
    static TABLE: std::sync::OnceLock<SrgbTable> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        // The curve is monotone, so each boundary is found by bisection over the f32s of
        // [0, 1] (their bit patterns are ordered like their values).
        let boundary = std::array::from_fn(|c| {
            if c == 255 {
                return f32::INFINITY;
            }
            let (mut lo, mut hi) = (0u32, 1.0f32.to_bits());
            while lo < hi {
                let mid = lo + (hi - lo) / 2;
                if usize::from(srgb8_curve(f32::from_bits(mid))) > c {
                    hi = mid;
                } else {
                    lo = mid + 1;
                }
            }
            f32::from_bits(lo)
        });
        let first = std::array::from_fn(|b| srgb8_curve((b as f32 / SRGB_BUCKETS as f32).min(1.0)));
        SrgbTable { first, boundary }
    })
}

fn check(frame: &Frame) -> Result<(), OutputError> {
    if frame.width == 0 || frame.height == 0 {
        return Err(OutputError::Empty {
            width: frame.width,
            height: frame.height,
        });
    }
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
    let t = srgb_table();
    let mut out = vec![0u8; frame.rgba.len()];
    for (o, p) in out.chunks_exact_mut(4).zip(frame.rgba.chunks_exact(4)) {
        o[..3].copy_from_slice(&t.rgb(p));
        o[3] = (p[3].clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
    }
    out
}

/// sRGB 8-bit RGB without alpha (the background is already composited). Rows in parallel: the
/// server converts every live frame on its render thread, while the workers are idle.
pub fn to_srgb8_rgb(frame: &Frame) -> Vec<u8> {
    use rayon::prelude::*;
    let t = srgb_table();
    let w = (frame.width as usize).max(1);
    let mut out = vec![0u8; frame.rgba.len() / 4 * 3];
    out.par_chunks_mut(3 * w)
        .zip(frame.rgba.par_chunks(4 * w))
        .for_each(|(o, p)| {
            for (o, p) in o.chunks_exact_mut(3).zip(p.chunks_exact(4)) {
                o.copy_from_slice(&t.rgb(p));
            }
        });
    out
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

/// JPEG bytes at `quality` (1–100), baseline, 4:4:4 (no chroma subsampling: coloured light
/// and tissue keep their edges). `jpeg-encoder` with its AVX2 path; with the table's sRGB
/// conversion, the live JPEG takes 2.6× less time than the formula and the `image` crate's
/// encoder did (`cargo bench -p renderer --bench output`).
pub fn encode_jpeg(frame: &Frame, quality: u8) -> Result<Vec<u8>, OutputError> {
    check(frame)?;
    let (Ok(w), Ok(h)) = (u16::try_from(frame.width), u16::try_from(frame.height)) else {
        return Err(OutputError::JpegSize {
            width: frame.width,
            height: frame.height,
        });
    };
    let mut out = Vec::new();
    let mut enc = jpeg_encoder::Encoder::new(&mut out, quality.clamp(1, 100));
    enc.set_sampling_factor(jpeg_encoder::SamplingFactor::R_4_4_4);
    enc.encode(&to_srgb8_rgb(frame), w, h, jpeg_encoder::ColorType::Rgb)?;
    Ok(out)
}

pub fn write_png(frame: &Frame, path: &Path) -> Result<(), OutputError> {
    write(path, encode_png(frame)?)
}

/// OpenEXR bytes: linear RGBA f32, as rendered.
pub fn encode_exr(frame: &Frame) -> Result<Vec<u8>, OutputError> {
    use exr::prelude::*;
    check(frame)?;
    let w = frame.width as usize;
    let rgba = &frame.rgba;
    let channels = SpecificChannels::rgba(|Vec2(x, y): Vec2<usize>| {
        let i = (y * w + x) * 4;
        (rgba[i], rgba[i + 1], rgba[i + 2], rgba[i + 3])
    });
    let mut out = Cursor::new(Vec::new());
    Image::from_channels((w, frame.height as usize), channels)
        .write()
        .to_buffered(&mut out)
        .map_err(|e| OutputError::Exr(e.to_string()))?;
    Ok(out.into_inner())
}

/// Linear RGBA f32 EXR.
pub fn write_exr(frame: &Frame, path: &Path) -> Result<(), OutputError> {
    write(path, encode_exr(frame)?)
}

fn write(path: &Path, bytes: Vec<u8>) -> Result<(), OutputError> {
    std::fs::write(path, bytes).map_err(|source| OutputError::Write {
        path: path.display().to_string(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn srgb_table_equals_the_curve() {
        // Around every code boundary, to the last bit.
        for c in 0..255usize {
            let b = srgb_table().boundary[c].to_bits();
            for bits in b.saturating_sub(4096)..=(b + 4096).min(1.0f32.to_bits()) {
                let v = f32::from_bits(bits);
                assert_eq!(linear_to_srgb8(v), srgb8_curve(v), "{v:e} (0x{bits:08x})");
            }
        }
        // Everywhere else, sampled; and the values outside [0, 1].
        let mut bits = 0u32;
        while bits <= 1.0f32.to_bits() {
            let v = f32::from_bits(bits);
            assert_eq!(linear_to_srgb8(v), srgb8_curve(v), "{v:e}");
            bits += 997;
        }
        for v in [
            -1.0,
            -0.0,
            1.0,
            1.5,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
        ] {
            assert_eq!(linear_to_srgb8(v), srgb8_curve(v), "{v}");
        }
    }

    fn gradient(width: u32, height: u32) -> Frame {
        let rgba = (0..width * height)
            .flat_map(|i| {
                let (x, y) = ((i % width) as f32, (i / width) as f32);
                [x / width as f32, y / height as f32, 0.25, 1.0]
            })
            .collect();
        Frame {
            width,
            height,
            rgba,
            stats: crate::FrameStats::default(),
        }
    }

    #[test]
    fn encodings_decode_back_to_the_srgb_frame() {
        let frame = gradient(40, 24);
        let srgb = to_srgb8_rgb(&frame);
        let png = image::load_from_memory(&encode_png(&frame).unwrap())
            .unwrap()
            .to_rgb8();
        assert_eq!(png.dimensions(), (40, 24));
        assert_eq!(png.as_raw(), &srgb);
        let jpg = image::load_from_memory(&encode_jpeg(&frame, 90).unwrap())
            .unwrap()
            .to_rgb8();
        assert_eq!(jpg.dimensions(), (40, 24));
        let err: Vec<f64> = jpg
            .as_raw()
            .iter()
            .zip(&srgb)
            .map(|(&a, &b)| (f64::from(a) - f64::from(b)).abs())
            .collect();
        let mean = err.iter().sum::<f64>() / err.len() as f64;
        let max = err.iter().fold(0.0f64, |m, &e| m.max(e));
        assert!(mean < 1.5 && max < 12.0, "JPEG q90: mean {mean}, max {max}");
        let exr = encode_exr(&frame).unwrap();
        assert_eq!(&exr[..4], &[0x76, 0x2f, 0x31, 0x01]);
    }

    #[test]
    fn frames_that_cannot_be_encoded_are_refused() {
        let mut short = gradient(4, 4);
        short.rgba.truncate(8);
        let empty = Frame {
            width: 0,
            height: 3,
            rgba: Vec::new(),
            stats: crate::FrameStats::default(),
        };
        for f in [&short, &empty] {
            assert!(encode_png(f).is_err());
            assert!(encode_jpeg(f, 85).is_err());
            assert!(encode_exr(f).is_err());
        }
        let wide = Frame {
            width: 70_000,
            height: 1,
            rgba: vec![0.0; 70_000 * 4],
            stats: crate::FrameStats::default(),
        };
        assert!(matches!(
            encode_jpeg(&wide, 85),
            Err(OutputError::JpegSize { width: 70_000, .. })
        ));
    }

    #[test]
    fn srgb_endpoints() {
        assert_eq!(linear_to_srgb8(0.0), 0);
        assert_eq!(linear_to_srgb8(1.0), 255);
        assert_eq!(linear_to_srgb8(f32::NAN), 0);
        assert_eq!(linear_to_srgb8(0.2159), 128); // sRGB mid-grey
        assert_eq!(linear_to_srgb8(0.2140), 127);
    }
}
