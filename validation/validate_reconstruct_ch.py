"""Two-view 3D reconstruction of the original authors' simulated test pair.

Data: ``../shared/data/CH-reconstruction/`` (README there): a noisy simulated
pair of a strongly corrugated graphene defect, 2 × 256² float32 pages with NaN
rows, and the authors' ``.top`` model: ``MASTER`` 3D atoms (x = column,
y = row, z, all in pixels of view 0), ``BOND`` lines and, per view,
``QUATERNION tilt azimuth``, ``TRANSLATION`` and ``ATOM``/``SEEN`` lines
(their 2D fit / their 3D atom projected into that view, in pixels).

We fit both views in 2D (the settings ``validate_fit2d_external.py`` uses on
view 0 of this pair: Gaussian noise, no high-pass, C30 = 1e4 Å), reconstruct
with :func:`napari_grain3d.reconstruct_pair`, match our 3D atoms to their
MASTER atoms through the view-1 (their view-0) 2D positions, align rigidly
(rotation + translation, no mirror) and compare heights.

Tilt convention: derivation from the authors' quaternion
--------------------------------------------------------
Their code (``Quaternion.py``, ``Master.py`` of christophhofer40/
CH-reconstruction, commit 1054d9d) reads ``QUATERNION β a`` as
``q = (cos β/2, sin β/2 · v)`` with ``v = (cos a, sin a, 0) / |cos a + sin a|``
(``axisangle_to_q`` divides by ``sqrt(sum(v)**2)``, not by the norm; at
a ≈ −π/2 that is 1 + 4.6e-5, a 2e-6 magnification that is visible in the file).
A 3D atom r = (x, y, z) is seen in view k at
``(x_calc, y_calc) = first two components of q r q* + TRANSLATION``
(``TwoDatom.update_position``), in pixels of view 0 for every view: no
field-of-view scaling anywhere in their geometry.  For a unit quaternion
``q r q*`` is Rodrigues' rotation ``r cos β + (v × r) sin β + v (v·r)(1 − cos β)``,
the right-handed rotation by β about v, with the cross product of the
Hamilton algebra (i j = k), i.e. (x, y, z) right-handed with x = column and
y = row: exactly our frame (``docs/conventions.md``: x = col·P, y = row·P,
+z away from a viewer of the image displayed rows-down).  So their

    SEEN_k = P R_v(β_k) r + T_k

is our ``p = A_k P(R_u(β_k) r) + t_k`` term for term, with A = 1, u = v,
φ = a.  Their view 0 is untilted (QUATERNION 0 0) and is our view 1
(tilt1 = 0); their view 1 (QUATERNION 0.3 −1.5707499) is our view 2 with

    tilt2 = +0.3 rad = +17.189°,  axis φ = −1.5707499 rad = −89.997°,

and their z is our z (no sign flip; times P0 for Å).  Written out, u ≈ −ŷ and
``R_{−ŷ}(β)``: x' = x cos β − z sin β, y' = y — an atom at +z moves toward −x
in view 2.  (The same rotation is also written (−17.189°, +90.003°); its
mirror, (−17.189°, −89.997°) ≡ (+17.189°, +90.003°), is the same projection
of the structure with z → −z, which is the control below.)  The script checks
this on the file itself: the least-squares linear map MASTER (x, y, z, 1) →
SEEN of view 1 equals our ``view_matrix(17.189°, −89.997°)`` to ~1e-5, and
their quaternion rotation (rebuilt as in their code) equals our
``rotation_about_axis`` likewise.

Image axes and z sign, checked against the data: their ATOM lines (their own
2D fits, in image pixels) coincide with our 2D fits of both images with no
flip of rows or columns (≥ 99.7 % within 0.5 Å), so their images are y-down
like ours; and the MASTER atoms projected with our geometry at +z land on
their view-1 ATOM lines and on our view-1 2D fit, with z → −z they miss them
(printed below).

Pixel size of view 1: the README and beamparameters.txt give 5.0 nm for view
1 (0.1953 Å/px) against 5.959 nm for view 0 (0.2328 Å/px).  The data say
otherwise: their projection into view 1 has no magnification (fitted
y-scale 1.000002), their view-1 ATOM lines, which match the view-1 image's
atoms, are therefore at view-0 pixel scale, and our reconstruction refines
view 2's magnification to 1.000 relative to view 1 when both are given
0.2328 Å/px.  "FieldOfView 5" is the default their program writes when it
has no calibration (``Master.init_beams``); it only enters their probe
simulation and the Å conversion of view-1 errors.  So the main run fits
view 1 at view 0's pixel size.  A diagnostic run at the nominal 0.1953 Å/px
is included (skip with ``--no-nominal-fov``) and shows what happens then.

Gauges: the default is ``tilt_gauge="prior"`` (tilt and axis within the
goniometer's stated accuracy, the sample's mean slope measured); the script
also runs ``"nominal"`` and ``"level"`` on the same 2D models.  With
``tilt_gauge="level"`` the axis refines to
≈ −85.5°, not −90°.  That comes from the gauge, not from an error in the
data or the convention: their MASTER's best-fit plane slopes 1.44° along the
axis (dz/dy = 0.025), and the level gauge absorbs a slope along the axis into
φ and ψ (to first order only).  ``gauge_check`` fits our geometry to their own
noise-free projections (SEEN lines) in that gauge and gets the same numbers
(17.09°, −85.46°, ψ 0.23°), with 0.008 Å rms left over (0.039 Å with φ held
at −90°).  The ``"nominal"`` and ``"prior"`` gauges keep β2 and φ at (or
within the stated accuracy of) the file's values and reproduce their heights
without any detrending.

Result when this was written (package at d73ea63 plus work in progress):
1095 atoms matched, r(z) 0.991, mean |Δz| 0.089 Å, in-plane 0.032 Å; mirrored
r(z) −0.71, mean |Δz| 1.49 Å; identification 99.2 %; about 2 minutes in all.

Controls: (a) our z mirrored (z → −z) before the rigid alignment; (b) a real
reconstruction with the opposite tilt sign (tilt2 = −17.189° about −89.997°),
which must give (a) up to noise, since it is the same projections with z → −z.
Both must be clearly worse than the main result.

    python validation/validate_reconstruct_ch.py [--data ../shared/data] [--out validation/results]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from napari_grain3d import FitSettings, View, fit_atoms_2d, reconstruct_pair
from napari_grain3d.core.compare import (
    detection_score,
    deviation_3d,
    match_points,
    rigid_align,
)
from napari_grain3d.core.geometry import project, rotation_about_axis, view_matrix
from napari_grain3d.core.identify import IdentificationError, eligible_atoms, identify_atoms
from napari_grain3d.core.reconstruct import ReconstructionError
from napari_grain3d.core.types import Aberrations, ProbeParams

FOV0_A = 59.592619361062305        # beamparameters.txt, view 0
FOV1_NOMINAL_A = 50.0              # beamparameters.txt, view 1 (their default, see above)
MATCH_TOL_A = 0.5


def _shared_data(arg):
    here = Path(__file__).resolve().parents[1]
    for cand in ([Path(arg)] if arg else []) + [here.parent / "shared" / "data",
                                                  here / ".." / ".." / "shared" / "data"]:
        if (cand / "CH-reconstruction").is_dir():
            return cand
    return None


def read_top(path):
    """The authors' .top: master atoms, bonds, and per view quaternion,
    translation, ATOM and SEEN lines (all coordinates in pixels)."""
    master, bonds, views, cur = {}, [], {}, None
    for line in Path(path).read_text().splitlines():
        f = line.split()
        if not f:
            continue
        if f[0] == "MASTER":
            cur = "master"
        elif f[0] == "VIEW":
            cur = int(f[1])
            views[cur] = {"atom": [], "seen": []}
        elif f[0] == "BOND":
            bonds.append((int(f[1]), int(f[2])))
        elif cur == "master" and f[0] == "ATOM":
            # id status x y z Z
            master[int(f[1])] = (int(f[2]), float(f[3]), float(f[4]), float(f[5]), int(f[6]))
        elif isinstance(cur, int):
            if f[0] == "QUATERNION":
                views[cur]["quaternion"] = (float(f[1]), float(f[2]))
            elif f[0] == "TRANSLATION":
                views[cur]["translation"] = (float(f[1]), float(f[2]))
            elif f[0] in ("ATOM", "SEEN"):
                views[cur][f[0].lower()].append((int(f[1]), float(f[2]), float(f[3])))
    return master, bonds, views


def their_rotation(inclination, azimuth):
    """The 3×3 matrix of their ``Quaternion(incl, az).qv_mult`` (built as their code does)."""
    v = np.array([np.cos(azimuth), np.sin(azimuth), 0.0])
    v = v / np.sqrt(np.sum(v) ** 2)                      # their normalisation, sic
    w, (x, y, z) = np.cos(inclination / 2), v * np.sin(inclination / 2)

    def qmul(a, b):
        w1, x1, y1, z1 = a
        w2, x2, y2, z2 = b
        return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
                         w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                         w1 * y2 + y1 * w2 + z1 * x2 - x1 * z2,
                         w1 * z2 + z1 * w2 + x1 * y2 - y1 * x2])
    q, qc = np.array([w, x, y, z]), np.array([w, -x, -y, -z])
    return np.array([qmul(q, qmul(np.r_[0.0, e], qc))[1:] for e in np.eye(3)]).T


def _nn_stats(points, reference):
    d, _ = cKDTree(reference).query(points)
    return {"mean_nn_A": float(np.mean(d)), "median_nn_A": float(np.median(d)),
            "within_0.3A": float(np.mean(d < 0.3))}


def _detrended(z, xy):
    G = np.c_[xy, np.ones(len(z))]
    return z - G @ np.linalg.lstsq(G, z, rcond=None)[0]


def gauge_check(p0, p1, tilt2, axis):
    """Our two-view geometry fitted to the authors' own noise-free projections
    (SEEN lines of view 0 and 1, Å) in our gauge (view 1 = P at tilt 0,
    best-fit plane of z = 0): the axis and tilt our model must refine to on
    their structure, with the axis free and held at the nominal value.
    Independent of the package's solver (per-atom linear least squares)."""
    G = np.c_[p0, np.ones(len(p0))]

    def residuals(th):
        M2 = view_matrix(th[0], th[1], th[2], np.exp(th[3]))
        A = np.r_[np.eye(3)[:2], M2]                              # 4×3 per atom
        b = np.c_[p0, p1 - th[4:6]]                               # (N, 4)
        r = np.linalg.solve(A.T @ A, A.T @ b.T).T                 # (N, 3)
        plane = np.linalg.lstsq(G, r[:, 2], rcond=None)[0]
        return np.r_[(r @ A.T - b).ravel(), 1e3 * plane]

    out = {}
    for name, free_axis in (("axis_free", True), ("axis_nominal", False)):
        x0 = np.array([tilt2, axis, 0.0, 0.0, *(p1 - p0).mean(axis=0)])
        if free_axis:
            f = residuals
        else:
            def f(x):
                return residuals(np.r_[x[0], axis, x[1:]])
            x0 = np.delete(x0, 1)
        sol = least_squares(f, x0)
        th = sol.x if free_axis else np.r_[sol.x[0], axis, sol.x[1:]]
        res = sol.fun[:-3]
        out[name] = {"tilt2_deg": float(th[0]), "axis_deg": float(th[1]),
                     "rotation_deg": float(th[2]), "scale": float(np.exp(th[3])),
                     "rms_residual_A": float(np.sqrt(np.mean(res ** 2)))}
    return out


