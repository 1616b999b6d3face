//! The scene generator: geometric consistency of the written files, occlusion masks against the
//! depth maps, view selection, determinism, and the dataset layout.
use std::path::Path;

use vismvsnet::io::cam::read_cam;
use vismvsnet::io::pair::read_pair;
use vismvsnet::io::pfm::read_pfm_map;
use vismvsnet::io::ply::read_ply;
use vismvsnet::io::Map;
use vismvsnet::linalg::angle_deg;
use vismvsnet::synth::{render_dataset, render_scene, CameraLayout, ImageFormat, SceneConfig};
use vismvsnet::{Camera, DepthRange};

use crate::common::{files_under, run_bin, tmpdir};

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
/// the four surrounding pixel centres, if those four lie on one smooth surface (inverse depths
/// within 2% of each other). Also says whether the 4x4 pixels around `(u, v)` are planar: inverse
/// depth is affine in the pixel coordinates on a plane, so there its second differences vanish
/// (up to f32 rounding) and the interpolation is exact.
fn smooth_depth_at(map: &Map, u: f64, v: f64) -> Option<(f64, bool)> {
    let (fx, fy) = (u - 0.5, v - 0.5);
    let (x0, y0) = (fx.floor(), fy.floor());
    if x0 < 0.0 || y0 < 0.0 || x0 as usize + 1 >= map.width() || y0 as usize + 1 >= map.height() {
        return None;
    }
    let (x0, y0) = (x0 as usize, y0 as usize);
    let inv = |x: usize, y: usize| {
        let d = map[[y, x]] as f64;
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
    let planar = (|| {
        if x0 == 0 || y0 == 0 || x0 + 2 >= map.width() || y0 + 2 >= map.height() {
            return Some(false);
        }
        let tol = 1e-5 * lo;
        for y in y0 - 1..=y0 + 2 {
            for x in x0 - 1..=x0 + 2 {
                let c = inv(x, y)?;
                if x < x0 + 2 && x >= x0 && (inv(x - 1, y)? - 2.0 * c + inv(x + 1, y)?).abs() > tol
                {
                    return Some(false);
                }
                if y < y0 + 2 && y >= y0 && (inv(x, y - 1)? - 2.0 * c + inv(x, y + 1)?).abs() > tol
                {
                    return Some(false);
                }
                if x < x0 + 2
                    && y < y0 + 2
                    && (c - inv(x + 1, y)? - inv(x, y + 1)? + inv(x + 1, y + 1)?).abs() > tol
                {
                    return Some(false);
                }
            }
        }
        Some(true)
    })()
    .unwrap_or(false);
    Some((1.0 / i, planar))
}

/// For non-occluded reference pixels, back-projecting with the written camera and GT depth and
/// projecting into a source lands where the source's GT depth agrees within 0.1% (relative); the
/// occlusion masks say the same as that test: pixels marked occluded land behind the source's
/// surface, pixels marked outside land outside.
#[test]
fn tiny_scene_geometry_and_masks_agree() {
    for (seed, layout) in [
        (11u64, CameraLayout::Orbit),
        (12, CameraLayout::Cap),
        (13, CameraLayout::Forward),
        (14, CameraLayout::Stereo),
    ] {
        let tmp = tmpdir();
        let dir = tmp.path().join("scene");
        let cfg = tiny(6, layout);
        let summary = render_scene(&cfg, seed, &dir).unwrap();
        let l = load(&dir, 6);
        let pairs = read_pair(&dir.join("cams/pair.txt")).unwrap();
        let (mut checked, mut agree_visible, mut visible_smooth) = (0usize, 0usize, 0usize);
        let (mut visible_planar, mut agree_planar) = (0usize, 0usize);
        let (mut occluded_smooth, mut occluded_behind) = (0usize, 0usize);
        let mut outside_wrong = 0usize;
        let mut zero_depth = 0usize;
        for r in 0..6 {
            let sources = pairs.sources_of(r).unwrap();
            assert_eq!(sources.len(), 5, "min(10, N-1) sources");
            let (cam_r, range) = l.cams[r];
            let dr = &l.depths[r];
            // The cam depth line covers the true depths with the 0.9 / 1.1 margins.
            let valid: Vec<f64> = dr.iter().filter(|&&d| d > 0.0).map(|&d| d as f64).collect();
            zero_depth += dr.len() - valid.len();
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
                        let d = dr[[y, x]] as f64;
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
                        let Some((zs, planar)) = smooth_depth_at(&l.depths[s], u, v) else {
                            continue;
                        };
                        let rel = (zs - z) / z;
                        if m == 255 {
                            visible_smooth += 1;
                            agree_visible += usize::from(rel.abs() < 1e-2);
                            if planar {
                                visible_planar += 1;
                                agree_planar += usize::from(rel.abs() < 1e-3);
                            }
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
        let fp = agree_planar as f64 / visible_planar as f64;
        let fv = agree_visible as f64 / visible_smooth as f64;
        let fo = occluded_behind as f64 / occluded_smooth as f64;
        eprintln!(
            "{layout:?}: planar {agree_planar}/{visible_planar}, smooth {agree_visible}/{visible_smooth}, \
             occluded behind {occluded_behind}/{occluded_smooth}"
        );
        // On planar source neighbourhoods the interpolation is exact: 0.1% must hold everywhere
        // but where a sub-pixel occluder (a pole thinner than a pixel) hides between the centres.
        assert!(visible_planar > 1000, "{visible_planar}");
        assert!(
            fp > 0.999,
            "{layout:?}: planar visible pixels within 0.1%: {fp}"
        );
        // Elsewhere the curvature of spheres and cylinders between the four pixel centres adds
        // error (at 64x48 a pixel spans a good part of a thin cylinder).
        assert!(
            fv > 0.99,
            "{layout:?}: smooth visible pixels within 1%: {fv}"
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
                && ((l.depths[i][[y as usize, x as usize]] as f64 - z).abs() < 1e-4 * z)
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

/// The stereo rig: views 2k and 2k+1 share the intrinsics, their optical axes are parallel within
/// the rig's residual (0.15 degrees per axis), the right centre lies along the left image's x axis
/// at a small baseline, and each view lists its partner first in pair.txt.
#[test]
fn stereo_rig_is_nearly_rectified_and_pairs_partners() {
    let tmp = tmpdir();
    let dir = tmp.path().join("scene");
    render_scene(&tiny(7, CameraLayout::Stereo), 31, &dir).unwrap();
    let l = load(&dir, 7);
    let pairs = read_pair(&dir.join("cams/pair.txt")).unwrap();
    for k in 0..3 {
        let (left, right) = (&l.cams[2 * k].0, &l.cams[2 * k + 1].0);
        assert_eq!(left.intrinsic, right.intrinsic);
        let (rl, rr) = (left.rotation(), right.rotation());
        let axis_angle = angle_deg(rl[2], rr[2]);
        assert!(axis_angle < 0.22, "optical axes {axis_angle} degrees apart");
        // The right centre in the left camera's frame: along +x, y and z below 0.5 % of it (the
        // cam files' precision).
        let (cl, cr) = (left.center(), right.center());
        let d = [cr[0] - cl[0], cr[1] - cl[1], cr[2] - cl[2]];
        let local = [0, 1, 2].map(|i| rl[i][0] * d[0] + rl[i][1] * d[1] + rl[i][2] * d[2]);
        assert!(local[0] > 0.0);
        assert!(
            local[1].abs() < 5e-3 * local[0] && local[2].abs() < 5e-3 * local[0],
            "{local:?}"
        );
        // The baseline is 3-8 % of the distance to the scene centre (0, 0, 0.35).
        let dist = (cl[0] * cl[0] + cl[1] * cl[1] + (cl[2] - 0.35) * (cl[2] - 0.35)).sqrt();
        assert!(
            local[0] < 0.09 * dist && local[0] > 0.025 * dist,
            "{local:?} {dist}"
        );
        assert_eq!(pairs.sources_of(2 * k).unwrap()[0].0, 2 * k + 1);
        assert_eq!(pairs.sources_of(2 * k + 1).unwrap()[0].0, 2 * k);
    }
    // The odd last view has no partner: its sources are by score alone.
    let s = pairs.sources_of(6).unwrap();
    assert!(s.windows(2).all(|w| w[0].1 >= w[1].1));
}

/// The forward layout moves along the viewing direction and sees near and far surfaces at once:
/// consecutive centres step mostly along the optical axis, and the depth range of a view spans a
/// ratio of several times.
#[test]
fn forward_layout_moves_ahead_with_deep_views() {
    let mut ratios = Vec::new();
    for seed in [41u64, 42, 43] {
        let tmp = tmpdir();
        let dir = tmp.path().join("scene");
        render_scene(&tiny(6, CameraLayout::Forward), seed, &dir).unwrap();
        let l = load(&dir, 6);
        for i in 0..5 {
            let (a, b) = (&l.cams[i].0, &l.cams[i + 1].0);
            let (ca, cb) = (a.center(), b.center());
            let d = [cb[0] - ca[0], cb[1] - ca[1], cb[2] - ca[2]];
            let z = a.rotation()[2];
            let along = d[0] * z[0] + d[1] * z[1] + d[2] * z[2];
            let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
            assert!(along > 0.5 * len, "view {i}: step {d:?} not ahead of {z:?}");
        }
        for map in &l.depths {
            let valid: Vec<f32> = map.iter().copied().filter(|&d| d > 0.0).collect();
            let (lo, hi) = valid
                .iter()
                .fold((f32::MAX, f32::MIN), |(lo, hi), &d| (lo.min(d), hi.max(d)));
            ratios.push(hi / lo);
        }
    }
    ratios.sort_by(f32::total_cmp);
    let median = ratios[ratios.len() / 2];
    assert!(
        median >= 5.0,
        "median far/near depth ratio {median}: {ratios:?}"
    );
}

/// Photo textures: a folder of photographs the test writes is read, materials draw from it
/// (recorded in gt/scene.json), the scene stays byte-identical for the same seed, and a missing
/// folder is a clear error naming it.
#[test]
fn photo_textures_are_used_and_deterministic() {
    let tmp = tmpdir();
    let photos = tmp.path().join("photos");
    std::fs::create_dir_all(&photos).unwrap();
    for (k, name) in ["a.png", "b.jpg"].iter().enumerate() {
        let img = image::RgbImage::from_fn(32, 24, |x, y| {
            image::Rgb([
                (x * 8) as u8,
                (y * 10 + 40 * k as u32) as u8,
                ((x ^ y) * 7) as u8,
            ])
        });
        img.save(photos.join(name)).unwrap();
    }
    std::fs::write(photos.join("notes.txt"), "not a photo").unwrap();
    let cfg = SceneConfig {
        photo_dir: Some(photos.clone()),
        photo_probability: 1.0,
        ..tiny(3, CameraLayout::Orbit)
    };
    // The same scene name under two parents (the summary records the name).
    let (a, b) = (tmp.path().join("a/scene"), tmp.path().join("b/scene"));
    let summary = render_scene(&cfg, 51, &a).unwrap();
    render_scene(&cfg, 51, &b).unwrap();
    let used: Vec<&str> = summary
        .primitives
        .iter()
        .map(|p| p.material.as_str())
        .filter(|m| m.starts_with("photo:"))
        .collect();
    assert!(!used.is_empty(), "{:?}", summary.primitives);
    assert!(used
        .iter()
        .all(|m| *m == "photo:a.png" || *m == "photo:b.jpg"));
    let (fa, fb) = (files_under(&a), files_under(&b));
    assert!(fa == fb, "same seed and photos, same bytes");
    let json = std::fs::read_to_string(a.join("gt/scene.json")).unwrap();
    assert!(json.contains("photo:"));
    let missing = SceneConfig {
        photo_dir: Some(tmp.path().join("nowhere")),
        ..cfg
    };
    let e = render_scene(&missing, 1, &tmp.path().join("c"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("nowhere"), "{e}");
}

/// `layout_cycle`: scene k of a dataset takes the (k mod n)-th layout.
#[test]
fn layout_cycle_gives_each_scene_its_layout() {
    let tmp = tmpdir();
    let cfg = SceneConfig {
        layout_cycle: vec![CameraLayout::Stereo, CameraLayout::Forward],
        ..tiny(4, CameraLayout::Cap)
    };
    let ds = render_dataset(&cfg, 3, 61, tmp.path(), &|_| {}).unwrap();
    let got: Vec<CameraLayout> = ds.scenes.iter().map(|s| s.layout).collect();
    assert_eq!(
        got,
        [
            CameraLayout::Stereo,
            CameraLayout::Forward,
            CameraLayout::Stereo
        ]
    );
}

#[test]
fn the_binary_refuses_a_non_empty_folder_unless_overwrite() {
    let tmp = tmpdir();
    let out = tmp.path().join("data");
    // An earlier, larger dataset's leftovers, and a file of the user's.
    std::fs::create_dir_all(out.join("scene_007/cams")).unwrap();
    std::fs::write(out.join("notes.txt"), "mine").unwrap();
    let synth = |extra: &[&str]| {
        let run = std::process::Command::new(env!("CARGO_BIN_EXE_vismvs-synth"))
            .arg("--out")
            .arg(&out)
            .args(["--views", "3", "--width", "64", "--height", "48"])
            .args(["--supersampling", "1"])
            .args(extra)
            .output()
            .unwrap();
        (
            run.status.success(),
            String::from_utf8_lossy(&run.stderr).into_owned(),
        )
    };
    let (ok, err) = synth(&[]);
    assert!(!ok, "{err}");
    assert!(
        err.contains("is not empty") && err.contains("--overwrite"),
        "{err}"
    );
    assert!(!out.join("scene_000").exists() && out.join("scene_007").exists());
    let (ok, err) = synth(&["--overwrite"]);
    assert!(ok, "{err}");
    assert!(out.join("scene_000/cams/pair.txt").is_file());
    assert!(!out.join("scene_007").exists(), "stale scene left");
    assert_eq!(
        std::fs::read_to_string(out.join("notes.txt")).unwrap(),
        "mine"
    );
}

/// `vismvs-synth --config` reads the `synth:` section (paths relative to the file): the same
/// dataset, byte for byte, as the same settings given as flags; a flag replaces a field.
#[test]
fn the_synth_section_of_a_config_is_the_flags() {
    let tmp = tmpdir();
    let synth = |args: &[&dyn AsRef<std::ffi::OsStr>]| {
        let (code, err) = run_bin(env!("CARGO_BIN_EXE_vismvs-synth"), args);
        assert_eq!(code, Some(0), "{err}");
    };
    let by_flags = tmp.path().join("flags");
    let flags = "--views 3 --width 64 --height 48 --supersampling 1 --seed 9 --layout cap,stereo --image-format png";
    let mut args: Vec<&dyn AsRef<std::ffi::OsStr>> = vec![&"--out", &by_flags];
    let words: Vec<&str> = flags.split(' ').collect();
    args.extend(words.iter().map(|w| w as &dyn AsRef<std::ffi::OsStr>));
    synth(&args);
    let yaml = tmp.path().join("cfg/synth.yaml");
    std::fs::create_dir_all(yaml.parent().unwrap()).unwrap();
    std::fs::write(
        &yaml,
        "synth:\n  out: ../config\n  views: 3\n  width: 64\n  height: 48\n  supersampling: 1\n  \
         seed: 9\n  layout: [cap, stereo]\n  image_format: png\n  noise: 7\n",
    )
    .unwrap();
    // --noise 2 (the default) replaces the file's 7.
    synth(&[&"--config", &yaml, &"--noise", &"2"]);
    let by_config = tmp.path().join("config");
    // Every file but synth.json (it records the seconds each step took).
    let files = |d: &std::path::Path| {
        let mut f = files_under(d);
        assert!(f.remove(std::path::Path::new("synth.json")).is_some());
        f
    };
    let a = files(&by_flags);
    assert!(a.len() > 10, "{:?}", a.keys());
    assert!(a == files(&by_config), "the datasets differ");
}
