"""Image-based control laws: the tracking law of the paper (§5) and classical IBVS.

Both return the camera twist ``T_c = (v, ω)`` in the current camera frame (m/s, rad/s)
from the measured features ``s`` (n, 2) pixels.  The interaction matrix is the planner's
``L`` (``vsplan.planner.interaction_matrix``, pixel units, eq. 20) -- never a second copy.

Tracking (§5, the equation after "the camera velocity can be rewritten as"):

    T_c = -λ L̂⁺ (s - s*(t)) + L̂⁺ ∂s*/∂t,   L̂ = L(s*(t), ρ*(t), d̂*)

with ``s*(t)``, ``∂s*/∂t`` (eq. 24) and ``ρ*(t)`` from the plan's splines; after the end of
the plan ``s*`` holds the desired image and ``∂s*/∂t = 0``.  Since the twist is held over a
vision period, ``∂s*/∂t`` is by default its mean over that period (``PlannedTracker``).

Integral action (``PlannedTracker(integral=k_i)``, off by default: the paper's law is
proportional): ``T_c = -λ e - k_i Σ e Δt + L̂⁺ ∂s*/∂t`` with ``e = L̂⁺ (s - s*)``.  With a
wrong ``L̂`` (calibration, depths) the feed-forward is wrong by a slowly varying twist, and a
proportional law lags the reference by about that error over λ; the integral removes the
lag.  ``k_i = λ²/4`` puts both closed-loop poles of ``ë + λ ė + k_i e = 0`` at ``-λ/2``
(critical damping; with the adaptive gain, λ is ``lam0`` here, which the gain stays close
to while the error is small enough for the integral to grow).  The errors ``e`` (m, rad:
a pose error) of successive frames are summed as they are, each in its own camera frame:
the bias the integral learns is itself a camera-frame twist, slowly varying along the
path.  The integral is kept from winding up: it grows only while the plan
runs and every mark is within ``integral_band_px`` of its reference, and fades at the rate
λ/2 otherwise (a larger error is a transient or a saturated robot, not a lag; after the
plan's end the lag is gone); a frame whose twist a safety filter changed neither grows nor
fades it (:meth:`PlannedTracker.hold_integral`).

Classical IBVS (the baseline, no planning): ``T_c = -λ L̂⁺ (s - s_d)`` with ``L̂`` at the
current features, at the desired ones, or their mean, and the depths of the desired pose
(``Ẑ_j = ρ_j d̂*`` of the desired image: the usual "depth at the goal" approximation).

Gains: constant ``λ``, or ViSP's adaptive gain
``λ(x) = (λ0 - λ∞) exp(-λ'0 x / (λ0 - λ∞)) + λ∞`` of the error norm ``x = |L̂⁺ e|_∞``
(large when the error is small, for a fast final convergence without large initial speeds).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, Protocol, runtime_checkable

import numpy as np
from numba import njit

from vsplan.planner.camera import Camera
from vsplan.planner.interaction_matrix import interaction_matrix
from vsplan.planner.request import DEFAULTS


@dataclass(frozen=True)
class Gain:
    """λ (1/s): constant when ``adaptive`` is False (``lam0`` is used), else
    ``λ(x) = (lam0 - lam_inf) exp(-slope x / (lam0 - lam_inf)) + lam_inf``."""

    lam0: float = 4.0
    adaptive: bool = False
    lam_inf: float = 0.5
    slope: float = 30.0

    def __post_init__(self) -> None:
        for name in ("lam0", "lam_inf", "slope"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"gain {name} must be a positive number, got {v!r}")
        if self.adaptive and self.lam0 <= self.lam_inf:
            raise ValueError("adaptive gain needs lam0 > lam_inf")

    def __call__(self, x: float) -> float:
        """λ at the error norm ``x`` (the ∞-norm of ``L̂⁺ e``, as ViSP)."""
        if not self.adaptive:
            return self.lam0
        a = self.lam0 - self.lam_inf
        return a * math.exp(-self.slope * x / a) + self.lam_inf


@runtime_checkable
class ReferenceTrajectory(Protocol):
    """What a control law may ask of a plan: the reference image trajectory, its first two
    derivatives and its depth ratios at any time ``t`` (s).  Both the planner's ``Plan``
    and the SDK's ``Plan`` satisfy it (so a plan made in-process is tracked without going
    through JSON).  ``runtime_checkable`` for ``isinstance`` (``issubclass`` does not work
    with the ``duration`` property).  The tracker uses ``s``, ``s_dot``, ``rho_at`` and
    ``duration``.

    ``s(t)`` (n, 2) pixels, ``s_dot(t)`` pixels/s, ``s_ddot(t)`` pixels/s², ``rho_at(t)``
    (n,) ``Z/d*``; ``duration`` s.  After the end ``s`` holds the desired image and the
    derivatives are zero."""

    @property
    def duration(self) -> float: ...

    def s(self, t: float | np.ndarray) -> np.ndarray: ...

    def s_dot(self, t: float | np.ndarray) -> np.ndarray: ...

    def s_ddot(self, t: float | np.ndarray) -> np.ndarray: ...

    def rho_at(self, t: float | np.ndarray) -> np.ndarray: ...


class Controller(Protocol):
    def twist(self, t: float, s: np.ndarray, t_image: float | None = None) -> np.ndarray:
        """(6,) the camera twist to apply from time ``t`` (s), given the features ``s``
        (n, 2) measured in the image taken at ``t_image`` (default ``t``; earlier with a
        vision latency)."""

    def reference(self, t: float) -> np.ndarray:
        """(n, 2) pixels: the features the controller wants at ``t``."""


#: At or above this 1-norm condition number of ``L^T L``, :func:`pseudo_inverse` takes the
#: SVD.
NORMAL_EQUATIONS_COND = 1e8


def pseudo_inverse(L: np.ndarray) -> np.ndarray:
    """``L⁺`` (6, 2n) of an interaction matrix (2n, 6): ``(L^T L)^-1 L^T`` by Cholesky when
    ``L^T L`` is well conditioned -- its 1-norm condition number, computed exactly from
    the factor, below ``NORMAL_EQUATIONS_COND``, so its 2-norm one below 6x that and the
    normal equations lose at most ~1e-7 (relative) against the SVD -- compiled
    (:func:`_normal_equations_into`); else ``numpy.linalg.pinv`` (which the tests keep as
    the oracle)."""
    L = np.ascontiguousarray(L, dtype=float)
    out = np.empty((6, L.shape[0]))
    if L.ndim == 2 and L.shape[1] == 6 and _normal_equations_into(L, NORMAL_EQUATIONS_COND, out):
        return out
    return np.linalg.pinv(L)


@njit(cache=True)
def _normal_equations_into(L: np.ndarray, max_cond: float, out: np.ndarray) -> bool:
    """``out`` (6, m) = ``(L^T L)^-1 L^T`` for ``L`` (m, 6), by the Cholesky factor ``C`` of
    ``A = L^T L`` and two triangular solves per column; False (``out`` unspecified) when a
    pivot is not positive or ``||A||_1 ||A^-1||_1`` (``A^-1`` from ``C``) is not below
    ``max_cond``."""
    m = L.shape[0]
    A = np.zeros((6, 6))
    for i in range(6):
        for j in range(i + 1):
            s = 0.0
            for k in range(m):
                s += L[k, i] * L[k, j]
            A[i, j] = s
            A[j, i] = s
    C = np.zeros((6, 6))  # lower triangular, A = C C^T
    for j in range(6):
        s = A[j, j]
        for k in range(j):
            s -= C[j, k] * C[j, k]
        if not s > 0.0:
            return False
        C[j, j] = math.sqrt(s)
        for i in range(j + 1, 6):
            s = A[i, j]
            for k in range(j):
                s -= C[i, k] * C[j, k]
            C[i, j] = s / C[j, j]
    inv = np.empty((6, 6))
    e = np.zeros(6)
    for col in range(6):
        e[:] = 0.0
        e[col] = 1.0
        _cholesky_solve(C, e, inv[:, col])
    norm_a, norm_inv = 0.0, 0.0
    for j in range(6):
        sa, si = 0.0, 0.0
        for i in range(6):
            sa += abs(A[i, j])
            si += abs(inv[i, j])
        norm_a, norm_inv = max(norm_a, sa), max(norm_inv, si)
    if not norm_a * norm_inv < max_cond:
        return False
    for col in range(m):
        _cholesky_solve(C, L[col], out[:, col])
    return True


@njit(cache=True)
def _cholesky_solve(C: np.ndarray, b: np.ndarray, x: np.ndarray) -> None:
    """``x`` (6,) = ``(C C^T)^-1 b`` for the lower-triangular ``C`` (6, 6)."""
    y = np.empty(6)
    for i in range(6):  # C y = b
        s = b[i]
        for k in range(i):
            s -= C[i, k] * y[k]
        y[i] = s / C[i, i]
    for i in range(5, -1, -1):  # C^T x = y
        s = y[i]
        for k in range(i + 1, 6):
            s -= C[k, i] * x[k]
        x[i] = s / C[i, i]


class _Integral:
    """The state of a :class:`PlannedTracker`: its integral, ``current`` with the frame at
    ``t``, ``committed`` up to the frame before; ``dt`` (s) the frame's length; ``grew``:
    the frame at ``t`` added to it; ``held``: its growth was taken back; and the last
    reference evaluated (``ref`` at ``ref_t``)."""

    __slots__ = ("committed", "current", "dt", "grew", "held", "ref", "ref_t", "t")

    def __init__(self) -> None:
        self.committed = np.zeros(6)
        self.current = np.zeros(6)
        self.dt = 0.0
        self.grew = False
        self.held = False
        self.t: float | None = None
        #: the last reference asked for, and its instant
        self.ref: np.ndarray | None = None
        self.ref_t: float | None = None


@dataclass(frozen=True, eq=False)
class PlannedTracker:
    """The tracking law of §5 on a plan.

    plan: a :class:`ReferenceTrajectory` (the planner's or the SDK's plan: splines ``s*``,
    ``∂s*/∂t``, ``ρ*``); camera: the intrinsics the
    controller believes (``Â``); d_star: ``d̂*`` meters; gain: λ; frame_period: the vision
    period ``T`` (s) over which the twist is held.

    feedforward: ``"frame"`` (default) uses the mean of ``∂s*/∂t`` over the frame the twist
    is held for, ``(s*(t+T) - s*(t)) / T`` -- the exact integral of eq. 24 over the
    zero-order hold, which also stops the feed-forward exactly at the plan's end instead of
    overshooting by up to ``|∂s*/∂t| T``; ``"instant"`` is the paper's ``∂s*/∂t`` at ``t``.

    integral: ``k_i`` (1/s²), 0 for the paper's proportional law; integral_band_px: the
    integral grows only while every mark is within this distance (pixels) of its reference,
    and fades otherwise (module docstring).  The integral is the tracker's one piece of
    state: one tracker per episode, its frames in time order; calls at the same ``t`` give
    the same twist.
    """

    plan: ReferenceTrajectory
    camera: Camera
    d_star: float
    gain: Gain = Gain()
    frame_period: float = float(DEFAULTS["frame_period"])
    feedforward: Literal["frame", "instant"] = "frame"
    integral: float = 0.0
    integral_band_px: float = 10.0
    _state: _Integral = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.d_star) and self.d_star > 0):
            raise ValueError(f"d_star must be a positive distance in meters, got {self.d_star}")
        if not (math.isfinite(self.frame_period) and self.frame_period > 0):
            raise ValueError(f"frame_period must be positive, got {self.frame_period}")
        if self.feedforward not in ("frame", "instant"):
            raise ValueError(f"feedforward must be 'frame' or 'instant', got {self.feedforward!r}")
        for name in ("integral", "integral_band_px"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        object.__setattr__(self, "_state", _Integral())

    def reference(self, t: float) -> np.ndarray:
        """``s*(t)`` (n, 2) pixels, the last instant's kept (the episode asks for the
        reference of a frame, then for its twist at the same ``t``); read-only."""
        st = self._state
        if st.ref_t != t or st.ref is None:
            st.ref = self.plan.s(t)
            st.ref.flags.writeable = False
            st.ref_t = t
        return st.ref

    @property
    def integral_twist(self) -> np.ndarray:
        """(6,) m/s, rad/s: the integral term ``k_i Σ e Δt`` of the last frame."""
        st = self._state
        return self.integral * st.current

    def hold_integral(self) -> None:
        """Take back the last frame's growth of the integral (a safety filter changed that
        frame's twist: the error it then leaves is not the tracker's lag).  A frame in
        which the integral fades keeps fading; asking again about the held frame does not
        grow it again."""
        st = self._state
        if st.grew:
            st.current = st.committed.copy()
            st.grew = False
        st.held = True

    def _integrated(self, t: float, e: np.ndarray, error_px: float) -> np.ndarray:
        """The integral ``Σ e Δt`` (6,) with the frame at ``t`` (task error ``e``, largest
        mark error ``error_px``) included; the frame before it is committed."""
        st = self._state
        if st.t is None or t != st.t:
            if st.t is not None and t < st.t:
                raise ValueError(f"frames must come in time order: t = {t} after {st.t}")
            st.committed = st.current.copy()
            st.dt = self.frame_period if st.t is None else t - st.t
            st.t, st.held = t, False
        if t <= self.plan.duration and error_px <= self.integral_band_px:
            st.grew = not st.held
            st.current = st.committed + e * st.dt if st.grew else st.committed.copy()
        else:  # the plan has ended, or the error is no lag: what was learnt fades out
            st.grew = False
            st.current = st.committed * math.exp(-0.5 * self.gain.lam0 * st.dt)
        return st.current

    def reference_velocity(self, t: float, s_ref: np.ndarray | None = None) -> np.ndarray:
        """(n, 2) pixels/s: the feed-forward velocity used at ``t`` (see ``feedforward``);
        s_ref: ``s*(t)`` if already evaluated."""
        if self.feedforward == "instant":
            return self.plan.s_dot(t)
        T = self.frame_period
        return (self.plan.s(t + T) - (self.plan.s(t) if s_ref is None else s_ref)) / T

    def twist(self, t: float, s: np.ndarray, t_image: float | None = None) -> np.ndarray:
        """``T_c = -λ e - k_i Σ e Δt + L̂⁺ ∂s*/∂t`` with ``e = L̂⁺ (s - s*(t_image))`` (§5
        with the optional integral): (6,) m/s, rad/s, camera frame.  The image is compared
        with the reference of the instant it was taken; the feed-forward is the one of the
        frame starting at ``t``."""
        t_img = t if t_image is None else t_image
        s_ref = self.reference(t)
        L = interaction_matrix(self.camera, s_ref, self.plan.rho_at(t), self.d_star)
        L_pinv = pseudo_inverse(L)
        seen_ref = s_ref if t_img == t else self.plan.s(t_img)
        diff = np.asarray(s, dtype=float) - seen_ref
        e = L_pinv @ diff.ravel()
        ff = L_pinv @ self.reference_velocity(t, s_ref).ravel()
        twist = -self.gain(float(np.max(np.abs(e)))) * e + ff
        if self.integral > 0.0:
            error_px = float(np.sqrt(np.max(np.sum(diff * diff, axis=1))))
            twist = twist - self.integral * self._integrated(t, e, error_px)
        return twist


@dataclass(frozen=True, eq=False)
class ClassicalIBVS:
    """Point-to-point IBVS to ``desired`` (n, 2) pixels.

    rho_desired: (n,) ``Z*_j / d*`` of the desired image (depths at the goal); camera: the
    believed intrinsics; d_star: ``d̂*`` meters; interaction: ``"current"`` (L at the
    measured features), ``"desired"`` (constant L at the goal) or ``"mean"`` of the two.
    """

    desired: np.ndarray
    rho_desired: np.ndarray
    camera: Camera
    d_star: float
    gain: Gain = Gain()
    interaction: Literal["current", "desired", "mean"] = "desired"
    _L_desired: np.ndarray = field(init=False, repr=False)
    _L_desired_pinv: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.interaction not in ("current", "desired", "mean"):
            raise ValueError(
                f"interaction must be current, desired or mean, got {self.interaction!r}"
            )
        if not (math.isfinite(self.d_star) and self.d_star > 0):
            raise ValueError(f"d_star must be a positive distance in meters, got {self.d_star}")
        L = interaction_matrix(self.camera, self.desired, self.rho_desired, self.d_star)
        object.__setattr__(self, "_L_desired", L)
        object.__setattr__(self, "_L_desired_pinv", np.linalg.pinv(L))

    def reference(self, t: float) -> np.ndarray:
        return np.asarray(self.desired, dtype=float)

    def twist(self, t: float, s: np.ndarray, t_image: float | None = None) -> np.ndarray:
        """``T_c = -λ L̂⁺ (s - s_d)``: (6,) m/s, rad/s, camera frame (``t``, ``t_image``
        do not matter: the goal is fixed)."""
        s = np.asarray(s, dtype=float)
        if self.interaction == "desired":
            L_pinv = self._L_desired_pinv
        else:
            L = interaction_matrix(self.camera, s, self.rho_desired, self.d_star)
            if self.interaction == "mean":
                L = 0.5 * (L + self._L_desired)
            L_pinv = np.linalg.pinv(L)
        e = L_pinv @ (s - self.desired).ravel()
        return -self.gain(float(np.max(np.abs(e)))) * e
