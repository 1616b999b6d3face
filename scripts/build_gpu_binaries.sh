#!/usr/bin/env bash
# Builds the release binaries for the GPU machines' PyTorch (2.11.0+cu130; docs/gpu.md) into gpu-bin/,
# without touching the main build (tch 0.26, libtorch 2.13.0 of .venv):
#   - .venv-torch211: the PyPI wheel torch==2.11.0 without its dependencies, plus the two CUDA
#     libraries its libtorch_cpu.so needs to load (libcudart, libcupti; nothing else of CUDA);
#   - build-torch211/: a copy of the tree made of symbolic links, whose Cargo.toml is the project's
#     with tch and torch-sys 0.24 (the release built for libtorch 2.11.0), its own Cargo.lock and
#     target/; LIBTORCH points at build-torch211/libtorch, links to the wheel's CPU libraries only, so
#     no binary can link libtorch_cuda (runtime::load_cuda opens it at run time, from the machine's
#     own torch/lib on LD_LIBRARY_PATH);
#   - gpu-bin/: the stripped binaries the GPU check runs (scripts/gpu_check.sh) and BUILD.txt.
# All three are git-ignored. A second run rebuilds only what changed.
#   usage: scripts/build_gpu_binaries.sh            # build gpu-bin/
#          scripts/build_gpu_binaries.sh --test     # build, then the named test subset against this build
#   env: JOBS (cargo -j, default 2), TEST_FILTERS ("parity model export gpu_check": `cargo test --test main F`
#   each)
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
TORCH_VERSION=2.11.0
TCH_VERSION=0.24
VENV=.venv-torch211
BUILD=build-torch211
BIN=gpu-bin
JOBS=${JOBS:-2}
TEST_FILTERS=${TEST_FILTERS:-"parity model export gpu_check"}
RUN_TESTS=0
for a in "$@"; do
    case $a in
        --test) RUN_TESTS=1 ;;
        -h | --help) sed -n '2,16p' "$0"; exit 0 ;;
        *) echo "error: unknown argument $a (expected --test)" >&2; exit 2 ;;
    esac
done

# 1. The wheel's libtorch (headers, libtorch_cpu) and the CUDA runtime libraries libtorch_cpu.so
# names in its DT_NEEDED (it loads them even on a CPU-only machine). Versions: torch 2.11.0's
# requirement cuda-toolkit==13.0.2 pins these two.
SITE=$VENV/lib/python3.11/site-packages
STAMP=$VENV/.vismvs-gpu-done
want="torch=$TORCH_VERSION cudart=13.0.96 cupti=13.0.85"
if [ ! -f "$STAMP" ] || [ "$(cat "$STAMP")" != "$want" ]; then
    PY=$(command -v python3.11 || command -v python3)
    "$PY" -c 'import sys; assert sys.version_info[:2] == (3, 11), sys.version' \
        || { echo "error: $0 needs Python 3.11 (the venv path below assumes it)" >&2; exit 1; }
    [ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
    echo "build_gpu_binaries: torch==$TORCH_VERSION into $VENV (about 0.5 GB download, once)" >&2
    "$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --progress-bar off --no-deps \
        "torch==$TORCH_VERSION" "nvidia-cuda-runtime==13.0.96.*" "nvidia-cuda-cupti==13.0.85.*"
    echo "$want" > "$STAMP"
fi
grep -q "__version__ = '$TORCH_VERSION" "$SITE/torch/version.py" \
    || { echo "error: $SITE/torch is not torch $TORCH_VERSION; delete $VENV and re-run" >&2; exit 1; }

# 2. A libtorch folder with the CPU libraries only (the layout of site-packages is kept, so the
# libraries' own RPATH, $ORIGIN/../../nvidia/cu13/lib, finds the CUDA runtime).
mkdir -p "$BUILD/site/torch/lib"
ln -sfn "$ROOT/$SITE/torch/include" "$BUILD/site/torch/include"
ln -sfn "$ROOT/$SITE/torch/version.py" "$BUILD/site/torch/version.py"
ln -sfn "$ROOT/$SITE/nvidia" "$BUILD/site/nvidia"
for lib in libtorch_cpu.so libtorch.so libc10.so libgomp.so.1; do
    ln -sfn "$ROOT/$SITE/torch/lib/$lib" "$BUILD/site/torch/lib/$lib"
done
ln -sfn site/torch "$BUILD/libtorch"

# 3. The tree, by links, with the manifest's tch and torch-sys at 0.24.
for entry in * .cargo .venv; do
    case $entry in
        Cargo.toml | Cargo.lock | target | "$BUILD" | "$BIN" | "$VENV") continue ;;
    esac
    ln -sfn "$ROOT/$entry" "$BUILD/$entry"
