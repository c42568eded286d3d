//! Image error metrics (ILLUMINATION.md, "Quality and error"), all on 8-bit sRGB display values
//! scaled to [0, 1] — what the paper measured and what a viewer sees.
//!
//! One of them is the product's error: [`ERROR_METRIC`] ([`error`]), the mean absolute
//! difference over covered pixels against the converged reference ([`reference_scene`]). The
//! trade study measures it, the frontier file records it, the server's controller bounds it, its
//! API reports it and its audit measures it live; every other figure here is for reports.

use crate::output::linear_to_srgb8;
use crate::scene::{Fidelity, Method, Scene};

/// Name of the product's one error measure, as files and the API spell it.
pub const ERROR_METRIC: &str = "mad-covered";

/// [`ERROR_METRIC`] in words, for reports, help texts and file headers.
pub const ERROR_METRIC_DESCRIPTION: &str = "mean absolute difference over covered pixels \
     (alpha > 1/255 in either image) and RGB channels, on 8-bit sRGB display values scaled to \
     [0, 1]";

/// A pixel is covered when its alpha exceeds this in either image: the error is a mean over
/// the object, so the object's size in the frame does not change it.
pub const COVERED_ALPHA: f64 = 1.0 / 255.0;

/// Slice distance of the converged reference (ILLUMINATION.md: 1/16 voxel; its error against
/// 1/32 is below 0.001 on the test scenes).
pub const DEFAULT_REFERENCE_SLICE_DISTANCE: f32 = 0.0625;

/// The method whose converged image a method's error is measured against: the ICS family (ICS,
/// SCS, PI-ICS, PI-SCS) converges to one image as `d → 0` in default mode and shares ICS as its
/// reference; each ray caster converges to its own image.
pub fn reference_method(m: Method) -> Method {
    match m {
        Method::Raycast | Method::RaycastPhong => m,
        _ => Method::Ics,
    }
}

/// The converged reference of `scene`: the same picture (volume mapping, camera, light, TF,
/// crop, viewport), the family's [`reference_method`] at slice distance `reference_d`, default
/// fidelity, no sub-samples, and a light cell per pixel (so that the error of coarser light
/// cells is measured too).
pub fn reference_scene(scene: &Scene, reference_d: f32) -> Scene {
    Scene {
        method: reference_method(scene.method),
        slice_distance: reference_d,
        subsamples: 0,
        fidelity: Fidelity::Default,
        pixel_light_cells: true,
        ..scene.clone()
    }
}

/// Differences between two images of the same size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageDiff {
    /// Mean absolute difference over all pixels and RGB channels (the paper's figure).
    pub mean_abs: f64,
    /// The same over pixels covered (alpha > [`COVERED_ALPHA`]) in either image; 0 if none.
    /// The product's error, [`ERROR_METRIC`].
    pub mean_abs_covered: f64,
    pub covered_fraction: f64,
    pub rmse: f64,
    /// PSNR in dB (peak 1); infinite for identical images.
    pub psnr: f64,
    /// Largest absolute channel difference.
    pub max_abs: f64,
    /// Mean SSIM of the luminance (8×8 windows, stride 4; 1 for identical images).
    pub ssim: f64,
}

/// Why two images cannot be compared.
#[derive(Debug, thiserror::Error, Clone, PartialEq)]
pub enum MetricsError {
    #[error("image sizes differ: {0}x{1} vs {2}x{3}")]
    SizeMismatch(u32, u32, u32, u32),
    #[error("buffer of {got} floats does not hold {width}x{height} RGBA")]
    BadBuffer { width: u32, height: u32, got: usize },
}

/// One pixel as displayed: 8-bit sRGB channels scaled to [0, 1], and the linear alpha.
fn display_pixel(p: &[f32]) -> [f64; 4] {
    [
        f64::from(linear_to_srgb8(p[0])) / 255.0,
        f64::from(linear_to_srgb8(p[1])) / 255.0,
        f64::from(linear_to_srgb8(p[2])) / 255.0,
        f64::from(p[3]),
    ]
}

fn display(rgba: &[f32]) -> Vec<[f64; 4]> {
    rgba.chunks_exact(4).map(display_pixel).collect()
}

