//! The light stages (ILLUMINATION.md, "Light propagation"; `shaders/light_propagate.wgsl`):
//! `light_propagate`, the gather of `L_q` from where the light came from, and
//! `light_attenuate`, the slab's transmittance along the oblique light path. Each light of a
//! pass runs them on its own buffers; an RGB buffer runs the gather per channel plane and the
//! attenuation with the light's extinction per channel.

use super::classify::CHUNK_LEN;
use super::classify::{CHUNK, Line};
use super::sampler::{Voxel, span};
use super::tables::{exp_neg, preintegrated_depth, preintegrated_light};
use super::{BandOut, Ctx, LightCtx, MAX_LATTICE, RowBuf, Scratch, Slab};
use crate::plan::Step;
use multiversion::multiversion;

/// `$body` for each sample line `i` of `$lines` over its span of cells (`$spans[i]`, first and
/// end) in runs of at most [`CHUNK`], with `$i` the line, `$c0` the run's first cell and `$len` its
/// length. A macro, not a closure: the loops are the ones written out, which a closure taking
/// the light buffers by reference measured 7–11 % slower on SCS.
macro_rules! for_runs {
    ($spans:ident[$lines:expr], |$i:ident, $c0:ident, $len:ident| $body:block) => {
        for $i in $lines {
            let (s, e) = $spans[$i];
            for $c0 in (s..e).step_by(CHUNK) {
                let $len = (e - $c0).min(CHUNK as u32) as usize;
                $body
            }
        }
    };
}

/// `L_q[m] = Σ_j w_j · L'[m + offset + o_j]` of light `li` for grid rows `rows` (inclusive;
/// rows outside the grid are ones) into `lq`: a pass along x into `tmp`, then along y, per
/// channel plane. The outgoing light `L'` of the previous step is read from the bands' rows
/// through `row_loc`; its rows are padded with ones wider than any shift plus kernel, so the
/// integer shear is a shifted row read.
#[allow(clippy::too_many_arguments)]
pub(super) fn light_propagate<T>(
    ctx: &Ctx<'_, T>,
    lc: &LightCtx,
    li: usize,
    step: &Step,
    prev: &[BandOut],
    row_loc: &[(u32, u32)],
    lq: &mut RowBuf,
    rows: (i32, i32),
    tmp: &mut Vec<f32>,
) {
    let (nx, ny) = (lc.nx, lc.ny as i32);
    let width = nx + 3;
    let n_rows = (rows.1 - rows.0 + 1) as usize;
    let planes = ctx.channels;
    lq.r0 = rows.0;
    lq.rows = n_rows;
    lq.width = width;
    lq.nx = nx;
    lq.ny = lc.ny;
    lq.plane = n_rows * width;
    lq.data.clear();
    lq.data.resize(lq.plane * planes, 1.0);
    // Rows of the grid among the requested ones; everything else stays 1.
    let (g_lo, g_hi) = (rows.0.max(0), rows.1.min(ny - 1));
    if step.first || g_lo > g_hi {
        return;
    }
    let stride = lc.stride();
    let pad = lc.pad as i64;
    let gather = step.gather[li];
    let [ox, oy] = gather.offset;
    let p = gather.passes as i32;
    let w = &ctx.weights[gather.passes as usize];
    for c in 0..planes {
        let prev_row = |y: i32| -> Option<&[f32]> {
            if y < 0 || y >= ny {
                return None;
            }
            let (b, r) = row_loc[y as usize];
            let rows = &prev[b as usize].lights[li];
            let i = c * rows.plane + r as usize * stride;
            Some(&rows.data[i..i + stride])
        };
        let base = c * lq.plane;
        if p == 0 {
            for y in g_lo..=g_hi {
                if let Some(src) = prev_row(y + oy) {
                    let s0 = (pad + i64::from(ox)) as usize;
                    let d0 = base + (y - rows.0) as usize * width + 1;
                    lq.data[d0..d0 + nx].copy_from_slice(&src[s0..s0 + nx]);
                }
            }
            continue;
        }
        // Pass along x: tmp rows for source rows [g_lo + oy − p, g_hi + oy + p].
        let t0 = g_lo + oy - p;
        let t_rows = (g_hi - g_lo + 2 * p + 1) as usize;
        tmp.clear();
        tmp.resize(t_rows * nx, 1.0);
        for (tr, dst) in tmp.chunks_exact_mut(nx).enumerate() {
            let Some(src) = prev_row(t0 + tr as i32) else {
                continue;
            };
            let s0 = (pad + i64::from(ox) - i64::from(p)) as usize;
            weighted_sum(dst, w, |j| &src[s0 + j..s0 + j + nx]);
        }
        // Pass along y into L_q.
        for y in g_lo..=g_hi {
            let d0 = base + (y - rows.0) as usize * width + 1;
            let dst = &mut lq.data[d0..d0 + nx];
            let r0 = (y + oy - p - t0) as usize;
            weighted_sum(dst, w, |j| &tmp[(r0 + j) * nx..(r0 + j + 1) * nx]);
        }
    }
}

