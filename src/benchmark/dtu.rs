//! The DTU MVS benchmark's point-cloud evaluation (Aanæs et al., IJCV 2016), computed as its widely
//! used Python port (DTUeval-python, `eval.py`, mode `pcd`) computes it; docs/evaluation_dtu.md
//! says where each input comes from and every step in words.
//!
//! Per scan N, from the dataset folder: the ground truth `Points/stl/stlNNN_total.ply`, the
//! observability mask `ObsMask/ObsMaskN_10.mat` (`BB`: 2x3 bounding box in mm, `Res`: grid step in
//! mm, `ObsMask`: logical 3D grid) and the ground plane `ObsMask/PlaneN.mat` (`P`: 4 values).
//! 1. The prediction is down-sampled at 0.2 mm: points in file order (the port shuffles them
//!    first, unseeded; [`DtuEvalConfig::shuffle_seed`] gives a seeded order), each kept unless a
//!    point kept before it lies within the radius (distance <= radius, as scikit-learn's
//!    `radius_neighbors`).
//! 2. In bounds: `BB[0] - 60 <= p < BB[1] + 120` per axis (the port's patch margin, 60 below and
//!    twice that above), with `BB` rounded to float32 as the port does.
//! 3. Masked: the grid cell `around((p - BB[0]) / Res)` (NumPy's rounding, half to even) inside the
//!    grid and true in `ObsMask`.
//! 4. Accuracy: the distance of each masked prediction point to the nearest GT point.
//!    Completeness: the distance of each GT point strictly above the plane (`P · [x, 1] > 0`) to
//!    the nearest in-bounds prediction point (masked or not).
//! 5. Each score is the mean (and here also the median) of its distances below 20 mm (strictly);
//!    overall = the mean of the two means.
use std::path::{Path, PathBuf};

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use ndarray::Array3;
use rayon::prelude::*;
use serde::Serialize;

use crate::io::mat::read_mat;
use crate::io::ply::read_ply_xyz_f64;
use crate::{Error, Result};

/// The evaluation's settings (the port's command-line defaults).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DtuEvalConfig {
    /// Down-sampling radius of the prediction, mm (`--downsample_density`, 0.2).
    pub downsample_density: f64,
    /// Margin of the bounding-box test, mm: `patch` below `BB[0]`, `2 patch` above `BB[1]`
    /// (`--patch_size`, 60).
    pub patch_size: f64,
    /// Distances at or above this are outliers and left out of the means, mm (`--max_dist`, 20).
    pub max_dist: f64,
    /// `None`: down-sample in file order. `Some(seed)`: in a random order drawn from this seed
    /// (ChaCha8), like the port's shuffle but repeatable.
    pub shuffle_seed: Option<u64>,
}

impl Default for DtuEvalConfig {
    fn default() -> Self {
        DtuEvalConfig {
            downsample_density: 0.2,
            patch_size: 60.0,
            max_dist: 20.0,
            shuffle_seed: None,
        }
    }
}

/// One scan's ground truth: the GT points, the observability mask and the ground plane.
#[derive(Debug, Clone)]
pub struct DtuGroundTruth {
    /// `Points/stl/stlNNN_total.ply`, in file order, mm.
    pub stl: Vec<[f64; 3]>,
    /// `BB`: the grid's bounding box `[min, max]`, mm.
    pub bb: [[f64; 3]; 2],
    /// `Res`: the grid step, mm.
    pub res: f64,
    /// `ObsMask`: `[nx, ny, nz]`, true where the structured light saw the surface.
    pub obs_mask: Array3<bool>,
    /// `P`: the ground plane; a point x is above it when `P · [x, 1] > 0`.
    pub plane: [f64; 4],
}

/// The paths of scan `scan`'s ground-truth files under `dataset_dir`:
/// `[Points/stl/stlNNN_total.ply, ObsMask/ObsMaskN_10.mat, ObsMask/PlaneN.mat]`.
pub fn gt_paths(dataset_dir: &Path, scan: u32) -> [PathBuf; 3] {
    [
        dataset_dir.join(format!("Points/stl/stl{scan:03}_total.ply")),
        dataset_dir.join(format!("ObsMask/ObsMask{scan}_10.mat")),
        dataset_dir.join(format!("ObsMask/Plane{scan}.mat")),
    ]
}

