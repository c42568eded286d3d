//! The frame plan: everything about a frame that does not depend on the backend — camera and
//! volume mapping, the slice lattice and slicing order, the light (clamp, shear, kernel passes),
//! the light-buffer grid with its margin, and the list of slab steps after empty-space skipping.
//! Both paths execute the same plan, so they differ only in arithmetic (f64 vs f32).
//!
//! Coordinates:
//! - *index space*: voxel `i` at `i` (cell-centred); the volume spans `[−0.5, n − 0.5]`.
//! - *world*: voxel units (smallest spacing = 1) centred on the volume.
//! - *view*: `x` right, `y` up, `z` towards the viewer; slices are planes `z = const`.
//! - *plane pixel space* `pp`: pixel `(i, j)` of the viewport has its centre at `(i + ½, j + ½)`
//!   on the focal plane, `y` down; on another plane a perspective ray is at `W/2 + (pp − W/2)·scale(z)`.

use crate::RenderError;
use crate::scene::{Fidelity, Method, Projection, Scene};
use crate::tf_table::TfTable;
use multiversion::multiversion;
use protocol::{Volume, Voxels};
use rayon::prelude::*;

/// Edge of an occupancy brick in voxels.
pub const BRICK: u32 = 8;
/// Largest light grid (cells) a frame may allocate.
pub const MAX_LIGHT_GRID_CELLS: u64 = 1 << 26;
/// Largest number of light slices a frame may walk.
pub const MAX_SLICES: u32 = 1 << 17;
/// Per-axis variance of one 1-2-1 binomial pass (px²).
pub const PASS_VARIANCE: f64 = 0.5;
/// How far (index units) outside the cropped box a sample still counts as inside. In an
/// axis-aligned view whole rows of samples lie exactly on a box face (the first light plane
/// passes through the front face); without a tolerance the rounding of each path's position
/// arithmetic, not the geometry, decides which of them are in.
pub const BOX_TOLERANCE: f64 = 1e-3;

/// The light as the frame uses it.
#[derive(Debug, Clone, PartialEq)]
pub struct LightPlan {
    /// Unit direction towards the light in view space after the θ_max clamp.
    pub dir: [f64; 3],
    pub clamped: bool,
    /// Angle between the light and the view axis after the clamp (degrees).
    pub angle_deg: f64,
    /// Light colour × intensity × phase factor.
    pub radiance: [f64; 3],
    /// Shift per slab in plane pixels (`d·(l_x, −l_y)/|l_z|/pixel`).
    pub delta: [f64; 2],
    /// Multiplier of the slab path length for light attenuation: `1/|l_z|` (default) or 1 (paper).
    pub path_scale: f64,
    /// Kernel variance per slab (px², per axis): `d·σ₁²`.
    pub var_per_slab: f64,
}

impl LightPlan {
    /// Cumulative integer shear at travel plane `q`.
    pub fn shift(&self, q: u32) -> [i32; 2] {
        [
            (f64::from(q) * self.delta[0]).round() as i32,
            (f64::from(q) * self.delta[1]).round() as i32,
        ]
    }
    /// `q·δ − round(q·δ)`: the fractional shear applied only when reading `L_q`.
    pub fn frac(&self, q: u32) -> [f64; 2] {
        let s = self.shift(q);
        [
            f64::from(q) * self.delta[0] - f64::from(s[0]),
            f64::from(q) * self.delta[1] - f64::from(s[1]),
        ]
    }
    /// Cumulative 1-2-1 passes after `q` slabs: `round(q·d·σ₁²/0.5)` (error diffusion: the
    /// accumulated variance stays within 0.25 px² of `q·d·σ₁²`).
    pub fn passes(&self, q: u32) -> u32 {
        (f64::from(q) * self.var_per_slab / PASS_VARIANCE + 0.5).floor() as u32
    }
}

/// The light buffer grid in plane pixel space: cell `m` has centre `x0 + m + ½ − frac_q`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Grid {
    pub x0: i32,
    pub y0: i32,
    pub nx: u32,
    pub ny: u32,
}

impl Grid {
    pub fn cells(&self) -> usize {
        self.nx as usize * self.ny as usize
    }
}

/// A rectangle of a viewport's pixels: columns `x .. x + width`, rows `y .. y + height` (row 0
/// at the top). [`crate::Renderer::render_region`] renders one, so that a long frame (the
/// server's audit reference) can be rendered in pieces between other frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Region {
    pub x: u32,
    pub y: u32,
    pub width: u32,
    pub height: u32,
}

