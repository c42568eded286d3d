//! `simulator`: generate phantom volumes, record sequences, stream them (native or
//! OpenIGTLink), or serve them as an OpenIGTLink server the way PLUS does; stream and serve
//! also replay recorded files (`--file`).

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use protocol::file::{Encoding, FileLimits, Window, WriteOptions};
use protocol::{ScalarType, WireFormat};
use simulator::phantom::{Generator, MAX_DIM, MIN_DIM, PhantomKind, PhantomSpec};
use simulator::stream::replay::DEFAULT_MAX_REPLAY_BYTES;
use simulator::stream::{
    CineLimits, CineMode, Fault, FaultPlan, Replay, ReplayOptions, Schedule, Segment, StreamConfig,
    run_client, run_igtl_server,
};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

/// Volumes per second when no rate or schedule is given.
const DEFAULT_RATE_HZ: f64 = 25.0;

#[derive(Debug, Parser)]
#[command(
    name = "simulator",
    version,
    about = "Synthetic 4D echo: a beating left ventricle (or analytic test phantoms) in a pyramidal sector, with speckle, as files or a paced network stream."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Write one phantom volume as a 3D file (NRRD or MetaImage, by the extension).
    Generate {
        #[command(flatten)]
        phantom: PhantomArgs,
        /// Time in the cardiac cycle, seconds (0 = end-diastole).
        #[arg(long, default_value_t = 0.0)]
        time: f64,
        /// Output file: .nrrd, .nhdr (+ data file), .mha or .mhd (+ data file).
        #[arg(long)]
        out: PathBuf,
        /// Data encoding: raw, or gzip (NRRD gzip, MetaImage CompressedData).
        #[arg(long, default_value = "raw")]
        encoding: Encoding,
    },
    /// Write a 4D sequence (3D Slicer's .seq.nrrd, or a 4D .mha) of consecutive volumes.
    Record {
        #[command(flatten)]
        phantom: PhantomArgs,
        /// Number of volumes.
        #[arg(long, default_value_t = 25)]
        frames: u32,
        /// Volumes per second of phantom time (the timestamps step by 1/rate).
        #[arg(long, default_value_t = 25.0)]
        rate: f64,
        /// Output file: .seq.nrrd (what Slicer opens as a sequence), .nhdr, .mha or .mhd.
        #[arg(long)]
        out: PathBuf,
        /// Data encoding: raw, or gzip (NRRD gzip, MetaImage CompressedData).
        #[arg(long, default_value = "raw")]
        encoding: Encoding,
    },
    /// Stream paced volumes to HOST:PORT (e.g. the server's ingest) as a client.
    Stream {
        /// Receiver address, HOST:PORT.
        #[arg(long)]
        to: String,
        /// Wire format.
        #[arg(long, value_enum, default_value_t = Format::Native)]
        format: Format,
        #[command(flatten)]
        source: SourceArgs,
        /// Do not reconnect after a disconnect (injected or not): stop instead.
        #[arg(long)]
        no_reconnect: bool,
        /// Most reconnections before giving up.
        #[arg(long, default_value_t = simulator::stream::DEFAULT_MAX_RECONNECTS)]
        max_reconnects: u32,
        /// Connect timeout, seconds.
        #[arg(long, default_value_t = 5.0)]
        connect_timeout_s: f64,
    },
    /// Listen as an OpenIGTLink server like PlusServer: push IMAGE to every client, answer
    /// GET_IMAGE / STT_IMAGE / STP_IMAGE.
    Serve {
        /// Address to listen on.
        #[arg(long, default_value = "127.0.0.1:18944")]
        listen: String,
        /// Most simultaneous connections; further ones are closed at once.
        #[arg(long, default_value_t = simulator::stream::DEFAULT_MAX_CONNECTIONS)]
        max_connections: usize,
        /// Send images only on request (GET_IMAGE, STT_IMAGE) instead of pushing them to every
        /// client from its connection on.
        #[arg(long)]
        no_push: bool,
        #[command(flatten)]
        source: SourceArgs,
    },
}

/// What a stream sends (the phantom, or a recorded file) and when: the options `stream` and
/// `serve` share.
#[derive(Debug, Clone, Args)]
struct SourceArgs {
    #[command(flatten)]
    pacing: PacingArgs,
    #[command(flatten)]
    phantom: PhantomArgs,
    #[command(flatten)]
    file: FileArgs,
}

