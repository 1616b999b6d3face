//! Metric identities on clouds with known answers, and the depth evaluation of a synthetic scene.
use std::path::Path;

use vismvsnet::io::{pair, pfm, ply, Map};
use vismvsnet::metrics::{
    evaluate_depth, point_metrics, resize_bilinear, resize_nearest, DepthEvalConfig,
    PointMetricsConfig,
};
use vismvsnet::synth::{render_scene, SceneConfig};

use crate::common::{run_bin, tmpdir};

/// A 100 x 100 grid of spacing 0.1 on the plane z = 0, plus a gentle bump so it is not flat.
fn grid() -> Vec<[f32; 3]> {
    let mut pts = Vec::new();
    for i in 0..100 {
        for j in 0..100 {
            let (x, y) = (i as f32 * 0.1, j as f32 * 0.1);
            pts.push([x, y, 0.2 * (x * 0.3).sin()]);
        }
    }
    pts
}

fn cfg(tau: f64) -> PointMetricsConfig {
    PointMetricsConfig {
        tau,
        thin: Some(0.05),
        max_dist: Some(1.0),
    }
}

#[test]
fn identical_clouds_score_perfectly() {
    let g = grid();
    let (m, _, d) = point_metrics(&g, &g, &cfg(0.05)).unwrap();
    assert_eq!((m.precision, m.recall, m.f_score), (1.0, 1.0, 1.0));
    assert_eq!((m.accuracy, m.completeness, m.overall), (0.0, 0.0, 0.0));
    assert!(d.iter().all(|&v| v == 0.0));
}

#[test]
fn shifted_copy_has_accuracy_of_the_shift() {
    let g = grid();
    let delta = 0.02f32;
    // Along the diagonal, so the shift is delta in length.
    let s = delta / 3f32.sqrt();
    let shifted: Vec<[f32; 3]> = g.iter().map(|p| [p[0] + s, p[1] + s, p[2] + s]).collect();
    let (m, _, _) = point_metrics(&shifted, &g, &cfg(0.05)).unwrap();
    assert!(
        (m.accuracy - delta as f64).abs() < 1e-4,
        "accuracy {}",
        m.accuracy
    );
    assert!(
        (m.completeness - delta as f64).abs() < 1e-4,
        "completeness {}",
        m.completeness
    );
    assert_eq!((m.precision, m.recall), (1.0, 1.0));
    // A shift beyond tau fails both.
    let far: Vec<[f32; 3]> = g.iter().map(|p| [p[0], p[1], p[2] + 0.06]).collect();
    let (m, _, _) = point_metrics(&far, &g, &cfg(0.05)).unwrap();
    assert_eq!((m.precision, m.recall, m.f_score), (0.0, 0.0, 0.0));
}

#[test]
fn half_of_the_gt_has_half_the_recall() {
    let g = grid();
    let half: Vec<[f32; 3]> = g.iter().copied().filter(|p| p[0] < 4.95).collect();
    let (m, _, _) = point_metrics(&half, &g, &cfg(0.05)).unwrap();
    assert_eq!(m.precision, 1.0);
    assert!((m.recall - 0.5).abs() < 1e-9, "recall {}", m.recall);
    assert!((m.f_score - 2.0 / 3.0).abs() < 1e-9);
    assert_eq!(m.accuracy, 0.0);
    // The other half of the GT is 0.1 to 5 away; distances above max_dist (1) are dropped.
    assert!(m.completeness > 0.0 && m.completeness < 1.0);
    // An empty prediction: zero precision and recall, no accuracy, no panic.
    let (m, _, _) = point_metrics(&[], &g, &cfg(0.05)).unwrap();
    assert_eq!((m.precision, m.recall, m.f_score), (0.0, 0.0, 0.0));
    assert!(m.accuracy.is_nan());
}

/// Renders a scene and writes a "prediction" at half resolution = the GT resized as val.py does.
fn half_res_prediction(scene: &Path, pred: &Path) -> pair::PairList {
    std::fs::create_dir_all(pred).unwrap();
    let pairs = pair::read_pair(&scene.join("cams/pair.txt")).unwrap();
    for e in &pairs.entries {
        let i = e.ref_id;
        let gt = pfm::read_pfm_map(&scene.join(format!("rendered_depth_maps/{i:08}.pfm"))).unwrap();
        let half = resize_bilinear(&gt, gt.width() / 2, gt.height() / 2);
        pfm::write_pfm_map(&pred.join(format!("{i:08}_flow3.pfm")), &half).unwrap();
    }
    pairs
}

