//! Phantoms: pure functions of (parameters, time, seed) → [`Volume`].
//!
//! Owns the scene models (the beating left ventricle and the analytic measurement phantoms), the
//! cardiac cycle, and the generation pipeline: evaluate the scene on the beam grid, apply the
//! echo model ([`crate::echo`]), scan-convert ([`crate::acoustic`]). With the sector disabled the
//! scene is sampled straight onto the Cartesian grid instead (the clean phantoms).
//!
//! Determinism: nothing here has state that depends on visiting order; all randomness is hashed
//! from (seed, beam-grid index, time key), so the output is byte-identical for the same inputs
//! whatever the number of rayon threads.

use crate::acoustic::{BeamGrid, Layout, Quantize, ScanConverter, SectorParams};
use crate::echo::{EchoParams, FrameShift, STATIC_KEY, SpeckleField, mixed_envelope_sq};
use protocol::{CoordinateFrame, ScalarType, Volume, Voxels};
use rayon::prelude::*;
use std::f64::consts::PI;

/// Smallest accepted edge length of a volume (voxels).
pub const MIN_DIM: u32 = 2;
/// Largest accepted edge length of a volume (voxels): 512³ u8 is 128 MiB, f32 512 MiB.
pub const MAX_DIM: u32 = 512;

/// Which scene to generate.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum PhantomKind {
    /// Beating left ventricle, apical view.
    #[default]
    Heart,
    /// Spherical shell (radii 0.55 and 0.75 of the half box).
    Shell,
    /// A sphere above a plate: the shadow test scene.
    SpherePlane,
    /// The Marschner–Lobb test signal (f_M = 6, α = 0.25) on `[-1, 1]³`.
    MarschnerLobb,
}

protocol::named_enum!(PhantomKind, "phantom" {
    Heart => "heart",
    Shell => "shell",
    SpherePlane => "sphere-plane",
    MarschnerLobb => "marschner-lobb",
});

/// Echogenicity (reflectivity, 1 = the brightest reflector) of the heart's materials.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeartReflectivity {
    pub blood: f32,
    pub myocardium: f32,
    pub pericardium: f32,
    pub valve: f32,
    pub annulus: f32,
    pub atrial_wall: f32,
    pub tissue: f32,
}

impl Default for HeartReflectivity {
    /// Blood 44 dB below the pericardium, myocardium 10 dB below: the contrast of a cardiac
    /// B-mode image.
    fn default() -> Self {
        HeartReflectivity {
            blood: 0.006,
            myocardium: 0.3,
            pericardium: 1.0,
            valve: 0.7,
            annulus: 0.6,
            atrial_wall: 0.25,
            tissue: 0.08,
        }
    }
}

/// The left ventricle and its cycle. Lengths in mm, depths from the probe apex.
#[derive(Debug, Clone, PartialEq)]
pub struct HeartParams {
    pub heart_rate_bpm: f64,
    /// Fraction of the cycle spent in systole (ejection), starting at end-diastole (t = 0).
    pub systole_fraction: f64,
    /// (EDV − ESV) / EDV of the cavity.
    pub ejection_fraction: f64,
    /// Depth of the endocardial apex.
    pub apex_depth_mm: f32,
    /// End-diastolic cavity long semi-axis (along the beam axis).
    pub ed_long_radius_mm: f32,
    /// End-diastolic cavity short semi-axis.
    pub ed_short_radius_mm: f32,
    /// Base (mitral annulus) plane position beyond the spheroid centre, in long semi-axes.
    pub base_fraction: f32,
    /// End-diastolic lateral wall thickness (the wall thickens in systole: muscle volume is kept).
    pub wall_thickness_mm: f32,
    /// Wall thickness at the apex.
    pub apex_wall_mm: f32,
    pub pericardium_gap_mm: f32,
    pub pericardium_thickness_mm: f32,
    pub atrium_radius_mm: f32,
    pub leaflet_thickness_mm: f32,
    /// Leaflet angle from the annulus plane towards the apex when fully open.
    pub valve_open_deg: f32,
    /// Leaflet angle when closed (negative: bowed towards the atrium).
    pub valve_closed_deg: f32,
    pub reflectivity: HeartReflectivity,
}

