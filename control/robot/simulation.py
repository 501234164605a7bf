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

from .kinematics import SerialChain, camera_kinematics, integrate_frame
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
    """The summary of an episode: its first fourteen fields, in order (``converged`` to
    ``remeasured``), are the object ``vsplan simulate --json`` prints.

    converged: the outcome is ``converged`` and the final error is below ``converge_px``;
    final_error_px: the largest mark error to the desired image at the end;
    max_tracking_error_px: the largest mark error to the reference over the frames (None
    without a reference trajectory: classical IBVS); min_border_px, min_occlusion_px (one
    per constraint): the smallest clearances of the true marks along the executed motion
    (1 kHz); camera_path_ratio: the camera center's path length over the straight line;
    joint_limit_margin_rad: the smallest distance to a joint limit; duration_s: the last
    frame's time; wall_s: the wall-clock seconds of the episode; max_camera_speed,
    max_camera_acceleration: (linear, angular) of the executed camera twist;
    filter_active_frames: frames a safety filter changed; replans: always 0 (nothing is
    re-planned during an episode); remeasured: new initial images taken at rest before the
    plan (set by ``servoing.simulate_scene``); outcome: converged | lost | occluded |
    timeout; speed_limited_frames, acceleration_limited_frames: frames at the Cartesian
    speed and acceleration limits; velocity_limit_steps, position_limit_steps: 1 kHz steps
    at a joint velocity or position limit; steps: the 1 kHz steps recorded."""

    converged: bool
    final_error_px: float
    max_tracking_error_px: float | None
    min_border_px: float
    min_occlusion_px: tuple[float, ...]
    camera_path_ratio: float
    joint_limit_margin_rad: float
    duration_s: float
    wall_s: float
    max_camera_speed: tuple[float, float]
    max_camera_acceleration: tuple[float, float]
    filter_active_frames: int
    replans: int
    remeasured: int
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
    loop = _EpisodeLoop(
        robot, placement, controller, camera, points, desired, occlusions, settings, reference_end
    )
    loop.run()
    return _episode_of(loop, tracks_plan, wall0)


