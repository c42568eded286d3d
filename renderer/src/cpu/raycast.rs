//! `raycast`: the unshaded and Blinn–Phong ray-casting baselines (`shaders/raycast.wgsl`), one
//! ray per pixel at step `d` over the occupied slab range, marching only where the ray is inside
//! the box and stopping at early termination.

use super::classify::Line;
use super::sampler::{Voxel, span};
use super::{Band, Ctx, Scratch};

/// Samples a ray classifies at a time: early termination is checked between chunks too, so a
/// terminated ray wastes at most this many.
const RAY_CHUNK: u32 = 16;
use crate::scene::Method;
use std::time::Instant;

// `q` indexes seven parallel chunk arrays.
#[allow(clippy::needless_range_loop)]
pub(super) fn raycast<T: Voxel>(ctx: &Ctx<'_, T>, band: &mut Band) {
    let plan = ctx.plan;
    let pass = ctx.pass;
    let (Some(first), Some(last)) = (pass.steps.first(), pass.steps.last()) else {
        return;
    };
    let t0 = ctx.timing.then(Instant::now);
    let (k0, k1) = (first.q, last.q);
    let n_k = k1 - k0 + 1;
    let w = plan.view.width as usize;
    let phong = plan.method == Method::RaycastPhong;
    let [kd, ks, shin] = plan.phong.map(|v| v as f32);
    let [u, wv, v] = plan.view.basis.map(|b| b.as_vec3().to_array());
    let ipw = plan.view.idx_per_world.as_vec3().to_array();
    let (ka, eps) = (ctx.ka, ctx.eps);
    let pos = |px: u32, py: u32, k: u32| {
        let z = pass.plane_z(k);
        let pp = plan.ray_pp(px, py, z);
        plan.view.index_pos(pp[0], pp[1], z)
    };
    // Every light of the scene shades (none are propagated).
    let mut lights = [([0f32; 3], [0f32; 3]); crate::scene::MAX_LIGHTS];
    for (o, l) in lights.iter_mut().zip(&pass.lights) {
        *o = (l.dir.as_vec3().to_array(), l.radiance.map(|c| c as f32));
    }
    let lights = &lights[..pass.lights.len()];
    let cls = &ctx.cls;
    let Band { acc, scratch, .. } = band;
    let Scratch { eye, values, .. } = scratch;
    let ch = &mut eye[0];
    let unit = ctx.to_unit;
    for py in band.p0..band.p1 {
        let r = (py - band.p0) as usize;
        for px in 0..plan.view.width {
            // The ray is affine in k (orthographic and perspective alike).
            let a = pos(px, py, k0);
            let b = pos(px, py, k0 + 1) - a;
            let (s, e) = span(a, b, plan.box_lo, plan.box_hi, n_k, |j| {
                plan.inside(pos(px, py, k0 + j))
            });
            if s >= e {
                continue;
            }
            let i = r * w + px as usize;
            let mut c = [acc.c[0][i], acc.c[1][i], acc.c[2][i]];
            let mut t = acc.t[i];
            let line = Line {
                a: a.as_vec3().to_array(),
                b: b.as_vec3().to_array(),
            };
            let mut j0 = s;
            'ray: while j0 < e && t >= eps {
                let len = (e - j0).min(RAY_CHUNK) as usize;
                cls.eye(line, j0, len, 0, ch);
                // Gradients only over the chunk's visible samples (none in empty space).
                let visible = (phong && !lights.is_empty())
                    .then(|| {
                        let q0 = ch.a[..len].iter().position(|&a| a > 0.0)?;
                        let q1 = ch.a[..len].iter().rposition(|&a| a > 0.0)?;
                        Some((q0, q1 + 1 - q0))
                    })
                    .flatten();
                if let Some((q0, n)) = visible {
                    // Central differences of the raw scalar along each index axis.
                    for ax in 0..3 {
                        for (o, sign) in [(0usize, 1.0f32), (1, -1.0)] {
                            let mut l = line;
                            l.a[ax] += sign;
                            cls.values(l, j0 + q0 as u32, n, q0, &mut values[2 * ax + o]);
                        }
                    }
                }
                for q in 0..len {
                    if t < eps {
                        break 'ray;
                    }
                    let alpha = ch.a[q];
                    if alpha <= 0.0 {
                        continue;
                    }
                    let mut col = [ch.c[0][q], ch.c[1][q], ch.c[2][q]];
                    if phong {
                        if lights.is_empty() {
                            col = col.map(|x| x * ka);
                        } else {
                            let g: [f32; 3] = std::array::from_fn(|ax| {
                                0.5 * (values[2 * ax][q] - values[2 * ax + 1][q]) * ipw[ax]
                            });
                            let dot =
                                |x: [f32; 3], y: [f32; 3]| x[0] * y[0] + x[1] * y[1] + x[2] * y[2];
                            // The gradient is in raw units: the threshold scales with them.
                            let gv = [dot(g, u), dot(g, wv), dot(g, v)];
                            let gl = dot(gv, gv).sqrt() * unit;
                            let mut diffuse = [0f32; 3];
                            let mut specular = [0f32; 3];
                            for (ld, radiance) in lights {
                                let (diff, spec) = if gl < 1e-6 {
                                    (1.0, 0.0)
                                } else {
                                    let nrm = gv.map(|x| -x * unit / gl);
                                    let h = [ld[0], ld[1], ld[2] + 1.0];
                                    let hl = dot(h, h).sqrt().max(1e-12);
                                    let ndh = (dot(nrm, h) / hl).abs();
                                    (dot(nrm, *ld).abs(), ks * ndh.powf(shin))
                                };
                                for c in 0..3 {
                                    diffuse[c] += diff * radiance[c];
                                    specular[c] += spec * radiance[c];
                                }
                            }
                            for c in 0..3 {
                                let shade = ka + (1.0 - ka) * kd * diffuse[c];
                                col[c] = col[c] * shade + alpha * specular[c];
                            }
                        }
                    }
                    for chn in 0..3 {
                        c[chn] += t * col[chn];
                    }
                    t *= 1.0 - alpha;
                }
                j0 += len as u32;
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
