#!/usr/bin/env bash
# The test suite, from a fresh machine: set-up, then every test with the validation layers on.
set -euo pipefail
cd "$(dirname "$0")/.."
tools/setup.sh
cargo test --workspace
