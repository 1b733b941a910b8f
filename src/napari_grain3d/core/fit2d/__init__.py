"""2D atom fitting: the paper's stochastic loop, made fast, plus joint refinement.

Default fit (:func:`fit_atoms_2d`):

1. start from matched-filter peaks (``init="peaks"``), from nothing
   (``init="empty"``, as in the paper) or from given positions;
2. stochastic structure phase, the paper's rule (a position; move the nearest
   atom within ``r_cut`` there or add one; merge pairs closer than ``r_nbr``;
   accept only if the error decreases), with positions drawn from the residual
   as well as uniformly, and each trial priced over the pixels it touches;
3. stochastic aberration phase (random moves of one probe parameter,
   accept-if-better), which also picks the branch of the even aberrations;
4. joint gradient refinement of all positions, intensities, background,
   aberrations and source size (Gauss–Newton / Levenberg–Marquardt, analytic
   Jacobians, each step solved by preconditioned conjugate gradients);
5. repeat 2–4 until the structure stops changing; then Cramér–Rao
   uncertainties from the Fisher information of the noise model.

:func:`fit_atoms_2d_paper` is the faithful paper-style loop (full
re-simulation at every trial, sum of squared differences), kept for
side-by-side benchmarks.

Both are generators underneath (``iter_*``) that yield :class:`Progress` and
return the :class:`~napari_grain3d.core.types.Model2D`, so a GUI can show
progress and stop at the next yield.

The phases live in their own modules: :mod:`.settings`, :mod:`.problem`
(objective and start), :mod:`.structure`, :mod:`.aberration`, :mod:`.refine`
(Gauss–Newton), :mod:`.uncertainty`, :mod:`.driver` (the default fit) and
:mod:`.paper`.
"""

from ..progress import Progress
from .driver import fit_atoms_2d, iter_fit_atoms_2d
from .paper import fit_atoms_2d_paper, iter_fit_atoms_2d_paper
from .settings import START_C30_A, FitSettings, start_probe

__all__ = ["START_C30_A", "FitSettings", "start_probe", "Progress", "fit_atoms_2d", "iter_fit_atoms_2d",
           "fit_atoms_2d_paper", "iter_fit_atoms_2d_paper"]
