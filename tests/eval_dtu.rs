//! The DTU evaluation (src/benchmark/dtu.rs, `vismvs-eval dtu`): known answers on clouds and
//! masks small enough to score by hand, and parity with a line-by-line NumPy/SciPy reference of
//! DTUeval-python's eval.py (tests/parity/dtu_eval_ref.py) on synthetic DTU-format folders.
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use ndarray::Array3;
use vismvsnet::benchmark::dtu::{
    downsample, evaluate, expand_scan, parse_scans, DtuEvalConfig, DtuGroundTruth,
};

use crate::common;

/// A ground truth with a mask of `dims` that is true exactly at `observed` (all cells when
/// `None`).
fn ground_truth(
    stl: &[[f64; 3]],
    bb: [[f64; 3]; 2],
    res: f64,
    dims: [usize; 3],
    observed: Option<&[[usize; 3]]>,
    plane: [f64; 4],
) -> DtuGroundTruth {
    let mut obs_mask = Array3::from_elem((dims[0], dims[1], dims[2]), observed.is_none());
    for c in observed.unwrap_or(&[]) {
        obs_mask[*c] = true;
    }
    DtuGroundTruth {
        stl: stl.to_vec(),
        bb,
        res,
        obs_mask,
        plane,
    }
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() < 1e-12
}

/// Distances at exactly the outlier distance (20 mm) are outliers: the means are over d < 20.
#[test]
fn dtu_a_point_at_the_outlier_distance_is_left_out() {
    let gt = ground_truth(
        &[[0.0, 0.0, 0.0]],
        [[-10.0, -10.0, -10.0], [30.0, 10.0, 10.0]],
        1.0,
        [41, 21, 21],
        None,
        [0.0, 0.0, 0.0, 1.0],
    );
    // Distances 1, 3 and exactly 20; the fourth point is in bounds but below the grid (z index
    // -15), so it is not masked.
    let pred = [
        [1.0, 0.0, 0.0],
        [0.0, 3.0, 0.0],
        [20.0, 0.0, 0.0],
        [0.0, 0.0, -25.0],
    ];
    let s = evaluate(&pred, &gt, &DtuEvalConfig::default());
    assert_eq!(s.counts.pred_in_bounds, 4);
    assert_eq!(s.counts.pred_in_mask, 3);
    assert_eq!(s.counts.accuracy_inliers, 2);
    assert!(close(s.accuracy, 2.0), "{}", s.accuracy);
    assert!(close(s.accuracy_median, 2.0));
    // The one GT point's nearest in-bounds prediction point is 1 away.
    assert!(close(s.completeness, 1.0));
    assert!(close(s.overall, 1.5));
    // One more GT point at exactly 20 from every prediction point is an outlier of completeness.
    let mut gt2 = gt.clone();
    gt2.stl.push([0.0, 23.0, 0.0]);
    let s = evaluate(&pred, &gt2, &DtuEvalConfig::default());
    assert_eq!(
        (s.counts.stl_above_plane, s.counts.completeness_inliers),
        (2, 1)
    );
    assert!(close(s.completeness, 1.0));
}

/// The grid cell is `around((p - BB[0]) / Res)` with NumPy's rounding, half to even: 2.5 goes to
/// cell 2 (MATLAB's round would give 3), 1.5 to 2, 0.5 to 0, -0.5 to 0.
#[test]
fn dtu_mask_border_rounds_half_to_even() {
    let gt = ground_truth(
        &[[0.0, 0.0, 0.0]],
        [[0.0, 0.0, 0.0], [10.0, 10.0, 10.0]],
        1.0,
        [11, 11, 11],
        Some(&[[2, 0, 0]][..]),
        [0.0, 0.0, 0.0, 1.0],
    );
    let pred = [
        [1.5, 0.0, 0.0],  // cell 2: masked
        [2.5, 0.0, 0.0],  // cell 2 (half to even): masked
        [3.5, 0.0, 0.0],  // cell 4
        [0.5, 0.0, 0.0],  // cell 0
        [2.0, 0.5, 0.0],  // cell (2, 0, 0): masked
        [2.0, 1.5, 0.0],  // cell (2, 2, 0)
        [2.0, -0.5, 0.0], // cell (2, -0 = 0, 0): masked
        [2.0, 0.0, -0.6], // cell z = -1: off the grid
    ];
    let s = evaluate(&pred, &gt, &DtuEvalConfig::default());
    assert_eq!(s.counts.pred_downsampled, 8);
    assert_eq!(s.counts.pred_in_mask, 4);
    let want = (1.5 + 2.5 + 2.0 * 4.25f64.sqrt()) / 4.0;
    assert!(close(s.accuracy, want), "{} vs {want}", s.accuracy);
    // Median of 1.5, 2.06, 2.06, 2.5: the mean of the middle two.
    assert!(close(s.accuracy_median, 4.25f64.sqrt()));
}

