"""The bundled synthetic sample: a graphene grain boundary imaged as at 60 kV MAADF.

Made on the fly from :mod:`structures` and :mod:`simulate` with a fixed seed,
so it is the same on every machine (numpy's PCG64 stream is stable).
"""

from __future__ import annotations

from .simulate import SyntheticView, synthetic_view
from .structures import grain_boundary
from .types import Aberrations, ProbeParams

__all__ = ["SAMPLE_PROBE", "sample_grain_boundary"]

# Residual aberrations of a well-tuned corrected probe (Å, degrees).
SAMPLE_PROBE = ProbeParams(
    voltage_kv=60.0, semiangle_mrad=30.0, source_sigma_A=0.35,
    aberrations=Aberrations(C10=-10.0, C12=8.0, phi12=30.0, C21=150.0, phi21=-40.0,
                            C23=100.0, phi23=10.0, C30=1.0e4))


def sample_grain_boundary(peak_counts: float = 15.0, background: float = 3.0,
                          theta_deg: float = 21.8, size_px: int = 512,
                          fov_A: float = 80.0, tilt_deg: float = 0.0,
                          seed: int = 2018) -> SyntheticView:
    """A 512×512, 8 nm image of a θ = 21.8° tilt grain boundary with counting noise."""
    margin = 3.0
    st = grain_boundary(theta_deg=theta_deg, size=(fov_A + 2 * margin, fov_A + 2 * margin))
    st.positions[:, :2] -= margin
    st.info["boundary_x"] -= margin
    return synthetic_view(st, shape=(size_px, size_px), pixel_size=fov_A / size_px,
                          probe=SAMPLE_PROBE, tilt_deg=tilt_deg, peak_counts=peak_counts,
                          background=background, seed=seed, name="sample grain boundary")
