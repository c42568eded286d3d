//! The one in-memory volume type of the workspace.
//!
//! Everything that moves a volume — the codecs, the simulator, the renderer, the server — moves a
//! [`Volume`]. Its fields are public data; the invariants that matter (voxel count equals the
//! product of the dimensions, spacing positive and finite) are checked by [`Volume::new`] and
//! [`Volume::validate`], which every decoder calls before handing a volume on.
//!
//! Geometry conventions:
//! - voxels are stored x fastest, then y, then z: index `x + dims[0] * (y + dims[1] * z)`;
//! - *volume coordinates* are millimetres with voxel `(i, j, k)` at `(i·sx, j·sy, k·sz)`;
//! - [`Volume::transform`] maps volume coordinates to world coordinates (millimetres, in the
//!   declared [`CoordinateFrame`]); it is a rigid transform (rotation and translation, no scale:
//!   the scale lives in [`Volume::spacing`]). Row-major, last row `[0, 0, 0, 1]`.

use glam::{DMat3, DVec3};
use thiserror::Error;

/// The identity volume-to-world transform.
pub const IDENTITY_TRANSFORM: [[f32; 4]; 4] = [
    [1.0, 0.0, 0.0, 0.0],
    [0.0, 1.0, 0.0, 0.0],
    [0.0, 0.0, 1.0, 0.0],
    [0.0, 0.0, 0.0, 1.0],
];

/// Scalar type of the voxels as held in memory.
///
/// The wire formats may carry more types (OpenIGTLink has eight); decoders convert them to one of
/// these with the rule documented in `protocol/README.md`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ScalarType {
    U8,
    U16,
    F32,
}

impl ScalarType {
    /// Bytes per voxel.
    pub const fn size(self) -> usize {
        match self {
            ScalarType::U8 => 1,
            ScalarType::U16 => 2,
            ScalarType::F32 => 4,
        }
    }

    pub const fn name(self) -> &'static str {
        match self {
            ScalarType::U8 => "u8",
            ScalarType::U16 => "u16",
            ScalarType::F32 => "f32",
        }
    }
}

impl std::fmt::Display for ScalarType {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The voxels of a volume, one variant per [`ScalarType`].
///
/// `F32` voxels are taken to be normalised intensities: the renderer clamps them to `[0, 1]`.
/// Non-finite values are replaced by 0 with [`Volume::sanitize_non_finite`] at ingest.
#[derive(Clone, PartialEq)]
pub enum Voxels {
    U8(Vec<u8>),
    U16(Vec<u16>),
    F32(Vec<f32>),
}

impl std::fmt::Debug for Voxels {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never dump millions of voxels into a log line.
        write!(f, "Voxels::{}[{}]", self.scalar_type(), self.len())
    }
}

impl Voxels {
    pub fn scalar_type(&self) -> ScalarType {
        match self {
            Voxels::U8(_) => ScalarType::U8,
            Voxels::U16(_) => ScalarType::U16,
            Voxels::F32(_) => ScalarType::F32,
        }
    }

    /// Number of voxels.
    pub fn len(&self) -> usize {
        match self {
            Voxels::U8(v) => v.len(),
            Voxels::U16(v) => v.len(),
            Voxels::F32(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Size of the voxel payload in bytes.
    pub fn byte_len(&self) -> usize {
        self.len() * self.scalar_type().size()
    }

    /// Voxel `i` normalised to `[0, 1]`: u8 / 255, u16 / 65535, f32 clamped (NaN → 0).
    #[inline]
    pub fn normalized(&self, i: usize) -> f32 {
        match self {
            Voxels::U8(v) => f32::from(v[i]) * (1.0 / 255.0),
            Voxels::U16(v) => f32::from(v[i]) * (1.0 / 65535.0),
            Voxels::F32(v) => {
                let x = v[i];
                if x.is_nan() { 0.0 } else { x.clamp(0.0, 1.0) }
            }
        }
    }
}

/// World coordinate frame a transform is declared in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum CoordinateFrame {
    /// Right, anterior, superior (3D Slicer's world frame).
    #[default]
    Ras,
    /// Left, posterior, superior (DICOM's patient frame).
    Lps,
}

/// Geometry of a pyramidal ultrasound sector, for data acquired on a beam grid.
///
/// Angles are full opening angles in radians; depths are millimetres from the apex along the
/// beam. The apex is given in volume coordinates (millimetres). The beam axis is volume +z, the
/// azimuth (lateral) angle opens in the x–z plane and the elevation angle in the y–z plane.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AcousticGeometry {
    pub azimuth_rad: f32,
    pub elevation_rad: f32,
    pub depth_min_mm: f32,
    pub depth_max_mm: f32,
    pub apex_mm: [f32; 3],
}

impl AcousticGeometry {
    /// The geometry as the wire and the files write it: azimuth, elevation, depth min, depth
    /// max, apex x, y, z.
    pub fn fields(&self) -> [f32; 7] {
        let [x, y, z] = self.apex_mm;
        [
            self.azimuth_rad,
            self.elevation_rad,
            self.depth_min_mm,
            self.depth_max_mm,
            x,
            y,
            z,
        ]
    }

