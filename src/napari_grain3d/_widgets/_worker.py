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
