"""The two-view (epipolar) geometry and the essential-matrix route.

Normalized 8-point essential matrix ``E`` (``m_i^T E m* = 0``), its four decompositions,
linear triangulation in ``F*``, Sampson distances (pixels) and the structure-free refinement
of ``(R, t/|t|)`` on them, the plane ``Pi`` fitted through triangulated marks and everything
divided by ``d*`` (:func:`state_from_points`), the best-conditioned triple of marks to define
``Pi`` (:func:`choose_triple`), and the essential route (:func:`essential_route`).
Frames: ``F*`` (desired camera), placement convention ``X* = R @ X_c + t``.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

from ..camera import Camera, to_camera_frame
from ..errors import DegenerateConfiguration, ReconstructionFailed
from ..parameterization import rotation_from_utheta, skew
from .geometry import collinearity, cross, hartley, homog, plane_through
from .result import State
from .tolerances import COLLINEAR_TOL, EXACT_RMS_PX

#: Above this many marks, :func:`choose_triple` searches a farthest-point sample of them.
_MAX_TRIPLE_SEARCH = 40


def estimate_essential(ms: np.ndarray, mi: np.ndarray) -> np.ndarray:
    """Normalized 8-point ``E`` (3, 3) with ``m_i^T E m* = 0``, singular values (1, 1, 0).

    ms, mi: (n, 2) normalized coordinates of the marks in the desired and initial images.
    """
    Ts, xs = hartley(ms)
    Ti, xi = hartley(mi)
    A = np.einsum("ni,nj->nij", homog(xi), homog(xs)).reshape(len(ms), 9)
    _, s, Vt = np.linalg.svd(A)
    if len(s) < 8 or s[7] < 1e-10 * s[0]:
        raise DegenerateConfiguration(
            "the marks do not determine the epipolar geometry (coplanar target, pure rotation "
            "or too few marks in general position)"
        )
    E = Ti.T @ Vt[-1].reshape(3, 3) @ Ts
    U, _, Wt = np.linalg.svd(E)
    return U @ np.diag([1.0, 1.0, 0.0]) @ Wt


def decompose_essential(E: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The four ``(R, t)`` (placement convention, ``|t| = 1``) with ``E ~ [T]x R_Ma``."""
    U, _, Vt = np.linalg.svd(E)
    if np.linalg.det(U) < 0:
        U[:, 2] *= -1.0
    if np.linalg.det(Vt) < 0:
        Vt[2] *= -1.0
    W = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T = U[:, 2]
    out = []
    for R_ma in (U @ W @ Vt, U @ W.T @ Vt):
        for sign in (1.0, -1.0):
            out.append((R_ma.T.copy(), -R_ma.T @ (sign * T)))
    return out