impl DtuGroundTruth {
    /// Reads scan `scan` from the DTU folder `dataset_dir` ([`gt_paths`]).
    pub fn load(dataset_dir: &Path, scan: u32) -> Result<Self> {
        let [stl_path, mask_path, plane_path] = gt_paths(dataset_dir, scan);
        let mask = read_mat(&mask_path)?;
        let bb = mask.array_f64("BB", &[2, 3])?;
        let res = mask.vector("Res", 1)?[0];
        if !(res > 0.0 && res.is_finite()) {
            return Err(Error::invalid(
                &mask_path,
                format!("variable \"Res\" is {res}, expected a positive grid step"),
            ));
        }
        let grid = mask.array_bool("ObsMask", 3)?;
        let obs_mask = grid
            .into_dimensionality::<ndarray::Ix3>()
            .map_err(|e| Error::invalid(&mask_path, format!("variable \"ObsMask\": {e}")))?;
        let bb = [
            [bb[[0, 0]], bb[[0, 1]], bb[[0, 2]]],
            [bb[[1, 0]], bb[[1, 1]], bb[[1, 2]]],
        ];
        if bb.iter().flatten().any(|v| !v.is_finite()) {
            return Err(Error::invalid(
                &mask_path,
                "variable \"BB\" has non-finite values",
            ));
        }
        let p = read_mat(&plane_path)?.vector("P", 4)?;
        let stl = read_ply_xyz_f64(&stl_path)?;
        if let Some(i) = stl.iter().position(|p| p.iter().any(|v| !v.is_finite())) {
            return Err(Error::invalid(
                &stl_path,
                format!("vertex {i} has a non-finite coordinate"),
            ));
        }
        Ok(DtuGroundTruth {
            stl,
            bb,
            res,
            obs_mask,
            plane: [p[0], p[1], p[2], p[3]],
        })
    }
}

/// The scores of one prediction against one scan (mm), and the point counts behind them.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DtuScores {
    /// Mean distance of the masked prediction points to the GT, over those below `max_dist`
    /// (NaN when there are none; null in JSON).
    pub accuracy: f64,
    /// Mean distance of the GT points above the plane to the in-bounds prediction, over those
    /// below `max_dist` (NaN when there are none).
    pub completeness: f64,
    /// `(accuracy + completeness) / 2`.
    pub overall: f64,
    /// Median of the same accuracy distances (the mean of the two middle ones for an even count).
    pub accuracy_median: f64,
    /// Median of the same completeness distances.
    pub completeness_median: f64,
    /// The points at each step.
    pub counts: DtuCounts,
}

/// Point counts of each step of the evaluation.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
pub struct DtuCounts {
    /// Prediction points read.
    pub pred_points: usize,
    /// Of them, left out for a non-finite coordinate (the port would fail on them).
    pub pred_non_finite: usize,
    /// After down-sampling.
    pub pred_downsampled: usize,
    /// Of them, inside the bounding box with its margin (completeness is measured to these).
    pub pred_in_bounds: usize,
    /// Of them, in the observability mask (accuracy is measured from these).
    pub pred_in_mask: usize,
    /// Accuracy distances below `max_dist`.
    pub accuracy_inliers: usize,
    /// GT points.
    pub stl_points: usize,
    /// GT points above the plane (completeness is measured from these).
    pub stl_above_plane: usize,
    /// Completeness distances below `max_dist`.
    pub completeness_inliers: usize,
}

/// Indices of the points kept by the down-sampling, ascending in visiting order: `order` visits
/// the points (file order when `None`); each visited point is kept unless a point kept before
/// it lies within `radius` (squared distance <= radius², computed in f64).
pub fn downsample(points: &[[f64; 3]], radius: f64, order: Option<&[usize]>) -> Vec<usize> {
    let all: Vec<usize>;
    let order = match order {
        Some(o) => o,
        None => {
            all = (0..points.len()).collect();
            &all
        }
    };
    if radius.is_nan() || radius <= 0.0 {
        return order.to_vec();
    }
    // A grid over the kept points, its cell a hair above the radius: a point's kept neighbours
    // within the radius lie in its cell or the 26 around it, rounding included.
    let mut grid = crate::metrics::CellGrid::new(radius * (1.0 + 1e-6));
    let r2 = radius * radius;
    let mut kept = Vec::new();
    for &i in order {
        let p = &points[i];
        let c = grid.cell(*p);
        let near = grid.any_near(c, |k| {
            let q = &points[k as usize];
            (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2) <= r2
        });
        if !near {
            grid.insert(c, i as u32);
            kept.push(i);
        }
    }
    kept
}

