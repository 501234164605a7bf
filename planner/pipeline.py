"""The planner's entry point, ``plan(request) -> Plan``: the paper's stages in order.

1. The scaled Euclidean reconstruction (§3.1), accepted as a rigid motion and checked
   against the request's plane claims (:func:`~.reconstruction_stage.accepted_reconstruction`).
2. The camera path ``Υ_0 = Υ_i, ..., Υ_{N-1} = 0`` (§3.2-3.5, :func:`_path`): the modified
   potential field's (eqs. 1, 8, 17-22), its corners rounded for the rest-to-rest law; where
   the field is stuck, the rescue NLP's; smoothed by the NLP when asked
   (:mod:`.path_refinement`).  The image trajectories and depth ratios along it (§3.3,
   eqs. 13-16) come with it.  :class:`PathResult` says which (:class:`PathMethod`).
3. The C2 timing law (§4, eq. 23) and its verification: the splines keep the barriers
   between the samples and the rest-to-rest law its limits (:mod:`.timing_law`); a sample
   inserted to repair a spline passes the potential field's own test.

The request, its parsing and its validation are :mod:`.request`, the work limits and the
time budget :mod:`.cost_model`, the response and its JSON :mod:`.response`.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, replace
from enum import Enum
from typing import Any

import numpy as np

from .barriers import endpoint_clearances
from .corner_rounding import round_corners
from .cost_model import (
    UNLIMITED,
    Budget,
    check_nlp_size,
    check_request_cost,
    check_samples,
    max_samples,
    min_samples,
)
from .errors import PlanningFailed, TooExpensive
from .image_trajectories import image_trajectories
from .parameterization import upsilon_from_pose
from .path_refinement import optimize_camera_path, preload
from .potential_field import (
    CameraPath,
    FieldSettings,
    feasible_configurations,
    field_of,
    plan_camera_path,
)
from .reconstruction_stage import accepted_reconstruction
from .request import SAFETY_PX, PlanRequest
from .response import Diagnostics, Plan, RefinementReport
from .scaled_reconstruction import COINCIDE_TOL_PX, Reconstruction
from .timing_law import (
    FeasibleTiming,
    SampleAt,
    SplineBarriers,
    feasible_timing,
    stationary_timing,
)
from .timing_spec import TimingLimits, TimingSpec

__all__ = [
    "STUCK",
    "PathMethod",
    "PathResult",
    "field_settings",
    "plan",
    "timing_limits",
    "timing_spec",
]

#: Potential-field failures that the rescue NLP (and a narrower clearance) may solve.
STUCK = ("local_minimum", "max_iterations")
#: Why a refined path is not used when its splines cannot be made to keep the constraints.
SPLINES_BREAK = "its splines break a constraint between samples"


class PathMethod(Enum):
    """How the camera path was obtained; :attr:`json` is the response's ``method``."""

    #: The images coincide: the zero-length path of two equal samples (no field runs).
    AT_GOAL = "at_goal"
    #: The modified potential field's path (§3.4-3.5), its corners rounded for the
    #: rest-to-rest law.
    FIELD = "potential_field"
    #: The NLP's path from the straight line, where the field is stuck.
    RESCUED = "rescued"
    #: The field's path smoothed by the NLP (``refine``).
    REFINED = "refined"

    @property
    def json(self) -> str:
        """The response's ``method``: the zero-length path counts as the field's."""
        return PathMethod.FIELD.value if self is PathMethod.AT_GOAL else self.value


@dataclass(frozen=True)
class PathResult:
    """A camera path and what the camera sees along it, ready for the timing law.

    path: (N, 6) ``Υ_k = [t_k/d*, (uθ)_k]`` in ``F*`` (``Υ_{N-1} = 0``); features:
    (N, n, 2) pixels, ``features[0]`` and ``features[-1]`` the measured images; rho:
    (N, n) ``Z/d*``; method: how it was obtained; settings: the potential field's settings
    it keeps (the safety clearance actually kept) -- the samples the timing law inserts
    pass the same test; None for ``AT_GOAL`` and only then (no field ran, no sample can be
    inserted); iterations, escapes: the field's steps and escapes; margin_px: the smallest
    α used (pixels); influence_px: (K,) the l used (pixels); rounded_samples: samples moved
    by the corner rounding; refinement: the NLP's report when it ran (refine or rescue);
    warnings: the path's (after the reconstruction's); fallback: the field's path that a
    ``REFINED`` path refines -- with the refinement reported rejected -- planned instead if
    the refined splines break a constraint between samples; a ``REFINED`` path has one,
    no other path does.
    """

    path: np.ndarray
    features: np.ndarray
    rho: np.ndarray
    method: PathMethod
    settings: FieldSettings | None
    iterations: int
    escapes: int
    margin_px: float
    influence_px: tuple[float, ...]
    rounded_samples: int = 0
    refinement: RefinementReport | None = None
    warnings: tuple[str, ...] = ()
    fallback: PathResult | None = None

    def __post_init__(self) -> None:
        assert (self.settings is None) == (self.method is PathMethod.AT_GOAL), (
            "a path has the field's settings unless it is the zero-length one"
        )
        assert (self.fallback is not None) == (self.method is PathMethod.REFINED), (
            "a refined path, and only a refined one, has the field's path as its fallback"
        )
        assert self.fallback is None or self.fallback.method is PathMethod.FIELD, (
            "the fallback of a refined path is the field's path"
        )


