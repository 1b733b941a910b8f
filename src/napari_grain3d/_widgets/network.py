"""Dock 3, Network: bonds over each view, non-hexagonal rings highlighted,
coordination in the features, and the atoms identified in both views."""

from __future__ import annotations

import numpy as np
import pandas as pd
from magicgui.widgets import Container, PushButton
from napari.utils.notifications import show_error, show_info

from ..core.identify import eligible_atoms, identify_atoms, registration_text
from ..core.network import bond_network
from ._docking import mark_stage
from ._layers import bond_vectors2d, network_features, positions_from_points, upsert
from ._plots import wrapped_label
from ._state import atoms_name, bonds_name, current_views, session

HEX, ODD, UNMATCHED = [1.0, 0.65, 0.0, 1.0], [1.0, 0.1, 0.3, 1.0], [0.4, 0.6, 1.0, 1.0]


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

    def run(self, _=None):
        try:
            views = current_views(self.viewer)
            pos = {}
            for k in (1, 2):
                if atoms_name(k) not in self.viewer.layers:
                    raise ValueError(f"no atoms for view {k}: fit atoms first")
                pos[k] = positions_from_points(self.viewer.layers[atoms_name(k)],
                                               views[k].pixel_size)
            nets = {k: bond_network(pos[k]) for k in (1, 2)}
            el = {k: eligible_atoms(pos[k], views[k].pixel_size, views[k].shape, views[k].valid)
                  for k in (1, 2)}
            s = self.session
            idn = identify_atoms(pos[1], pos[2], views[1].tilt_deg, views[2].tilt_deg,
                                 s.axis_deg, nets[1], nets[2], el[1], el[2],
                                 fields=[(views[k].shape, views[k].pixel_size) for k in (1, 2)])
        except ValueError as exc:
            self.status.value = "⚠ " + str(exc)
            show_error(str(exc))
            return
        s.networks = nets
        s.identification = idn
        partner = {1: -np.ones(len(pos[1]), int), 2: -np.ones(len(pos[2]), int)}
        partner[1][idn.pairs[:, 0]] = idn.pairs[:, 1]
        partner[2][idn.pairs[:, 1]] = idn.pairs[:, 0]
        for k in (1, 2):
            net, P = nets[k], views[k].pixel_size
            layer = self.viewer.layers[atoms_name(k)]
            odd = net.non_hexagonal()
            f = layer.features.copy() if len(layer.features) == len(pos[k]) else None
            f = f if f is not None else pd.DataFrame(index=range(len(pos[k])))
            nf = network_features(net)
            for col in nf.columns:
                f[col] = nf[col].to_numpy()
            f["partner"] = partner[k]
            layer.features = f
            colour = np.where(odd[:, None], ODD, HEX)
            colour[partner[k] < 0] = UNMATCHED
            layer.face_color = colour
            upsert(self.viewer, bonds_name(k), "vectors", bond_vectors2d(pos[k], net.bonds, P),
                   scale=(P, P), edge_width=0.15 / P, edge_color="white", vector_style="line",
                   opacity=0.7)
        self.status.value = (f"rings view 1 {nets[1].ring_size_counts()}; "
                             f"{idn.n_pairs} atoms identified ({idn.matched_fraction:.1%} of "
                             f"the overlap), {len(idn.unmatched1)} / {len(idn.unmatched2)} "
                             f"unmatched (blue). Non-hexagonal ring atoms in red.\n"
                             f"{registration_text(idn)}"
                             + ("".join(f"\n⚠ {w}" for w in idn.warnings)))
        show_info(f"{idn.n_pairs} atoms identified in both views")
