#!/usr/bin/env bash
# The main job until `stylecity demo` (the end-to-end stylizer) lands: set up, build, distil a
# neural texture field from a bundled CC0 photo on the Vulkan device, and bake it back at twice
# the resolution. Outputs go to the folder given (default out/demo).
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh
cargo build --release
out=${1:-out/demo}
mkdir -p "$out"
target/release/stylecity info
target/release/stylecity field fit --texture tools/data/styles/venice_sunset.png \
  --out "$out/venice.field" --steps 300
target/release/stylecity field bake --field "$out/venice.field" --size 1024x768 \
  --out "$out/venice_2x.png"
echo "demo: wrote $out/venice.field and $out/venice_2x.png"