impl Region {
    /// The whole `width × height` viewport.
    pub fn whole(width: u32, height: u32) -> Region {
        Region {
            x: 0,
            y: 0,
            width,
            height,
        }
    }

    /// Rows `y .. y + height` of a viewport `width` wide.
    pub fn rows(width: u32, y: u32, height: u32) -> Region {
        Region {
            x: 0,
            y,
            width,
            height,
        }
    }

    pub fn pixels(&self) -> u64 {
        u64::from(self.width) * u64::from(self.height)
    }

    /// Refuses a region that is empty or leaves the `wd × ht` viewport, or that is a part of a
    /// perspective frame.
    fn check(&self, wd: u32, ht: u32, perspective: bool) -> Result<(), RenderError> {
        let invalid = |message: String| RenderError::InvalidScene {
            field: "region".into(),
            message,
        };
        let fits =
            |o: u32, len: u32, max: u32| len >= 1 && o.checked_add(len).is_some_and(|e| e <= max);
        if !(fits(self.x, self.width, wd) && fits(self.y, self.height, ht)) {
            return Err(invalid(format!(
                "{}x{} at ({}, {}) is empty or leaves the {wd}x{ht} viewport",
                self.width, self.height, self.x, self.y
            )));
        }
        if perspective && *self != Region::whole(wd, ht) {
            return Err(invalid(
                "a part of the viewport needs an orthographic camera".into(),
            ));
        }
        Ok(())
    }
}

/// One step of the slab loop, in light-travel order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// Travel index of the slab (light plane `q` is where the light enters it).
    pub q: u32,
    /// Whether the slab holds tissue (eye samples are taken only then).
    pub occupied: bool,
    /// Integer gather offset from the previous step's outgoing light to this step's `L_q`.
    pub offset: [i32; 2],
    /// 1-2-1 passes from the previous step's outgoing light to `L_q`.
    pub passes: u32,
    /// Whether `L_q` is the initial all-ones buffer (first step).
    pub first: bool,
}

/// One eye composite: the eye samples of slab `q`, lit by the light buffer `L_q` that step
/// `light` produces and, in paper-mode SCS, by `L_{q+1}` from step `next`. Every backend runs
/// the jobs in order, each once the light part of step `ready` is done (the GPU one dispatch
/// later, so that no dispatch reads what it writes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EyeJob {
    pub q: u32,
    pub light: usize,
    pub next: Option<usize>,
    pub ready: usize,
}

/// Everything every backend needs to render a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FramePlan {
    pub method: Method,
    pub fidelity: Fidelity,
    pub width: u32,
    pub height: u32,
    pub perspective: bool,
    /// Perspective: camera distance from the focal plane (voxel units).
    pub cam_dist: f64,
    /// Pixel size on the focal plane (voxel units).
    pub pixel: f64,
    /// Index-space position `o + ppx·ax + ppy·ay + z·az` of a focal-plane point.
    pub idx_o: [f64; 3],
    pub idx_ax: [f64; 3],
    pub idx_ay: [f64; 3],
    pub idx_az: [f64; 3],
    /// Cropped box in index space, widened by [`BOX_TOLERANCE`]: a sample at `p` is inside
    /// when `box_lo ≤ p ≤ box_hi` on every axis ([`FramePlan::inside`]).
    pub box_lo: [f64; 3],
    pub box_hi: [f64; 3],
    /// Index-space step per world unit along each axis (for gradients).
    pub idx_per_world: [f64; 3],
    /// World-space view basis (right, up, towards viewer).
    pub basis: [[f64; 3]; 3],
    pub dims: [u32; 3],
    pub z_front: f64,
    pub d: f64,
    /// Light slabs over the whole cropped box.
    pub n_slabs: u32,
    /// Tissue subsamples per slab (0 for ICS / PI-ICS / ray casting).
    pub n_sub: u32,
    /// Front to back (light on the viewer's side or no light) or back to front.
    pub front_to_back: bool,
    pub light: Option<LightPlan>,
    pub grid: Grid,
    pub steps: Vec<Step>,
    /// Paper-mode SCS: each sub-sample's light is lerped between `L_q` and `L_{q+1}`, so the
    /// eye of slab `q` waits for the next light step, and the slab after each occupied one is
    /// stepped too.
    pub need_next: bool,
    /// The eye composites of the slice-based methods, in travel order (none for ray casting).
    pub eye_jobs: Vec<EyeJob>,
    /// Per-brick occupancy under the TF (the CPU path skips samples in empty bricks).
    pub occupancy: Occupancy,
    pub ambient: f64,
    pub eps_t: f64,
    pub background: [f64; 3],
    /// Blinn–Phong (raycast-phong): diffuse, specular, shininess.
    pub phong: [f64; 3],
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn normalize(a: [f64; 3]) -> [f64; 3] {
    let l = dot(a, a).sqrt();
    [a[0] / l, a[1] / l, a[2] / l]
}

