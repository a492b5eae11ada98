#!/bin/sh
# Cross-checks `stylecity vgg features` against the independent numpy VGG-19 of
# tools/vgg_reference.py on a small bundled photo, tap by tap, to 1e-3 relative error.
#
# Usage: tools/vgg_crosscheck.sh [STYLECITY_BINARY]   (default: target/release/stylecity, built
# if missing). Weights: $VGG_WEIGHTS, else stylecity's cache (`stylecity weights fetch`).
# Needs python3 with numpy and pillow (pip install numpy pillow).
set -eu
root=$(cd "$(dirname "$0")/.." && pwd)
bin=${1:-}
if [ -z "$bin" ]; then
    bin="${CARGO_TARGET_DIR:-$root/target}/release/stylecity"
    [ -x "$bin" ] || (cd "$root" && cargo build --release --bin stylecity)
fi
if ! python3 -c "import numpy, PIL" 2>/dev/null; then
    echo "vgg_crosscheck: python3 lacks numpy or pillow: pip install numpy pillow" >&2
    exit 1
fi
image="$root/tools/data/vgg/city_overcast_64x48.png"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
weights_flag=""
ref_weights_flag=""
if [ -n "${VGG_WEIGHTS:-}" ]; then
    weights_flag="--weights $VGG_WEIGHTS"
    ref_weights_flag="--weights $VGG_WEIGHTS"
fi
# shellcheck disable=SC2086
"$bin" vgg features "$image" --out "$tmp/engine.safetensors" $weights_flag
# shellcheck disable=SC2086
python3 "$root/tools/vgg_reference.py" "$image" --out "$tmp/reference.safetensors" $ref_weights_flag
python3 "$root/tools/vgg_compare.py" "$tmp/engine.safetensors" "$tmp/reference.safetensors" --tol 1e-3
