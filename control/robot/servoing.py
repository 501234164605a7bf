"""A scene, end to end: what the camera sees, the plan, the robot set-up and the episode --
the job of ``vsplan simulate``.

The simulator knows the truth (``points``, ``initial_pose`` of the scene file); the planner
and the controller get only what a real system would have:

- the initial and desired images, measured (true projections + pixel noise σ);
- the intrinsics they believe: ``fx, fy, cx, cy`` each off by ``calibration_error``
  (relative, seeded random sign);
- ``d̂* = d* (1 + depth_error)``, ``d*`` being the true distance of the plan's reference
  plane.

The plan is made by the in-process planner (the default: its :class:`~vsplan.planner.Plan`,
no JSON round trip) or comes through the SDK from ``server`` (a URL: the SDK's
:class:`~vsplan.client.Plan`).  :func:`fetch_plan` reads either once into an
:class:`EpisodePlan`, the one plan type of an episode, which the laws track through their
``ReferenceTrajectory`` protocol.  A refused plan is a :class:`PlanRefused` in both cases
(the contract's ``code``, ``message`` and ``field``), raised from the planner's
:class:`~vsplan.planner.PlanningError` in-process and from the SDK's
:class:`~vsplan.client.PlanRejected` from a service.

**One placement per scene.**  The target is placed in the robot's workspace
(:func:`~vsplan.control.robot.scene_placement.place_scene`) once per scene, from the noise-free
plan with the true intrinsics (exact images, the scene's plane and occlusions, the
planner's defaults) -- not from the plan under test -- and used for every controller and
every perturbation of that scene, so that they all start from the same robot set-up
(:func:`scene_placement`, cached per process).  A failed placement raises
:class:`PlacementFailed`.

**Closed loop** (``closed_loop=True``, the default for the planned controller): the
tracking law of §5 with integral action (:func:`closed_loop_integral`) runs through the
safety filter (:class:`vsplan.control.laws.safety_filter.SafetyFilter`), and a plan refused
because the reconstruction failed on the noisy initial image is asked again from a new
image taken at rest (up to :data:`MAX_REMEASURE` new frames).  ``closed_loop=False`` is
the paper's law alone, planned once.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
import pinocchio as pin

from vsplan.client import Plan as SdkPlan
from vsplan.client import PlannerClient, PlanRejected
from vsplan.control.laws.safety_filter import FilterSettings, SafetyFilter
from vsplan.control.laws.tracking_law import (
    ClassicalIBVS,
    Controller,
    Gain,
    PlannedTracker,
    ReferenceTrajectory,
)
from vsplan.planner import Plan, PlanningError
from vsplan.planner import plan as plan_in_process
from vsplan.planner.barriers import OcclusionConstraint
from vsplan.planner.camera import Camera
from vsplan.planner.parameterization import rotation_from_utheta
from vsplan.planner.scaled_reconstruction import plane_through

from .robot import Robot, RobotError, ur5
from .scene_placement import Placement, place_scene
from .simulation import FRAME_PERIOD, Episode, SimulationSettings, run_episode

#: New frames at rest the closed loop takes of the initial image when the plan is refused
#: for its reconstruction (:data:`REMEASURE_CODES`) before giving up.
MAX_REMEASURE = 3
#: The refusals a new measurement of the initial image may cure.
REMEASURE_CODES = ("reconstruction_failed", "degenerate_configuration")


def closed_loop_integral(gain: Gain) -> float:
    """``k_i`` (1/s²) of the closed loop's tracker: ``λ²/4`` (``λ = gain.lam0``), both poles
    of the tracking error at ``-λ/2`` (``tracking_law``'s integral action)."""
    return 0.25 * gain.lam0**2


class SceneError(ValueError):
    """A scene file that cannot be simulated (the message names the field)."""


class PlacementFailed(RobotError):
    """No placement of the scene's target lets the robot follow the scene's noise-free
    plan (:func:`scene_placement`)."""


class PlanRefused(Exception):
    """No plan exists for the request: the in-process planner refused it (raised from its
    :class:`~vsplan.planner.PlanningError`) or the service did (raised from the SDK's
    :class:`~vsplan.client.PlanRejected`).

    code: the contract's error code (``invalid_input``, ``degenerate_configuration``,
    ``reconstruction_failed``, ``planning_failed``, ``too_expensive``, ...); message: for a
    person; field: the JSON path of the offending field, or None when the refusal names
    none.  ``str()`` is ``"code: message"``."""

    def __init__(self, code: str, message: str, field: str | None = None) -> None:
        super().__init__(f"{code}: {message}")
        self.code, self.message, self.field = code, message, field


@dataclass(frozen=True, eq=False)
class EpisodePlan:
    """The plan an episode tracks, read once from the planner's or the SDK's plan
    (:func:`fetch_plan`).

    reference: the plan itself, as the laws see it (their ``ReferenceTrajectory``:
    ``s``, ``s_dot``, ``s_ddot``, ``rho_at``, ``duration``, which this class forwards, so an
    ``EpisodePlan`` is one too); method: the response's ``method`` (``potential_field``,
    ``rescued``, ``refined``, ...); plane: the mark indices of the plane whose distance is
    the plan's ``d*``; planning_ms: the planner's wall time; times (N,) s, features
    (N, n, 2) pixels, camera_path (N, 6) ``Υ``: the plan's samples."""

    reference: ReferenceTrajectory
    method: str
    plane: tuple[int, ...]
    planning_ms: float
    times: np.ndarray
    features: np.ndarray
    camera_path: np.ndarray

    @classmethod
    def of_planner(cls, plan: Plan) -> EpisodePlan:
        """The episode's view of the in-process planner's plan."""
        return cls(
            reference=plan,
            method=plan.method,
            plane=tuple(int(i) for i in plan.reconstruction.plane),
            planning_ms=float(plan.diagnostics.planning_ms),
            times=plan.times,
            features=plan.features,
            camera_path=plan.camera_path,
        )

    @classmethod
    def of_sdk(cls, plan: SdkPlan) -> EpisodePlan:
        """The episode's view of a plan from a service (the SDK's)."""
        return cls(
            reference=plan,
            method=plan.method,
            plane=tuple(int(i) for i in plan.reconstruction["plane"]),
            planning_ms=float(plan.diagnostics["planning_ms"]),
            times=plan.times,
            features=plan.features,
            camera_path=plan.camera_path,
        )

    @property
    def duration(self) -> float:
        """The plan's duration, s."""
        return self.reference.duration

    def s(self, t: float | np.ndarray) -> np.ndarray:
        """The reference image at ``t``, pixels."""
        return self.reference.s(t)

    def s_dot(self, t: float | np.ndarray) -> np.ndarray:
        """Its first derivative, pixels/s."""
        return self.reference.s_dot(t)

    def s_ddot(self, t: float | np.ndarray) -> np.ndarray:
        """Its second derivative, pixels/s²."""
        return self.reference.s_ddot(t)

    def rho_at(self, t: float | np.ndarray) -> np.ndarray:
        """The depth ratios ``Z/d*`` of the reference at ``t``."""
        return self.reference.rho_at(t)


def _array(value: Any, name: str) -> np.ndarray:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise SceneError(f"{name} must be numbers") from exc
    if not np.all(np.isfinite(a)):
        raise SceneError(f"{name} has a non-finite number")
    return a


def _indices(value: Any, n: int, name: str) -> list[int]:
    try:
        idx = [int(i) for i in value]
    except (TypeError, ValueError) as exc:
        raise SceneError(f"{name} must be a list of mark indices") from exc
    if any(not 0 <= i < n for i in idx) or any(
        float(i) != float(v) for i, v in zip(idx, value, strict=True)
    ):
        raise SceneError(f"{name}: indices must be integers in [0, {n - 1}], got {list(value)}")
    return idx


@dataclass(frozen=True)
class Perturbation:
    """noise_px: σ of the pixel noise (planner inputs and every frame); calibration_error:
    relative error of each intrinsic the planner and controller use; depth_error: relative
    error of ``d̂*``; seed."""

    noise_px: float = 0.0
    calibration_error: float = 0.0
    depth_error: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.noise_px) and self.noise_px >= 0):
            raise ValueError(f"noise_px must be a finite number >= 0, got {self.noise_px!r}")
        if not (math.isfinite(self.calibration_error) and 0 <= self.calibration_error < 0.5):
            raise ValueError(
                f"calibration_error must be in [0, 0.5), got {self.calibration_error!r}"
            )
        if not (math.isfinite(self.depth_error) and self.depth_error > -0.9):
            raise ValueError(f"depth_error must be > -0.9, got {self.depth_error!r}")
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise ValueError(f"seed must be an integer >= 0, got {self.seed!r}")

    def describe(self) -> str:
        """One line for a figure or a report: the perturbation and its seed."""
        if not (self.noise_px or self.calibration_error or self.depth_error):
            return f"no noise, exact calibration (seed {self.seed})"
        return (
            f"noise {self.noise_px:g} px, calibration error {100 * self.calibration_error:g} %, "
            f"d* error {100 * self.depth_error:g} % (seed {self.seed})"
        )


