//! Depth inference: every output file with the right size and finite values, resumable re-runs,
//! per-view failures that leave the other views alone, shards, checkpoint mismatches, config
//! files and flags; and (once the demo checkpoint lands) accuracy on a held-out synthetic scene.
use std::path::{Path, PathBuf};

use tch::nn::VarStore;
use tch::Device;
use vismvsnet::data::{Layout, Size};
use vismvsnet::inference::{cover, run, InferConfig, OutputNames, Shard, Summary};
use vismvsnet::io::cam::read_cam;
use vismvsnet::io::pfm::read_pfm_map;
use vismvsnet::model::{ModelConfig, VisMvsNet};
use vismvsnet::synth::{render_scene, SceneConfig};

/// The flags of `vismvs-infer` (they live in the binary), compiled here to test how they
/// resolve.
#[path = "../src/bin/vismvs-infer/args.rs"]
mod infer_args;
use infer_args::InferArgs;

use crate::common::{files_under, tmpdir};

const W: usize = 64;
const H: usize = 48;
const VIEWS: usize = 4;

/// A 4-view 64x48 synthetic scene in `dir/scene`.
fn scene(dir: &Path, seed: u64) -> PathBuf {
    let cfg = SceneConfig {
        views: VIEWS,
        width: W,
        height: H,
        supersampling: 1,
        pair_samples_per_view: 128,
        ..SceneConfig::default()
    };
    let out = dir.join("scene");
    render_scene(&cfg, seed, &out).unwrap();
    out
}

/// Random weights of `model` saved as `dir/name.safetensors` (no `.yaml` beside it).
fn random_checkpoint(dir: &Path, name: &str, model: &ModelConfig) -> PathBuf {
    tch::manual_seed(7);
    let vs = VarStore::new(Device::Cpu);
    let _net = VisMvsNet::new(&vs.root(), model);
    let path = dir.join(format!("{name}.safetensors"));
    vismvsnet::checkpoint::save_weights(&vs, &path).unwrap();
    path
}

fn config(data: &Path, ckpt: &Path, out: &Path) -> InferConfig {
    InferConfig {
        data: data.to_path_buf(),
        layout: Layout::Blended,
        checkpoint: ckpt.to_path_buf(),
        out: out.to_path_buf(),
        num_src: Some(2),
        depth_nums: Some(vec![16, 8, 4]),
        threads: 1,
        colmap: true,
        ..InferConfig::default()
    }
}

fn run_quiet(cfg: &InferConfig) -> Summary {
    run(cfg, &mut |_| {}).unwrap()
}

