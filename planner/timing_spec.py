"""What the timing law (§4) is asked for and what it reports: the laws and end conditions a
request may name, the limits of the rest-to-rest law, the law of one plan, and the
response's ``diagnostics.timing``.

Types only (no numpy, no spline): the request contract (:mod:`.request`) reads the allowed
values here, the timing law (:mod:`.timing_law`) computes with them, the response
(:mod:`.response`) serializes the report.  ``docs/timing-law.md`` explains the laws.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Literal, get_args

__all__ = [
    "BOUNDARIES",
    "LAWS",
    "Boundary",
    "LawName",
    "PeakRates",
    "TimingLimits",
    "TimingReport",
    "TimingSpec",
]

#: The timing laws: the time-optimal motion that starts and ends at rest (the default), or
#: the paper's constant-speed law.
LawName = Literal["rest_to_rest", "constant_speed"]
#: The end conditions of the splines: zero second derivative (the paper's choice) or zero
#: velocity at both ends.
Boundary = Literal["natural", "clamped"]
LAWS: tuple[LawName, ...] = get_args(LawName)
BOUNDARIES: tuple[Boundary, ...] = get_args(Boundary)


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
        """The ``limits`` object of ``diagnostics.timing``."""
        return {
            "d_star": self.d_star,
            "max_speed": list(self.max_speed),
            "max_acceleration": list(self.max_acceleration),
            "max_image_speed": self.max_image_speed,
            "max_path_speed": self.max_path_speed,
        }


@dataclass(frozen=True)
class TimingSpec:
    """The timing law a plan asks for (§4).

    law: one of ``LAWS``; boundary: the end conditions of the ``"constant_speed"`` law (one
    of ``BOUNDARIES``; the rest-to-rest law is always clamped); step: ε, the length of a
    full step (Υ units); frame_period: T, the duration of a full step (s); limits: the
    rest-to-rest law's limits (unused by the constant-speed law).
    """

    law: LawName
    boundary: Boundary
    step: float
    frame_period: float
    limits: TimingLimits

    @property
    def rest_to_rest(self) -> bool:
        """Whether the law is the time-optimal one that starts and ends at rest."""
        return self.law == "rest_to_rest"

    @property
    def spline_boundary(self) -> Boundary:
        """The end conditions the splines are fitted with."""
        return "clamped" if self.rest_to_rest else self.boundary


@dataclass(frozen=True)
class PeakRates:
    """The largest rates of a timing law measured on its splines
    (:func:`~.timing_law.peak_rates`).

    speed: (m/s, rad/s) and acceleration: (m/s², rad/s²), norms of the camera twist's
    linear and angular parts and of its rate (eq. 20); image_speed: px/s, largest over the
    marks; path_speed: Υ units/s.
    """

    speed: tuple[float, float]
    acceleration: tuple[float, float]
    image_speed: float
    path_speed: float

    def to_dict(self) -> dict[str, Any]:
        """The ``peaks`` object of ``diagnostics.timing``."""
        return {
            "speed": list(self.speed),
            "acceleration": list(self.acceleration),
            "image_speed": self.image_speed,
            "path_speed": self.path_speed,
        }


@dataclass(frozen=True)
class TimingReport:
    """The response's ``diagnostics.timing``.

    law, boundary: the law and the end conditions its splines were fitted with; stretch:
    the uniform slow-down ``k >= 1`` applied after the rates were measured (1.0 when none);
    limits: the rest-to-rest law's limits (None for the constant-speed law); peaks: the
    rates measured on the splines, after the stretch (the rest-to-rest law only; None when
    none was measured, as for the zero-length plan).
    """

    law: LawName
    boundary: Boundary
    stretch: float = 1.0
    limits: TimingLimits | None = None
    peaks: PeakRates | None = None

    def to_dict(self) -> dict[str, Any]:
        """The JSON object: ``law``, ``boundary``, ``stretch``, then ``limits`` and
        ``peaks`` when present."""
        out: dict[str, Any] = {"law": self.law, "boundary": self.boundary, "stretch": self.stretch}
        if self.limits is not None:
            out["limits"] = self.limits.to_dict()
        if self.peaks is not None:
            out["peaks"] = self.peaks.to_dict()
        return out
