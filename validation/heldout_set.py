"""Held-out-style two-view set (issue 8): relaxed structures imaged by abTEM.

For each structure, two clean MAADF images are simulated with abTEM
(``validation/abtem_stem.py``) and cached under ``--out`` (default
``validation/out/heldout/``); noise is drawn later by
``validation/validate_heldout.py``.

Imaging (the acceptance of issue 8): 200×200 px at 0.16 Å, 60 kV, 30 mrad
(abTEM's soft aperture edge), MAADF 60–200 mrad, abTEM's Lobato potential
(infinite projection, 0.075 Å sampling), band-limited transmission function
and probe, one slice per 40×40-position scan tile with the tile's height as a
defocus offset (a tilted sample is not all in focus), scanned by
``abtem_stem.maadf_image`` (its fast engine agrees with abTEM's own
``Probe.scan`` to 2·10⁻⁶); no frozen phonons, no source size (applied with the
noise).
View 1 at 0°; view 2 tilted 20° about an axis at 15°, shifted by a few Å,
re-found 1.5° rotated and 0.6 % magnified.  Each view has its own residual
aberrations of a corrected probe, drawn per pair and view from a fixed seed:
|C10| and C12 0.5–1.5 nm, C21 and C23 10–40 nm, C30 1–4 µm (log-uniform),
random angles; focus set on the mean height of the field.  (``--aberrations
fewnm``: |C10|, C12 2–5 nm and C30 1–10 µm, at which 30 mrad does not resolve
the lattice.)

Geometry (docs/conventions.md): view k sees ``p = A_k P(R_u(β_k) r) + t_k``.
The atoms handed to abTEM for view 2 are ``R_u(β2) r`` from
:func:`napari_grain3d.core.geometry.rotation_about_axis`, rotated by ψ2 in the
plane; the magnification s2 is a scan step of ``P / s2`` on the sample and the
shift ``t2 / s2``.  Every image is checked against
:func:`napari_grain3d.core.geometry.project`: the project's fast model at the
projected true atoms must fit the abTEM image with a sub-pixel shift below
0.05 Å with r > 0.9, with view 2's axis mirrored (−15°) it must fit clearly
worse (r lower by > 0.05) and with its tilt mirrored not better (a mirrored
tilt only moves atoms off z = 0).  The model's footprint there is the probe
intensity point-reflected (|ψ(−r)|²), which is what a scanned probe images:
for coma and 3-fold astigmatism this differs from the project's documented
footprint |ψ(r)|² (recorded as ``unreflected_best_shift_A``).

Pairs: ``<structure>[_<px>][_masked|_3views]``.  A field of other than
200×200 px carries its size in the name (``--field-px N``; the structures in
``FIELD_PX`` default to theirs: ``gb_13.2_annealed_kink14_bump_512``, 82 Å
square).  ``_masked``: view 2 also images a clump of amorphous carbon above
the sheet (``CONTAMINATION``: ~10×15 Å, 3.2–11 Å above it, off the centre and
the boundary; imaged by abTEM with the sheet, the tiles' defocus from the
sheet's height alone) and its mask (footprint + 1.6 Å, True = masked) is
``view2_mask.npy``, the view's ``mask_file`` in ``pair.json`` (the clump's
atoms, microscope frame, ``view2_contamination.npy``; the projection check
uses the pixels outside the mask).  ``_3views``: a third view ``V3``, tilted
−15° about the same 15° axis.  Without ``--pairs``: every structure at its
field size plus ``VARIANT_PAIRS`` (the sharp 13.2°, 21.8° and 27.8°
boundaries masked, the sharp 13.2° in three views).

Structures: every ``*.extxyz`` in ``--structures`` (default
``validation/out/structures``; ASE extended XYZ in Å, ``info`` keys ``kind``,
``theta_deg``, ``kink_deg``), plus the pristine lattice ``periodic`` (which the
pipeline must refuse).  With ``--builders`` (or when the folder is empty) the
project's unrelaxed builders (``core/structures.py``) stand in.  Periodic cells
(``pbc``) are repeated to cover the field; a finite structure must cover the
field and 4 Å beyond it in both views, or the script says so and stops.

    python validation/heldout_set.py [--structures DIR] [--out DIR] [--pairs NAME ...]
        [--field-px N] [--builders] [--force] [--list]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
import zlib
from pathlib import Path

import numpy as np
from scipy.optimize import minimize
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.dont_write_bytecode = True

from napari_grain3d.core import geometry  # noqa: E402
from napari_grain3d.core.probe import footprint_table  # noqa: E402
from napari_grain3d.core.simulate import render  # noqa: E402
from napari_grain3d.core.structures import (Structure, add_kink, add_stone_wales,  # noqa: E402
                                            grain_boundary, graphene)
from napari_grain3d.core.types import Aberrations, ProbeParams  # noqa: E402

HERE = Path(__file__).resolve().parent
N_PX = 200
PIXEL_A = 0.16
TILT1, TILT2, AXIS = 0.0, 20.0, 15.0
V2 = dict(rotation_deg=1.5, scale=1.006, shift_A=(2.3, -1.7))
PAD_PX = 4            # simulated beyond the field, cropped after the source blur
MARGIN_A = 4.0        # abTEM tile margin; atoms must reach this far beyond the scan
BUILDER_SIDE_A = 58.0
# a third view (pairs "<structure>_3views"): tilted the other way about the same axis
V3 = dict(tilt_deg=-15.0, axis_deg=AXIS, rotation_deg=-1.0, scale=0.996, shift_A=(-1.8, 2.6))
# field size (px) of a structure's pair where it is not N_PX; the name carries it
FIELD_PX = {"gb_13.2_annealed_kink14_bump": 512}
# variants: "masked" = a contamination clump in view 2, masked; "3views" = V3 added
VARIANTS = ("masked", "3views")
VARIANT_PAIRS = ["gb_13.2_sharp_masked", "gb_21.8_sharp_masked", "gb_27.8_sharp_masked",
                 "gb_13.2_sharp_3views"]
# the clump (in view 2 of the "masked" pairs): ~10 Å across x, 15 Å along y of
# the image, centred at 23 % / 66 % of the field (a grain, off the centre and
# the boundary), 3.2 Å above the sheet (toward the source), up to 8 Å thick,
# amorphous carbon (0.11 atoms/Å³, none closer than 1.35 Å).  Its mask: the
# pixels within 1 Å of a projected clump atom (holes filled), grown by 1.6 Å.
CONTAMINATION = dict(centre_frac=(0.23, 0.66), size_A=(10.0, 15.0), gap_A=3.2,
                     thickness_A=8.0, density=0.11, min_dist_A=1.35, footprint_A=1.0,
                     mask_margin_A=1.6)


# --------------------------------------------------------------------------- #
# Structures
# --------------------------------------------------------------------------- #
def builder_structures() -> dict:
    """Unrelaxed stand-ins made with the project's builders (Å)."""
    S = BUILDER_SIDE_A
    out = {}
    for (n, m), kink, sw in (((3, 2), 6.0, False), ((5, 1), 0.0, True),
                             ((2, 1), 10.0, True), ((3, 1), 4.0, False)):
        st = grain_boundary(lattice_vector=(n, m), size=(S, S))
        if sw:
            st = add_stone_wales(st, centre=(0.3 * S, 0.6 * S))
        if kink:
            st = add_kink(st, kink)
        st.info.update(kind="grain_boundary", kink_deg=kink, source="builder")
        out[f"gb_{st.info['theta_deg']:.1f}_builder_kink{kink:g}"] = st
    # sloped (5° across the tilt axis) and rippled (≥ 0.3 Å rms) boundary
    st = grain_boundary(lattice_vector=(5, 3), size=(S, S))
    x, y = st.positions[:, 0], st.positions[:, 1]
    st.positions[:, 2] += (0.35 * np.sin(2 * np.pi * x / 23.0 + 0.4)
                           + 0.3 * np.sin(2 * np.pi * y / 17.0 + 1.1))
    c = np.array([S / 2, S / 2, 0.0])
    st.positions = (st.positions - c) @ geometry.rotation_about_axis(5.0, AXIS).T + c
    st.info.update(kind="grain_boundary", kink_deg=0.0, slope_deg=5.0, source="builder")
    out["gb_sloped_rippled_builder"] = st
    # a stand-in for the ad-dimer: Stone–Wales defect under a 2.4 Å bump, no boundary
    from napari_grain3d.core.structures import add_bump
    st = add_bump(add_stone_wales(graphene((S, S), 7.0), centre=(S / 2, S / 2)), 2.4, 2.5,
                  centre=(S / 2, S / 2))
    st.info.update(kind="addimer_standin", source="builder")
    out["addimer_builder"] = st
    return out