@dataclass(frozen=True)
class _TimedPath:
    """The path planned (a refined path's ``fallback`` if its splines broke a constraint)
    and its verified timing law."""

    path: PathResult
    timing: FeasibleTiming


def plan(
    request: PlanRequest | dict[str, Any],
    *,
    timeout: float | None = None,
    budget: Budget | None = None,
) -> Plan:
    """Plan image trajectories from ``request.initial`` to ``request.desired``.

    Accepts a :class:`PlanRequest` or its JSON form.  Returns a :class:`Plan` whose every
    sample keeps every constraint, and whose splines provably stay in the image (Bernstein
    hull of every cubic piece) and keep every occlusion constraint at
    ``OCCLUSION_CHECK_POINTS`` points per interval (:mod:`.timing_law`) -- samples are
    inserted where needed.
    Raises a :class:`~vsplan.planner.errors.PlanningError` subclass otherwise:
    :class:`~vsplan.planner.errors.TooExpensive` for work beyond a limit of the cost model
    (:mod:`.cost_model`), decided before that work is allocated; with ``timeout``
    (seconds) or a :class:`~vsplan.planner.cost_model.Budget` (which can also be
    cancelled), :class:`PlanningFailed` with reason ``timeout`` (``cancelled``) in whatever
    phase the budget runs out (the computation stops itself; an NLP solve or build that
    has started finishes first, IPOPT's solve within ``MAX_WALL_S``).
    """
    t0 = time.perf_counter()
    if budget is None:
        budget = Budget(timeout)
    req = request if isinstance(request, PlanRequest) else PlanRequest.from_dict(request)
    check_request_cost(req)
    # a mark on an image limit at an end (V1 infinite): refused before any work; the
    # occlusion constraints at the ends are checked after the reconstruction (whose
    # refusals come first), by the same function
    cam = req.camera
    ends = np.stack([req.initial, req.desired])
    endpoint_clearances(ends, cam.width, cam.height, (), visibility=req.visibility.enabled)
    budget.check("before the reconstruction")
    rec = accepted_reconstruction(req, budget)
    budget.check("after the reconstruction")
    timed = _timed(req, rec, _path(req, rec, budget))
    return _plan_of(rec, timed, (time.perf_counter() - t0) * 1e3)


def field_settings(req: PlanRequest, budget: Budget = UNLIMITED) -> FieldSettings:
    """The potential field's settings of a request, with the time ``budget`` and the
    response-size cap on the samples (:mod:`.cost_model`)."""
    return FieldSettings(
        step=req.step,
        max_iterations=req.max_iterations,
        visibility=req.visibility.enabled,
        margin=req.visibility.margin,
        visibility_weight=req.visibility.weight,
        occlusions=req.occlusions,
        seed=req.seed,
        budget=budget,
        safety_px=req.safety_px,
        max_samples=max_samples(len(req.initial)),
    )


def timing_limits(req: PlanRequest) -> TimingLimits:
    """The limits of the rest-to-rest law of a request (the path speed: one full step per
    frame period, the paper's speed)."""
    tm = req.timing
    return TimingLimits(
        d_star=tm.d_star,
        max_speed=tm.max_speed,
        max_acceleration=tm.max_acceleration,
        max_image_speed=tm.max_image_speed,
        max_path_speed=req.step / req.frame_period,
    )


def _spline_barriers(req: PlanRequest) -> SplineBarriers:
    """The barriers of a request that the timing law's splines keep between the samples
    (those the field keeps at the samples: V1 when enabled, the V2 constraints)."""
    return SplineBarriers(visibility=req.visibility.enabled, occlusions=req.occlusions)


