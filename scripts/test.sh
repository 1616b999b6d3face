#!/usr/bin/env bash
# The whole test suite: set-up (idempotent), lint gates, Rust unit + integration tests
# (the integration tests include the PyTorch parity tests, which call .venv/bin/python).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
t0=$(date +%s)
cargo fmt --check
cargo build --all-targets
cargo test --all-targets -- --test-threads=2
echo "tests: passed in $(( $(date +%s) - t0 )) s"
