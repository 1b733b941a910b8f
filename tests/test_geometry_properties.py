"""Property tests (hypothesis) of the tilt geometry: rotations, projections,
the view transforms and the round trip of a random 3D structure through both
views' projections and back (the inverse phase 1 uses)."""

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from napari_grain3d.core.geometry import (  # noqa: E402
    flat_compression,
    in_plane,
    mean_slope,
    project,
    rotation_about_axis,
    view_matrix,
)
from napari_grain3d.core.reconstruct._phase1 import (  # noqa: E402
    _gauge_rows,
    _Geometry,
    _solve_atoms,
)
from napari_grain3d.core.types import ViewGeometry  # noqa: E402

FAST = settings(max_examples=60, deadline=None)

angle = st.floats(-180.0, 180.0, allow_nan=False)
tilt = st.floats(-70.0, 70.0, allow_nan=False)
small_tilt = st.floats(-30.0, 30.0, allow_nan=False)
scale = st.floats(0.8, 1.25, allow_nan=False)
shift = st.tuples(st.floats(-30.0, 30.0), st.floats(-30.0, 30.0))
seed = st.integers(0, 2**32 - 1)


def structure(seed, n=40, height=3.0):
    """A random 3D cloud of atoms over a 40 Å field with heights of ±height Å."""
    rng = np.random.default_rng(seed)
    r = np.c_[rng.uniform(0, 40, (n, 2)), rng.normal(0, height, n)]
    r[:, 2] -= r[:, 2].mean()                       # the model's gauge: mean z = 0
    return r


@FAST
@given(beta=tilt, phi=angle)
def test_rotation_is_proper_and_keeps_its_axis(beta, phi):
    R = rotation_about_axis(beta, phi)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    u = np.array([np.cos(np.radians(phi)), np.sin(np.radians(phi)), 0.0])
    assert np.allclose(R @ u, u, atol=1e-12)
    # right-handed: rotating the in-plane normal v = ẑ × u by β gives cos β v + sin β ẑ
    v = np.cross([0, 0, 1.0], u)
    b = np.radians(beta)
    assert np.allclose(R @ v, np.cos(b) * v + np.sin(b) * np.array([0, 0, 1.0]), atol=1e-12)


@FAST
@given(b1=tilt, b2=tilt, phi=angle)
def test_rotations_about_one_axis_compose_and_invert(b1, b2, phi):
    R1, R2 = rotation_about_axis(b1, phi), rotation_about_axis(b2, phi)
    assert np.allclose(R1 @ R2, rotation_about_axis(b1 + b2, phi), atol=1e-12)
    assert np.allclose(R1 @ rotation_about_axis(-b1, phi), np.eye(3), atol=1e-12)
    assert np.allclose(rotation_about_axis(b1, phi + 180.0), rotation_about_axis(-b1, phi),
                       atol=1e-12)


@FAST
@given(psi=angle, s=scale)
def test_in_plane_transform_inverts(psi, s):
    A = in_plane(psi, s)
    assert np.allclose(A @ in_plane(-psi, 1 / s), np.eye(2), atol=1e-12)
    assert np.linalg.det(A) == pytest.approx(s * s)


@FAST
@given(seed=seed, beta=tilt, phi=angle, psi=angle, s=scale, t=shift)
def test_project_is_the_view_matrix_and_the_view_geometry(seed, beta, phi, psi, s, t):
    r = structure(seed)
    p = project(r, beta, phi, t, psi, s)
    M = view_matrix(beta, phi, psi, s)
    assert np.allclose(p, r @ M.T + np.asarray(t), atol=1e-9)
    assert np.allclose(ViewGeometry(beta, phi, psi, s, t).project(r), p, atol=1e-9)
    # undoing view k's in-plane part gives the plain tilted projection P R_u(β) r
    back = (p - np.asarray(t)) @ in_plane(-psi, 1 / s).T
    assert np.allclose(back, (r @ rotation_about_axis(beta, phi).T)[:, :2], atol=1e-9)


@FAST
@given(seed=seed, beta=tilt, phi=angle)
def test_tilting_never_moves_an_atom_along_the_axis(seed, beta, phi):
    r = structure(seed)
    u = np.array([np.cos(np.radians(phi)), np.sin(np.radians(phi))])
    assert np.allclose(project(r, beta, phi) @ u, r[:, :2] @ u, atol=1e-9)


