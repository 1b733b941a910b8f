"""Progress reports of the long-running core steps, and the generator plumbing.

The fits and the reconstruction are generators that yield :class:`Progress`
and return their result, so a GUI can show progress and stop at the next
yield; :func:`drive` runs one to the end, :func:`relay` nests one in another.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["Progress", "relay", "drive"]


@dataclass
class Progress:
    """What a running fit reports at each yield."""

    phase: str
    step: int
    sigma: float
    n_atoms: int
    fraction: float = float("nan")   # rough fraction of the work done
    message: str = ""


def relay(gen, report):
    """Run the generator ``gen`` inside another: yield ``report(v)`` for each of
    its values and return its return value (``x = yield from relay(g, f)``)."""
    while True:
        try:
            v = next(gen)
        except StopIteration as stop:
            return stop.value
        yield report(v)


def drive(gen, progress=None):
    """Run the generator ``gen`` to the end, passing each value it yields to
    ``progress`` (if given); return its return value."""
    while True:
        try:
            p = next(gen)
        except StopIteration as stop:
            return stop.value
        if progress is not None:
            progress(p)
