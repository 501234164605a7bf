"""The planner's entry point: ``plan(request) -> Plan`` and the response contract.

Pipeline (one way): scaled Euclidean reconstruction (§3.1) -> camera path from the modified
potential field (§2, §3.4-3.5) -> image trajectories and depth ratios (§3.3) -> C2 timing
law (§4).  Request and response are frozen value objects; the request, its parsing and its
validation are :mod:`.request`, the work limits and the time budget :mod:`.cost_model`;
``Plan.to_dict`` is the JSON form that the HTTP service serves unchanged.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from .barriers import OcclusionGeometry, border_clearances, endpoint_clearances
from .corner_rounding import round_corners
from .cost_model import (
    UNLIMITED,
    Budget,
    check_nlp_size,
    check_request_cost,
    check_samples,
    chunk_rows,
    max_samples,
    min_samples,
)
from .errors import (
    DegenerateConfiguration,
    PlanningFailed,
    ReconstructionFailed,
    TooExpensive,
)
from .image_trajectories import image_trajectories
from .parameterization import upsilon_from_pose
from .path_refinement import optimize_camera_path
from .plane_check import face_orientation_warnings, plane_claim
from .potential_field import (
    CameraPath,
    FieldSettings,
    feasible_configurations,
    field_of,
    plan_camera_path,
)
from .request import (  # noqa: F401  (the request contract, re-exported)
    DEFAULTS,
    FRAME_PERIOD_RANGE,
    MAX_ITERATIONS,
    MAX_MARKS,
    SAFETY_PX,
    STEP_RANGE,
    PlanRequest,
    Visibility,
)
from .scaled_reconstruction import COINCIDE_TOL_PX, Reconstruction, reconstruct
from .timing_law import (
    TimingLaw,
    TimingLimits,
    bernstein_bounds,
    limit_ratio,
    peak_rates,
    rest_to_rest_times,
    sample_times,
    stretched,
    stretched_peaks,
    timing_law,
)

#: Potential-field failures that the rescue NLP (and a narrower clearance) may solve.
STUCK = ("local_minimum", "max_iterations")
#: Points per spline interval at which the occlusion constraints are verified.
OCCLUSION_CHECK_POINTS = 16
#: Rounds of sample insertion allowed to repair a spline that may break a constraint.
MAX_SPLINE_REFINEMENTS = 6
#: Distance (relative to d*) beyond which a 'plane' mark is off the plane of the others.
COPLANAR_TOL = 0.01


@dataclass(frozen=True)
class Diagnostics:
    """iterations: potential-field steps; planning_ms: wall time; min_border_px: smallest
    distance of any mark to the image limits over the path (samples and spline);
    min_occlusion_px: per occlusion, the smallest signed distance over the path; escapes:
    local-minimum escapes made; margin_px, influence_px: the (smallest) α and the l actually
    used; inserted_samples: samples added so that the splines keep every constraint."""

    iterations: int
    planning_ms: float
    min_border_px: float
    min_occlusion_px: tuple[float, ...]
    escapes: int
    margin_px: float
    influence_px: tuple[float, ...]
    inserted_samples: int = 0
    refinement: dict[str, Any] | None = None
    timing: dict[str, Any] | None = None
    rounded_samples: int = 0


@dataclass(frozen=True, eq=False)
class Plan:
    """A feasible plan.

    times: (N,) s; features: (N, n, 2) pixels; rho: (N, n) ``Z/d*``; camera_path: (N, 6)
    ``Υ_k = [t_k/d*, (uθ)_k]`` of the planned frame in ``F*``; timing: the C2 splines;
    reconstruction: the scaled Euclidean reconstruction; diagnostics; method; warnings.
    ``s``, ``s_dot``, ``s_ddot``, ``rho_at`` evaluate the splines at any time as the SDK's
    plan does (the reference-trajectory protocol of the control laws).
    The arrays are the plan's own copies (left writeable: scipy's ``Rotation.from_rotvec``
    rejects read-only input).
    """

    times: np.ndarray
    features: np.ndarray
    rho: np.ndarray
    camera_path: np.ndarray
    timing: TimingLaw
    reconstruction: Reconstruction
    diagnostics: Diagnostics
    method: str = "potential_field"
    warnings: tuple[str, ...] = ()

    @property
    def duration(self) -> float:
        """Seconds from the initial to the desired image."""
        return self.timing.duration

    def _clamp(self, t: float | np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(t, dtype=float), 0.0, self.duration)

    def _features_at(self, t: float | np.ndarray, order: int) -> np.ndarray:
        """The features spline's ``order``-th derivative at ``t`` (clamped), shape
        ``t.shape + (n, 2)``; derivatives are zero outside ``[0, duration]``."""
        tt = np.asarray(t, dtype=float)
        spline = self.timing.features if order == 0 else self.timing.features.derivative(order)
        v = spline(self._clamp(tt)).reshape(tt.shape + (self.features.shape[1], 2))
        if order == 0:
            return v
        return np.where(((tt > self.duration) | (tt < 0.0))[..., None, None], 0.0, v)

    def s(self, t: float | np.ndarray) -> np.ndarray:
        """``s*(t)``: pixels, shape ``t.shape + (n, 2)``; the ends' images outside
        ``[0, duration]``."""
        return self._features_at(t, 0)

    def s_dot(self, t: float | np.ndarray) -> np.ndarray:
        """``∂s*/∂t`` (eq. 24): pixels/s, shape ``t.shape + (n, 2)``; zero outside."""
        return self._features_at(t, 1)

    def s_ddot(self, t: float | np.ndarray) -> np.ndarray:
        """``∂²s*/∂t²``: pixels/s², shape ``t.shape + (n, 2)``; zero outside."""
        return self._features_at(t, 2)

    def rho_at(self, t: float | np.ndarray) -> np.ndarray:
        """``ρ*(t) = Z/d*``: shape ``t.shape + (n,)``, clamped to ``[0, duration]``."""
        return self.timing.rho(self._clamp(t))

    def to_dict(self, arrays: bool = False) -> dict[str, Any]:
        """The JSON response of the contract.

        arrays: leave the numeric arrays as (C-contiguous float64) numpy arrays instead of
        lists -- for serializers that write numpy directly (the service uses orjson).
        """
        rec = self.reconstruction
        d = self.diagnostics

        def out(a: np.ndarray) -> Any:
            return np.ascontiguousarray(a, dtype=float) if arrays else a.tolist()

        return {
            "status": "ok",
            "method": self.method,
            "times": out(self.times),
            "features": out(self.features),
            "rho": out(self.rho),
            "camera_path": out(self.camera_path),
            "spline": {
                "breaks": out(self.timing.features.x),
                "features_coefficients": out(self.timing.features.c),
                "rho_coefficients": out(self.timing.rho.c),
            },
            "reconstruction": {
                "rotation": rec.rotation.tolist(),
                "translation": rec.translation.tolist(),
                "normal": rec.normal.tolist(),
                "homography": rec.homography.tolist(),
                "parallax": rec.parallax.tolist(),
                "plane": list(rec.plane),
                "residual_px": float(rec.residual_px),
                "method": rec.method,
            },
            "diagnostics": {
                "iterations": d.iterations,
                "planning_ms": d.planning_ms,
                "min_border_px": d.min_border_px,
                "min_occlusion_px": list(d.min_occlusion_px),
                "escapes": d.escapes,
                "margin_px": d.margin_px,
                "influence_px": list(d.influence_px),
                "inserted_samples": d.inserted_samples,
                "refinement": None if d.refinement is None else dict(d.refinement),
                "timing": None if d.timing is None else dict(d.timing),
                "rounded_samples": d.rounded_samples,
            },
            "warnings": list(self.warnings),
        }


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
    ``OCCLUSION_CHECK_POINTS`` points per interval -- samples are inserted where needed.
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
    cam = req.camera
    ends = np.stack([req.initial, req.desired])
    # a mark on an image limit at an end (V1 infinite): refused before any work; the
    # occlusion constraints at the ends are checked after the reconstruction (whose
    # refusals come first), by the same function
    endpoint_clearances(ends, cam.width, cam.height, (), visibility=req.visibility.enabled)
    budget.check("before the reconstruction")
    rec = _reconstruction(req, budget)
    budget.check("after the reconstruction")
    warnings = list(rec.warnings)
    method, refinement = "potential_field", None
    if np.max(np.abs(req.initial - req.desired)) <= COINCIDE_TOL_PX:
        # the camera is already at the goal: a zero-length plan of two equal samples; the
        # field's end-point check on the measured images (the field reads the reprojected
        # ones, equal to them within the accepted residual)
        endpoint_clearances(ends, cam.width, cam.height, req.occlusions, visibility=False)
        path = np.zeros((2, 6))
        feats = np.stack([req.desired, req.desired])
        rho = np.stack([np.asarray(rec.points)[:, 2]] * 2)
        iterations, escapes, rounded = 0, 0, 0
        margin = req.visibility.margin if req.visibility.enabled else 0.0
        influences = tuple(c.influence for c in req.occlusions)
        settings = None
    else:
        rounded = 0
        settings = field_settings(req, budget=budget)
        ups0 = upsilon_from_pose(rec.rotation, rec.translation)
        check_samples(
            min_samples(float(np.linalg.norm(ups0)), req.step),
            len(req.initial),
            f"the shortest path from the initial configuration (|Υ_i| = "
            f"{float(np.linalg.norm(ups0)):.3g}) at step {req.step:g}",
        )
        try:
            try:
                cp = plan_camera_path(cam, rec.points, ups0, settings)
            except PlanningFailed as exc:
                if not (exc.reason == "local_minimum" and settings.safety_px > SAFETY_PX):
                    raise
                # the noise's clearance left the field stuck: the base clearance (the closed
                # loop keeps the rest), said in a warning whatever comes next (the field
                # again, or the rescue, both with the base clearance)
                warnings.append(
                    f"no path keeps the clearance {settings.safety_px:.3g} px of noise_px = "
                    f"{req.noise_px:g} (the potential field: {exc.reason}); planned with "
                    f"the base clearance {SAFETY_PX:g} px"
                )
                settings = replace(settings, safety_px=SAFETY_PX)
                cp = plan_camera_path(cam, rec.points, ups0, settings)
        except PlanningFailed as exc:
            if not (req.rescue and exc.reason in STUCK):
                raise
            cp, refinement = _rescue(req, rec.points, ups0, settings, exc)
            method = "rescued"
        warnings += cp.warnings
        path, feats, rho = cp.path, cp.features.copy(), cp.rho
        if req.timing.law == "rest_to_rest" and method == "potential_field":
            budget.check("rounding the path's corners")
            round_path, moved, keep = round_corners(cam, rec.points, path, settings)
            rounded = int(moved.sum())
            if rounded:
                feats, rho = feats.copy(), rho.copy()
                feats[moved], rho[moved] = image_trajectories(cam, rec.points, round_path[moved])
                path, feats, rho = round_path[keep], feats[keep], rho[keep]
        iterations, escapes = cp.iterations, cp.escapes
        margin, influences = cp.margin, cp.influences
        # the plan starts and ends at the measured images; they differ from the projections
        # of the reconstruction by at most the residual (0 on exact data)
        feats[0], feats[-1] = req.initial, req.desired
        if req.refine and method == "potential_field":
            got = optimize_camera_path(cam, rec.points, path, settings)
            refinement = got.diagnostics("refine")
            if got.path is not None:
                r_feats, r_rho = image_trajectories(cam, rec.points, got.path)
                r_feats[0], r_feats[-1] = req.initial, req.desired
                try:
                    splines = _feasible_splines(req, rec.points, got.path, r_feats, r_rho, settings)
                    method = "refined"
                except PlanningFailed as exc:
                    if exc.reason != "spline_violation":
                        raise
                    refinement = {
                        **refinement,
                        "accepted": False,
                        "reason": "its splines break a constraint between samples",
                    }
            if method != "refined":
                warnings.append(f"refinement not used: {refinement['reason']}")
    if method != "refined":
        splines = _feasible_splines(req, rec.points, path, feats, rho, settings)
    path, feats, rho, law, check = splines
    diag = Diagnostics(
        iterations=iterations,
        planning_ms=(time.perf_counter() - t0) * 1e3,
        min_border_px=check.min_border,
        min_occlusion_px=check.min_occlusion,
        escapes=escapes,
        margin_px=margin,
        influence_px=tuple(influences),
        inserted_samples=check.inserted,
        refinement=refinement,
        timing=check.timing,
        rounded_samples=rounded,
    )
    return Plan(
        times=law.times,
        features=feats,
        rho=rho,
        camera_path=path,
        timing=law,
        reconstruction=rec,
        diagnostics=diag,
        method=method,
        warnings=tuple(warnings),
    )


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


def _rescue(
    req: PlanRequest,
    points: np.ndarray,
    ups0: np.ndarray,
    settings: FieldSettings,
    failure: PlanningFailed,
) -> tuple[CameraPath, dict[str, Any]]:
    """The camera path from the NLP started on the straight line, where the potential field
    failed (``failure``); re-raises ``failure`` (with the rescue's outcome) if it fails."""
    try:
        check_nlp_size(len(points), req.occlusions, "rescue")
    except TooExpensive as exc:
        raise PlanningFailed(
            f"{failure.message} -- the rescue NLP was not tried: {exc.message}", **failure.details
        ) from None
    straight = np.stack([ups0, np.zeros(6)])
    got = optimize_camera_path(req.camera, points, straight, settings, require_lower_cost=False)
    info = got.diagnostics("rescue")
    if got.path is None:
        raise PlanningFailed(
            f"{failure.message} -- and the rescue NLP failed too: {got.reason}",
            reason=failure.reason,
            rescue=info,
            **{k: v for k, v in failure.details.items() if k != "reason"},
        )
    feats, rho = image_trajectories(req.camera, points, got.path)
    fld = field_of(req.camera, points, ups0, settings)
    cp = CameraPath(
        path=got.path,
        features=feats,
        rho=rho,
        iterations=int(failure.details.get("iterations", 0)),
        escapes=int(failure.details.get("escapes", 0)),
        margin=float(fld.margins.min()) if settings.visibility else 0.0,
        influences=tuple(fld.influences),
        warnings=(
            *fld.warnings,
            f"the potential field failed ({failure.reason}); the path is the rescue NLP's",
        ),
    )
    return cp, info


# -- helpers --------------------------------------------------------------------------------
def _reconstruction(req: PlanRequest, budget: Budget = UNLIMITED) -> Reconstruction:
    """The scaled reconstruction (§3.1), rejected when it does not explain the images or when
    the ``plane`` marks are measured off one plane; the warnings of the plane and face
    checks (:mod:`.plane_check`) are added to its own."""
    try:
        rec = reconstruct(req.camera, req.initial, req.desired, req.plane)
        budget.check("after the scaled reconstruction, before the plane check")
    except ReconstructionFailed:
        _check_plane_is_coplanar(req, None, budget)
        raise
    except DegenerateConfiguration as exc:
        if exc.details.get("field") == "plane":  # >= 5 plane marks fit no homography
            _check_plane_is_coplanar(req, None, budget)
        raise
    if not rec.residual_px <= req.max_residual_px:  # also rejects a NaN residual
        _check_plane_is_coplanar(req, rec, budget)
        raise ReconstructionFailed(
            f"the two images are not consistent with a rigid motion of a static target: the "
            f"best scaled reconstruction leaves an RMS reprojection residual of "
            f"{rec.residual_px:.3g} px (max_residual_px = {req.max_residual_px:g}); check the "
            "mark correspondences",
            residual_px=float(rec.residual_px),
        )
    notes = _check_plane_is_coplanar(req, rec, budget) + _check_face_orientations(req)
    if notes:
        rec = replace(rec, warnings=(*rec.warnings, *notes))
    return rec


def _check_plane_is_coplanar(
    req: PlanRequest, rec: Reconstruction | None, budget: Budget = UNLIMITED
) -> list[str]:
    """Check, on every request, that the ``plane`` marks (>= 4) are coplanar.

    Four marks always fit a homography, so the homography route cannot see that they are not
    coplanar.  The distance of a plane mark to the plane of the others is measured with that
    mark off the plane (:func:`~.plane_check.plane_claim`): in units of d*, beyond
    ``COPLANAR_TOL`` it raises :class:`DegenerateConfiguration` (``field="plane"``) naming the
    mark, beyond ``PLANE_WARN_TOL`` it returns a warning -- when the images resolve it.
    ``rec``: the reconstruction with every plane mark on the plane, ``None`` when it failed.
    """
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


def _check_face_orientations(req: PlanRequest) -> list[str]:
    """Warnings for the occlusion polygons (opaque faces) whose image orientation differs
    between the initial and desired images (:func:`~.plane_check.face_orientation_warnings`)."""
    return face_orientation_warnings(req.initial, req.desired, req.occlusions)


@dataclass(frozen=True)
class _SplineCheck:
    bad: np.ndarray  # (N-1,) intervals whose spline may break a constraint
    min_border: float
    min_occlusion: tuple[float, ...]
    inserted: int = 0
    timing: dict[str, Any] | None = None


def _check_splines(
    req: PlanRequest, law: TimingLaw, feats: np.ndarray, budget: Budget = UNLIMITED
) -> _SplineCheck:
    """Which spline intervals may leave the image or break an occlusion constraint.

    Image limits: the Bernstein hull of each cubic piece must lie in the image (a proof);
    occlusions: the distance at ``OCCLUSION_CHECK_POINTS`` points per interval must be >= ζ.
    Also returns the smallest clearances over the samples and those points.  The intervals
    are checked in chunks (bounded memory, see :mod:`.cost_model`), the budget between them.
    """
    cam = req.camera
    t = law.times
    coef = law.features.c
    if not (np.all(np.isfinite(coef)) and np.all(np.isfinite(law.rho.c))):
        raise PlanningFailed(
            "the splines have non-finite coefficients (step or frame_period out of a usable range)",
            reason="numerical_error",
        )
    sub = np.linspace(0.0, 1.0, OCCLUSION_CHECK_POINTS + 1)[1:-1]
    bad = np.zeros(len(t) - 1, dtype=bool)
    if req.visibility.enabled:
        lo, hi = bernstein_bounds(law.features)
        bad |= (lo[:, 0::2] < 0.0).any(axis=1) | (hi[:, 0::2] > cam.width).any(axis=1)
        bad |= (lo[:, 1::2] < 0.0).any(axis=1) | (hi[:, 1::2] > cam.height).any(axis=1)
    min_border = float(border_clearances(feats, cam.width, cam.height).min())
    geo = OcclusionGeometry(req.occlusions) if req.occlusions else None
    zeta = np.array([c.min_distance for c in req.occlusions])
    min_occ = geo.distances(feats).min(axis=0) if geo is not None else np.zeros(0)
    n = feats.shape[1]
    # temporaries per interval: the m check points' pixels and clearances, and the
    # polygon-edge arrays of the distances (about 12 float64 of 2 per edge and point)
    per_interval = len(sub) * 8 * (10 * n + 24 * (len(geo.pt) if geo is not None else 0))
    rows = chunk_rows(per_interval)
    for a in range(0, len(t) - 1, rows):
        budget.check("checking the splines")
        b = min(a + rows, len(t) - 1)
        tt = t[a:b, None] + sub[None, :] * np.diff(t[a : b + 1])[:, None]  # (k, m)
        dense = law.features(tt.ravel()).reshape(tt.shape + feats.shape[1:])
        min_border = min(min_border, float(border_clearances(dense, cam.width, cam.height).min()))
        if geo is not None:
            d = geo.distances(dense)  # (k, m, K)
            bad[a:b] |= (d < zeta).any(axis=(1, 2))
            min_occ = np.minimum(min_occ, d.min(axis=(0, 1)))
    return _SplineCheck(bad, min_border, tuple(float(v) for v in min_occ))


def _feasible_splines(
    req: PlanRequest,
    points: np.ndarray,
    path: np.ndarray,
    feats: np.ndarray,
    rho: np.ndarray,
    settings: FieldSettings | None,
):
    """Fit the timing law; where a spline interval may break a constraint, insert the exact
    sample of the midpoint configuration (a point of the same piecewise-linear camera path;
    with the constant-speed law the times of the other samples do not change, the
    rest-to-rest law re-times the whole path) and fit again, checking every interval, at most
    ``MAX_SPLINE_REFINEMENTS`` times.  Inserted samples pass the same test as the samples of
    the potential field (:func:`feasible_configurations`)."""
    inserted = 0
    budget = UNLIMITED if settings is None else settings.budget
    rest = req.timing.law == "rest_to_rest"
    boundary = "clamped" if rest else req.boundary
    for refinement in range(MAX_SPLINE_REFINEMENTS + 1):
        budget.check("fitting the splines")
        if settings is None:  # the zero-length plan
            times = np.array([0.0, req.frame_period])
        elif rest:
            times = _rest_to_rest_times(req, path, feats)
        else:
            times = sample_times(path, req.step, req.frame_period)
        law = timing_law(times, feats, rho, boundary, path=path if rest else None)
        check = _check_splines(req, law, feats, budget)
        if not check.bad.any():
            timing = {"law": req.timing.law, "boundary": boundary, "stretch": 1.0}
            if rest:
                limits = timing_limits(req)
                timing["limits"] = limits.to_dict()
                if settings is not None:
                    budget.check("measuring the timing law's rates")
                    peaks = peak_rates(law, limits.d_star)
                    k = limit_ratio(peaks, limits)
                    if k > 1.0:
                        # interpolation overshot a limit: slow the whole law down; the
                        # interpolation is invariant under time scaling (same curve,
                        # zero end velocities), so the constraints checked above still hold
                        k *= 1.0 + 1e-9
                        law, peaks = stretched(law, k), stretched_peaks(peaks, k)
                        timing["stretch"] = k
                    timing["peaks"] = peaks
            return (
                path,
                feats,
                rho,
                law,
                _SplineCheck(check.bad, check.min_border, check.min_occlusion, inserted, timing),
            )
        if settings is None or refinement == MAX_SPLINE_REFINEMENTS:
            break
        idx = np.flatnonzero(check.bad)
        check_samples(
            len(path) + len(idx),
            len(req.initial),
            "the path with the samples inserted to keep the splines feasible",
        )
        mids = 0.5 * (path[idx] + path[idx + 1])
        if not feasible_configurations(req.camera, points, path[0], settings, mids).all():
            break
        mf, mr = image_trajectories(req.camera, points, mids)
        path = np.insert(path, idx + 1, mids, axis=0)
        feats = np.insert(feats, idx + 1, mf, axis=0)
        rho = np.insert(rho, idx + 1, mr, axis=0)
        inserted += len(idx)
    raise PlanningFailed(
        "the interpolating spline leaves the image or breaks an occlusion constraint between "
        "samples and inserting samples did not repair it; try a smaller step",
        reason="spline_violation",
    )


def _rest_to_rest_times(req: PlanRequest, path: np.ndarray, feats: np.ndarray) -> np.ndarray:
    """The sample times of the rest-to-rest law (:func:`~.timing_law.rest_to_rest_times`),
    as a planning error when the path cannot be timed."""
    try:
        return rest_to_rest_times(path, feats, timing_limits(req))
    except ValueError as exc:
        raise PlanningFailed(
            f"the rest-to-rest timing law failed: {exc}", reason="numerical_error"
        ) from None
