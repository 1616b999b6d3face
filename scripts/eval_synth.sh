#!/usr/bin/env bash
# Scores a checkpoint on the held-out synthetic test scenes (configs/train/synth_test.yaml: 8 scenes
# of 10 views at 320x256, seeds 60000-60007, never used in training; 4 sources, 64/32/16): L1, <1
# and <3 depth intervals per stage, and the occlusion AUROC of the last stage's pair uncertainty.
#   usage: scripts/eval_synth.sh [CHECKPOINT]   (default checkpoints/vismvsnet-synth.safetensors)
set -euo pipefail
cd "$(dirname "$0")/.."
CKPT=${1:-checkpoints/vismvsnet-synth.safetensors}
DATA=data/synth_test
bash scripts/setup.sh
bash scripts/fetch_photos.sh
cargo build --release --bins
bash scripts/render_once.sh "$DATA" 8 10 320 256 60000
target/release/vismvs-train --config configs/train/synth_test.yaml --evaluate "$CKPT" --val-samples 0