done
sed -E "s/^(tch|torch-sys) = \"0\.26\"/\1 = \"$TCH_VERSION\"/" Cargo.toml > "$BUILD/Cargo.toml.new"
[ "$(grep -cE "^(tch|torch-sys) = \"$TCH_VERSION\"" "$BUILD/Cargo.toml.new")" = 2 ] \
    || { echo "error: Cargo.toml's tch/torch-sys lines are not 'tch = \"0.26\"' / 'torch-sys = \"0.26\"'" >&2; exit 1; }
cmp -s "$BUILD/Cargo.toml.new" "$BUILD/Cargo.toml" 2>/dev/null || mv "$BUILD/Cargo.toml.new" "$BUILD/Cargo.toml"
rm -f "$BUILD/Cargo.toml.new"
# The main lock, from which cargo changes only what tch 0.24 needs.
[ -f "$BUILD/Cargo.lock" ] || cp Cargo.lock "$BUILD/Cargo.lock"

export LIBTORCH=$ROOT/$BUILD/libtorch
export CARGO_TARGET_DIR=$ROOT/$BUILD/target
export CARGO_PROFILE_RELEASE_STRIP=true
cargo_211() { # SUBCOMMAND ARGS...
    (cd "$BUILD" && nice cargo "$1" -j "$JOBS" --manifest-path Cargo.toml "${@:2}")
}

t0=$(date +%s)
BINS=(vismvs-synth vismvs-infer vismvs-train vismvs-export)
cargo_211 build --release $(printf -- '--bin %s ' "${BINS[@]}") --example bench_model
secs=$(( $(date +%s) - t0 ))

# 4. gpu-bin/: the binaries and what they were built from.
mkdir -p "$BIN"
for b in "${BINS[@]}"; do cp "$CARGO_TARGET_DIR/release/$b" "$BIN/$b.tmp" && mv "$BIN/$b.tmp" "$BIN/$b"; done
cp "$CARGO_TARGET_DIR/release/examples/bench_model" "$BIN/bench_model.tmp" && mv "$BIN/bench_model.tmp" "$BIN/bench_model"
for f in "$BIN"/*; do
    if readelf -d "$f" 2>/dev/null | grep -q 'NEEDED.*libtorch_cuda'; then
        echo "error: $f links libtorch_cuda" >&2; exit 1
    fi
done
total=$(du -cb "$BIN"/* | tail -1 | cut -f1)
{
    echo "built $(date -u +%FT%TZ) from $(git rev-parse --short HEAD)$(git diff --quiet HEAD -- src build.rs Cargo.toml examples || echo ' (with uncommitted changes)')"
    echo "libtorch $TORCH_VERSION (PyPI wheel, CPU libraries linked), tch $TCH_VERSION, cargo build ${secs} s"
    echo "run with LD_LIBRARY_PATH=<the machine's torch>/lib (docs/gpu.md)"
    (cd "$BIN" && du -b "${BINS[@]}" bench_model)
    echo "total $total bytes"
} > "$BIN/BUILD.txt"
cat "$BIN/BUILD.txt" >&2
limit=$(( 30 * 1024 * 1024 ))
[ "$total" -le "$limit" ] || { echo "error: $BIN is $total bytes, over its share (30 MiB) of the 64 MiB carried" >&2; exit 1; }

if [ "$RUN_TESTS" = 1 ]; then
    # The release profile shares the crate and its dependencies with the binaries above.
    for f in $TEST_FILTERS; do
        echo "== cargo test --release --test main $f (tch $TCH_VERSION, libtorch $TORCH_VERSION)" >&2
        cargo_211 test --release --test main "$f" -- --test-threads=2
    done
fi
