//! Reading the volume from its own storage: a trilinear sample without per-tap clamps, and the
//! exact span of a row of samples that lies inside the cropped box.

use crate::plan::{BRICK, Occupancy};
use glam::DVec3;

/// The occupancy as the mask [`Sampler`] reads (−1 visible, 0 transparent), into `out`.
pub fn occupancy_mask(occ: &Occupancy, out: &mut Vec<i32>) {
    out.clear();
    out.extend(occ.occupied.iter().map(|&o| if o { -1 } else { 0 }));
}

/// The segment-free bricks ([`Occupancy::segment_free`]) as a mask of the same kind (0 where
/// a pre-integrated segment end need not be sampled, −1 elsewhere), into `out`.
pub fn segment_mask(occ: &Occupancy, out: &mut Vec<i32>) {
    out.clear();
    out.extend(occ.segment_free.iter().map(|&f| if f { 0 } else { -1 }));
}

/// The storage types the SIMD kernels gather from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VoxelKind {
    U8,
    U16,
    F32,
}

/// A voxel type the CPU path samples directly (no per-frame conversion for u8 and u16).
pub trait Voxel: Copy + Send + Sync + 'static {
    const KIND: VoxelKind;
    fn value(self) -> f32;
}

impl Voxel for u8 {
    const KIND: VoxelKind = VoxelKind::U8;
    #[inline(always)]
    fn value(self) -> f32 {
        f32::from(self)
    }
}

impl Voxel for u16 {
    const KIND: VoxelKind = VoxelKind::U16;
    #[inline(always)]
    fn value(self) -> f32 {
        f32::from(self)
    }
}

impl Voxel for f32 {
    const KIND: VoxelKind = VoxelKind::F32;
    #[inline(always)]
    fn value(self) -> f32 {
        self
    }
}

/// Cell-centred trilinear sampling in raw voxel units, skipping samples that the occupancy
/// proves transparent.
#[derive(Debug, Clone, Copy)]
pub struct Sampler<'a, T> {
    data: &'a [T],
    /// Per brick ([`crate::plan::Occupancy`], x fastest): −1 where samples may be visible, 0
    /// where the brick is transparent (a mask the SIMD kernels gather).
    occupied: &'a [i32],
    pub(super) brick_row: usize,
    pub(super) brick_plane: usize,
    /// `n − 1` per axis: positions are clamped to `[0, n − 1]`.
    pub(super) hi: [f32; 3],
    /// `max(n − 2, 0)`: the largest base index, so `base + 1` is always a voxel.
    pub(super) base_max: [u32; 3],
    /// Offset of the upper tap per axis (0 on an axis of one voxel).
    pub(super) tap: [usize; 3],
    pub(super) row: usize,
    pub(super) plane: usize,
    /// u8 volumes: the row pairs ([`row_pairs`]), so that one 4-byte read holds the 2 × 2
    /// taps of a plane (the SIMD kernels make 2 gathers per sample instead of 4).
    pairs: Option<&'a [u8]>,
    /// Values per z-plane of `pairs`' indices: `nx · (ny − 1)`.
    pub(super) pair_plane: usize,
}

/// `dst[2x] = a[x]`, `dst[2x + 1] = b[x]`.
#[multiversion::multiversion(targets("x86_64+avx2"))]
fn interleave(dst: &mut [u8], a: &[u8], b: &[u8]) {
    for ((d, &p), &q) in dst.chunks_exact_mut(2).zip(a).zip(b) {
        d[0] = p;
        d[1] = q;
    }
}

/// Whether a volume of `dims` gets [`row_pairs`]: at least two voxels along x and y.
pub fn has_row_pairs(dims: [u32; 3]) -> bool {
    dims[0] > 1 && dims[1] > 1
}

