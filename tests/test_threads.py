"""Running the two views' fits side by side: order, errors, Cancel, BLAS limit."""

import threading
import time

import pytest

from napari_grain3d.core import threads
from napari_grain3d.core.threads import blas_one_thread, side_by_side
from napari_grain3d.core.progress import relay


def counting(name, n, log, delay=0.002, fail_at=None):
    try:
        for i in range(n):
            time.sleep(delay)
            if i == fail_at:
                raise RuntimeError(f"{name} failed at {i}")
            log.append((name, i, threading.current_thread().name))
            yield name, i
        return f"{name} done"
    except GeneratorExit:
        log.append((name, "closed", None))
        raise


def test_values_come_out_view_after_view_and_both_results_return():
    log = []
    out = []
    gen = side_by_side([counting("a", 20, log), counting("b", 30, log, delay=0.001)])
    while True:
        try:
            out.append(next(gen))
        except StopIteration as stop:
            results = stop.value
            break
    assert [v for i, v in out] == [("a", k) for k in range(20)] + [("b", k) for k in range(30)]
    assert [i for i, v in out] == [0] * 20 + [1] * 30
    assert results == ["a done", "b done"]
    # they ran at once: b's thread produced values before a had finished
    order = [name for name, i, _ in log]
    assert order.index("b") < len(order) - order[::-1].index("a") - 1
    assert {t for _, _, t in log} != {threading.current_thread().name}


def test_an_error_in_one_stops_the_other_and_is_raised():
    log = []
    gen = side_by_side([counting("a", 10**6, log), counting("b", 50, log, fail_at=5)])
    with pytest.raises(RuntimeError, match="b failed at 5"):
        for _ in gen:
            pass
    assert ("a", "closed", None) in log


def test_closing_it_stops_both_at_their_next_yield():
    log = []
    outer = relay(side_by_side([counting("a", 10**6, log), counting("b", 10**6, log)]),
                  lambda iv: iv)
    for _ in range(5):
        next(outer)
    t0 = time.perf_counter()
    outer.close()                              # what a Cancel does
    assert time.perf_counter() - t0 < 2.0
    assert ("a", "closed", None) in log and ("b", "closed", None) in log
    n = len(log)
    time.sleep(0.05)
    assert len(log) == n                       # nothing runs any more


def blas_threads():
    return threads._blas_threads()


def test_blas_is_held_to_one_thread_while_the_fits_run_and_freed_after():
    before = blas_threads()
    seen = []

    def fit_like(n):
        with blas_one_thread():                # as iter_fit_atoms_2d does, in its thread
            for i in range(n):
                seen.append(blas_threads())
                time.sleep(0.002)
                yield i

    for _ in side_by_side([fit_like(5), fit_like(8)]):
        pass
    assert seen and all(all(n == 1 for n in s) for s in seen), (seen, threads._blas_users)
    if threads._blas_users == 0:          # no fit left suspended by an earlier test
        assert blas_threads() == before


def test_kernel_threads_gives_back_the_count_it_found():
    """A batch task holds the kernels to its share and leaves no global behind
    (an in-process run_pair once left the caller on one kernel thread, so the
    views' fits ran in turn from then on)."""
    import numba

    from napari_grain3d.core.threads import kernel_threads

    before = numba.get_num_threads()
    with kernel_threads(1):
        assert numba.get_num_threads() == 1
    assert numba.get_num_threads() == before
    with kernel_threads(None):
        assert numba.get_num_threads() == before
