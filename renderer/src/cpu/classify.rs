//! Classifying runs of samples: the inner loop of every CPU stage. A run is `n` samples at
//! index-space positions `a + (k0 + j)·b`, `j < n` (a pixel row at one depth, a light-grid row,
//! a ray); for each the trilinear scalar is classified through the segment tables (eye:
//! premultiplied colour and opacity; light: transmittance) or returned raw (pre-integration,
//! gradients). Samples in bricks the occupancy proves transparent are not interpolated.
//!
//! Three implementations with one contract: AVX2 + FMA, 8 lanes (hardware gathers for the
//! voxels: two per sample from a u8 volume's row pairs, each 4 bytes the 2 × 2 taps of a plane,
//! else four of two x-neighbours; per-lane loads for the table rows, which are contiguous); the
//! same operations on 16 lanes with AVX-512F (both widths from one source, `simd`); chosen at
//! run time, the widest the CPU has (no
//! `target-cpu` needed for the released binary); and a scalar one, the twin the tests hold
//! both to (and what other CPUs run). When no brick is empty the frame has no skipping and the
//! SIMD kernels leave the brick test out (a second instance of each kernel).

use super::composite::{Lighting, RowAcc};
use super::sampler::{Sampler, Voxel};
use super::tables::{SEGMENT_TABLE_SIZE, SegmentTables};

/// Samples per run chunk (a multiple of every SIMD width used).
pub const CHUNK: usize = 64;
/// Chunk arrays are this much longer, so a run written at an offset may end in a whole vector.
pub const CHUNK_PAD: usize = 8;
/// Length of a chunk array.
pub const CHUNK_LEN: usize = CHUNK + CHUNK_PAD;

/// Positions `a + k·b` (index space).
#[derive(Debug, Clone, Copy)]
pub struct Line {
    pub a: [f32; 3],
    pub b: [f32; 3],
}

impl Line {
    #[inline(always)]
    pub fn at(&self, k: f32) -> [f32; 3] {
        [
            self.a[0] + k * self.b[0],
            self.a[1] + k * self.b[1],
            self.a[2] + k * self.b[2],
        ]
    }
}

/// Classified eye samples of one chunk, structure of arrays.
#[derive(Debug, Clone)]
pub struct EyeChunk {
    /// Premultiplied colour `c·α`.
    pub c: [[f32; CHUNK_LEN]; 3],
    pub a: [f32; CHUNK_LEN],
}

impl Default for EyeChunk {
    fn default() -> Self {
        EyeChunk {
            c: [[0.0; CHUNK_LEN]; 3],
            a: [0.0; CHUNK_LEN],
        }
    }
}

impl EyeChunk {
    /// Transparent samples at `range` (entries a run did not classify).
    pub fn clear(&mut self, range: std::ops::Range<usize>) {
        for c in &mut self.c {
            c[range.clone()].fill(0.0);
        }
        self.a[range].fill(0.0);
    }
}

/// One chunk of a pixel row at one slab for [`Classifier::eye_composite`]: lattice point `i`
/// (in slab order) has its samples at `lines[i]` over the row's pixels `spans[i]`, of which only
/// `c0 .. c0 + len` are taken.
pub(super) struct EyeRun<'a> {
    pub lines: &'a [Line],
    pub spans: &'a [(u32, u32)],
    pub c0: u32,
    /// At most [`CHUNK`].
    pub len: usize,
    /// The light at the slab front; [`RunLight::None`] shades with the ambient term alone.
    pub light: RunLight<'a>,
    /// Whether a sample receives the light attenuated in the slab in front of it
    /// (`Shade::Local`) rather than the slab-front light (`Shade::Front`).
    pub local: bool,
    pub ftb: bool,
    pub lighting: Lighting,
}

/// The light an [`EyeRun`]'s pixels receive at the slab front.
#[derive(Clone, Copy)]
pub(super) enum RunLight<'a> {
    /// None (ambient shading).
    None,
    /// One scalar light buffer: `L_q` per pixel, times the light's radiance.
    Scalar(&'a [f32; CHUNK]),
    /// Several lights or an RGB buffer: their summed radiance `Σ_l I_l,c·L_l,c` per channel
    /// and pixel.
    Summed(&'a [[f32; CHUNK]; 3]),
}

/// The instruction set the kernels run with, found once per renderer (ordered by width).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Isa {
    Scalar,
    /// AVX2 and FMA are present (checked with `is_x86_feature_detected!`).
    Avx2,
    /// AVX-512F as well: the same kernels on 16 lanes.
    Avx512,
}

