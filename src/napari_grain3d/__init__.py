"""napari-grain3d: 3D structure of defective graphene from two (or more) tilted STEM images.

The public API is Qt-free: every stage is a plain function over the data
classes below; the napari widgets and the ``grain3d`` command call the same
functions.
"""

from .core.analysis import BoundaryReport, analyze_boundary, analyze_model
from .core.changes import changed_atoms
from .core.compare import deviation_3d, match_points
from .core.fit2d import (FitSettings, Progress, fit_atoms_2d, fit_atoms_2d_paper,
                         iter_fit_atoms_2d, iter_fit_atoms_2d_paper)
from .core.identify import Identification, IdentificationError, identify_atoms
from .core.network import Network, bond_network
from .core.pipeline import (Reconstruction, iter_reconstruct_pair, iter_reconstruct_views,
                            reconstruct_pair, reconstruct_views)
from .core.batch import read_pair_table, run_batch
from .core.io import load_view_file
from .core.precompile import kernels_cached, precompile_kernels
from .core.preparation import prepare_view
from .core.progress import tqdm_progress
from .core.prepare import contamination_mask, high_pass, normalize
from .core.probe import footprint_table, wavelength_A
from .core.reconstruct import (ReconstructionError, ReconstructSettings, ViewsIdentified,
                               identify_views, iter_reconstruct_3d, iter_reconstruct_3d_views,
                               reconstruct_3d, reconstruct_3d_views)
from .core.samples import sample_grain_boundary, sample_pair, sample_views
from .core.simulate import render, simulate_image, synthetic_view
from .core.structures import (Structure, add_bump, add_kink, add_stone_wales, grain_boundary,
                              graphene)
from .core.tilt_check import TiltCheck, check_tilts, lattice_compression
from .core.types import Aberrations, FitTrace, Model2D, Model3D, ProbeParams, View, ViewGeometry

__version__ = "0.1.0"

__all__ = [
    "kernels_cached",
    "load_view_file",
    "precompile_kernels",
    "prepare_view",
    "read_pair_table",
    "run_batch",
    "tqdm_progress",
    "Aberrations",
    "BoundaryReport",
    "FitSettings",
    "FitTrace",
    "Identification",
    "IdentificationError",
    "Model2D",
    "Model3D",
    "Network",
    "ProbeParams",
    "Progress",
    "Reconstruction",
    "ReconstructionError",
    "ReconstructSettings",
    "ViewsIdentified",
    "Structure",
    "TiltCheck",
    "View",
    "ViewGeometry",
    "add_bump",
    "add_kink",
    "add_stone_wales",
    "analyze_boundary",
    "analyze_model",
    "bond_network",
    "changed_atoms",
    "check_tilts",
    "contamination_mask",
    "deviation_3d",
    "fit_atoms_2d",
    "fit_atoms_2d_paper",
    "footprint_table",
    "grain_boundary",
    "graphene",
    "high_pass",
    "identify_atoms",
    "identify_views",
    "iter_fit_atoms_2d",
    "iter_fit_atoms_2d_paper",
    "iter_reconstruct_3d",
    "iter_reconstruct_3d_views",
    "iter_reconstruct_pair",
    "iter_reconstruct_views",
    "lattice_compression",
    "match_points",
    "normalize",
    "reconstruct_3d",
    "reconstruct_3d_views",
    "reconstruct_pair",
    "reconstruct_views",
    "render",
    "sample_grain_boundary",
    "sample_pair",
    "sample_views",
    "simulate_image",
    "synthetic_view",
    "wavelength_A",
]
