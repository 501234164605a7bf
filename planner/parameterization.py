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

from .jit import njit

_EPS = 1e-9


def skew(w: np.ndarray) -> np.ndarray:
    """The skew-symmetric matrix ``[w]_x`` (3, 3) with ``[w]_x v = w × v``."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rotation_from_utheta(utheta: np.ndarray) -> np.ndarray:
    """Rodrigues' formula: axis-angle ``uθ`` (3,) radians -> rotation matrix (3, 3)."""
    R = np.empty((3, 3))
    rodrigues_into(float(utheta[0]), float(utheta[1]), float(utheta[2]), R)
    return R


@njit(cache=True)
def rodrigues_into(wx: float, wy: float, wz: float, R: np.ndarray) -> None:
    """Rodrigues' formula, compiled: ``uθ = (wx, wy, wz)`` radians -> ``R`` (3, 3), written
    in place (the kernel of :func:`rotation_from_utheta` and of the compiled field)."""
    t2 = wx * wx + wy * wy + wz * wz
    theta = math.sqrt(t2)
    if theta < 1e-6:  # series: exact to float precision for such angles
        a, b = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    else:
        a, b = math.sin(theta) / theta, (1.0 - math.cos(theta)) / t2
    # I + a [w]x + b [w]x^2, written out
    R[0, 0] = 1.0 - b * (wy * wy + wz * wz)
    R[0, 1] = -a * wz + b * wx * wy
    R[0, 2] = a * wy + b * wx * wz
    R[1, 0] = a * wz + b * wx * wy
    R[1, 1] = 1.0 - b * (wx * wx + wz * wz)
    R[1, 2] = -a * wx + b * wy * wz
    R[2, 0] = -a * wy + b * wx * wz
    R[2, 1] = a * wx + b * wy * wz
    R[2, 2] = 1.0 - b * (wx * wx + wy * wy)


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
    J = np.empty((3, 3))
    rotation_jacobian_into(float(utheta[0]), float(utheta[1]), float(utheta[2]), False, J)
    return J


def right_jacobian_inverse(utheta: np.ndarray) -> np.ndarray:
    """``J_r(uθ)^-1`` (3, 3): ``d(uθ)/dt = J_r^-1 ω`` (the IBVS ``L_w`` of Malis et al.)."""
    J = np.empty((3, 3))
    rotation_jacobian_into(float(utheta[0]), float(utheta[1]), float(utheta[2]), True, J)
    return J


@njit(cache=True)
def rotation_jacobian_into(wx: float, wy: float, wz: float, inverse: bool, J: np.ndarray) -> None:
    """``J_r(uθ)`` or, with ``inverse``, ``J_r(uθ)^-1``, compiled, written into ``J`` (3, 3):
    ``I + c1 [w]_x + c2 [w]_x²`` with ``c1 = -(1 - cos θ)/θ²``, ``c2 = (θ - sin θ)/θ³`` for
    ``J_r`` and ``c1 = 1/2``, ``c2 = 1/θ² - (1 + cos θ)/(2 θ sin θ)`` for its inverse (their
    series below ``θ = 1e-5``)."""
    t2 = wx * wx + wy * wy + wz * wz
    theta = math.sqrt(t2)
    if inverse:
        c1 = 0.5
        if theta < 1e-5:
            c2 = 1.0 / 12.0
        else:
            c2 = 1.0 / t2 - (1.0 + math.cos(theta)) / (2.0 * theta * math.sin(theta))
    elif theta < 1e-5:
        c1, c2 = -0.5, 1.0 / 6.0
    else:
        c1 = -(1.0 - math.cos(theta)) / t2
        c2 = (theta - math.sin(theta)) / (t2 * theta)
    # [w]_x² = w wᵀ - θ² I
    J[0, 0] = 1.0 + c2 * (wx * wx - t2)
    J[0, 1] = -c1 * wz + c2 * wx * wy
    J[0, 2] = c1 * wy + c2 * wx * wz
    J[1, 0] = c1 * wz + c2 * wx * wy
    J[1, 1] = 1.0 + c2 * (wy * wy - t2)
    J[1, 2] = -c1 * wx + c2 * wy * wz
    J[2, 0] = -c1 * wy + c2 * wx * wz
    J[2, 1] = c1 * wx + c2 * wy * wz
    J[2, 2] = 1.0 + c2 * (wz * wz - t2)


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
    """Rodrigues' formula for many vectors: ``uθ`` (N, 3) radians -> rotations (N, 3, 3)
    (:func:`rodrigues_into` at each)."""
    w = np.ascontiguousarray(utheta, dtype=float).reshape(-1, 3)
    out = np.empty((len(w), 3, 3))
    _rotations_into(w, out)
    return out


