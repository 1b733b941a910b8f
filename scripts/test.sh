#!/usr/bin/env bash
# Install what the tests need and run them: bash scripts/test.sh [pytest args]
source "$(dirname "$0")/_env.sh"
# headless Qt for the napari tests (Xvfb and the xcb libraries Qt 6 loads)
apt_install xvfb libxcb-icccm4 libxcb-keysyms1 libxcb-image0 libxcb-randr0 \
  libxcb-render-util0 libxcb-shape0 libxcb-xinerama0 libxcb-xkb1 libxcb-cursor0 \
  libxkbcommon-x11-0 libgl1 libegl1 libdbus-1-3 libfontconfig1
.venv/bin/python -m pip install -q -e ".[testing]"
.venv/bin/grain3d compile      # the image kernels, once per install (else the first fit)
exec .venv/bin/python -m pytest "$@"
