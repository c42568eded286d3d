//! Server configuration: every limit and knob, with its default, read from a TOML file
//! (`--config FILE`) and overridden by command-line flags in `main.rs`.
//!
//! Each field's doc comment is the explanation `--help` and `server/README.md` repeat.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;

use renderer::BackendKind;
use renderer::scene::{MAX_SLICE_DISTANCE, MIN_SLICE_DISTANCE};
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use thiserror::Error;

use crate::access::AccessConfig;
use crate::budget::MemoryConfig;
use crate::controller::ControllerConfig;
use crate::http::TlsConfig;
use crate::scene::SceneRequest;

/// Default TCP port for volume ingest (the OpenIGTLink port; the native format shares it).
pub const DEFAULT_PORT: u16 = 18944;
/// Default port reserved for the dashboard's HTTP API.
pub const DEFAULT_HTTP_PORT: u16 = 8080;

/// Largest accepted config file.
pub const MAX_CONFIG_FILE_BYTES: u64 = 1 << 20;

/// Image encoding of the frames published to live subscribers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum ImageFormat {
    #[default]
    Jpeg,
    Png,
}

/// Which renderer the render thread runs: one of the renderer's backends, the renderer's own
/// choice, or the server's synthetic stand-in. Spelt `auto`, `gpu`, `cpu`, `reference`,
/// `synthetic` in the config file and on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum BackendChoice {
    /// `renderer::Renderer::new_auto`: a hardware GPU when the machine has one, else the CPU
    /// path (a software Vulkan device is never chosen: the CPU path is faster on the same cores).
    #[default]
    Auto,
    /// This backend of the renderer, or the start fails.
    Renderer(BackendKind),
    /// A cost-model stand-in that draws a projection ([`crate::render::SyntheticRenderer`]):
    /// for tests and machines where the renderer cannot run at all. Not for clinical pictures.
    Synthetic,
}

impl BackendChoice {
    pub const ALL: [BackendChoice; 5] = [
        BackendChoice::Auto,
        BackendChoice::Renderer(BackendKind::Gpu),
        BackendChoice::Renderer(BackendKind::Cpu),
        BackendChoice::Renderer(BackendKind::Reference),
        BackendChoice::Synthetic,
    ];

    pub fn name(self) -> &'static str {
        match self {
            BackendChoice::Auto => "auto",
            BackendChoice::Renderer(kind) => kind.name(),
            BackendChoice::Synthetic => "synthetic",
        }
    }

    /// What each choice means, for `--help`.
    fn help(self) -> &'static str {
        match self {
            BackendChoice::Auto => "a hardware GPU if there is one, else the CPU path",
            BackendChoice::Renderer(BackendKind::Gpu) => "wgpu on the first adapter",
            BackendChoice::Renderer(BackendKind::Cpu) => "the renderer's CPU path",
            BackendChoice::Renderer(BackendKind::Reference) => {
                "the renderer's f64 reference path (slow; for comparisons)"
            }
            BackendChoice::Synthetic => "a cost-model stand-in for tests, no real picture",
        }
    }
}

impl FromStr for BackendChoice {
    type Err = protocol::UnknownName;
    /// The server's own choices and the renderer's backends, read as every named value is.
    fn from_str(s: &str) -> Result<Self, protocol::UnknownName> {
        protocol::parse_name("backend", &BackendChoice::ALL, BackendChoice::name, s)
    }
}

impl Serialize for BackendChoice {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.name())
    }
}

impl<'de> Deserialize<'de> for BackendChoice {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

impl std::fmt::Display for BackendChoice {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl clap::ValueEnum for BackendChoice {
    fn value_variants<'a>() -> &'a [Self] {
        &BackendChoice::ALL
    }

