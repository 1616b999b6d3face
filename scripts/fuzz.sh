#!/usr/bin/env bash
# Fuzzes every file-format parser: scripts/fuzz.sh [seconds per target, default 60] [target...]
# Targets: pfm cam pair ply colmap config (fuzz/fuzz_targets). Uses cargo-fuzz (libFuzzer) on a
# nightly toolchain, installing cargo-fuzz if missing; without nightly it falls back to the
# fuzz/ random_fuzz driver (seeded random and mutated-valid inputs). Not part of the test suite.
# Crashes are kept in fuzz/artifacts/<target>/; the valid starting inputs are fuzz/seeds/<target>/.
set -euo pipefail
cd "$(dirname "$0")/../fuzz"
seconds="${1:-60}"
shift || true
targets=("$@")
[ ${#targets[@]} -eq 0 ] && targets=(pfm cam pair ply colmap config)

# The fuzz binaries link the project's libtorch (tch) but do not get the main crate's rpath.
export LD_LIBRARY_PATH="$PWD/../.venv/lib/python3.11/site-packages/torch/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"

have_nightly() { rustup toolchain list 2>/dev/null | grep -q '^nightly' || rustup toolchain install nightly --profile minimal >/dev/null 2>&1; }

if have_nightly && { cargo fuzz --version >/dev/null 2>&1 || cargo install cargo-fuzz --locked; }; then
    status=0
    for t in "${targets[@]}"; do
        mkdir -p "corpus/$t" artifacts
        echo "== $t: cargo-fuzz for ${seconds}s"
        # No sanitizer: the parsers are safe Rust, so a bug shows as a panic, and ASan would make
        # the (large) instrumented build of tch and its dependencies much slower. Debug assertions
        # turn integer overflow into a panic.
        if cargo +nightly fuzz run --sanitizer none --debug-assertions "$t" "corpus/$t" "seeds/$t" -- \
            -max_total_time="$seconds" -max_len=4096 -print_final_stats=1 2>"artifacts/$t.log"; then
            grep -E '^(#[0-9]+ +DONE|stat::number_of_executed_units|Done)' "artifacts/$t.log" | tail -2 || true
            echo "$t: ok, no crash (log fuzz/artifacts/$t.log)"
        else
            tail -30 "artifacts/$t.log"
            echo "$t: CRASH (see fuzz/artifacts/$t/, log fuzz/artifacts/$t.log)"
            status=1
        fi
    done
    exit $status
else
    echo "no nightly toolchain / cargo-fuzz: using the random_fuzz fallback driver"
    # The main build directory: most of the dependencies are already compiled there.
    CARGO_TARGET_DIR=../target cargo run --no-default-features --bin random_fuzz -- "$seconds" "${targets[@]}"
fi
