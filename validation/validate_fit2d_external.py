"""2D fit on data this project did not make (../shared/data, see its README).

* AICrystallographer: experimental STEM-HAADF images of graphene grain
  boundaries (512×512, fields of view "about" 4 and 6 nm) with a peer's
  atom positions (AtomNet detections, not ground truth): the fraction of the
  peer's atoms we find within 0.5 Å, and our atoms the peer does not have.
* CH-reconstruction: view 0 of the original authors' simulated noisy pair
  (256×256, 5.959 nm, NaN rows masked) against the authors' own 2D model of
  that view (the ``ATOM id x y w`` lines after ``VIEW 0`` in the .top file).

Images with no counting statistics (normalised, filtered) are fitted with the
Gaussian noise model; the experimental ones high-pass filtered (2 Å), as the
paper does, because of their long-range intensity variations, and their
bright contamination masked (``contamination_mask``: smoothed image more than
5 robust spreads above its median, grown by 2 Å), as the paper masks by hand.  Their pixel
size is first the nominal field of view over 512 (the data README says
"about"), then, if that is more than 2 % off, the one that makes the median
nearest-neighbour distance of our own first fit graphene's 1.42 Å.  Atoms within 0.5 Å of the field edge or of masked
pixels are left out of both sides of the comparison.

    python validation/validate_fit2d_external.py [--data ../shared/data] [--out validation/results]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from napari_grain3d.core.compare import detection_score
from napari_grain3d.core.fit2d import FitSettings, fit_atoms_2d
from napari_grain3d.core.io import write_model2d
from napari_grain3d.core.prepare import contamination_mask
from napari_grain3d.core.types import Aberrations, ProbeParams, View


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


def compare(name, image, pixel_size, reference_px, settings, out, mask=None):
    view = View(image, pixel_size, mask=mask, name=name)
    t0 = time.perf_counter()
    model = fit_atoms_2d(view, settings)
    dt = time.perf_counter() - t0
    ref_A = np.asarray(reference_px, float) * pixel_size
    ds = detection_score(ref_A, model.positions, pixel_size, view.shape, tolerance_A=0.5,
                         border_A=0.5, valid=view.valid)
    write_model2d(model, out / name.replace(" ", "_").replace("(", "").replace(")", ""),
                  extra={"reference_comparison": ds.as_dict()})
    row = dict(name=name, shape=list(view.shape), pixel_size_A=pixel_size,
               n_reference=ds.n_truth, n_found=ds.n_found,
               found_of_reference=ds.recall, extra_fraction=1 - ds.precision,
               mean_offset_A=ds.mean_error_A, runtime_s=dt,
               noise_model=model.params["noise_model"],
               fitted_probe=model.probe.aberrations.to_dict(),
               median_nearest_neighbour_A=model.params.get("median_nearest_neighbour_A"),
               masked_fraction=float(view.mask.mean()) if view.mask is not None else 0.0,
               source_sigma_A=model.probe.source_sigma_A)
    print(f"{name:<36}{ds.n_truth:>7}{ds.n_found:>7}{ds.recall:>10.3f}{1 - ds.precision:>9.3f}"
          f"{ds.mean_error_A:>10.3f}{dt:>8.1f}")
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "fit2d_external"))
    a = ap.parse_args(argv)
    data = _shared_data(a.data)
    if data is None:
        print("shared data not found (../shared/data): nothing to validate; skipped.")
        return 0
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"{'image':<36}{'ref':>7}{'found':>7}{'ref found':>10}{'extra':>9}"
          f"{'offset Å':>10}{'time s':>8}")
    rows = []
    # experimental HAADF: unknown voltage and dose, normalised intensities
    start = ProbeParams(voltage_kv=60.0, aberrations=Aberrations(C30=1e4), source_sigma_A=0.4)
    ai = data / "AICrystallographer"
    for stem, fov_nm in (("G-GrainBoundary-4nm", 4.0), ("G-GrainBoundary-6nm", 6.0)):
        img_p, ref_p = ai / f"{stem}.npy", ai / f"{stem}-coord.npy"
        if not img_p.exists():
            continue
        img = np.load(img_p).astype(float)
        ref = np.load(ref_p, allow_pickle=True).item()[0]
        ref_px = np.c_[ref[:, 1], ref[:, 0]]                      # (col, row)
        # long-range intensity variations: fitted high-pass filtered, as in the paper
        settings = FitSettings(probe=start, noise="gaussian", high_pass_A=2.0, seed=0)
        P_nominal = fov_nm * 10 / img.shape[1]
        # bright contamination is masked, as the paper does by hand
        mask = contamination_mask(img, P_nominal)
        row = compare(stem, img, P_nominal, ref_px, settings, out, mask=mask)
        rows.append(row)
        # the field of view is only "about" right: calibrate the pixel size on
        # graphene's 1.42 Å bond measured in our own first fit, and fit again
        P_cal = P_nominal * 1.42 / row["median_nearest_neighbour_A"]
        if abs(P_cal / P_nominal - 1) > 0.02:
            rows.append(compare(f"{stem} (P from bonds)", img, P_cal, ref_px, settings, out,
                                mask=mask))
    # the authors' simulated pair, view 0
    ch = data / "CH-reconstruction"
    if (ch / "noisy_projections.tif").exists():
        import tifffile

        pages = tifffile.imread(ch / "noisy_projections.tif")
        img = np.asarray(pages[0], float)
        fov_A = 59.592619361062305                                   # beamparameters.txt
        ref_px = read_top_view(ch / "noisy_projections.top", 0)
        rows.append(compare("CH-reconstruction view 0", img, fov_A / img.shape[1], ref_px,
                            FitSettings(probe=ProbeParams(aberrations=Aberrations(C30=1e4)),
                                        noise="gaussian", seed=0), out))
    (out / "summary.json").write_text(json.dumps(rows, indent=2))
    print(f"details in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
