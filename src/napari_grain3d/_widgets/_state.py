"""What the dock widgets share for one viewer: the views' settings, the
results of each stage, and the parameters remembered between sessions."""

from __future__ import annotations

import json
import os
import weakref
from dataclasses import dataclass, field
from pathlib import Path

from ..core.io import atomic_write_text

_SESSIONS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


@dataclass
class Session:
    """The analysis of one viewer.  ``views[k]`` is None or a dict with the
    image layer name, pixel size and tilt of view k (1, 2, …); ``axis_deg`` is
    view 2's tilt axis, ``axes_deg[k]`` that of a view k ≥ 3."""

    axis_deg: float = 0.0
    views: dict = field(default_factory=lambda: {1: None, 2: None})
    axes_deg: dict = field(default_factory=dict)
    models: dict = field(default_factory=lambda: {1: None, 2: None})
    networks: dict = field(default_factory=lambda: {1: None, 2: None})
    identification: object = None
    model3d: object = None
    report: object = None
    collected: list = field(default_factory=list)   # reports of several boundaries
    relaxed: object = None                          # the LCBOP-relaxed model
    hidden_for_3d: tuple = ()                       # 2D layers the 3D display hid

    def view_layer_name(self, k):
        v = self.views.get(k)
        return None if v is None else v["layer"]

    def view_numbers(self) -> list:
        """The views set, 1, 2, … (at least two, set or not)."""
        n = 2
        while self.views.get(n + 1) is not None:
            n += 1
        return list(range(1, n + 1))

    def axes(self) -> list:
        """The tilt axis of each view after the first (degrees)."""
        return [self.axis_deg if k == 2 else self.axes_deg.get(k, self.axis_deg)
                for k in self.view_numbers()[1:]]


def session(viewer) -> Session:
    """The one :class:`Session` of ``viewer`` (created on first use)."""
    s = _SESSIONS.get(viewer)
    if s is None:
        s = _SESSIONS[viewer] = Session()
        from ._layers import watch_opened_layers
        from ._worker import precompile_in_background

        watch_opened_layers(viewer)     # the camera follows samples and analyses opened
        precompile_in_background()      # after an install: the first fit not a silent minute
    return s


# names of the layers each stage owns, per view
def mask_name(k):
    return f"mask view {k}"


def mask_layer(viewer, k):
    """View k's mask Shapes layer, or None if there is none."""
    return viewer.layers[mask_name(k)] if mask_name(k) in viewer.layers else None


def atoms_name(k):
    return f"atoms view {k}"


def simulated_name(k):
    return f"simulated view {k}"


def residual_name(k):
    return f"residual view {k}"


def bonds_name(k):
    return f"bonds view {k}"


def changed_name(k):
    return f"changed atoms view {k}"


ATOMS_3D = "3D atoms"
RELAXED_3D = "3D atoms relaxed (LCBOP)"
BONDS_3D = "3D bonds"


# ---------------------------------------------------------------- settings on disk


def settings_path() -> Path:
    root = os.environ.get("NAPARI_GRAIN3D_CONFIG")
    base = Path(root) if root else Path.home() / ".config" / "napari-grain3d"
    return base / "settings.json"


def load_settings(section: str) -> dict:
    try:
        return json.loads(settings_path().read_text()).get(section, {})
    except (OSError, ValueError):
        return {}


def save_settings(section: str, values: dict) -> None:
    p = settings_path()
    try:
        allv = json.loads(p.read_text())
    except (OSError, ValueError):
        allv = {}
    allv[section] = values
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(p, json.dumps(allv, indent=2))
    except OSError:
        pass          # a read-only home must not break the analysis


def current_views(viewer, which=None):
    """The :class:`View` s as they stand now (``which``: view numbers, default
    every view set): the chosen image layers, masks from the mask Shapes layers
    (as drawn), pixel sizes and tilts from the Views dock."""
    from ._layers import view_from_layers

    s = session(viewer)
    which = s.view_numbers() if which is None else which
    out = {}
    for k in which:
        v = s.views.get(k)
        if v is None:
            raise ValueError("set the two views first (napari-grain3d ▸ Views, 'Use these "
                             "views')")
        if v["layer"] not in viewer.layers:
            raise ValueError(f"the image layer '{v['layer']}' of view {k} is gone: pick the "
                             f"views again")
        out[k] = view_from_layers(viewer.layers[v["layer"]], v["pixel_size"], v["tilt_deg"],
                                  mask_layer(viewer, k), name=f"view {k}")
    return out