/// The rows of a u8 volume interleaved in pairs into `out`: for each z and each y < ny − 1,
/// `out[2·(x + nx·y + nx·(ny − 1)·z) + {0, 1}] = v(x, y, z), v(x, y + 1, z)`. The 4 bytes from
/// there are `v(x, y), v(x, y + 1), v(x + 1, y), v(x + 1, y + 1)` of plane z. Twice the volume's
/// bytes; made once per frame, on the rayon pool.
pub fn row_pairs(dims: [u32; 3], data: &[u8], out: &mut Vec<u8>) {
    use rayon::prelude::*;
    let (nx, ny) = (dims[0] as usize, dims[1] as usize);
    if !has_row_pairs(dims) {
        out.clear();
        return;
    }
    let plane_in = nx * ny;
    let plane_out = 2 * nx * (ny - 1);
    // Every byte is written below: a buffer of the right size is reused as it is.
    out.resize(plane_out * dims[2] as usize, 0);
    out.par_chunks_exact_mut(plane_out)
        .zip(data.par_chunks_exact(plane_in))
        .for_each(|(o, v)| {
            for (y, dst) in o.chunks_exact_mut(2 * nx).enumerate() {
                let (a, b) = (&v[y * nx..(y + 1) * nx], &v[(y + 1) * nx..(y + 2) * nx]);
                interleave(dst, a, b);
            }
        });
}