def periodic_structure() -> Structure:
    st = graphene((BUILDER_SIDE_A, BUILDER_SIDE_A), 11.0)
    st.info.update(kind="pristine", source="builder")
    return st


def read_structure(path: Path) -> Structure:
    """An extxyz file as a :class:`Structure`.  The field is centred on the
    cell's centre (where the relaxation script puts the feature); periodic
    directions (``pbc``) are repeated once on each side to cover the field."""
    from ase.io import read

    atoms = read(path, format="extxyz")
    pos, Z = atoms.get_positions(), atoms.get_atomic_numbers()
    L = np.diag(np.asarray(atoms.cell))[:2]
    if np.all(L > 0):
        centre = np.asarray(atoms.cell)[:2, :2].sum(axis=0) / 2
    else:
        centre = (pos[:, :2].min(axis=0) + pos[:, :2].max(axis=0)) / 2
    for i in range(2):
        if atoms.pbc[i]:
            e = np.asarray(atoms.cell)[i]
            pos = np.concatenate([pos + n * e for n in (-1, 0, 1)])
            Z = np.concatenate([Z] * 3)
    info = {k: (v.item() if getattr(v, "size", 0) == 1 else
                (v.tolist() if hasattr(v, "tolist") else v)) for k, v in atoms.info.items()}
    info.update(source=str(path), field_centre_A=[float(c) for c in centre])
    return Structure(pos, Z, info)


