//! COLMAP interoperability against the real COLMAP (Debian's 3.8, CPU only): model_converter
//! round trips, SfM on a rendered scene imported with true geometry, and stereo_fusion of
//! exported ground-truth depth maps.
//!
//! These tests need the `colmap` binary: run scripts/install_colmap.sh, or set
//! VISMVS_SKIP_COLMAP=1 to skip them.
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use vismvsnet::colmap::align::compare_cameras;
use vismvsnet::colmap::{ModelFormat, SparseModel};
use vismvsnet::io::cam::read_cam;
use vismvsnet::io::pfm::read_pfm_map;
use vismvsnet::Camera;

use crate::common::tmpdir;

/// Whether to run: true when `colmap` runs; false (with a note) when VISMVS_SKIP_COLMAP=1;
/// otherwise the test fails, so a missing COLMAP never passes silently.
fn colmap_available() -> bool {
    let runs = Command::new("colmap")
        .arg("help")
        .env("QT_QPA_PLATFORM", "offscreen")
        .output()
        .is_ok_and(|o| o.status.success());
    if runs {
        return true;
    }
    if std::env::var("VISMVS_SKIP_COLMAP").as_deref() == Ok("1") {
        eprintln!("skipped: colmap is not installed and VISMVS_SKIP_COLMAP=1");
        return false;
    }
    panic!(
        "COLMAP is not installed (no `colmap` on PATH): run scripts/install_colmap.sh, \
         or set VISMVS_SKIP_COLMAP=1 to skip the COLMAP tests"
    );
}

/// Runs a program, failing the test with the tail of its output if it fails. Returns stdout.
fn run(program: &str, args: &[&str]) -> String {
    let out = Command::new(program)
        .args(args)
        .env("QT_QPA_PLATFORM", "offscreen")
        .output()
        .unwrap_or_else(|e| panic!("cannot start {program}: {e}"));
    let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
    if !out.status.success() {
        let (o, e) = (text(&out.stdout), text(&out.stderr));
        let tail = |s: &str| {
            s.lines()
                .rev()
                .take(20)
                .collect::<Vec<_>>()
                .into_iter()
                .rev()
                .collect::<Vec<_>>()
                .join("\n")
        };
        panic!(
            "{program} {args:?} failed ({}):\n{}\n{}",
            out.status,
            tail(&o),
            tail(&e)
        );
    }
    text(&out.stdout)
}

fn colmap(args: &[&str]) -> String {
    run("colmap", args)
}

fn p(path: &Path) -> &str {
    path.to_str().expect("UTF-8 temporary paths")
}

/// Renders one synthetic scene with `views` views (BlendedMVS layout) on a spherical cap and
/// returns its folder. A cap, not an orbit: the centres of a short orbit arc lie almost on a line,
/// which leaves the rotation of a centre-only (Umeyama) alignment ill-determined.
fn synthetic_scene(dir: &Path, views: usize, seed: u64) -> PathBuf {
    let out = dir.join("synth");
    run(
        env!("CARGO_BIN_EXE_vismvs-synth"),
        &[
            "--out",
            p(&out),
            "--scenes",
            "1",
            "--views",
            &views.to_string(),
            "--width",
            "320",
            "--height",
            "256",
            "--seed",
            &seed.to_string(),
            "--layout",
            "cap",
        ],
    );
    out.join("scene_000")
}

/// The view id of a synthetic image name (`%08d.jpg`).
fn view_id(name: &str) -> usize {
    name.trim_end_matches(".jpg")
        .parse()
        .unwrap_or_else(|_| panic!("unexpected image name {name}"))
}

/// The diagonal of the bounding box of the ground-truth cloud: the "scene size".
fn scene_size(scene: &Path) -> f64 {
    let cloud = vismvsnet::io::ply::read_ply(&scene.join("gt/points.ply")).unwrap();
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for q in &cloud.points {
        for k in 0..3 {
            lo[k] = lo[k].min(q[k] as f64);
            hi[k] = hi[k].max(q[k] as f64);
        }
    }
    ((hi[0] - lo[0]).powi(2) + (hi[1] - lo[1]).powi(2) + (hi[2] - lo[2]).powi(2)).sqrt()
}

