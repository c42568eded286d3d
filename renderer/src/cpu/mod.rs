//! The production CPU path: executes a [`FramePlan`] in f32, fast enough to be live on a machine
//! without a GPU. It has the stages of the GPU path and of the f64 [`crate::reference`], with the
//! same names (`light_propagate`, `light_attenuate`, `eye_composite`, `raycast`), the same plan
//! and the same model; the tests hold it to the reference (≤ 0.5/255 mean, ≤ 4/255 max on 8-bit
//! sRGB for every method, fidelity mode, light side, projection and crop).
//!
//! Where the time goes and what keeps it short (measured in the renderer README):
//! - voxels are read from the volume's own u8 / u16 storage (an f32 volume gets one sanitising
//!   copy per frame); the position is clamped once, so the 8 trilinear taps need no clamps;
//! - positions are affine along a row: one multiply-add per axis and sample;
//! - only the pixels and light cells whose sample lies inside the cropped box are visited: an
//!   exact span per row and sub-sample (the slab's footprint);
//! - tables of the TF for the current segment length replace `exp` per sample (rebuilt when the
//!   TF, `d` or the light path changes);
//! - the light gather is two separable passes over buffers padded with ones, so the integer
//!   shear is a shifted row read and nothing checks bounds per tap;
//! - one fork-join per slice: the image is cut into row bands; each band owns its pixel rows and
//!   its light rows, recomputes the one or two rows of halo its bilinear light reads need, and
//!   runs gather → eye composite → attenuate on its rows;
//! - early ray termination trims each row's live span;
//! - every buffer lives in [`CpuBackend`] and is reused: a warm frame allocates nothing per slice.

mod classify;
mod composite;
mod eye;
mod light;
mod raycast;
mod sampler;
mod tables;

pub use classify::{CHUNK, Classifier, EyeChunk, Isa, Line};
pub use sampler::{Sampler, Voxel, occupancy_mask, span};
pub use tables::{SEGMENT_TABLE_SIZE, SegmentTables, exp_neg, preintegrated};

use crate::plan::{FramePlan, Step};
use crate::preintegration::PreintegrationTable;
use crate::reference::binomial;
use crate::scene::{Fidelity, MAX_SUBSAMPLES};
use crate::tf_table::TfTable;
use crate::{RenderError, StageSeconds};
use multiversion::multiversion;
use protocol::{Volume, Voxels};
use rayon::prelude::*;
use std::time::Instant;

/// Lattice points a slab samples at most: `n + 1` eye samples and, for PI, the far end.
const MAX_LATTICE: usize = MAX_SUBSAMPLES as usize + 2;
/// Pixel rows per band at least: a band recomputes one or two light rows of halo.
const MIN_BAND_ROWS: u32 = 8;
/// Bands per worker thread, so that work stealing evens out the uneven footprint.
const BANDS_PER_THREAD: u32 = 4;

/// Light rows `[r0, r0 + rows)` of one band, `width = nx + 3` cells each: grid columns
/// `−1 ..= nx + 1`, the outer ones held at 1 (reads outside the light buffer return 1).
#[derive(Debug, Default)]
struct RowBuf {
    data: Vec<f32>,
    r0: i32,
    rows: usize,
    width: usize,
    nx: usize,
    ny: usize,
}

impl RowBuf {
    #[inline(always)]
    fn row(&self, r: i32) -> &[f32] {
        let i = (r - self.r0) as usize * self.width;
        &self.data[i..i + self.width]
    }

