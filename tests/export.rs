//! `vismvs-export`: the traced TorchScript, loaded by Python's torch.jit.load, gives the Rust
//! eager output (and the PyTorch reference's) on a parity fixture. Tolerance 1e-4 max abs diff.
use std::process::Command;

use tch::{nn, Device, Tensor};
use vismvsnet::checkpoint::load_weights;
use vismvsnet::export::stack_outputs;
use vismvsnet::model::{ModelConfig, StageSpec, VisMvsNet, VolumeFusion};

use super::common;
use super::parity::{fixtures, read, CaseConfig};

#[test]
fn torchscript_runs_in_python_and_matches_rust_eager() {
    let case = fixtures().join("eval_visibility");
    let cfg = CaseConfig::read(&case);
    let model_cfg = cfg.model_config();
    let dir = common::tmpdir();
    let yaml = dir.path().join("config.yaml");
    std::fs::write(
        &yaml,
        format!(
            "model:\n{}",
            indent(&serde_yaml_ng::to_string(&model_cfg).unwrap())
        ),
    )
    .unwrap();
    let inputs = read(&case.join("inputs.safetensors"));
    let images = &inputs["images"];
    let s = images.size();
    let model = dir.path().join("model.pt");
    let status = Command::new(env!("CARGO_BIN_EXE_vismvs-export"))
        .arg("--checkpoint")
        .arg(case.join("weights.safetensors"))
        .arg("--out")
        .arg(&model)
        .args([
            "--num-src",
            &(s[1] - 1).to_string(),
            "--height",
            &s[3].to_string(),
            "--width",
            &s[4].to_string(),
        ])
        .arg("--config")
        .arg(&yaml)
        .status()
        .unwrap();
    assert!(status.success());

    // Rust eager output on the same inputs, as the checker's `output` key.
    let mut vs = nn::VarStore::new(Device::Cpu);
    let net = VisMvsNet::new(&vs.root(), &model_cfg);
    load_weights(&mut vs, &case.join("weights.safetensors")).unwrap();
    let out = tch::no_grad(|| net.forward_t(images, &inputs["cams"], &model_cfg.stages, false));
    let eager = stack_outputs(&out);
    assert_eq!(eager.size(), [1, 4, s[3] / 2, s[4] / 2]);
    let eager_path = dir.path().join("eager.safetensors");
    Tensor::write_safetensors(&[("output", &eager)], &eager_path).unwrap();

    let check = |expected: &std::path::Path| {
        let status = Command::new(common::python())
            .arg(common::root().join("tests/parity/check_torchscript.py"))
            .arg(&model)
            .arg(case.join("inputs.safetensors"))
            .arg(expected)
            .args(["--tol", "1e-4"])
            .status()
            .unwrap();
        assert!(
            status.success(),
            "check_torchscript.py vs {}",
            expected.display()
        );
    };
    check(&eager_path);
    // The PyTorch reference too (its prob maps are far from a window flip on this fixture).
    check(&case.join("expected.safetensors"));

    // The traced module also runs in Rust, on other cameras than the trace's example.
    let m = tch::CModule::load(&model).unwrap();
    let traced = tch::no_grad(|| m.forward_ts(&[images, &inputs["cams"]]).unwrap());
    let d = f64::try_from((traced - &eager).abs().max()).unwrap();
    assert!(d <= 1e-4, "traced vs eager {d}");
}

#[test]
fn export_rejects_bad_shapes_and_mismatched_stages() {
    let mut vs = nn::VarStore::new(Device::Cpu);
    let cfg = ModelConfig {
        stages: ModelConfig::single_stage(8),
        fusion: VolumeFusion::Average,
    };
    let mut net = VisMvsNet::new(&vs.root(), &cfg);
    let dir = common::tmpdir();
    let out = dir.path().join("m.pt");
    let shape = vismvsnet::export::ExportShape {
        num_src: 2,
        height: 60,
        width: 80,
    };
    assert!(
        vismvsnet::export::export_torchscript(&mut vs, &mut net, &cfg.stages, &shape, &out)
            .is_err()
    );
    let shape = vismvsnet::export::ExportShape {
        num_src: 2,
        height: 64,
        width: 80,
    };
    let wrong = vec![StageSpec::new(8, 8, 4.0)];
    assert!(
        vismvsnet::export::export_torchscript(&mut vs, &mut net, &wrong, &shape, &out).is_err()
    );
    vismvsnet::export::export_torchscript(&mut vs, &mut net, &cfg.stages, &shape, &out).unwrap();
    assert!(out.exists());
}

fn indent(s: &str) -> String {
    s.lines().map(|l| format!("  {l}\n")).collect()
}
