//! Fusion of synthetic scenes' exact depth maps (known geometry), with noise, and of bad input.
use std::path::Path;

use rand::{Rng, SeedableRng};
use vismvsnet::fusion::{fuse, fuse_to_ply, FusionConfig, ViewFiles};
use vismvsnet::io::{cam, pair, pfm, ply, Map, OutputNames};
use vismvsnet::metrics::{point_metrics, PointMetricsConfig};
use vismvsnet::synth::{render_scene, SceneConfig};

use crate::common::{run_bin, tmpdir};

/// A small scene: 10 views of 160x128 on a spherical cap (DTU-like), all sources listed.
fn small_scene(dir: &Path, seed: u64) -> vismvsnet::synth::SceneSummary {
    let cfg = SceneConfig {
        views: 10,
        layout: vismvsnet::synth::CameraLayout::Cap,
        width: 160,
        height: 128,
        supersampling: 1,
        max_sources: 9,
        pair_samples_per_view: 256,
        ..SceneConfig::default()
    };
    render_scene(&cfg, seed, dir).expect("render the synthetic scene")
}

/// Writes the inference layout (the official `test.py`) into `out` from the scene's ground truth:
/// depth = GT, every probability map = 1, cams and images copied. Views in `noisy` get their depth
/// multiplied by `1 + N(0, sigma)` per pixel.
pub(crate) fn infer_layout(scene: &Path, out: &Path, noisy: &[usize], sigma: f64) -> usize {
    std::fs::create_dir_all(out).unwrap();
    let pairs = pair::read_pair(&scene.join("cams/pair.txt")).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for e in &pairs.entries {
        let i = e.ref_id;
        let f = ViewFiles::new(&OutputNames::new(out, 3), i);
        let mut depth =
            pfm::read_pfm_map(&scene.join(format!("rendered_depth_maps/{i:08}.pfm"))).unwrap();
        if noisy.contains(&i) {
            for d in depth.as_slice_mut().iter_mut().filter(|d| **d > 0.0) {
                // Box-Muller: a standard normal from two uniforms.
                let (u1, u2): (f64, f64) = (rng.random_range(1e-12..1.0), rng.random());
                let n = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
                *d = (*d as f64 * (1.0 + sigma * n)).max(1e-3) as f32;
            }
        }
        for p in &f.probs {
            pfm::write_pfm_map(p, &Map::filled(depth.width(), depth.height(), 1.0)).unwrap();
        }
        pfm::write_pfm_map(&f.depth, &depth).unwrap();
        std::fs::copy(scene.join(format!("cams/{i:08}_cam.txt")), &f.camera).unwrap();
        std::fs::copy(scene.join(format!("blended_images/{i:08}.jpg")), &f.image).unwrap();
    }
    pairs.entries.len()
}

/// The mean base depth interval of the scene's views.
fn mean_interval(scene: &Path, views: usize) -> f64 {
    (0..views)
        .map(|i| {
            cam::read_cam(&scene.join(format!("cams/{i:08}_cam.txt")))
                .unwrap()
                .1
                .interval
        })
        .sum::<f64>()
        / views as f64
}

fn score(cloud: &ply::PointCloud, scene: &Path, tau: f64) -> vismvsnet::metrics::PointMetrics {
    let gt = ply::read_ply(&scene.join("gt/points.ply")).unwrap();
    score_against(cloud, &gt.points, tau)
}

fn score_against(
    cloud: &ply::PointCloud,
    gt: &[[f32; 3]],
    tau: f64,
) -> vismvsnet::metrics::PointMetrics {
    let cfg = PointMetricsConfig {
        tau,
        thin: None,
        max_dist: None,
    };
    point_metrics(&cloud.points, gt, &cfg).unwrap().0
}

