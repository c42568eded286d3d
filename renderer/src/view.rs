//! The view geometry of a frame: how the camera and the viewport map onto the volume's voxels.
//! [`crate::plan::FramePlan`] is built on it, and so is everything that must agree with the
//! rendered image pixel for pixel without rendering: where a point of the volume lands in the
//! image ([`View::project`]), which voxels a pixel's ray crosses ([`View::ray`]), the cropped
//! box ([`View::crop_box`]).
//!
//! Coordinates (as in [`crate::plan`]):
//! - *index space*: voxel `i` at `i` (cell-centred); the volume spans `[−0.5, n − 0.5]`;
//! - *world*: voxel units (smallest spacing = 1) centred on the volume, so anisotropic spacing
//!   is honoured; the volume's patient-frame transform does not enter the picture (the view
//!   orbits the volume in its own axes);
//! - *view*: `x` right, `y` up, `z` towards the viewer;
//! - *plane pixel space*: pixel `(i, j)` of the viewport has its centre at `(i + ½, j + ½)` on
//!   the focal plane, `y` down; on another plane a perspective ray is at
//!   `W/2 + (pp − W/2)·scale(z)`.

use crate::scene::{CropBox, Projection, Scene};
use glam::DVec3;

/// The camera and viewport of a scene over a volume grid.
#[derive(Debug, Clone, PartialEq)]
pub struct View {
    pub dims: [u32; 3],
    pub width: u32,
    pub height: u32,
    pub perspective: bool,
    /// Perspective: camera distance from the focal plane (voxel units).
    pub cam_dist: f64,
    /// Pixel size on the focal plane (voxel units).
    pub pixel: f64,
    /// Index-space position `o + ppx·ax + ppy·ay + z·az` of a focal-plane point.
    pub idx_o: DVec3,
    pub idx_ax: DVec3,
    pub idx_ay: DVec3,
    pub idx_az: DVec3,
    /// World units per index step and index steps per world unit, per axis.
    pub world_per_idx: DVec3,
    pub idx_per_world: DVec3,
    /// World-space view basis (right, up, towards viewer).
    pub basis: [DVec3; 3],
    /// Radius of the volume's bounding sphere (world units).
    pub radius: f64,
}

impl View {
    /// The view of `scene` over a grid of `dims` voxels with `spacing` (any unit; only the
    /// ratios matter). The scene is taken as valid ([`Scene::validate`]).
    pub fn new(dims: [u32; 3], spacing: [f32; 3], scene: &Scene) -> View {
        let sp = DVec3::from_array(spacing.map(f64::from));
        let smin = sp.min_element();
        let n = DVec3::from_array(dims.map(f64::from));
        // world = (idx − (n−1)/2)·s/smin
        let world_per_idx = sp / smin;
        let idx_per_world = smin / sp;
        let radius = (0.5 * n * world_per_idx).length();

        let cam = &scene.camera;
        let (az, el) = (
            f64::from(cam.azimuth_deg).to_radians(),
            f64::from(cam.elevation_deg).to_radians(),
        );
        let v = DVec3::new(az.sin() * el.cos(), el.sin(), az.cos() * el.cos());
        let right = DVec3::Y.cross(v);
        let u = right / right.length();
        let w = v.cross(u);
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
        let idx_ax = u * pixel * idx_per_world;
        let idx_ay = -w * pixel * idx_per_world;
        let idx_az = v * idx_per_world;
        let idx_o = (-hw * u + hh * w) * pixel * idx_per_world + 0.5 * (n - 1.0);
        View {
            dims,
            width: wd,
            height: ht,
            perspective,
            cam_dist,
            pixel,
            idx_o,
            idx_ax,
            idx_ay,
            idx_az,
            world_per_idx,
            idx_per_world,
            basis: [u, w, v],
            radius,
        }
    }

    /// The cropped box in index space, `[lo, hi]` per axis (no tolerance).
    pub fn crop_box(&self, crop: &CropBox) -> (DVec3, DVec3) {
        let n = self.grid();
        let at = |f: [f32; 3]| -0.5 + DVec3::from_array(f.map(f64::from)) * n;
        (at(crop.min), at(crop.max))
    }

    /// The voxel counts along x, y, z.
    pub fn grid(&self) -> DVec3 {
        DVec3::from_array(self.dims.map(f64::from))
    }

    /// World position of index-space `p`.
    pub fn idx_to_world(&self, p: DVec3) -> DVec3 {
        (p - 0.5 * (self.grid() - 1.0)) * self.world_per_idx
    }

