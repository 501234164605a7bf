"""httpx-style clients of the vsplan service: ``PlannerClient`` and ``AsyncPlannerClient``.

    with PlannerClient("http://127.0.0.1:8000", timeout=30) as c:
        plan = c.plan(camera, initial, desired, plane=[0, 1, 2, 3], occlusions=[...],
                      step=0.01)
        plan.s(1.5), plan.s_dot(1.5), plan.rho_at(1.5)

``transport=`` takes any httpx transport (``httpx.MockTransport``, ``httpx.ASGITransport``
for the async client), so that tests run without a network.  Retries: ``POST /plan`` is a
pure function of its body, so it is retried (``retries`` times, exponential back-off) when
there was no answer (connection refused or reset, network timeout) or a 502/504, or a 503
other than the planner's own ``timeout``; a 4xx or a plan timeout is never retried.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Sequence
from typing import Any

import httpx
import msgpack
import orjson

from .errors import PlannerError, PlanRejected, PlanTimeout, ServerUnavailable
from .plan import Plan

_RETRY_STATUS = (502, 503, 504)
MSGPACK = "application/msgpack"
_MSGPACK_TYPES = (MSGPACK, "application/x-msgpack", "application/vnd.msgpack")


def build_request(camera: Any, initial: Any, desired: Any, plane: Sequence[int] | None = None,
                  occlusions: Sequence[dict[str, Any]] | None = None,
                  **options: Any) -> dict[str, Any]:
    """The JSON request of ``POST /plan`` (``docs/api.md``).

    camera: a dict (``fx, fy, cx, cy, skew, width, height``) or an object with ``to_dict()``;
    initial, desired: (n, 2) pixels (lists or arrays); options: ``visibility``, ``step``,
    ``frame_period``, ``boundary``, ``max_iterations``, ``seed``, ``max_residual_px``.
    """
    cam = camera.to_dict() if hasattr(camera, "to_dict") else dict(camera)
    body: dict[str, Any] = {"camera": cam, "initial": _pairs(initial),
                            "desired": _pairs(desired)}
    if plane is not None:
        body["plane"] = [int(i) for i in plane]
    if occlusions is not None:
        body["occlusions"] = [dict(o) for o in occlusions]
    body.update(options)
    return body


def _pairs(points: Any) -> list[list[float]]:
    return [[float(u), float(v)] for u, v in (points.tolist() if hasattr(points, "tolist")
                                              else points)]


def _negotiation(arrays: str) -> tuple[dict[str, str], dict[str, str]]:
    """Query parameters and headers that ask for the ``arrays`` encoding."""
    if arrays == "binary":
        return {}, {"accept": MSGPACK}
    if arrays in ("lists", "base64"):
        return {"arrays": arrays}, {"accept": "application/json"}
    raise ValueError(f"arrays must be 'lists', 'base64' or 'binary', not {arrays!r}")


def _outcome(response: httpx.Response) -> dict[str, Any] | Exception:
    """The plan's JSON document, or the exception a response stands for (the retried ones
    are ServerUnavailable)."""
    status = response.status_code
    try:
        media = response.headers.get("content-type", "").split(";")[0].strip().lower()
        if media in _MSGPACK_TYPES:
            body = msgpack.unpackb(response.content)
        else:
            body = orjson.loads(response.content)  # ~4x faster than json on a plan
    except (ValueError, msgpack.UnpackException):  # orjson's JSONDecodeError is a ValueError
        body = None
    if status == 200 and isinstance(body, dict):
        return body
    detail = body.get("detail") if isinstance(body, dict) else None
    if status == 503 and isinstance(detail, dict) and detail.get("code") == "timeout":
        return PlanTimeout(detail.get("message", "plan timed out"))
    if 400 <= status < 500:
        if isinstance(detail, dict):
            return PlanRejected(status, str(detail.get("code", "error")),
                                str(detail.get("message", "")), detail)
        if isinstance(detail, list):  # FastAPI's schema errors
            first = detail[0] if detail else {}
            loc = ".".join(str(x) for x in first.get("loc", [])[1:])
            return PlanRejected(status, "schema_violation",
                                f"{loc}: {first.get('msg', 'invalid request')}", detail)
        return PlanRejected(status, "error", response.text[:200], body)
    return ServerUnavailable(f"the server answered HTTP {status}")


def _typed(body: dict[str, Any]) -> Plan:
    try:
        return Plan.from_json(body)
    except (KeyError, ValueError, TypeError) as exc:
        raise PlannerError(f"malformed plan from the server: {exc}") from exc


def _health(response: httpx.Response) -> dict[str, Any]:
    if response.status_code != 200:
        raise ServerUnavailable(f"health check answered HTTP {response.status_code}")
    return response.json()


def _retryable(outcome: Exception, response: httpx.Response | None) -> bool:
    return isinstance(outcome, ServerUnavailable) and (
        response is None or response.status_code in _RETRY_STATUS)


class PlannerClient:
    """Synchronous client.  base_url: e.g. ``http://127.0.0.1:8000``; timeout: seconds for
    the whole HTTP exchange (the server has its own planning budget); retries: extra
    attempts when there was no answer; transport: an httpx transport (tests)."""

    def __init__(self, base_url: str, *, timeout: float = 30.0, retries: int = 2,
                 backoff: float = 0.1, transport: httpx.BaseTransport | None = None) -> None:
        self._http = httpx.Client(base_url=base_url, timeout=timeout, transport=transport)
        self.retries, self.backoff = retries, backoff

    def __enter__(self) -> PlannerClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def health(self) -> dict[str, Any]:
        """``GET /health``: ``{"status": "ok", "version": ...}``."""
        try:
            r = self._http.get("/health")
        except httpx.HTTPError as exc:
            raise ServerUnavailable(f"no answer from {self._http.base_url}: {exc}") from exc
        return _health(r)

    def plan(self, camera: Any, initial: Any, desired: Any, plane: Sequence[int] | None = None,
             occlusions: Sequence[dict[str, Any]] | None = None, **options: Any) -> Plan:
        """Plan through the service; see :func:`build_request` for the arguments."""
        return self.plan_request(build_request(camera, initial, desired, plane, occlusions,
                                               **options))

    def plan_request(self, request: dict[str, Any]) -> Plan:
        """Send a ready JSON request (the plan comes back as MessagePack, its arrays as raw
        float64 bytes)."""
        return _typed(self.plan_json(request, arrays="binary"))

    def plan_json(self, request: dict[str, Any], *, arrays: str = "lists") -> dict[str, Any]:
        """Send a ready JSON request; the response document as the service wrote it.
        arrays: ``"lists"`` (the JSON contract), ``"base64"`` (JSON with EncodedArrays) or
        ``"binary"`` (MessagePack with EncodedArrays of raw bytes);
        :func:`~vsplan.client.plan.decode_array` reads all three."""
        params, headers = _negotiation(arrays)
        for attempt in range(self.retries + 1):
            response = None
            try:
                response = self._http.post("/plan", json=request, params=params,
                                              headers=headers)
                outcome = _outcome(response)
            except httpx.TransportError as exc:
                outcome = ServerUnavailable(f"no answer from {self._http.base_url}: {exc}")
            if isinstance(outcome, dict):
                return outcome
            if attempt < self.retries and _retryable(outcome, response):
                time.sleep(self.backoff * 2**attempt)
                continue
            raise outcome
        raise AssertionError("unreachable")  # pragma: no cover


class AsyncPlannerClient:
    """The asynchronous twin of :class:`PlannerClient` (same arguments, awaitable methods)."""

    def __init__(self, base_url: str, *, timeout: float = 30.0, retries: int = 2,
                 backoff: float = 0.1,
                 transport: httpx.AsyncBaseTransport | None = None) -> None:
        self._http = httpx.AsyncClient(base_url=base_url, timeout=timeout, transport=transport)
        self.retries, self.backoff = retries, backoff

    async def __aenter__(self) -> AsyncPlannerClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def health(self) -> dict[str, Any]:
        try:
            r = await self._http.get("/health")
        except httpx.HTTPError as exc:
            raise ServerUnavailable(f"no answer from {self._http.base_url}: {exc}") from exc
        return _health(r)

    async def plan(self, camera: Any, initial: Any, desired: Any,
                   plane: Sequence[int] | None = None,
                   occlusions: Sequence[dict[str, Any]] | None = None, **options: Any) -> Plan:
        return await self.plan_request(build_request(camera, initial, desired, plane,
                                                     occlusions, **options))

    async def plan_request(self, request: dict[str, Any]) -> Plan:
        return _typed(await self.plan_json(request, arrays="binary"))

    async def plan_json(self, request: dict[str, Any], *,
                        arrays: str = "lists") -> dict[str, Any]:
        params, headers = _negotiation(arrays)
        for attempt in range(self.retries + 1):
            response = None
            try:
                response = await self._http.post("/plan", json=request, params=params,
                                                    headers=headers)
                outcome = _outcome(response)
            except httpx.TransportError as exc:
                outcome = ServerUnavailable(f"no answer from {self._http.base_url}: {exc}")
            if isinstance(outcome, dict):
                return outcome
            if attempt < self.retries and _retryable(outcome, response):
                await asyncio.sleep(self.backoff * 2**attempt)
                continue
            raise outcome
        raise AssertionError("unreachable")  # pragma: no cover