/// Completeness counts only the GT points strictly above the plane; accuracy measures to all of
/// them.
#[test]
fn dtu_a_gt_point_below_the_plane_counts_for_accuracy_only() {
    // Above: P . [x, 1] = z > 0.
    let gt = ground_truth(
        &[[0.0, 0.0, 1.0], [0.0, 0.0, -1.0], [5.0, 0.0, 0.0]],
        [[-10.0, -10.0, -10.0], [10.0, 10.0, 10.0]],
        1.0,
        [21, 21, 21],
        None,
        [0.0, 0.0, 1.0, 0.0],
    );
    let pred = [[0.0, 0.0, -3.0]];
    let s = evaluate(&pred, &gt, &DtuEvalConfig::default());
    // (0, 0, -1) is below and (5, 0, 0) on the plane: only (0, 0, 1) is above.
    assert_eq!(s.counts.stl_above_plane, 1);
    assert!(close(s.accuracy, 2.0), "to the GT point below the plane");
    assert!(close(s.completeness, 4.0), "from the GT point above it");
}

/// Completeness measures to every in-bounds prediction point, observed or not; the bounds are
/// `BB[0] - 60 <= p < BB[1] + 120`.
#[test]
fn dtu_completeness_uses_in_bounds_points_outside_the_mask() {
    let gt = ground_truth(
        &[[0.0, 0.0, 0.0], [129.0, 0.0, 0.0]],
        [[0.0, 0.0, 0.0], [10.0, 10.0, 10.0]],
        1.0,
        [11, 11, 11],
        Some(&[][..]),
        [0.0, 0.0, 0.0, 1.0],
    );
    let pred = [
        [5.0, 0.0, 0.0],   // in bounds, not observed
        [130.0, 0.0, 0.0], // at BB[1] + 120: out of bounds
        [-60.0, 0.0, 0.0], // at BB[0] - 60: in bounds
    ];
    let s = evaluate(&pred, &gt, &DtuEvalConfig::default());
    assert_eq!(s.counts.pred_in_bounds, 2);
    assert_eq!(s.counts.pred_in_mask, 0);
    // No masked point: accuracy (and so overall) is NaN, as NumPy's mean of nothing.
    assert!(s.accuracy.is_nan() && s.overall.is_nan());
    // (0,0,0) -> (5,0,0) at 5; (129,0,0) -> (5,0,0) at 124, an outlier (130 is out of bounds).
    assert_eq!(s.counts.completeness_inliers, 1);
    assert!(close(s.completeness, 5.0));
}

