//! Server configuration: every limit and knob, with its default, read from a TOML file
//! (`--config FILE`) and overridden by command-line flags in `main.rs`.
//!
//! Each field's doc comment is the explanation `--help` and `server/README.md` repeat.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::controller::ControllerConfig;
use crate::params::StreamScene;

/// Default TCP port for volume ingest (the OpenIGTLink port; the native format shares it).
pub const DEFAULT_PORT: u16 = 18944;
/// Default port reserved for the dashboard's HTTP API.
pub const DEFAULT_HTTP_PORT: u16 = 8080;

/// Largest accepted config file.
pub const MAX_CONFIG_FILE_BYTES: u64 = 1 << 20;

/// Image encoding of the frames published to live subscribers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ImageFormat {
    #[default]
    Jpeg,
    Png,
}

/// Which renderer backend to ask for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum BackendChoice {
    /// The GPU (hardware or lavapipe) when one initialises, the CPU path otherwise.
    #[default]
    Auto,
    Gpu,
    Cpu,
    /// A cost-model stand-in that draws a projection: for tests and machines where the renderer
    /// cannot run at all. Not for clinical pictures.
    Synthetic,
}

/// Decoder bounds (mirrors `protocol::Limits`; every size from the wire is checked before
/// anything is allocated).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LimitsConfig {
    /// Largest accepted size of one volume axis (voxels).
    pub max_axis: u32,
    /// Largest accepted voxel count of one volume.
    pub max_voxels: u64,
    /// Largest accepted message body (bytes).
    pub max_body_bytes: u64,
    /// Largest number of metadata entries per message.
    pub max_metadata_entries: u32,
    /// Largest metadata size per message (bytes).
    pub max_metadata_bytes: u64,
    /// Bytes the native decoder scans for the next frame before giving a connection up.
    pub max_resync_bytes: u64,
    /// Check OpenIGTLink CRC-64s (some senders write 0).
    pub verify_igtl_crc: bool,
}

impl Default for LimitsConfig {
    fn default() -> Self {
        // 512³ u8 is 128 MiB: generous for 4D echo (typically ≤ 256³), and a bound on what one
        // connection can make the server hold.
        LimitsConfig {
            max_axis: 1024,
            max_voxels: 512 * 512 * 512,
            max_body_bytes: 512 * 512 * 512 * 4 + (1 << 20),
            max_metadata_entries: 256,
            max_metadata_bytes: 64 * 1024,
            max_resync_bytes: 2 * (512 * 512 * 512 * 4 + (1 << 20)),
            verify_igtl_crc: true,
        }
    }
}

/// Everything the server reads from its config file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// Address for volume ingest (native and OpenIGTLink on one port, told apart by their
    /// first bytes). Loopback by default: a hospital network must be chosen on purpose.
    pub listen: SocketAddr,
    /// Address of the dashboard's HTTP API (reserved for it).
    pub http_listen: SocketAddr,
    /// Most connections served at once; further ones are accepted and closed at once.
    pub max_connections: usize,
    /// Most distinct streams kept; volumes of further streams are rejected.
    pub max_streams: usize,
    /// A connection that sends nothing for this long is closed (seconds).
    pub read_timeout_s: f64,
    /// A message that is not complete this long after its first byte closes the connection
    /// (seconds): a trickling sender cannot hold a connection slot forever.
    pub message_timeout_s: f64,
    /// Decoder bounds.
    pub limits: LimitsConfig,
    /// The scene every new stream starts with.
    pub default_scene: StreamScene,
    /// Renderer backend.
    pub backend: BackendChoice,
    /// Encoding of live frames.
    pub publish_format: ImageFormat,
    /// JPEG quality (1–100) of live frames.
    pub jpeg_quality: u8,
    /// Frames buffered per live subscriber before a slow one skips (and counts) the oldest.
    pub broadcast_capacity: usize,
    /// Samples kept per stream for the percentile statistics.
    pub stats_window: usize,
    /// EWMA weight of the newest inter-arrival gap (0–1], for the reported gap EWMA, jitter
    /// and byte rate.
    pub rate_ewma_alpha: f64,
    /// Arrivals the period (and so the deadline) is averaged over (2–1000).
    pub rate_window: usize,
    /// A stream counts as active (shares the render thread) if a volume arrived this recently
    /// (seconds).
    pub stream_active_s: f64,
    /// Frontier file from the trade study (JSON, schema in `server/README.md`); the built-in
    /// measured defaults otherwise.
    pub frontier: Option<PathBuf>,
    /// The controller's tuning.
    pub controller: ControllerConfig,
    /// Record every incoming volume under this folder: one sub-folder per stream, holding
    /// `.seq.nrrd` sequences (3D Slicer opens them; `simulator stream --file` replays them).
    pub record_dir: Option<PathBuf>,
    /// Volumes queued per stream for the recorder before further ones are dropped (counted).
    pub record_queue: usize,
    /// Most volumes recorded per stream (a bound on disk use); 0 = no bound.
    pub record_max_volumes: u64,
    /// A new `.seq.nrrd` segment after this many frames (1 to 20000).
    pub record_segment_frames: u64,
    /// A new segment before its data passes this many MiB (1 to 1048576).
    pub record_segment_mib: u64,
    /// Flush every recorded frame and header to disk before counting it (survives a power
    /// cut, not only a crash).
    pub record_fsync: bool,
    /// On shutdown, how long to wait for the frame in flight and the recorders (seconds).
    pub shutdown_grace_s: f64,
}