@dataclass(frozen=True)
class SceneTruth:
    """camera: true intrinsics; points: (n, 3) meters in F*; initial: ``*M_i`` (SE3);
    initial_px, desired_px: (n, 2) exact images; occlusions: the scene's constraints."""

    camera: Camera
    points: np.ndarray
    initial: pin.SE3
    initial_px: np.ndarray
    desired_px: np.ndarray
    occlusions: tuple[OcclusionConstraint, ...]
    plane: tuple[int, ...]

    @classmethod
    def from_scene(cls, scene: dict[str, Any]) -> SceneTruth:
        """The truth of a scene file (``scene-format.md``); raises :class:`SceneError`
        naming the field when the scene is not usable."""
        if not isinstance(scene, dict):
            raise SceneError("a scene must be a JSON object")
        for key in ("camera", "points", "initial_pose", "plane"):
            if key not in scene:
                raise SceneError(
                    f"the scene has no '{key}' (a scene file with ground truth "
                    "is needed: docs/scene-format.md)"
                )
        try:
            cam = Camera.from_dict(scene["camera"])
        except PlanningError as exc:
            raise SceneError(f"camera: {exc}") from exc
        X = _array(scene["points"], "points")
        if X.ndim != 2 or X.shape[1] != 3 or len(X) < 4:
            raise SceneError(f"points must be n x 3 with n >= 4, got shape {X.shape}")
        pose = scene["initial_pose"]
        if not isinstance(pose, dict) or "R" not in pose or "t" not in pose:
            raise SceneError("initial_pose must be {'R': 3x3, 't': 3}")
        R, t = _array(pose["R"], "initial_pose.R"), _array(pose["t"], "initial_pose.t")
        if R.shape != (3, 3) or t.shape != (3,):
            raise SceneError("initial_pose must be {'R': 3x3, 't': 3}")
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
            raise SceneError(
                "initial_pose.R is not a rotation matrix (orthonormal, det +1, to 1e-6)"
            )
        n = len(X)
        plane = _indices(scene["plane"], n, "plane")
        if len(plane) < 3:
            raise SceneError("plane needs at least 3 mark indices")
        occ = []
        for k, o in enumerate(scene.get("occlusions", ()) or ()):
            try:
                j = _indices([o["point"]], n, f"occlusions[{k}].point")[0]
                poly = _indices(o["polygon"], n, f"occlusions[{k}].polygon")
                zeta = float(o["min_distance"])
            except (KeyError, TypeError) as exc:
                raise SceneError(
                    f"occlusions[{k}] must be {{'point', 'polygon', 'min_distance'}}"
                ) from exc
            if len(poly) < 3 or not (np.isfinite(zeta) and zeta >= 0):
                raise SceneError(
                    f"occlusions[{k}]: a polygon of >= 3 marks and a finite "
                    "min_distance >= 0 are needed"
                )
            occ.append(OcclusionConstraint(j, tuple(poly), zeta))
        M = pin.SE3(R, t)
        initial_px, z_i = cam.project_pose(X, R, t)
        desired_px, z_d = cam.project(X)
        if min(z_i.min(), z_d.min()) <= 0:
            raise SceneError("a mark is behind the initial or the desired camera")
        return cls(cam, X, M, initial_px, desired_px, tuple(occ), tuple(plane))

    def depths_desired(self) -> np.ndarray:
        """(n,) ``Z*_j``, meters (the depths at the desired pose)."""
        return self.points[:, 2].copy()

    def d_star(self, plane: tuple[int, ...] | list[int]) -> float:
        """The true distance (meters) of F*'s origin to the plane through ``plane``."""
        n, c = plane_through(self.points[list(plane)])
        return float(abs(n @ c))


