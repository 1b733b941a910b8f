"""The bundled synthetic sample: a graphene grain boundary imaged as at 60 kV MAADF.

Made on the fly from :mod:`structures` and :mod:`simulate` with a fixed seed,
so it is the same on every machine (numpy's PCG64 stream is stable).
"""

from __future__ import annotations

from dataclasses import dataclass

from .simulate import SyntheticView, synthetic_view
from .structures import Structure, add_kink, add_stone_wales, grain_boundary
from .types import Aberrations, ProbeParams

__all__ = ["SAMPLE_PROBE", "SamplePair", "sample_grain_boundary", "sample_pair"]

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


@dataclass
class SamplePair:
    """Two synthetic views of one known 3D structure, with their geometry."""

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
    as after tilting and tracking the sample."""
    margin = 10.0
    side = fov_A + 2 * margin
    st = grain_boundary(theta_deg=theta_deg, size=(side, side))
    st = add_stone_wales(st, centre=(margin + 0.3 * fov_A, margin + 0.6 * fov_A))
    st = add_kink(st, kink_deg)
    st.positions[:, :2] -= margin
    st.positions[:, 2] -= st.positions[:, 2].mean()
    st.info["boundary_x"] -= margin
    st.info["kink_line_x"] -= margin
    P = fov_A / size_px
    common = dict(shape=(size_px, size_px), pixel_size=P, probe=SAMPLE_PROBE,
                  axis_deg=axis_deg, peak_counts=peak_counts, background=background)
    v1 = synthetic_view(st, tilt_deg=0.0, seed=seed, name="sample view 1 (0°)", **common)
    v2 = synthetic_view(st, tilt_deg=tilt2_deg, shift_A=(2.0, -3.0), rotation_deg=3.0,
                        scale=1.01, seed=seed + 1, name=f"sample view 2 ({tilt2_deg:g}°)",
                        **common)
    return SamplePair(v1, v2, st, 0.0, tilt2_deg, axis_deg)
