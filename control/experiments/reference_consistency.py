"""How far a planned image trajectory is from every image of the true target.

With a calibration error (and noisy images) the planner reconstructs a distorted target:
its ``s*(t)`` is then not exactly reproducible by any motion of the true camera, and that
distance (in its minimax form) bounds the tracking error of any controller from below
(``docs/control.md``).  For each planned
sample ``s*(t_k)`` (pixels) the pose of the true target is fitted two ways:

- least squares (scipy ``least_squares``): the pose minimizing the sum of squared mark
  errors, which an image-based law built on a pseudo-inverse (the tracker of §5,
  classical IBVS) approaches at rest -- exactly so only with the true intrinsics and
  depths in its ``L``, hence not a strict bound for the tracker (``docs/control.md``);
- minimax, ``min over poses of max over marks |π(pose) - s*(t_k)|``, the lower bound of
  the max tracking error of any controller.  It is searched locally from the
  least-squares pose, and only where the least-squares value exceeds ``minimax_from_px``
  (elsewhere that value stands in); the value is the one a pose *reaches*, so it is an
  upper estimate of the true minimax, exact where the search finds the global optimum.

Poses are ``*M_c`` = (``*R_c``, ``*t_c``): a mark ``X*`` (meters, ``F*``) is seen at
``X_c = *R_c^T (X* - *t_c)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares, minimize
from scipy.spatial.transform import Rotation

from vsplan.planner.camera import Camera

#: Below this least-squares residual (pixels) the minimax refinement is skipped (it can
#: only lower the value).
MINIMAX_FROM_PX = 4.0


def _minimax(marks, k: int, x0: np.ndarray) -> tuple[float, np.ndarray]:
    """The smallest max-mark residual (pixels) reached from the pose ``x0`` (rotation
    vector, translation), and that pose: the p-norm of the mark residuals minimized by
    least squares for p = 4 ... 64, each from the previous optimum, then SLSQP on the
    epigraph form ``min ρ s.t. |r_j| <= ρ`` from the best pose; every candidate counts by
    the max it actually has."""

    def worst(x: np.ndarray) -> float:
        v = float(np.linalg.norm(marks(x, k), axis=1).max())
        return v if np.isfinite(v) else np.inf

    best_x, best = x0, worst(x0)
    x = x0
    for p in (4, 8, 16, 32, 64):

        def residual(x, p=p):
            # r_j with sum_j r_j^2 = |d|_p^2 exactly, computed scaled by m = max d (no
            # overflow): r_j = m u_j^(p/2) S^(1/p - 1/2), u = d/m, S = sum u^p
            d = np.linalg.norm(marks(x, k), axis=1)
            m = max(float(d.max()), 1e-300)
            u = d / m
            return m * u ** (p / 2) * float(np.sum(u**p)) ** (1 / p - 0.5)

        x = least_squares(residual, x, xtol=1e-12, ftol=1e-12, gtol=1e-12).x
        if worst(x) < best:
            best_x, best = x, worst(x)
    sol = minimize(
        lambda z: z[6],
        np.append(best_x, best),
        method="SLSQP",
        constraints=[
            {"type": "ineq", "fun": lambda z: z[6] - np.linalg.norm(marks(z[:6], k), axis=1)}
        ],
        options={"maxiter": 500, "ftol": 1e-12},
    )
    if worst(sol.x[:6]) < best:
        return worst(sol.x[:6]), sol.x[:6]
    return best, best_x


@dataclass(frozen=True)
class ConsistencyBound:
    """lsq_px, minimax_px: the largest over the samples of the per-mark residual of the
    best true-target pose (least squares, minimax; ``minimax_px <= lsq_px``); worst_sample:
    the index of the sample with the largest least-squares residual."""

    lsq_px: float
    minimax_px: float
    worst_sample: int


def reference_consistency(
    camera: Camera,
    points: np.ndarray,
    features: np.ndarray,
    start_rotation: np.ndarray,
    start_translation: np.ndarray,
    *,
    every: int = 1,
    minimax_from_px: float = MINIMAX_FROM_PX,
) -> ConsistencyBound:
    """The distance of the planned images to the images of the true target.

    camera: the true intrinsics; points: (n, 3) meters in ``F*``; features: (N, n, 2)
    pixels, the planned samples; start_rotation (3, 3), start_translation (3,) meters: the
    pose ``*M_c`` the fit of the first sample starts from (each later fit is warm-started
    from the previous one); every: fit every ``every``-th sample (and the last).
    """
    P = np.asarray(points, dtype=float)
    F = np.asarray(features, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3 or F.ndim != 3 or F.shape[1:] != (len(P), 2) or len(F) == 0:
        raise ValueError(
            f"points (n, 3) and features (N >= 1, n, 2) expected, got {P.shape} and {F.shape}"
        )
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")

    def marks(x: np.ndarray, k: int) -> np.ndarray:
        R = Rotation.from_rotvec(x[:3]).as_matrix()
        px, _ = camera.project_pose(P, R, x[3:])
        return px - F[k]

    x = np.concatenate(
        [
            Rotation.from_matrix(start_rotation).as_rotvec(),
            np.asarray(start_translation, dtype=float),
        ]
    )
    worst_lsq, worst_mm, worst_k = 0.0, 0.0, 0
    for k in sorted(set(range(0, len(F), every)) | {len(F) - 1}):
        x = least_squares(
            lambda x, k=k: marks(x, k).ravel(), x, xtol=1e-12, ftol=1e-12, gtol=1e-12
        ).x
        lsq = float(np.linalg.norm(marks(x, k), axis=1).max())
        mm = lsq
        if lsq > minimax_from_px:
            mm = min(mm, _minimax(marks, k, x)[0])
        if lsq > worst_lsq:
            worst_lsq, worst_k = lsq, k
        worst_mm = max(worst_mm, mm)
    return ConsistencyBound(lsq_px=worst_lsq, minimax_px=worst_mm, worst_sample=worst_k)