    /// Bilinear read at continuous cell coordinate `(gx, gy)` (cell centres at integers), 1
    /// outside the light buffer — as the reference's `light_read`.
    #[inline(always)]
    fn read(&self, gx: f32, gy: f32) -> f32 {
        let x = gx.max(-1.0).min(self.nx as f32);
        let y = gy.max(-1.0).min(self.ny as f32);
        // x + 1 ≥ 0: truncation is the floor (and no call to libm's floorf).
        let (xi, yi) = ((x + 1.0) as i32 - 1, (y + 1.0) as i32 - 1);
        let (fx, fy) = (x - xi as f32, y - yi as f32);
        let col = (xi + 1) as usize;
        let row = ((yi - self.r0).max(0) as usize).min(self.rows.saturating_sub(2));
        let a = &self.data[row * self.width + col..row * self.width + col + 2];
        let b = &self.data[(row + 1) * self.width + col..(row + 1) * self.width + col + 2];
        let top = a[0] + fx * (a[1] - a[0]);
        let bot = b[0] + fx * (b[1] - b[0]);
        top + fy * (bot - top)
    }

    /// [`RowBuf::read`] at `(gx0 + j, gy)` for `j < out.len()`: one row pair and one set of
    /// weights when no read is clamped (contiguous, vectorisable), else read by read.
    fn read_run(&self, gx0: f32, gy: f32, out: &mut [f32]) {
        let n = out.len();
        let y = gy.max(-1.0).min(self.ny as f32);
        let yi = (y + 1.0) as i32 - 1;
        let row = yi - self.r0;
        let last = gx0 + n as f32 - 1.0;
        if n == 0 || gx0 < -1.0 || last >= self.nx as f32 || row < 0 || row as usize + 2 > self.rows
        {
            for (j, o) in out.iter_mut().enumerate() {
                *o = self.read(gx0 + j as f32, gy);
            }
            return;
        }
        let fy = y - yi as f32;
        let xi = (gx0 + 1.0) as i32 - 1;
        let fx = gx0 - xi as f32;
        let col = (xi + 1) as usize;
        let w = self.width;
        let r = row as usize;
        let a = &self.data[r * w + col..r * w + col + n + 1];
        let b = &self.data[(r + 1) * w + col..(r + 1) * w + col + n + 1];
        bilinear_run(a, b, fx, fy, out);
    }
}

/// `out[j]` = bilinear of rows `a`, `b` (each `out.len() + 1` long) at `(j + fx, fy)`.
#[multiversion(targets("x86_64+avx2+fma"))]
fn bilinear_run(a: &[f32], b: &[f32], fx: f32, fy: f32, out: &mut [f32]) {
    let n = out.len();
    let (a0, a1, b0, b1) = (&a[..n], &a[1..=n], &b[..n], &b[1..=n]);
    for j in 0..n {
        let top = a0[j] + fx * (a1[j] - a0[j]);
        let bot = b0[j] + fx * (b1[j] - b0[j]);
        out[j] = top + fy * (bot - top);
    }
}

/// The outgoing light `L'` of one band's grid rows `[g0, g0 + rows)`, each row `pad + nx + pad`
/// cells with the pads held at 1.
#[derive(Debug, Default)]
struct LightRows {
    data: Vec<f32>,
    g0: u32,
    rows: u32,
}

/// The premultiplied colour and transmittance `[C, T]` of one band's pixel rows.
#[derive(Debug, Default)]
struct Acc {
    c: [Vec<f32>; 3],
    t: Vec<f32>,
    /// Per row, the pixels that may still take samples (front to back: trimmed as rays
    /// terminate).
    live: Vec<(u32, u32)>,
}

/// A band's classified chunks: eye samples and raw values per lattice point (ray casting uses
/// six value runs for the gradient), light transmittances, the light along a row.
#[derive(Debug)]
struct Scratch {
    eye: Vec<EyeChunk>,
    values: Vec<[f32; classify::CHUNK_LEN]>,
    light: [f32; classify::CHUNK_LEN],
    lk: [f32; CHUNK],
}

impl Default for Scratch {
    fn default() -> Self {
        Scratch {
            eye: vec![EyeChunk::default(); MAX_LATTICE],
            values: vec![[0.0; classify::CHUNK_LEN]; MAX_LATTICE.max(6)],
            light: [0.0; classify::CHUNK_LEN],
            lk: [0.0; CHUNK],
        }
    }
}