/// A small consistent model with non-contiguous ids, both camera models we accept, a keypoint
/// without a 3D point and an image without keypoints.
fn hand_model() -> SparseModel {
    use vismvsnet::colmap::{CameraModel, ColmapCamera, ColmapImage, Point2D, Point3D};
    let mut m = SparseModel::default();
    m.cameras.insert(
        2,
        ColmapCamera {
            id: 2,
            model: CameraModel::Pinhole,
            width: 640,
            height: 480,
            params: vec![500.25, 510.5, 320.125, 240.0625],
        },
    );
    m.cameras.insert(
        9,
        ColmapCamera {
            id: 9,
            model: CameraModel::SimplePinhole,
            width: 320,
            height: 240,
            params: vec![250.0, 160.0, 120.0],
        },
    );
    let q = |a: f64| [(a / 2.0).cos(), 0.0, (a / 2.0).sin(), 0.0];
    let kp = |x: f64, y: f64, id: Option<u64>| Point2D {
        xy: [x, y],
        point3d_id: id,
    };
    m.images.insert(
        4,
        ColmapImage {
            id: 4,
            qvec: q(0.0),
            tvec: [0.0, 0.0, 0.0],
            camera_id: 2,
            name: "left.jpg".into(),
            points2d: vec![
                kp(330.5, 250.25, Some(7)),
                kp(10.0, 20.0, None),
                kp(100.5, 90.5, Some(30)),
            ],
        },
    );
    m.images.insert(
        17,
        ColmapImage {
            id: 17,
            qvec: q(0.25),
            tvec: [-1.0, 0.0, 0.125],
            camera_id: 9,
            name: "right.png".into(),
            points2d: vec![kp(150.75, 125.5, Some(7))],
        },
    );
    m.images.insert(
        18,
        ColmapImage {
            id: 18,
            qvec: q(-0.5),
            tvec: [1.5, 0.25, 0.0],
            camera_id: 2,
            name: "empty.jpg".into(),
            points2d: vec![],
        },
    );
    m.points.insert(
        7,
        Point3D {
            id: 7,
            xyz: [0.1, 0.2, 5.0],
            rgb: [10, 200, 30],
            error: 0.5,
            track: vec![(4, 0), (17, 0)],
        },
    );
    m.points.insert(
        30,
        Point3D {
            id: 30,
            xyz: [-1.25, -0.75, 6.5],
            rgb: [255, 0, 1],
            error: 1.25,
            track: vec![(4, 2)],
        },
    );
    m
}

fn assert_models_equal(a: &SparseModel, b: &SparseModel, what: &str) {
    assert_eq!(a.cameras, b.cameras, "{what}: cameras");
    assert_eq!(a.points, b.points, "{what}: points");
    assert_eq!(a.images.len(), b.images.len(), "{what}: images");
    for (x, y) in a.images.values().zip(b.images.values()) {
        // COLMAP may renormalize the quaternion: compare the rotations.
        let (rx, ry) = (x.rotation(), y.rotation());
        for i in 0..3 {
            for j in 0..3 {
                assert!(
                    (rx[i][j] - ry[i][j]).abs() < 1e-12,
                    "{what}: image {} rotation",
                    x.id
                );
            }
        }
        assert_eq!(
            (x.id, x.tvec, x.camera_id, &x.name, &x.points2d),
            (y.id, y.tvec, y.camera_id, &y.name, &y.points2d),
            "{what}: image {}",
            x.id
        );
    }
}

