"""Time-optimal path parameterization by reachability analysis (TOPP-RA, Pham & Pham 2018),
compiled: the solver of the rest-to-rest timing law (:mod:`.timing_law`).

On a grid ``σ_0 < ... < σ_N`` of the path parameter, with ``x_i = σ̇²`` at grid point ``i``
and ``u_i = σ̈`` constant on ``[σ_i, σ_{i+1}]`` (so ``x_{i+1} = x_i + 2 Δ_i u_i``), every
grid point carries linear constraints on ``(u, x)``:

    α_ir u + β_ir x <= γ_r   (r = 1..m),      0 <= x <= x_max,i

TOPP-RA computes the *controllable sets* backwards, ``K_N = {0}`` (at rest at the end) and
``K_i = {x : some feasible u at i takes x into K_{i+1}}`` -- each the ``x``-extent of a convex
polygon in the ``(u, x)`` plane, computed exactly here by clipping a box with the ``m + 2``
half-planes (no LP solver: the polygon has few vertices) -- then goes forwards from
``x_0 = 0`` with the largest feasible ``u_i`` that stays in ``K_{i+1}``.  The result is the
time-optimal ``σ̇`` on the grid (the paper of TOPP-RA proves it; toppra, the reference
implementation, is this module's oracle in ``tests/test_reachability.py``).
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: Relative slack of the controllable sets against rounding (an empty set is one whose
#: bounds cross by more than this times their scale).
SLACK = 1e-9


@njit(cache=True)
def _clip(pu, px, n, a, b, c, qu, qx):
    """The polygon (``pu``, ``px``: its ``n`` vertices) cut by ``a u + b x <= c``, into
    ``qu``, ``qx``; returns its vertex count (Sutherland-Hodgman, one half-plane)."""
    m = 0
    for k in range(n):
        j = (k + 1) % n
        uk, xk, uj, xj = pu[k], px[k], pu[j], px[j]
        fk = a * uk + b * xk - c
        fj = a * uj + b * xj - c
        if fk <= 0.0:
            qu[m], qx[m] = uk, xk
            m += 1
        if (fk < 0.0 < fj) or (fj < 0.0 < fk):
            s = fk / (fk - fj)
            qu[m], qx[m] = uk + s * (uj - uk), xk + s * (xj - xk)
            m += 1
    return m


@njit(cache=True)
def _controllable(alpha, beta, gamma, x_max, delta, lo, hi):
    """The ``x``-extent ``(min, max)`` of ``{(u, x) : α u + β x <= γ, 0 <= x <= x_max,
    lo <= x + 2 Δ u <= hi}``; ``(1, 0)`` when it is empty."""
    m = len(alpha) + 8
    pu, px, qu, qx = np.empty(m), np.empty(m), np.empty(m), np.empty(m)
    # the box: x in [0, x_max], u from the reach constraint over that x range
    two = 2.0 * delta
    u_lo, u_hi = (lo - x_max) / two, hi / two
    pu[0], px[0] = u_lo, 0.0
    pu[1], px[1] = u_hi, 0.0
    pu[2], px[2] = u_hi, x_max
    pu[3], px[3] = u_lo, x_max
    n = 4
    n = _clip(pu, px, n, two, 1.0, hi, qu, qx)
    n = _clip(qu, qx, n, -two, -1.0, -lo, pu, px)
    for r in range(len(alpha)):
        if n == 0:
            break
        n = _clip(pu, px, n, alpha[r], beta[r], gamma[r], qu, qx)
        pu, qu = qu, pu
        px, qx = qx, px
    if n == 0:
        return 1.0, 0.0
    x_lo, x_hi = np.inf, -np.inf
    for k in range(n):
        x_lo = min(x_lo, px[k])
        x_hi = max(x_hi, px[k])
    return max(x_lo, 0.0), x_hi


@njit(cache=True)
def controllable_sets(A, B, g, x_max, grid):
    """``K_i`` (G, 2) backwards from ``K_N = {0}``: A, B (G, m) the ``α``, ``β`` of every grid
    point, g (m,) the ``γ``, x_max (G,), grid (G,) ``σ_i``.  A row of NaN from the first
    empty set on (going backwards)."""
    G = len(grid)
    K = np.full((G, 2), np.nan)
    K[G - 1, 0], K[G - 1, 1] = 0.0, 0.0
    for i in range(G - 2, -1, -1):
        lo, hi = _controllable(
            A[i], B[i], g, x_max[i], grid[i + 1] - grid[i], K[i + 1, 0], K[i + 1, 1]
        )
        if lo > hi + SLACK * max(1.0, abs(hi)):
            return K
        K[i, 0], K[i, 1] = lo, max(lo, hi)
    return K


@njit(cache=True)
def forward_pass(A, B, g, grid, K):
    """``x_i = σ̇²`` (G,) from ``x_0 = 0``: at each grid point the largest ``u`` the
    constraints allow that keeps ``x_{i+1}`` in ``K_{i+1}``."""
    G = len(grid)
    x = np.zeros(G)
    for i in range(G - 1):
        xi = x[i]
        two = 2.0 * (grid[i + 1] - grid[i])
        u = (K[i + 1, 1] - xi) / two
        for r in range(A.shape[1]):
            a = A[i, r]
            if a > 0.0:
                u = min(u, (g[r] - B[i, r] * xi) / a)
        nxt = xi + two * u
        x[i + 1] = min(max(nxt, K[i + 1, 0], 0.0), K[i + 1, 1])
    return x


def max_speed_profile(
    A: np.ndarray, B: np.ndarray, g: np.ndarray, x_max: np.ndarray, grid: np.ndarray
) -> np.ndarray | None:
    """``σ̇`` (G,) at the grid points, from rest to rest, under ``A u + B x <= g`` (A, B
    (G, m), g (m,)) and ``0 <= x <= x_max`` (G,); None when no such motion exists (a
    controllable set is empty, or the start at rest is not in ``K_0``)."""
    A = np.ascontiguousarray(A, dtype=float)
    B = np.ascontiguousarray(B, dtype=float)
    g = np.ascontiguousarray(g, dtype=float)
    x_max = np.ascontiguousarray(x_max, dtype=float)
    grid = np.ascontiguousarray(grid, dtype=float)
    K = controllable_sets(A, B, g, x_max, grid)
    if np.isnan(K).any() or K[0, 0] > SLACK * max(1.0, K[0, 1]):
        return None
    return np.sqrt(forward_pass(A, B, g, grid, K))
