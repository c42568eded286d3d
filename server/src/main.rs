//! `server`: the streaming 4D-ultrasound render server.
//!
//! `serve` listens for volumes (native format and OpenIGTLink on one port), `connect` pulls
//! them from an OpenIGTLink image server (as PLUS serves them), `demo` serves and feeds itself a
//! simulated beating heart. Every limit and knob is a config-file key (`--config FILE`, see
//! `server print-config`) and a flag; flags win over the file.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use renderer::Method;
use server::config::{BackendChoice, ImageFormat, ServerConfig};
use server::connect::{ConnectOptions, RequestMode};
use server::demo::{MAX_DEMO_RATE, MAX_DEMO_SIZE, MIN_DEMO_SIZE};
use server::scene::MethodChoice;
use server::{Server, ServerHandle};
use tokio::net::TcpListener;
use tokio_util::sync::CancellationToken;

#[derive(Debug, Parser)]
#[command(
    name = "server",
    version,
    about = "Live 4D-ultrasound volume rendering server: ingest (native + OpenIGTLink), a render loop that adapts slice distance and method to the data rate, snapshots, statistics.",
    long_about = "Live 4D-ultrasound volume rendering server.\n\n\
        Volumes arrive over TCP (the native frame format and OpenIGTLink share one port, told apart by their first bytes) \
        or are pulled from an OpenIGTLink image server (`connect`). Every stream keeps only its newest volume (stale ones are \
        skipped and counted, never queued); one render thread renders each stream's newest volume with the method, slice \
        distance d and SCS sub-samples n that a controller picks per frame so the predicted frame time fits the deadline \
        D = min(inter-arrival period, latency budget) with a headroom, at the best accuracy the trade-off frontier allows.\n\n\
        Configuration: defaults < --config FILE (TOML, see `server print-config`) < flags."
)]
struct Cli {
    /// Log filter (tracing-subscriber syntax, e.g. `info`, `server=debug`); RUST_LOG also works.
    #[arg(long, global = true, default_value = "info", env = "SERVER_LOG")]
    log: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Listen for volumes (native + OpenIGTLink) and render them.
    Serve {
        #[command(flatten)]
        knobs: Knobs,
    },
    /// Connect to an OpenIGTLink image server (e.g. PLUS) and render its images.
    Connect {
        /// HOST:PORT of the OpenIGTLink server.
        addr: String,
        /// Device name to request (PLUS selects the channel by it); empty asks for any.
        #[arg(long, default_value = "")]
        device: String,
        /// Poll with GET_IMAGE every this many seconds (0.001–3600) instead of STT_IMAGE streaming.
        #[arg(long, value_name = "SECONDS")]
        poll_interval: Option<f64>,
        /// First reconnect delay (seconds, up to 3600); doubled per failure.
        #[arg(long, default_value_t = 0.5)]
        backoff_min: f64,
        /// Longest reconnect delay (seconds, up to 3600).
        #[arg(long, default_value_t = 10.0)]
        backoff_max: f64,
        /// Also listen for pushed volumes as `serve` does.
        #[arg(long)]
        also_listen: bool,
        #[command(flatten)]
        knobs: Knobs,
    },
    /// Serve and stream a simulated beating heart into it (the main job: no GPU or config needed).
    Demo {
        #[command(flatten)]
        demo: DemoArgs,
        #[command(flatten)]
        knobs: Knobs,
    },
    /// Print the effective configuration (defaults < --config < flags) as TOML.
    PrintConfig {
        #[command(flatten)]
        knobs: Knobs,
    },
}