@dataclass(frozen=True, eq=False)
class SceneRun:
    """The outcome of :func:`simulate_scene`: the episode, the plan (None for classical),
    the robot placement and the believed camera."""

    episode: Episode
    plan: EpisodePlan | None
    placement: Placement
    believed_camera: Camera


def believed_camera(camera: Camera, rel: float, rng: np.random.Generator) -> Camera:
    """``camera`` as a coarse calibration knows it: the focal length scaled by ``1 ± rel``
    (``fx`` and ``fy`` together: the aspect ratio of a sensor is known far better than its
    focal length) and ``cx``, ``cy`` each scaled by ``1 ± rel`` (random signs).  Raises the
    planner's :class:`~vsplan.planner.InvalidInput` when the intrinsics it gives are beyond
    the planner's range of cameras."""
    if rel == 0:
        return camera
    signs = rng.choice([-1.0, 1.0], size=3)
    return replace(
        camera,
        fx=camera.fx * (1 + rel * signs[0]),
        fy=camera.fy * (1 + rel * signs[0]),
        cx=camera.cx * (1 + rel * signs[1]),
        cy=camera.cy * (1 + rel * signs[2]),
    )


def fetch_plan(
    request: dict[str, Any], server: str | None = None, timeout: float = 60.0
) -> EpisodePlan:
    """The plan of ``request``, made in-process by the planner, or by the service at
    ``server`` through the SDK.  Raises :class:`PlanRefused` when no plan exists (from the
    planner's :class:`~vsplan.planner.PlanningError`, or the SDK's
    :class:`~vsplan.client.PlanRejected`); from a service that does not answer, the SDK's
    other :class:`~vsplan.client.PlannerError`."""
    if server is None:
        try:
            made = plan_in_process(request)
        except PlanningError as exc:
            field = exc.details.get("field")
            raise PlanRefused(
                exc.code, exc.message, field if isinstance(field, str) else None
            ) from exc
        return EpisodePlan.of_planner(made)
    with PlannerClient(server, timeout=timeout) as client:
        try:
            got = client.plan_request(request)
        except PlanRejected as exc:
            raise PlanRefused(exc.code, exc.message, exc.field) from exc
    return EpisodePlan.of_sdk(got)


