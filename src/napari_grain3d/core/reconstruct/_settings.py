"""Settings and errors of the 3D reconstruction."""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from ..identify import MAX_ROTATION_DEG

N_GEOM = 6      # per view after the first: β, φ, ψ, ln s, tx, ty


class ReconstructionError(ValueError):
    """The two views cannot give a 3D model."""


def _check_tilts(tilts, given="tilts_deg"):
    """Every tilt finite and within ±80°, and none within 1° of view 1's."""
    if len(tilts) < 2:
        raise ValueError(f"{given} needs a tilt for each of at least two views, got {tilts}")
    for k, tk in enumerate(tilts, 1):
        if not np.isfinite(tk):
            raise ValueError(f"view {k}'s tilt must be a finite angle in degrees, got {tk!r}")
    if any(abs(t) >= 80 for t in tilts):
        said = (" and " if len(tilts) == 2 else ", ").join(f"{t:g}°" for t in tilts)
        raise ValueError(f"tilts must be within ±80°, got {said} (the projection "
                         f"degenerates): give the goniometer's tilts in degrees")
    for k, tk in enumerate(tilts[1:], 2):
        if abs(tk - tilts[0]) < 1.0:
            second = "second" if k == 2 else f"view-{k}"
            raise ValueError(
                f"the tilts differ by {abs(tk - tilts[0]):.2g}° ({given}: "
                f"{', '.join(f'{t:g}°' for t in tilts)}): two views at (nearly) the same "
                f"tilt have no parallax and give no heights. Image the {second} view at a "
                f"different tilt (the paper uses ~20°), or give each view its tilt.")


