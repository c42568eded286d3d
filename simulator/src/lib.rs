//! The synthetic 4D echo source: phantoms (pure functions of time, seed and parameters),
//! acoustic geometry and scan conversion, speckle, and (feature `stream`) the paced,
//! fault-injecting streamer, which also replays recorded files. Volume files themselves are
//! `protocol::file`'s.
//!
//! Without the `stream` feature this crate has no async runtime in its dependency tree: the
//! renderer uses the phantoms that way.

pub mod acoustic;
pub mod echo;
pub mod noise;
pub mod phantom;
#[cfg(feature = "stream")]
pub mod stream;

pub use acoustic::{Layout, SectorParams};
pub use echo::EchoParams;
pub use phantom::{Generator, HeartParams, PhantomKind, PhantomSpec, generate};
