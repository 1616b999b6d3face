//! `vismvs-fuse --mode official` (src/fusion/official.rs): parity with a PyTorch
//! re-implementation of the official fusion.py (tests/parity/fusion_official_ref.py), and the
//! differences from the default fusion that docs/fusion.md lists, each on a scene where it shows.
use std::path::Path;
use std::process::Command;

use rand::{Rng, SeedableRng};
use vismvsnet::camera::{Camera, DepthRange};
use vismvsnet::fusion::{fuse, fuse_official, FusionConfig, ViewFiles};
use vismvsnet::io::pair::{PairEntry, PairList};
use vismvsnet::io::{cam, image as vimage, pair, pfm, ply, Map, OutputNames};
use vismvsnet::synth::{render_scene, SceneConfig};

use crate::common::{python, root, tmpdir};
use crate::fusion::infer_layout;

/// 12 views of 64x48 on a spherical cap, every other view listed as a source (11 each).
fn parity_scene(dir: &Path) {
    let cfg = SceneConfig {
        views: 12,
        layout: vismvsnet::synth::CameraLayout::Cap,
        width: 64,
        height: 48,
        supersampling: 1,
        max_sources: 11,
        pair_samples_per_view: 256,
        ..SceneConfig::default()
    };
    render_scene(&cfg, 11, dir).expect("render the synthetic scene");
}

