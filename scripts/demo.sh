#!/usr/bin/env bash
# The main job end to end, on a fresh machine: set-up, release build, then render a held-out
# occlusion-heavy synthetic scene, infer depth with the shipped synthetic checkpoint, fuse a point cloud,
# score both against the exact ground truth, and draw overview.png.
#   bash scripts/demo.sh [OUT_DIR]        (default outputs/demo)
# Environment: DEMO_VIEWS (20), DEMO_WIDTH (320), DEMO_HEIGHT (256), DEMO_SEED (9001), DEMO_THREADS (2),
# DEMO_CHECKPOINT (checkpoints/vismvsnet-synth.safetensors; its model config is the .yaml beside it).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-outputs/demo}
VIEWS=${DEMO_VIEWS:-20}
WIDTH=${DEMO_WIDTH:-320}
HEIGHT=${DEMO_HEIGHT:-256}
SEED=${DEMO_SEED:-9001}
THREADS=${DEMO_THREADS:-2}
CKPT=${DEMO_CHECKPOINT:-checkpoints/vismvsnet-synth.safetensors}

step() { printf '\n== %s\n' "$*" >&2; CURRENT="$*"; }
trap 'echo "demo: FAILED at step: ${CURRENT:-set-up}" >&2' ERR

step "set-up (PyTorch/libtorch in .venv, once)"
bash scripts/setup.sh
step "photographs for the textures (data/photos, once)"
bash scripts/fetch_photos.sh
step "release build"
cargo build --release --bins
BIN=target/release
t0=$(date +%s%N)

rm -rf "$OUT"; mkdir -p "$OUT"
step "render a held-out synthetic scene ($VIEWS views, ${WIDTH}x${HEIGHT}, seed $SEED)"
$BIN/vismvs-synth --out "$OUT/scene" --scenes 1 --views "$VIEWS" --width "$WIDTH" --height "$HEIGHT" --seed "$SEED" \
  --photos data/photos
SCENE="$OUT/scene/scene_000"

step "infer depth with $CKPT"
$BIN/vismvs-infer --data "$SCENE" --layout blended --checkpoint "$CKPT" --out "$OUT/depth" \
  --num-src 4 --width "$WIDTH" --height "$HEIGHT" --threads "$THREADS"

step "fuse the depth maps into a point cloud"
$BIN/vismvs-fuse --depth "$OUT/depth" --pair "$SCENE/cams/pair.txt" --out "$OUT/cloud.ply"

step "score the depth maps against the ground truth"
$BIN/vismvs-eval depth --depth "$OUT/depth" --data "$SCENE" --json "$OUT/depth_metrics.json" | tee "$OUT/depth_metrics.txt"

# Precision/recall threshold: 3 base depth intervals of the first view.
TAU=$(awk 'END { printf "%.6f", 3 * $2 }' "$SCENE/cams/00000000_cam.txt")
step "score the point cloud against gt/points.ply (tau = $TAU)"
$BIN/vismvs-eval points --pred "$OUT/cloud.ply" --gt "$SCENE/gt/points.ply" \
  --json "$OUT/cloud_metrics.json" --tau "$TAU" --error-ply "$OUT/cloud_error.ply" | tee "$OUT/cloud_metrics.txt"

step "draw overview.png"
$BIN/vismvs-eval overview --depth "$OUT/depth" --data "$SCENE" --views 0,7,14 --out "$OUT/overview.png"

total_ms=$(( ($(date +%s%N) - t0) / 1000000 ))
step "summary"
$BIN/vismvs-eval report --depth "$OUT/depth_metrics.json" --cloud "$OUT/cloud_metrics.json" \
  --infer-summary "$OUT/depth/summary.json" --total-seconds "$((total_ms / 1000)).$(printf %03d $((total_ms % 1000)))"
echo "demo: outputs in $OUT (overview.png, cloud.ply, cloud_error.ply, depth/)" >&2
