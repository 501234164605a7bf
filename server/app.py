"""The HTTP service: ``POST /plan``, ``GET /health`` (FastAPI).

Handlers are thin.  ``POST /plan`` reads the body (at most ``max_body_bytes``), then, in a
worker thread (planning is CPU-bound and must not block the event loop; so are parsing,
validating and encoding a large document), parses it with the planner's strict JSON reader,
validates it with the planner's one validator (``PlanRequest.from_dict``: the same document
gets the same answer from ``plan(dict)``, ``vsplan plan`` and this service), plans within
the time budget and encodes the answer.  Every error body has one shape, ``{"detail":
{"code", "message", "field", "reason", ...}}``:

| outcome | status | code |
|---|---|---|
| a plan | 200 | |
| the body is not JSON (syntax, NaN, lone surrogate, bad UTF-8) | 400 | ``invalid_json`` |
| body over ``max_body_bytes`` (declared or streamed) | 413 | ``payload_too_large`` |
| a Content-Type other than JSON | 415 | ``unsupported_media_type`` |
| invalid request, beyond a limit of the cost model, or no plan | 422 | the planner's codes |
| time budget exceeded | 503 | ``timeout`` |
| no planning slot free within the budget | 503 | ``overloaded`` (with Retry-After) |

A plan is JSON by default; a request with ``Accept: application/msgpack`` gets the same
document as MessagePack, its arrays as raw float64 bytes (``docs/api.md``).  The errors
are JSON whatever the ``Accept`` header says.  A request whose client disconnects is
cancelled (the planner stops at its next budget check).  At most ``max_concurrent_plans``
plans run at once in a worker (memory per worker is bounded by that many of the worst
accepted request, ``docs/service.md``).

Several worker processes (``vsplan serve --workers N``) serve in parallel.

The module reads top to bottom: the errors as HTTP (:func:`error_body`, the table
``PLANNING_STATUS`` of the planner's error tree, :func:`planning_error_response`), the
per-app state (:class:`Service`, ``app.state.service``), the two ASGI middlewares, the
handlers (:func:`post_plan`, :func:`health`, the exception handlers), the steps of a plan
(a slot, the plan in a worker thread, the answer or the abandonment), the encodings, the
worker's recycling, and :func:`create_app`, which only assembles them.
"""

from __future__ import annotations

import asyncio
import base64
import json
import logging
import math
import os
import signal
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable, Coroutine
from contextlib import asynccontextmanager
from dataclasses import dataclass
from typing import Any, Literal

import msgpack
import numpy as np
import orjson
from fastapi import APIRouter, FastAPI, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from vsplan.planner.cost_model import MAX_RESPONSE_BYTES, Budget, check_request_cost
from vsplan.planner.errors import (
    DegenerateConfiguration,
    InvalidInput,
    InvalidJSON,
    PlanningError,
    PlanningFailed,
    ReconstructionFailed,
    TooExpensive,
)
from vsplan.planner.pipeline import plan as run_plan
from vsplan.planner.request import PlanRequest, parse_json

from . import package_version
from .process_memory import resident_mib
from .schemas import (
    MSGPACK,
    PLAN_REQUEST_BODY,
    PLAN_RESPONSES,
    HealthModel,
    PlanResponseModel,
    openapi_document,
)
from .settings import Settings

MSGPACK_TYPES = (MSGPACK, "application/x-msgpack", "application/vnd.msgpack")
#: Set to "1" by ``vsplan serve`` for its workers: uvicorn's supervisor replaces a worker
#: that exits, so a worker above ``VSPLAN_RECYCLE_MIB`` may retire (not under plain uvicorn).
SUPERVISED_ENV = "VSPLAN_SUPERVISED"
#: Longest message an error body carries (characters); longer ones are cut.
MAX_MESSAGE_CHARS = 2000
#: Bodies up to this size are validated on the event loop (about 1 ms at most here);
#: larger ones in a worker thread.
INLINE_BODY_BYTES = 16 * 1024
#: A request that gets its planning slot with less than this fraction of its budget left
#: is answered 503 ``overloaded`` (worth retrying), not planned into a ``timeout``.
MIN_BUDGET_FRACTION = 0.1
#: Seconds past the time budget after which the handler answers 503 even if the plan's
#: thread has not stopped yet (an NLP build or solve that had started).
GRACE_S = 0.5
#: The status of a request whose client left before its answer (nobody reads it; the
#: access log records it).
CLIENT_GONE = 499