/// Every limit and knob. Unset flags keep the config file's (or the default) value.
#[derive(Debug, Clone, Args)]
struct Knobs {
    /// TOML config file (every key: `server print-config`).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Ingest address, native + OpenIGTLink [default: 127.0.0.1:18944].
    #[arg(long, value_name = "ADDR")]
    listen: Option<std::net::SocketAddr>,
    /// Dashboard HTTP address, reserved for the dashboard [default: 127.0.0.1:8080].
    #[arg(long, value_name = "ADDR")]
    http_listen: Option<std::net::SocketAddr>,
    /// Most connections at once; more are closed at accept [default: 32].
    #[arg(long)]
    max_connections: Option<usize>,
    /// Most distinct streams; volumes of further streams are rejected [default: 16].
    #[arg(long)]
    max_streams: Option<usize>,
    /// Close a connection silent for this long (seconds) [default: 10].
    #[arg(long, value_name = "SECONDS")]
    read_timeout: Option<f64>,
    /// Close a connection whose message is incomplete this long after its first byte
    /// (seconds; stops trickling senders) [default: 30].
    #[arg(long, value_name = "SECONDS")]
    message_timeout: Option<f64>,
    /// Largest accepted volume axis (voxels) [default: 1024].
    #[arg(long)]
    max_axis: Option<u32>,
    /// Largest accepted voxel count per volume [default: 512³].
    #[arg(long)]
    max_voxels: Option<u64>,
    /// Largest accepted message body (bytes) [default: 1 GiB + 1 MiB: a 512³ f64 volume].
    #[arg(long)]
    max_body_bytes: Option<u64>,
    /// Accept OpenIGTLink messages whose CRC does not match (some senders write 0).
    #[arg(long)]
    no_igtl_crc: bool,
    /// Renderer backend [default: auto]: auto takes a hardware GPU if there is one, else the
    /// fast CPU path; reference is the f64 proving path (slow, for checks); synthetic renders
    /// a cheap projection in the cost model's frame time (tests, not for clinical pictures).
    #[arg(long, value_enum)]
    backend: Option<BackendChoice>,
    /// Output image size WIDTHxHEIGHT [default: 256x256].
    #[arg(long, value_name = "WxH", value_parser = parse_viewport)]
    viewport: Option<[u32; 2]>,
    /// Scene preset of new streams (heart, sphere-plane, marschner-lobb, shell) [default: heart].
    #[arg(long)]
    preset: Option<String>,
    /// Latency budget (seconds): the deadline is min(inter-arrival period, this) [default: 0.1].
    #[arg(long, value_name = "SECONDS")]
    latency_budget: Option<f64>,
    /// Minimum accuracy: the largest acceptable error (mad-covered: mean abs. difference over
    /// covered pixels, 8-bit sRGB in [0, 1]; the frontier's, corrected by the audits); bounds d
    /// from above.
    #[arg(long, value_name = "MAD_COVERED")]
    max_error: Option<f64>,
    /// Fix the method (raycast, raycast-phong, ics, scs, pi-ics, pi-scs; the renderer's names,
    /// `pi_ics`-style spellings also accepted) or `auto` [default: auto].
    #[arg(long)]
    method: Option<String>,
    /// Live frame encoding [default: jpeg].
    #[arg(long, value_enum)]
    publish_format: Option<ImageFormat>,
    /// JPEG quality 1–100 [default: 85].
    #[arg(long)]
    jpeg_quality: Option<u8>,
    /// Frames buffered per live subscriber before a slow one skips [default: 8].
    #[arg(long)]
    broadcast_capacity: Option<usize>,
    /// Samples per stream kept for percentiles [default: 512].
    #[arg(long)]
    stats_window: Option<usize>,
    /// EWMA weight of the newest inter-arrival time (0–1] [default: 0.5].
    #[arg(long)]
    rate_alpha: Option<f64>,
    /// Arrivals the inter-arrival period (and so the deadline) is averaged over [default: 6].
    #[arg(long)]
    rate_window: Option<usize>,
    /// A stream shares the render thread if a volume arrived this recently (seconds) [default: 1].
    #[arg(long, value_name = "SECONDS")]
    stream_active: Option<f64>,
    /// Controller: decisions kept per stream for the statistics API [default: 256].
    #[arg(long)]
    decisions_kept: Option<usize>,
    /// Controller: longest upgrade patience after failed upgrades (frames) [default: 48].
    #[arg(long)]
    max_upgrade_patience: Option<u32>,
    /// Volumes queued per stream for the recorder before further ones are dropped [default: 32].
    #[arg(long)]
    record_queue: Option<usize>,
    /// Trade-study frontier file (JSON, schema in server/README.md) [default: built-in].
    #[arg(long, value_name = "FILE")]
    frontier: Option<PathBuf>,
    /// Controller: fraction of the deadline kept free [default: 0.15].
    #[arg(long)]
    headroom: Option<f64>,
    /// Controller: fraction of frames allowed over the deadline; the headroom grows with the
    /// measured frame-time spread until it predicts no more (1: fixed headroom) [default: 0.01].
    #[arg(long)]
    miss_target: Option<f64>,
    /// Controller: the largest headroom the frame-time spread may ask for [default: 0.35].
    #[arg(long)]
    max_headroom: Option<f64>,
    /// Controller: frames whose measured/predicted times make the spread [default: 100].
    #[arg(long)]
    spread_window: Option<usize>,
    /// Controller: extra fraction a better point must fit by before moving up [default: 0.1].
    #[arg(long)]
    upgrade_margin: Option<f64>,
    /// Controller: frames a better point must fit before moving up [default: 3].
    #[arg(long)]
    upgrade_patience: Option<u32>,
    /// Controller: RLS forgetting factor of the cost model [0.5, 1] [default: 0.85].
    #[arg(long)]
    forgetting: Option<f64>,
    /// Controller: smallest slice distance (voxels) [default: 0.1].
    #[arg(long)]
    min_slice_distance: Option<f32>,
    /// Controller: largest slice distance (voxels) [default: 8].
    #[arg(long)]
    max_slice_distance: Option<f32>,
    /// Record every incoming volume under this folder, one .seq.nrrd sequence per stream
    /// segment (3D Slicer opens it; `simulator stream --file` replays it).
    #[arg(long, value_name = "DIR")]
    record_dir: Option<PathBuf>,
    /// Most volumes recorded per stream (0: no bound) [default: 10000].
    #[arg(long)]
    record_max_volumes: Option<u64>,
    /// Start a new recording segment after this many frames (1–20000) [default: 1000].
    #[arg(long)]
    record_segment_frames: Option<u64>,
    /// Start a new recording segment before its data passes this many MiB [default: 1024].
    #[arg(long)]
    record_segment_mib: Option<u64>,
    /// Do not flush each recorded frame to disk (a crash still loses at most the frame being
    /// written; a power cut may lose what the OS had not written yet).
    #[arg(long)]
    no_record_fsync: bool,
    /// Seconds to wait on shutdown for the frame in flight and the recorders [default: 5].
    #[arg(long, value_name = "SECONDS")]
    shutdown_grace: Option<f64>,
    /// Dashboard HTTP server: write token, body limit, WebSocket limits.
    #[command(flatten)]
    http: server::http::HttpArgs,
    /// Review: the cine ring's size, the slice planes' axes.
    #[command(flatten)]
    review: server::review::ReviewArgs,
    /// HTTPS: certificate, key, reloading (config `[tls]`).
    #[command(flatten)]
    tls: server::http::TlsArgs,
    /// Who may send volumes and change state (config `[access]`).
    #[command(flatten)]
    access: server::access::AccessArgs,
    /// The global memory budget (config `[memory]`).
    #[command(flatten)]
    memory: server::budget::MemoryArgs,
    /// The live audit of the accuracy claim.
    #[command(flatten)]
    audit: server::audit::AuditArgs,
}