/// The official fusion against the PyTorch reference on a scene with every quirk in play: two
/// noisy views, a hole in each view's stage-2 probabilities (the photometric filter), view 0
/// listing itself as its first source, view 5 with 8 sources (left out by `min_views`) and so
/// missing from the source lists of the others. Point counts, coordinates and colours must
/// agree to 1e-4 (they are the same libtorch operations), normals up to kNN ties.
#[test]
fn official_mode_matches_the_pytorch_reference() {
    let dir = tmpdir();
    let scene = dir.path().join("scene");
    parity_scene(&scene);
    let data = dir.path().join("infer");
    infer_layout(&scene, &data, &[3, 8], 0.02);
    let mut pairs = pair::read_pair(&scene.join("cams/pair.txt")).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let names = OutputNames::new(&data, 3);
    for e in &pairs.entries {
        // Stage 2 below its 0.7 in a random disc of radius 8 px, above it elsewhere.
        let f = ViewFiles::new(&names, e.ref_id);
        let d = pfm::read_pfm_map(&f.depth).unwrap();
        let (w, h) = (d.width(), d.height());
        let (cx, cy) = (
            rng.random_range(0.0..w as f64),
            rng.random_range(0.0..h as f64),
        );
        let p: Vec<f32> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64 - cx, (i / w) as f64 - cy);
                if x * x + y * y < 64.0 {
                    0.5
                } else {
                    rng.random_range(0.75..1.0)
                }
            })
            .collect();
        pfm::write_pfm_map(&f.probs[1], &Map::from_vec(w, h, p)).unwrap();
    }
    let first = pairs.entries[0].ref_id;
    pairs.entries[0].sources.insert(0, (first, 1.0));
    pairs.entries[5].sources.truncate(8);
    let pair_file = dir.path().join("pair.txt");
    pair::write_pair(&pair_file, &pairs).unwrap();
    // The colours for the reference: the decoded JPEGs as raw RGB.
    let rgb = dir.path().join("rgb");
    std::fs::create_dir_all(&rgb).unwrap();
    for e in &pairs.entries {
        let img = vimage::read_rgb(&ViewFiles::new(&names, e.ref_id).image).unwrap();
        std::fs::write(rgb.join(format!("{:08}.rgb", e.ref_id)), img.as_raw()).unwrap();
    }

    let t0 = std::time::Instant::now();
    let ours = fuse_official(&data, &pairs, &FusionConfig::default()).unwrap();
    let rust_s = t0.elapsed().as_secs_f64();
    eprintln!(
        "official mode: {} points in {rust_s:.2} s",
        ours.cloud.points.len()
    );
    assert_eq!(ours.summary.skipped.len(), 1, "{:?}", ours.summary.skipped);
    assert_eq!(ours.summary.skipped[0].0, pairs.entries[5].ref_id);
    assert!(ours.summary.skipped[0]
        .1
        .contains("fewer than --sources 10"));
    assert!(
        ours.summary
            .warnings
            .iter()
            .any(|w| w.contains("sources 5 are not fused")),
        "{:?}",
        ours.summary.warnings
    );

    let reference = dir.path().join("reference.ply");
    let out = Command::new(python())
        .arg(root().join("tests/parity/fusion_official_ref.py"))
        .arg("--data")
        .arg(&data)
        .arg("--pair")
        .arg(&pair_file)
        .arg("--rgb")
        .arg(&rgb)
        .arg("--out")
        .arg(&reference)
        .output()
        .expect("run tests/parity/fusion_official_ref.py with .venv/bin/python");
    assert!(
        out.status.success(),
        "fusion_official_ref.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    eprintln!("reference: {:.2} s", t0.elapsed().as_secs_f64() - rust_s);
    let theirs = ply::read_ply(&reference).unwrap();

    let (a, b) = (&ours.cloud, &theirs);
    assert_eq!(a.points.len(), b.points.len(), "point counts");
    assert!(a.points.len() > 2000, "{} points", a.points.len());
    let max_diff = |x: &[[f32; 3]], y: &[[f32; 3]]| -> f64 {
        x.iter()
            .zip(y)
            .flat_map(|(p, q)| (0..3).map(move |k| (p[k] as f64 - q[k] as f64).abs()))
            .fold(0.0, f64::max)
    };
    let point_diff = max_diff(&a.points, &b.points);
    let (na, nb) = (a.normals.as_ref().unwrap(), b.normals.as_ref().unwrap());
    let normal_diffs: Vec<f64> = na
        .iter()
        .zip(nb)
        .map(|(p, q)| max_diff(&[*p], &[*q]))
        .collect();
    let normal_max = normal_diffs.iter().cloned().fold(0.0, f64::max);
    let normal_off = normal_diffs.iter().filter(|&&d| d > 1e-4).count();
    let colours_equal = a.colors == b.colors;
    let per_view: Vec<usize> = ours.summary.views.iter().map(|v| v.points).collect();
    eprintln!(
        "official mode vs PyTorch reference: {} points (per view {per_view:?}), max |dp| {point_diff:.2e}, \
         max |dn| {normal_max:.2e} ({normal_off} normals off by more than 1e-4), colours equal: {colours_equal}; \
         Rust {rust_s:.2} s",
        a.points.len()
    );
    assert!(point_diff <= 1e-4, "max point difference {point_diff}");
    assert!(colours_equal, "colours differ");
    // Neighbour sets can differ where the 30th and 31st neighbours tie in float64.
    assert!(
        normal_off * 1000 <= a.points.len(),
        "{normal_off} normals differ by more than 1e-4"
    );
    // View 0 counts itself: official with its self entry keeps more of view 0 than without it.
    let mut no_self = pairs.clone();
    no_self.entries[0].sources.remove(0);
    let without = fuse_official(&data, &no_self, &FusionConfig::default()).unwrap();
    let v0 = |s: &vismvsnet::fusion::FusionSummary| s.views[0].points;
    eprintln!(
        "view 0 with itself as a source: {} points, without: {}",
        v0(&ours.summary),
        v0(&without.summary)
    );
    assert!(v0(&ours.summary) > v0(&without.summary));
    // Ours excludes the self entry: the same cloud either way.
    let cfg = FusionConfig::default();
    assert_eq!(
        fuse(&data, &pairs, &cfg).unwrap().cloud,
        fuse(&data, &no_self, &cfg).unwrap().cloud
    );
}

