//! Slice planes (multiplanar reformatting, MPR): three orthogonal planes through a point of the
//! volume, resampled at the volume's own resolution with its spacing and orientation, as grey
//! images beside the 3D view; where those planes cut the 3D view ([`outline`]); the point of the
//! volume under a pixel of the 3D view ([`pick`]).
//!
//! A plane is defined in the patient frame of the volume ([`protocol::Volume::transform`],
//! millimetres): the world position of its first pixel and its two unit directions, `right` and
//! `down` on screen, with square pixels of `pixel_mm`. So anisotropic voxels keep their true
//! shape and an oblique volume is cut along the axes asked for ([`PlaneAxes`]). The pixel edge
//! is the volume's smallest spacing (its own resolution), larger only where a plane would
//! exceed [`MAX_PLANE_EDGE`] pixels.
//!
//! [`resample`] is the fast path (f32, the volume's own storage through the CPU path's
//! [`crate::cpu::Sampler`], each row's inside span solved once by [`crate::cpu::span`], rows in
//! parallel); [`resample_direct`] evaluates every pixel from its world position in f64 with the
//! reference path's trilinear sample, and the tests hold the first to the second.
//!
//! Samples are cell-centred trilinear with clamp-to-edge, as the renderer's: a pixel whose
//! position lies in the volume's box `[−0.5, n − 0.5]` (index space) is inside, others are
//! outside (NaN in the values, transparent in the grey image).

use protocol::{CoordinateFrame, Volume, Voxels};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::cpu::{Sampler, Voxel, span};
use crate::reference::CpuVolume;
use crate::scene::Scene;
use crate::tf_table::TfTable;
use crate::view::{View, box_corners, inside_box};
use glam::DVec3;

/// Largest edge of a plane image (pixels): a 1024-voxel axis at isotropic spacing fits twice.
/// Beyond it the pixel grows (the image keeps its true shape at a coarser resolution).
pub const MAX_PLANE_EDGE: u32 = 2048;
/// Rows of a plane resampled by one task (rows in parallel above this).
const ROWS_PER_TASK: usize = 16;
/// Step of [`pick`]'s ray march, in voxel units (smallest spacing = 1).
pub const PICK_STEP: f64 = 0.25;
/// Opacity at which [`pick`] takes the ray to have reached the surface the user sees.
pub const PICK_OPACITY: f64 = 0.5;
/// How far (index units) outside the box a point or a sample still counts as inside: a plane
/// through a face of the box (a point on the volume's edge) must not lose half its pixels to
/// rounding.
const EDGE_TOLERANCE: f64 = 1e-6;

/// Which three orthogonal directions the planes follow.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PlaneAxes {
    /// The volume's own axes, as an echo scanner shows its acquisition planes (beam depth `k`
    /// down): A (i–k, lateral), B (j–k, elevation), C (i–j, constant depth).
    #[default]
    Volume,
    /// The patient frame's axes, as 3D Slicer shows them: axial, coronal, sagittal (the
    /// patient's right on the image's left, anterior and superior up).
    World,
}

protocol::named_enum!(PlaneAxes, "plane axes" {
    Volume => "volume",
    World => "world",
});

impl PlaneAxes {
    /// The names of the three planes, in order.
    pub fn plane_names(self) -> [&'static str; 3] {
        match self {
            PlaneAxes::Volume => ["A", "B", "C"],
            PlaneAxes::World => ["axial", "coronal", "sagittal"],
        }
    }
}

/// Why planes cannot be made.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum MprError {
    #[error(
        "point [{:.2}, {:.2}, {:.2}] (voxels) is outside the volume: each coordinate must be in [-0.5, n - 0.5] for dims {dims:?}",
        point[0], point[1], point[2]
    )]
    OutsideVolume { point: [f64; 3], dims: [u32; 3] },
    #[error("point {0:?} is not finite")]
    NotFinite([f64; 3]),
    #[error("position ({x}, {y}) is outside plane {plane} ({width}×{height} pixels)")]
    OutsidePlane {
        plane: usize,
        x: f64,
        y: f64,
        width: u32,
        height: u32,
    },
    #[error("the volume's transform cannot be inverted")]
    SingularTransform,
}

