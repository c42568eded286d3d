//! Classifying runs of samples: the inner loop of every CPU stage. A run is `n` samples at
//! index-space positions `a + (k0 + j)·b`, `j < n` (a pixel row at one depth, a light-grid row,
//! a ray); for each the trilinear scalar is classified through the segment tables (eye:
//! premultiplied colour and opacity; light: transmittance) or returned raw (pre-integration,
//! gradients). Samples in bricks the occupancy proves transparent are not interpolated.
//!
//! Three implementations with one contract: AVX2 + FMA, 8 lanes (hardware gathers for the
//! voxels: two per sample from a u8 volume's row pairs, each 4 bytes the 2 × 2 taps of a plane,
//! else four of two x-neighbours; per-lane loads for the table rows, which are contiguous); the
//! same operations on 16 lanes with AVX-512F; chosen at run time, the widest the CPU has (no
//! `target-cpu` needed for the released binary); and a scalar one, the twin the tests hold
//! both to (and what other CPUs run). When no brick is empty the frame has no skipping and the
//! SIMD kernels leave the brick test out (a second instance of each kernel).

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
            // (the `avx2` and `avx512` module docs) and the caller asserted the run fits its
            // output.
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
mod avx512;

#[cfg(target_arch = "x86_64")]
#[allow(unsafe_code)]
mod avx2 {
    //! The AVX2 + FMA kernels. Every gather reads inside its slice: voxel indices come from
    //! positions clamped to `[0, n − 1]` and bases clamped to `n − 2` per axis (so the upper
    //! taps are voxels); the 4-byte reads of u8 and u16 pairs have their address held inside
    //! the slice and the difference shifted out; table indices are clamped to `K − 1` of a
    //! `K + 1` table; brick indices come from clamped voxels.

    use super::{Classifier, EyeChunk, Line};
    use crate::cpu::sampler::{Voxel, VoxelKind};
    use crate::cpu::tables::SEGMENT_TABLE_SIZE;
    use std::arch::x86_64::*;

    /// The per-lane state after positions: base index, fractions, occupancy mask.
    struct Lanes {
        idx: __m256i,
        /// Index into the row pairs (`x + nx·y + nx·(ny − 1)·z`; unused without them).
        pidx: __m256i,
        fx: __m256,
        fy: __m256,
        fz: __m256,
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn positions<T: Voxel>(
        c: &Classifier<'_, T>,
        line: Line,
        k0: u32,
        j: usize,
    ) -> (Lanes, __m256i) {
        let s = &c.vol;
        let k = _mm256_add_ps(
            _mm256_set1_ps((k0 + j as u32) as f32),
            _mm256_setr_ps(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0),
        );
        let axis = |a: usize| {
            let p = _mm256_fmadd_ps(k, _mm256_set1_ps(line.b[a]), _mm256_set1_ps(line.a[a]));
            // max first: NaN → 0.
            let x = _mm256_min_ps(
                _mm256_max_ps(p, _mm256_setzero_ps()),
                _mm256_set1_ps(s.hi[a]),
            );
            let i = _mm256_min_epi32(
                _mm256_cvttps_epi32(x),
                _mm256_set1_epi32(s.base_max[a] as i32),
            );
            (i, _mm256_sub_ps(x, _mm256_cvtepi32_ps(i)))
        };
        let (ix, fx) = axis(0);
        let (iy, fy) = axis(1);
        let (iz, fz) = axis(2);
        let row_y = _mm256_add_epi32(ix, _mm256_mullo_epi32(iy, _mm256_set1_epi32(s.row as i32)));
        let idx = _mm256_add_epi32(
            row_y,
            _mm256_mullo_epi32(iz, _mm256_set1_epi32(s.plane as i32)),
        );
        let pidx = _mm256_add_epi32(
            row_y,
            _mm256_mullo_epi32(iz, _mm256_set1_epi32(s.pair_plane as i32)),
        );
        let brick = _mm256_add_epi32(
            _mm256_srli_epi32::<3>(ix),
            _mm256_add_epi32(
                _mm256_mullo_epi32(
                    _mm256_srli_epi32::<3>(iy),
                    _mm256_set1_epi32(s.brick_row as i32),
                ),
                _mm256_mullo_epi32(
                    _mm256_srli_epi32::<3>(iz),
                    _mm256_set1_epi32(s.brick_plane as i32),
                ),
            ),
        );
        (
            Lanes {
                idx,
                pidx,
                fx,
                fy,
                fz,
            },
            brick,
        )
    }