/// Our binary writer -> COLMAP -> text -> our text reader, and our text writer -> COLMAP ->
/// binary -> our binary reader, both give the model back.
#[test]
fn model_converter_round_trips_our_readers_and_writers() {
    if !colmap_available() {
        return;
    }
    let dir = tmpdir();
    let model = hand_model();
    let (ours_bin, ours_txt) = (dir.path().join("ours_bin"), dir.path().join("ours_txt"));
    model.write(&ours_bin, ModelFormat::Binary).unwrap();
    model.write(&ours_txt, ModelFormat::Text).unwrap();
    let (to_txt, to_bin) = (dir.path().join("colmap_txt"), dir.path().join("colmap_bin"));
    for d in [&to_txt, &to_bin] {
        std::fs::create_dir_all(d).unwrap();
    }
    colmap(&[
        "model_converter",
        "--input_path",
        p(&ours_bin),
        "--output_path",
        p(&to_txt),
        "--output_type",
        "TXT",
    ]);
    colmap(&[
        "model_converter",
        "--input_path",
        p(&ours_txt),
        "--output_path",
        p(&to_bin),
        "--output_type",
        "BIN",
    ]);
    let (from_txt, f1) = SparseModel::read(&to_txt).unwrap();
    let (from_bin, f2) = SparseModel::read(&to_bin).unwrap();
    assert_eq!((f1, f2), (ModelFormat::Text, ModelFormat::Binary));
    assert_models_equal(&from_txt, &model, "binary -> COLMAP -> text");
    assert_models_equal(&from_bin, &model, "text -> COLMAP -> binary");
}

