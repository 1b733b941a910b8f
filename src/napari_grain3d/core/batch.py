"""Many image pairs at once: each reconstruction a dask.distributed task.

``grain3d batch TABLE -o OUT`` reads a CSV with one row per pair (the columns
are named after ``grain3d reconstruct``'s arguments), runs each pair (and with
``seeds > 1`` each random restart) as one task on a dask cluster (a
``LocalCluster`` by default, or an existing scheduler), and writes one folder
per pair as ``reconstruct`` does, a ``summary.csv`` with a row per pair, and
the paper's Fig. 7 (α, σz and Δz against θ).

The table: a CSV with a header row and the columns ``name, view1, view2,
pixel_size, tilt1, tilt2, tilt_axis``, and optionally ``pixel_size2, mask1,
mask2``; file paths are relative to the table's folder (or absolute);
``pixel_size`` may be left empty where the files carry a calibration; a mask
is ``auto`` (default when empty), ``none`` or a mask file.  Lengths in Å,
angles in degrees.

:func:`iter_batch`'s events, ``(event, data)``: ``("reused", row)`` for a
pair whose folder is complete, ``("submitted", n_tasks)``, ``("task",
PairResult)`` as each task ends, ``("pair", row)`` as each pair is written.
A pair runs at the seeds ``seed``, ``seed + 1``, …; each task's kernels use
``threads_per_task`` threads (1: one core per worker thread, as the
LocalCluster has; None: all of the worker's).
``summary.csv`` is rewritten (atomically) after every pair, so an interrupted
batch leaves a summary of the pairs that finished, and no half folder.

Where things run: the workers read the images (so they must see the table's
files: one machine, or a shared file system) and return the formatted output
files; this process writes them.  A pair's folder appears complete or not at
all: its files are written into a hidden temporary folder, ``batch.json``
(the completion record) last, and the folder is then renamed into place.  A
rerun skips a pair whose folder holds a ``batch.json`` for the same row,
seeds and options.
"""

from __future__ import annotations

import csv
import io as _io
import json
import math
import os
import shutil
import time
import traceback
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .io import jsonable, atomic_write_text
from .threads import kernel_threads

__all__ = ["PairSpec", "PairResult", "read_pair_table", "run_pair", "seed_score",
           "pair_folder_complete",
           "write_pair_folder", "summary_row", "summary_csv_text", "iter_batch", "run_batch",
           "batch_client", "REQUIRED_COLUMNS", "OPTIONAL_COLUMNS", "SUMMARY_COLUMNS"]

REQUIRED_COLUMNS = ("name", "view1", "view2", "pixel_size", "tilt1", "tilt2", "tilt_axis")
OPTIONAL_COLUMNS = ("pixel_size2", "mask1", "mask2")
#: the fixed columns of ``summary.csv`` (scripts depend on them), then the extra ones
SUMMARY_COLUMNS = ("name", "status", "theta_deg", "kink_angle_deg", "delta_z_A", "sigma_z_A",
                   "n_atoms", "error")
_EXTRA_COLUMNS = ("matched_fraction", "n_seeds", "n_seeds_ok", "best_seed", "theta_deg_sd",
                  "kink_angle_deg_sd", "delta_z_A_sd", "sigma_z_A_sd", "runtime_s", "reused",
                  "folder")
_NUMBERS = ("theta_deg", "kink_angle_deg", "delta_z_A", "sigma_z_A")
COMPLETE_FILE = "batch.json"


