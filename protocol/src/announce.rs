//! [`Announced`]: what a message says about its size once its header is verified and before its
//! body is buffered, so that a receiver bounding its memory across many connections can reserve
//! (or refuse) the memory before a codec allocates it.

/// The message at the front of a buffer, as its verified header describes it.
///
/// A codec's `announced` returns this exactly when its next `decode` would buffer the message's
/// body (reserve up to [`Announced::wire_bytes`]); it returns `None` while the header is
/// incomplete or unverified and for messages the codec drops as they arrive (unknown
/// OpenIGTLink types, the rest of a skipped frame).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Announced {
    /// Bytes of the whole message on the wire (header and body): what the codec buffers.
    pub wire_bytes: usize,
    /// An upper bound on the voxel bytes of the volume the message decodes to (scalar types
    /// the [`crate::Volume`] does not hold are converted to ones no wider); 0 when the message
    /// carries no volume.
    pub voxel_bytes: u64,
    /// The stream the message is for: the native stream name or the OpenIGTLink device name,
    /// as sent (empty when the sender named none).
    pub stream: String,
}
