"""The scaled workspace parameterization ``Υ = [t/d*, uθ]`` (§3.2) and its Jacobian M (eq. 20).

Frame convention (written once, used everywhere): a pose ``(R, t)`` is the placement of the
current camera frame ``F_c`` in the desired frame ``F*`` -- ``X* = R @ X_c + t`` -- i.e. the
paper's ``*R_c`` and ``*t_c``; in code, Pinocchio style, ``R`` and ``t`` of ``*M_c``.  ``Υ``
stacks the scaled translation ``t/d*`` and the axis-angle vector ``uθ`` of ``R``;
``Υ* = 0`` is the desired pose.

The camera velocity ``T_c = (v, ω)`` is expressed in the current camera frame; the paper's
``M`` maps ``dΥ/dt`` to it: ``T_c = M dΥ/dt``.  See ``docs/paper-notes.md`` for the sign of
the rotational block (the printed formula is the inverse of the *left* Jacobian; the camera
frame needs the *right* one, which finite differences confirm).
"""

from __future__ import annotations

import math

import numpy as np

_EPS = 1e-9


def skew(w: np.ndarray) -> np.ndarray:
    """The skew-symmetric matrix ``[w]_x`` (3, 3) with ``[w]_x v = w × v``."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rotation_from_utheta(utheta: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: axis-angle ``uθ`` (3,) radians -> rotation matrix (3, 3)."""
    wx, wy, wz = (float(c) for c in utheta)
    t2 = wx * wx + wy * wy + wz * wz
    theta = math.sqrt(t2)
    if theta < 1e-6:  # series: exact to float precision for such angles
        a, b = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    else:
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / t2
    # I + a [w]x + b [w]x^2, written out
    return np.array(
        [
            [1.0 - b * (wy * wy + wz * wz), -a * wz + b * wx * wy, a * wy + b * wx * wz],
            [a * wz + b * wx * wy, 1.0 - b * (wx * wx + wz * wz), -a * wx + b * wy * wz],
            [-a * wy + b * wx * wz, a * wx + b * wy * wz, 1.0 - b * (wx * wx + wy * wy)],
        ]
    )


def utheta_from_rotation(R: np.ndarray) -> np.ndarray:
    """Inverse of Rodrigues: rotation (3, 3) -> ``uθ`` (3,) with ``θ`` in ``[0, π]``.

    Accurate near ``θ = 0`` and near ``θ = π`` (where the axis comes from ``R + I``).
    """
    R = np.asarray(R, dtype=float)
    c = (np.trace(R) - 1.0) / 2.0
    c = min(1.0, max(-1.0, c))
    theta = float(np.arccos(c))
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-6:
        return 0.5 * v  # sin θ ≈ θ
    if np.pi - theta > 1e-4:
        return theta * v / (2.0 * np.sin(theta))
    # near π: sym(R) = cos θ I + (1 - cos θ) uuᵀ; take the best column of sym(R) - cos θ I
    B = (R + R.T) / 2.0 - c * np.eye(3)
    k = int(np.argmax(np.diag(B)))
    u = B[:, k] / np.sqrt(max(B[k, k], _EPS))
    # fix the sign with the (small) antisymmetric part when it is informative
    if u @ v < 0:
        u = -u
    return theta * u / np.linalg.norm(u)


