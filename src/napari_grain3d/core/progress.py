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

    Parameters
    ----------
    phase : str
        What is running (``"structure"``, ``"positions"``, ``"fit2d view 1"``, ...).
    step : int
        The step count of that phase.
    sigma : float
        Its current residual (NaN where there is none).
    n_atoms : int
        Atoms in the current model.
    fraction : float, optional
        Rough fraction of the whole work done, 0 … 1 (NaN if unknown).
    message : str, optional
        A human-readable line (may be empty).
    inner_phase : str, optional
        When a pipeline relays a stage under its own name
        (``phase="fit2d view 1"``), the stage's own phase (``"structure"``);
        empty otherwise.
    inner_fraction : float, optional
        The fraction done of that relayed stage alone; NaN otherwise.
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
    Closing the outer generator (a Cancel) closes ``gen`` at once.

    Parameters
    ----------
    gen : generator
        The inner generator.
    report : callable
        Maps each value ``gen`` yields to the value yielded outside.

    Yields
    ------
    object
        ``report(v)`` for each value ``v`` of ``gen``.

    Returns
    -------
    object
        The return value of ``gen``.
    """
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
    ``progress`` (if given).

    Parameters
    ----------
    gen : generator
        The generator to run, e.g. one yielding :class:`Progress`.
    progress : callable, optional
        Called with each yielded value.

    Returns
    -------
    object
        The return value of ``gen``.
    """
    while True:
        try:
            p = next(gen)
        except StopIteration as stop:
            return stop.value
        if progress is not None:
            progress(p)


class tqdm_progress:  # noqa: N801  (used like a function: ``progress=tqdm_progress("…")``)
    """A ``progress=`` callback that drives a ``tqdm.auto`` bar (a widget in a
    notebook, text in a terminal) from each :class:`Progress`' fraction done,
    its phase and message as the bar's text.

    Parameters
    ----------
    desc : str, optional
        The bar's label.

    Examples
    --------
    >>> with tqdm_progress("fit view 1") as bar:            # doctest: +SKIP
    ...     model = fit_atoms_2d(view, progress=bar)
    """

    def __init__(self, desc: str = ""):
        from tqdm.auto import tqdm

        self.bar = tqdm(total=100, desc=desc, bar_format="{l_bar}{bar}| {elapsed} {postfix}")

    def __call__(self, p: Progress) -> None:
        f = getattr(p, "fraction", float("nan"))
        if f == f:                          # not NaN
            self.bar.n = min(100, int(round(100 * f)))
        self.bar.set_postfix_str(f"{p.phase}: {p.message}"[:70], refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        """Fill the bar and close it."""
        self.bar.n = 100
        self.bar.refresh()
        self.bar.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
