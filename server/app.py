"""The HTTP service: ``POST /plan``, ``GET /health`` (FastAPI).

Handlers are thin: pydantic validates the request at the edge, the planner runs in a worker
thread (it is CPU-bound and must not block the event loop) with the time budget of the
settings, and domain errors map to HTTP errors:

| outcome | status | body |
|---|---|---|
| a plan | 200 | the plan (``docs/api.md``) |
| schema violation | 422 | FastAPI's standard ``{"detail": [...]}`` |
| domain error | 422 | ``{"detail": {"code", "message", "field"?, "reason"?}}`` |
| body over ``max_body_bytes`` | 413 | ``{"detail": {"code": "payload_too_large", ...}}`` |
| plan over ``timeout_s`` | 503 | ``{"detail": {"code": "timeout", ...}}`` |

A plan is JSON by default; a request with ``Accept: application/msgpack`` gets the same
document as MessagePack, its arrays as raw float64 bytes (``docs/api.md``).  The errors
of the table are JSON whatever the ``Accept`` header says.

Several worker processes (``vsplan serve --workers N``) serve in parallel.
"""

from __future__ import annotations

import base64
import json
import logging
import math
import time
from collections.abc import Awaitable, Callable
from contextlib import asynccontextmanager
from typing import Any, Literal

import msgpack
import numpy as np
import orjson
from fastapi import FastAPI, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response

from vsplan.planner.errors import PlanningError, PlanningFailed
from vsplan.planner.pipeline import plan as run_plan

from . import package_version
from .schemas import (
    BadRequestModel,
    ErrorModel,
    HealthModel,
    PlanRequestModel,
    PlanResponseModel,
    UnprocessableModel,
)
from .settings import Settings

MSGPACK = "application/msgpack"
MSGPACK_TYPES = (MSGPACK, "application/x-msgpack", "application/vnd.msgpack")

log = logging.getLogger("vsplan.server")
access_log = logging.getLogger("vsplan.access")

ASGIApp = Callable[[dict, Callable[[], Awaitable[dict]], Callable[[dict], Awaitable[None]]],
                   Awaitable[None]]


class BodyLimit:
    """ASGI middleware: 413 for a request body larger than ``limit`` bytes (declared in
    Content-Length, or counted while it streams in)."""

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
        seen = 0

        async def limited_receive() -> dict:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    raise _TooLarge
            return message

        try:
            await self.app(scope, limited_receive, send)
        except _TooLarge:
            await self._reject(send)

    async def _reject(self, send) -> None:
        body = json.dumps({"detail": {
            "code": "payload_too_large",
            "message": f"the request body exceeds {self.limit} bytes"}}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


class _TooLarge(Exception):
    pass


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
        seen: dict[str, Any] = {"status": 500, "planning_ms": None}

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
                access_log.info(json.dumps({
                    "method": scope.get("method"), "path": scope.get("path"),
                    "status": seen["status"],
                    "duration_ms": round((time.perf_counter() - t0) * 1e3, 3),
                    "planning_ms": seen["planning_ms"]}))


def create_app(settings: Settings | None = None) -> ASGIApp:
    """The service as an ASGI application for ``settings`` (default: from the environment):
    the FastAPI app inside the access-log and body-limit middlewares."""
    settings = Settings.from_env() if settings is None else settings

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        configure_logging(settings.log_level)  # in each worker process
        log.info("vsplan %s serving with settings %s", package_version(),
                 json.dumps(settings.__dict__, sort_keys=True))
        yield

    app = FastAPI(
        title="vsplan",
        version=package_version(),
        description="Image-space path planning for visual servoing: camera paths that keep "
                    "every mark in view and avoid self-occlusions, with C2 image "
                    "trajectories to track (docs/api.md).",
        lifespan=lifespan,
    )
    app.state.settings = settings

    @app.exception_handler(RequestValidationError)
    async def schema_violation(request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's standard 422 body; non-finite inputs (NaN/Infinity, which Python's JSON
        # parser accepts) are echoed as strings, since strict JSON cannot carry them
        return JSONResponse(status_code=422,
                            content={"detail": _finite(jsonable_encoder(exc.errors()))})

    @app.get("/health", response_model=HealthModel, summary="Liveness and version")
    async def health() -> dict[str, str]:
        return {"status": "ok", "version": package_version()}

    @app.post("/plan", response_model=PlanResponseModel, summary="Plan image trajectories",
              responses={400: {"model": BadRequestModel, "description": "body is not JSON"},
                         422: {"model": UnprocessableModel,
                               "description": "invalid request or no plan"},
                         413: {"model": ErrorModel, "description": "request body too large"},
                         503: {"model": ErrorModel, "description": "time budget exceeded"},
                         200: {"content": {MSGPACK: {"schema": {
                             "type": "string", "format": "binary",
                             "description": "with Accept: application/msgpack -- the same "
                                            "document as MessagePack, each numeric array "
                                            "{dtype: '<f8', shape, data: raw C-order "
                                            "bytes (bin)} (docs/api.md)"}}}}})
    async def post_plan(body: PlanRequestModel, http: Request,
                        arrays: Literal["lists", "base64"] = Query(
            "lists", description="encoding of the plan's numeric arrays in a JSON response: "
                                 "nested lists (the contract) or base64 EncodedArrays -- "
                                 "the same float64 values, ~2.5x smaller and ~10x cheaper "
                                 "to parse; ignored when the Accept header asks for "
                                 "MessagePack (raw bytes)")) -> Response:
        request = body.model_dump(exclude_unset=True)
        try:
            result = await run_in_threadpool(run_plan, request, timeout=settings.timeout_s)
        except PlanningFailed as exc:
            if exc.reason == "timeout":
                return JSONResponse(status_code=503, content={"detail": {
                    "code": "timeout", "reason": "timeout",
                    "message": f"planning exceeded the server's time budget of "
                               f"{settings.timeout_s:g} s"}})
            return JSONResponse(status_code=422, content={"detail": _finite(exc.to_dict())})
        except PlanningError as exc:
            return JSONResponse(status_code=422, content={"detail": _finite(exc.to_dict())})
        headers = {"x-planning-ms": f"{result.diagnostics.planning_ms:.3f}",
                   "vary": "accept"}
        document = result.to_dict(arrays=True)
        if wants_msgpack(http.headers.get("accept", "")):
            # raw float64 bytes: ~10x cheaper to write and to read than base64 in JSON
            return Response(msgpack.packb(_binary_arrays(document)), media_type=MSGPACK,
                            headers=headers)
        # orjson: ~20x faster than json.dumps on the ~10^5 floats of a plan (full precision)
        if arrays == "base64":
            document = _base64_arrays(document)
        payload = orjson.dumps(document, option=orjson.OPT_SERIALIZE_NUMPY)
        return Response(payload, media_type="application/json", headers=headers)

    return AccessLog(BodyLimit(app, settings.max_body_bytes))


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
