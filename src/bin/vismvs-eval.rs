//! Scores depth maps (per view and stage, AUROC of the pair uncertainty) or point clouds (ours,
//! and the DTU benchmark's evaluation).
use std::path::{Path, PathBuf};

use clap::{Parser, Subcommand};
use vismvsnet::benchmark::dtu::{self, DtuEvalConfig};
use vismvsnet::metrics::{self, DepthEvalConfig, PointMetricsConfig};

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
    Depth {
        /// The inference output folder.
        #[arg(long)]
        pred: PathBuf,
        /// The scene (rendered_depth_maps/, cams/, occlusion/).
        #[arg(long)]
        gt: PathBuf,
        /// Hypotheses when a cam file gives none.
        #[arg(long, default_value_t = 128.0)]
        max_d: f64,
        /// Multiplies the cam files' depth interval.
        #[arg(long, default_value_t = 1.0)]
        interval_scale: f64,
        /// Pair uncertainty file names ({ref}, {src} become 8-digit ids) [default: the folder's
        /// own, {ref:08}_flowN_uncert_{src:08}.pfm for an N-stage network].
        #[arg(long)]
        uncert_pattern: Option<String>,
        /// Write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Point clouds: accuracy, completeness (DTU) and precision, recall, F-score at tau (TnT).
    Points {
        #[arg(long)]
        pred: PathBuf,
        #[arg(long)]
        gt: PathBuf,
        /// Distance threshold of precision and recall (units of the clouds).
        #[arg(long)]
        tau: f64,
        /// Thinning spacing for accuracy and completeness [default: tau / 2].
        #[arg(long)]
        thin: Option<f64>,
        /// Outlier cutoff of accuracy and completeness [default: 10 tau].
        #[arg(long)]
        max_dist: Option<f64>,
        /// The prediction coloured by error [default: STEM_error.ply next to --pred STEM.ply].
        #[arg(long)]
        error_ply: Option<PathBuf>,
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// The DTU benchmark's point-cloud evaluation as its Python port (DTUeval-python) computes
    /// it: accuracy, completeness and overall in mm per scan and their means over the scans
    /// (docs/evaluation_dtu.md).
    Dtu {
        /// The prediction's PLY (mm, DTU's frame); with several scans a pattern in which `{scan}`
        /// (or `{scan:03}`, zero-padded) becomes the scan number.
        #[arg(long)]
        pred: String,
        /// The DTU evaluation folder (Points/stl/stlNNN_total.ply, ObsMask/ObsMaskN_10.mat,
        /// ObsMask/PlaneN.mat).
        #[arg(long)]
        dataset_dir: PathBuf,
        /// Scan number, a comma-separated list (1,4,9) or `eval` (the 22 evaluation scans).
        #[arg(long)]
        scan: String,
        /// Down-sampling radius of the prediction (mm).
        #[arg(long, default_value_t = 0.2)]
        downsample_density: f64,
        /// Bounding-box margin (mm): this much below BB's minimum, twice it above its maximum.
        #[arg(long, default_value_t = 60.0)]
        patch_size: f64,
        /// Outlier distance (mm): distances at or above it are left out of the means.
        #[arg(long, default_value_t = 20.0)]
        max_dist: f64,
        /// Down-sample in a random order drawn from this seed (as the port's shuffle, but
        /// repeatable) [default: file order].
        #[arg(long)]
        shuffle_seed: Option<u64>,
        /// Write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// A picture per reference view: image | GT depth | predicted depth | error | confidence |
    /// pair uncertainty next to the GT occlusion mask of that source.
    Overview {
        /// The inference output folder.
        #[arg(long)]
        pred: PathBuf,
        /// The scene (BlendedMVS layout, as vismvs-synth writes it).
        #[arg(long)]
        gt: PathBuf,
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

fn read_json(path: &std::path::Path) -> anyhow::Result<serde_json::Value> {
    let text = vismvsnet::io::read_text(path)?;
    serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
}

fn main() {
    if let Err(e) = run(Args::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn write_json(path: &Option<PathBuf>, value: &impl serde::Serialize) -> anyhow::Result<()> {
    if let Some(p) = path {
        let json = serde_json::to_string_pretty(value)?;
        vismvsnet::io::atomic_write(p, |w| std::io::Write::write_all(w, json.as_bytes()))?;
    }
    Ok(())
}

fn run(a: Args) -> anyhow::Result<()> {
    match a.what {
        What::Depth {
            pred,
            gt,
            max_d,
            interval_scale,
            uncert_pattern,
            json,
        } => {
            let cfg = DepthEvalConfig {
                max_d,
                interval_scale,
                uncert_pattern,
            };
            depth(&pred, &gt, &cfg, &json)
        }
        What::Points {
            pred,
            gt,
            tau,
            thin,
            max_dist,
            error_ply,
            json,
        } => {
            let cfg = PointMetricsConfig {
                tau,
                thin: Some(thin.unwrap_or(tau / 2.0)),
                max_dist: Some(max_dist.unwrap_or(10.0 * tau)),
            };
            points(&pred, &gt, &cfg, error_ply, &json)
        }
        What::Dtu {
            pred,
            dataset_dir,
            scan,
            downsample_density,
            patch_size,
            max_dist,
            shuffle_seed,
            json,
        } => {
            let cfg = DtuEvalConfig {
                downsample_density,
                patch_size,
                max_dist,
                shuffle_seed,
            };
            dtu_eval(&pred, &dataset_dir, &scan, &cfg, &json)
        }
        What::Overview {
            pred,
            gt,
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
            Ok(())
        }
        What::Report {
            depth,
            cloud,
            infer_summary,
            total_seconds,
        } => report(&depth, &cloud, &infer_summary, total_seconds),
    }
}

/// `depth`: the per-view and mean table, warnings, the JSON.
fn depth(
    pred: &Path,
    gt: &Path,
    cfg: &DepthEvalConfig,
    json: &Option<PathBuf>,
) -> anyhow::Result<()> {
    let r = metrics::evaluate_depth(pred, gt, cfg)?;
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
    for (id, why) in &r.skipped {
        eprintln!("warning: view {id:08} skipped: {why}");
    }
    for n in &r.notes {
        eprintln!("note: {n}");
    }
    write_json(json, &r)
}

/// `points`: the cloud metrics, the error-coloured cloud, the JSON.
fn points(
    pred: &Path,
    gt: &Path,
    cfg: &PointMetricsConfig,
    error_ply: Option<PathBuf>,
    json: &Option<PathBuf>,
) -> anyhow::Result<()> {
    let (m, coloured) = metrics::evaluate_points(pred, gt, cfg)?;
    let err_path = error_ply.unwrap_or_else(|| metrics::default_error_ply(pred));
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
    write_json(json, &m)
}

/// `dtu`: the per-scan table, the means, the JSON; an error (after the JSON) when a scan failed.
fn dtu_eval(
    pred: &str,
    dataset_dir: &Path,
    scan: &str,
    cfg: &DtuEvalConfig,
    json: &Option<PathBuf>,
) -> anyhow::Result<()> {
    let scans = dtu::parse_scans(scan)?;
    if scans.len() > 1 && !pred.contains("{scan") {
        anyhow::bail!(
            "--pred {pred:?}: with {} scans it must name each scan's cloud with {{scan}} or {{scan:03}}",
            scans.len()
        );
    }
    println!(
        "{:>6} {:>10} {:>12} {:>9} {:>10} {:>11} {:>10} {:>10}",
        "scan", "accuracy", "completeness", "overall", "acc_med", "comp_med", "masked", "gt_above"
    );
    let report = dtu::evaluate_scans(pred, dataset_dir, &scans, cfg, |r| match r {
        Ok(r) => {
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
        Err(f) => eprintln!("error: scan {}: {}", f.scan, f.error),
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
    write_json(json, &report)?;
    if !report.failed.is_empty() {
        anyhow::bail!(
            "{} of {} scans could not be scored",
            report.failed.len(),
            scans.len()
        );
    }
    Ok(())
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