impl Default for ServerConfig {
    fn default() -> Self {
        ServerConfig {
            listen: SocketAddr::from(([127, 0, 0, 1], DEFAULT_PORT)),
            http_listen: SocketAddr::from(([127, 0, 0, 1], DEFAULT_HTTP_PORT)),
            max_connections: 32,
            max_streams: 16,
            read_timeout_s: 10.0,
            message_timeout_s: 30.0,
            limits: LimitsConfig::default(),
            default_scene: StreamScene::default(),
            backend: BackendChoice::Auto,
            publish_format: ImageFormat::Jpeg,
            jpeg_quality: 85,
            broadcast_capacity: 8,
            stats_window: 512,
            rate_ewma_alpha: 0.5,
            rate_window: crate::stats::DEFAULT_RATE_WINDOW,
            stream_active_s: 1.0,
            frontier: None,
            controller: ControllerConfig::default(),
            record_dir: None,
            record_queue: 32,
            record_max_volumes: 10_000,
            record_segment_frames: crate::record::DEFAULT_SEGMENT_FRAMES,
            record_segment_mib: crate::record::DEFAULT_SEGMENT_BYTES >> 20,
            record_fsync: true,
            shutdown_grace_s: 5.0,
        }
    }
}

/// Why a configuration was refused.
#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("config file is {0} bytes, more than the {MAX_CONFIG_FILE_BYTES} accepted")]
    TooLarge(u64),
    #[error("config file is not valid TOML for this server: {0}")]
    Toml(#[from] toml::de::Error),
    #[error("config value out of range: {0}")]
    Range(String),
}

fn positive_secs(name: &str, v: f64, max: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 && v <= max {
        Ok(())
    } else {
        Err(ConfigError::Range(format!(
            "{name} = {v} must be in (0, {max}]"
        )))
    }
}

impl ServerConfig {
    pub fn from_toml_str(s: &str) -> Result<ServerConfig, ConfigError> {
        let c: ServerConfig = toml::from_str(s)?;
        c.validate()?;
        Ok(c)
    }

    pub fn load(path: &Path) -> Result<ServerConfig, ConfigError> {
        let io = |source| ConfigError::Io {
            path: path.display().to_string(),
            source,
        };
        let len = std::fs::metadata(path).map_err(io)?.len();
        if len > MAX_CONFIG_FILE_BYTES {
            return Err(ConfigError::TooLarge(len));
        }
        ServerConfig::from_toml_str(&std::fs::read_to_string(path).map_err(io)?)
    }

