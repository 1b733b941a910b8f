"""Pixel-size calibration on graphene's own lattice.

Graphene's reciprocal lattice has its {100} spots at 1/2.13 Å⁻¹ and its {110}
spots at 1/1.23 Å⁻¹ (lattice constant 2.46 Å).  Their positions in the image's
Fourier transform measure the pixel size, whatever the field of view the
microscope reported.  A view tilted by β about an in-plane axis φ shows the
sheet compressed by cos β across the axis, so its spots sit further out across
the axis: the measurement undoes that foreshortening with the known tilt and
fits the lattice metric (all directions), not only a radius.  Both lattices of
a grain boundary have the same spacing, so every spot counts.

The spots are found on a zero-padded FFT of the windowed image and then
refined to a fraction of a Fourier bin by maximising the image's Fourier
amplitude at continuous frequencies.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np
from scipy import ndimage as ndi

from .structures import A_GRAPHENE

__all__ = ["LatticeCalibration", "measure_lattice", "choose_pixel_size"]

D100_A = A_GRAPHENE * math.sqrt(3) / 2      # 2.13 Å
D110_A = A_GRAPHENE / 2                     # 1.23 Å
# The {100} ring is searched for pixel sizes 0.77–1.30× the given one: inside
# that range the {110} ring (√3 further out) cannot be mistaken for it.
_SEARCH = (0.77, 1.30)


@dataclass
class LatticeCalibration:
    """What the lattice says about the pixel size.

    Parameters
    ----------
    given_pixel_size_A : float
        The pixel size the measurement started from (Å/pixel).
    pixel_size_A : float, optional
        The measured pixel size (Å/pixel), ``nan`` when no lattice was found.
    uncertainty_A : float, optional
        Its standard error (Å/pixel).
    method : str, optional
        How it was measured, in words.
    ok : bool, optional
        Whether a lattice was found.
    n_spots_100, n_spots_110 : int, optional
        Refined spots used (one per Friedel pair).
    n_lattices : int, optional
        Lattices (orientations) seen; two at a grain boundary.
    orientations_deg : list of float, optional
        In-plane orientation of each lattice (degrees, mod 60).
    tilt_deg, axis_deg : float, optional
        The tilt whose foreshortening was undone (degrees).
    measured_compression, measured_compression_axis_deg : float, optional
        The free fit of the lattice metric: the ratio of the shortest to the
        longest spacing scale (cos β for a tilted flat sheet, 1 for β = 0)
        and the direction of the compression, degrees from +x toward +y.  A
        value far from cos β points to a wrong tilt or scan distortion.
    principal_pixel_sizes_A : list of float, optional
        The pixel sizes (Å/pixel) implied along the uncompressed and the
        compressed direction of that free fit (tilt not undone).
    metric_px : list, optional
        That free fit's metric ``G`` (2×2, (x, y) order, Å⁻²·px²): a spot at
        ``k`` cycles/pixel has spacing ``d`` with ``kᵀ G k = 1/d²``.
    compression_uncertainty : float, optional
        Standard error of ``measured_compression`` (from the scatter of the
        spots about the fitted metric).
    spots : list, optional
        Per spot ``(kx, ky)`` in cycles/pixel, its order (100 or 110), the
        pixel size it alone implies and its strength over the noise.
    message : str, optional
        One line for the terminal.
    """

    given_pixel_size_A: float
    pixel_size_A: float = float("nan")
    uncertainty_A: float = float("nan")
    method: str = ""
    ok: bool = False
    n_spots_100: int = 0
    n_spots_110: int = 0
    n_lattices: int = 0
    orientations_deg: list = field(default_factory=list)
    tilt_deg: float = 0.0
    axis_deg: float = 0.0
    measured_compression: float = float("nan")
    measured_compression_axis_deg: float = float("nan")
    principal_pixel_sizes_A: list = field(default_factory=list)
    metric_px: list = field(default_factory=list)
    compression_uncertainty: float = float("nan")
    spots: list = field(default_factory=list)
    message: str = ""

    @property
    def relative_difference(self) -> float:
        """(measured − given) / given."""
        return self.pixel_size_A / self.given_pixel_size_A - 1.0

    def to_dict(self) -> dict:
        """The fields as plain JSON.

        Returns
        -------
        dict
            The fields and ``relative_difference`` (None without a lattice).
        """
        d = asdict(self)
        d["relative_difference"] = self.relative_difference if self.ok else None
        return d


def _foreshortening(tilt_deg: float, axis_deg: float) -> np.ndarray:
    """2×2 ``M`` taking the flat sheet to the image: 1 along the axis, cos β across."""
    phi = math.radians(axis_deg)
    u = np.array([math.cos(phi), math.sin(phi)])
    v = np.array([-u[1], u[0]])
    return np.outer(u, u) + math.cos(math.radians(tilt_deg)) * np.outer(v, v)


def _prepared(image, mask, sigma_px):
    """Zero-mean, windowed image; masked/NaN pixels carry the mean (no edges)."""
    img = np.asarray(image, float)
    valid = np.isfinite(img)
    if mask is not None:
        valid &= ~np.asarray(mask, bool)
    if valid.sum() < 64:
        raise ValueError("too few valid pixels to measure the lattice")
    out = np.where(valid, img, 0.0)
    out = np.where(valid, out - out[valid].mean(), 0.0)
    # remove slow background so that its leakage does not sit under the spots
    w = ndi.gaussian_filter(valid.astype(float), sigma_px)
    with np.errstate(invalid="ignore", divide="ignore"):
        sm = ndi.gaussian_filter(out, sigma_px) / w
    out = np.where(valid, out - np.nan_to_num(sm), 0.0)
    ny, nx = out.shape
    win = np.outer(_tukey(ny), _tukey(nx))
    return out * win


def _tukey(n, alpha=0.5):
    """Flat in the middle, cosine edges: more of the lattice counts than under a
    Hann window, and the field's edges still do not ring across the spots."""
    x = np.linspace(0.0, 1.0, n)
    w = np.ones(n)
    edge = x < alpha / 2
    w[edge] = 0.5 * (1 - np.cos(2 * np.pi * x[edge] / alpha))
    w[::-1][edge] = w[edge]
    return w