def timing_spec(req: PlanRequest) -> TimingSpec:
    """The timing law of a request (§4)."""
    return TimingSpec(
        law=req.timing.law,
        boundary=req.boundary,
        step=req.step,
        frame_period=req.frame_period,
        limits=timing_limits(req),
    )


# -- 2. the camera path -----------------------------------------------------------------------
def _path(req: PlanRequest, rec: Reconstruction, budget: Budget) -> PathResult:
    """The camera path from ``Υ_i`` to ``Υ* = 0`` (§3.2-3.5): none to plan when the images
    coincide; else the potential field's, or the rescue NLP's where the field is stuck;
    the field's smoothed by the NLP when the request asks to ``refine`` it."""
    if np.max(np.abs(req.initial - req.desired)) <= COINCIDE_TOL_PX:
        return _at_goal(req, rec)
    found = _field_or_rescue(req, rec, budget)
    if req.refine and found.method is PathMethod.FIELD:
        return _refined(req, rec, found)
    return found


def _at_goal(req: PlanRequest, rec: Reconstruction) -> PathResult:
    """The camera is already at the goal: a zero-length path of two equal samples, after
    the field's end-point check on the measured images (the field reads the reprojected
    ones, equal to them within the accepted residual)."""
    cam = req.camera
    ends = np.stack([req.initial, req.desired])
    endpoint_clearances(ends, cam.width, cam.height, req.occlusions, visibility=False)
    return PathResult(
        path=np.zeros((2, 6)),
        features=np.stack([req.desired, req.desired]),
        rho=np.stack([np.asarray(rec.points)[:, 2]] * 2),
        method=PathMethod.AT_GOAL,
        settings=None,
        iterations=0,
        escapes=0,
        margin_px=req.visibility.margin if req.visibility.enabled else 0.0,
        influence_px=tuple(c.influence for c in req.occlusions),
    )


def _field_or_rescue(req: PlanRequest, rec: Reconstruction, budget: Budget) -> PathResult:
    """The potential field's path (§3.4-3.5) -- again with the base clearance when the
    noise's clearance leaves the field in a local minimum, said in a warning whatever comes
    next -- or, where the field is stuck (``STUCK``) and the request allows a ``rescue``,
    the rescue NLP's (with the clearance the field last tried)."""
    settings = field_settings(req, budget=budget)
    ups0 = upsilon_from_pose(rec.rotation, rec.translation)
    check_samples(
        min_samples(float(np.linalg.norm(ups0)), req.step),
        len(req.initial),
        f"the shortest path from the initial configuration (|Υ_i| = "
        f"{float(np.linalg.norm(ups0)):.3g}) at step {req.step:g}",
    )
    notes: tuple[str, ...] = ()
    try:
        try:
            cp = plan_camera_path(req.camera, rec.points, ups0, settings)
        except PlanningFailed as exc:
            if not (exc.reason == "local_minimum" and settings.safety_px > SAFETY_PX):
                raise
            notes = (
                f"no path keeps the clearance {settings.safety_px:.3g} px of noise_px = "
                f"{req.noise_px:g} (the potential field: {exc.reason}); planned with "
                f"the base clearance {SAFETY_PX:g} px",
            )
            settings = replace(settings, safety_px=SAFETY_PX)
            cp = plan_camera_path(req.camera, rec.points, ups0, settings)
    except PlanningFailed as exc:
        if not (req.rescue and exc.reason in STUCK):
            raise
        return _rescued(req, rec.points, ups0, settings, exc, notes)
    return _field_path(req, rec, cp, settings, notes)


def _field_path(
    req: PlanRequest,
    rec: Reconstruction,
    cp: CameraPath,
    settings: FieldSettings,
    notes: tuple[str, ...],
) -> PathResult:
    """The field's path ``cp``, its corners rounded for the rest-to-rest law
    (:func:`~.corner_rounding.round_corners`: the moved samples re-projected, the samples
    that come too close dropped), starting and ending at the measured images (they differ
    from the projections of the reconstruction by at most the residual, 0 on exact data)."""
    path, feats, rho = cp.path, cp.features.copy(), cp.rho
    rounded = 0
    if req.timing.law == "rest_to_rest":
        settings.budget.check("rounding the path's corners")
        round_path, moved, keep = round_corners(
            req.camera, rec.points, path, settings, field=cp.field
        )
        rounded = int(moved.sum())
        if rounded:
            feats, rho = feats.copy(), rho.copy()
            feats[moved], rho[moved] = image_trajectories(req.camera, rec.points, round_path[moved])
            path, feats, rho = round_path[keep], feats[keep], rho[keep]
    feats[0], feats[-1] = req.initial, req.desired
    return PathResult(
        path=path,
        features=feats,
        rho=rho,
        method=PathMethod.FIELD,
        settings=settings,
        iterations=cp.iterations,
        escapes=cp.escapes,
        margin_px=cp.margin,
        influence_px=tuple(cp.influences),
        rounded_samples=rounded,
        warnings=(*notes, *cp.warnings),
    )