/// A camera with centre `centre`, world-to-camera rotation `rotation`, focal length `f` and the
/// principal point at the centre of a `w`x`h` image.
fn camera(w: usize, h: usize, f: f64, rotation: [[f64; 3]; 3], centre: [f64; 3]) -> Camera {
    let r = rotation;
    let t: Vec<f64> = (0..3)
        .map(|i| -(0..3).map(|j| r[i][j] * centre[j]).sum::<f64>())
        .collect();
    Camera::from_rt(
        r,
        [t[0], t[1], t[2]],
        [
            [f, 0.0, w as f64 / 2.0],
            [0.0, f, h as f64 / 2.0],
            [0.0, 0.0, 1.0],
        ],
    )
}

/// Writes one view of the inference layout: camera, a constant depth map, probability maps of 1
/// and a grey image.
fn write_view(data: &Path, id: usize, cam: &Camera, w: usize, h: usize, depth: f32) {
    let f = ViewFiles::new(&OutputNames::new(data, 3), id);
    cam::write_cam(&f.camera, cam, &DepthRange::new(0.5, 0.01, 192.0, 2.4)).unwrap();
    pfm::write_pfm_map(&f.depth, &Map::filled(w, h, depth)).unwrap();
    for p in &f.probs {
        pfm::write_pfm_map(p, &Map::filled(w, h, 1.0)).unwrap();
    }
    let img = image::RgbImage::from_pixel(w as u32, h as u32, image::Rgb([90, 120, 150]));
    vimage::write_rgb(&f.image, &img).unwrap();
}

/// A point behind a source camera: the official script divides by `z + 1e-9`, so the point
/// projects to the mirrored pixel and is compared there. Here the source camera sits 0.001 in
/// front of a plane, looking away from it at a second plane 0.001 further: the reference's
/// centre pixel mirrors onto a source point 0.002 from it (0.2 % in depth, on the same pixel), so
/// the official fusion counts the source as agreeing and keeps that pixel; ours rejects the
/// point behind the camera and keeps nothing of the reference. A third view, a copy of the
/// source, keeps the source's depths through the passes (in both modes).
#[test]
fn a_point_behind_the_source_counts_in_official_mode_only() {
    let dir = tmpdir();
    let data = dir.path().join("infer");
    std::fs::create_dir_all(&data).unwrap();
    let size = 33;
    let eps = 0.001;
    let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let turned = [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]];
    let reference = camera(size, size, 32.0, identity, [0.0; 3]);
    write_view(&data, 0, &reference, size, size, 1.0);
    let source = camera(size, size, 0.02, turned, [0.0, 0.0, 1.0 - eps]);
    write_view(&data, 1, &source, size, size, eps as f32);
    write_view(&data, 2, &source, size, size, eps as f32);
    let entry = |ref_id: usize, src: usize| PairEntry {
        ref_id,
        sources: vec![(src, 1.0)],
    };
    let pairs = PairList {
        entries: vec![entry(0, 1), entry(1, 2), entry(2, 1)],
    };
    let cfg = FusionConfig {
        sources: 1,
        min_consistent: 1,
        ..FusionConfig::default()
    };
    let official = fuse_official(&data, &pairs, &cfg).unwrap();
    let ours = fuse(&data, &pairs, &cfg).unwrap();
    let points = |s: &vismvsnet::fusion::FusionSummary| -> Vec<usize> {
        s.views.iter().map(|v| v.points).collect()
    };
    eprintln!(
        "behind the source camera: points per view official {:?} (view 0: {:?}), ours {:?}",
        points(&official.summary),
        official.cloud.points.first(),
        points(&ours.summary)
    );
    assert_eq!(points(&official.summary), vec![1, size * size, size * size]);
    assert_eq!(points(&ours.summary), vec![0, size * size, size * size]);
    // The centre pixel's ray, at the median of 1 and 0.998 (then their mean, 0.998).
    let p = official.cloud.points[0];
    assert!(p[0].abs() < 1e-6 && p[1].abs() < 1e-6, "{p:?}");
    assert!((p[2] as f64 - (1.0 - 2.0 * eps)).abs() < 1e-5, "{p:?}");
}

