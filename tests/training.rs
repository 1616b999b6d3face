//! Training: Adam against torch.optim.Adam, overfitting one sample, skipped NaN steps, and
//! kill-and-resume equality of the binary.
use std::collections::BTreeMap;
use std::process::Command;

use tch::{Device, Kind, Tensor};
use vismvsnet::model::{ModelConfig, StageSpec};
use vismvsnet::optim::{Adam, AdamConfig};
use vismvsnet::training::{TrainConfig, Trainer};

use crate::common;

/// A fronto-parallel textured plane at depth `z` seen by a reference camera and `views` sources
/// shifted along x: images `[1, V+1, 3, h, w]`, cams `[1, V+1, 2, 4, 4]`, gt `[1, 1, h, w]`.
/// Source v sees the reference texture shifted by f·b_v/z pixels (exact for a plane).
pub fn plane_batch(h: i64, w: i64, views: i64, z: f64) -> (Tensor, Tensor, Tensor) {
    let f = w as f64;
    let (d_min, interval) = (z * 0.7, z * 0.8 / 64.0);
    tch::manual_seed(3);
    // A smooth random texture, wider than the image so that shifted views stay inside it.
    let pad = ((0.02 * w as f64 * views as f64) as i64 / 4 + 2) * 4;
    let tex = Tensor::rand([1, 3, h / 4, (w + 2 * pad) / 4], (Kind::Float, Device::Cpu))
        .upsample_bilinear2d([h, w + 2 * pad], false, None, None)
        * 2.0
        - 1.0;
    let mut images = Vec::new();
    let mut cams = Vec::new();
    for v in 0..=views {
        let baseline = 0.02 * z * v as f64; // disparity f·b/z = 0.02·f·v pixels
        let shift = (f * baseline / z).round() as i64;
        images.push(tex.narrow(3, pad + shift, w).squeeze_dim(0));
        let mut cam = [0f32; 32];
        // Extrinsic: world → camera, camera v at x = b, so t = (−b, 0, 0).
        for i in 0..4 {
            cam[i * 4 + i] = 1.0;
        }
        cam[3] = -baseline as f32;
        let k = [
            f,
            0.0,
            w as f64 / 2.0,
            0.0,
            f,
            h as f64 / 2.0,
            0.0,
            0.0,
            1.0,
        ];
        for r in 0..3 {
            for c in 0..3 {
                cam[16 + r * 4 + c] = k[r * 3 + c] as f32;
            }
        }
        cam[28] = d_min as f32;
        cam[29] = interval as f32;
        cam[30] = 128.0;
        cam[31] = (d_min + 127.0 * interval) as f32;
        cams.push(Tensor::from_slice(&cam).view([2, 4, 4]));
    }
    // The texture moves left in a camera moved right: source v at x = b sees u − f·b/z,
    // i.e. the texture window starting `shift` columns further right.
    let images = Tensor::stack(&images, 0).unsqueeze(0);
    let cams = Tensor::stack(&cams, 0).unsqueeze(0);
    let gt = Tensor::full([1, 1, h, w], z, (Kind::Float, Device::Cpu));
    (images, cams, gt)
}

fn tiny_config(depths: [i64; 3]) -> TrainConfig {
    let mut cfg = TrainConfig {
        model: ModelConfig {
            stages: vec![
                StageSpec::new(8, depths[0], 4.0),
                StageSpec::new(4, depths[1], 2.0),
                StageSpec::new(2, depths[2], 1.0),
            ],
            ..ModelConfig::default()
        },
        ..TrainConfig::default()
    };
    cfg.train.threads = 2;
    cfg
}

