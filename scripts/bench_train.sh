#!/usr/bin/env bash
# Throughput of the training loop against the network's own step (examples/bench_model --train):
# for each size, renders a small synthetic set (12 scenes, 6 views, photo textures), trains
# STEPS steps with configs/train/synth.yaml's settings but 3 sources per sample (the bench's count;
# drawn from the top 5), augmentation,
# one data worker, 2 threads, a checkpoint every 50 steps, validation of STEPS/6 samples at the
# end: the long run's ratio of 40 samples per 250 steps), and times bench_model --train on inputs
# of the same size. Prints per size: the network step alone (bench), the step inside the loop, the
# loop's wall time per step (everything included) and the loop's overhead over the bench step.
#   usage: scripts/bench_train.sh [OUT.md]     env: STEPS (60), SIZES ("160x128 320x256"), REPEATS (5)
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${STEPS:-60}
SIZES=${SIZES:-"160x128 320x256"}
REPEATS=${REPEATS:-5}
out=${1:-/dev/stdout}
py=.venv/bin/python
bash scripts/setup.sh
bash scripts/fetch_photos.sh
cargo build --release --bins --example bench_model
BIN=target/release
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
rows="$tmp/rows.txt"
for size in $SIZES; do
  w=${size%x*}; h=${size#*x}
  echo "bench_train: $size: rendering" >&2
  $BIN/vismvs-synth --out "$tmp/data-$size" --scenes 12 --views 6 --width "$w" --height "$h" \
    --seed 424242 --photos data/photos > /dev/null
  # The config's relative paths are its folder's (configs/train): the copy in $tmp names them in full.
  sed -e "s#root: ../../data/synth_train#root: $tmp/data-$size#" -e "s#run_dir: ../../runs/synth#run_dir: $tmp/run-$size#" \
    -e "s#init: ../../#init: $PWD/#" \
    -e "s#^  steps: .*#  steps: $STEPS#" -e "s#^  validate_every: .*#  validate_every: $STEPS#" \
    -e "s#^  val_samples: .*#  val_samples: $((STEPS / 6))#" -e "s#^  num_src: 5#  num_src: 3#" \
    -e "/^  num_src_min:/d" configs/train/synth.yaml > "$tmp/train-$size.yaml"
  echo "bench_train: $size: $STEPS training steps" >&2
  $BIN/vismvs-train --config "$tmp/train-$size.yaml" > "$tmp/train-$size.out" 2> "$tmp/train-$size.err"
  echo "bench_train: $size: bench_model --train" >&2
  "$py" tests/parity/write_bench_inputs.py 3 32,16,8 "$tmp/in-$size" "$h" "$w"
  bench=$($BIN/examples/bench_model --inputs "$tmp/in-$size/inputs.safetensors" \
    --weights "$tmp/in-$size/weights.safetensors" --depth-nums 32,16,8 --threads 2 --repeats "$REPEATS" --train)
  echo "$size|$bench|$(tail -n +1 "$tmp/train-$size.out" | grep -m1 ' s/step')" >> "$rows"
done
"$py" - "$rows" "$STEPS" > "$out" <<'PY'
import json, re, sys
steps = int(sys.argv[2])
print(f"Training throughput, 2 threads, batch 1, 3 sources, 32/16/8, {steps} steps per size\n")
print("| size | bench step s | loop step s | loop wall s/step | steps/s | loop overhead |")
print("|---|---|---|---|---|---|")
for line in open(sys.argv[1]):
    size, bench, train = line.rstrip("\n").split("|", 2)
    b = json.loads(bench)["median_s"]
    m = re.search(r"([0-9.]+) s/step, ([0-9.]+) s in all", train)
    step, total = float(m.group(1)), float(m.group(2))
    wall = total / steps
    print(f"| {size} | {b:.2f} | {step:.2f} | {wall:.2f} | {1 / wall:.3f} | {100 * (wall / b - 1):+.1f} % |")
PY