def triangulate(R: np.ndarray, t: np.ndarray, ms: np.ndarray, mi: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation in ``F*`` (n, 3) of normalized marks ms, mi (n, 2).

    Cameras ``[I | 0]`` (desired) and ``[R^T | -R^T t]`` (initial).  Points at infinity get
    ``nan``.
    """
    P2 = np.column_stack([R.T, -R.T @ t])
    n = len(ms)
    A = np.zeros((n, 4, 4))
    A[:, 0, 0] = -1.0
    A[:, 0, 2] = ms[:, 0]
    A[:, 1, 1] = -1.0
    A[:, 1, 2] = ms[:, 1]
    A[:, 2, :] = mi[:, 0:1] * P2[2] - P2[0]
    A[:, 3, :] = mi[:, 1:2] * P2[2] - P2[1]
    _, _, Vt = np.linalg.svd(A)
    X = Vt[:, -1, :]
    w = X[:, 3]
    scale = np.linalg.norm(X[:, :3], axis=1)
    good = np.abs(w) > 1e-12 * scale
    out = np.full((n, 3), np.nan)
    out[good] = X[good, :3] / w[good, None]
    return out


def sampson_px(
    camera: Camera, R: np.ndarray, t: np.ndarray, initial: np.ndarray, desired: np.ndarray
) -> np.ndarray:
    """Sampson distances (pixels, (n,)) of the marks to the epipolar geometry of ``(R, t)``."""
    E = skew(-R.T @ t) @ R.T  # m_i^T E m* = 0
    F = camera.K_inv.T @ E @ camera.K_inv
    pi, ps = homog(initial), homog(desired)
    Fx = ps @ F.T
    Ftx = pi @ F
    num = np.sum(pi * Fx, axis=1)
    den = np.sqrt(Fx[:, 0] ** 2 + Fx[:, 1] ** 2 + Ftx[:, 0] ** 2 + Ftx[:, 1] ** 2)
    return num / np.maximum(den, 1e-300)


def refine_epipolar(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Refine ``(R, t/|t|)`` (5 DOF) by least squares on the Sampson distances (pixels).

    A structure-free first step before the bundle adjustment: it needs no depths, so it
    cannot fall into the degenerate minima (marks sent to infinity or onto a camera center)
    that a bundle adjustment started from a poor 8-point estimate sometimes reaches.
    Returns ``(R, t)`` with ``|t|`` kept.
    """
    from scipy.optimize import least_squares

    t0 = t / np.linalg.norm(t)
    basis = np.linalg.svd(t0[None, :])[2][1:]

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tt = t0 + x[3:5] @ basis
        return R @ rotation_from_utheta(x[:3]), tt / np.linalg.norm(tt)

    def fun(x: np.ndarray) -> np.ndarray:
        return sampson_px(camera, *unpack(x), initial, desired)

    x0 = np.zeros(5)
    r0 = fun(x0)
    if math.sqrt(float(np.mean(r0**2))) < EXACT_RMS_PX:
        return R, t
    sol = least_squares(
        fun, x0, method="lm", x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=200
    )
    if sol.cost < 0.5 * float(r0 @ r0):
        R2, t2 = unpack(sol.x)
        return R2, t2 * np.linalg.norm(t)
    return R, t


def essential_points(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, refine: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """8-point ``E``, cheirality, (Sampson refinement), triangulation.

    initial, desired: (n, 2) pixels.  Returns ``(R, t (|t| = 1), X (n, 3) in F*)``.
    """
    ms = camera.normalize(desired)
    mi = camera.normalize(initial)
    n = len(ms)
    E = estimate_essential(ms, mi)
    best = None
    for R, t in decompose_essential(E):
        X = triangulate(R, t, ms, mi)
        Zc = to_camera_frame(X, R, t)[:, 2]
        good = np.isfinite(X[:, 2]) & (X[:, 2] > 0) & (Zc > 0)
        count = int(good.sum())
        if best is None or count > best[0]:
            best = (count, R, t, X)
    assert best is not None
    count, R, t, X = best
    if count < n:
        raise ReconstructionFailed(
            f"no physically valid reconstruction: with the best epipolar solution {n - count} "
            f"of {n} marks would lie behind a camera"
        )
    if refine:
        R2, t2 = refine_epipolar(camera, initial, desired, R, t)
        X2 = triangulate(R2, t2, ms, mi)
        Zc2 = ((X2 - t2) @ R2)[:, 2]
        if np.all(np.isfinite(X2[:, 2])) and np.all(X2[:, 2] > 0) and np.all(Zc2 > 0):
            R, t, X = R2, t2, X2
    return R, t, X


def state_from_points(R: np.ndarray, t: np.ndarray, X: np.ndarray, plane: tuple[int, ...]) -> State:
    """Fit ``Pi`` through the marks ``plane`` of the triangulated ``X`` (exact for 3, least
    squares for more), divide by ``d*``, put the plane marks on ``Pi`` along their rays.

    R, t: the initial camera's placement in ``F*``; X: (n, 3) marks in ``F*`` at the scale of
    ``t``.
    """
    Q = X[list(plane)]
    if len(plane) == 3:
        nrm = cross(Q[1] - Q[0], Q[2] - Q[0])
        nn = np.linalg.norm(nrm)
        if nn <= 1e-12 * max(np.linalg.norm(Q[1] - Q[0]), np.linalg.norm(Q[2] - Q[0])) ** 2:
            raise DegenerateConfiguration(f"the plane marks {list(plane)} are collinear in space")
        nrm = nrm / nn
        d = float(nrm @ Q[0])
    else:
        nrm, c = plane_through(Q)
        d = float(nrm @ c)
    if d < 0:
        nrm, d = -nrm, -d
    if d <= 1e-9 * float(np.max(np.linalg.norm(Q, axis=1))):
        raise DegenerateConfiguration(
            f"the plane through marks {list(plane)} passes through the desired camera center"
        )
    P = X / d
    ms_hat = P[:, :2] / P[:, 2:3]
    kappa = (P @ nrm - 1.0) / P[:, 2]
    kappa[list(plane)] = 0.0
    return State(R, t / d, nrm, ms_hat, kappa)


def essential_state(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, plane: tuple[int, ...]
) -> State:
    """The essential-matrix solution over all marks (:func:`essential_points`, refined) with
    ``Pi`` fitted through the marks ``plane`` (:func:`state_from_points`)."""
    R, t, X = essential_points(camera, initial, desired)
    return state_from_points(R, t, X, plane)


def choose_triple(
    Xs: np.ndarray, Xi: np.ndarray, initial: np.ndarray, desired: np.ndarray
) -> tuple[int, int, int]:
    """Best-conditioned triple of marks to define ``Pi``.

    Xs, Xi: (n, 3) the marks in ``F*`` and in the initial camera frame (any common scale).
    Criterion: minimize ``max(cond([X*_a X*_b X*_c]), cond([X_a X_b X_c]))``: the plane through
    the three marks is ``q^T X = 1`` with ``q = n/d = M^-T 1``, so the condition number of
    ``M`` bounds the relative error of ``n*/d*`` (and hence of ``t_d``, ``kappa``, ``P``); it
    blows up for small or sliver triangles and for planes passing near either camera center.
    Triples collinear in either image are excluded.  Above ``_MAX_TRIPLE_SEARCH`` marks the
    search runs over a farthest-point sample of the marks.
    """
    n = len(Xs)
    cand = np.arange(n)
    if n > _MAX_TRIPLE_SEARCH:
        cand = _farthest_point_sample(Xs, _MAX_TRIPLE_SEARCH)
    triples = np.array(list(itertools.combinations(cand, 3)))
    best, best_cost = None, math.inf
    costs = []
    for X in (Xs, Xi):
        s = np.linalg.svd(X[triples], compute_uv=False)
        with np.errstate(divide="ignore"):
            costs.append(np.where(s[:, 2] > 0, s[:, 0] / s[:, 2], np.inf))
    cost = np.maximum(costs[0], costs[1])
    for k in np.argsort(cost, kind="stable"):
        tri = triples[k]
        if not np.isfinite(cost[k]):
            break
        if min(collinearity(initial[tri]), collinearity(desired[tri])) < COLLINEAR_TOL:
            continue
        best, best_cost = tuple(int(i) for i in tri), cost[k]
        break
    if best is None or not np.isfinite(best_cost):
        raise DegenerateConfiguration(
            "no three marks define a usable reference plane: every triple is collinear in an image"
        )
    return best  # type: ignore[return-value]


def _farthest_point_sample(Xs: np.ndarray, count: int) -> np.ndarray:
    """Sorted indices of ``count`` marks of ``Xs`` (n, 3): the farthest from the centroid,
    then repeatedly the farthest from those chosen."""
    chosen = [int(np.argmax(np.linalg.norm(Xs - Xs.mean(0), axis=1)))]
    dmin = np.linalg.norm(Xs - Xs[chosen[0]], axis=1)
    while len(chosen) < count:
        k = int(np.argmax(dmin))
        chosen.append(k)
        dmin = np.minimum(dmin, np.linalg.norm(Xs - Xs[k], axis=1))
    return np.array(sorted(chosen))


def essential_route(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: tuple[int, ...] | None,
    refine: bool,
) -> tuple[State, tuple[int, ...]]:
    """General route: ``E``, triangulation, ``Pi`` through 3 marks (chosen if ``None``).

    Returns ``(state, plane)``; the final bundle adjustment is the caller's.
    """
    R, t, X = essential_points(camera, initial, desired, refine)
    if plane is None:
        plane = choose_triple(X, to_camera_frame(X, R, t), initial, desired)
    return state_from_points(R, t, X, plane), plane
