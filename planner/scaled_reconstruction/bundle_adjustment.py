"""Bundle adjustment: Gaussian maximum likelihood of the reprojection error in both images.

Over ``(R, t_d, n*, desired-image positions, off-plane depths)`` with the marks of ``Pi``
kept on ``Pi``, analytic sparse Jacobian; the result is kept only when it lowers the error
and keeps every depth positive.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..camera import Camera, to_camera_frame
from ..parameterization import right_jacobian, rotation_from_utheta
from .geometry import homog
from .result import State, is_valid, project_initial
from .tolerances import EXACT_RMS_PX

#: Up to this many parameters the Jacobian is dense and Levenberg-Marquardt is used, above
#: it sparse with the trust-region reflective method.
_DENSE_MAX = 1500
#: Evaluation budget of the least-squares solver.
_MAX_NFEV = 400


def bundle_adjust(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, state: State, on_plane: np.ndarray
) -> State:
    """Bundle adjustment (see ``_bundle_adjust``), floating-point warnings silenced: trial
    steps may send a mark to infinity; such states are rejected, not reported."""
    with np.errstate(all="ignore"):
        return _bundle_adjust(camera, initial, desired, state, on_plane)


def _bundle_adjust(
    camera: Camera, initial: np.ndarray, desired: np.ndarray, state: State, on_plane: np.ndarray
) -> State:
    """Minimise the pixel reprojection error in both images (Gaussian ML), analytic Jacobian.

    Parameters: rotation increment ``w`` (``R = R0 exp([w]x)``, 3), ``t_d`` (3), normal
    increment in its tangent plane (2), desired-image normalized positions (2 n), and for the
    off-plane marks the log of their inverse scaled depth ``lambda = log(d*/Z*)`` (so that
    ``Z* > 0`` always; ``kappa = n*^T m* - d*/Z*``).  Marks with ``on_plane`` have
    ``kappa = 0``: they stay on ``Pi`` (``n*^T P = 1``).  Residuals: pixels, desired image then
    initial image.  Returns the input state unless the optimum is better and valid.
    """
    from scipy.optimize import least_squares

    problem = _Problem(camera, initial, desired, state, on_plane)
    x0 = problem.start(state)
    if x0 is None:
        return state
    r0 = problem.residuals(x0)
    cost0 = 0.5 * float(r0 @ r0)
    if math.sqrt(2.0 * cost0 / (2 * problem.n)) < EXACT_RMS_PX:
        return state
    sol = least_squares(
        problem.residuals,
        x0,
        jac=problem.jacobian,
        method="lm" if problem.dense else "trf",
        x_scale="jac",
        ftol=1e-12,
        xtol=1e-12,
        gtol=1e-12,
        max_nfev=_MAX_NFEV,
    )
    refined = problem.unpack(sol.x)
    if sol.cost < cost0 and is_valid(refined):
        return refined
    return state


class _Problem:
    """The least-squares problem of :func:`_bundle_adjust` around ``state``.

    Parameter vector ``x`` (``8 + 2 n + n_free``): ``[w (3), t_d (3), a (2), m* (2 n),
    lambda (n_free)]``, ``R = R0 exp([w]x)``, ``n* = normalize(n0 + a @ basis)``.  Residuals
    ``(4 n,)``: pixels, desired image ``(u, v)`` per mark, then initial image.
    """

    def __init__(
        self,
        camera: Camera,
        initial: np.ndarray,
        desired: np.ndarray,
        state: State,
        on_plane: np.ndarray,
    ) -> None:
        self.camera, self.initial, self.desired = camera, initial, desired
        n = self.n = len(initial)
        self.free = np.flatnonzero(~on_plane)  # the off-plane marks
        nf = len(self.free)
        self.R0, self.n0 = state.R, state.n
        self.basis = np.linalg.svd(self.n0[None, :])[2][1:]  # (2, 3) orthonormal, ⊥ n0
        self.a = camera.K[:2, :2]
        self.npar = 8 + 2 * n + nf
        self.dense = self.npar <= _DENSE_MAX
        # sparsity pattern (rows, cols) of the Jacobian, fixed
        j_idx = np.arange(n)
        self.rs = 2 * j_idx[:, None, None] + np.arange(2)[None, :, None]  # (n, 2, 1)
        self.ri = 2 * n + self.rs
        self.cm = 8 + 2 * j_idx[:, None, None] + np.arange(2)[None, None, :]  # (n, 1, 2)
        self.ck = 8 + 2 * n + np.arange(nf)

    def start(self, state: State) -> np.ndarray | None:
        """``x`` of ``state`` (``w = 0``, ``a = 0``), or ``None`` if an off-plane mark of it is
        not in front of ``F*`` (``d*/Z* <= 0``: no ``lambda``)."""
        free = self.free
        w0 = homog(state.ms[free]) @ self.n0 - state.kappa[free]
        if np.any(w0 <= 0):
            return None
        return np.concatenate([np.zeros(3), state.t, np.zeros(2), state.ms.ravel(), np.log(w0)])

    def unpack(self, x: np.ndarray) -> State:
        """The state of parameters ``x``."""
        n, free = self.n, self.free
        R = self.R0 @ rotation_from_utheta(x[:3])
        nn = self.n0 + x[6:8] @ self.basis
        nn = nn / np.linalg.norm(nn)
        ms = x[8 : 8 + 2 * n].reshape(n, 2)
        kappa = np.zeros(n)
        kappa[free] = homog(ms[free]) @ nn - np.exp(x[8 + 2 * n :])
        return State(R, x[3:6].copy(), nn, ms, kappa)

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """(4 n,) pixel residuals, non-finite ones replaced by 1e6."""
        s = self.unpack(x)
        P = s.points()
        pi, _ = project_initial(self.camera, s.R, s.t, P)
        ps = self.camera.to_pixels(s.ms)
        r = np.concatenate([(ps - self.desired).ravel(), (pi - self.initial).ravel()])
        return np.where(np.isfinite(r), r, 1e6)

    def jacobian(self, x: np.ndarray) -> Any:
        """(4 n, npar) Jacobian of :meth:`residuals`: dense array or CSR matrix, non-finite
        entries set to 0."""
        glob, d_m, d_k = self._blocks(x)
        return self._assemble(glob, d_m, d_k)

    def _blocks(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The non-zero blocks of the initial-image rows: ``d / d (w, t_d, a)`` (n, 2, 8),
        ``d / d m*_j`` (n, 2, 2) and ``d / d lambda_j`` (n, 2)."""
        s = self.unpack(x)
        free = self.free
        mh = homog(s.ms)
        w = mh @ s.n - s.kappa
        P = mh / w[:, None]
        Xc = to_camera_frame(P, s.R, s.t)
        Jp = _projection_jacobian(self.a, Xc)  # d pixel / d Xc
        JpRt = Jp @ s.R.T  # d pixel / d P
        Jr = right_jacobian(x[:3])
        d_w = Jp @ _skew_rows(Xc) @ Jr  # (n, 2, 3)
        d_t = -JpRt  # (n, 2, 3)
        v = self.n0 + x[6:8] @ self.basis
        dn_da = (np.eye(3) - np.outer(s.n, s.n)) / np.linalg.norm(v) @ self.basis.T  # (3, 2)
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
        return glob, d_m, d_k

    def _assemble(self, glob: np.ndarray, d_m: np.ndarray, d_k: np.ndarray) -> Any:
        """The Jacobian from its blocks and the fixed sparsity pattern (the desired-image rows
        depend on ``m*_j`` only, through ``a = K[:2, :2]``)."""
        from scipy.sparse import coo_matrix

        n, free, nf = self.n, self.free, len(self.free)
        rs, ri, cm, ck = self.rs, self.ri, self.cm, self.ck
        vals = [
            np.broadcast_to(self.a, (n, 2, 2)).ravel(),
            glob.ravel(),
            d_m.ravel(),
            d_k[free].ravel(),
        ]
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
            shape=(4 * n, self.npar),
        )
        if self.dense:
            J = J.toarray()
            J[~np.isfinite(J)] = 0.0
            return J
        J = J.tocsr()
        J.data[~np.isfinite(J.data)] = 0.0
        return J


