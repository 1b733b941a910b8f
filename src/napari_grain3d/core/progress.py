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
    """What a running fit reports at each yield.

    Attributes
    ----------
    phase : what is running (``"structure"``, ``"positions"``, ``"fit2d view 1"``, ...).
    step : the step count of that phase.
    sigma : its current residual (NaN where there is none).
    n_atoms : atoms in the current model.
    fraction : rough fraction of the whole work done, 0 … 1.
    message : a human-readable line (may be empty).
    inner_phase, inner_fraction : when a pipeline relays a stage under its own
        name (``phase="fit2d view 1"``), the stage's own phase (``"structure"``)
        and its fraction of that stage alone; empty / NaN otherwise.
    """

    phase: str
    step: int
    sigma: float
    n_atoms: int
    fraction: float = float("nan")   # rough fraction of the work done
    message: str = ""
    inner_phase: str = ""
    inner_fraction: float = float("nan")


def relay(gen, report):
    """Run the generator ``gen`` inside another: yield ``report(v)`` for each of
    its values and return its return value (``x = yield from relay(g, f)``).
    Closing the outer generator (a Cancel) closes ``gen`` at once."""
    try:
        while True:
            try:
                v = next(gen)
            except StopIteration as stop:
                return stop.value
            yield report(v)
    finally:
        gen.close()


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
