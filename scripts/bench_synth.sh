#!/usr/bin/env bash
# Times vismvs-synth at the demo's held-out scene size: one scene, 20 views, 640x512, with 2 rayon
# threads. Target (issue 4): under 10 s on 2 cores. Prints wall and CPU time per run; on a shared
# machine the CPU time (user + sys) / 2 is the wall time two free cores would give.
#
# Measured 2026-12-12 on the shared 2-core machine (load average ~16, so wall >> CPU / 2):
#   seed 0 (cap layout, 7 primitives), DEBUG profile (vismvsnet opt-level 1): 18.1 s user + 1.3 s sys
#   = 19.4 s CPU, i.e. ~9.7 s on two free cores; 93 s wall under the load; 870 MB peak RSS;
#   87 MB written (57 MB of it gt/points.ply, 2.19 M points at spacing 0.0036).
#   The release number was not measured yet (the release build did not finish in time): rerun this.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --bin vismvs-synth
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
for seed in ${SEEDS:-0 1 2}; do
  /usr/bin/time -f "seed $seed: %e s wall, %U s user, %S s sys, %M KB peak RSS" \
    env RAYON_NUM_THREADS=2 target/release/vismvs-synth --out "$out/s$seed" --scenes 1 \
      --views 20 --width 640 --height 512 --seed "$seed"
done
du -sh "$out"/s* | sed 's/^/size: /'
