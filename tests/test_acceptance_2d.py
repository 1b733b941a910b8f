"""Issue 2 acceptance on the project's own 512×512, 8 nm grain-boundary images.

Two MAADF-like noise levels at 60 kV (counting noise, atom peaks ~15 and ~5
counts over a background of 3): recall and precision, position error against
the Cramér–Rao bound the fit reports, and the aberrations used to make the
image recovered within their uncertainty (|z| ≤ 3; where the images cannot
tell the two sign branches of C10 and C12 apart, the reported uncertainty
spans both).  About 25 s per image.
"""

import numpy as np
import pytest

from napari_grain3d.core.compare import detection_score, in_field
from napari_grain3d.core.fit2d import FitSettings, fit_atoms_2d
from napari_grain3d.core.samples import sample_grain_boundary
from napari_grain3d.core.types import Aberrations, ProbeParams

KEYS = ("C10", "C12a", "C12b", "C21a", "C21b", "C23a", "C23b", "source_sigma_A")


@pytest.mark.slow
@pytest.mark.parametrize("peak,min_rp", [(15.0, 0.995), (5.0, 0.99)])
def test_grain_boundary_512(peak, min_rp):
    sv = sample_grain_boundary(peak_counts=peak)
    start = ProbeParams(aberrations=Aberrations(C30=sv.probe.aberrations.C30))
    m = fit_atoms_2d(sv.view, FitSettings(probe=start, seed=0))
    P, shape = sv.view.pixel_size, sv.view.shape
    ds = detection_score(sv.truth_A, m.positions, P, shape)
    pairs = ds.match.pairs
    sel = in_field(sv.truth_A[pairs[:, 0]], P, shape, 0.5)
    err = ds.match.errors[sel]
    crb = m.uncertainties[pairs[sel, 1]]
    rms_err = np.sqrt(np.mean(err**2))
    rms_crb = np.sqrt(np.mean(crb**2))
    mean_err = np.mean(np.hypot(*err.T))
    mean_crb = np.mean(np.sqrt(np.pi / 2 * np.mean(crb**2, axis=1)))   # E|e| for 2D Gaussian
    truth = np.r_[sv.probe.aberrations.to_vector(), sv.probe.source_sigma_A]
    fitted = np.r_[m.probe.aberrations.to_vector(), m.probe.source_sigma_A]
    sd = np.array([m.aberration_uncertainty[k] for k in KEYS])
    z = (fitted - truth) / sd
    print(f"\npeak {peak}: recall {ds.recall:.4f} precision {ds.precision:.4f} "
          f"rms error/coord {rms_err:.4f} Å vs CRB {rms_crb:.4f} Å (×{rms_err / rms_crb:.3f}); "
          f"mean |error| {mean_err:.4f} Å vs {mean_crb:.4f} Å; runtime {m.runtime_s:.1f} s")
    for k, t, f, s, zz in zip(KEYS, truth, fitted, sd, z):
        print(f"  {k:<15} true {t:9.3f}  fitted {f:9.3f}  ± {s:8.3f}  z {zz:+5.2f}")
    print("  even-aberration sign:", {k: v for k, v in m.params.items() if k.startswith("even")})
    assert ds.recall >= min_rp and ds.precision >= min_rp
    assert 0.7 <= rms_err / rms_crb <= 1.3
    assert mean_err <= 1.3 * mean_crb
    assert np.all(np.abs(z) <= 3.0), dict(zip(KEYS, np.round(z, 2)))
