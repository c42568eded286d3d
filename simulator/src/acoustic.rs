//! Acoustic geometry: the pyramidal sector, the beam grid data is made on, the Cartesian box it
//! is delivered in, and the scan conversion between the two.
//!
//! Conventions (the same as [`protocol::AcousticGeometry`], whose `contains` is the reference
//! for the sector mask): the probe apex sits at the top centre of the box (volume coordinates
//! `[X, Y, 0]` mm), the beam axis is +z, a beam with azimuth θ and elevation φ points along
//! `normalize(tan θ, tan φ, 1)`, so `θ = atan2(x, z)` and `φ = atan2(y, z)` relative to the apex.
//! Voxels outside the sector are exactly zero.

use protocol::AcousticGeometry;
use rayon::prelude::*;

/// Largest number of beams per lateral axis: bounds the beam-grid memory (with
/// [`MAX_SAMPLES_PER_BEAM`], 384 × 384 × 1024 samples × 20 bytes ≈ 3 GB worst case, reached only
/// when asked for explicitly).
pub const MAX_BEAMS: u32 = 384;
/// Largest number of range samples per beam.
pub const MAX_SAMPLES_PER_BEAM: u32 = 1024;
/// Beams per lateral axis relative to the Cartesian voxel count along that axis when not given:
/// real 3D probes have fewer lines than the display grid has columns (a 128³ volume gets
/// 64 × 64 beams, about the line density of live 3D echo: 1.2° per line over 75°).
pub const DEFAULT_BEAM_FRACTION: f32 = 0.5;

/// Sector angles, depth range and beam-grid resolution.
#[derive(Debug, Clone, PartialEq)]
pub struct SectorParams {
    /// When false the phantom is sampled directly on the Cartesian grid: no beam grid, no mask,
    /// no speckle / attenuation / shadowing (those are beam effects), no `acoustic` on the
    /// volume. The Cartesian box is the same either way, so geometry matches.
    pub enabled: bool,
    /// Full lateral (x–z plane) opening angle, degrees.
    pub azimuth_deg: f32,
    /// Full elevation (y–z plane) opening angle, degrees.
    pub elevation_deg: f32,
    /// Start of the imaged depth range, mm from the apex.
    pub depth_min_mm: f32,
    /// End of the imaged depth range, mm from the apex; also the depth of the box.
    pub depth_max_mm: f32,
    /// Beams across the azimuth; `None`: [`DEFAULT_BEAM_FRACTION`] of `dims[0]`.
    pub beams_azimuth: Option<u32>,
    /// Beams across the elevation; `None`: [`DEFAULT_BEAM_FRACTION`] of `dims[1]`.
    pub beams_elevation: Option<u32>,
    /// Range samples per beam; `None`: `dims[2]`.
    pub samples_per_beam: Option<u32>,
}

impl Default for SectorParams {
    /// A 75° × 75° apical sector, 5–150 mm deep: wide enough to hold the whole left ventricle
    /// and the atrium behind the mitral valve.
    fn default() -> Self {
        SectorParams {
            enabled: true,
            azimuth_deg: 75.0,
            elevation_deg: 75.0,
            depth_min_mm: 5.0,
            depth_max_mm: 150.0,
            beams_azimuth: None,
            beams_elevation: None,
            samples_per_beam: None,
        }
    }
}

impl SectorParams {
    /// Clamps every parameter into the range the geometry supports (angles 1°–170°,
    /// 0 ≤ depth_min < depth_max ≤ 2000 mm, grid sizes within the `MAX_*` bounds).
    pub fn sanitized(&self) -> SectorParams {
        let fin = |v: f32, d: f32| if v.is_finite() { v } else { d };
        let azimuth_deg = fin(self.azimuth_deg, 75.0).clamp(1.0, 170.0);
        let elevation_deg = fin(self.elevation_deg, 75.0).clamp(1.0, 170.0);
        let depth_max_mm = fin(self.depth_max_mm, 150.0).clamp(1.0, 2000.0);
        let depth_min_mm = fin(self.depth_min_mm, 0.0).clamp(0.0, depth_max_mm * 0.9);
        SectorParams {
            enabled: self.enabled,
            azimuth_deg,
            elevation_deg,
            depth_min_mm,
            depth_max_mm,
            beams_azimuth: self.beams_azimuth.map(|b| b.clamp(4, MAX_BEAMS)),
            beams_elevation: self.beams_elevation.map(|b| b.clamp(4, MAX_BEAMS)),
            samples_per_beam: self
                .samples_per_beam
                .map(|b| b.clamp(4, MAX_SAMPLES_PER_BEAM)),
        }
    }
}

