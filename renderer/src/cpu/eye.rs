//! `eye_composite`: shading and compositing the eye samples of one slab into `[C, T]`, one pixel
//! row at a time (ILLUMINATION.md, "Compositing" and "Shading"; `shaders/eye_composite.wgsl`).

use super::classify::{CHUNK, Line};
use super::composite::{Lighting, RowAcc, composite};
use super::sampler::{Voxel, span};
use super::tables::{exp_neg, preintegrated};
use super::{Acc, Ctx, MAX_LATTICE, RowBuf, Scratch, Shade, Slab};

/// The light rows (inclusive, with a row of margin) that the bilinear light reads of pixel rows
/// `[p0, p1)` touch on slab `sl` when the buffer's fractional shear is `frac_y`.
pub(super) fn eye_rows<T>(
    ctx: &Ctx<'_, T>,
    sl: &Slab,
    frac_y: f64,
    p0: u32,
    p1: u32,
) -> (i32, i32) {
    let plan = ctx.plan;
    let hh = f64::from(plan.height) * 0.5;
    let y0 = f64::from(plan.grid.y0);
    let ny = ctx.ny as f64;
    let (mut lo, mut hi) = (i32::MAX, i32::MIN);
    for i in 0..=plan.n_sub as usize {
        for py in [p0, p1.saturating_sub(1).max(p0)] {
            let gy = hh + (f64::from(py) + 0.5 - hh) * sl.s[i] - y0 - 0.5 + frac_y;
            let r = gy.clamp(-1.0, ny).floor() as i32;
            lo = lo.min(r);
            hi = hi.max(r + 1);
        }
    }
    (lo - 1, hi + 1)
}

/// Composites the eye samples of slab `sl` for pixel row `py` of a band whose first row is
/// `p0`. `light` is `L_q` (None without light); `next` is `L_{q+1}` for paper-mode SCS.
#[allow(clippy::too_many_arguments)]
pub(super) fn eye_composite<T: Voxel>(
    ctx: &Ctx<'_, T>,
    sl: &Slab,
    shade: Shade,
    py: u32,
    p0: u32,
    acc: &mut Acc,
    scratch: &mut Scratch,
    light: Option<&RowBuf>,
    next: Option<&RowBuf>,
) {
    let pi = ctx.pi.is_some();
    let persp = ctx.plan.perspective;
    macro_rules! go {
        ($pi:literal, $ftb:literal, $persp:literal) => {
            row::<T, $pi, $ftb, $persp>(ctx, sl, shade, py, p0, acc, scratch, light, next)
        };
    }
    match (pi, ctx.ftb, persp) {
        (false, true, false) => go!(false, true, false),
        (false, true, true) => go!(false, true, true),
        (false, false, false) => go!(false, false, false),
        (false, false, true) => go!(false, false, true),
        (true, true, false) => go!(true, true, false),
        (true, true, true) => go!(true, true, true),
        (true, false, false) => go!(true, false, false),
        (true, false, true) => go!(true, false, true),
    }
}