@dataclass(frozen=True)
class PairSpec:
    """One row of a batch table, its paths resolved against the table's folder.

    Parameters
    ----------
    name : str
        The pair's name (its output folder).
    view1, view2 : str
        The two images' files.
    pixel_size : float or None
        View 1's pixel size (Å); None to take the file's calibration.
    tilt1, tilt2 : float
        The views' tilts (degrees).
    tilt_axis : float
        The tilt axis (degrees, +x toward +y).
    pixel_size2 : float or None, optional
        View 2's pixel size (Å) where it differs from ``pixel_size``.
    mask1, mask2 : str, optional
        ``"auto"``, ``"none"`` or a mask file.
    problem : str or None, optional
        Set (and the pair not run) when the row itself is unusable, e.g. a
        tilt that is not a number.
    """

    name: str
    view1: str
    view2: str
    pixel_size: float | None
    tilt1: float
    tilt2: float
    tilt_axis: float
    pixel_size2: float | None = None
    mask1: str = "auto"
    mask2: str = "auto"
    problem: str | None = None

    def to_dict(self) -> dict:
        """The fields as a plain dict.

        Returns
        -------
        dict
            Field name to value.
        """
        return asdict(self)


@dataclass
class PairResult:
    """What one task (a pair at one seed) returns to the client.

    Parameters
    ----------
    name : str
        The pair's name.
    seed : int
        The random seed it ran at (-1 for a task that was lost).
    ok : bool
        Whether the reconstruction succeeded.
    numbers : dict, optional
        θ, α, Δz, σz (``theta_deg``, ``kink_angle_deg``, ``delta_z_A``,
        ``sigma_z_A``), ``n_atoms`` and ``matched_fraction``.
    score : float, optional
        :func:`seed_score`: lower fits better.
    files : dict, optional
        The output files, ``{key: (file name, bytes)}``.
    error : str, optional
        Why it failed.
    traceback : str, optional
        The failure's traceback.
    runtime_s : float, optional
        The task's wall time (s).
    messages : list of str, optional
        What loading and reconstructing said.
    """

    name: str
    seed: int
    ok: bool
    numbers: dict = field(default_factory=dict)   # θ, α, Δz, σz, n_atoms, matched_fraction
    score: float = math.inf                       # seed_score: lower fits better
    files: dict = field(default_factory=dict)     # {key: (file name, bytes)}
    error: str = ""
    traceback: str = ""
    runtime_s: float = 0.0
    messages: list = field(default_factory=list)


def _number(row, key, line, required=True):
    text = (row.get(key) or "").strip()
    if not text:
        if required:
            raise ValueError(f"line {line}: '{key}' is empty; give a number")
        return None
    try:
        v = float(text)
    except ValueError:
        raise ValueError(f"line {line}: '{key}' = {text!r} is not a number") from None
    if not math.isfinite(v):
        raise ValueError(f"line {line}: '{key}' = {text!r} is not finite")
    return v


