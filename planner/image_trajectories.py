"""Image trajectories from the scaled camera path (§3.3, eqs. 13-15).

Eqs. 13-15 give the pixels of mark ``j`` at configuration ``Υ_k`` through the homography
``G_k`` of the reference plane plus the parallax term ``(d_j/Z*_j) A *R_k^T t_k/d*``.  That
is algebraically the projection of the *scaled* marks ``P_j = X*_j/d*`` (recovered once by
the reconstruction, eq. 16) from the scaled pose ``(R_k, t_k/d*)``:

    X_jk / d* = R_k^T (P_j - t_k/d*),    ρ_jk = Z_jk / d*,    p_jk = A (X_jk / Z_jk)

which is what this module computes (one projection, :meth:`Camera.project`).  The test suite
checks the equivalence with the homography form of eqs. 13-15 independently.
"""

from __future__ import annotations

import numpy as np

from .camera import Camera, frame_into, project_into, to_camera_frame
from .jit import njit
from .parameterization import rodrigues_into, rotation_from_utheta


def camera_frame_points(
    points: np.ndarray, upsilon: np.ndarray, rotation: np.ndarray | None = None
) -> np.ndarray:
    """Scaled marks in the camera frame at ``Υ``.

    points: (n, 3) ``X*_j/d*`` in ``F*``; upsilon: (6,) ``[t/d*, uθ]``; rotation: ``*R_c``
    (3, 3) of ``Υ`` if already known.
    Returns (n, 3) ``X_j/d*`` in the current camera frame ``F_c``.
    """
    ups = np.asarray(upsilon, dtype=float)
    R = rotation_from_utheta(ups[3:]) if rotation is None else rotation
    return to_camera_frame(points, R, ups[:3])


def image_features(
    camera: Camera, points: np.ndarray, upsilon: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels and depth ratios of every mark at one configuration (eqs. 13-15).

    camera: intrinsics; points: (n, 3) scaled marks ``X*_j/d*`` in ``F*``;
    upsilon: (6,) ``Υ = [t/d*, uθ]`` of the current frame in ``F*``.
    Returns ``(pixels (n, 2), rho (n,))`` with ``ρ_j = Z_j/d*`` (dimensionless).
    """
    return camera.project(camera_frame_points(points, upsilon))


def image_trajectories(
    camera: Camera, points: np.ndarray, path: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Image trajectories along a camera path (eqs. 13-15 at every sample).

    camera: intrinsics; points: (n, 3) scaled marks ``X*_j/d*``; path: (N, 6) ``Υ_k``.
    Returns ``(features (N, n, 2) pixels, rho (N, n))``.
    """
    U = np.ascontiguousarray(path, dtype=float).reshape(-1, 6)
    P = np.ascontiguousarray(points, dtype=float)
    px, rho = np.empty((len(U), len(P), 2)), np.empty((len(U), len(P)))
    c = camera
    trajectories_into(P, U, c.fx, c.fy, c.cx, c.cy, c.skew, px, rho)
    return px, rho


@njit(cache=True, error_model="numpy")
def trajectories_into(P, U, fx, fy, cx, cy, skew, px, rho):
    """:func:`image_trajectories`, compiled: the marks P (n, 3) at the configurations U
    (M, 6) into px (M, n, 2) and rho (M, n)."""
    n = P.shape[0]
    R, Xc, m = np.empty((3, 3)), np.empty((n, 3)), np.empty((n, 2))
    for k in range(U.shape[0]):
        rodrigues_into(U[k, 3], U[k, 4], U[k, 5], R)
        frame_into(P, R, U[k, :3], Xc)
        project_into(Xc, fx, fy, cx, cy, skew, px[k], rho[k], m)
