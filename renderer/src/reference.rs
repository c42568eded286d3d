//! The reference path: the model of ILLUMINATION.md in f64, written to be obviously right, not
//! fast. One function per GPU stage with the same name (`light_propagate` and `light_attenuate` ↔
//! `shaders/light_propagate.wgsl`, `eye_composite` ↔ `shaders/eye_composite.wgsl`, `raycast` ↔
//! `shaders/raycast.wgsl`), rayon across rows. It executes the same [`FramePlan`] as the GPU path
//! and the production CPU path ([`crate::cpu`]); both are held to it in the tests. Users never run
//! it: it is [`crate::BackendKind::Reference`], for tests and studies.

use crate::plan::{FramePlan, Grid};
use crate::preintegration::PreintegrationTable;
use crate::scene::{Fidelity, Method};
use crate::tf_table::{TfTable, opacity};
use rayon::prelude::*;

/// The normalised volume as the CPU path samples it.
#[derive(Debug)]
pub struct CpuVolume<'a> {
    pub dims: [u32; 3],
    pub data: &'a [f32],
}

impl CpuVolume<'_> {
    #[inline]
    fn at(&self, x: i64, y: i64, z: i64) -> f64 {
        let d = self.dims.map(i64::from);
        let (x, y, z) = (
            x.clamp(0, d[0] - 1),
            y.clamp(0, d[1] - 1),
            z.clamp(0, d[2] - 1),
        );
        f64::from(self.data[(x + d[0] * (y + d[1] * z)) as usize])
    }

    /// Cell-centred trilinear sample at index-space `p`, clamped to the edge
    /// (the same as a texture with coordinate `(p + 0.5)/n`).
    #[inline]
    pub fn trilinear(&self, p: [f64; 3]) -> f64 {
        let f0 = p.map(f64::floor);
        let (x, y, z) = (f0[0] as i64, f0[1] as i64, f0[2] as i64);
        let (fx, fy, fz) = (p[0] - f0[0], p[1] - f0[1], p[2] - f0[2]);
        let lerp = |a: f64, b: f64, t: f64| a + t * (b - a);
        let c00 = lerp(self.at(x, y, z), self.at(x + 1, y, z), fx);
        let c10 = lerp(self.at(x, y + 1, z), self.at(x + 1, y + 1, z), fx);
        let c01 = lerp(self.at(x, y, z + 1), self.at(x + 1, y, z + 1), fx);
        let c11 = lerp(self.at(x, y + 1, z + 1), self.at(x + 1, y + 1, z + 1), fx);
        lerp(lerp(c00, c10, fy), lerp(c01, c11, fy), fz)
    }
}

/// Scalar at index-space `p`, or `None` outside the cropped box (opacity 0 there).
#[inline]
fn sample(plan: &FramePlan, vol: &CpuVolume<'_>, p: [f64; 3]) -> Option<f64> {
    plan.inside(p).then(|| vol.trilinear(p))
}

/// Light buffer read at continuous cell coordinate `(gx, gy)` (cell centres at integers),
/// bilinear, 1 outside the buffer.
#[inline]
fn light_read(grid: &Grid, buf: &[f64], gx: f64, gy: f64) -> f64 {
    let (x0, y0) = (gx.floor(), gy.floor());
    let (fx, fy) = (gx - x0, gy - y0);
    let at = |x: f64, y: f64| -> f64 {
        if x < 0.0 || y < 0.0 || x >= f64::from(grid.nx) || y >= f64::from(grid.ny) {
            1.0
        } else {
            buf[y as usize * grid.nx as usize + x as usize]
        }
    };
    let top = at(x0, y0) + fx * (at(x0 + 1.0, y0) - at(x0, y0));
    let bot = at(x0, y0 + 1.0) + fx * (at(x0 + 1.0, y0 + 1.0) - at(x0, y0 + 1.0));
    top + fy * (bot - top)
}

/// Continuous cell coordinate of plane-pixel point `pp` on light plane `q`.
#[inline]
fn grid_coord(plan: &FramePlan, q: u32, pp: [f64; 2]) -> [f64; 2] {
    let f = plan.light.as_ref().map_or([0.0; 2], |l| l.frac(q));
    [
        pp[0] - f64::from(plan.grid.x0) - 0.5 + f[0],
        pp[1] - f64::from(plan.grid.y0) - 0.5 + f[1],
    ]
}

/// Binomial weights of `p` 1-2-1 passes: `C(2p, j)/4^p` (dyadic, exact in f32 for p ≤ 11).
pub fn binomial(p: u32) -> Vec<f64> {
    let n = 2 * p as usize;
    let mut w = vec![1.0f64];
    for _ in 0..n {
        let mut next = vec![0.0; w.len() + 1];
        for (i, &v) in w.iter().enumerate() {
            next[i] += 0.5 * v;
            next[i + 1] += 0.5 * v;
        }
        w = next;
    }
    w
}

