#!/usr/bin/env bash
# The synthetic training run on a GPU machine (docs/gpu.md), after scripts/gpu_check.sh: renders
# the data of configs/train/synth.yaml there (240 scenes of 12 views at 320x256, seeds 1000-1239, the
# photo textures of data/photos, carried), trains on CUDA from the shipped checkpoint
# (train.init = checkpoints/vismvsnet-synth.safetensors, the schedule of configs/train/synth_leg4.yaml)
# (batch 1: a batch holds one source count) until STEPS steps or SECONDS_BUDGET seconds, whichever
# comes first, and brings back through the output folder the newest complete checkpoint
# (step_N.safetensors, .yaml, .state.safetensors, .json: a run folder to resume from), log.csv
# and the console output (6 files, about 15 MB).
#   usage: scripts/gpu_train.sh [--dry-run] [OUT_DIR]
#   env: STEPS (1500), SECONDS_BUDGET (300), GPU_BIN (gpu-bin), PYTHON (python3)
# --dry-run: the CPU, two tiny scenes, 2 steps, the normal build's binaries (VISMVS_BIN_DIR, default
# target/debug) and .venv/bin/python.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
DRY=0
OUTDIR=
for a in "$@"; do
    case $a in
        --dry-run) DRY=1 ;;
        -h | --help) sed -n '2,13p' "$0"; exit 0 ;;
        -*) echo "error: unknown flag $a (expected --dry-run)" >&2; exit 2 ;;
        *) OUTDIR=$a ;;
    esac
done
OUTDIR=${OUTDIR:-${OUT:-}}
[ -n "$OUTDIR" ] || { echo "error: give the output folder as argument or in \$OUT" >&2; exit 2; }
mkdir -p "$OUTDIR"
OUTDIR=$(cd "$OUTDIR" && pwd)
if [ "$DRY" = 1 ]; then
    DEV=cpu BIN=${VISMVS_BIN_DIR:-target/debug} PY=${PYTHON:-.venv/bin/python}
    SCENES=2 VIEWS=6 W=64 H=48 STEPS=2 THREADS=1 PHOTOS=()
else
    DEV=cuda BIN=${GPU_BIN:-gpu-bin} PY=${PYTHON:-python3}
    SCENES=240 VIEWS=12 W=320 H=256 STEPS=${STEPS:-1500} THREADS=$(nproc)
    [ -d data/photos ] || { echo "error: data/photos missing: run scripts/fetch_photos.sh here and carry data/photos" >&2; exit 2; }
    PHOTOS=(--photos data/photos)
fi
BUDGET=${SECONDS_BUDGET:-300}
TORCH_LIB=$("$PY" tests/parity/gpu_check.py torch-lib)
export LD_LIBRARY_PATH=$TORCH_LIB${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
DATA=$TMP/synth_train
t0=$(date +%s)
"$BIN/vismvs-synth" --out "$DATA" --scenes "$SCENES" --views "$VIEWS" --width "$W" --height "$H" \
    --seed 1000 "${PHOTOS[@]}" > /dev/null
echo "gpu_train: rendered $SCENES scenes in $(( $(date +%s) - t0 )) s"
# configs/train/synth_leg4.yaml with this machine's data, device and steps: data and
# val sections as there (1 to 5 sources per sample, drawn from the top 5), a new run from the
# shipped weights.
sed -e "s#root: data/synth_train#root: $DATA#" \
    -e "s#^  run_dir: .*#  run_dir: $TMP/run#" \
    -e "s#^  init: .*#  init: $ROOT/checkpoints/vismvsnet-synth.safetensors#" \
    -e "s#^  steps: .*#  steps: $STEPS#" \
    -e "s#^  threads: .*#  threads: $THREADS#" \
    -e "s#^  device: .*#  device: $DEV#" \
    -e "s#^  checkpoint_every: .*#  checkpoint_every: 25#" \
    configs/train/synth_leg4.yaml > "$TMP/train.yaml"
grep -q "root: $DATA" "$TMP/train.yaml" && grep -q "device: $DEV" "$TMP/train.yaml" \
    || { echo "error: configs/train/synth_leg4.yaml no longer has the fields this script sets" >&2; exit 1; }
# Stops at the time budget with the newest checkpoint kept (the run resumes from it elsewhere).
set +e
timeout --signal=INT "$BUDGET" "$BIN/vismvs-train" --config "$TMP/train.yaml" > "$OUTDIR/train_console.txt" 2>&1
rc=$?
set -e
tail -3 "$OUTDIR/train_console.txt"
# The newest complete checkpoint: its .json is written last.
last=$(ls "$TMP/run"/step_*.json 2>/dev/null | sort | tail -1 || true)
[ -n "$last" ] || { echo "error: no checkpoint written (vismvs-train exit $rc)" >&2; exit 1; }
base=${last%.json}
for ext in safetensors yaml state.safetensors json; do cp "$base.$ext" "$OUTDIR/"; done
cp "$TMP/run/log.csv" "$OUTDIR/log.csv"
echo "gpu_train: $(basename "$base") after $(( $(date +%s) - t0 )) s (vismvs-train exit $rc), in $OUTDIR"
