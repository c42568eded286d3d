//! The frame plan: everything about a frame that does not depend on the backend — camera and
//! volume mapping, the slice lattice, the lights (clamp, shear, kernel passes, each light's
//! buffer grid with its margin), the slicing passes (one per travel order the lights need) with
//! their slab steps after empty-space skipping and their eye jobs, and the [`Pipeline`]: which
//! parts the scene needs this frame. Every backend executes the same plan, so they differ only
//! in arithmetic (f64 vs f32).
//!
//! Coordinates:
//! - *index space*: voxel `i` at `i` (cell-centred); the volume spans `[−0.5, n − 0.5]`.
//! - *world*: voxel units (smallest spacing = 1) centred on the volume.
//! - *view*: `x` right, `y` up, `z` towards the viewer; slices are planes `z = const`.
//! - *plane pixel space* `pp`: pixel `(i, j)` of the viewport has its centre at `(i + ½, j + ½)`
//!   on the focal plane, `y` down; on another plane a perspective ray is at `W/2 + (pp − W/2)·scale(z)`.

use crate::RenderError;
use crate::scene::{Fidelity, Light, MAX_LIGHTS, Method, Scene};
use crate::tf_table::TfTable;
use crate::view::{View, box_corners, inside_box};
use glam::DVec3;
use multiversion::multiversion;
use protocol::{Volume, Voxels};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Edge of an occupancy brick in voxels.
pub const BRICK: u32 = 8;
/// Largest light grid (cells) a frame may allocate.
pub const MAX_LIGHT_GRID_CELLS: u64 = 1 << 26;
/// Most plane pixels a light cell spans per axis ([`light_cell`]).
pub const MAX_LIGHT_CELL_PX: u32 = 4;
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
    pub dir: DVec3,
    pub clamped: bool,
    /// Angle between the light and the view axis after the clamp (degrees).
    pub angle_deg: f64,
    /// Light colour × intensity × phase factor.
    pub radiance: [f64; 3],
    /// Shift per slab in light cells (`d·(l_x, −l_y)/|l_z|/(pixel·cell)`).
    pub delta: [f64; 2],
    /// Multiplier of the slab path length for light attenuation: `1/|l_z|` (default) or 1 (paper).
    pub path_scale: f64,
    /// Kernel variance per slab (cells², per axis): `d·σ₁²`, `σ₁` in cells.
    pub var_per_slab: f64,
    /// Plane pixels a light cell spans per axis ([`light_cell`]; the same for every light).
    pub cell: f64,
    /// Plane-pixel position (the plan's region) of the corner of this light's cell (0, 0):
    /// cell `m` of travel plane `q` has its centre at `origin + cell·(m + ½ − frac(q))`.
    pub origin: [f64; 2],
    /// This light's buffer grid (its margin follows its own shear and blur).
    pub grid: Grid,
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
    /// Plane-pixel position of cell coordinate `c` (cell `m`'s centre on travel plane `q` is
    /// at `c = m + ½ − frac(q)`).
    pub fn cell_pp(&self, c: [f64; 2]) -> [f64; 2] {
        [
            self.origin[0] + self.cell * c[0],
            self.origin[1] + self.cell * c[1],
        ]
    }
    /// Continuous cell coordinate (cell centres at integers) of plane-pixel point `pp` on a
    /// light plane of fractional shear `f`: the inverse of [`LightPlan::cell_pp`].
    pub fn grid_coord(&self, pp: [f64; 2], f: [f64; 2]) -> [f64; 2] {
        [
            (pp[0] - self.origin[0]) / self.cell - 0.5 + f[0],
            (pp[1] - self.origin[1]) / self.cell - 0.5 + f[1],
        ]
    }
    /// The gather from the outgoing light after travel plane `prev` to `L_q`.
    pub fn gather(&self, prev: u32, q: u32) -> Gather {
        let (a, b) = (self.shift(q), self.shift(prev));
        Gather {
            offset: [a[0] - b[0], a[1] - b[1]],
            passes: self.passes(q) - self.passes(prev),
        }
    }
}

/// The size of a light buffer grid in cells (where its cells lie: [`LightPlan::cell_pp`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Grid {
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

/// One light's gather from the previous step's outgoing light to this step's `L_q`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Gather {
    /// Integer offset (the difference of the cumulative shears).
    pub offset: [i32; 2],
    /// 1-2-1 passes (the difference of the cumulative pass counts).
    pub passes: u32,
}

/// One step of the slab loop, in light-travel order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Step {
    /// Travel index of the slab (light plane `q` is where the light enters it).
    pub q: u32,
    /// Whether the slab holds tissue (eye samples are taken only then).
    pub occupied: bool,
    /// Per light of the pass (the order of [`Pass::lights`]): the gather to `L_q`.
    pub gather: [Gather; MAX_LIGHTS],
    /// Whether `L_q` is the initial all-ones buffer (first step).
    pub first: bool,
}

/// One eye composite: the eye samples of slab `q`, lit by the light buffers `L_q` that step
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

/// One slicing pass: the lights that travel in one order, the slab steps and the eye jobs.
///
/// Light travels in the slicing order, so lights on the viewer's side (front to back) and
/// lights behind the volume (back to front) cannot share a pass. The image is linear in the
/// light: a frame with both is the sum of two passes, the first with the ambient term and the
/// front lights, the second with the back lights only (`C = C₀ + C₁`, `T` of the first pass).
/// Every other frame has one pass.
#[derive(Debug, Clone, PartialEq)]
pub struct Pass {
    /// Front to back (lights on the viewer's side, or none) or back to front.
    pub front_to_back: bool,
    /// The lights propagated in this pass (at most [`MAX_LIGHTS`]).
    pub lights: Vec<LightPlan>,
    /// Whether the pass composites the ambient term `k_a` (the first pass only).
    pub ambient: bool,
    pub steps: Vec<Step>,
    /// Paper-mode SCS: each sub-sample's light is lerped between `L_q` and `L_{q+1}`, so the
    /// eye of slab `q` waits for the next light step, and the slab after each occupied one is
    /// stepped too.
    pub need_next: bool,
    /// The eye composites of the slice-based methods, in travel order (none for ray casting).
    pub eye_jobs: Vec<EyeJob>,
    /// Slice-based method with at least one light: the pass propagates light.
    propagates: bool,
    z_front: f64,
    d: f64,
    n_slabs: u32,
}