impl SourceArgs {
    fn config(&self, target: String, format: WireFormat) -> Result<StreamConfig> {
        self.pacing
            .config(target, format, &self.phantom, &self.file)
    }
}

/// Wire format of a client stream.
#[derive(Debug, Clone, Copy, ValueEnum)]
enum Format {
    /// The native frame format (protocol/README.md).
    Native,
    /// OpenIGTLink IMAGE messages (header version 1).
    Igtl,
}

/// Recorded volumes to replay instead of the phantom.
#[derive(Debug, Clone, Args)]
struct FileArgs {
    /// Replay this file instead of the phantom: a 3D volume, a 4D sequence (.seq.nrrd, 4D
    /// .mha) or a folder of 3D files (NRRD, MetaImage). Sent at the file's own frame times
    /// unless --rate, --schedule, --ramp-to, --burst-every or --pause-every is given.
    #[arg(
        long,
        value_name = "PATH",
        conflicts_with_all = ["phantom", "size", "dims", "scalar", "clean", "no_speckle",
            "dynamic_range_db", "azimuth_deg", "elevation_deg", "depth_mm", "heart_rate",
            "ejection_fraction"]
    )]
    file: Option<PathBuf>,
    /// Replay: start again after the last frame (default: stop there).
    #[arg(long = "loop", requires = "file")]
    looped: bool,
    /// Replay: map this intensity window LO,HI onto the voxel range, whatever the stored type
    /// (default: u8/u16 as stored, others through the file's or the stored range; see
    /// protocol/README.md).
    #[arg(long, value_name = "LO,HI", requires = "file")]
    window: Option<Window>,
    /// Replay: most memory for the decoded frames, MiB.
    #[arg(long, default_value_t = DEFAULT_MAX_REPLAY_BYTES >> 20)]
    max_file_mib: u64,
    /// Replay: most frames (of a 4D file, or files of a folder).
    #[arg(long, default_value_t = protocol::file::DEFAULT_MAX_FRAMES)]
    max_file_frames: u64,
}

impl FileArgs {
    /// The replay, loaded (and logged), when --file is given.
    fn load(&self) -> Result<Option<Arc<Replay>>> {
        let Some(path) = &self.file else {
            return Ok(None);
        };
        if self.max_file_mib == 0 || self.max_file_frames == 0 {
            bail!("--max-file-mib and --max-file-frames must be at least 1");
        }
        let bytes = self.max_file_mib.saturating_mul(1 << 20);
        let opts = ReplayOptions {
            limits: FileLimits {
                max_data_bytes: bytes,
                max_frames: self.max_file_frames,
                ..FileLimits::default()
            },
            window: self.window,
            max_bytes: bytes,
        };
        let r = Replay::load(path, &opts)?;
        eprintln!("replaying {}", r.description());
        Ok(Some(Arc::new(r)))
    }
}

