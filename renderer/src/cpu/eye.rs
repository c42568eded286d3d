//! `eye_composite`: shading and compositing the eye samples of one slab into `[C, T]`, one pixel
//! row at a time (ILLUMINATION.md, "Compositing" and "Shading"; `shaders/eye_composite.wgsl`).
//! One scalar light is read and shaded as it always was; several lights or an RGB buffer are
//! summed per channel first (`Σ_l I_l,c · L_l,c`), then shaded the same way.

use super::classify::{CHUNK, EyeRun, Line, RunLight};
use super::composite::{Lighting, RowAcc, composite, composite_lights};
use super::sampler::{Voxel, span};
use super::tables::{exp_neg, preintegrated};
use super::{Acc, Ctx, EyeLights, MAX_LATTICE, RowBuf, Scratch, Shade, Slab};
use crate::scene::MAX_LIGHTS;

/// The light rows (inclusive, with a row of margin) of light `li` that the bilinear light
/// reads of pixel rows `[p0, p1)` touch on slab `sl` when the buffer's fractional shear is
/// `frac_y`.
pub(super) fn eye_rows<T>(
    ctx: &Ctx<'_, T>,
    li: usize,
    sl: &Slab,
    frac_y: f64,
    p0: u32,
    p1: u32,
) -> (i32, i32) {
    let plan = ctx.plan;
    let hh = f64::from(plan.view.height) * 0.5;
    let l = &ctx.pass.lights[li];
    let ny = ctx.lights[li].ny as f64;
    let (mut lo, mut hi) = (i32::MAX, i32::MIN);
    for i in 0..=plan.n_sub as usize {
        for py in [p0, p1.saturating_sub(1).max(p0)] {
            let ppy = hh + (f64::from(py) + 0.5 - hh) * sl.s[i];
            let gy = l.grid_coord([0.0, ppy], [0.0, frac_y])[1];
            let r = gy.clamp(-1.0, ny).floor() as i32;
            lo = lo.min(r);
            hi = hi.max(r + 1);
        }
    }
    (lo - 1, hi + 1)
}

/// What the eye composites of one slab read: the slab, how its samples are lit, and the
/// pass's light buffers (`None` without light).
#[derive(Clone, Copy)]
pub(super) struct EyeSlab<'a> {
    pub sl: &'a Slab,
    pub shade: Shade,
    pub lights: Option<&'a EyeLights<'a>>,
}

