//! Telling the two wire formats apart from a connection's first bytes, so one port can serve
//! both.

use crate::native::MAGIC;

/// The wire formats a connection may speak.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum WireFormat {
    Native,
    OpenIgtLink,
}

/// Bytes [`sniff`] needs to decide.
pub const SNIFF_LEN: usize = 4;

/// Which format a connection speaks, from its first bytes. `None` with fewer than
/// [`SNIFF_LEN`] bytes means "not yet"; with more it means "neither".
///
/// Native frames start with the magic `E4DV`; OpenIGTLink messages with a big-endian header
/// version 1 or 2 (`00 01` / `00 02`) followed by a printable ASCII type name.
pub fn sniff(first_bytes: &[u8]) -> Option<WireFormat> {
    let b = first_bytes.get(..SNIFF_LEN)?;
    if b == MAGIC {
        Some(WireFormat::Native)
    } else if b[0] == 0 && (b[1] == 1 || b[1] == 2) && b[2].is_ascii_graphic() {
        Some(WireFormat::OpenIgtLink)
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tells_the_formats_apart() {
        assert_eq!(sniff(b"E4DV\x01"), Some(WireFormat::Native));
        assert_eq!(sniff(b"\x00\x01IMAGE"), Some(WireFormat::OpenIgtLink));
        assert_eq!(sniff(b"\x00\x02STATUS"), Some(WireFormat::OpenIgtLink));
        assert_eq!(sniff(b"E4D"), None);
        assert_eq!(sniff(b"GET / HTTP/1.1"), None);
        assert_eq!(sniff(b"\x00\x03IMAGE"), None);
        assert_eq!(sniff(b""), None);
    }
}
