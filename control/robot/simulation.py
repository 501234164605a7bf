"""One visual-servoing episode of the simulated eye-in-hand UR5.

The loop (times in seconds, ``dt = 1/rate_hz``, vision every ``frame_period``):

- at each vision instant ``t_k``: the image is the projection (the planner's
  :class:`~vsplan.planner.camera.Camera`, true intrinsics) of the scene's true marks from
  the camera's forward-kinematics pose, plus Gaussian pixel noise σ; with
  ``latency_frames = 1`` the controller gets the previous image (at ``t_0``, the image of
  the camera at rest before the start) and compares it with the reference of the instant
  it was taken; the controller turns it into a camera twist ``T_c`` (camera frame), held
  (zero-order hold) until ``t_{k+1}``;
- at 1 kHz: ``q̇ = J_c⁺ T_c`` (damped least squares, ``J_c`` the camera-frame Jacobian at
  the current ``q``), scaled down uniformly if a joint would exceed its velocity limit, and
  ``q += q̇ dt`` clamped to the position limits (a bound limit zeroes that joint's outward
  velocity); both events are counted.

The camera twist is first limited to the robot controller's Cartesian speeds
(``max_linear``, ``max_angular``: scaled down as a whole), then, with ``max_acceleration``
set, its change from the previous frame's twist (zero before the first frame: the robot
starts at rest) to ``max_acceleration * frame_period`` (the linear and the angular parts
each scaled down on its own).

The episode ends once the (noise-free) image error to the desired image is below
``converge_px`` after the reference has reached it (the plan's end, for a plan): outcome
``converged``; after ``hold_s`` more seconds or ``max_time_s``: ``timeout``; when a mark
leaves the image or passes behind the camera: ``lost``; when a mark enters the polygon of
one of its occlusion constraints (it is hidden behind that face): ``occluded`` -- the
image processing of a real system would lose it, so the servoing stops there.

Everything the metrics need is recorded at 1 kHz: the border clearance and the occlusion
distances are those of the true marks along the executed motion, not only at the vision
instants; the executed camera twist of each step is ``J_c(q_k) (q_{k+1} - q_k) / dt`` (what
the joints did, after every limit), its mean over each frame ``executed_twists``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
import pinocchio as pin
from scipy.linalg import lapack

from vsplan.control.laws.tracking_law import Controller
from vsplan.planner.barriers import (
    OcclusionConstraint,
    OcclusionGeometry,
    border_clearances,
    occlusion_distances,
)
from vsplan.planner.camera import Camera
from vsplan.planner.request import DEFAULTS

from .robot import Robot, damped_pinv_solve
from .scene_placement import Placement

#: The vision period (s) the planner's requests default to; the simulator's and the
#: tracker's default too.
FRAME_PERIOD = float(DEFAULTS["frame_period"])


def converge_threshold(noise_px: float) -> float:
    """The final-error threshold (pixels) of an episode with pixel noise σ = ``noise_px``:
    ``0.5 + 2σ`` (a measured image is within ~2σ of the true one)."""
    return 0.5 + 2.0 * noise_px


@dataclass(frozen=True)
class SimulationSettings:
    """rate_hz: integration rate; frame_period: vision period, s; latency_frames: 0 or 1;
    noise_px: σ of the pixel noise; converge_px: final-error threshold; hold_s: time allowed
    after the reference reaches the desired image; max_time_s: episode cap; damping: of the
    velocity resolution (DLS); max_linear (m/s), max_angular (rad/s): the robot controller's
    Cartesian speed limits (a larger twist is scaled down as a whole, and counted);
    max_acceleration: None, or ``(linear m/s², angular rad/s²)``: the change of the
    commanded twist from one frame to the next is limited to ``max_acceleration *
    frame_period`` (linear and angular parts scaled down separately, and counted); seed:
    of the noise."""

    rate_hz: float = 1000.0
    frame_period: float = FRAME_PERIOD
    latency_frames: int = 0
    noise_px: float = 0.0
    converge_px: float = converge_threshold(0.0)
    hold_s: float = 10.0
    max_time_s: float = 120.0
    damping: float = 1e-3
    max_linear: float = 0.5
    max_angular: float = 1.5
    max_acceleration: tuple[float, float] | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.latency_frames not in (0, 1):
            raise ValueError("latency_frames must be 0 or 1")
        for name in (
            "rate_hz",
            "frame_period",
            "converge_px",
            "hold_s",
            "max_time_s",
            "max_linear",
            "max_angular",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive, got {v!r}")
        if not (math.isfinite(self.noise_px) and self.noise_px >= 0):
            raise ValueError("noise_px must be >= 0")
        if self.max_acceleration is not None:
            try:
                acc = tuple(float(a) for a in self.max_acceleration)
            except (TypeError, ValueError):
                acc = ()
            if len(acc) != 2 or not all(math.isfinite(a) and a > 0 for a in acc):
                raise ValueError(
                    "max_acceleration must be None or two positive numbers "
                    f"(m/s², rad/s²), got {self.max_acceleration!r}"
                )
            object.__setattr__(self, "max_acceleration", acc)
        steps = self.frame_period * self.rate_hz
        if steps < 1 - 1e-9 or abs(steps - round(steps)) > 1e-6:
            raise ValueError(
                f"frame_period ({self.frame_period:g} s) must be a whole number "
                f"of integration steps (1/rate_hz = {1 / self.rate_hz:g} s)"
            )


@dataclass(frozen=True)
class EpisodeMetrics:
    """The summary of an episode (``vsplan simulate --json`` prints the first fourteen).

    converged: the outcome is ``converged`` and the final error is below ``converge_px``;
    final_error_px: the largest mark error to the desired image at the end;
    max_tracking_error_px: the largest mark error to the reference over the frames (None
    without a reference trajectory: classical IBVS); min_border_px, min_occlusion_px (one
    per constraint): the smallest clearances of the true marks along the executed motion
    (1 kHz); camera_path_ratio: the camera center's path length over the straight line;
    joint_limit_margin_rad: the smallest distance to a joint limit; duration_s: the last
    frame's time; max_camera_speed, max_camera_acceleration: (linear, angular) of the
    executed camera twist; filter_active_frames: frames a safety filter changed;
    replans: always 0 (nothing is re-planned during an episode); remeasured: new initial
    images taken at rest before the plan (set by ``servoing.simulate_scene``); wall_s: the
    wall-clock seconds of the episode; outcome: converged | lost | occluded | timeout;
    speed_limited_frames, acceleration_limited_frames: frames at the Cartesian speed and
    acceleration limits; velocity_limit_steps, position_limit_steps: 1 kHz steps at a
    joint velocity or position limit; steps: the 1 kHz steps recorded."""

    converged: bool
    final_error_px: float
    max_tracking_error_px: float | None
    min_border_px: float
    min_occlusion_px: tuple[float, ...]
    camera_path_ratio: float
    joint_limit_margin_rad: float
    duration_s: float
    max_camera_speed: tuple[float, float]
    max_camera_acceleration: tuple[float, float]
    filter_active_frames: int
    replans: int
    remeasured: int
    wall_s: float
    outcome: str
    speed_limited_frames: int
    acceleration_limited_frames: int
    velocity_limit_steps: int
    position_limit_steps: int
    steps: int

    def to_dict(self) -> dict[str, Any]:
        """The JSON-ready summary: every field in order, the tuples as lists."""
        return {
            f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v
            for f in fields(self)
        }


@dataclass(frozen=True, eq=False)
class Episode:
    """An executed episode.

    Per vision frame (F frames): ``times`` (F,) s, ``features`` (F, n, 2) true pixels,
    ``measured`` (F, n, 2) what the controller got, ``reference`` (F, n, 2) ``s*(t_k)``,
    ``twists`` (F, 6) ``T_c`` sent, ``occlusion_px`` (F, K), ``executed_twists`` (F, 6) the
    camera twist the joints executed, camera frame, mean over each frame's steps (the last
    frame, where the episode ends, has none: zero).  Along the motion (1 kHz):
    ``camera_positions`` (S, 3) meters in F*, ``q`` (S, nq) rad.  ``metrics``: the summary
    (:class:`EpisodeMetrics`); ``outcome``: converged | lost | occluded | timeout.
    """

    times: np.ndarray
    features: np.ndarray
    measured: np.ndarray
    reference: np.ndarray
    twists: np.ndarray
    occlusion_px: np.ndarray
    camera_positions: np.ndarray
    q: np.ndarray
    desired: np.ndarray
    outcome: str
    metrics: EpisodeMetrics
    executed_twists: np.ndarray = field(default_factory=lambda: np.zeros((0, 6)))


def _true_pixels(
    camera: Camera, points: np.ndarray, R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (..., n, 2) and depths (..., n) of ``points`` (n, 3) in F* seen from the
    camera poses ``*R_c`` (..., 3, 3), ``*t_c`` (..., 3)."""
    return camera.project_pose(points, R, t)


