//! Shading and compositing a chunk of classified eye samples into a pixel row, branch-free and
//! across pixels, so that the compiler vectorises it (8 lanes in the AVX2 clone chosen at run
//! time, 4 with SSE2). Used for orthographic slabs without pre-integration, every shading but
//! paper SCS's lerp, where the SIMD kernels do not classify and composite in one pass
//! (`Classifier::eye_composite`, held bit for bit to this module): with the scalar kernels, or
//! a volume the SIMD kernels do not suit. The general per-pixel loop in `eye.rs` takes the
//! rest.
//!
//! Exact against the per-pixel loop (and so the reference): a pixel that terminated before the
//! slab, or a sample with α = 0, takes the sample with α = 0 and c·α = 0, which leaves `C`, `T`
//! and the in-slab transmittance unchanged bit for bit, as skipping it does.

use super::Shade;
use super::classify::{CHUNK, EyeChunk};
use multiversion::multiversion;

/// One pixel row's accumulator over a chunk (`len ≤ CHUNK` pixels).
pub(super) struct RowAcc<'a> {
    pub c: [&'a mut [f32]; 3],
    pub t: &'a mut [f32],
}

/// What shading needs that is constant over the row.
#[derive(Debug, Clone, Copy)]
pub(super) struct Lighting {
    /// The pass's ambient term (`k_a`, or 0 in a second pass).
    pub ka: f32,
    /// `1 − k_a`.
    pub kd: f32,
    pub rad: [f32; 3],
    pub eps: f32,
}

/// Composites samples `0..=n` of `chunks` (in slab order) into `acc`; `lk` is the light `L_q`
/// at each pixel (ignored for [`Shade::Ambient`]). `shade` must not be [`Shade::Lerp`].
pub(super) fn composite(
    ftb: bool,
    shade: Shade,
    n: usize,
    chunks: &[EyeChunk],
    lk: &[f32; CHUNK],
    light: Lighting,
    acc: RowAcc<'_>,
) {
    let (ka, kd, rad) = (light.ka, light.kd, light.rad);
    macro_rules! go {
        ($ftb:literal, $s:expr) => {
            kernel::<$ftb, _>(n, chunks, $s, light.eps, acc)
        };
    }
    match (ftb, shade) {
        (true, Shade::Ambient) => go!(true, Ambient(ka)),
        (true, Shade::Local) => go!(true, OneLight::<true> { ka, kd, rad, lk }),
        (true, _) => go!(true, OneLight::<false> { ka, kd, rad, lk }),
        (false, Shade::Ambient) => go!(false, Ambient(ka)),
        (false, Shade::Local) => go!(false, OneLight::<true> { ka, kd, rad, lk }),
        (false, _) => go!(false, OneLight::<false> { ka, kd, rad, lk }),
    }
}

/// [`composite`] with several lights or an RGB light buffer: `e[c][j]` is the lights' summed
/// radiance `Σ_l I_l,c · L_l,c` at pixel `j` (`light.rad` is unused), shaded
/// `S_c = k_a + (1 − k_a)·f·e_c` with `f = Π(1 − α_j)·(1 − α_i/2)` ([`Shade::Local`]) or 1
/// ([`Shade::Front`]). `shade` must be one of those two.
pub(super) fn composite_lights(
    ftb: bool,
    shade: Shade,
    n: usize,
    chunks: &[EyeChunk],
    e: &[[f32; CHUNK]; 3],
    light: Lighting,
    acc: RowAcc<'_>,
) {
    let (ka, kd, eps) = (light.ka, light.kd, light.eps);
    match (ftb, shade == Shade::Local) {
        (true, true) => kernel::<true, _>(n, chunks, Lights::<true> { ka, kd, e }, eps, acc),
        (true, false) => kernel::<true, _>(n, chunks, Lights::<false> { ka, kd, e }, eps, acc),
        (false, true) => kernel::<false, _>(n, chunks, Lights::<true> { ka, kd, e }, eps, acc),
        (false, false) => kernel::<false, _>(n, chunks, Lights::<false> { ka, kd, e }, eps, acc),
    }
}

