//! Scores depth maps (per view and stage, AUROC of the pair uncertainty) or point clouds (ours,
//! and the DTU and Tanks and Temples benchmarks' evaluations, as their official code computes them).
use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use vismvsnet::benchmark::{dtu, tnt};
use vismvsnet::cli::Legacy;
use vismvsnet::data::Layout;
use vismvsnet::evaluation::{DepthJob, DtuJob, EvalSection, PointsJob, ScanList, TntJob};
use vismvsnet::metrics::{self, DepthEvent};

/// Evaluate predictions against ground truth.
#[derive(Parser)]
#[command(version)]
struct Args {
    #[command(subcommand)]
    what: What,
}

#[derive(Subcommand)]
enum What {
    /// Depth maps: L1, <1 and <3 in depth intervals (val.py), and the AUROC of the pair uncertainty.
    Depth(DepthArgs),
    /// Point clouds: accuracy, completeness (DTU) and precision, recall, F-score at tau (TnT).
    Points(PointsArgs),
    /// The DTU benchmark's point-cloud evaluation as its Python port (DTUeval-python) computes
    /// it: accuracy, completeness and overall in mm per scan and their means over the scans
    /// (docs/evaluation_dtu.md).
    Dtu(DtuArgs),
    /// Tanks and Temples: precision, recall and F-score as the benchmark's toolbox computes them
    /// (crop, trajectory alignment, ICP at three scales, voxel down-sampling at tau / 2), with the
    /// curves as a PNG (docs/benchmarks.md).
    Tnt(TntArgs),
    /// Writes the Tanks and Temples `.log` trajectory of a folder's cameras (an inference output's
    /// cam_%08d_flowN.txt, or a scene's %08d_cam.txt in it or in cams/): entry k is view k.
    TntLog {
        /// The folder with the camera files.
        #[arg(long)]
        data: PathBuf,
        /// The `.log` to write.
        #[arg(long)]
        out: PathBuf,
        /// Pad the log to this many images (views without a camera get "k -1 0" and the identity).
        #[arg(long)]
        images: Option<usize>,
    },
    /// A picture per reference view: image | GT depth | predicted depth | error | confidence |
    /// pair uncertainty next to the GT occlusion mask of that source.
    Overview {
        /// The inference output folder.
        #[arg(long)]
        depth: PathBuf,
        /// The scene (BlendedMVS layout, as vismvs-synth writes it).
        #[arg(long)]
        data: PathBuf,
        /// Reference views, one row each.
        #[arg(long, value_delimiter = ',', default_values_t = [0usize])]
        views: Vec<usize>,
        /// The PNG to write.
        #[arg(long)]
        out: PathBuf,
        /// A heading line on top of the picture.
        #[arg(long, default_value = "")]
        heading: String,
    },
    /// The demo's short table from the JSON files of `depth`, `points` and vismvs-infer.
    Report {
        /// JSON of `vismvs-eval depth`.
        #[arg(long)]
        depth: PathBuf,
        /// JSON of `vismvs-eval points`.
        #[arg(long)]
        cloud: PathBuf,
        /// summary.json of vismvs-infer.
        #[arg(long)]
        infer_summary: PathBuf,
        /// Wall time of the whole pipeline, printed as is.
        #[arg(long)]
        total_seconds: Option<f64>,
    },
}