/// When volumes go out, what faults to inject, when to stop.
#[derive(Debug, Clone, Args)]
struct PacingArgs {
    /// Volumes per second [default: 25; a replay: the file's own frame times].
    #[arg(long)]
    rate: Option<f64>,
    /// Largest deviation of a send time from its schedule, milliseconds (uniform, seeded).
    #[arg(long, default_value_t = 0.0)]
    jitter_ms: f64,
    /// Every this many seconds of steady rate, send a burst (needs --burst-size).
    #[arg(long)]
    burst_every: Option<f64>,
    /// Volumes per burst.
    #[arg(long, default_value_t = 10)]
    burst_size: u32,
    /// Rate inside a burst, volumes per second.
    #[arg(long, default_value_t = 200.0)]
    burst_rate: f64,
    /// Every this many seconds of steady rate, pause (needs --pause-for).
    #[arg(long)]
    pause_every: Option<f64>,
    /// Length of each pause, seconds.
    #[arg(long, default_value_t = 1.0)]
    pause_for: f64,
    /// Ramp the rate from --rate to this value ...
    #[arg(long)]
    ramp_to: Option<f64>,
    /// ... over this many seconds, then stay there.
    #[arg(long, default_value_t = 10.0)]
    ramp_over: f64,
    /// TOML schedule file (segments steady / ramp / burst / pause; see simulator/README.md).
    /// Overrides the rate, burst, pause and ramp flags.
    #[arg(long)]
    schedule: Option<PathBuf>,
    /// Probability per volume of a random fault (0–1).
    #[arg(long, default_value_t = 0.0)]
    fault_rate: f64,
    /// Fault kinds drawn at --fault-rate (comma separated; default all): wrong-crc, truncated,
    /// oversized-header, garbage, disconnect-mid-frame.
    #[arg(long, value_delimiter = ',')]
    fault_kinds: Vec<Fault>,
    /// Faults at given sequence numbers, e.g. 10=wrong-crc,20=garbage.
    #[arg(long, value_delimiter = ',', value_parser = parse_fault_at)]
    fault_at: Vec<(u64, Fault)>,
    /// Stop after this many volumes.
    #[arg(long)]
    count: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long)]
    duration_s: Option<f64>,
    /// Cine loop: auto (when generation is slower than the rate), always or never.
    #[arg(long, value_enum, default_value_t = Cine::Auto)]
    cine: Cine,
    /// Most phases in a cine loop.
    #[arg(long, default_value_t = simulator::stream::source::DEFAULT_MAX_CINE_FRAMES)]
    max_cine_frames: usize,
    /// Most memory for a cine loop, MiB.
    #[arg(long, default_value_t = simulator::stream::source::DEFAULT_MAX_CINE_BYTES >> 20)]
    max_cine_mib: u64,
    /// Timestamp of the first volume in µs since the epoch (default: the wall clock); set it
    /// for a byte-identical stream.
    #[arg(long)]
    timestamp_base_us: Option<u64>,
    /// Stream / OpenIGTLink device name (≤ 20 bytes for OpenIGTLink).
    #[arg(long, default_value = "simulator")]
    device: String,
    /// Volumes generated ahead of their send time.
    #[arg(long, default_value_t = simulator::stream::DEFAULT_PREFETCH)]
    prefetch: usize,
    /// Write timeout per frame, seconds (a receiver that stops reading ends the stream).
    #[arg(long, default_value_t = 10.0)]
    write_timeout_s: f64,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Cine {
    Auto,
    Always,
    Never,
}

fn parse_fault_at(s: &str) -> Result<(u64, Fault), String> {
    let (seq, f) = s
        .split_once('=')
        .ok_or_else(|| format!("{s:?}: expected SEQUENCE=FAULT"))?;
    let seq = seq.trim().parse().map_err(|e| format!("{seq:?}: {e}"))?;
    Ok((
        seq,
        f.parse()
            .map_err(|e: protocol::UnknownName| e.to_string())?,
    ))
}

fn secs(s: f64, what: &str) -> Result<Duration> {
    if !(s.is_finite() && s >= 0.0) {
        bail!("{what} must be a non-negative number of seconds");
    }
    Ok(Duration::from_secs_f64(s))
}

impl PacingArgs {
    /// Whether a flag sets the pacing (else a replay keeps the file's own times).
    fn explicit(&self) -> bool {
        self.rate.is_some()
            || self.schedule.is_some()
            || self.ramp_to.is_some()
            || self.burst_every.is_some()
            || self.pause_every.is_some()
    }

    fn rate(&self) -> f64 {
        self.rate.unwrap_or(DEFAULT_RATE_HZ)
    }

    fn schedule(&self) -> Result<Schedule> {
        if let Some(path) = &self.schedule {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            return Ok(Schedule::from_toml(&text)?);
        }
        let s = match (self.ramp_to, self.burst_every, self.pause_every) {
            (Some(to), None, None) => Schedule {
                segments: vec![
                    Segment::Ramp {
                        from_hz: self.rate(),
                        to_hz: to,
                        duration_s: self.ramp_over,
                    },
                    Segment::Steady {
                        rate_hz: to,
                        duration_s: None,
                    },
                ],
                repeat: false,
            },
            (Some(_), _, _) => {
                bail!("--ramp-to cannot be combined with bursts or pauses: use --schedule")
            }
            (None, None, None) => Schedule::steady(self.rate()),
            (None, burst, pause) => {
                let period = burst.or(pause).unwrap_or(1.0);
                let mut segments = vec![Segment::Steady {
                    rate_hz: self.rate(),
                    duration_s: Some(period),
                }];
                if burst.is_some() {
                    segments.push(Segment::Burst {
                        count: self.burst_size,
                        rate_hz: self.burst_rate,
                    });
                }
                if pause.is_some() {
                    segments.push(Segment::Pause {
                        duration_s: self.pause_for,
                    });
                }
                Schedule {
                    segments,
                    repeat: true,
                }
            }
        };
        s.validate()?;
        Ok(s)
    }