/// The GT points seen by at least `min_views` views: projected into a view, the point lies within
/// 1 % of the GT depth at its pixel. Fusion needs the reference plus `min_consistent` sources,
/// so points seen by fewer views cannot come back whatever the filter does.
fn gt_seen_by(scene: &Path, views: usize, min_views: usize) -> Vec<[f32; 3]> {
    let gt = ply::read_ply(&scene.join("gt/points.ply")).unwrap();
    let mut seen = vec![0usize; gt.points.len()];
    for i in 0..views {
        let (c, _) = cam::read_cam(&scene.join(format!("cams/{i:08}_cam.txt"))).unwrap();
        let d = pfm::read_pfm_map(&scene.join(format!("rendered_depth_maps/{i:08}.pfm"))).unwrap();
        for (k, p) in gt.points.iter().enumerate() {
            let (u, v, z) = c.project([p[0] as f64, p[1] as f64, p[2] as f64]);
            if z > 0.0 && u >= 0.0 && v >= 0.0 {
                if let Some(&dz) = d.get([v as usize, u as usize]) {
                    if (dz as f64 - z).abs() < 0.01 * z {
                        seen[k] += 1;
                    }
                }
            }
        }
    }
    gt.points
        .iter()
        .zip(&seen)
        .filter(|(_, &n)| n >= min_views)
        .map(|(p, _)| *p)
        .collect()
}

/// Exact depth maps fuse into a cloud that lies on the GT surface and covers it.
#[test]
fn exact_depth_fuses_to_gt() {
    let dir = tmpdir();
    let scene = dir.path().join("scene");
    let s = small_scene(&scene, 3);
    let data = dir.path().join("infer");
    let n = infer_layout(&scene, &data, &[], 0.0);
    let pairs = pair::read_pair(&scene.join("cams/pair.txt")).unwrap();
    let masks = dir.path().join("masks");
    let cfg = FusionConfig {
        masks_dir: Some(masks.clone()),
        ..FusionConfig::default()
    };
    let fused = fuse(&data, &pairs, &cfg).unwrap();
    assert_eq!(fused.summary.views.len(), n);
    assert!(fused.summary.skipped.is_empty());
    let tau = 3.0 * mean_interval(&scene, n);
    let m = score(&fused.cloud, &scene, tau);
    let reachable = gt_seen_by(&scene, n, cfg.min_consistent + 1);
    let r = score_against(&fused.cloud, &reachable, tau);
    eprintln!(
        "exact GT fusion: {} points; against gt/points.ply ({} points, spacing {:.4}): precision {:.4} \
         recall {:.4} at tau {tau:.4} (3 intervals), accuracy {:.5}; recall of the {} GT points seen by >= 4 views {:.4}",
        fused.cloud.points.len(), m.gt_points, s.gt_spacing, m.precision, m.recall, m.accuracy, reachable.len(), r.recall
    );
    assert!(m.precision >= 0.99, "precision {}", m.precision);
    assert!(r.recall >= 0.9, "recall {}", r.recall);
    // A surface seen by 2 views is enough with --min-consistent 1: recall of the whole GT.
    let loose = FusionConfig {
        min_consistent: 1,
        ..FusionConfig::default()
    };
    let m1 = score(&fuse(&data, &pairs, &loose).unwrap().cloud, &scene, tau);
    eprintln!(
        "with --min-consistent 1: precision {:.4} recall {:.4}",
        m1.precision, m1.recall
    );
    assert!(m1.precision >= 0.99 && m1.recall >= 0.9, "{m1:?}");
    // Normals face their camera and have unit length; colours are there.
    let normals = fused.cloud.normals.as_ref().unwrap();
    assert!(normals
        .iter()
        .all(|n| ((n[0] * n[0] + n[1] * n[1] + n[2] * n[2]) - 1.0).abs() < 1e-3));
    assert_eq!(
        fused.cloud.colors.as_ref().unwrap().len(),
        fused.cloud.points.len()
    );
    for what in ["photo", "geo", "final"] {
        let img = image::open(masks.join(format!("{:08}_{what}.png", 0))).unwrap();
        assert_eq!((img.width(), img.height()), (160, 128));
    }
    // The PLY round trip keeps every point.
    let out = dir.path().join("cloud.ply");
    ply::write_ply(&out, &fused.cloud).unwrap();
    assert_eq!(
        ply::read_ply(&out).unwrap().points.len(),
        fused.cloud.points.len()
    );
    // Voxel down-sampling thins the cloud but keeps it on the surface.
    let voxel = FusionConfig {
        voxel: Some(tau),
        ..FusionConfig::default()
    };
    let thinned = fuse(&data, &pairs, &voxel).unwrap();
    assert!(thinned.cloud.points.len() < fused.cloud.points.len() / 2);
    assert!(score(&thinned.cloud, &scene, tau).precision >= 0.99);
}

