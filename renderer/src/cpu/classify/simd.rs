//! The SIMD kernels, written once for every vector width: `kernels!` instantiates them as
//! `avx2` (8 lanes, AVX2 + FMA) and `avx512` (16 lanes, AVX-512F) over the width's operations
//! (`w8`, `w16`: the same names, one intrinsic each, plus the few steps that differ by width:
//! lane masks, stores, the table-row reads). Every kernel function carries its width's target
//! features, so the operations inline into it and are safe to call there.
//!
//! Every gather reads inside its slice: voxel indices come from positions clamped to
//! `[0, n − 1]` and bases clamped to `n − 2` per axis (so the upper taps are voxels); the
//! 4-byte reads of u8 and u16 pairs have their address held inside the slice and the difference
//! shifted out; table indices are clamped to `K − 1` of a `K + 1` table; brick indices come
//! from clamped voxels.

/// Segment-table row `i` of `[f32; 4]` rows at `p` interpolated towards row `i + 1` by `f`, all
/// four channels in one 128-bit operation: the per-lane step of both widths' `rows4`. A macro,
/// not a closure: with the one-pass eye kernels calling `rows4` too, LLVM stopped inlining a
/// closure here (the unshaded ray cast then spent 8 % of its frame in the call).
macro_rules! table_row {
    ($p:expr, $i:expr, $f:expr) => {{
        // SAFETY: `table_coord` clamps i to K − 1, so rows i and i + 1 ≤ K lie in the K + 1
        // rows of every segment table.
        let (lo, hi) = unsafe {
            let r = $p.add(4 * $i as usize);
            (_mm_loadu_ps(r), _mm_loadu_ps(r.add(4)))
        };
        _mm_fmadd_ps(_mm_set1_ps($f), _mm_sub_ps(hi, lo), lo)
    }};
}

/// The operations of one vector width, under the names the kernels use.
macro_rules! width_ops {
    (
        $feat:literal, $w:literal, paired: $paired:literal,
        f32: $F:ty, i32: $I:ty, shift: $S:ty,
        {
            splat: $splat:ident, add: $add:ident, sub: $sub:ident, mul: $mul:ident,
            min: $min:ident, max: $max:ident, fmadd: $fmadd:ident, zero: $zero:ident,
            trunc: $trunc:ident, round: $round:ident, to_f32: $to_f32:ident, bits: $bits:ident,
            splat_i: $splat_i:ident, add_i: $add_i:ident, sub_i: $sub_i:ident,
            mul_i: $mul_i:ident, min_i: $min_i:ident, and_i: $and_i:ident, srlv: $srlv:ident,
            srli: $srli:ident, slli: $slli:ident, loadu: $loadu:ident,
            gather_i: $gather_i:ident, gather_f: $gather_f:ident,
        }
    ) => {
        pub type F = $F;
        pub type I = $I;
        /// Lanes per vector.
        pub const W: usize = $w;
        /// Whether a loop takes two vectors per iteration (both vectors' gathers issued before
        /// either result is used).
        pub const PAIRED: bool = $paired;

        #[inline]
        #[target_feature(enable = $feat)]
        pub fn splat(x: f32) -> F {
            $splat(x)
        }
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn add(a: F, b: F) -> F {
            $add(a, b)
        }
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn sub(a: F, b: F) -> F {
            $sub(a, b)
        }
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn mul(a: F, b: F) -> F {
            $mul(a, b)
        }
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn min(a: F, b: F) -> F {
            $min(a, b)
        }
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn max(a: F, b: F) -> F {
            $max(a, b)
        }
        /// `a·b + c`, fused.
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn fmadd(a: F, b: F, c: F) -> F {
            $fmadd(a, b, c)
        }
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn zero() -> F {
            $zero()
        }
        /// Towards zero.
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn trunc(a: F) -> I {
            $trunc(a)
        }
        /// To nearest.
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn round(a: F) -> I {
            $round(a)
        }
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn to_f32(a: I) -> F {
            $to_f32(a)
        }
        /// The same bits as f32.
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn bits(a: I) -> F {
            $bits(a)
        }
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn splat_i(x: i32) -> I {
            $splat_i(x)
        }
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn add_i(a: I, b: I) -> I {
            $add_i(a, b)
        }
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn sub_i(a: I, b: I) -> I {
            $sub_i(a, b)
        }
        /// The low 32 bits of the product.
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn mul_i(a: I, b: I) -> I {
            $mul_i(a, b)
        }
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn min_i(a: I, b: I) -> I {
            $min_i(a, b)
        }
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn and_i(a: I, b: I) -> I {
            $and_i(a, b)
        }
        /// Logical right shift per lane by the lanes of `s`.
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn srlv(a: I, s: I) -> I {
            $srlv(a, s)
        }
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn srli<const S: $S>(a: I) -> I {
            $srli::<S>(a)
        }
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn slli<const S: $S>(a: I) -> I {
            $slli::<S>(a)
        }
        /// `0, 1, …, W − 1`.
        #[inline]
        #[target_feature(enable = $feat)]
        pub fn iota() -> F {
            const IOTA: [f32; 16] = [
                0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0, 13.0, 14.0,
                15.0,
            ];
            // SAFETY: W ≤ 16 floats.
            unsafe { $loadu(IOTA.as_ptr()) }
        }
        /// `p[i]` per lane, `i` scaled by `S` bytes.
        ///
        /// # Safety
        /// Every lane's 4 bytes lie in `p`'s allocation.
        #[inline]
        #[target_feature(enable = $feat)]
        pub unsafe fn gather_i<const S: i32>(p: *const i32, i: I) -> I {
            // SAFETY: the caller's contract.
            unsafe { $gather_i::<S>(p, i) }
        }
        /// `p[i]` per lane.
        ///
        /// # Safety
        /// Every lane indexes `p`'s allocation.
        #[inline]
        #[target_feature(enable = $feat)]
        pub unsafe fn gather_f(p: *const f32, i: I) -> F {
            // SAFETY: the caller's contract.
            unsafe { $gather_f(p, i) }
        }
    };
}

