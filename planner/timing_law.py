"""The C2 timing law (§4, eqs. 23-24): sample times and cubic splines ``s*(t)``, ``ρ(t)``.

Two laws give the times of the path's samples (``LAWS``, :mod:`.timing_spec`):

- ``"rest_to_rest"`` (the default): the time-optimal parameterization of the path under
  limits (:class:`~.timing_spec.TimingLimits`) -- camera speed and acceleration (linear
  through the estimate d̂*, angular), the image speed of every mark and the paper's path
  speed (one full step ε per frame period) -- starting and ending at rest.  It is computed
  by reachability analysis (TOPP-RA, Pham & Pham 2018, :mod:`.reachability`) on the
  path's own samples as grid points; the splines are then clamped (zero velocity at both
  ends) and checked densely, and the whole law is slowed down uniformly if interpolation
  overshot a limit (:func:`limit_ratio`).  See ``docs/timing-law.md``.
- ``"constant_speed"``: the paper's law.  Sample times are spaced in proportion to the
  camera displacement of each step:

``t_{k+1} - t_k = T ||Υ_{k+1} - Υ_k|| / ε`` with ``t_0 = 0`` -- a full step of length ``ε``
lasts one frame period ``T``, so a constant ``ε`` gives ``t_k = k T`` as in the paper.  (The
recurrence printed after eq. 22, ``Δt_{k+1} = (ε_k/ε_{k+1}) Δt_k``, is inverted: it would
make long steps short; see ``docs/paper-notes.md``.)

The splines are scipy ``PPoly`` objects (:func:`interpolating_spline`) with coefficients
``c (4, N-1, m)``: on ``[t_i, t_{i+1}]``, ``s(t) = Σ_k c[k, i] (t - t_i)^(3-k)`` (local
variable).  ``boundary="natural"`` (zero second derivative at both ends, the paper's
choice) or ``"clamped"`` (zero velocity at both ends: the robot starts and stops at rest).

**The splines pass the barriers and the limits** (:func:`feasible_timing`).  The paper
interpolates the samples and stops there; a cubic piece may leave the image or cross an
occlusion polygon between two feasible samples.  Every piece is checked
(:func:`check_splines`, against the :class:`SplineBarriers`): its Bernstein hull must lie in
the image (a proof, V1 of §3.5.1) and the occlusion distance (eq. 21) must be ``>= ζ`` at
``OCCLUSION_CHECK_POINTS`` points of the interval (V2 of §3.5.2).  Where a piece may break a
constraint, the exact sample of the midpoint configuration is inserted (the caller's
:data:`SampleAt`: the pipeline gives the potential field's own feasibility test and
projection) and the law is fitted again, at most ``MAX_SPLINE_REFINEMENTS`` times.  The
rest-to-rest law is then slowed down uniformly if its splines overshoot a limit
(:func:`within_limits`).  This module knows neither the potential field nor the request.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
from scipy.interpolate import CubicSpline, PPoly

from .barriers import (
    OcclusionConstraint,
    OcclusionGeometry,
    border_clearances,
    occlusion_distances_into,
)
from .camera import Camera
from .cost_model import UNLIMITED, Budget, check_samples
from .errors import PlanningFailed
from .jit import njit
from .parameterization import camera_twists, twist_at_into, twist_into
from .reachability import max_speed_profile
from .timing_spec import BOUNDARIES, Boundary, PeakRates, TimingLimits, TimingReport, TimingSpec

__all__ = [
    "LIMIT_CHECK_POINTS",
    "MAX_SPLINE_REFINEMENTS",
    "MIN_GRID_INTERVALS",
    "OCCLUSION_CHECK_POINTS",
    "FeasibleTiming",
    "SampleAt",
    "SplineBarriers",
    "SplineCheck",
    "TimingLaw",
    "acceleration_polytope",
    "bernstein_bounds",
    "check_splines",
    "feasible_timing",
    "interpolating_spline",
    "limit_ratio",
    "not_a_knot_coefficients",
    "path_parameter",
    "peak_rates",
    "rest_to_rest_times",
    "sample_times",
    "stationary_timing",
    "stretched",
    "stretched_peaks",
    "timing_law",
    "within_limits",
]

#: Fewest grid intervals of the parameterization (shorter paths have their intervals split).
MIN_GRID_INTERVALS = 8
#: Points per spline interval (ends included) at which the limits are measured: within an
#: interval ``Ϋ`` is linear, so the acceleration peaks at its ends up to the slow variation
#: of ``M(Υ)``; the speed is quadratic and may peak inside.
LIMIT_CHECK_POINTS = 5
#: Points per spline interval at which the occlusion constraints are verified.
OCCLUSION_CHECK_POINTS = 16
#: The time budget is checked every this many spline intervals of the dense check.
CHECK_CHUNK = 256
#: Rounds of sample insertion allowed to repair a spline that may break a constraint.
MAX_SPLINE_REFINEMENTS = 6


def sample_times(path: np.ndarray, step: float, frame_period: float) -> np.ndarray:
    """Times (N,) seconds of the samples of ``path`` (N, 6) ``Υ_k``, for the full step ``ε``
    (Υ units) and the frame period ``T`` (s): ``Δt_k = T ||Υ_{k+1} - Υ_k|| / ε`` (§4)."""
    return path_parameter(path) * (frame_period / step)


@dataclass(frozen=True)
class TimingLaw:
    """``s*(t)`` and ``ρ(t)`` (eq. 23): ``features`` is a cubic spline of (2n,) pixels
    ``[u1, v1, u2, v2, ...]``, ``rho`` one of (n,) ``Z/d*``; ``times`` (N,) seconds;
    ``camera`` one of the (6,) ``Υ(t)`` (when the path was given), for the limits.  The
    splines are scipy ``PPoly`` objects (:func:`interpolating_spline`)."""

    times: np.ndarray
    features: PPoly
    rho: PPoly
    camera: PPoly | None = None

    @property
    def duration(self) -> float:
        """Length of the plan in seconds (``times[-1]``)."""
        return float(self.times[-1])


def timing_law(
    times: np.ndarray,
    features: np.ndarray,
    rho: np.ndarray,
    boundary: Boundary = "natural",
    path: np.ndarray | None = None,
) -> TimingLaw:
    """Fit the C2 splines of eq. 23 through the samples.

    times: (N,) strictly increasing seconds; features: (N, n, 2) pixels; rho: (N, n);
    boundary: ``"natural"`` or ``"clamped"``; path: (N, 6) ``Υ_k`` (optional: a spline of
    the camera configuration is fitted too, for :func:`peak_rates`).
    """
    if boundary not in BOUNDARIES:
        raise ValueError(f"boundary must be one of {BOUNDARIES}, got {boundary!r}")
    t = np.asarray(times, dtype=float)
    F = np.asarray(features, dtype=float)
    s = F.reshape(len(F), -1)
    cam = None if path is None else interpolating_spline(t, path, boundary)
    return TimingLaw(
        times=t,
        features=interpolating_spline(t, s, boundary),
        rho=interpolating_spline(t, rho, boundary),
        camera=cam,
    )


def interpolating_spline(x: np.ndarray, y: np.ndarray, boundary: Boundary) -> PPoly:
    """The C2 cubic spline through ``(x_i, y_i)``: x (N,) strictly increasing, y (N, m);
    ``boundary`` ``"natural"`` (zero second derivative at both ends) or ``"clamped"`` (zero
    first derivative).  The same spline as scipy's ``CubicSpline(x, y, bc_type=boundary)``
    (its oracle in the tests), as a ``PPoly`` (coefficients ``c (4, N-1, m)``), from a
    compiled tridiagonal solve of the knot slopes.  Raises ``ValueError`` unless x is
    strictly increasing with at least 2 knots."""
    X, Y = _knots(x, y)
    c = np.empty((4, len(X) - 1, Y.shape[1]))
    _spline_coefficients(X, Y, _NATURAL if boundary == "natural" else _CLAMPED, c)
    return PPoly.construct_fast(c.reshape((4, len(X) - 1) + np.shape(y)[1:]), X, True, 0)


def not_a_knot_coefficients(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Coefficients ``c`` (4, N-1, m) of the C2 cubic through ``(x_i, y_i)`` whose third
    derivative is continuous at the second and the next-to-last knot (not-a-knot): scipy's
    ``CubicSpline(x, y)`` (its oracle in the tests), in scipy's PPoly convention.  x (N,)
    strictly increasing, y (N, m).  Compiled for N >= 4 (the Thomas algorithm on the slopes,
    :func:`_spline_coefficients`); N = 2 (a line) and N = 3 (a parabola) are scipy's.
    Raises ``ValueError`` unless x is strictly increasing with at least 2 knots."""
    X, Y = _knots(x, y)
    if len(X) < 4:
        return np.asarray(CubicSpline(X, Y).c, dtype=float)
    c = np.empty((4, len(X) - 1, Y.shape[1]))
    _spline_coefficients(X, Y, _NOT_A_KNOT, c)
    return c