def read_pair_table(path) -> list[PairSpec]:
    """Read a batch table (its columns: see the module docstring).

    Parameters
    ----------
    path : str or path-like
        The CSV file, with a header row.

    Returns
    -------
    list of PairSpec
        One per row, in order; an unusable row has ``problem`` set (reported
        as a failed pair), the others run.

    Raises
    ------
    ValueError
        The table is missing, empty, lacks a required column, or two rows
        share a name (they would share an output folder).
    """
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"batch table {path} not found; give a CSV with the columns "
                         f"{', '.join(REQUIRED_COLUMNS)}")
    base = p.resolve().parent
    with open(p, newline="", encoding="utf-8-sig") as fh:
        rows = list(csv.DictReader(fh))
        header = [h.strip() for h in (rows[0].keys() if rows else [])]
    if not rows:
        raise ValueError(f"batch table {path} has no rows under its header (one row per pair "
                         f"with the columns {', '.join(REQUIRED_COLUMNS)})")
    rows = [{(k or "").strip(): (v if isinstance(v, str) else "") for k, v in r.items()}
            for r in rows]
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        raise ValueError(f"batch table {path} lacks the column(s) {', '.join(missing)}; its "
                         f"header must name {', '.join(REQUIRED_COLUMNS)} (and optionally "
                         f"{', '.join(OPTIONAL_COLUMNS)})")
    specs, seen = [], {}
    for line, row in enumerate(rows, 2):
        name = (row.get("name") or "").strip()
        if not name:
            raise ValueError(f"batch table {path}, line {line}: the name is empty; every pair "
                             "needs a name (its output folder)")
        if name in (".", "..") or any(c in name for c in '/\\:*?"<>|') or name.startswith("."):
            raise ValueError(f"batch table {path}, line {line}: name {name!r} is not a folder "
                             "name; use letters, digits, '-', '_' and '.' (not first)")
        if name in seen:
            raise ValueError(f"batch table {path}: name {name!r} is on lines {seen[name]} and "
                             f"{line}; each pair needs its own name (its output folder)")
        seen[name] = line

        def path_of(key, text):
            text = (text or "").strip()
            if key.startswith("mask") and text.lower() in ("", "auto", "none"):
                return text.lower() or "auto"
            if not text:
                raise ValueError(f"line {line}: '{key}' is empty; give the image file")
            q = Path(text).expanduser()
            return str(q if q.is_absolute() else base / q)

        try:
            spec = PairSpec(
                name=name, view1=path_of("view1", row.get("view1")),
                view2=path_of("view2", row.get("view2")),
                pixel_size=_number(row, "pixel_size", line, required=False),
                tilt1=_number(row, "tilt1", line), tilt2=_number(row, "tilt2", line),
                tilt_axis=_number(row, "tilt_axis", line),
                pixel_size2=_number(row, "pixel_size2", line, required=False),
                mask1=path_of("mask1", row.get("mask1")),
                mask2=path_of("mask2", row.get("mask2")))
        except ValueError as exc:
            spec = PairSpec(name=name, view1=str(row.get("view1", "")),
                            view2=str(row.get("view2", "")), pixel_size=None, tilt1=math.nan,
                            tilt2=math.nan, tilt_axis=math.nan, problem=str(exc))
        specs.append(spec)
    return specs


_MALLOC_DONE = []


def _roomy_malloc():
    """Undo dask's ``MALLOC_TRIM_THRESHOLD_=65536`` for this process (glibc).

    dask.distributed starts workers with it so that they hand memory back to
    the OS; it also fixes glibc's mmap threshold, so every large array is a
    fresh mmap and its pages fault in again: a reconstruction ran 1.6× slower
    in a worker (24 s against 14.5 s; the thresholds raised back, 14.5 s)."""
    if _MALLOC_DONE or "MALLOC_TRIM_THRESHOLD_" not in os.environ:
        return
    _MALLOC_DONE.append(True)
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(-3, 64 * 2**20)       # M_MMAP_THRESHOLD
        libc.mallopt(-1, 128 * 2**20)      # M_TRIM_THRESHOLD
    except (OSError, AttributeError):      # not glibc: nothing to undo
        pass


