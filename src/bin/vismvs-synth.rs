//! Renders synthetic occlusion-heavy scenes in the BlendedMVS layout (see `vismvsnet::synth`).
use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};

use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use vismvsnet::synth::{render_dataset, CameraLayout, ImageFormat, SceneConfig};

#[derive(Parser)]
#[command(about = "Render synthetic MVS scenes with exact depth, occlusion masks and GT points")]
struct Args {
    /// Output dataset directory (scene_%03d folders, training/validation lists, synth.json).
    #[arg(long)]
    out: PathBuf,
    /// Number of scenes.
    #[arg(long, default_value_t = 1)]
    scenes: usize,
    /// Views per scene.
    #[arg(long, default_value_t = 20)]
    views: usize,
    /// Image width (the network wants multiples of 16).
    #[arg(long, default_value_t = 640)]
    width: usize,
    /// Image height.
    #[arg(long, default_value_t = 512)]
    height: usize,
    /// Base seed; scene k uses seed + k.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Image format of blended_images/.
    #[arg(long, value_enum, default_value = "jpg")]
    image_format: Format,
    /// Depth hypotheses written in the cam files.
    #[arg(long, default_value_t = 128)]
    depth_num: usize,
    /// Camera arrangement; several, comma-separated, are used in turn (scene k takes the
    /// (k mod n)-th), e.g. `cap,orbit,forward,stereo` for one scene of each.
    #[arg(long, value_enum, value_delimiter = ',', default_value = "mixed")]
    layout: Vec<Layout>,
    /// Colour rays per pixel along each axis (n x n jittered grid).
    #[arg(long, default_value_t = 2)]
    supersampling: usize,
    /// Sensor noise standard deviation in 8-bit levels (each view draws 0.5-1.5x this).
    #[arg(long, default_value_t = 2.0)]
    noise: f64,
    /// Folder of photographs used as textures beside the procedural ones (every .png/.jpg in it;
    /// `scripts/fetch_photos.sh` fills data/photos). Without it, procedural textures only.
    #[arg(long)]
    photos: Option<PathBuf>,
    /// The first generator's look: procedural matte textures, no dim scenes, one camera response
    /// (exposure and noise only, JPEG quality 95). The layouts stay as chosen.
    #[arg(long)]
    plain: bool,
    /// Also draw a PNG with one row per scene: view 0, its first source, its GT depth and its
    /// occlusion mask against that source.
    #[arg(long)]
    preview: Option<PathBuf>,
    /// Render into a non-empty --out: first remove what an earlier run wrote there (scene_NNN
    /// folders, the lists, synth.json).
    #[arg(long)]
    overwrite: bool,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum Format {
    Jpg,
    Png,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum Layout {
    Cap,
    Orbit,
    Forward,
    Stereo,
    Mixed,
}

fn main() {
    if let Err(e) = run(Args::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(2);
    }
}

fn run(a: Args) -> anyhow::Result<()> {
    let layouts: Vec<CameraLayout> = a
        .layout
        .iter()
        .map(|l| match l {
            Layout::Cap => CameraLayout::Cap,
            Layout::Orbit => CameraLayout::Orbit,
            Layout::Forward => CameraLayout::Forward,
            Layout::Stereo => CameraLayout::Stereo,
            Layout::Mixed => CameraLayout::Mixed,
        })
        .collect();
    if layouts.is_empty() {
        anyhow::bail!("--layout needs at least one layout");
    }
    vismvsnet::synth::prepare_output(&a.out, a.overwrite)?;
    let base = if a.plain {
        SceneConfig::plain()
    } else {
        SceneConfig::default()
    };
    let cfg = SceneConfig {
        views: a.views,
        width: a.width,
        height: a.height,
        depth_num: a.depth_num,
        supersampling: a.supersampling,
        noise_sigma: a.noise,
        image_format: match a.image_format {
            Format::Jpg => ImageFormat::Jpg,
            Format::Png => ImageFormat::Png,
        },
        layout: layouts[0],
        layout_cycle: if layouts.len() > 1 {
            layouts.clone()
        } else {
            Vec::new()
        },
        photo_dir: a.photos,
        ..base
    };
    let bar = ProgressBar::new(a.scenes as u64 * cfg.progress_units());
    bar.set_style(ProgressStyle::with_template(
        "{elapsed_precise} [{bar:40}] {pos}/{len} {msg}",
    )?);
    let t0 = std::time::Instant::now();
    // Not a terminal (a batch job's log file): the bar is hidden, a plain line per scene instead.
    let plain = !std::io::stderr().is_terminal();
    let (units, scenes_done) = (cfg.progress_units(), AtomicU64::new(0));
    let tick = |n: u64| {
        bar.set_position(n);
        let done = n / units;
        if plain && scenes_done.fetch_max(done, Ordering::Relaxed) < done {
            eprintln!(
                "scene {done}/{} rendered ({:.1} s)",
                a.scenes,
                t0.elapsed().as_secs_f64()
            );
        }
    };
    let summary = render_dataset(&cfg, a.scenes, a.seed, &a.out, &tick)?;
    bar.finish_and_clear();
    for s in &summary.scenes {
        println!(
            "{}: {} views, {} primitives ({} thin), {} GT points at {:.4}, occluded in a top source: {:.1}% of pixels",
            s.name,
            s.views,
            s.primitives.len(),
            s.primitives.iter().filter(|p| p.thin).count(),
            s.gt_points,
            s.gt_spacing,
            100.0 * s.occlusion.occluded_in_any
        );
        let t = &s.seconds;
        println!(
            "  seconds: render {:.2}, pairs {:.2}, masks {:.2}, points {:.2}",
            t.render, t.pairs, t.masks, t.points
        );
    }
    if let Some(png) = &a.preview {
        let rows = summary
            .scenes
            .iter()
            .map(|s| vismvsnet::viz::synth_scene_row(&a.out.join(&s.name), s))
            .collect::<vismvsnet::Result<Vec<_>>>()?;
        let heading = format!("vismvs-synth, seed {}, {}x{}", a.seed, a.width, a.height);
        vismvsnet::viz::save_panel_grid(png, &rows, 240, &heading)?;
        println!("preview: {}", png.display());
    }
    println!(
        "wrote {} scenes to {} in {:.1} s",
        a.scenes,
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