/// A random order of `n` indices drawn from `seed` (Fisher-Yates with ChaCha8).
pub fn shuffled_order(n: usize, seed: u64) -> Vec<usize> {
    use rand::seq::SliceRandom;
    use rand::SeedableRng;
    let mut order: Vec<usize> = (0..n).collect();
    order.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
    order
}

/// The distance of each point of `from` to its nearest point of `to` (infinite when `to` is
/// empty), in f64.
pub fn nearest_distances_f64(from: &[[f64; 3]], to: &[[f64; 3]]) -> Vec<f64> {
    if to.is_empty() {
        return vec![f64::INFINITY; from.len()];
    }
    let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(to);
    from.par_iter()
        .map(|q| tree.nearest_one::<SquaredEuclidean>(q).distance.sqrt())
        .collect()
}

/// Mean and median of the distances below `max_dist` and their count (NaN, NaN, 0 when none).
fn inlier_stats(dist: &[f64], max_dist: f64) -> (f64, f64, usize) {
    let mut d: Vec<f64> = dist.iter().copied().filter(|&x| x < max_dist).collect();
    let n = d.len();
    if n == 0 {
        return (f64::NAN, f64::NAN, 0);
    }
    let mean = d.iter().sum::<f64>() / n as f64;
    let (_, &mut hi, _) = d.select_nth_unstable_by(n / 2, f64::total_cmp);
    let median = if n % 2 == 1 {
        hi
    } else {
        // The largest of the lower half (all <= hi after the selection).
        let lo = d[..n / 2].iter().copied().fold(f64::NEG_INFINITY, f64::max);
        (lo + hi) / 2.0
    };
    (mean, median, n)
}

/// Scores `pred` (mm, in file order; non-finite points are left out and counted) against `gt`.
pub fn evaluate(pred: &[[f64; 3]], gt: &DtuGroundTruth, cfg: &DtuEvalConfig) -> DtuScores {
    evaluate_reporting(pred, gt, cfg, &mut |_, _| {})
}

/// [`evaluate`], telling `step` each step's name and seconds as it finishes (down-sampling, the
/// masks, accuracy, completeness).
pub fn evaluate_reporting(
    pred: &[[f64; 3]],
    gt: &DtuGroundTruth,
    cfg: &DtuEvalConfig,
    step: &mut dyn FnMut(&str, f64),
) -> DtuScores {
    let mut t0 = std::time::Instant::now();
    let mut done = |name: &str| {
        step(name, t0.elapsed().as_secs_f64());
        t0 = std::time::Instant::now();
    };
    let finite: Vec<[f64; 3]> = pred
        .iter()
        .copied()
        .filter(|p| p.iter().all(|v| v.is_finite()))
        .collect();
    let mut counts = DtuCounts {
        pred_points: pred.len(),
        pred_non_finite: pred.len() - finite.len(),
        stl_points: gt.stl.len(),
        ..DtuCounts::default()
    };
    // Step 1: down-sampling (the port: shuffle, radius_neighbors, keep the first of each ball).
    let order = cfg.shuffle_seed.map(|s| shuffled_order(finite.len(), s));
    let kept = downsample(&finite, cfg.downsample_density, order.as_deref());
    counts.pred_downsampled = kept.len();
    done("down-sampling");
    // Step 2: the bounding box. The port casts BB to float32 and adds the margin in float32.
    let bb32 = gt.bb.map(|r| r.map(|v| v as f32));
    let patch = cfg.patch_size as f32;
    let lo = bb32[0].map(|v| (v - patch) as f64);
    let hi = bb32[1].map(|v| (v + 2.0 * patch) as f64);
    let data_in: Vec<[f64; 3]> = kept
        .iter()
        .map(|&i| finite[i])
        .filter(|p| (0..3).all(|k| p[k] >= lo[k] && p[k] < hi[k]))
        .collect();
    counts.pred_in_bounds = data_in.len();
    // Step 3: the observability mask at the rounded grid cell.
    let origin = bb32[0].map(|v| v as f64);
    let shape = gt.obs_mask.dim();
    let shape = [shape.0 as i64, shape.1 as i64, shape.2 as i64];
    let in_obs: Vec<[f64; 3]> = data_in
        .iter()
        .copied()
        .filter(|p| {
            let g: [i64; 3] =
                std::array::from_fn(|k| ((p[k] - origin[k]) / gt.res).round_ties_even() as i64);
            (0..3).all(|k| g[k] >= 0 && g[k] < shape[k])
                && gt.obs_mask[[g[0] as usize, g[1] as usize, g[2] as usize]]
        })
        .collect();
    counts.pred_in_mask = in_obs.len();
    done("bounding box and observability mask");
    // Step 4: accuracy from the masked prediction to the GT.
    let d2s = nearest_distances_f64(&in_obs, &gt.stl);
    done("accuracy (prediction to GT)");
    // Completeness from the GT above the plane to the in-bounds prediction; the plane test sums
    // P_k x_k left to right, as NumPy's row sum of four terms does.
    let pl = gt.plane;
    let stl_above: Vec<[f64; 3]> = gt
        .stl
        .iter()
        .copied()
        .filter(|x| pl[0] * x[0] + pl[1] * x[1] + pl[2] * x[2] + pl[3] > 0.0)
        .collect();
    counts.stl_above_plane = stl_above.len();
    let s2d = nearest_distances_f64(&stl_above, &data_in);
    done("completeness (GT to prediction)");
    // Step 5: means (and medians) of the inliers.
    let (accuracy, accuracy_median, na) = inlier_stats(&d2s, cfg.max_dist);
    let (completeness, completeness_median, nc) = inlier_stats(&s2d, cfg.max_dist);
    counts.accuracy_inliers = na;
    counts.completeness_inliers = nc;
    DtuScores {
        accuracy,
        completeness,
        overall: (accuracy + completeness) / 2.0,
        accuracy_median,
        completeness_median,
        counts,
    }
}

