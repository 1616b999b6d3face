//! The scene generator: geometric consistency of the written files, occlusion masks against the
//! depth maps, view selection, determinism, and the dataset layout.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use vismvsnet::camera::angle_deg;
use vismvsnet::io::cam::read_cam;
use vismvsnet::io::pair::read_pair;
use vismvsnet::io::pfm::read_pfm_map;
use vismvsnet::io::ply::read_ply;
use vismvsnet::io::Map;
use vismvsnet::synth::{render_dataset, render_scene, CameraLayout, ImageFormat, SceneConfig};
use vismvsnet::{Camera, DepthRange};

use crate::common::tmpdir;

fn tiny(views: usize, layout: CameraLayout) -> SceneConfig {
    SceneConfig {
        views,
        width: 64,
        height: 48,
        layout,
        ..SceneConfig::default()
    }
}

struct Loaded {
    cams: Vec<(Camera, DepthRange)>,
    depths: Vec<Map>,
}

fn load(dir: &Path, views: usize) -> Loaded {
    Loaded {
        cams: (0..views)
            .map(|i| read_cam(&dir.join(format!("cams/{i:08}_cam.txt"))).unwrap())
            .collect(),
        depths: (0..views)
            .map(|i| read_pfm_map(&dir.join(format!("rendered_depth_maps/{i:08}.pfm"))).unwrap())
            .collect(),
    }
}

fn read_mask(path: &Path) -> image::GrayImage {
    image::open(path)
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
        .to_luma8()
}

/// The source depth at continuous pixel `(u, v)` by bilinear interpolation of inverse depth over
/// the four surrounding pixel centres (exact on planes), if those four lie on one smooth surface
/// (inverse depths within 2% of each other).
fn smooth_depth_at(map: &Map, u: f64, v: f64) -> Option<f64> {
    let (fx, fy) = (u - 0.5, v - 0.5);
    let (x0, y0) = (fx.floor(), fy.floor());
    if x0 < 0.0 || y0 < 0.0 || x0 as usize + 1 >= map.width || y0 as usize + 1 >= map.height {
        return None;
    }
    let (x0, y0) = (x0 as usize, y0 as usize);
    let inv = |x: usize, y: usize| {
        let d = map.at(x, y) as f64;
        (d > 0.0).then(|| 1.0 / d)
    };
    let q = [
        inv(x0, y0)?,
        inv(x0 + 1, y0)?,
        inv(x0, y0 + 1)?,
        inv(x0 + 1, y0 + 1)?,
    ];
    let (lo, hi) = q
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &c| (a.min(c), b.max(c)));
    if hi > lo * 1.02 {
        return None;
    }
    let (a, b) = (fx - x0 as f64, fy - y0 as f64);
    let i =
        (1.0 - a) * (1.0 - b) * q[0] + a * (1.0 - b) * q[1] + (1.0 - a) * b * q[2] + a * b * q[3];
    Some(1.0 / i)
}

