import pytest

from napari_grain3d.core.simulate import synthetic_view
from napari_grain3d.core.structures import grain_boundary, graphene
from napari_grain3d.core.types import Aberrations, ProbeParams

P_SMALL = 0.15625          # Å/px, as in the 512 px / 8 nm acceptance images
PROBE = ProbeParams(source_sigma_A=0.35,
                    aberrations=Aberrations(C10=-10.0, C12=8.0, phi12=30.0, C30=1.0e4))


def small_view(n_px=128, peak=15.0, seed=3, theta=None, probe=PROBE, margin=3.0):
    """A small synthetic image (n_px² at 0.156 Å/px) of graphene or a boundary."""
    fov = n_px * P_SMALL
    size = (fov + 2 * margin, fov + 2 * margin)
    st = graphene(size, angle_deg=7.0) if theta is None else grain_boundary(theta, size=size)
    st.positions[:, :2] -= margin
    return synthetic_view(st, shape=(n_px, n_px), pixel_size=P_SMALL, probe=probe,
                          peak_counts=peak, background=3.0, seed=seed)


@pytest.fixture(scope="session")
def small_gb():
    return small_view(theta=21.8)


@pytest.fixture(scope="session")
def small_gb_fit(small_gb):
    from napari_grain3d.core.fit2d import FitSettings, fit_atoms_2d

    start = ProbeParams(aberrations=Aberrations(C30=1.0e4))
    return fit_atoms_2d(small_gb.view, FitSettings(probe=start, seed=1))