mod w8 {
    //! AVX2 + FMA, 8 lanes. A mask is a vector of all-ones / zero lanes.

    use crate::cpu::tables::SEGMENT_TABLE_SIZE;
    use std::arch::x86_64::*;

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn gather_f_(p: *const f32, i: __m256i) -> __m256 {
        // SAFETY: the caller's contract.
        unsafe { _mm256_i32gather_ps::<4>(p, i) }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn gather_i_<const S: i32>(p: *const i32, i: __m256i) -> __m256i {
        // SAFETY: the caller's contract.
        unsafe { _mm256_i32gather_epi32::<S>(p, i) }
    }

    width_ops!("avx2,fma", 8, paired: true, f32: __m256, i32: __m256i, shift: i32, {
        splat: _mm256_set1_ps, add: _mm256_add_ps, sub: _mm256_sub_ps, mul: _mm256_mul_ps,
        min: _mm256_min_ps, max: _mm256_max_ps, fmadd: _mm256_fmadd_ps, zero: _mm256_setzero_ps,
        trunc: _mm256_cvttps_epi32, round: _mm256_cvtps_epi32, to_f32: _mm256_cvtepi32_ps,
        bits: _mm256_castsi256_ps, splat_i: _mm256_set1_epi32, add_i: _mm256_add_epi32,
        sub_i: _mm256_sub_epi32, mul_i: _mm256_mullo_epi32, min_i: _mm256_min_epi32,
        and_i: _mm256_and_si256, srlv: _mm256_srlv_epi32, srli: _mm256_srli_epi32,
        slli: _mm256_slli_epi32, loadu: _mm256_loadu_ps, gather_i: gather_i_, gather_f: gather_f_,
    });

    pub type M = __m256;

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn floor(a: F) -> F {
        _mm256_floor_ps(a)
    }

    /// Lanes `j..j + W` valid below `n`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn valid(j: usize, n: usize) -> M {
        let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let left = _mm256_set1_epi32((n - j) as i32);
        _mm256_castsi256_ps(_mm256_cmpgt_epi32(left, lane))
    }

    /// The lanes whose gathered occupancy (−1 or 0) is set.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn set_lanes(occ: I) -> M {
        _mm256_castsi256_ps(occ)
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn and_m(a: M, b: M) -> M {
        _mm256_and_ps(a, b)
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn or_m(a: M, b: M) -> M {
        _mm256_or_ps(a, b)
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn none(m: M) -> bool {
        _mm256_movemask_ps(m) == 0
    }

    /// `a` in the lanes of `m`, else 0.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn keep(m: M, a: F) -> F {
        _mm256_and_ps(a, m)
    }

    /// `set` in the lanes of `m`, else `unset`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn select(m: M, unset: F, set: F) -> F {
        _mm256_blendv_ps(unset, set, m)
    }

    /// Lanes `lo..hi` (`lo ≤ W`, `hi ≤ W`).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn lanes_in(lo: usize, hi: usize) -> M {
        _mm256_andnot_ps(valid(0, lo), valid(0, hi))
    }

    /// The lanes where `a ≥ b` (not where either is NaN).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn ge(a: F, b: F) -> M {
        _mm256_cmp_ps::<_CMP_GE_OQ>(a, b)
    }

    /// The lanes of `m` from `p`, 0 in the others, which are not read.
    ///
    /// # Safety
    /// The lanes of `m` lie in one array from `p`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn load_m(p: *const f32, m: M) -> F {
        // SAFETY: the caller's contract; a masked load reads no other lane.
        unsafe { _mm256_maskload_ps(p, _mm256_castps_si256(m)) }
    }

    /// Stores the lanes of `m` at `p`; no other lane is touched.
    ///
    /// # Safety
    /// The lanes of `m` lie in one array from `p`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn store_m(p: *mut f32, a: F, m: M) {
        // SAFETY: the caller's contract; a masked store touches no other lane.
        unsafe { _mm256_maskstore_ps(p, _mm256_castps_si256(m), a) }
    }

    /// Stores all 8 lanes at `p` (the runs' arrays are padded for the lanes past a run's end,
    /// [`super::super::CHUNK_PAD`]); `valid` is not needed.
    ///
    /// # Safety
    /// `p .. p + 8` lies in one array.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn store(p: *mut f32, a: F, _valid: M) {
        // SAFETY: the caller's contract.
        unsafe { _mm256_storeu_ps(p, a) }
    }

    /// All four channels of a `[f32; 4]`-row segment table at the lanes' table coordinates,
    /// each interpolated between rows `i` and `i + 1`: per lane the two rows in two 16-byte
    /// loads and the four channels interpolated at once, then a transpose. Eight loads instead
    /// of eight hardware gathers, which are slow on AMD Zen (ICS frames 8–9 % faster there).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn rows4(tab: &[[f32; 4]], (i, f): (I, F)) -> [F; 4] {
        debug_assert!(tab.len() > SEGMENT_TABLE_SIZE);
        let mut idx = [0i32; 8];
        let mut fr = [0f32; 8];
        // SAFETY: 8 lanes into 8-element arrays.
        unsafe {
            _mm256_storeu_si256(idx.as_mut_ptr() as *mut __m256i, i);
            _mm256_storeu_ps(fr.as_mut_ptr(), f);
        }
        let p = tab.as_ptr() as *const f32;
        macro_rules! lane {
            ($k:expr) => {
                table_row!(p, idx[$k], fr[$k])
            };
        }
        // y_k = [lane k | lane k + 4], each [c0 c1 c2 c3]; then a 4 × 4 transpose per half.
        let y: [__m256; 4] = [
            _mm256_set_m128(lane!(4), lane!(0)),
            _mm256_set_m128(lane!(5), lane!(1)),
            _mm256_set_m128(lane!(6), lane!(2)),
            _mm256_set_m128(lane!(7), lane!(3)),
        ];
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

    /// Entries `i` and `i + 1` of a scalar table at the lanes' table coordinates, and the
    /// fraction: per lane both entries in one 8-byte read, then a deinterleave. Eight loads
    /// instead of two hardware gathers.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub fn entries2(tab: *const f32, (i, f): (I, F)) -> (F, F, F) {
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
}