def cut_to_field(st: Structure, n_px: int) -> Structure:
    """A structure read from a file, cut to the square of half-width
    ``field/2 + MARGIN_A + 10 Å`` about its field centre (for 200 px exactly
    the cut ``read_structure`` made before fields of other sizes existed)."""
    if "field_centre_A" not in st.info:
        return st
    need = n_px * PIXEL_A / 2 + MARGIN_A + 10.0
    keep = np.all(np.abs(st.positions[:, :2] - np.asarray(st.info["field_centre_A"])) < need,
                  axis=1)
    return Structure(st.positions[keep], st.Z[keep], dict(st.info))


def collect_structures(folder: Path, builders: bool) -> dict:
    files = sorted(folder.glob("*.extxyz")) if folder.is_dir() else []
    if builders or not files:
        sts = builder_structures()
    else:
        sts = {f.stem: read_structure(f) for f in files}
    sts["periodic"] = periodic_structure()
    return sts


def place(st: Structure, n_px: int = N_PX) -> Structure:
    """Centre the structure's atoms on the field (x, y) and its field's mean height on z = 0."""
    pos = st.positions.copy()
    lo, hi = pos[:, :2].min(axis=0), pos[:, :2].max(axis=0)
    here = np.asarray(st.info.get("field_centre_A", (lo + hi) / 2), float)
    centre = np.array([(n_px - 1) / 2 * PIXEL_A] * 2)
    pos[:, :2] += centre - here
    inside = np.all((pos[:, :2] > -0.5 * PIXEL_A) & (pos[:, :2] < (n_px - 0.5) * PIXEL_A), 1)
    pos[:, 2] -= pos[inside, 2].mean()
    return Structure(pos, st.Z, dict(st.info))