@dataclass(init=False)
class ReconstructSettings:
    """Parameters of the 3D reconstruction (degrees and Å).

    Parameters
    ----------
    tilt1_deg : float, optional
        View 1's nominal tilt (degrees): sets ``tilts_deg[0]`` (the pair
        form; ``tilts_deg`` starts from ``(0, 20)`` if unset).
    tilt2_deg : float, optional
        View 2's nominal tilt (degrees): sets ``tilts_deg[1]`` likewise.
    axis_deg : float, optional
        View 2's nominal tilt axis (degrees): sets ``axes_deg[0]``.
    **settings
        Any of the attributes below, by name; those not given keep their
        defaults.  An unknown name is a TypeError.

    Attributes
    ----------
    tilts_deg : tuple of float or None
        Every view's nominal sample tilt (degrees, view 1 first); by default
        (None) each :class:`View`'s own ``tilt_deg`` (see :meth:`resolved`).
        The keywords ``tilt1_deg`` and ``tilt2_deg`` set its first two
        entries (read back as properties).
    axes_deg : tuple of float or None
        The nominal tilt axis of each view after the first, degrees from +x
        toward +y in view 1's frame (one value: the same axis for all;
        default 0°).  The keyword ``axis_deg`` sets the first (read back as a
        property).
    detect_changes : bool
        Flag the atoms whose neighbourhood differs between the views (a bond
        rotated, an atom gone or added between the exposures,
        :mod:`~napari_grain3d.core.changes`) and leave them out of the 3D fit.
    refine_geometry : bool
        Refine β2, φ and view 2's rotation, scale and shift.
    image_phase : bool
        Run phase 2 (fit against both images).
    fit_aberrations : bool
        Refine each view's probe in phase 2.
    edge_A : float or None
        Atoms closer than this (Å) to an image edge or a masked pixel are
        background, not model (their positions are poorly pinned); by default
        (None) 0.5 Å (``identify.EDGE_A``) at low noise, growing with the
        identification's tolerance to 1.5 Å where the 2D fits are noisy.
    min_pairs : int
        Fewer identified atoms than this is an error.
    min_matched_fraction : float
        Identifying fewer of the atoms in the overlap than this is a failed
        identification (an error, not a flat model).  Two views of one sample
        pair ≥ 90 % even at a tenth of the paper's dose; two different
        structures can still line up one grain's lattice (≈ 64 % for a 21.8°
        against a 13.2° boundary).
    outlier_chi2 : float
        An atom whose four projected coordinates miss their 2D positions by
        more than this χ² is a wrong partner (left out).
    max_reduced_chi2 : float
        Above this reduced χ² of phase 1 the two models cannot be one
        structure seen twice: an error.
    max_iter_positions, max_iter_images : int
        Iteration caps of the two phases.
    prior : str or None
        ``None`` (default) or ``"bending"``: a penalty on each atom's height
        above the mean of its bonded neighbours (the discrete Laplacian of z,
        graphene's bending energy), of width ``prior_sigma_A``.
    prior_sigma_A : float
        Width (Å) of the ``"bending"`` prior.
    tilt_gauge : str
        How the two-view gauge is fixed (see the package notes): ``"prior"``
        (refine β2 and φ within the goniometer's stated accuracy; the mean
        slope is measured), ``"level"`` (refine β2 and φ, the atoms' best-fit
        plane is z = 0) or ``"nominal"`` (hold β2 and φ, measure the mean
        slope).
    add_atoms : bool
        After phase 2, propose each atom that one view's 2D model has and the
        3D model lacks (inside both fields, away from edges and masks) as a
        3D atom, and keep it where both images support it.
    add_atoms_min_gain : float
        How much the image loss of the view that missed the atom must drop
        (noise units: deviance, or χ² for Gaussian noise) for it to be kept;
        25 is a 5σ effect, far below a real carbon atom's.
    tilt_accuracy_deg, axis_accuracy_deg : float
        The goniometer's accuracy (1 sd, degrees, > 0) of the nominal tilt
        difference and of the tilt axis's direction in the image, for the
        ``"prior"`` gauge.
    identify_tol_A : float or None
        How far a mapped bond may miss its partner (Å); by default (None) from
        the 2D models' uncertainties (0.45 Å at low noise, up to 1 Å).
    max_rotation_deg : float
        The largest in-plane rotation (degrees) between view 1 and another
        view that the registration searches (``identify.MAX_ROTATION_DEG``,
        10°: a re-found area is turned by a few degrees); up to 180 for
        views rotated on purpose.
    max_mismatch : float or None
        Refuse the registration when its best map gets more than this
        fraction of its expected atoms wrong; by default (None) 25 % at low
        noise, down to 12 % at a tenth of the paper's dose, where the marker
        atoms no longer tell the right map
        (``identify.max_registration_mismatch``).
    pair_by_heights : bool
        After phase 1, pair atoms again at the places the current heights
        predict in each view (parallax beyond the affine map), and judge the
        changes between the views there; repeated with phase 1 until the
        pairs stop changing.
    seed : int
        Seed of the identification's RANSAC.

    Raises
    ------
    TypeError
        If a keyword is not a setting.
    ValueError
        If a tilt, axis, accuracy, ``tilt_gauge`` or ``prior`` is invalid.
    """

    tilts_deg: tuple | None = None
    axes_deg: tuple | None = None
    refine_geometry: bool = True
    image_phase: bool = True
    fit_aberrations: bool = True
    edge_A: float | None = None
    min_pairs: int = 20
    min_matched_fraction: float = 0.75
    outlier_chi2: float = 25.0
    max_reduced_chi2: float = 4.0
    max_iter_positions: int = 50
    max_iter_images: int = 12
    prior: str | None = None
    prior_sigma_A: float = 0.1
    identify_tol_A: float | None = None
    max_rotation_deg: float = MAX_ROTATION_DEG
    max_mismatch: float | None = None
    pair_by_heights: bool = True
    tilt_gauge: str = "prior"
    add_atoms: bool = True
    add_atoms_min_gain: float = 25.0
    tilt_accuracy_deg: float = 0.5
    axis_accuracy_deg: float = 1.0
    seed: int = 0
    detect_changes: bool = True

    def __init__(self, *, tilt1_deg: float | None = None, tilt2_deg: float | None = None,
                 axis_deg: float | None = None, **settings):
        for f in fields(self):
            if f.name in settings:
                setattr(self, f.name, settings.pop(f.name))
            else:
                setattr(self, f.name, f.default)
        if settings:
            raise TypeError(f"ReconstructSettings has no setting {', '.join(map(repr, settings))}")
        if tilt1_deg is not None or tilt2_deg is not None:    # the pair form's keywords
            t = list(self.tilts_deg) if self.tilts_deg is not None else [0.0, 20.0]
            t[0] = t[0] if tilt1_deg is None else tilt1_deg
            t[1] = t[1] if tilt2_deg is None else tilt2_deg
            self.tilts_deg = tuple(t)
        if axis_deg is not None:
            a = list(np.atleast_1d(self.axes_deg)) if self.axes_deg is not None else [0.0]
            self.axes_deg = (axis_deg, *a[1:])
        self.__post_init__()

    @property
    def tilt1_deg(self) -> float | None:
        """View 1's nominal tilt (None until the tilts are known)."""
        return None if self.tilts_deg is None else self.tilts_deg[0]

    @property
    def tilt2_deg(self) -> float | None:
        """View 2's nominal tilt (None until the tilts are known)."""
        return None if self.tilts_deg is None else self.tilts_deg[1]

    @property
    def axis_deg(self) -> float:
        """View 2's nominal tilt axis."""
        return 0.0 if self.axes_deg is None else self.axes_deg[0]

    def resolved(self, views) -> "ReconstructSettings":
        """These settings with every view's tilt (each View's ``tilt_deg``
        where ``tilts_deg`` is unset) and axis, checked for those views.

        Parameters
        ----------
        views : sequence of View
            The views to be reconstructed, view 1 first.

        Returns
        -------
        ReconstructSettings
            A copy with ``tilts_deg`` set.

        Raises
        ------
        ValueError
            If the tilts or axes do not fit the views.
        """
        out = replace(self)
        if out.tilts_deg is None:
            out.tilts_deg = tuple(float(v.tilt_deg) for v in views)
            _check_tilts(out.tilts_deg, given="the views' tilt_deg")
        out.view_tilts(len(views))
        out.view_axes(len(views))
        return out

    def __post_init__(self):
        if self.tilts_deg is not None:
            self.tilts_deg = tuple(float(v) for v in np.atleast_1d(self.tilts_deg))
            _check_tilts(self.tilts_deg)
        if self.axes_deg is not None:
            self.axes_deg = tuple(float(v) for v in np.atleast_1d(self.axes_deg))
            if not self.axes_deg:
                raise ValueError("axes_deg is empty: give one tilt axis (degrees) per view "
                                 "after the first, or one for all")
        for a in self.axes_deg or ():
            if not np.isfinite(a):
                raise ValueError(f"tilt axes must be finite angles in degrees, got {a!r}")
        if self.tilt_gauge not in ("prior", "level", "nominal"):
            raise ValueError(f"tilt_gauge must be 'prior', 'level' or 'nominal', got "
                             f"{self.tilt_gauge!r}")
        for name in ("tilt_accuracy_deg", "axis_accuracy_deg"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive angle in degrees (the "
                                 f"goniometer's 1-sd accuracy), got {v!r}; use "
                                 f"tilt_gauge='nominal' to hold the nominal values exactly")
        if self.prior not in (None, "bending"):
            raise ValueError(f"prior must be None or 'bending', got {self.prior!r}")
        if self.max_mismatch is not None and not 0 < self.max_mismatch <= 1:
            raise ValueError(f"max_mismatch must be a fraction in (0, 1] of the atoms the "
                             f"registration's map expects, or None for the default, got "
                             f"{self.max_mismatch!r}")

    @property
    def n_views(self) -> int | None:
        return None if self.tilts_deg is None else len(self.tilts_deg)

    def view_tilts(self, n_views: int | None = None) -> list:
        """Every view's nominal tilt (degrees), view 1 first.

        Parameters
        ----------
        n_views : int, optional
            The number of views; by default that of ``tilts_deg``.

        Returns
        -------
        list of float
            One tilt (degrees) per view.

        Raises
        ------
        ValueError
            If the tilts are unknown or not one per view.
        """
        if self.tilts_deg is None:
            raise ValueError("the tilts are not known yet: set tilts_deg, or give each View its "
                             "tilt_deg and use settings.resolved(views)")
        n = n_views or self.n_views
        if len(self.tilts_deg) != n:
            raise ValueError(f"{n} views but {len(self.tilts_deg)} tilts "
                             f"({', '.join(f'{t:g}' for t in self.tilts_deg)}°): give one "
                             f"tilt per view")
        return list(self.tilts_deg)

    def view_axes(self, n_views: int | None = None) -> list:
        """The nominal tilt axis of each view after the first (degrees).

        Parameters
        ----------
        n_views : int, optional
            The number of views; by default that of ``tilts_deg``, else 2.

        Returns
        -------
        list of float
            ``n_views - 1`` axes (degrees), a single axis repeated for all.

        Raises
        ------
        ValueError
            If ``axes_deg`` has neither one nor ``n_views - 1`` entries.
        """
        n = n_views or self.n_views or 2
        axes = list(self.axes_deg) if self.axes_deg is not None else [0.0]
        if len(axes) == 1:
            return axes * (n - 1)
        if len(axes) != n - 1:
            raise ValueError(f"{n} views need {n - 1} tilt axes (one per view after the "
                             f"first) or one for all; got {len(axes)}")
        return axes

    def to_dict(self) -> dict:
        d = asdict(self)
        # the pair form's keys, read by scripts that know two views only
        d.update(tilt1_deg=self.tilt1_deg, tilt2_deg=self.tilt2_deg, axis_deg=self.axis_deg)
        return d