impl Default for HeartParams {
    fn default() -> Self {
        HeartParams {
            heart_rate_bpm: 72.0,
            systole_fraction: 1.0 / 3.0,
            ejection_fraction: 0.60,
            apex_depth_mm: 30.0,
            ed_long_radius_mm: 48.0,
            ed_short_radius_mm: 24.0,
            base_fraction: 0.6,
            wall_thickness_mm: 9.0,
            apex_wall_mm: 7.0,
            pericardium_gap_mm: 1.5,
            pericardium_thickness_mm: 2.0,
            atrium_radius_mm: 22.0,
            leaflet_thickness_mm: 1.8,
            valve_open_deg: 70.0,
            valve_closed_deg: -12.0,
            reflectivity: HeartReflectivity::default(),
        }
    }
}

impl HeartParams {
    /// Cycle length in seconds.
    pub fn period_s(&self) -> f64 {
        60.0 / self.heart_rate_bpm
    }

    /// Time of end-systole (smallest cavity) within the first cycle.
    pub fn end_systole_s(&self) -> f64 {
        self.systole_fraction * self.period_s()
    }

    fn sanitized(&self) -> HeartParams {
        let f = |v: f32, lo: f32, hi: f32, d: f32| if v.is_finite() { v.clamp(lo, hi) } else { d };
        let g = |v: f64, lo: f64, hi: f64, d: f64| if v.is_finite() { v.clamp(lo, hi) } else { d };
        let d = HeartParams::default();
        let r = self.reflectivity;
        let rf = |v: f32, dv: f32| f(v, 0.0, 1.0, dv);
        HeartParams {
            heart_rate_bpm: g(self.heart_rate_bpm, 10.0, 400.0, d.heart_rate_bpm),
            systole_fraction: g(self.systole_fraction, 0.05, 0.9, d.systole_fraction),
            ejection_fraction: g(self.ejection_fraction, 0.0, 0.95, d.ejection_fraction),
            apex_depth_mm: f(self.apex_depth_mm, 0.0, 1000.0, d.apex_depth_mm),
            ed_long_radius_mm: f(self.ed_long_radius_mm, 1.0, 500.0, d.ed_long_radius_mm),
            ed_short_radius_mm: f(self.ed_short_radius_mm, 1.0, 500.0, d.ed_short_radius_mm),
            base_fraction: f(self.base_fraction, 0.0, 0.95, d.base_fraction),
            wall_thickness_mm: f(self.wall_thickness_mm, 0.1, 100.0, d.wall_thickness_mm),
            apex_wall_mm: f(self.apex_wall_mm, 0.1, 100.0, d.apex_wall_mm),
            pericardium_gap_mm: f(self.pericardium_gap_mm, 0.0, 100.0, d.pericardium_gap_mm),
            pericardium_thickness_mm: f(self.pericardium_thickness_mm, 0.0, 100.0, 2.0),
            atrium_radius_mm: f(self.atrium_radius_mm, 0.0, 500.0, d.atrium_radius_mm),
            leaflet_thickness_mm: f(self.leaflet_thickness_mm, 0.1, 20.0, 1.8),
            valve_open_deg: f(self.valve_open_deg, -89.0, 89.0, d.valve_open_deg),
            valve_closed_deg: f(self.valve_closed_deg, -89.0, 89.0, d.valve_closed_deg),
            reflectivity: HeartReflectivity {
                blood: rf(r.blood, 0.006),
                myocardium: rf(r.myocardium, 0.3),
                pericardium: rf(r.pericardium, 1.0),
                valve: rf(r.valve, 0.7),
                annulus: rf(r.annulus, 0.6),
                atrial_wall: rf(r.atrial_wall, 0.25),
                tissue: rf(r.tissue, 0.08),
            },
        }
    }
}

/// Everything that defines a phantom volume except time and seed.
#[derive(Debug, Clone, PartialEq)]
pub struct PhantomSpec {
    pub kind: PhantomKind,
    pub dims: [u32; 3],
    pub scalar: ScalarType,
    pub heart: HeartParams,
    pub echo: EchoParams,
    pub sector: SectorParams,
    /// Stream name written into [`Volume::stream`].
    pub stream: String,
}

impl Default for PhantomSpec {
    /// The realistic heart, 128³ u8.
    fn default() -> Self {
        PhantomSpec::new(PhantomKind::Heart, [128; 3])
    }
}

impl PhantomSpec {
    /// A realistic phantom: pyramidal sector, speckle, attenuation with TGC, shadowing, log
    /// compression; u8.
    pub fn new(kind: PhantomKind, dims: [u32; 3]) -> Self {
        PhantomSpec {
            kind,
            dims,
            scalar: ScalarType::U8,
            heart: HeartParams::default(),
            echo: EchoParams::default(),
            sector: SectorParams::default(),
            stream: format!("sim-{kind}"),
        }
    }