impl FramePlan {
    /// Depth of light plane `q` (travel order) in view space.
    pub fn plane_z(&self, q: u32) -> f64 {
        let k = if self.front_to_back {
            f64::from(q)
        } else {
            f64::from(self.n_slabs) - f64::from(q)
        };
        self.z_front - k * self.d
    }
    /// `−1` front to back (deeper along the travel), `+1` back to front.
    pub fn travel_sign(&self) -> f64 {
        if self.front_to_back { -1.0 } else { 1.0 }
    }
    /// Perspective scale of plane pixel coordinates at depth `z` (1 orthographic).
    pub fn scale(&self, z: f64) -> f64 {
        if self.perspective {
            (self.cam_dist - z) / self.cam_dist
        } else {
            1.0
        }
    }
    /// Index-space position of plane-pixel point `(ppx, ppy)` on plane `z`.
    #[inline]
    pub fn index_pos(&self, ppx: f64, ppy: f64, z: f64) -> [f64; 3] {
        std::array::from_fn(|a| {
            self.idx_o[a] + ppx * self.idx_ax[a] + ppy * self.idx_ay[a] + z * self.idx_az[a]
        })
    }
    /// Where the ray of pixel centre `(px + ½, py + ½)` meets plane `z`, in plane pixels.
    #[inline]
    pub fn ray_pp(&self, px: u32, py: u32, z: f64) -> [f64; 2] {
        let s = self.scale(z);
        let (hw, hh) = (f64::from(self.width) * 0.5, f64::from(self.height) * 0.5);
        [
            hw + (f64::from(px) + 0.5 - hw) * s,
            hh + (f64::from(py) + 0.5 - hh) * s,
        ]
    }
    /// The output pixel of accumulator `[C, T]`: `C + T·background`, alpha = 1 − T.
    #[inline]
    pub fn finalize_pixel(&self, c: [f64; 3], t: f64) -> [f32; 4] {
        let bg = self.background;
        [
            (c[0] + t * bg[0]) as f32,
            (c[1] + t * bg[1]) as f32,
            (c[2] + t * bg[2]) as f32,
            (1.0 - t) as f32,
        ]
    }
    /// Whether a sample at index-space `p` is inside the cropped box (opacity 0 outside).
    #[inline]
    pub fn inside(&self, p: [f64; 3]) -> bool {
        (0..3).all(|a| p[a] >= self.box_lo[a] && p[a] <= self.box_hi[a])
    }
    /// Steps that take eye samples.
    pub fn occupied_steps(&self) -> u32 {
        self.steps.iter().filter(|s| s.occupied).count() as u32
    }

    /// Builds the plan for one volume and scene.
    pub fn new(volume: &Volume, scene: &Scene, tf: &TfTable) -> Result<FramePlan, RenderError> {
        FramePlan::new_region(volume, scene, tf, None)
    }

