"""Pixel-size calibration on graphene's reciprocal lattice, against synthetic
images whose true pixel size is known."""

from functools import lru_cache

import numpy as np
import pytest

from napari_grain3d.core.calibrate import choose_pixel_size, measure_lattice
from napari_grain3d.core.simulate import synthetic_view
from napari_grain3d.core.structures import grain_boundary, graphene

P_TRUE = 0.15625


@lru_cache(maxsize=None)
def _image(kind, n, tilt=0.0, axis=0.0, seed=1):
    fov = n * P_TRUE
    # the tilted field sees more of the sheet across the axis: cover it
    size = (fov * 1.4 + 6, fov * 1.4 + 6)
    st = graphene(size, angle_deg=7.0) if kind == "graphene" else grain_boundary(21.8, size=size)
    st.positions[:, :2] -= fov * 0.2 + 3
    return synthetic_view(st, shape=(n, n), pixel_size=P_TRUE, tilt_deg=tilt, axis_deg=axis,
                          peak_counts=15.0, background=3.0, seed=seed).view.image


@pytest.mark.parametrize("kind,n,tilt,axis", [
    ("graphene", 256, 0.0, 0.0),
    ("grain_boundary", 512, 0.0, 0.0),
    ("graphene", 256, 20.0, 35.0),
    ("grain_boundary", 512, 20.0, 80.0),
])
@pytest.mark.parametrize("wrong", [0.95, 1.05])
def test_wrong_pixel_size_is_corrected_within_half_a_percent(kind, n, tilt, axis, wrong):
    img = _image(kind, n, tilt, axis)
    cal = measure_lattice(img, P_TRUE * wrong, tilt_deg=tilt, axis_deg=axis)
    assert cal.ok, cal.message
    assert abs(cal.pixel_size_A / P_TRUE - 1) < 0.005, cal.message
    # the reported uncertainty is honest (the error is within 3 of them)
    assert abs(cal.pixel_size_A - P_TRUE) < 3 * cal.uncertainty_A
    P, why = choose_pixel_size(cal)
    assert P == cal.pixel_size_A and why.startswith("lattice")
    assert choose_pixel_size(cal, "given")[0] == P_TRUE * wrong
    # a boundary shows both lattices
    assert cal.n_lattices == (2 if kind == "grain_boundary" else 1)
    # the free metric sees the tilt's foreshortening by itself
    assert abs(cal.measured_compression - np.cos(np.radians(tilt))) < 0.01


def test_foreshortening_must_be_undone():
    """Ignoring a 20° tilt biases the spacing: the correction is not a no-op."""
    img = _image("graphene", 256, 20.0, 35.0)
    right = measure_lattice(img, P_TRUE, tilt_deg=20.0, axis_deg=35.0)
    ignored = measure_lattice(img, P_TRUE)
    assert abs(right.pixel_size_A / P_TRUE - 1) < 0.005
    assert ignored.pixel_size_A / P_TRUE - 1 > 0.01


def test_a_right_pixel_size_is_kept():
    img = _image("grain_boundary", 256)
    cal = measure_lattice(img, P_TRUE)
    assert abs(cal.pixel_size_A - P_TRUE) < 3 * cal.uncertainty_A
    P, why = choose_pixel_size(cal)
    assert P == P_TRUE and why.startswith("given")


def test_no_lattice_keeps_the_given_pixel_size():
    noise = np.random.default_rng(0).poisson(5.0, (128, 128)).astype(float)
    cal = measure_lattice(noise, P_TRUE)
    assert not cal.ok and "no graphene lattice" in cal.message
    P, why = choose_pixel_size(cal)
    assert P == P_TRUE and "no graphene lattice" in why
    with pytest.raises(ValueError, match="pixel_size_from"):
        choose_pixel_size(cal, "bonds")
