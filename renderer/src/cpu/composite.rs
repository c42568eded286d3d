//! Shading and compositing a chunk of classified eye samples into a pixel row, branch-free and
//! across pixels, so that the compiler vectorises it (8 lanes in the AVX2 clone chosen at run
//! time, 4 with SSE2). Used for
//! the common case — orthographic, no pre-integration, every shading but paper SCS's lerp — the
//! general per-pixel loop in `eye.rs` takes the rest.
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
    macro_rules! go {
        ($ftb:literal, $sh:literal) => {
            kernel::<$ftb, $sh>(n, chunks, lk, light, acc)
        };
    }
    match (ftb, shade) {
        (true, Shade::Ambient) => go!(true, 0),
        (true, Shade::Local) => go!(true, 1),
        (true, _) => go!(true, 2),
        (false, Shade::Ambient) => go!(false, 0),
        (false, Shade::Local) => go!(false, 1),
        (false, _) => go!(false, 2),
    }
}

/// `SHADE`: 0 ambient, 1 local (`L_q·Π(1 − α_j)·(1 − α_i/2)`), 2 front (`L_q`).
#[multiversion(targets("x86_64+avx2+fma"))]
fn kernel<const FTB: bool, const SHADE: u8>(
    n: usize,
    chunks: &[EyeChunk],
    lk: &[f32; CHUNK],
    light: Lighting,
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
    let lk = &lk[..len];
    let Lighting { ka, kd, rad, eps } = light;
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
            let (s_r, s_g, s_b) = match SHADE {
                0 => (ka, ka, ka),
                _ => {
                    let lseg = if SHADE == 1 {
                        lk[j] * tl[j] * (1.0 - 0.5 * a)
                    } else {
                        lk[j]
                    };
                    (
                        ka + kd * lseg * rad[0],
                        ka + kd * lseg * rad[1],
                        ka + kd * lseg * rad[2],
                    )
                }
            };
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
    match (ftb, shade == Shade::Local) {
        (true, true) => kernel_lights::<true, true>(n, chunks, e, light, acc),
        (true, false) => kernel_lights::<true, false>(n, chunks, e, light, acc),
        (false, true) => kernel_lights::<false, true>(n, chunks, e, light, acc),
        (false, false) => kernel_lights::<false, false>(n, chunks, e, light, acc),
    }
}

/// `LOCAL`: `L_seg = L_q·Π(1 − α_j)·(1 − α_i/2)`, else `L_q`.
#[multiversion(targets("x86_64+avx2+fma"))]
fn kernel_lights<const FTB: bool, const LOCAL: bool>(
    n: usize,
    chunks: &[EyeChunk],
    e: &[[f32; CHUNK]; 3],
    light: Lighting,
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
    let (er, eg, eb) = (&e[0][..len], &e[1][..len], &e[2][..len]);
    let Lighting { ka, kd, eps, .. } = light;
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
            let f = if LOCAL {
                kd * tl[j] * (1.0 - 0.5 * a)
            } else {
                kd
            };
            let (s_r, s_g, s_b) = (ka + f * er[j], ka + f * eg[j], ka + f * eb[j]);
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