    /// The clean phantom for rendering tests: sampled straight on the Cartesian grid, no
    /// sector, no speckle, linear values (Marschner–Lobb exactly its normalised definition).
    pub fn clean(kind: PhantomKind, dims: [u32; 3]) -> Self {
        PhantomSpec {
            echo: EchoParams::none(),
            sector: SectorParams {
                enabled: false,
                ..SectorParams::default()
            },
            ..PhantomSpec::new(kind, dims)
        }
    }

    /// The spec with every parameter clamped into its supported range (dims to
    /// [`MIN_DIM`]..=[`MAX_DIM`]); [`generate`] uses this, so it never panics on odd input.
    pub fn sanitized(&self) -> PhantomSpec {
        PhantomSpec {
            kind: self.kind,
            dims: self.dims.map(|d| d.clamp(MIN_DIM, MAX_DIM)),
            scalar: self.scalar,
            heart: self.heart.sanitized(),
            echo: self.echo.sanitized(),
            sector: self.sector.sanitized(),
            stream: self.stream.clone(),
        }
    }

    /// Cartesian box and sector of this spec.
    pub fn layout(&self) -> Layout {
        let s = self.sanitized();
        Layout::new(s.dims, &s.sector)
    }
}

/// Generates one volume: `spec` at time `t_seconds` with speckle seed `seed`.
///
/// Pure and deterministic. For a stream of many volumes with the same spec, build a
/// [`Generator`] once: it keeps the scan-conversion tables and the static speckle field.
pub fn generate(spec: &PhantomSpec, t_seconds: f64, seed: u64) -> Volume {
    Generator::new(spec, seed).generate(t_seconds)
}

/// A phantom generator with the per-spec work (layout, beam grid, scan-conversion tables, the
/// static speckle field) done once.
#[derive(Debug)]
pub struct Generator {
    spec: PhantomSpec,
    seed: u64,
    layout: Layout,
    converter: Option<ScanConverter>,
    static_speckle: Option<SpeckleField>,
}

impl Generator {
    pub fn new(spec: &PhantomSpec, seed: u64) -> Generator {
        let spec = spec.sanitized();
        let layout = Layout::new(spec.dims, &spec.sector);
        let (converter, static_speckle) = if spec.sector.enabled {
            let grid = BeamGrid::new(&layout, &spec.sector);
            let speckle = spec
                .echo
                .speckle
                .then(|| SpeckleField::new(&grid, seed, STATIC_KEY));
            (Some(ScanConverter::new(&layout, &grid)), speckle)
        } else {
            (None, None)
        };
        Generator {
            spec,
            seed,
            layout,
            converter,
            static_speckle,
        }
    }

    /// The sanitized spec this generator uses.
    pub fn spec(&self) -> &PhantomSpec {
        &self.spec
    }

    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    /// The volume at time `t_seconds` (negative or non-finite times count as 0).
    pub fn generate(&self, t_seconds: f64) -> Volume {
        let t = if t_seconds.is_finite() {
            t_seconds.max(0.0)
        } else {
            0.0
        };
        let voxels = match self.spec.scalar {
            ScalarType::U8 => Voxels::U8(self.fill::<u8>(t)),
            ScalarType::U16 => Voxels::U16(self.fill::<u16>(t)),
            ScalarType::F32 => Voxels::F32(self.fill::<f32>(t)),
        };
        Volume {
            stream: self.spec.stream.clone(),
            sequence: 0,
            timestamp_us: (t * 1e6).round() as u64,
            dims: self.spec.dims,
            spacing: self.layout.spacing,
            transform: self.layout.transform(),
            frame: CoordinateFrame::Ras,
            acoustic: self.spec.sector.enabled.then_some(self.layout.geometry),
            voxels,
        }
    }

