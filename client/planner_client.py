"""httpx-style clients of the vsplan service: ``PlannerClient`` and ``AsyncPlannerClient``.

    with PlannerClient("http://127.0.0.1:8000", timeout=30) as c:
        plan = c.plan(camera, initial, desired, plane=[0, 1, 2, 3], occlusions=[...],
                      step=0.01)
        plan.s(1.5), plan.s_dot(1.5), plan.rho_at(1.5)

``transport=`` takes any httpx transport (``httpx.MockTransport``, ``httpx.ASGITransport``
for the async client), so that tests run without a network.

Retries.  A plan is heavy, so ``POST /plan`` is sent again (at most ``retries`` more
times) only when the request surely did not reach a planner, or the server says to:

- no connection was made: ``httpx.ConnectError``, ``httpx.ConnectTimeout``, the
  connection-pool timeout (``httpx.PoolTimeout``), a transport's ``ConnectionRefusedError``;
- a 502, 503 or 504 answer with a ``Retry-After`` header, and a 503 ``overloaded`` (the
  worker is busy).  The SDK waits the header's seconds, at most ``max_retry_after`` (5 s);
  without a number of seconds (no header, an HTTP date) it backs off exponentially:
  ``backoff * 2**attempt``.

Nothing else is retried, and the exception is raised at once:

- a read timeout, a write failure, or a connection dropped or reset once the request was
  sent (``httpx.ReadTimeout``, ``ReadError``, ``WriteError``, ``WriteTimeout``,
  ``RemoteProtocolError``, any other ``OSError``): the plan may be running on the server,
  and a second copy would double its load -- :class:`~vsplan.client.ResponseLost`;
- a 502 / 503 / 504 without ``Retry-After``, a 500, any other status outside the contract,
  an undecodable answer -- :class:`~vsplan.client.ServerUnavailable` (or its subclass
  :class:`~vsplan.client.MalformedResponse`);
- a 4xx (:class:`~vsplan.client.PlanRejected`) and the plan timeout, 503 ``timeout``
  (:class:`~vsplan.client.PlanTimeout`): the same request would fail the same way.

Nothing but :class:`~vsplan.client.PlannerError` subclasses leaves ``plan``,
``plan_request``, ``plan_json`` and ``health`` for whatever the network or the server does;
mistakes of the caller (NaN pixels, a 2 x n array, a base_url without ``http://``, a
non-positive timeout) are ``ValueError`` / ``TypeError`` raised before anything is sent.
"""

from __future__ import annotations

import asyncio
import math
import numbers
import re
import socket
import time
from collections.abc import Mapping, Sequence
from typing import Any

import httpx
import msgpack
import orjson

from .errors import (
    MalformedResponse,
    PlannerError,
    PlanRejected,
    PlanTimeout,
    ResponseLost,
    ServerUnavailable,
)
from .plan import Plan
from .request import build_request, encode_request

__all__ = ["AsyncPlannerClient", "PlannerClient", "build_request"]

_RETRY_STATUS = (502, 503, 504)
#: the longest wait a ``Retry-After`` header obtains by default, seconds
MAX_RETRY_AFTER_S = 5.0
MSGPACK = "application/msgpack"
_MSGPACK_TYPES = (MSGPACK, "application/x-msgpack", "application/vnd.msgpack")
# the request surely never left: no connection was made
_NOT_SENT = (
    httpx.ConnectError,
    httpx.ConnectTimeout,
    httpx.PoolTimeout,
    ConnectionRefusedError,
    socket.gaierror,
)
# what a client call may raise for a failed exchange (InvalidURL, StreamError and
# CookieConflict are not httpx.HTTPError subclasses)
_EXCHANGE_ERRORS = (
    httpx.HTTPError,
    httpx.InvalidURL,
    httpx.StreamError,
    httpx.CookieConflict,
    OSError,
)
_DECODE_ERRORS = (ValueError, TypeError, OverflowError, RecursionError, msgpack.UnpackException)
_SECONDS = re.compile(r"[0-9]+(\.[0-9]+)?")
_UNDECODABLE = object()
# the pauses between attempts (module attributes, so that tests can replace them)
_sleep = time.sleep
_async_sleep = asyncio.sleep


def _negotiation(arrays: str) -> tuple[dict[str, str], dict[str, str]]:
    """Query parameters and headers that ask for the ``arrays`` encoding."""
    if arrays == "binary":
        return {}, {"accept": MSGPACK, "content-type": "application/json"}
    if arrays in ("lists", "base64"):
        return {"arrays": arrays}, {
            "accept": "application/json",
            "content-type": "application/json",
        }
    raise ValueError(f"arrays must be 'lists', 'base64' or 'binary', not {arrays!r}")


