"""Scaled Euclidean reconstruction from the initial and desired images (paper §3.1-3.3).

Given the pixels of the same ``n`` marks in the initial and in the desired image, recover what
the paper needs to plan a path without a model of the target:

* the rotation ``*R_i`` and the scaled translation ``t_d = *t_i / d*`` of the initial camera,
  placed in the desired camera frame ``F*`` (``X* = R @ X_c + t``);
* the unit normal ``n*`` of the reference plane ``Pi: n*^T X* = d*`` (``d* > 0``);
* the parallax ``kappa_j = d_j / Z*_j`` of every mark (eq. 16), ``d_j = n*^T X*_j - d*``;
* the scaled marks ``P_j = X*_j / d* = m*_j / (n*^T m*_j - kappa_j)``;
* the pixel homography ``G = K H K^-1`` of ``Pi`` with ``H = R^T - R^T t_d n*^T`` (eqs. 11-13).

Two routes (``docs/reconstruction.md``):

``"homography"``
    four or more marks of ``Pi`` are given: normalized DLT for ``G`` (eq. 9 with ``beta_j=0``),
    ``H = K^-1 G K`` (eq. 11), analytic decomposition of ``H`` (eq. 12) into up to four
    ``(R, t_d, n*)``, physical validity (positive depths), and the parallax of the other marks
    from eq. 15/16 picks the right solution.
``"essential"``
    three marks of ``Pi`` (or none: the best-conditioned triple is chosen): normalized
    8-point essential matrix, cheirality, linear triangulation, ``Pi`` through the three marks,
    everything divided by ``d*``.

Both routes end with a bundle adjustment (Gaussian maximum likelihood) of the reprojection
error in both images over ``(R, t_d, n*, desired-image positions, off-plane depths)`` with the
marks of ``Pi`` kept on ``Pi``; it is kept only when it lowers the error and keeps every depth
positive, and skipped on the homography route when the linear solution is decisive and
already reprojects within ``FAST_PX`` (noise-free images).  The essential route first
refines ``(R, t/|t|)`` on the Sampson distances; the homography route bundle-adjusts from every
valid decomposition and (n >= 8) from the essential-matrix solution, and keeps the lowest optimum.

Fallback: pixel noise on a plane seen nearly edge-on in an image can leave the homography
route without a physically valid solution, or three of four plane marks nearly collinear.
With n >= 8 marks the reconstruction then falls back to the essential-matrix solution over
all marks (or the homography's motions refined on the epipolar geometry) with ``Pi`` fitted
through the plane marks, bundle-adjusted with them on ``Pi``, if it explains the images within
``FALLBACK_MAX_PX``; ``method`` names the start used and a warning says why.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from .camera import Camera, to_camera_frame
from .errors import (
    DegenerateConfiguration,
    InvalidInput,
    PlanningError,
    ReconstructionFailed,
)
from .parameterization import right_jacobian, rotation_from_utheta, skew

__all__ = [
    "Reconstruction",
    "reconstruct",
    "estimate_homography",
    "compose_homography",
    "decompose_homography",
    "COPLANAR_TOL_PX",
    "COLLINEAR_TOL",
    "COLLINEAR_EXACT_TOL",
    "DUPLICATE_TOL",
    "COINCIDE_TOL_PX",
    "ALL_PLANAR_TOL_PX",
    "PLANE_FALSE_ALARM",
    "FALLBACK_MAX_PX",
    "PlaneOffset",
    "measure_plane_offset",
]

#: RMS symmetric transfer error (pixels) above which the marks given as ``plane`` are declared
#: not coplanar.  0.5 px image noise gives ~0.5 px; a mark 1 cm off a plane 0.5 m away seen
#: with a 0.5 m baseline gives tens of pixels.
COPLANAR_TOL_PX = 2.0
#: Collinearity measure (smallest / largest singular value of the centered pixels of a set of
#: marks, ~ height / base of a triangle) below which the marks are declared collinear.
COLLINEAR_TOL = 1e-3
#: Plane marks (>= 4, or three of four) with a collinearity measure below ``COLLINEAR_TOL``
#: but above this are *nearly* collinear: with n >= 8 marks they are not refused, the
#: reconstruction falls back (``FALLBACK_MAX_PX``).  Pixel noise leaves a triangle whose true
#: height is a few pixels below ``COLLINEAR_TOL`` (~0.1 px over a base of 100 px) in a few
#: percent of the images, but below this (~1e-7 px) with probability ~1e-7: marks that
#: collinear are noise-free images of collinear marks, whose homography is undetermined.
COLLINEAR_EXACT_TOL = 1e-9
#: Two marks closer than ``DUPLICATE_TOL`` times the image diagonal (pixels) are duplicates.
DUPLICATE_TOL = 1e-6
#: All marks within this many pixels in both images: the images coincide (zero-length plan).
COINCIDE_TOL_PX = 1e-9
#: General route: if one homography transfers *all* marks within this RMS (pixels), the
#: 8-point method is degenerate (coplanar target or pure rotation) and the homography route
#: over all marks is used instead.
ALL_PLANAR_TOL_PX = 0.5
#: Relative spread ``(sigma_1 - sigma_3)`` of the singular values of a normalized Euclidean
#: homography below which it is taken as a pure rotation (``t_d = 0``).
PURE_ROTATION_TOL = 1e-9
#: Homography route with off-plane marks, without refinement (exact data): the parallax test
#: (linear residuals) is decisive when the second valid decomposition's residual is
#: >= max(DECISIVE_RATIO * best, best + DECISIVE_PX), else an ambiguity warning is given.
#: With refinement, every start is bundle-adjusted and the lowest optimum kept; a warning is
#: given when another, distinct (> 0.5 deg) optimum is within AMBIGUOUS_RATIO of it.
DECISIVE_RATIO = 3.0
DECISIVE_PX = 1.0
AMBIGUOUS_RATIO = 1.5
#: Homography route without a physically valid solution (pixel noise on a plane seen nearly
#: edge-on): the fallback (the essential-matrix solution over all marks, or the homography's
#: motions refined on the epipolar geometry, then a bundle adjustment) is kept only when it
#: explains the images within this RMS reprojection residual (pixels), the transfer error that
#: ``COPLANAR_TOL_PX`` still ascribes to noise; 1 px noise gives 0.5-0.9 px, wrong
#: correspondences several pixels.
FALLBACK_MAX_PX = COPLANAR_TOL_PX
#: Homography route: when the best linear solution is decisive and already reprojects within
#: this RMS residual (pixels) -- noise-free images, up to their rounding -- the bundle
#: adjustment is skipped (it could only move the answer by ~1e-9 and costs ~20 ms).
FAST_PX = 1e-4

_MIN_MARKS = 4
_MIN_MARKS_GENERAL = 8
_MAX_TRIPLE_SEARCH = 40
_DENSE_MAX = 1500
_MAX_NFEV = 400
_EXACT_RMS_PX = 1e-9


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


# ------------------------------------------------------------------------------------------
# small helpers
# ------------------------------------------------------------------------------------------
def _homog(m: np.ndarray) -> np.ndarray:
    """(n, 2) -> (n, 3) by appending ones."""
    return np.column_stack([m, np.ones(len(m))])


def _hartley(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Similarity ``T`` (3, 3) moving ``pts`` (n, 2) to centroid 0, mean distance sqrt(2)."""
    c = pts.mean(axis=0)
    dist = np.linalg.norm(pts - c, axis=1).mean()
    s = math.sqrt(2.0) / dist if dist > 0 else 1.0
    T = np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])
    return T, (pts - c) * s