    /// Beam data (normalised display values in [`BeamGrid`] order) at time `t`, before scan
    /// conversion; `None` when the sector is disabled.
    pub fn beam_data(&self, t: f64) -> Option<Vec<f32>> {
        let conv = self.converter.as_ref()?;
        let grid = conv.grid();
        let scene = Scene::at(&self.spec, &self.layout, t);
        let echo = &self.spec.echo;
        let stat = self.static_speckle.as_ref().map(|s| s.data.as_slice());
        // The frame field: the static one at a time-dependent offset (see `echo`). A static
        // scene mixes with coherence 1 and never reads it.
        let shift = FrameShift::for_time(grid, self.seed, t);
        let gain_lin = 10f32.powf(echo.gain_db / 20.0);
        let (n_r, n_az, n_el) = (grid.n_r, grid.n_az, grid.n_el);
        let (r_min, dr) = (grid.r_min, grid.dr());
        // Round-trip attenuation left after TGC, per range step.
        let base_np = echo.attenuation_np_per_mm() * (1.0 - echo.tgc);
        // One elevation row of beams per task, marched along range (all beams of the row step
        // together, so the speckle reads are contiguous) into a (k, i) tile, then scattered
        // into the grid order.
        let tiles: Vec<Vec<f32>> = (0..n_el)
            .into_par_iter()
            .map(|j| {
                let mut tile = vec![0.0f32; n_r * n_az];
                let dirs: Vec<[f32; 3]> = (0..n_az).map(|i| grid.direction(i, j)).collect();
                // Power (amplitude²) transmission per beam; the step factor is recomputed only
                // when the material changes.
                let mut transmit = vec![1.0f32; n_az];
                let mut last_refl = vec![f32::NAN; n_az];
                let mut step = vec![1.0f32; n_az];
                for k in 0..n_r {
                    let r = r_min + k as f32 * dr;
                    let row0 = grid.index(k, 0, j);
                    let frow0 = grid.index((k + shift.dk) % n_r, 0, (j + shift.dj) % n_el);
                    let out = &mut tile[k * n_az..(k + 1) * n_az];
                    for i in 0..n_az {
                        let d = dirs[i];
                        let p = std::array::from_fn(|a| grid.apex_mm[a] + r * d[a]);
                        let (refl, coherence) = scene.eval(&self.layout, p);
                        let env_sq = match stat {
                            Some(s) => {
                                let mut fi = i + shift.di;
                                if fi >= n_az {
                                    fi -= n_az;
                                }
                                mixed_envelope_sq(s, s, row0 + i, frow0 + fi, coherence)
                            }
                            None => 1.0,
                        };
                        out[i] = echo.compress_power(refl * refl * env_sq * transmit[i], gain_lin);
                        if refl != last_refl[i] {
                            last_refl[i] = refl;
                            let mu = base_np + echo.shadowing_per_mm * refl;
                            // Amplitude round trip exp(−2µ·dr), squared for power.
                            step[i] = (-4.0 * mu * dr).exp();
                        }
                        transmit[i] *= step[i];
                    }
                }
                tile
            })
            .collect();
        let mut beams = vec![0.0f32; grid.len()];
        beams
            .par_chunks_mut(n_az * n_el)
            .enumerate()
            .for_each(|(k, plane)| {
                for (j, tile) in tiles.iter().enumerate() {
                    plane[j * n_az..(j + 1) * n_az]
                        .copy_from_slice(&tile[k * n_az..(k + 1) * n_az]);
                }
            });
        Some(beams)
    }

    fn fill<T: Quantize>(&self, t: f64) -> Vec<T> {
        let n = self.layout.dims.iter().map(|&d| d as usize).product();
        let mut out = vec![T::default(); n];
        match (&self.converter, self.beam_data(t)) {
            (Some(conv), Some(beams)) => conv.convert(&beams, &mut out),
            _ => {
                let scene = Scene::at(&self.spec, &self.layout, t);
                let [nx, ny, _] = self.layout.dims;
                let echo = &self.spec.echo;
                let gain_lin = 10f32.powf(echo.gain_db / 20.0);
                out.par_chunks_mut((nx * ny) as usize)
                    .enumerate()
                    .for_each(|(z, slice)| {
                        for (idx, o) in slice.iter_mut().enumerate() {
                            let (x, y) = (idx as u32 % nx, idx as u32 / nx);
                            let p = self.layout.voxel_mm(x, y, z as u32);
                            let (refl, _) = scene.eval(&self.layout, p);
                            *o = T::from_unit(echo.compress(refl, gain_lin));
                        }
                    });
            }
        }
        out
    }
}

/// Cosine ramp from 0 at `a` to 1 at `b`.
fn ramp(x: f64, a: f64, b: f64) -> f64 {
    if x <= a {
        0.0
    } else if x >= b {
        1.0
    } else {
        0.5 - 0.5 * (PI * (x - a) / (b - a)).cos()
    }
}

/// Position in the cardiac cycle, `[0, 1)`, 0 = end-diastole.
pub fn cycle_phase(heart: &HeartParams, t: f64) -> f64 {
    let p = t / heart.period_s();
    p - p.floor()
}