impl Pass {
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
    /// Whether the pass propagates light (slice-based method and at least one light).
    pub fn has_light(&self) -> bool {
        self.propagates
    }
}

/// The light buffer a frame keeps per light.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum LightBuffer {
    /// No light propagation (no light, or a ray caster).
    #[default]
    None,
    /// One value per cell: exact for achromatic absorption, whatever the lights' colours.
    Scalar,
    /// Red, green and blue per cell: chromatic extinction (or asked for by the scene).
    Rgb,
}

impl LightBuffer {
    /// Values per light-buffer cell.
    pub fn channels(self) -> usize {
        match self {
            LightBuffer::None => 0,
            LightBuffer::Scalar => 1,
            LightBuffer::Rgb => 3,
        }
    }
}

/// What a frame models, decided from the scene for this frame: every part the scene does not
/// need is left out, and every part kept is exact for the scene (`FrameStats::pipeline`; the
/// server reports it per stream).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Pipeline {
    /// Lights propagated (ray-casting Phong: lights shaded), each with its own buffers. A light
    /// that sends nothing (intensity 0 or black) is left out.
    pub lights: u32,
    /// Scalar for achromatic absorption, RGB only for a chromatic TF (or `rgb_light_buffer`).
    pub light_buffer: LightBuffer,
    /// Slicing passes: 2 when lights come from both hemispheres (one pass per travel order).
    pub passes: u32,
    /// Early ray termination: only when the TF can make a ray reach ε_T within the volume.
    pub early_termination: bool,
    /// Occupancy skipping (slabs and per-sample bricks): only when some brick is empty.
    pub empty_space_skipping: bool,
    /// A crop box smaller than the volume (one box test with the volume's own bounds).
    pub crop: bool,
    /// The pre-integration table (PI methods only).
    pub preintegration: bool,
    /// Plane pixels a light cell spans per axis ([`light_cell`]; 0 without light buffers).
    #[serde(default)]
    pub light_cell: u32,
}

impl std::fmt::Display for Pipeline {
    /// e.g. "2 lights, RGB buffer, 2 passes, early termination, skipping".
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.lights {
            0 => f.write_str("no light")?,
            1 => f.write_str("1 light")?,
            n => write!(f, "{n} lights")?,
        }
        match self.light_buffer {
            LightBuffer::None => {}
            LightBuffer::Scalar => f.write_str(", scalar buffer")?,
            LightBuffer::Rgb => f.write_str(", RGB buffer")?,
        }
        if self.light_cell > 1 {
            write!(f, ", light cells of {0}×{0} px", self.light_cell)?;
        }
        if self.passes > 1 {
            write!(f, ", {} passes", self.passes)?;
        }
        for (on, what) in [
            (self.early_termination, "early termination"),
            (self.empty_space_skipping, "skipping"),
            (self.crop, "crop"),
            (self.preintegration, "pre-integration"),
        ] {
            if on {
                write!(f, ", {what}")?;
            }
        }
        Ok(())
    }
}

/// Everything every backend needs to render a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FramePlan {
    pub method: Method,
    pub fidelity: Fidelity,
    /// The camera and pixels of the plan's region: `width × height` is the region's size and
    /// its pixel (0, 0) is the viewport's (`region.x`, `region.y`) (the whole viewport's view
    /// for a whole frame).
    pub view: View,
    /// Cropped box in index space, widened by [`BOX_TOLERANCE`]: a sample at `p` is inside
    /// when `box_lo ≤ p ≤ box_hi` on every axis ([`FramePlan::inside`]).
    pub box_lo: DVec3,
    pub box_hi: DVec3,
    pub z_front: f64,
    pub d: f64,
    /// Light slabs over the whole cropped box.
    pub n_slabs: u32,
    /// Tissue subsamples per slab (0 for ICS / PI-ICS / ray casting).
    pub n_sub: u32,
    /// The slicing passes, in execution order (one, or two with lights in both hemispheres);
    /// ray casting has one front-to-back pass whose lights shade Phong.
    pub passes: Vec<Pass>,
    /// Values per light-buffer cell: 0 (no propagation), 1 (scalar) or 3 (RGB).
    pub channels: usize,
    /// Whether the light's extinction is the TF's own per channel ([`TfTable::light`]) rather
    /// than the eye's τ.
    pub light_extinction: bool,
    /// Per-brick occupancy under the TF (the CPU path skips samples in empty bricks).
    pub occupancy: Occupancy,
    pub ambient: f64,
    pub eps_t: f64,
    pub background: [f64; 3],
    /// Blinn–Phong (raycast-phong): diffuse, specular, shininess.
    pub phong: [f64; 3],
    /// What the frame models (reported in the frame statistics).
    pub pipeline: Pipeline,
}

