//! The Tanks and Temples evaluation (`vismvs-eval tnt`) on clouds, volumes and trajectories whose
//! answers are known by hand: a point exactly at τ, the borders of a crop polygon, voxel means,
//! similarity transforms recovered from a trajectory and from clouds, the `.log` round trip, and a
//! whole scene in the toolbox's folder layout through the library and the binary.
use std::path::Path;
use std::process::Command;

use vismvsnet::benchmark::tnt::{
    align_trajectory, evaluate_histo, evaluate_scene, identity4, mat4_mul, nearest_distances,
    plot_name, read_mapping, read_matrix4, registration_icp, scene_tau, trajectory_of_folder,
    transform_points, voxel_down_sample, CropVolume, IcpCriteria, Point, RansacConfig, TntConfig,
};
use vismvsnet::camera::{Camera, DepthRange, Mat4};
use vismvsnet::colmap::model::quaternion_to_rotation;
use vismvsnet::io::log::{read_log, trajectory_from_cameras, write_log, LogEntry};
use vismvsnet::io::ply::{write_ply, PointCloud};

use crate::common::tmpdir;

/// A volume that keeps everything of the tests' clouds.
fn big_volume() -> CropVolume {
    CropVolume {
        orthogonal_axis: vismvsnet::benchmark::tnt::Axis::Z,
        axis_min: -100.0,
        axis_max: 100.0,
        bounding_polygon: vec![
            [-100.0, -100.0, 0.0],
            [100.0, -100.0, 0.0],
            [100.0, 100.0, 0.0],
            [-100.0, 100.0, 0.0],
        ],
    }
}

/// `x -> s R x + t` with a rotation of the unit quaternion `q`.
fn similarity(q: [f64; 4], s: f64, t: [f64; 3]) -> Mat4 {
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let r = quaternion_to_rotation(q.map(|v| v / n));
    let mut m = identity4();
    for (i, row) in m.iter_mut().take(3).enumerate() {
        for (j, v) in row.iter_mut().take(3).enumerate() {
            *v = s * r[i][j];
        }
        row[3] = t[i];
    }
    m
}

fn max_abs_diff(a: &Mat4, b: &Mat4) -> f64 {
    (0..4)
        .flat_map(|i| (0..4).map(move |j| (i, j)))
        .map(|(i, j)| (a[i][j] - b[i][j]).abs())
        .fold(0.0, f64::max)
}

/// A bumpy, non-symmetric surface patch sampled every `step`, `n x n` points.
fn surface(n: usize, step: f64) -> Vec<Point> {
    let mut p = Vec::new();
    for i in 0..n {
        for j in 0..n {
            let (x, y) = (i as f64 * step, j as f64 * step);
            p.push([
                x,
                y,
                0.3 * (2.1 * x).sin() * (1.3 * y + 0.4).cos() + 0.2 * x * y,
            ]);
        }
    }
    p
}