/// For non-occluded reference pixels, back-projecting with the written camera and GT depth and
/// projecting into a source lands where the source's GT depth agrees within 0.1% (relative); the
/// occlusion masks say the same as that test: pixels marked occluded land behind the source's
/// surface, pixels marked outside land outside.
#[test]
fn tiny_scene_geometry_and_masks_agree() {
    for (seed, layout) in [(11u64, CameraLayout::Orbit), (12, CameraLayout::Cap)] {
        let tmp = tmpdir();
        let dir = tmp.path().join("scene");
        let cfg = tiny(6, layout);
        let summary = render_scene(&cfg, seed, &dir).unwrap();
        let l = load(&dir, 6);
        let pairs = read_pair(&dir.join("cams/pair.txt")).unwrap();
        let (mut checked, mut agree_visible, mut visible_smooth) = (0usize, 0usize, 0usize);
        let (mut occluded_smooth, mut occluded_behind) = (0usize, 0usize);
        let mut outside_wrong = 0usize;
        let mut zero_depth = 0usize;
        for r in 0..6 {
            let sources = pairs.sources_of(r).unwrap();
            assert_eq!(sources.len(), 5, "min(10, N-1) sources");
            let (cam_r, range) = l.cams[r];
            let dr = &l.depths[r];
            // The cam depth line covers the true depths with the 0.9 / 1.1 margins.
            let valid: Vec<f64> = dr
                .data
                .iter()
                .filter(|&&d| d > 0.0)
                .map(|&d| d as f64)
                .collect();
            zero_depth += dr.data.len() - valid.len();
            let (dmin, dmax) = valid
                .iter()
                .fold((f64::MAX, 0f64), |(a, b), &d| (a.min(d), b.max(d)));
            assert!(
                (range.start - 0.9 * dmin).abs() < 1e-5 * dmin,
                "{} vs {}",
                range.start,
                dmin
            );
            assert!((range.max.unwrap() - 1.1 * dmax).abs() < 1e-5 * dmax);
            assert_eq!(range.num, Some(128.0));
            let expect_interval = (range.max.unwrap() - range.start) / 127.0;
            assert!((range.interval - expect_interval).abs() < 1e-9 * range.interval.abs());
            for &(s, _) in sources {
                let mask = read_mask(&dir.join(format!("occlusion/{r:08}_{s:08}.png")));
                assert_eq!(mask.dimensions(), (64, 48));
                let cam_s = l.cams[s].0;
                for y in 0..48 {
                    for x in 0..64 {
                        let m = mask.get_pixel(x as u32, y as u32)[0];
                        assert!(m == 0 || m == 255, "mask values are 0 or 255, got {m}");
                        let d = dr.at(x, y) as f64;
                        if d <= 0.0 {
                            assert_eq!(m, 0);
                            continue;
                        }
                        checked += 1;
                        let p = cam_r.unproject(x as f64 + 0.5, y as f64 + 0.5, d);
                        let (u, v, z) = cam_s.project(p);
                        let inside = z > 0.0 && u >= 0.0 && v >= 0.0 && u < 64.0 && v < 48.0;
                        // Half a pixel of slack: the f32 depth moves the point by ~1e-7.
                        let clearly_outside = z <= 0.0
                            || u < -1e-3
                            || v < -1e-3
                            || u > 64.0 + 1e-3
                            || v > 48.0 + 1e-3;
                        if clearly_outside && m == 255 {
                            outside_wrong += 1;
                        }
                        if !inside {
                            continue;
                        }
                        let Some(zs) = smooth_depth_at(&l.depths[s], u, v) else {
                            continue;
                        };
                        let rel = (zs - z) / z;
                        if m == 255 {
                            visible_smooth += 1;
                            agree_visible += usize::from(rel.abs() < 1e-3);
                        } else {
                            occluded_smooth += 1;
                            occluded_behind += usize::from(rel < -1e-3);
                        }
                    }
                }
            }
        }
        assert_eq!(
            outside_wrong, 0,
            "pixels projecting outside a source are marked 0"
        );
        assert!(checked > 6 * 5 * 64 * 48 * 9 / 10, "most pixels have depth");
        assert!(
            zero_depth == 0,
            "the closed room leaves no pixel without depth"
        );
        assert!(
            visible_smooth > 2000 && occluded_smooth > 50,
            "{visible_smooth} {occluded_smooth}"
        );
        let fv = agree_visible as f64 / visible_smooth as f64;
        let fo = occluded_behind as f64 / occluded_smooth as f64;
        // Exact on planes; the rest is the curvature of spheres and cylinders between the four
        // source pixel centres, and masks decided by sub-pixel occluders the depth maps miss.
        assert!(
            fv > 0.99,
            "{layout:?}: visible pixels agreeing with the source depth: {fv}"
        );
        assert!(
            fo > 0.95,
            "{layout:?}: occluded pixels landing behind the source surface: {fo}"
        );
        assert!(
            summary.occlusion.occluded_in_any > 0.02,
            "{:?}",
            summary.occlusion
        );
    }
}

/// The view with the smallest angle to the reference (seen from the scene centre) is ranked above
/// the one with the largest.
#[test]
fn pair_ranks_near_above_far() {
    for (seed, layout) in [(21u64, CameraLayout::Orbit), (22, CameraLayout::Cap)] {
        let tmp = tmpdir();
        let dir = tmp.path().join("scene");
        render_scene(&tiny(8, layout), seed, &dir).unwrap();
        let l = load(&dir, 8);
        let pairs = read_pair(&dir.join("cams/pair.txt")).unwrap();
        let centre = [0.0, 0.0, 0.35];
        let ray = |i: usize| {
            let c = l.cams[i].0.center();
            [c[0] - centre[0], c[1] - centre[1], c[2] - centre[2]]
        };
        for r in 0..8 {
            let others: Vec<(usize, f64)> = (0..8)
                .filter(|&j| j != r)
                .map(|j| (j, angle_deg(ray(r), ray(j))))
                .collect();
            let near = others.iter().min_by(|a, b| a.1.total_cmp(&b.1)).unwrap().0;
            let far = others.iter().max_by(|a, b| a.1.total_cmp(&b.1)).unwrap().0;
            let s = pairs.sources_of(r).unwrap();
            let rank = |j: usize| s.iter().position(|&(k, _)| k == j).unwrap();
            assert!(
                rank(near) < rank(far),
                "{layout:?} ref {r}: near {near} far {far}: {s:?}"
            );
            assert!(s.windows(2).all(|w| w[0].1 >= w[1].1), "scores descend");
            assert!(
                s.iter().all(|&(k, _)| k != r),
                "a view is never its own source"
            );
        }
    }
}

