//! Links the project's libtorch so binaries and tests run with nothing exported.
//!
//! torch-sys emits no rpath, so this emits the rpath of `$LIBTORCH/lib`. rustc links with
//! `--as-needed`, which drops libtorch_cuda (and with it CUDA support) from every binary; that is
//! kept on purpose: `runtime::load_cuda` opens libtorch_cuda at run time from the folder this
//! passes in `VISMVS_LIBTORCH_LIB`, only when a network is to run on CUDA. It also compiles the
//! C++ shim that makes the crate's large-block pool libtorch's CPU allocator (`csrc/cpu_allocator.cpp`,
//! src/runtime/large_blocks.rs) against the same libtorch's headers.
use std::path::{Path, PathBuf};

/// The libtorch release each supported tch release is built for (tch's own `TORCH_VERSION`):
/// Cargo.toml uses 0.26; scripts/build_gpu_binaries.sh builds a copy of the manifest with 0.24 for
/// the PyTorch 2.11.0 of the GPU machines (docs/gpu.md).
const LIBTORCH_OF_TCH: [(&str, &str); 2] = [("0.26", "2.13.0"), ("0.24", "2.11.0")];

/// The tch version requirement of the manifest in `dir` (the `tch = "X"` line).
fn tch_requirement(dir: &Path) -> String {
    let manifest = dir.join("Cargo.toml");
    let text = std::fs::read_to_string(&manifest)
        .unwrap_or_else(|e| panic!("cannot read {}: {e}", manifest.display()));
    text.lines()
        .find_map(|l| {
            let rest = l
                .trim()
                .strip_prefix("tch")?
                .trim_start()
                .strip_prefix('=')?;
            Some(rest.trim().trim_matches('"').to_owned())
        })
        .unwrap_or_else(|| panic!("{}: no `tch = \"...\"` line", manifest.display()))
}

fn main() {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=csrc/cpu_allocator.cpp");
    println!("cargo:rerun-if-changed=Cargo.toml");
    let manifest_dir = PathBuf::from(std::env::var_os("CARGO_MANIFEST_DIR").expect("set by cargo"));
    let tch = tch_requirement(&manifest_dir);
    let Some(&(_, expected)) = LIBTORCH_OF_TCH.iter().find(|(t, _)| *t == tch) else {
        panic!("Cargo.toml asks for tch {tch}, for which build.rs knows no libtorch version (LIBTORCH_OF_TCH)");
    };
    let Some(root) = std::env::var_os("LIBTORCH").map(PathBuf::from) else {
        panic!("LIBTORCH is not set: run scripts/setup.sh (it makes .venv and .cargo/config.toml points there)");
    };
    let lib = root.join("lib");
    if !lib.join("libtorch_cpu.so").exists() {
        panic!(
            "no libtorch at {} (lib/libtorch_cpu.so missing): run scripts/setup.sh",
            root.display()
        );
    }
    // A pip torch has version.py; a plain libtorch zip has build-version.
    let version = std::fs::read_to_string(root.join("version.py"))
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("__version__"))
                .and_then(|l| l.split('\'').nth(1).map(str::to_owned))
        })
        .or_else(|| std::fs::read_to_string(root.join("build-version")).ok());
    match version {
        Some(v) if v.trim().starts_with(expected) => {}
        Some(v) => panic!(
            "libtorch at {} is version {}, but tch {tch} needs {expected}: run scripts/setup.sh",
            root.display(),
            v.trim()
        ),
        None => panic!(
            "cannot read the libtorch version at {} (no version.py or build-version)",
            root.display()
        ),
    }
    // c10's headers only; nothing of the shim's interface crosses the std::string ABI.
    cc::Build::new()
        .cpp(true)
        .std("c++17")
        .include(root.join("include"))
        .file("csrc/cpu_allocator.cpp")
        .compile("vismvs_cpu_allocator");
    println!("cargo:rustc-link-search=native={}", lib.display());
    println!("cargo:rustc-link-lib=dylib=c10");
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
    // No binary links libtorch_cuda: loading it and the CUDA libraries it pulls in costs 0.14 s
    // of every start and 0.35 GiB of memory even without a GPU. `runtime::load_cuda` opens it
    // from here when a network is asked to run on CUDA (`device: cuda` or `auto`).
    println!("cargo:rustc-env=VISMVS_LIBTORCH_LIB={}", lib.display());
}
