"""The image kernels compiled once, ahead of the first real fit.

The inner loops (:mod:`napari_grain3d.core.kernels`) are numba functions
cached on disk (``cache=True``): the first run after an install compiles them,
which costs more than a whole 512² fit.  :func:`precompile_kernels` pays that
once, at install time (``grain3d compile``, run by ``scripts/demo.sh`` and
``scripts/test.sh``) or in the background when the plugin starts, by running
the pipeline on a tiny synthetic pair, so that every kernel is compiled with
the argument types that real runs use.  :func:`kernels_cached` tells whether
the cache already holds them.
"""

from __future__ import annotations

import time

PRECOMPILE_NOTE = ("compiling the image kernels (once after an install, about a minute; "
                   "`grain3d compile` does it ahead)")


def _dispatchers() -> list:
    import numba

    from . import kernels

    return [f for f in vars(kernels).values()
            if isinstance(f, numba.core.registry.CPUDispatcher)]


def kernels_cached() -> bool:
    """True when numba's on-disk cache holds every kernel for the current
    source (a changed ``kernels.py`` invalidates it, as numba does).

    Returns
    -------
    bool
        False when any kernel would be compiled by its first call (or the
        cache cannot be read).
    """
    try:
        return all(f._cache._cache_file._load_index() for f in _dispatchers())
    except Exception:       # numba's cache layout is internal: unknown counts as not cached
        return False


def precompile_kernels(force: bool = False) -> float:
    """Compile (or load) every kernel by fitting and reconstructing a tiny
    synthetic pair (128² px, 20 Å); the compiled code lands in numba's cache.

    Parameters
    ----------
    force : bool, optional
        Run even when :func:`kernels_cached` says the cache is complete.

    Returns
    -------
    float
        Seconds it took (0 when nothing had to be done).
    """
    if not force and kernels_cached():
        return 0.0
    from .pipeline import reconstruct_pair
    from .samples import sample_pair

    t = time.perf_counter()
    pair = sample_pair(size_px=128, fov_A=20.0)
    reconstruct_pair(pair.view1.view, pair.view2.view, tilt1_deg=pair.tilt1_deg,
                     tilt2_deg=pair.tilt2_deg, axis_deg=pair.axis_deg, seed=0)
    return time.perf_counter() - t
