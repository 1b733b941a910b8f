"""The aberrated STEM probe and the image footprint of one atom.

Aberration function (Krivanek notation, small-angle, ``α = λ|k|``,
``φ = atan2(k_y, k_x)`` measured from +x toward +y in the image frame)::

    χ(k) = 2π/λ · [ ½ C10 α²
                  + ½ C12 α² cos 2(φ − φ12)
                  + ⅓ C21 α³ cos (φ − φ21)
                  + ⅓ C23 α³ cos 3(φ − φ23)
                  + ¼ C30 α⁴ ]

and the probe wave is ``ψ(r) = F⁻¹[A(k) exp(−i χ(k))]`` with ``A`` the
aperture (``α ≤ semi-angle``).  Sign conventions: a positive C10 has the same
sign as a positive C30, so with C30 > 0 the Scherzer (optimal) focus is at
negative C10; C10 < 0 is underfocus (abTEM's ``defocus = −C10``).

The image of one atom is the probe intensity ``|ψ|²`` convolved with a
Gaussian of standard deviation ``source_sigma_A`` (the finite source size),
normalised to unit integral before being cut to a disc of ``radius`` pixels
with a one-pixel cosine taper (so the footprint vanishes smoothly and moving an
atom changes the image continuously).  That footprint is tabulated on a grid
``oversample`` times finer than the image pixels; it is band-limited, so the
table is evaluated exactly from the probe's spectrum and then interpolated
bilinearly (interpolation error below 1e-3 of the peak at the default
``oversample = 8``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy import fft as sfft

from .types import ABERRATION_KEYS, ProbeParams

__all__ = ["wavelength_A", "chi", "probe_wave", "FootprintTable", "footprint_table"]

# Cartesian aberration components refined by the fit, then the source size.
PROBE_PARAM_KEYS = ABERRATION_KEYS + ("source_sigma_A",)


def wavelength_A(voltage_kv: float) -> float:
    """Relativistic electron wavelength for an acceleration voltage.

    Parameters
    ----------
    voltage_kv : float
        Acceleration voltage in kV (> 0).

    Returns
    -------
    float
        The wavelength λ in Å.

    Raises
    ------
    ValueError
        If ``voltage_kv`` is not positive.
    """
    if not voltage_kv > 0:
        raise ValueError(f"voltage must be > 0 kV, got {voltage_kv!r}")
    # h c = 12.3984 keV·Å, m c² = 510.999 keV
    return 12.398419843 / math.sqrt(voltage_kv * (2 * 510.99895 + voltage_kv))


def _basis(kx, ky, lam):
    """∂χ/∂c for each Cartesian aberration component (rad/Å), plus C30's basis."""
    k2 = kx * kx + ky * ky
    alpha = lam * np.sqrt(k2)
    phi = np.arctan2(ky, kx)
    pre = 2 * np.pi / lam
    a2, a3 = alpha**2, alpha**3
    out = [
        pre * 0.5 * a2,                      # C10
        pre * 0.5 * a2 * np.cos(2 * phi),    # C12a
        pre * 0.5 * a2 * np.sin(2 * phi),    # C12b
        pre / 3 * a3 * np.cos(phi),          # C21a
        pre / 3 * a3 * np.sin(phi),          # C21b
        pre / 3 * a3 * np.cos(3 * phi),      # C23a
        pre / 3 * a3 * np.sin(3 * phi),      # C23b
    ]
    c30 = pre * 0.25 * alpha**4
    return out, c30


def chi(kx, ky, probe: ProbeParams):
    """Aberration phase χ at spatial frequencies ``kx, ky``.

    Parameters
    ----------
    kx, ky : array_like
        Spatial frequencies in 1/Å (broadcast against each other).
    probe : ProbeParams
        Voltage and aberrations of the probe.

    Returns
    -------
    ndarray
        χ in radians, of the broadcast shape of ``kx`` and ``ky``.
    """
    lam = wavelength_A(probe.voltage_kv)
    basis, c30 = _basis(np.asarray(kx, float), np.asarray(ky, float), lam)
    v = probe.aberrations.to_vector()
    out = probe.aberrations.C30 * c30
    for c, b in zip(v, basis):
        out = out + c * b
    return out


