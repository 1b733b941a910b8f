"""Static figures (matplotlib, Agg backend; no GUI)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .io import atomic_write_bytes

__all__ = ["fit2d_figure", "reconstruction_figure", "collection_figure", "relax_figure"]

_PHASE_COLOURS = {"init": "0.5", "structure": "k", "aberration": "tab:red", "refine": "tab:blue"}


def _figure(figsize):
    """A matplotlib Figure on the Agg backend (no GUI needed)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    return Figure(figsize=figsize, dpi=110)


def _save(fig, path) -> Path:
    """Lay out and write ``fig`` to ``path`` (PNG, or SVG/PDF by the suffix),
    atomically."""
    import io

    fig.tight_layout()
    buf = io.BytesIO()
    fmt = Path(path).suffix.lower().lstrip(".")
    fig.savefig(buf, format=fmt if fmt in ("svg", "pdf") else "png")
    atomic_write_bytes(Path(path), buf.getvalue())
    return Path(path)


def fit2d_figure(view, model, path, truth_A=None, crop_A=25.0):
    """Image with fitted atoms, a zoom, and σ against step coloured by phase.

    Parameters
    ----------
    view : View
        The fitted image (shown high-passed).
    model : Model2D
        The fit: its positions (Å) and σ trace.
    path : str or Path
        Where to write the figure (PNG, or SVG/PDF by the suffix).
    truth_A : (N, 2) ndarray, optional
        True positions ``(x, y)`` in Å, drawn as circles.
    crop_A : float, optional
        Side of the zoom on the image's centre, Å.

    Returns
    -------
    Path
        ``path``, written atomically.
    """
    from .prepare import high_pass

    P = view.pixel_size
    img = high_pass(view.image, P, mask=view.mask)
    H, W = view.shape
    ext = (-0.5 * P, (W - 0.5) * P, (H - 0.5) * P, -0.5 * P)
    fig = _figure((15, 5))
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
    return _save(fig, path)


def reconstruction_figure(rec, path):
    """Top view coloured by z with bonds, side view across the boundary, z
    along the boundary, and the σ traces of both 3D phases.

    Parameters
    ----------
    rec : Reconstruction
        The reconstruction (its 3D model and boundary report).
    path : str or Path
        Where to write the figure (PNG, or SVG/PDF by the suffix).

    Returns
    -------
    Path
        ``path``, written atomically.
    """
    from matplotlib.collections import LineCollection

    m, rep = rec.model, rec.report
    r = m.positions
    fig = _figure((16, 4.6))
    ax = fig.subplots(1, 4)
    lo, hi = np.percentile(r[:, 2], [1, 99])
    if len(m.bonds):
        seg = r[m.bonds][:, :, :2]
        zc = r[m.bonds][:, :, 2].mean(axis=1)
        lc = LineCollection(seg, array=zc, cmap="viridis", linewidths=1.0)
        lc.set_clim(lo, hi)
        ax[0].add_collection(lc)
    sc = ax[0].scatter(r[:, 0], r[:, 1], c=r[:, 2], s=5, cmap="viridis", vmin=lo, vmax=hi)
    fig.colorbar(sc, ax=ax[0], label="z (Å)")
    ax[0].set_aspect("equal")
    ax[0].invert_yaxis()
    ax[0].set_xlabel("x (Å)")
    ax[0].set_ylabel("y (Å)")
    ttl = "θ absent" if rep.theta_deg is None else f"θ = {rep.theta_deg:.1f}°"
    ax[0].set_title(f"{m.n_atoms} atoms, {ttl}")
    for a, prof, lab in ((ax[1], rep.profile_across, "distance from the boundary (Å)"),
                         (ax[2], rep.profile_along, "along the boundary (Å)")):
        if prof and len(prof.get("coord_A", [])):
            a.plot(prof["coord_A"], prof["z_A"], ".", ms=2, color="0.5")
            a.plot(prof["bin_centre_A"], prof["bin_mean_z_A"], "-", color="tab:red")
        a.set_xlabel(lab)
        a.set_ylabel("z (Å)")
    ka = "absent" if rep.kink_angle_deg is None else f"{rep.kink_angle_deg:.1f}°"
    ax[1].set_title(f"side view: α = {ka}, σz = {rep.sigma_z_A:.2f} Å")
    dz = "absent" if rep.delta_z_A is None else f"{rep.delta_z_A:.2f} Å"
    ax[2].set_title(f"along the boundary (±1 nm): Δz = {dz}")
    for tr, c, lab in ((m.trace1, "tab:blue", "phase 1: χ² to 2D positions"),
                       (m.trace2, "tab:red", "phase 2: image error")):
        if tr.sigma:
            s = np.array(tr.sigma)
            ax[3].plot(tr.step, s / s[0], "o-", ms=3, color=c, label=lab)
    ax[3].set_xlabel("iteration")
    ax[3].set_ylabel("σ / σ at start")
    ax[3].set_yscale("log")
    ax[3].legend(fontsize=8)
    ax[3].set_title("3D convergence")
    return _save(fig, path)


