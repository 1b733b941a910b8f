"""Tilt rotations and projections.

View k sees ``p = P(R_u(β_k) r) + t_k`` where ``R_u(β)`` is the right-handed
rotation by β about ``u = (cos φ, sin φ, 0)``, φ the tilt-axis angle measured
from +x toward +y in the image frame of view 1, ``P`` drops z and ``t_k`` is a
2D shift.  ``(x, y, z)`` is right-handed with ``x = col·P``, ``y = row·P`` (so
+z points away from the viewer of an image displayed with rows going down).
"""

from __future__ import annotations

import numpy as np

__all__ = ["rotation_about_axis", "project"]


def rotation_about_axis(tilt_deg: float, axis_deg: float) -> np.ndarray:
    """3×3 right-handed rotation by ``tilt_deg`` about the in-plane axis at ``axis_deg``."""
    b = np.radians(tilt_deg)
    phi = np.radians(axis_deg)
    u = np.array([np.cos(phi), np.sin(phi), 0.0])
    K = np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]])
    return np.eye(3) + np.sin(b) * K + (1 - np.cos(b)) * (K @ K)


def project(positions, tilt_deg: float = 0.0, axis_deg: float = 0.0, shift=(0.0, 0.0)):
    """Project 3D positions (N, 3) in Å onto a view: returns (N, 2) ``(x, y)`` in Å."""
    r = np.asarray(positions, dtype=float)
    if r.ndim != 2 or r.shape[1] != 3:
        raise ValueError(f"positions must have shape (N, 3), got {r.shape}")
    R = rotation_about_axis(tilt_deg, axis_deg)
    return (r @ R.T)[:, :2] + np.asarray(shift, dtype=float)