def _dehomog(x: np.ndarray) -> np.ndarray:
    """(n, 3) -> (n, 2) dividing by the last coordinate."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return x[:, :2] / x[:, 2:3]


def _collinearity(pts: np.ndarray) -> float:
    """Smallest / largest singular value of the centered pixels (n, 2); 0 means collinear."""
    s = np.linalg.svd(pts - pts.mean(axis=0), compute_uv=False)
    return float(s[1] / s[0]) if s[0] > 0 else 0.0


def _angle_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    """Angle (degrees) of the rotation ``R1^T R2``."""
    c = (float(np.trace(R1.T @ R2)) - 1.0) / 2.0
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def _project_initial(
    camera: Camera, R: np.ndarray, t_d: np.ndarray, P: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (n, 2) and scaled depths (n,) of scaled marks ``P`` (n, 3, F*) in the initial
    camera: ``X_c / d* = R^T (P - t_d)``."""
    return camera.project_pose(P, R, t_d)


def _residual_px(
    camera: Camera,
    R: np.ndarray,
    t_d: np.ndarray,
    P: np.ndarray,
    initial: np.ndarray,
    desired: np.ndarray,
) -> float:
    """RMS (pixels) of the 2-D reprojection distances of ``P`` in both images."""
    pi, _ = _project_initial(camera, R, t_d, P)
    ps, _ = camera.project(P)
    e = np.concatenate([np.sum((pi - initial) ** 2, axis=1), np.sum((ps - desired) ** 2, axis=1)])
    return float(math.sqrt(np.mean(e)))


# ------------------------------------------------------------------------------------------
# homography (eqs. 9, 11, 12)
# ------------------------------------------------------------------------------------------
def estimate_homography(desired: np.ndarray, initial: np.ndarray) -> tuple[np.ndarray, float]:
    """Normalized DLT estimate of the pixel homography ``G`` with ``p_i ~ G p*`` (eq. 9).

    desired, initial: (m, 2) pixels of ``m >= 4`` marks of one plane, same order.
    Hartley normalization of each image, SVD least squares over all marks, denormalization.
    Returns ``(G (3, 3), rms)``: ``G`` scaled to unit Frobenius norm (sign arbitrary) and the
    RMS (pixels) of the symmetric transfer distances ``|p_i - G p*|``, ``|p* - G^-1 p_i|``.
    Raises ``DegenerateConfiguration`` when the marks do not determine a homography (three of
    four collinear, all collinear...).
    """
    desired = np.asarray(desired, dtype=float)
    initial = np.asarray(initial, dtype=float)
    m = len(desired)
    if m < 4 or initial.shape != desired.shape:
        raise DegenerateConfiguration(f"a homography needs at least 4 matched marks, got {m}")
    Ts, xs = _hartley(desired)
    Ti, xi = _hartley(initial)
    A = np.zeros((2 * m, 9))
    x, y = xs[:, 0], xs[:, 1]
    u, v = xi[:, 0], xi[:, 1]
    one = np.ones(m)
    A[0::2, 3:6] = -np.column_stack([x, y, one])
    A[0::2, 6:9] = np.column_stack([v * x, v * y, v])
    A[1::2, 0:3] = np.column_stack([x, y, one])
    A[1::2, 6:9] = -np.column_stack([u * x, u * y, u])
    _, s, Vt = np.linalg.svd(A)
    if s[7] < 1e-9 * s[0]:
        raise DegenerateConfiguration(
            "the plane marks do not determine a homography: they are (nearly) collinear, or "
            "three of four of them are collinear"
        )
    Gn = Vt[-1].reshape(3, 3)
    G = np.linalg.solve(Ti, Gn @ Ts)
    G /= np.linalg.norm(G)
    try:
        fwd = _dehomog(_homog(desired) @ G.T) - initial
        bwd = _dehomog(_homog(initial) @ np.linalg.inv(G).T) - desired
        with np.errstate(all="ignore"):
            rms = math.sqrt(float(np.mean(np.concatenate([np.sum(fwd**2, 1), np.sum(bwd**2, 1)]))))
    except np.linalg.LinAlgError:
        rms = math.inf
    return G, rms if math.isfinite(rms) else math.inf


def compose_homography(
    rotation: np.ndarray, translation: np.ndarray, normal: np.ndarray
) -> np.ndarray:
    """Euclidean homography ``H = R^T - R^T t_d n*^T`` (eq. 12), (3, 3), normalized coordinates.

    rotation: (3, 3) ``*R_i``; translation: (3,) ``t_d = *t_i / d*``; normal: (3,) unit ``n*``
    (all in ``F*``).  For a mark of ``Pi``: ``X_c / Z* = H m*`` so ``m_i ~ H m*``; the pixel
    homography is ``G = K H K^-1`` (eq. 13).  Its middle singular value is 1.
    """
    R = np.asarray(rotation, dtype=float)
    t = np.asarray(translation, dtype=float).reshape(3)
    n = np.asarray(normal, dtype=float).reshape(3)
    return R.T - np.outer(R.T @ t, n)