/// `dst = Σ_j w_j · src(j)`, tap by tap over whole rows (each `src(j)` is `dst.len()` long).
fn weighted_sum<'a>(dst: &mut [f32], w: &[f32], src: impl Fn(usize) -> &'a [f32]) {
    scale(dst, src(0), w[0]);
    for (j, &wj) in w.iter().enumerate().skip(1) {
        axpy(dst, src(j), wj);
    }
}

#[multiversion(targets("x86_64+avx2+fma"))]
fn scale(dst: &mut [f32], src: &[f32], w: f32) {
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = w * s;
    }
}

#[multiversion(targets("x86_64+avx2+fma"))]
fn axpy(dst: &mut [f32], src: &[f32], w: f32) {
    for (d, &s) in dst.iter_mut().zip(src) {
        *d += w * s;
    }
}

/// `L'_q = L_q · t_q` of light `li` on grid row `my`: `data[c·plane + off ..][..nx]` holds the
/// row of channel `c` of `L_q` on entry and of `L'_q` on return (`at = (off, plane)`). Only
/// the cells whose light path in the slab meets the box are touched (`t = 1` elsewhere).
#[allow(clippy::too_many_arguments)]
pub(super) fn light_attenuate<T: Voxel>(
    ctx: &Ctx<'_, T>,
    lc: &LightCtx,
    li: usize,
    sl: &Slab,
    my: u32,
    data: &mut [f32],
    at: (usize, usize),
    scratch: &mut Scratch,
) {
    let plan = ctx.plan;
    let l = &ctx.pass.lights[li];
    let n = plan.n_sub as usize;
    let n1 = f64::from(plan.n_sub + 1);
    let count = ctx.count;
    let nx = lc.nx as u32;
    let f = sl.frac[li];
    let cy = f64::from(my) + 0.5 - f[1];
    // One cell along the row: `cell` plane pixels.
    let b = plan.view.idx_ax * l.cell;
    let b32 = b.as_vec3().to_array();
    let mut lines = [Line {
        a: [0.0; 3],
        b: b32,
    }; MAX_LATTICE];
    let mut sp = [(0u32, 0u32); MAX_LATTICE];
    let (mut lo, mut hi) = (u32::MAX, 0u32);
    for i in 0..count {
        let u = i as f64 / n1;
        let z = sl.z[i];
        let (dx, dy) = (l.delta[0] * u, l.delta[1] * u);
        let at = |cx: f64| {
            let pp = l.cell_pp([cx - dx, cy - dy]);
            plan.view.index_pos(pp[0], pp[1], z)
        };
        let a = at(0.5 - f[0]);
        sp[i] = span(a, b, plan.box_lo, plan.box_hi, nx, |mx| {
            plan.inside(at(f64::from(mx) + 0.5 - f[0]))
        });
        lines[i].a = a.as_vec3().to_array();
        if i <= n && sp[i].0 < sp[i].1 {
            lo = lo.min(sp[i].0);
            hi = hi.max(sp[i].1);
        }
    }
    if lo >= hi {
        return;
    }
    let (off, plane) = at;
    let cls = &ctx.cls;
    let rgb = ctx.channels == 3;
    match ctx.pi {
        None if !rgb => {
            let cells = &mut data[off..off + lc.nx];
            let t = &mut scratch.light[0];
            let table = cls.tables.light_table(lc.table);
            for_runs!(sp[0..=n], |i, c0, len| {
                cls.light(table, lines[i], c0, len, t);
                let run = &mut cells[c0 as usize..c0 as usize + len];
                for (c, &tr) in run.iter_mut().zip(t.iter()) {
                    *c *= tr;
                }
            });
        }
        None => {
            let t = &mut scratch.light;
            let table = cls.tables.light_table_rgb(lc.table);
            for_runs!(sp[0..=n], |i, c0, len| {
                cls.light_rgb(table, lines[i], c0, len, t);
                for (c, tc) in t.iter().enumerate() {
                    let start = c * plane + off + c0 as usize;
                    for (v, &tr) in data[start..start + len].iter_mut().zip(tc.iter()) {
                        *v *= tr;
                    }
                }
            });
        }
        Some(pt) => {
            let ps = lc.path_scale;
            let own = plan.light_extinction;
            let Scratch {
                values, light: od, ..
            } = scratch;
            for c0 in (lo..hi).step_by(CHUNK) {
                let c1 = (c0 + CHUNK as u32).min(hi);
                let len = (c1 - c0) as usize;
                let rs = chunk_spans(&sp[..count], c0, c1);
                for (i, &(s, e)) in rs.iter().enumerate().take(count) {
                    if s < e {
                        let cell = c0 + s as u32;
                        ctx.seg
                            .segment_values(lines[i], cell, e - s, s, &mut values[i]);
                    }
                }
                // The segments' optical depth, segment by segment over the chunk's cells.
                let planes = if own { 3 } else { 1 };
                for o in od.iter_mut().take(planes) {
                    o[..len].fill(0.0);
                }
                for (i, &(s, e)) in rs.iter().enumerate().take(n + 1) {
                    for j in s..e {
                        let a = values[i][j];
                        let b = segment_far(&rs, values, i, j, a);
                        let Some((xf, xb)) = ctx.pi_segment(a, b) else {
                            continue;
                        };
                        if own {
                            let e = preintegrated_light(pt, xf, xb);
                            for c in 0..3 {
                                od[c][j] += e[c];
                            }
                        } else {
                            od[0][j] += preintegrated_depth(pt, xf, xb);
                        }
                    }
                }
                for c in 0..ctx.channels {
                    let start = c * plane + off + c0 as usize;
                    let o = &od[if own { c } else { 0 }][..len];
                    for (v, &d) in data[start..start + len].iter_mut().zip(o) {
                        *v *= exp_neg(d * ps);
                    }
                }
            }
        }
    }
}

/// Per lattice point, the part `[start, end)` of its span `sp[i]` inside the chunk of cells
/// `[c0, c1)`, relative to `c0` (empty where the span misses the chunk).
type ChunkSpans = [(usize, usize); MAX_LATTICE];

fn chunk_spans(sp: &[(u32, u32)], c0: u32, c1: u32) -> ChunkSpans {
    let mut rs = [(0usize, 0usize); MAX_LATTICE];
    for (r, &(s, e)) in rs.iter_mut().zip(sp) {
        let (s, e) = (s.clamp(c0, c1) - c0, e.clamp(c0, c1) - c0);
        *r = (s as usize, e.max(s) as usize);
    }
    rs
}

/// The far end of segment `i` at entry `j` of a chunk: lattice point `i + 1`'s value where its
/// span holds `j`, else the near end's `a` (the segment leaves the box there and is taken as
/// constant, as the reference takes it).
#[inline(always)]
fn segment_far(rs: &ChunkSpans, values: &[[f32; CHUNK_LEN]], i: usize, j: usize, a: f32) -> f32 {
    let (s, e) = rs[i + 1];
    if j >= s && j < e { values[i + 1][j] } else { a }
}