def _attribute(controller: Any, name: str) -> Any:
    """``name`` of the controller or of the first controller it wraps (``nominal``) that
    has it; None if none has."""
    while controller is not None:
        if hasattr(controller, name):
            return getattr(controller, name)
        controller = getattr(controller, "nominal", None)
    return None


def run_episode(
    robot: Robot,
    placement: Placement,
    controller: Controller,
    camera: Camera,
    points: np.ndarray,
    desired: np.ndarray,
    occlusions: list[OcclusionConstraint],
    settings: SimulationSettings,
    reference_end: float = 0.0,
    tracks_plan: bool = True,
) -> Episode:
    """Run one episode from ``placement.q_initial``.

    camera: the true intrinsics; points: (n, 3) true marks in F*, meters; desired: (n, 2)
    the true desired image (for the errors); occlusions: the constraints to check;
    reference_end: time (s) at which the controller's reference reaches ``desired`` (the
    plan's duration; 0 for classical IBVS); tracks_plan: False when the controller has
    no reference trajectory (classical IBVS): ``max_tracking_error_px`` is then None.
    """
    wall0 = time.perf_counter()
    rng = np.random.default_rng(settings.seed)
    dt = 1.0 / settings.rate_hz
    per_frame = max(1, round(settings.frame_period * settings.rate_hz))
    t_end = min(reference_end + settings.hold_s, settings.max_time_s)
    max_steps = int(math.ceil(t_end * settings.rate_hz)) + per_frame + 1
    model, data = robot.model, robot.create_data()
    starMo = placement.oMstar.inverse()
    Rso, tso = starMo.rotation, starMo.translation
    v_max, q_min, q_max = robot.v_max, robot.q_min, robot.q_max
    W, H = camera.width, camera.height

    q = placement.q_initial.copy()
    qs = np.empty((max_steps, model.nq))
    homog = np.empty((max_steps, 4, 4))  # oMc at every step
    f_t, f_true, f_meas, f_ref, f_tw = [], [], [], [], []
    vel_bound = pos_bound = twist_bound = acc_bound = 0
    if settings.max_acceleration is not None:
        dv_max = settings.max_acceleration[0] * settings.frame_period
        dw_max = settings.max_acceleration[1] * settings.frame_period
    commanded = np.zeros(6)  # the previous frame's twist: at rest before the start
    done = np.empty((max_steps, 6))  # the executed camera twist of every step
    previous = None
    outcome, twist, step, settled = "timeout", np.zeros(6), 0, 0
    settle_frames = max(1, round(0.2 / settings.frame_period))
    inv_vmax = 1.0 / v_max
    dposv, damp = lapack.dposv, settings.damping**2 * np.eye(model.nv)
    joint_jacobians, frame_placement = pin.computeJointJacobians, pin.updateFramePlacement
    frame_jacobian, LOCAL, fid = pin.getFrameJacobian, pin.LOCAL, robot.camera_frame
    q_mid, q_half = 0.5 * (q_max + q_min), 0.5 * (q_max - q_min)
    reach = v_max * (per_frame + 1) * dt  # the farthest a joint moves in one frame
    near_limit = True
    geometry = OcclusionGeometry(occlusions) if occlusions else None
    while True:
        # robot.camera_kinematics, inlined
        joint_jacobians(model, data, q)
        homog[step] = M = frame_placement(model, data, fid).homogeneous
        J = frame_jacobian(model, data, fid, LOCAL)
        qs[step] = q
        if step % per_frame == 0:
            t = step * dt
            R = Rso @ M[:3, :3]
            p = Rso @ M[:3, 3] + tso
            px, depth = _true_pixels(camera, points, R, p)
            noisy = (
                px + rng.normal(0.0, settings.noise_px, px.shape) if settings.noise_px > 0 else px
            )
            seen = previous if (settings.latency_frames and previous is not None) else noisy
            previous = noisy
            ref = controller.reference(t)
            f_t.append(t)
            f_true.append(px)
            f_meas.append(seen)
            f_ref.append(ref)
            if np.any(depth <= 0) or np.min(border_clearances(px, W, H)) < 0:
                f_tw.append(np.zeros(6))
                outcome = "lost"
                break
            if geometry is not None and np.min(geometry.distances(px)) < 0:
                f_tw.append(np.zeros(6))  # a mark inside its polygon is hidden
                outcome = "occluded"
                break
            err = float(np.max(np.linalg.norm(px - desired, axis=1)))
            if t >= reference_end and err < settings.converge_px:
                settled += 1
                if settled >= settle_frames:
                    f_tw.append(np.zeros(6))
                    outcome = "converged"
                    break
            else:
                settled = 0
            if t >= t_end:
                f_tw.append(np.zeros(6))
                break
            near_limit = bool((np.abs(q - q_mid) > q_half - reach).any())
            t_image = max(0.0, t - settings.latency_frames * settings.frame_period)
            twist = controller.twist(t, seen, t_image)
            scale = max(
                np.linalg.norm(twist[:3]) / settings.max_linear,
                np.linalg.norm(twist[3:]) / settings.max_angular,
            )
            if scale > 1.0:
                twist = twist / scale
                twist_bound += 1
            if settings.max_acceleration is not None:
                twist, limited = _rate_limited(twist, commanded, dv_max, dw_max)
                acc_bound += limited
            commanded = twist
            f_tw.append(twist)
        # damped_pinv_solve, inlined (the 1 kHz loop's main cost)
        _, x, info = dposv(J @ J.T + damp, twist)
        qd = J.T @ x if info == 0 else damped_pinv_solve(J, twist, settings.damping)
        over = (np.abs(qd) * inv_vmax).max()
        if over > 1.0:
            qd /= over
            vel_bound += 1
        q_next = q + qd * dt
        # |q̇| <= v_max: a joint farther than v_max * frame_period from its limits at the
        # frame's start cannot reach them before the next frame
        if near_limit and (np.abs(q_next - q_mid) > q_half).any():
            q_next = np.clip(q_next, q_min, q_max)
            pos_bound += 1
        done[step] = J @ ((q_next - q) * settings.rate_hz)  # J_c(q_k) q̇_k, as executed
        q = q_next
        step += 1

    S = step + 1
    qs = qs[:S]
    rot = np.einsum("ij,sjk->sik", Rso, homog[:S, :3, :3])  # starMc = starMo oMc
    pos = homog[:S, :3, 3] @ Rso.T + tso
    times = np.array(f_t)
    features = np.array(f_true)
    reference = np.array(f_ref)
    # the constraints along the executed motion, at 1 kHz
    px_all, _ = _true_pixels(camera, points, rot, pos)
    border = border_clearances(px_all, W, H).min(axis=(-1, -2))
    occ_all = occlusion_distances(px_all, occlusions) if occlusions else np.zeros((S, 0))
    occ_frames = (
        occlusion_distances(features, occlusions) if occlusions else np.zeros((len(times), 0))
    )
    # the camera center's path length over the straight line between its two ends
    straight = float(np.linalg.norm(pos[-1] - pos[0]))
    length = float(np.sum(np.linalg.norm(np.diff(pos, axis=0), axis=1)))
    final = float(np.max(np.linalg.norm(features[-1] - desired, axis=1)))
    tracking = np.linalg.norm(features - reference, axis=-1).max(axis=-1)
    margins = np.minimum(qs - q_min, q_max - qs).min()
    # the executed motion: S - 1 steps, per_frame in each frame but the last (where the
    # episode ends); the twist of a frame is its mean over the frame's steps
    steps = done[: S - 1]
    frames_done = steps.reshape(-1, per_frame, 6).mean(axis=1)
    exec_tw = np.vstack([frames_done, np.zeros((1, 6))])
    # the change of the executed twist from frame to frame, from rest before the first
    accel = np.diff(np.vstack([np.zeros((1, 6)), frames_done]), axis=0) / settings.frame_period
    speed = _part_norms_max(steps)
    acceleration = _part_norms_max(accel)
    if outcome == "converged":
        # between two vision frames a mark may have left the image or entered its polygon
        if float(border.min()) < 0.0:
            outcome = "lost"
        elif occlusions and float(occ_all.min()) < 0.0:
            outcome = "occluded"
    metrics = EpisodeMetrics(
        converged=bool(outcome == "converged" and final < settings.converge_px),
        final_error_px=final,
        max_tracking_error_px=float(tracking.max()) if tracks_plan else None,
        min_border_px=float(border.min()),
        min_occlusion_px=tuple(float(v) for v in occ_all.min(axis=0)) if occlusions else (),
        camera_path_ratio=length / straight if straight > 0 else 1.0,
        joint_limit_margin_rad=float(margins),
        duration_s=float(times[-1]),
        max_camera_speed=speed,
        max_camera_acceleration=acceleration,
        filter_active_frames=int(_attribute(controller, "active_frames") or 0),
        replans=0,  # nothing is re-planned during an episode
        remeasured=0,  # new initial images before the plan: set by simulate_scene
        wall_s=time.perf_counter() - wall0,
        outcome=outcome,
        speed_limited_frames=twist_bound,
        acceleration_limited_frames=acc_bound,
        velocity_limit_steps=vel_bound,
        position_limit_steps=pos_bound,
        steps=S,
    )
    return Episode(
        times=times,
        features=features,
        measured=np.array(f_meas),
        reference=reference,
        twists=np.array(f_tw),
        occlusion_px=occ_frames,
        camera_positions=pos,
        q=qs,
        desired=np.asarray(desired, dtype=float),
        outcome=outcome,
        metrics=metrics,
        executed_twists=exec_tw,
    )


def _part_norms_max(twists: np.ndarray) -> tuple[float, float]:
    """The largest norm of the linear and of the angular part of ``twists`` (K, 6); 0 for
    none."""
    lin, ang = (
        float(np.linalg.norm(twists[:, p], axis=1).max(initial=0.0))
        for p in (slice(0, 3), slice(3, 6))
    )
    return lin, ang


def _rate_limited(
    twist: np.ndarray, previous: np.ndarray, dv_max: float, dw_max: float
) -> tuple[np.ndarray, bool]:
    """``twist`` (6,) with its change from ``previous`` limited to ``dv_max`` (m/s, linear
    part) and ``dw_max`` (rad/s, angular part), each part scaled down on its own; and
    whether a part was limited."""
    change = twist - previous
    limited = False
    for part, bound in ((slice(0, 3), dv_max), (slice(3, 6), dw_max)):
        n = float(np.linalg.norm(change[part]))
        if n > bound:
            change[part] *= bound / n
            limited = True
    return (previous + change, True) if limited else (twist, False)
