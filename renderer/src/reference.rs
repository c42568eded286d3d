//! The reference path: the model of ILLUMINATION.md in f64, written to be obviously right, not
//! fast. One function per GPU stage with the same name (`light_propagate` and `light_attenuate` ↔
//! `shaders/light_propagate.wgsl`, `eye_composite` ↔ `shaders/eye_composite.wgsl`, `raycast` ↔
//! `shaders/raycast.wgsl`), rayon across rows. It executes the same [`FramePlan`] as the GPU path
//! and the production CPU path ([`crate::cpu`]); both are held to it in the tests. Users never run
//! it: it is [`crate::BackendKind::Reference`], for tests and studies.
//!
//! Light buffers hold `plan.channels` values per cell (1 scalar, 3 RGB), each light its own;
//! a frame with lights from both hemispheres renders its two passes and adds their colour.

use crate::plan::{FramePlan, Gather, Grid, LightPlan, Pass};
use crate::preintegration::PreintegrationTable;
use crate::scene::{Fidelity, Method};
use crate::tf_table::{TfTable, opacity};
use glam::DVec3;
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
    pub fn trilinear(&self, p: DVec3) -> f64 {
        let f0 = p.floor();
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
fn sample(plan: &FramePlan, vol: &CpuVolume<'_>, p: DVec3) -> Option<f64> {
    plan.inside(p).then(|| vol.trilinear(p))
}

/// Light buffer read at continuous cell coordinate `(gx, gy)` (cell centres at integers),
/// bilinear, 1 outside the buffer; `ch` values per cell (1: scalar, replicated to RGB).
#[inline]
fn light_read(grid: &Grid, ch: usize, buf: &[f64], gx: f64, gy: f64) -> [f64; 3] {
    let (x0, y0) = (gx.floor(), gy.floor());
    let (fx, fy) = (gx - x0, gy - y0);
    let at = |x: f64, y: f64, c: usize| -> f64 {
        if x < 0.0 || y < 0.0 || x >= f64::from(grid.nx) || y >= f64::from(grid.ny) {
            1.0
        } else {
            buf[(y as usize * grid.nx as usize + x as usize) * ch + c.min(ch - 1)]
        }
    };
    std::array::from_fn(|c| {
        let top = at(x0, y0, c) + fx * (at(x0 + 1.0, y0, c) - at(x0, y0, c));
        let bot = at(x0, y0 + 1.0, c) + fx * (at(x0 + 1.0, y0 + 1.0, c) - at(x0, y0 + 1.0, c));
        top + fy * (bot - top)
    })
}

/// Continuous cell coordinate of plane-pixel point `pp` on light plane `q` of light `l`.
#[inline]
fn grid_coord(l: &LightPlan, q: u32, pp: [f64; 2]) -> [f64; 2] {
    l.grid_coord(pp, l.frac(q))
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
/// with `passes` 1-2-1 passes (separable), reads outside the buffer = 1; each of the `ch`
/// channels on its own.
pub fn light_propagate(grid: &Grid, ch: usize, src: &[f64], gather: Gather) -> Vec<f64> {
    let (nx, ny) = (grid.nx as i64, grid.ny as i64);
    let w = binomial(gather.passes);
    let p = i64::from(gather.passes);
    let offset = gather.offset;
    let read = |x: i64, y: i64, c: usize| -> f64 {
        if x < 0 || y < 0 || x >= nx || y >= ny {
            1.0
        } else {
            src[(y * nx + x) as usize * ch + c]
        }
    };
    // Pass along x (rows shifted by offset.y are read in the second pass).
    let row_len = nx as usize * ch;
    let mut tmp = vec![0.0; row_len * ny as usize];
    tmp.par_chunks_mut(row_len)
        .enumerate()
        .for_each(|(y, row)| {
            for (i, out) in row.iter_mut().enumerate() {
                let (x, c) = ((i / ch) as i64, i % ch);
                let sx = x + i64::from(offset[0]);
                *out = (-p..=p)
                    .map(|j| w[(j + p) as usize] * read(sx + j, y as i64, c))
                    .sum();
            }
        });
    let read_t = |x: i64, y: i64, c: usize| -> f64 {
        if y < 0 || y >= ny {
            1.0
        } else {
            tmp[(y * nx + x) as usize * ch + c]
        }
    };
    let mut out = vec![0.0; row_len * ny as usize];
    out.par_chunks_mut(row_len)
        .enumerate()
        .for_each(|(y, row)| {
            let sy = y as i64 + i64::from(offset[1]);
            for (i, o) in row.iter_mut().enumerate() {
                let (x, c) = ((i / ch) as i64, i % ch);
                *o = (-p..=p)
                    .map(|j| w[(j + p) as usize] * read_t(x, sy + j, c))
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
    pass: &Pass,
    vol: &CpuVolume<'_>,
    q: u32,
    count: usize,
    pp_at: impl Fn(usize, f64) -> [f64; 2],
    out: &mut [Option<f64>; 20],
) {
    let z0 = pass.plane_z(q);
    let dz = pass.travel_sign() * plan.d / f64::from(plan.n_sub + 1);
    for (i, o) in out.iter_mut().enumerate().take(count) {
        let z = z0 + dz * i as f64;
        let pp = pp_at(i, z);
        *o = sample(plan, vol, plan.view.index_pos(pp[0], pp[1], z));
    }
}

/// The scalars of segment `i` as the tables take them: `(s_f, s_b)` with `s_f` the end nearer
/// the viewer (`s_b = s_f` without pre-integration), or `None` outside the box.
#[inline]
fn segment_ends(pass: &Pass, s: &[Option<f64>; 20], i: usize) -> Option<(f64, f64)> {
    let a = s[i]?;
    let b = s[i + 1].unwrap_or(a);
    Some(if pass.front_to_back { (a, b) } else { (b, a) })
}

/// What classifies the segments of a pass's slabs: the plan, the pass (its direction orders a
/// pre-integrated segment's ends), the TF and, for the pre-integrated methods, their table.
#[derive(Clone, Copy)]
struct Segments<'a> {
    plan: &'a FramePlan,
    pass: &'a Pass,
    tf: &'a TfTable,
    pi: Option<&'a PreintegrationTable>,
}

impl Segments<'_> {
    /// Colour (premultiplied, RGB) and optical depth of segment `i` of a slab from its lattice
    /// scalars.
    #[inline]
    fn colour_depth(&self, s: &[Option<f64>; 20], i: usize) -> ([f64; 3], f64) {
        let delta = self.plan.d / f64::from(self.plan.n_sub + 1);
        match self.pi {
            None => match s[i] {
                None => ([0.0; 3], 0.0),
                Some(v) => {
                    let e = self.tf.sample(v);
                    let a = opacity(e[3] * delta);
                    ([e[0] * a, e[1] * a, e[2] * a], e[3] * delta)
                }
            },
            Some(t) => match segment_ends(self.pass, s, i) {
                None => ([0.0; 3], 0.0),
                Some((sf, sb)) => {
                    let e = t.lookup(sf, sb);
                    ([e[0], e[1], e[2]], e[3])
                }
            },
        }
    }

    /// The light's optical depth per channel over segment `i`: the eye's own unless the TF
    /// gives the light an extinction of its own (chromatic or scaled).
    #[inline]
    fn light_depth(&self, s: &[Option<f64>; 20], i: usize) -> [f64; 3] {
        if !self.plan.light_extinction {
            return [self.colour_depth(s, i).1; 3];
        }
        let delta = self.plan.d / f64::from(self.plan.n_sub + 1);
        match self.pi {
            None => s[i].map_or([0.0; 3], |v| self.tf.sample_light(v).map(|t| t * delta)),
            Some(t) => {
                segment_ends(self.pass, s, i).map_or([0.0; 3], |(sf, sb)| t.lookup_light(sf, sb))
            }
        }
    }
}

/// `L'_q = L_q · t_q`: the slab's light transmittance along light `l`'s oblique path, per cell
/// and channel.
fn light_attenuate(
    segments: &Segments<'_>,
    l: &LightPlan,
    vol: &CpuVolume<'_>,
    q: u32,
    light_in: &[f64],
) -> Vec<f64> {
    let Segments { plan, pass, pi, .. } = *segments;
    let g = l.grid;
    let ch = plan.channels;
    let f = l.frac(q);
    let n1 = f64::from(plan.n_sub + 1);
    let count = plan.n_sub as usize + 1 + usize::from(pi.is_some());
    let mut out = vec![0.0; g.cells() * ch];
    out.par_chunks_mut(g.nx as usize * ch)
        .enumerate()
        .for_each(|(my, row)| {
            let mut s = [None; 20];
            for (mx, o) in row.chunks_mut(ch).enumerate() {
                let (cx, cy) = (mx as f64 + 0.5 - f[0], my as f64 + 0.5 - f[1]);
                slab_scalars(
                    plan,
                    pass,
                    vol,
                    q,
                    count,
                    |i, _| {
                        let u = i as f64 / n1;
                        l.cell_pp([cx - l.delta[0] * u, cy - l.delta[1] * u])
                    },
                    &mut s,
                );
                let mut od = [0.0f64; 3];
                for i in 0..=plan.n_sub as usize {
                    let d = segments.light_depth(&s, i);
                    for c in 0..3 {
                        od[c] += d[c];
                    }
                }
                let cell = (my * g.nx as usize + mx) * ch;
                for (c, v) in o.iter_mut().enumerate() {
                    *v = light_in[cell + c] * (-od[c] * l.path_scale).exp();
                }
            }
        });
    out
}

/// The light buffers an eye composite reads, per light of the pass: `L_q`, and `L_{q+1}` in
/// paper-mode SCS.
pub type EyeLight<'a> = (&'a [f64], Option<&'a [f64]>);

/// Shades and composites the eye samples of slab `q` into the accumulator (`[C.rgb, T]` per
/// pixel): `S = k_a + (1 − k_a)·Σ_l L_seg,l·I_l` over the pass's lights (`lights` empty: ambient
/// only); a pass without the ambient term adds its lights' share alone.
fn eye_composite(
    segments: &Segments<'_>,
    vol: &CpuVolume<'_>,
    q: u32,
    lights: &[EyeLight<'_>],
    acc: &mut [[f64; 4]],
) {
    let Segments { plan, pass, pi, .. } = *segments;
    let w = plan.view.width as usize;
    let n = plan.n_sub as usize;
    let ch = plan.channels.max(1);
    let count = n + 1 + usize::from(pi.is_some());
    let paper = plan.fidelity == Fidelity::Paper;
    let kd = 1.0 - plan.ambient;
    let ka = if pass.ambient { plan.ambient } else { 0.0 };
    let ftb = pass.front_to_back;
    acc.par_chunks_mut(w).enumerate().for_each(|(py, row)| {
        let mut s = [None; 20];
        for (px, a) in row.iter_mut().enumerate() {
            if ftb && a[3] < plan.eps_t {
                continue;
            }
            slab_scalars(
                plan,
                pass,
                vol,
                q,
                count,
                |_, z| plan.ray_pp(px as u32, py as u32, z),
                &mut s,
            );
            let mut t_local = 1.0;
            let z0 = pass.plane_z(q);
            let dz = pass.travel_sign() * plan.d / (n + 1) as f64;
            for i in 0..=n {
                let (col, od) = segments.colour_depth(&s, i);
                let alpha = opacity(od);
                let mut shade = [ka; 3];
                let pp = plan.ray_pp(px as u32, py as u32, z0 + dz * i as f64);
                for (l, &(lbuf, next)) in pass.lights.iter().zip(lights) {
                    let gc = grid_coord(l, q, pp);
                    let lk = light_read(&l.grid, ch, lbuf, gc[0], gc[1]);
                    for c in 0..3 {
                        let lseg = match (paper, next) {
                            (true, Some(nb)) => {
                                let g1 = grid_coord(l, q + 1, pp);
                                let l1 = light_read(&l.grid, ch, nb, g1[0], g1[1]);
                                let u = i as f64 / (n + 1) as f64;
                                lk[c] + u * (l1[c] - lk[c])
                            }
                            (true, None) => lk[c],
                            (false, _) => lk[c] * t_local * (1.0 - 0.5 * alpha),
                        };
                        shade[c] += kd * lseg * l.radiance[c];
                    }
                }
                if ftb {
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

/// Ray casting baselines (unshaded and Blinn–Phong with every light) over the occupied slab
/// range, step `d`.
pub fn raycast(plan: &FramePlan, vol: &CpuVolume<'_>, tf: &TfTable, acc: &mut [[f64; 4]]) {
    let pass = plan.first_pass();
    let (Some(first), Some(last)) = (pass.steps.first(), pass.steps.last()) else {
        return;
    };
    let (k0, k1) = (first.q, last.q);
    let w = plan.view.width as usize;
    let phong = plan.method == Method::RaycastPhong;
    let ka = plan.ambient;
    let [kd, ks, shin] = plan.phong;
    let [u, wv, v] = plan.view.basis;
    acc.par_chunks_mut(w).enumerate().for_each(|(py, row)| {
        for (px, a) in row.iter_mut().enumerate() {
            for k in k0..=k1 {
                if a[3] < plan.eps_t {
                    break;
                }
                let z = pass.plane_z(k);
                let pp = plan.ray_pp(px as u32, py as u32, z);
                let p = plan.view.index_pos(pp[0], pp[1], z);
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
                    if pass.lights.is_empty() {
                        col = col.map(|c| c * ka);
                    } else {
                        // Central differences in index space → world gradient → view space.
                        let gi = DVec3::from_array(std::array::from_fn(|ax| {
                            let (mut hi, mut lo) = (p, p);
                            hi[ax] += 1.0;
                            lo[ax] -= 1.0;
                            0.5 * (vol.trilinear(hi) - vol.trilinear(lo))
                                * plan.view.idx_per_world[ax]
                        }));
                        let gv = DVec3::new(gi.dot(u), gi.dot(wv), gi.dot(v));
                        let gl = gv.length();
                        let mut diffuse = [0.0f64; 3];
                        let mut specular = [0.0f64; 3];
                        for l in &pass.lights {
                            let (diff, spec) = if gl < 1e-6 {
                                (1.0, 0.0)
                            } else {
                                let nrm = -gv / gl;
                                let h = l.dir + DVec3::Z;
                                let hl = h.length().max(1e-12);
                                let ndh = (nrm.dot(h) / hl).abs();
                                (nrm.dot(l.dir).abs(), ks * ndh.powf(shin))
                            };
                            for c in 0..3 {
                                diffuse[c] += diff * l.radiance[c];
                                specular[c] += spec * l.radiance[c];
                            }
                        }
                        for c in 0..3 {
                            let shade = ka + (1.0 - ka) * kd * diffuse[c];
                            col[c] = col[c] * shade + alpha * specular[c];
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

/// One slicing pass into `acc`; returns the last light buffer `L_q` of each of its lights.
fn render_pass(
    plan: &FramePlan,
    pass: &Pass,
    vol: &CpuVolume<'_>,
    tf: &TfTable,
    pi: Option<&PreintegrationTable>,
    acc: &mut [[f64; 4]],
) -> Vec<Vec<f64>> {
    let segments = Segments { plan, pass, tf, pi };
    let mut jobs = pass.eye_jobs.iter().peekable();
    if !pass.has_light() {
        for s in 0..pass.steps.len() {
            while let Some(job) = jobs.next_if(|j| j.ready == s) {
                eye_composite(&segments, vol, job.q, &[], acc);
            }
        }
        return Vec::new();
    }
    let ch = plan.channels;
    let nl = pass.lights.len();
    let mut prev_out: Vec<Vec<f64>> = Vec::new(); // L'_{previous step}, per light
    let mut prev_l: Vec<Vec<f64>> = Vec::new(); // L_q of the previous step, per light
    for (s, step) in pass.steps.iter().enumerate() {
        let l_q: Vec<Vec<f64>> = (0..nl)
            .map(|li| {
                let l = &pass.lights[li];
                match (prev_out.get(li), step.first) {
                    (Some(src), false) => light_propagate(&l.grid, ch, src, step.gather[li]),
                    _ => vec![1.0; l.grid.cells() * ch],
                }
            })
            .collect();
        // The light buffers of this step and the one before are at hand.
        while let Some(job) = jobs.next_if(|j| j.ready == s) {
            let buffer = |i: usize, li: usize| -> Option<&[f64]> {
                if i == s {
                    Some(&l_q[li][..])
                } else {
                    prev_l.get(li).map(Vec::as_slice)
                }
            };
            let lights: Vec<EyeLight<'_>> = (0..nl)
                .filter_map(|li| {
                    let front = buffer(job.light, li)?;
                    Some((front, job.next.and_then(|n| buffer(n, li))))
                })
                .collect();
            eye_composite(&segments, vol, job.q, &lights, acc);
        }
        // An unoccupied slab has τ = 0 everywhere (conservative occupancy): t = 1 exactly.
        prev_out = (0..nl)
            .map(|li| {
                if step.occupied {
                    light_attenuate(&segments, &pass.lights[li], vol, step.q, &l_q[li])
                } else {
                    l_q[li].clone()
                }
            })
            .collect();
        prev_l = l_q;
    }
    prev_l
}

/// [`render`], also returning the last light buffer `L_q` of every light (pass by pass; empty
/// without light).
pub fn render_with_light(
    plan: &FramePlan,
    vol: &CpuVolume<'_>,
    tf: &TfTable,
    pi: Option<&PreintegrationTable>,
) -> (Vec<f32>, Vec<Vec<f64>>) {
    let pixels = plan.view.width as usize * plan.view.height as usize;
    let mut acc = vec![[0.0, 0.0, 0.0, 1.0]; pixels];
    if !plan.method.is_slice_based() {
        raycast(plan, vol, tf, &mut acc);
        return (finalize(plan, &acc), Vec::new());
    }
    let mut lights = Vec::new();
    for (i, pass) in plan.passes.iter().enumerate() {
        if i == 0 {
            lights.extend(render_pass(plan, pass, vol, tf, pi, &mut acc));
            continue;
        }
        // A later pass adds its lights' colour; the transmittance is the first pass's.
        let mut more = vec![[0.0, 0.0, 0.0, 1.0]; pixels];
        lights.extend(render_pass(plan, pass, vol, tf, pi, &mut more));
        for (a, m) in acc.iter_mut().zip(&more) {
            for c in 0..3 {
                a[c] += m[c];
            }
        }
    }
    (finalize(plan, &acc), lights)
}
