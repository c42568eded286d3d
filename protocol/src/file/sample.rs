//! Stored sample types and the rule that brings them to the product's three voxel types.
//!
//! Files hold any of ten scalar types; a [`Volume`](crate::Volume) holds u8, u16 or f32
//! (normalised intensities). The rule, in order:
//!
//! 1. A window given by the user (`--window LO,HI`) maps `[LO, HI]` linearly onto the target
//!    type's range for every stored type.
//! 2. Otherwise uint8 and uint16 are kept as stored (0 → 0, the type's maximum → 1: the
//!    convention of the wire formats), and float/double whose finite values all lie in `[0, 1]`
//!    are kept by value (they already are normalised intensities).
//! 3. Otherwise the window the file declares (NRRD `min`/`max`, MetaImage
//!    `ElementMin`/`ElementMax`), else the stored range (smallest to largest finite sample over
//!    every frame of the file, so a sequence does not flicker), is mapped onto the target range.
//!
//! Values outside the window clamp to its ends (never wrap); non-finite samples become 0.
//! Targets: int8 → u8; int16 and every 32- and 64-bit integer → u16; float and double → f32.

use std::fmt;
use std::str::FromStr;

use crate::{ScalarType, Voxels};

/// The scalar type of a file's samples.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum SampleType {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl SampleType {
    pub const ALL: [SampleType; 10] = [
        SampleType::I8,
        SampleType::U8,
        SampleType::I16,
        SampleType::U16,
        SampleType::I32,
        SampleType::U32,
        SampleType::I64,
        SampleType::U64,
        SampleType::F32,
        SampleType::F64,
    ];

    /// Bytes per sample.
    pub const fn size(self) -> usize {
        match self {
            SampleType::I8 | SampleType::U8 => 1,
            SampleType::I16 | SampleType::U16 => 2,
            SampleType::I32 | SampleType::U32 | SampleType::F32 => 4,
            SampleType::I64 | SampleType::U64 | SampleType::F64 => 8,
        }
    }

    /// The NRRD name (what pynrrd and Teem write).
    pub const fn name(self) -> &'static str {
        match self {
            SampleType::I8 => "int8",
            SampleType::U8 => "uint8",
            SampleType::I16 => "int16",
            SampleType::U16 => "uint16",
            SampleType::I32 => "int32",
            SampleType::U32 => "uint32",
            SampleType::I64 => "int64",
            SampleType::U64 => "uint64",
            SampleType::F32 => "float",
            SampleType::F64 => "double",
        }
    }

    pub const fn is_float(self) -> bool {
        matches!(self, SampleType::F32 | SampleType::F64)
    }

    /// The in-memory type this stored type becomes.
    pub const fn target(self) -> ScalarType {
        match self {
            SampleType::I8 | SampleType::U8 => ScalarType::U8,
            SampleType::F32 | SampleType::F64 => ScalarType::F32,
            _ => ScalarType::U16,
        }
    }

    /// The stored type that holds a voxel type exactly (what the writers write).
    pub const fn of(s: ScalarType) -> SampleType {
        match s {
            ScalarType::U8 => SampleType::U8,
            ScalarType::U16 => SampleType::U16,
            ScalarType::F32 => SampleType::F32,
        }
    }

    /// Whether it passes through unchanged when no window is given.
    const fn kept_as_stored(self) -> bool {
        matches!(self, SampleType::U8 | SampleType::U16)
    }
}

impl fmt::Display for SampleType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An intensity window: `lo` maps to 0, `hi` to the target type's maximum.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Window {
    pub lo: f64,
    pub hi: f64,
}

impl Window {
    /// Both ends finite, `lo < hi`.
    pub fn new(lo: f64, hi: f64) -> Result<Window, String> {
        if lo.is_finite() && hi.is_finite() && lo < hi {
            Ok(Window { lo, hi })
        } else {
            Err(format!(
                "window [{lo}, {hi}] needs two finite numbers, the low one first"
            ))
        }
    }

    /// A stored range `[min, max]` as a window; a constant volume (min = max) gets a unit-wide
    /// window centred on its value, so it maps to mid-grey instead of dividing by zero.
    pub fn from_range(min: f64, max: f64) -> Window {
        if max > min {
            Window { lo: min, hi: max }
        } else {
            Window {
                lo: min - 0.5,
                hi: min + 0.5,
            }
        }
    }
}