#: Fig. 7's panels: (row key, its spread's key, axis label)
_FIG7 = (("kink_angle_deg", "kink_angle_deg_sd", "kink angle α (°)"),
         ("sigma_z_A", "sigma_z_A_sd", "height variation σz (Å)"),
         ("delta_z_A", "delta_z_A_sd", "max. corrugation Δz (Å)"))


def collection_figure(rows, stem) -> list[Path]:
    """The paper's Fig. 7 for a set of boundaries: α, σz and Δz against θ,
    each with its least-squares line (and the seeds' spread as error bars
    where there is one), as ``STEM.png`` and ``STEM.svg``.

    Parameters
    ----------
    rows : list of dict
        One per boundary, with ``theta_deg``, ``kink_angle_deg``,
        ``sigma_z_A``, ``delta_z_A`` and optionally their spreads
        ``kink_angle_deg_sd``, ``sigma_z_A_sd``, ``delta_z_A_sd`` (the
        ``summary.csv`` rows of ``grain3d batch``); rows without θ (failed,
        or no boundary) are left out and counted in the title.
    stem : str or Path
        Path of the figure without its suffix.

    Returns
    -------
    list of Path
        The PNG and the SVG written.
    """
    stem = Path(stem)
    ok = [r for r in rows if r.get("theta_deg") is not None]
    fig = _figure((9.0, 3.0))
    ax = fig.subplots(1, 3)
    th = np.array([r["theta_deg"] for r in ok], float)
    for a, (key, sd_key, label) in zip(ax, _FIG7):
        v = np.array([np.nan if r.get(key) is None else r[key] for r in ok], float)
        e = np.array([np.nan if r.get(sd_key) is None else r[sd_key] for r in ok], float)
        good = np.isfinite(v)
        if good.any():
            a.errorbar(th[good], v[good], yerr=np.where(np.isfinite(e[good]), e[good], 0.0),
                       fmt="o", color="tab:orange", ms=4, capsize=2)
        if good.sum() >= 2 and np.ptp(th[good]) > 0:
            slope, icpt = np.polyfit(th[good], v[good], 1)
            x = np.linspace(th[good].min(), th[good].max(), 2)
            a.plot(x, icpt + slope * x, "-", color="0.3", lw=1,
                   label=f"{slope:+.3g}·θ {icpt:+.3g}")
            a.legend(fontsize=7, frameon=False)
        a.set_xlabel("misorientation θ (°)", fontsize=8)
        a.set_ylabel(label, fontsize=8)
        a.tick_params(labelsize=7)
    left = len(rows) - len(ok)
    fig.suptitle(f"{len(ok)} boundaries" + (f" ({left} without θ left out)" if left else ""),
                 fontsize=9)
    return [_save(fig, stem.with_suffix(".png")), _save(fig, stem.with_suffix(".svg"))]


