//! The tabulated transfer function both paths sample: `K` entries at `s = i/(K−1)` holding linear
//! RGB colour and **extinction** `τ(s) = −ln(1 − α_ref(s))` (ILLUMINATION.md, "Classification"),
//! linearly interpolated. Tabulating τ rather than α makes the opacity of any segment length
//! exact (`α = 1 − exp(−τΔ)`) and keeps α_ref = 1 finite (τ clamped to [`TAU_MAX`]).
//!
//! A TF with chromatic extinction also tabulates the light's extinction per channel,
//! `τ_c = k_c·τ` (clamped to [`TAU_MAX`]), interpolated the same way: where the eye sees
//! nothing (τ = 0) the light passes too, so the occupancy derived from τ covers the light.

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
    /// The light's extinction `[τ_r, τ_g, τ_b]` per entry, only where it differs from τ
    /// somewhere ([`TransferFunction::has_light_extinction`]).
    pub light: Option<Vec<[f64; 3]>>,
    /// Whether the light's extinction differs between channels ([`TransferFunction::is_chromatic`]).
    pub chromatic: bool,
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
        let light = tf.has_light_extinction().then(|| {
            entries
                .iter()
                .enumerate()
                .map(|(i, e)| {
                    let kk = tf.eval_extinction(i as f32 / (k - 1) as f32);
                    kk.map(|f| (f64::from(f) * e[3]).min(TAU_MAX))
                })
                .collect()
        });
        let mut occupied_prefix = Vec::with_capacity(k + 1);
        occupied_prefix.push(0);
        let mut acc = 0;
        for e in &entries {
            acc += u32::from(e[3] > 0.0);
            occupied_prefix.push(acc);
        }
        TfTable {
            entries,
            light,
            chromatic: tf.is_chromatic(),
            occupied_prefix,
        }
    }

    /// The light's extinction per channel at entry `i` (τ in every channel without chromatic
    /// extinction).
    #[inline]
    pub fn light_entry(&self, i: usize) -> [f64; 3] {
        match &self.light {
            Some(l) => l[i],
            None => [self.entries[i][3]; 3],
        }
    }

    /// The light's extinction per channel at `s`, linear between entries as [`Self::sample`].
    #[inline]
    pub fn sample_light(&self, s: f64) -> [f64; 3] {
        let (i, f) = self.coord(s);
        let (a, b) = (self.light_entry(i), self.light_entry(i + 1));
        std::array::from_fn(|c| a[c] + f * (b[c] - a[c]))
    }

    /// The largest extinction τ of the eye (entries are the maxima of the interpolation).
    pub fn max_tau(&self) -> f64 {
        self.entries.iter().map(|e| e[3]).fold(0.0, f64::max)
    }

    /// Colour and τ at `s` (clamped to [0, 1]), linear between entries.
    #[inline]
    pub fn sample(&self, s: f64) -> [f64; 4] {
        let (i, f) = self.coord(s);
        let (a, b) = (self.entries[i], self.entries[i + 1]);
        std::array::from_fn(|c| a[c] + f * (b[c] - a[c]))
    }

    /// The entry below `s` (clamped to [0, 1]) and the fraction towards the next one.
    #[inline]
    fn coord(&self, s: f64) -> (usize, f64) {
        let k = self.entries.len();
        let x = s.clamp(0.0, 1.0) * (k - 1) as f64;
        let i = (x as usize).min(k - 2);
        (i, x - i as f64)
    }

    /// Whether any scalar in `[lo, hi]` has τ > 0 (conservative: includes the bracketing entries).
    pub fn any_opaque(&self, lo: f64, hi: f64) -> bool {
        let k = self.entries.len();
        // Non-negative: truncation is the floor (and no call into libm on the hot paths).
        let i0 = (lo.clamp(0.0, 1.0) * (k - 1) as f64) as usize;
        let x1 = hi.clamp(0.0, 1.0) * (k - 1) as f64;
        let i1 = ((x1 as usize) + usize::from(((x1 as usize) as f64) < x1)).min(k - 1);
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

    /// The light's extinction as f32 `[τ_r, τ_g, τ_b, 0]` per entry (the GPU's second TF row).
    pub fn light_to_f32(&self) -> Vec<[f32; 4]> {
        (0..self.entries.len())
            .map(|i| {
                let l = self.light_entry(i);
                [l[0] as f32, l[1] as f32, l[2] as f32, 0.0]
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    const MAX_K: f32 = crate::scene::MAX_EXTINCTION;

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

    #[test]
    fn light_extinction_per_channel() {
        let grey = TfTable::new(&TransferFunction::preset("tissue").unwrap());
        assert!(grey.light.is_none() && !grey.chromatic);
        assert_eq!(grey.sample_light(0.7), [grey.sample(0.7)[3]; 3]);
        let skin = TfTable::new(&TransferFunction::preset("skin").unwrap());
        assert!(skin.chromatic);
        let e = skin.sample(0.7);
        let l = skin.sample_light(0.7);
        assert!(
            (l[2] - e[3]).abs() < 1e-12,
            "blue is the opacity's extinction"
        );
        let red = f64::from(0.35f32);
        assert!((l[0] - red * e[3]).abs() < 1e-12 && l[0] < l[1] && l[1] < l[2]);
        // Where the eye sees nothing the light passes.
        assert_eq!(skin.sample_light(0.1), [0.0; 3]);
        // Clamped to the finite maximum.
        let mut wall = TransferFunction::constant([1.0; 3], 1.0);
        wall.points[0].extinction = Some([MAX_K, MAX_K, 0.5]);
        let t = TfTable::new(&wall);
        assert_eq!(t.light_entry(0)[0], TAU_MAX);
        assert_eq!(t.light_entry(0)[2], 0.5 * TAU_MAX);
    }
}
