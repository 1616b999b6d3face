#!/usr/bin/env bash
# Seconds per view and peak RSS of vismvs-infer (release build) on CPU, per input size and number
# of source views, on synthetic scenes with 12 views. Each configuration is a fresh process (so the
# peak RSS is its own); the first view of each run is a warm-up (oneDNN primitive creation) and is
# left out of the mean.
#   bash scripts/bench_infer.sh [OUT_DIR]            (default outputs/bench_infer)
# Environment: BENCH_SIZES ("640x512 1280x720"), BENCH_SOURCES ("2 4 7 10"), BENCH_VIEWS (3 views
# per run, the first a warm-up), BENCH_THREADS (2), BENCH_CKPT (default: checkpoints/vismvsnet-synth.safetensors
# if present, else random weights with the official initialisation, made by the Python reference),
# BENCH_INFER_ARGS (more vismvs-infer flags, e.g. "--block-pool-mib 0" for libtorch's allocator).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-outputs/bench_infer}
SIZES=${BENCH_SIZES:-"640x512 1280x720"}
SOURCES=${BENCH_SOURCES:-"2 4 7 10"}
VIEWS=${BENCH_VIEWS:-3}
THREADS=${BENCH_THREADS:-2}
mkdir -p "$OUT"

cargo build --release --bin vismvs-infer --bin vismvs-synth >&2
BIN=target/release

CKPT=${BENCH_CKPT:-checkpoints/vismvsnet-synth.safetensors}
if [ ! -f "$CKPT" ]; then
  CKPT="$OUT/random.safetensors"
  if [ ! -f "$CKPT" ]; then
    echo "bench: no checkpoint given, making random weights $CKPT" >&2
    .venv/bin/python - "$CKPT" <<'EOF'
import sys
sys.path.insert(0, "tests/parity")
import torch
from safetensors.torch import save_file
from vismvsnet_ref import VisMVSNet
torch.manual_seed(0)
m = VisMVSNet().eval()
save_file({k: v.detach().float().contiguous() for k, v in m.state_dict().items()
           if not k.endswith("num_batches_tracked")}, sys.argv[1])
EOF
  fi
fi

views=$(seq -s, 0 $((VIEWS - 1)))
printf '| input | sources | s/view | peak RSS (GiB) |\n|---|---|---|---|\n'
for size in $SIZES; do
  w=${size%x*}; h=${size#*x}
  scene="$OUT/scene_$size"
  if [ ! -f "$scene/scene_000/cams/pair.txt" ]; then
    $BIN/vismvs-synth --out "$scene" --scenes 1 --views 12 --width "$w" --height "$h" --seed 4242 >&2
  fi
  for n in $SOURCES; do
    run="$OUT/run_${size}_$n"
    rm -rf "$run"
    $BIN/vismvs-infer --data "$scene/scene_000" --layout blended --checkpoint "$CKPT" --out "$run" \
      --num-src "$n" --width "$w" --height "$h" --threads "$THREADS" --views "$views" ${BENCH_INFER_ARGS:-} >&2
    .venv/bin/python - "$run/summary.json" "$size" "$n" <<'EOF'
import json, sys
s = json.load(open(sys.argv[1]))
t = [v["seconds"] for v in s["views"]]
timed = t[1:] if len(t) > 1 else t
print(f"| {sys.argv[2]} | {sys.argv[3]} | {sum(timed) / len(timed):.2f} | {s['peak_rss_bytes'] / 2**30:.2f} |")
EOF
  done
done