    /// View depth `z` of index-space `p` (larger is nearer the viewer).
    pub fn depth(&self, p: DVec3) -> f64 {
        self.idx_to_world(p).dot(self.basis[2])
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
    pub fn index_pos(&self, ppx: f64, ppy: f64, z: f64) -> DVec3 {
        self.idx_o + ppx * self.idx_ax + ppy * self.idx_ay + z * self.idx_az
    }

    /// The image position (pixel units, `(0, 0)` the top-left corner, pixel `(i, j)` centred
    /// at `(i + ½, j + ½)`) where index-space `p` is drawn.
    pub fn project(&self, p: DVec3) -> [f64; 2] {
        let world = self.idx_to_world(p);
        let [u, w, v] = self.basis;
        let (hw, hh) = (f64::from(self.width) * 0.5, f64::from(self.height) * 0.5);
        let s = self.scale(world.dot(v));
        [
            hw + world.dot(u) / self.pixel / s,
            hh - world.dot(w) / self.pixel / s,
        ]
    }

    /// The ray through image position `(x, y)` (pixel units, as [`View::project`]): the index
    /// position at view depth `z`.
    pub fn ray(&self, x: f64, y: f64, z: f64) -> DVec3 {
        let [px, py] = self.plane_point(x, y, z);
        self.index_pos(px, py, z)
    }

    /// Where the ray through image position `(x, y)` meets plane `z`, in plane pixels.
    #[inline]
    pub fn plane_point(&self, x: f64, y: f64, z: f64) -> [f64; 2] {
        let s = self.scale(z);
        let (hw, hh) = (f64::from(self.width) * 0.5, f64::from(self.height) * 0.5);
        [hw + (x - hw) * s, hh + (y - hh) * s]
    }

    /// Nearest and farthest view depth of the box `[lo, hi]` (index space): `(front, back)`.
    pub fn depth_range(&self, lo: DVec3, hi: DVec3) -> (f64, f64) {
        let zs = box_corners(lo, hi).map(|c| self.depth(c));
        (
            zs.into_iter().fold(f64::NEG_INFINITY, f64::max),
            zs.into_iter().fold(f64::INFINITY, f64::min),
        )
    }
}

/// Whether `p` lies in the box `[lo, hi]` on every axis (false for NaN).
#[inline]
pub fn inside_box(p: DVec3, lo: DVec3, hi: DVec3) -> bool {
    p.cmpge(lo).all() && p.cmple(hi).all()
}

/// The eight corners of the box `[lo, hi]`: corner `c` takes `hi` on axis `a` where bit `a` of
/// `c` is set.
pub fn box_corners(lo: DVec3, hi: DVec3) -> [DVec3; 8] {
    std::array::from_fn(|c| {
        DVec3::select(glam::BVec3::new(c & 1 != 0, c & 2 != 0, c & 4 != 0), hi, lo)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::Camera;

    #[test]
    fn project_inverts_the_ray_of_every_pixel() {
        for projection in [Projection::Orthographic, Projection::Perspective] {
            let scene = Scene {
                camera: Camera {
                    azimuth_deg: 37.0,
                    elevation_deg: -21.0,
                    projection,
                    ..Camera::default()
                },
                ..Scene::default()
            };
            let view = View::new([40, 30, 20], [1.0, 1.5, 2.0], &scene);
            for (x, y, z) in [(10.5, 20.5, 3.0), (200.25, 7.5, -11.0), (128.0, 128.0, 0.0)] {
                let p = view.ray(x, y, z);
                let back = view.project(p);
                assert!(
                    (back[0] - x).abs() < 1e-9 && (back[1] - y).abs() < 1e-9,
                    "{projection:?}: ({x}, {y}) → {p:?} → {back:?}"
                );
                assert!((view.depth(p) - z).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn box_corners_are_the_eight_combinations_of_the_ends() {
        let (lo, hi) = (DVec3::new(-1.0, -2.0, -3.0), DVec3::new(1.0, 2.0, 3.0));
        let c = box_corners(lo, hi);
        assert_eq!((c[0], c[7]), (lo, hi));
        assert_eq!(c[1], DVec3::new(1.0, -2.0, -3.0));
        assert_eq!(c[6], DVec3::new(-1.0, 2.0, 3.0));
        for (i, a) in c.iter().enumerate() {
            assert!(c[i + 1..].iter().all(|b| b != a), "corner {i} twice");
        }
    }

    #[test]
    fn the_volume_centre_is_drawn_at_the_image_centre() {
        let view = View::new([33, 17, 9], [0.7, 0.7, 2.1], &Scene::default());
        let c = view.project(DVec3::new(16.0, 8.0, 4.0));
        assert!(
            (c[0] - 128.0).abs() < 1e-9 && (c[1] - 128.0).abs() < 1e-9,
            "{c:?}"
        );
        let (lo, hi) = view.crop_box(&CropBox::default());
        assert_eq!((lo, hi), (DVec3::splat(-0.5), DVec3::new(32.5, 16.5, 8.5)));
        let (front, back) = view.depth_range(lo, hi);
        assert!(front > 0.0 && back < 0.0 && (front + back).abs() < 1e-9);
    }
}