mod w16 {
    //! AVX-512F, 16 lanes. A mask is a mask register; stores are masked, so a run writes only
    //! its own entries.

    use crate::cpu::tables::SEGMENT_TABLE_SIZE;
    use std::arch::x86_64::*;

    #[inline]
    #[target_feature(enable = "avx512f,avx2,fma")]
    unsafe fn gather_f_(p: *const f32, i: __m512i) -> __m512 {
        // SAFETY: the caller's contract.
        unsafe { _mm512_i32gather_ps::<4>(i, p) }
    }

    #[inline]
    #[target_feature(enable = "avx512f,avx2,fma")]
    unsafe fn gather_i_<const S: i32>(p: *const i32, i: __m512i) -> __m512i {
        // SAFETY: the caller's contract.
        unsafe { _mm512_i32gather_epi32::<S>(i, p) }
    }

    width_ops!("avx512f,avx2,fma", 16, paired: false, f32: __m512, i32: __m512i, shift: u32, {
        splat: _mm512_set1_ps, add: _mm512_add_ps, sub: _mm512_sub_ps, mul: _mm512_mul_ps,
        min: _mm512_min_ps, max: _mm512_max_ps, fmadd: _mm512_fmadd_ps, zero: _mm512_setzero_ps,
        trunc: _mm512_cvttps_epi32, round: _mm512_cvtps_epi32, to_f32: _mm512_cvtepi32_ps,
        bits: _mm512_castsi512_ps, splat_i: _mm512_set1_epi32, add_i: _mm512_add_epi32,
        sub_i: _mm512_sub_epi32, mul_i: _mm512_mullo_epi32, min_i: _mm512_min_epi32,
        and_i: _mm512_and_si512, srlv: _mm512_srlv_epi32, srli: _mm512_srli_epi32,
        slli: _mm512_slli_epi32, loadu: _mm512_loadu_ps, gather_i: gather_i_, gather_f: gather_f_,
    });

    pub type M = __mmask16;

    /// Towards −∞ (round-scale with the exceptions suppressed).
    #[inline]
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub fn floor(a: F) -> F {
        _mm512_roundscale_ps::<0x09>(a)
    }

    /// Lanes `j..j + W` valid below `n`.
    #[inline]
    pub fn valid(j: usize, n: usize) -> M {
        let left = n - j;
        if left >= W {
            M::MAX
        } else {
            ((1u32 << left) - 1) as M
        }
    }

    /// The lanes whose gathered occupancy (−1 or 0) is set.
    #[inline]
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub fn set_lanes(occ: I) -> M {
        _mm512_test_epi32_mask(occ, occ)
    }

    #[inline]
    pub fn and_m(a: M, b: M) -> M {
        a & b
    }

    #[inline]
    pub fn or_m(a: M, b: M) -> M {
        a | b
    }

    #[inline]
    pub fn none(m: M) -> bool {
        m == 0
    }

    /// `a` in the lanes of `m`, else 0.
    #[inline]
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub fn keep(m: M, a: F) -> F {
        _mm512_maskz_mov_ps(m, a)
    }

    /// `set` in the lanes of `m`, else `unset`.
    #[inline]
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub fn select(m: M, unset: F, set: F) -> F {
        _mm512_mask_blend_ps(m, unset, set)
    }

    /// Lanes `lo..hi` (`lo ≤ W`, `hi ≤ W`).
    #[inline]
    pub fn lanes_in(lo: usize, hi: usize) -> M {
        valid(0, hi) & !valid(0, lo)
    }