/// Cavity volume relative to end-diastole over the cycle: cosine ejection in systole, then
/// isovolumic relaxation, rapid filling (75 % of the stroke volume), diastasis (5 %), atrial
/// contraction (20 %), isovolumic contraction.
pub fn volume_fraction(heart: &HeartParams, phase: f64) -> f64 {
    let s = heart.systole_fraction;
    let ef = heart.ejection_fraction;
    if phase < s {
        1.0 - ef * ramp(phase, 0.0, s)
    } else {
        let psi = (phase - s) / (1.0 - s);
        (1.0 - ef)
            + ef * (0.75 * ramp(psi, 0.08, 0.40)
                + 0.05 * ramp(psi, 0.40, 0.65)
                + 0.20 * ramp(psi, 0.68, 0.92))
    }
}

/// Mitral valve opening, 0 (closed) to 1 (fully open): closed through systole and isovolumic
/// relaxation, open for the E wave, half-closed in diastasis, open again for the A wave.
pub fn valve_opening(heart: &HeartParams, phase: f64) -> f64 {
    let s = heart.systole_fraction;
    if phase < s {
        return 0.0;
    }
    let psi = (phase - s) / (1.0 - s);
    (ramp(psi, 0.06, 0.14) - 0.55 * ramp(psi, 0.35, 0.50) + 0.45 * ramp(psi, 0.66, 0.72)
        - 0.90 * ramp(psi, 0.86, 0.96))
    .clamp(0.0, 1.0)
}

/// Volume of a prolate spheroid (semi-axes `b, b, a`) truncated at `h·a` beyond its centre.
fn truncated_spheroid_mm3(a: f64, b: f64, h: f64) -> f64 {
    PI * b * b * a * (h - h * h * h / 3.0 + 2.0 / 3.0)
}

/// Geometry of the ventricle at one instant, in mm relative to the probe apex.
#[derive(Debug, Clone, Copy)]
struct HeartState {
    /// Inner (endocardial) semi-axes and centre depth.
    a: f32,
    b: f32,
    zc: f32,
    /// Outer (epicardial) semi-axes.
    a_o: f32,
    b_o: f32,
    /// Base plane depth.
    z_base: f32,
    /// Mitral annulus radius.
    r_ann: f32,
    /// Leaflet angle (rad) from the annulus plane towards the apex.
    beta: f32,
    la_center: f32,
    wall_coherence: f32,
    valve_coherence: f32,
    /// sin and cos of `beta`, and inverse squared semi-axes: evaluated per sample.
    sin_beta: f32,
    cos_beta: f32,
    inv_a2: f32,
    inv_b2: f32,
    inv_ao2: f32,
    inv_bo2: f32,
}

impl HeartState {
    fn at(h: &HeartParams, t: f64) -> HeartState {
        let k = volume_fraction(h, cycle_phase(h, t));
        let a = f64::from(h.ed_long_radius_mm) * k.powf(0.2);
        let b = f64::from(h.ed_short_radius_mm) * k.powf(0.4);
        let hb = f64::from(h.base_fraction);
        let zc = f64::from(h.apex_depth_mm) + a;
        let w_apex = f64::from(h.apex_wall_mm);
        // Muscle volume is kept from end-diastole: the wall thickens as the cavity shrinks.
        let (a_ed, b_ed) = (
            f64::from(h.ed_long_radius_mm),
            f64::from(h.ed_short_radius_mm),
        );
        let ao_ed = a_ed + w_apex;
        let bo_ed = b_ed + f64::from(h.wall_thickness_mm);
        let muscle = truncated_spheroid_mm3(ao_ed, bo_ed, hb * a_ed / ao_ed)
            - truncated_spheroid_mm3(a_ed, b_ed, hb);
        let a_o = a + w_apex;
        let h_o = hb * a / a_o;
        let v_in = truncated_spheroid_mm3(a, b, hb);
        let b_o = ((v_in + muscle) / (PI * a_o * (h_o - h_o.powi(3) / 3.0 + 2.0 / 3.0))).sqrt();
        let o = valve_opening(h, cycle_phase(h, t));
        let beta =
            f64::from(h.valve_closed_deg) + o * f64::from(h.valve_open_deg - h.valve_closed_deg);
        let z_base = zc + hb * a;
        HeartState {
            a: a as f32,
            b: b as f32,
            zc: zc as f32,
            a_o: a_o as f32,
            b_o: b_o as f32,
            z_base: z_base as f32,
            r_ann: (b * (1.0 - hb * hb).sqrt()) as f32,
            beta: beta.to_radians() as f32,
            la_center: (z_base + 0.72 * f64::from(h.atrium_radius_mm)) as f32,
            wall_coherence: 1.0,
            valve_coherence: 1.0,
            sin_beta: beta.to_radians().sin() as f32,
            cos_beta: beta.to_radians().cos() as f32,
            inv_a2: (1.0 / (a * a)) as f32,
            inv_b2: (1.0 / (b * b)) as f32,
            inv_ao2: (1.0 / (a_o * a_o)) as f32,
            inv_bo2: (1.0 / (b_o * b_o)) as f32,
        }
    }

