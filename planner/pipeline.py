"""The planner's entry point: ``plan(request) -> Plan`` and the JSON contract (§3 of issue 2).

Pipeline (one way): scaled Euclidean reconstruction (§3.1) -> camera path from the modified
potential field (§2, §3.4-3.5) -> image trajectories and depth ratios (§3.3) -> C2 timing
law (§4).  Request and response are frozen value objects; ``PlanRequest.from_dict`` and
``Plan.to_dict`` are the JSON form that the HTTP service serves unchanged.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .barriers import OcclusionConstraint, border_clearances, occlusion_distances
from .camera import Camera
from .errors import InvalidInput, PlanningFailed
from .potential_field import FieldSettings, plan_camera_path
from .scaled_reconstruction import Reconstruction, reconstruct
from .timing_law import BOUNDARIES, TimingLaw, timing_law

#: Defaults of the request (documented in docs/api.md).
DEFAULTS: dict[str, Any] = {
    "visibility": {"enabled": True, "margin": 40.0, "weight": 1.0},
    "occlusion": {"influence": 20.0, "weight": 1.0},
    "step": 0.01,
    "frame_period": 0.04,
    "boundary": "natural",
    "max_iterations": 20000,
    "seed": 0,
}
MAX_MARKS = 256
MAX_ITERATIONS = 100_000
#: Sub-samples per spline interval at which the returned splines are verified.
SPLINE_CHECK_FACTOR = 8


@dataclass(frozen=True)
class Visibility:
    """V1 settings: ``enabled``; ``margin`` α (pixels); ``weight`` γ (dimensionless)."""

    enabled: bool = True
    margin: float = 40.0
    weight: float = 1.0


@dataclass(frozen=True)
class PlanRequest:
    """A planning request.

    camera: intrinsics; initial, desired: (n, 2) pixels of the same n marks;
    plane: indices of the marks on the reference plane Π (>= 4: homography; 3: general
    target with that plane; None: general target, triple chosen by the planner);
    visibility: V1 settings; occlusions: V2 constraints; step: ε (Υ units);
    frame_period: T (seconds per full step); boundary: "natural" | "clamped";
    max_iterations: bound on potential-field steps; seed: of the escape's random component.
    """

    camera: Camera
    initial: np.ndarray
    desired: np.ndarray
    plane: tuple[int, ...] | None = None
    visibility: Visibility = field(default_factory=Visibility)
    occlusions: tuple[OcclusionConstraint, ...] = ()
    step: float = 0.01
    frame_period: float = 0.04
    boundary: str = "natural"
    max_iterations: int = 20000
    seed: int = 0

    def __post_init__(self) -> None:
        _validate(self)

    @classmethod
    def from_dict(cls, data: Any) -> PlanRequest:
        """Parse and validate the JSON request; raises :class:`InvalidInput` naming the field."""
        if not isinstance(data, dict):
            raise InvalidInput("the request must be a JSON object", field="")
        known = {"camera", "initial", "desired", "plane", "visibility", "occlusions", "step",
                 "frame_period", "boundary", "max_iterations", "seed"}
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
        return cls(camera=camera, initial=initial, desired=desired, plane=plane,
                   visibility=visibility, occlusions=tuple(occlusions),
                   step=_number(data.get("step", DEFAULTS["step"]), "step"),
                   frame_period=_number(data.get("frame_period", DEFAULTS["frame_period"]),
                                        "frame_period"),
                   boundary=boundary, max_iterations=max_it, seed=seed)


@dataclass(frozen=True)
class Diagnostics:
    """iterations: potential-field steps; planning_ms: wall time; min_border_px: smallest
    distance of any mark to the image limits over the path (samples and spline);
    min_occlusion_px: per occlusion, the smallest signed distance over the path; escapes:
    local-minimum escapes made; margin_px, influence_px: the α and l actually used."""

    iterations: int
    planning_ms: float
    min_border_px: float
    min_occlusion_px: tuple[float, ...]
    escapes: int
    margin_px: float
    influence_px: tuple[float, ...]


@dataclass(frozen=True)
class Plan:
    """A feasible plan.

    times: (N,) s; features: (N, n, 2) pixels; rho: (N, n) ``Z/d*``; camera_path: (N, 6)
    ``Υ_k = [t_k/d*, (uθ)_k]`` of the planned frame in ``F*``; timing: the C2 splines;
    reconstruction: the scaled Euclidean reconstruction; diagnostics; method.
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

    def to_dict(self) -> dict[str, Any]:
        """The JSON response of the contract."""
        rec = self.reconstruction
        d = self.diagnostics
        return {
            "status": "ok",
            "method": self.method,
            "times": self.times.tolist(),
            "features": self.features.tolist(),
            "rho": self.rho.tolist(),
            "camera_path": self.camera_path.tolist(),
            "spline": {
                "breaks": self.timing.features.x.tolist(),
                "features_coefficients": self.timing.features.c.tolist(),
                "rho_coefficients": self.timing.rho.c.tolist(),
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
            },
            "warnings": list(self.warnings),
        }