/// What the demo sends and what it does beside serving.
#[derive(Debug, Clone, Args)]
struct DemoArgs {
    /// Volumes per second the simulator sends (live 4D echo: 20–30; at most 1000).
    #[arg(long, default_value_t = 20.0)]
    rate: f64,
    /// Volume edge length in voxels (8–512).
    #[arg(long, default_value_t = 128)]
    size: u32,
    /// Send over OpenIGTLink instead of the native format.
    #[arg(long)]
    igtl: bool,
    /// Stop after this many seconds (default: run until Ctrl-C).
    #[arg(long, value_name = "SECONDS")]
    duration: Option<f64>,
    /// Write a PNG snapshot of the live frame into this folder every `--snapshot-every` s.
    #[arg(long)]
    snapshot_dir: Option<PathBuf>,
    /// Snapshot period (seconds, at least 0.5).
    #[arg(long, default_value_t = 5.0)]
    snapshot_every: f64,
    /// Print the stream statistics every this many seconds (0: never).
    #[arg(long, default_value_t = 5.0)]
    report_every: f64,
}

impl DemoArgs {
    /// Refuses values out of range, naming the flag.
    fn check(&self) -> Result<()> {
        let (rate, size) = (self.rate, self.size);
        if !(rate.is_finite() && rate > 0.0 && rate <= MAX_DEMO_RATE) {
            bail!("--rate = {rate} must be in (0, {MAX_DEMO_RATE}] volumes/s");
        }
        if !(MIN_DEMO_SIZE..=MAX_DEMO_SIZE).contains(&size) {
            bail!("--size = {size} must be in [{MIN_DEMO_SIZE}, {MAX_DEMO_SIZE}]");
        }
        if let Some(d) = self.duration
            && !(d.is_finite() && d > 0.0)
        {
            bail!("--duration = {d} must be a positive number of seconds");
        }
        let every = self.snapshot_every;
        if !(every.is_finite() && every >= MIN_SNAPSHOT_EVERY_S) {
            bail!("--snapshot-every = {every} must be at least {MIN_SNAPSHOT_EVERY_S} s");
        }
        let report = self.report_every;
        if !(report.is_finite() && report >= 0.0) {
            bail!("--report-every = {report} must be 0 (never) or a positive number of seconds");
        }
        Ok(())
    }
}

