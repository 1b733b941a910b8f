"""Dock 2, Fit atoms: the 2D fit per view, an editable Points layer of atoms,
simulated and residual images, a live convergence plot, the aberrations."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from magicgui.widgets import (
    CheckBox,
    ComboBox,
    Container,
    FloatSpinBox,
    PushButton,
    SpinBox,
)
from napari.utils.notifications import show_error, show_info

from ..core.fit2d import FitSettings, iter_fit_atoms_2d, start_probe
from ..core.preparation import AUTO_HIGH_PASS_A, prepare_view
from ..core.progress import relay
from ..core.simulate import simulate_image
from ._docking import mark_stage
from ._layers import (atoms_features, points_edited, points_from_model,
                      positions_from_points, show_2d, upsert)
from ._plots import PlotCanvas, plot_traces, wrapped_label
from ._state import (
    atoms_name,
    current_views,
    load_settings,
    residual_name,
    save_settings,
    session,
    simulated_name,
)


def _fit_each(views, settings, inits):
    """Fit the views one after the other; yields (k, Progress), returns {k: Model2D}.
    ``settings`` is one :class:`FitSettings` or one per view."""
    out = {}
    for k, v in views.items():
        sk = settings[k] if isinstance(settings, dict) else settings
        s = sk if inits.get(k) is None else replace(sk, init=inits[k], max_rounds=0)
        out[k] = yield from relay(iter_fit_atoms_2d(v, s), lambda p, k=k: (k, p))
    return out


class FitWidget(Container):
    """Run the 2D fit; refine from the points as edited."""

    def __init__(self, napari_viewer):
        super().__init__(labels=True)
        self.viewer = napari_viewer
        self.session = session(napari_viewer)
        saved = load_settings("fit")
        self.which = ComboBox(label="fit", choices=self._which_choices, value="all views")
        self.seed = SpinBox(label="seed", min=0, max=2**31 - 1, value=saved.get("seed", 0))
        self.noise = ComboBox(label="noise", choices=["auto", "poisson", "gaussian"],
                              value=saved.get("noise", "auto"))
        self.background = ComboBox(label="background", choices=["auto", "raw", "high-pass"],
                                   value=saved.get("background", "auto"),
                                   tooltip="auto: raw counts fitted raw (Poisson); other "
                                           "intensities or a slow background high-pass "
                                           "filtered (Gaussian noise), as the CLI decides")
        self.high_pass = FloatSpinBox(label="high-pass σ (Å)", min=0.5, max=50, step=0.1,
                                      value=max(saved.get("high_pass", AUTO_HIGH_PASS_A)
                                                or AUTO_HIGH_PASS_A, 0.5))
        self.C30 = FloatSpinBox(label="C30 (Å, held)", min=-1e7, max=1e7, step=1000,
                                value=saved.get("C30", start_probe().aberrations.C30))
        self.fit_ab = CheckBox(text="fit aberrations", value=saved.get("fit_ab", True))
        self.run_btn = PushButton(text="Fit atoms")
        self.refine_btn = PushButton(text="Refine from current points")
        self.cancel_btn = PushButton(text="Cancel", enabled=False)
        self.status = wrapped_label()
        self.aberr = wrapped_label()
        self.plot = PlotCanvas()
        self.run_btn.changed.connect(lambda _=None: self.run(refine=False))
        self.refine_btn.changed.connect(lambda _=None: self.run(refine=True))
        self.cancel_btn.changed.connect(self.cancel)
        self.extend([self.which, self.seed, self.noise, self.background, self.high_pass,
                     self.C30, self.fit_ab,
                     self.run_btn, self.refine_btn, self.cancel_btn])
        self.native.layout().addWidget(self.status.native)
        self.native.layout().addWidget(self.aberr.native)
        self.native.layout().addWidget(self.plot)
        self.worker = None
        self._live = {}
        self.confirm = _ask          # replaced in tests
        mark_stage(self, 2)   # tabs with the other stages once docked

    # ---------------------------------------------------------------- inputs
    def settings(self) -> FitSettings:
        start = start_probe()
        return FitSettings(probe=replace(start, aberrations=replace(start.aberrations,
                                                                    C30=self.C30.value)),
                           seed=self.seed.value, noise=self.noise.value,
                           high_pass_A=(self.high_pass.value
                                        if self.background.value == "high-pass" else None),
                           fit_aberrations=self.fit_ab.value)

    def _which_choices(self, _=None):
        from .views import MAX_VIEWS

        return ["all views"] + [f"view {k}" for k in range(1, MAX_VIEWS + 1)]

    def _views(self):
        w = self.which.value
        ks = None if w == "all views" else (int(w.split()[1]),)
        if ks and ks[0] not in self.session.view_numbers():
            raise ValueError(f"there is no {w}: set it in the Views dock (views: "
                             f"{len(self.session.view_numbers())})")
        return current_views(self.viewer, ks)

    def _edited(self, k):
        m = self.session.models.get(k)
        name = atoms_name(k)
        if m is None or name not in self.viewer.layers:
            return False
        return points_edited(self.viewer.layers[name], m)

    # ---------------------------------------------------------------- running
    def run(self, refine=False):
        if self.worker is not None:
            self.status.value = "⚠ a fit is already running: cancel it first"
            show_error("a fit is already running: cancel it first")
            return
        try:
            views = self._views()
        except ValueError as exc:
            self.status.value = "⚠ " + str(exc)
            show_error(str(exc))
            return
        inits = {}
        for k, v in views.items():
            if refine:
                if atoms_name(k) not in self.viewer.layers:
                    self.status.value = f"⚠ no atoms layer for view {k}: fit atoms first"
                    show_error(f"no atoms layer for view {k}: fit atoms first")
                    return
                inits[k] = positions_from_points(self.viewer.layers[atoms_name(k)],
                                                 v.pixel_size)
            elif self._edited(k) and not self.confirm(
                    f"The atoms of view {k} were edited by hand. A fresh fit replaces them. "
                    f"Go on? ('Refine from current points' keeps them.)"):
                return
        s = self.settings()
        save_settings("fit", {"seed": s.seed, "noise": s.noise, "high_pass": self.high_pass.value,
                              "background": self.background.value,
                              "C30": self.C30.value, "fit_ab": self.fit_ab.value})
        if self.background.value == "auto":
            # the CLI's decision, per view; masks and pixel sizes stay the Views dock's
            axes = self.session.axes()
            s = {k: prepare_view(v, s, axis_deg=axes[max(k - 2, 0)], pixel_size_from="given",
                                 mask="none", background="auto").settings
                 for k, v in views.items()}
        self._live = {k: ([], [], []) for k in views}
        self._views_running = views
        from ._worker import run_generator

        self.cancel_btn.enabled = True
        self.run_btn.enabled = self.refine_btn.enabled = False
        self.worker = run_generator(_fit_each, views, s, inits, desc="2D fit",
                                    on_yield=self._progress, on_return=self._done,
                                    on_done=self._finished, status=self.status)

    def cancel(self, _=None):
        if self.worker is not None:
            self.worker.quit()
            self.status.value = "cancelled: the previous atoms are kept"

    def _progress(self, item):
        k, p = item
        st, sg, ph = self._live[k]
        if np.isfinite(p.sigma):
            st.append(p.step)
            sg.append(p.sigma)
            ph.append(p.phase)
        self.status.value = f"view {k}: {p.phase} step {p.step}, σ {p.sigma:.6g}, {p.n_atoms} atoms"
        if len(st) % 5 == 1 or p.phase == "done":
            from ..core.types import FitTrace

            plot_traces(self.plot, [FitTrace(step=st, sigma=sg, phase=ph)], f"view {k}")

    def _finished(self):
        self.worker = None
        self.cancel_btn.enabled = False
        self.run_btn.enabled = self.refine_btn.enabled = True

    def _done(self, models):
        for k, m in models.items():
            self.show_model(k, m, self._views_running[k])
        self.session.networks = {k: None for k in self.session.view_numbers()}
        self.session.identification = None
        show_info(self.status.value)

    def show_model(self, k, m, view):
        """Put a fitted model into its layers (in place)."""
        self.session.models[k] = m
        show_2d(self.viewer, self.session.hidden_for_3d)   # from the 3D stage back to 2D
        P = m.pixel_size
        upsert(self.viewer, atoms_name(k), "points", points_from_model(m), scale=(P, P),
               features=atoms_features(m), size=0.8 / P * 1.0, face_color="orange",
               border_width=0)
        sim = simulate_image(m.positions, view.shape, P, m.probe, Z=m.Z, scale=m.scale,
                             gamma=m.params.get("gamma", 1.6), background=m.background)
        upsert(self.viewer, simulated_name(k), "image", sim, scale=(P, P), colormap="gray",
               visible=False)
        res = np.where(view.valid, view.image - sim, np.nan)
        lim = float(np.nanpercentile(np.abs(res), 99)) or 1.0
        upsert(self.viewer, residual_name(k), "image", res, scale=(P, P), colormap="PiYG",
               contrast_limits=(-lim, lim), visible=False)
        self.viewer.layers.selection.active = self.viewer.layers[atoms_name(k)]
        a = m.probe.aberrations
        self.aberr.value = (f"view {k}: C10 {a.C10:.1f} Å, C12 {a.C12:.1f} Å @ {a.phi12:.0f}°, "
                            f"C21 {a.C21:.0f} Å, C23 {a.C23:.0f} Å, source "
                            f"{m.probe.source_sigma_A:.2f} Å")
        self.status.value = (f"view {k}: {m.n_atoms} atoms, σ {m.sigma:.6g} "
                             f"({m.params.get('noise_model')}), {m.runtime_s:.1f} s")
        plot_traces(self.plot, [m.trace], f"view {k}")


def _ask(question: str) -> bool:
    from qtpy.QtWidgets import QMessageBox

    return QMessageBox.question(None, "napari-grain3d", question) == QMessageBox.Yes