    /// The state with speckle coherences from the wall and leaflet speeds (finite differences
    /// over 2 ms).
    fn with_motion(h: &HeartParams, echo: &EchoParams, t: f64) -> HeartState {
        const DT: f64 = 0.002;
        let (s0, s1) = (HeartState::at(h, t), HeartState::at(h, t + DT));
        let wall = [s1.b - s0.b, s1.a - s0.a, s1.b_o - s0.b_o]
            .iter()
            .fold(0.0f32, |m, d| m.max(d.abs()))
            / DT as f32;
        let l = 1.1 * s0.r_ann;
        let valve = (s1.beta - s0.beta).abs() * l / DT as f32;
        let v0 = echo.decorrelation_speed_mm_s;
        HeartState {
            wall_coherence: (-wall / v0).exp(),
            valve_coherence: (-valve / v0).exp(),
            ..s0
        }
    }

    /// Whether `p` (relative to the probe apex) is on one of the two leaflets.
    fn on_leaflet(&self, h: &HeartParams, p: [f32; 3]) -> bool {
        let (sb, cb) = (self.sin_beta, self.cos_beta);
        let half_t = 0.5 * h.leaflet_thickness_mm;
        // side −1: anterior (longer), +1: posterior.
        for (side, len) in [(-1.0f32, 1.15 * self.r_ann), (1.0, 0.95 * self.r_ann)] {
            let hinge = [side * self.r_ann, 0.0, self.z_base];
            let d = [p[0] - hinge[0], p[1], p[2] - hinge[2]];
            let u = d[0] * (-side * cb) + d[2] * (-sb);
            if !(0.0..=len).contains(&u) {
                continue;
            }
            let v = d[0] * (-side * sb) + d[2] * cb;
            let s = u / len;
            // Billow towards the atrium, largest mid-leaflet.
            let bow = 0.12 * len * 4.0 * s * (1.0 - s);
            if (v - bow).abs() > half_t {
                continue;
            }
            // Leaflet outline: the annulus disk seen from the hinge, slightly widened.
            let x_flat = 0.9 * (u - self.r_ann);
            let w2 = self.r_ann * self.r_ann - x_flat * x_flat;
            if w2 > 0.0 && p[1] * p[1] <= 0.9 * w2 {
                return true;
            }
        }
        false
    }

    fn eval(&self, h: &HeartParams, p: [f32; 3]) -> (f32, f32) {
        let r = &h.reflectivity;
        let [x, y, z] = p;
        let rho2 = x * x + y * y;
        // Mitral leaflets and annulus first: they lie across the cavity and atrium.
        let dz_ring = z - (self.z_base + 0.5);
        if dz_ring.abs() < 2.5 {
            let dr_ring = rho2.sqrt() - (self.r_ann + 1.0);
            if dr_ring * dr_ring + dz_ring * dz_ring < 2.5 * 2.5 {
                return (r.annulus, self.wall_coherence);
            }
        }
        if (z - self.z_base).abs() < 1.2 * self.r_ann && self.on_leaflet(h, p) {
            return (r.valve, self.valve_coherence);
        }
        if z <= self.z_base {
            let dz = z - self.zc;
            let dz2 = dz * dz;
            let q_in = rho2 * self.inv_b2 + dz2 * self.inv_a2;
            if q_in < 1.0 {
                return (r.blood, 0.0);
            }
            let q_out = rho2 * self.inv_bo2 + dz2 * self.inv_ao2;
            if q_out < 1.0 {
                return (r.myocardium, self.wall_coherence);
            }
            // Quick reject well outside the pericardium (q grows with the square of distance).
            if q_out > 2.0 {
                return (r.tissue, 1.0);
            }
            // First-order distance to the epicardium: f / |∇f|.
            let (ib, ia) = (self.inv_bo2, self.inv_ao2);
            let grad = 2.0 * (rho2 * ib * ib + dz2 * ia * ia).sqrt();
            let dist = (q_out - 1.0) / grad.max(1e-6);
            let gap = h.pericardium_gap_mm;
            if dist > gap && dist < gap + h.pericardium_thickness_mm {
                return (r.pericardium, self.wall_coherence);
            }
        } else {
            let dz = z - self.la_center;
            let d = (rho2 + dz * dz).sqrt();
            if d < h.atrium_radius_mm {
                return (r.blood, 0.0);
            }
            if d < h.atrium_radius_mm + 2.0 {
                return (r.atrial_wall, 0.5 * (1.0 + self.wall_coherence));
            }
        }
        (r.tissue, 1.0)
    }
}