impl Isa {
    /// The widest the CPU has.
    pub fn detect() -> Isa {
        [Isa::Avx512, Isa::Avx2]
            .into_iter()
            .find(|i| i.supported())
            .unwrap_or(Isa::Scalar)
    }

    /// Whether this CPU can run the kernels of `self`.
    pub fn supported(self) -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            let avx2 =
                std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma");
            match self {
                Isa::Scalar => true,
                Isa::Avx2 => avx2,
                Isa::Avx512 => avx2 && std::is_x86_feature_detected!("avx512f"),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            self == Isa::Scalar
        }
    }

    /// `self` where the CPU has it, else the widest it has below it.
    pub fn at_most(self) -> Isa {
        Isa::detect().min(self)
    }

    /// Whether the kernels are SIMD ones (which read a u8 volume's row pairs).
    pub fn simd(self) -> bool {
        self != Isa::Scalar
    }

    pub fn name(self) -> &'static str {
        match self {
            Isa::Scalar => "scalar",
            Isa::Avx2 => "avx2+fma",
            Isa::Avx512 => "avx512",
        }
    }

    /// The name a command line gives (`scalar`, `avx2`, `avx512`).
    pub fn parse(s: &str) -> Option<Isa> {
        match s {
            "scalar" => Some(Isa::Scalar),
            "avx2" => Some(Isa::Avx2),
            "avx512" => Some(Isa::Avx512),
            _ => None,
        }
    }
}

/// Runs SIMD kernel `$kernel` of the classifier's instruction set (in the instance with or
/// without the brick test) and returns, where the volume suits the gathers; else falls through
/// to the scalar code after it.
macro_rules! simd_or_scalar {
    ($c:ident, $kernel:ident($($arg:expr),*)) => {
        simd_or_scalar!($c, $c.skip, $kernel($($arg),*))
    };
    ($c:ident, $skip:expr, $kernel:ident($($arg:expr),*)) => {
        #[cfg(target_arch = "x86_64")]
        if $c.isa.simd() && $c.vol.simd_ready() {
            // SAFETY: `Isa::Avx2` and `Isa::Avx512` only reach a classifier after detecting
            // their features (`Isa::at_most`); every read a kernel makes lies inside its slice
            // (the `simd` module docs) and the caller asserted the run fits its output.
            #[allow(unsafe_code)]
            unsafe {
                match ($c.isa, $skip) {
                    (Isa::Avx512, true) => avx512::$kernel::<T, true>($c, $($arg),*),
                    (Isa::Avx512, false) => avx512::$kernel::<T, false>($c, $($arg),*),
                    (_, true) => avx2::$kernel::<T, true>($c, $($arg),*),
                    (_, false) => avx2::$kernel::<T, false>($c, $($arg),*),
                }
            };
            return;
        }
    };
}

/// Everything a run needs: the sampler, the tables, and the SIMD view of the same data.
#[derive(Debug, Clone, Copy)]
pub struct Classifier<'a, T> {
    pub vol: Sampler<'a, T>,
    pub tables: &'a SegmentTables,
    /// Raw voxel value → segment-table coordinate.
    pub to_table: f32,
    pub isa: Isa,
    /// Whether some brick is empty (the per-sample brick test can skip anything).
    pub skip: bool,
}

