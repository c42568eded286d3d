//! Image error metrics (ILLUMINATION.md, "Quality and error"), all on 8-bit sRGB display values
//! scaled to [0, 1] — what the paper measured and what a viewer sees.

use crate::output::linear_to_srgb8;

/// Differences between two images of the same size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImageDiff {
    /// Mean absolute difference over all pixels and RGB channels (the paper's figure).
    pub mean_abs: f64,
    /// The same over pixels covered (alpha > 1/255) in either image; 0 if none.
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

fn display(rgba: &[f32]) -> Vec<[f64; 4]> {
    rgba.chunks_exact(4)
        .map(|p| {
            [
                f64::from(linear_to_srgb8(p[0])) / 255.0,
                f64::from(linear_to_srgb8(p[1])) / 255.0,
                f64::from(linear_to_srgb8(p[2])) / 255.0,
                f64::from(p[3]),
            ]
        })
        .collect()
}

/// Compares two linear RGBA f32 images (`width × height`, row-major).
pub fn compare(width: u32, height: u32, a: &[f32], b: &[f32]) -> Result<ImageDiff, MetricsError> {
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
    let (da, db) = (display(a), display(b));
    let (mut sum, mut sum2, mut max, mut sum_cov, mut n_cov) = (0.0, 0.0, 0.0f64, 0.0, 0usize);
    for (p, q) in da.iter().zip(&db) {
        let covered = p[3] > 1.0 / 255.0 || q[3] > 1.0 / 255.0;
        let mut px = 0.0;
        for c in 0..3 {
            let d = (p[c] - q[c]).abs();
            px += d;
            sum2 += d * d;
            max = max.max(d);
        }
        sum += px;
        if covered {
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
        mean_abs_covered: if n_cov > 0 {
            sum_cov / (3 * n_cov) as f64
        } else {
            0.0
        },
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
    }
}