class _EpisodeLoop:
    """One episode while it runs: the 1 kHz joint integration (:meth:`run`) and, every
    ``frame_period``, the vision frame (:meth:`_frame`: the image, the checks that end the
    episode, the twist held until the next frame).  What it records: per step ``qs`` (the
    joint positions), ``homog`` (``oMc``), ``done`` (the executed camera twist); per frame
    ``f_t``, ``f_true``, ``f_meas``, ``f_ref``, ``f_tw``; the counters of the limits that
    bound; ``outcome``; ``step``: the last step's index."""

    def __init__(
        self,
        robot: Robot,
        placement: Placement,
        controller: Controller,
        camera: Camera,
        points: np.ndarray,
        desired: np.ndarray,
        occlusions: list[OcclusionConstraint],
        settings: SimulationSettings,
        reference_end: float,
    ) -> None:
        self.robot, self.controller, self.settings = robot, controller, settings
        self.camera, self.points, self.desired = camera, points, desired
        self.occlusions, self.reference_end = occlusions, reference_end
        self.rng = np.random.default_rng(settings.seed)
        self.dt = 1.0 / settings.rate_hz
        self.per_frame = max(1, round(settings.frame_period * settings.rate_hz))
        self.t_end = min(reference_end + settings.hold_s, settings.max_time_s)
        max_steps = int(math.ceil(self.t_end * settings.rate_hz)) + self.per_frame + 1
        starMo = placement.oMstar.inverse()
        self.Rso, self.tso = starMo.rotation, starMo.translation
        self.q_initial = placement.q_initial.copy()
        self.qs = np.empty((max_steps, robot.model.nq))
        self.homog = np.empty((max_steps, 4, 4))  # oMc at every step
        self.done = np.empty((max_steps, 6))  # the executed camera twist of every step
        self.f_t: list[float] = []
        self.f_true: list[np.ndarray] = []
        self.f_meas: list[np.ndarray] = []
        self.f_ref: list[np.ndarray] = []
        self.f_tw: list[np.ndarray] = []
        self.vel_bound = self.pos_bound = self.twist_bound = self.acc_bound = 0
        if settings.max_acceleration is not None:
            self.dv_max = settings.max_acceleration[0] * settings.frame_period
            self.dw_max = settings.max_acceleration[1] * settings.frame_period
        self.commanded = np.zeros(6)  # the previous frame's twist: at rest before the start
        self.previous: np.ndarray | None = None  # the previous frame's measured image
        self.outcome, self.twist, self.step, self.settled = "timeout", np.zeros(6), 0, 0
        self.settle_frames = max(1, round(0.2 / settings.frame_period))
        self.q_mid = 0.5 * (robot.q_max + robot.q_min)
        self.q_half = 0.5 * (robot.q_max - robot.q_min)
        self.reach = robot.v_max * (self.per_frame + 1) * self.dt  # a joint's most in a frame
        self.near_limit = True
        self.geometry = OcclusionGeometry(occlusions) if occlusions else None

    def run(self) -> None:
        """Integrate the joints at ``rate_hz`` from ``q_initial`` until a frame ends the
        episode: ``q̇ = J_c⁺ T_c`` (damped least squares), scaled to the velocity limits,
        ``q`` clamped to the position limits -- a vision frame's steps in one compiled call
        (:mod:`.kinematics`) on a serial chain of revolute joints, else the Pinocchio loop
        (:meth:`run_pinocchio`, the definition)."""
        chain = SerialChain.of(self.robot.model, self.robot.camera_frame)
        if chain is None:
            self.run_pinocchio()
            return
        settings, dt, per_frame = self.settings, self.dt, self.per_frame
        qs, homog, done = self.qs, self.homog, self.done
        q_min, q_max, q_mid, q_half = self.robot.q_min, self.robot.q_max, self.q_mid, self.q_half
        inv_vmax = 1.0 / self.robot.v_max
        damping2 = float(settings.damping**2)
        pl, axes, tool = chain.placements, chain.axes, chain.tool
        M, J = np.empty((4, 4)), np.empty((6, len(chain.axes)))
        counts = np.zeros(2, dtype=np.int64)
        q, step = np.array(self.q_initial, dtype=float), 0
        while True:
            camera_kinematics(pl, axes, tool, q, M, J)
            homog[step], qs[step] = M, q
            if self._frame(step * dt, homog[step], q):
                break
            q = integrate_frame(
                pl,
                axes,
                tool,
                q,
                J,
                np.asarray(self.twist, dtype=float),
                per_frame,
                dt,
                float(settings.rate_hz),
                damping2,
                inv_vmax,
                self.near_limit,
                q_min,
                q_max,
                q_mid,
                q_half,
                step,
                qs,
                homog,
                done,
                counts,
            )
            step += per_frame
        self.step, self.vel_bound, self.pos_bound = step, int(counts[0]), int(counts[1])

    def run_pinocchio(self) -> None:
        """:meth:`run` with Pinocchio's kinematics and numpy, one step at a time (any
        model; the reference of the compiled integration in the tests)."""
        settings, dt, per_frame = self.settings, self.dt, self.per_frame
        model, data, fid = self.robot.model, self.robot.create_data(), self.robot.camera_frame
        qs, homog, done = self.qs, self.homog, self.done
        q_min, q_max, q_mid, q_half = self.robot.q_min, self.robot.q_max, self.q_mid, self.q_half
        inv_vmax = 1.0 / self.robot.v_max
        dposv, damp = lapack.dposv, settings.damping**2 * np.eye(model.nv)
        joint_jacobians, frame_placement = pin.computeJointJacobians, pin.updateFramePlacement
        frame_jacobian, LOCAL = pin.getFrameJacobian, pin.LOCAL
        q, step, twist, near_limit = self.q_initial.copy(), 0, self.twist, self.near_limit
        vel_bound = pos_bound = 0
        while True:
            # robot.camera_kinematics, inlined
            joint_jacobians(model, data, q)
            homog[step] = M = frame_placement(model, data, fid).homogeneous
            J = frame_jacobian(model, data, fid, LOCAL)
            qs[step] = q
            if step % per_frame == 0:
                if self._frame(step * dt, M, q):
                    break
                twist, near_limit = self.twist, self.near_limit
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
        self.step, self.vel_bound, self.pos_bound = step, vel_bound, pos_bound

    def _frame(self, t: float, M: np.ndarray, q: np.ndarray) -> bool:
        """The vision frame at ``t``, the camera at ``oMc = M`` (4x4) and the joints at
        ``q``: the true and the measured image, the reference; True when the episode ends
        here (:meth:`_end`, a zero twist recorded), else the twist to hold
        (:meth:`_command`) and whether a joint may reach its limit before the next frame."""
        settings = self.settings
        R = self.Rso @ M[:3, :3]
        p = self.Rso @ M[:3, 3] + self.tso
        px, depth = _true_pixels(self.camera, self.points, R, p)
        noisy = (
            px + self.rng.normal(0.0, settings.noise_px, px.shape) if settings.noise_px > 0 else px
        )
        previous = self.previous
        seen = previous if (settings.latency_frames and previous is not None) else noisy
        self.previous = noisy
        self.f_t.append(t)
        self.f_true.append(px)
        self.f_meas.append(seen)
        self.f_ref.append(self.controller.reference(t))
        outcome = self._end(t, px, depth)
        if outcome is not None:
            self.f_tw.append(np.zeros(6))
            self.outcome = outcome
            return True
        self.near_limit = bool((np.abs(q - self.q_mid) > self.q_half - self.reach).any())
        self.twist = self._command(t, seen)
        self.f_tw.append(self.twist)
        return False

    def _end(self, t: float, px: np.ndarray, depth: np.ndarray) -> str | None:
        """How the true image ``px`` (depths ``depth``) at ``t`` ends the episode: ``lost``
        (a mark out of the image or behind the camera), ``occluded`` (a mark inside its
        polygon: hidden), ``converged`` (within ``converge_px`` of the desired image after
        the reference's end, for ``settle_frames`` frames), ``timeout``; None: it goes on."""
        u, v = px[:, 0], px[:, 1]
        # the smallest of border_clearances(px, W, H), without its (n, 4) array
        border = min(u.min(), v.min(), self.camera.width - u.max(), self.camera.height - v.max())
        if np.any(depth <= 0) or border < 0:
            return "lost"
        if self.geometry is not None and np.min(self.geometry.distances(px)) < 0:
            return "occluded"
        err = float(np.max(np.linalg.norm(px - self.desired, axis=1)))
        if t >= self.reference_end and err < self.settings.converge_px:
            self.settled += 1
            if self.settled >= self.settle_frames:
                return "converged"
        else:
            self.settled = 0
        return "timeout" if t >= self.t_end else None

    def _command(self, t: float, seen: np.ndarray) -> np.ndarray:
        """The controller's twist for the image ``seen`` (taken a latency earlier than
        ``t``), within the Cartesian speed limits and, with ``max_acceleration``, the change
        from the previous frame's twist."""
        settings = self.settings
        t_image = max(0.0, t - settings.latency_frames * settings.frame_period)
        twist = self.controller.twist(t, seen, t_image)
        scale = max(
            np.linalg.norm(twist[:3]) / settings.max_linear,
            np.linalg.norm(twist[3:]) / settings.max_angular,
        )
        if scale > 1.0:
            twist = twist / scale
            self.twist_bound += 1
        if settings.max_acceleration is not None:
            twist, limited = _rate_limited(twist, self.commanded, self.dv_max, self.dw_max)
            self.acc_bound += limited
        self.commanded = twist
        return twist