@lru_cache(maxsize=8)
def _grid(n: int, d: float, lam: float):
    """The probe's frequency grid and χ's basis on it, computed once per grid
    (a fit builds its footprint table some 80 times on the same grid)."""
    k = sfft.fftfreq(n, d)
    kx, ky = np.meshgrid(k, k)
    basis, c30 = _basis(kx, ky, lam)
    for a in (k, kx, ky, c30, *basis):
        a.setflags(write=False)
    return k, kx, ky, basis, c30


def _chi_on(basis, c30, probe: ProbeParams):
    """χ from a precomputed basis (the same sums, in the same order, as :func:`chi`)."""
    v = probe.aberrations.to_vector()
    out = probe.aberrations.C30 * c30
    for c, b in zip(v, basis):
        out = out + c * b
    return out


def _probe_grid(probe: ProbeParams, pixel_size: float, min_extent_A: float):
    """Real-space grid for the probe: fine enough that |ψ|² is not aliased."""
    lam = wavelength_A(probe.voltage_kv)
    k_ap = probe.semiangle_mrad * 1e-3 / lam
    d_max = 1.0 / (4.4 * k_ap)           # Nyquist of |ψ|² (band 2 k_ap) with margin
    n_sub = max(1, math.ceil(pixel_size / d_max))
    d = pixel_size / n_sub
    n = sfft.next_fast_len(int(math.ceil(min_extent_A / d)))
    return lam, k_ap, d, n_sub, n


def probe_wave(probe: ProbeParams, spacing_A: float, n: int) -> np.ndarray:
    """Probe wavefunction on an ``n × n`` grid (centred at index 0, FFT order).

    Parameters
    ----------
    probe : ProbeParams
        Voltage, aperture semi-angle and aberrations.
    spacing_A : float
        Grid spacing in Å.
    n : int
        Grid size (points per side).

    Returns
    -------
    (n, n) complex ndarray
        ``ψ(r) = F⁻¹[A(k) exp(−i χ(k))]`` indexed ``[row, col]``, unnormalised.
    """
    lam = wavelength_A(probe.voltage_kv)
    k = sfft.fftfreq(n, spacing_A)
    kx, ky = np.meshgrid(k, k)  # [row=ky, col=kx]
    aperture = lam * np.hypot(kx, ky) <= probe.semiangle_mrad * 1e-3
    return sfft.ifft2(aperture * np.exp(-1j * chi(kx, ky, probe)))


@dataclass
class FootprintTable:
    """Tabulated image of one atom of unit intensity, in image-pixel units.

    ``T[ty, tx]`` is the footprint at offset ``u = t / oversample − (radius + 1)``
    pixels from the atom (``ty`` along rows, ``tx`` along columns); ``Tx``/``Ty``
    its exact derivatives with respect to the offset (per pixel).  With
    ``derivatives=True`` it also carries what is needed for derivatives with
    respect to ``PROBE_PARAM_KEYS`` (the Cartesian aberrations, then
    ``source_sigma_A``).  Built by :func:`footprint_table`.

    Parameters
    ----------
    T : (nt, nt) ndarray
        The footprint, ``nt = (2 radius + 2) oversample + 1``.
    Tx, Ty : (nt, nt) ndarray
        Its derivatives with respect to the column and row offset (per pixel).
    oversample : int
        Table points per image pixel.
    radius : int
        Footprint radius in image pixels.
    pixel_size : float
        Image pixel size in Å.
    probe : ProbeParams
        The probe the table was built for.

    Other Parameters
    ----------------
    _E, _dspec, _window : ndarray or None, optional
        Internal pieces of the probe-parameter derivatives (the Fourier
        evaluation matrix, the derivative spectra and the taper), set by
        :func:`footprint_table` with ``derivatives=True``.
    """

    T: np.ndarray
    Tx: np.ndarray
    Ty: np.ndarray
    oversample: int
    radius: int
    pixel_size: float
    probe: ProbeParams
    # Pieces kept for the derivative tables w.r.t. the probe parameters.
    _E: np.ndarray | None = None
    _dspec: np.ndarray | None = None
    _window: np.ndarray | None = None

    @property
    def peak(self) -> float:
        """Maximum of the footprint ``T``."""
        return float(self.T.max())

    @property
    def has_derivatives(self) -> bool:
        """Whether the table was built with the probe-parameter derivatives."""
        return self._dspec is not None

    def probe_derivative_tables(self) -> np.ndarray:
        """``∂T/∂p`` for each probe parameter ``p`` of ``PROBE_PARAM_KEYS``.

        Returns
        -------
        (P, nt, nt) ndarray
            One table per parameter, in the order of ``PROBE_PARAM_KEYS``
            (the Cartesian aberrations, then ``source_sigma_A``).

        Raises
        ------
        RuntimeError
            If the table was built without derivatives.
        """
        if self._dspec is None:
            raise RuntimeError("table built without probe derivatives")
        E = self._E
        return np.array([self._window * np.real(E @ s @ E.T) for s in self._dspec])


