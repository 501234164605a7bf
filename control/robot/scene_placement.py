"""Placing a scene's target in the robot's workspace (``oMstar``) so that the camera poses
of the episode are reachable, with the initial and desired joint configurations.

A scene gives everything in ``F*`` (the desired camera frame), in meters
(``scene-format.md``); the robot needs the placement ``oMstar`` of ``F*`` in its base frame.
The desired camera pose is then ``oMstar`` itself and every other camera pose ``starMc`` of
the episode is ``oMstar * starMc``.

The search is deterministic: a fixed grid of target positions in front of the robot, of
viewing directions of the desired camera and of rolls about it; the target must stand
above the robot's mounting plane (every mark at ``z >= 0`` in the base frame) and the
camera stay 5 cm above it.  A cheap reach test (every required camera position within the
:data:`REACH` band, 0.2 m to 0.8 m, of the shoulder) ranks the candidates; the best ones
are then solved exactly: damped least-squares IK of the initial pose from a few elbow-up
seeds, then IK warm-started along the required poses in order (the path the robot will
follow) up to the desired pose, each solution within ``MAX_JOINT_JUMP`` of the previous one
(no jump to another IK branch).  Self-collisions, collisions with the target and with the
mounting plane (the links may pass below it; only the marks and the camera are kept above
it) are not modeled.  The first candidate whose whole chain converges with every configuration at
least ``MIN_LIMIT_MARGIN`` from the joint limits and at least ``MIN_SINGULAR`` from a
singularity (smallest singular value of ``J_c``) is kept, the best conditioned of the first
few that pass.

**Fallback** (only when no grid candidate passes, so a placement the grid finds is never
changed).  The camera-position band is blind to the orientation of the camera: a wide path
(camera 1.2--1.35 m from the target, spanning ~0.8 m) can pass it everywhere with the arm
over-stretched or through the wrist singularity.  The fallback uses the UR arm's own
geometry instead (read from the model: ``shoulder_pan``, two parallel-axis links and the
wrist offsets; skipped for another kinematic structure).  Every camera pose fixes the
``wrist_3`` frame; for each of the four IK branches that cannot change along a
singularity-free path (shoulder left/right, wrist flipped or not) this gives in closed form
the shoulder pan angle, the sine of the wrist angle ``q5`` and the distance ``rho`` in the
arm's plane from the shoulder-lift axis to the ``wrist_1`` axis, which the two links must
span.  The placement ``oMstar`` (translation and rotation, 6 parameters) is optimized with
scipy's SLSQP to maximize the smallest of the kinematic margins over the path -- stretch
``a2 + a3 - rho``, fold ``rho - rho_fold`` (elbow at its limit less ``MIN_LIMIT_MARGIN``),
shoulder ``h - d4`` (distance of the wrist from the pan axis) and ``WRIST_WEIGHT * |sin
q5|`` -- under the two height constraints, from the :data:`FALLBACK_STARTS` best grid
candidates of each branch (ranked by the same margin).  The optimized placements with a
positive margin are then checked exactly like the grid's (same IK chain and checks; seeds
on the optimized branch first, then :data:`SEEDS`), and the best conditioned of the first
``keep`` that pass is kept.  No randomness: the same inputs give the same placement.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike
from scipy.optimize import minimize

from .robot import Robot, RobotError, inverse_kinematics

#: Joint configurations must stay this far (rad) from the position limits.
MIN_LIMIT_MARGIN = 0.2
#: ... and have the camera Jacobian's smallest singular value at least this.
MIN_SINGULAR = 0.02
#: Lowest height (m, base frame) of a mark, and of the camera: above the mounting plane.
MIN_TARGET_HEIGHT = 0.0
MIN_CAMERA_HEIGHT = 0.05
#: Largest joint change (rad) between the IK solutions of two consecutive poses of the
#: checked path: more means the IK jumped to another branch.
MAX_JOINT_JUMP = 0.5
#: Reach band of the camera positions around the shoulder (meters).
REACH = (0.2, 0.8)
SHOULDER = np.array([0.0, 0.0, 0.089159])
#: Elbow-up seeds of the IK of the initial pose (rad).
SEEDS = (
    np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0]),
    np.array([0.0, -1.0, 1.8, -2.3, -1.57, 0.0]),
    np.array([0.0, -2.0, 1.2, -0.8, -1.57, 0.0]),
    np.array([0.8, -1.57, 1.57, -1.57, -1.57, 0.0]),
    np.array([-0.8, -1.57, 1.57, -1.57, -1.57, 0.0]),
)
#: Fallback: meters of kinematic margin one unit of ``|sin q5|`` is worth.
WRIST_WEIGHT = 0.3
#: Fallback: optimizations started from the best grid candidates of each IK branch.
FALLBACK_STARTS = 3
#: Fallback: the optimized heights keep this much (m) above the minimum ones.
HEIGHT_BUFFER = 1e-3
#: Fallback: tolerance (m, and on rotation entries) of the test of the UR structure.
ARM_TOL = 1e-6
#: The four IK branches (shoulder side, sign of ``sin q5``) of the fallback.
BRANCHES = ((1, 1), (1, -1), (-1, 1), (-1, -1))


@dataclass(frozen=True)
class Placement:
    """oMstar: ``F*`` in the robot base; q_initial, q_desired: (nq,) rad, the IK solutions
    at the initial and desired camera poses along the checked chain; min_singular: smallest
    singular value of ``J_c`` along it; limit_margin: rad."""

    oMstar: pin.SE3
    q_initial: np.ndarray
    q_desired: np.ndarray
    min_singular: float
    limit_margin: float


def _rotation_with_axis(z: np.ndarray, roll: float) -> np.ndarray:
    """A rotation whose third column is ``z``, rolled by ``roll`` about it."""
    z = z / np.linalg.norm(z)
    helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    return np.column_stack([c * x + s * y, -s * x + c * y, z])


def _candidates(centroid: np.ndarray) -> list[pin.SE3]:
    """Candidate ``oMstar`` placements: target centroid on a grid in front of the robot,
    the desired camera looking at it from one of several directions and rolls."""
    out = []
    directions = []
    for elev in (np.pi / 2, np.pi / 3, np.pi / 6, 0.0):
        for az in (
            (0.0,) if elev == np.pi / 2 else (0.0, np.pi / 4, -np.pi / 4, np.pi / 2, -np.pi / 2)
        ):
            directions.append(
                np.array([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), -np.sin(elev)])
            )
    rolls = np.arange(8) * np.pi / 4
    targets = [
        np.array(p)
        for p in itertools.product(
            (0.55, 0.4, 0.7, 0.25), (0.0, 0.25, -0.25), (0.15, 0.3, 0.0, 0.45)
        )
    ]
    for p, z, roll in itertools.product(targets, directions, rolls):
        R = _rotation_with_axis(z, roll)
        out.append(pin.SE3(R, p - R @ centroid))
    return out


def place_scene(
    robot: Robot,
    points: np.ndarray,
    star_poses: Sequence[pin.SE3],
    *,
    max_exact: int = 60,
    keep: int = 4,
) -> Placement:
    """A placement of the target for which the camera can go through ``star_poses``.

    points: (n, 3) the marks in ``F*``, meters; star_poses: the camera poses ``starMc`` the
    robot must reach, in order (the first is the initial pose; the desired pose, identity,
    is appended if missing).  The grid is tried first; only when none of its candidates
    passes, the optimized fallback (module docstring).  Raises :class:`RobotError` if
    neither finds a placement.
    """
    poses = list(star_poses)
    if not poses or not poses[-1].isIdentity(1e-12):
        poses.append(pin.SE3.Identity())
    pts = np.asarray(points, dtype=float)
    centroid = pts.mean(axis=0)
    positions = np.array([p.translation for p in poses])  # in F*
    grid = _candidates(centroid)
    scored: list[tuple[float, int, pin.SE3]] = []
    for oMstar in grid:
        marks = pts @ oMstar.rotation.T + oMstar.translation
        if marks[:, 2].min() < MIN_TARGET_HEIGHT:
            continue  # the target stands on the robot's mounting plane, not below it
        world = positions @ oMstar.rotation.T + oMstar.translation
        r = np.linalg.norm(world - SHOULDER, axis=1)
        if r.min() < REACH[0] or r.max() > REACH[1] or world[:, 2].min() < MIN_CAMERA_HEIGHT:
            continue
        # prefer the middle of the band, and cameras in front of the base (x > 0)
        scored.append((np.max(np.abs(r - 0.5)) - 0.1 * np.min(world[:, 0]), len(scored), oMstar))
    scored.sort(key=lambda s: (s[0], s[1]))
    data = robot.create_data()
    passed: list[Placement] = []
    for _, _, oMstar in scored[:max_exact]:
        got = _solve_chain(robot, data, oMstar, poses)
        if got is not None:
            passed.append(got)
            if len(passed) >= keep:
                break
    fallback = "the optimized fallback found none"
    if not passed:
        arm = _arm_geometry(robot)
        if arm is None:
            fallback = "no optimized fallback: the robot is not a UR-type arm"
        else:
            passed = _fallback(robot, arm, data, pts, poses, grid, keep)
    if not passed:
        raise RobotError(
            f"no placement of the target makes the {len(poses)} camera poses "
            f"reachable ({min(len(scored), max_exact)} candidates solved; {fallback})"
        )
    return max(passed, key=lambda p: p.min_singular)


def _solve_chain(
    robot: Robot,
    data: pin.Data,
    oMstar: pin.SE3,
    poses: Sequence[pin.SE3],
    seeds: Sequence[np.ndarray] = SEEDS,
) -> Placement | None:
    for seed in seeds:
        q, ok = inverse_kinematics(robot, oMstar * poses[0], seed, data=data, tol=1e-8)
        if not ok:
            continue
        q_init, sig, margin, good = q, np.inf, robot.limit_margin(q), True
        for pose in poses:
            q_prev = q
            q, ok = inverse_kinematics(robot, oMstar * pose, q, data=data, tol=1e-8)
            if not ok or np.max(np.abs(q - q_prev)) > MAX_JOINT_JUMP:
                good = False
                break
            sig = min(
                sig, float(np.linalg.svd(robot.camera_jacobian(data, q), compute_uv=False)[-1])
            )
            margin = min(margin, robot.limit_margin(q))
            if sig < MIN_SINGULAR or margin < MIN_LIMIT_MARGIN:
                good = False
                break
        if good:
            return Placement(oMstar, q_init, q, sig, margin)
    return None


# --- fallback: optimized placement on the UR arm's geometry ---------------------------


@dataclass(frozen=True)
class _ArmGeometry:
    """The UR arm read from the model (meters).  pan: origin of ``shoulder_pan`` in the
    base; lateral: offset (``d4``) of the ``wrist_2`` axis from the pan axis along the
    normal ``y_arm`` of the arm's plane; wrist2: offset of the ``wrist_3`` origin along the
    ``wrist_2`` axis; upper, fore: the two link lengths; rho_fold: the smallest in-plane
    reach, the elbow ``MIN_LIMIT_MARGIN`` inside its limit; cMw: the ``wrist_3`` frame in
    the camera frame; w_axis: the ``wrist_3`` axis in its own frame."""

    pan: np.ndarray
    lateral: float
    wrist2: float
    upper: float
    fore: float
    rho_fold: float
    cMw: pin.SE3
    w_axis: np.ndarray


def _arm_geometry(robot: Robot) -> _ArmGeometry | None:
    """The UR geometry of ``robot``, or None when its kinematic structure is not the UR's:
    a pan about the base z axis, three parallel axes normal to it (shoulder lift, elbow,
    wrist 1) with both links along their frames' z, the ``wrist_2`` axis normal to them
    and offset from ``wrist_1`` along them only, the ``wrist_3`` axis normal to ``wrist_2``
    and offset along it only, the camera on ``wrist_3``."""
    model = robot.model
    kinds = ["JointModelRZ", "JointModelRY", "JointModelRY", "JointModelRY", "JointModelRZ"]
    axes = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2}
    if model.njoints != 7 or model.nq != 6:
        return None
    names = [model.joints[j].shortname() for j in range(1, 7)]
    if names[:5] != kinds or names[5] not in axes:
        return None
    R = [np.asarray(model.jointPlacements[j].rotation) for j in range(7)]
    t = [np.asarray(model.jointPlacements[j].translation) for j in range(7)]
    w_axis = np.eye(3)[axes[names[5]]]
    tol = ARM_TOL

    def near(a: ArrayLike, b: ArrayLike) -> bool:
        return bool(np.all(np.abs(np.asarray(a) - np.asarray(b)) <= tol))

    ok = (
        all(model.parents[j] == j - 1 for j in range(1, 7))  # a serial chain
        and near(R[1], np.eye(3))
        and all(near(R[j][:, 1], [0.0, 1.0, 0.0]) for j in (2, 3, 4))
        and near(R[3], np.eye(3))  # the elbow is straight at q3 = 0 (rho_fold assumes it)
        and near(R[5][1, 2], 0.0)  # the wrist_2 axis is normal to y_arm
        and near((R[6] @ w_axis)[2], 0.0)  # the wrist_3 axis is normal to wrist_2's
        and near(t[2][[0, 2]], 0.0)
        and near([t[3][0], t[4][0]], 0.0)
        and near(t[5][[0, 2]], 0.0)
        and near(t[6][:2], 0.0)
        and model.frames[robot.camera_frame].parentJoint == 6
    )
    if not ok:
        return None
    upper, fore = float(t[3][2]), float(t[4][2])
    elbow = float(np.clip(min(-robot.q_min[2], robot.q_max[2]) - MIN_LIMIT_MARGIN, 0, np.pi))
    return _ArmGeometry(
        pan=t[1].astype(float),
        lateral=float(t[2][1] + t[3][1] + t[4][1] + t[5][1]),
        wrist2=float(t[6][2]),
        upper=abs(upper),
        fore=abs(fore),
        rho_fold=float(np.sqrt(upper**2 + fore**2 + 2.0 * upper * fore * np.cos(elbow))),
        cMw=model.frames[robot.camera_frame].placement.inverse(),
        w_axis=w_axis,
    )


def _branch_kinematics(
    arm: _ArmGeometry, wrist: np.ndarray, axis: np.ndarray, branch: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """For ``wrist_3`` origins ``wrist`` (..., 3) and axes ``axis`` (..., 3) in the base:
    ``(rho, h, sin5, q1)`` on the IK branch ``(shoulder side, sign of sin q5)`` -- the
    in-plane distance from the shoulder-lift axis to the ``wrist_1`` axis, the distance of
    the wrist from the pan axis, ``|sin q5|``, and the pan angle (rad)."""
    rel = wrist - arm.pan
    h = np.hypot(rel[..., 0], rel[..., 1])
    # the wrist_2 axis is normal to y_arm, so y_arm . wrist = lateral fixes q1
    a = np.arcsin(np.clip(arm.lateral / np.maximum(h, 1e-12), -1.0, 1.0))
    q1 = np.arctan2(rel[..., 1], rel[..., 0]) - (a if branch[0] > 0 else np.pi - a)
    y_arm = np.stack([-np.sin(q1), np.cos(q1), np.zeros_like(q1)], axis=-1)
    normal = np.cross(y_arm, axis)  # along the wrist_2 axis (normal to y_arm and axis)
    sin5 = np.linalg.norm(normal, axis=-1)
    z2 = branch[1] * normal / np.maximum(sin5, 1e-12)[..., None]
    d = rel - arm.wrist2 * z2  # the wrist_1 axis, and the shoulder-lift one at rel = 0
    d_plane = d - np.sum(d * y_arm, axis=-1)[..., None] * y_arm
    return np.linalg.norm(d_plane, axis=-1), h, sin5, q1


def _kinematic_margins(
    arm: _ArmGeometry, wrist: np.ndarray, axis: np.ndarray, branch: tuple[int, int]
) -> np.ndarray:
    """(..., 4 n) the margins (m) of :func:`_branch_kinematics` over the n poses: stretch,
    fold, shoulder singularity, wrist singularity (weighted)."""
    rho, h, sin5, _ = _branch_kinematics(arm, wrist, axis, branch)
    return np.concatenate(
        [
            arm.upper + arm.fore - rho,
            rho - arm.rho_fold,
            h - arm.lateral,
            WRIST_WEIGHT * sin5,
        ],
        axis=-1,
    )


def _fallback(
    robot: Robot,
    arm: _ArmGeometry,
    data: pin.Data,
    pts: np.ndarray,
    poses: Sequence[pin.SE3],
    grid: Sequence[pin.SE3],
    keep: int,
) -> list[Placement]:
    """The placements of the optimized fallback that pass the exact checks (at most
    ``keep``; empty when none does); arm: the robot's UR geometry; grid: the grid's
    candidate placements (the starts are the best of them per branch)."""
    star_w = [p * arm.cMw for p in poses]
    w_pos = np.array([m.translation for m in star_w])  # wrist_3 origins in F*
    w_axis = np.array([m.rotation @ arm.w_axis for m in star_w])
    cams = np.array([p.translation for p in poses])

    # starts: the grid candidates, ranked per branch by their smallest margin
    rots = np.array([c.rotation for c in grid])
    trans = np.array([c.translation for c in grid])
    world_w = np.einsum("kij,nj->kni", rots, w_pos) + trans[:, None, :]
    world_a = np.einsum("kij,nj->kni", rots, w_axis)
    heights = np.minimum(
        (np.einsum("kj,nj->kn", rots[:, 2], pts) + trans[:, None, 2]).min(axis=1)
        - MIN_TARGET_HEIGHT,
        (np.einsum("kj,nj->kn", rots[:, 2], cams) + trans[:, None, 2]).min(axis=1)
        - MIN_CAMERA_HEIGHT,
    )
    starts = []
    for branch in BRANCHES:
        score = np.minimum(_kinematic_margins(arm, world_w, world_a, branch).min(axis=1), heights)
        for k in np.argsort(-score, kind="stable")[:FALLBACK_STARTS]:
            starts.append((branch, grid[int(k)]))

    results = []
    for i, (branch, start) in enumerate(starts):
        margin, oMstar = _optimize(arm, start, branch, w_pos, w_axis, pts, cams)
        marks = pts @ oMstar.rotation.T + oMstar.translation
        world = cams @ oMstar.rotation.T + oMstar.translation
        if (
            margin > 0.0
            and marks[:, 2].min() >= MIN_TARGET_HEIGHT
            and world[:, 2].min() >= MIN_CAMERA_HEIGHT
        ):
            results.append((-margin, i, branch, oMstar))
    results.sort(key=lambda r: (r[0], r[1]))

    passed: list[Placement] = []
    for _, _, branch, oMstar in results:
        got = _solve_chain(
            robot, data, oMstar, poses, _branch_seeds(arm, oMstar * poses[0], branch)
        )
        if got is not None:
            passed.append(got)
            if len(passed) >= keep:
                break
    return passed


def _optimize(
    arm: _ArmGeometry,
    start: pin.SE3,
    branch: tuple[int, int],
    w_pos: np.ndarray,
    w_axis: np.ndarray,
    pts: np.ndarray,
    cams: np.ndarray,
) -> tuple[float, pin.SE3]:
    """SLSQP from ``start``: the ``oMstar`` maximizing the smallest kinematic margin on
    ``branch`` with the marks and cameras above their minimum heights; returns ``(margin,
    oMstar)``.  Variables: translation, rotation vector applied on the right of the start's
    rotation, and the margin."""
    R0 = start.rotation

    def placement(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return R0 @ pin.exp3(y[3:6]), y[:3]

    def margins(y: np.ndarray) -> np.ndarray:
        R, t = placement(y)
        return _kinematic_margins(arm, w_pos @ R.T + t, w_axis @ R.T, branch)

    def heights(y: np.ndarray) -> np.ndarray:
        R, t = placement(y)
        return np.concatenate(
            [
                pts @ R[2] + t[2] - MIN_TARGET_HEIGHT - HEIGHT_BUFFER,
                cams @ R[2] + t[2] - MIN_CAMERA_HEIGHT - HEIGHT_BUFFER,
            ]
        )

    y0 = np.concatenate([start.translation, np.zeros(3), [0.0]])
    y0[6] = margins(y0).min()
    res = minimize(
        lambda y: -y[6],
        y0,
        jac=lambda y: -np.eye(7)[6],
        method="SLSQP",
        constraints=[
            {"type": "ineq", "fun": lambda y: margins(y) - y[6]},
            {"type": "ineq", "fun": heights},
        ],
        options={"maxiter": 200, "ftol": 1e-9},
    )
    R, t = placement(res.x)
    oMstar = pin.SE3(R, np.array(t))
    return float(margins(res.x).min()), oMstar


def _branch_seeds(arm: _ArmGeometry, oMc: pin.SE3, branch: tuple[int, int]) -> list[np.ndarray]:
    """IK seeds of the initial camera pose ``oMc`` on ``branch`` (the closed-form pan angle
    and sign of ``q5`` in the elbow-up shapes of :data:`SEEDS`), then :data:`SEEDS`."""
    oMw = oMc * arm.cMw
    _, _, _, q1 = _branch_kinematics(
        arm, oMw.translation[None], (oMw.rotation @ arm.w_axis)[None], branch
    )
    pan = float(np.angle(np.exp(1j * q1[0])))
    out = []
    for seed in SEEDS[:3]:
        q = seed.copy()
        q[0] = pan
        q[4] = branch[1] * abs(q[4])
        out.append(q)
    return [*out, *SEEDS]
