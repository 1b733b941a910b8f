"""The fast image model (atom image convolved with the probe) and synthetic data.

An image is ``I(r) = b + Σ_j a_j T(r − r_j)`` with ``T`` the tabulated atom
footprint of :mod:`napari_grain3d.core.probe` evaluated at each atom's exact
sub-pixel position, and ``a_j = scale · Z_j**gamma`` (or a fitted per-atom
intensity).  This is the paper's "zero-filled image with non-zero pixel values
on the atomic positions, convolved with the probe", with the delta functions
placed off-grid instead of rounded to the nearest pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import kernels
from .constants import FOOTPRINT_RADIUS_A, GAMMA_Z
from .geometry import project
from .probe import FootprintTable, footprint_table
from .structures import Structure
from .types import ProbeParams, View

__all__ = ["render", "simulate_image", "SyntheticView", "synthetic_view"]

GAMMA_DEFAULT = GAMMA_Z
RENDER_SPLIT_ABOVE = 200   # atoms above which a render is split over the threads


def render(shape, positions_px, amplitudes, table: FootprintTable, background=0.0, T=None):
    """Model image of atoms with integrated intensities ``amplitudes`` on a
    constant ``background``.

    Parameters
    ----------
    shape : tuple of int
        ``(rows, cols)`` of the image.
    positions_px : (N, 2) array_like
        Atom positions ``(col, row)`` in pixels.
    amplitudes : float or (N,) array_like
        Integrated intensity of each atom (broadcast to N).
    table : FootprintTable
        The tabulated atom footprint (its grid, oversampling and radius).
    background : float, optional
        Constant added to every pixel.
    T : (nt, nt) or (K, nt, nt) array_like, optional
        Render this function, tabulated on the table's grid, instead of the
        footprint (a derivative table, say); a stack of K such tables gives
        K images.

    Returns
    -------
    ndarray
        The image, of shape ``shape`` or ``(K, rows, cols)`` for a stack ``T``.
    """
    T = table.T if T is None else np.asarray(T, float)
    img = np.full(T.shape[:-2] + tuple(shape), float(background))
    pos = np.ascontiguousarray(positions_px, dtype=np.float64).reshape(-1, 2)
    amp = np.ascontiguousarray(np.broadcast_to(amplitudes, (len(pos),)), dtype=np.float64)
    if len(pos) and T.ndim == 3:
        kernels.render_stack_into(img, pos, amp, np.ascontiguousarray(T), table.oversample,
                                   table.radius)
    elif len(pos) > RENDER_SPLIT_ABOVE:
        kernels.render_chunks_into(img, pos, amp, T, table.oversample, table.radius,
                                    kernels.N_CHUNKS)
    elif len(pos):
        kernels.render_into(img, pos, amp, T, table.oversample, table.radius)
    return img


def simulate_image(positions_A, shape, pixel_size, probe: ProbeParams | None = None,
                   Z=6, scale=1.0, gamma=GAMMA_DEFAULT, background=0.0,
                   radius_A=FOOTPRINT_RADIUS_A, table=None):
    """Noise-free image of atoms at ``positions_A``.

    Parameters
    ----------
    positions_A : (N, 2) array_like
        Atom positions ``(x, y)`` in Å.
    shape : tuple of int
        ``(rows, cols)`` of the image.
    pixel_size : float
        Pixel size in Å.
    probe : ProbeParams, optional
        The probe (default ``ProbeParams()``); unused if ``table`` is given.
    Z : int or (N,) array_like, optional
        Atomic numbers.
    scale : float, optional
        Intensity of an atom is ``scale · Z**gamma``.
    gamma : float, optional
        Contrast exponent γ.
    background : float, optional
        Constant added to every pixel.
    radius_A : float, optional
        Footprint radius in Å; unused if ``table`` is given.
    table : FootprintTable, optional
        A footprint table built already for this probe and pixel size.

    Returns
    -------
    ndarray
        The image, of shape ``shape``.
    """
    probe = probe or ProbeParams()
    table = table or footprint_table(probe, pixel_size, radius_A)
    pos = np.asarray(positions_A, float).reshape(-1, 2) / pixel_size
    amp = scale * np.broadcast_to(np.asarray(Z, float), (len(pos),)) ** gamma
    return render(shape, pos, amp, table, background)


@dataclass
class SyntheticView:
    """A noisy synthetic image with its ground truth (see :func:`synthetic_view`).

    Parameters
    ----------
    view : View
        The noisy image with its pixel size and tilt.
    truth_px : (N, 2) ndarray
        ``(col, row)`` in pixels of every atom that images (within a
        footprint of the field).
    truth_A : (N, 2) ndarray
        The same in Å, ``(x, y)``.
    amplitudes : (N,) ndarray
        Integrated counts of each atom.
    expected : ndarray
        The noise-free image.
    probe : ProbeParams
        The probe imaged with.
    background : float
        Background counts per pixel.
    structure : Structure
        The imaged structure.
    params : dict
        The simulation's settings (shape, pixel size, tilt, dose, seed, probe ...).
    """

    view: View
    truth_px: np.ndarray        # (N, 2) (col, row) of every atom that images
    truth_A: np.ndarray         # same in Å
    amplitudes: np.ndarray      # integrated counts per atom
    expected: np.ndarray        # the noise-free image
    probe: ProbeParams
    background: float
    structure: Structure
    params: dict


def synthetic_view(structure: Structure, shape=(512, 512), pixel_size=80.0 / 512,
                   probe: ProbeParams | None = None, tilt_deg=0.0, axis_deg=0.0,
                   shift_A=(0.0, 0.0), rotation_deg=0.0, scale=1.0,
                   peak_counts=15.0, background=3.0,
                   gamma=GAMMA_DEFAULT, radius_A=FOOTPRINT_RADIUS_A, seed=0, noise="poisson",
                   name=None) -> SyntheticView:
    """Image ``structure`` at a sample tilt with counting noise.

    The geometry is that of :mod:`napari_grain3d.core.geometry`.  Atoms
    anywhere within a footprint of the field contribute, so the edges are
    realistic.

    Parameters
    ----------
    structure : Structure
        The atoms to image (positions in Å).
    shape : tuple of int, optional
        ``(rows, cols)`` of the image.
    pixel_size : float, optional
        Pixel size in Å.
    probe : ProbeParams, optional
        The probe (default ``ProbeParams()``).
    tilt_deg, axis_deg : float, optional
        Sample tilt and tilt-axis angle (+x toward +y) in degrees.
    shift_A : (2,) array_like, optional
        The view's shift in Å.
    rotation_deg, scale : float, optional
        The view's in-plane rotation (degrees) and magnification.
    peak_counts : float, optional
        The dose: a carbon atom's footprint peaks that many counts above
        ``background``.
    background : float, optional
        Background counts per pixel.
    gamma, radius_A : float, optional
        Contrast exponent γ (intensity ∝ ``Z**gamma``) and footprint radius (Å).
    seed : int, optional
        Seed of the noise.
    noise : {"poisson", "none"}, optional
        Poisson counting noise, or the noise-free image.
    name : str, optional
        The view's name (default ``"tilt <tilt>°"``).

    Returns
    -------
    SyntheticView
        The image as a :class:`View` with its ground truth.

    Raises
    ------
    ValueError
        If ``noise`` is neither ``"poisson"`` nor ``"none"``.
    """
    probe = probe or ProbeParams()
    table = footprint_table(probe, pixel_size, radius_A)
    xy = project(structure.positions, tilt_deg, axis_deg, shift_A, rotation_deg, scale)
    px = xy / pixel_size
    r = table.radius + 1
    inside = ((px[:, 0] > -r) & (px[:, 0] < shape[1] - 1 + r)
              & (px[:, 1] > -r) & (px[:, 1] < shape[0] - 1 + r))
    px = px[inside]
    Zs = structure.Z[inside].astype(float)
    amp = peak_counts / table.peak * (Zs / 6.0) ** gamma
    expected = render(shape, px, amp, table, background)
    rng = np.random.default_rng(seed)
    if noise == "poisson":
        img = rng.poisson(expected).astype(float)
    elif noise == "none":
        img = expected.copy()
    else:
        raise ValueError(f"noise must be 'poisson' or 'none', got {noise!r}")
    view = View(img, pixel_size, tilt_deg=tilt_deg, name=name or f"tilt {tilt_deg:g}°")
    params = dict(shape=list(shape), pixel_size=pixel_size, tilt_deg=tilt_deg,
                  axis_deg=axis_deg, shift_A=list(shift_A), rotation_deg=rotation_deg,
                  scale=scale, peak_counts=peak_counts,
                  background=background, gamma=gamma, radius_A=radius_A, seed=seed,
                  probe=probe.to_dict())
    return SyntheticView(view, px, px * pixel_size, amp, expected, probe, background,
                         structure, params)
