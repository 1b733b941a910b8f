"""Threads: the compiled kernels use every core; BLAS gets one; two fits
can share the cores.

The image kernels run in numba's parallel threads, one per core.  NumPy's
BLAS (OpenBLAS) keeps a pool of its own, whose threads spin after each call;
on a machine with as many cores as kernel threads the two pools take turns
on the cores, and a 3 ms kernel call then takes up to 40 ms.  The fits'
BLAS calls are small products (a few global images against the whole
image), as fast on one thread, so BLAS is held to one thread while they run.

:func:`side_by_side` runs independent generators (the two views' fits) at
once, each in its own thread with its share of numba's threads: the
kernels release the GIL, so one fit's Python runs while the other's kernels
do.
"""

from __future__ import annotations

import queue
import threading
from contextlib import contextmanager

_blas_lock = threading.Lock()
_blas_users = 0
_blas_limiter = None


def _blas_threads():
    from threadpoolctl import threadpool_info

    return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]


@contextmanager
def blas_one_thread():
    """Hold BLAS to one thread inside the block (everything else unchanged).

    Nested and concurrent blocks share one limit, lifted when the last ends;
    the thread that enters first should be the one that ends last (OpenBLAS
    grows its pool back only when asked from the thread that shrank it), as
    in :func:`side_by_side`.  A block that finds the limit lifted by someone
    else (another library's own ``threadpool_limits`` ending) sets it again.
    """
    global _blas_users, _blas_limiter
    from threadpoolctl import threadpool_limits

    with _blas_lock:
        if any(n != 1 for n in _blas_threads()):
            if _blas_limiter is None:
                _blas_limiter = threadpool_limits(limits=1, user_api="blas")
            else:
                threadpool_limits(limits=1, user_api="blas")
        _blas_users += 1
    try:
        yield
    finally:
        with _blas_lock:
            _blas_users -= 1
            if _blas_users == 0 and _blas_limiter is not None:
                _blas_limiter.restore_original_limits()
                _blas_limiter = None


def threadsafe_kernels() -> bool:
    """Can two threads run numba's parallel kernels at once?

    Returns
    -------
    bool
        True for the OpenMP and TBB threading layers (the one loaded, or
        the one numba will load); False for the fallback ``workqueue`` layer.
    """
    import numba

    try:
        layer = numba.threading_layer()
    except ValueError:
        # no parallel kernel has run yet: the layer numba will load is the
        # configured one, or by default the first of tbb, omp that imports
        layer = str(numba.config.THREADING_LAYER).lower()
        if layer in ("default", "safe", "threadsafe"):
            import importlib

            for name in ("tbb", "omp"):
                try:
                    importlib.import_module(f"numba.np.ufunc.{name}pool")
                    return True
                except ImportError:
                    continue
            return False
    return layer in ("omp", "tbb")


_END = object()      # a side_by_side generator's last box entry


def _in_turn(gens):
    """:func:`side_by_side` without threads: each generator after the other."""
    results = []
    for i, g in enumerate(gens):
        while True:
            try:
                v = next(g)
            except StopIteration as stop:
                results.append(stop.value)
                break
            yield i, v
    return results


def _run_into(g, share, stop, box, results, errors, i):
    """A :func:`side_by_side` thread: run ``g`` on ``share`` kernel threads,
    its values into ``box``, its return value into ``results[i]``, an
    exception into ``errors[i]`` (and ``stop`` set for all)."""
    import numba

    numba.set_num_threads(share)          # thread-local: this fit's share
    try:
        while True:
            if stop.is_set():
                g.close()
                return
            try:
                v = next(g)
            except StopIteration as st:
                results[i] = st.value
                return
            box.put(v)
    except BaseException as e:            # noqa: BLE001 -- raised in the caller
        errors[i] = e
        stop.set()
    finally:
        box.put(_END)


@contextmanager
def kernel_threads(n):
    """Hold this thread's compiled kernels to ``n`` threads inside the block.

    Parameters
    ----------
    n : int or None
        Kernel threads (at least 1, at most numba's pool); None changes nothing.

    Yields
    ------
    None
        The block runs with ``n`` threads; the count it had is given back after.
    """
    import numba

    before = numba.get_num_threads()
    if n is not None:
        numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(before)


def side_by_side(gens):
    """Run generators at once, each in its own thread.

    The values come out in the order a sequential run would give them: all of
    generator 0's first (live), then generator 1's (those made meanwhile at
    once, then live), and so on, so a progress display sees one stage after
    the other.  Closing this generator (a Cancel) stops every thread at its
    next yield; an exception in one is raised here once all have stopped.
    Where the kernels are not thread-safe, or the calling thread has one
    kernel thread (``numba.set_num_threads(1)``), the generators simply run
    one after the other.

    Parameters
    ----------
    gens : iterable of generator
        The generators, each with its share of numba's threads.

    Yields
    ------
    tuple
        ``(i, value)``: a value of generator ``i``.

    Returns
    -------
    list
        The generators' return values, in order.
    """
    import numba

    gens = list(gens)
    # with one kernel thread there is no share to give: in turn (a batch
    # worker holds each task to its one core this way)
    if len(gens) < 2 or not threadsafe_kernels() or numba.get_num_threads() < 2:
        return (yield from _in_turn(gens))
    n = len(gens)
    share = max(1, numba.get_num_threads() // n)
    stop = threading.Event()
    boxes = [queue.Queue() for _ in gens]
    results, errors = [None] * n, [None] * n
    threads = [threading.Thread(target=_run_into, args=(g, share, stop, boxes[i], results,
                                                        errors, i), daemon=True,
                                name=f"napari-grain3d side_by_side {i}")
               for i, g in enumerate(gens)]
    # the BLAS limit is set and lifted here, in the calling thread: OpenBLAS
    # does not grow its pool again when asked from another thread
    with blas_one_thread():
        for t in threads:
            t.start()
        try:
            for i in range(n):
                while True:
                    v = boxes[i].get()
                    if v is _END:
                        break
                    if errors[i] is None:
                        yield i, v
                if errors[i] is not None:
                    break
        finally:
            stop.set()
            for t in threads:
                t.join()
    for e in errors:
        if e is not None:
            raise e
    return results
