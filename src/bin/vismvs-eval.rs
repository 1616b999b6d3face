//! Scores depth maps (per view and stage, AUROC of the pair uncertainty) or point clouds.
use std::path::PathBuf;

use clap::{Parser, Subcommand};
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
        /// Pair uncertainty file names ({ref}, {src} become 8-digit ids).
        #[arg(long, default_value = "{ref:08}_flow3_uncert_{src:08}.pfm")]
        uncert_pattern: String,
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
        /// The prediction coloured by error [default: <pred>_error.ply].
        #[arg(long)]
        error_ply: Option<PathBuf>,
        #[arg(long)]
        json: Option<PathBuf>,
    },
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
        What::Depth { pred, gt, max_d, interval_scale, uncert_pattern, json } => {
            let cfg = DepthEvalConfig { max_d, interval_scale, uncert_pattern };
            let r = metrics::evaluate_depth(&pred, &gt, &cfg)?;
            println!("{:>8} {:>5} {:>9} {:>7} {:>7} {:>9} {:>7}", "view", "stage", "l1", "<1", "<3", "valid", "auroc");
            for v in &r.views {
                for (stage, m) in &v.stages {
                    let au = if *stage == 3 { v.auroc.map_or("-".into(), |x| format!("{x:.4}")) } else { String::new() };
                    println!("{:>8} {stage:>5} {:>9.4} {:>7.4} {:>7.4} {:>9} {au:>7}", v.view, m.l1, m.less1, m.less3, m.valid_pixels);
                }
            }
            for (stage, l1, l1s, l3s, n) in &r.mean {
                println!("{:>8} {stage:>5} {l1:>9.4} {l1s:>7.4} {l3s:>7.4} {n:>9}", "mean");
            }
            if let Some(au) = r.mean_auroc {
                println!("mean AUROC of the pair uncertainty for occlusion: {au:.4}");
            }
            for n in &r.notes {
                eprintln!("note: {n}");
            }
            write_json(&json, &r)
        }
        What::Points { pred, gt, tau, thin, max_dist, error_ply, json } => {
            let cfg = PointMetricsConfig { tau, thin: Some(thin.unwrap_or(tau / 2.0)), max_dist: Some(max_dist.unwrap_or(10.0 * tau)) };
            let (m, coloured) = metrics::evaluate_points(&pred, &gt, &cfg)?;
            let err_path = error_ply.unwrap_or_else(|| metrics::default_error_ply(&pred));
            vismvsnet::io::ply::write_ply(&err_path, &coloured)?;
            println!("{:>10} {:>12} {:>8} {:>9} {:>9} {:>9} {:>8}", "accuracy", "completeness", "overall", "precision", "recall", "f-score", "tau");
            println!(
                "{:>10.5} {:>12.5} {:>8.5} {:>9.4} {:>9.4} {:>9.4} {:>8}",
                m.accuracy, m.completeness, m.overall, m.precision, m.recall, m.f_score, m.tau
            );
            println!("points: pred {} (thinned {}), gt {} (thinned {}); error colours -> {}", m.pred_points, m.pred_thinned, m.gt_points, m.gt_thinned, err_path.display());
            write_json(&json, &m)
        }
    }
}