def _path_poses(plan: EpisodePlan, d_star: float, every: int = 3) -> list[pin.SE3]:
    """The plan's camera configurations as metric poses ``*M_c`` (with the true d*)."""
    ups = plan.camera_path
    idx = sorted(set(range(0, len(ups), every)) | {len(ups) - 1})
    return [pin.SE3(rotation_from_utheta(ups[k, 3:]), ups[k, :3] * d_star) for k in idx]


def straight_poses(M: pin.SE3, k: int = 40) -> list[pin.SE3]:
    """The screw motion from ``M`` to the identity (constant twist), ``k`` poses: the
    placement's check path for classical IBVS, whose real path is unknown in advance."""
    xi = pin.log6(M)
    return [pin.exp6(xi * (1.0 - a)) for a in np.linspace(0.0, 1.0, k)]


def scene_key(scene: dict[str, Any]) -> str:
    """The identity of a scene: the SHA-256 of its canonical JSON (sorted keys)."""
    text = json.dumps(
        scene, sort_keys=True, separators=(",", ":"), default=lambda o: np.asarray(o).tolist()
    )  # numpy arrays too
    return hashlib.sha256(text.encode()).hexdigest()


def _robot_key(robot: Robot) -> str:
    """The identity of a robot set-up: its name, camera frame and joint limits."""
    frame = robot.model.frames[robot.camera_frame]
    h = hashlib.sha256(robot.name.encode())
    for a in (
        frame.placement.homogeneous,
        robot.q_min,
        robot.q_max,
        np.array([frame.parentJoint], dtype=float),
    ):
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    return h.hexdigest()


