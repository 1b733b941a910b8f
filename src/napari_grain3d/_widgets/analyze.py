"""Dock 5, Analyze: θ, Δz, σz, α in a table, line profiles and a side view,
export of the table, and several boundaries collected into the paper's Fig. 7."""

from __future__ import annotations

import csv
import io as _io
from pathlib import Path

import numpy as np
from magicgui.widgets import Container, FileEdit, PushButton, Table
from napari.utils.notifications import show_error, show_info

from ..core.analysis import analyze_boundary
from ..core.io import atomic_write_text
from ._docking import mark_stage
from ._plots import PlotCanvas, fit_table, wrapped_label
from ._state import session

ROWS = (("misorientation θ (°)", "theta_deg"), ("kink angle α (°)", "kink_angle_deg"),
        ("max. corrugation Δz (Å)", "delta_z_A"), ("height variation σz (Å)", "sigma_z_A"),
        ("atoms", "n_atoms"))


def _fmt(v):
    return "absent" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))


class AnalyzeWidget(Container):
    """Grain-boundary numbers of the 3D model, and the collection of boundaries."""

    def __init__(self, napari_viewer):
        super().__init__(labels=False)
        self.viewer = napari_viewer
        self.session = session(napari_viewer)
        self.run_btn = PushButton(text="Analyze boundary")
        self.table = Table(value={"quantity": [r[0] for r in ROWS], "value": [""] * len(ROWS)})
        fit_table(self.table)
        self.export_path = FileEdit(mode="w", label="export", filter="*.csv",
                                    value="grain3d_report.csv")
        self.export_btn = PushButton(text="Export table (CSV)")
        self.collect_btn = PushButton(text="Add to collection (Fig. 7)")
        self.folder = FileEdit(mode="d", label="analysis folder", value="grain3d-analysis")
        self.save_btn = PushButton(text="Save whole analysis to folder")
        self.status = wrapped_label()
        self.profiles = PlotCanvas(height=2.4)
        self.trends = PlotCanvas(height=2.4)
        self.run_btn.changed.connect(self.run)
        self.export_btn.changed.connect(lambda _=None: self.export(self.export_path.value))
        self.collect_btn.changed.connect(self.collect)
        self.save_btn.changed.connect(lambda _=None: self.save(self.folder.value))
        self.extend([self.run_btn, self.table, self.export_path, self.export_btn,
                     self.collect_btn, self.folder, self.save_btn])
        self.native.layout().addWidget(self.status.native)
        self.native.layout().addWidget(self.profiles)
        self.native.layout().addWidget(self.trends)
        mark_stage(self, 5)   # tabs with the other stages once docked

    def run(self, _=None):
        m = self.session.model3d
        if m is None:
            self.status.value = "⚠ reconstruct the 3D model first (Reconstruct 3D)"
            show_error("reconstruct the 3D model first (Reconstruct 3D)")
            return
        try:
            rep = analyze_boundary(m.positions)
        except ValueError as exc:
            self.status.value = "⚠ " + str(exc)
            show_error(str(exc))
            return
        self.session.report = rep
        self.table.value = {"quantity": [r[0] for r in ROWS],
                            "value": [_fmt(getattr(rep, key)) for _, key in ROWS]}
        fit_table(self.table)
        self._plot_profiles(rep, m.positions)
        self.status.value = ("no boundary found: θ and α are absent" if rep.theta_deg is None
                             else f"θ = {rep.theta_deg:.2f}°, α = {rep.kink_angle_deg:.2f}°")

    def _plot_profiles(self, rep, r):
        ax = self.profiles.axes(2)
        for a, prof, lab in ((ax[0], rep.profile_across, "across the boundary (Å)"),
                             (ax[1], rep.profile_along, "along the boundary (Å)")):
            if prof and len(prof.get("coord_A", [])):
                a.plot(prof["coord_A"], prof["z_A"], ".", ms=1.5, color="0.7")
                a.plot(prof["bin_centre_A"], prof["bin_mean_z_A"], "-", color="tab:orange")
            elif a is ax[0]:          # no boundary: a side view along x
                a.plot(r[:, 0], r[:, 2], ".", ms=1.5, color="0.7")
            a.set_xlabel(lab, fontsize=7)
            a.set_ylabel("z (Å)", fontsize=7)
        ax[0].set_title("side view", fontsize=8)
        ax[1].set_title("z along the boundary (±1 nm)", fontsize=8)
        self.profiles.draw()

    def rows(self):
        rep = self.session.report
        if rep is None:
            raise ValueError("analyze first")
        return [(q, _fmt(getattr(rep, key))) for q, key in ROWS]

    def export(self, path):
        try:
            rows = self.rows()
        except ValueError as exc:
            self.status.value = "⚠ " + str(exc)
            show_error(str(exc))
            return None
        buf = _io.StringIO()
        w = csv.writer(buf)
        w.writerow(["quantity", "value"])
        w.writerows(rows)
        atomic_write_text(Path(path), buf.getvalue())
        show_info(f"table written to {path}")
        return Path(path)

    def collect(self, _=None):
        rep = self.session.report
        if rep is None:
            self.status.value = "⚠ analyze first"
            show_error("analyze first")
            return
        if rep.theta_deg is None:
            self.status.value = "⚠ this structure has no boundary: nothing to put against θ"
            show_error("this structure has no boundary: nothing to put against θ")
            return
        self.session.collected.append(rep)
        ax = self.trends.axes(3)
        th = np.array([r.theta_deg for r in self.session.collected])
        for a, key, lab in ((ax[0], "kink_angle_deg", "α (°)"), (ax[1], "sigma_z_A", "σz (Å)"),
                            (ax[2], "delta_z_A", "Δz (Å)")):
            v = np.array([np.nan if getattr(r, key) is None else getattr(r, key)
                          for r in self.session.collected], float)
            a.plot(th, v, "o", color="tab:orange")
            a.set_xlabel("θ (°)", fontsize=7)
            a.set_ylabel(lab, fontsize=7)
        self.trends.draw()
        self.status.value = f"{len(self.session.collected)} boundaries collected"

    def save(self, folder):
        from ._project import save_analysis

        try:
            out = save_analysis(self.viewer, folder)
        except (ValueError, OSError) as exc:
            self.status.value = "⚠ " + str(exc)
            show_error(str(exc))
            return None
        show_info(f"analysis saved to {out}")
        return out