impl<'a, T: Voxel> Sampler<'a, T> {
    /// `data.len()` must be `dims[0]·dims[1]·dims[2]` (the volume was validated);
    /// `occupied` is [`occupancy_mask`] of the frame's occupancy.
    pub fn new(
        dims: [u32; 3],
        data: &'a [T],
        bricks: [u32; 3],
        occupied: &'a [i32],
    ) -> Sampler<'a, T> {
        let row = dims[0] as usize;
        let plane = row * dims[1] as usize;
        let stride = [1, row, plane];
        let nb = bricks.map(|b| b as usize);
        Sampler {
            data,
            occupied,
            brick_row: nb[0],
            brick_plane: nb[0] * nb[1],
            hi: dims.map(|n| n.saturating_sub(1) as f32),
            base_max: dims.map(|n| n.saturating_sub(2)),
            tap: std::array::from_fn(|a| if dims[a] > 1 { stride[a] } else { 0 }),
            row,
            plane,
            pairs: None,
            pair_plane: row * dims[1].saturating_sub(1) as usize,
        }
    }

    /// The same sampler with the volume's [`row_pairs`] (ignored unless they fit the volume).
    pub fn with_row_pairs(self, pairs: &'a [u8]) -> Sampler<'a, T> {
        let fits = T::KIND == VoxelKind::U8
            && self.tap[0] == 1
            && self.tap[1] == self.row
            && pairs.len() == 2 * self.pair_plane * (self.data.len() / self.plane.max(1));
        Sampler {
            pairs: fits.then_some(pairs),
            ..self
        }
    }

    /// The row pairs, where the kernels may read them (`simd_ready` also holds for them). None
    /// for other voxel types at compile time, so their kernels compute no pair index.
    pub(super) fn pairs(&self) -> Option<&'a [u8]> {
        if T::KIND != VoxelKind::U8 {
            return None;
        }
        self.pairs
            .filter(|p| p.len() >= 4 && p.len() < i32::MAX as usize)
    }

    /// The same sampler reading brick mask `occupied` (of the same bricks).
    pub fn with_mask(self, occupied: &'a [i32]) -> Sampler<'a, T> {
        Sampler { occupied, ..self }
    }

    /// The sample at index-space `p`, as a texture with clamp-to-edge gives it. Clamping the
    /// position once to `[0, n − 1]` gives the same value as clamping each of the 8 taps (below
    /// 0 and above `n − 1` every tap is the edge voxel), so the taps need no checks of their own.
    #[inline(always)]
    pub fn trilinear(&self, p: [f32; 3]) -> f32 {
        let (base, f) = self.base(p);
        self.interpolate(base, f)
    }

    /// [`Sampler::trilinear`], or `None` where the sample lies in a brick the occupancy proves
    /// transparent under the TF (its τ is 0, so it neither emits nor absorbs).
    #[inline(always)]
    pub fn sample(&self, p: [f32; 3]) -> Option<f32> {
        let (base, f) = self.base(p);
        let b = (base[0] / BRICK) as usize
            + (base[1] / BRICK) as usize * self.brick_row
            + (base[2] / BRICK) as usize * self.brick_plane;
        if self.occupied.get(b).copied().unwrap_or(-1) == 0 {
            return None;
        }
        Some(self.interpolate(base, f))
    }

    /// Whether the SIMD kernels may gather from this volume: its indices fit in i32 and it is
    /// at least one 4-byte read long.
    pub(super) fn simd_ready(&self) -> bool {
        let bytes = std::mem::size_of_val(self.data);
        bytes >= 4 && self.data.len() < i32::MAX as usize / 4
    }

    pub(super) fn data_ptr(&self) -> *const T {
        self.data.as_ptr()
    }

    pub(super) fn data_len(&self) -> usize {
        self.data.len()
    }

    pub(super) fn occupied_mask(&self) -> &[i32] {
        self.occupied
    }

    /// Base voxel and fractions of the sample at `p`.
    #[inline(always)]
    fn base(&self, p: [f32; 3]) -> ([u32; 3], [f32; 3]) {
        // `max` first: a NaN position becomes 0, never an out-of-range index.
        let x = p[0].max(0.0).min(self.hi[0]);
        let y = p[1].max(0.0).min(self.hi[1]);
        let z = p[2].max(0.0).min(self.hi[2]);
        // Non-negative and below 2^31: the conversion truncates, which is the floor.
        let ix = (x as i32 as u32).min(self.base_max[0]);
        let iy = (y as i32 as u32).min(self.base_max[1]);
        let iz = (z as i32 as u32).min(self.base_max[2]);
        ([ix, iy, iz], [x - ix as f32, y - iy as f32, z - iz as f32])
    }

    #[inline(always)]
    fn interpolate(&self, [ix, iy, iz]: [u32; 3], [fx, fy, fz]: [f32; 3]) -> f32 {
        let i = ix as usize + iy as usize * self.row + iz as usize * self.plane;
        let [tx, ty, tz] = self.tap;
        let w = &self.data[i..=i + tx + ty + tz];
        let v = |k: usize| w[k].value();
        let c00 = lerp(v(0), v(tx), fx);
        let c10 = lerp(v(ty), v(tx + ty), fx);
        let c01 = lerp(v(tz), v(tx + tz), fx);
        let c11 = lerp(v(ty + tz), v(tx + ty + tz), fx);
        lerp(lerp(c00, c10, fy), lerp(c01, c11, fy), fz)
    }
}

#[inline(always)]
pub fn lerp(a: f32, b: f32, t: f32) -> f32 {
    a + t * (b - a)
}