    /// The lanes where `a ≥ b` (not where either is NaN).
    #[inline]
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub fn ge(a: F, b: F) -> M {
        _mm512_cmp_ps_mask::<_CMP_GE_OQ>(a, b)
    }

    /// The lanes of `m` from `p`, 0 in the others, which are not read.
    ///
    /// # Safety
    /// The lanes of `m` lie in one array from `p`.
    #[inline]
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub unsafe fn load_m(p: *const f32, m: M) -> F {
        // SAFETY: the caller's contract; a masked load reads no other lane.
        unsafe { _mm512_maskz_loadu_ps(m, p) }
    }

    /// Stores the lanes of `m` at `p`; no other lane is touched.
    ///
    /// # Safety
    /// The lanes of `m` lie in one array from `p`.
    #[inline]
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub unsafe fn store_m(p: *mut f32, a: F, m: M) {
        // SAFETY: the caller's contract.
        unsafe { _mm512_mask_storeu_ps(p, m, a) }
    }

    /// Stores the lanes of `valid` at `p`; no other lane is touched.
    ///
    /// # Safety
    /// The lanes of `valid` lie in one array from `p`.
    #[inline]
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub unsafe fn store(p: *mut f32, a: F, valid: M) {
        // SAFETY: the caller's contract; a masked store touches no other lane.
        unsafe { _mm512_mask_storeu_ps(p, valid, a) }
    }

    /// [`super::w8::rows4`] on 16 lanes: per lane the two rows in two 16-byte loads and the
    /// four channels interpolated at once, four lanes to a register, then a 4 × 4 transpose in
    /// each 128-bit lane.
    #[inline]
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub fn rows4(tab: &[[f32; 4]], (i, f): (I, F)) -> [F; 4] {
        debug_assert!(tab.len() > SEGMENT_TABLE_SIZE);
        let mut idx = [0i32; 16];
        let mut fr = [0f32; 16];
        // SAFETY: 16 lanes into 16-element arrays.
        unsafe {
            _mm512_storeu_si512(idx.as_mut_ptr() as *mut __m512i, i);
            _mm512_storeu_ps(fr.as_mut_ptr(), f);
        }
        let p = tab.as_ptr() as *const f32;
        macro_rules! lane {
            ($k:expr) => {
                table_row!(p, idx[$k], fr[$k])
            };
        }
        // y_k = [lane k | k + 4 | k + 8 | k + 12], each [c0 c1 c2 c3].
        macro_rules! quad {
            ($k:expr) => {{
                let z = _mm512_castps128_ps512(lane!($k));
                let z = _mm512_insertf32x4::<1>(z, lane!($k + 4));
                let z = _mm512_insertf32x4::<2>(z, lane!($k + 8));
                _mm512_insertf32x4::<3>(z, lane!($k + 12))
            }};
        }
        let y: [__m512; 4] = [quad!(0), quad!(1), quad!(2), quad!(3)];
        let t0 = _mm512_unpacklo_ps(y[0], y[1]);
        let t1 = _mm512_unpackhi_ps(y[0], y[1]);
        let t2 = _mm512_unpacklo_ps(y[2], y[3]);
        let t3 = _mm512_unpackhi_ps(y[2], y[3]);
        [
            _mm512_shuffle_ps::<0x44>(t0, t2),
            _mm512_shuffle_ps::<0xEE>(t0, t2),
            _mm512_shuffle_ps::<0x44>(t1, t3),
            _mm512_shuffle_ps::<0xEE>(t1, t3),
        ]
    }

    /// Entries `i` and `i + 1` of a scalar table at the lanes' table coordinates, and the
    /// fraction: both entries of a lane in one 8-byte element of two hardware gathers, then a
    /// deinterleave.
    #[inline]
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub fn entries2(tab: *const f32, (i, f): (I, F)) -> (F, F, F) {
        let lo8 = _mm512_castsi512_si256(i);
        let hi8 = _mm512_extracti64x4_epi64::<1>(i);
        // SAFETY: `table_coord` clamps i to K − 1, so entries i and i + 1 ≤ K lie in the K + 1
        // entries of every light table (`Classifier::light` asserts the length).
        let (a, b) = unsafe {
            (
                _mm512_castpd_ps(_mm512_i32gather_pd::<4>(lo8, tab as *const f64)),
                _mm512_castpd_ps(_mm512_i32gather_pd::<4>(hi8, tab as *const f64)),
            )
        };
        const EVEN: [i32; 16] = [0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30];
        const ODD: [i32; 16] = [1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31];
        // SAFETY: 16 integers each.
        let (even, odd) = unsafe {
            (
                _mm512_loadu_si512(EVEN.as_ptr() as *const __m512i),
                _mm512_loadu_si512(ODD.as_ptr() as *const __m512i),
            )
        };
        (
            _mm512_permutex2var_ps(a, even, b),
            _mm512_permutex2var_ps(a, odd, b),
            f,
        )
    }
}