def _knots(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x (N,) and y as (N, m), contiguous float64; ``ValueError`` unless x is strictly
    increasing with N >= 2 (the compiled solve divides by the knot spacings unchecked)."""
    X = np.ascontiguousarray(x, dtype=float)
    if X.ndim != 1 or len(X) < 2 or not (np.diff(X) > 0.0).all():
        raise ValueError("the spline's knots must be at least 2, strictly increasing")
    return X, np.ascontiguousarray(np.asarray(y, dtype=float).reshape(len(X), -1))


#: The end conditions of :func:`_spline_coefficients`.
_NATURAL, _CLAMPED, _NOT_A_KNOT = 0, 1, 2


@njit(cache=True, error_model="numpy")
def _spline_coefficients(x, y, ends, c):
    """Coefficients ``c`` (4, N-1, m) of the C2 cubic through the knots: the slopes ``d``
    solve, at every interior knot ``i``, ``Δ_i d_{i-1} + 2 (Δ_{i-1} + Δ_i) d_i +
    Δ_{i-1} d_{i+1} = 3 (Δ_i m_{i-1} + Δ_{i-1} m_i)`` (``m``: the chord slopes) with, by
    ``ends``: ``2 d_0 + d_1 = 3 m_0`` (natural; likewise at the end), ``d_0 = 0``
    (clamped), or the third derivative continuous at ``x_1`` (not-a-knot, N >= 4: ``Δ_1 d_0
    + (Δ_0 + Δ_1) d_1 = (Δ_1 (3 Δ_0 + 2 Δ_1) m_0 + Δ_0² m_1) / (Δ_0 + Δ_1)``, the same at
    ``x_{N-2}`` mirrored).  Natural and clamped are diagonally dominant, so the Thomas
    algorithm is stable.  Not-a-knot's first and last rows are not: the first's elimination
    leaves the second row the pivot ``Δ_0 + Δ_1``, the interior rows stay dominant, and the
    last pivot stays positive (at least ``Δ_{N-3} / 3`` for N >= 5; for N = 4 it shrinks
    with the middle interval, where the problem itself is ill-conditioned and scipy's
    pivoted solve is no closer to the exact spline).  The tests hold it to scipy's on knot
    spacings spread over six decades.  The matrix is the knots' alone: its elimination is
    done once for all the columns.  Then each piece is the cubic Hermite of its end values
    and slopes.  x strictly increasing, N >= 2 (N >= 4 for not-a-knot): unchecked here."""
    n, cols = y.shape
    dx = np.diff(x)
    lower, diag, upper = np.zeros(n), np.zeros(n), np.zeros(n)
    slope, rhs = np.empty((n - 1, cols)), np.empty((n, cols))
    for i in range(n - 1):
        for j in range(cols):
            slope[i, j] = (y[i + 1, j] - y[i, j]) / dx[i]
    for i in range(1, n - 1):
        lower[i], diag[i], upper[i] = dx[i], 2.0 * (dx[i - 1] + dx[i]), dx[i - 1]
        for j in range(cols):
            rhs[i, j] = 3.0 * (dx[i] * slope[i - 1, j] + dx[i - 1] * slope[i, j])
    if ends == _NATURAL:
        diag[0], upper[0] = 2.0, 1.0
        lower[n - 1], diag[n - 1] = 1.0, 2.0
        for j in range(cols):
            rhs[0, j], rhs[n - 1, j] = 3.0 * slope[0, j], 3.0 * slope[n - 2, j]
    elif ends == _CLAMPED:
        diag[0], upper[0] = 1.0, 0.0
        lower[n - 1], diag[n - 1] = 0.0, 1.0
        for j in range(cols):
            rhs[0, j], rhs[n - 1, j] = 0.0, 0.0
    else:
        h0, h1 = dx[0], dx[1]
        diag[0], upper[0] = h1, h0 + h1
        for j in range(cols):
            rhs[0, j] = (h1 * (3.0 * h0 + 2.0 * h1) * slope[0, j] + h0 * h0 * slope[1, j]) / (
                h0 + h1
            )
        h0, h1 = dx[n - 2], dx[n - 3]  # mirrored: the last interval first
        lower[n - 1], diag[n - 1] = h0 + h1, h1
        for j in range(cols):
            rhs[n - 1, j] = (
                h1 * (3.0 * h0 + 2.0 * h1) * slope[n - 2, j] + h0 * h0 * slope[n - 3, j]
            ) / (h0 + h1)
    # the elimination's pivots and multipliers, common to the columns
    cp, den = np.empty(n), np.empty(n)
    cp[0], den[0] = upper[0] / diag[0], diag[0]
    for i in range(1, n):
        den[i] = diag[i] - lower[i] * cp[i - 1]
        cp[i] = upper[i] / den[i] if i < n - 1 else 0.0
    # forward elimination and back substitution of every column, in place: rhs -> slopes d
    d = rhs
    for j in range(cols):
        d[0, j] = rhs[0, j] / den[0]
    for i in range(1, n):
        for j in range(cols):
            d[i, j] = (rhs[i, j] - lower[i] * d[i - 1, j]) / den[i]
    for i in range(n - 2, -1, -1):
        for j in range(cols):
            d[i, j] = d[i, j] - cp[i] * d[i + 1, j]
    for i in range(n - 1):
        for j in range(cols):
            t = (d[i, j] + d[i + 1, j] - 2.0 * slope[i, j]) / dx[i]
            c[0, i, j] = t / dx[i]
            c[1, i, j] = (slope[i, j] - d[i, j]) / dx[i] - t
            c[2, i, j] = d[i, j]
            c[3, i, j] = y[i, j]


def bernstein_bounds(spline: PPoly) -> tuple[np.ndarray, np.ndarray]:
    """Guaranteed bounds of every cubic piece of ``spline`` over its interval.

    Each piece ``c0 x³ + c1 x² + c2 x + c3`` on ``[0, h]`` is rewritten in the Bernstein basis
    of ``τ = x/h``; by the convex-hull property the piece lies between the smallest and the
    largest of its 4 Bernstein coefficients.  Returns ``(lo, hi)``, each (N-1, m).
    """
    c = np.asarray(spline.c, dtype=float)
    h = np.diff(spline.x).reshape((-1,) + (1,) * (c.ndim - 2))
    a3, a2, a1, a0 = c[0] * h**3, c[1] * h**2, c[2] * h, c[3]
    b = np.stack([a0, a0 + a1 / 3.0, a0 + (2.0 * a1 + a2) / 3.0, a0 + a1 + a2 + a3])
    return b.min(axis=0), b.max(axis=0)


# -- the rest-to-rest law ------------------------------------------------------------------


@functools.cache
def acceleration_polytope(k: int = 48) -> tuple[np.ndarray, float]:
    """``k`` unit vectors spread over a hemisphere (a Fibonacci lattice) and the cosine
    ``c`` of their covering angle: ``|d·x| <= c A`` for every direction implies
    ``|x| <= A`` (every unit vector is within that angle of some ``±d``).  Computed on
    first use (~10 ms), not at import; the arrays are read-only."""
    i = np.arange(k) + 0.5
    z = 1.0 - i / k
    r = np.sqrt(1.0 - z * z)
    phi = math.pi * (1.0 + math.sqrt(5.0)) * i
    d = np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
    # the covering cosine, measured on a dense deterministic lattice of the sphere
    m = 20000
    j = np.arange(m) + 0.5
    zz = 1.0 - 2.0 * j / m
    rr = np.sqrt(1.0 - zz * zz)
    pp = math.pi * (1.0 + math.sqrt(5.0)) * j
    S = np.stack([rr * np.cos(pp), rr * np.sin(pp), zz], axis=1)
    # the lattice misses the exact worst direction by up to ~1e-3 in cosine: a margin of 5e-3
    # (the test checks the polytope's vertices against the unit ball exactly)
    d.flags.writeable = False
    return d, float(np.abs(S @ d.T).max(axis=1).min()) - 5e-3


def path_parameter(path: np.ndarray) -> np.ndarray:
    """Arc length ``σ_k`` (N,) of the piecewise-linear path (N, 6) in Υ units."""
    dU = np.linalg.norm(np.diff(np.asarray(path, dtype=float), axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(dU)])


def rest_to_rest_times(path: np.ndarray, features: np.ndarray, limits: TimingLimits) -> np.ndarray:
    """Times (N,) seconds of the samples: the time-optimal motion along the path that
    starts and ends at rest within ``limits``.

    path: (N, 6) ``Υ_k``; features: (N, n, 2) pixels.  The geometric path is the cubic
    spline of ``Υ`` and of the pixels over the arc length σ (the samples are its knots);
    with ``x = σ̇²``, ``u = σ̈`` the twist is ``a(σ) σ̇`` and its rate ``a u + a' x``
    (``a = M(Υ) dΥ/dσ``, eq. 20), the image velocity ``(ds/dσ) σ̇``: the speed limits bound
    ``x``, the acceleration limits are linear in ``(u, x)`` (each norm ball written as the
    polytope of :func:`acceleration_polytope` inside it) -- TOPP-RA's canonical linear form.
    Then ``t(σ) = ∫ dσ / σ̇``, with ``σ̇`` the mean of its values at the ends of a grid
    interval.
    """
    U = np.asarray(path, dtype=float)
    F = np.asarray(features, dtype=float).reshape(len(U), -1)
    sigma = path_parameter(U)
    if len(U) < 2 or not (np.diff(sigma) > 0).all():
        raise ValueError("the path's samples must be distinct")
    grid, sub = _parameter_grid(sigma)
    a, b = _twist_coefficients(not_a_knot_coefficients(sigma, U), sigma, grid, limits.d_star)
    x_max = _squared_speed_bounds(a, _image_slopes(F, sigma, len(grid), sub), limits)
    rows, bounds = _acceleration_rows(limits)
    sd = _max_speed_profile(grid, a, b, rows, bounds, x_max)
    mean = 0.5 * (sd[1:] + sd[:-1])
    if not (mean > 0).all():
        raise ValueError("the parameterization stops inside the path")
    return np.concatenate([[0.0], np.cumsum(np.diff(grid) / mean)])[::sub]


def _parameter_grid(sigma: np.ndarray) -> tuple[np.ndarray, int]:
    """The grid (G,) of the parameterization over the arc lengths ``sigma`` (N,) of the
    samples, and ``sub``, the grid intervals per sample interval: the samples, each interval
    subdivided when the path has few of them (a path of one interval cannot start and end
    at rest on its own grid); ``grid[::sub]`` are the samples."""
    sub = max(1, -(-MIN_GRID_INTERVALS // (len(sigma) - 1)))
    grid = np.append(
        (sigma[:-1, None] + np.diff(sigma)[:, None] * (np.arange(sub) / sub)[None, :]).ravel(),
        sigma[-1],
    )
    return grid, sub


def _twist_coefficients(
    geo: np.ndarray, sigma: np.ndarray, grid: np.ndarray, d_star: float
) -> tuple[np.ndarray, np.ndarray]:
    """``a = M(Υ) dΥ/dσ`` (G, 6) at the grid points of the geometric path ``Υ(σ)`` (the
    PPoly coefficients ``geo`` (4, N-1, 6) on the knots ``sigma`` (N,)) and its derivative
    ``a' = da/dσ`` (G, 6) by a central difference (one-sided at the ends): the twist is
    ``a σ̇`` (eq. 20, d* = ``d_star``), its rate ``a σ̈ + a' σ̇²``."""

    def a_of(s: np.ndarray) -> np.ndarray:
        value, slope = np.empty((len(s), 6)), np.empty((len(s), 6))
        _values_and_slopes(geo, sigma, s, value, slope)
        return camera_twists(value, slope, d_star)

    a = a_of(grid)
    h = 1e-5 * float(grid[-1]) / max(1, len(grid) - 1)
    lo, hi = np.maximum(grid - h, 0.0), np.minimum(grid + h, grid[-1])
    b = (a_of(hi) - a_of(lo)) / (hi - lo)[:, None]
    return a, b


@njit(cache=True)
def _values_and_slopes(c, x, s, value, slope):
    """The piecewise cubic of the PPoly coefficients ``c`` (4, N-1, m) on the breaks ``x``
    (N,) and its first derivative at the points ``s`` (G,), into ``value`` and ``slope``
    (G, m): each point on the piece scipy's PPoly takes (the last ``i`` with ``x_i <= s``,
    the end pieces extended), by :func:`_cubic_at` on the local abscissa."""
    last = len(x) - 2
    for k in range(len(s)):
        i = min(max(np.searchsorted(x, s[k], side="right") - 1, 0), last)
        h = s[k] - x[i]
        for j in range(c.shape[2]):
            value[k, j], slope[k, j], _ = _cubic_at(c, i, j, h)


def _image_slopes(F: np.ndarray, sigma: np.ndarray, points: int, sub: int) -> np.ndarray:
    """``|ds_j/dσ|`` (G,) of the fastest mark at each of the ``points`` grid points: the
    chord slope of the sample interval (of both, at a sample).  F: (N, 2n) pixels of the
    samples; sigma: (N,) their arc lengths; sub: grid intervals per sample interval."""
    chord = np.linalg.norm(np.diff(F, axis=0).reshape(len(sigma) - 1, -1, 2), axis=2).max(axis=1)
    chord /= np.diff(sigma)
    g_idx = np.arange(points)
    before = np.clip((g_idx - 1) // sub, 0, len(chord) - 1)  # the interval ending at it
    after = np.minimum(g_idx // sub, len(chord) - 1)  # the one starting at it
    return np.maximum(chord[before], chord[after])


def _squared_speed_bounds(a: np.ndarray, speed: np.ndarray, limits: TimingLimits) -> np.ndarray:
    """The largest ``x = σ̇²`` (G,) at each grid point: the camera's linear and angular
    speed (``|a σ̇|``, a: (G, 6)), the image speed (``speed`` (G,) ``σ̇``) and the path speed
    ``σ̇`` each within its limit."""
    tiny = 1e-24
    v_lin, v_ang = limits.max_speed
    x_max = np.minimum.reduce(
        [
            v_lin**2 / np.maximum(np.einsum("ij,ij->i", a[:, :3], a[:, :3]), tiny),
            v_ang**2 / np.maximum(np.einsum("ij,ij->i", a[:, 3:], a[:, 3:]), tiny),
            limits.max_image_speed**2 / np.maximum(speed**2, tiny),
            np.full(len(a), limits.max_path_speed**2),
        ]
    )
    return np.minimum(x_max, 1e30)


def _acceleration_rows(limits: TimingLimits) -> tuple[np.ndarray, np.ndarray]:
    """The acceleration limits as ``F r <= g`` on the twist's rate ``r`` (6,): F (4k, 6)
    the ``±d`` of :func:`acceleration_polytope` on the linear and the angular part, g (4k,)
    the limits times the covering cosine."""
    dirs, cover = acceleration_polytope()
    k = len(dirs)
    Fm = np.zeros((4 * k, 6))
    Fm[:k, :3], Fm[k : 2 * k, :3], Fm[2 * k : 3 * k, 3:], Fm[3 * k :, 3:] = (
        dirs,
        -dirs,
        dirs,
        -dirs,
    )
    g = np.concatenate(
        [
            np.full(2 * k, limits.max_acceleration[0] * cover),
            np.full(2 * k, limits.max_acceleration[1] * cover),
        ]
    )
    return Fm, g


def _max_speed_profile(
    grid: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    rows: np.ndarray,
    bounds: np.ndarray,
    x_max: np.ndarray,
) -> np.ndarray:
    """``σ̇`` (G,) at the grid points, from rest to rest: TOPP-RA (:mod:`.reachability`) on
    the constraint ``F (a u + a' x) <= g`` (rows ``F``, bounds ``g``) with
    ``0 <= x <= x_max``."""
    sd = max_speed_profile(a @ rows.T, b @ rows.T, bounds, x_max, grid)
    if sd is None or not np.all(np.isfinite(sd)):
        raise ValueError("no parameterization of the path within the limits")
    return sd


def stretched(law: TimingLaw, k: float) -> TimingLaw:
    """``law`` slowed down uniformly by ``k``: ``s_k(t) = s(t / k)``, the same curves (the
    coefficients of each cubic piece scaled, ``c[m] / k^(3-m)``)."""

    def scale(sp: PPoly) -> PPoly:
        powers = k ** (3.0 - np.arange(4)).reshape((4,) + (1,) * (sp.c.ndim - 1))
        return PPoly.construct_fast(sp.c / powers, sp.x * k, sp.extrapolate, sp.axis)

    return TimingLaw(
        times=law.times * k,
        features=scale(law.features),
        rho=scale(law.rho),
        camera=None if law.camera is None else scale(law.camera),
    )


def peak_rates(law: TimingLaw, d_star: float, points: int = LIMIT_CHECK_POINTS) -> PeakRates:
    """The largest rates of ``law`` measured at ``points`` per spline interval.

    Returns ``speed`` [m/s, rad/s] and ``acceleration`` [m/s², rad/s²] of the camera twist
    (from the camera spline ``Υ(t)`` through eq. 20, d* = ``d_star``), ``image_speed``
    px/s (largest over the marks) and ``path_speed`` (Υ units/s).
    """
    if law.camera is None:
        raise ValueError("the law has no camera spline")
    t = np.ascontiguousarray(law.times, dtype=float)
    cam = np.ascontiguousarray(law.camera.c, dtype=float).reshape(4, len(t) - 1, 6)
    feat = np.ascontiguousarray(law.features.c, dtype=float).reshape(4, len(t) - 1, -1)
    out = np.zeros(7)
    _peaks_into(cam, feat, t, np.linspace(0.0, 1.0, points), float(d_star), out)
    return PeakRates(
        speed=(float(out[0]), float(out[1])),
        acceleration=(float(out[2]), float(out[3])),
        image_speed=float(out[4]),
        path_speed=float(out[5]),
    )


@njit(cache=True, error_model="numpy")
def _cubic_at(c, i, col, x):
    """Value, first and second derivative of piece ``i`` of column ``col`` of the PPoly
    coefficients ``c`` (4, N-1, m) at the local abscissa ``x``."""
    c0, c1, c2, c3 = c[0, i, col], c[1, i, col], c[2, i, col], c[3, i, col]
    return (
        ((c0 * x + c1) * x + c2) * x + c3,
        (3.0 * c0 * x + 2.0 * c1) * x + c2,
        6.0 * c0 * x + 2.0 * c1,
    )


@njit(cache=True, error_model="numpy")
def _peaks_into(cam, feat, t, tau, d_star, out):
    """:func:`peak_rates` compiled: at the fractions ``tau`` of every interval, the camera
    spline's ``Υ``, ``Υ̇``, ``Ϋ`` (``cam`` (4, N-1, 6)), the twist ``M(Υ) Υ̇`` and its rate
    ``M Ϋ + (dM/dt) Υ̇`` (the second term by a central difference along ``Υ̇``), the image
    speed (``feat`` (4, N-1, 2n)); ``out``: the largest linear and angular speed and
    acceleration, image speed, path speed."""
    U, Ud, Udd = np.empty(6), np.empty(6), np.empty(6)
    Up, Um = np.empty(6), np.empty(6)
    R, J = np.empty((3, 3)), np.empty((3, 3))
    tw, twp, twm, acc = np.empty(6), np.empty(6), np.empty(6), np.empty(6)
    m = feat.shape[2] // 2
    for i in range(len(t) - 1):
        h = t[i + 1] - t[i]
        for f in tau:
            x = f * h
            for k in range(6):
                U[k], Ud[k], Udd[k] = _cubic_at(cam, i, k, x)
            nd = math.sqrt(np.sum(Ud * Ud))
            eps = 1e-6 / max(nd, 1e-12)
            for k in range(6):
                Up[k] = U[k] + eps * Ud[k]
                Um[k] = U[k] - eps * Ud[k]
            twist_into(U, Ud, d_star, R, J, tw)
            twist_at_into(R, J, Udd, d_star, acc)  # R, J at U
            twist_into(Up, Ud, d_star, R, J, twp)
            twist_into(Um, Ud, d_star, R, J, twm)
            for k in range(6):
                acc[k] += (twp[k] - twm[k]) / (2.0 * eps)
            out[0] = max(out[0], math.sqrt(tw[0] ** 2 + tw[1] ** 2 + tw[2] ** 2))
            out[1] = max(out[1], math.sqrt(tw[3] ** 2 + tw[4] ** 2 + tw[5] ** 2))
            out[2] = max(out[2], math.sqrt(acc[0] ** 2 + acc[1] ** 2 + acc[2] ** 2))
            out[3] = max(out[3], math.sqrt(acc[3] ** 2 + acc[4] ** 2 + acc[5] ** 2))
            out[5] = max(out[5], nd)
            for j in range(m):
                du = _cubic_at(feat, i, 2 * j, x)[1]
                dv = _cubic_at(feat, i, 2 * j + 1, x)[1]
                out[4] = max(out[4], math.sqrt(du * du + dv * dv))


def stretched_peaks(peaks: PeakRates, k: float) -> PeakRates:
    """:func:`peak_rates` of ``stretched(law, k)`` from those of ``law``: speeds over
    ``k``, accelerations over ``k²``."""
    k2 = k * k
    return PeakRates(
        speed=(peaks.speed[0] / k, peaks.speed[1] / k),
        acceleration=(peaks.acceleration[0] / k2, peaks.acceleration[1] / k2),
        image_speed=peaks.image_speed / k,
        path_speed=peaks.path_speed / k,
    )


def limit_ratio(peaks: PeakRates, limits: TimingLimits) -> float:
    """The uniform slow-down factor ``k >= 1`` that brings ``peaks`` within ``limits``:
    stretching time by ``k`` divides speeds by ``k`` and accelerations by ``k²``."""
    r = [
        peaks.speed[0] / limits.max_speed[0],
        peaks.speed[1] / limits.max_speed[1],
        peaks.image_speed / limits.max_image_speed,
        peaks.path_speed / limits.max_path_speed,
        math.sqrt(peaks.acceleration[0] / limits.max_acceleration[0]),
        math.sqrt(peaks.acceleration[1] / limits.max_acceleration[1]),
    ]
    return max(1.0, *r)


# -- the splines pass the barriers and the limits -------------------------------------------
@dataclass(frozen=True)
class SplineBarriers:
    """The barriers the splines keep between the samples (§3.5).

    visibility: V1 on (every mark inside the image limits); occlusions: the V2 constraints
    (each with its ζ, ``min_distance``, pixels).
    """

    visibility: bool
    occlusions: tuple[OcclusionConstraint, ...] = ()


#: The exact samples of configurations inserted into a path: (M, 6) ``Υ`` -> (pixels
#: (M, n, 2), ``Z/d*`` (M, n)), or None when one of them fails the feasibility test of the
#: path's own samples (the pipeline gives the potential field's).
SampleAt = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray] | None]


@dataclass(frozen=True)
class SplineCheck:
    """What :func:`check_splines` found.

    bad: (N-1,) bools, the intervals whose spline may break a constraint; min_border_px:
    the smallest distance (pixels) of a mark to the image limits over the samples and the
    check points; min_occlusion_px: (K,) per occlusion constraint, the smallest signed
    distance (pixels) over the same.
    """

    bad: np.ndarray
    min_border_px: float
    min_occlusion_px: tuple[float, ...]


@dataclass(frozen=True)
class FeasibleTiming:
    """A timing law whose splines keep every constraint between the samples.

    path: (N, 6) ``Υ_k``; features: (N, n, 2) pixels; rho: (N, n) ``Z/d*`` -- the samples,
    those inserted to repair the splines included; law: the splines (:class:`TimingLaw`, the
    rest-to-rest law stretched within its limits); min_border_px, min_occlusion_px: as in
    :class:`SplineCheck`, of the splines kept; inserted_samples: how many samples were
    inserted; report: the response's ``diagnostics.timing`` (the rest-to-rest law's with the
    ``peaks`` measured by :func:`peak_rates`).
    """

    path: np.ndarray
    features: np.ndarray
    rho: np.ndarray
    law: TimingLaw
    min_border_px: float
    min_occlusion_px: tuple[float, ...]
    inserted_samples: int
    report: TimingReport


def check_splines(
    camera: Camera,
    law: TimingLaw,
    features: np.ndarray,
    barriers: SplineBarriers,
    budget: Budget = UNLIMITED,
) -> SplineCheck:
    """Which spline intervals of ``law`` may leave the image or break an occlusion
    constraint.

    features: (N, n, 2) pixels, the samples ``law`` interpolates; barriers: V1 on (the
    image limits are checked) and the V2 constraints.  Image limits: the Bernstein hull of
    each cubic piece must lie in the image (a proof); occlusions: the distance (eq. 21) at
    ``OCCLUSION_CHECK_POINTS`` points per interval must be >= ζ.  Also measures the smallest
    clearances over the samples and those points.  The intervals are checked in chunks of
    ``CHECK_CHUNK`` (compiled, :func:`_dense_check`), the budget between them.  Raises
    :class:`PlanningFailed` (``numerical_error``) for non-finite coefficients.
    """
    occlusions = barriers.occlusions
    t = law.times
    coef = law.features.c
    if not (np.all(np.isfinite(coef)) and np.all(np.isfinite(law.rho.c))):
        raise PlanningFailed(
            "the splines have non-finite coefficients (step or frame_period out of a usable range)",
            reason="numerical_error",
        )
    sub = np.linspace(0.0, 1.0, OCCLUSION_CHECK_POINTS + 1)[1:-1]
    bad = np.zeros(len(t) - 1, dtype=bool)
    if barriers.visibility:
        lo, hi = bernstein_bounds(law.features)
        bad |= (lo[:, 0::2] < 0.0).any(axis=1) | (hi[:, 0::2] > camera.width).any(axis=1)
        bad |= (lo[:, 1::2] < 0.0).any(axis=1) | (hi[:, 1::2] > camera.height).any(axis=1)
    min_border = float(border_clearances(features, camera.width, camera.height).min())
    geo = OcclusionGeometry(occlusions)
    geo.check_marks(features)
    min_occ = geo.distances(features).min(axis=0) if occlusions else np.zeros(0)
    c = np.ascontiguousarray(coef, dtype=float).reshape(4, len(t) - 1, -1)
    mins = np.concatenate([[min_border], min_occ])
    for a in range(0, len(t) - 1, CHECK_CHUNK):
        budget.check("checking the splines")
        b = min(a + CHECK_CHUNK, len(t) - 1)
        _dense_check(
            c,
            t,
            sub,
            a,
            b,
            float(camera.width),
            float(camera.height),
            geo.pt,
            geo.ea,
            geo.eb,
            geo.bounds,
            geo.zeta,
            bad,
            mins,
        )
    min_border, min_occ = float(mins[0]), mins[1:]
    return SplineCheck(bad, min_border, tuple(float(v) for v in min_occ))


@njit(cache=True, error_model="numpy")
def _dense_check(c, t, sub, a, b, width, height, pt, ea, eb, bounds, zeta, bad, mins):
    """The splines of intervals ``a:b`` at the fractions ``sub`` of each: the smallest
    border clearance into ``mins[0]``, each occlusion constraint's smallest distance into
    ``mins[1 + k]``, ``bad[i]`` for an interval where a distance is below its ζ.  c: the
    features' coefficients (4, N-1, 2n); t: (N,) knots; pt, ea, eb, bounds, zeta: the
    constraints' edge arrays (:class:`~.barriers.OcclusionGeometry`)."""
    n = c.shape[2] // 2
    K = len(zeta)
    px = np.empty((n, 2))
    d = np.empty(K)
    for i in range(a, b):
        h = t[i + 1] - t[i]
        for f in sub:
            x = f * h
            for j in range(n):
                px[j, 0] = _cubic_at(c, i, 2 * j, x)[0]
                px[j, 1] = _cubic_at(c, i, 2 * j + 1, x)[0]
                u, v = px[j, 0], px[j, 1]
                mins[0] = min(mins[0], u, width - u, v, height - v)
            if K:
                occlusion_distances_into(px, pt, ea, eb, bounds, d)
                for k in range(K):
                    mins[1 + k] = min(mins[1 + k], d[k])
                    if d[k] < zeta[k]:
                        bad[i] = True


def feasible_timing(
    camera: Camera,
    path: np.ndarray,
    features: np.ndarray,
    rho: np.ndarray,
    spec: TimingSpec,
    barriers: SplineBarriers,
    sample_at: SampleAt,
    budget: Budget = UNLIMITED,
) -> FeasibleTiming:
    """The timing law of a camera path whose splines keep every constraint (§4 and the
    barriers of §3.5 between the samples).

    camera; path: (N, 6) ``Υ_k`` (``Υ_0 = Υ_i``, ``Υ_{N-1} = 0``); features: (N, n, 2)
    pixels; rho: (N, n) ``Z/d*``; spec: the law; barriers: what the splines keep;
    sample_at: the exact samples of configurations to insert, None when one of them fails
    the test the path's own samples passed; budget: the time budget.

    Fits the law; where a spline interval may break a constraint (:func:`check_splines`),
    inserts the exact sample of the midpoint configuration (a point of the same
    piecewise-linear camera path; with the constant-speed law the times of the other samples
    do not change, the rest-to-rest law re-times the whole path) and fits again, checking
    every interval, at most ``MAX_SPLINE_REFINEMENTS`` times.  The rest-to-rest law is then
    stretched within its limits (:func:`within_limits`).  Raises :class:`PlanningFailed`
    with reason ``spline_violation`` when the splines cannot be repaired (or an inserted
    sample fails ``sample_at``'s test), ``numerical_error`` when the path cannot be timed.
    """
    inserted = 0
    for refinement in range(MAX_SPLINE_REFINEMENTS + 1):
        budget.check("fitting the splines")
        if spec.rest_to_rest:
            times = _rest_to_rest_times(path, features, spec.limits)
        else:
            times = sample_times(path, spec.step, spec.frame_period)
        law, check = _checked_law(camera, times, path, features, rho, spec, barriers, budget)
        if not check.bad.any():
            kept = _feasible(path, features, rho, law, check, inserted, spec)
            return within_limits(kept, spec, budget)
        if refinement == MAX_SPLINE_REFINEMENTS:
            break
        idx = np.flatnonzero(check.bad)
        check_samples(
            len(path) + len(idx),
            features.shape[1],
            "the path with the samples inserted to keep the splines feasible",
        )
        mids = 0.5 * (path[idx] + path[idx + 1])
        exact = sample_at(mids)
        if exact is None:
            break
        mf, mr = exact
        path = np.insert(path, idx + 1, mids, axis=0)
        features = np.insert(features, idx + 1, mf, axis=0)
        rho = np.insert(rho, idx + 1, mr, axis=0)
        inserted += len(idx)
    raise _spline_violation()


def stationary_timing(
    camera: Camera,
    path: np.ndarray,
    features: np.ndarray,
    rho: np.ndarray,
    spec: TimingSpec,
    barriers: SplineBarriers,
) -> FeasibleTiming:
    """The timing law of the zero-length plan: its two equal samples (``path`` (2, 6)
    zeros, ``features`` (2, n, 2) pixels, ``rho`` (2, n)) at ``t = 0`` and ``t = T``.

    barriers: what the splines keep; no time budget is checked (the fit of two samples is
    instant).  No sample can be inserted and no rate is measured (the plan does not move):
    ``spline_violation`` if the check fails.
    """
    times = np.array([0.0, spec.frame_period])
    law, check = _checked_law(camera, times, path, features, rho, spec, barriers, UNLIMITED)
    if check.bad.any():
        raise _spline_violation()
    return _feasible(path, features, rho, law, check, 0, spec)


def within_limits(
    timed: FeasibleTiming, spec: TimingSpec, budget: Budget = UNLIMITED
) -> FeasibleTiming:
    """``timed`` within the limits of the rest-to-rest law: the rates measured on its
    splines (:func:`peak_rates`) go into its report, and the law is stretched by the factor
    ``k >= 1`` (:func:`limit_ratio`, times ``1 + 1e-9``) that brings them within
    ``spec.limits``.  The interpolation is invariant under time scaling (same curve, zero
    end velocities), so the constraints checked on the splines still hold.  The
    constant-speed law is returned as it is."""
    if not spec.rest_to_rest:
        return timed
    budget.check("measuring the timing law's rates")
    law, report = timed.law, timed.report
    peaks = peak_rates(law, spec.limits.d_star)
    k = limit_ratio(peaks, spec.limits)
    if k > 1.0:
        # interpolation overshot a limit: slow the whole law down
        k *= 1.0 + 1e-9
        law, peaks = stretched(law, k), stretched_peaks(peaks, k)
        report = replace(report, stretch=k)
    return replace(timed, law=law, report=replace(report, peaks=peaks))


def _checked_law(
    camera: Camera,
    times: np.ndarray,
    path: np.ndarray,
    features: np.ndarray,
    rho: np.ndarray,
    spec: TimingSpec,
    barriers: SplineBarriers,
    budget: Budget,
) -> tuple[TimingLaw, SplineCheck]:
    """The splines of ``spec`` through the samples at ``times`` (with the camera spline for
    the rest-to-rest law's rates) and what :func:`check_splines` finds on them."""
    law = timing_law(
        times, features, rho, spec.spline_boundary, path=path if spec.rest_to_rest else None
    )
    return law, check_splines(camera, law, features, barriers, budget)


def _feasible(
    path: np.ndarray,
    features: np.ndarray,
    rho: np.ndarray,
    law: TimingLaw,
    check: SplineCheck,
    inserted: int,
    spec: TimingSpec,
) -> FeasibleTiming:
    """The law kept, with its clearances, before any rate is measured."""
    return FeasibleTiming(
        path=path,
        features=features,
        rho=rho,
        law=law,
        min_border_px=check.min_border_px,
        min_occlusion_px=check.min_occlusion_px,
        inserted_samples=inserted,
        report=_report(spec),
    )


def _report(spec: TimingSpec) -> TimingReport:
    """The ``diagnostics.timing`` report before any rate is measured."""
    return TimingReport(
        law=spec.law,
        boundary=spec.spline_boundary,
        limits=spec.limits if spec.rest_to_rest else None,
    )


def _spline_violation() -> PlanningFailed:
    return PlanningFailed(
        "the interpolating spline leaves the image or breaks an occlusion constraint between "
        "samples and inserting samples did not repair it; try a smaller step",
        reason="spline_violation",
    )


def _rest_to_rest_times(path: np.ndarray, features: np.ndarray, limits: TimingLimits) -> np.ndarray:
    """The sample times of the rest-to-rest law (:func:`rest_to_rest_times`), as a planning
    error when the path cannot be timed."""
    try:
        return rest_to_rest_times(path, features, limits)
    except ValueError as exc:
        raise PlanningFailed(
            f"the rest-to-rest timing law failed: {exc}", reason="numerical_error"
        ) from None
