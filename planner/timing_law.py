"""The C2 timing law (§4, eqs. 23-24): sample times and cubic splines ``s*(t)``, ``ρ(t)``.

Sample times are spaced in proportion to the camera displacement of each step:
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

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline, PPoly

BOUNDARIES = ("natural", "clamped")


def sample_times(path: np.ndarray, step: float, frame_period: float) -> np.ndarray:
    """Times (N,) seconds of the samples of ``path`` (N, 6) ``Υ_k``, for the full step ``ε``
    (Υ units) and the frame period ``T`` (s): ``Δt_k = T ||Υ_{k+1} - Υ_k|| / ε`` (§4)."""
    dU = np.linalg.norm(np.diff(np.asarray(path, dtype=float), axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(dU) * (frame_period / step)])


@dataclass(frozen=True)
class TimingLaw:
    """``s*(t)`` and ``ρ(t)``: ``features`` is a CubicSpline of (2n,) pixels
    ``[u1, v1, u2, v2, ...]``, ``rho`` one of (n,) ``Z/d*``; ``times`` (N,) seconds."""

    times: np.ndarray
    features: CubicSpline
    rho: CubicSpline

    @property
    def duration(self) -> float:
        """Length of the plan in seconds (``times[-1]``)."""
        return float(self.times[-1])


def timing_law(times: np.ndarray, features: np.ndarray, rho: np.ndarray,
               boundary: str = "natural") -> TimingLaw:
    """Fit the C2 splines of eq. 23 through the samples.

    times: (N,) strictly increasing seconds; features: (N, n, 2) pixels; rho: (N, n);
    boundary: ``"natural"`` or ``"clamped"``.
    """
    if boundary not in BOUNDARIES:
        raise ValueError(f"boundary must be one of {BOUNDARIES}, got {boundary!r}")
    t = np.asarray(times, dtype=float)
    F = np.asarray(features, dtype=float)
    s = F.reshape(len(F), -1)
    bc = "natural" if boundary == "natural" else "clamped"
    return TimingLaw(times=t, features=CubicSpline(t, s, bc_type=bc),
                     rho=CubicSpline(t, np.asarray(rho, dtype=float), bc_type=bc))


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