/// Whether a pixel pair counts for [`ERROR_METRIC`].
fn covered(p: &[f64; 4], q: &[f64; 4]) -> bool {
    p[3] > COVERED_ALPHA || q[3] > COVERED_ALPHA
}

/// Sum of the absolute RGB differences of two displayed pixels.
fn abs_rgb(p: &[f64; 4], q: &[f64; 4]) -> f64 {
    (0..3).map(|c| (p[c] - q[c]).abs()).sum()
}

/// Mean of [`abs_rgb`] per channel over `n_cov` covered pixels; 0 if none.
fn mean_covered(sum_cov: f64, n_cov: usize) -> f64 {
    if n_cov > 0 {
        sum_cov / (3 * n_cov) as f64
    } else {
        0.0
    }
}

fn check_buffers(width: u32, height: u32, a: &[f32], b: &[f32]) -> Result<usize, MetricsError> {
    let n = width as usize * height as usize;
    for buf in [a, b] {
        if buf.len() != n * 4 {
            return Err(MetricsError::BadBuffer {
                width,
                height,
                got: buf.len(),
            });
        }
    }
    Ok(n)
}

/// The product's error ([`ERROR_METRIC`]) of linear RGBA f32 image `a` against `b`
/// (`width × height`, row-major): [`ImageDiff::mean_abs_covered`] without the other figures.
pub fn error(width: u32, height: u32, a: &[f32], b: &[f32]) -> Result<f64, MetricsError> {
    check_buffers(width, height, a, b)?;
    let (mut sum_cov, mut n_cov) = (0.0, 0usize);
    for (p, q) in a.chunks_exact(4).zip(b.chunks_exact(4)) {
        let (p, q) = (display_pixel(p), display_pixel(q));
        if covered(&p, &q) {
            sum_cov += abs_rgb(&p, &q);
            n_cov += 1;
        }
    }
    Ok(mean_covered(sum_cov, n_cov))
}

/// Compares two linear RGBA f32 images (`width × height`, row-major).
pub fn compare(width: u32, height: u32, a: &[f32], b: &[f32]) -> Result<ImageDiff, MetricsError> {
    let n = check_buffers(width, height, a, b)?;
    let (da, db) = (display(a), display(b));
    let (mut sum, mut sum2, mut max, mut sum_cov, mut n_cov) = (0.0, 0.0, 0.0f64, 0.0, 0usize);
    for (p, q) in da.iter().zip(&db) {
        for c in 0..3 {
            let d = (p[c] - q[c]).abs();
            sum2 += d * d;
            max = max.max(d);
        }
        let px = abs_rgb(p, q);
        sum += px;
        if covered(p, q) {
            sum_cov += px;
            n_cov += 1;
        }
    }
    let mean_abs = sum / (3 * n) as f64;
    let rmse = (sum2 / (3 * n) as f64).sqrt();
    let lum = |v: &[[f64; 4]]| -> Vec<f64> {
        v.iter()
            .map(|p| 0.2126 * p[0] + 0.7152 * p[1] + 0.0722 * p[2])
            .collect()
    };
    Ok(ImageDiff {
        mean_abs,
        mean_abs_covered: mean_covered(sum_cov, n_cov),
        covered_fraction: n_cov as f64 / n as f64,
        rmse,
        psnr: if rmse > 0.0 {
            -20.0 * rmse.log10()
        } else {
            f64::INFINITY
        },
        max_abs: max,
        ssim: ssim(width as usize, height as usize, &lum(&da), &lum(&db)),
    })
}