@dataclass(frozen=True)
class _Motion:
    """The executed motion at 1 kHz (S steps): ``qs`` (S, nq) rad; ``positions`` (S, 3)
    the camera center in F*, meters; ``border`` (S,) the smallest border clearance of the
    true marks, pixels; ``occlusion`` (S, K) their occlusion distances, pixels."""

    qs: np.ndarray
    positions: np.ndarray
    border: np.ndarray
    occlusion: np.ndarray


def _motion_of(loop: _EpisodeLoop) -> _Motion:
    """The constraints along the executed motion of ``loop``, at 1 kHz."""
    S = loop.step + 1
    rot = np.einsum("ij,sjk->sik", loop.Rso, loop.homog[:S, :3, :3])  # starMc = starMo oMc
    pos = loop.homog[:S, :3, 3] @ loop.Rso.T + loop.tso
    px_all, _ = _true_pixels(loop.camera, loop.points, rot, pos)
    border = border_clearances(px_all, loop.camera.width, loop.camera.height).min(axis=(-1, -2))
    occlusions = loop.occlusions
    occ_all = occlusion_distances(px_all, occlusions) if occlusions else np.zeros((S, 0))
    return _Motion(loop.qs[:S], pos, border, occ_all)


def _executed_twists(
    loop: _EpisodeLoop,
) -> tuple[np.ndarray, tuple[float, float], tuple[float, float]]:
    """The executed twist of each frame (F, 6: the mean over its steps; the last frame,
    where the episode ends, has none: zero), and the largest (linear, angular) speed of the
    steps and change of the frames' twists (from rest before the first) per second."""
    # S - 1 steps, per_frame in each frame but the last
    steps = loop.done[: loop.step]
    frames_done = steps.reshape(-1, loop.per_frame, 6).mean(axis=1)
    exec_tw = np.vstack([frames_done, np.zeros((1, 6))])
    accel = np.diff(np.vstack([np.zeros((1, 6)), frames_done]), axis=0) / loop.settings.frame_period
    return exec_tw, _part_norms_max(steps), _part_norms_max(accel)


