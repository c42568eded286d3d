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

/// Which light tables a frame needs: one per light (in the plan's order), each scaled by that
/// light's path length, scalar or RGB, from the eye's τ or the TF's own light extinction.
#[derive(Debug, Clone)]
pub struct LightTables<I> {
    pub path_scales: I,
    /// Values per light-buffer cell: 1 (or 0: no light) scalar, 3 RGB.
    pub channels: usize,
    /// The light's extinction is the TF's own per channel ([`TfTable::light`]).
    pub own_extinction: bool,
}

/// The TF for one segment length: entry `j` is the scalar `s = j/(K − 1)`.
#[derive(Debug, Clone)]
pub struct SegmentTables {
    tf_version: u64,
    delta: u64,
    /// Path scales (bits) of the lights, channels, own extinction.
    lights_key: Vec<u64>,
    rgb: bool,
    own: bool,
    /// `[c (r, g, b), τ·Δ]`; `K + 1` entries (the last repeated) so the upper neighbour of any
    /// entry needs no clamp.
    eye: Vec<[f32; 4]>,
    /// Per light, `τ·Δ·path_scale`: the optical depth of the segment along the light; `K + 1`
    /// entries (scalar light buffers).
    light: Vec<Vec<f32>>,
    /// Per light, `[τ_r, τ_g, τ_b, 0]·Δ·path_scale`, `K + 1` rows (RGB light buffers).
    light_rgb: Vec<Vec<[f32; 4]>>,
}

impl SegmentTables {
    /// The tables of one scalar light of path scale `path_scale` (tests and tools).
    pub fn build(tf: &TfTable, tf_version: u64, delta: f64, path_scale: f64) -> SegmentTables {
        Self::build_for(
            tf,
            tf_version,
            delta,
            LightTables {
                path_scales: [path_scale].into_iter(),
                channels: 1,
                own_extinction: false,
            },
        )
    }

    /// The tables of a frame's lights.
    pub fn build_for(
        tf: &TfTable,
        tf_version: u64,
        delta: f64,
        spec: LightTables<impl Iterator<Item = f64>>,
    ) -> SegmentTables {
        let k = SEGMENT_TABLE_SIZE;
        let mut eye: Vec<[f32; 4]> = tf
            .entries
            .iter()
            .map(|e| [e[0] as f32, e[1] as f32, e[2] as f32, (e[3] * delta) as f32])
            .collect();
        debug_assert_eq!(eye.len(), k);
        eye.push(eye[k - 1]);
        let rgb = spec.channels == 3;
        let own = spec.own_extinction;
        let scales: Vec<f64> = spec.path_scales.collect();
        // The light's τ per channel at entry i.
        let tau = |i: usize| -> [f64; 3] {
            if own {
                tf.light_entry(i)
            } else {
                [tf.entries[i][3]; 3]
            }
        };
        let (mut light, mut light_rgb) = (Vec::new(), Vec::new());
        for &ps in &scales {
            if rgb {
                let mut t: Vec<[f32; 4]> = (0..k)
                    .map(|i| {
                        let l = tau(i);
                        let f = |v: f64| (v * delta * ps) as f32;
                        [f(l[0]), f(l[1]), f(l[2]), 0.0]
                    })
                    .collect();
                t.push(t[k - 1]);
                light_rgb.push(t);
            } else {
                let mut t: Vec<f32> = (0..k).map(|i| (tau(i)[0] * delta * ps) as f32).collect();
                t.push(t[k - 1]);
                light.push(t);
            }
        }
        SegmentTables {
            tf_version,
            delta: delta.to_bits(),
            lights_key: scales.iter().map(|s| s.to_bits()).collect(),
            rgb,
            own,
            eye,
            light,
            light_rgb,
        }
    }

    /// Whether these are the tables of `spec` for this TF and Δ (no allocation).
    pub fn is_for(
        &self,
        tf_version: u64,
        delta: f64,
        spec: &LightTables<impl Iterator<Item = f64> + Clone>,
    ) -> bool {
        self.tf_version == tf_version
            && self.delta == delta.to_bits()
            && self.rgb == (spec.channels == 3)
            && self.own == spec.own_extinction
            && spec
                .path_scales
                .clone()
                .map(f64::to_bits)
                .eq(self.lights_key.iter().copied())
    }

    /// The eye rows, `K + 1` of them (the SIMD kernels gather from it).
    pub fn eye_table(&self) -> &[[f32; 4]] {
        &self.eye
    }

    /// Light `l`'s optical depths, `K + 1` of them (scalar light buffers).
    pub fn light_table(&self, l: usize) -> &[f32] {
        &self.light[l]
    }

