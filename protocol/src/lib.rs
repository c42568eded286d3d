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

/// `ALL`, `name()`, `Display` and `FromStr` of a fieldless enum that is named on command lines
/// and in config files, from one list of its variants and their names: each name is written
/// once. Parsing ignores surrounding white space and ASCII case, and a name it does not know is
/// an [`UnknownName`] that lists the names allowed.
///
/// ```
/// #[derive(Debug, Clone, Copy, PartialEq)]
/// enum Side { Front, Back }
/// protocol::named_enum!(Side, "side" { Front => "front", Back => "back" });
/// assert_eq!(" Back".parse::<Side>(), Ok(Side::Back));
/// assert_eq!(Side::Front.to_string(), "front");
/// let e = "top".parse::<Side>().unwrap_err();
/// assert_eq!(e.to_string(), r#"unknown side "top"; allowed: front, back"#);
/// ```
#[macro_export]
macro_rules! named_enum {
    ($ty:ident, $what:literal { $($variant:ident => $name:literal),+ $(,)? }) => {
        impl $ty {
            pub const ALL: [$ty; [$($name),+].len()] = [$($ty::$variant),+];

            pub const fn name(self) -> &'static str {
                match self {
                    $($ty::$variant => $name),+
                }
            }
        }

        impl std::fmt::Display for $ty {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }

        impl std::str::FromStr for $ty {
            type Err = $crate::UnknownName;
            fn from_str(s: &str) -> Result<Self, $crate::UnknownName> {
                $crate::parse_name($what, &$ty::ALL, $ty::name, s)
            }
        }
    };
}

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
pub use error::{CodecError, DecodeError, EncodeError, UnknownName, parse_name};
pub use igtl::IgtlCodec;
pub use limits::*;
pub use native::{NativeCodec, NativeMessage};
pub use sniff::{SNIFF_LEN, WireFormat, sniff};
pub use volume::{
    AcousticGeometry, CoordinateFrame, IDENTITY_TRANSFORM, ScalarType, Volume, VolumeError, Voxels,
};
