//! The production CPU path: executes a [`FramePlan`] in f32, fast enough to be live on a machine
//! without a GPU. It has the stages of the GPU path and of the f64 [`crate::reference`], with the
//! same names (`light_propagate`, `light_attenuate`, `eye_composite`, `raycast`), the same plan
//! and the same model; the tests hold it to the reference (≤ 0.5/255 mean, ≤ 4/255 max on 8-bit
//! sRGB for every method, fidelity mode, light side, projection and crop).
//!
//! Where the time goes and what keeps it short (measured in the renderer README):
//! - voxels are read from the volume's own u8 / u16 storage (an f32 volume gets one sanitising
//!   copy per frame; a u8 volume one copy with its rows interleaved in pairs, so that one 4-byte
//!   read holds 4 of the 8 taps); the position is clamped once, so the taps need no clamps;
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

//! - several lights, RGB buffers and a second slicing pass (lights from both hemispheres) run
//!   the same stages per light and channel; the one-white-light case keeps its own kernels, so
//!   it pays nothing for them.

mod classify;
mod composite;
mod eye;
mod light;
mod raycast;
mod sampler;
mod tables;

pub use classify::{CHUNK, Classifier, EyeChunk, Isa, Line};
use sampler::segment_mask;
pub use sampler::{Sampler, Voxel, occupancy_mask, row_pairs, span};
pub use tables::{SEGMENT_TABLE_SIZE, SegmentTables, exp_neg, preintegrated};

use crate::plan::{FramePlan, Pass, SEGMENT_FREE_LENGTH, Step};
use crate::preintegration::PreintegrationTable;
use crate::reference::binomial;
use crate::scene::{Fidelity, MAX_LIGHTS, MAX_SUBSAMPLES};
use crate::tf_table::TfTable;
use crate::{FrameInputs, RenderError, StageSeconds};
use multiversion::multiversion;
use protocol::Voxels;
use rayon::prelude::*;
use std::time::Instant;

/// Lattice points a slab samples at most: `n + 1` eye samples and, for PI, the far end.
const MAX_LATTICE: usize = MAX_SUBSAMPLES as usize + 2;
/// Pixel rows per band at least: a band recomputes one or two light rows of halo.
const MIN_BAND_ROWS: u32 = 8;
/// Bands per worker thread, so that work stealing evens out the uneven footprint. Eight beat
/// four by about 4 % on ICS and 8–12 % on the Phong ray caster (128³ heart, 256² and 512², two
/// threads, interleaved runs); two were 5 % slower than four.
const BANDS_PER_THREAD: u32 = 8;

/// Light rows `[r0, r0 + rows)` of one band, `width = nx + 3` cells each: grid columns
/// `−1 ..= nx + 1`, the outer ones held at 1 (reads outside the light buffer return 1). An RGB
/// buffer holds its channels as consecutive planes of `plane` values.
#[derive(Debug, Default)]
struct RowBuf {
    data: Vec<f32>,
    r0: i32,
    rows: usize,
    width: usize,
    nx: usize,
    ny: usize,
    /// Values per channel plane (`rows · width`).
    plane: usize,
}

impl RowBuf {
    #[inline(always)]
    fn row(&self, p: usize, r: i32) -> &[f32] {
        let i = p * self.plane + (r - self.r0) as usize * self.width;
        &self.data[i..i + self.width]
    }

    /// Bilinear read of plane `p` at continuous cell coordinate `(gx, gy)` (cell centres at
    /// integers), 1 outside the light buffer — as the reference's `light_read`.
    #[inline(always)]
    fn read(&self, p: usize, gx: f32, gy: f32) -> f32 {
        let x = gx.max(-1.0).min(self.nx as f32);
        let y = gy.max(-1.0).min(self.ny as f32);
        // x + 1 ≥ 0: truncation is the floor (and no call to libm's floorf).
        let (xi, yi) = ((x + 1.0) as i32 - 1, (y + 1.0) as i32 - 1);
        let (fx, fy) = (x - xi as f32, y - yi as f32);
        let col = (xi + 1) as usize;
        let row = ((yi - self.r0).max(0) as usize).min(self.rows.saturating_sub(2));
        let base = p * self.plane;
        let a = &self.data[base + row * self.width + col..base + row * self.width + col + 2];
        let b = &self.data
            [base + (row + 1) * self.width + col..base + (row + 1) * self.width + col + 2];
        let top = a[0] + fx * (a[1] - a[0]);
        let bot = b[0] + fx * (b[1] - b[0]);
        top + fy * (bot - top)
    }

    /// [`RowBuf::read`] of plane `p` at `(gx0 + j/per_cell, gy)` for `j < out.len() ≤ CHUNK`
    /// (a light cell spans `per_cell` pixels): per residue of `j` a run of cells one apart.
    fn read_pixels(&self, p: usize, gx0: f32, gy: f32, per_cell: usize, out: &mut [f32]) {
        if per_cell <= 1 {
            return self.read_run(p, gx0, gy, out);
        }
        let n = out.len();
        if per_cell == 2 && self.read_halves(p, gx0, gy, out) {
            return;
        }
        let step = 1.0 / per_cell as f32;
        let mut run = [0f32; CHUNK];
        for r in 0..per_cell.min(n) {
            let m = (n - r).div_ceil(per_cell);
            self.read_run(p, gx0 + r as f32 * step, gy, &mut run[..m]);
            for (o, &v) in out[r..].iter_mut().step_by(per_cell).zip(&run[..m]) {
                *o = v;
            }
        }
    }

