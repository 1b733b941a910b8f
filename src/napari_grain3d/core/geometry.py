"""Tilt rotations, projections and the in-plane transforms between views.

View k sees ``p = A_k P(R_u(β_k) r) + t_k`` where ``R_u(β)`` is the
right-handed rotation by β about ``u = (cos φ, sin φ, 0)``, φ the tilt-axis
angle measured from +x toward +y in the image frame of view 1, ``P`` drops z,
``A_k = s_k Rot(ψ_k)`` an in-plane rotation by ψ_k (degrees, +x toward +y)
and magnification ``s_k`` (1 and 0° for view 1) and ``t_k`` a 2D shift in Å.
``(x, y, z)`` is right-handed with ``x = col·P``, ``y = row·P`` (so +z points
away from the viewer of an image displayed with rows going down).
"""

from __future__ import annotations

import numpy as np

__all__ = ["rotation_about_axis", "in_plane", "view_matrix", "project",
           "flat_compression", "mean_slope", "in_field"]


def in_field(points_A, pixel_size, shape, border_A=0.0):
    """Which points lie inside the image, ``border_A`` or more inside its edge
    (pixel centres at integer indices, a pixel reaching ±0.5 around its centre).

    Parameters
    ----------
    points_A : (N, 2) array_like
        ``(x, y)`` in Å (``x = col·P``, ``y = row·P``).
    pixel_size : float
        Å per pixel.
    shape : tuple of int
        ``(rows, cols)`` of the image.
    border_A : float, optional
        How far inside the edge (Å).

    Returns
    -------
    (N,) bool ndarray
    """
    px = np.asarray(points_A, float).reshape(-1, 2) / pixel_size
    b = border_A / pixel_size
    H, W = shape
    return ((px[:, 0] >= -0.5 + b) & (px[:, 0] <= W - 0.5 - b)
            & (px[:, 1] >= -0.5 + b) & (px[:, 1] <= H - 0.5 - b))


def rotation_about_axis(tilt_deg: float, axis_deg: float) -> np.ndarray:
    """3×3 right-handed rotation by ``tilt_deg`` about the in-plane axis at ``axis_deg``.

    Parameters
    ----------
    tilt_deg : float
        Rotation angle β in degrees.
    axis_deg : float
        Direction φ of the rotation axis ``u = (cos φ, sin φ, 0)``, degrees
        from +x toward +y.

    Returns
    -------
    (3, 3) ndarray
        The rotation matrix ``R_u(β)``.
    """
    b = np.radians(tilt_deg)
    phi = np.radians(axis_deg)
    u = np.array([np.cos(phi), np.sin(phi), 0.0])
    K = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    return np.eye(3) + np.sin(b) * K + (1 - np.cos(b)) * (K @ K)


def in_plane(rotation_deg: float = 0.0, scale: float = 1.0) -> np.ndarray:
    """2×2 ``s·Rot(ψ)``: the in-plane rotation and magnification of a view.

    Parameters
    ----------
    rotation_deg : float, optional
        In-plane rotation ψ in degrees, +x toward +y.
    scale : float, optional
        Magnification s.

    Returns
    -------
    (2, 2) ndarray
        ``s·Rot(ψ)``.
    """
    c, s = np.cos(np.radians(rotation_deg)), np.sin(np.radians(rotation_deg))
    return scale * np.array([[c, -s], [s, c]])


def view_matrix(tilt_deg: float, axis_deg: float, rotation_deg: float = 0.0,
                scale: float = 1.0) -> np.ndarray:
    """The 2×3 linear part ``A P R_u(β)`` of a view's projection.

    Parameters
    ----------
    tilt_deg : float
        Tilt β in degrees.
    axis_deg : float
        Tilt-axis angle φ in degrees, +x toward +y.
    rotation_deg : float, optional
        The view's in-plane rotation ψ in degrees.
    scale : float, optional
        The view's magnification s.

    Returns
    -------
    (2, 3) ndarray
        ``A P R_u(β)`` with ``A = s·Rot(ψ)``.
    """
    return in_plane(rotation_deg, scale) @ rotation_about_axis(tilt_deg, axis_deg)[:2]


