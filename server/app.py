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
from collections.abc import Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Any, Literal

import msgpack
import numpy as np
import orjson
from fastapi import FastAPI, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from vsplan.planner.cost_model import MAX_RESPONSE_BYTES, Budget, check_request_cost
from vsplan.planner.errors import InvalidJSON, PlanningError, PlanningFailed
from vsplan.planner.pipeline import plan as run_plan
from vsplan.planner.request import PlanRequest, parse_json

from . import package_version
from .process_memory import resident_mib
from .schemas import ErrorModel, HealthModel, PlanRequestModel, PlanResponseModel
from .settings import Settings

MSGPACK = "application/msgpack"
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

log = logging.getLogger("vsplan.server")
access_log = logging.getLogger("vsplan.access")

#: An ASGI application: ``await app(scope, receive, send)``.
ASGIApp = Callable[..., Awaitable[None]]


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


def _defect(what: str, exc: BaseException) -> Response:
    """A defect, never an expected outcome: its traceback in the log, and a 500
    ``internal_error`` in the one shape that names only the exception's type."""
    log.error("%s failed unexpectedly", what, exc_info=exc)
    return error_response(
        500,
        "internal_error",
        f"{what} failed unexpectedly ({type(exc).__name__}); please report this request",
    )


def _planning_error(exc: PlanningError, timeout_s: float) -> Response:
    d = exc.to_dict()
    code, message = d.pop("code"), d.pop("message")
    if isinstance(exc, InvalidJSON):
        return error_response(400, code, message, **d)
    if isinstance(exc, PlanningFailed) and exc.reason in ("timeout", "cancelled"):
        return error_response(
            503,
            "timeout",
            f"planning exceeded the server's time budget of {timeout_s:g} s",
            reason="timeout",
        )
    return error_response(422, code, message, **d)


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


def _json_media(content_type: str | None) -> bool:
    """Whether a Content-Type is JSON (``application/json``, ``*/*+json``) or absent."""
    if not content_type:
        return True
    media = content_type.split(";")[0].strip().lower()
    return media == "application/json" or (
        media.startswith("application/") and media.endswith("+json")
    )


def _validated(body: bytes) -> PlanRequest:
    """Parse and validate a body, and apply the limits of the cost model that need no
    planning (the planner's one validator; raises its errors)."""
    request = PlanRequest.from_dict(parse_json(body))
    check_request_cost(request)
    return request


def _plan_document(
    request: PlanRequest, budget: Budget, msgpack_wanted: bool, arrays: str
) -> tuple[bytes, str, float]:
    """In a worker thread: plan and encode.  Returns (payload, media type, planning_ms);
    raises the planner's errors."""
    budget.check("before planning")
    result = run_plan(request, budget=budget)
    budget.check("before encoding the plan")
    document = result.to_dict(arrays=True)
    if msgpack_wanted:
        # raw float64 bytes: ~10x cheaper to write and to read than base64 in JSON
        payload, media = msgpack.packb(_binary_arrays(document)), MSGPACK
    else:
        if arrays == "base64":
            document = _base64_arrays(document)
        # orjson: ~20x faster than json.dumps on the ~10^5 floats of a plan (full precision)
        payload = orjson.dumps(document, option=orjson.OPT_SERIALIZE_NUMPY)
        media = "application/json"
    if len(payload) > MAX_RESPONSE_BYTES:  # the cost model makes this impossible
        raise RuntimeError(f"a response of {len(payload)} bytes broke the response cap")
    return payload, media, result.diagnostics.planning_ms


