"""3D reconstruction from two or more views (the paper's two 3D optimisation phases).

Geometry (see :mod:`geometry`): view k sees ``p = A_k P(R_u(β_k) r) + t_k``.
View 1 defines the frame (``A_1 = 1``, ``t_1 = 0``, β1 fixed at its nominal
value); view 2's tilt β2, the common axis φ, view 2's rotation ψ,
magnification s and shift t2 are refined with the atoms.

Two projections fix a shape only up to a gauge (the two-view ambiguity of
orthographic projection): a height offset is a shift of t2; a planar slope
of the sheet across the axis together with a scaling of all heights is
exactly a change of β2 (``z' = (sin β/sin β') z + ((cos β' − cos β)/sin β')
v·r`` gives the same two images); a slope along the axis is, to first order,
a change of φ and ψ.  So the tilt angle and the axis cannot both be refined
and the sample's mean slope be measured.  ``tilt_gauge`` picks one:

* ``"prior"`` (default): β2 and φ are refined with Gaussian priors at the
  goniometer's values (``tilt_accuracy_deg``, ``axis_accuracy_deg``); only
  the mean height is fixed (Σz = 0) and the mean slopes are measured.  The
  positions say nothing along the gauge, so β2 stays at its nominal value and
  the slope across the axis is known to about the tilt's accuracy.
* ``"level"``: the least-squares plane of the heights over view 1's (x, y)
  is z = 0; β2 and φ are refined (relative to the sample's mean plane).  A
  sample whose mean plane is tilted by γ across the axis in view 1 comes out
  level, with its heights scaled by about ``sin β/sin(β + γ)``.
* ``"nominal"``: β2 and φ are held at the goniometer's values; only the mean
  height is fixed (Σz = 0) and the mean slopes are measured.

* **Phase 1** fits the 3D positions so that their projections match both 2D
  models.  For a given view geometry this is linear in the atoms, each atom a
  3×3 weighted least-squares problem (weights from the 2D Cramér–Rao
  uncertainties) plus the three gauge constraints; the six geometry numbers
  are fitted around it by Levenberg–Marquardt (variable projection).
* **Phase 2** fits both images at once: each view is simulated from the
  projected 3D atoms with its own probe, scale and background, atoms seen in
  only one view kept as fixed background.  Joint Gauss–Newton over all 3D
  positions, the geometry and each view's globals, solved matrix-free by
  preconditioned CG (the same machinery as the 2D refinement).
* **More than two views** (beyond the paper, which reconstructed pairs):
  view k ≥ 2 has its own block (β_k, φ_k, ψ_k, ln s_k, t_k) in θ; view 1 is
  identified with each other view; an atom is in the model when view 1 and at
  least one other view have it, and each phase sums over the views that do
  (:func:`reconstruct_3d_views`).  The gauge is fixed in the same three ways,
  on every view's tilt and axis.
* **Atoms that changed between the exposures** (beyond the paper): atoms whose
  neighbourhood differs between view 1 and another view are flagged and left
  out of the fit (:mod:`..changes`).
* **Atoms one view missed** (beyond the paper): after phase 2, atoms of one
  2D model that the 3D model lacks are proposed in 3D and kept where both
  images need them (:mod:`._add_atoms`); phase 2 then runs again.
"""

from ._driver import (iter_reconstruct_3d, iter_reconstruct_3d_views, reconstruct_3d,
                      reconstruct_3d_views)
from ._identify import ViewsIdentified, identify_views
from ._settings import ReconstructionError, ReconstructSettings

__all__ = ["ReconstructSettings", "reconstruct_3d", "iter_reconstruct_3d",
           "reconstruct_3d_views", "iter_reconstruct_3d_views", "ReconstructionError",
           "identify_views", "ViewsIdentified"]