/// `L_q[m] = Σ_j w_j · L'_{prev}[m + offset + o_j]`: the gather from where the light came from,
/// with `passes` 1-2-1 passes (separable), reads outside the buffer = 1.
pub fn light_propagate(grid: &Grid, src: &[f64], offset: [i32; 2], passes: u32) -> Vec<f64> {
    let (nx, ny) = (grid.nx as i64, grid.ny as i64);
    let w = binomial(passes);
    let p = i64::from(passes);
    let read = |x: i64, y: i64| -> f64 {
        if x < 0 || y < 0 || x >= nx || y >= ny {
            1.0
        } else {
            src[(y * nx + x) as usize]
        }
    };
    // Pass along x (rows shifted by offset.y are read in the second pass).
    let mut tmp = vec![0.0; (nx * ny) as usize];
    tmp.par_chunks_mut(nx as usize)
        .enumerate()
        .for_each(|(y, row)| {
            for (x, out) in row.iter_mut().enumerate() {
                let sx = x as i64 + i64::from(offset[0]);
                *out = (-p..=p)
                    .map(|j| w[(j + p) as usize] * read(sx + j, y as i64))
                    .sum();
            }
        });
    let read_t = |x: i64, y: i64| -> f64 {
        if y < 0 || y >= ny {
            1.0
        } else {
            tmp[(y * nx + x) as usize]
        }
    };
    let mut out = vec![0.0; (nx * ny) as usize];
    out.par_chunks_mut(nx as usize)
        .enumerate()
        .for_each(|(y, row)| {
            let sy = y as i64 + i64::from(offset[1]);
            for (x, o) in row.iter_mut().enumerate() {
                *o = (-p..=p)
                    .map(|j| w[(j + p) as usize] * read_t(x as i64, sy + j))
                    .sum();
            }
        });
    out
}

/// Scalars of the `n + 2` lattice points of slab `q` along a path: point `i` at depth
/// `z_q + sign·i·Δ` and plane pixels `pp(i)`.
#[inline]
fn slab_scalars(
    plan: &FramePlan,
    vol: &CpuVolume<'_>,
    q: u32,
    count: usize,
    pp_at: impl Fn(usize, f64) -> [f64; 2],
    out: &mut [Option<f64>; 20],
) {
    let z0 = plan.plane_z(q);
    let dz = plan.travel_sign() * plan.d / f64::from(plan.n_sub + 1);
    for (i, o) in out.iter_mut().enumerate().take(count) {
        let z = z0 + dz * i as f64;
        let pp = pp_at(i, z);
        *o = sample(plan, vol, plan.index_pos(pp[0], pp[1], z));
    }
}

/// Colour (premultiplied, RGB) and optical depth of segment `i` of a slab from its lattice scalars.
#[inline]
fn segment(
    plan: &FramePlan,
    tf: &TfTable,
    pi: Option<&PreintegrationTable>,
    s: &[Option<f64>; 20],
    i: usize,
) -> ([f64; 3], f64) {
    let delta = plan.d / f64::from(plan.n_sub + 1);
    match pi {
        None => match s[i] {
            None => ([0.0; 3], 0.0),
            Some(v) => {
                let e = tf.sample(v);
                let a = opacity(e[3] * delta);
                ([e[0] * a, e[1] * a, e[2] * a], e[3] * delta)
            }
        },
        Some(t) => match s[i] {
            None => ([0.0; 3], 0.0),
            Some(a) => {
                let b = s[i + 1].unwrap_or(a);
                // The table's s_f is the end nearer the viewer.
                let (sf, sb) = if plan.front_to_back { (a, b) } else { (b, a) };
                let e = t.lookup(sf, sb);
                ([e[0], e[1], e[2]], e[3])
            }
        },
    }
}

