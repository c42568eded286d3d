//! A stream's slice-plane settings ([`MprSettings`]: the point, the axes, window/level) and the
//! planes as subscribers receive them ([`PublishedPlanes`]: one grey PNG holding the three
//! planes side by side, where the point lies in each, their orientation letters, and where each
//! plane cuts the 3D image). The resampling itself is the renderer's (`renderer::mpr`).

use std::time::Instant;

use base64::Engine;
use glam::DVec3;
use protocol::{CoordinateFrame, Volume};
use renderer::Scene;
use renderer::mpr::{self, PlaneAxes, Planes, WindowLevel};
use renderer::view::View;
use serde::{Deserialize, Serialize};

use super::ReviewError;

/// What the user set for a stream's planes.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct MprSettings {
    pub axes: PlaneAxes,
    #[serde(flatten)]
    pub window_level: WindowLevel,
    /// The point (continuous voxel index); `None`: the volume's centre.
    pub point: Option<DVec3>,
    /// The grid the point was set on: a volume of another grid starts at its centre again.
    #[serde(skip)]
    pub dims: Option<[u32; 3]>,
}

impl MprSettings {
    pub fn new(axes: PlaneAxes) -> Self {
        MprSettings {
            axes,
            window_level: WindowLevel::default(),
            point: None,
            dims: None,
        }
    }

    /// The point for a volume of `dims`: the one set on that grid, else the centre.
    pub fn point_for(&self, dims: [u32; 3]) -> DVec3 {
        match (self.point, self.dims) {
            (Some(p), Some(d)) if d == dims => p,
            _ => centre(dims),
        }
    }
}

/// The centre of a grid (continuous voxel index).
pub fn centre(dims: [u32; 3]) -> DVec3 {
    DVec3::from_array(dims.map(|n| 0.5 * (f64::from(n) - 1.0)))
}

/// A partial change of [`MprSettings`] (`PUT /api/mpr`); every field optional.
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MprUpdate {
    /// New point, continuous voxel index `[i, j, k]`, inside the volume's box.
    pub point: Option<[f64; 3]>,
    /// Back to the volume's centre.
    #[serde(default)]
    pub centre: bool,
    pub axes: Option<PlaneAxes>,
    pub window: Option<f32>,
    pub level: Option<f32>,
}

impl MprSettings {
    /// The settings after `u` on a volume of `dims`, or why not (nothing changes then).
    pub fn updated(&self, u: &MprUpdate, dims: [u32; 3]) -> Result<MprSettings, ReviewError> {
        let mut next = *self;
        if u.centre {
            next.point = None;
        }
        if let Some(p) = u.point.map(DVec3::from) {
            mpr::check_point(dims, p)?;
            next.point = Some(p);
            next.dims = Some(dims);
        }
        if let Some(a) = u.axes {
            next.axes = a;
        }
        if let Some(w) = u.window {
            next.window_level.window = w;
        }
        if let Some(l) = u.level {
            next.window_level.level = l;
        }
        next.window_level.validate().map_err(ReviewError::Invalid)?;
        Ok(next)
    }
}

/// Orientation letters of a world direction (the patient's R/L, A/P, S/I), the dominant axis
/// first and a second one where the direction is oblique.
pub fn orientation_label(dir: DVec3, frame: CoordinateFrame) -> String {
    // To RAS.
    let ras = match frame {
        CoordinateFrame::Ras => dir,
        CoordinateFrame::Lps => DVec3::new(-dir.x, -dir.y, dir.z),
    };
    let letters = [("R", "L"), ("A", "P"), ("S", "I")];
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| ras[b].abs().total_cmp(&ras[a].abs()));
    let letter = |a: usize| {
        if ras[a] >= 0.0 {
            letters[a].0
        } else {
            letters[a].1
        }
    };
    let mut s = letter(order[0]).to_owned();
    if ras[order[1]].abs() > 0.3 {
        s.push_str(letter(order[1]));
    }
    s
}

/// One plane as the dashboard draws it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PlaneView {
    pub name: &'static str,
    /// Where the plane lies in the PNG: `[x, y, width, height]`.
    pub rect: [u32; 4],
    pub pixel_mm: f64,
    /// Where the point lies in the plane image (pixel units, pixel `(i, j)` centred at
    /// `(i + ½, j + ½)`): the crossing of the other two planes.
    pub point: [f64; 2],
    /// The planes that cut this one along a vertical and a horizontal line through the point.
    pub vertical: usize,
    pub horizontal: usize,
    /// Orientation letters at the image's left, right, top and bottom edges.
    pub left: String,
    pub right: String,
    pub top: String,
    pub bottom: String,
    /// Where the plane cuts the 3D image (a polygon in its pixel units; empty: it misses the
    /// cropped volume).
    pub outline: Vec<[f64; 2]>,
}

