"""Threads: the compiled kernels use every core; BLAS gets one.

The image kernels run in numba's parallel threads, one per core.  NumPy's
BLAS (OpenBLAS) keeps a pool of its own, whose threads spin after each call;
on a machine with as many cores as kernel threads the two pools take turns
on the cores, and a 3 ms kernel call then takes up to 40 ms.  The fits'
BLAS calls are small products (a few global images against the whole
image), as fast on one thread, so BLAS is held to one thread while they run.
"""

from __future__ import annotations

from contextlib import contextmanager


@contextmanager
def blas_one_thread():
    """Hold BLAS to one thread inside the block (everything else unchanged)."""
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api="blas"):
        yield