/// `L'_q = L_q · t_q`: the slab's light transmittance along the oblique light path, per cell.
pub fn light_attenuate(
    plan: &FramePlan,
    vol: &CpuVolume<'_>,
    tf: &TfTable,
    pi: Option<&PreintegrationTable>,
    q: u32,
    light_in: &[f64],
) -> Vec<f64> {
    let Some(l) = &plan.light else {
        return light_in.to_vec();
    };
    let g = plan.grid;
    let f = l.frac(q);
    let n1 = f64::from(plan.n_sub + 1);
    let count = plan.n_sub as usize + 1 + usize::from(pi.is_some());
    let mut out = vec![0.0; g.cells()];
    out.par_chunks_mut(g.nx as usize)
        .enumerate()
        .for_each(|(my, row)| {
            let mut s = [None; 20];
            for (mx, o) in row.iter_mut().enumerate() {
                let cx = f64::from(g.x0) + mx as f64 + 0.5 - f[0];
                let cy = f64::from(g.y0) + my as f64 + 0.5 - f[1];
                slab_scalars(
                    plan,
                    vol,
                    q,
                    count,
                    |i, _| {
                        let u = i as f64 / n1;
                        [cx - l.delta[0] * u, cy - l.delta[1] * u]
                    },
                    &mut s,
                );
                let od: f64 = (0..=plan.n_sub as usize)
                    .map(|i| segment(plan, tf, pi, &s, i).1)
                    .sum();
                *o = light_in[my * g.nx as usize + mx] * (-od * l.path_scale).exp();
            }
        });
    out
}

/// Shades and composites the eye samples of slab `q` into the accumulator (`[C.rgb, T]` per
/// pixel). `light_next` is `L_{q+1}` (paper-mode SCS only).
#[allow(clippy::too_many_arguments)]
pub fn eye_composite(
    plan: &FramePlan,
    vol: &CpuVolume<'_>,
    tf: &TfTable,
    pi: Option<&PreintegrationTable>,
    q: u32,
    light: Option<&[f64]>,
    light_next: Option<&[f64]>,
    acc: &mut [[f64; 4]],
) {
    let w = plan.width as usize;
    let n = plan.n_sub as usize;
    let count = n + 1 + usize::from(pi.is_some());
    let paper = plan.fidelity == Fidelity::Paper;
    let ka = plan.ambient;
    let rad = plan.light.as_ref().map_or([0.0; 3], |l| l.radiance);
    acc.par_chunks_mut(w).enumerate().for_each(|(py, row)| {
        let mut s = [None; 20];
        for (px, a) in row.iter_mut().enumerate() {
            if plan.front_to_back && a[3] < plan.eps_t {
                continue;
            }
            slab_scalars(
                plan,
                vol,
                q,
                count,
                |_, z| plan.ray_pp(px as u32, py as u32, z),
                &mut s,
            );
            let mut t_local = 1.0;
            let z0 = plan.plane_z(q);
            let dz = plan.travel_sign() * plan.d / (n + 1) as f64;
            for i in 0..=n {
                let (col, od) = segment(plan, tf, pi, &s, i);
                let alpha = opacity(od);
                let shade = match light {
                    None => [ka; 3],
                    Some(lbuf) => {
                        let pp = plan.ray_pp(px as u32, py as u32, z0 + dz * i as f64);
                        let g = grid_coord(plan, q, pp);
                        let lk = light_read(&plan.grid, lbuf, g[0], g[1]);
                        let lseg = match (paper, light_next) {
                            (true, Some(next)) => {
                                let g1 = grid_coord(plan, q + 1, pp);
                                let l1 = light_read(&plan.grid, next, g1[0], g1[1]);
                                let u = i as f64 / (n + 1) as f64;
                                lk + u * (l1 - lk)
                            }
                            (true, None) => lk,
                            (false, _) => lk * t_local * (1.0 - 0.5 * alpha),
                        };
                        rad.map(|r| ka + (1.0 - ka) * lseg * r)
                    }
                };
                if plan.front_to_back {
                    for c in 0..3 {
                        a[c] += a[3] * col[c] * shade[c];
                    }
                } else {
                    for c in 0..3 {
                        a[c] = col[c] * shade[c] + (1.0 - alpha) * a[c];
                    }
                }
                a[3] *= 1.0 - alpha;
                t_local *= 1.0 - alpha;
            }
        }
    });
}