fn read_summary(out: &Path) -> Summary {
    let text = std::fs::read_to_string(out.join("summary.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn assert_finite(path: &Path, w: usize, h: usize) -> Vec<f32> {
    let m = read_pfm_map(path).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((m.width(), m.height()), (w, h), "{}", path.display());
    assert!(
        m.iter().all(|v| v.is_finite()),
        "{} has non-finite values",
        path.display()
    );
    m.into_vec()
}

#[test]
fn every_output_exists_with_the_right_size_and_a_rerun_skips_done_views() {
    let tmp = tmpdir();
    let data = scene(tmp.path(), 11);
    let ckpt = random_checkpoint(tmp.path(), "rand", &ModelConfig::default());
    let out = tmp.path().join("out");
    let cfg = config(&data, &ckpt, &out);
    let s = run_quiet(&cfg);
    assert_eq!(
        (s.views_total, s.views_done, s.views_skipped_existing),
        (4, 4, 0)
    );
    assert!(s.views_failed.is_empty(), "{:?}", s.views_failed);
    let on_disk: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(on_disk, serde_json::to_value(&s).unwrap());
    assert!(
        s.geometry[0].contains("64x48 resized to 64x48"),
        "{:?}",
        s.geometry
    );

    let (dw, dh) = (W / 2, H / 2);
    let names = OutputNames::new(&out, 3);
    let pairs = vismvsnet::io::pair::read_pair(&data.join("cams/pair.txt")).unwrap();
    for v in 0..VIEWS {
        let sources: Vec<usize> = pairs.entries[v].sources[..2].iter().map(|s| s.0).collect();
        assert_eq!(s.views[v].sources, sources);
        for f in names.required(&cfg, v, &sources) {
            assert!(f.is_file(), "missing {}", f.display());
        }
        let depth = assert_finite(&names.depth(v), dw, dh);
        assert!(depth.iter().any(|&d| d > 0.0));
        for k in 1..=3 {
            let p = assert_finite(&names.prob(v, k), dw, dh);
            assert!(
                p.iter().all(|&x| (-1e-5..=1.0 + 1e-5).contains(&x)),
                "prob {k}"
            );
        }
        for &src in &sources {
            assert_finite(&names.uncertainty(v, src), dw, dh);
        }
        for png in [
            names.image(v),
            names.depth_preview(v),
            names.conf_preview(v),
        ] {
            let img = image::open(&png).unwrap();
            assert_eq!((img.width() as usize, img.height() as usize), (dw, dh));
        }
        let bin = vismvsnet::io::read_colmap_array(&names.colmap(v)).unwrap();
        assert_eq!(bin.data, read_pfm_map(&names.depth(v)).unwrap().into_vec());
        // The camera is the scene's with the intrinsics halved, the depth line the scene's.
        let (cam, range) = read_cam(&names.cam(v)).unwrap();
        let (orig, orig_range) = read_cam(&data.join(format!("cams/{v:08}_cam.txt"))).unwrap();
        assert_eq!(cam.extrinsic, orig.extrinsic);
        for (i, j) in [(0, 0), (0, 2), (1, 1), (1, 2)] {
            assert!((cam.intrinsic[i][j] - 0.5 * orig.intrinsic[i][j]).abs() < 1e-9);
        }
        assert_eq!(cam.intrinsic[2], [0.0, 0.0, 1.0]);
        assert_eq!(
            (range.start, range.interval, range.max),
            (orig_range.start, orig_range.interval, orig_range.max)
        );
    }

    // A second run computes nothing; one missing file makes only that view run again.
    let s2 = run_quiet(&cfg);
    assert_eq!((s2.views_done, s2.views_skipped_existing), (0, 4));
    assert_eq!(s2.seconds_per_view, None);
    std::fs::remove_file(names.prob(2, 1)).unwrap();
    let s3 = run_quiet(&cfg);
    assert_eq!((s3.views_done, s3.views_skipped_existing), (1, 3));
    assert_eq!(s3.views[0].view, 2);
    assert!(names.prob(2, 1).is_file());
}

#[test]
fn a_corrupted_image_fails_its_view_only_and_is_not_used_as_a_source() {
    let tmp = tmpdir();
    let data = scene(tmp.path(), 12);
    let ckpt = random_checkpoint(tmp.path(), "rand", &ModelConfig::default());
    let out = tmp.path().join("out");
    let bad = data.join("blended_images/00000001.jpg");
    std::fs::write(&bad, b"\xff\xd8 not really a jpeg").unwrap();
    // View 2's cam gets a negative depth start: only view 2 fails for it (sources' ranges are
    // unused).
    let cam2 = data.join("cams/00000002_cam.txt");
    let (c, r) = read_cam(&cam2).unwrap();
    vismvsnet::io::write_cam(
        &cam2,
        &c,
        &vismvsnet::DepthRange {
            start: -r.start,
            ..r
        },
    )
    .unwrap();

    let mut warnings = Vec::new();
    let s = run(&config(&data, &ckpt, &out), &mut |e| {
        if let vismvsnet::inference::Event::Warning(w) = e {
            warnings.push(w.to_string());
        }
    })
    .unwrap();
    let failed: Vec<usize> = s.views_failed.iter().map(|f| f.view).collect();
    assert_eq!(failed, vec![1, 2], "{:?}", s.views_failed);
    assert!(
        s.views_failed[0].reason.contains("00000001.jpg"),
        "{}",
        s.views_failed[0].reason
    );
    assert!(
        s.views_failed[1].reason.contains("00000002_cam.txt"),
        "{}",
        s.views_failed[1].reason
    );
    assert_eq!(s.views_done, 2);
    for d in &s.views {
        assert!(
            !d.sources.contains(&1),
            "view {} used the broken view 1",
            d.view
        );
        assert_eq!(d.sources.len(), 2);
    }
    assert!(
        warnings
            .iter()
            .any(|w| w.contains("view 1 is not used as a source")),
        "{warnings:?}"
    );
    assert_eq!(read_summary(&out).views_failed, s.views_failed);
}

#[test]
fn fewer_sources_than_asked_warn_and_views_and_shards_select() {
    let tmp = tmpdir();
    let data = scene(tmp.path(), 13);
    let ckpt = random_checkpoint(tmp.path(), "rand", &ModelConfig::default());
    let out = tmp.path().join("out");
    let cfg = InferConfig {
        num_src: Some(10),
        views: Some(vec![3, 0, 2, 7]),
        shard: Some(Shard { index: 1, count: 2 }),
        write_uncertainty: false,
        previews: false,
        colmap: false,
        ..config(&data, &ckpt, &out)
    };
    let s = run_quiet(&cfg);
    // Positions 1 and 3 of [3, 0, 2, 7]: view 0, and view 7 which the scene does not have.
    assert_eq!(s.views_total, 2);
    assert_eq!(s.views.iter().map(|d| d.view).collect::<Vec<_>>(), vec![0]);
    assert_eq!(s.views[0].sources.len(), VIEWS - 1);
    assert_eq!(s.views_failed.len(), 1);
    assert!(s.views_failed[0].reason.contains("view 7 has no record"));
    assert!(
        s.warnings
            .iter()
            .any(|w| w.contains("3 source view(s) instead of 10")),
        "{:?}",
        s.warnings
    );
    assert!(out.join("summary.shard-1-of-2.json").is_file());
    assert!(!out.join("00000000_flow3_uncert_00000001.pfm").exists());
    assert!(!out.join("00000003_flow3.pfm").exists());
}

#[test]
fn a_checkpoint_that_does_not_match_the_model_is_an_error_naming_the_tensor() {
    let tmp = tmpdir();
    let data = scene(tmp.path(), 14);
    // Weights of a two-stage network, no .yaml: the default three-stage model lacks stage3.
    let two = ModelConfig {
        stages: ModelConfig::training_cascade()[..2].to_vec(),
        ..ModelConfig::default()
    };
    let ckpt = random_checkpoint(tmp.path(), "two", &two);
    let e = run(&config(&data, &ckpt, &tmp.path().join("out")), &mut |_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing: ") && e.contains("(stage3."), "{e}");
    assert!(e.contains("two.safetensors"), "{e}");
    // Counts and the first few names, not every tensor; and which config was assumed.
    assert!(e.matches("stage3.").count() <= 4, "{e}");
    assert!(
        e.contains("more)") && e.contains("the model config is the default"),
        "{e}"
    );

    // With the model config beside it, the same weights load and run (2 depth numbers).
    std::fs::write(
        ckpt.with_extension("yaml"),
        "model:\n  stages:\n    - {feature_scale: 8, depth_num: 32, interval_scale: 4}\n    - {feature_scale: 4, depth_num: 16, interval_scale: 2}\n",
    )
    .unwrap();
    let cfg = InferConfig {
        depth_nums: Some(vec![8, 4]),
        views: Some(vec![0]),
        ..config(&data, &ckpt, &tmp.path().join("out2"))
    };
    let s = run_quiet(&cfg);
    assert_eq!(s.views_done, 1, "{:?}", s.views_failed);
    // The final maps of a two-stage network are at 1/4 and named flow2.
    assert_finite(&tmp.path().join("out2/00000000_flow2.pfm"), W / 4, H / 4);
}

#[test]
fn config_file_flags_and_presets() {
    let tmp = tmpdir();
    let path = tmp.path().join("run.yaml");
    std::fs::write(
        &path,
        "model: {fusion: visibility}\ninference:\n  data: scenes/a\n  layout: dtu\n  scan: 4\n  num_src: 3\n  shard: {index: 2, count: 5}\n",
    )
    .unwrap();
    let c = InferConfig::load(&path).unwrap();
    assert_eq!(
        (c.layout, c.scan, c.num_src),
        (Layout::Dtu, Some(4), Some(3))
    );
    assert_eq!(c.shard, Some(Shard { index: 2, count: 5 }));

    // Flags override the file; the preset fills what neither gives.
    use clap::Parser;
    #[derive(Parser)]
    struct A {
        #[command(flatten)]
        i: InferArgs,
    }
    let a = A::parse_from([
        "x",
        "--config",
        path.to_str().unwrap(),
        "--num-src",
        "6",
        "--width",
        "640",
        "--height",
        "512",
        "--views",
        "1,2",
        "--shard",
        "0/2",
        "--previews",
        "false",
        "--colmap",
    ]);
    let c = a.i.resolve().unwrap();
    assert_eq!(c.num_src, Some(6));
    assert_eq!(c.size, Some(Size::new(640, 512)));
    assert_eq!(c.views, Some(vec![1, 2]));
    assert_eq!(c.shard, Some(Shard { index: 0, count: 2 }));
    assert!(!c.previews && c.colmap && c.write_uncertainty);
    assert_eq!(c.data, PathBuf::from("scenes/a"));
    assert!(c
        .validate()
        .unwrap_err()
        .to_string()
        .contains("--checkpoint"));
    assert_eq!(c.interval_scale.unwrap_or(c.preset().interval_scale), 0.75);

    // Typos and bad values are errors naming the field.
    std::fs::write(&path, "inference:\n  num_scr: 3\n").unwrap();
    let e = InferConfig::load(&path).unwrap_err().to_string();
    assert!(e.contains("num_scr") && e.contains("run.yaml"), "{e}");
    let bad = InferConfig {
        size: Some(Size::new(650, 512)),
        ..config(Path::new("d"), Path::new("c"), Path::new("o"))
    };
    assert!(bad
        .validate()
        .unwrap_err()
        .to_string()
        .contains("multiples of 16"));
    assert!("3/3".parse::<Shard>().is_err() && "1-2".parse::<Shard>().is_err());

    // Cover-and-crop sizes: the official DTU and TnT sizes, and 16:9 to 1280x720.
    assert_eq!(
        cover(Size::new(1600, 1200), Size::new(1600, 1184)),
        Size::new(1600, 1200)
    );
    assert_eq!(
        cover(Size::new(1920, 1080), Size::new(1920, 1056)),
        Size::new(1920, 1080)
    );
    assert_eq!(
        cover(Size::new(3840, 2160), Size::new(1280, 720)),
        Size::new(1280, 720)
    );
    assert_eq!(
        cover(Size::new(1000, 1000), Size::new(640, 512)),
        Size::new(640, 640)
    );
}

#[test]
fn explicit_size_and_max_dim_resize_and_crop_with_the_intrinsics_adjusted() {
    let tmp = tmpdir();
    let data = scene(tmp.path(), 15);
    let ckpt = random_checkpoint(tmp.path(), "rand", &ModelConfig::default());
    let (orig, _) = read_cam(&data.join("cams/00000000_cam.txt")).unwrap();
    // 64x48 covering 32x32: scale 2/3 -> 43x32, centre crop x0 = 5 (official (43 - 32) // 2).
    let out = tmp.path().join("cover");
    let cfg = InferConfig {
        size: Some(Size::new(32, 32)),
        views: Some(vec![0]),
        ..config(&data, &ckpt, &out)
    };
    let s = run_quiet(&cfg);
    assert_eq!(s.views_done, 1, "{:?}", s.views_failed);
    assert!(
        s.geometry[0].contains("resized to 43x32, window 32x32 at (5, 0)"),
        "{:?}",
        s.geometry
    );
    assert_finite(&out.join("00000000_flow3.pfm"), 16, 16);
    let (cam, _) = read_cam(&out.join("cam_00000000_flow3.txt")).unwrap();
    let sx = 43.0 / 64.0;
    assert!((cam.intrinsic[0][0] - orig.intrinsic[0][0] * sx * 0.5).abs() < 1e-9);
    assert!((cam.intrinsic[0][2] - (orig.intrinsic[0][2] * sx - 5.0) * 0.5).abs() < 1e-9);

    // Longest side 40: 40x30, cropped to 32x16 (or padded to 48x32).
    for (pad, w, h) in [(false, 32, 16), (true, 48, 32)] {
        let out = tmp.path().join(format!("fit{pad}"));
        let cfg = InferConfig {
            max_dim: Some(40),
            pad,
            views: Some(vec![1]),
            ..config(&data, &ckpt, &out)
        };
        let s = run_quiet(&cfg);
        assert_eq!(s.views_done, 1, "{:?}", s.views_failed);
        assert_eq!(s.geometry[0].contains("padded"), pad, "{:?}", s.geometry);
        assert_finite(&out.join("00000001_flow3.pfm"), w / 2, h / 2);
    }
}

/// The shipped synthetic checkpoint on a held-out scene (a seed the training set does not use):
/// the final depth is within 3 depth intervals of the ground truth on at least 65 % of the valid
/// pixels. The shipped weights (the mean of steps 6000-6500 of their run) score 84.0 % (l1 3.03
/// intervals); the untrained network scored 2.8 % on validation scenes of the plain generator, so
/// the floor separates a trained from a broken network. Raise it as the shipped checkpoint
/// improves.
#[test]
fn synthetic_checkpoint_is_accurate_on_a_held_out_scene() {
    let ckpt = crate::common::root().join("checkpoints/vismvsnet-synth.safetensors");
    assert!(
        ckpt.is_file(),
        "{} is missing: train it or fetch it first (see checkpoints/README.md)",
        ckpt.display()
    );
    let tmp = tmpdir();
    let cfg = SceneConfig {
        views: 6,
        width: 320,
        height: 256,
        ..SceneConfig::default()
    };
    let data = tmp.path().join("scene");
    render_scene(&cfg, 777_001, &data).unwrap();
    let out = tmp.path().join("out");
    let s = run_quiet(&InferConfig {
        data: data.clone(),
        layout: Layout::Blended,
        checkpoint: ckpt,
        out: out.clone(),
        num_src: Some(4),
        threads: 2,
        ..InferConfig::default()
    });
    assert_eq!(s.views_done, 6, "{:?}", s.views_failed);
    let report = vismvsnet::metrics::evaluate_depth(
        &out,
        &data,
        &vismvsnet::metrics::DepthEvalConfig::default(),
    )
    .unwrap();
    let (_, l1, _, less3, views) = *report.mean.iter().find(|m| m.0 == 3).expect("stage 3");
    eprintln!("synthetic checkpoint, held-out scene: l1 {l1:.2} intervals, <3 intervals {less3:.3} ({views} views)");
    assert!(
        less3 >= 0.65,
        "<3-interval accuracy {less3:.3} is below the floor 0.65"
    );
}

/// The scene of [`scene`] copied into the general (colmap2mvsnet) layout:
/// `images/`, `cams/`, `pair.txt`.
fn general_copy(blended: &Path, dir: &Path) -> PathBuf {
    let g = dir.join("general");
    std::fs::create_dir_all(g.join("images")).unwrap();
    std::fs::create_dir_all(g.join("cams")).unwrap();
    for v in 0..VIEWS {
        let img = format!("{v:08}.jpg");
        std::fs::copy(
            blended.join("blended_images").join(&img),
            g.join("images").join(&img),
        )
        .unwrap();
        let cam = format!("{v:08}_cam.txt");
        std::fs::copy(blended.join("cams").join(&cam), g.join("cams").join(&cam)).unwrap();
    }
    std::fs::copy(blended.join("cams/pair.txt"), g.join("pair.txt")).unwrap();
    g
}

#[test]
fn the_general_layout_reads_the_depth_range_as_the_official_loader_with_the_interval_scale() {
    let tmp = tmpdir();
    let data = scene(tmp.path(), 15);
    let general = general_copy(&data, tmp.path());
    let ckpt = random_checkpoint(tmp.path(), "rand", &ModelConfig::default());
    let (_, file_range) = read_cam(&data.join("cams/00000000_cam.txt")).unwrap();
    assert!(
        file_range.num.is_some() && file_range.max.is_some(),
        "the synthetic cams give all 4 depth numbers: {file_range:?}"
    );
    let run_one = |layout, data: &Path, out: &str| {
        let out = tmp.path().join(out);
        let cfg = InferConfig {
            layout,
            interval_scale: Some(0.8),
            views: Some(vec![0]),
            write_uncertainty: false,
            previews: false,
            colmap: false,
            ..config(data, &ckpt, &out)
        };
        let s = run_quiet(&cfg);
        assert_eq!(s.views_done, 1, "{:?}", s.views_failed);
        let names = OutputNames::new(&out, 3);
        let (_, written) = read_cam(&names.cam(0)).unwrap();
        (written, read_pfm_map(&names.depth(0)).unwrap().into_vec())
    };
    let (g_range, g_depth) = run_one(Layout::General, &general, "g");
    // d_min as is, interval x 0.8, number and max from the file (utils/io_utils.py:load_cam).
    assert_eq!(g_range.start, file_range.start);
    assert!(
        (g_range.interval - 0.8 * file_range.interval).abs() <= 1e-12 * file_range.interval,
        "{g_range:?} vs {file_range:?}"
    );
    assert_eq!((g_range.num, g_range.max), (file_range.num, file_range.max));
    // The same network input as the blended layout of the same files, to the bit.
    let (b_range, b_depth) = run_one(Layout::Blended, &data, "b");
    assert_eq!(g_range, b_range);
    assert_eq!(g_depth, b_depth);
}

#[test]
fn the_binary_prints_each_failed_view_and_its_reason_on_stderr() {
    let tmp = tmpdir();
    let data = scene(tmp.path(), 16);
    let ckpt = random_checkpoint(tmp.path(), "rand", &ModelConfig::default());
    std::fs::write(data.join("blended_images/00000001.jpg"), b"not an image").unwrap();
    let out = tmp.path().join("out");
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_vismvs-infer"))
        .args(["--layout", "blended", "--num-src", "2", "--threads", "1"])
        .args([
            "--depth-nums",
            "8,4,4",
            "--views",
            "0,1",
            "--previews",
            "false",
        ])
        .arg("--data")
        .arg(&data)
        .arg("--checkpoint")
        .arg(&ckpt)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(1), "some view failed: {stderr}");
    let line = stderr
        .lines()
        .find(|l| l.starts_with("view 00000001 FAILED"))
        .unwrap_or_else(|| panic!("no failure line: {stderr}"));
    assert!(line.contains("00000001.jpg"), "{line}");
    // The defaulted model config is a warning on the terminal too.
    assert!(
        stderr.contains("warning: model config: default"),
        "{stderr}"
    );
    assert!(stderr.contains("1 view(s) failed: 00000001"), "{stderr}");
    assert_eq!(read_summary(&out).views_failed[0].view, 1);
}

/// The large-block pool (vismvs-infer's default for tensors of 64 MiB and more; here for every
/// tensor of 100 KiB and more, so that the small test scene moves blocks through it hundreds of
/// times: cut, joined with `mremap`, reused) changes no byte of the outputs against libtorch's
/// own allocator, and says on stderr that it served the blocks.
#[test]
fn the_block_pool_changes_no_output_byte() {
    let tmp = tmpdir();
    let data = scene(tmp.path(), 21);
    let ckpt = random_checkpoint(tmp.path(), "rand", &ModelConfig::default());
    let infer = |pool: &str, out: &Path| {
        let run = std::process::Command::new(env!("CARGO_BIN_EXE_vismvs-infer"))
            .args(["--layout", "blended", "--num-src", "2", "--threads", "2"])
            .args(["--depth-nums", "16,8,4", "--block-pool-mib", pool])
            .arg("--data")
            .arg(&data)
            .arg("--checkpoint")
            .arg(&ckpt)
            .arg("--out")
            .arg(out)
            .output()
            .unwrap();
        let stderr = String::from_utf8_lossy(&run.stderr).into_owned();
        assert!(run.status.success(), "--block-pool-mib {pool}: {stderr}");
        stderr
    };
    let (with, without) = (tmp.path().join("pool"), tmp.path().join("nopool"));
    let said = infer("0.1", &with);
    let line = said
        .lines()
        .find(|l| l.starts_with("block pool: "))
        .unwrap_or_else(|| panic!("no pool report: {said}"));
    let reused: u64 = line["block pool: ".len()..]
        .split(' ')
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{line}"));
    assert!(reused > 100, "{line}");
    assert!(!infer("0", &without).contains("block pool"));
    // The run records (summary.json, infer.yaml) name their own folder and timings.
    let outputs = |dir: &Path| {
        let mut files = files_under(dir);
        files.retain(|p, _| p.extension().is_some_and(|x| x != "json" && x != "yaml"));
        files
    };
    let (a, b) = (outputs(&with), outputs(&without));
    assert!(a.len() >= 4 * VIEWS, "only {} files", a.len());
    assert_eq!(a.keys().collect::<Vec<_>>(), b.keys().collect::<Vec<_>>());
    for (path, bytes) in &a {
        assert!(
            *bytes == b[path],
            "{} differs with the pool",
            path.display()
        );
    }
    let bad = std::process::Command::new(env!("CARGO_BIN_EXE_vismvs-infer"))
        .args(["--block-pool-mib=-1", "--data", "x"])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--block-pool-mib"));
}

/// vismvs-infer keeps freed pages without a warning both in the built-in jemalloc mode (no huge
/// arena) and in jemalloc's lean mode asked for with `MALLOC_CONF` (setting the huge arena's
/// decay fails, and warns, if the arena was never created); jemalloc's statistics at exit say
/// which threshold was in force.
#[test]
fn vismvs_infer_starts_without_allocator_warnings() {
    if !cfg!(feature = "jemalloc") {
        return;
    }
    for (conf, threshold) in [
        ("", 0),
        ("oversize_threshold:67108864,thp:always", 67108864),
    ] {
        let run = |conf: &str| {
            let out = std::process::Command::new(env!("CARGO_BIN_EXE_vismvs-infer"))
                .arg("--help")
                .env("MALLOC_CONF", conf)
                .output()
                .expect("vismvs-infer runs");
            assert!(out.status.success(), "MALLOC_CONF={conf}");
            String::from_utf8_lossy(&out.stderr).into_owned()
        };
        let stderr = run(conf);
        assert!(!stderr.contains("warning"), "MALLOC_CONF={conf}: {stderr}");
        let stats = run(&[conf, "stats_print:true"].join(if conf.is_empty() { "" } else { "," }));
        let line = format!("opt.oversize_threshold: {threshold}\n");
        assert!(stats.contains(&line), "MALLOC_CONF={conf}: no {line:?}");
    }
}