/// One row band: its pixel rows, its light rows, its scratch and its stage times.
#[derive(Debug, Default)]
struct Band {
    p0: u32,
    p1: u32,
    g0: u32,
    g1: u32,
    acc: Acc,
    /// `L_q` rows for the current step and (paper SCS) the previous one.
    lq: [RowBuf; 2],
    tmp: Vec<f32>,
    scratch: Scratch,
    times: StageSeconds,
}

/// The production CPU renderer and every buffer it reuses across frames.
#[derive(Debug)]
pub struct CpuBackend {
    bands: Vec<Band>,
    /// `L'` ping-pong: one `LightRows` per band in each.
    outs: [Vec<LightRows>; 2],
    /// Grid row → (band, row within the band's `LightRows`).
    row_loc: Vec<(u32, u32)>,
    tables: Option<SegmentTables>,
    /// f32 volumes: the sanitised copy (NaN/Inf → 0, clamped to [0, 1]).
    sanitized: Vec<f32>,
    /// Binomial weights of `p` 1-2-1 passes, index `p`.
    weights: Vec<Vec<f32>>,
    /// The frame's occupancy as the mask the samplers read.
    occupancy: Vec<i32>,
    isa: Isa,
    stage_timing: bool,
}

/// How the eye samples of a slab are lit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Shade {
    /// No light: `S = k_a`.
    Ambient,
    /// `L_seg = L_q · Π(1 − α_j) · (1 − α_i/2)`.
    Local,
    /// Paper: `L_seg = L_q`.
    Front,
    /// Paper SCS: `L_seg = lerp(L_q, L_{q+1}, i/(n+1))`.
    Lerp,
}

/// The depths of one slab's lattice points and what the light grid looks like there.
#[derive(Debug, Clone, Copy)]
struct Slab {
    q: u32,
    z: [f64; MAX_LATTICE],
    /// Perspective scale of plane pixel coordinates at each lattice point (1 orthographic).
    s: [f64; MAX_LATTICE],
    /// `frac(q·δ)`: where `L_q` is read.
    frac: [f64; 2],
}

impl Slab {
    fn new(plan: &FramePlan, q: u32) -> Slab {
        let z0 = plan.plane_z(q);
        let dz = plan.travel_sign() * plan.d / f64::from(plan.n_sub + 1);
        let z: [f64; MAX_LATTICE] = std::array::from_fn(|i| z0 + dz * i as f64);
        Slab {
            q,
            z,
            s: z.map(|z| plan.scale(z)),
            frac: plan.light.as_ref().map_or([0.0; 2], |l| l.frac(q)),
        }
    }
}

/// What every band does in one step.
#[derive(Debug, Clone, Copy)]
struct StepWork {
    step: Step,
    /// The slab of this step (light planes, attenuation).
    slab: Slab,
    /// The slab whose eye samples are composited now, and how they are lit.
    eye: Option<(Slab, Shade)>,
    /// Paper SCS: `L_q` must also serve the next step's eye as its front light.
    keep_for_next: bool,
    /// The last step with light read-back on: write `L_q` instead of `L'`.
    write_lq: bool,
}

/// Everything a band reads and nobody writes during a frame.
struct Ctx<'a, T> {
    plan: &'a FramePlan,
    tf: &'a TfTable,
    cls: Classifier<'a, T>,
    /// Raw voxel value → pre-integration table coordinate.
    to_pi: f32,
    /// Raw voxel value → normalised scalar in [0, 1].
    to_unit: f32,
    pi: Option<&'a PreintegrationTable>,
    weights: &'a [Vec<f32>],
    nx: usize,
    ny: usize,
    /// Padding (cells) on each side of an `L'` row.
    pad: usize,
    /// Lattice points per slab (n + 1, or n + 2 with PI).
    count: usize,
    ftb: bool,
    eps: f32,
    ka: f32,
    rad: [f32; 3],
    path_scale: f32,
    timing: bool,
}

