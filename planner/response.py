"""The response contract: a :class:`Plan`, its :class:`Diagnostics` and their JSON.

``Plan.to_dict`` is the JSON document of ``docs/api.md`` ("Response") that the HTTP
service serves unchanged (lists, or numpy arrays for serializers that write them directly).
A plan is also a reference trajectory of the control laws (§5): ``s``, ``s_dot``,
``s_ddot`` and ``rho_at`` evaluate its C2 splines (eq. 23) at any time, as the SDK's plan
does.  :func:`~.pipeline.plan` builds it; this module decides nothing.

The diagnostics are typed, each with the ``to_dict`` of its JSON object: the timing law's
report (:class:`~.timing_spec.TimingReport`) and the NLP's (:class:`RefinementReport`, of
one :class:`Refinement` solve, which :mod:`.path_refinement` returns).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from .scaled_reconstruction import Reconstruction
from .timing_law import TimingLaw
from .timing_spec import TimingReport

__all__ = [
    "Diagnostics",
    "Plan",
    "Refinement",
    "RefinementKind",
    "RefinementReport",
]

#: The two uses of the NLP: smoothing the field's path (``refine``), or planning from the
#: straight line where the field is stuck (``rescue``).
RefinementKind = Literal["refine", "rescue"]


@dataclass(frozen=True)
class Refinement:
    """One solve of the NLP, as the solver saw it (no exact check yet).

    path: (M+2, 6) knots ``Υ_k`` (the starting ones if ``success`` is False); status:
    IPOPT's return status; iterations; cost_before, cost_after: ``J`` of the starting and the
    returned knots; solve_ms, build_ms: wall times (build 0 when the solver was cached).
    """

    path: np.ndarray
    success: bool
    status: str
    iterations: int
    cost_before: float
    cost_after: float
    solve_ms: float
    build_ms: float

    def to_dict(self) -> dict[str, Any]:
        """The solver's fields of ``diagnostics.refinement``."""
        return {
            "status": self.status,
            "success": self.success,
            "iterations": self.iterations,
            "cost_before": self.cost_before,
            "cost_after": self.cost_after,
            "solve_ms": self.solve_ms,
            "build_ms": self.build_ms,
        }


@dataclass(frozen=True)
class RefinementReport:
    """What the response says of one use of the NLP (``diagnostics.refinement``).

    kind: ``"refine"`` or ``"rescue"``; accepted: whether the plan uses the NLP's path;
    reason: why not ('' if accepted); solve: the solve (:class:`Refinement`).
    """

    kind: RefinementKind
    accepted: bool
    reason: str
    solve: Refinement

    def to_dict(self) -> dict[str, Any]:
        """The JSON object: ``kind``, ``accepted``, ``reason`` and the solve's fields."""
        return {
            "kind": self.kind,
            "accepted": self.accepted,
            "reason": self.reason,
            **self.solve.to_dict(),
        }


@dataclass(frozen=True)
class Diagnostics:
    """How the plan was made.

    iterations: potential-field steps; planning_ms: wall time (ms); min_border_px: smallest
    distance (pixels) of any mark to the image limits over the path (samples and spline);
    min_occlusion_px: (K,) per occlusion, the smallest signed distance (pixels) over the
    path; escapes: local-minimum escapes made; margin_px, influence_px: the (smallest) α
    and the (K,) l actually used (pixels); inserted_samples: samples added so that the
    splines keep every constraint; refinement: the NLP's report when it ran (refine or
    rescue), else None; timing: the timing law's report (``law``, ``boundary``,
    ``stretch``, and for the rest-to-rest law ``limits`` and ``peaks``); rounded_samples:
    samples of the field's path moved by the corner rounding.
    """

    iterations: int
    planning_ms: float
    min_border_px: float
    min_occlusion_px: tuple[float, ...]
    escapes: int
    margin_px: float
    influence_px: tuple[float, ...]
    inserted_samples: int = 0
    refinement: RefinementReport | None = None
    timing: TimingReport | None = None
    rounded_samples: int = 0

    def to_dict(self) -> dict[str, Any]:
        """The ``diagnostics`` object of the response."""
        return {
            "iterations": self.iterations,
            "planning_ms": self.planning_ms,
            "min_border_px": self.min_border_px,
            "min_occlusion_px": list(self.min_occlusion_px),
            "escapes": self.escapes,
            "margin_px": self.margin_px,
            "influence_px": list(self.influence_px),
            "inserted_samples": self.inserted_samples,
            "refinement": None if self.refinement is None else self.refinement.to_dict(),
            "timing": None if self.timing is None else self.timing.to_dict(),
            "rounded_samples": self.rounded_samples,
        }