/// How long the demo waits at its end for the simulator to finish its stream.
const DEMO_GOODBYE: Duration = Duration::from_secs(5);

/// Shortest demo snapshot period (seconds): a PNG encode per frame would compete with rendering.
const MIN_SNAPSHOT_EVERY_S: f64 = 0.5;

fn parse_viewport(s: &str) -> Result<[u32; 2], String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected WIDTHxHEIGHT, got {s:?}"))?;
    let p = |v: &str| v.trim().parse::<u32>().map_err(|e| format!("{v:?}: {e}"));
    Ok([p(w)?, p(h)?])
}

impl Knobs {
    fn resolve(&self) -> Result<ServerConfig> {
        let mut c = match &self.config {
            Some(p) => ServerConfig::load(p).with_context(|| format!("config {}", p.display()))?,
            None => ServerConfig::default(),
        };
        use server::set_given as set;
        set!(c.listen, self.listen);
        set!(c.http_listen, self.http_listen);
        set!(c.max_connections, self.max_connections);
        set!(c.max_streams, self.max_streams);
        set!(c.read_timeout_s, self.read_timeout);
        set!(c.message_timeout_s, self.message_timeout);
        set!(c.limits.max_axis, self.max_axis);
        set!(c.limits.max_voxels, self.max_voxels);
        set!(c.limits.max_body_bytes, self.max_body_bytes);
        if let Some(b) = self.max_body_bytes {
            c.limits.max_resync_bytes = b.saturating_mul(2);
        }
        if self.no_igtl_crc {
            c.limits.verify_igtl_crc = false;
        }
        set!(c.backend, self.backend);
        set!(c.default_scene.viewport, self.viewport);
        set!(c.default_scene.preset, self.preset);
        set!(c.default_scene.latency_budget_s, self.latency_budget);
        set!(
            c.default_scene.max_error_mad_covered,
            self.max_error.map(Some)
        );
        self.audit.apply(&mut c.audit);
        if let Some(m) = &self.method {
            c.default_scene.method = if m == "auto" {
                MethodChoice::Auto
            } else {
                MethodChoice::Fixed(m.parse::<Method>().context("--method (or auto)")?)
            };
        }
        set!(c.publish_format, self.publish_format);
        set!(c.jpeg_quality, self.jpeg_quality);
        set!(c.broadcast_capacity, self.broadcast_capacity);
        set!(c.stats_window, self.stats_window);
        set!(c.rate_ewma_alpha, self.rate_alpha);
        set!(c.rate_window, self.rate_window);
        set!(c.stream_active_s, self.stream_active);
        set!(c.controller.decisions_kept, self.decisions_kept);
        set!(c.controller.max_upgrade_patience, self.max_upgrade_patience);
        set!(c.record_queue, self.record_queue);
        set!(c.frontier, self.frontier.clone().map(Some));
        set!(c.controller.headroom, self.headroom);
        set!(c.controller.miss_target, self.miss_target);
        set!(c.controller.max_headroom, self.max_headroom);
        set!(c.controller.spread_window, self.spread_window);
        set!(c.controller.upgrade_margin, self.upgrade_margin);
        set!(c.controller.upgrade_patience, self.upgrade_patience);
        set!(c.controller.forgetting, self.forgetting);
        set!(c.controller.min_slice_distance, self.min_slice_distance);
        set!(c.controller.max_slice_distance, self.max_slice_distance);
        set!(c.record_dir, self.record_dir.clone().map(Some));
        set!(c.record_max_volumes, self.record_max_volumes);
        set!(c.record_segment_frames, self.record_segment_frames);
        set!(c.record_segment_mib, self.record_segment_mib);
        if self.no_record_fsync {
            c.record_fsync = false;
        }
        set!(c.shutdown_grace_s, self.shutdown_grace);
        self.review.apply(&mut c.review);
        self.tls.apply(&mut c.tls);
        self.access.apply(&mut c.access);
        self.memory.apply(&mut c.memory);
        c.validate()?;
        Ok(c)
    }
}