def _failure(exc: BaseException, base_url: object) -> tuple[ServerUnavailable, bool]:
    """The SDK error an exception of the exchange stands for, and whether to retry."""
    if isinstance(exc, _NOT_SENT):
        return ServerUnavailable(f"no connection to {base_url}: {exc!r}"), True
    if isinstance(exc, httpx.DecodingError):
        return MalformedResponse(f"the answer of {base_url} could not be decoded: {exc}"), False
    if isinstance(
        exc,
        httpx.TimeoutException
        | httpx.NetworkError
        | httpx.RemoteProtocolError
        | httpx.StreamError
        | OSError,
    ):
        return ResponseLost(
            f"the request was sent to {base_url} but its answer was lost "
            f"(the plan may still run there): {exc!r}"
        ), False
    return ServerUnavailable(f"no usable answer from {base_url}: {exc!r}"), False


def _decode(response: httpx.Response) -> Any:
    """The body as JSON or MessagePack (by its content type), or ``_UNDECODABLE``."""
    media = response.headers.get("content-type", "").split(";")[0].strip().lower()
    try:
        content = response.content
        if media in _MSGPACK_TYPES:
            return msgpack.unpackb(content)
        return orjson.loads(content)  # ~4x faster than json on a plan
    except _DECODE_ERRORS:  # orjson's JSONDecodeError is a ValueError
        return _UNDECODABLE


def _snippet(response: httpx.Response, size: int = 200) -> str:
    try:
        return response.text[:size].strip()
    except (ValueError, LookupError, httpx.StreamError):
        return ""


def _retry_after(response: httpx.Response) -> tuple[bool, float | None]:
    """(the answer has a ``Retry-After`` header, its seconds or None)."""
    raw = response.headers.get("retry-after")
    if raw is None:
        return False, None
    text = raw.strip()
    if _SECONDS.fullmatch(text) and math.isfinite(float(text)):
        return True, float(text)
    return True, None  # an HTTP date or garbage: back off exponentially


def _error_object(body: Any) -> Any:
    """``body["detail"]``, or a bare ``{"code", "message"}`` object, or None."""
    if not isinstance(body, dict):
        return None
    if "detail" in body:
        return body["detail"]
    return body if "code" in body else None


def _location(loc: Any) -> str:
    """A FastAPI-style ``loc`` (``["body", "initial", 4, 0]``) as ``initial[4][0]``."""
    if loc is None:
        return ""
    parts = list(loc) if isinstance(loc, list | tuple) else [loc]
    if parts and parts[0] in ("body", "query", "path", "header"):
        parts = parts[1:]
    out = ""
    for p in parts:
        if isinstance(p, int) and not isinstance(p, bool):
            out += f"[{p}]"
        else:
            out += ("." if out else "") + str(p)
    return out


def _rejection(status: int, body: Any, response: httpx.Response) -> PlanRejected:
    detail = _error_object(body)
    if isinstance(detail, dict):
        code = detail.get("code")
        message = detail.get("message")
        if message is None:
            message = _snippet(response) if body is _UNDECODABLE else f"HTTP {status}"
        return PlanRejected(
            status, code if isinstance(code, str) and code else "error", str(message), detail
        )
    if isinstance(detail, list):  # FastAPI's list of validation errors
        first = next((e for e in detail if isinstance(e, dict)), {})
        loc = _location(first.get("loc"))
        msg = first.get("msg")
        msg = "invalid request" if msg is None else str(msg)
        return PlanRejected(
            status, "schema_violation", f"{loc}: {msg}" if loc else msg, detail, field=loc or None
        )
    if isinstance(detail, str):
        return PlanRejected(status, "error", detail[:500], detail)
    text = _snippet(response) or f"HTTP {status}"
    return PlanRejected(status, "error", text, None if body is _UNDECODABLE else body)


def _outcome(response: httpx.Response) -> tuple[dict[str, Any] | PlannerError, bool]:
    """The plan's document, or the exception the answer stands for; and whether the request
    may be sent again."""
    status = response.status_code
    body = _decode(response)
    if status == 200:
        if isinstance(body, dict):
            return body, False
        what = (
            "a body that is neither JSON nor MessagePack"
            if body is _UNDECODABLE
            else f"a {type(body).__name__}, not an object"
        )
        return MalformedResponse(f"the server answered HTTP 200 with {what}", status=200), False
    if 400 <= status < 500:
        return _rejection(status, body, response), False
    detail = _error_object(body)
    detail = detail if isinstance(detail, dict) else {}
    code = detail.get("code") if isinstance(detail.get("code"), str) else None
    message = detail.get("message")
    message = message if isinstance(message, str) else _snippet(response, 120)
    if status == 503 and code == "timeout":
        return PlanTimeout(
            message or "the plan exceeded the server's time budget", status=status, details=detail
        ), False
    has_header, seconds = _retry_after(response)
    label = f"HTTP {status}" + (f" {code}" if code else "") + (f": {message}" if message else "")
    if 200 <= status < 300:
        return MalformedResponse(f"the server answered {label}, not a plan", status=status), False
    if 300 <= status < 400:
        label += f" (redirected to {response.headers.get('location')!r}: is base_url right?)"
    error = ServerUnavailable(
        f"the server answered {label}", status=status, code=code, retry_after=seconds
    )
    return error, status in _RETRY_STATUS and (has_header or code == "overloaded")


