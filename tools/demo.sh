#!/usr/bin/env bash
# The main job from a fresh machine: set up, build, and run `stylecity demo`: generate the
# procedural demo city, stylize it with the bundled CC0 style photo (the VGG-19 weights are
# fetched on first use), and write the stylized glTF, before/after renders, a contact sheet and
# report.html; then measure it (`stylecity eval`, into the report) and open the stylized city in
# CesiumJS (tools/viewer_check.sh) for the report's screenshot. Arguments go to `stylecity demo`
# (e.g. --quick, --artistic, --out DIR, --resume).
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh
cargo build --release --bin stylecity
target/release/stylecity demo "$@"
out=out/demo
run=stylized
style=style.png
while [ $# -gt 0 ]; do
  case "$1" in
    --out) out="$2"; shift ;;
    --out=*) out="${1#--out=}" ;;
    --artistic) run=artistic; style=painting.jpg ;;
  esac
  shift
done
run="$out/$run"
# eSSIM, style distances, edge energy, per-class colours and seam_delta, into report.html.
target/release/stylecity eval --run "$run" --style "$out/$style" --scene "$out/city/city.gltf"
# A failed viewer check fails the demo, but the report is still named: it shows the rest.
status=0
tools/viewer_check.sh "$run" "$run/viewer.png" >/dev/null || status=$?
echo "report: $run/report.html"
exit $status