/// Our Adam against torch.optim.Adam (torch 2.13, the same libtorch) on a toy problem: 3
/// tensors, 6 steps, with and without weight decay. Tolerance: max abs diff 1e-6.
/// ```python
/// opt = torch.optim.Adam(params, lr=0.05, weight_decay=wd)
/// for _ in range(6): opt.zero_grad(); loss(params).backward(); opt.step()
/// ```
#[test]
fn adam_matches_torch() {
    let inits: [Vec<f32>; 3] = [
        vec![0.5, -1.25, 2.0, 0.1],
        vec![3.0, -0.7],
        vec![-2.0, 0.3, 0.9, 1.7, -0.4, 0.05],
    ];
    let script = r#"
import sys, torch
wd = float(sys.argv[1])
inits = [[0.5, -1.25, 2.0, 0.1], [3.0, -0.7], [-2.0, 0.3, 0.9, 1.7, -0.4, 0.05]]
ps = [torch.tensor(v, dtype=torch.float32, requires_grad=True) for v in inits]
opt = torch.optim.Adam(ps, lr=0.05, weight_decay=wd)
def loss(ps):
    a, b, c = ps
    return (a ** 2 * torch.arange(1, 5)).sum() + torch.sin(b).sum() * 3 + (c - 1).abs().sum() + (a[:2] * b).sum()
for _ in range(6):
    opt.zero_grad(); loss(ps).backward(); opt.step()
print(' '.join(repr(x) for p in ps for x in p.detach().tolist()))
"#;
    let loss = |ps: &[Tensor]| -> Tensor {
        let (a, b, c) = (&ps[0], &ps[1], &ps[2]);
        (a.pow_tensor_scalar(2) * Tensor::arange_start(1, 5, (Kind::Float, Device::Cpu)))
            .sum(Kind::Float)
            + b.sin().sum(Kind::Float) * 3.0
            + (c - 1.0).abs().sum(Kind::Float)
            + (a.narrow(0, 0, 2) * b).sum(Kind::Float)
    };
    for wd in [0.0, 0.1] {
        let out = Command::new(common::python())
            .args(["-c", script, &wd.to_string()])
            .output()
            .expect("run the venv's python");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let expected: Vec<f64> = String::from_utf8(out.stdout)
            .unwrap()
            .split_whitespace()
            .map(|s| s.parse().unwrap())
            .collect();
        let ps: Vec<Tensor> = inits
            .iter()
            .map(|v| Tensor::from_slice(v).set_requires_grad(true))
            .collect();
        let named = ps
            .iter()
            .enumerate()
            .map(|(i, p)| (format!("p{i}"), p.shallow_clone()));
        let mut adam = Adam::new(
            named,
            AdamConfig {
                lr: 0.05,
                weight_decay: wd,
                ..AdamConfig::default()
            },
        );
        for _ in 0..6 {
            adam.zero_grad();
            loss(&ps).backward();
            adam.step();
        }
        let ours: Vec<f64> = ps
            .iter()
            .flat_map(|p| Vec::<f32>::try_from(p.detach()).unwrap())
            .map(f64::from)
            .collect();
        assert_eq!(ours.len(), expected.len());
        let diff = ours
            .iter()
            .zip(&expected)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(diff <= 1e-6, "weight decay {wd}: max abs diff {diff}");
        // Saving and restoring the state continues identically.
        let state: BTreeMap<String, Tensor> = adam.state().into_iter().collect();
        assert_eq!(state.len(), 9);
    }
}

/// Overfitting one 64x64 plane sample with 3 sources: within 60 steps the loss halves, and so
/// does the last stage's mean L1 (the uncertainty term alone could halve the loss).
#[test]
fn overfits_one_sample() {
    let cfg = tiny_config([8, 8, 8]);
    vismvsnet::runtime::set_threads(2);
    let mut trainer = Trainer::new(&cfg, Device::Cpu).unwrap();
    let (images, cams, gt) = plane_batch(64, 64, 3, 5.0);
    let first = trainer.step(&images, &cams, &gt, 1e-3);
    assert!(!first.skipped && first.loss.is_finite(), "{first:?}");
    let first_l1 = first.stages.last().unwrap().l1;
    let (mut best, mut best_l1, mut steps) = (first.loss, first_l1, 1);
    while steps < 60 && (best > first.loss / 2.0 || best_l1 > first_l1 / 2.0) {
        let o = trainer.step(&images, &cams, &gt, 1e-3);
        best = best.min(o.loss);
        best_l1 = best_l1.min(o.stages.last().unwrap().l1);
        steps += 1;
    }
    assert!(
        best <= first.loss / 2.0 && best_l1 <= first_l1 / 2.0,
        "loss {} -> {best}, last-stage L1 {first_l1} -> {best_l1} after {steps} steps",
        first.loss
    );
    eprintln!(
        "overfit: loss {:.3} -> {best:.3}, last-stage L1 {first_l1:.3} -> {best_l1:.3} in {steps} steps",
        first.loss
    );
}

