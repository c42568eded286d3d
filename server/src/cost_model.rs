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

/// Cost-model prior `[a, b, c]`: the least-squares fit (relative errors) of the renderer's CPU
/// path on the 2-core CI VM, 2026-12-18: `tradeoff --scenes heart-sharp,heart-soft --methods
/// raycast,ics,scs --d-values 0.5,0.75,1,1.5,2,3,4 --n-values 0,1,2 --viewport 256 --volume 128
/// --viewpoints 4 --backend cpu`, 62 settings, with the slices each frame rendered. It predicts
/// those frames within 8.6 % (median; 20 % at the 90th percentile), where the prior before it
/// (from an older renderer) was 74 % off. Per million slice-pixels: 0.68 ms per slice,
/// 1.5 ms per light sample. The model re-fits itself within a few frames, so another machine
/// only changes the first frames; but what it says of the points a stream has not rendered
/// lately keeps this prior's shape (see [`CostModel`]).
pub const DEFAULT_COST_PRIOR: [f64; 3] = [0.006, 0.00068, 0.0015];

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

/// Online linear cost model fitted by recursive least squares with directional forgetting.
///
/// Exponential forgetting discounts everything the model knows at every frame, also what the
/// frames it sees say nothing about: held at one point, those directions of `[a, b, c]` are
/// free to wander with the noise, and the predictions for the other points with them (in a slow
/// spell a held point's time went into `a` alone, and 4× the slices came out cheaper). Here a
/// frame forgets only the information along its own regressors, where it brings new
/// information: what the earlier points and the prior said about the rest is kept until a
/// frame there says otherwise (Kulhavý's directional forgetting, in information form: 3×3).
/// And more work is never cheaper: `a, b, c` are kept non-negative.
#[derive(Debug, Clone, Serialize)]
pub struct CostModel {
    /// `[a (s), b (s per million slice-pixels), c (s per million light samples)]`, each ≥ 0.
    pub theta: [f64; 3],
    /// Information matrix (inverse covariance) of `theta`.
    info: [[f64; 3]; 3],
    lambda: f64,
    pub updates: u64,
}

/// Inverse of a symmetric positive-definite 3×3 matrix (adjugate over determinant); `None`
/// when it is singular.
fn inverse3(m: &[[f64; 3]; 3]) -> Option<[[f64; 3]; 3]> {
    let c = |r: usize, k: usize| {
        let (r1, r2) = ((r + 1) % 3, (r + 2) % 3);
        let (k1, k2) = ((k + 1) % 3, (k + 2) % 3);
        m[r1][k1] * m[r2][k2] - m[r1][k2] * m[r2][k1]
    };
    let det = m[0][0] * c(0, 0) + m[0][1] * c(0, 1) + m[0][2] * c(0, 2);
    if !(det.is_finite() && det.abs() > f64::MIN_POSITIVE) {
        return None;
    }
    // The inverse is the transposed cofactor matrix over the determinant.
    Some(std::array::from_fn(|i| {
        std::array::from_fn(|j| c(j, i) / det)
    }))
}