/// The Cartesian box and sector of one phantom spec: where every voxel is in millimetres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Layout {
    pub dims: [u32; 3],
    /// Voxel spacing, mm.
    pub spacing: [f32; 3],
    /// The sector (also when `enabled` is false: it defines the box).
    pub geometry: AcousticGeometry,
    /// Centre of the box in volume coordinates, mm.
    pub center_mm: [f32; 3],
    /// Half extent of the box, mm.
    pub half_mm: [f32; 3],
}

impl Layout {
    /// The box that just holds the sector: `x ∈ [0, 2X]`, `y ∈ [0, 2Y]`, `z ∈ [0, depth_max]`
    /// with `X = depth_max · sin(azimuth / 2)`, apex at `(X, Y, 0)`.
    pub fn new(dims: [u32; 3], sector: &SectorParams) -> Layout {
        let s = sector.sanitized();
        let az = s.azimuth_deg.to_radians();
        let el = s.elevation_deg.to_radians();
        let half_x = s.depth_max_mm * (0.5 * az).sin();
        let half_y = s.depth_max_mm * (0.5 * el).sin();
        let ext = [2.0 * half_x, 2.0 * half_y, s.depth_max_mm];
        let spacing: [f32; 3] = std::array::from_fn(|a| ext[a] / (dims[a].max(2) - 1) as f32);
        let geometry = AcousticGeometry {
            azimuth_rad: az,
            elevation_rad: el,
            depth_min_mm: s.depth_min_mm,
            depth_max_mm: s.depth_max_mm,
            apex_mm: [half_x, half_y, 0.0],
        };
        Layout {
            dims,
            spacing,
            geometry,
            center_mm: [half_x, half_y, 0.5 * s.depth_max_mm],
            half_mm: [half_x, half_y, 0.5 * s.depth_max_mm],
        }
    }

    /// Volume coordinates (mm) of voxel `(i, j, k)`, computed exactly as callers of
    /// [`AcousticGeometry::contains`] do, so the mask and `contains` agree bit for bit.
    #[inline]
    pub fn voxel_mm(&self, i: u32, j: u32, k: u32) -> [f32; 3] {
        [
            i as f32 * self.spacing[0],
            j as f32 * self.spacing[1],
            k as f32 * self.spacing[2],
        ]
    }

