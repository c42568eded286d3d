//! The online cost model: what a frame with given settings will take on this machine.
//!
//! `t ≈ a + b·S·P + c·S·P·k`, where `S` is the number of slices the frame renders, `P` the pixel
//! count and `k` the method's light-sample factor (SCS: `n + 1` tissue samples per slab; ICS: 1;
//! ray casting: 0). `a, b, c` are fitted by recursive least squares with forgetting on every
//! frame actually rendered, with the slice count the renderer reports for it
//! (`renderer::FrameStats::slices`: empty-space skipping and the crop box make it smaller than
//! the volume's depth over `d`).

use serde::Serialize;

use crate::scene::Settings;

/// Typical frame-time noise (scheduling, caches) the cost model assumes: 1 ms.
pub const COST_NOISE_S: f64 = 1e-3;

/// Cost-model prior `[a, b, c]`, from the renderer's CPU path on the 2-core CI VM (`cargo bench
/// -p renderer --bench render`, 128³ heart at 256², 123 slices, 8.1 M slice-pixels): the unshaded
/// ray caster took 10.8 ms (b ≈ 1.3 ms per million slice-pixels), ICS at d = 1 40 ms and SCS with
/// n = 2 93 ms (c ≈ 3.7 ms per million light samples). The model re-fits itself within a few
/// frames, so another machine only changes the first frames.
pub const DEFAULT_COST_PRIOR: [f64; 3] = [0.001, 0.0013, 0.0037];

/// Light-sample work factor of a method per slice and pixel (see the module comment).
fn light_factor(s: &Settings) -> f64 {
    let base = if s.method.is_slice_based() {
        f64::from(s.method.effective_subsamples(s.subsamples) + 1)
    } else {
        0.0
    };
    // Pre-integration adds a table lookup per sample and light sample.
    if s.method.is_preintegrated() {
        base + 0.25
    } else {
        base
    }
}

/// Slices of a frame through the whole volume: its diagonal over `d` (what the model assumes
/// before the renderer has said how many a frame really takes).
pub fn diagonal_slices(dims: [u32; 3], d: f32) -> f64 {
    let diag = dims
        .iter()
        .map(|&x| f64::from(x) * f64::from(x))
        .sum::<f64>()
        .sqrt();
    (diag / f64::from(d.max(1e-3))).ceil().max(1.0)
}

/// The cost model's regressors `[1, S·P, S·P·k]`, slice-pixels in millions.
pub fn cost_features(s: &Settings, slices: f64, pixels: u64) -> [f64; 3] {
    let sp = slices.max(1.0) * pixels as f64 * 1e-6;
    [1.0, sp, sp * light_factor(s)]
}

/// Online linear cost model fitted by recursive least squares with exponential forgetting.
///
/// The covariance is capped at its prior size so that a long run at one operating point (no
/// excitation in the other directions) cannot wind it up.
#[derive(Debug, Clone, Serialize)]
pub struct CostModel {
    /// `[a (s), b (s per million slice-pixels), c (s per million light samples)]`. Not
    /// constrained to be positive (that would bias the least-squares fit); predictions are.
    pub theta: [f64; 3],
    p: [[f64; 3]; 3],
    p_trace_cap: f64,
    lambda: f64,
    pub updates: u64,
}

impl CostModel {
    /// `prior` is the starting guess; its standard deviation is twice its own size, in units
    /// of [`COST_NOISE_S`] (RLS's covariance is relative to the measurement noise), so a few
    /// frames outweigh it.
    pub fn new(prior: [f64; 3], forgetting: f64) -> Self {
        let mut p = [[0.0; 3]; 3];
        for (i, row) in p.iter_mut().enumerate() {
            let s = (2.0 * prior[i]).abs().max(1e-4) / COST_NOISE_S;
            row[i] = s * s;
        }
        let p_trace_cap = p[0][0] + p[1][1] + p[2][2];
        CostModel {
            theta: prior,
            p,
            p_trace_cap,
            lambda: forgetting.clamp(0.5, 1.0),
            updates: 0,
        }
    }