/// One plane image: its size and where each pixel lies.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Plane {
    pub name: &'static str,
    pub width: u32,
    pub height: u32,
    /// Pixel edge (millimetres).
    pub pixel_mm: f64,
    /// World position (mm, the volume's frame) of the centre of pixel `(0, 0)`.
    pub origin_world: DVec3,
    /// World directions (unit) of the image's +x (right) and +y (down).
    pub right: DVec3,
    pub down: DVec3,
    /// The same in index space: the centre of pixel `(0, 0)` and the steps per pixel.
    pub origin: DVec3,
    pub step_x: DVec3,
    pub step_y: DVec3,
}

impl Plane {
    /// Index-space position of image position `(x, y)` (pixel units, pixel `(i, j)` centred
    /// at `(i + ½, j + ½)`).
    pub fn index_at(&self, x: f64, y: f64) -> DVec3 {
        self.origin + (x - 0.5) * self.step_x + (y - 0.5) * self.step_y
    }

    /// Image position (pixel units) of the world position `w` projected onto the plane.
    pub fn position_of_world(&self, w: DVec3) -> [f64; 2] {
        let d = w - self.origin_world;
        [
            d.dot(self.right) / self.pixel_mm + 0.5,
            d.dot(self.down) / self.pixel_mm + 0.5,
        ]
    }

    /// Number of pixels.
    pub fn pixels(&self) -> usize {
        self.width as usize * self.height as usize
    }
}

/// The three planes through one point.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Planes {
    pub axes: PlaneAxes,
    /// The point (continuous voxel index).
    pub point: DVec3,
    /// Its world position (mm, the volume's frame).
    pub point_world: DVec3,
    pub planes: [Plane; 3],
}

/// Anatomical unit directions of a patient frame: right, anterior, superior.
fn anatomy(frame: CoordinateFrame) -> (DVec3, DVec3, DVec3) {
    match frame {
        CoordinateFrame::Ras => (DVec3::X, DVec3::Y, DVec3::Z),
        CoordinateFrame::Lps => (DVec3::NEG_X, DVec3::NEG_Y, DVec3::Z),
    }
}

/// Whether index-space `p` lies in the volume's box `[−0.5, n − 0.5]`.
pub fn inside_volume(dims: [u32; 3], p: DVec3) -> bool {
    let (lo, hi) = volume_box(dims);
    inside_box(p, lo, hi)
}

/// Checks a point (continuous voxel index) against the volume's box.
pub fn check_point(dims: [u32; 3], p: DVec3) -> Result<(), MprError> {
    if !p.is_finite() {
        return Err(MprError::NotFinite(p.to_array()));
    }
    if !inside_volume(dims, p) {
        return Err(MprError::OutsideVolume {
            point: p.to_array(),
            dims,
        });
    }
    Ok(())
}

/// Index-space position of world position `w`; [`MprError::SingularTransform`] where the
/// volume's transform cannot be inverted.
fn to_index(volume: &Volume, w: DVec3) -> Result<DVec3, MprError> {
    volume.world_to_index(w).ok_or(MprError::SingularTransform)
}