/// Composites the eye samples of `es` for the pixel rows `rows` of a band whose first row is
/// `rows.start`.
pub(super) fn eye_composite<T: Voxel>(
    ctx: &Ctx<'_, T>,
    es: EyeSlab<'_>,
    rows: std::ops::Range<u32>,
    acc: &mut Acc,
    scratch: &mut Scratch,
) {
    let pi = ctx.pi.is_some();
    let persp = ctx.plan.view.perspective;
    let p0 = rows.start;
    macro_rules! go {
        ($pi:literal, $ftb:literal, $persp:literal) => {
            for py in rows {
                row::<T, $pi, $ftb, $persp>(ctx, es, py, p0, acc, scratch)
            }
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

/// Where a light is read along a pixel row: `gx = gx0[i] + px·gs[i]`, `gy[i]`, per lattice point
/// `i` (and for the next plane in paper SCS).
#[derive(Debug, Clone, Copy)]
struct RowLight {
    gx0: [f32; MAX_LATTICE],
    gy: [f32; MAX_LATTICE],
    gx0n: [f32; MAX_LATTICE],
    gyn: [f32; MAX_LATTICE],
}

fn row<T: Voxel, const PI: bool, const FTB: bool, const PERSP: bool>(
    ctx: &Ctx<'_, T>,
    es: EyeSlab<'_>,
    py: u32,
    p0: u32,
    acc: &mut Acc,
    scratch: &mut Scratch,
) {
    let EyeSlab { sl, shade, lights } = es;
    let plan = ctx.plan;
    let w = plan.view.width;
    let r = (py - p0) as usize;
    let base = r * w as usize;
    let n = plan.n_sub as usize;
    let count = ctx.count;
    let eps = ctx.eps;

    let Acc { c, t, live, .. } = acc;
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
    let hw = f64::from(plan.view.width) * 0.5;
    let hh = f64::from(plan.view.height) * 0.5;
    let mut lines = [Line {
        a: [0.0; 3],
        b: [0.0; 3],
    }; MAX_LATTICE];
    let mut sp = [(0u32, 0u32); MAX_LATTICE];
    let (mut lo, mut hi) = (u32::MAX, 0u32);
    for i in 0..count {
        let (z, s) = (sl.z[i], sl.s[i]);
        let a = plan
            .view
            .index_pos(hw + (0.5 - hw) * s, hh + (f64::from(py) + 0.5 - hh) * s, z);
        let b = plan.view.idx_ax * s;
        sp[i] = span(a, b, plan.box_lo, plan.box_hi, w, |px| {
            let pp = plan.ray_pp(px, py, z);
            plan.inside(plan.view.index_pos(pp[0], pp[1], z))
        });
        lines[i] = Line {
            a: a.as_vec3().to_array(),
            b: b.as_vec3().to_array(),
        };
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

    // Where each eye sample reads each light.
    let n_lights = if lights.is_some() { ctx.n_lights } else { 0 };
    let mut at = [RowLight {
        gx0: [0.0; MAX_LATTICE],
        gy: [0.0; MAX_LATTICE],
        gx0n: [0.0; MAX_LATTICE],
        gyn: [0.0; MAX_LATTICE],
    }; MAX_LIGHTS];
    // Pixels per light cell, and cells per pixel along the row (every light's cells span the
    // same pixels).
    let per_cell = ctx.pass.lights.first().map_or(1, |l| l.cell as usize);
    let per_px = 1.0 / per_cell as f64;
    let mut gs = [0f32; MAX_LATTICE];
    for (g, &s) in gs.iter_mut().zip(&sl.s[..=n]) {
        *g = (s * per_px) as f32;
    }
    for (li, rl) in at.iter_mut().enumerate().take(n_lights) {
        let l = &ctx.pass.lights[li];
        let frac_next = l.frac(sl.q + 1);
        for i in 0..=n {
            let s = sl.s[i];
            let pp = [hw + (0.5 - hw) * s, hh + (f64::from(py) + 0.5 - hh) * s];
            let g = l.grid_coord(pp, sl.frac[li]);
            let gn = l.grid_coord(pp, frac_next);
            rl.gx0[i] = g[0] as f32;
            rl.gy[i] = g[1] as f32;
            rl.gx0n[i] = gn[0] as f32;
            rl.gyn[i] = gn[1] as f32;
        }
    }
    let within = |i: usize, px: u32| px >= sp[i].0 && px < sp[i].1;
    let inv_n1 = 1.0 / (n + 1) as f32;
    let (ka, kd) = (ctx.ka, ctx.kd);
    let rad = ctx.lights[0].rad;
    let cls = &ctx.cls;
    let Scratch {
        eye: chunks,
        values,
        lk: lk_run,
        radiance,
        ..
    } = scratch;
    let vector = !PI && !PERSP && shade != Shade::Lerp;
    let lighting = Lighting {
        ka,
        kd,
        rad,
        eps: if FTB { eps } else { f32::NEG_INFINITY },
    };
    // The single-light kernels: one scalar buffer (or none).
    let light = lights.map(|l| l.front[0]);
    let next = lights.and_then(|l| l.next.map(|nx| nx[0]));
    let general = ctx.general && lights.is_some() && shade != Shade::Ambient;
    let channels = ctx.channels;

    // Orthographic: the SIMD kernels classify and composite in one pass.
    let fused = vector && cls.fuses();
    // Σ_l I_l,c · L_l,c over a chunk of `len` pixels from `c0` (several lights or RGB).
    let sum_radiance = |ls: &EyeLights<'_>,
                        c0: u32,
                        len: usize,
                        lk_run: &mut [f32; CHUNK],
                        radiance: &mut [[f32; CHUNK]; 3]| {
        for e in radiance.iter_mut() {
            e[..len].fill(0.0);
        }
        for (li, a) in at.iter().enumerate().take(n_lights) {
            let rad = ctx.lights[li].rad;
            for p in 0..channels {
                let gx = a.gx0[0] + c0 as f32 * gs[0];
                ls.front[li].read_pixels(p, gx, a.gy[0], per_cell, &mut lk_run[..len]);
                let chans = if channels == 1 { 0..3 } else { p..p + 1 };
                for c in chans {
                    for (e, &l) in radiance[c][..len].iter_mut().zip(lk_run.iter()) {
                        *e += rad[c] * l;
                    }
                }
            }
        }
    };
    // `L_q` of the one scalar light over a chunk of `len` pixels from `c0`.
    let read_light = |lb: &RowBuf, c0: u32, len: usize, lk_run: &mut [f32; CHUNK]| {
        let gx = at[0].gx0[0] + c0 as f32 * gs[0];
        lb.read_pixels(0, gx, at[0].gy[0], per_cell, &mut lk_run[..len]);
    };
    for c0 in (lo..hi).step_by(CHUNK) {
        let c1 = (c0 + CHUNK as u32).min(hi);
        let len = (c1 - c0) as usize;
        if fused {
            let light_in = match (general, lights, light) {
                (true, Some(ls), _) => {
                    sum_radiance(ls, c0, len, lk_run, radiance);
                    RunLight::Summed(radiance)
                }
                (_, _, Some(lb)) if shade != Shade::Ambient => {
                    read_light(lb, c0, len, lk_run);
                    RunLight::Scalar(lk_run)
                }
                _ => RunLight::None,
            };
            let (a, b) = (c0 as usize, c1 as usize);
            let run = EyeRun {
                lines: &lines[..=n],
                spans: &sp[..=n],
                c0,
                len,
                light: light_in,
                local: shade == Shade::Local,
                ftb: FTB,
                lighting,
            };
            let mut row_acc = RowAcc {
                c: [&mut c0p[a..b], &mut c1p[a..b], &mut c2p[a..b]],
                t: &mut tt[a..b],
            };
            cls.eye_composite(&run, &mut row_acc);
            continue;
        }
        // Classify every lattice point's run over this chunk; outside its span a lattice point
        // is transparent (eye) or absent (PI).
        for i in 0..count {
            let (s, e) = (sp[i].0.clamp(c0, c1), sp[i].1.clamp(c0, c1));
            let (s_off, e_off) = ((s - c0) as usize, (e - c0) as usize);
            if PI {
                if s < e {
                    ctx.seg
                        .segment_values(lines[i], s, e_off - s_off, s_off, &mut values[i]);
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
            let (a, b) = (c0 as usize, c1 as usize);
            let row_acc = RowAcc {
                c: [&mut c0p[a..b], &mut c1p[a..b], &mut c2p[a..b]],
                t: &mut tt[a..b],
            };
            if let (true, Some(ls)) = (general, lights) {
                sum_radiance(ls, c0, len, lk_run, radiance);
                composite_lights(FTB, shade, n, chunks, radiance, lighting, row_acc);
                continue;
            }
            if let (Some(lb), true) = (light, shade != Shade::Ambient) {
                read_light(lb, c0, len, lk_run);
            }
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
                row_acc,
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
            let mut e_ortho = [f32::NAN; 3];
            for i in 0..=n {
                let (col, alpha) = if let Some(pt) = ctx.pi.filter(|_| PI) {
                    let nxt = within(i + 1, px).then(|| values[i + 1][j]);
                    let Some(a) = cur else {
                        cur = nxt;
                        continue;
                    };
                    let b = nxt.unwrap_or(a);
                    cur = nxt;
                    let Some((xf, xb)) = ctx.pi_segment(a, b) else {
                        continue;
                    };
                    let e = preintegrated(pt, xf, xb);
                    ([e[0], e[1], e[2]], 1.0 - exp_neg(e[3]))
                } else {
                    let ch = &chunks[i];
                    ([ch.c[0][j], ch.c[1][j], ch.c[2][j]], ch.a[j])
                };
                if alpha <= 0.0 {
                    continue;
                }
                let sh = match (shade, light, lights) {
                    (Shade::Ambient, _, _) | (_, None, _) | (_, _, None) => [ka; 3],
                    (_, _, Some(ls)) if general => {
                        let e = if shade == Shade::Lerp {
                            let u = i as f32 * inv_n1;
                            light_sum(ctx, ls, &at, channels, i, pxf, &gs, Some(u))
                        } else if PERSP {
                            light_sum(ctx, ls, &at, channels, i, pxf, &gs, None)
                        } else {
                            if e_ortho[0].is_nan() {
                                e_ortho = light_sum(ctx, ls, &at, channels, 0, pxf, &gs, None);
                            }
                            e_ortho
                        };
                        let f = if shade == Shade::Local {
                            kd * tl * (1.0 - 0.5 * alpha)
                        } else {
                            kd
                        };
                        [ka + f * e[0], ka + f * e[1], ka + f * e[2]]
                    }
                    (_, Some(lb), _) => {
                        let lk = if PERSP {
                            lb.read(0, at[0].gx0[i] + pxf * gs[i], at[0].gy[i])
                        } else {
                            if lk_ortho.is_nan() {
                                lk_ortho = lb.read(0, at[0].gx0[0] + pxf * gs[0], at[0].gy[0]);
                            }
                            lk_ortho
                        };
                        let lseg = match (shade, next) {
                            (Shade::Lerp, Some(nb)) => {
                                let l1 = nb.read(0, at[0].gx0n[i] + pxf * gs[i], at[0].gyn[i]);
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

/// `Σ_l I_l,c · L_l,c` at lattice point `i` of pixel `px` over the pass's lights; with `lerp =
/// Some(u)` each light is `lerp(L_q, L_{q+1}, u)` (paper SCS).
#[allow(clippy::too_many_arguments)]
#[inline]
fn light_sum<T>(
    ctx: &Ctx<'_, T>,
    ls: &EyeLights<'_>,
    at: &[RowLight; MAX_LIGHTS],
    channels: usize,
    i: usize,
    pxf: f32,
    gs: &[f32; MAX_LATTICE],
    lerp: Option<f32>,
) -> [f32; 3] {
    let mut e = [0.0f32; 3];
    for li in 0..ctx.n_lights {
        let rad = ctx.lights[li].rad;
        let rl = &at[li];
        let read = |buf: &RowBuf, p: usize, gx0: f32, gy: f32| buf.read(p, gx0 + pxf * gs[i], gy);
        for p in 0..channels {
            let mut l = read(ls.front[li], p, rl.gx0[i], rl.gy[i]);
            if let (Some(u), Some(next)) = (lerp, ls.next) {
                let l1 = read(next[li], p, rl.gx0n[i], rl.gyn[i]);
                l += u * (l1 - l);
            }
            if channels == 1 {
                for c in 0..3 {
                    e[c] += rad[c] * l;
                }
            } else {
                e[p] += rad[p] * l;
            }
        }
    }
    e
}
