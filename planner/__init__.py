"""vsplan.planner -- image-space path planning for visual servoing.

One entry point, :func:`plan`, from a :class:`PlanRequest` (or its JSON form) to a
:class:`Plan`.  The modules follow the paper, one idea each:

========================  ==========================================================
``camera``                intrinsics ``A``, the one frame transform and projection
``parameterization``      ``Υ = [t/d*, uθ]`` and ``M`` (eq. 20)
``scaled_reconstruction`` homography / essential matrix, decomposition (§3.1, eq. 16)
``plane_check``           is the claimed plane one plane? is a face seen from both
                          sides? (§3.1)
``reconstruction_stage``  reconstruct, accept the residual, diagnose a refused plane
                          claim: §3.1 as ``plan()`` runs it
``image_trajectories``    pixels and ``ρ = Z/d*`` along a camera path (§3.3, eqs. 13-15)
``interaction_matrix``    ``L`` in pixels (eqs. 9, 20), ``∂s/∂Υ = L M``
``barriers``              V1 visibility, V2 self-occlusion (§3.5, eqs. 18-22)
``potential_field``       the modified potential field and its escape (§2, §3.4)
``field_kernel``          the field's walk, compiled (eqs. 1, 6-8, 17-22)
``corner_rounding``       the field's corners rounded before the timing law
``path_refinement``       the CasADi NLP: smoothing and rescue with hard barriers
``timing_spec``           the laws, limits and report of the timing law (types, §4)
``reachability``          TOPP-RA, compiled: the rest-to-rest law's solver
``timing_law``            sample times, C2 splines (§4, eq. 23), the splines checked
``request``               the request: strict JSON, fields, defaults, the one validator
``cost_model``            the work limits of a request and its time budget
``jit``                   numba's compiler, its disk cache keyed on every compiled module
``pipeline``              ``plan()``: reconstruct -> path -> timing law, in order
``response``              the response: ``Plan``, ``Diagnostics`` and their JSON
========================  ==========================================================
"""

from typing import TYPE_CHECKING, Any

from .camera import Camera
from .errors import (
    DegenerateConfiguration,
    InvalidInput,
    InvalidJSON,
    PlanningError,
    PlanningFailed,
    ReconstructionFailed,
    TooExpensive,
)
from .request import PlanRequest
from .response import Plan

if TYPE_CHECKING:
    from .pipeline import plan, warm_up

__all__ = [
    "Camera",
    "DegenerateConfiguration",
    "InvalidInput",
    "InvalidJSON",
    "Plan",
    "PlanRequest",
    "PlanningError",
    "PlanningFailed",
    "ReconstructionFailed",
    "TooExpensive",
    "plan",
    "warm_up",
]


def __getattr__(name: str) -> Any:
    """``plan`` and ``warm_up``, from :mod:`.pipeline` on first use: importing it loads the
    planner's compiled code (about 0.3 s), which what only reads or checks a request or a
    camera (``errors``, ``request``, ``camera``: the CLI's remote commands, the control
    laws) does not need."""
    if name in ("plan", "warm_up"):
        from . import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
