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

from .jit import njit

#: Relative slack of the controllable sets against rounding: an empty set is one whose
#: bounds cross by more than this times their scale (the largest ``x_max``).
SLACK = 1e-12


@njit(cache=True)
def _clip(pu, px, n, a, b, c, qu, qx):
    """The polygon (``pu``, ``px``: its ``n`` vertices) cut by ``a u + b x <= c``, into
    ``qu``, ``qx``; returns its vertex count (Sutherland-Hodgman, one half-plane)."""
    if n == 0:
        return 0
    m = 0
    # each vertex's f once: the f of vertex k + 1 is the next step's f of vertex k
    uj, xj = pu[0], px[0]
    fj = a * uj + b * xj - c
    for k in range(n):
        uk, xk, fk = uj, xj, fj
        j = k + 1 if k + 1 < n else 0
        uj, xj = pu[j], px[j]
        fj = a * uj + b * xj - c
        if fk <= 0.0:
            qu[m], qx[m] = uk, xk
            m += 1
        if (fk < 0.0 < fj) or (fj < 0.0 < fk):
            # from the vertex nearer the line (the smaller |f|): its error is eps times the
            # distance to the crossing, not to a far vertex of the box
            if abs(fk) <= abs(fj):
                s = fk / (fk - fj)
                qu[m], qx[m] = uk + s * (uj - uk), xk + s * (xj - xk)
            else:
                s = fj / (fj - fk)
                qu[m], qx[m] = uj + s * (uk - uj), xj + s * (xk - xj)
            m += 1
    return m


@njit(cache=True)
def _bounding_box(pu, px, n):
    """The smallest and largest ``u`` and ``x`` of the polygon's ``n`` vertices."""
    u_lo, u_hi, x_lo, x_hi = pu[0], pu[0], px[0], px[0]
    for k in range(1, n):
        u_lo, u_hi = min(u_lo, pu[k]), max(u_hi, pu[k])
        x_lo, x_hi = min(x_lo, px[k]), max(x_hi, px[k])
    return u_lo, u_hi, x_lo, x_hi


@njit(cache=True)
def _controllable(alpha, beta, gamma, x_max, delta, lo, hi, work):
    """The ``x``-extent ``(min, max)`` of ``{(u, x) : α u + β x <= γ, 0 <= x <= x_max,
    lo <= x + 2 Δ u <= hi}``; ``(1, 0)`` when it is empty.  work: (4, m + 8) scratch.

    A row whose half-plane holds the polygon's bounding box is skipped (most of the ``m``
    rows are such at a grid point): rounding is monotonic, so ``a u_k + b x_k - c`` at
    every vertex is then ``<= 0`` as computed, and the clip would return the polygon
    unchanged -- the result is that of clipping with every row, bit for bit."""
    pu, px, qu, qx = work[0], work[1], work[2], work[3]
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
    b_ulo, b_uhi, b_xlo, b_xhi = _bounding_box(pu, px, n) if n > 0 else (0.0, 0.0, 0.0, 0.0)
    for r in range(len(alpha)):
        if n == 0:
            break
        a, b, c = alpha[r], beta[r], gamma[r]
        if a * (b_uhi if a > 0.0 else b_ulo) + b * (b_xhi if b > 0.0 else b_xlo) - c <= 0.0:
            continue
        n = _clip(pu, px, n, a, b, c, qu, qx)
        pu, qu = qu, pu
        px, qx = qx, px
        if n > 0:
            b_ulo, b_uhi, b_xlo, b_xhi = _bounding_box(pu, px, n)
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
    scale = max(x_max.max(), 1e-300)
    K = np.full((G, 2), np.nan)
    K[G - 1, 0], K[G - 1, 1] = 0.0, 0.0
    work = np.empty((4, A.shape[1] + 8))
    for i in range(G - 2, -1, -1):
        lo, hi = _controllable(
            A[i], B[i], g, x_max[i], grid[i + 1] - grid[i], K[i + 1, 0], K[i + 1, 1], work
        )
        if lo > hi + SLACK * scale:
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
    (G, m), g (m,)) and ``0 <= x <= x_max`` (G,) on the strictly increasing grid (G,);
    None when no such motion exists (a controllable set is empty, or the start at rest is
    not in ``K_0``).  Raises ``ValueError`` for inconsistent shapes, a grid that is not
    strictly increasing, non-finite constraints or a negative ``x_max``."""
    A = np.ascontiguousarray(A, dtype=float)
    B = np.ascontiguousarray(B, dtype=float)
    g = np.ascontiguousarray(g, dtype=float)
    x_max = np.ascontiguousarray(x_max, dtype=float)
    grid = np.ascontiguousarray(grid, dtype=float)
    G = len(grid)
    if grid.ndim != 1 or G < 2 or A.shape != B.shape or A.shape != (G, len(g)) or g.ndim != 1:
        raise ValueError(
            f"grid (G,) with G >= 2, A and B (G, m), g (m,) expected, got grid {grid.shape}, "
            f"A {A.shape}, B {B.shape}, g {g.shape}"
        )
    if x_max.shape != (G,):
        raise ValueError(f"x_max ({G},) expected, got {x_max.shape}")
    if not (np.diff(grid) > 0).all():
        raise ValueError("the grid must be strictly increasing")
    arrays = (A, B, g, x_max, grid)
    if not all(np.isfinite(a).all() for a in arrays) or (x_max < 0).any():
        raise ValueError("the constraints must be finite and x_max >= 0")
    K = controllable_sets(A, B, g, x_max, grid)
    if np.isnan(K).any() or K[0, 0] > SLACK * max(float(x_max.max()), 1e-300):
        return None
    return np.sqrt(forward_pass(A, B, g, grid, K))
