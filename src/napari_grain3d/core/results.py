"""Typed results of a 3D reconstruction: its residuals and timings.

Small dataclasses whose fields say what a result holds (an image residual is
``None`` where phase 2 did not run, not a missing key), serialized for
``report.json`` by ``to_dict`` as the plain dicts of earlier versions.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

__all__ = ["ViewResiduals", "Residuals", "Timings"]


@dataclass
class ViewResiduals:
    """How well the 3D model fits one view.

    Parameters
    ----------
    position_rms_A : float
        Rms of the model's projected positions about the view's 2D positions (Å).
    position_chi2_per_coord : float
        Mean χ² per 2D coordinate (1 where the 2D uncertainties are right).
    n_atoms : int or None, optional
        Model atoms this view has (with more than two views; None with two).
    image_sigma : float or None, optional
        The view's image loss under the 3D model after phase 2 (deviance, or
        χ² for Gaussian noise); None without phase 2.
    image_sigma_2d_fit : float or None, optional
        The 2D fit's own image loss, for comparison; None without phase 2.
    n_valid_pixels : int or None, optional
        Pixels the image loss sums over; None without phase 2.
    noise_model : str or None, optional
        ``"poisson"`` or ``"gaussian"``; None without phase 2.
    """

    position_rms_A: float
    position_chi2_per_coord: float
    n_atoms: int | None = None
    image_sigma: float | None = None
    image_sigma_2d_fit: float | None = None
    n_valid_pixels: int | None = None
    noise_model: str | None = None

    def to_dict(self) -> dict:
        """The fields that are set, as in ``report.json``.

        Returns
        -------
        dict
            Field name to value, the fields that are None left out.
        """
        return {k: v for k, v in asdict(self).items() if v is not None}


@dataclass
class Residuals:
    """Every view's residuals and phase 1's consistency.

    Parameters
    ----------
    views : list of ViewResiduals, optional
        View 1 first.
    phase1_chi2 : float, optional
        χ² of the projected positions against every view's 2D positions.
    phase1_reduced_chi2 : float, optional
        That χ² per degree of freedom (≈ 1 for one structure seen K times).
    n_outliers : int, optional
        Identified atoms left out because their views disagreed.
    """

    views: list = field(default_factory=list)
    phase1_chi2: float = float("nan")
    phase1_reduced_chi2: float = float("nan")
    n_outliers: int = 0

    def view(self, k: int) -> ViewResiduals:
        """View ``k``'s residuals.

        Parameters
        ----------
        k : int
            The view's number, 1 … number of views.

        Returns
        -------
        ViewResiduals
            That view's residuals.

        Raises
        ------
        ValueError
            If ``k`` is out of range.
        """
        if not 1 <= k <= len(self.views):
            raise ValueError(f"view must be 1 … {len(self.views)}, got {k}")
        return self.views[k - 1]

    def to_dict(self) -> dict:
        """The residuals as in ``report.json``.

        Returns
        -------
        dict
            ``{"view1": {...}, …, "phase1_chi2", "phase1_reduced_chi2",
            "n_outliers"}``.
        """
        d = {f"view{k}": v.to_dict() for k, v in enumerate(self.views, 1)}
        d.update(phase1_chi2=self.phase1_chi2, phase1_reduced_chi2=self.phase1_reduced_chi2,
                 n_outliers=self.n_outliers)
        return d

    # read as the dict of earlier versions (``residuals["view1"]["image_sigma"]``)
    def __getitem__(self, key):
        return self.to_dict()[key]

    def get(self, key, default=None):
        """As ``dict.get`` on :meth:`to_dict`.

        Parameters
        ----------
        key : str
            A key of :meth:`to_dict`.
        default : object, optional
            Returned where ``key`` is absent.

        Returns
        -------
        object
            The value under ``key``, or ``default``.
        """
        return self.to_dict().get(key, default)


@dataclass
class Timings:
    """Wall time of each stage of a reconstruction (s); None where it did not run.

    Parameters
    ----------
    identify : float or None, optional
        Identifying the atoms common to the views.
    phase1_positions : float or None, optional
        Phase 1, the fit of the 3D positions to the 2D positions.
    phase2_images : float or None, optional
        Phase 2, the fit to the images.
    add_atoms : float or None, optional
        Adding in 3D the atoms a view's 2D model missed.
    pairing : float or None, optional
        Pairing again at the places the heights predict, with the phase-1
        refits it needed.
    total : float or None, optional
        The whole reconstruction.
    """

    identify: float | None = None
    phase1_positions: float | None = None
    phase2_images: float | None = None
    add_atoms: float | None = None
    pairing: float | None = None
    total: float | None = None

    def to_dict(self) -> dict:
        """The stages that ran, as in ``report.json``.

        Returns
        -------
        dict
            Stage name to wall time (s), the stages that did not run left out.
        """
        return {k: v for k, v in asdict(self).items() if v is not None}

    def __getitem__(self, key):
        return self.to_dict()[key]