/// The three planes of one frame as subscribers receive them.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PublishedPlanes {
    pub stream: String,
    /// The 3D frame (its `frame` number) whose volume the planes cut.
    pub frame: u64,
    pub axes: PlaneAxes,
    /// The point (continuous voxel index), its position in the volume (mm) and in the
    /// patient frame (`frame_of_reference`, mm).
    pub point: DVec3,
    pub point_mm: DVec3,
    pub point_world: DVec3,
    pub frame_of_reference: &'static str,
    pub dims: [u32; 3],
    pub window: f32,
    pub level: f32,
    pub planes: Vec<PlaneView>,
    /// The 3D image size the outlines refer to.
    pub view: [u32; 2],
    /// Size of the PNG.
    pub atlas: [u32; 2],
    /// Time to resample, window and encode (seconds).
    pub compute_s: f64,
    /// The three planes side by side (grey + alpha, transparent outside the volume), base64.
    pub png_base64: String,
}

impl PublishedPlanes {
    /// Bytes held (the ring counts them).
    pub fn bytes(&self) -> u64 {
        self.png_base64.len() as u64 + 2048
    }

    /// The PNG itself.
    pub fn png(&self) -> Vec<u8> {
        base64::engine::general_purpose::STANDARD
            .decode(&self.png_base64)
            .unwrap_or_default()
    }
}

fn frame_name(f: CoordinateFrame) -> &'static str {
    match f {
        CoordinateFrame::Ras => "ras",
        CoordinateFrame::Lps => "lps",
    }
}

/// Resamples the three planes of `volume` through the settings' point, windows them, packs
/// them into one PNG and finds their outlines in the 3D image of `scene`.
pub fn compute(
    stream: &str,
    frame: u64,
    volume: &Volume,
    scene: &Scene,
    settings: &MprSettings,
) -> Result<PublishedPlanes, ReviewError> {
    let t0 = Instant::now();
    let point = settings.point_for(volume.dims);
    let planes = Planes::new(volume, point, settings.axes)?;
    let view = View::new(volume.dims, volume.spacing, scene);
    let width: u32 = planes.planes.iter().map(|p| p.width).sum();
    let height = planes.planes.iter().map(|p| p.height).max().unwrap_or(1);
    let mut atlas = vec![0u8; width as usize * height as usize * 2];
    let (mut values, mut grey) = (Vec::new(), Vec::new());
    let positions = planes.point_positions();
    let mut views = Vec::with_capacity(3);
    let mut x0 = 0u32;
    for (k, pl) in planes.planes.iter().enumerate() {
        mpr::resample(volume, pl, &mut values);
        settings.window_level.apply(&values, &mut grey);
        let row = pl.width as usize * 2;
        for y in 0..pl.height as usize {
            let dst = (y * width as usize + x0 as usize) * 2;
            atlas[dst..dst + row].copy_from_slice(&grey[y * row..(y + 1) * row]);
        }
        let label = |d: DVec3| orientation_label(d, volume.frame);
        // The other plane whose normal runs along this one's x cuts it in a vertical line.
        let others = [(k + 1) % 3, (k + 2) % 3];
        let along_x = |m: usize| {
            let o = &planes.planes[m];
            o.right.cross(o.down).dot(pl.right).abs()
        };
        let (vertical, horizontal) = if along_x(others[0]) >= along_x(others[1]) {
            (others[0], others[1])
        } else {
            (others[1], others[0])
        };
        views.push(PlaneView {
            name: pl.name,
            rect: [x0, 0, pl.width, pl.height],
            pixel_mm: pl.pixel_mm,
            point: positions[k],
            vertical,
            horizontal,
            left: label(-pl.right),
            right: label(pl.right),
            top: label(-pl.down),
            bottom: label(pl.down),
            outline: mpr::outline(&view, scene, &planes, k),
        });
        x0 += pl.width;
    }
    let png = encode_grey_alpha(&atlas, width, height)
        .map_err(|e| ReviewError::Encode(format!("planes PNG: {e}")))?;
    Ok(PublishedPlanes {
        stream: stream.to_owned(),
        frame,
        axes: settings.axes,
        point,
        point_mm: point * DVec3::from_array(volume.spacing.map(f64::from)),
        point_world: planes.point_world,
        frame_of_reference: frame_name(volume.frame),
        dims: volume.dims,
        window: settings.window_level.window,
        level: settings.window_level.level,
        planes: views,
        view: [scene.viewport.width, scene.viewport.height],
        atlas: [width, height],
        compute_s: t0.elapsed().as_secs_f64(),
        png_base64: base64::engine::general_purpose::STANDARD.encode(png),
    })
}

