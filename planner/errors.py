"""Domain errors of the planner.

Every error a user can provoke is one of these; each has a stable machine-readable
``code`` (the JSON contract's error codes) and a message written for a person.

    PlanningError
    ├── InvalidJSON               code "invalid_json"             (the document is not
    │                                                              strict JSON in UTF-8)
    ├── InvalidInput              code "invalid_input"            (bad field values)
    ├── DegenerateConfiguration   code "degenerate_configuration" (too few / collinear /
    │                                                              duplicated marks ...)
    ├── ReconstructionFailed      code "reconstruction_failed"    (no physically valid
    │                                                              scaled reconstruction)
    ├── TooExpensive              code "too_expensive"            (the request's work
    │                                                              exceeds a limit of the
    │                                                              cost model: ``limit``,
    │                                                              ``value``, ``maximum``)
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


class InvalidJSON(PlanningError):
    """The request document is not strict JSON (RFC 8259) in UTF-8: a syntax error, NaN or
    Infinity, a lone surrogate, invalid UTF-8, nesting deeper than 1024."""

    code = "invalid_json"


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


class TooExpensive(PlanningError):
    """The request asks for more work or memory than the cost model allows
    (``docs/service.md``): ``limit`` names the limit, ``value`` the request's figure and
    ``maximum`` the bound."""

    code = "too_expensive"

    def __init__(
        self, message: str, limit: str, value: float, maximum: float, **details: Any
    ) -> None:
        super().__init__(message, limit=limit, value=value, maximum=maximum, **details)
        self.limit = limit


class PlanningFailed(PlanningError):
    """The potential field could not reach the goal; ``reason`` says why."""

    code = "planning_failed"

    def __init__(self, message: str, reason: str, **details: Any) -> None:
        super().__init__(message, reason=reason, **details)
        self.reason = reason


def show(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to about ``limit`` characters, for messages (an error never echoes
    a large input back)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def show_names(names: list[str], most: int = 5) -> str:
    """A short list of names for a message: the first ``most`` (each cut) and a count."""
    shown = ", ".join(show(k, 40) for k in names[:most])
    return f"[{shown}{f', ... ({len(names)} in all)' if len(names) > most else ''}]"


def finite_number(value: Any, field: str) -> float:
    """``value`` as a finite float, or :class:`InvalidInput` naming ``field``.

    Rejects booleans, non-numbers, NaN, infinities and integers too large for a float (JSON
    integers have no size limit).
    """
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InvalidInput(f"{field} must be a number, got {show(value)}", field=field)
    try:
        out = float(value)
    except OverflowError:
        raise InvalidInput(f"{field} is too large a number", field=field) from None
    if not math.isfinite(out):
        raise InvalidInput(f"{field} must be finite, got {show(value)}", field=field)
    return out
