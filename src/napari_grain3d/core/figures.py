"""Static figures (matplotlib, Agg backend; no GUI)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .io import atomic_write_bytes

__all__ = ["fit2d_figure"]

_PHASE_COLOURS = {"init": "0.5", "structure": "k", "aberration": "tab:red", "refine": "tab:blue"}


def fit2d_figure(view, model, path, truth_A=None, crop_A=25.0):
    """Image with fitted atoms, a zoom, and σ against step coloured by phase."""
    import io

    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    from .prepare import high_pass

    P = view.pixel_size
    img = high_pass(view.image, P, mask=view.mask)
    H, W = view.shape
    ext = (-0.5 * P, (W - 0.5) * P, (H - 0.5) * P, -0.5 * P)
    fig = Figure(figsize=(15, 5), dpi=110)
    ax = fig.subplots(1, 3)
    lo, hi = np.nanpercentile(img, [1, 99.5])
    for a, zoom in ((ax[0], False), (ax[1], True)):
        a.imshow(img, cmap="gray", extent=ext, vmin=lo, vmax=hi)
        if truth_A is not None:
            a.plot(truth_A[:, 0], truth_A[:, 1], "o", mfc="none", mec="tab:green",
                   ms=7 if zoom else 2, label="truth")
        a.plot(model.positions[:, 0], model.positions[:, 1], "+", color="tab:orange",
               ms=7 if zoom else 2, label="fit")
        a.set_xlabel("x (Å)")
        a.set_ylabel("y (Å)")
        if zoom:
            cx, cy = W * P / 2, H * P / 2
            a.set_xlim(cx - crop_A / 2, cx + crop_A / 2)
            a.set_ylim(cy + crop_A / 2, cy - crop_A / 2)
            a.set_title(f"centre, {crop_A:g} Å")
        else:
            a.set_xlim(ext[0], ext[1])
            a.set_ylim(ext[2], ext[3])
            a.set_title(f"{model.n_atoms} atoms")
    ax[1].legend(loc="upper right", fontsize=8)
    tr = model.trace
    step, sig, ph = np.array(tr.step), np.array(tr.sigma), np.array(tr.phase)
    for name, c in _PHASE_COLOURS.items():
        sel = ph == name
        if sel.any():
            ax[2].plot(step[sel], sig[sel], "o", ms=3, color=c, label=name)
    ax[2].axhline(model.params.get("n_valid_pixels", np.nan), ls="--", color="0.6",
                  label="≈ noise floor (deviance ≈ pixels)")
    ax[2].set_yscale("log")
    ax[2].set_xlabel("step")
    ax[2].set_ylabel("σ")
    ax[2].legend(fontsize=8)
    ax[2].set_title("convergence")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)