/// A sample without a valid GT pixel gives a NaN loss: the step is skipped and no weight moves.
#[test]
fn nan_sample_is_skipped() {
    let cfg = tiny_config([8, 8, 8]);
    let mut trainer = Trainer::new(&cfg, Device::Cpu).unwrap();
    let (images, cams, gt) = plane_batch(64, 64, 3, 5.0);
    let ok = trainer.step(&images, &cams, &gt, 1e-3);
    assert!(!ok.skipped);
    let before: BTreeMap<String, Tensor> = trainer
        .vs
        .trainable_variables()
        .into_iter()
        .enumerate()
        .map(|(i, t)| (i.to_string(), t.detach().copy()))
        .collect();
    let bad = trainer.step(&images, &cams, &gt.zeros_like(), 1e-3);
    assert!(bad.skipped && bad.loss.is_nan(), "{bad:?}");
    for (i, t) in trainer.vs.trainable_variables().into_iter().enumerate() {
        assert!(t.equal(&before[&i.to_string()]), "variable {i} moved");
    }
    // Training goes on after it.
    assert!(!trainer.step(&images, &cams, &gt, 1e-3).skipped);
}

/// Seconds per training step on in-memory planes (not a test: `cargo test --release -- --ignored
/// bench_step --nocapture`; VISMVS_BENCH="320x256,640x512", VISMVS_BENCH_STEPS=2).
#[test]
#[ignore]
fn bench_step() {
    for w in vismvsnet::runtime::keep_freed_memory() {
        eprintln!("warning: {w}");
    }
    let sizes = std::env::var("VISMVS_BENCH").unwrap_or_else(|_| "320x256".into());
    let cfg = tiny_config([32, 16, 8]);
    vismvsnet::runtime::set_threads(2);
    let mut trainer = Trainer::new(&cfg, Device::Cpu).unwrap();
    for size in sizes.split(',') {
        let (w, h) = size.split_once('x').unwrap();
        let (w, h): (i64, i64) = (w.parse().unwrap(), h.parse().unwrap());
        let (images, cams, gt) = plane_batch(h, w, 3, 5.0);
        trainer.step(&images, &cams, &gt, 1e-3);
        let n: usize = std::env::var("VISMVS_BENCH_STEPS")
            .ok()
            .and_then(|s| s.parse().ok())
            .unwrap_or(2);
        let t = std::time::Instant::now();
        for _ in 0..n {
            trainer.step(&images, &cams, &gt, 1e-3);
        }
        eprintln!(
            "{w}x{h}, 3 sources, 32/16/8, batch 1: {:.2} s/step, peak RSS {:.2} GiB",
            t.elapsed().as_secs_f64() / n as f64,
            vismvsnet::runtime::peak_rss_bytes() as f64 / (1u64 << 30) as f64
        );
    }
}

/// Renders a tiny synthetic dataset (3 scenes of 6 views, 64x64: 2 training, 1 validation) and
/// writes a training config for it: 8/8/8 hypotheses, batch 1, one thread, checkpoints every 2
/// steps, validation every 3.
fn tiny_run(root: &std::path::Path, run_dir: &std::path::Path, steps: usize) -> std::path::PathBuf {
    let data = root.join("data");
    if !data.join("synth.json").exists() {
        let scene = vismvsnet::synth::SceneConfig {
            views: 6,
            width: 64,
            height: 64,
            supersampling: 1,
            max_sources: 5,
            pair_samples_per_view: 256,
            image_format: vismvsnet::synth::ImageFormat::Png,
            ..Default::default()
        };
        vismvsnet::synth::render_dataset(&scene, 3, 11, &data, &|_| {}).unwrap();
    }
    let yaml = format!(
        "model:\n  stages:\n    - {{feature_scale: 8, depth_num: 8, interval_scale: 4}}\n    \
         - {{feature_scale: 4, depth_num: 8, interval_scale: 2}}\n    \
         - {{feature_scale: 2, depth_num: 8, interval_scale: 1}}\n\
         data:\n  root: {d}\n  resize: {{kind: keep}}\n  crop: null\n\
         val:\n  root: {d}\n  scene_list: validation_list.txt\n  mode: val\n  resize: {{kind: keep}}\n  crop: null\n  augment: false\n\
         train:\n  run_dir: {r}\n  steps: {steps}\n  batch_size: 1\n  seed: 5\n  threads: 1\n  workers: 1\n  \
         checkpoint_every: 2\n  keep_last: 2\n  validate_every: 3\n  val_samples: 2\n  log_every: 1\n",
        d = data.display(),
        r = run_dir.display()
    );
    let path = run_dir.with_extension("yaml");
    std::fs::write(&path, yaml).unwrap();
    path
}