/// The non-negative `θ` nearest to `free` in the metric of the information `info`: the
/// estimate the frames and the prior support best among those where more work never costs less.
/// Eight active sets of three bounds, each an equality-constrained least-squares step.
fn project_non_negative(free: [f64; 3], info: &[[f64; 3]; 3]) -> [f64; 3] {
    if free.iter().all(|&v| v >= 0.0) {
        return free;
    }
    let mut best: Option<(f64, [f64; 3])> = None;
    for mask in 1u8..8 {
        // Bounds in `mask` are active (held at 0); the others move to make up for them:
        // d_F = −R_FF⁻¹·R_FA·d_A with d = θ − free.
        let active = |i: usize| mask & (1 << i) != 0;
        let fixed: Vec<usize> = (0..3).filter(|&i| active(i)).collect();
        let moving: Vec<usize> = (0..3).filter(|&i| !active(i)).collect();
        let mut d = [0.0; 3];
        for &i in &fixed {
            d[i] = -free[i];
        }
        let rhs: Vec<f64> = moving
            .iter()
            .map(|&i| -fixed.iter().map(|&j| info[i][j] * d[j]).sum::<f64>())
            .collect();
        match moving.len() {
            0 => {}
            1 => {
                let i = moving[0];
                if info[i][i] <= 0.0 {
                    continue;
                }
                d[i] = rhs[0] / info[i][i];
            }
            _ => {
                let (i, j) = (moving[0], moving[1]);
                let det = info[i][i] * info[j][j] - info[i][j] * info[j][i];
                if det.abs() <= f64::MIN_POSITIVE {
                    continue;
                }
                d[i] = (info[j][j] * rhs[0] - info[i][j] * rhs[1]) / det;
                d[j] = (info[i][i] * rhs[1] - info[j][i] * rhs[0]) / det;
            }
        }
        let theta: [f64; 3] = std::array::from_fn(|i| if active(i) { 0.0 } else { free[i] + d[i] });
        if theta.iter().any(|&v| v < 0.0 || !v.is_finite()) {
            continue;
        }
        let cost: f64 = (0..3)
            .map(|i| (0..3).map(|j| d[i] * info[i][j] * d[j]).sum::<f64>())
            .sum();
        if best.is_none_or(|(c, _)| cost < c) {
            best = Some((cost, theta));
        }
    }
    best.map_or(free.map(|v| v.max(0.0)), |(_, t)| t)
}

impl CostModel {
    /// `prior` is the starting guess; its standard deviation is twice its own size, in units
    /// of [`COST_NOISE_S`] (the information is relative to the measurement noise), so a few
    /// frames outweigh it.
    pub fn new(prior: [f64; 3], forgetting: f64) -> Self {
        let mut info = [[0.0; 3]; 3];
        for (i, row) in info.iter_mut().enumerate() {
            let s = (2.0 * prior[i]).abs().max(1e-4) / COST_NOISE_S;
            row[i] = 1.0 / (s * s);
        }
        CostModel {
            theta: prior.map(|v| v.max(0.0)),
            info,
            lambda: forgetting.clamp(0.5, 1.0),
            updates: 0,
        }
    }

    /// Predicted frame time (seconds) for the regressors `phi`.
    pub fn predict(&self, phi: &[f64; 3]) -> f64 {
        let t: f64 = (0..3).map(|i| self.theta[i] * phi[i]).sum();
        t.max(1e-6)
    }

    /// One update with the measured frame time `y` (seconds).
    pub fn update(&mut self, phi: &[f64; 3], y: f64) {
        if !(y.is_finite() && y >= 0.0 && phi.iter().all(|v| v.is_finite())) {
            return;
        }
        let r_phi: [f64; 3] =
            std::array::from_fn(|i| (0..3).map(|j| self.info[i][j] * phi[j]).sum());
        let s: f64 = (0..3).map(|i| phi[i] * r_phi[i]).sum();
        let mut info = self.info;
        if s.is_finite() && s > 0.0 {
            // Forget only along φ: vᵀ·R·v is kept for every v with vᵀ·R·φ = 0.
            let f = (1.0 - self.lambda) / s;
            for (i, row) in info.iter_mut().enumerate() {
                for (j, v) in row.iter_mut().enumerate() {
                    *v -= f * r_phi[i] * r_phi[j];
                }
            }
        }
        for (i, row) in info.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().enumerate() {
                *v += phi[i] * phi[j];
            }
        }
        let Some(cov) = inverse3(&info) else {
            return;
        };
        let err = y - (0..3).map(|i| self.theta[i] * phi[i]).sum::<f64>();
        let gain: [f64; 3] = std::array::from_fn(|i| (0..3).map(|j| cov[i][j] * phi[j]).sum());
        let free: [f64; 3] = std::array::from_fn(|i| self.theta[i] + gain[i] * err);
        let theta = project_non_negative(free, &info);
        if theta.iter().all(|v| v.is_finite()) {
            self.theta = theta;
            self.info = info;
            self.updates += 1;
        }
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
    fn projection_keeps_what_the_information_is_sure_of() {
        // Sure of a + b (the frames' direction), unsure of each alone: a negative b is made
        // up for by a, keeping a + b.
        let info = [[100.0, 99.0, 0.0], [99.0, 100.0, 0.0], [0.0, 0.0, 1.0]];
        let t = project_non_negative([3.0, -1.0, 0.5], &info);
        assert_eq!(t[1], 0.0);
        assert!((t[0] + t[1] - 2.0).abs() < 0.05, "{t:?}");
        assert_eq!(t[2], 0.5);
        // Already non-negative: unchanged.
        assert_eq!(
            project_non_negative([1.0, 0.0, 2.0], &info),
            [1.0, 0.0, 2.0]
        );
        // Everything negative: all bounds active.
        assert_eq!(project_non_negative([-1.0, -1.0, -1.0], &info), [0.0; 3]);
    }