#: Placements already found in this process: (scene key, robot key) -> Placement, or the
#: message of the failure (a failed placement is not searched again either).
_PLACEMENTS: OrderedDict[tuple[str, str], Placement | str] = OrderedDict()
_PLACEMENT_CACHE_SIZE = 1024


def clean_request(truth: SceneTruth, scene: dict[str, Any]) -> dict[str, Any]:
    """The noise-free request of a scene: true intrinsics, exact images, the scene's plane
    and occlusions, every planner option at its default."""
    return {
        "camera": truth.camera.to_dict(),
        "initial": truth.initial_px.tolist(),
        "desired": truth.desired_px.tolist(),
        "plane": list(truth.plane),
        "occlusions": [dict(o) for o in scene.get("occlusions", ())],
    }


def placement_poses(truth: SceneTruth, scene: dict[str, Any]) -> list[pin.SE3]:
    """The camera poses ``*M_c`` a placement must make reachable: the initial pose, then
    the noise-free plan's camera path in meters (true ``d*``); the screw motion
    (:func:`straight_poses`) when the noise-free plan does not exist."""
    try:
        clean = fetch_plan(clean_request(truth, scene))
    except PlanRefused:
        return straight_poses(truth.initial)
    return [truth.initial, *_path_poses(clean, truth.d_star(clean.plane))]


def scene_placement(
    scene: dict[str, Any], robot: Robot, truth: SceneTruth | None = None
) -> Placement:
    """The one placement of ``scene`` for ``robot``, whatever the controller and the
    perturbation: :func:`place_scene` on :func:`placement_poses`, cached per process (key:
    :func:`scene_key` and the robot set-up).  Raises :class:`PlacementFailed`."""
    key = (scene_key(scene), _robot_key(robot))
    got = _PLACEMENTS.get(key)
    if got is None:
        truth = truth or SceneTruth.from_scene(scene)
        try:
            got = place_scene(robot, truth.points, placement_poses(truth, scene))
        except RobotError as exc:
            got = str(exc)
        _PLACEMENTS[key] = got
        while len(_PLACEMENTS) > _PLACEMENT_CACHE_SIZE:
            _PLACEMENTS.popitem(last=False)
    else:
        _PLACEMENTS.move_to_end(key)
    if isinstance(got, str):
        raise PlacementFailed(got)
    return got


def _merged_request(base: dict[str, Any], options: dict[str, Any]) -> dict[str, Any]:
    """``base`` updated with ``options``; their ``timing`` objects merged key by key (the
    options' keys win)."""
    out = {**base, **options}
    if isinstance(base.get("timing"), dict) and isinstance(options.get("timing"), dict):
        out["timing"] = {**base["timing"], **options["timing"]}
    return out


