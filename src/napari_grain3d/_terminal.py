"""The ``grain3d`` commands' progress on the terminal.

On a terminal (stderr a TTY) each stage gets one progress bar (``tqdm``)
that redraws in place: the 2D fit of each view, the bond network and
identification, phase 1 (positions) and phase 2 (images) of the 3D
reconstruction, with the current phase, σ and atom count in the bar's
postfix. With ``verbose`` or when stderr is not a TTY (a log file, a pipe,
a batch job) every step is a log line instead, as before. ``quiet`` shows
no progress. The preparation's decisions (phase ``"prepare"``) are always
printed as lines.
"""

from __future__ import annotations

import math
import sys
import time

__all__ = ["TerminalProgress", "progress_reporter"]


def _stage(p):
    """``(stage key, label, inner phase, fraction of the stage or None)`` of a
    :class:`~napari_grain3d.core.progress.Progress`, or None for events that
    belong to no bar."""
    ph = p.phase
    if ph.startswith("fit2d view"):                 # relayed by the pipeline
        k = ph.rsplit(" ", 1)[-1]
        return f"fit{k}", f"fit view {k}", p.inner_phase or "", p.inner_fraction
    if ph == "identify":
        return "identify", "network, identify", ph, 1.0
    if ph == "positions":
        return "phase1", "3D phase 1 (positions)", ph, None
    if ph == "images":
        return "phase2", "3D phase 2 (images)", ph, None
    if ph == "relax":                               # grain3d relax: LAMMPS's rounds
        return "relax", "LCBOP minimisation", "", p.fraction
    if ph in ("prepare", "analyze", "embed", "compare"):
        return None
    if ph == "done" and p.inner_phase == "done" and not math.isnan(p.inner_fraction):
        return None                                 # the 3D reconstruction's end
    return "fit", "fit", ph, p.fraction             # grain3d fit2d: the fit's own phases


class TerminalProgress:
    """Callable receiving :class:`~napari_grain3d.core.progress.Progress`:
    one ``tqdm`` bar per stage on ``stream``.

    Parameters
    ----------
    stream : where the bars go (default ``sys.stderr``).
    """

    def __init__(self, stream=None):
        self.stream = stream if stream is not None else sys.stderr
        self.bar = None
        self.key = None

    def _open(self, key, label, fraction):
        from tqdm import tqdm

        self.close(complete=True)
        self.key = key
        if fraction is None:                         # iterations, number unknown
            self.bar = tqdm(desc=label, total=None, file=self.stream, leave=True,
                            dynamic_ncols=True, mininterval=0.2,
                            bar_format="{desc}: {n_fmt} steps [{elapsed}{postfix}]")
        else:
            self.bar = tqdm(desc=label, total=100, file=self.stream, leave=True,
                            dynamic_ncols=True, mininterval=0.2,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| "
                                       "[{elapsed}{postfix}]")

    def close(self, complete=False):
        """Finish the open bar; it stays on screen as one line, full if its
        stage ``complete`` d, else where it stopped (an error, Ctrl-C)."""
        if self.bar is not None:
            if complete and self.bar.total is not None:
                self.bar.n = self.bar.total
            self.bar.close()
        self.bar, self.key = None, None

    def write(self, line):
        """A line of text above the bars."""
        from tqdm import tqdm

        if self.bar is not None:
            tqdm.write(line, file=self.stream)
        else:
            print(line, file=self.stream, flush=True)

    def __call__(self, p):
        if p.phase in ("prepare", "embed", "compare"):
            self.write(p.message)
            return
        st = _stage(p)
        if st is None:
            if p.phase == "analyze" or p.phase == "done":
                self.close(complete=True)
            return
        key, label, inner, fraction = st
        if key != self.key:
            self._open(key, label, fraction)
        bar = self.bar
        if key == "identify":
            bar.set_postfix_str(p.message, refresh=False)
            self.close(complete=True)
            return
        if key == "relax":
            f = p.fraction if math.isfinite(p.fraction) else 0.0
            bar.set_postfix_str(p.message, refresh=False)
            bar.update(max(int(round(100 * f)), bar.n) - bar.n)
            return
        name = "χ²" if inner == "positions" else "σ"      # phase 1 fits positions: a χ²
        post = f"{inner}, {name} {p.sigma:.6g}" if math.isfinite(p.sigma) else inner
        bar.set_postfix_str(f"{post}, {p.n_atoms} atoms", refresh=False)
        if fraction is None:
            bar.update(1)
        else:
            f = 0.0 if not math.isfinite(fraction) else min(max(fraction, 0.0), 1.0)
            n = max(int(round(100 * f)), bar.n)
            bar.update(n - bar.n)
        if inner == "done":
            self.close(complete=True)
            if key == "fit2":                      # the network and identification follow
                self._open("identify", "network, identify", 1.0)


def progress_reporter(quiet=False, verbose=False, stream=None):
    """The progress callable of a ``grain3d`` command.

    Parameters
    ----------
    quiet : no progress (the preparation's decisions are still printed).
    verbose : a log line per step even on a terminal.
    stream : default ``sys.stderr``.

    Returns
    -------
    callable
        Taking each :class:`~napari_grain3d.core.progress.Progress`; it has a
        ``close()`` to call when the command ends.
    """
    stream = stream if stream is not None else sys.stderr
    if not quiet and not verbose and _isatty(stream):
        return TerminalProgress(stream)
    t0 = time.perf_counter()

    def report(p):
        if p.phase in ("prepare", "embed", "compare"):   # decisions, printed even with -q
            print(p.message, file=stream)
        elif not quiet:
            print(f"  [{time.perf_counter() - t0:6.1f} s] {p.phase:<10} σ = {p.sigma:12.1f}  "
                  f"atoms = {p.n_atoms:5d}  {p.message}", file=stream)
    report.close = lambda: None
    return report


def _isatty(stream):
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False
