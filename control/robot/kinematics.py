"""The camera's kinematics on a serial chain of revolute joints, compiled (numba), and the
1 kHz joint integration of one vision frame.

The simulator integrates the joints at 1 kHz while the commanded twist is constant over a
vision frame (40 steps): per step the camera placement ``oMc`` and Jacobian ``J_c``
(Pinocchio's ``LOCAL`` frame Jacobian), the damped least-squares joint velocity
``q̇ = J^T (J J^T + λ² I)^-1 T_c``, scaled to the velocity limits, the position limits.  In
Python with Pinocchio that is ~40 µs a step, a dozen calls; here a frame is one call.

:class:`SerialChain` reads the chain once from a Pinocchio model (each joint's placement in
its parent, its axis, the camera frame's placement in the last joint); Pinocchio stays the
definition -- ``tests/test_kinematics.py`` checks the placement and the Jacobian against
``pin.computeJointJacobians`` / ``getFrameJacobian``, and an episode against the
Pinocchio loop.  A model that is not such a chain (a free flyer, prismatic or unaligned
joints, a branch) gets None from :meth:`SerialChain.of`, and the simulator keeps the
Pinocchio loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numba import njit

_AXES = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2}


@dataclass(frozen=True, eq=False)
class SerialChain:
    """placements: (nj, 4, 4) each joint's placement in its parent at q = 0 (Pinocchio's
    ``jointPlacements``); axes: (nj,) 0, 1, 2 for a rotation about x, y, z of the joint
    frame; tool: (4, 4) the frame's placement in the last joint."""

    placements: np.ndarray
    axes: np.ndarray
    tool: np.ndarray

    @classmethod
    def of(cls, model: pin.Model, frame_id: int) -> SerialChain | None:
        """The chain from the base to frame ``frame_id`` of ``model``, or None when the
        model is not a serial chain of revolute joints about their frame's axes ending at
        that frame's joint."""
        nj = model.njoints - 1
        if model.nq != nj or model.nv != nj:
            return None
        axes = []
        for i in range(1, nj + 1):
            kind = model.joints[i].shortname()
            if kind not in _AXES or model.parents[i] != i - 1:
                return None
            axes.append(_AXES[kind])
        frame = model.frames[frame_id]
        if frame.parentJoint != nj:
            return None
        placements = np.array([model.jointPlacements[i].homogeneous for i in range(1, nj + 1)])
        return cls(
            np.ascontiguousarray(placements),
            np.array(axes, dtype=np.int64),
            np.ascontiguousarray(frame.placement.homogeneous),
        )

    def kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``oMc`` (4, 4) and ``J_c`` (6, nv) (LOCAL) at ``q`` (nq,) rad."""
        M, J = np.empty((4, 4)), np.empty((6, len(self.axes)))
        camera_kinematics(self.placements, self.axes, self.tool, np.asarray(q, float), M, J)
        return M, J


@njit(cache=True)
def camera_kinematics(placements, axes, tool, q, M, J):
    """The camera placement ``M`` (4, 4) and its LOCAL Jacobian ``J`` (6, nv) at ``q``:
    ``oM_k = oM_{k-1} · placement_k · Rot(axis_k, q_k)``, ``oMc = oM_last · tool``, and
    column k the joint's unit twist ``[0; e_axis]`` in its frame moved to the camera frame,
    ``[p × (R e); R e]`` with ``(R, p) = cM_k``."""
    nj = len(axes)
    frames = np.empty((nj, 4, 4))
    T, P = np.eye(4), np.empty((4, 4))
    rot = np.eye(4)
    w, r = np.empty(3), np.empty(3)
    for k in range(nj):
        c, s = math.cos(q[k]), math.sin(q[k])
        rot[:3, :3] = 0.0
        a = axes[k]
        i, j = (a + 1) % 3, (a + 2) % 3
        rot[a, a] = 1.0
        rot[i, i], rot[i, j], rot[j, i], rot[j, j] = c, -s, s, c
        _mul44(T, placements[k], P)
        _mul44(P, rot, frames[k])
        T[:, :] = frames[k]
    _mul44(T, tool, M)
    for k in range(nj):
        a = axes[k]
        for i in range(3):  # the axis and the joint's origin in the camera frame
            w[i] = M[0, i] * frames[k, 0, a] + M[1, i] * frames[k, 1, a] + M[2, i] * frames[k, 2, a]
            r[i] = (
                M[0, i] * (frames[k, 0, 3] - M[0, 3])
                + M[1, i] * (frames[k, 1, 3] - M[1, 3])
                + M[2, i] * (frames[k, 2, 3] - M[2, 3])
            )
        J[0, k] = r[1] * w[2] - r[2] * w[1]
        J[1, k] = r[2] * w[0] - r[0] * w[2]
        J[2, k] = r[0] * w[1] - r[1] * w[0]
        J[3, k], J[4, k], J[5, k] = w[0], w[1], w[2]


@njit(cache=True)
def _mul44(A, B, out):
    """``out = A B`` for homogeneous transforms (4, 4)."""
    for i in range(4):
        for j in range(4):
            out[i, j] = (
                A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j] + A[i, 3] * B[3, j]
            )


@njit(cache=True)
def integrate_frame(
    placements,
    axes,
    tool,
    q,
    J,
    twist,
    steps,
    dt,
    rate_hz,
    damping2,
    inv_vmax,
    near_limit,
    q_min,
    q_max,
    q_mid,
    q_half,
    first,
    qs,
    homog,
    done,
    counts,
):
    """``steps`` 1 kHz steps from ``q`` under the constant ``twist``: step ``first`` uses
    the Jacobian ``J`` already computed (and ``qs``/``homog`` already written) at ``q``;
    each later step computes its own.  Per step: ``q̇ = J^T (J J^T + λ² I)^-1 T_c``
    (Cholesky; ``damping2`` = λ²), divided by its largest ``|q̇_i| / v_max,i`` above 1
    (``counts[0]`` += 1), ``q`` clamped to its limits when ``near_limit`` and a joint
    would leave them (``counts[1]`` += 1), the executed twist ``J (q_next - q) rate_hz``
    into ``done``.  Returns ``q`` after the last step."""
    nv = len(q)
    q = q.copy()
    Jk = J.copy()
    qd, q_next = np.empty(nv), np.empty(nv)
    M = np.empty((4, 4))
    A = np.empty((6, 6))
    L = np.zeros((6, 6))
    x = np.empty(6)
    for s in range(steps):
        step = first + s
        if s > 0:
            camera_kinematics(placements, axes, tool, q, M, Jk)
            homog[step] = M
            qs[step] = q
        for i in range(6):
            for j in range(6):
                acc = 0.0
                for k in range(nv):
                    acc += Jk[i, k] * Jk[j, k]
                A[i, j] = acc
            A[i, i] += damping2
        if not _cholesky_solve(A, twist, L, x):  # only without damping at a singularity
            x[:] = np.linalg.lstsq(A, twist)[0]
        for k in range(nv):
            acc = 0.0
            for i in range(6):
                acc += Jk[i, k] * x[i]
            qd[k] = acc
        over = 0.0
        for i in range(nv):
            over = max(over, abs(qd[i]) * inv_vmax[i])
        if over > 1.0:
            for k in range(nv):
                qd[k] /= over
            counts[0] += 1
        for k in range(nv):
            q_next[k] = q[k] + qd[k] * dt
        if near_limit:
            out = False
            for i in range(nv):
                if abs(q_next[i] - q_mid[i]) > q_half[i]:
                    out = True
            if out:
                for i in range(nv):
                    q_next[i] = min(max(q_next[i], q_min[i]), q_max[i])
                counts[1] += 1
        for i in range(6):
            acc = 0.0
            for k in range(nv):
                acc += Jk[i, k] * ((q_next[k] - q[k]) * rate_hz)
            done[step, i] = acc
        q[:] = q_next
    return q


@njit(cache=True)
def _cholesky_solve(A, b, L, x):
    """``x = A^-1 b`` for the symmetric positive definite ``A`` (6, 6) (``L`` scratch);
    False when ``A`` is not positive definite."""
    n = A.shape[0]
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    for i in range(n):  # L y = b
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):  # L^T x = y
        s = x[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return True
