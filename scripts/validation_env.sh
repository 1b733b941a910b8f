#!/usr/bin/env bash
# The validation scripts' environment, .venv-validation: abTEM and LAMMPS
# (bash scripts/validation_env.sh; then .venv-validation/bin/python validation/...).
# Not .venv: abTEM needs zarr >= 3, the tests' rosettasciio[zspy] zarr < 3.
VENV=.venv-validation
source "$(dirname "$0")/_env.sh"
"$VENV/bin/python" -m pip install -q -e ".[validation,relax]"
"$VENV/bin/grain3d" compile
