//! Fuses the depth maps of an inference run into one point cloud (the official `fusion.py`,
//! docs/fusion.md).
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, ValueEnum};
use vismvsnet::cli::Legacy;
use vismvsnet::fusion::{fuse_official_to_ply, fuse_to_ply, FusionConfig};

/// Which fusion runs (docs/fusion.md).
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Mode {
    /// Ours: the official filters and passes with the deliberate differences of docs/fusion.md.
    Ours,
    /// The official fusion.py reproduced (bilinear sampling of re-projected coordinates,
    /// fractional masks, kNN normals; all views in memory, no --voxel).
    Official,
}

/// Filter the depth maps photometrically and geometrically and merge them into a binary PLY
/// (xyz, normal, rgb).
#[derive(Parser)]
#[command(version)]
struct Args {
    /// The inference output folder of an N-stage network (%08d_flowN.pfm,
    /// %08d_flow{1..N}_prob.pfm, cam_%08d_flowN.txt, %08d.jpg; N found in the folder).
    #[arg(long)]
    depth: PathBuf,
    /// The pair list (which views are fused and their sources).
    #[arg(long)]
    pair: PathBuf,
    /// The fused cloud.
    #[arg(long)]
    out: PathBuf,
    /// Strict lower bounds of the stage 1, 2, 3 probability maps (N < 3 stages: the last N).
    #[arg(long, value_delimiter = ',', default_value = "0.8,0.7,0.8")]
    prob_thresholds: Vec<f32>,
    /// Consistent source views a pixel needs.
    #[arg(long, default_value_t = 3)]
    min_consistent: usize,
    /// Best sources of the pair list checked per view.
    #[arg(long, default_value_t = 10)]
    sources: usize,
    /// Re-projection threshold in depth-map pixels.
    #[arg(long, default_value_t = 1.0)]
    pixel_threshold: f64,
    /// Relative depth threshold.
    #[arg(long, default_value_t = 0.01)]
    depth_threshold: f64,
    /// Voxel size of an optional down-sampling of the merged cloud.
    #[arg(long)]
    voxel: Option<f64>,
    /// Write per-view masks %08d_{photo,geo,final}.png into this folder.
    #[arg(long)]
    masks: Option<PathBuf>,
    /// Depth maps cached in memory between passes.
    #[arg(long, default_value_t = 64)]
    cache_views: usize,
    /// Write the summary as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// The fusion: ours (default) or the official fusion.py reproduced.
    #[arg(long, value_enum, default_value_t = Mode::Ours)]
    mode: Mode,
}

fn main() {
    let legacy = [
        Legacy::renamed(None, "--data", "--depth"),
        Legacy::renamed(None, "--summary", "--json"),
    ];
    if let Err(e) = run(Args::parse_from(vismvsnet::cli::args(&legacy))) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(a: Args) -> anyhow::Result<()> {
    let t0 = std::time::Instant::now();
    let prob_thresholds: [f32; 3] = a.prob_thresholds.as_slice().try_into().map_err(|_| {
        anyhow::anyhow!(
            "--prob-thresholds takes 3 comma-separated values (stages 1, 2, 3), got {:?}",
            a.prob_thresholds
        )
    })?;
    // Maps of runs with different settings must not be fused together.
    vismvsnet::inference::folder_fingerprint(&a.depth)?;
    let pairs = vismvsnet::io::pair::read_pair(&a.pair)?;
    let cfg = FusionConfig {
        prob_thresholds,
        min_consistent: a.min_consistent,
        sources: a.sources,
        pixel_threshold: a.pixel_threshold,
        depth_threshold: a.depth_threshold,
        voxel: a.voxel,
        masks_dir: a.masks,
        cache_views: a.cache_views,
        scratch_dir: None,
    };
    let summary = match a.mode {
        // Streamed into the file: memory holds a few views' points, not the cloud.
        Mode::Ours => fuse_to_ply(&a.depth, &pairs, &cfg, &a.out),
        Mode::Official => fuse_official_to_ply(&a.depth, &pairs, &cfg, &a.out),
    }
    .context("fusion failed")?;
    let s = &summary;
    println!(
        "{:>8} {:>9} {:>7} {:>7} {:>7} {:>9} {:>5}",
        "view", "pixels", "photo", "geo", "final", "points", "srcs"
    );
    for v in &s.views {
        let share = |n: usize| 100.0 * n as f64 / v.pixels.max(1) as f64;
        println!(
            "{:>8} {:>9} {:>6.1}% {:>6.1}% {:>6.1}% {:>9} {:>5}",
            v.view,
            v.pixels,
            share(v.photometric),
            share(v.geometric),
            100.0 * v.kept_fraction(),
            v.points,
            v.sources_used
        );
    }
    for (id, why) in &s.skipped {
        eprintln!("warning: view {id} skipped: {why}");
    }
    for w in &s.warnings {
        eprintln!("warning: {w}");
    }
    if let Some(p) = &a.json {
        let json = serde_json::to_string_pretty(s)?;
        vismvsnet::io::atomic_write(p, |w| std::io::Write::write_all(w, json.as_bytes()))?;
    }
    println!(
        "{} views fused, {} skipped: {} points ({} before voxels) -> {} in {:.1} s, peak RSS {:.2} GiB",
        s.views.len(),
        s.skipped.len(),
        s.points,
        s.points_before_voxel,
        a.out.display(),
        t0.elapsed().as_secs_f64(),
        vismvsnet::runtime::peak_rss_bytes() as f64 / (1u64 << 30) as f64
    );
    Ok(())
}