/// Completes on Ctrl-C or SIGTERM.
async fn shutdown_signal() {
    let ctrl_c = async {
        if tokio::signal::ctrl_c().await.is_err() {
            std::future::pending::<()>().await;
        }
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => tracing::info!("Ctrl-C"),
        _ = term => tracing::info!("SIGTERM"),
    }
}

fn init_logging(filter: &str) {
    let env = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(filter));
    let _ = tracing_subscriber::fmt().with_env_filter(env).try_init();
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    init_logging(&cli.log);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("tokio runtime")?;
    rt.block_on(run(cli.command))
}

async fn start(knobs: &Knobs) -> Result<(Server, TcpListener)> {
    let cfg = knobs.resolve()?;
    let listener = TcpListener::bind(cfg.listen)
        .await
        .with_context(|| format!("cannot listen on {}", cfg.listen))?;
    // Building the renderer (a GPU device, shader compilation) blocks: not on a runtime thread.
    let server = tokio::task::spawn_blocking(move || Server::start(cfg))
        .await
        .context("start-up task")??;
    server::http::start(server.handle(), &knobs.http)
        .await
        .context("dashboard HTTP server")?;
    Ok((server, listener))
}

async fn run(command: Command) -> Result<()> {
    match command {
        Command::PrintConfig { knobs } => {
            let c = knobs.resolve()?;
            print!("{}", toml::to_string_pretty(&c).context("config to TOML")?);
            Ok(())
        }
        Command::Serve { knobs } => {
            let (server, listener) = start(&knobs).await?;
            server.run(listener, shutdown_signal()).await?;
            Ok(())
        }
        Command::Connect {
            addr,
            device,
            poll_interval,
            backoff_min,
            backoff_max,
            also_listen,
            knobs,
        } => {
            let opts = ConnectOptions {
                addr,
                device,
                mode: match poll_interval {
                    Some(interval_s) => RequestMode::Poll { interval_s },
                    None => RequestMode::Stream,
                },
                backoff_min_s: backoff_min,
                backoff_max_s: backoff_max,
                ..ConnectOptions::default()
            };
            run_connect(opts, also_listen, &knobs).await
        }
        Command::Demo { demo, knobs } => run_demo(demo, &knobs).await,
    }
}

