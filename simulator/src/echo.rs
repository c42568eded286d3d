//! Echo appearance on the beam grid: speckle, depth attenuation with time-gain compensation,
//! acoustic shadowing and log compression.
//!
//! Speckle is multiplicative: the displayed amplitude is `reflectivity × envelope`, where the
//! envelope is the magnitude of a circular complex Gaussian field (so Rayleigh distributed)
//! made by filtering white complex noise with a point-spread kernel that is wider across beams
//! than along them (lateral resolution of a phased array is coarser than axial). Two such fields
//! are mixed per sample: a *static* one that depends only on the seed, and a *frame* one that
//! also depends on the time. The mixing weight is the tissue's coherence (1 for still tissue, 0
//! for blood), and since both fields are independent with unit variance, every mix is again a
//! unit-variance circular Gaussian: the Rayleigh statistics hold whatever the coherence.

use crate::acoustic::BeamGrid;
use crate::noise::{complex_normal, hash3};
use rayon::prelude::*;

/// Mean of a Rayleigh envelope with unit-variance real and imaginary parts: `sqrt(π/2)`.
pub const RAYLEIGH_MEAN: f32 = 1.253_314_1;
/// Theoretical std / mean of a Rayleigh envelope: `sqrt(4/π − 1)`.
pub const RAYLEIGH_STD_OVER_MEAN: f64 = 0.522_723_2;

/// Lateral (azimuth and elevation) speckle kernel: binomial, 5 taps.
const LATERAL_KERNEL: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];
/// Axial speckle kernel: binomial, 3 taps (shorter than the lateral one on purpose).
const AXIAL_KERNEL: [f32; 3] = [0.25, 0.5, 0.25];

/// How the echo looks: speckle, attenuation, TGC, shadowing, compression.
#[derive(Debug, Clone, PartialEq)]
pub struct EchoParams {
    /// Multiplicative Rayleigh speckle on or off.
    pub speckle: bool,
    /// Log compression's displayed dynamic range in dB; `None`: linear output (the phantom's
    /// reflectivity, for measurement).
    pub dynamic_range_db: Option<f32>,
    /// Gain in dB applied before compression (0 dB: reflectivity 1 maps to full scale).
    pub gain_db: f32,
    /// Tissue attenuation, dB per cm per MHz (soft tissue ≈ 0.5), one way.
    pub attenuation_db_per_cm_mhz: f32,
    /// Transmit centre frequency, MHz.
    pub frequency_mhz: f32,
    /// Fraction of the nominal depth attenuation that time-gain compensation undoes (0–1).
    pub tgc: f32,
    /// Extra attenuation per mm of path per unit reflectivity: what makes strong reflectors
    /// (pericardium, the sphere of `sphere-plane`) cast shadows.
    pub shadowing_per_mm: f32,
    /// Tissue speed (mm/s) at which frame-to-frame speckle coherence drops to 1/e.
    pub decorrelation_speed_mm_s: f32,
}

impl Default for EchoParams {
    /// A cardiac preset: 2.5 MHz, 0.5 dB/cm/MHz fully compensated by TGC, 55 dB dynamic range.
    fn default() -> Self {
        EchoParams {
            speckle: true,
            dynamic_range_db: Some(55.0),
            gain_db: -3.0,
            attenuation_db_per_cm_mhz: 0.5,
            frequency_mhz: 2.5,
            tgc: 1.0,
            shadowing_per_mm: 0.03,
            decorrelation_speed_mm_s: 40.0,
        }
    }
}

impl EchoParams {
    /// No speckle, no attenuation, no shadowing, linear output: the clean phantom.
    pub fn none() -> Self {
        EchoParams {
            speckle: false,
            dynamic_range_db: None,
            gain_db: 0.0,
            attenuation_db_per_cm_mhz: 0.0,
            frequency_mhz: 2.5,
            tgc: 0.0,
            shadowing_per_mm: 0.0,
            decorrelation_speed_mm_s: 40.0,
        }
    }

