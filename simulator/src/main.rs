//! `simulator`: generate phantom volumes, record sequences, stream them (native or
//! OpenIGTLink), or serve them as an OpenIGTLink server the way PLUS does.

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use protocol::ScalarType;
use simulator::phantom::{Generator, PhantomKind, PhantomSpec};
use std::path::PathBuf;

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
    /// Write one phantom volume as a 3D NRRD file.
    Generate {
        #[command(flatten)]
        phantom: PhantomArgs,
        /// Time in the cardiac cycle, seconds (0 = end-diastole).
        #[arg(long, default_value_t = 0.0)]
        time: f64,
        /// Output file (.nrrd).
        #[arg(long)]
        out: PathBuf,
    },
    /// Write a 4D sequence (3D Slicer's .seq.nrrd) of consecutive volumes.
    Record {
        #[command(flatten)]
        phantom: PhantomArgs,
        /// Number of volumes.
        #[arg(long, default_value_t = 25)]
        frames: u32,
        /// Volumes per second of phantom time (the timestamps step by 1/rate).
        #[arg(long, default_value_t = 25.0)]
        rate: f64,
        /// Output file (.seq.nrrd).
        #[arg(long)]
        out: PathBuf,
    },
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
        if let Some(bad) = dims.iter().find(|&&d| !(2..=512).contains(&d)) {
            bail!("dimension {bad} out of range 2–512");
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
        Command::Generate { phantom, time, out } => {
            let spec = phantom.spec()?;
            let v = Generator::new(&spec, phantom.seed).generate(time);
            simulator::nrrd::write_volume(&out, &v)
                .with_context(|| format!("writing {}", out.display()))?;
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
            simulator::nrrd::write_sequence(&out, &vols)
                .with_context(|| format!("writing {}", out.display()))?;
            eprintln!("wrote {} ({} frames)", out.display(), vols.len());
        }
    }
    Ok(())
}
