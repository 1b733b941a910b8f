"""Settings and errors of the 3D reconstruction."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

N_GEOM = 6      # per view after the first: β, φ, ψ, ln s, tx, ty


class ReconstructionError(ValueError):
    """The two views cannot give a 3D model."""


@dataclass
class ReconstructSettings:
    """Parameters of the 3D reconstruction (degrees and Å).

    Attributes
    ----------
    tilt1_deg, tilt2_deg : nominal sample tilts of the two views.
    axis_deg : nominal tilt axis, from +x toward +y in view 1's frame.
    tilts_deg : for more than two views, every view's nominal tilt (view 1
        first); overrides ``tilt1_deg``/``tilt2_deg``.
    axes_deg : for more than two views, the tilt axis of each view after the
        first (one value: the same axis for all); overrides ``axis_deg``.
    detect_changes : flag the atoms whose neighbourhood differs between the
        views (a bond rotated, an atom gone or added between the exposures,
        :mod:`~napari_grain3d.core.changes`) and leave them out of the 3D fit.
    refine_geometry : refine β2, φ and view 2's rotation, scale and shift.
    image_phase : run phase 2 (fit against both images).
    fit_aberrations : refine each view's probe in phase 2.
    edge_A : atoms closer than this to an image edge or a masked pixel are
        background, not model (their positions are poorly pinned); by default
        (None) 0.5 Å (``identify.EDGE_A``) at low noise, growing with the
        identification's tolerance to 1.5 Å where the 2D fits are noisy.
    min_pairs : fewer identified atoms than this is an error.
    min_matched_fraction : identifying fewer of the atoms in the overlap than
        this is a failed identification (an error, not a flat model).
    outlier_chi2 : an atom whose four projected coordinates miss their 2D
        positions by more than this χ² is a wrong partner (left out).
    max_reduced_chi2 : above this reduced χ² of phase 1 the two models cannot
        be one structure seen twice: an error.
    max_iter_positions, max_iter_images : iteration caps of the two phases.
    prior : ``None`` (default) or ``"bending"``: a penalty on each atom's
        height above the mean of its bonded neighbours (the discrete
        Laplacian of z, graphene's bending energy), of width ``prior_sigma_A``.
    tilt_gauge : how the two-view gauge is fixed (see the package notes):
        ``"prior"`` (refine β2 and φ within the goniometer's stated accuracy;
        the mean slope is measured), ``"level"`` (refine β2 and φ, the atoms' best-fit plane is
        z = 0) or ``"nominal"`` (hold β2 and φ, measure the mean slope).
    add_atoms : after phase 2, propose each atom that one view's 2D model has
        and the 3D model lacks (inside both fields, away from edges and masks)
        as a 3D atom, and keep it where both images support it.
    add_atoms_min_gain : how much the image loss of the view that missed the
        atom must drop (noise units: deviance, or χ² for Gaussian noise) for
        it to be kept; 25 is a 5σ effect, far below a real carbon atom's.
    tilt_accuracy_deg, axis_accuracy_deg : the goniometer's accuracy (1 sd) of
        the nominal tilt difference and of the tilt axis's direction in the
        image, for the ``"prior"`` gauge.
    identify_tol_A : how far a mapped bond may miss its partner (Å); by default
        from the 2D models' uncertainties (0.45 Å at low noise, up to 1 Å).
    seed : for the identification's RANSAC.
    """

    tilt1_deg: float = 0.0
    tilt2_deg: float = 20.0
    axis_deg: float = 0.0
    refine_geometry: bool = True
    image_phase: bool = True
    fit_aberrations: bool = True
    edge_A: float | None = None
    min_pairs: int = 20
    min_matched_fraction: float = 0.5
    outlier_chi2: float = 25.0
    max_reduced_chi2: float = 4.0
    max_iter_positions: int = 50
    max_iter_images: int = 12
    prior: str | None = None
    prior_sigma_A: float = 0.1
    identify_tol_A: float | None = None
    tilt_gauge: str = "prior"
    add_atoms: bool = True
    add_atoms_min_gain: float = 25.0
    tilt_accuracy_deg: float = 0.5
    axis_accuracy_deg: float = 1.0
    seed: int = 0
    tilts_deg: tuple | None = None
    axes_deg: tuple | None = None
    detect_changes: bool = True

    def __post_init__(self):
        if self.tilts_deg is not None:
            self.tilts_deg = tuple(float(v) for v in np.atleast_1d(self.tilts_deg))
            if len(self.tilts_deg) < 2:
                raise ValueError(f"tilts_deg needs a tilt for each of at least two views, got "
                                 f"{self.tilts_deg}")
            self.tilt1_deg, self.tilt2_deg = self.tilts_deg[:2]
        if self.axes_deg is not None:
            self.axes_deg = tuple(float(v) for v in np.atleast_1d(self.axes_deg))
            if not self.axes_deg:
                raise ValueError("axes_deg is empty: give one tilt axis (degrees) per view "
                                 "after the first, or one for all")
            self.axis_deg = self.axes_deg[0]
        for name in ("tilt1_deg", "tilt2_deg", "axis_deg"):
            v = getattr(self, name)
            if not np.isfinite(v):
                raise ValueError(f"{name} must be a finite angle in degrees, got {v!r}")
        if abs(self.tilt1_deg) >= 80 or abs(self.tilt2_deg) >= 80:
            raise ValueError(f"tilts must be within ±80°, got {self.tilt1_deg:g}° and "
                             f"{self.tilt2_deg:g}° (the projection degenerates): give the "
                             f"goniometer's tilts in degrees")
        for k, tk in enumerate(self.view_tilts()[1:], 2):
            if not np.isfinite(tk) or abs(tk) >= 80:
                raise ValueError(f"view {k}'s tilt must be a finite angle within ±80°, got "
                                 f"{tk!r}")
            if abs(tk - self.tilt1_deg) < 1.0:
                second = "second" if k == 2 else f"view-{k}"
                raise ValueError(
                    f"the tilts differ by {abs(tk - self.tilt1_deg):.2g}°: two views "
                    f"at (nearly) the same tilt have no parallax and give no heights. Image the "
                    f"{second} view at a different tilt (the paper uses ~20°).")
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

    @property
    def n_views(self) -> int:
        return 2 if self.tilts_deg is None else len(self.tilts_deg)

    def view_tilts(self, n_views: int | None = None) -> list:
        """Every view's nominal tilt (degrees), view 1 first."""
        n = n_views or self.n_views
        if self.tilts_deg is None:
            if n != 2:
                raise ValueError(f"{n} views need {n} tilts: set tilts_deg (e.g. "
                                 f"--tilts 0,20,-15)")
            return [self.tilt1_deg, self.tilt2_deg]
        if len(self.tilts_deg) != n:
            raise ValueError(f"{n} views but {len(self.tilts_deg)} tilts "
                             f"({', '.join(f'{t:g}' for t in self.tilts_deg)}°): give one "
                             f"tilt per view")
        return list(self.tilts_deg)

    def view_axes(self, n_views: int | None = None) -> list:
        """The nominal tilt axis of each view after the first (degrees)."""
        n = n_views or self.n_views
        axes = list(self.axes_deg) if self.axes_deg is not None else [self.axis_deg]
        if len(axes) == 1:
            return axes * (n - 1)
        if len(axes) != n - 1:
            raise ValueError(f"{n} views need {n - 1} tilt axes (one per view after the "
                             f"first) or one for all; got {len(axes)}")
        return axes

    def to_dict(self) -> dict:
        return asdict(self)