    fn config(
        &self,
        target: String,
        format: WireFormat,
        phantom: &PhantomArgs,
        file: &FileArgs,
    ) -> Result<StreamConfig> {
        let mut c = StreamConfig::new(target, format, self.rate());
        c.schedule = self.schedule()?;
        c.jitter = secs(self.jitter_ms / 1e3, "--jitter-ms")?;
        c.faults = FaultPlan {
            at: self.fault_at.iter().copied().collect(),
            rate: self.fault_rate,
            kinds: self.fault_kinds.clone(),
        };
        c.spec = phantom.spec()?;
        c.seed = phantom.seed;
        c.count = self.count;
        c.duration = self
            .duration_s
            .map(|d| secs(d, "--duration-s"))
            .transpose()?;
        c.cine = match self.cine {
            Cine::Auto => CineMode::Auto,
            Cine::Always => CineMode::Always,
            Cine::Never => CineMode::Never,
        };
        c.cine_limits = CineLimits {
            max_frames: self.max_cine_frames.max(1),
            max_bytes: self.max_cine_mib.saturating_mul(1 << 20),
        };
        c.timestamp_base_us = self.timestamp_base_us;
        c.device.clone_from(&self.device);
        c.prefetch = self.prefetch;
        c.write_timeout = secs(self.write_timeout_s, "--write-timeout-s")?;
        if let Some(r) = file.load()? {
            if !self.explicit() && r.offsets().is_none() {
                eprintln!(
                    "the file has no frame times: replaying at {DEFAULT_RATE_HZ} volumes/s (--rate to change)"
                );
            }
            let schedule = self.explicit().then(|| c.schedule.clone());
            c = c.with_replay(r, file.looped, schedule);
        }
        c.validate()?;
        Ok(c)
    }
}

async fn ctrl_c() {
    if tokio::signal::ctrl_c().await.is_err() {
        std::future::pending::<()>().await;
    }
}

/// Scalar type of the voxels.
#[derive(Debug, Clone, Copy, ValueEnum)]
enum Scalar {
    U8,
    U16,
    F32,
}

/// What to generate: the phantom and its look.
#[derive(Debug, Clone, Args)]
pub struct PhantomArgs {
    /// Phantom: heart, shell, sphere-plane or marschner-lobb.
    #[arg(long, default_value = "heart")]
    phantom: PhantomKind,
    /// Edge length of a cubic volume, voxels (2–512).
    #[arg(long, default_value_t = 128)]
    size: u32,
    /// Non-cubic dimensions NX,NY,NZ (overrides --size).
    #[arg(long, value_delimiter = ',', num_args = 3)]
    dims: Option<Vec<u32>>,
    /// Voxel type.
    #[arg(long, value_enum, default_value_t = Scalar::U8)]
    scalar: Scalar,
    /// Speckle seed: the same seed and parameters give byte-identical volumes.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Clean phantom: no sector, no speckle, linear values (for rendering tests).
    #[arg(long)]
    clean: bool,
    /// Turn speckle off (keeps the sector, attenuation and compression).
    #[arg(long)]
    no_speckle: bool,
    /// Log-compression dynamic range, dB.
    #[arg(long, default_value_t = 55.0)]
    dynamic_range_db: f32,
    /// Sector azimuth opening angle, degrees.
    #[arg(long, default_value_t = 75.0)]
    azimuth_deg: f32,
    /// Sector elevation opening angle, degrees.
    #[arg(long, default_value_t = 75.0)]
    elevation_deg: f32,
    /// Imaging depth, mm.
    #[arg(long, default_value_t = 150.0)]
    depth_mm: f32,
    /// Heart rate, beats per minute.
    #[arg(long, default_value_t = 72.0)]
    heart_rate: f64,
    /// Ejection fraction of the left ventricle (0–0.95).
    #[arg(long, default_value_t = 0.60)]
    ejection_fraction: f64,
}