    /// The plan of `region` of the scene's viewport (the whole viewport for `None`): the same
    /// slices, light and lattice as the whole frame, only the pixels of the region. Its light
    /// grid covers the region plus the same margin as a whole frame's, so the region's pixels
    /// equal the whole frame's there (tested: max ≤ 1/255 on 8-bit sRGB, measured 0 on every
    /// method and light side; only the kernel tail beyond the margin could differ). A region smaller than the viewport needs an orthographic camera (a
    /// perspective frame's rays fan out from the viewport's centre).
    pub fn new_region(
        volume: &Volume,
        scene: &Scene,
        tf: &TfTable,
        region: Option<Region>,
    ) -> Result<FramePlan, RenderError> {
        scene.validate()?;
        volume
            .validate()
            .map_err(|e| RenderError::InvalidVolume(e.to_string()))?;
        let dims = volume.dims;
        let sp = volume.spacing.map(f64::from);
        let smin = sp[0].min(sp[1]).min(sp[2]);
        let n = dims.map(f64::from);
        // world = (idx − (n−1)/2)·s/smin
        let world_per_idx: [f64; 3] = std::array::from_fn(|a| sp[a] / smin);
        let idx_per_world: [f64; 3] = std::array::from_fn(|a| smin / sp[a]);
        let half: [f64; 3] = std::array::from_fn(|a| 0.5 * n[a] * world_per_idx[a]);
        let radius = dot(half, half).sqrt();

        let cam = &scene.camera;
        let (az, el) = (
            f64::from(cam.azimuth_deg).to_radians(),
            f64::from(cam.elevation_deg).to_radians(),
        );
        let v = [az.sin() * el.cos(), el.sin(), az.cos() * el.cos()];
        let u = normalize(cross([0.0, 1.0, 0.0], v));
        let w = cross(v, u);
        let (wd, ht) = (scene.viewport.width, scene.viewport.height);
        let short = f64::from(wd.min(ht));
        let perspective = cam.projection == Projection::Perspective;
        let cam_dist = f64::from(cam.distance) * radius;
        let pixel = if perspective {
            2.0 * cam_dist * (f64::from(cam.fov_deg).to_radians() * 0.5).tan()
                / (short * f64::from(cam.zoom))
        } else {
            2.0 * radius / (short * f64::from(cam.zoom))
        };
        // Focal-plane point (ppx, ppy) → world: ((ppx − W/2)·u − (ppy − H/2)·w)·pixel + z·v.
        let (hw, hh) = (f64::from(wd) * 0.5, f64::from(ht) * 0.5);
        let to_idx =
            |world: [f64; 3]| -> [f64; 3] { std::array::from_fn(|a| world[a] * idx_per_world[a]) };
        let ax = to_idx(u.map(|c| c * pixel));
        let ay = to_idx(w.map(|c| -c * pixel));
        let azv = to_idx(v);
        let o0 = to_idx(std::array::from_fn(|a| (-hw * u[a] + hh * w[a]) * pixel));
        let region = region.unwrap_or(Region::whole(wd, ht));
        region.check(wd, ht, perspective)?;
        // The region's pixel (0, 0) is the viewport's (region.x, region.y).
        let (rx, ry) = (f64::from(region.x), f64::from(region.y));
        let idx_o: [f64; 3] =
            std::array::from_fn(|a| o0[a] + 0.5 * (n[a] - 1.0) + rx * ax[a] + ry * ay[a]);

        let box_lo: [f64; 3] = std::array::from_fn(|a| -0.5 + f64::from(scene.crop.min[a]) * n[a]);
        let box_hi: [f64; 3] = std::array::from_fn(|a| -0.5 + f64::from(scene.crop.max[a]) * n[a]);
        let idx_to_world = |p: [f64; 3]| -> [f64; 3] {
            std::array::from_fn(|a| (p[a] - 0.5 * (n[a] - 1.0)) * world_per_idx[a])
        };
        let corners = |lo: [f64; 3], hi: [f64; 3]| -> [[f64; 3]; 8] {
            std::array::from_fn(|c| {
                idx_to_world([
                    if c & 1 == 0 { lo[0] } else { hi[0] },
                    if c & 2 == 0 { lo[1] } else { hi[1] },
                    if c & 4 == 0 { lo[2] } else { hi[2] },
                ])
            })
        };
        let box_c = corners(box_lo, box_hi);
        let zs = box_c.map(|c| dot(c, v));
        let z_front = zs.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let z_back = zs.iter().cloned().fold(f64::INFINITY, f64::min);
        let d = f64::from(scene.slice_distance);
        let n_slabs_f = ((z_front - z_back) / d).ceil().max(1.0);
        if n_slabs_f > f64::from(MAX_SLICES) {
            return Err(RenderError::InvalidScene {
                field: "slice_distance".into(),
                message: format!(
                    "{n_slabs_f} slices exceed the limit of {MAX_SLICES} for this volume; use a larger slice distance"
                ),
            });
        }
        let n_slabs = n_slabs_f as u32;

        let method = scene.method;
        let n_sub = method.effective_subsamples(scene.subsamples);
        let paper = scene.fidelity == Fidelity::Paper;

        // Light: clamp to θ_max, choose the slicing order.
        let light = match (&scene.light, method) {
            (Some(l), m) if m != Method::Raycast => {
                let dir = normalize(l.direction.map(f64::from));
                let cos_max = f64::from(l.max_angle_deg).to_radians().cos();
                let (mut dir, mut clamped) = (dir, false);
                if dir[2].abs() < cos_max {
                    clamped = true;
                    let sign = if dir[2] < 0.0 { -1.0 } else { 1.0 };
                    let lxy = (dir[0] * dir[0] + dir[1] * dir[1]).sqrt();
                    let s = (1.0 - cos_max * cos_max).sqrt();
                    dir = if lxy > 0.0 {
                        [dir[0] / lxy * s, dir[1] / lxy * s, sign * cos_max]
                    } else {
                        [0.0, 0.0, sign]
                    };
                }
                let lz = dir[2].abs();
                let g = f64::from(l.phase_g);
                // Henyey–Greenstein normalised so that g = 0 gives 1; scattering from −l to v.
                let cos_t = -dir[2];
                let phase = (1.0 - g * g) / (1.0 + g * g - 2.0 * g * cos_t).powf(1.5);
                let rad = l
                    .color
                    .map(|c| f64::from(c) * f64::from(l.intensity) * phase);
                let sigma1 = (f64::from(l.softness_deg).to_radians()).tan() * 0.5 / pixel;
                Some(LightPlan {
                    dir,
                    clamped,
                    angle_deg: lz.acos().to_degrees(),
                    radiance: rad,
                    delta: [d * dir[0] / lz / pixel, -d * dir[1] / lz / pixel],
                    path_scale: if paper { 1.0 } else { 1.0 / lz },
                    var_per_slab: d * sigma1 * sigma1,
                })
            }
            _ => None,
        };
        let front_to_back =
            !method.is_slice_based() || light.as_ref().is_none_or(|l| l.dir[2] >= 0.0);

        // Occupancy: bricks with τ > 0 somewhere → occupied depth intervals.
        let (mut occ, mut intervals) =
            occupancy(volume, tf, box_lo, box_hi, |p| dot(idx_to_world(p), v));
        if !scene.empty_space_skipping {
            occ.occupied.fill(true);
        }
        intervals.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut occupied = vec![!scene.empty_space_skipping; n_slabs as usize];
        for (a, b) in intervals {
            // slab k spans [z_front − (k+1)d, z_front − k d]
            let k0 = ((z_front - b) / d - 1e-9).floor().max(0.0) as i64;
            let k1 = (((z_front - a) / d + 1e-9).floor() as i64).min(i64::from(n_slabs) - 1);
            for k in k0.max(0)..=k1 {
                occupied[k as usize] = true;
            }
        }
        let slab_of = |q: u32| -> usize {
            if front_to_back {
                q as usize
            } else {
                (n_slabs - 1 - q) as usize
            }
        };

        // Steps in travel order: occupied slabs; paper SCS also needs L_{q+1} after each.
        let need_next = paper && matches!(method, Method::Scs | Method::PiScs) && light.is_some();
        let mut steps: Vec<Step> = Vec::with_capacity(n_slabs as usize + 1);
        let mut prev_q: Option<u32> = None;
        let occ_q = |q: u32| q < n_slabs && occupied[slab_of(q)];
        let last_q = if need_next { n_slabs } else { n_slabs - 1 };
        for q in 0..=last_q {
            let occ = occ_q(q);
            if !(occ || (need_next && q > 0 && occ_q(q - 1))) {
                continue;
            }
            let (offset, passes, first) = match (&light, prev_q) {
                (Some(l), Some(p)) => {
                    let (a, b) = (l.shift(q), l.shift(p));
                    ([a[0] - b[0], a[1] - b[1]], l.passes(q) - l.passes(p), false)
                }
                (_, p) => ([0, 0], 0, p.is_none()),
            };
            steps.push(Step {
                q,
                occupied: occ,
                offset,
                passes,
                first,
            });
            prev_q = Some(q);
        }

        let eye_jobs: Vec<EyeJob> = if !method.is_slice_based() {
            Vec::new()
        } else {
            steps
                .iter()
                .enumerate()
                .filter(|(i, st)| st.occupied && (!need_next || i + 1 < steps.len()))
                .map(|(i, st)| EyeJob {
                    q: st.q,
                    light: i,
                    next: need_next.then_some(i + 1),
                    ready: if need_next { i + 1 } else { i },
                })
                .collect()
        };

        // Light grid: the eye region, extended along the accumulated shear and by the blur tail,
        // clipped to the box's projection (tissue outside it casts nothing); in the region's
        // pixels.
        let (wf, hf) = (f64::from(region.width), f64::from(region.height));
        let smax = if perspective {
            (cam_dist - z_back) / cam_dist
        } else {
            1.0
        };
        let mut ex = [hw - hw * smax, hw + hw * smax];
        let mut ey = [hh - hh * smax, hh + hh * smax];
        if !perspective {
            ex = [0.0, wf];
            ey = [0.0, hf];
        }
        let grid = match &light {
            None => Grid {
                x0: 0,
                y0: 0,
                nx: 1,
                ny: 1,
            },
            Some(l) => {
                let depth = f64::from(n_slabs);
                let blur = 3.0 * (depth * l.var_per_slab).sqrt() + 3.0;
                let sx = depth * l.delta[0];
                let sy = depth * l.delta[1];
                // Box projection in plane pixels.
                let (mut bx, mut by) = (
                    [f64::INFINITY, f64::NEG_INFINITY],
                    [f64::INFINITY, f64::NEG_INFINITY],
                );
                for c in &box_c {
                    let px = dot(*c, u) / pixel + hw - rx;
                    let py = hh - dot(*c, w) / pixel - ry;
                    bx = [bx[0].min(px), bx[1].max(px)];
                    by = [by[0].min(py), by[1].max(py)];
                }
                let x_lo = (ex[0] + sx.min(0.0) - blur).max(bx[0] - blur).floor();
                let x_hi = (ex[1] + sx.max(0.0) + blur).min(bx[1] + blur).ceil();
                let y_lo = (ey[0] + sy.min(0.0) - blur).max(by[0] - blur).floor();
                let y_hi = (ey[1] + sy.max(0.0) + blur).min(by[1] + blur).ceil();
                let nx = (x_hi - x_lo).max(1.0);
                let ny = (y_hi - y_lo).max(1.0);
                if nx * ny > MAX_LIGHT_GRID_CELLS as f64 {
                    return Err(RenderError::DeviceLimit {
                        what: "light grid cells".into(),
                        value: (nx * ny) as u64,
                        limit: MAX_LIGHT_GRID_CELLS,
                    });
                }
                Grid {
                    x0: x_lo as i32,
                    y0: y_lo as i32,
                    nx: nx as u32,
                    ny: ny as u32,
                }
            }
        };

        Ok(FramePlan {
            method,
            fidelity: scene.fidelity,
            width: region.width,
            height: region.height,
            perspective,
            cam_dist,
            pixel,
            idx_o,
            idx_ax: ax,
            idx_ay: ay,
            idx_az: azv,
            box_lo: box_lo.map(|v| v - BOX_TOLERANCE),
            box_hi: box_hi.map(|v| v + BOX_TOLERANCE),
            idx_per_world,
            basis: [u, w, v],
            dims,
            z_front,
            d,
            n_slabs,
            n_sub,
            front_to_back,
            light,
            grid,
            steps,
            need_next,
            eye_jobs,
            occupancy: occ,
            ambient: f64::from(scene.ambient),
            eps_t: f64::from(scene.early_termination),
            background: scene.background.map(f64::from),
            phong: [
                f64::from(scene.phong.diffuse),
                f64::from(scene.phong.specular),
                f64::from(scene.phong.shininess),
            ],
        })
    }
}

