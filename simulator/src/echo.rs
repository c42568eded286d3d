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
//!
//! The frame field is the static field read at a time-dependent periodic offset
//! ([`FrameShift`]). The field is periodic (filtered with wrap-around) and its autocorrelation
//! is zero beyond the kernel's support (±4 beams, ±2 samples), so a copy shifted by at least
//! three range samples is an independent realisation with the same statistics, and two frames
//! are independent unless their random shifts land within the support of each other
//! (probability ≈ 405 / grid size). This costs a shifted read per sample instead of hashing
//! and filtering a fresh field every frame, which took a third of the generation time.

use crate::acoustic::BeamGrid;
use crate::noise::{complex_normal, hash3, mix64};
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

    /// Maps a squared echo amplitude (power) to a displayed value in `[0, 1]`: the same as
    /// [`EchoParams::compress`] of its square root.
    #[inline]
    pub fn compress_power(&self, power: f32, gain_lin: f32) -> f32 {
        match self.dynamic_range_db {
            Some(dr) => {
                // Also catches NaN: a non-finite power displays as black.
                if power.is_nan() || power <= f32::MIN_POSITIVE {
                    return 0.0;
                }
                // 10·log10(p) = 4.3429448·ln(p)
                let db = 4.342_944_8 * fast_ln(power) + self.gain_db;
                (1.0 + db / dr).clamp(0.0, 1.0)
            }
            None => (power.max(0.0).sqrt() * gain_lin).clamp(0.0, 1.0),
        }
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
    /// to unit variance per component. Layout: [`BeamGrid::index`], interleaved re/im.
    pub fn new(grid: &BeamGrid, seed: u64, key: u64) -> SpeckleField {
        let (n_r, n_az, n_el) = (grid.n_r, grid.n_az, grid.n_el);
        let row = 2 * n_az; // floats per (j, k) row of azimuth samples
        let plane = row * n_el; // floats per range sample
        let base = hash3(seed, key, 0x5BEC_4E1E);
        let mut a = vec![0.0f32; 2 * grid.len()];
        a.par_chunks_mut(plane).enumerate().for_each(|(k, out)| {
            let first = (k * n_az * n_el) as u64;
            for (n, c) in out.chunks_exact_mut(2).enumerate() {
                let [re, im] = complex_normal(mix64(base ^ (first + n as u64)));
                c[0] = re;
                c[1] = im;
            }
        });
        let mut b = vec![0.0f32; a.len()];
        // Azimuth pass: within each row, periodic.
        b.par_chunks_mut(row)
            .zip(a.par_chunks(row))
            .for_each(|(out, src)| {
                out.fill(0.0);
                for (t, &w) in LATERAL_KERNEL.iter().enumerate() {
                    add_rotated(out, src, w, 2 * ((t + n_az - 2) % n_az));
                }
            });
        // Elevation pass: rows j−2..j+2 of the same range plane.
        a.par_chunks_mut(plane)
            .zip(b.par_chunks(plane))
            .for_each(|(out, src)| {
                for (j, o) in out.chunks_exact_mut(row).enumerate() {
                    o.fill(0.0);
                    for (t, &w) in LATERAL_KERNEL.iter().enumerate() {
                        let jj = (j + n_el + t - 2) % n_el;
                        axpy(o, &src[jj * row..(jj + 1) * row], w);
                    }
                }
            });
        // Axial pass (planes k−1..k+1) and normalisation to unit variance.
        let sum_sq = |k: &[f32]| k.iter().map(|w| w * w).sum::<f32>();
        let scale = 1.0 / (sum_sq(&LATERAL_KERNEL).powi(2) * sum_sq(&AXIAL_KERNEL)).sqrt();
        b.par_chunks_mut(plane).enumerate().for_each(|(k, out)| {
            out.fill(0.0);
            for (t, &w) in AXIAL_KERNEL.iter().enumerate() {
                let kk = (k + n_r + t - 1) % n_r;
                axpy(out, &a[kk * plane..(kk + 1) * plane], w * scale);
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

/// Random periodic offset of the frame speckle field for one time (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameShift {
    pub di: usize,
    pub dj: usize,
    pub dk: usize,
}

impl FrameShift {
    /// The offset for time `t`: hashed from `frame_key(t)`; the range offset is in
    /// `[3, n_r − 3]`, beyond the axial support, so the frame field is independent of the
    /// static one (grids of fewer than 7 samples per beam use `n_r / 2`).
    pub fn for_time(grid: &BeamGrid, seed: u64, t_seconds: f64) -> FrameShift {
        let h = hash3(seed, frame_key(t_seconds), 0x5417);
        let dk = if grid.n_r >= 7 {
            3 + ((h >> 40) as usize) % (grid.n_r - 5)
        } else {
            grid.n_r / 2
        };
        FrameShift {
            di: (h as usize & 0xFFFF) % grid.n_az,
            dj: ((h >> 16) as usize & 0xFFFF) % grid.n_el,
            dk,
        }
    }

    /// Index of the frame-field sample that pairs with sample `(k, i, j)`.
    #[inline]
    pub fn index(&self, grid: &BeamGrid, k: usize, i: usize, j: usize) -> usize {
        grid.index(
            (k + self.dk) % grid.n_r,
            (i + self.di) % grid.n_az,
            (j + self.dj) % grid.n_el,
        )
    }
}

/// `out += w · src` (vectorises).
#[inline]
fn axpy(out: &mut [f32], src: &[f32], w: f32) {
    out.iter_mut().zip(src).for_each(|(o, s)| *o += w * s);
}

/// `out[n] += w · src[(n + shift) mod len]`, as two contiguous runs.
#[inline]
fn add_rotated(out: &mut [f32], src: &[f32], w: f32, shift: usize) {
    let len = out.len();
    let (head, tail) = out.split_at_mut(len - shift);
    axpy(head, &src[shift..], w);
    axpy(tail, &src[..shift], w);
}

/// Key of the frame speckle field for time `t`: a hash of the time's bits, so equal times give
/// equal speckle and any two distinct times give independent frame fields.
pub fn frame_key(t_seconds: f64) -> u64 {
    crate::noise::mix64(t_seconds.to_bits() ^ 0x0F0F_F0F0_1234_5678)
}

/// Squared speckle envelope (mean of the envelope 1) mixing static sample `idx` and frame
/// sample `fidx` with coherence `c`. Squared, so log compression needs no square root.
#[inline]
pub fn mixed_envelope_sq(stat: &[f32], frame: &[f32], idx: usize, fidx: usize, c: f32) -> f32 {
    let c = c.clamp(0.0, 1.0);
    let s = (1.0 - c * c).sqrt();
    let re = c * stat[2 * idx] + s * frame[2 * fidx];
    let im = c * stat[2 * idx + 1] + s * frame[2 * fidx + 1];
    (re * re + im * im) * (1.0 / (RAYLEIGH_MEAN * RAYLEIGH_MEAN))
}

/// Speckle envelope (mean 1) mixing static sample `idx` and frame sample `fidx`.
#[inline]
pub fn mixed_envelope(stat: &[f32], frame: &[f32], idx: usize, fidx: usize, c: f32) -> f32 {
    mixed_envelope_sq(stat, frame, idx, fidx, c).sqrt()
}

/// Natural logarithm to about 1e-6 absolute, without a libm call: exponent from the bits,
/// then `ln m = 2·atanh((m − 1)/(m + 1))` for the mantissa `m ∈ [√½, √2)`.
#[inline]
pub fn fast_ln(x: f32) -> f32 {
    let bits = x.to_bits();
    let mut e = ((bits >> 23) & 0xFF) as i32 - 127;
    let mut m = f32::from_bits((bits & 0x007F_FFFF) | 0x3F80_0000);
    if m > std::f32::consts::SQRT_2 {
        m *= 0.5;
        e += 1;
    }
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    let series = t * (2.0 + t2 * (2.0 / 3.0 + t2 * (2.0 / 5.0 + t2 * (2.0 / 7.0))));
    e as f32 * std::f32::consts::LN_2 + series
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
    fn fast_ln_matches_ln_and_compress_power_matches_compress() {
        let mut x = 1e-12f32;
        while x < 1e6 {
            assert!(
                (fast_ln(x) - x.ln()).abs() < 2e-6 * x.ln().abs().max(1.0),
                "{x}"
            );
            x *= 1.37;
        }
        let e = EchoParams::default();
        for a in [1e-4f32, 0.003, 0.05, 0.3, 1.0, 2.5] {
            assert!((e.compress_power(a * a, 1.0) - e.compress(a, 1.0)).abs() < 1e-5);
            let n = EchoParams::none();
            assert!((n.compress_power(a * a, 1.0) - n.compress(a, 1.0)).abs() < 1e-6);
        }
        assert_eq!(e.compress_power(0.0, 1.0), 0.0);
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
        let l = Layout::new([32, 32, 32], &s);
        let g = BeamGrid::new(&l, &s);
        let st = SpeckleField::new(&g, 3, STATIC_KEY);
        let env = |t: f64, c: f32| -> Vec<f32> {
            let sh = FrameShift::for_time(&g, 3, t);
            let mut v = Vec::with_capacity(g.len());
            for k in 0..g.n_r {
                for j in 0..g.n_el {
                    for i in 0..g.n_az {
                        let idx = g.index(k, i, j);
                        v.push(mixed_envelope(
                            &st.data,
                            &st.data,
                            idx,
                            sh.index(&g, k, i, j),
                            c,
                        ));
                    }
                }
            }
            v
        };
        let corr = |c: f32| pearson(&env(0.0, c), &env(0.04, c));
        assert!((corr(1.0) - 1.0).abs() < 1e-6);
        assert!(
            corr(0.0).abs() < 0.05,
            "blood speckle must decorrelate: {}",
            corr(0.0)
        );
        // The frame field is independent of the static one too.
        assert!(pearson(&env(0.0, 1.0), &env(0.0, 0.0)).abs() < 0.05);
        let mid = corr(0.8);
        assert!(mid > 0.2 && mid < 0.8, "partial coherence {mid}");
        // And it is Rayleigh on its own.
        let f = env(0.3, 0.0);
        let n = f.len() as f64;
        let m = f.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
        let sd = (f.iter().map(|&x| (f64::from(x) - m).powi(2)).sum::<f64>() / n).sqrt();
        assert!((sd / m / RAYLEIGH_STD_OVER_MEAN - 1.0).abs() < 0.05);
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