impl<T> Ctx<'_, T> {
    fn stride(&self) -> usize {
        self.nx + 2 * self.pad
    }
}

impl Default for CpuBackend {
    fn default() -> Self {
        CpuBackend {
            bands: Vec::new(),
            outs: Default::default(),
            row_loc: Vec::new(),
            tables: None,
            sanitized: Vec::new(),
            weights: Vec::new(),
            occupancy: Vec::new(),
            isa: Isa::detect(),
            stage_timing: false,
        }
    }
}

impl CpuBackend {
    pub fn new() -> CpuBackend {
        CpuBackend::default()
    }

    /// The instruction set the kernels use (AVX2 + FMA where the CPU has them).
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Forces the scalar kernels (tests compare the two; `Isa::Avx2` is ignored on a CPU
    /// without it).
    pub fn set_isa(&mut self, isa: Isa) {
        self.isa = if isa == Isa::Avx2 { Isa::detect() } else { isa };
    }

    /// Measure the time of each stage (a clock read per band and stage; the benchmark turns it
    /// on, the server leaves it off).
    pub fn set_stage_timing(&mut self, on: bool) {
        self.stage_timing = on;
    }

    /// Renders `plan`: linear RGBA (background composited, alpha = 1 − T), the last light
    /// buffer `L_q` when `light_readback`, the number of non-finite f32 voxels replaced by 0,
    /// and the stage times.
    pub fn render(
        &mut self,
        plan: &FramePlan,
        volume: &Volume,
        tf: &TfTable,
        tf_version: u64,
        pi: Option<&PreintegrationTable>,
        light_readback: bool,
    ) -> Result<CpuFrame, RenderError> {
        let delta = if plan.method.is_slice_based() {
            plan.d / f64::from(plan.n_sub + 1)
        } else {
            plan.d
        };
        let path_scale = plan.light.as_ref().map_or(1.0, |l| l.path_scale);
        if !self
            .tables
            .as_ref()
            .is_some_and(|t| t.is_for(tf_version, delta, path_scale))
        {
            self.tables = Some(SegmentTables::build(tf, tf_version, delta, path_scale));
        }
        let t_up = Instant::now();
        let mut non_finite = 0;
        let mut occ = std::mem::take(&mut self.occupancy);
        occupancy_mask(&plan.occupancy, &mut occ);
        let bricks = plan.occupancy.bricks;
        let out = match &volume.voxels {
            Voxels::U8(v) => self.run(
                plan,
                tf,
                Sampler::new(volume.dims, v, bricks, &occ),
                255.0,
                pi,
                light_readback,
            ),
            Voxels::U16(v) => self.run(
                plan,
                tf,
                Sampler::new(volume.dims, v, bricks, &occ),
                65535.0,
                pi,
                light_readback,
            ),
            Voxels::F32(v) => {
                let mut buf = std::mem::take(&mut self.sanitized);
                buf.clear();
                buf.extend(v.iter().map(|&x| {
                    if x.is_finite() {
                        x.clamp(0.0, 1.0)
                    } else {
                        non_finite += 1;
                        0.0
                    }
                }));
                let upload_s = t_up.elapsed().as_secs_f64();
                let r = self.run(
                    plan,
                    tf,
                    Sampler::new(volume.dims, &buf, bricks, &occ),
                    1.0,
                    pi,
                    light_readback,
                );
                self.sanitized = buf;
                r.map(|mut f| {
                    f.upload_s = upload_s;
                    f
                })
            }
        };
        self.occupancy = occ;
        out.map(|mut f| {
            f.non_finite_voxels = non_finite;
            f
        })
    }

    /// The frame on voxels of type `T`, whose largest raw value is `raw_max` (normalised 1).
    fn run<T: Voxel>(
        &mut self,
        plan: &FramePlan,
        tf: &TfTable,
        vol: Sampler<'_, T>,
        raw_max: f32,
        pi: Option<&PreintegrationTable>,
        light_readback: bool,
    ) -> Result<CpuFrame, RenderError> {
        let to_table = (SEGMENT_TABLE_SIZE - 1) as f32 / raw_max;
        let to_pi = pi.map_or(0.0, |t| (t.size - 1) as f32) / raw_max;
        let has_light = plan.method.is_slice_based() && plan.light.is_some();
        let (nx, ny) = if has_light {
            (plan.grid.nx as usize, plan.grid.ny as usize)
        } else {
            (0, 0)
        };
        // Padding of L' rows: the largest shift plus kernel half-width of any step.
        let pad = plan
            .steps
            .iter()
            .map(|s| s.offset[0].unsigned_abs() as usize + s.passes as usize)
            .max()
            .unwrap_or(0)
            + 1;
        let max_passes = plan.steps.iter().map(|s| s.passes).max().unwrap_or(0) as usize;
        while self.weights.len() <= max_passes {
            let p = self.weights.len() as u32;
            self.weights
                .push(binomial(p).into_iter().map(|w| w as f32).collect());
        }
        self.layout(plan, has_light, nx, ny, pad);
        let tables = self
            .tables
            .as_ref()
            .ok_or_else(|| RenderError::InvalidScene {
                field: "transfer_function".into(),
                message: "segment tables missing".into(),
            })?;
        let light = plan.light.as_ref();
        let ctx = Ctx {
            plan,
            tf,
            cls: Classifier {
                vol,
                tables,
                to_table,
                isa: self.isa,
            },
            to_pi,
            to_unit: 1.0 / raw_max,
            pi,
            weights: &self.weights,
            nx,
            ny,
            pad,
            count: plan.n_sub as usize + 1 + usize::from(pi.is_some()),
            ftb: plan.front_to_back,
            eps: plan.eps_t as f32,
            ka: plan.ambient as f32,
            rad: light.map_or([0.0; 3], |l| l.radiance.map(|r| r as f32)),
            path_scale: light.map_or(1.0, |l| l.path_scale as f32),
            timing: self.stage_timing,
        };
        let mut light_out = None;
        if !plan.method.is_slice_based() {
            self.bands
                .par_iter_mut()
                .for_each(|b| raycast::raycast(&ctx, b));
        } else if !has_light {
            for job in &plan.eye_jobs {
                let slab = Slab::new(plan, job.q);
                self.bands.par_iter_mut().for_each(|b| {
                    let t0 = ctx.timing.then(Instant::now);
                    let Band {
                        acc,
                        p0,
                        p1,
                        times,
                        scratch,
                        ..
                    } = b;
                    for py in *p0..*p1 {
                        eye::eye_composite(
                            &ctx,
                            &slab,
                            Shade::Ambient,
                            py,
                            *p0,
                            acc,
                            scratch,
                            None,
                            None,
                        );
                    }
                    if let Some(t0) = t0 {
                        times.eye += t0.elapsed().as_secs_f64();
                    }
                });
            }
        } else {
            let shade = if plan.fidelity == Fidelity::Paper {
                Shade::Front
            } else {
                Shade::Local
            };
            let mut jobs = plan.eye_jobs.iter().peekable();
            let last = plan.steps.len().saturating_sub(1);
            for (si, step) in plan.steps.iter().enumerate() {
                let slab = Slab::new(plan, step.q);
                // A band keeps this step's L_q and the previous one's: the jobs read those.
                let eye = jobs.next_if(|j| j.ready == si).map(|j| {
                    debug_assert!(j.light + 1 >= si && j.next.is_none_or(|n| n == si));
                    let shade = if j.next.is_some() { Shade::Lerp } else { shade };
                    (Slab::new(plan, j.q), shade)
                });
                let work = StepWork {
                    step: *step,
                    slab,
                    eye,
                    keep_for_next: plan.need_next && step.occupied,
                    write_lq: light_readback && si == last,
                };
                let parity = si % 2;
                let [a, b] = &mut self.outs;
                let (read, write) = if parity == 0 { (&*a, b) } else { (&*b, a) };
                let row_loc = &self.row_loc;
                self.bands
                    .par_iter_mut()
                    .zip(write.par_iter_mut())
                    .for_each(|(band, out)| {
                        run_step(&ctx, &work, parity, band, read, row_loc, out);
                    });
            }
            if light_readback && !plan.steps.is_empty() {
                let written = &self.outs[((plan.steps.len() - 1) % 2) ^ 1];
                let mut l = Vec::with_capacity(nx * ny);
                for rows in written {
                    for r in 0..rows.rows as usize {
                        let row = &rows.data[r * ctx.stride()..(r + 1) * ctx.stride()];
                        l.extend_from_slice(&row[pad..pad + nx]);
                    }
                }
                light_out = Some(l);
            }
        }
        let rgba = self.finalize(plan);
        let mut times = StageSeconds::default();
        for b in &mut self.bands {
            times.add(&b.times);
            b.times = StageSeconds::default();
        }
        Ok(CpuFrame {
            rgba,
            light: light_out,
            non_finite_voxels: 0,
            upload_s: 0.0,
            stage_s: times,
        })
    }

    /// Sizes the bands and buffers for this frame (no allocation when the frame is like the last).
    fn layout(&mut self, plan: &FramePlan, has_light: bool, nx: usize, ny: usize, pad: usize) {
        let (w, h) = (plan.width, plan.height);
        let threads = rayon::current_num_threads().max(1) as u32;
        let nb = (h / MIN_BAND_ROWS).clamp(1, threads * BANDS_PER_THREAD);
        self.bands.resize_with(nb as usize, Band::default);
        for o in &mut self.outs {
            o.resize_with(nb as usize, LightRows::default);
        }
        // Grid rows follow the pixel rows: grid row of a pixel row at mid depth.
        let grid_row = |py: u32| -> u32 {
            if !has_light {
                return 0;
            }
            let z = plan.plane_z(plan.n_slabs / 2);
            let s = plan.scale(z);
            let hh = f64::from(h) * 0.5;
            let gy = hh + (f64::from(py) + 0.5 - hh) * s - f64::from(plan.grid.y0) - 0.5;
            gy.floor().clamp(0.0, ny as f64) as u32
        };
        let stride = nx + 2 * pad;
        self.row_loc.clear();
        self.row_loc.resize(ny, (0, 0));
        for (bi, band) in self.bands.iter_mut().enumerate() {
            let bi32 = bi as u32;
            band.p0 = h * bi32 / nb;
            band.p1 = h * (bi32 + 1) / nb;
            band.g0 = if bi == 0 { 0 } else { grid_row(band.p0) };
            band.g1 = if bi32 + 1 == nb {
                ny as u32
            } else {
                grid_row(band.p1)
            };
            let pixels = (band.p1 - band.p0) as usize * w as usize;
            let acc = &mut band.acc;
            for c in &mut acc.c {
                c.clear();
                c.resize(pixels, 0.0);
            }
            acc.t.clear();
            acc.t.resize(pixels, 1.0);
            acc.live.clear();
            acc.live.resize((band.p1 - band.p0) as usize, (0, w));
            band.times = StageSeconds::default();
            for y in band.g0..band.g1 {
                self.row_loc[y as usize] = (bi32, y - band.g0);
            }
        }
        // Bands' grid rows are monotone, so they tile [0, ny).
        for o in &mut self.outs {
            for (band, rows) in self.bands.iter().zip(o.iter_mut()) {
                rows.g0 = band.g0;
                rows.rows = band.g1 - band.g0;
                rows.data.clear();
                rows.data.resize(rows.rows as usize * stride, 1.0);
            }
        }
    }

    fn finalize(&self, plan: &FramePlan) -> Vec<f32> {
        let w = plan.width as usize;
        let bg = plan.background.map(|v| v as f32);
        let mut out = vec![0.0f32; w * plan.height as usize * 4];
        let mut px = out.chunks_exact_mut(4);
        for b in &self.bands {
            let a = &b.acc;
            let planes = a.c[0].iter().zip(&a.c[1]).zip(&a.c[2]).zip(&a.t);
            // The band's planes first: when they end, the next pixel is not taken.
            for ((((&r, &g), &bl), &t), o) in planes.zip(px.by_ref()) {
                o.copy_from_slice(&[r + t * bg[0], g + t * bg[1], bl + t * bg[2], 1.0 - t]);
            }
        }
        out
    }
}

/// A frame of the CPU path.
#[derive(Debug)]
pub struct CpuFrame {
    pub rgba: Vec<f32>,
    pub light: Option<Vec<f32>>,
    pub non_finite_voxels: u64,
    pub upload_s: f64,
    pub stage_s: StageSeconds,
}

/// One band's part of one step: gather `L_q` for the rows it needs, composite the eye samples
/// of its pixel rows, attenuate its light rows into `L'_q`.
fn run_step<T: Voxel>(
    ctx: &Ctx<'_, T>,
    work: &StepWork,
    parity: usize,
    band: &mut Band,
    read: &[LightRows],
    row_loc: &[(u32, u32)],
    out: &mut LightRows,
) {
    let cur = parity;
    // Rows of L_q this band needs: its own light rows, and what the bilinear light reads of
    // its pixel rows touch (this step's eye, and with paper SCS the next step's).
    let mut lo = band.g0 as i32;
    let mut hi = band.g1 as i32 - 1;
    let mut widen = |r: (i32, i32)| {
        lo = lo.min(r.0);
        hi = hi.max(r.1);
    };
    if let Some((es, _)) = &work.eye {
        widen(eye::eye_rows(ctx, es, work.slab.frac[1], band.p0, band.p1));
    }
    if work.keep_for_next {
        widen(eye::eye_rows(
            ctx,
            &work.slab,
            work.slab.frac[1],
            band.p0,
            band.p1,
        ));
    }
    let lo = lo.max(-1);
    let hi = hi.min(ctx.ny as i32 + 1).max(lo);
    let t0 = ctx.timing.then(Instant::now);
    {
        let Band { lq, tmp, .. } = band;
        light::light_propagate(ctx, &work.step, read, row_loc, &mut lq[cur], (lo, hi), tmp);
    }
    let t1 = ctx.timing.then(Instant::now);
    if let Some((es, shade)) = &work.eye {
        // The eye reads the light through shared references while it writes the accumulator.
        let Band {
            acc,
            p0,
            p1,
            lq,
            scratch,
            ..
        } = band;
        let (front, next): (&RowBuf, Option<&RowBuf>) = match shade {
            Shade::Lerp => (&lq[1 - cur], Some(&lq[cur])),
            _ => (&lq[cur], None),
        };
        for py in *p0..*p1 {
            eye::eye_composite(ctx, es, *shade, py, *p0, acc, scratch, Some(front), next);
        }
    }
    let t2 = ctx.timing.then(Instant::now);
    let stride = ctx.stride();
    for (r, my) in (band.g0..band.g1).enumerate() {
        let dst = &mut out.data[r * stride + ctx.pad..r * stride + ctx.pad + ctx.nx];
        let src = &band.lq[cur].row(my as i32)[1..=ctx.nx];
        dst.copy_from_slice(src);
        if work.step.occupied && !work.write_lq {
            light::light_attenuate(ctx, &work.slab, my, dst, &mut band.scratch);
        }
    }
    if let (Some(t0), Some(t1), Some(t2)) = (t0, t1, t2) {
        band.times.gather += t1.duration_since(t0).as_secs_f64();
        band.times.eye += t2.duration_since(t1).as_secs_f64();
        band.times.attenuate += t2.elapsed().as_secs_f64();
    }
}