/// `server connect`: the server fed by an OpenIGTLink client (and, with `--also-listen`, by
/// pushed volumes too).
async fn run_connect(opts: ConnectOptions, also_listen: bool, knobs: &Knobs) -> Result<()> {
    if let Err(e) = server::connect::validate(&opts) {
        bail!("{e}");
    }
    let cfg = knobs.resolve()?;
    let server = tokio::task::spawn_blocking(move || Server::start(cfg))
        .await
        .context("start-up task")??;
    let handle = server.handle();
    server::http::start(handle.clone(), &knobs.http)
        .await
        .context("dashboard HTTP server")?;
    let client = tokio::spawn(server::connect::run_client(
        handle.clone(),
        opts,
        handle.shutdown_token(),
    ));
    if also_listen {
        let a = handle.config().listen;
        let l = TcpListener::bind(a)
            .await
            .with_context(|| format!("cannot listen on {a}"))?;
        server.run(l, shutdown_signal()).await?;
    } else {
        server.run_without_listener(shutdown_signal()).await?;
    }
    let _ = client.await;
    Ok(())
}

/// `server demo`: the server fed by the simulator's heart over loopback, with periodic
/// snapshots and statistics lines.
async fn run_demo(demo: DemoArgs, knobs: &Knobs) -> Result<()> {
    demo.check()?;
    let DemoArgs {
        rate,
        size,
        igtl,
        duration,
        snapshot_dir,
        snapshot_every,
        report_every,
    } = demo;
    let (server, listener) = start(knobs).await?;
    let handle = server.handle();
    let addr = listener.local_addr()?;
    let stop = CancellationToken::new();
    let demo = server::demo::DemoSource {
        rate,
        size,
        igtl,
        addr,
    };
    println!(
        "demo: {size}³ heart at {rate} volumes/s over {} to {addr}; backend: {}",
        if igtl { "OpenIGTLink" } else { "native" },
        handle.status().backend
    );
    let feeder = tokio::spawn(demo.run(stop.clone()));
    let side = tokio::spawn(side_tasks(
        handle.clone(),
        snapshot_dir,
        snapshot_every,
        report_every,
    ));
    let h2 = handle.clone();
    let end = async move {
        match duration {
            Some(d) => {
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_secs_f64(d)) => {}
                    _ = shutdown_signal() => {}
                }
            }
            None => shutdown_signal().await,
        }
        stop.cancel();
        // The simulator says goodbye while the server still listens, so that its last
        // frame is confirmed rather than cut off by the shutdown.
        let _ = tokio::time::timeout(DEMO_GOODBYE, feeder).await;
    };
    server.run(listener, end).await?;
    side.abort();
    report(&h2);
    Ok(())
}