/// Mean SSIM over 8×8 windows with stride 4 (whole image if smaller).
pub fn ssim(w: usize, h: usize, a: &[f64], b: &[f64]) -> f64 {
    const C1: f64 = 0.01 * 0.01;
    const C2: f64 = 0.03 * 0.03;
    let win = 8.min(w).min(h).max(1);
    let stride = 4.min(win).max(1);
    let (mut total, mut count) = (0.0, 0usize);
    let mut y = 0;
    while y + win <= h {
        let mut x = 0;
        while x + win <= w {
            let (mut ma, mut mb) = (0.0, 0.0);
            for j in y..y + win {
                for i in x..x + win {
                    ma += a[j * w + i];
                    mb += b[j * w + i];
                }
            }
            let nn = (win * win) as f64;
            ma /= nn;
            mb /= nn;
            let (mut va, mut vb, mut cov) = (0.0, 0.0, 0.0);
            for j in y..y + win {
                for i in x..x + win {
                    let (da, db) = (a[j * w + i] - ma, b[j * w + i] - mb);
                    va += da * da;
                    vb += db * db;
                    cov += da * db;
                }
            }
            va /= nn;
            vb /= nn;
            cov /= nn;
            total += ((2.0 * ma * mb + C1) * (2.0 * cov + C2))
                / ((ma * ma + mb * mb + C1) * (va + vb + C2));
            count += 1;
            x += stride;
        }
        y += stride;
    }
    if count == 0 {
        1.0
    } else {
        total / count as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identical_images() {
        let img: Vec<f32> = (0..64).map(|i| (i % 7) as f32 / 7.0).collect();
        let d = compare(4, 4, &img, &img).unwrap();
        assert_eq!(d.mean_abs, 0.0);
        assert_eq!(d.max_abs, 0.0);
        assert!(d.psnr.is_infinite());
        assert!((d.ssim - 1.0).abs() < 1e-12);
    }

    #[test]
    fn known_difference() {
        let a = vec![0.0f32; 4 * 4 * 4];
        let mut b = a.clone();
        b[0] = 1.0; // one channel of one pixel: 1.0 on 48 channels
        b[3] = 1.0;
        let d = compare(4, 4, &a, &b).unwrap();
        assert!((d.mean_abs - 1.0 / 48.0).abs() < 1e-12);
        assert!((d.mean_abs_covered - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(d.max_abs, 1.0);
        assert!(d.ssim < 1.0);
        assert!(compare(4, 4, &a, &b[..8]).is_err());
        // The product's error is the covered-pixel mean, computed on its own.
        assert_eq!(error(4, 4, &a, &b).unwrap(), d.mean_abs_covered);
        assert!(error(4, 4, &a, &b[..8]).is_err());
        // No covered pixel: no error (not NaN).
        assert_eq!(error(4, 4, &a, &a).unwrap(), 0.0);
    }

    #[test]
    fn covered_error_does_not_depend_on_the_objects_size_in_the_frame() {
        // The same 2×2 object with the same error, in a 4×4 and in a 16×16 frame.
        let frame = |w: usize, v: f32| {
            let mut img = vec![0.0f32; w * w * 4];
            for y in 0..2 {
                for x in 0..2 {
                    let i = (y * w + x) * 4;
                    img[i..i + 4].copy_from_slice(&[v, v, v, 1.0]);
                }
            }
            img
        };
        let small = error(4, 4, &frame(4, 0.5), &frame(4, 0.25)).unwrap();
        let large = error(16, 16, &frame(16, 0.5), &frame(16, 0.25)).unwrap();
        assert!(small > 0.0);
        assert_eq!(small, large);
        let all_small = compare(4, 4, &frame(4, 0.5), &frame(4, 0.25)).unwrap();
        let all_large = compare(16, 16, &frame(16, 0.5), &frame(16, 0.25)).unwrap();
        assert!(all_small.mean_abs > 10.0 * all_large.mean_abs);
    }

    #[test]
    fn the_reference_is_the_family_at_the_reference_distance_in_default_mode() {
        let scene = Scene {
            method: Method::PiScs,
            slice_distance: 3.0,
            subsamples: 2,
            fidelity: Fidelity::Paper,
            ..Scene::default()
        };
        let r = reference_scene(&scene, 0.125);
        assert_eq!(
            (r.method, r.slice_distance, r.subsamples, r.fidelity),
            (Method::Ics, 0.125, 0, Fidelity::Default)
        );
        assert_eq!(r.camera, scene.camera);
        assert_eq!(r.lights, scene.lights);
        assert!(r.pixel_light_cells && !scene.pixel_light_cells);
        assert_eq!(reference_method(Method::RaycastPhong), Method::RaycastPhong);
        assert_eq!(reference_method(Method::Scs), Method::Ics);
    }
}