log = logging.getLogger("vsplan.server")
access_log = logging.getLogger("vsplan.access")

#: An ASGI application: ``await app(scope, receive, send)``.
ASGIApp = Callable[..., Awaitable[None]]


# -- errors as HTTP ---------------------------------------------------------------------
#: The HTTP status of each class of the planner's error tree (``planner/errors.py``): an
#: error gets the status of the most specific class listed.  A plan stopped by its budget
#: or by its client leaving (``PlanningFailed`` with a reason in ``STOPPED_REASONS``) is
#: no failure of the request: it is the service's 503 ``timeout`` instead.
PLANNING_STATUS: dict[type[PlanningError], int] = {
    PlanningError: 422,
    InvalidJSON: 400,
    InvalidInput: 422,
    DegenerateConfiguration: 422,
    ReconstructionFailed: 422,
    TooExpensive: 422,
    PlanningFailed: 422,
}
#: The reasons of a ``PlanningFailed`` raised by the plan's ``Budget``: it was stopped.
STOPPED_REASONS = ("timeout", "cancelled")


def error_body(
    code: str, message: str, field: str | None = None, reason: str | None = None, **extra: Any
) -> dict[str, Any]:
    """The one error body of the service: ``{"detail": {"code", "message", "field",
    "reason", **extra}}`` (non-finite floats as strings, the message cut to
    ``MAX_MESSAGE_CHARS``)."""
    if len(message) > MAX_MESSAGE_CHARS:
        message = message[:MAX_MESSAGE_CHARS] + "..."
    detail = {"code": code, "message": message, "field": field, "reason": reason}
    detail.update({k: v for k, v in extra.items() if k not in detail})
    return {"detail": _finite(detail)}


def error_response(
    status: int, code: str, message: str, headers: dict[str, str] | None = None, **fields: Any
) -> Response:
    """An error response with :func:`error_body`."""
    body = orjson.dumps(error_body(code, message, **fields))
    return Response(body, status_code=status, media_type="application/json", headers=headers)


def planning_status(exc: PlanningError) -> int:
    """The HTTP status of a planner error (``PLANNING_STATUS``)."""
    return next(PLANNING_STATUS[c] for c in type(exc).__mro__ if c in PLANNING_STATUS)


def planning_error_response(exc: PlanningError, timeout_s: float) -> Response:
    """A planner error as HTTP: its ``to_dict()`` (code, message, field, reason, extra
    keys) in the one error body with its ``planning_status``; a plan stopped by its budget
    or its cancellation is :func:`timeout_response`."""
    if isinstance(exc, PlanningFailed) and exc.reason in STOPPED_REASONS:
        return timeout_response(timeout_s)
    d = exc.to_dict()
    code, message = d.pop("code"), d.pop("message")
    return error_response(planning_status(exc), code, message, **d)


def timeout_response(timeout_s: float) -> Response:
    """503 ``timeout`` (reason ``timeout``): the plan outlived the time budget."""
    return error_response(
        503,
        "timeout",
        f"planning exceeded the server's time budget of {timeout_s:g} s",
        reason="timeout",
    )


def overloaded_response(message: str) -> Response:
    """503 ``overloaded`` (reason ``overloaded``, ``Retry-After: 1``): no planning slot in
    time."""
    return error_response(
        503, "overloaded", message, reason="overloaded", headers={"retry-after": "1"}
    )


def unsupported_media_response(content_type: str) -> Response:
    """415 ``unsupported_media_type``: the body is declared as something other than JSON."""
    return error_response(
        415,
        "unsupported_media_type",
        f"the request body must be JSON (Content-Type: application/json), not "
        f"{content_type[:100]!r}",
    )


def defect_response(what: str, exc: BaseException) -> Response:
    """A defect, never an expected outcome: its traceback in the log, and a 500
    ``internal_error`` in the one shape that names only the exception's type."""
    log.error("%s failed unexpectedly", what, exc_info=exc)
    return error_response(
        500,
        "internal_error",
        f"{what} failed unexpectedly ({type(exc).__name__}); please report this request",
    )