# --------------------------------------------------------------------------- #
# Views
# --------------------------------------------------------------------------- #
def view_geometries(n_views: int = 2) -> list[dict]:
    g = [dict(tilt_deg=TILT1, axis_deg=AXIS, rotation_deg=0.0, scale=1.0, shift_A=(0.0, 0.0)),
         dict(tilt_deg=TILT2, axis_deg=AXIS, **V2)]
    if n_views >= 3:
        g.append(dict(V3, shift_A=tuple(V3["shift_A"])))
    return g[:n_views]


# --------------------------------------------------------------------------- #
# Pairs: a structure, a field size and a variant
# --------------------------------------------------------------------------- #
def pair_name(structure: str, n_px: int = N_PX, variant: str | None = None) -> str:
    """``<structure>[_<n_px>][_<variant>]``: the size only where it is not 200 px."""
    return structure + ("" if n_px == N_PX else f"_{n_px}") + (f"_{variant}" if variant else "")


def parse_pair(name: str, structures) -> dict:
    """The pair a name stands for: structure, field size (px) and variant."""
    variant = None
    for v in VARIANTS:
        if name.endswith("_" + v):
            variant, name = v, name[: -len(v) - 1]
            break
    n_px = None
    head, _, tail = name.rpartition("_")
    if head and tail.isdigit() and name not in structures:
        name, n_px = head, int(tail)
    if name not in structures:
        raise SystemExit(f"no structure {name!r} for this pair (structures: "
                         f"{', '.join(sorted(structures))})")
    return dict(structure=name, n_px=n_px, variant=variant)


def pair_specs(structures, names=None, field_px=None) -> dict:
    """Pair name → spec.  Without ``names``: every structure at its field size
    (``FIELD_PX``, else 200 px) and the variant pairs of ``VARIANT_PAIRS``
    whose structure exists.  ``field_px`` sets the size of every pair whose
    name gives none (the name then carries it)."""
    if names is None:
        names = list(structures) + [n for n in VARIANT_PAIRS if parse_pair_ok(n, structures)]
    out = {}
    for n in names:
        spec = parse_pair(n, structures)
        if spec["n_px"] is None:
            spec["n_px"] = field_px or FIELD_PX.get(spec["structure"], N_PX)
        elif field_px and field_px != spec["n_px"]:
            raise SystemExit(f"{n}: the name says {spec['n_px']} px, --field-px {field_px}")
        out[pair_name(spec["structure"], spec["n_px"], spec["variant"])] = spec
    return out


def parse_pair_ok(name, structures) -> bool:
    try:
        parse_pair(name, structures)
        return True
    except SystemExit:
        return False


# --------------------------------------------------------------------------- #
# Contamination: a clump of amorphous carbon above the sheet, in one view
# --------------------------------------------------------------------------- #
def contamination_clump(mf, step, n_px, name, c=None):
    """Random carbon atoms in a dome above the sheet, in the microscope frame
    ``mf`` of one view: an elliptical footprint of ``CONTAMINATION["size_A"]``
    (x, y of the image) centred at ``centre_frac`` of the field, from
    ``gap_A`` to ``gap_A + thickness_A`` above the local sheet (toward the
    source, −z), ``density`` atoms/Å³, no two closer than ``min_dist_A``.
    Returns (K, 3) positions in the frame of ``mf``."""
    c = dict(CONTAMINATION, **(c or {}))
    rng = np.random.default_rng(zlib.crc32(f"{name}/contamination".encode()))
    a, b = c["size_A"][0] / 2, c["size_A"][1] / 2
    T = c["thickness_A"]
    centre = np.asarray(c["centre_frac"], float) * n_px * PIXEL_A   # image Å (x, y)
    scale = PIXEL_A / step
    n_target = int(round(c["density"] * (2 / 3) * math.pi * a * b * T))
    sheet = cKDTree(mf[:, :2] * scale)
    got = []
    for _ in range(200 * n_target):
        if len(got) >= n_target:
            break
        u = rng.uniform(-1, 1, 2)
        rho2 = float(u @ u)
        t = rng.uniform(0, T)
        if rho2 >= 1 or t > T * math.sqrt(1 - rho2):
            continue
        xy = centre + u * [a, b]
        near = sheet.query_ball_point(xy, 3.0)
        z = float(mf[near, 2].mean()) - c["gap_A"] - t
        q = np.r_[xy / scale, z]
        if got and np.min(np.linalg.norm(np.asarray(got) - q, axis=1)) < c["min_dist_A"]:
            continue
        got.append(q)
    return np.asarray(got)


