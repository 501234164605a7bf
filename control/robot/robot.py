"""The simulated eye-in-hand robot: the UR5 of ``example-robot-data`` with a camera on ``tool0``.

Pinocchio's Model/Data split: :func:`load_ur5` builds the model once (a frozen
:class:`Robot`; :func:`ur5`: the default one, built once per process); every episode makes
its own ``data = robot.model.createData()``.

Frames (Pinocchio's ``aMb`` = placement of b in a): ``o`` the robot base (world), ``c`` the
camera.  The camera follows the pinhole convention of ``scene-format.md`` (+z along the
optical axis, +x right, +y down).  By default it sits 5 cm in front of the flange, its
optical axis along ``tool0``'s z axis: ``tool0Mc = SE3(I, [0, 0, 0.05])``.

The URDF is read offline from the installed ``example-robot-data`` package (the
``ur5_robot.urdf`` of its ``ur_description``); only kinematics is used, no meshes.
"""

from __future__ import annotations

import importlib.metadata
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import pinocchio as pin
from scipy.linalg import lapack

#: Default hand-eye placement ``tool0Mc``: 5 cm along the flange axis, same orientation.
DEFAULT_HAND_EYE = pin.SE3(np.eye(3), np.array([0.0, 0.0, 0.05]))
CAMERA_FRAME = "camera"


class RobotError(RuntimeError):
    """The robot model cannot be loaded, or a pose cannot be reached."""


@lru_cache(maxsize=1)
def ur5_urdf_path() -> Path:
    """The path of ``ur5_robot.urdf`` inside the installed ``example-robot-data`` (found
    once per process: listing the package's 5000 files takes ~50 ms)."""
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as exc:
        raise RobotError(
            "example-robot-data is not installed (pip install example-robot-data)"
        ) from exc
    for f in dist.files or ():
        if str(f).replace("\\", "/").endswith("ur_description/urdf/ur5_robot.urdf"):
            path = Path(str(dist.locate_file(f)))
            if path.exists():
                return path
    raise RobotError("ur5_robot.urdf not found in the example-robot-data package")


@dataclass(frozen=True, eq=False)
class Robot:
    """A kinematic model with a camera frame.  model: ``pinocchio.Model`` (do not mutate);
    camera_frame: its frame id; q_min, q_max: (nq,) rad; v_max: (nv,) rad/s."""

    model: pin.Model
    camera_frame: int
    q_min: np.ndarray
    q_max: np.ndarray
    v_max: np.ndarray
    name: str

    def create_data(self) -> pin.Data:
        """A fresh ``pinocchio.Data`` (one per episode)."""
        return self.model.createData()

    def camera_placement(self, data: pin.Data, q: np.ndarray) -> pin.SE3:
        """``oMc``: the camera in the base frame at joint positions ``q`` (nq,) rad."""
        pin.framesForwardKinematics(self.model, data, q)
        return data.oMf[self.camera_frame]

    def camera_jacobian(self, data: pin.Data, q: np.ndarray) -> np.ndarray:
        """(6, nv) ``J_c``: the camera twist ``(v, ω)`` in the camera frame (m/s, rad/s)
        per joint velocity (rad/s) -- ``T_c = J_c q̇``."""
        return pin.computeFrameJacobian(self.model, data, q, self.camera_frame, pin.LOCAL)

    def camera_kinematics(self, data: pin.Data, q: np.ndarray) -> tuple[pin.SE3, np.ndarray]:
        """``(oMc, J_c)`` at ``q`` in one kinematic pass (the simulation's 1 kHz step)."""
        pin.computeJointJacobians(self.model, data, q)
        oMc = pin.updateFramePlacement(self.model, data, self.camera_frame)
        return oMc, pin.getFrameJacobian(self.model, data, self.camera_frame, pin.LOCAL)

    def limit_margin(self, q: np.ndarray) -> float:
        """Smallest distance (rad) of ``q`` to a joint position limit (negative outside)."""
        return float(min(np.min(q - self.q_min), np.min(self.q_max - q)))


def load_ur5(hand_eye: pin.SE3 | None = None) -> Robot:
    """The UR5 with a camera placed at ``tool0Mc = hand_eye`` (default
    :data:`DEFAULT_HAND_EYE`)."""
    model = pin.buildModelFromUrdf(str(ur5_urdf_path()))
    tool = model.getFrameId("tool0")
    if tool >= len(model.frames):
        raise RobotError("the UR5 model has no tool0 frame")
    parent = model.frames[tool]
    placement = parent.placement * (DEFAULT_HAND_EYE if hand_eye is None else hand_eye)
    frame = pin.Frame(CAMERA_FRAME, parent.parentJoint, tool, placement, pin.FrameType.OP_FRAME)
    cam = model.addFrame(frame)
    return Robot(
        model=model,
        camera_frame=cam,
        q_min=np.array(model.lowerPositionLimit, dtype=float),
        q_max=np.array(model.upperPositionLimit, dtype=float),
        v_max=np.array(model.velocityLimit, dtype=float),
        name="ur5",
    )


@lru_cache(maxsize=1)
def ur5() -> Robot:
    """The UR5 with the default camera (:func:`load_ur5`), built once per process: the
    :class:`Robot` is shared (its model is never mutated), every episode makes its own
    ``data``."""
    return load_ur5()


def damped_pinv_solve(J: np.ndarray, twist: np.ndarray, damping: float) -> np.ndarray:
    """``J^T (J J^T + damping² I)^-1 twist``: the damped least-squares joint velocity
    (Wampler; = the pseudo-inverse away from singularities).  J: (6, nv); twist: (6,)."""
    A = J @ J.T + (damping * damping) * np.eye(len(J))
    _, x, info = lapack.dposv(A, twist)  # Cholesky: A is symmetric positive definite
    if info != 0:  # pragma: no cover - only without damping at an exact singularity
        x = np.linalg.lstsq(A, twist, rcond=None)[0]
    return J.T @ x


def inverse_kinematics(
    robot: Robot,
    target: pin.SE3,
    q0: np.ndarray,
    *,
    data: pin.Data | None = None,
    tol: float = 1e-9,
    max_iter: int = 300,
    damping: float = 1e-3,
) -> tuple[np.ndarray, bool]:
    """Damped least-squares IK of the camera frame: ``q`` with ``oMc(q) = target``.

    target: ``oMc`` wanted; q0: (nq,) start, rad.  The error is ``log6(oMc(q)^-1 target)``
    (camera frame); each step solves ``J_c dq = err`` damped, clipped to 0.5 rad.  Joint
    limits are respected by clamping.  Returns ``(q, converged)`` with converged meaning
    ``|err| < tol`` (m and rad, Euclidean norm of the 6-vector).
    """
    data = robot.create_data() if data is None else data
    q = np.clip(np.array(q0, dtype=float), robot.q_min, robot.q_max)
    for _ in range(max_iter):
        oMc = robot.camera_placement(data, q)
        err = pin.log6(oMc.actInv(target)).vector
        if np.linalg.norm(err) < tol:
            return q, True
        J = robot.camera_jacobian(data, q)
        dq = damped_pinv_solve(J, err, damping)
        step = np.max(np.abs(dq))
        if step > 0.5:
            dq *= 0.5 / step
        q = np.clip(q + dq, robot.q_min, robot.q_max)
    oMc = robot.camera_placement(data, q)
    return q, bool(np.linalg.norm(pin.log6(oMc.actInv(target)).vector) < tol)
