#!/usr/bin/env bash
# Installs the benches' peer (JAX for the CPU, from PyPI) for the current user. The field and vgg
# benches run without it and then print `peer=unavailable`.
set -euo pipefail
python3 -c 'import jax' 2>/dev/null && exit 0
python3 -m pip install --user --quiet 'jax[cpu]'