impl FramePlan {
    /// Where the ray of pixel centre `(px + ½, py + ½)` meets plane `z`, in plane pixels.
    #[inline]
    pub fn ray_pp(&self, px: u32, py: u32, z: f64) -> [f64; 2] {
        self.view
            .plane_point(f64::from(px) + 0.5, f64::from(py) + 0.5, z)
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
    pub fn inside(&self, p: DVec3) -> bool {
        inside_box(p, self.box_lo, self.box_hi)
    }
    /// The first pass: its order is the frame's order, its transmittance the frame's.
    pub fn first_pass(&self) -> &Pass {
        &self.passes[0]
    }
    /// Steps of every pass together.
    pub fn total_steps(&self) -> usize {
        self.passes.iter().map(|p| p.steps.len()).sum()
    }
    /// Occupied slabs (those that take eye samples; the same in every pass).
    pub fn occupied_steps(&self) -> u32 {
        self.first_pass()
            .steps
            .iter()
            .filter(|s| s.occupied)
            .count() as u32
    }
    /// Every light of the frame, pass by pass.
    pub fn lights(&self) -> impl Iterator<Item = &LightPlan> + Clone {
        self.passes.iter().flat_map(|p| p.lights.iter())
    }
    /// Whether some pass propagates light through slices.
    pub fn has_light(&self) -> bool {
        self.passes.iter().any(Pass::has_light)
    }

    /// Builds the plan for one volume and scene.
    pub fn new(volume: &Volume, scene: &Scene, tf: &TfTable) -> Result<FramePlan, RenderError> {
        FramePlan::new_region(volume, scene, tf, None)
    }

    /// The plan of `region` of the scene's viewport (the whole viewport for `None`): the same
    /// slices, light and lattice as the whole frame, only the pixels of the region. Its light
    /// grid covers the region plus the same margin as a whole frame's, so the region's pixels
    /// equal the whole frame's there (tested: max ≤ 1/255 on 8-bit sRGB, measured 0 on every
    /// method and light side; only the kernel tail beyond the margin could differ). A region
    /// smaller than the viewport needs an orthographic camera (a perspective frame's rays fan
    /// out from the viewport's centre).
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
        let view = View::new(dims, volume.spacing, scene);
        let [u, w, v] = view.basis;
        let (wd, ht) = (view.width, view.height);
        let (perspective, cam_dist, pixel) = (view.perspective, view.cam_dist, view.pixel);
        let (hw, hh) = (f64::from(wd) * 0.5, f64::from(ht) * 0.5);
        let (ax, ay) = (view.idx_ax, view.idx_ay);
        let region = region.unwrap_or(Region::whole(wd, ht));
        region.check(wd, ht, perspective)?;
        // The region's pixel (0, 0) is the viewport's (region.x, region.y).
        let (rx, ry) = (f64::from(region.x), f64::from(region.y));
        let idx_o = view.idx_o + rx * ax + ry * ay;

        let (box_lo, box_hi) = view.crop_box(&scene.crop);
        let box_c = box_corners(box_lo, box_hi).map(|c| view.idx_to_world(c));
        let (z_front, z_back) = view.depth_range(box_lo, box_hi);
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

        // Lights: clamp to θ_max; a light that sends nothing is left out (it would change no
        // pixel), and the unshaded ray caster uses none.
        // In the region's pixels.
        let (wf, hf) = (f64::from(region.width), f64::from(region.height));
        let smax = if perspective {
            (cam_dist - z_back) / cam_dist
        } else {
            1.0
        };
        let (ex, ey) = if perspective {
            (
                [hw - hw * smax, hw + hw * smax],
                [hh - hh * smax, hh + hh * smax],
            )
        } else {
            ([0.0, wf], [0.0, hf])
        };
        // Box projection in plane pixels (tissue outside it casts nothing).
        let (mut bx, mut by) = (
            [f64::INFINITY, f64::NEG_INFINITY],
            [f64::INFINITY, f64::NEG_INFINITY],
        );
        for c in &box_c {
            let px = c.dot(u) / pixel + hw - rx;
            let py = hh - c.dot(w) / pixel - ry;
            bx = [bx[0].min(px), bx[1].max(px)];
            by = [by[0].min(py), by[1].max(py)];
        }
        let propagates = method.is_slice_based();
        let cell = f64::from(light_cell(pixel, paper || scene.pixel_light_cells));
        let at = LightGeometry {
            d,
            n_slabs,
            pixel,
            cell,
            paper,
            propagates,
            eye: [ex, ey],
            box_px: [bx, by],
            offset: [rx, ry],
        };
        let mut lights: Vec<LightPlan> = Vec::with_capacity(scene.lights.len());
        for l in scene.lights.iter().filter(|_| method != Method::Raycast) {
            if let Some(plan) = at.light_plan(l)? {
                lights.push(plan);
            }
        }

        // Occupancy: bricks with τ > 0 somewhere → occupied depth intervals. Skipping is part
        // of the frame only where some brick is empty under the TF.
        let (mut occ, intervals) =
            occupancy(volume, tf, method.is_preintegrated(), box_lo, box_hi, |p| {
                view.idx_to_world(p).dot(v)
            });
        let skipping = scene.empty_space_skipping && occ.occupied.iter().any(|&o| !o);
        if !skipping {
            occ.occupied.fill(true);
            occ.segment_free.fill(false);
        }
        let occupied = occupied_slabs(&intervals, z_front, d, n_slabs, !scene.empty_space_skipping);

        // Passes: lights on the viewer's side travel front to back with the eye; lights from
        // behind back to front. The first pass carries the ambient term.
        let (front, back): (Vec<LightPlan>, Vec<LightPlan>) = if propagates {
            lights.into_iter().partition(|l| l.dir.z >= 0.0)
        } else {
            (lights, Vec::new())
        };
        let mut groups: Vec<(bool, Vec<LightPlan>)> = Vec::with_capacity(2);
        if !front.is_empty() || back.is_empty() {
            groups.push((true, front));
        }
        if !back.is_empty() {
            groups.push((false, back));
        }
        let passes: Vec<Pass> = groups
            .into_iter()
            .enumerate()
            .map(|(i, (front_to_back, lights))| {
                pass(
                    PassShape {
                        front_to_back,
                        ambient: i == 0,
                        slice_based: propagates,
                        need_next: paper
                            && matches!(method, Method::Scs | Method::PiScs)
                            && !lights.is_empty(),
                        z_front,
                        d,
                        n_slabs,
                    },
                    lights,
                    &occupied,
                )
            })
            .collect();
        let n_lights: usize = passes.iter().map(|p| p.lights.len()).sum();
        let light_extinction = propagates && n_lights > 0 && tf.light.is_some();
        let light_buffer = match (
            propagates && n_lights > 0,
            tf.chromatic || scene.rgb_light_buffer,
        ) {
            (false, _) => LightBuffer::None,
            (true, false) => LightBuffer::Scalar,
            (true, true) => LightBuffer::Rgb,
        };

        // Early termination only where the TF can bring a ray below ε_T inside the box: the
        // eye's optical depth along any ray is at most τ_max over the slabs' depth (1 % margin
        // for the rounding of the f32 paths). Otherwise no ray terminates and the test is left
        // out (the image is the same).
        let eps_scene = f64::from(scene.early_termination);
        let reach = tf.max_tau() * f64::from(n_slabs + 1) * d;
        let early = eps_scene > 0.0 && reach >= 0.99 * (1.0 / eps_scene).ln();
        let eps_t = if early { eps_scene } else { 0.0 };
        let crop = (0..3).any(|a| scene.crop.min[a] > 0.0 || scene.crop.max[a] < 1.0);
        let pipeline = Pipeline {
            lights: n_lights as u32,
            light_buffer,
            passes: passes.len() as u32,
            early_termination: early && passes.iter().any(|p| p.front_to_back),
            empty_space_skipping: skipping,
            crop,
            preintegration: method.is_preintegrated(),
            light_cell: if propagates && n_lights > 0 {
                cell as u32
            } else {
                0
            },
        };

        Ok(FramePlan {
            method,
            fidelity: scene.fidelity,
            view: View {
                width: region.width,
                height: region.height,
                idx_o,
                ..view
            },
            box_lo: box_lo - BOX_TOLERANCE,
            box_hi: box_hi + BOX_TOLERANCE,
            z_front,
            d,
            n_slabs,
            n_sub,
            passes,
            channels: light_buffer.channels(),
            light_extinction,
            occupancy: occ,
            ambient: f64::from(scene.ambient),
            eps_t,
            background: scene.background.map(f64::from),
            phong: [
                f64::from(scene.phong.diffuse),
                f64::from(scene.phong.specular),
                f64::from(scene.phong.shininess),
            ],
            pipeline,
        })
    }
}