def _projection_jacobian(a: np.ndarray, Xc: np.ndarray) -> np.ndarray:
    """(n, 2, 3) derivative of the pixels of the marks ``Xc`` (n, 3, camera frame) with respect
    to ``Xc``: ``a`` (2, 2, the upper-left block of ``K``) times ``d (X/Z, Y/Z) / d Xc``."""
    n = len(Xc)
    Z = Xc[:, 2]
    Jp = np.zeros((n, 2, 3))
    Jp[:, 0, 0] = 1.0 / Z
    Jp[:, 1, 1] = 1.0 / Z
    Jp[:, :, 2] = -Xc[:, :2] / Z[:, None] ** 2
    return np.einsum("ab,nbc->nac", a, Jp)


def _skew_rows(Xc: np.ndarray) -> np.ndarray:
    """(n, 3, 3) the skew matrices ``[X_j]x`` of the rows of ``Xc`` (n, 3)."""
    skX = np.zeros((len(Xc), 3, 3))
    skX[:, 0, 1], skX[:, 0, 2] = -Xc[:, 2], Xc[:, 1]
    skX[:, 1, 0], skX[:, 1, 2] = Xc[:, 2], -Xc[:, 0]
    skX[:, 2, 0], skX[:, 2, 1] = -Xc[:, 1], Xc[:, 0]
    return skX