/// Which samples may be visible under the TF, per brick of [`BRICK`]³ voxels: brick `b` stands
/// for the samples whose trilinear base voxel lies in it, so its scalar range covers its voxels
/// and the next one on each axis. A sample in an empty brick has τ = 0 exactly (the range is
/// conservative), so a backend may skip it without changing the image.
#[derive(Debug, Clone, PartialEq)]
pub struct Occupancy {
    /// Bricks per axis.
    pub bricks: [u32; 3],
    /// `bricks[0]·bricks[1]·bricks[2]` flags, x fastest.
    pub occupied: Vec<bool>,
}

impl Occupancy {
    /// Whether samples with base voxel `(x, y, z)` may have τ > 0.
    #[inline(always)]
    pub fn at_voxel(&self, x: u32, y: u32, z: u32) -> bool {
        let (bx, by, bz) = (x / BRICK, y / BRICK, z / BRICK);
        let i = bx as usize
            + self.bricks[0] as usize * (by as usize + self.bricks[1] as usize * bz as usize);
        self.occupied.get(i).copied().unwrap_or(true)
    }
}

/// A voxel type whose brick ranges are scanned in its own representation: rows are folded
/// element-wise (a loop the compiler vectorises), the range is normalised once per brick.
trait Scan: Copy + Send + Sync {
    const LO: Self;
    const HI: Self;
    /// The value as the range counts it (f32: NaN is 0, what sanitising makes of it).
    fn clean(self) -> Self;
    fn min(a: Self, b: Self) -> Self;
    fn max(a: Self, b: Self) -> Self;
    fn norm(self) -> f32;
}