class _Fourier:
    """|F(k)|² of an image at continuous frequencies (cycles/pixel)."""

    def __init__(self, img):
        self.img = img
        self.r = np.arange(img.shape[0])
        self.c = np.arange(img.shape[1])

    def power(self, k):
        return float(self.power_grid([k[0]], [k[1]])[0, 0])

    def power_grid(self, kx, ky):
        """|F|² on the grid ``kx`` × ``ky`` (len(ky), len(kx)): one pass over
        the image for all columns' frequencies together."""
        ec = np.exp(-2j * np.pi * np.outer(self.c, kx))
        er = np.exp(-2j * np.pi * np.outer(ky, self.r))
        return np.abs(er @ (self.img @ ec)) ** 2

    def refine(self, k0, step, rounds=4):
        """Peak of |F|² near ``k0``: a quadratic through 3×3 samples of log |F|²,
        recentred and narrowed each round (to ~1/100 of a bin)."""
        k = np.asarray(k0, float).copy()
        h = step
        d = np.array([-1.0, 0.0, 1.0])
        A = np.array([[1, x, y, x * x, x * y, y * y] for y in d for x in d])
        for _ in range(rounds):
            z = np.log(np.maximum(self.power_grid(k[0] + h * d, k[1] + h * d), 1e-300)).ravel()
            c = np.linalg.lstsq(A, z, rcond=None)[0]
            H = np.array([[2 * c[3], c[4]], [c[4], 2 * c[5]]])
            if np.all(np.linalg.eigvalsh(H) < 0):
                dk = np.clip(-np.linalg.solve(H, c[1:3]), -1.5, 1.5)
            else:                       # not a maximum yet: climb to the best sample
                dk = np.array([d[np.argmax(z) % 3], d[np.argmax(z) // 3]])
            k = k + h * dk
            h *= 0.3
        return k, self.power(k)


def _half_plane(k):
    """The Friedel mate with ky > 0 (or ky = 0, kx > 0)."""
    return -k if (k[1] < 0 or (k[1] == 0 and k[0] < 0)) else k


def _with_partners(spots, M, tol_deg=4.0, tol_rel=0.06):
    """The {100} spots that have a partner 60° away on the flat sheet with the
    same spacing: a lattice, not a stray maximum."""
    q = [M.T @ s["k"] for s in spots]
    keep = []
    for i, qi in enumerate(q):
        for j, qj in enumerate(q):
            if i == j:
                continue
            ni, nj = np.linalg.norm(qi), np.linalg.norm(qj)
            ang = math.degrees(math.acos(np.clip(abs(qi @ qj) / (ni * nj), -1, 1)))
            if abs(ang - 60.0) < tol_deg and abs(ni / nj - 1) < tol_rel:
                keep.append(spots[i])
                break
    return keep


def measure_lattice(image, pixel_size: float, tilt_deg: float = 0.0, axis_deg: float = 0.0,
                    mask=None, min_snr: float = 12.0) -> LatticeCalibration:
    """Measure the pixel size from graphene's reciprocal lattice.

    Parameters
    ----------
    image : (H, W) array_like
        The image (any intensity scale; NaN = masked).
    pixel_size : float
        The nominal pixel size (Å/pixel); the true one within 0.77–1.30× of it.
    tilt_deg, axis_deg : float, optional
        The view's sample tilt and tilt axis (degrees, axis from +x toward
        +y); the foreshortening ``cos β`` across the axis is undone first.
    mask : (H, W) ndarray of bool, optional
        ``True`` = excluded (contamination).
    min_snr : float, optional
        A spot counts when its power exceeds the median power at its spatial
        frequency by this factor.

    Returns
    -------
    LatticeCalibration
        ``ok`` False (and a message) when no lattice is found.
    """
    P0 = float(pixel_size)
    cal = LatticeCalibration(given_pixel_size_A=P0, tilt_deg=float(tilt_deg),
                             axis_deg=float(axis_deg))
    M = _foreshortening(tilt_deg, axis_deg)
    # half a lattice period: the lattice passes, slower variations do not
    img = _prepared(image, mask, 0.5 * D100_A / P0)
    ny, nx = img.shape
    n = int(2 ** math.ceil(math.log2(2 * max(ny, nx))))      # zero-pad 2× at least
    F = np.fft.fft2(img, (n, n))
    power = ndi.gaussian_filter(np.abs(F) ** 2, 1.0, mode="wrap")
    f = np.fft.fftfreq(n)
    KX, KY = np.meshgrid(f, f)                               # cycles/pixel
    # spatial frequency on the flat sheet, in units of the {100} ring for P0
    q = np.hypot(M[0, 0] * KX + M[1, 0] * KY, M[0, 1] * KX + M[1, 1] * KY) * D100_A / P0
    ring = (q > _SEARCH[0]) & (q < _SEARCH[1]) & ((KY > 0) | ((KY == 0) & (KX > 0)))
    if not ring.any() or np.hypot(KX, KY)[ring].max() >= 0.5:
        cal.message = "no lattice measured: the {100} spots would lie beyond Nyquist"
        return cal
    # noise floor per radius: median power on thin rings of q
    qbins = np.linspace(0.5, 2.0, 61)
    idx = np.digitize(q, qbins)
    floor = ndi.median(power, labels=idx, index=np.arange(1, len(qbins)))

    def noise_at(k):
        qq = np.linalg.norm(M.T @ k) * D100_A / P0
        i = int(np.clip(np.digitize(qq, qbins) - 1, 0, len(floor) - 1))
        return float(floor[i])

    peaks = (power == ndi.maximum_filter(power, size=5, mode="wrap")) & ring
    cand = np.argwhere(peaks)
    snr = np.array([power[i, j] / max(floor[idx[i, j] - 1], 1e-300) for i, j in cand])
    order = np.argsort(-snr)
    cand, snr = cand[order], snr[order]
    keep = snr > min_snr
    if keep.sum() < 2:
        cal.message = ("no graphene lattice found: fewer than two {100} spots stand out "
                       f"at 1/{D100_A:.2f} Å⁻¹ for pixel sizes {_SEARCH[0]:.2f}–"
                       f"{_SEARCH[1]:.2f}× the given one")
        return cal
    four = _Fourier(img)
    step = 1.0 / n
    spots = _with_partners(_spots_100(cand[keep][:12], KX, KY, four, step, noise_at), M)
    if len(spots) < 2:
        cal.message = ("no graphene lattice found: no two {100} spots 60° apart at "
                       f"1/{D100_A:.2f} Å⁻¹ for pixel sizes {_SEARCH[0]:.2f}–"
                       f"{_SEARCH[1]:.2f}× the given one")
        return cal
    spots += _spots_110(spots, M, four, step, noise_at, min_snr)
    spots, P, se = _pixel_size(spots, M, ny, nx)
    _free_metric(cal, spots, ny, nx)
    _record_lattice(cal, spots, _lattices(spots, M), P, se, tilt_deg, axis_deg, P0)
    return cal


def _record_lattice(cal, spots, groups, P, se, tilt_deg, axis_deg, P0):
    """The measurement's results and its one-line message into ``cal``."""
    n100 = sum(s["order"] == 100 for s in spots)
    n110 = len(spots) - n100
    cal.pixel_size_A, cal.uncertainty_A, cal.ok = P, float(se), True
    cal.n_spots_100, cal.n_spots_110, cal.n_lattices = n100, n110, len(groups)
    cal.orientations_deg = [float(np.mean(g)) for g in groups]
    cal.spots = [dict(k_cycles_per_px=[float(s["k"][0]), float(s["k"][1])],
                      order=s["order"], pixel_size_A=s["pixel_size_A"], snr=float(s["snr"]))
                 for s in spots]
    tilt_txt = (f", foreshortening of the {tilt_deg:g}° tilt about {axis_deg:g}° undone"
                if tilt_deg else "")
    cal.method = (f"graphene reciprocal lattice: {n100} {{100}} and {n110} {{110}} FFT spots "
                  f"from {len(groups)} lattice(s){tilt_txt}")
    cal.message = (f"lattice: pixel size {P:.5f} ± {se:.5f} Å "
                   f"({100 * cal.relative_difference:+.2f} % from the given {P0:.5f} Å; "
                   f"{cal.method})")


def _spots_100(cand, KX, KY, four, step, noise_at):
    """The {100} spots refined from the strongest candidate maxima, duplicates
    (two maxima of one spot) dropped, the strongest kept."""
    spots = []
    for i, j in cand:
        k, pw = four.refine(np.array([KX[i, j], KY[i, j]]), step)
        spots.append(dict(k=_half_plane(k), order=100, snr=pw / noise_at(k)))
    uniq = []
    for s in spots:
        if all(np.linalg.norm(s["k"] - u["k"]) > 2 * step for u in uniq):
            uniq.append(s)
    return uniq


def _spots_110(spots, M, four, step, noise_at, min_snr):
    """The {110} spots, at the sum of two {100} spots 60° apart on one lattice."""
    out = []
    full = [s["k"] for s in spots] + [-s["k"] for s in spots]
    sheet = [M.T @ k for k in full]
    done = []
    for a in range(len(full)):
        for b in range(a + 1, len(full)):
            ca = sheet[a] @ sheet[b] / (np.linalg.norm(sheet[a]) * np.linalg.norm(sheet[b]))
            if abs(ca - 0.5) > 0.05:
                continue
            k0 = _half_plane(full[a] + full[b])
            if np.hypot(*k0) >= 0.45 or any(np.linalg.norm(k0 - d) < 2 * step for d in done):
                continue
            done.append(k0)
            k, pw = four.refine(k0, step)
            s = pw / noise_at(k0)
            if s > min_snr and np.linalg.norm(k - k0) < 3 * step:
                out.append(dict(k=_half_plane(k), order=110, snr=s))
    return out


def _pixel_size(spots, M, ny, nx):
    """The pixel size each spot implies (``P = d |Mᵀ k|``), strays dropped,
    and their weighted mean with its standard error: (spots, P, se)."""
    # each spot alone: P = d |Mᵀ k| (k in cycles/pixel, d in Å)
    for s in spots:
        d = D100_A if s["order"] == 100 else D110_A
        s["pixel_size_A"] = d * float(np.linalg.norm(M.T @ s["k"]))
    # a stray maximum (noise, a boundary's own periodicity) disagrees with the rest
    Ps = np.array([s["pixel_size_A"] for s in spots])
    med = np.median(Ps)
    spots = [s for s, p in zip(spots, Ps) if abs(p / med - 1) < 0.06]
    Ps = np.array([s["pixel_size_A"] for s in spots])
    # relative precision of a spot ∝ |k| · √snr
    wts = np.array([np.hypot(*s["k"]) ** 2 * min(s["snr"], 1e4) for s in spots])
    P = float(np.sum(wts * Ps) / np.sum(wts))
    if len(Ps) >= 3:
        var = np.sum(wts * (Ps - P) ** 2) / np.sum(wts) * len(Ps) / (len(Ps) - 1)
        se = math.sqrt(var / len(Ps))
    else:
        se = 0.0
    # at least a tenth of a Fourier bin of the unpadded image on the outermost spot
    kmax = max(np.hypot(*s["k"]) for s in spots)
    se = max(se, P * 0.1 / (max(ny, nx) * kmax))
    return spots, P, se


def _free_metric(cal, spots, ny, nx):
    """The free metric ``kᵀ G k = 1/d²`` (the compression the image shows by
    itself) into ``cal``: metric, compression, its axis and sd, principal sizes."""
    rows = [[s["k"][0] ** 2, 2 * s["k"][0] * s["k"][1], s["k"][1] ** 2] for s in spots]
    rhs = [1 / (D100_A if s["order"] == 100 else D110_A) ** 2 for s in spots]
    if len(spots) >= 3 and np.linalg.matrix_rank(np.array(rows)) == 3:
        X, y = np.array(rows), np.array(rhs)
        g = np.linalg.lstsq(X, y, rcond=None)[0]
        G = np.array([[g[0], g[1]], [g[1], g[2]]])
        lam, vec = np.linalg.eigh(G)
        if lam[0] > 0:
            cal.metric_px = G.tolist()
            # standard error of the compression from the residual scatter
            # (at least a tenth of a Fourier bin on the outermost spot)
            dof = len(y) - 3
            floor = 0.1 / (max(ny, nx) * max(np.hypot(*s["k"]) for s in spots))
            if dof > 0:
                s2 = float(np.sum((X @ g - y) ** 2) / dof)
                cov = s2 * np.linalg.pinv(X.T @ X)

                def comp(gg):
                    ll = np.linalg.eigvalsh(np.array([[gg[0], gg[1]], [gg[1], gg[2]]]))
                    return math.sqrt(max(ll[0], 0) / ll[1])

                eps = 1e-6 * np.abs(g).max()
                grad = np.array([(comp(g + eps * e) - comp(g - eps * e)) / (2 * eps)
                                 for e in np.eye(3)])
                cal.compression_uncertainty = float(max(math.sqrt(max(grad @ cov @ grad, 0)),
                                                        floor))
            else:
                cal.compression_uncertainty = float(floor)
            # the pixel size each principal direction alone implies (no tilt undone)
            cal.principal_pixel_sizes_A = [float(1 / math.sqrt(lam[1])),
                                           float(1 / math.sqrt(lam[0]))]
            cal.measured_compression = float(math.sqrt(lam[0] / lam[1]))
            cal.measured_compression_axis_deg = float(
                math.degrees(math.atan2(vec[1, 1], vec[0, 1])) % 180.0)


def _lattices(spots, M):
    """{100} spots grouped by orientation mod 60° on the sheet (one group per lattice)."""
    ang = sorted(math.degrees(math.atan2(*(M.T @ s["k"])[::-1])) % 60.0
                 for s in spots if s["order"] == 100)
    groups = []
    for a in ang:
        if groups and min(abs(a - groups[-1][-1]), 60 - abs(a - groups[-1][-1])) < 3.0:
            groups[-1].append(a)
        else:
            groups.append([a])
    if len(groups) > 1 and min(abs(groups[0][0] - groups[-1][-1]),
                               60 - abs(groups[0][0] - groups[-1][-1])) < 3.0:
        groups[0] = groups.pop() + groups[0]
    return groups


def choose_pixel_size(cal: LatticeCalibration, pixel_size_from: str = "lattice",
                      tolerance: float = 0.02) -> tuple[float, str]:
    """The pixel size to use and why.

    The measured one replaces the given one when ``pixel_size_from`` is
    ``"lattice"``, a lattice was found, and the two differ by more than
    ``tolerance`` (relative) and by more than three standard errors.

    Parameters
    ----------
    cal : LatticeCalibration
        The lattice's measurement.
    pixel_size_from : {"lattice", "given"}, optional
        ``"given"`` always keeps the given pixel size.
    tolerance : float, optional
        The relative difference within which the given one stands (raised to
        the lattice's anisotropy beyond the tilt, which a corrugated sheet
        shows).

    Returns
    -------
    pixel_size_A : float
        The pixel size to use (Å/pixel).
    reason : str
        Why, in words (its first word ``"lattice"`` or ``"given"``).
    """
    if pixel_size_from not in ("lattice", "given"):
        raise ValueError(f"pixel_size_from must be 'lattice' or 'given', got "
                         f"{pixel_size_from!r}")
    P0 = cal.given_pixel_size_A
    if pixel_size_from == "given":
        return P0, "given (kept on request)"
    if not cal.ok:
        return P0, f"given ({cal.message})"
    dP = cal.pixel_size_A - P0
    # A corrugated sheet projects a lattice shrunk along its slopes, and the
    # free metric shows it as anisotropy beyond the tilt's cos β: that much the
    # mean spacing may be off by too, so the given size stands within it
    # (relaxed boundaries: 2–5 %; a wrong field of view is usually 5 % or more)
    excess = abs(cal.measured_compression - np.cos(np.radians(cal.tilt_deg or 0.0)))
    if np.isfinite(excess):
        tolerance = max(tolerance, float(excess))
    if abs(dP) > tolerance * P0 and abs(dP) > 3 * cal.uncertainty_A:
        off = (P0 - cal.pixel_size_A) / cal.pixel_size_A
        return cal.pixel_size_A, f"lattice (the given {P0:.5f} Å is {100 * off:+.1f} % off)"
    return P0, (f"given (within {100 * tolerance:g} % of the lattice's "
                f"{cal.pixel_size_A:.5f} ± {cal.uncertainty_A:.5f} Å)")
