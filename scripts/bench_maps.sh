#!/usr/bin/env bash
# A/B timing of the CPU-side map code (fusion, depth metrics, the synthetic renderer) between two
# builds of vismvs-fuse, vismvs-eval and vismvs-synth, run interleaved (A B A B ...) so that a
# changing machine load hits both alike; every pair of runs must give byte-identical outputs.
#   A=old/bin B=target/release scripts/bench_maps.sh       # folders holding the three binaries
#   REPS_FUSE=4 REPS=7 scripts/bench_maps.sh
# Needs data/photos (scripts/fetch_photos.sh). Inputs: the 49-view 800x592 scene and inference-layout folder of scripts/bench_fusion.sh (run
# it once first), and a prediction folder made from that scene here: each GT depth map
# subsampled 2x with 1 % noise, and random pair uncertainty maps for the first 3 sources.
set -euo pipefail
cd "$(dirname "$0")/.."
A=${A:?folder of the old binaries}
B=${B:-target/release}
WORK=${WORK:-target/bench_fusion}
REPS_FUSE=${REPS_FUSE:-4}
REPS=${REPS:-7}
PY=${PY:-.venv/bin/python}
SCENE="$WORK/synth/scene_000"
[ -f "$WORK/infer/00000000_flow3.pfm" ] || { echo "run scripts/bench_fusion.sh first" >&2; exit 1; }

PRED="$WORK/eval_pred"
if [ ! -f "$PRED/00000000_flow3.pfm" ]; then
  "$PY" - "$SCENE" "$PRED" <<'PYEOF'
import sys, pathlib
import numpy as np
scene, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
out.mkdir(parents=True, exist_ok=True)
rng = np.random.default_rng(0)
def read_pfm(p):
    with open(p, "rb") as f:
        f.readline(); w, h = map(int, f.readline().split()); f.readline()
        return np.frombuffer(f.read(), "<f4").reshape(h, w)
def write_pfm(p, a):
    h, w = a.shape
    p.write_bytes(b"Pf\n%d %d\n-1\n" % (w, h) + np.ascontiguousarray(a, "<f4").tobytes())
words = (scene / "cams/pair.txt").read_text().split()
i = 1
for _ in range(int(words[0])):
    ref, k = int(words[i]), int(words[i + 1])
    srcs = [int(s) for s in words[i + 2:i + 2 + 2 * k:2]]
    i += 2 + 2 * k
    d = read_pfm(scene / f"rendered_depth_maps/{ref:08d}.pfm")[::2, ::2]
    write_pfm(out / f"{ref:08d}_flow3.pfm", d * (1 + 0.01 * rng.standard_normal(d.shape)).astype("f4"))
    for s in srcs[:3]:
        write_pfm(out / f"{ref:08d}_flow3_uncert_{s:08d}.pfm", rng.standard_normal(d.shape).astype("f4"))
PYEOF
fi

# Seconds of wall time of one command, its output discarded.
seconds() {
  local t0 t1
  t0=$(date +%s.%N)
  "$@" >/dev/null 2>&1
  t1=$(date +%s.%N)
  echo "$t1 - $t0" | bc
}
OUT="$WORK/bench_maps"
rm -rf "$OUT" && mkdir -p "$OUT"
for rep in $(seq "$REPS_FUSE"); do
  for side in A B; do
    bin=${!side}
    s=$(seconds env RAYON_NUM_THREADS=2 "$bin/vismvs-fuse" --data "$WORK/infer" \
      --pair "$SCENE/cams/pair.txt" --out "$OUT/fused_$side.ply")
    echo -e "fuse\t$rep\t$side\t$s" | tee -a "$OUT/times.tsv"
  done
  cmp "$OUT/fused_A.ply" "$OUT/fused_B.ply"
done
for rep in $(seq "$REPS"); do
  for side in A B; do
    bin=${!side}
    rm -rf "$OUT/synth_$side"
    s=$(seconds env RAYON_NUM_THREADS=2 "$bin/vismvs-synth" --out "$OUT/synth_$side" --scenes 2 \
      --views 10 --width 320 --height 256 --seed 5 --photos data/photos)
    echo -e "synth\t$rep\t$side\t$s" | tee -a "$OUT/times.tsv"
    s=$(seconds env RAYON_NUM_THREADS=2 "$bin/vismvs-eval" depth --pred "$PRED" --gt "$SCENE" \
      --json "$OUT/eval_$side.json")
    echo -e "eval\t$rep\t$side\t$s" | tee -a "$OUT/times.tsv"
  done
  diff -r "$OUT/synth_A" "$OUT/synth_B"
  cmp "$OUT/eval_A.json" "$OUT/eval_B.json"
done
echo "outputs identical"
# Medians per command and side, and B / A.
for what in fuse eval synth; do
  a=$(awk -v w=$what '$1 == w && $3 == "A" {print $4}' "$OUT/times.tsv" | sort -g | awk '{v[NR] = $1} END {print (NR % 2) ? v[(NR + 1) / 2] : (v[NR / 2] + v[NR / 2 + 1]) / 2}')
  b=$(awk -v w=$what '$1 == w && $3 == "B" {print $4}' "$OUT/times.tsv" | sort -g | awk '{v[NR] = $1} END {print (NR % 2) ? v[(NR + 1) / 2] : (v[NR / 2] + v[NR / 2 + 1]) / 2}')
  echo "$what: median A $a s, B $b s, B / A $(echo "scale=3; $b / $a" | bc)"
done
