"""Image-based control laws: the tracking law of the paper (§5) and classical IBVS.

Both return the camera twist ``T_c = (v, ω)`` in the current camera frame (m/s, rad/s)
from the measured features ``s`` (n, 2) pixels.  The interaction matrix is the planner's
``L`` (``vsplan.planner.interaction_matrix``, pixel units, eq. 20) -- never a second copy.

Tracking (§5, the equation after "the camera velocity can be rewritten as"):

    T_c = -λ L̂⁺ (s - s*(t)) + L̂⁺ ∂s*/∂t,   L̂ = L(s*(t), ρ*(t), d̂*)

with ``s*(t)``, ``∂s*/∂t`` (eq. 24) and ``ρ*(t)`` from the plan's splines; after the end of
the plan ``s*`` holds the desired image and ``∂s*/∂t = 0``.  Since the twist is held over a
vision period, ``∂s*/∂t`` is by default its mean over that period (``PlannedTracker``).

Classical IBVS (the baseline, no planning): ``T_c = -λ L̂⁺ (s - s_d)`` with ``L̂`` at the
current features, at the desired ones, or their mean, and the depths of the desired pose
(``Ẑ_j = ρ_j d̂*`` of the desired image: the usual "depth at the goal" approximation).

Gains: constant ``λ``, or ViSP's adaptive gain
``λ(x) = (λ0 - λ∞) exp(-λ'0 x / (λ0 - λ∞)) + λ∞`` of the error norm ``x = |L̂⁺ e|_∞``
(large when the error is small, for a fast final convergence without large initial speeds).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from vsplan.client import Plan
from vsplan.planner.camera import Camera
from vsplan.planner.interaction_matrix import interaction_matrix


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


class Controller(Protocol):
    def twist(self, t: float, s: np.ndarray, t_image: float | None = None) -> np.ndarray:
        """(6,) the camera twist to apply from time ``t`` (s), given the features ``s``
        (n, 2) measured in the image taken at ``t_image`` (default ``t``; earlier with a
        vision latency)."""

    def reference(self, t: float) -> np.ndarray:
        """(n, 2) pixels: the features the controller wants at ``t``."""


@dataclass(frozen=True, eq=False)
class PlannedTracker:
    """The tracking law of §5 on a plan.

    plan: the SDK's plan (splines ``s*``, ``∂s*/∂t``, ``ρ*``); camera: the intrinsics the
    controller believes (``Â``); d_star: ``d̂*`` metres; gain: λ; frame_period: the vision
    period ``T`` (s) over which the twist is held.

    feedforward: ``"frame"`` (default) uses the mean of ``∂s*/∂t`` over the frame the twist
    is held for, ``(s*(t+T) - s*(t)) / T`` -- the exact integral of eq. 24 over the
    zero-order hold, which also stops the feed-forward exactly at the plan's end instead of
    overshooting by up to ``|∂s*/∂t| T``; ``"instant"`` is the paper's ``∂s*/∂t`` at ``t``.
    """

    plan: Plan
    camera: Camera
    d_star: float
    gain: Gain = Gain()
    frame_period: float = 0.04
    feedforward: Literal["frame", "instant"] = "frame"

    def __post_init__(self) -> None:
        if not (math.isfinite(self.d_star) and self.d_star > 0):
            raise ValueError(f"d_star must be a positive distance in metres, got {self.d_star}")
        if not (math.isfinite(self.frame_period) and self.frame_period > 0):
            raise ValueError(f"frame_period must be positive, got {self.frame_period}")
        if self.feedforward not in ("frame", "instant"):
            raise ValueError(f"feedforward must be 'frame' or 'instant', "
                             f"got {self.feedforward!r}")

    def reference(self, t: float) -> np.ndarray:
        return self.plan.s(t)

    def reference_velocity(self, t: float, s_ref: np.ndarray | None = None) -> np.ndarray:
        """(n, 2) pixels/s: the feed-forward velocity used at ``t`` (see ``feedforward``);
        s_ref: ``s*(t)`` if already evaluated."""
        if self.feedforward == "instant":
            return self.plan.s_dot(t)
        T = self.frame_period
        return (self.plan.s(t + T) - (self.plan.s(t) if s_ref is None else s_ref)) / T

    def twist(self, t: float, s: np.ndarray, t_image: float | None = None) -> np.ndarray:
        """``T_c = -λ L̂⁺ (s - s*(t_image)) + L̂⁺ ∂s*/∂t`` (§5): (6,) m/s, rad/s, camera
        frame.  The image is compared with the reference of the instant it was taken; the
        feed-forward is the one of the frame starting at ``t``."""
        t_img = t if t_image is None else t_image
        s_ref = self.plan.s(t)
        L = interaction_matrix(self.camera, s_ref, self.plan.rho_at(t), self.d_star)
        L_pinv = np.linalg.pinv(L)
        seen_ref = s_ref if t_img == t else self.plan.s(t_img)
        e = L_pinv @ (np.asarray(s, dtype=float) - seen_ref).ravel()
        ff = L_pinv @ self.reference_velocity(t, s_ref).ravel()
        return -self.gain(float(np.max(np.abs(e)))) * e + ff


@dataclass(frozen=True, eq=False)
class ClassicalIBVS:
    """Point-to-point IBVS to ``desired`` (n, 2) pixels.

    rho_desired: (n,) ``Z*_j / d*`` of the desired image (depths at the goal); camera: the
    believed intrinsics; d_star: ``d̂*`` metres; interaction: ``"current"`` (L at the
    measured features), ``"desired"`` (constant L at the goal) or ``"mean"`` of the two.
    """

    desired: np.ndarray
    rho_desired: np.ndarray
    camera: Camera
    d_star: float
    gain: Gain = Gain()
    interaction: Literal["current", "desired", "mean"] = "desired"

    def __post_init__(self) -> None:
        if self.interaction not in ("current", "desired", "mean"):
            raise ValueError(f"interaction must be current, desired or mean, "
                             f"got {self.interaction!r}")
        if not (math.isfinite(self.d_star) and self.d_star > 0):
            raise ValueError(f"d_star must be a positive distance in metres, got {self.d_star}")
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