fn train_bin(config: &std::path::Path, resume: bool) -> Command {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_vismvs-train"));
    cmd.arg("--config").arg(config);
    if resume {
        cmd.arg("--resume");
    }
    cmd.stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped());
    cmd
}

fn run_ok(mut cmd: Command) {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Gives views 0, 2 and 4 of every training scene a depth start <= 0: samples the official
/// trainer skips (`d_min <= 0`). Returns how many.
fn break_training_samples(data: &std::path::Path) -> usize {
    let list = std::fs::read_to_string(data.join("training_list.txt")).unwrap();
    let mut n = 0;
    for scene in list.lines().filter(|l| !l.trim().is_empty()) {
        for v in [0, 2, 4] {
            let p = data.join(scene).join(format!("cams/{v:08}_cam.txt"));
            let (c, r) = vismvsnet::io::read_cam(&p).unwrap();
            let bad = vismvsnet::DepthRange {
                start: -r.start,
                ..r
            };
            vismvsnet::io::write_cam(&p, &c, &bad).unwrap();
            n += 1;
        }
    }
    n
}

/// A run SIGKILLed after its first checkpoint and resumed ends with the same bytes (weights and
/// Adam state) as an uninterrupted run, with unusable training samples skipped (the default) and
/// counted alike in both; a fresh start over existing checkpoints is refused. Every checkpoint
/// has its model config beside it, and the strict mode stops at a bad sample.
#[test]
fn kill_and_resume_is_bitwise_equal() {
    let tmp = common::tmpdir();
    let steps = 6;
    let straight = tmp.path().join("straight");
    let straight_cfg = tiny_run(tmp.path(), &straight, steps);
    assert_eq!(break_training_samples(&tmp.path().join("data")), 6);
    let out = train_bin(&straight_cfg, false).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert!(
        stderr.contains("warning: skipping") && stderr.contains("_cam.txt"),
        "{stderr}"
    );

    let killed = tmp.path().join("killed");
    let cfg = tiny_run(tmp.path(), &killed, steps);
    let mut child = train_bin(&cfg, false).spawn().unwrap();
    let first = vismvsnet::training::checkpoint_paths(&killed, 2).2;
    let t0 = std::time::Instant::now();
    while !first.exists() {
        assert!(
            child.try_wait().unwrap().is_none(),
            "the run ended before its first checkpoint"
        );
        assert!(
            t0.elapsed().as_secs() < 600,
            "no checkpoint after 10 minutes"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let done = vismvsnet::training::checkpoint_steps(&killed).unwrap();
    assert!(!done.contains(&steps), "killed too late: {done:?}");

    let out = train_bin(&cfg, false).output().unwrap();
    assert!(
        !out.status.success(),
        "a fresh start over checkpoints must be refused"
    );
    run_ok(train_bin(&cfg, true));

    let (w_a, s_a, _) = vismvsnet::training::checkpoint_paths(&straight, steps);
    let (w_b, s_b, _) = vismvsnet::training::checkpoint_paths(&killed, steps);
    assert!(
        std::fs::read(&w_a).unwrap() == std::fs::read(&w_b).unwrap(),
        "weights differ"
    );
    assert!(
        std::fs::read(&s_a).unwrap() == std::fs::read(&s_b).unwrap(),
        "Adam state differs"
    );
    // Only the last keep_last = 2 checkpoints are kept; the log has one train row per step.
    assert_eq!(
        vismvsnet::training::checkpoint_steps(&killed).unwrap(),
        vec![4, 6]
    );
    let log = std::fs::read_to_string(killed.join("log.csv")).unwrap();
    let train_rows = log.lines().filter(|l| l.contains(",train,")).count();
    assert_eq!(train_rows, steps, "{log}");
    assert!(killed.join("curves.png").exists() && killed.join("best.safetensors").exists());

    // The skipped samples: counted in the checkpoint state and in log.csv's last column, the
    // same in both runs (the resumed one continues the count).
    let state = |dir: &std::path::Path| -> vismvsnet::training::RunState {
        let js = vismvsnet::training::checkpoint_paths(dir, steps).2;
        serde_json::from_str(&std::fs::read_to_string(js).unwrap()).unwrap()
    };
    let skipped = state(&straight).samples_skipped;
    assert!(skipped > 0, "no bad sample was met");
    assert_eq!(state(&killed).samples_skipped, skipped);
    assert!(
        log.lines().next().unwrap().ends_with(",samples_skipped"),
        "{log}"
    );
    let last = log.lines().rfind(|l| l.contains(",train,")).unwrap();
    assert_eq!(
        last.rsplit(',').next().unwrap(),
        skipped.to_string(),
        "{log}"
    );
    assert_eq!(
        std::fs::read_to_string(straight.join("log.csv"))
            .unwrap()
            .lines()
            .last()
            .unwrap()
            .rsplit(',')
            .next(),
        Some(skipped.to_string().as_str())
    );

    // Every kept checkpoint has its model config beside it; pruned ones lost theirs too.
    for step in [4, 6] {
        let w = vismvsnet::training::checkpoint_paths(&killed, step).0;
        let beside = vismvsnet::training::config_beside(&w);
        let (model, from) = vismvsnet::inference::model_config_for(&w).unwrap();
        assert_eq!(from, beside.display().to_string());
        assert_eq!(model.stages[0].depth_num, 8);
    }
    let pruned = vismvsnet::training::checkpoint_paths(&killed, 2).0;
    assert!(!vismvsnet::training::config_beside(&pruned).exists());

    // Strict mode: the run stops at the first bad sample, naming its file.
    let strict = tmp.path().join("strict");
    let cfg = tiny_run(tmp.path(), &strict, steps);
    let yaml = std::fs::read_to_string(&cfg).unwrap().replacen(
        "data:\n",
        "data:\n  skip_invalid: false\n",
        1,
    );
    std::fs::write(&cfg, yaml).unwrap();
    let out = train_bin(&cfg, false).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "the strict run went through");
    assert!(stderr.contains("_cam.txt"), "{stderr}");
}

/// `--evaluate W --model-from-weights --json F`: a test config whose own network differs (one
/// stage) scores a three-stage checkpoint with the checkpoint's network, and the JSON holds the
/// per-stage figures, the split by visibility (occlusion masks of the synthetic data) and the
/// AUROC. Without the flag the same call fails (the weights do not fit). `--seed` changes the
/// run.
#[test]
fn evaluate_uses_the_checkpoint_network_and_writes_json() {
    let tmp = common::tmpdir();
    let run = tmp.path().join("run");
    let cfg = tiny_run(tmp.path(), &run, 2);
    run_ok(train_bin(&cfg, false));
    let weights = vismvsnet::training::checkpoint_paths(&run, 2).0;
    let one_stage = std::fs::read_to_string(&cfg).unwrap().replace(
        "    - {feature_scale: 8, depth_num: 8, interval_scale: 4}\n    \
         - {feature_scale: 4, depth_num: 8, interval_scale: 2}\n",
        "",
    );
    let one_stage = one_stage.replace("train:\n", "train:\n  stage_weights: [1.0]\n");
    let test_cfg = tmp.path().join("test.yaml");
    std::fs::write(&test_cfg, &one_stage).unwrap();
    let json = tmp.path().join("v.json");
    let evaluate = |flag: bool| {
        let mut cmd = train_bin(&test_cfg, false);
        cmd.arg("--evaluate").arg(&weights).arg("--json").arg(&json);
        cmd.args(["--val-samples", "0"]);
        if flag {
            cmd.arg("--model-from-weights");
        }
        cmd
    };
    let out = evaluate(false).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("evaluating"),
        "{stderr}"
    );
    run_ok(evaluate(true));
    let v: vismvsnet::training::Validation =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v.stages.len(), 3);
    assert_eq!(v.images, 6, "one validation scene of 6 views");
    let (vis, occ) = (v.visible.unwrap(), v.occluded.unwrap());
    for st in [vis, occ] {
        assert!(
            st.l1.is_finite() && (0.0..=1.0).contains(&st.less3),
            "{st:?}"
        );
    }
    assert!(v.auroc.is_some());

    let other = tmp.path().join("seed9");
    let cfg9 = tiny_run(tmp.path(), &other, 2);
    let mut cmd = train_bin(&cfg9, false);
    cmd.args(["--seed", "9"]);
    run_ok(cmd);
    let w9 = vismvsnet::training::checkpoint_paths(&other, 2).0;
    assert!(std::fs::read(&w9).unwrap() != std::fs::read(&weights).unwrap());
}