@dataclass(frozen=True, eq=False)
class Plan:
    """A feasible plan.

    times: (N,) s; features: (N, n, 2) pixels; rho: (N, n) ``Z/d*``; camera_path: (N, 6)
    ``Υ_k = [t_k/d*, (uθ)_k]`` of the planned frame in ``F*``; timing: the C2 splines;
    reconstruction: the scaled Euclidean reconstruction; diagnostics; method: how the
    camera path was obtained (``"potential_field"``, ``"rescued"`` or ``"refined"``);
    warnings.  ``s``, ``s_dot``, ``s_ddot``, ``rho_at`` evaluate the splines at any time as
    the SDK's plan does (the reference-trajectory protocol of the control laws).
    The arrays are the plan's own copies (left writeable: scipy's ``Rotation.from_rotvec``
    rejects read-only input).
    """

    times: np.ndarray
    features: np.ndarray
    rho: np.ndarray
    camera_path: np.ndarray
    timing: TimingLaw
    reconstruction: Reconstruction
    diagnostics: Diagnostics
    method: str = "potential_field"
    warnings: tuple[str, ...] = ()

    @property
    def duration(self) -> float:
        """Seconds from the initial to the desired image."""
        return self.timing.duration

    def _clamp(self, t: float | np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(t, dtype=float), 0.0, self.duration)

    def _features_at(self, t: float | np.ndarray, order: int) -> np.ndarray:
        """The features spline's ``order``-th derivative at ``t`` (clamped), shape
        ``t.shape + (n, 2)``; derivatives are zero outside ``[0, duration]``."""
        tt = np.asarray(t, dtype=float)
        spline = self.timing.features if order == 0 else self.timing.features.derivative(order)
        v = spline(self._clamp(tt)).reshape(tt.shape + (self.features.shape[1], 2))
        if order == 0:
            return v
        return np.where(((tt > self.duration) | (tt < 0.0))[..., None, None], 0.0, v)

    def s(self, t: float | np.ndarray) -> np.ndarray:
        """``s*(t)``: pixels, shape ``t.shape + (n, 2)``; the ends' images outside
        ``[0, duration]``."""
        return self._features_at(t, 0)

    def s_dot(self, t: float | np.ndarray) -> np.ndarray:
        """``∂s*/∂t`` (eq. 24): pixels/s, shape ``t.shape + (n, 2)``; zero outside."""
        return self._features_at(t, 1)

    def s_ddot(self, t: float | np.ndarray) -> np.ndarray:
        """``∂²s*/∂t²``: pixels/s², shape ``t.shape + (n, 2)``; zero outside."""
        return self._features_at(t, 2)

    def rho_at(self, t: float | np.ndarray) -> np.ndarray:
        """``ρ*(t) = Z/d*``: shape ``t.shape + (n,)``, clamped to ``[0, duration]``."""
        return self.timing.rho(self._clamp(t))

    def to_dict(self, arrays: bool = False) -> dict[str, Any]:
        """The JSON response of the contract.

        arrays: leave the numeric arrays as (C-contiguous float64) numpy arrays instead of
        lists -- for serializers that write numpy directly (the service uses orjson).
        """
        rec = self.reconstruction

        def out(a: np.ndarray) -> np.ndarray | list[Any]:
            return np.ascontiguousarray(a, dtype=float) if arrays else a.tolist()

        return {
            "status": "ok",
            "method": self.method,
            "times": out(self.times),
            "features": out(self.features),
            "rho": out(self.rho),
            "camera_path": out(self.camera_path),
            "spline": {
                "breaks": out(self.timing.features.x),
                "features_coefficients": out(self.timing.features.c),
                "rho_coefficients": out(self.timing.rho.c),
            },
            "reconstruction": {
                "rotation": rec.rotation.tolist(),
                "translation": rec.translation.tolist(),
                "normal": rec.normal.tolist(),
                "homography": rec.homography.tolist(),
                "parallax": rec.parallax.tolist(),
                "plane": list(rec.plane),
                "residual_px": float(rec.residual_px),
                "method": rec.method,
            },
            "diagnostics": self.diagnostics.to_dict(),
            "warnings": list(self.warnings),
        }
