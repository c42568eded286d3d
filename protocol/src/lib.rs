//! The product's front door: the one in-memory [`Volume`] type every crate shares, and the wire
//! formats that carry it (the native frame format and OpenIGTLink).
//!
//! Sans-IO: the codecs take bytes and give typed messages; nothing here touches a socket. Every
//! size that comes from the wire is checked against [`Limits`] before anything is allocated.
//!
//! - [`native`]: our framing (volumes, hello, stats, bye) with CRC-32C and resynchronisation;
//! - [`igtl`]: OpenIGTLink v1/v2/v3 (IMAGE, STATUS, GET/STT/STP/RTS_IMAGE) with CRC-64;
//! - [`sniff`]: which of the two a connection speaks;
//! - [`Limits`], [`DecodeError`], [`EncodeError`], [`CodecError`]: shared by both;
//! - [`Announced`]: a message's size from its verified header, before its body is buffered
//!   (`NativeCodec::announced`, `IgtlCodec::announced`);
//! - [`file`]: volume files (NRRD, MetaImage), read and written, with their own bounds
//!   ([`file::FileLimits`]) and errors ([`file::FileError`]).

mod announce;
pub mod checksum;
mod error;
pub mod file;
pub mod igtl;
mod limits;
pub mod native;
mod sniff;
pub mod volume;
mod wire;

pub use announce::Announced;
pub use error::{CodecError, DecodeError, EncodeError};
pub use igtl::IgtlCodec;
pub use limits::*;
pub use native::{NativeCodec, NativeMessage};
pub use sniff::{SNIFF_LEN, WireFormat, sniff};
pub use volume::{
    AcousticGeometry, CoordinateFrame, IDENTITY_TRANSFORM, ScalarType, Volume, VolumeError, Voxels,
};
