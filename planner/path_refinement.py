"""Smoothing the camera path with the barriers as hard constraints, and rescuing it where
the potential field is stuck: one CasADi NLP (IPOPT, exact derivatives).

Variables: ``M`` interior knots ``Υ_1 .. Υ_M`` of the path, the ends ``Υ_0 = Υ_i`` and
``Υ_{M+1} = Υ* = 0`` fixed.  Cost (dimensionless, Υ units):

    J = Σ_k |Υ_{k+1} - 2 Υ_k + Υ_{k-1}|² (M+1)²  +  w Σ_k |Υ_{k+1} - Υ_k|² (M+1)

(squared second differences: the camera's acceleration for a constant-rate timing law; plus a
small energy of the steps, whose minimum for a given curve is an even spacing -- w =
``length_weight``).  Constraints at every knot, on the scaled marks of the reconstruction
(``camera_frame_points``, the same projection as the planner, written in CasADi):

- every depth ``Z_j/d* >= min_depth``;
- every mark at least ``m_j,l`` pixels inside each image limit ``l``, written without the
  division (``fx X + skew Y + (cx - m) Z >= 0`` etc., valid since ``Z > 0``);
- every occlusion constraint: a smooth lower bound of the point-polygon distance
  (below) ``>= ζ``;
- each step ``|Υ_{k+1} - Υ_k| <= h_max`` (regular spacing).

**The smooth occlusion distance.**  The exact signed distance to a polygon's boundary
(``scene-format.md``) is not differentiable (nearest edge or vertex switches).  For a
convex polygon, the largest signed distance of the point to the edges' supporting lines
``s_e = cross(b - a, p - a) / |b - a|`` (positive outside, the orientation taken from the
polygon in the starting path at that knot) is a lower bound of the exact distance, equal to
it in front of an edge.  A soft maximum that is itself a lower bound of the maximum,
``LSE_β(s) - log(E)/β`` (β = ``OCC_SHARPNESS`` per pixel), makes it smooth.  So the NLP's
occlusion constraint is conservative by at most ``log(E)/β`` px plus the corner regions;
every returned sample is then checked with the exact distance anyway
(:func:`optimize_camera_path` runs ``feasible_configurations`` on the densified path, and
the timing law checks its splines, :func:`~.timing_law.feasible_timing`).

**Results.**  Three types, one per role: :class:`~.response.Refinement` is one IPOPT solve
as the solver saw it (the knots, its status, the costs, the wall times) -- what
:func:`solve_path` returns, before any exact check; :class:`PathOutcome` is the verdict of
:func:`optimize_camera_path` on that solve (the densified path when every exact check
passes, else the reason it was rejected); :class:`~.response.RefinementReport` is what the
response says of it (``diagnostics.refinement``, and the ``rescue`` field of a failed
rescue's error): which use of the NLP it was, the verdict, the solve.  The first and the
last are the response contract's (:mod:`.response`), which does not depend on this module.

**Derivatives.**  The rows of a knot depend on its six variables only: IPOPT's gradient,
Jacobian and Hessian of the Lagrangian are assembled from those of one knot, mapped over
the knots (:class:`_Solver`), instead of CasADi differentiating the problem written out
knot by knot (``tests/refinement_reference.py``, the oracle).

**Caching.**  The IPOPT solver is built once per shape ``(n, M, occlusion structure)``
(~40 ms for 11 marks, ~4 MiB) and cached; everything else (marks, intrinsics, image size,
margins, ζ, the ends, the weights, h_max) is a parameter, so repeated requests reuse the
solver (``build_ms = 0``).
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import cache, lru_cache
from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline

from .barriers import OcclusionConstraint, OcclusionGeometry, signed_area
from .camera import Camera
from .cost_model import MAX_NLP_SIZE, UNLIMITED, Budget, nlp_size
from .errors import TooExpensive
from .image_trajectories import image_features
from .potential_field import FieldSettings, feasible_configurations, field_of
from .response import Refinement, RefinementKind, RefinementReport

#: Interior knots of the NLP (a fixed shape, so one cached solver serves every request).
KNOTS = 48
#: β of the soft maximum of the edge distances (1/pixel).
OCC_SHARPNESS = 1.0
#: Smallest depth ratio Z/d* allowed at a knot.
MIN_DEPTH = 0.05
#: IPOPT's wall-time cap of one solve (seconds); the request's own budget is checked
#: before building, before solving and after solving.
MAX_WALL_S = 3.0


@dataclass(frozen=True)
class RefinementSettings:
    """knots: M; length_weight: w; margin_px: border clearance asked at the knots (capped
    per mark and limit at half the clearance at the ends); occlusion_margin_px: extra over ζ
    at the knots (capped likewise); step_ratio: h_max = step_ratio x (length of the starting
    path) / (M + 1); max_iter: IPOPT iterations; tol: IPOPT tolerance."""

    knots: int = KNOTS
    length_weight: float = 0.1
    margin_px: float = 5.0
    occlusion_margin_px: float = 1.0
    step_ratio: float = 2.0
    max_iter: int = 300
    tol: float = 1e-6


def resample(path: np.ndarray, count: int) -> np.ndarray:
    """``count`` configurations evenly spaced by arc length (Euclidean in Υ) along the
    polyline ``path`` (N, 6); the ends are kept."""
    path = np.asarray(path, dtype=float)
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] == 0.0:
        return np.repeat(path[:1], count, axis=0)
    target = np.linspace(0.0, s[-1], count)
    return np.stack([np.interp(target, s, path[:, i]) for i in range(6)], axis=1)


def smoothness_cost(knots: np.ndarray, length_weight: float) -> float:
    """``J`` of the module docstring for knots (M+2, 6)."""
    k = np.asarray(knots, dtype=float)
    m1 = len(k) - 1
    acc = np.sum(np.diff(k, n=2, axis=0) ** 2) * m1**2
    energy = np.sum(np.diff(k, axis=0) ** 2) * m1
    return float(acc + length_weight * energy)


def densify(knots: np.ndarray, step: float, max_samples: int | None = None) -> np.ndarray:
    """Samples of the C2 curve through ``knots`` (M+2, 6) (a cubic spline in the arc
    length of the knot polyline), evenly spaced along the curve within each knot interval,
    at most about ``step`` apart (Υ units); the knots are kept.  With ``max_samples``,
    :class:`~vsplan.planner.errors.TooExpensive` before allocating more samples than that."""
    knots = np.asarray(knots, dtype=float)
    seg = np.linalg.norm(np.diff(knots, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    keep = np.concatenate([[True], seg > 1e-12])
    curve = CubicSpline(s[keep], knots[keep], axis=0)
    pieces = []
    for a, b in zip(s[keep][:-1], s[keep][1:], strict=True):
        # samples evenly spaced along the curve itself (it may bulge beyond the chord,
        # and its speed in the spline parameter varies)
        u = np.linspace(a, b, 33)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(curve(u), axis=0), axis=1))])
        pieces.append((u, arc, max(1, math.ceil(arc[-1] / step))))
    if max_samples is not None:
        count = 1 + sum(m for *_, m in pieces)
        if count > max_samples:
            raise TooExpensive(
                f"the NLP's path, densified to the step, needs {count} samples; the plan may "
                f"have at most {max_samples} (the response-size cap): use a larger step",
                limit="samples",
                value=count,
                maximum=max_samples,
            )
    out = [knots[:1]]
    for u, arc, m in pieces:
        out.append(curve(np.interp(np.linspace(0.0, arc[-1], m + 1)[1:], arc, u)))
    dense = np.concatenate(out)
    dense[-1] = knots[-1]
    return dense


# -- the symbolic problem (cached per shape) ---------------------------------------------------
def _soft_distance(
    ca: Any, pu: Any, pv: Any, us: Sequence[Any], vs: Sequence[Any], orient: Any
) -> Any:
    """The smooth lower bound of the point-polygon distance (module docstring): point
    ``(pu, pv)``, vertices ``(us[i], vs[i])``, orientation ``orient`` (+1/-1)."""
    m = len(us)
    s_e = []
    for e in range(m):
        ia, ib = e, (e + 1) % m
        ex, ey = us[ib] - us[ia], vs[ib] - vs[ia]
        cross = ex * (pv - vs[ia]) - ey * (pu - us[ia])
        s_e.append(orient * cross / ca.sqrt(ex * ex + ey * ey + 1e-12))
    return (ca.logsumexp(OCC_SHARPNESS * ca.vertcat(*s_e)) - math.log(m)) / OCC_SHARPNESS


@lru_cache(maxsize=8)
def _soft_distance_fn(m: int) -> Any:
    import casadi as ca

    p = ca.SX.sym("p", 2)
    poly = ca.SX.sym("poly", m, 2)
    o = ca.SX.sym("o")
    d = _soft_distance(
        ca, p[0], p[1], [poly[i, 0] for i in range(m)], [poly[i, 1] for i in range(m)], o
    )
    return ca.Function("soft_distance", [p, poly, o], [d, ca.gradient(d, p)])


def soft_polygon_distance(
    point: np.ndarray, polygon: np.ndarray, orientation: float | None = None
) -> tuple[float, np.ndarray]:
    """The NLP's smooth occlusion distance (pixels) of ``point`` (2,) to ``polygon`` (m, 2)
    and its gradient (2,) in the point (CasADi's exact derivative).  orientation: +1 for a
    polygon clockwise in pixel axes (v down), -1 counter-clockwise; default from its area.
    A lower bound of the exact distance outside a convex polygon."""
    poly = np.asarray(polygon, dtype=float)
    if orientation is None:
        orientation = -1.0 if signed_area(poly) > 0 else 1.0
    d, grad = _soft_distance_fn(len(poly))(np.asarray(point, dtype=float), poly, orientation)
    return float(d), np.asarray(grad).ravel()


def preload() -> None:
    """Import CasADi, load its IPOPT plugin and define the iteration callback's class (about
    25 ms), so that a process's first refine or rescue pays no more than its solver's build
    (:func:`~.pipeline.warm_up` calls it; importing this module does not)."""
    import casadi as ca

    x = ca.SX.sym("x")
    ca.nlpsol(
        "vsplan_preload",
        "ipopt",
        {"x": x, "f": x * x},
        {"print_time": 0, "ipopt.print_level": 0, "ipopt.sb": "yes"},
    )
    _budget_stop_class()


@cache
def _budget_stop_class() -> type:
    """The class of :class:`_Solver`'s IPOPT iteration callback (built on first use, so that
    importing this module does not import casadi)."""
    import casadi as ca

    class BudgetStop(ca.Callback):
        """Called by IPOPT at every iteration: 1 (stop) once ``budget`` has run out."""

        def __init__(self, nx: int, ng: int, npar: int) -> None:
            ca.Callback.__init__(self)
            self.sizes = {"x": nx, "lam_x": nx, "g": ng, "lam_g": ng, "lam_p": npar}
            self.budget: Budget = UNLIMITED
            self.construct("vsplan_budget_stop", {})

        def get_n_in(self) -> int:
            return ca.nlpsol_n_out()

        def get_n_out(self) -> int:
            return 1

        def get_name_in(self, i: int) -> str:
            return ca.nlpsol_out(i)

        def get_name_out(self, i: int) -> str:
            return "stop"

        def get_sparsity_in(self, i: int) -> Any:
            name = ca.nlpsol_out(i)
            if name == "f":
                return ca.Sparsity.scalar()
            return ca.Sparsity.dense(self.sizes[name]) if name in self.sizes else ca.Sparsity(0, 0)

        def eval(self, arg: Any) -> list[int]:
            return [1 if self.budget.expired() else 0]

    return BudgetStop


def _budget_stop(nx: int, ng: int, npar: int) -> Any:
    """A new iteration callback for a problem of ``nx`` variables, ``ng`` constraints and
    ``npar`` parameters (its ``budget`` attribute is set before each solve)."""
    return _budget_stop_class()(nx, ng, npar)


def _knot_rotation(ca: Any, w: Any) -> Any:
    """R (3, 3) = exp([w]x) of the knot's ``w`` (3,) by Rodrigues' formula, written without
    cancellation near 0 (the planner's ``rotation_from_utheta``)."""
    th = ca.sqrt(ca.dot(w, w) + 1e-18)
    a = ca.sin(th) / th
    half = ca.sin(th / 2) / th
    b = 2 * half * half  # (1 - cos θ)/θ², no cancellation
    Wx = ca.skew(w)
    return ca.SX.eye(3) + a * Wx + b * (Wx @ Wx)


def _knot_rows(
    ca: Any,
    xk: Any,
    P: Any,
    cam: Any,
    margins: Any,
    zeta: Any,
    orient: Any,
    *,
    structure: tuple[tuple[int, ...], ...],
) -> Any:
    """The constraint rows of one knot ``Υ_k = xk`` (6,), in the order border (4 blocks of
    ``n``: ``u >= m``, ``u <= W - m``, ``v >= m``, ``v <= H - m``, each without the division
    by Z), depth (``n``), occlusion (one per constraint): ``5 n + K`` rows, each ``>= 0``.
    P (n, 3) scaled marks; cam (7,) fx, fy, cx, cy, skew, W, H; margins (n, 4) px;
    zeta (K,) px; orient (K,) +1/-1; the marks in the knot's camera frame are
    ``R^T (P_j - t)`` (:func:`_knot_rotation`)."""
    n = P.shape[0]
    fx, fy, cx, cy, sk, W, H = (cam[i] for i in range(7))
    Xc = (P - ca.repmat(xk[:3].T, n, 1)) @ _knot_rotation(ca, xk[3:])  # rows R^T (P_j - t)
    X, Y, Z = Xc[:, 0], Xc[:, 1], Xc[:, 2]
    fu, fv = fx * X + sk * Y, fy * Y
    rows = [
        fu + (cx - margins[:, 0]) * Z,
        -fu + (W - cx - margins[:, 1]) * Z,
        fv + (cy - margins[:, 2]) * Z,
        -fv + (H - cy - margins[:, 3]) * Z,
        Z - MIN_DEPTH,
    ]
    if structure:
        u, v = fu / Z + cx, fv / Z + cy
        for q, (j, *poly) in enumerate(structure):
            soft = _soft_distance(
                ca, u[j], v[j], [u[i] for i in poly], [v[i] for i in poly], orient[q]
            )
            rows.append(soft - zeta[q])
    return ca.vertcat(*rows)


def _path_terms(ca: Any, x: Any, ends: Any, weights: Any, M: int) -> tuple[Any, Any]:
    """The cost ``J`` (module docstring) and the ``M + 1`` step rows
    ``|Υ_{k+1} - Υ_k|² - h_max² (<= 0)`` of the knots ``x`` (6 M,), with the fixed ends
    (6, 2) and weights (2,) = (length weight, h_max)."""
    ks = ca.horzcat(ends[:, 0], ca.reshape(x, 6, M), ends[:, 1])  # 6 x (M + 2)
    d1 = ks[:, 1:] - ks[:, :-1]
    d2 = ks[:, 2:] - 2 * ks[:, 1:-1] + ks[:, :-2]
    f = ca.sumsqr(d2) * (M + 1) ** 2 + weights[0] * ca.sumsqr(d1) * (M + 1)
    steps = ca.sum1(d1 * d1).T - weights[1] ** 2
    return f, steps


def ipopt_options(max_iter: int, tol: float) -> dict[str, Any]:
    """The options of every IPOPT solve of the NLP (``casadi.nlpsol``)."""
    return {
        "ipopt.print_level": 0,
        "print_time": False,
        "ipopt.sb": "yes",
        "ipopt.max_iter": max_iter,
        "ipopt.tol": tol,
        "ipopt.acceptable_tol": 1e-4,
        "ipopt.mu_strategy": "adaptive",
        "ipopt.max_wall_time": MAX_WALL_S,
        # MUMPS's own scalings (its MC64 permutation, its row/column scaling) took ~40 % of
        # a solve here; without them (IPOPT's gradient-based NLP scaling stays on) the
        # solutions are the same, cost within 1e-6, on 79 of 80 generated refine and
        # rescue runs and 31 of the 32 shipped ones; the others end at another local
        # optimum (cost +4.3 % and +5.9 %), the accepted plans are the same (67 of 80)
        "ipopt.mumps_permuting_scaling": 0,
        "ipopt.mumps_scaling": 0,
    }


class _Solver:
    """IPOPT on the NLP of one shape: ``n`` marks, ``M`` knots and the occlusion structure
    ``((point, *polygon), ...)`` (compile-time indices).  Parameters: see :meth:`pack`.

    The constraints of a knot depend on its six variables only, so each derivative IPOPT
    asks for is assembled from the derivatives of *one* knot: the rows of a knot
    (:func:`_knot_rows`), their Jacobian (``5n+K`` x 6) and the Hessian of ``λ_kᵀ g_k``
    (6 x 6) are small SX functions, mapped over the ``M`` knots (``Function.map``) and
    placed block-diagonally; the cost and the step rows, quadratic in the whole path, are
    one SX function with their exact derivatives.  IPOPT gets these as its gradient,
    Jacobian and Hessian of the Lagrangian (``grad_f``, ``jac_g``, ``hess_lag``), so that
    CasADi does not differentiate the whole problem: a build takes ~40 ms instead of the
    ~0.6 s of the problem written out knot by knot and differentiated as one expression
    (``tests/refinement_reference.py``, the tests' oracle: the same values and derivatives
    to rounding; IPOPT's iterates then differ by rounding, which in this non-convex
    problem can change an iteration count, rarely the local optimum reached).

    f_fn (x, p) -> J and g_fn (x, p) -> g are the problem's functions; grad_fn, jac_fn and
    hess_fn the derivatives IPOPT uses (for the tests: finite differences, the oracle)."""

    def __init__(
        self, n: int, M: int, structure: tuple[tuple[int, ...], ...], max_iter: int, tol: float
    ) -> None:
        import casadi as ca

        t0 = time.perf_counter()
        self.n, self.M, self.structure = n, M, structure
        K = len(structure)
        # -- one knot, symbolic (SX) -------------------------------------------------------
        xk = ca.SX.sym("xk", 6)
        knot_in = [
            xk,
            ca.SX.sym("P", n, 3),  # scaled marks X*/d*
            ca.SX.sym("cam", 7),  # fx, fy, cx, cy, skew, W, H
            ca.SX.sym("margins", n, 4),  # u >= m0, W-u >= m1, v >= m2, H-v >= m3
            ca.SX.sym("zeta", K),  # thresholds of the smooth distances
            ca.SX.sym("orient", K),  # polygon orientations (+1/-1) at this knot
        ]
        gk = _knot_rows(ca, xk, *knot_in[1:], structure=structure)
        rows = gk.shape[0]
        lam_k = ca.SX.sym("lam", rows)
        jk = ca.densify(ca.jacobian(gk, xk))
        hk = ca.densify(ca.hessian(ca.dot(lam_k, gk), xk)[0])
        knot_g = ca.Function("knot_g", knot_in, [gk]).map(M, "serial")
        knot_gj = ca.Function("knot_gj", knot_in, [gk, jk]).map(M, "serial")
        knot_h = ca.Function("knot_h", [*knot_in, lam_k], [hk]).map(M, "serial")
        # -- the path's cost and steps, symbolic (SX) --------------------------------------
        xs, ends_s, w_s = ca.SX.sym("x", 6 * M), ca.SX.sym("ends", 6, 2), ca.SX.sym("w", 2)
        f_s, steps_s = _path_terms(ca, xs, ends_s, w_s, M)
        sigma, lam_s = ca.SX.sym("sigma"), ca.SX.sym("lam_s", M + 1)
        path = ca.Function(
            "path",
            [xs, ends_s, w_s],
            [f_s, ca.gradient(f_s, xs), steps_s, ca.jacobian(steps_s, xs)],
        )
        path_h = ca.Function(
            "path_h",
            [xs, ends_s, w_s, sigma, lam_s],
            [ca.hessian(sigma * f_s + ca.dot(lam_s, steps_s), xs)[0]],
        )
        # -- the whole problem (MX): the parameter vector cut into its parts ---------------
        shapes = [(n, 3), (7, 1), (n, 4), (6, 2), (K, 1), (K, M), (2, 1)]
        npar = sum(r * c for r, c in shapes)
        x, p = ca.MX.sym("x", 6 * M), ca.MX.sym("p", npar)
        parts, off = [], 0
        for r, c in shapes:
            parts.append(ca.reshape(p[off : off + r * c], r, c))
            off += r * c
        P, cam, margins, ends, zeta, orient, weights = parts
        knots = [ca.reshape(x, 6, M), P, cam, margins, zeta, orient]
        f, grad_f, steps, jac_steps = path(x, ends, weights)
        g = ca.vertcat(ca.vec(knot_g(*knots)), steps)  # knot by knot, then the steps
        g_again, jac = knot_gj(*knots)
        jac_g = ca.vertcat(ca.diagcat(*ca.horzsplit(jac, 6)), jac_steps)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", rows * M + M + 1)
        hess = knot_h(*knots, ca.reshape(lam_g[: rows * M], rows, M))
        hess_l = ca.triu(
            path_h(x, ends, weights, lam_f, lam_g[rows * M :]) + ca.diagcat(*ca.horzsplit(hess, 6))
        )
        self.f_fn = ca.Function("f", [x, p], [f])
        self.g_fn = ca.Function("g", [x, p], [g])
        self.grad_fn = ca.Function("grad_f", [x, p], [f, grad_f])
        self.jac_fn = ca.Function("jac_g", [x, p], [ca.vertcat(ca.vec(g_again), steps), jac_g])
        self.hess_fn = ca.Function("hess_lag", [x, p, lam_f, lam_g], [hess_l])
        self.rows_per_knot = rows
        n_g = g.shape[0]
        opts = {
            **ipopt_options(max_iter, tol),
            "grad_f": self.grad_fn,
            "jac_g": self.jac_fn,
            "hess_lag": self.hess_fn,
        }
        self._stop = _budget_stop(6 * M, n_g, npar)
        opts["iteration_callback"] = self._stop
        self.solver = ca.nlpsol("vsplan_refine", "ipopt", {"x": x, "p": p, "f": f, "g": g}, opts)
        self.lbg = np.concatenate([np.zeros(n_g - (M + 1)), np.full(M + 1, -np.inf)])
        self.ubg = np.concatenate([np.full(n_g - (M + 1), np.inf), np.zeros(M + 1)])
        self.lock = threading.Lock()  # a casadi Function is not re-entrant across threads
        self.build_ms = (time.perf_counter() - t0) * 1e3

    def pack(
        self,
        camera: Camera,
        points: np.ndarray,
        margins: np.ndarray,
        ends: np.ndarray,
        zeta: np.ndarray,
        orient: np.ndarray,
        length_weight: float,
        h_max: float,
    ) -> np.ndarray:
        """The parameter vector (casadi's column-major ``vec`` of each part)."""
        cam = [camera.fx, camera.fy, camera.cx, camera.cy, camera.skew, camera.width, camera.height]
        parts = [
            np.asarray(points, float),
            np.asarray(cam, float),
            np.asarray(margins, float),
            np.asarray(ends, float).T,
            np.asarray(zeta, float),
            np.asarray(orient, float),
            np.array([length_weight, h_max], float),
        ]
        return np.concatenate([a.ravel(order="F") for a in parts])

    def solve(
        self, x0: np.ndarray, p: np.ndarray, visibility: bool = True, budget: Budget = UNLIMITED
    ) -> tuple[np.ndarray, str, int, float]:
        """IPOPT from ``x0``: (x, return status, iterations, solve ms).  Without
        ``visibility`` the border rows are released (lower bound -inf).  IPOPT stops at the
        first iteration after ``budget`` runs out (status ``User_Requested_Stop``)."""
        lbg = self.lbg
        if not visibility:
            lbg = lbg.copy()
            for k in range(self.M):
                lbg[k * self.rows_per_knot : k * self.rows_per_knot + 4 * self.n] = -np.inf
        with self.lock:
            self._stop.budget = budget
            t0 = time.perf_counter()
            sol = self.solver(x0=x0, p=p, lbg=lbg, ubg=self.ubg)
            stats = self.solver.stats()
            ms = (time.perf_counter() - t0) * 1e3
        return (
            np.asarray(sol["x"]).ravel(),
            str(stats.get("return_status", "unknown")),
            int(stats.get("iter_count", -1)),
            ms,
        )


#: The key of a cached solver: marks n, knots M, the occlusion structure, IPOPT's max_iter
#: and tol.
_Shape = tuple[int, int, tuple[tuple[int, ...], ...], int, float]
#: Solvers by shape, least recently used last (at most ``_CACHE_SIZE``).
_CACHE: dict[_Shape, _Solver] = {}
_CACHE_SIZE = 16
#: Bound on the summed NLP sizes (``n + 2 E``, cost_model) of the cached solvers: their
#: memory grows with it (about 0.3 MiB a unit: 10 solvers of 4-13 marks and a
#: quadrilateral, 145 units, took 42 MiB).
_CACHE_NLP_SIZE = 2 * MAX_NLP_SIZE
_CACHE_LOCK = threading.Lock()
_BUILD_LOCKS: dict[_Shape, threading.Lock] = {}


def _solver(
    n: int, M: int, structure: tuple[tuple[int, ...], ...], max_iter: int, tol: float
) -> tuple[_Solver, float]:
    """The cached solver of this shape and the time spent building it now (ms, 0 if it
    was cached).  Two threads asking for a new shape build it once."""
    key: _Shape = (n, M, structure, max_iter, tol)
    with _CACHE_LOCK:
        if key in _CACHE:
            _CACHE[key] = _CACHE.pop(key)  # most recently used
            return _CACHE[key], 0.0
        lock = _BUILD_LOCKS.setdefault(key, threading.Lock())
    with lock:
        with _CACHE_LOCK:
            if key in _CACHE:
                return _CACHE[key], 0.0
        solver = _Solver(n, M, structure, max_iter, tol)
        with _CACHE_LOCK:
            _CACHE[key] = solver
            evicted = 0
            while len(_CACHE) > 1 and (
                len(_CACHE) > _CACHE_SIZE or _cached_size() > _CACHE_NLP_SIZE
            ):
                _CACHE.pop(next(iter(_CACHE)))
                evicted += 1
            _BUILD_LOCKS.pop(key, None)
    if evicted:
        _release_heap()
    return solver, solver.build_ms


@cache
def _malloc_trim() -> Callable[[int], int] | None:
    """glibc's ``malloc_trim``, or None where there is none."""
    import ctypes
    import ctypes.util

    try:
        trim: Callable[[int], int] = ctypes.CDLL(
            ctypes.util.find_library("c") or "libc.so.6"
        ).malloc_trim
        return trim
    except (OSError, AttributeError):
        return None


def _release_heap() -> None:
    """Return the heap freed by evicted solvers to the OS (glibc ``malloc_trim``): a solver's
    build leaves freed but fragmented heap behind (measured when a build differentiated
    the written-out problem: a worker that rebuilt 11 shapes three times grew 480 -> 660 MB
    without it, 450 -> 480 MB with it; with the assembled derivatives, 4 cached of those
    33 builds: 146 -> 176 MiB without it, 146 -> 172 MiB with it)."""
    import gc

    gc.collect()
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


def _cached_size() -> int:
    """Summed NLP size of the cached solvers (call with ``_CACHE_LOCK`` held)."""
    return sum(nlp_size(s.n, sum(len(q) - 1 for q in s.structure)) for s in _CACHE.values())


_SOLVED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def _orientations(
    camera: Camera,
    points: np.ndarray,
    ends: np.ndarray,
    constraints: Sequence[OcclusionConstraint],
    knots: int,
) -> np.ndarray:
    """(K, M) the sign that makes each ``s_e`` positive outside its polygon: -1 for a
    polygon of positive shoelace area in (u, v) (the interior is then on the left of each
    edge, ``cross > 0``), +1 otherwise.  Taken from the desired image (the initial one if
    the polygon is degenerate there) and kept along the path: a face seen from the front
    keeps its orientation, while a knot of the starting path may see it edge-on."""

    out = np.ones((len(constraints), knots))
    images = [
        image_features(camera, points, ends[-1])[0],
        image_features(camera, points, ends[0])[0],
    ]
    for q, c in enumerate(constraints):
        for px in images:
            poly = px[list(c.polygon)]
            a = signed_area(poly)
            if abs(a) > 1e-9:
                out[q] = -1.0 if a > 0 else 1.0
                break
    return out


def solve_path(
    camera: Camera,
    points: np.ndarray,
    start: np.ndarray,
    margins: np.ndarray,
    constraints: Sequence[OcclusionConstraint],
    zeta: np.ndarray,
    *,
    settings: RefinementSettings = RefinementSettings(),
    visibility: bool = True,
    budget: Budget = UNLIMITED,
) -> Refinement:
    """Solve the NLP from the starting path ``start`` (N, 6) (its ends are the fixed ends).

    camera, points: (n, 3) scaled marks; margins: (n, 4) pixels asked inside each image
    limit (u=0, u=W, v=0, v=H; use 0 and a negative value to drop visibility); constraints:
    the occlusion constraints; zeta: (K,) the thresholds of their smooth distances, pixels;
    visibility: False drops the border rows; budget: the time budget --
    :class:`~vsplan.planner.errors.PlanningFailed` (reason ``timeout``) if it has run out
    before the build, before the solve or after it.
    Returns a :class:`~.response.Refinement`; ``success`` means IPOPT converged -- the exact
    constraints between and at the knots are the caller's to check.
    """

    def check_budget(stage: str) -> None:
        budget.check(f"{stage} the NLP")

    M = settings.knots
    x0_knots = resample(start, M + 2)
    structure = tuple((c.point, *c.polygon) for c in constraints)
    check_budget("before building")
    solver, build_ms = _solver(len(points), M, structure, settings.max_iter, settings.tol)
    check_budget("before solving")
    length = float(np.sum(np.linalg.norm(np.diff(x0_knots, axis=0), axis=1)))
    h_max = settings.step_ratio * max(length, 1e-6) / (M + 1)
    orient = _orientations(camera, points, x0_knots[[0, -1]], constraints, M)
    p = solver.pack(
        camera, points, margins, x0_knots[[0, -1]], zeta, orient, settings.length_weight, h_max
    )
    x, status, iters, solve_ms = solver.solve(x0_knots[1:-1].ravel(), p, visibility, budget)
    check_budget("after")
    before = smoothness_cost(x0_knots, settings.length_weight)
    ok = status in _SOLVED and bool(np.all(np.isfinite(x)))
    knots = np.vstack([x0_knots[:1], x.reshape(M, 6), x0_knots[-1:]]) if ok else x0_knots
    return Refinement(
        path=knots,
        success=ok,
        status=status,
        iterations=iters,
        cost_before=before,
        cost_after=smoothness_cost(knots, settings.length_weight),
        solve_ms=solve_ms,
        build_ms=build_ms,
    )


@dataclass(frozen=True)
class PathOutcome:
    """The verdict of :func:`optimize_camera_path` on one solve.

    path: (N, 6) ``Υ_k``, the solve's knots densified to about one step ε apart, every
    sample checked exactly (None if rejected); refinement: the solve; reason: why the path
    was rejected ('' if accepted).
    """

    path: np.ndarray | None
    refinement: Refinement
    reason: str = ""

    def report(self, kind: RefinementKind) -> RefinementReport:
        """The response's account of this outcome as a ``kind`` use of the NLP."""
        return RefinementReport(kind, self.path is not None, self.reason, self.refinement)


def optimize_camera_path(
    camera: Camera,
    points: np.ndarray,
    start: np.ndarray,
    field_settings: FieldSettings,
    *,
    settings: RefinementSettings = RefinementSettings(),
    require_lower_cost: bool = True,
) -> PathOutcome:
    """Refine ``start`` (N, 6) -- the potential-field path, or the straight line to rescue
    a stuck field -- and check the result.

    field_settings: the request's :class:`~vsplan.planner.potential_field.FieldSettings`
    (visibility on/off, occlusions, step ε, safety clearances).  The NLP asks every knot for
    ``min(margin_px, α_j,l)`` pixels inside each image limit (``α`` narrowed at the ends as
    the field narrows it) and for ``ζ + min(occlusion_margin_px, half the clearance at the
    ends)`` of soft occlusion distance.  The solution is densified to about ``ε`` per sample
    (:func:`densify`) and accepted only if every sample passes the field's own feasibility
    test (``feasible_configurations``: exact distances) and, with ``require_lower_cost``,
    if it lowers ``J``.
    """

    start = np.asarray(start, dtype=float)
    occ = tuple(field_settings.occlusions)
    ref = solve_path(
        camera,
        points,
        start,
        _knot_margins(camera, points, start, field_settings, settings),
        occ,
        _knot_thresholds(camera, points, start, occ, settings),
        settings=settings,
        visibility=field_settings.visibility,
        budget=field_settings.budget,
    )
    if not ref.success:
        return PathOutcome(None, ref, f"the solver did not converge ({ref.status})")
    if require_lower_cost and not ref.cost_after < ref.cost_before * (1.0 - 1e-9):
        return PathOutcome(
            None,
            ref,
            "the starting path is already as smooth (no barrier bends it)"
            if ref.cost_after <= ref.cost_before * (1.0 + 1e-6)
            else "no lower smoothness cost than the starting path",
        )
    try:
        dense = densify(ref.path, field_settings.step, field_settings.max_samples)
    except TooExpensive as exc:
        return PathOutcome(None, ref, exc.message)
    ok = feasible_configurations(camera, points, start[0], field_settings, dense)
    if not ok.all():
        return PathOutcome(
            None,
            ref,
            f"{int((~ok).sum())} of {len(dense)} samples between the knots break a constraint",
        )
    return PathOutcome(dense, ref)


def _knot_margins(
    camera: Camera,
    points: np.ndarray,
    start: np.ndarray,
    field_settings: FieldSettings,
    settings: RefinementSettings,
) -> np.ndarray:
    """(n, 4) pixels asked inside each image limit at every knot: ``min(margin_px, α_j,l)``
    with ``α`` narrowed at the ends as the field narrows it; zeros without V1 (the border
    rows are then released, :func:`solve_path`)."""
    fld = field_of(camera, points, start[0], field_settings)
    if field_settings.visibility:
        return np.minimum(settings.margin_px, fld.margins)
    return np.zeros((len(points), 4))


def _knot_thresholds(
    camera: Camera,
    points: np.ndarray,
    start: np.ndarray,
    occlusions: tuple[OcclusionConstraint, ...],
    settings: RefinementSettings,
) -> np.ndarray:
    """(K,) pixels, the thresholds of the soft occlusion distances at every knot:
    ``ζ + min(occlusion_margin_px, half the clearance over ζ at the ends)``."""
    if not occlusions:
        return np.zeros(0)
    ends = np.stack(
        [
            image_features(camera, points, start[0])[0],
            image_features(camera, points, start[-1])[0],
        ]
    )
    d_end = OcclusionGeometry(occlusions).distances(ends).min(axis=0)
    base = np.array([c.min_distance for c in occlusions])
    return base + np.minimum(settings.occlusion_margin_px, 0.5 * (d_end - base))
