//! The two checksums of the wire formats, with the fast table implementation.
//!
//! `crc`'s default one-table implementation runs at a few hundred MB/s; the slice-by-16 tables
//! (`Table<16>`) are several times faster, which the decode throughput targets need.

use crc::{CRC_32_ISCSI, CRC_64_ECMA_182, Crc, Table};

/// CRC-32C (Castagnoli) — the native frame format's checksum.
pub static CRC32C: Crc<u32, Table<16>> = Crc::<u32, Table<16>>::new(&CRC_32_ISCSI);

/// CRC-64 with the ECMA-182 polynomial, init 0, not reflected, no final xor — OpenIGTLink's.
pub static CRC64_ECMA: Crc<u64, Table<16>> = Crc::<u64, Table<16>>::new(&CRC_64_ECMA_182);

/// CRC-32C of `bytes`.
pub fn crc32c(bytes: &[u8]) -> u32 {
    CRC32C.checksum(bytes)
}

/// OpenIGTLink's CRC-64 of `bytes`.
pub fn crc64_igtl(bytes: &[u8]) -> u64 {
    CRC64_ECMA.checksum(bytes)
}

/// Chunk size for passes that checksum and copy in one go: small enough that the chunk is still
/// in L1/L2 when it is copied, a multiple of 8 so no voxel straddles two chunks.
pub(crate) const FUSED_CHUNK: usize = 16 * 1024;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_values() {
        assert_eq!(crc64_igtl(b"123456789"), 0x6C40_DF5F_0B49_7347);
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
    }
}