/// The half-open range of `k ∈ [0, n)` for which `a + k·b` lies inside `[lo, hi]` on every axis.
///
/// The range is solved in f64. Where a sample lies so close to a face that rounding could
/// decide it, the ends are settled with `inside(k)`, the caller's own per-sample test (the one
/// the reference evaluates), so that sample is in or out exactly as it is there. The box is
/// convex and the positions affine in `k`, so the samples inside form one run.
pub fn span(
    a: DVec3,
    b: DVec3,
    lo: DVec3,
    hi: DVec3,
    n: u32,
    inside: impl Fn(u32) -> bool,
) -> (u32, u32) {
    if n == 0 {
        return (0, 0);
    }
    // Solve per axis; remember the slope of the axis that binds each end.
    let (mut k0, mut k1) = (f64::NEG_INFINITY, f64::INFINITY);
    let (mut b0, mut b1) = (f64::INFINITY, f64::INFINITY);
    let mut sure = true;
    for ax in 0..3 {
        if b[ax] == 0.0 {
            let margin = (a[ax] - lo[ax]).min(hi[ax] - a[ax]);
            if margin < -SPAN_MARGIN {
                return (0, 0);
            }
            sure &= margin > SPAN_MARGIN;
            continue;
        }
        let t0 = (lo[ax] - a[ax]) / b[ax];
        let t1 = (hi[ax] - a[ax]) / b[ax];
        let (t0, t1) = if b[ax] > 0.0 { (t0, t1) } else { (t1, t0) };
        if t0 > k0 {
            (k0, b0) = (t0, b[ax].abs());
        }
        if t1 < k1 {
            (k1, b1) = (t1, b[ax].abs());
        }
    }
    if k0.is_nan() || k1.is_nan() || k0 - 2.0 > k1 {
        return (0, 0);
    }
    let last = n - 1;
    let mut s = k0.ceil().clamp(0.0, f64::from(last)) as u32;
    let mut e = (k1.floor().clamp(-1.0, f64::from(last)) + 1.0) as u32;
    // Each end is settled by the solution alone when the samples either side of it are further
    // from the face than any rounding of the position arithmetic (index units).
    let clear = |k: f64, t: f64, slope: f64| ((k - t) * slope).abs() > SPAN_MARGIN;
    if sure {
        let start_ok = k0 == f64::NEG_INFINITY
            || (clear(f64::from(s), k0, b0) && (s == 0 || clear(f64::from(s - 1), k0, b0)));
        let end_ok = k1 == f64::INFINITY
            || (clear(f64::from(e) - 1.0, k1, b1) && (e == n || clear(f64::from(e), k1, b1)));
        if start_ok && end_ok {
            return if s < e { (s, e) } else { (0, 0) };
        }
    }
    if s >= e {
        // Empty or one sample on a face: look at the neighbours of the solved bound.
        match [s, s.saturating_sub(1), (s + 1).min(last)]
            .into_iter()
            .find(|&k| inside(k))
        {
            Some(k) => (s, e) = (k, k + 1),
            None => return (0, 0),
        }
    }
    while s < e && !inside(s) {
        s += 1;
    }
    while e > s && !inside(e - 1) {
        e -= 1;
    }
    if s == e {
        return (0, 0);
    }
    while s > 0 && inside(s - 1) {
        s -= 1;
    }
    while e < n && inside(e) {
        e += 1;
    }
    (s, e)
}