/// `vismvs-eval depth`: overrides of the config's `eval.depth` section.
#[derive(clap::Args)]
struct DepthArgs {
    /// YAML file with an `eval:` section; its `depth:` part gives the defaults of these flags.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The inference output folder.
    #[arg(long, required_unless_present = "config")]
    depth: Option<PathBuf>,
    /// The scene, read as vismvs-infer reads it: its folder, or the DTU root (with --scan).
    #[arg(long, required_unless_present = "config")]
    data: Option<PathBuf>,
    /// The scene's layout: general, blended, dtu or tnt [default: the one the prediction
    /// folder's fingerprint.json names, else blended].
    #[arg(long)]
    layout: Option<Layout>,
    /// DTU scan number [default: the fingerprint's].
    #[arg(long)]
    scan: Option<u32>,
    /// Hypotheses when the scene's cam file gives none [default: the number in the
    /// cam_%08d_flowN.txt inference wrote beside each map, else 128]. Overrides it, with a
    /// warning where they disagree.
    #[arg(long)]
    max_d: Option<f64>,
    /// Multiplies the scene's cam file interval [default: the interval of the cam file
    /// inference wrote beside each map, else 1]. Overrides it, with a warning where they
    /// disagree.
    #[arg(long)]
    interval_scale: Option<f64>,
    /// Pair uncertainty file names ({ref}, {src} become 8-digit ids) [default: the folder's
    /// own, {ref:08}_flowN_uncert_{src:08}.pfm for an N-stage network].
    #[arg(long)]
    uncert_pattern: Option<String>,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

impl DepthArgs {
    /// The config's `eval.depth` (or the defaults) with the given flags applied.
    fn resolve(self) -> anyhow::Result<DepthJob> {
        let mut j = section(&self.config)?.depth;
        vismvsnet::override_fields!(j, self; depth, data);
        vismvsnet::override_options!(j, self;
            layout, scan, max_d, interval_scale, uncert_pattern, json
        );
        Ok(j)
    }
}

/// `vismvs-eval points`: overrides of the config's `eval.points` section.
#[derive(clap::Args)]
struct PointsArgs {
    /// YAML file with an `eval:` section; its `points:` part gives the defaults of these flags.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The predicted cloud (PLY), e.g. vismvs-fuse's.
    #[arg(long, required_unless_present = "config")]
    pred: Option<PathBuf>,
    /// The ground-truth cloud (PLY).
    #[arg(long, required_unless_present = "config")]
    gt: Option<PathBuf>,
    /// Distance threshold of precision and recall (units of the clouds).
    #[arg(long, required_unless_present = "config")]
    tau: Option<f64>,
    /// Thinning spacing for accuracy and completeness [default: tau / 2].
    #[arg(long)]
    thin: Option<f64>,
    /// Outlier cutoff of accuracy and completeness [default: 10 tau].
    #[arg(long)]
    max_dist: Option<f64>,
    /// The prediction coloured by error [default: STEM_error.ply next to --pred STEM.ply].
    #[arg(long)]
    error_ply: Option<PathBuf>,
    /// Write the metrics as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

impl PointsArgs {
    /// The config's `eval.points` (or the defaults) with the given flags applied.
    fn resolve(self) -> anyhow::Result<PointsJob> {
        let mut j = section(&self.config)?.points;
        vismvsnet::override_fields!(j, self; pred, gt);
        vismvsnet::override_options!(j, self; tau, thin, max_dist, error_ply, json);
        Ok(j)
    }
}

/// `vismvs-eval dtu`: overrides of the config's `eval.dtu` section.
#[derive(clap::Args)]
struct DtuArgs {
    /// YAML file with an `eval:` section; its `dtu:` part gives the defaults of these flags.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The prediction's PLY (mm, DTU's frame); with several scans a pattern in which `{scan}`
    /// (or `{scan:03}`, zero-padded) becomes the scan number.
    #[arg(long, required_unless_present = "config")]
    pred: Option<String>,
    /// The DTU evaluation folder (Points/stl/stlNNN_total.ply, ObsMask/ObsMaskN_10.mat,
    /// ObsMask/PlaneN.mat).
    #[arg(long, required_unless_present = "config")]
    dataset_dir: Option<PathBuf>,
    /// Scan number, a comma-separated list (1,4,9) or `eval` (the 22 evaluation scans).
    #[arg(long, required_unless_present = "config")]
    scan: Option<String>,
    /// Down-sampling radius of the prediction (mm) [default: 0.2].
    #[arg(long)]
    downsample_density: Option<f64>,
    /// Bounding-box margin (mm): this much below BB's minimum, twice it above its maximum
    /// [default: 60].
    #[arg(long)]
    patch_size: Option<f64>,
    /// Outlier distance (mm): distances at or above it are left out of the means [default: 20].
    #[arg(long)]
    max_dist: Option<f64>,
    /// Down-sample in a random order drawn from this seed (as the port's shuffle, but
    /// repeatable) [default: file order].
    #[arg(long)]
    shuffle_seed: Option<u64>,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

impl DtuArgs {
    /// The config's `eval.dtu` (or the defaults) with the given flags applied.
    fn resolve(self) -> anyhow::Result<DtuJob> {
        let mut j = section(&self.config)?.dtu;
        if let Some(scan) = self.scan {
            j.scan = ScanList::Text(scan);
        }
        vismvsnet::override_fields!(j, self;
            pred, dataset_dir, downsample_density, patch_size, max_dist
        );
        vismvsnet::override_options!(j, self; shuffle_seed, json);
        Ok(j)
    }
}

/// `vismvs-eval tnt`: overrides of the config's `eval.tnt` section.
#[derive(clap::Args)]
struct TntArgs {
    /// YAML file with an `eval:` section; its `tnt:` part gives the defaults of these flags.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The reconstruction (PLY).
    #[arg(long, required_unless_present = "config")]
    pred: Option<PathBuf>,
    /// The folder holding SCENE.ply, SCENE.json, SCENE_trans.txt and SCENE_COLMAP_SfM.log.
    #[arg(long, required_unless_present = "config")]
    dataset_dir: Option<PathBuf>,
    /// The scene name as the toolbox spells it (Barn, Caterpillar, Church, Courthouse,
    /// Ignatius, Meetingroom, Truck).
    #[arg(long, required_unless_present = "config")]
    scene: Option<String>,
    /// The threshold (metres) [default: the scene's official one; required for other scenes].
    #[arg(long)]
    tau: Option<f64>,
    /// The reconstruction's camera trajectory (`vismvs-eval tnt-log` writes one); without it
    /// the reconstruction is taken as already in the GT frame.
    #[arg(long)]
    log: Option<PathBuf>,
    /// Score the initial alignment as it is, without the ICP refinement [default: refine].
    #[arg(long, overrides_with = "refine")]
    no_refine: bool,
    /// Refine the alignment by ICP (the default; undoes a config's `refine: false`).
    #[arg(long, hide = true, overrides_with = "no_refine")]
    refine: bool,
    /// Seed of the trajectory alignment's RANSAC [default: 0].
    #[arg(long)]
    seed: Option<u64>,
    /// The curves' PNG; by default beside --pred, named as the toolbox names it
    /// (PR_SCENE_@d_th_0_TAU.png).
    #[arg(long)]
    plot: Option<PathBuf>,
    /// Write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

impl TntArgs {
    /// The config's `eval.tnt` (or the defaults) with the given flags applied.
    fn resolve(self) -> anyhow::Result<TntJob> {
        let mut j = section(&self.config)?.tnt;
        if self.refine || self.no_refine {
            j.refine = self.refine;
        }
        vismvsnet::override_fields!(j, self; pred, dataset_dir, scene, seed);
        vismvsnet::override_options!(j, self; tau, log, plot, json);
        Ok(j)
    }
}

/// The `eval:` section of `config`, or the defaults without one.
fn section(config: &Option<PathBuf>) -> anyhow::Result<EvalSection> {
    Ok(match config {
        Some(p) => EvalSection::load(p)?,
        None => EvalSection::default(),
    })
}

fn read_json(path: &std::path::Path) -> anyhow::Result<serde_json::Value> {
    let text = vismvsnet::io::read_text(path)?;
    serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

fn main() {
    let legacy = [
        Legacy::renamed(Some("depth"), "--pred", "--depth"),
        Legacy::renamed(Some("depth"), "--gt", "--data"),
        Legacy::renamed(Some("overview"), "--pred", "--depth"),
        Legacy::renamed(Some("overview"), "--gt", "--data"),
    ];
    vismvsnet::cli::finish(run(Args::parse_from(vismvsnet::cli::args(&legacy))))
}

fn write_json(path: &Option<PathBuf>, value: &impl serde::Serialize) -> anyhow::Result<()> {
    if let Some(p) = path {
        let json = serde_json::to_string_pretty(value)?;
        vismvsnet::io::atomic_write(p, |w| std::io::Write::write_all(w, json.as_bytes()))?;
    }
    Ok(())
}

/// Ok(false) when some items (scans) could not be scored; the others are reported.
fn run(a: Args) -> anyhow::Result<bool> {
    match a.what {
        What::Depth(d) => depth(&d.resolve()?).map(|()| true),
        What::Points(p) => points(&p.resolve()?).map(|()| true),
        What::Dtu(d) => dtu_eval(&d.resolve()?),
        What::Tnt(t) => tnt(&t.resolve()?).map(|()| true),
        What::TntLog { data, out, images } => {
            let entries = tnt::trajectory_of_folder(&data, images)?;
            vismvsnet::io::log::write_log(&out, &entries)?;
            let missing = entries.iter().filter(|e| e.metadata[1] < 0).count();
            println!(
                "{} cameras ({missing} without a pose) -> {}",
                entries.len(),
                out.display()
            );
            Ok(true)
        }
        What::Overview {
            depth: pred,
            data: gt,
            views,
            out,
            heading,
        } => {
            let inputs = vismvsnet::viz::OverviewInputs {
                scene: &gt,
                pred: &pred,
                views: &views,
            };
            vismvsnet::viz::demo_overview(&inputs, &out, &heading)?;
            println!("overview -> {}", out.display());
            Ok(true)
        }
        What::Report {
            depth,
            cloud,
            infer_summary,
            total_seconds,
        } => report(&depth, &cloud, &infer_summary, total_seconds).map(|()| true),
    }
}

/// `depth`: a line per view as it is scored (stderr: a bar on a terminal, plain lines in a
/// batch job's log), then the per-view and mean table, warnings, the JSON.
fn depth(job: &DepthJob) -> anyhow::Result<()> {
    let cfg = job.config()?;
    let plain = !std::io::stderr().is_terminal();
    let bar = if plain {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(0).with_style(
            ProgressStyle::with_template("{bar:30} {pos}/{len} views  ETA {eta}")
                .expect("valid template"),
        )
    };
    let (done, total) = (AtomicUsize::new(0), AtomicUsize::new(0));
    let progress = |e: DepthEvent| match e {
        DepthEvent::Started { views } => {
            total.store(views, Ordering::Relaxed);
            bar.set_length(views as u64);
        }
        DepthEvent::ViewScored(v) => {
            let n = done.fetch_add(1, Ordering::Relaxed) + 1;
            bar.inc(1);
            if let (true, Some((stage, m))) = (plain, v.stages.last()) {
                eprintln!(
                    "view {:08} done: stage {stage} l1 {:.4}, <1 {:.4}, <3 {:.4} [{n}/{}]",
                    v.view,
                    m.l1,
                    m.less1,
                    m.less3,
                    total.load(Ordering::Relaxed)
                );
            }
        }
        DepthEvent::ViewSkipped { view, reason } => {
            done.fetch_add(1, Ordering::Relaxed);
            bar.inc(1);
            bar.suspend(|| eprintln!("view {view:08} skipped: {reason}"));
        }
    };
    let r = metrics::evaluate_depth_reporting(&job.depth, &job.data, &cfg, &progress)?;
    bar.finish_and_clear();
    println!(
        "{:>8} {:>5} {:>9} {:>7} {:>7} {:>9} {:>7}",
        "view", "stage", "l1", "<1", "<3", "valid", "auroc"
    );
    for v in &r.views {
        for (stage, m) in &v.stages {
            let au = if *stage == r.stages {
                v.auroc.map_or("-".into(), |x| format!("{x:.4}"))
            } else {
                String::new()
            };
            println!(
                "{:>8} {stage:>5} {:>9.4} {:>7.4} {:>7.4} {:>9} {au:>7}",
                v.view, m.l1, m.less1, m.less3, m.valid_pixels
            );
        }
    }
    for (stage, l1, l1s, l3s, n) in &r.mean {
        println!(
            "{:>8} {stage:>5} {l1:>9.4} {l1s:>7.4} {l3s:>7.4} {n:>9}",
            "mean"
        );
    }
    if let Some(au) = r.mean_auroc {
        println!("mean AUROC of the pair uncertainty for occlusion: {au:.4}");
    }
    if !r.skipped.is_empty() {
        eprintln!(
            "warning: {} of {} views could not be scored (listed above)",
            r.skipped.len(),
            r.skipped.len() + r.views.len()
        );
    }
    for n in &r.notes {
        eprintln!("note: {n}");
    }
    if let Some(w) = r.warnings.first() {
        eprintln!("warning: {w}");
        if r.warnings.len() > 1 {
            eprintln!(
                "warning: ... and {} more view(s) like it",
                r.warnings.len() - 1
            );
        }
    }
    write_json(&job.json, &r)
}

/// `points`: the cloud metrics, the error-coloured cloud, the JSON.
fn points(job: &PointsJob) -> anyhow::Result<()> {
    let cfg = job.config()?;
    let pred = &job.pred;
    let (m, coloured) = metrics::evaluate_points(pred, &job.gt, &cfg)?;
    let err_path = job
        .error_ply
        .clone()
        .unwrap_or_else(|| metrics::default_error_ply(pred));
    vismvsnet::io::ply::write_ply(&err_path, &coloured)?;
    println!(
        "{:>10} {:>12} {:>8} {:>9} {:>9} {:>9} {:>8}",
        "accuracy", "completeness", "overall", "precision", "recall", "f-score", "tau"
    );
    println!(
        "{:>10.5} {:>12.5} {:>8.5} {:>9.4} {:>9.4} {:>9.4} {:>8}",
        m.accuracy, m.completeness, m.overall, m.precision, m.recall, m.f_score, m.tau
    );
    println!(
        "points: pred {} (thinned {}), gt {} (thinned {}); error colours -> {}",
        m.pred_points,
        m.pred_thinned,
        m.gt_points,
        m.gt_thinned,
        err_path.display()
    );
    write_json(&job.json, &m)
}

/// `dtu`: the per-scan table, the means, the JSON; Ok(false) (after the JSON) when a scan
/// failed.
fn dtu_eval(job: &DtuJob) -> anyhow::Result<bool> {
    let (scans, cfg) = job.config()?;
    println!(
        "{:>6} {:>10} {:>12} {:>9} {:>10} {:>11} {:>10} {:>10}",
        "scan", "accuracy", "completeness", "overall", "acc_med", "comp_med", "masked", "gt_above"
    );
    let report = dtu::evaluate_scans(&job.pred, &job.dataset_dir, &scans, &cfg, |e| match e {
        // On stderr, so that a long evaluation shows where it is.
        dtu::DtuEvent::Step {
            scan,
            name,
            seconds,
        } => eprintln!("scan {scan}: {name} done in {seconds:.1} s"),
        dtu::DtuEvent::Scored(r) => {
            let s = &r.scores;
            println!(
                "{:>6} {:>10.4} {:>12.4} {:>9.4} {:>10.4} {:>11.4} {:>10} {:>10}",
                r.scan,
                s.accuracy,
                s.completeness,
                s.overall,
                s.accuracy_median,
                s.completeness_median,
                s.counts.pred_in_mask,
                s.counts.stl_above_plane
            );
        }
        dtu::DtuEvent::Failed(f) => eprintln!("error: scan {}: {}", f.scan, f.error),
    })?;
    if scans.len() > 1 {
        println!(
            "{:>6} {:>10.4} {:>12.4} {:>9.4} {:>10.4} {:>11.4}   ({} of {} scans)",
            "mean",
            report.accuracy,
            report.completeness,
            report.overall,
            report.accuracy_median,
            report.completeness_median,
            report.scans_scored,
            scans.len()
        );
    }
    write_json(&job.json, &report)?;
    if !report.failed.is_empty() {
        eprintln!(
            "error: {} of {} scans could not be scored",
            report.failed.len(),
            scans.len()
        );
    }
    Ok(report.failed.is_empty())
}

/// `tnt`: the scores, the alignment's steps, the curves' PNG, the JSON.
fn tnt(job: &TntJob) -> anyhow::Result<()> {
    let cfg = job.config()?;
    let (pred, scene) = (&job.pred, job.scene.as_str());
    // Each step on stderr as it ends (a large scene takes minutes).
    let r = tnt::evaluate_scene_reporting(pred, &job.dataset_dir, scene, &cfg, &mut |s, t| {
        eprintln!("{scene}: {s} done in {t:.1} s")
    })?;
    if let Some(a) = &r.trajectory {
        println!(
            "trajectory alignment: {} of {} cameras within 0.2 (rmse {:.4}) after {} hypotheses",
            a.inliers, a.cameras, a.inlier_rmse, a.iterations
        );
    }
    for s in &r.refinement {
        let voxel = s
            .voxel_size
            .map_or("uniform".into(), |v| format!("voxel {v}"));
        println!(
            "icp {voxel:>14}, distance {:<8}: fitness {:.4}, rmse {:.5}, {} iterations ({} / {} points)",
            s.max_distance,
            s.registration.fitness,
            s.registration.inlier_rmse,
            s.registration.iterations,
            s.source_points,
            s.target_points
        );
    }
    println!(
        "{:>12} {:>8} {:>9} {:>9} {:>9}",
        "scene", "tau", "precision", "recall", "f-score"
    );
    println!(
        "{:>12} {:>8} {:>9.4} {:>9.4} {:>9.4}",
        r.scene, r.tau, r.precision, r.recall, r.fscore
    );
    println!(
        "points: pred {} (scored {}), gt {} (scored {})",
        r.pred_points, r.pred_evaluated, r.gt_points, r.gt_evaluated
    );
    let png = job
        .plot
        .clone()
        .unwrap_or_else(|| pred.with_file_name(tnt::plot_name(scene, r.tau)));
    tnt::plot_curves(&png, &r)?;
    println!("curves -> {}", png.display());
    write_json(&job.json, &r)
}

/// `report`: the demo's summary table from the depth, cloud and inference JSON files.
fn report(
    depth: &Path,
    cloud: &Path,
    infer_summary: &Path,
    total_seconds: Option<f64>,
) -> anyhow::Result<()> {
    let d = read_json(depth)?;
    let c = read_json(cloud)?;
    let s = read_json(infer_summary)?;
    let num = |v: &serde_json::Value| v.as_f64().unwrap_or(f64::NAN);
    // The last stage's row of the mean table: [stage, l1, <1, <3, views].
    let last = d["mean"]
        .as_array()
        .and_then(|rows| rows.iter().max_by_key(|r| r[0].as_u64().unwrap_or(0)))
        .cloned()
        .unwrap_or_default();
    let rows = [
        ("depth L1 (intervals)", format!("{:.3}", num(&last[1]))),
        (
            "depth < 1 interval",
            format!("{:.1} %", 100.0 * num(&last[2])),
        ),
        (
            "depth < 3 intervals",
            format!("{:.1} %", 100.0 * num(&last[3])),
        ),
        (
            "occlusion AUROC of the uncertainty",
            d["mean_auroc"]
                .as_f64()
                .map_or("n/a".into(), |a| format!("{a:.3}")),
        ),
        ("cloud precision", format!("{:.3}", num(&c["precision"]))),
        ("cloud recall", format!("{:.3}", num(&c["recall"]))),
        ("cloud F-score", format!("{:.3}", num(&c["f_score"]))),
        ("tau", format!("{:.4}", num(&c["tau"]))),
        ("cloud accuracy", format!("{:.4}", num(&c["accuracy"]))),
        (
            "cloud completeness",
            format!("{:.4}", num(&c["completeness"])),
        ),
        ("points", format!("{}", num(&c["pred_points"]))),
        (
            "views / seconds per view",
            format!(
                "{} / {:.2}",
                num(&s["views_done"]),
                num(&s["seconds_per_view"])
            ),
        ),
        (
            "total time",
            total_seconds.map_or("n/a".into(), |t| format!("{t:.1} s")),
        ),
    ];
    println!("{:<36} {:>12}", "metric", "value");
    for (k, v) in rows {
        println!("{k:<36} {v:>12}");
    }
    Ok(())
}
