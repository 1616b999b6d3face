//! `cuda:N` devices: every place that takes a device (vismvs-infer's and vismvs-export's
//! `--device`, a training config's `device:`) reads `cuda:1` and asks libtorch for GPU 1, which
//! on a machine without it is an error naming the device.
use std::process::Command;

use vismvsnet::runtime::DeviceKind;
use vismvsnet::training::TrainConfig;

use super::common;

/// The error a run gives for GPU 1 where there is none (here: no GPU at all, or only one).
fn assert_names_cuda_1(what: &str, out: &std::process::Output) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    if tch::Cuda::device_count() > 1 {
        return;
    }
    assert!(!out.status.success(), "{what} ran without GPU 1");
    assert!(stderr.contains("device cuda:1"), "{what}: {stderr}");
}

#[test]
fn cuda_1_reaches_the_device_in_infer_export_and_training() {
    let dir = common::tmpdir();
    let ckpt = common::root().join("checkpoints/vismvsnet-synth.safetensors");
    let out = Command::new(env!("CARGO_BIN_EXE_vismvs-export"))
        .arg("--checkpoint")
        .arg(&ckpt)
        .arg("--out")
        .arg(dir.path().join("m.pt"))
        .args(["--num-src", "2", "--height", "64", "--width", "64"])
        .args(["--device", "cuda:1"])
        .output()
        .unwrap();
    assert_names_cuda_1("vismvs-export", &out);
    assert!(!dir.path().join("m.pt").exists());

    let out = Command::new(env!("CARGO_BIN_EXE_vismvs-infer"))
        .arg("--data")
        .arg(dir.path())
        .arg("--checkpoint")
        .arg(&ckpt)
        .arg("--out")
        .arg(dir.path().join("out"))
        .args(["--device", "cuda:1"])
        .output()
        .unwrap();
    assert_names_cuda_1("vismvs-infer", &out);

    // A training config with `device: cuda:1`.
    let text = std::fs::read_to_string(common::root().join("configs/train/synth_test.yaml"))
        .unwrap()
        .replace("device: cpu", "device: cuda:1")
        .replace(
            "runs/synth_test",
            &dir.path().join("run").display().to_string(),
        );
    let path = dir.path().join("train.yaml");
    std::fs::write(&path, &text).unwrap();
    let cfg = TrainConfig::load(&path).unwrap();
    assert_eq!(cfg.train.device, DeviceKind::Cuda(1));
    if tch::Cuda::device_count() <= 1 {
        let e = vismvsnet::training::train(&cfg, false, &mut |_| {}).unwrap_err();
        assert!(e.to_string().contains("device cuda:1"), "{e}");
    }

    // A flag that is not a device says what is.
    let out = Command::new(env!("CARGO_BIN_EXE_vismvs-export"))
        .args(["--checkpoint", "x", "--out", "y", "--num-src", "1"])
        .args(["--height", "16", "--width", "16", "--device", "gpu1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("cuda:N"), "{stderr}");
}