    /// The inverse of [`AcousticGeometry::fields`].
    pub fn from_fields(
        [
            azimuth_rad,
            elevation_rad,
            depth_min_mm,
            depth_max_mm,
            x,
            y,
            z,
        ]: [f32; 7],
    ) -> Self {
        AcousticGeometry {
            azimuth_rad,
            elevation_rad,
            depth_min_mm,
            depth_max_mm,
            apex_mm: [x, y, z],
        }
    }

    /// Whether a point in volume coordinates (millimetres) lies inside the sector.
    pub fn contains(&self, p_mm: [f32; 3]) -> bool {
        let rel = [
            p_mm[0] - self.apex_mm[0],
            p_mm[1] - self.apex_mm[1],
            p_mm[2] - self.apex_mm[2],
        ];
        let r = (rel[0] * rel[0] + rel[1] * rel[1] + rel[2] * rel[2]).sqrt();
        if !(self.depth_min_mm..=self.depth_max_mm).contains(&r) || rel[2] <= 0.0 {
            return false;
        }
        let az = rel[0].atan2(rel[2]).abs();
        let el = rel[1].atan2(rel[2]).abs();
        az <= 0.5 * self.azimuth_rad && el <= 0.5 * self.elevation_rad
    }

    fn validate(&self) -> Result<(), VolumeError> {
        let ok = self.azimuth_rad.is_finite()
            && self.elevation_rad.is_finite()
            && self.azimuth_rad > 0.0
            && self.elevation_rad > 0.0
            && self.azimuth_rad < std::f32::consts::PI
            && self.elevation_rad < std::f32::consts::PI
            && self.depth_min_mm.is_finite()
            && self.depth_max_mm.is_finite()
            && self.depth_min_mm >= 0.0
            && self.depth_max_mm > self.depth_min_mm
            && self.apex_mm.iter().all(|v| v.is_finite());
        if ok {
            Ok(())
        } else {
            Err(VolumeError::Geometry(format!(
                "acoustic geometry out of range: angles must be in (0, π), 0 ≤ depth_min < depth_max, all finite; got {self:?}"
            )))
        }
    }
}

/// Why a volume is not well formed.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum VolumeError {
    #[error("dimensions {dims:?} hold {expected} voxels but {actual} were given")]
    VoxelCount {
        dims: [u32; 3],
        expected: u64,
        actual: usize,
    },
    #[error("dimension {axis} is zero: every axis needs at least one voxel")]
    ZeroDimension { axis: usize },
    #[error("spacing {0:?} must be finite and positive on every axis")]
    Spacing([f32; 3]),
    #[error("transform must be finite with last row [0, 0, 0, 1]: {0:?}")]
    Transform([[f32; 4]; 4]),
    #[error("{0}")]
    Geometry(String),
}

/// One volume of a stream, as it travels through the whole product.
#[derive(Debug, Clone, PartialEq)]
pub struct Volume {
    /// Stream / device name (OpenIGTLink device name, native stream id as text).
    pub stream: String,
    /// Sequence number within the stream, from the sender.
    pub sequence: u64,
    /// Acquisition time in microseconds since the Unix epoch (sender's clock).
    pub timestamp_us: u64,
    /// Voxels along x, y, z.
    pub dims: [u32; 3],
    /// Voxel spacing in millimetres along x, y, z.
    pub spacing: [f32; 3],
    /// Volume coordinates (mm) → world coordinates (mm), row-major, rigid.
    pub transform: [[f32; 4]; 4],
    /// The frame `transform` is declared in.
    pub frame: CoordinateFrame,
    /// Pyramidal sector geometry, when the data came from a beam grid.
    pub acoustic: Option<AcousticGeometry>,
    pub voxels: Voxels,
}

impl Volume {
    /// A volume with unit spacing, identity transform, RAS, no sector, stream "", sequence 0.
    pub fn new(dims: [u32; 3], voxels: Voxels) -> Result<Self, VolumeError> {
        let v = Volume {
            stream: String::new(),
            sequence: 0,
            timestamp_us: 0,
            dims,
            spacing: [1.0; 3],
            transform: IDENTITY_TRANSFORM,
            frame: CoordinateFrame::Ras,
            acoustic: None,
            voxels,
        };
        v.validate()?;
        Ok(v)
    }