fn files_under(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

/// Two runs with the same seed write byte-identical files; another seed changes the images.
#[test]
fn same_seed_same_bytes() {
    let cfg = SceneConfig {
        views: 4,
        width: 40,
        height: 32,
        ..SceneConfig::default()
    };
    let (a, b, c) = (tmpdir(), tmpdir(), tmpdir());
    render_dataset(&cfg, 2, 5, a.path(), &|_| {}).unwrap();
    render_dataset(&cfg, 2, 5, b.path(), &|_| {}).unwrap();
    render_dataset(&cfg, 2, 6, c.path(), &|_| {}).unwrap();
    let (fa, fb, fc) = (
        files_under(a.path()),
        files_under(b.path()),
        files_under(c.path()),
    );
    assert_eq!(fa.keys().collect::<Vec<_>>(), fb.keys().collect::<Vec<_>>());
    for (k, v) in &fa {
        assert!(
            v == &fb[k],
            "{} differs between two runs with the same seed",
            k.display()
        );
    }
    let img = Path::new("scene_000/blended_images/00000000.jpg");
    assert_ne!(fa[img], fc[img], "another seed gives another image");
}

/// The dataset layout: lists, names, synth.json, per-view files, and a GT cloud whose points lie
/// on the depth maps.
#[test]
fn dataset_layout_and_gt_points() {
    let tmp = tmpdir();
    let cfg = SceneConfig {
        views: 3,
        width: 48,
        height: 32,
        image_format: ImageFormat::Png,
        ..SceneConfig::default()
    };
    let ds = render_dataset(&cfg, 2, 9, tmp.path(), &|_| {}).unwrap();
    let text = |f: &str| std::fs::read_to_string(tmp.path().join(f)).unwrap();
    assert_eq!(text("training_list.txt"), "scene_000\n");
    assert_eq!(text("validation_list.txt"), "scene_001\n");
    let json: serde_json::Value = serde_json::from_str(&text("synth.json")).unwrap();
    assert_eq!(json["seed"], 9);
    assert_eq!(json["config"]["views"], 3);
    assert!(json["scenes"][1]["gt_spacing"].as_f64().unwrap() > 0.0);
    for name in ["scene_000", "scene_001"] {
        let d = tmp.path().join(name);
        for i in 0..3 {
            for f in [
                format!("blended_images/{i:08}.png"),
                format!("cams/{i:08}_cam.txt"),
                format!("rendered_depth_maps/{i:08}.pfm"),
            ] {
                assert!(d.join(&f).is_file(), "{name}/{f}");
            }
            for j in (0..3).filter(|&j| j != i) {
                assert!(d.join(format!("occlusion/{i:08}_{j:08}.png")).is_file());
            }
        }
    }
    // Every GT point projects into some view at its own depth (it was back-projected from one),
    // and carries a unit normal.
    let d = tmp.path().join("scene_000");
    let cloud = read_ply(&d.join("gt/points.ply")).unwrap();
    assert_eq!(cloud.points.len(), ds.scenes[0].gt_points);
    let l = load(&d, 3);
    let normals = cloud.normals.as_ref().unwrap();
    for (p, n) in cloud.points.iter().zip(normals).step_by(7) {
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        assert!((len - 1.0).abs() < 1e-5);
        let p = [p[0] as f64, p[1] as f64, p[2] as f64];
        let on_a_map = (0..3).any(|i| {
            let (u, v, z) = l.cams[i].0.project(p);
            let (x, y) = (u.floor(), v.floor());
            // Back-projected from a pixel centre, so the projection lands on one (f32 rounding aside).
            let centred = (u - x - 0.5).abs() < 1e-2 && (v - y - 0.5).abs() < 1e-2;
            centred
                && x >= 0.0
                && y >= 0.0
                && (x as usize) < 48
                && (y as usize) < 32
                && ((l.depths[i].at(x as usize, y as usize) as f64 - z).abs() < 1e-4 * z)
        });
        assert!(on_a_map, "GT point {p:?} is on no depth map");
    }
    // With one scene both lists name it.
    let one = tmpdir();
    render_dataset(&cfg, 1, 9, one.path(), &|_| {}).unwrap();
    let t1 = std::fs::read_to_string(one.path().join("training_list.txt")).unwrap();
    let v1 = std::fs::read_to_string(one.path().join("validation_list.txt")).unwrap();
    assert_eq!((t1.as_str(), v1.as_str()), ("scene_000\n", "scene_000\n"));
}

/// Bad parameters are errors that say what is wrong, not panics.
#[test]
fn bad_config_is_an_error() {
    let tmp = tmpdir();
    let cfg = SceneConfig {
        views: 1,
        ..SceneConfig::default()
    };
    let e = render_scene(&cfg, 0, tmp.path()).unwrap_err().to_string();
    assert!(e.contains("views = 1"), "{e}");
    let cfg = SceneConfig {
        min_primitives: 5,
        max_primitives: 4,
        ..SceneConfig::default()
    };
    assert!(render_scene(&cfg, 0, tmp.path()).is_err());
}
