"""A safety filter that keeps the image constraints in the closed loop.

The planner keeps the *planned* image trajectory inside the image and away from the
self-occlusion polygons (§3.5); the tracking law of §5 (``tracking_law.py``) only follows
it.  Tracking errors (calibration and depth errors in ``L̂``, noise, latency, the robot's
limits) or a controller without a plan (classical IBVS) can still take a mark out of the
image or behind a face.  :class:`SafetyFilter` wraps any :class:`Controller` and changes
its twist, as little as possible, so that the *measured* image keeps its clearances.

Clearances (pixels) of the measured marks ``s`` (n, 2):

- the ``4n`` border clearances ``h = u_j, W - u_j, v_j, H - v_j`` (``border_clearances``);
- per occlusion constraint ``k`` (mark ``P`` outside the polygon of marks ``Π``):
  ``h_k = d(P, Π) - ζ_k``, the signed distance of ``OcclusionGeometry`` minus ``ζ``.

Each has a gradient ``∇h`` (2n,) with respect to the pixel vector
``s = [u_1, v_1, ..., u_n, v_n]``: ``±1`` on one coordinate for a border, and
``OcclusionGeometry.distance_gradients`` for an occlusion (the unit offset from the
nearest boundary point, spread over the edge's two vertices).  With ``ṡ = L̂ T`` (pixel
units, ``T = (v, ω)`` camera frame, m/s and rad/s), the clearance rate is ``∇h L̂ T``.

Barrier condition (a control-barrier-function condition on the measured image)::

    ∇h L̂ T >= -γ (h - m_h)                                  (one row per clearance)

Held over a vision period ``Δ``, the twist changes the clearance, to first order, by
``Δ ∇h L̂ T``, so the next image has ``h⁺ - m_h >= (1 - γΔ)(h - m_h)``: the clearance in
excess of the margin ``m_h`` decays at most geometrically and never crosses zero while
``γΔ < 1`` (0.2 with the default ``γ = 5 /s`` and a 40 ms vision period); a mark already
inside its margin (``h < m_h``) is pushed back at the rate ``γ (m_h - h)``.

The filtered twist solves the quadratic program over the twist (6 unknowns)::

    minimize  |L̂ (T - T_nom)|² + μ |D (T - T_nom)|²   subject to every row,

``T_nom`` being the nominal controller's twist, ``D T = (v/d̂*, ω)`` the scaled twist and
``μ = damping · trace(L̂_sᵀ L̂_s)/6`` (``L̂_s = L̂ D⁻¹``, the interaction matrix of the scaled
twist: ``μ`` is ``damping`` times the mean eigenvalue of its normal matrix).  When
``T_nom`` satisfies every row it is returned as it is, without calling the solver.

Choices:

- ``L̂ = L(s, ρ*(t), d̂*)`` at the *measured* marks (not at the reference ``s*(t)`` as the
  tracking law): the rows predict how the measured clearances change, and the filter
  matters exactly when the marks are off their reference.  The depths are not measured:
  the plan's ``ρ*(t)`` (``Z = ρ d̂*``) is the best estimate along the planned motion (for
  classical IBVS, the depths of the goal).
- The objective weights the change of the marks' *image velocities*, not of the twist.
  The nominal laws are image-space laws (``ṡ = -λ (s - s*) + ∂s*/∂t``); the twist mixes
  m/s and rad/s whose effects on the image differ by orders of magnitude from one direction
  to another, and the least change of the twist itself is typically a rotation that drags
  every other mark off its track (tracking is wrecked while one constraint is kept).  With
  ``L̂`` as the weight, the filter removes only the part of the image motion that the
  constraint forbids; with ``n >= 3`` marks ``L̂`` has full column rank and the problem is
  strictly convex.
- The damping ``μ`` (Levenberg–Marquardt style, ``damping = 1e-3`` by default) acts only
  on the directions of the twist that ``L̂`` barely sees (the classic coupling of ``v_x``
  with ``ω_y`` and of ``v_y`` with ``ω_x`` for a target of small angular extent).  There
  the image-velocity objective alone is nearly flat: the QP then answers a constraint with
  meters per second and radians per second that cancel each other in ``L̂`` but not in the
  true ``L``, whose depths differ, so the prediction and the clearance fail.  Measured on
  56 kinematic loops of classical IBVS (random targets, rotations up to 120°, 2.5 %
  calibration and 10 % depth errors) in which the unfiltered marks left the image, the
  filtered marks stayed inside in 48 with a damping of ``1e-9``, 51 with ``1e-3`` and 52
  with ``1e-2``; on random filter problems ``1e-3`` raised the image-velocity change of
  the solution by 3.5 % (median) and ``1e-2`` by 30 %, hence the default.  A ridge
  ``1e-9 trace(L̂ᵀL̂)`` is always added, so the Hessian is positive definite for quadprog
  even with ``damping = 0``, ``n < 3`` marks or a degenerate image.
- Margin (pixels), per clearance::

      m_h = min(base + noise_factor σ + speed_factor |ṡ_nom|,
                max(reference_fraction h_ref(t),
                    min(base + noise_factor σ, reference_fraction h_goal)))

  ``σ``: the declared noise of the measured pixels; ``|ṡ_nom|``: the image speed (px/s)
  of the mark under ``T_nom`` (``L̂ T_nom``), for an occlusion its speed relative to the
  nearest point of the polygon's boundary; ``h_ref``: the same clearance at the nominal
  controller's reference ``s*(t)``, ``h_goal`` at its last reference (the goal image,
  ``reference(inf)``), clipped at 0.
- The cap ``reference_fraction h_ref`` keeps the speed term from pushing the marks far
  off a reference that passes close to a limit (the loop would stall behind it), but the
  noise floor ``base + noise_factor σ`` holds anyway: a planned pass closer than that is
  kept at the floor, a few pixels off the reference (capping the floor too let the
  tracking error of 2 of 100 generated scenes at 1 px noise and 10 % calibration error
  cross ζ; not capping the speed term stalled one).
- Goal near a constraint: the floor itself is capped by ``reference_fraction h_goal``
  (``h_goal``: the clearance of the last reference, the goal image, ``reference(inf)``), so
  a goal closer to a limit than the floor stays reachable (the loop does not stall short
  of it).  The caps also keep the two border rows of one coordinate of a mark compatible
  while the margins are small against the image.
- If the rows are inconsistent (many clearances inside their margins, rank-deficient
  images), the relaxed problem with one slack ``δ >= 0`` added to every row
  (``∇h L̂ T + δ >= -γ (h - m_h)``), penalized by ``slack_weight δ²``, is solved instead:
  every row is violated by at most the same, smallest affordable, rate ``δ`` (px/s; all
  gradients have norms between 1 and ``√2``, so one slack is fair to all rows).
- Solver: ``quadprog`` (dense Goldfarb–Idnani dual active-set method).  For 6 unknowns
  and tens of rows it returns the exact solution of the optimal active set (to rounding)
  in a few iterations, about 10 µs, with no tolerance to tune and a definite infeasibility
  report.  OSQP (ADMM, a first-order method) stops at a tolerance, so the rows hold only
  to about its ``eps`` unless polished, and it re-factors its KKT matrix whenever the
  matrices change, which here is every frame; CasADi is a heavy import (its own runtime
  and plugin loading) for a 6-variable problem, and its QP plugins are these same
  algorithms behind a symbolic layer.

Limits: the margin is not a guarantee.  The true clearance rate is ``∇h L T`` with the
true ``L`` (the true intrinsics, depths and ``d*``), so the predicted rate is off by the
calibration and depth errors in ``L̂``, in proportion to the image speed: hence the speed
term, ``speed_factor`` seconds of nominal motion (it also covers a frame of latency and
the first-order prediction over a held twist).  The rows are linear in ``T``; the filter
sees only vision frames and the motion between them is open loop.  The filter is myopic:
where the nominal twist drives a mark straight at a constraint, it holds the mark at its
margin (a stall, not a crossing); going around an obstacle is the planner's work.  A
uniform scaling of the twist by the robot's speed limits (``robot/simulation.py``) keeps every
row with ``h >= m_h`` (its right-hand side is ``<= 0``), and the ones with ``h < m_h``
still push back, more slowly.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import quadprog

from vsplan.planner.barriers import OcclusionConstraint, OcclusionGeometry, border_clearances
from vsplan.planner.camera import Camera
from vsplan.planner.interaction_matrix import interaction_matrix

from .tracking_law import Controller

#: Relative ridge added to ``L̂ᵀL̂`` (times its trace) so quadprog's Hessian is definite.
_RIDGE = 1e-9
#: A filtered twist farther than this (relative) from the nominal one is an active frame.
_ACTIVE = 1e-9


@dataclass(frozen=True)
class FilterSettings:
    """gamma: rate ``γ`` (1/s) of the barrier condition (keep ``γ Δ < 1`` for the vision
    period ``Δ``); base_margin_px: the margin (pixels) with no noise and no motion;
    noise_factor: the margin grows by ``noise_factor σ`` (σ: the declared noise, pixels);
    speed_factor: s, the margin grows by ``speed_factor |ṡ_nom|`` (px/s); reference_fraction:
    a margin never exceeds this fraction of the reference's own clearance at ``t``;
    slack_weight: dimensionless, the weight of ``δ²`` against the objective (both in
    ``(px/s)²``) when the rows are inconsistent, ``δ`` the slack rate; damping: ``ε`` of
    the damping ``μ`` of the scaled twist change (dimensionless, relative to the mean
    eigenvalue of ``L̂_sᵀ L̂_s``; module docstring)."""

    gamma: float = 5.0
    base_margin_px: float = 1.0
    noise_factor: float = 3.0
    speed_factor: float = 0.15
    reference_fraction: float = 0.5
    slack_weight: float = 1e6
    damping: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("gamma", "slack_weight"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        for name in (
            "base_margin_px",
            "noise_factor",
            "speed_factor",
            "reference_fraction",
            "damping",
        ):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a number >= 0, got {v!r}")


@dataclass(frozen=True, eq=False)
class BarrierRows:
    """The barrier conditions ``A T >= b`` of one measured image (m rows).

    Rows ``4j .. 4j+3`` are the border clearances ``u, W - u, v, H - v`` of mark ``j``
    (the order of ``border_clearances``), then one row per occlusion constraint.

    interaction: ``L̂`` (2n, 6), px per unit ``(v [m/s], ω [rad/s])``, camera frame;
    clearance: ``h`` (m,) pixels (an occlusion's is ``d - ζ``); gradient: ``∂h/∂s`` (m, 2n),
    dimensionless, ``s`` the pixel vector ``[u_1, v_1, ...]``; margin: ``m_h`` (m,) pixels;
    A: ``∇h L̂`` (m, 6), px/s per unit twist; b: ``-γ (h - m_h)`` (m,) px/s.
    """

    interaction: np.ndarray
    clearance: np.ndarray
    gradient: np.ndarray
    margin: np.ndarray
    A: np.ndarray
    b: np.ndarray


def solve_filter_qp(
    L: np.ndarray,
    A: np.ndarray,
    b: np.ndarray,
    twist_nominal: np.ndarray,
    slack_weight: float = 1e6,
    damping: float = 1e-3,
    d_star: float = 1.0,
) -> tuple[np.ndarray, float]:
    """``argmin |L (T - T_nom)|² + μ |D (T - T_nom)|²`` subject to ``A T >= b``, by quadprog.

    L: (2n, 6) pixel units; A: (m, 6); b: (m,) px/s; twist_nominal: (6,) m/s, rad/s;
    damping: ``ε``, with ``μ = ε trace(L_sᵀ L_s) / 6 + 1e-9 trace(Lᵀ L)`` where
    ``L_s = L D⁻¹`` is ``L`` for the scaled twist ``D T = (v/d*, ω)`` (``D`` the diagonal
    ``(1/d*, 1/d*, 1/d*, 1, 1, 1)``); d_star: ``d̂*`` meters.
    Returns ``(T (6,), δ)``: ``δ = 0.0`` when the rows are consistent; otherwise ``T`` and
    ``δ > 0`` (px/s) solve the relaxed problem ``A T + δ >= b``, ``δ >= 0`` with the cost
    increased by ``slack_weight δ²``.
    """
    t_nom = np.asarray(twist_nominal, dtype=float)
    H = L.T @ L
    diag = np.diagonal(H)
    trace = float(diag.sum())
    scaled = d_star * d_star * float(diag[:3].sum()) + float(diag[3:].sum())
    mu = damping * scaled / 6.0 + _RIDGE * max(trace, 1.0)
    H[np.arange(3), np.arange(3)] += mu / (d_star * d_star)
    H[np.arange(3, 6), np.arange(3, 6)] += mu
    # quadprog minimizes ½ xᵀ G x - aᵀ x subject to Cᵀ x >= b
    G = 2.0 * H
    a = G @ t_nom
    if not len(b):
        return t_nom.copy(), 0.0
    C = np.ascontiguousarray(A.T)
    try:
        return quadprog.solve_qp(G, a, C, b)[0], 0.0
    except ValueError:
        pass
    m = len(b)
    G2 = np.zeros((7, 7))
    G2[:6, :6] = G
    G2[6, 6] = 2.0 * slack_weight
    a2 = np.append(a, 0.0)
    C2 = np.zeros((7, m + 1))
    C2[:6, :m] = C
    C2[6, :m] = 1.0
    C2[6, m] = 1.0  # δ >= 0
    b2 = np.append(b, 0.0)
    x = quadprog.solve_qp(G2, a2, C2, b2)[0]
    return x[:6], max(float(x[6]), 0.0)


class SafetyFilter:
    """Implements the ``Controller`` protocol around a nominal controller (see the module
    docstring for the law).

    nominal: a ``Controller``; camera: the believed intrinsics (image limits ``W, H`` and
    ``L̂``); d_star: ``d̂*`` meters; rho_at: ``t -> (n,)`` the plan's ``ρ*(t) = Z/d*``
    (for classical IBVS, ``lambda t: rho_desired``); occlusions: the constraints to keep
    (``ζ`` their ``min_distance``); noise_px: the declared σ (pixels) of the measurement
    noise; settings: the filter's parameters.

    Counters (one filter per episode): ``frames`` (calls of ``twist``), ``active_frames``
    (the filtered twist differs from the nominal one by more than 1e-9 relative),
    ``infeasible_frames`` (the rows were inconsistent: the QP needed its slack).
    """

    def __init__(
        self,
        nominal: Controller,
        camera: Camera,
        d_star: float,
        rho_at: Callable[[float], np.ndarray],
        occlusions: Sequence[OcclusionConstraint] = (),
        noise_px: float = 0.0,
        settings: FilterSettings = FilterSettings(),
    ) -> None:
        if not (math.isfinite(d_star) and d_star > 0):
            raise ValueError(f"d_star must be a positive distance in meters, got {d_star}")
        if not (math.isfinite(noise_px) and noise_px >= 0):
            raise ValueError(f"noise_px must be >= 0, got {noise_px}")
        self.nominal = nominal
        self.camera = camera
        self.d_star = float(d_star)
        self.rho_at = rho_at
        self.occlusions = tuple(occlusions)
        self.noise_px = float(noise_px)
        self.settings = settings
        self._geometry = OcclusionGeometry(self.occlusions) if self.occlusions else None
        self._zeta = np.array([c.min_distance for c in self.occlusions], dtype=float)
        self._points = np.array([c.point for c in self.occlusions], dtype=int)
        self._rows = np.arange(len(self.occlusions))
        self._involved = [np.array([c.point, *c.polygon], dtype=int) for c in self.occlusions]
        self._border_gradient: np.ndarray | None = None
        self.frames = 0
        self.active_frames = 0
        self.infeasible_frames = 0

    def reference(self, t: float) -> np.ndarray:
        """(n, 2) pixels: the nominal controller's reference at ``t``."""
        return self.nominal.reference(t)

    def _border_rows(self, n: int) -> np.ndarray:
        """``∂h/∂s`` (4n, 2n) of the border clearances (constant, built once per n)."""
        g = self._border_gradient
        if g is None or g.shape[0] != 4 * n:
            g = np.zeros((4 * n, 2 * n))
            j = np.arange(n)
            g[4 * j, 2 * j] = 1.0
            g[4 * j + 1, 2 * j] = -1.0
            g[4 * j + 2, 2 * j + 1] = 1.0
            g[4 * j + 3, 2 * j + 1] = -1.0
            g.flags.writeable = False  # shared by every BarrierRows without occlusions
            self._border_gradient = g
        return g

    def rows(self, t: float, s: np.ndarray, twist_nominal: np.ndarray) -> BarrierRows:
        """The barrier conditions at the measured marks ``s`` (n, 2) pixels, time ``t`` (s),
        for the nominal twist ``twist_nominal`` (6,) m/s, rad/s (it sets the speed term of
        the margins)."""
        st = self.settings
        s = np.asarray(s, dtype=float)
        n = len(s)
        rho = np.asarray(self.rho_at(t), dtype=float)
        if rho.shape != (n,):
            rho = np.broadcast_to(rho, (n,))
        L = interaction_matrix(self.camera, s, rho, self.d_star)
        W, H = self.camera.width, self.camera.height
        ref = np.asarray(self.reference(t), dtype=float)
        sdot = (L @ np.asarray(twist_nominal, dtype=float)).reshape(n, 2)
        speed = np.sqrt(np.einsum("ij,ij->i", sdot, sdot))
        nb, K = 4 * n, len(self.occlusions)

        clearance = np.empty(nb + K)
        h_ref = np.empty(nb + K)
        wanted = np.empty(nb + K)
        clearance[:nb] = border_clearances(s, W, H).ravel()  # u, W - u, v, H - v per mark
        h_ref[:nb] = border_clearances(ref, W, H).ravel()
        wanted[:nb] = np.repeat(speed, 4)
        if self._geometry is None:
            gradient = self._border_rows(n)
        else:
            gradient = np.empty((nb + K, 2 * n))
            gradient[:nb] = self._border_rows(n)
            d, grads = self._geometry.distance_gradients(s)
            clearance[nb:] = d - self._zeta
            h_ref[nb:] = self._geometry.distances(ref) - self._zeta
            G = gradient[nb:]
            for k, g in enumerate(grads):
                G[k] = g.ravel()
            wanted[nb:] = self._relative_speeds(G.reshape(K, n, 2), sdot, speed)
        wanted *= st.speed_factor
        wanted += st.base_margin_px + st.noise_factor * self.noise_px
        np.maximum(h_ref, 0.0, out=h_ref)
        # the noise floor holds everywhere but near a goal that is closer to the limit
        floor = np.minimum(
            st.base_margin_px + st.noise_factor * self.noise_px,
            st.reference_fraction * np.maximum(self._goal_clearance(ref.shape), 0.0),
        )
        margin = np.minimum(wanted, np.maximum(st.reference_fraction * h_ref, floor))
        A = gradient @ L
        b = -st.gamma * (clearance - margin)
        return BarrierRows(L, clearance, gradient, margin, A, b)

    def _goal_clearance(self, shape: tuple[int, ...]) -> np.ndarray:
        """The clearances (4n + K,) of the nominal controller's last reference (its goal,
        ``reference(inf)``), computed once; +inf when it has none (the noise floor then
        holds everywhere)."""
        goal = getattr(self, "_goal", None)
        if goal is None:
            ref = np.asarray(self.reference(math.inf), dtype=float)
            if ref.shape != shape or not np.all(np.isfinite(ref)):
                goal = np.array(np.inf)
            else:
                border = border_clearances(ref, self.camera.width, self.camera.height).ravel()
                occ = (
                    self._geometry.distances(ref) - self._zeta
                    if self._geometry is not None
                    else np.zeros(0)
                )
                goal = np.concatenate([border, occ])
            self._goal = goal
        return goal

    def _relative_speeds(
        self, grads: np.ndarray, sdot: np.ndarray, speed: np.ndarray
    ) -> np.ndarray:
        """(K,) px/s: per occlusion constraint, the image speed of its mark relative to the
        nearest point of its polygon's boundary under the nominal twist.

        grads: (K, n, 2) the distance gradients; sdot: (n, 2) px/s the marks' velocities;
        speed: (n,) their norms.  The gradient is the unit offset ``ν`` on the mark and
        ``-w_i ν`` on the vertices of the nearest edge (``w_i`` the weights of the nearest
        point), so ``Σ_i (∇_i d · ν) ṡ_i = ṡ_P - Σ w_i ṡ_i`` is the relative velocity.  With
        no gradient (the mark on the boundary) the largest speed of the marks involved is
        used.
        """
        nu = grads[self._rows, self._points]  # (K, 2)
        weights = np.matmul(grads, nu[:, :, None])[:, :, 0]  # (K, n)
        rel = weights @ sdot  # (K, 2)
        out = np.hypot(rel[:, 0], rel[:, 1])
        flat = np.hypot(nu[:, 0], nu[:, 1]) < 0.5
        if flat.any():
            for k in np.flatnonzero(flat):
                out[k] = np.max(speed[self._involved[k]])
        return out

    def twist(self, t: float, s: np.ndarray, t_image: float | None = None) -> np.ndarray:
        """(6,) m/s, rad/s, camera frame: the nominal twist for the measured marks ``s``
        (n, 2) pixels (taken at ``t_image``, default ``t``), changed as little as the
        barrier conditions require; the nominal twist itself when it satisfies them."""
        self.frames += 1
        t_nom = self.nominal.twist(t, s, t_image)
        rows = self.rows(t, s, t_nom)
        A, b = rows.A, rows.b
        if np.all(A @ np.asarray(t_nom, dtype=float) >= b):
            return t_nom
        # a row with no gradient (a mark exactly on its polygon) cannot be acted upon
        keep = np.any(A != 0.0, axis=1)
        if not keep.all():
            A, b = A[keep], b[keep]
        T, slack = solve_filter_qp(
            rows.interaction,
            A,
            b,
            t_nom,
            self.settings.slack_weight,
            self.settings.damping,
            self.d_star,
        )
        if slack > 0.0:
            self.infeasible_frames += 1
        scale = max(float(np.linalg.norm(t_nom)), float(np.linalg.norm(T)), 1e-300)
        if np.linalg.norm(T - t_nom) > _ACTIVE * scale:
            self.active_frames += 1
            # the error the filter leaves is not the nominal law's lag: no integral of it
            hold = getattr(self.nominal, "hold_integral", None)
            if hold is not None:
                hold()
        return T
