#!/usr/bin/env bash
# README, "How big the field is": `stylecity field fit` at stylize's field shape, 300 steps of
# 4,096 samples, over the table sizes of each photograph (the assimp ones from Debian's
# assimp-testmodels, which tools/setup.sh installs). Prints one line per run.
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${1:-target/release/stylecity}
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
assimp=/usr/share/assimp/models
run() {
  local image=$1
  shift
  for t in "$@"; do
    printf '%s log2_table=%s ' "$(basename "$image")" "$t"
    "$bin" field fit --texture "$image" --out "$out/f.field" --steps 300 --batch 4096 \
      --width 32 --layers 2 --log2-table "$t" | tr ' ' '\n' | grep -E '^(psnr_db|params)=' |
      tr '\n' ' '
    echo
  done
}
run tools/data/styles/venice_sunset.png 10 12 13 14 16 18
run "$assimp/Collada/Collada_Sample.jpg" 10 12 14 16 18
run tools/data/styles/city_overcast.png 10 12 13 14 16 18
run "$assimp/3DS/IMAGE2.jpg" 10 12 14 16
run "$assimp/OBJ/drkwood2.jpg" 10 12 14 16
