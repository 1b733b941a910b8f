"""Long stages run as napari thread workers over the core's generators:
progress in the activity dock, Cancel at the next yield, layers touched only
in the callbacks (which run on the main thread)."""

from __future__ import annotations


def run_generator(gen_func, *args, desc="", on_yield=None, on_return=None, on_done=None,
                  status=None, **kwargs):
    """Start ``gen_func(*args, **kwargs)`` in a worker thread and return the worker.

    ``on_yield(value)`` and ``on_return(result)`` run on the main thread;
    errors become napari notifications naming the problem, and the text of
    the dock's ``status`` label if given (nothing else changes); ``on_done()``
    runs at the end whatever happened (cancelled too)."""
    from napari.qt.threading import create_worker
    from napari.utils.notifications import show_error

    # errors are handled here (a message, not a traceback re-raised in the GUI)
    worker = create_worker(gen_func, *args, _progress={"total": 0, "desc": desc},
                           _ignore_errors=True, **kwargs)
    if on_yield is not None:
        worker.yielded.connect(on_yield)
    if on_return is not None:
        worker.returned.connect(on_return)
    def errored(exc):
        if status is not None:
            status.value = f"⚠ {desc} failed: {exc}"
        show_error(f"{desc}: {exc}")

    worker.errored.connect(errored)
    if on_done is not None:
        worker.finished.connect(on_done)
    worker.start()
    return worker


_PRECOMPILING = []      # the one background compilation of this process, if any


def precompile_in_background():
    """After an install, compile the image kernels in a worker thread as soon
    as a stage opens (the activity dock shows it), so that the first *Fit*
    does not silently spend a minute on it; nothing to do once cached."""
    from ..core.precompile import PRECOMPILE_NOTE, kernels_cached, precompile_kernels

    if _PRECOMPILING or kernels_cached():
        return None
    from napari.utils.notifications import show_info

    show_info(PRECOMPILE_NOTE[0].upper() + PRECOMPILE_NOTE[1:] + " in the background")

    def gen():
        yield
        return precompile_kernels()

    def done(seconds):
        show_info(f"image kernels compiled ({seconds:.0f} s): fits start at once from now on")

    worker = run_generator(gen, desc="compiling the image kernels", on_return=done)
    _PRECOMPILING.append(worker)
    return worker
