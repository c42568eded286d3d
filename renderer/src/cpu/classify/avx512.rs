//! The AVX-512 kernels: the AVX2 kernels' operations in the same order on 16 lanes, with mask
//! registers for the valid and occupied lanes and masked stores (so a run writes only its own
//! entries). Every gather reads inside its slice for the AVX2 kernels' reasons: voxel indices
//! come from positions clamped to `[0, n − 1]` and bases clamped to `n − 2` per axis; the
//! 4-byte reads of u8 and u16 pairs have their address held inside the slice and the difference
//! shifted out; table indices are clamped to `K − 1` of a `K + 1` table; brick indices come
//! from clamped voxels.

use super::{Classifier, EyeChunk, Line};
use crate::cpu::sampler::{Voxel, VoxelKind};
use crate::cpu::tables::SEGMENT_TABLE_SIZE;
use std::arch::x86_64::*;

/// Lanes per vector.
const W: usize = 16;

/// The per-lane state after positions: base index, fractions.
struct Lanes {
    idx: __m512i,
    /// Index into the row pairs (`x + nx·y + nx·(ny − 1)·z`; unused without them).
    pidx: __m512i,
    fx: __m512,
    fy: __m512,
    fz: __m512,
}

#[inline]
#[target_feature(enable = "avx512f,avx2,fma")]
fn positions<T: Voxel>(c: &Classifier<'_, T>, line: Line, k0: u32, j: usize) -> (Lanes, __m512i) {
    let s = &c.vol;
    const IOTA: [f32; W] = [
        0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0, 13.0, 14.0, 15.0,
    ];
    // SAFETY: 16 floats.
    let iota = unsafe { _mm512_loadu_ps(IOTA.as_ptr()) };
    let k = _mm512_add_ps(_mm512_set1_ps((k0 + j as u32) as f32), iota);
    let axis = |a: usize| {
        let p = _mm512_fmadd_ps(k, _mm512_set1_ps(line.b[a]), _mm512_set1_ps(line.a[a]));
        // max first: NaN → 0.
        let x = _mm512_min_ps(
            _mm512_max_ps(p, _mm512_setzero_ps()),
            _mm512_set1_ps(s.hi[a]),
        );
        let i = _mm512_min_epi32(
            _mm512_cvttps_epi32(x),
            _mm512_set1_epi32(s.base_max[a] as i32),
        );
        (i, _mm512_sub_ps(x, _mm512_cvtepi32_ps(i)))
    };
    let (ix, fx) = axis(0);
    let (iy, fy) = axis(1);
    let (iz, fz) = axis(2);
    let row_y = _mm512_add_epi32(ix, _mm512_mullo_epi32(iy, _mm512_set1_epi32(s.row as i32)));
    let idx = _mm512_add_epi32(
        row_y,
        _mm512_mullo_epi32(iz, _mm512_set1_epi32(s.plane as i32)),
    );
    let pidx = _mm512_add_epi32(
        row_y,
        _mm512_mullo_epi32(iz, _mm512_set1_epi32(s.pair_plane as i32)),
    );
    let brick = _mm512_add_epi32(
        _mm512_srli_epi32::<3>(ix),
        _mm512_add_epi32(
            _mm512_mullo_epi32(
                _mm512_srli_epi32::<3>(iy),
                _mm512_set1_epi32(s.brick_row as i32),
            ),
            _mm512_mullo_epi32(
                _mm512_srli_epi32::<3>(iz),
                _mm512_set1_epi32(s.brick_plane as i32),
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

/// The lanes whose brick may be visible.
#[inline]
#[target_feature(enable = "avx512f,avx2,fma")]
fn occupied<T: Voxel>(c: &Classifier<'_, T>, brick: __m512i) -> __mmask16 {
    let occ = c.vol.occupied_mask();
    // SAFETY: brick indices come from clamped voxels, so they index `occ` (module docs).
    let m = unsafe { _mm512_i32gather_epi32::<4>(brick, occ.as_ptr()) };
    _mm512_test_epi32_mask(m, m)
}

/// The two x-neighbours `(v(i), v(i + tap))` of 16 voxel indices, as f32.
#[inline]
#[target_feature(enable = "avx512f,avx2,fma")]
fn pair<T: Voxel>(c: &Classifier<'_, T>, idx: __m512i) -> (__m512, __m512) {
    let s = &c.vol;
    let two = s.tap[0] != 0;
    match T::KIND {
        VoxelKind::U8 => {
            // 4 bytes from each voxel index, the address held 4 bytes before the end and the
            // difference shifted out, so nothing past the volume is read.
            let last = _mm512_set1_epi32(s.data_len() as i32 - 4);
            let addr = _mm512_min_epi32(idx, last);
            let sh = _mm512_slli_epi32::<3>(_mm512_sub_epi32(idx, addr));
            // SAFETY: addr + 3 < len (`simd_ready` checks len ≥ 4).
            let g = unsafe { _mm512_i32gather_epi32::<1>(addr, s.data_ptr() as *const i32) };
            let g = _mm512_srlv_epi32(g, sh);
            let m = _mm512_set1_epi32(0xFF);
            let lo = _mm512_and_si512(g, m);
            let hi = if two {
                _mm512_and_si512(_mm512_srli_epi32::<8>(g), m)
            } else {
                lo
            };
            (_mm512_cvtepi32_ps(lo), _mm512_cvtepi32_ps(hi))
        }
        VoxelKind::U16 => {
            let last = _mm512_set1_epi32(s.data_len() as i32 - 2);
            let addr = _mm512_min_epi32(idx, last);
            let sh = _mm512_slli_epi32::<4>(_mm512_sub_epi32(idx, addr));
            // SAFETY: 2·addr + 3 < 2·len (`simd_ready` checks len ≥ 2).
            let g = unsafe { _mm512_i32gather_epi32::<2>(addr, s.data_ptr() as *const i32) };
            let g = _mm512_srlv_epi32(g, sh);
            let lo = _mm512_and_si512(g, _mm512_set1_epi32(0xFFFF));
            let hi = if two { _mm512_srli_epi32::<16>(g) } else { lo };
            (_mm512_cvtepi32_ps(lo), _mm512_cvtepi32_ps(hi))
        }
        VoxelKind::F32 => {
            let p = s.data_ptr() as *const f32;
            // SAFETY: `i` and `i + tap` are voxel indices.
            unsafe {
                let lo = _mm512_i32gather_ps::<4>(idx, p);
                let hi = if two {
                    _mm512_i32gather_ps::<4>(_mm512_add_epi32(idx, _mm512_set1_epi32(1)), p)
                } else {
                    lo
                };
                (lo, hi)
            }
        }
    }
}

#[inline]
#[target_feature(enable = "avx512f,avx2,fma")]
fn lerp(a: __m512, b: __m512, t: __m512) -> __m512 {
    _mm512_fmadd_ps(t, _mm512_sub_ps(b, a), a)
}

/// The trilinear scalar of the lanes (raw units).
#[inline]
#[target_feature(enable = "avx512f,avx2,fma")]
fn trilinear<T: Voxel>(c: &Classifier<'_, T>, l: &Lanes) -> __m512 {
    let s = &c.vol;
    if let Some(pairs) = s.pairs() {
        // The same operations in the same order as below, from 2 gathers instead of 4.
        let quad = |i: __m512i| {
            // SAFETY: a base index has x ≤ nx − 2 and y ≤ ny − 2 (and z ≤ nz − 2 where the z
            // tap is added), so its 4 bytes at 2·i lie in its row pair (`row_pairs`).
            let g = unsafe { _mm512_i32gather_epi32::<2>(i, pairs.as_ptr() as *const i32) };
            let m = _mm512_set1_epi32(0xFF);
            let b = |k: u32| {
                _mm512_cvtepi32_ps(_mm512_and_si512(
                    _mm512_srlv_epi32(g, _mm512_set1_epi32(8 * k as i32)),
                    m,
                ))
            };
            let c0 = lerp(b(0), b(2), l.fx);
            let c1 = lerp(b(1), b(3), l.fx);
            lerp(c0, c1, l.fy)
        };
        let up = _mm512_set1_epi32(if s.tap[2] != 0 {
            s.pair_plane as i32
        } else {
            0
        });
        return lerp(quad(l.pidx), quad(_mm512_add_epi32(l.pidx, up)), l.fz);
    }
    let ty = _mm512_set1_epi32(s.tap[1] as i32);
    let tz = _mm512_set1_epi32(s.tap[2] as i32);
    let i01 = _mm512_add_epi32(l.idx, ty);
    let i10 = _mm512_add_epi32(l.idx, tz);
    let i11 = _mm512_add_epi32(i01, tz);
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
#[target_feature(enable = "avx512f,avx2,fma")]
fn table_coord<T: Voxel>(c: &Classifier<'_, T>, v: __m512) -> (__m512i, __m512) {
    let x = _mm512_mul_ps(v, _mm512_set1_ps(c.to_table));
    let x = _mm512_max_ps(x, _mm512_setzero_ps());
    let i = _mm512_min_epi32(
        _mm512_cvttps_epi32(x),
        _mm512_set1_epi32((SEGMENT_TABLE_SIZE - 1) as i32),
    );
    (i, _mm512_sub_ps(x, _mm512_cvtepi32_ps(i)))
}

/// All four channels of a `[f32; 4]`-row segment table at the lanes' table coordinates, each
/// interpolated between rows `i` and `i + 1`: per lane the two rows in two 16-byte loads and
/// the four channels interpolated at once, four lanes to a register, then a 4 × 4 transpose
/// in each 128-bit lane (as the AVX2 kernels do, which measured faster than hardware gathers).
#[inline]
#[target_feature(enable = "avx512f,avx2,fma")]
fn rows4(tab: &[[f32; 4]], (i, f): (__m512i, __m512)) -> [__m512; 4] {
    debug_assert!(tab.len() > SEGMENT_TABLE_SIZE);
    let mut idx = [0i32; W];
    let mut fr = [0f32; W];
    // SAFETY: 16 lanes into 16-element arrays.
    unsafe {
        _mm512_storeu_si512(idx.as_mut_ptr() as *mut __m512i, i);
        _mm512_storeu_ps(fr.as_mut_ptr(), f);
    }
    let p = tab.as_ptr() as *const f32;
    let lane = |k: usize| {
        // SAFETY: `table_coord` clamps i to K − 1, so rows i and i + 1 ≤ K lie in the K + 1
        // rows of every segment table.
        let (lo, hi) = unsafe {
            let r = p.add(4 * idx[k] as usize);
            (_mm_loadu_ps(r), _mm_loadu_ps(r.add(4)))
        };
        _mm_fmadd_ps(_mm_set1_ps(fr[k]), _mm_sub_ps(hi, lo), lo)
    };
    // y_k = [lane k | k + 4 | k + 8 | k + 12], each [c0 c1 c2 c3]; then a 4 × 4 transpose
    // per 128-bit lane.
    let y: [__m512; 4] = std::array::from_fn(|k| {
        let z = _mm512_castps128_ps512(lane(k));
        let z = _mm512_insertf32x4::<1>(z, lane(k + 4));
        let z = _mm512_insertf32x4::<2>(z, lane(k + 8));
        _mm512_insertf32x4::<3>(z, lane(k + 12))
    });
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
fn entries2(tab: *const f32, (i, f): (__m512i, __m512)) -> (__m512, __m512, __m512) {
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
    const EVEN: [i32; W] = [0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30];
    const ODD: [i32; W] = [1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31];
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

/// [`crate::cpu::tables::exp_neg`] on 16 lanes, the same operations in the same order (with
/// fused multiply-adds in the polynomial).
#[inline]
#[target_feature(enable = "avx512f,avx2,fma")]
fn exp_neg(x: __m512) -> __m512 {
    let y = _mm512_max_ps(
        _mm512_mul_ps(x, _mm512_set1_ps(-std::f32::consts::LOG2_E)),
        _mm512_set1_ps(-126.0),
    );
    // Round towards −∞, exceptions suppressed: floor.
    let n = _mm512_roundscale_ps::<0x09>(_mm512_add_ps(y, _mm512_set1_ps(0.5)));
    let f = _mm512_sub_ps(y, n);
    let c = |v: f32| _mm512_set1_ps(v);
    let mut p = c(0.000_154_035_3);
    for k in [
        0.001_333_355,
        0.009_618_129,
        0.055_504_11,
        0.240_226_5,
        std::f32::consts::LN_2,
        1.0,
    ] {
        p = _mm512_fmadd_ps(p, f, c(k));
    }
    let e = _mm512_slli_epi32::<23>(_mm512_add_epi32(
        _mm512_cvtps_epi32(n),
        _mm512_set1_epi32(127),
    ));
    _mm512_mul_ps(_mm512_castsi512_ps(e), p)
}

/// Lanes `j..j + 16` valid below `n`.
#[inline]
fn valid(j: usize, n: usize) -> __mmask16 {
    let left = n - j;
    if left >= W {
        0xFFFF
    } else {
        ((1u32 << left) - 1) as __mmask16
    }
}

/// The lanes to classify: valid below `n` and, with `SKIP`, in a brick that may be visible;
/// and the valid lanes alone (the ones to store).
#[inline]
#[target_feature(enable = "avx512f,avx2,fma")]
fn lanes<T: Voxel, const SKIP: bool>(
    c: &Classifier<'_, T>,
    line: Line,
    k0: u32,
    j: usize,
    n: usize,
) -> (Lanes, __mmask16, __mmask16) {
    let v = valid(j, n);
    if SKIP {
        let (l, brick) = positions(c, line, k0, j);
        (l, v & occupied(c, brick), v)
    } else {
        // The brick index is dead here and compiled out.
        (positions(c, line, k0, j).0, v, v)
    }
}

/// The lanes `0..n` of `line` from `k0`, 16 at a time: `class` turns a chunk's trilinear value
/// and mask into its result (`empty` where, with `SKIP`, no lane's brick may be visible) and
/// `store(j, r, valid)` keeps the result of the valid lanes of `j..j + 16`. Every `j` passed to
/// `store` is below `n`.
#[inline]
#[target_feature(enable = "avx512f,avx2,fma")]
fn chunks<T: Voxel, const SKIP: bool, R: Copy>(
    c: &Classifier<'_, T>,
    line: Line,
    k0: u32,
    n: usize,
    empty: R,
    class: impl Fn(__m512, __mmask16) -> R,
    mut store: impl FnMut(usize, R, __mmask16),
) {
    let mut j = 0;
    while j < n {
        let (l, m, v) = lanes::<T, SKIP>(c, line, k0, j, n);
        let r = if SKIP && m == 0 {
            empty
        } else {
            class(trilinear(c, &l), m)
        };
        store(j, r, v);
        j += W;
    }
}

#[target_feature(enable = "avx512f,avx2,fma")]
pub(super) fn eye<T: Voxel, const SKIP: bool>(
    c: &Classifier<'_, T>,
    line: Line,
    k0: u32,
    n: usize,
    off: usize,
    out: &mut EyeChunk,
) {
    let zero = [_mm512_setzero_ps(); 4];
    let rgba = |v: __m512, m: __mmask16| {
        let [cr, cg, cb, od] = rows4(c.tables.eye_table(), table_coord(c, v));
        let alpha = _mm512_maskz_mov_ps(m, _mm512_sub_ps(_mm512_set1_ps(1.0), exp_neg(od)));
        [
            _mm512_mul_ps(cr, alpha),
            _mm512_mul_ps(cg, alpha),
            _mm512_mul_ps(cb, alpha),
            alpha,
        ]
    };
    chunks::<T, SKIP, _>(c, line, k0, n, zero, rgba, |j, e, v| {
        // SAFETY: the valid lanes are below off + n ≤ CHUNK (the caller's assertion), and a
        // masked store touches no other lane.
        unsafe {
            _mm512_mask_storeu_ps(out.c[0].as_mut_ptr().add(off + j), v, e[0]);
            _mm512_mask_storeu_ps(out.c[1].as_mut_ptr().add(off + j), v, e[1]);
            _mm512_mask_storeu_ps(out.c[2].as_mut_ptr().add(off + j), v, e[2]);
            _mm512_mask_storeu_ps(out.a.as_mut_ptr().add(off + j), v, e[3]);
        }
    });
}

#[target_feature(enable = "avx512f,avx2,fma")]
pub(super) fn light<T: Voxel, const SKIP: bool>(
    c: &Classifier<'_, T>,
    table: &[f32],
    line: Line,
    k0: u32,
    n: usize,
    out: &mut [f32; super::CHUNK_LEN],
) {
    let tab = table.as_ptr();
    let one = _mm512_set1_ps(1.0);
    let transmittance = |v: __m512, m: __mmask16| {
        let (lo, hi, f) = entries2(tab, table_coord(c, v));
        _mm512_mask_blend_ps(m, one, exp_neg(lerp(lo, hi, f)))
    };
    chunks::<T, SKIP, _>(c, line, k0, n, one, transmittance, |j, t, v| {
        // SAFETY: the valid lanes are below n ≤ CHUNK.
        unsafe { _mm512_mask_storeu_ps(out.as_mut_ptr().add(j), v, t) }
    });
}

#[target_feature(enable = "avx512f,avx2,fma")]
pub(super) fn light_rgb<T: Voxel, const SKIP: bool>(
    c: &Classifier<'_, T>,
    table: &[[f32; 4]],
    line: Line,
    k0: u32,
    n: usize,
    out: &mut [[f32; super::CHUNK_LEN]; 3],
) {
    let one = _mm512_set1_ps(1.0);
    let transmittance = |v: __m512, m: __mmask16| {
        let [r, g, b, _] = rows4(table, table_coord(c, v));
        [r, g, b].map(|od| _mm512_mask_blend_ps(m, one, exp_neg(od)))
    };
    chunks::<T, SKIP, _>(c, line, k0, n, [one; 3], transmittance, |j, t, v| {
        for (o, tc) in out.iter_mut().zip(t) {
            // SAFETY: the valid lanes are below n ≤ CHUNK.
            unsafe { _mm512_mask_storeu_ps(o.as_mut_ptr().add(j), v, tc) };
        }
    });
}

/// Raw values; with `SKIP`, NaN in the bricks the sampler's mask marks.
#[target_feature(enable = "avx512f,avx2,fma")]
pub(super) fn values<T: Voxel, const SKIP: bool>(
    c: &Classifier<'_, T>,
    line: Line,
    k0: u32,
    n: usize,
    off: usize,
    out: &mut [f32; super::CHUNK_LEN],
) {
    let nan = _mm512_set1_ps(f32::NAN);
    let raw = |v: __m512, m: __mmask16| {
        if SKIP {
            _mm512_mask_blend_ps(m, nan, v)
        } else {
            v
        }
    };
    chunks::<T, SKIP, _>(c, line, k0, n, nan, raw, |j, v, valid| {
        // SAFETY: the valid lanes are below off + n ≤ CHUNK.
        unsafe { _mm512_mask_storeu_ps(out.as_mut_ptr().add(off + j), valid, v) }
    });
}
