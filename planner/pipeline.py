"""The planner's entry point: ``plan(request) -> Plan`` and the JSON contract (§3 of issue 2).

Pipeline (one way): scaled Euclidean reconstruction (§3.1) -> camera path from the modified
potential field (§2, §3.4-3.5) -> image trajectories and depth ratios (§3.3) -> C2 timing
law (§4).  Request and response are frozen value objects; ``PlanRequest.from_dict`` and
``Plan.to_dict`` are the JSON form that the HTTP service serves unchanged.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .barriers import OcclusionConstraint, border_clearances, occlusion_distances
from .camera import Camera
from .errors import (
    DegenerateConfiguration,
    InvalidInput,
    PlanningFailed,
    ReconstructionFailed,
    finite_number,
)
from .image_trajectories import image_trajectories
from .parameterization import upsilon_from_pose
from .path_refinement import optimise_camera_path
from .potential_field import (
    CameraPath,
    FieldSettings,
    _field_of,
    feasible_configurations,
    plan_camera_path,
)
from .scaled_reconstruction import Reconstruction, reconstruct
from .timing_law import BOUNDARIES, TimingLaw, bernstein_bounds, sample_times, timing_law

#: Defaults of the request (documented in docs/api.md).
DEFAULTS: dict[str, Any] = {
    "visibility": {"enabled": True, "margin": 40.0, "weight": 1.0},
    "occlusion": {"influence": 20.0, "weight": 1.0},
    "step": 0.01,
    "frame_period": 0.04,
    "boundary": "natural",
    "max_iterations": 20000,
    "seed": 0,
    "max_residual_px": 1.0,
    "refine": False,
    "rescue": True,
}
MAX_MARKS = 256
MAX_ITERATIONS = 100_000
#: Points per spline interval at which the occlusion constraints are verified.
OCCLUSION_CHECK_POINTS = 16
#: Rounds of sample insertion allowed to repair a spline that may break a constraint.
MAX_SPLINE_REFINEMENTS = 6
#: A mark closer than this (pixels) to an image limit at an end lies on it (V1 infinite).
ON_LIMIT_PX = 1e-6
#: Images closer than this (pixels, every mark) are the same image: a zero-length plan.
COINCIDE_PX = 1e-9
#: Distance (relative to d*) beyond which a 'plane' mark is off the plane of the others.
COPLANAR_TOL = 0.01
#: Accepted ranges of the numeric request fields (beyond them floats lose the plan).
STEP_RANGE = (1e-4, 0.25)
FRAME_PERIOD_RANGE = (1e-4, 10.0)


@dataclass(frozen=True)
class Visibility:
    """V1 settings: ``enabled``; ``margin`` α (pixels); ``weight`` γ (dimensionless)."""

    enabled: bool = DEFAULTS["visibility"]["enabled"]
    margin: float = DEFAULTS["visibility"]["margin"]
    weight: float = DEFAULTS["visibility"]["weight"]


@dataclass(frozen=True, eq=False)
class PlanRequest:
    """A planning request.

    camera: intrinsics; initial, desired: (n, 2) pixels of the same n marks;
    plane: indices of the marks on the reference plane Π (>= 4: homography; 3: general
    target with that plane; None: general target, triple chosen by the planner);
    visibility: V1 settings; occlusions: V2 constraints; step: ε (Υ units);
    frame_period: T (seconds per full step); boundary: "natural" | "clamped";
    max_iterations: bound on potential-field steps; seed: of the escape's random component;
    max_residual_px: largest RMS reprojection residual (pixels) of the reconstruction that is
    accepted as a rigid motion (above: ``reconstruction_failed``).
    Validated on construction; the pixel arrays are stored as read-only copies.
    """

    camera: Camera
    initial: np.ndarray
    desired: np.ndarray
    plane: tuple[int, ...] | None = None
    visibility: Visibility = field(default_factory=Visibility)
    occlusions: tuple[OcclusionConstraint, ...] = ()
    step: float = DEFAULTS["step"]
    frame_period: float = DEFAULTS["frame_period"]
    boundary: str = DEFAULTS["boundary"]
    max_iterations: int = DEFAULTS["max_iterations"]
    seed: int = DEFAULTS["seed"]
    max_residual_px: float = DEFAULTS["max_residual_px"]
    refine: bool = DEFAULTS["refine"]
    rescue: bool = DEFAULTS["rescue"]

    def __post_init__(self) -> None:
        _validate(self)

    @classmethod
    def from_dict(cls, data: Any) -> PlanRequest:
        """Parse and validate the JSON request; raises :class:`InvalidInput` naming the field."""
        if not isinstance(data, dict):
            raise InvalidInput("the request must be a JSON object", field="")
        known = {"camera", "initial", "desired", "plane", "visibility", "occlusions", "step",
                 "frame_period", "boundary", "max_iterations", "seed", "max_residual_px",
                 "refine", "rescue"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InvalidInput(f"unknown request fields {unknown}", field=unknown[0])
        for key in ("camera", "initial", "desired"):
            if key not in data:
                raise InvalidInput(f"the request needs '{key}'", field=key)
        camera = Camera.from_dict(data["camera"])
        initial = _pixels(data["initial"], "initial")
        desired = _pixels(data["desired"], "desired")
        plane = data.get("plane")
        if plane is not None:
            plane = tuple(_index(i, f"plane[{k}]") for k, i in enumerate(_list(plane, "plane")))
        vis = data.get("visibility", {})
        if not isinstance(vis, dict):
            raise InvalidInput("visibility must be an object", field="visibility")
        bad = sorted(set(vis) - {"enabled", "margin", "weight"})
        if bad:
            raise InvalidInput(f"unknown visibility fields {bad}", field="visibility")
        d_vis = DEFAULTS["visibility"]
        enabled = vis.get("enabled", d_vis["enabled"])
        if not isinstance(enabled, bool):
            raise InvalidInput("visibility.enabled must be true or false",
                               field="visibility.enabled")
        visibility = Visibility(
            enabled=enabled,
            margin=_number(vis.get("margin", d_vis["margin"]), "visibility.margin"),
            weight=_number(vis.get("weight", d_vis["weight"]), "visibility.weight"))
        occlusions = []
        for k, o in enumerate(_list(data.get("occlusions", []), "occlusions")):
            name = f"occlusions[{k}]"
            if not isinstance(o, dict):
                raise InvalidInput(f"{name} must be an object", field=name)
            bad = sorted(set(o) - {"point", "polygon", "min_distance", "influence", "weight"})
            if bad:
                raise InvalidInput(f"unknown {name} fields {bad}", field=name)
            for req in ("point", "polygon", "min_distance"):
                if req not in o:
                    raise InvalidInput(f"{name} needs '{req}'", field=f"{name}.{req}")
            d_occ = DEFAULTS["occlusion"]
            occlusions.append(OcclusionConstraint(
                point=_index(o["point"], f"{name}.point"),
                polygon=tuple(_index(i, f"{name}.polygon[{j}]")
                              for j, i in enumerate(_list(o["polygon"], f"{name}.polygon"))),
                min_distance=_number(o["min_distance"], f"{name}.min_distance"),
                influence=_number(o.get("influence", d_occ["influence"]), f"{name}.influence"),
                weight=_number(o.get("weight", d_occ["weight"]), f"{name}.weight")))
        max_it = data.get("max_iterations", DEFAULTS["max_iterations"])
        seed = data.get("seed", DEFAULTS["seed"])
        for key, val in (("max_iterations", max_it), ("seed", seed)):
            if isinstance(val, bool) or not isinstance(val, int):
                raise InvalidInput(f"{key} must be an integer, got {val!r}", field=key)
        boundary = data.get("boundary", DEFAULTS["boundary"])
        flags = {}
        for key in ("refine", "rescue"):
            flags[key] = data.get(key, DEFAULTS[key])
            if not isinstance(flags[key], bool):
                raise InvalidInput(f"{key} must be true or false, got {flags[key]!r}", field=key)
        return cls(camera=camera, initial=initial, desired=desired, plane=plane,
                   visibility=visibility, occlusions=tuple(occlusions),
                   step=_number(data.get("step", DEFAULTS["step"]), "step"),
                   frame_period=_number(data.get("frame_period", DEFAULTS["frame_period"]),
                                        "frame_period"),
                   boundary=boundary, max_iterations=max_it, seed=seed,
                   max_residual_px=_number(data.get("max_residual_px",
                                                    DEFAULTS["max_residual_px"]),
                                           "max_residual_px"), **flags)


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


@dataclass(frozen=True, eq=False)
class Plan:
    """A feasible plan.

    times: (N,) s; features: (N, n, 2) pixels; rho: (N, n) ``Z/d*``; camera_path: (N, 6)
    ``Υ_k = [t_k/d*, (uθ)_k]`` of the planned frame in ``F*``; timing: the C2 splines;
    reconstruction: the scaled Euclidean reconstruction; diagnostics; method; warnings.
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

    def to_dict(self, arrays: bool = False) -> dict[str, Any]:
        """The JSON response of the contract.

        arrays: leave the numeric arrays as (C-contiguous float64) numpy arrays instead of
        lists -- for serialisers that write numpy directly (the service uses orjson).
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
            },
            "warnings": list(self.warnings),
        }


def plan(request: PlanRequest | dict[str, Any], *, timeout: float | None = None) -> Plan:
    """Plan image trajectories from ``request.initial`` to ``request.desired``.

    Accepts a :class:`PlanRequest` or its JSON form.  Returns a :class:`Plan` whose every
    sample keeps every constraint, and whose splines provably stay in the image (Bernstein
    hull of every cubic piece) and keep every occlusion constraint at
    ``OCCLUSION_CHECK_POINTS`` points per interval -- samples are inserted where needed.
    Raises a :class:`~vsplan.planner.errors.PlanningError` subclass otherwise; with
    ``timeout`` (seconds), :class:`PlanningFailed` with reason ``timeout`` once the potential
    field has run that long (the computation stops itself).
    """
    t0 = time.perf_counter()
    req = request if isinstance(request, PlanRequest) else PlanRequest.from_dict(request)
    cam = req.camera
    if req.visibility.enabled:
        clear = border_clearances(np.stack([req.initial, req.desired]), cam.width, cam.height)
        if float(clear.min()) < ON_LIMIT_PX:
            e, j, _ = np.unravel_index(int(np.argmin(clear)), clear.shape)
            raise PlanningFailed(
                f"mark {j} lies on the image limit (within {ON_LIMIT_PX:g} px) in the "
                f"{('initial', 'desired')[e]} image, where the visibility barrier is infinite",
                reason="infeasible_endpoint")
    rec = _reconstruction(req)
    warnings = list(rec.warnings)
    method, refinement = "potential_field", None
    if np.max(np.abs(req.initial - req.desired)) <= COINCIDE_PX:
        # the camera is already at the goal: a zero-length plan of two equal samples
        for c, d in zip(req.occlusions, occlusion_distances(req.desired, req.occlusions),
                        strict=True):
            if d < c.min_distance:
                raise PlanningFailed(f"mark {c.point} is {d:.3g} px from polygon "
                                     f"{list(c.polygon)} at the goal, less than min_distance="
                                     f"{c.min_distance:g} px", reason="infeasible_endpoint")
        path = np.zeros((2, 6))
        feats = np.stack([req.desired, req.desired])
        rho = np.stack([np.asarray(rec.points)[:, 2]] * 2)
        iterations, escapes = 0, 0
        margin = req.visibility.margin if req.visibility.enabled else 0.0
        influences = tuple(c.influence for c in req.occlusions)
        settings = None
    else:
        settings = field_settings(req, deadline=None if timeout is None else t0 + timeout)
        ups0 = upsilon_from_pose(rec.rotation, rec.translation)
        try:
            cp = plan_camera_path(cam, rec.points, ups0, settings)
        except PlanningFailed as exc:
            if not (req.rescue and exc.reason in ("local_minimum", "max_iterations")):
                raise
            cp, refinement = _rescue(req, rec.points, ups0, settings, exc)
            method = "rescued"
        warnings += cp.warnings
        path, feats, rho = cp.path, cp.features.copy(), cp.rho
        iterations, escapes = cp.iterations, cp.escapes
        margin, influences = cp.margin, cp.influences
        # the plan starts and ends at the measured images; they differ from the projections
        # of the reconstruction by at most the residual (0 on exact data)
        feats[0], feats[-1] = req.initial, req.desired
        if req.refine and method == "potential_field":
            got = optimise_camera_path(cam, rec.points, path, settings)
            refinement = got.diagnostics("refine")
            if got.path is not None:
                r_feats, r_rho = image_trajectories(cam, rec.points, got.path)
                r_feats[0], r_feats[-1] = req.initial, req.desired
                try:
                    splines = _feasible_splines(req, rec.points, got.path, r_feats, r_rho,
                                                settings)
                    method = "refined"
                except PlanningFailed as exc:
                    if exc.reason != "spline_violation":
                        raise
                    refinement = {**refinement, "accepted": False,
                                  "reason": "its splines break a constraint between samples"}
            if method != "refined":
                warnings.append(f"refinement not used: {refinement['reason']}")
    if method != "refined":
        splines = _feasible_splines(req, rec.points, path, feats, rho, settings)
    path, feats, rho, law, check = splines
    diag = Diagnostics(iterations=iterations,
                       planning_ms=(time.perf_counter() - t0) * 1e3,
                       min_border_px=check.min_border, min_occlusion_px=check.min_occlusion,
                       escapes=escapes, margin_px=margin, influence_px=tuple(influences),
                       inserted_samples=check.inserted, refinement=refinement)
    return Plan(times=law.times, features=feats, rho=rho, camera_path=path, timing=law,
                reconstruction=rec, diagnostics=diag, method=method,
                warnings=tuple(warnings))


def field_settings(req: PlanRequest, deadline: float | None = None) -> FieldSettings:
    """The potential field's settings of a request (``deadline``: a
    ``time.perf_counter()`` value, for the time budget)."""
    return FieldSettings(step=req.step, max_iterations=req.max_iterations,
                         visibility=req.visibility.enabled, margin=req.visibility.margin,
                         visibility_weight=req.visibility.weight, occlusions=req.occlusions,
                         seed=req.seed, deadline=deadline)


def _rescue(req: PlanRequest, points: np.ndarray, ups0: np.ndarray, settings: FieldSettings,
            failure: PlanningFailed) -> tuple[CameraPath, dict[str, Any]]:
    """The camera path from the NLP started on the straight line, where the potential field
    failed (``failure``); re-raises ``failure`` (with the rescue's outcome) if it fails."""
    straight = np.stack([ups0, np.zeros(6)])
    got = optimise_camera_path(req.camera, points, straight, settings,
                               require_lower_cost=False)
    info = got.diagnostics("rescue")
    if got.path is None:
        raise PlanningFailed(f"{failure.message} -- and the rescue NLP failed too: {got.reason}",
                             reason=failure.reason, rescue=info,
                             **{k: v for k, v in failure.details.items() if k != "reason"})
    feats, rho = image_trajectories(req.camera, points, got.path)
    fld = _field_of(req.camera, points, ups0, settings)
    cp = CameraPath(path=got.path, features=feats, rho=rho,
                    iterations=int(failure.details.get("iterations", 0)),
                    escapes=int(failure.details.get("escapes", 0)),
                    margin=float(fld.margins.min()) if settings.visibility else 0.0,
                    influences=tuple(fld.influences),
                    warnings=(*fld.warnings, f"the potential field failed ({failure.reason}); "
                              "the path is the rescue NLP's"))
    return cp, info


# -- helpers --------------------------------------------------------------------------------
def _reconstruction(req: PlanRequest) -> Reconstruction:
    """The scaled reconstruction (§3.1), rejected when it does not explain the images."""
    try:
        rec = reconstruct(req.camera, req.initial, req.desired, req.plane)
    except ReconstructionFailed:
        _check_plane_is_coplanar(req)
        raise
    if not rec.residual_px <= req.max_residual_px:  # also rejects a NaN residual
        _check_plane_is_coplanar(req)
        raise ReconstructionFailed(
            f"the two images are not consistent with a rigid motion of a static target: the "
            f"best scaled reconstruction leaves an RMS reprojection residual of "
            f"{rec.residual_px:.3g} px (max_residual_px = {req.max_residual_px:g}); check the "
            "mark correspondences", residual_px=float(rec.residual_px))
    return rec


def _check_plane_is_coplanar(req: PlanRequest) -> None:
    """Explain a failed homography route by non-coplanar ``plane`` marks, if that is the cause.

    Four marks always fit a homography, so the homography route cannot see that they are not
    coplanar.  With n >= 8 marks the general route (plane through the first three) measures
    the distance of the other plane marks to that plane; beyond ``COPLANAR_TOL`` x d* this
    raises :class:`DegenerateConfiguration` naming the mark.
    """
    plane = req.plane
    if plane is None or len(plane) < 4 or len(req.initial) < 8:
        return
    try:
        rec3 = reconstruct(req.camera, req.initial, req.desired, plane[:3])
    except (DegenerateConfiguration, ReconstructionFailed):
        return
    if rec3.residual_px > req.max_residual_px:
        return
    others = list(plane[3:])
    off = rec3.parallax[others] * rec3.points[others, 2]       # d_j / d*  (κ_j Z*_j / d*)
    k = int(np.argmax(np.abs(off)))
    if abs(off[k]) > COPLANAR_TOL:
        raise DegenerateConfiguration(
            f"the marks given as the plane {list(plane)} are not coplanar: mark {others[k]} "
            f"lies {100 * abs(off[k]):.1f} % of the plane's distance d* away from the plane "
            f"through marks {list(plane[:3])} (tolerance {100 * COPLANAR_TOL:g} %)",
            field="plane")


@dataclass(frozen=True)
class _SplineCheck:
    bad: np.ndarray              # (N-1,) intervals whose spline may break a constraint
    min_border: float
    min_occlusion: tuple[float, ...]
    inserted: int = 0


def _check_splines(req: PlanRequest, law: TimingLaw, feats: np.ndarray) -> _SplineCheck:
    """Which spline intervals may leave the image or break an occlusion constraint.

    Image limits: the Bernstein hull of each cubic piece must lie in the image (a proof);
    occlusions: the distance at ``OCCLUSION_CHECK_POINTS`` points per interval must be >= ζ.
    Also returns the smallest clearances over the samples and those points.
    """
    cam = req.camera
    t = law.times
    coef = law.features.c
    if not (np.all(np.isfinite(coef)) and np.all(np.isfinite(law.rho.c))):
        raise PlanningFailed("the splines have non-finite coefficients (step or frame_period "
                             "out of a usable range)", reason="numerical_error")
    sub = np.linspace(0.0, 1.0, OCCLUSION_CHECK_POINTS + 1)[1:-1]
    tt = t[:-1, None] + sub[None, :] * np.diff(t)[:, None]          # (N-1, m)
    dense = law.features(tt.ravel()).reshape(tt.shape + feats.shape[1:])
    bad = np.zeros(len(t) - 1, dtype=bool)
    if req.visibility.enabled:
        lo, hi = bernstein_bounds(law.features)
        bad |= (lo[:, 0::2] < 0.0).any(axis=1) | (hi[:, 0::2] > cam.width).any(axis=1)
        bad |= (lo[:, 1::2] < 0.0).any(axis=1) | (hi[:, 1::2] > cam.height).any(axis=1)
    min_border = min(float(border_clearances(feats, cam.width, cam.height).min()),
                     float(border_clearances(dense, cam.width, cam.height).min()))
    min_occ: tuple[float, ...] = ()
    if req.occlusions:
        zeta = np.array([c.min_distance for c in req.occlusions])
        d = occlusion_distances(dense, req.occlusions)               # (N-1, m, K)
        bad |= (d < zeta).any(axis=(1, 2))
        ds = occlusion_distances(feats, req.occlusions)              # (N, K)
        min_occ = tuple(float(v) for v in np.minimum(d.min(axis=(0, 1)), ds.min(axis=0)))
    return _SplineCheck(bad, min_border, min_occ)


def _feasible_splines(req: PlanRequest, points: np.ndarray, path: np.ndarray,
                      feats: np.ndarray, rho: np.ndarray, settings: FieldSettings | None):
    """Fit the timing law; where a spline interval may break a constraint, insert the exact
    sample of the midpoint configuration (a point of the same piecewise-linear camera path,
    so the times of the other samples do not change) and fit again, at most
    ``MAX_SPLINE_REFINEMENTS`` times.  Inserted samples pass the same test as the samples of
    the potential field (:func:`feasible_configurations`)."""
    inserted = 0
    for refinement in range(MAX_SPLINE_REFINEMENTS + 1):
        if settings is None:  # the zero-length plan
            times = np.array([0.0, req.frame_period])
        else:
            times = sample_times(path, req.step, req.frame_period)
        law = timing_law(times, feats, rho, req.boundary)
        check = _check_splines(req, law, feats)
        if not check.bad.any():
            return path, feats, rho, law, _SplineCheck(check.bad, check.min_border,
                                                       check.min_occlusion, inserted)
        if settings is None or refinement == MAX_SPLINE_REFINEMENTS:
            break
        idx = np.flatnonzero(check.bad)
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
        reason="spline_violation")