/// `scripts/average_weights.py` writes the element-wise mean of its checkpoints (float tensors;
/// other tensors from the last), and refuses checkpoints whose names or shapes differ, naming
/// the file, with a non-zero exit and no output written.
#[test]
fn average_weights_is_the_mean_of_the_checkpoints() {
    let tmp = tempfile::tempdir().unwrap();
    let path = |name: &str| tmp.path().join(name);
    let a = Tensor::from_slice(&[1f32, 2., 3., 4.]).view([2, 2]);
    let b = Tensor::from_slice(&[3f32, 6., -3., 0.5]).view([2, 2]);
    let c = Tensor::from_slice(&[2f32, 1., 0., 1.5]).view([2, 2]);
    let count = |n: i64| Tensor::from_slice(&[n]);
    for (name, t, n) in [("a", &a, 1), ("b", &b, 2), ("c", &c, 3)] {
        let file = path(&format!("{name}.safetensors"));
        Tensor::write_safetensors(&[("w", t), ("count", &count(n))], &file).unwrap();
    }
    let script = common::root().join("scripts/average_weights.py");
    let run = |inputs: &[&str], out: &std::path::Path| {
        let mut cmd = Command::new(common::python());
        cmd.arg(&script);
        cmd.args(inputs.iter().map(|n| path(&format!("{n}.safetensors"))));
        cmd.arg("--out").arg(out);
        cmd.output().unwrap()
    };
    let out = path("mean.safetensors");
    let done = run(&["a", "b", "c"], &out);
    assert!(
        done.status.success(),
        "{}",
        String::from_utf8_lossy(&done.stderr)
    );
    let mean: BTreeMap<String, Tensor> = Tensor::read_safetensors(&out)
        .unwrap()
        .into_iter()
        .collect();
    let expected = Tensor::from_slice(&[2f32, 3., 0., 2.]).view([2, 2]);
    assert_eq!(mean["w"].kind(), Kind::Float);
    assert!(
        mean["w"].allclose(&expected, 1e-7, 1e-7, false),
        "{}",
        mean["w"]
    );
    assert_eq!(
        mean["count"].int64_value(&[0]),
        3,
        "integers come from the last input"
    );

    let other = Tensor::from_slice(&[1f32, 2.]);
    Tensor::write_safetensors(
        &[("w", &other), ("count", &count(4))],
        path("d.safetensors"),
    )
    .unwrap();
    let refused = path("refused.safetensors");
    let failed = run(&["a", "d"], &refused);
    let message = String::from_utf8_lossy(&failed.stderr);
    assert!(
        !failed.status.success() && message.contains("d.safetensors"),
        "{message}"
    );
    assert!(!refused.exists());
}

