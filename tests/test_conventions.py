"""The coordinate conventions of docs/conventions.md, tested."""

import numpy as np
import pytest

from napari_grain3d.core.geometry import project, rotation_about_axis
from napari_grain3d.core.simulate import simulate_image

P = 0.15625


def test_x_is_column_times_pixel_size_and_y_is_row():
    img = simulate_image([[10.0, 3.0]], (64, 128), P)
    row, col = np.unravel_index(np.argmax(img), img.shape)
    assert col == round(10.0 / P) and row == round(3.0 / P)


def test_rotation_is_right_handed_about_the_tilt_axis():
    R = rotation_about_axis(90.0, 0.0)          # axis +x
    assert np.allclose(R @ [0, 1, 0], [0, 0, 1])
    assert np.allclose(R @ [0, 0, 1], [0, -1, 0])
    R = rotation_about_axis(90.0, 90.0)         # axis +y
    assert np.allclose(R @ [0, 0, 1], [1, 0, 0])
    assert np.allclose(rotation_about_axis(30, 25) @ rotation_about_axis(-30, 25), np.eye(3))


def test_tilt_compresses_across_the_axis_and_z_shows_as_parallax():
    p = project([[0.0, 10.0, 0.0], [0.0, 0.0, 2.0]], tilt_deg=20.0, axis_deg=0.0)
    assert p[0, 1] == pytest.approx(10 * np.cos(np.radians(20)))
    assert p[1, 1] == pytest.approx(-2 * np.sin(np.radians(20)))   # +z moves toward −y
    assert np.allclose(project([[1.0, 2.0, 3.0]], 0.0, 0.0), [[1.0, 2.0]])


def test_fitted_positions_are_in_angstrom_x_along_columns(small_gb, small_gb_fit):
    # the brightest pixel near a fitted atom is at (row, col) = (y, x) / P
    m = small_gb_fit
    x, y = m.positions[len(m.positions) // 2]
    assert small_gb.view.image.shape == m.image_shape
    c, r = int(round(x / P)), int(round(y / P))
    assert 0 <= c < m.image_shape[1] and 0 <= r < m.image_shape[0]
    d = np.hypot(*(small_gb.truth_A - [x, y]).T).min()
    assert d < 0.3


def test_mean_slope_is_the_rotation_that_made_it():
    from napari_grain3d.core.geometry import mean_slope

    rng = np.random.default_rng(0)
    flat = np.c_[rng.uniform(-20, 20, (400, 2)), np.zeros(400)]
    # right-handed rotation by +5° about +x lifts +y: z = y tan 5°
    sl = mean_slope(flat @ rotation_about_axis(5.0, 0.0).T, axis_deg=0.0)
    assert sl["y_deg"] == pytest.approx(5.0, abs=1e-9) and abs(sl["x_deg"]) < 1e-9
    # about the tilt axis itself the sheet slopes across it, not along it
    assert sl["across_axis_deg"] == pytest.approx(5.0, abs=1e-9)
    assert abs(sl["along_axis_deg"]) < 1e-9
    assert sl["steepest_direction_deg"] == pytest.approx(90.0)
    # about +y: z = −x tan 5°, downhill toward +x
    sl = mean_slope(flat @ rotation_about_axis(5.0, 90.0).T, axis_deg=0.0)
    assert sl["x_deg"] == pytest.approx(-5.0, abs=1e-9)
    assert sl["along_axis_deg"] == pytest.approx(-5.0, abs=1e-9)
