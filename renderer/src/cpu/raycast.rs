//! `raycast`: the unshaded and Blinn–Phong ray-casting baselines (`shaders/raycast.wgsl`), one
//! ray per pixel at step `d` over the occupied slab range, marching only where the ray is inside
//! the box and stopping at early termination.

use super::sampler::{Voxel, span};
use super::{Band, Ctx};
use crate::scene::Method;
use std::time::Instant;

pub(super) fn raycast<T: Voxel>(ctx: &Ctx<'_, T>, band: &mut Band) {
    let plan = ctx.plan;
    let (Some(first), Some(last)) = (plan.steps.first(), plan.steps.last()) else {
        return;
    };
    let t0 = ctx.timing.then(Instant::now);
    let (k0, k1) = (first.q, last.q);
    let n_k = k1 - k0 + 1;
    let w = plan.width as usize;
    let phong = plan.method == Method::RaycastPhong;
    let [kd, ks, shin] = plan.phong.map(|v| v as f32);
    let [u, wv, v] = plan.basis.map(|b| b.map(|c| c as f32));
    let ipw = plan.idx_per_world.map(|c| c as f32);
    let (ka, eps, to_table) = (ctx.ka, ctx.eps, ctx.to_table);
    let vol = &ctx.vol;
    let pos = |px: u32, py: u32, k: u32| {
        let z = plan.plane_z(k);
        let pp = plan.ray_pp(px, py, z);
        plan.index_pos(pp[0], pp[1], z)
    };
    let light = plan
        .light
        .as_ref()
        .map(|l| (l.dir.map(|c| c as f32), l.radiance.map(|c| c as f32)));
    let acc = &mut band.acc;
    for py in band.p0..band.p1 {
        let r = (py - band.p0) as usize;
        for px in 0..plan.width {
            // The ray is affine in k (orthographic and perspective alike).
            let a = pos(px, py, k0);
            let b = {
                let a1 = pos(px, py, k0 + 1);
                [a1[0] - a[0], a1[1] - a[1], a1[2] - a[2]]
            };
            let (s, e) = span(a, b, &plan.box_lo, &plan.box_hi, n_k, |j| {
                plan.inside(pos(px, py, k0 + j))
            });
            if s >= e {
                continue;
            }
            let i = r * w + px as usize;
            let mut c = [acc.c[0][i], acc.c[1][i], acc.c[2][i]];
            let mut t = acc.t[i];
            let (a32, b32) = (a.map(|x| x as f32), b.map(|x| x as f32));
            for j in s..e {
                if t < eps {
                    break;
                }
                let jf = j as f32;
                let p = [
                    a32[0] + jf * b32[0],
                    a32[1] + jf * b32[1],
                    a32[2] + jf * b32[2],
                ];
                let Some(sv) = vol.sample(p) else {
                    continue;
                };
                let ent = ctx.tables.eye(sv * to_table);
                let alpha = ent[3];
                if alpha <= 0.0 {
                    continue;
                }
                let mut col = [ent[0], ent[1], ent[2]];
                if phong {
                    match &light {
                        None => col = col.map(|x| x * ka),
                        Some((ld, radiance)) => {
                            // Central differences in index space → world gradient → view space.
                            let g: [f32; 3] = std::array::from_fn(|ax| {
                                let (mut hi, mut lo) = (p, p);
                                hi[ax] += 1.0;
                                lo[ax] -= 1.0;
                                0.5 * (vol.trilinear(hi) - vol.trilinear(lo)) * ipw[ax]
                            });
                            let dot =
                                |x: [f32; 3], y: [f32; 3]| x[0] * y[0] + x[1] * y[1] + x[2] * y[2];
                            // Raw units: the threshold scales with the normalisation.
                            let gv = [dot(g, u), dot(g, wv), dot(g, v)];
                            let gl = dot(gv, gv).sqrt() * ctx.to_unit;
                            let (diff, spec) = if gl < 1e-6 {
                                (1.0, 0.0)
                            } else {
                                let nrm = gv.map(|x| -x * ctx.to_unit / gl);
                                let h = [ld[0], ld[1], ld[2] + 1.0];
                                let hl = dot(h, h).sqrt().max(1e-12);
                                let ndh = (dot(nrm, h) / hl).abs();
                                (dot(nrm, *ld).abs(), ks * ndh.powf(shin))
                            };
                            for (cc, &r) in col.iter_mut().zip(radiance) {
                                let shade = ka + (1.0 - ka) * kd * diff * r;
                                *cc = *cc * shade + alpha * spec * r;
                            }
                        }
                    }
                }
                for ch in 0..3 {
                    c[ch] += t * col[ch];
                }
                t *= 1.0 - alpha;
            }
            acc.c[0][i] = c[0];
            acc.c[1][i] = c[1];
            acc.c[2][i] = c[2];
            acc.t[i] = t;
        }
    }
    if let Some(t0) = t0 {
        band.times.raycast += t0.elapsed().as_secs_f64();
    }
}
