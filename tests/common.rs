//! Helpers shared by the integration tests.
#![allow(dead_code)]
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The project root (where Cargo.toml is).
pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The project's Python (the venv made by scripts/setup.sh).
pub fn python() -> PathBuf {
    root().join(".venv/bin/python")
}

/// A fresh temporary directory, removed when dropped.
pub fn tmpdir() -> tempfile::TempDir {
    tempfile::tempdir().expect("create a temporary directory")
}

/// Every file under `root` (recursively), by its path relative to `root`, with its bytes.
pub fn files_under(root: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    let mut out = BTreeMap::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(root).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

/// Runs the binary `bin` with `args` (strings and paths alike: `&[&"--config", &path]`); its exit
/// code and its stderr (stdout is discarded).
pub fn run_bin(bin: &str, args: &[&dyn AsRef<std::ffi::OsStr>]) -> (Option<i32>, String) {
    let out = std::process::Command::new(bin)
        .args(args.iter().map(|a| a.as_ref()))
        .stdout(std::process::Stdio::null())
        .output()
        .unwrap_or_else(|e| panic!("cannot start {bin}: {e}"));
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}
