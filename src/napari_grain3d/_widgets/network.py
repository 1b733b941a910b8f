"""Dock 3, Network: bonds over each view, non-hexagonal rings highlighted,
coordination in the features, the atoms identified across the views, and
the atoms that changed between the exposures (their own Points layer per view)."""

from __future__ import annotations

import numpy as np
import pandas as pd
from magicgui.widgets import Container, PushButton
from napari.utils.notifications import show_error, show_info

from ..core.changes import changed_atoms
from ..core.identify import registration_text
from ..core.reconstruct import ReconstructSettings, identify_views
from ..core.types import Model2D, ProbeParams
from ._docking import mark_stage
from ._layers import (bond_vectors2d, network_features, points_edited,
                      positions_from_points, show_2d, upsert)
from ._plots import wrapped_label
from ._state import atoms_name, bonds_name, changed_name, current_views, session

HEX, ODD, UNMATCHED = [1.0, 0.65, 0.0, 1.0], [1.0, 0.1, 0.3, 1.0], [0.4, 0.6, 1.0, 1.0]
CHANGED = [1.0, 0.0, 1.0, 1.0]


class NetworkWidget(Container):
    """Bonds, rings and the identification, from the atoms as they are now."""

    def __init__(self, napari_viewer):
        super().__init__(labels=False)
        self.viewer = napari_viewer
        self.session = session(napari_viewer)
        self.run_btn = PushButton(text="Bonds, rings and identification")
        self.status = wrapped_label()
        self.run_btn.changed.connect(self.run)
        self.extend([self.run_btn])
        self.native.layout().addWidget(self.status.native)
        mark_stage(self, 3)   # tabs with the other stages once docked

    def _models_now(self, views, pos):
        """A 2D model per view with the atoms as the layer holds them now: the
        fit's model where unedited, else the layer's positions with the fit's
        uncertainties where the features still carry them (NaN otherwise; the
        identification's tolerance takes their median)."""
        out = {}
        for k, v in views.items():
            layer = self.viewer.layers[atoms_name(k)]
            m = self.session.models.get(k)
            if m is not None and not points_edited(layer, m):
                out[k] = m
                continue
            f, n = layer.features, len(pos[k])
            sig = (np.c_[f["sigma_x_A"], f["sigma_y_A"]].astype(float)
                   if len(f) == n and {"sigma_x_A", "sigma_y_A"} <= set(f.columns)
                   else np.full((n, 2), np.nan))
            out[k] = Model2D(positions=pos[k], intensities=np.full(n, np.nan),
                             uncertainties=sig, Z=np.full(n, 6), probe=ProbeParams(),
                             background=float("nan"), scale=float("nan"),
                             pixel_size=v.pixel_size, image_shape=tuple(v.shape),
                             params={"positions": "points layer as edited"})
        return out

    def run(self, _=None):
        try:
            views = current_views(self.viewer)
            ks = list(views)
            pos = {}
            for k in ks:
                if atoms_name(k) not in self.viewer.layers:
                    raise ValueError(f"no atoms for view {k}: fit atoms first")
                pos[k] = positions_from_points(self.viewer.layers[atoms_name(k)],
                                               views[k].pixel_size)
            s = self.session
            models = self._models_now(views, pos)
            # the reconstruction's own identification step, with its noise-scaled
            # tolerance and edge margin, so that the dock shows what it will use
            found = identify_views([views[k] for k in ks], [models[k] for k in ks],
                                   ReconstructSettings(axes_deg=tuple(s.axes())))
            nets = dict(zip(ks, found.networks))
            idns = dict(zip(ks[1:], found.identifications))
            fields = {k: (views[k].shape, views[k].pixel_size) for k in ks}
        except ValueError as exc:
            self.status.value = "⚠ " + str(exc)
            show_error(str(exc))
            return
        changes = {k: changed_atoms(pos[1], pos[k], nets[1], nets[k], idn.pairs, idn.matrix,
                                    idn.shift_A, [fields[1], fields[k]],
                                    (views[1].valid, views[k].valid), view=k)
                   for k, idn in idns.items()}
        s.networks = nets
        # the reconstruction dock takes these as they are (view 1 with each other view)
        s.identification = idns[2] if len(ks) == 2 else [idns[k] for k in ks[1:]]
        partner = {k: -np.ones(len(pos[k]), int) for k in ks}
        flagged = {k: np.zeros(len(pos[k]), bool) for k in ks}
        for k, idn in idns.items():
            if k == 2:      # view 1's partner column: its view-2 atom
                partner[1][idn.pairs[:, 0]] = idn.pairs[:, 1]
            else:           # seen in a later view only
                free = partner[1][idn.pairs[:, 0]] < 0
                partner[1][idn.pairs[free, 0]] = -2
            partner[k][idn.pairs[:, 1]] = idn.pairs[:, 0]
            flagged[1] |= changes[k].flagged1
            flagged[k] |= changes[k].flagged_k
        show_2d(self.viewer, self.session.hidden_for_3d)   # from the 3D stage back to 2D
        for k in ks:
            net, P = nets[k], views[k].pixel_size
            layer = self.viewer.layers[atoms_name(k)]
            odd = net.non_hexagonal()
            f = layer.features.copy() if len(layer.features) == len(pos[k]) else None
            f = f if f is not None else pd.DataFrame(index=range(len(pos[k])))
            nf = network_features(net)
            for col in nf.columns:
                f[col] = nf[col].to_numpy()
            f["partner"] = partner[k]
            f["changed"] = flagged[k]
            layer.features = f
            colour = np.where(odd[:, None], ODD, HEX)
            colour[partner[k] == -1] = UNMATCHED
            layer.face_color = colour
            upsert(self.viewer, bonds_name(k), "vectors", bond_vectors2d(pos[k], net.bonds, P),
                   scale=(P, P), edge_width=0.15 / P, edge_color="white", vector_style="line",
                   opacity=0.7)
            xy = pos[k][flagged[k]]
            if flagged[k].any() or changed_name(k) in self.viewer.layers:
                upsert(self.viewer, changed_name(k), "points", xy[:, ::-1] / P, scale=(P, P),
                       symbol="ring", size=1.6 / P, face_color="transparent",
                       border_color=CHANGED, border_width=0.15)
        idn = idns[2]
        lines = [f"rings view 1 {nets[1].ring_size_counts()}; "
                 f"{idn.n_pairs} atoms identified ({idn.matched_fraction:.1%} of "
                 f"the overlap), {len(idn.unmatched1)} / {len(idn.unmatched2)} "
                 f"unmatched (blue). Non-hexagonal ring atoms in red."]
        for k in ks[2:]:
            lines.append(f"view {k}: {idns[k].n_pairs} atoms identified with view 1 "
                         f"({idns[k].matched_fraction:.1%} of the overlap)")
        n_changed = {k: ch.n_flagged for k, ch in changes.items()}
        if any(n_changed.values()):
            lines.append("changed between the exposures (rings on 'changed atoms view k'; "
                         "moved atoms and their neighbours stay out of the 3D fit, a gone or "
                         "added atom is checked against both images there): "
                         + ", ".join(f"view 1 ↔ {k}: {n} atoms ("
                                     + ", ".join(sorted({r['kind'] for r in changes[k].records}))
                                     + ")" for k, n in n_changed.items() if n))
        else:
            lines.append("no atom changed between the exposures (bonds, rings and atoms "
                         "agree across the views)")
        lines.append(registration_text(idn))
        lines.append(f"tolerance {found.tolerance_A:.2f} Å, edge margin {found.edge_A:.2f} Å "
                     f"(from the fits' noise, as the reconstruction uses them)")
        warn = found.warnings
        self.status.value = "\n".join(lines) + "".join(f"\n⚠ {w}" for w in warn)
        show_info(f"{idn.n_pairs} atoms identified in both views" if len(ks) == 2 else
                  f"atoms identified across {len(ks)} views")
