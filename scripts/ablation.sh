#!/usr/bin/env bash
# The paper's fusion and cascade ablation (its Table 2) on our occlusion benchmark, from scratch:
# renders the data, trains the five variants of configs/ablation/ with the same budget (steps,
# data, seed, image size), evaluates each on the held-out scenes and writes the table
# (docs/ablation.md explains it). Resumable: finished runs and evaluations are kept; an
# interrupted run resumes exactly from its last checkpoint.
#   bash scripts/ablation.sh                      # everything
#   ABLATION_VARIANTS="average max_pool" bash scripts/ablation.sh
#   ABLATION_SEED=8 ABLATION_VARIANTS="average visibility" bash scripts/ablation.sh
#       # the same variants with another seed (runs/ablation/V_seed8), the stability check
#   ABLATION_JOBS=2  runs two variants at once, each on one thread (the default on 2 cores).
# Results: runs/ablation/V.test.json per variant, runs/ablation/table.md; the final weights of
# each seed-7 run are copied to checkpoints/ablation/V.safetensors with their .yaml.
set -euo pipefail
cd "$(dirname "$0")/.."
VARIANTS=${ABLATION_VARIANTS:-visibility variance average max_pool single_stage}
SEED=${ABLATION_SEED:-7}
JOBS=${ABLATION_JOBS:-2}
bash scripts/setup.sh
bash scripts/fetch_photos.sh
cargo build --release --bins
BIN=target/release
bash scripts/render_once.sh data/ablation_train 120 10 160 128 3000
bash scripts/render_once.sh data/ablation_test 16 10 160 128 61000
mkdir -p runs/ablation checkpoints/ablation

one() { # variant: train (or resume), copy the final weights, evaluate
  local v=$1 cfg=configs/ablation/$1.yaml name=$1
  [ "$SEED" = 7 ] || name=${v}_seed$SEED
  local run=runs/ablation/$name
  local steps
  steps=$(awk '/^  steps:/ { print $2 }' "$cfg")
  local last
  last=$run/step_$(printf %08d "$steps")
  if [ ! -f "$last.safetensors" ]; then
    local resume=()
    ls "$run"/step_*.json > /dev/null 2>&1 && resume=(--resume)
    OMP_WAIT_POLICY=PASSIVE $BIN/vismvs-train --config "$cfg" --run-dir "$run" --seed "$SEED" \
      --threads 1 "${resume[@]}" > "runs/ablation/$name.out" 2>&1
  fi
  local weights=$last.safetensors
  if [ "$SEED" = 7 ]; then
    cp "$last.safetensors" "checkpoints/ablation/$v.safetensors.tmp"
    cp "$last.yaml" "checkpoints/ablation/$v.yaml.tmp"
    mv "checkpoints/ablation/$v.safetensors.tmp" "checkpoints/ablation/$v.safetensors"
    mv "checkpoints/ablation/$v.yaml.tmp" "checkpoints/ablation/$v.yaml"
    weights=checkpoints/ablation/$v.safetensors
  fi
  if [ ! -f "runs/ablation/$name.test.json" ]; then
    $BIN/vismvs-train --config configs/ablation/test.yaml --evaluate "$weights" \
      --model-from-weights --val-samples 0 --threads 1 --json "runs/ablation/$name.test.json" \
      > "runs/ablation/$name.test.md"
  fi
  echo "ablation: $name done" >&2
}

failed=0
for v in $VARIANTS; do
  while [ "$(jobs -rp | wc -l)" -ge "$JOBS" ]; do wait -n || failed=1; done
  one "$v" &
done
while [ "$(jobs -rp | wc -l)" -gt 0 ]; do wait -n || failed=1; done
[ "$failed" = 0 ] || { echo "ablation: a variant failed (see runs/ablation/*.out)" >&2; exit 1; }
.venv/bin/python scripts/ablation_table.py runs/ablation > runs/ablation/table.md
cat runs/ablation/table.md