#[test]
fn tnt_point_exactly_at_tau_is_not_within() {
    // Far-apart single points: voxel down-sampling at tau / 2 leaves each as it is.
    let tau = 0.5;
    let pred = [[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [20.0, 0.25, 0.0]];
    let gt = [
        [0.5, 0.0, 0.0],
        [10.25, 0.0, 0.0],
        [30.0, 0.0, 0.0],
        [40.0, 0.0, 0.0],
    ];
    let h = evaluate_histo(&pred, &gt, &identity4(), &big_volume(), tau / 2.0, tau).unwrap();
    assert_eq!((h.pred_evaluated, h.gt_evaluated), (3, 4));
    // Distances: pred 0.5 (= tau, not counted), 0.25, 9.75; GT 0.5, 0.25, ~10, ~20.
    assert_eq!(h.precision, 1.0 / 3.0);
    assert_eq!(h.recall, 1.0 / 4.0);
    assert!((h.fscore - 2.0 / 7.0).abs() < 1e-15, "{}", h.fscore);
    // The curves: shares below each distance up to 5 tau; 0.25 and 0.5 are under the last.
    let c = &h.curves;
    assert_eq!(c.distance.len(), c.precision.len());
    assert!((c.distance[0] - tau / 100.0).abs() < 1e-15);
    assert_eq!(*c.precision.last().unwrap(), 2.0 / 3.0);
    assert_eq!(*c.recall.last().unwrap(), 2.0 / 4.0);
    let at = |d: f64| c.distance.iter().position(|&x| x > d).unwrap();
    assert_eq!(c.precision[at(0.3)], 1.0 / 3.0);
    assert_eq!(c.precision[at(0.2)], 0.0);
    // Many identical points (a raw cloud can hold duplicates) and an empty target.
    let same = vec![[1.0, 0.0, 0.0]; 1000];
    assert_eq!(
        nearest_distances(&[[0.0; 3], [1.0, 0.0, 0.0]], &same),
        vec![1.0, 0.0]
    );
    assert_eq!(nearest_distances(&[[0.0; 3]], &[]), vec![0.0]);
    // A GT that the crop empties: all zero, as the toolbox gives.
    let mut far = big_volume();
    far.axis_min = 50.0;
    let h = evaluate_histo(&pred, &gt, &identity4(), &far, tau / 2.0, tau).unwrap();
    assert_eq!((h.precision, h.recall, h.fscore), (0.0, 0.0, 0.0));
}

#[test]
fn tnt_crop_polygon_borders() {
    let json = r#"{
        "class_name": "SelectionPolygonVolume", "version_major": 1, "version_minor": 0,
        "orthogonal_axis": "Z", "axis_min": 0.0, "axis_max": 1.0,
        "bounding_polygon": [[0, 0, 5], [1, 0, 5], [1, 1, 5], [0, 1, 5]]
    }"#;
    let v = CropVolume::parse(json, Path::new("s.json")).unwrap();
    let cases: [(Point, bool); 11] = [
        ([0.5, 0.5, 0.5], true),
        ([0.0, 0.5, 0.5], false), // the low-u side is outside
        ([1.0, 0.5, 0.5], true),  // the high-u side inside
        ([0.5, 0.0, 0.5], false), // the low-v side outside
        ([0.5, 1.0, 0.5], true),  // the high-v side inside
        ([0.5, 0.5, 0.0], true),  // axis_min and axis_max are inclusive
        ([0.5, 0.5, 1.0], true),
        ([0.5, 0.5, 1.0 + 1e-9], false),
        ([1.5, 0.5, 0.5], false),
        ([-0.5, 0.5, 0.5], false),
        ([f64::NAN, 0.5, 0.5], false),
    ];
    for (p, inside) in cases {
        assert_eq!(v.contains(&p), inside, "{p:?}");
    }
    let kept = v.crop(&cases.map(|c| c.0));
    assert_eq!(kept.len(), 5);
    assert_eq!(kept[0], [0.5, 0.5, 0.5], "the input order is kept");

    // An L-shaped polygon orthogonal to y (u = x, v = z; the vertices' y is not used): the notch
    // is outside.
    let json = r#"{"class_name": "SelectionPolygonVolume", "orthogonal_axis": "y",
        "axis_min": -1, "axis_max": 1, "extra": "ignored",
        "bounding_polygon": [[0,9,0],[2,9,0],[2,9,1],[1,9,1],[1,9,2],[0,9,2]]}"#;
    let l = CropVolume::parse(json, Path::new("l.json")).unwrap();
    assert!(l.contains(&[0.5, 0.0, 1.5]));
    assert!(l.contains(&[1.5, 0.0, 0.5]));
    assert!(!l.contains(&[1.5, 0.0, 1.5]), "the notch");
    assert!(!l.contains(&[0.5, 2.0, 1.5]), "outside along y");

    // Bad files name the file (and the line for JSON syntax).
    let e = CropVolume::parse("{\n\"class_name\": ,", Path::new("bad.json"))
        .unwrap_err()
        .to_string();
    assert!(e.starts_with("bad.json:2:"), "{e}");
    let e = CropVolume::parse(&json.replace("\"y\"", "\"w\""), Path::new("l.json"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("l.json") && e.contains("orthogonal_axis"), "{e}");
    let e = CropVolume::parse(
        &json.replace("SelectionPolygonVolume", "Box"),
        Path::new("l.json"),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("SelectionPolygonVolume"), "{e}");
}

