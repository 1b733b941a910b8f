#!/usr/bin/env bash
# Install napari-grain3d and run the demo on the bundled sample: bash scripts/demo.sh [OUTDIR]
source "$(dirname "$0")/_env.sh"
.venv/bin/python -m pip install -q -e .
.venv/bin/grain3d compile      # the image kernels, once per install (else the first fit)
exec .venv/bin/grain3d demo -o "${1:-grain3d-demo}"