/// Where the two rules coincide they give the same points: a fronto-parallel plane seen by five
/// cameras shifted sideways by whole pixels of disparity. The re-projected coordinates are an
/// affine function of the source pixel and every projection lands on a pixel centre, so the
/// official bilinear sample is exact and its masks are 0 or 1, as ours; both medians pick the
/// same value and PCA normals of a plane are the plane's. The masks agree after the first pass;
/// afterwards the sources have holes (the columns no source sees), and the official sample of a
/// pixel next to one blends in, with a weight of float32 rounding (~1e-6), the hole's
/// re-projected coordinates, which are those of the source camera centre, here at infinity: the
/// official fusion loses one column per view that ours keeps (the documented blending across
/// holes), and every other point is the same. The binary runs the official mode too and refuses
/// `--voxel` with it.
#[test]
fn where_the_rules_coincide_both_modes_give_the_same_points() {
    let dir = tmpdir();
    let data = dir.path().join("infer");
    std::fs::create_dir_all(&data).unwrap();
    let (w, h) = (40usize, 30usize);
    let identity = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let ids: Vec<usize> = (0..5).collect();
    for &i in &ids {
        // 0.1 apart at depth 2 with f = 20: one pixel of disparity per step.
        let c = camera(w, h, 20.0, identity, [0.1 * i as f64 - 0.2, 0.0, 0.0]);
        write_view(&data, i, &c, w, h, 2.0);
    }
    let pairs = PairList {
        entries: ids
            .iter()
            .map(|&i| PairEntry {
                ref_id: i,
                sources: ids.iter().filter(|&&s| s != i).map(|&s| (s, 1.0)).collect(),
            })
            .collect(),
    };
    let masks_official = dir.path().join("masks_official");
    let masks_ours = dir.path().join("masks_ours");
    let cfg = |masks: &Path| FusionConfig {
        sources: 4,
        min_consistent: 2,
        masks_dir: Some(masks.to_path_buf()),
        ..FusionConfig::default()
    };
    let official = fuse_official(&data, &pairs, &cfg(&masks_official)).unwrap();
    let ours = fuse(&data, &pairs, &cfg(&masks_ours)).unwrap();
    let (a, b) = (&official.cloud, &ours.cloud);
    // Walk both clouds view by view through the final masks (points are in pair-list order,
    // row by row): the pixels official keeps, ours keeps too, with the same point and normal.
    let (mut ia, mut ib, mut only_ours, mut dp, mut dn) = (0usize, 0usize, 0usize, 0f64, 0f64);
    let diff = |p: &[f32; 3], q: &[f32; 3]| -> f64 {
        (0..3)
            .map(|k| (p[k] as f64 - q[k] as f64).abs())
            .fold(0.0, f64::max)
    };
    let (na, nb) = (a.normals.as_ref().unwrap(), b.normals.as_ref().unwrap());
    for &i in &ids {
        let mask = |dir: &Path, what: &str| {
            image::open(dir.join(format!("{i:08}_{what}.png")))
                .unwrap()
                .to_luma8()
        };
        for what in ["photo", "geo"] {
            assert!(
                mask(&masks_official, what) == mask(&masks_ours, what),
                "view {i}: the {what} masks differ"
            );
        }
        let (fa, fb) = (mask(&masks_official, "final"), mask(&masks_ours, "final"));
        let mut lost_columns = std::collections::BTreeSet::new();
        for (pa, (x, _, pb)) in fa.pixels().zip(fb.enumerate_pixels()) {
            match (pa.0[0] > 0, pb.0[0] > 0) {
                (true, true) => {
                    dp = dp.max(diff(&a.points[ia], &b.points[ib]));
                    dn = dn.max(diff(&na[ia], &nb[ib]));
                    ia += 1;
                    ib += 1;
                }
                (false, true) => {
                    only_ours += 1;
                    lost_columns.insert(x);
                    ib += 1;
                }
                (true, false) => panic!("view {i}: a pixel kept by official only"),
                (false, false) => {}
            }
        }
        assert!(lost_columns.len() <= 1, "view {i}: {lost_columns:?}");
    }
    assert_eq!((ia, ib), (a.points.len(), b.points.len()));
    eprintln!(
        "shifted plane: official {} points, ours {} ({only_ours} only in ours, next to a source's \
         hole); common points max |dp| {dp:.2e}, max |dn| {dn:.2e}",
        a.points.len(),
        b.points.len()
    );
    assert!(a.points.len() > 3000, "{}", a.points.len());
    assert!(only_ours <= 3 * h, "{only_ours}");
    assert!(dp < 1e-5 && dn < 1e-5, "{dp} {dn}");

    // The binary: `--mode official` writes the same cloud; `--voxel` is refused with it.
    let pair_file = dir.path().join("pair.txt");
    pair::write_pair(&pair_file, &pairs).unwrap();
    let out = dir.path().join("official.ply");
    let run = |extra: &[&str]| {
        Command::new(env!("CARGO_BIN_EXE_vismvs-fuse"))
            .arg("--data")
            .arg(&data)
            .arg("--pair")
            .arg(&pair_file)
            .arg("--out")
            .arg(&out)
            .args([
                "--sources",
                "4",
                "--min-consistent",
                "2",
                "--mode",
                "official",
            ])
            .args(extra)
            .output()
            .unwrap()
    };
    let ok = run(&[]);
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    assert_eq!(&ply::read_ply(&out).unwrap(), a);
    let refused = run(&["--voxel", "0.1"]);
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success());
    assert!(
        stderr.contains("--voxel") && stderr.contains("official"),
        "{stderr}"
    );
}

