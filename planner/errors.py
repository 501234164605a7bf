"""Domain errors of the planner.

Every error a user can provoke is one of these; each has a stable machine-readable
``code`` (the JSON contract's error codes) and a message written for a person.

    PlanningError
    ├── InvalidInput              code "invalid_input"            (bad field values)
    ├── DegenerateConfiguration   code "degenerate_configuration" (too few / collinear /
    │                                                              duplicated marks ...)
    ├── ReconstructionFailed      code "reconstruction_failed"    (no physically valid
    │                                                              scaled reconstruction)
    └── PlanningFailed            code "planning_failed" + reason ("local_minimum",
                                                                   "max_iterations",
                                                                   "infeasible_endpoint",
                                                                   "spline_violation",
                                                                   "numerical_error")
"""

from __future__ import annotations

import math
from typing import Any


class PlanningError(Exception):
    """Base class: ``code`` is the contract's error code, ``details`` extra JSON fields."""

    code: str = "planning_error"

    def __init__(self, message: str, **details: Any) -> None:
        super().__init__(message)
        self.message = message
        self.details = details

    def to_dict(self) -> dict[str, Any]:
        """The JSON error object ``{"code": ..., "message": ..., **details}``."""
        return {"code": self.code, "message": self.message, **self.details}


class InvalidInput(PlanningError):
    """A field of the request is malformed; ``field`` names it."""

    code = "invalid_input"

    def __init__(self, message: str, field: str | None = None, **details: Any) -> None:
        if field is not None:
            details["field"] = field
        super().__init__(message, **details)


class DegenerateConfiguration(PlanningError):
    """The marks do not determine the geometry (too few, duplicated, collinear...)."""

    code = "degenerate_configuration"


class ReconstructionFailed(PlanningError):
    """The two images admit no physically valid scaled Euclidean reconstruction."""

    code = "reconstruction_failed"


class PlanningFailed(PlanningError):
    """The potential field could not reach the goal; ``reason`` says why."""

    code = "planning_failed"

    def __init__(self, message: str, reason: str, **details: Any) -> None:
        super().__init__(message, reason=reason, **details)
        self.reason = reason


def finite_number(value: Any, field: str) -> float:
    """``value`` as a finite float, or :class:`InvalidInput` naming ``field``.

    Rejects booleans, non-numbers, NaN, infinities and integers too large for a float (JSON
    integers have no size limit).
    """
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InvalidInput(f"{field} must be a number, got {value!r}", field=field)
    try:
        out = float(value)
    except OverflowError:
        raise InvalidInput(f"{field} is too large a number", field=field) from None
    if not math.isfinite(out):
        raise InvalidInput(f"{field} must be finite, got {value!r}", field=field)
    return out