def _episode_of(loop: _EpisodeLoop, tracks_plan: bool, wall0: float) -> Episode:
    """The :class:`Episode` ``loop`` ran and its :class:`EpisodeMetrics` (``wall0``: the
    wall clock at the start)."""
    settings, occlusions, desired = loop.settings, loop.occlusions, loop.desired
    motion = _motion_of(loop)
    times = np.array(loop.f_t)
    features = np.array(loop.f_true)
    reference = np.array(loop.f_ref)
    occ_frames = (
        occlusion_distances(features, occlusions) if occlusions else np.zeros((len(times), 0))
    )
    # the camera center's path length over the straight line between its two ends
    pos = motion.positions
    straight = float(np.linalg.norm(pos[-1] - pos[0]))
    length = float(np.sum(np.linalg.norm(np.diff(pos, axis=0), axis=1)))
    final = float(np.max(np.linalg.norm(features[-1] - desired, axis=1)))
    tracking = np.linalg.norm(features - reference, axis=-1).max(axis=-1)
    q_min, q_max = loop.robot.q_min, loop.robot.q_max
    margins = np.minimum(motion.qs - q_min, q_max - motion.qs).min()
    exec_tw, speed, acceleration = _executed_twists(loop)
    outcome = loop.outcome
    if outcome == "converged":
        # between two vision frames a mark may have left the image or entered its polygon
        if float(motion.border.min()) < 0.0:
            outcome = "lost"
        elif occlusions and float(motion.occlusion.min()) < 0.0:
            outcome = "occluded"
    metrics = EpisodeMetrics(
        converged=bool(outcome == "converged" and final < settings.converge_px),
        final_error_px=final,
        max_tracking_error_px=float(tracking.max()) if tracks_plan else None,
        min_border_px=float(motion.border.min()),
        min_occlusion_px=(
            tuple(float(v) for v in motion.occlusion.min(axis=0)) if occlusions else ()
        ),
        camera_path_ratio=length / straight if straight > 0 else 1.0,
        joint_limit_margin_rad=float(margins),
        duration_s=float(times[-1]),
        wall_s=time.perf_counter() - wall0,
        max_camera_speed=speed,
        max_camera_acceleration=acceleration,
        filter_active_frames=int(_attribute(loop.controller, "active_frames") or 0),
        replans=0,  # nothing is re-planned during an episode
        remeasured=0,  # new initial images before the plan: set by simulate_scene
        outcome=outcome,
        speed_limited_frames=loop.twist_bound,
        acceleration_limited_frames=loop.acc_bound,
        velocity_limit_steps=loop.vel_bound,
        position_limit_steps=loop.pos_bound,
        steps=loop.step + 1,
    )
    return Episode(
        times=times,
        features=features,
        measured=np.array(loop.f_meas),
        reference=reference,
        twists=np.array(loop.f_tw),
        occlusion_px=occ_frames,
        camera_positions=pos,
        q=motion.qs,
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