    /// Occupancy of the lanes' bricks as an all-ones / zero mask.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn occupied<T: Voxel>(c: &Classifier<'_, T>, brick: __m256i) -> __m256 {
        let occ = c.vol.occupied_mask();
        // SAFETY: brick indices come from clamped voxels, so they index `occ` (module docs).
        let m = unsafe { _mm256_i32gather_epi32::<4>(occ.as_ptr(), brick) };
        _mm256_castsi256_ps(m)
    }

    /// The two x-neighbours `(v(i), v(i + tap))` of 8 voxel indices, as f32.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn pair<T: Voxel>(c: &Classifier<'_, T>, idx: __m256i) -> (__m256, __m256) {
        let s = &c.vol;
        let two = s.tap[0] != 0;
        match T::KIND {
            VoxelKind::U8 => {
                // 4 bytes from each voxel index, the address held 4 bytes before the end and
                // the difference shifted out, so nothing past the volume is read.
                let last = _mm256_set1_epi32(s.data_len() as i32 - 4);
                let addr = _mm256_min_epi32(idx, last);
                let sh = _mm256_slli_epi32::<3>(_mm256_sub_epi32(idx, addr));
                // SAFETY: addr + 3 < len (`simd_ready` checks len ≥ 4).
                let g = unsafe { _mm256_i32gather_epi32::<1>(s.data_ptr() as *const i32, addr) };
                let g = _mm256_srlv_epi32(g, sh);
                let m = _mm256_set1_epi32(0xFF);
                let lo = _mm256_and_si256(g, m);
                let hi = if two {
                    _mm256_and_si256(_mm256_srli_epi32::<8>(g), m)
                } else {
                    lo
                };
                (_mm256_cvtepi32_ps(lo), _mm256_cvtepi32_ps(hi))
            }
            VoxelKind::U16 => {
                let last = _mm256_set1_epi32(s.data_len() as i32 - 2);
                let addr = _mm256_min_epi32(idx, last);
                let sh = _mm256_slli_epi32::<4>(_mm256_sub_epi32(idx, addr));
                // SAFETY: 2·addr + 3 < 2·len (`simd_ready` checks len ≥ 2).
                let g = unsafe { _mm256_i32gather_epi32::<2>(s.data_ptr() as *const i32, addr) };
                let g = _mm256_srlv_epi32(g, sh);
                let lo = _mm256_and_si256(g, _mm256_set1_epi32(0xFFFF));
                let hi = if two { _mm256_srli_epi32::<16>(g) } else { lo };
                (_mm256_cvtepi32_ps(lo), _mm256_cvtepi32_ps(hi))
            }
            VoxelKind::F32 => {
                let p = s.data_ptr() as *const f32;
                // SAFETY: `i` and `i + tap` are voxel indices.
                unsafe {
                    let lo = _mm256_i32gather_ps::<4>(p, idx);
                    let hi = if two {
                        _mm256_i32gather_ps::<4>(p, _mm256_add_epi32(idx, _mm256_set1_epi32(1)))
                    } else {
                        lo
                    };
                    (lo, hi)
                }
            }
        }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn lerp(a: __m256, b: __m256, t: __m256) -> __m256 {
        _mm256_fmadd_ps(t, _mm256_sub_ps(b, a), a)
    }