def create_app(settings: Settings | None = None) -> ASGIApp:
    """The service as an ASGI application for ``settings`` (default: from the environment):
    the FastAPI app inside the access-log and body-limit middlewares."""
    settings = Settings.from_env() if settings is None else settings
    # the planning slots of this worker (a semaphore binds to the loop that first waits on it)
    slot = asyncio.Semaphore(settings.max_concurrent_plans)
    # a worker replaces itself only where a supervisor starts the next one (vsplan serve)
    recycle = os.environ.get(SUPERVISED_ENV) == "1"

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        configure_logging(settings.log_level)  # in each worker process
        log.info(
            "vsplan %s serving with settings %s",
            package_version(),
            json.dumps(settings.__dict__, sort_keys=True),
        )
        from vsplan.planner.timing_law import warm_up

        await run_in_threadpool(warm_up)  # the first plan does not pay the solver's import
        yield

    app = FastAPI(
        redirect_slashes=False,  # /plan/ is 404 in the one error shape, not a 307
        title="vsplan",
        version=package_version(),
        description="Image-space path planning for visual servoing: camera paths that keep "
        "every mark in view and avoid self-occlusions, with C2 image "
        "trajectories to track (docs/api.md).",
        lifespan=lifespan,
    )
    app.state.settings = settings

    @app.exception_handler(RequestValidationError)
    async def query_violation(request, exc: RequestValidationError) -> Response:
        # only the query string is validated by FastAPI (the body is the planner's)
        errors = exc.errors()
        first = errors[0] if errors else {}
        loc = [str(x) for x in first.get("loc", ())]
        name = ".".join(loc[1:]) or None
        return error_response(
            422, "invalid_input", f"{name or 'request'}: {first.get('msg', 'invalid')}", field=name
        )

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request, exc: StarletteHTTPException) -> Response:
        codes = {404: "not_found", 405: "method_not_allowed"}
        return error_response(
            exc.status_code,
            codes.get(exc.status_code, "http_error"),
            str(exc.detail),
            headers=getattr(exc, "headers", None),
        )

    @app.exception_handler(Exception)
    async def defect(request, exc: Exception) -> Response:
        # a defect, never an expected outcome: the one error shape, and the traceback logged
        return _defect("the service", exc)

    @app.get("/health", response_model=HealthModel, summary="Liveness and version")
    async def health() -> dict[str, str]:
        return {"status": "ok", "version": package_version()}

    errors_doc: dict[int | str, dict[str, Any]] = {
        400: {"model": ErrorModel, "description": "the body is not JSON (invalid_json)"},
        413: {"model": ErrorModel, "description": "request body too large"},
        415: {"model": ErrorModel, "description": "Content-Type is not application/json"},
        422: {
            "model": ErrorModel,
            "description": "invalid request, too expensive, or no plan (docs/api.md)",
        },
        503: {
            "model": ErrorModel,
            "description": "time budget exceeded (timeout), or no planning slot (overloaded)",
        },
    }

    @app.post(
        "/plan",
        response_model=PlanResponseModel,
        summary="Plan image trajectories",
        responses={
            **errors_doc,
            200: {
                "content": {
                    MSGPACK: {
                        "schema": {
                            "type": "string",
                            "format": "binary",
                            "description": (
                                "with Accept: application/msgpack -- the same document as "
                                "MessagePack, each numeric array {dtype: '<f8', shape, "
                                "data: raw C-order bytes (bin)} (docs/api.md)"
                            ),
                        }
                    }
                }
            },
        },
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {
                    "application/json": {
                        "schema": {"$ref": "#/components/schemas/PlanRequestModel"}
                    }
                },
            }
        },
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
        t0 = time.perf_counter()
        if not _json_media(http.headers.get("content-type")):
            return error_response(
                415,
                "unsupported_media_type",
                f"the request body must be JSON (Content-Type: "
                f"application/json), not "
                f"{http.headers.get('content-type', '')[:100]!r}",
            )
        body = await http.body()
        # decided before queueing for a planning slot: what is not JSON, invalid or beyond
        # a static limit is answered at once (large bodies are parsed off the event loop)
        try:
            if len(body) <= INLINE_BODY_BYTES:
                request = _validated(body)
            else:
                request = await run_in_threadpool(_validated, body)
        except PlanningError as exc:
            return _planning_error(exc, settings.timeout_s)
        except Exception as exc:  # a defect of the validator: the one shape, logged
            return _defect("the validator", exc)
        watcher = asyncio.ensure_future(_disconnected(http))  # the client may leave anytime
        cancel = threading.Event()
        try:
            return await _plan_in_slot(
                request,
                slot,
                watcher,
                cancel,
                t0,
                wants_msgpack(http.headers.get("accept", "")),
                arrays,
            )
        except asyncio.CancelledError:
            cancel.set()  # the handler itself was cancelled (server shutdown): so is the plan
            raise
        finally:
            watcher.cancel()

    async def _plan_in_slot(
        request: PlanRequest,
        slot: asyncio.Semaphore,
        watcher: asyncio.Future,
        cancel: threading.Event,
        t0: float,
        msgpack_wanted: bool,
        arrays: str,
    ) -> Response:
        acquire = asyncio.ensure_future(slot.acquire())
        await asyncio.wait(
            {acquire, watcher}, timeout=settings.timeout_s, return_when=asyncio.FIRST_COMPLETED
        )
        if not acquire.done() or acquire.cancelled():
            acquire.cancel()
            if watcher.done():
                return Response(status_code=499)  # the client left while queued
            return error_response(
                503,
                "overloaded",
                f"no planning slot became free within the time budget of {settings.timeout_s:g} s",
                reason="overloaded",
                headers={"retry-after": "1"},
            )
        left = settings.timeout_s - (time.perf_counter() - t0)
        if left < MIN_BUDGET_FRACTION * settings.timeout_s:  # queued nearly all its budget
            slot.release()
            return error_response(
                503,
                "overloaded",
                f"a planning slot became free only {left:.2g} s before the "
                f"time budget of {settings.timeout_s:g} s ran out",
                reason="overloaded",
                headers={"retry-after": "1"},
            )
        budget = Budget(left, cancel)
        work = asyncio.ensure_future(
            run_in_threadpool(_plan_document, request, budget, msgpack_wanted, arrays)
        )
        # the slot is the thread's until the thread ends, not the response's
        work.add_done_callback(lambda _: slot.release())
        if recycle:
            work.add_done_callback(lambda _: _recycle_if_large(settings.recycle_mib))
        if not watcher.done():
            await asyncio.wait(
                {work, watcher},
                timeout=budget.remaining() + GRACE_S,
                return_when=asyncio.FIRST_COMPLETED,
            )
        if not work.done():
            cancel.set()  # the planner stops at its next budget check
            started = time.perf_counter()
            gone = watcher.done()
            work.add_done_callback(lambda task: _consume(task, started, gone))
            if gone:
                return Response(status_code=499)  # nobody is listening
            return error_response(
                503,
                "timeout",
                f"planning exceeded the server's time budget of {settings.timeout_s:g} s",
                reason="timeout",
            )
        try:
            payload, media, planning_ms = work.result()
        except PlanningError as exc:
            return _planning_error(exc, settings.timeout_s)
        except Exception as exc:  # a defect of the planner: say so, in the one shape
            return _defect("the planner", exc)
        return Response(
            payload,
            media_type=media,
            headers={"x-planning-ms": f"{planning_ms:.3f}", "vary": "accept"},
        )

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            doc = get_openapi(
                title=app.title, version=app.version, description=app.description, routes=app.routes
            )
            schemas = doc.setdefault("components", {}).setdefault("schemas", {})
            req = PlanRequestModel.model_json_schema(ref_template="#/components/schemas/{model}")
            schemas.update(req.pop("$defs", {}))
            schemas["PlanRequestModel"] = req
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return AccessLog(BodyLimit(app, settings.max_body_bytes))


