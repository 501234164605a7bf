"""The C2 timing law (§4, eqs. 23-24): sample times and cubic splines ``s*(t)``, ``ρ(t)``.

Two laws give the times of the path's samples (``LAWS``):

- ``"rest_to_rest"`` (the default): the time-optimal parameterization of the path under
  limits (:class:`TimingLimits`) -- camera speed and acceleration (linear through the
  estimate d̂*, angular), the image speed of every mark and the paper's path speed (one full
  step ε per frame period) -- starting and ending at rest.  It is computed by toppra's
  reachability analysis (TOPP-RA, Pham & Pham 2018) on the path's own samples as grid
  points; the splines are then clamped (zero velocity at both ends) and checked densely,
  and the whole law is slowed down uniformly if interpolation overshot a limit
  (:func:`limit_ratio`).  See ``docs/timing-law.md``.
- ``"constant_speed"``: the paper's law.  Sample times are spaced in proportion to the
  camera displacement of each step:

``t_{k+1} - t_k = T ||Υ_{k+1} - Υ_k|| / ε`` with ``t_0 = 0`` -- a full step of length ``ε``
lasts one frame period ``T``, so a constant ``ε`` gives ``t_k = k T`` as in the paper.  (The
recurrence printed after eq. 22, ``Δt_{k+1} = (ε_k/ε_{k+1}) Δt_k``, is inverted: it would
make long steps short; see ``docs/paper-notes.md``.)

The splines are scipy ``CubicSpline`` objects, i.e. ``PPoly`` with coefficients
``c (4, N-1, m)``: on ``[t_i, t_{i+1}]``, ``s(t) = Σ_k c[k, i] (t - t_i)^(3-k)`` (local
variable).  ``boundary="natural"`` (zero second derivative at both ends, the paper's
choice) or ``"clamped"`` (zero velocity at both ends: the robot starts and stops at rest).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.interpolate import CubicSpline, PPoly

from .parameterization import camera_twists

BOUNDARIES = ("natural", "clamped")
LAWS = ("rest_to_rest", "constant_speed")
#: Fewest grid intervals of the parameterization (shorter paths have their intervals split).
MIN_GRID_INTERVALS = 8
#: Points per spline interval (ends included) at which the limits are measured: within an
#: interval ``Ϋ`` is linear, so the acceleration peaks at its ends up to the slow variation
#: of ``M(Υ)``; the speed is quadratic and may peak inside.
LIMIT_CHECK_POINTS = 5


def sample_times(path: np.ndarray, step: float, frame_period: float) -> np.ndarray:
    """Times (N,) seconds of the samples of ``path`` (N, 6) ``Υ_k``, for the full step ``ε``
    (Υ units) and the frame period ``T`` (s): ``Δt_k = T ||Υ_{k+1} - Υ_k|| / ε`` (§4)."""
    return path_parameter(path) * (frame_period / step)


@dataclass(frozen=True)
class TimingLaw:
    """``s*(t)`` and ``ρ(t)``: ``features`` is a CubicSpline of (2n,) pixels
    ``[u1, v1, u2, v2, ...]``, ``rho`` one of (n,) ``Z/d*``; ``times`` (N,) seconds;
    ``camera`` one of the (6,) ``Υ(t)`` (when the path was given), for the limits."""

    times: np.ndarray
    features: CubicSpline
    rho: CubicSpline
    camera: CubicSpline | None = None

    @property
    def duration(self) -> float:
        """Length of the plan in seconds (``times[-1]``)."""
        return float(self.times[-1])


def timing_law(
    times: np.ndarray,
    features: np.ndarray,
    rho: np.ndarray,
    boundary: str = "natural",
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
    bc = "natural" if boundary == "natural" else "clamped"
    cam = None if path is None else CubicSpline(t, np.asarray(path, dtype=float), bc_type=bc)
    return TimingLaw(
        times=t,
        features=CubicSpline(t, s, bc_type=bc),
        rho=CubicSpline(t, np.asarray(rho, dtype=float), bc_type=bc),
        camera=cam,
    )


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
@dataclass(frozen=True)
class TimingLimits:
    """The limits of the rest-to-rest law.

    d_star: d̂*, meters (converts the scaled translation to meters); max_speed: (m/s,
    rad/s) of the camera twist's linear and angular parts (Euclidean norms, camera frame);
    max_acceleration: (m/s², rad/s²) of the twist's rate; max_image_speed: px/s of any
    mark; max_path_speed: Υ units/s (``ε / T``: the paper's speed, one full step per frame).
    """

    d_star: float
    max_speed: tuple[float, float]
    max_acceleration: tuple[float, float]
    max_image_speed: float
    max_path_speed: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "d_star": self.d_star,
            "max_speed": list(self.max_speed),
            "max_acceleration": list(self.max_acceleration),
            "max_image_speed": self.max_image_speed,
            "max_path_speed": self.max_path_speed,
        }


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


def warm_up() -> None:
    """Import the time-parameterization solver (toppra, ~0.8 s: it loads matplotlib) ahead
    of the first plan -- the service calls this when a worker starts."""
    import toppra.algorithm  # noqa: F401
    import toppra.constraint  # noqa: F401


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
    polytope of :func:`acceleration_polytope` inside it) -- toppra's canonical linear form.
    """
    import toppra
    import toppra.algorithm
    import toppra.constraint

    U = np.asarray(path, dtype=float)
    F = np.asarray(features, dtype=float).reshape(len(U), -1)
    sigma = path_parameter(U)
    if len(U) < 2 or not (np.diff(sigma) > 0).all():
        raise ValueError("the path's samples must be distinct")
    geo = CubicSpline(sigma, U)
    d = limits.d_star
    # the grid of the parameterization: the samples, each interval subdivided when the path
    # has few of them (a path of one interval cannot start and end at rest on its own grid)
    sub = max(1, -(-MIN_GRID_INTERVALS // (len(U) - 1)))
    grid = np.append(
        (sigma[:-1, None] + np.diff(sigma)[:, None] * (np.arange(sub) / sub)[None, :]).ravel(),
        sigma[-1],
    )

    def a_of(s: np.ndarray) -> np.ndarray:
        return camera_twists(geo(s), geo(s, 1), d)

    a = a_of(grid)
    h = 1e-5 * float(grid[-1]) / max(1, len(grid) - 1)
    lo, hi = np.maximum(grid - h, 0.0), np.minimum(grid + h, grid[-1])
    b = (a_of(hi) - a_of(lo)) / (hi - lo)[:, None]
    # |ds_j/dσ| of the fastest mark: the chord slope of the sample interval (of both, at a
    # sample)
    chord = np.linalg.norm(np.diff(F, axis=0).reshape(len(U) - 1, -1, 2), axis=2).max(axis=1)
    chord /= np.diff(sigma)
    g_idx = np.arange(len(grid))
    before = np.clip((g_idx - 1) // sub, 0, len(chord) - 1)  # the interval ending at it
    after = np.minimum(g_idx // sub, len(chord) - 1)  # the one starting at it
    speed = np.maximum(chord[before], chord[after])
    tiny = 1e-24
    v_lin, v_ang = limits.max_speed
    x_max = np.minimum.reduce(
        [
            v_lin**2 / np.maximum(np.einsum("ij,ij->i", a[:, :3], a[:, :3]), tiny),
            v_ang**2 / np.maximum(np.einsum("ij,ij->i", a[:, 3:], a[:, 3:]), tiny),
            limits.max_image_speed**2 / np.maximum(speed**2, tiny),
            np.full(len(grid), limits.max_path_speed**2),
        ]
    )
    x_max = np.minimum(x_max, 1e30)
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
    xbound = np.stack([np.zeros(len(grid)), x_max], axis=1)

    class _Limits(toppra.constraint.LinearConstraint):
        def __init__(self) -> None:
            super().__init__()
            self.identical = True

        def compute_constraint_params(
            self, path: Any, gridpoints: np.ndarray, *args: Any, **kwargs: Any
        ) -> tuple:
            return a, b, np.zeros_like(a), Fm, g, None, xbound

    class _Grid:  # the algorithm reads only the interval of the path parameter
        path_interval = np.array([grid[0], grid[-1]])

    algo = toppra.algorithm.TOPPRA([_Limits()], _Grid(), gridpoints=grid, solver_wrapper="seidel")
    _, sd, _ = algo.compute_parameterization(0.0, 0.0)
    if sd is None or not np.all(np.isfinite(sd)):
        raise ValueError("no parameterization of the path within the limits")
    sd = np.maximum(np.asarray(sd, dtype=float), 0.0)
    mean = 0.5 * (sd[1:] + sd[:-1])
    if not (mean > 0).all():
        raise ValueError("the parameterization stops inside the path")
    return np.concatenate([[0.0], np.cumsum(np.diff(grid) / mean)])[::sub]


def stretched(law: TimingLaw, k: float) -> TimingLaw:
    """``law`` slowed down uniformly by ``k``: ``s_k(t) = s(t / k)``, the same curves (the
    coefficients of each cubic piece scaled, ``c[m] / k^(3-m)``)."""

    def scale(sp: CubicSpline | None) -> Any:
        if sp is None:
            return None
        powers = k ** (3.0 - np.arange(4)).reshape((4,) + (1,) * (sp.c.ndim - 1))
        return PPoly.construct_fast(sp.c / powers, sp.x * k, sp.extrapolate, sp.axis)

    return TimingLaw(
        times=law.times * k,
        features=scale(law.features),
        rho=scale(law.rho),
        camera=scale(law.camera),
    )


def peak_rates(law: TimingLaw, d_star: float, points: int = LIMIT_CHECK_POINTS) -> dict[str, Any]:
    """The largest rates of ``law`` measured at ``points`` per spline interval.

    Returns ``speed`` [m/s, rad/s] and ``acceleration`` [m/s², rad/s²] of the camera twist
    (from the camera spline ``Υ(t)`` through eq. 20, d* = ``d_star``), ``image_speed``
    px/s (largest over the marks) and ``path_speed`` (Υ units/s).
    """
    if law.camera is None:
        raise ValueError("the law has no camera spline")
    t = law.times
    tau = np.linspace(0.0, 1.0, points)
    tt = (t[:-1, None] + tau[None, :] * np.diff(t)[:, None]).ravel()
    U, Ud, Udd = law.camera(tt), law.camera(tt, 1), law.camera(tt, 2)
    twist = camera_twists(U, Ud, d_star)
    # d/dt (M(Υ) Υ̇) = M Ϋ + (dM/dt) Υ̇; the second term by a central difference along Υ̇
    eps = 1e-6 / np.maximum(np.linalg.norm(Ud, axis=1), 1e-12)
    dM = (
        camera_twists(U + eps[:, None] * Ud, Ud, d_star)
        - camera_twists(U - eps[:, None] * Ud, Ud, d_star)
    ) / (2.0 * eps[:, None])
    acc = camera_twists(U, Udd, d_star) + dM
    img = law.features(tt, 1)
    img = np.linalg.norm(img.reshape(len(tt), -1, 2), axis=2)
    return {
        "speed": [
            float(np.linalg.norm(twist[:, :3], axis=1).max()),
            float(np.linalg.norm(twist[:, 3:], axis=1).max()),
        ],
        "acceleration": [
            float(np.linalg.norm(acc[:, :3], axis=1).max()),
            float(np.linalg.norm(acc[:, 3:], axis=1).max()),
        ],
        "image_speed": float(img.max()),
        "path_speed": float(np.linalg.norm(Ud, axis=1).max()),
    }


def stretched_peaks(peaks: dict[str, Any], k: float) -> dict[str, Any]:
    """:func:`peak_rates` of ``stretched(law, k)`` from those of ``law``: speeds over
    ``k``, accelerations over ``k²``."""
    out: dict[str, Any] = {}
    for key, val in peaks.items():
        div = k * k if key == "acceleration" else k
        out[key] = [v / div for v in val] if isinstance(val, list) else val / div
    return out


def limit_ratio(peaks: dict[str, Any], limits: TimingLimits) -> float:
    """The uniform slow-down factor ``k >= 1`` that brings ``peaks`` within ``limits``:
    stretching time by ``k`` divides speeds by ``k`` and accelerations by ``k²``."""
    r = [
        peaks["speed"][0] / limits.max_speed[0],
        peaks["speed"][1] / limits.max_speed[1],
        peaks["image_speed"] / limits.max_image_speed,
        peaks["path_speed"] / limits.max_path_speed,
        math.sqrt(peaks["acceleration"][0] / limits.max_acceleration[0]),
        math.sqrt(peaks["acceleration"][1] / limits.max_acceleration[1]),
    ]
    return max(1.0, *r)
