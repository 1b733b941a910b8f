"""The bundled synthetic sample: a graphene grain boundary imaged as at 60 kV MAADF.

The structure is an LCBOP-relaxed θ = 21.8° symmetric tilt boundary, shipped
in ``napari_grain3d/data`` and made by ``validation/make_relaxed_structures.py
sample``: a periodic bicrystal 100 Å across (the partner boundary 50 Å away,
outside the field), annealed 2 ps at 2500 K and minimised in the plane
(``sample_gb_flat.npz``, heights 0), and the same cell with a Stone–Wales
defect 7 Å from the boundary, folded by 10° and minimised in 3D in a 24 Å band
about the boundary, the grains beyond it held on their inclined planes
(``sample_gb_kink10.npz``).  The
images are made on the fly by :mod:`simulate` with a fixed seed, so they are the
same on every machine (numpy's PCG64 stream is stable).  Other θ, or other
kinks, fall back to built (unrelaxed) structures, see the functions.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import resources

import numpy as np

from .simulate import SyntheticView, synthetic_view
from .structures import Structure, add_kink, add_stone_wales, grain_boundary
from .types import Aberrations, ProbeParams

__all__ = ["SAMPLE_PROBE", "SamplePair", "sample_grain_boundary", "sample_pair", "sample_views"]

#: Residual aberrations of a well-tuned corrected probe (Å, degrees), 60 kV, 30 mrad.
SAMPLE_PROBE = ProbeParams(
    voltage_kv=60.0, semiangle_mrad=30.0, source_sigma_A=0.35,
    aberrations=Aberrations(C10=-10.0, C12=8.0, phi12=30.0, C21=150.0, phi21=-40.0,
                            C23=100.0, phi23=10.0, C30=1.0e4))


_SHIPPED_THETA = 21.787      # misorientation_of(2, 1)
_SHIPPED_KINK = 10.0


def _shipped(name: str) -> Structure:
    """A relaxed periodic cell from the package data, atoms wrapped into it."""
    with resources.files("napari_grain3d").joinpath("data", name).open("rb") as fh:
        d = np.load(fh)
        pos = d["positions"].astype(float)
        info = json.loads(str(d["info"]))
    L = np.asarray(info["cell_A"])
    o = np.asarray(info.get("cell_origin_A", [0.0, 0.0]))
    pos[:, :2] = np.mod(pos[:, :2] - o, L)
    for k in ("boundary_x", "kink_line_x"):
        if k in info:
            info[k] = float(info[k] - o[0])
    if "stone_wales" in info:
        info["stone_wales"] = [[float(np.mod(x - o[0], L[0])), float(np.mod(y - o[1], L[1]))]
                               for x, y in info["stone_wales"]]
    info["cell_origin_A"] = [0.0, 0.0]
    return Structure(pos, 6, info)


def _relaxed_field(name: str, fov_A: float, margin: float, sw_offset=None) -> Structure:
    """The shipped cell cut to ``[-margin, fov + margin]²`` with the central
    boundary at ``x = fov/2`` (and the Stone–Wales defect, if any, at
    ``sw_offset`` from the field's centre); tiled along y, which is periodic."""
    st = _shipped(name)
    L = np.asarray(st.info["cell_A"])
    half = fov_A / 2 + margin
    # across the boundary the cell ends half-way to the partner boundary: the
    # margin may be a little narrower there, never less than the probe's reach
    half_x = min(half, L[0] / 2 - 0.01)
    if fov_A / 2 + 3.0 > half_x:
        raise ValueError(f"the relaxed sample covers {L[0]:.0f} Å across the boundary: "
                         f"fov_A + 6 Å must stay below that, got {fov_A:g} Å")
    if "stone_wales" in st.info and sw_offset is not None:
        yc = st.info["stone_wales"][0][1] - sw_offset[1]
    else:
        yc = L[1] / 2
    reps = math.ceil(half / L[1]) + 1
    pos = np.vstack([st.positions + [0.0, k * L[1], 0.0] for k in range(-reps, reps + 1)])
    pos[:, :2] -= [st.info["boundary_x"], yc]
    keep = (np.abs(pos[:, 0]) < half_x) & (np.abs(pos[:, 1]) <= half)
    pos = pos[keep]
    pos[:, :2] += fov_A / 2
    pos[:, 2] -= pos[:, 2].mean()
    shift = fov_A / 2 - np.array([st.info["boundary_x"], yc])
    info = {k: v for k, v in st.info.items()
            if k not in ("cell_A", "cell_origin_A", "boundaries_x", "relax")}
    info["boundary_x"] = fov_A / 2
    if "kink_line_x" in info:
        info["kink_line_x"] = fov_A / 2
    if "stone_wales" in info:
        info["stone_wales"] = [[x + shift[0], y + shift[1]] for x, y in info["stone_wales"]]
    info["relaxed"] = "LCBOP"
    return Structure(pos, 6, info)


def _has_shipped(name: str) -> bool:
    return resources.files("napari_grain3d").joinpath("data", name).is_file()


def _is_shipped_theta(theta_deg):
    return abs(theta_deg - _SHIPPED_THETA) < 0.05


def sample_grain_boundary(peak_counts: float = 15.0, background: float = 3.0,
                          theta_deg: float = 21.8, size_px: int = 512,
                          fov_A: float = 80.0, tilt_deg: float = 0.0,
                          seed: int = 2018) -> SyntheticView:
    """A 512×512, 8 nm image of a flat θ = 21.8° tilt grain boundary (LCBOP
    relaxed) with counting noise; another ``theta_deg`` builds an unrelaxed
    boundary with a merged seam.

    Parameters
    ----------
    peak_counts : float, optional
        The dose: a carbon atom's footprint peaks that many counts above the
        background.
    background : float, optional
        Background counts per pixel.
    theta_deg : float, optional
        Misorientation in degrees (21.8 is the shipped relaxed boundary).
    size_px : int, optional
        Image side in pixels.
    fov_A : float, optional
        Field of view in Å.
    tilt_deg : float, optional
        Sample tilt in degrees (about the x axis).
    seed : int, optional
        Seed of the noise.

    Returns
    -------
    SyntheticView
        The image, imaged with :data:`SAMPLE_PROBE`, and its ground truth.

    Raises
    ------
    ValueError
        If the field is too large for the shipped relaxed cell.
    """
    margin = 3.0
    if _is_shipped_theta(theta_deg):
        st = _relaxed_field("sample_gb_flat.npz", fov_A, margin)
    else:
        st = grain_boundary(theta_deg=theta_deg, size=(fov_A + 2 * margin, fov_A + 2 * margin))
        st.positions[:, :2] -= margin
        st.info["boundary_x"] -= margin
    return synthetic_view(st, shape=(size_px, size_px), pixel_size=fov_A / size_px,
                          probe=SAMPLE_PROBE, tilt_deg=tilt_deg, peak_counts=peak_counts,
                          background=background, seed=seed, name="sample grain boundary")


@dataclass
class SamplePair:
    """Two synthetic views of one known 3D structure, with their geometry.

    Parameters
    ----------
    view1, view2 : SyntheticView
        The two views.
    structure : Structure
        The 3D ground truth (Å).
    tilt1_deg, tilt2_deg : float
        The views' tilts in degrees.
    axis_deg : float
        The tilt axis in degrees, +x toward +y.
    """

    view1: SyntheticView
    view2: SyntheticView
    structure: Structure
    tilt1_deg: float
    tilt2_deg: float
    axis_deg: float


def sample_pair(peak_counts: float = 15.0, background: float = 3.0, theta_deg: float = 21.8,
                kink_deg: float = 10.0, size_px: int = 512, fov_A: float = 80.0,
                tilt2_deg: float = 20.0, axis_deg: float = 80.0, seed: int = 2018) -> SamplePair:
    """The bundled two-view sample: a kinked θ = 21.8° grain boundary with a
    Stone–Wales defect in one grain, imaged at 0° and at 20° about an axis at
    80°; view 2 is re-found 3° rotated, 1 % magnified and shifted by (2, −3) Å,
    as after tilting and tracking the sample.

    With the default θ and kink the structure is the shipped LCBOP-relaxed one
    (the Stone–Wales defect 7 Å left of the boundary, 4 Å above the field's
    centre) where the package has it (``sample_gb_kink10.npz``).  Otherwise,
    and for another kink, the relaxed flat boundary is folded isometrically
    (the Stone–Wales defect then unrelaxed); another θ builds an unrelaxed
    merged-seam boundary.

    Parameters
    ----------
    peak_counts : float, optional
        The dose: a carbon atom's footprint peaks that many counts above the
        background.
    background : float, optional
        Background counts per pixel.
    theta_deg : float, optional
        Misorientation in degrees (21.8 is the shipped relaxed boundary).
    kink_deg : float, optional
        Kink at the boundary in degrees.
    size_px : int, optional
        Image side in pixels.
    fov_A : float, optional
        Field of view in Å.
    tilt2_deg : float, optional
        Tilt of view 2 in degrees (view 1 is at 0°).
    axis_deg : float, optional
        Tilt-axis angle in degrees, +x toward +y.
    seed : int, optional
        Seed of view 1's noise (view 2 uses ``seed + 1``).

    Returns
    -------
    SamplePair
        The two views and the structure.
    """
    st = _sample_structure(theta_deg, kink_deg, fov_A)
    P = fov_A / size_px
    common = dict(shape=(size_px, size_px), pixel_size=P, probe=SAMPLE_PROBE,
                  axis_deg=axis_deg, peak_counts=peak_counts, background=background)
    v1 = synthetic_view(st, tilt_deg=0.0, seed=seed, name="sample view 1 (0°)", **common)
    v2 = synthetic_view(st, tilt_deg=tilt2_deg, shift_A=(2.0, -3.0), rotation_deg=3.0,
                        scale=1.01, seed=seed + 1, name=f"sample view 2 ({tilt2_deg:g}°)",
                        **common)
    return SamplePair(v1, v2, st, 0.0, tilt2_deg, axis_deg)


def _sample_structure(theta_deg, kink_deg, fov_A) -> Structure:
    """The kinked boundary of :func:`sample_pair` over the field plus 10 Å."""
    margin = 10.0
    side = fov_A + 2 * margin
    sw = (-7.0, 4.0)
    if (_is_shipped_theta(theta_deg) and abs(kink_deg - _SHIPPED_KINK) < 1e-9
            and _has_shipped("sample_gb_kink10.npz")):
        st = _relaxed_field("sample_gb_kink10.npz", fov_A, margin, sw_offset=sw)
    else:
        if _is_shipped_theta(theta_deg):
            st = _relaxed_field("sample_gb_flat.npz", fov_A, margin)
            st.positions[:, :2] += margin
            st.info["boundary_x"] += margin
        else:
            st = grain_boundary(theta_deg=theta_deg, size=(side, side))
        st = add_stone_wales(st, centre=(margin + fov_A / 2 + sw[0], margin + fov_A / 2 + sw[1]))
        st = add_kink(st, kink_deg)
        st.positions[:, :2] -= margin
        st.info["boundary_x"] -= margin
        st.info["kink_line_x"] -= margin
    st.positions[:, 2] -= st.positions[:, 2].mean()
    return st


# views after the second, as re-found after each tilt: (shift Å, rotation °, scale)
_MORE_VIEWS = [((-1.5, 2.0), -2.0, 0.995), ((1.0, 1.5), 1.5, 1.005), ((-2.0, -1.0), 2.5, 1.0),
               ((2.5, 0.5), -1.0, 0.99)]


def sample_views(tilts_deg=(0.0, 20.0, -15.0, 10.0), axes_deg=(80.0, 80.0, 60.0),
                 peak_counts: float = 15.0, background: float = 3.0, theta_deg: float = 21.8,
                 kink_deg: float = 10.0, size_px: int = 512, fov_A: float = 80.0,
                 seed: int = 2018) -> list:
    """More than two views of the bundled sample's structure (:func:`sample_pair`).

    ``tilts_deg`` holds every view's tilt (view 1 first, untilted by default),
    ``axes_deg`` the tilt axis of each view after the first.  Views 1 and 2 at
    0° and 20° about 80° are the very images of :func:`sample_pair`; each later
    view is re-found slightly rotated, magnified and shifted.

    Parameters
    ----------
    tilts_deg : sequence of float, optional
        Every view's tilt in degrees, at most six views.
    axes_deg : float or sequence of float, optional
        The tilt axis (degrees) of each view after the first, broadcast to
        ``len(tilts_deg) - 1``; view 1 shares view 2's.
    peak_counts : float, optional
        The dose: a carbon atom's footprint peaks that many counts above the
        background.
    background : float, optional
        Background counts per pixel.
    theta_deg : float, optional
        Misorientation in degrees (21.8 is the shipped relaxed boundary).
    kink_deg : float, optional
        Kink at the boundary in degrees.
    size_px : int, optional
        Image side in pixels.
    fov_A : float, optional
        Field of view in Å.
    seed : int, optional
        Seed of view 1's noise (view k uses ``seed + k - 1``).

    Returns
    -------
    list of SyntheticView
        One per tilt; their ``.structure`` is the truth.

    Raises
    ------
    ValueError
        If more than six views are asked for.
    """
    tilts = [float(t) for t in tilts_deg]
    axes = [float(a) for a in np.broadcast_to(np.atleast_1d(axes_deg), (len(tilts) - 1,))]
    if len(tilts) - 2 > len(_MORE_VIEWS):
        raise ValueError(f"sample_views makes at most {len(_MORE_VIEWS) + 2} views")
    st = _sample_structure(theta_deg, kink_deg, fov_A)
    common = dict(shape=(size_px, size_px), pixel_size=fov_A / size_px, probe=SAMPLE_PROBE,
                  peak_counts=peak_counts, background=background)
    out = [synthetic_view(st, tilt_deg=tilts[0], axis_deg=axes[0], seed=seed,
                          name=f"sample view 1 ({tilts[0]:g}°)", **common),
           synthetic_view(st, tilt_deg=tilts[1], axis_deg=axes[0], shift_A=(2.0, -3.0),
                          rotation_deg=3.0, scale=1.01, seed=seed + 1,
                          name=f"sample view 2 ({tilts[1]:g}°)", **common)]
    for k, (t, a, (shift, rot, scale)) in enumerate(zip(tilts[2:], axes[1:], _MORE_VIEWS), 3):
        out.append(synthetic_view(st, tilt_deg=t, axis_deg=a, shift_A=shift, rotation_deg=rot,
                                  scale=scale, seed=seed + k - 1,
                                  name=f"sample view {k} ({t:g}°)", **common))
    return out