def footprint_table(probe: ProbeParams, pixel_size: float, radius_A: float = 2.5,
                    oversample: int = 8, derivatives: bool = False) -> FootprintTable:
    """Build the tabulated footprint of one atom for ``probe`` at ``pixel_size``.

    Parameters
    ----------
    probe : ProbeParams
        Voltage, aperture, aberrations and source size.
    pixel_size : float
        Image pixel size in Å.
    radius_A : float, optional
        Footprint radius in Å (at least 2 pixels); intensity beyond it (the
        far Airy tails) is left to the fitted background.
    oversample : int, optional
        Table points per image pixel.
    derivatives : bool, optional
        Also keep derivatives with respect to the probe parameters (needed
        for gradients and uncertainties of the aberrations).

    Returns
    -------
    FootprintTable
        The footprint and its position derivatives.
    """
    radius = max(2, int(math.ceil(radius_A / pixel_size)))
    extent = max(40.0, 4 * (radius + 1) * pixel_size)
    lam, k_ap, d, n_sub, n = _probe_grid(probe, pixel_size, extent)

    k, kx, ky, grid_basis, grid_c30 = _grid(n, d, lam)
    k2 = kx * kx + ky * ky
    aperture = (lam * np.sqrt(k2) <= probe.semiangle_mrad * 1e-3).astype(float)
    phase = np.exp(-1j * _chi_on(grid_basis, grid_c30, probe))
    psi = sfft.ifft2(aperture * phase)
    norm = 1.0 / np.sum(np.abs(psi) ** 2)          # unit integral (probe grid)
    blur = np.exp(-2 * np.pi**2 * probe.source_sigma_A**2 * k2)

    band = np.nonzero(np.abs(k) <= 2 * k_ap * 1.0001)[0]
    kb = k[band]
    spec = (sfft.fft2(np.abs(psi) ** 2 * norm) * blur)[np.ix_(band, band)]

    nt = (2 * radius + 2) * oversample + 1
    u_px = np.arange(nt) / oversample - (radius + 1)
    E = np.exp(2j * np.pi * np.outer(u_px * pixel_size, kb))   # (nt, K)
    scale = n_sub**2 / n**2                       # inverse-FFT norm, per image pixel

    def to_table(s):
        return np.real(E @ s @ E.T) * scale

    T0 = to_table(spec)
    kxb = 2j * np.pi * kb[None, :] * pixel_size   # d/du_x (per pixel), columns
    kyb = 2j * np.pi * kb[:, None] * pixel_size
    T0x = to_table(spec * kxb)
    T0y = to_table(spec * kyb)

    uy, ux = np.meshgrid(u_px, u_px, indexing="ij")
    r = np.hypot(ux, uy)
    t = np.clip(r - radius, 0.0, 1.0)
    W = 0.5 * (1 + np.cos(np.pi * t))
    dWdr = np.where((r > radius) & (r < radius + 1), -0.5 * np.pi * np.sin(np.pi * t), 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        rx = np.where(r > 0, ux / r, 0.0)
        ry = np.where(r > 0, uy / r, 0.0)
    T = W * T0
    Tx = W * T0x + dWdr * rx * T0
    Ty = W * T0y + dWdr * ry * T0

    table = FootprintTable(T=T, Tx=Tx, Ty=Ty, oversample=oversample, radius=radius,
                           pixel_size=pixel_size, probe=probe)
    if derivatives:
        dspecs = []
        for b in grid_basis:
            dpsi = sfft.ifft2(aperture * phase * (-1j * b))
            dI = 2 * np.real(np.conj(psi) * dpsi) * norm
            dspecs.append((sfft.fft2(dI) * blur)[np.ix_(band, band)])
        dblur = -4 * np.pi**2 * probe.source_sigma_A * k2[np.ix_(band, band)]
        dspecs.append(spec * dblur)
        table._dspec = np.array(dspecs) * scale
        table._E, table._window = E, W
    return table
