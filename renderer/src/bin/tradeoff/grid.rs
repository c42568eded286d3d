//! The study's parameter space: which (method, d, n, fidelity) settings are measured, from which
//! viewpoints, and the named presets (`tiny` for CI, `standard` for the committed run, `full`
//! for a machine with time to spare).
//!
//! The grid follows the paper's Figure 4: `d` in steps of 0.25 voxel and `n = 0..5`, so that the
//! tissue step `d/(n+1)` is the same along diagonals (0.5/1 = 0.75/2 = 1.0/3 = 1.5/5 = 0.25).
//! SCS with `n = 0` is ICS (the renderer shares the code path), so the `n = 0` column of the SCS
//! family is the ICS / PI-ICS row, not a separate measurement.

use renderer::{Camera, Fidelity, Method};

/// One measured setting.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setting {
    pub method: Method,
    pub d: f32,
    /// Extra tissue subsamples per slab (the renderer's `Scene::subsamples`; 0 for non-SCS).
    pub n: u32,
    pub fidelity: Fidelity,
}

impl Setting {
    pub fn new(method: Method, d: f32, n: u32, fidelity: Fidelity) -> Setting {
        Setting {
            method,
            d,
            n: method.effective_subsamples(n),
            fidelity: if method.is_slice_based() {
                fidelity
            } else {
                // Ray casting has no light propagation: the fidelity switch does not apply.
                Fidelity::Default
            },
        }
    }

    /// Tissue sampling distance `d/(n+1)`.
    pub fn tissue_step(&self) -> f32 {
        self.d / (self.n + 1) as f32
    }

    pub fn same(&self, other: &Setting) -> bool {
        self.method == other.method
            && (self.d - other.d).abs() < 1e-6
            && self.n == other.n
            && self.fidelity == other.fidelity
    }
}

/// The paper's reference: ICS at d = 0.25 (the paper used 0.33), `paper` mode.
pub const PAPER_REFERENCE_D: f32 = 0.25;

pub fn paper_reference() -> Setting {
    Setting::new(Method::Ics, PAPER_REFERENCE_D, 0, Fidelity::Paper)
}

/// Whether `s` is a converged-reference setting (default mode, n = 0, d = `d_ref`): measured
/// against itself, so it is left out of thresholds, fronts and the frontier.
pub fn is_reference(s: &Setting, d_ref: f32) -> bool {
    (s.d - d_ref).abs() < 1e-6 && s.n == 0 && s.fidelity == Fidelity::Default
}

/// Axes of the grid.
#[derive(Debug, Clone, PartialEq)]
pub struct GridSpec {
    pub methods: Vec<Method>,
    pub d_values: Vec<f32>,
    pub n_values: Vec<u32>,
    pub fidelities: Vec<Fidelity>,
    /// Smallest d measured with subsamples (SCS, PI-SCS): below it the tissue step
    /// d/(n+1) is already finer than the converged reference needs, and the cost is highest.
    pub subsample_min_d: f32,
    /// Largest n of SCS measured in `paper` mode (the paper's Table 1 went to n = 3).
    pub paper_n_max: u32,
    /// Largest n of PI-SCS measured in `paper` mode (the most expensive family: the mode
    /// comparison needs only its first subsample).
    pub paper_pi_n_max: u32,
}

impl GridSpec {
    /// Every setting of the grid, deduplicated, with the paper reference always present.
    pub fn settings(&self) -> Vec<Setting> {
        let mut out: Vec<Setting> = Vec::new();
        let mut push = |s: Setting| {
            if !out.iter().any(|o| o.same(&s)) {
                out.push(s);
            }
        };
        for &m in &self.methods {
            for &f in &self.fidelities {
                for &d in &self.d_values {
                    match m {
                        Method::Scs | Method::PiScs => {
                            if d < self.subsample_min_d {
                                continue;
                            }
                            let n_max = match (f, m) {
                                (Fidelity::Paper, Method::PiScs) => self.paper_pi_n_max,
                                (Fidelity::Paper, _) => self.paper_n_max,
                                (Fidelity::Default, _) => u32::MAX,
                            };
                            for &n in self.n_values.iter().filter(|&&n| n > 0 && n <= n_max) {
                                push(Setting::new(m, d, n, f));
                            }
                        }
                        _ => push(Setting::new(m, d, 0, f)),
                    }
                }
            }
        }
        push(paper_reference());
        out
    }
}

/// Named grid presets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum GridPreset {
    /// CI: three ICS settings.
    Tiny,
    /// The committed run (sized for a 2-core CPU): d ∈ {0.25, 0.5, 0.75, 1, 1.5, 2, 3},
    /// n ∈ {1, 2, 3, 5} with d ≥ 0.5 (diagonals d/(n+1) = 0.25 and 0.5 are each met by
    /// several (d, n)), `paper` mode up to n = 3 (SCS) and n = 1 (PI-SCS).
    Standard,
    /// Every d in steps of 0.25 for every method and n = 0..5.
    Full,
}

/// d ∈ {0.25, 0.5, …, 3.0}.
pub fn d_steps_quarter() -> Vec<f32> {
    (1..=12).map(|k| k as f32 * 0.25).collect()
}

