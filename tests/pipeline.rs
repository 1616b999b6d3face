//! The binaries end to end with a one-stage network (the paper's single-stage ablation): it
//! trains a step, and its checkpoint, used as the trainer wrote it, infers (`flow1` names), fuses,
//! is scored, drawn and exported to COLMAP; the readers find the names themselves.
use std::path::Path;
use std::process::{Command, Output};

use crate::common::tmpdir;

fn bin(name: &str) -> Command {
    let path = match name {
        "train" => env!("CARGO_BIN_EXE_vismvs-train"),
        "infer" => env!("CARGO_BIN_EXE_vismvs-infer"),
        "fuse" => env!("CARGO_BIN_EXE_vismvs-fuse"),
        "eval" => env!("CARGO_BIN_EXE_vismvs-eval"),
        "colmap" => env!("CARGO_BIN_EXE_vismvs-colmap"),
        _ => unreachable!("no binary {name}"),
    };
    Command::new(path)
}

fn ok(cmd: &mut Command) -> Output {
    let out = cmd.output().unwrap();
    assert!(
        out.status.success(),
        "{cmd:?} failed:\n{}\n{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

#[test]
fn a_one_stage_network_trains_infers_fuses_and_evaluates_with_the_binaries() {
    let tmp = tmpdir();
    let data = tmp.path().join("data");
    let scene = vismvsnet::synth::SceneConfig {
        views: 5,
        width: 64,
        height: 64,
        supersampling: 1,
        max_sources: 4,
        pair_samples_per_view: 256,
        ..Default::default()
    };
    let summary = vismvsnet::synth::render_dataset(&scene, 1, 21, &data, &|_| {}).unwrap();
    let run = tmp.path().join("run");
    let cfg = tmp.path().join("one.yaml");
    std::fs::write(
        &cfg,
        format!(
            "model:\n  stages:\n    - {{feature_scale: 4, depth_num: 8, interval_scale: 1}}\n\
             data:\n  root: {d}\n  resize: {{kind: keep}}\n  crop: null\n  num_src: 2\n\
             train:\n  run_dir: {r}\n  steps: 1\n  batch_size: 1\n  threads: 1\n  workers: 0\n  \
             stage_weights: [2.0]\n  checkpoint_every: 1\n",
            d = data.display(),
            r = run.display()
        ),
    )
    .unwrap();
    ok(bin("train").arg("--config").arg(&cfg));
    let (weights, state, _) = vismvsnet::training::checkpoint_paths(&run, 1);

    // The trainer's checkpoint as it is: its config beside it gives the one-stage network.
    let scene_dir = data.join(&summary.training[0]);
    let out = tmp.path().join("depth");
    let infer = |checkpoint: &Path, out: &Path| {
        let mut c = bin("infer");
        c.args(["--layout", "blended", "--num-src", "2", "--threads", "1"])
            .arg("--data")
            .arg(&scene_dir)
            .arg("--checkpoint")
            .arg(checkpoint)
            .arg("--out")
            .arg(out);
        c
    };
    ok(&mut infer(&weights, &out));
    let names = vismvsnet::io::OutputNames::detect(&out).unwrap();
    assert_eq!(names.stages(), 1);
    for v in 0..scene.views {
        assert!(names.depth(v).is_file(), "{}", names.depth(v).display());
        assert!(out.join(format!("{v:08}_flow1_prob.pfm")).is_file());
        assert!(out.join(format!("cam_{v:08}_flow1.txt")).is_file());
    }
    assert!(!out.join("00000000_flow3.pfm").exists());
    let s = json(&out.join("summary.json"));
    assert!(
        s["model_config"]
            .as_str()
            .unwrap()
            .ends_with("step_00000001.yaml"),
        "{s}"
    );

    // Fusion (thresholds low enough for a one-step network) reads flow1 and its one prob map.
    let fused = tmp.path().join("cloud.ply");
    let fsum = tmp.path().join("fuse.json");
    ok(bin("fuse")
        .arg("--data")
        .arg(&out)
        .arg("--pair")
        .arg(scene_dir.join("cams/pair.txt"))
        .arg("--out")
        .arg(&fused)
        .args(["--prob-thresholds", "0,0,0", "--min-consistent", "1"])
        .arg("--summary")
        .arg(&fsum));
    let f = json(&fsum);
    assert_eq!(f["views"].as_array().unwrap().len(), scene.views, "{f}");
    assert!(f["skipped"].as_array().unwrap().is_empty(), "{f}");
    assert!(f["views"][0]["photometric"].as_u64().unwrap() > 0, "{f}");
    assert!(vismvsnet::io::read_ply(&fused).is_ok());

    // Evaluation: one stage, every view, the flow1 uncertainties found for the AUROC.
    let ej = tmp.path().join("eval.json");
    ok(bin("eval")
        .args(["depth", "--pred"])
        .arg(&out)
        .arg("--gt")
        .arg(&scene_dir)
        .arg("--json")
        .arg(&ej));
    let e = json(&ej);
    assert_eq!(e["stages"], 1, "{e}");
    assert_eq!(e["views"].as_array().unwrap().len(), scene.views, "{e}");
    assert_eq!(e["mean"][0][0], 1, "{e}");
    assert!(e["views"][0]["auroc_pairs"].as_u64().unwrap() > 0, "{e}");
    let png = tmp.path().join("overview.png");
    ok(bin("eval")
        .args(["overview", "--views", "0", "--pred"])
        .arg(&out)
        .arg("--gt")
        .arg(&scene_dir)
        .arg("--out")
        .arg(&png));
    assert!(png.is_file());
    let ws = tmp.path().join("ws");
    ok(bin("colmap")
        .arg("export")
        .arg("--depth")
        .arg(&out)
        .arg("--out")
        .arg(&ws));
    assert!(ws
        .join("stereo/depth_maps/00000000.jpg.geometric.bin")
        .is_file());

    // The training state passed as weights: refused in one line saying so.
    let bad = infer(&state, &tmp.path().join("depth_bad"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success());
    assert!(stderr.contains("training-state file"), "{stderr}");
    assert_eq!(stderr.trim().lines().count(), 1, "{stderr}");
}
