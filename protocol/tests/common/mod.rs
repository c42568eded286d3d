//! Helpers shared by the protocol tests: the strategies both wire formats' property tests draw
//! volumes from, the kind of a decode error (for their tables of malformed messages), and for
//! the file tests deterministic volumes and a scratch folder per test.
#![allow(dead_code)]

use std::path::PathBuf;

use proptest::prelude::*;
use protocol::{CoordinateFrame, DecodeError, ScalarType, Volume, Voxels};

/// Asserts that `e` is a [`DecodeError::Invalid`] whose message names `needle`.
pub fn assert_invalid_naming(e: &DecodeError, needle: &str) {
    assert!(
        matches!(e, DecodeError::Invalid(m) if m.contains(needle)),
        "{e}"
    );
}

/// `n` voxels of a random scalar type (u8, u16 or f32 in [-1, 2)).
pub fn arb_voxels(n: usize) -> BoxedStrategy<Voxels> {
    prop_oneof![
        prop::collection::vec(any::<u8>(), n).prop_map(Voxels::U8),
        prop::collection::vec(any::<u16>(), n).prop_map(Voxels::U16),
        prop::collection::vec(-1.0f32..2.0, n).prop_map(Voxels::F32),
    ]
    .boxed()
}

/// Small dimensions (at most 4 × 4 × 3 voxels).
pub fn arb_dims() -> impl Strategy<Value = [u32; 3]> {
    (1u32..5, 1u32..5, 1u32..4).prop_map(|(x, y, z)| [x, y, z])
}

pub fn coordinate_frame(lps: bool) -> CoordinateFrame {
    if lps {
        CoordinateFrame::Lps
    } else {
        CoordinateFrame::Ras
    }
}

/// An affine transform: a rotation by `angle` about `axis` (0: x, 1: y, 2: z), then `origin`.
pub fn rotation(axis: usize, angle: f32, origin: [f32; 3]) -> [[f32; 4]; 4] {
    let (s, c) = angle.sin_cos();
    let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
    let mut t = [[0.0; 4]; 4];
    t[axis][axis] = 1.0;
    t[a][a] = c;
    t[a][b] = -s;
    t[b][a] = s;
    t[b][b] = c;
    for (row, o) in t.iter_mut().zip(origin) {
        row[3] = o;
    }
    t[3][3] = 1.0;
    t
}

/// A volume whose voxels are a hash of their index (all three types), with a rotated LPS
/// transform, a sector and metadata.
pub fn volume(dims: [u32; 3], scalar: ScalarType, seed: u64) -> Volume {
    let n = dims.iter().map(|&d| d as usize).product::<usize>();
    let h = |i: usize| {
        let mut x = (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ seed;
        x ^= x >> 29;
        x = x.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        x ^ (x >> 32)
    };
    let voxels = match scalar {
        ScalarType::U8 => Voxels::U8((0..n).map(|i| h(i) as u8).collect()),
        ScalarType::U16 => Voxels::U16((0..n).map(|i| h(i) as u16).collect()),
        ScalarType::F32 => Voxels::F32((0..n).map(|i| (h(i) % 1000) as f32 / 999.0).collect()),
    };
    let mut v = Volume::new(dims, voxels).expect("valid volume");
    v.spacing = [0.5, 0.75, 1.25];
    v.frame = CoordinateFrame::Lps;
    // 90° about z, then a translation.
    v.transform = [
        [0.0, -1.0, 0.0, 10.5],
        [1.0, 0.0, 0.0, -3.25],
        [0.0, 0.0, 1.0, 7.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    v.stream = "probe 1".into();
    v.sequence = seed;
    v.timestamp_us = 1_700_000_000_123_456 + seed * 40_000;
    v
}

/// A frame of a sequence: same grid as `volume(dims, scalar, 0)`, its own voxels and time.
pub fn frame(dims: [u32; 3], scalar: ScalarType, k: u64) -> Volume {
    let mut v = volume(dims, scalar, 0);
    v.voxels = volume(dims, scalar, k + 100).voxels;
    v.sequence = 100 + k;
    v.timestamp_us = 1_700_000_000_000_000 + k * 40_000;
    v
}

/// `n` frames of a sequence ([`frame`] `0..n`).
pub fn frames(dims: [u32; 3], scalar: ScalarType, n: u64) -> Vec<Volume> {
    (0..n).map(|k| frame(dims, scalar, k)).collect()
}

/// A fresh folder under the system temp dir, removed when dropped.
pub struct Scratch(pub PathBuf);

impl Scratch {
    pub fn new(name: &str) -> Scratch {
        let p = std::env::temp_dir().join(format!("protocol-file-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).expect("scratch dir");
        Scratch(p)
    }

    pub fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The header text of an attached NRRD (up to the blank line).
pub fn nrrd_header(bytes: &[u8]) -> String {
    let end = bytes
        .windows(2)
        .position(|w| w == b"\n\n")
        .expect("blank line");
    String::from_utf8(bytes[..end].to_vec()).expect("text header")
}
