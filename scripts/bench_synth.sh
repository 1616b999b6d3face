#!/usr/bin/env bash
# Times vismvs-synth: one scene, 20 views, 640x512, with 2 rayon threads (the README's "about
# 6 s" on 2 cores). Prints wall and CPU time per run; on a shared machine the CPU time
# (user + sys) / 2 is the wall time two free cores would give.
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