# -- the per-app state ------------------------------------------------------------------
@dataclass(frozen=True)
class Service:
    """What the handlers of one app share (``app.state.service``): its settings, the
    planning slots of this worker (at most ``max_concurrent_plans`` plans at once; a
    semaphore binds to the event loop that first waits on it), and whether a worker above
    ``recycle_mib`` after a plan asks to be replaced (only where a supervisor starts the
    next one: ``vsplan serve``)."""

    settings: Settings
    slots: asyncio.Semaphore
    recycle: bool

    @classmethod
    def of(cls, settings: Settings) -> Service:
        """The state of a new app for ``settings``, in this process's environment."""
        return cls(
            settings,
            asyncio.Semaphore(settings.max_concurrent_plans),
            os.environ.get(SUPERVISED_ENV) == "1",
        )


def service_of(http: Request) -> Service:
    """The :class:`Service` of the app that received ``http``."""
    service: Service = http.app.state.service
    return service


@dataclass(frozen=True)
class Encoding:
    """How a plan is written: MessagePack with raw array bytes, or JSON with its arrays as
    ``lists`` (the contract) or ``base64`` EncodedArrays."""

    msgpack: bool
    arrays: str


# -- middlewares ------------------------------------------------------------------------
class BodyLimit:
    """ASGI middleware: 413 for a request body larger than ``limit`` bytes, declared in
    Content-Length or counted while it streams in (chunked or not).  The body is read here,
    before the app runs, and replayed to it; after it, the app receives the connection's
    own messages (the disconnect)."""

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app, self.limit = app, limit

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = dict(scope.get("headers") or []).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            await self._reject(send)
            return
        chunks, seen = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return
            chunk = message.get("body", b"")
            seen += len(chunk)
            if seen > self.limit:
                await self._reject(send)
                return
            chunks.append(chunk)
            if not message.get("more_body", False):
                break
        replay: list[dict] = [
            {"type": "http.request", "body": b"".join(chunks), "more_body": False}
        ]

        async def replayed_receive() -> dict:
            return replay.pop() if replay else await receive()

        await self.app(scope, replayed_receive, send)

    async def _reject(self, send) -> None:
        body = orjson.dumps(
            error_body("payload_too_large", f"the request body exceeds {self.limit} bytes")
        )
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


