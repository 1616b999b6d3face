#!/usr/bin/env bash
# The GPU check (docs/gpu.md): one run on a GPU machine, from the repository root, with the
# binaries of scripts/build_gpu_binaries.sh (gpu-bin/) and that machine's own PyTorch, inside 8 minutes.
# It writes gpu_check.json (every comparison, the timings and their ratios, `passed`) and gpu_check.log
# into the folder given (or $OUT):
#   1. renders a scene (vismvs-synth);
#   2. vismvs-infer on CUDA and on the CPU, compared (float32 with TF32 off, and PyTorch's default TF32);
#   3. 20 training steps on CUDA from the shipped checkpoint (train.init), the first step's loss
#      against the CPU's;
#   4. times the network (examples/bench_model) at 640x512 / 4 sources and 1920x1056 / 7 sources and a
#      training step at 640x512 / 3 sources on the GPU, next to tests/parity/vismvsnet_ref.py on the GPU
#      in the same run (same inputs and weights), as ratios;
#   5. exports the network (vismvs-export) and runs the file with torch.jit.load on CUDA against the
#      Rust network's output on the same inputs.
#   usage: scripts/gpu_check.sh [--dry-run] [OUT_DIR]
# --dry-run: the CPU in place of CUDA, tiny sizes, the normal build's binaries (VISMVS_BIN_DIR,
# default target/debug; bench_model from VISMVS_BENCH, default $VISMVS_BIN_DIR/examples/bench_model)
# and .venv/bin/python: seconds, run by the test suite (tests/gpu_check.rs).
# env: PYTHON (python3; .venv/bin/python with --dry-run), GPU_BIN (gpu-bin).
set -uo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
DRY=0
OUTDIR=
for a in "$@"; do
    case $a in
        --dry-run) DRY=1 ;;
        -h | --help) sed -n '2,19p' "$0"; exit 0 ;;
        -*) echo "error: unknown flag $a (expected --dry-run)" >&2; exit 2 ;;
        *) OUTDIR=$a ;;
    esac
done
OUTDIR=${OUTDIR:-${OUT:-}}
[ -n "$OUTDIR" ] || { echo "error: give the output folder as argument or in \$OUT" >&2; exit 2; }
mkdir -p "$OUTDIR" || exit 2
OUTDIR=$(cd "$OUTDIR" && pwd)
LOG=$OUTDIR/gpu_check.log
: > "$LOG"
exec > >(tee -a "$LOG") 2>&1
W=$(mktemp -d)
trap 'rm -rf "$W"' EXIT
PARTS=$W/parts
mkdir -p "$PARTS"
t_start=$(date +%s)

if [ "$DRY" = 1 ]; then
    DEV=cpu
    BIN=${VISMVS_BIN_DIR:-target/debug}
    BENCH=${VISMVS_BENCH:-$BIN/examples/bench_model}
    PY=${PYTHON:-.venv/bin/python}
    # One thread: on a loaded CPU, OpenMP's waiting threads make tiny networks run many times slower.
    THREADS=1
    IW=64 IH=48 INFER_SRC=2 VIEWS=4
    TRAIN_SRC=2 STEPS=1
    CASES=(eval:2:16,8,4:64x48 eval:3:16,8,4:80x64 train:2:8,8,4:64x48)
    REPEATS=1
    STEP_LIMIT=120
else
    DEV=cuda
    BIN=${GPU_BIN:-gpu-bin}
    BENCH=$BIN/bench_model
    PY=${PYTHON:-python3}
    THREADS=$(nproc)
    IW=640 IH=512 INFER_SRC=4 VIEWS=6
    TRAIN_SRC=3 STEPS=20
    CASES=(eval:4:64,32,16:640x512 eval:7:64,32,16:1920x1056 train:3:32,16,8:640x512)
    REPEATS=5
    STEP_LIMIT=240
fi
for b in vismvs-synth vismvs-infer vismvs-train vismvs-export; do
    [ -x "$BIN/$b" ] || { echo "error: $BIN/$b missing (build it: docs/gpu.md)" >&2; exit 2; }