/// COLMAP SfM (CPU SIFT, exhaustive matching, incremental mapping with the true intrinsics) on
/// a rendered scene, then vismvs-colmap: after a similarity alignment the cameras match the
/// ground truth, and the imported depth ranges contain the true depths of most pixels. On the
/// way, our text and binary readers agree on the mapper's model.
#[test]
fn sfm_on_a_rendered_scene_imports_with_the_true_geometry() {
    if !colmap_available() {
        return;
    }
    let t0 = Instant::now();
    let dir = tmpdir();
    let scene = synthetic_scene(dir.path(), 10, 7);
    let images = scene.join("blended_images");
    let (truth, _) = read_cam(&scene.join("cams/00000000_cam.txt")).unwrap();
    let k = truth.intrinsic;
    let sfm = dir.path().join("sfm");
    std::fs::create_dir_all(sfm.join("sparse")).unwrap();
    let db = sfm.join("database.db");
    let t_render = t0.elapsed().as_secs_f64();
    colmap(&[
        "feature_extractor",
        "--database_path",
        p(&db),
        "--image_path",
        p(&images),
        "--ImageReader.camera_model",
        "PINHOLE",
        "--ImageReader.single_camera",
        "1",
        "--ImageReader.camera_params",
        &format!("{},{},{},{}", k[0][0], k[1][1], k[0][2], k[1][2]),
        "--SiftExtraction.use_gpu",
        "0",
        "--SiftExtraction.num_threads",
        "2",
    ]);
    colmap(&[
        "exhaustive_matcher",
        "--database_path",
        p(&db),
        "--SiftMatching.use_gpu",
        "0",
        "--SiftMatching.num_threads",
        "2",
    ]);
    // Known calibration: the intrinsics stay fixed (refining the focal lengths of a 10-view
    // synthetic orbit drifts, and is not what this test is about).
    colmap(&[
        "mapper",
        "--database_path",
        p(&db),
        "--image_path",
        p(&images),
        "--output_path",
        p(&sfm.join("sparse")),
        "--Mapper.num_threads",
        "2",
        "--Mapper.ba_refine_focal_length",
        "0",
        "--Mapper.ba_refine_principal_point",
        "0",
        "--Mapper.ba_refine_extra_params",
        "0",
    ]);
    let t_sfm = t0.elapsed().as_secs_f64();
    // The mapper may split the scene; take the largest model.
    let model_dir = std::fs::read_dir(sfm.join("sparse"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|d| d.join("images.bin").is_file())
        .max_by_key(|d| SparseModel::read(d).unwrap().0.images.len())
        .expect("the mapper wrote no model");

    // Text and binary readers agree on the same model.
    let (binary_model, _) = SparseModel::read(&model_dir).unwrap();
    let txt = sfm.join("txt");
    std::fs::create_dir_all(&txt).unwrap();
    colmap(&[
        "model_converter",
        "--input_path",
        p(&model_dir),
        "--output_path",
        p(&txt),
        "--output_type",
        "TXT",
    ]);
    let (text_model, _) = SparseModel::read(&txt).unwrap();
    assert_models_equal(&text_model, &binary_model, "mapper model, text vs binary");
    assert!(
        binary_model.images.len() >= 8,
        "COLMAP registered only {} of 10 images",
        binary_model.images.len()
    );

    let out = dir.path().join("mvs");
    let log = run(
        env!("CARGO_BIN_EXE_vismvs-colmap"),
        &[
            "--sparse",
            p(&model_dir),
            "--images",
            p(&images),
            "--out",
            p(&out),
        ],
    );
    assert!(
        log.contains(&format!(
            "imported {} of {}",
            binary_model.images.len(),
            binary_model.images.len()
        )),
        "{log}"
    );
    // The same import from the `colmap:` section of a config file (paths relative to it, a
    // flag replacing a field), in another process: the same scene, byte for byte, pair scores
    // included.
    let cfg_dir = dir.path().join("configs");
    std::fs::create_dir_all(&cfg_dir).unwrap();
    let yaml = cfg_dir.join("import.yaml");
    std::fs::write(
        &yaml,
        format!(
            "colmap:\n  sparse: {}\n  images: {}\n  out: ../mvs_config\n  top: 3\n",
            model_dir.display(),
            images.display()
        ),
    )
    .unwrap();
    run(
        env!("CARGO_BIN_EXE_vismvs-colmap"),
        &["--config", p(&yaml), "--top", "10"],
    );
    let (by_flags, by_config) = (
        crate::common::files_under(&out),
        crate::common::files_under(&dir.path().join("mvs_config")),
    );
    let differ: Vec<_> = by_flags
        .iter()
        .filter(|(f, bytes)| by_config.get(*f) != Some(bytes))
        .map(|(f, _)| f)
        .collect();
    assert!(
        differ.is_empty() && by_flags.len() == by_config.len(),
        "the config's import differs from the flags': {differ:?}, {} / {} files",
        by_flags.len(),
        by_config.len()
    );

    // view index -> ground-truth view id, from image_ids.txt.
    let ids: Vec<(usize, usize)> = std::fs::read_to_string(out.join("image_ids.txt"))
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            (f[0].parse().unwrap(), view_id(f[2]))
        })
        .collect();
    let mut estimated: Vec<(Camera, vismvsnet::DepthRange)> = Vec::new();
    let mut true_cams: Vec<Camera> = Vec::new();
    for &(index, gt) in &ids {
        estimated.push(read_cam(&out.join(format!("cams/{index:08}_cam.txt"))).unwrap());
        true_cams.push(
            read_cam(&scene.join(format!("cams/{gt:08}_cam.txt")))
                .unwrap()
                .0,
        );
        assert!(out.join(format!("images/{index:08}.jpg")).is_file());
    }
    let pairs = vismvsnet::io::pair::read_pair(&out.join("pair.txt")).unwrap();
    assert_eq!(pairs.entries.len(), ids.len());
    assert!(pairs
        .entries
        .iter()
        .all(|e| !e.sources.is_empty()
            && e.sources.iter().all(|s| s.0 != e.ref_id && s.0 < ids.len())));

    // The output is a general-layout scene the inference loader reads.
    let dataset = vismvsnet::data::MvsDataset::new(vismvsnet::data::DatasetConfig {
        layout: vismvsnet::data::Layout::General,
        root: out.clone(),
        scene_list: None,
        mode: vismvsnet::data::Mode::Test,
        num_src: 4,
        max_d: 256,
        resize: vismvsnet::data::Resize::Keep,
        crop: None,
        augment: false,
        allow_fewer: true,
        ..Default::default()
    })
    .unwrap();
    assert_eq!(dataset.len(), ids.len());
    let sample = dataset.get(0).unwrap();
    assert_eq!(sample.images.size(), [5, 3, 256, 320]);

    let cams: Vec<Camera> = estimated.iter().map(|c| c.0).collect();
    let cmp = compare_cameras(&cams, &true_cams).unwrap();
    let size = scene_size(&scene);
    let max_center = cmp.center_errors.iter().cloned().fold(0.0, f64::max);
    let max_rot = cmp.rotation_errors_deg.iter().cloned().fold(0.0, f64::max);
    let max_rel_rot = cmp
        .relative_rotation_errors_deg
        .iter()
        .cloned()
        .fold(0.0, f64::max);

    // Depth-range coverage: share of valid ground-truth pixels inside [s d_min, s d_max].
    let (mut inside, mut total) = (0usize, 0usize);
    for ((_, range), &(_, gt)) in estimated.iter().zip(&ids) {
        let depth = read_pfm_map(&scene.join(format!("rendered_depth_maps/{gt:08}.pfm"))).unwrap();
        let s = cmp.similarity.scale;
        let (lo, hi) = (s * range.start, s * range.max.unwrap());
        for &d in depth.iter().filter(|d| **d > 0.0) {
            total += 1;
            inside += usize::from((lo..=hi).contains(&(d as f64)));
        }
    }
    let coverage = inside as f64 / total as f64;
    eprintln!(
        "colmap sfm: {} of 10 images registered, {} points; max centre error {:.5} ({:.4}% of \
         the scene size {:.3}), max rotation error {:.4} deg after the alignment, {:.4} deg \
         between pairs; depth-range coverage {:.4}; time: render {:.1} s, sfm {:.1} s, total \
         {:.1} s",
        binary_model.images.len(),
        binary_model.points.len(),
        max_center,
        100.0 * max_center / size,
        size,
        max_rot,
        max_rel_rot,
        coverage,
        t_render,
        t_sfm - t_render,
        t0.elapsed().as_secs_f64()
    );
    assert!(
        max_center < 0.01 * size,
        "camera centres off by up to {max_center} (scene size {size})"
    );
    // Relative rotations are gauge-free: 0.23-0.52 deg over 13 runs. The absolute errors also
    // carry the centre-only alignment's rotation error (centres off by ~0.01 over a cap a few
    // units wide: about 0.5 deg, the same for every camera; 0.73-1.06 deg in all), hence the
    // looser bound.
    assert!(
        max_rel_rot < 1.0,
        "relative rotations off by up to {max_rel_rot} degrees"
    );
    assert!(
        max_rot < 2.0,
        "rotations after the alignment off by up to {max_rot} degrees"
    );
    assert!(
        coverage > 0.8,
        "the depth ranges contain only {:.1}% of the true depths",
        100.0 * coverage
    );
}

