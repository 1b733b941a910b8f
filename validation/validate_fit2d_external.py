"""2D fit on data this project did not make (../shared/data, see its README),
through exactly the default command line: ``grain3d fit2d IMAGE --pixel-size P``.

* AICrystallographer: experimental STEM-HAADF images of graphene grain
  boundaries (512×512, fields of view "about" 4 and 6 nm) with a peer's
  atom positions (AtomNet detections, not ground truth): the fraction of the
  peer's atoms we find within 0.5 Å, and our atoms the peer does not have.
  The pixel size given is the nominal one (40/512 and 60/512 Å); everything
  else (the pixel size actually used, the contamination mask, the background
  handling and the noise model) is what ``grain3d fit2d`` decides by itself and
  records in ``fit.json["preparation"]``.
* CH-reconstruction: view 0 of the original authors' simulated noisy pair
  (256×256, 5.959 nm, NaN rows masked) against the authors' own 2D model of
  that view (the ``ATOM id x y w`` lines after ``VIEW 0`` in the .top file).

Both sides are compared in the same pixel frame, that of the image as given
(converted to Å with the pixel size the fit used; where ``grain3d fit2d``
resampled the image to undo a lattice anisotropy, its atoms and mask are
mapped back with the transform recorded in ``fit.json``), over the valid pixels of the fit (its ``mask.npy`` and NaN
pixels), leaving out atoms within 0.5 Å of the field edge or of masked pixels.

    python validation/validate_fit2d_external.py [--data ../shared/data] [--out DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy import ndimage as ndi

from napari_grain3d.cli import main as grain3d
from napari_grain3d.core.compare import detection_score
from napari_grain3d.core.io import read_atoms_csv
from napari_grain3d.core.prepare import resample_affine, to_original_pixels


def _shared_data(arg):
    here = Path(__file__).resolve().parents[1]
    for cand in ([Path(arg)] if arg else []) + [here.parent / "shared" / "data",
                                                  here / ".." / ".." / "shared" / "data"]:
        if cand.is_dir():
            return cand
    return None


def read_top_view(path, view=0):
    """2D model of one view from an authors' .top file: (N, 2) (x=col, y=row) pixels."""
    pts, in_view = [], False
    for line in Path(path).read_text().splitlines():
        f = line.split()
        if not f:
            continue
        if f[0] == "VIEW":
            in_view = int(f[1]) == view
        elif f[0] == "MASTER":
            in_view = False
        elif in_view and f[0] == "ATOM":
            pts.append((float(f[2]), float(f[3])))
    return np.array(pts)


def compare(name, image_path, pixel_size, reference_px, out):
    """Run the default CLI on one image and score it against the reference."""
    od = out / name
    t0 = time.perf_counter()
    rc = grain3d(["fit2d", str(image_path), "--pixel-size", repr(pixel_size), "-o", str(od),
                  "-q"])
    dt = time.perf_counter() - t0
    if rc != 0:
        raise RuntimeError(f"grain3d fit2d failed on {image_path} (exit {rc})")
    info = json.loads((od / "fit.json").read_text())
    prep = info["preparation"]
    P = info["pixel_size_A"]
    image = np.load(image_path) if str(image_path).endswith(".npy") else None
    mask = np.load(od / "mask.npy").astype(bool)
    aniso = prep.get("anisotropy") or {}
    if aniso.get("corrected"):
        # the fit ran on the image resampled onto an isotropic grid: its atoms and
        # mask go back to the pixels of the image as given (the reference's frame)
        T = np.asarray(aniso["matrix_xy"], float)
        shape = tuple(aniso["original_shape"])
        back = resample_affine(np.where(mask, np.nan, 0.0), None, np.linalg.inv(T),
                               order=1, shape=shape)[0]
        valid = np.isfinite(back)
    else:
        shape = tuple(info["image_shape"])
        valid = ~mask
    if image is not None:
        valid &= np.isfinite(image)
    # leave out atoms within 0.5 Å of masked pixels (and of the edge, below)
    r = max(1, int(round(0.5 / P)))
    valid = ndi.binary_erosion(valid, iterations=r, border_value=1)
    found = to_original_pixels(read_atoms_csv(od / "atoms.csv")[:, :2], P, prep) * P
    ref_A = np.asarray(reference_px, float) * P
    ds = detection_score(ref_A, found, P, shape, tolerance_A=0.5, border_A=0.5, valid=valid)
    row = dict(name=name, command=f"grain3d fit2d {image_path} --pixel-size {pixel_size!r}",
               shape=list(shape), pixel_size_given_A=pixel_size, pixel_size_used_A=P,
               pixel_size_from=prep["pixel_size"]["from"],
               anisotropy_corrected=bool(aniso.get("corrected")),
               anisotropy=aniso.get("anisotropy"),
               lattice=prep["pixel_size"]["lattice"]["message"],
               masked_fraction=prep["mask"]["masked_fraction"],
               high_pass_A=prep["background"]["high_pass_A"],
               background_reason=prep["background"]["reason"], noise_model=info["noise_model"],
               n_reference=ds.n_truth, n_found=ds.n_found, found_of_reference=ds.recall,
               extra_fraction=1 - ds.precision, mean_offset_A=ds.mean_error_A, runtime_s=dt,
               n_atoms_total=info["n_atoms"])
    print(f"{name:<28}{pixel_size:>9.5f}{P:>9.5f}{100 * row['masked_fraction']:>7.1f}"
          f"{str(row['high_pass_A']):>6}{ds.n_truth:>6}{ds.n_found:>6}{ds.recall:>9.3f}"
          f"{1 - ds.precision:>8.3f}{ds.mean_error_A:>9.3f}{dt:>8.1f}", flush=True)
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "fit2d_external"))
    ap.add_argument("--only", default=None, help="run only images whose name contains this")
    a = ap.parse_args(argv)
    data = _shared_data(a.data)
    if data is None:
        print("shared data not found (../shared/data): nothing to validate; skipped.")
        return 0
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"{'image':<28}{'P given':>9}{'P used':>9}{'mask%':>7}{'hp Å':>6}{'ref':>6}"
          f"{'found':>6}{'ref fnd':>9}{'extra':>8}{'offset Å':>9}{'time s':>8}")
    rows = []
    ai = data / "AICrystallographer"
    for stem, fov_nm in (("G-GrainBoundary-4nm", 4.0), ("G-GrainBoundary-6nm", 6.0)):
        img_p, ref_p = ai / f"{stem}.npy", ai / f"{stem}-coord.npy"
        if not img_p.exists() or (a.only and a.only not in stem):
            continue
        ref = np.load(ref_p, allow_pickle=True).item()[0]
        ref_px = np.c_[ref[:, 1], ref[:, 0]]                      # (row, col) → (col, row)
        shape = np.load(img_p, mmap_mode="r").shape
        rows.append(compare(stem, img_p, fov_nm * 10 / shape[1], ref_px, out))
    ch = data / "CH-reconstruction"
    if (ch / "noisy_projections.tif").exists() and (not a.only or a.only in "CH-reconstruction"):
        import tifffile

        img = np.asarray(tifffile.imread(ch / "noisy_projections.tif")[0], float)
        page = out / "CH-reconstruction-view0.npy"
        np.save(page, img)
        fov_A = 59.592619361062305                                   # beamparameters.txt
        rows.append(compare("CH-reconstruction-view0", page, fov_A / img.shape[1],
                            read_top_view(ch / "noisy_projections.top", 0), out))
    (out / "summary.json").write_text(json.dumps(rows, indent=2))
    print(f"details in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