impl GridPreset {
    pub fn spec(self) -> GridSpec {
        let all_f = vec![Fidelity::Default, Fidelity::Paper];
        match self {
            GridPreset::Tiny => GridSpec {
                methods: vec![Method::Ics],
                d_values: vec![0.5, 1.0, 2.0],
                n_values: vec![0],
                fidelities: vec![Fidelity::Default],
                subsample_min_d: 0.0,
                paper_n_max: 5,
                paper_pi_n_max: 5,
            },
            GridPreset::Standard => GridSpec {
                methods: Method::ALL.to_vec(),
                // Every diagonal d/(n+1) ∈ {0.25, 0.5, 0.75, 1} meets several d here.
                d_values: vec![0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0],
                n_values: vec![0, 1, 2, 3, 5],
                fidelities: all_f,
                subsample_min_d: 0.5,
                paper_n_max: 3,
                paper_pi_n_max: 1,
            },
            GridPreset::Full => GridSpec {
                methods: Method::ALL.to_vec(),
                d_values: d_steps_quarter(),
                n_values: (0..=5).collect(),
                fidelities: all_f,
                subsample_min_d: 0.0,
                paper_n_max: 5,
                paper_pi_n_max: 5,
            },
        }
    }
}

/// Largest elevation swing of the viewpoint orbit (degrees): the views go around the volume and
/// up and down by this much, so a single lucky angle cannot decide a comparison.
pub const ELEVATION_SWING_DEG: f32 = 25.0;

/// `count` cameras on an orbit around the scene's own camera: azimuth in equal steps over 360°,
/// elevation swinging by ±[`ELEVATION_SWING_DEG`]. View 0 is the scene's camera.
pub fn viewpoints(base: &Camera, count: u32) -> Vec<Camera> {
    (0..count)
        .map(|i| {
            let u = i as f32 / count.max(1) as f32;
            let phase = std::f32::consts::TAU * u;
            Camera {
                azimuth_deg: base.azimuth_deg + 360.0 * u,
                elevation_deg: (base.elevation_deg + ELEVATION_SWING_DEG * phase.sin())
                    .clamp(-80.0, 80.0),
                ..*base
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn standard_grid_keeps_diagonals() {
        let spec = GridPreset::Standard.spec();
        let s = spec.settings();
        // Tissue step 0.25: ICS d=0.25 and SCS (0.5,1), (0.75,2), (1,3), (1.5,5).
        let diag: Vec<_> = s
            .iter()
            .filter(|x| x.method == Method::Scs && x.fidelity == Fidelity::Default)
            .filter(|x| (x.tissue_step() - 0.25).abs() < 1e-6)
            .map(|x| (x.d, x.n))
            .collect();
        assert_eq!(diag, vec![(0.5, 1), (0.75, 2), (1.0, 3), (1.5, 5)]);
        let diag2 = s
            .iter()
            .filter(|x| x.method == Method::Scs && x.fidelity == Fidelity::Default)
            .filter(|x| (x.tissue_step() - 0.5).abs() < 1e-6)
            .count();
        assert_eq!(diag2, 4); // (1, 1), (1.5, 2), (2, 3), (3, 5)
        // Ray casting only in default mode; SCS never with n = 0.
        assert!(
            !s.iter()
                .any(|x| !x.method.is_slice_based() && x.fidelity == Fidelity::Paper)
        );
        assert!(!s.iter().any(|x| x.method == Method::Scs && x.n == 0));
        // 2 raycasts × 7 d + 2 fidelities × (ICS, PI-ICS) × 7 d + (SCS, PI-SCS) × 6 d
        // (d ≥ 0.5) × 4 n default + SCS 3 n paper + PI-SCS 1 n paper.
        assert_eq!(s.len(), 14 + 28 + 6 * (2 * 4 + 3 + 1));
        assert!(!s.iter().any(|x| x.fidelity == Fidelity::Paper && x.n > 3));
        assert!(
            !s.iter()
                .any(|x| x.fidelity == Fidelity::Paper && x.method == Method::PiScs && x.n > 1)
        );
        assert!(!s.iter().any(|x| x.n > 0 && x.d < 0.5));
        let full = GridPreset::Full.spec().settings();
        assert_eq!(full.len(), 2 * 12 + 2 * 2 * 12 + 2 * 2 * 12 * 5);
        assert!(s.iter().any(|x| x.same(&paper_reference())));
    }

    #[test]
    fn tiny_grid_adds_the_paper_reference() {
        let s = GridPreset::Tiny.spec().settings();
        assert_eq!(s.len(), 4);
        assert_eq!(s[3], paper_reference());
        assert_eq!(d_steps_quarter().len(), 12);
        assert_eq!(d_steps_quarter()[11], 3.0);
    }

    #[test]
    fn viewpoints_orbit() {
        let base = Camera::default();
        let v = viewpoints(&base, 8);
        assert_eq!(v.len(), 8);
        assert_eq!(v[0].azimuth_deg, base.azimuth_deg);
        assert!((v[4].azimuth_deg - base.azimuth_deg - 180.0).abs() < 1e-4);
        assert!(v.iter().all(|c| c.elevation_deg.abs() <= 80.0));
        assert!((v[2].elevation_deg - base.elevation_deg - ELEVATION_SWING_DEG).abs() < 1e-3);
    }
}
