//! COLMAP interoperability.
//!
//! Import (the default): a COLMAP sparse model of undistorted images -> the MVSNet general layout.
//! Export: MVSNet-layout depth maps -> a COLMAP dense workspace for `colmap stereo_fusion`.
//!
//! ```text
//! vismvs-colmap --sparse DENSE/sparse --images DENSE/images --out SCENE [--max-d 256] ...
//! vismvs-colmap export --depth DIR --out WORKSPACE
//! ```
use std::path::PathBuf;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use vismvsnet::colmap::{self, ExportOptions, ImportOptions, MvsLayout};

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
    /// The sparse model folder (cameras, images, points3D as .bin or .txt), e.g. DENSE/sparse
    /// after `colmap image_undistorter`.
    #[arg(long, required = true)]
    sparse: Option<PathBuf>,
    /// The folder the model's image names are relative to.
    #[arg(long, required = true)]
    images: Option<PathBuf>,
    /// Output folder: images/, cams/, pair.txt, image_ids.txt.
    #[arg(long, required = true)]
    out: Option<PathBuf>,
    /// Depth hypotheses per view; 0 = one per pixel of inverse-depth change.
    #[arg(long, default_value_t = 256)]
    max_d: usize,
    /// The depth interval is divided by this.
    #[arg(long, default_value_t = 1.0)]
    interval_scale: f64,
    /// View selection: preferred triangulation angle (degrees).
    #[arg(long, default_value_t = 5.0)]
    theta0: f64,
    /// View selection: σ below θ0 (degrees).
    #[arg(long, default_value_t = 1.0)]
    sigma1: f64,
    /// View selection: σ above θ0 (degrees).
    #[arg(long, default_value_t = 10.0)]
    sigma2: f64,
    /// Source views kept per view.
    #[arg(long, default_value_t = 10)]
    top: usize,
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
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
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
    let a = cli.import;
    let (sparse, images, out) = (
        a.sparse.expect("required"),
        a.images.expect("required"),
        a.out.expect("required"),
    );
    let opts = ImportOptions {
        max_d: a.max_d,
        interval_scale: a.interval_scale,
        theta0: a.theta0,
        sigma1: a.sigma1,
        sigma2: a.sigma2,
        top: a.top,
    };
    let r = colmap::import_sparse(&sparse, &images, &out, &opts)?;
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