    /// Checks the invariants the rest of the product relies on.
    pub fn validate(&self) -> Result<(), VolumeError> {
        if let Some(axis) = self.dims.iter().position(|&d| d == 0) {
            return Err(VolumeError::ZeroDimension { axis });
        }
        let expected = self.voxel_count();
        if expected != self.voxels.len() as u64 {
            return Err(VolumeError::VoxelCount {
                dims: self.dims,
                expected,
                actual: self.voxels.len(),
            });
        }
        if !self.spacing.iter().all(|s| s.is_finite() && *s > 0.0) {
            return Err(VolumeError::Spacing(self.spacing));
        }
        let t = &self.transform;
        let finite = t.iter().flatten().all(|v| v.is_finite());
        if !finite || t[3] != [0.0, 0.0, 0.0, 1.0] {
            return Err(VolumeError::Transform(self.transform));
        }
        if let Some(g) = &self.acoustic {
            g.validate()?;
        }
        Ok(())
    }

    /// Product of the dimensions (u64: cannot overflow for u32 axes up to 2^21 each).
    pub fn voxel_count(&self) -> u64 {
        self.dims.iter().map(|&d| u64::from(d)).product()
    }

    pub fn scalar_type(&self) -> ScalarType {
        self.voxels.scalar_type()
    }

    /// Size of the voxel payload in bytes.
    pub fn byte_len(&self) -> usize {
        self.voxels.byte_len()
    }

    /// Linear index of voxel `(x, y, z)`.
    #[inline]
    pub fn index(&self, x: u32, y: u32, z: u32) -> usize {
        x as usize + self.dims[0] as usize * (y as usize + self.dims[1] as usize * z as usize)
    }

    /// Voxel `(x, y, z)` normalised to `[0, 1]` (see [`Voxels::normalized`]).
    #[inline]
    pub fn normalized_at(&self, x: u32, y: u32, z: u32) -> f32 {
        self.voxels.normalized(self.index(x, y, z))
    }

    /// All voxels normalised to `[0, 1]` as f32, in storage order.
    pub fn to_normalized_f32(&self) -> Vec<f32> {
        (0..self.voxels.len())
            .map(|i| self.voxels.normalized(i))
            .collect()
    }

    /// Replaces NaN and ±Inf f32 voxels by 0 and returns how many were replaced.
    /// Integer volumes are left alone (they cannot hold non-finite values).
    pub fn sanitize_non_finite(&mut self) -> usize {
        match &mut self.voxels {
            Voxels::F32(v) => {
                let mut n = 0;
                for x in v.iter_mut().filter(|x| !x.is_finite()) {
                    *x = 0.0;
                    n += 1;
                }
                n
            }
            _ => 0,
        }
    }

    /// The 3×3 part of [`Volume::transform`] (its columns: the world directions of the axes)
    /// and its translation (mm).
    fn rotation_translation(&self) -> (DMat3, DVec3) {
        let t = &self.transform;
        let col = |c: usize| DVec3::new(t[0][c].into(), t[1][c].into(), t[2][c].into());
        (DMat3::from_cols(col(0), col(1), col(2)), col(3))
    }

    /// Voxel spacing (mm) as a vector.
    fn spacing_mm(&self) -> DVec3 {
        DVec3::from_array(self.spacing.map(f64::from))
    }

    /// World position (millimetres, in [`Volume::frame`]) of the continuous voxel index `idx`
    /// (voxel `(i, j, k)` at integer `idx`): `transform · (idx · spacing)`.
    pub fn index_to_world(&self, idx: DVec3) -> DVec3 {
        let (m, t) = self.rotation_translation();
        m * (idx * self.spacing_mm()) + t
    }

    /// World direction (unit length) of the volume's axis `axis` (0 = i, 1 = j, 2 = k).
    pub fn axis_world(&self, axis: usize) -> DVec3 {
        let col = self.rotation_translation().0.col(axis);
        col.try_normalize().unwrap_or(col)
    }

    /// The continuous voxel index of world position `w` (the inverse of
    /// [`Volume::index_to_world`]); `None` when the transform's 3×3 part is singular (a valid
    /// volume's is a rotation).
    pub fn world_to_index(&self, w: DVec3) -> Option<DVec3> {
        let (m, t) = self.rotation_translation();
        let det = m.determinant();
        if !det.is_finite() || det.abs() < 1e-12 {
            return None;
        }
        Some(m.inverse() * (w - t) / self.spacing_mm())
    }