/// Periodic snapshots and statistics lines of the demo.
async fn side_tasks(
    handle: ServerHandle,
    snapshot_dir: Option<PathBuf>,
    snapshot_every: f64,
    report_every: f64,
) {
    let t0 = Instant::now();
    let mut next_snap = snapshot_every;
    let mut next_report = report_every;
    let mut n = 0u32;
    loop {
        tokio::time::sleep(Duration::from_millis(200)).await;
        let t = t0.elapsed().as_secs_f64();
        if let Some(dir) = &snapshot_dir
            && t >= next_snap
        {
            next_snap += snapshot_every;
            if let Some(stream) = handle.first_stream()
                && let Ok(png) = handle.snapshot_png(&stream)
            {
                let _ = std::fs::create_dir_all(dir);
                let path = dir.join(format!("demo-{n:03}.png"));
                match std::fs::write(&path, png) {
                    Ok(()) => tracing::info!(path = %path.display(), "snapshot"),
                    Err(e) => tracing::warn!(error = %e, "snapshot failed"),
                }
                n += 1;
            }
        }
        if report_every > 0.0 && t >= next_report {
            next_report += report_every;
            report(&handle);
        }
    }
}

fn report(handle: &ServerHandle) {
    for s in handle.streams() {
        let cur = s
            .render
            .current
            .map_or_else(|| "-".to_owned(), |c| c.to_string());
        println!(
            "{}: {:.1} vol/s {:.1} MB/s | recv {} rend {} stale {} rej {} | frame p50 {:.1} ms p99 {:.1} ms | latency p50 {:.1} ms | D {:.1} ms misses {} | {} est. error {} | audits {}{}",
            s.stream,
            s.volumes_per_s,
            s.mb_per_s,
            s.received,
            s.rendered,
            s.skipped_stale,
            s.rejected,
            s.render.frame_time_s.p50 * 1e3,
            s.render.frame_time_s.p99 * 1e3,
            s.render.latency_s.p50 * 1e3,
            s.deadline_s * 1e3,
            s.render.deadline_misses,
            cur,
            s.render
                .estimated_error_mad_covered
                .map_or_else(|| "–".to_owned(), |e| format!("{e:.4}")),
            s.audit.audited,
            s.audit.last.as_ref().map_or_else(String::new, |a| format!(
                " measured {:.4} ({} ×{:.2})",
                a.measured_error_mad_covered, a.settings, a.error_scale_after
            )),
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    fn method_of(args: &[&str]) -> Result<MethodChoice> {
        let cli = Cli::try_parse_from(args)?;
        let Command::Serve { knobs } = cli.command else {
            anyhow::bail!("not serve");
        };
        Ok(knobs.resolve()?.default_scene.method)
    }

    #[test]
    fn demo_flags_out_of_range_are_refused_by_name() {
        let check = |args: &[&str]| -> Result<()> {
            let cli = Cli::try_parse_from([&["server", "demo"][..], args].concat())?;
            let Command::Demo { demo, .. } = cli.command else {
                anyhow::bail!("not demo");
            };
            demo.check()
        };
        check(&[]).unwrap();
        check(&["--rate", "1000", "--size", "512", "--snapshot-every", "0.5"]).unwrap();
        for (args, flag) in [
            (&["--rate", "0"][..], "--rate"),
            (&["--rate", "1001"], "--rate"),
            (&["--rate", "NaN"], "--rate"),
            (&["--size", "7"], "--size"),
            (&["--size", "513"], "--size"),
            (&["--duration", "0"], "--duration"),
            (&["--snapshot-every", "0.1"], "--snapshot-every"),
            (&["--report-every=-1"], "--report-every"),
        ] {
            let e = check(args).unwrap_err().to_string();
            assert!(e.starts_with(flag), "{args:?}: {e}");
        }
    }

    #[test]
    fn method_flag_takes_the_renderers_names_and_the_old_ones() {
        let names =
            Method::ALL.map(|m| [(m.name().to_owned(), m), (m.name().replace('-', "_"), m)]);
        for (arg, want) in names.into_iter().flatten() {
            let got = method_of(&["server", "serve", "--method", &arg]).unwrap();
            assert_eq!(got, MethodChoice::Fixed(want), "{arg}");
        }
        assert_eq!(
            method_of(&["server", "serve", "--method", "auto"]).unwrap(),
            MethodChoice::Auto
        );
        let err = method_of(&["server", "serve", "--method", "phong"]).unwrap_err();
        assert!(format!("{err:#}").contains("raycast-phong"), "{err:#}");
    }

    #[test]
    fn backend_flag_takes_every_choice() {
        let backend = |arg: &str| -> Result<BackendChoice> {
            let cli = Cli::try_parse_from(["server", "serve", "--backend", arg])?;
            let Command::Serve { knobs } = cli.command else {
                anyhow::bail!("not serve");
            };
            Ok(knobs.resolve()?.backend)
        };
        for c in BackendChoice::ALL {
            assert_eq!(backend(c.name()).unwrap(), c);
        }
        assert!(backend("lavapipe").is_err());
        let mut cmd = Cli::command();
        let help = cmd
            .find_subcommand_mut("serve")
            .unwrap()
            .render_long_help()
            .to_string();
        for c in BackendChoice::ALL {
            assert!(help.contains(c.name()), "{c} not in --help:\n{help}");
        }
    }

    fn resolve(args: &[&str]) -> Result<ServerConfig> {
        let mut all = vec!["server", "serve"];
        all.extend_from_slice(args);
        let Command::Serve { knobs } = Cli::try_parse_from(all)?.command else {
            anyhow::bail!("not serve");
        };
        knobs.resolve()
    }

    #[test]
    fn security_flags_reach_the_config_and_bad_values_name_the_flag() {
        use server::budget::BudgetSetting;
        let c = resolve(&[
            "--tls-cert",
            "c.pem",
            "--tls-key",
            "k.pem",
            "--tls-reload-poll",
            "0",
            "--ingest-allow",
            "127.0.0.2/32=cart-,10.0.0.0/8",
            "--ingest-allow",
            "::1",
            "--allowed-origin",
            "https://echo.example.org",
            "--insecure-http",
            "--memory-budget",
            "512MiB",
            "--memory-wait",
            "0.5",
        ])
        .unwrap();
        assert!(c.tls.enabled());
        assert_eq!(c.tls.reload_poll_s, 0.0);
        let rules: Vec<String> = c
            .access
            .ingest_allow
            .unwrap()
            .iter()
            .map(|r| r.to_string())
            .collect();
        assert_eq!(rules, ["127.0.0.2/32=cart-", "10.0.0.0/8", "::1/128"]);
        assert_eq!(c.access.allowed_origins, ["https://echo.example.org"]);
        assert!(c.access.insecure_http);
        assert_eq!(c.memory.budget, BudgetSetting::Bytes(512 << 20));
        assert_eq!(c.memory.wait_s, 0.5);
        for (args, flag) in [
            (&["--ingest-allow", "10.0.0.1/8"][..], "--ingest-allow"),
            (&["--ingest-allow", "10.0.0.0/40"][..], "--ingest-allow"),
            (&["--tls-cert", "c.pem"][..], "--tls-key"),
            (&["--tls-key", "k.pem"][..], "--tls-cert"),
            (
                &["--tls-handshake-timeout", "0"][..],
                "--tls-handshake-timeout",
            ),
            (
                &["--allowed-origin", "evil.example"][..],
                "--allowed-origin",
            ),
            (&["--memory-budget", "1MiB"][..], "--memory-budget"),
            (&["--memory-budget", "lots"][..], "--memory-budget"),
            (&["--memory-wait=-1"][..], "--memory-wait"),
        ] {
            let e = format!("{:#}", resolve(args).unwrap_err());
            assert!(e.contains(flag), "{args:?}: {e}");
        }
    }

    #[test]
    fn help_lists_the_kebab_case_method_names() {
        let mut cmd = Cli::command();
        let serve = cmd.find_subcommand_mut("serve").unwrap();
        let help = serve.render_help().to_string();
        for name in ["raycast-phong", "pi-ics", "pi-scs"] {
            assert!(help.contains(name), "{name} not in --help:\n{help}");
        }
    }
}