def _rescued(
    req: PlanRequest,
    points: np.ndarray,
    ups0: np.ndarray,
    settings: FieldSettings,
    failure: PlanningFailed,
    notes: tuple[str, ...],
) -> PathResult:
    """The camera path from the NLP started on the straight line ``Υ_i -> 0``, where the
    potential field failed (``failure``); re-raises ``failure`` (with the rescue's report)
    if the rescue fails too, or says in it that the rescue was not tried (too large).
    points: (n, 3) ``X*/d*``; ups0: (6,) ``Υ_i``; notes: the warnings so far."""
    try:
        check_nlp_size(len(points), req.occlusions, "rescue")
    except TooExpensive as exc:
        raise PlanningFailed(
            f"{failure.message} -- the rescue NLP was not tried: {exc.message}", **failure.details
        ) from None
    straight = np.stack([ups0, np.zeros(6)])
    got = optimize_camera_path(req.camera, points, straight, settings, require_lower_cost=False)
    report = got.report("rescue")
    if got.path is None:
        raise PlanningFailed(
            f"{failure.message} -- and the rescue NLP failed too: {got.reason}",
            reason=failure.reason,
            rescue=report.to_dict(),
            **{k: v for k, v in failure.details.items() if k != "reason"},
        )
    feats, rho = image_trajectories(req.camera, points, got.path)
    feats[0], feats[-1] = req.initial, req.desired
    fld = field_of(req.camera, points, ups0, settings)
    return PathResult(
        path=got.path,
        features=feats,
        rho=rho,
        method=PathMethod.RESCUED,
        settings=settings,
        iterations=int(failure.details.get("iterations", 0)),
        escapes=int(failure.details.get("escapes", 0)),
        margin_px=float(fld.margins.min()) if settings.visibility else 0.0,
        influence_px=tuple(fld.influences),
        refinement=report,
        warnings=(
            *notes,
            *fld.warnings,
            f"the potential field failed ({failure.reason}); the path is the rescue NLP's",
        ),
    )


def _refined(req: PlanRequest, rec: Reconstruction, field: PathResult) -> PathResult:
    """The field's path smoothed by the NLP (:func:`~.path_refinement.optimize_camera_path`),
    with the field's path as its ``fallback``; the field's path itself, with the report and
    a warning, when the NLP's path is rejected."""
    assert field.settings is not None  # a field's path
    got = optimize_camera_path(req.camera, rec.points, field.path, field.settings)
    report = got.report("refine")
    if got.path is None:
        return _refinement_not_used(field, report)
    feats, rho = image_trajectories(req.camera, rec.points, got.path)
    feats[0], feats[-1] = req.initial, req.desired
    rejected = replace(report, accepted=False, reason=SPLINES_BREAK)
    return replace(
        field,
        path=got.path,
        features=feats,
        rho=rho,
        method=PathMethod.REFINED,
        refinement=report,
        fallback=_refinement_not_used(field, rejected),
    )


def _refinement_not_used(field: PathResult, report: RefinementReport) -> PathResult:
    """The field's path, reporting the refinement that is not used and why."""
    return replace(
        field,
        refinement=report,
        warnings=(*field.warnings, f"refinement not used: {report.reason}"),
    )


# -- 3. the timing law and its verification -----------------------------------------------------
def _timed(req: PlanRequest, rec: Reconstruction, found: PathResult) -> _TimedPath:
    """The timing law of ``found`` whose splines keep every constraint (§4); a refined path
    whose splines cannot be repaired gives way to its ``fallback``, the field's path."""
    spec = timing_spec(req)
    if found.fallback is not None:
        try:
            return _TimedPath(found, _timing(req, rec, found, spec))
        except PlanningFailed as exc:
            if exc.reason != "spline_violation":
                raise
        found = found.fallback
    return _TimedPath(found, _timing(req, rec, found, spec))


