//! The tables the CPU path classifies with: the TF's colour and optical depth per segment of
//! the current length Δ (and the light path's), rebuilt only when the TF, Δ or the light path
//! changes, and an inlined `e^−x` that turns optical depth into opacity and transmittance.
//!
//! The tables hold optical depth, not opacity: the reference interpolates τ linearly between
//! TF entries and then takes `1 − e^(−τΔ)`, and so does this path (exact to f32 rounding). A
//! table of `1 − e^(−τΔ)` interpolated linearly is not: next to a steep TF (an α_ref step, τ
//! from 0 to 1e4 in one entry) its error reaches 0.47 in α at d = 0.01, however fine the table.

use crate::preintegration::PreintegrationTable;
use crate::tf_table::{TF_TABLE_SIZE, TfTable};

/// Entries of a segment table: one per TF-table entry (τ is linear between them, so
/// interpolating the table is exactly the reference's interpolation).
pub const SEGMENT_TABLE_SIZE: usize = TF_TABLE_SIZE;

/// The TF for one segment length: entry `j` is the scalar `s = j/(K − 1)`.
#[derive(Debug, Clone)]
pub struct SegmentTables {
    key: (u64, u64, u64),
    /// `[c (r, g, b), τ·Δ]`; `K + 1` entries (the last repeated) so the upper neighbour of any
    /// entry needs no clamp.
    eye: Vec<[f32; 4]>,
    /// `τ·Δ·path_scale`: the optical depth of the segment along the light; `K + 1` entries.
    light: Vec<f32>,
}

impl SegmentTables {
    pub fn build(tf: &TfTable, tf_version: u64, delta: f64, path_scale: f64) -> SegmentTables {
        let k = SEGMENT_TABLE_SIZE;
        let mut eye: Vec<[f32; 4]> = tf
            .entries
            .iter()
            .map(|e| [e[0] as f32, e[1] as f32, e[2] as f32, (e[3] * delta) as f32])
            .collect();
        let mut light: Vec<f32> = tf
            .entries
            .iter()
            .map(|e| (e[3] * delta * path_scale) as f32)
            .collect();
        debug_assert_eq!(eye.len(), k);
        eye.push(eye[k - 1]);
        light.push(light[k - 1]);
        SegmentTables {
            key: Self::key(tf_version, delta, path_scale),
            eye,
            light,
        }
    }

    fn key(tf_version: u64, delta: f64, path_scale: f64) -> (u64, u64, u64) {
        (tf_version, delta.to_bits(), path_scale.to_bits())
    }

    pub fn is_for(&self, tf_version: u64, delta: f64, path_scale: f64) -> bool {
        self.key == Self::key(tf_version, delta, path_scale)
    }

    /// The eye rows, `K + 1` of them (the SIMD kernels gather from it).
    pub fn eye_table(&self) -> &[[f32; 4]] {
        &self.eye
    }

    /// The light optical depths, `K + 1` of them.
    pub fn light_table(&self) -> &[f32] {
        &self.light
    }

    /// `[c·α, α]` with `α = 1 − e^(−τΔ)` at table coordinate `x = s·(K − 1)`, `x ≥ 0`.
    #[inline(always)]
    pub fn eye(&self, x: f32) -> [f32; 4] {
        let i = (x as usize).min(SEGMENT_TABLE_SIZE - 1);
        let f = x - i as f32;
        let (a, b) = (self.eye[i], self.eye[i + 1]);
        let alpha = 1.0 - exp_neg(a[3] + f * (b[3] - a[3]));
        [
            (a[0] + f * (b[0] - a[0])) * alpha,
            (a[1] + f * (b[1] - a[1])) * alpha,
            (a[2] + f * (b[2] - a[2])) * alpha,
            alpha,
        ]
    }

    /// Segment light transmittance `e^(−τΔ·path_scale)` at table coordinate `x`.
    #[inline(always)]
    pub fn light(&self, x: f32) -> f32 {
        let i = (x as usize).min(SEGMENT_TABLE_SIZE - 1);
        let f = x - i as f32;
        let (a, b) = (self.light[i], self.light[i + 1]);
        exp_neg(a + f * (b - a))
    }
}

/// `e^(−x)` for `x ≥ 0` (about 1e-38 for large `x`), absolute error below 2e-7:
/// `2^(−x·log₂e)` split into an exponent and a degree-6 polynomial for `2^f`, `f ∈ [−½, ½]`.
/// Inlined and branch-free, unlike the C library's `expf`.
#[inline(always)]
pub fn exp_neg(x: f32) -> f32 {
    let y = (-x * std::f32::consts::LOG2_E).max(-126.0);
    // y + 128.5 > 0: truncation is the floor (no call to libm's floorf).
    let n = ((y + 128.5) as i32 - 128) as f32;
    let f = y - n;
    // Taylor coefficients of 2^f = e^(f ln 2), Horner form (remainder < 1.2e-7 on [−½, ½]).
    let p = 1.0
        + f * (std::f32::consts::LN_2
            + f * (0.240_226_5
                + f * (0.055_504_11
                    + f * (0.009_618_129 + f * (0.001_333_355 + f * 0.000_154_035_3)))));
    f32::from_bits((((n as i32) + 127) as u32) << 23) * p
}

