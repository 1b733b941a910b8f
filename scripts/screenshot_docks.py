"""The README's picture of the five stages as a user gets them: the sample pair
opened, then *Plugins ▸ napari-grain3d ▸ All stages*, in a 1600×1000 window.

    xvfb-run -a -s "-screen 0 1600x1000x24" .venv/bin/python scripts/screenshot_docks.py [OUT.png]

Writes ``docs/images/all_stages.png`` (or OUT.png) and, beside it,
``all_stages_tabs.png``: the dock panel with each stage's tab raised in turn,
side by side; both quantised to a small palette to stay a few hundred kB."""

from __future__ import annotations

import importlib.util
import os
import sys
import time
from pathlib import Path

if importlib.util.find_spec("PyQt6") and "QT_API" not in os.environ:
    os.environ["QT_API"] = "pyqt6"        # napari warns (on screen) about PyQt5

import napari  # noqa: E402
import numpy as np  # noqa: E402
from qtpy.QtWidgets import QApplication  # noqa: E402

W, H = 1600, 1000


def pump(seconds=0.5):
    app = QApplication.instance()
    end = time.time() + seconds
    while time.time() < end:
        app.processEvents()
        time.sleep(0.02)


def main(out="docs/images/all_stages.png"):
    from napari._app_model import get_app_model

    from napari_grain3d._widgets._docking import STAGES, stage_docks, tab_groups

    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    viewer = napari.Viewer(show=True)
    win = viewer.window._qt_window
    win.resize(W, H)
    pump()
    viewer.open_sample("napari-grain3d", "grain_boundary_pair")   # File ▸ Open Sample
    # Plugins ▸ napari-grain3d ▸ All stages: what the menu entry runs
    get_app_model().commands.execute_command("napari-grain3d.all_stages").result()
    pump(1.0)
    win.resize(W, H)
    pump(1.0)
    if tab_groups(win) != [list(STAGES)]:
        raise SystemExit(f"the stages are not tabbed in order: {tab_groups(win)}")
    img = np.asarray(viewer.screenshot(canvas_only=False, flash=False))[..., :3]
    save(img, out)
    # and each stage's tab raised in turn, the dock panel side by side, so that
    # every stage's labels can be read in one picture
    crops = []
    for k, dock in stage_docks(win).items():
        dock.show()
        dock.raise_()
        pump(0.5)
        shot = np.asarray(viewer.screenshot(canvas_only=False, flash=False))[..., :3]
        g = dock.geometry()
        crops.append(shot[g.top():g.bottom() + 1, g.left():g.right() + 1])
    h = max(c.shape[0] for c in crops)
    strip = np.concatenate([np.pad(c, ((0, h - c.shape[0]), (0, 6), (0, 0)))
                            for c in crops], axis=1)
    save(strip, out.with_name(out.stem + "_tabs.png"))
    viewer.close()


def save(img, path):
    from PIL import Image

    pic = Image.fromarray(np.ascontiguousarray(img)).quantize(
        colors=64, method=Image.Quantize.MEDIANCUT)
    pic.save(path, optimize=True)
    print(f"wrote {path} ({img.shape[1]}×{img.shape[0]}, {path.stat().st_size // 1024} kB)")


if __name__ == "__main__":
    main(*sys.argv[1:])
