"""The interaction matrix ``L`` of image points in pixel units (eq. 9, eq. 20).

``ds/dt = L T_c`` with ``s = [u_1, v_1, ..., u_n, v_n]`` in pixels and ``T_c = (v, ω)`` the
camera velocity in the current camera frame (m/s, rad/s).  With ``ρ_j = Z_j/d*``,
``L(s, Γ, d*) = [S/d*, Q]`` (eq. 20): ``S`` and ``Q`` do not depend on ``d*``.
``∂s/∂Υ = L M`` is then independent of ``d*`` (the paper's remark after eq. 20).
"""

from __future__ import annotations

import numpy as np

from .camera import Camera
from .parameterization import right_jacobian, rotation_from_utheta


def interaction_blocks(camera: Camera, pixels: np.ndarray,
                       rho: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The blocks ``S`` and ``Q`` of eq. 20, each (2n, 3), pixel units.

    pixels: (n, 2); rho: (n,) ``Z_j/d*``.  ``S`` multiplies ``v/d*``, ``Q`` multiplies ``ω``.
    """
    m = camera.normalize(pixels)
    x, y = m[:, 0], m[:, 1]
    inv = 1.0 / np.asarray(rho, dtype=float)
    n = len(x)
    Sn = np.zeros((n, 2, 3))
    Sn[:, 0, 0] = -inv
    Sn[:, 0, 2] = x * inv
    Sn[:, 1, 1] = -inv
    Sn[:, 1, 2] = y * inv
    Qn = np.empty((n, 2, 3))
    Qn[:, 0, 0] = x * y
    Qn[:, 0, 1] = -(1.0 + x * x)
    Qn[:, 0, 2] = y
    Qn[:, 1, 0] = 1.0 + y * y
    Qn[:, 1, 1] = -x * y
    Qn[:, 1, 2] = -x
    a = camera.a
    S = np.einsum("ij,njk->nik", a, Sn).reshape(2 * n, 3)
    Q = np.einsum("ij,njk->nik", a, Qn).reshape(2 * n, 3)
    return S, Q


def interaction_matrix(camera: Camera, pixels: np.ndarray, rho: np.ndarray,
                       d_star: float = 1.0) -> np.ndarray:
    """``L`` (2n, 6) in pixel units (eqs. 9 and 20).

    pixels: (n, 2) pixels; rho: (n,) ``Z_j/d*``; d_star: metres (``Z_j = ρ_j d*``).
    Rows ``2j, 2j+1`` are ``du_j/dt, dv_j/dt`` per unit ``(v [m/s], ω [rad/s])``.
    """
    S, Q = interaction_blocks(camera, pixels, rho)
    return np.hstack([S / d_star, Q])


def feature_jacobian(camera: Camera, pixels: np.ndarray, rho: np.ndarray,
                     upsilon: np.ndarray) -> np.ndarray:
    """``∂s/∂Υ = L M`` (2n, 6), pixels per unit ``Υ`` (eq. 8); independent of ``d*``.

    pixels: (n, 2) and rho: (n,) at ``Υ``; upsilon: (6,) ``[t/d*, uθ]``.
    """
    ups = np.asarray(upsilon, dtype=float)
    S, Q = interaction_blocks(camera, pixels, rho)
    R = rotation_from_utheta(ups[3:])
    return np.hstack([S @ R.T, Q @ right_jacobian(ups[3:])])