impl FromStr for Window {
    type Err = String;
    /// `LO,HI` (also `LO:HI`), e.g. `-1024,3071`.
    fn from_str(s: &str) -> Result<Window, String> {
        let (a, b) = s
            .split_once([',', ':'])
            .ok_or_else(|| format!("window {s:?}: expected LO,HI such as -1024,3071"))?;
        let p = |v: &str| {
            v.trim()
                .parse::<f64>()
                .map_err(|e| format!("window {s:?}: {v:?} is not a number ({e})"))
        };
        Window::new(p(a)?, p(b)?)
    }
}

impl fmt::Display for Window {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "[{}, {}]", self.lo, self.hi)
    }
}

/// Where a window came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WindowSource {
    /// Given by the user (command line).
    Given,
    /// Declared in the file.
    File,
    /// The smallest and largest stored sample.
    StoredRange,
}

impl WindowSource {
    pub const fn name(self) -> &'static str {
        match self {
            WindowSource::Given => "given",
            WindowSource::File => "declared in the file",
            WindowSource::StoredRange => "stored range",
        }
    }
}

/// How the samples became voxels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Intensity {
    /// Kept as stored (u8, u16; float already in `[0, 1]`).
    AsStored,
    Window {
        window: Window,
        source: WindowSource,
    },
}

/// The rule applied to one file: its stored type, the voxel type, and the mapping.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IntensityMapping {
    pub stored: SampleType,
    pub target: ScalarType,
    pub intensity: Intensity,
}

impl fmt::Display for IntensityMapping {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.intensity {
            Intensity::AsStored => write!(f, "{} kept as stored ({})", self.stored, self.target),
            Intensity::Window { window, source } => write!(
                f,
                "{} → {} through the window {window} ({})",
                self.stored,
                self.target,
                source.name()
            ),
        }
    }
}

/// Whether [`choose`] needs the stored range to decide.
pub fn needs_range(stored: SampleType, given: Option<Window>, file: Option<Window>) -> bool {
    given.is_none() && (stored.is_float() || (!stored.kept_as_stored() && file.is_none()))
}

/// Applies the rule of this module. `range` is the finite `[min, max]` over every frame (None
/// when it was not needed or no sample is finite).
pub fn choose(
    stored: SampleType,
    given: Option<Window>,
    file: Option<Window>,
    range: Option<(f64, f64)>,
) -> IntensityMapping {
    let target = stored.target();
    let window = |window, source| IntensityMapping {
        stored,
        target,
        intensity: Intensity::Window { window, source },
    };
    let as_stored = IntensityMapping {
        stored,
        target,
        intensity: Intensity::AsStored,
    };
    if let Some(w) = given {
        return window(w, WindowSource::Given);
    }
    if stored.kept_as_stored() {
        return as_stored;
    }
    if stored.is_float() {
        match range {
            None => return as_stored,
            Some((lo, hi)) if lo >= 0.0 && hi <= 1.0 => return as_stored,
            _ => {}
        }
    }
    if let Some(w) = file {
        return window(w, WindowSource::File);
    }
    match range {
        Some((lo, hi)) => window(Window::from_range(lo, hi), WindowSource::StoredRange),
        // No finite sample at all: everything maps to 0 whatever the window.
        None => window(Window { lo: 0.0, hi: 1.0 }, WindowSource::StoredRange),
    }
}

/// One stored sample type, decoded from bytes.
trait Sample: Copy {
    const SIZE: usize;
    fn read(b: &[u8], big: bool) -> Self;
    fn to_f64(self) -> f64;
}

macro_rules! sample {
    ($t:ty) => {
        impl Sample for $t {
            const SIZE: usize = std::mem::size_of::<$t>();
            #[inline]
            fn read(b: &[u8], big: bool) -> Self {
                let mut a = [0u8; std::mem::size_of::<$t>()];
                a.copy_from_slice(&b[..Self::SIZE]);
                if big {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                }
            }
            #[inline]
            fn to_f64(self) -> f64 {
                self as f64
            }
        }
    };
}
sample!(i8);
sample!(u8);
sample!(i16);
sample!(u16);
sample!(i32);
sample!(u32);
sample!(i64);
sample!(u64);
sample!(f32);
sample!(f64);