    /// Clamps every parameter into a physically meaningful range (non-finite → default).
    pub fn sanitized(&self) -> EchoParams {
        let d = EchoParams::default();
        let fin = |v: f32, dv: f32| if v.is_finite() { v } else { dv };
        EchoParams {
            speckle: self.speckle,
            dynamic_range_db: self
                .dynamic_range_db
                .map(|v| fin(v, 55.0).clamp(1.0, 200.0)),
            gain_db: fin(self.gain_db, d.gain_db).clamp(-100.0, 100.0),
            attenuation_db_per_cm_mhz: fin(self.attenuation_db_per_cm_mhz, 0.5).clamp(0.0, 10.0),
            frequency_mhz: fin(self.frequency_mhz, 2.5).clamp(0.1, 50.0),
            tgc: fin(self.tgc, 1.0).clamp(0.0, 1.0),
            shadowing_per_mm: fin(self.shadowing_per_mm, 0.03).clamp(0.0, 10.0),
            decorrelation_speed_mm_s: fin(self.decorrelation_speed_mm_s, 40.0).clamp(1e-3, 1e6),
        }
    }

    /// Amplitude attenuation per mm (nepers), one way, before TGC.
    pub fn attenuation_np_per_mm(&self) -> f32 {
        // dB/cm → dB/mm (÷10), dB → Np (× ln10 / 20).
        self.attenuation_db_per_cm_mhz * self.frequency_mhz / 10.0
            * (std::f32::consts::LN_10 / 20.0)
    }

    /// Maps an echo amplitude to a displayed value in `[0, 1]`.
    #[inline]
    pub fn compress(&self, amplitude: f32, gain_lin: f32) -> f32 {
        match self.dynamic_range_db {
            Some(dr) => {
                if amplitude <= 0.0 {
                    return 0.0;
                }
                // 20·log10(a) = 8.685889·ln(a)
                let db = 8.685_889 * amplitude.ln() + self.gain_db;
                (1.0 + db / dr).clamp(0.0, 1.0)
            }
            None => (amplitude * gain_lin).clamp(0.0, 1.0),
        }
    }
}

/// A filtered, unit-variance circular complex Gaussian field on a beam grid (interleaved re, im).
#[derive(Debug, Clone)]
pub struct SpeckleField {
    pub data: Vec<f32>,
}

/// Key of the static (time-independent) speckle field.
pub const STATIC_KEY: u64 = 0x5741_7449_4353_0000;

impl SpeckleField {
    /// The field for `(seed, key)`: white complex noise, hashed per sample, filtered laterally
    /// and axially with periodic boundaries (so the variance is the same everywhere), scaled
    /// to unit variance per component.
    pub fn new(grid: &BeamGrid, seed: u64, key: u64) -> SpeckleField {
        let (n_r, n_az, n_el) = (grid.n_r, grid.n_az, grid.n_el);
        let row = 2 * n_r; // floats per beam
        let plane = row * n_az;
        let mut a = vec![0.0f32; 2 * grid.len()];
        a.par_chunks_mut(row).enumerate().for_each(|(beam, out)| {
            let base = (beam * n_r) as u64;
            for k in 0..n_r {
                let [re, im] = complex_normal(hash3(seed, base + k as u64, key));
                out[2 * k] = re;
                out[2 * k + 1] = im;
            }
        });
        let mut b = vec![0.0f32; a.len()];
        // Azimuth pass: beams i−2..i+2 in the same elevation plane.
        b.par_chunks_mut(row).enumerate().for_each(|(beam, out)| {
            let (i, j) = (beam % n_az, beam / n_az);
            out.fill(0.0);
            for (t, w) in LATERAL_KERNEL.iter().enumerate() {
                let ii = (i + n_az + t - 2) % n_az;
                let src = &a[j * plane + ii * row..j * plane + (ii + 1) * row];
                out.iter_mut().zip(src).for_each(|(o, s)| *o += w * s);
            }
        });
        // Elevation pass: planes j−2..j+2.
        a.par_chunks_mut(row).enumerate().for_each(|(beam, out)| {
            let (i, j) = (beam % n_az, beam / n_az);
            out.fill(0.0);
            for (t, w) in LATERAL_KERNEL.iter().enumerate() {
                let jj = (j + n_el + t - 2) % n_el;
                let src = &b[jj * plane + i * row..jj * plane + (i + 1) * row];
                out.iter_mut().zip(src).for_each(|(o, s)| *o += w * s);
            }
        });
        // Axial pass and normalisation to unit variance.
        let sum_sq = |k: &[f32]| k.iter().map(|w| w * w).sum::<f32>();
        let scale = 1.0 / (sum_sq(&LATERAL_KERNEL).powi(2) * sum_sq(&AXIAL_KERNEL)).sqrt();
        b.par_chunks_mut(row)
            .zip(a.par_chunks(row))
            .for_each(|(out, src)| {
                for k in 0..n_r {
                    let km = (k + n_r - 1) % n_r;
                    let kp = (k + 1) % n_r;
                    for c in 0..2 {
                        out[2 * k + c] = scale
                            * (AXIAL_KERNEL[0] * src[2 * km + c]
                                + AXIAL_KERNEL[1] * src[2 * k + c]
                                + AXIAL_KERNEL[2] * src[2 * kp + c]);
                    }
                }
            });
        SpeckleField { data: b }
    }