#[allow(clippy::too_many_arguments)]
fn row<T: Voxel, const PI: bool, const FTB: bool, const PERSP: bool>(
    ctx: &Ctx<'_, T>,
    sl: &Slab,
    shade: Shade,
    py: u32,
    p0: u32,
    acc: &mut Acc,
    scratch: &mut Scratch,
    light: Option<&RowBuf>,
    next: Option<&RowBuf>,
) {
    let plan = ctx.plan;
    let w = plan.width;
    let r = (py - p0) as usize;
    let base = r * w as usize;
    let n = plan.n_sub as usize;
    let count = ctx.count;
    let eps = ctx.eps;

    let Acc { c, t, live } = acc;
    let live = &mut live[r];
    let [c0p, c1p, c2p] = c;
    let c0p = &mut c0p[base..base + w as usize];
    let c1p = &mut c1p[base..base + w as usize];
    let c2p = &mut c2p[base..base + w as usize];
    let tt = &mut t[base..base + w as usize];
    if FTB {
        while live.0 < live.1 && tt[live.0 as usize] < eps {
            live.0 += 1;
        }
        while live.1 > live.0 && tt[live.1 as usize - 1] < eps {
            live.1 -= 1;
        }
        if live.0 == live.1 {
            return;
        }
    }

    // Per lattice point: the row's span inside the box and its affine position in f32.
    let hw = f64::from(plan.width) * 0.5;
    let hh = f64::from(plan.height) * 0.5;
    let mut a32 = [[0f32; 3]; MAX_LATTICE];
    let mut b32 = [[0f32; 3]; MAX_LATTICE];
    let mut sp = [(0u32, 0u32); MAX_LATTICE];
    let (mut lo, mut hi) = (u32::MAX, 0u32);
    for i in 0..count {
        let (z, s) = (sl.z[i], sl.s[i]);
        let a = plan.index_pos(hw + (0.5 - hw) * s, hh + (f64::from(py) + 0.5 - hh) * s, z);
        let b = plan.idx_ax.map(|v| v * s);
        sp[i] = span(a, b, &plan.box_lo, &plan.box_hi, w, |px| {
            let pp = plan.ray_pp(px, py, z);
            plan.inside(plan.index_pos(pp[0], pp[1], z))
        });
        a32[i] = a.map(|v| v as f32);
        b32[i] = b.map(|v| v as f32);
        if i <= n && sp[i].0 < sp[i].1 {
            lo = lo.min(sp[i].0);
            hi = hi.max(sp[i].1);
        }
    }
    let lo = lo.max(live.0);
    let hi = hi.min(live.1);
    if lo >= hi {
        return;
    }

    // Where each eye sample reads the light: `gx = gx0 + px·gs`, `gy` per row.
    let x0 = f64::from(plan.grid.x0);
    let y0 = f64::from(plan.grid.y0);
    let frac_next = plan.light.as_ref().map_or([0.0; 2], |l| l.frac(sl.q + 1));
    let mut gx0 = [0f32; MAX_LATTICE];
    let mut gs = [0f32; MAX_LATTICE];
    let mut gy = [0f32; MAX_LATTICE];
    let mut gx0n = [0f32; MAX_LATTICE];
    let mut gyn = [0f32; MAX_LATTICE];
    for i in 0..=n {
        let s = sl.s[i];
        let gxb = hw + (0.5 - hw) * s - x0 - 0.5;
        let gyb = hh + (f64::from(py) + 0.5 - hh) * s - y0 - 0.5;
        gx0[i] = (gxb + sl.frac[0]) as f32;
        gy[i] = (gyb + sl.frac[1]) as f32;
        gx0n[i] = (gxb + frac_next[0]) as f32;
        gyn[i] = (gyb + frac_next[1]) as f32;
        gs[i] = s as f32;
    }
    let within = |i: usize, px: u32| px >= sp[i].0 && px < sp[i].1;
    let inv_n1 = 1.0 / (n + 1) as f32;
    let (ka, rad) = (ctx.ka, ctx.rad);
    let kd = 1.0 - ka;
    let to_pi = ctx.to_pi;
    let cls = &ctx.cls;
    let lines: [Line; MAX_LATTICE] = std::array::from_fn(|i| Line {
        a: a32[i],
        b: b32[i],
    });
    let Scratch {
        eye: chunks,
        values,
        lk: lk_run,
        ..
    } = scratch;
    let vector = !PI && !PERSP && shade != Shade::Lerp;
    let lighting = Lighting {
        ka,
        rad,
        eps: if FTB { eps } else { f32::NEG_INFINITY },
    };

    for c0 in (lo..hi).step_by(CHUNK) {
        let c1 = (c0 + CHUNK as u32).min(hi);
        let len = (c1 - c0) as usize;
        // Classify every lattice point's run over this chunk; outside its span a lattice point
        // is transparent (eye) or absent (PI).
        for i in 0..count {
            let (s, e) = (sp[i].0.clamp(c0, c1), sp[i].1.clamp(c0, c1));
            let (s_off, e_off) = ((s - c0) as usize, (e - c0) as usize);
            if PI {
                if s < e {
                    cls.values(lines[i], s, e_off - s_off, s_off, &mut values[i]);
                }
            } else if i <= n {
                let ch = &mut chunks[i];
                if s < e {
                    cls.eye(lines[i], s, e_off - s_off, s_off, ch);
                }
                ch.clear(0..s_off);
                ch.clear(e_off..len);
            }
        }
        if vector {
            if let (Some(lb), true) = (light, shade != Shade::Ambient) {
                lb.read_run(gx0[0] + c0 as f32, gy[0], &mut lk_run[..len]);
            }
            let (a, b) = (c0 as usize, c1 as usize);
            composite(
                FTB,
                if light.is_some() {
                    shade
                } else {
                    Shade::Ambient
                },
                n,
                chunks,
                lk_run,
                lighting,
                RowAcc {
                    c: [&mut c0p[a..b], &mut c1p[a..b], &mut c2p[a..b]],
                    t: &mut tt[a..b],
                },
            );
            continue;
        }
        for px in c0..c1 {
            let k = px as usize;
            let j = (px - c0) as usize;
            let mut tr = tt[k];
            if FTB && tr < eps {
                continue;
            }
            let mut col_acc = [c0p[k], c1p[k], c2p[k]];
            let pxf = px as f32;
            let mut tl = 1.0f32;
            let mut cur = (PI && within(0, px)).then(|| values[0][j]);
            let mut lk_ortho = f32::NAN;
            for i in 0..=n {
                let (col, alpha) = if let Some(pt) = ctx.pi.filter(|_| PI) {
                    let nxt = within(i + 1, px).then(|| values[i + 1][j]);
                    let Some(a) = cur else {
                        cur = nxt;
                        continue;
                    };
                    let b = nxt.unwrap_or(a);
                    cur = nxt;
                    // A segment whose scalar range is transparent under the TF integrates to 0.
                    if !ctx.tf.any_opaque(
                        f64::from(a.min(b) * ctx.to_unit),
                        f64::from(a.max(b) * ctx.to_unit),
                    ) {
                        continue;
                    }
                    let (sf, sb) = if FTB { (a, b) } else { (b, a) };
                    let e = preintegrated(pt, sf * to_pi, sb * to_pi);
                    ([e[0], e[1], e[2]], 1.0 - exp_neg(e[3]))
                } else {
                    let ch = &chunks[i];
                    ([ch.c[0][j], ch.c[1][j], ch.c[2][j]], ch.a[j])
                };
                if alpha <= 0.0 {
                    continue;
                }
                let sh = match (shade, light) {
                    (Shade::Ambient, _) | (_, None) => [ka; 3],
                    (_, Some(lb)) => {
                        let lk = if PERSP {
                            lb.read(gx0[i] + pxf * gs[i], gy[i])
                        } else {
                            if lk_ortho.is_nan() {
                                lk_ortho = lb.read(gx0[0] + pxf, gy[0]);
                            }
                            lk_ortho
                        };
                        let lseg = match (shade, next) {
                            (Shade::Lerp, Some(nb)) => {
                                let l1 = nb.read(gx0n[i] + pxf * gs[i], gyn[i]);
                                lk + i as f32 * inv_n1 * (l1 - lk)
                            }
                            (Shade::Local, _) => lk * tl * (1.0 - 0.5 * alpha),
                            _ => lk,
                        };
                        [
                            ka + kd * lseg * rad[0],
                            ka + kd * lseg * rad[1],
                            ka + kd * lseg * rad[2],
                        ]
                    }
                };
                if FTB {
                    for ch in 0..3 {
                        col_acc[ch] += tr * col[ch] * sh[ch];
                    }
                } else {
                    for ch in 0..3 {
                        col_acc[ch] = col[ch] * sh[ch] + (1.0 - alpha) * col_acc[ch];
                    }
                }
                tr *= 1.0 - alpha;
                tl *= 1.0 - alpha;
            }
            c0p[k] = col_acc[0];
            c1p[k] = col_acc[1];
            c2p[k] = col_acc[2];
            tt[k] = tr;
        }
    }
}
