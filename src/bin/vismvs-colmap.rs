//! COLMAP interoperability.
//!
//! Import (the default): a COLMAP sparse model of undistorted images -> the MVSNet general layout.
//! Export: MVSNet-layout depth maps -> a COLMAP dense workspace for `colmap stereo_fusion`.
//!
//! ```text
//! vismvs-colmap --sparse DENSE/sparse --images DENSE/images --out SCENE [--max-d 256] ...
//! vismvs-colmap --config run.yaml          # its colmap: section
//! vismvs-colmap export --depth DIR --out WORKSPACE
//! ```
use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use vismvsnet::colmap::{self, ExportOptions, ImportJob, MvsLayout};

#[derive(Parser)]
#[command(
    version,
    about = "Import COLMAP sparse models into the MVSNet layout, or export depth maps as a COLMAP workspace"
)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    import: ImportArgs,
}

#[derive(Subcommand)]
enum Command {
    /// Write depth maps (and normal maps from them) as a COLMAP dense workspace.
    Export(ExportArgs),
}

#[derive(Args)]
struct ImportArgs {
    /// YAML file with a `colmap:` section (flags override its fields).
    #[arg(long)]
    config: Option<PathBuf>,
    /// The sparse model folder (cameras, images, points3D as .bin or .txt), e.g. DENSE/sparse
    /// after `colmap image_undistorter`.
    #[arg(long, required_unless_present = "config")]
    sparse: Option<PathBuf>,
    /// The folder the model's image names are relative to.
    #[arg(long, required_unless_present = "config")]
    images: Option<PathBuf>,
    /// Output folder: images/, cams/, pair.txt, image_ids.txt.
    #[arg(long, required_unless_present = "config")]
    out: Option<PathBuf>,
    /// Depth hypotheses per view; 0 = one per pixel of inverse-depth change [default: 256].
    #[arg(long)]
    max_d: Option<usize>,
    /// The depth interval is divided by this [default: 1].
    #[arg(long)]
    interval_scale: Option<f64>,
    /// View selection: preferred triangulation angle (degrees) [default: 5].
    #[arg(long)]
    theta0: Option<f64>,
    /// View selection: σ below θ0 (degrees) [default: 1].
    #[arg(long)]
    sigma1: Option<f64>,
    /// View selection: σ above θ0 (degrees) [default: 10].
    #[arg(long)]
    sigma2: Option<f64>,
    /// Source views kept per view [default: 10].
    #[arg(long)]
    top: Option<usize>,
}

impl ImportArgs {
    /// The config file's `colmap:` section (or the defaults) with the given flags applied.
    fn resolve(self) -> anyhow::Result<ImportJob> {
        let mut j = match &self.config {
            Some(p) => ImportJob::load(p)?,
            None => ImportJob::default(),
        };
        vismvsnet::override_fields!(j, self;
            sparse, images, out, max_d, interval_scale, theta0, sigma1, sigma2, top
        );
        Ok(j)
    }
}

#[derive(Args)]
struct ExportArgs {
    /// An MVSNet-layout folder with cams and PFM depth maps (a BlendedMVS-style scene, or an
    /// inference output).
    #[arg(long)]
    depth: PathBuf,
    /// The workspace to write.
    #[arg(long)]
    out: PathBuf,
    /// Grid step (pixels) of the sparse points seeded from the depth maps.
    #[arg(long, default_value_t = ExportOptions::default().point_stride)]
    point_stride: usize,
}

fn main() {
    vismvsnet::cli::finish(run(Cli::parse()).map(|()| true))
}

fn run(cli: Cli) -> anyhow::Result<()> {
    if let Some(Command::Export(a)) = cli.command {
        let layout = MvsLayout::detect(&a.depth)?;
        let opts = ExportOptions {
            point_stride: a.point_stride,
            ..ExportOptions::default()
        };
        let r = colmap::export_workspace(&layout, &a.out, &opts)
            .with_context(|| format!("exporting {} to {}", a.depth.display(), a.out.display()))?;
        println!(
            "exported {} views ({}), {} depth pixels, {} sparse points to {}",
            r.views,
            layout.name,
            r.valid_pixels,
            r.points,
            a.out.display()
        );
        println!("fuse with: colmap stereo_fusion --workspace_path {} --input_type geometric --output_path fused.ply", a.out.display());
        return Ok(());
    }
    let job = cli.import.resolve()?;
    let opts = job.options()?;
    let (sparse, images, out) = (&job.sparse, &job.images, &job.out);
    let r = colmap::import_sparse(sparse, images, out, &opts)?;
    for s in &r.skipped {
        eprintln!(
            "warning: left out image {} ({}): {}",
            s.image_id, s.name, s.reason
        );
    }
    for v in &r.views {
        let max = v.depth.max.unwrap_or(f64::NAN);
        println!(
            "{:08} <- image {} {}: {} points, depth {:.4}..{:.4} ({:.1} hypotheses), {} sources",
            v.index,
            v.image_id,
            v.name,
            v.num_points,
            v.depth.start,
            max,
            v.depth.num_or(0),
            v.num_sources
        );
    }
    println!(
        "imported {} of {} images ({:?} model) to {}",
        r.views.len(),
        r.views.len() + r.skipped.len(),
        r.format,
        out.display()
    );
    Ok(())
}
