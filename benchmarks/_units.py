"""Shared by the benchmarks: the machine's unit of work and peak memory.

The unit is one 512×512 real FFT pair (``scipy.fft.rfft2`` then ``irfft2``,
float64, one thread): issue 10 states its limits both in seconds and in
these units, so a table from a slower or faster machine still compares.
"""

from __future__ import annotations

import resource
import time


def rfft_pair_s(n: int = 512, repeats: int = 200) -> float:
    """Median wall time of one n×n rfft2 + irfft2 pair, in seconds."""
    import numpy as np
    from scipy.fft import irfft2, rfft2

    a = np.random.default_rng(0).random((n, n))
    irfft2(rfft2(a), s=a.shape)          # warm the plan caches
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        irfft2(rfft2(a), s=a.shape)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def peak_rss_mb() -> float:
    """This process's peak resident memory so far, in MB (Linux reports kB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def load_average() -> str:
    try:
        with open("/proc/loadavg") as f:
            return " ".join(f.read().split()[:3])
    except OSError:
        return "n/a"