#[test]
fn tnt_voxel_means_by_hand() {
    // Voxel 1: the grid starts at the minimum bound less half a voxel (x = -0.5), so x = 0 and 0.4
    // share voxel 0 and x = 0.6 and 1.2 voxel 1 (a grid at the origin would pair 0, 0.4 and 0.6).
    let p = [
        [0.0, 0.0, 0.0],
        [0.6, 0.0, 0.0],
        [0.4, 0.0, 0.0],
        [1.2, 0.0, 0.0],
    ];
    let v = voxel_down_sample(&p, 1.0).unwrap();
    assert_eq!(
        v,
        vec![[(0.0 + 0.4) / 2.0, 0.0, 0.0], [(0.6 + 1.2) / 2.0, 0.0, 0.0]]
    );
    // In 3D, with a voxel of 0.5 and the minimum bound (1, 2, 3): the grid starts at (0.75, 1.75,
    // 2.75).
    let p = [
        [1.0, 2.0, 3.0],
        [1.2, 2.2, 3.2],
        [1.26, 2.0, 3.0],
        [1.0, 2.3, 3.0],
    ];
    let v = voxel_down_sample(&p, 0.5).unwrap();
    assert_eq!(v.len(), 3);
    assert!(v.contains(&[(1.0 + 1.2) / 2.0, (2.0 + 2.2) / 2.0, (3.0 + 3.2) / 2.0]));
    assert!(v.contains(&[1.26, 2.0, 3.0]));
    assert!(v.contains(&[1.0, 2.3, 3.0]));
    assert!(voxel_down_sample(&p, 0.0).is_err());
    assert!(voxel_down_sample(&[[f64::NAN, 0.0, 0.0]], 1.0).is_err());
    assert_eq!(voxel_down_sample(&[], 1.0).unwrap(), Vec::<Point>::new());
}

#[test]
fn tnt_icp_recovers_a_known_similarity() {
    let source = surface(30, 0.05);
    // A small motion: ICP finds the nearest local optimum (a 4 % scale with 2 degrees leaves it,
    // and Open3D's ICP, in another one).
    let truth = similarity([0.9999, 0.005, -0.004, 0.006], 1.01, [0.01, -0.005, 0.004]);
    let target = transform_points(&truth, &source);
    let exact = IcpCriteria {
        relative_fitness: 1e-12,
        relative_rmse: 1e-12,
        max_iteration: 200,
    };
    let r = registration_icp(&source, &target, 0.5, &identity4(), true, &exact).unwrap();
    assert!(
        max_abs_diff(&r.transformation, &truth) < 1e-9,
        "{:?}",
        r.transformation
    );
    assert_eq!(r.fitness, 1.0);
    assert!(r.inlier_rmse < 1e-9);
    // From an initial guess near the answer, with the same result.
    let r2 = registration_icp(&source, &target, 0.5, &truth, true, &exact).unwrap();
    assert!(max_abs_diff(&r2.transformation, &truth) < 1e-12);
    // Without scaling, a rigid motion is recovered the same way.
    let rigid = similarity([0.9999, 0.005, -0.004, 0.006], 1.0, [0.01, -0.005, 0.004]);
    let target = transform_points(&rigid, &source);
    let r = registration_icp(&source, &target, 0.5, &identity4(), false, &exact).unwrap();
    assert!(max_abs_diff(&r.transformation, &rigid) < 1e-9);
    // The toolbox's criteria: the fitness stays 1 (every point within 0.5), so ICP stops after one
    // iteration (relative_rmse = 20 never holds it back).
    let r = registration_icp(
        &source,
        &target,
        0.5,
        &identity4(),
        true,
        &IcpCriteria::TOOLBOX,
    )
    .unwrap();
    assert_eq!(r.iterations, 1);
    assert!(registration_icp(&source, &target, 0.0, &identity4(), true, &exact).is_err());
}

/// 40 camera centres on a helix.
fn helix(n: usize) -> Vec<Point> {
    (0..n)
        .map(|k| {
            let a = k as f64 * 0.3;
            [3.0 * a.cos(), 3.0 * a.sin(), 0.1 * k as f64]
        })
        .collect()
}

#[test]
fn tnt_trajectory_alignment_recovers_a_known_similarity() {
    let source = helix(40);
    let truth = similarity([0.7, 0.1, -0.5, 0.3], 2.5, [1.0, -3.0, 0.5]);
    let mut target = transform_points(&truth, &source);
    // 8 cameras far off: outliers (the threshold is 0.2).
    for k in [0, 5, 6, 17, 22, 30, 31, 39] {
        target[k][0] += 1.0 + k as f64 * 0.1;
    }
    let a = align_trajectory(&source, &target, &RansacConfig::default()).unwrap();
    assert_eq!((a.inliers, a.cameras), (32, 40));
    assert!(
        max_abs_diff(&a.transformation, &truth) < 1e-9,
        "{:?}",
        a.transformation
    );
    // Repeatable: the same seed, the same answer; another seed finds the same similarity.
    let b = align_trajectory(&source, &target, &RansacConfig::default()).unwrap();
    assert_eq!(a, b);
    let c = align_trajectory(
        &source,
        &target,
        &RansacConfig {
            seed: 7,
            ..RansacConfig::default()
        },
    )
    .unwrap();
    assert!(max_abs_diff(&c.transformation, &truth) < 1e-9);
    // More GT cameras than reconstruction cameras cannot be paired.
    assert!(align_trajectory(&source[..30], &target, &RansacConfig::default()).is_err());
}

