"""uvicorn's httptools protocol with read timeouts: a connection cannot be held open by a
client that sends its request slowly (or not at all).

- **headers:** from the moment a connection opens, or a response has been sent on a
  keep-alive connection, the next request's headers must be complete within
  ``VSPLAN_HEADER_TIMEOUT_S``; otherwise the server answers 408 (the service's error body,
  code ``request_timeout``) and closes the connection;
- **body:** once the headers are in, the body must be complete within
  ``VSPLAN_BODY_TIMEOUT_S``; otherwise the connection is closed (the handler sees a
  disconnect);
- **idle:** uvicorn's own keep-alive timeout (``VSPLAN_KEEPALIVE_S``) closes a connection
  idle between requests, silently; the header timer covers a new connection that never
  sends anything, and a request that has begun.

``vsplan serve`` passes this class to uvicorn (``http=``); the timeouts are read from the
environment in each worker process (``server/settings.py``).
"""

from __future__ import annotations

import asyncio
from typing import Any

import orjson
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from .settings import Settings


class TimedHttpToolsProtocol(HttpToolsProtocol):
    """:class:`HttpToolsProtocol` with header and body read timeouts (module docstring)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        settings = Settings.from_env()
        self._header_timeout = settings.header_timeout_s
        self._body_timeout = settings.body_timeout_s
        self._read_timer: asyncio.TimerHandle | None = None

    def _arm(self, seconds: float, handler) -> None:
        self._disarm()
        self._read_timer = self.loop.call_later(seconds, handler)

    def _disarm(self) -> None:
        if self._read_timer is not None:
            self._read_timer.cancel()
            self._read_timer = None

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm(self._header_timeout, self._headers_too_slow)

    def connection_lost(self, exc: Exception | None) -> None:
        self._disarm()
        super().connection_lost(exc)

    def on_message_begin(self) -> None:
        super().on_message_begin()
        if self._read_timer is None:  # a keep-alive connection's next request
            self._arm(self._header_timeout, self._headers_too_slow)

    def on_headers_complete(self) -> None:
        self._arm(self._body_timeout, self._body_too_slow)
        super().on_headers_complete()

    def on_message_complete(self) -> None:
        self._disarm()
        super().on_message_complete()

    def _headers_too_slow(self) -> None:
        self._read_timer = None
        if self.transport.is_closing():
            return
        if self.cycle is None or self.cycle.response_complete:
            body = orjson.dumps({"detail": {
                "code": "request_timeout", "field": None, "reason": None,
                "message": f"the request's headers did not arrive within "
                           f"{self._header_timeout:g} s"}})
            self.transport.write(b"HTTP/1.1 408 Request Timeout\r\n"
                                 b"content-type: application/json\r\n"
                                 b"connection: close\r\n"
                                 b"content-length: " + str(len(body)).encode() + b"\r\n\r\n"
                                 + body)
        self.transport.close()

    def _body_too_slow(self) -> None:
        self._read_timer = None
        if not self.transport.is_closing():
            self.transport.close()