async def _disconnected(http: Request) -> None:
    """Returns when the client has gone (the body has been read: the next ASGI message is
    the disconnect)."""
    while True:
        message = await http.receive()
        if message["type"] == "http.disconnect":
            return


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


def _consume(task: asyncio.Future, abandoned_at: float, client_gone: bool) -> None:
    """Log how an abandoned plan ended (and retrieve its outcome, so that asyncio does not
    log it): stopped by its cancellation, or finished anyway (an uninterruptible NLP call
    outlived the budget)."""
    why = "its client disconnected" if client_gone else "it outlived the time budget"
    late = time.perf_counter() - abandoned_at
    exc = None if task.cancelled() else task.exception()
    if isinstance(exc, PlanningFailed) and exc.reason in ("cancelled", "timeout"):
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


def configure_logging(level: str) -> None:
    """One JSON line per request on stderr (``vsplan.access``), plain service logs: the
    ``vsplan`` loggers at ``level`` (a no-op for the root logger if it has handlers)."""
    logging.basicConfig(format="%(asctime)s %(name)s %(message)s")
    logging.getLogger("vsplan").setLevel(level.upper())


def __getattr__(name: str) -> Any:
    """``app``: the application configured from the environment, built on first use (so
    that importing this module builds nothing; ``uvicorn vsplan.server.app:app`` works)."""
    if name == "app":
        globals()["app"] = built = create_app()
        return built
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
