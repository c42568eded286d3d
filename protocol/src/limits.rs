//! The bounds every decoder checks before it allocates or waits for bytes.
//!
//! Every size that comes from the wire (an axis, a voxel count, a body length, a metadata table)
//! is compared with a [`Limits`] field *before* anything is allocated for it, so a hostile or
//! corrupted header can cost at most a few hundred bytes of buffer, never a gigabyte.

/// Largest number of voxels along one axis accepted by default (a 1024-voxel axis is twice what
/// current 4D probes deliver).
pub const DEFAULT_MAX_AXIS: u32 = 1024;
/// Largest voxel count accepted by default: 512³ (128 Mi voxels).
pub const DEFAULT_MAX_VOXELS: u64 = 512 * 512 * 512;
/// Largest frame payload / OpenIGTLink body accepted by default: 1 GiB of voxels (512³ f64 is
/// exactly 1 GiB) plus 1 MiB for headers and metadata.
pub const DEFAULT_MAX_BODY_BYTES: u64 = (1 << 30) + (1 << 20);
/// Largest number of metadata entries (OpenIGTLink v3 metadata, native hello capabilities and
/// stats counters) accepted by default.
pub const DEFAULT_MAX_METADATA_ENTRIES: u32 = 256;
/// Largest total size of metadata keys and values (and of native control payloads) by default.
pub const DEFAULT_MAX_METADATA_BYTES: u64 = 64 * 1024;
/// How many bytes the native codec scans for the next magic, without finding a good frame,
/// before it gives the connection up: twice the largest default frame, so that one frame whose
/// header is corrupted can always be scanned past.
pub const DEFAULT_MAX_RESYNC_BYTES: u64 = 2 * DEFAULT_MAX_BODY_BYTES;

/// Bounds on what a decoder accepts from the wire. Construct with `Limits::default()` and
/// override fields with struct-update syntax:
///
/// ```
/// let limits = protocol::Limits { max_axis: 256, ..Default::default() };
/// assert_eq!(limits.max_voxels, 512 * 512 * 512);
/// ```
///
/// It reads from and writes to configuration files (serde); a field left out keeps its default.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Largest size of any one axis of a volume (voxels).
    pub max_axis: u32,
    /// Largest product of the three axis sizes.
    pub max_voxels: u64,
    /// Largest native payload or OpenIGTLink body (bytes). Checked from the header alone,
    /// before the body is awaited or buffered.
    pub max_body_bytes: u64,
    /// Largest number of key/value entries in one message's metadata (OpenIGTLink v3) or in a
    /// native `Hello` / `Stats` message.
    pub max_metadata_entries: u32,
    /// Largest total size of one message's metadata keys and values (bytes); also bounds the
    /// payload of native control messages (`Hello`, `Stats`, `Bye`).
    pub max_metadata_bytes: u64,
    /// Native codec only: bytes skipped while hunting for the next magic, with no good frame in
    /// between, after which the connection is declared unusable.
    pub max_resync_bytes: u64,
    /// OpenIGTLink only: verify the CRC-64 of every body (on by default). Some senders write a
    /// zero CRC; turn this off to accept them.
    pub verify_igtl_crc: bool,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_axis: DEFAULT_MAX_AXIS,
            max_voxels: DEFAULT_MAX_VOXELS,
            max_body_bytes: DEFAULT_MAX_BODY_BYTES,
            max_metadata_entries: DEFAULT_MAX_METADATA_ENTRIES,
            max_metadata_bytes: DEFAULT_MAX_METADATA_BYTES,
            max_resync_bytes: DEFAULT_MAX_RESYNC_BYTES,
            verify_igtl_crc: true,
        }
    }
}

impl Limits {
    /// Checks volume dimensions: no zero axis, every axis ≤ `max_axis`, product ≤ `max_voxels`
    /// (computed without overflow). Returns the voxel count.
    pub fn check_dims(&self, dims: [u32; 3]) -> Result<u64, crate::DecodeError> {
        use crate::DecodeError;
        if let Some(axis) = dims.iter().position(|&d| d == 0) {
            return Err(DecodeError::Invalid(format!(
                "dimension {axis} of {dims:?} is zero: every axis needs at least one voxel"
            )));
        }
        for (axis, &d) in dims.iter().enumerate() {
            if d > self.max_axis {
                return Err(DecodeError::LimitExceeded {
                    what: AXIS_NAMES[axis],
                    value: u64::from(d),
                    limit: u64::from(self.max_axis),
                });
            }
        }
        let count = dims
            .iter()
            .try_fold(1u64, |acc, &d| acc.checked_mul(u64::from(d)))
            .unwrap_or(u64::MAX);
        if count > self.max_voxels {
            return Err(DecodeError::LimitExceeded {
                what: "voxel count",
                value: count,
                limit: self.max_voxels,
            });
        }
        Ok(count)
    }

    /// Checks a body / payload length claimed by a header.
    pub fn check_body(&self, what: &'static str, len: u64) -> Result<(), crate::DecodeError> {
        if len > self.max_body_bytes {
            return Err(crate::DecodeError::LimitExceeded {
                what,
                value: len,
                limit: self.max_body_bytes,
            });
        }
        Ok(())
    }
}

const AXIS_NAMES: [&str; 3] = ["x axis size", "y axis size", "z axis size"];

#[cfg(test)]
mod tests {
    use super::*;
    use crate::DecodeError;

    #[test]
    fn defaults_are_the_documented_numbers() {
        let l = Limits::default();
        assert_eq!(l.max_axis, 1024);
        assert_eq!(l.max_voxels, 134_217_728);
        assert_eq!(l.max_body_bytes, 1_074_790_400);
        assert_eq!(l.max_metadata_entries, 256);
        assert_eq!(l.max_metadata_bytes, 65_536);
        assert_eq!(l.max_resync_bytes, 2_149_580_800);
        assert!(l.verify_igtl_crc);
    }

    #[test]
    fn dims_at_and_past_the_limit() {
        let l = Limits {
            max_axis: 16,
            max_voxels: 16 * 16 * 8,
            ..Default::default()
        };
        assert_eq!(l.check_dims([16, 16, 8]), Ok(2048));
        assert_eq!(
            l.check_dims([17, 1, 1]),
            Err(DecodeError::LimitExceeded {
                what: "x axis size",
                value: 17,
                limit: 16
            })
        );
        assert!(matches!(
            l.check_dims([16, 16, 9]),
            Err(DecodeError::LimitExceeded {
                what: "voxel count",
                value: 2304,
                ..
            })
        ));
        assert!(matches!(
            l.check_dims([1, 0, 1]),
            Err(DecodeError::Invalid(_))
        ));
    }

    #[test]
    fn overflowing_product_is_a_limit_error_not_a_wrap() {
        let l = Limits {
            max_axis: u32::MAX,
            max_voxels: u64::MAX - 1,
            ..Default::default()
        };
        assert_eq!(
            l.check_dims([u32::MAX; 3]),
            Err(DecodeError::LimitExceeded {
                what: "voxel count",
                value: u64::MAX,
                limit: u64::MAX - 1
            })
        );
    }
}