def simulate_scene(
    scene: dict[str, Any],
    *,
    controller: Literal["planned", "classical"] = "planned",
    server: str | None = None,
    perturbation: Perturbation = Perturbation(),
    settings: SimulationSettings | None = None,
    gain: Gain | None = None,
    interaction: Literal["current", "desired", "mean"] = "desired",
    feedforward: Literal["frame", "instant"] = "frame",
    plan_options: dict[str, Any] | None = None,
    robot: Robot | None = None,
    closed_loop: bool = True,
    filter_settings: FilterSettings | None = None,
    integral: float | None = None,
) -> SceneRun:
    """Plan (for ``controller="planned"``) and servo ``scene`` on the simulated UR5.

    plan_options: extra request fields (e.g. ``{"visibility": {"enabled": False},
    "occlusions": []}``; a ``timing`` object is merged with the one set here); settings: the
    simulation (its ``noise_px``/``seed`` are taken from ``perturbation``; its
    ``frame_period`` from the request, default 0.04 s).  The request declares the noise
    (``noise_px`` = σ) and the believed ``d̂*`` (``timing.d_star``).

    closed_loop (planned controller only; classical IBVS is never filtered): the tracking
    law with integral action (:func:`closed_loop_integral`) through the safety filter
    (``filter_settings``: its ``FilterSettings``, default ones), and up to
    :data:`MAX_REMEASURE` new images at rest when the plan is refused for its
    reconstruction; False: the paper's law alone, planned once.  integral: the planned
    tracker's ``k_i`` (1/s²); default :func:`closed_loop_integral` in closed loop, 0 (the
    paper's proportional law) in open loop; refused for classical IBVS.

    The robot set-up is :func:`scene_placement` (the same for every controller and
    perturbation).  Raises :class:`PlanRefused` (no plan, in-process or from ``server``),
    another :class:`~vsplan.client.PlannerError` (the service did not answer),
    :class:`PlacementFailed` (no placement), :class:`SceneError` (a bad scene), the
    planner's :class:`~vsplan.planner.InvalidInput` (a camera the calibration error takes
    out of the planner's range: :func:`believed_camera`).
    """
    _check_controller(controller, integral)
    truth = SceneTruth.from_scene(scene)
    rng = np.random.default_rng(perturbation.seed)
    cam_hat = believed_camera(truth.camera, perturbation.calibration_error, rng)
    noise = perturbation.noise_px
    measure = _measurement(rng, noise)
    request = episode_request(truth, scene, cam_hat, measure, perturbation, plan_options)
    settings = replace(
        settings or SimulationSettings(),
        noise_px=noise,
        frame_period=float(request.get("frame_period", FRAME_PERIOD)),
        seed=perturbation.seed + 1,
    )
    robot = robot or ur5()
    # the robot set-up comes first, and is the scene's (not this plan's): the same for
    # every controller and perturbation
    placement = scene_placement(scene, robot, truth)
    law: Controller
    plan: EpisodePlan | None
    if controller == "planned":
        # the same image gives the same answer: only a noisy one is worth retaking
        retake = closed_loop and noise > 0
        plan, remeasured = plan_remeasuring(
            request, server, (lambda: measure(truth.initial_px).tolist()) if retake else None
        )
        law = planned_law(
            plan,
            truth,
            cam_hat,
            perturbation,
            settings.frame_period,
            gain=gain,
            feedforward=feedforward,
            integral=integral,
            closed_loop=closed_loop,
            filter_settings=filter_settings,
        )
        reference_end = plan.duration
    else:
        plan, remeasured = None, 0
        law = classical_law(request, truth, cam_hat, perturbation, gain, interaction)
        reference_end = 0.0
    episode = run_episode(
        robot,
        placement,
        law,
        truth.camera,
        truth.points,
        truth.desired_px,
        list(truth.occlusions),
        settings,
        reference_end=reference_end,
        tracks_plan=controller == "planned",
    )
    episode = replace(episode, metrics=replace(episode.metrics, remeasured=remeasured))
    return SceneRun(episode, plan, placement, cam_hat)


def _check_controller(controller: str, integral: float | None) -> None:
    """Refuse (``ValueError``) an unknown controller and an integral gain it cannot take."""
    if controller not in ("planned", "classical"):
        raise ValueError(f"controller must be 'planned' or 'classical', got {controller!r}")
    if integral is not None and controller != "planned":
        raise ValueError("integral is a gain of the planned tracker; classical IBVS has none")
    if integral is not None and not (math.isfinite(integral) and integral >= 0):
        raise ValueError(f"integral must be a finite number >= 0, got {integral!r}")


def _measurement(rng: np.random.Generator, noise: float) -> Callable[[np.ndarray], np.ndarray]:
    """A measurement of an image: the true pixels plus a draw of the noise σ = ``noise``
    from ``rng`` (each call the next draw), or a copy of them without noise."""

    def measure(px: np.ndarray) -> np.ndarray:
        return px + rng.normal(0.0, noise, px.shape) if noise > 0 else px.copy()

    return measure