/// An 8-bit grey + alpha PNG, fast compression (planes change every frame).
fn encode_grey_alpha(data: &[u8], width: u32, height: u32) -> Result<Vec<u8>, image::ImageError> {
    use image::ImageEncoder;
    use image::codecs::png::{CompressionType, FilterType, PngEncoder};
    let mut out = Vec::new();
    PngEncoder::new_with_quality(&mut out, CompressionType::Fast, FilterType::Sub).write_image(
        data,
        width,
        height,
        image::ExtendedColorType::La8,
    )?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use protocol::Voxels;

    #[test]
    fn labels_name_the_dominant_directions() {
        let ras = CoordinateFrame::Ras;
        assert_eq!(orientation_label(DVec3::from([1.0, 0.0, 0.0]), ras), "R");
        assert_eq!(orientation_label(DVec3::from([0.0, -1.0, 0.0]), ras), "P");
        assert_eq!(
            orientation_label(DVec3::from([0.0, 0.0, -1.0]), CoordinateFrame::Lps),
            "I"
        );
        assert_eq!(
            orientation_label(DVec3::from([1.0, 0.0, 0.0]), CoordinateFrame::Lps),
            "L"
        );
        let c = 30f64.to_radians().cos();
        let s = 30f64.to_radians().sin();
        assert_eq!(orientation_label(DVec3::from([-c, s, 0.0]), ras), "LA");
    }

    #[test]
    fn updates_are_checked_before_anything_changes() {
        let s = MprSettings::new(PlaneAxes::Volume);
        let dims = [10, 10, 10];
        for (bad, says) in [
            (
                MprUpdate {
                    point: Some([3.0, 12.0, 1.0]),
                    window: Some(0.5),
                    ..MprUpdate::default()
                },
                "outside the volume",
            ),
            (
                MprUpdate {
                    level: Some(2.0),
                    ..MprUpdate::default()
                },
                "level",
            ),
        ] {
            let e = s.updated(&bad, dims).unwrap_err();
            assert!(e.to_string().contains(says), "{e}");
        }
        let s2 = s
            .updated(
                &MprUpdate {
                    point: Some([3.0, 2.0, 1.0]),
                    axes: Some(PlaneAxes::World),
                    ..MprUpdate::default()
                },
                dims,
            )
            .unwrap();
        assert_eq!(s2.point_for(dims), DVec3::from([3.0, 2.0, 1.0]));
        assert_eq!(s2.point_for([20, 10, 10]), DVec3::from([9.5, 4.5, 4.5]));
        assert_eq!(s2.axes, PlaneAxes::World);
    }

    #[test]
    fn planes_pack_side_by_side_and_decode() {
        let mut v = Volume::new(
            [6, 5, 4],
            Voxels::U8((0..120).map(|i| i as u8 * 2).collect()),
        )
        .unwrap();
        v.spacing = [1.0, 1.0, 2.0];
        let scene = Scene::default();
        let p = compute("s", 3, &v, &scene, &MprSettings::new(PlaneAxes::Volume)).unwrap();
        // A: 6 × 8, B: 5 × 8, C: 6 × 5 (1 mm pixels, z voxels 2 mm).
        let rects: Vec<[u32; 4]> = p.planes.iter().map(|p| p.rect).collect();
        assert_eq!(rects, vec![[0, 0, 6, 8], [6, 0, 5, 8], [11, 0, 6, 5]]);
        assert_eq!(p.atlas, [17, 8]);
        let img = image::load_from_memory(&p.png()).unwrap().to_luma_alpha8();
        assert_eq!(img.dimensions(), (17, 8));
        // Below C's 5 rows: transparent.
        assert_eq!(img.get_pixel(12, 6).0[1], 0);
        assert_eq!(img.get_pixel(12, 2).0[1], 255);
        // C: right +i (R), down +j (A), so anterior at the bottom.
        assert_eq!(
            (p.planes[2].right.as_str(), p.planes[2].top.as_str()),
            ("R", "P")
        );
        assert_eq!(p.planes[0].bottom, "S");
        assert!(p.planes.iter().all(|pl| pl.outline.len() >= 3));
        // A (i–k): B (constant i) vertical, C (constant k) horizontal; C (i–j): B vertical.
        assert_eq!((p.planes[0].vertical, p.planes[0].horizontal), (1, 2));
        assert_eq!((p.planes[2].vertical, p.planes[2].horizontal), (1, 0));
    }
}