/// What every light's plan is placed against: the slab spacing and count, the plane pixel and
/// the light cell, and in the region's plane pixels the eye's extent on the back plane, the
/// box's projection (tissue outside it casts nothing) and the region's offset in the viewport.
struct LightGeometry {
    d: f64,
    n_slabs: u32,
    pixel: f64,
    cell: f64,
    paper: bool,
    /// A slice-based method: the light propagates through a grid of cells.
    propagates: bool,
    eye: [[f64; 2]; 2],
    box_px: [[f64; 2]; 2],
    offset: [f64; 2],
}

impl LightGeometry {
    /// The plan of light `l`: clamped to θ_max, its radiance with the phase factor, its shift
    /// and blur per slab in cells, and its grid; `None` for a light that sends nothing (it
    /// would change no pixel).
    fn light_plan(&self, l: &Light) -> Result<Option<LightPlan>, RenderError> {
        let (d, pixel, cell) = (self.d, self.pixel, self.cell);
        let dir = DVec3::from_array(l.direction.map(f64::from));
        let dir = dir / dir.length();
        let cos_max = f64::from(l.max_angle_deg).to_radians().cos();
        let (mut dir, mut clamped) = (dir, false);
        if dir.z.abs() < cos_max {
            clamped = true;
            let sign = if dir.z < 0.0 { -1.0 } else { 1.0 };
            let lxy = dir.truncate().length();
            let s = (1.0 - cos_max * cos_max).sqrt();
            dir = if lxy > 0.0 {
                (dir.truncate() / lxy * s).extend(sign * cos_max)
            } else {
                DVec3::new(0.0, 0.0, sign)
            };
        }
        let lz = dir.z.abs();
        let g = f64::from(l.phase_g);
        // Henyey–Greenstein normalised so that g = 0 gives 1; scattering from −l to v.
        let cos_t = -dir.z;
        let phase = (1.0 - g * g) / (1.0 + g * g - 2.0 * g * cos_t).powf(1.5);
        let radiance = l
            .color
            .map(|c| f64::from(c) * f64::from(l.intensity) * phase);
        if radiance.iter().all(|&r| r <= 0.0) {
            return Ok(None);
        }
        let sigma1 = (f64::from(l.softness_deg).to_radians()).tan() * 0.5 / pixel;
        // In plane pixels here; the plan keeps the shift and the variance in cells.
        let delta = [d * dir.x / lz / pixel, -d * dir.y / lz / pixel];
        let var_per_slab = d * sigma1 * sigma1;
        let (origin, grid) = if self.propagates {
            self.grid(delta, var_per_slab)?
        } else {
            ([0.0; 2], NO_GRID)
        };
        Ok(Some(LightPlan {
            dir,
            clamped,
            angle_deg: lz.acos().to_degrees(),
            radiance,
            delta: delta.map(|v| v / cell),
            path_scale: if self.paper { 1.0 } else { 1.0 / lz },
            var_per_slab: var_per_slab / (cell * cell),
            cell,
            origin,
            grid,
        }))
    }