def run_pair(spec: PairSpec, seed: int = 0, fit_settings=None, settings=None,
             pixel_size_from: str = "lattice", background="auto",
             n_threads: int | None = None) -> PairResult:
    """Reconstruct one pair of a batch (the task each worker runs).

    Reads both images (:func:`~napari_grain3d.core.io.load_view_file`), runs
    :func:`~napari_grain3d.core.pipeline.reconstruct_pair` at ``seed`` with
    the row's tilts, axis, pixel sizes and masks, and returns the formatted
    output files.  Never raises for a bad pair: the error is in the result.

    Parameters
    ----------
    spec : PairSpec
        The pair.
    seed : int, optional
        The random seed.
    fit_settings : FitSettings, optional
        The 2D fits' settings (default: ``grain3d reconstruct``'s).
    settings : ReconstructSettings, optional
        The reconstruction's (default: ``grain3d reconstruct``'s); the row
        replaces its tilts and axis.
    pixel_size_from : {"lattice", "given"}, optional
        As for :func:`~napari_grain3d.core.preparation.prepare_view`.
    background : {"auto", "none"} or float, optional
        As for :func:`~napari_grain3d.core.preparation.prepare_view`.
    n_threads : int or None, optional
        Threads of the compiled kernels (and the two views' fits, then run in
        turn if 1), so that workers sharing a machine do not oversubscribe it.

    Returns
    -------
    PairResult
        The numbers and files, or the error.
    """
    from dataclasses import replace

    from .io import load_view_file, pixel_size_calibration, reconstruction_files
    from .pipeline import reconstruct_pair
    from .reconstruct import ReconstructSettings

    t0 = time.perf_counter()
    if spec.problem:
        return PairResult(spec.name, seed, False, error=spec.problem)
    _roomy_malloc()
    try:
        with kernel_threads(n_threads):     # restored after: a task leaves no global behind
            files = []
            for k, (img, mask, ps, opt) in enumerate((
                    (spec.view1, spec.mask1, spec.pixel_size, "pixel_size"),
                    (spec.view2, spec.mask2, spec.pixel_size if spec.pixel_size2 is None
                     else spec.pixel_size2, "pixel_size2")), 1):
                files.append(load_view_file(
                    img, ps, tilt_deg=spec.tilt1 if k == 1 else spec.tilt2, mask=mask,
                    name=f"view {k}", option=f"the table's '{opt}' column"))
            rs = replace(settings or ReconstructSettings(), tilts_deg=(spec.tilt1, spec.tilt2),
                         axes_deg=(spec.tilt_axis,), seed=seed)
            rec = reconstruct_pair(*(vf.view for vf in files), settings=rs, seed=seed,
                                   fit_settings=fit_settings, pixel_size_from=pixel_size_from,
                                   auto_mask=tuple(vf.auto_mask for vf in files),
                                   background=background)
            out = reconstruction_files(rec, extra={
                "pixel_size_calibration": pixel_size_calibration(rec, files),
                "batch": {"name": spec.name, "seed": seed}})
            r, m = rec.report, rec.model
            numbers = {"theta_deg": r.theta_deg, "kink_angle_deg": r.kink_angle_deg,
                       "delta_z_A": r.delta_z_A, "sigma_z_A": r.sigma_z_A, "n_atoms": m.n_atoms,
                       "matched_fraction": m.params.get("identification", {}).get(
                           "matched_fraction")}
            score = seed_score(rec)
            msgs = [msg for vf in files for msg in vf.messages] + list(m.warnings)
            return PairResult(spec.name, seed, True, numbers, score, out,
                              runtime_s=time.perf_counter() - t0, messages=msgs)
    except Exception as exc:      # noqa: BLE001 - a failed pair stops nothing else
        return PairResult(spec.name, seed, False, error=f"{type(exc).__name__}: {exc}"
                          if not isinstance(exc, ValueError) else str(exc),
                          traceback=traceback.format_exc(),
                          runtime_s=time.perf_counter() - t0)


def seed_score(rec) -> float:
    """How well a reconstruction fits its images, to choose among seeds.

    Parameters
    ----------
    rec : Reconstruction
        A result of :func:`~napari_grain3d.core.pipeline.reconstruct_pair`.

    Returns
    -------
    float
        The summed image error (deviance, or χ² for Gaussian noise) of every
        view's final model, phase 2's where it ran, else each 2D fit's (the
        seeds vary the fits; without phase 2 the fits are the model's
        evidence); lower is better.
    """
    res = rec.model.residuals
    return float(sum(m2.sigma if res.view(k).image_sigma is None else res.view(k).image_sigma
                     for k, m2 in enumerate(rec.models, 1)))


def _record(spec: PairSpec, seeds, options) -> dict:
    """What a complete folder must have been made from to be reused."""
    return {"spec": spec.to_dict(), "seeds": list(seeds), "options": options}


def pair_folder_complete(out, spec: PairSpec, seeds, options) -> dict | None:
    """The completion record of a pair's folder, if it can be reused.

    Parameters
    ----------
    out : str or path-like
        The batch's output folder.
    spec : PairSpec
        The row.
    seeds : sequence of int
        The seeds it is to run at.
    options : dict
        The batch's options (plain JSON).

    Returns
    -------
    dict or None
        ``out/NAME/batch.json``'s record if that folder is complete and was
        made from this row, these seeds and options; else None.
    """
    f = Path(out) / spec.name / COMPLETE_FILE
    try:
        done = json.loads(f.read_text())
    except (OSError, ValueError):
        return None
    want = jsonable(_record(spec, seeds, options))
    return done if all(done.get(k) == want[k] for k in want) else None


