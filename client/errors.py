"""The SDK's exceptions.

Whatever the network or the server does, ``plan``, ``plan_request``, ``plan_json`` and
``health`` raise nothing but these (a mistake of the caller -- a NaN pixel, a malformed
argument -- is a ``ValueError`` or ``TypeError`` raised before anything is sent).

    PlannerError                 anything the SDK raises about an exchange
    ├── PlanRejected             the service answered 4xx: the request is invalid, or no plan
    │                            exists for it (code, message, field, reason, status, details)
    ├── PlanTimeout              the plan exceeded the server's time budget (503 "timeout");
    │                            not retried -- the same request would time out again
    └── ServerUnavailable        no usable answer: connection refused, 502 / 503 / 504 (after
        │                        the retries when the server asked for one), or any other
        │                        status the contract does not define (status, code,
        │                        retry_after)
        ├── ResponseLost         the request was sent but its answer never came (read
        │                        timeout, connection dropped or reset mid-exchange): the
        │                        plan may be running on the server; never retried
        └── MalformedResponse    an answer that is not a valid document: a 200 whose plan
                                 breaks the contract (wrong shapes, reversed times, NaN), a
                                 body that is neither JSON nor MessagePack, a health answer
                                 that is not a JSON object; never retried
"""

from __future__ import annotations

from typing import Any


class PlannerError(Exception):
    """Base of every SDK error."""


def _text(value: Any) -> str | None:
    return value if isinstance(value, str) else None


class PlanRejected(PlannerError):
    """The request was refused (HTTP 4xx).

    code: the contract's error code (``invalid_json``, ``payload_too_large``,
    ``unsupported_media_type``, ``invalid_input``, ``degenerate_configuration``,
    ``reconstruction_failed``, ``planning_failed``, ``too_expensive``; ``schema_violation``
    for a FastAPI-style list of validation errors; ``error`` when the body names no code);
    message; field: the JSON path of the offending field, or None; reason: why planning
    failed (``planning_failed``), or None; status: the HTTP status; details: the error
    object (``detail``) as the server sent it -- for ``too_expensive`` it holds ``limit``,
    ``value`` and ``maximum``.
    """

    def __init__(
        self,
        status: int,
        code: str,
        message: str,
        details: Any,
        *,
        field: str | None = None,
        reason: str | None = None,
    ) -> None:
        super().__init__(f"{code}: {message}")
        self.status, self.code, self.message, self.details = status, code, message, details
        body = details if isinstance(details, dict) else {}
        self.field: str | None = field if field is not None else _text(body.get("field"))
        self.reason: str | None = reason if reason is not None else _text(body.get("reason"))


class PlanTimeout(PlannerError):
    """The server stopped planning at its time budget (HTTP 503, code ``timeout``).

    status: the HTTP status; details: the error object as the server sent it."""

    def __init__(self, message: str, *, status: int = 503, details: Any = None) -> None:
        super().__init__(message)
        self.message, self.status, self.details = message, status, details


class ServerUnavailable(PlannerError):
    """No usable answer from the server (after the retries, when the policy allows them).

    status: the HTTP status of the last answer, or None when there was none; code: the
    ``detail.code`` of that answer (e.g. ``overloaded``), or None; retry_after: the seconds
    of its ``Retry-After`` header, or None."""

    def __init__(
        self,
        message: str,
        *,
        status: int | None = None,
        code: str | None = None,
        retry_after: float | None = None,
    ) -> None:
        super().__init__(message)
        self.message, self.status, self.code, self.retry_after = (
            message,
            status,
            code,
            retry_after,
        )


class ResponseLost(ServerUnavailable):
    """The request went out but no answer came back (read timeout, connection dropped or
    reset after sending, a broken answer stream).  The server may still be planning it, so
    the SDK does not send it again; retry yourself if that is acceptable."""


class MalformedResponse(ServerUnavailable):
    """The server answered, but not with a document of the contract: a 200 whose plan has
    missing keys, wrong shapes, non-finite numbers or times that do not increase; a body that
    cannot be decoded; a health answer that is not a JSON object."""
