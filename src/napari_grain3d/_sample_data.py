"""npe2 sample-data contribution: the bundled synthetic grain boundary."""

from __future__ import annotations


def grain_boundary_sample():
    from .core.samples import sample_grain_boundary

    sv = sample_grain_boundary()
    P = sv.view.pixel_size
    meta = {"pixel_size_A": P, "tilt_deg": sv.view.tilt_deg, "probe": sv.probe.to_dict(),
            "source": "napari-grain3d synthetic sample"}
    return [(sv.view.image, {"name": "grain boundary (synthetic)", "scale": (P, P),
                             "metadata": meta}, "image")]


def grain_boundary_pair():
    """The bundled two-view pair: a kinked grain boundary at 0° and 20°."""
    from .core.samples import sample_pair

    pair = sample_pair()
    out = []
    for k, sv in ((1, pair.view1), (2, pair.view2)):
        P = sv.view.pixel_size
        meta = {"pixel_size_A": P, "tilt_deg": sv.view.tilt_deg, "axis_deg": pair.axis_deg,
                "grain3d_view": k, "source": "napari-grain3d synthetic sample pair"}
        out.append((sv.view.image, {"name": f"sample view {k} ({sv.view.tilt_deg:g}°)",
                                    "scale": (P, P), "metadata": meta}, "image"))
    return out