    /// Volume coordinates mapped to the box's normalised cube `[-1, 1]³`.
    #[inline]
    pub fn normalized(&self, p_mm: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|a| (p_mm[a] - self.center_mm[a]) / self.half_mm[a])
    }

    /// Volume transform placing the world origin at the probe apex (beam axis = world +z).
    pub fn transform(&self) -> [[f32; 4]; 4] {
        let a = self.geometry.apex_mm;
        [
            [1.0, 0.0, 0.0, -a[0]],
            [0.0, 1.0, 0.0, -a[1]],
            [0.0, 0.0, 1.0, -a[2]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }
}

/// The beam grid: `n_az × n_el` beams of `n_r` range samples.
///
/// Storage order is azimuth fastest, then elevation, then range ([`BeamGrid::index`]): one
/// range sample of all beams is a contiguous plane. Scan conversion walks Cartesian rows whose
/// neighbours are neighbouring beams at nearly the same range, so this order keeps its reads
/// within a few planes instead of striding across every beam.
#[derive(Debug, Clone, PartialEq)]
pub struct BeamGrid {
    pub n_r: usize,
    pub n_az: usize,
    pub n_el: usize,
    pub half_az: f32,
    pub half_el: f32,
    pub r_min: f32,
    pub r_max: f32,
    /// Apex in volume coordinates, mm.
    pub apex_mm: [f32; 3],
}

impl BeamGrid {
    pub fn new(layout: &Layout, sector: &SectorParams) -> BeamGrid {
        let s = sector.sanitized();
        let lateral = |d: u32| {
            ((d as f32 * DEFAULT_BEAM_FRACTION).ceil() as u32).clamp(4, MAX_BEAMS) as usize
        };
        let g = &layout.geometry;
        BeamGrid {
            n_r: s
                .samples_per_beam
                .unwrap_or(layout.dims[2].clamp(4, MAX_SAMPLES_PER_BEAM)) as usize,
            n_az: s
                .beams_azimuth
                .map_or_else(|| lateral(layout.dims[0]), |b| b as usize),
            n_el: s
                .beams_elevation
                .map_or_else(|| lateral(layout.dims[1]), |b| b as usize),
            half_az: 0.5 * g.azimuth_rad,
            half_el: 0.5 * g.elevation_rad,
            r_min: g.depth_min_mm,
            r_max: g.depth_max_mm,
            apex_mm: g.apex_mm,
        }
    }

    pub fn len(&self) -> usize {
        self.n_r * self.n_az * self.n_el
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn beams(&self) -> usize {
        self.n_az * self.n_el
    }

    /// Linear index of range sample `k` of beam `(i, j)`.
    #[inline]
    pub fn index(&self, k: usize, i: usize, j: usize) -> usize {
        i + self.n_az * (j + self.n_el * k)
    }

    /// Range step between samples, mm.
    pub fn dr(&self) -> f32 {
        (self.r_max - self.r_min) / (self.n_r - 1) as f32
    }

    pub fn range(&self, k: usize) -> f32 {
        self.r_min + k as f32 * self.dr()
    }

    /// Azimuth and elevation angles (rad) of beam `(i, j)`.
    pub fn angles(&self, i: usize, j: usize) -> (f32, f32) {
        let t = -self.half_az + 2.0 * self.half_az * i as f32 / (self.n_az - 1) as f32;
        let p = -self.half_el + 2.0 * self.half_el * j as f32 / (self.n_el - 1) as f32;
        (t, p)
    }

    /// Unit direction of beam `(i, j)` relative to the apex.
    pub fn direction(&self, i: usize, j: usize) -> [f32; 3] {
        let (t, p) = self.angles(i, j);
        let v = [t.tan(), p.tan(), 1.0];
        let n = (v[0] * v[0] + v[1] * v[1] + 1.0).sqrt();
        [v[0] / n, v[1] / n, v[2] / n]
    }

    /// Volume coordinates (mm) of sample `k` of beam `(i, j)`.
    pub fn sample_mm(&self, k: usize, i: usize, j: usize) -> [f32; 3] {
        let d = self.direction(i, j);
        let r = self.range(k);
        std::array::from_fn(|a| self.apex_mm[a] + r * d[a])
    }
}

/// Voxel types the generator writes: from a normalised value in `[0, 1]`.
pub trait Quantize: Copy + Send + Sync + Default {
    fn from_unit(v: f32) -> Self;
}

impl Quantize for u8 {
    #[inline]
    fn from_unit(v: f32) -> u8 {
        (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
    }
}

impl Quantize for u16 {
    #[inline]
    fn from_unit(v: f32) -> u16 {
        (v.clamp(0.0, 1.0) * 65535.0 + 0.5) as u16
    }
}

impl Quantize for f32 {
    #[inline]
    fn from_unit(v: f32) -> f32 {
        v.clamp(0.0, 1.0)
    }
}

/// Precomputed scan converter from a [`BeamGrid`] to a [`Layout`]'s Cartesian grid.
///
/// `atan2` is the expensive part of the mapping and depends on only two coordinates at a time,
/// so the fractional beam indices are tabulated per (x, z) and (y, z); per voxel only a square
/// root and a trilinear interpolation remain.
#[derive(Debug, Clone)]
pub struct ScanConverter {
    layout: Layout,
    grid: BeamGrid,
    /// Fractional azimuth beam index per `x + nx·z`, negative outside the sector.
    az_index: Vec<f32>,
    /// Fractional elevation beam index per `y + ny·z`, negative outside the sector.
    el_index: Vec<f32>,
}

impl ScanConverter {
    pub fn new(layout: &Layout, grid: &BeamGrid) -> ScanConverter {
        let [nx, ny, nz] = layout.dims.map(|d| d as usize);
        let apex = layout.geometry.apex_mm;
        let half_az = 0.5 * layout.geometry.azimuth_rad;
        let half_el = 0.5 * layout.geometry.elevation_rad;
        let table = |n: usize, axis: usize, half: f32, beams: usize| -> Vec<f32> {
            let mut t = vec![-1.0f32; n * nz];
            for z in 0..nz {
                let rz = z as f32 * layout.spacing[2] - apex[2];
                if rz <= 0.0 {
                    continue;
                }
                for a in 0..n {
                    let ra = a as f32 * layout.spacing[axis] - apex[axis];
                    let ang = ra.atan2(rz);
                    if ang.abs() <= half {
                        let f = (ang + half) / (2.0 * half) * (beams - 1) as f32;
                        t[a + n * z] = f.clamp(0.0, (beams - 1) as f32);
                    }
                }
            }
            t
        };
        ScanConverter {
            layout: *layout,
            grid: grid.clone(),
            az_index: table(nx, 0, half_az, grid.n_az),
            el_index: table(ny, 1, half_el, grid.n_el),
        }
    }

    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    pub fn grid(&self) -> &BeamGrid {
        &self.grid
    }

    /// Scan-converts beam data (normalised values, [`BeamGrid`] order) into `out`
    /// (Cartesian, x fastest). Voxels outside the sector are `T::default()` (zero).
    pub fn convert<T: Quantize>(&self, beams: &[f32], out: &mut [T]) {
        let [nx, ny, _] = self.layout.dims.map(|d| d as usize);
        let g = &self.grid;
        assert_eq!(beams.len(), g.len(), "beam data does not match the grid");
        let apex = self.layout.geometry.apex_mm;
        let sp = self.layout.spacing;
        let (r_min, r_max) = (
            self.layout.geometry.depth_min_mm,
            self.layout.geometry.depth_max_mm,
        );
        let inv_dr = 1.0 / g.dr();
        let (n_r, n_az) = (g.n_r, g.n_az);
        let stride_j = n_az;
        let stride_k = n_az * g.n_el;
        out.par_chunks_mut(nx * ny)
            .enumerate()
            .for_each(|(z, slice)| {
                let rz = z as f32 * sp[2] - apex[2];
                let az_row = &self.az_index[nx * z..nx * (z + 1)];
                let el_row = &self.el_index[ny * z..ny * (z + 1)];
                for y in 0..ny {
                    let fj = el_row[y];
                    let row = &mut slice[nx * y..nx * (y + 1)];
                    if fj < 0.0 {
                        row.fill(T::default());
                        continue;
                    }
                    let ry = y as f32 * sp[1] - apex[1];
                    let j0 = (fj as usize).min(g.n_el - 2);
                    let wj = fj - j0 as f32;
                    for (x, o) in row.iter_mut().enumerate() {
                        let fi = az_row[x];
                        if fi < 0.0 {
                            *o = T::default();
                            continue;
                        }
                        let rx = x as f32 * sp[0] - apex[0];
                        // Same expression as AcousticGeometry::contains.
                        let r = (rx * rx + ry * ry + rz * rz).sqrt();
                        if !(r_min..=r_max).contains(&r) {
                            *o = T::default();
                            continue;
                        }
                        let fk = ((r - r_min) * inv_dr).clamp(0.0, (n_r - 1) as f32);
                        let k0 = (fk as usize).min(n_r - 2);
                        let wk = fk - k0 as f32;
                        let i0 = (fi as usize).min(n_az - 2);
                        let wi = fi - i0 as f32;
                        let b = i0 + stride_j * j0 + stride_k * k0;
                        let lerp = |a: f32, c: f32, w: f32| a + (c - a) * w;
                        // Interpolate along azimuth first: those neighbours are adjacent.
                        let at = |o: usize| lerp(beams[b + o], beams[b + o + 1], wi);
                        let v00 = at(0);
                        let v10 = at(stride_j);
                        let v01 = at(stride_k);
                        let v11 = at(stride_j + stride_k);
                        let v = lerp(lerp(v00, v10, wj), lerp(v01, v11, wj), wk);
                        *o = T::from_unit(v);
                    }
                }
            });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_box_holds_sector_and_apex_is_top_centre() {
        let l = Layout::new([33, 33, 33], &SectorParams::default());
        let e = [
            32.0 * l.spacing[0],
            32.0 * l.spacing[1],
            32.0 * l.spacing[2],
        ];
        assert!((e[2] - 150.0).abs() < 1e-3);
        assert!((l.geometry.apex_mm[0] - 0.5 * e[0]).abs() < 1e-3);
        assert!((e[0] - 2.0 * 150.0 * (37.5f32).to_radians().sin()).abs() < 1e-2);
    }

    #[test]
    fn beam_sample_positions_lie_in_sector() {
        let s = SectorParams::default();
        let l = Layout::new([32, 32, 32], &s);
        let g = BeamGrid::new(&l, &s);
        assert_eq!((g.n_az, g.n_el, g.n_r), (16, 16, 32));
        let shrink = |p: [f32; 3]| -> [f32; 3] {
            // nudge inwards by a hair so rounding at the very edge does not matter
            let a = g.apex_mm;
            std::array::from_fn(|c| a[c] + (p[c] - a[c]) * 0.999)
        };
        for &(k, i, j) in &[(1, 1, 1), (30, 14, 14), (16, 12, 5)] {
            let p = g.sample_mm(k, i, j);
            assert!(l.geometry.contains(shrink(p)), "{k} {i} {j} {p:?}");
        }
    }
}
