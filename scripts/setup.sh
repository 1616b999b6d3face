#!/usr/bin/env bash
# Idempotent set-up: PyTorch 2.13.0 (+ numpy, and SciPy for the tests' MAT-files and the DTU
# evaluation's reference) in the project-local .venv. Its libtorch is the one tch builds against
# (.cargo/config.toml points LIBTORCH there) and the one the Python parity tests use.
# Also makes sure of the build tools the Rust build needs (a C/C++ compiler for tch's shim, `make` for
# jemalloc), installing Debian's build-essential when one is missing.
# A re-run with everything in place returns at once.
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v make >/dev/null 2>&1 || ! command -v cc >/dev/null 2>&1 || ! command -v c++ >/dev/null 2>&1; then
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null 2>&1; then SUDO="sudo"; else
      echo "error: make, cc or c++ is missing and installing them needs root (apt-get install build-essential)" >&2
      exit 1
    fi
  fi
  echo "setup: installing build-essential (make, gcc, g++)" >&2
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends build-essential >/dev/null
fi

TORCH_VERSION=2.13.0
VENV=.venv
STAMP=$VENV/.vismvs-setup-done
# What the stamp records; a change (a new package) makes an existing venv install again.
STAMP_TEXT="torch=$TORCH_VERSION scipy"
TORCH_DIR=$VENV/lib/python3.11/site-packages/torch

if [ -f "$STAMP" ] && [ "$(cat "$STAMP")" = "$STAMP_TEXT" ] && [ -f "$TORCH_DIR/lib/libtorch_cpu.so" ]; then
  exit 0
fi

if ! command -v python3.11 >/dev/null 2>&1 && ! python3 --version 2>&1 | grep -q ' 3\.11\.'; then
  echo "error: scripts/setup.sh needs Python 3.11 (the venv path in .cargo/config.toml assumes it)" >&2
  exit 1
fi
PY=$(command -v python3.11 || command -v python3)

echo "setup: creating $VENV with torch==$TORCH_VERSION (about 2.7 GB download, once)" >&2
[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check --progress-bar off \
  "torch==$TORCH_VERSION" numpy safetensors scipy

got=$("$VENV/bin/python" -c 'import torch; print(torch.__version__.split("+")[0])')
if [ "$got" != "$TORCH_VERSION" ]; then
  echo "error: $VENV has torch $got, expected $TORCH_VERSION" >&2
  exit 1
fi
if [ ! -f "$TORCH_DIR/lib/libtorch_cpu.so" ]; then
  echo "error: $TORCH_DIR/lib/libtorch_cpu.so is missing; delete $VENV and re-run" >&2
  exit 1
fi
echo "$STAMP_TEXT" > "$STAMP"
echo "setup: done ($TORCH_DIR)" >&2