/// The shading factor `S` of pixel `j`'s sample of opacity `a`, lit through the in-slab
/// transmittance `tl` in front of it. Each implementation keeps the order of its operations,
/// so that the kernel stays exact against the per-pixel loop.
trait Shading: Copy {
    fn s(&self, j: usize, tl: f32, a: f32) -> [f32; 3];
}

/// Ambient only: `S = k_a`.
#[derive(Clone, Copy)]
struct Ambient(f32);

impl Shading for Ambient {
    #[inline(always)]
    fn s(&self, _: usize, _: f32, _: f32) -> [f32; 3] {
        [self.0; 3]
    }
}

/// One scalar light `lk` of radiance `rad`: `L_seg = L_q·Π(1 − α_j)·(1 − α_i/2)` with `LOCAL`,
/// else `L_q`.
#[derive(Clone, Copy)]
struct OneLight<'a, const LOCAL: bool> {
    ka: f32,
    kd: f32,
    rad: [f32; 3],
    lk: &'a [f32; CHUNK],
}

impl<const LOCAL: bool> Shading for OneLight<'_, LOCAL> {
    #[inline(always)]
    fn s(&self, j: usize, tl: f32, a: f32) -> [f32; 3] {
        let lseg = if LOCAL {
            self.lk[j] * tl * (1.0 - 0.5 * a)
        } else {
            self.lk[j]
        };
        self.rad.map(|r| self.ka + self.kd * lseg * r)
    }
}

/// The lights' summed radiance `e`: `S_c = k_a + f·e_c`, `f = (1 − k_a)·Π(1 − α_j)·(1 − α_i/2)`
/// with `LOCAL`, else `1 − k_a`.
#[derive(Clone, Copy)]
struct Lights<'a, const LOCAL: bool> {
    ka: f32,
    kd: f32,
    e: &'a [[f32; CHUNK]; 3],
}

impl<const LOCAL: bool> Shading for Lights<'_, LOCAL> {
    #[inline(always)]
    fn s(&self, j: usize, tl: f32, a: f32) -> [f32; 3] {
        let f = if LOCAL {
            self.kd * tl * (1.0 - 0.5 * a)
        } else {
            self.kd
        };
        [
            self.ka + f * self.e[0][j],
            self.ka + f * self.e[1][j],
            self.ka + f * self.e[2][j],
        ]
    }
}

/// The compositing loop, shaded by `shading`; `eps` is the termination threshold (front to
/// back only).
#[multiversion(targets("x86_64+avx2+fma"))]
fn kernel<const FTB: bool, S: Shading>(
    n: usize,
    chunks: &[EyeChunk],
    shading: S,
    eps: f32,
    acc: RowAcc<'_>,
) {
    let RowAcc { c: [cr, cg, cb], t } = acc;
    let len = t.len().min(CHUNK);
    let (cr, cg, cb, t) = (
        &mut cr[..len],
        &mut cg[..len],
        &mut cb[..len],
        &mut t[..len],
    );
    // Terminated before the slab: no sample (front to back only).
    let mut live = [1.0f32; CHUNK];
    if FTB {
        for (l, &tr) in live[..len].iter_mut().zip(t.iter()) {
            *l = if tr >= eps { 1.0 } else { 0.0 };
        }
    }
    let mut tl = [1.0f32; CHUNK];
    for ch in &chunks[..=n] {
        let (sr, sg, sb, sa) = (
            &ch.c[0][..len],
            &ch.c[1][..len],
            &ch.c[2][..len],
            &ch.a[..len],
        );
        for j in 0..len {
            let m = live[j];
            let a = sa[j] * m;
            let [s_r, s_g, s_b] = shading.s(j, tl[j], a);
            let (pr, pg, pb) = (sr[j] * m, sg[j] * m, sb[j] * m);
            if FTB {
                let tr = t[j];
                cr[j] += tr * pr * s_r;
                cg[j] += tr * pg * s_g;
                cb[j] += tr * pb * s_b;
            } else {
                cr[j] = pr * s_r + (1.0 - a) * cr[j];
                cg[j] = pg * s_g + (1.0 - a) * cg[j];
                cb[j] = pb * s_b + (1.0 - a) * cb[j];
            }
            t[j] *= 1.0 - a;
            tl[j] *= 1.0 - a;
        }
    }
}
