"""The reconstruction stage of :func:`~.pipeline.plan` (§3.1 as plan() runs it): reconstruct,
accept the residual, diagnose a refused plane claim.

:func:`accepted_reconstruction` is :func:`~.scaled_reconstruction.reconstruct` (eqs. 9-12,
15-16) of a request, refused when its RMS reprojection residual exceeds ``max_residual_px``
(the two images are then no rigid motion of a static target).  On every request the claimed
plane is checked (:func:`~.plane_check.plane_claim` at ``COPLANAR_TOL``), also when the
reconstruction fails -- a false plane is then the likelier explanation of the failure --
and the faces are checked (:func:`~.plane_check.face_orientation_warnings`); their warnings
are added to the reconstruction's own.
"""

from __future__ import annotations

from dataclasses import replace

from .cost_model import UNLIMITED, Budget
from .errors import DegenerateConfiguration, ReconstructionFailed
from .plane_check import COPLANAR_TOL, face_orientation_warnings, plane_claim
from .request import PlanRequest
from .scaled_reconstruction import Reconstruction, reconstruct

__all__ = ["accepted_reconstruction"]


def accepted_reconstruction(req: PlanRequest, budget: Budget = UNLIMITED) -> Reconstruction:
    """The scaled reconstruction of ``req`` (§3.1), accepted as a rigid motion of a static
    target.

    Raises what :func:`~.scaled_reconstruction.reconstruct` raises, and
    :class:`ReconstructionFailed` (with ``residual_px``) when its RMS reprojection residual
    exceeds ``req.max_residual_px`` (or is NaN).  On every request the ``plane`` marks are
    checked (:func:`~.plane_check.plane_claim` at ``COPLANAR_TOL``): a resolved offset
    beyond it raises :class:`DegenerateConfiguration` naming the mark -- also in place of a
    failure of the reconstruction (when ``reconstruct`` fails, or refuses >= 5 plane marks
    at ``COPLANAR_TOL_PX``, or the residual is too large), since a false plane is then the
    likelier explanation.  Returns the reconstruction with the warnings of the plane check
    and of the face check (:func:`~.plane_check.face_orientation_warnings`) added to its
    own.  budget: checked after the reconstruction and between the plane check's candidates.
    """
    try:
        rec = reconstruct(req.camera, req.initial, req.desired, req.plane)
        budget.check("after the scaled reconstruction, before the plane check")
    except ReconstructionFailed:
        _plane_claim_of(req, None, budget)
        raise
    except DegenerateConfiguration as exc:
        if exc.details.get("field") == "plane":  # >= 5 plane marks fit no homography
            _plane_claim_of(req, None, budget)
        raise
    if not rec.residual_px <= req.max_residual_px:  # also rejects a NaN residual
        _plane_claim_of(req, rec, budget)
        raise ReconstructionFailed(
            f"the two images are not consistent with a rigid motion of a static target: the "
            f"best scaled reconstruction leaves an RMS reprojection residual of "
            f"{rec.residual_px:.3g} px (max_residual_px = {req.max_residual_px:g}); check the "
            "mark correspondences",
            residual_px=float(rec.residual_px),
        )
    notes = _plane_claim_of(req, rec, budget) + face_orientation_warnings(
        req.initial, req.desired, req.occlusions
    )
    if notes:
        rec = replace(rec, warnings=(*rec.warnings, *notes))
    return rec


def _plane_claim_of(req: PlanRequest, rec: Reconstruction | None, budget: Budget) -> list[str]:
    """:func:`~.plane_check.plane_claim` of the request's ``plane`` marks at
    ``COPLANAR_TOL``; ``rec``: the reconstruction with every plane mark on the plane,
    ``None`` when it failed."""
    return plane_claim(
        req.camera,
        req.initial,
        req.desired,
        req.plane,
        rec,
        req.max_residual_px,
        COPLANAR_TOL,
        budget=budget,
    )
