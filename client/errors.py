"""The SDK's exceptions.

    PlannerError                 anything the SDK raises
    ├── PlanRejected             the service answered 4xx: the request is invalid, or no plan
    │                            exists for it (code, message, field, reason, status)
    ├── PlanTimeout              the plan exceeded the server's time budget (503 "timeout");
    │                            not retried -- the same request would time out again
    └── ServerUnavailable        no answer (connection refused, network timeout) or a 5xx,
                                 after the retries
"""

from __future__ import annotations

from typing import Any


class PlannerError(Exception):
    """Base of every SDK error."""


class PlanRejected(PlannerError):
    """The request was refused (HTTP 4xx).

    code: the contract's error code (``invalid_input``, ``degenerate_configuration``,
    ``reconstruction_failed``, ``planning_failed``, ``payload_too_large``, or
    ``schema_violation`` for FastAPI's validation errors); message; field; reason;
    status: the HTTP status; details: the whole error body.
    """

    def __init__(self, status: int, code: str, message: str, details: Any) -> None:
        super().__init__(f"{code}: {message}")
        self.status, self.code, self.message, self.details = status, code, message, details
        body = details if isinstance(details, dict) else {}
        self.field: str | None = body.get("field")
        self.reason: str | None = body.get("reason")


class PlanTimeout(PlannerError):
    """The server stopped planning at its time budget (HTTP 503, code ``timeout``)."""


class ServerUnavailable(PlannerError):
    """No usable answer from the server, after the retries."""
