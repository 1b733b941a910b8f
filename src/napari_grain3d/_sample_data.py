"""npe2 sample-data contribution: the bundled synthetic grain boundary."""

from __future__ import annotations


def grain_boundary_sample():
    from .core.samples import sample_grain_boundary

    sv = sample_grain_boundary()
    P = sv.view.pixel_size
    meta = {"pixel_size_A": P, "tilt_deg": sv.view.tilt_deg, "probe": sv.probe.to_dict(),
            "source": "napari-grain3d synthetic sample"}
    return [(sv.view.image, {"name": "grain boundary (synthetic)", "scale": (P, P),
                             "units": ("angstrom", "angstrom"), "metadata": meta}, "image")]