    /// Predicted frame time (seconds) for the regressors `phi`.
    pub fn predict(&self, phi: &[f64; 3]) -> f64 {
        let t: f64 = (0..3).map(|i| self.theta[i] * phi[i]).sum();
        t.max(1e-6)
    }

    /// One RLS step with the measured frame time `y` (seconds).
    pub fn update(&mut self, phi: &[f64; 3], y: f64) {
        if !(y.is_finite() && y >= 0.0) {
            return;
        }
        let p_phi: [f64; 3] = std::array::from_fn(|i| (0..3).map(|j| self.p[i][j] * phi[j]).sum());
        let denom = self.lambda + (0..3).map(|i| phi[i] * p_phi[i]).sum::<f64>();
        if !(denom.is_finite() && denom > 0.0) {
            return;
        }
        let k: [f64; 3] = std::array::from_fn(|i| p_phi[i] / denom);
        let err = y - (0..3).map(|i| self.theta[i] * phi[i]).sum::<f64>();
        for (t, ki) in self.theta.iter_mut().zip(&k) {
            *t += ki * err;
        }
        // P = (P − k·(Pφ)ᵀ) / λ   (P symmetric, so φᵀP = (Pφ)ᵀ)
        for (row, ki) in self.p.iter_mut().zip(&k) {
            for (pij, pj) in row.iter_mut().zip(&p_phi) {
                *pij = (*pij - ki * pj) / self.lambda;
            }
        }
        let tr = self.p[0][0] + self.p[1][1] + self.p[2][2];
        if tr > self.p_trace_cap {
            let s = self.p_trace_cap / tr;
            self.p.iter_mut().flatten().for_each(|v| *v *= s);
        }
        self.updates += 1;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use renderer::Method;

    #[test]
    fn rls_learns_the_true_constants() {
        let truth = [0.004, 0.0016, 0.0012];
        let mut m = CostModel::new([0.01, 0.01, 0.01], 0.95);
        let settings: Vec<Settings> = [0.25f32, 0.5, 1.0, 2.0, 4.0]
            .iter()
            .flat_map(|&d| {
                [(Method::Ics, 0), (Method::Scs, 2), (Method::PiScs, 1)].map(|(method, n)| {
                    Settings {
                        method,
                        slice_distance: d,
                        subsamples: n,
                    }
                })
            })
            .collect();
        let features =
            |s: &Settings| cost_features(s, diagonal_slices([64; 3], s.slice_distance), 128 * 128);
        // Deterministic ±2 % noise.
        let mut x = 7u64;
        for k in 0..200 {
            let s = &settings[k % settings.len()];
            let phi = features(s);
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let noise = ((x >> 33) as f64 / (1u64 << 31) as f64 - 1.0) * 0.02;
            let y: f64 = (0..3).map(|i| truth[i] * phi[i]).sum::<f64>() * (1.0 + noise);
            m.update(&phi, y);
        }
        for s in &settings {
            let phi = features(s);
            let t: f64 = (0..3).map(|i| truth[i] * phi[i]).sum();
            let e = (m.predict(&phi) - t).abs() / t;
            assert!(e < 0.05, "{s}: relative prediction error {e}");
        }
    }

    #[test]
    fn light_factor_counts_tissue_samples_per_slab() {
        let s = |method, subsamples| Settings {
            method,
            slice_distance: 1.0,
            subsamples,
        };
        let k = |s: Settings| cost_features(&s, 1e6, 1)[2];
        assert_eq!(k(s(Method::Raycast, 3)), 0.0);
        assert_eq!(k(s(Method::Ics, 3)), 1.0);
        assert_eq!(k(s(Method::Scs, 2)), 3.0);
        assert_eq!(k(s(Method::PiScs, 2)), 3.25);
        assert_eq!(diagonal_slices([3, 4, 12], 1.0), 13.0);
    }
}