/// A scene at one instant.
#[derive(Debug, Clone)]
enum Scene {
    Heart(HeartState, HeartParams),
    Shell,
    SpherePlane,
    MarschnerLobb,
}

/// Smooth step of half-width `w` around `edge`: 0 below, 1 above.
#[inline]
fn soft(x: f32, edge: f32, w: f32) -> f32 {
    let s = ((x - edge) / (2.0 * w) + 0.5).clamp(0.0, 1.0);
    s * s * (3.0 - 2.0 * s)
}

/// Edge half-width of the analytic phantoms in normalised units: a little over a voxel at 64³,
/// so the clean phantoms are not aliased.
const ANALYTIC_EDGE: f32 = 0.02;

/// The Marschner–Lobb signal at `u ∈ [-1, 1]³`, normalised to `[0, 1]`.
pub fn marschner_lobb(u: [f32; 3]) -> f32 {
    const F_M: f64 = 6.0;
    const ALPHA: f64 = 0.25;
    let [x, y, z] = u.map(f64::from);
    let r = (x * x + y * y).sqrt();
    let rho_r = (2.0 * PI * F_M * (PI * r / 2.0).cos()).cos();
    ((1.0 - (PI * z / 2.0).sin() + ALPHA * (1.0 + rho_r)) / (2.0 * (1.0 + ALPHA))) as f32
}

impl Scene {
    fn at(spec: &PhantomSpec, _layout: &Layout, t: f64) -> Scene {
        match spec.kind {
            PhantomKind::Heart => Scene::Heart(
                HeartState::with_motion(&spec.heart, &spec.echo, t),
                spec.heart.clone(),
            ),
            PhantomKind::Shell => Scene::Shell,
            PhantomKind::SpherePlane => Scene::SpherePlane,
            PhantomKind::MarschnerLobb => Scene::MarschnerLobb,
        }
    }

