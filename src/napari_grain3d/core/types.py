"""Plain data classes shared by every stage.

Conventions (stated once, tested in ``tests/test_conventions.py``):

* Images are indexed ``[row, col]``; pixel centres sit at integer indices.
* Physical coordinates are in Å: ``x = col * pixel_size``, ``y = row * pixel_size``.
* Angles at every interface are in degrees, measured from +x toward +y.
* Aberrations are in Å (Krivanek notation, see :mod:`napari_grain3d.core.probe`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from .results import Residuals, Timings

__all__ = ["Aberrations", "ProbeParams", "View", "FitTrace", "Model2D", "ViewGeometry",
           "Model3D", "validate_image", "validate_mask", "validate_pixel_size"]

#: Order of the Cartesian aberration vector used inside the optimiser.
ABERRATION_KEYS = ("C10", "C12a", "C12b", "C21a", "C21b", "C23a", "C23b")


@dataclass
class Aberrations:
    """Probe aberrations in Krivanek notation.

    Magnitudes in Å, angles in degrees (direction of the aberration's axis,
    measured from +x toward +y in the image frame).  ``C30`` is not refined by
    default: with it fixed, the sign of the even aberrations (C10, C12) is
    defined; with ``C30 = 0`` the probe *intensity* is invariant under
    ``(C10, C12) -> -(C10, C12)`` and that sign cannot be measured.

    Parameters
    ----------
    C10 : float, optional
        Defocus, Å (negative is underfocus).
    C12 : float, optional
        Two-fold astigmatism, Å.
    phi12 : float, optional
        Its angle, degrees.
    C21 : float, optional
        Axial coma, Å.
    phi21 : float, optional
        Its angle, degrees.
    C23 : float, optional
        Three-fold astigmatism, Å.
    phi23 : float, optional
        Its angle, degrees.
    C30 : float, optional
        Spherical aberration, Å.
    """

    C10: float = 0.0
    C12: float = 0.0
    phi12: float = 0.0
    C21: float = 0.0
    phi21: float = 0.0
    C23: float = 0.0
    phi23: float = 0.0
    C30: float = 0.0

    def to_vector(self) -> np.ndarray:
        """The Cartesian components (``ABERRATION_KEYS``), C30 left out.

        Returns
        -------
        (7,) ndarray
            ``(C10, C12a, C12b, C21a, C21b, C23a, C23b)`` in Å, with
            ``Cnma + i Cnmb = Cnm exp(i m φnm)``.
        """
        def ab(c, phi, m):
            p = math.radians(phi) * m
            return c * math.cos(p), c * math.sin(p)

        return np.array(
            [self.C10, *ab(self.C12, self.phi12, 2), *ab(self.C21, self.phi21, 1),
             *ab(self.C23, self.phi23, 3)],
            dtype=float,
        )

    @classmethod
    def from_vector(cls, v, C30: float = 0.0) -> "Aberrations":
        """The aberrations of a Cartesian vector (the inverse of :meth:`to_vector`).

        Parameters
        ----------
        v : (7,) array_like
            ``(C10, C12a, C12b, C21a, C21b, C23a, C23b)`` in Å.
        C30 : float, optional
            Spherical aberration, Å.

        Returns
        -------
        Aberrations
            Magnitudes in Å and angles in degrees (0 for a zero magnitude).
        """
        v = np.asarray(v, dtype=float)

        def polar(a, b, m):
            c = math.hypot(a, b)
            phi = math.degrees(math.atan2(b, a)) / m if c > 0 else 0.0
            return c, phi

        c12, p12 = polar(v[1], v[2], 2)
        c21, p21 = polar(v[3], v[4], 1)
        c23, p23 = polar(v[5], v[6], 3)
        return cls(float(v[0]), c12, p12, c21, p21, c23, p23, float(C30))

    def to_dict(self) -> dict:
        """The aberrations as plain data.

        Returns
        -------
        dict
            The field names as keys (Å and degrees).
        """
        return asdict(self)


@dataclass
class ProbeParams:
    """Everything that defines the probe (and so the image of one atom).

    Parameters
    ----------
    voltage_kv : float, optional
        Acceleration voltage in kV (wavelength is relativistic).
    semiangle_mrad : float, optional
        Convergence semi-angle of the probe-forming aperture, mrad.
    aberrations : Aberrations or dict, optional
        The aberrations (a dict is turned into :class:`Aberrations`).
    source_sigma_A : float, optional
        Standard deviation (Å) of the Gaussian source-size blur applied to
        the probe intensity.

    Raises
    ------
    ValueError
        If the voltage or semi-angle is not positive, or the source size is
        negative.
    """

    voltage_kv: float = 60.0
    semiangle_mrad: float = 30.0
    aberrations: Aberrations = field(default_factory=Aberrations)
    source_sigma_A: float = 0.3

    def __post_init__(self):
        if isinstance(self.aberrations, dict):
            self.aberrations = Aberrations(**self.aberrations)
        for name in ("voltage_kv", "semiangle_mrad"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}.")
        if not (np.isfinite(self.source_sigma_A) and self.source_sigma_A >= 0):
            raise ValueError(
                f"source_sigma_A must be >= 0 Å, got {self.source_sigma_A!r}.")

    def to_dict(self) -> dict:
        """The probe as plain data.

        Returns
        -------
        dict
            The field names as keys, the aberrations as a dict.
        """
        d = asdict(self)
        d["aberrations"] = self.aberrations.to_dict()
        return d


def validate_pixel_size(pixel_size) -> float:
    """Check a pixel size.

    Parameters
    ----------
    pixel_size : float
        Å per pixel.

    Returns
    -------
    float
        The pixel size.

    Raises
    ------
    ValueError
        If it is missing, not a number, not finite or not positive.
    """
    if pixel_size is None:
        raise ValueError(
            "pixel size is missing: pass the pixel size in Å per pixel "
            "(field of view in Å divided by the number of pixels).")
    try:
        p = float(pixel_size)
    except (TypeError, ValueError):
        raise ValueError(f"pixel size must be a number in Å per pixel, got {pixel_size!r}.")
    if not np.isfinite(p) or p <= 0:
        raise ValueError(
            f"pixel size must be a positive number of Å per pixel, got {pixel_size!r}.")
    return p


def validate_image(image) -> np.ndarray:
    """Return ``image`` as a float64 2D array or raise a ``ValueError`` saying why not.

    Parameters
    ----------
    image : array_like
        A numeric 2D image ``[row, col]``.

    Returns
    -------
    (rows, cols) ndarray
        A float64 copy, non-finite pixels set to NaN.

    Raises
    ------
    ValueError
        If the image is not numeric or not 2D, has no finite pixel, or is
        constant.
    """
    arr = np.asarray(image)
    if arr.dtype.kind not in "biuf":
        raise ValueError(f"image must be numeric, got dtype {arr.dtype}.")
    if arr.ndim != 2:
        if arr.ndim == 3 and arr.shape[-1] in (3, 4):
            hint = "it looks like an RGB(A) picture: load the raw detector image, or pick one channel"
        elif arr.ndim == 3:
            hint = "it looks like a stack: pick one frame (e.g. image[0]) or sum the frames"
        else:
            hint = "pass a single 2D image"
        raise ValueError(f"image must be 2D [row, col], got shape {arr.shape}; {hint}.")
    arr = arr.astype(np.float64, copy=True)
    finite = np.isfinite(arr)
    if not finite.any():
        raise ValueError("image has no finite pixels (all NaN/inf): nothing to fit; check "
                         "the export (NaN marks masked pixels) and pass the recorded image.")
    vals = arr[finite]
    if np.ptp(vals) == 0:
        n_bad = int(arr.size - vals.size)
        if n_bad:
            kinds = "/".join(k for k, m in (("+inf", np.isposinf(arr)), ("-inf", np.isneginf(arr)),
                                            ("NaN", np.isnan(arr))) if m.any())
            raise ValueError(
                f"image has {n_bad} non-finite pixels ({kinds}) and all its finite pixels "
                f"are {float(vals[0]):g}: no atomic contrast is left; check the export "
                f"(saturated or overflowed pixels?) and pass the raw detector image.")
        raise ValueError(
            f"image is constant ({float(vals[0]):g} everywhere): it carries no atomic "
            f"contrast; pass the recorded image (not a blank or dark frame).")
    arr[~finite] = np.nan
    return arr


def validate_mask(mask, image: np.ndarray) -> np.ndarray | None:
    """Return a boolean mask (True = excluded) of ``image``'s shape, or None.

    Parameters
    ----------
    mask : array_like or None
        The mask, true (non-zero) = excluded.
    image : ndarray
        The image it masks (NaN pixels count as excluded).

    Returns
    -------
    bool ndarray or None
        The mask, None for no mask.

    Raises
    ------
    ValueError
        If the shapes differ or nothing is left to fit.
    """
    if mask is None:
        return None
    m = np.asarray(mask)
    if m.shape != image.shape:
        raise ValueError(
            f"mask has shape {m.shape} but the image has shape {image.shape}: "
            "draw or load the mask on the same image.")
    m = m.astype(bool)
    usable = ~m & np.isfinite(image)
    if not usable.any():
        raise ValueError(
            "the mask (together with NaN pixels) covers the whole image: "
            "nothing is left to fit; mask only the contaminated areas.")
    return m



@dataclass
class View:
    """One STEM image with what is needed to interpret it.

    The validated image is kept as float64; ``valid`` is the boolean map of
    pixels that count (not masked, finite).

    Parameters
    ----------
    image : (rows, cols) array_like
        Raw intensities (counts where available).  NaN pixels are treated as
        masked.
    pixel_size : float
        Å per pixel (square pixels).
    mask : (rows, cols) bool array_like, optional
        ``True`` = excluded from every fit.
    tilt_deg : float, optional
        Nominal sample tilt of this view (degrees).
    name : str, optional
        Free label.

    Raises
    ------
    ValueError
        If the image, mask or pixel size is unusable (:func:`validate_image`,
        :func:`validate_mask`, :func:`validate_pixel_size`).
    """

    image: np.ndarray
    pixel_size: float
    mask: np.ndarray | None = None
    tilt_deg: float = 0.0
    name: str = "view"

    def __post_init__(self):
        self.pixel_size = validate_pixel_size(self.pixel_size)
        self.image = validate_image(self.image)
        self.mask = validate_mask(self.mask, self.image)

    @property
    def shape(self) -> tuple[int, int]:
        """``(rows, cols)`` of the image."""
        return self.image.shape

    @property
    def valid(self) -> np.ndarray:
        """(rows, cols) bool: the pixels that count (finite and not masked)."""
        ok = np.isfinite(self.image)
        if self.mask is not None:
            ok &= ~self.mask
        return ok

    @property
    def field_of_view_A(self) -> tuple[float, float]:
        """(height, width) in Å."""
        return (self.shape[0] * self.pixel_size, self.shape[1] * self.pixel_size)


@dataclass
class FitTrace:
    """Error σ after each recorded step; ``phase`` says which process made it.

    Phases: ``"init"``, ``"structure"`` (stochastic add/move/remove),
    ``"aberration"`` (stochastic aberration moves), ``"refine"`` (joint
    gradient refinement).

    Parameters
    ----------
    step : list of int, optional
        The step of each record.
    sigma : list of float, optional
        The error σ after it.
    phase : list of str, optional
        The phase that made it.
    n_atoms : list of int, optional
        Atoms in the model then.
    time_s : list of float, optional
        Time since the start, seconds.
    """

    step: list = field(default_factory=list)
    sigma: list = field(default_factory=list)
    phase: list = field(default_factory=list)
    n_atoms: list = field(default_factory=list)
    time_s: list = field(default_factory=list)

    def record(self, step, sigma, phase, n_atoms, time_s):
        """Append one record.

        Parameters
        ----------
        step : int
            The step.
        sigma : float
            The error σ.
        phase : str
            The phase.
        n_atoms : int
            Atoms in the model.
        time_s : float
            Time since the start, seconds.
        """
        self.step.append(int(step))
        self.sigma.append(float(sigma))
        self.phase.append(str(phase))
        self.n_atoms.append(int(n_atoms))
        self.time_s.append(float(time_s))

    def to_dict(self) -> dict:
        """The trace as plain data.

        Returns
        -------
        dict
            The five lists by field name.
        """
        return asdict(self)


@dataclass
class Model2D:
    """The 2D atom model fitted to one view.

    Parameters
    ----------
    positions : (N, 2) ndarray
        ``(x, y)`` in Å.
    intensities : (N,) ndarray
        Integrated counts scattered by each atom (the image of an atom
        integrates to its intensity).
    uncertainties : (N, 2) ndarray
        Cramér–Rao standard deviations of ``(x, y)`` in Å.
    Z : (N,) int ndarray
        Atomic numbers.
    probe : ProbeParams
        The fitted probe.
    background : float
        Fitted constant background (counts per pixel).
    scale : float
        Median intensity per atom divided by ``Z**gamma``.
    pixel_size : float
        The view's pixel size, Å.
    image_shape : tuple of int
        ``(rows, cols)`` of the view's image.
    aberration_uncertainty : dict, optional
        Standard deviation of each Cartesian aberration component (keys of
        ``ABERRATION_KEYS`` and ``source_sigma_A``), Å.
    sigma : float, optional
        Final error (noise-model deviance or sum of squares).
    trace : FitTrace, optional
        The error after each recorded step.
    params : dict, optional
        Every parameter used, for the record.
    runtime_s : float, optional
        Wall time of the fit, seconds.
    """

    positions: np.ndarray
    intensities: np.ndarray
    uncertainties: np.ndarray
    Z: np.ndarray
    probe: ProbeParams
    background: float
    scale: float
    pixel_size: float
    image_shape: tuple
    aberration_uncertainty: dict = field(default_factory=dict)
    sigma: float = float("nan")
    trace: FitTrace = field(default_factory=FitTrace)
    params: dict = field(default_factory=dict)
    runtime_s: float = 0.0

    @property
    def n_atoms(self) -> int:
        """Number of atoms."""
        return int(len(self.positions))

    @property
    def positions_px(self) -> np.ndarray:
        """(N, 2) ``(col, row)`` in pixels."""
        return self.positions / self.pixel_size


@dataclass
class ViewGeometry:
    """How one view sees the sample: ``p = s·Rot(ψ)·P(R_u(β) r) + t``
    (see :mod:`napari_grain3d.core.geometry`).  Degrees and Å.

    Parameters
    ----------
    tilt_deg : float
        The tilt β, degrees.
    axis_deg : float
        The tilt-axis angle φ, degrees from +x toward +y.
    rotation_deg : float, optional
        The in-plane rotation ψ, degrees.
    scale : float, optional
        The magnification s.
    shift_A : tuple of float, optional
        The shift t, Å.
    """

    tilt_deg: float
    axis_deg: float
    rotation_deg: float = 0.0
    scale: float = 1.0
    shift_A: tuple = (0.0, 0.0)

    def matrix(self) -> np.ndarray:
        """The 2×3 linear part of the projection.

        Returns
        -------
        (2, 3) ndarray
            ``s·Rot(ψ)·P R_u(β)`` (:func:`~napari_grain3d.core.geometry.view_matrix`).
        """
        from .geometry import view_matrix

        return view_matrix(self.tilt_deg, self.axis_deg, self.rotation_deg, self.scale)

    def project(self, positions) -> np.ndarray:
        """Project positions in the sample frame into this view.

        Parameters
        ----------
        positions : (N, 3) array_like
            ``(x, y, z)`` in Å.

        Returns
        -------
        (N, 2) ndarray
            ``(x, y)`` in Å in this view.
        """
        return np.asarray(positions, float) @ self.matrix().T + np.asarray(self.shift_A, float)

    def to_dict(self) -> dict:
        """The geometry as plain data.

        Returns
        -------
        dict
            The field names as keys, ``shift_A`` a list.
        """
        d = asdict(self)
        d["shift_A"] = [float(v) for v in self.shift_A]
        return d


@dataclass
class Model3D:
    """The 3D atom model reconstructed from two or more views.

    Parameters
    ----------
    positions : (N, 3) ndarray
        ``(x, y, z)`` Å in the sample frame at zero tilt, x/y aligned with
        view 1 (with β1 = 0 an atom's x, y are where it sits in view 1); the
        mean height is 0, and in the ``"level"`` gauge also the heights'
        least-squares plane (see :mod:`napari_grain3d.core.reconstruct`).
    uncertainties : (N, 3) ndarray
        Standard deviations of ``(x, y, z)`` in Å (the two-view Cramér–Rao
        limit from both 2D fits).
    Z : (N,) int ndarray
        Atomic numbers.
    indices : (N, K) int array_like
        The atom's index in each view's 2D model (−1 where that view does not
        have it, e.g. an atom added in 3D); ``index1`` and ``index2``
        (read-only) are its first two columns.
    bonds : (M, 2) int ndarray
        Bonds between model atoms: view 1's network, at atoms view 1 lacks
        the other views' (each through its own index), and the added atoms'
        nearest neighbours; only those shorter than 2 Å in 3D
        (``params["n_bonds_dropped_over_max_A"]`` counts the rest).
    geometries : list of ViewGeometry
        The refined geometry of every view (K ≥ 2); ``geometry1`` and
        ``geometry2`` (read-only) are the first two.
    probes : list of ProbeParams, optional
        Per view, the probe after the image phase.
    backgrounds : list of float, optional
        Per view, the background after the image phase.
    scales : list of float, optional
        Per view, the intensity scale after the image phase.
    trace1 : FitTrace, optional
        σ trace of phase 1 (χ² of projected against 2D positions).
    trace2 : FitTrace, optional
        σ trace of phase 2 (summed image error of the views).
    residuals : Residuals, optional
        Per view, final position and image residuals (:mod:`.results`).
    timings_s : Timings, optional
        Wall time of each step, seconds (:mod:`.results`).
    params : dict, optional
        Every parameter used.
    warnings : list of str, optional
        What a user should know.
    runtime_s : float, optional
        Wall time of the reconstruction, seconds.

    Raises
    ------
    ValueError
        Unless ``indices`` has one column per geometry and there are at
        least two.
    """

    positions: np.ndarray
    uncertainties: np.ndarray
    Z: np.ndarray
    indices: np.ndarray
    bonds: np.ndarray
    geometries: list
    probes: list = field(default_factory=list)
    backgrounds: list = field(default_factory=list)
    scales: list = field(default_factory=list)
    trace1: FitTrace = field(default_factory=FitTrace)
    trace2: FitTrace = field(default_factory=FitTrace)
    residuals: Residuals = field(default_factory=Residuals)
    timings_s: Timings = field(default_factory=Timings)
    params: dict = field(default_factory=dict)
    warnings: list = field(default_factory=list)
    runtime_s: float = 0.0

    def __post_init__(self):
        self.indices = np.asarray(self.indices, int).reshape(-1, max(len(self.geometries), 1))
        if self.indices.shape[1] != len(self.geometries) or len(self.geometries) < 2:
            raise ValueError(f"a Model3D needs an index column and a geometry per view (at "
                             f"least two): got {self.indices.shape[1]} columns and "
                             f"{len(self.geometries)} geometries")

    # the pair form, read-only: views 1 and 2
    @property
    def index1(self) -> np.ndarray:
        """(N,) the atom's index in view 1's 2D model (−1: not there)."""
        return self.indices[:, 0]

    @property
    def index2(self) -> np.ndarray:
        """(N,) the atom's index in view 2's 2D model (−1: not there)."""
        return self.indices[:, 1]

    @property
    def geometry1(self) -> ViewGeometry:
        """View 1's refined geometry."""
        return self.geometries[0]

    @property
    def geometry2(self) -> ViewGeometry:
        """View 2's refined geometry."""
        return self.geometries[1]

    @property
    def n_atoms(self) -> int:
        """Number of atoms."""
        return int(len(self.positions))

    @property
    def n_views(self) -> int:
        """Number of views K."""
        return len(self.geometries)

    def projected(self, view: int) -> np.ndarray:
        """The atoms projected into one view under its refined geometry.

        Parameters
        ----------
        view : int
            The view, 1 … K.

        Returns
        -------
        (N, 2) ndarray
            ``(x, y)`` in Å in that view.

        Raises
        ------
        ValueError
            If there is no such view.
        """
        if not 1 <= view <= self.n_views:
            raise ValueError(f"view must be 1 … {self.n_views}, got {view}")
        return self.geometries[view - 1].project(self.positions)
