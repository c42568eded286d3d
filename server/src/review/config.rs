//! The review's knobs: the size of the cine ring (MiB and seconds) and the slice planes' default
//! axes, with their defaults and limits; a config-file table (`[review]`) and flags.

use renderer::mpr::PlaneAxes;
use serde::{Deserialize, Serialize};

use crate::config::in_range;

/// Default memory of one stream's cine ring (MiB).
pub const DEFAULT_RING_MIB: u64 = 256;
/// Largest memory of one stream's cine ring (MiB); `max_streams` rings may exist.
pub const MAX_RING_MIB: u64 = 16 * 1024;
/// Default length of the cine ring (seconds of acquisition): a few heart beats.
pub const DEFAULT_RING_S: f64 = 10.0;
/// Longest cine ring (seconds).
pub const MAX_RING_S: f64 = 600.0;
/// Default time a request for planes keeps them being computed for a stream (seconds).
pub const DEFAULT_PLANE_INTEREST_S: f64 = 5.0;
/// Longest plane interest (seconds).
pub const MAX_PLANE_INTEREST_S: f64 = 3600.0;

/// The review's configuration (`[review]` in the config file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReviewConfig {
    /// Memory of one stream's cine ring (MiB, 1 to 16384). Over it, the oldest frames first
    /// give up their volume and linear image (their published image and planes stay), then go.
    pub ring_mib: u64,
    /// Acquisition time the cine ring covers (seconds, up to 600).
    pub ring_s: f64,
    /// Axes of the slice planes of a new stream: `volume` (the acquisition's own axes) or
    /// `world` (the patient frame's axial, coronal, sagittal).
    pub mpr_axes: PlaneAxes,
    /// After an HTTP request for a stream's planes, keep computing them for this long
    /// (seconds); a dashboard asks over its WebSocket and keeps them on while connected.
    pub plane_interest_s: f64,
}

impl Default for ReviewConfig {
    fn default() -> Self {
        ReviewConfig {
            ring_mib: DEFAULT_RING_MIB,
            ring_s: DEFAULT_RING_S,
            mpr_axes: PlaneAxes::Volume,
            plane_interest_s: DEFAULT_PLANE_INTEREST_S,
        }
    }
}

/// `Ok` for seconds in `(0, max]`, else the message naming the key.
fn seconds(key: &str, v: f64, max: f64) -> Result<(), String> {
    if v > 0.0 && v <= max {
        Ok(())
    } else {
        Err(format!("{key} = {v} must be in (0, {max}] seconds"))
    }
}

impl ReviewConfig {
    /// Checks every key; the error names it.
    pub fn validate(&self) -> Result<(), String> {
        check_ring(self.ring_mib, self.ring_s)?;
        seconds(
            "review.plane_interest_s",
            self.plane_interest_s,
            MAX_PLANE_INTEREST_S,
        )
    }

    /// The ring's memory bound in bytes.
    pub fn ring_bytes(&self) -> u64 {
        self.ring_mib << 20
    }
}

/// The ring's two bounds, as the config file and the API take them.
pub fn check_ring(ring_mib: u64, ring_s: f64) -> Result<(), String> {
    in_range("review.ring_mib", ring_mib, 1, MAX_RING_MIB)?;
    seconds("review.ring_s", ring_s, MAX_RING_S)
}

/// The review's flags (`serve`, `connect`, `demo`); unset flags keep the file's values.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ReviewArgs {
    /// Memory of each stream's cine ring for freeze and review, MiB (1–16384) [default: 256].
    #[arg(long, value_name = "MIB")]
    pub review_ring_mib: Option<u64>,
    /// Acquisition time each stream's cine ring covers, seconds (up to 600) [default: 10].
    #[arg(long, value_name = "SECONDS")]
    pub review_ring_s: Option<f64>,
    /// Axes of the slice planes: volume (the acquisition's own) or world (axial, coronal,
    /// sagittal) [default: volume].
    #[arg(long, value_name = "AXES")]
    pub mpr_axes: Option<PlaneAxes>,
}

impl ReviewArgs {
    /// Writes the flags that are set into `c`.
    pub fn apply(&self, c: &mut ReviewConfig) {
        crate::set_given!(c.ring_mib, self.review_ring_mib);
        crate::set_given!(c.ring_s, self.review_ring_s);
        crate::set_given!(c.mpr_axes, self.mpr_axes);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate_and_bounds_name_the_key() {
        ReviewConfig::default().validate().unwrap();
        assert_eq!(ReviewConfig::default().ring_bytes(), 256 << 20);
        type Change = fn(&mut ReviewConfig);
        let bad: [(Change, &str); 5] = [
            (|c| c.ring_mib = MAX_RING_MIB + 1, "review.ring_mib"),
            (|c| c.ring_mib = 0, "review.ring_mib"),
            (|c| c.ring_s = 0.0, "review.ring_s"),
            (|c| c.ring_s = MAX_RING_S * 2.0, "review.ring_s"),
            (|c| c.plane_interest_s = f64::NAN, "review.plane_interest_s"),
        ];
        for (set, key) in bad {
            let mut c = ReviewConfig::default();
            set(&mut c);
            let e = c.validate().unwrap_err();
            assert!(e.starts_with(key), "{e}");
        }
    }
}
