"""Settings of the 2D fit."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from ..constants import CC_BOND_A, FOOTPRINT_RADIUS_A, GAMMA_Z
from ..probe import PROBE_PARAM_KEYS
from ..types import Aberrations, ProbeParams

N_PROBE = len(PROBE_PARAM_KEYS)
BOND_A = CC_BOND_A        # the spacing split and push moves assume
# deviance difference above which the sign branch of the even aberrations
# counts as determined: posterior odds exp(Δ/2) ≈ 150:1 for a binary choice
# (Δ = 4, odds 7:1, was exceeded by wrong branches at Δ = 4.3 and 5.2 on the
# 512² grain-boundary images, fits differing only in poorly seen edge atoms)
BRANCH_DECISIVE_DEVIANCE = 10.0
# a mirrored branch that, refined, is still this much worse than the current
# fit before its own last refinement is not refined for a fair comparison:
# that last refinement gains a few units, edge atoms some tens at most
BRANCH_CLEAR_DEVIANCE = 100.0
BRANCH_REFINE_STEPS = 2   # Gauss–Newton steps given to each branch (3 gained nothing
                          # with the barely seen atoms swept: the same branch, the same loss)


# A fit's starting spherical aberration (Å), held: 1 µm, a corrected 60 kV
# probe's residual.  With C30 = 0 the sign of the defocus is not measurable.
START_C30_A = 1.0e4


def start_probe() -> ProbeParams:
    """The default starting probe of a fit (the CLI's and the Fit dock's too)."""
    return ProbeParams(aberrations=Aberrations(C30=START_C30_A))


@dataclass
class FitSettings:
    """Parameters of the 2D fit (lengths in Å).

    Parameters
    ----------
    probe : ProbeParams or dict, optional
        Starting probe (voltage, aperture, aberrations, source size), a dict
        of its fields accepted; by default :func:`start_probe` (C30 = 1 µm).
        ``C30`` stays fixed.
    init : str or (N, 2) ndarray, optional
        ``"peaks"`` (matched-filter peaks), ``"empty"`` (no atoms, as in the
        paper) or an (N, 2) array of ``(x, y)`` positions in Å.
    noise : str, optional
        ``"auto"``, ``"poisson"`` (raw counts) or ``"gaussian"``.
    r_cut_A : float, optional
        The paper's move radius (Å), in (0, 0.5].
    r_nbr_A : float, optional
        The paper's merge radius (Å), in (0, 1].
    close_pairs : str, optional
        ``"evidence"`` (default) or ``"merge"``.  The paper's merge rule is
        the default move either way; with ``"evidence"`` an atom pair closer
        than ``r_nbr_A`` (or than the push distance of the hole move) also
        survives where the image needs both: a split into a pair closer than
        a bond, or a neighbour added next to an atom, polished with its
        neighbours, is kept if it lowers the loss by more than
        ``pair_significance``.  ``"merge"`` is the rule alone (the earlier
        behaviour, bit for bit).
    pair_significance : float, optional
        The loss drop (≥ 0) a pair must gain over one atom, in units of the
        expected χ² change of 3 extra parameters (3 deviance units for
        counts, 3 σ² for least squares).  The default, 11 (Δχ² ≥ 33), is a
        5σ test for 3 parameters, so noise alone does not split an atom.
    fit_aberrations : bool, optional
        Refine the probe's aberrations.
    fit_source_size : bool, optional
        Refine the probe's source size.
    per_atom_intensity : bool, optional
        Refine one intensity per atom; by default one scale times
        ``Z**gamma`` (for an all-carbon sheet the extra freedom only lets an
        atom swallow a neighbour at low dose).
    gamma : float, optional
        Exponent of the ``Z**gamma`` contrast.
    radius_A : float, optional
        Footprint radius (Å).
    oversample : int, optional
        Oversampling of the footprint table.
    max_rounds : int, optional
        Structure/refinement rounds at most.
    uniform_trials : int, optional
        Uniformly placed trials per round (the paper's proposals).
    aberration_trials : int, optional
        Stochastic aberration trials per round.
    refine_maxiter : int, optional
        Gauss–Newton iterations per refinement.
    seed : int, optional
        Random seed; the same seed gives the same result.
    high_pass_A : float or None, optional
        If set, fit the high-pass filtered image (Gaussian of this width in Å
        subtracted, as the paper does for experimental images with long-range
        intensity variations); the noise model is then Gaussian.  Leave unset
        for raw counts, whose statistics the filter would destroy.

    Raises
    ------
    ValueError
        If `noise`, `r_cut_A`, `r_nbr_A`, `close_pairs` or
        `pair_significance` is out of range.
    """

    probe: ProbeParams = field(default_factory=start_probe)
    init: object = "peaks"
    noise: str = "auto"
    r_cut_A: float = 0.5
    r_nbr_A: float = 1.0
    close_pairs: str = "evidence"
    pair_significance: float = 11.0
    fit_aberrations: bool = True
    fit_source_size: bool = True
    per_atom_intensity: bool = False
    gamma: float = GAMMA_Z
    radius_A: float = FOOTPRINT_RADIUS_A
    oversample: int = 8
    max_rounds: int = 4
    uniform_trials: int = 2000
    aberration_trials: int = 30
    refine_maxiter: int = 4
    seed: int = 0
    high_pass_A: float | None = None

    def __post_init__(self):
        if isinstance(self.probe, dict):
            self.probe = ProbeParams(**self.probe)
        if self.noise not in ("auto", "poisson", "gaussian"):
            raise ValueError(f"noise must be 'auto', 'poisson' or 'gaussian', got {self.noise!r}")
        if not 0 < self.r_cut_A <= 0.5:
            raise ValueError(f"r_cut_A must be in (0, 0.5] Å (paper), got {self.r_cut_A}")
        if not 0 < self.r_nbr_A <= 1.0:
            raise ValueError(f"r_nbr_A must be in (0, 1] Å (paper), got {self.r_nbr_A}")
        if self.close_pairs not in ("evidence", "merge"):
            raise ValueError(f"close_pairs must be 'evidence' or 'merge', got {self.close_pairs!r}")
        if not self.pair_significance >= 0:
            raise ValueError("pair_significance must be ≥ 0 (units of the χ² change of 3 "
                             f"parameters), got {self.pair_significance}")

    @classmethod
    def of_model(cls, model) -> "FitSettings":
        """The settings of the image model a :class:`Model2D` was fitted with
        (its ``params``): the probe it ended with, the noise model it used, its
        footprint and contrast; these settings' defaults where a model made by
        hand has none.  A high-pass filtered fit has Gaussian noise.

        Parameters
        ----------
        model : Model2D
            A fitted 2D model (its ``probe`` and ``params``).

        Returns
        -------
        FitSettings
            Default settings but for ``probe``, ``noise``, ``gamma``,
            ``radius_A``, ``oversample`` and ``high_pass_A``.
        """
        p, d = model.params, cls()
        hp = p.get("high_pass_A")
        return cls(probe=model.probe, noise="gaussian" if hp else p.get("noise_model", d.noise),
                   gamma=p.get("gamma", d.gamma), radius_A=p.get("radius_A", d.radius_A),
                   oversample=p.get("oversample", d.oversample), high_pass_A=hp)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["probe"] = self.probe.to_dict()
        if not isinstance(self.init, str):
            d["init"] = f"given positions ({len(np.asarray(self.init))} atoms)"
        return d