#[test]
fn tnt_log_round_trip_and_cameras() {
    let dir = tmpdir();
    let entries: Vec<LogEntry> = (0..5)
        .map(|k| {
            let mut pose = similarity(
                [1.0, 0.1 * k as f64, -0.2, 0.05],
                1.0,
                [k as f64, 0.5, -1.0 / 3.0],
            );
            pose[0][1] += 1e-17; // any double survives
            LogEntry {
                metadata: [k, k, 0],
                pose,
            }
        })
        .collect();
    let path = dir.path().join("t.log");
    write_log(&path, &entries).unwrap();
    assert_eq!(read_log(&path).unwrap(), entries);

    // Cameras: the pose is the inverse of the world-to-camera extrinsic; view 2 has none.
    let k = [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]];
    let cams: Vec<(usize, Camera)> = [0usize, 1, 3]
        .iter()
        .map(|&i| {
            let r = quaternion_to_rotation({
                let q = [0.9, 0.1 * i as f64, 0.3, -0.2];
                let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
                q.map(|v| v / n)
            });
            (i, Camera::from_rt(r, [i as f64, -2.0, 4.0], k))
        })
        .collect();
    let traj = trajectory_from_cameras(&cams, Some(6));
    assert_eq!(traj.len(), 6);
    assert_eq!(traj[2].metadata, [2, -1, 0]);
    assert_eq!(traj[2].pose, identity4());
    assert_eq!(traj[5].metadata, [5, -1, 0]);
    for (i, cam) in &cams {
        assert_eq!(traj[*i].metadata, [*i as i64, *i as i64, 0]);
        let id = mat4_mul(&traj[*i].pose, &cam.extrinsic);
        assert!(max_abs_diff(&id, &identity4()) < 1e-12, "{id:?}");
        let c = cam.center();
        assert_eq!(traj[*i].center(), c);
    }
    // The same from cam files on disk, as `vismvs-eval tnt-log` reads them.
    let cams_dir = dir.path().join("scene/cams");
    std::fs::create_dir_all(&cams_dir).unwrap();
    let depth = DepthRange::new(1.0, 0.1, 192.0, 20.1);
    for (i, cam) in &cams {
        vismvsnet::io::write_cam(&cams_dir.join(format!("{i:08}_cam.txt")), cam, &depth).unwrap();
    }
    let from_files = trajectory_of_folder(&dir.path().join("scene"), Some(6)).unwrap();
    assert_eq!(from_files.len(), 6);
    for (a, b) in from_files.iter().zip(&traj) {
        assert_eq!(a.metadata, b.metadata);
        assert!(max_abs_diff(&a.pose, &b.pose) < 1e-12);
    }
    assert!(trajectory_of_folder(&dir.path().join("nothing"), None).is_err());

    // A mapping file of a long trajectory: sampled frame -> 1-based video frame.
    let map = dir.path().join("S_mapping_reference.txt");
    std::fs::write(&map, "3\n900\n1 1\n2 450\n3 900\n").unwrap();
    assert_eq!(read_mapping(&map).unwrap(), vec![0, 449, 899]);
    std::fs::write(&map, "3\n900\n1 1\n2 x\n").unwrap();
    let e = read_mapping(&map).unwrap_err().to_string();
    assert!(e.contains("S_mapping_reference.txt:4:"), "{e}");
}

/// A scene in the toolbox's layout: `Toy.ply` (a surface in the GT frame), `Toy.json`,
/// `Toy_trans.txt` (COLMAP frame -> GT frame), `Toy_COLMAP_SfM.log`; the reconstruction lies in its
/// own frame, `truth` mapping it to the GT frame, with its trajectory in `pred.log`.
struct ToyScene {
    dir: tempfile::TempDir,
    truth: Mat4,
}

