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


def assert_bonds_physical(m3, max_A=2.0):
    """The invariant of every Model3D's bonds (issue 27): each joins two model
    atoms (no index out of range, none from a view's −1 "not here") and is
    shorter than the network's bond rule in 3D."""
    import numpy as np

    b = np.asarray(m3.bonds)
    assert b.ndim == 2 and b.shape[1] == 2 and len(b) > 0
    assert (b >= 0).all() and (b < m3.n_atoms).all() and (b[:, 0] != b[:, 1]).all()
    length = np.linalg.norm(m3.positions[b[:, 0]] - m3.positions[b[:, 1]], axis=1)
    assert length.max() < max_A, f"bond of {length.max():.2f} Å"
