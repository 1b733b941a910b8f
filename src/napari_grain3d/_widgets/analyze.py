"""Dock 5, Analyze: θ, Δz, σz, α in a table, line profiles and a side view,
export of the table, several boundaries collected into the paper's Fig. 7
(and exported as ``grain3d batch`` writes it), and the model relaxed with
LCBOP in a pristine supercell beside the reconstruction."""

from __future__ import annotations

import csv
import io as _io
import os
from pathlib import Path

import numpy as np
from magicgui.widgets import Container, FileEdit, LineEdit, PushButton, SpinBox, Table
from napari.utils.notifications import show_error, show_info

from ..core.analysis import analyze_model, plus_minus
from ..core.io import atomic_write_text
from ._docking import mark_stage
from ._plots import PlotCanvas, fit_table, wrapped_label
from ._state import ATOMS_3D, RELAXED_3D, session

#: (label, value, its standard deviation): a row each, the sd in its own column
ROWS = (("misorientation θ (°)", "theta_deg", "theta_sd_deg"),
        ("kink angle α (°)", "kink_angle_deg", "kink_angle_sd_deg"),
        ("max. corrugation Δz (Å)", "delta_z_A", "delta_z_sd_A"),
        ("height variation σz (Å)", "sigma_z_A", "sigma_z_sd_A"),
        ("σz, own noise taken out (Å)", "sigma_z_corrected_A", None),
        ("atoms", "n_atoms", None))


def _fmt(v):
    return "absent" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))