#[test]
fn depth_evaluation_of_a_synthetic_scene() {
    let dir = tmpdir();
    let scene = dir.path().join("scene");
    let cfg = SceneConfig {
        views: 4,
        width: 128,
        height: 96,
        supersampling: 1,
        max_sources: 3,
        pair_samples_per_view: 128,
        ..SceneConfig::default()
    };
    render_scene(&cfg, 11, &scene).unwrap();
    let pred = dir.path().join("pred");
    let pairs = half_res_prediction(&scene, &pred);

    // Exact prediction, no uncertainty maps: perfect scores, AUROC skipped with a note.
    let r = evaluate_depth(&pred, &scene, &DepthEvalConfig::default()).unwrap();
    assert_eq!(r.views.len(), 4);
    let (stage, l1, less1, less3, n) = r.mean[0];
    assert_eq!((stage, l1, less1, less3, n), (3, 0.0, 1.0, 1.0, 4));
    assert!(r.views.iter().all(|v| v.stages[0].1.valid_pixels > 0));
    assert!(r.notes.iter().any(|n| n.contains("AUROC skipped")));

    // An error of exactly 2 intervals on one view: l1 = 2, <1 = 0, <3 = 1 there.
    let (_, range) = vismvsnet::io::cam::read_cam(&scene.join("cams/00000001_cam.txt")).unwrap();
    let p1 = pred.join("00000001_flow3.pfm");
    let mut d = pfm::read_pfm_map(&p1).unwrap();
    d.as_slice_mut()
        .iter_mut()
        .for_each(|v| *v += 2.0 * range.interval as f32);
    pfm::write_pfm_map(&p1, &d).unwrap();

    // Uncertainty = 1 exactly where the GT mask says occluded: a perfect detector (AUROC 1).
    for e in &pairs.entries {
        for &(s, _) in &e.sources {
            let occ = image::open(scene.join(format!("occlusion/{:08}_{s:08}.png", e.ref_id)))
                .unwrap()
                .to_luma8();
            let small = resize_nearest(vismvsnet::io::image::luma_view(&occ), 64, 48);
            let u = Map::from(small.mapv(|v| if v < 128 { 1.0 } else { 0.0 }));
            let name = format!("{:08}_flow3_uncert_{s:08}.pfm", e.ref_id);
            pfm::write_pfm_map(&pred.join(name), &u).unwrap();
        }
    }
    let r = evaluate_depth(&pred, &scene, &DepthEvalConfig::default()).unwrap();
    let v1 = &r.views[1].stages[0].1;
    assert!(
        (v1.l1 - 2.0).abs() < 1e-3 && v1.less1 == 0.0 && v1.less3 == 1.0,
        "{v1:?}"
    );
    let with_auroc: Vec<f64> = r.views.iter().filter_map(|v| v.auroc).collect();
    assert!(
        !with_auroc.is_empty(),
        "no view has both occluded and visible pixels"
    );
    assert!(with_auroc.iter().all(|&a| a == 1.0), "{with_auroc:?}");

    // A prediction of another size than anything the GT can be resized to is still fine (the GT
    // is resized to it); a broken file is reported, not a panic.
    std::fs::write(pred.join("00000002_flow3.pfm"), b"Pf\n").unwrap();
    let r = evaluate_depth(&pred, &scene, &DepthEvalConfig::default()).unwrap();
    assert_eq!(r.views.len(), 3);
    assert_eq!(r.skipped.len(), 1, "{:?}", r.skipped);
    assert!(
        r.skipped[0].0 == 2 && r.skipped[0].1.contains("00000002_flow3.pfm"),
        "{:?}",
        r.skipped
    );
    // The binary prints the skipped view and why on stderr, and keeps it in the JSON.
    let json = pred.join("eval.json");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_vismvs-eval"))
        .args(["depth", "--pred"])
        .arg(&pred)
        .arg("--gt")
        .arg(&scene)
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("view 00000002 skipped") && stderr.contains("00000002_flow3.pfm"),
        "{stderr}"
    );
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(j["skipped"][0][0], 2, "{j}");
    // stderr is a pipe, not a terminal: one plain line per view as it is scored.
    let done: Vec<&str> = stderr
        .lines()
        .filter(|l| l.starts_with("view ") && l.contains(" done: stage 3 l1 "))
        .collect();
    assert_eq!(done.len(), 3, "{stderr}");
    assert!(done
        .iter()
        .any(|l| l.starts_with("view 00000001 done: stage 3 l1 2.0000")));
    assert!(done.iter().any(|l| l.ends_with("[3/4]")), "{stderr}");

    // The same evaluation from the `eval.depth` section of a config file, its paths relative to
    // the file's folder: the same report.
    let yaml = dir.path().join("run.yaml");
    std::fs::write(
        &yaml,
        "eval:\n  depth: {depth: pred, data: scene, json: from_config.json}\n",
    )
    .unwrap();
    let eval = env!("CARGO_BIN_EXE_vismvs-eval");
    let (code, err) = run_bin(eval, &[&"depth", &"--config", &yaml]);
    assert_eq!(code, Some(0), "{err}");
    let from_config = std::fs::read_to_string(dir.path().join("from_config.json")).unwrap();
    assert_eq!(from_config, std::fs::read_to_string(&json).unwrap());
    // A misspelt field names the file and line, exit status 2; a field left out names its flag,
    // and the flag fills it in.
    std::fs::write(&yaml, "eval:\n  depth:\n    depht: pred\n").unwrap();
    let (code, err) = run_bin(eval, &[&"depth", &"--config", &yaml]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("run.yaml") && err.contains("depht") && err.contains("line 3"),
        "{err}"
    );
    std::fs::write(&yaml, "eval:\n  depth: {data: scene}\n").unwrap();
    let (code, err) = run_bin(eval, &[&"depth", &"--config", &yaml]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("eval.depth: `depth` is not set (--depth)"),
        "{err}"
    );
    let (code, err) = run_bin(eval, &[&"depth", &"--config", &yaml, &"--depth", &pred]);
    assert_eq!(code, Some(0), "{err}");
}

