"""The probe: wavelength, aberration-function conventions, the atom footprint."""


import numpy as np
import pytest

from napari_grain3d.core.probe import PROBE_PARAM_KEYS, chi, footprint_table, wavelength_A
from napari_grain3d.core.types import Aberrations, ProbeParams

P = 0.15625


def test_relativistic_wavelength():
    # tabulated electron wavelengths (Å)
    assert wavelength_A(60) == pytest.approx(0.048661, rel=1e-4)
    assert wavelength_A(200) == pytest.approx(0.025079, rel=1e-4)
    with pytest.raises(ValueError):
        wavelength_A(0)


def test_chi_sign_and_angle_conventions():
    lam = wavelength_A(60)
    k = 0.02 / lam                                # α = 20 mrad
    probe = ProbeParams(aberrations=Aberrations(C10=100.0))
    # χ = 2π/λ · ½ C10 α², positive for positive C10
    assert chi(k, 0.0, probe) == pytest.approx(2 * np.pi / lam * 0.5 * 100 * 0.02**2)
    # two-fold astigmatism is largest along its angle φ12 (from +x toward +y)
    astig = ProbeParams(aberrations=Aberrations(C12=50.0, phi12=30.0))
    phis = np.radians(np.arange(0, 180, 1.0))
    vals = chi(k * np.cos(phis), k * np.sin(phis), astig)
    assert np.degrees(phis[np.argmax(vals)]) == pytest.approx(30.0, abs=1.0)
    # coma along φ21 = 0: odd in kx
    coma = ProbeParams(aberrations=Aberrations(C21=500.0, phi21=0.0))
    assert chi(k, 0, coma) == pytest.approx(-chi(-k, 0, coma))
    assert chi(k, 0, coma) > 0


def test_aberration_vector_round_trip():
    ab = Aberrations(C10=-12.0, C12=8.0, phi12=30.0, C21=150.0, phi21=-40.0, C23=100.0,
                     phi23=10.0, C30=1e4)
    back = Aberrations.from_vector(ab.to_vector(), C30=ab.C30)
    for name in ("C10", "C12", "phi12", "C21", "phi21", "C23", "phi23", "C30"):
        assert getattr(back, name) == pytest.approx(getattr(ab, name), abs=1e-9)


def test_diffraction_limited_probe_size():
    # Airy disc FWHM ≈ 0.514 λ/α for a circular aperture
    t = footprint_table(ProbeParams(source_sigma_A=0.0), P, radius_A=3.0)
    row = t.T[t.T.shape[0] // 2]
    fwhm_A = np.count_nonzero(row > row.max() / 2) / t.oversample * P
    expect = 0.514 * wavelength_A(60) / 0.030
    assert fwhm_A == pytest.approx(expect, rel=0.05)


def test_footprint_integral_and_symmetry():
    # unit integral before the cut: a wide footprint keeps nearly all of it
    t = footprint_table(ProbeParams(), P, radius_A=8.0)
    assert t.T.sum() / t.oversample**2 == pytest.approx(1.0, abs=0.03)
    t = footprint_table(ProbeParams(), P)
    assert np.allclose(t.T, t.T[::-1, ::-1], atol=1e-9 * t.peak)
    assert np.allclose(t.T, t.T.T, atol=1e-9 * t.peak)


def test_coma_moves_the_probe_along_its_axis():
    t = footprint_table(ProbeParams(aberrations=Aberrations(C21=400.0, phi21=0.0)), P)
    u = np.arange(t.T.shape[0]) / t.oversample - (t.radius + 1)
    cx = np.sum(t.T * u[None, :]) / t.T.sum()
    cy = np.sum(t.T * u[:, None]) / t.T.sum()
    assert abs(cy) < 1e-3 and abs(cx) > 1e-2


def test_derivative_tables_match_finite_differences():
    ab = Aberrations(C10=-10, C12=8, phi12=30, C21=150, phi21=-40, C23=100, phi23=10, C30=1e4)
    probe = ProbeParams(aberrations=ab, source_sigma_A=0.35)
    t = footprint_table(probe, P, derivatives=True)
    dT = t.probe_derivative_tables()
    v = np.r_[ab.to_vector(), 0.35]

    def table(vv):
        return footprint_table(ProbeParams(aberrations=Aberrations.from_vector(vv[:7], 1e4),
                                           source_sigma_A=vv[7]), P).T

    for i, key in enumerate(PROBE_PARAM_KEYS):
        h = 1e-3 if key == "source_sigma_A" else 0.5
        e = np.zeros(8)
        e[i] = h
        fd = (table(v + e) - table(v - e)) / (2 * h)
        assert np.abs(fd - dT[i]).max() < 1e-3 * np.abs(fd).max(), key
    # position derivatives
    fd = (t.T[:, 2:] - t.T[:, :-2]) / (2 / t.oversample)
    assert np.abs(fd - t.Tx[:, 1:-1]).max() < 5e-3 * np.abs(t.Tx).max()