    /// Physical extent in millimetres (voxel centre to voxel centre) along each axis.
    pub fn extent_mm(&self) -> [f32; 3] {
        std::array::from_fn(|a| (self.dims[a].saturating_sub(1)) as f32 * self.spacing[a])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn new_checks_voxel_count_and_zero_dims() {
        assert!(Volume::new([2, 2, 2], Voxels::U8(vec![0; 8])).is_ok());
        assert_eq!(
            Volume::new([2, 2, 2], Voxels::U8(vec![0; 7])),
            Err(VolumeError::VoxelCount {
                dims: [2, 2, 2],
                expected: 8,
                actual: 7
            })
        );
        assert_eq!(
            Volume::new([2, 0, 2], Voxels::U8(vec![])),
            Err(VolumeError::ZeroDimension { axis: 1 })
        );
    }

    #[test]
    fn normalization_rules() {
        let v = Voxels::U8(vec![0, 255, 51]);
        assert_eq!(v.normalized(1), 1.0);
        assert!((v.normalized(2) - 0.2).abs() < 1e-7);
        let v = Voxels::U16(vec![65535, 0]);
        assert_eq!(v.normalized(0), 1.0);
        let v = Voxels::F32(vec![f32::NAN, 2.0, -1.0, 0.5]);
        assert_eq!([0, 1, 2, 3].map(|i| v.normalized(i)), [0.0, 1.0, 0.0, 0.5]);
    }

    #[test]
    fn sanitize_counts_and_zeroes_non_finite() {
        let mut v = Volume::new(
            [4, 1, 1],
            Voxels::F32(vec![f32::NAN, f32::INFINITY, 0.25, f32::NEG_INFINITY]),
        )
        .unwrap();
        assert_eq!(v.sanitize_non_finite(), 3);
        assert_eq!(v.voxels, Voxels::F32(vec![0.0, 0.0, 0.25, 0.0]));
    }

    #[test]
    fn sector_contains() {
        let g = AcousticGeometry {
            azimuth_rad: 60f32.to_radians(),
            elevation_rad: 60f32.to_radians(),
            depth_min_mm: 10.0,
            depth_max_mm: 100.0,
            apex_mm: [50.0, 50.0, 0.0],
        };
        assert!(g.contains([50.0, 50.0, 50.0]));
        assert!(!g.contains([50.0, 50.0, 5.0])); // above depth_min
        assert!(!g.contains([50.0, 50.0, 101.0]));
        assert!(!g.contains([90.0, 50.0, 40.0])); // 45° > 30° half-angle
        assert!(g.contains([65.0, 50.0, 40.0])); // ~20.6°
    }

    #[test]
    fn index_world_round_trip_with_rotation_and_spacing() {
        let mut v = Volume::new([4, 5, 6], Voxels::U8(vec![0; 120])).unwrap();
        v.spacing = [0.5, 1.0, 2.0];
        // 30° about z, then a translation.
        let (c, s) = (30f32.to_radians().cos(), 30f32.to_radians().sin());
        v.transform = [
            [c, -s, 0.0, 10.0],
            [s, c, 0.0, -4.0],
            [0.0, 0.0, 1.0, 2.5],
            [0.0, 0.0, 0.0, 1.0],
        ];
        let idx = DVec3::new(2.0, 0.0, 1.0);
        let w = v.index_to_world(idx);
        let (c, s) = (f64::from(c), f64::from(s));
        let want = DVec3::new(10.0 + c * 1.0, -4.0 + s * 1.0, 2.5 + 2.0);
        assert!(w.abs_diff_eq(want, 1e-9), "{w:?}");
        let back = v.world_to_index(w).unwrap();
        assert!(back.abs_diff_eq(idx, 1e-9), "{back:?}");
        let x = v.axis_world(0);
        assert!((x.x - c).abs() < 1e-6 && (x.y - s).abs() < 1e-6 && x.z == 0.0);
        v.transform[0] = [0.0; 4];
        assert_eq!(v.world_to_index(w), None);
    }

    #[test]
    fn validate_rejects_bad_spacing_and_transform() {
        let mut v = Volume::new([1, 1, 1], Voxels::U8(vec![0])).unwrap();
        v.spacing = [1.0, 0.0, 1.0];
        assert!(matches!(v.validate(), Err(VolumeError::Spacing(_))));
        v.spacing = [1.0; 3];
        v.transform[3][0] = 1.0;
        assert!(matches!(v.validate(), Err(VolumeError::Transform(_))));
    }
}