done
[ -x "$BENCH" ] || { echo "error: $BENCH missing (cargo build --example bench_model)" >&2; exit 2; }
CKPT=$ROOT/checkpoints/vismvsnet-synth.safetensors
GPY=$ROOT/tests/parity/gpu_check.py
# libtorch from this Python's torch: the binaries link libtorch_cpu and open libtorch_cuda at run
# time (build.rs), both found here. A dry run keeps the libtorch the binaries were built against
# (their RUNPATH), which need not be this Python's (the 2.11 build's tests use .venv's 2.13).
TORCH_LIB=$("$PY" "$GPY" torch-lib) || { echo "error: $PY has no torch" >&2; exit 2; }
[ "$DRY" = 1 ] || export LD_LIBRARY_PATH=$TORCH_LIB${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
# What the step functions read (each step runs in a fresh bash, below).
export W BIN BENCH PY CKPT GPY PARTS THREADS DEV INFER_SRC TRAIN_SRC REPEATS

# One step: a name, a time limit, the command; its failure is recorded and the check goes on.
FAILED=()
step() {
    local name=$1
    shift
    local t0
    t0=$(date +%s)
    echo "== $name"
    # A fresh bash, so that the functions below (exported) run under timeout too.
    if timeout "$STEP_LIMIT" bash -c '"$@"' "$name" "$@"; then
        echo "-- $name: ok ($(( $(date +%s) - t0 )) s)"
    else
        echo "-- $name: FAILED (exit $?, $(( $(date +%s) - t0 )) s)"
        FAILED+=("$name")
    fi
}

echo "gpu_check: device $DEV, binaries $BIN, python $PY (torch libraries $TORCH_LIB), dry run $DRY"
[ -f "$BIN/BUILD.txt" ] && head -2 "$BIN/BUILD.txt"

# 1. A scene at the network's input size (no resize): inference reads it, training trains on it.
step render "$BIN/vismvs-synth" --out "$W/synth" --scenes 1 --views "$VIEWS" --width "$IW" --height "$IH" --seed 5
echo scene_000 > "$W/synth/gpu_check_list.txt"

# 2. Inference on the device (PyTorch's default TF32 convolutions, then float32 with
# NVIDIA_TF32_OVERRIDE=0) and on the CPU, view 0.
infer() { # name device [env...]
    local name=$1 dev=$2
    shift 2
    env "$@" "$BIN/vismvs-infer" --data "$W/synth/scene_000" --layout blended --checkpoint "$CKPT" \
        --out "$W/infer_$name" --num-src "$INFER_SRC" --views 0 --device "$dev" --threads "$THREADS" \
        --no-previews --no-write-uncertainty
}
export -f infer
step infer_device infer dev "$DEV"
step infer_device_fp32 infer dev_fp32 "$DEV" NVIDIA_TF32_OVERRIDE=0
step infer_cpu infer cpu cpu
step compare_infer_fp32 "$PY" "$GPY" maps "$W/infer_dev_fp32" "$W/infer_cpu" --views 0 --out "$PARTS/infer_fp32.json"
step compare_infer_tf32 "$PY" "$GPY" maps "$W/infer_dev" "$W/infer_cpu" --views 0 --tf32 --out "$PARTS/infer_tf32.json"

# 3. Training from the shipped checkpoint: $STEPS steps on the device, one float32 step (TF32 off)
# and one CPU step, each a fresh run of the same config (same data order and sources).
train_config() { # run_dir device steps
    cat <<EOF
model:
  stages:
    - {feature_scale: 8, depth_num: 32, interval_scale: 4}
    - {feature_scale: 4, depth_num: 16, interval_scale: 2}
    - {feature_scale: 2, depth_num: 8, interval_scale: 1}
  fusion: visibility
data:
  layout: blended
  root: $W/synth
  scene_list: gpu_check_list.txt
  mode: train
  num_src: $TRAIN_SRC
  max_d: 128
  resize: {kind: keep}
  crop: null
  augment: false
train:
  run_dir: $1
  init: $CKPT
  steps: $3
  batch_size: 1
  learning_rate: 1.25e-4
  lr_milestones: []
  stage_weights: [0.5, 1.0, 2.0]
  seed: 0
  threads: $THREADS
  device: $2
  workers: 1
  checkpoint_every: $3
  keep_last: 1
  validate_every: 1000000
  log_every: 1
EOF
}
train() { # name device steps [env...]
    local name=$1 dev=$2 steps=$3
    shift 3
    train_config "$W/train_$name" "$dev" "$steps" > "$W/train_$name.yaml"
    env "$@" "$BIN/vismvs-train" --config "$W/train_$name.yaml"
}
export -f train_config train
step train_device train dev "$DEV" "$STEPS"
step train_device_fp32 train dev_fp32 "$DEV" 1 NVIDIA_TF32_OVERRIDE=0
step train_cpu train cpu cpu 1
step compare_train "$PY" "$GPY" losses "$W/train_dev/log.csv" "$W/train_cpu/log.csv" \
    --fp32-log "$W/train_dev_fp32/log.csv" --steps "$STEPS" --out "$PARTS/train.json"

# 4. Timings: the Rust network (bench_model) and the PyTorch reference on the same inputs and
# weights (gpu_check.py builds them as bench_ref.py does, seed 0), one after the other.
bench_case() { # index case
    local i=$1 case=$2 mode n d size extra=()
    local dir=$W/bench$i
    IFS=: read -r mode n d size <<< "$case"
    [ "$mode" = train ] && extra=(--train --block-pool-mib 0)
    local line
    line=$("$BENCH" --inputs "$dir/inputs.safetensors" --weights "$dir/weights.safetensors" --depth-nums "$d" \
        --threads "$THREADS" --repeats "$REPEATS" --device "$DEV" "${extra[@]}") || return 1
    echo "$line"
    echo "{\"case\": \"$case\", \"bench\": $line}" >> "$PARTS/bench_rust.jsonl"
}
export -f bench_case
ref_args=()
for c in "${CASES[@]}"; do ref_args+=(--case "$c"); done
step bench_inputs "$PY" "$GPY" inputs "${ref_args[@]}" --dir "$W" --machine "$PARTS/machine.json"
for i in "${!CASES[@]}"; do step "bench_rust_$i" bench_case "$i" "${CASES[$i]}"; done
step bench_ref "$PY" "$GPY" bench-ref --device "$DEV" "${ref_args[@]}" --threads "$THREADS" --repeats "$REPEATS" \
    --out "$PARTS/bench_ref.json"

# 5. TorchScript: the export of the first timing case's weights, in PyTorch on the device, against
# the Rust network's output on the same inputs (both float32, TF32 off).
torchscript() { # case
    local case=$1 mode n d size w h dir=$W/bench0
    IFS=: read -r mode n d size <<< "$case"
    w=${size%x*} h=${size#*x}
    printf 'model:\n  stages:\n    - {feature_scale: 8, depth_num: 32, interval_scale: 4}\n    - {feature_scale: 4, depth_num: 16, interval_scale: 2}\n    - {feature_scale: 2, depth_num: 8, interval_scale: 1}\n  fusion: visibility\n' \
        > "$dir/weights.yaml"
    "$BIN/vismvs-export" --checkpoint "$dir/weights.safetensors" --out "$W/model.pt" --num-src "$n" \
        --height "$h" --width "$w" --depth-nums "$d" || return 1
    NVIDIA_TF32_OVERRIDE=0 "$BENCH" --inputs "$dir/inputs.safetensors" --weights "$dir/weights.safetensors" \
        --depth-nums "$d" --threads "$THREADS" --repeats 0 --device "$DEV" --write-output "$W/rust_output.safetensors" \
        > /dev/null || return 1
    NVIDIA_TF32_OVERRIDE=0 "$PY" "$GPY" torchscript "$W/model.pt" "$dir/inputs.safetensors" "$W/rust_output.safetensors" \
        --device "$DEV" --out "$PARTS/torchscript.json"
}
export -f torchscript
step torchscript torchscript "${CASES[0]}"

secs=$(( $(date +%s) - t_start ))
failed_json=
[ ${#FAILED[@]} -gt 0 ] && failed_json=$(printf '"%s",' "${FAILED[@]}")
meta="{\"dry_run\": $([ "$DRY" = 1 ] && echo true || echo false), \"device\": \"$DEV\", \"seconds\": $secs,
  \"failed_steps\": [${failed_json%,}], \"binaries\": \"$BIN\", \"build\": \"$(head -1 "$BIN/BUILD.txt" 2>/dev/null)\",
  \"sizes\": {\"infer\": \"${IW}x$IH, $INFER_SRC sources\", \"train\": \"${IW}x$IH, $TRAIN_SRC sources, $STEPS steps\"}}"
"$PY" "$GPY" report "$PARTS" --expect machine,infer_fp32,infer_tf32,train,bench_ref,torchscript --meta "$meta" \
    --out "$OUTDIR/gpu_check.json"
rc=$?
echo "gpu_check: $secs s, $OUTDIR/gpu_check.json"
exit $rc
