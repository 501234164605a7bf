"""The compiled TOPP-RA (``planner/reachability.py``) against closed forms, its own
constraints, and toppra (the reference implementation, a test dependency)."""

from __future__ import annotations

import numpy as np
import pytest
import toppra.algorithm
import toppra.constraint

import vsplan.planner.timing_law as TL
from vsplan.planner.pipeline import plan
from vsplan.planner.reachability import max_speed_profile
from vsplan.scenes import load, planner_view


def _double_integrator(L: float, n: int, acc: float, v_max: float, rng=None):
    """σ̈ within ±acc, σ̇ <= v_max along [0, L] on a grid of n points (uneven with rng)."""
    if rng is None:
        grid = np.linspace(0.0, L, n)
    else:
        grid = np.concatenate([[0.0], np.sort(rng.uniform(0, L, n - 2)), [L]])
    A = np.tile([1.0, -1.0], (n, 1))  # u <= acc, -u <= acc
    B = np.zeros((n, 2))
    g = np.array([acc, acc])
    return A, B, g, np.full(n, v_max**2), grid


@pytest.mark.parametrize("uneven", [False, True])
@pytest.mark.parametrize("v_max", [0.5, 100.0, 1e6, 1e8])  # 1e8: x_max 1e16 x the peak
def test_a_double_integrator_gets_the_bang_bang_profile(uneven, v_max):
    # x = σ̇² is exactly 2 acc σ under full acceleration (x_{i+1} = x_i + 2 Δ u is exact for a
    # constant u): the time-optimal profile is min(2 acc σ, v_max², 2 acc (L - σ)) at the grid
    # points
    L, acc = 2.0, 0.7
    A, B, g, x_max, grid = _double_integrator(
        L, 201, acc, v_max, np.random.default_rng(1) if uneven else None
    )
    sd = max_speed_profile(A, B, g, x_max, grid)
    want = np.sqrt(np.minimum.reduce([2 * acc * grid, x_max, 2 * acc * (L - grid)]))
    # (exact on an uneven grid too: full braking from the end reaches 2 acc (L - σ_i) exactly)
    np.testing.assert_allclose(sd, want, rtol=1e-9, atol=1e-12)


def test_the_profile_keeps_every_constraint_and_starts_and_ends_at_rest():
    rng = np.random.default_rng(5)
    n, m = 150, 24
    grid = np.cumsum(np.r_[0.0, rng.uniform(0.01, 0.05, n - 1)])
    A = rng.normal(size=(n, m))
    B = rng.normal(size=(n, m))
    g = rng.uniform(0.5, 2.0, m)
    x_max = rng.uniform(0.5, 2.0, n)
    sd = max_speed_profile(A, B, g, x_max, grid)
    assert sd is not None
    x = sd**2
    u = np.diff(x) / (2 * np.diff(grid))
    assert x[0] == 0.0 and x[-1] <= 1e-12
    assert np.all(x <= x_max * (1 + 1e-9))
    lhs = A[:-1] * u[:, None] + B[:-1] * x[:-1, None]
    assert np.all(lhs <= g * (1 + 1e-9) + 1e-12)


def _captured_profile_problem(request: dict):
    seen = []
    real = TL._max_speed_profile
    TL._max_speed_profile = lambda *args: (seen.append(args), real(*args))[1]
    try:
        plan(request)
    finally:
        TL._max_speed_profile = real
    grid, a, b, rows, bounds, x_max = seen[0]
    return a @ rows.T, b @ rows.T, bounds, x_max, grid


@pytest.mark.parametrize("acceleration", [0.5, 1e-3, 1e-6])
@pytest.mark.parametrize("shift_px", [20.0, 0.02])
def test_a_profile_far_below_its_speed_bound_keeps_the_acceleration_limits(shift_px, acceleration):
    # regression: clipping the box of x <= x_max lost eps * x_max to rounding, which broke the
    # acceleration rows by up to 9 % (or found no profile) when x_max is 1e10-1e16 x the peak
    base = planner_view(load("mixed-1-007"))
    request = base | {
        "frame_period": 1e-4,
        "step": 0.25,
        "timing": {
            "max_speed": [1e6, 1e6],
            "max_image_speed": 1e6,
            "max_acceleration": [acceleration, acceleration],
        },
        "initial": [[u + shift_px, v + 0.5 * shift_px] for u, v in base["desired"]],
    }
    A, B, g, x_max, grid = _captured_profile_problem(request)
    sd = max_speed_profile(A, B, g, x_max, grid)
    x = sd**2
    u = np.diff(x) / (2 * np.diff(grid))
    assert x_max.max() > 1e8 * x.max()  # the case in point
    assert np.max((A[:-1] * u[:, None] + B[:-1] * x[:-1, None]) / g) <= 1 + 1e-9