@FAST
@given(seed=seed, b1=small_tilt, b2=small_tilt, phi=angle)
def test_flat_compression_maps_a_flat_sheet_from_view_1_to_view_2(seed, b1, b2, phi):
    r = structure(seed, height=0.0)
    r[:, 2] = 0.0
    p1, p2 = project(r, b1, phi), project(r, b2, phi)
    assert np.allclose(p1 @ flat_compression(b1, b2, phi).T, p2, atol=1e-9)


@FAST
@given(seed=seed, beta=st.floats(5.0, 40.0), dbeta=st.floats(-3.0, 3.0), phi=angle)
def test_a_height_scaling_and_slope_is_a_change_of_tilt(seed, beta, dbeta, phi):
    """docs/conventions.md: z' = (sin β/sin β') z + ((cos β' − cos β)/sin β') v·r
    gives the same two images (β1 = 0), so two views cannot tell them apart."""
    r = structure(seed)
    b, b2 = np.radians(beta), np.radians(beta + dbeta)
    v = np.array([-np.sin(np.radians(phi)), np.cos(np.radians(phi))])
    r2 = r.copy()
    r2[:, 2] = np.sin(b) / np.sin(b2) * r[:, 2] + (np.cos(b2) - np.cos(b)) / np.sin(b2) * (
        r[:, :2] @ v)
    assert np.allclose(project(r2, 0.0, phi), project(r, 0.0, phi), atol=1e-9)
    assert np.allclose(project(r2, beta + dbeta, phi), project(r, beta, phi), atol=1e-9)


@FAST
@given(seed=seed, b1=st.floats(-10.0, 10.0), dbeta=st.floats(8.0, 40.0), phi=angle,
       psi=st.floats(-10.0, 10.0), s=st.floats(0.95, 1.05), t=shift,
       sign=st.sampled_from([-1.0, 1.0]))
def test_structure_round_trips_through_both_views_and_back(seed, b1, dbeta, phi, psi, s, t,
                                                           sign):
    """Project a random 3D structure into two views (view 2 rotated, magnified and
    shifted); the per-atom inverse of phase 1 recovers it exactly."""
    r = structure(seed)
    b2 = b1 + sign * dbeta
    geom = _Geometry(b1)
    th = np.array([b2, phi, psi, np.log(s), *t])
    M1, M2 = geom.matrices(th)
    assert np.allclose(M1, view_matrix(b1, phi)) and np.allclose(M2, view_matrix(b2, phi, psi,
                                                                                  s))
    obs = (project(r, b1, phi), project(r, b2, phi, t, psi, s))
    w = [np.ones((len(r), 2)), np.ones((len(r), 2))]
    back, H = _solve_atoms(geom, th, obs, w, _gauge_rows(obs[0], level=False))
    assert np.allclose(back, r, atol=1e-7)
    g1, g2 = geom.views(th)
    assert np.allclose(g1.project(back), obs[0], atol=1e-7)
    assert np.allclose(g2.project(back), obs[1], atol=1e-7)


@FAST
@given(seed=seed, gx=st.floats(-0.5, 0.5), gy=st.floats(-0.5, 0.5), c=st.floats(-5, 5),
       phi=angle)
def test_mean_slope_recovers_a_plane(seed, gx, gy, c, phi):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 40, (30, 2))
    r = np.c_[xy, c + gx * xy[:, 0] + gy * xy[:, 1]]
    m = mean_slope(r, phi)
    deg = lambda x: np.degrees(np.arctan(x))  # noqa: E731
    u = np.array([np.cos(np.radians(phi)), np.sin(np.radians(phi))])
    v = np.array([-u[1], u[0]])
    g = np.array([gx, gy])
    assert m["x_deg"] == pytest.approx(deg(gx), abs=1e-7)
    assert m["y_deg"] == pytest.approx(deg(gy), abs=1e-7)
    assert m["along_axis_deg"] == pytest.approx(deg(g @ u), abs=1e-7)
    assert m["across_axis_deg"] == pytest.approx(deg(g @ v), abs=1e-7)
    assert m["steepest_deg"] == pytest.approx(deg(np.hypot(gx, gy)), abs=1e-7)


@pytest.mark.parametrize("bad", [np.zeros((4, 2)), np.zeros(3), np.zeros((2, 3, 1))])
def test_project_refuses_positions_that_are_not_n_by_3(bad):
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        project(bad)