def contamination_mask(clump_px, shape):
    """The footprint (pixels within ``footprint_A`` of a projected clump atom,
    holes filled) grown by ``mask_margin_A``: True = masked."""
    from scipy.ndimage import binary_fill_holes, distance_transform_edt

    c = CONTAMINATION
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    d, _ = cKDTree(clump_px).query(np.c_[xx.ravel(), yy.ravel()])
    foot = binary_fill_holes((d * PIXEL_A <= c["footprint_A"]).reshape(shape))
    grow = distance_transform_edt(~foot) * PIXEL_A
    return grow <= c["mask_margin_A"], foot


# Residual aberrations (Å).  The phase each order may add at the 30 mrad aperture
# edge before the probe visibly degrades (π/4): C10, C12 ≈ 13 Å, C21, C23
# ≈ 680 Å, C30 ≈ 3 µm.  "A few nm" of defocus and 2-fold astigmatism is 2–4× that:
# the lattice is then not resolved (--aberrations fewnm makes such a set).
ABERRATION_RANGES = {
    "corrected": dict(C10=(5, 15), C12=(5, 15), C21=(100, 400), C23=(100, 400),
                      C30_um=(1, 4)),
    "fewnm": dict(C10=(20, 50), C12=(20, 50), C21=(100, 400), C23=(100, 400),
                  C30_um=(1, 10)),
}


def draw_aberrations(name: str, k: int, kind: str = "corrected") -> Aberrations:
    """Residual aberrations of a corrected probe, fixed per pair and view."""
    r = ABERRATION_RANGES[kind]
    rng = np.random.default_rng(zlib.crc32(f"{name}/view{k}".encode()))
    ang = rng.uniform(0, 360, 3)
    lo, hi = np.log10(r["C30_um"][0] * 1e4), np.log10(r["C30_um"][1] * 1e4)
    return Aberrations(C10=float(rng.choice([-1, 1]) * rng.uniform(*r["C10"])),
                       C12=float(rng.uniform(*r["C12"])), phi12=float(ang[0]),
                       C21=float(rng.uniform(*r["C21"])), phi21=float(ang[1]),
                       C23=float(rng.uniform(*r["C23"])), phi23=float(ang[2]),
                       C30=float(10 ** rng.uniform(lo, hi)))


def microscope_frame(positions, g):
    """Atoms as abTEM sees them for view geometry ``g``: ``(x, y)`` physical on
    a scan of step ``P/s`` whose pixel (col, row) is the image's, z along the beam."""
    r = np.asarray(positions, float) @ geometry.rotation_about_axis(g["tilt_deg"],
                                                                    g["axis_deg"]).T
    q = r[:, :2] @ geometry.in_plane(g["rotation_deg"]).T
    xy = q + np.asarray(g["shift_A"]) / g["scale"]
    # check: s·xy is exactly geometry.project (the conventions), to rounding
    p = geometry.project(positions, g["tilt_deg"], g["axis_deg"], g["shift_A"],
                         g["rotation_deg"], g["scale"])
    assert np.allclose(g["scale"] * xy, p, atol=1e-9)
    return np.c_[xy, r[:, 2]]


def coverage_gap(xy, step_A, n_px, margin_A):
    """Largest distance (Å) from a point of the scan + margin to the nearest atom."""
    g = np.arange(-margin_A, n_px * step_A + margin_A, 0.5)
    X, Y = np.meshgrid(g, g)
    d, _ = cKDTree(xy).query(np.c_[X.ravel(), Y.ravel()])
    return float(d.max())