    /// A light's grid for a shift `delta` per slab (plane pixels) and a kernel variance
    /// `var_per_slab` (pixels²): the eye region, extended along the accumulated shear and by
    /// the blur tail, clipped to the box's projection, on the viewport's lattice of cells. The
    /// corner of cell (0, 0) in the region's plane pixels, and the grid.
    fn grid(&self, delta: [f64; 2], var_per_slab: f64) -> Result<([f64; 2], Grid), RenderError> {
        let ([ex, ey], [bx, by], [rx, ry]) = (self.eye, self.box_px, self.offset);
        let cell = self.cell;
        let depth = f64::from(self.n_slabs);
        let blur = 3.0 * (depth * var_per_slab).sqrt() + 3.0;
        let (sx, sy) = (depth * delta[0], depth * delta[1]);
        let x_lo = (ex[0] + sx.min(0.0) - blur).max(bx[0] - blur) + rx;
        let x_hi = (ex[1] + sx.max(0.0) + blur).min(bx[1] + blur) + rx;
        let y_lo = (ey[0] + sy.min(0.0) - blur).max(by[0] - blur) + ry;
        let y_hi = (ey[1] + sy.max(0.0) + blur).min(by[1] + blur) + ry;
        let (x_lo, x_hi) = ((x_lo / cell).floor(), (x_hi / cell).ceil());
        let (y_lo, y_hi) = ((y_lo / cell).floor(), (y_hi / cell).ceil());
        let nx = (x_hi - x_lo).max(1.0);
        let ny = (y_hi - y_lo).max(1.0);
        if nx * ny > MAX_LIGHT_GRID_CELLS as f64 {
            return Err(RenderError::DeviceLimit {
                what: "light grid cells".into(),
                value: (nx * ny) as u64,
                limit: MAX_LIGHT_GRID_CELLS,
            });
        }
        let grid = Grid {
            nx: nx as u32,
            ny: ny as u32,
        };
        Ok(([x_lo * cell - rx, y_lo * cell - ry], grid))
    }
}

/// Which of `n_slabs` slabs (slab `k` spans `[z_front − (k+1)d, z_front − k d]`) hold a depth
/// interval of occupied bricks; `all` marks every slab (skipping off).
fn occupied_slabs(
    intervals: &[(f64, f64)],
    z_front: f64,
    d: f64,
    n_slabs: u32,
    all: bool,
) -> Vec<bool> {
    let mut occupied = vec![all; n_slabs as usize];
    for &(a, b) in intervals {
        let k0 = ((z_front - b) / d - 1e-9).floor().max(0.0) as i64;
        let k1 = (((z_front - a) / d + 1e-9).floor() as i64).min(i64::from(n_slabs) - 1);
        for k in k0.max(0)..=k1 {
            occupied[k as usize] = true;
        }
    }
    occupied
}

/// Plane pixels a light cell spans per axis: as many as fit in a voxel (`pixel` is a plane
/// pixel's edge in voxels), from 1 to [`MAX_LIGHT_CELL_PX`], so that the light is not resolved
/// finer than the data it is attenuated by; 1 with `per_pixel` (paper mode, whose buffer is
/// the viewport's, or [`Scene::pixel_light_cells`]).
pub fn light_cell(pixel: f64, per_pixel: bool) -> u32 {
    if per_pixel || pixel.is_nan() || pixel <= 0.0 {
        return 1;
    }
    ((1.0 / pixel).floor() as u32).clamp(1, MAX_LIGHT_CELL_PX)
}

/// The grid of a light that is not propagated (ray-casting Phong).
const NO_GRID: Grid = Grid { nx: 1, ny: 1 };

/// What a pass is, besides its lights.
struct PassShape {
    front_to_back: bool,
    ambient: bool,
    slice_based: bool,
    need_next: bool,
    z_front: f64,
    d: f64,
    n_slabs: u32,
}

