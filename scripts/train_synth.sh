#!/usr/bin/env bash
# The long synthetic training run (configs/train/synth.yaml), started or resumed:
#   bash scripts/train_synth.sh            # renders the data when missing, then trains/resumes
#   nice -n 19 nohup bash scripts/train_synth.sh > runs/synth_from_average.out 2>&1 &    (in the background)
# It resumes bit-exactly from the newest checkpoint in train.run_dir (weights, Adam state, loader
# position, RNG). Without a run directory (a fresh machine) and with TRAIN_INIT set to a weights
# file (e.g. the committed checkpoints/vismvsnet-synth.safetensors), a new run starts from those
# weights instead (Adam state and data position restart).
set -euo pipefail
cd "$(dirname "$0")/.."
CONFIG=${TRAIN_CONFIG:-configs/train/synth.yaml}
DATA=data/synth_train
bash scripts/setup.sh
bash scripts/fetch_photos.sh
cargo build --release --bins
BIN=target/release
bash scripts/render_once.sh "$DATA" 240 12 320 256 1000
RUN_DIR=$(awk '/^  run_dir:/ { print $2 }' "$CONFIG")
if ls "$RUN_DIR"/step_*.json > /dev/null 2>&1; then
  exec $BIN/vismvs-train --config "$CONFIG" --resume
elif [ -n "${TRAIN_INIT:-}" ]; then
  exec $BIN/vismvs-train --config "$CONFIG" --init "$TRAIN_INIT"
else
  exec $BIN/vismvs-train --config "$CONFIG"
fi