def _best_shift(image, truth_px, ab, valid=None):
    table = footprint_table(ProbeParams(aberrations=ab, source_sigma_A=0.0), PIXEL_A)
    sel = np.ones(image.size, bool) if valid is None else np.asarray(valid, bool).ravel()

    def cost(d):
        m = render(image.shape, truth_px + d / PIXEL_A, 1.0, table, 0.0)
        return -np.corrcoef(m.ravel()[sel], image.ravel()[sel])[0, 1]

    opt = minimize(cost, np.zeros(2), method="Nelder-Mead",
                   options=dict(xatol=1e-4, fatol=1e-7, initial_simplex=[[0, 0], [0.03, 0],
                                                                          [0, 0.03]]))
    return -opt.fun, [float(v) for v in opt.x]


def point_reflected(ab: Aberrations) -> Aberrations:
    """The aberrations whose probe intensity is ``|ψ(−r)|²``: odd orders negated.

    A STEM image of a point scatterer at r_j is ``|ψ(r_j − r)|²`` over probe
    positions r, the probe intensity point-reflected; even aberrations (C10,
    C12, C30) give a centrosymmetric probe, coma and 3-fold do not."""
    return Aberrations(**{**ab.to_dict(), "C21": -ab.C21, "C23": -ab.C23})


def projection_check(image, truth_px, ab: Aberrations, mirrored_px=None, axis_px=None,
                     valid=None):
    """Fit the project's fast model at the projected true atoms to an abTEM image.

    The model's footprint is the point-reflected probe (see
    :func:`point_reflected`).  Returns the Pearson r, the best common
    sub-pixel shift (Å) of the atoms, the r of mirrored-tilt and mirrored-axis
    controls, and the
    best shift with the unreflected probe (the footprint as documented).
    ``valid`` (bool image): only these pixels count (a masked contamination)."""
    out = dict(unreflected_best_shift_A=_best_shift(image, truth_px, ab, valid)[1])
    table = footprint_table(ProbeParams(aberrations=point_reflected(ab), source_sigma_A=0.0),
                            PIXEL_A)
    sel = np.ones(image.size, bool) if valid is None else np.asarray(valid, bool).ravel()
    img = image.ravel()[sel]

    def fit(px):
        m = render(image.shape, px, 1.0, table, 0.0).ravel()[sel]
        A = np.c_[m, np.ones(m.size)]
        c, *_ = np.linalg.lstsq(A, img, rcond=None)
        return A @ c

    def cost(d):
        return -np.corrcoef(fit(truth_px + d / PIXEL_A), img)[0, 1]

    opt = minimize(cost, np.zeros(2), method="Nelder-Mead",
                   options=dict(xatol=1e-4, fatol=1e-7, initial_simplex=[[0, 0], [0.03, 0],
                                                                          [0, 0.03]]))
    out.update(r_at_truth=-cost(np.zeros(2)), r_best=-opt.fun,
               best_shift_A=[float(v) for v in opt.x])
    if mirrored_px is not None:
        out["r_mirrored_tilt"] = float(np.corrcoef(fit(mirrored_px), img)[0, 1])
    if axis_px is not None:
        out["r_mirrored_axis"] = float(np.corrcoef(fit(axis_px), img)[0, 1])
    return out