def _typed(body: dict[str, Any]) -> Plan:
    try:
        return Plan.from_json(body)
    except (KeyError, ValueError, TypeError, IndexError) as exc:  # a check missed
        raise MalformedResponse(f"malformed plan from the server: {exc}", status=200) from exc


def _health(response: httpx.Response) -> dict[str, Any]:
    status = response.status_code
    if status != 200:
        body = _error_object(_decode(response))
        code = body.get("code") if isinstance(body, dict) else None
        raise ServerUnavailable(
            f"health check answered HTTP {status}",
            status=status,
            code=code if isinstance(code, str) else None,
            retry_after=_retry_after(response)[1],
        )
    media = response.headers.get("content-type", "").split(";")[0].strip().lower()
    body = _UNDECODABLE if media in _MSGPACK_TYPES else _decode(response)
    if not isinstance(body, dict):
        what = (
            "is not JSON"
            if body is _UNDECODABLE
            else f"is a JSON {type(body).__name__}, not an object"
        )
        raise MalformedResponse(f"the health answer {what}", status=200)
    return body


class _Settings:
    """The arguments both clients share, checked."""

    def __init__(
        self, base_url: Any, timeout: Any, retries: Any, backoff: Any, max_retry_after: Any
    ) -> None:
        self.base_url = _base_url(base_url)
        if timeout is not None and not isinstance(timeout, httpx.Timeout):
            timeout = _positive(timeout, "timeout", allow_zero=False)
            timeout = None if math.isinf(timeout) else timeout
        self.timeout = timeout
        if isinstance(retries, bool) or not isinstance(retries, numbers.Integral):
            raise TypeError(f"retries must be an integer, got {retries!r}")
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        self.retries = int(retries)
        self.backoff = _positive(backoff, "backoff", allow_zero=True)
        self.max_retry_after = _positive(max_retry_after, "max_retry_after", allow_zero=True)

    def pause(self, error: PlannerError, attempt: int) -> float:
        seconds = getattr(error, "retry_after", None)
        if seconds is not None:
            return min(seconds, self.max_retry_after)
        return self.backoff * 2.0 ** min(attempt, 30)


def _base_url(base_url: Any) -> str:
    if isinstance(base_url, httpx.URL):
        base_url = str(base_url)
    if not isinstance(base_url, str):
        raise TypeError(
            f"base_url must be a string such as 'http://127.0.0.1:8000', got "
            f"{type(base_url).__name__}"
        )
    try:
        url = httpx.URL(base_url)
    except httpx.InvalidURL as exc:
        raise ValueError(f"base_url {base_url!r} is not a valid URL: {exc}") from None
    if url.scheme not in ("http", "https") or not url.host:
        raise ValueError(
            f"base_url must start with http:// or https:// and name a host, "
            f"such as 'http://127.0.0.1:8000'; got {base_url!r}"
        )
    return base_url