/// Calls `$f::<T>(...)` with `T` the Rust type of a [`SampleType`].
macro_rules! dispatch {
    ($s:expr, $f:ident ( $($a:expr),* )) => {
        match $s {
            SampleType::I8 => $f::<i8>($($a),*),
            SampleType::U8 => $f::<u8>($($a),*),
            SampleType::I16 => $f::<i16>($($a),*),
            SampleType::U16 => $f::<u16>($($a),*),
            SampleType::I32 => $f::<i32>($($a),*),
            SampleType::U32 => $f::<u32>($($a),*),
            SampleType::I64 => $f::<i64>($($a),*),
            SampleType::U64 => $f::<u64>($($a),*),
            SampleType::F32 => $f::<f32>($($a),*),
            SampleType::F64 => $f::<f64>($($a),*),
        }
    };
}

fn range_of<T: Sample>(bytes: &[u8], big: bool) -> Option<(f64, f64)> {
    let mut lo = f64::INFINITY;
    let mut hi = f64::NEG_INFINITY;
    for c in bytes.chunks_exact(T::SIZE) {
        let v = T::read(c, big).to_f64();
        if v.is_finite() {
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    (lo <= hi).then_some((lo, hi))
}

/// The finite `[min, max]` of stored samples (None when none is finite).
pub fn stored_range(stored: SampleType, bytes: &[u8], big: bool) -> Option<(f64, f64)> {
    dispatch!(stored, range_of(bytes, big))
}

/// Merges two ranges.
pub fn merge_range(a: Option<(f64, f64)>, b: Option<(f64, f64)>) -> Option<(f64, f64)> {
    match (a, b) {
        (Some(a), Some(b)) => Some((a.0.min(b.0), a.1.max(b.1))),
        (a, None) => a,
        (None, b) => b,
    }
}

fn windowed<T: Sample>(bytes: &[u8], big: bool, w: Window, target: ScalarType) -> Voxels {
    let scale = 1.0 / (w.hi - w.lo);
    let unit = |c: &[u8]| {
        let v = T::read(c, big).to_f64();
        if v.is_finite() {
            ((v - w.lo) * scale).clamp(0.0, 1.0)
        } else {
            0.0
        }
    };
    let it = bytes.chunks_exact(T::SIZE);
    match target {
        ScalarType::U8 => Voxels::U8(it.map(|c| (unit(c) * 255.0).round() as u8).collect()),
        ScalarType::U16 => Voxels::U16(it.map(|c| (unit(c) * 65535.0).round() as u16).collect()),
        ScalarType::F32 => Voxels::F32(it.map(|c| unit(c) as f32).collect()),
    }
}

fn by_value<T: Sample>(bytes: &[u8], big: bool) -> Vec<f32> {
    bytes
        .chunks_exact(T::SIZE)
        .map(|c| T::read(c, big).to_f64() as f32)
        .collect()
}

/// Turns one frame of stored samples into voxels by `mapping`.
pub fn to_voxels(mapping: &IntensityMapping, bytes: Vec<u8>, big: bool) -> Voxels {
    let stored = mapping.stored;
    match mapping.intensity {
        Intensity::Window { window, .. } => {
            dispatch!(stored, windowed(&bytes, big, window, mapping.target))
        }
        Intensity::AsStored => match stored {
            SampleType::U8 => Voxels::U8(bytes),
            SampleType::U16 => {
                Voxels::U16(bytes.chunks_exact(2).map(|c| u16::read(c, big)).collect())
            }
            SampleType::F32 => Voxels::F32(by_value::<f32>(&bytes, big)),
            SampleType::F64 => Voxels::F32(by_value::<f64>(&bytes, big)),
            // `choose` never keeps another type as stored; map its full range if asked to.
            other => dispatch!(
                other,
                windowed(&bytes, big, Window { lo: 0.0, hi: 1.0 }, mapping.target)
            ),
        },
    }
}

/// Voxels as little-endian bytes of their own type (what the writers store).
pub fn voxel_bytes(v: &Voxels) -> Vec<u8> {
    match v {
        Voxels::U8(d) => d.clone(),
        Voxels::U16(d) => d.iter().flat_map(|x| x.to_le_bytes()).collect(),
        Voxels::F32(d) => d.iter().flat_map(|x| x.to_le_bytes()).collect(),
    }
}

/// Appends `v` as little-endian bytes to `out` (no intermediate copy of the whole volume).
pub fn extend_voxel_bytes(out: &mut Vec<u8>, v: &Voxels) {
    match v {
        Voxels::U8(d) => out.extend_from_slice(d),
        Voxels::U16(d) => d
            .iter()
            .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
        Voxels::F32(d) => d
            .iter()
            .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rule_order() {
        let g = Window::new(-100.0, 100.0).unwrap();
        let f = Window::new(0.0, 10.0).unwrap();
        // A given window wins for every type, u8 included.
        let m = choose(SampleType::U8, Some(g), None, None);
        assert_eq!(
            m.intensity,
            Intensity::Window {
                window: g,
                source: WindowSource::Given
            }
        );
        assert_eq!(
            choose(SampleType::U16, None, Some(f), None).intensity,
            Intensity::AsStored
        );
        // Floats in [0, 1] by value, else file, else stored range.
        assert_eq!(
            choose(SampleType::F32, None, Some(f), Some((0.0, 1.0))).intensity,
            Intensity::AsStored
        );
        assert_eq!(
            choose(SampleType::F64, None, Some(f), Some((-3.0, 1.0))).intensity,
            Intensity::Window {
                window: f,
                source: WindowSource::File
            }
        );
        let m = choose(SampleType::I16, None, None, Some((-1024.0, 3071.0)));
        assert_eq!(m.target, ScalarType::U16);
        assert_eq!(
            m.intensity,
            Intensity::Window {
                window: Window::new(-1024.0, 3071.0).unwrap(),
                source: WindowSource::StoredRange
            }
        );
        assert!(needs_range(SampleType::I16, None, None));
        assert!(!needs_range(SampleType::I16, None, Some(f)));
        assert!(needs_range(SampleType::F32, None, Some(f)));
        assert!(!needs_range(SampleType::U16, None, None));
    }

    #[test]
    fn windowed_int16_clamps_and_keeps_order() {
        let vals: [i16; 5] = [-2000, -1024, 0, 3071, 4000];
        let bytes: Vec<u8> = vals.iter().flat_map(|v| v.to_be_bytes()).collect();
        let m = choose(
            SampleType::I16,
            Some(Window::new(-1024.0, 3071.0).unwrap()),
            None,
            None,
        );
        let Voxels::U16(v) = to_voxels(&m, bytes, true) else {
            panic!()
        };
        assert_eq!(v[0], 0);
        assert_eq!(v[1], 0);
        assert_eq!(v[3], 65535);
        assert_eq!(v[4], 65535);
        assert_eq!(v[2], (1024.0f64 / 4095.0 * 65535.0).round() as u16);
    }

    #[test]
    fn stored_range_of_int16_is_injective() {
        // Every distinct value of a 16-bit range stays distinct after the mapping.
        let vals: Vec<i16> = (-32768..=32767).step_by(7).collect();
        let bytes: Vec<u8> = vals.iter().flat_map(|v| v.to_le_bytes()).collect();
        let r = stored_range(SampleType::I16, &bytes, false);
        let m = choose(SampleType::I16, None, None, r);
        let Voxels::U16(v) = to_voxels(&m, bytes, false) else {
            panic!()
        };
        assert!(v.windows(2).all(|w| w[0] < w[1]));
        assert_eq!((v[0], *v.last().unwrap()), (0, 65535));
    }

    #[test]
    fn non_finite_and_constant_volumes() {
        let bytes: Vec<u8> = [f64::NAN, 5.0, f64::INFINITY]
            .iter()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let r = stored_range(SampleType::F64, &bytes, false);
        assert_eq!(r, Some((5.0, 5.0)));
        let m = choose(SampleType::F64, None, None, r);
        assert_eq!(
            to_voxels(&m, bytes, false),
            Voxels::F32(vec![0.0, 0.5, 0.0])
        );
    }

    #[test]
    fn window_parsing() {
        assert_eq!(
            "-1024,3071".parse::<Window>(),
            Ok(Window {
                lo: -1024.0,
                hi: 3071.0
            })
        );
        assert!("5,5".parse::<Window>().is_err());
        assert!("a,b".parse::<Window>().is_err());
        assert!("nan:1".parse::<Window>().is_err());
    }
}