fn write_points(path: &Path, p: &[Point]) {
    let cloud = PointCloud {
        points: p.iter().map(|q| q.map(|v| v as f32)).collect(),
        normals: None,
        colors: None,
    };
    write_ply(path, &cloud).unwrap();
}

fn toy_scene() -> ToyScene {
    let dir = tmpdir();
    let d = dir.path();
    let gt = surface(60, 0.02);
    write_points(&d.join("Toy.ply"), &gt);
    std::fs::write(
        d.join("Toy.json"),
        r#"{"class_name": "SelectionPolygonVolume", "version_major": 1, "version_minor": 0,
            "orthogonal_axis": "Z", "axis_min": -2.0, "axis_max": 3.0,
            "bounding_polygon": [[0.1, 0.1, 0], [1.1, 0.1, 0], [1.1, 1.1, 0], [0.1, 1.1, 0]]}"#,
    )
    .unwrap();
    let gt_trans = similarity([0.95, 0.0, 0.3, 0.1], 1.7, [0.2, 0.4, -0.1]);
    let text: String = gt_trans
        .iter()
        .map(|r| format!("{} {} {} {}\n", r[0], r[1], r[2], r[3]))
        .collect();
    std::fs::write(d.join("Toy_trans.txt"), text).unwrap();
    // GT cameras (in the GT frame) above the patch; the COLMAP log holds them in the COLMAP frame.
    let centres_gt: Vec<Point> = helix(24)
        .iter()
        .map(|c| [0.6 + 0.3 * c[0], 0.6 + 0.3 * c[1], 2.0 + c[2]])
        .collect();
    let inv = |m: &Mat4| {
        // The inverse of a similarity s R x + t: (1/s) Rᵀ (y - t).
        let s2: f64 = (0..3).map(|i| m[i][0] * m[i][0]).sum();
        let mut r = identity4();
        for (i, row) in r.iter_mut().take(3).enumerate() {
            for (j, v) in row.iter_mut().take(3).enumerate() {
                *v = m[j][i] / s2;
            }
            row[3] = -(0..3).map(|j| m[j][i] / s2 * m[j][3]).sum::<f64>();
        }
        r
    };
    let entries = |centres: &[Point]| -> Vec<LogEntry> {
        centres
            .iter()
            .enumerate()
            .map(|(k, c)| {
                let mut pose = identity4();
                for (row, ci) in pose.iter_mut().zip(c) {
                    row[3] = *ci;
                }
                LogEntry {
                    metadata: [k as i64, k as i64, 0],
                    pose,
                }
            })
            .collect()
    };
    let centres_col = transform_points(&inv(&gt_trans), &centres_gt);
    write_log(&d.join("Toy_COLMAP_SfM.log"), &entries(&centres_col)).unwrap();
    // The reconstruction's frame: truth maps it to the GT frame.
    let truth = similarity([0.9, -0.2, 0.1, 0.35], 0.6, [-0.3, 0.25, 0.15]);
    let to_pred = inv(&truth);
    write_points(&d.join("pred.ply"), &transform_points(&to_pred, &gt));
    write_log(
        &d.join("pred.log"),
        &entries(&transform_points(&to_pred, &centres_gt)),
    )
    .unwrap();
    write_points(&d.join("pred_gt_frame.ply"), &gt);
    ToyScene { dir, truth }
}