/// One scan's evaluation as `vismvs-eval dtu` reports it.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DtuScanReport {
    /// The scan number.
    pub scan: u32,
    /// The prediction's PLY.
    pub pred: PathBuf,
    /// The scores and counts.
    #[serde(flatten)]
    pub scores: DtuScores,
}

/// Reads the prediction `pred` and scan `scan` of `dataset_dir` and scores them.
pub fn evaluate_scan(
    pred: &Path,
    dataset_dir: &Path,
    scan: u32,
    cfg: &DtuEvalConfig,
) -> Result<DtuScanReport> {
    evaluate_scan_reporting(pred, dataset_dir, scan, cfg, &mut |_, _| {})
}

/// [`evaluate_scan`], telling `step` each step's name and seconds as it finishes (reading, then
/// [`evaluate_reporting`]'s steps).
pub fn evaluate_scan_reporting(
    pred: &Path,
    dataset_dir: &Path,
    scan: u32,
    cfg: &DtuEvalConfig,
    step: &mut dyn FnMut(&str, f64),
) -> Result<DtuScanReport> {
    let t0 = std::time::Instant::now();
    let gt = DtuGroundTruth::load(dataset_dir, scan)?;
    let points = read_ply_xyz_f64(pred)?;
    step("reading", t0.elapsed().as_secs_f64());
    Ok(DtuScanReport {
        scan,
        pred: pred.to_path_buf(),
        scores: evaluate_reporting(&points, &gt, cfg, step),
    })
}

