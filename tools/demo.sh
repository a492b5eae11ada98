#!/usr/bin/env bash
# The main job from a fresh machine: set up, build, and run `stylecity demo`: generate the
# procedural demo city, stylize it with the bundled CC0 style photo (the VGG-19 weights are
# fetched on first use), and write the stylized glTF, before/after renders and a contact sheet.
# Arguments go to `stylecity demo` (e.g. --quick, --out DIR, --resume).
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh
cargo build --release --bin stylecity
target/release/stylecity demo "$@"
