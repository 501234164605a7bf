"""The plane homography (paper eqs. 9, 11-13, 15): estimate, compose, decompose, parallax.

Pixel homography ``G`` with ``p_i ~ G p*`` (eq. 9 with ``beta_j = 0``), Euclidean homography
``H = K^-1 G K = R^T - R^T t_d n*^T`` in normalized coordinates (eqs. 11-12), and the
parallax ``kappa_j`` of the marks off ``Pi`` (eqs. 15-16).  Frames: ``F*`` (desired camera),
``X* = R @ X_c + t``, ``t_d = t / d*``.
"""

from __future__ import annotations

import math

import numpy as np

from ..camera import Camera
from ..errors import DegenerateConfiguration, InvalidInput, ReconstructionFailed
from .geometry import cross, dehomog, hartley, homog
from .tolerances import PURE_ROTATION_TOL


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
    Ts, xs = hartley(desired)
    Ti, xi = hartley(initial)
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
        fwd = dehomog(homog(desired) @ G.T) - initial
        bwd = dehomog(homog(initial) @ np.linalg.inv(G).T) - desired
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


def euclidean_homography(camera: Camera, G: np.ndarray) -> np.ndarray:
    """``H = K^-1 G K`` (eq. 11), (3, 3), divided by its middle singular value (sign kept)."""
    H = camera.K_inv @ G @ camera.K
    H /= np.linalg.svd(H, compute_uv=False)[1]
    return H


def decompose_homography(H: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """All ``(R, t_d, n*)`` with ``H ~ R^T - R^T t_d n*^T`` (eq. 12), in this package's frames.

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
        N = cross(v2, u)
        Hv2, Hu = Hn @ v2, Hn @ u
        Uf = np.column_stack([v2, u, N])
        Wf = np.column_stack([Hv2, Hu, cross(Hv2, Hu)])
        R_ma = Wf @ Uf.T
        T = (Hn - R_ma) @ N
        for sign in (1.0, -1.0):
            out.append((R_ma.T.copy(), -R_ma.T @ (sign * T), sign * N))
    return out


def parallax(
    H: np.ndarray, R: np.ndarray, t_d: np.ndarray, ms: np.ndarray, mi: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares ``kappa_j`` of ``mu m_i = H m* + kappa R^T t_d`` (eq. 15 normalized).

    ms, mi: (n, 3) homogeneous normalized coordinates.  Returns ``(kappa (n,), ok (n,))``;
    ``ok`` is False where the mark is imaged at the epipole (kappa undetermined, set to 0).
    """
    b = R.T @ t_d
    c1 = cross(mi, ms @ H.T)
    c2 = cross(mi, b)
    den = np.sum(c2 * c2, axis=1)
    ok = den > 1e-24 * np.sum(mi * mi, axis=1) * max(float(b @ b), 1e-300)
    kappa = np.where(ok, -np.sum(c1 * c2, axis=1) / np.where(ok, den, 1.0), 0.0)
    return kappa, ok