/// What [`evaluate_scans`] reports as it goes, per scan: its steps, then its scores or its
/// failure.
#[derive(Debug, Clone, Copy)]
pub enum DtuEvent<'a> {
    /// A step of one scan finished.
    Step {
        /// The scan.
        scan: u32,
        /// The step (`reading`, `down-sampling`, ...).
        name: &'a str,
        /// Seconds it took.
        seconds: f64,
    },
    /// A scan was scored.
    Scored(&'a DtuScanReport),
    /// A scan could not be scored.
    Failed(&'a DtuFailure),
}

/// The evaluation of a list of scans: per scan, and the means over the scans that were scored
/// (the figures papers report for DTU are these means over the 22 evaluation scans).
#[derive(Debug, Clone, Serialize)]
pub struct DtuReport {
    /// Mean over the scored scans of their accuracy (mm).
    pub accuracy: f64,
    /// Mean of their completeness (mm).
    pub completeness: f64,
    /// Mean of their overall score (mm).
    pub overall: f64,
    /// Mean of their accuracy medians (mm).
    pub accuracy_median: f64,
    /// Mean of their completeness medians (mm).
    pub completeness_median: f64,
    /// Scans scored.
    pub scans_scored: usize,
    /// The settings used.
    pub settings: DtuEvalConfig,
    /// Per scan, in the order asked.
    pub scans: Vec<DtuScanReport>,
    /// Scans that could not be scored, with the error.
    pub failed: Vec<DtuFailure>,
}

/// A scan that could not be scored.
#[derive(Debug, Clone, Serialize)]
pub struct DtuFailure {
    /// The scan number.
    pub scan: u32,
    /// The error, naming the file.
    pub error: String,
}

/// Scores every scan of `scans`: the prediction of scan N is `pred_pattern` with `{scan}` (or a
/// padded `{scan:03}`) replaced by N. A scan that fails is reported in `failed` and the others
/// go on.
pub fn evaluate_scans(
    pred_pattern: &str,
    dataset_dir: &Path,
    scans: &[u32],
    cfg: &DtuEvalConfig,
    mut progress: impl FnMut(DtuEvent<'_>),
) -> Result<DtuReport> {
    let mut reports = Vec::new();
    let mut failed = Vec::new();
    for &scan in scans {
        let pred = PathBuf::from(expand_scan(pred_pattern, scan)?);
        let mut step = |name: &str, seconds: f64| {
            progress(DtuEvent::Step {
                scan,
                name,
                seconds,
            })
        };
        match evaluate_scan_reporting(&pred, dataset_dir, scan, cfg, &mut step) {
            Ok(r) => {
                progress(DtuEvent::Scored(&r));
                reports.push(r);
            }
            Err(e) => {
                let f = DtuFailure {
                    scan,
                    error: e.to_string(),
                };
                progress(DtuEvent::Failed(&f));
                failed.push(f);
            }
        }
    }
    let mean = |f: fn(&DtuScores) -> f64| {
        if reports.is_empty() {
            f64::NAN
        } else {
            reports.iter().map(|r| f(&r.scores)).sum::<f64>() / reports.len() as f64
        }
    };
    Ok(DtuReport {
        accuracy: mean(|s| s.accuracy),
        completeness: mean(|s| s.completeness),
        overall: mean(|s| s.overall),
        accuracy_median: mean(|s| s.accuracy_median),
        completeness_median: mean(|s| s.completeness_median),
        scans_scored: reports.len(),
        settings: cfg.clone(),
        scans: reports,
        failed,
    })
}

/// `pattern` with each `{scan}` replaced by `scan` and each `{scan:0W}` by `scan` zero-padded to
/// W digits; an error for any other `{...}`.
pub fn expand_scan(pattern: &str, scan: u32) -> Result<String> {
    let mut out = String::new();
    let mut rest = pattern;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .map(|c| open + c)
            .ok_or_else(|| Error::Msg(format!("--pred {pattern:?}: a `{{` without its `}}`")))?;
        let key = &rest[open + 1..close];
        match key.strip_prefix("scan") {
            Some("") => out.push_str(&scan.to_string()),
            Some(spec) => {
                let width = spec
                    .strip_prefix(":0")
                    .and_then(|w| w.parse::<usize>().ok())
                    .ok_or_else(|| {
                        Error::Msg(format!(
                            "--pred {pattern:?}: `{{{key}}}` is not {{scan}} or {{scan:0W}}"
                        ))
                    })?;
                out.push_str(&format!("{scan:0width$}"));
            }
            None => {
                let only = "only {scan} and {scan:0W}";
                return Err(Error::Msg(format!(
                    "--pred {pattern:?}: unknown placeholder `{{{key}}}` ({only})"
                )));
            }
        }
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// Parses a scan list: comma-separated scan numbers, or `eval` for the 22 evaluation scans of the
/// official test script ([`crate::data::layout::DTU_EVAL_SCANS`]).
pub fn parse_scans(text: &str) -> Result<Vec<u32>> {
    if text.trim() == "eval" {
        return Ok(crate::data::layout::DTU_EVAL_SCANS.to_vec());
    }
    let scans: Vec<u32> = text
        .split(',')
        .map(|s| {
            s.trim().parse::<u32>().map_err(|_| {
                Error::Msg(format!(
                    "--scan {text:?}: {s:?} is not a scan number (a list like 1,4,9 or `eval`)"
                ))
            })
        })
        .collect::<Result<_>>()?;
    Ok(scans)
}