def simulate_pair(name, st, outdir: Path, args, log, spec=None):
    from abtem_stem import maadf_image

    spec = spec or dict(structure=name, n_px=N_PX, variant=None)
    n_px, variant = spec["n_px"], spec["variant"]
    st = place(cut_to_field(st, n_px), n_px)
    geoms = view_geometries(3 if variant == "3views" else 2)
    rec = dict(name=name, info=st.info, n_atoms=len(st), pixel_size_A=PIXEL_A,
               aberration_ranges=args.aberrations,
               shape=[n_px, n_px], pad_px=PAD_PX, views=[],
               structure=spec["structure"], field_px=n_px, variant=variant)
    for k, g in enumerate(geoms, 1):
        ab = draw_aberrations(name, k, args.aberrations)
        mf = microscope_frame(st.positions, g)
        step = PIXEL_A / g["scale"]
        gap = coverage_gap(mf[:, :2], step, n_px, MARGIN_A + PAD_PX * step)
        if gap > 3.0:     # rings up to ~12 atoms, but no vacuum at the edges
            raise SystemExit(f"{name}: view {k}: the structure leaves a {gap:.1f} Å hole "
                             f"within {MARGIN_A} Å of the field; give a larger structure "
                             f"(field {n_px * PIXEL_A:.0f} Å, tilted {g['tilt_deg']:g}°)")
        truth_A = geometry.project(st.positions, g["tilt_deg"], g["axis_deg"], g["shift_A"],
                                   g["rotation_deg"], g["scale"])
        in_field = mf[:, :2] / step
        in_field = np.all((in_field > -0.5) & (in_field < n_px - 0.5), axis=1)
        z_ref = float(mf[in_field, 2].mean())
        extra = {}
        atoms, Z, sheet = mf, st.Z, None
        mask = None
        if variant == "masked" and k == 2:
            clump = contamination_clump(mf, step, n_px, name)
            mask, foot = contamination_mask(clump[:, :2] / step, (n_px, n_px))
            atoms = np.r_[mf, clump]
            Z = np.r_[np.broadcast_to(st.Z, (len(mf),)), np.full(len(clump), 6)]
            sheet = np.r_[np.ones(len(mf), bool), np.zeros(len(clump), bool)]
            np.save(outdir / f"view{k}_mask.npy", mask)
            np.save(outdir / f"view{k}_contamination.npy", clump)
            c_px = clump[:, :2] / step
            extra = dict(mask_file=f"view{k}_mask.npy", contamination=dict(
                file=f"view{k}_contamination.npy", frame="microscope (x, y = pixel · "
                "P / scale, z along the beam; the sheet's frame as abTEM saw it)",
                n_atoms=int(len(clump)), **{k_: (list(v) if isinstance(v, tuple) else v)
                                            for k_, v in CONTAMINATION.items()},
                extent_px=[float(np.ptp(c_px[:, 0])), float(np.ptp(c_px[:, 1]))],
                footprint_px=int(foot.sum()), mask_px=int(mask.sum())))
            log(f"  {name} view {k}: contamination clump of {len(clump)} C atoms, "
                f"{np.ptp(c_px[:, 0]) * PIXEL_A:.1f}×{np.ptp(c_px[:, 1]) * PIXEL_A:.1f} Å, "
                f"mask {mask.sum()} px ({mask.mean():.1%} of the field)")
        pos = atoms + np.array([PAD_PX * step, PAD_PX * step, 0.0])
        log(f"  {name} view {k}: {len(st)} atoms, C10 {ab.C10:+.0f} C12 {ab.C12:.0f} "
            f"C21 {ab.C21:.0f} C23 {ab.C23:.0f} Å, C30 {ab.C30 / 1e4:.2f} µm")
        img, info = maadf_image(pos, Z, (n_px + 2 * PAD_PX,) * 2, step, ab, z_ref=z_ref,
                                tile_px=args.tile_px, margin_A=MARGIN_A,
                                pot_sampling=args.pot_sampling, height_atoms=sheet)
        np.save(outdir / f"view{k}_clean_padded.npy", img)
        crop = img[PAD_PX:-PAD_PX, PAD_PX:-PAD_PX]
        mir = wax = None
        if k >= 2:     # controls: the tilt mirrored (differs only by z), the axis mirrored
            mir = geometry.project(st.positions, -g["tilt_deg"], g["axis_deg"], g["shift_A"],
                                   g["rotation_deg"], g["scale"]) / PIXEL_A
            wax = geometry.project(st.positions, g["tilt_deg"], -g["axis_deg"], g["shift_A"],
                                   g["rotation_deg"], g["scale"]) / PIXEL_A
        chk = projection_check(crop, truth_A / PIXEL_A, ab, mir, wax,
                               valid=None if mask is None else ~mask)
        ok = (math.hypot(*chk["best_shift_A"]) < 0.05 and chk["r_at_truth"] > 0.9
              and (mir is None or (chk["r_mirrored_tilt"] <= chk["r_at_truth"]
                                   and chk["r_mirrored_axis"] < chk["r_at_truth"] - 0.05)))
        chk["passed"] = bool(ok)
        if mask is not None:
            chk["pixels"] = "outside the contamination mask"
        log(f"    abTEM {info['time_s']:.0f} s; projection check: r {chk['r_at_truth']:.4f}, "
            f"best shift ({chk['best_shift_A'][0]:+.3f}, {chk['best_shift_A'][1]:+.3f}) Å"
            + (f", mirrored tilt r {chk['r_mirrored_tilt']:.4f}, mirrored axis r "
               f"{chk['r_mirrored_axis']:.4f}" if mir is not None else "")
            + ("" if ok else "  FAILED"))
        if not ok:
            raise SystemExit(f"{name} view {k}: the abTEM image does not match "
                             f"geometry.project ({chk}); a frame or sign slip")
        rec["views"].append(dict(geometry={**g, "shift_A": list(g["shift_A"])},
                                 aberrations=ab.to_dict(), z_ref_A=z_ref, abtem=info,
                                 projection_check=chk, clean_file=f"view{k}_clean_padded.npy",
                                 detected_fraction_mean=float(crop.mean()), **extra))
    np.savez_compressed(outdir / "truth.npz", positions=st.positions, Z=st.Z)
    (outdir / "pair.json").write_text(json.dumps(rec, indent=2, default=_plain))
    return rec