def relax_figure(result, path) -> Path:
    """The paper's comparison of a reconstruction with its LCBOP-relaxed twin:
    top views of both coloured by z (one colour scale), the deviation
    (reconstructed − relaxed) per atom, side views along x and y, and a line
    profile through the atom furthest from the plane.

    Parameters
    ----------
    result : RelaxedModel
        The reconstruction and its relaxed twin (``reconstructed``,
        ``relaxed`` and ``deviations``, (N, 3) in Å), from
        :mod:`napari_grain3d.core.relax_model`.
    path : str or Path
        Where to write the figure (PNG, or SVG/PDF by the suffix).

    Returns
    -------
    Path
        ``path``, written atomically.
    """
    a, b = result.reconstructed, result.relaxed
    z0 = np.median(np.r_[a[:, 2], b[:, 2]])
    lo, hi = np.percentile(np.r_[a[:, 2], b[:, 2]] - z0, [0.5, 99.5])
    fig = _figure((11.0, 6.6))
    ax = fig.subplots(2, 3)
    for k, (p, title) in enumerate(((a, "reconstructed"), (b, "relaxed (LCBOP)"))):
        sc = ax[0, k].scatter(p[:, 0], p[:, 1], c=p[:, 2] - z0, s=6, cmap="viridis",
                              vmin=lo, vmax=hi)
        ax[0, k].set_title(f"{title}: top view", fontsize=8)
        ax[0, k].set_aspect("equal")
        ax[0, k].set_xlabel("x (Å)", fontsize=7)
        ax[0, k].set_ylabel("y (Å)", fontsize=7)
    fig.colorbar(sc, ax=ax[0, 1], label="z (Å)", shrink=0.8)
    dz = result.deviations[:, 2]
    m = max(float(np.percentile(np.abs(dz), 99)), 1e-3)
    sc = ax[0, 2].scatter(a[:, 0], a[:, 1], c=dz, s=6, cmap="RdBu_r", vmin=-m, vmax=m)
    ax[0, 2].set_aspect("equal")
    ax[0, 2].set_title(f"Δz, reconstructed − relaxed (mean |Δz| "
                       f"{np.mean(np.abs(dz)):.3f} Å)", fontsize=8)
    fig.colorbar(sc, ax=ax[0, 2], label="Δz (Å)", shrink=0.8)
    for k, (c, lab) in enumerate(((0, "x"), (1, "y"))):
        ax[1, k].plot(a[:, c], a[:, 2] - z0, ".", ms=2, color="tab:orange",
                      label="reconstructed")
        ax[1, k].plot(b[:, c], b[:, 2] - z0, ".", ms=2, color="tab:blue", label="relaxed")
        ax[1, k].set_xlabel(f"{lab} (Å)", fontsize=7)
        ax[1, k].set_ylabel("z (Å)", fontsize=7)
        ax[1, k].set_title(f"side view along {'y' if c == 0 else 'x'}", fontsize=8)
    ax[1, 0].legend(fontsize=7, frameon=False, markerscale=4)
    top = int(np.argmax(np.abs(b[:, 2] - z0)))
    band = np.abs(a[:, 1] - a[top, 1]) < 1.5
    for p, col, lab in ((a, "tab:orange", "reconstructed"), (b, "tab:blue", "relaxed")):
        o = np.argsort(p[band, 0])
        ax[1, 2].plot(p[band, 0][o], p[band, 2][o] - z0, "o-", ms=2.5, lw=0.8, color=col,
                      label=lab)
    ax[1, 2].set_title(f"line profile at y = {a[top, 1]:.1f} ± 1.5 Å", fontsize=8)
    ax[1, 2].set_xlabel("x (Å)", fontsize=7)
    ax[1, 2].set_ylabel("z (Å)", fontsize=7)
    for x in ax.ravel():
        x.tick_params(labelsize=7)
    return _save(fig, path)