def _timing(
    req: PlanRequest, rec: Reconstruction, found: PathResult, spec: TimingSpec
) -> FeasibleTiming:
    """:func:`~.timing_law.feasible_timing` of the path, its inserted samples tested and
    projected as the field's (:func:`_field_samples`); the zero-length path's (no field
    ran): :func:`~.timing_law.stationary_timing`."""
    barriers = _spline_barriers(req)
    settings = found.settings
    if settings is None:  # AT_GOAL
        return stationary_timing(req.camera, found.path, found.features, found.rho, spec, barriers)
    return feasible_timing(
        req.camera,
        found.path,
        found.features,
        found.rho,
        spec,
        barriers,
        _field_samples(req, rec, found.path[0], settings),
        settings.budget,
    )


def _field_samples(
    req: PlanRequest, rec: Reconstruction, start: np.ndarray, settings: FieldSettings
) -> SampleAt:
    """The exact samples (pixels, ``Z/d*``: :func:`~.image_trajectories.image_trajectories`)
    of configurations (M, 6) ``Υ`` that all pass the test of the field's samples
    (:func:`~.potential_field.feasible_configurations`, with the clearances of the path
    from ``start`` = ``Υ_i`` planned with ``settings``); None if one fails."""

    def sample_at(configurations: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        ok = feasible_configurations(req.camera, rec.points, start, settings, configurations)
        if not ok.all():
            return None
        return image_trajectories(req.camera, rec.points, configurations)

    return sample_at


def _plan_of(rec: Reconstruction, timed: _TimedPath, planning_ms: float) -> Plan:
    """The response (:mod:`.response`) of a timed path."""
    found, timing = timed.path, timed.timing
    diagnostics = Diagnostics(
        iterations=found.iterations,
        planning_ms=planning_ms,
        min_border_px=timing.min_border_px,
        min_occlusion_px=timing.min_occlusion_px,
        escapes=found.escapes,
        margin_px=found.margin_px,
        influence_px=found.influence_px,
        inserted_samples=timing.inserted_samples,
        refinement=found.refinement,
        timing=timing.report,
        rounded_samples=found.rounded_samples,
    )
    return Plan(
        times=timing.law.times,
        features=timing.features,
        rho=timing.rho,
        camera_path=timing.path,
        timing=timing.law,
        reconstruction=rec,
        diagnostics=diagnostics,
        method=found.method.json,
        warnings=(*rec.warnings, *found.warnings),
    )


def warm_up() -> None:
    """Load the planner's compiled code (0.3-1.8 s; the first time after an install or a
    change, compile it: 30-40 s) by planning a small problem with every barrier, and CasADi
    with its IPOPT plugin (:func:`~.path_refinement.preload`, ~25 ms).  This
    module calls it when it is imported (``from vsplan.planner import plan``), so that the
    import pays the load and no :func:`plan` does; calling it again costs one small plan
    (~10 ms).  Compiled code is cached on disk (:mod:`.jit`)."""
    from .camera import Camera
    from .parameterization import rotation_from_utheta

    cam = Camera(fx=800.0, fy=800.0, cx=400.0, cy=300.0, width=800.0, height=600.0)
    marks = np.array(
        [[-0.2, -0.2, 0.0], [0.2, -0.2, 0.0], [0.2, 0.2, 0.0], [-0.2, 0.2, 0.0], [0.45, 0.0, 0.0]]
    )
    seen = []
    for utheta, t in (([0.1, -0.2, 0.3], [0.15, -0.1, -1.6]), ([0.0, 0.0, 0.0], [0.0, 0.0, -1.5])):
        px, _ = cam.project_pose(marks, rotation_from_utheta(np.array(utheta)), np.array(t))
        seen.append(px.tolist())
    plan(
        {
            "camera": cam.to_dict(),
            "initial": seen[0],
            "desired": seen[1],
            "plane": [0, 1, 2, 3, 4],
            "occlusions": [{"point": 4, "polygon": [0, 1, 2, 3], "min_distance": 5.0}],
        }
    )
    preload()


# Importing this module loads the compiled code (about 0.3 s; the first time after an
# install or a change, compiles it: 30-40 s), so that no plan() pays for it, a process's
# first included (docs/performance.md, "The disk cache").  A failure here is reported by
# the plan() that meets it, not by the import.
try:
    warm_up()
except Exception as exc:  # noqa: BLE001 -- any failure; plan() raises it again
    warnings.warn(
        f"vsplan.planner could not load its compiled code at import ({exc!r}); "
        "the first plan() will try again",
        RuntimeWarning,
        stacklevel=1,
    )
