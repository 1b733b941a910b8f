"""Dock 4, Reconstruct 3D: both phases; a 3D Points layer coloured by z and a
Vectors layer of bonds coloured by z, the viewer in 3D; both σ traces."""

from __future__ import annotations

import numpy as np
from magicgui.widgets import CheckBox, ComboBox, Container, FloatSpinBox, PushButton
from napari.utils.notifications import show_error, show_info

from ..core.reconstruct import iter_reconstruct_3d_views
from ._docking import mark_stage
from ._layers import bond_vectors3d, fit_camera, points3d, points_edited, upsert
from ._plots import PlotCanvas, plot_colorbar, plot_traces, wrapped_label
from ._state import (
    ATOMS_3D,
    BONDS_3D,
    atoms_name,
    current_views,
    load_settings,
    save_settings,
    session,
)


class ReconstructWidget(Container):
    """Run the two 3D phases on the fitted (and identified) views."""

    def __init__(self, napari_viewer):
        super().__init__(labels=True)
        self.viewer = napari_viewer
        self.session = session(napari_viewer)
        saved = load_settings("reconstruct")
        gauges = ["prior", "level", "nominal"]
        self.gauge = ComboBox(label="tilt gauge", choices=gauges,
                              value=saved.get("gauge") if saved.get("gauge") in gauges
                              else "prior",
                              tooltip="prior: the goniometer's tilt within its accuracy, "
                                      "the sample's mean slope measured; level: the field "
                                      "of view assumed level; nominal: tilt and axis held")
        self.tilt_accuracy = FloatSpinBox(label="tilt accuracy (°)", min=0.01, max=10.0,
                                          step=0.1, value=saved.get("tilt_accuracy", 0.5))
        self.add_atoms = CheckBox(text="add atoms one view missed",
                                  value=saved.get("add_atoms", True))
        self.image_phase = CheckBox(text="phase 2: fit both images",
                                    value=saved.get("image_phase", True))
        self.prior = CheckBox(text="bending prior (off by default)",
                              value=saved.get("prior", False))
        self.run_btn = PushButton(text="Reconstruct 3D")
        self.cancel_btn = PushButton(text="Cancel", enabled=False)
        self.status = wrapped_label()
        self.plot = PlotCanvas()
        self.run_btn.changed.connect(self.run)
        self.cancel_btn.changed.connect(self.cancel)
        self.extend([self.gauge, self.tilt_accuracy, self.image_phase, self.add_atoms,
                     self.prior, self.run_btn, self.cancel_btn])
        self.native.layout().addWidget(self.status.native)
        self.colorbar = PlotCanvas(height=0.9)
        self.native.layout().addWidget(self.colorbar)
        self.native.layout().addWidget(self.plot)
        self.worker = None
        mark_stage(self, 4)   # tabs with the other stages once docked

    def run(self, _=None):
        s = self.session
        try:
            views = current_views(self.viewer)
            for k in views:
                m = s.models.get(k)
                if m is None and atoms_name(k) in self.viewer.layers:
                    from ._project import model_from_layer

                    m = s.models[k] = model_from_layer(self.viewer.layers[atoms_name(k)])
                if m is None:
                    raise ValueError(f"fit the atoms of view {k} first")
                if points_edited(self.viewer.layers[atoms_name(k)], m):
                    raise ValueError(f"the atoms of view {k} were edited: press 'Refine from "
                                     f"current points' in Fit atoms first")
        except (ValueError, KeyError) as exc:
            self.status.value = "⚠ " + str(exc)
            show_error(str(exc))
            return
        ks = list(views)
        kw = dict(axes_deg=tuple(s.axes()), tilt_gauge=self.gauge.value,
                  image_phase=self.image_phase.value,
                  prior="bending" if self.prior.value else None,
                  tilt_accuracy_deg=float(self.tilt_accuracy.value),
                  add_atoms=self.add_atoms.value)
        save_settings("reconstruct", {"gauge": self.gauge.value,
                                      "image_phase": self.image_phase.value,
                                      "prior": self.prior.value,
                                      "tilt_accuracy": float(self.tilt_accuracy.value),
                                      "add_atoms": self.add_atoms.value})
        from ._worker import run_generator

        self.cancel_btn.enabled, self.run_btn.enabled = True, False
        idn = s.identification      # the Network dock's: one (two views) or one per view ≥ 2
        idns = (None if idn is None else list(idn) if isinstance(idn, list) else [idn])
        if idns is not None and len(idns) != len(ks) - 1:
            idns = None             # made for another number of views: identify again
        self.worker = run_generator(iter_reconstruct_3d_views, [views[k] for k in ks],
                                    [s.models[k] for k in ks], None, idns,
                                    desc="3D reconstruction",
                                    on_yield=self._progress, on_return=self.show_model,
                                    on_done=self._finished, status=self.status, **kw)

    def cancel(self, _=None):
        if self.worker is not None:
            self.worker.quit()
            self.status.value = "cancelled: the previous 3D model is kept"

    def _finished(self):
        self.worker = None
        self.cancel_btn.enabled, self.run_btn.enabled = False, True

    def _progress(self, p):
        self.status.value = f"{p.phase}: {p.message}"

    def show_model(self, m):
        self.session.model3d = m
        data, feats = points3d(m)
        lo, hi = np.percentile(m.positions[:, 2], [1, 99]) if m.n_atoms else (0, 1)
        hi = hi if hi > lo else lo + 1e-3
        upsert(self.viewer, ATOMS_3D, "points", data, features=feats, face_color="z",
               face_colormap="viridis", face_contrast_limits=(lo, hi), size=0.7,
               border_width=0, scale=(1, 1, 1))
        vec, vf = bond_vectors3d(m.positions, m.bonds)
        upsert(self.viewer, BONDS_3D, "vectors", vec, features=vf, edge_color="z",
               edge_colormap="viridis", edge_contrast_limits=(lo, hi), edge_width=0.15,
               vector_style="line", scale=(1, 1, 1))
        hidden = [ly.name for ly in self.viewer.layers if ly.ndim == 2 and ly.visible]
        for ly in self.viewer.layers:
            if ly.ndim == 2:
                ly.visible = False
        if self.viewer.dims.ndisplay == 3:     # a rerun: what the first run hid stays hidden
            hidden += list(self.session.hidden_for_3d)
        self.session.hidden_for_3d = tuple(dict.fromkeys(hidden))
        self.viewer.dims.ndisplay = 3
        fit_camera(self.viewer)
        sl, add = m.params.get("sample_slope"), m.params.get("added_atoms")
        extra = ""
        if sl:
            extra += (f"; mean slope {sl['x_deg']:+.2f}° (x), {sl['y_deg']:+.2f}° (y)"
                      + ("" if sl["measured"] else " assumed"))
        if add and add["n_added"]:
            extra += f"; {add['n_added']} atoms added in 3D"
        ch = m.params.get("changed_atoms") or []
        if ch:
            extra += f"; {len(ch)} atoms changed between the exposures, left out"
        tilts = ", ".join(f"{g.tilt_deg:.2f}°" for g in m.geometries[1:])
        axes = ", ".join(f"{g.axis_deg:.2f}°" for g in m.geometries[1:])
        self.status.value = (f"{m.n_atoms} atoms from {m.n_views} views; tilt {tilts}, axis "
                             f"{axes}, z {lo:.2f} … {hi:.2f} Å (colour)" + extra
                             + "".join(f"\n⚠ {w}" for w in m.warnings))
        plot_traces(self.plot, [m.trace1, m.trace2], "phase 1 (positions), phase 2 (images)")
        plot_colorbar(self.colorbar, lo, hi)
        show_info(f"3D model of {m.n_atoms} atoms")