/// Half of the views with 5 % depth noise: the geometric filter drops most of their pixels and
/// precision stays high.
#[test]
fn noisy_views_are_filtered() {
    let dir = tmpdir();
    let scene = dir.path().join("scene");
    small_scene(&scene, 3);
    let data = dir.path().join("infer");
    let noisy: Vec<usize> = (0..10).filter(|i| i % 2 == 1).collect();
    let n = infer_layout(&scene, &data, &noisy, 0.05);
    let pairs = pair::read_pair(&scene.join("cams/pair.txt")).unwrap();
    let fused = fuse(&data, &pairs, &FusionConfig::default()).unwrap();
    let tau = 3.0 * mean_interval(&scene, n);
    let m = score(&fused.cloud, &scene, tau);
    let kept = |odd: bool| -> f64 {
        let v: Vec<_> = fused
            .summary
            .views
            .iter()
            .filter(|v| (v.view % 2 == 1) == odd)
            .collect();
        v.iter().map(|v| v.points).sum::<usize>() as f64
            / v.iter().map(|v| v.pixels).sum::<usize>() as f64
    };
    eprintln!(
        "half the views with 5% noise: {} points, precision {:.4} recall {:.4}; kept share: clean views {:.3}, noisy views {:.3}",
        fused.cloud.points.len(), m.precision, m.recall, kept(false), kept(true)
    );
    assert!(m.precision >= 0.97, "precision {}", m.precision);
    assert!(kept(true) < 0.5 * kept(false));
    // Without the geometric filter (0 consistent sources needed) the noise goes through.
    let loose = FusionConfig {
        min_consistent: 0,
        ..FusionConfig::default()
    };
    let raw = fuse(&data, &pairs, &loose).unwrap();
    let m_raw = score(&raw.cloud, &scene, tau);
    eprintln!(
        "same input without the geometric filter: precision {:.4}",
        m_raw.precision
    );
    assert!(m_raw.precision < m.precision);
}