    /// [`RowBuf::read_pixels`] of cells two pixels wide in one pass over one row pair, when
    /// no read is clamped (else `false`, nothing written).
    fn read_halves(&self, p: usize, gx0: f32, gy: f32, out: &mut [f32]) -> bool {
        let n = out.len();
        let last = gx0 + (n as f32 - 1.0) * 0.5;
        let Some(rows) = self.row_pair(p, gx0, last, gy).filter(|_| n >= 2) else {
            return false;
        };
        let x1 = gx0 + 0.5;
        let xi1 = (x1 + 1.0) as i32 - 1;
        let m = n.div_ceil(2);
        let (a, b) = rows.cells(&self.data, self.width, m + 2);
        // The odd pixels' cells start `xi1 − xi` (0 or 1) cells further on.
        let fx = [rows.fx, x1 - xi1 as f32];
        bilinear_halves(a, b, fx, (xi1 - rows.xi) as usize, rows.fy, out);
        true
    }

    /// Where reads of plane `p` at `x ∈ [gx0, last]`, `gy` lie when none is clamped: the row
    /// pair, the first cell and the weights (`None` where some read would be clamped).
    fn row_pair(&self, p: usize, gx0: f32, last: f32, gy: f32) -> Option<RowPair> {
        let y = gy.max(-1.0).min(self.ny as f32);
        let yi = (y + 1.0) as i32 - 1;
        let row = yi - self.r0;
        if gx0 < -1.0 || last >= self.nx as f32 || row < 0 || row as usize + 2 > self.rows {
            return None;
        }
        let xi = (gx0 + 1.0) as i32 - 1;
        Some(RowPair {
            at: p * self.plane + row as usize * self.width + (xi + 1) as usize,
            xi,
            fx: gx0 - xi as f32,
            fy: y - yi as f32,
        })
    }

    /// [`RowBuf::read`] of plane `p` at `(gx0 + j, gy)` for `j < out.len()`: one row pair and
    /// one set of weights when no read is clamped (contiguous, vectorisable), else read by read.
    fn read_run(&self, p: usize, gx0: f32, gy: f32, out: &mut [f32]) {
        let n = out.len();
        let last = gx0 + n as f32 - 1.0;
        match self.row_pair(p, gx0, last, gy).filter(|_| n > 0) {
            Some(rows) => {
                let (a, b) = rows.cells(&self.data, self.width, n + 1);
                bilinear_run(a, b, rows.fx, rows.fy, out);
            }
            None => {
                for (j, o) in out.iter_mut().enumerate() {
                    *o = self.read(p, gx0 + j as f32, gy);
                }
            }
        }
    }
}

/// Unclamped reads along a light row ([`RowBuf::row_pair`]): the index of the first cell in
/// the upper row, that cell's column `xi`, and the bilinear weights of the first read.
struct RowPair {
    at: usize,
    xi: i32,
    fx: f32,
    fy: f32,
}