macro_rules! scan_int {
    ($t:ty) => {
        impl Scan for $t {
            const LO: Self = <$t>::MAX;
            const HI: Self = <$t>::MIN;
            #[inline(always)]
            fn clean(self) -> Self {
                self
            }
            #[inline(always)]
            fn min(a: Self, b: Self) -> Self {
                a.min(b)
            }
            #[inline(always)]
            fn max(a: Self, b: Self) -> Self {
                a.max(b)
            }
            #[inline]
            fn norm(self) -> f32 {
                f32::from(self) * (1.0 / <$t>::MAX as f32)
            }
        }
    };
}
scan_int!(u8);
scan_int!(u16);

impl Scan for f32 {
    const LO: Self = f32::INFINITY;
    const HI: Self = f32::NEG_INFINITY;
    #[inline(always)]
    fn clean(self) -> Self {
        if self.is_nan() { 0.0 } else { self }
    }
    #[inline(always)]
    fn min(a: Self, b: Self) -> Self {
        a.min(b)
    }
    #[inline(always)]
    fn max(a: Self, b: Self) -> Self {
        a.max(b)
    }
    #[inline]
    fn norm(self) -> f32 {
        self.clamp(0.0, 1.0)
    }
}

/// `lo[x] = min(lo[x], row[x])`, `hi[x] = max(hi[x], row[x])`.
#[multiversion(targets("x86_64+avx2+fma"))]
fn fold_row<T: Scan>(row: &[T], lo: &mut [T], hi: &mut [T]) {
    for ((l, h), &v) in lo.iter_mut().zip(hi.iter_mut()).zip(row) {
        let v = v.clean();
        *l = T::min(*l, v);
        *h = T::max(*h, v);
    }
}

