"""Placing a scene's target in the robot's workspace (``oMstar``) so that the camera poses
of the episode are reachable, with the initial and desired joint configurations.

A scene gives everything in ``F*`` (the desired camera frame), in metres
(``scene-format.md``); the robot needs the placement ``oMstar`` of ``F*`` in its base frame.
The desired camera pose is then ``oMstar`` itself and every other camera pose ``starMc`` of
the episode is ``oMstar * starMc``.

The search is deterministic: a fixed grid of target positions in front of the robot, of
viewing directions of the desired camera and of rolls about it; the target must stand
above the robot's mounting plane (every mark at ``z >= 0`` in the base frame) and the
camera stay 5 cm above it.  A cheap reach test (every
required camera position between 0.25 m and 0.75 m of the shoulder) ranks the candidates;
the best ones are then solved exactly: damped least-squares IK of the initial pose from a
few elbow-up seeds, then IK warm-started along the required poses in order (the path the
robot will follow) up to the desired pose, each solution within ``MAX_JOINT_JUMP`` of the
previous one (no jump to another IK branch).  Self-collisions and collisions with the
target are not modelled.  The first candidate whose whole chain converges
with every configuration at least ``MIN_LIMIT_MARGIN`` from the joint limits and at least
``MIN_SINGULAR`` from a singularity (smallest singular value of ``J_c``) is kept, the best
conditioned of the first few that pass.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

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
#: Reach band of the camera positions around the shoulder (metres).
REACH = (0.2, 0.8)
SHOULDER = np.array([0.0, 0.0, 0.089159])
#: Elbow-up seeds of the IK of the initial pose (rad).
SEEDS = (np.array([0.0, -1.57, 1.57, -1.57, -1.57, 0.0]),
         np.array([0.0, -1.0, 1.8, -2.3, -1.57, 0.0]),
         np.array([0.0, -2.0, 1.2, -0.8, -1.57, 0.0]),
         np.array([0.8, -1.57, 1.57, -1.57, -1.57, 0.0]),
         np.array([-0.8, -1.57, 1.57, -1.57, -1.57, 0.0]))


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
        for az in ((0.0,) if elev == np.pi / 2 else (0.0, np.pi / 4, -np.pi / 4, np.pi / 2,
                                                        -np.pi / 2)):
            directions.append(np.array([np.cos(elev) * np.cos(az),
                                        np.cos(elev) * np.sin(az), -np.sin(elev)]))
    rolls = np.arange(8) * np.pi / 4
    targets = [np.array(p) for p in itertools.product(
        (0.55, 0.4, 0.7, 0.25), (0.0, 0.25, -0.25), (0.15, 0.3, 0.0, 0.45))]
    for p, z, roll in itertools.product(targets, directions, rolls):
        R = _rotation_with_axis(z, roll)
        out.append(pin.SE3(R, p - R @ centroid))
    return out


def place_scene(robot: Robot, points: np.ndarray, star_poses: Sequence[pin.SE3], *,
                max_exact: int = 60, keep: int = 4) -> Placement:
    """A placement of the target for which the camera can go through ``star_poses``.

    points: (n, 3) the marks in ``F*``, metres; star_poses: the camera poses ``starMc`` the
    robot must reach, in order (the first is the initial pose; the desired pose, identity,
    is appended if missing).  Raises :class:`RobotError` if no candidate works.
    """
    poses = list(star_poses)
    if not poses or not poses[-1].isIdentity(1e-12):
        poses.append(pin.SE3.Identity())
    pts = np.asarray(points, dtype=float)
    centroid = pts.mean(axis=0)
    positions = np.array([p.translation for p in poses])  # in F*
    scored = []
    for oMstar in _candidates(centroid):
        marks = pts @ oMstar.rotation.T + oMstar.translation
        if marks[:, 2].min() < MIN_TARGET_HEIGHT:
            continue  # the target stands on the robot's mounting plane, not below it
        world = positions @ oMstar.rotation.T + oMstar.translation
        r = np.linalg.norm(world - SHOULDER, axis=1)
        if r.min() < REACH[0] or r.max() > REACH[1] or world[:, 2].min() < MIN_CAMERA_HEIGHT:
            continue
        # prefer the middle of the band, and cameras in front of the base (x > 0)
        scored.append((np.max(np.abs(r - 0.5)) - 0.1 * np.min(world[:, 0]), len(scored),
                       oMstar))
    scored.sort(key=lambda s: (s[0], s[1]))
    data = robot.create_data()
    passed: list[Placement] = []
    for _, _, oMstar in scored[:max_exact]:
        got = _solve_chain(robot, data, oMstar, poses)
        if got is not None:
            passed.append(got)
            if len(passed) >= keep:
                break
    if not passed:
        raise RobotError(f"no placement of the target makes the {len(poses)} camera poses "
                         f"reachable ({min(len(scored), max_exact)} candidates solved)")
    return max(passed, key=lambda p: p.min_singular)


def _solve_chain(robot: Robot, data: pin.Data, oMstar: pin.SE3,
                 poses: Sequence[pin.SE3]) -> Placement | None:
    for seed in SEEDS:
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
            sig = min(sig, float(np.linalg.svd(robot.camera_jacobian(data, q),
                                               compute_uv=False)[-1]))
            margin = min(margin, robot.limit_margin(q))
            if sig < MIN_SINGULAR or margin < MIN_LIMIT_MARGIN:
                good = False
                break
        if good:
            return Placement(oMstar, q_init, q, sig, margin)
    return None