/// Down-sampling visits the points in order and keeps each one unless a point kept before it
/// lies within the radius: a removed point removes nothing.
#[test]
fn dtu_downsampling_keeps_the_first_of_close_points() {
    let x = |v: f64| [v, 0.0, 0.0];
    // 0.15 is within 0.2 of 0 and goes; 0.3 is 0.3 from 0, the only point kept before it: kept.
    assert_eq!(downsample(&[x(0.0), x(0.15), x(0.3)], 0.2, None), [0, 2]);
    // Visiting 0.15 first removes both others.
    assert_eq!(downsample(&[x(0.15), x(0.0), x(0.3)], 0.2, None), [0]);
    // The same points in another visiting order.
    assert_eq!(
        downsample(&[x(0.0), x(0.15), x(0.3)], 0.2, Some(&[1, 0, 2][..])),
        [1]
    );
    // In 3D, across grid cells: (0.1, 0.1, 0.1) is 0.173 from the origin.
    let pts = [
        [0.0, 0.0, 0.0],
        [0.1, 0.1, 0.1],
        [-0.1, 0.1, -0.1],
        [0.3, 0.0, 0.0],
    ];
    assert_eq!(downsample(&pts, 0.2, None), [0, 3]);
}

#[test]
fn dtu_scan_lists_and_patterns() {
    assert_eq!(parse_scans("24").unwrap(), [24]);
    assert_eq!(parse_scans("1, 4,9").unwrap(), [1, 4, 9]);
    assert_eq!(parse_scans("eval").unwrap().len(), 22);
    assert!(parse_scans("1,x")
        .unwrap_err()
        .to_string()
        .contains("\"x\""));
    assert_eq!(
        expand_scan("out/scan{scan}/fused_{scan:03}.ply", 4).unwrap(),
        "out/scan4/fused_004.ply"
    );
    assert!(expand_scan("out/{view}.ply", 4).is_err());
    assert!(expand_scan("out/{scan.ply", 4).is_err());
}

/// The synthetic DTU-format folder of dtu_eval_ref.py (scans 1 and 4), made once per test run.
fn synthetic_dtu() -> &'static Path {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir = common::tmpdir().keep();
        let status = Command::new(common::python())
            .arg(common::root().join("tests/parity/dtu_eval_ref.py"))
            .args(["make", "--scans", "1,4", "--out"])
            .arg(&dir)
            .status()
            .expect("run tests/parity/dtu_eval_ref.py with .venv/bin/python");
        assert!(status.success(), "dtu_eval_ref.py make failed");
        dir
    })
}

fn run_eval(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_vismvs-eval"))
        .arg("dtu")
        .args(args)
        .output()
        .unwrap()
}

/// `vismvs-eval dtu` on two synthetic scans against the Python reference of eval.py: every
/// count equal, every score within 1e-3 mm (the bound; the measured difference is
/// printed).
#[test]
fn dtu_eval_matches_the_python_reference_of_the_port() {
    let dir = synthetic_dtu();
    let out = common::tmpdir();
    let json = out.path().join("dtu.json");
    let pred = format!("{}/pred/scan{{scan}}.ply", dir.display());
    let run = run_eval(&[
        "--pred",
        &pred,
        "--dataset-dir",
        dir.to_str().unwrap(),
        "--scan",
        "1,4",
        "--json",
        json.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{stderr}");
    // Each scan's steps on stderr as they end.
    for scan in [1, 4] {
        for step in ["reading", "down-sampling", "accuracy", "completeness"] {
            assert!(
                stderr
                    .lines()
                    .any(|l| l.starts_with(&format!("scan {scan}: {step}")) && l.ends_with(" s")),
                "{stderr}"
            );
        }
    }
    let ours: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let mut max_diff = 0f64;
    let mut overall = Vec::new();
    for (k, scan) in [1u32, 4].iter().enumerate() {
        let ref_json = out.path().join(format!("ref{scan}.json"));
        let status = Command::new(common::python())
            .arg(common::root().join("tests/parity/dtu_eval_ref.py"))
            .args(["eval", "--scan", &scan.to_string(), "--pred"])
            .arg(dir.join(format!("pred/scan{scan}.ply")))
            .arg("--dataset-dir")
            .arg(dir)
            .arg("--json")
            .arg(&ref_json)
            .status()
            .unwrap();
        assert!(status.success(), "dtu_eval_ref.py eval failed");
        let want: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&ref_json).unwrap()).unwrap();
        let got = &ours["scans"][k];
        assert_eq!(got["scan"], *scan);
        for (name, n) in want["counts"].as_object().unwrap() {
            assert_eq!(got["counts"][name], *n, "scan {scan}: count {name}");
        }
        for key in [
            "accuracy",
            "completeness",
            "overall",
            "accuracy_median",
            "completeness_median",
        ] {
            let (g, w) = (got[key].as_f64().unwrap(), want[key].as_f64().unwrap());
            assert!((g - w).abs() <= 1e-3, "scan {scan} {key}: {g} vs {w}");
            max_diff = max_diff.max((g - w).abs());
        }
        overall.push(got["overall"].as_f64().unwrap());
    }
    eprintln!("dtu parity: max |ours - reference| = {max_diff:.3e} mm");
    // The summary is the mean over the scans.
    let mean = (overall[0] + overall[1]) / 2.0;
    assert!((ours["overall"].as_f64().unwrap() - mean).abs() < 1e-12);
    assert_eq!(ours["scans_scored"], 2);
    assert!(ours["failed"].as_array().unwrap().is_empty());
    // The masks and the outliers matter on this scene: accuracy sees fewer points than were
    // kept, and some distances are outliers.
    let c = &ours["scans"][0]["counts"];
    assert!(c["pred_in_mask"].as_u64() < c["pred_in_bounds"].as_u64());
    assert!(c["accuracy_inliers"].as_u64() < c["pred_in_mask"].as_u64());
    assert!(c["pred_downsampled"].as_u64() < c["pred_points"].as_u64());
}