@pytest.mark.parametrize(
    "change",
    ["short", "B shape", "decreasing", "repeated", "inf", "negative x_max", "x_max shape"],
)
def test_inconsistent_constraints_are_a_value_error(change):
    A, B, g, x_max, grid = _double_integrator(1.0, 20, 1.0, 1.0)
    if change == "short":
        A, B, x_max, grid = A[:1], B[:1], x_max[:1], grid[:1]
    elif change == "B shape":
        B = B[:, :1]
    elif change == "decreasing":
        grid = grid[::-1].copy()
    elif change == "repeated":
        grid[5] = grid[4]
    elif change == "inf":
        x_max[3] = np.inf
    elif change == "negative x_max":
        x_max[3] = -1.0
    else:
        x_max = x_max[:-1]
    with pytest.raises(ValueError):
        max_speed_profile(A, B, g, x_max, grid)


def test_a_start_at_rest_outside_the_constraints_has_no_profile():
    A, B, g, x_max, grid = _double_integrator(1.0, 20, 1.0, 1.0)
    B[:, 0] = 1.0
    g = np.array([-0.1, 1.0])  # u + x <= -0.1: not even u = 0 at rest
    assert max_speed_profile(A, B, g, x_max, grid) is None


def _toppra_profile(grid, a, b, rows, bounds, x_max):
    xbound = np.stack([np.zeros(len(grid)), x_max], axis=1)

    class _Limits(toppra.constraint.LinearConstraint):
        def __init__(self):
            super().__init__()
            self.identical = True

        def compute_constraint_params(self, path, gridpoints, *args, **kwargs):
            return a, b, np.zeros_like(a), rows, bounds, None, xbound

    class _Grid:
        path_interval = np.array([grid[0], grid[-1]])

    algo = toppra.algorithm.TOPPRA([_Limits()], _Grid(), gridpoints=grid, solver_wrapper="seidel")
    return algo.compute_parameterization(0.0, 0.0)[1]


@pytest.mark.parametrize("name", ["paper-like", "hard-2-001", "occlusion-3-006", "mixed-1-003"])
def test_the_rest_to_rest_profile_is_toppras(name, monkeypatch):
    seen = []
    real = TL._max_speed_profile

    def spy(*args):
        seen.append(args)
        return real(*args)

    monkeypatch.setattr(TL, "_max_speed_profile", spy)
    plan(planner_view(load(name)))
    grid, a, b, rows, bounds, x_max = seen[0]
    mine = real(grid, a, b, rows, bounds, x_max)
    ref = _toppra_profile(grid, a, b, rows, bounds, x_max)
    # toppra solves each step's LP to a tolerance (its seidel solver; it keeps 1e-4 inside
    # some rows); the exact polygons give the same profile to 1.2e-5 of its peak here, and
    # the same duration to 1e-6
    assert np.max(np.abs(mine - ref)) <= 5e-5 * ref.max()

    def duration(sd):
        return float(np.sum(np.diff(grid) / (0.5 * (sd[1:] + sd[:-1]))))

    assert duration(mine) == pytest.approx(duration(ref), rel=1e-6)