/// Ground-truth depth maps exported as a COLMAP workspace fuse, with COLMAP's stereo_fusion, into
/// a cloud that lies on the ground-truth surface.
#[test]
fn stereo_fusion_fuses_exported_ground_truth_depth() {
    if !colmap_available() {
        return;
    }
    let t0 = Instant::now();
    let dir = tmpdir();
    let scene = synthetic_scene(dir.path(), 10, 3);
    let ws = dir.path().join("workspace");
    run(
        env!("CARGO_BIN_EXE_vismvs-colmap"),
        &["export", "--depth", p(&scene), "--out", p(&ws)],
    );
    let fused = ws.join("fused.ply");
    colmap(&[
        "stereo_fusion",
        "--workspace_path",
        p(&ws),
        "--input_type",
        "geometric",
        "--output_path",
        p(&fused),
        "--StereoFusion.num_threads",
        "2",
    ]);
    let size = scene_size(&scene);
    let tau = 0.002 * size;
    let json = dir.path().join("eval.json");
    run(
        env!("CARGO_BIN_EXE_vismvs-eval"),
        &[
            "points",
            "--pred",
            p(&fused),
            "--gt",
            p(&scene.join("gt/points.ply")),
            "--tau",
            &tau.to_string(),
            "--json",
            p(&json),
        ],
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let precision = report["precision"].as_f64().unwrap();
    let points = report["pred_points"].as_u64().unwrap();
    eprintln!(
        "colmap stereo_fusion of exported GT depth: {points} points, precision {precision:.4}, recall {:.4} at tau {tau:.4} \
         (0.2% of the scene size {size:.3}); {:.1} s",
        report["recall"].as_f64().unwrap(),
        t0.elapsed().as_secs_f64()
    );
    assert!(points > 1000, "stereo_fusion fused only {points} points");
    assert!(precision >= 0.95, "precision {precision} < 0.95");
}
