//! The product's front door: the one in-memory [`Volume`] type every crate shares, and the wire
//! formats that carry it (the native frame format and OpenIGTLink).
//!
//! Sans-IO: the codecs take bytes and give typed messages; nothing here touches a socket. Every
//! size that comes from the wire is checked against [`Limits`] before anything is allocated.

pub mod volume;

pub use volume::{
    AcousticGeometry, CoordinateFrame, IDENTITY_TRANSFORM, ScalarType, Volume, VolumeError, Voxels,
};
