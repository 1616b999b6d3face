//! `scripts/gpu_check.sh --dry-run`: the GPU check with the CPU in place of CUDA, at tiny sizes,
//! with this build's binaries, so that the check a GPU session runs cannot rot unseen. The report
//! must hold every part, every comparison passed, and a Rust-over-PyTorch ratio per timed case.
use std::path::{Path, PathBuf};
use std::process::Command;

use super::common;

/// This build's `examples/bench_model` (the timing binary of the check), built here when missing:
/// `cargo test --test main` builds the binaries the tests name but no example. The build takes
/// the test binary's profile and target folder, so it reuses the library already built.
fn bench_model(bin_dir: &Path) -> PathBuf {
    let exe = bin_dir.join("examples/bench_model");
    if exe.exists() {
        return exe;
    }
    let cargo = std::env::var_os("CARGO").unwrap_or_else(|| "cargo".into());
    let release = bin_dir.file_name().is_some_and(|n| n == "release");
    let target = bin_dir
        .parent()
        .expect("the binaries' folder is target/<profile>");
    let status = Command::new(cargo)
        .args([
            "build",
            "--quiet",
            "--example",
            "bench_model",
            "--manifest-path",
        ])
        .arg(common::root().join("Cargo.toml"))
        .arg("--target-dir")
        .arg(target)
        .args(if release { &["--release"][..] } else { &[][..] })
        .status()
        .expect("run cargo build --example bench_model");
    assert!(status.success(), "cargo build --example bench_model");
    exe
}

#[test]
fn gpu_check_dry_run_passes_every_comparison() {
    let infer = PathBuf::from(env!("CARGO_BIN_EXE_vismvs-infer"));
    let bin_dir = infer.parent().unwrap().to_path_buf();
    let bench = bench_model(&bin_dir);
    let out = common::tmpdir();
    let run = Command::new("bash")
        .arg(common::root().join("scripts/gpu_check.sh"))
        .arg("--dry-run")
        .arg(out.path())
        .env("VISMVS_BIN_DIR", &bin_dir)
        .env("VISMVS_BENCH", &bench)
        .env("PYTHON", common::python())
        .output()
        .unwrap();
    let log = std::fs::read_to_string(out.path().join("gpu_check.log")).unwrap_or_default();
    assert!(
        run.status.success(),
        "gpu_check.sh --dry-run failed:\n{log}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let text = std::fs::read_to_string(out.path().join("gpu_check.json")).unwrap();
    let report: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(report["passed"], true, "{text}");
    assert_eq!(report["dry_run"], true);
    assert_eq!(report["device"], "cpu");
    assert_eq!(report["failed_steps"], serde_json::json!([]), "{log}");
    assert_eq!(report["missing_parts"], serde_json::json!([]), "{text}");
    for part in [
        "machine",
        "infer_fp32",
        "infer_tf32",
        "train",
        "bench_ref",
        "torchscript",
    ] {
        assert_eq!(report[part]["passed"], true, "{part}: {}", report[part]);
    }
    // CPU against CPU: the same binary and threads, so the maps agree exactly; the training
    // runs share their data order, so their first losses too.
    assert_eq!(report["infer_fp32"]["depth_rel"]["max"], 0.0);
    assert_eq!(report["train"]["first_loss_rel_diff"], 0.0);
    let first = report["train"]["first_loss"].as_f64().unwrap();
    assert!(first.is_finite() && first > 0.0, "{first}");
    // The exported file in PyTorch against the Rust network, on the same inputs.
    let ts = report["torchscript"]["depth_rel_max"].as_f64().unwrap();
    assert!(ts <= 1e-4, "torchscript depth rel {ts}");
    let ratios = report["ratios"].as_array().unwrap();
    let cases: Vec<&str> = ratios.iter().map(|r| r["case"].as_str().unwrap()).collect();
    assert_eq!(
        cases,
        [
            "eval:2:16,8,4:64x48",
            "eval:3:16,8,4:80x64",
            "train:2:8,8,4:64x48"
        ]
    );
    for r in ratios {
        let x = r["rust_over_torch"].as_f64().unwrap();
        assert!(x.is_finite() && x > 0.0, "{r}");
    }
}
