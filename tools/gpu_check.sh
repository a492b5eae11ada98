#!/usr/bin/env bash
# The speed check for a machine with a real GPU: builds, then runs the field and vgg benches
# (each beside its JAX peer when JAX is installed) and a short stylize (`stylecity demo --quick`),
# printing the card's name with every figure. The runs take under 8 minutes on a discrete GPU;
# the build comes first and is timed apart. It needs only a Vulkan driver: no lavapipe and no
# validation layers (they stay off unless STYLECITY_VALIDATION is set). The demo needs the VGG-19
# weights: `stylecity weights fetch` when there is a network, else copy ~/.cache/stylecity from a
# machine that has them (or set STYLECITY_WEIGHTS_DIR).
# Usage: tools/gpu_check.sh [OUT_DIR]   (default target/gpu_check; logs of each step land there)
set -uo pipefail
cd "$(dirname "$0")/.."
out=${1:-target/gpu_check}
mkdir -p "$out"

started=$(date +%s)
cargo build --release --bin stylecity && cargo bench --no-run --bench field --bench vgg \
  || { echo "gpu_check: build failed" >&2; exit 1; }
echo "gpu_check_build_s=$(( $(date +%s) - started ))"

bin=target/release/stylecity
device_line=$("$bin" info 2>/dev/null | grep '^device=' | head -n1)
if [ -z "$device_line" ]; then
  echo "gpu_check: stylecity info found no Vulkan device" >&2
  exit 1
fi
# The card as the engine opens it (STYLECITY_DEVICE picks another; a name with spaces comes
# quoted), spaces made underscores.
card=$(sed -n -e 's/^device="\([^"]*\)".*/\1/p' -e 's/^device=\([^" ][^ ]*\).*/\1/p' \
  <<<"$device_line" | tr ' ' '_')
if command -v vulkaninfo >/dev/null; then
  vulkaninfo --summary 2>/dev/null | grep -E 'deviceName|driverInfo' | sed 's/^/gpu_check_vulkaninfo: /'
fi
case "$card" in
  llvmpipe*) echo "gpu_check: warning: the engine opened lavapipe, not a GPU; the figures are CPU figures" >&2 ;;
esac
echo "$device_line"

# Runs one step under a time limit, prefixing each key=value line with the card.
step() {
  local name=$1 limit=$2
  shift 2
  local t0 rc
  t0=$(date +%s)
  timeout "$limit" "$@" >"$out/$name.log" 2>&1
  rc=$?
  grep '=' "$out/$name.log" | grep -v '^\s*Compiling\|^\s*Finished\|^\s*Running' | sed "s|^|card=$card step=$name |"
  echo "card=$card step=$name rc=$rc wall_s=$(( $(date +%s) - t0 ))"
  [ "$rc" -eq 124 ] && echo "gpu_check: $name passed its ${limit}s limit (log: $out/$name.log)" >&2
  return 0
}

benches_started=$(date +%s)
step field 120 cargo bench --bench field
VGG_BENCH_512=1 step vgg 150 cargo bench --bench vgg
step demo_quick 200 env STYLECITY_PROFILE=1 "$bin" demo --quick --out "$out/demo"
# The convolution kernels the demo measured on this card, with their times (`stylecity info`).
"$bin" info 2>&1 | sed -n 's/^  \(vgg conv3x3 .*\)/card='"$card"' tuned: \1/p'
echo "card=$card gpu_check_run_s=$(( $(date +%s) - benches_started ))"