class AnalyzeWidget(Container):
    """Grain-boundary numbers of the 3D model, and the collection of boundaries."""

    def __init__(self, napari_viewer):
        super().__init__(labels=False)
        self.viewer = napari_viewer
        self.session = session(napari_viewer)
        self.run_btn = PushButton(text="Analyze boundary")
        self.table = Table(value={"quantity": [r[0] for r in ROWS], "value": [""] * len(ROWS),
                                  "± sd": [""] * len(ROWS)})
        fit_table(self.table)
        self.export_path = FileEdit(mode="w", label="export", filter="*.csv",
                                    value="grain3d_report.csv")
        self.export_btn = PushButton(text="Export table (CSV)")
        self.collect_btn = PushButton(text="Add to collection (Fig. 7)")
        self.folder = FileEdit(mode="d", label="analysis folder", value="grain3d-analysis")
        self.save_btn = PushButton(text="Save whole analysis to folder")
        self.export_collection_btn = PushButton(text="Export collection (summary.csv, Fig. 7)")
        self.supercell = LineEdit(label="supercell (nm)", value="72x62")
        self.ranks = SpinBox(label="MPI ranks", value=1, min=1, max=max(1, os.cpu_count() or 1))
        self.relax_btn = PushButton(text="Relax (LCBOP)")
        self.relax_cancel_btn = PushButton(text="Cancel relaxation", enabled=False)
        self.relax_worker = None
        self.status = wrapped_label()
        self.profiles = PlotCanvas(height=2.4)
        self.trends = PlotCanvas(height=2.4)
        self.run_btn.changed.connect(self.run)
        self.export_btn.changed.connect(lambda _=None: self.export(self.export_path.value))
        self.collect_btn.changed.connect(self.collect)
        self.save_btn.changed.connect(lambda _=None: self.save(self.folder.value))
        self.export_collection_btn.changed.connect(
            lambda _=None: self.export_collection(self.folder.value))
        self.relax_btn.changed.connect(self.relax)
        self.relax_cancel_btn.changed.connect(self.cancel_relax)
        self.extend([self.run_btn, self.table, self.export_path, self.export_btn,
                     self.collect_btn, self.folder, self.save_btn, self.export_collection_btn,
                     self.supercell, self.ranks, self.relax_btn, self.relax_cancel_btn])
        self.native.layout().addWidget(self.status.native)
        self.native.layout().addWidget(self.profiles)
        self.native.layout().addWidget(self.trends)
        mark_stage(self, 5)   # tabs with the other stages once docked

    def _model3d(self):
        """The session's 3D model, or None after saying what to do first."""
        m = self.session.model3d
        if m is None:
            self.status.value = "⚠ reconstruct the 3D model first (Reconstruct 3D)"
            show_error("reconstruct the 3D model first (Reconstruct 3D)")
        return m

    def run(self, _=None):
        m = self._model3d()
        if m is None:
            return
        try:
            rep = analyze_model(m)
        except ValueError as exc:
            self.status.value = "⚠ " + str(exc)
            show_error(str(exc))
            return
        self.session.report = rep
        rows = self.rows()
        self.table.value = {"quantity": [r[0] for r in rows], "value": [r[1] for r in rows],
                            "± sd": [r[2] for r in rows]}
        fit_table(self.table)
        self._plot_profiles(rep, m.positions)
        why = rep.params.get("no_boundary_because", "")
        self.status.value = (f"no boundary found: θ and α are absent. {why}" if rep.theta_deg is None
                             else f"θ = {rep.theta_deg:.2f}{plus_minus(rep.theta_sd_deg)}°, "
                             f"α = {rep.kink_angle_deg:.2f}{plus_minus(rep.kink_angle_sd_deg)}°")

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
        return [(q, _fmt(getattr(rep, key)), "" if sd is None or getattr(rep, sd) is None
                 else _fmt(getattr(rep, sd))) for q, key, sd in ROWS]

    def export(self, path):
        try:
            rows = self.rows()
        except ValueError as exc:
            self.status.value = "⚠ " + str(exc)
            show_error(str(exc))
            return None
        buf = _io.StringIO()
        w = csv.writer(buf)
        w.writerow(["quantity", "value", "sd"])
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

    def collection_rows(self):
        """The collected boundaries as ``summary.csv`` rows (as ``grain3d batch``)."""
        return [{"name": f"boundary {k}", "status": "ok", "theta_deg": r.theta_deg,
                 "kink_angle_deg": r.kink_angle_deg, "delta_z_A": r.delta_z_A,
                 "sigma_z_A": r.sigma_z_A, "n_atoms": r.n_atoms, "error": ""}
                for k, r in enumerate(self.session.collected, 1)]

    def export_collection(self, folder):
        """``summary.csv`` and ``fig7.png`` / ``fig7.svg`` of the collection into
        ``folder`` (the same files ``grain3d batch`` writes)."""
        from ..core.batch import summary_csv_text
        from ..core.figures import collection_figure

        rows = self.collection_rows()
        if not rows:
            self.status.value = "⚠ add boundaries to the collection first"
            show_error("add boundaries to the collection first")
            return None
        try:
            out = Path(folder)
            out.mkdir(parents=True, exist_ok=True)
            atomic_write_text(out / "summary.csv", summary_csv_text(rows))
            figs = collection_figure(rows, out / "fig7")
        except OSError as exc:
            self.status.value = f"⚠ cannot write {folder}: {exc}"
            show_error(f"cannot write {folder}: {exc}")
            return None
        self.status.value = f"{len(rows)} boundaries exported to {out}"
        show_info(f"collection written to {out / 'summary.csv'}, {figs[0].name}, {figs[1].name}")
        return out

    def relax(self, _=None):
        """Relax the 3D model with LCBOP in a pristine supercell (a worker;
        the result lands in its own 3D Points layer)."""
        from ..core.relax import lammps_available
        from ..core.relax_model import iter_relax_model, parse_supercell_nm
        from ._worker import run_generator

        m = self._model3d()
        if m is None:
            return
        try:
            nm = parse_supercell_nm(self.supercell.value)
        except ValueError as exc:
            self.status.value = "⚠ " + str(exc)
            show_error(str(exc))
            return
        if not lammps_available():
            msg = "relaxing needs LAMMPS with LCBOP: pip install 'napari-grain3d[relax]'"
            self.status.value = "⚠ " + msg
            show_error(msg)
            return
        self.relax_btn.enabled, self.relax_cancel_btn.enabled = False, True
        self.relax_worker = run_generator(
            iter_relax_model, m.positions, m.uncertainties, desc="LCBOP relaxation",
            on_yield=lambda p: setattr(self.status, "value", p.message),
            on_return=self.show_relaxed, on_done=self._relax_finished, status=self.status,
            supercell_nm=nm, n_ranks=int(self.ranks.value))

    def cancel_relax(self, _=None):
        if self.relax_worker is not None:
            self.relax_worker.quit()
            self.status.value = "relaxation cancelled (LAMMPS stopped at its next report)"

    def _relax_finished(self):
        self.relax_worker = None
        self.relax_btn.enabled, self.relax_cancel_btn.enabled = True, False

    def show_relaxed(self, result):
        """The relaxed atoms as a second 3D Points layer, coloured by z on the
        model's colour scale, with the deviations as features."""
        import pandas as pd

        from ._layers import upsert

        self.session.relaxed = result
        r, d = result.relaxed, result.deviations
        feats = pd.DataFrame({"z": r[:, 2], "dx_A": d[:, 0], "dy_A": d[:, 1], "dz_A": d[:, 2],
                              "deviation_A": np.linalg.norm(d, axis=1)})
        if ATOMS_3D in self.viewer.layers:
            lims = tuple(self.viewer.layers[ATOMS_3D].face_contrast_limits)
        else:
            lims = tuple(np.percentile(result.reconstructed[:, 2], [1, 99]))
        upsert(self.viewer, RELAXED_3D, "points", r[:, ::-1].copy(), features=feats,
               face_color="z", face_colormap="viridis", face_contrast_limits=lims, size=0.7,
               border_width=0, scale=(1, 1, 1))
        s = result.summary
        self.status.value = (f"relaxed with LCBOP: mean |Δz| {s['mean_abs_dz_A']:.3f} Å, "
                             f"in-plane {s['mean_in_plane_A']:.3f} Å, max |Δz| "
                             f"{s['max_abs_dz_A']:.2f} Å (reconstructed − relaxed)")
