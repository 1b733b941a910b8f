"""Energy minimisation (and short annealing) of carbon structures with LCBOP.

The paper relaxes its structures with the LCBOP bond-order potential in LAMMPS
until the forces are below 1e-3 eV/Å and the borders are strain free.  This
module does the same through LAMMPS's Python module, which comes with the
optional ``relax`` extra (``pip install 'napari-grain3d[relax]'``, i.e. the
``lammps`` wheel with MPICH from the package index; that wheel has
``pair_style lcbop`` and ships ``C.lcbop``).  No environment variable is needed:
the MPI library that the wheel links against is located and preloaded here.

Units are LAMMPS ``metal``: Å, eV, ps, K, bar.

:func:`relax_lcbop` in detail:

* ``cell=(Lx, Ly)`` makes the cell periodic in x and y (the atoms wrapped into
  ``[0, Lx) × [0, Ly)`` shifted to the structure's own origin); ``None`` is a
  finite flake in vacuum.  z is never periodic.  ``relax_cell`` also relaxes
  the periodic lengths until the in-plane stress is below ``stress_tol_N_m``,
  so that the borders are strain free.
* ``anneal_ps > 0`` first runs that many ps of MD at ``temperature_K``
  (Nosé–Hoover on the free atoms), then cools linearly to 300 K over
  ``cool_ps`` (default ``anneal_ps / 2``), then minimises.  During the MD the
  atoms are kept between reflecting walls at ``z0 ± slab_half_A`` (z0 = mean
  height), so the hot sheet cannot crumple; 0 keeps every atom at its height
  (a planar anneal), ``None`` sets no walls.  The minimisation is always
  unconstrained in z.
* The result's ``info`` has ``cell_A`` (the relaxed ``[Lx, Ly]``, absent for
  a flake) and ``relax`` = dict(potential, energy_eV, fmax_eV_A, stress_N_m,
  converged, anneal_ps, temperature_K, steps, wall_s, …).
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .io import jsonable
from .structures import Structure

__all__ = ["lammps_available", "lcbop_potential_file", "relax_lcbop", "iter_relax_lcbop_mpi",
           "mpiexec_path", "LCBOP_LATTICE_A"]

_INSTALL_HINT = ("LCBOP relaxation needs LAMMPS's Python module: "
                 "pip install 'napari-grain3d[relax]' (or pip install 'lammps[mpi]').")
_MASS_C = 12.011
#: LCBOP's graphene lattice constant (Å) as this LAMMPS gives it: a pristine
#: periodic cell relaxed to a 2D stress below 1e-4 N/m (tests/test_relax.py
#: checks it).  A sheet built at it has no strain to relax.
LCBOP_LATTICE_A = 2.45932
_BAR_A_TO_N_PER_M = 1e-5       # 1 bar × 1 Å of box height, as a 2D stress in N/m


def _preload_mpi():
    """Load the MPICH that the ``lammps`` wheel links against (``libmpi.so.12``).

    The wheel's ``liblammps.so`` only searches its own folders, and the
    ``mpich`` wheel installs ``libmpi`` into ``<prefix>/lib``; loading it here
    with global symbols lets ``liblammps.so`` resolve it without LD_LIBRARY_PATH.
    """
    candidates = []
    try:
        import importlib.metadata as md

        for f in md.files("mpich") or []:
            if Path(str(f)).name.startswith("libmpi.so"):
                candidates.append(Path(f.locate()).resolve())
    except Exception:      # mpich not installed as a wheel: try the usual places
        pass
    for prefix in {sys.prefix, sys.base_prefix}:
        candidates += sorted(Path(prefix, "lib").glob("libmpi.so*"))
    for c in sorted(set(candidates), key=lambda p: (len(p.name), str(p))):
        if c.is_file():
            try:
                ctypes.CDLL(str(c), mode=ctypes.RTLD_GLOBAL)
                return str(c)
            except OSError:
                continue
    return None


def _lammps_module():
    try:
        import lammps
    except ImportError as e:
        raise ImportError(_INSTALL_HINT) from e
    _preload_mpi()
    return lammps


def lammps_available() -> bool:
    """Whether a LAMMPS with ``pair_style lcbop`` can be started here.

    Returns
    -------
    bool
        True when it can.
    """
    try:
        lmp = _new_lammps()
    except Exception:
        return False
    try:
        return "lcbop" in lmp.available_styles("pair")
    finally:
        lmp.close()


def _new_lammps(screen: bool = False):
    lammps = _lammps_module()
    try:
        return lammps.lammps(cmdargs=["-log", "none", "-nocite"]
                             + ([] if screen else ["-screen", "none"]))
    except OSError as e:
        raise ImportError(f"LAMMPS's library could not be loaded ({e}). Reinstall it with its "
                          "MPI: pip install 'napari-grain3d[relax]'.") from e


def lcbop_potential_file() -> str:
    """Where the LCBOP potential file ``C.lcbop`` is.

    Returns
    -------
    str
        Its path: the one shipped in the ``lammps`` wheel, else in
        ``$LAMMPS_POTENTIALS``.

    Raises
    ------
    FileNotFoundError
        If it is in neither.
    """
    lammps = _lammps_module()
    places = [Path(lammps.__file__).parent / "share" / "lammps" / "potentials"]
    if os.environ.get("LAMMPS_POTENTIALS"):
        places.append(Path(os.environ["LAMMPS_POTENTIALS"]))
    for p in places:
        if (p / "C.lcbop").is_file():
            return str(p / "C.lcbop")
    raise FileNotFoundError(f"C.lcbop not found in {', '.join(map(str, places))}; reinstall "
                            "the lammps wheel or point LAMMPS_POTENTIALS at a folder with it.")


def _mask(n, sel, name):
    if sel is None:
        return np.zeros(n, bool)
    sel = np.asarray(sel)
    if sel.dtype == bool:
        if sel.shape != (n,):
            raise ValueError(f"{name} as a mask must have shape ({n},), got {sel.shape}")
        return sel.copy()
    m = np.zeros(n, bool)
    m[sel.astype(int)] = True
    return m


def relax_lcbop(structure: Structure, cell=None, *, fixed=None, fixed_z=None,
                relax_cell: str = "none", anneal_ps: float = 0.0,
                temperature_K: float = 2500.0, cool_ps: float | None = None,
                slab_half_A: float | None = 1.5, timestep_fs: float = 0.5,
                fmax_eV_A: float = 1e-3, stress_tol_N_m: float = 0.01,
                max_steps: int = 50000, max_rounds: int = 6, seed: int = 1,
                thermo_every: int = 0, progress=None) -> Structure:
    """Minimise a carbon structure with LCBOP (optionally after annealing it).

    Parameters
    ----------
    structure : Structure
        Carbon atoms (Å); other elements are refused.  The options in detail:
        see the module docstring.
    cell : tuple of float or None, optional
        ``(Lx, Ly)`` (Å) of a cell periodic in x and y; None for a flake.
    fixed, fixed_z : array_like of int or (N,) ndarray of bool, optional
        Atoms held in place (x, y and z); atoms whose z only is held.
    relax_cell : {"none", "xy", "x", "y"}, optional
        The periodic lengths also relaxed (needs ``cell``).
    anneal_ps, temperature_K, cool_ps : float, optional
        MD before the minimisation (ps) at this temperature (K), then cooled
        to 300 K over ``cool_ps`` (ps; None: ``anneal_ps / 2``).
    slab_half_A : float or None, optional
        Half-height (Å) of the MD's reflecting walls about the mean height.
    timestep_fs : float, optional
        MD time step (fs).
    fmax_eV_A, stress_tol_N_m : float, optional
        Targets: the largest force on a free atom (eV/Å); the in-plane 2D
        stress when relaxing the cell (N/m).
    max_steps, max_rounds : int, optional
        Caps on minimiser iterations per round (a round is reported through
        ``progress``) and on rounds (the cell is relaxed anew each round).
    seed : int, optional
        Velocity seed of the MD.
    thermo_every : int, optional
        If > 0, LAMMPS prints ``step energy fmax press`` to stdout every this
        many steps (a child process reports these as progress).
    progress : callable, optional
        ``progress(message: str)``.

    Returns
    -------
    Structure
        The relaxed atoms, continuous with the input (not wrapped), with
        ``info["cell_A"]`` and ``info["relax"]``.

    Raises
    ------
    ImportError
        When LAMMPS's Python module is not installed (names the extra).
    """
    t0, say = time.perf_counter(), progress or (lambda msg: None)
    pos0 = np.asarray(structure.positions, float)
    n = len(pos0)
    _check_relax_arguments(structure, n, relax_cell, cell)
    hold = _mask(n, fixed, "fixed")
    hold_z = _mask(n, fixed_z, "fixed_z") & ~hold
    potfile, lmp = lcbop_potential_file(), _new_lammps(screen=thermo_every > 0)
    try:
        box = _Box(pos0, cell)
        _set_up(lmp, box, n, hold, hold_z, thermo_every, potfile)
        if anneal_ps > 0:
            _anneal(lmp, n, hold, hold_z, anneal_ps, cool_ps, temperature_K, timestep_fs,
                    slab_half_A, float(pos0[:, 2].mean()), seed, say)
        fmax, stress, pxy = _minimise(lmp, n, hold, hold_z, box, relax_cell, fmax_eV_A,
                                      stress_tol_N_m, max_steps, max_rounds, say, t0)
        energy, steps = float(lmp.get_thermo("pe")), int(lmp.get_thermo("step"))
        x, (boxlo, boxhi) = _gather(lmp, "x", n), lmp.extract_box()[:2]
    finally:
        lmp.close()
    out, Lnew = box.unwrapped(x, pos0, boxlo, boxhi)
    info = dict(structure.info, **({} if cell is None else {"cell_A": [float(v) for v in Lnew]}))
    info["relax"] = dict(potential="LCBOP (Los & Fasolino 2003), LAMMPS", energy_eV=energy,
                         fmax_eV_A=fmax, stress_N_m=pxy and [float(p) for p in pxy],
                         converged=bool(fmax <= fmax_eV_A and stress <= stress_tol_N_m),
                         anneal_ps=float(anneal_ps), relax_cell=relax_cell,
                         temperature_K=float(temperature_K) if anneal_ps > 0 else None,
                         n_fixed=int(hold.sum()), steps=steps, wall_s=time.perf_counter() - t0)
    return Structure(out, structure.Z.copy(), info)


def _check_relax_arguments(structure, n, relax_cell, cell):
    if n == 0:
        raise ValueError("structure has no atoms to relax")
    if np.any(structure.Z != 6):
        raise ValueError("relax_lcbop handles carbon only (LCBOP); the structure has "
                         f"elements {sorted(set(structure.Z.tolist()))}")
    if relax_cell not in ("none", "xy", "x", "y"):
        raise ValueError(f"relax_cell must be 'none', 'xy', 'x' or 'y', got {relax_cell!r}")
    if relax_cell != "none" and cell is None:
        raise ValueError("relax_cell needs a periodic cell: pass cell=(Lx, Ly)")


class _Box:
    """LAMMPS's box for the atoms: periodic in x and y with ``cell`` (atoms
    wrapped in, shifted to the structure's own origin), else a finite flake in
    30 Å of vacuum; z never periodic."""

    def __init__(self, pos0, cell):
        self.cell = cell
        self.zlo, self.zhi = pos0[:, 2].min() - 30.0, pos0[:, 2].max() + 30.0
        if cell is not None:
            self.L = np.array([float(c) for c in cell])
            self.lo = np.array([pos0[:, 0].min(), pos0[:, 1].min()]) - 0.01   # none on the face
            self.hi = self.lo + self.L
            self.start = pos0.copy()
            self.start[:, :2] = self.lo + np.mod(pos0[:, :2] - self.lo, self.L)
            self.boundary = "p p f"
        else:
            self.lo = pos0[:, :2].min(axis=0) - 30.0
            self.hi = pos0[:, :2].max(axis=0) + 30.0
            self.start = pos0.copy()
            self.boundary = "f f f"

    def unwrapped(self, x, pos0, boxlo, boxhi):
        """The relaxed atoms continuous with the input, and the new cell lengths."""
        if self.cell is None:
            return x, None
        L = self.L
        Lnew = np.array([boxhi[0] - boxlo[0], boxhi[1] - boxlo[1]])
        # the cell's dilation moves each atom affinely about the low corner; the
        # rest is a small move, taken as its minimum image
        expect = np.asarray(boxlo[:2]) + (self.start[:, :2] - self.lo) * (Lnew / L)
        d = x[:, :2] - expect
        d -= Lnew * np.round(d / Lnew)
        out = x.copy()
        out[:, :2] = np.asarray(boxlo[:2]) + (pos0[:, :2] - self.lo) * (Lnew / L) + d
        return out, Lnew


def _set_up(lmp, box, n, hold, hold_z, thermo_every, potfile):
    """The box, the atoms, LCBOP, the output and the held atoms."""
    lo, hi = box.lo, box.hi
    for c in ["units metal", "atom_style atomic", "atom_modify map array sort 0 0.0",
              f"boundary {box.boundary}",
              f"region box block {lo[0]} {hi[0]} {lo[1]} {hi[1]} {box.zlo} {box.zhi}",
              "create_box 1 box", f"mass 1 {_MASS_C}"]:
        lmp.command(c)
    lmp.create_atoms(n, list(range(1, n + 1)), [1] * n, box.start.ravel().tolist())
    lmp.commands_list([
        "pair_style lcbop", f"pair_coeff * * {potfile} C",
        "neighbor 1.0 bin", "neigh_modify delay 0 every 1 check yes",
    ] + ([f"thermo {int(thermo_every)}", "thermo_style custom step pe fmax press",
          "thermo_modify flush yes norm no"] if thermo_every > 0 else ["thermo 0"]))
    _group(lmp, "held", hold)
    _group(lmp, "heldz", hold_z)
    _group(lmp, "free", ~hold)
    if hold.any():
        lmp.command("fix hold held setforce 0.0 0.0 0.0")
    if hold_z.any():
        lmp.command("fix holdz heldz setforce NULL NULL 0.0")


def _anneal(lmp, n, hold, hold_z, anneal_ps, cool_ps, temperature_K, timestep_fs,
            slab_half_A, zc, seed, say):
    """MD at ``temperature_K`` (Nosé–Hoover on the free atoms), then a linear
    cool to 300 K, between reflecting walls at ``zc ± slab_half_A``."""
    dt = timestep_fs / 1000.0
    cool = anneal_ps / 2 if cool_ps is None else cool_ps
    n_hot, n_cool = int(round(anneal_ps / dt)), int(round(cool / dt))
    lmp.command(f"timestep {dt}")
    lmp.command(f"velocity free create {temperature_K} {seed} mom yes rot no dist gaussian")
    if hold.any():
        lmp.command("velocity held set 0.0 0.0 0.0")
    if hold_z.any():
        lmp.command("velocity heldz set NULL NULL 0.0")
    if slab_half_A == 0:
        # a planar anneal: the bonds rearrange in the plane, and the
        # minimiser does not have to iron out thermal ripples afterwards
        lmp.command("velocity all set NULL NULL 0.0")
        lmp.command("fix slab all setforce NULL NULL 0.0")
    elif slab_half_A is not None:
        lmp.command(f"fix slab all wall/reflect zlo {zc - slab_half_A} "
                    f"zhi {zc + slab_half_A}")
    tdamp = 100 * dt
    say(f"annealing {n} atoms at {temperature_K:g} K for {anneal_ps:g} ps")
    planar = slab_half_A == 0
    if planar:
        lmp.command("compute txy free temp/partial 1 1 0")   # in-plane degrees only
    lmp.command(f"fix md free nvt temp {temperature_K} {temperature_K} {tdamp}")
    if planar:
        lmp.command("fix_modify md temp txy")
    lmp.command(f"run {n_hot}")
    lmp.command("unfix md")
    if n_cool > 0:
        say(f"cooling to 300 K over {cool:g} ps")
        lmp.command(f"fix md free nvt temp {temperature_K} 300.0 {tdamp}")
        if planar:
            lmp.command("fix_modify md temp txy")
        lmp.command(f"run {n_cool}")
        lmp.command("unfix md")
    if slab_half_A is not None:
        lmp.command("unfix slab")
    lmp.command("velocity all set 0.0 0.0 0.0")


def _minimise(lmp, n, hold, hold_z, box, relax_cell, fmax_eV_A, stress_tol_N_m, max_steps,
              max_rounds, say, t0):
    """Rounds of CG (then FIRE where CG's line search stalls), the cell relaxed
    while the stress is off; returns (largest force, stress, (σxx, σyy) or None)."""
    lmp.command("min_modify norm max")
    lmp.command("timestep 0.001")        # FIRE's initial step; it grows to 10×
    Lz = box.zhi - box.zlo
    fmax = stress = math.inf
    pxy = None
    for rnd in range(max_rounds):
        # CG converges the soft out-of-plane modes of a sheet in far fewer
        # steps than FIRE; FIRE finishes where CG's line search stalls
        # the cell moves only while the stress is off: with box/relax on, CG's
        # line searches stall short of tight force targets
        boxrelax = relax_cell != "none" and stress > stress_tol_N_m
        if boxrelax:
            dims = {"xy": "x 0.0 y 0.0 couple none", "x": "x 0.0", "y": "y 0.0"}[relax_cell]
            lmp.command(f"fix br all box/relax {dims} vmax 0.001 nreset 50")
        lmp.command("min_style cg")
        step0 = int(lmp.get_thermo("step"))
        lmp.command(f"minimize 0.0 {fmax_eV_A} {max_steps} {10 * max_steps}")
        capped = int(lmp.get_thermo("step")) - step0 >= max_steps
        if boxrelax:
            lmp.command("unfix br")
        if not capped and _fmax(lmp, n, hold, hold_z) > fmax_eV_A:
            lmp.command("min_style fire")
            lmp.command(f"minimize 0.0 {fmax_eV_A} {max_steps} {10 * max_steps}")
        fmax = _fmax(lmp, n, hold, hold_z)
        lmp.command("run 0")
        if box.cell is not None:
            pxx, pyy = lmp.get_thermo("pxx"), lmp.get_thermo("pyy")
            active = {"xy": (pxx, pyy), "x": (pxx,), "y": (pyy,), "none": ()}[relax_cell]
            stress = max([abs(p) * Lz * _BAR_A_TO_N_PER_M for p in active], default=0.0)
            pxy = (pxx * Lz * _BAR_A_TO_N_PER_M, pyy * Lz * _BAR_A_TO_N_PER_M)
        else:
            stress, pxy = 0.0, None
        shown = max((abs(v) for v in pxy), default=0.0) if pxy else stress
        say(f"round {rnd + 1}: max force {fmax:.2e} eV/Å, stress {shown:.3g} N/m, "
            f"step {int(lmp.get_thermo('step'))}, {time.perf_counter() - t0:.0f} s")
        if fmax <= fmax_eV_A and stress <= stress_tol_N_m:
            break
    return fmax, stress, pxy


def _group(lmp, name, mask):
    ids = np.flatnonzero(mask) + 1
    if len(ids) == 0:
        lmp.command(f"group {name} empty")
        return
    # long id lists go through a file-less chunked definition
    for k in range(0, len(ids), 2000):
        lmp.command(f"group {name} id " + " ".join(map(str, ids[k:k + 2000])))


def _fmax(lmp, n, hold, hold_z):
    """Largest force on a free atom (eV/Å), held components left out."""
    f = _gather(lmp, "f", n)
    f[hold] = 0.0
    f[hold_z, 2] = 0.0
    return float(np.sqrt((f**2).sum(axis=1)).max())


def _gather(lmp, name, n):
    data = lmp.gather_atoms(name, 1, 3)
    return np.ctypeslib.as_array(data, shape=(n * 3,)).reshape(n, 3).astype(float).copy()


def mpiexec_path() -> str | None:
    """The ``mpiexec`` to run LAMMPS on several ranks.

    Returns
    -------
    str or None
        The ``mpiexec`` of the MPICH that the ``lammps`` wheel links against
        (next to this Python, as the ``mpich`` wheel installs it), else the
        one on PATH; None if there is none.
    """
    here = Path(sys.executable).with_name("mpiexec")
    if here.is_file():
        return str(here)
    try:                               # a --user or other-prefix install of the wheel
        import importlib.metadata as md

        for f in md.files("mpich") or []:
            if Path(str(f)).name == "mpiexec":
                return str(Path(f.locate()).resolve())
    except Exception:                  # noqa: BLE001 - mpich not installed as a wheel
        pass
    return shutil.which("mpiexec")


def _rank() -> int:
    for var in ("PMI_RANK", "OMPI_COMM_WORLD_RANK", "PMIX_RANK"):
        if var in os.environ:
            return int(os.environ[var])
    return 0


def iter_relax_lcbop_mpi(structure: Structure, cell=None, *, n_ranks: int = 1, **kwargs):
    """:func:`relax_lcbop` in a child process, on ``n_ranks`` MPI ranks.

    With ``n_ranks > 1`` the child runs under the wheel's ``mpiexec`` (LAMMPS
    splits the cell over the ranks); with 1 it is a plain child process.
    Closing the generator (a cancelled run) kills the child.

    Parameters
    ----------
    structure : Structure
        Carbon atoms (Å).
    cell : tuple of float or None, optional
        As for :func:`relax_lcbop`.
    n_ranks : int, optional
        MPI ranks (the cores to use).
    **kwargs
        :func:`relax_lcbop`'s keyword arguments (JSON-serialisable; no
        ``progress``).

    Yields
    ------
    str
        The minimiser's progress lines.

    Returns
    -------
    Structure
        The relaxed atoms, as :func:`relax_lcbop` returns them.

    Raises
    ------
    ImportError
        LAMMPS is not installed (names the extra to install).
    RuntimeError
        The child failed (its last error lines are in the message).
    """
    _lammps_module()                       # the clear error where it is missing
    n_ranks = int(n_ranks)
    if n_ranks < 1:
        raise ValueError(f"n_ranks must be >= 1, got {n_ranks}")
    cmd = [sys.executable, "-m", "napari_grain3d.core.relax"]
    if n_ranks > 1:
        mpiexec = mpiexec_path()
        if mpiexec is None:
            raise RuntimeError("mpiexec not found: reinstall the relax extra "
                               "(pip install 'napari-grain3d[relax]'), or run with 1 rank")
        cmd = [mpiexec, "-n", str(n_ranks)] + cmd
    run = Path(tempfile.mkdtemp(prefix="grain3d-lcbop-"))
    proc = None
    try:
        np.savez(run / "in.npz", positions=structure.positions, Z=structure.Z,
                 cell=np.asarray(cell if cell is not None else [], float))
        (run / "kwargs.json").write_text(json.dumps(kwargs))
        (run / "info.json").write_text(json.dumps(jsonable(structure.info)))
        with open(run / "stderr.txt", "w") as err:
            proc = subprocess.Popen(cmd + [str(run)], stdout=subprocess.PIPE, stderr=err,
                                    text=True, bufsize=1)
            for line in proc.stdout:
                if line.strip():
                    yield line.rstrip()
            rc = proc.wait()
        if rc != 0 or not (run / "out.npz").is_file():
            tail = (run / "stderr.txt").read_text(errors="replace").strip().splitlines()[-8:]
            raise RuntimeError(f"the LCBOP relaxation failed (exit {rc}): " + " | ".join(tail))
        out = np.load(run / "out.npz")
        info = json.loads((run / "out_info.json").read_text())
        return Structure(out["positions"], structure.Z.copy(), info)
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
        shutil.rmtree(run, ignore_errors=True)


def _main(run_dir: str) -> int:
    """One rank of :func:`iter_relax_lcbop_mpi`'s child: every rank runs the
    same LAMMPS commands on MPI_COMM_WORLD; rank 0 reports and writes."""
    run = Path(run_dir)
    data = np.load(run / "in.npz")
    kwargs = json.loads((run / "kwargs.json").read_text())
    info = json.loads((run / "info.json").read_text())
    cell = data["cell"].tolist() or None
    rank = _rank()
    say = (lambda msg: print(msg, flush=True)) if rank == 0 else None
    out = relax_lcbop(Structure(data["positions"], data["Z"], info), cell, progress=say,
                      **kwargs)
    if rank == 0:
        out.info.setdefault("relax", {})["n_ranks"] = int(os.environ.get("PMI_SIZE", "1"))
        np.savez(run / "out.npz", positions=out.positions)
        (run / "out_info.json").write_text(json.dumps(jsonable(out.info)))
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1]))