    /// Reflectivity in `[0, 1]` and speckle coherence at `p` (volume coordinates, mm).
    #[inline]
    fn eval(&self, layout: &Layout, p: [f32; 3]) -> (f32, f32) {
        match self {
            Scene::Heart(state, params) => {
                let a = layout.geometry.apex_mm;
                state.eval(params, [p[0] - a[0], p[1] - a[1], p[2] - a[2]])
            }
            Scene::Shell => {
                let u = layout.normalized(p);
                let r = (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt();
                let v = soft(r, 0.55, ANALYTIC_EDGE) * (1.0 - soft(r, 0.75, ANALYTIC_EDGE));
                (v, 1.0)
            }
            Scene::SpherePlane => {
                let u = layout.normalized(p);
                let dz = u[2] + 0.25;
                let r = (u[0] * u[0] + u[1] * u[1] + dz * dz).sqrt();
                let sphere = 1.0 - soft(r, 0.35, ANALYTIC_EDGE);
                let plate =
                    0.6 * soft(u[2], 0.45, ANALYTIC_EDGE) * (1.0 - soft(u[2], 0.65, ANALYTIC_EDGE));
                (sphere.max(plate), 1.0)
            }
            Scene::MarschnerLobb => (marschner_lobb(layout.normalized(p)), 1.0),
        }
    }
}

/// Analytic left-ventricular cavity (blood pool on the apical side of the mitral annulus) volume
/// at time `t`, in millilitres.
pub fn lv_cavity_volume_ml(spec: &PhantomSpec, t: f64) -> f64 {
    let h = spec.heart.sanitized();
    let s = HeartState::at(&h, t);
    truncated_spheroid_mm3(f64::from(s.a), f64::from(s.b), f64::from(h.base_fraction)) / 1000.0
}

/// Measures the cavity in generated voxels: counts blood-pool voxels (below the midpoint between
/// the displayed blood and myocardium values) inside the epicardium on the apical side of the
/// mitral annulus at time `t`, times the voxel volume, in millilitres.
///
/// Meant for heart volumes generated from `spec` without speckle (e.g. with
/// [`EchoParams::none`]); with speckle, dark speckle in the wall would count as blood.
pub fn measure_lv_cavity_ml(volume: &Volume, spec: &PhantomSpec, t: f64) -> f64 {
    let spec = spec.sanitized();
    let layout = Layout::new(spec.dims, &spec.sector);
    let s = HeartState::at(&spec.heart, t);
    let r = spec.heart.reflectivity;
    let gain_lin = 10f32.powf(spec.echo.gain_db / 20.0);
    let threshold =
        0.5 * (spec.echo.compress(r.blood, gain_lin) + spec.echo.compress(r.myocardium, gain_lin));
    let apex = layout.geometry.apex_mm;
    let [nx, ny, nz] = volume.dims;
    let mut count = 0u64;
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let p = layout.voxel_mm(i, j, k);
                let (x, y, z) = (p[0] - apex[0], p[1] - apex[1], p[2] - apex[2]);
                let dz = z - s.zc;
                let q_out = (x * x + y * y) / (s.b_o * s.b_o) + dz * dz / (s.a_o * s.a_o);
                if z <= s.z_base && q_out < 1.0 && volume.normalized_at(i, j, k) < threshold {
                    count += 1;
                }
            }
        }
    }
    let voxel_mm3: f64 = volume.spacing.iter().map(|&v| f64::from(v)).product();
    count as f64 * voxel_mm3 / 1000.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kind_names_round_trip() {
        for k in PhantomKind::ALL {
            assert_eq!(k.to_string().parse::<PhantomKind>(), Ok(k));
        }
        assert_eq!("Sphere-Plane".parse(), Ok(PhantomKind::SpherePlane));
        assert!("cube".parse::<PhantomKind>().is_err());
    }

    #[test]
    fn cycle_volume_hits_ed_and_es() {
        let h = HeartParams::default();
        assert_eq!(volume_fraction(&h, 0.0), 1.0);
        assert!((volume_fraction(&h, h.systole_fraction) - 0.4).abs() < 1e-12);
        assert!((volume_fraction(&h, 0.999_999) - 1.0).abs() < 1e-9);
        // minimum at end-systole
        let min = (0..1000)
            .map(|i| volume_fraction(&h, i as f64 / 1000.0))
            .fold(f64::MAX, f64::min);
        assert!((min - 0.4).abs() < 1e-9);
    }

    #[test]
    fn valve_closed_in_systole_open_in_early_diastole() {
        let h = HeartParams::default();
        for i in 0..100 {
            assert_eq!(
                valve_opening(&h, h.systole_fraction * i as f64 / 100.0),
                0.0
            );
        }
        let s = h.systole_fraction;
        assert!(valve_opening(&h, s + (1.0 - s) * 0.25) > 0.99);
        assert!(valve_opening(&h, 0.999) < 0.01);
    }

    #[test]
    fn analytic_cavity_volume_follows_ef() {
        let spec = PhantomSpec::default();
        let ed = lv_cavity_volume_ml(&spec, 0.0);
        let es = lv_cavity_volume_ml(&spec, spec.heart.end_systole_s());
        assert!((ed - 103.8).abs() < 0.5, "EDV {ed}");
        assert!(((ed - es) / ed - 0.6).abs() < 1e-6);
    }

    #[test]
    fn wall_thickens_in_systole() {
        let h = HeartParams::default();
        let ed = HeartState::at(&h, 0.0);
        let es = HeartState::at(&h, h.end_systole_s());
        assert!((ed.b_o - ed.b - 9.0).abs() < 1e-3);
        assert!(es.b_o - es.b > 1.3 * (ed.b_o - ed.b), "{es:?}");
    }

    #[test]
    fn marschner_lobb_range_and_known_values() {
        // centre: r = 0 → ρ_r = cos(12π) = 1; z = 0 → (1 + 0.25·2) / 2.5 = 0.6
        assert!((marschner_lobb([0.0; 3]) - 0.6).abs() < 1e-6);
        // top: z = 1 → sin = 1 → (0 + 0.5) / 2.5 = 0.2
        assert!((marschner_lobb([0.0, 0.0, 1.0]) - 0.2).abs() < 1e-6);
        let mut lo = f32::MAX;
        let mut hi = f32::MIN;
        for i in 0..41 {
            for k in 0..41 {
                let v = marschner_lobb([i as f32 / 20.0 - 1.0, 0.3, k as f32 / 20.0 - 1.0]);
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
        assert!(lo >= 0.0 && hi <= 1.0);
    }
}
