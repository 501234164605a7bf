"""The handler's guards, with a stand-in planner on the ASGI app (no network): the 503 at
the time budget when the plan's thread is stuck in an uninterruptible call, 503
``overloaded`` with Retry-After when no planning slot frees up, a defect as a JSON 500; and,
against a real ``vsplan serve``: a plan whose client hangs up is cancelled (its log line
says so), a pipelined request does not get the running one's connection closed, and the
parts of uvicorn that ``server/protocol.py`` relies on exist."""

from __future__ import annotations

import asyncio
import json
import os
import socket
import threading
import time

import httpx
import pytest

from vsplan.planner.errors import PlanningFailed
from vsplan.server import app as app_module
from vsplan.server.app import GRACE_S, create_app
from vsplan.server.settings import Settings

from conftest import (
    load_scene,
    plan_speeds,
    request_of,
    slow_request,
    start_serve,
    stop_serve,
)

GOOD = request_of(load_scene("mixed-1-007"))


def _run(settings: Settings, bodies: list[dict]) -> list[tuple[httpx.Response, float]]:
    """POST each body concurrently to the ASGI app; (response, seconds) each."""
    app = create_app(settings)

    async def go():
        transport = httpx.ASGITransport(app=app, raise_app_exceptions=False)
        async with httpx.AsyncClient(
            transport=transport, base_url="http://vsplan", timeout=60
        ) as c:

            async def one(body):
                t0 = time.perf_counter()
                r = await c.post("/plan", json=body)
                return r, time.perf_counter() - t0

            return await asyncio.gather(*(one(b) for b in bodies))

    return asyncio.run(go())


@pytest.fixture
def release():
    """An event the stand-in planners wait on (set at the end, so no thread outlives the
    test by more than that)."""
    ev = threading.Event()
    yield ev
    ev.set()


def test_a_plan_stuck_past_its_budget_is_answered_503_at_the_guard(monkeypatch, release):
    def stuck(request, budget):  # an uninterruptible call: ignores its budget
        release.wait(30)
        raise AssertionError("not reached in time")

    monkeypatch.setattr(app_module, "run_plan", stuck)
    ((r, took),) = _run(Settings(timeout_s=0.3), [GOOD])
    assert r.status_code == 503
    assert r.json()["detail"] == {
        "code": "timeout",
        "reason": "timeout",
        "field": None,
        "message": "planning exceeded the server's time budget of 0.3 s",
    }
    assert 0.3 <= took < 15.0  # the guard at 0.3 + GRACE_S, not the 30 s of the call
    assert GRACE_S == 0.5


def test_a_plan_that_honors_its_budget_is_503_timeout(monkeypatch):
    def honest(request, budget):
        while True:
            budget.check("a stand-in phase")
            time.sleep(0.005)

    monkeypatch.setattr(app_module, "run_plan", honest)
    ((r, _),) = _run(Settings(timeout_s=0.2), [GOOD])
    assert r.status_code == 503 and r.json()["detail"]["code"] == "timeout"


def test_no_free_slot_within_the_budget_is_503_overloaded_with_retry_after(monkeypatch, release):
    started = threading.Event()

    def holds_the_slot(request, budget):
        started.set()
        release.wait(30)
        raise PlanningFailed("stopped", reason="timeout")

    monkeypatch.setattr(app_module, "run_plan", holds_the_slot)
    out = _run(Settings(timeout_s=0.5, max_concurrent_plans=1), [GOOD, GOOD])
    statuses = sorted((r.status_code, r.json()["detail"]["code"]) for r, _ in out)
    assert statuses == [(503, "overloaded"), (503, "timeout")]
    over = next(r for r, _ in out if r.json()["detail"]["code"] == "overloaded")
    assert over.headers["retry-after"] == "1" and over.json()["detail"]["reason"] == "overloaded"


def test_a_defect_of_the_planner_is_a_json_500_not_a_traceback(monkeypatch):
    def broken(request, budget):
        raise ValueError("a bug")

    monkeypatch.setattr(app_module, "run_plan", broken)
    ((r, _),) = _run(Settings(), [GOOD])
    assert r.status_code == 500 and r.headers["content-type"] == "application/json"
    d = r.json()["detail"]
    assert d["code"] == "internal_error" and "ValueError" in d["message"]
    assert "a bug" not in d["message"]  # no internals echoed


def test_a_defect_in_validation_is_a_json_500(monkeypatch):
    def broken(body):
        raise KeyError("x")

    monkeypatch.setattr(app_module, "_validated", broken)
    ((r, _),) = _run(Settings(), [GOOD])
    assert r.status_code == 500 and r.json()["detail"]["code"] == "internal_error"


