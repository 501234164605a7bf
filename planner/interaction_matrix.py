"""The interaction matrix ``L`` of image points in pixel units (eq. 9, eq. 20).

``ds/dt = L T_c`` with ``s = [u_1, v_1, ..., u_n, v_n]`` in pixels and ``T_c = (v, ω)`` the
camera velocity in the current camera frame (m/s, rad/s).  With ``ρ_j = Z_j/d*``,
``L(s, Γ, d*) = [S/d*, Q]`` (eq. 20): ``S`` and ``Q`` do not depend on ``d*``.
``∂s/∂Υ = L M`` is then independent of ``d*`` (the paper's remark after eq. 20).
"""

from __future__ import annotations

import numpy as np

from .camera import Camera
from .jit import njit
from .parameterization import right_jacobian, rotation_from_utheta


def interaction_blocks(
    camera: Camera, pixels: np.ndarray, rho: np.ndarray, normalized: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The blocks ``S`` and ``Q`` of eq. 20, each (2n, 3), pixel units.

    pixels: (n, 2); rho: (n,) ``Z_j/d*``; normalized: ``A^-1 p`` (n, 2) if already known.
    ``S`` multiplies ``v/d*``, ``Q`` multiplies ``ω``; rows ``u_1, v_1, u_2, ...``.  The
    normalized-coordinate matrix of eq. 9 is premultiplied by ``a = [[fx, skew], [0, fy]]``.
    """
    m = camera.normalize(pixels) if normalized is None else normalized
    m = np.ascontiguousarray(m, dtype=float)
    n = len(m)
    if m.shape != (n, 2):
        raise ValueError(f"pixels (n, 2) expected, got {np.shape(pixels)}")
    r = np.ascontiguousarray(np.broadcast_to(np.asarray(rho, dtype=float), (n,)))
    S, Q = np.empty((2 * n, 3)), np.empty((2 * n, 3))
    blocks_into(m, r, camera.fx, camera.fy, camera.skew, S, Q)
    return S, Q


@njit(cache=True, error_model="numpy")
def blocks_into(
    m: np.ndarray, rho: np.ndarray, fx: float, fy: float, sk: float, S: np.ndarray, Q: np.ndarray
) -> None:
    """The blocks ``S``, ``Q`` (2n, 3) of eq. 20, compiled, written in place, from the
    normalized coordinates m (n, 2) and ``ρ`` (n,) (the kernel of
    :func:`interaction_blocks` and of the compiled field)."""
    for j in range(m.shape[0]):
        x, y = m[j, 0], m[j, 1]
        inv = 1.0 / rho[j]
        xy, xx1, yy1 = x * y, 1.0 + x * x, 1.0 + y * y
        r = 2 * j
        S[r, 0] = -fx * inv
        S[r, 1] = -sk * inv
        S[r, 2] = (fx * x + sk * y) * inv
        S[r + 1, 0] = 0.0
        S[r + 1, 1] = -fy * inv
        S[r + 1, 2] = fy * y * inv
        Q[r, 0] = fx * xy + sk * yy1
        Q[r, 1] = -fx * xx1 - sk * xy
        Q[r, 2] = fx * y - sk * x
        Q[r + 1, 0] = fy * yy1
        Q[r + 1, 1] = -fy * xy
        Q[r + 1, 2] = -fy * x


@njit(cache=True)
def feature_jacobian_into(
    S: np.ndarray, Q: np.ndarray, R: np.ndarray, Jr: np.ndarray, J: np.ndarray
) -> None:
    """``∂s/∂Υ = [S R^T, Q J_r]`` (2n, 6), compiled, written into ``J`` (the kernel of
    :func:`feature_jacobian` and of the compiled field): S, Q (2n, 3) of
    :func:`blocks_into`, R ``*R_c`` (3, 3), Jr ``J_r(uθ)`` (3, 3)."""
    for r in range(S.shape[0]):
        for i in range(3):
            J[r, i] = S[r, 0] * R[i, 0] + S[r, 1] * R[i, 1] + S[r, 2] * R[i, 2]
            J[r, 3 + i] = Q[r, 0] * Jr[0, i] + Q[r, 1] * Jr[1, i] + Q[r, 2] * Jr[2, i]


def interaction_matrix(
    camera: Camera, pixels: np.ndarray, rho: np.ndarray, d_star: float = 1.0
) -> np.ndarray:
    """``L`` (2n, 6) in pixel units (eqs. 9 and 20).

    pixels: (n, 2) pixels; rho: (n,) ``Z_j/d*``; d_star: meters (``Z_j = ρ_j d*``).
    Rows ``2j, 2j+1`` are ``du_j/dt, dv_j/dt`` per unit ``(v [m/s], ω [rad/s])``.
    """
    S, Q = interaction_blocks(camera, pixels, rho)
    return np.hstack([S / d_star, Q])


def feature_jacobian(
    camera: Camera,
    pixels: np.ndarray,
    rho: np.ndarray,
    upsilon: np.ndarray,
    normalized: np.ndarray | None = None,
    rotation: np.ndarray | None = None,
) -> np.ndarray:
    """``∂s/∂Υ = L M`` (2n, 6), pixels per unit ``Υ`` (eq. 8); independent of ``d*``.

    pixels: (n, 2) and rho: (n,) at ``Υ``; upsilon: (6,) ``[t/d*, uθ]``; normalized
    (n, 2) and rotation (3, 3) ``*R_c``: pass them if already known (the planner's loop).
    """
    ups = np.asarray(upsilon, dtype=float)
    S, Q = interaction_blocks(camera, pixels, rho, normalized)
    R = rotation_from_utheta(ups[3:]) if rotation is None else rotation
    J = np.empty((len(S), 6))
    feature_jacobian_into(S, Q, np.ascontiguousarray(R), right_jacobian(ups[3:]), J)
    return J