/// Ray casting baselines (unshaded and Blinn–Phong) over the occupied slab range, step `d`.
pub fn raycast(plan: &FramePlan, vol: &CpuVolume<'_>, tf: &TfTable, acc: &mut [[f64; 4]]) {
    let (Some(first), Some(last)) = (plan.steps.first(), plan.steps.last()) else {
        return;
    };
    let (k0, k1) = (first.q, last.q);
    let w = plan.width as usize;
    let phong = plan.method == Method::RaycastPhong;
    let ka = plan.ambient;
    let [kd, ks, shin] = plan.phong;
    let [u, wv, v] = plan.basis;
    acc.par_chunks_mut(w).enumerate().for_each(|(py, row)| {
        for (px, a) in row.iter_mut().enumerate() {
            for k in k0..=k1 {
                if a[3] < plan.eps_t {
                    break;
                }
                let z = plan.plane_z(k);
                let pp = plan.ray_pp(px as u32, py as u32, z);
                let p = plan.index_pos(pp[0], pp[1], z);
                let Some(sv) = sample(plan, vol, p) else {
                    continue;
                };
                let e = tf.sample(sv);
                let alpha = opacity(e[3] * plan.d);
                if alpha <= 0.0 {
                    continue;
                }
                let mut col = [e[0] * alpha, e[1] * alpha, e[2] * alpha];
                if phong {
                    match &plan.light {
                        None => col = col.map(|c| c * ka),
                        Some(l) => {
                            // Central differences in index space → world gradient → view space.
                            let gi: [f64; 3] = std::array::from_fn(|ax| {
                                let (mut hi, mut lo) = (p, p);
                                hi[ax] += 1.0;
                                lo[ax] -= 1.0;
                                0.5 * (vol.trilinear(hi) - vol.trilinear(lo))
                                    * plan.idx_per_world[ax]
                            });
                            let dot3 =
                                |x: [f64; 3], y: [f64; 3]| x[0] * y[0] + x[1] * y[1] + x[2] * y[2];
                            let gv = [dot3(gi, u), dot3(gi, wv), dot3(gi, v)];
                            let gl = dot3(gv, gv).sqrt();
                            let (diff, spec) = if gl < 1e-6 {
                                (1.0, 0.0)
                            } else {
                                let nrm = gv.map(|c| -c / gl);
                                let ld = l.dir;
                                let h = [ld[0], ld[1], ld[2] + 1.0];
                                let hl = dot3(h, h).sqrt().max(1e-12);
                                let ndh = (dot3(nrm, h) / hl).abs();
                                (dot3(nrm, ld).abs(), ks * ndh.powf(shin))
                            };
                            for (cc, r) in col.iter_mut().zip(l.radiance) {
                                let shade = ka + (1.0 - ka) * kd * diff * r;
                                *cc = *cc * shade + alpha * spec * r;
                            }
                        }
                    }
                }
                for c in 0..3 {
                    a[c] += a[3] * col[c];
                }
                a[3] *= 1.0 - alpha;
            }
        }
    });
}

/// `C + T·background`, alpha = 1 − T, f32 RGBA (the GPU's read-back accumulator goes through
/// this too).
pub fn finalize(plan: &FramePlan, acc: &[[f64; 4]]) -> Vec<f32> {
    acc.iter()
        .flat_map(|a| plan.finalize_pixel([a[0], a[1], a[2]], a[3]))
        .collect()
}

/// Renders a whole frame on the CPU; returns linear RGBA.
pub fn render(
    plan: &FramePlan,
    vol: &CpuVolume<'_>,
    tf: &TfTable,
    pi: Option<&PreintegrationTable>,
) -> Vec<f32> {
    render_with_light(plan, vol, tf, pi).0
}

/// [`render`], also returning the last light buffer `L_q` (None without light).
pub fn render_with_light(
    plan: &FramePlan,
    vol: &CpuVolume<'_>,
    tf: &TfTable,
    pi: Option<&PreintegrationTable>,
) -> (Vec<f32>, Option<Vec<f64>>) {
    let pixels = plan.width as usize * plan.height as usize;
    let mut acc = vec![[0.0, 0.0, 0.0, 1.0]; pixels];
    if !plan.method.is_slice_based() {
        raycast(plan, vol, tf, &mut acc);
        return (finalize(plan, &acc), None);
    }
    let cells = plan.grid.cells();
    let mut jobs = plan.eye_jobs.iter().peekable();
    let mut prev_out: Option<Vec<f64>> = None; // L'_{previous step}
    let mut prev_l: Option<Vec<f64>> = None; // L_q of the previous step
    for (s, step) in plan.steps.iter().enumerate() {
        if plan.light.is_none() {
            while let Some(job) = jobs.next_if(|j| j.ready == s) {
                eye_composite(plan, vol, tf, pi, job.q, None, None, &mut acc);
            }
            continue;
        }
        let l_q = match (&prev_out, step.first) {
            (Some(src), false) => light_propagate(&plan.grid, src, step.offset, step.passes),
            _ => vec![1.0; cells],
        };
        // The light buffers of this step and the one before are at hand.
        while let Some(job) = jobs.next_if(|j| j.ready == s) {
            let buffer = |i: usize| {
                if i == s {
                    Some(&l_q[..])
                } else {
                    prev_l.as_deref()
                }
            };
            let next = job.next.and_then(buffer);
            eye_composite(plan, vol, tf, pi, job.q, buffer(job.light), next, &mut acc);
        }
        // An unoccupied slab has τ = 0 everywhere (conservative occupancy): t = 1 exactly.
        prev_out = Some(if step.occupied {
            light_attenuate(plan, vol, tf, pi, step.q, &l_q)
        } else {
            l_q.clone()
        });
        prev_l = Some(l_q);
    }
    (finalize(plan, &acc), prev_l)
}