# -- a real server ----------------------------------------------------------------------
def _send(url: str, raw: bytes) -> socket.socket:
    host, port = url.removeprefix("http://").split(":")
    s = socket.create_connection((host, int(port)), timeout=30)
    s.sendall(raw)
    return s


def _post_bytes(body: dict) -> bytes:
    data = json.dumps(body).encode()
    return (
        b"POST /plan HTTP/1.1\r\nHost: x\r\ncontent-type: application/json\r\n"
        b"content-length: " + str(len(data)).encode() + b"\r\n\r\n" + data
    )


def test_a_plan_whose_client_hangs_up_is_cancelled(tmp_path):
    running = plan_speeds().slow_s / 2  # (measured before the server competes for the cores)
    log = tmp_path / "serve.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith("VSPLAN_")}
    env |= {
        "VSPLAN_TIMEOUT_S": "60",
        "VSPLAN_MAX_CONCURRENT_PLANS": "1",
        "VSPLAN_LOG_LEVEL": "warning",
    }
    with log.open("w") as err:
        proc, url = start_serve(["--workers", "1"], env, stderr=err)
        try:
            s = _send(url, _post_bytes(slow_request()))
            time.sleep(running)  # the plan is running
            s.close()
            r = httpx.post(url + "/plan", json=GOOD, timeout=120)
            assert r.status_code == 200
            deadline = time.monotonic() + 60
            while "abandoned plan" not in log.read_text() and time.monotonic() < deadline:
                time.sleep(0.1)
        finally:
            stop_serve(proc)
    lines = [x for x in log.read_text().splitlines() if "abandoned plan" in x]
    assert len(lines) == 1 and "client disconnected" in lines[0], lines
    assert "stopped: cancelled" in lines[0], lines


