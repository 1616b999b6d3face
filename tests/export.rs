//! `vismvs-export`: the traced TorchScript, loaded by Python's torch.jit.load, gives the Rust
//! eager output (and the PyTorch reference's) on a parity fixture and `vismvs-infer`'s maps on a
//! rendered scene, holds only operators with CUDA kernels and no device constant. Tolerance
//! 1e-4 max abs diff.
use std::path::Path;
use std::process::Command;

use tch::{nn, Device, Tensor};
use vismvsnet::checkpoint::load_weights;
use vismvsnet::data::Layout;
use vismvsnet::export::{export_torchscript, stack_outputs, ExportShape};
use vismvsnet::inference::{self, InferConfig, Network, OutputNames};
use vismvsnet::io::pfm::read_pfm_map;
use vismvsnet::model::{Kernels, ModelConfig, StageSpec, VisMvsNet, VolumeFusion};
use vismvsnet::synth::{render_scene, SceneConfig};

use super::common;
use super::parity::{fixtures, read, CaseConfig};

#[test]
fn torchscript_runs_in_python_and_matches_rust_eager() {
    let case = fixtures().join("eval_visibility");
    let cfg = CaseConfig::read(&case);
    let model_cfg = cfg.model_config();
    let dir = common::tmpdir();
    // The weights with their model config beside them, as training saves a checkpoint.
    let weights = dir.path().join("weights.safetensors");
    std::fs::copy(case.join("weights.safetensors"), &weights).unwrap();
    std::fs::write(
        weights.with_extension("yaml"),
        format!(
            "model:\n{}",
            indent(&serde_yaml_ng::to_string(&model_cfg).unwrap())
        ),
    )
    .unwrap();
    let depth_nums: Vec<String> = model_cfg
        .stages
        .iter()
        .map(|s| s.depth_num.to_string())
        .collect();
    let inputs = read(&case.join("inputs.safetensors"));
    let images = &inputs["images"];
    let s = images.size();
    let model = dir.path().join("model.pt");
    let status = Command::new(env!("CARGO_BIN_EXE_vismvs-export"))
        .arg("--checkpoint")
        .arg(&weights)
        .arg("--out")
        .arg(&model)
        .args([
            "--num-src",
            &(s[1] - 1).to_string(),
            "--height",
            &s[3].to_string(),
            "--width",
            &s[4].to_string(),
            "--depth-nums",
            &depth_nums.join(","),
        ])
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

/// The export needs libtorch's operations only (a network on the fast CPU kernels is refused),
/// input sizes that are multiples of 16 and stages that match the network.
#[test]
fn export_rejects_fast_kernels_bad_shapes_and_mismatched_stages() {
    let cfg = ModelConfig {
        stages: ModelConfig::single_stage(8),
        fusion: VolumeFusion::Average,
    };
    let network = |kernels: Kernels, stages: Vec<StageSpec>| {
        let vs = nn::VarStore::new(Device::Cpu);
        let net = VisMvsNet::with_kernels(&vs.root(), &cfg, kernels);
        Network {
            vs,
            net,
            model_cfg: cfg.clone(),
            model_source: "test".into(),
            stages,
        }
    };
    let dir = common::tmpdir();
    let out = dir.path().join("m.pt");
    let good = ExportShape {
        num_src: 2,
        height: 64,
        width: 80,
    };
    let e = export_torchscript(
        &mut network(Kernels::FastCpu, cfg.stages.clone()),
        &good,
        &out,
    )
    .unwrap_err();
    assert!(e.to_string().contains("Kernels::Reference"), "{e}");
    let bad = ExportShape {
        height: 60,
        ..good.clone()
    };
    let mut reference = network(Kernels::Reference, cfg.stages.clone());
    assert!(export_torchscript(&mut reference, &bad, &out).is_err());
    let wrong = vec![StageSpec::new(8, 8, 4.0)];
    assert!(export_torchscript(&mut network(Kernels::Reference, wrong), &good, &out).is_err());
    assert!(!out.exists());
    export_torchscript(&mut reference, &good, &out).unwrap();
    assert!(out.exists());
}

/// The README's export command on the shipped checkpoint gives the network `vismvs-infer` runs:
/// on a rendered scene, the file loaded in PyTorch maps the inputs inference builds for a view
/// to inference's depth and probability maps (1e-4), and every operator of its graph has a CUDA
/// kernel, with no device constant.
#[test]
fn the_exported_checkpoint_equals_vismvs_infer_and_holds_only_cuda_ready_operators() {
    let ckpt = common::root().join("checkpoints/vismvsnet-synth.safetensors");
    let dir = common::tmpdir();
    let (w, h) = (64, 48);
    let scene = dir.path().join("scene");
    let scene_cfg = SceneConfig {
        views: 4,
        width: w,
        height: h,
        supersampling: 1,
        pair_samples_per_view: 128,
        ..SceneConfig::default()
    };
    render_scene(&scene_cfg, 31, &scene).unwrap();
    let cfg = InferConfig {
        data: scene.clone(),
        layout: Layout::Blended,
        checkpoint: ckpt.clone(),
        out: dir.path().join("out"),
        num_src: Some(2),
        views: Some(vec![0]),
        threads: 1,
        ..InferConfig::default()
    };
    let summary = inference::run(&cfg, &mut |_| {}).unwrap();
    assert_eq!(summary.views_done, 1, "{:?}", summary.views_failed);
    let names = OutputNames::new(&cfg.out, 3);
    let map = |p: &Path| {
        let m = read_pfm_map(p).unwrap();
        let (mw, mh) = (m.width() as i64, m.height() as i64);
        Tensor::from_slice(&m.into_vec()).view([1, 1, mh, mw])
    };
    let mut maps = vec![map(&names.depth(0))];
    maps.extend(names.probs(0).iter().map(|p| map(p)));
    let expected = Tensor::cat(&maps, 1);
    let (images, cams) = inference::view_inputs(&cfg, 0).unwrap();
    assert_eq!(images.size(), [1, 3, 3, h as i64, w as i64]);
    let inputs = dir.path().join("inputs.safetensors");
    Tensor::write_safetensors(&[("images", &images), ("cams", &cams)], &inputs).unwrap();
    let expected_path = dir.path().join("expected.safetensors");
    Tensor::write_safetensors(&[("output", &expected)], &expected_path).unwrap();

    let model = dir.path().join("model.pt");
    let status = Command::new(env!("CARGO_BIN_EXE_vismvs-export"))
        .arg("--checkpoint")
        .arg(&ckpt)
        .arg("--out")
        .arg(&model)
        .args(["--num-src", "2", "--height", "48", "--width", "64"])
        .status()
        .unwrap();
    assert!(status.success());
    let python = |script: &str, args: &[&Path]| {
        let out = Command::new(common::python())
            .arg(common::root().join(script))
            .args(args)
            .args(if script.ends_with("check_torchscript.py") {
                &["--tol", "1e-4"][..]
            } else {
                &[][..]
            })
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stdout).to_string()
            + &String::from_utf8_lossy(&out.stderr);
        eprintln!("{script}: {text}");
        assert!(out.status.success(), "{script}: {text}");
        text
    };
    python(
        "tests/parity/check_torchscript.py",
        &[&model, &inputs, &expected_path],
    );
    let ops = python("tests/parity/check_torchscript_portable.py", &[&model]);
    assert!(ops.contains("aten::_convolution") || ops.contains("aten::convolution"));
}

/// The portability check finds what it looks for: a file traced with an operator that has only
/// a CPU kernel and a device constant fails it.
#[test]
fn the_portability_check_catches_cpu_only_operators_and_device_constants() {
    let dir = common::tmpdir();
    let model = dir.path().join("cpu_only.pt");
    let x = Tensor::ones([4], (tch::Kind::Float, Device::Cpu));
    let m = tch::CModule::create_by_tracing("CpuOnly", "forward", &[x], &mut |inputs| {
        let mut a = inputs[0].copy();
        let _ = a.internal_add_relu_(&inputs[0]);
        vec![a + Tensor::arange(4, (tch::Kind::Float, Device::Cpu))]
    })
    .unwrap();
    m.save(&model).unwrap();
    let out = Command::new(common::python())
        .arg(common::root().join("tests/parity/check_torchscript_portable.py"))
        .arg(&model)
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(text.contains("aten::_add_relu_"), "{text}");
    assert!(text.contains("device constant"), "{text}");
}

fn indent(s: &str) -> String {
    s.lines().map(|l| format!("  {l}\n")).collect()
}