    /// Envelope (|z| / [`RAYLEIGH_MEAN`], so mean 1) of sample `idx` of this field alone.
    pub fn envelope(&self, idx: usize) -> f32 {
        let (re, im) = (self.data[2 * idx], self.data[2 * idx + 1]);
        (re * re + im * im).sqrt() / RAYLEIGH_MEAN
    }
}

/// Key of the frame speckle field for time `t`: a hash of the time's bits, so equal times give
/// equal speckle and any two distinct times give independent frame fields.
pub fn frame_key(t_seconds: f64) -> u64 {
    crate::noise::mix64(t_seconds.to_bits() ^ 0x0F0F_F0F0_1234_5678)
}

/// Speckle envelope (mean 1) mixed from the static and frame fields with coherence `c`.
#[inline]
pub fn mixed_envelope(stat: &[f32], frame: &[f32], idx: usize, c: f32) -> f32 {
    let c = c.clamp(0.0, 1.0);
    let s = (1.0 - c * c).sqrt();
    let re = c * stat[2 * idx] + s * frame[2 * idx];
    let im = c * stat[2 * idx + 1] + s * frame[2 * idx + 1];
    (re * re + im * im).sqrt() * (1.0 / RAYLEIGH_MEAN)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::acoustic::{Layout, SectorParams};

    #[test]
    fn compress_maps_dynamic_range_to_unit_interval() {
        let e = EchoParams {
            gain_db: 0.0,
            dynamic_range_db: Some(60.0),
            ..EchoParams::default()
        };
        assert!((e.compress(1.0, 1.0) - 1.0).abs() < 1e-6);
        assert!((e.compress(10f32.powf(-1.5), 1.0) - 0.5).abs() < 1e-4); // −30 dB of 60
        assert_eq!(e.compress(0.001, 1.0), 0.0); // −60 dB: the floor
        assert_eq!(e.compress(1e-6, 1.0), 0.0);
        assert_eq!(e.compress(0.0, 1.0), 0.0);
        assert_eq!(EchoParams::none().compress(0.25, 1.0), 0.25);
    }

    #[test]
    fn attenuation_is_in_nepers_per_mm() {
        let e = EchoParams::default();
        // 0.5 dB/cm/MHz × 2.5 MHz = 1.25 dB/cm = 0.125 dB/mm = 0.01439 Np/mm
        assert!((e.attenuation_np_per_mm() - 0.014_391).abs() < 1e-5);
    }

    #[test]
    fn coherent_field_is_static_and_incoherent_field_changes() {
        let s = SectorParams::default();
        let l = Layout::new([24, 24, 24], &s);
        let g = BeamGrid::new(&l, &s);
        let st = SpeckleField::new(&g, 3, STATIC_KEY);
        let f1 = SpeckleField::new(&g, 3, frame_key(0.0));
        let f2 = SpeckleField::new(&g, 3, frame_key(0.04));
        let corr = |c: f32| {
            let a: Vec<f32> = (0..g.len())
                .map(|i| mixed_envelope(&st.data, &f1.data, i, c))
                .collect();
            let b: Vec<f32> = (0..g.len())
                .map(|i| mixed_envelope(&st.data, &f2.data, i, c))
                .collect();
            pearson(&a, &b)
        };
        assert!((corr(1.0) - 1.0).abs() < 1e-6);
        assert!(
            corr(0.0).abs() < 0.05,
            "blood speckle must decorrelate: {}",
            corr(0.0)
        );
        let mid = corr(0.8);
        assert!(mid > 0.2 && mid < 0.8, "partial coherence {mid}");
    }

    pub(crate) fn pearson(a: &[f32], b: &[f32]) -> f64 {
        let n = a.len() as f64;
        let ma = a.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
        let mb = b.iter().map(|&v| f64::from(v)).sum::<f64>() / n;
        let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
        for (&x, &y) in a.iter().zip(b) {
            let (dx, dy) = (f64::from(x) - ma, f64::from(y) - mb);
            sab += dx * dy;
            saa += dx * dx;
            sbb += dy * dy;
        }
        sab / (saa * sbb).sqrt()
    }
}
