"""What the request claims about planes (§3.1), checked against the images: is the claimed
reference plane one plane, is each occlusion face seen from one side?

* The marks given as the reference plane ``plane`` (>= 4) must be coplanar: the homography
  route forces them onto one plane, so a mark that is off it biases the whole reconstruction
  and no residual shows it (4 marks always fit a homography).  :func:`plane_claim` measures
  the distance of a plane mark to the plane of the others
  (:func:`~.scaled_reconstruction.measure_plane_offset`), in units of that plane's distance
  ``d*`` to the desired camera, and refuses it beyond ``COPLANAR_TOL`` (1 %) or warns beyond
  ``PLANE_WARN_TOL`` (0.2 %) -- only when the images resolve it (the F test of
  ``PlaneOffset.significant``), so that pixel noise on a correct plane is not taken for a
  false plane.  This is the second of two coplanarity criteria: the first,
  ``scaled_reconstruction.COPLANAR_TOL_PX`` (2 px), is the reconstruction's own refusal of
  >= 5 plane marks that no homography transfers within 2 px RMS -- a test in the image,
  blind to an offset that the homography absorbs (always with 4 plane marks); this one
  measures the offset in space, d*-relative, whatever the number of plane marks.
* Each occlusion polygon is an opaque face: seen from the other side of its plane, its
  image polygon has the opposite orientation.  :func:`face_orientation_warnings` flags a
  polygon whose signed image area changes sign between the initial and the desired image:
  the camera would have to cross the face's plane, where the face would hide the marks.

The reconstruction stage of :func:`~.pipeline.plan` runs both on every request
(:func:`~.reconstruction_stage.accepted_reconstruction`).  ``docs/reconstruction.md``
("Plane claims") gives the measurements behind the thresholds.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .barriers import OcclusionConstraint, signed_area
from .camera import Camera
from .cost_model import Budget
from .errors import DegenerateConfiguration
from .scaled_reconstruction import PlaneOffset, Reconstruction, measure_plane_offset

__all__ = [
    "COPLANAR_TOL",
    "PLANE_WARN_TOL",
    "FAILED_FALSE_ALARM",
    "plane_claim",
    "face_orientation_warnings",
    "signed_area",
]

#: Distance of a plane mark off the plane of the others (fraction of d*) above which a
#: resolved offset refuses the request (``DegenerateConfiguration``, ``field="plane"``,
#: naming the mark).  On the shipped scenes 0.5 % / 1 % of d* biases the rotation by a
#: median 2.2 / 4.8 deg with 5 marks, 0.9 / 1.8 deg with 8, 0.6 / 1.1 deg with 12.
COPLANAR_TOL = 0.01

#: Distance of a plane mark off the plane of the others (fraction of d*) above which a
#: resolved offset is reported by a warning.  On the shipped scenes 0.2 % of d* biases the
#: rotation by a median 0.9 / 0.4 / 0.2 deg with 5 / 8 / 12 marks, a third of the median
#: error that 0.5 px pixel noise causes (2.4 / 1.3 / 1.1 deg); the rounding of the scene
#: files (marks to 1e-6 m) gives offsets below 1e-4 %.
PLANE_WARN_TOL = 0.002
#: False-alarm probability of the F test when the coplanar reconstruction failed or leaves
#: more than ``max_residual_px``: the request fails either way, and a false plane is then
#: the better explanation of the failure whenever pixel noise explains it with less than 1 %.
FAILED_FALSE_ALARM = 0.01


def plane_claim(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: Sequence[int] | None,
    coplanar: Reconstruction | None,
    max_residual_px: float,
    refuse_at: float = COPLANAR_TOL,
    warn_at: float = PLANE_WARN_TOL,
    budget: Budget | None = None,
) -> list[str]:
    """Check that the marks given as ``plane`` are coplanar; returns the warnings.

    camera, initial (n, 2), desired (n, 2) pixels, plane: as for ``reconstruct``.
    coplanar: the reconstruction with every plane mark on the plane, ``None`` when it failed.
    max_residual_px: the request's bound on the RMS residual (pixels).
    refuse_at, warn_at: distances off the plane (fractions of d*).
    budget: the plan's :class:`~vsplan.planner.cost_model.Budget` (None: no limit).

    The offset counts when the images resolve it: ``PlaneOffset.significant``, the F test
    of the coplanar fit against the fit with the mark off the plane (when the coplanar fit
    has no physically valid solution at all, the latter must also explain the images within
    ``max_residual_px``); at ``FAILED_FALSE_ALARM`` instead when the coplanar reconstruction
    failed (``None``) or leaves more than ``max_residual_px``.  A resolved offset beyond
    ``refuse_at`` raises :class:`DegenerateConfiguration` (``field="plane"``) naming the
    mark and its distance; beyond ``warn_at`` it gives a warning containing "coplanar" --
    unless the coplanar reconstruction failed or leaves more than ``max_residual_px`` (the
    request fails anyway).  Nothing is said when the offset cannot be measured (see
    ``measure_plane_offset``) or is not resolved.
    """
    check = measure_plane_offset(camera, initial, desired, plane, coplanar, budget)
    if check is None:
        return []
    failed = coplanar is None or not coplanar.residual_px <= max_residual_px
    # a request that fails anyway only needs the likelier explanation of its failure
    resolved = check.resolved_at(FAILED_FALSE_ALARM) if failed else check.significant
    # a coplanar fit with no physically valid solution: only if the other one fits
    resolved = resolved and (
        math.isfinite(check.coplanar_px) or check.residual_px <= max_residual_px
    )
    off = abs(check.offset)
    if not resolved or off <= warn_at:
        return []
    where = (
        f"mark {check.mark} lies {100 * off:.1f} % of the plane's distance d* away from "
        f"the plane through marks {list(check.others)}"
    )
    evidence = _evidence(check)
    if off > refuse_at:
        raise DegenerateConfiguration(
            f"the marks given as the plane {list(plane or ())} are not coplanar: {where} "
            f"(tolerance {100 * refuse_at:g} %); {evidence}",
            field="plane",
        )
    if failed:
        return []
    return [
        f"the marks given as the plane {list(plane or ())} may not be coplanar: mark "
        f"{check.mark} lies {100 * off:.2f} % of d* off the plane through marks "
        f"{list(check.others)} (warned above {100 * warn_at:g} %, refused above "
        f"{100 * refuse_at:g} %); the reconstruction puts it on the plane; {evidence}"
    ]


def _evidence(check: PlaneOffset) -> str:
    """What the images say, for a message."""
    text = f"with it off the plane the images are explained within {check.residual_px:.2g} px RMS"
    if math.isfinite(check.coplanar_px):
        text += f", against {check.coplanar_px:.2g} px with it on the plane"
    else:
        text += ", with it on the plane no reconstruction is physically valid"
    if len(check.others) == 3:
        text += " (with four plane marks, which one is off cannot be told)"
    return text


def face_orientation_warnings(
    initial: np.ndarray, desired: np.ndarray, occlusions: Sequence[OcclusionConstraint]
) -> list[str]:
    """Warnings for the occlusion polygons seen from opposite sides in the two images.

    initial, desired: (n, 2) pixels; occlusions: the constraints, whose polygons are opaque
    faces.  A planar face in front of a camera is imaged with the orientation of its vertex
    order seen from the camera's side of its plane, so opposite signs of the signed image
    area mean that the initial and desired cameras are on opposite sides of the face's
    plane: the face would hide the marks behind it from one of them.  A polygon of zero area
    (seen edge-on) in either image is not flagged.
    """
    initial = np.asarray(initial, dtype=float)
    desired = np.asarray(desired, dtype=float)
    out = []
    for k, c in enumerate(occlusions):
        idx = list(c.polygon)
        a_i, a_d = signed_area(initial[idx]), signed_area(desired[idx])
        if a_i * a_d < 0.0:
            out.append(
                f"occlusion {k}: polygon {idx} is seen from opposite sides of its plane in the "
                f"initial and desired images (signed image areas {a_i:.4g} and {a_d:.4g} "
                f"px^2): an opaque face would hide its marks from one of the two cameras; "
                f"check the polygon and the mark correspondences"
            )
    return out