impl RowPair {
    /// `len` cells of the upper and of the lower row from the first cell.
    fn cells<'a>(&self, data: &'a [f32], width: usize, len: usize) -> (&'a [f32], &'a [f32]) {
        (
            &data[self.at..self.at + len],
            &data[self.at + width..self.at + width + len],
        )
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

/// `out[2i]` = bilinear of rows `a`, `b` at `(i + fx[0], fy)`, `out[2i + 1]` at
/// `(i + s + fx[1], fy)` (rows `out.len()/2 + 2` long, `s ≤ 1`, `out.len() ≤ CHUNK`): the rows
/// blended first, then each half of the pixels from the blend, then the halves interleaved,
/// each a contiguous loop.
#[multiversion(targets("x86_64+avx2+fma"))]
fn bilinear_halves(a: &[f32], b: &[f32], fx: [f32; 2], s: usize, fy: f32, out: &mut [f32]) {
    const HALF: usize = CHUNK / 2 + 2;
    let m = out.len().div_ceil(2);
    let mut v = [0f32; HALF];
    for ((v, &a), &b) in v[..m + 2].iter_mut().zip(&a[..m + 2]).zip(&b[..m + 2]) {
        *v = a + fy * (b - a);
    }
    let (mut even, mut odd) = ([0f32; HALF], [0f32; HALF]);
    let (v0, v1, w0, w1) = (&v[..m], &v[1..m + 1], &v[s..s + m], &v[s + 1..s + 1 + m]);
    for i in 0..m {
        even[i] = v0[i] + fx[0] * (v1[i] - v0[i]);
        odd[i] = w0[i] + fx[1] * (w1[i] - w0[i]);
    }
    for ((o, &e), &d) in out.chunks_exact_mut(2).zip(&even[..m]).zip(&odd[..m]) {
        o[0] = e;
        o[1] = d;
    }
    if out.len() % 2 == 1 {
        out[2 * m - 2] = even[m - 1];
    }
}

/// The outgoing light `L'` of one band's grid rows `[g0, g0 + rows)` of one light, each row
/// `pad + nx + pad` cells with the pads held at 1; RGB: three planes of `plane` values.
#[derive(Debug, Default)]
struct LightRows {
    data: Vec<f32>,
    g0: u32,
    rows: u32,
    plane: usize,
}

/// One band's outgoing light, every light of the pass.
#[derive(Debug, Default)]
struct BandOut {
    lights: [LightRows; MAX_LIGHTS],
}

/// The premultiplied colour and transmittance `[C, T]` of one band's pixel rows.
#[derive(Debug, Default)]
struct Acc {
    c: [Vec<f32>; 3],
    t: Vec<f32>,
    /// Per row, the pixels that may still take samples (front to back: trimmed as rays
    /// terminate).
    live: Vec<(u32, u32)>,
    /// The colour of the frame's earlier passes (empty in a one-pass frame).
    carry: [Vec<f32>; 3],
    /// The first pass's transmittance, the frame's (empty in a one-pass frame).
    carry_t: Vec<f32>,
}

impl Acc {
    /// Moves the finished pass into `carry` and starts the next pass from `[C = 0, T = 1]`.
    fn next_pass(&mut self, width: u32) {
        let pixels = self.t.len();
        if self.carry_t.is_empty() {
            std::mem::swap(&mut self.carry_t, &mut self.t);
            for (c, k) in self.c.iter_mut().zip(&mut self.carry) {
                std::mem::swap(c, k);
            }
        } else {
            for (c, k) in self.c.iter().zip(&mut self.carry) {
                for (x, y) in k.iter_mut().zip(c) {
                    *x += y;
                }
            }
        }
        self.start_pass(pixels);
        self.live.fill((0, width));
    }

    /// `[C = 0, T = 1]` for `pixels` pixels.
    fn start_pass(&mut self, pixels: usize) {
        for c in &mut self.c {
            c.clear();
            c.resize(pixels, 0.0);
        }
        self.t.clear();
        self.t.resize(pixels, 1.0);
    }
}

/// A band's classified chunks: eye samples and raw values per lattice point (ray casting uses
/// six value runs for the gradient), light transmittances (three for an RGB buffer), the light
/// along a row, and the lights' summed radiance per channel.
#[derive(Debug)]
struct Scratch {
    eye: Vec<EyeChunk>,
    values: Vec<[f32; classify::CHUNK_LEN]>,
    light: [[f32; classify::CHUNK_LEN]; 3],
    lk: [f32; CHUNK],
    /// `Σ_l I_l,c · L_l,c` per pixel of a chunk (several lights or RGB).
    radiance: [[f32; CHUNK]; 3],
}

impl Default for Scratch {
    fn default() -> Self {
        Scratch {
            eye: vec![EyeChunk::default(); MAX_LATTICE],
            values: vec![[0.0; classify::CHUNK_LEN]; MAX_LATTICE.max(6)],
            light: [[0.0; classify::CHUNK_LEN]; 3],
            lk: [0.0; CHUNK],
            radiance: [[0.0; CHUNK]; 3],
        }
    }
}

/// One row band: its pixel rows, its light rows, its scratch and its stage times.
#[derive(Debug, Default)]
struct Band {
    p0: u32,
    p1: u32,
    /// Per light of the pass: its grid rows `[g0, g1)`.
    g: [(u32, u32); MAX_LIGHTS],
    acc: Acc,
    /// Per light: `L_q` rows for the current step and (paper SCS) the previous one.
    lq: [[RowBuf; 2]; MAX_LIGHTS],
    tmp: Vec<f32>,
    scratch: Scratch,
    times: StageSeconds,
}

/// Where a frame rendered in pieces ([`CpuBackend::render_units`]) stands. Its work units
/// are the steps of each slicing pass (the eye slabs of a pass without light) or, ray casting,
/// the row bands.
#[derive(Debug, Clone, Default)]
pub struct Cursor {
    /// The frame's buffers are laid out (false: the next call starts the frame).
    started: bool,
    pass: usize,
    /// The pass's buffers are laid out.
    entered: bool,
    /// Units of the pass done.
    unit: usize,
    /// Eye jobs of the pass taken.
    job: usize,
    /// Lights of the passes done (the index of this pass's first light among the frame's).
    first_light: usize,
    done: u32,
    /// Non-finite f32 voxels replaced by 0 (counted when the frame started).
    non_finite: u64,
    /// The light buffers read back from the passes done.
    light: Vec<Vec<f32>>,
}

impl Cursor {
    /// Units done so far.
    pub fn done(&self) -> u32 {
        self.done
    }
}

/// The production CPU renderer and every buffer it reuses across frames.
#[derive(Debug)]
pub struct CpuBackend {
    bands: Vec<Band>,
    /// `L'` ping-pong: one `BandOut` per band in each.
    outs: [Vec<BandOut>; 2],
    /// Per light: grid row → (band, row within the band's `LightRows`).
    row_loc: [Vec<(u32, u32)>; MAX_LIGHTS],
    tables: Option<SegmentTables>,
    /// f32 volumes: the sanitised copy (NaN/Inf → 0, clamped to [0, 1]).
    sanitized: Vec<f32>,
    /// u8 volumes: the frame's row pairs ([`sampler::row_pairs`]).
    pairs: Vec<u8>,
    /// Binomial weights of `p` 1-2-1 passes, index `p`.
    weights: Vec<Vec<f32>>,
    /// The frame's occupancy as the mask the samplers read.
    occupancy: Vec<i32>,
    /// Pre-integrated frames: the segment-free bricks as a mask ([`segment_mask`]).
    segments: Vec<i32>,
    isa: Isa,
    stage_timing: bool,
    segment_skipping: bool,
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

/// The depths of one slab's lattice points and what the light grids look like there.
#[derive(Debug, Clone, Copy)]
struct Slab {
    q: u32,
    z: [f64; MAX_LATTICE],
    /// Perspective scale of plane pixel coordinates at each lattice point (1 orthographic).
    s: [f64; MAX_LATTICE],
    /// Per light of the pass, `frac(q·δ)`: where its `L_q` is read.
    frac: [[f64; 2]; MAX_LIGHTS],
}

impl Slab {
    fn new(plan: &FramePlan, pass: &Pass, q: u32) -> Slab {
        let z0 = pass.plane_z(q);
        let dz = pass.travel_sign() * plan.d / f64::from(plan.n_sub + 1);
        let z: [f64; MAX_LATTICE] = std::array::from_fn(|i| z0 + dz * i as f64);
        let mut frac = [[0.0; 2]; MAX_LIGHTS];
        for (f, l) in frac.iter_mut().zip(&pass.lights) {
            *f = l.frac(q);
        }
        Slab {
            q,
            z,
            s: z.map(|z| plan.view.scale(z)),
            frac,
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

/// One light of the pass as the bands see it.
#[derive(Debug, Clone, Copy, Default)]
struct LightCtx {
    nx: usize,
    ny: usize,
    /// Padding (cells) on each side of an `L'` row.
    pad: usize,
    rad: [f32; 3],
    path_scale: f32,
    /// The light's segment tables (its index among the frame's lights).
    table: usize,
}

impl LightCtx {
    fn stride(&self) -> usize {
        self.nx + 2 * self.pad
    }
}

/// Whether a pre-integrated frame may leave the ends of its segments in segment-free bricks
/// unsampled: some brick is, and every segment (eye and light, in index space) is at most
/// [`SEGMENT_FREE_LENGTH`] long.
fn segments_may_skip(plan: &FramePlan) -> bool {
    if !plan.occupancy.segment_free.contains(&true) {
        return false;
    }
    let step = plan.d / f64::from(plan.n_sub + 1);
    let v = &plan.view;
    // A perspective ray crosses the slab planes obliquely, at most at the viewport's corner.
    let eye = if v.perspective {
        let corner = v.pixel * 0.5 * f64::from(v.width).hypot(f64::from(v.height));
        step * (1.0 + (corner / v.cam_dist).powi(2)).sqrt()
    } else {
        step
    };
    let light = plan
        .passes
        .iter()
        .flat_map(|p| &p.lights)
        .map(|l| step / l.dir[2].abs())
        .fold(0.0, f64::max);
    eye.max(light) <= SEGMENT_FREE_LENGTH
}

/// Everything a band reads and nobody writes during a pass.
struct Ctx<'a, T> {
    plan: &'a FramePlan,
    pass: &'a Pass,
    tf: &'a TfTable,
    cls: Classifier<'a, T>,
    /// The pre-integrated segment ends' classifier: with `skip`, its sampler reads the
    /// segment-free bricks ([`Classifier::segment_values`]).
    seg: Classifier<'a, T>,
    /// Raw voxel value → pre-integration table coordinate.
    to_pi: f32,
    /// Raw voxel value → normalised scalar in [0, 1].
    to_unit: f32,
    pi: Option<&'a PreintegrationTable>,
    weights: &'a [Vec<f32>],
    /// The pass's lights (the first `n_lights`).
    lights: [LightCtx; MAX_LIGHTS],
    n_lights: usize,
    /// Values per light-buffer cell (1 also without light).
    channels: usize,
    /// Several lights or an RGB buffer: the general shading (one scalar light keeps its own).
    general: bool,
    /// Lattice points per slab (n + 1, or n + 2 with PI).
    count: usize,
    ftb: bool,
    eps: f32,
    /// The ambient term of this pass (`k_a`, or 0 in a second pass) and `1 − k_a`.
    ka: f32,
    kd: f32,
    timing: bool,
}

impl<T> Ctx<'_, T> {
    /// The pre-integration table coordinates `(front, back)` of the segment from raw value `a`
    /// to raw value `b` (in slab order), or `None` when it integrates to 0: an end in a
    /// segment-free brick (NaN), or a scalar range the TF leaves transparent.
    #[inline(always)]
    fn pi_segment(&self, a: f32, b: f32) -> Option<(f32, f32)> {
        if a.is_nan()
            || b.is_nan()
            || !self.tf.any_opaque(
                f64::from(a.min(b) * self.to_unit),
                f64::from(a.max(b) * self.to_unit),
            )
        {
            return None;
        }
        let (sf, sb) = if self.ftb { (a, b) } else { (b, a) };
        Some((sf * self.to_pi, sb * self.to_pi))
    }
}

impl Default for CpuBackend {
    fn default() -> Self {
        CpuBackend {
            bands: Vec::new(),
            outs: Default::default(),
            row_loc: Default::default(),
            tables: None,
            sanitized: Vec::new(),
            pairs: Vec::new(),
            weights: Vec::new(),
            occupancy: Vec::new(),
            segments: Vec::new(),
            isa: Isa::detect(),
            stage_timing: false,
            segment_skipping: true,
        }
    }
}

impl CpuBackend {
    pub fn new() -> CpuBackend {
        CpuBackend::default()
    }

    /// The instruction set the kernels use (the widest the CPU has).
    pub fn isa(&self) -> Isa {
        self.isa
    }

    /// Forces narrower kernels (tests and benchmarks compare them); an instruction set the CPU
    /// lacks gives the widest it has below it.
    pub fn set_isa(&mut self, isa: Isa) {
        self.isa = isa.at_most();
    }

    /// Whether pre-integrated frames leave segment ends in segment-free bricks unsampled
    /// (default on; the image is the same either way, which the tests check with this switch).
    pub fn set_segment_skipping(&mut self, on: bool) {
        self.segment_skipping = on;
    }

    /// Measure the time of each stage (a clock read per band and stage; the benchmark turns it
    /// on, the server leaves it off).
    pub fn set_stage_timing(&mut self, on: bool) {
        self.stage_timing = on;
    }

    /// Renders `plan`: linear RGBA (background composited, alpha = 1 − T), the last light
    /// buffer `L_q` of every light when `light_readback`, the number of non-finite f32 voxels
    /// replaced by 0, and the stage times.
    pub fn render(
        &mut self,
        inputs: &FrameInputs<'_>,
        light_readback: bool,
    ) -> Result<CpuFrame, RenderError> {
        let mut cursor = Cursor::default();
        self.render_units(inputs, light_readback, &mut cursor, u32::MAX)?
            .ok_or_else(|| RenderError::InvalidScene {
                field: "plan".into(),
                message: "the frame did not finish".into(),
            })
    }

    /// The work units of `plan` ([`Cursor`]): the steps of its slicing passes (the eye slabs
    /// of a pass without light), or the row bands of a ray-cast frame.
    pub fn units(plan: &FramePlan) -> u32 {
        if !plan.method.is_slice_based() {
            return Self::band_count(plan.view.height) * plan.passes.len() as u32;
        }
        plan.passes
            .iter()
            .map(|p| {
                if p.has_light() {
                    p.steps.len()
                } else {
                    p.eye_jobs.len()
                }
            })
            .sum::<usize>() as u32
    }

    fn band_count(height: u32) -> u32 {
        let threads = rayon::current_num_threads().max(1) as u32;
        (height / MIN_BAND_ROWS).clamp(1, threads * BANDS_PER_THREAD)
    }

    /// Renders at most `max_units` more work units of `plan` from where `cursor` stands, and
    /// the frame when its last unit is done (else `None`). The frame's state (accumulators,
    /// light buffers) stays in this backend between calls, so a long frame can be rendered in
    /// pieces between other work; the backend must render nothing else until it is done (a
    /// new cursor starts over). The inputs must be the same in every call of one cursor.
    pub fn render_units(
        &mut self,
        inputs: &FrameInputs<'_>,
        light_readback: bool,
        cursor: &mut Cursor,
        max_units: u32,
    ) -> Result<Option<CpuFrame>, RenderError> {
        // The units run on the pool's threads, the calling thread waits once: called from
        // outside the pool, every parallel step would otherwise be handed to the pool and
        // waited for on its own (two thread switches a slice).
        rayon::scope(|_| self.render_units_here(inputs, light_readback, cursor, max_units))
    }

    fn render_units_here(
        &mut self,
        inputs: &FrameInputs<'_>,
        light_readback: bool,
        cursor: &mut Cursor,
        max_units: u32,
    ) -> Result<Option<CpuFrame>, RenderError> {
        let (plan, volume, tf) = (inputs.plan, inputs.volume, inputs.tf);
        let (tf_version, pi) = (inputs.tf_version, inputs.pi);
        let delta = if plan.method.is_slice_based() {
            plan.d / f64::from(plan.n_sub + 1)
        } else {
            plan.d
        };
        let spec = tables::LightTables {
            path_scales: plan.lights().map(|l| l.path_scale),
            channels: plan.channels,
            own_extinction: plan.light_extinction,
        };
        if !self
            .tables
            .as_ref()
            .is_some_and(|t| t.is_for(tf_version, delta, &spec))
        {
            self.tables = Some(SegmentTables::build_for(tf, tf_version, delta, spec));
        }
        // The occupancy mask, an f32 volume's sanitised copy and a u8 volume's row pairs are
        // made once per frame: later pieces of a frame in pieces reuse them (same plan, same
        // volume). The copies are the frame's upload.
        let fresh = !cursor.started;
        let t_up = Instant::now();
        let mut non_finite = 0;
        let mut occ = std::mem::take(&mut self.occupancy);
        let mut seg = std::mem::take(&mut self.segments);
        let skip = plan.pipeline.empty_space_skipping;
        let seg_skip = self.segment_skipping && pi.is_some() && segments_may_skip(plan);
        if fresh {
            occupancy_mask(&plan.occupancy, &mut occ);
            if seg_skip {
                segment_mask(&plan.occupancy, &mut seg);
            }
        }
        let segments = seg_skip.then_some(&seg[..]);
        let bricks = plan.occupancy.bricks;
        // The frame through sampler `s` whose largest raw value is `max`.
        macro_rules! run {
            ($s:expr, $max:expr) => {
                self.run(
                    plan,
                    tf,
                    $s,
                    skip,
                    segments,
                    $max,
                    pi,
                    light_readback,
                    cursor,
                    max_units,
                )
            };
        }
        let (out, upload_s) = match &volume.voxels {
            Voxels::U8(v) => {
                // Only the SIMD kernels read the row pairs; the scalar ones get none.
                let mut pairs = std::mem::take(&mut self.pairs);
                if !self.isa.simd() {
                    pairs.clear();
                } else if fresh {
                    sampler::row_pairs(volume.dims, v, &mut pairs);
                }
                let upload_s = t_up.elapsed().as_secs_f64();
                let r = run!(
                    Sampler::new(volume.dims, v, bricks, &occ).with_row_pairs(&pairs),
                    255.0
                );
                self.pairs = pairs;
                (r, Some(upload_s))
            }
            Voxels::U16(v) => (
                run!(Sampler::new(volume.dims, v, bricks, &occ), 65535.0),
                None,
            ),
            Voxels::F32(v) => {
                let mut buf = std::mem::take(&mut self.sanitized);
                if fresh {
                    buf.clear();
                    buf.extend(v.iter().map(|&x| {
                        if x.is_finite() {
                            x.clamp(0.0, 1.0)
                        } else {
                            non_finite += 1;
                            0.0
                        }
                    }));
                }
                let upload_s = t_up.elapsed().as_secs_f64();
                let r = run!(Sampler::new(volume.dims, &buf, bricks, &occ), 1.0);
                self.sanitized = buf;
                (r, Some(upload_s))
            }
        };
        self.occupancy = occ;
        self.segments = seg;
        if fresh {
            cursor.non_finite = non_finite;
        }
        let non_finite = cursor.non_finite;
        out.map(|f| {
            f.map(|mut f| {
                f.non_finite_voxels = non_finite;
                if let Some(u) = upload_s {
                    f.upload_s = u;
                }
                f
            })
        })
    }

    /// The frame on voxels of type `T`, whose largest raw value is `raw_max` (normalised 1).
    #[allow(clippy::too_many_arguments)]
    fn run<T: Voxel>(
        &mut self,
        plan: &FramePlan,
        tf: &TfTable,
        vol: Sampler<'_, T>,
        skip: bool,
        segments: Option<&[i32]>,
        raw_max: f32,
        pi: Option<&PreintegrationTable>,
        light_readback: bool,
        cursor: &mut Cursor,
        max_units: u32,
    ) -> Result<Option<CpuFrame>, RenderError> {
        let to_table = (SEGMENT_TABLE_SIZE - 1) as f32 / raw_max;
        let to_pi = pi.map_or(0.0, |t| (t.size - 1) as f32) / raw_max;
        let max_passes = plan
            .passes
            .iter()
            .flat_map(|p| {
                p.steps
                    .iter()
                    .flat_map(move |s| s.gather[..p.lights.len()].iter().map(|g| g.passes))
            })
            .max()
            .unwrap_or(0) as usize;
        while self.weights.len() <= max_passes {
            let p = self.weights.len() as u32;
            self.weights
                .push(binomial(p).into_iter().map(|w| w as f32).collect());
        }
        if !cursor.started {
            self.layout_frame(plan);
            *cursor = Cursor {
                started: true,
                ..Cursor::default()
            };
        }
        let mut budget = max_units as usize;
        while let Some(pass) = plan.passes.get(cursor.pass) {
            let propagates = pass.has_light();
            let mut lights = [LightCtx::default(); MAX_LIGHTS];
            for (i, (lc, l)) in lights.iter_mut().zip(&pass.lights).enumerate() {
                // Padding of L' rows: the largest shift plus kernel half-width of any step.
                let pad = pass
                    .steps
                    .iter()
                    .map(|s| {
                        s.gather[i].offset[0].unsigned_abs() as usize + s.gather[i].passes as usize
                    })
                    .max()
                    .unwrap_or(0)
                    + 1;
                *lc = LightCtx {
                    nx: if propagates { l.grid.nx as usize } else { 0 },
                    ny: if propagates { l.grid.ny as usize } else { 0 },
                    pad,
                    rad: l.radiance.map(|r| r as f32),
                    path_scale: l.path_scale as f32,
                    table: cursor.first_light + i,
                };
            }
            let n_lights = pass.lights.len();
            let channels = plan.channels.max(1);
            if !cursor.entered {
                if cursor.pass > 0 {
                    for b in &mut self.bands {
                        b.acc.next_pass(plan.view.width);
                    }
                }
                self.layout_pass(
                    plan,
                    pass,
                    &lights[..if propagates { n_lights } else { 0 }],
                    channels,
                );
                cursor.entered = true;
            }
            let tables = self
                .tables
                .as_ref()
                .ok_or_else(|| RenderError::InvalidScene {
                    field: "transfer_function".into(),
                    message: "segment tables missing".into(),
                })?;
            let ctx = Ctx {
                plan,
                pass,
                tf,
                cls: Classifier {
                    vol,
                    tables,
                    to_table,
                    isa: self.isa,
                    skip,
                },
                seg: Classifier {
                    vol: segments.map_or(vol, |m| vol.with_mask(m)),
                    tables,
                    to_table,
                    isa: self.isa,
                    skip: segments.is_some(),
                },
                to_pi,
                to_unit: 1.0 / raw_max,
                pi,
                weights: &self.weights,
                lights,
                n_lights,
                channels,
                general: n_lights > 1 || channels > 1,
                count: plan.n_sub as usize + 1 + usize::from(pi.is_some()),
                ftb: pass.front_to_back,
                eps: plan.eps_t as f32,
                ka: if pass.ambient {
                    plan.ambient as f32
                } else {
                    0.0
                },
                kd: (1.0 - plan.ambient) as f32,
                timing: self.stage_timing,
            };
            let units = if !plan.method.is_slice_based() {
                self.bands.len()
            } else if propagates {
                pass.steps.len()
            } else {
                pass.eye_jobs.len()
            };
            let (from, to) = (cursor.unit, units.min(cursor.unit.saturating_add(budget)));
            if !plan.method.is_slice_based() {
                self.bands[from..to]
                    .par_iter_mut()
                    .for_each(|b| raycast::raycast(&ctx, b));
            } else if !propagates {
                for job in &pass.eye_jobs[from..to] {
                    let slab = Slab::new(plan, pass, job.q);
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
                        let es = eye::EyeSlab {
                            sl: &slab,
                            shade: Shade::Ambient,
                            lights: None,
                        };
                        eye::eye_composite(&ctx, es, *p0..*p1, acc, scratch);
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
                let last = pass.steps.len().saturating_sub(1);
                for si in from..to {
                    let step = &pass.steps[si];
                    let slab = Slab::new(plan, pass, step.q);
                    // A band keeps this step's L_q and the previous one's: the jobs read those.
                    let eye = pass
                        .eye_jobs
                        .get(cursor.job)
                        .filter(|j| j.ready == si)
                        .map(|j| {
                            debug_assert!(j.light + 1 >= si && j.next.is_none_or(|n| n == si));
                            cursor.job += 1;
                            let shade = if j.next.is_some() { Shade::Lerp } else { shade };
                            (Slab::new(plan, pass, j.q), shade)
                        });
                    let work = StepWork {
                        step: *step,
                        slab,
                        eye,
                        keep_for_next: pass.need_next && step.occupied,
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
            }
            budget -= to - from;
            cursor.unit = to;
            cursor.done += (to - from) as u32;
            if to < units {
                return Ok(None);
            }
            if plan.method.is_slice_based()
                && propagates
                && light_readback
                && !pass.steps.is_empty()
            {
                let written = &self.outs[((pass.steps.len() - 1) % 2) ^ 1];
                for (li, lc) in ctx.lights[..n_lights].iter().enumerate() {
                    let stride = lc.stride();
                    let mut l = Vec::with_capacity(lc.nx * lc.ny * channels);
                    for out in written {
                        let rows = &out.lights[li];
                        for r in 0..rows.rows as usize {
                            let row = |c: usize| {
                                let i = c * rows.plane + r * stride + lc.pad;
                                &rows.data[i..i + lc.nx]
                            };
                            if channels == 1 {
                                l.extend_from_slice(row(0));
                            } else {
                                let (pr, pg, pb) = (row(0), row(1), row(2));
                                for x in 0..lc.nx {
                                    l.extend_from_slice(&[pr[x], pg[x], pb[x]]);
                                }
                            }
                        }
                    }
                    cursor.light.push(l);
                }
            }
            cursor.first_light += n_lights;
            cursor.pass += 1;
            cursor.unit = 0;
            cursor.job = 0;
            cursor.entered = false;
        }
        let rgba = self.finalize(plan);
        let mut times = StageSeconds::default();
        for b in &mut self.bands {
            times.add(&b.times);
            b.times = StageSeconds::default();
        }
        // The frame is done: a next call starts a new one.
        cursor.started = false;
        Ok(Some(CpuFrame {
            rgba,
            light: std::mem::take(&mut cursor.light),
            non_finite_voxels: 0,
            upload_s: 0.0,
            stage_s: times,
        }))
    }

    /// Sizes the bands and their accumulators for this frame (no allocation when the frame is
    /// like the last).
    fn layout_frame(&mut self, plan: &FramePlan) {
        let (w, h) = (plan.view.width, plan.view.height);
        let nb = Self::band_count(h);
        self.bands.resize_with(nb as usize, Band::default);
        for o in &mut self.outs {
            o.resize_with(nb as usize, BandOut::default);
        }
        for (bi, band) in self.bands.iter_mut().enumerate() {
            let bi32 = bi as u32;
            band.p0 = h * bi32 / nb;
            band.p1 = h * (bi32 + 1) / nb;
            let pixels = (band.p1 - band.p0) as usize * w as usize;
            let acc = &mut band.acc;
            acc.start_pass(pixels);
            acc.live.clear();
            acc.live.resize((band.p1 - band.p0) as usize, (0, w));
            for c in &mut acc.carry {
                c.clear();
            }
            acc.carry_t.clear();
            band.times = StageSeconds::default();
        }
    }

    /// Sizes the light rows of `pass`'s lights: each light's grid rows follow the pixel rows
    /// (the grid row of a pixel row at mid depth), so each band owns a run of them.
    fn layout_pass(&mut self, plan: &FramePlan, pass: &Pass, lights: &[LightCtx], channels: usize) {
        let h = plan.view.height;
        let nb = self.bands.len() as u32;
        for (li, (lc, l)) in lights.iter().zip(&pass.lights).enumerate() {
            let ny = lc.ny;
            let grid_row = |py: u32| -> u32 {
                let z = pass.plane_z(plan.n_slabs / 2);
                let s = plan.view.scale(z);
                let hh = f64::from(h) * 0.5;
                let gy = l.grid_coord([0.0, hh + (f64::from(py) + 0.5 - hh) * s], [0.0; 2])[1];
                gy.floor().clamp(0.0, ny as f64) as u32
            };
            let row_loc = &mut self.row_loc[li];
            row_loc.clear();
            row_loc.resize(ny, (0, 0));
            for (bi, band) in self.bands.iter_mut().enumerate() {
                let bi32 = bi as u32;
                let g0 = if bi == 0 { 0 } else { grid_row(band.p0) };
                let g1 = if bi32 + 1 == nb {
                    ny as u32
                } else {
                    grid_row(band.p1)
                };
                band.g[li] = (g0, g1);
                for y in g0..g1 {
                    row_loc[y as usize] = (bi32, y - g0);
                }
            }
            // Bands' grid rows are monotone, so they tile [0, ny).
            let stride = lc.stride();
            for o in &mut self.outs {
                for (band, out) in self.bands.iter().zip(o.iter_mut()) {
                    let rows = &mut out.lights[li];
                    let (g0, g1) = band.g[li];
                    rows.g0 = g0;
                    rows.rows = g1 - g0;
                    rows.plane = rows.rows as usize * stride;
                    rows.data.clear();
                    rows.data.resize(rows.plane * channels, 1.0);
                }
            }
        }
    }

    fn finalize(&self, plan: &FramePlan) -> Vec<f32> {
        let w = plan.view.width as usize;
        let bg = plan.background.map(|v| v as f32);
        let mut out = vec![0.0f32; w * plan.view.height as usize * 4];
        let mut px = out.chunks_exact_mut(4);
        for b in &self.bands {
            let a = &b.acc;
            if a.carry_t.is_empty() {
                let planes = a.c[0].iter().zip(&a.c[1]).zip(&a.c[2]).zip(&a.t);
                // The band's planes first: when they end, the next pixel is not taken.
                for ((((&r, &g), &bl), &t), o) in planes.zip(px.by_ref()) {
                    o.copy_from_slice(&[r + t * bg[0], g + t * bg[1], bl + t * bg[2], 1.0 - t]);
                }
            } else {
                // Several passes: their colours add, the transmittance is the first pass's.
                let n = a.carry_t.len();
                for (i, o) in (0..n).zip(px.by_ref()) {
                    let t = a.carry_t[i];
                    let c: [f32; 3] = std::array::from_fn(|k| a.carry[k][i] + a.c[k][i]);
                    o.copy_from_slice(&[
                        c[0] + t * bg[0],
                        c[1] + t * bg[1],
                        c[2] + t * bg[2],
                        1.0 - t,
                    ]);
                }
            }
        }
        out
    }
}

/// A frame of the CPU path.
#[derive(Debug)]
pub struct CpuFrame {
    pub rgba: Vec<f32>,
    /// The last `L_q` of every light (cell-major, `channels` values per cell), when read back.
    pub light: Vec<Vec<f32>>,
    pub non_finite_voxels: u64,
    pub upload_s: f64,
    pub stage_s: StageSeconds,
}

/// The light buffers an eye composite reads: per light of the pass, `L_q` and (paper SCS)
/// `L_{q+1}`.
struct EyeLights<'a> {
    front: [&'a RowBuf; MAX_LIGHTS],
    next: Option<[&'a RowBuf; MAX_LIGHTS]>,
}

/// One band's part of one step: gather `L_q` of every light for the rows it needs, composite
/// the eye samples of its pixel rows, attenuate its light rows into `L'_q`.
fn run_step<T: Voxel>(
    ctx: &Ctx<'_, T>,
    work: &StepWork,
    parity: usize,
    band: &mut Band,
    read: &[BandOut],
    row_loc: &[Vec<(u32, u32)>; MAX_LIGHTS],
    out: &mut BandOut,
) {
    let cur = parity;
    let t0 = ctx.timing.then(Instant::now);
    for (li, lc) in ctx.lights[..ctx.n_lights].iter().enumerate() {
        // Rows of L_q this band needs: its own light rows, and what the bilinear light reads
        // of its pixel rows touch (this step's eye, and with paper SCS the next step's).
        let (g0, g1) = band.g[li];
        let mut lo = g0 as i32;
        let mut hi = g1 as i32 - 1;
        let mut widen = |r: (i32, i32)| {
            lo = lo.min(r.0);
            hi = hi.max(r.1);
        };
        if let Some((es, _)) = &work.eye {
            widen(eye::eye_rows(
                ctx,
                li,
                es,
                work.slab.frac[li][1],
                band.p0,
                band.p1,
            ));
        }
        if work.keep_for_next {
            widen(eye::eye_rows(
                ctx,
                li,
                &work.slab,
                work.slab.frac[li][1],
                band.p0,
                band.p1,
            ));
        }
        let lo = lo.max(-1);
        let hi = hi.min(lc.ny as i32 + 1).max(lo);
        let Band { lq, tmp, .. } = band;
        light::light_propagate(
            ctx,
            lc,
            li,
            &work.step,
            read,
            &row_loc[li],
            &mut lq[li][cur],
            (lo, hi),
            tmp,
        );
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
        let lights = match shade {
            Shade::Lerp => EyeLights {
                front: std::array::from_fn(|l| &lq[l][1 - cur]),
                next: Some(std::array::from_fn(|l| &lq[l][cur])),
            },
            _ => EyeLights {
                front: std::array::from_fn(|l| &lq[l][cur]),
                next: None,
            },
        };
        let es = eye::EyeSlab {
            sl: es,
            shade: *shade,
            lights: Some(&lights),
        };
        eye::eye_composite(ctx, es, *p0..*p1, acc, scratch);
    }
    let t2 = ctx.timing.then(Instant::now);
    for (li, lc) in ctx.lights[..ctx.n_lights].iter().enumerate() {
        let stride = lc.stride();
        let (g0, g1) = band.g[li];
        let rows = &mut out.lights[li];
        let plane = rows.plane;
        for (r, my) in (g0..g1).enumerate() {
            for c in 0..ctx.channels {
                let d0 = c * plane + r * stride + lc.pad;
                let src = &band.lq[li][cur].row(c, my as i32)[1..=lc.nx];
                rows.data[d0..d0 + lc.nx].copy_from_slice(src);
            }
            if work.step.occupied && !work.write_lq {
                light::light_attenuate(
                    ctx,
                    lc,
                    li,
                    &work.slab,
                    my,
                    &mut rows.data,
                    (r * stride + lc.pad, plane),
                    &mut band.scratch,
                );
            }
        }
    }
    if let (Some(t0), Some(t1), Some(t2)) = (t0, t1, t2) {
        band.times.gather += t1.duration_since(t0).as_secs_f64();
        band.times.eye += t2.duration_since(t1).as_secs_f64();
        band.times.attenuate += t2.elapsed().as_secs_f64();
    }
}

#[cfg(test)]
mod row_reads {
    use super::*;
    use crate::plan::MAX_LIGHT_CELL_PX;

    /// Rows `r0 ..` of a light buffer `nx` cells wide with values that differ per cell, the
    /// outer columns held at 1 as the band's rows hold them.
    fn rows(nx: usize, ny: usize, r0: i32, n_rows: usize) -> RowBuf {
        let width = nx + 3;
        let mut data = vec![1.0f32; n_rows * width];
        for r in 0..n_rows {
            for x in 0..nx {
                data[r * width + x + 1] = 0.5 + 0.4 * ((x * 7 + r * 3) as f32 * 0.37).sin();
            }
        }
        RowBuf {
            data,
            r0,
            rows: n_rows,
            width,
            nx,
            ny,
            plane: n_rows * width,
        }
    }

    #[test]
    fn pixel_reads_of_wide_cells_equal_single_reads() {
        let buf = rows(40, 30, 4, 12);
        let mut out = [0f32; CHUNK];
        for per_cell in 1..=MAX_LIGHT_CELL_PX as usize {
            for n in [1, 2, 3, 17, 63, CHUNK] {
                for gx0 in [-3.0f32, -1.0, -0.75, 0.0, 0.3, 0.5, 1.49, 7.25, 30.9] {
                    for gy in [3.2f32, 4.0, 6.6, 14.0] {
                        let out = &mut out[..n];
                        buf.read_pixels(0, gx0, gy, per_cell, out);
                        let step = 1.0 / per_cell as f32;
                        for (j, &v) in out.iter().enumerate() {
                            let want = buf.read(0, gx0 + j as f32 * step, gy);
                            assert!(
                                (v - want).abs() <= 1e-5,
                                "cells of {per_cell}, n {n}, gx0 {gx0}, gy {gy}, j {j}: {v} vs {want}"
                            );
                        }
                    }
                }
            }
        }
    }
}
