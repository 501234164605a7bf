"""The reconstruction: its result, its working state, validity and reprojection residual.

:class:`Reconstruction` is what :func:`~vsplan.planner.scaled_reconstruction.reconstruct`
returns; :class:`State` is the model the routes and the bundle adjustment work on
(``R``, ``t_d``, ``n*``, desired-image positions, parallax), in the desired camera frame
``F*`` with ``X* = R @ X_c + t`` and lengths divided by ``d*``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..camera import Camera, to_camera_frame
from .geometry import homog


@dataclass(frozen=True)
class Reconstruction:
    """Scaled Euclidean reconstruction of the initial camera and of the marks, in ``F*``.

    rotation:    (3, 3) ``*R_i``, placement rotation of the initial camera in ``F*``.
    translation: (3,) ``t_d = *t_i / d*`` (dimensionless).
    normal:      (3,) ``n*``, unit normal of ``Pi`` in ``F*`` oriented so that ``d* > 0``.
    homography:  (3, 3) ``G`` in pixels, ``p_i ~ +G p*`` for the marks of ``Pi``, scaled so that
                 the middle singular value of ``K^-1 G K`` is 1 (eqs. 11-13).
    parallax:    (n,) ``kappa_j = d_j / Z*_j`` (eq. 16); 0 for the marks of ``Pi``, except on
                 noise-free images whose >= 4 plane marks are not exactly coplanar, where ``Pi``
                 is their least-squares plane and they keep their (tiny) parallax.
    points:      (n, 3) ``X*_j / d*``, the scaled marks in ``F*``.
    plane:       indices of the marks that define ``Pi`` (given, or the triple chosen).
    residual_px: RMS over both images of the 2-D pixel distance between the observed marks
                 and the projections of ``points`` through the desired camera and through the
                 reconstructed initial camera ``(rotation, translation)``.
    method:      ``"homography"`` or ``"essential"``: the route that gave the answer (after
                 a fallback, see ``FALLBACK_MAX_PX``, the start it kept: mostly
                 ``"essential"``).
    warnings:    notes for a person (ambiguities, fallbacks: "fallback from the homography
                 method: <why> ...").
    """

    rotation: np.ndarray
    translation: np.ndarray
    normal: np.ndarray
    homography: np.ndarray
    parallax: np.ndarray
    points: np.ndarray
    plane: tuple[int, ...]
    residual_px: float
    method: str
    warnings: tuple[str, ...]

    def __post_init__(self) -> None:
        for name in ("rotation", "translation", "normal", "homography", "parallax", "points"):
            arr = np.array(getattr(self, name), dtype=float)
            arr.flags.writeable = False
            object.__setattr__(self, name, arr)
        object.__setattr__(self, "plane", tuple(int(i) for i in self.plane))
        object.__setattr__(self, "warnings", tuple(self.warnings))
        object.__setattr__(self, "residual_px", float(self.residual_px))


@dataclass
class State:
    """The model of a reconstruction, in ``F*``, lengths divided by ``d*``.

    R: (3, 3) ``*R_i``; t: (3,) ``t_d = *t_i / d*``; n: (3,) unit ``n*``;
    ms: (n, 2) normalized desired-image coordinates of the marks;
    kappa: (n,) parallax ``kappa_j = d_j / Z*_j`` (eq. 16), 0 on ``Pi``.
    """

    R: np.ndarray
    t: np.ndarray
    n: np.ndarray
    ms: np.ndarray  # (n, 2) normalized desired coordinates of the marks
    kappa: np.ndarray  # (n,)

    def points(self) -> np.ndarray:
        """(n, 3) scaled marks ``P_j = X*_j / d* = m*_j / (n*^T m*_j - kappa_j)``."""
        mh = homog(self.ms)
        return mh / (mh @ self.n - self.kappa)[:, None]


def is_valid(state: State) -> bool:
    """All marks at finite positive depth in both cameras."""
    with np.errstate(all="ignore"):
        P = state.points()
        Zs = P[:, 2]
        Zc = to_camera_frame(P, state.R, state.t)[:, 2]
        return bool(np.all(np.isfinite(P)) and np.all(Zs > 0) and np.all(Zc > 0))


def project_initial(
    camera: Camera, R: np.ndarray, t_d: np.ndarray, P: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (n, 2) and scaled depths (n,) of scaled marks ``P`` (n, 3, F*) in the initial
    camera: ``X_c / d* = R^T (P - t_d)``."""
    return camera.project_pose(P, R, t_d)


def residual_px(
    camera: Camera,
    R: np.ndarray,
    t_d: np.ndarray,
    P: np.ndarray,
    initial: np.ndarray,
    desired: np.ndarray,
) -> float:
    """RMS (pixels) of the 2-D reprojection distances of ``P`` (n, 3, F*) in both images.

    ``Reconstruction.residual_px``: ``initial``, ``desired`` (n, 2) pixels; the initial camera
    placed at ``(R, t_d)``, the desired one at the origin of ``F*``.
    """
    pi, _ = project_initial(camera, R, t_d, P)
    ps, _ = camera.project(P)
    e = np.concatenate([np.sum((pi - initial) ** 2, axis=1), np.sum((ps - desired) ** 2, axis=1)])
    return float(math.sqrt(np.mean(e)))