impl PhantomArgs {
    pub fn spec(&self) -> Result<PhantomSpec> {
        let dims = match &self.dims {
            Some(d) => [d[0], d[1], d[2]],
            None => [self.size; 3],
        };
        if let Some(bad) = dims.iter().find(|&&d| !(MIN_DIM..=MAX_DIM).contains(&d)) {
            bail!("dimension {bad} out of range {MIN_DIM}–{MAX_DIM}");
        }
        let mut spec = if self.clean {
            PhantomSpec::clean(self.phantom, dims)
        } else {
            PhantomSpec::new(self.phantom, dims)
        };
        spec.scalar = match self.scalar {
            Scalar::U8 => ScalarType::U8,
            Scalar::U16 => ScalarType::U16,
            Scalar::F32 => ScalarType::F32,
        };
        if !self.clean {
            spec.echo.speckle = !self.no_speckle;
            spec.echo.dynamic_range_db = Some(self.dynamic_range_db);
        }
        spec.sector.azimuth_deg = self.azimuth_deg;
        spec.sector.elevation_deg = self.elevation_deg;
        spec.sector.depth_max_mm = self.depth_mm;
        spec.heart.heart_rate_bpm = self.heart_rate;
        spec.heart.ejection_fraction = self.ejection_fraction;
        Ok(spec.sanitized())
    }
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::Generate {
            phantom,
            time,
            out,
            encoding,
        } => {
            let spec = phantom.spec()?;
            let v = Generator::new(&spec, phantom.seed).generate(time);
            protocol::file::write_volume(&out, &v, &WriteOptions { encoding })?;
            eprintln!(
                "wrote {} ({} {:?} {}, {:.2}×{:.2}×{:.2} mm voxels)",
                out.display(),
                spec.kind,
                v.dims,
                v.scalar_type(),
                v.spacing[0],
                v.spacing[1],
                v.spacing[2]
            );
        }
        Command::Record {
            phantom,
            frames,
            rate,
            out,
            encoding,
        } => {
            if !(rate.is_finite() && rate > 0.0) {
                bail!("--rate must be positive");
            }
            let spec = phantom.spec()?;
            let generator = Generator::new(&spec, phantom.seed);
            let vols: Vec<_> = (0..frames.max(1))
                .map(|i| {
                    let mut v = generator.generate(f64::from(i) / rate);
                    v.sequence = u64::from(i);
                    v
                })
                .collect();
            protocol::file::write_sequence(&out, &vols, &WriteOptions { encoding })?;
            eprintln!("wrote {} ({} frames)", out.display(), vols.len());
        }
        Command::Stream {
            to,
            format,
            source,
            no_reconnect,
            max_reconnects,
            connect_timeout_s,
        } => {
            let format = match format {
                Format::Native => WireFormat::Native,
                Format::Igtl => WireFormat::OpenIgtLink,
            };
            let mut config = source.config(to, format)?;
            config.reconnect = !no_reconnect;
            config.max_reconnects = max_reconnects;
            config.connect_timeout = secs(connect_timeout_s, "--connect-timeout-s")?;
            let rt = tokio::runtime::Runtime::new()?;
            let report = rt.block_on(run_client(config, ctrl_c()))?;
            eprintln!(
                "sent {} volumes ({} bytes) over {} connection(s) at {:.2} volumes/s; {} late (max {:.1} ms); faults {:?}; stopped: {:?}",
                report.frames,
                report.bytes,
                report.connections,
                report.mean_rate_hz(),
                report.late_frames,
                report.max_lateness.as_secs_f64() * 1e3,
                report.faults,
                report.stopped
            );
            if let Some(c) = &report.cine {
                eprintln!("cine loop: {}", c.reason);
            }
        }
        Command::Serve {
            listen,
            max_connections,
            no_push,
            source,
        } => {
            let mut config = source.config(listen.clone(), WireFormat::OpenIgtLink)?;
            config.max_connections = max_connections;
            config.push = !no_push;
            config.validate()?;
            let rt = tokio::runtime::Runtime::new()?;
            let report = rt.block_on(async {
                let listener = tokio::net::TcpListener::bind(&listen)
                    .await
                    .with_context(|| format!("listening on {listen}"))?;
                eprintln!("OpenIGTLink server on {}", listener.local_addr()?);
                Ok::<_, anyhow::Error>(run_igtl_server(listener, config, ctrl_c()).await?)
            })?;
            eprintln!("{report:?}");
        }
    }
    Ok(())
}