/// `load_pair(min_views)`: on the 10-view scene every view has 9 sources, so the official
/// fusion with its 10 sources fuses nothing (an error that says why), while ours fuses them all;
/// with `--sources 9` both run.
#[test]
fn views_with_fewer_sources_are_left_out_in_official_mode() {
    let dir = tmpdir();
    let scene = dir.path().join("scene");
    let cfg = SceneConfig {
        views: 10,
        layout: vismvsnet::synth::CameraLayout::Cap,
        width: 80,
        height: 64,
        supersampling: 1,
        max_sources: 9,
        pair_samples_per_view: 256,
        ..SceneConfig::default()
    };
    render_scene(&cfg, 3, &scene).unwrap();
    let data = dir.path().join("infer");
    infer_layout(&scene, &data, &[], 0.0);
    let pairs = pair::read_pair(&scene.join("cams/pair.txt")).unwrap();
    let err = fuse_official(&data, &pairs, &FusionConfig::default())
        .err()
        .expect("no view has 10 sources");
    let msg = format!("{err}");
    assert!(
        msg.contains("no view could be loaded") && msg.contains("fewer than --sources 10"),
        "{msg}"
    );
    let ours = fuse(&data, &pairs, &FusionConfig::default()).unwrap();
    assert_eq!(ours.summary.views.len(), 10);
    let nine = FusionConfig {
        sources: 9,
        ..FusionConfig::default()
    };
    let official = fuse_official(&data, &pairs, &nine).unwrap();
    assert_eq!(official.summary.views.len(), 10);
    assert!(official.summary.skipped.is_empty());
    eprintln!(
        "10-view scene, 9 sources: official {} points, ours {} points",
        official.cloud.points.len(),
        fuse(&data, &pairs, &nine).unwrap().cloud.points.len()
    );
}