/// The points binary writes a table, the JSON and the error-coloured PLY.
#[test]
fn points_binary_writes_its_outputs() {
    let dir = tmpdir();
    let g = grid();
    let gt = dir.path().join("gt.ply");
    let pred = dir.path().join("pred.ply");
    let cloud = |p: Vec<[f32; 3]>| ply::PointCloud {
        points: p,
        normals: None,
        colors: None,
    };
    ply::write_ply(&gt, &cloud(g.clone())).unwrap();
    ply::write_ply(
        &pred,
        &cloud(g.iter().map(|p| [p[0], p[1], p[2] + 0.01]).collect()),
    )
    .unwrap();
    let json = dir.path().join("m.json");
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_vismvs-eval"))
        .args(["points", "--tau", "0.05", "--pred"])
        .arg(&pred)
        .arg("--gt")
        .arg(&gt)
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(m["f_score"], 1.0);
    assert!((m["accuracy"].as_f64().unwrap() - 0.01).abs() < 1e-4);
    let coloured = ply::read_ply(&dir.path().join("pred_error.ply")).unwrap();
    assert!(coloured.colors.is_some() && !coloured.points.is_empty());

    // From `eval.points` of a config file (tau 0.005: below the offset, F-score 0), with
    // --tau 0.05 replacing the file's tau: the first run's metrics again.
    let yaml = dir.path().join("eval.yaml");
    std::fs::write(
        &yaml,
        "eval:\n  points: {pred: pred.ply, gt: gt.ply, tau: 0.005, json: c.json}\n",
    )
    .unwrap();
    let metrics = |extra: &[&dyn AsRef<std::ffi::OsStr>]| -> serde_json::Value {
        let mut args: Vec<&dyn AsRef<std::ffi::OsStr>> = vec![&"points", &"--config", &yaml];
        args.extend_from_slice(extra);
        let (code, err) = run_bin(env!("CARGO_BIN_EXE_vismvs-eval"), &args);
        assert_eq!(code, Some(0), "{err}");
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("c.json")).unwrap()).unwrap()
    };
    assert_eq!(metrics(&[])["f_score"], 0.0);
    assert_eq!(metrics(&[&"--tau", &"0.05"]), m);
}
