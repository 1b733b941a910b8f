"""Screenshots of every stage of the plugin for the README, made headless.

    xvfb-run -a -s "-screen 0 1600x1000x24" .venv/bin/python scripts/screenshots.py [OUTDIR]

Opens the bundled sample pair, drives the five dock widgets exactly as a user
would (buttons), and saves one picture of the window per stage into
``docs/images`` (or OUTDIR)."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import napari
import numpy as np
from qtpy.QtWidgets import QApplication


def wait(w):
    app = QApplication.instance()
    while getattr(w, "worker", None) is not None:
        app.processEvents()
        time.sleep(0.05)
    for _ in range(20):
        app.processEvents()
        time.sleep(0.02)


def shot(viewer, out, name):
    wait(None)
    img = viewer.window.screenshot(flash=False, canvas_only=False)
    from imageio.v3 import imwrite

    imwrite(out / name, np.asarray(img))
    print("wrote", out / name)


def main(out="docs/images"):
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    viewer = napari.Viewer(show=True)
    viewer.window._qt_window.resize(1600, 1000)
    viewer.open_sample("napari-grain3d", "grain_boundary_pair")
    docks = {}
    for name in ("1. Views", "2. Fit atoms", "3. Network", "4. Reconstruct 3D", "5. Analyze"):
        dock, w = viewer.window.add_plugin_dock_widget("napari-grain3d", name, tabify=True)
        docks[name] = (dock, w)
    from qtpy.QtCore import Qt

    first = docks["1. Views"][0]
    wait(None)
    viewer.window._qt_window.resizeDocks([first], [460], Qt.Orientation.Horizontal)

    def show(name):
        dock, _ = docks[name]
        dock.show()
        dock.raise_()

    vw = docks["1. Views"][1]
    show("1. Views")
    vw.apply()
    # a contamination mask, as a user would draw it
    # (centre, radii) in pixels of view 2
    viewer.layers["mask view 2"].add_ellipses(np.array([[70.0, 440.0], [28.0, 36.0]]))
    vw.preview()
    viewer.layers["high-pass view 1"].visible = False
    shot(viewer, out, "gui_1_views.png")

    fw = docks["2. Fit atoms"][1]
    show("2. Fit atoms")
    fw.run()
    wait(fw)
    for ly in viewer.layers:
        ly.visible = ly.name in ("sample view 1 (0°)", "atoms view 1")
    viewer.reset_view()
    viewer.camera.zoom = viewer.camera.zoom * 3.0
    shot(viewer, out, "gui_2_fit.png")

    nw = docks["3. Network"][1]
    show("3. Network")
    nw.run()
    for ly in viewer.layers:
        ly.visible = ly.name in ("sample view 1 (0°)", "atoms view 1", "bonds view 1")
    shot(viewer, out, "gui_3_network.png")

    rw = docks["4. Reconstruct 3D"][1]
    show("4. Reconstruct 3D")
    rw.run()
    wait(rw)
    viewer.camera.angles = (-20, 35, 75)
    viewer.camera.zoom = viewer.camera.zoom * 0.95
    shot(viewer, out, "gui_4_reconstruct.png")

    aw = docks["5. Analyze"][1]
    show("5. Analyze")
    aw.run()
    aw.collect()
    shot(viewer, out, "gui_5_analyze.png")
    viewer.close()


if __name__ == "__main__":
    main(*sys.argv[1:])