/// A scan whose files are missing is reported, naming the file, and the others are scored; the
/// exit status is non-zero. Several scans need `{scan}` in `--pred`.
#[test]
fn dtu_eval_reports_a_failed_scan_and_scores_the_others() {
    let dir = synthetic_dtu();
    let out = common::tmpdir();
    let json = out.path().join("dtu.json");
    let pred = format!("{}/pred/scan{{scan}}.ply", dir.display());
    let run = run_eval(&[
        "--pred",
        &pred,
        "--dataset-dir",
        dir.to_str().unwrap(),
        "--scan",
        "7,1",
        "--json",
        json.to_str().unwrap(),
    ]);
    let stderr = String::from_utf8_lossy(&run.stderr);
    // Some items failed, the others are reported: exit status 1 (docs/cli.md).
    assert_eq!(run.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("ObsMask7_10.mat"), "{stderr}");
    assert!(
        stderr.contains("1 of 2 scans could not be scored"),
        "{stderr}"
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["scans_scored"], 1);
    assert_eq!(report["scans"][0]["scan"], 1);
    assert_eq!(report["failed"][0]["scan"], 7);
    assert_eq!(report["accuracy"], report["scans"][0]["accuracy"]);
    let one = dir.join("pred/scan1.ply");
    let run = run_eval(&[
        "--pred",
        one.to_str().unwrap(),
        "--dataset-dir",
        dir.to_str().unwrap(),
        "--scan",
        "1,4",
    ]);
    // Refused as a whole: exit status 2.
    assert_eq!(run.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&run.stderr).contains("{scan}"));
}

/// `--shuffle-seed`: the same seed gives the same figures; another visiting order moves them by
/// about 1e-4 mm on the synthetic scan (the port's run-to-run spread), far below the 1e-3 bound.
#[test]
fn dtu_seeded_shuffle_is_repeatable_and_moves_the_scores_little() {
    use vismvsnet::benchmark::dtu::evaluate_scan;
    let dir = synthetic_dtu();
    let pred = dir.join("pred/scan1.ply");
    let score = |seed| {
        let cfg = DtuEvalConfig {
            shuffle_seed: seed,
            ..DtuEvalConfig::default()
        };
        evaluate_scan(&pred, dir, 1, &cfg).unwrap().scores
    };
    let file_order = score(None);
    let (a, b) = (score(Some(3)), score(Some(3)));
    assert_eq!(a, b);
    assert_ne!(a.counts.pred_in_mask, file_order.counts.pred_in_mask);
    let moved = (a.overall - file_order.overall).abs();
    assert!(moved > 0.0 && moved < 1e-3, "{moved}");
}