def _clipped_reference(pu, px, a, b, c):
    """One Sutherland-Hodgman clip in plain Python, as the compiled module writes it (the
    same operations in the same order: its results are bit for bit)."""
    qu, qx, n = [], [], len(pu)
    for k in range(n):
        j = (k + 1) % n
        fk = a * pu[k] + b * px[k] - c
        fj = a * pu[j] + b * px[j] - c
        if fk <= 0.0:
            qu.append(pu[k])
            qx.append(px[k])
        if (fk < 0.0 < fj) or (fj < 0.0 < fk):
            if abs(fk) <= abs(fj):
                s = fk / (fk - fj)
                qu.append(pu[k] + s * (pu[j] - pu[k]))
                qx.append(px[k] + s * (px[j] - px[k]))
            else:
                s = fj / (fj - fk)
                qu.append(pu[j] + s * (pu[k] - pu[j]))
                qx.append(px[j] + s * (px[k] - px[j]))
    return qu, qx


def _controllable_reference(alpha, beta, gamma, x_max, delta, lo, hi):
    """The x-extent of one grid point's polygon, clipped by every row in index order (the
    slow oracle of the compiled ``_controllable``, which skips the rows that cannot cut)."""
    two = 2.0 * delta
    u_lo, u_hi = (lo - x_max) / two, hi / two
    pu, px = [u_lo, u_hi, u_hi, u_lo], [0.0, 0.0, x_max, x_max]
    pu, px = _clipped_reference(pu, px, two, 1.0, hi)
    pu, px = _clipped_reference(pu, px, -two, -1.0, -lo)
    for a, b, c in zip(alpha.tolist(), beta.tolist(), gamma.tolist(), strict=True):
        if not pu:
            break
        pu, px = _clipped_reference(pu, px, a, b, c)
    if not pu:
        return 1.0, 0.0
    return max(min(px), 0.0), max(px)


@pytest.mark.parametrize("name", ["paper-like", "occlusion-3-006", "mixed-1-003"])
def test_skipping_the_rows_that_cannot_cut_changes_no_bit(name):
    """The controllable sets of a real rest-to-rest problem, against clipping each grid
    point's polygon with all of its rows: equal bit for bit."""
    from vsplan.planner.reachability import controllable_sets

    A, B, g, x_max, grid = _captured_profile_problem(planner_view(load(name)))
    K = controllable_sets(A, B, g, x_max, grid)
    assert not np.isnan(K).any()
    for i in range(len(grid) - 1):
        ref = _controllable_reference(
            A[i], B[i], g, x_max[i], grid[i + 1] - grid[i], K[i + 1, 0], K[i + 1, 1]
        )
        assert (K[i, 0], K[i, 1]) == (ref[0], max(ref[0], ref[1])), i


def test_skipping_rows_changes_no_bit_on_rows_through_and_near_the_vertices():
    """One grid point's polygon, compiled against the plain-Python clip with every row, on
    random problems whose rows pass exactly through a vertex of the box, just inside or
    outside it, or far away, with zero and negative-zero coefficients: equal bit for bit."""
    from vsplan.planner.reachability import _controllable

    rng = np.random.default_rng(11)
    work = np.empty((4, 40))
    for case in range(3000):
        x_max = float(rng.uniform(0.1, 10.0))
        delta = float(rng.uniform(0.01, 1.0))
        lo = float(rng.uniform(0.0, 0.5 * x_max)) if case % 3 else 0.0
        hi = float(rng.uniform(lo, 2.0 * x_max))
        two = 2.0 * delta
        corners = [((lo - x_max) / two, 0.0), (hi / two, 0.0), (hi / two, x_max)]
        m = int(rng.integers(1, 30))
        alpha, beta, gamma = np.empty(m), np.empty(m), np.empty(m)
        for r in range(m):
            a, b = rng.standard_normal(2)
            pick = rng.integers(6)
            if pick == 0:
                a = 0.0
            elif pick == 1:
                b = -0.0
            u, x = corners[rng.integers(len(corners))]
            c = a * u + b * x  # through a corner of the box, as computed
            kind = rng.integers(4)
            if kind == 1:
                c = np.nextafter(c, np.inf)
            elif kind == 2:
                c = np.nextafter(c, -np.inf)
            elif kind == 3:
                c += float(rng.uniform(-1.0, 3.0))
            alpha[r], beta[r], gamma[r] = a, b, c
        got = _controllable(alpha, beta, gamma, x_max, delta, lo, hi, work)
        ref = _controllable_reference(alpha, beta, gamma, x_max, delta, lo, hi)
        assert got == ref, case
