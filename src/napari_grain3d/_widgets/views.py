"""Dock 1, Views: the images (two, or as many as the user picks), their pixel
sizes, tilts and axes; a Shapes layer per view for contamination masks (with a
suggestion from the image, as editable polygons); the pixel size checked on
graphene's lattice; a high-pass preview."""

from __future__ import annotations

from magicgui.widgets import ComboBox, Container, FloatSpinBox, PushButton, SpinBox
from napari.utils.notifications import show_error, show_info

import numpy as np

from ..core.calibrate import choose_pixel_size, measure_lattice
from ..core.prepare import contamination_mask, high_pass
from ..core.preparation import AUTO_HIGH_PASS_A
from ._docking import mark_stage
from ._layers import (calibration_of, fit_camera, read_by_rosettasciio, upsert,
                      view_from_layers)
from ._plots import wrapped_label
from ._state import load_settings, mask_layer, mask_name, save_settings, session


MAX_VIEWS = 6
_DEFAULT_TILTS = {1: 0.0, 2: 20.0, 3: -15.0, 4: 10.0, 5: -10.0, 6: 5.0}


class ViewsWidget(Container):
    """Pick the Image layers (two, or more) and say how they were taken."""

    def __init__(self, napari_viewer):
        super().__init__(labels=True)
        self.viewer = napari_viewer
        self.session = session(napari_viewer)
        saved = load_settings("views")
        self.image = {}
        self.pixel = {}
        self.tilt = {}
        self.axis_k = {}            # the tilt axis of a view k ≥ 3 (view 2's is self.axis)
        self.pixel_source = {}      # where each pixel size came from (shown under it)
        self._filled = {k: None for k in range(1, MAX_VIEWS + 1)}   # last filled from a layer
        self.n_views = SpinBox(label="views", min=2, max=MAX_VIEWS,
                               value=int(saved.get("n_views", 2)),
                               tooltip="how many images of the same area, at different tilts")
        for k in range(1, MAX_VIEWS + 1):
            self.image[k] = ComboBox(label=f"view {k} image", choices=self._image_names)
            self.pixel[k] = FloatSpinBox(label=f"pixel size {k} (Å)", min=0.0, max=10.0,
                                         step=1e-6, value=0.0)
            self.pixel_source[k] = wrapped_label()
            self.pixel_source[k].label = ""
            self.pixel_source[k].value = "pixel size: not known from the layer; type it in"
            self.tilt[k] = FloatSpinBox(label=f"tilt {k} (°)", min=-80.0, max=80.0, step=0.1,
                                        value=saved.get(f"tilt{k}", _DEFAULT_TILTS[k]))
            self.image[k].changed.connect(lambda _=None, k=k: self._fill_from_layer(k))
            self.pixel[k].changed.connect(lambda _=None, k=k: self._pixel_typed(k))
        self.axis = FloatSpinBox(label="tilt axis (°)", min=-360.0, max=360.0, step=0.1,
                                 value=saved.get("axis", 0.0))
        for k in range(3, MAX_VIEWS + 1):
            self.axis_k[k] = FloatSpinBox(label=f"tilt axis {k} (°)", min=-360.0, max=360.0,
                                          step=0.1, value=saved.get(f"axis{k}",
                                                                    self.axis.value))
        self.sigma = FloatSpinBox(label="high-pass σ (Å)", min=0.0, max=50.0, step=0.1,
                                  value=saved.get("high_pass", AUTO_HIGH_PASS_A))
        self.apply_btn = PushButton(text="Use these views (adds mask layers)")
        self.preview_btn = PushButton(text="High-pass preview")
        self.suggest_btn = PushButton(text="Suggest contamination mask (editable polygons)")
        self.lattice_btn = PushButton(text="Check pixel sizes on the lattice")
        self.status = wrapped_label()
        self.apply_btn.changed.connect(self.apply)
        self.preview_btn.changed.connect(self.preview)
        self.suggest_btn.changed.connect(self.suggest_masks)
        self.lattice_btn.changed.connect(self.check_lattice)
        rows = [self.n_views, self.image[1], self.pixel[1], self.pixel_source[1], self.tilt[1],
                self.image[2], self.pixel[2], self.pixel_source[2], self.tilt[2], self.axis]
        for k in range(3, MAX_VIEWS + 1):
            rows += [self.image[k], self.pixel[k], self.pixel_source[k], self.tilt[k],
                     self.axis_k[k]]
        self.extend(rows + [self.apply_btn, self.lattice_btn, self.suggest_btn, self.sigma,
                            self.preview_btn])
        self.native.layout().addWidget(self.status.native)
        self.n_views.changed.connect(self._show_rows)
        napari_viewer.layers.events.inserted.connect(self._refresh)
        napari_viewer.layers.events.removed.connect(self._refresh)
        self._show_rows()
        self._refresh()
        mark_stage(self, 1)   # tabs with the other stages once docked

    def _ks(self):
        """The view numbers in use: 1 … the number of views picked."""
        return range(1, int(self.n_views.value) + 1)

    def _show_rows(self, _=None):
        n = int(self.n_views.value)
        for k in range(3, MAX_VIEWS + 1):
            for w in (self.image[k], self.pixel[k], self.pixel_source[k], self.tilt[k],
                      self.axis_k[k]):
                w.visible = k <= n
        self._refresh()

    def _image_names(self, _=None):
        from napari.layers import Image, Labels

        # napari-rosettasciio opens integer images of < 1000 levels (raw low-dose
        # counts) as Labels: those are images too
        return [ly.name for ly in self.viewer.layers
                if (isinstance(ly, Image)
                    or (isinstance(ly, Labels) and read_by_rosettasciio(ly)))
                and ly.ndim == 2 and not getattr(ly, "rgb", False)   # a picture, not data
                and not ly.name.startswith(("simulated", "residual",
                                                               "high-pass"))]

    def _refresh(self, _=None):
        ks = list(self._ks())
        for k in ks:
            self.image[k].reset_choices()
        names = self._image_names()
        # distinct layers by default: each view after the first takes the next unused one
        for k in ks[1:]:
            used = [self.image[j].value for j in range(1, k)]
            if self.image[k].value in used:
                free = [nm for nm in names if nm not in used]
                if free:
                    self.image[k].value = free[0]
        for k in ks:
            self._fill_from_layer(k)

    def _fill_from_layer(self, k):
        name = self.image[k].value
        if not name or name not in self.viewer.layers:
            return
        layer = self.viewer.layers[name]
        cal = calibration_of(layer)
        current = self.pixel[k].value
        # fill in when empty or still what the previous layer filled in (not typed)
        if cal is not None and (not current or current == self._filled[k]):
            self.pixel[k].value = cal.pixel_size_A
            self._filled[k] = self.pixel[k].value
            how = (f"{cal.value_in_file:.6g} {cal.unit_in_file} per pixel"
                   if cal.unit_in_file not in ("Å", "A") else "in Å")
            text = f"pixel size {k} from {cal.source} ({how}) = {cal.pixel_size_A:.6g} Å"
        elif cal is not None:
            text = (f"pixel size {k} typed in; {cal.source} says "
                    f"{cal.pixel_size_A:.6g} Å")
        else:
            if current and current == self._filled[k]:   # the previous layer's: not this one's
                self.pixel[k].value = 0.0
                self._filled[k] = None
            text = f"pixel size {k}: not known from layer '{name}'; type it in (Å per pixel)"
        self.pixel_source[k].value = text
        self.pixel[k].tooltip = text
        meta = layer.metadata or {}
        if "tilt_deg" in meta:
            self.tilt[k].value = float(meta["tilt_deg"])
        if "axis_deg" in meta:
            (self.axis if k <= 2 else self.axis_k[k]).value = float(meta["axis_deg"])

    def _pixel_typed(self, k):
        """Say so when the pixel size is no longer the one filled in from the layer."""
        v = self.pixel[k].value
        if v and v != self._filled[k]:
            text = f"pixel size {k}: {v:.6g} Å, typed in"
            self.pixel_source[k].value = text
            self.pixel[k].tooltip = text

    def views(self):
        """The :class:`View` s as typed in (masks from the Shapes layers)."""
        out = {}
        for k in self._ks():
            name = self.image[k].value
            if not name:
                raise ValueError(f"pick an image layer for view {k}")
            if not self.pixel[k].value:
                raise ValueError(f"the pixel size of view {k} is missing: type it in Å per "
                                 f"pixel (field of view / number of pixels)")
            out[k] = view_from_layers(self.viewer.layers[name], self.pixel[k].value,
                                      self.tilt[k].value, mask_layer(self.viewer, k),
                                      name=f"view {k}")
        names = [self.image[k].value for k in self._ks()]
        for k, nm in enumerate(names[1:], 2):
            if nm in names[:k - 1]:
                j = names.index(nm) + 1
                raise ValueError(f"views {j} and {k} are the same layer: pick "
                                 + ("the two images" if len(names) == 2 else
                                    f"{len(names)} different images"))
        return out

    def apply(self, _=None):
        try:
            views = self.views()
        except ValueError as exc:
            self.status.value = "⚠ " + str(exc)
            show_error(str(exc))
            return
        s = self.session
        said = []
        rescaled = False
        for k, v in views.items():
            layer = self.viewer.layers[self.image[k].value]
            rescaled |= not np.allclose(layer.scale[-2:], v.pixel_size)
            layer.scale = (v.pixel_size, v.pixel_size)
            if [str(u) for u in getattr(layer, "units", ())] not in ([], ["pixel"] * 2,
                                                                     ["angstrom"] * 2):
                layer.units = ("angstrom", "angstrom")   # the scale is now in Å
            s.views[k] = dict(layer=layer.name, pixel_size=v.pixel_size, tilt_deg=v.tilt_deg)
            if mask_layer(self.viewer, k) is None:
                # a new mask layer starts with the suggestion (the CLI's --mask auto)
                self._mask_layer(k, v.pixel_size)
                said.append(self._suggest(k, v))
        if rescaled:        # pixels became Å: the old camera would show a corner
            fit_camera(self.viewer)
        for k in [k for k in s.views if k > len(views)]:   # beyond the number picked
            del s.views[k]
        s.axis_deg = self.axis.value
        s.axes_deg = {k: self.axis_k[k].value for k in self._ks() if k >= 3}
        ks = list(self._ks())
        save_settings("views", {"n_views": len(ks),
                                **{f"tilt{k}": self.tilt[k].value for k in ks},
                                "axis": self.axis.value,
                                **{f"axis{k}": self.axis_k[k].value for k in ks if k >= 3},
                                "high_pass": self.sigma.value})
        tilts = " / ".join(f"{self.tilt[k].value:g}°" for k in ks)
        axes = ", ".join([f"{self.axis.value:g}°"] + [f"{self.axis_k[k].value:g}°"
                                                      for k in ks if k >= 3])
        self.status.value = (f"views set: tilts {tilts}, axis {axes}; "
                             + ("suggested contamination: " + "; ".join(said) + "; "
                                if said else "")
                             + "edit or draw contamination on the mask layers")
        show_info(self.status.value)

    def preview(self, _=None):
        try:
            views = self.views()
        except ValueError as exc:
            self.status.value = "⚠ " + str(exc)
            show_error(str(exc))
            return
        for k, v in views.items():
            hp = high_pass(v.image, v.pixel_size, self.sigma.value or AUTO_HIGH_PASS_A,
                         mask=v.mask)
            upsert(self.viewer, f"high-pass view {k}", "image", hp,
                   scale=(v.pixel_size, v.pixel_size), colormap="gray", visible=True)

    def _mask_layer(self, k, pixel_size):
        layer = mask_layer(self.viewer, k)
        if layer is None:
            layer = self.viewer.add_shapes(name=mask_name(k), scale=(pixel_size, pixel_size),
                                           face_color=[1, 1, 1, 0.35], edge_color="white",
                                           ndim=2)
        return layer

    def suggest_masks(self, _=None):
        """Add the suggested contamination mask of each view to its Shapes layer
        as polygons, which the user edits (or deletes) before fitting."""
        try:
            views = self.views()
        except ValueError as exc:
            self.status.value = "⚠ " + str(exc)
            show_error(str(exc))
            return
        said = [self._suggest(k, v) for k, v in views.items()]
        self.status.value = ("suggested contamination: " + "; ".join(said)
                             + " (edit or delete them on the mask layers)")
        show_info(self.status.value)

    def _suggest(self, k, v):
        """Put view k's suggested mask (outside what is masked already) into its
        Shapes layer as polygons; say how much."""
        auto = contamination_mask(v.image, v.pixel_size, mask=v.mask)
        if v.mask is not None:
            auto &= ~v.mask
        polys = mask_polygons(auto)
        if polys:
            self._mask_layer(k, v.pixel_size).add_polygons(polys)
        return f"view {k}: {len(polys)} polygon(s), {100 * auto.mean():.1f} % of the image"

    def check_lattice(self, _=None):
        """Measure each view's pixel size on graphene's lattice (the tilt's
        foreshortening undone) and use it where the typed one is > 2 % off."""
        try:
            views = self.views()
        except ValueError as exc:
            self.status.value = "⚠ " + str(exc)
            show_error(str(exc))
            return
        said = []
        for k, v in views.items():
            axis = self.axis.value if k <= 2 else self.axis_k[k].value
            cal = measure_lattice(v.image, v.pixel_size, v.tilt_deg, axis,
                                  mask=v.mask)
            P, why = choose_pixel_size(cal)
            if P != v.pixel_size:
                self.pixel[k].value = P
                self.pixel_source[k].value = (f"pixel size {k}: {P:.6g} Å from graphene's "
                                              f"lattice ({v.pixel_size:.6g} Å before)")
                self.pixel[k].tooltip = self.pixel_source[k].value
            said.append(f"view {k}: {P:.5f} Å ({why})")
        self.status.value = "pixel size " + "; ".join(said)
        show_info(self.status.value)


def mask_polygons(mask, tolerance_px: float = 1.0) -> list:
    """Outlines of a boolean mask as polygons ``(n, 2)`` in (row, col) pixels,
    the data coordinates of a Shapes layer with ``scale = (P, P)``."""
    from skimage.measure import approximate_polygon, find_contours

    m = np.pad(np.asarray(mask, bool), 1)      # regions at the edge close there
    out = []
    for c in find_contours(m.astype(float), 0.5):
        c = approximate_polygon(c - 1.0, tolerance_px)
        c = np.clip(c, -0.5, np.array(mask.shape) - 0.5)
        if len(c) >= 4:                        # closed: first vertex repeated
            out.append(c[:-1] if np.allclose(c[0], c[-1]) else c)
    return out
