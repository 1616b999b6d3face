#!/usr/bin/env bash
# The whole test suite, on a fresh machine too: set-up (idempotent: PyTorch 2.13.0 in .venv, COLMAP
# from Debian), the lint gates, then the Rust unit and integration tests. The integration tests
# include the PyTorch parity tests (they run tests/parity/*.py with .venv/bin/python) and the tests
# against the real COLMAP.
set -euo pipefail
cd "$(dirname "$0")/.."
t0=$(date +%s)
bash scripts/setup.sh
bash scripts/install_colmap.sh
echo "== python reference self-test" >&2
.venv/bin/python tests/parity/test_reference.py
.venv/bin/python tests/scripts/test_fit_curve.py
.venv/bin/python tests/scripts/test_lint_doc_comments.py
echo "== format and lints" >&2
.venv/bin/python scripts/lint_doc_comments.py src tests
cargo fmt --check
cargo clippy --all-targets -- -D warnings
RUSTDOCFLAGS="-D warnings" cargo doc --no-deps --quiet
echo "== tests" >&2
cargo test --all-targets -- --test-threads=2
echo "tests: passed in $(( $(date +%s) - t0 )) s" >&2