impl<T: Voxel> Classifier<'_, T> {
    /// Eye classification of samples `k0 .. k0 + n` into `out[off .. off + n]` (α = 0, c = 0
    /// where empty); `off + n ≤ CHUNK`. Entries up to the next multiple of 8 may be written.
    #[inline]
    pub fn eye(&self, line: Line, k0: u32, n: usize, off: usize, out: &mut EyeChunk) {
        assert!(off + n <= CHUNK);
        simd_or_scalar!(self, eye(line, k0, n, off, out));
        for j in 0..n {
            let e = match self.vol.sample(line.at((k0 + j as u32) as f32)) {
                Some(v) => self.tables.eye(v * self.to_table),
                None => [0.0; 4],
            };
            out.c[0][off + j] = e[0];
            out.c[1][off + j] = e[1];
            out.c[2][off + j] = e[2];
            out.a[off + j] = e[3];
        }
    }

    /// Whether [`Classifier::eye_composite`] runs here: the SIMD kernels, on a volume they suit.
    #[inline]
    pub fn fuses(&self) -> bool {
        cfg!(target_arch = "x86_64") && self.isa.simd() && self.vol.simd_ready()
    }

    /// The eye samples of every lattice point of a chunk classified and composited straight
    /// into the pixels' accumulators `acc` (`len` entries from pixel `c0`), without chunk
    /// arrays between the two: bit for bit what [`Classifier::eye`] of each lattice point's
    /// span and then `composite::composite` (one scalar light or none) or
    /// `composite::composite_lights` (summed radiance) with the run's shading do. Only where
    /// [`Classifier::fuses`]; the scalar kernels take those two steps.
    #[inline]
    pub(super) fn eye_composite(&self, run: &EyeRun<'_>, acc: &mut RowAcc<'_>) {
        assert!(self.fuses(), "eye_composite needs the SIMD kernels");
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as in `simd_or_scalar!`: the ISA was detected, and every read and write
        // lies in the run's slices (the kernel asserts their lengths).
        #[allow(unsafe_code)]
        unsafe {
            match self.isa {
                Isa::Avx512 => avx512::eye_composite(self, run, acc),
                _ => avx2::eye_composite(self, run, acc),
            }
        }
    }

    /// Light transmittance of samples `k0 .. k0 + n` through light table `table`
    /// ([`SegmentTables::light_table`]) into `out[..n]` (1 where empty); `n ≤ CHUNK`.
    #[inline]
    pub fn light(&self, table: &[f32], line: Line, k0: u32, n: usize, out: &mut [f32; CHUNK_LEN]) {
        assert!(n <= CHUNK && table.len() > SEGMENT_TABLE_SIZE);
        simd_or_scalar!(self, light(table, line, k0, n, out));
        for (j, o) in out.iter_mut().enumerate().take(n) {
            *o = match self.vol.sample(line.at((k0 + j as u32) as f32)) {
                Some(v) => SegmentTables::light(table, v * self.to_table),
                None => 1.0,
            };
        }
    }

    /// Light transmittance per channel of samples `k0 .. k0 + n` through RGB light table
    /// `table` ([`SegmentTables::light_table_rgb`]) into `out[c][..n]` (1 where empty).
    #[inline]
    pub fn light_rgb(
        &self,
        table: &[[f32; 4]],
        line: Line,
        k0: u32,
        n: usize,
        out: &mut [[f32; CHUNK_LEN]; 3],
    ) {
        assert!(n <= CHUNK && table.len() > SEGMENT_TABLE_SIZE);
        simd_or_scalar!(self, light_rgb(table, line, k0, n, out));
        for j in 0..n {
            let t = match self.vol.sample(line.at((k0 + j as u32) as f32)) {
                Some(v) => SegmentTables::light_rgb(table, v * self.to_table),
                None => [1.0; 3],
            };
            for (o, t) in out.iter_mut().zip(t) {
                o[j] = t;
            }
        }
    }

    /// Raw trilinear values (no occupancy, no table) of samples `k0 .. k0 + n` into
    /// `out[off .. off + n]`; `off + n ≤ CHUNK`.
    #[inline]
    pub fn values(&self, line: Line, k0: u32, n: usize, off: usize, out: &mut [f32; CHUNK_LEN]) {
        assert!(off + n <= CHUNK);
        simd_or_scalar!(self, false, values(line, k0, n, off, out));
        for j in 0..n {
            out[off + j] = self.vol.trilinear(line.at((k0 + j as u32) as f32));
        }
    }

    /// [`Classifier::values`] for the ends of pre-integrated segments: with `skip`, NaN for the
    /// samples in bricks the sampler's mask marks (the segment-free bricks,
    /// [`crate::plan::Occupancy::segment_free`]), whose segments are transparent.
    #[inline]
    pub fn segment_values(
        &self,
        line: Line,
        k0: u32,
        n: usize,
        off: usize,
        out: &mut [f32; CHUNK_LEN],
    ) {
        assert!(off + n <= CHUNK);
        simd_or_scalar!(self, values(line, k0, n, off, out));
        for j in 0..n {
            let p = line.at((k0 + j as u32) as f32);
            out[off + j] = if self.skip {
                self.vol.sample(p).unwrap_or(f32::NAN)
            } else {
                self.vol.trilinear(p)
            };
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod simd;
#[cfg(target_arch = "x86_64")]
use simd::{avx2, avx512};

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::sampler::Sampler;
    use crate::cpu::tables::{LightTables, SEGMENT_TABLE_SIZE};
    use crate::plan::BRICK;
    use crate::scene::TransferFunction;
    use crate::tf_table::TfTable;

    /// The SIMD instruction sets this CPU has.
    fn simd_isas() -> Vec<Isa> {
        [Isa::Avx2, Isa::Avx512]
            .into_iter()
            .filter(|i| i.supported())
            .collect()
    }

    /// The SIMD kernels (each the CPU has) equal the scalar twin on odd shapes, lines leaving
    /// the volume, empty bricks (and, without skipping, every brick occupied) and every voxel
    /// type: within 1e-4 in opacity, colour and transmittance (scalar and per channel) and 2e-6
    /// of the voxel range in raw values (the SIMD lerps are fused multiply-adds); and they
    /// write nothing past the run.
    #[test]
    fn simd_kernels_equal_the_scalar_twin() {
        let isas = simd_isas();
        if !isas.contains(&Isa::Avx512) {
            eprintln!("SKIPPED for AVX-512: this CPU has no AVX-512F");
        }
        if isas.is_empty() {
            eprintln!("SKIPPED: this CPU has no AVX2 + FMA; only the scalar kernels run here");
            return;
        }
        // A chromatic TF with a step: the scalar tables use τ, the RGB ones τ_c.
        let mut tf = TransferFunction::preset("sharp").unwrap();
        for p in &mut tf.points {
            p.extinction = Some([0.3, 0.9, 2.0]);
        }
        let tf = TfTable::new(&tf);
        let [tables, rgb] = [(1, false), (3, true)].map(|(channels, own_extinction)| {
            let lights = LightTables {
                path_scales: [1.2, 1.7].into_iter(),
                channels,
                own_extinction,
            };
            SegmentTables::build_for(&tf, 1, 0.7, lights)
        });
        for dims in [
            [1u32, 1, 1],
            [2, 1, 3],
            [17, 9, 1],
            [23, 19, 21],
            [1, 30, 7],
        ] {
            let n = (dims[0] * dims[1] * dims[2]) as usize;
            let bricks = dims.map(|d| d.div_ceil(BRICK));
            let nb: usize = bricks.iter().map(|&b| b as usize).product();
            let some_empty: Vec<i32> = (0..nb).map(|i| if i % 3 == 1 { 0 } else { -1 }).collect();
            let all_occupied: Vec<i32> = vec![-1; nb];
            let u8s: Vec<u8> = (0..n).map(|i| ((i * 7919) % 256) as u8).collect();
            let u16s: Vec<u16> = (0..n).map(|i| ((i * 104_729) % 65_536) as u16).collect();
            let f32s: Vec<f32> = (0..n).map(|i| ((i * 31) % 97) as f32 / 96.0).collect();
            fn check<T: Voxel>(
                s: Sampler<'_, T>,
                skip: bool,
                tables: &SegmentTables,
                rgb: &SegmentTables,
                vmax: f32,
                what: &str,
                isas: &[Isa],
            ) {
                let to_table = (SEGMENT_TABLE_SIZE - 1) as f32 / vmax;
                let scalar = Classifier {
                    vol: s,
                    tables,
                    to_table,
                    isa: Isa::Scalar,
                    skip,
                };
                for (&isa, case) in isas.iter().flat_map(|i| std::iter::repeat(i).zip(0..40)) {
                    let simd = Classifier { isa, ..scalar };
                    let what = format!("{what} {}", isa.name());
                    let t = case as f32;
                    let line = Line {
                        a: [
                            (t * 0.7).sin() * 30.0,
                            (t * 1.3).cos() * 20.0,
                            t * 0.5 - 5.0,
                        ],
                        b: [(t * 0.3).cos() * 0.9, (t * 0.9).sin() * 0.6, 0.35],
                    };
                    let (k0, n, off) = (
                        case % 5,
                        1 + (case as usize * 7) % CHUNK,
                        case as usize % 3 * 5,
                    );
                    let n = n.min(CHUNK - off);
                    let light = (case % 2) as usize;
                    // Entries a run may not write hold a sentinel.
                    const UNSET: f32 = -7.0;
                    let (mut e1, mut e2) = (EyeChunk::default(), EyeChunk::default());
                    e2.c = [[UNSET; CHUNK_LEN]; 3];
                    e2.a = [UNSET; CHUNK_LEN];
                    scalar.eye(line, k0, n, off, &mut e1);
                    simd.eye(line, k0, n, off, &mut e2);
                    let (mut l1, mut l2) = ([0.0; CHUNK_LEN], [UNSET; CHUNK_LEN]);
                    scalar.light(tables.light_table(light), line, k0, n, &mut l1);
                    simd.light(tables.light_table(light), line, k0, n, &mut l2);
                    let (mut r1, mut r2) = ([[0.0; CHUNK_LEN]; 3], [[UNSET; CHUNK_LEN]; 3]);
                    scalar.light_rgb(rgb.light_table_rgb(light), line, k0, n, &mut r1);
                    simd.light_rgb(rgb.light_table_rgb(light), line, k0, n, &mut r2);
                    let (mut v1, mut v2) = ([0.0; CHUNK_LEN], [UNSET; CHUNK_LEN]);
                    scalar.values(line, k0, n, off, &mut v1);
                    simd.values(line, k0, n, off, &mut v2);
                    // AVX2 may write up to the next multiple of 8, AVX-512 only the run.
                    let end = if isa == Isa::Avx2 {
                        n.next_multiple_of(8)
                    } else {
                        n
                    };
                    let untouched = |v: &[f32], from: usize| v[from..].iter().all(|&x| x == UNSET);
                    assert!(
                        untouched(&e2.a, off + end)
                            && e2.c.iter().all(|c| untouched(c, off + end))
                            && untouched(&v2, off + end)
                            && untouched(&l2, end)
                            && r2.iter().all(|c| untouched(c, end))
                            && e2.a[..off].iter().all(|&x| x == UNSET)
                            && v2[..off].iter().all(|&x| x == UNSET),
                        "{what} case {case}: an entry outside the run was written"
                    );
                    for j in 0..n {
                        let (l1, l2, r1, r2) = (&l1, &l2, &r1, &r2);
                        let (e1a, e2a) = (&e1.a[off..], &e2.a[off..]);
                        let e1c = e1.c.each_ref().map(|c| &c[off..]);
                        let e2c = e2.c.each_ref().map(|c| &c[off..]);
                        let (v1, v2) = (&v1[off..], &v2[off..]);
                        let close =
                            |a: f32, b: f32, scale: f32| (a - b).abs() <= 1e-4 * scale.max(1.0);
                        assert!(
                            close(e1a[j], e2a[j], 1.0),
                            "{what} case {case} j {j}: α {} vs {}",
                            e1a[j],
                            e2a[j]
                        );
                        for c in 0..3 {
                            assert!(
                                close(e1c[c][j], e2c[c][j], 1.0),
                                "{what} case {case} j {j} colour"
                            );
                            assert!(
                                close(r1[c][j], r2[c][j], 1.0),
                                "{what} case {case} j {j}: t[{c}] {} vs {}",
                                r1[c][j],
                                r2[c][j]
                            );
                        }
                        assert!(
                            close(l1[j], l2[j], 1.0),
                            "{what} case {case} j {j}: t {} vs {}",
                            l1[j],
                            l2[j]
                        );
                        assert!(
                            (v1[j] - v2[j]).abs() <= 2e-6 * vmax,
                            "{what} case {case} j {j}: v {} vs {}",
                            v1[j],
                            v2[j]
                        );
                    }
                }
            }
            let mut pairs = Vec::new();
            crate::cpu::row_pairs(dims, &u8s, &mut pairs);
            for (occ, skip) in [(&some_empty, true), (&all_occupied, false)] {
                check(
                    Sampler::new(dims, &u8s, bricks, occ),
                    skip,
                    &tables,
                    &rgb,
                    255.0,
                    &format!("u8 {dims:?} skip={skip}"),
                    &isas,
                );
                let paired = Sampler::new(dims, &u8s, bricks, occ).with_row_pairs(&pairs);
                assert_eq!(
                    paired.pairs().is_some(),
                    dims[0] > 1 && dims[1] > 1,
                    "row pairs of {dims:?}"
                );
                check(
                    paired,
                    skip,
                    &tables,
                    &rgb,
                    255.0,
                    &format!("u8 {dims:?} row pairs skip={skip}"),
                    &isas,
                );
                check(
                    Sampler::new(dims, &u16s, bricks, occ),
                    skip,
                    &tables,
                    &rgb,
                    65535.0,
                    &format!("u16 {dims:?} skip={skip}"),
                    &isas,
                );
                check(
                    Sampler::new(dims, &f32s, bricks, occ),
                    skip,
                    &tables,
                    &rgb,
                    1.0,
                    &format!("f32 {dims:?} skip={skip}"),
                    &isas,
                );
            }
        }
    }

    /// The fused eye run equals classifying each lattice point's span into chunks and then
    /// compositing them, bit for bit: every SIMD width the CPU has, u8 (with and without row
    /// pairs), u16 and f32 volumes, with and without the brick test, both orders, every
    /// shading with one scalar light and with summed radiance, one to three lattice points
    /// with spans that start and end inside vectors, and pixels that terminated before the
    /// slab.
    #[test]
    fn the_fused_eye_run_equals_classify_then_composite() {
        use crate::cpu::Shade;
        use crate::cpu::composite::{Lighting, RowAcc, composite, composite_lights};
        let isas = simd_isas();
        if isas.is_empty() {
            eprintln!("SKIPPED: this CPU has no AVX2 + FMA; the scalar kernels do not fuse");
            return;
        }
        let tf = TfTable::new(&TransferFunction::preset("sharp").unwrap());
        let lights = LightTables {
            path_scales: [1.3].into_iter(),
            channels: 1,
            own_extinction: false,
        };
        let tables = SegmentTables::build_for(&tf, 1, 0.8, lights);
        let dims = [23u32, 19, 21];
        let n = (dims[0] * dims[1] * dims[2]) as usize;
        let bricks = dims.map(|d| d.div_ceil(BRICK));
        let nb: usize = bricks.iter().map(|&b| b as usize).product();
        let some_empty: Vec<i32> = (0..nb).map(|i| if i % 3 == 1 { 0 } else { -1 }).collect();
        let u8s: Vec<u8> = (0..n).map(|i| ((i * 7919) % 256) as u8).collect();
        let u16s: Vec<u16> = (0..n).map(|i| ((i * 104_729) % 65_536) as u16).collect();
        let f32s: Vec<f32> = (0..n).map(|i| ((i * 31) % 97) as f32 / 96.0).collect();
        let mut pairs = Vec::new();
        crate::cpu::row_pairs(dims, &u8s, &mut pairs);

        fn check<T: Voxel>(s: Sampler<'_, T>, tables: &SegmentTables, vmax: f32, isas: &[Isa]) {
            let eps = 1.0 / 512.0;
            for (&isa, case) in isas.iter().flat_map(|i| std::iter::repeat(i).zip(0..96u32)) {
                let c = Classifier {
                    vol: s,
                    tables,
                    to_table: (SEGMENT_TABLE_SIZE - 1) as f32 / vmax,
                    isa,
                    skip: case % 2 == 0,
                };
                let t = case as f32;
                let count = 1 + (case as usize / 2) % 3;
                let lines: Vec<Line> = (0..count)
                    .map(|i| Line {
                        a: [
                            (t * 0.7).sin() * 12.0 - 3.0,
                            (t * 1.3).cos() * 8.0 + 9.0,
                            t * 0.2 + i as f32 * 0.4,
                        ],
                        b: [(t * 0.3).cos() * 0.5, (t * 0.9).sin() * 0.3, 0.05],
                    })
                    .collect();
                let c0 = case % 7;
                let len = 1 + (case as usize * 37) % CHUNK;
                let spans: Vec<(u32, u32)> = (0..count as u32)
                    .map(|i| {
                        let s = c0 + (case * 5 + i * 11) % 23;
                        (s, s + (case * 13 + i * 7) % 70)
                    })
                    .collect();
                // Ambient; one scalar light, front or local; summed radiance, front or local.
                let kind = case as usize / 6 % 5;
                let shade = [Shade::Ambient, Shade::Front, Shade::Local][kind.div_ceil(2)];
                let ftb = case % 4 < 2;
                let lighting = Lighting {
                    ka: 0.3,
                    kd: 0.7,
                    rad: [1.0, 0.8, 0.6],
                    eps: if ftb { eps } else { f32::NEG_INFINITY },
                };
                let lk: [f32; CHUNK] =
                    std::array::from_fn(|j| ((j * 17 + case as usize) % 29) as f32 / 28.0);
                let summed: [[f32; CHUNK]; 3] = std::array::from_fn(|c| {
                    std::array::from_fn(|j| ((j * 13 + c * 5 + case as usize) % 31) as f32 / 17.0)
                });
                let light = match kind {
                    0 => RunLight::None,
                    1 | 2 => RunLight::Scalar(&lk),
                    _ => RunLight::Summed(&summed),
                };
                // Accumulators, some pixels terminated before the slab.
                let init = |k: usize| -> Vec<f32> {
                    (0..len)
                        .map(|j| ((j * 7 + k * 3 + case as usize) % 11) as f32 / 10.0 * 0.5 + 0.01)
                        .collect()
                };
                let (mut c1, mut t1) = ([init(0), init(1), init(2)], init(3));
                for (j, t) in t1.iter_mut().enumerate() {
                    if j % 5 == 2 {
                        *t = eps * 0.5;
                    }
                }
                let (mut c2, mut t2) = (c1.clone(), t1.clone());
                // Classify, then composite.
                let mut chunks = vec![EyeChunk::default(); count];
                for ((ch, line), &(s, e)) in chunks.iter_mut().zip(&lines).zip(&spans) {
                    let end = c0 + len as u32;
                    let (s, e) = (s.clamp(c0, end), e.clamp(c0, end));
                    let (s_off, e_off) = ((s - c0) as usize, (e - c0) as usize);
                    if s < e {
                        c.eye(*line, s, e_off - s_off, s_off, ch);
                    }
                    ch.clear(0..s_off);
                    ch.clear(e_off..len);
                }
                let [r, g, b] = &mut c1;
                let acc1 = RowAcc {
                    c: [r, g, b],
                    t: &mut t1,
                };
                if kind < 3 {
                    composite(ftb, shade, count - 1, &chunks, &lk, lighting, acc1);
                } else {
                    composite_lights(ftb, shade, count - 1, &chunks, &summed, lighting, acc1);
                }
                let run = EyeRun {
                    lines: &lines,
                    spans: &spans,
                    c0,
                    len,
                    light,
                    local: shade == Shade::Local,
                    ftb,
                    lighting,
                };
                let [r, g, b] = &mut c2;
                c.eye_composite(
                    &run,
                    &mut RowAcc {
                        c: [r, g, b],
                        t: &mut t2,
                    },
                );
                let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                for k in 0..3 {
                    assert_eq!(
                        bits(&c1[k]),
                        bits(&c2[k]),
                        "{} case {case}: colour {k}",
                        isa.name()
                    );
                }
                assert_eq!(
                    bits(&t1),
                    bits(&t2),
                    "{} case {case}: transmittance",
                    isa.name()
                );
            }
        }
        check(
            Sampler::new(dims, &u8s, bricks, &some_empty),
            &tables,
            255.0,
            &isas,
        );
        let paired = Sampler::new(dims, &u8s, bricks, &some_empty).with_row_pairs(&pairs);
        check(paired, &tables, 255.0, &isas);
        check(
            Sampler::new(dims, &u16s, bricks, &some_empty),
            &tables,
            65535.0,
            &isas,
        );
        check(
            Sampler::new(dims, &f32s, bricks, &some_empty),
            &tables,
            1.0,
            &isas,
        );
    }
}