/// Normalised scalar range `[min, max]` per brick (brick voxels plus the next one on each axis),
/// read straight from the volume's storage; f32: NaN counts as 0, values clamp to [0, 1]. Each
/// row of bricks folds its `(B + 1)²` voxel rows element-wise, then reduces along x; rows of
/// bricks run in parallel.
fn brick_ranges(volume: &Volume) -> ([u32; 3], Vec<[f32; 2]>) {
    fn scan<T: Scan>(dims: [u32; 3], data: &[T]) -> ([u32; 3], Vec<[f32; 2]>) {
        let nb = dims.map(|d| d.div_ceil(BRICK));
        let (nx, ny, nz) = (dims[0] as usize, dims[1] as usize, dims[2] as usize);
        let b = BRICK as usize;
        let mut out = vec![[0f32; 2]; nb.iter().map(|&n| n as usize).product()];
        out.par_chunks_mut(nb[0] as usize)
            .enumerate()
            .for_each_init(
                || (vec![T::LO; nx], vec![T::HI; nx]),
                |(lo, hi), (row_index, bricks)| {
                    let (by, bz) = (row_index % nb[1] as usize, row_index / nb[1] as usize);
                    lo.fill(T::LO);
                    hi.fill(T::HI);
                    for z in bz * b..=(bz * b + b).min(nz - 1) {
                        for y in by * b..=(by * b + b).min(ny - 1) {
                            let row = &data[(z * ny + y) * nx..][..nx];
                            fold_row(row, lo, hi);
                        }
                    }
                    for (bx, o) in bricks.iter_mut().enumerate() {
                        let (x0, x1) = (bx * b, (bx * b + b).min(nx - 1));
                        let l = lo[x0..=x1].iter().fold(T::LO, |m, &v| T::min(m, v));
                        let h = hi[x0..=x1].iter().fold(T::HI, |m, &v| T::max(m, v));
                        *o = [l.norm(), h.norm()];
                    }
                },
            );
        (nb, out)
    }
    match &volume.voxels {
        Voxels::U8(v) => scan(volume.dims, v),
        Voxels::U16(v) => scan(volume.dims, v),
        Voxels::F32(v) => scan(volume.dims, v),
    }
}