/// A prob map of the wrong size and a missing view fail with their reason, the others are fused;
/// an all-zero probability gives an empty, valid cloud; a folder with nothing usable is an error.
/// The binary says so on stderr, one plain line per view when stderr is not a terminal.
#[test]
fn bad_input_is_reported() {
    let dir = tmpdir();
    let scene = dir.path().join("scene");
    small_scene(&scene, 5);
    let data = dir.path().join("infer");
    infer_layout(&scene, &data, &[], 0.0);
    let pairs = pair::read_pair(&scene.join("cams/pair.txt")).unwrap();
    let f2 = ViewFiles::new(&OutputNames::new(&data, 3), 2);
    pfm::write_pfm_map(&f2.probs[1], &Map::filled(80, 64, 1.0)).unwrap();
    std::fs::remove_file(ViewFiles::new(&OutputNames::new(&data, 3), 4).depth).unwrap();
    std::fs::remove_file(ViewFiles::new(&OutputNames::new(&data, 3), 6).image).unwrap();
    let fused = fuse(&data, &pairs, &FusionConfig::default()).unwrap();
    let failed: Vec<usize> = fused.summary.failed.iter().map(|s| s.0).collect();
    assert_eq!(failed, vec![2, 4]);
    assert!(fused.summary.skipped.is_empty());
    let why2 = &fused.summary.failed[0].1;
    assert!(
        why2.contains("00000002_flow2_prob.pfm") && why2.contains("80x64"),
        "{why2}"
    );
    assert!(fused.summary.failed[1].1.contains("00000004_flow3.pfm"));
    assert!(fused
        .summary
        .warnings
        .iter()
        .any(|w| w.contains("view 6") && w.contains("grey")));
    assert!(!fused.cloud.points.is_empty());

    // The binary, stderr a pipe: a line per view (done or FAILED with the file), a line per
    // pass, the cloud of the readable views written, exit status 1 (some views failed).
    let out = dir.path().join("partial.ply");
    let pair = scene.join("cams/pair.txt");
    let fuse_into = |out: &Path| {
        run_bin(
            env!("CARGO_BIN_EXE_vismvs-fuse"),
            &[&"--depth", &data, &"--pair", &pair, &"--out", &out],
        )
    };
    let (code, stderr) = fuse_into(&out);
    assert_eq!(code, Some(1), "{stderr}");
    assert_eq!(
        ply::read_ply(&out).unwrap().points.len(),
        fused.cloud.points.len()
    );
    let done: Vec<&str> = stderr
        .lines()
        .filter(|l| l.starts_with("view ") && l.contains(" done: "))
        .collect();
    assert_eq!(done.len(), pairs.entries.len() - 2, "{stderr}");
    assert!(
        done[0].contains("points")
            && done[0].ends_with(&format!("[1/{}]", pairs.entries.len() - 2))
    );
    for (id, file) in [(2, "00000002_flow2_prob.pfm"), (4, "00000004_flow3.pfm")] {
        assert!(
            stderr
                .lines()
                .any(|l| l.starts_with(&format!("view {id:08} FAILED:")) && l.contains(file)),
            "{stderr}"
        );
    }
    for pass in vismvsnet::fusion::PASS_STEPS {
        assert!(stderr.contains(&format!("{pass} done in")), "{stderr}");
    }
    assert!(stderr.contains("2 view(s) could not be read"), "{stderr}");

    // Nothing passes the photometric filter: an empty cloud, reported, written as a valid PLY.
    for e in &pairs.entries {
        let f = ViewFiles::new(&OutputNames::new(&data, 3), e.ref_id);
        if f.depth.exists() {
            pfm::write_pfm_map(&f.probs[2], &Map::filled(160, 128, 0.5)).unwrap();
        }
    }
    let empty = fuse(&data, &pairs, &FusionConfig::default()).unwrap();
    assert!(empty.cloud.points.is_empty());
    assert!(empty.summary.warnings.iter().any(|w| w.contains("empty")));
    let out = dir.path().join("empty.ply");
    ply::write_ply(&out, &empty.cloud).unwrap();
    assert!(ply::read_ply(&out).unwrap().points.is_empty());

    // The binary reports it; the two broken views still fail.
    let (code, stderr) = fuse_into(&out);
    assert_eq!(code, Some(1), "{stderr}");
    assert!(stderr.contains("empty"), "{stderr}");

    // No view at all: an error naming the folder, no panic.
    let nothing = dir.path().join("nothing");
    std::fs::create_dir_all(&nothing).unwrap();
    let err = fuse(&nothing, &pairs, &FusionConfig::default())
        .err()
        .unwrap();
    assert!(
        format!("{err}").contains("not an inference output folder")
            && format!("{err}").contains("nothing"),
        "{err}"
    );
}