def test_a_parked_pipelined_request_does_not_close_the_running_ones_connection():
    """Regression: the second request's body timer ran while it was parked behind the
    first (uvicorn pauses reading), and closed the connection under the first's answer."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("VSPLAN_")}
    # the first plan runs past its budget (a 503), and the parked body's timer is shorter
    budget = plan_speeds().budget_s
    env |= {
        "VSPLAN_TIMEOUT_S": f"{budget:.4f}",
        "VSPLAN_BODY_TIMEOUT_S": f"{budget / 3:.4f}",
        "VSPLAN_LOG_LEVEL": "warning",
    }
    proc, url = start_serve(["--workers", "1"], env)
    try:
        slow = _post_bytes(slow_request())
        parked = (
            b"POST /plan HTTP/1.1\r\nHost: x\r\ncontent-type: application/json\r\n"
            b'content-length: 100\r\n\r\n{"camera"'
        )  # body never completed
        s = _send(url, slow + parked)
        data = b""
        s.settimeout(30)
        try:
            while b"\r\n\r\n" not in data or len(data.split(b"\r\n\r\n", 1)[1]) < 50:
                chunk = s.recv(65536)
                if not chunk:
                    break
                data += chunk
        except TimeoutError:
            pass
        s.close()
    finally:
        stop_serve(proc)
    assert data.startswith(b"HTTP/1.1 503"), data[:200]
    assert b'"timeout"' in data


def test_uvicorn_has_what_the_timed_protocol_relies_on():
    import inspect

    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

    for name in (
        "connection_made",
        "connection_lost",
        "on_message_begin",
        "on_headers_complete",
        "on_message_complete",
        "send_400_response",
        "shutdown",
    ):
        assert callable(getattr(HttpToolsProtocol, name)), name
    init = inspect.getsource(HttpToolsProtocol.__init__)
    for attr in ("self.loop", "self.pipeline", "self.cycle", "self.flow"):
        assert attr in init, attr
    assert "response_complete" in inspect.getsource(HttpToolsProtocol.on_headers_complete)
    assert "keep_alive" in inspect.getsource(HttpToolsProtocol.on_headers_complete)
    assert "more_body" in inspect.getsource(HttpToolsProtocol.on_message_complete)


def _serve_protocol_in_thread(app):
    """A real asyncio server on 127.0.0.1 speaking :class:`TimedHttpToolsProtocol` to
    ``app`` in a thread (the shutdown race needs to act on the accepted connection, which
    a ``vsplan serve`` subprocess does not expose): (loop, port, server_state, stop)."""
    import uvicorn
    from uvicorn.server import ServerState

    from vsplan.server.protocol import TimedHttpToolsProtocol

    config = uvicorn.Config(app=app, lifespan="off", log_level="warning")
    config.load()
    state = ServerState()
    loop = asyncio.new_event_loop()
    ready = threading.Event()
    box: dict = {}

    def run():
        asyncio.set_event_loop(loop)

        async def start():
            box["server"] = await loop.create_server(
                lambda: TimedHttpToolsProtocol(
                    config=config, server_state=state, app_state={}, _loop=loop
                ),
                "127.0.0.1",
                0,
            )
            ready.set()

        loop.run_until_complete(start())
        loop.run_forever()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    assert ready.wait(10)
    port = box["server"].sockets[0].getsockname()[1]

    def stop():
        loop.call_soon_threadsafe(loop.stop)
        thread.join(10)

    return loop, port, state, stop


async def _ok_app(scope, receive, send):
    headers = [(b"content-length", b"2")]
    await send({"type": "http.response.start", "status": 200, "headers": headers})
    await send({"type": "http.response.body", "body": b"ok"})


@pytest.mark.parametrize("sent_before_shutdown", [b"", b"GET /health HTTP/1.1\r\nHo"])
def test_a_connection_accepted_just_before_shutdown_is_still_answered(sent_before_shutdown):
    """Regression (seen once in CI as 'Server disconnected without sending a response'
    during a worker's replacement): the retiring worker had accepted the connection, the
    request was on its way, and uvicorn's graceful shutdown closed the connection because no
    request was in progress on it.  Now the request is answered, with connection: close."""
    loop, port, state, stop = _serve_protocol_in_thread(_ok_app)
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            if sent_before_shutdown:
                s.sendall(sent_before_shutdown)
            deadline = time.monotonic() + 10
            while not state.connections and time.monotonic() < deadline:
                time.sleep(0.01)  # until the server has accepted it
            time.sleep(0.05)  # and read what was sent
            assert state.connections
            done = threading.Event()

            def shut_down_all():  # what uvicorn's Server.shutdown does to each connection
                for connection in list(state.connections):
                    connection.shutdown()
                done.set()

            loop.call_soon_threadsafe(shut_down_all)
            assert done.wait(10)
            s.sendall(b"GET /health HTTP/1.1\r\nHost: x\r\n\r\n"[len(sent_before_shutdown) :])
            data = b""
            while chunk := s.recv(65536):
                data += chunk
    finally:
        stop()
    assert data.startswith(b"HTTP/1.1 200"), data
    assert b"connection: close" in data.lower() and data.endswith(b"ok"), data


def test_an_idle_connection_of_a_retiring_worker_is_closed_after_the_grace():
    from vsplan.server.protocol import SHUTDOWN_GRACE_S

    loop, port, state, stop = _serve_protocol_in_thread(_ok_app)
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=10 + SHUTDOWN_GRACE_S) as s:
            deadline = time.monotonic() + 10
            while not state.connections and time.monotonic() < deadline:
                time.sleep(0.01)
            assert state.connections
            t0 = time.monotonic()
            loop.call_soon_threadsafe(lambda: [c.shutdown() for c in list(state.connections)])
            assert s.recv(1) == b""  # closed by the server, without an answer
            waited = time.monotonic() - t0
    finally:
        stop()
    assert waited >= SHUTDOWN_GRACE_S * 0.9, waited


@pytest.fixture
def one_second_header_timeout(monkeypatch):
    """The protocol's settings with ``VSPLAN_HEADER_TIMEOUT_S=1`` (read once per process:
    the cache is cleared before and after)."""
    from vsplan.server import protocol

    monkeypatch.setenv("VSPLAN_HEADER_TIMEOUT_S", "1")
    protocol._settings.cache_clear()
    yield 1.0
    protocol._settings.cache_clear()


@pytest.mark.parametrize("retiring", [False, True])
def test_headers_that_began_during_an_answer_are_timed_once_it_is_sent(
    one_second_header_timeout, retiring
):
    """Regression: a request whose headers began while the previous one was being answered
    had no header timer once that answer was sent (uvicorn's keep-alive timer is cancelled
    by every byte), so a client trickling header bytes held the connection, and a retiring
    worker waiting for it, forever.  Now the header timeout answers 408 and closes."""
    loop, port, state, stop = _serve_protocol_in_thread(_ok_app)
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            s.sendall(b"GET /a HTTP/1.1\r\nHost: x\r\n\r\nGET /b HTTP/1.1\r\n")
            data = b""
            while not data.endswith(b"ok"):
                data += s.recv(65536)  # A's answer
            if retiring:
                loop.call_soon_threadsafe(lambda: [c.shutdown() for c in list(state.connections)])
            t0 = time.monotonic()
            s.settimeout(0.25)
            rest = b""
            while time.monotonic() - t0 < 8:
                try:
                    s.sendall(b"X")  # one header byte every 0.25 s
                    chunk = s.recv(65536)
                except TimeoutError:
                    continue
                except OSError:
                    break
                rest += chunk
                if not chunk:
                    break
            waited = time.monotonic() - t0
    finally:
        stop()
    assert waited < 4, f"still open after {waited:.1f} s"
    assert rest.startswith(b"HTTP/1.1 408"), rest[:80]


def test_a_worker_above_its_memory_limit_is_replaced_and_service_goes_on(tmp_path):
    """VSPLAN_RECYCLE_MIB of 1 MiB: every plan leaves its worker above it, so it asks the
    supervisor for a fresh worker, which starts (and serves) before the old one retires:
    each plan is answered, /health never goes unanswered, and the log shows each
    replacement (one worker: the case where a gap would be an outage)."""
    log = tmp_path / "serve.log"
    env = {k: v for k, v in os.environ.items() if not k.startswith("VSPLAN_")}
    env |= {"VSPLAN_RECYCLE_MIB": "1", "VSPLAN_LOG_LEVEL": "info"}
    with log.open("w") as err:
        proc, url = start_serve(["--workers", "1"], env, stderr=err)
        try:
            for k in range(3):
                r = httpx.post(url + "/plan", json=GOOD, timeout=60)
                assert r.status_code == 200  # the request in flight is answered
                deadline = time.monotonic() + 60  # until the old worker has retired
                while (
                    log.read_text().count("Finished server process") < k + 1
                    and time.monotonic() < deadline
                ):
                    # meanwhile the service keeps answering (a new connection each time)
                    assert httpx.get(url + "/health", timeout=10).status_code == 200
                    time.sleep(0.05)
            assert proc.poll() is None  # the service itself goes on
        finally:
            stop_serve(proc)
    text = log.read_text()
    assert text.count("asking for fresh workers") == 3, text
    assert text.count("serving with settings") == 4, text  # the first worker and 3 more
    assert text.count("Terminated child process") >= 3, text  # and the last at the stop


@pytest.mark.parametrize("supervised", [False, True])
def test_a_worker_retires_only_under_a_supervisor(monkeypatch, supervised):
    """Under plain uvicorn no supervisor would start the next worker: no SIGTERM there."""
    import signal

    sent = []
    monkeypatch.setattr(app_module.os, "kill", lambda pid, sig: sent.append((pid, sig)))
    monkeypatch.setattr(app_module, "_RECYCLE_ASKED", [-float("inf")])
    if supervised:
        monkeypatch.setenv("VSPLAN_SUPERVISED", "1")
    else:
        monkeypatch.delenv("VSPLAN_SUPERVISED", raising=False)
    ((r, _),) = _run(Settings(recycle_mib=1.0), [GOOD])
    assert r.status_code == 200
    # the supervisor (the parent) is asked: it starts new workers before retiring old ones
    assert sent == ([(os.getppid(), signal.SIGHUP)] if supervised else [])


def _pipelined(url: str, first: dict, then: bytes) -> bytes:
    s = _send(url, _post_bytes(first) + then)
    data = b""
    s.settimeout(30)
    try:
        while chunk := s.recv(65536):
            data += chunk
    except TimeoutError:
        pass
    s.close()
    return data


@pytest.fixture(scope="module")
def plain_server():
    env = {k: v for k, v in os.environ.items() if not k.startswith("VSPLAN_")}
    env |= {"VSPLAN_LOG_LEVEL": "warning"}
    proc, url = start_serve(["--workers", "1"], env)
    yield url
    stop_serve(proc)


@pytest.mark.parametrize("junk", [b"GARBAGE\r\n\r\n", b"GET /health HTTP/1.1\r\nno colon\r\n\r\n"])
def test_garbage_pipelined_behind_a_plan_does_not_cut_its_answer_off(plain_server, junk):
    """Regression: uvicorn answered the garbage at once and closed the connection, and the
    valid plan in front of it was cancelled, never answered."""
    data = _pipelined(plain_server, GOOD, junk)
    assert data.startswith(b"HTTP/1.1 200"), data[:200]
    assert b'"status":"ok"' in data
