//! Minimal NRRD writer for recordings (raw encoding, little-endian, spacing and origin from
//! the volume's geometry), used until/unless the simulator's NRRD module is available.

use std::io::Write;
use std::path::Path;

use protocol::{Volume, Voxels};

/// Writes `v` to `path` as a detached-header-free (attached) NRRD file.
pub fn write(path: &Path, v: &Volume) -> std::io::Result<()> {
    let ty = match &v.voxels {
        Voxels::U8(_) => "uint8",
        Voxels::U16(_) => "uint16",
        Voxels::F32(_) => "float",
    };
    let t = &v.transform;
    let dir = |a: usize| {
        format!(
            "({},{},{})",
            t[0][a] * v.spacing[a],
            t[1][a] * v.spacing[a],
            t[2][a] * v.spacing[a]
        )
    };
    let space = match v.frame {
        protocol::CoordinateFrame::Ras => "right-anterior-superior",
        protocol::CoordinateFrame::Lps => "left-posterior-superior",
    };
    let mut out = Vec::with_capacity(v.byte_len() + 512);
    write!(
        out,
        "NRRD0004\n# stream: {}\n# sequence: {}\n# timestamp_us: {}\ntype: {ty}\ndimension: 3\nspace: {space}\nsizes: {} {} {}\nspace directions: {} {} {}\nspace origin: ({},{},{})\nendian: little\nencoding: raw\n\n",
        v.stream.replace('\n', " "),
        v.sequence,
        v.timestamp_us,
        v.dims[0],
        v.dims[1],
        v.dims[2],
        dir(0),
        dir(1),
        dir(2),
        t[0][3],
        t[1][3],
        t[2][3],
    )?;
    match &v.voxels {
        Voxels::U8(d) => out.extend_from_slice(d),
        Voxels::U16(d) => d
            .iter()
            .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
        Voxels::F32(d) => d
            .iter()
            .for_each(|x| out.extend_from_slice(&x.to_le_bytes())),
    }
    let tmp = path.with_extension("nrrd.part");
    std::fs::write(&tmp, &out)?;
    std::fs::rename(&tmp, path)
}