    /// The trilinear scalar of the lanes (raw units).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn trilinear<T: Voxel>(c: &Classifier<'_, T>, l: &Lanes) -> __m256 {
        let s = &c.vol;
        if let Some(pairs) = s.pairs() {
            // The same operations in the same order as below, from 2 gathers instead of 4.
            let quad = |i: __m256i| {
                // SAFETY: a base index has x ≤ nx − 2 and y ≤ ny − 2 (and z ≤ nz − 2 where the
                // z tap is added), so its 4 bytes at 2·i lie in its row pair (`row_pairs`).
                let g = unsafe { _mm256_i32gather_epi32::<2>(pairs.as_ptr() as *const i32, i) };
                let m = _mm256_set1_epi32(0xFF);
                let b = |k: i32| {
                    _mm256_cvtepi32_ps(_mm256_and_si256(
                        _mm256_srlv_epi32(g, _mm256_set1_epi32(8 * k)),
                        m,
                    ))
                };
                let c0 = lerp(b(0), b(2), l.fx);
                let c1 = lerp(b(1), b(3), l.fx);
                lerp(c0, c1, l.fy)
            };
            let up = _mm256_set1_epi32(if s.tap[2] != 0 {
                s.pair_plane as i32
            } else {
                0
            });
            return lerp(quad(l.pidx), quad(_mm256_add_epi32(l.pidx, up)), l.fz);
        }
        let ty = _mm256_set1_epi32(s.tap[1] as i32);
        let tz = _mm256_set1_epi32(s.tap[2] as i32);
        let i01 = _mm256_add_epi32(l.idx, ty);
        let i10 = _mm256_add_epi32(l.idx, tz);
        let i11 = _mm256_add_epi32(i01, tz);
        let (a, b) = pair(c, l.idx);
        let c00 = lerp(a, b, l.fx);
        let (a, b) = pair(c, i01);
        let c10 = lerp(a, b, l.fx);
        let (a, b) = pair(c, i10);
        let c01 = lerp(a, b, l.fx);
        let (a, b) = pair(c, i11);
        let c11 = lerp(a, b, l.fx);
        lerp(lerp(c00, c10, l.fy), lerp(c01, c11, l.fy), l.fz)
    }

    /// Table coordinate → (entry index × 4 for `[f32; 4]` rows, fraction).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn table_coord<T: Voxel>(c: &Classifier<'_, T>, v: __m256) -> (__m256i, __m256) {
        let x = _mm256_mul_ps(v, _mm256_set1_ps(c.to_table));
        let x = _mm256_max_ps(x, _mm256_setzero_ps());
        let i = _mm256_min_epi32(
            _mm256_cvttps_epi32(x),
            _mm256_set1_epi32((SEGMENT_TABLE_SIZE - 1) as i32),
        );
        (i, _mm256_sub_ps(x, _mm256_cvtepi32_ps(i)))
    }

    /// All four channels of a `[f32; 4]`-row segment table at the lanes' table coordinates
    /// (from [`table_coord`]), each interpolated between rows `i` and `i + 1`: per lane, the
    /// two rows in one 32-byte read, the four channels interpolated at once, then a transpose.
    /// Eight loads instead of eight hardware gathers, which are slow on AMD Zen (ICS frames
    /// 8–9 % faster there).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn rows4(tab: &[[f32; 4]], (i, f): (__m256i, __m256)) -> [__m256; 4] {
        debug_assert!(tab.len() > SEGMENT_TABLE_SIZE);
        let mut idx = [0i32; 8];
        let mut fr = [0f32; 8];
        // SAFETY: 8 lanes into 8-element arrays.
        unsafe {
            _mm256_storeu_si256(idx.as_mut_ptr() as *mut __m256i, i);
            _mm256_storeu_ps(fr.as_mut_ptr(), f);
        }
        let p = tab.as_ptr() as *const f32;
        let lane = |k: usize| {
            // SAFETY: `table_coord` clamps i to K − 1, so rows i and i + 1 ≤ K lie in the
            // K + 1 rows of every segment table.
            let (lo, hi) = unsafe {
                let r = p.add(4 * idx[k] as usize);
                (_mm_loadu_ps(r), _mm_loadu_ps(r.add(4)))
            };
            _mm_fmadd_ps(_mm_set1_ps(fr[k]), _mm_sub_ps(hi, lo), lo)
        };
        // y_k = [lane k | lane k + 4], each [c0 c1 c2 c3]; then a 4 × 4 transpose per half.
        let y: [__m256; 4] = std::array::from_fn(|k| _mm256_set_m128(lane(k + 4), lane(k)));
        let t0 = _mm256_unpacklo_ps(y[0], y[1]);
        let t1 = _mm256_unpackhi_ps(y[0], y[1]);
        let t2 = _mm256_unpacklo_ps(y[2], y[3]);
        let t3 = _mm256_unpackhi_ps(y[2], y[3]);
        [
            _mm256_shuffle_ps::<0x44>(t0, t2),
            _mm256_shuffle_ps::<0xEE>(t0, t2),
            _mm256_shuffle_ps::<0x44>(t1, t3),
            _mm256_shuffle_ps::<0xEE>(t1, t3),
        ]
    }

    /// Entries `i` and `i + 1` of a scalar table at the lanes' table coordinates (from
    /// [`table_coord`]), and the fraction: per lane both entries in one 8-byte read, then a
    /// deinterleave. Eight loads instead of two hardware gathers.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn entries2(tab: *const f32, (i, f): (__m256i, __m256)) -> (__m256, __m256, __m256) {
        let mut idx = [0i32; 8];
        // SAFETY: 8 lanes into an 8-element array.
        unsafe { _mm256_storeu_si256(idx.as_mut_ptr() as *mut __m256i, i) };
        // Lanes a and b as [t_a, t_a+1, t_b, t_b+1].
        // SAFETY: `table_coord` clamps i to K − 1, so entries i and i + 1 ≤ K lie in the K + 1
        // entries of every light table (`Classifier::light` asserts the length).
        let two = |a: usize, b: usize| unsafe {
            let lo = _mm_load_sd(tab.add(idx[a] as usize) as *const f64);
            _mm_castpd_ps(_mm_loadh_pd(lo, tab.add(idx[b] as usize) as *const f64))
        };
        let v0 = _mm256_set_m128(two(4, 5), two(0, 1));
        let v1 = _mm256_set_m128(two(6, 7), two(2, 3));
        (
            _mm256_shuffle_ps::<0b10_00_10_00>(v0, v1),
            _mm256_shuffle_ps::<0b11_01_11_01>(v0, v1),
            f,
        )
    }

    /// [`crate::cpu::tables::exp_neg`] on 8 lanes, the same operations in the same order (with
    /// fused multiply-adds in the polynomial).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn exp_neg(x: __m256) -> __m256 {
        let y = _mm256_max_ps(
            _mm256_mul_ps(x, _mm256_set1_ps(-std::f32::consts::LOG2_E)),
            _mm256_set1_ps(-126.0),
        );
        let n = _mm256_floor_ps(_mm256_add_ps(y, _mm256_set1_ps(0.5)));
        let f = _mm256_sub_ps(y, n);
        let c = |v: f32| _mm256_set1_ps(v);
        let mut p = c(0.000_154_035_3);
        for k in [
            0.001_333_355,
            0.009_618_129,
            0.055_504_11,
            0.240_226_5,
            std::f32::consts::LN_2,
            1.0,
        ] {
            p = _mm256_fmadd_ps(p, f, c(k));
        }
        let e = _mm256_slli_epi32::<23>(_mm256_add_epi32(
            _mm256_cvtps_epi32(n),
            _mm256_set1_epi32(127),
        ));
        _mm256_mul_ps(_mm256_castsi256_ps(e), p)
    }

    /// Lanes `j..j + 8` valid below `n`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn valid(j: usize, n: usize) -> __m256 {
        let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let left = _mm256_set1_epi32((n - j) as i32);
        _mm256_castsi256_ps(_mm256_cmpgt_epi32(left, lane))
    }

    /// The lanes to classify: valid below `n` and, with `SKIP`, in a brick that may be visible.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn lanes<T: Voxel, const SKIP: bool>(
        c: &Classifier<'_, T>,
        line: Line,
        k0: u32,
        j: usize,
        n: usize,
    ) -> (Lanes, __m256) {
        if SKIP {
            let (l, brick) = positions(c, line, k0, j);
            (l, _mm256_and_ps(valid(j, n), occupied(c, brick)))
        } else {
            // The brick index is dead here and compiled out.
            (positions(c, line, k0, j).0, valid(j, n))
        }
    }

    /// Opacity-weighted colour and opacity of the trilinear values `v` (lanes in mask `m`)
    /// through the eye table.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn eye_rgba<T: Voxel>(c: &Classifier<'_, T>, v: __m256, m: __m256) -> [__m256; 4] {
        let [cr, cg, cb, od] = rows4(c.tables.eye_table(), table_coord(c, v));
        let alpha = _mm256_and_ps(_mm256_sub_ps(_mm256_set1_ps(1.0), exp_neg(od)), m);
        [
            _mm256_mul_ps(cr, alpha),
            _mm256_mul_ps(cg, alpha),
            _mm256_mul_ps(cb, alpha),
            alpha,
        ]
    }

    /// Stores 8 lanes of eye results at `out[.. at ..]`.
    ///
    /// # Safety
    /// `at + 8 ≤ CHUNK_LEN`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn store_eye(out: &mut EyeChunk, at: usize, e: [__m256; 4]) {
        // SAFETY: the caller's contract.
        unsafe {
            _mm256_storeu_ps(out.c[0].as_mut_ptr().add(at), e[0]);
            _mm256_storeu_ps(out.c[1].as_mut_ptr().add(at), e[1]);
            _mm256_storeu_ps(out.c[2].as_mut_ptr().add(at), e[2]);
            _mm256_storeu_ps(out.a.as_mut_ptr().add(at), e[3]);
        }
    }

    /// The lanes `0..n` of `line` from `k0`, 8 at a time: `class` turns a chunk's trilinear
    /// value and mask into its result (`empty` where, with `SKIP`, no lane's brick may be
    /// visible) and `store(j, r)` keeps the result of lanes `j..j + 8`.
    ///
    /// Two chunks per iteration, both chunks' brick and voxel gathers issued before either
    /// result is used: one chunk's work (about 300 micro-ops on Zen 1) does not fit the
    /// out-of-order window, so one chunk at a time left every gather's latency exposed. A last
    /// odd chunk runs on its own. Every `j` passed to `store` is below `n`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn chunks<T: Voxel, const SKIP: bool, R: Copy>(
        c: &Classifier<'_, T>,
        line: Line,
        k0: u32,
        n: usize,
        empty: R,
        class: impl Fn(__m256, __m256) -> R,
        mut store: impl FnMut(usize, R),
    ) {
        // Without `SKIP` the masks are only `valid`, never empty for a chunk below `n`.
        let none = |m: __m256| SKIP && _mm256_movemask_ps(m) == 0;
        let mut j = 0;
        while j + 8 < n {
            let (la, ma) = lanes::<T, SKIP>(c, line, k0, j, n);
            let (lb, mb) = lanes::<T, SKIP>(c, line, k0, j + 8, n);
            let (ra, rb) = if none(_mm256_or_ps(ma, mb)) {
                (empty, empty)
            } else {
                let va = trilinear(c, &la);
                let vb = trilinear(c, &lb);
                (class(va, ma), class(vb, mb))
            };
            store(j, ra);
            store(j + 8, rb);
            j += 16;
        }
        if j < n {
            let (l, m) = lanes::<T, SKIP>(c, line, k0, j, n);
            store(
                j,
                if none(m) {
                    empty
                } else {
                    class(trilinear(c, &l), m)
                },
            );
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn eye<T: Voxel, const SKIP: bool>(
        c: &Classifier<'_, T>,
        line: Line,
        k0: u32,
        n: usize,
        off: usize,
        out: &mut EyeChunk,
    ) {
        let zero = [_mm256_setzero_ps(); 4];
        chunks::<T, SKIP, _>(
            c,
            line,
            k0,
            n,
            zero,
            |v, m| eye_rgba(c, v, m),
            // SAFETY: off + j + 8 ≤ off + n + 7 < CHUNK + CHUNK_PAD (the caller asserted
            // off + n ≤ CHUNK).
            |j, e| unsafe { store_eye(out, off + j, e) },
        );
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn light<T: Voxel, const SKIP: bool>(
        c: &Classifier<'_, T>,
        table: &[f32],
        line: Line,
        k0: u32,
        n: usize,
        out: &mut [f32; super::CHUNK_LEN],
    ) {
        let tab = table.as_ptr();
        let one = _mm256_set1_ps(1.0);
        let transmittance = |v: __m256, m: __m256| {
            let (lo, hi, f) = entries2(tab, table_coord(c, v));
            _mm256_blendv_ps(one, exp_neg(lerp(lo, hi, f)), m)
        };
        chunks::<T, SKIP, _>(c, line, k0, n, one, transmittance, |j, t| {
            // SAFETY: j + 8 ≤ n + 7 < CHUNK_LEN.
            unsafe { _mm256_storeu_ps(out.as_mut_ptr().add(j), t) }
        });
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn light_rgb<T: Voxel, const SKIP: bool>(
        c: &Classifier<'_, T>,
        table: &[[f32; 4]],
        line: Line,
        k0: u32,
        n: usize,
        out: &mut [[f32; super::CHUNK_LEN]; 3],
    ) {
        let one = _mm256_set1_ps(1.0);
        let transmittance = |v: __m256, m: __m256| {
            let [r, g, b, _] = rows4(table, table_coord(c, v));
            [r, g, b].map(|od| _mm256_blendv_ps(one, exp_neg(od), m))
        };
        chunks::<T, SKIP, _>(c, line, k0, n, [one; 3], transmittance, |j, t| {
            for (o, tc) in out.iter_mut().zip(t) {
                // SAFETY: j + 8 ≤ n + 7 < CHUNK_LEN.
                unsafe { _mm256_storeu_ps(o.as_mut_ptr().add(j), tc) };
            }
        });
    }

    /// Raw values; with `SKIP`, NaN in the bricks the sampler's mask marks.
    #[target_feature(enable = "avx2,fma")]
    pub(super) fn values<T: Voxel, const SKIP: bool>(
        c: &Classifier<'_, T>,
        line: Line,
        k0: u32,
        n: usize,
        off: usize,
        out: &mut [f32; super::CHUNK_LEN],
    ) {
        let nan = _mm256_set1_ps(f32::NAN);
        let raw = |v: __m256, m: __m256| {
            if SKIP { _mm256_blendv_ps(nan, v, m) } else { v }
        };
        chunks::<T, SKIP, _>(c, line, k0, n, nan, raw, |j, v| {
            // SAFETY: off + j + 8 < CHUNK_LEN as in `eye`.
            unsafe { _mm256_storeu_ps(out.as_mut_ptr().add(off + j), v) }
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::sampler::Sampler;
    use crate::cpu::tables::{LightTables, SEGMENT_TABLE_SIZE};
    use crate::plan::BRICK;
    use crate::scene::TransferFunction;
    use crate::tf_table::TfTable;

    /// The SIMD kernels (each the CPU has) equal the scalar twin on odd shapes, lines leaving
    /// the volume, empty bricks (and, without skipping, every brick occupied) and every voxel
    /// type: within 1e-4 in opacity, colour and transmittance (scalar and per channel) and 2e-6
    /// of the voxel range in raw values (the SIMD lerps are fused multiply-adds); and they
    /// write nothing past the run.
    #[test]
    fn simd_kernels_equal_the_scalar_twin() {
        let isas: Vec<Isa> = [Isa::Avx2, Isa::Avx512]
            .into_iter()
            .filter(|i| i.supported())
            .collect();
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
        let tables = SegmentTables::build_for(
            &tf,
            1,
            0.7,
            LightTables {
                path_scales: [1.2, 1.7].into_iter(),
                channels: 1,
                own_extinction: false,
            },
        );
        let rgb = SegmentTables::build_for(
            &tf,
            1,
            0.7,
            LightTables {
                path_scales: [1.2, 1.7].into_iter(),
                channels: 3,
                own_extinction: true,
            },
        );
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
}