impl Planes {
    /// The three planes of `axes` through `point` (continuous voxel index, inside the volume).
    pub fn new(volume: &Volume, point: DVec3, axes: PlaneAxes) -> Result<Planes, MprError> {
        check_point(volume.dims, point)?;
        let dirs: [(DVec3, DVec3); 3] = match axes {
            PlaneAxes::Volume => {
                let [i, j, k] = [0, 1, 2].map(|a| volume.axis_world(a));
                [(i, k), (j, k), (i, j)]
            }
            PlaneAxes::World => {
                let (r, a, s) = anatomy(volume.frame);
                // The patient's right on the image's left; anterior, superior up.
                [(-r, -a), (-r, -s), (-a, -s)]
            }
        };
        let names = axes.plane_names();
        let point_world = volume.index_to_world(point);
        let n = DVec3::from_array(volume.dims.map(f64::from));
        let corners = box_corners(DVec3::splat(-0.5), n - 0.5)
            .map(|c| volume.index_to_world(c) - point_world);
        // The rectangle of each plane that covers the volume's projection onto it.
        let extents: [([f64; 2], [f64; 2]); 3] = dirs.map(|(right, down)| {
            let (mut x, mut y) = (
                [f64::INFINITY, f64::NEG_INFINITY],
                [f64::INFINITY, f64::NEG_INFINITY],
            );
            for c in &corners {
                let (a, b) = (c.dot(right), c.dot(down));
                x = [x[0].min(a), x[1].max(a)];
                y = [y[0].min(b), y[1].max(b)];
            }
            (x, y)
        });
        let smin = f64::from(volume.spacing.iter().cloned().fold(f32::INFINITY, f32::min));
        let longest = extents
            .iter()
            .map(|(x, y)| (x[1] - x[0]).max(y[1] - y[0]))
            .fold(0.0f64, f64::max);
        let pixel_mm = smin.max(longest / f64::from(MAX_PLANE_EDGE));
        let size = |span: [f64; 2]| {
            // A whole number of pixels when the extent is one (the volume's own grid), else
            // enough to cover it.
            let k = (span[1] - span[0]) / pixel_mm;
            ((k - 1e-9).ceil().max(1.0) as u32).min(MAX_PLANE_EDGE)
        };
        let mut planes = Vec::with_capacity(3);
        for (p, ((right, down), (xs, ys))) in dirs.into_iter().zip(extents).enumerate() {
            let (width, height) = (size(xs), size(ys));
            // Centre the pixel grid on the covered rectangle.
            let x0 = 0.5 * (xs[0] + xs[1]) - 0.5 * (f64::from(width) - 1.0) * pixel_mm;
            let y0 = 0.5 * (ys[0] + ys[1]) - 0.5 * (f64::from(height) - 1.0) * pixel_mm;
            let origin_world = point_world + x0 * right + y0 * down;
            let origin = to_index(volume, origin_world)?;
            let along = |dir: DVec3| -> Result<DVec3, MprError> {
                Ok(to_index(volume, origin_world + pixel_mm * dir)? - origin)
            };
            planes.push(Plane {
                name: names[p],
                width,
                height,
                pixel_mm,
                origin_world,
                right,
                down,
                origin,
                step_x: along(right)?,
                step_y: along(down)?,
            });
        }
        let planes: [Plane; 3] = planes.try_into().map_err(|_| MprError::SingularTransform)?;
        Ok(Planes {
            axes,
            point,
            point_world,
            planes,
        })
    }

    /// Where the point lies in each plane image (pixel units): the crossing of the other two.
    pub fn point_positions(&self) -> [[f64; 2]; 3] {
        std::array::from_fn(|p| self.planes[p].position_of_world(self.point_world))
    }

    /// The point under image position `(x, y)` of plane `plane`: it moves within that plane,
    /// so the plane itself stays.
    pub fn point_at(
        &self,
        dims: [u32; 3],
        plane: usize,
        x: f64,
        y: f64,
    ) -> Result<DVec3, MprError> {
        let pl = &self.planes[plane.min(2)];
        let (w, h) = (f64::from(pl.width), f64::from(pl.height));
        if plane > 2 || !(x.is_finite() && y.is_finite()) || x < 0.0 || y < 0.0 || x > w || y > h {
            return Err(MprError::OutsidePlane {
                plane,
                x,
                y,
                width: pl.width,
                height: pl.height,
            });
        }
        let p = pl.index_at(x, y);
        check_point(dims, p)?;
        Ok(p)
    }
}

/// Samples the volume over one plane into `out` (`width·height` values, rows top first):
/// normalised intensity in `[0, 1]`, NaN outside the volume. f32, the volume's own storage.
pub fn resample(volume: &Volume, plane: &Plane, out: &mut Vec<f32>) {
    out.clear();
    out.resize(plane.pixels(), f32::NAN);
    match &volume.voxels {
        Voxels::U8(v) => resample_typed(volume.dims, v, 1.0 / 255.0, plane, out),
        Voxels::U16(v) => resample_typed(volume.dims, v, 1.0 / 65535.0, plane, out),
        Voxels::F32(v) => {
            // As the renderer reads f32 volumes: NaN → 0, clamped to [0, 1] before sampling.
            let clean: Vec<f32> = v
                .iter()
                .map(|&x| if x.is_nan() { 0.0 } else { x.clamp(0.0, 1.0) })
                .collect();
            resample_typed(volume.dims, &clean, 1.0, plane, out);
        }
    }
}