def decompose_homography(H: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """All ``(R, t_d, n*)`` with ``H ~ R^T - R^T t_d n*^T`` (eq. 12), in this module's frames.

    H: (3, 3) Euclidean homography in normalized coordinates (``m_i ~ H m*``).  It is first
    divided by its middle singular value (a positive factor): its *sign* must be the physical
    one, i.e. ``(H m*)_3 > 0`` for the marks of the plane (positive depths), as ``reconstruct``
    ensures.  Method: Ma, Soatto, Kosecka, Sastry, *An Invitation to 3-D Vision*, §5.3.3
    (eigen-decomposition of ``H^T H``), translated from their ``X_2 = R X_1 + T`` to the
    placement convention: ``R = R_Ma^T``, ``t_d = -R_Ma^T T_Ma / d``.

    Returns four solutions ``(R (3, 3), t_d (3,), n (3,))`` (two pairs ``(t_d, n)``,
    ``(-t_d', -n')`` share ``R``), with no physical selection; the caller keeps those giving
    positive depths.  A pure rotation (all singular values 1 within ``PURE_ROTATION_TOL``)
    gives the single solution ``(H, 0, (0, 0, 1))`` (normal undetermined).
    """
    H = np.asarray(H, dtype=float)
    if H.shape != (3, 3) or not np.all(np.isfinite(H)):
        raise InvalidInput("the homography must be a finite 3x3 matrix", field="homography")
    s = np.linalg.svd(H, compute_uv=False)
    if s[1] <= 1e-12 * max(s[0], 1e-300):
        raise DegenerateConfiguration("the homography has rank < 2: it is not a plane homography")
    Hn = H / s[1]
    _, S, Vt = np.linalg.svd(Hn)
    if S[0] - S[2] < PURE_ROTATION_TOL:
        U, _, Wt = np.linalg.svd(Hn)
        R_ma = U @ Wt
        if np.linalg.det(R_ma) < 0:
            raise ReconstructionFailed("the homography is a reflection, not a rotation")
        return [(R_ma.T, np.zeros(3), np.array([0.0, 0.0, 1.0]))]
    V = Vt.T
    if np.linalg.det(V) < 0:
        V = -V
    v1, v2, v3 = V[:, 0], V[:, 1], V[:, 2]
    s1, s3 = S[0] ** 2, S[2] ** 2
    a = math.sqrt(max(1.0 - s3, 0.0))
    b = math.sqrt(max(s1 - 1.0, 0.0))
    c = math.sqrt(s1 - s3)
    out: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for u in ((a * v1 + b * v3) / c, (a * v1 - b * v3) / c):
        N = np.cross(v2, u)
        Hv2, Hu = Hn @ v2, Hn @ u
        Uf = np.column_stack([v2, u, N])
        Wf = np.column_stack([Hv2, Hu, np.cross(Hv2, Hu)])
        R_ma = Wf @ Uf.T
        T = (Hn - R_ma) @ N
        for sign in (1.0, -1.0):
            out.append((R_ma.T.copy(), -R_ma.T @ (sign * T), sign * N))
    return out


def _parallax(
    H: np.ndarray, R: np.ndarray, t_d: np.ndarray, ms: np.ndarray, mi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares ``kappa_j`` of ``mu m_i = H m* + kappa R^T t_d`` (eq. 15 normalized).

    ms, mi: (n, 3) homogeneous normalized coordinates.  Returns ``(kappa (n,), ok (n,))``;
    ``ok`` is False where the mark is imaged at the epipole (kappa undetermined, set to 0).
    """
    b = R.T @ t_d
    c1 = np.cross(mi, ms @ H.T)
    c2 = np.cross(mi, b)
    den = np.sum(c2 * c2, axis=1)
    ok = den > 1e-24 * np.sum(mi * mi, axis=1) * max(float(b @ b), 1e-300)
    kappa = np.where(ok, -np.sum(c1 * c2, axis=1) / np.where(ok, den, 1.0), 0.0)
    return kappa, ok


# ------------------------------------------------------------------------------------------
# essential matrix
# ------------------------------------------------------------------------------------------
def _essential(ms: np.ndarray, mi: np.ndarray) -> np.ndarray:
    """Normalized 8-point ``E`` (3, 3) with ``m_i^T E m* = 0``, singular values (1, 1, 0)."""
    Ts, xs = _hartley(ms)
    Ti, xi = _hartley(mi)
    A = np.einsum("ni,nj->nij", _homog(xi), _homog(xs)).reshape(len(ms), 9)
    _, s, Vt = np.linalg.svd(A)
    if len(s) < 8 or s[7] < 1e-10 * s[0]:
        raise DegenerateConfiguration(
            "the marks do not determine the epipolar geometry (coplanar target, pure rotation "
            "or too few marks in general position)"
        )
    E = Ti.T @ Vt[-1].reshape(3, 3) @ Ts
    U, _, Wt = np.linalg.svd(E)
    return U @ np.diag([1.0, 1.0, 0.0]) @ Wt


def _decompose_essential(E: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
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


def _triangulate(R: np.ndarray, t: np.ndarray, ms: np.ndarray, mi: np.ndarray) -> np.ndarray:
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


def _choose_triple(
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
        chosen = [int(np.argmax(np.linalg.norm(Xs - Xs.mean(0), axis=1)))]
        dmin = np.linalg.norm(Xs - Xs[chosen[0]], axis=1)
        while len(chosen) < _MAX_TRIPLE_SEARCH:
            k = int(np.argmax(dmin))
            chosen.append(k)
            dmin = np.minimum(dmin, np.linalg.norm(Xs - Xs[k], axis=1))
        cand = np.array(sorted(chosen))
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
        if min(_collinearity(initial[tri]), _collinearity(desired[tri])) < COLLINEAR_TOL:
            continue
        best, best_cost = tuple(int(i) for i in tri), cost[k]
        break
    if best is None or not np.isfinite(best_cost):
        raise DegenerateConfiguration(
            "no three marks define a usable reference plane: every triple is collinear in an image"
        )
    return best  # type: ignore[return-value]


# ------------------------------------------------------------------------------------------
# bundle adjustment
# ------------------------------------------------------------------------------------------
@dataclass
class _State:
    R: np.ndarray
    t: np.ndarray
    n: np.ndarray
    ms: np.ndarray  # (n, 2) normalized desired coordinates of the marks
    kappa: np.ndarray  # (n,)

    def points(self) -> np.ndarray:
        mh = _homog(self.ms)
        return mh / (mh @ self.n - self.kappa)[:, None]


def _valid(state: _State) -> bool:
    """All marks at finite positive depth in both cameras."""
    with np.errstate(all="ignore"):
        P = state.points()
        Zs = P[:, 2]
        Zc = to_camera_frame(P, state.R, state.t)[:, 2]
        return bool(np.all(np.isfinite(P)) and np.all(Zs > 0) and np.all(Zc > 0))


def _refine(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, state: _State, on_plane: np.ndarray
) -> _State:
    """Bundle adjustment (see ``_bundle_adjust``), floating-point warnings silenced: trial
    steps may send a mark to infinity; such states are rejected, not reported."""
    with np.errstate(all="ignore"):
        return _bundle_adjust(camera, initial, desired, state, on_plane)


def _bundle_adjust(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, state: _State, on_plane: np.ndarray
) -> _State:
    """Minimise the pixel reprojection error in both images (Gaussian ML), analytic Jacobian.

    Parameters: rotation increment ``w`` (``R = R0 exp([w]x)``, 3), ``t_d`` (3), normal
    increment in its tangent plane (2), desired-image normalized positions (2 n), and for the
    off-plane marks the log of their inverse scaled depth ``lambda = log(d*/Z*)`` (so that
    ``Z* > 0`` always; ``kappa = n*^T m* - d*/Z*``).  Marks with ``on_plane`` have
    ``kappa = 0``: they stay on ``Pi`` (``n*^T P = 1``).  Residuals: pixels, desired image then
    initial image.  Returns the input state unless the optimum is better and valid.
    """
    from scipy.optimize import least_squares
    from scipy.sparse import coo_matrix

    n = len(initial)
    free = np.flatnonzero(~on_plane)
    nf = len(free)
    R0, n0 = state.R, state.n
    basis = np.linalg.svd(n0[None, :])[2][1:]  # (2, 3) orthonormal, ⊥ n0
    w0 = _homog(state.ms[free]) @ n0 - state.kappa[free]
    if np.any(w0 <= 0):
        return state
    x0 = np.concatenate([np.zeros(3), state.t, np.zeros(2), state.ms.ravel(), np.log(w0)])
    a = camera.K[:2, :2]
    npar = len(x0)
    dense = npar <= _DENSE_MAX
    # sparsity pattern (rows, cols) of the Jacobian, fixed
    j_idx = np.arange(n)
    rs = 2 * j_idx[:, None, None] + np.arange(2)[None, :, None]  # (n, 2, 1)
    ri = 2 * n + rs
    cm = 8 + 2 * j_idx[:, None, None] + np.arange(2)[None, None, :]  # (n, 1, 2)
    ck = 8 + 2 * n + np.arange(nf)

    def unpack(x: np.ndarray) -> _State:
        R = R0 @ rotation_from_utheta(x[:3])
        nn = n0 + x[6:8] @ basis
        nn = nn / np.linalg.norm(nn)
        ms = x[8 : 8 + 2 * n].reshape(n, 2)
        kappa = np.zeros(n)
        kappa[free] = _homog(ms[free]) @ nn - np.exp(x[8 + 2 * n :])
        return _State(R, x[3:6].copy(), nn, ms, kappa)

    def fun(x: np.ndarray) -> np.ndarray:
        s = unpack(x)
        P = s.points()
        pi, _ = _project_initial(camera, s.R, s.t, P)
        ps = camera.to_pixels(s.ms)
        r = np.concatenate([(ps - desired).ravel(), (pi - initial).ravel()])
        return np.where(np.isfinite(r), r, 1e6)

    def jac(x: np.ndarray):
        s = unpack(x)
        mh = _homog(s.ms)
        w = mh @ s.n - s.kappa
        P = mh / w[:, None]
        Xc = to_camera_frame(P, s.R, s.t)
        Z = Xc[:, 2]
        Jp = np.zeros((n, 2, 3))
        Jp[:, 0, 0] = 1.0 / Z
        Jp[:, 1, 1] = 1.0 / Z
        Jp[:, :, 2] = -Xc[:, :2] / Z[:, None] ** 2
        Jp = np.einsum("ab,nbc->nac", a, Jp)  # d pixel / d Xc
        JpRt = Jp @ s.R.T  # d pixel / d P
        Jr = right_jacobian(x[:3])
        skX = np.zeros((n, 3, 3))
        skX[:, 0, 1], skX[:, 0, 2] = -Xc[:, 2], Xc[:, 1]
        skX[:, 1, 0], skX[:, 1, 2] = Xc[:, 2], -Xc[:, 0]
        skX[:, 2, 0], skX[:, 2, 1] = -Xc[:, 1], Xc[:, 0]
        d_w = Jp @ skX @ Jr  # (n, 2, 3)
        d_t = -JpRt  # (n, 2, 3)
        v = n0 + x[6:8] @ basis
        dn_da = (np.eye(3) - np.outer(s.n, s.n)) / np.linalg.norm(v) @ basis.T  # (3, 2)
        # plane marks: P = m / (n^T m); off-plane marks: P = m / exp(lambda)
        dP_dn = -P[:, :, None] * mh[:, None, :] / w[:, None, None]  # (n, 3, 3)
        dP_dn[free] = 0.0
        d_a = JpRt @ dP_dn @ dn_da  # (n, 2, 2)
        Pn = P[:, :, None] * s.n[None, None, :2]
        Pn[free] = 0.0
        dP_dm = (np.eye(3)[None, :, :2] - Pn) / w[:, None, None]
        d_m = JpRt @ dP_dm  # (n, 2, 2)
        d_k = -np.einsum("nab,nb->na", JpRt, P)  # (n, 2) d / d lambda
        glob = np.concatenate([d_w, d_t, d_a], axis=2)  # (n, 2, 8)
        vals = [np.broadcast_to(a, (n, 2, 2)).ravel(), glob.ravel(), d_m.ravel(), d_k[free].ravel()]
        rows = [
            np.broadcast_to(rs, (n, 2, 2)).ravel(),
            np.broadcast_to(ri, (n, 2, 8)).ravel(),
            np.broadcast_to(ri, (n, 2, 2)).ravel(),
            ri[free, :, 0].ravel(),
        ]
        cols = [
            np.broadcast_to(cm, (n, 2, 2)).ravel(),
            np.broadcast_to(np.arange(8)[None, None, :], (n, 2, 8)).ravel(),
            np.broadcast_to(cm, (n, 2, 2)).ravel(),
            np.broadcast_to(ck[:, None], (nf, 2)).ravel(),
        ]
        J = coo_matrix(
            (np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
            shape=(4 * n, npar),
        )
        if dense:
            J = J.toarray()
            J[~np.isfinite(J)] = 0.0
            return J
        J = J.tocsr()
        J.data[~np.isfinite(J.data)] = 0.0
        return J

    r0 = fun(x0)
    cost0 = 0.5 * float(r0 @ r0)
    if math.sqrt(2.0 * cost0 / (2 * n)) < _EXACT_RMS_PX:
        return state
    sol = least_squares(
        fun,
        x0,
        jac=jac,
        method="lm" if dense else "trf",
        x_scale="jac",
        ftol=1e-12,
        xtol=1e-12,
        gtol=1e-12,
        max_nfev=_MAX_NFEV,
    )
    refined = unpack(sol.x)
    if sol.cost < cost0 and _valid(refined):
        return refined
    return state


def _as_pixels(value: object, field: str) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InvalidInput(
            f"{field} must be an (n, 2) array of pixel coordinates: {exc}", field=field
        ) from None
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InvalidInput(
            f"{field} must have shape (n, 2) (pixel u, v per mark), got shape {arr.shape}",
            field=field,
        )
    bad = np.flatnonzero(~np.all(np.isfinite(arr), axis=1))
    if bad.size:
        raise InvalidInput(
            f"{field} has non-finite pixel coordinates (nan or inf) at marks {bad.tolist()}",
            field=field,
        )
    return arr


def _as_plane(plane: Sequence[int] | None, n: int) -> tuple[int, ...] | None:
    if plane is None:
        return None
    try:
        items = list(plane)
    except TypeError:
        raise InvalidInput("plane must be a list of mark indices", field="plane") from None
    out = []
    for v in items:
        if isinstance(v, bool | np.bool_) or not isinstance(v, int | np.integer):
            raise InvalidInput(f"plane indices must be integers, got {v!r}", field="plane")
        if not 0 <= int(v) < n:
            raise InvalidInput(
                f"plane index {int(v)} is out of range: there are {n} marks "
                f"(valid indices 0..{n - 1})",
                field="plane",
            )
        out.append(int(v))
    if len(set(out)) != len(out):
        dup = sorted({v for v in out if out.count(v) > 1})
        raise InvalidInput(f"plane indices are repeated: {dup}", field="plane")
    return tuple(out)


def _check_duplicates(pts: np.ndarray, tol: float, image: str) -> None:
    from scipy.spatial import cKDTree

    pairs = cKDTree(pts).query_pairs(tol)
    if pairs:
        a, b = min(pairs)
        raise DegenerateConfiguration(
            f"duplicate marks: marks {a} and {b} are at the same pixel in the {image} image "
            f"(closer than {tol:.3g} px); every mark must be distinct"
        )


def _check_plane_shape(
    plane: tuple[int, ...], initial: np.ndarray, desired: np.ndarray, tolerate: bool = False
) -> str | None:
    """Refuse plane marks collinear in an image, and 4 plane marks of which 3 are.

    tolerate (with >= 4 plane marks): marks only *nearly* collinear (collinearity measure
    between ``COLLINEAR_EXACT_TOL`` and ``COLLINEAR_TOL``) are not refused; the description
    of the first such set is returned instead (the homography route cannot be used, its
    fallback can).  Returns ``None`` when there is none.
    """
    near: list[str] = []
    tolerate = tolerate and len(plane) >= 4

    def check(pts: np.ndarray, image: str, marks: list[int], what: str, why: str) -> None:
        c = _collinearity(pts[marks])
        if c >= COLLINEAR_TOL:
            return
        if not tolerate or c < COLLINEAR_EXACT_TOL:
            raise DegenerateConfiguration(f"{what} are collinear in the {image} image: {why}")
        near.append(
            f"{what} are nearly collinear in the {image} image (collinearity {c:.2g} "
            f"< {COLLINEAR_TOL:g}): the plane homography is ill-conditioned"
        )

    for pts, image in ((initial, "initial"), (desired, "desired")):
        check(
            pts, image, list(plane), f"the plane marks {list(plane)}", "they do not define a plane"
        )
        if len(plane) == 4:
            for tri in itertools.combinations(plane, 3):
                check(
                    pts,
                    image,
                    list(tri),
                    f"three of the four plane marks, {list(tri)},",
                    "the homography of the plane is undetermined",
                )
    return near[0] if near else None


# ------------------------------------------------------------------------------------------
# the two routes
# ------------------------------------------------------------------------------------------
def _homography_route(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: tuple[int, ...],
    warnings: list[str],
    refine: bool,
    check_coplanar: bool = True,
) -> tuple[_State, bool]:
    """Homography route (eqs. 9-12, 15-16).  Returns ``(state, already_refined)``."""
    K, Kinv = camera.K, camera.K_inv
    on = np.zeros(len(initial), dtype=bool)
    on[list(plane)] = True
    G, rms = estimate_homography(desired[on], initial[on])
    if check_coplanar and rms > COPLANAR_TOL_PX:
        raise DegenerateConfiguration(
            f"the marks given as the plane {list(plane)} are not coplanar: the best homography "
            f"leaves an RMS transfer error of {rms:.3g} px (tolerance {COPLANAR_TOL_PX} px)",
            field="plane",
        )
    ms = _homog(camera.normalize(desired))
    mi = _homog(camera.normalize(initial))
    H = Kinv @ G @ K
    H /= np.linalg.svd(H, compute_uv=False)[1]
    z = (ms[on] @ H.T)[:, 2]
    if np.all(z < 0):
        H = -H
    elif not np.all(z > 0):
        raise ReconstructionFailed(
            "no physically valid reconstruction: the plane homography puts some plane marks "
            "behind the initial camera"
        )
    off = ~on
    cands: list[tuple[float, float, int, _State]] = []
    for R, t_d, nrm in decompose_homography(H):
        if np.linalg.det(R) < 0.5:
            continue
        if not np.all(ms[on] @ nrm > 0):  # plane marks in front of F* (d* > 0)
            continue
        kappa = np.zeros(len(ms))
        pure = float(np.linalg.norm(t_d)) == 0.0
        if off.any() and not pure:
            k_off, ok = _parallax(H, R, t_d, ms[off], mi[off])
            kappa[off] = k_off
            if not ok.all():
                warnings.append(
                    "some marks are imaged at the epipole: their parallax is "
                    "undetermined and was set to 0"
                )
        st = _State(R, t_d, nrm, ms[:, :2].copy(), kappa)
        if not _valid(st):
            continue
        res = _residual_px(camera, R, t_d, st.points(), initial, desired)
        cands.append((res, -nrm[2], len(cands), st))
    if not cands:
        raise ReconstructionFailed(
            "no physically valid reconstruction: every decomposition of the plane homography "
            "puts some mark behind a camera"
        )
    if np.linalg.norm(cands[0][3].t) == 0.0:
        warnings.append(
            "pure rotation between the images: the scaled translation is 0, the "
            "plane normal (set to (0, 0, 1)) and the parallax of off-plane marks "
            "(set to 0) are undetermined"
        )
        return cands[0][3], False
    if not off.any():
        cands.sort(key=lambda c: (c[1], c[2]))
        if len(cands) > 1:
            warnings.append(
                "the homography decomposition is ambiguous for a planar-only target: two "
                "physically valid solutions; kept the one whose plane normal is most aligned "
                "with the desired optical axis"
            )
        return cands[0][3], False
    cands.sort(key=lambda c: (c[0], c[2]))
    best = cands[0]
    decisive = len(cands) == 1 or cands[1][0] >= max(
        DECISIVE_RATIO * best[0], best[0] + DECISIVE_PX
    )
    if decisive and best[0] < FAST_PX:
        return best[3], True
    if not refine or best[0] < _EXACT_RMS_PX:
        if not decisive:
            warnings.append(
                f"the homography decomposition is ambiguous: the parallax of the off-plane "
                f"marks fits two solutions almost equally ({best[0]:.3g} px vs "
                f"{cands[1][0]:.3g} px); kept the better one"
            )
        return best[3], False
    # bundle-adjust from every valid decomposition and, with >= 8 marks, from the
    # essential-matrix solution too; keep the lowest optimum
    starts = [c[3] for c in cands]
    if len(initial) >= _MIN_MARKS_GENERAL:
        try:
            R, t, X = _essential_points(camera, initial, desired)
            starts.append(_state_from_points(R, t, X, plane))
        except (DegenerateConfiguration, ReconstructionFailed):
            pass
    refined = []
    for k, st0 in enumerate(starts):
        st = _refine(camera, initial, desired, st0, on)
        refined.append((_residual_px(camera, st.R, st.t, st.points(), initial, desired), k, st))
    refined.sort(key=lambda r: (r[0], r[1]))
    e0, _, s0 = refined[0]
    for e1, _, s1 in refined[1:]:
        if e1 >= AMBIGUOUS_RATIO * e0:
            break
        if (
            _angle_deg(s0.R, s1.R) > 0.5
            or math.degrees(math.acos(min(1.0, abs(float(s0.n @ s1.n))))) > 0.5
        ):
            warnings.append(
                f"the reconstruction is ambiguous: two distinct solutions fit the images almost "
                f"equally ({e0:.3g} px vs {e1:.3g} px RMS, rotations "
                f"{_angle_deg(s0.R, s1.R):.1f} deg apart); kept the better one"
            )
            break
    return s0, True


def _essential_points(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, refine: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """8-point ``E``, cheirality, (Sampson refinement), triangulation.

    Returns ``(R, t (|t| = 1), X (n, 3) in F*)``.
    """
    ms = camera.normalize(desired)
    mi = camera.normalize(initial)
    n = len(ms)
    E = _essential(ms, mi)
    best = None
    for R, t in _decompose_essential(E):
        X = _triangulate(R, t, ms, mi)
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
        R2, t2 = _refine_epipolar(camera, initial, desired, R, t)
        X2 = _triangulate(R2, t2, ms, mi)
        Zc2 = ((X2 - t2) @ R2)[:, 2]
        if np.all(np.isfinite(X2[:, 2])) and np.all(X2[:, 2] > 0) and np.all(Zc2 > 0):
            R, t, X = R2, t2, X2
    return R, t, X


def _sampson_px(
    camera: Camera, R: np.ndarray, t: np.ndarray, initial: np.ndarray, desired: np.ndarray
) -> np.ndarray:
    """Sampson distances (pixels, (n,)) of the marks to the epipolar geometry of ``(R, t)``."""
    E = skew(-R.T @ t) @ R.T  # m_i^T E m* = 0
    F = camera.K_inv.T @ E @ camera.K_inv
    pi, ps = _homog(initial), _homog(desired)
    Fx = ps @ F.T
    Ftx = pi @ F
    num = np.sum(pi * Fx, axis=1)
    den = np.sqrt(Fx[:, 0] ** 2 + Fx[:, 1] ** 2 + Ftx[:, 0] ** 2 + Ftx[:, 1] ** 2)
    return num / np.maximum(den, 1e-300)


def _refine_epipolar(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, R: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Refine ``(R, t/|t|)`` (5 DOF) by least squares on the Sampson distances (pixels).

    A structure-free first step before the bundle adjustment: it needs no depths, so it
    cannot fall into the degenerate minima (marks sent to infinity or onto a camera center)
    that a bundle adjustment started from a poor 8-point estimate sometimes reaches.
    """
    from scipy.optimize import least_squares

    t0 = t / np.linalg.norm(t)
    basis = np.linalg.svd(t0[None, :])[2][1:]

    def unpack(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tt = t0 + x[3:5] @ basis
        return R @ rotation_from_utheta(x[:3]), tt / np.linalg.norm(tt)

    def fun(x: np.ndarray) -> np.ndarray:
        return _sampson_px(camera, *unpack(x), initial, desired)

    x0 = np.zeros(5)
    r0 = fun(x0)
    if math.sqrt(float(np.mean(r0**2))) < _EXACT_RMS_PX:
        return R, t
    sol = least_squares(
        fun, x0, method="lm", x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=200
    )
    if sol.cost < 0.5 * float(r0 @ r0):
        R2, t2 = unpack(sol.x)
        return R2, t2 * np.linalg.norm(t)
    return R, t


def _state_from_points(
    R: np.ndarray, t: np.ndarray, X: np.ndarray, plane: tuple[int, ...]
) -> _State:
    """Fit ``Pi`` through the marks ``plane`` of the triangulated ``X`` (exact for 3, least
    squares for more), divide by ``d*``, put the plane marks on ``Pi`` along their rays."""
    Q = X[list(plane)]
    if len(plane) == 3:
        nrm = np.cross(Q[1] - Q[0], Q[2] - Q[0])
        nn = np.linalg.norm(nrm)
        if nn <= 1e-12 * max(np.linalg.norm(Q[1] - Q[0]), np.linalg.norm(Q[2] - Q[0])) ** 2:
            raise DegenerateConfiguration(f"the plane marks {list(plane)} are collinear in space")
        nrm = nrm / nn
        d = float(nrm @ Q[0])
    else:
        c = Q.mean(axis=0)
        nrm = np.linalg.svd(Q - c)[2][2]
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
    return _State(R, t / d, nrm, ms_hat, kappa)


def _homography_motions(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, plane: tuple[int, ...]
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The motions ``(R, t_d)`` of the decompositions of the plane homography, unchecked.

    As the homography route (eqs. 9-12) but without its physical checks: the sign of ``H``
    puts most plane marks in front of the initial camera (the route refuses mixed signs),
    each decomposition with ``det R > 0``, a translation and most plane marks in front of
    ``F*`` is kept.
    """
    on = np.zeros(len(initial), dtype=bool)
    on[list(plane)] = True
    G, _ = estimate_homography(desired[on], initial[on])
    ms = _homog(camera.normalize(desired))[on]
    H = camera.K_inv @ G @ camera.K
    H /= np.linalg.svd(H, compute_uv=False)[1]
    if float(np.sum(np.sign((ms @ H.T)[:, 2]))) < 0:
        H = -H
    return [
        (R, t_d)
        for R, t_d, nrm in decompose_homography(H)
        if np.linalg.det(R) > 0.5
        and float(np.linalg.norm(t_d)) > 0.0
        and float(np.sum(np.sign(ms @ nrm))) > 0
    ]


def _homography_fallback(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, plane: tuple[int, ...], refine: bool
) -> tuple[float, str, _State] | None:
    """A reconstruction with the ``plane`` marks on ``Pi`` when the homography route cannot
    give one: ``(residual_px, method, state)``, or ``None``.

    The route fails on noise when ``Pi`` is seen nearly edge-on in an image: its marks are
    then nearly collinear there, and pixel noise of the order of the height of their
    triangles flips the orientation of one of them: no homography maps the plane marks with
    a consistent sign, or every decomposition of the one found puts a mark behind a camera,
    or three of them end up nearly collinear.  The other marks are not affected, and with
    n >= 8 of them the general two-view model is well determined.  Starts:

    * ``"essential"``: the essential-matrix solution over all marks (8-point, cheirality,
      Sampson refinement, triangulation) with ``Pi`` fitted (least squares) through the
      triangulated plane marks;
    * ``"homography"``: the motion of each decomposition of the plane homography
      (:func:`_homography_motions`), refined on the Sampson distances of all marks (which
      do not see on which side of a camera a mark is), then triangulation and ``Pi`` as
      above -- for when the 8-point solution puts a mark behind a camera;

    each bundle-adjusted (unless not ``refine``) with the plane marks on ``Pi``: the
    maximum-likelihood model of the homography route.  The physically valid result of least
    residual is kept if it explains the images within ``FALLBACK_MAX_PX`` (pixel noise does;
    wrong correspondences do not).  ``None`` with fewer than 8 marks: with 5-7 marks the
    model is too weakly determined to tell a wrong solution by its residual (measured on the
    scene of the tests cut to 5 and 6 marks: 19 of 29 and 11 of 32 such answers were off by
    more than 15 deg, with a sub-pixel residual).
    """
    n = len(initial)
    if n < _MIN_MARKS_GENERAL:
        return None
    on = np.zeros(n, dtype=bool)
    on[list(plane)] = True
    ms, mi = camera.normalize(desired), camera.normalize(initial)
    starts: list[tuple[str, _State]] = []
    with np.errstate(all="ignore"):
        try:
            R, t, X = _essential_points(camera, initial, desired)
            starts.append(("essential", _state_from_points(R, t, X, plane)))
        except (DegenerateConfiguration, ReconstructionFailed, np.linalg.LinAlgError):
            pass
        try:
            motions = _homography_motions(camera, initial, desired, plane)
        except (DegenerateConfiguration, ReconstructionFailed, np.linalg.LinAlgError):
            motions = []
        for R, t in motions:
            R, t = _refine_epipolar(camera, initial, desired, R, t)
            X = _triangulate(R, t, ms, mi)
            if np.all(np.isfinite(X)):
                try:
                    starts.append(("homography", _state_from_points(R, t, X, plane)))
                except DegenerateConfiguration:
                    pass
        found: list[tuple[float, int, str, _State]] = []
        for k, (method, st) in enumerate(starts):
            if refine:
                st = _refine(camera, initial, desired, st, on)
            if not _valid(st):
                continue
            res = _residual_px(camera, st.R, st.t, st.points(), initial, desired)
            if math.isfinite(res):
                found.append((res, k, method, st))
    found.sort(key=lambda f: (f[0], f[1]))
    if not found or not found[0][0] <= FALLBACK_MAX_PX:
        return None
    res, _, method, state = found[0]
    return res, method, state


def _fallback_warning(
    failure: str, method: str, plane: tuple[int, ...], n: int, residual: float
) -> str:
    """The warning of a reconstruction made by :func:`_homography_fallback`."""
    how = (
        "the essential-matrix method over all"
        if method == "essential"
        else "the motion of a decomposition of the plane homography refined on the epipolar "
        "geometry of all"
    )
    return (
        f"fallback from the homography method: {failure} (pixel noise does this to a plane "
        f"seen nearly edge-on); used {how} {n} marks, the plane fitted through the plane "
        f"marks {list(plane)}, and a bundle adjustment with the plane marks on the plane, "
        f"which explains the images within {residual:.3g} px RMS"
    )


def _essential_route(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: tuple[int, ...] | None,
    refine: bool,
) -> tuple[_State, tuple[int, ...]]:
    """General route: ``E``, triangulation, ``Pi`` through 3 marks (chosen if ``None``)."""
    R, t, X = _essential_points(camera, initial, desired, refine)
    if plane is None:
        plane = _choose_triple(X, to_camera_frame(X, R, t), initial, desired)
    return _state_from_points(R, t, X, plane), plane


# ------------------------------------------------------------------------------------------
# public entry point
# ------------------------------------------------------------------------------------------
def reconstruct(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, plane: Sequence[int] | None = None
) -> Reconstruction:
    """Scaled Euclidean reconstruction of the initial camera and the marks (paper §3.1-3.2).

    camera:  intrinsics ``K`` (the paper's ``A``).
    initial: (n, 2) pixels of the marks in the initial image.
    desired: (n, 2) pixels of the same marks, same order, in the desired image (``F*``).
    plane:   indices of marks on the reference plane ``Pi``: >= 4 -> homography route
             (eqs. 9-12, parallax eq. 15-16); exactly 3 or ``None`` (chosen) -> essential-matrix
             route (needs n >= 8).  When the homography route finds no physically valid
             solution, or three of four plane marks are nearly (not exactly) collinear in an
             image, and n >= 8: the fallback (:func:`_homography_fallback`, with a warning).
    Returns a :class:`Reconstruction` (rotation ``*R_i``, ``t_d = *t_i/d*``, ``n*``, ``G``,
    ``kappa_j = d_j/Z*_j``, ``P_j = X*_j/d*``, ...).  Coincident images give ``R = I``,
    ``t_d = 0``, ``n* = (0, 0, 1)`` with a warning (zero-length plan).

    Raises ``InvalidInput`` (shapes, non-finite pixels, bad plane indices),
    ``DegenerateConfiguration`` (too few / duplicated / collinear marks, plane marks not
    coplanar) and ``ReconstructionFailed`` (no physically valid solution, and no fallback
    within ``FALLBACK_MAX_PX``).
    """
    return _reconstruct(camera, initial, desired, plane, refine=True)


def _reconstruct(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: Sequence[int] | None,
    refine: bool,
) -> Reconstruction:
    """``reconstruct`` with the final bundle adjustment optional (for measurements)."""
    if not isinstance(camera, Camera):
        raise InvalidInput("camera must be a Camera", field="camera")
    initial = _as_pixels(initial, "initial")
    desired = _as_pixels(desired, "desired")
    n = len(initial)
    if len(desired) != n:
        raise InvalidInput(
            f"initial and desired must list the same marks: initial has {n} "
            f"marks, desired has {len(desired)}",
            field="desired",
        )
    plane_t = _as_plane(plane, n)
    if n < _MIN_MARKS:
        raise DegenerateConfiguration(f"at least {_MIN_MARKS} marks are needed, got {n}")
    if plane_t is not None and len(plane_t) < 3:
        raise DegenerateConfiguration(
            f"the plane needs at least 3 marks (4 or more for the homography method), got "
            f"{len(plane_t)}"
        )
    tol = DUPLICATE_TOL * math.hypot(camera.width, camera.height)
    _check_duplicates(initial, tol, "initial")
    _check_duplicates(desired, tol, "desired")
    near_collinear = None
    if plane_t is not None:
        near_collinear = _check_plane_shape(
            plane_t, initial, desired, tolerate=n >= _MIN_MARKS_GENERAL
        )

    warnings: list[str] = []
    K, Kinv = camera.K, camera.K_inv
    if np.max(np.abs(initial - desired)) <= COINCIDE_TOL_PX:
        ms = camera.normalize(desired)
        if plane_t is None:
            X = _homog(ms)
            plane_t = _choose_triple(X, X, initial, desired)
        warnings.append(
            "initial and desired images coincide: R = I, t_d = 0; the plane normal "
            "is undetermined and set to (0, 0, 1), marks placed at unit depth"
        )
        return Reconstruction(
            rotation=np.eye(3),
            translation=np.zeros(3),
            normal=np.array([0.0, 0.0, 1.0]),
            homography=np.eye(3),
            parallax=np.zeros(n),
            points=_homog(ms),
            plane=plane_t,
            residual_px=0.0,
            method="homography",
            warnings=tuple(warnings),
        )

    if plane_t is not None and len(plane_t) >= 4:
        method = "homography"
        route_notes: list[str] = []
        failure: PlanningError | None = None
        if near_collinear is not None:
            failure = DegenerateConfiguration(near_collinear)
        else:
            try:
                state, done = _homography_route(
                    camera, initial, desired, plane_t, route_notes, refine
                )
            except ReconstructionFailed as exc:
                failure = exc
        if failure is not None:
            fallback = _homography_fallback(camera, initial, desired, plane_t, refine)
            if fallback is None:
                if n < _MIN_MARKS_GENERAL:
                    raise failure  # no fallback with fewer than 8 marks
                raise type(failure)(
                    f"{failure.message}; no fallback (the essential-matrix method over all "
                    f"marks, the motions of the plane homography refined on the epipolar "
                    f"geometry) explains the images within {FALLBACK_MAX_PX:g} px RMS either",
                    **failure.details,
                ) from None
            res, method, state = fallback
            done = True
            route_notes = [_fallback_warning(failure.message, method, plane_t, n, res)]
        warnings += route_notes
        on_plane_idx: tuple[int, ...] = plane_t
    else:
        if n < _MIN_MARKS_GENERAL:
            raise DegenerateConfiguration(
                f"with {'3 plane marks' if plane_t else 'no plane marks given'} the general "
                f"(essential-matrix) method needs at least {_MIN_MARKS_GENERAL} marks, got {n}; "
                f"give 4 or more coplanar marks as the plane instead"
            )
        try:
            _, rms_all = estimate_homography(desired, initial)
        except DegenerateConfiguration:
            rms_all = math.inf
        if rms_all <= ALL_PLANAR_TOL_PX:
            method = "homography"
            warnings.append(
                f"all marks fit one homography within {rms_all:.3g} px (coplanar target or "
                f"pure rotation): used the homography method with every mark on the plane"
            )
            all_idx = tuple(range(n))
            state, done = _homography_route(
                camera, initial, desired, all_idx, warnings, refine, check_coplanar=False
            )
            on_plane_idx = all_idx
            if plane_t is None:
                plane_t = all_idx
        else:
            method = "essential"
            state, plane_t = _essential_route(camera, initial, desired, plane_t, refine)
            done = False
            on_plane_idx = plane_t

    if refine and not done and float(np.linalg.norm(state.t)) > 0.0:
        on = np.zeros(n, dtype=bool)
        on[list(on_plane_idx)] = True
        state = _refine(camera, initial, desired, state, on)

    P = state.points()
    H = compose_homography(state.R, state.t, state.n)
    return Reconstruction(
        rotation=state.R,
        translation=state.t,
        normal=state.n,
        homography=K @ H @ Kinv,
        parallax=state.kappa,
        points=P,
        plane=tuple(plane_t),
        residual_px=_residual_px(camera, state.R, state.t, P, initial, desired),
        method=method,
        warnings=tuple(dict.fromkeys(warnings)),
    )


# ------------------------------------------------------------------------------------------
# coplanarity of the plane marks
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PlaneOffset:
    """How far one of the marks given as the plane lies off the plane of the others.

    mark:        index of the mark measured.
    others:      the other plane marks; they define the plane ``Pi'`` it is measured against.
    offset:      signed ``d_j / d*'``: distance of the mark to ``Pi'`` over the distance
                 ``d*'`` of ``Pi'`` to the desired camera center (dimensionless; > 0 on the far
                 side of ``Pi'`` from that center).
    residual_px: RMS reprojection residual (pixels, both images, as ``residual_px`` of a
                 :class:`Reconstruction`) of the reconstruction with ``mark`` off the plane;
                 with 4 plane marks its first-order value, the RMS Sampson distance.
    coplanar_px: that residual with every plane mark on the plane: of the reconstruction
                 given to :func:`measure_plane_offset`, else of one made here (homography
                 route without the transfer-error check); ``inf`` if none is physically valid.
    dof:         redundancy ``n + len(others) - 8`` of the model with ``mark`` off the plane
                 (4 n pixel coordinates, ``3 n + 8 - len(others)`` unknowns).
    f_ratio:     ``dof (coplanar_px^2 - residual_px^2) / residual_px^2``, the F statistic of
                 the one constraint "``mark`` on the plane": under Gaussian pixel noise and
                 coplanar marks it follows F(1, dof); ``nan`` when ``dof < 1``, ``inf`` when
                 ``coplanar_px`` is.  ``residual_px`` is floored at 1e-9 px in the
                 denominator (round-off of noise-free images).
    significant: ``f_ratio`` is above the F(1, dof) quantile ``1 - PLANE_FALSE_ALARM /
                 candidates``: pixel noise alone would explain the misfit of the coplanar
                 reconstruction with probability below ``PLANE_FALSE_ALARM``.
    candidates:  how many plane marks the test chose ``mark`` from (the largest of that many
                 F statistics is tested: the false-alarm probability is divided by it,
                 Bonferroni's bound, so that large planes are not refused for noise).
    """

    mark: int
    others: tuple[int, ...]
    offset: float
    residual_px: float
    coplanar_px: float
    dof: int
    f_ratio: float
    significant: bool
    candidates: int = 1

    def resolved_at(self, false_alarm: float) -> bool:
        """The F test at false-alarm probability ``false_alarm`` over all the candidates
        (``significant`` is the test at ``PLANE_FALSE_ALARM``)."""
        q = 1.0 - false_alarm / max(1, self.candidates)
        return bool(self.dof >= 1 and self.f_ratio > _f_quantile(self.dof, q))


#: False-alarm probability of the coplanarity test (``PlaneOffset.significant``) under pixel
#: noise when the plane marks are coplanar (one test per request).
PLANE_FALSE_ALARM = 1e-4


def measure_plane_offset(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: Sequence[int] | None,
    coplanar: Reconstruction | None = None,
    budget: Any = None,
) -> PlaneOffset | None:
    """Distance of a ``plane`` mark to the plane of the other ``plane`` marks, in units of d*.

    camera: intrinsics; initial, desired: (n, 2) pixels; plane: >= 4 mark indices (valid,
    distinct: as ``reconstruct`` checks them); coplanar: ``reconstruct(camera, initial,
    desired, plane)`` when it succeeded (its motion is a start, its residual the coplanar
    fit of the test), else ``None`` (the coplanar fit is then made here).

    The reconstruction is redone with one plane mark ``j`` *off* the plane, the others on it:

    * 4 plane marks: the general route (the plane of the three others imposes nothing):
      the motion minimizing the Sampson distances of all marks, refined from the better of
      ``coplanar``'s motion and (n >= 8) the 8-point solution; triangulation; ``Pi'``
      through ``plane[:3]``, ``j = plane[3]``.  Needs n >= 5 (n >= 8 without ``coplanar``);
      with n = 5 the model has no redundancy (``dof = 0``): the offset is that of an exact
      solution, but pixel noise could explain it as well.
    * 5 or more: leaving each plane mark out in turn (at most ``LEAVE_ONE_OUT_CANDIDATES``,
      those of largest transfer error), the homography of the others and the parallax of
      the mark left out (eqs. 15-16); ``j`` is the mark whose removal leaves the smallest
      residual; that model is then bundle-adjusted (unless it already reprojects within
      ``FAST_PX``: noise-free images).  The test of the largest of these is corrected for
      their number (``PlaneOffset.candidates``).

    budget: a :class:`~vsplan.planner.cost_model.Budget` (or None), checked between the
    candidates.

    The fit is compared with the coplanar one (``f_ratio``).  Returns ``None`` when nothing
    can be measured: fewer than 4 plane marks or 5 marks, coincident images, a pure rotation
    (``coplanar`` with ``t_d = 0``), or no physically valid reconstruction with ``j`` off
    the plane.
    """
    initial = np.asarray(initial, dtype=float)
    desired = np.asarray(desired, dtype=float)
    n = len(initial)
    if plane is None or len(plane) < 4 or n < 5:
        return None
    plane_t = tuple(int(i) for i in plane)
    if np.max(np.abs(initial - desired)) <= COINCIDE_TOL_PX:
        return None
    if coplanar is not None and float(np.linalg.norm(coplanar.translation)) == 0.0:
        return None
    with np.errstate(all="ignore"):
        try:
            if len(plane_t) == 4:
                general = _off_plane_general(camera, initial, desired, plane_t, coplanar)
                if general is None:
                    return None
                mark, others, state, res = general
            else:
                loo = _off_plane_leave_one_out(camera, initial, desired, plane_t, budget)
                if loo is None:
                    return None
                mark, others, state = loo
                on = np.zeros(n, dtype=bool)
                on[list(others)] = True
                res = _residual_px(camera, state.R, state.t, state.points(), initial, desired)
                if res > FAST_PX:
                    state = _refine(camera, initial, desired, state, on)
                    res = _residual_px(camera, state.R, state.t, state.points(), initial, desired)
        except (DegenerateConfiguration, ReconstructionFailed, np.linalg.LinAlgError):
            return None
        P = state.points()
        offset = float(P[mark] @ state.n - 1.0)  # (n*'^T X*_j - d*') / d*'
    if not (math.isfinite(offset) and math.isfinite(res)):
        return None
    dof = n + len(others) - 8
    if coplanar is not None:
        r0 = float(coplanar.residual_px)
    else:
        with np.errstate(all="ignore"):
            r0 = _coplanar_residual_px(camera, initial, desired, plane_t)
    if dof < 1 or math.isnan(r0):
        f_ratio = math.nan
    elif math.isinf(r0):
        f_ratio = math.inf
    else:
        # residuals below _EXACT_RMS_PX are floating-point round-off, not evidence
        floor = max(res, _EXACT_RMS_PX)
        f_ratio = dof * (r0 * r0 - res * res) / (floor * floor)
    check = PlaneOffset(
        mark=mark,
        others=others,
        offset=offset,
        residual_px=res,
        coplanar_px=r0,
        dof=dof,
        f_ratio=f_ratio,
        significant=False,
        candidates=1 if len(plane_t) == 4 else len(plane_t),
    )
    return replace(check, significant=check.resolved_at(PLANE_FALSE_ALARM))


def _coplanar_residual_px(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, plane: tuple[int, ...]
) -> float:
    """RMS reprojection residual (pixels) of the reconstruction with every ``plane`` mark on
    the plane (homography route and bundle adjustment, without the transfer-error check);
    ``inf`` when it has no physically valid solution."""
    try:
        state, done = _homography_route(
            camera, initial, desired, plane, [], refine=True, check_coplanar=False
        )
    except (DegenerateConfiguration, ReconstructionFailed):
        return math.inf
    if not done and float(np.linalg.norm(state.t)) > 0.0:
        on = np.zeros(len(initial), dtype=bool)
        on[list(plane)] = True
        state = _refine(camera, initial, desired, state, on)
    return _residual_px(camera, state.R, state.t, state.points(), initial, desired)


def _f_quantile(dof: int, q: float) -> float:
    """Quantile ``q`` of Fisher's F(1, dof) distribution."""
    from scipy.special import fdtri

    return float(fdtri(1.0, float(dof), q))


def _off_plane_general(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: tuple[int, ...],
    coplanar: Reconstruction | None,
) -> tuple[int, tuple[int, ...], _State, float] | None:
    """Four plane marks: the general reconstruction with ``Pi'`` through ``plane[:3]``.

    The motion minimizes the Sampson distances (pixels) of all marks, refined from the start
    of least Sampson cost (``coplanar``'s motion; with n >= 8 the 8-point solution, skipped
    when ``coplanar``'s motion already has an RMS Sampson distance within ``FAST_PX``), the
    next start if the marks triangulated with it are not all in front of both cameras.
    Returns ``(plane[3], plane[:3], state, rms)``, ``rms`` the RMS Sampson distance over the
    2 n image points (first-order reprojection residual of the general model), or ``None``.
    """
    n = len(initial)
    ms = camera.normalize(desired)
    mi = camera.normalize(initial)

    def rms_of(R: np.ndarray, t: np.ndarray) -> float:
        return math.sqrt(float(np.sum(_sampson_px(camera, R, t, initial, desired) ** 2)) / (2 * n))

    starts = []
    if coplanar is not None:
        R, t = np.array(coplanar.rotation), np.array(coplanar.translation)
        starts.append((rms_of(R, t), R, t))
    if n >= _MIN_MARKS_GENERAL and not (starts and starts[0][0] <= FAST_PX):
        try:
            E = _essential(ms, mi)
        except DegenerateConfiguration:
            E = None
        if E is not None:
            best = None
            for R, t in _decompose_essential(E):
                X = _triangulate(R, t, ms, mi)
                front = int(np.sum((X[:, 2] > 0) & (to_camera_frame(X, R, t)[:, 2] > 0)))
                if best is None or front > best[0]:
                    best = (front, R, t)
            assert best is not None
            starts.append((rms_of(best[1], best[2]), best[1], best[2]))
    for rms, R, t in sorted(starts, key=lambda s: s[0]):
        if rms > FAST_PX:
            R, t = _refine_epipolar(camera, initial, desired, R, t)
            rms = rms_of(R, t)
        X = _triangulate(R, t, ms, mi)
        if (
            np.all(np.isfinite(X))
            and np.all(X[:, 2] > 0)
            and np.all(to_camera_frame(X, R, t)[:, 2] > 0)
        ):
            return plane[3], plane[:3], _state_from_points(R, t, X, plane[:3]), rms
    return None


#: Plane marks tried in turn off the plane by the leave-one-out test: those of largest
#: transfer error under the homography of all the plane marks (a mark off the plane has the
#: largest, or nearly so); a bound on the test's cost for large planes.
LEAVE_ONE_OUT_CANDIDATES = 8


def _leave_one_out_candidates(
    initial: np.ndarray, desired: np.ndarray, plane: tuple[int, ...]
) -> tuple[int, ...]:
    """At most ``LEAVE_ONE_OUT_CANDIDATES`` plane marks, largest transfer error first."""
    if len(plane) <= LEAVE_ONE_OUT_CANDIDATES:
        return plane
    idx = list(plane)
    try:
        G, _ = estimate_homography(desired[idx], initial[idx])
        err = np.linalg.norm(_dehomog(_homog(desired[idx]) @ G.T) - initial[idx], axis=1)
    except (DegenerateConfiguration, np.linalg.LinAlgError):
        return plane
    order = np.argsort(-np.nan_to_num(err, nan=np.inf), kind="stable")
    return tuple(idx[k] for k in order[:LEAVE_ONE_OUT_CANDIDATES])


def _off_plane_leave_one_out(
    camera: Camera,
    initial: np.ndarray,
    desired: np.ndarray,
    plane: tuple[int, ...],
    budget: Any = None,
) -> tuple[int, tuple[int, ...], _State] | None:
    """Five or more plane marks: each candidate (:func:`_leave_one_out_candidates`) left out
    in turn, the linear homography route over the others.  Returns ``(j, others, state)``
    for the mark ``j`` whose removal best explains the images (least reprojection residual;
    a mark off the plane spoils every homography it takes part in), or ``None`` when no such
    reconstruction is physically valid.  budget: checked before each candidate."""
    found = None
    for j in _leave_one_out_candidates(initial, desired, plane):
        if budget is not None:
            budget.check("checking the plane claim")
        others = tuple(k for k in plane if k != j)
        try:
            state, _ = _homography_route(
                camera, initial, desired, others, [], refine=False, check_coplanar=False
            )
        except (DegenerateConfiguration, ReconstructionFailed):
            continue
        res = _residual_px(camera, state.R, state.t, state.points(), initial, desired)
        if math.isfinite(res) and (found is None or res < found[0]):
            found = (res, j, others, state)
    if found is None:
        return None
    return found[1], found[2], found[3]
