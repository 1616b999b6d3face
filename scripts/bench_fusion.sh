#!/usr/bin/env bash
# Fusion benchmark (figures in docs/performance.md): 49 views of 800x592 depth maps, default
# settings (3 prob thresholds, 10 sources, 3 consistent, 1 px, 1 %).
# The depth maps are the exact GT of a synthetic DTU-like scene (49 views on a spherical cap,
# rendered at 800x592 directly), the prob maps are 1, cams and images are copied: the layout of
# the inference output (the official `test.py`). The scene is rendered once and kept in $WORK.
#   scripts/bench_fusion.sh            # build, render if needed, fuse, score against gt/points.ply
#   THREADS=1 EVAL=0 scripts/bench_fusion.sh
#   STAGES=1 scripts/bench_fusion.sh    # the names of a one-stage network's output
set -euo pipefail
cd "$(dirname "$0")/.."
WORK=${WORK:-target/bench_fusion}
THREADS=${THREADS:-2}
EVAL=${EVAL:-1}
PY=${PY:-.venv/bin/python}

cargo build --release --bin vismvs-synth --bin vismvs-fuse --bin vismvs-eval
SCENE="$WORK/synth/scene_000"
if [ ! -f "$SCENE/gt/points.ply" ]; then
  echo "rendering the 49-view scene (once)..."
  target/release/vismvs-synth --out "$WORK/synth" --scenes 1 --views 49 --width 800 --height 592 \
    --layout cap --supersampling 1 --seed 1
fi

DATA="$WORK/infer"
rm -rf "$DATA" && mkdir -p "$DATA"
# The names of an N-stage network's output (vismvsnet::io::OutputNames): flowN depth and cam,
# one prob map per stage.
STAGES=${STAGES:-3}
"$PY" - "$SCENE" "$DATA" "$STAGES" <<'PYEOF'
import shutil, sys, pathlib
import numpy as np
scene, data = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
n = int(sys.argv[3])
ones = {}
for cam in sorted((scene / "cams").glob("*_cam.txt")):
    i = int(cam.name[:8])
    depth = scene / f"rendered_depth_maps/{i:08d}.pfm"
    with open(depth, "rb") as f:
        f.readline()
        w, h = map(int, f.readline().split())
    if (w, h) not in ones:
        ones[(w, h)] = b"Pf\n%d %d\n-1.0\n" % (w, h) + np.ones((h, w), "<f4").tobytes()
    shutil.copy(depth, data / f"{i:08d}_flow{n}.pfm")
    for s in range(1, n + 1):
        (data / f"{i:08d}_flow{s}_prob.pfm").write_bytes(ones[(w, h)])
    shutil.copy(cam, data / f"cam_{i:08d}_flow{n}.txt")
    shutil.copy(scene / f"blended_images/{i:08d}.jpg", data / f"{i:08d}.jpg")
print(f"{len(list(data.glob(f'*_flow{n}.pfm')))} views of {w}x{h} in {data}")
PYEOF

echo "fusing with RAYON_NUM_THREADS=$THREADS ..."
t0=$(date +%s.%N)
RAYON_NUM_THREADS=$THREADS target/release/vismvs-fuse --data "$DATA" --pair "$SCENE/cams/pair.txt" \
  --out "$WORK/fused.ply" | tail -n 3
t1=$(date +%s.%N)
echo "fusion wall time: $(echo "$t1 - $t0" | bc) s (49 views, 800x592, $THREADS threads)"

if [ "$EVAL" = 1 ]; then
  # tau = 3 base depth intervals of view 0.
  TAU=$(awk 'NR==12 {print 3*$2}' "$SCENE/cams/00000000_cam.txt")
  target/release/vismvs-eval points --pred "$WORK/fused.ply" --gt "$SCENE/gt/points.ply" --tau "$TAU" \
    --error-ply "$WORK/fused_error.ply" --json "$WORK/points.json"
fi