def _list(value: Any, name: str) -> list[Any]:
    if not isinstance(value, list | tuple):
        raise InvalidInput(f"{name} must be a list", field=name)
    return list(value)


def _number(value: Any, name: str) -> float:
    return finite_number(value, name)


def _index(value: Any, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise InvalidInput(f"{name} must be an integer index, got {value!r}", field=name)
    return value


def _pixels(value: Any, name: str) -> np.ndarray:
    rows = _list(value, name)
    out = np.empty((len(rows), 2))
    for j, r in enumerate(rows):
        if not isinstance(r, list | tuple) or len(r) != 2:
            raise InvalidInput(f"{name}[{j}] must be a pair [u, v] of pixels", field=f"{name}[{j}]")
        out[j] = [_number(r[0], f"{name}[{j}][0]"), _number(r[1], f"{name}[{j}][1]")]
    return out


def _validate(req: PlanRequest) -> None:
    """Domain checks of a request (types are assumed, values are not)."""
    cam = req.camera
    for name in ("initial", "desired"):
        p = np.asarray(getattr(req, name), dtype=float)
        if p.ndim != 2 or p.shape[1] != 2:
            raise InvalidInput(f"{name} must be an (n, 2) array of pixels", field=name)
        if not np.all(np.isfinite(p)):
            raise InvalidInput(f"{name} has non-finite pixels", field=name)
        outside = np.flatnonzero(border_clearances(p, cam.width, cam.height).min(axis=1) < 0)
        if outside.size:
            j = int(outside[0])
            raise InvalidInput(f"{name}[{j}] = {p[j].tolist()} lies outside the "
                               f"{cam.width:g}x{cam.height:g} image", field=f"{name}[{j}]")
        p = p.copy()
        p.flags.writeable = False
        object.__setattr__(req, name, p)
    n = len(req.initial)
    if len(req.desired) != n:
        raise InvalidInput(f"initial has {n} marks but desired has {len(req.desired)}",
                           field="desired")
    if n > MAX_MARKS:
        raise InvalidInput(f"at most {MAX_MARKS} marks are accepted, got {n}", field="initial")
    if req.plane is not None:
        _check_indices(req.plane, n, "plane")
    v = req.visibility
    if v.enabled:  # margin and weight matter only when V1 acts
        if v.margin <= 0 or v.weight <= 0:
            raise InvalidInput("visibility.margin and visibility.weight must be positive",
                               field="visibility.margin" if v.margin <= 0
                               else "visibility.weight")
        if 2 * v.margin >= min(cam.width, cam.height):
            raise InvalidInput(f"visibility.margin={v.margin} leaves no acceptable image region",
                               field="visibility.margin")
    for k, c in enumerate(req.occlusions):
        name = f"occlusions[{k}]"
        _check_indices((c.point,), n, f"{name}.point")
        _check_indices(c.polygon, n, f"{name}.polygon")
        if len(c.polygon) < 3:
            raise InvalidInput(f"{name}.polygon needs at least 3 marks", field=f"{name}.polygon")
        if c.point in c.polygon:
            raise InvalidInput(f"{name}.point {c.point} is a vertex of its own polygon",
                               field=f"{name}.point")
        if c.min_distance < 0:
            raise InvalidInput(f"{name}.min_distance must be >= 0", field=f"{name}.min_distance")
        for attr in ("influence", "weight"):
            if not getattr(c, attr) > 0:
                raise InvalidInput(f"{name}.{attr} must be positive", field=f"{name}.{attr}")
    for name in ("refine", "rescue"):
        if not isinstance(getattr(req, name), bool):
            raise InvalidInput(f"{name} must be true or false", field=name)
    for name, (lo, hi) in (("step", STEP_RANGE), ("frame_period", FRAME_PERIOD_RANGE)):
        value = getattr(req, name)
        if not lo <= value <= hi:
            raise InvalidInput(f"{name} must be in [{lo:g}, {hi:g}], got {value}", field=name)
    if not 0 <= req.seed < 2**63:
        raise InvalidInput(f"seed must be in [0, 2**63), got {req.seed}", field="seed")
    if not req.max_residual_px > 0:
        raise InvalidInput("max_residual_px must be positive", field="max_residual_px")
    if req.boundary not in BOUNDARIES:
        raise InvalidInput(f"boundary must be one of {list(BOUNDARIES)}, got {req.boundary!r}",
                           field="boundary")
    if not 1 <= req.max_iterations <= MAX_ITERATIONS:
        raise InvalidInput(f"max_iterations must be in [1, {MAX_ITERATIONS}]",
                           field="max_iterations")


def _check_indices(idx: Sequence[int], n: int, name: str) -> None:
    for i in idx:
        if not 0 <= i < n:
            raise InvalidInput(f"{name} has index {i}, out of range for {n} marks", field=name)
    if len(set(idx)) != len(idx):
        raise InvalidInput(f"{name} repeats an index", field=name)