def plan(request: PlanRequest | dict[str, Any]) -> Plan:
    """Plan image trajectories from ``request.initial`` to ``request.desired``.

    Accepts a :class:`PlanRequest` or its JSON form.  Returns a :class:`Plan` whose every
    sample and spline (checked at ``SPLINE_CHECK_FACTOR`` points per interval) keeps every
    mark in the image and every occlusion constraint.  Raises a
    :class:`~vsplan.planner.errors.PlanningError` subclass otherwise.
    """
    t0 = time.perf_counter()
    req = request if isinstance(request, PlanRequest) else PlanRequest.from_dict(request)
    cam = req.camera
    rec = reconstruct(cam, req.initial, req.desired, req.plane)
    warnings = list(rec.warnings)
    if np.max(np.abs(req.initial - req.desired)) <= 1e-9:
        # the camera is already at the goal: a zero-length plan of two equal samples
        path = np.zeros((2, 6))
        feats = np.stack([req.desired, req.desired])
        rho = np.stack([_goal_rho(rec)] * 2)
        iterations, escapes = 0, 0
        margin = req.visibility.margin if req.visibility.enabled else 0.0
        influences = tuple(c.influence for c in req.occlusions)
        times = np.array([0.0, req.frame_period])
        for c, d in zip(req.occlusions, occlusion_distances(req.desired, req.occlusions),
                        strict=True):
            if d < c.min_distance:
                raise PlanningFailed(f"mark {c.point} is within min_distance of polygon "
                                     f"{list(c.polygon)} at the goal",
                                     reason="infeasible_endpoint")
    else:
        settings = FieldSettings(step=req.step, max_iterations=req.max_iterations,
                                 visibility=req.visibility.enabled,
                                 margin=req.visibility.margin,
                                 visibility_weight=req.visibility.weight,
                                 occlusions=req.occlusions, seed=req.seed)
        ups0 = np.concatenate([rec.translation, _utheta(rec.rotation)])
        cp = plan_camera_path(cam, rec.points, ups0, settings)
        path, feats, rho = cp.path, cp.features, cp.rho
        feats[0], feats[-1] = req.initial, req.desired  # exact ends (equal to < 1e-9 px)
        iterations, escapes = cp.iterations, cp.escapes
        margin, influences = cp.margin, cp.influences
        from .timing_law import sample_times
        times = sample_times(path, req.step, req.frame_period)
    law = timing_law(times, feats, rho, req.boundary)
    min_border, min_occ = _verify(req, law, feats)
    diag = Diagnostics(iterations=iterations,
                       planning_ms=(time.perf_counter() - t0) * 1e3,
                       min_border_px=min_border, min_occlusion_px=min_occ, escapes=escapes,
                       margin_px=margin, influence_px=tuple(influences))
    return Plan(times=times, features=feats, rho=rho, camera_path=path, timing=law,
                reconstruction=rec, diagnostics=diag, warnings=tuple(warnings))


# -- helpers --------------------------------------------------------------------------------
def _utheta(R: np.ndarray) -> np.ndarray:
    from .parameterization import utheta_from_rotation
    return utheta_from_rotation(R)


def _goal_rho(rec: Reconstruction) -> np.ndarray:
    return np.asarray(rec.points)[:, 2].copy()


def _verify(req: PlanRequest, law: TimingLaw,
            feats: np.ndarray) -> tuple[float, tuple[float, ...]]:
    """Check samples and splines; return (min border distance, min occlusion distances)."""
    t = law.times
    if len(t) > 1:
        sub = np.linspace(0.0, 1.0, SPLINE_CHECK_FACTOR + 1)[:-1]
        tt = np.concatenate([(t[:-1, None] + sub[None, :] * np.diff(t)[:, None]).ravel(),
                             t[-1:]])
        dense = law.features(tt).reshape(len(tt), -1, 2)
        allf = np.concatenate([feats, dense])
    else:
        allf = feats
    cam = req.camera
    min_border = float(border_clearances(allf, cam.width, cam.height).min())
    min_occ = tuple(float(d) for d in occlusion_distances(allf, req.occlusions).min(axis=0)) \
        if req.occlusions else ()
    if req.visibility.enabled and min_border < 0.0:
        raise PlanningFailed(f"the interpolating spline leaves the image by {-min_border:.3f} px"
                             " between samples; try a smaller step", reason="spline_violation")
    for c, d in zip(req.occlusions, min_occ, strict=True):
        if d < c.min_distance:
            raise PlanningFailed(f"the interpolating spline brings mark {c.point} within "
                                 f"{d:.3f} px < min_distance of its polygon; try a smaller step",
                                 reason="spline_violation")
    return min_border, min_occ


def _list(value: Any, name: str) -> list[Any]:
    if not isinstance(value, list | tuple):
        raise InvalidInput(f"{name} must be a list", field=name)
    return list(value)


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InvalidInput(f"{name} must be a number, got {value!r}", field=name)
    if not math.isfinite(value):
        raise InvalidInput(f"{name} must be finite, got {value!r}", field=name)
    return float(value)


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
    if v.margin <= 0 or v.weight <= 0:
        raise InvalidInput("visibility.margin and visibility.weight must be positive",
                           field="visibility.margin" if v.margin <= 0 else "visibility.weight")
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
        if c.min_distance < 0 or c.influence <= 0 or c.weight <= 0:
            raise InvalidInput(f"{name}: min_distance must be >= 0, influence and weight > 0",
                               field=name)
    if not req.step > 0 or req.step > 1.0:
        raise InvalidInput(f"step must be in (0, 1], got {req.step}", field="step")
    if not req.frame_period > 0:
        raise InvalidInput(f"frame_period must be positive, got {req.frame_period}",
                           field="frame_period")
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
