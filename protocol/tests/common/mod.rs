//! Strategies both wire formats' property tests draw volumes from.

use proptest::prelude::*;
use protocol::{CoordinateFrame, Voxels};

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

pub fn frame(lps: bool) -> CoordinateFrame {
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