def compare_heights(ours, theirs):
    """Rigid alignment (no mirror) of ours onto theirs and the height numbers."""
    dev = deviation_3d(ours, theirs)
    al = rigid_align(ours, theirs)
    return {
        "n_matched": len(ours),
        "pearson_z_aligned": float(np.corrcoef(al[:, 2], theirs[:, 2])[0, 1]),
        "pearson_z_raw": float(np.corrcoef(ours[:, 2], theirs[:, 2])[0, 1]),
        "pearson_z_detrended": float(np.corrcoef(_detrended(ours[:, 2], ours[:, :2]),
                                                 _detrended(theirs[:, 2], theirs[:, :2]))[0, 1]),
        "mean_abs_dz_A": dev["mean_out_of_plane_A"],
        "rms_dz_A": dev["rms_z_A"],
        "max_abs_dz_A": dev["max_out_of_plane_A"],
        "mean_in_plane_A": dev["mean_in_plane_A"],
    }


def match_to_master(rec, master_view0_A, master_xyz_A):
    """Our 3D atoms ↔ MASTER atoms, one to one through view-1 (their view 0) positions."""
    m = rec.model
    p1 = rec.model1.positions[m.index1]
    ms = match_points(master_view0_A, p1, MATCH_TOL_A)
    return m.positions[ms.pairs[:, 1]], master_xyz_A[ms.pairs[:, 0]], ms


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    ap.add_argument("--pixel-size-from", choices=["lattice", "given"], default=None,
                    help="the pipeline's pixel-size choice (default: the pipeline's default)")
    ap.add_argument("--no-nominal-fov", action="store_true",
                    help="skip the diagnostic run with view 1 at the nominal 5.0 nm")
    a = ap.parse_args(argv)
    data = _shared_data(a.data)
    if data is None:
        print("shared data not found (../shared/data/CH-reconstruction): skipped.")
        return 0
    import tifffile

    t_start = time.perf_counter()
    ch = data / "CH-reconstruction"
    pages = tifffile.imread(ch / "noisy_projections.tif")
    img0, img1 = (np.asarray(pages[k], float) for k in (0, 1))
    P0 = FOV0_A / img0.shape[1]
    P1_nominal = FOV1_NOMINAL_A / img1.shape[1]
    master, bonds, views = read_top(ch / "noisy_projections.top")
    beta_rad, az_rad = views[1]["quaternion"]
    assert views[0]["quaternion"] == (0.0, 0.0)
    tilt2, axis = float(np.degrees(beta_rad)), float(np.degrees(az_rad))
    T0 = np.array(views[0]["translation"]) * P0
    T1 = np.array(views[1]["translation"]) * P0
    # the 3D model proper: status 2 = seen in both views (status 1 atoms are
    # single-view fillers at integer pixels with z = 0, not part of their model)
    ids = np.array(sorted(i for i, r in master.items() if r[0] == 2))
    X = np.array([master[i][1:4] for i in ids]) * P0            # Å, their frame
    bl = [np.linalg.norm(X[np.searchsorted(ids, i)] - X[np.searchsorted(ids, j)])
          for i, j in bonds if master[i][0] == 2 and master[j][0] == 2]
    out = {"data": str(ch), "pixel_size_view0_A": P0, "pixel_size_view1_nominal_A": P1_nominal,
           "n_master_atoms": len(ids), "master_median_bond_A": float(np.median(bl))}
    print(f"CH-reconstruction: {len(ids)} MASTER atoms in both views (median 3D bond "
          f"{np.median(bl):.3f} Å at P0 = {P0:.5f} Å/px, so MASTER x, y, z are view-0 pixels)")

    # ---- convention checks on the authors' file --------------------------------
    seen1 = {i: (x, y) for i, x, y in views[1]["seen"] if i >= 0}
    ids_s = np.array([i for i in ids if i in seen1])
    Xp = np.array([master[i][1:4] for i in ids_s])
    S1 = np.array([seen1[i] for i in ids_s])
    L, *_ = np.linalg.lstsq(np.c_[Xp, np.ones(len(Xp))], S1, rcond=None)
    M_file = L[:3].T                                          # their SEEN map, 2×3
    M_ours = view_matrix(tilt2, axis)
    M_mirror = view_matrix(-tilt2, axis)
    R_theirs = their_rotation(beta_rad, az_rad)
    conv = {
        "their_view1_quaternion_rad": [beta_rad, az_rad],
        "our_tilt2_deg": tilt2, "our_axis_deg": axis, "z_sign_theirs_vs_ours": +1,
        "seen_map_from_file": M_file.tolist(),
        "max_diff_seen_map_vs_view_matrix": float(np.abs(M_file - M_ours).max()),
        "max_diff_seen_map_vs_mirrored_tilt": float(np.abs(M_file - M_mirror).max()),
        "max_diff_their_quaternion_vs_rotation_about_axis":
            float(np.abs(R_theirs - rotation_about_axis(tilt2, axis)).max()),
        "seen_map_y_scale": float(M_file[1, 1]),
    }
    print(f"\nconvention: their view 1 = QUATERNION ({beta_rad}, {az_rad}) rad → ours "
          f"tilt2 = {tilt2:+.3f}°, axis = {axis:.3f}°, z_theirs = +z_ours")
    print(f"  LSQ map MASTER→SEEN(view 1): [[{M_file[0, 0]:.6f} {M_file[0, 1]:+.6f} "
          f"{M_file[0, 2]:+.6f}] [{M_file[1, 0]:+.6f} {M_file[1, 1]:.6f} {M_file[1, 2]:+.6f}]]")
    print(f"  max |file − view_matrix({tilt2:.3f}, {axis:.3f})| = "
          f"{conv['max_diff_seen_map_vs_view_matrix']:.1e}; with the tilt sign flipped "
          f"{conv['max_diff_seen_map_vs_mirrored_tilt']:.3f}; their quaternion vs our "
          f"rotation_about_axis {conv['max_diff_their_quaternion_vs_rotation_about_axis']:.1e}")
    print(f"  their projection into view 1 has y-scale {M_file[1, 1]:.6f}: no magnification "
          f"between the views (nominal FOVs would imply {P0 / P1_nominal:.4f})")

    seen0 = {i: (x, y) for i, x, y in views[0]["seen"] if i >= 0}
    gc = gauge_check(np.array([seen0[i] for i in ids_s]) * P0, S1 * P0, tilt2, axis)
    conv["gauge_check_on_their_projections"] = gc
    for name, g in gc.items():
        print(f"  our geometry fitted to their noise-free projections, {name}: tilt2 "
              f"{g['tilt2_deg']:+.3f}°, axis {g['axis_deg']:.3f}°, rotation "
              f"{g['rotation_deg']:+.3f}°, rms residual {g['rms_residual_A']:.4f} Å")

    # ---- main run: fit both views, reconstruct ---------------------------------
    fs = FitSettings(probe=ProbeParams(aberrations=Aberrations(C30=1e4)), noise="gaussian",
                     seed=0)
    # the tilts on the views: the preparation undoes view 2's foreshortening before it
    # checks the pixel size on the lattice
    v1 = View(img0, P0, tilt_deg=0.0, name="CH view 0")
    v2 = View(img1, P0, tilt_deg=tilt2, name="CH view 1")
    print(f"\nmain run: both views at {P0:.5f} Å/px, tilt1 = 0, tilt2 = {tilt2:+.3f}°, "
          f"axis = {axis:.3f}° (fitting both views, then 3D)…", flush=True)
    extra = {} if a.pixel_size_from is None else dict(pixel_size_from=a.pixel_size_from)
    rec = reconstruct_pair(v1, v2, tilt1_deg=0.0, tilt2_deg=tilt2, axis_deg=axis,
                           fit_settings=fs, seed=0, **extra)
    # the views as the pipeline prepared them (pixel size, mask): the 2D models' own
    v1p, v2p = rec.view1, rec.view2
    print(f"  prepared pixel sizes: view 0 {v1p.pixel_size:.5f}, view 1 {v2p.pixel_size:.5f} Å/px")
    m3 = rec.model
    idn = m3.params["identification"]
    g2 = m3.geometry2
    # our 2D fits against their 2D fits (ATOM lines), no flip of the image axes
    fit2d = {}
    for k, (v, mod) in enumerate(((v1, rec.model1), (v2, rec.model2))):
        ref = np.array([(x, y) for _, x, y in views[k]["atom"]]) * v.pixel_size
        ds = detection_score(ref, mod.positions, v.pixel_size, v.shape, MATCH_TOL_A, 0.5,
                             valid=v.valid)
        fit2d[f"view{k}"] = {"n_atoms": int(mod.n_atoms), "their_atoms_found": ds.recall,
                             "extra_fraction": 1 - ds.precision, "mean_offset_A": ds.mean_error_A}
        print(f"  2D fit of their view {k}: {mod.n_atoms} atoms, {ds.recall:.1%} of their "
              f"ATOM lines found within {MATCH_TOL_A} Å (mean offset {ds.mean_error_A:.3f} Å), "
              f"{1 - ds.precision:.1%} extra")
    # the MASTER projected with our geometry, +z vs −z, against their view-1 2D fit
    # and against ours (the z-sign check on the data, independent of our 3D result)
    their_atoms1 = np.array([(x, y) for i, x, y in views[1]["atom"] if i >= 0]) * P0
    proj = {}
    for sign, name in ((1, "plus_z"), (-1, "minus_z")):
        p = project(X * [1, 1, sign], tilt2, axis) + T1
        proj[name] = {"vs_their_view1_atoms": _nn_stats(p, their_atoms1),
                      "vs_our_view1_fit": _nn_stats(p, rec.model2.positions)}
    print("  MASTER projected into their view 1 with our geometry: mean distance to the "
          "nearest atom of")
    for name in proj:
        a_, b_ = proj[name]["vs_their_view1_atoms"], proj[name]["vs_our_view1_fit"]
        print(f"    {name:<8} their 2D fit {a_['mean_nn_A']:.3f} Å ({a_['within_0.3A']:.1%} "
              f"< 0.3 Å),  our 2D fit {b_['mean_nn_A']:.3f} Å ({b_['within_0.3A']:.1%} < 0.3 Å)")
    conv["projection_check"] = proj

    ours, theirs, ms = match_to_master(rec, X[:, :2] + T0, X)
    main_cmp = compare_heights(ours, theirs)
    mirror_cmp = compare_heights(ours * [1, 1, -1], theirs)
    z_all, z_m = X[:, 2], theirs[:, 2]
    truth_stats = {"z_range_A": float(np.ptp(z_m)), "z_min_A": float(z_m.min()),
                   "z_max_A": float(z_m.max()), "z_std_A": float(z_m.std()),
                   "z_std_all_master_A": float(z_all.std()),
                   "z_std_detrended_A": float(_detrended(z_m, theirs[:, :2]).std())}
    ours_stats = {"z_std_A": float(ours[:, 2].std()), "z_range_A": float(np.ptp(ours[:, 2]))}
    result_main = {
        **main_cmp, "n_model_atoms": int(m3.n_atoms),
        "n_matched_to_master": int(ms.n_matched),
        "match_mean_offset_view1_A": ms.mean_error,
        "matched_fraction": idn["matched_fraction"], "n_pairs": idn["n_pairs"],
        "tilt2_refined_deg": g2.tilt_deg, "axis_refined_deg": g2.axis_deg,
        "view2_rotation_deg": g2.rotation_deg, "view2_scale": g2.scale,
        "tilt2_nominal_deg": tilt2, "axis_nominal_deg": axis,
        "runtime_s": rec.runtime_s, "timings_s": rec.timings_s,
        "warnings": list(m3.warnings), "ours_z": ours_stats, "fit2d": fit2d,
        "residuals": m3.residuals.to_dict(), "tilt_gauge": m3.params.get("tilt_gauge"),
        "sample_slope": m3.params.get("sample_slope"),
    }

    # ---- variants: the other gauges (same 2D models) ------------------------------
    from napari_grain3d.core.reconstruct import ReconstructSettings

    variants = {}
    for gauge, what in (("nominal", "tilt and axis held, mean slope measured"),
                        ("level", "tilt and axis refined, the sample's mean plane levelled")):
        print(f"\nvariant: tilt_gauge='{gauge}' ({what})…", flush=True)
        try:
            rs_g = ReconstructSettings(tilt1_deg=0.0, tilt2_deg=tilt2, axis_deg=axis, seed=0,
                                       tilt_gauge=gauge)
            rec_g = reconstruct_pair(v1p, v2p, tilt1_deg=0.0, tilt2_deg=tilt2, axis_deg=axis,
                                     fit_settings=fs, seed=0, model1=rec.model1,
                                     model2=rec.model2, settings=rs_g)
            og, tg, _ = match_to_master(rec_g, X[:, :2] + T0, X)
            cmp_g = compare_heights(og, tg)
            cmp_g.update(tilt2_refined_deg=rec_g.model.geometry2.tilt_deg,
                         axis_refined_deg=rec_g.model.geometry2.axis_deg,
                         sample_slope=rec_g.model.params.get("sample_slope"),
                         runtime_s=rec_g.runtime_s, warnings=list(rec_g.model.warnings))
        except (TypeError, ValueError, ReconstructionError) as e:
            cmp_g = {"error": f"{type(e).__name__}: {e}"}
            print(f"  failed: {cmp_g['error']}")
        variants[gauge] = cmp_g
    gauge_cmp = variants["nominal"]

    # ---- control (b): the opposite tilt sign, same 2D models --------------------
    print(f"\ncontrol: reconstruction with the opposite tilt sign (tilt2 = {-tilt2:+.3f}°)…",
          flush=True)
    try:
        rec_b = reconstruct_pair(v1p, v2p, tilt1_deg=0.0, tilt2_deg=-tilt2, axis_deg=axis,
                                 fit_settings=fs, seed=0, model1=rec.model1,
                                 model2=rec.model2)
        ob, tb, _ = match_to_master(rec_b, X[:, :2] + T0, X)
        flip_cmp = compare_heights(ob, tb)
        flip_cmp.update(tilt2_refined_deg=rec_b.model.geometry2.tilt_deg,
                        axis_refined_deg=rec_b.model.geometry2.axis_deg,
                        matched_fraction=rec_b.model.params["identification"]["matched_fraction"],
                        runtime_s=rec_b.runtime_s, warnings=list(rec_b.model.warnings))
        # it is our main result mirrored: compare their heights directly
        common, ia, ib = np.intersect1d(rec.model.index1, rec_b.model.index1,
                                        return_indices=True)
        flip_cmp["max_abs_z_plus_zflipped_vs_main_A"] = float(np.max(np.abs(
            rec.model.positions[ia, 2] + rec_b.model.positions[ib, 2]))) if len(common) else None
    except ReconstructionError as e:
        flip_cmp = {"error": str(e)}
        print(f"  failed: {e}")

    # ---- diagnostic: view 1 at its nominal 5.0 nm field of view -----------------
    nominal = None
    if not a.no_nominal_fov:
        print(f"\ndiagnostic: view 1 at the nominal {P1_nominal:.5f} Å/px (5.0 nm)…", flush=True)
        v2n = View(img1, P1_nominal, tilt_deg=tilt2, name="CH view 1 (nominal FOV)")
        t = time.perf_counter()
        mod2 = fit_atoms_2d(v2n, replace(fs, seed=0))
        ref = np.array([(x, y) for _, x, y in views[1]["atom"]]) * P1_nominal
        ds = detection_score(ref, mod2.positions, P1_nominal, v2n.shape, MATCH_TOL_A, 0.5,
                             valid=v2n.valid)
        nominal = {"fit2d_view1": {"n_atoms": int(mod2.n_atoms), "their_atoms_found": ds.recall,
                                   "mean_offset_A": ds.mean_error_A},
                   "scale_needed": P1_nominal / P0}
        msgs = []
        try:
            rec_n = reconstruct_pair(v1, v2n, tilt1_deg=0.0, tilt2_deg=tilt2, axis_deg=axis,
                                     fit_settings=fs, seed=0, model1=rec.model1, model2=mod2,
                                     progress=lambda pr: msgs.append((pr.phase, pr.message)))
            on, tn, _ = match_to_master(rec_n, X[:, :2] + T0, X)
            nominal.update(ok=True, **compare_heights(on, tn),
                           view2_scale=rec_n.model.geometry2.scale,
                           matched_fraction=rec_n.model.params["identification"][
                               "matched_fraction"])
        except (ReconstructionError, IdentificationError) as e:
            nominal.update(ok=False, error=str(e),
                           pipeline_identify=[m for ph, m in msgs if ph == "identify"])
            # what the identification makes of it (public call, default tolerance)
            el1 = eligible_atoms(rec.model1.positions, P0, v1.shape, v1.valid)
            el2 = eligible_atoms(mod2.positions, P1_nominal, v2n.shape, v2n.valid)
            try:
                ii = identify_atoms(rec.model1.positions, mod2.positions, 0.0, tilt2, axis,
                                    eligible1=el1, eligible2=el2, seed=0)
                s = ii.summary()
                s.pop("matrix")
                nominal["identification"] = s
            except Exception as e2:                              # noqa: BLE001
                nominal["identification"] = {"error": f"{type(e2).__name__}: {e2}"}
        nominal["runtime_s"] = time.perf_counter() - t
        if nominal["ok"]:
            print(f"  reconstructed: view-2 scale {nominal['view2_scale']:.4f}, mean |Δz| "
                  f"{nominal['mean_abs_dz_A']:.3f} Å")
        else:
            print(f"  failed: {nominal['error']}")
            for m in nominal["pipeline_identify"]:
                print(f"  pipeline's identification: {m}")
            s = nominal["identification"]
            if "error" not in s:
                print(f"  identification: {s['matched_fraction']:.1%} of the overlap, "
                      f"similarity rotation {s['rotation_deg']:.1f}°, scale {s['scale']:.3f} "
                      f"(the true map needs {nominal['scale_needed']:.3f}; default "
                      f"scale_range 0.9–1.1), {s['n_anchors']} defect anchors, margin "
                      f"{s['anchor_margin']}")
            else:
                print(f"  identify_atoms: {s['error']}")
            f2 = nominal["fit2d_view1"]
            print(f"  2D fit at that pixel size: {f2['n_atoms']} atoms, "
                  f"{f2['their_atoms_found']:.1%} of their view-1 atoms found")

    total = time.perf_counter() - t_start
    # ---- table ---------------------------------------------------------------------
    rows = [(f"ours, default ('{m3.params['tilt_gauge']}')", main_cmp),
            ("ours, tilt_gauge='nominal'", variants["nominal"]),
            ("ours, tilt_gauge='level'", variants["level"]),
            ("control a: our z → −z", mirror_cmp),
            ("control b: tilt sign flipped", flip_cmp)]
    print("\n" + "=" * 96)
    print(f"{'':<30}{'matched':>8}{'r(z)':>8}{'r detr':>8}{'r raw':>8}{'mean|Δz| Å':>12}"
          f"{'rms Δz Å':>10}{'in-plane Å':>12}")
    for name, r in rows:
        if "error" in r:
            print(f"{name:<30}  failed: {r['error'][:60]}")
            continue
        print(f"{name:<30}{r['n_matched']:>8d}{r['pearson_z_aligned']:>8.3f}"
              f"{r['pearson_z_detrended']:>8.3f}{r['pearson_z_raw']:>8.3f}{r['mean_abs_dz_A']:>12.3f}"
              f"{r['rms_dz_A']:>10.3f}{r['mean_in_plane_A']:>12.3f}")
    print("-" * 96)
    print(f"their heights (matched atoms): range {truth_stats['z_range_A']:.2f} Å "
          f"({truth_stats['z_min_A']:+.2f} … {truth_stats['z_max_A']:+.2f}), std "
          f"{truth_stats['z_std_A']:.3f} Å (detrended {truth_stats['z_std_detrended_A']:.3f}); "
          f"ours std {ours_stats['z_std_A']:.3f} Å")
    print(f"tilt2 refined {g2.tilt_deg:+.3f}° (nominal {tilt2:+.3f}°), axis refined "
          f"{g2.axis_deg:.3f}° (nominal {axis:.3f}°), view-2 rotation {g2.rotation_deg:+.3f}°, "
          f"scale {g2.scale:.4f}")
    print(f"identification: {idn['n_pairs']} pairs, matched_fraction {idn['matched_fraction']:.3f}"
          f", {idn['n_anchors']} defect anchors (margin {idn['anchor_margin']}); "
          f"{m3.n_atoms} model atoms, {ms.n_matched} matched to MASTER (mean view-1 offset "
          f"{ms.mean_error:.3f} Å)")
    print(f"runtime: reconstruct_pair {rec.runtime_s:.1f} s (" + ", ".join(
        f"{k} {v:.1f}" for k, v in rec.timings_s.items() if k != "total") + f"); script {total:.1f} s")
    if m3.warnings:
        print("warnings: " + "; ".join(m3.warnings))
    print("=" * 96)

    res = {**out, "convention": conv, "truth": truth_stats, "main": result_main,
           "variant_tilt_gauge_nominal": gauge_cmp, "variant_tilt_gauge_level": variants["level"], "control_mirrored_z": mirror_cmp, "control_flipped_tilt": flip_cmp,
           "diagnostic_nominal_fov_view1": nominal, "fit_settings": fs.to_dict(),
           "script_runtime_s": total}
    od = Path(a.out)
    od.mkdir(parents=True, exist_ok=True)
    (od / "ch_reconstruction.json").write_text(json.dumps(res, indent=2, default=_json))
    print(f"written {od / 'ch_reconstruction.json'}")
    return 0


def _json(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


if __name__ == "__main__":
    sys.exit(main())