def episode_request(
    truth: SceneTruth,
    scene: dict[str, Any],
    camera: Camera,
    measure: Callable[[np.ndarray], np.ndarray],
    perturbation: Perturbation,
    plan_options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """The request of an episode: the believed ``camera``, the initial then the desired
    image measured (in that order: two draws of ``measure``), the scene's plane and
    occlusions, the noise σ and the believed ``d̂*`` of the scene's plane; then
    ``plan_options`` (:func:`_merged_request`)."""
    d_hat_plane = truth.d_star(truth.plane) * (1.0 + perturbation.depth_error)
    return _merged_request(
        {
            "camera": camera.to_dict(),
            "initial": measure(truth.initial_px).tolist(),
            "desired": measure(truth.desired_px).tolist(),
            "plane": list(truth.plane),
            "occlusions": [dict(o) for o in scene.get("occlusions", ())],
            "noise_px": perturbation.noise_px,
            "timing": {"d_star": d_hat_plane},
        },
        dict(plan_options or {}),
    )


def plan_remeasuring(
    request: dict[str, Any],
    server: str | None,
    retake: Callable[[], list[Any]] | None,
) -> tuple[EpisodePlan, int]:
    """The plan of ``request`` (:func:`fetch_plan`) and the number of new initial images
    it took: when the plan is refused for its reconstruction (:data:`REMEASURE_CODES`),
    ``retake()`` gives a new initial image (a new frame, the camera still at rest at the
    initial pose) and the plan is asked again, up to :data:`MAX_REMEASURE` times.  Without
    ``retake`` (open loop, or no noise), and for any other refusal, the refusal
    (:class:`PlanRefused`) is final."""
    remeasured = 0
    while True:
        try:
            return fetch_plan(request, server), remeasured
        except PlanRefused as exc:
            if retake is None or remeasured >= MAX_REMEASURE or exc.code not in REMEASURE_CODES:
                raise
        remeasured += 1
        request = {**request, "initial": retake()}


def planned_law(
    plan: EpisodePlan,
    truth: SceneTruth,
    camera: Camera,
    perturbation: Perturbation,
    frame_period: float,
    *,
    gain: Gain | None = None,
    feedforward: Literal["frame", "instant"] = "frame",
    integral: float | None = None,
    closed_loop: bool = True,
    filter_settings: FilterSettings | None = None,
) -> Controller:
    """The law that tracks ``plan`` with the believed ``camera`` and ``d̂*`` (the true
    distance of the plan's plane, off by ``perturbation.depth_error``): the tracking law of
    §5 (integral gain ``integral``, default :func:`closed_loop_integral` in closed loop, 0
    in open loop), in closed loop through the safety filter."""
    d_true = truth.d_star(plan.plane)
    d_hat = d_true * (1.0 + perturbation.depth_error)
    g = gain or Gain()
    law: Controller = PlannedTracker(
        plan,
        camera,
        d_hat,
        g,
        frame_period,
        feedforward,
        integral=(
            integral if integral is not None else closed_loop_integral(g) if closed_loop else 0.0
        ),
    )
    if not closed_loop:
        return law
    return SafetyFilter(
        law,
        camera,
        d_hat,
        plan.rho_at,
        occlusions=truth.occlusions,
        noise_px=perturbation.noise_px,
        settings=filter_settings if filter_settings is not None else FilterSettings(),
    )


def classical_law(
    request: dict[str, Any],
    truth: SceneTruth,
    camera: Camera,
    perturbation: Perturbation,
    gain: Gain | None = None,
    interaction: Literal["current", "desired", "mean"] = "desired",
) -> Controller:
    """Classical IBVS to the request's (measured) desired image with the believed
    ``camera`` and ``d̂*`` (the true distance of the scene's plane, off by
    ``perturbation.depth_error``), the depths those of the desired pose."""
    d_true = truth.d_star(truth.plane)
    d_hat = d_true * (1.0 + perturbation.depth_error)
    return ClassicalIBVS(
        np.asarray(request["desired"]),
        truth.depths_desired() / d_true,
        camera,
        d_hat,
        gain or Gain(),
        interaction,
    )