/// The streamed fusion (`fuse_to_ply`, what `vismvs-fuse` runs) writes the bytes that writing
/// the in-memory cloud of `fuse` gives, with the same summary, for noisy views (points from some
/// views only), with one view's image missing (grey points and its warning) and with voxels (the
/// in-memory path); its scratch files are gone afterwards.
#[test]
fn streamed_fusion_writes_the_in_memory_cloud() {
    let dir = tmpdir();
    let scene = dir.path().join("scene");
    small_scene(&scene, 5);
    let data = dir.path().join("infer");
    let noisy: Vec<usize> = vec![1, 4, 7];
    infer_layout(&scene, &data, &noisy, 0.03);
    std::fs::remove_file(ViewFiles::new(&OutputNames::new(&data, 3), 2).image).unwrap();
    let pairs = pair::read_pair(&scene.join("cams/pair.txt")).unwrap();
    let scratch = dir.path().join("scratch");
    for voxel in [None, Some(0.05)] {
        let cfg = FusionConfig {
            voxel,
            scratch_dir: Some(scratch.clone()),
            ..FusionConfig::default()
        };
        let fused = fuse(&data, &pairs, &cfg).unwrap();
        assert!(fused.cloud.points.len() > 1000, "{voxel:?}");
        let memory = dir.path().join("memory.ply");
        ply::write_ply(&memory, &fused.cloud).unwrap();
        let streamed = dir.path().join("streamed.ply");
        let summary = fuse_to_ply(&data, &pairs, &cfg, &streamed, &mut |_| {}).unwrap();
        assert!(
            std::fs::read(&memory).unwrap() == std::fs::read(&streamed).unwrap(),
            "{voxel:?}: the streamed PLY differs"
        );
        assert_eq!(
            serde_json::to_value(&summary).unwrap(),
            serde_json::to_value(&fused.summary).unwrap(),
            "{voxel:?}"
        );
        assert!(summary
            .warnings
            .iter()
            .any(|w| w.contains("view 2: no colours")));
        let left: Vec<_> = std::fs::read_dir(&scratch).unwrap().collect();
        assert!(left.is_empty(), "{voxel:?}: scratch files left: {left:?}");
    }
}

/// `vismvs-fuse --config` reads the `fusion:` section (paths relative to the file): the same
/// cloud as the flags; a flag replaces a field; a file without the section is refused.
#[test]
fn the_fusion_section_of_a_config_is_the_flags() {
    let dir = tmpdir();
    let scene = dir.path().join("scene");
    small_scene(&scene, 6);
    let data = dir.path().join("infer");
    infer_layout(&scene, &data, &[3], 0.03);
    let fuse = env!("CARGO_BIN_EXE_vismvs-fuse");
    let by_flags = dir.path().join("flags.ply");
    let pair = scene.join("cams/pair.txt");
    let (code, err) = run_bin(
        fuse,
        &[
            &"--depth",
            &data,
            &"--pair",
            &pair,
            &"--out",
            &by_flags,
            &"--min-consistent",
            &"2",
        ],
    );
    assert_eq!(code, Some(0), "{err}");
    let cfg_dir = dir.path().join("configs");
    std::fs::create_dir_all(&cfg_dir).unwrap();
    let yaml = cfg_dir.join("run.yaml");
    std::fs::write(
        &yaml,
        "inference: {out: ../infer}\nfusion:\n  depth: ../infer\n  pair: ../scene/cams/pair.txt\n  \
         out: ../config.ply\n  min_consistent: 2\n  json: ../fuse.json\n",
    )
    .unwrap();
    let (code, err) = run_bin(fuse, &[&"--config", &yaml]);
    assert_eq!(code, Some(0), "{err}");
    let by_config = dir.path().join("config.ply");
    assert!(std::fs::read(&by_flags).unwrap() == std::fs::read(&by_config).unwrap());
    assert!(dir.path().join("fuse.json").is_file());
    // --min-consistent 9 replaces the file's 2: fewer pixels have 9 agreeing sources.
    let (code, err) = run_bin(fuse, &[&"--config", &yaml, &"--min-consistent", &"9"]);
    assert_eq!(code, Some(0), "{err}");
    assert!(
        ply::read_ply(&by_config).unwrap().points.len()
            < ply::read_ply(&by_flags).unwrap().points.len()
    );
    std::fs::write(&yaml, "fusoin:\n  depth: ../infer\n").unwrap();
    let (code, err) = run_bin(fuse, &[&"--config", &yaml]);
    assert_eq!(code, Some(2), "{err}");
    assert!(
        err.contains("run.yaml")
            && err.contains("no `fusion:` section")
            && err.contains("`fusoin:`"),
        "{err}"
    );
}
