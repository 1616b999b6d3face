//! Fuses the depth maps of an inference run into one point cloud (the official `fusion.py`,
//! docs/fusion.md).
use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use vismvsnet::cli::Legacy;
use vismvsnet::fusion::{
    fuse_official_to_ply, fuse_to_ply, FuseJob, FusionEvent, FusionMode, PASS_STEPS,
};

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
    /// YAML file with a `fusion:` section (flags override its fields).
    #[arg(long)]
    config: Option<PathBuf>,
    /// The inference output folder of an N-stage network (%08d_flowN.pfm,
    /// %08d_flow{1..N}_prob.pfm, cam_%08d_flowN.txt, %08d.jpg; N found in the folder).
    #[arg(long, required_unless_present = "config")]
    depth: Option<PathBuf>,
    /// The pair list (which views are fused and their sources).
    #[arg(long, required_unless_present = "config")]
    pair: Option<PathBuf>,
    /// The fused cloud.
    #[arg(long, required_unless_present = "config")]
    out: Option<PathBuf>,
    /// Strict lower bounds of the stage 1, 2, 3 probability maps (N < 3 stages: the last N)
    /// [default: 0.8,0.7,0.8].
    #[arg(long, value_delimiter = ',')]
    prob_thresholds: Option<Vec<f32>>,
    /// Consistent source views a pixel needs [default: 3].
    #[arg(long)]
    min_consistent: Option<usize>,
    /// Best sources of the pair list checked per view [default: 10].
    #[arg(long)]
    sources: Option<usize>,
    /// Re-projection threshold in depth-map pixels [default: 1].
    #[arg(long)]
    pixel_threshold: Option<f64>,
    /// Relative depth threshold [default: 0.01].
    #[arg(long)]
    depth_threshold: Option<f64>,
    /// Voxel size of an optional down-sampling of the merged cloud [default: none].
    #[arg(long)]
    voxel: Option<f64>,
    /// Write per-view masks %08d_{photo,geo,final}.png into this folder [default: none].
    #[arg(long)]
    masks: Option<PathBuf>,
    /// Depth maps cached in memory between passes [default: 64].
    #[arg(long)]
    cache_views: Option<usize>,
    /// Write the summary as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
    /// The fusion: ours or the official fusion.py reproduced [default: ours].
    #[arg(long, value_enum)]
    mode: Option<Mode>,
}

impl Args {
    /// The config file's `fusion:` section (or the defaults) with the given flags applied.
    fn resolve(self) -> anyhow::Result<FuseJob> {
        let mut j = match &self.config {
            Some(p) => FuseJob::load(p)?,
            None => FuseJob::default(),
        };
        vismvsnet::override_fields!(j, self;
            depth, pair, out, min_consistent, sources, pixel_threshold, depth_threshold,
            cache_views
        );
        vismvsnet::override_options!(j, self; voxel, masks, json);
        if let Some(t) = self.prob_thresholds {
            j.prob_thresholds = t.as_slice().try_into().map_err(|_| {
                anyhow::anyhow!(
                    "--prob-thresholds takes 3 comma-separated values (stages 1, 2, 3), got {t:?}"
                )
            })?;
        }
        if let Some(m) = self.mode {
            j.mode = match m {
                Mode::Ours => FusionMode::Ours,
                Mode::Official => FusionMode::Official,
            };
        }
        j.validate()?;
        Ok(j)
    }
}

fn main() {
    let legacy = [
        Legacy::renamed(None, "--data", "--depth"),
        Legacy::renamed(None, "--summary", "--json"),
    ];
    vismvsnet::cli::finish(run(Args::parse_from(vismvsnet::cli::args(&legacy))))
}

/// Ok(false) when some view could not be read (the cloud holds the others).
fn run(a: Args) -> anyhow::Result<bool> {
    let t0 = std::time::Instant::now();
    let job = a.resolve()?;
    // Maps of runs with different settings must not be fused together.
    vismvsnet::inference::folder_fingerprint(&job.depth)?;
    let pairs = vismvsnet::io::pair::read_pair(&job.pair)?;
    let cfg = job.fusion_config();
    // Not a terminal (a batch job's log file): no bar, one plain line per view and step.
    let plain = !std::io::stderr().is_terminal();
    let bar = if plain {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(pairs.entries.len() as u64).with_style(
            ProgressStyle::with_template("{msg:32} {bar:30} {pos}/{len} views  {elapsed}")
                .expect("valid template"),
        )
    };
    bar.set_message("reading, photometric filter");
    let line = |bar: &ProgressBar, text: String| {
        if plain {
            eprintln!("{text}");
        } else {
            bar.println(text);
        }
    };
    if plain {
        eprintln!(
            "fusing {} views of {} (--mode {})",
            pairs.entries.len(),
            job.depth.display(),
            job.mode.name()
        );
    }
    let (mut fused, mut to_fuse, mut steps) = (0usize, 0usize, 0usize);
    let mut progress = |e: FusionEvent| match e {
        FusionEvent::ViewFailed { view, reason } => {
            bar.suspend(|| eprintln!("view {view:08} FAILED: {reason}"))
        }
        FusionEvent::ViewSkipped { view, reason } => {
            line(&bar, format!("view {view:08} skipped: {reason}"))
        }
        FusionEvent::Read { views, seconds } => {
            to_fuse = views;
            bar.set_length(views as u64);
            bar.set_message("geometric pass 1 of 3");
            line(
                &bar,
                format!("read and photometrically filtered {views} views in {seconds:.1} s"),
            );
        }
        FusionEvent::Step { name, seconds } => {
            steps += 1;
            bar.set_message(if steps < PASS_STEPS.len() {
                format!("geometric pass {} of 3", steps + 1)
            } else {
                "back-projection".to_string()
            });
            line(&bar, format!("{name} done in {seconds:.1} s"));
        }
        FusionEvent::ViewFused(v) => {
            fused += 1;
            bar.inc(1);
            if plain {
                eprintln!(
                    "view {:08} done: {} points ({:.1}% of its {} pixels), {} sources [{fused}/{to_fuse}]",
                    v.view,
                    v.points,
                    100.0 * v.kept_fraction(),
                    v.pixels,
                    v.sources_used
                );
            }
        }
    };
    let summary = match job.mode {
        // Streamed into the file: memory holds a few views' points, not the cloud.
        FusionMode::Ours => fuse_to_ply(&job.depth, &pairs, &cfg, &job.out, &mut progress),
        FusionMode::Official => {
            fuse_official_to_ply(&job.depth, &pairs, &cfg, &job.out, &mut progress)
        }
    }
    .context("fusion failed")?;
    bar.finish_and_clear();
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
    for w in &s.warnings {
        eprintln!("warning: {w}");
    }
    if let Some(p) = &job.json {
        let json = serde_json::to_string_pretty(s)?;
        vismvsnet::io::atomic_write(p, |w| std::io::Write::write_all(w, json.as_bytes()))?;
    }
    if !s.failed.is_empty() {
        eprintln!(
            "{} view(s) could not be read and are not in the cloud: {}",
            s.failed.len(),
            s.failed
                .iter()
                .map(|(id, _)| format!("{id:08}"))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    println!(
        "{} views fused, {} failed, {} skipped: {} points ({} before voxels) -> {} in {:.1} s, peak RSS {:.2} GiB",
        s.views.len(),
        s.failed.len(),
        s.skipped.len(),
        s.points,
        s.points_before_voxel,
        job.out.display(),
        t0.elapsed().as_secs_f64(),
        vismvsnet::runtime::peak_rss_bytes() as f64 / (1u64 << 30) as f64
    );
    Ok(s.failed.is_empty())
}
