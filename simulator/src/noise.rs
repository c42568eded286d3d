//! Counter-based randomness: every random number is a hash of (seed, position, key).
//!
//! A sequential RNG would make the output depend on the order in which voxels are visited, and
//! so on the number of rayon threads. Hashing the coordinates instead makes every value a pure
//! function of where it is, which is what makes `generate` byte-identical across thread counts.

/// SplitMix64 finaliser: a fast bijective mixer with full avalanche.
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Hash of three words; distinct inputs give independent-looking outputs.
#[inline]
pub fn hash3(seed: u64, a: u64, b: u64) -> u64 {
    mix64(seed ^ mix64(a ^ mix64(b)))
}

/// Uniform in `[0, 1)` from the top 24 bits of a hash.
#[inline]
pub fn unit_f32(h: u64) -> f32 {
    (h >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
}

/// Uniform in `[0, 1)` as f64 from the top 53 bits.
#[inline]
pub fn unit_f64(h: u64) -> f64 {
    (h >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// One complex sample with independent, zero-mean, unit-variance real and imaginary parts.
///
/// Each part is an Irwin–Hall sum of four uniform bytes (kurtosis 2.7 instead of 3). That alone
/// is not Gaussian, but every speckle value is a filtered sum of 75 such samples, which is
/// Gaussian to well within the tolerance of the Rayleigh test; it costs one hash instead of a
/// Box–Muller transform (two logarithms and a sine) per sample.
#[inline]
pub fn complex_normal(h: u64) -> [f32; 2] {
    // Sum of 4 bytes: mean 510, variance 4 * (256^2 - 1) / 12 = 21845.
    const MEAN: f32 = 510.0;
    const INV_STD: f32 = 0.006_765_9; // 1 / sqrt(21845)
    let b = h.to_le_bytes();
    let re = u32::from(b[0]) + u32::from(b[1]) + u32::from(b[2]) + u32::from(b[3]);
    let im = u32::from(b[4]) + u32::from(b[5]) + u32::from(b[6]) + u32::from(b[7]);
    [(re as f32 - MEAN) * INV_STD, (im as f32 - MEAN) * INV_STD]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn complex_normal_has_unit_variance_and_zero_mean() {
        let n = 200_000u64;
        let (mut s, mut s2) = (0.0f64, 0.0f64);
        for i in 0..n {
            let [re, im] = complex_normal(hash3(7, i, 0));
            s += f64::from(re) + f64::from(im);
            s2 += f64::from(re * re) + f64::from(im * im);
        }
        let mean = s / (2 * n) as f64;
        let var = s2 / (2 * n) as f64 - mean * mean;
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.01, "variance {var}");
    }

    #[test]
    fn unit_is_in_range_and_uniform() {
        let n = 100_000u64;
        let mean: f64 = (0..n).map(|i| f64::from(unit_f32(mix64(i)))).sum::<f64>() / n as f64;
        assert!((mean - 0.5).abs() < 0.005, "mean {mean}");
        assert!((0..n).all(|i| (0.0..1.0).contains(&unit_f64(mix64(i)))));
    }
}