    fn to_possible_value(&self) -> Option<clap::builder::PossibleValue> {
        Some(clap::builder::PossibleValue::new(self.name()).help(self.help()))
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
    /// On shutdown, how long to wait for the frame in flight and the recorders (seconds).
    pub shutdown_grace_s: f64,
    /// Decoder bounds (`protocol::Limits`: every size from the wire is checked before anything
    /// is allocated for it).
    pub limits: protocol::Limits,
    /// The scene every new stream starts with.
    pub default_scene: SceneRequest,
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
    /// The live audit of the accuracy claim.
    pub audit: crate::audit::AuditConfig,
    /// Record every incoming volume to NRRD files under this folder (one sub-folder per stream).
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
    /// Slice planes, freeze and cine review (`[review]`).
    pub review: crate::review::ReviewConfig,
    /// HTTPS for the dashboard, its API and WebSocket.
    pub tls: TlsConfig,
    /// Who may send volumes, which origins may change state, plain HTTP off loopback.
    pub access: AccessConfig,
    /// The global memory budget.
    pub memory: MemoryConfig,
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
            limits: protocol::Limits::default(),
            default_scene: SceneRequest::default(),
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
            audit: crate::audit::AuditConfig::default(),
            record_dir: None,
            record_queue: 32,
            record_max_volumes: 10_000,
            record_segment_frames: crate::record::DEFAULT_SEGMENT_FRAMES,
            record_segment_mib: crate::record::DEFAULT_SEGMENT_BYTES >> 20,
            record_fsync: true,
            review: crate::review::ReviewConfig::default(),
            shutdown_grace_s: 5.0,
            tls: TlsConfig::default(),
            access: AccessConfig::default(),
            memory: MemoryConfig::default(),
        }
    }
}

/// Why a file the server reads at start-up (config, frontier) could not be read.
#[derive(Debug, Error)]
pub enum TextFileError {
    #[error("cannot read {path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path} is {len} bytes, more than the {max} accepted")]
    TooLarge { path: String, len: u64, max: u64 },
}

/// Reads a text file of at most `max` bytes; a larger one is refused before it is read.
pub fn read_bounded(path: &Path, max: u64) -> Result<String, TextFileError> {
    let io = |source| TextFileError::Io {
        path: path.display().to_string(),
        source,
    };
    let len = std::fs::metadata(path).map_err(io)?.len();
    if len > max {
        return Err(TextFileError::TooLarge {
            path: path.display().to_string(),
            len,
            max,
        });
    }
    std::fs::read_to_string(path).map_err(io)
}

/// Why a configuration was refused.
#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("config file: {0}")]
    File(#[from] TextFileError),
    #[error("config file is not valid TOML for this server: {0}")]
    Toml(#[from] toml::de::Error),
    #[error("config value out of range: {0}")]
    Range(String),
}

/// `Ok` when `lo ≤ v ≤ hi`, else the message naming the key, its value and its range.
pub fn in_range<T: PartialOrd + std::fmt::Display>(
    key: &str,
    v: T,
    lo: T,
    hi: T,
) -> Result<(), String> {
    if lo <= v && v <= hi {
        Ok(())
    } else {
        Err(format!("{key} = {v} must be in [{lo}, {hi}]"))
    }
}

/// `Ok` for a duration in seconds in `(0, max]`.
fn positive_secs(key: &str, v: f64, max: f64) -> Result<(), String> {
    if v > 0.0 && v <= max {
        Ok(())
    } else {
        Err(format!("{key} = {v} must be in (0, {max}] seconds"))
    }
}

/// `Ok` for a fraction in `[0, 0.9)`: more would leave nothing of the deadline.
fn fraction(key: &str, v: f64) -> Result<(), String> {
    if (0.0..0.9).contains(&v) {
        Ok(())
    } else {
        Err(format!("{key} = {v} must be in [0, 0.9)"))
    }
}

impl ServerConfig {
    pub fn from_toml_str(s: &str) -> Result<ServerConfig, ConfigError> {
        let c: ServerConfig = toml::from_str(s)?;
        c.validate()?;
        Ok(c)
    }

    pub fn load(path: &Path) -> Result<ServerConfig, ConfigError> {
        ServerConfig::from_toml_str(&read_bounded(path, MAX_CONFIG_FILE_BYTES)?)
    }

    /// Checks every knob's range, so a bad file fails at start-up with the field's name.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let (l, c) = (&self.limits, &self.controller);
        let (lo, hi) = (MIN_SLICE_DISTANCE, MAX_SLICE_DISTANCE);
        let slice_range = if c.min_slice_distance <= c.max_slice_distance {
            in_range(
                "controller.min_slice_distance",
                c.min_slice_distance,
                lo,
                hi,
            )
            .and(in_range(
                "controller.max_slice_distance",
                c.max_slice_distance,
                lo,
                hi,
            ))
        } else {
            Err("controller.min_slice_distance must be ≤ max_slice_distance".into())
        };
        let patience = if c.max_upgrade_patience >= c.upgrade_patience {
            in_range(
                "controller.upgrade_patience",
                c.upgrade_patience,
                1,
                u32::MAX,
            )
        } else {
            Err("controller.upgrade_patience must be ≤ max_upgrade_patience".into())
        };
        let prior = if c.cost_prior.iter().all(|v| v.is_finite() && *v >= 0.0) {
            Ok(())
        } else {
            Err(format!(
                "controller.cost_prior = {:?} must be finite and non-negative",
                c.cost_prior
            ))
        };
        [
            in_range("max_connections", self.max_connections, 1, 100_000),
            in_range("max_streams", self.max_streams, 1, 10_000),
            positive_secs("read_timeout_s", self.read_timeout_s, 86_400.0),
            positive_secs("message_timeout_s", self.message_timeout_s, 86_400.0),
            in_range("limits.max_axis", l.max_axis, 1, u32::MAX),
            in_range("limits.max_voxels", l.max_voxels, 1, u64::MAX),
            in_range("limits.max_body_bytes", l.max_body_bytes, 64, u64::MAX),
            in_range("jpeg_quality", self.jpeg_quality, 1, 100),
            positive_secs("stream_active_s", self.stream_active_s, 3_600.0),
            in_range("broadcast_capacity", self.broadcast_capacity, 1, 1024),
            in_range("stats_window", self.stats_window, 1, 1_000_000),
            positive_secs("shutdown_grace_s", self.shutdown_grace_s, 3_600.0),
            in_range(
                "rate_ewma_alpha",
                self.rate_ewma_alpha,
                f64::MIN_POSITIVE,
                1.0,
            ),
            in_range("rate_window", self.rate_window, 2, 1000),
            in_range("record_queue", self.record_queue, 1, 4096),
            in_range(
                "record_segment_frames",
                self.record_segment_frames,
                1,
                crate::record::MAX_SEGMENT_FRAMES,
            ),
            in_range("record_segment_mib", self.record_segment_mib, 1, 1 << 20),
            fraction("controller.headroom", c.headroom),
            in_range("controller.miss_target", c.miss_target, 1e-4, 1.0),
            fraction("controller.max_headroom", c.max_headroom),
            in_range(
                "controller.spread_window",
                c.spread_window,
                crate::controller::MIN_SPREAD_FRAMES,
                100_000,
            ),
            fraction("controller.upgrade_margin", c.upgrade_margin),
            patience,
            in_range("controller.forgetting", c.forgetting, 0.5, 1.0),
            prior,
            slice_range,
            in_range("controller.decisions_kept", c.decisions_kept, 1, 100_000),
            self.review.validate(),
            self.tls.validate(),
            self.access.validate(),
            self.memory.validate(),
            c.calibration.validate(),
            self.audit.validate(),
        ]
        .into_iter()
        .collect::<Result<(), String>>()
        .map_err(ConfigError::Range)?;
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
        use crate::scene::MethodChoice;
        use renderer::Method;
        let names =
            Method::ALL.map(|m| [(m.name().to_owned(), m), (m.name().replace('-', "_"), m)]);
        for (name, want) in names.into_iter().flatten() {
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
    fn backend_names_round_trip() {
        for c in BackendChoice::ALL {
            assert_eq!(c.name().parse::<BackendChoice>(), Ok(c));
            let cfg = ServerConfig::from_toml_str(&format!("backend = \"{c}\"")).unwrap();
            assert_eq!(cfg.backend, c);
            assert!(
                ServerConfig {
                    backend: c,
                    ..ServerConfig::default()
                }
                .validate()
                .is_ok()
            );
        }
        // The server's own choices are read like the renderer's: case and spaces aside.
        for (given, want) in [
            ("AUTO", BackendChoice::Auto),
            (" Synthetic", BackendChoice::Synthetic),
            ("CPU", BackendChoice::Renderer(BackendKind::Cpu)),
        ] {
            assert_eq!(given.parse::<BackendChoice>(), Ok(want), "{given:?}");
        }
        let e = ServerConfig::from_toml_str("backend = \"lavapipe\"").unwrap_err();
        assert!(
            e.to_string()
                .contains("auto, gpu, cpu, reference, synthetic"),
            "{e}"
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
        // A headroom above `max_headroom` is the least the controller keeps, not an error.
        assert!(ServerConfig::from_toml_str("[controller]\nheadroom = 0.5\n").is_ok());
        for bad in [
            "max_connections = 0",
            "read_timeout_s = -1.0",
            "jpeg_quality = 101",
            "[controller]\nheadroom = 0.95",
            "[controller]\nforgetting = 0.1",
            "[controller]\nmiss_target = 0.0",
            "[controller]\nmiss_target = 1.5",
            "[controller]\nmax_headroom = 0.95",
            "[controller]\nspread_window = 5",
            "unknown_key = 1",
            "[default_scene]\nviewport = [0, 10]",
            "record_segment_frames = 0",
            "record_segment_frames = 20001",
            "record_segment_mib = 0",
            "[default_scene]\npreset = \"no-such-preset\"",
            "[controller]\nmax_slice_distance = 100.0",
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
