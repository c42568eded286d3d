//! Fault injection: what bytes go on the wire instead of a good frame.
//!
//! Each fault is a pure function of the encoded frame (and the seed), so a test can check the
//! exact bytes and decode them with the protocol crate to see the error a receiver gets:
//!
//! | fault | native frame | OpenIGTLink message |
//! | --- | --- | --- |
//! | `wrong-crc` | payload-CRC field inverted, header CRC recomputed: header trusted, payload rejected ([`DecodeError::Checksum`](protocol::DecodeError::Checksum)), frame skipped exactly | header CRC-64 field inverted: body rejected (`Checksum`) |
//! | `truncated` | only the first half of the frame is sent, then the next frame | the same |
//! | `oversized-header` | payload-length field set to [`OVERSIZED_CLAIM`] (header CRC recomputed): `LimitExceeded` before anything is allocated | body-size field set to [`OVERSIZED_CLAIM`]: `LimitExceeded` |
//! | `garbage` | [`GARBAGE_LEN`] hashed bytes (no magic in them) sent before the intact frame | the same |
//! | `disconnect-mid-frame` | first half sent, then the connection is closed | the same |

use crate::noise::{hash3, unit_f64};
use protocol::native;
use protocol::{WireFormat, igtl};
use std::collections::BTreeMap;

/// Length claimed by an oversized header: 1 TiB, far over any sane limit.
pub const OVERSIZED_CLAIM: u64 = 1 << 40;
/// Garbage bytes sent before a frame by [`Fault::Garbage`].
pub const GARBAGE_LEN: usize = 1000;
/// Hash key of the per-frame fault draw.
const FAULT_KEY: u64 = 0xFA17;

/// One way of breaking a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Fault {
    WrongCrc,
    Truncated,
    OversizedHeader,
    Garbage,
    DisconnectMidFrame,
}

protocol::named_enum!(Fault, "fault" {
    WrongCrc => "wrong-crc",
    Truncated => "truncated",
    OversizedHeader => "oversized-header",
    Garbage => "garbage",
    DisconnectMidFrame => "disconnect-mid-frame",
});

/// Which frames to break and how.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FaultPlan {
    /// Faults at given sequence numbers (applied whatever the rate).
    pub at: BTreeMap<u64, Fault>,
    /// Probability per frame of a random fault from `kinds` (0 = none).
    pub rate: f64,
    /// Faults drawn from at `rate`; empty means all kinds.
    pub kinds: Vec<Fault>,
}

impl FaultPlan {
    /// The fault for frame `sequence`, if any: deterministic in (seed, sequence).
    pub fn fault_for(&self, seed: u64, sequence: u64) -> Option<Fault> {
        if let Some(f) = self.at.get(&sequence) {
            return Some(*f);
        }
        if self.rate <= 0.0 {
            return None;
        }
        let h = hash3(seed, sequence, FAULT_KEY);
        if unit_f64(h) >= self.rate {
            return None;
        }
        let kinds: &[Fault] = if self.kinds.is_empty() {
            &Fault::ALL
        } else {
            &self.kinds
        };
        Some(kinds[(crate::noise::mix64(h) % kinds.len() as u64) as usize])
    }
}

/// What to put on the wire for one (possibly faulted) frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Wire {
    pub bytes: Vec<u8>,
    /// Close the connection after these bytes.
    pub disconnect: bool,
}

/// Bytes that cannot contain the native magic `E4DV` (no `E` byte at all) and do not start
/// with an OpenIGTLink header version (first byte not 0).
pub fn garbage(seed: u64, sequence: u64) -> Vec<u8> {
    (0..GARBAGE_LEN as u64)
        .map(|i| {
            let b = (hash3(seed, sequence, i ^ 0x6A7B) & 0xFF) as u8;
            if b == b'E' || b == 0 { b ^ 0x80 } else { b }
        })
        .collect()
}

