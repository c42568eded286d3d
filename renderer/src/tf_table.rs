//! The tabulated transfer function both paths sample: `K` entries at `s = i/(K−1)` holding linear
//! RGB colour and **extinction** `τ(s) = −ln(1 − α_ref(s))` (ILLUMINATION.md, "Classification"),
//! linearly interpolated. Tabulating τ rather than α makes the opacity of any segment length
//! exact (`α = 1 − exp(−τΔ)`) and keeps α_ref = 1 finite (τ clamped to [`TAU_MAX`]).

use crate::scene::TransferFunction;

/// Number of TF (and pre-integration) table entries per axis.
pub const TF_TABLE_SIZE: usize = 256;
/// Extinction used where α_ref = 1 (or rounds to it): α = 1 − e^(−1e4·Δ) is 1 for any Δ ≥ 0.01.
pub const TAU_MAX: f64 = 1e4;

/// Extinction of a 1-voxel segment with opacity `alpha`.
pub fn extinction(alpha: f64) -> f64 {
    if alpha >= 1.0 {
        return TAU_MAX;
    }
    (-(-alpha).ln_1p()).clamp(0.0, TAU_MAX)
}

/// Opacity of a segment with optical depth `od` (`-expm1` avoids the cancellation in 1 − e^−x).
#[inline]
pub fn opacity(od: f64) -> f64 {
    -(-od).exp_m1()
}

/// `[r, g, b, τ]` per entry, f64 for the CPU path and the pre-integration build.
#[derive(Debug, Clone, PartialEq)]
pub struct TfTable {
    pub entries: Vec<[f64; 4]>,
    /// True where an entry or one of its neighbours has τ > 0 (conservative occupancy).
    occupied_prefix: Vec<u32>,
}

impl TfTable {
    pub fn new(tf: &TransferFunction) -> TfTable {
        let k = TF_TABLE_SIZE;
        let entries: Vec<[f64; 4]> = (0..k)
            .map(|i| {
                let s = i as f32 / (k - 1) as f32;
                let (c, a) = tf.eval(s);
                [
                    f64::from(c[0]),
                    f64::from(c[1]),
                    f64::from(c[2]),
                    extinction(f64::from(a)),
                ]
            })
            .collect();
        let mut occupied_prefix = Vec::with_capacity(k + 1);
        occupied_prefix.push(0);
        let mut acc = 0;
        for e in &entries {
            acc += u32::from(e[3] > 0.0);
            occupied_prefix.push(acc);
        }
        TfTable {
            entries,
            occupied_prefix,
        }
    }

    /// Colour and τ at `s` (clamped to [0, 1]), linear between entries.
    #[inline]
    pub fn sample(&self, s: f64) -> [f64; 4] {
        let k = self.entries.len();
        let x = s.clamp(0.0, 1.0) * (k - 1) as f64;
        let i = (x.floor() as usize).min(k - 2);
        let f = x - i as f64;
        let (a, b) = (self.entries[i], self.entries[i + 1]);
        std::array::from_fn(|c| a[c] + f * (b[c] - a[c]))
    }

    /// Whether any scalar in `[lo, hi]` has τ > 0 (conservative: includes the bracketing entries).
    pub fn any_opaque(&self, lo: f64, hi: f64) -> bool {
        let k = self.entries.len();
        let i0 = (lo.clamp(0.0, 1.0) * (k - 1) as f64).floor() as usize;
        let i1 = ((hi.clamp(0.0, 1.0) * (k - 1) as f64).ceil() as usize).min(k - 1);
        self.occupied_prefix[i1 + 1] > self.occupied_prefix[i0]
    }

    /// Whether every entry is transparent.
    pub fn is_transparent(&self) -> bool {
        self.occupied_prefix[self.entries.len()] == 0
    }

    /// The table as f32 `[r, g, b, τ]` for the GPU (keep the layout in sync with `TfEntry` in
    /// the shaders: `array<vec4<f32>>`).
    pub fn to_f32(&self) -> Vec<[f32; 4]> {
        self.entries.iter().map(|e| e.map(|v| v as f32)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn extinction_limits() {
        assert_eq!(extinction(0.0), 0.0);
        assert_eq!(extinction(1.0), TAU_MAX);
        assert!((extinction(0.5) - std::f64::consts::LN_2).abs() < 1e-15);
        assert!((opacity(extinction(0.3)) - 0.3).abs() < 1e-15);
        assert!(opacity(TAU_MAX * 0.01) == 1.0);
    }

    #[test]
    fn occupancy_is_conservative() {
        let tf = TransferFunction::preset("sharp").unwrap();
        let t = TfTable::new(&tf);
        assert!(!t.any_opaque(0.0, 0.4));
        assert!(t.any_opaque(0.4, 0.6));
        assert!(t.any_opaque(0.9, 1.0));
        assert!(!t.is_transparent());
        assert!(TfTable::new(&TransferFunction::constant([1.0; 3], 0.0)).is_transparent());
    }
}
