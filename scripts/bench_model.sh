#!/usr/bin/env bash
# Benchmark of the network, Rust against the PyTorch reference (tests/parity/vismvsnet_ref.py, which computes
# the official way) on the same inputs and weights, 2 threads, 640x512:
#   eval (model.eval + no_grad) with 2, 4, 7, 10 source views and 64/32/16 hypotheses: time and peak RSS;
#   a training step (forward + loss + backward) with 3 sources and 32/16/8.
# Each measurement is a fresh process (peak RSS includes one warm-up run), median of $REPEATS runs.
# Both sides keep freed memory (GLIBC_TUNABLES below for Python's glibc malloc; the Rust binary uses jemalloc
# with page decay off, src/runtime.rs),
# which is worth ~2x to either (docs/performance.md). The Rust eval runs in vismvs-infer's memory mode
# (tensors of 64 MiB and more from the large-block pool, src/runtime/large_blocks.rs), the training
# step in vismvs-train's (no pool, every freed page kept: --block-pool-mib 0, MALLOC_CONF=oversize_threshold:0).
# Takes several minutes.
#   usage: scripts/bench_model.sh [OUT.md]
#   env: REPEATS (3), THREADS (2), SOURCES ("2 4 7 10"), SIZE (640x512), PROFILE (release; "dev" reuses the test
#   build: all the time is spent inside libtorch, whose wrapper is unoptimised in both profiles),
#   PRECISIONS ("fp32"; "fp32 bf16" adds a Rust bf16 row per eval case, against the same float32 reference),
#   HIRES (0; 1 adds the Tanks and Temples case, 1920x1056 with 7 sources), TRAIN (1: the training step)
set -euo pipefail
cd "$(dirname "$0")/.."
REPEATS=${REPEATS:-3}
THREADS=${THREADS:-2}
SOURCES=${SOURCES:-"2 4 7 10"}
SIZE=${SIZE:-640x512}
PRECISIONS=${PRECISIONS:-fp32}
HIRES=${HIRES:-0}
TRAIN=${TRAIN:-1}
out=${1:-/dev/stdout}
py=.venv/bin/python
PROFILE=${PROFILE:-release}
if [ "$PROFILE" = dev ]; then
    cargo build --example bench_model
    bench=target/debug/examples/bench_model
else
    cargo build --release --example bench_model
    bench=target/release/examples/bench_model
fi
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
export GLIBC_TUNABLES=glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=68719476736

# The exact inputs and weights bench_ref.py builds (seed 0), written for the Rust side.
write_inputs() { # num_src depth_nums dir height width
    "$py" tests/parity/write_bench_inputs.py "$1" "$2" "$3" "$4" "$5"
}

results="$tmp/results.jsonl"
run_case() { # mode num_src depth_nums WxH
    local mode=$1 n=$2 d=$3 w=${4%x*} h=${4#*x} dir="$tmp/$1-$2-$4"
    mkdir -p "$dir"
    write_inputs "$n" "$d" "$dir" "$h" "$w"
    local flag=() rust_flag=() precisions=$PRECISIONS conf=${MALLOC_CONF:-}
    [ "$mode" = train ] && flag=(--train) && rust_flag=(--block-pool-mib 0) && precisions=fp32 && conf=${MALLOC_CONF:-oversize_threshold:0,thp:default}
    echo "bench: $mode, $n sources, $d, ${w}x$h, reference ..." >&2
    local rust ref
    ref=$("$py" tests/parity/bench_ref.py --height "$h" --width "$w" --num-src "$n" --depth-nums "$d" \
        --threads "$THREADS" --repeats "$REPEATS" "${flag[@]}")
    for p in $precisions; do
        echo "bench: $mode, $n sources, $d, ${w}x$h, Rust $p ..." >&2
        rust=$(MALLOC_CONF=$conf "$bench" --inputs "$dir/inputs.safetensors" --weights "$dir/weights.safetensors" --depth-nums "$d" \
            --threads "$THREADS" --repeats "$REPEATS" --precision "$p" "${flag[@]}" "${rust_flag[@]}")
        echo "{\"rust\": $rust, \"ref\": $ref}" >> "$results"
    done
}

for n in $SOURCES; do run_case eval "$n" 64,32,16 "$SIZE"; done
[ "$HIRES" = 1 ] && run_case eval 7 64,32,16 1920x1056
[ "$TRAIN" = 1 ] && run_case train 3 32,16,8 "$SIZE"

"$py" - "$results" "$THREADS" "$REPEATS" > "$out" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
print(f"{sys.argv[2]} threads, median of {sys.argv[3]} runs, both sides keep freed memory (reference: GLIBC_TUNABLES, Rust: jemalloc); the reference is float32\n")
print("| mode | size | sources | D | Rust precision | Rust s | ref s | time ratio | Rust peak RSS GiB | ref peak RSS GiB | RSS ratio |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
for r in rows:
    a, b = r["rust"], r["ref"]
    d = "/".join(str(s[1]) for s in a["stages"])
    print(f"| {a['mode']} | {a['width']}x{a['height']} | {a['num_src']} | {d} | {a.get('precision', 'fp32')} | {a['median_s']:.2f} | {b['median_s']:.2f} | {a['median_s'] / b['median_s']:.2f} "
          f"| {a['peak_rss_gib']:.2f} | {b['peak_rss_gib']:.2f} | {a['peak_rss_gib'] / b['peak_rss_gib']:.2f} |")
ev = [r["rust"] for r in rows if r["rust"]["mode"] == "eval" and r["rust"].get("precision", "fp32") == "fp32"
      and (r["rust"]["width"], r["rust"]["height"]) == (rows[0]["rust"]["width"], rows[0]["rust"]["height"])]
if len(ev) >= 2:
    print(f"\nRust peak RSS, most vs fewest sources: {ev[-1]['peak_rss_gib'] / ev[0]['peak_rss_gib']:.2f}x "
          f"({ev[-1]['num_src']} vs {ev[0]['num_src']} sources)")
PY
