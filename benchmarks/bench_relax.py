"""How the paper-size LCBOP minimisation scales with the number of MPI ranks.

The shipped ad-dimer crop (``tests/data/addimer_crop.extxyz``, an
LCBOP-relaxed integrated ad-dimer) is embedded as ``grain3d relax`` embeds a
model (``core/embedding.py``) in the paper's 72 × 62 nm pristine supercell
(about 171,000 atoms), and LAMMPS runs a fixed number of conjugate-gradient
steps (a force target no run reaches, so every run does the same work) on
1, 2, … ranks (``core/relax.iter_relax_lcbop_mpi``: the wheel's ``mpiexec``).
Printed: wall time, time per step and per atom-step, speed-up over one rank
and parallel efficiency, with the load average (other jobs on the machine
inflate the times).  More ranks than cores oversubscribe and are shown as such.

The wall time of a whole minimisation to 1e-3 eV/Å is what ``grain3d relax``
prints and records in ``relax.json`` (``relax.stages[*].wall_s``); this script
gives the per-step cost and its scaling.

    python benchmarks/bench_relax.py [--steps 200] [--ranks 1 2] [--supercell-nm 72x62]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _units import load_average  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--ranks", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--supercell-nm", default="72x62")
    args = ap.parse_args(argv)
    from ase.io import read

    from napari_grain3d.core import relax
    from napari_grain3d.core.embedding import embed_model
    from napari_grain3d.core.relax_model import parse_supercell_nm

    if not relax.lammps_available():
        sys.exit("LAMMPS with LCBOP is not installed: pip install 'napari-grain3d[relax]'")
    here = Path(__file__).resolve().parent.parent
    pos = read(here / "tests" / "data" / "addimer_crop.extxyz").get_positions()
    emb = embed_model(pos, parse_supercell_nm(args.supercell_nm))
    n = emb.info["n_atoms"]
    print(f"ad-dimer crop ({len(pos)} atoms) in a {emb.info['supercell_nm'][0]:.1f} × "
          f"{emb.info['supercell_nm'][1]:.1f} nm supercell: {n} atoms; {args.steps} CG steps "
          f"per run; {os.cpu_count()} cores")
    rows = []
    for r in args.ranks:
        load0 = load_average()
        t0 = time.perf_counter()
        gen = relax.iter_relax_lcbop_mpi(emb.structure, emb.cell_A, n_ranks=r,
                                         relax_cell="none", fmax_eV_A=1e-12,
                                         max_steps=args.steps, max_rounds=1)
        while True:
            try:
                next(gen)
            except StopIteration as stop:
                out = stop.value
                break
        wall = time.perf_counter() - t0
        inner = out.info["relax"]["wall_s"]
        steps = out.info["relax"]["steps"]
        rows.append((r, wall, inner, steps, load0, load_average()))
        print(f"  {r} rank(s): {wall:.1f} s wall ({inner:.1f} s in LAMMPS), {steps} steps",
              flush=True)
    print(f"\n{'ranks':>5} {'LAMMPS s':>9} {'s/step':>8} {'µs/atom-step':>13} {'speed-up':>9} "
          f"{'efficiency':>10}  load average before → after")
    for r, wall, inner, steps, l0, l1 in rows:
        per = inner / steps
        sp = (rows[0][2] / rows[0][3]) / per
        note = "  (more ranks than cores)" if r > (os.cpu_count() or 1) else ""
        print(f"{r:5d} {inner:9.1f} {per:8.3f} {1e6 * per / n:13.2f} {sp:9.2f} "
              f"{sp / r * rows[0][0]:10.2f}  {l0} → {l1}{note}")


if __name__ == "__main__":
    main()