    #[test]
    fn inverse3_inverts_and_refuses_singular_matrices() {
        let m = [[4.0, 1.0, 0.5], [1.0, 3.0, 0.25], [0.5, 0.25, 2.0]];
        let inv = inverse3(&m).unwrap();
        for (i, row) in m.iter().enumerate() {
            for j in 0..3 {
                let v: f64 = row.iter().zip(&inv).map(|(a, r)| a * r[j]).sum();
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((v - want).abs() < 1e-12, "{i},{j}: {v}");
            }
        }
        assert!(inverse3(&[[1.0, 2.0, 3.0], [2.0, 4.0, 6.0], [1.0, 0.0, 1.0]]).is_none());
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

    /// A long run that moves between four points, each held 150 frames (where the model sees
    /// one direction of its three only), from a prior whose split of the time is wrong, through
    /// a slow spell that slows every frame by a third and back, with ±5 % noise. What it
    /// predicts for other points stays sensible: never cheaper with more slices or more light
    /// samples, and within a third of the truth for 4× the slices. (Exponential forgetting put
    /// the whole spell into `a` and predicted 4× the slices cheaper.)
    #[test]
    fn held_at_few_points_the_model_stays_sensible_elsewhere() {
        let truth = [0.006, 0.0007, 0.0015];
        let at = |slices: f64, k: f64| {
            let sp = slices * 65536.0 * 1e-6;
            [1.0, sp, sp * k]
        };
        let true_t = |phi: &[f64; 3]| (0..3).map(|i| truth[i] * phi[i]).sum::<f64>();
        let mut m = CostModel::new([0.001, 0.0013, 0.0037], 0.85);
        let mut x = 11u64;
        for frame in 0..3000 {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let noise = ((x >> 33) as f64 / (1u64 << 31) as f64 - 1.0) * 0.05;
            let spell = if (1000..1400).contains(&frame) {
                1.33
            } else {
                1.0
            };
            // The controller moves between four points, 150 frames at each.
            let held = match (frame / 150) % 4 {
                0 => at(200.0, 1.0),
                1 => at(100.0, 2.0),
                2 => at(150.0, 1.0),
                _ => at(50.0, 3.0),
            };
            m.update(&held, true_t(&held) * spell * (1.0 + noise));
            if frame % 50 == 49 {
                // More slices, more light samples: never predicted cheaper.
                for (s0, k0, s1, k1) in [
                    (150.0, 1.0, 600.0, 1.0),
                    (75.0, 1.0, 75.0, 3.0),
                    (38.0, 1.0, 150.0, 1.0),
                    (75.0, 3.0, 150.0, 3.0),
                    (75.0, 0.0, 75.0, 1.0),
                ] {
                    let (p0, p1) = (m.predict(&at(s0, k0)), m.predict(&at(s1, k1)));
                    assert!(
                        p1 >= p0,
                        "frame {frame}: {s1} slices × {k1} predicted {p1} < {s0} × {k0} {p0}; θ {:?}",
                        m.theta
                    );
                }
            }
        }
        for (slices, k) in [(600.0, 1.0), (75.0, 3.0), (38.0, 1.0)] {
            let phi = at(slices, k);
            let e = (m.predict(&phi) - true_t(&phi)).abs() / true_t(&phi);
            assert!(
                e < 0.33,
                "{slices} slices × {k}: predicted {:.1} ms, truth {:.1} ms; θ {:?}",
                m.predict(&phi) * 1e3,
                true_t(&phi) * 1e3,
                m.theta
            );
        }
    }
}
