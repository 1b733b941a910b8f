"""A small matplotlib canvas for a dock (after napari-matplotlib's base class):
a figure that follows napari's theme colours well enough and redraws on demand."""

from __future__ import annotations

import numpy as np
from qtpy.QtWidgets import QVBoxLayout, QWidget

PHASE_COLOURS = {"init": "0.6", "structure": "w", "aberration": "tab:red",
                 "refine": "tab:blue", "flat start": "0.6", "positions": "tab:green",
                 "images": "tab:orange"}


class PlotCanvas(QWidget):
    """A QWidget holding one matplotlib figure; ``self.figure``, ``self.draw()``."""

    def __init__(self, parent=None, height=2.6):
        super().__init__(parent)
        from matplotlib.backends.backend_qtagg import FigureCanvasQTAgg
        from matplotlib.figure import Figure

        self.figure = Figure(figsize=(4, height), facecolor="#262930", tight_layout=True)
        self.canvas = FigureCanvasQTAgg(self.figure)
        self.canvas.setMinimumHeight(int(height * 70))
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        lay.addWidget(self.canvas)

    def axes(self, n=1):
        self.figure.clear()
        ax = self.figure.subplots(1, n) if n > 1 else [self.figure.subplots()]
        for a in ax:
            a.set_facecolor("#262930")
            a.tick_params(colors="w", labelsize=7)
            for s in a.spines.values():
                s.set_color("0.7")
            a.xaxis.label.set_color("w")
            a.yaxis.label.set_color("w")
            a.title.set_color("w")
        return ax

    def draw(self):
        self.canvas.draw_idle()


def plot_traces(canvas: PlotCanvas, traces, title=""):
    """σ against step, one colour per phase; ``traces`` a list of FitTrace."""
    (ax,) = canvas.axes()
    for tr in traces:
        if tr is None or not tr.sigma:
            continue
        step, sig, ph = np.array(tr.step), np.array(tr.sigma), np.array(tr.phase)
        for name in dict.fromkeys(ph):
            sel = ph == name
            ax.plot(step[sel], sig[sel], "o", ms=2.5, color=PHASE_COLOURS.get(name, "y"),
                    label=name)
    if ax.lines:
        ax.set_yscale("log")
        ax.legend(fontsize=6, facecolor="#262930", labelcolor="w")
    ax.set_xlabel("step", fontsize=8)
    ax.set_ylabel("σ", fontsize=8)
    ax.set_title(title, fontsize=8)
    canvas.draw()


def plot_colorbar(canvas: PlotCanvas, lo, hi, cmap="viridis", label="z (Å)"):
    """A horizontal colour bar: napari draws none for Points, so the dock does."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    (ax,) = canvas.axes()
    cb = canvas.figure.colorbar(ScalarMappable(Normalize(lo, hi), cmap), cax=ax,
                                orientation="horizontal")
    cb.set_label(label, color="w", fontsize=8)
    cb.ax.tick_params(colors="w", labelsize=7)
    canvas.draw()


def wrapped_label():
    """A magicgui Label that wraps, so long messages never widen the dock."""
    from magicgui.widgets import Label

    from qtpy.QtWidgets import QSizePolicy

    lab = Label(value="")
    lab.native.setWordWrap(True)
    lab.native.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Preferred)
    return lab


def fit_table(table):
    """Size a magicgui Table to what it holds: each column as wide as its widest
    text (the last one takes the rest), no row numbers, and as tall as its rows,
    so neither scroll bar is ever needed.  Call again after the values change."""
    from qtpy.QtWidgets import QHeaderView

    t = getattr(table, "native", table)
    t.verticalHeader().setVisible(False)
    t.setWordWrap(False)
    h = t.horizontalHeader()
    for c in range(t.columnCount()):
        h.setSectionResizeMode(c, QHeaderView.ResizeMode.ResizeToContents)
    h.setStretchLastSection(True)
    t.resizeColumnsToContents()
    t.resizeRowsToContents()
    frame = 2 * t.frameWidth()
    widths = [max(t.sizeHintForColumn(c), h.sectionSizeHint(c)) for c in range(t.columnCount())]
    t.setMinimumWidth(sum(widths) + frame + 4)
    rows = sum(t.rowHeight(r) for r in range(t.rowCount()))
    t.setFixedHeight(h.sizeHint().height() + rows + frame + 2)