fn resample_typed<T: Voxel>(
    dims: [u32; 3],
    data: &[T],
    scale: f32,
    plane: &Plane,
    out: &mut [f32],
) {
    const ALL_VISIBLE: [i32; 1] = [-1];
    let sampler = Sampler::new(dims, data, [1, 1, 1], &ALL_VISIBLE);
    let (lo, hi) = volume_box(dims);
    let w = plane.width as usize;
    let row = |(y, dst): (usize, &mut [f32])| {
        let a = plane.origin + y as f64 * plane.step_y;
        let b = plane.step_x;
        let (k0, k1) = span(a, b, lo, hi, plane.width, |k| {
            inside_box(a + f64::from(k) * b, lo, hi)
        });
        let (af, bf) = (a.as_vec3().to_array(), b.as_vec3().to_array());
        for k in k0..k1 {
            let kf = k as f32;
            let p = [af[0] + kf * bf[0], af[1] + kf * bf[1], af[2] + kf * bf[2]];
            dst[k as usize] = (sampler.trilinear(p) * scale).clamp(0.0, 1.0);
        }
    };
    if out.len() > ROWS_PER_TASK * w * 4 {
        out.par_chunks_mut(w * ROWS_PER_TASK)
            .enumerate()
            .for_each(|(band, rows)| {
                rows.chunks_mut(w)
                    .enumerate()
                    .for_each(|(r, dst)| row((band * ROWS_PER_TASK + r, dst)));
            });
    } else {
        out.chunks_mut(w).enumerate().for_each(row);
    }
}

/// The volume's box `[−0.5, n − 0.5]` in index space, widened by [`EDGE_TOLERANCE`].
fn volume_box(dims: [u32; 3]) -> (DVec3, DVec3) {
    (
        DVec3::splat(-0.5 - EDGE_TOLERANCE),
        DVec3::from_array(dims.map(|n| f64::from(n) - 0.5 + EDGE_TOLERANCE)),
    )
}

/// [`resample`] evaluated directly, for the tests and the benchmark: each pixel's world
/// position (from the plane's world description, not its index steps) is mapped back into the
/// volume with [`Volume::world_to_index`] and sampled in f64 by the reference path's trilinear.
pub fn resample_direct(volume: &Volume, plane: &Plane) -> Vec<f64> {
    let (data, _) = crate::normalized_voxels(volume);
    let vol = CpuVolume {
        dims: volume.dims,
        data: &data,
    };
    let (lo, hi) = volume_box(volume.dims);
    let mut out = Vec::with_capacity(plane.pixels());
    for y in 0..plane.height {
        for x in 0..plane.width {
            let w = plane.origin_world
                + f64::from(x) * plane.pixel_mm * plane.right
                + f64::from(y) * plane.pixel_mm * plane.down;
            out.push(match to_index(volume, w) {
                Ok(p) if inside_box(p, lo, hi) => vol.trilinear(p),
                _ => f64::NAN,
            });
        }
    }
    out
}

/// Grey-level window and level over normalised intensity: `window` wide (in `(0, 2]`), centred
/// on `level` (in `[0, 1]`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WindowLevel {
    pub window: f32,
    pub level: f32,
}

/// Narrowest window (a 16-bit volume's step is 1.5e-5; narrower shows only noise).
pub const MIN_WINDOW: f32 = 1e-3;
/// Widest window: twice the intensity range.
pub const MAX_WINDOW: f32 = 2.0;

impl Default for WindowLevel {
    /// The identity: intensity 0 black, 1 white.
    fn default() -> Self {
        WindowLevel {
            window: 1.0,
            level: 0.5,
        }
    }
}