/// The per-brick occupancy under `tf`, and the depth intervals `[z_min, z_max]` (view space)
/// of the occupied bricks clipped to the box.
fn occupancy(
    volume: &Volume,
    tf: &TfTable,
    box_lo: [f64; 3],
    box_hi: [f64; 3],
    depth: impl Fn([f64; 3]) -> f64,
) -> (Occupancy, Vec<(f64, f64)>) {
    let dims = volume.dims;
    let (nb, ranges) = brick_ranges(volume);
    let occupied: Vec<bool> = ranges
        .iter()
        .map(|r| tf.any_opaque(f64::from(r[0]), f64::from(r[1])))
        .collect();
    let mut out = Vec::with_capacity(occupied.iter().filter(|&&o| o).count());
    for bz in 0..nb[2] {
        for by in 0..nb[1] {
            for bx in 0..nb[0] {
                let b = [bx, by, bz];
                let i = bx as usize + nb[0] as usize * (by as usize + nb[1] as usize * bz as usize);
                if !occupied[i] {
                    continue;
                }
                let lo: [f64; 3] = std::array::from_fn(|a| {
                    if b[a] == 0 {
                        -0.5
                    } else {
                        f64::from(b[a] * BRICK)
                    }
                });
                let hi: [f64; 3] = std::array::from_fn(|a| {
                    if b[a] + 1 == nb[a] {
                        f64::from(dims[a]) - 0.5
                    } else {
                        f64::from((b[a] + 1) * BRICK)
                    }
                });
                let clo: [f64; 3] = std::array::from_fn(|a| lo[a].max(box_lo[a]));
                let chi: [f64; 3] = std::array::from_fn(|a| hi[a].min(box_hi[a]));
                if (0..3).any(|a| clo[a] > chi[a]) {
                    continue;
                }
                let (mut zmin, mut zmax) = (f64::INFINITY, f64::NEG_INFINITY);
                for c in 0..8 {
                    let p = [
                        if c & 1 == 0 { clo[0] } else { chi[0] },
                        if c & 2 == 0 { clo[1] } else { chi[1] },
                        if c & 4 == 0 { clo[2] } else { chi[2] },
                    ];
                    let z = depth(p);
                    zmin = zmin.min(z);
                    zmax = zmax.max(z);
                }
                out.push((zmin, zmax));
            }
        }
    }
    (
        Occupancy {
            bricks: nb,
            occupied,
        },
        out,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn brick_ranges_cover_each_brick_and_its_far_neighbours() {
        let dims = [19u32, 9, 17];
        let n = (dims[0] * dims[1] * dims[2]) as usize;
        let data: Vec<u8> = (0..n).map(|i| ((i * 7919) % 251) as u8).collect();
        let vol = Volume::new(dims, Voxels::U8(data.clone())).unwrap();
        let (nb, ranges) = brick_ranges(&vol);
        assert_eq!(nb, [3, 2, 3]);
        for bz in 0..nb[2] {
            for by in 0..nb[1] {
                for bx in 0..nb[0] {
                    let b = [bx, by, bz];
                    let (mut lo, mut hi) = (255u8, 0u8);
                    for z in b[2] * BRICK..=((b[2] + 1) * BRICK).min(dims[2] - 1) {
                        for y in b[1] * BRICK..=((b[1] + 1) * BRICK).min(dims[1] - 1) {
                            for x in b[0] * BRICK..=((b[0] + 1) * BRICK).min(dims[0] - 1) {
                                let v = data[vol.index(x, y, z)];
                                lo = lo.min(v);
                                hi = hi.max(v);
                            }
                        }
                    }
                    let i = (bx + nb[0] * (by + nb[1] * bz)) as usize;
                    let norm = |v: u8| f32::from(v) * (1.0 / 255.0);
                    assert_eq!(ranges[i], [norm(lo), norm(hi)], "{b:?}");
                }
            }
        }
        let f = Volume::new(
            [2, 2, 2],
            Voxels::F32(vec![f32::NAN, 0.5, 2.0, 0.25, 0.3, 0.3, 0.3, 0.3]),
        )
        .unwrap();
        assert_eq!(brick_ranges(&f).1, vec![[0.0, 1.0]]);
    }
}
