"""napari-grain3d: 3D structure of defective graphene from two tilted STEM images.

The public API is Qt-free: every stage is a plain function over the data
classes below; the napari widgets and the ``grain3d`` command call the same
functions.
"""

from .core.compare import match_points
from .core.fit2d import (FitSettings, Progress, fit_atoms_2d, fit_atoms_2d_paper,
                         iter_fit_atoms_2d, iter_fit_atoms_2d_paper)
from .core.prepare import contamination_mask, high_pass, normalize
from .core.probe import footprint_table, wavelength_A
from .core.samples import sample_grain_boundary
from .core.simulate import render, simulate_image, synthetic_view
from .core.structures import Structure, add_bump, add_kink, grain_boundary, graphene
from .core.types import Aberrations, FitTrace, Model2D, ProbeParams, View

__version__ = "0.1.0"

__all__ = [
    "Aberrations", "FitSettings", "FitTrace", "Model2D", "ProbeParams", "Progress",
    "Structure", "View", "add_bump", "add_kink", "contamination_mask", "fit_atoms_2d", "fit_atoms_2d_paper",
    "footprint_table", "grain_boundary", "graphene", "high_pass", "iter_fit_atoms_2d",
    "iter_fit_atoms_2d_paper", "match_points", "normalize", "render",
    "sample_grain_boundary", "simulate_image", "synthetic_view", "wavelength_A",
]