def write_pair_folder(out, name: str, files: dict, record: dict) -> Path:
    """Write a pair's folder so that it appears complete or not at all.

    The files go into a hidden temporary folder, the completion record
    (``batch.json``) last, then one rename into place (an older folder of
    that name is replaced).

    Parameters
    ----------
    out : str or path-like
        The batch's output folder.
    name : str
        The pair's name (its folder).
    files : dict
        ``{key: (file name, bytes)}``.
    record : dict
        The completion record.

    Returns
    -------
    Path
        The folder, ``out/name``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / f".{name}.partial-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        for fname, data in files.values():
            (tmp / fname).write_bytes(data)
        (tmp / COMPLETE_FILE).write_text(json.dumps(jsonable(record), indent=2,
                                                    allow_nan=False))
        final = out / name
        old = None
        if final.exists():
            old = out / f".{name}.old-{uuid.uuid4().hex[:8]}"
            os.replace(final, old)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return final


def _sd(values):
    v = np.array([x for x in values if x is not None], float)
    return float(np.std(v, ddof=1)) if len(v) > 1 else None


def summary_row(name, results: list[PairResult] | None = None, *, error: str = "",
                record: dict | None = None, folder: str = "") -> dict:
    """One row of ``summary.csv``.

    Parameters
    ----------
    name : str
        The pair's name.
    results : list of PairResult, optional
        The seeds' results: the row has the best one's numbers and the seeds'
        spread (``*_sd``).
    error : str, optional
        The error, where the pair did not run.
    record : dict, optional
        A reused folder's completion record, whose summary the row takes.
    folder : str, optional
        The pair's folder.

    Returns
    -------
    dict
        Column name to value (None where absent).
    """
    row = {c: None for c in SUMMARY_COLUMNS + _EXTRA_COLUMNS}
    row.update(name=name, error=error, folder=folder, reused=record is not None)
    if record is not None:
        row.update({k: record["summary"].get(k) for k in row if k in record["summary"]})
        row.update(name=name, reused=True, folder=folder)
        return row
    results = results or []
    good = [r for r in results if r.ok]
    row.update(n_seeds=len(results), n_seeds_ok=len(good),
               runtime_s=float(sum(r.runtime_s for r in results)))
    if not good:
        row.update(status="failed", error=error or "; ".join(
            sorted({r.error for r in results if r.error})) or "no result")
        return row
    best = min(good, key=lambda r: r.score)
    row.update(status="ok", best_seed=best.seed, **{k: best.numbers.get(k) for k in (
        *_NUMBERS, "n_atoms", "matched_fraction")})
    if len(good) > 1:
        row.update({f"{k}_sd": _sd([r.numbers.get(k) for r in good]) for k in _NUMBERS})
    failed = [r for r in results if not r.ok]
    if failed:
        row["error"] = f"{len(failed)} of {len(results)} seeds failed: " + "; ".join(
            sorted({r.error for r in failed}))
    return row


def summary_csv_text(rows) -> str:
    """The text of ``summary.csv``.

    Parameters
    ----------
    rows : list of dict
        Rows of :func:`summary_row`.

    Returns
    -------
    str
        The CSV: the fixed columns (``name, status, theta_deg,
        kink_angle_deg, delta_z_A, sigma_z_A, n_atoms, error``), then any
        others the rows have; absent numbers are empty.
    """
    cols = list(SUMMARY_COLUMNS) + [c for c in _EXTRA_COLUMNS
                                    if any(c in r for r in rows)]
    buf = _io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({c: _cell(r.get(c)) for c in cols})
    return buf.getvalue()


def _cell(v):
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return v


def batch_client(scheduler: str | None = None, n_workers: int = 2, threads_per_worker: int = 1):
    """A dask.distributed ``Client``.

    Parameters
    ----------
    scheduler : str or None, optional
        An existing scheduler's address, e.g. ``tcp://host:8786``; None for a
        new ``LocalCluster``.
    n_workers : int, optional
        The new cluster's worker processes.
    threads_per_worker : int, optional
        Threads of each of its workers.

    Returns
    -------
    distributed.Client
        On the scheduler, or on the new cluster (closed with the client).
    """
    try:
        from distributed import Client, LocalCluster
    except ImportError as e:          # pragma: no cover - a dependency
        raise ImportError("grain3d batch needs dask.distributed: pip install distributed") from e
    if scheduler:
        try:
            return Client(scheduler, timeout="20s")
        except OSError as e:
            raise ValueError(f"cannot reach the dask scheduler at {scheduler} ({e}); start it "
                             "with 'dask scheduler' and give the address it prints") from e
    if n_workers < 1:
        raise ValueError(f"workers must be >= 1, got {n_workers}")
    cluster = LocalCluster(n_workers=n_workers, threads_per_worker=threads_per_worker,
                           processes=True, dashboard_address=None)
    client = Client(cluster)
    client._grain3d_cluster = cluster        # closed together (see iter_batch's caller)
    return client


def _write_pair(out, spec, results, seed_list, opts) -> dict:
    """A pair whose every seed has run: its folder (the best seed's files, the
    seeds' table, the completion record), or its tracebacks in
    ``OUT/errors/NAME.txt``; returns its summary row."""
    row = summary_row(spec.name, results)
    if row["status"] == "ok":
        best = next(r for r in results if r.ok and r.seed == row["best_seed"])
        files = dict(best.files)
        if len(results) > 1:
            files["seeds"] = ("seeds.csv", _seeds_csv(results, best.seed).encode())
        record = dict(_record(spec, seed_list, opts), summary=row,
                      seed_results=[{"seed": r.seed, "ok": r.ok, "score": r.score,
                                     "error": r.error, "runtime_s": r.runtime_s, **r.numbers}
                                    for r in results],
                      messages=best.messages)
        try:
            row["folder"] = str(write_pair_folder(out, spec.name, files, record))
        except OSError as exc:
            row.update(status="failed", error=f"cannot write {out / spec.name}: {exc}")
    else:
        tb = "\n".join(r.traceback for r in results if r.traceback)
        if tb:
            (out / "errors").mkdir(exist_ok=True)
            atomic_write_text(out / "errors" / f"{spec.name}.txt", tb)
    return row


def iter_batch(specs, out, client, *, seeds: int = 1, seed: int = 0, fit_settings=None,
               settings=None, pixel_size_from: str = "lattice", background="auto",
               threads_per_task: int | None = 1, options: dict | None = None):
    """Run a batch on ``client``, reporting as it goes (see the module docstring).

    Parameters
    ----------
    specs : list of PairSpec
        The pairs.
    out : str or path-like
        The output folder.
    client : distributed.Client
        Where the tasks run.
    seeds, seed, fit_settings, settings, pixel_size_from, background, threads_per_task : optional
        As for :func:`run_batch`, :func:`run_pair` (``threads_per_task``: its ``n_threads``).
    options : dict, optional
        Recorded, so that a rerun reuses only the folders made with them.

    Yields
    ------
    tuple
        ``(event, data)``.

    Returns
    -------
    list of dict
        The summary rows, in the table's order.
    """
    from distributed import as_completed

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    seed_list = [seed + k for k in range(max(1, int(seeds)))]
    opts = jsonable(options or {})
    rows = {}
    todo = []
    for spec in specs:
        done = None if spec.problem else pair_folder_complete(out, spec, seed_list, opts)
        if done is not None:
            rows[spec.name] = summary_row(spec.name, record=done, folder=str(out / spec.name))
            yield "reused", rows[spec.name]
        elif spec.problem:
            rows[spec.name] = summary_row(spec.name, [], error=spec.problem)
            yield "pair", rows[spec.name]
        else:
            todo.append(spec)
    order = [s.name for s in specs]

    def write_summary():
        atomic_write_text(out / "summary.csv",
                          summary_csv_text([rows[n] for n in order if n in rows]))

    write_summary()
    futures, pending = {}, {}
    for spec in todo:
        pending[spec.name] = []
        for s in seed_list:
            f = client.submit(run_pair, spec, s, fit_settings, settings, pixel_size_from,
                              background, threads_per_task,
                              key=f"grain3d-{spec.name}-seed{s}-{uuid.uuid4().hex[:6]}",
                              pure=False)
            futures[f] = spec
    yield "submitted", len(futures)
    for f in as_completed(list(futures)):
        spec = futures[f]
        try:
            res = f.result()
        except Exception as exc:      # noqa: BLE001 - a lost worker, an unpicklable result
            res = PairResult(spec.name, -1, False, error=f"task failed: {type(exc).__name__}: "
                             f"{exc}", traceback=traceback.format_exc())
        f.release()
        pending[spec.name].append(res)
        yield "task", res
        if len(pending[spec.name]) < len(seed_list):
            continue
        results = sorted(pending.pop(spec.name), key=lambda r: r.seed)
        row = rows[spec.name] = _write_pair(out, spec, results, seed_list, opts)
        write_summary()
        yield "pair", row
    return [rows[n] for n in order]


def _seeds_csv(results, best_seed) -> str:
    buf = _io.StringIO()
    cols = ["seed", "best", "ok", "score", *_NUMBERS, "n_atoms", "matched_fraction",
            "runtime_s", "error"]
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in results:
        w.writerow({"seed": r.seed, "best": r.seed == best_seed, "ok": r.ok,
                    "score": _cell(r.score), "runtime_s": _cell(r.runtime_s), "error": r.error,
                    **{k: _cell(r.numbers.get(k)) for k in (*_NUMBERS, "n_atoms",
                                                            "matched_fraction")}})
    return buf.getvalue()


def run_batch(table, out, client=None, *, scheduler: str | None = None, n_workers: int = 2,
              seeds: int = 1, progress=None, **kwargs) -> list[dict]:
    """Run every pair of a batch table; returns the summary rows.

    Parameters
    ----------
    table : str, path-like or list of PairSpec
        The CSV (see :func:`read_pair_table`) or its rows.
    out : str or path-like
        The output folder: ``OUT/NAME/`` per pair, ``OUT/summary.csv``,
        ``OUT/fig7.png`` and ``.svg``.
    client : distributed.Client, optional
        The client to use; else one on ``scheduler`` or on a new
        ``LocalCluster`` of ``n_workers`` (closed at the end).
    scheduler : str or None, optional
        A scheduler's address (see :func:`batch_client`).
    n_workers : int, optional
        The new ``LocalCluster``'s workers.
    seeds : int, optional
        Random restarts per pair; the best fit to both images is kept and
        the spread reported.
    progress : callable, optional
        Receives each ``(event, data)`` of :func:`iter_batch`.
    **kwargs
        Passed to :func:`iter_batch` (``fit_settings``, ``settings``, …).

    Returns
    -------
    list of dict
        The summary rows, in the table's order.
    """
    from .figures import collection_figure

    specs = read_pair_table(table) if not isinstance(table, list) else table
    own = client is None
    client = client or batch_client(scheduler, n_workers)
    try:
        gen = iter_batch(specs, out, client, seeds=seeds, **kwargs)
        while True:
            try:
                ev = next(gen)
            except StopIteration as stop:
                rows = stop.value
                break
            if progress is not None:
                progress(*ev)
    finally:
        if own:
            cluster = getattr(client, "_grain3d_cluster", None)
            client.close()
            if cluster is not None:
                cluster.close()
    collection_figure(rows, Path(out) / "fig7")
    return rows
