#!/usr/bin/env bash
# Renders a synthetic dataset once: does nothing when OUT/synth.json exists, else renders into
# OUT.partial with the photo textures of data/photos and renames it, so an interrupted render
# never looks complete. The renderer is deterministic: the same arguments give the same bytes.
#   usage: scripts/render_once.sh OUT SCENES VIEWS WIDTH HEIGHT SEED   (after the release build)
set -euo pipefail
cd "$(dirname "$0")/.."
[ $# -eq 6 ] || { echo "usage: $0 OUT SCENES VIEWS WIDTH HEIGHT SEED" >&2; exit 2; }
OUT=$1
[ -f "$OUT/synth.json" ] && exit 0
echo "render_once: rendering $OUT ($2 scenes, $3 views, $4x$5, seed $6)" >&2
rm -rf "$OUT.partial"
target/release/vismvs-synth --out "$OUT.partial" --scenes "$2" --views "$3" --width "$4" \
  --height "$5" --seed "$6" --photos data/photos > /dev/null
mv "$OUT.partial" "$OUT"
