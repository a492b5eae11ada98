#!/usr/bin/env bash
# tools/viewer_check.sh OUT_PATH SCREENSHOT.png
# Opens a stylize output in CesiumJS (headless Chromium, WebGL on SwiftShader, offline) and takes
# a screenshot; exits non-zero on a console error, a failed request, or a blank canvas.
# OUT_PATH: a `stylecity stylize` output folder (its scene/), a tileset folder or tileset.json,
# or a .gltf/.glb. tools/setup.sh installs Chromium and the pinned npm packages.
set -euo pipefail
if [ $# -ne 2 ]; then
  echo "usage: $0 OUT_PATH SCREENSHOT.png" >&2
  exit 2
fi
here="$(cd "$(dirname "$0")" && pwd)"
path="$1"
[ -d "$path/scene" ] && path="$path/scene"
if [ -d "$path" ]; then
  if [ -e "$path/tileset.json" ]; then
    path="$path/tileset.json"
  else
    shopt -s nullglob
    models=("$path"/*.gltf "$path"/*.glb)
    if [ ${#models[@]} -ne 1 ]; then
      echo "viewer_check: $1 holds no tileset.json and not exactly one .gltf/.glb" >&2
      exit 2
    fi
    path="${models[0]}"
  fi
fi
if [ ! -x "${CHROMIUM:-/usr/bin/chromium}" ] || [ ! -d "$here/viewer/node_modules/cesium" ] \
  || [ ! -d "$here/viewer/node_modules/puppeteer-core" ]; then
  echo "viewer_check: Chromium or the viewer's npm packages are missing: run tools/setup.sh" >&2
  exit 3
fi
exec node "$here/viewer/check.mjs" "$path" "$2"
