//! The two checksums of the wire formats.
//!
//! Measured on this 2-core VM over a 16 MiB buffer: `crc`'s one-table code runs at ~0.4 GB/s,
//! its slice-by-16 tables (`Table<16>`) at ~1.3–2 GB/s — not enough for a ≥ 2 GB/s decode that
//! also copies the voxels. `crc-fast` folds with carry-less multiplication (PCLMULQDQ /
//! VPCLMULQDQ, chosen at run time, with a table fallback elsewhere) at ~25 GB/s for both
//! checksums, so it is what the codecs use. The tests check it against the `crc` crate's
//! catalogue definitions and the standard check values.

use crc_fast::{CrcAlgorithm, Digest};

/// CRC-32C (Castagnoli; `crc::CRC_32_ISCSI`) of `bytes` — the native frame format's checksum.
pub fn crc32c(bytes: &[u8]) -> u32 {
    crc_fast::checksum(CrcAlgorithm::Crc32Iscsi, bytes) as u32
}

/// OpenIGTLink's CRC-64 of `bytes`: ECMA-182 polynomial 0x42F0E1EBA9EA3693, init 0, not
/// reflected, no final xor (`crc::CRC_64_ECMA_182`; not the reflected "XZ" variant).
pub fn crc64_igtl(bytes: &[u8]) -> u64 {
    crc_fast::checksum(CrcAlgorithm::Crc64Ecma182, bytes)
}

/// Incremental CRC-32C, for checksumming while copying.
pub(crate) fn crc32c_digest() -> Digest {
    Digest::new(CrcAlgorithm::Crc32Iscsi)
}

/// Incremental OpenIGTLink CRC-64.
pub(crate) fn crc64_digest() -> Digest {
    Digest::new(CrcAlgorithm::Crc64Ecma182)
}

/// Chunk size for passes that checksum and copy in one go: small enough that the chunk is still
/// in L1/L2 when it is copied, a multiple of 8 so no voxel straddles two chunks.
pub(crate) const FUSED_CHUNK: usize = 32 * 1024;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn check_values() {
        assert_eq!(crc64_igtl(b"123456789"), 0x6C40_DF5F_0B49_7347);
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
    }

    #[test]
    fn same_as_the_crc_catalogue_on_every_length_and_split() {
        let reference32 = crc::Crc::<u32>::new(&crc::CRC_32_ISCSI);
        let reference64 = crc::Crc::<u64>::new(&crc::CRC_64_ECMA_182);
        let data: Vec<u8> = (0..3000u32)
            .map(|i| (i.wrapping_mul(2_654_435_761) >> 7) as u8)
            .collect();
        for len in (0..300).chain([1023, 1024, 1025, 2999, 3000]) {
            let d = &data[..len];
            assert_eq!(crc32c(d), reference32.checksum(d), "len {len}");
            assert_eq!(crc64_igtl(d), reference64.checksum(d), "len {len}");
            let split = len / 3;
            let mut a = crc32c_digest();
            let mut b = crc64_digest();
            a.update(&d[..split]);
            a.update(&d[split..]);
            b.update(&d[..split]);
            b.update(&d[split..]);
            assert_eq!(a.finalize() as u32, reference32.checksum(d));
            assert_eq!(b.finalize(), reference64.checksum(d));
        }
    }
}