/// Bilinear lookup of the pre-integration table at table coordinates `(x_f, x_b)` (each
/// `s·(K − 1)`, clamped): `[c (r, g, b), ∫τ]`, as [`PreintegrationTable::lookup`] does in f64.
#[inline(always)]
pub fn preintegrated(t: &PreintegrationTable, xf: f32, xb: f32) -> [f32; 4] {
    let k = t.size;
    let top = (k - 1) as f32;
    let (x, y) = (xf.max(0.0).min(top), xb.max(0.0).min(top));
    let i = (x as usize).min(k - 2);
    let j = (y as usize).min(k - 2);
    let (fx, fy) = (x - i as f32, y - j as f32);
    let r0 = &t.data[j * k + i..j * k + i + 2];
    let r1 = &t.data[(j + 1) * k + i..(j + 1) * k + i + 2];
    std::array::from_fn(|c| {
        let top = r0[0][c] + fx * (r0[1][c] - r0[0][c]);
        let bot = r1[0][c] + fx * (r1[1][c] - r1[0][c]);
        top + fy * (bot - top)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::TransferFunction;
    use crate::tf_table::opacity;

    #[test]
    fn exp_neg_is_accurate() {
        // Absolute error is what opacities and transmittances see; the relative error grows
        // with x only through the f32 rounding of x·log₂e.
        let (mut abs, mut rel) = (0.0f64, 0.0f64);
        for i in 0..400_000 {
            let x = i as f32 * 1e-4;
            let want = (-f64::from(x)).exp();
            let got = f64::from(exp_neg(x));
            abs = abs.max((got - want).abs());
            rel = rel.max((got - want).abs() / want / f64::from(x.max(1.0)));
        }
        assert!(abs < 2e-7, "absolute error {abs}");
        assert!(rel < 3e-7, "relative error per unit of x {rel}");
        assert_eq!(exp_neg(0.0), 1.0);
        assert!(exp_neg(1e4) < 1e-37);
        assert!(exp_neg(f32::INFINITY) < 1e-37);
    }

    #[test]
    fn segment_tables_follow_the_exact_classification() {
        // The presets and an α_ref step (τ from 0 to 1e4 within one entry).
        let step = TransferFunction {
            name: "custom".into(),
            points: vec![
                crate::scene::ControlPoint {
                    s: 0.0,
                    color: [0.9, 0.8, 0.7],
                    alpha: 0.0,
                },
                crate::scene::ControlPoint {
                    s: 0.5,
                    color: [0.9, 0.8, 0.7],
                    alpha: 0.0,
                },
                crate::scene::ControlPoint {
                    s: 0.5,
                    color: [0.9, 0.8, 0.7],
                    alpha: 1.0,
                },
                crate::scene::ControlPoint {
                    s: 1.0,
                    color: [0.9, 0.8, 0.7],
                    alpha: 1.0,
                },
            ],
        };
        let tfs = TransferFunction::PRESETS
            .iter()
            .map(|p| TransferFunction::preset(p).unwrap())
            .chain([step]);
        for tf in tfs {
            let preset = tf.name.clone();
            let tf = TfTable::new(&tf);
            for delta in [0.01, 0.25, 1.0, 2.0, 8.0] {
                let t = SegmentTables::build(&tf, 1, delta, 1.3);
                let mut worst = 0.0f64;
                for i in 0..=20_000 {
                    let s = f64::from(i) / 20_000.0;
                    let e = tf.sample(s);
                    let a = opacity(e[3] * delta);
                    let got = t.eye((s * (SEGMENT_TABLE_SIZE - 1) as f64) as f32);
                    worst = worst.max((f64::from(got[3]) - a).abs());
                    worst = worst.max((f64::from(got[0]) - e[0] * a).abs());
                    let l = t.light((s * (SEGMENT_TABLE_SIZE - 1) as f64) as f32);
                    worst = worst.max((f64::from(l) - (-e[3] * delta * 1.3).exp()).abs());
                }
                // On the step, τΔ rises by 2.5e4 per unit of s at Δ = 0.01: the f32 rounding of
                // the table coordinate alone moves α by up to 1e-3 there.
                let bound = if preset == "custom" { 1e-3 } else { 1e-5 };
                assert!(worst < bound, "{preset} Δ={delta}: {worst}");
            }
        }
    }
}