def _positive(value: Any, name: str, *, allow_zero: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number of seconds, got {value!r}")
    v = float(value)
    if math.isnan(v) or v < 0.0 or (v == 0.0 and not allow_zero):
        raise ValueError(f"{name} must be {'>= 0' if allow_zero else '> 0'} seconds, got {value!r}")
    return v


class PlannerClient:
    """Synchronous client.  base_url: ``http://`` or ``https://`` and a host, e.g.
    ``http://127.0.0.1:8000``; timeout: seconds (> 0) for the whole HTTP exchange, or None
    (the server has its own planning budget); retries: extra attempts (>= 0) when the policy
    of the module allows them; backoff: seconds of the first exponential pause;
    max_retry_after: the longest pause a ``Retry-After`` header obtains; transport: an
    httpx transport (tests).  Raises ``ValueError`` / ``TypeError`` for a bad argument."""

    def __init__(
        self,
        base_url: str,
        *,
        timeout: float | None = 30.0,
        retries: int = 2,
        backoff: float = 0.1,
        max_retry_after: float = MAX_RETRY_AFTER_S,
        transport: httpx.BaseTransport | None = None,
    ) -> None:
        self._settings = _Settings(base_url, timeout, retries, backoff, max_retry_after)
        self.retries, self.backoff = self._settings.retries, self._settings.backoff
        self._http = httpx.Client(
            base_url=self._settings.base_url, timeout=self._settings.timeout, transport=transport
        )

    def __enter__(self) -> PlannerClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def health(self) -> dict[str, Any]:
        """``GET /health``: ``{"status": "ok", "version": ...}`` (not retried)."""
        try:
            r = self._http.get("/health", headers={"accept": "application/json"})
        except _EXCHANGE_ERRORS as exc:
            raise _failure(exc, self._http.base_url)[0] from exc
        return _health(r)

    def plan(
        self,
        camera: Any,
        initial: Any,
        desired: Any,
        plane: Sequence[int] | None = None,
        occlusions: Sequence[Mapping[str, Any]] | None = None,
        **options: Any,
    ) -> Plan:
        """Plan through the service; see :func:`build_request` for the arguments."""
        return self.plan_request(
            build_request(camera, initial, desired, plane, occlusions, **options)
        )

    def plan_request(self, request: dict[str, Any]) -> Plan:
        """Send a ready JSON request (the plan comes back as MessagePack, its arrays as raw
        float64 bytes); the answer is checked against the contract
        (:meth:`Plan.from_json <vsplan.client.Plan.from_json>`) before a Plan is built."""
        return _typed(self.plan_json(request, arrays="binary"))

    def plan_json(self, request: dict[str, Any], *, arrays: str = "lists") -> dict[str, Any]:
        """Send a ready JSON request; the response document (an object, not checked further)
        as the service wrote it.  arrays: ``"lists"`` (the JSON contract), ``"base64"``
        (JSON with EncodedArrays) or ``"binary"`` (MessagePack with EncodedArrays of raw
        bytes); :func:`~vsplan.client.plan.decode_array` reads all three."""
        params, headers = _negotiation(arrays)
        content = encode_request(request)
        for attempt in range(self.retries + 1):
            error: PlannerError
            try:
                response = self._http.post("/plan", content=content, params=params, headers=headers)
            except _EXCHANGE_ERRORS as exc:
                error, retry = _failure(exc, self._http.base_url)
                error.__cause__ = exc
            else:
                outcome, retry = _outcome(response)
                if isinstance(outcome, dict):
                    return outcome
                error = outcome
            if not retry or attempt >= self.retries:
                raise error
            _sleep(self._settings.pause(error, attempt))
        raise AssertionError("unreachable")  # pragma: no cover


class AsyncPlannerClient:
    """The asynchronous twin of :class:`PlannerClient` (same arguments, awaitable methods)."""

    def __init__(
        self,
        base_url: str,
        *,
        timeout: float | None = 30.0,
        retries: int = 2,
        backoff: float = 0.1,
        max_retry_after: float = MAX_RETRY_AFTER_S,
        transport: httpx.AsyncBaseTransport | None = None,
    ) -> None:
        self._settings = _Settings(base_url, timeout, retries, backoff, max_retry_after)
        self.retries, self.backoff = self._settings.retries, self._settings.backoff
        self._http = httpx.AsyncClient(
            base_url=self._settings.base_url, timeout=self._settings.timeout, transport=transport
        )

    async def __aenter__(self) -> AsyncPlannerClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        await self._http.aclose()

    async def health(self) -> dict[str, Any]:
        try:
            r = await self._http.get("/health", headers={"accept": "application/json"})
        except _EXCHANGE_ERRORS as exc:
            raise _failure(exc, self._http.base_url)[0] from exc
        return _health(r)

    async def plan(
        self,
        camera: Any,
        initial: Any,
        desired: Any,
        plane: Sequence[int] | None = None,
        occlusions: Sequence[Mapping[str, Any]] | None = None,
        **options: Any,
    ) -> Plan:
        return await self.plan_request(
            build_request(camera, initial, desired, plane, occlusions, **options)
        )

    async def plan_request(self, request: dict[str, Any]) -> Plan:
        return _typed(await self.plan_json(request, arrays="binary"))

    async def plan_json(self, request: dict[str, Any], *, arrays: str = "lists") -> dict[str, Any]:
        params, headers = _negotiation(arrays)
        content = encode_request(request)
        for attempt in range(self.retries + 1):
            error: PlannerError
            try:
                response = await self._http.post(
                    "/plan", content=content, params=params, headers=headers
                )
            except _EXCHANGE_ERRORS as exc:
                error, retry = _failure(exc, self._http.base_url)
                error.__cause__ = exc
            else:
                outcome, retry = _outcome(response)
                if isinstance(outcome, dict):
                    return outcome
                error = outcome
            if not retry or attempt >= self.retries:
                raise error
            await _async_sleep(self._settings.pause(error, attempt))
        raise AssertionError("unreachable")  # pragma: no cover