    /// Checks every knob's range, so a bad file fails at start-up with the field's name.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let range = |ok: bool, what: String| {
            if ok {
                Ok(())
            } else {
                Err(ConfigError::Range(what))
            }
        };
        range(
            (1..=100_000).contains(&self.max_connections),
            format!(
                "max_connections = {} must be in [1, 100000]",
                self.max_connections
            ),
        )?;
        range(
            (1..=10_000).contains(&self.max_streams),
            format!("max_streams = {} must be in [1, 10000]", self.max_streams),
        )?;
        positive_secs("read_timeout_s", self.read_timeout_s, 86_400.0)?;
        positive_secs("message_timeout_s", self.message_timeout_s, 86_400.0)?;
        positive_secs("stream_active_s", self.stream_active_s, 3_600.0)?;
        positive_secs("shutdown_grace_s", self.shutdown_grace_s, 3_600.0)?;
        range(
            (1..=100).contains(&self.jpeg_quality),
            format!("jpeg_quality = {} must be in [1, 100]", self.jpeg_quality),
        )?;
        range(
            (1..=1024).contains(&self.broadcast_capacity),
            format!(
                "broadcast_capacity = {} must be in [1, 1024]",
                self.broadcast_capacity
            ),
        )?;
        range(
            (1..=1_000_000).contains(&self.stats_window),
            format!(
                "stats_window = {} must be in [1, 1000000]",
                self.stats_window
            ),
        )?;
        range(
            self.rate_ewma_alpha > 0.0 && self.rate_ewma_alpha <= 1.0,
            format!(
                "rate_ewma_alpha = {} must be in (0, 1]",
                self.rate_ewma_alpha
            ),
        )?;
        range(
            (2..=1000).contains(&self.rate_window),
            format!("rate_window = {} must be in [2, 1000]", self.rate_window),
        )?;
        range(
            (1..=4096).contains(&self.record_queue),
            format!("record_queue = {} must be in [1, 4096]", self.record_queue),
        )?;
        range(
            (1..=crate::record::MAX_SEGMENT_FRAMES).contains(&self.record_segment_frames),
            format!(
                "record_segment_frames = {} must be in [1, {}]",
                self.record_segment_frames,
                crate::record::MAX_SEGMENT_FRAMES
            ),
        )?;
        range(
            (1..=1 << 20).contains(&self.record_segment_mib),
            format!(
                "record_segment_mib = {} must be in [1, 1048576]",
                self.record_segment_mib
            ),
        )?;
        let l = &self.limits;
        range(
            l.max_axis >= 1 && l.max_voxels >= 1 && l.max_body_bytes >= 64,
            "limits must be positive (max_axis, max_voxels ≥ 1; max_body_bytes ≥ 64)".into(),
        )?;
        let c = &self.controller;
        range(
            (0.0..0.9).contains(&c.headroom),
            format!("controller.headroom = {} must be in [0, 0.9)", c.headroom),
        )?;
        range(
            (0.0..0.9).contains(&c.upgrade_margin),
            format!(
                "controller.upgrade_margin = {} must be in [0, 0.9)",
                c.upgrade_margin
            ),
        )?;
        range(
            c.upgrade_patience >= 1 && c.max_upgrade_patience >= c.upgrade_patience,
            "controller.upgrade_patience must be ≥ 1 and ≤ max_upgrade_patience".into(),
        )?;
        range(
            (0.5..=1.0).contains(&c.forgetting),
            format!(
                "controller.forgetting = {} must be in [0.5, 1]",
                c.forgetting
            ),
        )?;
        range(
            c.cost_prior.iter().all(|v| v.is_finite() && *v >= 0.0),
            "controller.cost_prior must be finite and non-negative".into(),
        )?;
        range(
            c.min_slice_distance > 0.0 && c.min_slice_distance <= c.max_slice_distance,
            "controller.min_slice_distance must be positive and ≤ max_slice_distance".into(),
        )?;
        range(
            (1..=100_000).contains(&c.decisions_kept),
            "controller.decisions_kept must be in [1, 100000]".into(),
        )?;
        self.default_scene
            .validate()
            .map_err(|e| ConfigError::Range(format!("default_scene: {e}")))?;
        Ok(())
    }

    pub fn read_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.read_timeout_s)
    }

    pub fn message_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.message_timeout_s)
    }

    /// The example config file shipped in `server/config/server.example.toml`: every key with
    /// its default.
    pub fn example_toml() -> String {
        toml::to_string_pretty(&ServerConfig::default()).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_file_takes_the_renderers_method_names_and_the_old_ones() {
        use crate::params::{Method, MethodChoice};
        for (name, want) in [
            ("pi-ics", Method::PiIcs),
            ("raycast-phong", Method::RaycastPhong),
            ("pi_scs", Method::PiScs),
        ] {
            let c = ServerConfig::from_toml_str(&format!(
                "[default_scene.method]\nmode = \"fixed\"\nmethod = \"{name}\"\n"
            ))
            .unwrap();
            assert_eq!(c.default_scene.method, MethodChoice::Fixed(want), "{name}");
        }
        assert!(
            ServerConfig::from_toml_str(
                "[default_scene.method]\nmode = \"fixed\"\nmethod = \"pi ics\"\n"
            )
            .is_err()
        );
    }

    #[test]
    fn defaults_validate_and_round_trip() {
        let c = ServerConfig::default();
        c.validate().unwrap();
        let text = ServerConfig::example_toml();
        let back = ServerConfig::from_toml_str(&text).unwrap();
        assert_eq!(back, c);
        assert_eq!(c.listen.port(), 18944);
        assert!(c.listen.ip().is_loopback());
    }

    #[test]
    fn partial_file_keeps_defaults_and_bad_values_fail() {
        let c = ServerConfig::from_toml_str("max_connections = 3\n[controller]\nheadroom = 0.3\n")
            .unwrap();
        assert_eq!(c.max_connections, 3);
        assert_eq!(c.controller.headroom, 0.3);
        assert_eq!(c.read_timeout_s, 10.0);
        for bad in [
            "max_connections = 0",
            "read_timeout_s = -1.0",
            "jpeg_quality = 101",
            "[controller]\nheadroom = 0.95",
            "[controller]\nforgetting = 0.1",
            "unknown_key = 1",
            "[default_scene]\nviewport = [0, 10]",
            "record_segment_frames = 0",
            "record_segment_frames = 20001",
            "record_segment_mib = 0",
        ] {
            assert!(ServerConfig::from_toml_str(bad).is_err(), "{bad} accepted");
        }
    }

    #[test]
    fn shipped_example_matches_defaults() {
        let text = include_str!("../config/server.example.toml");
        assert_eq!(
            ServerConfig::from_toml_str(text).unwrap(),
            ServerConfig::default()
        );
    }
}