/// Distance (index units) from a box face beyond which the rounding of any path's position
/// arithmetic cannot move a sample across it (f64 positions of magnitude ≤ 10⁵ err by 1e-11).
const SPAN_MARGIN: f64 = 1e-9;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn row_pairs_hold_each_row_beside_the_next() {
        let dims = [5u32, 4, 3];
        let data: Vec<u8> = (0..60).map(|i| (i * 37 % 256) as u8).collect();
        let mut out = vec![9; 3];
        row_pairs(dims, &data, &mut out);
        assert_eq!(out.len(), 2 * 5 * 3 * 3);
        let v = |x: usize, y: usize, z: usize| data[x + 5 * y + 20 * z];
        for z in 0..3 {
            for y in 0..3 {
                for x in 0..5 {
                    let i = 2 * (x + 5 * y + 15 * z);
                    assert_eq!([out[i], out[i + 1]], [v(x, y, z), v(x, y + 1, z)]);
                }
            }
        }
        // Reused at the same size, rewritten whole.
        let other: Vec<u8> = data.iter().map(|&b| b ^ 0xFF).collect();
        row_pairs(dims, &other, &mut out);
        assert_eq!(out[2 * (4 + 5 * 2 + 15 * 2) + 1], other[4 + 5 * 3 + 20 * 2]);
        // A volume one voxel high or wide has none; a sampler refuses pairs of another volume.
        row_pairs([5, 1, 3], &data[..15], &mut out);
        assert!(out.is_empty());
        let occ = [-1];
        let pairs = vec![0u8; 2 * 5 * 3 * 3];
        let s = Sampler::new(dims, &data, [1, 1, 1], &occ);
        assert!(s.with_row_pairs(&pairs).pairs().is_some());
        assert!(
            s.with_row_pairs(&pairs[..pairs.len() - 2])
                .pairs()
                .is_none()
        );
        let wide = Sampler::new([5, 12, 1], &data, [1, 2, 1], &occ);
        assert!(wide.with_row_pairs(&pairs).pairs().is_none());
    }

    fn reference_trilinear(dims: [u32; 3], data: &[f32], p: [f64; 3]) -> f64 {
        let d = dims.map(i64::from);
        let at = |x: i64, y: i64, z: i64| {
            let (x, y, z) = (
                x.clamp(0, d[0] - 1),
                y.clamp(0, d[1] - 1),
                z.clamp(0, d[2] - 1),
            );
            f64::from(data[(x + d[0] * (y + d[1] * z)) as usize])
        };
        let f0 = p.map(f64::floor);
        let (x, y, z) = (f0[0] as i64, f0[1] as i64, f0[2] as i64);
        let (fx, fy, fz) = (p[0] - f0[0], p[1] - f0[1], p[2] - f0[2]);
        let l = |a: f64, b: f64, t: f64| a + t * (b - a);
        let c00 = l(at(x, y, z), at(x + 1, y, z), fx);
        let c10 = l(at(x, y + 1, z), at(x + 1, y + 1, z), fx);
        let c01 = l(at(x, y, z + 1), at(x + 1, y, z + 1), fx);
        let c11 = l(at(x, y + 1, z + 1), at(x + 1, y + 1, z + 1), fx);
        l(l(c00, c10, fy), l(c01, c11, fy), fz)
    }

    #[test]
    fn clamped_position_equals_clamped_taps() {
        for dims in [[1u32, 1, 1], [2, 3, 1], [5, 4, 3], [1, 6, 2]] {
            let n = (dims[0] * dims[1] * dims[2]) as usize;
            let data: Vec<f32> = (0..n).map(|i| ((i * 37) % 11) as f32).collect();
            let bricks = dims.map(|d| d.div_ceil(BRICK));
            let occ = vec![-1; bricks.iter().map(|&b| b as usize).product()];
            let s = Sampler::new(dims, &data, bricks, &occ);
            for k in 0..2000 {
                let t = k as f64 * 0.618_034;
                let p: [f64; 3] = std::array::from_fn(|a| {
                    (t * (a as f64 + 1.3)).sin() * f64::from(dims[a]) * 0.8
                        + f64::from(dims[a]) * 0.5
                        - 0.5
                });
                let want = reference_trilinear(dims, &data, p);
                let got = s.trilinear(p.map(|v| v as f32));
                assert!(
                    (f64::from(got) - want).abs() < 1e-4,
                    "{dims:?} {p:?}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn span_matches_the_per_sample_test() {
        let lo = DVec3::splat(-0.5);
        let hi = DVec3::new(31.5, 15.5, 63.5);
        for case in 0..500u32 {
            let t = f64::from(case);
            let a = DVec3::new(
                (t * 0.37).sin() * 50.0,
                (t * 0.71).cos() * 30.0,
                20.0 + t.sin() * 40.0,
            );
            let b = DVec3::new(
                (t * 0.13).cos() * 0.7,
                (t * 0.29).sin() * 0.3,
                if case % 7 == 0 { 0.0 } else { 0.2 },
            );
            let inside = |k: u32| {
                let k = f64::from(k);
                (0..3).all(|ax| {
                    let p = a[ax] + k * b[ax];
                    p >= lo[ax] && p <= hi[ax]
                })
            };
            let n = 200;
            let (s, e) = span(a, b, lo, hi, n, inside);
            for k in 0..n {
                assert_eq!(
                    inside(k),
                    k >= s && k < e,
                    "case {case} k {k}: span {s}..{e}"
                );
            }
        }
    }
}