/// Applies `fault` to one encoded frame. `frame` must be one complete encoded message in
/// `format` (as the protocol crate's encoders produce it).
pub fn apply(
    fault: Option<Fault>,
    format: WireFormat,
    mut frame: Vec<u8>,
    seed: u64,
    sequence: u64,
) -> Wire {
    let half = frame.len() / 2;
    let bytes = match fault {
        None => frame,
        Some(Fault::WrongCrc) => {
            match format {
                WireFormat::Native => {
                    let at = native::OFFSET_PAYLOAD_CRC;
                    frame[at..at + 4].iter_mut().for_each(|b| *b ^= 0xFF);
                    reseal_native_header(&mut frame);
                }
                WireFormat::OpenIgtLink => {
                    let at = igtl::OFFSET_CRC;
                    frame[at..at + 8].iter_mut().for_each(|b| *b ^= 0xFF);
                }
            }
            frame
        }
        Some(Fault::Truncated | Fault::DisconnectMidFrame) => {
            frame.truncate(half);
            frame
        }
        Some(Fault::OversizedHeader) => {
            match format {
                WireFormat::Native => {
                    let at = native::OFFSET_PAYLOAD_LEN;
                    frame[at..at + 8].copy_from_slice(&OVERSIZED_CLAIM.to_le_bytes());
                    reseal_native_header(&mut frame);
                }
                WireFormat::OpenIgtLink => {
                    let at = igtl::OFFSET_BODY_SIZE;
                    frame[at..at + 8].copy_from_slice(&OVERSIZED_CLAIM.to_be_bytes());
                }
            }
            frame
        }
        Some(Fault::Garbage) => {
            let mut bytes = garbage(seed, sequence);
            bytes.extend_from_slice(&frame);
            bytes
        }
    };
    Wire {
        bytes,
        disconnect: fault == Some(Fault::DisconnectMidFrame),
    }
}

/// Recomputes the header CRC-32C of a native frame after a header field was changed, so the
/// receiver trusts the (deliberately wrong) header.
fn reseal_native_header(frame: &mut [u8]) {
    let hl = native::OFFSET_HEADER_LEN;
    let header_len =
        u32::from_le_bytes([frame[hl], frame[hl + 1], frame[hl + 2], frame[hl + 3]]) as usize;
    if header_len < native::CONTROL_HEADER_LEN || header_len > frame.len() {
        return;
    }
    let crc_at = header_len - native::HEADER_CRC_LEN;
    let crc = protocol::checksum::crc32c(&frame[..crc_at]);
    frame[crc_at..header_len].copy_from_slice(&crc.to_le_bytes());
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plan_rate_and_explicit_sequences() {
        let plan = FaultPlan {
            at: [(3, Fault::Garbage)].into_iter().collect(),
            rate: 0.1,
            kinds: vec![Fault::WrongCrc, Fault::Truncated],
        };
        assert_eq!(plan.fault_for(1, 3), Some(Fault::Garbage));
        let n = 20_000;
        let faults: Vec<_> = (10..10 + n).filter_map(|s| plan.fault_for(1, s)).collect();
        let frac = faults.len() as f64 / n as f64;
        assert!((frac - 0.1).abs() < 0.01, "{frac}");
        assert!(faults.iter().all(|f| plan.kinds.contains(f)));
        let crc = faults.iter().filter(|f| **f == Fault::WrongCrc).count() as f64;
        assert!((crc / faults.len() as f64 - 0.5).abs() < 0.05);
        assert_eq!(FaultPlan::default().fault_for(1, 3), None);
    }

    #[test]
    fn names_round_trip() {
        for f in Fault::ALL {
            assert_eq!(f.name().parse::<Fault>(), Ok(f));
        }
        assert!("bitrot".parse::<Fault>().is_err());
    }

    #[test]
    fn garbage_has_no_magic_and_is_deterministic() {
        let g = garbage(5, 9);
        assert_eq!(g.len(), GARBAGE_LEN);
        assert!(!g.contains(&b'E') && g[0] != 0);
        assert_eq!(g, garbage(5, 9));
        assert_ne!(g, garbage(5, 10));
    }
}