impl WindowLevel {
    /// Checks the ranges; the error names the field.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.window.is_finite() && (MIN_WINDOW..=MAX_WINDOW).contains(&self.window)) {
            return Err(format!(
                "window: must be in [{MIN_WINDOW}, {MAX_WINDOW}], got {}",
                self.window
            ));
        }
        if !(self.level.is_finite() && (0.0..=1.0).contains(&self.level)) {
            return Err(format!("level: must be in [0, 1], got {}", self.level));
        }
        Ok(())
    }

    /// Grey and alpha (0 outside the volume) of each value, into `out` (2 bytes per value).
    pub fn apply(&self, values: &[f32], out: &mut Vec<u8>) {
        out.clear();
        out.reserve(values.len() * 2);
        let lo = self.level - 0.5 * self.window;
        let inv = 1.0 / self.window;
        for &v in values {
            if v.is_nan() {
                out.extend_from_slice(&[0, 0]);
            } else {
                let g = ((v - lo) * inv).clamp(0.0, 1.0);
                out.extend_from_slice(&[(g * 255.0 + 0.5) as u8, 255]);
            }
        }
    }
}

/// Where `plane` cuts the 3D view of `scene`: the polygon (image positions in pixel units, as
/// [`View::project`]) of the plane's section with the scene's cropped box, in order around it;
/// empty when the plane misses the box.
pub fn outline(view: &View, scene: &Scene, planes: &Planes, plane: usize) -> Vec<[f64; 2]> {
    let Some(pl) = planes.planes.get(plane) else {
        return Vec::new();
    };
    let (lo, hi) = view.crop_box(&scene.crop);
    let p0 = planes.point;
    let (ex, ey) = (
        pl.step_x / pl.step_x.length(),
        pl.step_y / pl.step_y.length(),
    );
    let normal = ex.cross(ey);
    let side = |c: DVec3| normal.dot(c - p0);
    let corners = box_corners(lo, hi);
    let mut pts: Vec<DVec3> = Vec::new();
    for a in 0..8usize {
        for bit in [1usize, 2, 4] {
            let b = a | bit;
            if b == a {
                continue;
            }
            let (sa, sb) = (side(corners[a]), side(corners[b]));
            if (sa <= 0.0 && sb >= 0.0) || (sa >= 0.0 && sb <= 0.0) {
                let t = if (sa - sb).abs() > 0.0 {
                    sa / (sa - sb)
                } else {
                    0.0
                };
                let p = corners[a] + t * (corners[b] - corners[a]);
                if !pts
                    .iter()
                    .any(|q| (*q - p).abs().cmplt(DVec3::splat(1e-9)).all())
                {
                    pts.push(p);
                }
            }
        }
    }
    if pts.len() < 3 {
        return Vec::new();
    }
    let n = pts.len() as f64;
    let c = pts.iter().fold(DVec3::ZERO, |s, p| s + *p) / n;
    let angle = |p: &DVec3| {
        let d = *p - c;
        d.dot(ey).atan2(d.dot(ex))
    };
    pts.sort_by(|a, b| angle(a).total_cmp(&angle(b)));
    pts.into_iter().map(|p| view.project(p)).collect()
}