def project(positions, tilt_deg: float = 0.0, axis_deg: float = 0.0, shift=(0.0, 0.0),
            rotation_deg: float = 0.0, scale: float = 1.0):
    """Project 3D positions onto a view: ``p = A P R_u(β) r + t``.

    Parameters
    ----------
    positions : (N, 3) array_like
        ``(x, y, z)`` positions in Å.
    tilt_deg : float, optional
        Tilt β in degrees.
    axis_deg : float, optional
        Tilt-axis angle φ in degrees, +x toward +y.
    shift : (2,) array_like, optional
        The view's shift t in Å.
    rotation_deg : float, optional
        The view's in-plane rotation ψ in degrees.
    scale : float, optional
        The view's magnification s.

    Returns
    -------
    (N, 2) ndarray
        Projected ``(x, y)`` in Å.

    Raises
    ------
    ValueError
        If ``positions`` is not (N, 3).
    """
    r = np.asarray(positions, dtype=float)
    if r.ndim != 2 or r.shape[1] != 3:
        raise ValueError(f"positions must have shape (N, 3), got {r.shape}")
    M = view_matrix(tilt_deg, axis_deg, rotation_deg, scale)
    return r @ M.T + np.asarray(shift, dtype=float)


def flat_compression(tilt1_deg: float, tilt2_deg: float, axis_deg: float) -> np.ndarray:
    """2×2 map from view 1 to view 2 (before view 2's rotation/scale) for a flat
    sheet: across the tilt axis lengths shrink by ``cos β2 / cos β1``.

    Parameters
    ----------
    tilt1_deg : float
        Tilt β1 of view 1 in degrees.
    tilt2_deg : float
        Tilt β2 of view 2 in degrees.
    axis_deg : float
        Tilt-axis angle φ in degrees, +x toward +y.

    Returns
    -------
    (2, 2) ndarray
        Identity along the tilt axis, ``cos β2 / cos β1`` across it.
    """
    phi = np.radians(axis_deg)
    u = np.array([np.cos(phi), np.sin(phi)])
    v = np.array([-u[1], u[0]])
    ratio = np.cos(np.radians(tilt2_deg)) / np.cos(np.radians(tilt1_deg))
    return np.outer(u, u) + ratio * np.outer(v, v)


def mean_slope(positions, axis_deg: float = 0.0) -> dict:
    """Mean slope of a sheet: the least-squares plane ``z = c + gx x + gy y``
    of 3D positions.

    Parameters
    ----------
    positions : (N, 3) array_like
        ``(x, y, z)`` positions in Å, N ≥ 3.
    axis_deg : float, optional
        Tilt-axis angle φ in degrees, +x toward +y.

    Returns
    -------
    dict
        The slopes in degrees, ``atan`` of the plane's gradient: along x
        (``"x_deg"``), along y (``"y_deg"``), across the tilt axis, along
        ``v = (−sin φ, cos φ)`` (``"across_axis_deg"``), and along it,
        ``u = (cos φ, sin φ)`` (``"along_axis_deg"``); the steepest slope
        (``"steepest_deg"``) and its direction (``"steepest_direction_deg"``,
        degrees from +x toward +y, uphill).

    Raises
    ------
    ValueError
        If ``positions`` is not (N, 3) with N ≥ 3.
    """
    r = np.asarray(positions, dtype=float)
    if r.ndim != 2 or r.shape[1] != 3 or len(r) < 3:
        raise ValueError(f"positions must have shape (N >= 3, 3), got {r.shape}")
    c = r - r.mean(axis=0)
    g = np.linalg.lstsq(c[:, :2], c[:, 2], rcond=None)[0]
    phi = np.radians(axis_deg)
    u = np.array([np.cos(phi), np.sin(phi)])
    v = np.array([-u[1], u[0]])
    deg = lambda t: float(np.degrees(np.arctan(t)))  # noqa: E731
    return {"x_deg": deg(g[0]), "y_deg": deg(g[1]), "across_axis_deg": deg(g @ v),
            "along_axis_deg": deg(g @ u), "steepest_deg": deg(np.hypot(*g)),
            "steepest_direction_deg": float(np.degrees(np.arctan2(g[1], g[0])))}