#[test]
fn tnt_scene_alignment_and_scores() {
    let s = toy_scene();
    let d = s.dir.path();
    assert_eq!(scene_tau("Ignatius"), Some(0.003));
    assert_eq!(scene_tau("ignatius"), None);
    let tau = 0.05;
    let cfg = TntConfig {
        tau: Some(tau),
        log: Some(d.join("pred.log")),
        ..TntConfig::default()
    };
    let r = evaluate_scene(&d.join("pred.ply"), d, "Toy", &cfg).unwrap();
    let a = r.trajectory.unwrap();
    assert_eq!((a.inliers, a.cameras), (24, 24));
    // The trajectory alone recovers the similarity (to the f32 of the log's numbers: exact here).
    assert!(
        max_abs_diff(&a.transformation, &s.truth) < 1e-9,
        "{:?}",
        a.transformation
    );
    assert_eq!(r.refinement.len(), 3);
    assert_eq!(r.refinement[0].voxel_size, Some(tau));
    assert_eq!(r.refinement[1].max_distance, tau * 20.0);
    assert_eq!(r.refinement[2].voxel_size, None);
    // ICP keeps it (the clouds are the same surface, stored as f32).
    assert!(
        max_abs_diff(&r.transformation, &s.truth) < 1e-4,
        "{:?}",
        r.transformation
    );
    assert_eq!((r.precision, r.recall, r.fscore), (1.0, 1.0, 1.0));
    // The crop keeps about 50 x 50 of the 60 x 60 points, and the down-sampling at tau / 2 = 0.025
    // merges some of those 0.02 apart.
    assert_eq!(r.gt_points, 3600);
    assert!(
        r.gt_evaluated < 2500 && r.gt_evaluated > 1000,
        "{}",
        r.gt_evaluated
    );

    // The reconstruction already in the GT frame, no trajectory: the same scores.
    let cfg = TntConfig {
        tau: Some(tau),
        ..TntConfig::default()
    };
    let r = evaluate_scene(&d.join("pred_gt_frame.ply"), d, "Toy", &cfg).unwrap();
    assert!(r.trajectory.is_none());
    assert_eq!((r.precision, r.recall), (1.0, 1.0));
    // In its own frame without the trajectory (and no ICP), it is far off.
    let cfg = TntConfig {
        tau: Some(tau),
        no_refine: true,
        ..TntConfig::default()
    };
    let r = evaluate_scene(&d.join("pred.ply"), d, "Toy", &cfg).unwrap();
    assert!(r.precision < 0.5, "{}", r.precision);
    assert_eq!(r.transformation, identity4());
    // An unknown scene needs a tau; missing files are named.
    let e = evaluate_scene(&d.join("pred.ply"), d, "Toy", &TntConfig::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("Toy") && e.contains("--tau"), "{e}");
    let e = evaluate_scene(&d.join("pred.ply"), d, "Barn", &TntConfig::default())
        .unwrap_err()
        .to_string();
    assert!(e.contains("Barn.json"), "{e}");
    assert!(read_matrix4(&d.join("Toy_COLMAP_SfM.log")).is_err());
}

#[test]
fn tnt_binary_writes_json_curves_and_logs() {
    let s = toy_scene();
    let d = s.dir.path();
    let json = d.join("out.json");
    let out = Command::new(env!("CARGO_BIN_EXE_vismvs-eval"))
        .args(["tnt", "--scene", "Toy", "--tau", "0.05"])
        .arg("--pred")
        .arg(d.join("pred.ply"))
        .arg("--dataset-dir")
        .arg(d)
        .arg("--log")
        .arg(d.join("pred.log"))
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for key in [
        "precision",
        "recall",
        "fscore",
        "tau",
        "pred_points",
        "gt_points",
    ] {
        assert!(v.get(key).is_some(), "{key} missing: {v}");
    }
    assert_eq!(v["fscore"], 1.0);
    assert_eq!(v["tau"], 0.05);
    let png = d.join(plot_name("Toy", 0.05));
    assert_eq!(png.file_name().unwrap(), "PR_Toy_@d_th_0_0500.png");
    assert!(image::open(&png).is_ok(), "the curves' PNG");
    // An unknown scene without --tau fails with a message and a non-zero exit.
    let out = Command::new(env!("CARGO_BIN_EXE_vismvs-eval"))
        .args(["tnt", "--scene", "Toy"])
        .arg("--pred")
        .arg(d.join("pred.ply"))
        .arg("--dataset-dir")
        .arg(d)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--tau"));

    // tnt-log from cam files.
    let cams = d.join("cams");
    std::fs::create_dir_all(&cams).unwrap();
    let k = [[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]];
    let cam = Camera::from_rt(
        quaternion_to_rotation([1.0, 0.0, 0.0, 0.0]),
        [1.0, 2.0, 3.0],
        k,
    );
    vismvsnet::io::write_cam(
        &cams.join("00000001_cam.txt"),
        &cam,
        &DepthRange::new(1.0, 0.1, 192.0, 20.1),
    )
    .unwrap();
    let log = d.join("views.log");
    let out = Command::new(env!("CARGO_BIN_EXE_vismvs-eval"))
        .args(["tnt-log", "--data"])
        .arg(&cams)
        .arg("--out")
        .arg(&log)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let t = read_log(&log).unwrap();
    assert_eq!(t.len(), 2);
    assert_eq!(t[0].metadata, [0, -1, 0]);
    assert_eq!(t[1].center(), [-1.0, -2.0, -3.0]);
}