def _plain(o):
    if isinstance(o, (np.generic,)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--structures", type=Path, default=HERE / "out" / "structures")
    ap.add_argument("--out", type=Path, default=HERE / "out" / "heldout")
    ap.add_argument("--pairs", nargs="*", default=None,
                    help="only these pairs: <structure>[_<px>][_masked|_3views] (default: "
                         "every structure at its field size, and VARIANT_PAIRS)")
    ap.add_argument("--field-px", type=int, default=None,
                    help="field size (px, square) of the pairs whose name gives none; the "
                         "name then carries it (<structure>_<px>); default 200, 512 for "
                         "the structures in FIELD_PX")
    ap.add_argument("--builders", action="store_true",
                    help="use the project's unrelaxed builders instead of --structures")
    ap.add_argument("--force", action="store_true", help="re-simulate cached pairs")
    ap.add_argument("--list", action="store_true", help="list the pairs and stop")
    ap.add_argument("--aberrations", choices=sorted(ABERRATION_RANGES), default="corrected",
                    help="ranges of the residual aberrations (see ABERRATION_RANGES)")
    ap.add_argument("--tile-px", type=int, default=40)
    ap.add_argument("--pot-sampling", type=float, default=0.075,
                    help="potential sampling, Å (0.075 reaches 216 mrad after "
                         "anti-aliasing, beyond the 200 mrad detector)")
    ap.add_argument("--precision", choices=["float32", "float64"], default="float32")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()

    def log(msg):
        print(f"[{time.perf_counter() - t0:7.0f} s] {msg}", flush=True)

    sts = collect_structures(args.structures, args.builders)
    specs = pair_specs(sts, args.pairs, args.field_px)
    names = list(specs)
    if args.list:
        for n in names:
            sp = specs[n]
            st = sts[sp["structure"]]
            print(n, len(cut_to_field(st, sp["n_px"])), f"{sp['n_px']} px", sp["variant"],
                  {k: st.info.get(k) for k in ("kind", "theta_deg", "kink_deg")})
        return
    from abtem_stem import configure_abtem
    abtem = configure_abtem(precision=args.precision)
    log(f"abTEM {abtem.__version__}; pairs: {', '.join(names)}")
    for n in names:
        d = args.out / n
        if (d / "pair.json").exists() and not args.force:
            log(f"  {n}: cached")
            continue
        d.mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        simulate_pair(n, sts[specs[n]["structure"]], d, args, log, specs[n])
        log(f"  {n}: done in {time.perf_counter() - t:.0f} s")


if __name__ == "__main__":
    main()
