"""uvicorn's httptools protocol with read timeouts: a connection cannot be held open by a
client that sends its request slowly (or not at all).

- **headers:** from the moment a connection opens, or a response has been sent on a
  keep-alive connection, the next request's headers must be complete within
  ``VSPLAN_HEADER_TIMEOUT_S``; otherwise the server answers 408 (the service's error body,
  code ``request_timeout``) and closes the connection;
- **body:** once the headers are in, the body must be complete within
  ``VSPLAN_BODY_TIMEOUT_S``; otherwise the connection is closed (the handler sees a
  disconnect);
- **end of input:** a client that closes its sending side, even half (``shutdown(SHUT_WR)``,
  ``nc -N``), is taken to have left, as uvicorn (and nginx) take it: its plan is cancelled
  (a FIN from a client that hung up and one from a client that only half-closed look the
  same until a response is written);
- **idle:** uvicorn's own keep-alive timeout (``VSPLAN_KEEPALIVE_S``) closes a connection
  idle between requests, silently; the header timer covers a new connection that never
  sends anything, and a request that has begun;
- **graceful shutdown** (a worker retiring, e.g. above ``VSPLAN_RECYCLE_MIB``): uvicorn
  closes every connection with no request in progress at once.  A client whose connection
  the worker accepted a moment before, and whose request is still on the wire, would then
  see the connection closed without an answer.  Here such a connection (idle, or with a
  request's headers still arriving) is given ``SHUTDOWN_GRACE_S`` (at most the header
  timeout) for its request to begin; a request that begins is answered, with
  ``connection: close``; an idle one is closed when the grace ends.  Each step stays
  bounded, so a retiring worker exits within about ``SHUTDOWN_GRACE_S`` + the header
  timeout + the body timeout + the plan's budget.

``vsplan serve`` passes this class to uvicorn (``http=``); the timeouts are read from the
environment once per worker process (``server/settings.py``).  It relies on these parts
of uvicorn's ``HttpToolsProtocol`` (checked by ``tests/test_service_guards.py``
against the installed uvicorn): the callbacks ``connection_made``, ``connection_lost``,
``on_message_begin``, ``on_headers_complete`` (which starts or parks the request cycle),
``on_message_complete``, ``on_response_complete``, ``send_400_response`` and ``shutdown``,
and the attributes
``loop``, ``transport``, ``flow``, ``cycle`` (``response_complete``, ``keep_alive``,
``more_body``) and ``pipeline``.
"""

from __future__ import annotations

import asyncio
from functools import cache
from typing import Any

import orjson
from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from .app import error_body
from .settings import Settings


@cache
def _settings() -> Settings:
    """The worker's settings, read once (``vsplan serve`` checked them before starting)."""
    return Settings.from_env()


#: Seconds a retiring worker waits for a request to begin on a connection it has accepted
#: but on which nothing has arrived yet (module docstring, "graceful shutdown").
SHUTDOWN_GRACE_S = 1.0


class TimedHttpToolsProtocol(HttpToolsProtocol):
    """:class:`HttpToolsProtocol` with header and body read timeouts (module docstring)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        settings = _settings()
        self._header_timeout = settings.header_timeout_s
        self._body_timeout = settings.body_timeout_s
        self._read_timer: asyncio.TimerHandle | None = None
        self._retiring = False  # the worker is shutting down: answer, then close
        self._in_headers = False  # a request has begun and its headers are arriving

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

    def _answering(self) -> bool:
        """Whether a response is still due on this connection (a pipelined request then
        waits, with reading paused, and no read timer may close the connection)."""
        return self.cycle is not None and not self.cycle.response_complete

    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._in_headers = True
        if self._retiring and not self._answering():
            self._disarm()  # the shutdown grace gives way to the header timer
        if self._read_timer is None and not self._answering():
            self._arm(self._header_timeout, self._headers_too_slow)  # a keep-alive request

    def on_headers_complete(self) -> None:
        self._disarm()
        self._in_headers = False
        super().on_headers_complete()
        if self._retiring and self.cycle is not None:
            self.cycle.keep_alive = False  # answered, then closed
        # a pipelined request is parked behind the running one (uvicorn's ``pipeline``,
        # reading paused): its body is read when its turn comes, untimed
        if not self.pipeline:
            self._arm(self._body_timeout, self._body_too_slow)

    def on_message_complete(self) -> None:
        self._disarm()
        super().on_message_complete()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        # a request whose headers began while the previous one was being answered had no
        # header timer (its wait was the answer's); its time starts now
        if self._in_headers and self._read_timer is None and not self.transport.is_closing():
            self._arm(self._header_timeout, self._headers_too_slow)

    def shutdown(self) -> None:
        """Called by uvicorn when the worker begins a graceful shutdown.  A response in
        progress is finished and closes the connection (uvicorn's behavior); otherwise
        the connection is not closed at once but given ``SHUTDOWN_GRACE_S`` for a request
        to begin (module docstring), so that one already sent is answered."""
        self._retiring = True
        if self._answering():
            super().shutdown()
            return
        if self.transport.is_closing():
            return
        if self._in_headers:  # a request has begun: the header timer bounds it
            if self._read_timer is None:
                self._arm(self._header_timeout, self._headers_too_slow)
            return
        self._arm(min(SHUTDOWN_GRACE_S, self._header_timeout), self._grace_over)

    def _grace_over(self) -> None:
        self._read_timer = None
        if not self.transport.is_closing() and not self._answering() and not self._in_headers:
            self.transport.close()

    def send_400_response(self, msg: str) -> None:
        """uvicorn's answer to a request it cannot parse (bad framing, method, version...),
        in the service's one error shape instead of plain text.  Garbage pipelined behind a
        request that is still being answered does not cut that answer off: the connection
        stops reading and closes once it is sent."""
        self._disarm()
        if self._answering() and not self.cycle.more_body:
            # the request being answered is whole: the garbage is what follows it
            self.cycle.keep_alive = False
            self.flow.pause_reading()
            return
        self._write_error(
            400,
            b"Bad Request",
            "bad_request",
            f"the request is not valid HTTP/1.1 ({msg.rstrip('.')})",
        )

    def _write_error(self, status: int, phrase: bytes, code: str, message: str) -> None:
        body = orjson.dumps(error_body(code, message))
        self.transport.write(
            b"HTTP/1.1 " + str(status).encode() + b" " + phrase + b"\r\n"
            b"content-type: application/json\r\n"
            b"connection: close\r\n"
            b"content-length: " + str(len(body)).encode() + b"\r\n\r\n" + body
        )
        self.transport.close()

    def _headers_too_slow(self) -> None:
        self._read_timer = None
        if self.transport.is_closing() or self._answering():
            return
        self._write_error(
            408,
            b"Request Timeout",
            "request_timeout",
            f"the request's headers did not arrive within {self._header_timeout:g} s",
        )

    def _body_too_slow(self) -> None:
        self._read_timer = None
        if not self.transport.is_closing() and not self.pipeline:
            self.transport.close()