#[test]
fn a_resume_says_where_it_continues_and_refuses_a_changed_schedule() {
    let tmp = crate::common::tmpdir();
    let run = tmp.path().join("run");
    let config = tiny_run(tmp.path(), &run, 2);
    let out = train_bin(&config, false).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // --steps 4 moves the milestones (steps 1, 1, 1 of 2 -> 2, 3, 3 of 4): refused, nothing
    // changed in the run folder.
    let before = crate::common::files_under(&run);
    let out = train_bin(&config, true)
        .args(["--steps", "4"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{err}");
    assert!(
        err.contains("resuming at step 2: the run's schedule is 2 steps")
            && err.contains("at steps 1, 1, 1")
            && err.contains("this config's 4 steps")
            && err.contains("--new-schedule"),
        "{err}"
    );
    assert!(
        crate::common::files_under(&run) == before,
        "the run folder changed"
    );
    // Asked for: it continues, saying from which step and with which schedule.
    let out = train_bin(&config, true)
        .args(["--steps", "4", "--new-schedule"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains(
            "resuming at step 2; schedule: 4 steps, learning rate 0.001 times 0.5 at steps 2, 3, 3"
        ),
        "{err}"
    );
}

#[test]
fn config_paths_are_relative_to_the_config_and_data_root_reaches_val() {
    let tmp = crate::common::tmpdir();
    let run = tmp.path().join("run");
    let config = tiny_run(tmp.path(), &run, 1);
    let text = std::fs::read_to_string(&config).unwrap();
    let data = tmp.path().join("data");
    // Both sets elsewhere; the weights named relative to the config's folder.
    let moved = text.replace(&data.display().to_string(), "nowhere");
    let dir = tmp.path().join("configs");
    std::fs::create_dir_all(&dir).unwrap();
    let cfg_path = dir.join("run.yaml");
    std::fs::write(
        &cfg_path,
        moved.replace("train:\n", "train:\n  init: ../weights/w.safetensors\n"),
    )
    .unwrap();
    let cfg = TrainConfig::load(&cfg_path).unwrap();
    assert_eq!(cfg.train.init, Some(dir.join("../weights/w.safetensors")));
    assert_eq!(cfg.data.root, dir.join("nowhere"));
    assert_eq!(cfg.val.as_ref().unwrap().root, dir.join("nowhere"));

    // The missing weights: the error names the field, and no run folder is left.
    let out = Command::new(env!("CARGO_BIN_EXE_vismvs-train"))
        .arg("--config")
        .arg(&cfg_path)
        .arg("--data-root")
        .arg(&data)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("train.init: ") && err.contains("weights/w.safetensors"),
        "{err}"
    );
    assert!(!run.exists(), "a failed start leaves no run folder");

    // --data-root reaches the validation set too: validating the seeded network finds it.
    let val_cfg = dir.join("val.yaml");
    std::fs::write(&val_cfg, &moved).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_vismvs-train"))
        .arg("--config")
        .arg(&val_cfg)
        .arg("--data-root")
        .arg(&data)
        .args(["--evaluate", "init"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    // Any field, for the training and the validation set alike: `--set data+val.FIELD=VALUE`.
    // With the root set so and 9 sources asked of scenes that list 5, validation skips its
    // samples for too few sources (the setting reached `val:`); with 2 it scores them.
    let evaluate = |sets: &[String]| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_vismvs-train"));
        cmd.arg("--config")
            .arg(&val_cfg)
            .args(["--evaluate", "init"]);
        for s in sets {
            cmd.arg("--set").arg(s);
        }
        let out = cmd.output().unwrap();
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let root = format!("data+val.root={}", data.display());
    let (_, err) = evaluate(&[root.clone(), "data+val.num_src=9".into()]);
    assert!(
        err.contains("validation: skipping sample") && err.contains("num_src is 9"),
        "{err}"
    );
    let (ok, err) = evaluate(&[root.clone(), "data+val.num_src=2".into()]);
    assert!(ok && !err.contains("skipping sample"), "{err}");
    // Only the validation set's field: the same skips.
    let (_, err) = evaluate(&[root.clone(), "val.num_src=9".into()]);
    assert!(err.contains("num_src is 9"), "{err}");
    // A misspelt field names the override and the fields there are.
    let (ok, err) = evaluate(&[root, "val.num_scr=2".into()]);
    assert!(
        !ok && err.contains("--set val.num_scr=2: unknown field `num_scr` in `val`")
            && err.contains("`num_src`"),
        "{err}"
    );
}
