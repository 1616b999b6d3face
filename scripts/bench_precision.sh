#!/usr/bin/env bash
# fp32 against bf16 inference (`vismvs-infer --precision`) on held-out synthetic scenes: time per
# view, peak RSS, the <1 / <3 interval accuracy of each against the ground truth, and how far the
# bf16 depth is from the fp32 one (share of pixels within 1 interval, mean |difference|).
# Rerun it with a better checkpoint: CHECKPOINT=path/to/vis.safetensors scripts/bench_precision.sh
#
#   env: CHECKPOINT (checkpoints/vismvsnet-synth.safetensors), SIZES ("320x256 640x512"), SEED
# (9001: never a
#        training seed), VIEWS (10 views per scene), REFS (reference views, "0,1,...,9"; fewer for
#        a quick run), SOURCES (4), THREADS (2), WORK (target/bench_precision),
#        PAUSE_TRAINING (1: SIGSTOP a running vismvs-train for the duration, SIGCONT on any exit)
#   usage: scripts/bench_precision.sh [OUT.md]
set -euo pipefail
cd "$(dirname "$0")/.."
CHECKPOINT=${CHECKPOINT:-checkpoints/vismvsnet-synth.safetensors}
SIZES=${SIZES:-"320x256 640x512"}
SEED=${SEED:-9001}
VIEWS=${VIEWS:-10}
REFS=${REFS:-$(seq -s, 0 $((VIEWS - 1)))}
SOURCES=${SOURCES:-4}
THREADS=${THREADS:-2}
WORK=${WORK:-target/bench_precision}
PAUSE_TRAINING=${PAUSE_TRAINING:-1}
out=${1:-/dev/stdout}
py=.venv/bin/python

cargo build --release --bin vismvs-synth --bin vismvs-infer --bin vismvs-eval
if [ "$PAUSE_TRAINING" = 1 ] && pgrep -f vismvs-train >/dev/null; then
    trap 'pkill -CONT -f vismvs-train || true' EXIT
    pkill -STOP -f vismvs-train
    echo "bench: vismvs-train paused (resumed on exit)" >&2
fi

results="$WORK/results.jsonl"
mkdir -p "$WORK"
: > "$results"
for size in $SIZES; do
    w=${size%x*}
    h=${size#*x}
    scene="$WORK/synth_${size}_seed$SEED/scene_000"
    if [ ! -f "$scene/cams/pair.txt" ]; then
        target/release/vismvs-synth --out "$WORK/synth_${size}_seed$SEED" --scenes 1 --views "$VIEWS" \
            --width "$w" --height "$h" --seed "$SEED" >&2
    fi
    # fp32 first, then bf16, in one go each: the same process conditions for both.
    for p in fp32 bf16; do
        o="$WORK/out_${size}_$p"
        rm -rf "$o"
        echo "bench: $size, $p ..." >&2
        target/release/vismvs-infer --data "$scene" --layout blended --checkpoint "$CHECKPOINT" \
            --out "$o" --num-src "$SOURCES" --views "$REFS" --threads "$THREADS" --precision "$p" \
            --no-previews --no-write-uncertainty >&2
        target/release/vismvs-eval depth --depth "$o" --data "$scene" --json "$o/depth.json" >&2
    done
    "$py" - "$WORK/out_${size}_fp32" "$WORK/out_${size}_bf16" "$size" >> "$results" <<'PY'
import json, pathlib, sys
import numpy as np
a, b, size = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2]), sys.argv[3]
def pfm(p):
    with open(p, "rb") as f:
        f.readline()
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        d = np.frombuffer(f.read(), "<f4" if scale < 0 else ">f4")
    return d.reshape(h, w)
within, diffs = [], []
for da in sorted(a.glob("*_flow3.pfm")):
    db = b / da.name
    cam = (a / f"cam_{da.name[:8]}_flow3.txt").read_text().split("\n")
    interval = float(cam[11].split()[1])
    d = np.abs(pfm(da).astype(np.float64) - pfm(db)) / interval
    within.append((d < 1).mean())
    diffs.append(d.mean())
row = {"size": size}
for name, o in (("fp32", a), ("bf16", b)):
    s = json.loads((o / "summary.json").read_text())
    m = [x for x in json.loads((o / "depth.json").read_text())["mean"] if x[0] == 3][0]
    row[name] = {"s_per_view": s["seconds_per_view"], "peak_rss_gib": s["peak_rss_bytes"] / 2**30,
                 "l1": m[1], "lt1": m[2], "lt3": m[3], "views": m[4]}
row["within_1_interval"] = float(np.mean(within))
row["mean_abs_diff_intervals"] = float(np.mean(diffs))
print(json.dumps(row))
PY
done

"$py" - "$results" "$CHECKPOINT" "$SEED" "$SOURCES" "$THREADS" "$REFS" > "$out" <<'PY'
import json, sys
rows = [json.loads(l) for l in open(sys.argv[1])]
print(f"checkpoint {sys.argv[2]}, held-out scene seed {sys.argv[3]}, {sys.argv[4]} sources, 64/32/16, "
      f"{sys.argv[5]} threads, reference views {sys.argv[6]}\n")
print("| size | fp32 s/view | bf16 s/view | bf16/fp32 time | fp32 <1 | bf16 <1 | fp32 <3 | bf16 <3 "
      "| bf16 within 1 interval of fp32 | mean abs diff (intervals) | fp32 GiB | bf16 GiB |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|")
for r in rows:
    a, b = r["fp32"], r["bf16"]
    print(f"| {r['size']} | {a['s_per_view']:.2f} | {b['s_per_view']:.2f} | {b['s_per_view'] / a['s_per_view']:.2f} "
          f"| {a['lt1']:.4f} | {b['lt1']:.4f} | {a['lt3']:.4f} | {b['lt3']:.4f} | {r['within_1_interval']:.4f} "
          f"| {r['mean_abs_diff_intervals']:.3f} | {a['peak_rss_gib']:.2f} | {b['peak_rss_gib']:.2f} |")
PY