/// The steps and eye jobs of one pass over the slabs marked in `occupied` (lattice order).
fn pass(shape: PassShape, lights: Vec<LightPlan>, occupied: &[bool]) -> Pass {
    let PassShape {
        front_to_back,
        ambient,
        slice_based,
        need_next,
        z_front,
        d,
        n_slabs,
    } = shape;
    let slab_of = |q: u32| -> usize {
        if front_to_back {
            q as usize
        } else {
            (n_slabs - 1 - q) as usize
        }
    };
    // Steps in travel order: occupied slabs; paper SCS also needs L_{q+1} after each.
    let mut steps: Vec<Step> = Vec::with_capacity(n_slabs as usize + 1);
    let mut prev_q: Option<u32> = None;
    let occ_q = |q: u32| q < n_slabs && occupied[slab_of(q)];
    let last_q = if need_next { n_slabs } else { n_slabs - 1 };
    for q in 0..=last_q {
        let occ = occ_q(q);
        if !(occ || (need_next && q > 0 && occ_q(q - 1))) {
            continue;
        }
        let mut gather = [Gather::default(); MAX_LIGHTS];
        if let Some(p) = prev_q {
            for (g, l) in gather.iter_mut().zip(&lights) {
                *g = l.gather(p, q);
            }
        }
        steps.push(Step {
            q,
            occupied: occ,
            gather,
            first: prev_q.is_none(),
        });
        prev_q = Some(q);
    }
    let eye_jobs: Vec<EyeJob> = if !slice_based {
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
    Pass {
        front_to_back,
        propagates: slice_based && !lights.is_empty(),
        lights,
        ambient,
        steps,
        need_next,
        eye_jobs,
        z_front,
        d,
        n_slabs,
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
    /// Pre-integrated frames with skipping, per brick (x fastest; empty otherwise): whether
    /// every pre-integrated segment of at most one brick edge
    /// ([`SEGMENT_FREE_LENGTH`]) with an end in the brick is transparent, because the hull of
    /// the scalar ranges of the brick and its 26 neighbours is. A backend may leave the value of
    /// such an end unsampled and take its segments as transparent without changing the image.
    pub segment_free: Vec<bool>,
}

/// The longest pre-integrated segment (index units) for which [`Occupancy::segment_free`]
/// holds: its two ends' base voxels then lie in the same or neighbouring bricks (with room for
/// the rounding of positions).
pub const SEGMENT_FREE_LENGTH: f64 = BRICK as f64 - 0.01;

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

/// Per brick (x fastest, `nb` bricks per axis): the hull of its and its 26 neighbours' scalar
/// ranges (a separable min/max over three bricks per axis).
fn dilate(nb: [u32; 3], ranges: &[[f32; 2]]) -> Vec<[f32; 2]> {
    let n = nb.map(|v| v as usize);
    let stride = [1, n[0], n[0] * n[1]];
    let mut cur = ranges.to_vec();
    for ax in 0..3 {
        let prev = cur.clone();
        for (i, r) in cur.iter_mut().enumerate() {
            let c = i / stride[ax] % n[ax];
            for nbh in [c.wrapping_sub(1), c + 1] {
                if nbh < n[ax] {
                    let o = prev[i - c * stride[ax] + nbh * stride[ax]];
                    r[0] = r[0].min(o[0]);
                    r[1] = r[1].max(o[1]);
                }
            }
        }
    }
    cur
}

/// The per-brick occupancy under `tf` (with the segment-free bricks when `segments`: a
/// pre-integrated method), and the depth intervals `[z_min, z_max]` (view space)
/// of the occupied bricks clipped to the box.
fn occupancy(
    volume: &Volume,
    tf: &TfTable,
    segments: bool,
    box_lo: DVec3,
    box_hi: DVec3,
    depth: impl Fn(DVec3) -> f64,
) -> (Occupancy, Vec<(f64, f64)>) {
    let dims = volume.dims;
    let (nb, ranges) = brick_ranges(volume);
    let occupied: Vec<bool> = ranges
        .iter()
        .map(|r| tf.any_opaque(f64::from(r[0]), f64::from(r[1])))
        .collect();
    let segment_free = if segments {
        dilate(nb, &ranges)
            .iter()
            .map(|r| !tf.any_opaque(f64::from(r[0]), f64::from(r[1])))
            .collect()
    } else {
        Vec::new()
    };
    let mut out = Vec::with_capacity(occupied.iter().filter(|&&o| o).count());
    for bz in 0..nb[2] {
        for by in 0..nb[1] {
            for bx in 0..nb[0] {
                let b = [bx, by, bz];
                let i = bx as usize + nb[0] as usize * (by as usize + nb[1] as usize * bz as usize);
                if !occupied[i] {
                    continue;
                }
                let lo = DVec3::from_array(std::array::from_fn(|a| {
                    if b[a] == 0 {
                        -0.5
                    } else {
                        f64::from(b[a] * BRICK)
                    }
                }));
                let hi = DVec3::from_array(std::array::from_fn(|a| {
                    if b[a] + 1 == nb[a] {
                        f64::from(dims[a]) - 0.5
                    } else {
                        f64::from((b[a] + 1) * BRICK)
                    }
                }));
                let (clo, chi) = (lo.max(box_lo), hi.min(box_hi));
                if clo.cmpgt(chi).any() {
                    continue;
                }
                let z = box_corners(clo, chi).map(&depth);
                out.push((
                    z.into_iter().fold(f64::INFINITY, f64::min),
                    z.into_iter().fold(f64::NEG_INFINITY, f64::max),
                ));
            }
        }
    }
    (
        Occupancy {
            bricks: nb,
            occupied,
            segment_free,
        },
        out,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{CropBox, Light, TransferFunction};

    #[test]
    fn a_light_cell_spans_the_pixels_that_fit_in_a_voxel() {
        assert_eq!(light_cell(1.5, false), 1);
        assert_eq!(light_cell(0.51, false), 1);
        assert_eq!(light_cell(0.5, false), 2);
        assert_eq!(light_cell(0.34, false), 2);
        assert_eq!(light_cell(0.25, false), 4);
        assert_eq!(light_cell(0.01, false), MAX_LIGHT_CELL_PX);
        assert_eq!(light_cell(0.1, true), 1);
        for bad in [0.0, -1.0, f64::NAN] {
            assert_eq!(light_cell(bad, false), 1);
        }
        // In a plan: paper mode and `pixel_light_cells` keep a cell per pixel; the pipeline
        // says what the frame uses.
        let vol = ball();
        let mut s = zoomed_in();
        let tf = TfTable::new(&s.transfer_function);
        let cell = |s: &Scene| FramePlan::new(&vol, s, &tf).unwrap().pipeline.light_cell;
        assert_eq!(cell(&s), 2);
        let mut p = s.clone();
        p.fidelity = Fidelity::Paper;
        assert_eq!(cell(&p), 1);
        let mut p = s.clone();
        p.pixel_light_cells = true;
        assert_eq!(cell(&p), 1);
        s.camera.zoom = 1.0;
        assert_eq!(cell(&s), 1);
        s.lights.clear();
        assert_eq!(cell(&s), 0);
    }

    /// The sphere-plane scene at 64², zoomed in to a pixel of 2·34.6/(64·3) = 0.36 voxel of
    /// [`ball`]: light cells of two pixels.
    fn zoomed_in() -> Scene {
        let mut s = Scene::builtin("sphere-plane").unwrap();
        s.viewport.width = 64;
        s.viewport.height = 64;
        s.camera.zoom = 3.0;
        s
    }

    #[test]
    fn cells_lie_on_the_viewports_lattice_in_a_region_too() {
        let vol = ball();
        let s = zoomed_in();
        let tf = TfTable::new(&s.transfer_function);
        let whole = FramePlan::new(&vol, &s, &tf).unwrap();
        let region = Region {
            x: 7,
            y: 13,
            width: 20,
            height: 16,
        };
        let part = FramePlan::new_region(&vol, &s, &tf, Some(region)).unwrap();
        for (a, b) in whole.lights().zip(part.lights()) {
            assert_eq!(a.cell, 2.0);
            assert_eq!(a.delta, b.delta);
            // Whole-frame cell (i, j) is some region cell, at the same viewport position.
            let o = [
                b.origin[0] + 7.0 - a.origin[0],
                b.origin[1] + 13.0 - a.origin[1],
            ];
            assert_eq!(o.map(|v| v.rem_euclid(a.cell)), [0.0, 0.0], "{o:?}");
            // cell_pp and grid_coord invert each other.
            let f = a.frac(17);
            let c = [3.0 + 0.5 - f[0], 5.0 + 0.5 - f[1]];
            let g = a.grid_coord(a.cell_pp(c), f);
            assert!(
                (g[0] - 3.0).abs() < 1e-12 && (g[1] - 5.0).abs() < 1e-12,
                "{g:?}"
            );
        }
    }

    /// A ball of tissue (radius 10) in a 40³ volume: empty bricks in the corners.
    fn ball() -> Volume {
        let n = 40u32;
        let data: Vec<u8> = (0..n * n * n)
            .map(|i| {
                let (x, y, z) = (i % n, (i / n) % n, i / (n * n));
                let r2 = [x, y, z]
                    .iter()
                    .map(|&c| (c as f32 - 19.5).powi(2))
                    .sum::<f32>();
                if r2 < 100.0 { 220 } else { 0 }
            })
            .collect();
        Volume::new([n; 3], Voxels::U8(data)).unwrap()
    }

    fn plan(vol: &Volume, s: &Scene) -> FramePlan {
        FramePlan::new(vol, s, &TfTable::new(&s.transfer_function)).unwrap()
    }

    fn light(direction: [f32; 3]) -> Light {
        Light {
            direction,
            ..Light::default()
        }
    }

    #[test]
    fn the_pipeline_follows_the_scene() {
        let vol = ball();
        let base = Scene {
            transfer_function: TransferFunction::preset("sharp").unwrap(),
            ..Scene::default()
        };
        // One white light from the viewer's side: one pass, a scalar buffer.
        let p = plan(&vol, &base);
        assert_eq!(p.passes.len(), 1);
        assert!(p.passes[0].front_to_back && p.passes[0].ambient);
        assert_eq!(
            (p.pipeline.lights, p.pipeline.light_buffer, p.channels),
            (1, LightBuffer::Scalar, 1)
        );
        assert!(p.pipeline.early_termination && p.pipeline.empty_space_skipping);
        assert!(!p.pipeline.crop && !p.pipeline.preintegration);
        // Coloured light keeps the scalar buffer; chromatic extinction needs RGB.
        let mut s = base.clone();
        s.lights[0].color = [1.0, 0.5, 0.2];
        assert_eq!(plan(&vol, &s).pipeline.light_buffer, LightBuffer::Scalar);
        s.transfer_function = TransferFunction::preset("skin").unwrap();
        let p = plan(&vol, &s);
        assert_eq!((p.pipeline.light_buffer, p.channels), (LightBuffer::Rgb, 3));
        assert!(p.light_extinction);
        let mut s = base.clone();
        s.rgb_light_buffer = true;
        assert_eq!(plan(&vol, &s).pipeline.light_buffer, LightBuffer::Rgb);
        // No light, or only lights that send nothing: no light buffer at all.
        for lights in [
            vec![],
            vec![Light {
                intensity: 0.0,
                ..Light::default()
            }],
        ] {
            let s = Scene {
                lights,
                ..base.clone()
            };
            let p = plan(&vol, &s);
            assert_eq!(
                (p.pipeline.lights, p.pipeline.light_buffer),
                (0, LightBuffer::None)
            );
            assert!(!p.has_light() && p.passes.len() == 1 && p.passes[0].front_to_back);
        }
        let s = Scene {
            lights: vec![Light {
                color: [0.0; 3],
                ..Light::default()
            }],
            ..base.clone()
        };
        assert_eq!(plan(&vol, &s).pipeline.lights, 0);
        // The unshaded ray caster has no light; Phong shades with every light, propagates none.
        let s = Scene {
            method: Method::Raycast,
            ..base.clone()
        };
        assert_eq!(plan(&vol, &s).pipeline.lights, 0);
        let s = Scene {
            method: Method::RaycastPhong,
            lights: vec![light([0.1, 0.2, 1.0]), light([0.2, 0.1, -1.0])],
            ..base.clone()
        };
        let p = plan(&vol, &s);
        assert_eq!((p.pipeline.lights, p.passes.len()), (2, 1));
        assert_eq!(p.pipeline.light_buffer, LightBuffer::None);
        assert_eq!(p.pipeline.light_cell, 0);
        assert!(!p.has_light());
        // Pre-integration and crop are reported.
        let s = Scene {
            method: Method::PiScs,
            crop: CropBox {
                min: [0.1, 0.0, 0.0],
                max: [1.0; 3],
            },
            ..base.clone()
        };
        let p = plan(&vol, &s);
        assert!(p.pipeline.preintegration && p.pipeline.crop);
        // 40³ at 256²: a pixel of 2·34.6/256 = 0.27 voxel, light cells of three pixels.
        assert_eq!(
            p.pipeline.to_string(),
            "1 light, scalar buffer, light cells of 3×3 px, early termination, skipping, crop, \
             pre-integration"
        );
    }

    #[test]
    fn lights_from_both_hemispheres_make_two_passes() {
        let vol = ball();
        let s = Scene {
            transfer_function: TransferFunction::preset("sharp").unwrap(),
            lights: vec![
                light([0.3, 0.4, -0.8]),
                light([-0.4, 0.5, 0.77]),
                light([0.5, 0.0, 0.5]),
            ],
            ..Scene::default()
        };
        let p = plan(&vol, &s);
        assert_eq!(p.passes.len(), 2);
        let (a, b) = (&p.passes[0], &p.passes[1]);
        // The first pass: front to back, the front lights in scene order, the ambient term.
        assert!(a.front_to_back && a.ambient && a.lights.len() == 2);
        assert!(a.lights.iter().all(|l| l.dir[2] > 0.0));
        assert!(!b.front_to_back && !b.ambient && b.lights.len() == 1);
        assert!(b.lights[0].dir[2] < 0.0);
        assert_eq!(p.pipeline.passes, 2);
        assert_eq!(p.pipeline.lights, 3);
        // Both passes walk the same lattice (the same occupied slabs) in opposite orders.
        assert_eq!(a.eye_jobs.len(), b.eye_jobs.len());
        let za: Vec<f64> = a.eye_jobs.iter().map(|j| a.plane_z(j.q)).collect();
        // The back-to-front plane q is the back face of its slab.
        let mut zb: Vec<f64> = b.eye_jobs.iter().map(|j| b.plane_z(j.q) + p.d).collect();
        zb.reverse();
        for (x, y) in za.iter().zip(&zb) {
            assert!((x - y).abs() < 1e-9, "{x} vs {y}");
        }
        // Each light has its own gather per step.
        let st = &a.steps[3];
        let prev = a.steps[2].q;
        for (i, l) in a.lights.iter().enumerate() {
            assert_eq!(st.gather[i], l.gather(prev, st.q));
        }
        // Only back lights: one back-to-front pass that carries the ambient term.
        let s = Scene {
            lights: vec![light([0.3, 0.4, -0.8])],
            ..s
        };
        let p = plan(&vol, &s);
        assert_eq!(p.passes.len(), 1);
        assert!(!p.passes[0].front_to_back && p.passes[0].ambient);
    }

    #[test]
    fn early_termination_and_skipping_only_where_they_can_act() {
        let vol = ball();
        // A faint TF: no ray through 40 voxels (70 along the diagonal) gets below ε_T = 1/512.
        let faint = Scene {
            transfer_function: TransferFunction::constant([1.0; 3], 0.03),
            ..Scene::default()
        };
        let p = plan(&vol, &faint);
        assert!(!p.pipeline.early_termination);
        assert_eq!(p.eps_t, 0.0);
        let opaque = Scene {
            transfer_function: TransferFunction::constant([1.0; 3], 0.5),
            ..Scene::default()
        };
        let p = plan(&vol, &opaque);
        assert!(p.pipeline.early_termination && p.eps_t > 0.0);
        // A constant TF occupies every brick: nothing to skip, no per-sample brick test.
        assert!(!p.pipeline.empty_space_skipping);
        assert!(p.occupancy.occupied.iter().all(|&o| o));
        let sharp = Scene {
            transfer_function: TransferFunction::preset("sharp").unwrap(),
            ..Scene::default()
        };
        assert!(plan(&vol, &sharp).pipeline.empty_space_skipping);
        let off = Scene {
            empty_space_skipping: false,
            ..sharp
        };
        assert!(!plan(&vol, &off).pipeline.empty_space_skipping);
    }

    /// A brick is segment-free exactly when the hull of its and its 26 neighbours' ranges is
    /// transparent: next to a bright blob an empty brick is not (a segment may reach into the
    /// blob), two bricks away it is.
    #[test]
    fn segment_free_bricks_are_those_whose_neighbourhood_is_transparent() {
        let dims = [40u32, 24, 24];
        let mut data = vec![0u8; (dims[0] * dims[1] * dims[2]) as usize];
        let vol0 = Volume::new(dims, Voxels::U8(data.clone())).unwrap();
        for z in 10..13 {
            for y in 10..13 {
                for x in 19..22 {
                    data[vol0.index(x, y, z)] = 255;
                }
            }
        }
        let vol = Volume::new(dims, Voxels::U8(data)).unwrap();
        let tf = TfTable::new(&TransferFunction::preset("sharp").unwrap());
        let (occ, _) = occupancy(
            &vol,
            &tf,
            true,
            DVec3::ZERO,
            DVec3::new(39.0, 23.0, 23.0),
            |p| p.z,
        );
        let (nb, ranges) = brick_ranges(&vol);
        let at =
            |b: [i64; 3]| (b[0] + i64::from(nb[0]) * (b[1] + i64::from(nb[1]) * b[2])) as usize;
        for bz in 0..i64::from(nb[2]) {
            for by in 0..i64::from(nb[1]) {
                for bx in 0..i64::from(nb[0]) {
                    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
                    for dz in -1..=1 {
                        for dy in -1..=1 {
                            for dx in -1..=1 {
                                let n = [bx + dx, by + dy, bz + dz];
                                if (0..3).all(|a| (0..i64::from(nb[a])).contains(&n[a])) {
                                    lo = lo.min(ranges[at(n)][0]);
                                    hi = hi.max(ranges[at(n)][1]);
                                }
                            }
                        }
                    }
                    let free = !tf.any_opaque(f64::from(lo), f64::from(hi));
                    assert_eq!(occ.segment_free[at([bx, by, bz])], free, "{bx} {by} {bz}");
                }
            }
        }
        // The blob sits in brick (2, 1, 1); (3, 1, 1) is empty but next to it, (4, 1, 1) is not.
        assert!(occ.occupied[at([2, 1, 1])]);
        assert!(!occ.occupied[at([3, 1, 1])] && !occ.segment_free[at([3, 1, 1])]);
        assert!(occ.segment_free[at([4, 1, 1])]);
    }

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