def pose_from_upsilon(upsilon: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``Υ`` (6,) -> ``(R (3, 3), t/d* (3,))``, the scaled placement ``*M_c``."""
    ups = np.asarray(upsilon, dtype=float)
    return rotation_from_utheta(ups[3:]), ups[:3].copy()


def upsilon_from_pose(R: np.ndarray, t_scaled: np.ndarray) -> np.ndarray:
    """``(R = *R_c (3, 3), t/d* (3,))`` -> ``Υ`` (6,) (§3.2)."""
    return np.concatenate([np.asarray(t_scaled, dtype=float), utheta_from_rotation(R)])


def right_jacobian(utheta: np.ndarray) -> np.ndarray:
    """``J_r(uθ)`` (3, 3): camera-frame angular velocity ``ω = J_r d(uθ)/dt``.

    ``J_r = I - (θ/2) sinc²(θ/2) [u]_x + (1 - sinc θ) [u]_x²`` -- the rotational block of the
    paper's ``M`` (eq. 20, ``L_w^+``), with the sign of the first-order term that the camera
    frame requires.
    """
    w = np.asarray(utheta, dtype=float)
    theta = float(np.sqrt(w @ w))
    W = skew(w)
    if theta < 1e-5:
        return np.eye(3) - 0.5 * W + (W @ W) / 6.0
    a = (1.0 - np.cos(theta)) / theta**2
    b = (theta - np.sin(theta)) / theta**3
    return np.eye(3) - a * W + b * (W @ W)


def right_jacobian_inverse(utheta: np.ndarray) -> np.ndarray:
    """``J_r(uθ)^-1`` (3, 3): ``d(uθ)/dt = J_r^-1 ω`` (the IBVS ``L_w`` of Malis et al.)."""
    w = np.asarray(utheta, dtype=float)
    theta = float(np.sqrt(w @ w))
    W = skew(w)
    if theta < 1e-5:
        return np.eye(3) + 0.5 * W + (W @ W) / 12.0
    c = 1.0 / theta**2 - (1.0 + np.cos(theta)) / (2.0 * theta * np.sin(theta))
    return np.eye(3) + 0.5 * W + c * (W @ W)


def velocity_jacobian(upsilon: np.ndarray, d_star: float = 1.0) -> np.ndarray:
    """The paper's ``M(d*)`` (6, 6), eq. 20: ``T_c = M dΥ/dt``.

    upsilon: (6,) ``[t/d*, uθ]``; d_star: the (unknown) plane distance in meters, so ``T_c``
    is in m/s and rad/s for ``dΥ/dt`` in 1/s.  ``M = diag(d* R^T, J_r(uθ))``.
    """
    R, _ = pose_from_upsilon(upsilon)
    M = np.zeros((6, 6))
    M[:3, :3] = d_star * R.T
    M[3:, 3:] = right_jacobian(np.asarray(upsilon)[3:])
    return M


def velocity_jacobian_inverse(upsilon: np.ndarray, d_star: float = 1.0) -> np.ndarray:
    """``M^-1`` (6, 6) = ``diag(R / d*, J_r^-1)``: ``dΥ/dt = M^-1 T_c`` (the paper's ``M^+``)."""
    R, _ = pose_from_upsilon(upsilon)
    Mi = np.zeros((6, 6))
    Mi[:3, :3] = R / d_star
    Mi[3:, 3:] = right_jacobian_inverse(np.asarray(upsilon)[3:])
    return Mi


# -- batched forms (the timing law evaluates them at every sample) ---------------------------
def rotations_from_utheta(utheta: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for many vectors: ``uθ`` (N, 3) radians -> rotations (N, 3, 3).

    The same map as :func:`rotation_from_utheta` (which the tests keep as its oracle)."""
    w = np.asarray(utheta, dtype=float).reshape(-1, 3)
    t2 = np.einsum("ij,ij->i", w, w)
    theta = np.sqrt(t2)
    small = theta < 1e-6
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - t2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(safe)) / np.where(small, 1.0, t2))
    W = _skews(w)
    return np.eye(3) + a[:, None, None] * W + b[:, None, None] * (W @ W)


def right_jacobians(utheta: np.ndarray) -> np.ndarray:
    """:func:`right_jacobian` for many vectors: ``uθ`` (N, 3) -> ``J_r`` (N, 3, 3)."""
    w = np.asarray(utheta, dtype=float).reshape(-1, 3)
    t2 = np.einsum("ij,ij->i", w, w)
    theta = np.sqrt(t2)
    small = theta < 1e-5
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    b = np.where(small, 1.0 / 6.0 - t2 / 120.0, (safe - np.sin(safe)) / safe**3)
    W = _skews(w)
    return np.eye(3) - a[:, None, None] * W + b[:, None, None] * (W @ W)


def camera_twists(upsilon: np.ndarray, upsilon_rate: np.ndarray, d_star: float = 1.0) -> np.ndarray:
    """``T_c = M(Υ) dΥ/dt`` (eq. 20) at many configurations: (N, 6) m/s and rad/s in the
    camera frame, for ``upsilon`` (N, 6), ``upsilon_rate`` (N, 6) 1/s and d* meters
    (:func:`velocity_jacobian` is the oracle)."""
    U = np.asarray(upsilon, dtype=float).reshape(-1, 6)
    Ud = np.asarray(upsilon_rate, dtype=float).reshape(-1, 6)
    R = rotations_from_utheta(U[:, 3:])
    v = d_star * np.einsum("nji,nj->ni", R, Ud[:, :3])  # d* R^T d(t/d*)/dt
    w = np.einsum("nij,nj->ni", right_jacobians(U[:, 3:]), Ud[:, 3:])
    return np.concatenate([v, w], axis=1)


def _skews(w: np.ndarray) -> np.ndarray:
    """``[w]_x`` for (N, 3) vectors: (N, 3, 3)."""
    W = np.zeros((len(w), 3, 3))
    W[:, 0, 1], W[:, 0, 2], W[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    W[:, 1, 0], W[:, 2, 0], W[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    return W
