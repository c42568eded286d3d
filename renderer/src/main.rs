//! `renderer render`: renders one volume (a NRRD or MetaImage file, or a simulator phantom) to
//! PNG / EXR.

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use renderer::{BackendKind, Fidelity, Method, Renderer, Scene};
use std::path::PathBuf;

#[derive(Parser, Debug)]
#[command(
    name = "renderer",
    about = "Convolution-based volume illumination renderer"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Render one frame.
    Render(RenderArgs),
}

#[derive(Parser, Debug)]
struct RenderArgs {
    /// Volume file: NRRD (.nrrd, .nhdr) or MetaImage (.mha, .mhd), 3D or 4D.
    #[arg(long, conflicts_with = "phantom")]
    volume: Option<PathBuf>,
    /// Frame of a 4D --volume to render (0-based).
    #[arg(long, requires = "volume", default_value_t = 0)]
    frame: u64,
    /// Intensity window LO,HI of --volume mapped onto the voxel range, whatever the stored type
    /// (default: u8/u16 as stored, others through the file's or the stored range).
    #[arg(long, value_name = "LO,HI", requires = "volume")]
    window: Option<protocol::file::Window>,
    /// Simulator phantom: heart, shell, sphere-plane, marschner-lobb.
    #[arg(long)]
    phantom: Option<String>,
    /// Phantom edge length in voxels.
    #[arg(long, default_value_t = 128)]
    phantom_size: u32,
    /// Clean phantom (no sector, no speckle) instead of the realistic echo.
    #[arg(long)]
    clean: bool,
    /// Phantom time (s).
    #[arg(long, default_value_t = 0.0)]
    time: f64,
    /// Scene TOML; default: the built-in scene for the phantom (or `heart`).
    #[arg(long)]
    scene: Option<PathBuf>,
    #[arg(long)]
    out: PathBuf,
    #[arg(long)]
    exr: Option<PathBuf>,
    /// gpu, cpu or reference (the f64 path); default: a hardware GPU if there is one, else cpu.
    #[arg(long)]
    backend: Option<BackendKind>,
    /// raycast, raycast-phong, ics, scs, pi-ics or pi-scs (`pi_ics`-style spellings also work).
    #[arg(long)]
    method: Option<Method>,
    #[arg(long)]
    slice_distance: Option<f32>,
    #[arg(long)]
    subsamples: Option<u32>,
    #[arg(long)]
    fidelity: Option<Fidelity>,
    /// Transfer function preset: tissue, myocardium, sharp, soft.
    #[arg(long)]
    tf: Option<String>,
    #[arg(long)]
    width: Option<u32>,
    #[arg(long)]
    height: Option<u32>,
    /// Print the effective scene as TOML.
    #[arg(long)]
    print_scene: bool,
}

/// Frame `frame` of a volume file, through `protocol::file` (logs how its samples were mapped).
fn load_volume(
    path: &std::path::Path,
    frame: u64,
    window: Option<protocol::file::Window>,
) -> Result<protocol::Volume> {
    let opts = protocol::file::ReadOptions {
        window,
        frames: protocol::file::FrameSelect::One(frame),
        ..Default::default()
    };
    let f = protocol::file::read(path, &opts)?;
    tracing::info!(
        "{}: {} {}, frame {frame} of {}, {}",
        path.display(),
        f.format,
        if f.is_sequence { "sequence" } else { "volume" },
        f.frame_count,
        f.mapping
    );
    f.frames
        .into_iter()
        .next()
        .with_context(|| format!("{}: no frame {frame}", path.display()))
}

/// Log lines go to stderr (stdout carries `--print-scene`); `RUST_LOG` overrides the `info` level.
fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::builder()
        .with_default_directive(tracing::Level::INFO.into())
        .from_env_lossy();
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

fn main() -> Result<()> {
    init_logging();
    let Cmd::Render(a) = Cli::parse().cmd;
    let (mut volume, default_scene) = match (&a.volume, &a.phantom) {
        (Some(p), None) => (load_volume(p, a.frame, a.window)?, "heart".to_string()),
        (None, Some(name)) => {
            let kind: simulator::phantom::PhantomKind = name
                .parse()
                .map_err(|e| anyhow::anyhow!("--phantom {name}: {e}"))?;
            let dims = [a.phantom_size; 3];
            let spec = if a.clean {
                simulator::phantom::PhantomSpec::clean(kind, dims)
            } else {
                simulator::phantom::PhantomSpec::new(kind, dims)
            };
            (simulator::phantom::generate(&spec, a.time, 1), name.clone())
        }
        _ => bail!("give exactly one of --volume or --phantom"),
    };
    let bad = volume.sanitize_non_finite();
    if bad > 0 {
        tracing::warn!("{bad} non-finite voxels replaced by 0");
    }
    let mut scene = match &a.scene {
        Some(p) => Scene::load(p)?,
        None => Scene::builtin(&default_scene).unwrap_or_default(),
    };
    if let Some(m) = a.method {
        scene.method = m;
    }
    if let Some(d) = a.slice_distance {
        scene.slice_distance = d;
    }
    if let Some(n) = a.subsamples {
        scene.subsamples = n;
    }
    if let Some(f) = a.fidelity {
        scene.fidelity = f;
    }
    if let Some(t) = &a.tf {
        scene.transfer_function = renderer::TransferFunction::preset(t).with_context(|| {
            format!(
                "unknown --tf {t}; allowed: {:?}",
                renderer::TransferFunction::PRESETS
            )
        })?;
    }
    if let Some(w) = a.width {
        scene.viewport.width = w;
    }
    if let Some(h) = a.height {
        scene.viewport.height = h;
    }
    scene.validate()?;
    if a.print_scene {
        println!("{}", scene.to_toml_string());
    }
    let mut r = match a.backend {
        Some(k) => Renderer::new(k)?,
        None => Renderer::new_auto()?,
    };
    let frame = r.render(&volume, &scene)?;
    renderer::output::write_png(&frame, &a.out)?;
    if let Some(e) = &a.exr {
        renderer::output::write_exr(&frame, e)?;
    }
    let s = &frame.stats;
    eprintln!(
        "{}: {} {}x{} d={} n={} slices={} skipped={} upload={:.1} ms render={:.1} ms clamp={} ({:.1}°) pi_rebuilt={} ({:.1} ms) pipeline: {}",
        r.backend_description(),
        scene.method,
        frame.width,
        frame.height,
        scene.slice_distance,
        scene.subsamples,
        s.slices,
        s.slices_skipped,
        s.upload_s * 1e3,
        s.render_s * 1e3,
        s.light_clamped,
        s.clamp_angle_deg,
        s.preintegration_rebuilt,
        s.preintegration_build_s * 1e3,
        s.pipeline
    );
    Ok(())
}