/// The kernels over the operations of module `$ops`, each function with target features
/// `$feat`.
macro_rules! kernels {
    ($name:ident, $ops:ident, $feat:literal) => {
        pub(super) mod $name {
            use super::$ops::*;
            use crate::cpu::classify::{
                CHUNK, CHUNK_LEN, Classifier, EyeChunk, EyeRun, Line, RunLight,
            };
            use crate::cpu::composite::RowAcc;
            use crate::cpu::sampler::{Voxel, VoxelKind};
            use crate::cpu::tables::SEGMENT_TABLE_SIZE;

            /// The per-lane state after positions: base index, fractions.
            struct Lanes {
                idx: I,
                /// Index into the row pairs (`x + nx·y + nx·(ny − 1)·z`; unused without them).
                pidx: I,
                fx: F,
                fy: F,
                fz: F,
            }

            #[inline]
            #[target_feature(enable = $feat)]
            fn positions<T: Voxel>(
                c: &Classifier<'_, T>,
                line: Line,
                k0: u32,
                j: usize,
            ) -> (Lanes, I) {
                let s = &c.vol;
                let k = add(splat((k0 + j as u32) as f32), iota());
                let axis = |a: usize| {
                    let p = fmadd(k, splat(line.b[a]), splat(line.a[a]));
                    // max first: NaN → 0.
                    let x = min(max(p, zero()), splat(s.hi[a]));
                    let i = min_i(trunc(x), splat_i(s.base_max[a] as i32));
                    (i, sub(x, to_f32(i)))
                };
                let (ix, fx) = axis(0);
                let (iy, fy) = axis(1);
                let (iz, fz) = axis(2);
                let row_y = add_i(ix, mul_i(iy, splat_i(s.row as i32)));
                let idx = add_i(row_y, mul_i(iz, splat_i(s.plane as i32)));
                let pidx = add_i(row_y, mul_i(iz, splat_i(s.pair_plane as i32)));
                let brick = add_i(
                    srli::<3>(ix),
                    add_i(
                        mul_i(srli::<3>(iy), splat_i(s.brick_row as i32)),
                        mul_i(srli::<3>(iz), splat_i(s.brick_plane as i32)),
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

            /// The lanes whose brick may be visible.
            #[inline]
            #[target_feature(enable = $feat)]
            fn occupied<T: Voxel>(c: &Classifier<'_, T>, brick: I) -> M {
                let occ = c.vol.occupied_mask();
                // SAFETY: brick indices come from clamped voxels, so they index `occ`.
                set_lanes(unsafe { gather_i::<4>(occ.as_ptr(), brick) })
            }

            /// The two x-neighbours `(v(i), v(i + tap))` of the lanes' voxel indices, as f32.
            #[inline]
            #[target_feature(enable = $feat)]
            fn pair<T: Voxel>(c: &Classifier<'_, T>, idx: I) -> (F, F) {
                let s = &c.vol;
                let two = s.tap[0] != 0;
                match T::KIND {
                    VoxelKind::U8 => {
                        // 4 bytes from each voxel index, the address held 4 bytes before the
                        // end and the difference shifted out, so nothing past the volume is
                        // read.
                        let addr = min_i(idx, splat_i(s.data_len() as i32 - 4));
                        let sh = slli::<3>(sub_i(idx, addr));
                        // SAFETY: addr + 3 < len (`simd_ready` checks len ≥ 4).
                        let g = unsafe { gather_i::<1>(s.data_ptr() as *const i32, addr) };
                        let g = srlv(g, sh);
                        let m = splat_i(0xFF);
                        let lo = and_i(g, m);
                        let hi = if two { and_i(srli::<8>(g), m) } else { lo };
                        (to_f32(lo), to_f32(hi))
                    }
                    VoxelKind::U16 => {
                        let addr = min_i(idx, splat_i(s.data_len() as i32 - 2));
                        let sh = slli::<4>(sub_i(idx, addr));
                        // SAFETY: 2·addr + 3 < 2·len (`simd_ready` checks len ≥ 2).
                        let g = unsafe { gather_i::<2>(s.data_ptr() as *const i32, addr) };
                        let g = srlv(g, sh);
                        let lo = and_i(g, splat_i(0xFFFF));
                        let hi = if two { srli::<16>(g) } else { lo };
                        (to_f32(lo), to_f32(hi))
                    }
                    VoxelKind::F32 => {
                        let p = s.data_ptr() as *const f32;
                        // SAFETY: `i` and `i + tap` are voxel indices.
                        unsafe {
                            let lo = gather_f(p, idx);
                            let hi = if two {
                                gather_f(p, add_i(idx, splat_i(1)))
                            } else {
                                lo
                            };
                            (lo, hi)
                        }
                    }
                }
            }

            #[inline]
            #[target_feature(enable = $feat)]
            fn lerp(a: F, b: F, t: F) -> F {
                fmadd(t, sub(b, a), a)
            }

            /// The trilinear scalar of the lanes (raw units).
            #[inline]
            #[target_feature(enable = $feat)]
            fn trilinear<T: Voxel>(c: &Classifier<'_, T>, l: &Lanes) -> F {
                let s = &c.vol;
                if let Some(pairs) = s.pairs() {
                    // The same operations in the same order as below, from 2 gathers instead
                    // of 4.
                    let quad = |i: I| {
                        // SAFETY: a base index has x ≤ nx − 2 and y ≤ ny − 2 (and z ≤ nz − 2
                        // where the z tap is added), so its 4 bytes at 2·i lie in its row pair
                        // (`row_pairs`).
                        let g = unsafe { gather_i::<2>(pairs.as_ptr() as *const i32, i) };
                        let m = splat_i(0xFF);
                        let b = |k: i32| to_f32(and_i(srlv(g, splat_i(8 * k)), m));
                        let c0 = lerp(b(0), b(2), l.fx);
                        let c1 = lerp(b(1), b(3), l.fx);
                        lerp(c0, c1, l.fy)
                    };
                    let up = splat_i(if s.tap[2] != 0 {
                        s.pair_plane as i32
                    } else {
                        0
                    });
                    return lerp(quad(l.pidx), quad(add_i(l.pidx, up)), l.fz);
                }
                let ty = splat_i(s.tap[1] as i32);
                let tz = splat_i(s.tap[2] as i32);
                let i01 = add_i(l.idx, ty);
                let i10 = add_i(l.idx, tz);
                let i11 = add_i(i01, tz);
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

            /// Table coordinate → (entry index, fraction).
            #[inline]
            #[target_feature(enable = $feat)]
            fn table_coord<T: Voxel>(c: &Classifier<'_, T>, v: F) -> (I, F) {
                let x = max(mul(v, splat(c.to_table)), zero());
                let i = min_i(trunc(x), splat_i((SEGMENT_TABLE_SIZE - 1) as i32));
                (i, sub(x, to_f32(i)))
            }

            /// [`crate::cpu::tables::exp_neg`] per lane, the same operations in the same order
            /// (with fused multiply-adds in the polynomial).
            #[inline]
            #[target_feature(enable = $feat)]
            fn exp_neg(x: F) -> F {
                let y = max(mul(x, splat(-std::f32::consts::LOG2_E)), splat(-126.0));
                let n = floor(add(y, splat(0.5)));
                let f = sub(y, n);
                let mut p = splat(0.000_154_035_3);
                for k in [
                    0.001_333_355,
                    0.009_618_129,
                    0.055_504_11,
                    0.240_226_5,
                    std::f32::consts::LN_2,
                    1.0,
                ] {
                    p = fmadd(p, f, splat(k));
                }
                mul(bits(slli::<23>(add_i(round(n), splat_i(127)))), p)
            }

            /// The lanes to classify (valid below `n` and, with `SKIP`, in a brick that may be
            /// visible) and the valid ones (to store).
            #[inline]
            #[target_feature(enable = $feat)]
            fn lanes<T: Voxel, const SKIP: bool>(
                c: &Classifier<'_, T>,
                line: Line,
                k0: u32,
                j: usize,
                n: usize,
            ) -> (Lanes, M, M) {
                let v = valid(j, n);
                if SKIP {
                    let (l, brick) = positions(c, line, k0, j);
                    (l, and_m(v, occupied(c, brick)), v)
                } else {
                    // The brick index is dead here and compiled out.
                    (positions(c, line, k0, j).0, v, v)
                }
            }

            /// The lanes `0..n` of `line` from `k0`, `W` at a time: `class` turns a vector's
            /// trilinear value and mask into its result (`empty` where, with `SKIP`, no lane's
            /// brick may be visible) and `store(j, r, valid)` keeps the result of lanes
            /// `j..j + W` (the valid ones at least). Every `j` passed to `store` is below `n`.
            ///
            /// With `PAIRED`, two vectors per iteration, both vectors' brick and voxel gathers
            /// issued before either result is used: on Zen 1 one 8-lane vector's work (about
            /// 300 micro-ops) does not fit the out-of-order window, so one at a time left every
            /// gather's latency exposed. At 16 lanes on Ice Lake pairing was slower.
            #[inline]
            #[target_feature(enable = $feat)]
            fn chunks<T: Voxel, const SKIP: bool, R: Copy>(
                c: &Classifier<'_, T>,
                line: Line,
                k0: u32,
                n: usize,
                empty: R,
                class: impl Fn(F, M) -> R,
                mut store: impl FnMut(usize, R, M),
            ) {
                let mut j = 0;
                // One vector's result and valid lanes.
                let single = |j: usize| {
                    let (l, m, v) = lanes::<T, SKIP>(c, line, k0, j, n);
                    let r = if SKIP && none(m) {
                        empty
                    } else {
                        class(trilinear(c, &l), m)
                    };
                    (r, v)
                };
                if PAIRED {
                    while j + W < n {
                        let (la, ma, va) = lanes::<T, SKIP>(c, line, k0, j, n);
                        let (lb, mb, vb) = lanes::<T, SKIP>(c, line, k0, j + W, n);
                        let (ra, rb) = if SKIP && none(or_m(ma, mb)) {
                            (empty, empty)
                        } else {
                            let a = trilinear(c, &la);
                            let b = trilinear(c, &lb);
                            (class(a, ma), class(b, mb))
                        };
                        store(j, ra, va);
                        store(j + W, rb, vb);
                        j += 2 * W;
                    }
                    // At most one vector is left.
                    if j < n {
                        let (r, v) = single(j);
                        store(j, r, v);
                    }
                } else {
                    while j < n {
                        let (r, v) = single(j);
                        store(j, r, v);
                        j += W;
                    }
                }
            }

            /// An eye sample's premultiplied colour and opacity `[c·α, α]` from its trilinear
            /// value `v` (0 outside `m`).
            #[inline]
            #[target_feature(enable = $feat)]
            fn eye_rgba<T: Voxel>(c: &Classifier<'_, T>, v: F, m: M) -> [F; 4] {
                let [cr, cg, cb, od] = rows4(c.tables.eye_table(), table_coord(c, v));
                let alpha = keep(m, sub(splat(1.0), exp_neg(od)));
                [mul(cr, alpha), mul(cg, alpha), mul(cb, alpha), alpha]
            }

            #[target_feature(enable = $feat)]
            pub(in crate::cpu::classify) fn eye<T: Voxel, const SKIP: bool>(
                c: &Classifier<'_, T>,
                line: Line,
                k0: u32,
                n: usize,
                off: usize,
                out: &mut EyeChunk,
            ) {
                let rgba = |v: F, m: M| eye_rgba(c, v, m);
                chunks::<T, SKIP, _>(c, line, k0, n, [zero(); 4], rgba, |j, e, v| {
                    // SAFETY: off + j + W ≤ off + n + W − 1 < CHUNK + CHUNK_PAD (the caller
                    // asserted off + n ≤ CHUNK; `store` writes at most the valid lanes past
                    // CHUNK_PAD).
                    unsafe {
                        store(out.c[0].as_mut_ptr().add(off + j), e[0], v);
                        store(out.c[1].as_mut_ptr().add(off + j), e[1], v);
                        store(out.c[2].as_mut_ptr().add(off + j), e[2], v);
                        store(out.a.as_mut_ptr().add(off + j), e[3], v);
                    }
                });
            }

            #[target_feature(enable = $feat)]
            pub(in crate::cpu::classify) fn light<T: Voxel, const SKIP: bool>(
                c: &Classifier<'_, T>,
                table: &[f32],
                line: Line,
                k0: u32,
                n: usize,
                out: &mut [f32; CHUNK_LEN],
            ) {
                let tab = table.as_ptr();
                let one = splat(1.0);
                let transmittance = |v: F, m: M| {
                    let (lo, hi, f) = entries2(tab, table_coord(c, v));
                    select(m, one, exp_neg(lerp(lo, hi, f)))
                };
                chunks::<T, SKIP, _>(c, line, k0, n, one, transmittance, |j, t, v| {
                    // SAFETY: as in `eye`, with off = 0.
                    unsafe { store(out.as_mut_ptr().add(j), t, v) }
                });
            }

            #[target_feature(enable = $feat)]
            pub(in crate::cpu::classify) fn light_rgb<T: Voxel, const SKIP: bool>(
                c: &Classifier<'_, T>,
                table: &[[f32; 4]],
                line: Line,
                k0: u32,
                n: usize,
                out: &mut [[f32; CHUNK_LEN]; 3],
            ) {
                let one = splat(1.0);
                let transmittance = |v: F, m: M| {
                    let [r, g, b, _] = rows4(table, table_coord(c, v));
                    [r, g, b].map(|od| select(m, one, exp_neg(od)))
                };
                chunks::<T, SKIP, _>(c, line, k0, n, [one; 3], transmittance, |j, t, v| {
                    for (o, tc) in out.iter_mut().zip(t) {
                        // SAFETY: as in `eye`, with off = 0.
                        unsafe { store(o.as_mut_ptr().add(j), tc, v) };
                    }
                });
            }

            /// [`Classifier::eye_composite`] with the brick test (`SKIP`), front to back
            /// (`FTB`) and shading `S`: 0 ambient ([`RunLight::None`]); 1 the slab-front light
            /// and 2 the locally attenuated one ([`EyeRun::local`]) with [`RunLight::Scalar`];
            /// 3 and 4 the same with [`RunLight::Summed`]. Per vector of pixels, the accumulators and the light are
            /// loaded once, then every lattice point in slab order is classified as `eye`
            /// does and composited as `composite`'s kernel does, the same operations in the
            /// same order per pixel; a lattice point no lane of the vector takes is skipped,
            /// which is exact (its samples have α = 0 and c·α = 0).
            #[target_feature(enable = $feat)]
            fn eye_composite_<T: Voxel, const SKIP: bool, const FTB: bool, const S: u8>(
                c: &Classifier<'_, T>,
                run: &EyeRun<'_>,
                acc: &mut RowAcc<'_>,
            ) {
                let len = run.len;
                let RowAcc { c: [cr, cg, cb], t } = acc;
                assert!(len <= CHUNK && run.lines.len() == run.spans.len());
                assert!(cr.len() >= len && cg.len() >= len && cb.len() >= len && t.len() >= len);
                let (lk, e) = match run.light {
                    RunLight::Scalar(lk) => (Some(lk), None),
                    RunLight::Summed(e) => (None, Some(e)),
                    RunLight::None => (None, None),
                };
                let (one, half) = (splat(1.0), splat(0.5));
                let (ka, kd, eps) = (
                    splat(run.lighting.ka),
                    splat(run.lighting.kd),
                    splat(run.lighting.eps),
                );
                let rad = run.lighting.rad.map(|r| splat(r));
                let mut o = 0;
                while o < len {
                    let v = valid(o, len);
                    let px0 = run.c0 + o as u32;
                    // SAFETY: the lanes of `v` are `o .. len`, inside each accumulator and
                    // inside the light's arrays (CHUNK ≥ len).
                    let (mut ar, mut ag, mut ab, mut at) = unsafe {
                        (
                            load_m(cr.as_ptr().add(o), v),
                            load_m(cg.as_ptr().add(o), v),
                            load_m(cb.as_ptr().add(o), v),
                            load_m(t.as_ptr().add(o), v),
                        )
                    };
                    // SAFETY (both): as above.
                    let lk = match lk {
                        Some(lk) if S == 1 || S == 2 => unsafe { load_m(lk.as_ptr().add(o), v) },
                        _ => zero(),
                    };
                    let e = match e {
                        Some(e) if S >= 3 => e
                            .each_ref()
                            .map(|e| unsafe { load_m(e.as_ptr().add(o), v) }),
                        _ => [zero(); 3],
                    };
                    // Terminated before the slab: no sample (front to back only).
                    let live = if FTB { keep(ge(at, eps), one) } else { one };
                    let mut tl = one;
                    for (line, &(s0, s1)) in run.lines.iter().zip(run.spans) {
                        let lo = (s0.saturating_sub(px0) as usize).min(W);
                        let hi = (s1.saturating_sub(px0) as usize).min(W);
                        if lo >= hi {
                            continue;
                        }
                        let (l, brick) = positions(c, *line, px0, 0);
                        let mut m = and_m(lanes_in(lo, hi), v);
                        if SKIP {
                            m = and_m(m, occupied(c, brick));
                        }
                        if none(m) {
                            continue;
                        }
                        // The chunk's entries as `eye` stores them, then the kernel's steps.
                        let [sr, sg, sb, alpha] = eye_rgba(c, trilinear(c, &l), m);
                        let a = mul(alpha, live);
                        let sh = match S {
                            0 => [ka; 3],
                            1 | 2 => {
                                let lseg = if S == 2 {
                                    mul(mul(lk, tl), sub(one, mul(half, a)))
                                } else {
                                    lk
                                };
                                rad.map(|r| add(ka, mul(mul(kd, lseg), r)))
                            }
                            _ => {
                                let f = if S == 4 {
                                    mul(mul(kd, tl), sub(one, mul(half, a)))
                                } else {
                                    kd
                                };
                                e.map(|e| add(ka, mul(f, e)))
                            }
                        };
                        let p = [sr, sg, sb].map(|x| mul(x, live));
                        let oma = sub(one, a);
                        let accs = [&mut ar, &mut ag, &mut ab];
                        for (acc, (p, sh)) in accs.into_iter().zip(p.into_iter().zip(sh)) {
                            *acc = if FTB {
                                add(*acc, mul(mul(at, p), sh))
                            } else {
                                add(mul(p, sh), mul(oma, *acc))
                            };
                        }
                        at = mul(at, oma);
                        tl = mul(tl, oma);
                    }
                    // SAFETY: as the loads.
                    unsafe {
                        store_m(cr.as_mut_ptr().add(o), ar, v);
                        store_m(cg.as_mut_ptr().add(o), ag, v);
                        store_m(cb.as_mut_ptr().add(o), ab, v);
                        store_m(t.as_mut_ptr().add(o), at, v);
                    }
                    o += W;
                }
            }

            /// [`Classifier::eye_composite`] in the instance for the run's brick test, order,
            /// light and shading.
            #[target_feature(enable = $feat)]
            pub(in crate::cpu::classify) fn eye_composite<T: Voxel>(
                c: &Classifier<'_, T>,
                run: &EyeRun<'_>,
                acc: &mut RowAcc<'_>,
            ) {
                let s = match (run.light, run.local) {
                    (RunLight::None, _) => 0,
                    (RunLight::Scalar(_), false) => 1,
                    (RunLight::Scalar(_), true) => 2,
                    (RunLight::Summed(_), false) => 3,
                    (RunLight::Summed(_), true) => 4,
                };
                macro_rules! go {
                    ($skip:literal, $ftb:literal) => {
                        match s {
                            0 => eye_composite_::<T, $skip, $ftb, 0>(c, run, acc),
                            1 => eye_composite_::<T, $skip, $ftb, 1>(c, run, acc),
                            2 => eye_composite_::<T, $skip, $ftb, 2>(c, run, acc),
                            3 => eye_composite_::<T, $skip, $ftb, 3>(c, run, acc),
                            _ => eye_composite_::<T, $skip, $ftb, 4>(c, run, acc),
                        }
                    };
                }
                match (c.skip, run.ftb) {
                    (true, true) => go!(true, true),
                    (true, false) => go!(true, false),
                    (false, true) => go!(false, true),
                    (false, false) => go!(false, false),
                }
            }

            /// Raw values; with `SKIP`, NaN in the bricks the sampler's mask marks.
            #[target_feature(enable = $feat)]
            pub(in crate::cpu::classify) fn values<T: Voxel, const SKIP: bool>(
                c: &Classifier<'_, T>,
                line: Line,
                k0: u32,
                n: usize,
                off: usize,
                out: &mut [f32; CHUNK_LEN],
            ) {
                let nan = splat(f32::NAN);
                let raw = |v: F, m: M| if SKIP { select(m, nan, v) } else { v };
                chunks::<T, SKIP, _>(c, line, k0, n, nan, raw, |j, v, valid| {
                    // SAFETY: as in `eye`.
                    unsafe { store(out.as_mut_ptr().add(off + j), v, valid) }
                });
            }
        }
    };
}

kernels!(avx2, w8, "avx2,fma");
kernels!(avx512, w16, "avx512f,avx2,fma");