def right_jacobians(utheta: np.ndarray) -> np.ndarray:
    """:func:`right_jacobian` for many vectors: ``uθ`` (N, 3) -> ``J_r`` (N, 3, 3)."""
    w = np.ascontiguousarray(utheta, dtype=float).reshape(-1, 3)
    out = np.empty((len(w), 3, 3))
    _jacobians_into(w, out)
    return out


def camera_twists(upsilon: np.ndarray, upsilon_rate: np.ndarray, d_star: float = 1.0) -> np.ndarray:
    """``T_c = M(Υ) dΥ/dt`` (eq. 20) at many configurations: (N, 6) m/s and rad/s in the
    camera frame, for ``upsilon`` (N, 6), ``upsilon_rate`` (N, 6) 1/s and d* meters
    (:func:`velocity_jacobian` is the oracle)."""
    U = np.ascontiguousarray(upsilon, dtype=float).reshape(-1, 6)
    Ud = np.ascontiguousarray(upsilon_rate, dtype=float).reshape(-1, 6)
    out = np.empty((len(U), 6))
    _twists_into(U, Ud, float(d_star), out)
    return out


@njit(cache=True)
def _rotations_into(w: np.ndarray, out: np.ndarray) -> None:
    for k in range(w.shape[0]):
        rodrigues_into(w[k, 0], w[k, 1], w[k, 2], out[k])


@njit(cache=True)
def _jacobians_into(w: np.ndarray, out: np.ndarray) -> None:
    for k in range(w.shape[0]):
        rotation_jacobian_into(w[k, 0], w[k, 1], w[k, 2], False, out[k])


@njit(cache=True)
def _twists_into(U: np.ndarray, Ud: np.ndarray, d_star: float, out: np.ndarray) -> None:
    """``out[k] = M(U[k]) Ud[k]`` (:func:`twist_into` of every row)."""
    R, J = np.empty((3, 3)), np.empty((3, 3))
    for k in range(U.shape[0]):
        twist_into(U[k], Ud[k], d_star, R, J, out[k])


@njit(cache=True)
def twist_into(
    U: np.ndarray, Ud: np.ndarray, d_star: float, R: np.ndarray, J: np.ndarray, out: np.ndarray
) -> None:
    """``T_c = M(Υ) dΥ/dt`` (eq. 20), compiled, into ``out`` (6,): ``d* R^T`` on the
    translation rate, ``J_r`` on uθ's (U, Ud (6,); R, J (3, 3) scratch; the kernel of
    :func:`camera_twists` and of the timing law's rates)."""
    rodrigues_into(U[3], U[4], U[5], R)
    rotation_jacobian_into(U[3], U[4], U[5], False, J)
    twist_at_into(R, J, Ud, d_star, out)


@njit(cache=True)
def twist_at_into(
    R: np.ndarray, J: np.ndarray, Ud: np.ndarray, d_star: float, out: np.ndarray
) -> None:
    """``M(Υ) Ud`` (eq. 20) into ``out`` (6,), with ``R = *R_c`` and ``J = J_r`` (3, 3)
    already at ``Υ`` (as :func:`twist_into` leaves them): two rates at one configuration
    need one rotation and one Jacobian."""
    for i in range(3):
        out[i] = d_star * (R[0, i] * Ud[0] + R[1, i] * Ud[1] + R[2, i] * Ud[2])
        out[3 + i] = J[i, 0] * Ud[3] + J[i, 1] * Ud[4] + J[i, 2] * Ud[5]
