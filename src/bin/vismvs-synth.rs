//! Renders synthetic occlusion-heavy scenes in the BlendedMVS layout (see `vismvsnet::synth`).
use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};

use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use vismvsnet::synth::{render_dataset, CameraLayout, ImageFormat, SynthJob};

#[derive(Parser)]
#[command(
    version,
    about = "Render synthetic MVS scenes with exact depth, occlusion masks and GT points"
)]
struct Args {
    /// YAML file with a `synth:` section (flags override its fields).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Output dataset directory (scene_%03d folders, training/validation lists, synth.json).
    #[arg(long, required_unless_present = "config")]
    out: Option<PathBuf>,
    /// Number of scenes [default: 1].
    #[arg(long)]
    scenes: Option<usize>,
    /// Views per scene [default: 20].
    #[arg(long)]
    views: Option<usize>,
    /// Image width (the network wants multiples of 16) [default: 640].
    #[arg(long)]
    width: Option<usize>,
    /// Image height [default: 512].
    #[arg(long)]
    height: Option<usize>,
    /// Base seed; scene k uses seed + k [default: 0].
    #[arg(long)]
    seed: Option<u64>,
    /// Image format of blended_images/ [default: jpg].
    #[arg(long, value_enum)]
    image_format: Option<Format>,
    /// Depth hypotheses written in the cam files [default: 128].
    #[arg(long)]
    depth_num: Option<usize>,
    /// Camera arrangement; several, comma-separated, are used in turn (scene k takes the
    /// (k mod n)-th), e.g. `cap,orbit,forward,stereo` for one scene of each [default: mixed].
    #[arg(long, value_enum, value_delimiter = ',')]
    layout: Option<Vec<Layout>>,
    /// Colour rays per pixel along each axis (n x n jittered grid) [default: 2].
    #[arg(long)]
    supersampling: Option<usize>,
    /// Sensor noise standard deviation in 8-bit levels (each view draws 0.5-1.5x this)
    /// [default: 2].
    #[arg(long)]
    noise: Option<f64>,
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

impl Args {
    /// The config file's `synth:` section (or the defaults) with the given flags applied.
    fn resolve(self) -> anyhow::Result<SynthJob> {
        let mut j = match &self.config {
            Some(p) => SynthJob::load(p)?,
            None => SynthJob::default(),
        };
        vismvsnet::override_fields!(j, self;
            out, scenes, views, width, height, seed, depth_num, supersampling, noise
        );
        vismvsnet::override_options!(j, self; photos, preview);
        j.plain |= self.plain;
        if let Some(f) = self.image_format {
            j.image_format = match f {
                Format::Jpg => ImageFormat::Jpg,
                Format::Png => ImageFormat::Png,
            };
        }
        if let Some(l) = self.layout {
            j.layout = l
                .iter()
                .map(|l| match l {
                    Layout::Cap => CameraLayout::Cap,
                    Layout::Orbit => CameraLayout::Orbit,
                    Layout::Forward => CameraLayout::Forward,
                    Layout::Stereo => CameraLayout::Stereo,
                    Layout::Mixed => CameraLayout::Mixed,
                })
                .collect();
        }
        j.validate()?;
        Ok(j)
    }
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
    vismvsnet::cli::finish(run(Args::parse()).map(|()| true))
}

fn run(a: Args) -> anyhow::Result<()> {
    let overwrite = a.overwrite;
    let job = a.resolve()?;
    vismvsnet::synth::prepare_output(&job.out, overwrite)?;
    let cfg = job.scene_config();
    let bar = ProgressBar::new(job.scenes as u64 * cfg.progress_units());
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
                job.scenes,
                t0.elapsed().as_secs_f64()
            );
        }
    };
    let summary = render_dataset(&cfg, job.scenes, job.seed, &job.out, &tick)?;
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
    if let Some(png) = &job.preview {
        let rows = summary
            .scenes
            .iter()
            .map(|s| vismvsnet::viz::synth_scene_row(&job.out.join(&s.name), s))
            .collect::<vismvsnet::Result<Vec<_>>>()?;
        let heading = format!(
            "vismvs-synth, seed {}, {}x{}",
            job.seed, job.width, job.height
        );
        vismvsnet::viz::save_panel_grid(png, &rows, 240, &heading)?;
        println!("preview: {}", png.display());
    }
    println!(
        "wrote {} scenes to {} in {:.1} s",
        job.scenes,
        job.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