class AccessLog:
    """ASGI middleware: one JSON line per request on the ``vsplan.access`` logger --
    method, path, status, duration_ms and the planner's planning_ms (from the response's
    ``x-planning-ms`` header).  Pure ASGI, so large plan bodies are not re-streamed."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        # status stays null when no response was sent (the client left, or the connection
        # was closed for a read timeout)
        seen: dict[str, Any] = {"status": None, "planning_ms": None}

        async def watching_send(message: dict) -> None:
            if message["type"] == "http.response.start":
                seen["status"] = message["status"]
                headers = dict(message.get("headers") or [])
                seen["planning_ms"] = _float_or_none(headers.get(b"x-planning-ms"))
            await send(message)

        try:
            await self.app(scope, receive, watching_send)
        finally:
            if access_log.isEnabledFor(logging.INFO):
                access_log.info(
                    json.dumps(
                        {
                            "method": scope.get("method"),
                            "path": scope.get("path"),
                            "status": seen["status"],
                            "duration_ms": round((time.perf_counter() - t0) * 1e3, 3),
                            "planning_ms": seen["planning_ms"],
                        }
                    )
                )


# -- the handlers -----------------------------------------------------------------------
# FastAPI takes a route handler's docstring, up to its first form feed, as the operation's
# description in the OpenAPI document: the handlers' docstrings open with one, so that the
# document has no description and the text stays the code's.
routes = APIRouter()


@asynccontextmanager
async def lifespan(app: FastAPI) -> AsyncIterator[None]:
    """Each worker process's start: its logging, its settings in the log.  (The planner's
    compiled code was loaded when this module imported the planner: no plan pays for it.)"""
    settings = app.state.service.settings
    configure_logging(settings.log_level)  # in each worker process
    log.info(
        "vsplan %s serving with settings %s",
        package_version(),
        json.dumps(settings.__dict__, sort_keys=True),
    )
    yield


@routes.get("/health", response_model=HealthModel, summary="Liveness and version")
async def health() -> dict[str, str]:
    """
    \f
    Returns 200 ``{"status": "ok", "version"}``; raises nothing."""
    return {"status": "ok", "version": package_version()}


@routes.post(
    "/plan",
    response_model=PlanResponseModel,
    summary="Plan image trajectories",
    responses=PLAN_RESPONSES,
    openapi_extra=PLAN_REQUEST_BODY,
)
async def post_plan(
    http: Request,
    arrays: Literal["lists", "base64"] = Query(
        "lists",
        description="encoding of the plan's numeric arrays in a JSON response: "
        "nested lists (the contract) or base64 EncodedArrays -- "
        "the same float64 values, ~2.5x smaller and ~10x cheaper "
        "to parse; ignored when the Accept header asks for "
        "MessagePack (raw bytes)",
    ),
) -> Response:
    """
    \f
    Validate (the planner's one validator), plan (in a worker thread, in a planning slot,
    within the time budget), encode; or map the error to HTTP.

    Returns 200 with the plan: JSON (its arrays as ``arrays`` says), or MessagePack when
    the ``Accept`` header prefers it; headers ``x-planning-ms`` and ``vary: accept``.
    Returns in the one error body (JSON whatever the ``Accept``): 415
    ``unsupported_media_type`` for a Content-Type other than JSON; what the validator
    refuses, before any wait for a slot (400 ``invalid_json``; 422 with the planner's code:
    ``invalid_input``, ``too_expensive``, ...); 422 with the planner's code when no plan
    exists; 503 ``overloaded`` (``Retry-After: 1``) when no slot frees in time; 503
    ``timeout`` past the budget (at the latest ``GRACE_S`` after it); 500
    ``internal_error`` for a defect.  Returns an empty 499 to a client that left (its plan
    is cancelled).  413 is ``BodyLimit``'s, before this handler.  Raises only its own
    cancellation (a server shutdown), after cancelling the plan."""
    service = service_of(http)
    t0 = time.perf_counter()
    content_type = http.headers.get("content-type")
    if not _json_media(content_type):
        return unsupported_media_response(content_type or "")
    body = await http.body()
    # decided before queueing for a planning slot: what is not JSON, invalid or beyond
    # a static limit is answered at once
    try:
        request = await _validate(body)
    except PlanningError as exc:
        return planning_error_response(exc, service.settings.timeout_s)
    except Exception as exc:  # a defect of the validator: the one shape, logged
        return defect_response("the validator", exc)
    encoding = Encoding(wants_msgpack(http.headers.get("accept", "")), arrays)
    return await _plan_watching_the_client(service, http, request, encoding, t0)


async def query_violation(request: Request, exc: RequestValidationError) -> Response:
    """Returns 422 ``invalid_input`` naming the query parameter at fault (FastAPI validates
    only the query string; the body is the planner's)."""
    errors = exc.errors()
    first = errors[0] if errors else {}
    loc = [str(x) for x in first.get("loc", ())]
    name = ".".join(loc[1:]) or None
    return error_response(
        422, "invalid_input", f"{name or 'request'}: {first.get('msg', 'invalid')}", field=name
    )


async def http_error(request: Request, exc: StarletteHTTPException) -> Response:
    """Returns Starlette's HTTP error (404 ``not_found``, 405 ``method_not_allowed`` with
    its ``Allow`` header, else ``http_error``) in the one error body."""
    codes = {404: "not_found", 405: "method_not_allowed"}
    return error_response(
        exc.status_code,
        codes.get(exc.status_code, "http_error"),
        str(exc.detail),
        headers=getattr(exc, "headers", None),
    )


async def unexpected_error(request: Request, exc: Exception) -> Response:
    """Returns 500 ``internal_error`` for a defect anywhere else, its traceback logged."""
    return defect_response("the service", exc)


#: Every exception that leaves a handler, as HTTP in the one error body.
EXCEPTION_HANDLERS: dict[
    int | type[Exception], Callable[[Request, Any], Coroutine[Any, Any, Response]]
] = {
    RequestValidationError: query_violation,
    StarletteHTTPException: http_error,
    Exception: unexpected_error,
}


# -- the steps of a plan ----------------------------------------------------------------
def _validated(body: bytes) -> PlanRequest:
    """Parse and validate a body, and apply the limits of the cost model that need no
    planning (the planner's one validator; raises its errors)."""
    request = PlanRequest.from_dict(parse_json(body))
    check_request_cost(request)
    return request


async def _validate(body: bytes) -> PlanRequest:
    """:func:`_validated`, off the event loop for a large body (:func:`read_body_with`)."""
    return await read_body_with(_validated, body)


async def read_body_with(work: Callable[[bytes], Any], body: bytes) -> Any:
    """``work(body)``: inline for a body of at most ``INLINE_BODY_BYTES``, else in a worker
    thread, so that parsing a large document does not stall the event loop."""
    if len(body) <= INLINE_BODY_BYTES:
        return work(body)
    return await run_in_threadpool(work, body)


async def _plan_watching_the_client(
    service: Service, http: Request, request: PlanRequest, encoding: Encoding, t0: float
) -> Response:
    """The answer to a valid request (:func:`_plan_in_slot`), its plan cancelled if its
    client leaves (the client may leave anytime) or the handler is cancelled."""
    watcher = asyncio.ensure_future(_disconnected(http))
    cancel = threading.Event()
    try:
        return await _plan_in_slot(service, request, encoding, watcher, cancel, t0)
    except asyncio.CancelledError:
        cancel.set()  # the handler itself was cancelled (server shutdown): so is the plan
        raise
    finally:
        watcher.cancel()


async def _plan_in_slot(
    service: Service,
    request: PlanRequest,
    encoding: Encoding,
    watcher: asyncio.Future,
    cancel: threading.Event,
    t0: float,
) -> Response:
    """Plan in a planning slot, in a worker thread, within what is left of the budget:
    the plan, or its error as HTTP; 503 or 499 without a slot (:func:`_slot_budget`) or
    when the plan is abandoned (:func:`_abandon`)."""
    budget = await _slot_budget(service, watcher, cancel, t0)
    if isinstance(budget, Response):
        return budget
    work = asyncio.ensure_future(run_in_threadpool(_plan_document, request, budget, encoding))
    # the slot is the thread's until the thread ends, not the response's
    work.add_done_callback(lambda _: service.slots.release())
    if service.recycle:
        work.add_done_callback(lambda _: _recycle_if_large(service.settings.recycle_mib))
    if not watcher.done():
        await asyncio.wait(
            {work, watcher},
            timeout=budget.remaining() + GRACE_S,
            return_when=asyncio.FIRST_COMPLETED,
        )
    if not work.done():
        return _abandon(work, cancel, watcher.done(), service.settings.timeout_s)
    return _answer(work, service.settings.timeout_s)


async def _slot_budget(
    service: Service, watcher: asyncio.Future, cancel: threading.Event, t0: float
) -> Budget | Response:
    """Wait for a planning slot within the time budget (counted from ``t0``).  Returns the
    plan's ``Budget`` (what is left, cancelled by ``cancel``) with the slot held; or, with
    no slot held, 499 if the client left while queued, 503 ``overloaded`` if no slot freed
    within the budget or one did with less than ``MIN_BUDGET_FRACTION`` of it left."""
    timeout_s = service.settings.timeout_s
    acquire = asyncio.ensure_future(service.slots.acquire())
    await asyncio.wait({acquire, watcher}, timeout=timeout_s, return_when=asyncio.FIRST_COMPLETED)
    if not acquire.done() or acquire.cancelled():
        acquire.cancel()
        if watcher.done():
            return Response(status_code=CLIENT_GONE)  # the client left while queued
        return overloaded_response(
            f"no planning slot became free within the time budget of {timeout_s:g} s"
        )
    left = timeout_s - (time.perf_counter() - t0)
    if left < MIN_BUDGET_FRACTION * timeout_s:  # queued nearly all its budget
        service.slots.release()
        return overloaded_response(
            f"a planning slot became free only {left:.2g} s before the "
            f"time budget of {timeout_s:g} s ran out"
        )
    return Budget(left, cancel)


def _plan_document(
    request: PlanRequest, budget: Budget, encoding: Encoding
) -> tuple[bytes, str, float]:
    """In a worker thread: plan and encode.  Returns (payload, media type, planning_ms);
    raises the planner's errors."""
    budget.check("before planning")
    result = run_plan(request, budget=budget)
    budget.check("before encoding the plan")
    document = result.to_dict(arrays=True)
    if encoding.msgpack:
        # raw float64 bytes: ~10x cheaper to write and to read than base64 in JSON
        payload, media = msgpack.packb(_binary_arrays(document)), MSGPACK
    else:
        if encoding.arrays == "base64":
            document = _base64_arrays(document)
        # orjson: ~20x faster than json.dumps on the ~10^5 floats of a plan (full precision)
        payload = orjson.dumps(document, option=orjson.OPT_SERIALIZE_NUMPY)
        media = "application/json"
    if len(payload) > MAX_RESPONSE_BYTES:  # the cost model makes this impossible
        raise RuntimeError(f"a response of {len(payload)} bytes broke the response cap")
    return payload, media, result.diagnostics.planning_ms


def _answer(work: asyncio.Future, timeout_s: float) -> Response:
    """The response of a finished plan: 200 with its payload, ``x-planning-ms`` and ``vary:
    accept``; its planner error as HTTP; or 500 for a defect of the planner."""
    try:
        payload, media, planning_ms = work.result()
    except PlanningError as exc:
        return planning_error_response(exc, timeout_s)
    except Exception as exc:  # a defect of the planner: say so, in the one shape
        return defect_response("the planner", exc)
    return Response(
        payload,
        media_type=media,
        headers={"x-planning-ms": f"{planning_ms:.3f}", "vary": "accept"},
    )


def _abandon(
    work: asyncio.Future, cancel: threading.Event, client_gone: bool, timeout_s: float
) -> Response:
    """Give up on a plan still running: cancel it (the planner stops at its next budget
    check; :func:`_consume` logs how it ended) and answer 499 if its client left, else 503
    ``timeout``."""
    cancel.set()
    started = time.perf_counter()
    work.add_done_callback(lambda task: _consume(task, started, client_gone))
    if client_gone:
        return Response(status_code=CLIENT_GONE)  # nobody is listening
    return timeout_response(timeout_s)


async def _disconnected(http: Request) -> None:
    """Returns when the client has gone (the body has been read: the next ASGI message is
    the disconnect)."""
    while True:
        message = await http.receive()
        if message["type"] == "http.disconnect":
            return


def _consume(task: asyncio.Future, abandoned_at: float, client_gone: bool) -> None:
    """Log how an abandoned plan ended (and retrieve its outcome, so that asyncio does not
    log it): stopped by its cancellation, or finished anyway (an uninterruptible NLP call
    outlived the budget)."""
    why = "its client disconnected" if client_gone else "it outlived the time budget"
    late = time.perf_counter() - abandoned_at
    exc = None if task.cancelled() else task.exception()
    if isinstance(exc, PlanningFailed) and exc.reason in STOPPED_REASONS:
        log.warning(
            "an abandoned plan (%s) stopped: %s, %.3f s after it was abandoned",
            why,
            exc.reason,
            late,
        )
    elif exc is None or isinstance(exc, PlanningError):
        log.warning("an abandoned plan (%s) ended %.3f s after it was abandoned", why, late)
    else:
        log.error("an abandoned plan failed: %r", exc)


# -- the encodings ----------------------------------------------------------------------
def _json_media(content_type: str | None) -> bool:
    """Whether a Content-Type is JSON (``application/json``, ``*/*+json``) or absent."""
    if not content_type:
        return True
    media = content_type.split(";")[0].strip().lower()
    return media == "application/json" or (
        media.startswith("application/") and media.endswith("+json")
    )


def wants_msgpack(accept: str) -> bool:
    """Whether an ``Accept`` header prefers MessagePack (``application/msgpack``, or its
    aliases ``application/x-msgpack``, ``application/vnd.msgpack``) to JSON: its quality
    is > 0 and not below that of ``application/json`` (when given).  Media types are
    case-insensitive; ``*/*`` or no header means JSON, the contract."""
    q_msgpack, q_json = 0.0, 0.0
    for item in accept.split(","):
        media, *params = (part.strip() for part in item.split(";"))
        q = 1.0
        for param in params:
            key, _, value = param.partition("=")
            if key.strip().lower() == "q":
                try:
                    q = float(value)
                except ValueError:
                    q = 0.0
        media = media.lower()
        if media in MSGPACK_TYPES:
            q_msgpack = max(q_msgpack, q)
        elif media == "application/json":
            q_json = max(q_json, q)
    return q_msgpack > 0.0 and q_msgpack >= q_json


def _encoded_arrays(value: Any, data: Callable[[np.ndarray], Any]) -> Any:
    """``value`` with every numpy array replaced by an EncodedArray ``{"dtype": "<f8",
    "shape", "data": data(a)}`` of its C-order little-endian float64 form ``a`` (any
    numeric array is cast), and numpy scalars by Python numbers."""
    if isinstance(value, np.ndarray):
        a = np.require(value, dtype="<f8", requirements="C")
        return {"dtype": "<f8", "shape": list(a.shape), "data": data(a)}
    if isinstance(value, dict):
        return {k: _encoded_arrays(v, data) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_encoded_arrays(v, data) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _base64_arrays(value: Any) -> Any:
    """EncodedArrays for JSON (``?arrays=base64``): ``data`` is base64 text."""
    return _encoded_arrays(value, lambda a: base64.b64encode(a.data).decode("ascii"))


def _binary_arrays(value: Any) -> Any:
    """EncodedArrays for MessagePack: ``data`` is the array's memory, packed as a bin."""
    return _encoded_arrays(value, lambda a: a.data)


def _finite(value: Any) -> Any:
    """``value`` with every non-finite float replaced by its string form."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


def _float_or_none(v: Any) -> float | None:
    try:
        return float(v.decode() if isinstance(v, bytes) else v)
    except (TypeError, ValueError):
        return None


# -- the worker's memory ----------------------------------------------------------------
#: When this worker last asked to be replaced (time.monotonic()), and how long it waits
#: before asking again (the supervisor gives up a replacement whose new worker is not
#: ready within uvicorn's health-check timeout).
_RECYCLE_ASKED = [-math.inf]
RECYCLE_RETRY_S = 60.0


def _recycle_if_large(limit_mib: float) -> None:
    """After a plan: if this worker's resident memory exceeds ``limit_mib``, ask
    ``vsplan serve``'s supervisor (uvicorn's) to replace its workers: SIGHUP makes it start
    each new worker and wait until it serves before it retires the old one gracefully (its
    requests in flight are answered), so that the service never stops accepting.  Native
    libraries (the NLP solvers' builds) leave the heap fragmented; this bounds what a
    long-lived worker accumulates."""
    rss = resident_mib()
    if rss is None or rss <= limit_mib:
        return
    now = time.monotonic()
    if now - _RECYCLE_ASKED[0] < RECYCLE_RETRY_S:
        return
    _RECYCLE_ASKED[0] = now
    log.warning(
        "worker %d holds %.0f MiB (VSPLAN_RECYCLE_MIB %g): asking for fresh workers "
        "(each starts before the one it replaces retires)",
        os.getpid(),
        rss,
        limit_mib,
    )
    os.kill(os.getppid(), signal.SIGHUP)


# -- the application --------------------------------------------------------------------
def configure_logging(level: str) -> None:
    """One JSON line per request on stderr (``vsplan.access``), plain service logs: the
    ``vsplan`` loggers at ``level`` (a no-op for the root logger if it has handlers)."""
    logging.basicConfig(format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("vsplan").setLevel(level.upper())


def create_app(settings: Settings | None = None) -> ASGIApp:
    """The service as an ASGI application for ``settings`` (default: from the environment):
    the FastAPI app inside the access-log and body-limit middlewares."""
    settings = Settings.from_env() if settings is None else settings
    from .viewer import mount

    app = FastAPI(
        redirect_slashes=False,  # /plan/ is 404 in the one error shape, not a 307
        docs_url=None,  # /docs and /redoc on the package's own assets (server/viewer.py)
        redoc_url=None,
        title="vsplan",
        version=package_version(),
        description="Image-space path planning for visual servoing: camera paths that keep "
        "every mark in view and avoid self-occlusions, with C2 image "
        "trajectories to track (docs/api.md).",
        lifespan=lifespan,
        exception_handlers=EXCEPTION_HANDLERS,
    )
    app.state.service = Service.of(settings)
    app.include_router(routes)
    mount(app)
    app.openapi = lambda: openapi_document(app)  # type: ignore[method-assign]
    return AccessLog(BodyLimit(app, settings.max_body_bytes))


def __getattr__(name: str) -> Any:
    """``app``: the application configured from the environment, built on first use (so
    that importing this module builds nothing; ``uvicorn vsplan.server.app:app`` works)."""
    if name == "app":
        globals()["app"] = built = create_app()
        return built
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