/// The point of the volume the user sees at image position `(x, y)` of the 3D view of `scene`
/// (pixel units, as [`View::project`]): where the ray's opacity under the scene's transfer
/// function, inside its cropped box, first reaches [`PICK_OPACITY`]. `None` where the ray
/// meets no such tissue.
pub fn pick(volume: &Volume, scene: &Scene, x: f64, y: f64) -> Option<DVec3> {
    if !(x.is_finite() && y.is_finite()) || volume.validate().is_err() || scene.validate().is_err()
    {
        return None;
    }
    let view = View::new(volume.dims, volume.spacing, scene);
    let (lo, hi) = view.crop_box(&scene.crop);
    let (front, back) = view.depth_range(lo, hi);
    let tf = TfTable::new(&scene.transfer_function);
    let (data, _) = crate::normalized_voxels(volume);
    let vol = CpuVolume {
        dims: volume.dims,
        data: &data,
    };
    let target = -(1.0 - PICK_OPACITY).ln();
    let mut od = 0.0;
    let mut prev: Option<DVec3> = None;
    let steps = ((front - back) / PICK_STEP).ceil().max(0.0) as u64;
    for s in 0..=steps {
        let z = front - s as f64 * PICK_STEP;
        let p = view.ray(x, y, z);
        let seg = prev.map_or(0.0, |q| ((p - q) * view.world_per_idx).length());
        prev = Some(p);
        if !inside_box(p, lo, hi) {
            continue;
        }
        od += tf.sample(vol.trilinear(p))[3] * seg;
        if od >= target {
            return Some(p);
        }
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::Voxels;

    /// A volume whose voxel value is a smooth function of its world position.
    fn smooth(dims: [u32; 3], spacing: [f32; 3], transform: [[f32; 4]; 4]) -> Volume {
        let mut v = Volume::new(
            dims,
            Voxels::U8(vec![0; (dims[0] * dims[1] * dims[2]) as usize]),
        )
        .unwrap();
        v.spacing = spacing;
        v.transform = transform;
        let mut data = vec![0u8; v.voxels.len()];
        for z in 0..dims[2] {
            for y in 0..dims[1] {
                for x in 0..dims[0] {
                    let w = v.index_to_world(DVec3::new(f64::from(x), f64::from(y), f64::from(z)));
                    let s = 0.5 + 0.25 * (w[0] * 0.3).sin() + 0.2 * (w[1] * 0.2 + w[2] * 0.1).cos();
                    data[v.index(x, y, z)] = (s.clamp(0.0, 1.0) * 255.0).round() as u8;
                }
            }
        }
        v.voxels = Voxels::U8(data);
        v
    }

    fn rotation_z(deg: f32, t: [f32; 3]) -> [[f32; 4]; 4] {
        let (c, s) = (deg.to_radians().cos(), deg.to_radians().sin());
        [
            [c, -s, 0.0, t[0]],
            [s, c, 0.0, t[1]],
            [0.0, 0.0, 1.0, t[2]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }

    /// Compares every pixel; returns the pixels inside the volume and all pixels.
    fn assert_matches_direct(v: &Volume, planes: &Planes) -> [usize; 2] {
        let mut fast = Vec::new();
        let mut counts = [0; 2];
        for pl in &planes.planes {
            resample(v, pl, &mut fast);
            let direct = resample_direct(v, pl);
            assert_eq!(fast.len(), direct.len());
            let (mut max, mut inside) = (0.0f64, 0usize);
            for (k, (&a, &b)) in fast.iter().zip(&direct).enumerate() {
                assert_eq!(a.is_nan(), b.is_nan(), "{} pixel {k}: {a} vs {b}", pl.name);
                if !a.is_nan() {
                    inside += 1;
                    max = max.max((f64::from(a) - b).abs());
                }
            }
            assert!(max < 2e-5, "{}: max difference {max}", pl.name);
            counts[0] += inside;
            counts[1] += pl.pixels();
        }
        counts
    }

    #[test]
    fn fast_resampling_matches_the_direct_evaluation() {
        let cases = [
            ([24, 20, 16], [1.0, 1.0, 1.0], rotation_z(0.0, [0.0; 3])),
            (
                [24, 20, 16],
                [0.5, 0.8, 2.0],
                rotation_z(0.0, [5.0, -2.0, 1.0]),
            ),
            (
                [24, 20, 16],
                [0.7, 0.7, 1.3],
                rotation_z(31.0, [-3.0, 4.0, 9.0]),
            ),
            ([1, 20, 16], [1.0, 1.0, 1.0], rotation_z(10.0, [0.0; 3])),
        ];
        let mut counts = [0; 2];
        for (dims, spacing, t) in cases {
            let v = smooth(dims, spacing, t);
            for axes in PlaneAxes::ALL {
                for point in [[10.3f64, 7.9, 5.2], [0.0, 0.0, 0.0], [-0.5, 19.5, 15.5]] {
                    let point: [f64; 3] =
                        std::array::from_fn(|a| point[a].min(f64::from(dims[a]) - 0.5));
                    let planes = Planes::new(&v, point.into(), axes).unwrap();
                    let [inside, all] = assert_matches_direct(&v, &planes);
                    counts = [counts[0] + inside, counts[1] + all];
                }
            }
        }
        // Not a comparison of empty images: the planes through the corners cut little of the
        // volume, the others much.
        assert!(counts[0] * 3 > counts[1], "{counts:?}");
        // Every scalar type.
        let base = smooth([12, 10, 8], [1.0, 0.6, 1.5], rotation_z(20.0, [0.0; 3]));
        let Voxels::U8(b) = &base.voxels else {
            unreachable!()
        };
        for voxels in [
            Voxels::U16(b.iter().map(|&x| u16::from(x) * 256 + 7).collect()),
            Voxels::F32(b.iter().map(|&x| f32::from(x) / 255.0).collect()),
        ] {
            let v = Volume {
                voxels,
                ..base.clone()
            };
            let planes = Planes::new(&v, [5.5, 4.0, 3.2].into(), PlaneAxes::World).unwrap();
            assert!(assert_matches_direct(&v, &planes)[0] > 0);
        }
    }

    #[test]
    fn volume_planes_sit_on_the_voxel_grid_at_its_own_resolution() {
        let v = smooth([24, 20, 16], [1.0, 1.0, 1.0], rotation_z(0.0, [0.0; 3]));
        let planes = Planes::new(&v, [3.0, 4.0, 5.0].into(), PlaneAxes::Volume).unwrap();
        let [a, b, c] = &planes.planes;
        assert_eq!(
            (a.width, a.height, b.width, b.height, c.width, c.height),
            (24, 16, 20, 16, 24, 20)
        );
        // Pixel (x, y) of C is voxel (x, y, 5) exactly.
        let mut out = Vec::new();
        resample(&v, c, &mut out);
        let Voxels::U8(d) = &v.voxels else {
            unreachable!()
        };
        for (x, y) in [(0u32, 0u32), (23, 19), (7, 11)] {
            let want = f32::from(d[v.index(x, y, 5)]) / 255.0;
            assert!((out[(y * 24 + x) as usize] - want).abs() < 1e-6);
        }
        assert_eq!(planes.point_positions()[2], [3.5, 4.5]);
    }

    #[test]
    fn anisotropic_and_oblique_volumes_keep_their_true_shape() {
        // A ball of radius 6 mm around a world point, in a volume with 1 × 1 × 2.5 mm voxels
        // rotated by 35° in the patient frame: every world plane through the centre shows a
        // disc 12 mm across in both directions.
        let dims = [40, 40, 16];
        let mut v = smooth(dims, [1.0, 1.0, 2.5], rotation_z(35.0, [7.0, -3.0, 4.0]));
        let centre_idx = DVec3::new(19.5, 19.5, 7.5);
        let centre = v.index_to_world(centre_idx);
        let mut data = vec![0u8; v.voxels.len()];
        for z in 0..dims[2] {
            for y in 0..dims[1] {
                for x in 0..dims[0] {
                    let w = v.index_to_world(DVec3::new(f64::from(x), f64::from(y), f64::from(z)));
                    let r = w.distance(centre);
                    data[v.index(x, y, z)] = if r <= 6.0 { 255 } else { 0 };
                }
            }
        }
        v.voxels = Voxels::U8(data);
        for axes in PlaneAxes::ALL {
            let planes = Planes::new(&v, centre_idx, axes).unwrap();
            let mut out = Vec::new();
            for pl in &planes.planes {
                resample(&v, pl, &mut out);
                let c = pl.position_of_world(centre);
                let (cx, cy) = (c[0] as usize, c[1] as usize);
                let w = pl.width as usize;
                let run = |samples: Vec<f32>| samples.iter().filter(|&&s| s > 0.5).count() as f64;
                let across = run((0..w).map(|x| out[cy * w + x]).collect());
                let down = run((0..pl.height as usize).map(|y| out[y * w + cx]).collect());
                let (wmm, hmm) = (across * pl.pixel_mm, down * pl.pixel_mm);
                assert!(
                    (wmm - 12.0).abs() <= 2.6 && (hmm - 12.0).abs() <= 2.6,
                    "{axes} {}: {wmm} × {hmm} mm",
                    pl.name
                );
                assert!(
                    (wmm - hmm).abs() <= 2.6,
                    "{axes} {}: {wmm} × {hmm} mm",
                    pl.name
                );
            }
        }
    }

    #[test]
    fn bad_points_are_refused_with_the_reason() {
        let v = smooth([8, 8, 8], [1.0; 3], rotation_z(0.0, [0.0; 3]));
        let e = Planes::new(&v, [8.2, 1.0, 1.0].into(), PlaneAxes::Volume).unwrap_err();
        assert!(e.to_string().contains("outside the volume"), "{e}");
        assert!(matches!(
            Planes::new(&v, [f64::NAN, 1.0, 1.0].into(), PlaneAxes::Volume),
            Err(MprError::NotFinite(_))
        ));
        let planes = Planes::new(&v, [4.0; 3].into(), PlaneAxes::Volume).unwrap();
        assert!(matches!(
            planes.point_at(v.dims, 0, 9.0, 1.0),
            Err(MprError::OutsidePlane { .. })
        ));
        assert!(matches!(
            planes.point_at(v.dims, 3, 1.0, 1.0),
            Err(MprError::OutsidePlane { .. })
        ));
        // A click in A moves i and k, keeps j.
        assert_eq!(
            planes.point_at(v.dims, 0, 2.5, 6.5).unwrap(),
            DVec3::new(2.0, 4.0, 6.0)
        );
    }

    #[test]
    fn window_level_maps_and_marks_outside() {
        let wl = WindowLevel {
            window: 0.5,
            level: 0.5,
        };
        let mut out = Vec::new();
        wl.apply(&[0.0, 0.25, 0.5, 0.75, 1.0, f32::NAN], &mut out);
        assert_eq!(
            out,
            vec![0, 255, 0, 255, 128, 255, 255, 255, 255, 255, 0, 0]
        );
        assert!(
            WindowLevel {
                window: 0.0,
                level: 0.5
            }
            .validate()
            .unwrap_err()
            .contains("window")
        );
        assert!(
            WindowLevel {
                window: 1.0,
                level: 1.5
            }
            .validate()
            .unwrap_err()
            .contains("level")
        );
        WindowLevel::default().validate().unwrap();
    }

    #[test]
    fn outlines_and_picks_agree_with_the_view() {
        // A bright slab filling z ≥ 10 of a 20³ volume; the camera looks along −z from +z
        // (azimuth 0, elevation 0), so the surface seen is the slab's top face, z = 19.5.
        let dims = [20, 20, 20];
        let mut d = vec![0u8; 8000];
        for z in 10..20u32 {
            for i in 0..400u32 {
                d[(z * 400 + i) as usize] = 255;
            }
        }
        let v = Volume::new(dims, Voxels::U8(d)).unwrap();
        let mut scene = Scene::builtin("sphere-plane").unwrap();
        scene.camera.azimuth_deg = 0.0;
        scene.camera.elevation_deg = 0.0;
        let view = View::new(dims, v.spacing, &scene);
        let centre = view.project([9.5, 9.5, 9.5].into());
        let p = pick(&v, &scene, centre[0], centre[1]).unwrap();
        assert!(
            (p[0] - 9.5).abs() < 0.01 && (p[1] - 9.5).abs() < 0.01,
            "{p:?}"
        );
        assert!(p[2] > 18.5 && p[2] <= 19.5, "{p:?}");
        // Cropped to z < 0.5·n: the slab's tissue is gone, nothing to pick.
        scene.crop.max[2] = 0.5;
        assert_eq!(pick(&v, &scene, centre[0], centre[1]), None);
        scene.crop.max[2] = 1.0;
        // The C plane (constant z) seen face-on covers the whole box's projection; the A plane
        // (constant j) is seen edge-on: a line through the point.
        let planes = Planes::new(&v, [9.5, 9.5, 9.5].into(), PlaneAxes::Volume).unwrap();
        let c = outline(&view, &scene, &planes, 2);
        assert_eq!(c.len(), 4);
        let lo = view.project([-0.5, 19.5, 9.5].into());
        let hi = view.project([19.5, -0.5, 9.5].into());
        for q in &c {
            assert!(
                (q[0] - lo[0]).abs().min((q[0] - hi[0]).abs()) < 1e-6
                    && (q[1] - lo[1]).abs().min((q[1] - hi[1]).abs()) < 1e-6,
                "{q:?} not a corner of {lo:?}–{hi:?}"
            );
        }
        let a = outline(&view, &scene, &planes, 0);
        assert!(a.iter().all(|q| (q[1] - centre[1]).abs() < 1e-6), "{a:?}");
    }
}