    /// Light `l`'s optical depths per channel, `K + 1` rows (RGB light buffers).
    pub fn light_table_rgb(&self, l: usize) -> &[[f32; 4]] {
        &self.light_rgb[l]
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

    /// Segment light transmittance `e^(−τΔ·path_scale)` of light table `table` at table
    /// coordinate `x`.
    #[inline(always)]
    pub fn light(table: &[f32], x: f32) -> f32 {
        let i = (x as usize).min(SEGMENT_TABLE_SIZE - 1);
        let f = x - i as f32;
        let (a, b) = (table[i], table[i + 1]);
        exp_neg(a + f * (b - a))
    }

    /// Segment light transmittance per channel of RGB light table `table` at `x`.
    #[inline(always)]
    pub fn light_rgb(table: &[[f32; 4]], x: f32) -> [f32; 3] {
        let i = (x as usize).min(SEGMENT_TABLE_SIZE - 1);
        let f = x - i as f32;
        let (a, b) = (table[i], table[i + 1]);
        std::array::from_fn(|c| exp_neg(a[c] + f * (b[c] - a[c])))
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
    bilinear(&t.data, t.size, xf, xb)
}

/// `∫τ` alone at `(x_f, x_b)`: [`preintegrated`]`(..)[3]` from the table's optical-depth plane.
#[inline(always)]
pub fn preintegrated_depth(t: &PreintegrationTable, xf: f32, xb: f32) -> f32 {
    let k = t.size;
    let (i, j, fx, fy) = bilinear_at(k, xf, xb);
    let d = &t.optical_depth;
    let (r0, r1) = (
        &d[j * k + i..j * k + i + 2],
        &d[(j + 1) * k + i..(j + 1) * k + i + 2],
    );
    let top = r0[0] + fx * (r0[1] - r0[0]);
    let bot = r1[0] + fx * (r1[1] - r1[0]);
    top + fy * (bot - top)
}

/// The light's optical depth per channel from the table's light plane (`[∫τ_r, ∫τ_g, ∫τ_b]`),
/// as [`PreintegrationTable::lookup_light`]; `∫τ` in every channel without one.
#[inline(always)]
pub fn preintegrated_light(t: &PreintegrationTable, xf: f32, xb: f32) -> [f32; 3] {
    match &t.light {
        Some(plane) => {
            let e = bilinear(plane, t.size, xf, xb);
            [e[0], e[1], e[2]]
        }
        None => [preintegrated_depth(t, xf, xb); 3],
    }
}

/// The lower corner `(i, j)` of table coordinates `(x_f, x_b)` (clamped to the table) and the
/// fractions towards the upper one.
#[inline(always)]
fn bilinear_at(k: usize, xf: f32, xb: f32) -> (usize, usize, f32, f32) {
    let top = (k - 1) as f32;
    let (x, y) = (xf.max(0.0).min(top), xb.max(0.0).min(top));
    let i = (x as usize).min(k - 2);
    let j = (y as usize).min(k - 2);
    (i, j, x - i as f32, y - j as f32)
}

#[inline(always)]
fn bilinear(data: &[[f32; 4]], k: usize, xf: f32, xb: f32) -> [f32; 4] {
    let (i, j, fx, fy) = bilinear_at(k, xf, xb);
    let r0 = &data[j * k + i..j * k + i + 2];
    let r1 = &data[(j + 1) * k + i..(j + 1) * k + i + 2];
    // Written out rather than `array::from_fn`, whose closure the compiler left out of line
    // in the pre-integrated loops.
    let at = |c: usize| {
        let top = r0[0][c] + fx * (r0[1][c] - r0[0][c]);
        let bot = r1[0][c] + fx * (r1[1][c] - r1[0][c]);
        top + fy * (bot - top)
    };
    [at(0), at(1), at(2), at(3)]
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
    fn the_optical_depth_plane_reads_as_the_full_table() {
        let tf = TfTable::new(&TransferFunction::preset("myocardium").unwrap());
        let t = PreintegrationTable::build(&tf, 1, 0.7);
        let top = (t.size - 1) as f32;
        // Inside, on the edges and clamped from outside the table.
        for i in 0..=600 {
            for j in 0..=60 {
                let xf = -3.0 + i as f32 * (top + 6.0) / 600.0;
                let xb = xf + (j as f32 - 30.0) * 0.37;
                let want = preintegrated(&t, xf, xb)[3];
                assert_eq!(
                    preintegrated_depth(&t, xf, xb).to_bits(),
                    want.to_bits(),
                    "{xf} {xb}"
                );
            }
        }
    }

    #[test]
    fn segment_tables_follow_the_exact_classification() {
        // The presets and an α_ref step (τ from 0 to 1e4 within one entry).
        let step = TransferFunction {
            name: "custom".into(),
            points: vec![
                crate::scene::ControlPoint::new(0.0, [0.9, 0.8, 0.7], 0.0),
                crate::scene::ControlPoint::new(0.5, [0.9, 0.8, 0.7], 0.0),
                crate::scene::ControlPoint::new(0.5, [0.9, 0.8, 0.7], 1.0),
                crate::scene::ControlPoint::new(1.0, [0.9, 0.8, 0.7], 1.0),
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
                    let l = SegmentTables::light(
                        t.light_table(0),
                        (s * (SEGMENT_TABLE_SIZE - 1) as f64) as f32,
                    );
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
