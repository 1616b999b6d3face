#!/usr/bin/env bash
# Speed of `vismvs-eval dtu` on a synthetic scan the size of a real DTU one (figures in
# docs/evaluation_dtu.md): SCALE=100 gives a 6.2M-point prediction and 3M GT points (a wavy
# surface, 0.25 mm noise, 2 % outliers and a 12-28 mm shell), written once into $WORK by
# tests/parity/dtu_eval_ref.py. Prints the per-step lines, the wall time and the peak RSS.
# REF=1 also times the NumPy/SciPy transcription of DTUeval-python's eval.py on the same scan
# (its radius search holds every neighbour list at once: keep SCALE at 10 or so for it).
#   scripts/bench_dtu_eval.sh
#   SCALE=10 REF=1 scripts/bench_dtu_eval.sh
set -euo pipefail
cd "$(dirname "$0")/.."
SCALE=${SCALE:-100}
REF=${REF:-0}
WORK=${WORK:-target/bench_dtu_eval/scale$SCALE}
PY=${PY:-.venv/bin/python}

cargo build --release --bin vismvs-eval
if [ ! -f "$WORK/pred/scan1.ply" ]; then
  "$PY" tests/parity/dtu_eval_ref.py make --out "$WORK" --scans 1 --scale "$SCALE"
fi
/usr/bin/time -f "vismvs-eval dtu: %e s wall, %U s user, peak RSS %M KB" \
  target/release/vismvs-eval dtu --pred "$WORK/pred/scan1.ply" --dataset-dir "$WORK" --scan 1 \
  --json "$WORK/ours.json"
if [ "$REF" = 1 ]; then
  /usr/bin/time -f "eval.py transcription: %e s wall, peak RSS %M KB" \
    "$PY" tests/parity/dtu_eval_ref.py eval --pred "$WORK/pred/scan1.ply" --dataset-dir "$WORK" \
    --scan 1 --json "$WORK/ref.json"
  "$PY" - "$WORK/ours.json" "$WORK/ref.json" <<'PYEOF'
import json, sys
ours, ref = json.load(open(sys.argv[1]))["scans"][0], json.load(open(sys.argv[2]))
keys = ["accuracy", "completeness", "overall"]
print("max |ours - eval.py| over", keys, max(abs(ours[k] - ref[k]) for k in keys), "mm")
PYEOF
fi
